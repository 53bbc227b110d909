"""DrivingGymEnv: seeding, scripted vs policy drivers, recovery arbiters in the loop and the
causal reward reaching the MCAP log."""

from __future__ import annotations

import numpy as np
import pytest

from crrl_mj.telemetry import reader
from crrl_mj.train.gym_env import DrivingGymEnv

SMALL = {"num_npcs": 2, "num_pedestrians": 1}


def _rollout(env, seed, steps, action=None):
    obs, _ = env.reset(seed=seed)
    out = [obs["nav"].copy()]
    for _ in range(steps):
        a = np.zeros((2, 2)) if action is None else action
        obs, *_ = env.step(a)
        out.append(obs["nav"].copy())
    return np.stack(out)


def test_same_reset_seed_same_episode():
    env = DrivingGymEnv("roundabout", seed=0, camera=False, drivers="scripted", perturb_prob=0.1, **SMALL)
    try:
        a = _rollout(env, 11, 40)
        b = _rollout(env, 12, 40)
        c = _rollout(env, 11, 40)
        np.testing.assert_array_equal(a, c)
        assert not np.array_equal(a, b)
    finally:
        env.close()


def test_scripted_driver_ignores_the_action_row():
    env = DrivingGymEnv("straight", seed=0, camera=False, drivers=("scripted", "policy"), **SMALL)
    try:
        env.reset(seed=1)
        for _ in range(60):
            _, _, _, _, info = env.step(np.array([[0.0, -1.0], [0.0, 0.0]]))
        # V1 (scripted) drives off although its row says full reverse; V2 (policy) stays put
        assert info["speed_kmh"][0] > 10.0
        assert info["speed_kmh"][1] < 0.5
    finally:
        env.close()


def test_stall_recovery_runs_and_is_logged_with_causal_reward(tmp_path):
    path = tmp_path / "run.mcap"
    env = DrivingGymEnv("straight", seed=0, camera=False, recovery=("none", "heuristic"), reward="causal",
                        terminate_on=(), telemetry=path, max_steps=100, **SMALL)
    try:
        env.reset(seed=0)
        recovering_steps = []
        for t in range(100):
            _, reward, term, trunc, info = env.step(np.zeros((2, 2)))
            if info["recovering"][1]:
                recovering_steps.append(t)
                # the policy asked for (0, 0); the arbiter's command reached the simulator
                assert not np.array_equal(info["executed"][1], np.zeros(2))
        assert trunc and not term
        assert recovering_steps and recovering_steps[0] == 50  # 51st slow step
        assert "recoveries_v2" in info["episode"] and info["episode"]["recoveries_v2"] >= 1
    finally:
        env.close()
    events = reader.recovery_events(path)
    starts = events[(events.event == "start") & (events.vehicle == "v2")]
    assert list(starts.trigger)[:1] == ["stalled"]
    rewards = [msg for _, _, msg in reader.iter_messages(path, ["/v2/reward"])]
    assert len(rewards) == 100
    assert {"velocity", "collision", "recovery", "causal"} <= set(rewards[10]["terms"])
    # standing still before the stall: the lowest velocity tier, -0.3 per step
    assert rewards[10]["reward"] == pytest.approx(-0.3)
    telemetry = reader.episode_table(path, vehicle="v2")
    assert telemetry["recovering"].sum() == len(recovering_steps)


def test_causal_recovery_needs_a_model():
    with pytest.raises(ValueError, match="risk_model"):
        DrivingGymEnv("straight", camera=False, recovery=("none", "causal"), **SMALL)


def test_bad_options_are_rejected():
    with pytest.raises(ValueError, match="unknown scenario"):
        DrivingGymEnv("highway", camera=False)
    with pytest.raises(ValueError, match="unknown recovery"):
        DrivingGymEnv("straight", camera=False, recovery="sometimes")
    env = DrivingGymEnv("straight", camera=False, **SMALL)
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError, match="finite"):
            env.step(np.full((2, 2), np.nan))
    finally:
        env.close()


def test_stepping_a_finished_episode_asks_for_reset():
    env = DrivingGymEnv("straight", seed=0, camera=False, drivers="scripted", max_steps=3, **SMALL)
    try:
        env.reset(seed=1)
        ended = [env.step(np.zeros((2, 2)))[3] for _ in range(3)]
        assert ended == [False, False, True]  # truncated at max_steps (exactly 3)
        with pytest.raises(RuntimeError, match=r"episode has ended .* call reset\(\)"):
            env.step(np.zeros((2, 2)))
        env.reset(seed=2)
        env.step(np.zeros((2, 2)))  # a fresh episode steps again
    finally:
        env.close()
