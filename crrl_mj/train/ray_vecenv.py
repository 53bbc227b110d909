"""Worlds hosted by Ray actors behind the same rsl-rl ``VecEnv`` (one run across machines).

:class:`RayDrivingVecEnv` is :class:`~crrl_mj.train.vecenv.DrivingVecEnv` with its vector env
replaced by :class:`RayWorlds`: ``ceil(worlds / worlds_per_actor)`` Ray actors, each hosting a
Gymnasium ``SyncVectorEnv`` (same-step auto-reset) over its share of the worlds, built from the
very kwargs the local vector env uses (scenario, ``seed + world``, MCAP path, drivers). The
learner, the frozen encoder (every frame is encoded in the driver in one batched call) and V1's
frozen policy stay in the driver process; seeds, iteration resets and episode bookkeeping are
the parent class's, so the same config gives the same observations and rewards as the local
vector env (tested on ``ray.init(num_cpus=2)``).

Actors are Ray worker processes (started fresh by the raylet: spawn, never fork). What they
need from the environment goes through the actor's ``runtime_env``: ``MUJOCO_GL`` (default
``egl``), ``MUJOCO_EGL_DEVICE_ID``, ``PYOPENGL_PLATFORM``, ``LP_NUM_THREADS`` (default 0: no llvmpipe render threads),
``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` (default 1), ``CRRL_ENCODER_PRECISION`` and
``PYTHONPATH`` are passed through when set here (:func:`actor_env_vars`). Each actor asks for
``cpus_per_actor`` CPUs (default 1; with Ray's default of 0 every actor could land on one
node). MCAP paths must be on storage the actors' nodes share.

``python -m crrl_mj.train vectorization=ray`` trains this way (one actor per world; connect to
a cluster with ``RAY_ADDRESS``). Ray is optional (``pip install 'crrl_mj[cluster]'`` or ``ray==2.60.0``); without it,
constructing :class:`RayDrivingVecEnv` is one ``ImportError`` line naming the extra.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from crrl_mj.train.vecenv import DrivingVecEnv

#: Environment variables handed to every actor when set in the driver (defaults where given).
PASSED_ENV = {"MUJOCO_GL": "egl", "MUJOCO_EGL_DEVICE_ID": None, "PYOPENGL_PLATFORM": None,
              "LP_NUM_THREADS": "0", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": None,
              "CRRL_ENCODER_PRECISION": None}


def _ray():
    try:
        import ray
    except ImportError:
        raise ImportError("Ray-hosted worlds need ray: pip install 'crrl_mj[cluster]' "
                          "(or pip install ray==2.60.0)") from None
    return ray


def actor_env_vars(environ: dict[str, str] | None = None) -> dict[str, str]:
    """The ``runtime_env["env_vars"]`` of the world actors (see :data:`PASSED_ENV`)."""
    env = os.environ if environ is None else environ
    out = {}
    for name, default in PASSED_ENV.items():
        value = env.get(name, default)
        if value is not None:
            out[name] = str(value)
    return out


class _WorldHost:
    """Body of the Ray actor: a ``SyncVectorEnv`` over some worlds (see :class:`RayWorlds`)."""

    def __init__(self, world_kwargs: list[dict[str, Any]]) -> None:
        import functools

        from gymnasium.vector import AutoresetMode, SyncVectorEnv

        from crrl_mj.train.vecenv import _make_world

        self.vec = SyncVectorEnv([functools.partial(_make_world, kw) for kw in world_kwargs],
                                 autoreset_mode=AutoresetMode.SAME_STEP)

    def reset(self, seed, options):
        return self.vec.reset(seed=seed, options=options)

    def step(self, actions):
        return self.vec.step(actions)

    def set_attr(self, name, values):
        for env, value in zip(self.vec.envs, values, strict=True):
            setattr(env.unwrapped, name, value)

    def call(self, name):
        return [getattr(env.unwrapped, name)() for env in self.vec.envs]

    def ping(self):
        return None

    def close(self):
        self.vec.close()


def _merge_infos(parts: Sequence[dict], sizes: Sequence[int]) -> dict:
    """Concatenate Gymnasium vector ``infos`` of consecutive env blocks (``_key`` masks false
    and zero/None values where a block lacks a key)."""
    keys = list(dict.fromkeys(k for p in parts for k in p))
    out: dict[str, Any] = {}
    for key in keys:
        present = [p[key] for p in parts if key in p]
        if isinstance(present[0], dict):
            out[key] = _merge_infos([p.get(key, {}) for p in parts], sizes)
            continue
        ref = np.asarray(present[0])
        chunks = []
        for p, n in zip(parts, sizes, strict=True):
            if key in p:
                chunks.append(np.asarray(p[key]))
            elif ref.dtype == object:
                chunks.append(np.full((n, *ref.shape[1:]), None, dtype=object))
            else:
                chunks.append(np.zeros((n, *ref.shape[1:]), dtype=ref.dtype))
        out[key] = np.concatenate(chunks, axis=0)
    return out


class RayWorlds:
    """The part of Gymnasium's vector-env API :class:`DrivingVecEnv` uses, over Ray actors."""

    def __init__(self, world_kwargs: list[dict[str, Any]], *, worlds_per_actor: int = 1, cpus_per_actor: float = 1.0,
                 env_vars: dict[str, str] | None = None) -> None:
        ray = _ray()
        if worlds_per_actor < 1:
            raise ValueError(f"worlds_per_actor={worlds_per_actor} must be >= 1")
        self.num_envs = len(world_kwargs)
        n_actors = math.ceil(self.num_envs / worlds_per_actor)
        need = n_actors * float(cpus_per_actor)
        if not ray.is_initialized():  # callers may ray.init(...) themselves first
            if os.environ.get("RAY_ADDRESS"):
                ray.init()
            else:  # a local instance: room for every actor, as the async env has a process per world
                ray.init(num_cpus=max(os.cpu_count() or 1, math.ceil(need)), include_dashboard=False)
        have = float(ray.cluster_resources().get("CPU", 0.0))
        if have < need:  # the actors would wait for CPUs forever
            raise ValueError(f"{n_actors} world actors x {cpus_per_actor:g} CPUs need {need:g} CPUs; the Ray "
                             f"cluster has {have:g} (fewer worlds, more worlds_per_actor, or a smaller cpus_per_actor)")
        blocks = [world_kwargs[i * worlds_per_actor:(i + 1) * worlds_per_actor] for i in range(n_actors)]
        self.sizes = [len(b) for b in blocks]
        self.bounds = np.cumsum([0, *self.sizes])
        runtime_env = {"env_vars": actor_env_vars() if env_vars is None else dict(env_vars)}
        actor = ray.remote(_WorldHost).options(num_cpus=cpus_per_actor, runtime_env=runtime_env)
        self.actors = [actor.remote(block) for block in blocks]
        self._ray = ray
        self._last_obs: list[dict[str, np.ndarray]] = [{} for _ in self.actors]
        self._closed = False

    def _split(self, values):
        if values is None or isinstance(values, int):
            return [values] * len(self.actors)
        return [list(values[a:b]) for a, b in zip(self.bounds[:-1], self.bounds[1:], strict=True)]

    def _concat_obs(self, parts: Sequence[dict]) -> dict[str, np.ndarray]:
        return {k: np.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}

    def reset(self, *, seed=None, options=None):
        seeds = self._split(seed)
        mask = None if not options or "reset_mask" not in options else np.asarray(options["reset_mask"], bool)
        masks = self._split(mask) if mask is not None else [None] * len(self.actors)
        refs = {}
        for i, (actor, s, m) in enumerate(zip(self.actors, seeds, masks, strict=True)):
            opts = {k: v for k, v in (options or {}).items() if k != "reset_mask"}
            if m is not None:
                if not np.any(m):  # nothing to reset there (Gymnasium refuses an all-false mask)
                    continue
                opts["reset_mask"] = np.asarray(m, bool)
            refs[i] = actor.reset.remote(s, opts or None)
        results = dict(zip(refs, self._ray.get(list(refs.values())), strict=True))
        for i, (obs, _) in results.items():
            self._last_obs[i] = obs
        obs = self._concat_obs(self._last_obs)
        infos = [results[i][1] if i in results else {} for i in range(len(self.actors))]
        return obs, _merge_infos(infos, self.sizes)

    def step(self, actions):
        actions = np.asarray(actions)
        refs = [actor.step.remote(actions[a:b]) for actor, a, b in
                zip(self.actors, self.bounds[:-1], self.bounds[1:], strict=True)]
        results = self._ray.get(refs)
        self._last_obs = [r[0] for r in results]
        obs = self._concat_obs(self._last_obs)
        rewards, term, trunc = (np.concatenate([r[i] for r in results]) for i in (1, 2, 3))
        return obs, rewards, term, trunc, _merge_infos([r[4] for r in results], self.sizes)

    def set_attr(self, name: str, values) -> None:
        values = list(values) if isinstance(values, (list, tuple)) else [values] * self.num_envs
        self._ray.get([actor.set_attr.remote(name, v)
                       for actor, v in zip(self.actors, self._split(values), strict=True)])

    def call(self, name: str) -> tuple:
        return tuple(x for part in self._ray.get([actor.call.remote(name) for actor in self.actors]) for x in part)

    def ping(self) -> None:
        """One empty round trip to every actor (the transport overhead, for benchmarks)."""
        self._ray.get([actor.ping.remote() for actor in self.actors])

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._ray.get([actor.close.remote() for actor in self.actors])
        finally:
            for actor in self.actors:
                self._ray.kill(actor)


