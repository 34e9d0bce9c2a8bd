"""The control API is safe to expose: token, connection cap, bounded requests.

In-process: a ControlServer on a loopback port in front of a proxy that is not
started (the API only reads and sets its profiles and statistics)."""

from __future__ import annotations

import asyncio
import json
import os
import socket

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from netem import http
from netem.control import MAX_CONNECTIONS, ControlServer, is_loopback
from netem.http import MAX_JSON_DEPTH, json_depth
from netem.proxy import Address, ProxyConfig, UdpProxy

TOKEN = "0123456789abcdef0123456789abcdef"


def _proxy() -> UdpProxy:
    return UdpProxy(ProxyConfig(Address("127.0.0.1", 0), Address("127.0.0.1", 9)))


async def _exchange(port: int, data: bytes) -> tuple[int, dict]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(data)
    await writer.drain()
    reply = await asyncio.wait_for(reader.read(), 5)
    writer.close()
    head, _, body = reply.partition(b"\r\n\r\n")
    return int(head.split()[1]), (json.loads(body) if body else None)


def _request(method: str, path: str, body: str = "", headers: dict | None = None) -> bytes:
    """A request as raw bytes: a Content-Length with a body or for a method that has one."""
    lines = [f"{method} {path} HTTP/1.1"]
    if body or method in ("POST", "PUT", "PATCH"):
        lines.append(f"Content-Length: {len(body.encode())}")
    lines += [f"{k}: {v}" for k, v in (headers or {}).items()]
    return ("\r\n".join(lines) + "\r\n\r\n" + body).encode()


def _serve(scenario, token=None, proxy=None):
    """`await scenario(server, port)` against a ControlServer of `proxy` (None: the Toxiproxy
    API alone) on an ephemeral loopback port."""

    async def main():
        server = ControlServer(proxy, Address("127.0.0.1", 0), token)
        await server.start()
        try:
            return await scenario(server, server.bound_address.port)
        finally:
            await server.stop()

    return asyncio.run(main())


def _with_server(token, scenario):
    return _serve(scenario, token, _proxy())


def test_without_the_token_every_endpoint_is_401_and_with_it_they_work():
    auth = {"Authorization": f"Bearer {TOKEN}"}
    requests = [
        ("GET", "/profile", ""),
        ("PUT", "/profile/up", '{"netem": "delay 9ms"}'),
        ("GET", "/stats", ""),
        ("POST", "/reset", ""),
        ("GET", "/nowhere", ""),
    ]

    async def scenario(server, port):
        denied = []
        for method, path, body in requests:
            for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}):
                denied.append((await _exchange(port, _request(method, path, body, headers)))[0])
        profile_after_denied = server.proxy.profiles()
        put = await _exchange(port, _request("PUT", "/profile/up", '{"netem": "delay 9ms"}', auth))
        stats = await _exchange(port, _request("GET", "/stats", "", auth))
        return denied, profile_after_denied, put, stats

    denied, profile_after_denied, put, stats = _with_server(TOKEN, scenario)
    assert denied == [401] * 15
    assert profile_after_denied == {"up": "", "down": ""}  # no denied PUT took effect
    assert put == (200, {"up": "delay 9ms", "down": ""})
    assert stats[0] == 200 and stats[1]["control_unauthorized"] == 15
    assert stats[1]["control_errors"] == 15 and stats[1]["control_refused"] == 0


def test_without_a_token_configured_no_header_is_needed():
    async def scenario(server, port):
        return await _exchange(port, _request("GET", "/profile"))

    assert _with_server(None, scenario) == (200, {"up": "", "down": ""})


