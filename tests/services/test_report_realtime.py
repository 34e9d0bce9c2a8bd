"""`wiremote report` on a real-time run directory: the same plots as for a simulated one."""

import json

import pytest

from tests.analysis.test_report import assert_png
from wiremote.analysis.report import RUN_FIGURES
from wiremote.cli.main import main

pytestmark = pytest.mark.realtime


def test_report_of_a_realtime_run(run_system, capsys):
    summary, system = run_system(["placement.architecture=robot"], duration_s=5.0, name="rt")
    (system.out / "result.json").write_text(json.dumps(summary))
    capsys.readouterr()
    assert main(["report", str(system.out), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert sorted(p.rsplit("/", 1)[1] for p in out["figures"]) == sorted(RUN_FIGURES)
    for name in RUN_FIGURES:
        assert_png(system.out / name)
    run = out["runs"][str(system.out)]
    assert run["mode"] == "realtime" and run["deviation_mm"]["rms"] == pytest.approx(
        summary["deviation_mm"]["rms"]
    )
    # Recomputed from the logs (a --set forces it), the deviation is the one `wiremote run` printed.
    assert main(["report", str(system.out), "--json", "--no-plots", "--set", "warmup_s=3.0"]) == 0
    recomputed = json.loads(capsys.readouterr().out)["runs"][str(system.out)]
    assert recomputed["summary_source"] != "result.json"
    assert recomputed["deviation_mm"]["rms"] == pytest.approx(summary["deviation_mm"]["rms"], rel=0.05)
