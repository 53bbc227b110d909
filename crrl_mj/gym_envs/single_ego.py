"""Single-agent Gymnasium view of a crrl_mj world: the learner drives V2, V1 is part of the world.

Registered ids (``import crrl_mj`` registers them)::

    import gymnasium as gym
    import crrl_mj  # noqa: F401
    env = gym.make("crrl_mj/TJunction-v0", render_mode="rgb_array")   # also Straight-v0, Roundabout-v0

What a single-agent library sees:

- **action**: ``Box(-1, 1, (2,))`` = V2's ``(steer, throttle)`` (CARLA's convention: steer > 0 turns
  right, throttle < 0 reverses).
- **observation** (``observation=``): ``"segmentation"`` (default) ``Dict(segmentation=(80, 160, 3)
  uint8, nav=(5,) float32)``; ``"policy"``: the paper's 100-d policy input (95-d frozen-VAE latent +
  5 nav features, float32; imports torch); ``"nav"``: the 5 nav features only, no cameras (fast).
- **reward**: V2's (``reward="pretrain"``: SPEC 3's driving reward; ``"causal"``: SPEC 6's).
- **termination**: V2's own failure (``terminate_on``). A failure of V1 ends the world's episode
  too (both cars share it), which V2 sees as ``truncated=True`` with ``info["v1_failed"]``: it
  is not the learner's fault, so no value bootstrap should be cut there.
- **V1** (``v1_driver=``): ``"scripted"`` (the pure-pursuit lane follower, default, no torch) or
  ``"pretrained"`` (the frozen shipped driver, or ``v1_checkpoint=``; needs the cameras).
- **render**: ``render_mode="rgb_array"`` returns V2's chase camera (``v2/track``) at
  ``render_size`` (height, width), so ``gymnasium.wrappers.RecordVideo`` works; the frame rate is
  the control rate (``metadata["render_fps"] = 20``).
- ``info`` carries the world's per-step details (``rewards`` of both egos, ``executed``,
  ``speed_kmh``...); the per-episode summary is ``info["crrl_episode"]`` at the last step, so
  ``info["episode"]`` is left to ``RecordEpisodeStatistics``.

``env.spec.max_episode_steps`` is the env's ``max_steps`` (the world truncates there itself; no
``TimeLimit`` wrapper is added). ``gymnasium.make_vec(id, n, vectorization_mode="async")`` after
this process has rendered (any reset with cameras, or ``render()``) is refused in one line
naming ``vector_kwargs={"context": "spawn"}``: a forked worker cannot use the EGL context it
inherits and would hang (:func:`check_vector_start`); spawn works.

Seeding follows Gymnasium: ``reset(seed=s)`` starts the same episode for the same ``s``; the
world's props are fixed by ``world_seed``. Stepping after the episode ended is a
``RuntimeError`` telling you to call ``reset()``.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

if importlib.util.find_spec("triton") is not None:
    # a CUDA build of torch: triton's stack before dm_control's EGL renderer is imported just
    # below, else a later torch import (observation="policy", v1_driver="pretrained") crashes
    # (crrl_mj.train.worker); without triton there is nothing to order, and no torch import
    from crrl_mj.train.worker import preload_compiler_stack

    preload_compiler_stack()

from crrl_mj.assets import vehicle as car  # noqa: E402
from crrl_mj.envs.render import ChaseCamera  # noqa: E402

OBSERVATIONS = ("segmentation", "policy", "nav")
V1_DRIVERS = ("scripted", "pretrained")
NAV_DIM = 5
LATENT_DIM = 95


def _choice(name: str, value: str, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise ValueError(f"{name}={value!r} is not allowed; choose one of: {', '.join(allowed)}")
    return value


def agent_action_space() -> gym.spaces.Box:
    """One ego's action space: ``(steer, throttle)`` in ``[-1, 1]``."""
    return gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


def agent_observation_space(kind: str) -> gym.Space:
    """One ego's observation space for ``kind`` in ``OBSERVATIONS``."""
    nav = gym.spaces.Box(-np.inf, np.inf, (NAV_DIM,), np.float32)
    if kind == "nav":
        return nav
    if kind == "policy":
        return gym.spaces.Box(-np.inf, np.inf, (LATENT_DIM + NAV_DIM,), np.float32)
    seg = gym.spaces.Box(0, 255, (car.CAMERA_HEIGHT, car.CAMERA_WIDTH, 3), np.uint8)
    return gym.spaces.Dict({"segmentation": seg, "nav": nav})


