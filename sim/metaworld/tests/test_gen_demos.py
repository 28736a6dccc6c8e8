"""Demo generation writes a valid LeRobot v3.0 layout; render settings; train/eval layouts differ."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gen_demos  # noqa: E402
import simlib  # noqa: E402

pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "reach2"
    rc = gen_demos.main(["--tasks", "reach-v3", "--episodes", "2", "--hold", "5", "--out", str(out), "--no-progress"])
    assert rc == 0
    return out


def test_layout_files(dataset):
    for rel in [
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
        "videos/observation.image/chunk-000/file-000.mp4",
        "expert_success.json",
    ]:
        assert (dataset / rel).is_file(), rel


def test_info_json(dataset):
    info = json.loads((dataset / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == 80
    assert info["total_episodes"] == 2
    assert info["total_tasks"] == 1
    assert info["splits"] == {"train": "0:2"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    f = info["features"]
    assert f["observation.image"]["dtype"] == "video"
    assert f["observation.image"]["shape"] == [128, 128, 3]
    assert f["observation.image"]["info"]["video.codec"] == "h264"
    assert f["observation.state"] == {"dtype": "float32", "shape": [4], "names": ["hand_x", "hand_y", "hand_z", "gripper_opening"]}
    assert f["action"]["shape"] == [4] and f["action"]["dtype"] == "float32"
    for k in ["timestamp", "frame_index", "episode_index", "index", "task_index"]:
        assert f[k]["shape"] == [1]


def test_data_parquet(dataset):
    info = json.loads((dataset / "meta/info.json").read_text())
    t = pq.read_table(dataset / "data/chunk-000/file-000.parquet")
    assert t.column_names == [
        "observation.state",
        "observation.environment_state",
        "action",
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ]
    assert t.num_rows == info["total_frames"]
    d = t.to_pydict()
    act = np.array(d["action"], dtype=np.float32)
    assert act.shape == (t.num_rows, 4) and np.all(np.abs(act) <= 1.0)
    assert np.array(d["observation.state"]).shape == (t.num_rows, 4)
    assert np.array(d["observation.environment_state"]).shape == (t.num_rows, 39)
    assert d["index"] == list(range(t.num_rows))
    ep = np.array(d["episode_index"])
    fi = np.array(d["frame_index"])
    ts = np.array(d["timestamp"], dtype=np.float32)
    for e in (0, 1):
        m = ep == e
        assert list(fi[m]) == list(range(m.sum()))
        np.testing.assert_allclose(ts[m], np.arange(m.sum()) / 80.0, atol=1e-6)
    assert set(d["task_index"]) == {0}


def test_episodes_and_tasks(dataset):
    tasks = pq.read_table(dataset / "meta/tasks.parquet").to_pydict()
    assert tasks["task"] == ["Reach a goal position."] and tasks["task_index"] == [0]
    eps = pq.read_table(dataset / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert eps["episode_index"] == [0, 1]
    assert eps["tasks"] == [["Reach a goal position."]] * 2
    n0, n1 = eps["length"]
    assert eps["dataset_from_index"] == [0, n0] and eps["dataset_to_index"] == [n0, n0 + n1]
    assert eps["videos/observation.image/from_timestamp"] == [0.0, n0 / 80]
    assert eps["videos/observation.image/to_timestamp"] == [n0 / 80, (n0 + n1) / 80]
    assert eps["data/chunk_index"] == [0, 0] and eps["meta/episodes/file_index"] == [0, 0]
    img_mean = np.array(eps["stats/observation.image/mean"][0])
    assert img_mean.shape == (3, 1, 1) and np.all((img_mean > 0) & (img_mean < 1))
    stats = json.loads((dataset / "meta/stats.json").read_text())
    assert stats["action"]["count"] == [n0 + n1]
    for k in ["min", "max", "mean", "std", "q01", "q99"]:
        assert len(stats["action"][k]) == 4
    assert np.array(stats["observation.image"]["std"]).shape == (3, 1, 1)


def test_video_matches_rows(dataset):
    rows = pq.read_table(dataset / "data/chunk-000/file-000.parquet").num_rows
    with av.open(str(dataset / "videos/observation.image/chunk-000/file-000.mp4")) as c:
        s = c.streams.video[0]
        assert s.codec_context.name == "h264"
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(s)]
    assert len(frames) == rows
    assert frames[0].shape == (128, 128, 3)
    # The first decoded frame is the reset view of the first layout, within codec tolerance.
    env = simlib.EpisodeEnv("reach-v3")
    img, _ = env.reset(simlib.layouts("reach-v3", simlib.TRAIN_SEED)[0])
    env.close()
    assert np.abs(frames[0].astype(int) - img.astype(int)).mean() < 6.0


def test_expert_report(dataset):
    r = json.loads((dataset / "expert_success.json").read_text())
    t = r["tasks"]["reach-v3"]
    assert r["train_seed"] == 0 and r["eval_seed"] == 1
    assert t["kept"] == 2 and t["attempts"] >= 2 and 0 < t["expert_success_rate"] <= 1
    assert all(e["seed"] != 1 for e in t["episodes"])


def test_episodes_record_the_hold_frames_after_success(dataset):
    r = json.loads((dataset / "expert_success.json").read_text())["tasks"]["reach-v3"]
    assert r["hold"] == 5
    for e in r["episodes"]:
        assert e["steps"] == e["success_step"] + 5, e
    # The first success is at success_step, not at the episode's end; hold=0 ends it there.
    env = simlib.EpisodeEnv("reach-v3")
    lay = simlib.layouts("reach-v3", simlib.TRAIN_SEED)[r["episodes"][0]["layout"]]
    short = gen_demos.run_expert_episode(env, simlib.expert_policy("reach-v3"), lay, record=False, hold=0)
    env.close()
    assert short["success"] and short["steps"] == short["success_step"] == r["episodes"][0]["success_step"]


def test_start_jitter_moves_the_first_recorded_hand_and_replays_exactly():
    """Every expert starts at one home pose and goes nearly straight to its target, so the hand's position alone tells
    the goal in every frame but the first few; --start-jitter records each demo from a hand start of its own."""
    env = simlib.EpisodeEnv("reach-v3")
    pol = simlib.expert_policy("reach-v3")
    lay = simlib.layouts("reach-v3", simlib.TRAIN_SEED)[0]
    home = gen_demos.run_expert_episode(env, pol, lay, record=False, hold=0)
    starts = []
    for k in range(3):
        ep = gen_demos.run_expert_episode(env, pol, lay, record=True, hold=0, start_jitter=0.08, rng_seed=k)
        again = gen_demos.run_expert_episode(env, pol, lay, record=False, hold=0, start_jitter=0.08, rng_seed=k)
        assert ep["success"] and again["steps"] == ep["steps"]
        np.testing.assert_array_equal(again["start"], ep["start"])
        # The recording begins where the hand was moved to: the first frame's state is that start.
        np.testing.assert_allclose(ep["state"][0][:3], ep["start"], atol=1e-6)
        off = np.abs(ep["start"] - home["start"])
        assert off.max() <= 0.08 + 0.006 and ep["start"][2] >= 0.045, (ep["start"], home["start"])
        starts.append(ep["start"])
    env.close()
    # Three seeds, three starts, each away from home.
    assert min(np.linalg.norm(s - home["start"]) for s in starts) > 0.01
    assert len({tuple(np.round(s, 4)) for s in starts}) == 3


def test_render_settings_and_rotation():
    env = simlib.make_env("reach-v3")
    env.set_task(simlib.layouts("reach-v3", 0)[0])
    env.reset()
    cam = simlib.CameraRenderer(env.model)
    img = cam.render(env.data)
    assert env.model.vis.quality.offsamples == 0  # no MSAA
    flags = cam.scene_flags
    assert flags[simlib.mujoco.mjtRndFlag.mjRND_SHADOW] == 0
    assert flags[simlib.mujoco.mjtRndFlag.mjRND_REFLECTION] == 0
    raw = simlib.CameraRenderer(env.model, rotate=False).render(env.data)
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img, raw[::-1, ::-1])
    assert not np.array_equal(img, raw)
    cam.close()
    env.close()


def test_workspace_view_is_a_pixel_exact_window_of_the_larger_frame():
    env = simlib.make_env("push-v3")
    env.set_task(simlib.layouts("push-v3", simlib.EVAL_SEED)[0])
    env.reset()
    v = simlib.VIEWS["workspace"]
    ws = simlib.CameraRenderer(env.model, view_name="workspace")
    img = ws.render(env.data)
    full_px = int(round(128 / v.side))
    big = simlib.CameraRenderer(env.model, size=full_px, view_name="full").render(env.data)
    x0, y0 = int(round(v.x0 * full_px)), int(round(v.y0 * full_px))
    assert img.shape == (128, 128, 3)
    np.testing.assert_array_equal(img, big[y0:y0 + 128, x0:x0 + 128])
    # ... and it is not the full view at the same size.
    full = simlib.CameraRenderer(env.model, view_name="full").render(env.data)
    assert not np.array_equal(img, full)
    with pytest.raises(simlib.SimError):
        simlib.view("fisheye")
    ws.close()
    env.close()


def test_train_and_eval_layouts_differ():
    a = np.stack([simlib.layout_vec(t) for t in simlib.layouts("reach-v3", simlib.TRAIN_SEED)])
    b = np.stack([simlib.layout_vec(t) for t in simlib.layouts("reach-v3", simlib.EVAL_SEED)])
    assert a.shape == b.shape == (50, a.shape[1])
    # No eval layout equals any train layout.
    dist = np.abs(a[:, None, :] - b[None, :, :]).max(axis=-1)
    assert dist.min() > 1e-6


def test_visual_shifts_change_pixels_and_restore():
    lay = simlib.layouts("push-v3", simlib.EVAL_SEED)[0]
    imgs = {}
    e = simlib.EpisodeEnv("push-v3")
    for name in ["none", "lighting", "table", "camera", "none"]:
        e.shift = simlib.VisualShift.parse(name)  # the same model: each reset re-applies from the saved defaults
        imgs.setdefault(name, []).append(e.reset(lay)[0].astype(int))
    e.close()
    base = imgs["none"][0]
    for name in ["lighting", "table", "camera"]:
        assert np.abs(imgs[name][0] - base).mean() > 3.0, name
    np.testing.assert_array_equal(imgs["none"][1], base)
    with pytest.raises(simlib.SimError):
        simlib.VisualShift.parse("fog")


def test_visual_defaults_belong_to_their_model():
    a, b = simlib.make_env("reach-v3"), simlib.make_env("window-open-v3")  # different material counts
    assert a.model.nmat != b.model.nmat
    with pytest.raises(simlib.SimError):
        simlib.apply_visual_shift(b.model, simlib.VisualShift(table_color=True), simlib.save_visuals(a.model))
    a.close()
    b.close()


def test_action_free_videos_have_no_action_or_state_and_record_their_shift(tmp_path):
    """--action-free: no column a trainer could take actions from; --shift changes the pixels, not the rollout."""
    plain, shifted = tmp_path / "plain", tmp_path / "videos"
    common = ["--tasks", "reach-v3", "--episodes", "1", "--seed", "2", "--no-progress"]
    assert gen_demos.main(common + ["--out", str(plain)]) == 0
    assert gen_demos.main(common + ["--out", str(shifted), "--action-free", "--shift", "lighting"]) == 0
    info = json.loads((shifted / "meta/info.json").read_text())
    assert "action" not in info["features"] and "observation.state" not in info["features"]
    cols = pq.read_table(shifted / "data/chunk-000/file-000.parquet").column_names
    assert "action" not in cols and "observation.state" not in cols and "observation.environment_state" in cols
    report = json.loads((shifted / "expert_success.json").read_text())
    assert report["action_free"] is True and report["shift"] == "lighting"
    assert report["tasks"]["reach-v3"]["episodes"][0]["seed"] == 2
    # The same layout and expert: the same states, other pixels.
    env_a = pq.read_table(plain / "data/chunk-000/file-000.parquet").column("observation.environment_state")
    env_b = pq.read_table(shifted / "data/chunk-000/file-000.parquet").column("observation.environment_state")
    assert env_a.to_pylist() == env_b.to_pylist()

    def first_frame(root):
        with av.open(str(root / "videos/observation.image/chunk-000/file-000.mp4")) as c:
            return next(c.decode(video=0)).to_ndarray(format="rgb24").astype(np.float32)

    assert np.abs(first_frame(plain) - first_frame(shifted)).mean() > 5.0


def test_size_records_frames_of_that_side_and_bench_sim_evaluates_at_it(tmp_path):
    """--size: the video, info.json and the report say the side; bench_sim reads it back for eval.py."""
    import bench_sim

    out = tmp_path / "reach64"
    assert gen_demos.main(["--tasks", "reach-v3", "--episodes", "1", "--max-attempts", "3", "--size", "64",
                           "--out", str(out), "--no-progress"]) == 0
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"]["observation.image"]["shape"] == [64, 64, 3]
    with av.open(str(out / "videos/observation.image/chunk-000/file-000.mp4")) as c:
        assert next(c.decode(video=0)).to_ndarray(format="rgb24").shape == (64, 64, 3)
    assert bench_sim.data_recording(out) == ("full", 64)
    # The module's default stays 128 px, and recordings from before the option read as 128.
    assert gen_demos.FEATURES["observation.image"]["shape"] == [128, 128, 3]
    (out / "expert_success.json").write_text(json.dumps({"view": "full"}))
    assert bench_sim.data_recording(out) == ("full", 128)


def test_wrist_records_the_second_camera_frame_for_frame(tmp_path):
    """--wrist: a second video (simlib.WRIST_KEY) with a frame per row, from the camera that moves with the hand;
    the first camera's frames and the rollout are those of a plain recording; bench_sim sees the camera."""
    import bench_sim

    plain, two = tmp_path / "plain", tmp_path / "two"
    common = ["--tasks", "reach-v3", "--episodes", "1", "--max-attempts", "3", "--size", "64", "--no-progress"]
    assert gen_demos.main(common + ["--out", str(plain)]) == 0
    assert gen_demos.main(common + ["--out", str(two), "--wrist"]) == 0
    info = json.loads((two / "meta/info.json").read_text())
    assert info["features"][simlib.WRIST_KEY]["shape"] == [64, 64, 3]
    assert bench_sim.data_has(two, simlib.WRIST_KEY) and not bench_sim.data_has(plain, simlib.WRIST_KEY)
    assert bench_sim.WRIST_KEY == simlib.WRIST_KEY
    rows = pq.read_table(two / "data/chunk-000/file-000.parquet").num_rows

    def decode(root, key):
        with av.open(str(root / f"videos/{key}/chunk-000/file-000.mp4")) as c:
            return np.stack([f.to_ndarray(format="rgb24").astype(np.float32) for f in c.decode(video=0)])

    wrist, main = decode(two, simlib.WRIST_KEY), decode(two, "observation.image")
    assert len(wrist) == len(main) == rows
    assert np.abs(main - decode(plain, "observation.image")).mean() < 1.0, "the first camera is unchanged"
    assert np.abs(wrist[0] - main[0]).mean() > 10.0, "another camera"
    assert np.abs(wrist[-1] - wrist[0]).mean() > 2.0, "the wrist view changes over the episode"
    # It is the camera fixed to the hand (it moves with it), not a fixed one.
    import mujoco

    env = simlib.EpisodeEnv("reach-v3", size=64, wrist=True)
    m = env.env.model
    cid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, simlib.WRIST_CAMERA)
    assert mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.cam_bodyid[cid]) == "hand"
    env.close()
    report = json.loads((two / "expert_success.json").read_text())
    assert report["wrist_camera"] == simlib.WRIST_CAMERA


