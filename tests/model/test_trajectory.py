import math

import numpy as np
import pytest

from wiremote.config import build
from wiremote.config.resolution import resolve
from wiremote.model.kinematics import Pose
from wiremote.model.trajectory import (
    SAMPLE_SPACING_MM,
    TargetSelector,
    circle,
    figure_eight,
    line,
    locate_on_path,
    polyline,
    refind_progress,
    select_target,
    waypoints_from_csv,
)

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


def test_waypoints_from_csv_with_header():
    assert waypoints_from_csv("x_mm,y_mm\n0,0\n100,0\n100,50\n", "w.csv").tolist() == [
        [0, 0],
        [100, 0],
        [100, 50],
    ]
    with pytest.raises(ValueError, match="bad.csv:3"):
        waypoints_from_csv("x_mm,y_mm\n0,0\n1,oops\n", "bad.csv")


def test_a_csv_path_is_read_by_the_builder(tmp_path):
    f = tmp_path / "lap.csv"
    f.write_text("x_mm,y_mm\n0,0\n100,0\n100,50\n")
    path = build.path(resolve(overrides=["trajectory.kind=csv", f"trajectory.file={f}"]))
    assert path.name == "lap" and path.length_mm == pytest.approx(150.0)


def test_start_pose_is_tangent():
    assert PATHS["circle"].start_pose().theta_rad == pytest.approx(0.0, abs=0.01)
    assert PATHS["figure8"].start_pose().theta_rad == pytest.approx(math.pi / 4, abs=0.01)


def _normal_at(path, s_mm: float) -> tuple[float, float]:
    """The unit left normal of the path at arc length s_mm."""
    (x0, y0), (x1, y1) = path.point_at(s_mm - 0.5), path.point_at(s_mm + 0.5)
    h = math.hypot(x1 - x0, y1 - y0)
    return -(y1 - y0) / h, (x1 - x0) / h


@pytest.mark.parametrize("name", ["circle", "figure8", "square"])
def test_monotonic_track_equals_brute_force_on_a_smooth_run(name):
    """Away from the figure-eight's crossing, the monotonic projection is the nearest point of the
    whole path: the window only decides which branch, never the distance."""
    path = PATHS[name]
    rng = np.random.default_rng(3)
    s_true = np.arange(0.0, 2.3 * path.length_mm, 2.7)  # 270 mm/s at 10 ms ticks, over two laps
    if name == "figure8":  # leave out 60 mm either side of the two passes of the crossing
        phase = np.mod(s_true, path.length_mm / 2)
        s_true = s_true[(phase > 60) & (phase < path.length_mm / 2 - 60)]
    offset = 4.0 * np.sin(s_true / 97.0) + rng.normal(0, 0.5, len(s_true))
    xy = []
    for s, off in zip(s_true.tolist(), offset.tolist(), strict=True):
        (x, y), (nx, ny) = path.point_at(s), _normal_at(path, s)
        xy.append((x + off * nx, y + off * ny))
    xy = np.array(xy)
    windows = np.full(len(xy), 16.0)
    if name == "figure8":
        windows[np.flatnonzero(np.diff(s_true) > 10) + 1] = 200.0  # the gaps left out above
    s_mm, d_mm = path.track(xy, windows)
    assert np.allclose(d_mm, path.cross_track_brute_mm(xy), rtol=0, atol=1e-9)
    if name != "figure8":
        assert np.allclose(s_mm, s_true, atol=8.0)  # unwrapped over laps; a corner moves it by the offset


