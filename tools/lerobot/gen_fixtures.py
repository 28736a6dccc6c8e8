#!/usr/bin/env python
"""Tiny datasets written by LeRobot 0.4.4 itself (LeRobotDataset.create + add_frame/save_episode/finalize), with the
same content as tools/fixtures/gen_lerobot.py (3 episodes of 7/12/9 frames at 32x48, 2 tasks, the frame-encoding
pictures), so wog-data's fixture test reads them with the same checks. Committed under fixtures/lerobot/.

    HF_HUB_OFFLINE=1 /work/lerobot-venv/bin/python tools/lerobot/gen_fixtures.py fixtures/lerobot

v30_lerobot_h264: video dtype, libx264 (LeRobot's AV1 default, libsvtav1, refuses frames under 64 px), crf 18
instead of LeRobot's 30 (at crf 30 a 32x48 frame's grey level drifts by ~5, too close to its neighbours' 8-level
steps for the test to tell frames apart); everything else as LeRobot encodes;
v30_lerobot_png: use_videos=False, PNG images inside the parquet.
"""
import os
import shutil
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "fixtures"))

import numpy as np
from gen_lerobot import EP_TASK, FPS, H, KEY, LENGTHS, TASKS, W, action, frame, state
import lerobot.datasets.lerobot_dataset as lds
from lerobot.datasets.lerobot_dataset import LeRobotDataset

_encode = lds.encode_video_frames
lds.encode_video_frames = lambda *a, **k: _encode(*a, **{**k, "crf": 18})


def write(root: Path, video: bool) -> None:
    if root.exists():
        shutil.rmtree(root)
    feats = {
        KEY: {"dtype": "video" if video else "image", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["s0", "s1", "s2"]},
        "action": {"dtype": "float32", "shape": (4,), "names": ["a0", "a1", "a2", "a3"]},
    }
    ds = LeRobotDataset.create(f"local/{root.name}", fps=FPS, features=feats, root=root, use_videos=video,
                               vcodec="h264")
    for ep, n in enumerate(LENGTHS):
        for i in range(n):
            ds.add_frame({KEY: frame(ep, i), "observation.state": np.array(state(ep, i), np.float32),
                          "action": np.array(action(ep, i), np.float32), "task": TASKS[EP_TASK[ep]]})
        ds.save_episode()
    ds.finalize()
    print(f"wrote {root}")


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "fixtures/lerobot")
    write(out / "v30_lerobot_h264", video=True)
    write(out / "v30_lerobot_png", video=False)


if __name__ == "__main__":
    main()
