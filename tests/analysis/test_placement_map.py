"""The placement map's verdict per cell: winner, runner-up, margin, tie and flag, on hand-made cells."""

import pytest

from wiremote.analysis.placement_map import (
    CutStats,
    Verdict,
    cell_label,
    figure_name,
    parse_axis,
    parse_cuts,
    parse_times_ms,
    profile_of,
    verdict,
)
from wiremote.analysis.sweep import SweepError


def cut(k, rms, half=0.5, progress=1.0):
    """A cut with mean deviation rms `rms` ± `half` (mm) and mean progress ratio `progress`."""
    return CutStats(k, 4, rms, (rms - half, rms + half), progress, (progress - 0.01, progress + 0.01))


def test_the_lowest_deviation_wins_by_its_margin_over_the_runner_up():
    v = verdict([cut(5, 7.0), cut(0, 5.0), cut(2, 6.25)])
    assert v == Verdict(0, 2, 1.25, False, False, (0, 2, 5))
    assert cell_label(v) == "0\n+1.2"


def test_overlapping_intervals_are_a_tie():
    v = verdict([cut(0, 5.0, half=0.6), cut(5, 6.0, half=0.5)])
    assert (v.winner, v.runner_up, v.margin_mm, v.tie) == (0, 5, 1.0, True)
    assert cell_label(v, " ") == "0 tie"
    # touching intervals overlap too; one just apart does not
    assert verdict([cut(0, 5.0), cut(5, 6.0)]).tie
    assert not verdict([cut(0, 5.0), cut(5, 6.0, half=0.49)]).tie


def test_identical_cuts_tie_and_the_lower_cut_is_named():
    v = verdict([cut(4, 5.0), cut(3, 5.0)])
    assert (v.winner, v.runner_up, v.margin_mm, v.tie) == (3, 4, 0.0, True)


def test_without_intervals_the_cuts_cannot_be_told_apart():
    v = verdict([CutStats(0, 1, 5.0), CutStats(5, 1, 9.0)])
    assert v.tie


def test_a_cut_that_stalls_cannot_win_however_low_its_deviation():
    v = verdict([cut(3, 1.0, progress=0.5), cut(0, 5.0), cut(5, 7.0)])
    assert v == Verdict(0, 5, 2.0, False, False, (0, 5, 3))


def test_the_only_cut_that_keeps_up_wins_without_a_runner_up():
    v = verdict([cut(3, 1.0, progress=0.89), cut(0, 5.0, progress=0.9)])
    assert v == Verdict(0, None, None, False, False, (0, 3))
    assert cell_label(v) == "0\nonly"


def test_where_no_cut_keeps_up_the_lowest_deviation_is_shown_flagged():
    v = verdict([cut(3, 9.0, progress=0.2), cut(4, 8.0, progress=0.5)])
    assert v == Verdict(4, 3, 1.0, True, True, (4, 3))
    assert cell_label(v, " ") == "4 !"


def test_a_cell_without_runs_has_no_verdict():
    assert verdict([CutStats(0, 0, None)]) == Verdict(None, None, None, False, False)


def test_grid_values_and_names():
    assert parse_times_ms("--means", "5, 10,80") == (5.0, 10.0, 80.0)
    assert parse_cuts("0,5") == (0, 5)
    assert profile_of("delay {mean_ms}ms {jitter_ms}ms order fifo", 5.0, 0.5) == "delay 5ms 0.5ms order fifo"
    assert parse_axis("trajectory.kind=figure8,polyline") == ("trajectory.kind", ["figure8", "polyline"])
    assert figure_name(0, None, None) == "map.png"
    assert figure_name(1, "slip.world_sd_mm_s", "[0,0]") == "map-2-slip.world_sd_mm_s=_0_0_.png"


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: parse_times_ms("--means", "5,nan"), "--means"),
        (lambda: parse_times_ms("--means", "-5"), "--means"),
        (lambda: parse_times_ms("--jitters", "1e9"), "--jitters"),
        (lambda: parse_times_ms("--jitters", "10,10"), "repeated"),
        (lambda: parse_times_ms("--means", ""), "--means"),
        (lambda: parse_cuts("0,6"), "--cuts"),
        (lambda: parse_cuts("5"), "two distinct"),
        (lambda: parse_cuts("5,5"), "two distinct"),
        (lambda: parse_axis("placement.architecture=0,5"), "--cuts"),
        (lambda: parse_axis("links.controller_robot=x"), "--means"),
    ],
)
def test_bad_values_are_one_line_errors(call, message):
    with pytest.raises(SweepError, match=message):
        call()