def test_a_new_connection_to_a_full_table_closes_the_oldest_idle_one_and_is_served():
    async def scenario(server, port):
        idle = [await asyncio.open_connection("127.0.0.1", port) for _ in range(MAX_CONNECTIONS)]
        await asyncio.sleep(0.1)  # all accepted and waiting for their request
        served = await _exchange(port, _request("GET", "/profile"))
        try:
            oldest = await asyncio.wait_for(idle[0][0].read(), 2)  # closed, without waiting 5 s
        except ConnectionResetError:
            oldest = b""
        newest_open = not idle[-1][0].at_eof()
        for _, w in idle:
            w.close()
        await asyncio.sleep(0.2)  # the idle ones are released
        after = await _exchange(port, _request("GET", "/stats"))
        return served, oldest, newest_open, after

    served, oldest, newest_open, (status, stats) = _with_server(None, scenario)
    assert served == (200, {"up": "", "down": ""})
    assert oldest == b"" and newest_open  # closed without a reply; the younger ones kept
    assert status == 200 and stats["control_evicted"] == 1 and stats["control_refused"] == 0


@pytest.mark.parametrize(
    "body, status, words",
    [
        ('{"netem": ' + "[" * 30_000 + "]" * 30_000 + "}", 400, "deeper"),  # once a RecursionError
        ("[" * 60_000, 400, "deeper"),
        ('{"netem": "delay 1ms", "x": ' + "[" * (MAX_JSON_DEPTH + 1) + "]" * (MAX_JSON_DEPTH + 1) + "}",
         400, "deeper"),
        ('{"netem": "[[[[[[[[[[[[[[[[[[[[[[[[[[[["}', 400, "unknown netem keyword"),  # in a string
    ],
)  # fmt: skip
def test_json_nesting_is_bounded_never_a_500(body, status, words):
    async def scenario(server, port):
        return await _exchange(port, _request("PUT", "/profile/up", body))

    got_status, payload = _with_server(None, scenario)
    assert got_status == status and words in payload["error"], payload


def test_json_depth_skips_strings():
    assert json_depth('{"a": ["]]]{{{", {"b": "\\"["}]}') == 3
    assert json_depth("[]") == 1 and json_depth('"x"') == 0


@pytest.mark.parametrize(
    "data, status",
    [
        (b"GET /" + b"a" * (http.MAX_REQUEST_LINE_BYTES + 1) + b" HTTP/1.1\r\n\r\n", 414),
        (b"GET /stats HTTP/1.1\r\n" + b"".join(b"X-%d: 1\r\n" % i for i in range(40)) + b"\r\n", 431),
        (b"GET /stats HTTP/1.1\r\nX: " + b"a" * 10_000 + b"\r\n\r\n", 413),
    ],
)
def test_request_line_and_headers_are_bounded(data, status):
    async def scenario(server, port):
        return await _exchange(port, data)

    assert _with_server(None, scenario)[0] == status


@pytest.mark.parametrize(
    "host, loopback",
    [("127.0.0.1", True), ("127.3.2.1", True), ("::1", True), ("localhost", True),
     ("0.0.0.0", False), ("::", False), ("198.18.7.11", False), ("link-camera-controller", False)],
)  # fmt: skip
def test_what_counts_as_loopback(host, loopback):
    assert is_loopback(host) is loopback


# -- idle and slow connections -----------------------------------------------------------


async def _answer(port: int, data: bytes, timeout_s: float) -> int | None:
    """The status of one exchange, None when the connection is closed without a reply."""
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(data)
        await writer.drain()
        reply = await asyncio.wait_for(reader.read(), timeout_s)
        writer.close()
    except (ConnectionError, TimeoutError):
        return None
    return int(reply.split()[1]) if reply.startswith(b"HTTP/1.1 ") else None


def test_idle_connections_cannot_lock_the_token_holder_out():
    auth = {"Authorization": f"Bearer {TOKEN}"}

    async def scenario(server, port):
        idle = [await asyncio.open_connection("127.0.0.1", port) for _ in range(MAX_CONNECTIONS + 36)]
        await asyncio.sleep(0.2)  # every one accepted and waiting for its request head
        started = asyncio.get_running_loop().time()
        answers = [await _answer(port, _request("GET", "/stats", "", auth), 2.0) for _ in range(10)]
        elapsed_s = asyncio.get_running_loop().time() - started
        for _, writer in idle:
            writer.close()
        return answers, elapsed_s, server.evicted

    answers, elapsed_s, evicted = _with_server(TOKEN, scenario)
    assert answers == [200] * 10 and elapsed_s < 3.0
    # The oldest idle ones made room, never the new request: 36 for the idle ones beyond the
    # cap, one for the first request (each answered one frees its slot for the next).
    assert evicted == 36 + 1


