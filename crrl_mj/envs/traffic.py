"""Kinematic NPC traffic and pedestrians, vectorised with numpy.

NPC cars are mocap bodies that follow lane centre lines exactly (a kinematic lane follower:
position = lane(s), s advancing at the car's speed), pick a random successor at the end of a
lane and respawn on a source lane when a lane has none. Speed control is simple car following:
each car slows for the nearest vehicle or pedestrian in a corridor ahead of it (egos included)
with a braking-distance rule, and otherwise tracks its own target speed (20-30 km/h). The
physically simulated egos collide with them; they never react to being hit (like CARLA's
autopilot at the moment of impact).

Pedestrians walk back and forth along sidewalk and crossing polylines at 1.0-1.6 m/s.

``Traffic(..., fast=True)`` (default) runs the lane changes and respawns of all NPCs with
precomputed successor lists and lane starts, one bounded-integer draw per decision and one
vectorised occupancy test for all respawns of a step, and replaces ``np.clip`` by
``minimum``/``maximum``: the same random draws in the same order and the same arithmetic, so
the poses are bit-identical to ``fast=False`` (the original per-agent update, kept as the
reference, also selected by ``CRRL_TRAFFIC_FAST=0``; ``tests/envs/test_fast_paths.py`` compares
them over 2,000 steps). 203-216 us instead of 342-459 us of CPU per traffic step (30 NPCs,
10 pedestrians, loaded 2-core machine).
"""

from __future__ import annotations

import os

import numpy as np

from crrl_mj.assets import vehicle as car
from crrl_mj.assets.roads.common import RoadWorld
from crrl_mj.assets.roads.lanes import LaneGraph
from crrl_mj.assets.scene import NPC_HALF_SIZE

NPC_LENGTH_M = 4.5
CORRIDOR_HALF_WIDTH_M = 1.6
LOOKAHEAD_M = 30.0
MIN_GAP_M = 2.5
COMFORT_DECEL = 3.0  # m/s^2, braking-distance rule
MAX_ACCEL = 1.5
MAX_DECEL = 7.0
SPAWN_CLEARANCE_M = 12.0
# An NPC whose footprint (grown by this margin, 0: the boxes themselves) overlaps an ego's
# spawn footprint is not placed there. The roundabout's keep-clear discs cover only the ring, not the ego spawns (the other
# scenes' do), so ~45 % of its resets put an NPC *inside* an ego: MuJoCo then pushes
# the free car out of the infinite-mass mocap box with ~7e7 N, and once (episode seed
# 1547171385) launched it 65 m up, where its free-spinning driven wheels made the tumbling
# chassis diverge. The test runs after the existing ones, so a reset with no such overlap
# draws the same random numbers and places the same traffic as before.
EGO_SPAWN_MARGIN_M = 0.0


def footprints_overlap(npc_xy: np.ndarray, npc_yaw: float, ego_poses: np.ndarray,
                       margin_m: float = EGO_SPAWN_MARGIN_M) -> np.ndarray:
    """Whether an NPC box at (``npc_xy``, ``npc_yaw``) overlaps each ego footprint in
    ``ego_poses`` ((k, 3) x, y, yaw), both rectangles grown by ``margin_m`` (separating axes)."""
    ego_half = np.array([car.LENGTH_M / 2, car.WIDTH_M / 2]) + margin_m
    npc_half = np.array(NPC_HALF_SIZE[:2]) + margin_m
    out = np.zeros(len(ego_poses), dtype=bool)
    cn, sn = np.cos(npc_yaw), np.sin(npc_yaw)
    for k, (x, y, yaw) in enumerate(np.asarray(ego_poses, dtype=float)):
        ce, se = np.cos(yaw), np.sin(yaw)
        d = np.array([npc_xy[0] - x, npc_xy[1] - y])
        axes = ((ce, se), (-se, ce), (cn, sn), (-sn, cn))
        separated = False
        for ax, ay in axes:
            reach = (ego_half[0] * abs(ce * ax + se * ay) + ego_half[1] * abs(-se * ax + ce * ay)
                     + npc_half[0] * abs(cn * ax + sn * ay) + npc_half[1] * abs(-sn * ax + cn * ay))
            if abs(d[0] * ax + d[1] * ay) > reach:
                separated = True
                break
        out[k] = not separated
    return out


