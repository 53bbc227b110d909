"""The encoder shipped in crrl_mj/artifacts: loads, meets the issue's target, encodes env frames."""

from __future__ import annotations

import errno
from pathlib import Path

import numpy as np
import pytest

import crrl_mj.envs as envs
from crrl_mj.perception import FrozenEncoder, shipped_encoder_path
from crrl_mj.perception import encoder as encoder_mod


@pytest.fixture(scope="module")
def shipped() -> FrozenEncoder:
    return FrozenEncoder.load(shipped_encoder_path())


@pytest.fixture(scope="module")
def env_frames() -> np.ndarray:
    """(4, 80, 160, 3): both egos' frames at reset and 20 steps later, tiny straight world."""
    env = envs.load("straight", seed=0, num_npcs=2, num_pedestrians=0)
    try:
        ts = env.reset()
        first = [ts.observation["v1/segmentation"], ts.observation["v2/segmentation"]]
        for _ in range(20):
            ts = env.step(np.array([[0.0, 0.8], [0.0, 0.8]]))
        later = [ts.observation["v1/segmentation"], ts.observation["v2/segmentation"]]
    finally:
        env.close()
    return np.stack(first + later)


def test_shipped_file_is_inside_the_package():
    path = shipped_encoder_path()
    assert path.is_file() and path.name == "encoder.pt"
    assert path.parent.name == "artifacts" and path.parent.parent.name == "crrl_mj"
    assert (path.parent / "PROVENANCE.md").is_file()


def test_shipped_encoder_encodes_a_real_env_frame(shipped, env_frames):
    z = shipped.encode(env_frames[:1])
    assert z.shape == (1, 95) and z.dtype == np.float32
    assert np.all(np.isfinite(z))
    # deterministic, and frames of different scenes give different latents
    np.testing.assert_array_equal(shipped.encode(env_frames[:1]), z)
    latents = shipped.encode(env_frames)
    assert np.all(np.isfinite(latents))
    assert np.linalg.norm(latents[0] - latents[1]) > 1e-3
    np.testing.assert_allclose(latents[:1], z, rtol=1e-5, atol=1e-5)  # batching is irrelevant


def test_shipped_encoder_records_its_training(shipped):
    meta = shipped.metadata
    # 0.929 held out (the bar: 0.92): 10 epochs of class-balanced cross-entropy whose
    # weights anneal to milder ones (the 4-epoch encoder before it: 0.899)
    assert meta["class_accuracy"] >= 0.92
    assert meta["train_config"]["split"] == "by group"  # held out by whole episodes
    assert meta["n_train"] + meta["n_val"] >= 10000
    assert "crrl_mj.perception.train_vae" in meta["command"]
    assert shipped.config.latent_dim == 95


def test_missing_shipped_encoder_says_how_to_regenerate(monkeypatch, tmp_path):
    fake_module_file = tmp_path / "perception" / "encoder.py"
    monkeypatch.setattr(encoder_mod, "__file__", str(fake_module_file))
    with pytest.raises(FileNotFoundError) as info:
        encoder_mod.shipped_encoder_path()
    assert info.value.errno == errno.ENOENT
    assert Path(info.value.filename) == tmp_path / "artifacts" / "encoder.pt"
    assert "crrl_mj.perception.collect" in str(info.value)
    assert "crrl_mj.perception.train_vae" in str(info.value)


# ------------------------------------------------------------ what the latent carries


@pytest.fixture(scope="module")
def probe_sample(tmp_path_factory):
    """242 rendered frames of two fixed worlds the encoder was not trained on (seeds 7000-7001)."""
    from crrl_mj.cli import run_cli
    from crrl_mj.perception.collect import main as collect_main

    out = tmp_path_factory.mktemp("probe") / "frames.npz"
    argv = [
        f"out={out}",
        "episodes=2",
        "steps=300",
        "every=5",
        "obstacle_every=0",
        "seed=7000",
        "scenarios=straight,tjunction",
        "pedestrians=10",
        "progress=false",
    ]
    assert run_cli(collect_main, argv) == 0
    with np.load(out) as d:
        return {k: d[k] for k in d.files}


def test_shipped_latent_tells_whether_a_car_or_person_is_close_ahead(shipped, probe_sample):
    """A linear probe on the 95-d latent predicts the simulator's 'obstacle < 15 m ahead' label.

    On this sample (57 % positive, 4 folds: noisy) the encoder of pair 0 (plain
    cross-entropy, frames without extra obstacles) scores 0.77, pair 1's encoder
    0.86, the current one (10 epochs, annealed weights) 0.80. On the benchmark's larger
    unseen-world set (``benchmarks/bench_probe.py``, 2,368 frames) they score 0.82, 0.86, 0.86.
    """
    from crrl_mj.perception.probe import probe_auc, probe_labels
    from crrl_mj.semantics import PALETTE

    d = probe_sample
    labels = probe_labels(d)
    assert 0.2 < labels.mean() < 0.8  # both labels well represented
    latents = shipped.encode(PALETTE[d["classes"]])
    groups = d["episode"] * 100 + d["step"] // 60  # 5 s chunks: near-duplicates stay together
    aucs = probe_auc(latents, labels, groups, k=4)
    assert np.mean(aucs) >= 0.79


def test_shipped_encoder_recorded_recall_of_the_small_classes(shipped):
    """The figures its training recorded meet the perception bars, held out and in unseen worlds.

    They come from the decoder retrained on the frozen encoder; the file
    names the encoder it froze, whose own joint run had static props at 0.289.
    """
    meta = shipped.metadata
    iou = meta["per_class_iou"]
    assert set(meta["per_class_recall"]) >= {"vehicle", "pedestrian", "road_line", "pole", "static"}
    bars = {"vehicle": 0.6, "pedestrian": 0.4, "road_line": 0.4, "pole": 0.3, "static": 0.3}
    for figures in (meta, meta["test"]):  # held-out episodes; worlds no run trained on
        assert figures["class_accuracy"] >= 0.92
        assert all(figures["per_class_recall"][k] >= bar for k, bar in bars.items())
    assert meta["test"]["n"] >= 1000
    assert meta["train_config"]["class_weighting"] == "sqrt_inverse"
    assert meta["train_config"]["weight_power_end"] == 0.4
    assert meta["train_config"]["decoder_only"] and "frozen_encoder=" in meta["command"]
    # the run that made the weights is named (its own decoder drew props at 0.289)
    assert "crrl_mj.perception.train_vae" in meta["frozen_encoder"]["command"]
    assert all(0.0 <= v <= 1.0 for v in iou.values())
