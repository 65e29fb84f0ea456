"""An openpi-compatible websocket policy server with request batching.

Protocol (openpi's ``websocket_policy_server`` / ``openpi_client``): websockets without
compression; on connect the server sends one binary msgpack frame with the policy's metadata; then
each binary frame from the client is one observation dict and gets one binary frame back with
``actions`` f32[action_horizon, action_dim] and timing dicts (``policy_timing.infer_ms``,
``server_timing.infer_ms``, ``server_timing.prev_total_ms`` from the second request on). On a bad
request the server sends the error as a text frame and closes that connection with code 1011 (the
client raises); other connections are not affected. ``GET /healthz`` answers 200.

Beyond openpi: a request ``{"observations": [obs, obs, ...]}`` is an explicit batch (parallel
simulated evaluation) answered with ``actions`` f32[N, H, D]; and concurrent requests from
different clients are coalesced into one jitted call (:class:`Batcher`, up to ``max_batch``
observations or ``max_wait_ms`` after the first), run on a worker thread so the event loop keeps
serving while the policy computes.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import http
import logging
import time
from typing import Any, Optional

from mla_jax.serving import msgpack_numpy
from mla_jax.serving.policy import RequestError, ServedPolicy, shape_key

log = logging.getLogger(__name__)

BATCH_KEY = "observations"
DEFAULT_MAX_MESSAGE = 64 * 1024 * 1024


@dataclasses.dataclass
class _Pending:
    requests: list
    future: asyncio.Future
    key: tuple


class Batcher:
    """Coalesces concurrent requests into batched ``ServedPolicy.infer`` calls on one worker thread.

    ``submit(requests)`` returns the actions of those requests (f32[len, H, D]). The first waiting
    submission opens a batch; others with the same shapes join it until it holds ``max_batch``
    observations, or one submission from every open connection (``clients``, kept by the
    server: a connection waits for its answer before it sends again, so no one else can come),
    or ``max_wait_ms`` have passed. ``max_wait_ms = 0`` (or ``batching=False``) runs each
    submission alone, in arrival order. A lone client is therefore never kept waiting.
    """

    def __init__(self, policy: ServedPolicy, *, max_wait_ms: float = 5.0, batching: bool = True):
        self.policy = policy
        self.max_batch = policy.max_batch
        self.max_wait = max_wait_ms / 1000.0 if batching else 0.0
        self._queue: Optional[asyncio.Queue] = None
        self._worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        self._task: Optional[asyncio.Task] = None
        self.calls = 0  # policy calls made (for tests and benchmarks)
        self.clients = 0  # open connections (PolicyServer counts them); 0: unknown, wait the full time

    def start(self) -> None:
        self._queue = asyncio.Queue()
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        self._worker.shutdown(wait=True)

    async def submit(self, requests: list) -> Any:
        future = asyncio.get_running_loop().create_future()
        await self._queue.put(_Pending(requests, future, shape_key(requests[0])))
        return await future

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        held: list[_Pending] = []  # arrived during a batch but with other shapes: next batch
        while True:
            first = held.pop(0) if held else await self._queue.get()
            group, size = [first], len(first.requests)
            deadline = loop.time() + self.max_wait
            while size < self.max_batch and self.max_wait > 0 and not 0 < self.clients <= len(group) + len(held):
                timeout = deadline - loop.time()
                if timeout <= 0:
                    break
                try:
                    item = await asyncio.wait_for(self._queue.get(), timeout)
                except asyncio.TimeoutError:
                    break
                if item.key == first.key and size + len(item.requests) <= self.max_batch:
                    group.append(item)
                    size += len(item.requests)
                else:
                    held.append(item)
            live = [p for p in group if not p.future.cancelled()]
            if not live:
                continue
            requests = [r for p in live for r in p.requests]
            self.calls += 1
            try:
                actions = await loop.run_in_executor(self._worker, self.policy.infer, requests)
            except Exception as error:  # noqa: BLE001 (reported to every waiting client)
                for p in live:
                    if not p.future.done():
                        p.future.set_exception(error)
                continue
            start = 0
            for p in live:
                n = len(p.requests)
                if not p.future.done():
                    p.future.set_result(actions[start:start + n])
                start += n


class PolicyServer:
    """Serves one :class:`ServedPolicy` over websockets (see the module docstring)."""

    def __init__(self, policy: ServedPolicy, *, host: str = "0.0.0.0", port: int = 8000, max_wait_ms: float = 5.0,
                 batching: bool = True, max_message_bytes: int = DEFAULT_MAX_MESSAGE):
        self.policy = policy
        self.host, self.port = host, port
        self.batcher = Batcher(policy, max_wait_ms=max_wait_ms, batching=batching)
        self.max_message_bytes = max_message_bytes
        self._metadata = msgpack_numpy.packb(policy.metadata())
        self._server = None

    @staticmethod
    def _health(connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    def _parse(self, message) -> tuple[list, bool]:
        if isinstance(message, str):
            raise RequestError("expected a binary msgpack frame, got a text frame")
        payload = msgpack_numpy.unpackb(message)
        if isinstance(payload, dict) and BATCH_KEY in payload:
            items = payload[BATCH_KEY]
            if set(payload) != {BATCH_KEY} or not isinstance(items, list) or not items:
                raise RequestError(f"a batched request is {{'{BATCH_KEY}': [obs, ...]}} with at least one "
                                   "observation and no other key")
            requests = []
            for i, item in enumerate(items):
                try:
                    requests.append(self.policy.validate(item))
                except RequestError as error:
                    raise RequestError(f"{BATCH_KEY}[{i}]: {error}") from None
            if len({shape_key(r) for r in requests}) != 1:
                raise RequestError("the observations of one batched request must share their image and "
                                   "point-cloud shapes")
            return requests, True
        return [self.policy.validate(payload)], False

    async def _handle(self, websocket) -> None:
        from websockets.exceptions import ConnectionClosed

        peer = getattr(websocket, "remote_address", None)
        log.info("connection from %s", peer)
        prev_total_ms = None
        self.batcher.clients += 1
        try:
            await websocket.send(self._metadata)
            async for message in websocket:
                start = time.monotonic()
                try:
                    requests, batched = self._parse(message)
                    infer_start = time.monotonic()
                    actions = await self.batcher.submit(requests)
                    infer_ms = (time.monotonic() - infer_start) * 1000.0
                except (RequestError, msgpack_numpy.WireFormatError) as error:
                    log.info("bad request from %s: %s", peer, error)
                    await websocket.send(f"error: {error}")
                    await websocket.close(1011, "bad request")
                    return
                except Exception as error:  # noqa: BLE001 (the policy failed: tell the client, keep serving)
                    log.exception("policy error for %s", peer)
                    await websocket.send(f"error: policy failed: {type(error).__name__}: {error}")
                    await websocket.close(1011, "internal error")
                    return
                response = {"actions": actions if batched else actions[0],
                            "policy_timing": {"infer_ms": infer_ms},
                            "server_timing": {"infer_ms": infer_ms}}
                if prev_total_ms is not None:
                    response["server_timing"]["prev_total_ms"] = prev_total_ms
                await websocket.send(msgpack_numpy.packb(response))
                prev_total_ms = (time.monotonic() - start) * 1000.0
        except ConnectionClosed:
            log.info("connection from %s closed", peer)
        finally:
            self.batcher.clients -= 1

    async def serve(self, ready: Optional[asyncio.Event] = None, stop: Optional[asyncio.Event] = None) -> None:
        """Serves until ``stop`` is set (forever when None); sets ``ready`` once listening."""
        from websockets.asyncio.server import serve

        self.batcher.start()
        try:
            async with serve(self._handle, self.host, self.port, compression=None,
                             max_size=self.max_message_bytes, process_request=self._health) as server:
                self._server = server
                self.port = server.sockets[0].getsockname()[1]  # the real port when 0 was asked
                log.info("serving %s on ws://%s:%d", self.policy.checkpoint, self.host, self.port)
                if ready is not None:
                    ready.set()
                await (stop.wait() if stop is not None else asyncio.Future())
        finally:
            await self.batcher.stop()
