"""No NPC car is placed inside an ego at reset (the cause of an evaluation episode's physics divergence).

The evaluation's condition-A roundabout episode 9 (reset seed 1547171385) started with NPC 9
2.8 m behind V2 on its lane, the two boxes overlapping by 0.79 m: MuJoCo pushed V2 out of
the kinematic box with ~7e7 N, launched it at 37 m/s upwards and the tumbling car diverged
65 m up at step 56. The roundabout's keep-clear discs did not cover the ego spawns.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import crrl_mj  # noqa: F401  (MUJOCO_GL=egl before mujoco)
from crrl_mj.assets.roads import build_road
from crrl_mj.envs.task import EGO_NAMES
from crrl_mj.envs.traffic import Traffic, footprints_overlap
from crrl_mj.train.gym_env import DrivingGymEnv

ISSUE_18_SEED = 1547171385  # episodes.csv: condition A, roundabout, episode 9


def _ego_npc_contacts(env: DrivingGymEnv) -> list[tuple[str, str, float]]:
    physics = env._base.physics
    m, d = physics.model.ptr, physics.data.ptr
    npc_bodies = {m.body(b).id for b in env._base.task.layout.npc_bodies}
    out = []
    for i in range(d.ncon):
        c = d.contact[i]
        b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
        if (b1 in npc_bodies) != (b2 in npc_bodies):
            out.append((m.geom(c.geom1).name, m.geom(c.geom2).name, -float(c.dist)))
    return out


@pytest.fixture(scope="module")
def roundabout():
    # the evaluation's env (crrl_mj.eval.runner.make_env) without cameras: they only read physics
    env = DrivingGymEnv(scenario="roundabout", seed=0, max_steps=500, recovery="none",
                        terminate_on=(), camera=False)
    yield env
    env.close()


def test_issue_18_episode_starts_with_no_ego_inside_an_npc(roundabout):
    roundabout.reset(seed=ISSUE_18_SEED)
    mujoco.mj_forward(roundabout._base.physics.model.ptr, roundabout._base.physics.data.ptr)
    assert _ego_npc_contacts(roundabout) == []


def test_issue_18_episode_does_not_launch_v2(roundabout):
    # the evaluation's first 8 steps launched V2 to 132 km/h, 3.7 m up, whatever it was driving
    roundabout.reset(seed=ISSUE_18_SEED)
    physics = roundabout._base.physics
    for _ in range(10):
        _, _, _, truncated, info = roundabout.step(np.array([[0.0, 0.5], [0.0, 0.5]]))
        assert not info["diverged"] and not truncated
        assert physics.ego_positions()[:, 2].max() < 1.0
        assert info["speed_kmh"].max() < 30.0


def test_roundabout_resets_never_overlap(roundabout):
    for seed in range(40):
        roundabout.reset(seed=seed)
        mujoco.mj_forward(roundabout._base.physics.model.ptr, roundabout._base.physics.data.ptr)
        assert _ego_npc_contacts(roundabout) == [], f"reset seed {seed}"


def test_footprints_overlap_is_the_box_test():
    ego = np.array([[0.0, 0.0, 0.0]])
    # nose to tail on a lane (both cars 4.5 m long): 4.4 m apart overlap, 4.6 m do not
    assert footprints_overlap(np.array([-4.4, 0.0]), 0.0, ego)[0]
    assert not footprints_overlap(np.array([-4.6, 0.0]), 0.0, ego)[0]
    assert footprints_overlap(np.array([-4.6, 0.0]), 0.0, ego, margin_m=0.1)[0]
    # the next lane (3.5 m to the side) is clear; a crossing car over the nose is not
    assert not footprints_overlap(np.array([0.0, 3.5]), 0.0, ego)[0]
    assert footprints_overlap(np.array([3.0, 0.0]), np.pi / 2, ego)[0]  # reaches 2.25 + 0.95 = 3.2 m
    assert not footprints_overlap(np.array([3.3, 0.0]), np.pi / 2, ego)[0]
    assert footprints_overlap(np.array([0.0, 0.0]), 1.0, np.array([[9.0, 9.0, 0.0], [0.5, 0.0, 3.0]])).tolist() \
        == [False, True]


def _placement(traffic: Traffic) -> tuple[np.ndarray, ...]:
    return (traffic.lane.copy(), traffic.s.copy(), traffic.active.copy(), traffic.target.copy(),
            traffic.speed.copy(), traffic.ped_path.copy(), traffic.ped_u.copy(), traffic.ped_dir.copy())


@pytest.mark.parametrize("scenario", ["straight", "roundabout", "tjunction"])
def test_placement_unchanged_unless_an_npc_overlapped_an_ego(scenario):
    # The guard only acts on the fault: a reset whose old placement had no NPC on an ego draws
    # the same numbers and places the same traffic (bit-identical episodes); one that had is
    # redrawn and then clear. In the roundabout both kinds occur among 40 seeds.
    world = build_road(scenario, 0)
    spawns = np.array([[world.ego_spawns[v].x, world.ego_spawns[v].y, world.ego_spawns[v].yaw]
                       for v in EGO_NAMES])
    rng = np.random.default_rng(18)
    kinds = {"same": 0, "redrawn": 0}
    for seed in range(40):
        egos = spawns + rng.uniform([-1, -1, -0.03], [1, 1, 0.03], spawns.shape)  # ~ the spawn jitter
        old, new = Traffic(world, 30, 10), Traffic(world, 30, 10)
        old.reset(np.random.default_rng(seed), world.keep_clear)
        new.reset(np.random.default_rng(seed), world.keep_clear, egos)
        hit = [footprints_overlap(xy, yaw, egos).any() for xy, yaw in zip(old.xy[old.active], old.yaw[old.active],
                                                                         strict=True)]
        assert not any(footprints_overlap(xy, yaw, egos).any()
                       for xy, yaw in zip(new.xy[new.active], new.yaw[new.active], strict=True))
        if any(hit):
            kinds["redrawn"] += 1
            continue
        kinds["same"] += 1
        for a, b in zip(_placement(old), _placement(new), strict=True):
            np.testing.assert_array_equal(a, b)
    assert kinds["same"] > 0
    if scenario == "roundabout":
        assert kinds["redrawn"] > 0
    else:  # their keep-clear discs already cover the spawns: never redrawn
        assert kinds["redrawn"] == 0
