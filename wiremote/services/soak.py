"""`wiremote soak`: a long real-time run with a schedule of injected faults, reported per phase.

The system is `wiremote run`'s (wiremote.services.run.System: five processes on loopback), with each
proxy's control API on a loopback port. A schedule (TOML) lists faults, in seconds from the
start of the run, repeated every `repeat_s` if given:

    repeat_s = 60                     # optional: the list repeats until --duration
    recovery_threshold_mm = 0         # optional: 0 = max(2 × the baseline's p95, 10 mm)

    [[fault]]
    name = "delay step"
    kind = "link"                     # a profile change through the proxy's PUT /profile/...
    link = "controller_robot"         # camera_controller | controller_robot
    direction = "both"                # up | down | both
    netem = "delay 60ms 5ms order fifo"
    at_s = 8
    for_s = 4                         # then the configured profile is put back

    [[fault]]
    name = "controller crash"
    kind = "kill"                     # SIGKILL, then a fresh process after for_s
    node = "controller"               # controller | camera
    at_s = 40
    for_s = 2

A partition is `netem = "loss 100%"`. Each fault opens a phase that lasts until the next
fault (the first phase, before any fault, is the baseline). Per phase the report gives:

- deviation (cross-track, every robot tick), the robot's watchdog stops and the sensing
  watchdog's (control.max_observation_age_ms, on the node that decides the wheel speeds);
- time to recover: from the end of the fault to the first moment after which, for
  RECOVERY_HOLD_S (1 s), the deviation stays below the threshold and the robot is under
  control (neither watchdog is holding the wheels); null if that never happens in the phase;
- for a fault, `sensing_resume_s`: from its end to the sensing watchdog's first resume after
  it (null if it did not stop, or never resumed in the phase);
- per link, messages sent in the phase that never arrived, against what the proxy reports it
  dropped in the same phase (the difference is what a dead receiver or a stale bound took);
- the resident memory (VmRSS, /proc) of every process, sampled every second.

A process that ends outside the schedule (a crash, an unplanned kill, a node that could not
write its logs) stops the soak: it is named on one stderr line, `result.json` and `soak.json`
carry a `failure` field and the measured duration, and the exit status is 1. A signal (SIGINT,
SIGTERM) stops it as `wiremote run`'s does: the logs so far are reported, `failure` says
`interrupted by SIGTERM`, and the exit status is 128 + the signal's number.

A restarted node writes its logs afresh; the files of each earlier incarnation are moved
to `incarnations/<node>.<n>/` first, and all incarnations are read for the report.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from netem.traces import one_line
from wiremote.analysis import metrics as m
from wiremote.analysis.summary import deviation_of
from wiremote.config.schema import DAY_S, Config, ConfigError, read_toml
from wiremote.nodes import events as ev
from wiremote.nodes.cuts import Placement
from wiremote.runs import layout
from wiremote.runs.lock import add_force_option, lock_run_directory
from wiremote.runs.reader import RunData, read_run
from wiremote.runs.writer import json_text
from wiremote.services.run import (
    EXIT_FAILED,
    Interrupted,
    System,
    default_out_dir,
    finish,
    free_ports,
)
from wiremote.topology import NODES, PROXY_OF, REVERSE_OF

RECOVERY_HOLD_S = 1.0
MIN_THRESHOLD_MM = 10.0
SAMPLE_S = 1.0
TICK_S = 0.05
HTTP_TIMEOUT_S = 2.0
# Which proxy (named by its forward link) and direction carries each directed link.
LINK_PATH = {
    **{forward: (forward, "up") for forward in PROXY_OF},
    **{REVERSE_OF[forward]: (forward, "down") for forward in PROXY_OF},
}
KILLABLE = ("controller", "camera")


class ScheduleError(ValueError):
    """A fault schedule that cannot be run; the command prints it as one line, exit 2."""

    def __init__(self, message: str) -> None:
        super().__init__(one_line(message))


FAULT_FIELDS = ("name", "kind", "at_s", "for_s", "link", "direction", "netem", "node")
MAX_SCHEDULE_BYTES = 1 << 20
MAX_FAULTS = 10_000
MAX_THRESHOLD_MM = 100_000.0  # as the config's longest length


@dataclass(frozen=True)
class Fault:
    name: str
    kind: str  # "link" | "kill"
    at_s: float
    for_s: float
    link: str = ""
    direction: str = "both"
    netem: str = ""
    node: str = ""

    @property
    def end_s(self) -> float:
        return self.at_s + self.for_s


@dataclass(frozen=True)
class Schedule:
    faults: tuple[Fault, ...]
    threshold_mm: float  # 0: from the baseline

    @classmethod
    def load(cls, path: str, duration_s: float) -> Schedule:
        """The schedule in a TOML file (read bounded, a regular file only); ScheduleError, one line."""
        try:
            tree = read_toml(path, MAX_SCHEDULE_BYTES)
        except ConfigError as e:
            raise ScheduleError(str(e)) from None
        return cls.from_tree(tree, duration_s)

    @classmethod
    def from_tree(cls, tree: dict, duration_s: float) -> Schedule:
        """The schedule of a parsed TOML table; ScheduleError naming the fault and field at fault."""
        from netem.profile import ProfileError, parse_profile

        unknown = sorted(set(tree) - {"fault", "repeat_s", "recovery_threshold_mm"})
        if unknown:
            raise ScheduleError(f"unknown key {unknown[0]!r} (fault, repeat_s, recovery_threshold_mm)")
        entries = tree.get("fault", [])
        if not isinstance(entries, list) or not all(isinstance(f, dict) for f in entries):
            raise ScheduleError("fault: expected [[fault]] tables")
        if len(entries) > MAX_FAULTS:
            raise ScheduleError(f"{len(entries)} faults, expected at most {MAX_FAULTS}")
        base = []
        for i, f in enumerate(entries):
            where = f"fault {i + 1}"
            unknown = sorted(set(f) - set(FAULT_FIELDS))
            if unknown:
                raise ScheduleError(f"{where}: unknown field {unknown[0]!r} ({', '.join(FAULT_FIELDS)})")
            for name in ("at_s", "for_s"):
                if name not in f:
                    raise ScheduleError(f"{where}: needs at_s and for_s as numbers (no {name})")
            texts = {k: f[k] for k in ("name", "kind", "link", "direction", "netem", "node") if k in f}
            for name, value in texts.items():
                if not isinstance(value, str):
                    raise ScheduleError(f"{where}: {name}: expected a string, got {_shown(value)}")
            kind = f.get("kind")
            fault = Fault(
                name=f.get("name", f"{kind} {i + 1}"),
                kind=kind,
                at_s=_seconds(f["at_s"], f"{where}: at_s"),
                for_s=_seconds(f["for_s"], f"{where}: for_s"),
                link=f.get("link", ""),
                direction=f.get("direction", "both"),
                netem=f.get("netem", ""),
                node=f.get("node", ""),
            )
            if kind == "link":
                if fault.link not in PROXY_OF or fault.direction not in ("up", "down", "both"):
                    raise ScheduleError(f"{where}: link is one of {sorted(PROXY_OF)}, direction up|down|both")
                try:
                    parse_profile(fault.netem)
                except ProfileError as e:
                    raise ScheduleError(f"{where}: netem: {e}") from None
            elif kind == "kill":
                if fault.node not in KILLABLE:
                    raise ScheduleError(f"{where}: node is one of {list(KILLABLE)}")
            else:
                raise ScheduleError(f"{where}: kind is link or kill, got {kind!r}")
            if fault.at_s < 0 or fault.for_s <= 0:
                raise ScheduleError(f"{where}: at_s ≥ 0 and for_s > 0")
            base.append(fault)
        repeat = _seconds(tree.get("repeat_s", 0), "repeat_s")
        faults = list(base)
        if repeat > 0 and base:
            if repeat < max(f.end_s for f in base):
                raise ScheduleError("repeat_s is shorter than the schedule")
            k = 1
            while k * repeat < duration_s and k < 10_000 and len(faults) + len(base) <= MAX_FAULTS:
                faults += [Fault(**{**f.__dict__, "name": f.name, "at_s": f.at_s + k * repeat}) for f in base]
                k += 1
        ordered = tuple(sorted((f for f in faults if f.end_s < duration_s), key=lambda f: f.at_s))
        for a, b in zip(ordered, ordered[1:], strict=False):
            if b.at_s < a.end_s:
                raise ScheduleError(f"{b.name!r} at {b.at_s} s starts before {a.name!r} ends")
        threshold = tree.get("recovery_threshold_mm", 0)
        if (
            isinstance(threshold, bool)
            or not isinstance(threshold, (int, float))
            or not 0 <= threshold <= MAX_THRESHOLD_MM
        ):
            raise ScheduleError(
                f"recovery_threshold_mm: expected a number in [0, {MAX_THRESHOLD_MM:g}], "
                f"got {_shown(threshold)}"
            )
        return cls(ordered, float(threshold))


def _shown(value) -> str:
    """A schedule's value as a short piece of one error line."""
    text = repr(value)
    return text if len(text) <= 60 else text[:60] + "…"


