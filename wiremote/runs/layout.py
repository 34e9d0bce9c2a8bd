"""The run directory's format: every file a run leaves behind, and the columns of each CSV.

The one place these names are written; the simulator's writer, the services, the reader and
the tests take them from here. A run directory holds:

- `config.toml`: the resolved configuration;
- `run.json`: facts about the run itself (mode, wall time, the measured window of a real-time
  run in the host's monotonic clock, whether it was interrupted);
- `ground_truth.csv`: the true pose and wheel speeds at every robot tick (a real-time run adds
  the host's time, the robot's clock and the tick's lateness; before, the services named this
  file `robot.ground_truth.csv`, which the reader still accepts);
- `<node>.<Event>.csv`: one per node and event type (wiremote.nodes.events), in the node's clock;
- the datagrams: `links.csv` and `links.dropped.csv` from the simulator, `<node>.tx.csv` /
  `<node>.rx.csv` from the services (a restarted service's earlier files under
  `incarnations/<node>.<n>/`);
- `result.json`: the run's summary, the `--json` object;
- `run.mcap`: the run on Foxglove channels (wiremote.runs.mcap_log), written with the summary;
- `.run.lock`: held (flock) by the command writing the directory, removed when it is done
  (wiremote.runs.lock).

A sweep directory holds `results.csv` (a row per run) and `sweep.json`.
"""

from __future__ import annotations

__all__ = [
    "CONFIG",
    "GROUND_TRUTH",
    "INCARNATIONS",
    "LINKS",
    "LINKS_COLUMNS",
    "LINK_DROPS",
    "LINK_DROPS_COLUMNS",
    "MAP_FIGURE",
    "MAP_TABLE",
    "OLD_GROUND_TRUTH",
    "POSE_COLUMNS",
    "REALTIME_TRUTH_COLUMNS",
    "RESULT",
    "RUN_FACTS",
    "RUN_LOCK",
    "RX_COLUMNS",
    "SIM_TRUTH_COLUMNS",
    "SOAK_REPORT",
    "SWEEP_META",
    "SWEEP_RESULTS",
    "TX_COLUMNS",
    "node_file",
    "stats_file",
]

CONFIG = "config.toml"
RESULT = "result.json"
RUN_FACTS = "run.json"
MCAP = "run.mcap"
RUN_LOCK = ".run.lock"  # every writer of a run or sweep directory holds it (wiremote.runs.lock)
GROUND_TRUTH = "ground_truth.csv"
OLD_GROUND_TRUTH = "robot.ground_truth.csv"  # the services' name for it until the rename
LINKS = "links.csv"
LINK_DROPS = "links.dropped.csv"
INCARNATIONS = "incarnations"
SOAK_REPORT = "soak.json"
SWEEP_RESULTS = "results.csv"
SWEEP_META = "sweep.json"
MAP_TABLE = "map.csv"  # `wiremote map`: one row per cell and cut, beside the sweep's results.csv
MAP_FIGURE = "map.png"  # its heatmap; map-<n>-<axis value>.png per value of a third axis

# The true state at a robot tick, common to both modes.
POSE_COLUMNS = (
    "x_mm",
    "y_mm",
    "theta_rad",
    "cmd_left_mm_s",  # commanded wheel speeds v'
    "cmd_right_mm_s",
    "left_mm_s",  # actual wheel speeds v (with slip)
    "right_mm_s",
)
# Simulated: virtual time in seconds, last.
SIM_TRUTH_COLUMNS = (*POSE_COLUMNS, "t_s")
# Real time: the host's monotonic clock, the robot's clock, and the tick's lateness (−1: no tick).
REALTIME_TRUTH_COLUMNS = ("t_ns", "local_ns", *POSE_COLUMNS, "lateness_ns")

# Simulated datagrams: one row each; released_ns −1 if the link dropped it.
LINKS_COLUMNS = ("link", "kind", "sent_ns", "released_ns")
# Simulated drops by reason (loss, limit, corrupt, …), one row per link and reason.
LINK_DROPS_COLUMNS = ("link", "reason", "count")

# Real-time datagrams, in the logging node's clock: t_ns when sent or received, sent_ns the
# sender's timestamp carried in the message.
TX_COLUMNS = ("t_ns", "peer", "stream", "seq", "sent_ns", "bytes")
RX_COLUMNS = ("t_ns", "sender", "stream", "seq", "sent_ns", "bytes")
TX, RX = "tx", "rx"


def node_file(node: str, table: str) -> str:
    """The file of one node's table: `robot.Tick.csv`, `controller.tx.csv`, …"""
    return f"{node}.{table}.csv"


def stats_file(node: str) -> str:
    """What a service writes last when it stops: its codec and send counters."""
    return f"{node}.stats.json"
