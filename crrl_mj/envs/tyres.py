"""Tyre, brake and powertrain forces of the MJCF cars, applied every physics substep.

Design (why it is built this way):

- **Where the forces come from.** MuJoCo's wheel contacts carry only the normal load (the
  tyre geoms are frictionless, ``condim="1"``). Everything in the road plane comes from this
  module: a Magic-Formula tyre (slip angle and normal load -> lateral force, saturating, peak
  at 8 deg), longitudinal force from the drive torque (power-limited), brakes (Coulomb
  friction with a stiff pre-sliding spring, so a braked car holds on a slope) and rolling
  resistance, combined in a friction ellipse, plus aerodynamic drag (shared by the four hubs).
  The drive torque's power limit is the powertrain's (``crrl_mj.envs.vehicle``, per control
  step). Each tyre's force acts on its knuckle at the contact patch (a radius below the hub,
  a trail behind it): through the knuckle's Jacobian into ``mjData.qfrc_applied`` (compiled
  kernel) or as ``xfrc_applied`` (numpy reference), so it loads the chassis through the
  suspension (load transfer and pitch / roll come from the rigid-body dynamics).
- **When.** Every physics substep, between ``mj_step1`` (kinematics, contacts, velocities)
  and ``mj_step2`` (actuation, constraint solve, integration): :func:`step` is the
  drop-in ``mj_step`` that ``DrivingPhysics.step`` and the tests use. (A process-global
  ``mujoco.set_mjcb_control`` callback was rejected: MuJoCo 3.x's Python bindings raise
  inside every model compile while one is installed.) Plain ``mujoco.mj_step`` on a model
  with cars steps it without tyre forces (frictionless wheels). The cars of a model are found
  once by their names (``<prefix>chassis`` with ``<prefix>fl_hold``) and cached per model
  (``MjModel._address`` plus a weak reference, so a freed model's reused address is detected).
- **State.** The brake's pre-sliding displacement (one ``integrator`` actuator per wheel,
  ``<corner>_hold``, zero gear) and the brake command through a 50 ms hydraulic lag (the
  ``<corner>_brake`` actuators are ``filterexact``, zero gear) live in ``mjData.act``;
  everything else is recomputed from ``qpos`` / ``qvel`` / ``ctrl`` / sensors. Snapshots,
  replay and determinism stay exact (the car's ``qfrc_applied`` entries are rewritten before
  every use).
- **Normal load** is the suspension force (spring + damper of the corner's slide joint) plus
  the unsprung weight, zero when the tyre geom has no contact (a ``contact`` sensor per tyre,
  position stage, so known after ``mj_step1``). It is exactly the force the
  wheel transmits to the chassis in the quasi-static limit, and smooth (no contact-solver
  noise).
- **Wheel spin is not simulated** (like CommonRoad's single-track models): the longitudinal
  force is the drive/brake demand limited by the friction ellipse (ABS / traction control
  at ``abs_efficiency`` of the grip by default; ``abs=False`` locks a wheel whose brake demand
  exceeds its grip, which then slides at ``mu_slide``). The wheel roll joints stay in the
  model for the names and visuals.
- **Cost.** The force law runs in ``tyres_kernel.c``, compiled on first use with the system
  C compiler (:func:`kernel`; ~3 us per substep for two cars, one ctypes call, no Python loop
  over wheels or cars). Without a compiler (or with ``CRRL_TYRES_C=0``) the numpy reference
  (:meth:`TyreSystem.forces`, vectorised over wheels) computes the same forces, ~35x slower.
- **Low speed.** The slip angle is ``atan(v_lat / max(|v_long|, v_low))``: below ``v_low``
  the tyre acts as a lateral damper whose rate keeps the explicit force stable at the model's
  timestep (``v_low`` = ``LOW_SPEED_FACTOR * C_alpha * dt / m``, ``m`` half a corner's share of the car's mass, at least 1 m/s).

Every parameter lives in :class:`VehicleParams` (one place; presets in
:data:`crrl_mj.envs.tyres.PRESETS`).
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import platform
import subprocess
import weakref
from dataclasses import dataclass, fields
from pathlib import Path

import mujoco
import numpy as np

from crrl_mj.assets import vehicle as car

G = 9.81


#: Unsprung mass per corner in vehicle.xml: 25 kg wheel + 5 kg knuckle.
UNSPRUNG_KG = 30.0


@dataclass(frozen=True)
class VehicleParams:
    """Every dynamics parameter of one car. Geometry and mass are in vehicle.xml (the
    presets rescale them when the scene is composed, see :func:`apply_preset`)."""

    name: str = "default"
    # Magic Formula (lateral): F_y = -mu F_z sin(C atan(B s - E (B s - atan(B s)))), s = tan(alpha)
    mu: float = 1.05  # peak friction coefficient (dry asphalt; CommonRoad's p_dy1 = 1.049)
    mu_slide: float = 0.8  # locked-wheel sliding friction
    mf_b: float = 17.4  # stiffness factor: C_alpha / F_z = B C mu = 21.9 /rad (82 kN/rad at 3.7 kN;
    #                     CommonRoad's p_ky1 = 21.92)
    mf_c: float = 1.2  # shape factor: sliding grip sin(C pi / 2) = 0.95 of the peak
    mf_e: float = -1.0  # curvature factor: peak at 8 deg with B, C above
    trail_m: float = 0.04  # pneumatic + mechanical trail: aligning moment -trail F_y about the
    #                         steering axis, which the steering servo's stiffness turns into
    #                         steering compliance (understeer)
    load_sensitivity: float = 0.1  # mu falls by this fraction per static load of extra F_z
    # brakes: torque per wheel at brake = 1, front / rear, N*m (rolling resistance adds to it)
    brake_torque_front_nm: float = 2400.0
    brake_torque_rear_nm: float = 1300.0
    brake_hold_stiffness: float = 2.0e5  # pre-sliding spring, N/m per wheel
    brake_hold_damping: float = 1.0e4  # N*s/m per wheel (about 0.6 of critical: no rebound at the stop)
    abs: bool = True  # ABS (brake force limited to the friction ellipse)
    abs_efficiency: float = 0.93  # share of the peak grip an ABS / traction control uses
    # powertrain and resistances
    max_power_w: float = 100_000.0  # drive power limit at the wheels
    rolling_resistance: float = 0.013
    drag_cda_m2: float = 0.68  # C_d * frontal area (0.31 x 2.2 m^2)
    air_density: float = 1.2
    # suspension (the corner slide joints; stiffness/damping written into the model)
    spring_n_per_m: float = 60_000.0
    damper_ns_per_m: float = 4_000.0
    # geometry / mass (presets; the default is vehicle.xml as shipped)
    mass_kg: float = car.MASS_KG
    wheelbase_m: float = car.WHEELBASE_M
    track_m: float = car.TRACK_M
    cg_to_front_m: float = car.WHEELBASE_M / 2
    yaw_inertia: float = 3000.0  # whole car about its CG (sprung 2,700 + the four corners)
    roll_inertia: float = 520.0  # sprung mass, about its CG
    pitch_inertia: float = 2450.0  # sprung mass, about its CG
    cg_height_m: float = 0.5

    def check(self) -> VehicleParams:
        """Raise a one-line ``ValueError`` naming the first non-physical value."""
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("name", "abs"):
                continue
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"vehicle parameter {f.name}={v!r}: expected a finite number")
            if f.name == "mf_e":
                if not -10.0 <= v <= 1.0:
                    raise ValueError(f"vehicle parameter mf_e={v!r}: allowed -10..1")
                continue
            allowed_zero = {"rolling_resistance", "drag_cda_m2", "load_sensitivity", "trail_m",
                            "brake_hold_damping", "damper_ns_per_m"}
            if f.name == "abs_efficiency" and not 0 < v <= 1:
                raise ValueError(f"vehicle parameter abs_efficiency={v!r}: allowed (0, 1]")
            if v < 0 or (v == 0 and f.name not in allowed_zero):
                raise ValueError(f"vehicle parameter {f.name}={v!r}: must be > 0"
                                 + (" (or 0)" if f.name in allowed_zero else ""))
        if not 0 < self.cg_to_front_m < self.wheelbase_m:
            raise ValueError(f"vehicle parameter cg_to_front_m={self.cg_to_front_m!r}: "
                             f"must lie inside the wheelbase (0..{self.wheelbase_m})")
        if self.mu_slide > self.mu:
            raise ValueError(f"vehicle parameter mu_slide={self.mu_slide!r}: must be <= mu ({self.mu})")
        # what the model edit needs (``_edit``): a sprung body left over, a yaw inertia above the
        # wheels' own share, a centre of mass above the hubs' half height
        if self.mass_kg <= 4 * UNSPRUNG_KG + 50.0:
            raise ValueError(f"vehicle parameter mass_kg={self.mass_kg!r}: must exceed {4 * UNSPRUNG_KG + 50:g} "
                             f"(four {UNSPRUNG_KG:g} kg wheel corners and a body)")
        a, b, t = self.cg_to_front_m, self.wheelbase_m - self.cg_to_front_m, self.track_m / 2
        wheels_izz = 4 * UNSPRUNG_KG * (((a + b) / 2) ** 2 + t * t)
        if self.yaw_inertia <= wheels_izz:
            raise ValueError(f"vehicle parameter yaw_inertia={self.yaw_inertia!r}: must exceed the wheels' own "
                             f"contribution ({wheels_izz:.0f} kg m^2)")
        if self.cg_height_m <= 0.2:
            raise ValueError(f"vehicle parameter cg_height_m={self.cg_height_m!r}: must be above 0.2 m")
        return self


#: Name -> parameters. "default" is the shipped car; the others take the mass, yaw inertia,
#: axle positions, track and CG height of CommonRoad's parameter sets 1-3 (vehicle 1 Ford
#: Escort, 2 BMW 320i, 3 VW Vanagon; ``vehiclemodels.parameters_vehicle{1,2,3}``) and
#: CommonRoad's tyre. Power, brakes and drag are not in CommonRoad's sets: typical values.
#: CommonRoad's tyre (``vehiclemodels.parameters_tire``, shared by vehicles 1-3) in this
#: module's Magic Formula: p_dy1 -> mu, p_cy1 -> C, p_ey1 -> E, p_ky1 / (C mu) -> B; no load
#: sensitivity and no trail (CommonRoad's models have neither steering compliance nor p_dy2).
_CR_TYRE = dict(mu=1.0489, mf_c=1.3507, mf_e=-0.0074722, mf_b=21.92 / (1.3507 * 1.0489),
                load_sensitivity=0.0, trail_m=0.0, mu_slide=0.8)

PRESETS: dict[str, VehicleParams] = {
    "default": VehicleParams(),
    # m, I_z, I_Phi_s, I_y_s, a, a + b, (T_f + T_r) / 2 and h_cg of vehiclemodels.parameters_vehicle{1,2,3}
    "ford_escort": VehicleParams(name="ford_escort", mass_kg=1225.8878, yaw_inertia=1538.8534,
                                 roll_inertia=244.0472, pitch_inertia=1342.2598,
                                 wheelbase_m=0.8839 + 1.5088, cg_to_front_m=0.8839, track_m=1.4067,
                                 cg_height_m=0.5578, max_power_w=60_000.0,
                                 brake_torque_front_nm=1800.0, brake_torque_rear_nm=1000.0, **_CR_TYRE),
    "bmw_320i": VehicleParams(name="bmw_320i", mass_kg=1093.2952, yaw_inertia=1791.5995,
                              roll_inertia=207.2652, pitch_inertia=1565.8179,
                              wheelbase_m=1.1562 + 1.4227, cg_to_front_m=1.1562, track_m=1.3754,
                              cg_height_m=0.5749, max_power_w=110_000.0,
                              brake_torque_front_nm=1800.0, brake_torque_rear_nm=1000.0, **_CR_TYRE),
    "vw_vanagon": VehicleParams(name="vw_vanagon", mass_kg=1478.898, yaw_inertia=2473.1177,
                                roll_inertia=479.8843, pitch_inertia=2204.3227,
                                wheelbase_m=1.1508 + 1.3211, cg_to_front_m=1.1508, track_m=1.5591,
                                cg_height_m=0.7478, max_power_w=70_000.0, drag_cda_m2=1.2,
                                brake_torque_front_nm=2400.0, brake_torque_rear_nm=1300.0, **_CR_TYRE),
}


def preset(name) -> VehicleParams:
    """The preset ``name``, or the parameter file ``name`` (a ``.json`` path: every field of
    :class:`VehicleParams` except ``name``); one-line ``ValueError`` for an unknown name, a
    missing / unknown / non-physical value."""
    if isinstance(name, VehicleParams):
        return name.check()
    if isinstance(name, str) and name.endswith(".json"):
        return from_file(name)
    if not isinstance(name, str) or name not in PRESETS:
        raise ValueError(f"unknown vehicle {name!r}; valid: {', '.join(PRESETS)} or a .json parameter file")
    return PRESETS[name]


def from_file(path: str) -> VehicleParams:
    """Vehicle parameters from a JSON object with every field of :class:`VehicleParams`
    (``name`` optional: the file's path); a one-line ``ValueError`` names what is wrong."""
    import json

    try:
        raw = json.loads(Path(path).read_text())
    except OSError as exc:
        raise ValueError(f"vehicle parameter file {path!r}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"vehicle parameter file {path!r}: not JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"vehicle parameter file {path!r}: expected a JSON object")
    names = [f.name for f in fields(VehicleParams)]
    unknown = sorted(set(raw) - set(names))
    if unknown:
        raise ValueError(f"vehicle parameter file {path!r}: unknown parameter {unknown[0]!r}")
    missing = [n for n in names if n not in raw and n != "name"]
    if missing:
        raise ValueError(f"vehicle parameter file {path!r}: missing parameter {missing[0]!r}")
    if not isinstance(raw.get("abs", True), bool):
        raise ValueError(f"vehicle parameter file {path!r}: abs={raw['abs']!r}: expected true or false")
    raw["name"] = path
    try:
        return VehicleParams(**raw).check()
    except ValueError as exc:
        raise ValueError(f"vehicle parameter file {path!r}: {exc}") from None


#: Multiplies the stability bound of the low-speed lateral damper (see the module docstring).
LOW_SPEED_FACTOR = 1.0


class TyreSystem:
    """Index arrays and per-wheel constants of the cars in one model; :meth:`apply` is the
    force law (vectorised over every wheel of every car: (W,) arrays, W = 4 x cars)."""

    def __init__(self, model: mujoco.MjModel, prefixes: tuple[str, ...], params: dict[str, VehicleParams]):
        self.prefixes = prefixes
        self.params = params

        def oid(kind, name):
            i = mujoco.mj_name2id(model, kind, name)
            if i < 0:
                raise KeyError(f"car element {name!r} ({kind.name}) not in model")
            return i

        B, J, A, Gm, S, Si = (mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_ACTUATOR,
                              mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_SENSOR, mujoco.mjtObj.mjOBJ_SITE)
        knuckle, susp, geom, brake, hold, drive, site, vel_s, pos_s, rate_s, steer, touch_s = ([] for _ in range(12))
        per = {k: [] for k in ("mu", "mu_slide", "b", "c", "e", "trail", "ls", "tb", "kh", "ch", "crr", "fz0", "abs", "abs_eff")}
        chassis = []
        for p in prefixes:
            vp = params[p]
            ch = oid(B, p + car.CHASSIS)
            chassis.append(ch)
            total = float(model.body_subtreemass[ch])
            for k, c in enumerate(car.CORNERS):
                w = oid(B, p + car.WHEEL_BODIES[k])
                knuckle.append(int(model.body_parentid[w]))
                susp.append(oid(J, p + car.SUSPENSION_JOINTS[k]))
                sj_name = car.CORNER_STEER_JOINTS[k]
                steer.append(oid(J, p + sj_name) if sj_name else -1)
                geom.append(oid(Gm, p + car.TYRE_GEOMS[k]))
                brake.append(oid(A, p + car.BRAKE_ACTUATORS[k]))
                hold.append(oid(A, p + car.HOLD_ACTUATORS[k]))
                drive.append(oid(A, p + car.DRIVE_BY_CORNER[k]) if car.DRIVE_BY_CORNER[k] else -1)
                site.append(oid(Si, p + car.HUB_SITES[k]))
                vel_s.append(int(model.sensor_adr[oid(S, p + car.HUB_VELOCITY_SENSORS[k])]))
                pos_s.append(int(model.sensor_adr[oid(S, p + car.SUSPENSION_POS_SENSORS[k])]))
                rate_s.append(int(model.sensor_adr[oid(S, p + car.SUSPENSION_VEL_SENSORS[k])]))
                touch_s.append(int(model.sensor_adr[oid(S, p + car.TYRE_CONTACT_SENSORS[k])]))
                front = c in ("fl", "fr")
                share = (vp.wheelbase_m - vp.cg_to_front_m) / vp.wheelbase_m if front else vp.cg_to_front_m / vp.wheelbase_m
                per["fz0"].append(total * G * share / 2)
                per["mu"].append(vp.mu)
                per["mu_slide"].append(vp.mu_slide)
                per["b"].append(vp.mf_b)
                per["c"].append(vp.mf_c)
                per["e"].append(vp.mf_e)
                per["trail"].append(vp.trail_m)
                per["ls"].append(vp.load_sensitivity)
                per["tb"].append(vp.brake_torque_front_nm if front else vp.brake_torque_rear_nm)
                per["kh"].append(vp.brake_hold_stiffness)
                per["ch"].append(vp.brake_hold_damping)
                per["crr"].append(vp.rolling_resistance)
                per["abs"].append(vp.abs)
                per["abs_eff"].append(vp.abs_efficiency)
        P = {k: np.array(v, dtype=float) for k, v in per.items()}
        W = self.nw = len(knuckle)
        self.p = P
        self.knuckle = np.array(knuckle)
        self.site = np.array(site)
        self.chassis = np.array(chassis)
        vs = np.array(vel_s)
        # one sensordata gather: rows v_long, v_lat, suspension q, suspension qdot, contacts found
        self.sens_idx = np.concatenate([vs, vs + 1, np.array(pos_s), np.array(rate_s), np.array(touch_s)])
        dr = np.array(drive)
        driven = dr >= 0
        # drive torque command per wheel (a non-driven wheel reads its brake's ctrl, with gain 0)
        self.ctrl_idx = np.where(driven, dr, np.array(brake))
        self.drive_gain = np.where(driven, 1.0, 0.0) / model.geom_size[np.array(geom), 0]
        self.hold_ctrl = np.array(hold)
        # one act gather: brake pre-sliding deflection, brake (lagged command)
        self.act_idx = np.concatenate([model.actuator_actadr[self.hold_ctrl], model.actuator_actadr[np.array(brake)]])
        if (self.act_idx < 0).any():
            raise ValueError("car model without brake / hold actuator states (vehicle.xml predates the tyre model)")
        self.radius = model.geom_size[np.array(geom), 0].copy()
        sj = np.array(susp)
        k_susp = model.jnt_stiffness[sj]
        self.k_susp = k_susp
        self.c_susp = model.dof_damping[model.jnt_dofadr[sj]].copy()
        self.q_spring = model.qpos_spring[model.jnt_qposadr[sj]].copy()
        self.m_unsprung = model.body_subtreemass[self.knuckle].copy()
        self._susp_qadr = model.jnt_qposadr[sj].copy()
        self.abs_all = bool(P["abs"].all())
        self.locking = P["abs"] == 0
        # folded constants
        self.mu_a = P["mu"] * (1.0 + P["ls"])  # mu = mu_a - mu_b F_z (linear load sensitivity)
        self.mu_b = P["mu"] * P["ls"] / P["fz0"]
        self.mu_floor = 0.3 * P["mu"]
        self.long_share = P["abs_eff"]
        self.brake_gain = P["tb"] / self.radius
        self.inv_kh = 1.0 / P["kh"]
        self.kh, self.ch = P["kh"], P["ch"]
        self.b, self.c, self.e, self.neg_trail = P["b"], P["c"], P["e"], -P["trail"]
        self.crr = P["crr"]
        self.wheel_of_geom = np.full(model.ngeom, W, dtype=np.int64)
        self.wheel_of_geom[np.array(geom)] = np.arange(W)
        self.drag_q = np.repeat([0.5 * params[p].air_density * params[p].drag_cda_m2 / 4 for p in prefixes], 4)
        self.dt = float(model.opt.timestep)
        m_corner = np.repeat([float(model.body_subtreemass[c]) / 8.0 for c in chassis], 4)
        c_alpha = P["b"] * P["c"] * P["mu"] * P["fz0"]
        self.v_low = np.maximum(1.0, LOW_SPEED_FACTOR * c_alpha * self.dt / m_corner)
        self.inv_dt = 1.0 / self.dt
        self._out = np.zeros((W, 6))
        self._g = None
        self.locking_f = self.locking.astype(float)
        self.mu_slide = P["mu_slide"]
        self._kernel = kernel()
        if self._kernel is not None:
            self._kp = np.ascontiguousarray(np.stack([np.broadcast_to(getattr(self, k), (W,)) for k in _KERNEL_PARAMS]))
            ch4 = np.repeat(self.chassis, 4)
            st = np.array(steer)
            rows = [self.sens_idx[:W], self.sens_idx[W:2 * W], self.sens_idx[2 * W:3 * W], self.sens_idx[3 * W:4 * W],
                    self.sens_idx[4 * W:],
                    self.ctrl_idx, self.act_idx[:W], self.act_idx[W:], self.hold_ctrl, self.knuckle, self.site,
                    ch4, model.jnt_dofadr[model.body_jntadr[ch4]], model.jnt_dofadr[sj], sj,
                    np.where(st >= 0, model.jnt_dofadr[np.maximum(st, 0)], -1), st]
            self._ki = np.ascontiguousarray(np.concatenate(rows).astype(np.int32))
            self._kdata: tuple | None = None  # (weakref to MjData, pointer array)

    def rest_deflection(self, m: mujoco.MjModel) -> np.ndarray:
        """Suspension deflection per wheel at rest on flat ground (spring carries the static
        corner load less the unsprung weight)."""
        return self.q_spring + (self.p["fz0"] - self.m_unsprung * G) / self.k_susp

    def place_at_rest(self, m: mujoco.MjModel, d: mujoco.MjData, car_index: int) -> None:
        """Set car ``car_index``'s suspension joints to their rest deflection (a spawned car
        then starts on its springs instead of dropping onto them)."""
        w = slice(4 * car_index, 4 * car_index + 4)
        d.qpos[self._susp_qadr[w]] = self.rest_deflection(m)[w]

    def normal_load(self, m: mujoco.MjModel, d: mujoco.MjData, q=None, qd=None, found=None) -> np.ndarray:
        """F_z per wheel: suspension force + unsprung weight, 0 without a tyre contact."""
        if q is None:
            _, _, q, qd, found = d.sensordata[self.sens_idx].reshape(5, self.nw)
        g = m.opt.gravity[2]
        if g != self._g:  # gravity may be tilted / changed at run time
            self._g = g
            self._fz_const = -self.k_susp * self.q_spring - self.m_unsprung * g
        fz = self.k_susp * q + self.c_susp * qd + self._fz_const
        return np.maximum(fz, 0.0) * (found > 0.0)

    def forces(self, m: mujoco.MjModel, d: mujoco.MjData):
        """(F_long, F_lat, F_z) per wheel in the steered wheel frame; also writes the rate of
        the brake's pre-sliding deflection into ``d.ctrl`` (the ``_hold`` integrators)."""
        vl, vt, q, qd, found = d.sensordata[self.sens_idx].reshape(5, self.nw)
        fz = self.normal_load(m, d, q, qd, found)
        drv = d.ctrl[self.ctrl_idx]
        x, brk = d.act[self.act_idx].reshape(2, self.nw)
        f_long, f_lat, rate = self.law(vl, vt, fz, drv, brk, x)
        d.ctrl[self.hold_ctrl] = rate
        return f_long, f_lat, fz

    def law(self, vl, vt, fz, drv, brk, x):
        """The force law on (W,) arrays: hub velocity (forward, left), normal load, drive torque,
        brake command, brake pre-sliding deflection -> (F_long, F_lat, d x / dt)."""
        fmax = np.maximum(self.mu_a - self.mu_b * fz, self.mu_floor) * fz
        # lateral: Magic Formula on tan(slip angle) = v_lat / |v_long|
        avl = np.abs(vl)
        ba = vt * self.b / np.maximum(avl, self.v_low)
        f_lat = np.sin(self.c * np.arctan(ba - self.e * (ba - np.arctan(ba))))
        # drive: torque / radius (the powertrain limits its power)
        # brake + rolling resistance: Coulomb friction with a pre-sliding spring, whose
        # deflection x lives in act (holds a stopped car on a slope up to the brake's capacity)
        cap = brk * self.brake_gain + self.crr * fz
        xlim = cap * self.inv_kh
        xc = np.minimum(np.maximum(x, -xlim), xlim)
        rate = (xc - x) * self.inv_dt + vl  # next x = xc + v dt
        f_brake = np.minimum(np.maximum(self.kh * xc + self.ch * vl, -cap), cap)
        # friction ellipse; ABS / traction control: the longitudinal demand is capped at
        # abs_efficiency of the grip
        flmax = fmax * self.long_share
        f_long = np.minimum(np.maximum(drv * self.drive_gain - f_brake, -flmax), flmax)
        f_lat *= -np.sqrt(np.maximum(fmax * fmax - f_long * f_long, 0.0))
        if not self.abs_all:  # a locked wheel slides at mu_slide against its patch velocity
            locked = self.locking & (brk * self.brake_gain > fmax) & (np.abs(vl) > 0.5)
            if locked.any():
                fs = self.p["mu_slide"] * fz / np.maximum(np.hypot(vl, vt), 1e-6)
                f_long = np.where(locked, -fs * vl, f_long)
                f_lat = np.where(locked, -fs * vt, f_lat)
        # aerodynamic drag, shared by the four hubs (outside the friction ellipse)
        return f_long - self.drag_q * vl * avl, f_lat, rate

    def apply(self, m: mujoco.MjModel, d: mujoco.MjData) -> None:
        """Apply the tyre forces (at the contact patches) and write the brake hold rates into
        ``d.ctrl``. The compiled kernel writes the forces into the cars' entries of
        ``d.qfrc_applied`` through each knuckle's Jacobian (what ``mj_applyFT`` does, cheaper
        than MuJoCo's per-body ``xfrc_applied`` path); the numpy reference writes the same
        forces as ``d.xfrc_applied`` of the knuckles."""
        if self._kernel is not None:
            kd = self._kdata
            if kd is None or kd[0]() is not d:
                ptrs = np.array([a.ctypes.data for a in (d.sensordata, d.ctrl, d.act, d.qfrc_applied, d.site_xmat,
                                                         m.opt.gravity, d.site_xpos, d.xpos, d.xmat, d.xaxis,
                                                         d.xanchor)], dtype=np.uintp)
                kd = self._kdata = (weakref.ref(d), ptrs, (self.nw, self._kp.ctypes.data, self._ki.ctypes.data,
                                                           ptrs.ctypes.data, self.inv_dt))
            if self._kernel(*kd[2]):
                raise RuntimeError("tyre kernel refused its input")
            return
        self.apply_numpy(m, d)

    def apply_numpy(self, m: mujoco.MjModel, d: mujoco.MjData) -> None:
        """:meth:`apply` on the numpy reference path."""
        f_long, f_lat, _ = self.forces(m, d)
        xm = d.site_xmat[self.site]  # steered knuckle frames: columns forward, left, up
        fx = f_long * xm[:, 0] + f_lat * xm[:, 1]
        fy = f_long * xm[:, 3] + f_lat * xm[:, 4]
        # contact patch relative to the hub (= the knuckle's centre of mass): a radius below,
        # a trail behind; torque = offset x force
        t = -self.neg_trail
        ox, oy, oz = -t * xm[:, 0], -t * xm[:, 3], -self.radius - t * xm[:, 6]
        out = self._out
        out[:, 0] = fx
        out[:, 1] = fy
        out[:, 3] = -oz * fy
        out[:, 4] = oz * fx
        out[:, 5] = ox * fy - oy * fx
        d.xfrc_applied[self.knuckle] = out


def tyre_forces(s: TyreSystem, wheel: int, v_long: float, v_lat: float, fz: float,
                torque: float = 0.0, brake: float = 0.0) -> tuple[float, float]:
    """(F_long, F_lat) of one wheel of ``s`` for a given hub velocity and load (no state:
    the brake's pre-sliding spring is taken as slipping). For plots and tests."""
    n = s.nw
    vl, vt, f, tq, br = (np.full(n, float(v)) for v in (v_long, v_lat, fz, torque, brake))
    x = np.sign(vl) * (br * s.brake_gain + s.crr * f) * s.inv_kh
    fl, ft, _ = s.law(vl, vt, f, tq * (s.drive_gain > 0), br, x)
    return float(fl[wheel]), float(ft[wheel])


# ---- presets in the model --------------------------------------------------------------------
#: Name of the model text element that names a car's preset (prefixed like the car's elements).
PRESET_TEXT = car.PRESET_TEXT
_UNSPRUNG_KG = UNSPRUNG_KG
_REST_Z = car.REST_HEIGHT_M


def car_spec(vehicle="default") -> mujoco.MjSpec:
    """vehicle.xml as an ``MjSpec`` with the preset's mass, yaw inertia, axle positions, track,
    CG height and suspension rate (same static sag) applied; the preset's name goes into a
    text element ``vehicle_preset`` that :func:`system` reads."""
    vp = preset(vehicle)
    spec = mujoco.MjSpec.from_file(str(car.VEHICLE_XML))
    _edit(spec, vp)
    return spec


def _preset_record(vp: VehicleParams) -> str:
    """What the model's text element holds: a preset's name when ``vp`` is that preset, else
    every parameter as JSON, so the tyre law reads the same values the model was built with (a
    parameter file edited or removed later changes nothing)."""
    import json
    from dataclasses import asdict

    return vp.name if PRESETS.get(vp.name) == vp else json.dumps(asdict(vp), sort_keys=True)


def _edit(spec: mujoco.MjSpec, vp: VehicleParams, prefix: str = "") -> None:
    spec.add_text(name=prefix + PRESET_TEXT, data=_preset_record(vp))
    if vp == PRESETS["default"]:
        return
    ch = spec.body(prefix + car.CHASSIS)
    sprung = vp.mass_kg - 4 * _UNSPRUNG_KG
    a, b, t = vp.cg_to_front_m, vp.wheelbase_m - vp.cg_to_front_m, vp.track_m / 2
    corners = {"fl": (a, t), "fr": (a, -t), "rl": (-b, t), "rr": (-b, -t)}
    for k, c in enumerate(car.CORNERS):
        x, y = corners[c]
        body = spec.body(prefix + car.CORNER_BODIES[k])
        body.pos = [x, y, body.pos[2]]
    # yaw inertia about the CG: sprung part + the corners' point masses
    izz = vp.yaw_inertia - 4 * _UNSPRUNG_KG * (((a + b) / 2) ** 2 + t * t)
    if izz <= 0:
        raise ValueError(f"vehicle parameter yaw_inertia={vp.yaw_inertia!r}: smaller than the "
                         "wheels' own contribution; raise it")
    scale = sprung / (car.MASS_KG - 4 * _UNSPRUNG_KG)
    ch.mass = sprung
    ch.inertia = [vp.roll_inertia, vp.pitch_inertia, izz]
    # CG height at rest: sprung CG so that the whole car's CG sits at cg_height_m
    h_s = (vp.mass_kg * vp.cg_height_m - 4 * _UNSPRUNG_KG * car.WHEEL_RADIUS_M) / sprung
    ch.ipos = [0.0, 0.0, h_s - _REST_Z]
    for name in car.SUSPENSION_JOINTS:
        j = spec.joint(prefix + name)
        j.stiffness = [vp.spring_n_per_m * scale, 0.0, 0.0]
        j.damping = [vp.damper_ns_per_m * math.sqrt(scale), 0.0, 0.0]


def car_model(vehicle="default", scene: bool = True) -> mujoco.MjModel:
    """The stand-alone car (``scene.xml``: flat floor and the ``home`` keyframe) with a preset."""
    vp = preset(vehicle)
    spec = mujoco.MjSpec.from_file(str(car.SCENE_XML if scene else car.VEHICLE_XML))
    _edit(spec, vp)
    return spec.compile()


def _model_params(model: mujoco.MjModel, prefixes) -> dict[str, VehicleParams]:
    out = {}
    for p in prefixes:
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXT, p + PRESET_TEXT)
        if i < 0:
            out[p] = PRESETS["default"]
            continue
        adr, n = model.text_adr[i], model.text_size[i]
        record = bytes(model.text_data[adr: adr + n - 1]).decode()
        if record.startswith("{"):
            import json

            out[p] = VehicleParams(**json.loads(record)).check()
        else:
            out[p] = preset(record)
    return out


