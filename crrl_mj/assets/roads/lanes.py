"""Lane graph: directed centre-line polylines with lane ids, and fast nearest-waypoint queries."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

WAYPOINT_SPACING_M = 0.5


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angle(s) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def resample(points: np.ndarray, spacing: float = WAYPOINT_SPACING_M) -> np.ndarray:
    """Resample a polyline (N, 2) at (about) uniform arc-length spacing, keeping its ends."""
    points = np.asarray(points, dtype=float)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / spacing)), 1) + 1
    t = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])])


@dataclass
class Lane:
    """One directed lane: centre-line waypoints, headings and cumulative arc length."""

    lane_id: int
    name: str
    points: np.ndarray  # (N, 2)
    successors: list[int] = field(default_factory=list)
    speed_limit_kmh: float = 25.0
    headings: np.ndarray = field(init=False)
    s: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.points = resample(self.points)
        d = np.diff(self.points, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        self.headings = np.concatenate([h, h[-1:]])
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(d, axis=1))])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose_at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Interpolated (x, y) and heading at arc length(s) ``s`` (clamped to the lane)."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        x = np.interp(s, self.s, self.points[:, 0])
        y = np.interp(s, self.s, self.points[:, 1])
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 1)
        return np.stack([x, y], axis=-1), self.headings[i]


@dataclass(frozen=True)
class LaneQuery:
    """Result of a nearest-waypoint query (arrays when the query was vectorised)."""

    lateral_offset_m: np.ndarray  # signed, left of the lane direction positive
    heading_error_rad: np.ndarray  # yaw - lane heading, wrapped
    distance_m: np.ndarray  # to the nearest waypoint of ANY lane
    lane_id: np.ndarray
    waypoint: np.ndarray  # global waypoint index


class LaneGraph:
    """All lanes of a map, with a KD-tree over every waypoint (O(log n) queries)."""

    #: how many nearest waypoints are considered when picking the lane matching the heading
    CANDIDATES = 8

    def __init__(self, lanes: list[Lane]):
        self.lanes = lanes
        self.xy = np.concatenate([ln.points for ln in lanes])
        self.heading = np.concatenate([ln.headings for ln in lanes])
        self.lane_of = np.concatenate([np.full(len(ln.points), ln.lane_id) for ln in lanes])
        self.s_of = np.concatenate([ln.s for ln in lanes])
        self._tree = cKDTree(self.xy)
        self._rows_cache: dict[int, np.ndarray] = {}
        if [ln.lane_id for ln in lanes] != list(range(len(lanes))):
            raise ValueError("lane ids must be 0..n-1 in order")

    def _rows(self, n: int) -> np.ndarray:
        rows = self._rows_cache.get(n)
        if rows is None:
            rows = self._rows_cache[n] = np.arange(n)
        return rows

    def by_name(self, name: str) -> Lane:
        for ln in self.lanes:
            if ln.name == name:
                return ln
        raise KeyError(f"no lane named {name!r}; lanes: {[ln.name for ln in self.lanes]}")

    def query(self, xy: np.ndarray, yaw: np.ndarray | None = None) -> LaneQuery:
        """Nearest lane waypoint(s) to ``xy`` ((2,) or (N, 2)).

        With ``yaw`` the lane is chosen among the nearby waypoints by distance plus a heading
        penalty, so a car in its own lane next to the opposite lane (or crossing a junction
        with several overlapping lanes) is measured against the lane it is driving along.
        ``distance_m`` is always to the nearest waypoint of any lane (the off-road test).
        """
        xy = np.asarray(xy, dtype=float)
        single = xy.ndim == 1
        pts = xy.reshape(1, -1) if single else xy
        n = len(pts)
        k = min(self.CANDIDATES, len(self.xy))
        dist, idx = self._tree.query(pts, k=k)
        if k == 1:
            dist, idx = dist.reshape(n, 1), idx.reshape(n, 1)
        if yaw is None:
            w = idx[:, 0]
        else:
            yaw_arr = np.asarray(yaw, dtype=float).reshape(n)
            err = wrap_angle(yaw_arr[:, None] - self.heading[idx])
            # 2 m of lateral distance is worth a fully reversed heading.
            score = dist + (1.0 - np.cos(err))
            w = idx[self._rows(n), score.argmin(axis=1)]
        h = self.heading[w]
        rel = pts - self.xy[w]
        lateral = np.cos(h) * rel[:, 1] - np.sin(h) * rel[:, 0]
        heading_err = np.zeros(n) if yaw is None else wrap_angle(yaw_arr - h)
        out = LaneQuery(lateral, heading_err, dist[:, 0], self.lane_of[w], w)
        if single:
            return LaneQuery(*(np.asarray(v)[0] for v in (lateral, heading_err, dist[:, 0],
                                                           self.lane_of[w], w)))
        return out
