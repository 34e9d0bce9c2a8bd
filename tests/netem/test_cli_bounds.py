"""Every number of `proxy`, `echo` and `measure` is bounded where it is parsed.

Each bad argument ends in one stderr line and exit 2 before anything starts
(in-process: the parsers exit before a socket is opened)."""

from __future__ import annotations

import contextlib
import socket
import threading

import pytest

from netem.cli import proxy_main
from wiremote.cli.main import main as wiremote_main

PROXY = ["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:9"]
ECHO = ["--listen", "127.0.0.1:0"]
MEASURE = ["--peer", "127.0.0.1:9"]

BAD = [
    # (command, arguments, a word the line names)
    ("proxy", ["--seed", "-1"], "--seed"),
    ("proxy", ["--seed", str(2**63)], "--seed"),
    ("proxy", ["--seed", "1.5"], "--seed"),
    ("proxy", ["--seed", "١٢"], "--seed"),  # non-ASCII digits
    ("proxy", ["--max-datagram", "0"], "--max-datagram"),
    ("proxy", ["--max-datagram", "65508"], "--max-datagram"),
    ("proxy", ["--idle-timeout", "nan"], "--idle-timeout"),
    ("proxy", ["--idle-timeout", "inf"], "--idle-timeout"),
    ("proxy", ["--idle-timeout", "-1"], "--idle-timeout"),
    ("proxy", ["--max-clients", "0"], "--max-clients"),
    ("proxy", ["--max-clients", "10000000"], "--max-clients"),
    ("proxy", ["--spin-us", "-1"], "--spin-us"),
    ("proxy", ["--spin-us", "1" + "0" * 40], "--spin-us"),
    ("proxy", ["--busy-poll-us", "-5"], "--busy-poll-us"),
    ("proxy", ["--busy-poll-us", "1e9"], "--busy-poll-us"),
    ("proxy", ["--listen", "127.0.0.1:70000"], "--listen"),
    ("proxy", ["--control", "0.0.0.0:0"], "--control-token-file"),
    ("proxy", ["--control", "127.0.0.1:0", "--control-token-file", "/dev/zero"], "/dev/zero"),
    ("proxy", ["--control", "127.0.0.1:0", "--control-token-file", "/nowhere/token"], "/nowhere/token"),
    ("proxy", ["--netem", "delay 1ms trace /dev/zero"], "/dev/zero"),
    ("echo", ["--duration", "0"], "--duration"),
    ("echo", ["--duration", "nan"], "--duration"),
    ("echo", ["--duration", "1e300"], "--duration"),
    ("echo", ["--max-datagram", "65500"], "--max-datagram"),
    ("measure", ["--rate", "inf"], "--rate"),
    ("measure", ["--rate", "-3"], "--rate"),
    ("measure", ["--rate", "1e9"], "--rate"),
    ("measure", ["--duration", "nan"], "--duration"),
    ("measure", ["--size", "5"], "--size"),
    ("measure", ["--size", "70000"], "--size"),
    ("measure", ["--wait", "-1"], "--wait"),
    ("measure", ["--wait", "nan"], "--wait"),
    ("measure", ["--peer", "nowhere"], "--peer"),
]


def _run(main, argv, capsys) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("command, args, word", BAD, ids=[f"{c} {' '.join(a)}"[:60] for c, a, _ in BAD])
def test_a_bad_number_is_one_line_and_exit_2(capsys, command, args, word):
    base = {"proxy": PROXY, "echo": ECHO, "measure": MEASURE}[command]
    code, out, err = _run(wiremote_main, [command, *base, *args], capsys)
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and word in lines[0] and "Traceback" not in err, err


@pytest.mark.parametrize("args", [["--seed", "-1"], ["--spin-us", "x"], ["--control", "192.0.2.1:8474"]])
def test_python_m_netem_is_bounded_too(capsys, args):
    code, out, err = _run(proxy_main, [*PROXY, *args], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1, err


def test_a_short_or_spaced_token_is_refused(tmp_path, capsys):
    for content in ("short", "a token with spaces in it", ""):
        token = tmp_path / "token"
        token.write_text(content)
        argv = [*PROXY, "--control", "127.0.0.1:0", "--control-token-file", str(token)]
        code, _, err = _run(proxy_main, argv, capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1 and str(token) in err, err


@contextlib.contextmanager
def _reflector():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.05)
    stop = threading.Event()

    def run():
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                data, addr = sock.recvfrom(65536)
                sock.sendto(data, addr)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield sock.getsockname()[1]
    finally:
        stop.set()
        thread.join(2)
        sock.close()


@pytest.mark.parametrize("out", ["/dev/full", "/nowhere/trace.csv"])
def test_measure_write_errors_are_one_line_and_nonzero(capsys, out):
    with _reflector() as port:
        argv = ["measure", "--peer", f"127.0.0.1:{port}", "--rate", "200", "--duration", "0.05"]
        code, _, err = _run(wiremote_main, [*argv, "--wait", "0.1", "--out", out], capsys)
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and out in lines[0] and "Traceback" not in err, err


def test_measure_out_a_directory_is_refused_before_probing(capsys, tmp_path):
    code, out, err = _run(wiremote_main, ["measure", *MEASURE, "--out", str(tmp_path)], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
