"""One reader, one summary builder: `wiremote report DIR --recompute --json`, from the CSVs alone,
equals the run's own result.json field by field — for a simulated and for a real-time run."""

import json

import pytest

from wiremote.cli.main import main
from wiremote.runs import layout

# Loss and a short queue, so that the wireless link drops datagrams for more than one reason.
LOSSY = "links.controller_robot=delay 10ms 5ms loss 3% rate 64kbit limit 2 order fifo"


def _recomputed(directory, capsys) -> dict:
    capsys.readouterr()
    assert main(["report", str(directory), "--recompute", "--no-plots", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)["runs"][str(directory)]
    assert summary.pop("summary_source") == "recomputed"
    return summary


def test_a_simulated_run_recomputed_from_its_directory_equals_its_result(tmp_path, capsys):
    out = tmp_path / "sim"
    assert (
        main(["sim", "--duration", "5", "--set", "warmup_s=1", "--set", LOSSY, "--out", str(out), "--json"])
        == 0
    )
    printed = json.loads(capsys.readouterr().out)
    saved = json.loads((out / layout.RESULT).read_text())
    assert saved == printed
    dropped = saved["links"]["controller_robot"]["dropped"]
    assert set(dropped) == {"loss", "limit"} and all(dropped.values())
    assert saved["wall_s"] > 0
    assert _recomputed(out, capsys) == saved


@pytest.mark.realtime
def test_a_realtime_run_recomputed_from_its_directory_equals_its_result(tmp_path, capsys):
    out = tmp_path / "rt"
    assert main(["run", "--duration", "4", "--out", str(out), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    saved = json.loads((out / layout.RESULT).read_text())
    assert saved == printed
    assert saved["mode"] == "realtime" and saved["wall_s"] > 4.0
    assert saved["robot"]["ticks"] > 300 and saved["robot"]["tick_lateness_ms"]["p99"] is not None
    assert saved["sender"]["mean_delay_ms"] is not None  # the controller's clock-synchronised estimate
    assert (out / layout.GROUND_TRUTH).exists() and not (out / layout.OLD_GROUND_TRUTH).exists()
    assert _recomputed(out, capsys) == saved
