"""Control mapping and state read-outs for the MJCF car, vectorised over cars.

Conventions (CARLA's, which the paper uses): steer in [-1, 1], positive steers RIGHT
(clockwise seen from above); throttle in [-1, 1], a >= 0 drives forward at a x 0.4 of full
drive, a < 0 engages the reverse gear at |a|. Commands are blended with the previous applied
command (applied = 0.9 previous + 0.1 new) before they reach the car.

Powertrain: a speed-controlled electric drive. The throttle sets a speed target (forward:
a x 0.4 x 60 km/h, so the policy's full action cruises at 24 km/h; reverse: |a| x 15 km/h, so
the recovery module's -0.3 reverses at 4.5 km/h) and the motor torque is proportional to the
speed error, saturating at +-650 N*m per rear wheel (~2.5 m/s^2) and limited to the car's
power (``tyres.VehicleParams.max_power_w``, 100 kW by default) above ~94 km/h for the
default car (where full drive torque x wheel speed reaches the limit). When coasting
(a = 0) or over-speeding the motor may only regenerate gently (15 % torque, ~0.4 m/s^2).
The torque and the brake command (in [0, 1]; brake torque per wheel in ``VehicleParams``) go
into ``data.ctrl``; :mod:`crrl_mj.envs.tyres` turns them into tyre forces every substep.
Brake is not part of the RL action (as in the paper) but the scripted drivers and tests use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from crrl_mj.assets import vehicle as car
from crrl_mj.envs import tyres


@dataclass(frozen=True)
class CarIndex:
    """Addresses of one attached car inside a compiled model (prefix e.g. ``"v1/"``)."""

    prefix: str
    body_id: int
    qpos_adr: int  # free joint: 3 position + 4 quaternion
    qvel_adr: int  # free joint: 3 linear (world frame) + 3 angular (body frame)
    steer_act: tuple[int, int]
    drive_act: tuple[int, int]
    brake_act: tuple[int, int, int, int]
    driven_dof: tuple[int, int]
    camera_id: int
    geom_ids: np.ndarray  # every geom of the car (chassis + wheels)
    joint_ids: np.ndarray  # every joint below the free joint (suspension, steer, roll)
    act_adr: np.ndarray  # actuator states (brake lag, brake hold deflection) in data.act

    @classmethod
    def find(cls, model: mujoco.MjModel, prefix: str) -> CarIndex:
        def obj(kind: mujoco.mjtObj, name: str) -> int:
            i = mujoco.mj_name2id(model, kind, prefix + name)
            if i < 0:
                raise KeyError(f"car element {prefix + name!r} ({kind.name}) not in model")
            return i

        body = obj(mujoco.mjtObj.mjOBJ_BODY, car.CHASSIS)
        root = obj(mujoco.mjtObj.mjOBJ_JOINT, car.ROOT_JOINT)
        act = mujoco.mjtObj.mjOBJ_ACTUATOR
        jnt = mujoco.mjtObj.mjOBJ_JOINT
        subtree = [b for b in range(model.nbody) if _is_descendant(model, b, body)]
        geoms = np.flatnonzero(np.isin(model.geom_bodyid, subtree))
        joints = np.setdiff1d(np.flatnonzero(np.isin(model.jnt_bodyid, subtree)), [root])
        own = np.isin(model.actuator_trnid[:, 0], joints) & (model.actuator_trntype == mujoco.mjtTrn.mjTRN_JOINT)
        acts = model.actuator_actadr[own]
        return cls(
            prefix=prefix,
            body_id=body,
            qpos_adr=int(model.jnt_qposadr[root]),
            qvel_adr=int(model.jnt_dofadr[root]),
            steer_act=tuple(obj(act, n) for n in car.STEER_ACTUATORS),
            drive_act=tuple(obj(act, n) for n in car.DRIVE_ACTUATORS),
            brake_act=tuple(obj(act, n) for n in car.BRAKE_ACTUATORS),
            driven_dof=tuple(int(model.jnt_dofadr[obj(jnt, n)]) for n in car.DRIVEN_ROLL_JOINTS),
            camera_id=obj(mujoco.mjtObj.mjOBJ_CAMERA, car.SEGMENTATION_CAMERA),
            geom_ids=geoms,
            joint_ids=joints,
            act_adr=acts[acts >= 0],
        )


def _is_descendant(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = int(model.body_parentid[body])
    return ancestor == 0


def ackermann(steer: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Steer command(s) in [-1, 1] (positive = right) -> (left, right) knuckle angles, rad.

    The command sets the virtual centre-wheel angle; each front wheel then points at the
    common turning centre on the rear-axle line (exact Ackermann geometry).
    """
    delta = -np.asarray(steer, dtype=float) * car.MAX_STEER_RAD  # +z rotation = left turn
    t = np.tan(delta)
    k = car.TRACK_M / (2.0 * car.WHEELBASE_M)
    left = np.arctan(t / (1.0 - k * t))
    right = np.arctan(t / (1.0 + k * t))
    lim = car.STEER_JOINT_LIMIT_RAD
    return np.minimum(np.maximum(left, -lim), lim), np.minimum(np.maximum(right, -lim), lim)


