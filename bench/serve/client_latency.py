"""One openpi_client (0.1.2, unmodified) against a server: round-trip latency of policy.infer, LIBERO-like obs.

Usage: python client_latency.py PORT [REQUESTS] [SIZE] [WARMUP]  -> one JSON line (p50_ms, p99_ms, mean_ms).
"""

import json
import sys
import time

import numpy as np
from openpi_client import websocket_client_policy

port = int(sys.argv[1])
n = int(sys.argv[2]) if len(sys.argv) > 2 else 300
size = int(sys.argv[3]) if len(sys.argv) > 3 else 224
warmup = int(sys.argv[4]) if len(sys.argv) > 4 else 20
rng = np.random.default_rng(0)
obs = {
    "observation/image": rng.integers(0, 256, size=(size, size, 3), dtype=np.uint8),
    "observation/wrist_image": rng.integers(0, 256, size=(size, size, 3), dtype=np.uint8),
    "observation/state": rng.normal(size=8).astype(np.float32),
    "prompt": "put the red block in the drawer",
}
policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
meta = policy.get_server_metadata()
want = (int(meta.get("action_horizon", 16)), int(meta.get("action_dim", 7)))
for _ in range(warmup):
    policy.infer(obs)
lat = []
for _ in range(n):
    t0 = time.perf_counter()
    out = policy.infer(obs)
    lat.append((time.perf_counter() - t0) * 1e3)
    assert out["actions"].shape == want and out["actions"].dtype == np.float32, (out["actions"].shape, want)
lat = np.sort(np.array(lat))
print(json.dumps({"port": port, "client": "openpi_client", "requests": n, "size": size,
                  "p50_ms": round(float(np.percentile(lat, 50)), 3), "p99_ms": round(float(np.percentile(lat, 99)), 3),
                  "mean_ms": round(float(lat.mean()), 3)}))
