"""Headless dm-control driving environments.

>>> import crrl_mj.envs as envs
>>> env = envs.load("tjunction", seed=0)          # dm_env.Environment
>>> ts = env.reset(); ts = env.step(np.zeros((2, 2)))

Options (keyword arguments of :func:`load`): ``camera`` (render the two segmentation
cameras, default True), ``num_npcs`` (30), ``num_pedestrians`` (10), ``max_steps`` (500 control
steps of 50 ms), ``terminate_on`` (subset of ``("collision", "lane", "stall", "overspeed")``,
default all: the pretraining terminations), ``respawn`` (False: a failed ego ends the episode;
True: it is put back at its spawn pose and the episode goes on), ``spawn_jitter`` (True),
``vehicle`` (the egos' dynamics preset, ``"default"``; also ``"ford_escort"``, ``"bmw_320i"``,
``"vw_vanagon"``: CommonRoad's parameter sets 1-3, see :mod:`crrl_mj.envs.tyres`).
The world (props) is fixed by ``seed``; every reset re-draws spawn jitter and traffic from
the environment's random state, so the same seed replays the same sequence of episodes.

Every option is checked before anything is built (:func:`crrl_mj.cli.check_value`, the
mechanism the command lines use too): strict types (``camera="no"`` is an error, not True),
ranges, and the scene's capacity: ``num_npcs`` at most the NPC cars that fit on the lanes
12 m apart, ``num_pedestrians`` at most one per 2 m of walkway (:func:`capacity`). A bad
option is a one-line ``ValueError`` naming it, its value and what is allowed.
"""

from __future__ import annotations

import dm_env

ALL_SCENARIOS = ("straight", "roundabout", "tjunction")


#: ``seed`` goes to ``np.random.RandomState``, which takes [0, 2**32 - 1].
SEED_RANGE = (0, 2**32 - 1)
#: Longest episode ``max_steps`` accepts (a day at 20 Hz; only a guard against typos).
MAX_STEPS_LIMIT = 20 * 3600 * 24


#: (NPCs, pedestrians) every scene holds (the smallest capacities are 41 and 404; a test checks).
_FITS_EVERY_SCENE = (30, 100)


def capacity(name: str, seed: int = 0) -> tuple[int, int]:
    """(NPC cars, pedestrians) the scene ``name`` built with ``seed`` can hold."""
    _check_name(name)
    from crrl_mj.envs.scenarios import scene_capacity

    return scene_capacity(name, int(seed))


def check_options(name: str, seed: int = 0, **options) -> dict:
    """``options`` of :func:`load` checked (one-line ``ValueError`` on the first bad one) and
    normalised (numpy ints -> int, lists -> tuples)."""
    import dataclasses
    import typing

    from crrl_mj.cli import CliError, check_value
    from crrl_mj.envs.task import TERMINATIONS, TaskOptions

    _check_name(name)
    allowed = {f.name: f for f in dataclasses.fields(TaskOptions)}
    hints = typing.get_type_hints(TaskOptions)
    try:
        check_value("seed", seed, int, min=SEED_RANGE[0], max=SEED_RANGE[1])
        out = {}
        for key, value in options.items():
            if key == "max_steps":
                out[key] = check_value(key, value, int, min=1, max=MAX_STEPS_LIMIT)
                continue
            if key not in allowed:
                raise CliError(f"unknown option {key!r} for crrl_mj.envs.load; valid: "
                               f"seed, max_steps, {', '.join(allowed)}")
            typ = hints[key]
            if key in ("num_npcs", "num_pedestrians"):
                out[key] = check_value(key, value, int, min=0)
            elif key == "terminate_on":
                if isinstance(value, str) or not isinstance(value, (tuple, list, set, frozenset)):
                    raise CliError(f"terminate_on={value!r}: expected a tuple of names from {', '.join(TERMINATIONS)}")
                for t in value:
                    check_value("terminate_on", t, str, choices=TERMINATIONS)
                out[key] = tuple(value)
            elif key == "vehicle":
                from crrl_mj.envs.tyres import preset

                check_value(key, value, str)
                try:
                    preset(value)
                except ValueError as exc:
                    raise CliError(f"vehicle: {exc}") from None
                out[key] = value
            elif typ in (bool, int, float):
                out[key] = check_value(key, value, typ)
            else:
                out[key] = value
        npcs = out.get("num_npcs", allowed["num_npcs"].default)
        peds = out.get("num_pedestrians", allowed["num_pedestrians"].default)
        if npcs > _FITS_EVERY_SCENE[0] or peds > _FITS_EVERY_SCENE[1]:  # else no need to build the world
            max_npcs, max_peds = capacity(name, int(seed))
            if npcs > max_npcs:
                raise CliError(f"num_npcs={npcs}: the {name} scene holds at most {max_npcs} NPC cars "
                               f"(lanes / 12 m spawn clearance); allowed: 0..{max_npcs}")
            if peds > max_peds:
                raise CliError(f"num_pedestrians={peds}: the {name} scene holds at most {max_peds} "
                               f"pedestrians (one per 2 m of walkway); allowed: 0..{max_peds}")
    except CliError as exc:
        raise ValueError(str(exc)) from None
    return out


def _check_name(name) -> None:
    if not isinstance(name, str) or name not in ALL_SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; valid scenarios: {', '.join(ALL_SCENARIOS)}")


def load(name: str, *, seed: int = 0, **options) -> dm_env.Environment:
    """Return the ``dm_env`` environment for scenario ``name`` (one of ``ALL_SCENARIOS``).

    Raises ``ValueError`` (one line) for an unknown scenario or a bad option (see the module
    docstring) before anything is built.
    """
    options = check_options(name, seed, **options)
    from crrl_mj.envs.scenarios import make  # deferred: keeps `import crrl_mj.envs` light

    return make(name, seed=int(seed), **options)


__all__ = ["ALL_SCENARIOS", "capacity", "check_options", "load"]
