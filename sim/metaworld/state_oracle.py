#!/usr/bin/env python
"""The privileged-state sanity check of the demonstrations themselves (issue 12's diagnostics).

    MUJOCO_GL=egl .venvs/sim/bin/python sim/metaworld/state_oracle.py --out runs/state-oracle
    ... --tasks reach-v3,push-v3 --demos 20 --holds 0,30 --episodes 20

For each task and each --holds value H: the scripted expert's rollouts on the first --demos MT1 seed-0 layouts
(the training layouts gen_demos.py uses), recorded as gen_demos.py records them — up to the first success and
then H more expert steps — but as the 39-D environment observation only (no rendering); a small MLP
(39 → 256 → 256 → 16×4, GELU) regressed on them (mean squared error over the 16-step action chunk, actions scaled
to [−1, 1] by their exact min/max, AdamW, cosine schedule); then closed loop on the held-out seed-1 layouts with
the same chunk execution as eval.py (8 of 16 actions, re-plan), success at the first info["success"].

No pixels, no VLM, no flow: if this policy fails a task, the demonstrations (how many, where they end) cannot
teach it, whatever the model; if it succeeds and the wog policy does not, the observation path or the head is at
fault. Writes <out>/state_oracle.json and <out>/state_oracle.md (success per task and hold with Wilson 95 %
intervals). Plain numpy (no torch in the simulator's venv).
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

import simlib  # noqa: E402

HORIZON, EXECUTE, HIDDEN = 16, 8, 256


def expert_frames(task: str, demos: int, hold: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(env_state [N, 39], action [N, 4], episode [N]) of `demos` successful expert episodes on `seed`'s layouts."""
    env, expert = simlib.make_env(task), simlib.expert_policy(task)
    xs, acts, eps = [], [], []
    kept = 0
    for lay in simlib.layouts(task, seed):
        if kept >= demos:
            break
        env.set_task(lay)
        obs, _ = env.reset()
        ex, ea, success_at = [], [], None
        for t in range(env.max_path_length):
            a = np.clip(expert.get_action(obs), -1.0, 1.0).astype(np.float32)
            ex.append(obs.astype(np.float32))
            ea.append(a)
            obs, _, _, truncated, info = env.step(a)
            if success_at is None and info.get("success", 0.0) > 0.5:
                success_at = t
            if (success_at is not None and t - success_at >= hold) or truncated:
                break
        if success_at is None:
            continue  # gen_demos.py keeps successful episodes only
        xs += ex
        acts += ea
        eps += [kept] * len(ex)
        kept += 1
    env.close()
    return np.array(xs), np.array(acts), np.array(eps)


