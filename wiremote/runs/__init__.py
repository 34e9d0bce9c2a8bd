"""Run directories: their one format (`layout`), the writer (whole-line CSV) and the one reader of
every mode (simulated, real-time, soak, collected).

The package re-exports each module's `__all__`, lazily (PEP 562): `layout` alone is a few names,
the reader loads the simulator. layout's names are file names and columns (`LINKS` is the links
file, not the topology's links) and read best qualified: `layout.LINKS`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from wiremote._reexport import lazy_reexports

if TYPE_CHECKING:
    from wiremote.runs.layout import (
        CONFIG,
        GROUND_TRUTH,
        INCARNATIONS,
        LINK_DROPS,
        LINK_DROPS_COLUMNS,
        LINKS,
        LINKS_COLUMNS,
        OLD_GROUND_TRUTH,
        POSE_COLUMNS,
        REALTIME_TRUTH_COLUMNS,
        RESULT,
        RUN_FACTS,
        RX_COLUMNS,
        SIM_TRUTH_COLUMNS,
        SOAK_REPORT,
        SWEEP_META,
        SWEEP_RESULTS,
        TX_COLUMNS,
        node_file,
        stats_file,
    )
    from wiremote.runs.reader import (
        IN_FLIGHT_NS,
        LinkSeries,
        RunData,
        RunDirectoryError,
        StreamEstimate,
        SweepData,
        Table,
        closed_loop_window,
        from_sim,
        is_sweep,
        read_run,
        read_sweep,
        read_table,
        to_true_ns,
    )
    from wiremote.runs.writer import (
        CsvLog,
        write_events,
        write_facts,
        write_result,
        write_sim_run,
    )

# Per module, the names the package re-exports (its `__all__`; a name two modules export,
# from the one that defines it). tests/test_docstrings.py checks this against `__all__`.
_EXPORTS: dict[str, tuple[str, ...]] = {
    "layout": (
        "CONFIG",
        "GROUND_TRUTH",
        "INCARNATIONS",
        "LINKS",
        "LINKS_COLUMNS",
        "LINK_DROPS",
        "LINK_DROPS_COLUMNS",
        "OLD_GROUND_TRUTH",
        "POSE_COLUMNS",
        "REALTIME_TRUTH_COLUMNS",
        "RESULT",
        "RUN_FACTS",
        "RX_COLUMNS",
        "SIM_TRUTH_COLUMNS",
        "SOAK_REPORT",
        "SWEEP_META",
        "SWEEP_RESULTS",
        "TX_COLUMNS",
        "node_file",
        "stats_file",
    ),
    "reader": (
        "IN_FLIGHT_NS",
        "LinkSeries",
        "RunData",
        "RunDirectoryError",
        "StreamEstimate",
        "SweepData",
        "Table",
        "closed_loop_window",
        "from_sim",
        "is_sweep",
        "read_run",
        "read_sweep",
        "read_table",
        "to_true_ns",
    ),
    "writer": (
        "CsvLog",
        "write_events",
        "write_facts",
        "write_result",
        "write_sim_run",
    ),
}

__all__ = [
    # layout
    "CONFIG",
    "GROUND_TRUTH",
    "INCARNATIONS",
    "LINKS",
    "LINKS_COLUMNS",
    "LINK_DROPS",
    "LINK_DROPS_COLUMNS",
    "OLD_GROUND_TRUTH",
    "POSE_COLUMNS",
    "REALTIME_TRUTH_COLUMNS",
    "RESULT",
    "RUN_FACTS",
    "RX_COLUMNS",
    "SIM_TRUTH_COLUMNS",
    "SOAK_REPORT",
    "SWEEP_META",
    "SWEEP_RESULTS",
    "TX_COLUMNS",
    "node_file",
    "stats_file",
    # reader
    "IN_FLIGHT_NS",
    "LinkSeries",
    "RunData",
    "RunDirectoryError",
    "StreamEstimate",
    "SweepData",
    "Table",
    "closed_loop_window",
    "from_sim",
    "is_sweep",
    "read_run",
    "read_sweep",
    "read_table",
    "to_true_ns",
    # writer
    "CsvLog",
    "write_events",
    "write_facts",
    "write_result",
    "write_sim_run",
]

__getattr__, __dir__ = lazy_reexports(__name__, _EXPORTS, globals())
