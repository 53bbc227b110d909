"""Nearest obstacle in each ego's path, ahead and behind (evidence for the causal risk model).

For every ego and both directions of travel (front = along the heading, rear = against it) a
fan of ``mj_ray`` rays is cast horizontally at bumper height from the bumper: three parallel
rays (centre and both corners, so the whole car width is covered) plus two rays angled by
``FAN_DEG`` from the centre (obstacles a turning car reaches). The shortest hit is the
obstacle in that direction's path:

- ``distance_m``: gap from the bumper to the hit surface (``RANGE_M`` when nothing is hit);
- ``closing_mps``: (v_ego - v_obstacle) projected on the ray direction, positive when the gap
  shrinks (0 when nothing is hit); NPC cars and pedestrians are mocap bodies, so their
  velocity is the finite difference of their mocap positions between two calls;
- ``class``: ``OBSTACLE_CLASSES`` index: 0 none, 1 vehicle (NPC or the other ego),
  2 pedestrian, 3 static (poles, trees, bins, islands), 4 wall (buildings).

The ray origin is at the bumper and only the collidable geom groups (0, 1, 3) are tested,
so the car never sees itself, road meshes or decoration. A straight ray fan ignores the
path's curvature; the two angled rays are the cheap approximation of a turning path.
"""

from __future__ import annotations

import mujoco
import numpy as np

from crrl_mj.assets import vehicle as car
from crrl_mj.envs.sensors import geom_classes, step_fast
from crrl_mj.semantics import SemanticClass

OBSTACLE_CLASSES = ("none", "vehicle", "pedestrian", "static", "wall")
NONE, VEHICLE, PEDESTRIAN, STATIC, WALL = range(5)
#: Rays see this far (m); a miss reports this distance.
RANGE_M = 20.0
#: Ray height above the ground (m): above kerbs and sidewalks, below every car roof.
RAY_HEIGHT_M = 0.5
#: Angle of the two outer rays of the fan from the centre ray (deg).
FAN_DEG = 20.0
#: Collidable groups only: 0 (world primitives, NPCs, pedestrians) and 3 (car collision geoms).
_GEOMGROUP = np.array([1, 1, 0, 1, 0, 0], dtype=np.uint8)
DIRECTIONS = ("front", "rear")


def _class_table(model: mujoco.MjModel) -> np.ndarray:
    classes = geom_classes(model)
    out = np.full(model.ngeom, STATIC, dtype=np.int64)
    out[classes == SemanticClass.VEHICLE] = VEHICLE
    out[classes == SemanticClass.PEDESTRIAN] = PEDESTRIAN
    out[classes == SemanticClass.BUILDING] = WALL
    return out