def agent_observation(world_obs: dict[str, np.ndarray], row: int, kind: str) -> Any:
    """Ego ``row``'s observation (fresh arrays) from a :class:`DrivingGymEnv` observation."""
    nav = np.array(world_obs["nav"][row], dtype=np.float32)
    if kind == "nav":
        return nav
    if kind == "policy":
        return np.concatenate([world_obs["latent"][row], nav]).astype(np.float32)
    return {"segmentation": np.array(world_obs["segmentation"][row], dtype=np.uint8), "nav": nav}



#: processes in which one of these envs has rendered (a reset or step with cameras, render())
_RENDERED_PIDS: set[int] = set()


def _mark_rendered() -> None:
    import os

    _RENDERED_PIDS.add(os.getpid())


def rendered_in_this_process() -> bool:
    """Whether this process has rendered: one of these envs did (any GL driver), or Mesa's
    software rasteriser's ``llvmpipe-N`` worker threads exist (they start with the first
    frame). A ``fork`` child of such a process hangs in its first render: the GL state it
    inherits is not usable there (the rasteriser's threads are not copied)."""
    import os

    if os.getpid() in _RENDERED_PIDS:
        return True
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:  # not Linux: no procfs
        return False
    for tid in tasks:
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                if f.read().startswith("llvmpipe"):
                    return True
        except OSError:
            continue
    return False


def _async_vector_context() -> tuple[bool, str | None]:
    """``(inside AsyncVectorEnv's constructor, the start method it will use)``, read from the
    caller's frames (Gymnasium builds one env in the parent before it starts the workers)."""
    import multiprocessing
    import sys

    try:
        from gymnasium.vector import AsyncVectorEnv
    except ImportError:  # pragma: no cover
        return False, None
    code = AsyncVectorEnv.__init__.__code__
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_code is code:
            context = frame.f_locals.get("context")
            if context is None:
                context = multiprocessing.get_start_method(allow_none=True) or multiprocessing.get_context().get_start_method()
            return True, context if isinstance(context, str) else getattr(context, "_name", None)
        frame = frame.f_back
    return False, None


def check_vector_start(env_id: str, cameras: bool) -> None:
    """``RuntimeError`` (one line) when this env is being built for a ``fork``-started
    ``AsyncVectorEnv`` in a process that has rendered: the workers would hang forever."""
    if not cameras:
        return
    inside, method = _async_vector_context()
    if inside and method == "fork" and rendered_in_this_process():
        raise RuntimeError(f"{env_id}: this process has rendered, and AsyncVectorEnv's fork-started workers would "
                           "hang on the EGL context they inherit; pass vector_kwargs={\"context\": \"spawn\"} to "
                           "gymnasium.make_vec (or make the vector env before the first render)")


def close_world(env) -> None:
    """Close an interface env's chase camera and world (idempotent)."""
    if env._renderer is not None:
        env._renderer.close()
        env._renderer = None
    if env._world is not None:
        env._world.close()
        env._world = None

