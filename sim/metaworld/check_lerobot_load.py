#!/usr/bin/env python
"""Run by hand: loads a gen_demos.py dataset with LeRobot 0.4.4's own LeRobotDataset and checks it.

Not part of CI (LeRobot pulls ~8 GB of CUDA torch). A throwaway venv that reuses the project's torch:

    python3 -m venv /tmp/lrvenv
    echo /work/main/.venv/lib/python3.11/site-packages > /tmp/lrvenv/lib/python3.11/site-packages/zz_torch.pth
    /tmp/lrvenv/bin/pip install --no-deps lerobot==0.4.4 torchvision==0.28.0 torchcodec "accelerate<2" psutil safetensors
    /tmp/lrvenv/bin/pip install "datasets>=4,<5" "huggingface-hub<0.36" "pandas<3" jsonlines draccus==0.10.0 \
        "packaging<26" termcolor deepdiff "av>=15,<16" einops "imageio<3"
    HF_HUB_OFFLINE=1 /tmp/lrvenv/bin/python sim/metaworld/check_lerobot_load.py /work/data/metaworld10

Checks: episode/frame/task counts against info.json; every sampled item's keys, shapes, dtypes,
task string and timestamp; each sampled frame LeRobot decodes (torchcodec, timestamp-based
seeking) equals the frame PyAV decodes at the same row of the concatenated mp4 (so from_timestamp
and the per-frame timestamps line up across episode boundaries); delta_timestamps for future
frames (t+4, t+8, t+12, t+16 steps) resolve; the stats carry LeRobot's keys.
"""

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import av
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main() -> int:
    root = Path(sys.argv[1])
    n_check = int(sys.argv[2]) if len(sys.argv) > 2 else 40
    info = json.loads((root / "meta/info.json").read_text())
    ds = LeRobotDataset("local/metaworld", root=root, video_backend="torchcodec")
    assert ds.num_episodes == info["total_episodes"], (ds.num_episodes, info["total_episodes"])
    assert ds.num_frames == info["total_frames"]
    assert len(ds.meta.tasks) == info["total_tasks"]
    print(f"LeRobotDataset: {ds.num_episodes} episodes, {ds.num_frames} frames, {len(ds.meta.tasks)} tasks, fps {ds.fps}")

    # All frames of the (first) mp4 decoded by PyAV, in order.
    vpath = root / "videos/observation.image/chunk-000/file-000.mp4"
    with av.open(str(vpath)) as c:
        pyav = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    ep = ds.meta.episodes
    first_ep = [i for i in range(ds.num_episodes) if ep[i]["videos/observation.image/file_index"] == 0]
    rows_in_file = sum(ep[i]["length"] for i in first_ep)
    assert len(pyav) == rows_in_file, (len(pyav), rows_in_file)

    rng = np.random.default_rng(0)
    idx = sorted(set([0, rows_in_file - 1] + [int(ep[i]["dataset_from_index"]) for i in first_ep[:5]]
                     + [int(ep[i]["dataset_to_index"]) - 1 for i in first_ep[:5]]
                     + rng.integers(0, rows_in_file, n_check).tolist()))
    worst = 0.0
    for i in idx:
        it = ds[i]
        img = (it["observation.image"].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
        assert img.shape == (128, 128, 3)
        err = np.abs(img.astype(int) - pyav[i].astype(int)).mean()
        worst = max(worst, err)
        assert err < 1.0, f"row {i}: LeRobot's frame differs from PyAV's frame at that row (mean abs {err:.2f})"
        assert it["observation.state"].shape == (4,) and it["action"].shape == (4,)
        e = int(it["episode_index"])
        assert abs(float(it["timestamp"]) - int(it["frame_index"]) / ds.fps) < 1e-5
        assert it["task"] == ep[e]["tasks"][0]
    print(f"{len(idx)} rows: LeRobot (torchcodec) frames == PyAV frames at the same row (worst mean abs {worst:.3f})")

    dt = {"observation.image": [0.0, 4 / ds.fps, 8 / ds.fps, 12 / ds.fps, 16 / ds.fps]}
    ds2 = LeRobotDataset("local/metaworld", root=root, video_backend="torchcodec", delta_timestamps=dt)
    it = ds2[5]
    assert it["observation.image"].shape == (5, 3, 128, 128), it["observation.image"].shape
    print("delta_timestamps future frames:", tuple(it["observation.image"].shape), "pad mask", it["observation.image_is_pad"].tolist())
    assert set(ds.meta.stats["action"]) >= {"min", "max", "mean", "std", "count", "q01", "q99"}
    print("stats keys:", sorted(ds.meta.stats["action"]))
    print("OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