class LaneTable:
    """Flat arrays over a lane graph for vectorised pose look-ups along lanes."""

    def __init__(self, graph: LaneGraph):
        self.graph = graph
        self.offset = np.cumsum([0] + [len(ln.points) for ln in graph.lanes])[:-1]
        self.count = np.array([len(ln.points) for ln in graph.lanes])
        self.length = np.array([ln.length for ln in graph.lanes])
        self.spacing = self.length / np.maximum(self.count - 1, 1)

    def pose(self, lane: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) positions and (N,) headings at arc length ``s`` on ``lane``."""
        u = np.clip(s / self.spacing[lane], 0.0, self.count[lane] - 1.000001)
        i = np.floor(u).astype(int)
        f = (u - i)[:, None]
        g = self.offset[lane] + i
        xy = self.graph.xy[g] * (1.0 - f) + self.graph.xy[g + 1] * f
        return xy, self.graph.heading[g]


class Traffic:
    """NPC cars + pedestrians of one scene. ``step`` advances them by one control step."""

    def __init__(self, world: RoadWorld, num_npcs: int, num_pedestrians: int, *, fast: bool | None = None):
        self.world = world
        if fast is None:  # CRRL_TRAFFIC_FAST=0 selects the reference update (benchmarks, workers)
            raw = os.environ.get("CRRL_TRAFFIC_FAST", "1")
            if raw not in ("0", "1"):
                raise ValueError(f"CRRL_TRAFFIC_FAST must be 0 or 1, got {raw!r}")
            fast = raw == "1"
        self.fast = bool(fast)
        self.table = LaneTable(world.lanes)
        self.num_npcs = num_npcs
        self.num_peds = num_pedestrians
        self.lane = np.zeros(num_npcs, dtype=int)
        self.s = np.zeros(num_npcs)
        self.speed = np.zeros(num_npcs)
        self.target = np.zeros(num_npcs)
        self.active = np.zeros(num_npcs, dtype=bool)
        self.xy = np.zeros((num_npcs, 2))
        self.yaw = np.zeros(num_npcs)
        paths = world.pedestrian_paths
        self._paths = paths
        self.ped_path = np.zeros(num_pedestrians, dtype=int)
        self.ped_u = np.zeros(num_pedestrians)  # arc length along the path
        self.ped_dir = np.ones(num_pedestrians)
        self.ped_speed = np.zeros(num_pedestrians)
        self.ped_xy = np.zeros((num_pedestrians, 2))
        self.ped_yaw = np.zeros(num_pedestrians)
        self._path_start = np.array([p[0] for p in paths]) if paths else np.zeros((0, 2))
        self._path_dir = np.array([p[-1] - p[0] for p in paths]) if paths else np.zeros((0, 2))
        self._path_len = np.linalg.norm(self._path_dir, axis=1)
        self._rng = np.random.default_rng(0)
        # fast path: per-lane successor lists, source lanes and lane start points
        self._succ = [list(ln.successors) for ln in world.lanes.lanes]
        self._sources = list(world.npc_source_lanes)
        n_lanes = len(self.table.length)
        self._start_xy = self.table.pose(np.arange(n_lanes), np.zeros(n_lanes))[0] if n_lanes else np.zeros((0, 2))
        self._path_yaw = np.arctan2(self._path_dir[:, 1], self._path_dir[:, 0]) if paths else np.zeros(0)

    # ---- episode setup -------------------------------------------------------------------
    def reset(self, rng: np.random.Generator, keep_clear: list[tuple[float, float, float]],
              ego_poses: np.ndarray | None = None) -> None:
        """Place NPCs on random lanes (no overlaps, clear of the ego spawns) and pedestrians.

        ``ego_poses``: the egos' (x, y, yaw) spawn poses of this episode; a candidate NPC pose
        whose footprint overlaps one of them (:func:`footprints_overlap`) is redrawn like one
        too close to another NPC. None: no such check (the behaviour before the check existed).
        """
        self._rng = rng
        egos = None if ego_poses is None else np.asarray(ego_poses, dtype=float).reshape(-1, 3)
        t = self.table
        weights = t.length / t.length.sum()
        placed: list[np.ndarray] = []
        self.active[:] = False
        for i in range(self.num_npcs):
            for _ in range(50):
                lane = int(rng.choice(len(t.length), p=weights))
                s = float(rng.uniform(0, t.length[lane]))
                xy, h = t.pose(np.array([lane]), np.array([s]))
                p = xy[0]
                if any(np.hypot(*(p - q)) < SPAWN_CLEARANCE_M for q in placed):
                    continue
                if any(np.hypot(p[0] - x, p[1] - y) < r + 10.0 for x, y, r in keep_clear):
                    continue
                if egos is not None and footprints_overlap(p, float(h[0]), egos).any():
                    continue
                placed.append(p)
                self.lane[i], self.s[i], self.active[i] = lane, s, True
                break
        self.target = rng.uniform(20.0, 30.0, self.num_npcs) / 3.6
        self.speed = self.target * rng.uniform(0.5, 1.0, self.num_npcs)
        self.xy, self.yaw = t.pose(self.lane, self.s)
        if self.num_peds and len(self._paths):
            self.ped_path = rng.integers(0, len(self._paths), self.num_peds)
            self.ped_u = rng.uniform(0, 1, self.num_peds) * self._path_len[self.ped_path]
            self.ped_dir = rng.choice([-1.0, 1.0], self.num_peds)
            self.ped_speed = rng.uniform(1.0, 1.6, self.num_peds)
            self._update_ped_pose()

    # ---- stepping ------------------------------------------------------------------------
    def step(self, dt: float, ego_xy: np.ndarray) -> None:
        if not self.fast:
            return self._step_reference(dt, ego_xy)
        if self.num_npcs:
            self._step_npcs_fast(dt, ego_xy)
        if self.num_peds and len(self._paths):
            u = self.ped_u + self.ped_dir * self.ped_speed * dt
            length = self._path_len[self.ped_path]
            flip = (u > length) | (u < 0.0)
            self.ped_u = np.minimum(np.maximum(u, 0.0), length)
            if flip.any():
                self.ped_dir[flip] *= -1.0
            self._update_ped_pose_fast()

    def _step_npcs_fast(self, dt: float, ego_xy: np.ndarray) -> None:
        xy = self.xy
        others = np.concatenate((xy[self.active], ego_xy, self.ped_xy))
        c, s_ = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        rx = others[None, :, 0] - xy[:, 0, None]
        ry = others[None, :, 1] - xy[:, 1, None]
        ahead = rx * c + ry * s_
        lateral = -rx * s_ + ry * c
        blocking = (ahead > 0.5) & (ahead < LOOKAHEAD_M) & (np.abs(lateral) < CORRIDOR_HALF_WIDTH_M)
        gap = np.where(blocking, ahead - NPC_LENGTH_M, np.inf).min(axis=1)
        safe = np.sqrt(2.0 * COMFORT_DECEL * np.maximum(gap - MIN_GAP_M, 0.0))
        desired = np.minimum(self.target, safe)
        self.speed += np.minimum(np.maximum(desired - self.speed, -MAX_DECEL * dt), MAX_ACCEL * dt)
        self.speed = np.maximum(self.speed, 0.0)
        self.s += self.speed * dt
        self._advance_lanes_fast()
        self.xy, self.yaw = self._pose_fast(self.lane, self.s)

    def _pose_fast(self, lane: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = self.table
        u = np.minimum(np.maximum(s / t.spacing[lane], 0.0), t.count[lane] - 1.000001)
        i = u.astype(int)  # u >= 0: truncation == floor
        f = (u - i)[:, None]
        g = t.offset[lane] + i
        gxy = t.graph.xy
        return gxy[g] * (1.0 - f) + gxy[g + 1] * f, t.graph.heading[g]

    def _advance_lanes_fast(self) -> None:
        length = self.table.length
        due = np.flatnonzero(self.active & (self.s >= length[self.lane]))
        if not len(due):
            return
        rng, lanes, s = self._rng, self.lane, self.s
        respawn: list[tuple[int, int]] = []
        for i in due.tolist():
            cur = int(lanes[i])
            nxt = self._succ[cur]
            if nxt:  # rng.choice(list) == list[rng.integers(0, len)], same stream
                s[i] -= length[cur]
                lanes[i] = nxt[int(rng.integers(0, len(nxt)))]
            else:
                respawn.append((i, self._sources[int(rng.integers(0, len(self._sources)))]))
        if not respawn:
            return
        idx = np.array([i for i, _ in respawn])
        new = np.array([ln for _, ln in respawn])
        active_xy = self.xy[self.active]
        if len(active_xy):
            rel = active_xy[None, :, :] - self._start_xy[new][:, None, :]
            blocked = (np.hypot(rel[..., 0], rel[..., 1]) < SPAWN_CLEARANCE_M).any(axis=1)
        else:
            blocked = np.zeros(len(idx), dtype=bool)
        wait, go = idx[blocked], ~blocked
        s[wait] = length[lanes[wait]]  # wait at the lane end, try again next step
        self.speed[wait] = 0.0
        lanes[idx[go]] = new[go]
        s[idx[go]] = 0.0

    def _update_ped_pose_fast(self) -> None:
        p = self.ped_path
        d = self._path_dir[p]
        f = self.ped_u / np.maximum(self._path_len[p], 1e-9)
        self.ped_xy = self._path_start[p] + f[:, None] * d
        self.ped_yaw = self._path_yaw[p] + np.where(self.ped_dir > 0, 0.0, np.pi)

    # ---- reference (per-agent) update: the exact original path, fast=False ------------------
    def _step_reference(self, dt: float, ego_xy: np.ndarray) -> None:
        if self.num_npcs:
            self._step_npcs(dt, ego_xy)
        if self.num_peds and len(self._paths):
            self.ped_u += self.ped_dir * self.ped_speed * dt
            length = self._path_len[self.ped_path]
            over, under = self.ped_u > length, self.ped_u < 0.0
            self.ped_u = np.clip(self.ped_u, 0.0, length)
            self.ped_dir[over | under] *= -1.0
            self._update_ped_pose()

    def _step_npcs(self, dt: float, ego_xy: np.ndarray) -> None:
        others = np.vstack([self.xy[self.active], ego_xy, self.ped_xy])
        c, s_ = np.cos(self.yaw), np.sin(self.yaw)
        rel = others[None, :, :] - self.xy[:, None, :]  # (npc, other, 2)
        ahead = rel[..., 0] * c[:, None] + rel[..., 1] * s_[:, None]
        lateral = -rel[..., 0] * s_[:, None] + rel[..., 1] * c[:, None]
        blocking = (ahead > 0.5) & (ahead < LOOKAHEAD_M) & (np.abs(lateral) < CORRIDOR_HALF_WIDTH_M)
        gap = np.where(blocking, ahead - NPC_LENGTH_M, np.inf).min(axis=1)
        safe = np.sqrt(2.0 * COMFORT_DECEL * np.clip(gap - MIN_GAP_M, 0.0, None))
        desired = np.minimum(self.target, safe)
        self.speed += np.clip(desired - self.speed, -MAX_DECEL * dt, MAX_ACCEL * dt)
        self.speed = np.clip(self.speed, 0.0, None)
        self.s += self.speed * dt
        self._advance_lanes()
        self.xy, self.yaw = self.table.pose(self.lane, self.s)

    def _advance_lanes(self) -> None:
        t = self.table
        for i in np.flatnonzero(self.active & (self.s >= t.length[self.lane])):
            nxt = self.world.lanes.lanes[self.lane[i]].successors
            if nxt:
                self.s[i] -= t.length[self.lane[i]]
                self.lane[i] = int(self._rng.choice(nxt))
            else:
                self._respawn(i)

    def _respawn(self, i: int) -> None:
        t = self.table
        lane = int(self._rng.choice(self.world.npc_source_lanes))
        start, _ = t.pose(np.array([lane]), np.array([0.0]))
        occupied = np.hypot(*(self.xy[self.active] - start[0]).T) if self.active.any() else []
        if np.any(np.asarray(occupied) < SPAWN_CLEARANCE_M):
            self.s[i] = t.length[self.lane[i]]  # wait at the lane end, try again next step
            self.speed[i] = 0.0
            return
        self.lane[i], self.s[i] = lane, 0.0

    def _update_ped_pose(self) -> None:
        # paths are straight two-point segments (sidewalk runs and crossings)
        a = self._path_start[self.ped_path]
        d = self._path_dir[self.ped_path]
        f = self.ped_u / np.maximum(self._path_len[self.ped_path], 1e-9)
        self.ped_xy = a + f[:, None] * d
        self.ped_yaw = np.arctan2(d[:, 1], d[:, 0]) + np.where(self.ped_dir > 0, 0.0, np.pi)
