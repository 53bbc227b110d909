"""``DrivingPhysics``: dm_control Physics with named read-outs, per-substep tyre forces
(:mod:`crrl_mj.envs.tyres`) and per-substep collision sensing."""

from __future__ import annotations

import mujoco
import numpy as np
from dm_control.mujoco import engine
from dm_control.rl import control

from crrl_mj.assets.roads.lanes import LaneGraph, LaneQuery
from crrl_mj.envs import tyres
from crrl_mj.envs.sensors import CollisionSensor
from crrl_mj.envs.vehicle import CarFleet


class DrivingPhysics(engine.Physics):
    """Physics of one driving scene. Call :meth:`bind` once after construction."""

    fleet: CarFleet
    lanes: LaneGraph
    collisions: CollisionSensor

    def bind(self, fleet: CarFleet, lanes: LaneGraph, collisions: CollisionSensor) -> None:
        self.fleet, self.lanes, self.collisions = fleet, lanes, collisions

    def step(self, nstep: int = 1) -> None:
        """Advance ``nstep`` substeps (``mj_step1``, tyre forces, ``mj_step2``: the same as
        :func:`crrl_mj.envs.tyres.step`), accumulating collision impulses after each one."""
        m, d = self.model.ptr, self.data.ptr
        accumulate = self.collisions.accumulate
        s = tyres.system(m)
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        apply = s.apply if s is not None else None
        with self.check_invalid_state():
            for _ in range(nstep):
                step1(m, d)
                if apply is not None:
                    apply(m, d)
                step2(m, d)
                accumulate(m, d)
            if not np.isfinite(d.qpos).all():
                raise control.PhysicsError("non-finite physics state")

    # ---- named read-outs (arrays over the egos, in fleet order) --------------------------
    def ego_positions(self) -> np.ndarray:
        return self.fleet.position(self.data.ptr)

    def ego_yaws(self) -> np.ndarray:
        return self.fleet.yaw(self.data.ptr)

    def speed_kmh(self) -> np.ndarray:
        return self.fleet.speed_kmh(self.data.ptr)

    def forward_speed_kmh(self) -> np.ndarray:
        return self.fleet.forward_speed_kmh(self.data.ptr)

    def ego_velocities(self) -> np.ndarray:
        return self.fleet.velocity(self.data.ptr)

    def lane_state(self) -> LaneQuery:
        """Lane-centre deviation / heading error of every ego against its own lane."""
        return self.lanes.query(self.ego_positions()[:, :2], self.ego_yaws())

    def heading_error(self) -> np.ndarray:
        return self.lane_state().heading_error_rad
