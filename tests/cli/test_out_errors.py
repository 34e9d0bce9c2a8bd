"""`sim --out` where the directory cannot be written: a full disk or a read-only file system is one
stderr line and exit status 1, with no temporary file (nor half a run) left behind; a bad --out
(empty, too long, where nothing can be created) is one line before anything is simulated."""

from __future__ import annotations

import errno
import io
import os
import subprocess
from pathlib import Path

import pytest

import wiremote.sim.simulator
from wiremote.cli.main import main
from wiremote.runs import layout, lock, mcap_log, writer

SHORT = ["--duration", "2", "--set", "warmup_s=1"]
TMPFS_BYTES = 64 * 1024  # far less than a 2 s run's ~200 kB


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _code(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as e:  # argparse's own refusals
        return int(e.code or 0)


@pytest.fixture
def no_simulation(monkeypatch):
    """Fail the test if a simulation starts: the refusal must come first."""

    def refuse(*args, **kwargs):
        raise AssertionError("simulated before the directory was checked")

    monkeypatch.setattr(wiremote.sim.simulator, "simulate", refuse)


@pytest.fixture
def tmpfs(tmp_path):
    """mount(options) → a small tmpfs mounted under tmp_path, unmounted after the test."""
    mounted: list[Path] = []

    def mount(options: str) -> Path:
        point = tmp_path / f"fs{len(mounted)}"
        point.mkdir()
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)], capture_output=True, text=True
        )
        if done.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip() or done.returncode}")
        mounted.append(point)
        return point

    yield mount
    for point in mounted:
        subprocess.run(["umount", str(point)], check=False)


def test_sim_on_a_full_disk_is_one_line_and_leaves_no_file(tmpfs, capsys):
    disk = tmpfs(f"size={TMPFS_BYTES}")
    out = disk / "run"
    assert main(["sim", *SHORT, "--out", str(out), "--json"]) == 1
    captured = capsys.readouterr()
    line = _one_line(captured.err)
    assert line.startswith("wiremote sim: cannot write") and "No space left on device" in line
    assert captured.out == ""  # no summary of a run that was not written
    # Nothing temporary (run.mcap.tmp was 806 kB), nor the partial run: the directory is gone.
    assert list(disk.iterdir()) == []


def test_sim_into_a_read_only_file_system_is_one_line_before_simulating(tmpfs, capsys, no_simulation):
    read_only = tmpfs(f"size={TMPFS_BYTES},ro")
    for out in (read_only, read_only / "run"):  # the directory itself, and one to be made in it
        assert main(["sim", *SHORT, "--out", str(out)]) == 1
        line = _one_line(capsys.readouterr().err)
        assert line.startswith("wiremote sim: cannot") and "Read-only file system" in line
    assert list(read_only.iterdir()) == []


class _FailingFile(io.FileIO):
    """A file that takes `budget` bytes, then fails every write with `code`."""

    def __init__(self, path, code: int, budget: int):
        super().__init__(path, "wb")
        self.code, self.budget = code, budget

    def write(self, data) -> int:
        if len(data) > self.budget:
            raise OSError(self.code, os.strerror(self.code))
        self.budget -= len(data)
        return super().write(data)


def _failing_open(code: int, budget: int):
    """mcap_log's `open`: its files fail with `code` after `budget` bytes."""
    return lambda path, mode: _FailingFile(path, code, budget)


class _FailingOs:
    """writer's `os`, whose write() fails with `code` once `budget` bytes are written."""

    def __init__(self, code: int, budget: int):
        self.code, self.budget = code, budget

    def __getattr__(self, name):
        return getattr(os, name)

    def write(self, fd: int, data: bytes) -> int:
        if len(data) > self.budget:
            raise OSError(self.code, os.strerror(self.code))
        self.budget -= len(data)
        return os.write(fd, data)


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS], ids=["ENOSPC", "EROFS"])
@pytest.mark.parametrize("stage", ["csv", "mcap"])
def test_a_write_that_fails_is_one_line_and_leaves_no_file(tmp_path, monkeypatch, capsys, stage, code):
    """In process, the disk failing under the CSV logs or under run.mcap (its temporary file)."""
    if stage == "csv":
        monkeypatch.setattr(writer, "os", _FailingOs(code, budget=40_000))
    else:
        monkeypatch.setattr(mcap_log, "open", _failing_open(code, 20_000), raising=False)
    out = tmp_path / "run"
    assert main(["sim", *SHORT, "--out", str(out), "--json"]) == 1
    captured = capsys.readouterr()
    line = _one_line(captured.err)
    assert line.startswith(f"wiremote sim: cannot write {out}") and os.strerror(code) in line
    assert captured.out == ""
    assert not out.exists()  # no run.mcap.tmp, no half run: the directory it made is gone too


def test_a_failed_write_into_an_existing_directory_keeps_the_directory_and_others_files(
    tmp_path, monkeypatch, capsys
):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    monkeypatch.setattr(mcap_log, "open", _failing_open(errno.ENOSPC, 0), raising=False)
    assert main(["sim", *SHORT, "--out", str(out)]) == 1
    _one_line(capsys.readouterr().err)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


@pytest.mark.parametrize("code", [errno.EROFS, errno.EACCES, errno.ENOSPC], ids=["EROFS", "EACCES", "ENOSPC"])
def test_a_directory_that_cannot_be_written_is_said_before_simulating(
    tmp_path, monkeypatch, capsys, no_simulation, code
):
    """The lock file is the first write: a directory that refuses it is refused before the run."""

    class Refusing(_FailingOs):
        def open(self, path, *args, **kwargs):
            if str(path).endswith(layout.RUN_LOCK):
                raise OSError(self.code, os.strerror(self.code), str(path))
            return os.open(path, *args, **kwargs)

    monkeypatch.setattr(lock, "os", Refusing(code, 0))
    out = tmp_path / "run"
    assert main(["sim", *SHORT, "--out", str(out)]) == 1
    line = _one_line(capsys.readouterr().err)
    assert line == f"wiremote sim: cannot write {out}: {os.strerror(code)}"
    assert not out.exists()


LONG_NAME = "a" * 5000
DEEP_PATH = "ab/" * 1700  # 5100 characters of short names: beyond PATH_MAX


@pytest.mark.parametrize(
    ("command", "out", "status", "message"),
    [
        ("sim", "", 2, "an empty path"),
        ("run", "", 2, "an empty path"),
        ("soak", "", 2, "an empty path"),
        ("sweep", "", 2, "an empty path"),
        ("sim", LONG_NAME, 2, "File name too long"),
        ("sim", DEEP_PATH, 2, "File name too long"),
        ("sim", "/proc/self/x", 1, "cannot create /proc/self/x"),
    ],
    ids=["sim-empty", "run-empty", "soak-empty", "sweep-empty", "long-name", "deep-path", "proc"],
)
def test_a_bad_out_is_one_line_before_anything_runs(command, out, status, message, capsys, no_simulation):
    extra = ["--grid", "camera.fps=30"] if command == "sweep" else []
    assert _code([command, *extra, *SHORT, "--out", out]) == status
    line = _one_line(capsys.readouterr().err)
    assert message in line and len(line) < 400  # a 5000-character path is shown shortened