def test_lossless_video_records_the_rendered_frames(tmp_path):
    """--pix-fmt yuv444p --crf 0: the decoded frames are the rendered ones (to the colour conversion's rounding),
    the goal marker included, where LeRobot's yuv420p at crf 23 halves its colour resolution; info.json and the
    report say which."""
    lossy, exact = tmp_path / "lossy", tmp_path / "exact"
    common = ["--tasks", "reach-v3", "--episodes", "1", "--max-attempts", "3", "--no-progress"]
    assert gen_demos.main(common + ["--out", str(lossy)]) == 0
    assert gen_demos.main(common + ["--out", str(exact), "--pix-fmt", "yuv444p", "--crf", "0"]) == 0
    env = simlib.EpisodeEnv("reach-v3")
    img, _ = env.reset(simlib.layouts("reach-v3", simlib.TRAIN_SEED)[0])
    env.close()

    def first(root):
        with av.open(str(root / "videos/observation.image/chunk-000/file-000.mp4")) as c:
            return next(iter(c.decode(video=0))).to_ndarray(format="rgb24").astype(int)

    assert np.abs(first(exact) - img).max() <= 3
    assert np.abs(first(lossy) - img).max() > 50
    info = json.loads((exact / "meta/info.json").read_text())
    assert info["features"]["observation.image"]["info"]["video.pix_fmt"] == "yuv444p"
    assert json.loads((exact / "expert_success.json").read_text())["video"]["pix_fmt"] == "yuv444p"


