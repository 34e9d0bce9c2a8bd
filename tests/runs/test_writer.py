"""The CSV writer on a failing disk: whole lines or none, then it stops."""

from __future__ import annotations

import errno
import os

import pytest

from wiremote.runs import writer
from wiremote.runs.writer import CsvLog, LogWriteError, write_result


def _lines(path) -> list[str]:
    text = path.read_text()
    assert text == "" or text.endswith("\n"), "a torn last line"
    return text.splitlines()


@pytest.mark.parametrize("fault", ["short", "enospc"])
def test_a_failing_write_is_cut_back_to_whole_lines_and_stops_the_log(tmp_path, monkeypatch, fault):
    path = tmp_path / "robot.Tick.csv"
    log = CsvLog(path, ("t_ns", "lateness_ns"), flush_rows=1000)
    for i in range(3):
        log.write((i, 10 * i))
    log.flush()
    real_write = os.write
    calls = []

    def failing_write(fd, data):
        calls.append(len(data))
        if fault == "short":  # a full disk: part of the buffer goes in, then nothing
            return real_write(fd, data[: len(data) // 2 + 1])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(writer.os, "write", failing_write)
    for i in range(3, 50):
        log.write((i, 10 * i))
    with pytest.raises(LogWriteError, match="logging stopped"):
        log.flush()
    assert log.failed is not None
    # Stopped: later rows are dropped, flush and close do not write or raise again.
    log.write((99, 990))
    log.flush()
    log.close()
    assert calls == [len("".join(f"{i},{10 * i}\n" for i in range(3, 50)))]
    assert _lines(path) == ["t_ns,lateness_ns", "0,0", "1,10", "2,20"]


def test_each_flush_is_one_write_of_whole_lines(tmp_path, monkeypatch):
    sizes = []
    real_write = os.write
    monkeypatch.setattr(writer.os, "write", lambda fd, data: sizes.append(data) or real_write(fd, data))
    with CsvLog(tmp_path / "a.csv", ("x",), flush_rows=10) as log:
        for i in range(25):
            log.write((i,))
    assert len(sizes) == 1 + 2 + 1  # the header, two full batches, the rest at close
    assert all(chunk.endswith(b"\n") for chunk in sizes)


def test_write_result_leaves_the_old_result_or_none_when_the_disk_fails(tmp_path, monkeypatch):
    write_result(tmp_path, {"a": 1})
    before = (tmp_path / "result.json").read_text()

    def full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(writer.Path, "write_text", full)
    with pytest.raises(OSError):
        write_result(tmp_path, {"a": 2})
    assert (tmp_path / "result.json").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]