class ObstacleSensor:
    """``measure(physics)`` -> (n_egos, 2, 3) array: [ego, front/rear, (distance_m, closing_mps,
    class)]. One instance per environment; call ``reset()`` at every episode start."""

    def __init__(self, model: mujoco.MjModel, fleet, *, fast: bool | None = None) -> None:
        self.fleet = fleet
        #: ``False`` (or ``CRRL_STEP_FAST=0``): :meth:`measure` is :meth:`measure_reference`
        self.fast = step_fast(fast)
        self._class = _class_table(model)
        self._geom_body = np.asarray(model.geom_bodyid).copy()
        self._body_mocap = np.asarray(model.body_mocapid).copy()
        # which ego (if any) each body belongs to, for the other ego's velocity
        self._body_ego = np.full(model.nbody, -1, dtype=np.int64)
        for k, c in enumerate(fleet.cars):
            self._body_ego[self._geom_body[c.geom_ids]] = k
        half = car.LENGTH_M / 2 + 0.05
        lat = car.WIDTH_M / 2 - 0.15
        # per ray: (along offset sign applied later, lateral offset, angle)
        a = np.radians(FAN_DEG)
        self._rays = [(half, 0.0, 0.0), (half, lat, 0.0), (half, -lat, 0.0), (half, 0.0, a), (half, 0.0, -a)]
        # the fan of every direction as flat per-ray constants, in the cast order (front rays,
        # then rear rays): the origins / directions of all rays of a step are computed in a
        # few numpy operations with the same IEEE operations, in the same order, as one ray at
        # a time (bit-identical; tests/envs/test_fast_paths.py)
        fan = [(sign, along, lateral, angle) for sign in (1.0, -1.0) for along, lateral, angle in self._rays]
        self._ray_along = np.array([sign * along for sign, along, _, _ in fan])
        self._ray_lateral = np.array([lateral for _, _, lateral, _ in fan])
        self._ray_base = np.array([0.0 if sign > 0 else np.pi for sign, _, _, _ in fan])
        self._ray_angle = np.array([angle for _, _, _, angle in fan])
        self._nfan = len(self._rays)
        self._prev_mocap: np.ndarray | None = None
        self._mocap_vel = np.zeros((model.nmocap, 3))
        self._geomid = np.zeros(1, dtype=np.int32)
        # fast path: this call's and the previous call's mocap positions; a velocity is only
        # computed for a mocap body a ray hit
        self._last_mocap: np.ndarray | None = None
        self._now_mocap: np.ndarray | None = None
        # fast path: the origins / directions of every ray live in two arrays written in place
        # each step, and the (3,) row view of every ray is made once; one tuple, so the arrays
        # and their views are only ever replaced together (state snapshots copy arrays, not it)
        n, nray = len(fleet.cars), len(fan)
        org, dirs = np.empty((n, nray, 3)), np.zeros((n, nray, 3))
        org[:, :, 2] = RAY_HEIGHT_M
        self._fan_buffers = (org, dirs, [[org[k, r] for r in range(nray)] for k in range(n)],
                             [[dirs[k, r] for r in range(nray)] for k in range(n)])
        self._zero3 = np.zeros(3)

    def reset(self) -> None:
        self._prev_mocap = None
        self._mocap_vel[:] = 0.0
        self._last_mocap = None
        self._now_mocap = None

    def _mocap_velocity(self, i: int, dt: float) -> np.ndarray:
        """Mocap body ``i``'s velocity as :meth:`_update_mocap_velocity` computes it (the same
        operations on its row: bit-identical), for the one body a ray hit."""
        prev = self._last_mocap
        if prev is None:
            return self._mocap_vel[i].copy()  # zeros: no previous call since the reset
        v = (self._now_mocap[i] - prev[i]) / dt
        if np.sqrt(np.add.reduce(v * v)) > 30.0:  # a parked or re-placed mocap body jumps
            v[:] = 0.0
        return v

    def _update_mocap_velocity(self, data, dt: float) -> None:
        pos = np.asarray(data.mocap_pos)
        if self._prev_mocap is not None and len(pos):
            v = (pos - self._prev_mocap) / dt
            # a parked or re-placed mocap body jumps: not a velocity
            v[np.linalg.norm(v, axis=1) > 30.0] = 0.0
            self._mocap_vel = v
        self._prev_mocap = pos.copy()

    def _ray_fans(self, pos: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Origins and unit directions (n_egos, 2 * rays, 3) of every ray of this step."""
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        along, lateral = self._ray_along, self._ray_lateral
        n = len(yaw)
        origins = np.empty((n, len(along), 3))
        origins[:, :, 0] = pos[:, 0:1] + along * c - lateral * s
        origins[:, :, 1] = pos[:, 1:2] + along * s + lateral * c
        origins[:, :, 2] = RAY_HEIGHT_M
        h = (yaw[:, None] + self._ray_base) + self._ray_angle
        dirs = np.zeros((n, len(along), 3))
        dirs[:, :, 0] = np.cos(h)
        dirs[:, :, 1] = np.sin(h)
        return origins, dirs

    def measure(self, physics, dt: float = 0.05, readout: tuple | None = None) -> np.ndarray:
        """This step's readings. ``readout``: the egos' (position, yaw, velocity) of the current
        state when the caller already has them (``CarFleet`` read-outs, same arrays)."""
        if not self.fast:
            return self.measure_reference(physics, dt)
        m, d = physics.model.ptr, physics.data.ptr
        mocap = d.mocap_pos
        self._last_mocap = self._now_mocap
        self._now_mocap = np.array(mocap) if len(mocap) else None
        fleet = self.fleet
        if readout is None:
            pos, yaw, vel = fleet.position(d), fleet.yaw(d), fleet.velocity(d)
        else:
            pos, yaw, vel = readout
        n = len(fleet.cars)
        # the same operations as _ray_fans, into the persistent arrays (z: 0.5 and 0 stay)
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        along, lateral = self._ray_along, self._ray_lateral
        org, dirs, org_rows, dir_rows = self._fan_buffers
        org[:, :, 0] = pos[:, 0:1] + along * c - lateral * s
        org[:, :, 1] = pos[:, 1:2] + along * s + lateral * c
        h = (yaw[:, None] + self._ray_base) + self._ray_angle
        dirs[:, :, 0] = np.cos(h)
        dirs[:, :, 1] = np.sin(h)
        nfan = self._nfan
        geom_body, body_ego, body_mocap, cls = self._geom_body, self._body_ego, self._body_mocap, self._class
        rows = []
        for k in range(n):
            body = fleet.cars[k].body_id
            org_k, dir_k = org_rows[k], dir_rows[k]
            for j in range(2):
                best, best_geom, best_ray = self._nearest_hit(m, d, org_k, dir_k, j * nfan, body)
                if best_geom < 0:
                    rows.append((RANGE_M, 0.0, NONE))
                    continue
                b = geom_body[best_geom]
                other = body_ego[b]
                if other >= 0:
                    v_obs = vel[other]
                elif body_mocap[b] >= 0:
                    v_obs = self._mocap_velocity(int(body_mocap[b]), dt)
                else:
                    v_obs = self._zero3
                closing = float(np.dot(vel[k] - v_obs, dir_k[best_ray]))
                rows.append((best, closing, cls[best_geom]))
        return np.array(rows, dtype=np.float64).reshape(n, 2, 3)

    def _nearest_hit(self, m, d, org_k, dir_k, first: int, body: int) -> tuple[float, int, int]:
        """(distance, geom id, ray index) of the nearest hit among one fan's rays
        ``first .. first + nfan - 1``; ``(RANGE_M, -1, -1)`` when none hits within range."""
        gid, ray = self._geomid, mujoco.mj_ray
        best, best_geom, best_ray = RANGE_M, -1, -1
        for r in range(first, first + self._nfan):
            dist = ray(m, d, org_k[r], dir_k[r], _GEOMGROUP, 1, body, gid)
            if 0.0 <= dist < best:
                best, best_geom, best_ray = dist, int(gid[0]), r
        return best, best_geom, best_ray

    def measure_reference(self, physics, dt: float = 0.05) -> np.ndarray:
        """The reference form of :meth:`measure` (every mocap velocity each call)."""
        m, d = physics.model.ptr, physics.data.ptr
        self._update_mocap_velocity(d, dt)
        fleet = self.fleet
        pos = fleet.position(d)
        yaw = fleet.yaw(d)
        vel = fleet.velocity(d)
        n = len(fleet.cars)
        out = np.zeros((n, 2, 3))
        origins, dirs = self._ray_fans(pos, yaw)
        nfan = self._nfan
        for k in range(n):
            body = fleet.cars[k].body_id
            org_k, dir_k = origins[k], dirs[k]
            for j in range(2):
                best, best_geom, best_ray = self._nearest_hit(m, d, org_k, dir_k, j * nfan, body)
                if best_geom < 0:
                    out[k, j] = (RANGE_M, 0.0, NONE)
                    continue
                b = self._geom_body[best_geom]
                other = self._body_ego[b]
                if other >= 0:
                    v_obs = vel[other]
                elif self._body_mocap[b] >= 0:
                    v_obs = self._mocap_vel[self._body_mocap[b]]
                else:
                    v_obs = np.zeros(3)
                closing = float(np.dot(vel[k] - v_obs, dir_k[best_ray]))
                out[k, j] = (best, closing, self._class[best_geom])
        return out
