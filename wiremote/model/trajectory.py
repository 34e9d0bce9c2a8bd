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
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import ArrayLike, NDArray

from wiremote.model.kinematics import Pose

__all__ = [
    "BRANCH_TIE_MM",
    "MAX_WAYPOINT_FILE_BYTES",
    "SAMPLE_SPACING_MM",
    "ReferencePath",
    "TargetSelector",
    "TrajectorySpec",
    "circle",
    "figure_eight",
    "line",
    "locate_on_path",
    "polyline",
    "refind_progress",
    "select_target",
    "waypoints_from_csv",
]

SAMPLE_SPACING_MM = 1.0
# A polyline's bounds: each waypoint within 100 m of the origin (the config's bound of a length),
# the whole path at most 2 km (sampled every millimetre: 2e6 points, 32 MB), its file at most 16 MiB.
MAX_WAYPOINT_MM = 100_000.0
MAX_PATH_LENGTH_MM = 2_000_000.0
MAX_WAYPOINT_FILE_BYTES = 16 << 20

# How many steps either side of a point must be within their windows for its guessed vertex to fix
# the laps of the points up to the next such point (ReferencePath._monotonic_vertices).
ANCHOR_RUN = 24
# A window of more vertices than this is searched one point at a time (a long gap between samples);
# the vectorised search reads its vertices from arrays extended by _EXTEND either side.
_WIDEST = 256
_EXTEND = _WIDEST + 4
# The guess of a point's nearest vertex: a grid of cells of at least _GRID_CELL_MM (at most
# _GRID_MAX_CELLS of them) over the path and _GRID_MARGIN_MM around it, each cell's nearest vertex
# found from every _COARSE_STEP-th.
_GRID_CELL_MM = 4.0
_GRID_MAX_CELLS = 250_000
_GRID_MARGIN_MM = 40.0
_COARSE_STEP = 16
# Points per block of the vectorised searches: their temporaries stay small and are reused.
_BLOCK_POINTS = 8192
# Branches of a path within this much of the nearest one's distance are told apart by the heading
# (locate_on_path): more than a camera's noise and a tracking error, less than a lobe's width.
BRANCH_TIE_MM = 30.0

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
        self._extended: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None  # on first use
        self._grid_cache: tuple[float, float, float, int, int, NDArray[np.int64]] | None = None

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

        Vectorised without a search tree (`_monotonic_vertices`): each point's nearest vertex is
        guessed from a grid over the path, every window is then searched at once from its
        predecessor's guess, and the scan in order runs only from the points where that changed
        a choice (at a crossing, or far off the path): the same choices as the scan itself.
        """
        xy = np.asarray(xy_mm, dtype=float).reshape(-1, 2)
        n = len(xy)
        if n == 0:
            return np.zeros(0), np.zeros(0)
        window = np.broadcast_to(np.asarray(window_mm, dtype=float), (n,)).astype(float)
        vertices = len(self._xs) - 1 if self.closed else len(self._xs)
        u = self._monotonic_vertices(xy, window, vertices)
        # Exact solution on the segments either side of the vertex (two more each way: a polyline's
        # nearest point lies on a segment next to its nearest vertex, up to the sampling's rounding).
        offsets = np.arange(-2, 2)
        segments = len(self.points_mm) - 1
        s_out, d_out = np.empty(n), np.empty(n)
        # In blocks of points: their (block, 4, 2) temporaries are reused from one block to the
        # next, where a whole run's would be fresh memory each (tens of MB of page faults).
        for start in range(0, n, _BLOCK_POINTS):
            p = xy[start : start + _BLOCK_POINTS, None, :]
            seg_u = u[start : start + _BLOCK_POINTS, None] + offsets  # (block, 4) unwrapped segment indices
            if self.closed:
                seg = seg_u % segments
                lap_of = np.floor_divide(seg_u, segments)
            else:
                seg = np.clip(seg_u, 0, segments - 1)
                lap_of = np.zeros_like(seg)
            a = self.points_mm[seg]
            d = self.points_mm[seg + 1] - a
            seg2 = np.maximum((d * d).sum(axis=2), 1e-12)
            f = np.clip(((p - a) * d).sum(axis=2) / seg2, 0.0, 1.0)
            r = a + f[..., None] * d - p
            d2 = (r * r).sum(axis=2)
            best = d2.argmin(axis=1)
            rows = np.arange(len(best))
            seg_best = seg[rows, best]
            s_out[start : start + _BLOCK_POINTS] = (
                lap_of[rows, best] * self.length_mm
                + self.s_mm[seg_best]
                + f[rows, best] * np.sqrt(seg2[rows, best])
            )
            d_out[start : start + _BLOCK_POINTS] = np.sqrt(d2[rows, best])
        return s_out, d_out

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

    def _unwrapped_s(self, u: NDArray[np.int64], vertices: int) -> NDArray[np.float64]:
        """Arc length of unwrapped vertex indices (vertex + lap · vertices), as the scan computes it."""
        if not self.closed:
            return self.s_mm[u]
        lap, vertex = np.divmod(u, vertices)
        return self.s_mm[vertex] + lap * self.length_mm

    def _monotonic_vertices(
        self, xy: NDArray[np.float64], window: NDArray[np.float64], vertices: int
    ) -> NDArray[np.int64]:
        """The unwrapped vertex of each point chosen by the scan in order of `track`: the first
        point's nearest vertex of the whole path, every later point's nearest vertex within
        `window` of the previous one's arc length (ties: the lowest unwrapped index).

        A guess first (each point's nearest vertex, nearly: `_nearest_vertices`), then settled
        exactly (`_settle`). On a closed path the guess is on one lap and unwrapped through the
        points amid a run of steps within their windows (anchors): a crossing's points, guessed on
        the other branch, must not carry a lap error on. A wrong guess costs time, never the
        result."""
        n = len(xy)
        d0 = self.points_mm[:vertices] - xy[0]
        wrapped = self._nearest_vertices(xy, vertices)
        wrapped[0] = int((d0 * d0).sum(axis=1).argmin())
        if not self.closed or n == 1:
            return self._settle(xy, window, vertices, wrapped, rounds=1)
        length = self.length_mm
        s_w = self.s_mm[wrapped]
        step = np.diff(s_w)
        small = np.abs(step - length * np.round(step / length)) <= window[1:] + SAMPLE_SPACING_MM
        # An anchor: a point amid ANCHOR_RUN small steps either way (a crossing's points guessed on
        # the other branch make a shorter run, whose steps on and off are half a lap).
        big = np.concatenate([[0], np.cumsum(~small)])  # big[i]: big steps among the first i
        i = np.arange(n)
        anchor = big[np.minimum(i + ANCHOR_RUN, n - 1)] == big[np.maximum(i - ANCHOR_RUN, 0)]
        anchor[0] = True
        a = np.flatnonzero(anchor)
        lap_a = np.concatenate([[0], np.cumsum(np.round(-np.diff(s_w[a]) / length).astype(np.int64))])
        p = np.searchsorted(a, np.arange(n), "right") - 1  # each point's anchor at or before it
        s_anchor = s_w[a][p] + lap_a[p] * length
        lap = np.round((s_anchor - s_w) / length).astype(np.int64)
        return self._settle(xy, window, vertices, wrapped + vertices * lap, rounds=1)

    def _settle(
        self,
        xy: NDArray[np.float64],
        window: NDArray[np.float64],
        vertices: int,
        guess: NDArray[np.int64],
        rounds: int,
    ) -> NDArray[np.int64]:
        """The scan's choices from a guess (its first entry exact). `rounds` rounds at once (every
        point chosen from its predecessor's current choice, then only those whose predecessor
        changed), then the points still to redo one at a time in order, each from its settled
        predecessor: the scan itself, run only where the guess was wrong. (More rounds at once
        would not do: a point chosen from a predecessor that changes in the same round carries
        the old choice on, one point a round.)"""
        n = len(xy)
        chosen = guess.copy()
        redo = np.arange(1, n)  # the points whose predecessor changed since they were chosen
        for _ in range(rounds):
            if len(redo) == 0:
                return chosen
            before = chosen[redo]
            step = self._window_choice(
                xy[redo], self._unwrapped_s(chosen[redo - 1], vertices), window[redo], vertices
            )
            chosen[redo] = step
            changed = redo[chosen[redo] != before] + 1
            redo = changed[changed < n]
        out: list[int] = chosen.tolist()
        x_list, y_list, w_list = xy[:, 0].tolist(), xy[:, 1].tolist(), window.tolist()
        s, length, closed = self._s, self.length_mm, self.closed
        i_next = 0
        for i in redo.tolist():
            if i < i_next:
                continue  # already settled by the walk below
            while i < n:
                prev = out[i - 1]
                if closed:
                    lap, vertex = divmod(prev, vertices)
                    s_prev = s[vertex] + lap * length
                else:
                    s_prev = s[prev]
                u = self._step_one(x_list[i], y_list[i], s_prev, w_list[i], vertices)
                if u == out[i]:
                    break  # unchanged: the points after it were chosen from this very choice
                out[i] = u
                i += 1
            i_next = i + 1
        return np.asarray(out, dtype=np.int64)

    def _step_one(self, x_mm: float, y_mm: float, s_prev: float, window_mm: float, vertices: int) -> int:
        """`_window_choice` for one point, in plain floats (the same operations, so the same
        results): cheaper than arrays one point at a time."""
        s, xs, ys, length = self._s, self._xs, self._ys, self.length_mm
        low, high = s_prev - window_mm, s_prev + window_mm
        if self.closed:
            lap_low, lap_high = math.floor(low / length), math.floor(high / length)
            first = lap_low * vertices + bisect.bisect_left(s, low - lap_low * length, 0, vertices) - 1
            last = lap_high * vertices + bisect.bisect_right(s, high - lap_high * length, 0, vertices)
            wide = last - first > min(_WIDEST, vertices - 2) or 2.0 * window_mm >= length
        else:
            first = bisect.bisect_left(s, low, 0, vertices) - 1
            last = bisect.bisect_right(s, high, 0, vertices)
            wide = last - first > _WIDEST
        if not wide:
            best_d2, best_u = math.inf, -1
            for u in range(first, last + 1):
                if self.closed:
                    lap, vertex = divmod(u, vertices)
                    if not abs(s[vertex] + lap * length - s_prev) <= window_mm:
                        continue
                else:
                    if not (0 <= u < vertices and abs(s[u] - s_prev) <= window_mm):
                        continue
                    vertex = u
                dx, dy = xs[vertex] - x_mm, ys[vertex] - y_mm
                if (d2 := dx * dx + dy * dy) < best_d2:
                    best_d2, best_u = d2, u
            if best_u >= 0:
                return best_u
        return self._scan_one(np.array([x_mm, y_mm]), s_prev, window_mm, self.s_mm[:vertices], vertices)

    def _nearest_vertices(self, xy: NDArray[np.float64], vertices: int) -> NDArray[np.int64]:
        """Each point's nearest vertex, nearly always (a guess: near a crossing it may be a
        vertex of the other branch): the vertex nearest its cell's centre in a grid over the
        path (`_grid`), or its nearest coarse vertex off the grid, then the nearest vertex of
        those around that one."""
        x0, y0, cell, nx, ny, cell_vertex = self._grid(vertices)
        ix = np.floor((xy[:, 0] - x0) / cell)
        iy = np.floor((xy[:, 1] - y0) / cell)
        on_grid = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        guess = np.zeros(len(xy), dtype=np.int64)  # off the grid: replaced below
        guess[on_grid] = cell_vertex[iy[on_grid].astype(np.int64) * nx + ix[on_grid].astype(np.int64)]
        # How far a point's nearest vertex may be from its cell centre's, in vertices (a guess).
        guess = self._nearest_around(xy, guess, int(math.ceil(cell / SAMPLE_SPACING_MM)) + 2, vertices)
        off = np.flatnonzero(~on_grid)
        if len(off):
            coarse = self._coarse_vertices(xy[off], vertices)
            guess[off] = self._nearest_around(xy[off], coarse, _COARSE_STEP // 2 + 2, vertices)
        return guess

    def _nearest_around(
        self, xy: NDArray[np.float64], guess: NDArray[np.int64], reach: int, vertices: int
    ) -> NDArray[np.int64]:
        """Each point's nearest vertex among those within `reach` indices of its guess."""
        xs_ext, ys_ext = self._extended_points(vertices)
        reach = min(reach, _EXTEND)
        offsets = np.arange(-reach, reach + 1)
        out = np.empty(len(xy), dtype=np.int64)
        # Each point's candidates are one slice: rows of a sliding view (as in _window_choice).
        xs_rows = sliding_window_view(xs_ext, len(offsets))
        ys_rows = sliding_window_view(ys_ext, len(offsets))
        for start in range(0, len(xy), _BLOCK_POINTS):
            p = xy[start : start + _BLOCK_POINTS]
            first_ext = guess[start : start + _BLOCK_POINTS] + (_EXTEND - reach)
            d2 = xs_rows[first_ext]
            d2 -= p[:, 0, None]
            d2 *= d2
            dy = ys_rows[first_ext]
            dy -= p[:, 1, None]
            dy *= dy
            d2 += dy
            block = slice(start, start + _BLOCK_POINTS)
            out[block] = guess[block] + offsets[d2.argmin(axis=1)]
        return out % vertices if self.closed else np.clip(out, 0, vertices - 1)

    def _grid(self, vertices: int) -> tuple[float, float, float, int, int, NDArray[np.int64]]:
        """(x0, y0, cell size, columns, rows, the vertex nearest each cell's centre) of a grid over
        the path's bounding box and a margin: a point's guess in one look-up. Built on first use."""
        grid = self._grid_cache
        if grid is None:
            pts = self.points_mm[:vertices]
            margin = _GRID_MARGIN_MM
            low, high = pts.min(axis=0) - margin, pts.max(axis=0) + margin
            area = float(np.prod(high - low))
            cell = max(_GRID_CELL_MM, math.sqrt(area / _GRID_MAX_CELLS))
            nx, ny = (np.ceil((high - low) / cell).astype(int) + 1).tolist()
            cx, cy = np.meshgrid(low[0] + (np.arange(nx) + 0.5) * cell, low[1] + (np.arange(ny) + 0.5) * cell)
            centres = np.column_stack([cx.ravel(), cy.ravel()])
            coarse = self._coarse_vertices(centres, vertices)
            near = self._nearest_around(centres, coarse, _COARSE_STEP // 2 + 2, vertices)
            grid = self._grid_cache = (float(low[0]), float(low[1]), cell, nx, ny, near)
        return grid

    def _coarse_vertices(self, xy: NDArray[np.float64], vertices: int) -> NDArray[np.int64]:
        """Each point's nearest of every _COARSE_STEP-th vertex."""
        coarse_index = np.arange(0, vertices, _COARSE_STEP)
        coarse = self.points_mm[coarse_index]
        # Ranked by |c|² − 2 p·c (|p − c|² less |p|², the same for every c of a point).
        coarse_norm2 = (coarse * coarse).sum(axis=1)
        minus_2c = -2.0 * coarse.T
        guess = np.empty(len(xy), dtype=np.int64)
        for start in range(0, len(xy), _BLOCK_POINTS):
            rank = xy[start : start + _BLOCK_POINTS] @ minus_2c
            rank += coarse_norm2
            guess[start : start + _BLOCK_POINTS] = coarse_index[rank.argmin(axis=1)]
        return guess

    def _window_choice(
        self, xy: NDArray[np.float64], s_prev: NDArray[np.float64], window: NDArray[np.float64], vertices: int
    ) -> NDArray[np.int64]:
        """For each point, the unwrapped vertex nearest it among those whose arc length is within
        its window of its s_prev (the lowest index of equals; where there is none, the vertex
        nearest s_prev: `_nearest_in_window`)."""
        n = len(xy)
        out = np.empty(n, dtype=np.int64)
        if n == 0:
            return out
        length = self.length_mm
        s_v = self.s_mm[:vertices]
        low, high = s_prev - window, s_prev + window
        # The candidates' range, one vertex wider each way than the bounds say, so that their
        # rounding cannot leave a vertex out; the exact test is the mask below.
        if self.closed:
            lap_low, lap_high = np.floor(low / length), np.floor(high / length)
            first = lap_low.astype(np.int64) * vertices + np.searchsorted(s_v, low - lap_low * length) - 1
            last = lap_high.astype(np.int64) * vertices + np.searchsorted(
                s_v, high - lap_high * length, "right"
            )
            # A window of half a lap or more sees one vertex on two laps: the scan's own rule decides.
            wide = (last - first > min(_WIDEST, vertices - 2)) | (2.0 * window >= length)
        else:
            first = np.searchsorted(s_v, low) - 1
            last = np.searchsorted(s_v, high, "right")
            wide = last - first > _WIDEST  # a long gap between samples: searched one at a time
        valid_first = self._in_window(first + 1, s_prev, window, vertices)
        valid_second = self._in_window(first + 2, s_prev, window, vertices)
        valid_last = self._in_window(last - 1, s_prev, window, vertices)
        valid_penult = self._in_window(last - 2, s_prev, window, vertices)
        # The window's vertices are a run lo..hi (arc length grows along the indices); a row whose
        # run is not found among the two next to the margins (an empty window, a bound on a
        # repeated vertex) is chosen one at a time instead.
        lo = np.where(valid_first, first + 1, first + 2)
        hi = np.where(valid_last, last - 1, last - 2)
        odd = (
            wide
            | self._in_window(first, s_prev, window, vertices)
            | self._in_window(last, s_prev, window, vertices)
            | ~(valid_first | valid_second)
            | ~(valid_last | valid_penult)
            | (lo > hi)
        )
        for i in np.flatnonzero(odd):
            out[i] = self._step_one(
                float(xy[i, 0]), float(xy[i, 1]), float(s_prev[i]), float(window[i]), vertices
            )
        rows = np.flatnonzero(~odd)
        if len(rows) == 0:
            return out
        xs_ext, ys_ext = self._extended_points(vertices)
        start_ext = (lo[rows] % vertices if self.closed else lo[rows]) + _EXTEND
        span = hi[rows] - lo[rows]
        offsets = np.arange(int(span.max()) + 1)
        # Each row's candidates are one slice of the extended points: rows of a sliding view,
        # gathered a row at a time (no index per candidate); the arithmetic in place, the same
        # operations in the same order as dx * dx + dy * dy.
        xs_rows = sliding_window_view(xs_ext, len(offsets))
        ys_rows = sliding_window_view(ys_ext, len(offsets))
        for start in range(0, len(rows), _BLOCK_POINTS):
            r = rows[start : start + _BLOCK_POINTS]
            first_ext = start_ext[start : start + _BLOCK_POINTS]
            d2 = xs_rows[first_ext]
            d2 -= xy[r, 0, None]
            d2 *= d2
            dy = ys_rows[first_ext]
            dy -= xy[r, 1, None]
            dy *= dy
            d2 += dy
            d2[offsets > span[start : start + _BLOCK_POINTS, None]] = np.inf
            out[r] = lo[r] + d2.argmin(axis=1)
        return out

    def _in_window(
        self, u: NDArray[np.int64], s_prev: NDArray[np.float64], window: NDArray[np.float64], vertices: int
    ) -> NDArray[np.bool_]:
        """Whether unwrapped vertex u is within the window of s_prev: the scan's own test."""
        if self.closed:
            lap, vertex = np.divmod(u, vertices)
            return np.abs(self.s_mm[vertex] + lap * self.length_mm - s_prev) <= window
        inside = (u >= 0) & (u < vertices)
        return inside & (np.abs(self.s_mm[np.clip(u, 0, vertices - 1)] - s_prev) <= window)

    def _extended_points(self, vertices: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The vertices' x and y with _EXTEND more either side (a closed path's wrapped round, an
        open one's ends repeated), so that a window's run of vertices is one slice."""
        ext = self._extended
        if ext is None:
            index = np.arange(-_EXTEND, vertices + _EXTEND)
            index = index % vertices if self.closed else np.clip(index, 0, vertices - 1)
            ext = self._extended = (self.points_mm[index, 0], self.points_mm[index, 1])
        return ext

    def _scan_one(
        self, p: NDArray[np.float64], s_prev: float, window_mm: float, s_v: NDArray[np.float64], vertices: int
    ) -> int:
        """One step of the scan of `track`, one point at a time: the nearest vertex of the whole
        path, on the lap nearest s_prev, if within the window; else the window's nearest."""
        d = self.points_mm[:vertices] - p
        k = int((d * d).sum(axis=1).argmin())
        s_k = float(s_v[k])
        lap_k = round((s_prev - s_k) / self.length_mm) if self.closed else 0
        s_k += lap_k * self.length_mm
        if abs(s_k - s_prev) > window_mm:
            k, lap_k, s_k = self._nearest_in_window(p, s_prev, window_mm, s_v, vertices)
        return k + lap_k * vertices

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


def waypoints_from_csv(text: str, path: str) -> NDArray[np.float64]:
    """Waypoints from the text of a CSV of x_mm,y_mm (a header line is allowed), read from
    `path` by the caller (model/ reads no files: wiremote.config.build.path does)."""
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
    """A reference path as configured: its kind and size (mm), or its waypoints (for `csv`, those
    read from `file`, which names the path)."""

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
            return polyline(self.waypoints_mm, self.closed, name=FilePath(self.file).stem)
        raise ValueError(f"unknown trajectory kind {self.kind!r}")


def select_target(
    path: ReferencePath, pose: Pose, progress_mm: float, lookahead_mm: float, search_window_mm: float
) -> tuple[float, tuple[float, float]]:
    """Step 4, pure: from the progress along the path so far (mm), the pose's progress and its
    target point, `lookahead_mm` ahead of it. The same (pose, progress) give the same target on
    either side of the link: at cut 3 the stage message carries the controller's progress."""
    s = path.project_near(pose.x_mm, pose.y_mm, progress_mm, search_window_mm)
    # Progress only moves forward: a robot thrown back does not re-run the lap.
    progress_mm = max(progress_mm, s)
    return progress_mm, path.point_at(progress_mm + lookahead_mm)


def locate_on_path(path: ReferencePath, pose: Pose, branch_tie_mm: float = BRANCH_TIE_MM) -> float:
    """Arc length (mm; in [0, length) on a closed path) of the point of the whole path nearest the
    pose that is consistent with its heading, for a node that does not know the robot's progress.

    Every branch of the path that passes within `branch_tie_mm` of the nearest distance is a
    candidate (at the figure-eight's crossing two branches are equally near); of those, the one
    whose direction of travel is closest to the heading wins, then the nearer. A robot facing
    backwards on the only branch near it keeps that branch: the control law turns it round there.
    """
    closed = path.closed
    vertices = len(path.points_mm) - 1 if closed else len(path.points_mm)
    points = path.points_mm[:vertices]
    d2 = (points[:, 0] - pose.x_mm) ** 2 + (points[:, 1] - pose.y_mm) ** 2
    distance = np.sqrt(d2)
    near = np.flatnonzero(distance <= distance.min() + branch_tie_mm)
    # Runs of consecutive vertices are branches; on a closed path the run through the last vertex
    # continues into the one through vertex 0.
    runs = np.split(near, np.flatnonzero(np.diff(near) > 1) + 1)
    if closed and len(runs) > 1 and runs[0][0] == 0 and runs[-1][-1] == vertices - 1:
        runs = [np.concatenate([runs[-1], runs[0]]), *runs[1:-1]]
    # Each vertex's direction of travel: its segment forward (backward from an open path's end).
    ahead = path.points_mm[1:] - path.points_mm[:-1]
    if not closed:
        ahead = np.vstack([ahead, ahead[-1:]])
    heading = np.array([math.cos(pose.theta_rad), math.sin(pose.theta_rad)])
    best_key, best_vertex = (math.inf, math.inf, math.inf), 0
    for run in runs:
        vertex = int(run[int(distance[run].argmin())])
        tangent = ahead[vertex]
        norm = float(np.hypot(*tangent))
        alignment = float(tangent @ heading) / norm if norm > 0 else -1.0
        # Alignment first (rounded: equal headings tie exactly), then distance, then arc length.
        key = (-round(alignment, 9), float(distance[vertex]), float(path.s_mm[vertex]))
        if key < best_key:
            best_key, best_vertex = key, vertex
    # Exact on the segments either side of that vertex (a local walk of a step or two).
    s = path.project_near(pose.x_mm, pose.y_mm, float(path.s_mm[best_vertex]), 2 * SAMPLE_SPACING_MM)
    return s % path.length_mm if closed else min(max(s, 0.0), path.length_mm)


def refind_progress(path: ReferencePath, pose: Pose, progress_mm: float, search_window_mm: float) -> float:
    """The progress step 4 starts from at a node that has just (re)started, or whose progress may
    no longer be the robot's: `progress_mm` if the robot is within `search_window_mm` of it along
    the path, where select_target's local walk finds it (a run's start keeps progress 0, so it
    selects as before), else the point `locate_on_path` finds on the whole path."""
    s = locate_on_path(path, pose)
    gap_mm = s - progress_mm
    if path.closed:  # the shorter way round: a robot just behind the start has not begun a lap
        half = 0.5 * path.length_mm
        gap_mm = (gap_mm + half) % path.length_mm - half
    return progress_mm if abs(gap_mm) <= search_window_mm else s


class TargetSelector:
    """Step 4 with its state: the point `lookahead_mm` ahead of the robot's progress along the path.

    The progress is re-found from the first pose it is given (`refind_progress`) and again after
    `forget`: a node restarted mid-run resumes from the robot's pose, not from the path's start."""

    def __init__(self, path: ReferencePath, lookahead_mm: float, search_window_mm: float = 60.0) -> None:
        self.path = path
        self.lookahead_mm = lookahead_mm
        self.search_window_mm = search_window_mm
        self.progress_mm = 0.0
        self.located = False  # whether progress_mm is known to be the robot's

    def start_for(self, pose: Pose) -> float:
        """The progress (mm) step 4 starts from for this pose: re-found first if not located."""
        if not self.located:
            self.progress_mm = refind_progress(self.path, pose, self.progress_mm, self.search_window_mm)
            self.located = True
        return self.progress_mm

    def take_progress(self, progress_mm: float) -> None:
        """Start step 4 from a progress the peer's step 4 started from (cut 3's stage message)."""
        self.progress_mm = progress_mm
        self.located = True

    def forget(self) -> None:
        """The progress may no longer be the robot's (the world it was read from restarted): the
        next pose re-finds it."""
        self.located = False

    def target_for(self, pose: Pose) -> tuple[float, float]:
        """The target point (mm) for a pose; advances the progress along the path."""
        self.progress_mm, target = select_target(
            self.path, pose, self.start_for(pose), self.lookahead_mm, self.search_window_mm
        )
        return target

    def finished(self) -> bool:
        """Whether the robot has reached the end of an open path (never, on a closed one)."""
        return not self.path.closed and self.progress_mm >= self.path.length_mm - 1.0