def test_a_pose_near_the_figure_eight_crossing_is_measured_against_its_own_lobe():
    """Walking one branch through the crossing 8 mm to its left: the other branch, at right
    angles, comes closer than 8 mm, but the monotonic projection stays on its own branch."""
    path = PATHS["figure8"]
    walk = np.arange(path.length_mm / 2 - 100.0, path.length_mm / 2 + 100.0, 2.0)  # through (0, 0)
    xy = []
    for s in walk.tolist():
        (x, y), (nx, ny) = path.point_at(s), _normal_at(path, s)
        xy.append((x + 8.0 * nx, y + 8.0 * ny))
    xy = np.array(xy)
    s_mm, d_mm = path.track(xy, 16.0)
    assert np.allclose(d_mm, 8.0, atol=0.2)
    assert np.allclose(s_mm, walk, atol=0.5)
    brute = path.cross_track_brute_mm(xy)
    assert brute.min() < 1.0  # the nearest point of the whole path: the other lobe
    # A pose right at the crossing, after one on its own branch 100 mm before it (a 200 mm window).
    _, d_two = path.track(xy[[0, 50]], [0.0, 200.0])
    assert d_two[1] == pytest.approx(8.0, abs=0.2) and brute[50] < 1.0


def test_monotonic_track_on_an_open_path_and_standing_still():
    path = PATHS["line"]
    xy = np.column_stack([np.linspace(0, 500, 101), np.full(101, 3.0)])
    s_mm, d_mm = path.track(xy, 16.0)
    assert np.allclose(s_mm, xy[:, 0]) and np.allclose(d_mm, 3.0)
    still = np.tile([[200.0, -2.0]], (50, 1))
    s_still, d_still = path.track(still, 16.0)
    assert np.all(s_still == 200.0) and np.allclose(d_still, 2.0)


def test_monotonic_track_follows_a_jump_outside_its_window_only_locally():
    """A pose far from the previous along-path position is searched near it, not globally."""
    path = PATHS["circle"]
    quarter = path.length_mm / 4
    xy = np.array([path.point_at(0.0), path.point_at(quarter)])
    s_mm, d_mm = path.track(xy, [0.0, 16.0])
    assert 16.0 <= s_mm[1] <= 16.0 + 2 * SAMPLE_SPACING_MM  # the window's edge nearest the pose
    assert d_mm[1] > 100.0


def _scan_in_order(path, xy, window_mm):
    """The monotonic projection's choice of vertex, written as its definition: point by point,
    the whole path's nearest vertex if within the window of the previous choice, else the
    window's nearest (ReferencePath.track must choose exactly these, however it searches)."""
    closed, length = path.closed, path.length_mm
    vertices = len(path.points_mm) - 1 if closed else len(path.points_mm)
    pts, s_v = path.points_mm[:vertices], path.s_mm[:vertices]
    chosen, s_prev = [], 0.0
    for i, p in enumerate(xy):
        k = int(((pts - p) ** 2).sum(axis=1).argmin())
        lap = round((s_prev - s_v[k]) / length) if closed and i else 0
        s_k = float(s_v[k]) + lap * length
        if i and abs(s_k - s_prev) > window_mm[i]:
            k, lap, s_k = path._nearest_in_window(p, s_prev, window_mm[i], s_v, vertices)
        chosen.append(k + lap * vertices)
        s_prev = s_k
    return np.asarray(chosen)


@pytest.mark.parametrize(
    "path",
    [
        figure_eight(300.0),
        circle(60.0),
        line(500.0),
        polyline([[0, 0], [400, 0], [400, 400], [0, 400]], closed=True),
        polyline([[0, 0], [300, 0], [300, 300], [0, 0]]),
        polyline([[0, 0], [6, 0], [6, 6]], closed=True),
    ],
    ids=lambda p: f"{p.name}-{len(p.points_mm)}",
)
@pytest.mark.parametrize("noise_mm", [1.0, 30.0])
def test_monotonic_track_chooses_the_scan_in_orders_vertices(path, noise_mm):
    # A noisy walk along the path, at times standing still, thrown off or with a gap in time.
    rng = np.random.default_rng(7)
    n = 1500
    s = np.cumsum(rng.uniform(0.0, 4.0, n) * (rng.uniform(size=n) > 0.05))
    xy = np.array([path.point_at(v) for v in s]) + rng.normal(0.0, noise_mm, (n, 2))
    dt_s = np.where(rng.uniform(size=n) < 0.01, rng.uniform(0.1, 3.0, n), 0.01)
    for window in (542.0 * dt_s + 10.0, np.full(n, 5.0), np.full(n, 0.3)):
        vertices = len(path.points_mm) - 1 if path.closed else len(path.points_mm)
        chosen = path._monotonic_vertices(xy, window, vertices)
        assert np.array_equal(chosen, _scan_in_order(path, xy, window))


