"""Gymnasium registry / wrappers and the PettingZoo two-ego interface."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import crrl_mj  # noqa: F401  (registers the ids)
from crrl_mj.gym_envs import GYM_IDS

SMALL = {"num_npcs": 4, "num_pedestrians": 2, "max_steps": 40}


@pytest.mark.parametrize("env_id", sorted(GYM_IDS.values()))
def test_registered_ids_pass_gymnasium_env_checker(env_id):
    env = gym.make(env_id, **SMALL)
    try:
        check_env(env.unwrapped, skip_render_check=True)
        obs, _ = env.reset(seed=3)
        assert env.observation_space.contains(obs)
        assert env.action_space.shape == (2,)
    finally:
        env.close()


def test_same_seed_same_episode_and_v2_action_moves_v2():
    env = gym.make("crrl_mj/Straight-v0", observation="nav", **SMALL)
    try:
        runs = []
        for _ in range(2):
            obs, _ = env.reset(seed=11)
            traj = [obs]
            for _ in range(20):
                obs, *_ = env.step(np.array([0.0, 1.0], np.float32))
                traj.append(obs)
            runs.append(np.stack(traj))
        np.testing.assert_array_equal(runs[0], runs[1])
        # nav[1] is V2's speed in km/h: full throttle must get V2 moving
        assert runs[0][-1][1] > 3.0
    finally:
        env.close()


def test_step_after_episode_end_is_a_clear_error():
    env = gym.make("crrl_mj/Straight-v0", observation="nav", num_npcs=0, num_pedestrians=0, max_steps=3)
    try:
        env.reset(seed=0)
        done = False
        while not done:
            _, _, term, trunc, info = env.step(np.zeros(2, np.float32))
            done = term or trunc
        assert "crrl_episode" in info and "episode" not in info
        with pytest.raises(RuntimeError, match="call reset"):
            env.unwrapped.step(np.zeros(2, np.float32))
    finally:
        env.close()


def test_record_episode_statistics_and_record_video(tmp_path):
    env = gym.make("crrl_mj/TJunction-v0", render_mode="rgb_array", render_size=(96, 128),
                   observation="nav", max_steps=15, num_npcs=2, num_pedestrians=0)
    assert env.metadata["render_fps"] == 20
    env = gym.wrappers.RecordEpisodeStatistics(env)
    env = gym.wrappers.RecordVideo(env, str(tmp_path), episode_trigger=lambda ep: True, disable_logger=True)
    try:
        env.reset(seed=0)
        done, info = False, {}
        while not done:
            _, _, term, trunc, info = env.step(np.array([0.0, 0.5], np.float32))
            done = term or trunc
        assert info["episode"]["l"] == 15
        frame = env.unwrapped.render()
        assert frame.shape == (96, 128, 3) and frame.dtype == np.uint8 and frame.std() > 0
    finally:
        env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_bad_keyword_values_are_one_line_errors():
    with pytest.raises(ValueError, match="observation='pixels'"):
        gym.make("crrl_mj/Straight-v0", observation="pixels")
    with pytest.raises(ValueError, match="v1_driver='human'"):
        gym.make("crrl_mj/Straight-v0", v1_driver="human")


def test_pretrained_v1_drives_from_its_own_camera():
    env = gym.make("crrl_mj/Straight-v0", v1_driver="pretrained", observation="policy", **SMALL)
    try:
        obs, _ = env.reset(seed=1)
        assert obs.shape == (100,) and obs.dtype == np.float32
        for _ in range(25):
            obs, _, term, trunc, info = env.step(np.zeros(2, np.float32))
        assert info["speed_kmh"][0] > 3.0  # V1 (the frozen driver) is under way
    finally:
        env.close()


def test_pettingzoo_parallel_api():
    from pettingzoo.test import parallel_api_test

    from crrl_mj.gym_envs import parallel_env

    env = parallel_env("straight", observation="nav", **SMALL)
    try:
        parallel_api_test(env, num_cycles=30)
        obs, _ = env.reset(seed=0)
        assert set(obs) == {"v1", "v2"}
        _, rewards, term, trunc, _ = env.step({"v1": np.zeros(2), "v2": np.array([0.0, 1.0])})
        assert set(rewards) == {"v1", "v2"} and not any(term.values())
    finally:
        env.close()


def test_spec_max_episode_steps_is_the_env_step_limit():
    assert gym.make("crrl_mj/Straight-v0", observation="nav").spec.max_episode_steps == 500
    env = gym.make("crrl_mj/Straight-v0", observation="nav", max_steps=77)
    assert env.spec.max_episode_steps == 77
    env.reset(seed=0)
    steps, done = 0, False
    while not done:
        _, _, terminated, truncated, _ = env.step(np.array([0.0, 0.0]))
        steps, done = steps + 1, terminated or truncated
    assert steps <= 77  # the world's own limit, no TimeLimit cutting it short or letting it run on
    env.close()


def test_async_vector_env_after_a_render_names_the_spawn_context():
    """A fork-started AsyncVectorEnv after this process rendered would hang in its workers: it
    is refused at once, in one line naming the fix."""
    env = gym.make("crrl_mj/Straight-v0", render_mode="rgb_array")
    env.reset(seed=0)
    env.render()
    try:
        with pytest.raises(RuntimeError) as info:
            gym.make_vec("crrl_mj/TJunction-v0", 2, vectorization_mode="async", vector_kwargs={"context": "fork"})
        message = str(info.value)
        assert "\n" not in message and 'vector_kwargs={"context": "spawn"}' in message
    finally:
        env.close()
