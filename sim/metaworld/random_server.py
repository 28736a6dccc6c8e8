#!/usr/bin/env python
"""A minimal openpi-protocol policy server in Python, for testing eval.py without a trained policy.

    .venvs/sim/bin/python sim/metaworld/random_server.py --port 8000 --policy random
    .venvs/sim/bin/python sim/metaworld/random_server.py --port 8000 --policy expert

NOT the real server: the real one is `wog serve --checkpoint DIR` (Rust, crates/wog-serve). This
one speaks the same wire protocol (openpi 0.1.2's websocket + msgpack_numpy) so that
`openpi_client.websocket_client_policy.WebsocketClientPolicy` drives it unmodified:
- on accept: one binary msgpack frame of metadata;
- per request: a binary msgpack observation {"observation/image": uint8 [H, W, 3],
  "observation/state": float32 [4], "prompt": str} -> a binary frame
  {"actions": float32 [horizon, 4], "server_timing": {"infer_ms", "prev_total_ms"}};
- a bad request gets one text frame naming the problem, then close code 1011 (the client
  raises RuntimeError); GET /healthz answers 200.

Policies:
- random: actions uniform in [-1, 1] (seeded per connection), the floor.
- expert: Meta-World's scripted expert for the task named by the prompt (looked up in
  tasks.toml). The expert needs the privileged 39-D observation, so the client must also send
  "observation/environment_state" (eval.py --send-env-state). The expert only knows the current
  step, so its action is repeated over the horizon: exact when the client re-plans every step
  (eval.py --execute 1), a held action otherwise.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from openpi_client import msgpack_numpy  # noqa: E402
from websockets.sync.server import serve  # noqa: E402

import simlib  # noqa: E402

MAX_FRAME = 16 * 2**20


class BadRequest(Exception):
    pass


class RandomPolicy:
    name = "random"

    def __init__(self, horizon: int, seed: int = 0):
        self.horizon = horizon
        self.rng = np.random.default_rng(seed)

    def infer(self, obs: dict) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=(self.horizon, simlib.ACTION_DIM)).astype(np.float32)


class ExpertPolicy:
    name = "expert"

    def __init__(self, horizon: int, seed: int = 0):
        self.horizon = horizon
        table = simlib.load_task_table()
        self.by_instruction = {e["instruction"]: name for name, e in table.items()}
        self.policies: dict[str, object] = {}
        warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")

    def infer(self, obs: dict) -> np.ndarray:
        task = self.by_instruction.get(obs["prompt"])
        if task is None:
            raise BadRequest(f"prompt {obs['prompt']!r}: not an instruction in tasks.toml")
        env_state = obs.get("observation/environment_state")
        if not isinstance(env_state, np.ndarray) or env_state.shape != (simlib.ENV_STATE_DIM,):
            raise BadRequest("observation/environment_state: the expert policy needs the 39-D Meta-World observation")
        if task not in self.policies:
            self.policies[task] = simlib.expert_policy(task)
        a = np.clip(self.policies[task].get_action(env_state.astype(np.float64)), -1, 1).astype(np.float32)
        return np.repeat(a[None], self.horizon, axis=0)


POLICIES = {"random": RandomPolicy, "expert": ExpertPolicy}


def validate(obs) -> dict:
    if not isinstance(obs, dict):
        raise BadRequest(f"request: expected a msgpack map, got {type(obs).__name__}")
    img = obs.get("observation/image")
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        got = f"{img.dtype}{img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
        raise BadRequest(f"observation/image: expected uint8 [H, W, 3], got {got}")
    st = obs.get("observation/state")
    if st is not None and (not isinstance(st, np.ndarray) or st.ndim != 1):
        raise BadRequest("observation/state: expected a 1-D float array")
    if not isinstance(obs.get("prompt"), str):
        raise BadRequest("prompt: expected a string")
    return obs


def make_handler(policy_cls, horizon: int, seed: int):
    metadata = {
        "server": "sim/metaworld/random_server.py (test stand-in; the real server is `wog serve`)",
        "policy": f"random_server/{policy_cls.name}",
        "action_dim": simlib.ACTION_DIM,
        "action_horizon": horizon,
        "image_size": [simlib.IMAGE_SIZE, simlib.IMAGE_SIZE],
    }
    counter = {"n": 0}
    lock = threading.Lock()

    def handler(ws):
        with lock:
            counter["n"] += 1
            conn_seed = seed + counter["n"]
        policy = policy_cls(horizon, conn_seed)
        packer = msgpack_numpy.Packer()
        ws.send(packer.pack(metadata))
        prev_total_ms = 0.0
        for msg in ws:
            t0 = time.perf_counter()
            try:
                if isinstance(msg, str):
                    raise BadRequest("request: expected a binary msgpack frame, got a text frame")
                if len(msg) > MAX_FRAME:
                    raise BadRequest(f"request: frame of {len(msg)} bytes is over the {MAX_FRAME}-byte limit")
                try:
                    obs = msgpack_numpy.unpackb(msg)
                except Exception as e:  # malformed msgpack or array
                    raise BadRequest(f"request: not a valid msgpack_numpy frame ({e})") from e
                t1 = time.perf_counter()
                actions = policy.infer(validate(obs))
                infer_ms = (time.perf_counter() - t1) * 1000
            except BadRequest as e:
                ws.send(str(e))
                ws.close(1011, "bad request")
                return
            ws.send(packer.pack({"actions": actions, "server_timing": {"infer_ms": infer_ms, "prev_total_ms": prev_total_ms}}))
            prev_total_ms = (time.perf_counter() - t0) * 1000

    return handler


def _process_request(connection, request):
    if request.path == "/healthz":
        return connection.respond(200, "OK\n")
    return None


def start_server(policy: str = "random", host: str = "127.0.0.1", port: int = 0, horizon: int = 16, seed: int = 0):
    """Starts the server in a background thread; returns (server, bound_port). Stop with server.shutdown()."""
    if policy not in POLICIES:
        raise ValueError(f"--policy {policy!r}: expected one of {sorted(POLICIES)}")
    server = serve(
        make_handler(POLICIES[policy], horizon, seed),
        host,
        port,
        compression=None,
        max_size=None,
        process_request=_process_request,
    )
    bound = server.socket.getsockname()[1]
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, bound


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--policy", choices=sorted(POLICIES), default="random")
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    server, port = start_server(args.policy, args.host, args.port, args.horizon, args.seed)
    print(f"random_server ({args.policy} policy, horizon {args.horizon}) on ws://{args.host}:{port}", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        server.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
