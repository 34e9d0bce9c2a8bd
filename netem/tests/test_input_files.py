"""Every file netem reads is read bounded and without blocking.

A FIFO would block the proxy's event loop, /dev/zero would grow it without end, a
directory or an empty or binary file is refused: one line naming the file, from
the profile parser, the command line and `PUT /profile` alike (whose line does not say
why, as it would tell a client what is on the server's disk).
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from netem import ProfileError, parse_profile, traces
from netem.control import ControlServer
from netem.http import HttpError
from netem.proxy import Address, ProxyConfig, UdpProxy
from netem.traces import InputFileError, load_delay_series, read_bounded_bytes

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def bad_files(tmp_path):
    """Name -> (path, the words the one-line error must contain)."""
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    empty = tmp_path / "empty.csv"
    empty.write_bytes(b"")
    binary = tmp_path / "garbage.bin"
    binary.write_bytes(bytes(range(256)) * 16)
    words = tmp_path / "words.csv"
    words.write_text("no numbers here\nat all\n")
    return {
        "fifo": (str(fifo), "a FIFO"),
        "dev_zero": ("/dev/zero", "a device"),
        "directory": (str(tmp_path), "a directory"),
        "empty": (str(empty), "empty"),
        "binary": (str(binary), "binary"),
        "garbage_text": (str(words), "no numeric rows"),
        "missing": (str(tmp_path / "nowhere.csv"), "No such file"),
    }


NAMES = ["fifo", "dev_zero", "directory", "empty", "binary", "garbage_text", "missing"]


def _profiles(path: str) -> list[str]:
    return [f"trace {path}", f"delay 5ms 1ms distribution empirical {path}", f"service trace {path}"]


@pytest.mark.parametrize("name", NAMES)
def test_a_bad_file_in_a_profile_is_one_line_naming_it(bad_files, name):
    path, words = bad_files[name]
    for text in _profiles(path):
        with pytest.raises(ProfileError) as caught:
            parse_profile(text)
        message = str(caught.value)
        assert words in message and path in message and "\n" not in message, message


@pytest.mark.parametrize("name", NAMES)
def test_a_bad_file_in_put_profile_is_a_400_that_does_not_say_why(bad_files, name, caplog):
    """The API's answer is the same for every reason (it does not tell whether a path exists on
    the server); the server's log says which."""
    path, words = bad_files[name]
    server = ControlServer(UdpProxy(ProxyConfig(Address("127.0.0.1", 0), Address("127.0.0.1", 9))), None)
    with pytest.raises(HttpError) as caught:
        asyncio.run(server.handle("PUT", "/profile/up", json.dumps({"netem": f"trace {path}"}).encode()))
    assert caught.value.status == 400 and path in str(caught.value)
    assert str(caught.value).replace(path, "FILE") == (
        "cannot use 'FILE' (missing, unreadable, not a regular file, over 64 MiB, or not a delay series)"
    )
    assert words in caplog.text
    assert server.proxy.profiles() == {"up": "", "down": ""}


@pytest.mark.parametrize("name", ["fifo", "dev_zero", "binary"])
def test_a_bad_file_on_the_command_line_exits_2_with_one_line(bad_files, name):
    path, words = bad_files[name]
    args = [sys.executable, "-m", "netem", "--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:9"]
    result = subprocess.run(
        [*args, "--netem", f"delay 1ms trace {path}"], cwd=ROOT, capture_output=True, text=True, timeout=30
    )
    assert result.returncode == 2 and result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and "Traceback" not in result.stderr, result.stderr


def test_the_size_cap_is_checked_before_reading(tmp_path, monkeypatch):
    big = tmp_path / "big.csv"
    big.write_text("t_s,delay_ms\n" + "".join(f"{i},{i % 7}\n" for i in range(100)))
    monkeypatch.setattr(traces, "MAX_INPUT_BYTES", 200)
    with pytest.raises(InputFileError, match="over the 200-byte limit"):
        read_bounded_bytes(str(big))
    with pytest.raises(ProfileError, match="over the 200-byte limit"):
        parse_profile(f"trace {big}")
    monkeypatch.setattr(traces, "MAX_INPUT_BYTES", 1 << 20)
    assert len(load_delay_series(str(big))) == 100


@pytest.mark.parametrize(
    "content",
    [
        '{"timestamp": 1' + "0" * 40 + ', "payload": {"src_timestamp_ns": 1}}\n',  # int64 overflow
        "[" * 100_000 + "\n",  # not JSON lines, not columns
        '{"a": ' * 50_000 + "\n",  # deep nesting
    ],
)
def test_garbage_content_is_one_line_never_a_traceback(tmp_path, content):
    path = tmp_path / "trace.txt"
    path.write_text(content)
    with pytest.raises(ProfileError) as caught:
        parse_profile(f"trace {path}")
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)


def test_a_good_file_still_loads(tmp_path):
    path = tmp_path / "ok.csv"
    path.write_text("t_s,delay_ms\n0,5\n0.01,6\n")
    assert parse_profile(f"trace {path}").trace.path == str(path)


# -- values no link can have ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, words",
    [
        ("t_s,delay_ms\n0,1e300\n0.01,5\n", "a delay of 1e+300 ms"),  # overflowed the ns clock
        ("1e300\n5\n", "a delay of 1e+300 ms"),
        ("0,5\n1e300,5\n", "over the bound of"),  # a replay period of 1e300 s
        ("t_s,delay_ms\n0,١٢\n0.01,5\n", "not ASCII"),  # float() reads ١٢ as 12
        ("0,5\n0.01,1_0\n", "not a number"),
        (
            '{"timestamp": 1, "payload": {"src_timestamp_ns": 99999999999999999999999}}\n',
            "expected timestamp",
        ),
    ],
)
def test_a_trace_of_absurd_delays_is_one_line_naming_it(tmp_path, text, words):
    path = tmp_path / "trace.csv"
    path.write_text(text)
    for profile in _profiles(str(path)):
        with pytest.raises(ProfileError) as caught:
            parse_profile(profile)
        message = str(caught.value)
        assert words in message and str(path) in message and "\n" not in message, message


def test_a_trace_scaled_beyond_an_hour_is_refused(tmp_path):
    path = tmp_path / "trace.csv"
    path.write_text("5\n7\n")
    for profile in (
        f"trace {path} scale 1e12",
        f"service trace {path} scale 1e12",
        f"trace {path} offset 3600s",
    ):
        with pytest.raises(ProfileError, match="beyond 1 hour"):
            parse_profile(profile)
    assert parse_profile(f"trace {path} scale 2").trace is not None


def test_the_trace_bound_is_the_profiles():
    from netem.profile import MAX_TIME_MS

    assert traces.MAX_DELAY_MS == MAX_TIME_MS
