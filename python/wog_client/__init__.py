"""wog_client: drive a `wog serve` policy server from Python.

Dependencies: numpy, and openpi-client==0.1.2 for `wog_client.policy` (the server speaks openpi's websocket +
msgpack protocol, so openpi_client's `WebsocketClientPolicy` and `ActionChunkBroker` work unmodified).
`wog_client.chunking` is pure numpy and mirrors `crates/wog-serve/src/chunking.rs`.
"""

from wog_client.chunking import AdaptiveEnsembler, ReplanExecutor

__all__ = ["AdaptiveEnsembler", "ReplanExecutor"]
