"""Drive a running `wog serve` with the UNMODIFIED openpi-client (0.1.2).

usage: openpi_client_drive.py PORT ACTION_HORIZON ACTION_DIM IMAGE_SIZE
Exits non-zero (with one line naming what failed) on any mismatch.
"""

import sys

import numpy as np
from openpi_client import action_chunk_broker, websocket_client_policy


def main() -> None:
    port, horizon, dim, size = (int(x) for x in sys.argv[1:5])
    policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)

    meta = policy.get_server_metadata()
    assert meta["action_horizon"] == horizon, f"metadata action_horizon {meta!r}"
    assert meta["action_dim"] == dim, f"metadata action_dim {meta!r}"
    assert list(meta["image_size"]) == [size, size], f"metadata image_size {meta!r}"
    assert isinstance(meta["model"], str) and meta["model"], f"metadata model {meta!r}"

    rng = np.random.default_rng(0)
    obs = {"observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8), "prompt": "push the block"}
    out = policy.infer(obs)
    a = out["actions"]
    assert isinstance(a, np.ndarray), f"actions is {type(a)}"
    assert a.shape == (horizon, dim), f"actions shape {a.shape}, expected {(horizon, dim)}"
    assert a.dtype == np.float32, f"actions dtype {a.dtype}"
    assert np.isfinite(a).all(), "actions not finite"
    assert "infer_ms" in out["server_timing"], f"server_timing {out.get('server_timing')!r}"

    # ActionChunkBroker over the server: execute 8 of each chunk, then re-plan (the paper's protocol).
    calls = []

    class Counting:
        def infer(self, o):
            r = policy.infer(o)
            calls.append(r["actions"].copy())
            return r

        def reset(self):
            pass

    broker = action_chunk_broker.ActionChunkBroker(Counting(), action_horizon=8)
    steps = [broker.infer(obs)["actions"] for _ in range(16)]
    assert len(calls) == 2, f"broker made {len(calls)} server calls for 16 steps of 8, expected 2"
    for i, s in enumerate(steps):
        assert s.shape == (dim,), f"broker step {i} shape {s.shape}"
        np.testing.assert_array_equal(s, calls[i // 8][i % 8])

    # A wrong-size image: the server answers one text line, the client raises RuntimeError.
    bad = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
    try:
        bad.infer({"observation/image": np.zeros((size + 3, size, 3), dtype=np.uint8), "prompt": "x"})
    except RuntimeError as e:
        assert "image" in str(e), f"error line does not mention the image: {e}"
    else:
        raise AssertionError("a wrong-size image did not raise RuntimeError")

    # The server keeps serving other clients after an error.
    again = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
    assert again.infer(obs)["actions"].shape == (horizon, dim)
    print("openpi-client OK")


if __name__ == "__main__":
    main()