def test_a_full_table_of_busy_requests_refuses_a_new_one_and_counts_it():
    async def scenario(server, port):
        release = asyncio.Event()

        async def slow(method, path, body):
            await release.wait()
            return 200, {}, "application/json"

        server.dispatch = slow
        busy = [
            asyncio.create_task(_answer(port, _request("GET", "/stats"), 5.0)) for _ in range(MAX_CONNECTIONS)
        ]
        await asyncio.sleep(0.3)
        extra = await _answer(port, _request("GET", "/stats"), 2.0)
        release.set()
        return extra, await asyncio.gather(*busy), server.refused

    extra, busy, refused = _with_server(None, scenario)
    assert extra is None and refused == 1 and busy == [200] * MAX_CONNECTIONS


@pytest.mark.parametrize(
    "data",
    [
        b"GET /stats HTTP/1.1\r\nX-Slow: ",  # a head that never ends
        b'PUT /profile/up HTTP/1.1\r\nContent-Length: 20\r\n\r\n{"net',  # a body that never ends
    ],
)
def test_a_request_head_and_body_each_have_a_deadline(monkeypatch, data):
    monkeypatch.setattr(http, "HEADER_TIMEOUT_S", 0.3)
    monkeypatch.setattr(http, "BODY_TIMEOUT_S", 0.3)

    async def scenario(server, port):
        started = asyncio.get_running_loop().time()
        status = await _answer(port, data, 3.0)
        return status, asyncio.get_running_loop().time() - started

    status, elapsed_s = _with_server(None, scenario)
    assert status == 408 and elapsed_s < 2.0


# -- bad values: a 4xx with one line, never a 500 ----------------------------------------


def _toxiproxy(scenario):
    return _serve(scenario)


_JSON = {"Content-Type": "application/json"}


@pytest.mark.parametrize(
    "toxic",
    [
        '{"type": "latency", "attributes": {"latency": 1' + "0" * 400 + "}}",  # 10**400
        '{"type": "latency", "attributes": {"latency": -1' + "0" * 400 + "}}",
        '{"type": "latency", "attributes": {"latency": 1e400}}',  # inf
        '{"type": "bandwidth", "attributes": {"rate": 1' + "0" * 400 + "}}",
        '{"type": "loss", "attributes": {"percent": 1' + "0" * 400 + "}}",
        '{"type": "timeout", "toxicity": 1' + "0" * 400 + "}",
        '{"type": "latency", "attributes": {"latency": 1' + "0" * 5000 + "}}",  # past int's digit limit
    ],
)
def test_a_huge_number_is_a_400_naming_the_range(toxic):
    async def scenario(server, port):
        create = '{"name": "p", "upstream": "127.0.0.1:9", "enabled": false}'
        await _exchange(port, _request("POST", "/proxies", create, _JSON))
        return await _exchange(port, _request("POST", "/proxies/p/toxics", toxic, _JSON))

    status, body = _toxiproxy(scenario)
    assert status == 400 and "\n" not in body["error"], body
    assert "finite" in body["error"] or "number" in body["error"] or "JSON" in body["error"]


_value = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=6,
)
_KEYS = [
    "name",
    "type",
    "stream",
    "toxicity",
    "attributes",
    "latency",
    "jitter",
    "rate",
    "percent",
    "upstream",
]
_body = st.dictionaries(st.sampled_from(_KEYS), _value, max_size=5) | _value


