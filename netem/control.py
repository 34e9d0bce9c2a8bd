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
requests get a 4xx with a one-line JSON error and are counted in `control_errors`;
none can stop the proxy.

Safe to expose: with a token (`--control-token-file`), every request needs
`Authorization: Bearer TOKEN` (compared in constant time) or gets 401, counted in
`control_unauthorized`.

No web page can use it, token or not (a page can make a browser send a form's POST
anywhere, and a rebound DNS name can make 127.0.0.1 its own origin): a request with an
`Origin` or `Sec-Fetch-Site` header or a User-Agent starting with "Mozilla/" (every
browser's; Toxiproxy's server refuses the same), or whose `Host` is not this server
(`host_allowed`), gets 403, counted in `control_forbidden`; a body declared as anything
but `application/json` (a form's types) gets 415, unless the request carries the token.

Idle peers cannot lock anyone out: at most `MAX_CONNECTIONS` connections are open at
once, and when a new one comes to a full table, the oldest still sending its request is
closed to make room (`control_evicted`); only when all are being answered is the new one
closed (`control_refused`). A request's head must arrive within `HEADER_TIMEOUT_S` and
its body within `BODY_TIMEOUT_S` (408). The request line, the head, the number of
headers, the body and the body's JSON nesting are bounded (`MAX_REQUEST_LINE_BYTES`,
`MAX_HEADER_BYTES`, `MAX_HEADERS`, `MAX_BODY_BYTES`, `MAX_JSON_DEPTH`): beyond them a
4xx, never a 500.

`PUT /profile/...` parses the profile, and reads the files it names, on a worker thread
(one at a time), so a large trace does not stall the other requests. A file that cannot
be used gets one message whatever the reason, so that the API does not tell whether a
path exists on this machine or what it holds; the server's log has the reason.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import json
import logging
import re
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from netem.http import (
    JSON,
    MAX_JSON_DEPTH,
    HttpError,
    HttpServer,
    browser_mark,
    http_response,
    json_depth,
    read_request,
)
from netem.model import LinkModel
from netem.profile import Profile, ProfileError, ProfileFileError, parse_profile
from netem.proxy import Address, UdpProxy
from netem.toxiproxy import ApiError, ToxiproxyApi
from netem.traces import MAX_INPUT_BYTES

log = logging.getLogger(__name__)

MAX_CONNECTIONS = 64  # open at once: the oldest idle one is closed to make room for a new one
_PORT = re.compile(r"[0-9]{1,5}")


def is_loopback(host: str) -> bool:
    """Whether `host` names this machine only (127/8, ::1, localhost): no token needed there."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to any interface


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def _host_name(header: str) -> str | None:
    """The host of a Host header (`name`, `name:port`, `[v6]:port`), lower-cased; None if malformed."""
    header = header.strip().lower()
    if header.startswith("["):
        inside, bracket, rest = header[1:].partition("]")
        if not bracket or not _is_ip(inside) or (rest and not (rest[0] == ":" and _PORT.fullmatch(rest[1:]))):
            return None
        return inside
    name, colon, port = header.partition(":")
    if not name or (colon and not _PORT.fullmatch(port)):
        return None
    return name


def host_allowed(header: str | None, bound: str, configured: str) -> bool:
    """Whether a request's Host `header` names this server, listening on `bound` (an address),
    as `--control` gave it (`configured`, an address or a name).

    What DNS rebinding needs is a name of the attacker's that resolves here: on a loopback
    address, only a loopback name or literal is this server (localhost, 127/8, ::1); on any
    other, an IP literal or the configured name. No header (HTTP/1.0) is no browser's."""
    if header is None:
        return True
    name = _host_name(header)
    if name is None:
        return False
    if is_loopback(bound):
        return is_loopback(name)
    return _is_ip(name) or name == configured.lower()


def _media_type(headers: dict[str, str]) -> str | None:
    declared = headers.get("content-type")
    return None if declared is None else declared.split(";", 1)[0].strip().lower()


class UnusableProfile(ValueError):
    """A profile that parses but that the model refuses (the model's exception is the message)."""

    def __init__(self, profile: Profile, reason: Exception) -> None:
        super().__init__(f"{type(reason).__name__}: {reason}")
        self.profile = profile


