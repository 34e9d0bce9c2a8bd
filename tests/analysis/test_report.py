"""`wiremote report`: every plot it names is written (a real PNG), for run and sweep directories."""

import json

import pytest

from wiremote.analysis.report import RUN_FIGURES, load
from wiremote.cli.main import main

PNG = b"\x89PNG\r\n\x1a\n"


def assert_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG, path
    assert len(data) > 10_000, path  # axes, labels and lines, not an empty canvas


@pytest.fixture(scope="module")
def sim_dirs(tmp_path_factory):
    base = tmp_path_factory.mktemp("runs")
    dirs = []
    for arch in ("controller", "robot"):
        d = base / arch
        assert (
            main(
                ["sim", "--duration", "5", "--set", "warmup_s=1", "--set", f"placement.architecture={arch}"]
                + [
                    "--set",
                    "links.controller_robot=delay 10ms 5ms loss 2% order fifo",
                    "--out",
                    str(d),
                    "--json",
                ]
            )
            == 0
        )
        dirs.append(d)
    return dirs


def test_report_writes_every_run_plot(sim_dirs, capsys):
    capsys.readouterr()
    assert main(["report", str(sim_dirs[0]), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    figures = out["figures"]
    assert sorted(p.rsplit("/", 1)[1] for p in figures) == sorted(RUN_FIGURES)
    for name in RUN_FIGURES:
        assert_png(sim_dirs[0] / name)
    summary = out["runs"][str(sim_dirs[0])]
    assert summary["summary_source"] == "result.json"
    assert set(summary) >= {"deviation_mm", "links", "sender", "robot", "rejected"}


def test_several_runs_are_overlaid(sim_dirs, tmp_path, capsys):
    assert main(["report", *map(str, sim_dirs), "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "controller (cut 5)" in text and "robot (cut 0)" in text
    for name in ("overlay_path.png", "overlay_deviation.png"):
        assert_png(tmp_path / name)
        assert name in text


def test_metrics_recomputed_from_the_csvs_equal_result_json(sim_dirs):
    for d in sim_dirs:
        saved = json.loads((d / "result.json").read_text())
        (d / "result.json").rename(d / "result.saved")
        try:
            run = load(d)
        finally:
            (d / "result.saved").rename(d / "result.json")
        assert run.summary_source == "recomputed"
        got = run.summary
        assert got["deviation_mm"] == saved["deviation_mm"]
        assert got["robot"] == saved["robot"]
        assert got["rejected"] == saved["rejected"]
        for name, link in saved["links"].items():
            assert got["links"][name]["datagrams"] == link["datagrams"]
            assert got["links"][name]["loss"] == link["loss"]
            assert got["links"][name]["delay_ms"] == pytest.approx(link["delay_ms"], rel=1e-9)
        for key in ("messages", "mean_period_ms", "mean_delay_ms", "period_plus_delay_ms"):
            assert got["sender"][key] == pytest.approx(saved["sender"][key], rel=1e-9)


def test_report_of_a_sweep_plots_deviation_against_the_swept_value(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["sweep", "--grid", "placement.architecture=controller,robot", "--grid", "camera.fps=15,30"]
    assert main([*argv, "--repeats", "2", "--duration", "4", "--set", "warmup_s=1", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["report", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert len(result["figures"]) == 1
    assert_png(out / "deviation_mm_rms_vs_camera_fps.png")
    cells = result["runs"][str(out)]["cells"]
    assert len(cells) == 4 and all(c["n"] == 2 for c in cells)


def test_not_a_run_directory_is_one_line_and_status_2(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "not a run directory" in err and err.count("\n") == 1
