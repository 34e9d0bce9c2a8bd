"""One lock for every writer of a run directory (wiremote.runs.lock): a second writer is one line
and exit status 2, whatever the two commands are; a fresh run never overwrites one without
--force; the lock dies with its process and leaves no file behind."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.services.test_failsafe import claim_directory
from wiremote.cli.main import main
from wiremote.runs import layout
from wiremote.runs.lock import DirectoryRefused, lock_run_directory

WIREMOTE = [sys.executable, "-m", "wiremote.cli"]
SHORT = ["--duration", "2", "--set", "warmup_s=1"]
SCHEDULE = Path(__file__).resolve().parents[2] / "wiremote" / "services" / "soak-default.toml"


def _contents(directory: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir()) if p.is_file()}


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _mcap_messages(path: Path) -> int:
    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory) -> Path:
    """A simulated run directory, made once and copied where a test needs one."""
    out = tmp_path_factory.mktemp("lock") / "run"
    assert main(["sim", *SHORT, "--out", str(out), "--json"]) == 0
    return out


def test_two_sims_at_once_one_writes_and_the_other_is_refused(tmp_path):
    out = tmp_path / "run"
    argv = [*WIREMOTE, "sim", "--duration", "3", "--set", "warmup_s=1", "--out", str(out), "--json"]
    procs = [subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in "ab"]
    done = [(*p.communicate(timeout=120), p.returncode) for p in procs]
    done = [(code, out, err) for out, err, code in done]
    codes = sorted(code for code, _, _ in done)
    # The loser is refused as it starts (in use) or, if it started after the winner finished,
    # because the directory now holds a run: exit 2 with one line either way, never a second writer.
    assert codes == [0, 2], done
    _, _, err = next(d for d in done if d[0] == 2)
    line = _one_line(err)
    assert "in use by another run" in line or "--force" in line
    assert _mcap_messages(out / layout.MCAP) > 0  # whole and readable
    assert not list(out.glob("*.tmp")) and not (out / layout.RUN_LOCK).exists()


# Every writer of a run or sweep directory, given the directory `{dir}` (a copy of a simulated run).
WRITERS = {
    "sim": ["sim", *SHORT, "--out", "{dir}"],
    "sim --force": ["sim", *SHORT, "--out", "{dir}", "--force"],
    "run": ["run", "--duration", "5", "--out", "{dir}", "--force"],
    "soak": ["soak", "--duration", "5", "--schedule", str(SCHEDULE), "--out", "{dir}", "--force"],
    "collect": ["collect", "{dir}", "--timeout", "0.5"],
    "sweep": ["sweep", "--grid", "camera.fps=30", *SHORT, "--repeats", "1", "--jobs", "1", "--out", "{dir}"],
    "map": ["map", "--means", "5", "--jitters", "0", "--cuts", "0,5", *SHORT, "--out", "{dir}"],
    "report": ["report", "{dir}"],
}


@pytest.mark.parametrize("writer", WRITERS)
def test_every_writer_is_refused_while_a_run_holds_the_directory(writer, sim_dir, tmp_path, capsys):
    """As `wiremote run --out DIR` holds it while it runs: the other command changes nothing there."""
    out = tmp_path / "run"
    fd, refusal = claim_directory(out, False, "run")  # the live run's own claim...
    assert refusal is None
    try:
        shutil.copytree(sim_dir, out, dirs_exist_ok=True)  # ...and the files it has written so far
        before = _contents(out)
        code = main([a.replace("{dir}", str(out)) for a in WRITERS[writer]])
        err = capsys.readouterr().err
    finally:
        os.close(fd)
    assert code == 2, err
    assert "in use by another run" in _one_line(err)
    assert _contents(out) == before  # ground_truth.csv, run.mcap, result.json: untouched


def test_sim_refuses_a_directory_holding_a_run_and_force_replaces_it(sim_dir, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(sim_dir, out)
    before = _contents(out)
    assert main(["sim", *SHORT, "--seed", "11", "--out", str(out)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "holds a run" in line and "--force" in line
    assert _contents(out) == before
    assert main(["sim", *SHORT, "--seed", "11", "--out", str(out), "--force", "--json"]) == 0
    assert "seed = 11" in (out / layout.CONFIG).read_text()
    assert (out / layout.GROUND_TRUTH).read_bytes() != before[layout.GROUND_TRUTH]
    assert not (out / layout.RUN_LOCK).exists()


def test_a_directory_with_only_a_nodes_logs_holds_a_run(tmp_path, capsys):
    """A service's run directory (no config.toml yet, `collect` not run) is not overwritten either."""
    out = tmp_path / "run"
    out.mkdir()
    (out / layout.GROUND_TRUTH).write_text("t_ns\n1\n")
    assert main(["sim", *SHORT, "--out", str(out)]) == 2
    assert "holds a run (ground_truth.csv)" in _one_line(capsys.readouterr().err)
    assert (out / layout.GROUND_TRUTH).read_text() == "t_ns\n1\n"


