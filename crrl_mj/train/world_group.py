"""Several worlds per worker process (``worlds_per_process``; docs/training.md).

With ``DrivingVecEnv(..., worlds_per_process=K)`` (``python -m crrl_mj.train worlds=4
worlds_per_process=2``) each worker process holds K worlds (a :class:`WorldGroup`): it steps
them one after the other and encodes all their frames in **one** batched encoder call, and the
main process talks to ``worlds / K`` processes instead of ``worlds``. On a machine with fewer
cores than worlds this is cheaper than one process per world:

- the encoder's 9,216 x 1,024 Linear reads its 9.4 MB of weights once per call, and the
  convolutions run at a larger batch: 4 frames per call cost less than 2 calls of 2 frames;
- the main process's per-step work (the policy MLPs, whose cost is their weights, not their
  rows; the pipes; the bookkeeping) is spread over more worlds per round trip;
- no more busy processes than cores, so no time slicing between the worlds' renders.

:class:`GroupedWorlds` is what ``DrivingVecEnv`` talks to: a Gymnasium ``AsyncVectorEnv`` over the
groups, presented world by world with the same interface and the same ``infos`` layout
(``final_info`` / ``final_obs`` of a world that ended, same-step auto-reset, ``_key`` masks)
as an ``AsyncVectorEnv`` with one world per process, so ``DrivingVecEnv`` reads both the same
way. Every world keeps its own seeds, episode seeds and telemetry file. Given the same
actions, the rewards, dones, episode summaries and infos are those of one world per process
exactly, and the latents agree within 1e-5 (``tests/train/test_world_group.py``); only the
latents' float rounding depends on the encoder's batch (max |latent difference| 1.7e-6 /
1.8e-6 between batches of 2 and 4 frames on the ``auto`` / ``int8fc`` and ``fp32`` paths; with
the opt-in ``precision="int8"``, whose activations are quantised per batch, a latent depends
on the other frames of its batch: 0.026). When policies act on the latents, that rounding
changes their actions in the last digits, so a grouped run differs from an ungrouped one as
a run on another thread count does; the run's ``config.json`` records the setting.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space


def _single_spaces(kw: Mapping[str, Any]) -> tuple[gym.spaces.Dict, gym.spaces.Box]:
    """One world's (observation, action) spaces from its ``DrivingGymEnv`` keyword dict."""
    from crrl_mj.train.gym_env import DrivingGymEnv

    return DrivingGymEnv.spaces(bool(kw.get("camera", True)), kw.get("latent_encoder") is not None)


def worker_setup(*, main_process: bool = False) -> None:
    """What every world worker process sets before it builds its worlds: the main process owns
    shutdown (Ctrl-C, sent to the whole process group, must not kill a world mid-step or
    mid-MCAP-write), and one thread per library (the processes are the parallelism); the stack
    that imports triton is imported before the first render (:mod:`crrl_mj.train.worker`).
    ``main_process=True`` (worlds built in the main process, ``vectorization=sync``): the
    signal handlers stay, so SIGINT / SIGTERM still stop the run there."""
    import os
    import signal

    from crrl_mj.train.worker import preload_compiler_stack

    preload_compiler_stack()
    if not main_process:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # Mesa llvmpipe rasterises in the calling thread (0: no render threads): the frames are
    # pixel-identical to its threaded path and a 160x80 frame is too small to split, so a
    # render thread per world only adds hand-offs (8-12 % less CPU per frame without it)
    os.environ.setdefault("LP_NUM_THREADS", "0")
    import torch

    torch.set_num_threads(1)


