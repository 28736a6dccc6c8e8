#!/usr/bin/env python
"""Which part of the scene does a policy act on? Layouts recombined from training and held-out ones (issue 12's
diagnostics).

    MUJOCO_GL=egl .venvs/sim/bin/python sim/metaworld/counterfactual.py --checkpoint runs/reach/stage1 \\
        --task reach-v3 --episodes 40 --view workspace --out runs/reach/counterfactual

A goal task's layout is two positions, its object's and its goal's (rand_vec = [object xyz, goal xyz] for reach,
push and pick-place). With 20 demonstrations every training layout can be told from the others by its object
alone, so a policy may learn "this object → that goal" instead of reading the goal marker. Episode i pairs the
held-out layout i (MT1 seed 1) with training layout j = i mod --train-layouts (MT1 seed 0, the layouts gen_demos.py
records; the next one if a swap would put object and goal closer than MT1 ever draws them) and runs four recombinations of them, all from the same hand start:

- `held-out`: object i, goal i (the usual evaluation);
- `new object, trained goal`: object i, goal j — a goal the policy was shown, beside an object it was not;
- `trained object, new goal`: object j, goal i — the object of a training layout, beside a goal it was not;
- `training layout`: object j, goal j (how well it fits its own demonstrations).

Per episode: success; the closest approach to the shown goal; and the closest approach to goal j, the goal
that went with object j in training ("the memorised goal"; for reach the hand's, for push / pick-place the
object's). A policy that reads the goal succeeds on `new object, trained goal` about as often as on `training
layout`; one that keys on the object goes towards goal j in `trained object, new goal` instead of goal i.

With --data (the policy's training dataset), also: does the policy see at evaluation what it was trained on? For
each training episode, the first chunk the policy returns from the episode's first frame as the dataset stores it
(decoded from its video) and as the simulator renders it now, each scored against the recorded expert chunk
(mean squared error over xyz, robot units) beside the dataset-mean action; and how far the two frames differ.

Serves --checkpoint with `wog serve` (as bench_sim does) and talks to it through the unmodified openpi client.
Writes <out>/counterfactual.json (every episode) and <out>/counterfactual.md (rates with Wilson 95 % intervals,
paired differences with bootstrap intervals over layouts).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import bench_sim  # noqa: E402
import eval as mw_eval  # noqa: E402
import simlib  # noqa: E402
import stats  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
CONDITIONS = ("held-out", "new object, trained goal", "trained object, new goal", "training layout")
SUCCESS_RADIUS = 0.05  # metres: Meta-World's reach / push / pick-place success distance
def compatible(vi: np.ndarray, vj: np.ndarray) -> bool:
    """Whether layouts vi and vj ([object, goal]) can swap objects: every recombination is a layout MT1 could draw."""
    return all(simlib.drawable(o, g) for o, g in ((vi[:3], vj[3:]), (vj[:3], vi[3:]), (vi[:3], vi[3:]), (vj[:3], vj[3:])))


def partner(vi: np.ndarray, train_vecs: list[np.ndarray], start: int) -> int:
    """The first training layout from `start` on (cyclically) whose recombinations with vi are all valid."""
    n = len(train_vecs)
    for k in range(n):
        j = (start + k) % n
        if compatible(vi, train_vecs[j]):
            return j
    raise SystemExit("error: no training layout can swap objects with this held-out layout")


def tracked_point(task: str, obs: np.ndarray) -> np.ndarray:
    """The point Meta-World's success distance measures: the hand for reach, the object otherwise."""
    return obs[0:3] if task.startswith("reach") else obs[4:7]


def episode(env, client, task, instruction, layout, memorised_goal, execute) -> dict:
    """One closed-loop episode as eval.py runs it, also tracking the closest approach to `memorised_goal`."""
    closest_mem = [np.inf]

    def watch(obs):
        closest_mem[0] = min(closest_mem[0], float(np.linalg.norm(tracked_point(task, obs) - memorised_goal)))

    ep = mw_eval.run_policy_episode(env, client, instruction, layout, execute, False, False, on_step=watch)
    return {"success": ep["success"], "steps": ep["steps"], "closest": ep["closest"],
            "closest_to_memorised": round(closest_mem[0], 4)}


