"""Reference paths, target selection (step 4) and the tracking metric (cross-track deviation and
progress along the path, projected monotonically).

Every path is a dense polyline with its arc length; shapes are sampled finely
enough (≤ 1 mm) that the polyline's error is far below what we measure.
"""

from __future__ import annotations

import bisect
import csv
import io
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path as FilePath

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from netem.traces import read_bounded_text
from wiremote.model.kinematics import Pose

__all__ = [
    "SAMPLE_SPACING_MM",
    "ReferencePath",
    "TargetSelector",
    "TrajectorySpec",
    "circle",
    "figure_eight",
    "line",
    "polyline",
    "waypoints_from_csv",
]

SAMPLE_SPACING_MM = 1.0
# A polyline's bounds: each waypoint within 100 m of the origin (the config's bound of a length),
# the whole path at most 2 km (sampled every millimetre: 2e6 points, 32 MB), its file at most 16 MiB.
MAX_WAYPOINT_MM = 100_000.0
MAX_PATH_LENGTH_MM = 2_000_000.0
MAX_WAYPOINT_FILE_BYTES = 16 << 20

# A closed curve's (x, y) coordinates (mm) at parameters t in [0, 2π).
Curve = Callable[[NDArray[np.float64]], tuple[NDArray[np.float64], NDArray[np.float64]]]