# --- re-finding the progress (a node restarted mid-run) -------------------------------------------

FIGURE8 = PATHS["figure8"]
CROSSING_MM = FIGURE8.length_mm / 2  # the figure-eight's second pass through the origin


def tangent_rad(path, s_mm: float) -> float:
    """The path's direction of travel at arc length s_mm."""
    (x0, y0), (x1, y1) = path.point_at(s_mm - 1.0), path.point_at(s_mm + 1.0)
    return math.atan2(y1 - y0, x1 - x0)


def along_gap_mm(path, a_mm: float, b_mm: float) -> float:
    """|a − b| along the path, the shorter way round a closed one."""
    gap = abs(a_mm - b_mm)
    return min(gap % path.length_mm, path.length_mm - gap % path.length_mm) if path.closed else gap


@pytest.mark.parametrize("name", PATHS)
@pytest.mark.parametrize("fraction", [0.03, 0.15, 0.3, 0.45, 0.55, 0.7, 0.85, 0.97])
def test_a_pose_on_the_path_is_found_where_it_is(name, fraction):
    """On the path, heading along it: its own arc length, wherever it is (both of the figure-eight's
    lobes: the right one is its first half, the left one its second)."""
    path = PATHS[name]
    s = fraction * path.length_mm
    x, y = path.point_at(s)
    assert locate_on_path(path, Pose(x, y, tangent_rad(path, s))) == pytest.approx(s, abs=0.5)


@pytest.mark.parametrize(
    ("heading_deg", "expected_mm"),
    [
        (45.0, 0.0),
        (135.0, CROSSING_MM),
        (30.0, 0.0),
        (150.0, CROSSING_MM),
        (-50.0, 0.0),
        (-130.0, CROSSING_MM),
    ],
)
def test_at_the_crossing_the_branch_along_the_heading_wins(heading_deg, expected_mm):
    """Both branches pass through the origin (the first at 45°, the second at 135°): the heading
    picks one, the branch closest to it (also for a heading nearer the reverse of either)."""
    s = locate_on_path(FIGURE8, Pose(0.0, 0.0, math.radians(heading_deg)))
    assert along_gap_mm(FIGURE8, s, expected_mm) < 0.5
    assert 0.0 <= s < FIGURE8.length_mm


@pytest.mark.parametrize("heading_deg", [45.0, 135.0])
@pytest.mark.parametrize("offset", [(0.0, 12.0), (0.0, -12.0), (-12.0, 0.0), (12.0, 0.0), (5.0, 5.0)])
def test_off_the_crossing_the_heading_still_picks_the_branch(heading_deg, offset):
    """A few mm from the origin (noise, a tracking error) both branches are near; the heading's
    branch is taken, at its nearest point."""
    pose = Pose(*offset, math.radians(heading_deg))
    s = locate_on_path(FIGURE8, pose)
    own = 0.0 if heading_deg == 45.0 else CROSSING_MM
    assert along_gap_mm(FIGURE8, s, own) < 20.0
    nearest_on_branch = min(
        math.dist(offset, FIGURE8.point_at(own + ds)) for ds in np.arange(-30.0, 30.0, 0.1)
    )
    assert math.dist(offset, FIGURE8.point_at(s)) == pytest.approx(nearest_on_branch, abs=0.05)


@pytest.mark.parametrize("heading_deg", [-90.0, 90.0, 0.0])
def test_off_the_path_the_nearest_branch_is_kept_whatever_the_heading(heading_deg):
    """50 mm outside the right lobe's far end (300, 0): the only branch near is that end, facing
    along it, across it or back: the control law turns the robot there."""
    s = locate_on_path(FIGURE8, Pose(350.0, 0.0, math.radians(heading_deg)))
    assert s == pytest.approx(FIGURE8.length_mm / 4, abs=0.5)
    assert FIGURE8.point_at(s) == pytest.approx((300.0, 0.0), abs=0.01)


