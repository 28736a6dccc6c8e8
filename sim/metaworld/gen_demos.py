#!/usr/bin/env python
"""Scripted-expert demonstrations on Meta-World v3, written as a LeRobot v3.0 dataset (h264).

    MUJOCO_GL=egl .venvs/sim/bin/python sim/metaworld/gen_demos.py --out /work/data/metaworld10
    ... --tasks reach-v3,push-v3 --episodes 2 --out /tmp/demo

For each task (default: the 10-task suite marked in tasks.toml) the scripted expert from
`metaworld.policies` runs on the MT1 layouts of --seed (default 0, the training layouts; the
evaluation layouts are seed 1 and are never used here). Only successful episodes are kept; an
episode succeeds at the first step with info["success"] (or fails at the 500-step cap), and its recording
goes on for --hold more expert steps (default 0: it ends at the success step). Held frames show a policy the
states around the goal that it reaches a little short or late: a privileged-state MLP (state_oracle.py) on 20
demos per task went from 86.0 to 99.0 % on held-out layouts with 30 of them (reach 35 → 100 %); the RGB policies
at 3000 steps did worse with them (vanilla 56 → 46 %, RESULTS.md, issue 12), so the default stays 0. If the
50 layouts of --seed yield fewer than --episodes successes (door-open's expert fails a few),
layouts are drawn from further seeds --seed + 1000, + 2000, ... (never the eval seed) to fill up;
which (seed, layout) every episode came from is recorded in expert_success.json.

Dataset features (fps 80, Meta-World's control rate):
  observation.image               video 128x128x3 (--size), corner4 camera rotated 180 deg (--view: its window), no shadows
  observation.images.wrist        video, with --wrist: the second camera (simlib.WRIST_CAMERA, fixed to the hand)
  observation.state               float32 [4]  hand xyz + gripper opening (obs[:4]) -- the policy input
  observation.environment_state   float32 [39] full Meta-World observation (privileged; analysis only)
  action                          float32 [4]  xyz delta + gripper effort, clipped to [-1, 1]
  timestamp, frame_index, episode_index, index, task_index  (LeRobot defaults)
Frame t holds the observation before action t; frame `success_step - 1` (expert_success.json) is the one whose
action first succeeded, the --hold frames after it keep the expert acting.

The experts start every episode from one home pose and go nearly straight to their target, so the hand's position
alone tells where the goal lies in every frame but the first few. `--start-jitter M` first moves the hand, unrecorded,
to a start within M metres of home on each axis (seeded per layout), and records the expert from there. Measured on
reach alone (20 demos, RESULTS.md, issue 12, nineteenth session): M = 0.08 made the held-out policy worse (5/40
against 15/40), so the default stays 0.

Also writes <out>/expert_success.json: per task the expert's success rate on the layouts tried,
episodes kept, steps, and generation time.

Action-free videos (issue 13, the human-video path): `--action-free` writes the same expert rollouts without
the `action` feature (and without `observation.state`, which a human video has no analogue of), so a trainer
cannot supervise actions from them even by mistake: the mixture marks the dataset `has_actions = false` and
it trains the condition loss only. Record them on layouts of their own (`--seed 2`: not the demos' 0, never the
evaluation's 1) and, like human videos that differ from the robot's view, optionally under a visual change
(`--shift lighting`, `table`, `camera` or a `+` combination, sim/metaworld/simlib.py):

    ... gen_demos.py --out /work/data/mw-videos --episodes 50 --seed 2 --action-free --shift lighting
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import simlib  # noqa: E402
from lerobot_v3 import DatasetWriteError, LeRobotV3Writer  # noqa: E402

FEATURES = {
    "observation.image": {
        "dtype": "video",
        "shape": [simlib.IMAGE_SIZE, simlib.IMAGE_SIZE, 3],
        "names": ["height", "width", "channels"],
    },
    "observation.state": {
        "dtype": "float32",
        "shape": [simlib.STATE_DIM],
        "names": ["hand_x", "hand_y", "hand_z", "gripper_opening"],
    },
    "observation.environment_state": {"dtype": "float32", "shape": [simlib.ENV_STATE_DIM], "names": None},
    "action": {"dtype": "float32", "shape": [simlib.ACTION_DIM], "names": ["dx", "dy", "dz", "gripper"]},
}


def features(action_free: bool, size: int = simlib.IMAGE_SIZE, wrist: bool = False) -> dict:
    """The dataset's features: all of FEATURES, or for action-free videos the image and the privileged state only;
    the image `size` px square; with `wrist`, the second camera (simlib.WRIST_KEY) beside it."""
    out = {k: dict(v) for k, v in FEATURES.items() if not action_free or k not in ("action", "observation.state")}
    out["observation.image"]["shape"] = [size, size, 3]
    if wrist:
        out[simlib.WRIST_KEY] = dict(FEATURES["observation.image"], shape=[size, size, 3])
    return out


def move_hand(env: simlib.EpisodeEnv, obs: np.ndarray, target: np.ndarray, gripper: float, max_steps: int = 40):
    """Drives the hand toward `target` (xyz, m) with a proportional controller, unrecorded; returns the last obs."""
    for _ in range(max_steps):
        delta = target - obs[:3]
        if np.linalg.norm(delta) < 0.005:
            break
        # An action of 1 moves the mocap 1 cm (Meta-World's action_scale 1/100): close half the gap a step.
        a = np.concatenate([np.clip(50.0 * delta, -1.0, 1.0), [gripper]]).astype(np.float32)
        obs, _, _, _, _ = env.step(a)
    return obs


def start_target(rng: np.random.Generator, hand: np.ndarray, jitter: float) -> np.ndarray:
    """A start for the hand drawn uniformly within `jitter` m of `hand` on each axis, kept above the table."""
    t = hand + rng.uniform(-jitter, jitter, size=3)
    t[2] = max(t[2], 0.05)
    return t


def run_expert_episode(env: simlib.EpisodeEnv, policy, layout, record: bool = True, hold: int = 0,
                       start_jitter: float = 0.0, rng_seed: int = 0) -> dict:
    """Runs the scripted expert from `layout` until success (then `hold` more steps) or the step cap.

    With `start_jitter` > 0 the hand is first moved, unrecorded, to a start drawn within that many metres of its
    home on each axis (seeded by `rng_seed`, so a replay is the same episode): the experts start every episode
    from one home pose and go nearly straight to their target, so without it the hand's position alone tells a
    policy where the goal lies in every frame but the first few.

    Returns {"success", "success_step" (steps up to and including the first success), "steps" (recorded),
    "start" [3] (the hand where recording began), and (if record) "images" [T,H,W,3] u8, "state" [T,4],
    "env_state" [T,39], "action" [T,4] float32, "render_s"; for an env with the second camera also
    "wrist_images" [T,H,W,3] u8}.
    """
    img, obs = env.reset(layout)
    if start_jitter > 0:
        target = start_target(np.random.default_rng(rng_seed), obs[:3], start_jitter)
        obs = move_hand(env, obs, target, float(np.clip(policy.get_action(obs), -1.0, 1.0)[3]))
        img = env.render() if record else img
    wrist = env.wrist is not None and record
    start = np.asarray(obs[:3], dtype=np.float32)
    images, wrist_images, states, env_states, actions = [], [], [], [], []
    success, success_step, render_s = False, 0, 0.0
    for _ in range(env.max_steps):
        a = np.clip(policy.get_action(obs), -1.0, 1.0).astype(np.float32)
        if record:
            images.append(img)
            if wrist:
                wrist_images.append(env.render_wrist())
            states.append(simlib.proprio(obs))
            env_states.append(np.asarray(obs, dtype=np.float32))
        actions.append(a)
        obs, _, _, truncated, info = env.step(a)
        if not success and info.get("success", 0.0) > 0.5:
            success, success_step = True, len(actions)
        if (success and len(actions) >= success_step + hold) or truncated:
            break
        if record:
            t0 = time.perf_counter()
            img = env.render()
            render_s += time.perf_counter() - t0
    out = {"success": success, "success_step": success_step, "steps": len(actions), "render_s": render_s,
           "start": start}
    if record:
        out.update(
            images=np.stack(images),
            state=np.stack(states),
            env_state=np.stack(env_states),
            action=np.stack(actions),
        )
        if wrist:
            out["wrist_images"] = np.stack(wrist_images)
    return out


def fill_seeds(train_seed: int, eval_seed: int):
    yield train_seed
    k = 1
    while True:
        s = train_seed + 1000 * k
        if s != eval_seed:
            yield s
        k += 1


@dataclass(frozen=True)
class TaskJob:
    """One task's share of a recording (picklable, so that --workers can run tasks in separate processes)."""

    task: str
    instruction: str
    episodes: int
    train_seed: int
    eval_seed: int
    max_attempts: int
    hold: int
    progress: bool
    shift: str
    view_name: str
    size: int
    start_jitter: float = 0.0
    wrist: bool = False
    object_cycle: int = 0


