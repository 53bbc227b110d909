"""``python -m crrl_mj.train``: bad input is refused before anything is written, and a short
end-to-end run produces every artefact (checkpoint, MCAP with recovery events, causal model,
training-curve plot, summary)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from crrl_mj.train.__main__ import main


@pytest.mark.parametrize(
    "args, message",
    [
        (["task=highway"], "Available options in 'task'"),
        (["episodez=3"], "no such option"),
        (["lr=abc"], "could not be converted to Float"),
        (["episodes=-4"], "episodes=-4 must be >= 1"),
        (["selector=random"], "selector='random'"),
        (["stages=[fit,bogus]"], "valid stages"),
        (["preset=huge"], "Available options in 'preset'"),
        (["stages=[train]"], "'train' needs the causal model"),
        (["mini_batches=5000", "worlds=1", "max_steps=100"], "mini_batches=5000 must be <="),
        (["resume=/tmp"], "not a crrl_mj.train run folder"),
        (["+foo=3"], "foo=3: no such option"),
        (["+task.speed=3"], "task.speed=3: no such option"),
        (["seed=-1"], "seed=-1 must be >= 0"),
        (["npcs=1000", "task=straight"], "npcs=1000: the straight scene holds at most 59 NPC cars"),
        (["seed=99999999999"], "seed=99999999999 must be >= 0 and <= 2147483647"),
        (["encoder_precision=fp16"], "encoder_precision='fp16'; valid: auto, mixed, int8fc, fp32, bf16, int8"),
        (["update_threads=-2"], "update_threads=-2 must be >= 0"),
        (["worlds=3", "worlds_per_process=2"], "worlds_per_process=2 must be >= 1 and divide worlds=3"),
        (["worlds_per_process=0"], "worlds_per_process=0 must be >= 1"),
        (["worlds_per_process=2", "vectorization=sync"], "worlds_per_process=2 needs vectorization=async (got sync)"),
        (["reward_rules=generous"], "reward_rules='generous'; valid: default, paper_literal"),
        (["causal_coef=-0.5"], "causal_coef=-0.5 must be finite and >= 0"),
        (["causal_coef=nan"], "causal_coef=nan must be finite and >= 0"),
    ],
)
def test_bad_input_exits_1_and_writes_nothing(args, message, tmp_path, capsys):
    out = tmp_path / "runs"
    assert main([*args, f"out={out}"]) == 1
    err = capsys.readouterr().err
    assert message in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_help_lists_every_option(capsys):
    from dataclasses import fields

    from crrl_mj.train.config import TrainConfig

    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    for f in fields(TrainConfig):
        assert f"  {f.name} " in text or f.name == "task"
    assert "preset" in text and "tjunction" in text


@pytest.mark.parametrize("env, args, precision, threads", [
    ({}, [], "auto", 1),
    ({"CRRL_ENCODER_PRECISION": "auto"}, [], "auto", 1),
    ({"CRRL_ENCODER_PRECISION": "fp32", "CRRL_UPDATE_THREADS": "0"}, [], "fp32", 0),
    ({"CRRL_ENCODER_PRECISION": "fp32"}, ["encoder_precision=int8", "update_threads=2"], "int8", 2),
])
def test_the_encoder_path_and_update_threads_used_are_in_the_saved_config(env, args, precision, threads,
                                                                          monkeypatch):
    """The run's config names the encoder path and the update's thread count it ran with (an
    option beats the environment variable, which beats the default), and the run exports them
    to the environment its worker processes inherit."""
    import os

    from crrl_mj.train.__main__ import compose
    from crrl_mj.train.config import apply_runtime

    for key in ("CRRL_ENCODER_PRECISION", "CRRL_UPDATE_THREADS"):
        monkeypatch.delenv(key, raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    cfg = compose(["task=straight", *args])
    if precision == "auto":  # saved as what it resolved to on this CPU
        from crrl_mj.train.policy import auto_precision

        precision = auto_precision()
    assert (cfg.encoder_precision, cfg.update_threads) == (precision, threads)
    monkeypatch.setenv("CRRL_ENCODER_PRECISION", "bf16")
    apply_runtime(cfg)
    assert os.environ["CRRL_ENCODER_PRECISION"] == precision
    assert os.environ["CRRL_UPDATE_THREADS"] == str(threads)


def _still_driver(encoder_file, tmp_path):
    """A pretrained-driver checkpoint whose mean action is (0, 0): a car that never starts,
    so the stall trigger (51 slow steps) must fire inside a 60-step episode."""
    from crrl_mj.train.policy import ObservationEncoder
    from crrl_mj.train.trainer import Trainer, default_train_cfg
    from crrl_mj.train.vecenv import DrivingVecEnv

    env = DrivingVecEnv("straight", encoder=ObservationEncoder(str(encoder_file)), max_steps=5, rollout_steps=5,
                        env_kwargs={"num_npcs": 1, "num_pedestrians": 0}, vectorization="sync")
    try:
        trainer = Trainer(env, default_train_cfg(stage="pretrain", num_steps_per_env=5), None, tensorboard=False)
        with torch.no_grad():
            last = trainer.actor.mlp[-1]
            last.weight.zero_()
            last.bias.zero_()
        return trainer.save_checkpoint(tmp_path / "still_driver.pt")
    finally:
        env.close()


@pytest.mark.slow
def test_short_end_to_end_train(encoder_file, tmp_path):
    driver = _still_driver(encoder_file, tmp_path)
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "crrl_mj.train", "task=straight", "preset=smoke", f"out={out}",
           f"encoder={encoder_file}", f"pretrained={driver}", "action_std=0.01", "collect_noise=0.0",
           "progress=false", "tb_video_every=2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    run = out / "straight" / "seed_0"
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from crrl_mj.telemetry import reader

    board = EventAccumulator(str(run / "tensorboard"), size_guidance={"images": 0})
    board.Reload()
    assert [i.step for i in board.Images("policy/v2_chase_camera")] == [2]  # iteration 2 of 2
    assert "value_explained_variance" in str(board.Tags()["scalars"])
    metrics = [m for t, _, m in reader.iter_messages(run / "train_logs" / "metrics_session_0.mcap")
               if t == "/train/metrics"]
    assert [m["iteration"] for m in metrics] == [1, 2]
    assert str(run) in proc.stdout
    for name in ("config.json", "causal_model.npz", "checkpoints/last.pt", "training_curve.png", "summary.md",
                 "episodes.json"):
        assert (run / name).is_file(), name
    files = sorted((run / "train_logs").rglob("*.mcap"))
    assert files
    events = [r for f in files for r in reader.recovery_events(f).to_dict("records")]
    starts = [e for e in events if e["event"] == "start" and e["vehicle"] == "v2"]
    assert starts and all(e["trigger"] == "stalled" for e in starts)
    assert any(e["event"] == "action" and e["risks"] for e in events)  # risk-ranked: scored candidates
    episodes = json.loads((run / "episodes.json").read_text())
    assert len(episodes) == 2 and all(e["recoveries_v2"] >= 1 for e in episodes)
    # the checkpoint resumes: a second invocation with resume= continues to more episodes
    # resume reuses the run's own config: only the keys given here change
    resume = [sys.executable, "-m", "crrl_mj.train", f"resume={run}", "episodes=3", "stages=[train]", "progress=false"]
    assert main([f"resume={run}", "worlds=3"]) == 1  # fixed on resume: refused
    proc = subprocess.run(resume, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert len(json.loads((run / "episodes.json").read_text())) == 3
    assert (run / "config.resume_1.json").is_file()



def _run_folder(tmp_path, encoder_file):
    """A run folder whose training stage had started: config.json, history.json and
    checkpoints/model_2.pt (a real, resumable checkpoint)."""
    from dataclasses import asdict

    from crrl_mj.train.config import TrainConfig
    from crrl_mj.train.policy import ObservationEncoder
    from crrl_mj.train.trainer import Trainer, default_train_cfg
    from crrl_mj.train.vecenv import DrivingVecEnv

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": asdict(TrainConfig())}, default=list))
    (run / "history.json").write_text("[1, 2]")
    env = DrivingVecEnv("straight", encoder=ObservationEncoder(str(encoder_file)), max_steps=5, rollout_steps=5,
                        env_kwargs={"num_npcs": 1, "num_pedestrians": 0}, vectorization="sync")
    try:
        trainer = Trainer(env, default_train_cfg(stage="pretrain", num_steps_per_env=5), None, tensorboard=False)
        trainer.save_checkpoint(run / "checkpoints" / "model_2.pt")
    finally:
        env.close()
    return run


@pytest.mark.parametrize("last", ["missing", "truncated", "exported driver"])
def test_resume_without_a_readable_last_pt_exits_1_naming_the_last_good_model(last, encoder_file, tmp_path, capsys):
    from crrl_mj.train.pretrain import export_driver

    run = _run_folder(tmp_path, encoder_file)
    good = run / "checkpoints" / "model_2.pt"
    target = run / "checkpoints" / "last.pt"
    if last == "truncated":
        target.write_bytes(good.read_bytes()[:700])
    elif last == "exported driver":
        export_driver(good, target)
    before = sorted(p.name for p in run.rglob("*"))
    assert main([f"resume={run}"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(target) in err[0] and str(good) in err[0], err
    assert sorted(p.name for p in run.rglob("*")) == before  # nothing written, history kept
    assert (run / "history.json").read_text() == "[1, 2]"
