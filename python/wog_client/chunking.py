"""Chunked action execution, pure numpy (the same algorithms as crates/wog-serve/src/chunking.rs).

- `ReplanExecutor`: execute the first `execute` actions of each [horizon, action_dim] chunk, then re-plan
  (the paper's protocol: 8 of 16).
- `AdaptiveEnsembler`: CogACT's adaptive action ensemble. A chunk is predicted every step; the action for the
  current step averages what each of the last K chunks predicted for it (the chunk of age i contributes its row
  i), weighted by exp(alpha * cos(pred, newest)), normalised; alpha = 0.1 as in CogACT.
"""

from __future__ import annotations

from collections import deque
from typing import Callable, Optional

import numpy as np


class ReplanExecutor:
    def __init__(self, execute: int = 8):
        if execute < 1:
            raise ValueError(f"ReplanExecutor: execute must be >= 1, got {execute}")
        self.execute = execute
        self._chunk: Optional[np.ndarray] = None
        self._step = 0

    def needs_plan(self) -> bool:
        return self._chunk is None

    def set_plan(self, chunk: np.ndarray) -> None:
        chunk = np.asarray(chunk)
        if chunk.ndim != 2 or chunk.shape[0] < self.execute:
            raise ValueError(f"expected a chunk [horizon >= {self.execute}, action_dim], got shape {chunk.shape}")
        self._chunk = chunk
        self._step = 0

    def next_action(self) -> Optional[np.ndarray]:
        if self._chunk is None:
            return None
        a = self._chunk[self._step]
        self._step += 1
        if self._step >= self.execute:
            self._chunk = None
        return a

    def step(self, plan: Callable[[], np.ndarray]) -> np.ndarray:
        """One control step; calls `plan()` only when the previous chunk is used up."""
        if self.needs_plan():
            self.set_plan(plan())
        return self.next_action()

    def reset(self) -> None:
        self._chunk = None
        self._step = 0


class AdaptiveEnsembler:
    def __init__(self, k: int, alpha: float = 0.1):
        if k < 1:
            raise ValueError(f"AdaptiveEnsembler: k must be >= 1, got {k}")
        self.k = k
        self.alpha = alpha
        self._history: deque = deque(maxlen=k)

    def ensemble(self, chunk: np.ndarray) -> np.ndarray:
        """Adds the newest chunk [horizon, action_dim]; returns the ensembled action [action_dim] for now."""
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2 or chunk.shape[0] < self.k:
            raise ValueError(f"expected a chunk [horizon >= k = {self.k}, action_dim], got shape {chunk.shape}")
        if self._history and self._history[-1].shape[1] != chunk.shape[1]:
            raise ValueError(f"chunk action_dim {chunk.shape[1]} differs from the previous {self._history[-1].shape[1]}")
        self._history.append(chunk)
        n = len(self._history)
        preds = np.stack([c[n - 1 - j] for j, c in enumerate(self._history)])  # [n, action_dim], oldest first
        ref = preds[-1]
        cos = (preds @ ref) / (np.linalg.norm(preds, axis=1) * np.linalg.norm(ref) + 1e-7)
        w = np.exp(self.alpha * cos)
        w = w / w.sum()
        return (w[:, None] * preds).sum(axis=0).astype(np.float32)

    def reset(self) -> None:
        self._history.clear()
