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
    run = out / "straight" / "seed_0"
    for _ in range(600):  # poll (at most ~5 min) until training is under way
        if (run / "checkpoints" / "last.pt").is_file():
            break
        assert proc.poll() is None, proc.stdout.read()[-3000:]
        time.sleep(0.5)
    else:
        proc.kill()
        pytest.fail("training never wrote its first checkpoint")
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


# ------------------------------------------------------------------------- safe checkpoint loading
class _Payload:
    """Unpickling this creates ``marker``: what a crafted checkpoint would do."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _crafted(path, marker):
    torch.save({"actor_state_dict": {}, "crrl_mj": {"train_cfg": {}}, "x": _Payload(marker)}, path)
    return path


def test_crafted_checkpoint_is_refused_and_its_payload_never_runs(encoder_file, tmp_path):
    from crrl_mj.train.convert_checkpoint import main as convert_main
    from crrl_mj.train.policy import DrivingPolicy, load_checkpoint

    marker = tmp_path / "marker"
    evil = _crafted(tmp_path / "evil.pt", marker)
    for load in (load_checkpoint, DrivingPolicy.load):
        with pytest.raises(ValueError, match="refused.*convert_checkpoint") as info:
            load(evil)
        assert "\n" not in str(info.value) and str(evil) in str(info.value)
    env, trainer = _trainer(encoder_file, None)
    try:
        for resume in (True, False):
            with pytest.raises(ValueError, match="refused"):
                trainer.load(evil, resume=resume)
    finally:
        env.close()
    assert convert_main([str(evil), str(tmp_path / "new.pt")]) == 1  # no --trust: not unpickled
    assert not marker.exists()
    assert not (tmp_path / "new.pt").exists()


def test_trainer_checkpoints_load_with_weights_only_and_restore_every_rng(encoder_file, tmp_path):
    import random

    import numpy as np

    env, trainer = _trainer(encoder_file, None)
    try:
        path = trainer.save_checkpoint(tmp_path / "ckpt.pt")
        payload = torch.load(path, weights_only=True)  # raises if anything but tensors/plain data
        assert payload["crrl_mj"]["iteration"] == 0
        expected = (np.random.rand(3).tolist(), random.random(), torch.rand(2).tolist())
        np.random.seed(123), random.seed(123), torch.manual_seed(123)
        trainer.load(path)
        assert (np.random.rand(3).tolist(), random.random(), torch.rand(2).tolist()) == expected
    finally:
        env.close()


def test_shipped_artefacts_load_with_weights_only():
    from crrl_mj.train import artifacts
    from crrl_mj.train.policy import load_checkpoint

    for path in (artifacts.shipped_driver_path(), artifacts.shipped_encoder_path()):
        assert isinstance(torch.load(path, map_location="cpu", weights_only=True), dict)
    load_checkpoint(artifacts.shipped_driver_path())


def test_old_format_checkpoint_names_the_converter_which_makes_it_loadable(encoder_file, tmp_path, monkeypatch):
    import random

    import numpy as np

    from crrl_mj.train.convert_checkpoint import main as convert_main
    from crrl_mj.train.policy import load_checkpoint

    env, trainer = _trainer(encoder_file, None)
    try:
        # the layout written before weights_only loading: numpy's tuple with a uint32 array
        monkeypatch.setattr(trainer_mod, "_rng_state", lambda: {
            "torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()})
        old = trainer.save_checkpoint(tmp_path / "old.pt")
        monkeypatch.undo()
        with pytest.raises(ValueError, match=r"convert_checkpoint .*old\.pt NEW\.pt --trust"):
            load_checkpoint(old)
        assert convert_main([str(old), str(old), "--trust"]) == 1  # never over its own input
        new = tmp_path / "new.pt"
        assert convert_main([str(old), str(new), "--trust"]) == 0
        assert convert_main([str(old), str(new), "--trust"]) == 1  # never over an existing file
        marker = tmp_path / "ran"

        class Payload:  # would create the marker if unpickled
            def __reduce__(self):
                return (open, (str(marker), "w"))

        evil = tmp_path / "evil.pt"
        torch.save({"crrl_mj": {"x": Payload()}}, evil)
        assert convert_main([str(evil), str(tmp_path / "evil_new.pt"), "--trust"]) == 1  # refused, unread
        assert not marker.exists() and not (tmp_path / "evil_new.pt").exists()
        expected = np.random.rand(2).tolist()
        trainer.load(new)
        assert np.random.rand(2).tolist() == expected  # the converted RNG state is the saved one
    finally:
        env.close()


def test_exported_driver_is_not_resumable(encoder_file, tmp_path):
    from crrl_mj.train.pretrain import export_driver

    env, trainer = _trainer(encoder_file, None)
    try:
        full = trainer.save_checkpoint(tmp_path / "full.pt")
        driver = export_driver(full, tmp_path / "driver.pt")
        with pytest.raises(ValueError, match="exported driver.*cannot resume") as info:
            trainer.load(driver)
        assert "\n" not in str(info.value)
        trainer.load(driver, resume=False)  # as pretrained weights it is fine
    finally:
        env.close()


@pytest.mark.parametrize("error", [OSError(errno.ENOSPC, "No space left on device"),
                                   RuntimeError("[enforce fail at inline_container.cc:664] . unexpected pos 704 vs 598")])
def test_full_disk_while_checkpointing_names_the_path(error, tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    path = tmp_path / "ckpt" / "last.pt"
    atomic_torch_save({"value": 1}, path)

    def fail(obj, f, *a, **k):
        f.write(b"partial")
        raise error

    monkeypatch.setattr(trainer_mod.torch, "save", fail)
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10, 10, 0))
    with pytest.raises(OSError, match="cannot write .*last.pt.*previous file is intact") as info:
        atomic_torch_save({"value": 2}, path)
    assert info.value.errno == errno.ENOSPC and "\n" not in str(info.value)
    monkeypatch.undo()
    assert torch.load(path)["value"] == 1
    assert sorted(p.name for p in path.parent.iterdir()) == ["last.pt"]


@pytest.mark.parametrize("module", ["crrl_mj.train", "crrl_mj.eval"])
def test_crafted_pretrained_is_refused_by_the_clis_before_anything_is_written(module, tmp_path):
    marker = tmp_path / "marker"
    evil = _crafted(tmp_path / "evil.pt", marker)
    out = tmp_path / "out"
    args = ["task=straight"] if module == "crrl_mj.train" else ["conditions=[A]", "scenarios=[straight]"]
    proc = subprocess.run([sys.executable, "-m", module, *args, f"pretrained={evil}", f"out={out}"],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 1, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "refused" in lines[0] and "convert_checkpoint" in lines[0], proc.stderr[-2000:]
    assert not marker.exists() and not out.exists()
