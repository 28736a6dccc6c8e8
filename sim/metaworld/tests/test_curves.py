"""curves.py: a stage II run's curve continues its stage I run's steps; the plot draws every panel."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import curves  # noqa: E402


def _run(root: Path, name: str, steps: list[int], init_from: str | None = None) -> Path:
    run = root / name
    for s in steps:
        ck = run / "checkpoints" / f"step-{s:08d}"
        ck.mkdir(parents=True)
        (ck / "model.safetensors").write_bytes(b"")
    run.joinpath("config.resolved.toml").write_text(
        "[run]\nsteps = %d\n" % steps[-1] + (f'init_from = "{init_from}"\n' if init_from else ""))
    return run


def test_a_stage_two_run_starts_where_its_init_run_ended(tmp_path):
    s1 = _run(tmp_path, "stage1", [1500])
    s2 = _run(tmp_path, "stage2", [750, 1500], init_from=str(s1))
    assert curves.steps_before(s1) == 0
    assert curves.steps_before(s2) == 1500
    # init_from a checkpoint folder counts that checkpoint's step, not the run's last.
    s1b = _run(tmp_path, "stage1b", [500, 1000])
    s2b = _run(tmp_path, "stage2b", [100], init_from=str(s1b / "checkpoints" / "step-00000500"))
    assert curves.steps_before(s2b) == 500
    # A third stage adds both.
    s3 = _run(tmp_path, "stage3", [10], init_from=str(s2))
    assert curves.steps_before(s3) == 3000
    assert [s for s, _ in curves.checkpoints(s2)] == [750, 1500]


def test_plot_draws_losses_and_success_with_intervals(tmp_path):
    pts = [{"step": 1000, "flow_from_z": 0.2, "flow_with_future": None, "success": 0.5, "ci95": [0.3, 0.7]},
           {"step": 2000, "flow_from_z": 0.1, "flow_with_future": None, "success": 0.6, "ci95": [0.4, 0.8]}]
    c = {"vanilla": {"run": "r", "stage1": False, "points": pts, "train": [(50, 0.3), (100, 0.2)]},
         "wog-stage1": {"run": "s", "stage1": True, "points": [{"step": 1500, "flow_from_z": 0.3, "flow_with_future": 0.1}],
                        "train": []}}
    out = tmp_path / "c.png"
    curves.plot(c, out, "t")
    assert out.stat().st_size > 10_000
    json.dumps(c)
