"""Test doubles for the evaluation tests.

- :class:`ScriptedEnv`: a two-car dm_env whose every observation comes from a per-episode
  script, for MCAP logs with known metrics (logged through the real ``TelemetryWrapper``).
- :class:`FakeDrivingGymEnv`: the interface of ``crrl_mj.train.gym_env.DrivingGymEnv`` on a
  tiny kinematic world: the real ``TelemetryWrapper`` and ``RecoveryArbiter``, MCAP output,
  ``reset(seed=...)`` replays an episode. :func:`make_fake_env` is its runner factory.
- :class:`FakePolicy` / :func:`load_fake_policy`: a frozen ``DrivingPolicy`` stand-in whose
  behaviour is read from the "checkpoint" file (JSON).

Everything here is importable by name, so spawned worker processes can unpickle the
factories (pytest puts this folder on ``sys.path``, and spawn passes ``sys.path`` on).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import dm_env
import numpy as np
from dm_env import specs

from crrl_mj.telemetry import TelemetryWrapper
from crrl_mj.train.recovery import (
    CausalRiskRanked,
    HeuristicCycling,
    RecoveryArbiter,
    RecoveryConfig,
    VehicleState,
)

VEHICLES = ("v1", "v2")
COLLISION_CODES = {"none": 0, "vehicle": 1, "pedestrian": 2, "static": 3}


# ----------------------------------------------------------------------------- scripted env
@dataclass
class VehicleScript:
    """Per-row values of one car for one episode; row 0 is the reset step."""

    speed_kmh: Sequence[float]
    xy: Sequence[tuple[float, float]]
    off_road: Sequence[bool]
    collision: Sequence[bool]
    reward: Sequence[float]
    """Per step (rows 1..T)."""
    respawned: Sequence[bool] | None = None

    @property
    def steps(self) -> int:
        return len(self.speed_kmh) - 1


class ScriptedEnv(dm_env.Environment):
    """Replays scripts: episode ``e`` uses ``scripts[e]`` = {vehicle: VehicleScript}."""

    def __init__(self, scripts: Sequence[Mapping[str, VehicleScript]]) -> None:
        self.scripts = list(scripts)
        self.episode = -1
        self.t = 0

    def _obs(self) -> dict[str, Any]:
        obs: dict[str, Any] = {}
        for v in VEHICLES:
            s = self.scripts[self.episode][v]
            t = self.t
            x, y = s.xy[t]
            speed = float(s.speed_kmh[t])
            obs[f"{v}/speed_kmh"] = np.array(speed)
            obs[f"{v}/position"] = np.array([x, y, 0.3 * (t % 2)])  # z bounces: not distance
            obs[f"{v}/velocity"] = np.array([speed / 3.6, 0.0, 0.0])
            obs[f"{v}/yaw"] = np.array(0.0)
            obs[f"{v}/controls"] = np.array([0.0, 0.3, 0.0, 0.0])
            obs[f"{v}/lane_offset_m"] = np.array(0.0)
            obs[f"{v}/heading_error_rad"] = np.array(0.0)
            obs[f"{v}/off_road"] = np.array(bool(s.off_road[t]))
            hit = bool(s.collision[t])
            obs[f"{v}/collision_impulse"] = np.array(12.0 if hit else 0.0)
            obs[f"{v}/collision_with"] = np.array(1 if hit else 0, np.int32)
            obs[f"{v}/stalled_steps"] = np.array(0, np.int32)
            obs[f"{v}/respawned"] = np.array(bool(s.respawned[t]) if s.respawned else False)
        obs["physics_diverged"] = np.array(False)
        return obs

    def reset(self) -> dm_env.TimeStep:
        self.episode += 1
        self.t = 0
        return dm_env.restart(self._obs())

    def step(self, action) -> dm_env.TimeStep:
        self.t += 1
        rewards = np.array([self.scripts[self.episode][v].reward[self.t - 1] for v in VEHICLES])
        if self.t >= self.scripts[self.episode]["v2"].steps:
            return dm_env.truncation(rewards, self._obs())
        return dm_env.transition(rewards, self._obs())

    def action_spec(self):
        return specs.BoundedArray((2, 2), np.float64, -1.0, 1.0)

    def observation_spec(self):
        return {}

    def reward_spec(self):
        return specs.Array((2,), np.float64)


# ----------------------------------------------------------------------------- kinematic env
class KinematicWorld(dm_env.Environment):
    """Two point cars on a straight lane with random blockages (stalls, collisions).

    Speed follows the throttle (first-order lag; negative throttle reverses); a "blockage"
    drawn from the episode's RNG stops a car for a while and counts as a collision on its
    first step; driving with |steer| > 0.5 for long drifts the car off the road.
    """

    def __init__(self, scenario: str, world_seed: int, max_steps: int) -> None:
        self.scenario = scenario
        self.world_seed = world_seed
        self.max_steps = max_steps
        self.rng = np.random.default_rng(world_seed)
        self.t = 0

    def seed_episode(self, seed: int) -> None:
        self.rng = np.random.default_rng([self.world_seed, seed])

    def _obs(self) -> dict[str, Any]:
        obs: dict[str, Any] = {}
        for k, v in enumerate(VEHICLES):
            speed = abs(self.speed[k])
            obs[f"{v}/speed_kmh"] = np.array(speed)
            obs[f"{v}/nav"] = np.array([self.throttle[k], speed, speed / 22, abs(self.y[k]) / 3, 0.0])
            obs[f"{v}/position"] = np.array([self.x[k], self.y[k], 0.0])
            obs[f"{v}/velocity"] = np.array([self.speed[k] / 3.6, 0.0, 0.0])
            obs[f"{v}/yaw"] = np.array(0.0)
            obs[f"{v}/controls"] = np.array([self.steer[k], self.throttle[k], 0.0,
                                             float(self.throttle[k] < 0)])
            obs[f"{v}/lane_offset_m"] = np.array(self.y[k])
            obs[f"{v}/heading_error_rad"] = np.array(0.0)
            obs[f"{v}/off_road"] = np.array(abs(self.y[k]) > 2.0)
            obs[f"{v}/collision_impulse"] = np.array(5.0 if self.hit[k] else 0.0)
            obs[f"{v}/collision_with"] = np.array(3 if self.hit[k] else 0, np.int32)
            obs[f"{v}/stalled_steps"] = np.array(0, np.int32)
            obs[f"{v}/segmentation"] = np.zeros((80, 160, 3), np.uint8)
        obs["physics_diverged"] = np.array(False)
        return obs

    def reset(self) -> dm_env.TimeStep:
        self.t = 0
        self.x = np.array([0.0, 41.0]) + self.rng.uniform(-1, 1, 2)
        self.y = self.rng.uniform(-0.5, 0.5, 2)
        self.speed = np.zeros(2)
        self.steer = np.zeros(2)
        self.throttle = np.zeros(2)
        self.blocked = np.zeros(2, dtype=int)
        self.hit = np.zeros(2, dtype=bool)
        return dm_env.restart(self._obs())

    def step(self, action) -> dm_env.TimeStep:
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2, 2), -1, 1)
        self.steer = 0.9 * self.steer + 0.1 * a[:, 0]
        self.throttle = 0.9 * self.throttle + 0.1 * a[:, 1]
        self.t += 1
        new_block = (self.blocked == 0) & (self.rng.random(2) < 0.03)
        self.blocked = np.where(new_block, self.rng.integers(20, 70, 2), np.maximum(self.blocked - 1, 0))
        self.hit = new_block
        target = np.where(self.throttle >= 0, 60.0 * self.throttle, 15.0 * self.throttle)
        self.speed += 0.2 * (target - self.speed)
        self.speed = np.where(self.blocked > 0, 0.0, self.speed)
        self.x += self.speed / 3.6 * 0.05
        self.y += 0.05 * self.steer * np.abs(self.speed) / 3.6
        reward = np.where(np.abs(self.speed) > 5, 1.0, -0.3) - 20.0 * self.hit
        if self.t >= self.max_steps:
            return dm_env.truncation(reward, self._obs())
        return dm_env.transition(reward, self._obs())

    def action_spec(self):
        return specs.BoundedArray((2, 2), np.float64, -1.0, 1.0)

    def observation_spec(self):
        return {}

    def reward_spec(self):
        return specs.Array((2,), np.float64)


class _Risk:
    collision: np.ndarray
    failure: np.ndarray
    valid: np.ndarray


class FakeRiskModel:
    """Prefers reverse and straight candidates (any deterministic ranking will do)."""

    def risk(self, state, candidates):
        c = np.asarray(candidates, dtype=np.float64)
        result = _Risk()
        result.collision = 0.1 + 0.3 * np.abs(c[:, 0]) + 0.1 * (c[:, 1] > 0)
        result.failure = result.collision + 0.05
        result.valid = np.ones(len(c), dtype=bool)
        return result


class FakeDrivingGymEnv:
    """``DrivingGymEnv``'s evaluation interface on :class:`KinematicWorld`."""

    def __init__(self, scenario: str = "straight", *, seed: int = 0, max_steps: int = 500,
                 recovery=("none", "heuristic"), risk_model=None, recovery_config=None,
                 reward: str = "causal", terminate_on=(), telemetry=None,
                 telemetry_metadata=None, log_images: bool = False) -> None:
        assert tuple(terminate_on) == (), "evaluation must not terminate episodes"
        self.world = KinematicWorld(scenario, seed, max_steps)
        config = recovery_config or RecoveryConfig()
        if "causal" in recovery and risk_model is None:
            raise ValueError("recovery 'causal' needs risk_model")
        model = FakeRiskModel() if risk_model is not None else None
        self.arbiters = []
        for mode in recovery:
            if mode == "none":
                self.arbiters.append(None)
            elif mode == "heuristic":
                self.arbiters.append(RecoveryArbiter(config, HeuristicCycling()))
            else:
                self.arbiters.append(RecoveryArbiter(config, CausalRiskRanked(), model))
        meta = {"scenario": scenario, "seed": seed, "step_limit": max_steps,
                **dict(telemetry_metadata or {})}
        self.telemetry = TelemetryWrapper(self.world, telemetry, meta, log_images=log_images,
                                          scene_every=0)
        self.episodes = 0
        self.obs = None

    def _observation(self, o):
        return {"segmentation": np.stack([o[f"{v}/segmentation"] for v in VEHICLES]),
                "nav": np.stack([o[f"{v}/nav"] for v in VEHICLES]).astype(np.float32)}

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.world.seed_episode(int(seed))
        for k, arb in enumerate(self.arbiters):
            if arb is not None:
                end = arb.reset(self.episodes)
                if end is not None:
                    self.telemetry.log_recovery_event(VEHICLES[k], end)
        ts = self.telemetry.reset()
        self.episodes += 1
        self.obs = ts.observation
        return self._observation(ts.observation), {"seed": seed}

    def step(self, action):
        requested = np.asarray(action, dtype=np.float64).reshape(2, 2)
        executed = requested.copy()
        recovering = [False, False]
        for k, arb in enumerate(self.arbiters):
            if arb is None:
                continue
            state = VehicleState.from_observation(self.obs, VEHICLES[k], {"speed_kmh": 0.0})
            out = arb.step(state, requested[k])
            executed[k], recovering[k] = out.action, out.recovering
            for event in out.events:
                self.telemetry.log_recovery_event(VEHICLES[k], event)
        for k, v in enumerate(VEHICLES):
            self.telemetry.annotate(v, {"recovering": recovering[k], "action": requested[k].tolist()})
        ts = self.telemetry.step(executed)
        self.obs = ts.observation
        terminated = False
        truncated = bool(ts.last())
        return self._observation(ts.observation), float(ts.reward[1]), terminated, truncated, {}

    def close(self):
        for k, arb in enumerate(self.arbiters):
            if arb is not None and arb.recovering:
                end = arb.reset(self.episodes)
                if end is not None:
                    self.telemetry.log_recovery_event(VEHICLES[k], end)
        self.telemetry.close()