class SingleEgoDrivingEnv(gym.Env):
    """V2 as the agent of a two-car crrl_mj world; see the module docstring.

    Args:
        scenario: ``"straight"``, ``"roundabout"`` or ``"tjunction"``.
        observation: ``"segmentation"`` | ``"policy"`` | ``"nav"``.
        v1_driver: ``"scripted"`` | ``"pretrained"``.
        v1_checkpoint: a trainer checkpoint for V1 (default: the shipped ``driver.pt``).
        render_mode: ``None`` or ``"rgb_array"``.
        render_size: ``(height, width)`` of rendered frames.
        world_seed: fixes the world's props (and the first episode when ``reset`` gets no seed).
        max_steps, reward, recovery, terminate_on, num_npcs, num_pedestrians, risk_model,
        telemetry: passed to :class:`crrl_mj.train.gym_env.DrivingGymEnv` (V2's row).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    _spec = None
    max_episode_steps: int = 500

    @property
    def spec(self):
        """Gymnasium's spec of this env, with ``max_episode_steps`` = this env's ``max_steps``."""
        return self._spec

    @spec.setter
    def spec(self, value) -> None:
        if value is not None and value.max_episode_steps is None:
            import dataclasses

            value = dataclasses.replace(value, max_episode_steps=self.max_episode_steps)
        self._spec = value

    def __init__(
        self,
        scenario: str = "tjunction",
        *,
        observation: str = "segmentation",
        v1_driver: str = "scripted",
        v1_checkpoint: str | Path | None = None,
        render_mode: str | None = None,
        render_size: tuple[int, int] = (240, 320),
        world_seed: int = 0,
        max_steps: int = 500,
        reward: str = "pretrain",
        recovery: str = "none",
        terminate_on: tuple[str, ...] | None = None,
        num_npcs: int = 30,
        num_pedestrians: int = 10,
        risk_model: Any = None,
        telemetry: str | Path | None = None,
    ) -> None:
        from crrl_mj.envs.task import TERMINATIONS
        from crrl_mj.train.gym_env import DrivingGymEnv

        self.observation_kind = _choice("observation", observation, OBSERVATIONS)
        self.v1_driver = _choice("v1_driver", v1_driver, V1_DRIVERS)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r} is not supported; use None or 'rgb_array'")
        if self.v1_driver == "pretrained" and self.observation_kind == "nav":
            raise ValueError("v1_driver='pretrained' needs the cameras; use observation='segmentation' or 'policy'")
        height, width = (int(v) for v in render_size)
        if not (16 <= height <= 2048 and 16 <= width <= 2048):
            raise ValueError(f"render_size={render_size!r} must be (height, width) within 16..2048")
        self.render_mode = render_mode
        self.render_size = (height, width)
        self.max_episode_steps = int(max_steps)
        camera = self.observation_kind != "nav"
        from crrl_mj.gym_envs import GYM_IDS

        check_vector_start(GYM_IDS.get(scenario, scenario), camera or render_mode is not None)
        latent = None
        if self.observation_kind == "policy":
            from crrl_mj.train import artifacts

            latent = artifacts.shipped_encoder_path()
        self._v1 = None  # loaded (and checked) before the world is built
        if self.v1_driver == "pretrained":
            from crrl_mj.train.policy import DrivingPolicy

            if v1_checkpoint is None:
                from crrl_mj.train import artifacts

                v1_checkpoint = artifacts.shipped_driver_path()
            self._v1 = DrivingPolicy.load(v1_checkpoint)
        self._world = DrivingGymEnv(
            scenario, seed=int(world_seed), max_steps=max_steps,
            drivers=("scripted" if self.v1_driver == "scripted" else "policy", "policy"),
            recovery=("none", recovery), risk_model=risk_model, reward=reward,
            terminate_on=TERMINATIONS if terminate_on is None else tuple(terminate_on),
            telemetry=telemetry, num_npcs=num_npcs, num_pedestrians=num_pedestrians,
            camera=camera, latent_encoder=latent,
        )
        self.scenario = scenario
        self.observation_space = agent_observation_space(self.observation_kind)
        self.action_space = agent_action_space()
        self._last: dict[str, np.ndarray] | None = None
        self._done = True
        self._renderer = None

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, info = self._world.reset(seed=seed)
        if self.observation_kind != "nav":
            _mark_rendered()
        self._last = obs
        self._done = False
        return agent_observation(obs, 1, self.observation_kind), dict(info)

    def _v1_action(self) -> np.ndarray:
        if self._v1 is None:
            return np.zeros(2)  # ignored: the scripted driver owns V1's row
        obs = self._last
        if "latent" in obs:
            import torch

            x = torch.from_numpy(np.concatenate([obs["latent"][:1], obs["nav"][:1]], axis=1))
            return np.clip(self._v1.act_obs(x).numpy()[0], -1.0, 1.0)
        return self._v1.act(obs["segmentation"][:1], obs["nav"][:1])[0]

    def step(self, action):
        if self._last is None:
            raise RuntimeError("step() called before reset()")
        if self._done:
            raise RuntimeError("the episode has ended (terminated or truncated); call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be a finite (steer, throttle) pair of shape (2,), got {np.asarray(action).tolist()}")
        joint = np.stack([self._v1_action(), np.clip(a, -1.0, 1.0)])
        obs, _, terminated, truncated, info = self._world.step(joint)
        self._last = obs
        failed = np.asarray(info.get("failed", np.zeros(2, bool)), dtype=bool)
        v2_terminated = bool(terminated and failed[1])
        v2_truncated = bool(truncated or (terminated and not failed[1]))
        info = dict(info)
        info["v1_failed"] = bool(terminated and failed[0])
        if "episode" in info:
            info["crrl_episode"] = info.pop("episode")
        self._done = v2_terminated or v2_truncated
        reward = float(np.asarray(info["rewards"])[1])
        return agent_observation(obs, 1, self.observation_kind), reward, v2_terminated, v2_truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        if self._renderer is None:
            self._renderer = ChaseCamera(self._world._base.physics, self.render_size)
        _mark_rendered()
        return self._renderer.render()

    def close(self) -> None:
        close_world(self)