class ReferencePath:
    """A reference path: a polyline (mm) with its cumulative arc length, open or closed."""

    def __init__(self, points_mm: ArrayLike, closed: bool, name: str) -> None:
        points = np.asarray(points_mm, dtype=float)
        if points.ndim != 2 or points.shape[1] != 2 or len(points) < 2:
            raise ValueError("a path needs at least two (x, y) points")
        if closed and np.hypot(*(points[0] - points[-1])) > 1e-9:
            points = np.vstack([points, points[:1]])
        self.points_mm: NDArray[np.float64] = points
        self.closed = closed
        self.name = name
        steps = np.hypot(*np.diff(points, axis=0).T)
        self.s_mm: NDArray[np.float64] = np.concatenate([[0.0], np.cumsum(steps)])
        self.length_mm = float(self.s_mm[-1])
        # Plain lists for the per-tick scalar lookups: numpy scalars are slow one at a time.
        self._xs: list[float] = points[:, 0].tolist()
        self._ys: list[float] = points[:, 1].tolist()
        self._s: list[float] = self.s_mm.tolist()
        self._kdtree: cKDTree | None = None  # built on first use

    def start_pose(self) -> Pose:
        """The pose at the path's start, heading along its first segment."""
        (x0, y0), (x1, y1) = self.points_mm[0], self.points_mm[1]
        return Pose(float(x0), float(y0), math.atan2(y1 - y0, x1 - x0))

    def point_at(self, s_mm: float) -> tuple[float, float]:
        """The point (mm) at arc length s_mm: wrapped on a closed path, clamped on an open one."""
        if self.closed:
            s_mm %= self.length_mm
        else:
            s_mm = min(max(s_mm, 0.0), self.length_mm)
        i = self._index_at(s_mm)
        span = self._s[i + 1] - self._s[i]
        f = (s_mm - self._s[i]) / span if span > 0 else 0.0
        return (
            self._xs[i] + f * (self._xs[i + 1] - self._xs[i]),
            self._ys[i] + f * (self._ys[i + 1] - self._ys[i]),
        )

    def project_near(self, x_mm: float, y_mm: float, s_guess_mm: float, window_mm: float) -> float:
        """Arc length of the nearest point found by walking the path from a guess.

        A local walk (at most `window_mm` either way), rather than the global
        nearest point, keeps progress along a path that crosses itself (the
        figure-eight) on the branch it is on; it is also cheap per tick.
        """
        xs, ys, s = self._xs, self._ys, self._s
        closed = self.closed
        vertices = len(xs) - 1 if closed else len(xs)  # a closed path repeats its first point
        lap = 0.0
        if closed:
            lap = math.floor(s_guess_mm / self.length_mm) * self.length_mm
        i = self._index_at(s_guess_mm - lap)
        # The walk, with the squared distance to vertex k (mod vertices) inlined: it runs every tick.
        k = i % vertices
        dx, dy = xs[k] - x_mm, ys[k] - y_mm
        best = dx * dx + dy * dy
        max_steps = int(window_mm / SAMPLE_SPACING_MM) + 1
        for _ in range(max_steps):
            k = i + 1
            if closed or 0 <= k < vertices:
                k %= vertices
                dx, dy = xs[k] - x_mm, ys[k] - y_mm
                if (d := dx * dx + dy * dy) < best:
                    i, best = i + 1, d
                    continue
            k = i - 1
            if closed or 0 <= k < vertices:
                k %= vertices
                dx, dy = xs[k] - x_mm, ys[k] - y_mm
                if (d := dx * dx + dy * dy) < best:
                    i, best = i - 1, d
                    continue
            break
        # Refine on the two segments that meet at vertex i.
        best_d2, best_s = math.inf, 0.0
        for k in (i - 1, i):
            if not (closed or (k >= 0 and k + 1 < vertices)):
                continue
            a, b = k % vertices, (k + 1) % vertices
            ax, ay = xs[a], ys[a]
            dx, dy = xs[b] - ax, ys[b] - ay
            seg2 = dx * dx + dy * dy
            f = ((x_mm - ax) * dx + (y_mm - ay) * dy) / seg2 if seg2 > 0 else 0.0
            f = 0.0 if f < 0.0 else 1.0 if f > 1.0 else f
            px, py = ax + f * dx - x_mm, ay + f * dy - y_mm
            if (d2 := px * px + py * py) < best_d2:
                # Unwrap the vertex index into arc length on the guess's lap.
                laps, a_local = divmod(k, vertices)
                seg_len = math.sqrt(seg2)
                best_d2, best_s = d2, lap + laps * self.length_mm + s[a_local] + f * seg_len
        return best_s

    def _index_at(self, s_mm: float) -> int:
        i = bisect.bisect_right(self._s, s_mm) - 1
        return min(max(i, 0), len(self._s) - 2)

    def cross_track_mm(
        self, xy_mm: ArrayLike, coarse_step: int = 8, candidates: int = 4
    ) -> NDArray[np.float64]:
        """Distance from each point to the nearest point of the whole path (vectorised).

        Brute force over every segment costs points × segments; instead find the
        `candidates` nearest of every `coarse_step`-th vertex, then solve exactly
        on the segments within one coarse step of each. The true nearest point is
        within half a coarse step of some coarse vertex, so it is among them
        (tests/core/test_trajectory.py checks this against brute force).
        """
        xy = np.asarray(xy_mm, dtype=float).reshape(-1, 2)
        if len(xy) == 0:
            return np.zeros(0)
        pts = self.points_mm
        segments = len(pts) - 1
        coarse_index = np.arange(0, len(pts), coarse_step)
        coarse = pts[coarse_index]
        coarse_norm2 = (coarse * coarse).sum(axis=1)
        k = min(candidates, len(coarse))
        out = np.empty(len(xy))
        offsets = np.arange(-coarse_step, coarse_step + 1)
        a_all, d_all = pts[:-1], np.diff(pts, axis=0)
        seg2_all = np.maximum((d_all * d_all).sum(axis=1), 1e-12)
        for start in range(0, len(xy), 2048):
            p = xy[start : start + 2048]
            # |p − c|² = |p|² − 2 p·c + |c|²: one matrix product instead of a (n, m, 2) temporary;
            # only used to rank candidates, so its rounding does not reach the result.
            d2 = (p * p).sum(axis=1)[:, None] - 2.0 * (p @ coarse.T) + coarse_norm2[None, :]
            nearest = (
                np.argpartition(d2, k - 1, axis=1)[:, :k] if k < len(coarse) else np.indices(d2.shape)[1]
            )
            seg = coarse_index[nearest][:, :, None] + offsets  # (n, k, window)
            seg = seg.reshape(len(p), -1)
            seg = seg % segments if self.closed else np.clip(seg, 0, segments - 1)
            a, d, seg2 = a_all[seg], d_all[seg], seg2_all[seg]
            f = np.clip(((p[:, None, :] - a) * d).sum(axis=2) / seg2, 0.0, 1.0)
            r = a + f[..., None] * d - p[:, None, :]
            out[start : start + 2048] = np.sqrt((r * r).sum(axis=2).min(axis=1))
        return out

    def track(
        self, xy_mm: ArrayLike, window_mm: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Monotonic projection of a sampled trajectory: (along-path position, cross-track distance).

        The first point takes the nearest vertex of the whole path; every later one the nearest
        vertex whose arc length is within `window_mm` (a scalar, or one per point: how far the
        robot can have moved since the previous point) of the previous point's, so that a point
        near a crossing (the figure-eight) stays on its own branch and a robot's progress is read
        continuously. Each point is then solved exactly on the segments around its vertex. The
        along-path position is unwrapped on a closed path (it counts laps: L, 2L, …).

        Vectorised: the global nearest vertex of every point comes from one k-d tree query; the
        scan in order only checks that it lies within the window, and searches the window itself
        (rarely: at a crossing, or far off the path) when it does not.
        """
        xy = np.asarray(xy_mm, dtype=float).reshape(-1, 2)
        n = len(xy)
        if n == 0:
            return np.zeros(0), np.zeros(0)
        window = np.broadcast_to(np.asarray(window_mm, dtype=float), (n,)).tolist()
        vertices = len(self._xs) - 1 if self.closed else len(self._xs)
        s_v = self.s_mm[:vertices]
        length = self.length_mm
        _, nearest = self._tree.query(xy)
        near = nearest.tolist()
        s_list = s_v.tolist()
        chosen = [0] * n  # unwrapped vertex index: vertex + lap · vertices
        k = near[0]
        chosen[0] = k
        s_prev = s_list[k]
        for i in range(1, n):
            k = near[i]
            s_k = s_list[k]
            if self.closed:
                # The lap of the nearest vertex closest to the previous position.
                lap_k = round((s_prev - s_k) / length)
                s_k += lap_k * length
            else:
                lap_k = 0
            if abs(s_k - s_prev) > window[i]:
                k, lap_k, s_k = self._nearest_in_window(xy[i], s_prev, window[i], s_v, vertices)
            chosen[i] = k + lap_k * vertices
            s_prev = s_k
        u = np.asarray(chosen, dtype=np.int64)
        # Exact solution on the segments either side of the vertex (two more each way: a polyline's
        # nearest point lies on a segment next to its nearest vertex, up to the sampling's rounding).
        offsets = np.arange(-2, 2)
        seg_u = u[:, None] + offsets  # (n, 4) unwrapped segment indices
        segments = len(self.points_mm) - 1
        if self.closed:
            seg = seg_u % segments
            lap_of = np.floor_divide(seg_u, segments)
        else:
            seg = np.clip(seg_u, 0, segments - 1)
            lap_of = np.zeros_like(seg)
        a = self.points_mm[seg]
        d = self.points_mm[seg + 1] - a
        seg2 = np.maximum((d * d).sum(axis=2), 1e-12)
        f = np.clip(((xy[:, None, :] - a) * d).sum(axis=2) / seg2, 0.0, 1.0)
        r = a + f[..., None] * d - xy[:, None, :]
        d2 = (r * r).sum(axis=2)
        best = d2.argmin(axis=1)
        rows = np.arange(n)
        seg_best = seg[rows, best]
        s_mm = lap_of[rows, best] * length + self.s_mm[seg_best] + f[rows, best] * np.sqrt(seg2[rows, best])
        return s_mm, np.sqrt(d2[rows, best])

    def _nearest_in_window(
        self, p: NDArray[np.float64], s_prev: float, window_mm: float, s_v: NDArray[np.float64], vertices: int
    ) -> tuple[int, int, float]:
        """(vertex, lap, unwrapped arc length) of the vertex nearest `p` within `window_mm` of s_prev."""
        length = self.length_mm
        if self.closed:
            lap0 = math.floor(s_prev / length)
            s_all = np.concatenate([s_v + (lap0 + j) * length for j in (-1, 0, 1)])
            index = np.tile(np.arange(vertices), 3)
            laps = np.repeat([lap0 - 1, lap0, lap0 + 1], vertices)
        else:
            s_all, index, laps = s_v, np.arange(vertices), np.zeros(vertices, dtype=np.int64)
        inside = np.flatnonzero(np.abs(s_all - s_prev) <= window_mm)
        if len(inside) == 0:  # a window narrower than the sampling: the vertex nearest s_prev
            inside = np.array([int(np.abs(s_all - s_prev).argmin())])
        pts = self.points_mm[index[inside]]
        j = inside[int(((pts - p) ** 2).sum(axis=1).argmin())]
        return int(index[j]), int(laps[j]), float(s_all[j])

    @property
    def _tree(self) -> cKDTree:
        tree = self._kdtree
        if tree is None:
            vertices = len(self.points_mm) - 1 if self.closed else len(self.points_mm)
            tree = self._kdtree = cKDTree(self.points_mm[:vertices])
        return tree

    def cross_track_brute_mm(self, xy_mm: ArrayLike) -> NDArray[np.float64]:
        """Distance to the nearest point of the whole path by brute force over every segment (tests)."""
        xy = np.asarray(xy_mm, dtype=float).reshape(-1, 2)
        a, d = self.points_mm[:-1], np.diff(self.points_mm, axis=0)
        seg2 = np.maximum((d * d).sum(axis=1), 1e-12)
        f = np.clip(((xy[:, None, :] - a) * d).sum(axis=2) / seg2, 0.0, 1.0)
        r = a + f[..., None] * d - xy[:, None, :]
        distance_mm: NDArray[np.float64] = np.sqrt((r * r).sum(axis=2).min(axis=1))
        return distance_mm


def _sampled(curve: Curve, length_estimate_mm: float) -> NDArray[np.float64]:
    n = max(64, int(length_estimate_mm / SAMPLE_SPACING_MM))
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.column_stack(curve(t))


def line(length_mm: float = 2000.0) -> ReferencePath:
    """A straight open path along +x from the origin."""
    n = max(2, int(length_mm / SAMPLE_SPACING_MM) + 1)
    return ReferencePath(np.column_stack([np.linspace(0, length_mm, n), np.zeros(n)]), False, "line")


def circle(radius_mm: float = 300.0) -> ReferencePath:
    """Counter-clockwise circle through the origin, centred at (0, radius)."""
    pts = _sampled(lambda t: (radius_mm * np.sin(t), radius_mm * (1 - np.cos(t))), 2 * math.pi * radius_mm)
    return ReferencePath(pts, True, "circle")


def figure_eight(size_mm: float = 300.0) -> ReferencePath:
    """Lemniscate of Gerono, x = a·sin t, y = a·sin t·cos t: two lobes, one crossing."""
    pts = _sampled(lambda t: (size_mm * np.sin(t), size_mm * np.sin(t) * np.cos(t)), 6.1 * size_mm)
    return ReferencePath(pts, True, "figure8")


def polyline(waypoints_mm: ArrayLike, closed: bool = False, name: str = "polyline") -> ReferencePath:
    """Straight segments through waypoints, resampled every SAMPLE_SPACING_MM."""
    wp = np.asarray(waypoints_mm, dtype=float)
    if wp.ndim != 2 or wp.shape[1] != 2 or len(wp) < 2:
        raise ValueError("a polyline needs at least two (x, y) waypoints")
    if not np.isfinite(wp).all():
        raise ValueError("a polyline's waypoints must be finite numbers")
    if closed:
        wp = np.vstack([wp, wp[:1]])
    length_mm = float(np.hypot(*np.diff(wp, axis=0).T).sum())
    if length_mm > MAX_PATH_LENGTH_MM:
        raise ValueError(f"a polyline of {length_mm:g} mm, expected at most {MAX_PATH_LENGTH_MM:g} mm")
    pieces = []
    for a, b in zip(wp[:-1], wp[1:], strict=True):
        n = max(1, int(math.hypot(*(b - a)) / SAMPLE_SPACING_MM))
        f = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
        pieces.append(a + f * (b - a))
    pieces.append(wp[-1:])
    return ReferencePath(np.vstack(pieces), closed, name)


def waypoints_from_csv(path: str | FilePath) -> NDArray[np.float64]:
    """Waypoints from a CSV of x_mm,y_mm (a header line is allowed)."""
    # Bounded and non-blocking (a regular file only, never a FIFO or /dev/zero); InputFileError
    # (a ValueError) names the file in one line.
    text = read_bounded_text(str(path), MAX_WAYPOINT_FILE_BYTES)
    rows = []
    try:
        lines = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as e:
        raise ValueError(f"{path}: not CSV ({e})") from None
    for n, row in enumerate(lines, start=1):
        if not row or row[0].strip().startswith("#"):
            continue
        try:
            x, y = _coordinate(row[0]), _coordinate(row[1])
        except (ValueError, IndexError):
            if n == 1:
                continue  # header
            raise ValueError(f"{path}:{n}: expected x_mm,y_mm, got {_short(row)}") from None
        if not (abs(x) <= MAX_WAYPOINT_MM and abs(y) <= MAX_WAYPOINT_MM):
            raise ValueError(
                f"{path}:{n}: expected coordinates within ±{MAX_WAYPOINT_MM:g} mm, got {_short(row)}"
            )
        rows.append((x, y))
    if len(rows) < 2:
        raise ValueError(f"{path}: expected at least two x_mm,y_mm waypoints, got {len(rows)}")
    return np.asarray(rows, dtype=float)


def _coordinate(cell: str) -> float:
    """An ASCII decimal number (float() alone also takes `nan`, `١٢` and `1_0`)."""
    text = cell.strip()
    if not text.isascii() or "_" in text:
        raise ValueError(cell)
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(cell)
    return value


def _short(row: list[str]) -> str:
    shown = repr(row)
    return shown if len(shown) <= 80 else shown[:80] + "…"


@dataclass(frozen=True)
class TrajectorySpec:
    """A reference path as configured: its kind and size (mm), or its waypoints or CSV file."""

    kind: str = "figure8"  # line | circle | figure8 | polyline | csv
    size_mm: float = 300.0  # circle radius, figure-eight half-width, line length
    waypoints_mm: tuple[tuple[float, float], ...] = ()
    file: str = ""
    closed: bool = False

    def build(self) -> ReferencePath:
        """The path this spec describes."""
        if self.kind == "line":
            return line(self.size_mm)
        if self.kind == "circle":
            return circle(self.size_mm)
        if self.kind == "figure8":
            return figure_eight(self.size_mm)
        if self.kind == "polyline":
            return polyline(self.waypoints_mm, self.closed)
        if self.kind == "csv":
            return polyline(waypoints_from_csv(self.file), self.closed, name=FilePath(self.file).stem)
        raise ValueError(f"unknown trajectory kind {self.kind!r}")


class TargetSelector:
    """Step 4: the point `lookahead_mm` ahead of the robot's progress along the path."""

    def __init__(self, path: ReferencePath, lookahead_mm: float, search_window_mm: float = 60.0) -> None:
        self.path = path
        self.lookahead_mm = lookahead_mm
        self.search_window_mm = search_window_mm
        self.progress_mm = 0.0

    def target_for(self, pose: Pose) -> tuple[float, float]:
        """The target point (mm) for a pose; advances the progress along the path."""
        s = self.path.project_near(pose.x_mm, pose.y_mm, self.progress_mm, self.search_window_mm)
        # Progress only moves forward: a robot thrown back does not re-run the lap.
        self.progress_mm = max(self.progress_mm, s)
        return self.path.point_at(self.progress_mm + self.lookahead_mm)

    def finished(self) -> bool:
        """Whether the robot has reached the end of an open path (never, on a closed one)."""
        return not self.path.closed and self.progress_mm >= self.path.length_mm - 1.0
