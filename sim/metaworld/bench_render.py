#!/usr/bin/env python
"""Benchmark (not a test): ms per rendered frame and per physics step on this machine.

    MUJOCO_GL=egl .venvs/sim/bin/python sim/metaworld/bench_render.py [--tasks ...] [--frames 200]

For each task: the scripted expert runs from MT1 seed-0 layouts; every step is timed for physics
(env.step) and for rendering with our settings (corner4, 128 px, no shadows/reflections/MSAA,
180 deg rotation included); a few frames with MuJoCo's defaults (4x MSAA, 4096^2 shadow map,
shadows and reflections on) are timed for comparison. Wall time depends on what else runs on the
machine; the process CPU time per frame (llvmpipe's render threads included) much less so. Prints a markdown table and JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import simlib  # noqa: E402


def default_render_ms(task: str, frames: int, size: int) -> float:
    """MuJoCo's default visual quality (as gymnasium's renderer uses it): MSAA 4x, shadows, reflections."""
    env = simlib.make_env(task)
    env.set_task(simlib.layouts(task, simlib.TRAIN_SEED)[0])
    env.reset()
    r = mujoco.Renderer(env.model, height=size, width=size)
    r.update_scene(env.data, camera=simlib.CAMERA)
    r.render()  # warm-up
    t0 = time.perf_counter()
    for _ in range(frames):
        r.update_scene(env.data, camera=simlib.CAMERA)
        r.render()
    dt = (time.perf_counter() - t0) / frames
    r.close()
    env.close()
    return 1000 * dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default=None)
    ap.add_argument("--frames", type=int, default=200, help="timed frames per task (over expert episodes)")
    ap.add_argument("--default-frames", type=int, default=10, help="timed frames at MuJoCo's default quality")
    ap.add_argument("--size", type=int, default=simlib.IMAGE_SIZE)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    tasks = simlib.resolve_tasks(args.tasks)
    rows = []
    for task, _ in tasks:
        env = simlib.EpisodeEnv(task, size=args.size)
        pol = simlib.expert_policy(task)
        lays = simlib.layouts(task, simlib.TRAIN_SEED)
        env.render()  # warm-up (GL context, textures)
        render_t, cpu_t, step_t, n, li = [], [], [], 0, 0
        while n < args.frames:
            _, obs = env.reset(lays[li % len(lays)])
            li += 1
            for _ in range(env.max_steps):
                t0 = time.perf_counter()
                obs, _, _, trunc, info = env.step(pol.get_action(obs))
                t1 = time.perf_counter()
                c1 = time.process_time()
                env.render()
                t2 = time.perf_counter()
                cpu_t.append(time.process_time() - c1)
                step_t.append(t1 - t0)
                render_t.append(t2 - t1)
                n += 1
                if n >= args.frames or trunc or info["success"] > 0.5:
                    break
        env.close()
        dflt = default_render_ms(task, args.default_frames, args.size) if args.default_frames else None
        rows.append(
            {
                "task": task,
                "render_ms_median": 1000 * float(np.median(render_t)),
                "render_ms_mean": 1000 * float(np.mean(render_t)),
                "render_cpu_ms_mean": 1000 * float(np.mean(cpu_t)),
                "step_ms_median": 1000 * float(np.median(step_t)),
                "default_quality_render_ms": dflt,
                "frames": n,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    print()
    print("| task | render ms/frame (median wall) | mean wall | CPU ms/frame (all threads) | physics ms/step | default-quality render ms |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        d = f"{r['default_quality_render_ms']:.1f}" if r["default_quality_render_ms"] is not None else "-"
        print(f"| {r['task']} | {r['render_ms_median']:.2f} | {r['render_ms_mean']:.2f} | {r['render_cpu_ms_mean']:.2f} | {r['step_ms_median']:.2f} | {d} |")
    med = float(np.median([r["render_ms_median"] for r in rows]))
    print(f"\nall tasks: median render {med:.2f} ms/frame at {args.size} px")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
