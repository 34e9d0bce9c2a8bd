"""`wiremote sweep`: a row per run equal to its `sim --json`, resumption, a Dask cluster, bad input."""

import csv
import json

import pytest

from wiremote.analysis import sweep
from wiremote.analysis.sweep import flatten_summary, parse_grid, run_seed, run_sweep
from wiremote.cli.main import main

DURATION_S = 4.0
BASE = ["warmup_s=1"]
GRIDS = [("placement.architecture", ["controller", "robot"])]


def read_table(out):
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def sim_json(capsys, row) -> dict:
    argv = ["sim", "--json", "--seed", row["seed"], "--duration", str(DURATION_S)]
    for item in BASE + [f"placement.architecture={row['grid.placement.architecture']}"]:
        argv += ["--set", item]
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def comparable(rows):
    return sorted(({k: v for k, v in r.items() if k != "wall_s"} for r in rows), key=lambda r: r["seed"])


def test_a_row_per_run_equal_to_each_runs_sim_json(tmp_path, capsys):
    outcome = run_sweep(GRIDS, 2, tmp_path, overrides=BASE, duration_s=DURATION_S, jobs=2, progress=False)
    assert (outcome.executed, outcome.skipped) == (4, 0)
    rows = read_table(tmp_path)
    assert len(rows) == 4
    assert len({r["seed"] for r in rows}) == 4
    for row in rows:
        expected = flatten_summary(sim_json(capsys, row))
        assert int(row["seed"]) == expected.pop("seed")
        for key, value in expected.items():
            if key == "wall_s":
                continue
            text = row[key]
            if value is None:
                assert text == "", key
            elif isinstance(value, bool):
                assert text == ("true" if value else "false"), key  # as JSON writes it
            elif not isinstance(value, (int, float)):
                assert text == str(value), key
            else:
                assert float(text) == value, key  # exact: floats are written with repr
    cells = {c["grid"]["placement.architecture"]: c for c in outcome.cells}
    assert cells["robot"]["n"] == 2
    m = cells["robot"]["metrics"]["deviation_mm.rms"]
    assert m["ci95"][0] < m["mean"] < m["ci95"][1]


def test_rerun_skips_finished_runs_and_extends(tmp_path):
    first = run_sweep(GRIDS, 1, tmp_path, overrides=BASE, duration_s=DURATION_S, jobs=1, progress=False)
    assert (first.executed, first.skipped) == (2, 0)
    seeds_before = {r["grid.placement.architecture"]: r["seed"] for r in read_table(tmp_path)}
    executed = []
    second = run_sweep(
        GRIDS,
        2,
        tmp_path,
        overrides=BASE,
        duration_s=DURATION_S,
        jobs=1,
        progress=False,
        on_row=executed.append,
    )
    assert (second.executed, second.skipped) == (2, 2)
    assert {r["repeat"] for r in executed} == {"1"}
    rows = read_table(tmp_path)
    assert len(rows) == 4
    # The first runs kept their rows (and their seeds: a seed depends on its cell and repeat only).
    assert {r["grid.placement.architecture"]: r["seed"] for r in rows if r["repeat"] == "0"} == seeds_before
    third = run_sweep(GRIDS, 2, tmp_path, overrides=BASE, duration_s=DURATION_S, jobs=1, progress=False)
    assert (third.executed, third.skipped) == (0, 4)
    # A torn last line (a killed writer) is dropped and that run is simply run again.
    with open(tmp_path / "results.csv", "a") as f:
        f.write("1,12345,contr")
    fourth = run_sweep(GRIDS, 2, tmp_path, overrides=BASE, duration_s=DURATION_S, jobs=1, progress=False)
    assert (fourth.executed, fourth.skipped) == (0, 4)
    assert len(read_table(tmp_path)) == 4
    with pytest.raises(sweep.SweepError, match="different base configuration"):
        run_sweep(GRIDS, 2, tmp_path, overrides=BASE, duration_s=DURATION_S + 1, progress=False)


def test_dask_local_cluster_gives_the_same_table(tmp_path):
    distributed = pytest.importorskip(
        "distributed", reason="dask[distributed] not installed (wiremote[cluster])"
    )
    local = run_sweep(
        GRIDS, 1, tmp_path / "local", overrides=BASE, duration_s=DURATION_S, jobs=1, progress=False
    )
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, dashboard_address=None) as cluster:
        remote = run_sweep(
            GRIDS,
            1,
            tmp_path / "dask",
            overrides=BASE,
            duration_s=DURATION_S,
            scheduler=cluster.scheduler_address,
            progress=False,
        )
    assert remote.executed == local.executed == 2
    assert comparable(read_table(tmp_path / "dask")) == comparable(read_table(tmp_path / "local"))


def test_grid_values_parse_like_set_values_and_toml_lists():
    assert parse_grid("placement.architecture=controller,robot,2") == (
        "placement.architecture",
        ["controller", "robot", 2],
    )
    assert parse_grid('links.controller_robot=["delay 5ms", "delay 50ms 40ms"]') == (
        "links.controller_robot",
        ["delay 5ms", "delay 50ms 40ms"],
    )
    assert parse_grid("slip.world_sd_mm_s=[1, 2],[3, 4]") == ("slip.world_sd_mm_s", [[1, 2], [3, 4]])
    assert parse_grid("controller.applied_feedback=true,false")[1] == [True, False]


def test_seeds_depend_on_cell_and_repeat_only():
    a = {"placement.architecture": "robot"}
    assert run_seed(1, a, 0) == run_seed(1, dict(a), 0)
    assert run_seed(1, a, 0) != run_seed(1, a, 1) != run_seed(2, a, 1)
    assert run_seed(1, a, 0) != run_seed(1, {"placement.architecture": "controller"}, 0)
    assert run_seed(1, a, 3, paired=True) == run_seed(
        1, {"placement.architecture": "controller"}, 3, paired=True
    )


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--grid", "placement.architecture"], "expected KEY=V1,V2"),
        (["--grid", "placement.architecture=controller,nowhere"], "placement.architecture"),
        (["--grid", "no.such.key=1,2"], "unknown key"),
        (["--grid", "seed=1,2"], "seeds come from"),
        (["--grid", "warmup_s=1,1"], "repeated"),
    ],
)
def test_bad_grid_is_one_line_and_status_2(tmp_path, capsys, argv, message):
    assert main(["sweep", *argv, "--repeats", "1", "--duration", "5", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "results.csv").exists()


def test_a_cell_whose_progress_is_below_nine_tenths_of_the_ideal_is_flagged():
    from wiremote.analysis.sweep import FLAG_LEGEND, cell_summaries, format_cells

    grids = [("placement.architecture", ["controller", "robot"])]
    rows = [
        {"grid.placement.architecture": a, "deviation_mm.rms": "3.0", "progress.ratio": r}
        for a, r in [("controller", "0.5"), ("controller", "0.7"), ("robot", "0.99"), ("robot", "0.97")]
    ]
    cells = cell_summaries(rows, grids, ["deviation_mm.rms", "progress.ratio"])
    assert [c["flagged"] for c in cells] == [True, False]
    assert cells[0]["progress_ratio"] == pytest.approx(0.6)
    lines = format_cells(cells).splitlines()
    assert lines[1].startswith("controller") and lines[1].endswith("!")
    assert lines[2].startswith("robot") and not lines[2].endswith("!")
    assert lines[-1] == FLAG_LEGEND
    unflagged = format_cells(cell_summaries(rows[2:], grids, ["deviation_mm.rms"]))
    assert "!" not in unflagged
