"""A Toxiproxy-compatible API for UDP links: named proxies whose toxics become netem profiles.

Served by the control API (`netem.control`) beside its own JSON routes; the mapping, the
status codes and what is refused are in `netem/TOXIPROXY.md`. In short:

- a proxy is one `UdpProxy` (listen → upstream); the stream `upstream` (client → server)
  is its up direction, `downstream` (server → client, Toxiproxy's default) its down;
- toxics `latency` (latency, jitter in ms), `bandwidth` (rate in KB/s), `timeout` (a
  partition: every datagram is dropped) and `loss` (an extension: `percent`) become the
  tokens `delay L J`, `rate R`, `loss P%`; `toxicity` is the probability that a toxic
  applies to a datagram, so only the loss-like ones (timeout, loss) take one below 1;
- while a stream has toxics, its direction's profile is the toxics' alone; with none, the
  direction's base profile (the proxy's startup profile, or the last `PUT /profile/...`).

Every method runs on the event loop thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import re
import socket
from dataclasses import dataclass, field
from typing import Any

from netem.http import MAX_JSON_DEPTH, json_depth
from netem.profile import Profile, ProfileError, parse_profile
from netem.proxy import Address, ProxyConfig, SharedThreads, UdpProxy

VERSION = "2.12.0-wiremote"  # the Toxiproxy API this follows, and that it is not Toxiproxy itself
STREAMS = {"upstream": "up", "downstream": "down"}
SUPPORTED = ("latency", "bandwidth", "timeout", "loss")
REFUSED = {  # Toxiproxy's other toxics: each acts on a TCP byte stream or connection
    "slow_close": "closing a connection",
    "reset_peer": "resetting a connection",
    "slicer": "slicing a byte stream into segments",
    "limit_data": "closing a connection after some bytes",
    "noop": "nothing",
}
# Each running proxy costs a socket and two threads (its read thread and its release thread):
# 64 is 129 threads in all, where 256 were 513.
MAX_PROXIES = 64
MAX_TOXICS = 16  # per proxy
# What a name may hold: what a URL path segment carries as is, so every name created can be
# addressed (a space, '?', '#' or '/' could not); '.' and '..' are refused, as a client's URL
# normalisation removes them.
NAME_PATTERN = r"[A-Za-z0-9._-]{1,64}"
_NAME = re.compile(NAME_PATTERN)
MAX_ATTRIBUTE = 3_600_000  # ms, KB/s or percent: an hour of latency is the longest there is


class ApiError(Exception):
    """An answer other than 2xx: `status` and a one-line message (Toxiproxy's {"error", "status"})."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


@dataclass
class Toxic:
    """One toxic as the API shows it; `tokens()` is its share of the stream's netem profile."""

    name: str
    type: str
    stream: str
    toxicity: float
    attributes: dict[str, Any]

    def as_json(self) -> dict[str, Any]:
        """Toxiproxy's JSON of a toxic."""
        return {
            "name": self.name,
            "type": self.type,
            "stream": self.stream,
            "toxicity": self.toxicity,
            "attributes": dict(self.attributes),
        }

    def loss_fraction(self) -> float:
        """The fraction of datagrams this toxic drops (0 for latency and bandwidth)."""
        if self.type == "timeout":
            return self.toxicity
        if self.type == "loss":
            return self.toxicity * float(self.attributes["percent"]) / 100.0
        return 0.0


@dataclass
class HostedProxy:
    """A named proxy of the API: its addresses, its base profiles, its toxics and its UdpProxy."""

    name: str
    listen: Address
    upstream: str
    enabled: bool
    base: dict[str, Profile]
    seed: int = 0
    toxics: dict[str, Toxic] = field(default_factory=dict)
    proxy: UdpProxy | None = None

    def as_json(self) -> dict[str, Any]:
        """Toxiproxy's JSON of a proxy (with its toxics)."""
        return {
            "name": self.name,
            "listen": str(self.listen),
            "upstream": self.upstream,
            "enabled": self.enabled,
            "toxics": [t.as_json() for t in self.toxics.values()],
        }

    def profile(self, direction: str) -> Profile:
        """The profile of `direction` that the toxics give (the base one without toxics)."""
        toxics = [t for t in self.toxics.values() if STREAMS[t.stream] == direction]
        if not toxics:
            return self.base[direction]
        return parse_profile(profile_text(toxics))


def profile_text(toxics: list[Toxic]) -> str:
    """The netem profile of one stream's toxics (checked to be at most one latency and one bandwidth)."""
    words = []
    for toxic in toxics:
        a = toxic.attributes
        if toxic.type == "latency":
            words.append(f"delay {_num(a['latency'])}ms {_num(a['jitter'])}ms")
        elif toxic.type == "bandwidth":
            words.append(f"rate {_num(float(a['rate']) * 8)}kbit")  # KB/s (1000 bytes) to kbit/s
    kept = math.prod(1.0 - t.loss_fraction() for t in toxics)  # independent drops
    if kept < 1.0:
        words.append(f"loss {_num(round((1.0 - kept) * 100.0, 9))}%")
    return " ".join(words)


def _num(x: float) -> str:
    text = repr(float(x))
    return text[:-2] if text.endswith(".0") else text


class ToxiproxyApi:
    """The proxies of one control server, by name, and the Toxiproxy routes over them."""

    def __init__(self, seed: int = 0, max_proxies: int = MAX_PROXIES):
        self.proxies: dict[str, HostedProxy] = {}
        self.seed = seed
        self.max_proxies = max_proxies
        # The proxies created here read and release on two threads in all, however many there are.
        self.threads = SharedThreads()

    def running(self) -> dict[str, UdpProxy]:
        """The started proxies by name (what /metrics reports)."""
        return {name: h.proxy for name, h in self.proxies.items() if h.proxy is not None}

    def adopt(self, name: str, proxy: UdpProxy) -> HostedProxy:
        """Register a proxy started elsewhere (the command line's), under `name`."""
        try:
            listen = proxy.listen_address
        except RuntimeError:  # not started yet
            listen = proxy.config.listen
        hosted = HostedProxy(
            name,
            listen,
            str(proxy.config.upstream),
            True,
            {"up": proxy.up.profile, "down": proxy.down.profile},
            proxy.config.seed,
            proxy=proxy,
        )
        self.proxies[name] = hosted
        return hosted

    async def stop_all(self) -> None:
        """Stop every proxy (when the server stops)."""
        for hosted in self.proxies.values():
            await self._stop(hosted)

    # -- routing -----------------------------------------------------------------------

    def matches(self, path: str) -> bool:
        """Whether `path` is one of the Toxiproxy routes (besides /reset, which the caller decides)."""
        return path in ("/version", "/proxies", "/populate") or path.startswith("/proxies/")

    async def handle(self, method: str, path: str, body: bytes) -> tuple[int, Any]:
        """Route one request: (status, JSON value or None for no body). Raises ApiError."""
        if path == "/version":
            _allow(method, "GET")
            return 200, {"version": VERSION}
        if path == "/proxies":
            if method == "GET":
                return 200, {name: h.as_json() for name, h in self.proxies.items()}
            _allow(method, "POST")
            return 201, (await self.create(_object(body))).as_json()
        if path == "/populate":
            _allow(method, "POST")
            document = _json(body)
            if not isinstance(document, list):
                raise ApiError(400, "bad request body: expected a JSON array of proxies")
            return 201, {"proxies": [h.as_json() for h in await self.populate(document)]}
        parts = path.removeprefix("/proxies/").split("/")
        hosted = self._get(parts[0])
        if len(parts) == 1:
            if method == "GET":
                return 200, hosted.as_json()
            if method in ("POST", "PATCH"):
                await self.update(hosted, _object(body))
                return 200, hosted.as_json()
            _allow(method, "DELETE")
            await self.delete(hosted)
            return 204, None
        if parts[1] != "toxics" or len(parts) > 3:
            raise ApiError(404, f"no such resource {path!r}")
        if len(parts) == 2:
            if method == "GET":
                return 200, [t.as_json() for t in hosted.toxics.values()]
            _allow(method, "POST")
            return 200, self.add_toxic(hosted, _object(body)).as_json()
        toxic = hosted.toxics.get(parts[2])
        if toxic is None:
            raise ApiError(404, "toxic not found")
        if method == "GET":
            return 200, toxic.as_json()
        if method in ("POST", "PATCH"):
            return 200, self.update_toxic(hosted, toxic, _object(body)).as_json()
        _allow(method, "DELETE")
        del hosted.toxics[toxic.name]
        self._apply(hosted)
        return 204, None

    def _get(self, name: str) -> HostedProxy:
        hosted = self.proxies.get(name)
        if hosted is None:
            raise ApiError(404, "proxy not found")
        return hosted

    # -- proxies -----------------------------------------------------------------------

    async def create(self, spec: dict[str, Any]) -> HostedProxy:
        """POST /proxies: a new proxy, started unless `enabled` is false; 409 if the name is taken."""
        name = _name(spec, "proxy")
        upstream = _string(spec, "upstream", required=True)
        listen = _address(_string(spec, "listen") or "127.0.0.1:0", "listen")
        _address(upstream, "upstream")
        enabled = _bool(spec, "enabled", True)
        if name in self.proxies:
            raise ApiError(409, "proxy already exists")
        if len(self.proxies) >= self.max_proxies:
            raise ApiError(
                400, f"at most {self.max_proxies} proxies on this server (each running one has two threads)"
            )
        empty = parse_profile("")
        hosted = HostedProxy(name, listen, upstream, enabled, {"up": empty, "down": empty}, self.seed)
        if enabled:
            await self._start(hosted)
        self.proxies[name] = hosted
        return hosted

    async def update(self, hosted: HostedProxy, spec: dict[str, Any]) -> None:
        """POST/PATCH /proxies/{name}: new listen, upstream or enabled; restarts the proxy if need be.

        All or nothing: when the new link cannot start (its address in use, its upstream not
        resolved), the old one goes on as it was, and the answer is a 400."""
        listen = _address(_string(spec, "listen") or str(hosted.listen), "listen")
        upstream = _string(spec, "upstream") or hosted.upstream
        _address(upstream, "upstream")
        enabled = _bool(spec, "enabled", hosted.enabled)
        moved = listen != hosted.listen or upstream != hosted.upstream
        if not enabled:
            await self._stop(hosted)
        elif moved or hosted.proxy is None:
            await self._replace(hosted, listen, upstream)
        hosted.listen = hosted.proxy.listen_address if hosted.proxy is not None else listen
        hosted.upstream, hosted.enabled = upstream, enabled

    async def delete(self, hosted: HostedProxy) -> None:
        """DELETE /proxies/{name}: stop it and forget it."""
        await self._stop(hosted)
        del self.proxies[hosted.name]

    async def populate(self, specs: list[Any]) -> list[HostedProxy]:
        """POST /populate: create each proxy, replacing one of the same name whose addresses differ."""
        out = []
        for spec in specs:
            if not isinstance(spec, dict):
                raise ApiError(400, "bad request body: each proxy is a JSON object")
            name = _string(spec, "name", required=True)
            existing = self.proxies.get(name)
            if existing is not None:
                same = spec.get("upstream") == existing.upstream and (
                    spec.get("listen") in (None, str(existing.listen))
                )
                if same:
                    await self.update(existing, {"enabled": _bool(spec, "enabled", True)})
                    out.append(existing)
                    continue
                # Replaced as PATCH replaces, all or nothing: when the new link cannot start the
                # old one goes on (it was deleted first, and lost). A replaced proxy is a new one:
                # its toxics go, as Toxiproxy's.
                changes = {key: spec[key] for key in ("listen", "upstream") if key in spec}
                await self.update(existing, changes | {"enabled": _bool(spec, "enabled", True)})
                existing.toxics.clear()
                if existing.proxy is not None:
                    self._apply(existing)
                out.append(existing)
                continue
            out.append(await self.create(spec))
        return out

    async def reset(self) -> None:
        """Toxiproxy's /reset: enable every proxy and remove every toxic."""
        for hosted in self.proxies.values():
            hosted.toxics.clear()
            if hosted.proxy is None:
                hosted.enabled = True
                await self._start(hosted)
            else:
                self._apply(hosted)

    async def _start(self, hosted: HostedProxy) -> None:
        hosted.proxy = await self._launch(hosted, hosted.listen, hosted.upstream)
        hosted.listen = hosted.proxy.listen_address  # a restart takes the same port

    async def _launch(self, hosted: HostedProxy, listen: Address, upstream: str) -> UdpProxy:
        """A started UdpProxy for `hosted` at these addresses (`hosted` unchanged); ApiError if not."""
        config = ProxyConfig(
            listen=listen,
            upstream=Address.parse(upstream),
            up_profile=hosted.profile("up"),
            down_profile=hosted.profile("down"),
            seed=hosted.seed,
        )
        proxy = UdpProxy(config, self.threads)
        try:
            await proxy.start()
        except (OSError, socket.gaierror) as exc:
            with contextlib.suppress(Exception):  # a half-started proxy: close what it opened
                await proxy.stop()
            raise ApiError(400, f"cannot start proxy {hosted.name!r}: {exc}") from None
        return proxy

    async def _replace(self, hosted: HostedProxy, listen: Address, upstream: str) -> None:
        """Run `hosted` at new addresses, or leave it as it was and raise ApiError."""
        upstream_address = Address.parse(upstream)
        try:  # before anything stops: an upstream that does not resolve is the likeliest failure
            await asyncio.get_running_loop().getaddrinfo(
                upstream_address.host, upstream_address.port, type=socket.SOCK_DGRAM
            )
        except (OSError, socket.gaierror) as exc:
            raise ApiError(400, f"cannot start proxy {hosted.name!r}: {exc}") from None
        old = hosted.proxy
        if old is None or listen.port == 0 or listen.port != hosted.listen.port:
            new = await self._launch(hosted, listen, upstream)  # the old one runs on meanwhile
            if old is not None:
                await old.stop()
            hosted.proxy = new
            return
        # The new socket takes the old one's port: the old must let go of it first, and takes it
        # back if the new one cannot start (a new UdpProxy: its statistics start again).
        await self._stop(hosted)
        try:
            hosted.proxy = await self._launch(hosted, listen, upstream)
        except ApiError:
            try:
                await self._start(hosted)
            except ApiError as exc:
                hosted.enabled = False  # what GET then shows, truly
                raise ApiError(400, f"{exc}; the proxy is now disabled") from None
            raise

    async def _stop(self, hosted: HostedProxy) -> None:
        if hosted.proxy is not None:
            await hosted.proxy.stop()
            hosted.proxy = None

    # -- toxics ------------------------------------------------------------------------

    def add_toxic(self, hosted: HostedProxy, spec: dict[str, Any]) -> Toxic:
        """POST /proxies/{name}/toxics: 409 if the name is taken, 400 if it has no UDP meaning."""
        kind = _string(spec, "type", required=True)
        _attributes(kind, {}, {})  # the type is known (and so is the default name, a safe one)
        stream = _string(spec, "stream") or "downstream"
        if stream not in STREAMS:
            raise ApiError(400, "stream was invalid, can be either upstream or downstream")
        name = _name(spec, "toxic") if spec.get("name") not in (None, "") else f"{kind}_{stream}"
        if name in hosted.toxics:
            raise ApiError(409, "toxic already exists")
        if len(hosted.toxics) >= MAX_TOXICS:
            raise ApiError(400, f"at most {MAX_TOXICS} toxics per proxy")
        toxic = _check_toxic(
            Toxic(name, kind, stream, _toxicity(spec, 1.0), _attributes(kind, spec.get("attributes", {}), {}))
        )
        others = [t for t in hosted.toxics.values() if t.stream == stream and t.type == kind]
        if kind in ("latency", "bandwidth") and others:
            raise ApiError(400, f"a {kind} toxic is already on the {stream} stream ({others[0].name})")
        hosted.toxics[name] = toxic
        try:
            self._apply(hosted)
        except ApiError:
            del hosted.toxics[name]
            raise
        return toxic

    def update_toxic(self, hosted: HostedProxy, toxic: Toxic, spec: dict[str, Any]) -> Toxic:
        """POST/PATCH /proxies/{name}/toxics/{toxic}: new toxicity and attributes (merged)."""
        attributes = spec.get("attributes", {})
        new = _check_toxic(
            Toxic(
                toxic.name,
                toxic.type,
                toxic.stream,
                _toxicity(spec, toxic.toxicity),
                _attributes(toxic.type, attributes, toxic.attributes),
            )
        )
        hosted.toxics[toxic.name] = new
        try:
            self._apply(hosted)
        except ApiError:
            hosted.toxics[toxic.name] = toxic
            raise
        return new

    def _apply(self, hosted: HostedProxy) -> None:
        """Put the toxics' profiles in force (from the next datagram on)."""
        try:
            profiles = {d: hosted.profile(d) for d in ("up", "down")}
        except ProfileError as exc:
            raise ApiError(400, f"the toxics give no valid profile: {exc}") from None
        if hosted.proxy is not None:
            for direction, profile in profiles.items():
                link = hosted.proxy.links[direction]
                if link.profile != profile:
                    link.set_profile(profile)

    def set_base(self, hosted: HostedProxy, direction: str, profile: Profile) -> None:
        """The JSON API's PUT /profile/{direction}: the base profile, in force at once (toxics removed)."""
        hosted.base[direction] = profile
        for name in [n for n, t in hosted.toxics.items() if STREAMS[t.stream] == direction]:
            del hosted.toxics[name]
        self._apply(hosted)


# -- request bodies ----------------------------------------------------------------------

_DEFAULTS: dict[str, dict[str, float]] = {
    "latency": {"latency": 0, "jitter": 0},
    "bandwidth": {"rate": 0},
    "timeout": {"timeout": 0},
    "loss": {"percent": 100},
}


def _allow(method: str, allowed: str) -> None:
    if method != allowed:
        raise ApiError(405, f"use {allowed}")


def _check_toxic(toxic: Toxic) -> Toxic:
    a = toxic.attributes
    if toxic.type in ("latency", "bandwidth") and toxic.toxicity != 1.0:
        raise ApiError(
            400, f"{toxic.type}: toxicity below 1 has no netem equivalent on a link (only timeout and loss)"
        )
    if toxic.type == "latency" and a["jitter"] > a["latency"]:
        raise ApiError(400, "latency: jitter above latency would make negative delays")
    if toxic.type == "bandwidth" and a["rate"] <= 0:
        raise ApiError(400, "bandwidth: rate must be above 0 KB/s (use a timeout toxic for no traffic)")
    if toxic.type == "loss" and not 0 <= a["percent"] <= 100:
        raise ApiError(400, "loss: percent must be in [0, 100]")
    return toxic


def _attributes(kind: str, given: Any, current: dict[str, Any]) -> dict[str, Any]:
    if kind in REFUSED:
        raise ApiError(
            400,
            f"toxic type {kind!r} acts on {REFUSED[kind]}, which UDP links do not have; "
            f"supported: {', '.join(SUPPORTED)}",
        )
    if kind not in _DEFAULTS:
        raise ApiError(400, f"invalid toxic type {kind!r}; supported: {', '.join(SUPPORTED)}")
    if not isinstance(given, dict):
        raise ApiError(400, "bad request body: attributes is a JSON object")
    out = dict(_DEFAULTS[kind]) | current
    for key, value in given.items():
        if key not in out:
            raise ApiError(400, f"{kind}: unknown attribute {key!r}; it has {', '.join(sorted(out))}")
        out[key] = _number(value, f"{kind}: attribute {key!r}", 0, MAX_ATTRIBUTE)
    return out


def _number(value: Any, what: str, low: float, high: float) -> float | int:
    """`value` if it is a finite JSON number in [low, high]; else the one 400 for every way it is not."""
    # An int is compared as it is, never converted first: float(10**400) raises OverflowError.
    valid = (
        not isinstance(value, bool)
        and isinstance(value, int | float)
        and (isinstance(value, int) or math.isfinite(value))
        and low <= value <= high
    )
    if not valid:
        raise ApiError(400, f"{what} must be a finite number in [{_num(low)}, {_num(high)}]")
    return int(value) if isinstance(value, int) else value


def _toxicity(spec: dict[str, Any], default: float) -> float:
    return float(_number(spec.get("toxicity", default), "toxicity", 0, 1))


def _json(body: bytes) -> Any:

    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError:
        raise ApiError(400, "bad request body: not UTF-8") from None
    if json_depth(text) > MAX_JSON_DEPTH:
        raise ApiError(400, f"bad request body: JSON nested deeper than {MAX_JSON_DEPTH} levels")
    try:
        return json.loads(text or "{}")
    except (ValueError, RecursionError):
        raise ApiError(400, "bad request body: not JSON") from None


def _object(body: bytes) -> dict[str, Any]:
    document = _json(body)
    if not isinstance(document, dict):
        raise ApiError(400, "bad request body: expected a JSON object")
    return document


def _string(spec: dict[str, Any], key: str, required: bool = False) -> str:
    value = spec.get(key)
    if value is None or value == "":
        if required:
            raise ApiError(400, f"missing required field: {key}")
        return ""
    if not isinstance(value, str) or len(value) > 256:
        raise ApiError(400, f"bad request body: {key} is a string of at most 256 characters")
    return value


def _name(spec: dict[str, Any], what: str) -> str:
    """The `name` of a new proxy or toxic: NAME_PATTERN, so that a URL can address it."""
    value = spec.get("name")
    if value is None or value == "":
        raise ApiError(400, "missing required field: name")
    if not isinstance(value, str) or not _NAME.fullmatch(value) or value in (".", ".."):
        raise ApiError(400, f"bad request body: a {what} name is 1 to 64 of [A-Za-z0-9._-], not '.' or '..'")
    return value


def _bool(spec: dict[str, Any], key: str, default: bool) -> bool:
    value = spec.get(key, default)
    if not isinstance(value, bool):
        raise ApiError(400, f"bad request body: {key} is true or false")
    return value


def _address(text: str, key: str) -> Address:
    try:
        return Address.parse(text)
    except ValueError as exc:
        raise ApiError(400, f"bad request body: {key}: {exc}") from None