def check_profile(text: str) -> Profile:
    """Parse `text` and build a model of it, as a link would (which can refuse what parses: an
    empirical table of one sample). Runs on the control API's worker thread: it reads files."""
    profile = parse_profile(text)
    try:
        LinkModel(profile, np.random.default_rng(0))
    except (ValueError, ArithmeticError, MemoryError) as exc:
        raise UnusableProfile(profile, exc) from None
    return profile


def _files(profile: Profile) -> list[str]:
    """The files `profile` reads (a preset's own table is no user's file)."""
    paths = [None if profile.preset else profile.distribution_path]
    paths.append(profile.trace.path if profile.trace else None)
    paths.append(profile.service.path if profile.service else None)
    return [p for p in paths if p is not None]


def _file_refused(path: str) -> str:
    """The one message for a file that cannot be used, whatever the reason (the log has it)."""
    return (
        f"cannot use {path!r} (missing, unreadable, not a regular file, over {MAX_INPUT_BYTES >> 20} MiB, "
        "or not a delay series)"
    )


class _Connection:
    """One accepted connection: its writer, and whether the server closed it (then it writes nothing)."""

    __slots__ = ("closed", "writer")

    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer
        self.closed = False

    def abort(self) -> None:
        self.closed = True
        self.writer.transport.abort()  # its read ends at once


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
        self.forbidden = 0  # 403s: a web browser's request, or a Host that is not this server
        self.evicted = 0  # idle connections closed to make room for a new one
        self.refused = 0  # new connections closed at once: every slot answering a request
        self._open: set[_Connection] = set()
        self._idle: dict[_Connection, None] = {}  # still sending their request, oldest first
        self._expected = None if token is None else f"Bearer {token}".encode()
        self._loader: ThreadPoolExecutor | None = None  # one thread: one large file in memory at a time
        self._exposing: asyncio.Future[bytes] | None = None  # the /metrics text being made
        self.api = ToxiproxyApi(seed if proxy is None else proxy.config.seed)
        self.startup = None if proxy is None else self.api.adopt(name, proxy)

    @property
    def active(self) -> int:
        """Connections open now."""
        return len(self._open)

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
        for connection in list(self._open):  # asyncio's server leaves them open
            connection.abort()
        for _ in range(100):  # their handlers end within a few loop iterations
            if not self._open:
                break
            await asyncio.sleep(0)
        for hosted in list(self.api.proxies.values()):
            if hosted is not self.startup:  # the startup proxy is its owner's to stop
                await self.api.delete(hosted)
        if self._loader is not None:
            self._loader.shutdown(wait=False, cancel_futures=True)

    def _admit(self, writer: asyncio.StreamWriter) -> _Connection | None:
        """Room for a new connection: the oldest idle one closed if the table is full; None (and
        the new one closed) if every open one is being answered."""
        if len(self._open) >= MAX_CONNECTIONS:
            if not self._idle:
                self.refused += 1
                writer.transport.abort()  # no reply: a reply would cost what the cap saves
                return None
            oldest = next(iter(self._idle))
            del self._idle[oldest]
            self._open.discard(oldest)
            self.evicted += 1
            oldest.abort()
        connection = _Connection(writer)
        self._open.add(connection)
        self._idle[connection] = None
        return connection

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        connection = self._admit(writer)
        if connection is None:
            return
        self.requests += 1
        try:
            try:
                try:
                    method, path, headers, body = await read_request(reader)
                finally:
                    self._idle.pop(connection, None)  # answering it now: not to be evicted
                if connection.closed:
                    return
                self.screen(headers)
                self.authorize(headers)
                self.check_body_type(headers)
                status, payload, content_type = await self.dispatch(method, path, body)
            except HttpError as exc:
                if connection.closed:
                    return
                status, payload, content_type = exc.status, {"error": str(exc)}, JSON
            except ApiError as exc:  # Toxiproxy's error body
                status, payload, content_type = exc.status, {"error": str(exc), "status": exc.status}, JSON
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
            self._open.discard(connection)
            writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await writer.wait_closed()

    def screen(self, headers: dict[str, str]) -> None:
        """Raise a 403 for a web browser's request, or one to a Host that is not this server."""
        mark = browser_mark(headers)
        if mark is not None:
            self.forbidden += 1
            raise HttpError(403, f"refused: {mark} shows a web browser; the control API serves programs only")
        host = headers.get("host")
        if not host_allowed(host, self.bound_address.host, self.address.host):
            self.forbidden += 1
            raise HttpError(403, f"refused: Host {host!r} is not this server's address")

    def authorize(self, headers: dict[str, str]) -> None:
        """Raise a 401 unless the request carries the token (when there is one)."""
        if self._expected is None:
            return
        given = headers.get("authorization", "").encode("latin-1", errors="replace")
        if not hmac.compare_digest(given, self._expected):
            self.unauthorized += 1
            raise HttpError(401, "missing or wrong Authorization: Bearer token")

    def check_body_type(self, headers: dict[str, str]) -> None:
        """Raise a 415 for a body declared as anything but JSON (a web page's form declares
        text/plain, urlencoded or multipart). Accepted: no type at all (http.client's and curl's
        default; a browser that sends none sends an Origin), and any type with the token, which
        no web page has (urllib declares every body a form unless told otherwise)."""
        media = _media_type(headers)
        if media is not None and media != JSON and self._expected is None:
            raise HttpError(415, f"a body is application/json here, not {media!r}")

    async def dispatch(self, method: str, path: str, body: bytes) -> tuple[int, Any, str]:
        """Route one request: (status, body, content type). /metrics and the Toxiproxy routes here,
        the JSON routes in `handle`. Raises HttpError or ApiError for 4xx."""
        path = path.split("?", 1)[0].rstrip("/") or "/"
        if path == "/metrics":
            _allow(method, "GET")
            from netem import metrics

            if not metrics.available():
                raise HttpError(501, metrics.MISSING)
            return 200, await self._metrics(), metrics.CONTENT_TYPE
        if self.api.matches(path):
            status, payload = await self.api.handle(method, path, body)
            return status, payload, JSON
        if path == "/reset" and method == "POST":
            await self.api.reset()  # Toxiproxy's part: every proxy enabled, every toxic removed
            if self.startup is None:
                return 204, None, JSON  # as Toxiproxy's server answers
        status, payload = await self.handle(method, path, body)
        return status, payload, JSON

    async def _metrics(self) -> bytes:
        """The proxies' exposition: the statistics read on the event loop (where the proxies
        change them), the text made on a worker thread and shared by every scrape that comes
        while it is made. With 64 proxies it is 2.8 MB and ~0.5-2 s of Python: made on the loop
        for each scrape, 32 scrapes at once kept every other request waiting 22 s (64: 78 s)."""
        from netem import metrics

        if self._exposing is None:
            stats = {name: proxy.stats() for name, proxy in self.api.running().items()}
            self._exposing = asyncio.ensure_future(
                asyncio.to_thread(metrics.exposition, lambda: metrics.proxy_families(stats))
            )
        exposing = self._exposing
        try:
            return await asyncio.shield(exposing)
        finally:
            if self._exposing is exposing and exposing.done():
                self._exposing = None  # the next scrape reads the statistics afresh

    async def load_profile(self, text: str) -> Profile:
        """`check_profile(text)` on the worker thread; a 400 with one line if it fails."""
        if self._loader is None:
            self._loader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="netem-control-profile")
        try:
            return await asyncio.get_running_loop().run_in_executor(self._loader, check_profile, text)
        except ProfileFileError as exc:
            log.warning("PUT /profile refused: %s", exc)
            raise HttpError(400, _file_refused(exc.token)) from None
        except ProfileError as exc:
            raise HttpError(400, str(exc)) from None
        except UnusableProfile as exc:
            log.warning("PUT /profile refused: %s", exc)
            files = _files(exc.profile)
            if files:  # the model's reason would tell what a file holds
                raise HttpError(400, _file_refused(files[0])) from None
            raise HttpError(400, f"not a usable profile: {exc}") from None

    async def handle(self, method: str, path: str, body: bytes) -> tuple[int, dict[str, Any]]:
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
            profile = await self.load_profile(_json_field(body, "netem"))
            proxy = self.proxy  # again after the wait: a 404, changing nothing, if deleted meanwhile
            assert self.startup is not None  # self.proxy checked it
            self.api.set_base(self.startup, direction, profile)
            log.info("profile %s: %r", direction, profile.text)
            return 200, proxy.profiles()
        if path == "/stats":
            _allow(method, "GET")
            stats = self.proxy.stats()
            stats["control_errors"] = self.errors
            stats["control_unauthorized"] = self.unauthorized
            stats["control_refused"] = self.refused
            stats["control_evicted"] = self.evicted
            stats["control_forbidden"] = self.forbidden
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
