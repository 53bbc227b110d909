"""The rsl-rl VecEnv adapter and the trainer: rsl-rl compatibility, executed actions,
atomic checkpoints and exact resume."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from rsl_rl.runners import OnPolicyRunner

from crrl_mj.train.policy import OBS_DIM, DrivingPolicy, ObservationEncoder
from crrl_mj.train.trainer import StdSchedule, Trainer, default_train_cfg
from crrl_mj.train.vecenv import DrivingVecEnv

SMALL = {"num_npcs": 2, "num_pedestrians": 1}


def make_env(encoder_file, *, steps=6, learners=("v2",), worlds=1, max_steps=50, **kw):
    env_kwargs = dict(SMALL, **kw.pop("env_kwargs", {}))
    return DrivingVecEnv("straight", num_worlds=worlds, learners=learners,
                         encoder=ObservationEncoder(str(encoder_file)), seed=3, max_steps=max_steps,
                         rollout_steps=steps, env_kwargs=env_kwargs, vectorization="sync", **kw)


def test_observations_are_latent_plus_nav(encoder_file):
    env = make_env(encoder_file, learners=("v1", "v2"))
    try:
        obs = env.get_observations()["policy"]
        assert obs.shape == (2, OBS_DIM)
        assert torch.isfinite(obs).all()
        # the last 5 columns are the nav features: both cars start at rest, so speed is ~0
        assert float(obs[:, -4].abs().max()) < 1.0
    finally:
        env.close()


def test_iteration_boundary_resets_with_time_outs(encoder_file):
    env = make_env(encoder_file, steps=4)
    try:
        for i in range(4):
            obs, rew, dones, extras = env.step(torch.tensor([[0.0, 0.5]]))
            assert rew.shape == (1,) and dones.shape == (1,)
            if i < 3:
                assert not dones.any()
        # the fourth step ends the iteration: done, flagged as a truncation, episode summary out
        assert dones.tolist() == [1] and extras["time_outs"].tolist() == [1]
        assert extras["episodes"] and extras["episodes"][0]["truncated_by_iteration"]
        assert "Episode/reward_v2" in extras["log"]
        assert env.iteration == 1
    finally:
        env.close()


def test_short_onpolicyrunner_learn(encoder_file, tmp_path):
    """The adapter satisfies rsl-rl's own runner (5.x config layout)."""
    env = make_env(encoder_file, steps=5)
    try:
        cfg = default_train_cfg(stage="pretrain", num_steps_per_env=5, num_mini_batches=1)
        runner = OnPolicyRunner(env, cfg, log_dir=str(tmp_path / "rsl"), device="cpu")
        before = [p.clone() for p in runner.alg.get_policy().parameters()]
        runner.learn(2)
        after = list(runner.alg.get_policy().parameters())
        assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
        assert list((tmp_path / "rsl").glob("model_*.pt"))
    finally:
        env.close()


def test_executed_actions_reach_the_buffer_under_recovery(encoder_file):
    """A stalled V2 under heuristic recovery: the stored actions are the arbiter's commands."""
    env = make_env(encoder_file, steps=60, max_steps=100, env_kwargs={"recovery": ("none", "heuristic"), "reward": "causal",
                                                      "terminate_on": ()})
    try:
        cfg = default_train_cfg(stage="causal", num_steps_per_env=60, num_mini_batches=1)
        trainer = Trainer(env, cfg, None, seed=0, tensorboard=False)
        alg = trainer.alg
        obs = env.get_observations()
        seen_override = False
        with torch.inference_mode():
            for _ in range(60):
                alg.act(obs)
                sampled = alg.transition.actions.clone()
                # hold V2 still so the stall trigger fires after 50 steps
                stop = torch.zeros_like(sampled)
                alg.transition.actions = stop
                obs, rew, dones, extras = env.step(stop)
                alg.process_env_step(obs, rew, dones, extras)
                if bool(extras["executed_mask"].any()):
                    seen_override = True
                    stored = alg.storage.actions[alg.storage.step - 1]
                    assert torch.equal(stored, extras["executed_actions"])
                    assert not torch.equal(stored, stop)
                    logp = alg.storage.actions_log_prob[alg.storage.step - 1]
                    assert torch.isfinite(logp).all()
        assert seen_override, "the stall trigger never fired"
    finally:
        env.close()


