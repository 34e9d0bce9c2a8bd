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

Safe to expose: with a token (`--control-token-file`), every request needs
`Authorization: Bearer TOKEN` (compared in constant time) or gets 401, counted in
`control_unauthorized`. At most `MAX_CONNECTIONS` connections are served at once;
beyond that a new one is closed at once, counted in `control_refused`. The request
line, the head, the number of headers, the body and the body's JSON nesting are
bounded (`MAX_REQUEST_LINE_BYTES`, `MAX_HEADER_BYTES`, `MAX_HEADERS`,
`MAX_BODY_BYTES`, `MAX_JSON_DEPTH`): beyond them a 4xx, never a 500.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import json
import logging
from typing import Any

from netem.http import (
    JSON,
    MAX_JSON_DEPTH,
    REQUEST_TIMEOUT_S,
    HttpError,
    HttpServer,
    http_response,
    json_depth,
    read_request,
)
from netem.profile import ProfileError, parse_profile
from netem.proxy import Address, UdpProxy
from netem.toxiproxy import ApiError, ToxiproxyApi

log = logging.getLogger(__name__)

MAX_CONNECTIONS = 64  # served at once; more are closed without a reply


def is_loopback(host: str) -> bool:
    """Whether `host` names this machine only (127/8, ::1, localhost): no token needed there."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to any interface


class ControlServer(HttpServer):
    """The control API of one process's proxies; `token` None serves without authentication.

    `proxy` is the proxy the process was started with (the JSON routes act on it), adopted
    into the Toxiproxy API under `name`; None serves the Toxiproxy API alone, whose proxies
    are all created through it (`wiremote proxy --control H:P` without --listen).
    """

    def __init__(
        self,
        proxy: UdpProxy | None,
        address: Address,
        token: str | None = None,
        name: str = "proxy",
        seed: int = 0,
    ):
        super().__init__(address, "control")
        self.requests = 0
        self.errors = 0
        self.unauthorized = 0
        self.refused = 0  # connections closed at once, beyond MAX_CONNECTIONS
        self.active = 0
        self._expected = None if token is None else f"Bearer {token}".encode()
        self.api = ToxiproxyApi(seed if proxy is None else proxy.config.seed)
        self.startup = None if proxy is None else self.api.adopt(name, proxy)

    @property
    def proxy(self) -> UdpProxy:
        """The startup proxy, which the JSON routes act on; a 404 when there is none (any more)."""
        if self.startup is None:
            raise HttpError(404, "this process has no startup link: use the Toxiproxy API (/proxies)")
        if self.api.proxies.get(self.startup.name) is not self.startup or self.startup.proxy is None:
            raise HttpError(404, f"the startup link {self.startup.name!r} is deleted or disabled")
        return self.startup.proxy

    async def stop(self) -> None:
        """Stop listening and wait for the server to close; the proxies created through the API stop."""
        await super().stop()
        for hosted in list(self.api.proxies.values()):
            if hosted is not self.startup:  # the startup proxy is its owner's to stop
                await self.api.delete(hosted)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.active >= MAX_CONNECTIONS:
            self.refused += 1
            writer.transport.abort()  # no reply: a reply would cost what the cap saves
            return
        self.active += 1
        self.requests += 1
        try:
            try:
                method, path, headers, body = await asyncio.wait_for(read_request(reader), REQUEST_TIMEOUT_S)
                self.authorize(headers)
                status, payload, content_type = await self.dispatch(method, path, body)
            except HttpError as exc:
                status, payload, content_type = exc.status, {"error": str(exc)}, JSON
            except ApiError as exc:  # Toxiproxy's error body
                status, payload, content_type = exc.status, {"error": str(exc), "status": exc.status}, JSON
            except TimeoutError:
                status, payload, content_type = 408, {"error": "request not complete in time"}, JSON
            except Exception as exc:  # a bug must not stop the proxy
                log.error("control request failed: %s: %s", type(exc).__name__, exc)
                status, payload, content_type = 500, {"error": f"internal error: {type(exc).__name__}"}, JSON
            if status >= 400:
                self.errors += 1
            writer.write(http_response(status, payload, content_type))
            await writer.drain()
        except (ConnectionError, OSError):
            self.errors += 1
        finally:
            self.active -= 1
            writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await writer.wait_closed()

    def authorize(self, headers: dict[str, str]) -> None:
        """Raise a 401 unless the request carries the token (when there is one)."""
        if self._expected is None:
            return
        given = headers.get("authorization", "").encode("latin-1", errors="replace")
        if not hmac.compare_digest(given, self._expected):
            self.unauthorized += 1
            raise HttpError(401, "missing or wrong Authorization: Bearer token")

    async def dispatch(self, method: str, path: str, body: bytes) -> tuple[int, Any, str]:
        """Route one request: (status, body, content type). /metrics and the Toxiproxy routes here,
        the JSON routes in `handle`. Raises HttpError or ApiError for 4xx."""
        path = path.split("?", 1)[0].rstrip("/") or "/"
        if path == "/metrics":
            _allow(method, "GET")
            from netem import metrics

            if not metrics.available():
                raise HttpError(501, metrics.MISSING)
            text = metrics.exposition(lambda: metrics.proxy_families(self.api.running()))
            return 200, text, metrics.CONTENT_TYPE
        if self.api.matches(path):
            status, payload = await self.api.handle(method, path, body)
            return status, payload, JSON
        if path == "/reset" and method == "POST":
            await self.api.reset()  # Toxiproxy's part: every proxy enabled, every toxic removed
            if self.startup is None:
                return 204, None, JSON  # as Toxiproxy's server answers
        status, payload = self.handle(method, path, body)
        return status, payload, JSON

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
            assert self.startup is not None  # self.proxy checked it
            self.api.set_base(self.startup, direction, profile)
            log.info("profile %s: %r", direction, profile.text)
            return 200, self.proxy.profiles()
        if path == "/stats":
            _allow(method, "GET")
            stats = self.proxy.stats()
            stats["control_errors"] = self.errors
            stats["control_unauthorized"] = self.unauthorized
            stats["control_refused"] = self.refused
            return 200, stats
        if path == "/reset":
            _allow(method, "POST")
            self.proxy.reset()
            assert self.startup is not None  # self.proxy checked it
            self.startup.base = {"up": self.proxy.up.profile, "down": self.proxy.down.profile}
            return 200, {"reset": True, **self.proxy.profiles()}
        raise HttpError(404, f"no such resource {path!r}")


def _allow(method: str, allowed: str) -> None:
    if method != allowed:
        raise HttpError(405, f"use {allowed}")


def _json_field(body: bytes, name: str) -> str:
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError:
        raise HttpError(400, "body is not JSON (not UTF-8)") from None
    if json_depth(text) > MAX_JSON_DEPTH:
        raise HttpError(400, f"body nests JSON deeper than {MAX_JSON_DEPTH} levels")
    try:
        document = json.loads(text)
    except (ValueError, RecursionError):
        raise HttpError(400, "body is not JSON") from None
    if not isinstance(document, dict) or not isinstance(document.get(name), str):
        raise HttpError(400, f'body must be a JSON object with a string "{name}"')
    value: str = document[name]
    return value