def make_fake_env(task) -> FakeDrivingGymEnv:
    """Runner ``env_factory`` building :class:`FakeDrivingGymEnv` exactly like ``make_env``."""
    return FakeDrivingGymEnv(
        task.scenario, seed=task.world_seed, max_steps=task.max_steps, recovery=task.recovery,
        risk_model=task.risk_model,
        recovery_config=RecoveryConfig(timeout_steps=task.recovery_timeout),
        reward=task.reward, terminate_on=(), telemetry=task.mcap_path,
        telemetry_metadata=task.metadata(), log_images=task.log_images,
    )


# ----------------------------------------------------------------------------- policies
class FakePolicy:
    """Deterministic: throttle from the file; slows when fast; steers back to the lane."""

    def __init__(self, throttle: float, steer_gain: float) -> None:
        self.throttle = throttle
        self.steer_gain = steer_gain
        self.calls = 0

    def act(self, segmentation, nav):
        nav = np.asarray(nav, dtype=np.float32)
        assert segmentation is None or len(segmentation) == len(nav)
        self.calls += 1
        throttle = np.where(nav[:, 1] > 20.0, 0.0, self.throttle)
        steer = -self.steer_gain * nav[:, 3]
        return np.stack([steer, throttle], axis=1).astype(np.float32)


def load_fake_policy(path: str) -> FakePolicy:
    params = json.loads(Path(path).read_text())
    return FakePolicy(float(params["throttle"]), float(params.get("steer_gain", 0.0)))


def write_fake_checkpoints(folder: Path) -> dict[str, str]:
    """Fake ``pretrained``/``causal_trained``/``risk_model`` files for the config checks."""
    folder.mkdir(parents=True, exist_ok=True)
    pretrained = folder / "pretrained.pt"
    pretrained.write_text(json.dumps({"throttle": 0.25}))
    causal = folder / "causal.pt"
    causal.write_text(json.dumps({"throttle": 0.6, "steer_gain": 0.5}))
    risk = folder / "risk.pkl"
    risk.write_bytes(b"fake risk model")
    return {"pretrained": str(pretrained), "causal_trained": str(causal), "risk_model": str(risk)}