def _run(encoder_file, tmp_path, name, plan):
    env = make_env(encoder_file, steps=5)
    try:
        cfg = default_train_cfg(stage="pretrain", num_steps_per_env=5, num_mini_batches=1)
        sched = StdSchedule(0.2, 0.05, 4)
        trainer = Trainer(env, cfg, tmp_path / name, seed=7, std_schedule=sched, tensorboard=False)
        trainer.learn(plan[0])
        if len(plan) > 1:
            ckpt = tmp_path / name / "checkpoints" / "last.pt"
            trainer.close()
            env.close()
            env = make_env(encoder_file, steps=5)
            trainer = Trainer(env, cfg, tmp_path / name, seed=12345, std_schedule=sched, tensorboard=False)
            trainer.load(ckpt)
            trainer.learn(plan[1])
        return {k: v.clone() for k, v in trainer.actor.state_dict().items()}, trainer.iteration
    finally:
        env.close()


def test_resume_two_plus_two_equals_four(encoder_file, tmp_path):
    straight, it_a = _run(encoder_file, tmp_path, "a", [4])
    resumed, it_b = _run(encoder_file, tmp_path, "b", [2, 2])
    assert it_a == it_b == 4
    for k in straight:
        assert torch.equal(straight[k], resumed[k]), k
    # the std schedule reached its end value
    assert torch.allclose(resumed["distribution.std_param"], torch.full((2,), 0.05 + 0.15 * 0.25))


def test_checkpoint_roundtrip_into_driving_policy(encoder_file, tmp_path):
    env = make_env(encoder_file, steps=5)
    try:
        cfg = default_train_cfg(stage="pretrain", num_steps_per_env=5, num_mini_batches=1)
        trainer = Trainer(env, cfg, tmp_path / "run", seed=1, tensorboard=False)
        trainer.learn(1)
        path = tmp_path / "run" / "checkpoints" / "last.pt"
        assert path.is_file() and not list(path.parent.glob("*.tmp"))
        policy = DrivingPolicy.load(path)
        obs = env.get_observations()["policy"]
        expected = trainer.actor(env.get_observations())  # deterministic mean
        got = policy.act_obs(obs)
        assert torch.allclose(expected, got)
        seg = np.zeros((3, 80, 160, 3), np.uint8)
        acts = policy.act(seg, np.zeros((3, 5), np.float32))
        assert acts.shape == (3, 2) and np.all(np.abs(acts) <= 1.0)
    finally:
        env.close()


def test_bad_learner_name_is_rejected(encoder_file):
    with pytest.raises(ValueError, match="learners"):
        make_env(encoder_file, learners=("v3",))


def test_fused_encoder_matches_the_frozen_encoder():
    """BatchNorm folding must not change the latent the policy sees."""
    from torch import nn

    from crrl_mj.perception import Encoder, FrozenEncoder, VAEConfig

    torch.manual_seed(1)
    enc = Encoder(VAEConfig())
    for m in enc.modules():  # non-trivial running statistics, as after training
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.normal_()
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.normal_()
            m.bias.data.normal_()
    frozen = FrozenEncoder(enc)
    obs_enc = ObservationEncoder(frozen, precision="fp32")  # the exact path (the default auto path is approximate)
    frames = np.random.default_rng(0).integers(0, 256, (5, 80, 160, 3)).astype(np.uint8)
    nav = np.arange(25, dtype=np.float32).reshape(5, 5)
    out = obs_enc(frames, nav).numpy()
    np.testing.assert_allclose(out[:, :95], frozen.encode(frames), atol=1e-5, rtol=1e-4)
    np.testing.assert_array_equal(out[:, 95:], nav)


