"""`wiremote run`: the whole system on this machine, one process per node and per link.

    camera ──▶ proxy[camera_controller] ──▶ controller ──▶ proxy[controller_robot] ──▶ robot
       ▲        (reverse: controller_camera)               (reverse: robot_controller)    │
       └──────────────────────── true pose (physics, direct) ─────────────────────────────┘

Every process runs on 127.0.0.1 with ports chosen free beforehand, in its own
process group and with a parent-death signal, so none outlives `run` (even if
`run` itself is killed). A fresh random key is passed in the environment unless
one is given. Each node writes its logs into the run directory; at the end the
metrics are computed from those logs alone (what `wiremote report` would read).

Because all processes share this host's monotonic clock, and `run` knows the
clock offset and drift it injected into each, the logs give each datagram's true
one-way delay; the sender's period + delay uses the controller's own
clock-synchronised estimate, as a deployment on separate hosts would.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import tomli_w

from wiremote.analysis.summary import summarise
from wiremote.config.schema import Config
from wiremote.nodes.pipeline import Placement
from wiremote.runs import layout
from wiremote.runs.mcap_log import write_mcap
from wiremote.runs.reader import read_run
from wiremote.runs.writer import write_facts, write_result
from wiremote.topology import ENDPOINTS, LINK_OF, NODES, PROXY_OF, REVERSE_OF, WIRELESS_LINK, proxy_seed

READY_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 5.0
_PR_SET_PDEATHSIG = 1


class RunError(RuntimeError):
    pass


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
    ):
        self.config = config
        # /metrics of each node and proxy: consecutive ports from this one (0: any free ones)
        self.metrics_base_port = metrics_base_port
        self.metrics: dict[str, str] = {}  # process name -> its /metrics URL
        self.out = Path(out)
        self.key = key or secrets.token_hex(32)
        # The proxies' control API token: fresh for each run, in a file only the user can read.
        self.control_token = secrets.token_hex(32)
        self.control_token_file = self.out / "control.token"
        self.extra = extra or {}  # per-process extra arguments, e.g. {"robot": ["--spin-us", "100"]}
        self.procs: dict[str, subprocess.Popen] = {}
        self.go_ns: int | None = None
        self.end_ns: int | None = None
        self.ports: dict[str, int] = {}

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
                    "--control" if name in PROXY_OF.values() else "--metrics", f"127.0.0.1:{port}"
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
        self._spawn("controller", ["controller", *common, "--listen", at("controller"),
                                   "--robot", at(PROXY_OF[WIRELESS_LINK]),
                                   *metered.get("controller", [])])  # fmt: skip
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

    def pids(self) -> dict[str, int]:
        return {name: proc.pid for name, proc in self.procs.items()}

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + READY_TIMEOUT_S
        waiting = set(self.procs)
        while waiting:
            for name in list(waiting):
                if "ready" in (self.out / f"{name}.stdout.log").read_text(errors="replace"):
                    waiting.discard(name)
                elif self.procs[name].poll() is not None:
                    err = (self.out / f"{name}.stderr.log").read_text(errors="replace").strip()
                    raise RunError(f"{name} exited with {self.procs[name].returncode}: {err[-500:]}")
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


def run(
    config: Config, out: str | None, as_json: bool, metrics_base_port: int | None = None, foxglove=None
) -> int:
    """The `wiremote run` command: start, wait --duration (or a signal), stop, report; with
    `foxglove` (an Address), the live view served there while the run goes (services.live)."""
    from wiremote.analysis.summary import format_table

    directory = Path(out) if out else default_out_dir(config)
    feed = None
    if foxglove is not None:
        from services.live import DirectoryFeed, LiveView, LiveViewUnavailable

        try:
            view = LiveView(config, foxglove)
        except LiveViewUnavailable as e:
            print(f"wiremote run: {e}", file=sys.stderr)
            return 2
        where = f"ws://{foxglove.host}:{view.port}"
        print(f"wiremote run: Foxglove live view on {where}", file=sys.stderr, flush=True)
        feed = DirectoryFeed(view, directory)
    key = os.environ.get("WIREMOTE_KEY")
    key_file = os.environ.get("WIREMOTE_KEY_FILE")
    if key_file:
        key = Path(key_file).read_text().strip()
    system = System(config, directory, key, metrics_base_port=metrics_base_port)
    wall_start = time.perf_counter()
    interrupted = []

    def on_signal(signum, frame):
        interrupted.append(signum)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            system.start()
        except RunError as e:
            print(f"wiremote run: {e}", file=sys.stderr)
            return 1
        for name, url in system.metrics.items():  # stderr: --json keeps stdout to one object
            print(f"metrics {name:<26} {url}", file=sys.stderr)
        end = time.monotonic() + config["duration_s"]
        while not interrupted and time.monotonic() < end:
            failed = [n for n, p in system.procs.items() if p.poll() is not None]
            if failed:
                print(f"wiremote run: {', '.join(failed)} exited early; see {directory}", file=sys.stderr)
                break
            if feed is not None:
                feed.poll()
            time.sleep(min(0.1, max(0.0, end - time.monotonic())))
    finally:
        system.stop()
        if feed is not None:
            feed.poll()
            feed.view.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    facts = {"interrupted": True} if interrupted else {}
    # start() returned, so it set go_ns; stop() set end_ns.
    assert system.go_ns is not None and system.end_ns is not None
    summary = realtime_summary(
        config, directory, system.go_ns, system.end_ns, time.perf_counter() - wall_start, **facts
    )
    write_result(directory, summary)
    if as_json:
        print(json.dumps(summary))
    else:
        print(format_table(summary))
        print(f"run directory      {directory}")
    return 130 if interrupted and interrupted[0] == signal.SIGINT else 0