# ---- the compiled kernel ------------------------------------------------------------------
#: Rows of the kernel's parameter block (TyreSystem attribute names), in tyres_kernel.c's order.
_KERNEL_PARAMS = ("k_susp", "c_susp", "q_spring", "m_unsprung", "mu_a", "mu_b", "mu_floor", "b", "c", "e",
                  "v_low", "drive_gain", "brake_gain", "crr", "inv_kh", "kh", "ch", "long_share", "drag_q",
                  "radius", "neg_trail", "locking_f", "mu_slide")
_KERNEL_SRC = Path(__file__).with_name("tyres_kernel.c")
_KERNEL = None  # ctypes function, False when unavailable


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "crrl_mj"


def kernel():
    """The compiled force law (``tyres_kernel.c``), built on first use with the system C
    compiler into ``~/.cache/crrl_mj`` (keyed by the source's hash); ``None`` where no compiler
    works or ``CRRL_TYRES_C=0`` (then the numpy reference runs: same formulas)."""
    global _KERNEL
    if os.environ.get("CRRL_TYRES_C", "1") == "0":
        return None
    if _KERNEL is None:
        _KERNEL = False
        try:
            src = _KERNEL_SRC.read_bytes()
            tag = hashlib.sha256(src + platform.machine().encode()).hexdigest()[:16]
            out = _cache_dir() / f"tyres_kernel-{tag}.so"
            if not out.exists():
                out.parent.mkdir(parents=True, exist_ok=True)
                cc = os.environ.get("CC", "cc")
                tmp = out.with_suffix(f".{os.getpid()}.tmp")
                subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(tmp), str(_KERNEL_SRC), "-lm"],
                               check=True, capture_output=True, timeout=120)
                os.replace(tmp, out)
            lib = ctypes.CDLL(str(out))
            f = lib.crrl_tyres
            f.restype = ctypes.c_int
            f.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double]
            _KERNEL = f
        except (OSError, subprocess.SubprocessError) as exc:
            _KERNEL = False
            import warnings

            warnings.warn(f"crrl_mj: the tyre force law could not be compiled ({type(exc).__name__}: "
                          f"{str(exc)[:120]}); the numpy reference runs instead (same forces, ~35x slower "
                          "per substep). Install a C compiler (cc) or set CRRL_TYRES_C=0 to silence this.",
                          RuntimeWarning, stacklevel=2)
    return _KERNEL or None


