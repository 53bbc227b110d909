"""Standard RL interfaces over crrl_mj worlds.

- Gymnasium (single agent, the learner is V2): ``gym.make("crrl_mj/TJunction-v0")`` (also
  ``crrl_mj/Straight-v0``, ``crrl_mj/Roundabout-v0``), registered by ``import crrl_mj``; the class
  is :class:`~crrl_mj.gym_envs.single_ego.SingleEgoDrivingEnv`.
- PettingZoo (both egos): :func:`crrl_mj.gym_envs.parallel.parallel_env` (needs the ``marl`` extra).

Training (``python -m crrl_mj.train``) does not use these: it drives both egos through
:class:`crrl_mj.train.gym_env.DrivingGymEnv` and the rsl-rl ``VecEnv`` adapter.
"""

from __future__ import annotations

GYM_IDS = {
    "straight": "crrl_mj/Straight-v0",
    "roundabout": "crrl_mj/Roundabout-v0",
    "tjunction": "crrl_mj/TJunction-v0",
}
ENTRY_POINT = "crrl_mj.gym_envs.single_ego:SingleEgoDrivingEnv"


def register_gymnasium_envs() -> None:
    """Register :data:`GYM_IDS` with Gymnasium (idempotent; a no-op without gymnasium)."""
    try:
        from gymnasium.envs.registration import register, registry
    except ImportError:  # pragma: no cover
        return
    for scenario, env_id in GYM_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=ENTRY_POINT, kwargs={"scenario": scenario})


def parallel_env(scenario: str = "tjunction", **kwargs):
    """The two-ego PettingZoo ``ParallelEnv`` (see :mod:`crrl_mj.gym_envs.parallel`)."""
    from crrl_mj.gym_envs.parallel import parallel_env as make

    return make(scenario, **kwargs)


__all__ = ["ENTRY_POINT", "GYM_IDS", "parallel_env", "register_gymnasium_envs"]
