"""No web page can drive the control API: a browser's request is refused, whatever it sends.

A page can make a browser send a "simple" cross-site request (a form's POST of text/plain,
urlencoded or multipart, which needs no CORS preflight) or, by DNS rebinding, a same-origin one
to a name that now resolves to 127.0.0.1. Refused: any request with an Origin or Sec-Fetch-Site
header or a browser's User-Agent (403, as Toxiproxy's server), a body declared as anything but
JSON (415), a Host that is not this server's (403). In-process, on loopback, without a token
(the case where nothing else stands in the way).
"""

from __future__ import annotations

import asyncio
import json
import urllib.request

import pytest

from netem.control import host_allowed
from netem.tests.test_control_safety import TOKEN, _proxy, _serve
from netem.tests.test_control_safety import _exchange as _send
from netem.tests.test_control_safety import _request as _raw

EVIL = "http://evil.example"


def _create(name: str) -> str:
    return json.dumps({"name": name, "upstream": "127.0.0.1:9", "enabled": False})


@pytest.mark.parametrize(
    "headers, status",
    [
        ({"Origin": EVIL, "Content-Type": "text/plain"}, 403),  # a form's cross-site POST
        ({"Origin": EVIL, "Content-Type": "application/json"}, 403),
        ({"Origin": "null", "Content-Type": "application/json"}, 403),  # a sandboxed page
        ({"Content-Type": "text/plain"}, 415),
        ({"Content-Type": "text/plain;charset=UTF-8"}, 415),
        ({"Content-Type": "application/x-www-form-urlencoded"}, 415),
        ({"Content-Type": "multipart/form-data; boundary=x"}, 415),
        ({"User-Agent": "Mozilla/5.0 (X11; Linux x86_64; rv:128.0) Gecko/20100101 Firefox/128.0"}, 403),
        ({"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "no-cors"}, 403),
        ({"Content-Type": "application/json"}, 201),
        ({"Content-Type": "Application/JSON; charset=utf-8"}, 201),
        ({}, 201),  # no type declared: http.client's and curl's default, never a browser's form
    ],
)
def test_a_web_pages_post_creates_nothing(headers, status):
    async def scenario(server, port):
        got = await _send(port, _raw("POST", "/proxies", _create("web"), headers))
        listed = await _send(port, _raw("GET", "/proxies"))
        return got, listed

    (got_status, body), (_, listed) = _serve(scenario)
    assert got_status == status, body
    if status >= 400:
        assert isinstance(body["error"], str) and "\n" not in body["error"]
        assert listed == {}
    else:
        assert set(listed) == {"web"}


@pytest.mark.parametrize(
    "host, status",
    [
        ("evil.example:{port}", 403),  # DNS rebinding: the page's own name, now 127.0.0.1
        ("evil.example", 403),
        ("127.0.0.1.evil.example:{port}", 403),
        ("localhost.evil.example", 403),
        ("10.0.0.7:{port}", 403),  # another address: not where a loopback server listens
        ("127.0.0.1:{port}", 200),
        ("127.0.0.1", 200),
        ("localhost:{port}", 200),
        ("LOCALHOST", 200),
        ("[::1]:{port}", 200),
        ("127.0.0.1:{port}:9", 403),
        ("[::1", 403),
    ],
)
def test_the_host_must_be_a_loopback_name_on_a_loopback_server(host, status):
    async def scenario(server, port):
        return await _send(port, _raw("GET", "/version", headers={"Host": host.format(port=port)}))

    got_status, body = _serve(scenario)
    assert got_status == status, body
    if status == 403:
        assert "Host" in body["error"]


@pytest.mark.parametrize(
    "host, bound, configured, allowed",
    [
        ("198.18.7.250:8474", "198.18.7.250", "198.18.7.250", True),
        ("198.18.7.250:8474", "0.0.0.0", "0.0.0.0", True),  # any IP literal on a wildcard bind
        ("[2001:db8::1]:8474", "::", "::", True),
        ("link-a:8474", "0.0.0.0", "link-a", True),  # the name --control was given
        ("LINK-A", "0.0.0.0", "link-a", True),
        ("evil.example:8474", "0.0.0.0", "link-a", False),
        ("evil.example:8474", "0.0.0.0", "0.0.0.0", False),
        ("localhost:8474", "127.0.0.1", "127.0.0.1", True),
        ("198.18.7.250:8474", "127.0.0.1", "127.0.0.1", False),
        (None, "127.0.0.1", "127.0.0.1", True),  # HTTP/1.0 without Host: not a browser
        ("", "127.0.0.1", "127.0.0.1", False),
        ("127.0.0.1:port", "127.0.0.1", "127.0.0.1", False),
    ],
)  # fmt: skip
def test_which_hosts_are_this_server(host, bound, configured, allowed):
    assert host_allowed(host, bound, configured) is allowed


def test_every_refusal_is_counted_and_the_api_still_serves():
    async def scenario(server, port):
        for headers in ({"Origin": EVIL}, {"Host": "evil.example"}, {"Content-Type": "text/plain"}):
            await _send(port, _raw("POST", "/reset", "", headers))
        return await _send(port, _raw("GET", "/stats")), server.forbidden

    (status, stats), forbidden = _serve(scenario, proxy=_proxy())
    assert status == 200 and stats["control_errors"] == 3 and forbidden == 2


def test_toxiproxy_pythons_headers_are_served():
    """What requests (toxiproxy-python's transport) sends: its User-Agent, JSON bodies with their
    type, a bodiless POST /reset with none."""
    requests = pytest.importorskip("requests")

    async def scenario(server, port):
        base = f"http://127.0.0.1:{port}"

        def client():
            created = requests.post(
                f"{base}/proxies", json={"name": "a", "upstream": "127.0.0.1:9"}, timeout=5
            )
            sent = created.request.headers
            reset = requests.post(f"{base}/reset", timeout=5)
            return created.status_code, sent, reset.status_code, reset.request.headers

        return await asyncio.to_thread(client)

    created, sent, reset, reset_sent = _serve(scenario)
    assert created == 201 and sent["Content-Type"] == "application/json"
    assert sent["User-Agent"].startswith("python-requests/")
    assert reset == 204 and "Content-Type" not in reset_sent


def test_an_authorised_request_may_declare_a_form_as_urllib_does():
    """urllib declares a body application/x-www-form-urlencoded unless told otherwise (as the
    soak's client sends its PUT /profile); with the token, no web page can have sent it."""

    async def scenario(server, port):
        def client(token):
            headers = {} if token is None else {"Authorization": f"Bearer {token}"}
            body = json.dumps({"netem": "delay 3ms"}).encode()
            req = urllib.request.Request(
                f"http://127.0.0.1:{port}/profile/up", data=body, method="PUT", headers=headers
            )
            try:
                with urllib.request.urlopen(req, timeout=5) as resp:
                    return resp.status, req.get_header("Content-type")
            except urllib.error.HTTPError as exc:
                return exc.code, req.get_header("Content-type")

        return await asyncio.to_thread(client, TOKEN), await asyncio.to_thread(client, "wrong" * 8)

    (ok, declared), (denied, _) = _serve(scenario, token=TOKEN, proxy=_proxy())
    assert declared == "application/x-www-form-urlencoded"
    assert ok == 200 and denied == 401
