"""A privileged scripted expert: lane following that plans around what the simulator knows.

The lane follower the drivers were cloned from (``crrl_mj.envs.drivers.LaneFollower`` with
``crrl_mj.perception.collect.yield_action``) slows only for cars and pedestrians inside a
straight 2.5 m corridor along its heading, 12 m deep; it never looks along a curve, never
yields to crossing traffic and never steers around anything, and it "slows" with a throttle
>= 0, which only coasts (~0.5 m/s^2; braking needs a negative throttle). It collides 0.42 /
2.17 / 1.55 times per ego episode on straight / roundabout / T-junction (``python
benchmarks/bench_driver.py --expert yield_action --episodes 20``, seeds 1000-1019) and a
clone of it cannot do better (issue 13). This expert: 0.00 / 0.70 / 0.15 (``--expert safe``).

:class:`SafeExpert` uses simulator truth (read only): the lane graph, every NPC car's lane,
arc length and speed, every pedestrian's position, heading and speed, the other ego's
position and velocity, and the static world geoms at car-body height
(``crrl_mj.envs.proximity.static_props``: poles, bins, buildings, walls). Each control step,
for each ego:

1. **Path**: the lane centre line ahead (``PATH_M``, successors as the lane follower takes
   them), shifted laterally by an offset ``d``. ``d`` is the smallest of ``OFFSETS_M`` (0
   first, then the side it already uses) for which the shifted path is clear of static geoms
   (car footprint plus ``STATIC_MARGIN_M``) over ``AVOID_M`` ahead, stays within
   ``ROAD_LIMIT_M`` of a lane (the env's off-road test is 2 m), has no car outside the ego's
   lane near it within ``PASS_CLEAR_M`` (oncoming traffic) and whose speed plan (2.) moves:
   the expert steers around a prop in its lane where the road has room. Otherwise it keeps
   ``d = 0`` and the speed plan stops it before the prop until the way round is free.
2. **Speed plan**: for each candidate speed of ``SPEEDS_KMH`` it predicts, every ``DT_S``
   over ``HORIZON_S``, the ego moving along the path (accelerating / braking towards the
   candidate at ``ACCEL`` / ``DECEL``), the NPC cars along their lanes at constant speed
   (into every successor lane at a lane end: the traffic picks one at random), pedestrians
   straight on at constant velocity, the other ego at its velocity, and the static geoms. The
   bodies are three circles each (cars) or one (pedestrians, poles). A candidate *conflicts*
   at the first sample where a party comes within the summed radii plus a margin (car
   ``CAR_MARGIN_M``, pedestrian ``PED_MARGIN_M``) while closing in and not behind the ego
   (a car coming from behind is that car's to avoid: the NPCs brake for what is ahead of
   them). The expert takes the fastest conflict-free candidate; when every candidate
   conflicts, the one whose first conflict is latest (on ties, the one whose predicted bodies
   overlap least). This one rule
   keeps a gap to cars ahead (a) along curves, yields to pedestrians in or about to enter the
   path (b), stops before what it cannot pass (c) and waits for crossing or circulating
   traffic at the T-junction and the roundabout (d).
3. **Priority between the egos**: V1 counts a conflict with V2 only where V2 is ahead of it
   (it keeps its gap and does not run into V2, but does not wait for a crossing V2); V2
   yields to V1 wherever V1 is, also from behind (it does not merge in front of V1), so the
   two never wait for each other.

Steering is the lane follower's pure pursuit towards the shifted path's lookahead point.
The expert is deterministic and keeps one piece of state per ego (the last offset, so it does
not flip sides mid-manoeuvre); :meth:`SafeExpert.reset` clears it at an episode start.
"""

from __future__ import annotations

import numpy as np

from crrl_mj.assets import vehicle as car
from crrl_mj.assets.scene import NPC_HALF_SIZE, PEDESTRIAN_RADIUS_M