class WorldGroup(gym.Env):
    """K :class:`~crrl_mj.train.gym_env.DrivingGymEnv` worlds in one process (see the module
    docstring). Observations and actions carry a leading world axis (K, ...). It never
    terminates itself: each world's step result (reward, terminated, truncated, info, with
    the same-step auto-reset of a world that ended) goes into ``info["worlds"]``.

    Args:
        world_kwargs: one ``DrivingGymEnv`` keyword dict per world (``latent_encoder`` /
            ``latent_options`` are taken out: the group encodes the frames of all its worlds).
        offset: index of the group's first world among all worlds (reset options name worlds
            by their global index).
    """

    metadata = {"render_modes": []}

    def __init__(self, world_kwargs: Sequence[Mapping[str, Any]], offset: int = 0) -> None:
        from crrl_mj.train.gym_env import DrivingGymEnv

        kwargs = [dict(kw) for kw in world_kwargs]
        if not kwargs:
            raise ValueError("a world group needs at least one world")
        encoder_path = kwargs[0].get("latent_encoder")
        options = kwargs[0].get("latent_options")
        for kw in kwargs:
            if (kw.get("latent_encoder"), kw.get("latent_options")) != (encoder_path, options):
                raise ValueError("the worlds of a group must share one latent_encoder and latent_options")
            if encoder_path is not None and not kw.get("camera", True):
                raise ValueError("latent_encoder needs camera=True")
            kw.pop("latent_encoder", None)
            kw.pop("latent_options", None)
        self.offset = int(offset)
        self.worlds = [DrivingGymEnv(**kw) for kw in kwargs]
        self._encoder = None
        if encoder_path is not None:
            from crrl_mj.train.policy import ObservationEncoder

            self._encoder = ObservationEncoder(encoder_path, **dict(options or {}))
        self.drivers = self.worlds[0].drivers
        if any(w.drivers != self.drivers for w in self.worlds):
            raise ValueError("the worlds of a group must have the same drivers (one batched encode)")
        single_obs, single_act = _single_spaces(world_kwargs[0])
        self.observation_space = batch_space(single_obs, len(self.worlds))
        self.action_space = batch_space(single_act, len(self.worlds))
        self._last: list[dict[str, np.ndarray] | None] = [None] * len(self.worlds)

    # ------------------------------------------------------------------ helpers
    def _encode(self, raws: list[dict[str, np.ndarray]]) -> list[dict[str, np.ndarray]]:
        if self._encoder is None:
            return raws
        from crrl_mj.train.gym_env import encode_observations

        return encode_observations(raws, self._encoder, self.drivers)

    def _stack(self, obs: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
        return {key: np.stack([o[key] for o in obs]) for key in obs[0]}

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset the worlds that ``options["world_mask"]`` (global world indices) selects, each
        with its ``options["world_seeds"]`` entry (all worlds, unseeded, without options)."""
        options = dict(options or {})
        n = len(self.worlds)
        mask = options.pop("world_mask", None)
        seeds = options.pop("world_seeds", None)
        mine = range(self.offset, self.offset + n)
        mask = [True] * n if mask is None else [bool(mask[i]) for i in mine]
        seeds = [None] * n if seeds is None else [seeds[i] for i in mine]
        raws, infos, which = [], [], []
        for k, world in enumerate(self.worlds):
            if mask[k]:
                obs, info = world.reset(seed=None if seeds[k] is None else int(seeds[k]), options=options or None)
                raws.append(obs)
                which.append(k)
                infos.append(info)
            else:
                infos.append({})
        for k, obs in zip(which, self._encode(raws), strict=True):
            self._last[k] = obs
        if any(o is None for o in self._last):
            raise RuntimeError("the first reset of a world group must reset every world")
        return self._stack(self._last), {"worlds": infos}

    def step(self, action):
        actions = np.asarray(action)
        n = len(self.worlds)
        if actions.shape[:1] != (n,):
            raise ValueError(f"a group of {n} worlds needs actions of shape ({n}, 2, 2), got {actions.shape}")
        raws: list[dict[str, np.ndarray]] = []
        results = []
        for k, world in enumerate(self.worlds):
            obs, reward, terminated, truncated, info = world.step(actions[k])
            final, reset_info = None, None
            if terminated or truncated:  # same-step auto-reset, as AsyncVectorEnv's workers do
                final = len(raws)
                raws.append(obs)
                obs, reset_info = world.reset()
            results.append((float(reward), bool(terminated), bool(truncated), info, reset_info, final, len(raws)))
            raws.append(obs)
        encoded = self._encode(raws)  # every world's frames (final ones too) in one call
        out = []
        for k, (reward, terminated, truncated, info, reset_info, final, at) in enumerate(results):
            self._last[k] = encoded[at]
            if final is not None:  # AsyncVectorEnv's layout: the step's info and obs, then the reset's info
                info = {"final_info": info, "final_obs": encoded[final], **reset_info}
            out.append((reward, terminated, truncated, info))
        return self._stack(self._last), 0.0, False, False, {"worlds": out}

    # ------------------------------------------------------------------ per-world access
    def set_world_attr(self, name: str, values: Sequence[Any]) -> None:
        """Set ``name`` on each world to its entry of ``values`` (one per world of all groups,
        by global index, as the reset options)."""
        for world, value in zip(self.worlds, values[self.offset:self.offset + len(self.worlds)], strict=True):
            setattr(world, name, value)

    def call_worlds(self, name: str, *args: Any, **kwargs: Any) -> list[Any]:
        """``getattr(world, name)(*args, **kwargs)`` of every world (a plain attribute: its value).
        ``reset``, ``step`` and ``close`` are refused, as ``AsyncVectorEnv.call`` refuses them:
        they would bypass the group's bookkeeping."""
        if name in ("reset", "step", "close"):
            raise ValueError(f"call({name!r}) is not allowed: use the vector env's own {name}()")
        out = []
        for world in self.worlds:
            attr = getattr(world, name)
            out.append(attr(*args, **kwargs) if callable(attr) else attr)
        return out

    def close(self) -> None:
        """Close every world (and finish its MCAP file), even when closing another one fails."""
        errors = []
        for world in self.worlds:
            try:
                world.close()
            except Exception as exc:  # noqa: BLE001 - re-raised below, after the others closed
                errors.append(exc)
        if errors:
            raise errors[0]


def _make_group(world_kwargs: list[dict[str, Any]], offset: int, spaces_only_in_main: bool = False) -> gym.Env:
    import multiprocessing

    if spaces_only_in_main and multiprocessing.parent_process() is None:
        env = gym.Env()
        single_obs, single_act = _single_spaces(world_kwargs[0])
        env.observation_space = batch_space(single_obs, len(world_kwargs))
        env.action_space = batch_space(single_act, len(world_kwargs))
        return env
    worker_setup()
    return WorldGroup(world_kwargs, offset)


class GroupedWorlds(VectorEnv):
    """The worlds of :class:`WorldGroup` worker processes, presented world by world with the
    ``AsyncVectorEnv`` interface ``DrivingVecEnv`` uses (``step_async`` / ``step_wait`` /
    ``step``, ``reset(seed=[...], options={"reset_mask": ...})``, ``set_attr``, ``call``,
    ``processes``, ``close``) and its ``infos`` layout."""

    def __init__(self, world_kwargs: Sequence[Mapping[str, Any]], worlds_per_process: int) -> None:
        k = int(worlds_per_process)
        n = len(world_kwargs)
        if k < 1 or n % k:
            raise ValueError(f"worlds_per_process={worlds_per_process} must be >= 1 and divide the {n} worlds")
        self.num_envs = n
        self.worlds_per_process = k
        self.num_groups = n // k
        groups = [[dict(kw) for kw in world_kwargs[g * k:(g + 1) * k]] for g in range(self.num_groups)]
        self.single_observation_space, self.single_action_space = _single_spaces(world_kwargs[0])
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)
        self.vec = AsyncVectorEnv([functools.partial(_make_group, g, i * k, True) for i, g in enumerate(groups)],
                                  shared_memory=True, context="spawn", autoreset_mode=AutoresetMode.DISABLED)
        self.processes = self.vec.processes
        self.closed = False

    def _flat_obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {key: v.reshape(self.num_envs, *v.shape[2:]) for key, v in obs.items()}

    def _world_infos(self, group_infos: dict[str, Any]) -> list[Any]:
        """The groups' ``info["worlds"]`` lists, world by world (``{}`` for a group that was not
        reset)."""
        per_group = group_infos.get("worlds", [None] * self.num_groups)
        return [info for group in per_group
                for info in (group if group is not None else [{}] * self.worlds_per_process)]

    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict | None = None):
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        seeds = [None] * self.num_envs if seed is None else (
            [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else list(seed))
        if len(seeds) != self.num_envs:
            raise ValueError(f"need {self.num_envs} seeds, got {len(seeds)}")
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        group_mask = mask.reshape(self.num_groups, self.worlds_per_process).any(axis=1)
        group_options = {**options, "world_mask": mask.tolist(), "world_seeds": seeds}
        if group_mask.all():
            obs, infos = self.vec.reset(options=group_options)
        else:
            obs, infos = self.vec.reset(options={**group_options, "reset_mask": group_mask})
        world_infos = self._world_infos(infos)
        out: dict[str, Any] = {}
        for i, info in enumerate(world_infos):
            if mask[i]:
                out = self._add_info(out, info, i)
        return self._flat_obs(obs), out

    def step_async(self, actions) -> None:
        a = np.asarray(actions)
        self.vec.step_async(a.reshape(self.num_groups, self.worlds_per_process, *a.shape[1:]))

    def step_wait(self, timeout: float | None = None):
        obs, _, _, _, infos = self.vec.step_wait(timeout)
        rewards = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        out: dict[str, Any] = {}
        for i, (reward, term, trunc, info) in enumerate(self._world_infos(infos)):
            rewards[i], terminated[i], truncated[i] = reward, term, trunc
            out = self._add_info(out, info, i)
        return self._flat_obs(obs), rewards, terminated, truncated, out

    def step(self, actions):
        self.step_async(actions)
        return self.step_wait()

    def set_attr(self, name: str, values: Sequence[Any] | Any) -> None:
        """Set attribute ``name`` of every world: ``values`` is one value per world (a list or
        tuple) or one value for all."""
        if not isinstance(values, (list, tuple)):
            values = [values] * self.num_envs
        if len(values) != self.num_envs:
            raise ValueError(f"need {self.num_envs} values for {name!r}, got {len(values)}")
        self.vec.call("set_world_attr", name, list(values))

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """``name`` called (or read) on every world, world by world (``reset``, ``step`` and
        ``close`` are refused here, before anything reaches the workers)."""
        if name in ("reset", "step", "close"):
            raise ValueError(f"call({name!r}) is not allowed: use the vector env's own {name}()")
        return tuple(v for per_group in self.vec.call("call_worlds", name, *args, **kwargs) for v in per_group)

    def close(self, **kwargs: Any) -> None:
        if not self.closed:
            self.closed = True
            self.vec.close(**kwargs)