def first_frames(data: Path, task: str, episodes: int) -> list[tuple[np.ndarray, np.ndarray, tuple[int, int]]]:
    """(first decoded frame [H, W, 3] uint8, first 16 recorded actions [16, 4], (MT1 seed, layout) it was
    recorded on) of each of the first `episodes` episodes of `task` in the LeRobot v3.0 dataset `data` that
    gen_demos.py wrote (one task or several: its expert_success.json says which episode is which layout)."""
    import av
    import pyarrow.parquet as pq

    info = json.loads((data / "expert_success.json").read_text())
    if task not in info["tasks"]:
        raise SystemExit(f"error: {data} has no {task} demos (it has {', '.join(info['tasks'])})")
    if info.get("start_jitter") or info.get("object_cycle"):
        raise SystemExit(f"error: {data} was recorded from jittered starts or recombined layouts: a fresh render "
                         "of the MT1 layout is not its first frame")
    recorded = info["tasks"][task]["episodes"][:episodes]
    meta = pq.read_table(sorted(data.glob("meta/episodes/*/*.parquet"))).to_pydict()
    row = {ep: i for i, ep in enumerate(meta["episode_index"])}
    fps = json.loads((data / "meta/info.json").read_text())["fps"]
    rows = pq.read_table(sorted(data.glob("data/*/*.parquet")), columns=["index", "action"]).to_pydict()
    action = dict(zip(rows["index"], rows["action"]))
    # where each episode's first frame sits: (video chunk, file) and the frame's position in that file
    at = [((meta["videos/observation.image/chunk_index"][i], meta["videos/observation.image/file_index"][i]),
           round(meta["videos/observation.image/from_timestamp"][i] * fps)) for i in (row[e["episode_index"]] for e in recorded)]
    frames: dict[tuple[tuple[int, int], int], np.ndarray] = {}
    for key in sorted({k for k, _ in at}):
        wanted = {n for k, n in at if k == key}
        last = max(wanted)
        with av.open(str(data / f"videos/observation.image/chunk-{key[0]:03d}/file-{key[1]:03d}.mp4")) as c:
            for n, f in enumerate(c.decode(video=0)):  # decoded in order, only the first frames kept
                if n in wanted:
                    frames[key, n] = f.to_ndarray(format="rgb24")
                if n >= last:
                    break
    out = []
    for e, spot in zip(recorded, at):
        start = meta["dataset_from_index"][row[e["episode_index"]]]
        acts = np.asarray([action[start + k] for k in range(16)], dtype=np.float32)
        out.append((frames[spot], acts, (e["seed"], e["layout"])))
    return out


def frame_check(env, client, task: str, instruction: str, data: Path, n: int) -> dict:
    """The first chunk from each of `task`'s first `n` training episodes' stored (decoded) and rendered first
    frame, against the expert's recorded chunk."""
    stored = first_frames(data, task, n)
    mean_action = np.mean(np.concatenate([a for _, a, _ in stored]), axis=0)
    out = {"decoded": [], "rendered": [], "mean_action": [], "pixel_mean_abs": [], "pixel_max_abs": []}
    for frame, expert, (seed, layout) in stored:
        render, obs = env.reset(simlib.layouts(task, seed)[layout])
        for name, img in (("decoded", frame), ("rendered", render)):
            a = np.asarray(client.infer({"observation/image": img, "observation/state": simlib.proprio(obs),
                                         "prompt": instruction})["actions"])[:len(expert)]
            out[name].append(float(np.mean((a[:, :3] - expert[:, :3]) ** 2)))
        out["mean_action"].append(float(np.mean((mean_action[:3] - expert[:, :3]) ** 2)))
        d = np.abs(frame.astype(int) - render.astype(int))
        out["pixel_mean_abs"].append(float(d.mean()))
        out["pixel_max_abs"].append(int(d.max()))
    return out


def frame_table(fc: dict) -> str:
    m = {k: float(np.mean(v)) for k, v in fc.items()}
    return "\n".join([
        "", f"Training episodes' first frames ({len(fc['decoded'])} episodes): the first chunk against the expert's "
        "(MSE over xyz, robot units)", "",
        "| frame the policy is given | chunk MSE |", "|---|---|",
        f"| as the dataset stores it (decoded video; what training saw) | {m['decoded']:.4f} |",
        f"| as the simulator renders it (what evaluation sends) | {m['rendered']:.4f} |",
        f"| (the mean first chunk of the training episodes, for scale) | {m['mean_action']:.4f} |", "",
        f"The two frames differ by {m['pixel_mean_abs']:.2f} grey levels on average, up to "
        f"{max(fc['pixel_max_abs'])}.", ""])