def chunks(acts: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """[N, 16, 4]: the actions t .. t+15 of each frame's episode, the last one repeated past its end."""
    out = np.empty((len(acts), HORIZON, acts.shape[1]), np.float32)
    for e in np.unique(eps):
        idx = np.where(eps == e)[0]
        a = acts[idx]
        for k in range(len(idx)):
            j = np.minimum(np.arange(k, k + HORIZON), len(idx) - 1)
            out[idx[k]] = a[j]
    return out


def gelu(x):
    return 0.5 * x * (1.0 + np.tanh(0.7978845608 * (x + 0.044715 * x**3)))


def gelu_grad(x):
    t = np.tanh(0.7978845608 * (x + 0.044715 * x**3))
    return 0.5 * (1 + t) + 0.5 * x * (1 - t * t) * 0.7978845608 * (1 + 3 * 0.044715 * x * x)


class Mlp:
    """39 → 256 → 256 → 64 with GELU, trained by AdamW on the mean squared error."""

    def __init__(self, sizes, rng):
        # PyTorch's nn.Linear initialisation, U(±1/√fan_in) for weights and biases: with 20 goal positions to
        # interpolate between, the smoother start matters (He-normal weights: reach 3/20 instead of 20/20).
        u = lambda i, shape: rng.uniform(-1 / np.sqrt(i), 1 / np.sqrt(i), shape).astype(np.float32)
        self.w = [u(i, (i, o)) for i, o in zip(sizes[:-1], sizes[1:])]
        self.b = [u(i, o) for i, o in zip(sizes[:-1], sizes[1:])]

    def forward(self, x):
        hs, zs = [x], []
        for i, (w, b) in enumerate(zip(self.w, self.b)):
            z = hs[-1] @ w + b
            zs.append(z)
            hs.append(gelu(z) if i < len(self.w) - 1 else z)
        return hs, zs

    def fit(self, x, y, steps, lr, batch, rng, weight_decay=1e-4):
        params = self.w + self.b
        m = [np.zeros_like(p) for p in params]
        v = [np.zeros_like(p) for p in params]
        loss = float("nan")
        for s in range(1, steps + 1):
            i = rng.integers(0, len(x), batch)
            hs, zs = self.forward(x[i])
            err = hs[-1] - y[i]
            loss = float((err**2).mean())
            g = 2 * err / err.size
            gw, gb = [None] * len(self.w), [None] * len(self.w)
            for k in reversed(range(len(self.w))):
                if k < len(self.w) - 1:
                    g = g * gelu_grad(zs[k])
                gw[k], gb[k] = hs[k].T @ g, g.sum(0)
                g = g @ self.w[k].T
            rate = lr * 0.5 * (1 + np.cos(np.pi * s / steps))
            for j, (p, gp) in enumerate(zip(params, gw + gb)):
                p *= 1 - rate * weight_decay  # AdamW's decoupled decay
                m[j] = 0.9 * m[j] + 0.1 * gp
                v[j] = 0.999 * v[j] + 0.001 * gp * gp
                p -= rate * (m[j] / (1 - 0.9**s)) / (np.sqrt(v[j] / (1 - 0.999**s)) + 1e-8)
        return loss


def closed_loop(task: str, policy, episodes: int, seed: int) -> list[bool]:
    env = simlib.make_env(task)
    out = []
    for lay in simlib.layouts(task, seed)[:episodes]:
        env.set_task(lay)
        obs, _ = env.reset()
        success, t, truncated = False, 0, False
        while t < env.max_path_length and not (success or truncated):
            for a in policy(obs)[:EXECUTE]:
                obs, _, _, truncated, info = env.step(np.clip(a, -1.0, 1.0).astype(np.float32))
                t += 1
                if info.get("success", 0.0) > 0.5:
                    success = True
                if success or truncated or t >= env.max_path_length:
                    break
        out.append(success)
    env.close()
    return out


def run_one(task: str, hold: int, args) -> dict:
    t0 = time.perf_counter()
    x, acts, eps = expert_frames(task, args.demos, hold, simlib.TRAIN_SEED)
    y = chunks(acts, eps)
    xm, xs = x.mean(0), x.std(0) + 1e-6
    lo, hi = acts.min(0), acts.max(0)
    scale = np.where(hi - lo > 1e-6, hi - lo, 1.0)
    yn = (2 * (y - lo) / scale - 1).reshape(len(y), -1)
    rng = np.random.default_rng(args.seed)
    net = Mlp([x.shape[1], HIDDEN, HIDDEN, yn.shape[1]], rng)
    loss = net.fit(((x - xm) / xs).astype(np.float32), yn.astype(np.float32), args.steps, args.lr, args.batch, rng)

    def policy(obs):
        out = net.forward(((obs - xm) / xs)[None])[0][-1][0].reshape(HORIZON, -1)
        return (out + 1) / 2 * scale + lo

    succ = closed_loop(task, policy, args.episodes, simlib.EVAL_SEED)
    k, n = int(sum(succ)), len(succ)
    lo95, hi95 = simlib.wilson_interval(k, n)
    return {"task": task, "hold": hold, "demos": int(eps.max()) + 1, "frames": len(x), "train_mse": loss,
            "successes": k, "episodes": n, "rate": k / n, "ci95": [lo95, hi95],
            "seconds": round(time.perf_counter() - t0, 1)}


def markdown(rows: list[dict], holds: list[int], args) -> str:
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    cell = {(r["task"], r["hold"]): r for r in rows}
    md = (f"Privileged-state MLP (`sim/metaworld/state_oracle.py`): {args.demos} expert demos per task (MT1 seed-0 "
          f"layouts), {args.steps} AdamW steps; success on {args.episodes} held-out seed-1 layouts per task, "
          "8 of 16 actions executed; [Wilson 95 %].\n\n| task | " +
          " | ".join(f"hold {h}: success % (frames, train MSE)" for h in holds) + " |\n|---|" + "---|" * len(holds) + "\n")
    for t in tasks:
        cells = []
        for h in holds:
            r = cell[(t, h)]
            cells.append(f"{100 * r['rate']:.0f} [{100 * r['ci95'][0]:.0f}, {100 * r['ci95'][1]:.0f}] "
                         f"({r['frames']}, {r['train_mse']:.4f})")
        md += f"| {t} | " + " | ".join(cells) + " |\n"
    avg = [np.mean([cell[(t, h)]["rate"] for t in tasks]) * 100 for h in holds]
    md += "| **average** | " + " | ".join(f"**{a:.1f}**" for a in avg) + " |\n"
    return md


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default=None, help="comma-separated tasks, or omit for the 10-task suite")
    ap.add_argument("--demos", type=int, default=20)
    ap.add_argument("--holds", default="0,30", help="comma list of expert steps recorded after the first success")
    ap.add_argument("--episodes", type=int, default=20, help="held-out layouts per task")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
    table = simlib.load_task_table()
    tasks = [t for t in args.tasks.split(",") if t] if args.tasks else [t for t, e in table.items() if e.get("default")]
    holds = [int(h) for h in args.holds.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for task in tasks:
        for h in holds:
            r = run_one(task, h, args)
            print(f"{task} hold {h}: {r['successes']}/{r['episodes']} ({r['frames']} frames, mse {r['train_mse']:.4f}, "
                  f"{r['seconds']} s)", flush=True)
            rows.append(r)
            (args.out / "state_oracle.json").write_text(json.dumps({"args": vars(args) | {"out": str(args.out)},
                                                                    "rows": rows}, indent=1))
    md = markdown(rows, holds, args)
    (args.out / "state_oracle.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
