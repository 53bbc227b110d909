"""Pretraining: the behaviour-cloning warm start fits the expert, the CLI refuses bad input,
and a tiny run writes a driver that DrivingPolicy loads."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from crrl_mj.train.policy import DrivingPolicy, build_actor
from crrl_mj.train.pretrain import behaviour_clone, main
from crrl_mj.train.trainer import default_train_cfg


def test_behaviour_cloning_fits_a_learnable_expert():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(2000, 100)).astype(np.float32) * 3.0 + 1.0
    w = rng.normal(size=(100, 2)).astype(np.float32) / 10
    target = np.tanh(obs @ w).astype(np.float32)
    cfg = default_train_cfg(stage="pretrain")
    actor, critic = build_actor(cfg), build_actor(cfg)
    out = behaviour_clone(actor, critic, {"obs": obs, "target": target, "episode": np.arange(2000) // 20},
                          epochs=15, lr=1e-3, seed=0)
    hist = out["history"]
    assert hist[-1]["val_mse"] < 0.2 * hist[0]["val_mse"]
    # normalisers carry the data's statistics (so PPO starts from the same inputs)
    assert torch.allclose(actor.obs_normalizer.mean, torch.from_numpy(obs.mean(0)), atol=0.3)


def test_l1_loss_clones_the_usual_action_where_mse_clones_a_half_brake():
    """bc_loss=l1: where the inputs do not tell whether the expert brakes (here: 30 % of
    random labels brake at -1, 70 % cruise at 20/24), the MSE fit predicts the mean, a
    throttle that slows the car everywhere; the L1 fit predicts the cruise throttle."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(3000, 100)).astype(np.float32)
    throttle = np.where(rng.random(3000) < 0.3, -1.0, 20.0 / 24.0).astype(np.float32)
    target = np.stack([np.zeros(3000, np.float32), throttle], axis=1)
    data = {"obs": obs, "target": target, "episode": np.arange(3000) // 30}
    cfg = default_train_cfg(stage="pretrain")
    preds = {}
    for loss in ("mse", "l1"):
        torch.manual_seed(0)
        actor, critic = build_actor(cfg), build_actor(cfg)
        hist = behaviour_clone(actor, critic, data, epochs=4, lr=1e-3, seed=0, loss=loss)["history"]
        assert f"train_{loss}" in hist[-1] and "val_throttle_mae" in hist[-1]
        with torch.no_grad():
            preds[loss] = float(actor.mlp(actor.obs_normalizer(torch.from_numpy(obs[::10])))[:, 1].median())
    assert abs(preds["mse"] - throttle.mean()) < 0.2
    assert abs(preds["l1"] - 20.0 / 24.0) < 0.1
    with pytest.raises(ValueError, match="loss='huber'"):
        behaviour_clone(actor, critic, data, epochs=1, lr=1e-3, seed=0, loss="huber")


def test_cli_rejects_bad_values(tmp_path, capsys):
    from crrl_mj.cli import run_cli

    for args, msg in ((["iterations=-1"], "iterations=-1"), (["scenarios=straight,moon"], "'moon'"),
                      (["frames=/nope.npz"], "no such file"), (["lr=fast"], "expected float"),
                      (["bc_loss=huber"], "bc_loss='huber'; valid: mse, l1")):
        assert run_cli(main, [*args, f"out={tmp_path / 'o'}"]) == 1
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_tiny_pretraining_run_writes_a_loadable_driver(encoder_file, tmp_path):
    from crrl_mj.cli import run_cli

    rng = np.random.default_rng(0)
    n = 40
    frames = tmp_path / "frames.npz"
    np.savez(frames, classes=rng.integers(0, 5, (n, 80, 160)).astype(np.uint8),
             nav=rng.normal(size=(n, 5)).astype(np.float32), expert_action=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
             episode=np.arange(n) // 4)
    out = tmp_path / "pre"
    code = run_cli(main, [f"out={out}", f"encoder={encoder_file}", f"frames={frames}", "bc_epochs=2", "iterations=2",
                          "steps_per_iteration=10", "scenarios=straight", "npcs=1", "pedestrians=0",
                          "vectorization=sync", "critic_warmup=1"])
    assert code == 0
    assert json.loads((out / "bc.json").read_text())["history"]
    # the encoder's inference path is recorded as resolved on this CPU, never "auto"
    from crrl_mj.train.policy import resolve_precision

    options = json.loads((out / "config.json").read_text())["encoder_options"]
    assert options["precision"] == resolve_precision() != "auto"
    hist = json.loads((out / "history.json").read_text())
    assert [round(h["action_std"], 6) for h in hist] == [0.2, 0.05]
    policy = DrivingPolicy.load(out / "driver.pt")
    assert "optimizer_state_dict" not in torch.load(out / "driver.pt", weights_only=False)
    act = policy.act(np.zeros((2, 80, 160, 3), np.uint8), np.zeros((2, 5), np.float32))
    assert act.shape == (2, 2)


def test_pretrain_refuses_an_unreadable_or_exported_resume_file_before_writing(tmp_path):
    import subprocess
    import sys

    from crrl_mj.train import artifacts

    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"junk")
    frames = tmp_path / "frames.npz"
    frames.write_bytes(b"")
    for resume in (junk, artifacts.shipped_driver_path()):
        out = tmp_path / "out"
        r = subprocess.run([sys.executable, "-m", "crrl_mj.train.pretrain", f"frames={frames}",
                            f"resume={resume}", f"out={out}"], capture_output=True, text=True)
        assert r.returncode == 1, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "resume=" in r.stderr
        assert not out.exists()


def _random_frames(path, n: int, *, seed: int):
    """A frames file of ``n`` random segmentation frames, 4 per episode, with yield_action labels."""
    rng = np.random.default_rng(seed)
    np.savez(path, classes=rng.integers(0, 5, (n, 80, 160)).astype(np.uint8),
             nav=rng.normal(size=(n, 5)).astype(np.float32),
             yield_action=rng.uniform(-1, 1, (n, 2)).astype(np.float32), episode=np.arange(n) // 4)
    return path


def test_dagger_labels_the_learners_own_states_with_the_expert(encoder_file, tmp_path):
    """A DAgger round drives the clone, labels the states it visits with the scripted expert
    (yield_action: the follower's steer, throttle never above it) and refits on the aggregate."""
    from crrl_mj.cli import run_cli
    from crrl_mj.envs.drivers import KMH_PER_THROTTLE
    from crrl_mj.train.pretrain import dagger_rollouts

    frames = _random_frames(tmp_path / "frames.npz", 40, seed=0)
    out = tmp_path / "dag"
    code = run_cli(main, [f"out={out}", f"encoder={encoder_file}", f"frames={frames}", "bc_epochs=2",
                          "iterations=0", "scenarios=straight", "npcs=1", "pedestrians=1", "dagger_rounds=1",
                          "dagger_episodes=1", "dagger_steps=6", "dagger_every=2", "dagger_epochs=2",
                          "dagger_workers=1", "vectorization=sync"])
    assert code == 0
    bc = json.loads((out / "bc.json").read_text())
    (round1,) = bc["dagger"]
    assert round1["labels"] == 6 and round1["aggregate"] == 40 + 6  # 3 labelled steps x 2 egos
    assert round1["per_episode"][0]["world"] == 8000
    # each round's actor is kept (round 0: the clone), the last one is the run's driver
    last = DrivingPolicy.load(out / "dagger" / "driver_round1.pt").actor.state_dict()
    final = DrivingPolicy.load(out / "driver.pt").actor.state_dict()
    assert all(torch.equal(last[k], final[k]) for k in final)
    assert (out / "dagger" / "driver_round0.pt").is_file()
    assert DrivingPolicy.load(out / "driver.pt").act(np.zeros((2, 80, 160, 3), np.uint8),
                                                     np.zeros((2, 5), np.float32)).shape == (2, 2)
    # the labels are the expert's: a steer in [-1, 1], throttle at most the follower's 20 km/h
    cfg = default_train_cfg(stage="pretrain")
    part = dagger_rollouts(build_actor(cfg).state_dict(), cfg, str(encoder_file), [("straight", 8000)], steps=4,
                           every=1, target="yield_action", npcs=1, pedestrians=1)
    assert part["obs"].shape == (8, 100) and part["target"].shape == (8, 2)
    assert np.all(np.abs(part["target"][:, 0]) <= 1.0)
    assert np.all(part["target"][:, 1] <= 20.0 / KMH_PER_THROTTLE + 1e-6) and np.all(part["target"][:, 1] >= 0)


def test_dagger_needs_the_clone(tmp_path, capsys):
    from crrl_mj.cli import run_cli

    assert run_cli(main, ["dagger_rounds=2", f"out={tmp_path / 'o'}"]) == 1
    assert "dagger_rounds=2 needs the behaviour-cloning warm start" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_dagger_with_safe_action_labels_with_the_privileged_expert(encoder_file, tmp_path):
    """bc_target=safe_action: the frames file must carry safe_action (collect expert=safe), and
    DAgger labels the learner's states with SafeExpert's action (it may brake: throttle < 0)."""
    from crrl_mj.cli import run_cli
    from crrl_mj.train.pretrain import dagger_rollouts, load_bc_dataset

    frames = _random_frames(tmp_path / "frames.npz", 12, seed=1)
    with pytest.raises(ValueError, match="safe_action"):
        load_bc_dataset(frames, lambda seg, nav: torch.zeros(len(seg), 100), "safe_action")
    assert run_cli(main, [f"out={tmp_path / 'bad'}", "bc_target=safest"]) == 1
    cfg = default_train_cfg(stage="pretrain")
    part = dagger_rollouts(build_actor(cfg).state_dict(), cfg, str(encoder_file), [("straight", 8000)], steps=4,
                           every=1, target="safe_action", npcs=1, pedestrians=1)
    assert part["obs"].shape == (8, 100) and part["target"].shape == (8, 2)
    assert np.all(np.abs(part["target"]) <= 1.0)
    # at the start both egos stand and the road is empty: the expert sets off at its 20 km/h
    assert np.allclose(part["target"][:2, 1], 20.0 / 24.0)
