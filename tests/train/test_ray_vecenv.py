"""Worlds in Ray actors give the same first iteration (observations, rewards, dones) as the
local vector env for the same config; the actors get the rendering settings through their
runtime environment; Ray missing is one line naming the extra."""

from __future__ import annotations

import sys

import pytest
import torch


def _env_args(encoder_file):
    from crrl_mj.train.policy import ObservationEncoder

    return dict(encoder=ObservationEncoder(str(encoder_file)), seed=5, max_steps=6, rollout_steps=6,
                env_kwargs={"num_npcs": 2, "num_pedestrians": 1})


def _first_iteration(env, steps: int = 8):
    """Observations and rewards of the first iteration and two steps into the next (the
    iteration-boundary reset), with fixed actions."""
    gen = torch.Generator().manual_seed(0)
    obs = [env.get_observations()["policy"].clone()]
    rewards, dones = [], []
    for _ in range(steps):
        actions = torch.rand((env.num_envs, 2), generator=gen) * 2 - 1
        td, rew, done, _ = env.step(actions)
        obs.append(td["policy"].clone())
        rewards.append(rew.clone())
        dones.append(done.clone())
    return torch.stack(obs), torch.stack(rewards), torch.stack(dones)


@pytest.mark.slow
def test_ray_hosted_worlds_equal_the_local_vector_env(encoder_file):
    ray = pytest.importorskip("ray")
    from crrl_mj.train.ray_vecenv import RayDrivingVecEnv
    from crrl_mj.train.vecenv import DrivingVecEnv

    local = DrivingVecEnv(["straight", "tjunction", "straight"], vectorization="sync", **_env_args(encoder_file))
    try:
        want = _first_iteration(local)
    finally:
        local.close()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        # three worlds on two actors (2 + 1): the blocks are stitched back in world order
        remote = RayDrivingVecEnv(["straight", "tjunction", "straight"], worlds_per_actor=2,
                                  **_env_args(encoder_file))
        try:
            got = _first_iteration(remote)
            env_vars = ray.get(remote.vec.actors[0].__ray_call__.remote(
                lambda self: {k: __import__("os").environ.get(k) for k in ("MUJOCO_GL", "LP_NUM_THREADS")}))
        finally:
            remote.close()
    finally:
        ray.shutdown()
    for name, a, b in zip(("observations", "rewards", "dones"), want, got, strict=True):
        assert torch.equal(a, b), name
    assert bool(want[2][5].all())  # step 6 is the iteration boundary: every world restarted
    assert want[1].abs().sum() > 0 and not torch.equal(want[0][0], want[0][6])  # a real rollout
    assert env_vars == {"MUJOCO_GL": "egl", "LP_NUM_THREADS": "0"}


def test_without_ray_the_error_names_the_extra(monkeypatch, encoder_file):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    from crrl_mj.train.ray_vecenv import RayDrivingVecEnv

    with pytest.raises(ImportError, match=r"crrl_mj\[cluster\].*ray==2\.60\.0") as info:
        RayDrivingVecEnv("straight", **_env_args(encoder_file))
    assert len(str(info.value).splitlines()) == 1


def test_actor_environment_passes_rendering_and_thread_settings():
    from crrl_mj.train.ray_vecenv import actor_env_vars

    env = actor_env_vars({"MUJOCO_EGL_DEVICE_ID": "1", "PYTHONPATH": "/src", "HOME": "/root"})
    assert env["MUJOCO_GL"] == "egl" and env["MUJOCO_EGL_DEVICE_ID"] == "1" and env["PYTHONPATH"] == "/src"
    assert env["LP_NUM_THREADS"] == "0" and env["OMP_NUM_THREADS"] == "1" and "HOME" not in env
    assert actor_env_vars({"MUJOCO_GL": "osmesa"})["MUJOCO_GL"] == "osmesa"


def test_train_cli_refuses_vectorization_ray_without_ray_naming_the_extra(monkeypatch, capsys, tmp_path):
    from crrl_mj.train.__main__ import main

    monkeypatch.setitem(sys.modules, "ray", None)
    assert main(["task=straight", "preset=smoke", "vectorization=ray", f"out={tmp_path}"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "vectorization=ray" in err and "crrl_mj[cluster]" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_more_actors_than_the_cluster_has_cpus_is_refused_not_a_hang():
    ray = pytest.importorskip("ray")
    from crrl_mj.train.ray_vecenv import RayWorlds

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        with pytest.raises(ValueError, match="3 world actors x 1 CPUs need 3 CPUs; the Ray cluster has 2"):
            RayWorlds([{"scenario": "straight"}] * 3)
    finally:
        ray.shutdown()
