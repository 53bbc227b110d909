"""Scenario factories (dm_control suite style) and the environment class."""

from __future__ import annotations

import functools

import dm_env
import numpy as np
from dm_control.mujoco import wrapper
from dm_control.rl import control

from crrl_mj.assets.roads import build_road
from crrl_mj.assets.scene import EGO_PREFIXES, compose
from crrl_mj.envs.physics import DrivingPhysics
from crrl_mj.envs.sensors import CollisionSensor
from crrl_mj.envs.task import CONTROL_TIMESTEP_S, DrivingTask, TaskOptions
from crrl_mj.envs.vehicle import CarFleet

DEFAULT_MAX_STEPS = 500  # the paper's episode length (25 s at 20 Hz)
PEDESTRIAN_SPACING_M = 2.0  # capacity: one pedestrian per 2 m of walkway


@functools.lru_cache(maxsize=32)
def scene_capacity(name: str, seed: int = 0) -> tuple[int, int]:
    """(NPC cars, pedestrians) scene ``name`` (world ``seed``) can hold.

    NPC cars: a greedy packing of points 0.5 m apart along every lane, each kept if it is
    ``SPAWN_CLEARANCE_M`` (12 m) from every kept one and clear of the ego spawn zones, the
    rule :class:`~crrl_mj.envs.traffic.Traffic` places NPCs by (random spots, 50 tries each),
    so a larger ``num_npcs`` could never be placed (without this check the extra ones stayed
    parked below the ground, silently). Measured: straight 59, roundabout 48, tjunction 41;
    random placement reaches ~45 / ~36 / ~32 of them. Pedestrians walk their paths without a
    clearance rule: one per 2 m of walkway.
    """
    from crrl_mj.envs.traffic import SPAWN_CLEARANCE_M, LaneTable

    world = build_road(name, seed)
    table = LaneTable(world.lanes)
    keep = np.array([(x, y, r) for x, y, r in world.keep_clear], dtype=float).reshape(-1, 3)
    placed: list[np.ndarray] = []
    for lane in range(len(table.length)):
        s = np.arange(0.0, table.length[lane], 0.5)
        xy, _ = table.pose(np.full(len(s), lane), s)
        if len(keep):  # the same margin as Traffic.reset
            clear = (np.hypot(xy[:, None, 0] - keep[:, 0], xy[:, None, 1] - keep[:, 1]) >= keep[:, 2] + 10.0).all(axis=1)
            xy = xy[clear]
        for p in xy:
            if placed and np.min(np.hypot(*(np.asarray(placed) - p).T)) < SPAWN_CLEARANCE_M:
                continue
            placed.append(p)
    walkway = sum(float(np.linalg.norm(np.asarray(p[-1]) - np.asarray(p[0]))) for p in world.pedestrian_paths)
    return len(placed), int(walkway // PEDESTRIAN_SPACING_M)


class DrivingEnvironment(control.Environment):
    """``control.Environment`` that turns a physics divergence into a flagged truncation.

    MuJoCo warnings (dm_control raises ``PhysicsError``) or a non-finite state end the episode
    with ``StepType.LAST``, discount 1 (a truncation, not a terminal state), zero reward and the
    last good observation with ``physics_diverged=True``. The next ``reset()`` starts cleanly.
    """

    def step(self, action) -> dm_env.TimeStep:
        if self._reset_next_step:
            return self.reset()
        task: DrivingTask = self._task
        try:
            return super().step(action)
        except control.PhysicsError:
            task.diverged = True
            self._reset_next_step = True
            obs = task.last_observation()
            obs = type(obs)((k, np.copy(v)) for k, v in obs.items())
            obs["physics_diverged"] = np.bool_(True)
            return dm_env.TimeStep(dm_env.StepType.LAST, np.zeros(2), 1.0, obs)

    def reward_spec(self):
        """Per-ego reward: shape (2,) = (V1, V2)."""
        return self._task.reward_spec()

    def close(self) -> None:
        cam = getattr(self._task, "camera", None)
        if cam is not None:
            cam.close()
            self._task.camera = None
        super().close()


def make(name: str, *, seed: int = 0, max_steps: int = DEFAULT_MAX_STEPS, **options) -> DrivingEnvironment:
    """Build the environment for scenario ``name``; see ``crrl_mj.envs.load``."""
    if int(max_steps) <= 0:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps}")
    opts = TaskOptions(**options)
    world = build_road(name, seed)
    model, layout = compose(world, num_npcs=opts.num_npcs, num_pedestrians=opts.num_pedestrians,
                            vehicle=opts.vehicle)
    physics = DrivingPhysics.from_model(wrapper.MjModel(model))
    fleet = CarFleet(model, EGO_PREFIXES)
    wheels = [np.array([model.geom(f"{p}vehicle-{c}_tyre").id for c in ("fl", "fr", "rl", "rr")])
              for p in EGO_PREFIXES]
    physics.bind(fleet, world.lanes, CollisionSensor(model, [c.geom_ids for c in fleet.cars], wheels))
    task = DrivingTask(world, layout, opts, random=np.random.RandomState(seed))
    n_sub = int(round(CONTROL_TIMESTEP_S / model.opt.timestep))
    env = DrivingEnvironment(physics, task, time_limit=max_steps * CONTROL_TIMESTEP_S,
                             n_sub_steps=n_sub, legacy_step=False)
    # dm_control derives the step limit as time_limit / control_timestep in floating point:
    # 3 * 0.05 / 0.05 = 3.0000000000000004, so 210 of the values 1..3000 (3, 6, 12, 24, 29,
    # ...) would run one step too many. The limit is a count of control steps: set it exactly.
    env._step_limit = int(max_steps)
    return env
