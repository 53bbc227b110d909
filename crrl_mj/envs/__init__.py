"""Headless dm-control driving environments.

>>> import crrl_mj.envs as envs
>>> env = envs.load("tjunction", seed=0)          # dm_env.Environment
>>> ts = env.reset(); ts = env.step(np.zeros((2, 2)))

Options (keyword arguments of :func:`load`): ``camera`` (render the two segmentation
cameras, default True), ``num_npcs`` (30), ``num_pedestrians`` (10), ``max_steps`` (500 control
steps of 50 ms), ``terminate_on`` (subset of ``("collision", "lane", "stall", "overspeed")``,
default all: the pretraining terminations), ``respawn`` (False: a failed ego ends the episode;
True: it is put back at its spawn pose and the episode goes on), ``spawn_jitter`` (True).
The world (props) is fixed by ``seed``; every reset re-draws spawn jitter and traffic from
the environment's random state, so the same seed replays the same sequence of episodes.
"""

from __future__ import annotations

import dm_env

ALL_SCENARIOS = ("straight", "roundabout", "tjunction")


def load(name: str, *, seed: int = 0, **options) -> dm_env.Environment:
    """Return the ``dm_env`` environment for scenario ``name`` (one of ``ALL_SCENARIOS``)."""
    if name not in ALL_SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; valid scenarios: {', '.join(ALL_SCENARIOS)}")
    from crrl_mj.envs.scenarios import make  # deferred: keeps `import crrl_mj.envs` light

    return make(name, seed=seed, **options)


__all__ = ["ALL_SCENARIOS", "load"]
