"""``DrivingTask``: two ego cars (V1, V2) in traffic, the pretraining reward and terminations."""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from dm_control.suite import base
from dm_env import specs

from crrl_mj.assets import vehicle as car
from crrl_mj.assets.roads.common import RoadWorld
from crrl_mj.assets.scene import SceneLayout, yaw_quat
from crrl_mj.envs import tyres
from crrl_mj.envs.physics import DrivingPhysics
from crrl_mj.envs.sensors import SegmentationCamera, step_fast
from crrl_mj.envs.traffic import Traffic

EGO_NAMES = ("v1", "v2")
CONTROL_TIMESTEP_S = 0.05  # 20 Hz
TERMINATIONS = ("collision", "lane", "stall", "overspeed")

# Pretraining reward (docs/environments.md, following razak2023's code base).
MAX_LANE_DISTANCE_M = 3.0
MAX_HEADING_DEG = 20.0
MIN_SPEED_KMH, TARGET_SPEED_KMH, MAX_SPEED_KMH = 15.0, 22.0, 25.0
STALL_SPEED_KMH = 1.0
STALL_GRACE_STEPS = 200  # the first 10 s may be slow
TERMINAL_REWARD = -10.0
OFF_ROAD_DISTANCE_M = 2.0
# An ego faster than this is a physics blow-up (the car tops out at 60 km/h on full drive):
# observed after hard contacts, a few steps before MuJoCo itself reports instability.
MAX_PLAUSIBLE_SPEED_KMH = 150.0
# Respawns on request (training env's respawn rules): the spawn pose, or else the nearest lane
# waypoint (in its lane's direction, at least RESPAWN_MIN_SHIFT_M from the spawn, within
# RESPAWN_SEARCH_M) with no car within RESPAWN_CLEARANCE_M and no pedestrian within 3 m.
# Respawning into another car makes MuJoCo push the overlap apart violently (seen: 86 km/h in
# one step). Failing that, the roomiest such waypoint with no car within
# RESPAWN_MIN_CLEARANCE_M (> a car length centre to centre: no overlap) and no pedestrian
# within 1.5 m; when even that fails the respawn waits for the next step.
RESPAWN_CLEARANCE_M = 7.0
RESPAWN_MIN_CLEARANCE_M = 5.0
RESPAWN_MIN_SHIFT_M = 8.0
RESPAWN_SEARCH_M = 120.0


#: per-ego observation keys (``{v}/{key}``), in the order get_observation writes them
_OBS_KEYS = ("segmentation", "nav", "speed_kmh", "position", "yaw", "velocity", "controls", "lane_offset_m",
             "heading_error_rad", "collision_impulse", "collision_with", "off_road", "stalled_steps", "respawned",
             "obstacles", "proximity", "contact_moving")


def speed_factor(v_kmh: np.ndarray) -> np.ndarray:
    v = np.asarray(v_kmh, dtype=float)
    return np.where(v < MIN_SPEED_KMH, v / MIN_SPEED_KMH,
                    np.where(v <= TARGET_SPEED_KMH, 1.0,
                             np.clip(1.0 - (v - TARGET_SPEED_KMH) / (MAX_SPEED_KMH - TARGET_SPEED_KMH), 0.0, 1.0)))


def pretraining_reward(speed_kmh, lane_distance_m, heading_error_rad) -> np.ndarray:
    """speed factor x centring x alignment (docs/environments.md), without the terminal penalty."""
    centring = np.maximum(1.0 - np.abs(lane_distance_m) / MAX_LANE_DISTANCE_M, 0.0)
    alignment = np.maximum(1.0 - np.abs(np.rad2deg(heading_error_rad)) / MAX_HEADING_DEG, 0.0)
    return speed_factor(speed_kmh) * centring * alignment


