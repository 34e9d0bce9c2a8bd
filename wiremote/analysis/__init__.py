"""What a run means: the metrics, the one summary builder (`result.json`, `--json`), sweeps, tables
and figures.

The package re-exports each module's `__all__`, lazily (PEP 562): a user of one module (the soak
reads `metrics` and `summary`) should not load the report, figure and sweep code with it.
matplotlib is imported by the figure functions only, never at import.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from wiremote._reexport import lazy_reexports

if TYPE_CHECKING:
    from wiremote.analysis.figures import (
        DPI,
        deviation_figure,
        link_delay_figure,
        path_figure,
        sweep_figure,
        wheels_figure,
    )
    from wiremote.analysis.metrics import (
        REJECT_REASONS,
        STAGE_NAMES,
        age_summary,
        architecture_name,
        deviation_series,
        deviation_summary,
        link_summary,
        rejected_summary,
        robot_summary,
        sender_summary,
    )
    from wiremote.analysis.plots import (
        period_delay_figure,
    )
    from wiremote.analysis.report import (
        RUN_FIGURES,
        ReportError,
        RunData,
        SweepData,
        label_of,
        load,
        make_figures,
        sweep_cells,
        sweep_figures,
    )
    from wiremote.analysis.summary import (
        deviation_of,
        format_table,
        sim_summary,
        summarise,
    )
    from wiremote.analysis.sweep import (
        DEFAULT_METRICS,
        FIXED_COLUMNS,
        GRID_PREFIX,
        META,
        RESULTS,
        ResultsTable,
        RunSpec,
        SweepError,
        SweepOutcome,
        cell_summaries,
        cells,
        flatten_summary,
        format_cells,
        mean_ci95,
        parse_grid,
        plan,
        row_of,
        run_key,
        run_one,
        run_seed,
        run_sweep,
        value_text,
    )

# Per module, the names the package re-exports (its `__all__`; a name two modules export,
# from the one that defines it). tests/test_docstrings.py checks this against `__all__`.
_EXPORTS: dict[str, tuple[str, ...]] = {
    "figures": (
        "DPI",
        "deviation_figure",
        "link_delay_figure",
        "path_figure",
        "sweep_figure",
        "wheels_figure",
    ),
    "metrics": (
        "REJECT_REASONS",
        "STAGE_NAMES",
        "age_summary",
        "architecture_name",
        "deviation_series",
        "deviation_summary",
        "link_summary",
        "rejected_summary",
        "robot_summary",
        "sender_summary",
    ),
    "plots": ("period_delay_figure",),
    "report": (
        "RUN_FIGURES",
        "ReportError",
        "RunData",
        "SweepData",
        "label_of",
        "load",
        "make_figures",
        "sweep_cells",
        "sweep_figures",
    ),
    "summary": (
        "deviation_of",
        "format_table",
        "sim_summary",
        "summarise",
    ),
    "sweep": (
        "DEFAULT_METRICS",
        "FIXED_COLUMNS",
        "GRID_PREFIX",
        "META",
        "RESULTS",
        "ResultsTable",
        "RunSpec",
        "SweepError",
        "SweepOutcome",
        "cell_summaries",
        "cells",
        "flatten_summary",
        "format_cells",
        "mean_ci95",
        "parse_grid",
        "plan",
        "row_of",
        "run_key",
        "run_one",
        "run_seed",
        "run_sweep",
        "value_text",
    ),
}

__all__ = [
    # figures
    "DPI",
    "deviation_figure",
    "link_delay_figure",
    "path_figure",
    "sweep_figure",
    "wheels_figure",
    # metrics
    "REJECT_REASONS",
    "STAGE_NAMES",
    "age_summary",
    "architecture_name",
    "deviation_series",
    "deviation_summary",
    "link_summary",
    "rejected_summary",
    "robot_summary",
    "sender_summary",
    # plots
    "period_delay_figure",
    # report
    "RUN_FIGURES",
    "ReportError",
    "RunData",
    "SweepData",
    "label_of",
    "load",
    "make_figures",
    "sweep_cells",
    "sweep_figures",
    # summary
    "deviation_of",
    "format_table",
    "sim_summary",
    "summarise",
    # sweep
    "DEFAULT_METRICS",
    "FIXED_COLUMNS",
    "GRID_PREFIX",
    "META",
    "RESULTS",
    "ResultsTable",
    "RunSpec",
    "SweepError",
    "SweepOutcome",
    "cell_summaries",
    "cells",
    "flatten_summary",
    "format_cells",
    "mean_ci95",
    "parse_grid",
    "plan",
    "row_of",
    "run_key",
    "run_one",
    "run_seed",
    "run_sweep",
    "value_text",
]

__getattr__, __dir__ = lazy_reexports(__name__, _EXPORTS, globals())
