"""LaneFollower.last_expert_action: the clean pure-pursuit label next to perturbed actions."""

from __future__ import annotations

import numpy as np
import pytest

import crrl_mj.envs as envs
from crrl_mj.envs.drivers import PERTURBATION_KINDS, LaneFollower


@pytest.fixture(scope="module")
def trajectory():
    """60 observations of a tiny straight-road world driven by a clean lane follower."""
    env = envs.load(
        "straight", seed=3, camera=False, num_npcs=2, num_pedestrians=0, terminate_on=()
    )
    try:
        lanes = env.task.world.lanes
        drivers = [LaneFollower(lanes, v) for v in ("v1", "v2")]
        ts = env.reset()
        observations = []
        for _ in range(60):
            observations.append(ts.observation)
            other = [ts.observation["v2/position"], ts.observation["v1/position"]]
            ts = env.step(
                np.stack([d.act(ts.observation, o) for d, o in zip(drivers, other, strict=True)])
            )
    finally:
        env.close()
    return lanes, observations


@pytest.mark.parametrize("kind", PERTURBATION_KINDS)
def test_expert_action_is_the_unperturbed_action_during_a_burst(trajectory, kind):
    lanes, observations = trajectory
    clean = LaneFollower(lanes, "v1")
    perturbed = LaneFollower(
        lanes, "v1", perturb_prob=1.0, perturb_kinds=(kind,), rng=np.random.default_rng(0)
    )
    burst_steps = 0
    for obs in observations:
        other = obs["v2/position"]
        expected = clean.act(obs, other)
        executed = perturbed.act(obs, other)
        assert not clean.last_perturbed
        np.testing.assert_array_equal(clean.last_expert_action, expected)
        np.testing.assert_array_equal(perturbed.last_expert_action, expected)
        assert perturbed.last_perturbed == (perturbed.last_perturbation == kind)
        if perturbed.last_perturbed:
            burst_steps += 1
            assert not np.allclose(executed, expected)  # really a different action
            if kind == "stop":
                np.testing.assert_array_equal(executed, [0.0, 0.0])
            elif kind == "reverse":
                assert executed[1] == -0.3
            elif kind == "drift":  # an offset on the expert's steer, same throttle
                assert executed[1] == expected[1] and 0.15 <= abs(executed[0] - expected[0]) <= 0.35
        else:
            np.testing.assert_array_equal(executed, expected)
    assert burst_steps > len(observations) // 2  # perturb_prob=1: bursts back to back


def test_chase_steers_towards_the_other_ego(trajectory):
    lanes, observations = trajectory
    obs = observations[10]
    driver = LaneFollower(lanes, "v1", perturb_prob=1.0, perturb_kinds=("chase",))
    driver.act(obs, obs["v2/position"])  # draws the burst; it starts at the next step
    xy, yaw = obs["v1/position"][:2], float(obs["v1/yaw"])
    # put the other ego 10 m ahead and 10 m to the left: chasing it means steering left (< 0)
    left = (
        xy + 10 * np.array([np.cos(yaw), np.sin(yaw)]) + 10 * np.array([-np.sin(yaw), np.cos(yaw)])
    )
    executed = driver.act(obs, left)
    assert driver.last_perturbation == "chase"
    assert executed[0] < -0.3 and executed[1] == 0.7
    assert driver.last_expert_action[0] > executed[0] + 0.3  # the expert keeps its lane


def test_reset_clears_the_burst_and_unknown_kinds_are_rejected(trajectory):
    lanes, observations = trajectory
    driver = LaneFollower(lanes, "v1", perturb_prob=1.0, perturb_kinds=("stop",))
    driver.act(observations[0])
    driver.act(observations[1])
    assert driver.last_perturbed
    driver.reset()
    driver.perturb_prob = 0.0
    np.testing.assert_array_equal(driver.act(observations[2]), driver.last_expert_action)
    assert not driver.last_perturbed and driver.last_perturbation == ""
    with pytest.raises(ValueError, match="perturb_kinds"):
        LaneFollower(lanes, "v1", perturb_kinds=("teleport",))