def test_off_the_path_between_branches_the_heading_decides():
    """Inside the right lobe on its axis, (150.9, 0): its upper half (travelled eastwards) and its
    lower half (westwards) are equally near, mirror images; the robot's heading picks the half."""
    inside = (FIGURE8.point_at(200.0)[0], 0.0)
    quarter = FIGURE8.points_mm[FIGURE8.s_mm < FIGURE8.length_mm / 4]
    upper_s = float(FIGURE8.s_mm[np.hypot(*(quarter - inside).T).argmin()])  # 113 mm, 105 mm away
    lower_s = CROSSING_MM - upper_s
    east = locate_on_path(FIGURE8, Pose(*inside, 0.0))
    west = locate_on_path(FIGURE8, Pose(*inside, math.pi))
    assert east == pytest.approx(upper_s, abs=1.0)
    assert west == pytest.approx(lower_s, abs=1.0)


def test_an_open_path_is_located_within_its_ends():
    path = PATHS["line"]
    assert locate_on_path(path, Pose(-20.0, 5.0, 0.0)) == 0.0
    assert locate_on_path(path, Pose(520.0, -5.0, math.pi)) == path.length_mm
    assert locate_on_path(path, Pose(250.0, 40.0, math.pi)) == pytest.approx(250.0)


@pytest.mark.parametrize("name", PATHS)
@pytest.mark.parametrize("noise", [(0.0, 0.0, 0.0), (1.5, -2.0, 0.02), (-3.0, 2.5, -0.03)])
def test_at_the_paths_start_the_progress_stays_zero(name, noise):
    """A run's start: the robot at the start pose (the camera's noise on it, even just behind the
    start of a closed path) keeps progress 0, so the first target is the one selected before."""
    path = PATHS[name]
    x0, y0, theta0 = path.start_pose()
    pose = Pose(x0 + noise[0], y0 + noise[1], theta0 + noise[2])
    assert refind_progress(path, pose, 0.0, 60.0) == 0.0
    fresh = TargetSelector(path, 40.0)
    assert fresh.target_for(pose) == select_target(path, pose, 0.0, 40.0, 60.0)[1]


def test_refinding_keeps_a_progress_that_is_the_robots_and_replaces_one_that_is_not():
    s_robot = 700.0
    pose = Pose(*FIGURE8.point_at(s_robot), tangent_rad(FIGURE8, s_robot))
    assert refind_progress(FIGURE8, pose, 680.0, 60.0) == 680.0  # within the walk: as it was
    two_laps_on = 680.0 + 2 * FIGURE8.length_mm
    assert refind_progress(FIGURE8, pose, two_laps_on, 60.0) == two_laps_on  # laps kept
    assert refind_progress(FIGURE8, pose, 0.0, 60.0) == pytest.approx(s_robot, abs=0.5)
    assert refind_progress(FIGURE8, pose, 1500.0, 60.0) == pytest.approx(s_robot, abs=0.5)


def test_a_fresh_selector_starts_from_the_robot_and_follows_it_through_the_crossing():
    """A node started with the robot on the second branch 100 mm before the crossing: the
    progress is found there (not at the path's start, 914 mm away along it) and follows the robot
    through the crossing on its own branch."""
    selector = TargetSelector(FIGURE8, 40.0)
    s = CROSSING_MM - 100.0
    for _ in range(60):
        pose = Pose(*FIGURE8.point_at(s), tangent_rad(FIGURE8, s))
        target = selector.target_for(pose)
        assert selector.progress_mm == pytest.approx(s, abs=1.0)
        assert target == pytest.approx(FIGURE8.point_at(s + 40.0), abs=1.0)
        s += 5.0


def test_a_progress_taken_from_the_peer_is_not_refound_and_forget_refinds():
    selector = TargetSelector(FIGURE8, 40.0)
    pose = Pose(*FIGURE8.point_at(700.0), tangent_rad(FIGURE8, 700.0))
    selector.take_progress(0.0)  # cut 3: the controller's progress, whatever the pose
    assert selector.start_for(pose) == 0.0
    selector.forget()
    assert selector.start_for(pose) == pytest.approx(700.0, abs=0.5)
    assert selector.located