def table(res: dict, n: int) -> str:
    eps = res["episodes"]
    lines = [f"# Counterfactual layouts: {res['task']}, {n} episodes a condition",
             "",
             f"Checkpoint `{res['checkpoint']}`; held-out layouts MT1 seed {res['eval_seed']} 0–{n - 1}, each paired "
             f"with a training layout (i mod {res['train_layouts']}, or the next one whose object can swap; MT1 seed "
             f"{res['train_seed']}).",
             "",
             "| condition | success [95 %] | median closest to the shown goal, cm | came within 5 cm of the memorised goal |",
             "|---|---|---|---|"]
    for c in CONDITIONS:
        s = [e["success"] for e in eps[c]]
        k = int(sum(s))
        lo, hi = simlib.wilson_interval(k, n)
        med = 100 * float(np.median([e["closest"] for e in eps[c]]))
        mem = sum(e["closest_to_memorised"] < SUCCESS_RADIUS for e in eps[c])
        lines.append(f"| {c} | {k}/{n}, {100 * k / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] | {med:.1f} | {mem}/{n} |")
    lines += ["", "Paired differences (bootstrap over layouts, 95 %):", ""]
    for a, b in (("new object, trained goal", "training layout"), ("held-out", "trained object, new goal"),
                 ("new object, trained goal", "held-out")):
        d, lo, hi = stats.paired_difference([np.array([[e["success"] for e in eps[a]]], dtype=float)],
                                            [np.array([[e["success"] for e in eps[b]]], dtype=float)])
        lines.append(f"- {a} − {b}: {d:+.1f} [{lo:+.1f}, {hi:+.1f}] points")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--task", default="reach-v3", choices=("reach-v3", "push-v3", "pick-place-v3"))
    ap.add_argument("--episodes", type=int, default=40, help="held-out layouts (each runs in all four conditions)")
    ap.add_argument("--train-layouts", type=int, default=20, help="how many training layouts the demos used")
    ap.add_argument("--train-seed", type=int, default=0)
    ap.add_argument("--eval-seed", type=int, default=simlib.EVAL_SEED)
    ap.add_argument("--view", default=simlib.DEFAULT_VIEW, choices=sorted(simlib.VIEWS))
    ap.add_argument("--size", type=int, default=simlib.IMAGE_SIZE)
    ap.add_argument("--execute", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1, help="libtorch threads of the server")
    ap.add_argument("--wog", default=None, help="the wog binary (default: target/debug/wog)")
    ap.add_argument("--data", type=Path, default=None,
                    help="the policy's training dataset: also compare its stored first frames with fresh renders")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    wog = args.wog or str(Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "debug" / "wog")
    train = simlib.layouts(args.task, args.train_seed)
    held = simlib.layouts(args.task, args.eval_seed)
    if args.train_layouts > len(train) or args.episodes > len(held):
        print(f"error: MT1 has {len(train)} layouts a seed", file=sys.stderr)
        return 2
    instruction = dict(simlib.resolve_tasks(args.task))[args.task]
    args.out.mkdir(parents=True, exist_ok=True)
    with bench_sim.serving(wog, args.checkpoint, args.out / "serve.log", args.threads) as port:
        client = mw_eval.connect("127.0.0.1", port, 180.0)
        env = simlib.EpisodeEnv(args.task, size=args.size, view_name=args.view)
        res = {"task": args.task, "checkpoint": str(args.checkpoint), "train_seed": args.train_seed,
               "eval_seed": args.eval_seed, "train_layouts": args.train_layouts, "view": args.view,
               "episodes": {c: [] for c in CONDITIONS}}
        if args.data is not None:
            res["frame_check"] = frame_check(env, client, args.task, instruction, args.data, args.train_layouts)
            print(frame_table(res["frame_check"]), flush=True)
        t0 = time.perf_counter()
        train_vecs = [simlib.layout_vec(t) for t in train[:args.train_layouts]]
        for i in range(args.episodes):
            vi = simlib.layout_vec(held[i])
            if vi.shape != (6,):
                print(f"error: {args.task}'s layouts are not [object, goal] (rand_vec of {vi.shape[0]})", file=sys.stderr)
                return 2
            j = partner(vi, train_vecs, i % args.train_layouts)
            vj = train_vecs[j]
            lays = {"held-out": (vi[:3], vi[3:]), "new object, trained goal": (vi[:3], vj[3:]),
                    "trained object, new goal": (vj[:3], vi[3:]), "training layout": (vj[:3], vj[3:])}
            for c, (obj, goal) in lays.items():
                ep = episode(env, client, args.task, instruction, simlib.recombined(held[i], obj, goal), vj[3:], args.execute)
                res["episodes"][c].append({"layout": i, "train_layout": j, **ep})
            bench_sim.log(f"layout {i + 1}/{args.episodes}: " + ", ".join(
                f"{c} {'ok' if res['episodes'][c][-1]['success'] else '-'}" for c in CONDITIONS)
                + f" ({time.perf_counter() - t0:.0f} s)")
        env.close()
    (args.out / "counterfactual.json").write_text(json.dumps(res, indent=1))
    md = table(res, args.episodes) + (frame_table(res["frame_check"]) if "frame_check" in res else "")
    (args.out / "counterfactual.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
