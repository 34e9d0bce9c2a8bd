"""A proxy whose upstream is its own listen address is refused: one datagram would loop it at
100% CPU until its control API stopped answering."""

from __future__ import annotations

import http.client
import json
import socket
import subprocess
import sys

import pytest

from netem.tests.test_proxy import LOCALHOST, ROOT, ProxyProcess, Reflector


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((LOCALHOST, 0))
        return sock.getsockname()[1]


@pytest.mark.parametrize("listen_host", [LOCALHOST, "0.0.0.0"])
def test_the_command_refuses_an_upstream_that_is_its_own_listen_address(listen_host):
    port = _free_port()
    args = [
        sys.executable,
        "-m",
        "netem",
        "--listen",
        f"{listen_host}:{port}",
        "--upstream",
        f"{LOCALHOST}:{port}",
    ]
    result = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert result.returncode == 1
    [line] = result.stderr.strip().splitlines()
    assert "own listen address" in line and "Traceback" not in result.stderr


@pytest.mark.realtime
def test_the_toxiproxy_api_refuses_a_proxy_that_would_loop():
    with Reflector() as upstream, ProxyProcess(upstream.port) as server:
        port = _free_port()
        connection = http.client.HTTPConnection(LOCALHOST, server.control_port, timeout=10)
        body = {"name": "loop", "listen": f"{LOCALHOST}:{port}", "upstream": f"{LOCALHOST}:{port}"}
        connection.request("POST", "/proxies", json.dumps(body), {"Content-Type": "application/json"})
        response = connection.getresponse()
        answer = json.loads(response.read())
        connection.close()
        assert server.stop() == 0, server.stderr
    assert response.status == 400 and "own listen address" in answer["error"]
