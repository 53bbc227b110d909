"""Several worlds per worker process (``worlds_per_process``, issue 14): the same transitions
as one world per process, each world with its own seeds, resets and MCAP file."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crrl_mj.telemetry import summarize
from crrl_mj.train.policy import ObservationEncoder
from crrl_mj.train.vecenv import DrivingVecEnv
from crrl_mj.train.world_group import GroupedWorlds

SMALL = {"num_npcs": 2, "num_pedestrians": 1}


def _rollout(encoder_file, tmp_path, worlds_per_process: int, steps: int = 16):
    """Both egos learn, so the actions are the test's own: the physics cannot depend on the
    latents' float rounding and every reward and episode must be equal."""
    env = DrivingVecEnv("straight", num_worlds=2, learners=("v1", "v2"), encoder=ObservationEncoder(str(encoder_file)),
                        seed=5, max_steps=6, rollout_steps=10, env_kwargs=SMALL, vectorization="async",
                        telemetry_dir=tmp_path, worlds_per_process=worlds_per_process)
    g = torch.Generator().manual_seed(0)
    out = []
    try:
        assert env.encode_in_workers
        assert len(env.vec.processes) == 2 // worlds_per_process
        out.append(env.get_observations()["policy"].clone())
        for _ in range(steps):
            obs, rew, dones, extras = env.step(torch.rand(4, 2, generator=g) * 2 - 1)
            out.append((obs["policy"].clone(), rew.clone(), dones.clone(), extras["time_outs"].clone(),
                        [dict(e) for e in extras["episodes"]], extras["executed_actions"].clone()))
    finally:
        env.close()
    return out, env.telemetry_paths


def _same(x, y) -> bool:
    return x == y or (isinstance(x, float) and np.isnan(x) and np.isnan(y))


def test_grouped_worlds_give_the_transitions_of_one_world_per_process(encoder_file, tmp_path):
    """Two worlds in one process against one process each: auto-resets at the 6-step episode
    limit (inside the group) and the 10-step iteration boundary (a masked reset) included."""
    (a, paths_a), (b, paths_b) = (_rollout(encoder_file, tmp_path / "one", 1),
                                  _rollout(encoder_file, tmp_path / "grouped", 2))
    torch.testing.assert_close(a[0], b[0], atol=1e-5, rtol=1e-4)
    ended = 0
    for x, y in zip(a[1:], b[1:], strict=True):
        torch.testing.assert_close(x[0], y[0], atol=1e-5, rtol=1e-4)  # latents: the encoder's batch
        for i in (1, 2, 3, 5):  # rewards, dones, time-outs, executed actions: bit for bit
            assert torch.equal(x[i], y[i])
        assert len(x[4]) == len(y[4])
        for ea, eb in zip(x[4], y[4], strict=True):
            assert ea.keys() == eb.keys() and all(_same(ea[k], eb[k]) for k in ea), (ea, eb)
        ended += len(x[4])
    assert ended == 2 * 3  # episodes ended at steps 6 (limit), 10 (boundary) and 16 (limit) in both worlds
    for pa, pb in zip(paths_a, paths_b, strict=True):  # one MCAP file per world, the same messages
        sa, sb = summarize(pa), summarize(pb)
        assert sa.message_count == sb.message_count > 0
        assert {t: c.message_count for t, c in sa.channels.items()} == {t: c.message_count for t, c in sb.channels.items()}
        assert sa.episodes == sb.episodes


def test_a_masked_reset_resets_only_those_worlds(encoder_file):
    """reset(options={"reset_mask": ...}) restarts the chosen worlds of a group with their seeds
    and leaves the other world of the same process where it was."""
    enc = ObservationEncoder(str(encoder_file))
    kw = dict(scenario="straight", max_steps=50, **SMALL, latent_encoder=str(encoder_file), latent_options=enc.options)
    vec = GroupedWorlds([dict(kw, seed=1), dict(kw, seed=2)], worlds_per_process=2)
    try:
        first, _ = vec.reset(seed=[11, 12])
        act = np.zeros((2, 2, 2), np.float32)
        act[..., 1] = 1.0  # full throttle: both cars move
        for _ in range(5):
            moved, *_ = vec.step(act)
        again, info = vec.reset(seed=[11, None], options={"reset_mask": np.array([True, False])})
        np.testing.assert_allclose(again["nav"][0], first["nav"][0])  # world 0: its seed's start again
        np.testing.assert_array_equal(again["nav"][1], moved["nav"][1])  # world 1: untouched
        assert not np.allclose(moved["nav"][0], first["nav"][0])
        assert info["_seed"].tolist() == [True, False] and int(info["seed"][0]) == 11
        assert vec.call("_episode_seed") == (11, 12)
        vec.set_attr("_pending_seed", [21, 22])
        assert vec.call("_pending_seed") == (21, 22)
    finally:
        vec.close()


@pytest.mark.parametrize("worlds, per_process", [(3, 2), (2, 0)])
def test_worlds_per_process_must_divide_the_worlds(encoder_file, worlds, per_process):
    with pytest.raises(ValueError, match=f"worlds_per_process={per_process} must be >= 1 and divide"):
        DrivingVecEnv("straight", num_worlds=worlds, encoder=ObservationEncoder(str(encoder_file)),
                      env_kwargs=SMALL, vectorization="async", worlds_per_process=per_process)
