#!/usr/bin/env python
"""LeRobot 0.4.4's own LeRobotDataset loads our datasets, and sees what our Rust reader sees.

Run by hand (not CI): the venv comes from tools/lerobot/setup_venv.sh, the Rust side from
`cargo build -p wog-data --bin wog-data-compat`:

    HF_HUB_OFFLINE=1 /work/lerobot-venv/bin/python tools/lerobot/check_compat.py \
        --bin $CARGO_TARGET_DIR/debug/wog-data-compat --write-rust /tmp/compat /work/data/metaworld10

`--write-rust DIR` first writes three small datasets with our Rust `LeRobotWriter` (h264, AV1, PNG; two cameras,
several data/video files) under DIR; every ROOT given after it is checked too (e.g. a dataset written by
sim/metaworld/lerobot_v3.py). For each dataset, against `wog-data-compat dump` (our reader):
- episodes, frames, fps, tasks; per episode: length, from/to index, tasks;
- every numeric column in full (actions, states, timestamp, frame/episode/task index, index) equal;
- at sampled rows (every episode's first and last row plus random rows): LeRobot's item (task string, timestamp,
  indices, action) equal to ours, and its decoded frame of every camera equal to ours within codec tolerance
  (mean |diff| <= 1.0 on 0..255; PNG exactly);
- with delta_timestamps (the current frame plus 4 future frames at stride 4, a 16-step action chunk): LeRobot's
  action chunk equals our WoG sample's raw chunk, its is_pad equals our mask / future clamps, and its future frames
  equal our decoded frames at our clamped future rows;
- meta/stats.json carries the keys LeRobot's normalisation reads.
Prints one line per check; exits non-zero at the first disagreement.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

MEAN_TOL = 1.0  # mean |diff| on 0..255 between two decoders of the same lossy stream


def fail(msg: str) -> None:
    print(f"FAIL {msg}")
    sys.exit(1)


def to_u8(t: torch.Tensor) -> np.ndarray:
    """[3, H, W] float in [0, 1] (LeRobot's layout) -> [H, W, 3] uint8."""
    return (t.numpy().transpose(1, 2, 0) * 255.0).round().clip(0, 255).astype(np.uint8)


def check(root: Path, binary: str, n_random: int, backend: str) -> dict:
    name = root.name
    ds = LeRobotDataset(f"local/{name}", root=root, video_backend=backend)
    meta = ds.meta
    eps = meta.episodes
    n_ep = ds.num_episodes
    rng = np.random.default_rng(0)
    rows = set()
    for e in range(n_ep):
        rows.add(int(eps[e]["dataset_from_index"]))
        rows.add(int(eps[e]["dataset_to_index"]) - 1)
    rows |= set(rng.integers(0, ds.num_frames, n_random).tolist())
    if len(rows) > 200:  # big datasets: a spread of episode boundaries plus the random rows
        keep = sorted(rows)
        rows = set(keep[:: max(1, len(keep) // 200)]) | set(rng.integers(0, ds.num_frames, n_random).tolist())
    rows = sorted(rows)
    # LeRobot's clamped future rows (same rule as _get_query_indices) are dumped too, to compare frames there.
    stride, n_future, horizon = 4, 4, 16
    ep_of = np.asarray(ds.hf_dataset.data.table.column("episode_index").to_numpy())
    abs_index = np.asarray(ds.hf_dataset.data.table.column("index").to_numpy())
    fut_rows = set()
    for r in rows:
        e = int(ep_of[r])
        lo, hi = int(eps[e]["dataset_from_index"]), int(eps[e]["dataset_to_index"])
        for j in range(1, n_future + 1):
            fut_rows.add(max(lo, min(hi - 1, int(abs_index[r]) + j * stride)))
    all_rows = sorted(set(rows) | fut_rows)
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([binary, "dump", str(root), tmp, "--rows", ",".join(map(str, all_rows))],
                       check=True, stdout=subprocess.DEVNULL)
        ours = json.loads(Path(tmp, "meta.json").read_text())
        cols = {k: np.fromfile(Path(tmp, f"col_{k}.f32"), dtype="<f4").reshape(-1, d)
                for k, d in ours["columns"].items()}
        frames = {k: np.fromfile(Path(tmp, f"frames_{k}.u8"), dtype=np.uint8).reshape(len(all_rows), *s)
                  for k, s in ours["cameras"].items()}
    pos = {r: i for i, r in enumerate(all_rows)}

    # 1. Counts, tasks, episodes.
    if (ds.num_episodes, ds.num_frames) != (ours["num_episodes"], ours["num_frames"]):
        fail(f"{name}: LeRobot {ds.num_episodes} episodes/{ds.num_frames} frames, ours {ours['num_episodes']}/{ours['num_frames']}")
    if float(ds.fps) != float(ours["fps"]):
        fail(f"{name}: fps LeRobot {ds.fps}, ours {ours['fps']}")
    lr_tasks = [t for t, _ in sorted(meta.tasks["task_index"].items(), key=lambda kv: kv[1])]
    if lr_tasks != ours["tasks"]:
        fail(f"{name}: tasks LeRobot {lr_tasks}, ours {ours['tasks']}")
    for e in range(n_ep):
        le, oe = eps[e], ours["episodes"][e]
        got = (int(le["episode_index"]), int(le["length"]), int(le["dataset_from_index"]), int(le["dataset_to_index"]), list(le["tasks"]))
        want = (oe["index"], oe["length"], oe["from"], oe["to"], oe["tasks"])
        if got != want:
            fail(f"{name}: episode {e}: LeRobot {got}, ours {want}")
    print(f"ok {name}: {n_ep} episodes, {ds.num_frames} frames, fps {ds.fps}, {len(lr_tasks)} tasks, "
          f"cameras {meta.camera_keys} ({'video ' + str(meta.video_keys) if meta.video_keys else 'png'}): "
          f"counts, tasks, per-episode length/from/to/tasks equal")

    # 2. Every numeric column in full.
    table = ds.hf_dataset.data.table
    for k, ov in cols.items():
        if k not in table.column_names:
            fail(f"{name}: our column '{k}' is not in LeRobot's hf_dataset ({table.column_names})")
        lv = np.asarray(table.column(k).to_pylist(), dtype=np.float64).reshape(ov.shape)
        if not np.array_equal(lv.astype(np.float32), ov):
            bad = np.argwhere(lv.astype(np.float32) != ov)[0]
            fail(f"{name}: column '{k}' row {bad[0]}: LeRobot {lv[bad[0]]}, ours {ov[bad[0]]}")
    print(f"ok {name}: columns {sorted(cols)} equal over all {ds.num_frames} rows")

    # 3. Items at sampled rows: task, timestamp, indices, action, and decoded frames of every camera.
    worst = {k: 0.0 for k in frames}
    worst_max = {k: 0 for k in frames}
    for i, r in enumerate(rows):
        it = ds[r]
        if it["task"] != ours["instructions"][pos[r]]:
            fail(f"{name}: row {r}: task LeRobot '{it['task']}', ours '{ours['instructions'][pos[r]]}'")
        ts = float(it["timestamp"])
        if abs(ts - float(cols["timestamp"][r, 0])) > 1e-6 or abs(ts - int(it["frame_index"]) / ds.fps) > 1e-4:
            fail(f"{name}: row {r}: timestamp LeRobot {ts}, ours {cols['timestamp'][r, 0]}, frame_index {int(it['frame_index'])}")
        for k in ("frame_index", "episode_index", "index", "task_index"):
            if int(it[k]) != int(cols[k][r, 0]):
                fail(f"{name}: row {r}: {k} LeRobot {int(it[k])}, ours {int(cols[k][r, 0])}")
        if "action" in cols and not np.array_equal(it["action"].numpy().astype(np.float32).reshape(-1), cols["action"][r]):
            fail(f"{name}: row {r}: action LeRobot {it['action'].tolist()}, ours {cols['action'][r].tolist()}")
        for k in frames:
            lr = to_u8(it[k])
            if lr.shape != frames[k][pos[r]].shape:
                fail(f"{name}: row {r} {k}: LeRobot frame {lr.shape}, ours {frames[k][pos[r]].shape}")
            d = np.abs(lr.astype(int) - frames[k][pos[r]].astype(int))
            worst[k] = max(worst[k], float(d.mean()))
            worst_max[k] = max(worst_max[k], int(d.max()))
            tol = 0.0 if not meta.video_keys else MEAN_TOL
            if d.mean() > tol:
                fail(f"{name}: row {r} (episode {int(it['episode_index'])} frame {int(it['frame_index'])}) {k}: "
                     f"mean |LeRobot - ours| = {d.mean():.3f} > {tol}")
    print(f"ok {name}: {len(rows)} rows (every episode's first/last + random): task, timestamp, indices, action equal; "
          f"frames " + ", ".join(f"{k} mean|d| <= {worst[k]:.3f} (max px {worst_max[k]})" for k in frames))

    # 4. delta_timestamps: 4 future frames at stride 4 and a 16-step action chunk vs our WoG sample.
    fps = ds.fps
    dt = {k: [j * stride / fps for j in range(n_future + 1)] for k in meta.camera_keys}
    dt["action"] = [k / fps for k in range(horizon)]
    ds2 = LeRobotDataset(f"local/{name}", root=root, video_backend=backend, delta_timestamps=dt)
    n_pad = n_clamp = 0
    for r in rows[:: max(1, len(rows) // 60)]:
        it = ds2[r]
        s = ours["samples"][pos[r]]
        a = it["action"].numpy().astype(np.float32)
        if a.shape != (horizon, cols["action"].shape[1]):
            fail(f"{name}: row {r}: LeRobot action chunk {a.shape}")
        if not np.array_equal(a.reshape(-1), np.asarray(s["actions"], dtype=np.float32)):
            fail(f"{name}: row {r}: action chunk LeRobot {a.tolist()} != ours {s['actions']}")
        if (~it["action_is_pad"].numpy()).tolist() != s["action_mask"]:
            fail(f"{name}: row {r}: action_is_pad {it['action_is_pad'].tolist()}, our mask {s['action_mask']}")
        n_pad += int(it["action_is_pad"].sum())
        for k in meta.camera_keys:
            pad = it[f"{k}_is_pad"].numpy().tolist()
            if pad[0] or pad[1:] != s["future_clamped"]:
                fail(f"{name}: row {r} {k}: is_pad {pad}, our future clamps {s['future_clamped']}")
            n_clamp += sum(pad)
            v = it[k]
            if tuple(v.shape[:2]) != (n_future + 1, 3):
                fail(f"{name}: row {r} {k}: LeRobot frames {tuple(v.shape)}")
            for j, fr in enumerate([r] + s["future_rows"]):
                d = np.abs(to_u8(v[j]).astype(int) - frames[k][pos[fr]].astype(int)).mean()
                if d > (MEAN_TOL if meta.video_keys else 0.0):
                    fail(f"{name}: row {r} {k} future {j} (our row {fr}): mean |LeRobot - ours| = {d:.3f}")
    print(f"ok {name}: delta_timestamps (t, t+4, ..., t+16; 16-step chunk): chunks, pad masks ({n_pad} padded steps), "
          f"future clamps ({n_clamp} clamped) and future frames equal to our samples")

    # 5. stats.json keys LeRobot's normalisation reads.
    for k in ("action",) + tuple(meta.camera_keys):
        need = {"min", "max", "mean", "std"}
        if k not in meta.stats or not need <= set(meta.stats[k]):
            fail(f"{name}: stats.json '{k}' lacks {need - set(meta.stats.get(k, {}))}")
    print(f"ok {name}: stats.json: action {sorted(meta.stats['action'])}")
    return {"rows": len(rows), "worst": worst}


def write_lerobot(out: Path, vcodec: str) -> None:
    """A small dataset written by LeRobot 0.4.4 itself (LeRobotDataset.create + add_frame/save_episode/finalize)."""
    feats = {
        "observation.image": {"dtype": "video", "shape": (96, 128, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "g"]},
        "action": {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "g"]},
    }
    ds = LeRobotDataset.create(f"local/{out.name}", fps=20, features=feats, root=out, vcodec=vcodec)
    tasks = ["reach the red goal", "open the top drawer", "press the button from the top"]
    yy, xx = np.mgrid[0:96, 0:128]
    for e in range(5):
        n = 17 + (e * 7) % 13
        for i in range(n):
            img = np.stack([np.full_like(xx, 20 + 6 * i), 30 + xx * 150 // 128 + 10 * e, 50 + yy * 120 // 96], -1)
            ds.add_frame({
                "observation.image": img.astype(np.uint8),
                "observation.state": np.array([0.1 * e, 0.01 * i, -i, 0.5], np.float32),
                "action": np.array([e, 0.5 * i, np.sin(0.3 * i), -1.0 if i % 5 == 0 else 1.0], np.float32),
                "task": tasks[(2 * e) % 3],
            })
        ds.save_episode()
    ds.finalize()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("roots", nargs="*", type=Path)
    ap.add_argument("--bin", required=True, help="wog-data-compat binary")
    ap.add_argument("--write-rust", type=Path, help="write the Rust writer's h264/av1/png datasets here first")
    ap.add_argument("--write-lerobot", type=Path, help="write datasets with LeRobot's own writer (AV1, h264) here first")
    ap.add_argument("--random", type=int, default=40)
    ap.add_argument("--backend", default="torchcodec", help="LeRobot video backend (torchcodec, pyav)")
    args = ap.parse_args()
    import lerobot
    print(f"lerobot {lerobot.__version__}, torch {torch.__version__}, backend {args.backend}")
    roots = list(args.roots)
    if args.write_rust:
        for codec in ("h264", "av1", "png"):
            out = args.write_rust / f"rust_{codec}"
            if not (out / "meta/info.json").exists():
                subprocess.run([args.bin, "write", str(out), "--codec", codec], check=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            roots.insert(len(roots) - len(args.roots), out)
    if args.write_lerobot:
        for vcodec in ("libsvtav1", "h264"):
            out = args.write_lerobot / f"lerobot_{vcodec}"
            if not (out / "meta/info.json").exists():
                write_lerobot(out, vcodec)
            roots.insert(len(roots) - len(args.roots), out)
    for root in roots:
        check(root, args.bin, args.random, args.backend)
    print(f"OK: LeRobot loads all {len(roots)} datasets as our reader reads them")
    return 0


if __name__ == "__main__":
    sys.exit(main())
