"""What is right beside each ego's footprint, from the poses the simulator already knows
(evidence of the causal risk model; no rays).

The obstacle rays (``crrl_mj.envs.obstacles``) look ahead of the bumpers in a +-20 deg fan:
a pedestrian beside a front corner or a pole at a rear wheel is invisible to them, yet the
car's front corner sweeps into it as soon as it moves forward with some steer. This sensor
measures, for each ego and each half of its footprint (front half: from the centre to the
front bumper, rear half: to the rear bumper, both the full width), the gap to the nearest

- NPC car (oriented rectangle, ``NPC_HALF_SIZE``) or the other ego (``LENGTH_M`` x ``WIDTH_M``),
- pedestrian (circle of ``PEDESTRIAN_RADIUS_M``),
- static prop (the collidable world geoms that reach bumper height: cylinders as circles,
  boxes as oriented rectangles; the class is ``static`` or ``wall`` as for the rays),

exactly (rectangle-rectangle distance = the least vertex-to-rectangle distance of either
rectangle; 0 when they overlap), within ``RANGE_M``. Rows front / rear half, columns
(gap_m, closing_mps, class): ``RANGE_M``-or-more gaps read as nothing (``MISS_M``, class
``none``, closing 0), like a ray miss; ``closing_mps`` is the gap's shrink rate since the
previous step (0 at a reset or when the nearest party changes class).

``contact_moving``: the ego's contact this step is with a vehicle (``collision_with`` code 1)
and the nearest vehicle is within ``CONTACT_GAP_M`` and moving faster than
``MOVING_SPEED_MPS``: a passing car that grazes a stopped ego is usually gone 1 s later,
while a contact with a parked car, a prop or a pedestrian leaning on the car persists.

Only egos below ``ACTIVE_BELOW_KMH`` are measured (parking-sensor style; faster ones read
nothing). Cost: a per-axis reach test on the moving parties, the static props from a cache
rebuilt when the ego has moved 1 m, then the exact gaps of the few near ones in plain Python
(numpy's per-call overhead made two vectorised versions 4-8x slower here); 37-50 us of CPU per
env step in scripted rollouts (``python benchmarks/bench_causal.py proximity=...``).

Known limitation: the halves meet at the car's centre, so a party touching the front bumper is
L/2 = 2.25 m from the rear half and is reported there too (unless the rear rays see something
nearer); logs and runtime share the rule.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from crrl_mj.assets import vehicle as car
from crrl_mj.assets.scene import NPC_HALF_SIZE, PEDESTRIAN_RADIUS_M
from crrl_mj.envs.obstacles import _GEOMGROUP, NONE, PEDESTRIAN, STATIC, VEHICLE, WALL, _class_table

#: Parties farther than this from a footprint half are not reported (m).
RANGE_M = 3.0
#: The gap reported when nothing is within ``RANGE_M`` (the obstacle rays' miss value).
MISS_M = 20.0
#: A vehicle this close counts as the contact party (m) ...
CONTACT_GAP_M = 0.3
#: ... and as moving above this speed (m/s).
MOVING_SPEED_MPS = 1.0
#: The sensor reads only below this ego speed (km/h), like parking sensors: the risk model is
#: asked while a recovery runs (very slow cars), and the log rows it learns from carry the
#: same rule, so most driving steps cost nothing.
ACTIVE_BELOW_KMH = 10.0
#: Only world geoms spanning this height band reach a car body (m): kerbs and slabs do not.
BODY_BAND_M = (0.3, 1.2)
_CAP_CLOSING = 30.0
#: The static-prop candidate list is rebuilt when an ego has moved this far (m).
_CACHE_MOVE_M = 1.0
_BOX, _CYLINDER, _SPHERE, _CAPSULE = (int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CYLINDER),
                                      int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE))


def static_props(model: mujoco.MjModel, data: mujoco.MjData, exclude_geoms=()) -> tuple[np.ndarray, ...]:
    """The collidable, non-mocap world geoms at car-body height, as
    (rect_centre (R, 2), rect_yaw (R,), rect_half (R, 2), rect_class (R,),
    circle_centre (C, 2), circle_radius (C,), circle_class (C,))."""
    classes = _class_table(model)
    group_ok = _GEOMGROUP[np.clip(np.asarray(model.geom_group), 0, 5)] == 1
    mocap = np.asarray(model.body_mocapid)[np.asarray(model.geom_bodyid)] >= 0
    keep = group_ok & ~mocap & np.isin(classes, (STATIC, WALL)) & (np.asarray(model.geom_contype) != 0)
    keep[list(exclude_geoms)] = False
    rects, circles = [], []
    for g in np.flatnonzero(keep):
        gtype = int(model.geom_type[g])
        pos = np.asarray(data.geom_xpos[g])
        size = np.asarray(model.geom_size[g])
        mat = np.asarray(data.geom_xmat[g]).reshape(3, 3)
        if gtype == _BOX:
            half_z = float(np.abs(mat[2]) @ size)
            if pos[2] + half_z < BODY_BAND_M[0] or pos[2] - half_z > BODY_BAND_M[1]:
                continue
            # the box's footprint: its two axes closest to horizontal (z-up boxes in the scenes)
            yaw = float(np.arctan2(mat[1, 0], mat[0, 0]))
            rects.append((pos[0], pos[1], yaw, size[0], size[1], classes[g]))
        elif gtype in (_CYLINDER, _CAPSULE, _SPHERE):
            half_z = size[0] if gtype == _SPHERE else size[1] + (size[0] if gtype == _CAPSULE else 0.0)
            if pos[2] + half_z < BODY_BAND_M[0] or pos[2] - half_z > BODY_BAND_M[1]:
                continue
            circles.append((pos[0], pos[1], size[0], classes[g]))
    r = np.array(rects, dtype=float).reshape(-1, 6)
    c = np.array(circles, dtype=float).reshape(-1, 4)
    return (r[:, :2].copy(), r[:, 2].copy(), r[:, 3:5].copy(), r[:, 5].astype(np.int64),
            c[:, :2].copy(), c[:, 2].copy(), c[:, 3].astype(np.int64))


_HALF_L, _HALF_W = car.LENGTH_M / 2.0, car.WIDTH_M / 2.0


class ProximitySensor:
    """``measure(physics, traffic, party)`` -> ((n_egos, 2, 3) [ego, front/rear half,
    (gap_m, closing_mps, class)], (n_egos,) contact_moving). One instance per environment;
    ``reset()`` at every episode start.

    Every party is a rectangle grown by a radius (static boxes; static circles and
    pedestrians as zero-size rectangles with a radius; NPC cars; the other ego); a step keeps
    those within reach of a slow ego (static props from a cache) and measures them exactly."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, fleet, n_npc: int, n_ped: int) -> None:
        self.fleet = fleet
        ego_geoms = [g for c in fleet.cars for g in np.asarray(c.geom_ids).tolist()]
        r_xy, r_yaw, r_half, r_cls, c_xy, c_r, c_cls = static_props(model, data, ego_geoms)
        n = len(fleet.cars)
        self.n_static = ns = len(r_xy) + len(c_xy)
        self.n_npc, self.n_ped, self.n_ego = n_npc, n_ped, n
        self._xy = np.concatenate((r_xy, c_xy, np.zeros((n_npc + n_ped + n, 2))))
        self._yaw = np.concatenate((r_yaw, np.zeros(len(c_xy) + n_npc + n_ped + n)))
        self._half = np.concatenate((r_half, np.zeros((len(c_xy), 2)), np.tile(NPC_HALF_SIZE[:2], (n_npc, 1)),
                                     np.zeros((n_ped, 2)), np.tile((_HALF_L, _HALF_W), (n, 1))))
        self._radius = np.concatenate((np.zeros(len(r_xy)), c_r, np.zeros(n_npc),
                                       np.full(n_ped, PEDESTRIAN_RADIUS_M), np.zeros(n)))
        self._cls = np.concatenate((r_cls, c_cls, np.full(n_npc, VEHICLE), np.full(n_ped, PEDESTRIAN),
                                    np.full(n, VEHICLE))).astype(float)
        ego_bound = float(np.hypot(_HALF_L, _HALF_W))
        bound = np.hypot(self._half[:, 0], self._half[:, 1]) + self._radius
        #: centre distance within which a party can be within RANGE_M of a footprint half
        self._reach = (RANGE_M + ego_bound + bound)[:, None]
        self._static_rows = [(float(x), float(y), float(a), float(hx), float(hy), float(r), float(c), 0, j)
                             for j, ((x, y), a, (hx, hy), r, c) in enumerate(zip(
                                 self._xy[:ns].tolist(), self._yaw[:ns].tolist(), self._half[:ns].tolist(),
                                 self._radius[:ns].tolist(), self._cls[:ns].tolist(), strict=True))]
        #: centre offset (per axis) within which an NPC / pedestrian / ego can be in range
        self._reach_kind = (RANGE_M + ego_bound + float(np.hypot(*NPC_HALF_SIZE[:2])),
                            RANGE_M + ego_bound + PEDESTRIAN_RADIUS_M, RANGE_M + 2 * ego_bound)
        self._prev_gap = np.full((n, 2), MISS_M)
        self._prev_cls = np.zeros((n, 2))
        self._cache: dict[int, tuple] = {}

    def reset(self) -> None:
        self._prev_gap[:] = MISS_M
        self._cache.clear()

    def _statics_near(self, pos: np.ndarray) -> np.ndarray:
        """Indices of the static props within reach of any ego, cached until an ego moves
        more than ``_CACHE_MOVE_M`` (the props never move)."""
        if self._cache_pos is None or np.abs(pos - self._cache_pos).max() > _CACHE_MOVE_M:
            ns = self.n_static
            d = np.hypot(self._xy[:ns, None, 0] - pos[:, 0], self._xy[:ns, None, 1] - pos[:, 1])
            self._cache = np.flatnonzero((d < self._reach[:ns] + 2 * _CACHE_MOVE_M).any(axis=1))
            self._cache_pos = pos.copy()
        return self._cache

    def _statics_near(self, k: int, px: float, py: float) -> list[tuple]:
        """The static props within reach of ego ``k``, cached until it moves more than
        ``_CACHE_MOVE_M`` (the props never move)."""
        cached = self._cache.get(k)
        if cached is None or abs(px - cached[0]) > _CACHE_MOVE_M or abs(py - cached[1]) > _CACHE_MOVE_M:
            ns = self.n_static
            dist = np.hypot(self._xy[:ns, 0] - px, self._xy[:ns, 1] - py)
            rows = np.flatnonzero(dist < self._reach[:ns, 0] + 2 * _CACHE_MOVE_M).tolist()
            cached = self._cache[k] = (px, py, [self._static_rows[j] for j in rows])
        return cached[2]

    def measure(self, physics, traffic, party, dt: float = 0.05, speed_kmh=None,
                readout: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One step's readings. ``speed_kmh`` (per ego): egos at ``ACTIVE_BELOW_KMH`` or
        faster read nothing (like parking sensors); ``None`` measures every ego. ``readout``:
        the egos' (position array, yaw list, velocity array) of the current state when the
        caller already has them (the ``CarFleet`` read-outs, same numbers)."""
        n = self.n_ego
        out = np.zeros((n, 2, 3))
        out[:, :, 0] = MISS_M
        moving = np.zeros(n, dtype=bool)
        egos = list(range(n)) if speed_kmh is None else [k for k in range(n) if speed_kmh[k] < ACTIVE_BELOW_KMH]
        if not egos:
            self._prev_gap[:] = MISS_M
            return out, moving
        d = physics.data.ptr if hasattr(physics.data, "ptr") else physics.data
        fleet = self.fleet
        if readout is None:
            pos_l = fleet.position(d)[:, :2].tolist()
            yaw_l = fleet.yaw(d).tolist()
            vel = None
        else:
            pos, yaw_l, vel = readout
            pos_l = pos[:, :2].tolist()
        npc_xy, npc_yaw, npc_on = traffic.xy.tolist(), traffic.yaw.tolist(), traffic.active.tolist()
        ped_xy = traffic.ped_xy.tolist()
        npc_hx, npc_hy = NPC_HALF_SIZE[0], NPC_HALF_SIZE[1]
        reach_npc, reach_ped, reach_ego = self._reach_kind
        for k in egos:
            px, py = pos_l[k]
            # rows: (x, y, yaw, hx, hy, radius, class, kind, index); kind 0 static, 1 NPC, 2 pedestrian, 3 ego
            rows = list(self._statics_near(k, px, py))
            for j, (x, y) in enumerate(npc_xy):
                if npc_on[j] and abs(x - px) < reach_npc and abs(y - py) < reach_npc:
                    rows.append((x, y, npc_yaw[j], npc_hx, npc_hy, 0.0, VEHICLE, 1, j))
            for j, (x, y) in enumerate(ped_xy):
                if abs(x - px) < reach_ped and abs(y - py) < reach_ped:
                    rows.append((x, y, 0.0, 0.0, 0.0, PEDESTRIAN_RADIUS_M, PEDESTRIAN, 2, j))
            for j in range(n):
                x, y = pos_l[j]
                if j != k and abs(x - px) < reach_ego and abs(y - py) < reach_ego:
                    rows.append((x, y, yaw_l[j], _HALF_L, _HALF_W, 0.0, VEHICLE, 3, j))
            if not rows:
                continue
            gaps = _gaps_to_halves(px, py, math.cos(yaw_l[k]), math.sin(yaw_l[k]), rows)
            for h in (0, 1):
                j = min(range(len(gaps)), key=lambda i, h=h: gaps[i][h])
                if gaps[j][h] < RANGE_M:
                    out[k, h, 0] = gaps[j][h]
                    out[k, h, 2] = rows[j][6]
            if party[k] == 1:  # the contact party: the nearest vehicle within CONTACT_GAP_M
                veh = [(min(gp), row[7], row[8]) for gp, row in zip(gaps, rows, strict=True) if row[7] in (1, 3)]
                if veh:
                    g_min, kind, j = min(veh)
                    if g_min < CONTACT_GAP_M:
                        if kind == 1:
                            speed = float(traffic.speed[j])
                        else:
                            vx, vy = (fleet.velocity(d) if vel is None else vel)[j, :2].tolist()
                            speed = math.hypot(vx, vy)
                        moving[k] = speed > MOVING_SPEED_MPS
        # closing: the gap's shrink rate since the last step, same party class
        same = (out[:, :, 2] == self._prev_cls) & (out[:, :, 2] != NONE) & (self._prev_gap < MISS_M)
        if same.any():
            out[:, :, 1] = np.where(same, np.clip((self._prev_gap - out[:, :, 0]) / dt, -_CAP_CLOSING, _CAP_CLOSING), 0.0)
        self._prev_gap = out[:, :, 0].copy()
        self._prev_cls = out[:, :, 2].copy()
        return out, moving


def _gaps_to_halves(px, py, c, s, rows) -> list[tuple[float, float]]:
    """(front-half gap, rear-half gap) of one ego (centre px, py; heading cos c, sin s) to
    each obstacle row (x, y, yaw, half_x, half_y, radius, ...), in plain Python: the few near
    parties cost less this way than numpy's per-call overhead."""
    hl, hw = _HALF_L, _HALF_W
    hypot = math.hypot
    out = []
    for ox, oy, oyaw, hx, hy, r, *_ in rows:
        dx, dy = ox - px, oy - py
        lx, ly = dx * c + dy * s, dy * c - dx * s  # obstacle centre in the ego frame
        if hx == 0.0 and hy == 0.0:
            corners = ((lx, ly),)
        else:
            co, so = math.cos(oyaw), math.sin(oyaw)
            rc, rs = co * c + so * s, so * c - co * s  # obstacle heading in the ego frame
            ax, ay, bx, by = hx * rc, hx * rs, -hy * rs, hy * rc
            corners = ((lx + ax + bx, ly + ay + by), (lx + ax - bx, ly + ay - by),
                       (lx - ax + bx, ly - ay + by), (lx - ax - bx, ly - ay - by))
        gf = gr = math.inf
        for x, y in corners:
            ey = abs(y) - hw
            ey = ey if ey > 0.0 else 0.0
            ef = -x if x < 0.0 else (x - hl if x > hl else 0.0)
            er = x if x > 0.0 else (-hl - x if x < -hl else 0.0)
            gf = min(gf, hypot(ef, ey))
            gr = min(gr, hypot(er, ey))
        if hx != 0.0 or hy != 0.0:
            # the halves' six corners in the obstacle frame (front: x = hl, 0; rear: 0, -hl)
            g6 = []
            for ex in (hl, 0.0, -hl):
                for ey_ in (hw, -hw):
                    qx, qy = ex - lx, ey_ - ly
                    ux, uy = abs(qx * rc + qy * rs) - hx, abs(qy * rc - qx * rs) - hy
                    g6.append(hypot(ux if ux > 0.0 else 0.0, uy if uy > 0.0 else 0.0))
            gf = min(gf, g6[0], g6[1], g6[2], g6[3])
            gr = min(gr, g6[2], g6[3], g6[4], g6[5])
            # crossing rectangles with no vertex inside the other: the centre inside = overlap
            if abs(ly) <= hw and -hl <= lx <= hl:
                if lx >= 0.0:
                    gf = 0.0
                if lx <= 0.0:
                    gr = 0.0
        gf, gr = gf - r, gr - r
        out.append((gf if gf > 0.0 else 0.0, gr if gr > 0.0 else 0.0))
    return out
