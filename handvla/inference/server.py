"""A policy server speaking openpi's websocket + msgpack-numpy protocol, so openpi clients
(``openpi_client.websocket_client_policy.WebsocketClientPolicy``) work unchanged.

Protocol: on connect the server sends one binary frame, the metadata (msgpack dict: the server, the
model, every observation key with its shape and dtype, and the limits below). Then each binary frame
from the client is an observation dict and gets one reply::

    {"image": (H, W, 3) uint8, "instruction": "Left hand: ... Right hand: ...",
     "state": float32 (122,) raw human state or (36,) raw XHand state, "state_mask": bool (2,),
     "fov": float32 (2,) radians, optional "action_mask": bool (2,) or (16, 2), "samples": int,
     "seed": int}
    -> {"actions": float32 (K, 16, D) un-normalised (D = 102 human, 36 XHand),
        "policy_timing": {"infer_ms": ...}, "server_timing": {"infer_ms": ..., "prev_total_ms": ...}}

With ``openpi_chunks`` (``handvla serve --openpi-chunks``) the reply is one chunk ``(16, D)``, the
layout openpi policies return and openpi's ``ActionChunkBroker`` slices step by step (it takes the
first axis of every array as time); ``samples`` must then be 1.

A malformed request (bad msgpack, wrong keys, shapes, dtypes, units, oversized) is answered with a
text frame ``"error: ..."`` and the connection stays open (openpi clients raise on any text frame).
``GET /healthz`` answers ``OK``. The server binds to 127.0.0.1 unless told otherwise; with a token,
the websocket handshake must carry ``Authorization: Api-Key <token>`` (what openpi clients send).

Bounds, so that no request can take the server's memory or time from the other clients (all in the
metadata frame under ``limits``; the image bounds also under ``observation.image``):

* Images: each side within ``MIN_IMAGE_SIDE .. MAX_IMAGE_SIDE`` px (16 .. 4096) and an aspect ratio
  of at most ``MAX_IMAGE_ASPECT`` (8; `handvla.inference.limits`), checked by
  `handvla.inference.predictor.check_image_size` right after decoding, before any resize (the model
  scales the short side to 224 px, so a 1 x 8192 image would otherwise become a 224 x 1.8 M one).
* Messages: at most ``max_message_bytes`` per request; decoding (`handvla.inference.wire.unpackb`,
  bounded in containers, lengths and depth) runs in a thread, off the event loop.
* Memory across clients: every request is charged twice its size (the frame and the arrays decoded
  from it) from its arrival until its reply is sent; one that would take the total over
  ``max_inflight_bytes`` is answered ``"error: server busy ..."`` at once. Each connection buffers at
  most one more frame while its request is answered.
* Time: a client from which no complete request arrives for ``idle_timeout`` seconds is disconnected
  (close code 1000, reason ``idle timeout``), so idle clients free their slot (an openpi client that
  pauses longer must reconnect). At most ``max_connections`` clients are connected at once; the
  handshake of one more is answered ``503 Service Unavailable`` (the health check always is).

Decoding and the input checks run in a small thread pool of their own and inference in a pool of
``workers`` threads (one by default: requests queue), so the event loop keeps serving other clients
and a bad request is answered without waiting for another client's inference.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import http
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

import handvla
from handvla.actions.layout import CHUNK, HUMAN_ACTION_DIM, HUMAN_STATE_DIM
from handvla.inference.limits import (
    DEFAULT_IDLE_TIMEOUT_S,
    DEFAULT_MAX_INFLIGHT_BYTES,
    DEFAULT_MAX_MESSAGE_BYTES,
    MAX_IMAGE_ASPECT,
    MAX_IMAGE_SIDE,
    MIN_IMAGE_SIDE,
)
from handvla.inference.predictor import MAX_SAMPLES, InputError, Predictor, check_image
from handvla.inference.wire import WireError, packb, unpackb

log = logging.getLogger(__name__)

PROTOCOL = "openpi-websocket-msgpack-numpy"
REQUIRED_KEYS = ("image", "instruction", "state", "state_mask", "fov")
OPTIONAL_KEYS = ("action_mask", "samples", "seed")
DECODE_WORKERS = 2


@dataclass
class ServerConfig:
    """``max_message_bytes``: larger requests get an error reply (the connection stays open);
    frames above ``4 x`` that close the connection (websocket 1009) so memory stays bounded.
    ``max_inflight_bytes``: the memory budget of all requests being answered (see the module doc);
    at least twice ``max_message_bytes``, so that one request of the largest size fits.
    ``max_connections``: clients connected at once (each holds up to one request in memory).
    ``idle_timeout``: seconds without a request after which a client is disconnected.
    ``openpi_chunks``: reply ``actions`` ``(16, D)`` (one sample) instead of ``(K, 16, D)``."""

    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    max_inflight_bytes: int = DEFAULT_MAX_INFLIGHT_BYTES
    workers: int = 1
    max_connections: int = 64
    idle_timeout: float = DEFAULT_IDLE_TIMEOUT_S
    openpi_chunks: bool = False

    def __post_init__(self) -> None:
        if self.max_message_bytes < 1 or self.max_inflight_bytes < 2 * self.max_message_bytes:
            raise ValueError(
                f"max_inflight_bytes ({self.max_inflight_bytes}) must be at least twice max_message_bytes "
                f"({self.max_message_bytes}) > 0"
            )
        if self.idle_timeout <= 0 or self.workers < 1 or self.max_connections < 1:
            raise ValueError("idle_timeout must be > 0, workers and max_connections >= 1")


def observation_spec(predictor: Predictor) -> dict[str, Any]:
    """Every observation key with its shape and dtype (``-1``: any size)."""
    dims = predictor.state_dims
    return {
        "image": {
            "shape": [-1, -1, 3], "dtype": "uint8", "required": True, "min_side": MIN_IMAGE_SIDE,
            "max_side": MAX_IMAGE_SIDE, "max_aspect": MAX_IMAGE_ASPECT,
            "doc": f"RGB image, sides {MIN_IMAGE_SIDE}..{MAX_IMAGE_SIDE} px, aspect <= {MAX_IMAGE_ASPECT:g}",
        },
        "instruction": {
            "shape": [], "dtype": "str", "required": True, "doc": "'Left hand: ... Right hand: ...'",
        },
        "state": {
            "shape": [dims.get("human", dims.get("robot", HUMAN_STATE_DIM))],
            "shapes": {k: [v] for k, v in dims.items()},
            "dtype": "float32",
            "required": True,
            "doc": "raw (un-normalised) state: 122 human [L51, betaL10, R51, betaR10] or the robot's",
        },
        "state_mask": {"shape": [2], "dtype": "bool", "required": True, "doc": "hands present (L, R)"},
        "fov": {"shape": [2], "dtype": "float32", "required": True, "doc": "(fov_x, fov_y) radians"},
        "action_mask": {
            "shape": [2], "shapes": {"per_step": [CHUNK, 2]}, "dtype": "bool", "required": False,
            "doc": "hands to predict (default: state_mask)",
        },
        "samples": {"shape": [], "dtype": "int", "required": False, "doc": f"chunks, 1..{MAX_SAMPLES}"},
        "seed": {"shape": [], "dtype": "int", "required": False, "doc": "sampling seed"},
    }  # fmt: skip


def server_metadata(predictor: Predictor, config: ServerConfig) -> dict[str, Any]:
    """The metadata frame sent on connect: model, observation spec, reply layout and the server's limits."""
    dims = {"human": HUMAN_ACTION_DIM, "robot": predictor.embodiment.dim}
    if config.openpi_chunks:
        actions_shape, doc = [CHUNK, -1], "one un-normalised chunk (16, D), as openpi policies reply"
    else:
        actions_shape, doc = [-1, CHUNK, -1], "un-normalised chunks (samples, 16, D)"
    return {
        "server": "handvla",
        "version": getattr(handvla, "__version__", "0"),
        "protocol": PROTOCOL,
        "embodiment": predictor.embodiment.name,
        "state_dims": predictor.state_dims,
        "observation": observation_spec(predictor),
        "actions": {
            "shape": actions_shape,
            "dtype": "float32",
            "dims": {k: dims[k] for k in predictor.state_dims},
            "doc": f"{doc}; human: per-step wrist deltas + absolute fingers",
        },
        "num_ddim_steps": predictor.num_ddim_steps,
        "cfg_scale": predictor.cfg_scale,
        "limits": {
            "max_message_bytes": config.max_message_bytes,
            "max_inflight_bytes": config.max_inflight_bytes,
            "idle_timeout_s": config.idle_timeout,
            "max_connections": config.max_connections,
            "image": {"min_side": MIN_IMAGE_SIDE, "max_side": MAX_IMAGE_SIDE, "max_aspect": MAX_IMAGE_ASPECT},
        },
    }


