import math

import numpy as np
import pytest

from wiremote.model.kinematics import Pose
from wiremote.model.trajectory import TargetSelector, circle, figure_eight, line, polyline, waypoints_from_csv

PATHS = {
    "line": line(500.0),
    "circle": circle(300.0),
    "figure8": figure_eight(300.0),
    "square": polyline([[0, 0], [400, 0], [400, 400], [0, 400]], closed=True),
}


@pytest.mark.parametrize("name", PATHS)
def test_cross_track_equals_brute_force(name):
    path = PATHS[name]
    rng = np.random.default_rng(5)
    lo, hi = path.points_mm.min(axis=0) - 150, path.points_mm.max(axis=0) + 150
    points = rng.uniform(lo, hi, size=(3000, 2))
    assert np.allclose(path.cross_track_mm(points), path.cross_track_brute_mm(points), atol=1e-9)


def test_cross_track_of_a_circle_is_the_radial_error():
    points = np.array([[0.0, 300.0], [0.0, -10.0], [250.0, 300.0]])
    assert np.allclose(circle(300.0).cross_track_mm(points), [300.0, 10.0, 50.0], atol=0.01)


def test_target_progress_stays_on_the_branch_through_the_crossing():
    path = PATHS["figure8"]
    selector = TargetSelector(path, 40.0)
    s = 0.0
    for _ in range(400):  # walk the path exactly, 5 mm at a time
        s += 5.0
        x, y = path.point_at(s)
        selector.target_for(Pose(x, y, 0.0))
        assert selector.progress_mm == pytest.approx(s, abs=1.5)


def test_open_path_finishes():
    path = PATHS["line"]
    selector = TargetSelector(path, 40.0)
    for x in range(0, 520, 5):
        target = selector.target_for(Pose(float(x), 0.0, 0.0))
    assert selector.finished() and target == pytest.approx((500.0, 0.0))


def test_waypoints_from_csv_with_header(tmp_path):
    f = tmp_path / "w.csv"
    f.write_text("x_mm,y_mm\n0,0\n100,0\n100,50\n")
    assert waypoints_from_csv(f).tolist() == [[0, 0], [100, 0], [100, 50]]
    bad = tmp_path / "bad.csv"
    bad.write_text("x_mm,y_mm\n0,0\n1,oops\n")
    with pytest.raises(ValueError, match="bad.csv:3"):
        waypoints_from_csv(bad)


def test_start_pose_is_tangent():
    assert PATHS["circle"].start_pose().theta_rad == pytest.approx(0.0, abs=0.01)
    assert PATHS["figure8"].start_pose().theta_rad == pytest.approx(math.pi / 4, abs=0.01)
