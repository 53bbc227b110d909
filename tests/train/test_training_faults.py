"""Faults the training loop must survive (shared/RELIABILITY.md rows 11-13, 15, 18)."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from tensordict import TensorDict

from crrl_mj.train import trainer as trainer_mod
from crrl_mj.train.policy import ObservationEncoder
from crrl_mj.train.trainer import Trainer, atomic_torch_save, check_finite, default_train_cfg
from crrl_mj.train.vecenv import DrivingVecEnv


def _trainer(encoder_file, run_dir):
    env = DrivingVecEnv("straight", encoder=ObservationEncoder(str(encoder_file)), max_steps=5, rollout_steps=5,
                        env_kwargs={"num_npcs": 1, "num_pedestrians": 0}, vectorization="sync")
    return env, Trainer(env, default_train_cfg(stage="pretrain", num_steps_per_env=5, num_mini_batches=1), run_dir,
                        tensorboard=False)


@pytest.mark.parametrize("error", [RuntimeError("crash halfway"), OSError(errno.ENOSPC, "No space left on device")])
def test_failed_checkpoint_write_keeps_the_previous_one(error, tmp_path, monkeypatch):
    path = tmp_path / "ckpt" / "last.pt"
    atomic_torch_save({"value": 1}, path)

    def half_then_fail(obj, f, *a, **k):
        f.write(b"partial bytes")
        raise error

    monkeypatch.setattr(trainer_mod.torch, "save", half_then_fail)
    with pytest.raises(type(error)):
        atomic_torch_save({"value": 2}, path)
    monkeypatch.undo()
    assert torch.load(path)["value"] == 1
    assert sorted(p.name for p in path.parent.iterdir()) == ["last.pt"]  # no temp files left


def test_resume_from_missing_or_corrupt_checkpoint_names_the_path(encoder_file, tmp_path):
    env, trainer = _trainer(encoder_file, None)
    try:
        with pytest.raises(FileNotFoundError, match="nope.pt"):
            trainer.load(tmp_path / "nope.pt")
        bad = tmp_path / "truncated.pt"
        trainer.save_checkpoint(bad)
        bad.write_bytes(bad.read_bytes()[:1000])
        with pytest.raises(ValueError, match="truncated.pt.*corrupt or truncated"):
            trainer.load(bad)
        assert trainer.iteration == 0  # never a silent fresh start
    finally:
        env.close()


def test_non_finite_env_output_names_the_group():
    good = TensorDict({"policy": torch.zeros(2, 3)}, batch_size=[2])
    check_finite(good, torch.zeros(2))
    bad = TensorDict({"policy": torch.tensor([[0.0, float("inf"), 0.0], [0.0, 0.0, 0.0]])}, batch_size=[2])
    with pytest.raises(ValueError, match="'policy'"):
        check_finite(bad, torch.zeros(2))
    with pytest.raises(ValueError, match="rewards"):
        check_finite(good, torch.tensor([0.0, float("nan")]))


@pytest.mark.slow
@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_finishes_the_iteration_saves_and_closes_mcap(signum, code, encoder_file, tmp_path):
    from crrl_mj.telemetry import reader
    from crrl_mj.train.policy import build_actor

    # a driver checkpoint for V1/V2 (random weights are fine: this is about shutdown)
    env, trainer = _trainer(encoder_file, None)
    driver = trainer.save_checkpoint(tmp_path / "driver.pt")
    env.close()
    del build_actor
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "crrl_mj.train", "task=straight", "preset=smoke", "episodes=200", "worlds=2",
           "vectorization=async", f"out={out}", f"encoder={encoder_file}", f"pretrained={driver}", "progress=false"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run = out / "straight"
    deadline = time.time() + 300
    while not (run / "checkpoints" / "last.pt").is_file():  # training is under way
        assert proc.poll() is None, proc.stdout.read()[-3000:]
        assert time.time() < deadline, "training never started"
        time.sleep(0.5)
    os.kill(proc.pid, signum)
    output, _ = proc.communicate(timeout=300)
    assert proc.returncode == code, output[-3000:]
    assert "received: finishing the current iteration" in output
    ckpt = torch.load(run / "checkpoints" / "last.pt", weights_only=False)
    assert 1 <= ckpt["crrl_mj"]["iteration"] < 100
    assert not list((run / "checkpoints").glob("*.tmp"))
    for path in (run / "train_logs").rglob("*.mcap"):
        summary = reader.summarize(path)
        assert not summary.truncated  # finished with a footer: closed cleanly
    assert (run / "summary.md").is_file()
