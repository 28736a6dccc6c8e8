#!/usr/bin/env python
"""LeRobot 0.4.4's LeRobotDataset + torch DataLoader throughput, the same samples as our wog-data-bench loader.

Each sample: the current frame and 4 future frames at stride 4 (delta_timestamps 0, 4, 8, 12, 16 steps) and a
16-step action chunk, so 5 decoded frames per sample; shuffled; batch 32; 2 DataLoader workers (our loader's
worker threads). Run by hand (venv from tools/lerobot/setup_venv.sh):

    HF_HUB_OFFLINE=1 /work/lerobot-venv/bin/python tools/lerobot/bench_lerobot.py /work/data/metaworld10 \
        --batches 40 --batch-size 32 --workers 2
"""

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("root", type=Path)
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--backend", default="torchcodec")
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--future", type=int, default=4)
    ap.add_argument("--stride", type=int, default=4)
    args = ap.parse_args()
    torch.manual_seed(0)
    probe = LeRobotDataset("local/bench", root=args.root, video_backend=args.backend)
    fps = probe.fps
    dt = {k: [j * args.stride / fps for j in range(args.future + 1)] for k in probe.meta.camera_keys}
    dt["action"] = [k / fps for k in range(args.horizon)]
    ds = LeRobotDataset("local/bench", root=args.root, video_backend=args.backend, delta_timestamps=dt)
    frames_per_sample = (args.future + 1) * len(probe.meta.camera_keys)
    print(f"lerobot: {ds.num_episodes} episodes, {ds.num_frames} frames, fps {fps}, cameras {probe.meta.camera_keys}, "
          f"backend {args.backend}, torch threads {torch.get_num_threads()}")
    loader = torch.utils.data.DataLoader(
        ds, batch_size=args.batch_size, shuffle=True, num_workers=args.workers,
        generator=torch.Generator().manual_seed(0), persistent_workers=args.workers > 0,
        prefetch_factor=4 if args.workers > 0 else None,
    )
    it = iter(loader)
    t0 = time.perf_counter()
    b = next(it)  # worker start-up + first batch
    first = time.perf_counter() - t0
    assert tuple(b["action"].shape) == (args.batch_size, args.horizon, b["action"].shape[-1]), b["action"].shape
    k = probe.meta.camera_keys[0]
    assert tuple(b[k].shape[:2]) == (args.batch_size, args.future + 1), b[k].shape
    t = time.perf_counter()
    for _ in range(args.batches):
        next(it)
    el = time.perf_counter() - t
    bps = args.batches / el
    print(f"first batch (worker start-up) {first:.1f}s")
    print(f"DataLoader batch {args.batch_size}, {args.workers} workers: {bps:.2f} batches/s, "
          f"{bps * args.batch_size:.0f} samples/s, {bps * args.batch_size * frames_per_sample:.0f} decoded frames/s")
    # Single process, one item at a time (no DataLoader), after the DataLoader: LeRobot's decoder cache must not be
    # filled in the parent before workers fork (torchcodec then fails in the workers). 1 torch thread, as in a
    # DataLoader worker (torch's default of one thread per core makes torch.stack spin on a loaded machine).
    del it, loader
    torch.set_num_threads(1)
    t = time.perf_counter()
    g = torch.Generator().manual_seed(1)
    n_items = 64
    for i in torch.randint(0, len(ds), (n_items,), generator=g).tolist():
        ds[i]
    item_s = (time.perf_counter() - t) / n_items
    print(f"single process: {1 / item_s:.1f} samples/s, {frames_per_sample / item_s:.0f} decoded frames/s")


if __name__ == "__main__":
    main()
