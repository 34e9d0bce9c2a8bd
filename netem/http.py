"""HTTP/1.1 plumbing of the control API and the metrics endpoints: a request read with every part
bounded, a response, the 4xx error, and the nesting depth of a JSON body. No routes: those are
`netem.control` (the proxy's API, with `netem.toxiproxy`) and `netem.metrics`.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

from netem.proxy import Address

__all__ = [
    "JSON",
    "MAX_BODY_BYTES",
    "MAX_HEADERS",
    "MAX_HEADER_BYTES",
    "MAX_JSON_DEPTH",
    "MAX_REQUEST_LINE_BYTES",
    "BODY_TIMEOUT_S",
    "HEADER_TIMEOUT_S",
    "REQUEST_TIMEOUT_S",
    "HttpError",
    "HttpServer",
    "http_response",
    "json_depth",
    "read_request",
    "browser_mark",
]

MAX_HEADER_BYTES = 8192  # request line and headers together
MAX_REQUEST_LINE_BYTES = 2048
MAX_HEADERS = 32
MAX_BODY_BYTES = 65536
MAX_JSON_DEPTH = 16  # {"netem": "..."} needs 1
# A client that has connected sends its head at once: one that takes longer holds a connection
# slot for nothing (`netem.control` closes the oldest such one when its slots are full).
HEADER_TIMEOUT_S = 5.0
BODY_TIMEOUT_S = 5.0  # for at most MAX_BODY_BYTES, once the head is in
REQUEST_TIMEOUT_S = HEADER_TIMEOUT_S + BODY_TIMEOUT_S
JSON = "application/json"

_REASONS = {
    200: "OK",
    201: "Created",
    204: "No Content",
    400: "Bad Request",
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not Found",
    405: "Method Not Allowed",
    409: "Conflict",
    408: "Request Timeout",
    411: "Length Required",
    413: "Content Too Large",
    414: "URI Too Long",
    415: "Unsupported Media Type",
    431: "Request Header Fields Too Large",
    500: "Internal Server Error",
    501: "Not Implemented",
}


class HttpError(Exception):
    """A request answered with a 4xx: `status` and a one-line message."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


def json_depth(text: str) -> int:
    """The deepest nesting of arrays and objects in JSON `text` (strings skipped)."""
    depth = deepest = 0
    in_string = escaped = False
    for char in text:
        if in_string:
            if escaped:
                escaped = False
            elif char == "\\":
                escaped = True
            elif char == '"':
                in_string = False
        elif char == '"':
            in_string = True
        elif char in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif char in "]}":
            depth -= 1
    return deepest


BROWSER_AGENT_PREFIX = "Mozilla/"  # every browser's User-Agent starts so


def browser_mark(headers: dict[str, str]) -> str | None:
    """What shows a request came from a web browser (lower-cased headers), or None: a control
    API or a metrics endpoint on loopback answers no web page (as Toxiproxy refuses browsers)."""
    if "origin" in headers:
        return "an Origin header"
    if "sec-fetch-site" in headers:
        return "a Sec-Fetch-Site header"
    if headers.get("user-agent", "").startswith(BROWSER_AGENT_PREFIX):
        return "a browser's User-Agent"
    return None


async def read_request(reader: asyncio.StreamReader) -> tuple[str, str, dict[str, str], bytes]:
    """One HTTP/1.1 request: (method, path, lower-cased headers, body), every part bounded in size
    and in time (HEADER_TIMEOUT_S for the head, then BODY_TIMEOUT_S for the body: 408 beyond)."""
    try:
        async with asyncio.timeout(HEADER_TIMEOUT_S):
            head = await reader.readuntil(b"\r\n\r\n")
    except TimeoutError:
        raise HttpError(408, f"request head not complete within {HEADER_TIMEOUT_S:g} s") from None
    except asyncio.LimitOverrunError:
        raise HttpError(413, "request head too large") from None
    except asyncio.IncompleteReadError:
        raise HttpError(400, "incomplete request") from None
    lines = head.decode("latin-1").split("\r\n")
    if len(lines[0]) > MAX_REQUEST_LINE_BYTES:
        raise HttpError(414, f"request line over {MAX_REQUEST_LINE_BYTES} bytes")
    if len(lines) - 3 > MAX_HEADERS:  # the request line and the two empty lines that end the head
        raise HttpError(431, f"over {MAX_HEADERS} headers")
    try:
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
        async with asyncio.timeout(BODY_TIMEOUT_S):
            body = await reader.readexactly(length)
    except TimeoutError:
        raise HttpError(408, f"request body not complete within {BODY_TIMEOUT_S:g} s") from None
    except asyncio.IncompleteReadError:
        raise HttpError(400, "body shorter than Content-Length") from None
    return method.upper(), target, headers, body


def http_response(status: int, payload: Any, content_type: str = "application/json") -> bytes:
    """One HTTP/1.1 response: `payload` as JSON, or raw bytes, or (None) no body."""
    if payload is None:
        body = b""
    elif isinstance(payload, bytes):
        body = payload
    else:
        body = json.dumps(payload, separators=(",", ":")).encode() + b"\n"
    head = (
        f"HTTP/1.1 {status} {_REASONS.get(status, 'Error')}\r\n"
        f"Content-Type: {content_type}\r\n"
        f"Content-Length: {len(body)}\r\n"
        "Connection: close\r\n\r\n"
    )
    return head.encode("latin-1") + body


class HttpServer:
    """The lifecycle both HTTP endpoints share (the control API, the metrics endpoint): listen on
    `address` with the bounded request head, report the bound address, stop. Subclasses serve."""

    def __init__(self, address: Address, name: str) -> None:
        self.address = address
        self._name = name
        self._server: asyncio.Server | None = None

    @property
    def bound_address(self) -> Address:
        """The address the server listens on (its port when 0 was asked)."""
        if self._server is None:
            raise RuntimeError(f"the {self._name} server is not started")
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
        raise NotImplementedError
