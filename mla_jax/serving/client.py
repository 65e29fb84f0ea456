"""A client of the policy server's protocol (what ``openpi_client.WebsocketClientPolicy`` does).

    client = PolicyClient("ws://localhost:8000")
    client.metadata                      # the policy's metadata dict
    client.infer(obs)["actions"]         # f32[H, D]
    client.infer_batch([obs, ...])["actions"]   # f32[N, H, D] in one round trip
"""
from __future__ import annotations

from typing import Any, Optional, Sequence

from mla_jax.serving import msgpack_numpy
from mla_jax.serving.server import BATCH_KEY


class PolicyClient:
    def __init__(self, uri: str = "ws://localhost:8000", *, open_timeout: float = 60.0):
        from websockets.sync.client import connect

        self.uri = uri
        self._ws = connect(uri, compression=None, max_size=None, open_timeout=open_timeout)
        self.metadata = msgpack_numpy.unpackb(self._ws.recv())

    def _round_trip(self, payload: Any) -> dict:
        self._ws.send(msgpack_numpy.packb(payload))
        answer = self._ws.recv()
        if isinstance(answer, str):  # the server's error frame (it then closes the connection)
            raise RuntimeError(f"policy server error: {answer}")
        return msgpack_numpy.unpackb(answer)

    def infer(self, observation: dict) -> dict:
        return self._round_trip(observation)

    def infer_batch(self, observations: Sequence[dict]) -> dict:
        return self._round_trip({BATCH_KEY: list(observations)})

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc: Optional[BaseException]) -> None:
        self.close()
