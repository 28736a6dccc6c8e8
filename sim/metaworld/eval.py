#!/usr/bin/env python
"""Closed-loop evaluation on Meta-World v3 through an openpi-protocol policy server.

    # the policy (the real server is `wog serve --checkpoint DIR`, Rust):
    MUJOCO_GL=egl .venvs/sim/bin/python sim/metaworld/eval.py --host 127.0.0.1 --port 8000 \
        --episodes 20 --shifts none,lighting,table,camera --out runs/eval/wog
    # the scripted experts on the same layouts and shifts (the ceiling):
    MUJOCO_GL=egl .venvs/sim/bin/python sim/metaworld/eval.py --expert --episodes 50 --out runs/eval/expert

Per task: N episodes on the held-out MT1 layouts of --seed (default 1; demos come from seed 0),
episode i on layout i mod 50. Every --execute (8) steps the client sends
{"observation/image": uint8 [128, 128, 3], "observation/state": float32 [4], "prompt": str} through
the unmodified `openpi_client.websocket_client_policy.WebsocketClientPolicy`; the reply's
`actions` [horizon (16), 4] (un-normalised) is clipped to [-1, 1] and its first --execute rows
are stepped. An episode succeeds at the first step with info["success"]; it fails at the env's
max_path_length (500). Success rate per task with a 95% Wilson interval, the mean over tasks,
and an mp4 of the first --videos episodes of each task and condition.

Visual shifts (the analogue of the paper's OOD setup; each edits the mujoco model, see simlib):
lighting (warm key lights, dim headlight), table (blue-tinted table, green floor, tinted walls),
camera (corner4 moved 3 cm/3 cm/2 cm and turned 3 degrees). --shifts takes a comma list of
conditions; a condition may combine shifts with "+", e.g. lighting+camera.

Outputs under --out: results.json (per condition and task: successes, episodes, rate, ci95,
mean steps, video paths) and results.md (a table, tasks as columns).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import report  # noqa: E402
import simlib  # noqa: E402


def connect(host: str, port: int, timeout_s: float, api_key: str | None = None):
    """WebsocketClientPolicy, retried until the server accepts or timeout_s passes."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return WebsocketClientPolicy(host=host, port=port, api_key=api_key)
        except (OSError, Exception) as e:  # ConnectionRefused, InvalidHandshake, ...
            if time.monotonic() > deadline:
                raise SystemExit(f"error: no policy server at ws://{host}:{port} after {timeout_s:.0f} s ({e})")
            time.sleep(0.5)


def yuv420p(img: np.ndarray) -> np.ndarray:
    """The frame through the yuv420p round trip that an h264 demo's frames went through (chroma at half the
    resolution each way; no quantisation): what training saw of a marker a few pixels wide."""
    import av

    return av.VideoFrame.from_ndarray(img, format="rgb24").reformat(format="yuv420p").to_ndarray(format="rgb24")