class RayDrivingVecEnv(DrivingVecEnv):
    """:class:`DrivingVecEnv` whose worlds live in Ray actors (module docstring).

    Takes every :class:`DrivingVecEnv` argument except ``vectorization`` and
    ``encode_in_workers`` (frames are encoded in the driver), plus ``worlds_per_actor``
    (default 1), ``cpus_per_actor`` (default 1) and ``env_vars`` (the actors' environment;
    default :func:`actor_env_vars`).
    """

    def __init__(self, *args, worlds_per_actor: int = 1, cpus_per_actor: float = 1.0,
                 env_vars: dict[str, str] | None = None, **kwargs) -> None:
        _ray()  # one line naming the extra before anything is built
        if kwargs.pop("vectorization", "ray") != "ray":
            raise ValueError("RayDrivingVecEnv hosts its worlds in Ray actors; use DrivingVecEnv for async/sync")
        kwargs.pop("encode_in_workers", None)
        self._ray_options = {"worlds_per_actor": int(worlds_per_actor), "cpus_per_actor": float(cpus_per_actor),
                             "env_vars": env_vars}
        super().__init__(*args, vectorization="ray", encode_in_workers=False, **kwargs)

    def _make_vec(self, world_kwargs, vectorization):
        return RayWorlds(world_kwargs, **self._ray_options)