def _seconds(value, where: str) -> float:
    """A schedule's time: a finite number of seconds in [0, a day]; ScheduleError otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= DAY_S:
        raise ScheduleError(f"{where}: expected a number of seconds in [0, {DAY_S:g}], got {_shown(value)}")
    return float(value)


# --- the control API and /proc --------------------------------------------------------------------


# Ten minutes of faults and recoveries (docs/soak.md), installed with the package.
DEFAULT_SCHEDULE: Final = Path(__file__).resolve().parent / "soak-default.toml"


def http(method: str, port: int, path: str, body: dict | None = None, token: str | None = None) -> dict:
    """One control API request to the proxy on loopback `port`, with the bearer `token`."""
    # Imported here: every command's parser imports this module, and urllib brings http and email.
    import urllib.request

    data = None if body is None else json.dumps(body).encode()
    headers = {"Content-Type": "application/json"}  # the control API takes JSON bodies only
    if token is not None:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", data=data, method=method, headers=headers)
    with urllib.request.urlopen(req, timeout=HTTP_TIMEOUT_S) as resp:
        return json.loads(resp.read())


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


# --- running ------------------------------------------------------------------------------------


class SoakSystem(System):
    """System whose camera and controller can be killed and started again."""

    mode = "soak"

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.argv: dict[str, list[str]] = {}
        self.incarnation: dict[str, int] = dict.fromkeys(NODES, 1)

    def _spawn(self, name: str, argv: list[str]) -> None:
        self.argv[name] = argv
        super()._spawn(name, argv)

    def kill(self, name: str) -> None:
        proc = self.procs[name]
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()

    def restart(self, name: str) -> None:
        keep = self.out / layout.INCARNATIONS / f"{name}.{self.incarnation[name]}"
        keep.mkdir(parents=True)
        for f in self.out.glob(f"{name}.*"):
            shutil.move(str(f), keep / f.name)
        self.incarnation[name] += 1
        self._spawn(name, self.argv[name])


def soak(
    config: Config,
    schedule: Schedule,
    out: Path,
    progress=None,
    progress_line=None,
    interrupted: Interrupted | None = None,
) -> dict:
    """Run the schedule; return the report (also written to out/soak.json).

    A process that ends outside the schedule stops the soak: the report then has `failure`
    (said through `progress_line`, one line) and `measured_s`; `error` if the directory failed.
    A signal caught by `interrupted` stops it too, recorded as the failure `interrupted by SIG…`."""
    duration = config["duration_s"]
    ports = dict(zip(PROXY_OF, free_ports(len(PROXY_OF)), strict=True))
    extra = {PROXY_OF[link]: ["--control", f"127.0.0.1:{port}"] for link, port in ports.items()}
    system = SoakSystem(config, out, os.environ.get("WIREMOTE_KEY"), extra)
    pending = list(schedule.faults)
    active: list[Fault] = []
    log: list[dict] = []
    memory: dict[str, list[tuple[float, float]]] = {}
    boundaries: list[tuple[float, dict]] = []  # (t_s, proxy stats) at every phase boundary
    unexpected: list[str] = []

    def proxy_stats() -> dict:
        return {link: http("GET", port, "/stats", token=system.control_token) for link, port in ports.items()}

    def set_profile(link: str, direction: str, text: str) -> None:
        for d in ("up", "down") if direction == "both" else (direction,):
            http("PUT", ports[link], f"/profile/{d}", {"netem": text}, system.control_token)

    wall0 = time.perf_counter()
    with system:
        go = system.go_ns
        assert go is not None  # set by start(), which entering the system runs
        boundaries.append((0.0, proxy_stats()))
        next_sample = 0.0
        while True:
            t = (time.monotonic_ns() - go) * 1e-9
            if t >= duration or interrupted:
                break
            for f in list(active):
                if t >= f.end_s:
                    active.remove(f)
                    if f.kind == "link":  # put the configured profiles back
                        if f.direction in ("up", "both"):
                            set_profile(f.link, "up", config.link(f.link))
                        if f.direction in ("down", "both"):
                            set_profile(f.link, "down", config.link(REVERSE_OF[f.link]))
                    else:
                        system.restart(f.node)
                    log.append({"t_s": round(t, 3), "end": f.name})
            while pending and t >= pending[0].at_s:
                f = pending.pop(0)
                boundaries.append((f.at_s, proxy_stats()))
                if f.kind == "link":
                    set_profile(f.link, f.direction, f.netem)
                else:
                    system.kill(f.node)
                active.append(f)
                log.append({"t_s": round(t, 3), "start": f.name})
                if progress:
                    progress(f"{t:7.1f} s  {f.name}")
            if t >= next_sample:
                next_sample += SAMPLE_S
                for name, proc in system.procs.items():
                    rss = rss_mb(proc.pid) if proc.poll() is None else None
                    if rss is not None:
                        memory.setdefault(name, []).append((round(t, 2), round(rss, 2)))
            killed = tuple(f.node for f in active if f.kind == "kill")
            failure = system.check_failure(expected=killed)
            if failure is not None:
                unexpected.append(failure["node"])
                if progress_line:
                    progress_line(system.failure_line("soak"))
                break
            time.sleep(TICK_S)
        if system.failure is None and not interrupted:
            boundaries.append((duration, proxy_stats()))
    if interrupted:
        interrupted.record(system, "soak")
        if progress_line:
            progress_line(system.failure_line("soak"))
    wall_s = time.perf_counter() - wall0
    summary, error = finish(system, config, wall_s, "soak", **({"interrupted": True} if interrupted else {}))
    if error is not None or system.failure is not None and "deviation_mm" not in (summary or {}):
        # Nothing to analyse per phase: the failure (or the error) and the measured duration.
        report: dict[str, Any] = {
            "failure": system.failure,
            "error": error,
            "run_dir": str(out),
            "all_recovered": False,
        }
        report["measured_s"] = (summary or {}).get("measured_s")
        with contextlib.suppress(OSError):
            (out / layout.SOAK_REPORT).write_text(json_text(report, indent=2) + "\n")
        return report
    run = read_run(out, config)
    run.summary, run.summary_source = summary, "recomputed"
    report = analyse(run, schedule, boundaries, memory)
    report.update(wall_s=run.wall_s, log=log, unexpected_exits=unexpected, run_dir=str(out))
    report["all_recovered"] = all(p["recovered"] for p in report["phases"] if p["fault"]) and not unexpected
    if system.failure is not None:
        report["failure"] = system.failure
        report["measured_s"] = summary.get("measured_s") if summary else None
    try:
        (out / layout.SOAK_REPORT).write_text(json_text(report, indent=2) + "\n")
    except OSError as e:
        report["error"] = f"wiremote soak: cannot write {out / layout.SOAK_REPORT}: {e.strerror or e}"
    return report


# --- analysis -----------------------------------------------------------------------------------


def recovery_time(t_s: np.ndarray, dev: np.ndarray, after_s: float, until_s: float, threshold: float):
    """First time ≥ after_s from which dev stays < threshold for RECOVERY_HOLD_S; minus after_s."""
    sel = (t_s >= after_s) & (t_s < until_s)
    t, d = t_s[sel], dev[sel]
    start = None
    for ti, di in zip(t, d, strict=True):
        if di < threshold:
            if start is None:
                start = ti
            if ti - start >= RECOVERY_HOLD_S:
                return float(start - after_s)
        else:
            start = None
    return None


def _holds(run: RunData, node: str, kind: type, t_s: np.ndarray):
    """A watchdog's events (stopped, age or silence) of `node`: the true times (s) it stopped and
    resumed, and whether it held the wheels at each of the times t_s."""
    events = run.events(node, kind)
    times = run.true_ns(node, [e.t_ns for e in events]) * 1e-9 if events else np.zeros(0)
    stopped = np.array([e.stopped == 1 for e in events], dtype=bool)
    if not events:
        return times, times, np.zeros(len(t_s), dtype=bool)
    last = np.searchsorted(times, t_s, side="right") - 1
    held = np.where(last >= 0, stopped[np.clip(last, 0, None)], False)
    return times[stopped], times[~stopped], held


def analyse(run: RunData, schedule: Schedule, boundaries, memory) -> dict:
    """The soak report of a run read back from its directory (all incarnations of every node)."""
    config = run.config
    t_s = run.truth["t_s"]
    dev = deviation_of(run)
    warmup = config["warmup_s"]
    watchdog, _, dog_held = _holds(run, "robot", ev.Watchdog, t_s)
    sensing_node = Placement.parse(config["placement.architecture"]).row.checks_observation_age
    sensing, sensing_resumed, sensing_held = _holds(run, sensing_node, ev.SensingWatchdog, t_s)
    # Whether a watchdog held the wheels at each truth sample: control has not resumed yet.
    held = dog_held | sensing_held

    # Per directed link: send times (true, s) and whether each arrived (the reader matches them
    # across a node's incarnations).
    links = {link: (s.sent_s, s.released_ns >= 0) for link, s in run.links.items()}

    faults = list(schedule.faults)
    first = faults[0].at_s if faults else config["duration_s"]
    base_sel = (t_s >= warmup) & (t_s < first)
    baseline_p95 = float(np.percentile(dev[base_sel], 95)) if base_sel.any() else MIN_THRESHOLD_MM
    threshold = schedule.threshold_mm or max(2 * baseline_p95, MIN_THRESHOLD_MM)
    duration = config["duration_s"]
    spans = [("baseline", None, warmup, first)] + [
        (f.name, f, f.at_s, faults[i + 1].at_s if i + 1 < len(faults) else duration)
        for i, f in enumerate(faults)
    ]
    stats_at = dict(boundaries)
    phases = []
    for name, fault, start, stop in spans:
        sel = (t_s >= start) & (t_s < stop)
        phase = {
            "name": name,
            "fault": None if fault is None else {k: v for k, v in fault.__dict__.items() if v != ""},
            "start_s": round(start, 3),
            "end_s": round(stop, 3),
            "deviation_mm": m.deviation_summary(t_s[sel], dev[sel], start),
            "watchdog_stops": int(((watchdog >= start) & (watchdog < stop)).sum()),
            "sensing_stops": int(((sensing >= start) & (sensing < stop)).sum()),
        }
        if fault is not None:
            resumed = sensing_resumed[(sensing_resumed >= fault.end_s) & (sensing_resumed < stop)]
            stopped = ((sensing >= start) & (sensing < stop)).any()
            first = round(float(resumed[0] - fault.end_s), 3) if len(resumed) else None
            phase["sensing_resume_s"] = first if stopped else None
            rec = recovery_time(t_s, np.where(held, np.inf, dev), fault.end_s, stop, threshold)
            phase["recovery_s"] = None if rec is None else round(rec, 3)
            phase["recovered"] = rec is not None
        lo, hi = stats_at.get(start if fault else 0.0), stats_at.get(stop)
        phase_links = {}
        for link, (ts, ok) in links.items():
            in_phase = (ts >= start) & (ts < min(stop, duration - 1.0))
            proxy, direction = LINK_PATH[link]
            dropped = None
            if lo is not None and hi is not None:
                dropped = hi[proxy][direction]["dropped_total"] - lo[proxy][direction]["dropped_total"]
            phase_links[link] = {
                "sent": int(in_phase.sum()),
                "lost": int((in_phase & ~ok).sum()),
                "proxy_dropped": dropped,
            }
        phase["links"] = phase_links
        phase["memory_mb"] = {
            proc: {"mean": round(float(np.mean(v)), 2), "max": round(float(np.max(v)), 2)}
            for proc, series in memory.items()
            if (v := [r for (t, r) in series if start <= t < stop])
        }
        phases.append(phase)

    growth = {}
    for proc, series in memory.items():
        values = np.array([r for t, r in series if t >= warmup])
        if len(values) >= 8:
            q = len(values) // 4
            growth[proc] = {
                "first_quarter_mb": round(float(np.median(values[:q])), 2),
                "last_quarter_mb": round(float(np.median(values[-q:])), 2),
                "growth_mb": round(float(np.median(values[-q:]) - np.median(values[:q])), 2),
            }
    return {
        "duration_s": config["duration_s"],
        "architecture": m.architecture_name(config["placement.architecture"]),
        "recovery_threshold_mm": threshold,
        "recovery_hold_s": RECOVERY_HOLD_S,
        "deviation_mm": run.summary["deviation_mm"] if run.summary else m.deviation_summary(t_s, dev, warmup),
        "phases": phases,
        "memory": {proc: series for proc, series in memory.items()},
        "memory_growth": growth,
    }


def format_report(report: dict) -> str:
    lines = [
        f"soak: {report['duration_s']:.0f} s, {report['architecture']}, recovery: deviation < "
        f"{report['recovery_threshold_mm']:.1f} mm for {report['recovery_hold_s']:.0f} s",
        f"{'phase':<22}{'from':>7}{'dev p95':>9}{'max':>8}{'wdog':>6}{'sense':>6}{'recover':>9}"
        "  lost/dropped (cam→ctl, ctl→robot)",
    ]
    for p in report["phases"]:
        rec = "-" if p["fault"] is None else (f"{p['recovery_s']:.2f}s" if p["recovered"] else "NEVER")
        d = p["deviation_mm"]
        lk = p["links"]
        lost = ", ".join(f"{lk[n]['lost']}/{lk[n]['proxy_dropped']}" for n in PROXY_OF)
        p95 = f"{d['p95']:.1f}" if d["p95"] is not None else "-"
        mx = f"{d['max']:.1f}" if d["max"] is not None else "-"
        lines.append(
            f"{p['name']:<22}{p['start_s']:>7.1f}{p95:>9}{mx:>8}{p['watchdog_stops']:>6}"
            f"{p.get('sensing_stops', 0):>6}{rec:>9}  {lost}"
        )
    for proc, g in sorted(report["memory_growth"].items()):
        lines.append(
            f"memory {proc:<26} {g['first_quarter_mb']:.1f} → {g['last_quarter_mb']:.1f} MB "
            f"({g['growth_mb']:+.1f})"
        )
    lines.append(f"all faults recovered: {'yes' if report['all_recovered'] else 'NO'}")
    return "\n".join(lines)


# --- the command --------------------------------------------------------------------------------


def register(subparsers, add_run_options) -> None:
    p = subparsers.add_parser(
        "soak",
        help="a long real-time run with a schedule of injected faults",
        description="Run the whole system in real time on loopback (as `wiremote run`) and inject the "
        "schedule's faults: link-profile changes through the proxies' control API (delay steps, jitter "
        "and loss bursts, partitions) and kills/restarts of the controller and the camera. Report per "
        "phase: deviation, watchdog stops, time to recover, messages lost vs dropped by the links, and "
        "every process's memory. Exit status 1 if a fault was not recovered from.",
    )
    add_run_options(p)
    add_force_option(p)
    p.add_argument(
        "--schedule",
        metavar="FILE.toml",
        default=str(DEFAULT_SCHEDULE),
        help="the fault schedule (default: the one installed with wiremote, soak-default.toml)",
    )
    p.set_defaults(func=main)


def main(args: argparse.Namespace, config: Config) -> int:
    try:
        schedule = Schedule.load(args.schedule, config["duration_s"])
    except ScheduleError as e:
        print(f"wiremote soak: schedule: {e}", file=sys.stderr)
        return 2
    out = (
        Path(args.out)
        if args.out
        else default_out_dir(config).with_name(default_out_dir(config).name + "-soak")
    )
    progress = None if args.json else (lambda line: print(line, flush=True))
    # From the claim on a signal ends the soak as a failure; a directory in use or holding a run
    # is refused in one line (wiremote.cli.main).
    with (
        Interrupted() as interrupted,
        lock_run_directory(out, "soak", fresh=True, force=getattr(args, "force", False)),
    ):
        try:
            report = soak(
                config,
                schedule,
                out,
                progress,
                lambda line: print(line, file=sys.stderr, flush=True),
                interrupted,
            )
        except OSError as e:  # the run directory could not be written as the soak started
            print(f"wiremote soak: {out}: {e.strerror or e}", file=sys.stderr)
            return interrupted.exit_status if interrupted else EXIT_FAILED
    if report.get("error"):
        print(report["error"], file=sys.stderr)
    if args.json:
        print(json_text(report))
    elif "phases" in report:
        print(format_report(report))
        print(f"run directory      {out}")
    if interrupted:
        return interrupted.exit_status
    return 0 if report["all_recovered"] and not report.get("error") else EXIT_FAILED