def test_encoding_in_the_workers_gives_the_same_observations(encoder_file):
    """Async worlds encode their own frames by default; the latents equal main-process ones."""
    kw = dict(num_worlds=2, learners=("v1", "v2"), encoder=ObservationEncoder(str(encoder_file)), seed=5,
              max_steps=20, rollout_steps=20, env_kwargs=SMALL, vectorization="async")
    a = DrivingVecEnv("straight", encode_in_workers=True, **kw)
    b = DrivingVecEnv("straight", encode_in_workers=False, **kw)
    try:
        assert a.encode_in_workers and not b.encode_in_workers
        torch.testing.assert_close(a.get_observations()["policy"], b.get_observations()["policy"], atol=1e-5, rtol=1e-4)
        act = torch.tensor([[0.1, 0.5], [0.0, 0.4], [-0.1, 0.6], [0.0, 0.3]])
        for _ in range(3):
            oa, ra, *_ = a.step(act)
            ob, rb, *_ = b.step(act)
        torch.testing.assert_close(oa["policy"], ob["policy"], atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(ra, rb)
    finally:
        a.close()
        b.close()


def test_failure_of_one_ego_is_terminal_only_for_that_ego(encoder_file):
    """V1 drives off the lane (a pretraining termination); V2 was fine: its row is a truncation."""
    env = make_env(encoder_file, steps=200, max_steps=200, learners=("v1", "v2"),
                   env_kwargs={"terminate_on": ("lane",)})
    try:
        act = torch.tensor([[1.0, 1.0], [0.0, 0.0]])  # V1 full lock + throttle, V2 parked
        for _ in range(200):
            obs, rew, dones, extras = env.step(act)
            if dones.any():
                break
        assert dones.tolist() == [1, 1]
        assert extras["time_outs"].tolist() == [0, 1]
        assert float(rew[0]) == -10.0  # SPEC 3 terminal penalty for the failed ego only
    finally:
        env.close()


def test_iteration_boundary_logs_no_phantom_episodes(encoder_file, tmp_path):
    """Episodes that end on the boundary auto-reset straight into the next iteration's
    seeded episode: every logged episode has exactly rollout_steps steps."""
    from crrl_mj.telemetry import reader

    env = make_env(encoder_file, steps=8, max_steps=8, telemetry_dir=tmp_path)
    try:
        for _ in range(8 * 3):
            env.step(torch.tensor([[0.0, 0.5]]))
    finally:
        env.close()
    table = reader.episode_table(env.telemetry_paths[0], vehicle="v2")
    counts = table.groupby("episode").size()
    assert list(counts.iloc[:3]) == [9, 9, 9]  # reset row + 8 steps, no 1-row episodes


def test_train_metrics_reach_the_mcap_log(encoder_file, tmp_path):
    """Every iteration's scalars (the ones TensorBoard gets) are on /train/metrics, wall-clock
    stamped, readable while training runs (flushed) and after close."""
    import time

    from crrl_mj.telemetry import iter_messages, summarize

    env = make_env(encoder_file, steps=5)
    path = tmp_path / "metrics.mcap"
    try:
        cfg = default_train_cfg(stage="pretrain", num_steps_per_env=5, num_mini_batches=1)
        trainer = Trainer(env, cfg, None, seed=1, tensorboard=False, metrics_log=path)
        t0 = time.time_ns()
        trainer.learn(2)
        trainer.close()
    finally:
        env.close()
    records = [(t, m) for topic, t, m in iter_messages(path) if topic == "/train/metrics"]
    assert [m["iteration"] for _, m in records] == [1, 2]
    assert all(t >= t0 for t, _ in records)  # wall clock, not 0 ns
    for (_, m), stats in zip(records, trainer.history, strict=True):
        assert m["value_explained_variance"] == pytest.approx(stats["value_explained_variance"], nan_ok=True)
        assert m["loss/value"] == pytest.approx(stats["loss/value"])
    assert summarize(path).metadata["seed"] == "1"


def test_each_world_file_names_its_world(encoder_file, tmp_path):
    """Every world writes its own MCAP (same topics), so the world id is in the run metadata."""
    from crrl_mj.telemetry import read_metadata

    env = make_env(encoder_file, steps=3, worlds=2, telemetry_dir=tmp_path)
    try:
        env.step(torch.zeros(env.num_envs, 2))
    finally:
        env.close()
    paths = sorted(tmp_path.glob("*.mcap"))
    assert [p.name for p in paths] == ["world_0_straight.mcap", "world_1_straight.mcap"]
    assert [read_metadata(p)["world"] for p in paths] == ["0", "1"]
    assert [read_metadata(p)["seed"] for p in paths] == ["3", "4"]  # seed + world


@pytest.mark.slow
def test_single_thread_rollout_gives_the_same_training(encoder_file):
    """The rollout's 1-thread default (worlds encoding in their processes) changes no
    number: weights, rewards and losses after two iterations equal those of a rollout on
    torch's 2 threads."""
    before = torch.get_num_threads()
    try:
        results = []
        for rollout_threads in (1, None):
            env = DrivingVecEnv("straight", num_worlds=2, encoder=ObservationEncoder(str(encoder_file)), seed=3,
                                max_steps=50, rollout_steps=5, env_kwargs=dict(SMALL), vectorization="async",
                                encode_in_workers=True)
            torch.set_num_threads(2)
            try:
                assert env.encode_in_workers
                cfg = default_train_cfg(stage="pretrain", num_steps_per_env=5, num_mini_batches=1)
                trainer = Trainer(env, cfg, None, seed=7, tensorboard=False)
                trainer.rollout_threads = rollout_threads
                trainer.learn(2)
                assert torch.get_num_threads() == 2  # restored for the update and after
                hist = [{k: v for k, v in h.items() if not k.endswith("_s") and k != "env_steps_per_s"}
                        for h in trainer.history]
                results.append(({k: v.clone() for k, v in trainer.actor.state_dict().items()}, hist))
            finally:
                env.close()
        (w1, h1), (w2, h2) = results
        for a, b in zip(h1, h2, strict=True):
            assert a.keys() == b.keys()
            for k in a:
                assert a[k] == b[k] or (np.isnan(a[k]) and np.isnan(b[k])), (k, a[k], b[k])
        for k in w1:
            assert torch.equal(w1[k], w2[k]), k
    finally:
        torch.set_num_threads(before)


def _train_overlap(encoder_file, overlap: bool, **env_kw):
    """Two causal-stage iterations (executed-action PPO, heuristic recovery on V2)."""
    from crrl_mj.train.recovery import RecoveryConfig

    kw = dict(num_worlds=1, vectorization="sync")
    kw.update(env_kw)
    # a 2-step stall window: the cars start at rest, so the arbiter overrides within the rollout
    env_kwargs = dict(SMALL, terminate_on=(), reward="causal", recovery=("none", "heuristic"),
                      recovery_config=RecoveryConfig(stall_steps=2))
    env = DrivingVecEnv("straight", encoder=ObservationEncoder(str(encoder_file)), seed=3, max_steps=50,
                        rollout_steps=12, env_kwargs=env_kwargs, **kw)
    try:
        cfg = default_train_cfg(stage="causal", num_steps_per_env=12, num_mini_batches=1)
        trainer = Trainer(env, cfg, None, seed=7, tensorboard=False)
        trainer.overlap_rollout = overlap
        assert trainer._can_overlap() is overlap
        trainer.learn(2)
        hist = [{k: v for k, v in h.items() if not k.endswith("_s") and k != "env_steps_per_s"}
                for h in trainer.history]
        storage = {k: v.clone() for k, v in (("actions", trainer.alg.storage.actions),
                                             ("log_prob", trainer.alg.storage.actions_log_prob),
                                             ("values", trainer.alg.storage.values),
                                             ("rewards", trainer.alg.storage.rewards))}
        return {k: v.clone() for k, v in trainer.actor.state_dict().items()}, hist, storage, trainer.episodes
    finally:
        env.close()


def _assert_same_training(a, b):
    (w1, h1, s1, e1), (w2, h2, s2, e2) = a, b
    for x, y in zip(h1, h2, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            assert x[k] == y[k] or (np.isnan(x[k]) and np.isnan(y[k])), (k, x[k], y[k])
    for k in s1:
        assert torch.equal(s1[k], s2[k]), k
    for k in w1:
        assert torch.equal(w1[k], w2[k]), k
    assert len(e1) == len(e2) > 0
    for x, y in zip(e1, e2, strict=True):
        assert x.keys() == y.keys()
        for k in x:  # NaN: no value (e.g. no recovery ended)
            assert x[k] == y[k] or (isinstance(x[k], float) and np.isnan(x[k]) and np.isnan(y[k])), (k, x[k], y[k])


def test_overlapped_rollout_gives_the_same_training(encoder_file):
    """The default rollout sends the actions before it computes the critic's values and does
    the previous step's bookkeeping: the stored rollout, the losses and the weights
    equal the serial loop's bit for bit, recovery overrides (executed-action log-probs) included."""
    overlapped, serial = _train_overlap(encoder_file, True), _train_overlap(encoder_file, False)
    assert max(h["recovery_action_share"] for h in overlapped[1]) > 0.0  # the arbiter did override
    _assert_same_training(overlapped, serial)


@pytest.mark.slow
def test_overlapped_rollout_gives_the_same_training_with_worker_worlds(encoder_file):
    """As above with 2 async worlds encoding their own frames (the training default)."""
    runs = [_train_overlap(encoder_file, o, num_worlds=2, vectorization="async", encode_in_workers=True)
            for o in (True, False)]
    _assert_same_training(*runs)


def test_update_threads_flag(monkeypatch):
    """CRRL_UPDATE_THREADS: default 1 thread for the PPO update, 0 = torch's setting, bad values
    are refused with a line naming them."""
    from crrl_mj.train.trainer import update_threads_from_env

    monkeypatch.delenv("CRRL_UPDATE_THREADS", raising=False)
    assert update_threads_from_env() == 1
    monkeypatch.setenv("CRRL_UPDATE_THREADS", "0")
    assert update_threads_from_env() is None
    monkeypatch.setenv("CRRL_UPDATE_THREADS", "2")
    assert update_threads_from_env() == 2
    for bad in ("two", "-1"):
        monkeypatch.setenv("CRRL_UPDATE_THREADS", bad)
        with pytest.raises(ValueError, match=f"CRRL_UPDATE_THREADS must be an integer >= 0.*{bad!r}"):
            update_threads_from_env()
