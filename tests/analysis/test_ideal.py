"""The ideal run's cache: one simulation per key, the same figure from memory, disk or afresh."""

import json

import pytest

from wiremote.analysis import ideal
from wiremote.config.resolution import resolve


@pytest.fixture
def fresh(tmp_path, monkeypatch):
    monkeypatch.setenv("WIREMOTE_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(ideal, "_memory", {})
    return tmp_path


def test_the_ideal_run_takes_only_path_robot_gains_camera_rate_and_duration():
    a = resolve(overrides=["links.controller_robot=delay 50ms 40ms", "placement.architecture=3"], seed=5)
    b = resolve(overrides=["slip.world_sd_mm_s=[0, 0]", "sender.strategy=optimal"], seed=9)
    assert ideal.ideal_config(a).as_dict() == ideal.ideal_config(b).as_dict()
    c = ideal.ideal_config(resolve(overrides=["control.lookahead_mm=20"]))
    assert c.as_dict() != ideal.ideal_config(a).as_dict()
    assert c["slip.world_mean_mm_s"] == [0.0, 0.0] and c["camera.position_noise_mm"] == 0.0
    assert c["links.camera_controller"] == "delay 0ms" and c["control.lookahead_mm"] == 20.0


def test_the_cache_never_changes_the_figure(fresh, monkeypatch):
    config = resolve(seed=3, duration_s=6.0, overrides=["warmup_s=1"])
    first = ideal.ideal_distance_mm(config)
    files = list(fresh.glob("*.json"))
    assert len(files) == 1 and json.loads(files[0].read_text()) == {"distance_mm": first}
    simulated = []
    monkeypatch.setattr(ideal, "_simulate", lambda c: simulated.append(c) or 0.0)
    assert ideal.ideal_distance_mm(config) == first  # from memory
    monkeypatch.setattr(ideal, "_memory", {})
    assert ideal.ideal_distance_mm(config) == first  # from disk
    assert not simulated
    files[0].write_text("{torn")  # an unreadable file is simulated again
    monkeypatch.setattr(ideal, "_memory", {})
    monkeypatch.undo()
    monkeypatch.setenv("WIREMOTE_CACHE_DIR", str(fresh))
    monkeypatch.setattr(ideal, "_memory", {})
    assert ideal.ideal_distance_mm(config) == first
    monkeypatch.setenv("WIREMOTE_CACHE_DIR", "off")
    monkeypatch.setattr(ideal, "_memory", {})
    assert ideal.cache_dir() is None and ideal.ideal_distance_mm(config) == first
    assert first == pytest.approx(5 * 271.0, rel=0.02)  # 5 s at α after warm-up