def check_keys(observation: Any) -> dict[str, Any]:
    """The observation dict with known keys only, else `InputError` naming the problem."""
    if not isinstance(observation, dict):
        raise InputError(f"a request must be a dict of observation keys, got {type(observation).__name__}")
    keys = {k.decode("utf-8", "replace") if isinstance(k, bytes) else k for k in observation}
    if not all(isinstance(k, str) for k in keys):
        raise InputError("observation keys must be strings")
    missing = [k for k in REQUIRED_KEYS if k not in keys]
    unknown = sorted(keys - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
    if missing or unknown:
        parts = []
        if missing:
            parts.append(f"missing keys {missing}")
        if unknown:
            parts.append(f"unknown keys {unknown}")
        raise InputError(
            f"{'; '.join(parts)} (expected {list(REQUIRED_KEYS)} + optional {list(OPTIONAL_KEYS)})"
        )
    return {k.decode() if isinstance(k, bytes) else k: v for k, v in observation.items()}


class PolicyServer:
    """Serve ``predictor`` over websockets (`serve_forever`, or `start` / `stop` in a thread)."""

    def __init__(self, predictor: Predictor, config: ServerConfig | None = None):
        self.predictor = predictor
        self.config = config or ServerConfig()
        self.metadata = server_metadata(predictor, self.config)
        self._packed_metadata = packb(self.metadata)
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=self.config.workers, thread_name_prefix="handvla-infer"
        )
        self._decoder = concurrent.futures.ThreadPoolExecutor(
            max_workers=DECODE_WORKERS, thread_name_prefix="handvla-decode"
        )
        self._server: Server | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self.port: int | None = None
        self.requests = 0
        self.errors = 0
        self.connections = 0
        self.inflight_bytes = 0  # charged by the requests being answered (event-loop thread only)

    # -- HTTP side: health check and authentication -------------------------------------------
    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path.split("?")[0] == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.config.token is not None:
            given = request.headers.get("Authorization", "")
            expected = f"Api-Key {self.config.token}"
            if not hmac.compare_digest(given.encode(), expected.encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        if self.connections >= self.config.max_connections:
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE,
                f"server busy: {self.connections} clients connected (limit {self.config.max_connections})\n",
            )
        return None

    # -- websocket side -----------------------------------------------------------------------
    @staticmethod
    def _decode(message: bytes) -> dict[str, Any]:
        """The observation of a frame, its keys and image size checked (in the decode pool)."""
        observation = check_keys(unpackb(message))
        check_image(observation["image"])
        return observation

    def _infer(self, observation: dict[str, Any]) -> tuple[np.ndarray, float]:
        if self.config.openpi_chunks and observation.get("samples", 1) != 1:
            raise InputError("this server replies one chunk (--openpi-chunks): samples must be 1")
        start = time.monotonic()
        actions = self.predictor.predict(observation)
        if self.config.openpi_chunks:
            actions = actions[0]
        return np.ascontiguousarray(actions, dtype=np.float32), (time.monotonic() - start) * 1000.0

    def _error(self, message: str) -> str:
        self.errors += 1
        return f"error: {message}"

    async def _answer(self, message: bytes | str, prev_total_ms: float | None) -> bytes | str:
        """The reply frame to one request: the packed actions, or an ``"error: ..."`` text."""
        if isinstance(message, str):
            return self._error("send observations as binary msgpack frames, not text")
        size = len(message)
        if size > self.config.max_message_bytes:
            return self._error(
                f"message of {size} bytes exceeds the limit of {self.config.max_message_bytes}"
            )
        charge = 2 * size
        if self.inflight_bytes + charge > self.config.max_inflight_bytes:
            return self._error(
                f"server busy: {self.inflight_bytes} bytes of requests in flight, this one needs {charge} "
                f"(limit {self.config.max_inflight_bytes}); retry later"
            )
        loop = asyncio.get_running_loop()
        self.inflight_bytes += charge
        try:
            observation = await loop.run_in_executor(self._decoder, self._decode, message)
            actions, infer_ms = await loop.run_in_executor(self._executor, self._infer, observation)
        except (WireError, InputError) as err:
            return self._error(str(err))
        except ValueError as err:  # raised by the model on inputs it cannot take
            return self._error(f"{type(err).__name__}: {err}")
        except Exception as err:
            log.exception("inference failed")
            return self._error(f"internal error: {type(err).__name__}: {err}")
        finally:
            self.inflight_bytes -= charge
        server_timing = {"infer_ms": infer_ms}
        if prev_total_ms is not None:
            server_timing["prev_total_ms"] = prev_total_ms
        reply = {"actions": actions, "policy_timing": {"infer_ms": infer_ms}, "server_timing": server_timing}
        return packb(reply)

    async def _next_message(self, ws: ServerConnection) -> bytes | str | None:
        """The next frame, or None after closing a connection idle for ``idle_timeout`` seconds."""
        try:
            return await asyncio.wait_for(ws.recv(), self.config.idle_timeout)
        except TimeoutError:
            log.info("closing a connection idle for %g s", self.config.idle_timeout)
            await ws.close(reason="idle timeout")
            return None

    async def _handler(self, ws: ServerConnection) -> None:
        prev_total_ms: float | None = None
        self.connections += 1
        try:
            await ws.send(self._packed_metadata)
            while (message := await self._next_message(ws)) is not None:
                start = time.monotonic()
                self.requests += 1
                reply = await self._answer(message, prev_total_ms)
                await ws.send(reply)
                if isinstance(reply, bytes):
                    prev_total_ms = (time.monotonic() - start) * 1000.0
        except ConnectionClosed:
            pass
        finally:
            self.connections -= 1

    async def _open(self) -> Server:
        server = await serve(
            self._handler,
            self.config.host,
            self.config.port,
            process_request=self._process_request,
            compression=None,
            max_size=4 * self.config.max_message_bytes,
            max_queue=1,  # at most one frame waits while a request is answered
        )
        self.port = server.sockets[0].getsockname()[1] if server.sockets else self.config.port
        return server

    async def serve_forever(self) -> None:
        self._server = await self._open()
        log.info("serving on ws://%s:%d", self.config.host, self.port)
        self._ready.set()
        await self._server.serve_forever()

    def start(self, timeout: float = 30.0) -> PolicyServer:
        """Serve from a background thread (``port=0`` picks a free port, see `port`)."""

        def run() -> None:
            self._loop = asyncio.new_event_loop()
            try:
                self._loop.run_until_complete(self.serve_forever())
            except asyncio.CancelledError:
                pass
            finally:
                self._loop.close()

        self._thread = threading.Thread(target=run, name="handvla-serve", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError("the policy server did not start")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._server is not None:
            self._loop.call_soon_threadsafe(self._server.close)
        if self._thread is not None:
            self._thread.join(timeout=10)
        self._executor.shutdown(wait=False, cancel_futures=True)
        self._decoder.shutdown(wait=False, cancel_futures=True)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