# ---- the process-global dispatcher ---------------------------------------------------------
_SYSTEMS: dict[int, tuple[weakref.ref, TyreSystem | None]] = {}
_CONFIG: dict[int, tuple[weakref.ref, dict[str, VehicleParams]]] = {}


def find_prefixes(model: mujoco.MjModel) -> tuple[str, ...]:
    """Attachment prefixes of every car in ``model`` ("" for a stand-alone car)."""
    out = []
    for b in range(model.nbody):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or ""
        if name.endswith(car.CHASSIS):
            p = name[: -len(car.CHASSIS)]
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, p + car.WHEEL_BODIES[0]) >= 0 and \
                    mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, p + car.HOLD_ACTUATORS[0]) >= 0:
                out.append(p)
    return tuple(out)


def configure(model: mujoco.MjModel, params: dict[str, VehicleParams] | VehicleParams) -> None:
    """Use ``params`` (one set, or prefix -> set) for the cars of ``model``."""
    key = model._address
    if isinstance(params, VehicleParams):
        params = {p: params for p in find_prefixes(model)}
    _CONFIG[key] = (weakref.ref(model), dict(params))
    _SYSTEMS.pop(key, None)


def system(model: mujoco.MjModel) -> TyreSystem | None:
    """The tyre system of ``model`` (built on first use; None for a model without cars)."""
    key = model._address
    hit = _SYSTEMS.get(key)
    # a changed timestep (dt, v_low and the hold spring's rate are folded in) builds it anew
    if hit is not None and hit[0]() is model and (hit[1] is None or hit[1].dt == float(model.opt.timestep)):
        return hit[1]
    prefixes = find_prefixes(model)
    sys_ = None
    if prefixes:
        conf = _CONFIG.get(key)
        given = conf[1] if conf is not None and conf[0]() is model else {}
        from_model = _model_params(model, prefixes)
        params = {p: given.get(p, from_model[p]) for p in prefixes}
        sys_ = TyreSystem(model, prefixes, params)
    if len(_SYSTEMS) > 64:  # drop entries of freed models
        for k in [k for k, (ref, _) in _SYSTEMS.items() if ref() is None]:
            del _SYSTEMS[k]
    _SYSTEMS[key] = (weakref.ref(model), sys_)
    return sys_


def step(model: mujoco.MjModel, data: mujoco.MjData, nstep: int = 1) -> None:
    """``mujoco.mj_step`` with the tyre forces: ``mj_step1`` (kinematics, contacts,
    velocities), the forces of :meth:`TyreSystem.apply`, ``mj_step2`` (actuation, constraints,
    integration). A model without cars steps as with ``mj_step``."""
    s = system(model)
    if s is None:
        mujoco.mj_step(model, data, nstep)
        return
    step1, step2, apply = mujoco.mj_step1, mujoco.mj_step2, s.apply
    for _ in range(nstep):
        step1(model, data)
        apply(model, data)
        step2(model, data)


__all__ = ["PRESETS", "TyreSystem", "VehicleParams", "car_model", "car_spec", "configure", "find_prefixes",
           "preset", "step", "system", "tyre_forces"]
