"""A real chat-completions HTTP server on 127.0.0.1 for the captioning / pipeline tests.

Used through the ``vlm_server`` fixture of ``tests/conftest.py`` (function scope) or `running_server`
(any scope); ``tests/`` is on ``sys.path`` (pytest's default "prepend" import mode puts the root
conftest's folder there), so test modules can ``from vlm_server import ChatServer``.
"""

from __future__ import annotations

import base64
import json
import re
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np


class ChatServer(ThreadingHTTPServer):
    """A chat-completions server for tests.

    Instruction requests (with images) are checked (8 decodable JPEG/PNG data URLs, the hand named
    in the text); the segment is recognised from the grey level of the first image's corner (frame
    ``i`` of the test video is uniformly ``4 * i``), and answered from ``answers[(side, frame)]``
    (else ``default_answer``).
    Rephrase requests get 5 variants of the quoted instruction. ``failures`` holds statuses (or
    ``(status, retry_after)``) served before any real answer; ``malformed`` the start frames whose
    instruction request gets a non-JSON body; ``delay`` seconds are slept per request.

    Hostile endpoints, for the client's bounds: ``trickle`` > 0 writes every response (status line
    and headers included) one byte per ``trickle`` seconds; ``reply_padding`` pads every JSON body
    with that many spaces, and ``send_length = False`` leaves out ``Content-Length`` (the body then
    ends when the connection closes).
    """

    daemon_threads = True

    def __init__(self):
        super().__init__(("127.0.0.1", 0), Handler)
        self.lock = threading.Lock()
        self.hits = 0
        self.bodies: list[dict] = []
        self.headers_seen: list[dict] = []
        self.problems: list[str] = []
        self.answers: dict[tuple[str, int], str] = {}
        self.default_answer = "N/A"  # for segments not in answers ("{side}" is the hand named)
        self.require_trajectory = True  # refuse images where no trajectory is drawn
        self.failures: list = []
        self.malformed: set[int] = set()
        self.delay = 0.0
        self.first_delay = 0.0
        self.inflight = 0
        self.max_inflight = 0
        self.rephrase_style = "json"
        self.trickle = 0.0
        self.reply_padding = 0
        self.send_length = True

    def handle_error(self, request, client_address) -> None:
        if not isinstance(sys.exc_info()[1], ConnectionError):  # a client that timed out and left
            super().handle_error(request, client_address)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/v1"


def _decode_images(content: list) -> list[np.ndarray]:
    images = []
    for part in content:
        if part.get("type") != "image_url":
            continue
        url = part["image_url"]["url"]
        match = re.match(r"data:image/(jpeg|png);base64,(.+)$", url, re.DOTALL)
        assert match, f"not a JPEG/PNG data URL: {url[:40]}"
        data = base64.b64decode(match.group(2), validate=True)
        magic = b"\xff\xd8\xff" if match.group(1) == "jpeg" else b"\x89PNG"
        assert data.startswith(magic), "image bytes do not match the MIME type"
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None, "undecodable image"
        images.append(image)
    return images


class Handler(BaseHTTPRequestHandler):
    server: ChatServer

    def log_message(self, *args) -> None:
        pass

    def _send(self, status: int, body: bytes, headers: dict | None = None) -> None:
        s = self.server
        body += b" " * s.reply_padding
        headers = {"Content-Type": "application/json", **(headers or {})}
        if s.send_length:
            headers["Content-Length"] = str(len(body))
        if s.trickle > 0:
            head = f"HTTP/1.0 {status} Trickle\r\n" + "".join(f"{k}: {v}\r\n" for k, v in headers.items())
            for byte in (head + "\r\n").encode() + body:
                self.wfile.write(bytes([byte]))
                time.sleep(s.trickle)
            return
        self.send_response(status)
        for k, v in headers.items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _reply(self, content: str) -> None:
        body = {"id": "x", "object": "chat.completion", "choices": [{"index": 0, "message": {
            "role": "assistant", "content": content}, "finish_reason": "stop"}]}  # fmt: skip
        self._send(200, json.dumps(body).encode())

    def do_POST(self) -> None:
        s = self.server
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        with s.lock:
            s.hits += 1
            first = s.hits == 1
            s.bodies.append(body)
            s.headers_seen.append(dict(self.headers))
            s.inflight += 1
            s.max_inflight = max(s.max_inflight, s.inflight)
            failure = s.failures.pop(0) if s.failures else None
        time.sleep(s.first_delay if first else s.delay)
        with s.lock:  # counted as in flight while "thinking", before the reply is written
            s.inflight -= 1
        self._handle(body, failure)

    def _handle(self, body: dict, failure) -> None:
        s = self.server
        if self.path != "/v1/chat/completions":
            return self._send(404, b'{"error": {"message": "no such route"}}')
        if failure is not None:
            status, retry_after = failure if isinstance(failure, tuple) else (failure, None)
            headers = {"Retry-After": str(retry_after)} if retry_after is not None else {}
            return self._send(status, b'{"error": {"message": "scripted failure"}}', headers)
        user = body["messages"][-1]["content"]
        if isinstance(user, list):  # an instruction request
            text = " ".join(p["text"] for p in user if p.get("type") == "text")
            try:
                images = _decode_images(user)
                assert len(images) == 8, f"{len(images)} images"
                assert not s.require_trajectory or all(int(im.max()) - int(im.min()) > 25 for im in images), (
                    "no trajectory drawn"
                )
                sides = [side for side in ("left", "right") if f"{side} hand" in text]
                assert len(sides) == 1, f"hands named: {sides}"
            except AssertionError as err:
                s.problems.append(str(err))
                return self._send(400, json.dumps({"error": {"message": str(err)}}).encode())
            frame = round(float(np.median(images[0])) / 4)
            if frame in s.malformed:
                return self._send(200, b'{"choices": [ this is not json')
            default = s.default_answer.format(side=sides[0])
            return self._reply(s.answers.get((sides[0], frame), default))
        instruction = re.search(r"Instruction: (.+)", user).group(1).strip()
        variants = [f"{instruction.rstrip('.')} ({k})" for k in range(1, 6)]
        if s.rephrase_style == "json":
            return self._reply("```json\n" + json.dumps(variants) + "\n```")
        return self._reply("Here you go:\n" + "\n".join(f"{k}. {v}" for k, v in enumerate(variants, 1)))


@contextmanager
def running_server() -> Iterator[ChatServer]:
    """A started `ChatServer`; shut down on exit, failing if it saw a malformed request."""
    srv = ChatServer()
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    thread.start()
    try:
        yield srv
    finally:
        srv.shutdown()
        srv.server_close()
    assert not srv.problems, srv.problems