def run_policy_episode(env, client, instruction, layout, execute, send_env_state, record, privileged=False,
                       on_step=None, send_frame=None) -> dict:
    """One closed-loop episode. `privileged`: the server's policy takes the 39-D environment observation as its
    state (the privileged-state oracle, announced by metadata state_dim == 39): it goes out as observation/state.
    `on_step(obs)`, when given, sees the observation after every step (a diagnostic's own measurements).
    `send_frame(img)`, when given, is what the policy is sent of each rendered frame (e.g. `yuv420p`)."""
    img, obs = env.reset(layout)
    first = obs
    frames = [img] if record else []
    plan: list[np.ndarray] = []
    success, steps, queries, infer_s, closest = False, 0, 0, 0.0, np.inf
    while steps < env.max_steps:
        if not plan:
            req = {
                "observation/image": img if send_frame is None else send_frame(img),
                "observation/state": np.asarray(obs, dtype=np.float32) if privileged else simlib.proprio(obs),
                "prompt": instruction,
            }
            if env.wrist is not None:
                req["observation/wrist_image"] = env.render_wrist()
            if send_env_state:
                req["observation/environment_state"] = np.asarray(obs, dtype=np.float32)
            t0 = time.perf_counter()
            reply = client.infer(req)
            infer_s += time.perf_counter() - t0
            queries += 1
            actions = np.asarray(reply.get("actions") if isinstance(reply, dict) else None)
            if actions.ndim != 2 or actions.shape[1] != simlib.ACTION_DIM or actions.shape[0] < 1:
                raise SystemExit(f"error: server reply `actions` has shape {actions.shape}, expected [horizon, {simlib.ACTION_DIM}]")
            if not np.all(np.isfinite(actions)):
                raise SystemExit("error: server reply `actions` has non-finite values")
            plan = [np.clip(a, -1.0, 1.0).astype(np.float32) for a in actions[:execute]]
        obs, _, _, truncated, info = env.step(plan.pop(0))
        steps += 1
        if on_step is not None:
            on_step(obs)
        closest = min(closest, float(info.get("obj_to_target", np.inf)))
        if info.get("success", 0.0) > 0.5:
            success = True
        if success or truncated:
            if record:
                frames.append(env.render())
            break
        if not plan or record:
            img = env.render()
            if record:
                frames.append(img)
    return {"success": success, "steps": steps, "queries": queries, "infer_s": infer_s, "frames": frames,
            **end_state(obs, closest, first)}


def end_state(obs: np.ndarray, closest: float, first: np.ndarray) -> dict:
    """Where an episode ended: the closest distance Meta-World measured to the target over the episode (its
    `obj_to_target`: the hand for reach, the object for push / pick-place, the handle etc. otherwise; metres), the
    final hand, object and goal positions and the object's start (world frame, metres; `first` is the reset's
    observation) — what a failure analysis needs (sim/metaworld/endpoints.py)."""
    return {"closest": round(closest, 4) if np.isfinite(closest) else None,
            "final": {"hand": np.round(obs[0:3], 4).tolist(), "object": np.round(obs[4:7], 4).tolist(),
                      "goal": np.round(obs[36:39], 4).tolist(), "object_start": np.round(first[4:7], 4).tolist()}}


def run_expert_episode(env, policy, layout, record) -> dict:
    img, obs = env.reset(layout)
    first = obs
    frames = [img] if record else []
    success, steps, closest = False, 0, np.inf
    while steps < env.max_steps:
        obs, _, _, truncated, info = env.step(np.clip(policy.get_action(obs), -1.0, 1.0))
        steps += 1
        closest = min(closest, float(info.get("obj_to_target", np.inf)))
        if record:
            frames.append(env.render())
        if info.get("success", 0.0) > 0.5:
            success = True
            break
        if truncated:
            break
    return {"success": success, "steps": steps, "queries": 0, "infer_s": 0.0, "frames": frames, **end_state(obs, closest, first)}


