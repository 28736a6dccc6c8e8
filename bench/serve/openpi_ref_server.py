"""openpi's WebsocketPolicyServer design, reimplemented minimally for the serving benchmark.

openpi's server (openpi/serving/websocket_policy_server.py) is not on PyPI; this follows its documented behaviour:
websockets asyncio server with compression=None and max_size=None, a /healthz process_request hook, one msgpack
metadata frame on accept, then per request `msgpack_numpy.unpackb` -> policy.infer -> `server_timing` {infer_ms,
prev_total_ms} -> `Packer().pack`, and a traceback text frame + close 1011 on errors. The policy is trivial: the
same deterministic function as wog-serve's test backend (crates/wog-serve/src/testing.rs), vectorised in numpy.

Usage: python openpi_ref_server.py [PORT]
"""

import asyncio
import http
import sys
import time
import traceback

import numpy as np
import websockets.asyncio.server as _server
import websockets.frames
from openpi_client import msgpack_numpy

HORIZON, ACTION_DIM = 16, 7
_T = np.arange(1, HORIZON + 1, dtype=np.float64)[:, None]
_D = np.arange(1, ACTION_DIM + 1, dtype=np.float64)[None, :]


def _fnv1a64(data: bytes) -> int:
    h = 0xCBF29CE484222325
    for b in data:
        h ^= b
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


class TrivialPolicy:
    metadata = {"model": "openpi-reference-trivial", "action_dim": ACTION_DIM, "action_horizon": HORIZON}

    def infer(self, obs):
        m = obs["observation/image"].mean(dtype=np.float64)
        wrist = obs.get("observation/wrist_image")
        w = 0.0 if wrist is None else wrist.mean(dtype=np.float64)
        state = obs.get("observation/state")
        s = 0.0 if state is None else float(np.asarray(state, dtype=np.float32).sum(dtype=np.float64))
        h = (_fnv1a64(obs["prompt"].encode()) % 1000) / 1000.0
        a = np.sin(0.1 * _T * _D + m / 255.0) + 0.5 * w / 255.0 + 0.01 * s + h
        return {"actions": a.astype(np.float32)}


class WebsocketPolicyServer:
    def __init__(self, policy, host="127.0.0.1", port=8000):
        self._policy, self._host, self._port = policy, host, port

    def serve_forever(self):
        asyncio.run(self.run())

    async def run(self):
        async with _server.serve(
            self._handler, self._host, self._port, compression=None, max_size=None, process_request=_health_check
        ) as server:
            await server.serve_forever()

    async def _handler(self, websocket):
        packer = msgpack_numpy.Packer()
        await websocket.send(packer.pack(self._policy.metadata))
        prev_total_time = None
        while True:
            try:
                start_time = time.monotonic()
                obs = msgpack_numpy.unpackb(await websocket.recv())
                infer_time = time.monotonic()
                action = self._policy.infer(obs)
                infer_time = time.monotonic() - infer_time
                action["server_timing"] = {"infer_ms": infer_time * 1000}
                if prev_total_time is not None:
                    action["server_timing"]["prev_total_ms"] = prev_total_time * 1000
                await websocket.send(packer.pack(action))
                prev_total_time = time.monotonic() - start_time
            except websockets.ConnectionClosed:
                break
            except Exception:
                await websocket.send(traceback.format_exc())
                await websocket.close(
                    code=websockets.frames.CloseCode.INTERNAL_ERROR,
                    reason="Internal server error. Traceback included in previous frame.",
                )
                raise


def _health_check(connection, request):
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None


if __name__ == "__main__":
    WebsocketPolicyServer(TrivialPolicy(), port=int(sys.argv[1]) if len(sys.argv) > 1 else 8000).serve_forever()
