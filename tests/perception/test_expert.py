"""SafeExpert (crrl_mj.perception.expert): the privileged expert passes or stops for what is
in its path, and collides less than the old lane-follower expert."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import crrl_mj.envs as envs
from crrl_mj.envs.obstacles import STATIC, _class_table
from crrl_mj.perception.expert import EXPERTS, SafeExpert, make_expert, throttle_for

STATIC_CODE, PED_CODE = 3, 2  # collision_with codes (task.py: 1 vehicle, 2 pedestrian, 3 static)


def _empty_straight(seed: int = 3, pedestrians: int = 0):
    return envs.load("straight", seed=seed, camera=False, num_npcs=0, num_pedestrians=pedestrians,
                     terminate_on=(), max_steps=1000)


def test_prop_in_the_lane_is_passed_without_contact_or_stopped_for():
    env = _empty_straight()
    try:
        ts = env.reset()
        physics = env.physics
        model, data = physics.model.ptr, physics.data.ptr
        xy0 = np.asarray(ts.observation["v1/position"])[:2]
        # move a roadside bin into V1's lane, 25 m ahead of it
        classes = _class_table(model)
        bins = [g for g in range(model.ngeom) if classes[g] == STATIC and model.geom_bodyid[g] == 0
                and "_bin" in (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "")]
        assert bins, "the straight world has no bins"
        prop = np.array([xy0[0] + 25.0, -1.75])
        model.geom_pos[bins[0], :2] = prop
        mujoco.mj_forward(model, data)
        expert = SafeExpert.for_env(env)
        offsets, xs, speeds = [], [], []
        for _ in range(300):
            o = ts.observation
            ts = env.step(expert.act(o))
            o = ts.observation
            assert int(o["v1/collision_with"]) != STATIC_CODE, "V1 touched the prop"
            offsets.append(expert.last_plan[0]["offset_m"])
            xs.append(float(o["v1/position"][0]))
            speeds.append(float(o["v1/speed_kmh"]))
    finally:
        env.close()
    passed = max(xs) > prop[0] + 5.0
    stopped_short = min(speeds[-20:]) < 1.0 and max(xs) < prop[0] - 2.25
    assert passed or stopped_short
    if passed:  # it steered around the prop, and back into its lane afterwards
        assert max(abs(d) for d in offsets) > 0.0
        assert offsets[-1] == 0.0


def test_pedestrian_standing_in_the_lane_ahead_makes_it_stop():
    env = _empty_straight(pedestrians=1)
    try:
        ts = env.reset()
        traffic = env.task.traffic
        x0 = float(ts.observation["v1/position"][0])
        paths = env.task.world.pedestrian_paths
        crossings = [i for i, p in enumerate(paths) if abs(p[0, 0] - p[-1, 0]) < 1e-6 and p[0, 0] > x0 + 20.0]
        assert crossings, "no zebra crossing ahead of V1"
        i = min(crossings, key=lambda j: paths[j][0, 0])
        path = paths[i]
        # the pedestrian stands still on the crossing, in V1's lane (y = -1.75)
        traffic.ped_path[0] = i
        traffic.ped_u[0] = abs(-1.75 - path[0, 1])
        traffic.ped_dir[0] = 1.0 if path[-1, 1] > path[0, 1] else -1.0
        traffic.ped_speed[0] = 0.0
        ts = env.step(np.zeros((2, 2)))
        ped = traffic.ped_xy[0].copy()
        assert abs(ped[1] + 1.75) < 0.05
        expert = SafeExpert.for_env(env)
        xs, speeds = [], []
        for _ in range(int((ped[0] - x0) / 5.0 * 20) + 200):
            ts = env.step(expert.act(ts.observation))
            o = ts.observation
            assert int(o["v1/collision_with"]) != PED_CODE, "V1 hit the pedestrian"
            xs.append(float(o["v1/position"][0]))
            speeds.append(float(o["v1/speed_kmh"]))
    finally:
        env.close()
    assert max(speeds) > 15.0  # it drove up at speed ...
    assert speeds[-1] < 1.0  # ... and stands
    assert max(xs) < ped[0] - 2.25  # before the pedestrian


def test_throttle_brakes_above_the_plan_and_does_not_roll_back_at_a_stop():
    assert throttle_for(20.0, 19.5, 0.8) == pytest.approx(20.0 / 24.0)
    assert throttle_for(8.0, 20.0, 0.8) == -1.0  # 12 km/h too fast: full brake
    assert -1.0 < throttle_for(8.0, 10.0, 0.8) < 0.0  # a little too fast: a little brake
    # stopped with the reverse torque still applied: cancel it in one blended step
    assert throttle_for(0.0, 0.5, -0.05) == pytest.approx(0.45)  # 0.9 * -0.05 + 0.1 * 0.45 = 0
    assert throttle_for(0.0, 0.5, -0.3) == 1.0  # as far as one command goes
    assert throttle_for(0.0, 0.5, 0.0) == 0.0


@pytest.mark.slow
def test_safe_expert_collides_less_than_the_yield_action_expert_at_the_t_junction():
    """Both egos scripted in the bench's busy T-junction (30 NPC cars, 10 pedestrians), the
    same three episode seeds: the old expert collides, the new one clearly less."""
    from crrl_mj.train.gym_env import DrivingGymEnv

    assert EXPERTS == ("yield_action", "safe")
    totals = {}
    for name in EXPERTS:
        env = DrivingGymEnv("tjunction", seed=0, max_steps=300, terminate_on=(), reward="pretrain", camera=False)
        total = 0.0
        try:
            for seed in (1002, 1004, 1013):
                env.reset(seed=seed)
                expert = make_expert(name, env._base)
                for _ in range(300):
                    _, _, term, trunc, info = env.step(expert.act(env._obs))
                    if term or trunc:
                        break
                total += info["episode"]["collisions_v1"] + info["episode"]["collisions_v2"]
        finally:
            env.close()
        totals[name] = total
    assert totals["yield_action"] >= 4
    assert totals["safe"] <= totals["yield_action"] / 2
