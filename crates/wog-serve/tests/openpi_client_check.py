"""Drives a running wog-serve server (deterministic test backend) with the unmodified openpi-client 0.1.2.

Run by tests/openpi_client.rs: python openpi_client_check.py PORT API_KEY. Prints one line per check; exits
non-zero on the first failure. The expected actions are recomputed here in numpy from the formula documented in
crates/wog-serve/src/testing.rs.
"""

import importlib.metadata
import sys
import urllib.request

import numpy as np
from openpi_client import action_chunk_broker, base_policy, websocket_client_policy

from wog_client.chunking import AdaptiveEnsembler
from wog_client.policy import EnsemblePolicy, ReplanPolicy, SeededPolicy

HORIZON, ACTION_DIM, SIZE = 16, 7, 32


def fnv1a64(data: bytes) -> int:
    h = 0xCBF29CE484222325
    for b in data:
        h ^= b
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def expected(obs) -> np.ndarray:
    m = obs["observation/image"].astype(np.float64).mean()
    wrist = obs.get("observation/wrist_image")
    w = 0.0 if wrist is None else wrist.astype(np.float64).mean()
    state = obs.get("observation/state")
    s = 0.0 if state is None else float(sum(float(x) for x in state.astype(np.float32)))
    h = (fnv1a64(obs["prompt"].encode()) % 1000) / 1000.0
    out = np.empty((HORIZON, ACTION_DIM), dtype=np.float32)
    for t in range(HORIZON):
        for d in range(ACTION_DIM):
            out[t, d] = np.sin(0.1 * (t + 1) * (d + 1) + m / 255.0) + 0.5 * w / 255.0 + 0.01 * s + h
    return out


def make_obs(rng, size=SIZE, wrist=True, state_dtype=np.float32, prompt=None):
    obs = {
        "observation/image": rng.integers(0, 256, size=(size, size, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=8).astype(state_dtype),
        "prompt": prompt or f"push the block {int(rng.integers(1000))}",
    }
    if wrist:
        obs["observation/wrist_image"] = rng.integers(0, 256, size=(size, size, 3), dtype=np.uint8)
    return obs


def check(cond, what):
    if not cond:
        print(f"FAIL: {what}", flush=True)
        sys.exit(1)
    print(f"ok: {what}", flush=True)


class Counting(base_policy.BasePolicy):
    def __init__(self, inner):
        self.inner, self.calls, self.obs = inner, 0, []

    def infer(self, obs):
        self.calls += 1
        self.obs.append(obs)
        return self.inner.infer(obs)


def expect_runtime_error(port, key, obs, fragment, what):
    policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=key)
    try:
        policy.infer(obs)
    except RuntimeError as e:
        check(fragment in str(e), f"{what} -> RuntimeError mentioning '{fragment}' ({str(e).strip().splitlines()[-1]})")
        return
    check(False, f"{what} -> RuntimeError (no error raised)")


def main():
    port, key = int(sys.argv[1]), sys.argv[2]
    check(importlib.metadata.version("openpi-client") == "0.1.2", "openpi-client is 0.1.2")
    rng = np.random.default_rng(0)

    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:
        check(r.status == 200, "GET /healthz -> 200")

    policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=key)
    meta = policy.get_server_metadata()
    check(meta["action_dim"] == ACTION_DIM and meta["action_horizon"] == HORIZON, f"metadata received: {meta}")

    for i, dtype in enumerate([np.float32, np.float64]):
        obs = make_obs(rng, wrist=(i == 0), state_dtype=dtype)
        out = policy.infer(obs)
        a = out["actions"]
        check(isinstance(a, np.ndarray) and a.dtype == np.float32 and a.shape == (HORIZON, ACTION_DIM),
              f"actions float32 {a.shape} (state {np.dtype(dtype).name})")
        np.testing.assert_allclose(a, expected(obs), atol=1e-6)
        check(True, "actions equal the backend's chunk for this observation")
        timing = out["server_timing"]
        check("infer_ms" in timing and (i == 0) != ("prev_total_ms" in timing), f"server_timing {timing}")

    # ActionChunkBroker: 8 of every 16 actions, one server call per 8 steps.
    counting = Counting(policy)
    broker = action_chunk_broker.ActionChunkBroker(counting, action_horizon=8)
    for step in range(20):
        obs = make_obs(rng)
        step_out = broker.infer(obs)
        chunk = expected(counting.obs[-1])
        np.testing.assert_allclose(step_out["actions"], chunk[step % 8], atol=1e-6)
    check(counting.calls == 3, f"ActionChunkBroker(action_horizon=8): 20 steps -> {counting.calls} server calls")

    # wog_client's helpers over the same server.
    rp = ReplanPolicy(policy, execute=8)
    for _ in range(17):
        rp.infer(make_obs(rng))
    check(rp.server_calls == 3, "wog_client.ReplanPolicy: 17 steps -> 3 server calls")
    ep, ref = EnsemblePolicy(policy, k=4), AdaptiveEnsembler(4)
    for _ in range(6):
        obs = make_obs(rng)
        np.testing.assert_allclose(ep.infer(obs)["actions"], ref.ensemble(expected(obs)), atol=1e-5)
    check(True, "wog_client.EnsemblePolicy matches the ensemble of the expected chunks")

    # noise_seed as the unmodified client packs it (python int -> msgpack int, np.uint64 -> __npgeneric__ map);
    # wog_client.SeededPolicy adds it. The deterministic backend ignores it, so the chunk is unchanged.
    for seed in (7, np.uint64(2**64 - 1), np.int32(3)):
        obs = {**make_obs(rng), "noise_seed": seed}
        np.testing.assert_allclose(policy.infer(obs)["actions"], expected(obs), atol=1e-6)
    seeded = SeededPolicy(policy, seed=5)
    obs = make_obs(rng)
    np.testing.assert_allclose(seeded.infer(obs)["actions"], expected(obs), atol=1e-6)
    check(True, "noise_seed accepted as int, np.uint64, np.int32 and through wog_client.SeededPolicy")
    expect_runtime_error(port, key, {**make_obs(rng), "noise_seed": -1}, "'noise_seed': expected a non-negative",
                         "negative noise_seed")

    # Errors surface as the client's RuntimeError; the server keeps serving.
    expect_runtime_error(port, key, make_obs(rng, prompt="__fail__"), "inference failed", "backend error")
    expect_runtime_error(port, key, make_obs(rng, size=16), "expected image size 32x32", "wrong image size")
    bad = make_obs(rng)
    bad["observation/image"] = bad["observation/image"].astype(np.float32)
    expect_runtime_error(port, key, bad, "expected dtype |u1", "float32 image")
    bad = make_obs(rng)
    del bad["observation/image"]
    expect_runtime_error(port, key, bad, "missing key 'observation/image'", "missing image")
    try:
        websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port, api_key="wrong")
        check(False, "wrong API key refused")
    except Exception as e:  # websockets.exceptions.InvalidStatus
        check("401" in str(e), f"wrong API key refused ({type(e).__name__}: {e})")
    obs = make_obs(rng)
    np.testing.assert_allclose(policy.infer(obs)["actions"], expected(obs), atol=1e-6)
    check(True, "first connection still served after the errors")
    print("ALL OK")


if __name__ == "__main__":
    main()