@dataclass
class TaskOptions:
    """Options of :class:`DrivingTask` (also the ``**options`` of ``crrl_mj.envs.load``)."""

    camera: bool = True
    num_npcs: int = 30
    num_pedestrians: int = 10
    terminate_on: tuple[str, ...] = TERMINATIONS
    respawn: bool = False  # failed egos respawn and the episode goes on (log collection)
    spawn_jitter: bool = True
    vehicle: str = "default"  # the egos' dynamics preset: crrl_mj.envs.tyres.PRESETS
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        from crrl_mj.envs.tyres import preset

        preset(self.vehicle)  # one-line ValueError for an unknown name
        bad = [t for t in self.terminate_on if t not in TERMINATIONS]
        if bad:
            raise ValueError(f"unknown termination(s) {bad}; allowed: {', '.join(TERMINATIONS)}")
        for name in ("num_npcs", "num_pedestrians"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


class DrivingTask(base.Task):
    """dm_control Task for the two-ego driving scenarios."""

    def __init__(self, world: RoadWorld, layout: SceneLayout, options: TaskOptions, random=None):
        super().__init__(random=random)
        self.world = world
        self.layout = layout
        self.options = options
        n = len(EGO_NAMES)
        self.traffic = Traffic(world, len(layout.npc_bodies), len(layout.pedestrian_bodies))
        self.camera: SegmentationCamera | None = None
        self._npc_mocap: np.ndarray | None = None
        self._ped_mocap: np.ndarray | None = None
        self._npc_span = self._ped_span = None
        self.stalled_steps = np.zeros(n, dtype=np.int32)
        self.steps = 0
        # steps since each ego's last (re)spawn: the stall grace restarts with every respawn
        self.steps_since_spawn = np.zeros(n, dtype=np.int64)
        self.failed = np.zeros(n, dtype=bool)
        self.respawned = np.zeros(n, dtype=bool)
        self.respawn_requests = np.zeros(n, dtype=bool)
        self.respawns = np.zeros(n, dtype=np.int64)  # per episode, requested + failure respawns
        self.diverged = False
        self._last_obs: OrderedDict | None = None
        self._spawn = {}
        self._lane = None
        self._lane_fresh = False
        # the step's fast paths (CRRL_STEP_FAST=0: the reference forms; same numbers)
        self._fast = step_fast()
        self._readout: tuple | None = None  # (pos, yaw, speed) of after_step, valid with _lane_fresh
        self._keys = {k: tuple(f"{v}/{k}" for v in EGO_NAMES) for k in _OBS_KEYS}

    # ---- dm_control Task API ------------------------------------------------------------
    def action_spec(self, physics):
        return specs.BoundedArray((2, 2), np.float64, -1.0, 1.0, name="steer_throttle")

    def reward_spec(self):
        return specs.Array((2,), np.float64, name="reward")

    def observation_spec(self, physics):
        spec = OrderedDict()
        for v in EGO_NAMES:
            if self.options.camera:
                spec[f"{v}/segmentation"] = specs.Array((car.CAMERA_HEIGHT, car.CAMERA_WIDTH, 3), np.uint8, f"{v}/segmentation")
            for key, shape, dtype in (("nav", (5,), np.float64), ("speed_kmh", (), np.float64),
                                      ("position", (3,), np.float64), ("yaw", (), np.float64),
                                      ("velocity", (3,), np.float64), ("controls", (4,), np.float64),
                                      ("lane_offset_m", (), np.float64),
                                      ("heading_error_rad", (), np.float64),
                                      ("collision_impulse", (), np.float64),
                                      ("collision_with", (), np.int32), ("off_road", (), bool),
                                      ("stalled_steps", (), np.int32), ("respawned", (), bool)):
                spec[f"{v}/{key}"] = specs.Array(shape, dtype, f"{v}/{key}")
        # ---- obstacle features (crrl_mj.envs.obstacles): rows front/rear, columns
        # (distance_m, closing_mps, class index into OBSTACLE_CLASSES) ----
        for v in EGO_NAMES:
            spec[f"{v}/obstacles"] = specs.Array((2, 3), np.float64, f"{v}/obstacles")
        # ---- proximity (crrl_mj.envs.proximity): rows front/rear footprint half, columns
        # (gap_m, closing_mps, class index); whether this step's contact is with a moving car ----
        for v in EGO_NAMES:
            spec[f"{v}/proximity"] = specs.Array((2, 3), np.float64, f"{v}/proximity")
            spec[f"{v}/contact_moving"] = specs.Array((), bool, f"{v}/contact_moving")
        spec["physics_diverged"] = specs.Array((), bool, "physics_diverged")
        return spec

    def _bind(self, physics: DrivingPhysics) -> None:
        if self._npc_mocap is None:
            m = physics.model
            self._npc_mocap = np.array([m.body_mocapid[m.name2id(b, "body")] for b in self.layout.npc_bodies], dtype=int)
            self._ped_mocap = np.array([m.body_mocapid[m.name2id(b, "body")] for b in self.layout.pedestrian_bodies], dtype=int)
            self._npc_span, self._ped_span = _span(self._npc_mocap), _span(self._ped_mocap)
            if self.options.camera:
                self.camera = SegmentationCamera(m.ptr, tuple(c.camera_id for c in physics.fleet.cars))

    def initialize_episode(self, physics: DrivingPhysics) -> None:
        self._bind(physics)
        rng = self.random
        for k, v in enumerate(EGO_NAMES):
            pose = self.world.ego_spawns[v]
            x, y, yaw = pose.x, pose.y, pose.yaw
            if self.options.spawn_jitter:
                c, s = np.cos(yaw), np.sin(yaw)
                along, lat = rng.uniform(-1.0, 1.0), rng.uniform(-0.3, 0.3)
                x, y = x + c * along - s * lat, y + s * along + c * lat
                yaw += np.deg2rad(rng.uniform(-2.0, 2.0))
            self._spawn[k] = (x, y, yaw)
            self._place_ego(physics, k)
        # the egos' jittered spawn poses: no NPC is placed overlapping one (docs/environments.md)
        self.traffic.reset(np.random.default_rng(rng.randint(0, 2**31 - 1)), self.world.keep_clear,
                           np.array([self._spawn[k] for k in range(len(EGO_NAMES))], dtype=float))
        self._write_traffic(physics)
        physics.fleet.reset()
        physics.collisions.clear()
        self.stalled_steps[:] = 0
        self.steps = 0
        self.steps_since_spawn[:] = 0
        self.failed[:] = False
        self.respawned[:] = True
        self.respawn_requests[:] = False
        self.respawns[:] = 0
        self.diverged = False
        self._lane = None
        self._lane_fresh = False

    def _place_ego(self, physics: DrivingPhysics, k: int) -> None:
        x, y, yaw = self._spawn[k]
        c = physics.fleet.cars[k]
        d = physics.data
        d.qpos[c.qpos_adr:c.qpos_adr + 7] = [x, y, car.REST_HEIGHT_M, *yaw_quat(yaw)]
        d.qvel[c.qvel_adr:c.qvel_adr + 6] = 0.0
        # wheels, steering and suspension of this car back to rest (all 1-dof joints)
        d.qpos[physics.model.jnt_qposadr[c.joint_ids]] = 0.0
        d.qvel[physics.model.jnt_dofadr[c.joint_ids]] = 0.0
        d.act[c.act_adr] = 0.0  # brake lag and brake hold deflection
        tyre_model = tyres.system(physics.model.ptr)
        if tyre_model is not None:  # on its springs: no drop (and heave) after a spawn
            tyre_model.place_at_rest(physics.model.ptr, d, k)
        physics.fleet.applied[k] = 0.0

    def _write_traffic(self, physics: DrivingPhysics) -> None:
        d = physics.data
        t = self.traffic
        pos, quat = d.mocap_pos, d.mocap_quat
        for ids, span, xy, yaw, active in ((self._npc_mocap, self._npc_span, t.xy, t.yaw, t.active),
                                           (self._ped_mocap, self._ped_span, t.ped_xy, t.ped_yaw, None)):
            if not len(ids):
                continue
            rows = ids if span is None else span  # a slice (a view) when the mocap ids are consecutive
            pos[rows, :2] = xy
            pos[rows, 2] = 0.0 if active is None else np.where(active, 0.0, -50.0)
            half = yaw / 2
            if span is None:
                quat[rows] = np.column_stack([np.cos(half), np.zeros_like(half), np.zeros_like(half), np.sin(half)])
            else:  # written in place through the view
                q = quat[rows]
                q[:, 0] = np.cos(half)
                q[:, 1:3] = 0.0
                q[:, 3] = np.sin(half)

    def request_respawn(self, k: int) -> None:
        """Put ego ``k`` back at this episode's spawn pose at the start of the next step
        (before its action is applied; the step's ``respawned`` flag is then true). Used by
        the training env's respawn rules (docs/recovery.md); the episode goes on."""
        self.respawn_requests[int(k)] = True

    def _clear_respawn_pose(self, physics: DrivingPhysics, k: int) -> tuple[float, float, float] | None:
        """Where ego ``k`` respawns: its spawn pose when clear, else a lane waypoint near it
        (see ``RESPAWN_CLEARANCE_M``); None when every candidate is blocked."""
        x, y, yaw = self._spawn[k]
        ego_xy = physics.ego_positions()[:, :2]
        cars = [ego_xy[j] for j in range(len(EGO_NAMES)) if j != k]
        t = self.traffic
        if t.num_npcs:
            cars += list(t.xy[t.active])
        cars_xy = np.asarray(cars, dtype=float).reshape(-1, 2)
        peds_xy = np.asarray(t.ped_xy, dtype=float).reshape(-1, 2)

        def room(points: np.ndarray, others: np.ndarray) -> np.ndarray:
            if not len(others):
                return np.full(len(points), np.inf)
            return np.min(np.linalg.norm(points[:, None, :] - others[None, :, :], axis=2), axis=1)

        spawn = np.array([[x, y]])
        if room(spawn, cars_xy)[0] > RESPAWN_CLEARANCE_M and room(spawn, peds_xy)[0] > 3.0:
            return (x, y, yaw)
        lanes = self.world.lanes
        dist = np.linalg.norm(lanes.xy - spawn, axis=1)
        near = np.flatnonzero((dist >= RESPAWN_MIN_SHIFT_M) & (dist <= RESPAWN_SEARCH_M))
        if not len(near):
            return None
        near = near[np.argsort(dist[near], kind="stable")]
        car_room, ped_room = room(lanes.xy[near], cars_xy), room(lanes.xy[near], peds_xy)
        ok = np.flatnonzero((car_room > RESPAWN_CLEARANCE_M) & (ped_room > 3.0))
        if not len(ok):
            fallback = np.flatnonzero((car_room > RESPAWN_MIN_CLEARANCE_M) & (ped_room > 1.5))
            if not len(fallback):
                return None
            ok = fallback[[int(np.argmax(car_room[fallback]))]]
        i = near[ok[0]]
        return (float(lanes.xy[i, 0]), float(lanes.xy[i, 1]), float(lanes.heading[i]))

    def before_step(self, action, physics: DrivingPhysics) -> None:
        action = validate_action(action)
        self.respawned[:] = False
        if self.respawn_requests.any():
            placed = False
            for k in np.flatnonzero(self.respawn_requests):
                pose = self._clear_respawn_pose(physics, int(k))
                if pose is None:
                    continue  # blocked: stays requested, tried again next step
                spawn = self._spawn[int(k)]
                self._spawn[int(k)] = pose
                self._place_ego(physics, int(k))  # also zeroes the car's smoothed command
                self._spawn[int(k)] = spawn
                self.stalled_steps[k] = 0
                self.steps_since_spawn[k] = 0
                self.respawned[k] = True
                self.respawns[k] += 1
                self.respawn_requests[k] = False
                placed = True
            if placed:
                physics.forward()
        physics.fleet.command(action)
        physics.fleet.actuate(physics.data)
        self.traffic.step(CONTROL_TIMESTEP_S, physics.ego_positions()[:, :2])
        self._write_traffic(physics)
        physics.collisions.clear()

    def after_step(self, physics: DrivingPhysics) -> None:
        self.steps += 1
        self.steps_since_spawn += 1
        if self._fast:
            # the egos' read-outs once per step (get_observation and the sensors reuse them)
            d, fleet = physics.data.ptr, physics.fleet
            pos, yaw = fleet.position(d), fleet.yaw(d)
            speed = fleet.speed_kmh(d)
        else:
            speed = physics.speed_kmh()
        speed_l = speed.tolist()
        if not all(v <= MAX_PLAUSIBLE_SPEED_KMH for v in speed_l):  # also false for NaN
            from dm_control.rl import control

            raise control.PhysicsError(f"ego speed {np.round(speed, 1).tolist()} km/h is beyond "
                                       f"{MAX_PLAUSIBLE_SPEED_KMH} km/h: the simulation blew up")
        slow = [v < STALL_SPEED_KMH for v in speed_l]
        self.stalled_steps = np.array([n + 1 if s else 0 for n, s in zip(self.stalled_steps.tolist(), slow, strict=True)],
                                      dtype=np.int32)
        if self._fast:
            lane = physics.lanes.query(pos[:, :2], yaw)  # = physics.lane_state()
            self._readout = (pos, yaw, speed)
        else:
            lane = physics.lane_state()
        # the terminations in plain Python over the egos (same tests as the numpy form)
        t = self.options.terminate_on
        impulse = physics.collisions.impulse.tolist() if "collision" in t else None
        lateral = lane.lateral_offset_m.tolist() if "lane" in t else None
        # the stall grace counts from the ego's last (re)spawn: a respawned car starts at rest and
        # would otherwise stall on its first step and respawn again forever (respawn=True)
        since_spawn = self.steps_since_spawn.tolist()
        failed = np.array([
            (impulse is not None and impulse[k] > 0.0)
            or (lateral is not None and abs(lateral[k]) > MAX_LANE_DISTANCE_M)
            or ("stall" in t and slow[k] and since_spawn[k] > STALL_GRACE_STEPS)
            or ("overspeed" in t and speed_l[k] > MAX_SPEED_KMH)
            for k in range(len(EGO_NAMES))], dtype=bool)
        self.failed = failed
        self._lane = lane
        self._lane_fresh = True
        self._speed = speed
        if self.options.respawn and failed.any():
            placed = False
            for k in np.flatnonzero(failed):  # the episode goes on for the other ego
                # where it can drive: the spawn pose if clear, else a clear lane waypoint;
                # when all are blocked the respawn waits in the request queue (before_step)
                pose = self._clear_respawn_pose(physics, int(k))
                if pose is None:
                    self.respawn_requests[k] = True
                    continue
                spawn = self._spawn[int(k)]
                self._spawn[int(k)] = pose
                self._place_ego(physics, int(k))
                self._spawn[int(k)] = spawn
                self.stalled_steps[k] = 0
                self.steps_since_spawn[k] = 0
                self.respawn_requests[k] = False
                self.respawned[k] = True
                self.respawns[k] += 1
                placed = True
            if placed:
                physics.forward()
                self._lane_fresh = False

    def get_reward(self, physics: DrivingPhysics) -> np.ndarray:
        lane = self._lane
        if lane is None:
            return np.zeros(len(EGO_NAMES))
        # pretraining_reward in plain Python over the egos (the same arithmetic, bit-identical)
        out = []
        for v, lat, head, failed in zip(self._speed.tolist(), lane.lateral_offset_m.tolist(),
                                        lane.heading_error_rad.tolist(), self.failed.tolist(), strict=True):
            if failed:
                out.append(TERMINAL_REWARD)
                continue
            if v < MIN_SPEED_KMH:
                speed = v / MIN_SPEED_KMH
            elif v <= TARGET_SPEED_KMH:
                speed = 1.0
            else:
                speed = min(max(1.0 - (v - TARGET_SPEED_KMH) / (MAX_SPEED_KMH - TARGET_SPEED_KMH), 0.0), 1.0)
            centring = max(1.0 - abs(lat) / MAX_LANE_DISTANCE_M, 0.0)
            alignment = max(1.0 - abs(math.degrees(head)) / MAX_HEADING_DEG, 0.0)
            out.append(speed * centring * alignment)
        return np.array(out, dtype=np.float64)

    def get_termination(self, physics: DrivingPhysics):
        if self.diverged:
            return 1.0  # truncation: the state is not terminal, the simulation broke
        if self.failed.any() and not self.options.respawn:
            return 0.0
        return None

    def get_observation(self, physics: DrivingPhysics) -> OrderedDict:
        if not self._fast:
            return self.get_observation_reference(physics)
        d = physics.data
        dp = d.ptr
        fleet = physics.fleet
        # after_step already read the egos and measured the lane state of this step; a reset has not
        if self._lane_fresh:
            lane = self._lane
            pos, yaw, speed = self._readout
        else:
            pos, yaw, speed = fleet.position(dp), fleet.yaw(dp), fleet.speed_kmh(dp)
            lane = physics.lanes.query(pos[:, :2], yaw)
        vel = fleet.velocity(dp)
        self._lane_fresh = False
        applied, brake = fleet.applied, fleet.brake
        obs = OrderedDict()
        images = self.camera.render(dp) if self.camera is not None else None
        # Python floats / numpy scalars built once per step (same values as indexing the arrays)
        speed_l, yaw_l = speed.tolist(), yaw.tolist()
        lat_l, head_l = lane.lateral_offset_m.tolist(), lane.heading_error_rad.tolist()
        dist_l = lane.distance_m.tolist()
        impulse_l, party_l = physics.collisions.impulse.tolist(), physics.collisions.party.tolist()
        stalled_l, resp_l = self.stalled_steps.tolist(), self.respawned.tolist()
        applied_l, brake_l = applied.tolist(), brake.tolist()
        f64, i32, b_ = np.float64, np.int32, np.bool_
        keys = self._keys
        for k in range(len(EGO_NAMES)):
            if images is not None:
                obs[keys["segmentation"][k]] = images[k]
            sp = speed_l[k]
            steer, throttle = applied_l[k]
            obs[keys["nav"][k]] = np.array([throttle, sp, sp / TARGET_SPEED_KMH,
                                            abs(lat_l[k]) / MAX_LANE_DISTANCE_M,
                                            abs(math.degrees(head_l[k])) / MAX_HEADING_DEG])
            obs[keys["speed_kmh"][k]] = f64(sp)
            obs[keys["position"][k]] = pos[k].copy()
            obs[keys["yaw"][k]] = f64(yaw_l[k])
            obs[keys["velocity"][k]] = vel[k].copy()
            # = fleet.controls()[k]: applied steer, throttle, brake, reverse flag
            obs[keys["controls"][k]] = np.array([steer, throttle, brake_l[k], 1.0 if throttle < 0.0 else 0.0])
            obs[keys["lane_offset_m"][k]] = f64(lat_l[k])
            obs[keys["heading_error_rad"][k]] = f64(head_l[k])
            obs[keys["collision_impulse"][k]] = f64(impulse_l[k])
            obs[keys["collision_with"][k]] = i32(party_l[k])
            obs[keys["off_road"][k]] = b_(dist_l[k] > OFF_ROAD_DISTANCE_M)
            obs[keys["stalled_steps"][k]] = i32(stalled_l[k])
            obs[keys["respawned"][k]] = b_(resp_l[k])
        # ---- obstacle features (crrl_mj.envs.obstacles; evidence of the causal risk model) ----
        sensor = getattr(self, "_obstacle_sensor", None)
        if sensor is None:
            from crrl_mj.envs.obstacles import ObstacleSensor

            sensor = self._obstacle_sensor = ObstacleSensor(physics.model.ptr, fleet, fast=self._fast)
        if self.steps == 0:  # a reset: no mocap velocities from the previous episode
            sensor.reset()
        obstacles = sensor.measure(physics, CONTROL_TIMESTEP_S, (pos, yaw, vel))
        prox_sensor = getattr(self, "_proximity_sensor", None)
        if prox_sensor is None:
            from crrl_mj.envs.proximity import ProximitySensor

            prox_sensor = self._proximity_sensor = ProximitySensor(physics.model.ptr, dp, fleet, self.traffic.num_npcs,
                                                                     self.traffic.num_peds)
        if self.steps == 0:
            prox_sensor.reset()
        proximity, contact_moving = prox_sensor.measure(physics, self.traffic, party_l, CONTROL_TIMESTEP_S, speed_l,
                                                        (pos, yaw_l, vel))
        moving_l = contact_moving.tolist()
        for k in range(len(EGO_NAMES)):
            obs[keys["obstacles"][k]] = obstacles[k]
            obs[keys["proximity"][k]] = proximity[k]
            obs[keys["contact_moving"][k]] = b_(moving_l[k])
        obs["physics_diverged"] = np.bool_(self.diverged)
        self._last_obs = obs
        return obs

    def get_observation_reference(self, physics: DrivingPhysics) -> OrderedDict:
        """The reference form of :meth:`get_observation` (``CRRL_STEP_FAST=0``)."""
        d = physics.data
        fleet = physics.fleet
        pos = fleet.position(d)
        yaw = fleet.yaw(d)
        vel = fleet.velocity(d)
        speed = fleet.speed_kmh(d)
        # after_step already measured the lane state of this step; a reset has not
        lane = self._lane if self._lane_fresh else physics.lanes.query(pos[:, :2], yaw)
        self._lane_fresh = False
        controls = fleet.controls()
        off_road = lane.distance_m > OFF_ROAD_DISTANCE_M
        obs = OrderedDict()
        images = self.camera.render(d.ptr) if self.camera is not None else None
        # Python floats / numpy scalars built once per step (same values as indexing the arrays)
        speed_l, yaw_l = speed.tolist(), yaw.tolist()
        lat_l, head_l = lane.lateral_offset_m.tolist(), lane.heading_error_rad.tolist()
        throttle_l = controls[:, 1].tolist()
        impulse_l, party_l = physics.collisions.impulse.tolist(), physics.collisions.party.tolist()
        off_l, stalled_l, resp_l = off_road.tolist(), self.stalled_steps.tolist(), self.respawned.tolist()
        f64, i32, b_ = np.float64, np.int32, np.bool_
        for k, v in enumerate(EGO_NAMES):
            if images is not None:
                obs[f"{v}/segmentation"] = images[k]
            sp = speed_l[k]
            obs[f"{v}/nav"] = np.array([throttle_l[k], sp, sp / TARGET_SPEED_KMH,
                                        abs(lat_l[k]) / MAX_LANE_DISTANCE_M,
                                        abs(math.degrees(head_l[k])) / MAX_HEADING_DEG])
            obs[f"{v}/speed_kmh"] = f64(sp)
            obs[f"{v}/position"] = pos[k].copy()
            obs[f"{v}/yaw"] = f64(yaw_l[k])
            obs[f"{v}/velocity"] = vel[k].copy()
            obs[f"{v}/controls"] = controls[k].copy()
            obs[f"{v}/lane_offset_m"] = f64(lat_l[k])
            obs[f"{v}/heading_error_rad"] = f64(head_l[k])
            obs[f"{v}/collision_impulse"] = f64(impulse_l[k])
            obs[f"{v}/collision_with"] = i32(party_l[k])
            obs[f"{v}/off_road"] = b_(off_l[k])
            obs[f"{v}/stalled_steps"] = i32(stalled_l[k])
            obs[f"{v}/respawned"] = b_(resp_l[k])
        # ---- obstacle features (crrl_mj.envs.obstacles; evidence of the causal risk model) ----
        sensor = getattr(self, "_obstacle_sensor", None)
        if sensor is None:
            from crrl_mj.envs.obstacles import ObstacleSensor

            sensor = self._obstacle_sensor = ObstacleSensor(physics.model.ptr, fleet, fast=self._fast)
        if self.steps == 0:  # a reset: no mocap velocities from the previous episode
            sensor.reset()
        obstacles = sensor.measure(physics, CONTROL_TIMESTEP_S)
        prox_sensor = getattr(self, "_proximity_sensor", None)
        if prox_sensor is None:
            from crrl_mj.envs.proximity import ProximitySensor

            prox_sensor = self._proximity_sensor = ProximitySensor(physics.model.ptr, d.ptr, fleet, self.traffic.num_npcs,
                                                                     self.traffic.num_peds)
        if self.steps == 0:
            prox_sensor.reset()
        proximity, contact_moving = prox_sensor.measure(physics, self.traffic, party_l, CONTROL_TIMESTEP_S, speed_l)
        moving_l = contact_moving.tolist()
        for k, v in enumerate(EGO_NAMES):
            obs[f"{v}/obstacles"] = obstacles[k]
            obs[f"{v}/proximity"] = proximity[k]
            obs[f"{v}/contact_moving"] = b_(moving_l[k])
        obs["physics_diverged"] = np.bool_(self.diverged)
        self._last_obs = obs
        return obs

    def last_observation(self) -> OrderedDict | None:
        return self._last_obs


def _span(ids: np.ndarray) -> slice | None:
    """``ids`` as a slice when they are consecutive (a view instead of a gather/scatter)."""
    if len(ids) and np.array_equal(ids, np.arange(ids[0], ids[0] + len(ids))):
        return slice(int(ids[0]), int(ids[0]) + len(ids))
    return None


def validate_action(action) -> np.ndarray:
    """Check an action against the (2, 2) spec: shape and finiteness raise, range clips."""
    if type(action) is np.ndarray and action.dtype == np.float64 and action.shape == (2, 2):
        # the common case without the generic checks (same result: a clipped copy)
        if not np.isfinite(action).all():
            raise ValueError(f"action must be finite, got {action.tolist()}")
        return np.minimum(np.maximum(action, -1.0), 1.0)
    a = np.asarray(action)
    if a.shape != (2, 2):
        raise ValueError(f"action must have shape (2, 2) (rows V1, V2; columns steer, throttle), got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
        raise ValueError(f"action must be real numbers, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise ValueError(f"action must be finite, got {a.tolist()}")
    return np.clip(a, -1.0, 1.0)