def powertrain_torque(throttle: np.ndarray, forward_speed_kmh: np.ndarray,
                      max_power_w: float | None = None) -> np.ndarray:
    """Drive torque per driven wheel (N*m) for applied throttle(s) and signed speed(s),
    limited to ``max_power_w`` (default: the default car's) at the wheels."""
    a = np.asarray(throttle, dtype=float)
    v = np.asarray(forward_speed_kmh, dtype=float)
    reverse = a < 0.0
    target = np.where(
        reverse,
        a * car.REVERSE_TOP_SPEED_KMH,
        a * car.MAX_THROTTLE * car.FORWARD_TOP_SPEED_KMH,
    )
    demand = (target - v) / car.SPEED_BAND_KMH
    regen = car.REGEN_FRACTION
    # Forward gear: full torque forward only while the pedal is pressed; reverse mirrored.
    upper = np.where(reverse, regen, np.where(a > 0.0, 1.0, regen))
    lower = np.where(reverse, -1.0, -regen)
    tau = car.MAX_WHEEL_TORQUE_NM * np.minimum(np.maximum(demand, lower), upper)
    return power_limited(tau, v / 3.6, max_power_w)


def power_limited(torque: np.ndarray, speed_mps: np.ndarray, max_power_w: float | None = None) -> np.ndarray:
    """Torque per driven wheel limited so that the driven wheels together deliver at most
    ``max_power_w`` (default: the default car's ``tyres.VehicleParams.max_power_w``)."""
    p = tyres.PRESETS["default"].max_power_w if max_power_w is None else max_power_w
    cap = p / len(car.DRIVE_ACTUATORS) * car.WHEEL_RADIUS_M / np.maximum(np.abs(speed_mps), 0.1)
    return np.minimum(np.maximum(torque, -cap), cap)


