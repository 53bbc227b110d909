"""``respawn=True`` (log collection, ``python -m crrl_mj.envs.rollout respawn=true``): a
stalled ego is respawned where it can drive and its stall grace restarts, instead of stalling
on its first step at rest and respawning every step (reported: thousands of respawns)."""

from __future__ import annotations

import numpy as np

import crrl_mj.envs as envs
from crrl_mj.envs.task import STALL_GRACE_STEPS


def stall_env(steps: int):
    return envs.load("straight", seed=0, camera=False, max_steps=steps, num_npcs=0,
                     num_pedestrians=0, respawn=True, terminate_on=("stall",))


def test_a_stalled_ego_respawns_once_per_grace_not_every_step() -> None:
    steps = 3 * STALL_GRACE_STEPS + 50
    env = stall_env(steps)
    ts = env.reset()
    respawn_steps = []
    for t in range(steps):
        ts = env.step(np.zeros((2, 2)))  # both egos parked: a stall after every grace
        if bool(ts.observation["v1/respawned"]):
            respawn_steps.append(t)
            assert int(ts.observation["v1/stalled_steps"]) == 0  # the stall timer restarts
        if ts.last():
            break
    env.close()
    # one respawn per STALL_GRACE_STEPS of standing still (it was one per step after the first)
    assert 2 <= len(respawn_steps) <= 3, respawn_steps
    assert np.all(np.diff(respawn_steps) >= STALL_GRACE_STEPS), respawn_steps


def test_a_respawned_ego_can_drive_away() -> None:
    env = stall_env(2 * STALL_GRACE_STEPS + 200)
    env.reset()
    ts = None
    for _ in range(STALL_GRACE_STEPS + 5):  # parked until the stall respawn
        ts = env.step(np.zeros((2, 2)))
        if bool(ts.observation["v1/respawned"]):
            break
    assert bool(ts.observation["v1/respawned"])
    speeds, respawns = [], 0
    for _ in range(150):  # V1 drives off; V2 stays parked
        ts = env.step(np.array([[0.0, 0.6], [0.0, 0.0]]))
        speeds.append(float(ts.observation["v1/speed_kmh"]))
        respawns += int(bool(ts.observation["v1/respawned"]))
    env.close()
    assert respawns == 0
    assert max(speeds) > 10.0 and not bool(ts.observation["v1/off_road"])
