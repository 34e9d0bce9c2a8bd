"""The run-directory reader: columns by header name, torn and missing files, corrupt ones as one
error line, datagrams matched by (stream, seq), and node clocks turned into true time."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import tomli_w

from wiremote.config.resolution import resolve
from wiremote.nodes import events as ev
from wiremote.runs import layout
from wiremote.runs.reader import RunDirectoryError, read_run, read_table
from wiremote.runs.writer import CsvLog

WIREMOTE = [sys.executable, "-m", "wiremote.cli"]


def test_columns_are_read_by_header_name(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("seq,t_ns,stream\n7,1000,WheelCommand\n8,2000,Status\n")
    table = read_table(path, ("t_ns", "stream"))
    assert table.column("t_ns", int).tolist() == [1000, 2000]
    assert table.column("t_ns", int).dtype == np.int64
    assert table.column("stream").tolist() == ["WheelCommand", "Status"]
    assert table.dicts()[1] == {"seq": "8", "t_ns": "2000", "stream": "Status"}


def test_a_torn_last_line_is_left_out(tmp_path):
    path = tmp_path / "t.csv"
    # Killed mid-line: the last line has no newline, even where its cells happen to be complete.
    path.write_text("t_ns,x_mm\n1,0.5\n2,0.25\n3,0.1")
    table = read_table(path)
    assert len(table) == 2
    assert table.column("x_mm", float).tolist() == [0.5, 0.25]


def test_a_missing_file_is_an_empty_table_with_the_expected_columns(tmp_path):
    table = read_table(tmp_path / "absent.csv", layout.TX_COLUMNS)
    assert len(table) == 0 and table.columns == layout.TX_COLUMNS
    assert table.column("sent_ns", int).tolist() == []


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("t_ns,x_mm\n1,0.5\n2,abc\n3,0.1\n", "line 3, column x_mm: not a number: 'abc'"),
        ("t_ns,x_mm\n1.5,0.5\n", "line 2, column t_ns: not an integer: '1.5'"),
        ("t_ns,x_mm\n1,0.5\n2\n3,0.1\n", "line 3: 1 cells, the header has 2"),
        ("seq,x_mm\n1,0.5\n", "no column 't_ns'"),
    ],
)
def test_a_corrupt_csv_is_one_clear_error(tmp_path, text, fragment):
    path = tmp_path / "t.csv"
    path.write_text(text)
    with pytest.raises(RunDirectoryError) as e:
        read_table(path, ("t_ns",)).column("t_ns", int)
        read_table(path).column("x_mm", float)
    assert fragment in str(e.value) and str(path) in str(e.value)
    assert "\n" not in str(e.value)


def test_report_of_a_corrupt_run_directory_is_one_line_and_status_2(tmp_path):
    out = tmp_path / "run"
    subprocess.run(
        [*WIREMOTE, "sim", "--duration", "2", "--set", "warmup_s=1", "--out", str(out)],
        check=True,
        capture_output=True,
    )
    lines = (out / layout.LINKS).read_text().splitlines(keepends=True)
    lines[5] = lines[5].replace(lines[5].split(",")[2], "garbage", 1)
    (out / layout.LINKS).write_text("".join(lines))
    result = subprocess.run(
        [*WIREMOTE, "report", str(out), "--recompute", "--no-plots"], capture_output=True, text=True
    )
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert "links.csv: line 6, column sent_ns: not an integer: 'garbage'" in result.stderr


# --- a real-time directory written by hand ---------------------------------------------------------

GO_NS = 5_000_000_000
CLOCKS = [
    "clocks.controller.offset_s=2.0",
    "clocks.controller.drift_ppm=100.0",
    "clocks.robot.offset_s=-1.0",
    "clocks.robot.drift_ppm=-50.0",
]


def _local(spec_offset_s, drift_ppm, true_ns):
    return int(true_ns + spec_offset_s * 1e9 + true_ns * drift_ppm * 1e-6)


def _write(path, columns, rows):
    with CsvLog(path, columns) as log:
        for row in rows:
            log.write(row)


@pytest.fixture
def realtime_dir(tmp_path):
    """Three stage messages controller → robot: seq 1 arrives (twice), seq 2 is lost, seq 3 arrives."""
    config = resolve(overrides=[*CLOCKS, "warmup_s=1"], duration_s=2.0)
    d = tmp_path / "rt"
    d.mkdir()
    (d / layout.CONFIG).write_text(tomli_w.dumps(config.as_tree()))
    (d / layout.RUN_FACTS).write_text(
        json.dumps({"mode": "realtime", "go_ns": GO_NS, "end_ns": GO_NS + 2 * 10**9})
    )

    def ctl(t):
        return _local(2.0, 100.0, t)

    def rob(t):
        return _local(-1.0, -50.0, t)

    sends = {1: GO_NS + 100_000_000, 2: GO_NS + 110_000_000, 3: GO_NS + 120_000_000}
    arrivals = [(1, GO_NS + 103_000_000), (3, GO_NS + 125_000_000), (1, GO_NS + 140_000_000)]
    _write(
        d / "controller.tx.csv",
        layout.TX_COLUMNS,
        [(ctl(t), "robot", "WheelCommand", seq, ctl(t), 60) for seq, t in sends.items()],
    )
    _write(
        d / "robot.rx.csv",
        layout.RX_COLUMNS,
        [(rob(t), "controller", "WheelCommand", seq, ctl(sends[seq]), 60) for seq, t in arrivals],
    )
    truth = [(GO_NS + k * 10_000_000, rob(GO_NS + k * 10_000_000), *[0.0] * 7, 1000) for k in range(-2, 5)]
    _write(d / layout.GROUND_TRUTH, layout.REALTIME_TRUTH_COLUMNS, truth)
    _write(d / "robot.Tick.csv", ev.Tick._fields, [(rob(GO_NS + 10_000_000), 1234, 0.0, 0.0)])
    # The nodes sent and received nothing else: their stats say so (a service creates a log at
    # its first row, so these logs were never made).
    stats = {"camera": (0, 0), "controller": (0, 3), "robot": (3, 0)}
    for node, (accepted, sent) in stats.items():
        (d / layout.stats_file(node)).write_text(json.dumps({"accepted": accepted, "counts": {"sent": sent}}))
    return d


def test_a_missing_datagram_log_is_missing_not_a_total_loss(realtime_dir):
    # Read as empty, a missing robot.rx.csv made every stage message lost: "100% loss", exit 0.
    (realtime_dir / "robot.rx.csv").unlink()
    with pytest.raises(RunDirectoryError, match=r"robot\.rx\.csv: missing.*its stats count 3"):
        read_run(realtime_dir)
    (realtime_dir / layout.stats_file("robot")).unlink()
    with pytest.raises(RunDirectoryError, match=r"robot\.(rx|tx)\.csv: missing.*no robot\.stats\.json"):
        read_run(realtime_dir)
    # One whose stats say it received nothing is an empty log: its link's datagrams are lost.
    (realtime_dir / layout.stats_file("robot")).write_text('{"accepted": 0, "counts": {}}')
    assert read_run(realtime_dir).links["controller_robot"].lost.sum() == 3


def _no_more_than_1_gib():
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))


@pytest.mark.parametrize("how, words", [("fifo", "a FIFO"), ("dev_zero", "a device")])
def test_a_stats_file_that_is_no_regular_file_is_one_line_at_once(realtime_dir, how, words):
    # Read unbounded, a FIFO hung report --recompute and /dev/zero read 2.7 GB (MemoryError): in a
    # subprocess bounded in time and memory.
    path = realtime_dir / layout.stats_file("robot")
    path.unlink()
    if how == "fifo":
        os.mkfifo(path)
    else:
        path.symlink_to("/dev/zero")
    argv = [sys.executable, "-m", "wiremote.cli", "report", str(realtime_dir), "--recompute", "--no-plots"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=60, preexec_fn=_no_more_than_1_gib)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr[-2000:]
    assert str(path) in lines[0] and words in lines[0] and "Traceback" not in done.stderr


def test_datagrams_are_matched_by_stream_and_seq_in_true_time(realtime_dir):
    run = read_run(realtime_dir)
    link = run.links["controller_robot"]
    assert link.kind.tolist() == ["WheelCommand"] * 3
    # True times from the run's start, through each node's injected offset and drift (±1 ns of rounding).
    assert np.abs(link.sent_ns - [100_000_000, 110_000_000, 120_000_000]).max() <= 1
    assert link.released_ns[1] == -1  # lost
    assert np.abs(link.released_ns[[0, 2]] - [103_000_000, 125_000_000]).max() <= 1  # first arrival
    assert np.nan_to_num(link.delay_ms, nan=-1.0) == pytest.approx([3.0, -1.0, 5.0], abs=1e-5)
    assert len(run.links["robot_controller"].sent_ns) == 0


def test_ground_truth_is_cut_to_the_measured_window(realtime_dir):
    run = read_run(realtime_dir)
    assert run.mode == "realtime"
    assert run.truth["t_s"].tolist() == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04])
    assert run.truth["lateness_ns"].tolist() == [1000] * 5
    assert [e.lateness_ns for e in run.events("robot", ev.Tick)] == [1234]


def test_the_old_ground_truth_name_is_still_read(realtime_dir):
    (realtime_dir / layout.GROUND_TRUTH).rename(realtime_dir / layout.OLD_GROUND_TRUTH)
    assert len(read_run(realtime_dir).truth["t_s"]) == 5


def test_not_a_run_directory(tmp_path):
    with pytest.raises(RunDirectoryError, match="no config.toml"):
        read_run(tmp_path)
