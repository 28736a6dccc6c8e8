"""eval.py end to end through the unmodified openpi client against random_server.py."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import eval as mw_eval  # noqa: E402
import random_server  # noqa: E402
import simlib  # noqa: E402

av = pytest.importorskip("av")


@pytest.fixture
def server():
    started = []

    def start(policy):
        srv, port = random_server.start_server(policy, port=0)
        started.append(srv)
        return port

    yield start
    for s in started:
        s.shutdown()


def test_eval_random_policy_writes_outputs(server, tmp_path):
    port = server("random")
    out = tmp_path / "ev"
    args = ["--port", str(port), "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "60", "--out", str(out)]
    assert mw_eval.main(args) == 0
    r = json.loads((out / "results.json").read_text())
    t = r["conditions"]["none"]["tasks"]["reach-v3"]
    assert t["episodes"] == 1 and t["successes"] in (0, 1)
    assert r["execute"] == 8 and r["seed"] == 1 and r["max_steps"] == 60
    assert r["server_metadata"]["action_horizon"] == 16
    # 16-step chunks with 8 executed: a failed 60-step episode re-plans ceil(60 / 8) = 8 times.
    if t["successes"] == 0:
        assert t["steps_mean"] == 60 and t["queries"] == 8
    assert "| condition | reach | **avg** |" in (out / "results.md").read_text()
    (video,) = t["videos"]
    with av.open(str(out / video)) as c:
        n = sum(1 for _ in c.decode(video=0))
    assert n == t["steps_mean"] + 1  # the reset frame + one per step


def test_eval_expert_server_succeeds_through_the_wire(server, tmp_path):
    port = server("expert")
    out = tmp_path / "ev"
    rc = mw_eval.main(
        ["--port", str(port), "--tasks", "reach-v3", "--episodes", "1", "--execute", "1", "--send-env-state",
         "--videos", "0", "--shifts", "none,lighting", "--out", str(out)]
    )
    assert rc == 0
    r = json.loads((out / "results.json").read_text())
    for cond in ("none", "lighting"):
        t = r["conditions"][cond]["tasks"]["reach-v3"]
        assert t["successes"] == 1 and t["steps_mean"] < 200, (cond, t)
        assert t["queries"] == t["steps_mean"]
        # Where it ended: within reach's 5 cm of the goal, and the recorded hand is that close to the recorded goal.
        end = t["per_episode_end"][0]
        assert end["closest"] <= 0.05
        assert np.linalg.norm(np.subtract(end["hand"], end["goal"])) <= 0.05 + 1e-3


def test_eval_expert_mode_matches_server_expert(tmp_path):
    rc = mw_eval.main(["--expert", "--tasks", "reach-v3", "--episodes", "2", "--videos", "0", "--out", str(tmp_path),
                       "--instruction", "Push the puck to a goal."])
    assert rc == 0
    r = json.loads((tmp_path / "results.json").read_text())
    t = r["conditions"]["none"]["tasks"]["reach-v3"]
    assert t["successes"] == 2 and t["ci95"][1] == 1.0
    # The prompt override is what the results say was sent; the episodes' ends carry the puck's start.
    assert r["instruction_override"] == t["instruction"] == "Push the puck to a goal."
    assert len(t["per_episode_end"][0]["object_start"]) == 3


def test_bad_request_surfaces_as_client_error(server):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    port = server("random")
    client = WebsocketClientPolicy(host="127.0.0.1", port=port)
    assert client.get_server_metadata()["action_dim"] == 4
    ok = client.infer({"observation/image": np.zeros((128, 128, 3), np.uint8), "observation/state": np.zeros(4, np.float32), "prompt": "x"})
    assert ok["actions"].shape == (16, 4) and ok["actions"].dtype == np.float32
    assert set(ok["server_timing"]) == {"infer_ms", "prev_total_ms"}
    with pytest.raises(RuntimeError, match="observation/image"):
        client.infer({"observation/image": np.zeros((128, 128), np.float32), "prompt": "x"})


def test_wilson_interval():
    lo, hi = simlib.wilson_interval(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    assert simlib.wilson_interval(0, 20)[0] == 0.0 and simlib.wilson_interval(20, 20)[1] == 1.0
    # 10/10 used to land at 0.9999999999999999, under the rate, which the report's chart refused.
    for n in range(1, 31):
        assert simlib.wilson_interval(n, n)[1] == 1.0 and simlib.wilson_interval(0, n)[0] == 0.0


def test_shifted_conditions_take_their_own_episode_count(tmp_path):
    """--shift-episodes: fewer episodes under a shift, on the first of the unshifted layouts (so they pair)."""
    rc = mw_eval.main(["--expert", "--tasks", "reach-v3", "--episodes", "2", "--shift-episodes", "1", "--videos", "0",
                       "--shifts", "none,lighting", "--out", str(tmp_path)])
    assert rc == 0
    r = json.loads((tmp_path / "results.json").read_text())
    assert (r["episodes_per_task"], r["shift_episodes_per_task"]) == (2, 1)
    none, lit = (r["conditions"][c]["tasks"]["reach-v3"] for c in ("none", "lighting"))
    assert (none["episodes"], lit["episodes"]) == (2, 1)
    # The same first layout: the scripted expert ends at the same goal under the lighting shift.
    assert lit["per_episode_end"][0]["goal"] == none["per_episode_end"][0]["goal"]
    assert "(1 under a shift, the first layouts)" in (tmp_path / "results.md").read_text()


def test_yuv420p_keeps_flat_colour_and_smears_a_one_pixel_marker():
    """The codec diagnostic's round trip: a flat grey frame comes back within a grey level; a one-pixel red dot
    (a goal marker at 128 px) loses most of its red to its 2×2 chroma block, as in the h264 demos."""
    flat = np.full((8, 8, 3), 120, np.uint8)
    assert np.abs(mw_eval.yuv420p(flat).astype(int) - 120).max() <= 1
    dot = flat.copy()
    dot[3, 3] = [255, 0, 0]
    out = mw_eval.yuv420p(dot).astype(int)
    assert out.shape == (8, 8, 3)
    assert out[3, 3, 0] - out[3, 3, 1] < (255 - 0) / 2  # the dot's red against green, halved or worse
    assert out[2, 2, 0] != 120 or out[2, 3, 0] != 120  # and spread over its chroma block
