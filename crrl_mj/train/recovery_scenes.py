"""Crafted recovery scenes on the real simulator, shared by the tests and the benchmark.

The wall scene: V2 stalled nose-first against a building (PPO pushing on), then a recovery
arbiter takes over, wired exactly as :class:`~crrl_mj.train.gym_env.DrivingGymEnv` wires it
(state before the action, executed command to the simulator). It is the scene behind the
default ``recovery_hold`` (docs/recovery.md; ``tests/train/test_recovery_arbiter.py``;
``python benchmarks/bench_recovery_dynamics.py --wall``).

The off-road scene: V2 driving 3-4 m beside its lane (on the sidewalk, past the kerb) with PPO
drifting, the off-road trigger fires and the recovery must bring it back within 2 m of the
lane. It is the scene behind the default ``off_road_candidates="lane_seek"``
(``tests/train/test_recovery_offroad.py``; ``bench_recovery_dynamics.py --offroad``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from crrl_mj.train.recovery import RecoveryArbiter, RecoveryConfig, VehicleState, make_selector

WALL = "north_building9"
"""A building beside the ``straight`` road (seed 0 world), its south face towards the road."""


@dataclass(frozen=True)
class _Risk:
    collision: np.ndarray
    failure: np.ndarray
    valid: np.ndarray


class PreferReverseWhenBlocked:
    """Hand-built risk model: with the nose against something (``state["blocked"]``) reverse
    is safe (0.2) and forward is not (0.9); once free, forward is safe (0.05). Steer adds
    0.05 x |steer|. Makes risk-ranked selection choose reverse where it should."""

    def risk(self, state: Mapping[str, object], candidates: np.ndarray) -> _Risk:
        c = np.asarray(candidates, dtype=float)
        forward = 0.9 if state.get("blocked", False) else 0.05
        collision = np.where(c[:, 1] < 0.0, 0.2, forward) + 0.05 * np.abs(c[:, 0])
        return _Risk(collision, collision, np.ones(len(c), dtype=bool))


def wall_scene_env():
    """A camera-less ``straight`` world without traffic, no recovery of its own."""
    from crrl_mj.train.gym_env import DrivingGymEnv

    return DrivingGymEnv("straight", seed=0, recovery="none", num_npcs=0, num_pedestrians=0,
                         camera=False, terminate_on=(), max_steps=100_000)


def wall_trial(env, seed: int, selector: str, config: RecoveryConfig,
               push_steps: int = 40) -> tuple[float, str | None, int]:
    """One seeded trial: V2 placed 0.2 m from the wall (x +-5 m, yaw +-10 deg), pushed for
    ``push_steps`` at a throttle of 0.5-1.0 until pinned, then recovered.

    Returns the distance backed off (m, along its heading, best over the recovery), the first
    recovery's outcome (None if it had not ended) and its duration in steps.
    """
    from crrl_mj.assets import vehicle as car

    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    task, physics = env._base.task, env._base.physics
    wall = next(g for g in task.world.geoms if g.name == WALL)
    yaw = np.pi / 2 + np.deg2rad(rng.uniform(-10.0, 10.0))
    x = wall.pos[0] + rng.uniform(-5.0, 5.0)
    y = wall.pos[1] - wall.size[1] - car.LENGTH_M / 2 - 0.2
    task._spawn[1] = (x, y, yaw)
    task._place_ego(physics, 1)
    physics.forward()
    push = np.array([0.0, rng.uniform(0.5, 1.0)])
    for _ in range(push_steps):
        env.step(np.array([[0.0, 0.0], push]))
    obs = env._obs
    if not (obs["v2/collision_impulse"] > 0 and obs["v2/speed_kmh"] < 0.5):
        raise RuntimeError("wall scene: V2 is not pinned against the wall")
    start = np.array(obs["v2/position"][:2])
    heading = np.array([np.cos(yaw), np.sin(yaw)])
    backed = [0.0]

    def track_back_off(o) -> None:
        backed[0] = max(backed[0], float(np.dot(start - o["v2/position"][:2], heading)))

    outcome, duration, _ = _run_recovery(env, obs, config, selector, push, 0.1, config.timeout_steps + 5, rng,
                                         after_step=track_back_off)
    return backed[0], outcome, duration


SIDEWALK_TOP_M = 0.14
"""Height of the ``straight`` world's sidewalk (and kerb) top above the road."""


def offroad_trial(env, seed: int, selector: str, config: RecoveryConfig
                  ) -> tuple[float, float, str | None, int]:
    """One seeded trial: V2 placed 3-4 m to the right of its (westbound) lane, on the sidewalk,
    yaw along the lane +-15 deg, moving at 10-20 km/h, with PPO holding throttle 0.5 and a
    noisy steer; a recovery arbiter runs from the first step.

    Returns the start and the final lane offset magnitude (m), the first recovery's outcome
    (None if none ended) and its duration in steps.
    """
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    task, physics = env._base.task, env._base.physics
    lane_y = 1.75  # V2's westbound lane of the straight road (heading pi)
    yaw = np.pi + np.deg2rad(rng.uniform(-15.0, 15.0))
    x, y = rng.uniform(-5.0, 5.0), lane_y + rng.uniform(3.0, 4.0)
    task._spawn[1] = (x, y, yaw)
    task._place_ego(physics, 1)
    cars = physics.fleet.cars[1]
    data = physics.data
    data.qpos[cars.qpos_adr + 2] += SIDEWALK_TOP_M
    speed = rng.uniform(10.0, 20.0) / 3.6
    data.qvel[cars.qvel_adr:cars.qvel_adr + 2] = speed * np.array([np.cos(yaw), np.sin(yaw)])
    physics.fleet.applied[1] = (0.0, 0.5)
    physics.forward()
    ppo = np.array([0.0, 0.5])
    env.step(np.array([[0.0, 0.0], ppo]))
    obs = env._obs
    if not bool(obs["v2/off_road"]):
        raise RuntimeError("off-road scene: V2 is not off the road")
    start = abs(float(obs["v2/lane_offset_m"]))
    outcome, duration, obs = _run_recovery(env, obs, config, selector, ppo, 0.2, config.timeout_steps + 10, rng)
    return start, abs(float(obs["v2/lane_offset_m"])), outcome, duration


def _run_recovery(env, obs, config: RecoveryConfig, selector: str, ppo: np.ndarray, steer_noise: float,
                  max_steps: int, rng: np.random.Generator, after_step=None) -> tuple[str | None, int, dict]:
    """V2 under a fresh arbiter (``PreferReverseWhenBlocked`` risk) while PPO asks for ``ppo``
    plus Gaussian steer noise, until the first recovery ends or ``max_steps`` pass. Returns
    that recovery's outcome and duration (None, 0 if none ended) and the last observation;
    ``after_step(obs)`` sees every observation after an env step."""
    arbiter = RecoveryArbiter(config, make_selector(selector, config), PreferReverseWhenBlocked())
    for _ in range(max_steps):
        blocked = arbiter.contact.active or bool(obs["v2/collision_impulse"] > 0)
        state = VehicleState.from_observation(obs, "v2", {"blocked": blocked})
        out = arbiter.step(state, ppo + np.array([rng.normal(0.0, steer_noise), 0.0]))
        ends = [e for e in out.events if e["event"] == "end"]
        if ends:
            return ends[0]["outcome"], int(ends[0]["duration_steps"]), obs
        env.step(np.array([[0.0, 0.0], out.action]))
        obs = env._obs
        if after_step is not None:
            after_step(obs)
    return None, 0, obs
