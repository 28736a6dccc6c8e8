#!/usr/bin/env python3
"""Analytic FLOPs of one training sample of a Meta-World preset, per module (issue 12).

Counted: every matmul (2·in·out per token) and the attention cores (QKᵀ and AV: 4·queries·keys·dim), from the
model TOML. Not counted: norms, activations, softmax, the optimizer. A training sample costs 3× the forward FLOPs
of each module that trains (forward + backward for inputs and weights) and 1× for one that only runs (the
frozen Q-Former computing stage II's targets). The frozen DINOv2 tower costs nothing in training: its features
come from the cache.

    python3 bench/flops.py configs/models/metaworld-fast.toml
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DINO_DIM, DINO_GRID = 384, 9  # DINOv2-S/14 at 128 px: 9 x 9 patch tokens of 384


def instruction_tokens(tokenizer: str) -> float:
    """Mean prompt length (with BOS) over the 10-task suite's instructions."""
    tasks = tomllib.loads((REPO / "sim/metaworld/tasks.toml").read_text())["tasks"]
    texts = [t["instruction"].lower() for t in tasks.values() if t.get("default")]
    if tokenizer == "words":
        import re

        n = [len([w for w in re.split(r"[^0-9a-z]+", s) if w]) for s in texts]
    else:
        n = [len(s.encode()) for s in texts]
    return 1 + sum(n) / len(n)


def attn_layer(h: float, q_tokens: float, kv_tokens: float, kv_dim: float | None = None) -> float:
    """q/o projections on the queries, k/v on the keys, attention core."""
    kv_dim = h if kv_dim is None else kv_dim
    return 2 * q_tokens * 2 * h * h + 2 * kv_tokens * 2 * h * kv_dim + 4 * q_tokens * kv_tokens * h


def mlp(h: float, inner: float, tokens: float, gated: bool = False) -> float:
    return 2 * tokens * (3 if gated else 2) * h * inner


def forward_flops(cfg: dict) -> dict[str, float]:
    vlm, head, fut, pred = cfg["vlm"], cfg["head"], cfg["future"], cfg["predictor"]
    pool = vlm.get("vision_pool")
    p = (pool * pool) if pool else DINO_GRID * DINO_GRID
    lm = vlm["lm"]
    h, inner = lm["hidden_size"], lm["intermediate_size"]
    kv = h * lm["num_kv_heads"] / lm["num_heads"]
    tok = vlm.get("tokenizer", {}).get("kind", "bytes")
    seq = p + instruction_tokens(tok) + 1
    out = {"projector": 2 * p * (DINO_DIM * h + h * h)}
    out["lm"] = lm["num_layers"] * (attn_layer(h, seq, seq, kv) + mlp(h, inner, seq, gated=True))
    hd, patch = head["hidden_size"], head.get("action_patch", 1)
    t = head.get("horizon", 16) / patch  # DiT tokens: one per `action_patch` steps
    r = head.get("train_repeats", 1)
    cond = 1 + (1 if head.get("state_dim") else 0)
    block = attn_layer(hd, t, t) + attn_layer(hd, t, cond) + mlp(hd, 4 * hd, t) + 2 * hd * 6 * hd
    dit = head["depth"] * block + 2 * (256 * hd + hd * hd) + 2 * t * (patch * head["action_dim"] * hd * 2)
    out["dit"] = r * dit
    out["dit_with_oc"] = r * (head["depth"] * (attn_layer(hd, t, t) + attn_layer(hd, t, cond + 16) + mlp(hd, 4 * hd, t)
                                               + 2 * hd * 6 * hd) + 2 * (256 * hd + hd * hd))
    q = fut["qformer"]
    qh, n = q["hidden_size"], q.get("num_queries", 16)
    fpool = fut.get("pool")
    ctx = fut.get("num_frames", 4) * ((fpool * fpool) if fpool else DINO_GRID * DINO_GRID)
    out["qformer"] = 2 * ctx * DINO_DIM * qh + q["num_layers"] * (
        attn_layer(qh, n, n) + attn_layer(qh, n, ctx) + mlp(qh, 4 * qh, n))
    ph = pred["hidden_size"]
    k = pred.get("last_k", 4)
    out["predictor"] = 2 * k * h * ph + pred["num_layers"] * (attn_layer(ph, n, n) + attn_layer(ph, n, k) + mlp(ph, 4 * ph, n))
    return out


def train_flops(cfg: dict, variant: str) -> float:
    """FLOPs of one training sample of `variant` (vanilla, wog-stage1, wog-stage2, no-cotrain)."""
    f = forward_flops(cfg)
    vlm = f["projector"] + f["lm"]
    if variant == "wog-stage1":
        return 3 * (vlm + f["dit_with_oc"] + f["qformer"])
    if variant == "wog-stage2":
        return 3 * (vlm + f["dit"] + f["predictor"]) + f["qformer"]
    return 3 * (vlm + f["dit"])


def load(path: str) -> dict:
    return tomllib.loads(Path(path).read_text())


if __name__ == "__main__":
    cfg = load(sys.argv[1])
    for k, v in forward_flops(cfg).items():
        print(f"forward {k:12s} {v / 1e6:9.1f} MFLOP")
    for v in ("vanilla", "wog-stage1", "wog-stage2", "no-cotrain"):
        print(f"train sample {v:12s} {train_flops(cfg, v) / 1e6:9.1f} MFLOP")