@settings(max_examples=150, deadline=None)
@given(document=_body, attributes=st.dictionaries(st.sampled_from(_KEYS), _value, max_size=3))
def test_no_body_of_a_toxic_or_a_disabled_proxy_gives_a_500(document, attributes):
    from netem.toxiproxy import ApiError, ToxiproxyApi

    async def status(api, method, path, value):
        try:
            return (await api.handle(method, path, json.dumps(value).encode()))[0]
        except ApiError as exc:
            return exc.status

    async def main():
        api = ToxiproxyApi()
        await status(api, "POST", "/proxies", {"name": "p", "upstream": "127.0.0.1:9", "enabled": False})
        await status(api, "POST", "/proxies/p/toxics", {"type": "latency", "attributes": {"latency": 5}})
        answers = []
        for value in (document, {"type": "latency", "attributes": attributes}):
            answers.append(await status(api, "POST", "/proxies/p/toxics", value))
            answers.append(await status(api, "PATCH", "/proxies/p/toxics/latency_downstream", value))
            if isinstance(value, dict):  # kept disabled: no socket or thread per example
                answers.append(await status(api, "PATCH", "/proxies/p", {**value, "enabled": False}))
                answers.append(await status(api, "POST", "/proxies", {**value, "enabled": False}))
        return answers

    assert all(code < 500 for code in asyncio.run(main()))


# -- PATCH is all or nothing ---------------------------------------------------------------


def test_a_patch_to_a_busy_address_changes_nothing_and_the_proxy_keeps_forwarding():
    from netem.tests.test_proxy import Reflector

    with Reflector() as upstream, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as squatter:
        squatter.bind(("127.0.0.1", 0))
        busy = f"127.0.0.1:{squatter.getsockname()[1]}"

        async def scenario(server, port):
            create = json.dumps({"name": "p", "upstream": f"127.0.0.1:{upstream.port}"})
            _, before = await _exchange(port, _request("POST", "/proxies", create, _JSON))
            patch = await _exchange(
                port, _request("PATCH", "/proxies/p", json.dumps({"listen": busy}), _JSON)
            )
            both = await _exchange(
                port,
                _request(
                    "PATCH", "/proxies/p", json.dumps({"listen": busy, "upstream": "127.0.0.1:7"}), _JSON
                ),
            )
            _, after = await _exchange(port, _request("GET", "/proxies/p"))
            echoed = await asyncio.to_thread(_echo, int(before["listen"].rpartition(":")[2]))
            return before, patch, both, after, echoed

        before, (status, body), (status_both, _), after, echoed = _toxiproxy(scenario)
    assert status == 400 and "cannot start" in body["error"] and status_both == 400
    assert after == before and after["enabled"] is True
    assert echoed == b"ping"


def test_a_patch_of_the_upstream_alone_that_cannot_start_keeps_the_old_link():
    from netem.tests.test_proxy import Reflector

    with Reflector() as upstream:

        async def scenario(server, port):
            create = json.dumps({"name": "p", "upstream": f"127.0.0.1:{upstream.port}"})
            _, before = await _exchange(port, _request("POST", "/proxies", create, _JSON))
            patch = await _exchange(
                port,
                _request("PATCH", "/proxies/p", json.dumps({"upstream": "no-such-host.invalid:9"}), _JSON),
            )
            _, after = await _exchange(port, _request("GET", "/proxies/p"))
            echoed = await asyncio.to_thread(_echo, int(before["listen"].rpartition(":")[2]))
            return before, patch, after, echoed

        before, (status, _), after, echoed = _toxiproxy(scenario)
    assert status == 400 and after == before and echoed == b"ping"


def _echo(port: int) -> bytes:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(2.0)
        sock.sendto(b"ping", ("127.0.0.1", port))
        return sock.recvfrom(64)[0]


# -- names, and how many proxies -----------------------------------------------------------


@pytest.mark.parametrize(
    "name", ["a b", "a?b", "a#b", "a/b", "a%20b", "", ".", "..", "x" * 65, "é", "a\tb", "a\u2028b"]
)
def test_a_name_that_a_url_cannot_carry_is_refused(name):
    async def scenario(server, port):
        create = json.dumps({"name": name, "upstream": "127.0.0.1:9", "enabled": False})
        proxy = await _exchange(port, _request("POST", "/proxies", create, _JSON))
        good = json.dumps({"name": "ok", "upstream": "127.0.0.1:9", "enabled": False})
        await _exchange(port, _request("POST", "/proxies", good, _JSON))
        toxic = await _exchange(
            port, _request("POST", "/proxies/ok/toxics", json.dumps({"type": "latency", "name": name}), _JSON)
        )
        _, listed = await _exchange(port, _request("GET", "/proxies"))
        return proxy, toxic, listed

    (status, body), (toxic_status, _), listed = _toxiproxy(scenario)
    assert status == 400 and ("[A-Za-z0-9._-]" in body["error"] or name == ""), body
    assert list(listed) == ["ok"]
    if name:  # a toxic without a name is given its default one
        assert toxic_status == 400 and listed["ok"]["toxics"] == []


