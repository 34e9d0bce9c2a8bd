"""The proxy's control API: a tiny HTTP/1.1 + JSON server on asyncio streams.

In the spirit of Toxiproxy's API, meant for loopback (`--control 127.0.0.1:PORT`):

    GET  /profile           {"up": "delay 20ms", "down": ""}
    PUT  /profile/up        body {"netem": "delay 50ms"}: replaces the up profile from the
    PUT  /profile/down      next datagram on; a profile that does not parse gives
                            400 {"error": "..."} naming the token, and the old one stays
    GET  /stats             per direction: received, sent, dropped by reason,
                            duplicated, reordered, corrupted, queue depth, delay
                            histogram (fixed bins, ms) and p50/p99 of delay and lateness
    POST /reset             zero the statistics and restore the startup profiles

One request per connection (the response says `Connection: close`). Malformed
requests get a 4xx and are counted in `control_errors`; none can stop the proxy.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from typing import Any

from netem.profile import ProfileError, parse_profile
from netem.proxy import Address, UdpProxy

log = logging.getLogger(__name__)

MAX_HEADER_BYTES = 8192
MAX_BODY_BYTES = 65536
REQUEST_TIMEOUT_S = 5.0

_REASONS = {
    200: "OK",
    400: "Bad Request",
    404: "Not Found",
    405: "Method Not Allowed",
    408: "Request Timeout",
    411: "Length Required",
    413: "Content Too Large",
    500: "Internal Server Error",
}


class HttpError(Exception):
    """A request the API refuses, with its HTTP status."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


class ControlServer:
    """The proxy's HTTP/JSON control API (profiles, statistics, reset) on the proxy's loop."""

    def __init__(self, proxy: UdpProxy, address: Address) -> None:
        self.proxy = proxy
        self.address = address
        self.requests = 0
        self.errors = 0
        self._server: asyncio.Server | None = None

    @property
    def bound_address(self) -> Address:
        """The address the server listens on (its port when 0 was asked)."""
        if self._server is None:
            raise RuntimeError("the control server is not started")
        host, port = self._server.sockets[0].getsockname()[:2]
        return Address(host, port)

    async def start(self) -> None:
        """Listen on `address`."""
        self._server = await asyncio.start_server(
            self._serve, self.address.host, self.address.port, limit=MAX_HEADER_BYTES
        )

    async def stop(self) -> None:
        """Stop listening and wait for the server to close."""
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.requests += 1
        try:
            try:
                method, path, body = await asyncio.wait_for(_read_request(reader), REQUEST_TIMEOUT_S)
                status, payload = self.handle(method, path, body)
            except HttpError as exc:
                status, payload = exc.status, {"error": str(exc)}
            except TimeoutError:
                status, payload = 408, {"error": "request not complete in time"}
            except Exception as exc:  # a bug must not stop the proxy
                log.exception("control request failed")
                status, payload = 500, {"error": f"internal error: {exc}"}
            if status >= 400:
                self.errors += 1
            writer.write(_response(status, payload))
            await writer.drain()
        except (ConnectionError, OSError):
            self.errors += 1
        finally:
            writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await writer.wait_closed()

    def handle(self, method: str, path: str, body: bytes) -> tuple[int, dict[str, Any]]:
        """Route one request; returns (status, JSON object). Raises HttpError for 4xx."""
        path = path.split("?", 1)[0].rstrip("/") or "/"
        if path == "/profile":
            _allow(method, "GET")
            return 200, self.proxy.profiles()
        if path.startswith("/profile/"):
            direction = path.removeprefix("/profile/")
            if direction not in self.proxy.links:
                raise HttpError(404, f"no direction {direction!r}; use up or down")
            _allow(method, "PUT")
            text = _json_field(body, "netem")
            try:
                profile = parse_profile(text)
            except ProfileError as exc:
                raise HttpError(400, str(exc)) from None
            self.proxy.links[direction].set_profile(profile)
            log.info("profile %s: %r", direction, profile.text)
            return 200, self.proxy.profiles()
        if path == "/stats":
            _allow(method, "GET")
            stats = self.proxy.stats()
            stats["control_errors"] = self.errors
            return 200, stats
        if path == "/reset":
            _allow(method, "POST")
            self.proxy.reset()
            return 200, {"reset": True, **self.proxy.profiles()}
        raise HttpError(404, f"no such resource {path!r}")


def _allow(method: str, allowed: str) -> None:
    if method != allowed:
        raise HttpError(405, f"use {allowed}")


def _json_field(body: bytes, name: str) -> str:
    try:
        document = json.loads(body.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        raise HttpError(400, "body is not JSON") from None
    if not isinstance(document, dict) or not isinstance(document.get(name), str):
        raise HttpError(400, f'body must be a JSON object with a string "{name}"')
    value: str = document[name]
    return value


async def _read_request(reader: asyncio.StreamReader) -> tuple[str, str, bytes]:
    try:
        head = await reader.readuntil(b"\r\n\r\n")
    except asyncio.LimitOverrunError:
        raise HttpError(413, "request head too large") from None
    except asyncio.IncompleteReadError:
        raise HttpError(400, "incomplete request") from None
    try:
        lines = head.decode("latin-1").split("\r\n")
        method, target, version = lines[0].split(" ")
    except ValueError:
        raise HttpError(400, "malformed request line") from None
    if not version.startswith("HTTP/1."):
        raise HttpError(400, "only HTTP/1.x")
    headers = {}
    for line in lines[1:]:
        if not line:
            continue
        name, sep, value = line.partition(":")
        if not sep:
            raise HttpError(400, "malformed header")
        headers[name.strip().lower()] = value.strip()
    if "chunked" in headers.get("transfer-encoding", "").lower():
        raise HttpError(411, "send a Content-Length, not chunks")
    try:
        length = int(headers.get("content-length", "0"))
    except ValueError:
        raise HttpError(400, "bad Content-Length") from None
    if length < 0:
        raise HttpError(400, "bad Content-Length")
    if length > MAX_BODY_BYTES:
        raise HttpError(413, f"body over {MAX_BODY_BYTES} bytes")
    try:
        body = await reader.readexactly(length)
    except asyncio.IncompleteReadError:
        raise HttpError(400, "body shorter than Content-Length") from None
    return method.upper(), target, body


def _response(status: int, payload: dict[str, Any]) -> bytes:
    body = json.dumps(payload, separators=(",", ":")).encode() + b"\n"
    head = (
        f"HTTP/1.1 {status} {_REASONS.get(status, 'Error')}\r\n"
        "Content-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\n"
        "Connection: close\r\n\r\n"
    )
    return head.encode("latin-1") + body
