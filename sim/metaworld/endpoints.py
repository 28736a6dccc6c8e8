"""Where the episodes of an evaluation ended (issue 12's failure analysis), from eval.py's results.json.

    .venvs/sim/bin/python sim/metaworld/endpoints.py RUN/eval/results.json [--condition none]

Per task: successes, the median closest distance Meta-World measured to the target over an episode
(`obj_to_target`), and for the failed episodes the final error of the point that must reach the goal (the hand for
reach, the object for push / pick-place) split in the `corner4` camera's frame into the part across the viewing ray
(what the image shows: a pixel offset) and the part along it (depth, which one view shows only through size,
occlusion and perspective cues) — a policy that finds the goal in the image but not its depth fails with a small
across-ray and a large along-ray error —, and how far the puck moved and how far the hand
ended from it (a policy that never fetches the object leaves it where it was).

`--depth-bound` adds, per goal task, how often the best guess from the goal's pixel alone (the mean of the goals
from 38 other layout seeds that project within half a pixel, at 128 px of the full view) lands within 5 cm:
the success a policy that localises the goal perfectly in the image but cannot see depth would have if it went there.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from functools import lru_cache
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import simlib  # noqa: E402

GOAL_POINT = {"reach-v3": "hand", "push-v3": "object", "pick-place-v3": "object"}


@lru_cache(maxsize=None)
def camera_frame(task: str) -> tuple[np.ndarray, np.ndarray, float]:
    """(position, rotation [3,3] with the camera's x right, y up, -z along the view, fovy in degrees) of corner4."""
    env = simlib.make_env(task)
    env.set_task(simlib.layouts(task, simlib.EVAL_SEED)[0])
    env.reset()
    m, d = env.model, env.data
    cid = simlib.mujoco.mj_name2id(m, simlib.mujoco.mjtObj.mjOBJ_CAMERA, simlib.CAMERA)
    simlib.mujoco.mj_forward(m, d)
    out = d.cam_xpos[cid].copy(), d.cam_xmat[cid].reshape(3, 3).copy(), float(m.cam_fovy[cid])
    env.close()
    return out


def split_error(point: np.ndarray, goal: np.ndarray, cam_pos: np.ndarray) -> tuple[float, float]:
    """|point - goal| split into (across the camera's ray through the goal, along it), metres."""
    ray = goal - cam_pos
    ray /= np.linalg.norm(ray)
    e = point - goal
    along = float(abs(e @ ray))
    return float(np.linalg.norm(e - (e @ ray) * ray)), along


def depth_bound(task: str, seeds=range(2, 40), px: float = 0.5) -> tuple[float, int]:
    """Share of goals whose pixel-only best guess is within 5 cm (leave-one-out), and the number of goals judged."""
    pos, rot, fovy = camera_frame(task)
    env = simlib.make_env(task)
    goals = []
    for seed in seeds:
        for lay in simlib.layouts(task, seed):
            env.set_task(lay)
            obs, _ = env.reset()
            goals.append(np.asarray(obs[36:39], dtype=float))
    env.close()
    g = np.stack(goals)
    c = (g - pos) @ rot
    f = (simlib.IMAGE_SIZE / 2) / np.tan(np.deg2rad(fovy) / 2)
    uv = np.stack([f * c[:, 0] / -c[:, 2], f * c[:, 1] / -c[:, 2]], 1)
    ok = []
    for i in range(len(g)):
        near = np.linalg.norm(uv - uv[i], axis=1) < px
        near[i] = False
        if near.sum() >= 3:
            ok.append(np.linalg.norm(g[near].mean(0) - g[i]) < 0.05)
    return float(np.mean(ok)), len(ok)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", type=Path, nargs="+", help="eval.py results.json files (pooled)")
    ap.add_argument("--condition", default="none")
    ap.add_argument("--depth-bound", action="store_true")
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    rows: dict[str, list[tuple[bool, dict]]] = {}
    for p in args.results:
        cond = json.loads(p.read_text())["conditions"].get(args.condition)
        if cond is None:
            print(f"error: {p}: no condition {args.condition!r}", file=sys.stderr)
            return 2
        for task, t in cond["tasks"].items():
            if "per_episode_end" not in t:
                print(f"error: {p}: {task} has no per_episode_end (an eval.py from before it was recorded)", file=sys.stderr)
                return 2
            rows.setdefault(task, []).extend(zip(t["per_episode"], t["per_episode_end"]))
    print("| task | success | median closest to target, cm | failed: median error across the ray, cm | "
          "failed: median error along the ray (depth), cm | failed: median object moved, cm | "
          "failed: median hand to object, cm |" + (" pixel-only success bound |" if args.depth_bound else ""))
    print("|---|---|---|---|---|---|---|" + ("---|" if args.depth_bound else ""))
    for task, eps in rows.items():
        k, n = sum(s for s, _ in eps), len(eps)
        closest = [e["closest"] for _, e in eps if e["closest"] is not None]
        cells = [task, f"{k}/{n}", f"{100 * np.median(closest):.1f}" if closest else "–"]
        if task in GOAL_POINT:
            pos, _, _ = camera_frame(task)  # fixed in the world: the camera does not move with the layout
            errs = [split_error(np.array(e[GOAL_POINT[task]]), np.array(e["goal"]), pos) for s, e in eps if not s]
            failed = [e for s, e in eps if not s]
            moved = [np.linalg.norm(np.subtract(e["object"], e["object_start"])) for e in failed if "object_start" in e]
            reach = [np.linalg.norm(np.subtract(e["hand"], e["object"])) for e in failed]
            med = lambda xs: f"{100 * np.median(xs):.1f}" if xs else "–"
            cells += [med([a for a, _ in errs]), med([b for _, b in errs]),
                      med(moved), med(reach)]
            if args.depth_bound:
                b, m = depth_bound(task)
                cells.append(f"{100 * b:.0f} % ({m} goals)")
        else:
            cells += ["", "", "", ""] + ([""] if args.depth_bound else [])
        print("| " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