def test_the_safe_alphabet_round_trips():
    name = "Link_1.camera-controller"

    async def scenario(server, port):
        create = json.dumps({"name": name, "upstream": "127.0.0.1:9", "enabled": False})
        created = (await _exchange(port, _request("POST", "/proxies", create, _JSON)))[0]
        got = (await _exchange(port, _request("GET", f"/proxies/{name}")))[0]
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(_request("DELETE", f"/proxies/{name}"))
        deleted = int((await reader.read()).split()[1])
        return created, got, deleted

    assert _toxiproxy(scenario) == (201, 200, 204)


def test_the_number_of_proxies_is_bounded():
    from netem.toxiproxy import MAX_PROXIES

    async def scenario(server, port):
        statuses = []
        for i in range(MAX_PROXIES + 1):
            create = json.dumps({"name": f"p{i}", "upstream": "127.0.0.1:9", "enabled": False})
            statuses.append(await _exchange(port, _request("POST", "/proxies", create, _JSON)))
        return statuses

    statuses = _toxiproxy(scenario)
    assert MAX_PROXIES == 64
    assert [s for s, _ in statuses[:-1]] == [201] * MAX_PROXIES
    assert statuses[-1][0] == 400 and str(MAX_PROXIES) in statuses[-1][1]["error"]


# -- large profiles, and files ------------------------------------------------------------


def test_a_body_over_the_limit_is_a_413_without_reading_it():
    async def scenario(server, port):
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        writer.write(b"PUT /profile/up HTTP/1.1\r\nContent-Length: %d\r\n\r\n" % (40 << 20))
        writer.write(b'{"netem": "' + b"x" * 60_000)  # the client goes on sending: never read
        await writer.drain()
        reply = await asyncio.wait_for(reader.read(), 3)
        writer.close()
        return reply

    reply = _with_server(None, scenario)
    assert reply.startswith(b"HTTP/1.1 413 ") and b"65536" in reply


@pytest.mark.realtime
def test_a_large_trace_loads_off_the_event_loop(tmp_path):
    path = tmp_path / "big.csv"
    path.write_text("t_s,delay_ms\n" + "".join(f"{i / 1000:.3f},{i % 97 / 10:.1f}\n" for i in range(400_000)))

    async def scenario(server, port):
        loop = asyncio.get_running_loop()
        put = asyncio.create_task(
            _exchange(port, _request("PUT", "/profile/up", json.dumps({"netem": f"trace {path}"})))
        )
        await asyncio.sleep(0.2)  # the load has begun
        started = loop.time()
        stats = await _exchange(port, _request("GET", "/profile"))
        answered_s = loop.time() - started
        done_then = put.done()
        return stats, answered_s, done_then, await put

    (status, profiles), answered_s, done_then, (put_status, after) = _with_server(None, scenario)
    assert status == 200 and profiles["up"] == ""  # not in force before it is loaded
    assert not done_then and answered_s < 0.5, answered_s
    assert put_status == 200 and after["up"] == f"trace {path}"


def test_a_file_that_changes_is_cached_once(tmp_path):
    from netem import traces

    path = tmp_path / "t.csv"
    for rows in range(3, 8):  # each a new size: a new version of the file
        path.write_text("".join(f"{i},{i}\n" for i in range(rows)))
        assert len(traces.load_delay_series(str(path))) == rows
    assert len([key for key in traces._CACHE if key[0] == str(path)]) == 1


