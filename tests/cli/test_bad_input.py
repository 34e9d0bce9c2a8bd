"""Every class of bad input to the `wiremote` command line: one stderr line, exit status 2.

Each row is a command line with placeholders for files made in the test's directory: a
number out of range or not ASCII, an --out that names a file, a file input that is missing,
a directory, a device, binary, empty or garbage, a corrupt run or sweep directory, a fault
schedule with fields of the wrong type, a --set value with a control character. In-process
(main([...]) with capsys) where nothing can block; in a subprocess with a timeout for FIFOs and
for what used to hang.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from netem.cli import proxy_main
from wiremote.cli.args import MAX_JOBS
from wiremote.cli.main import build_parser, main

WIREMOTE = [sys.executable, "-m", "wiremote.cli"]
KEY = "k" * 32
SIM = ["sim", "--duration", "0.5", "--set", "warmup_s=0.1"]
LISTEN = ["--listen", "127.0.0.1:0"]
# A rerun of the pristine sweep below (same base, so its files are read).
RESUME = ["sweep", "--grid", "camera.fps=30", "--duration", "0.5", "--set", "warmup_s=0.1", "--out"]

# The schedule of a soak whose fields have the wrong type (or value), each a TOML text.
FAULT = 'kind = "kill"\nnode = "camera"\nat_s = 1\nfor_s = 1\n'
SCHEDULES = {
    "at_s_text": '[[fault]]\nkind = "kill"\nnode = "camera"\nat_s = "soon"\nfor_s = 1\n',
    "at_s_bool": '[[fault]]\nkind = "kill"\nnode = "camera"\nat_s = true\nfor_s = 1\n',
    "at_s_nan": '[[fault]]\nkind = "kill"\nnode = "camera"\nat_s = nan\nfor_s = 1\n',
    "for_s_inf": '[[fault]]\nkind = "kill"\nnode = "camera"\nat_s = 1\nfor_s = inf\n',
    "for_s_list": '[[fault]]\nkind = "kill"\nnode = "camera"\nat_s = 1\nfor_s = [1]\n',
    "at_s_missing": '[[fault]]\nkind = "kill"\nnode = "camera"\nfor_s = 1\n',
    "name_int": f"[[fault]]\n{FAULT}name = 5\n",
    "kind_int": "[[fault]]\nkind = 5\nat_s = 1\nfor_s = 1\n",
    "kind_unknown": '[[fault]]\nkind = "flood"\nat_s = 1\nfor_s = 1\n',
    "link_list": '[[fault]]\nkind = "link"\nlink = ["controller_robot"]\nat_s = 1\nfor_s = 1\n',
    "netem_int": '[[fault]]\nkind = "link"\nlink = "controller_robot"\nnetem = 5\nat_s = 1\nfor_s = 1\n',
    "netem_bad": '[[fault]]\nkind = "link"\nlink = "controller_robot"\nnetem = "wob"\nat_s = 1\nfor_s = 1\n',
    "node_table": '[[fault]]\nkind = "kill"\nnode = {a = 1}\nat_s = 1\nfor_s = 1\n',
    "fault_int": "fault = 5\n",
    "fault_ints": "fault = [1, 2]\n",
    "field_unknown": f"[[fault]]\n{FAULT}at = 3\n",
    "key_unknown": "repeats = 3\n",
    "repeat_text": f'repeat_s = "x"\n[[fault]]\n{FAULT}',
    "repeat_short": f"repeat_s = 0.5\n[[fault]]\n{FAULT}",
    "threshold_text": f'recovery_threshold_mm = "x"\n[[fault]]\n{FAULT}',
    "threshold_nan": f"recovery_threshold_mm = nan\n[[fault]]\n{FAULT}",
    "overlap": f"[[fault]]\n{FAULT}[[fault]]\n{FAULT}",
}

# (command line, a fragment the one line must hold). Placeholders: {file} a regular file,
# {dir} a directory, {missing} a path that does not exist, {empty} an empty file, {binary}
# binary bytes, {garbage} text that parses as nothing, {big} a file over every size limit,
# {key} a good key file, {run} a simulated run directory, {sweep} a sweep directory,
# {schedule.NAME} a SCHEDULES entry, {csv.NAME} a trajectory CSV (TRAJECTORIES).
TRAJECTORIES = {
    "nan": "x_mm,y_mm\n0,0\nnan,5\n",
    "inf": "0,0\n1,inf\n",
    "huge": "0,0\n1e300,0\n",
    "far": "0,0\n100001,0\n",
    "arabic": "0,0\n١٢,3\n",
    "one_row": "x_mm,y_mm\n0,0\n",
    "short_row": "0,0\n5\n",
    "long": "".join(f"{(i % 2) * 90000},{i * 10}\n" for i in range(40)),
}
# Delay traces for a link profile's `trace FILE` ({trace.NAME}) and config files ({toml.NAME}).
TRACES = {
    "huge_delay": "t_s,delay_ms\n0,1e300\n0.01,5\n",
    "huge_delays": "1e300\n5\n",
    "huge_span": "0,5\n1e300,5\n",
    "arabic": "t_s,delay_ms\n0,١٢\n0.01,5\n",
}
TOMLS = {"digits": f"seed = {'9' * 5000}\n", "big_int": f"seed = {'9' * 400}\n"}
N400 = "9" * 400  # an integer beyond float's range: OverflowError
N5000 = "9" * 5000  # beyond Python's digit limit for int(): ValueError
HOST5000 = "a" * 5000  # a host name the resolver cannot encode: UnicodeError
ARABIC_PORT = "127.0.0.1:٣٣"  # str.isdigit() takes it, int() reads 33
BAD: list[tuple[list[str], str]] = [
    # -- numbers of the command line ------------------------------------------------------------
    ([*SIM, "--seed", "-1"], "--seed"),
    ([*SIM, "--seed", str(2**63)], "--seed"),
    ([*SIM, "--seed", "1.5"], "--seed"),
    ([*SIM, "--seed", "１２"], "--seed"),  # full-width digits
    ([*SIM, "--seed", "١٢"], "--seed"),  # Arabic-Indic digits
    ([*SIM, "--seed", "1" * 40], "--seed"),
    (["sim", "--duration", "nan"], "--duration"),
    (["sim", "--duration", "inf"], "--duration"),
    (["sim", "--duration", "-1"], "--duration"),
    (["sim", "--duration", "0"], "--duration"),
    (["sim", "--duration", "1e7"], "--duration"),
    (["sim", "--duration", "１"], "--duration"),
    (["sim", "--duration", "1_0"], "--duration"),
    (["sim", "--duration", ""], "--duration"),
    (["run", "--duration", "nan"], "--duration"),
    (["soak", "--duration", "inf"], "--duration"),
    (["report", "{run}", "--seed", "x"], "--seed"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--repeats", "1000000000"], "--repeats"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--repeats", "0"], "--repeats"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--repeats", "３"], "--repeats"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--jobs", "0"], "--jobs"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--jobs", "100000"], "--jobs"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--duration", "nan"], "--duration"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--seed", "-5"], "--seed"),
    (
        [
            "sweep",
            "--grid",
            "camera.fps=" + ",".join(map(str, range(1, 101))),
            "--grid",
            "camera.position_noise_mm=" + ",".join(map(str, range(100))),
            "--out",
            "{dir}/s",
            "--repeats",
            "100",
        ],
        "at most 100000",
    ),  # fmt: skip
    (["collect", "{dir}/c", "--timeout", "nan"], "--timeout"),
    (["collect", "{dir}/c", "--timeout", "inf"], "--timeout"),
    (["collect", "{dir}/c", "--timeout", "-1"], "--timeout"),
    (["collect", "{dir}/c", "--since-s", "nan"], "--since-s"),
    (["collect", "{dir}/c", "--since-s", "-1"], "--since-s"),
    (["camera", *LISTEN, "--epoch", "-1"], "--epoch"),
    (["camera", *LISTEN, "--epoch", str(2**64)], "--epoch"),
    (["controller", *LISTEN, "--epoch", "１"], "--epoch"),
    (["robot", *LISTEN, "--spin-us", "-1"], "--spin-us"),
    (["robot", *LISTEN, "--spin-us", "1" + "0" * 30], "--spin-us"),
    (["robot", *LISTEN, "--seed", "nan"], "--seed"),
    (["link", "controller_robot", *LISTEN, "--upstream", "127.0.0.1:70000"], "--upstream"),
    (["link", "controller_robot", *LISTEN, "--upstream", "127.0.0.1:9", "--duration", "inf"], "--duration"),
    (["sim", "--duration", "1e-320"], "--duration"),  # a subnormal: its inverse overflows
    (["measure", "--peer", "127.0.0.1:9", "--rate", "1e-320"], "--rate"),
    (["measure", "--peer", "127.0.0.1:9", "--rate", "1e-300"], "--rate"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--jobs", str(MAX_JOBS + 1)], "--jobs"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--jobs", "1024"], "--jobs"),
    (["map", "--out", "{dir}/m", "--jobs", str(MAX_JOBS + 1)], "--jobs"),
    ([*SIM, "--seed", N5000], "--seed"),
    (["sim", "--duration", N5000], "--duration"),
    # -- addresses ---------------------------------------------------------------------------------
    (["proxy", "--listen", f"{HOST5000}:1", "--upstream", "127.0.0.1:9"], "--listen"),
    (["proxy", "--listen", "127.0.0.1:0", "--upstream", f"{HOST5000}:9"], "--upstream"),
    (["proxy", "--listen", "127.0.0.1:0", "--upstream", "a..b:9"], "--upstream"),
    (["proxy", "--listen", ARABIC_PORT, "--upstream", "127.0.0.1:9"], "--listen"),
    (["proxy", "--listen", "127.0.0.1:0", "--upstream", ARABIC_PORT], "--upstream"),
    (["measure", "--peer", ARABIC_PORT, "--duration", "0.1", "--wait", "0"], "--peer"),
    (["echo", "--listen", ARABIC_PORT], "--listen"),
    (["camera", "--listen", ARABIC_PORT, "--insecure"], "--listen"),
    (["robot", "--listen", f"{HOST5000}:0", "--insecure"], "--listen"),
    (["link", "controller_robot", *LISTEN, "--upstream", ARABIC_PORT, "--duration", "1"], "--upstream"),
    (["link", "controller_robot", *LISTEN, "--upstream", f"{HOST5000}:9", "--duration", "1"], "--upstream"),
    (["run", "--duration", "5", "--foxglove", ARABIC_PORT], "--foxglove"),
    (["bogus"], "invalid choice"),
    (["sim", "--no-such-flag"], "unrecognized"),
    # -- --out naming a file (or under one) ------------------------------------------------------
    ([*SIM, "--out", ""], "--out"),
    ([*SIM, "--out", "{file}"], "not a directory"),
    ([*SIM, "--out", "{file}/sub"], "not a directory"),
    (["run", "--duration", "1", "--out", "{file}"], "not a directory"),
    (["soak", "--duration", "1", "--out", "{file}"], "not a directory"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{file}"], "not a directory"),
    (["report", "{run}", "--out", "{file}"], "not a directory"),
    (["camera", *LISTEN, "--insecure", "--out", "{file}"], "not a directory"),
    (["controller", *LISTEN, "--insecure", "--out", "{file}"], "not a directory"),
    (["robot", *LISTEN, "--insecure", "--out", "{file}"], "not a directory"),
    (
        ["link", "controller_robot", *LISTEN, "--upstream", "127.0.0.1:9", "--out", "{file}"],
        "not a directory",
    ),
    (["collect", "{file}"], "not a directory"),
    # -- --config --------------------------------------------------------------------------------
    ([*SIM, "--config", "{missing}"], "cannot read"),
    ([*SIM, "--config", "{dir}"], "a directory"),
    ([*SIM, "--config", "/dev/zero"], "a device"),
    ([*SIM, "--config", "{binary}"], "binary"),
    ([*SIM, "--config", "{empty}"], "empty"),
    ([*SIM, "--config", "{garbage}"], "not valid TOML"),
    ([*SIM, "--config", "{big}"], "limit"),
    ([*SIM, "--config", "{toml.digits}"], "over 4300 digits"),
    ([*SIM, "--config", "{toml.big_int}"], "seed"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--config", "/dev/zero"], "a device"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--config", "{binary}"], "binary"),
    (["report", "{run}", "--config", "{binary}"], "binary"),
    (["camera", *LISTEN, "--insecure", "--config", "/dev/zero"], "a device"),
    # -- trajectory.file -------------------------------------------------------------------------
    ([*SIM, "--set", "trajectory.kind=csv", "--set", "trajectory.file={missing}"], "trajectory.file"),
    ([*SIM, "--set", "trajectory.kind=csv", "--set", "trajectory.file={dir}"], "a directory"),
    ([*SIM, "--set", "trajectory.kind=csv", "--set", "trajectory.file=/dev/zero"], "a device"),
    ([*SIM, "--set", "trajectory.kind=csv", "--set", "trajectory.file={binary}"], "binary"),
    ([*SIM, "--set", "trajectory.kind=csv", "--set", "trajectory.file={empty}"], "empty"),
    ([*SIM, "--set", "trajectory.kind=csv", "--set", "trajectory.file={garbage}"], "x_mm,y_mm"),
    ([*SIM, "--set", "trajectory.kind=csv", "--set", "trajectory.file={big}"], "limit"),
    *(
        (
            [*SIM, "--set", "trajectory.kind=csv", "--set", f"trajectory.file={{csv.{name}}}"],
            "trajectory.file",
        )
        for name in TRAJECTORIES
    ),
    # -- delay traces of a link profile ----------------------------------------------------------
    *(
        ([*SIM, "--set", f"links.controller_robot=trace {{trace.{name}}}"], "links.controller_robot")
        for name in TRACES
    ),
    ([*SIM, "--set", "links.controller_robot=service trace {trace.huge_delay}"], "over the bound"),
    (
        [*SIM, "--set", "links.controller_robot=delay 5ms 1ms distribution empirical {trace.huge_delay}"],
        "1e+300",
    ),
    (
        [
            "proxy",
            "--listen",
            "127.0.0.1:0",
            "--upstream",
            "127.0.0.1:9",
            "--netem",
            "trace {trace.huge_delay}",
        ],
        "1e+300",
    ),
    # -- key files -------------------------------------------------------------------------------
    (["camera", *LISTEN, "--key-file", "{missing}"], "cannot read"),
    (["camera", *LISTEN, "--key-file", "{dir}"], "a directory"),
    (["camera", *LISTEN, "--key-file", "/dev/zero"], "a device"),
    (["camera", *LISTEN, "--key-file", "{empty}"], "empty"),
    (["camera", *LISTEN, "--key-file", "{blank}"], "only whitespace"),
    (["camera", *LISTEN, "--key-file", "{big}"], "limit"),
    (["robot", *LISTEN, "--key-file", "{short}"], "too short"),
    (["env:WIREMOTE_KEY_FILE={empty}", "run", "--duration", "5", "--out", "{dir}/r"], "empty"),
    (["env:WIREMOTE_KEY_FILE={blank}", "run", "--duration", "5", "--out", "{dir}/r"], "only whitespace"),
    (["env:WIREMOTE_KEY_FILE={dir}", "run", "--duration", "5", "--out", "{dir}/r"], "a directory"),
    (["env:WIREMOTE_KEY_FILE=/dev/zero", "run", "--duration", "5", "--out", "{dir}/r"], "a device"),
    (["env:WIREMOTE_KEY_FILE={binary}", "run", "--duration", "5", "--out", "{dir}/r"], "text"),
    (["env:WIREMOTE_KEY_FILE={missing}", "run", "--duration", "5", "--out", "{dir}/r"], "cannot read"),
    (["env:WIREMOTE_KEY=short", "run", "--duration", "5", "--out", "{dir}/r"], "too short"),
    (["env:WIREMOTE_KEY_FILE={empty}", "controller", *LISTEN], "empty"),
    # -- soak schedules --------------------------------------------------------------------------
    *((["soak", "--duration", "5", "--schedule", f"{{schedule.{name}}}"], "schedule") for name in SCHEDULES),
    (["soak", "--duration", "5", "--schedule", "{missing}"], "cannot read"),
    (["soak", "--duration", "5", "--schedule", "{dir}"], "a directory"),
    (["soak", "--duration", "5", "--schedule", "/dev/zero"], "a device"),
    (["soak", "--duration", "5", "--schedule", "{binary}"], "binary"),
    (["soak", "--duration", "5", "--schedule", "{empty}"], "empty"),
    (["soak", "--duration", "5", "--schedule", "{garbage}"], "not valid TOML"),
    # -- corrupt run directories ---------------------------------------------------------------
    (["report", "{missing}", "--no-plots"], "not a directory"),
    (["report", "{file}", "--no-plots"], "not a directory"),
    (["report", "{dir}", "--no-plots"], "no config.toml"),
    (["report", "{run:ground_truth.csv=binary}", "--no-plots"], "ground_truth.csv"),
    (["report", "{run:ground_truth.csv=latin1}", "--no-plots"], "UTF-8"),
    (["report", "{run:ground_truth.csv=empty}", "--no-plots"], "ground_truth.csv"),
    (["report", "{run:ground_truth.csv=header}", "--no-plots", "--recompute"], "no ground truth rows"),
    (["report", "{run:ground_truth.csv=dir}", "--no-plots"], "a directory"),
    (["report", "{run:*.csv=empty}", "--no-plots", "--recompute"], "ground_truth.csv"),
    (["report", "{run:links.csv=binary}", "--no-plots", "--recompute"], "links.csv"),
    (["report", "{run:links.csv=garbage}", "--no-plots", "--recompute"], "links.csv"),
    (["report", "{run:robot.Tick.csv=binary}", "--no-plots", "--recompute"], "robot.Tick.csv"),
    (["report", "{run:result.json=list}", "--no-plots"], "result.json: not a JSON object"),
    (["report", "{run:result.json=object}", "--no-plots"], "result.json: not a run summary"),
    (["report", "{run:result.json=binary}", "--no-plots"], "result.json"),
    (["report", "{run:result.json=dir}", "--no-plots"], "a directory"),
    (["report", "{run:run.json=list}", "--no-plots"], "run.json: not a JSON object"),
    (["report", "{run:run.json=binary}", "--no-plots"], "run.json"),
    (["report", "{run:config.toml=binary}", "--no-plots"], "config.toml"),
    (["report", "{run:config.toml=garbage}", "--no-plots"], "config.toml"),
    (["report", "{run:config.toml=empty}", "--no-plots"], "config.toml"),
    (["report", "{run:result.json=deep}", "--no-plots"], "result.json: JSON nested too deeply"),
    (["report", "{run:run.json=deep}", "--no-plots", "--recompute"], "run.json: JSON nested too deeply"),
    (["report", "{run:run.json=go_text}", "--no-plots", "--recompute"], "run.json: go_ns"),
    (["report", "{run:run.json=go_huge}", "--no-plots", "--recompute"], "run.json: go_ns"),
    (["report", "{run:run.json=go_float}", "--no-plots", "--recompute"], "run.json: go_ns"),
    (["report", "{run:run.json=end_list}", "--no-plots", "--recompute"], "run.json: end_ns"),
    (["report", "{run:run.json=wall_text}", "--no-plots", "--recompute"], "run.json: wall_s"),
    (["report", "{run:run.json=mode_int}", "--no-plots", "--recompute"], "run.json: mode"),
    *(
        (["report", f"{{run:ground_truth.csv={how}}}", "--no-plots", "--recompute"], "ground_truth.csv: line")
        for how in ("x_nan", "x_inf", "x_1e308", "t_nan", "t_inf", "t_digits", "x_arabic", "reversed")
    ),
    (["report", "{run:ground_truth.csv=reversed}", "--no-plots", "--recompute"], "times must increase"),
    (["report", "{run:ground_truth.csv=big200}", "--no-plots", "--recompute"], "limit"),
    # -- corrupt sweep directories ---------------------------------------------------------------
    (["report", "{sweep:results.csv=binary}", "--no-plots"], "results.csv"),
    (["report", "{sweep:results.csv=empty}", "--no-plots"], "results.csv"),
    (["report", "{sweep:results.csv=dir}", "--no-plots"], "a directory"),
    (["report", "{sweep:sweep.json=binary}", "--no-plots"], "sweep.json"),
    (["report", "{sweep:sweep.json=garbage}", "--no-plots"], "sweep.json"),
    (["report", "{sweep:sweep.json=list}", "--no-plots"], "sweep.json"),
    (["report", "{sweep:sweep.json=grid5}", "--no-plots"], "sweep.json"),
    (["report", "{sweep:sweep.json=deep}", "--no-plots"], "sweep.json: JSON nested too deeply"),
    (["report", "{sweep:sweep.json=grid_lists}", "--no-plots"], "sweep.json: 'grid'"),
    (["report", "{sweep:sweep.json=grid_ints}"], "sweep.json: 'grid'"),
    (["report", "{sweep:sweep.json=base_list}", "--no-plots"], "sweep.json: 'base'"),
    (["report", "{sweep:sweep.json=repeats_bool}", "--no-plots"], "sweep.json: 'repeats'"),
    (["report", "{sweep}", "--metric", "bogus", "--no-plots"], "--metric bogus"),
    (["report", "{sweep}", "--x", "bogus"], "--x bogus"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--scheduler", "xx:://"], "--scheduler"),
    ([*RESUME, "{sweep:results.csv=binary}"], "results.csv"),
    ([*RESUME, "{sweep:results.csv=norepeat}"], "results.csv"),
    ([*RESUME, "{sweep:sweep.json=garbage}"], "sweep.json"),
    ([*RESUME, "{sweep:sweep.json=list}"], "sweep.json"),
    ([*RESUME, "{sweep:sweep.json=grid5}"], "sweep.json"),
    ([*RESUME, "{sweep:sweep.json=no_base}"], "sweep.json: no 'base'"),
    ([*RESUME, "{sweep:sweep.json=grid_lists}"], "sweep.json: 'grid'"),
    ([*RESUME, "{sweep:sweep.json=deep}"], "sweep.json: JSON nested too deeply"),
    # A misspelt metric, on resuming: the table's columns say it at once (a new sweep: below).
    ([*RESUME, "{sweep}", "--metric", "deviation_mm.rsm"], "did you mean deviation_mm.rms"),
    # -- --set and --grid values ---------------------------------------------------------------------
    ([*SIM, "--set", "camera.fps=30\nrobot.tick_ms=0"], "control character"),
    ([*SIM, "--set", "links.controller_robot=delay 5ms\nloss 100%"], "control character"),
    ([*SIM, "--set", "links.controller_robot=delay 5ms\0"], "control character"),
    ([*SIM, "--set", "trajectory.file=a\rb"], "control character"),
    ([*SIM, "--set", 'trajectory.file="unterminated'], "expected a TOML value"),
    ([*SIM, "--set", "slip.edges_mm_s=[400"], "expected a TOML value"),
    ([*SIM, "--set", "seed=１２"], "seed"),
    (["sim", "--set", "duration_s=nan"], "duration_s"),
    (["sim", "--set", "duration_s=inf"], "duration_s"),
    (["sim", "--set", "duration_s=1e400"], "duration_s"),
    ([*SIM, "--set", f"seed={N400}"], "seed"),
    ([*SIM, "--set", f"seed=-{N400}"], "seed"),
    ([*SIM, "--set", f"warmup_s={N400}"], "warmup_s"),
    ([*SIM, "--set", f"warmup_s={N5000}"], "warmup_s"),
    ([*SIM, "--set", f"camera.fps=[{N5000}]"], "camera.fps"),
    ([*SIM, "--set", f"slip.edges_mm_s=[{N400}]"], "slip.edges_mm_s"),
    # 16 edges are 17 bins, more than a stage message carries at cuts 2-4 (the sim then failed
    # to encode, `run` refused every stage message): the tables' keys agree with it, so only
    # the bound refuses it.
    (
        [
            *SIM,
            "--set",
            f"slip.edges_mm_s=[{','.join(str(10 * i) for i in range(1, 17))}]",
            *(
                f"--set=slip.{t}=[{','.join(['0'] * 17)}]"
                for t in ("world_mean_mm_s", "world_sd_mm_s", "prior_mean_mm_s", "prior_sd_mm_s")
            ),
        ],
        "slip.edges_mm_s: expected at most 15 numbers",
    ),
    (["sweep", "--grid", f"camera.fps=[{N5000}]", "--out", "{dir}/s"], "camera.fps"),
    (["sweep", "--grid", f"camera.fps=30,{N400}", "--out", "{dir}/s"], "camera.fps"),
    ([*SIM, "--set", "seed=-1"], "seed"),
    ([*SIM, "--set", "seed=true"], "seed"),
    (
        [*SIM, "--set", "trajectory.kind=polyline", "--set", "trajectory.waypoints_mm=[[0,0],[nan,0]]"],
        "trajectory.waypoints_mm",
    ),  # fmt: skip
    (
        [
            *SIM,
            "--set",
            "trajectory.kind=polyline",
            "--set",
            "trajectory.waypoints_mm=[" + ",".join(f"[{(i % 2) * 90000},0]" for i in range(40)) + "]",
        ],
        "trajectory.waypoints_mm",
    ),  # fmt: skip
    ([*SIM, "--set", "nested.unknown.key=1"], "unknown key"),
    ([*SIM, "--set", "=1"], "expected KEY=VALUE"),
    (["sweep", "--grid", "camera.fps=30,\n40", "--out", "{dir}/s"], "control character"),
    (["sweep", "--grid", "camera.fps=[30,\n40]\nx=1", "--out", "{dir}/s"], "control character"),
    (["sweep", "--grid", "camera.fps=30,30", "--out", "{dir}/s"], "repeated"),
]


def _make_files(root: Path) -> dict[str, str]:
    files = {
        "file": root / "a-file",
        "dir": root / "a-dir",
        "missing": root / "missing" / "x",
        "empty": root / "empty",
        "blank": root / "blank",
        "binary": root / "binary",
        "garbage": root / "garbage",
        "big": root / "big",
        "key": root / "key",
        "short": root / "short",
    }
    files["file"].write_text("x\n")
    files["dir"].mkdir()
    files["empty"].write_bytes(b"")
    files["blank"].write_text("  \n\n")
    files["binary"].write_bytes(bytes(range(256)) * 4)
    files["garbage"].write_text("}}not [[ anything = \n")
    with open(files["big"], "wb") as f:  # sparse: over every limit, no disk used
        f.truncate((4 << 30) + 1)
    files["key"].write_text(KEY + "\n")
    files["short"].write_text("abc\n")
    out = {k: str(v) for k, v in files.items()}
    for name, text in SCHEDULES.items():
        (root / f"schedule-{name}.toml").write_text(text)
        out[f"schedule.{name}"] = str(root / f"schedule-{name}.toml")
    for name, text in TRAJECTORIES.items():
        (root / f"path-{name}.csv").write_text(text)
        out[f"csv.{name}"] = str(root / f"path-{name}.csv")
    for name, text in TRACES.items():
        (root / f"trace-{name}.csv").write_text(text)
        out[f"trace.{name}"] = str(root / f"trace-{name}.csv")
    for name, text in TOMLS.items():
        (root / f"config-{name}.toml").write_text(text)
        out[f"toml.{name}"] = str(root / f"config-{name}.toml")
    return out


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> dict[str, Path]:
    """A simulated run directory and a sweep directory, made once and copied for each row."""
    root = tmp_path_factory.mktemp("pristine")
    run = root / "run"
    assert main([*SIM, "--out", str(run), "--json"]) == 0
    sweep = root / "sweep"
    grid = ["--grid", "camera.fps=30", "--duration", "0.5", "--set", "warmup_s=0.1", "--repeats", "2"]
    assert main(["sweep", *grid, "--out", str(sweep), "--jobs", "1", "--no-progress", "--json"]) == 0
    return {"run": run, "sweep": sweep}


CORRUPTIONS = {
    "binary": lambda p: p.write_bytes(b"\x00\xff\x01binary" * 64),
    "latin1": lambda p: p.write_bytes("t_s,x_mm\n0,caf\xe9\n".encode("latin-1")),
    "empty": lambda p: p.write_bytes(b""),
    "header": lambda p: p.write_text(p.read_text().splitlines()[0] + "\n"),
    "garbage": lambda p: p.write_text("just,some\ngarbage,here,and more\n"),
    "norepeat": lambda p: p.write_text("seed,x\n1,2\n"),
    "list": lambda p: p.write_text("[]\n"),
    "object": lambda p: p.write_text('{"deviation_mm": 3}\n'),
    "grid5": lambda p: p.write_text('{"grid": 5}\n'),
    "fifo": lambda p: (p.unlink(missing_ok=True), os.mkfifo(p)),
    "deep": lambda p: p.write_text("[" * 100_000 + "]" * 100_000),  # RecursionError in json
    "go_text": lambda p: _facts(p, go_ns="x"),
    "go_huge": lambda p: _facts(p, go_ns=10**30),  # beyond int64
    "go_float": lambda p: _facts(p, go_ns=1e300),
    "end_list": lambda p: _facts(p, end_ns=[1]),
    "wall_text": lambda p: _facts(p, wall_s="x"),
    "mode_int": lambda p: _facts(p, mode=5),
    "x_nan": lambda p: _truth_cell(p, "x_mm", "nan"),
    "x_inf": lambda p: _truth_cell(p, "x_mm", "inf"),
    "x_1e308": lambda p: _truth_cell(p, "x_mm", "1e308"),
    "x_arabic": lambda p: _truth_cell(p, "x_mm", "١٢"),
    "t_nan": lambda p: _truth_cell(p, "t_s", "nan"),
    "t_inf": lambda p: _truth_cell(p, "t_s", "inf"),
    "t_digits": lambda p: _truth_cell(p, "t_s", "9" * 5000),
    "reversed": lambda p: _reverse_rows(p),  # reported a progress of -806 mm
    "big200": lambda p: os.truncate(p, 200 << 20),  # sparse: over the table limit, no disk used
    "no_base": lambda p: _meta(p, lambda m: m.pop("base")),  # KeyError on resuming
    "base_list": lambda p: _meta(p, lambda m: m.update(base=[1])),
    "grid_lists": lambda p: _meta(p, lambda m: m.update(grid={"camera.fps": [[1], {"a": 2}]})),  # TypeError
    "grid_ints": lambda p: _meta(p, lambda m: m.update(grid={"camera.fps": [30, 40]})),
    "repeats_bool": lambda p: _meta(p, lambda m: m.update(repeats=True)),
}


def _facts(path: Path, **facts) -> None:
    path.write_text(json.dumps({**json.loads(path.read_text()), **facts}))


def _meta(path: Path, change) -> None:
    meta = json.loads(path.read_text())
    change(meta)
    path.write_text(json.dumps(meta))


def _truth_cell(path: Path, column: str, value: str, row: int = 5) -> None:
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[row].split(",")
    cells[header.index(column)] = value
    lines[row] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


def _reverse_rows(path: Path) -> None:
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], *reversed(lines[1:])]) + "\n")


def _corrupt(source: Path, target: Path, spec: str) -> str:
    """A copy of `source` with the files named in spec ("NAME=HOW", NAME may be a glob) corrupted."""
    shutil.copytree(source, target)
    pattern, how = spec.split("=")
    for path in sorted(target.glob(pattern)) if "*" in pattern else [target / pattern]:
        if how == "dir":
            path.unlink(missing_ok=True)
            path.mkdir()
        else:
            CORRUPTIONS[how](path)
    return str(target)


def _substitute(args: list[str], files: dict[str, str], pristine: dict[str, Path], root: Path):
    env = {}
    out = []
    for n, arg in enumerate(args):
        for name in ("run", "sweep"):
            if arg.startswith("{" + name + ":"):
                arg = _corrupt(pristine[name], root / f"{name}-{n}", arg[len(name) + 2 : -1])
            elif arg == "{" + name + "}":
                arg = str(pristine[name])
        for name, path in files.items():
            arg = arg.replace("{" + name + "}", path)
        if arg.startswith("env:"):
            key, _, value = arg[4:].partition("=")
            env[key] = value
        else:
            out.append(arg)
    return out, env


def _one_line(code, err: str, fragment: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and fragment in lines[0], err


def _ids(rows):
    return [" ".join(a)[:70].replace("\n", "\\n").replace("\0", "\\0") for a, _ in rows]


@pytest.mark.parametrize("args, fragment", BAD, ids=_ids(BAD))
def test_bad_input_is_one_line_and_exit_2(args, fragment, tmp_path, pristine, monkeypatch, capsys):
    files = _make_files(tmp_path)
    argv, env = _substitute(args, files, pristine, tmp_path)
    monkeypatch.delenv("WIREMOTE_KEY", raising=False)
    monkeypatch.delenv("WIREMOTE_KEY_FILE", raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)

    def must_not_start(*a, **k):
        raise AssertionError("a run started")

    # Nothing may start: a bad input is refused before any process, socket or simulation.
    monkeypatch.setattr("wiremote.services.run.System.start", must_not_start)
    monkeypatch.setattr("wiremote.sim.simulator.simulate", must_not_start)
    monkeypatch.setattr("wiremote.analysis.sweep._run_local", must_not_start)
    monkeypatch.setattr("wiremote.services.base.ServiceClock", must_not_start)  # made once the key is read
    monkeypatch.setattr("netem.cli.run_loop", must_not_start)
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    _one_line(code, err, fragment)
    assert out == ""


# `python -m netem`, the proxy alone: the same addresses and numbers, the same one line.
NETEM_BAD = [
    (["--listen", f"{HOST5000}:1", "--upstream", "127.0.0.1:9"], "--listen"),
    (["--listen", "127.0.0.1:0", "--upstream", f"{HOST5000}:9"], "--upstream"),
    (["--listen", ARABIC_PORT, "--upstream", "127.0.0.1:9"], "--listen"),
    (["--listen", "127.0.0.1:0", "--upstream", ARABIC_PORT], "--upstream"),
    (["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:9", "--control", ARABIC_PORT], "--control"),
    (["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:9", "--seed", N5000], "--seed"),
    (
        ["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:9", "--netem", "trace {trace.huge_delay}"],
        "1e+300",
    ),
    (["--listen", "127.0.0.1:0", "--upstream", "127.0.0.1:9", "--netem", "trace {trace.arabic}"], "ASCII"),
]


@pytest.mark.parametrize("args, fragment", NETEM_BAD, ids=_ids(NETEM_BAD))
def test_python_m_netem_bad_input_is_one_line_and_exit_2(args, fragment, tmp_path, monkeypatch, capsys):
    files = _make_files(tmp_path)
    argv = [a.replace("{trace.huge_delay}", files["trace.huge_delay"]) for a in args]
    argv = [a.replace("{trace.arabic}", files["trace.arabic"]) for a in argv]

    def must_not_start(*a, **k):
        raise AssertionError("the proxy started")

    monkeypatch.setattr("netem.cli.run_loop", must_not_start)
    try:
        code = proxy_main(argv)
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    _one_line(code, err, fragment)
    assert out == ""


def test_a_new_sweeps_misspelt_metric_is_said_after_its_first_run(tmp_path, capsys):
    # A run's columns are known once one has run: the sweep stops there (that run kept, so a
    # corrected rerun resumes from it) instead of printing a column of dashes at the end.
    out = tmp_path / "s"
    argv = [*RESUME, str(out), "--repeats", "3", "--jobs", "1", "--metric", "deviation_mm.rsm"]
    code = main(argv)
    _one_line(code, capsys.readouterr().err, "--metric deviation_mm.rsm: not a column")
    assert (out / "results.csv").read_text().count("\n") == 2  # the header and the first run
    assert main([*argv[:-1], "deviation_mm.rms"]) == 0
    assert "ran 2, skipped 1" in capsys.readouterr().out


# -- what blocks or never ends: in a subprocess, with a deadline ------------------------------------

FIFO_ROWS = [
    ([*SIM, "--config", "{fifo}"], "a FIFO"),
    ([*SIM, "--set", "trajectory.kind=csv", "--set", "trajectory.file={fifo}"], "a FIFO"),
    (["camera", *LISTEN, "--key-file", "{fifo}"], "a FIFO"),
    (["env:WIREMOTE_KEY_FILE={fifo}", "run", "--duration", "5", "--out", "{dir}/r"], "a FIFO"),
    (["soak", "--duration", "5", "--schedule", "{fifo}"], "a FIFO"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--config", "{fifo}"], "a FIFO"),
    (["report", "{run}", "--config", "{fifo}", "--no-plots"], "a FIFO"),
    (["report", "{run:ground_truth.csv=fifo}", "--no-plots"], "a FIFO"),
    (["report", "{run:result.json=fifo}", "--no-plots"], "a FIFO"),
    (["report", "{sweep:sweep.json=fifo}", "--no-plots"], "a FIFO"),
    (["collect", "{dir}/c", "--timeout", "nan"], "--timeout"),
    (["collect", "{dir}/c", "--timeout", "inf"], "--timeout"),
    (["sweep", "--grid", "camera.fps=30", "--out", "{dir}/s", "--repeats", "1000000000"], "--repeats"),
]


@pytest.mark.parametrize("args, fragment", FIFO_ROWS, ids=_ids(FIFO_ROWS))
def test_what_could_block_exits_at_once(args, fragment, tmp_path, pristine):
    files = _make_files(tmp_path)
    files["fifo"] = str(tmp_path / "fifo")
    os.mkfifo(files["fifo"])
    argv, env = _substitute(args, files, pristine, tmp_path)
    environ = {k: v for k, v in os.environ.items() if k not in ("WIREMOTE_KEY", "WIREMOTE_KEY_FILE")}
    start = time.monotonic()
    result = subprocess.run(
        [*WIREMOTE, *argv], capture_output=True, text=True, timeout=60, env={**environ, **env}, cwd=tmp_path
    )
    assert time.monotonic() - start < 30  # refused at once, never after a wait
    _one_line(result.returncode, result.stderr, fragment)
    assert result.stdout == ""


# -- what keeps it so ---------------------------------------------------------------------------------


def test_no_subcommand_takes_an_unbounded_number():
    """Every int or float option of every subcommand has a bounded type (wiremote.cli.args)."""
    parser = build_parser()
    subparsers = next(a for a in parser._actions if a.choices and isinstance(a.choices, dict))
    unbounded = [
        f"{name} {'/'.join(action.option_strings) or action.dest}"
        for name, sub in subparsers.choices.items()
        for action in sub._actions
        if action.type in (int, float)
    ]
    assert unbounded == []


def test_a_good_key_file_and_a_quoted_set_value_still_work(tmp_path, capsys):
    key = tmp_path / "key"
    key.write_text(KEY + "\n")
    from wiremote.wire.keys import load_key

    assert load_key(str(key), {}, False) == KEY.encode()
    args = [*SIM, "--set", 'trajectory.kind="circle"', "--set", "links.controller_robot=delay 5ms", "--json"]
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["links"]["controller_robot"]["delay_ms"]["p50"] == 5.0


def test_an_empty_out_directory_is_used(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    assert main([*SIM, "--out", str(out), "--json"]) == 0
    assert (out / "result.json").exists()


# -- JSON output is always JSON ---------------------------------------------------------------------


def _strict(text: str):
    def refuse(constant: str):
        raise AssertionError(f"{constant} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_json_text_maps_non_finite_numbers_to_null():
    import numpy as np

    from wiremote.runs.writer import json_text

    value = {
        "a": float("nan"),
        "b": [float("inf"), -float("inf"), 1.5],
        "c": np.float64("nan"),
        "d": (np.int64(3),),
    }
    assert _strict(json_text(value)) == {"a": None, "b": [None, None, 1.5], "c": None, "d": [3]}


def test_report_json_of_a_result_with_overflowed_values_is_valid_json(tmp_path, pristine, capsys):
    run = Path(shutil.copytree(pristine["run"], tmp_path / "run"))
    result = json.loads((run / "result.json").read_text())
    result["deviation_mm"]["rms"] = float("inf")  # as an overflowed metric was once written
    result["links"]["controller_robot"]["loss"] = float("nan")
    (run / "result.json").write_text(json.dumps(result))  # Python's json writes Infinity, NaN
    assert main(["report", str(run), "--no-plots", "--json"]) == 0
    shown = _strict(capsys.readouterr().out)["runs"][str(run)]
    assert shown["deviation_mm"]["rms"] is None and shown["links"]["controller_robot"]["loss"] is None
    assert main(["report", str(run), "--no-plots"]) == 0  # the table shows them as —
    table = capsys.readouterr().out
    assert "rms —" in table and "loss —% of" in table


def test_collect_of_corrupt_logs_is_one_line(tmp_path, pristine, capsys):
    """collect reads the nodes' logs bounded: a binary one is one line (exit 1: the run failed)."""
    from wiremote.runs import layout
    from wiremote.topology import NODES

    run = Path(shutil.copytree(pristine["run"], tmp_path / "run"))
    for node in NODES:
        (run / layout.stats_file(node)).write_text("{}\n")
        CORRUPTIONS["binary"](run / layout.node_file(node, layout.TX))
    assert main(["collect", str(run), "--timeout", "1", "--set", "warmup_s=0.1"]) == 1
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1 and "binary" in err, err
