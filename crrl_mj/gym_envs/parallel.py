"""Two-ego PettingZoo ``ParallelEnv``: V1 and V2 are both agents, each with its own reward.

>>> from crrl_mj.gym_envs import parallel_env
>>> env = parallel_env("tjunction")
>>> obs, infos = env.reset(seed=0)
>>> obs, rewards, terminations, truncations, infos = env.step({"v1": a1, "v2": a2})

Agents ``"v1"`` and ``"v2"``; per agent an action ``Box(-1, 1, (2,))`` (steer, throttle) and an
observation as in :mod:`crrl_mj.gym_envs.single_ego` (``observation="segmentation" | "policy" |
"nav"``). Rewards are per ego (``reward="pretrain" | "causal"``). The cars share one world, so
when one ego's failure ends the episode, that ego is *terminated* and the other *truncated*;
the step limit truncates both. Agents leave ``env.agents`` when their episode ends (PettingZoo's
rule); the per-episode summary is in ``infos[agent]["crrl_episode"]`` at the last step.
Requires ``pettingzoo`` (``pip install -e ".[marl]"``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

try:
    from pettingzoo import ParallelEnv
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError('crrl_mj.gym_envs.parallel needs pettingzoo: pip install -e ".[marl]"') from exc

from crrl_mj.envs.render import ChaseCamera
from crrl_mj.gym_envs.single_ego import (
    OBSERVATIONS,
    _choice,
    agent_action_space,
    agent_observation,
    agent_observation_space,
    close_world,
)

AGENTS = ("v1", "v2")


class DrivingParallelEnv(ParallelEnv):
    """Both egos of one world as PettingZoo agents; see the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20, "name": "crrl_mj_driving_v0"}

    def __init__(
        self,
        scenario: str = "tjunction",
        *,
        observation: str = "segmentation",
        render_mode: str | None = None,
        world_seed: int = 0,
        max_steps: int = 500,
        reward: str = "pretrain",
        terminate_on: tuple[str, ...] | None = None,
        num_npcs: int = 30,
        num_pedestrians: int = 10,
        telemetry: str | Path | None = None,
    ) -> None:
        from crrl_mj.envs.task import TERMINATIONS
        from crrl_mj.train.gym_env import DrivingGymEnv

        self.observation_kind = _choice("observation", observation, OBSERVATIONS)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r} is not supported; use None or 'rgb_array'")
        self.render_mode = render_mode
        latent = None
        if self.observation_kind == "policy":
            from crrl_mj.train import artifacts

            latent = artifacts.shipped_encoder_path()
        self._world = DrivingGymEnv(
            scenario, seed=int(world_seed), max_steps=max_steps, drivers="policy", recovery="none",
            reward=reward, terminate_on=TERMINATIONS if terminate_on is None else tuple(terminate_on),
            telemetry=telemetry, num_npcs=num_npcs, num_pedestrians=num_pedestrians,
            camera=self.observation_kind != "nav", latent_encoder=latent,
        )
        space = agent_observation_space(self.observation_kind)
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self.observation_spaces = {a: space for a in AGENTS}
        self.action_spaces = {a: agent_action_space() for a in AGENTS}
        self._renderer = None

    def observation_space(self, agent: str):
        return self.observation_spaces[agent]

    def action_space(self, agent: str):
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, info = self._world.reset(seed=seed)
        self.agents = list(AGENTS)
        return ({a: agent_observation(obs, k, self.observation_kind) for k, a in enumerate(AGENTS)},
                {a: dict(info) for a in AGENTS})

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("the episode has ended for every agent; call reset() before step()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"step() needs an action for every live agent; missing: {', '.join(missing)}")
        joint = np.zeros((len(AGENTS), 2))
        for k, a in enumerate(AGENTS):
            act = np.asarray(actions[a], dtype=np.float64).reshape(-1)
            if act.shape != (2,) or not np.all(np.isfinite(act)):
                raise ValueError(f"action of {a} must be a finite (steer, throttle) pair, got {np.asarray(actions[a]).tolist()}")
            joint[k] = np.clip(act, -1.0, 1.0)
        obs, _, terminated, truncated, info = self._world.step(joint)
        failed = np.asarray(info.get("failed", np.zeros(2, bool)), dtype=bool)
        rewards = np.asarray(info["rewards"], dtype=np.float64)
        episode = info.pop("episode", None)
        out_obs, out_r, out_term, out_trunc, out_info = {}, {}, {}, {}, {}
        for k, a in enumerate(AGENTS):
            out_obs[a] = agent_observation(obs, k, self.observation_kind)
            out_r[a] = float(rewards[k])
            out_term[a] = bool(terminated and failed[k])
            out_trunc[a] = bool(truncated or (terminated and not failed[k]))
            out_info[a] = dict(info)
            if episode is not None:
                out_info[a]["crrl_episode"] = episode
        self.agents = [a for a in self.agents if not (out_term[a] or out_trunc[a])]
        return out_obs, out_r, out_term, out_trunc, out_info

    def render(self):
        if self.render_mode is None:
            return None
        if self._renderer is None:
            self._renderer = ChaseCamera(self._world._base.physics)
        return self._renderer.render()

    def close(self) -> None:
        close_world(self)

def parallel_env(scenario: str = "tjunction", **kwargs: Any) -> DrivingParallelEnv:
    """PettingZoo-style constructor: ``parallel_env("tjunction", observation="nav")``."""
    return DrivingParallelEnv(scenario, **kwargs)