def test_put_profile_does_not_tell_whether_a_file_exists(tmp_path):
    secret = tmp_path / "secret.txt"
    secret.write_text("3\npassword: hunter2\n")
    paths = [str(tmp_path / "nowhere.csv"), str(tmp_path), str(secret), "/dev/zero"]
    if os.geteuid() != 0:  # root reads it all the same
        unreadable = tmp_path / "unreadable.csv"
        unreadable.write_text("1,2\n")
        unreadable.chmod(0)
        paths.append(str(unreadable))

    async def scenario(server, port):
        out = []
        for path in paths:
            for text in (
                f"trace {path}",
                f"delay 5ms 1ms distribution empirical {path}",
                f"service trace {path}",
            ):
                out.append(await _exchange(port, _request("PUT", "/profile/up", json.dumps({"netem": text}))))
        return out

    answers = _with_server(None, scenario)
    messages = {
        body["error"].replace(path, "FILE")
        for (status, body), path in zip(answers, [p for p in paths for _ in range(3)], strict=True)
    }
    assert {status for status, _ in answers} == {400}
    assert len(messages) == 1, messages  # the same words for a missing, a secret and a bad file
    assert "hunter2" not in str(answers)


@pytest.mark.parametrize(
    "field, address",
    [
        ("listen", "127.0.0.1:٣٣"),  # Arabic-Indic digits: int() reads them as port 33
        ("upstream", "127.0.0.1:٣٣"),
        ("upstream", "x" * 5000 + ":1"),  # a host no resolver encodes (UnicodeError at start)
        ("upstream", "a..b:1"),
    ],
)
def test_an_address_a_socket_cannot_use_is_a_400_before_anything_starts(field, address):
    async def scenario(server, port):
        body = {
            "name": "p",
            "listen": "127.0.0.1:0",
            "upstream": "127.0.0.1:9",
            "enabled": False,
            field: address,
        }
        created = await _exchange(port, _request("POST", "/proxies", json.dumps(body), _JSON))
        _, listed = await _exchange(port, _request("GET", "/proxies"))
        return created, listed

    (status, body), listed = _toxiproxy(scenario)
    assert status == 400 and len(body["error"]) < 400, body
    assert listed == {}


def test_a_populate_that_cannot_start_a_replacement_keeps_the_proxy_it_would_replace():
    """/populate replaced a proxy of the same name by deleting it first: when the new one could
    not start (its listen address in use), the old one was gone. Now it is replaced as PATCH
    replaces, all or nothing; a replacement that starts drops the old one's toxics, as
    Toxiproxy's does."""
    from netem.tests.test_proxy import Reflector

    with Reflector() as upstream, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as squatter:
        squatter.bind(("127.0.0.1", 0))
        busy = f"127.0.0.1:{squatter.getsockname()[1]}"
        first = {"name": "p", "listen": "127.0.0.1:0", "upstream": f"127.0.0.1:{upstream.port}"}

        async def scenario(server, port):
            _, before = await _exchange(port, _request("POST", "/proxies", json.dumps(first), _JSON))
            toxic = {"type": "latency", "attributes": {"latency": 5}}
            await _exchange(port, _request("POST", "/proxies/p/toxics", json.dumps(toxic), _JSON))
            failed = await _exchange(
                port, _request("POST", "/populate", json.dumps([first | {"listen": busy}]), _JSON)
            )
            _, kept = await _exchange(port, _request("GET", "/proxies/p"))
            echoed = await asyncio.to_thread(_echo, int(before["listen"].rpartition(":")[2]))
            moved = await _exchange(
                port, _request("POST", "/populate", json.dumps([first | {"upstream": "127.0.0.1:9"}]), _JSON)
            )
            _, replaced = await _exchange(port, _request("GET", "/proxies/p"))
            return before, failed, kept, echoed, moved, replaced

        before, (status, body), kept, echoed, (moved_status, _), replaced = _toxiproxy(scenario)
    assert status == 400 and "cannot start" in body["error"]
    assert kept["listen"] == before["listen"] and len(kept["toxics"]) == 1 and echoed == b"ping"
    assert moved_status == 201 and replaced["upstream"] == "127.0.0.1:9" and replaced["toxics"] == []
