"""`wiremote run`: the whole system on this machine, one process per node and per link.

    camera ──▶ proxy[camera_controller] ──▶ controller ──▶ proxy[controller_robot] ──▶ robot
       ▲        (reverse: controller_camera)               (reverse: robot_controller)    │
       └──────────────────────── true pose (physics, direct) ─────────────────────────────┘

Every process runs on 127.0.0.1 with ports chosen free beforehand, in its own
process group and with a parent-death signal, so none outlives `run` (even if
`run` itself is killed). A fresh random key is passed in the environment unless
one is given. Each node writes its logs into the run directory; at the end the
metrics are computed from those logs alone (what `wiremote report` would read).

A run that fails says so: a process that dies or is killed before the end stops the
run, is named with its signal or exit status on one stderr line, and `result.json`
carries a `failure` field (node, signal or status, when) and the measured duration;
the exit status is 1. A signal (SIGINT, SIGTERM) stops the run the same way: the logs so far
are summarised, `failure` says `interrupted by SIGTERM` (node: the command itself) and the exit
status is 128 + the signal's number. The run directory is held with the lock every writer of a
run directory takes (wiremote.runs.lock) for the life of the run, and one that holds a run is
refused without --force.

Because all processes share this host's monotonic clock, and `run` knows the
clock offset and drift it injected into each, the logs give each datagram's true
one-way delay; the sender's period + delay uses the controller's own
clock-synchronised estimate, as a deployment on separate hosts would.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable
from pathlib import Path

import tomli_w

from wiremote.analysis.summary import summarise
from wiremote.config.schema import Config
from wiremote.nodes.pipeline import Placement
from wiremote.runs import layout
from wiremote.runs.lock import DirectoryRefused, lock_run_directory
from wiremote.runs.mcap_log import write_mcap
from wiremote.runs.reader import RunDirectoryError, read_run
from wiremote.runs.writer import write_facts, write_result
from wiremote.topology import ENDPOINTS, LINK_OF, NODES, PROXY_OF, REVERSE_OF, WIRELESS_LINK, proxy_seed

READY_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 5.0
_PR_SET_PDEATHSIG = 1
EXIT_FAILED = 1
EXIT_USAGE = 2
RUN_LOCK = layout.RUN_LOCK
# Space set aside at start for run.json and result.json, released when the run is summarised:
# a run stopped by a full disk still records why.
RESULT_RESERVE = ".result.reserve"
RESULT_RESERVE_BYTES = 256 * 1024


class RunError(RuntimeError):
    pass


def describe_exit(returncode: int) -> dict:
    """A process's end as the failure field gives it: the signal's name or the exit status."""
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f"signal {-returncode}"
        return {"signal": name, "status": None, "how": f"killed by {name}"}
    return {"signal": None, "status": returncode, "how": f"exited with status {returncode}"}


def last_line(path: Path) -> str:
    """The last non-empty line of a log (bounded read), or ''."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 4096))
            lines = f.read().decode(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return lines[-1].strip()[:300] if lines else ""


def space_left(directory: Path) -> str:
    """'' , or what a node that left no word (its stderr is on the same disk) most likely met."""
    try:
        fs = os.statvfs(directory)
    except OSError:
        return ""
    if fs.f_bavail * fs.f_frsize < 64 * 1024:
        return f"[Errno {errno.ENOSPC}] {os.strerror(errno.ENOSPC)}: {directory}"
    return ""


def interruption(signum: int, at_s: float | None, command: str) -> dict:
    """The failure field of a run that a signal stopped: the command itself, the signal, when."""
    name = signal.Signals(signum).name
    return {
        "node": command,
        "signal": name,
        "status": None,
        "how": f"interrupted by {name}",
        "at_s": None if at_s is None else round(at_s, 3),
    }


class Interrupted:
    """SIGINT and SIGTERM caught while a run goes (the first one is kept) instead of ending the
    process at once: the run then stops, its logs are summarised and the exit status is 128 + N."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self.at_ns: int | None = None  # host monotonic
        self._previous: dict = {}

    def _on_signal(self, signum, frame) -> None:
        if self.signum is None:
            self.signum, self.at_ns = signum, time.monotonic_ns()

    def __bool__(self) -> bool:
        return self.signum is not None

    def __enter__(self) -> Interrupted:
        self._previous = {s: signal.signal(s, self._on_signal) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)

    def record(self, system: System, command: str) -> None:
        """Make the interruption the run's failure (unless a process failed first) and end its
        measured window at the signal."""
        if self.signum is None or system.failure is not None:
            return
        if system.go_ns is not None and self.at_ns is not None:
            system.end_ns = max(system.go_ns, min(system.end_ns or self.at_ns, self.at_ns))
        go, end = system.go_ns, system.end_ns
        at_s = None if go is None or end is None else (end - go) * 1e-9
        system.failure = interruption(self.signum, at_s, command)

    @property
    def exit_status(self) -> int:
        """128 + the signal's number, as a shell reports a process the signal ended."""
        assert self.signum is not None
        return 128 + self.signum


def free_ports(count: int) -> list[int]:
    """Ports the kernel says are free now (bound together, so distinct)."""
    socks = []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _child_setup() -> None:
    # Die with the parent, whatever kills it (Linux); elsewhere the process group still helps.
    with contextlib.suppress(Exception):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


def default_out_dir(config: Config) -> Path:
    arch = Placement.parse(config["placement.architecture"]).name
    base = Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{arch}-seed{config['seed']}"
    out, n = base, 1
    while out.exists():
        n += 1
        out = base.with_name(f"{base.name}-{n}")
    return out


class System:
    """The five processes of a run. start() → (running) → stop(); usable as a context manager."""

    mode = "realtime"  # as run.json and the summary name it

    def __init__(
        self,
        config: Config,
        out: Path,
        key: str | None = None,
        extra: dict | None = None,
        metrics_base_port: int | None = None,
        control_token: str | None = None,
    ):
        self.config = config
        # /metrics of each node and proxy: consecutive ports from this one (0: any free ones)
        self.metrics_base_port = metrics_base_port
        self.metrics: dict[str, str] = {}  # process name -> its /metrics URL
        self.out = Path(out)
        self.key = key or secrets.token_hex(32)
        # The proxies' control API token: the one given (--control-token-file, so that a scrape
        # config can name it before the run) or a fresh one; in the run directory's control.token,
        # a file only the user can read, which the proxies are given.
        self.control_token = control_token or secrets.token_hex(32)
        self.control_token_file = self.out / "control.token"
        self.extra = extra or {}  # per-process extra arguments, e.g. {"robot": ["--spin-us", "100"]}
        self.procs: dict[str, subprocess.Popen] = {}
        self.go_ns: int | None = None
        self.end_ns: int | None = None
        self.ports: dict[str, int] = {}
        self.failure: dict | None = None  # the first process that ended before stop()

    def _spawn(self, name: str, argv: list[str]) -> None:
        env = dict(os.environ, WIREMOTE_KEY=self.key, PYTHONUNBUFFERED="1")
        env.pop("WIREMOTE_KEY_FILE", None)
        with (
            open(self.out / f"{name}.stdout.log", "wb") as so,
            open(self.out / f"{name}.stderr.log", "wb") as se,
        ):
            self.procs[name] = subprocess.Popen(
                [sys.executable, "-m", "wiremote.cli", *argv, *self.extra.get(name, [])],
                stdout=so,
                stderr=se,
                stdin=subprocess.DEVNULL,
                env=env,
                process_group=0,
                preexec_fn=_child_setup,
            )

    def start(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / RESULT_RESERVE).write_bytes(b"\0" * RESULT_RESERVE_BYTES)
        config_file = self.out / layout.CONFIG
        config_file.write_text(tomli_w.dumps(self.config.as_tree()))
        fd = os.open(self.control_token_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(self.control_token + "\n")
        names = (*NODES, "truth", *PROXY_OF.values())
        self.ports = dict(zip(names, free_ports(len(names)), strict=True))
        p = self.ports

        def at(name):
            return f"127.0.0.1:{p[name]}"

        c = self.config
        metered = {}  # process -> the extra arguments that serve its /metrics
        if self.metrics_base_port is not None:
            names = (*NODES, *PROXY_OF.values())
            base = self.metrics_base_port
            ports = free_ports(len(names)) if base == 0 else range(base, base + len(names))
            for name, port in zip(names, ports, strict=False):
                self.metrics[name] = f"http://127.0.0.1:{port}/metrics"
                # A proxy serves /metrics on its control port (with the run's token); a node on --metrics.
                metered[name] = [
                    "--control" if name in PROXY_OF.values() else "--metrics",
                    f"127.0.0.1:{port}",
                ]
            for link, proxy in PROXY_OF.items():
                metered[proxy] += ["--name", link]
        for link, proxy in PROXY_OF.items():
            _, receiver = ENDPOINTS[link]
            self._spawn(
                proxy,
                ["proxy", "--listen", at(proxy), "--upstream", at(receiver),
                 "--netem", c.link(link), "--netem-down", c.link(REVERSE_OF[link]),
                 "--seed", str(proxy_seed(c["seed"], link)),
                 "--control-token-file", str(self.control_token_file), *metered.get(proxy, []),
                 *(["--shared-medium"] if c[f"links.{link}_medium"] == "shared" else [])],
            )  # fmt: skip
        common = ["--config", str(config_file), "--out", str(self.out)]
        self._spawn("robot", ["robot", *common, "--listen", at("robot"), "--truth", at("truth"),
                              *metered.get("robot", [])])  # fmt: skip
        # A node sends as soon as it starts, and a datagram sent to a port not yet bound is lost: a
        # loaded host took 0.6 s to start the proxies, the camera's first 16 observations were lost
        # before the proxy and counted as the link's loss, and a proxy forwarded 9 that the
        # controller never saw. So each receiver is ready before its sender starts: the proxies and
        # the robot (who sends only replies on the links), then the controller, then the camera.
        self._wait_ready((*PROXY_OF.values(), "robot"))
        self._spawn("controller", ["controller", *common, "--listen", at("controller"),
                                   "--robot", at(PROXY_OF[WIRELESS_LINK]),
                                   *metered.get("controller", [])])  # fmt: skip
        self._wait_ready(("controller",))
        self._spawn("camera", ["camera", *common, "--listen", at("camera"), "--truth", at("truth"),
                               "--controller", at(PROXY_OF[LINK_OF["camera", "controller"]]),
                               *metered.get("camera", [])])  # fmt: skip
        self._wait_ready()
        self.go_ns = time.monotonic_ns()
        facts = {"metrics": self.metrics} if self.metrics else {}
        write_facts(
            self.out, fresh=True, mode=self.mode, go_ns=self.go_ns, ports=self.ports, pids=self.pids(),
            **facts,
        )  # fmt: skip

    def check_failure(self, expected: tuple[str, ...] = ()) -> dict | None:
        """The first process (not in `expected`) that has ended while the run goes on, as the
        `failure` field: node, signal or status, when (s after go), its last stderr line."""
        if self.failure is None:
            for name, proc in self.procs.items():
                if name not in expected and proc.poll() is not None:
                    now = time.monotonic_ns()
                    self.end_ns = now  # the run ends here, whatever was configured
                    at_s = 0.0 if self.go_ns is None else (now - self.go_ns) * 1e-9
                    reason = last_line(self.out / f"{name}.stderr.log") or space_left(self.out)
                    self.failure = {"node": name, **describe_exit(proc.returncode), "at_s": round(at_s, 3)}
                    if reason:
                        self.failure["stderr"] = reason
                    break
        return self.failure

    def failure_line(self, command: str) -> str:
        """The one stderr line that says the run failed."""
        f = self.failure or {}
        why = f": {f['stderr']}" if f.get("stderr") else ""
        when = f"after {f.get('at_s', 0):.2f} s"
        return f"wiremote {command}: {f.get('node')} {f.get('how')} {when}{why}; see {self.out}"

    def pids(self) -> dict[str, int]:
        return {name: proc.pid for name, proc in self.procs.items()}

    def _wait_ready(self, names: Iterable[str] | None = None) -> None:
        """Wait until each of `names` (default: every process) has said it is ready."""
        deadline = time.monotonic() + READY_TIMEOUT_S
        waiting = set(self.procs if names is None else names)
        while waiting:
            for name in list(waiting):
                if "ready" in (self.out / f"{name}.stdout.log").read_text(errors="replace"):
                    waiting.discard(name)
                elif self.procs[name].poll() is not None:
                    err = last_line(self.out / f"{name}.stderr.log")
                    raise RunError(f"{name} {describe_exit(self.procs[name].returncode)['how']}: {err}")
            if time.monotonic() > deadline:
                raise RunError(f"not ready after {READY_TIMEOUT_S:.0f} s: {', '.join(sorted(waiting))}")
            time.sleep(0.05)

    def stop(self) -> None:
        """SIGTERM every process (they flush their logs), then SIGKILL whatever is left."""
        if self.end_ns is None:
            self.end_ns = time.monotonic_ns()
        for proc in self.procs.values():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for proc in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(max(0.0, deadline - time.monotonic()))
        for proc in self.procs.values():
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()

    def __enter__(self):
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


# --- metrics from the logs -------------------------------------------------------------------


def realtime_summary(
    config: Config, out: Path, go_ns: int, end_ns: int, wall_s: float, mcap: bool = True, **facts
) -> dict:
    """The run's `--json` object from its logs alone, as `wiremote report` recomputes it; and
    (unless not `mcap`) run.mcap from the same reading of the logs.

    The measured window [go_ns, end_ns] (host monotonic), the wall time and any other `facts`
    are recorded in run.json first, so that the reader finds what this summary used."""
    write_facts(out, go_ns=go_ns, end_ns=end_ns, wall_s=wall_s, **facts)
    data = read_run(out, config)
    if mcap:
        write_mcap(data, Path(out) / layout.MCAP)
    return summarise(data)


def failed_summary(config: Config, out: Path, go_ns: int | None, end_ns: int | None, error: str) -> dict:
    """What result.json says of a run whose logs cannot be summarised: why, and how long it ran."""
    measured_s = None if go_ns is None or end_ns is None else round((end_ns - go_ns) * 1e-9, 3)
    return {
        "mode": "realtime",
        "seed": config["seed"],
        "duration_s": config["duration_s"],
        "measured_s": measured_s,
        "run_dir": str(out),
        "error": error,
    }


def finish(
    system: System, config: Config, wall_s: float, command: str, **facts
) -> tuple[dict | None, str | None]:
    """Summarise a stopped run into result.json (with its failure, if any, and measured duration).

    (summary, None), or (summary or None, one-line error) when the logs or the directory fail."""
    out = system.out
    with contextlib.suppress(OSError):  # the processes have stopped: their space is the summary's now
        (out / RESULT_RESERVE).unlink()
    if system.go_ns is not None and system.end_ns is not None:
        facts["measured_s"] = round((system.end_ns - system.go_ns) * 1e-9, 3)
    if system.failure is not None:
        facts["failure"] = system.failure
    try:
        if system.go_ns is None or system.end_ns is None:
            raise ValueError("the run never started")
        summary = realtime_summary(config, out, system.go_ns, system.end_ns, wall_s, **facts)
    except (OSError, ValueError, KeyError, IndexError, RunDirectoryError) as e:
        summary = failed_summary(config, out, system.go_ns, system.end_ns, str(e)) | {
            k: v for k, v in facts.items() if k in ("failure", "interrupted")
        }
        if system.failure is None:  # a run that looked fine but left unreadable logs
            error = f"wiremote {command}: cannot summarise {out}: {e}"
            try:
                write_result(out, summary)
            except OSError as w:
                error = f"wiremote {command}: cannot write {out / layout.RESULT}: {w.strerror or w}"
            return summary, error
    try:
        write_result(out, summary)
    except OSError as e:
        return summary, f"wiremote {command}: cannot write {out / layout.RESULT}: {e.strerror or e}"
    return summary, None


def run(
    config: Config,
    out: str | None,
    as_json: bool,
    metrics_base_port: int | None = None,
    foxglove=None,
    force: bool = False,
    control_token: str | None = None,
) -> int:
    """The `wiremote run` command: start, wait --duration (or a signal), stop, report; with
    `foxglove` (an Address), the live view served there while the run goes (wiremote.services.live);
    `control_token` for the proxies' control API and /metrics (else a fresh one).

    Exit status: 0, 1 if a process failed or the run directory could not be written, 2 if
    the directory is refused (in use, or holding a run without `force`), 128 + N after signal N
    (130 after Ctrl-C, 143 after SIGTERM: the run is recorded as failed, its logs kept)."""
    from wiremote.analysis.summary import format_table

    directory = Path(out) if out else default_out_dir(config)
    key = os.environ.get("WIREMOTE_KEY")
    key_file = os.environ.get("WIREMOTE_KEY_FILE")
    if key_file:
        key = Path(key_file).read_text().strip()
    view = None
    if foxglove is not None:  # checked before the directory is made: a missing extra leaves none
        from wiremote.services.live import DirectoryFeed, LiveView, LiveViewUnavailable

        try:
            view = LiveView(config, foxglove)
        except LiveViewUnavailable as e:
            print(f"wiremote run: {e}", file=sys.stderr)
            return EXIT_USAGE
    with Interrupted() as interrupted:  # from the claim on: a signal then ends the run as a failure
        try:
            lock = lock_run_directory(directory, "run", fresh=True, force=force)
        except DirectoryRefused as e:
            print(e.line, file=sys.stderr)
            if view is not None:
                view.close()
            return e.status
        with lock:
            feed = None
            if view is not None:
                where = f"ws://{foxglove.host}:{view.port}"
                print(f"wiremote run: Foxglove live view on {where}", file=sys.stderr, flush=True)
                feed = DirectoryFeed(view, directory)
            return _run(
                config,
                directory,
                key,
                as_json,
                format_table,
                metrics_base_port,
                feed,
                interrupted,
                control_token,
            )


def _run(
    config: Config,
    directory: Path,
    key: str | None,
    as_json: bool,
    format_table,
    metrics_base_port,
    feed,
    interrupted: Interrupted,
    control_token: str | None = None,
) -> int:
    system = System(config, directory, key, metrics_base_port=metrics_base_port, control_token=control_token)
    wall_start = time.perf_counter()
    try:
        try:
            system.start()
        except RunError as e:
            print(f"wiremote run: {e}", file=sys.stderr)
            return EXIT_FAILED
        except OSError as e:
            print(f"wiremote run: cannot start in {directory}: {e.strerror or e}", file=sys.stderr)
            return EXIT_FAILED
        for name, url in system.metrics.items():  # stderr: --json keeps stdout to one object
            print(f"metrics {name:<26} {url}", file=sys.stderr)
        end = time.monotonic() + config["duration_s"]
        while not interrupted and time.monotonic() < end:
            if system.check_failure() is not None:
                break
            if feed is not None:
                feed.poll()
            time.sleep(min(0.1, max(0.0, end - time.monotonic())))
    finally:
        system.stop()
        if feed is not None:
            feed.poll()
            feed.view.close()
    if system.failure is None:
        # A service that could not write its logs stops itself with status 1 (maybe only at stop).
        bad = {
            n: system.procs[n].returncode
            for n in NODES
            if system.procs[n].returncode not in (0, -signal.SIGTERM)
        }
        if bad:
            name = next(iter(bad))
            go_ns, end_ns = system.go_ns, system.end_ns
            ran_s = None if go_ns is None or end_ns is None else (end_ns - go_ns) * 1e-9
            system.failure = {"node": name, **describe_exit(bad[name]),
                              "at_s": None if ran_s is None else round(ran_s, 3)}  # fmt: skip
            if reason := last_line(directory / f"{name}.stderr.log") or space_left(directory):
                system.failure["stderr"] = reason
    interrupted.record(system, "run")
    facts = {"interrupted": True} if interrupted else {}
    summary, error = finish(system, config, time.perf_counter() - wall_start, "run", **facts)
    if system.failure is not None:  # one line: who failed, how, when, and what else went wrong
        also = "" if error is None else f" ({error.removeprefix('wiremote run: ')})"
        print(system.failure_line("run") + also, file=sys.stderr)
        if error is not None:
            return interrupted.exit_status if interrupted else EXIT_FAILED
    elif error is not None:
        print(error, file=sys.stderr)
        return EXIT_FAILED
    assert summary is not None
    if as_json:
        print(json.dumps(summary))
    elif "deviation_mm" in summary:
        print(format_table(summary))
        print(f"run directory      {directory}")
    else:
        print(f"run directory      {directory} ({summary.get('error')})")
    if interrupted:
        return interrupted.exit_status
    if system.failure is not None:
        return EXIT_FAILED
    return 0