def markdown(results: dict, tasks: list[str], title: str) -> str:
    short = [t.removesuffix("-v3") for t in tasks]
    lines = [f"# {title}", "", "| condition | " + " | ".join(short) + " | **avg** |", "|---" * (len(tasks) + 2) + "|"]
    for cond, r in results["conditions"].items():
        cells = []
        for t in tasks:
            x = r["tasks"][t]
            lo, hi = x["ci95"]
            cells.append(f"{100 * x['rate']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}]")
        lines.append(f"| {cond} | " + " | ".join(cells) + f" | **{100 * r['average']:.1f}** |")
    lines += [
        "",
        f"Success rate in % [95% Wilson interval], {results['episodes_per_task']} episodes per task"
        + (f" ({results['shift_episodes_per_task']} under a shift, the first layouts)"
           if results.get("shift_episodes_per_task", results["episodes_per_task"]) != results["episodes_per_task"] else "")
        + f" on MT1 seed "
        f"{results['seed']} layouts; policy: {results['policy']}; "
        + ("the scripted expert, closed loop (one action per step, no server). " if results["expert"] else
           f"chunks: execute {results['execute']} of the server's horizon, then re-plan. ")
        + "avg = mean of the per-task rates.",
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--api-key", default=None)
    ap.add_argument("--connect-timeout", type=float, default=120.0, help="seconds to wait for the server")
    ap.add_argument("--expert", action="store_true", help="run the scripted experts instead of a server (the ceiling)")
    ap.add_argument("--tasks", default=None, help="comma-separated tasks, 'all', or omit for the 10-task suite")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per task (layout i mod 50)")
    ap.add_argument("--shift-episodes", type=int, default=None,
                    help="episodes per task under each shifted condition (default: --episodes); layouts 0..N-1, "
                    "the first of the unshifted ones, so a shifted cell pairs with the same layouts unshifted")
    ap.add_argument("--seed", type=int, default=simlib.EVAL_SEED, help="MT1 seed of the held-out layouts (default 1)")
    ap.add_argument("--execute", type=int, default=8, help="actions executed per chunk before re-planning")
    ap.add_argument("--instruction", default=None,
                    help="diagnostic: send this prompt for every task instead of its own (does the policy follow it?)")
    ap.add_argument("--view", default=simlib.DEFAULT_VIEW, choices=sorted(simlib.VIEWS),
                    help="the part of the camera frame the policy sees: the view its demonstrations were recorded with")
    ap.add_argument("--size", type=int, default=simlib.IMAGE_SIZE,
                    help="image side in px: the size its demonstrations were recorded at (default %(default)s)")
    ap.add_argument("--wrist", action="store_true",
                    help="also send the second camera (simlib.WRIST_CAMERA) as observation/wrist_image (gen_demos.py --wrist)")
    ap.add_argument("--shifts", default="none", help="comma list of conditions: none, lighting, table, camera, a+b, or 'all'")
    ap.add_argument("--lighting", action="store_true", help="add the lighting shift to every condition")
    ap.add_argument("--table-color", action="store_true", help="add the table/background colour shift to every condition")
    ap.add_argument("--camera-shift", action="store_true", help="add the camera-pose shift to every condition")
    ap.add_argument("--max-steps", type=int, default=None, help="episode cap (default: the env's max_path_length, 500); smoke tests only")
    ap.add_argument("--videos", type=int, default=1, help="mp4s of the first N episodes per task and condition")
    ap.add_argument("--send-env-state", action="store_true", help="also send the 39-D env obs (for random_server --policy expert)")
    ap.add_argument("--yuv420p", action="store_true", help="send each frame through the yuv420p round trip of the "
                    "h264 demos (a diagnostic: does the policy act better on frames like those it trained on?)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--name", default=None, help="policy name for the table (default: server metadata or 'expert')")
    args = ap.parse_args(argv)
    if args.shift_episodes is None:
        args.shift_episodes = args.episodes
    if min(args.episodes, args.shift_episodes, args.execute) < 1:
        print("error: --episodes, --shift-episodes and --execute must be >= 1", file=sys.stderr)
        return 2
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    try:
        tasks = simlib.resolve_tasks(args.tasks)
        conds = ["none", "lighting", "table", "camera"] if args.shifts == "all" else [c.strip() for c in args.shifts.split(",")]
        extra = "+".join(n for n, on in (("lighting", args.lighting), ("table", args.table_color), ("camera", args.camera_shift)) if on)
        shifts = {}
        for c in conds:
            spec = "+".join(p for p in (c if c != "none" else "", extra) if p) or "none"
            sh = simlib.VisualShift.parse(spec)
            shifts[sh.name] = sh
    except simlib.SimError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    client, metadata = None, {}
    if not args.expert:
        client = connect(args.host, args.port, args.connect_timeout, args.api_key)
        metadata = client.get_server_metadata()
        print(f"connected to ws://{args.host}:{args.port}: {metadata}", flush=True)
    privileged = metadata.get("state_dim") == simlib.ENV_STATE_DIM
    if privileged:
        print("the server's policy takes the 39-D environment observation as its state (privileged oracle)", flush=True)
    policy_name = args.name or ("expert" if args.expert else str(metadata.get("model") or metadata.get("policy") or "server"))

    args.out.mkdir(parents=True, exist_ok=True)
    results = {
        "policy": policy_name,
        "instruction_override": args.instruction,
        "server_metadata": {str(k): (v if isinstance(v, (str, int, float, bool, list, dict, type(None))) else str(v)) for k, v in metadata.items()},
        "seed": args.seed,
        "view": args.view,
        "image_size": args.size,
        "episodes_per_task": args.episodes,
        "shift_episodes_per_task": args.shift_episodes,
        "expert": args.expert,
        "execute": 1 if args.expert else args.execute,
        "yuv420p": args.yuv420p,
        "max_steps": None,
        "conditions": {},
    }
    t_all = time.perf_counter()
    for cname, shift in shifts.items():
        cres = {"tasks": {}}
        for task, instruction in tasks:
            instruction = args.instruction if args.instruction is not None else instruction
            env = simlib.EpisodeEnv(task, size=args.size, shift=shift, view_name=args.view, wrist=args.wrist)
            if args.max_steps is not None:
                env.max_steps = min(env.max_steps, args.max_steps)
            results["max_steps"] = env.max_steps
            expert = simlib.expert_policy(task) if args.expert else None
            lays = simlib.layouts(task, args.seed)
            succ, steps, ends, videos, t0, queries, infer_s = [], [], [], [], time.perf_counter(), 0, 0.0
            for i in range(args.episodes if cname == "none" else args.shift_episodes):
                record = i < args.videos
                if args.expert:
                    ep = run_expert_episode(env, expert, lays[i % len(lays)], record)
                else:
                    ep = run_policy_episode(env, client, instruction, lays[i % len(lays)], args.execute, args.send_env_state,
                                            record, privileged=privileged, send_frame=yuv420p if args.yuv420p else None)
                succ.append(ep["success"])
                steps.append(ep["steps"])
                ends.append({"closest": ep["closest"], **ep["final"]})
                queries += ep["queries"]
                infer_s += ep["infer_s"]
                if record:
                    vp = args.out / "videos" / cname / f"{task}_ep{i:03d}_{'ok' if ep['success'] else 'fail'}.mp4"
                    simlib.write_mp4(vp, ep["frames"])
                    videos.append(str(vp.relative_to(args.out)))
            env.close()
            k, n = int(sum(succ)), len(succ)
            cres["tasks"][task] = {
                "instruction": instruction,
                "successes": k,
                "episodes": n,
                "rate": k / n,
                "ci95": list(simlib.wilson_interval(k, n)),
                "per_episode": [bool(s) for s in succ],
                "per_episode_end": ends,
                "steps_mean": float(np.mean(steps)),
                "queries": queries,
                "round_trip_ms_mean": round(1000 * infer_s / queries, 3) if queries else None,
                "seconds": round(time.perf_counter() - t0, 2),
                "videos": videos,
            }
            print(f"[{cname}] {task:26s} {k}/{n}  ({time.perf_counter() - t0:.1f} s)", flush=True)
        cres["average"] = float(np.mean([r["rate"] for r in cres["tasks"].values()]))
        results["conditions"][cname] = cres
        print(f"[{cname}] average {100 * cres['average']:.1f}%", flush=True)
    results["seconds"] = round(time.perf_counter() - t_all, 2)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    md = markdown(results, [t for t, _ in tasks], f"Meta-World closed-loop success: {policy_name}")
    (args.out / "results.md").write_text(md)
    page = report.write_eval_report(args.out)
    print(md)
    print(f"wrote {args.out / 'results.json'}, {args.out / 'results.md'} and {page} (open it in a browser)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