class CarFleet:
    """The physically simulated cars of one model: command blending, actuation, read-outs."""

    def __init__(self, model: mujoco.MjModel, prefixes: tuple[str, ...]):
        self.cars = tuple(CarIndex.find(model, p) for p in prefixes)
        n = len(self.cars)
        self._steer_act = np.array([c.steer_act for c in self.cars])  # (n, 2)
        self._drive_act = np.array([c.drive_act for c in self.cars])
        self._brake_act = np.array([c.brake_act for c in self.cars])
        self._driven_dof = np.array([c.driven_dof for c in self.cars])
        self._qpos = np.array([c.qpos_adr for c in self.cars])
        self._qvel = np.array([c.qvel_adr for c in self.cars])
        # precomputed gather indices (read-outs run several times per control step)
        self._pos_idx = self._qpos[:, None] + np.arange(3)
        self._quat_idx = self._qpos[:, None] + np.arange(3, 7)
        self._vel_idx = self._qvel[:, None] + np.arange(3)
        self._ctrl_idx = np.concatenate([self._steer_act[:, 0], self._steer_act[:, 1],
                                         self._drive_act.ravel(), self._brake_act.ravel()])
        self._n_drive = self._drive_act.shape[1]
        self._n_brake = self._brake_act.shape[1]
        ts = tyres.system(model)
        power = [(ts.params[c.prefix] if ts is not None else tyres.PRESETS["default"]).max_power_w for c in self.cars]
        # torque limit x speed (N*m * m/s) per driven wheel: the power limit P / wheels / speed
        self._power_nm_mps = [p / self._n_drive * car.WHEEL_RADIUS_M for p in power]
        self.applied = np.zeros((n, 2))  # blended (steer, throttle)
        self.brake = np.zeros(n)

    def __len__(self) -> int:
        return len(self.cars)

    def reset(self) -> None:
        self.applied[:] = 0.0
        self.brake[:] = 0.0

    def command(self, action: np.ndarray, brake: np.ndarray | None = None) -> None:
        """Blend a new (n, 2) command (steer, throttle) into the applied one."""
        a = car.COMMAND_BLEND
        self.applied = (1.0 - a) * self.applied + a * np.minimum(np.maximum(action, -1.0), 1.0)
        self.brake = np.zeros(len(self)) if brake is None else np.minimum(np.maximum(brake, 0.0), 1.0)

    def actuate(self, data: mujoco.MjData) -> None:
        """Write the applied command into ``data.ctrl`` (once per control step).

        Same values as ``ackermann`` + ``powertrain_torque`` (bit-identical: the transcendental
        functions run on the same numpy arrays, the rest is the same IEEE arithmetic on Python
        floats, cheaper than numpy at two cars; above ~94 km/h (default car), where the power limit acts and
        no RL speed target lies, the two may differ in the last bit of the speed)."""
        left, right = ackermann(self.applied[:, 0])
        yaw = self.yaw(data).tolist()
        vel = data.qvel[self._vel_idx].tolist()
        taus = []
        for (_, a), (vx, vy, _), h, pw in zip(self.applied.tolist(), vel, yaw, self._power_nm_mps, strict=True):
            vms = vx * math.cos(h) + vy * math.sin(h)
            v = vms * 3.6
            if a < 0.0:
                target, upper, lower = a * car.REVERSE_TOP_SPEED_KMH, car.REGEN_FRACTION, -1.0
            else:
                target = a * car.MAX_THROTTLE * car.FORWARD_TOP_SPEED_KMH
                upper, lower = (1.0 if a > 0.0 else car.REGEN_FRACTION), -car.REGEN_FRACTION
            demand = (target - v) / car.SPEED_BAND_KMH
            tau = car.MAX_WHEEL_TORQUE_NM * min(max(demand, lower), upper)
            cap = pw / max(abs(vms), 0.1)  # power limit
            taus.append(min(max(tau, -cap), cap))
        # one scatter into ctrl: (left, right, drive per wheel, brake per wheel)
        nd, nb = self._n_drive, self._n_brake
        data.ctrl[self._ctrl_idx] = (left.tolist() + right.tolist() + [t for t in taus for _ in range(nd)]
                                     + [b for b in self.brake.tolist() for _ in range(nb)])

    # ---- read-outs -------------------------------------------------------------------
    def position(self, data: mujoco.MjData) -> np.ndarray:
        return data.qpos[self._pos_idx]

    def quaternion(self, data: mujoco.MjData) -> np.ndarray:
        return data.qpos[self._quat_idx]

    def yaw(self, data: mujoco.MjData) -> np.ndarray:
        # the arguments in Python floats (same IEEE arithmetic as the numpy form), one arctan2
        num, den = [], []
        for w, x, y, z in data.qpos[self._quat_idx].tolist():
            num.append(2.0 * (w * z + x * y))
            den.append(1.0 - 2.0 * (y * y + z * z))
        return np.arctan2(np.array(num), np.array(den))

    def velocity(self, data: mujoco.MjData) -> np.ndarray:
        """Linear velocity, world frame (MuJoCo free joints store it that way)."""
        return data.qvel[self._vel_idx]

    def speed_kmh(self, data: mujoco.MjData) -> np.ndarray:
        return np.array([math.sqrt(x * x + y * y + z * z) * 3.6 for x, y, z in data.qvel[self._vel_idx].tolist()])

    def forward_speed_kmh(self, data: mujoco.MjData) -> np.ndarray:
        """Signed speed along the heading (negative = reversing)."""
        yaw = self.yaw(data)
        v = self.velocity(data)
        return (v[:, 0] * np.cos(yaw) + v[:, 1] * np.sin(yaw)) * 3.6

    def controls(self) -> np.ndarray:
        """(n, 4): applied steer, throttle, brake, reverse flag."""
        return np.column_stack(
            [self.applied, self.brake, (self.applied[:, 1] < 0.0).astype(float)]
        )