def test_object_cycle_shows_each_object_with_several_goals(tmp_path):
    """--object-cycle K: demo i's goal is layout i's, its object layout (i mod K)'s (layouts MT1 would not draw are
    skipped), recorded in the report; the expert still succeeds on every kept demo."""
    out = tmp_path / "oc"
    assert gen_demos.main(["--tasks", "reach-v3", "--episodes", "4", "--object-cycle", "2", "--size", "64",
                           "--no-progress", "--out", str(out)]) == 0
    rep = json.loads((out / "expert_success.json").read_text())
    assert rep["object_cycle"] == 2
    eps = rep["tasks"]["reach-v3"]["episodes"]
    lays = simlib.layouts("reach-v3", simlib.TRAIN_SEED)
    assert len(eps) == 4 and [e["object_layout"] for e in eps] == [e["layout"] % 2 for e in eps]
    rows = pq.read_table(out / "data/chunk-000/file-000.parquet").to_pydict()
    first = {}
    for ep, state in zip(rows["episode_index"], rows["observation.environment_state"]):
        first.setdefault(ep, np.asarray(state))
    for k, e in enumerate(eps):
        obj = simlib.layout_vec(lays[e["object_layout"]])[:3]
        goal = simlib.layout_vec(lays[e["layout"]])[3:]
        np.testing.assert_allclose(first[k][4:7], obj, atol=1e-3)
        np.testing.assert_allclose(first[k][36:39], goal, atol=1e-6)


def test_object_cycle_refuses_tasks_without_an_object_and_a_goal(tmp_path, capsys):
    assert gen_demos.main(["--tasks", "door-open-v3", "--episodes", "1", "--object-cycle", "2", "--no-progress",
                           "--out", str(tmp_path / "d")]) == 2
    assert "not [object xyz, goal xyz]" in capsys.readouterr().err