def test_a_killed_holder_leaves_no_stale_lock(tmp_path):
    out = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import sys, time\n"
         "from wiremote.runs.lock import lock_run_directory\n"
         "lock = lock_run_directory(sys.argv[1], 'sim')\n"
         "print('held', flush=True)\n"
         "time.sleep(60)\n",
         str(out)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(DirectoryRefused) as refused:
            lock_run_directory(out, "sim")
        assert refused.value.status == 2
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=10)
        holder.stdout.close()
    # The kernel dropped the dead holder's lock: the next writer takes it at once.
    with lock_run_directory(out, "sim") as lock:
        assert lock.fd >= 0
    assert not (out / layout.RUN_LOCK).exists()


def test_a_lock_file_removed_under_a_waiting_writer_is_not_shared(tmp_path):
    """The release removes the file: an acquirer whose file was removed between its open and its
    lock must not believe it holds the directory while a third process holds the new file."""
    out = tmp_path / "run"
    first = lock_run_directory(out, "sim")
    stale = os.open(out / layout.RUN_LOCK, os.O_RDWR)  # opened before the release, as a racing writer
    first.release()
    with lock_run_directory(out, "sim") as second:  # a new file at the path
        import fcntl

        fcntl.flock(stale, fcntl.LOCK_EX | fcntl.LOCK_NB)  # the orphan is free to lock...
        assert not os.path.samestat(os.fstat(stale), os.stat(out / layout.RUN_LOCK))  # ...and is not it
        with pytest.raises(DirectoryRefused):
            lock_run_directory(out, "sim")
        assert second.fd >= 0
    os.close(stale)


def test_a_refused_writer_leaves_no_directory_it_made(tmp_path, capsys):
    out = tmp_path / "new" / "sweep"
    code = main(["sweep", "--grid", "camera.fps=30", "--set", "no.such_key=1", "--out", str(out)])
    assert code == 2 and "no.such_key" in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "new").exists()


def test_a_sweep_with_worker_processes_holds_its_directory_in_the_parent(tmp_path):
    """--jobs 2: the workers simulate, the parent writes results.csv and holds the lock until the
    sweep ends; the workers take no lock of their own (they would refuse each other)."""
    out = tmp_path / "sweep"
    argv = [*WIREMOTE, "sweep", "--grid", "camera.fps=20,30", "--duration", "10", "--set", "warmup_s=1",
            "--repeats", "1", "--jobs", "2", "--no-progress", "--out", str(out), "--json"]  # fmt: skip
    sweep = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not (out / layout.RUN_LOCK).exists() and time.monotonic() < deadline:
            assert sweep.poll() is None, sweep.communicate()
            time.sleep(0.01)
        # Just claimed: its two 10 s simulations have seconds to go.
        with pytest.raises(DirectoryRefused, match="in use by another run"):
            lock_run_directory(out, "report")
    finally:
        out_text, err = sweep.communicate(timeout=120)
    assert sweep.returncode == 0, err
    assert '"executed": 2' in out_text
    assert not (out / layout.RUN_LOCK).exists()
