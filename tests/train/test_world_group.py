"""Several worlds per worker process (``worlds_per_process``): the same transitions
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
    env = DrivingVecEnv(["straight", "tjunction", "straight", "roundabout"], learners=("v1", "v2"),
                        encoder=ObservationEncoder(str(encoder_file)),
                        seed=5, max_steps=6, rollout_steps=10, env_kwargs=SMALL, vectorization="async",
                        telemetry_dir=tmp_path, worlds_per_process=worlds_per_process)
    g = torch.Generator().manual_seed(0)
    out = []
    try:
        assert env.encode_in_workers
        assert len(env.vec.processes) == 4 // worlds_per_process
        out.append(env.get_observations()["policy"].clone())
        for _ in range(steps):
            obs, rew, dones, extras = env.step(torch.rand(8, 2, generator=g) * 2 - 1)
            out.append((obs["policy"].clone(), rew.clone(), dones.clone(), extras["time_outs"].clone(),
                        [dict(e) for e in extras["episodes"]], extras["executed_actions"].clone()))
    finally:
        env.close()
    return out, env.telemetry_paths


def _same(x, y) -> bool:
    return x == y or (isinstance(x, float) and np.isnan(x) and np.isnan(y))


def test_grouped_worlds_give_the_transitions_of_one_world_per_process(encoder_file, tmp_path):
    """Four worlds, two per process, against one process each (world order across groups,
    each world's seeds): auto-resets at the 6-step episode limit (inside the groups) and the
    resets at the 10-step iteration boundary included."""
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
    assert ended == 4 * 3  # episodes ended at steps 6 (limit), 10 (boundary) and 16 (limit) in every world
    for pa, pb in zip(paths_a, paths_b, strict=True):  # one MCAP file per world, the same messages
        sa, sb = summarize(pa), summarize(pb)
        assert sa.message_count == sb.message_count > 0
        assert {t: c.message_count for t, c in sa.channels.items()} == {t: c.message_count for t, c in sb.channels.items()}
        assert sa.episodes == sb.episodes


def _assert_same_obs(a, b) -> None:
    assert a.keys() == b.keys()
    np.testing.assert_array_equal(a["nav"], b["nav"])
    np.testing.assert_allclose(a["latent"], b["latent"], atol=1e-5, rtol=1e-4)  # the encoder's batch


def _assert_same_infos(a: dict, b: dict) -> None:
    assert a.keys() == b.keys(), (sorted(a), sorted(b))
    for key in a:
        if isinstance(a[key], dict):
            _assert_same_infos(a[key], b[key])
        elif key == "final_obs":
            for x, y in zip(a[key], b[key], strict=True):
                assert (x is None) == (y is None)
                if x is not None:
                    _assert_same_obs(x, y)
        else:  # values and their `_key` masks (NaN equals NaN here)
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_grouped_worlds_match_gymnasiums_async_vector_env(encoder_file):
    """GroupedWorlds (2 processes x 2 worlds) against Gymnasium's own AsyncVectorEnv with one
    world per process and same-step auto-reset, on worlds whose episodes end at different
    steps: observations, rewards, terminations, and every info with its masks (final_info /
    final_obs of the worlds that ended, the auto-reset's seed) are the same; so are a masked
    reset of one world of the second group, a pending seed set on one world, call and set_attr."""
    from functools import partial

    from gymnasium.vector import AsyncVectorEnv, AutoresetMode

    from crrl_mj.train.vecenv import _make_world

    enc = ObservationEncoder(str(encoder_file))
    base = dict(scenario="straight", **SMALL, latent_encoder=str(encoder_file), latent_options=enc.options)
    kws = [dict(base, seed=w, max_steps=m) for w, m in enumerate((4, 6, 5, 7))]
    ref = AsyncVectorEnv([partial(_make_world, kw, True) for kw in kws], shared_memory=True, context="spawn",
                         autoreset_mode=AutoresetMode.SAME_STEP)
    grp = GroupedWorlds(kws, worlds_per_process=2)
    try:
        assert len(grp.processes) == 2
        first = [vec.reset(seed=[11, 12, 13, 14]) for vec in (ref, grp)]
        _assert_same_obs(first[0][0], first[1][0])
        _assert_same_infos(first[0][1], first[1][1])
        rng = np.random.default_rng(0)
        ended = np.zeros(4, int)
        for t in range(12):
            if t == 2:  # world 3 ends at step 7: its auto-reset takes this seed
                for vec in (ref, grp):
                    vec.set_attr("_pending_seed", [None, None, None, 99])
            if t == 9:  # world 2 (second group) alone, with its seed; world 3 stays where it is
                out = [vec.reset(seed=[None, None, 21, None], options={"reset_mask": np.array([False, False, True, False])})
                       for vec in (ref, grp)]
                _assert_same_obs(out[0][0], out[1][0])
                _assert_same_infos(out[0][1], out[1][1])
                assert out[1][1]["_seed"].tolist() == [False, False, True, False] and int(out[1][1]["seed"][2]) == 21
            act = rng.uniform(-1, 1, (4, 2, 2)).astype(np.float32)
            (o1, r1, te1, tr1, i1), (o2, r2, te2, tr2, i2) = ref.step(act), grp.step(act)
            _assert_same_obs(o1, o2)
            np.testing.assert_array_equal(r1, r2)
            np.testing.assert_array_equal(te1, te2)
            np.testing.assert_array_equal(tr1, tr2)
            _assert_same_infos(i1, i2)
            ended += np.logical_or(te2, tr2)
            if t == 6:
                assert i2["_final_info"].tolist() == [False, False, False, True] and int(i2["seed"][3]) == 99
        assert ended.tolist() == [3, 2, 1, 1]  # different episode ends, partly in the same group
        assert grp.call("_episode_seed") == ref.call("_episode_seed")
        with pytest.raises(ValueError, match="not allowed"):
            grp.call("close")
    finally:
        ref.close()
        grp.close()


@pytest.mark.parametrize("worlds, per_process, vectorization, message", [
    (3, 2, "async", "worlds_per_process=2 must be >= 1 and divide"),
    (2, 0, "async", "worlds_per_process=0 must be >= 1 and divide"),
    (2, 2, "sync", "worlds_per_process=2 needs vectorization='async'"),
])
def test_worlds_per_process_must_divide_the_worlds(encoder_file, worlds, per_process, vectorization, message):
    with pytest.raises(ValueError, match=message):
        DrivingVecEnv("straight", num_worlds=worlds, encoder=ObservationEncoder(str(encoder_file)),
                      env_kwargs=SMALL, vectorization=vectorization, worlds_per_process=per_process)
