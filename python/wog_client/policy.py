"""openpi_client policies over a `wog serve` server, with the chunk-execution options of the paper and CogACT."""

from __future__ import annotations

from typing import Dict, Optional

from openpi_client import base_policy as _base_policy
from openpi_client import websocket_client_policy as _wcp

from wog_client.chunking import AdaptiveEnsembler, ReplanExecutor


def connect(host: str = "127.0.0.1", port: int = 8000, api_key: Optional[str] = None) -> _wcp.WebsocketClientPolicy:
    """The unmodified openpi client; `get_server_metadata()` holds model, action_dim, action_horizon, ..."""
    return _wcp.WebsocketClientPolicy(host=host, port=port, api_key=api_key)


class ReplanPolicy(_base_policy.BasePolicy):
    """Returns one action per call ({"actions": [action_dim]}); asks the server for a chunk every `execute` steps."""

    def __init__(self, policy: _base_policy.BasePolicy, execute: int = 8):
        self._policy = policy
        self._exec = ReplanExecutor(execute)
        self.server_calls = 0

    def infer(self, obs: Dict) -> Dict:
        def plan():
            self.server_calls += 1
            return self._policy.infer(obs)["actions"]

        return {"actions": self._exec.step(plan)}

    def reset(self) -> None:
        self._policy.reset()
        self._exec.reset()


class EnsemblePolicy(_base_policy.BasePolicy):
    """Asks for a chunk every step and returns CogACT's adaptive ensemble of the last `k` chunks' predictions."""

    def __init__(self, policy: _base_policy.BasePolicy, k: int, alpha: float = 0.1):
        self._policy = policy
        self._ens = AdaptiveEnsembler(k, alpha)

    def infer(self, obs: Dict) -> Dict:
        return {"actions": self._ens.ensemble(self._policy.infer(obs)["actions"])}

    def reset(self) -> None:
        self._policy.reset()
        self._ens.reset()


class SeededPolicy(_base_policy.BasePolicy):
    """Adds `noise_seed` = seed + call index to every request, so a run's chunks are reproducible whatever other
    clients the server batches them with and whatever order clients connect in. (Without it, `wog serve` derives
    the seed from its server seed, the connection's accept index and the request index: see
    `wog_serve::request_seed`.) A request that already has `noise_seed` is sent unchanged."""

    def __init__(self, policy: _base_policy.BasePolicy, seed: int = 0):
        if seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed}")
        self._policy = policy
        self._seed = seed
        self._calls = 0

    def infer(self, obs: Dict) -> Dict:
        if "noise_seed" not in obs:
            obs = {**obs, "noise_seed": (self._seed + self._calls) % (1 << 64)}
        self._calls += 1
        return self._policy.infer(obs)

    def reset(self) -> None:
        """Starts the seed sequence over, so an episode replays exactly."""
        self._calls = 0
        self._policy.reset()
