"""CPU cost of openpi's protocol in Python: msgpack_numpy.unpackb(request) + Packer().pack(reply), no sockets.

Usage: python codec_python.py [SIZE] [ITERS] -> one JSON line. Compare with `wog-serve-bench codec`.
"""

import json
import sys
import time

import numpy as np
from openpi_client import msgpack_numpy

size = int(sys.argv[1]) if len(sys.argv) > 1 else 224
n = int(sys.argv[2]) if len(sys.argv) > 2 else 2000
rng = np.random.default_rng(0)
obs = {
    "observation/image": rng.integers(0, 256, size=(size, size, 3), dtype=np.uint8),
    "observation/wrist_image": rng.integers(0, 256, size=(size, size, 3), dtype=np.uint8),
    "observation/state": rng.normal(size=8).astype(np.float32),
    "prompt": "put the red block in the drawer",
}
frame = msgpack_numpy.packb(obs)
reply = {"actions": rng.normal(size=(16, 7)).astype(np.float32), "server_timing": {"infer_ms": 1.0, "prev_total_ms": 2.0}}
packer = msgpack_numpy.Packer()
times = []
for i in range(n + n // 10):
    t0 = time.perf_counter()
    o = msgpack_numpy.unpackb(frame)
    # openpi's server hands numpy views to the policy; a policy that keeps the image copies it (as wog-serve does).
    img = np.array(o["observation/image"])
    out = packer.pack(reply)
    times.append((time.perf_counter() - t0) * 1e6)
times = np.array(times[n // 10:])
print(json.dumps({"codec": "openpi msgpack_numpy (Python)", "size": size, "frame_bytes": len(frame), "iters": n,
                  "p50_us": round(float(np.median(times)), 1), "mean_us": round(float(times.mean()), 1)}))