EGO_NAMES = ("v1", "v2")
#: Candidate speeds (km/h), fastest first; the first is the lane follower's target speed.
SPEEDS_KMH = (20.0, 16.0, 12.0, 8.0, 4.0, 0.0)
#: Prediction horizon and sampling step (s).
HORIZON_S = 3.5
DT_S = 0.2
#: Assumed acceleration / braking of the ego towards a candidate speed (m/s^2) and the delay
#: before braking bites (s). Measured: the drive reaches 9 km/h in 1 s from rest; a zero
#: or small positive throttle only coasts (~0.5 m/s^2: the drive brakes with
#: ``REGEN_FRACTION`` of its torque), a negative one brakes with the full torque (~2.5
#: m/s^2) once the blended command (``COMMAND_BLEND``) has crossed zero (~0.3 s).
ACCEL = 2.0
DECEL = 2.0
BRAKE_DELAY_S = 0.3
#: Above the planned speed by more than this (km/h) the expert brakes (negative throttle,
#: proportional, full at ``BRAKE_FULL_KMH``); below it, throttle = planned speed / 24 km/h.
BRAKE_ABOVE_KMH = 1.0
BRAKE_FULL_KMH = 4.0
#: Clearance margins added to the summed body radii (m).
CAR_MARGIN_M = 0.5
PED_MARGIN_M = 0.8
STATIC_MARGIN_M = 0.3
#: Lateral offsets tried for steering around static geoms (m, left positive), in order.
OFFSETS_M = (0.0, 0.6, -0.6, 1.2, -1.2, 1.8, -1.8, 2.4, -2.4, 3.0, -3.0)
#: Steering around a prop needs the other lane free of cars this far ahead (m; > ``PATH_M``).
PASS_CLEAR_M = 45.0
#: Depth of the avoidance check and of the path (m).
AVOID_M = 20.0
PATH_M = 30.0
#: The shifted path must stay this close to some lane's centre line (m).
ROAD_LIMIT_M = 1.7
#: Parties farther than this from the ego are not predicted (m).
REACH_M = 50.0
#: Pure-pursuit lookahead (m), as the lane follower's.
LOOKAHEAD_M = 6.0
#: Body model: circles along each car's axis (m from the centre) and their radius.
_CAR_CIRCLES = np.array([-1.5, 0.0, 1.5])
_EGO_RADIUS = car.WIDTH_M / 2 + 0.05
_NPC_RADIUS = NPC_HALF_SIZE[1] + 0.05
_KMH_PER_THROTTLE = car.MAX_THROTTLE * car.FORWARD_TOP_SPEED_KMH