def generate_task(job: TaskJob) -> tuple[dict, list[dict]]:
    """Runs one task's expert until `episodes` successes (or `max_attempts`); returns (report, episodes)."""
    task, episodes, hold, start_jitter = job.task, job.episodes, job.hold, job.start_jitter
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    t0 = time.perf_counter()
    env = simlib.EpisodeEnv(task, size=job.size, shift=simlib.VisualShift.parse(job.shift), view_name=job.view_name,
                            wrist=job.wrist)
    policy = simlib.expert_policy(task)
    kept, tried, frames, render_s = [], 0, 0, 0.0
    sources, failures = [], []
    for seed in fill_seeds(job.train_seed, job.eval_seed):
        seed_layouts = simlib.layouts(task, seed)
        for li, layout in enumerate(seed_layouts):
            if len(kept) >= episodes or tried >= job.max_attempts:
                break
            if job.object_cycle > 0:
                # The object of layout li mod K beside the goal of layout li: K objects, each seen with several
                # goals, so the object does not tell a demo's goal (layouts MT1 would not draw are skipped).
                obj = simlib.layout_vec(seed_layouts[li % job.object_cycle])[:3]
                goal = simlib.layout_vec(layout)[3:]
                if not simlib.drawable(obj, goal):
                    continue
                layout = simlib.recombined(layout, obj, goal)
            # Pass 1 without rendering (physics only, fast): failed layouts cost no frames.
            # Expert and simulator are deterministic, so pass 2 replays the same episode.
            ep_seed = seed * 100_003 + li
            probe = run_expert_episode(env, policy, layout, record=False, hold=hold, start_jitter=start_jitter,
                                       rng_seed=ep_seed)
            tried += 1
            if not probe["success"]:
                failures.append({"seed": seed, "layout": li, "steps": probe["steps"]})
                continue
            ep = run_expert_episode(env, policy, layout, hold=hold, start_jitter=start_jitter, rng_seed=ep_seed)
            render_s += ep["render_s"]
            if not ep["success"] or ep["steps"] != probe["steps"]:
                raise RuntimeError(f"{task} seed {seed} layout {li}: expert replay was not deterministic")
            kept.append(ep)
            if job.progress and len(kept) % 10 == 0:
                print(f"  {task}: {len(kept)}/{episodes} demos ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
            frames += ep["steps"]
            sources.append({"seed": seed, "layout": li, "steps": ep["steps"], "success_step": ep["success_step"],
                            "start": [round(float(v), 4) for v in ep["start"]],
                            **({"object_layout": li % job.object_cycle} if job.object_cycle > 0 else {})})
        if len(kept) >= episodes or tried >= job.max_attempts:
            break
    env.close()
    steps = [e["steps"] for e in kept]
    report = {
        "task": task,
        "instruction": job.instruction,
        "kept": len(kept),
        "attempts": tried,
        "expert_success_rate": len(kept) / tried if tried else 0.0,
        "failures": failures,
        "hold": hold,
        "start_jitter": start_jitter,
        "success_step_mean": float(np.mean([e["success_step"] for e in kept])) if kept else 0.0,
        "steps_mean": float(np.mean(steps)) if steps else 0.0,
        "steps_min": int(min(steps)) if steps else 0,
        "steps_max": int(max(steps)) if steps else 0,
        "frames": frames,
        "seconds": round(time.perf_counter() - t0, 2),
        "render_ms_per_frame": round(1000 * render_s / max(1, frames - len(kept)), 3),
        "episodes": sources,
    }
    keys = ("images", "wrist_images", "state", "env_state", "action")
    return report, [{k: e[k] for k in keys if k in e} for e in kept]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default=None, help="comma-separated Meta-World v3 tasks, 'all', or omit for the 10-task suite")
    ap.add_argument("--episodes", type=int, default=50, help="successful demos per task (default 50)")
    ap.add_argument("--out", type=Path, required=True, help="dataset root to create (must not hold a dataset)")
    ap.add_argument("--seed", type=int, default=simlib.TRAIN_SEED, help="MT1 benchmark seed of the layouts (default 0)")
    ap.add_argument("--eval-seed", type=int, default=simlib.EVAL_SEED, help="never used for demos (default 1)")
    ap.add_argument("--max-attempts", type=int, default=200, help="give up on a task after this many episodes")
    ap.add_argument("--hold", type=int, default=0, help="expert steps recorded after the first success (default 0)")
    ap.add_argument("--crf", type=int, default=23, help="h264 quality (LeRobot's default is 30; lower is better)")
    ap.add_argument("--pix-fmt", default="yuv420p", choices=("yuv420p", "yuv444p"),
                    help="video pixel format: yuv420p (LeRobot's) halves the colour resolution, which blurs a goal "
                         "marker of a few pixels; yuv444p with --crf 0 is lossless")
    ap.add_argument("--gop", type=int, default=2, help="keyframe interval (LeRobot's default g=2: fast seeking)")
    ap.add_argument("--workers", type=int, default=1, help="tasks generated in parallel processes (default 1)")
    ap.add_argument("--action-free", action="store_true",
                    help="write action-free videos: no action or observation.state feature (has_actions = false)")
    ap.add_argument("--view", default=simlib.DEFAULT_VIEW, choices=sorted(simlib.VIEWS),
                    help="the part of the camera frame recorded (simlib.VIEWS); eval.py must use the same")
    ap.add_argument("--size", type=int, default=simlib.IMAGE_SIZE,
                    help="image side in px (default %(default)s); eval.py must use the same")
    ap.add_argument("--shift", default="none", help="visual shift of the recording: none, lighting, table, camera, a+b")
    ap.add_argument("--start-jitter", type=float, default=0.0,
                    help="move the hand, unrecorded, to a start up to this many metres from home on each axis "
                         "before the expert runs (default 0: every demo starts from the home pose)")
    ap.add_argument("--wrist", action="store_true",
                    help=f"also record the second camera ({simlib.WRIST_CAMERA}, fixed to the hand) as {simlib.WRIST_KEY}")
    ap.add_argument("--object-cycle", type=int, default=0, metavar="K",
                    help="goal tasks (reach, push, pick-place): demo i takes layout i's goal beside layout (i mod K)'s "
                         "object, so K object positions each appear with several goals (default 0: the layouts as drawn)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.seed == args.eval_seed:
        print(f"error: --seed {args.seed} equals the evaluation seed; demos must come from other layouts", file=sys.stderr)
        return 2
    if args.episodes < 1 or args.size < 16 or args.start_jitter < 0:
        print("error: --episodes must be >= 1, --size >= 16 and --start-jitter >= 0", file=sys.stderr)
        return 2
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    try:
        tasks = simlib.resolve_tasks(args.tasks)
        shift = simlib.VisualShift.parse(args.shift).name
        if args.object_cycle < 0:
            raise simlib.SimError("--object-cycle must be >= 0")
        for task, _ in tasks if args.object_cycle > 0 else ():
            if simlib.layout_vec(simlib.layouts(task, args.seed)[0]).shape != (6,):
                raise simlib.SimError(f"--object-cycle: {task}'s layouts are not [object xyz, goal xyz] "
                                      "(reach, push, pick-place are)")
        writer_features = features(args.action_free, args.size, args.wrist)
        writer = LeRobotV3Writer(args.out, fps=simlib.FPS, features=writer_features, robot_type="sawyer",
                                 crf=args.crf, gop=args.gop, pix_fmt=args.pix_fmt)
    except (simlib.SimError, DatasetWriteError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    try:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks) * args.episodes, unit="demo", disable=args.no_progress)
    except ImportError:  # plain prints instead
        bar = None

    report = {
        "train_seed": args.seed,
        "eval_seed": args.eval_seed,
        "episodes_per_task": args.episodes,
        "camera": simlib.CAMERA,
        "view": args.view,
        "wrist_camera": simlib.WRIST_CAMERA if args.wrist else None,
        "image_size": args.size,
        "fps": simlib.FPS,
        "video": {"codec": "h264", "pix_fmt": args.pix_fmt, "crf": args.crf, "gop": args.gop},
        "action_free": args.action_free,
        "shift": shift,
        "start_jitter": args.start_jitter,
        "object_cycle": args.object_cycle,
        "tasks": {},
    }
    t_all = time.perf_counter()
    jobs = [
        TaskJob(task, instr, args.episodes, args.seed, args.eval_seed, args.max_attempts, args.hold,
                not args.no_progress, shift, args.view, args.size, args.start_jitter, args.wrist, args.object_cycle)
        for task, instr in tasks
    ]
    if args.workers > 1:
        import multiprocessing as mp

        # spawn: every worker makes its own EGL context (none exists in this process).
        pool = mp.get_context("spawn").Pool(min(args.workers, len(jobs)))
        results = pool.imap(generate_task, jobs)
    else:
        pool, results = None, map(generate_task, jobs)
    for task_report, episodes in results:
        task = task_report.pop("task")
        for ep, src in zip(episodes, task_report["episodes"]):
            columns = {
                "observation.state": ep["state"],
                "observation.environment_state": ep["env_state"],
                "action": ep["action"],
            }
            src["episode_index"] = writer.add_episode(
                columns={k: v for k, v in columns.items() if k in writer_features},
                videos={"observation.image": ep["images"],
                        **({simlib.WRIST_KEY: ep["wrist_images"]} if "wrist_images" in ep else {})},
                task=task_report["instruction"],
            )
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(task)
        del episodes
        report["tasks"][task] = task_report
        if bar is None:
            print(f"{task}: {task_report['kept']} demos", flush=True)
        if task_report["kept"] < args.episodes:
            print(f"warning: {task}: only {task_report['kept']}/{args.episodes} successful demos in "
                  f"{task_report['attempts']} attempts", file=sys.stderr)
    if pool is not None:
        pool.close()
        pool.join()
    if bar is not None:
        bar.close()
    try:
        info = writer.finalize()
    except DatasetWriteError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    report["workers"] = args.workers
    report["total_episodes"] = info["total_episodes"]
    report["total_frames"] = info["total_frames"]
    report["seconds"] = round(time.perf_counter() - t_all, 2)
    (args.out / "expert_success.json").write_text(json.dumps(report, indent=2))
    size = sum(p.stat().st_size for p in args.out.rglob("*") if p.is_file())
    print(
        f"wrote {args.out}: {info['total_episodes']} episodes, {info['total_frames']} frames, "
        f"{len(tasks)} tasks, {size / 2**20:.1f} MiB in {report['seconds']:.1f} s"
    )
    for task, r in report["tasks"].items():
        print(f"  {task:26s} expert {r['kept']}/{r['attempts']}  mean {r['steps_mean']:.0f} steps  {r['seconds']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
