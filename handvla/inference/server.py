"""A policy server speaking openpi's websocket + msgpack-numpy protocol, so openpi clients
(``openpi_client.websocket_client_policy.WebsocketClientPolicy``) work unchanged.

Protocol: on connect the server sends one binary frame, the metadata (msgpack dict: the server, the
model, and every observation key with its shape and dtype). Then each binary frame from the client is
an observation dict and gets one reply::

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
Inference runs in a worker thread pool (one worker by default: requests queue), so the event loop
keeps serving other clients while the model runs. At most ``max_connections`` clients are connected
at once; the handshake of one more is answered ``503 Service Unavailable`` (the health check is
always answered).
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
from handvla.inference.predictor import MAX_SAMPLES, InputError, Predictor
from handvla.inference.wire import WireError, packb, unpackb

log = logging.getLogger(__name__)

PROTOCOL = "openpi-websocket-msgpack-numpy"
REQUIRED_KEYS = ("image", "instruction", "state", "state_mask", "fov")
OPTIONAL_KEYS = ("action_mask", "samples", "seed")
DEFAULT_MAX_MESSAGE_BYTES = 16 << 20


@dataclass
class ServerConfig:
    """``max_message_bytes``: larger requests get an error reply (the connection stays open);
    frames above ``4 x`` that close the connection (websocket 1009) so memory stays bounded.
    ``max_connections``: clients connected at once (each holds up to one request in memory).
    ``openpi_chunks``: reply ``actions`` ``(16, D)`` (one sample) instead of ``(K, 16, D)``."""

    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    workers: int = 1
    max_connections: int = 64
    openpi_chunks: bool = False


def observation_spec(predictor: Predictor) -> dict[str, Any]:
    """Every observation key with its shape and dtype (``-1``: any size)."""
    dims = predictor.state_dims
    return {
        "image": {"shape": [-1, -1, 3], "dtype": "uint8", "required": True, "doc": "RGB image"},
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


def server_metadata(predictor: Predictor, openpi_chunks: bool = False) -> dict[str, Any]:
    dims = {"human": HUMAN_ACTION_DIM, "robot": predictor.embodiment.dim}
    if openpi_chunks:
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
        self.metadata = server_metadata(predictor, self.config.openpi_chunks)
        self._packed_metadata = packb(self.metadata)
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=self.config.workers, thread_name_prefix="handvla-infer"
        )
        self._server: Server | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self.port: int | None = None
        self.requests = 0
        self.errors = 0
        self.connections = 0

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
    def _infer(self, observation: dict[str, Any]) -> tuple[np.ndarray, float]:
        if self.config.openpi_chunks and observation.get("samples", 1) != 1:
            raise InputError("this server replies one chunk (--openpi-chunks): samples must be 1")
        start = time.monotonic()
        actions = self.predictor.predict(observation)
        if self.config.openpi_chunks:
            actions = actions[0]
        return np.ascontiguousarray(actions, dtype=np.float32), (time.monotonic() - start) * 1000.0

    async def _reply_error(self, ws: ServerConnection, message: str) -> None:
        self.errors += 1
        await ws.send(f"error: {message}")

    async def _handler(self, ws: ServerConnection) -> None:
        loop = asyncio.get_running_loop()
        prev_total_ms: float | None = None
        self.connections += 1
        try:
            await ws.send(self._packed_metadata)
            async for message in ws:
                start = time.monotonic()
                self.requests += 1
                if isinstance(message, str):
                    await self._reply_error(ws, "send observations as binary msgpack frames, not text")
                    continue
                if len(message) > self.config.max_message_bytes:
                    await self._reply_error(
                        ws,
                        f"message of {len(message)} bytes exceeds the limit of "
                        f"{self.config.max_message_bytes}",
                    )
                    continue
                try:
                    observation = check_keys(unpackb(message))
                    actions, infer_ms = await loop.run_in_executor(self._executor, self._infer, observation)
                except (WireError, InputError) as err:
                    await self._reply_error(ws, str(err))
                    continue
                except ValueError as err:  # raised by the model on inputs it cannot take
                    await self._reply_error(ws, f"{type(err).__name__}: {err}")
                    continue
                except Exception as err:
                    log.exception("inference failed")
                    await self._reply_error(ws, f"internal error: {type(err).__name__}: {err}")
                    continue
                timing = {"infer_ms": infer_ms}
                server_timing = {"infer_ms": infer_ms}
                if prev_total_ms is not None:
                    server_timing["prev_total_ms"] = prev_total_ms
                await ws.send(
                    packb({"actions": actions, "policy_timing": timing, "server_timing": server_timing})
                )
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

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