def _rect_distance(points: np.ndarray, centre: np.ndarray, yaw: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Distance (..., R) from points (..., 2) to R oriented rectangles (0 inside)."""
    rel = points[..., None, :] - centre
    c, s = np.cos(yaw), np.sin(yaw)
    lx = np.abs(rel[..., 0] * c + rel[..., 1] * s) - half[:, 0]
    ly = np.abs(-rel[..., 0] * s + rel[..., 1] * c) - half[:, 1]
    return np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))


class SafeExpert:
    """The privileged expert for both egos of one environment (see the module docstring).

    ``SafeExpert.for_env(env)`` takes a ``crrl_mj.envs.load`` environment (its ``task`` and
    ``physics``); ``act(raw_obs)`` returns the (2, 2) (steer, throttle) action of both egos,
    ``act_one(raw_obs, k)`` ego ``k``'s. ``last_plan[k]`` says what the last call chose
    (offset, speed, whether every candidate conflicted).
    """

    def __init__(self, task, physics, *, target_speed_kmh: float = SPEEDS_KMH[0]) -> None:
        from crrl_mj.envs.drivers import LaneFollower
        from crrl_mj.envs.proximity import static_props

        self.task = task
        self.lanes = task.world.lanes
        self.traffic = task.traffic
        self._pursuit = [LaneFollower(self.lanes, v, lookahead_m=LOOKAHEAD_M) for v in EGO_NAMES]
        speeds = [min(v, target_speed_kmh) for v in SPEEDS_KMH]
        self.speeds_mps = np.array(sorted(set(speeds), reverse=True)) / 3.6
        r_xy, r_yaw, r_half, _, c_xy, c_r, _ = static_props(physics.model.ptr, physics.data.ptr)
        self._rect = (r_xy, r_yaw, r_half)
        self._circ = (c_xy, c_r)
        self._times = np.arange(1, int(round(HORIZON_S / DT_S)) + 1) * DT_S
        table = self.traffic.table
        self._succ = [list(ln.successors) for ln in self.lanes.lanes]
        self._table = table
        self.reset()

    @classmethod
    def for_env(cls, env, **kwargs) -> SafeExpert:
        return cls(env.task, env.physics, **kwargs)

    def reset(self) -> None:
        self._offset = [0.0, 0.0]
        self.last_plan: list[dict] = [{}, {}]

    # ------------------------------------------------------------------ geometry
    def _path(self, xy: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Centre-line points, headings and arc lengths (from the ego's projection) ahead,
        every 0.5 m up to ``PATH_M``, plus the ego's signed lateral offset (left positive)."""
        q = self.lanes.query(xy, yaw)
        lane = self.lanes.lanes[int(q.lane_id)]
        s0 = float(self.lanes.s_of[int(q.waypoint)])
        pts, hdg = [], []
        want = np.arange(0.0, PATH_M + 1e-9, 0.5)
        base = 0.0  # arc length of the current lane's start relative to the ego
        s_start = s0
        remaining = want
        while len(remaining):
            local = s_start + remaining - base
            inside = local <= lane.length
            if inside.any():
                p, h = lane.pose_at(local[inside])
                pts.append(p)
                hdg.append(h)
            remaining = remaining[~inside]
            if not len(remaining) or not lane.successors:
                break
            base += lane.length - s_start
            s_start = 0.0
            lane = self.lanes.lanes[lane.successors[0]]
        p = np.concatenate(pts) if pts else np.asarray(xy, float)[None, :2]
        h = np.concatenate(hdg) if hdg else np.array([yaw])
        if len(p) < len(want):  # a dead end: the path stops there
            n = len(p)
            p = np.concatenate([p, np.repeat(p[-1:], len(want) - n, axis=0)])
            h = np.concatenate([h, np.repeat(h[-1:], len(want) - n)])
        return p, h, want, float(q.lateral_offset_m)

    def _static_gap(self, points: np.ndarray) -> np.ndarray:
        """Clearance (...,) of points (..., 2) from every static geom (edge distance)."""
        gap = np.full(points.shape[:-1], np.inf)
        r_xy, r_yaw, r_half = self._rect
        if len(r_xy):
            gap = np.minimum(gap, _rect_distance(points, r_xy, r_yaw, r_half).min(axis=-1))
        c_xy, c_r = self._circ
        if len(c_xy):
            d = np.linalg.norm(points[..., None, :] - c_xy, axis=-1) - c_r
            gap = np.minimum(gap, d.min(axis=-1))
        return gap

    def _near_static(self, xy: np.ndarray) -> None:
        """Restrict the static geoms to those that can matter within ``PATH_M`` (cached)."""
        r_xy, r_yaw, r_half = self._all_rect
        reach = PATH_M + 5.0
        keep = np.linalg.norm(r_xy - xy, axis=1) - np.hypot(r_half[:, 0], r_half[:, 1]) < reach
        self._rect = (r_xy[keep], r_yaw[keep], r_half[keep])
        c_xy, c_r = self._all_circ
        keep = np.linalg.norm(c_xy - xy, axis=1) - c_r < reach
        self._circ = (c_xy[keep], c_r[keep])

    def _body(self, centre: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """Circle centres (..., 3, 2) of a car body at ``centre`` (..., 2) facing ``heading`` (...)."""
        u = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
        return centre[..., None, :] + _CAR_CIRCLES[:, None] * u[..., None, :]

    # ------------------------------------------------------------------ prediction
    def _npc_bodies(self) -> tuple[np.ndarray, np.ndarray]:
        """(G, T, 3, 2) predicted body circles of the active NPC cars (a copy per successor
        lane for a car that reaches its lane end within the horizon) and (G, 3, 2) now."""
        t = self.traffic
        idx = np.flatnonzero(t.active)
        if not len(idx):
            return np.zeros((0, len(self._times), 3, 2)), np.zeros((0, 3, 2))
        lane, s, v = t.lane[idx], t.s[idx], t.speed[idx]
        length = self._table.length[lane]
        reach = s + v * self._times[-1] > length
        rows = [(int(ln), float(si), float(vi), -1) for ln, si, vi in zip(lane, s, v, strict=True)]
        for j in np.flatnonzero(reach):
            for nxt in self._succ[int(lane[j])][1:]:
                rows.append((int(lane[j]), float(s[j]), float(v[j]), int(nxt)))
            if self._succ[int(lane[j])]:
                rows[j] = (rows[j][0], rows[j][1], rows[j][2], self._succ[int(lane[j])][0])
        g_lane = np.array([r[0] for r in rows])
        g_s = np.array([r[1] for r in rows])
        g_v = np.array([r[2] for r in rows])
        g_next = np.array([r[3] for r in rows])
        sp = g_s[:, None] + g_v[:, None] * self._times[None, :]  # (G, T)
        L = self._table.length[g_lane][:, None]
        over = (sp > L) & (g_next[:, None] >= 0)
        lane_t = np.where(over, np.maximum(g_next, 0)[:, None], g_lane[:, None])
        s_t = np.where(over, sp - L, np.minimum(sp, L))
        xy, hdg = self._table.pose(lane_t.ravel(), s_t.ravel())
        xy = xy.reshape(*sp.shape, 2)
        hdg = hdg.reshape(sp.shape)
        now_xy, now_h = self._table.pose(g_lane, np.minimum(g_s, self._table.length[g_lane]))
        return self._body(xy, hdg), self._body(now_xy, now_h)

    def _ego_profile(self, speed_now: float) -> np.ndarray:
        """(C, T) distance travelled by the ego for each candidate speed."""
        out = np.zeros((len(self.speeds_mps), len(self._times)))
        for c, target in enumerate(self.speeds_mps):
            v, s = speed_now, 0.0
            for i in range(len(self._times)):
                if target < v and self._times[i] <= BRAKE_DELAY_S + 1e-9:
                    s += v * DT_S
                    out[c, i] = s
                    continue
                a = ACCEL if target > v else -DECEL
                v_new = min(v + a * DT_S, target) if a > 0 else max(v + a * DT_S, target)
                s += 0.5 * (v + v_new) * DT_S
                v = v_new
                out[c, i] = s
        return out

    # ------------------------------------------------------------------ policy
    def act(self, raw_obs) -> np.ndarray:
        return np.stack([self.act_one(raw_obs, k) for k in range(len(EGO_NAMES))])

    def act_one(self, raw_obs, k: int) -> np.ndarray:
        me = EGO_NAMES[k]
        xy = np.asarray(raw_obs[f"{me}/position"], float)[:2]
        yaw = float(raw_obs[f"{me}/yaw"])
        vel = np.asarray(raw_obs[f"{me}/velocity"], float)[:2]
        forward_kmh = float(vel @ np.array([np.cos(yaw), np.sin(yaw)])) * 3.6  # signed
        speed_now = max(forward_kmh, 0.0) / 3.6
        applied = float(np.asarray(raw_obs[f"{me}/controls"])[1])
        if not hasattr(self, "_all_rect"):
            self._all_rect, self._all_circ = self._rect, self._circ
        self._near_static(xy)
        pts, hdg, s_path, lat0 = self._path(xy, yaw)
        normal = np.stack([-np.sin(hdg), np.cos(hdg)], axis=-1)

        # ---- 1. lateral offset around static geoms
        order = sorted(OFFSETS_M, key=lambda d: (abs(d), -np.sign(d) * np.sign(self._offset[k])))
        check = (s_path >= 2.0) & (s_path <= AVOID_M)
        chosen, plan = 0.0, None
        for d in order:
            shifted = pts[check] + d * normal[check]
            if d != 0.0:
                if np.any(self.lanes.query(shifted).distance_m > ROAD_LIMIT_M):
                    continue
                if not self._side_clear(raw_obs, k, pts, normal, d):
                    continue
            gap = self._static_gap(self._body(shifted, hdg[check])) - _EGO_RADIUS
            if gap.min() <= STATIC_MARGIN_M:
                continue
            if d == 0.0:  # the lane is free of static geoms: no manoeuvre
                break
            plan = self._plan(raw_obs, k, xy, yaw, speed_now, pts, hdg, s_path, normal, lat0, d)
            if not plan[1] and plan[0] > 0.0:
                chosen = d
                break
            # that way round is not passable now: try the next; none: wait in the lane, where
            # the plan stops before the prop and leaves the other lane to the others
            plan = None
        if plan is None:
            plan = self._plan(raw_obs, k, xy, yaw, speed_now, pts, hdg, s_path, normal, lat0, 0.0)
        self._offset[k] = chosen
        speed, blocked = plan

        # ---- steering: pure pursuit towards the shifted path's lookahead point
        i_look = min(int(np.searchsorted(s_path, LOOKAHEAD_M)), len(s_path) - 1)
        look = pts[i_look] + chosen * normal[i_look]
        steer = self._pursuit[k]._pursuit_steer(xy, yaw, look)
        self.last_plan[k] = {"offset_m": chosen, "speed_kmh": speed, "blocked": blocked}
        return np.array([steer, throttle_for(speed, forward_kmh, applied)])

    def _side_clear(self, raw_obs, k: int, pts, normal, d: float) -> bool:
        """No car (NPC or the other ego) outside the ego's own lane is within ``PASS_CLEAR_M``
        along the path and near the shifted path: the way around is free of oncoming traffic
        (a car that slowed for the manoeuvre would otherwise face the ego nose to nose)."""
        t = self.traffic
        cars = np.concatenate([t.xy[t.active], np.asarray(raw_obs[f"{EGO_NAMES[1 - k]}/position"], float)[None, :2]])
        if not len(cars):
            return True
        i = np.linalg.norm(cars[:, None, :] - pts[None, :, :], axis=-1).argmin(axis=1)
        lateral = np.einsum("nk,nk->n", cars - pts[i], normal[i])
        ahead = (i > 0) & (i < len(pts) - 1) | (i == len(pts) - 1) & (np.linalg.norm(cars - pts[-1], axis=1) < PASS_CLEAR_M - PATH_M)
        in_way = ahead & (np.abs(lateral - d) < 2 * _EGO_RADIUS + CAR_MARGIN_M) & (np.abs(lateral) > 1.2)
        return not in_way.any()

    def _plan(self, raw_obs, k: int, xy, yaw: float, speed_now: float, pts, hdg, s_path, normal,
              lat0: float, chosen: float) -> tuple[float, bool]:
        """(planned speed km/h, whether every candidate conflicted) along the path shifted by
        ``chosen`` (see the module docstring)."""
        other = EGO_NAMES[1 - k]
        # the ego blends from its current offset to the chosen one over 3-8 m (pure pursuit
        # with a 6 m lookahead; tighter when slow)
        blend_m = float(np.clip(1.5 * speed_now, 3.0, 8.0))
        lateral = chosen + (lat0 - chosen) * np.exp(-s_path / blend_m)
        path_xy = pts + lateral[:, None] * normal

        # ---- 2. speed plan
        prof = self._ego_profile(speed_now)  # (C, T)
        ex = np.interp(prof, s_path, path_xy[:, 0])
        ey = np.interp(prof, s_path, path_xy[:, 1])
        eh = np.interp(prof, s_path, np.unwrap(hdg))
        e_xy = np.stack([ex, ey], axis=-1)  # (C, T, 2)
        e_body = self._body(e_xy, eh)  # (C, T, 3, 2)
        e_now = self._body(xy, np.asarray(yaw))  # (3, 2)
        fwd = np.stack([np.cos(eh), np.sin(eh)], axis=-1)  # (C, T, 2)
        conflict = np.zeros(prof.shape, bool)
        worst = np.full(len(prof), np.inf)  # least clearance beyond the limit, per candidate

        def add(party_xy: np.ndarray, limit: float, now_xy: np.ndarray, min_ahead: float = -1.0) -> None:
            """party_xy (P, T, m, 2) circle centres over time; now_xy (P, m, 2) at t = 0."""
            if not len(party_xy):
                return
            # only parties that can come near within the horizon: a car at 30 km/h and the
            # ego at the fastest candidate close at most ~45 m in 3.5 s
            near = np.linalg.norm(now_xy[:, 0] - xy, axis=1) < REACH_M
            if not near.any():
                return
            party_xy, now_xy = party_xy[near], now_xy[near]
            # (C, 1, T, 3, 1, 2) - (1, P, T, 1, m, 2)
            d = np.linalg.norm(e_body[:, None, :, :, None, :] - party_xy[None, :, :, None, :, :], axis=-1)
            d = d.min(axis=(3, 4))  # (C, P, T)
            d0 = np.linalg.norm(e_now[None, :, None, :] - now_xy[:, None, :, :], axis=-1).min(axis=(1, 2))  # (P,)
            centre = party_xy.mean(axis=2)  # (P, T, 2)
            rel = centre[None] - e_xy[:, None]  # (C, P, T, 2)
            ahead = np.einsum("cptk,ctk->cpt", rel, fwd)
            eligible = (d < d0[None, :, None] - 0.05) & (ahead > min_ahead)
            hit = eligible & (d < limit)
            conflict[:] |= hit.any(axis=1)
            margin = np.where(eligible, d - limit, np.inf).min(axis=(1, 2))
            np.minimum(worst, margin, out=worst)

        npc, npc_now = self._npc_bodies()
        t = self.traffic
        add(npc, _EGO_RADIUS + _NPC_RADIUS + CAR_MARGIN_M, npc_now)
        if len(t.ped_xy):
            pv = t.ped_speed[:, None] * np.stack([np.cos(t.ped_yaw), np.sin(t.ped_yaw)], axis=-1)
            ped = t.ped_xy[:, None, :] + pv[:, None, :] * self._times[None, :, None]
            # a pedestrian walks into the car's side or back as well: no "behind" exemption
            add(ped[:, :, None, :], _EGO_RADIUS + PEDESTRIAN_RADIUS_M + PED_MARGIN_M, t.ped_xy[:, None, :],
                min_ahead=-np.inf)
        o_xy = np.asarray(raw_obs[f"{other}/position"], float)[:2]
        o_yaw = float(raw_obs[f"{other}/yaw"])
        o_vel = np.asarray(raw_obs[f"{other}/velocity"], float)[:2]
        o_c = o_xy + o_vel * self._times[:, None]  # (T, 2)
        o_body = self._body(o_c, np.full(len(self._times), o_yaw))[None]  # (1, T, 3, 2)
        # V1 keeps its gap to V2 where V2 is ahead of it; V2 yields to V1 wherever it is
        # (priority, see the docstring)
        add(o_body, 2 * _EGO_RADIUS + CAR_MARGIN_M, self._body(o_xy, np.asarray(o_yaw))[None],
            min_ahead=1.0 if k == 0 else -np.inf)
        # static geoms: a clearance test on the predicted positions
        s_gap = self._static_gap(e_body).min(axis=-1) - _EGO_RADIUS  # (C, T)
        s_now = float(self._static_gap(e_now).min()) - _EGO_RADIUS
        s_eligible = s_gap < s_now - 0.02
        conflict |= s_eligible & (s_gap < STATIC_MARGIN_M * 0.5)
        np.minimum(worst, np.where(s_eligible, s_gap - STATIC_MARGIN_M * 0.5, np.inf).min(axis=1), out=worst)

        free = ~conflict.any(axis=1)
        if free.any():
            c = int(np.flatnonzero(free)[0])
            blocked = False
        else:
            first = conflict.argmax(axis=1)
            # latest first conflict; on ties the one that stays clearest
            c = int(np.lexsort((-worst, -first))[0])
            blocked = True
        return float(self.speeds_mps[c]) * 3.6, blocked


def throttle_for(planned_kmh: float, forward_kmh: float, applied: float) -> float:
    """Throttle action that holds ``planned_kmh`` given the signed forward speed and the
    applied (blended) throttle: the speed target at or below it, a proportional brake
    (negative throttle, see ``BRAKE_ABOVE_KMH``) above it. Stopping (plan 0, below 1.5 km/h)
    it commands what brings the applied throttle to 0 in one step (``COMMAND_BLEND``), so
    the reverse gear the brake engaged does not roll the car backwards."""
    blend = car.COMMAND_BLEND
    if planned_kmh <= 0.0 and forward_kmh < 1.5:
        return float(np.clip(-(1.0 - blend) / blend * applied, -1.0, 1.0))
    excess = forward_kmh - planned_kmh
    if excess > BRAKE_ABOVE_KMH:
        return -float(min(1.0, excess / BRAKE_FULL_KMH))
    return float(np.clip(planned_kmh / _KMH_PER_THROTTLE, 0.0, 1.0))


#: Scripted experts by name: ``yield_action`` is the lane follower with its throttle capped by
#: ``crrl_mj.perception.collect.yield_action`` (the labels every driver before this expert
#: was cloned from), ``safe`` is :class:`SafeExpert`.
EXPERTS = ("yield_action", "safe")


class YieldActionExpert:
    """The old expert for both egos: ``LaneFollower.act`` (yielding to the other ego) with the
    throttle capped for NPC cars and pedestrians ahead (``collect.yield_action``)."""

    def __init__(self, task) -> None:
        from crrl_mj.envs.drivers import LaneFollower

        self.traffic = task.traffic
        self.followers = [LaneFollower(task.world.lanes, v) for v in EGO_NAMES]

    def reset(self) -> None:
        for f in self.followers:
            f.reset()

    def act_one(self, raw_obs, k: int) -> np.ndarray:
        from crrl_mj.perception.collect import yield_action

        me, other = EGO_NAMES[k], EGO_NAMES[1 - k]
        f = self.followers[k]
        expert = np.asarray(f.act(raw_obs, raw_obs[f"{other}/position"]), np.float64)
        t = self.traffic
        return yield_action(expert, raw_obs[f"{me}/position"], float(raw_obs[f"{me}/yaw"]),
                            np.concatenate([t.xy[t.active], t.ped_xy]), follow_distance_m=f.follow_distance_m)

    def act(self, raw_obs) -> np.ndarray:
        return np.stack([self.act_one(raw_obs, k) for k in range(len(EGO_NAMES))])


def make_expert(name: str, env) -> SafeExpert | YieldActionExpert:
    """The expert ``name`` (one of ``EXPERTS``) for a ``crrl_mj.envs.load`` environment."""
    if name == "safe":
        return SafeExpert.for_env(env)
    if name == "yield_action":
        return YieldActionExpert(env.task)
    raise ValueError(f"expert {name!r}; valid: {', '.join(EXPERTS)}")
