"""run.mcap of a real-time run, written with the summary from the CSVs: every channel's count and a
sample of its values against those CSVs, over the measured window."""

import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from wiremote.nodes import events as ev
from wiremote.runs import layout
from wiremote.runs.mcap_log import link_topic
from wiremote.runs.reader import read_facts, read_run, read_table, to_true_ns
from wiremote.topology import LINKS

pytestmark = pytest.mark.realtime


def test_run_mcap_matches_the_csvs_of_a_realtime_run(run_system):
    _, system = run_system(["warmup_s=1"], duration_s=4.0)
    out = system.out
    channels: dict[str, list] = {}
    with open(out / layout.MCAP, "rb") as f:
        reader = make_reader(f)
        for channel in reader.get_summary().channels.values():
            channels[channel.topic] = []
        for _, channel, message in reader.iter_messages():
            channels[channel.topic].append((message.log_time, json.loads(message.data)))
    facts = read_facts(out)
    go, end = facts["go_ns"], facts["end_ns"]

    truth = read_table(out / layout.GROUND_TRUTH)
    t_ns = truth.column("t_ns", int)
    inside = np.flatnonzero((t_ns >= go) & (t_ns <= end))
    pose, status = channels["/robot/pose"], channels["/robot/status"]
    assert len(pose) == len(status) == len(inside) > 300  # 100 Hz ticks for about 4 s
    rows = truth.dicts()
    for i in (0, len(inside) // 2, len(inside) - 1):
        row = rows[inside[i]]
        t, msg = pose[i]
        assert t == int(row["t_ns"]) - go
        assert msg["pose"]["position"]["x"] == float(row["x_mm"]) * 1e-3
        q = msg["pose"]["orientation"]
        assert 2 * math.atan2(q["z"], q["w"]) == pytest.approx(float(row["theta_rad"]), abs=1e-12)
        assert status[i][1]["lateness_ms"] == int(row["lateness_ns"]) * 1e-6
        assert status[i][1]["right_mm_s"] == float(row["right_mm_s"])

    config = read_run(out).config
    commands = read_table(out / layout.node_file("robot", ev.CommandApplied.__name__))
    true = to_true_ns(config, "robot", commands.column("t_ns", int)) - go
    kept = (true >= 0) & (true <= end - go)
    got = channels["/robot/commands"]
    assert len(got) == int(kept.sum()) > 100
    assert [m["source_seq"] for _, m in got] == commands.column("source_seq", int)[kept].tolist()
    assert [t for t, _ in got] == true[kept].tolist()

    observations = read_table(out / layout.node_file("controller", ev.ObservationUsed.__name__))
    true = to_true_ns(config, "controller", observations.column("t_ns", int)) - go
    assert len(channels["/observations"]) == int(((true >= 0) & (true <= end - go)).sum()) > 50

    run = read_run(out)  # the one reader matches each datagram with its arrival
    for link in LINKS:
        got = channels[link_topic(link)]
        series = run.links[link]
        assert len(got) == len(series.sent_ns) > 0
        # The file is in time order; a node's tx log is in the order its threads wrote it.
        expected = [
            (t, kind, None if math.isnan(d) else d)
            for t, kind, d in zip(
                series.sent_ns.tolist(), series.kind.tolist(), series.delay_ms.tolist(), strict=True
            )
        ]
        assert sorted(((t, m["kind"], m["delay_ms"]) for t, m in got), key=repr) == sorted(expected, key=repr)
    assert len(channels["/path"]) == 1
    watchdog = read_table(out / layout.node_file("robot", ev.Watchdog.__name__))
    true = to_true_ns(config, "robot", watchdog.column("t_ns", int)) - go
    kept = (true >= 0) & (true <= end - go)
    assert [m["level"] for _, m in channels["/robot/watchdog"]] == [
        3 if s else 2 for s in watchdog.column("stopped", int)[kept]
    ]
