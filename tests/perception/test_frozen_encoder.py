"""The frozen encoder file: save/load round trip, determinism, and bad files."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from crrl_mj.perception.encoder import (
    EncoderFileError,
    FrozenEncoder,
    save_frozen_encoder,
)
from crrl_mj.perception.vae import VAE, VAEConfig, frames_to_tensor


@pytest.fixture(scope="module")
def trained_like_vae(frames) -> VAE:
    """A VAE whose BatchNorm statistics moved away from their init (like a trained one)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        vae = VAE()
    vae.train()
    with torch.no_grad():
        vae(frames_to_tensor(frames[:16], "cpu"))
    return vae.eval()


@pytest.fixture(scope="module")
def encoder_file(trained_like_vae, tmp_path_factory):
    path = tmp_path_factory.mktemp("enc") / "encoder.pt"
    return save_frozen_encoder(trained_like_vae.encoder, path, {"seed": 0, "command": "test"})


def test_round_trip_gives_identical_latents(encoder_file, trained_like_vae, frames):
    a = FrozenEncoder.load(encoder_file)
    b = FrozenEncoder.load(encoder_file)
    za, zb = a.encode(frames), b.encode(frames)
    assert za.shape == (len(frames), 95) and za.dtype == np.float32
    np.testing.assert_array_equal(za, zb)
    np.testing.assert_array_equal(za, a.encode(frames))  # deterministic, no sampling
    with torch.no_grad():
        original = trained_like_vae.encoder(frames_to_tensor(frames, "cpu")).mu.numpy()
    # float16 storage: close to the float32 model, not bit-identical
    np.testing.assert_allclose(za, original, rtol=0, atol=2e-2 * np.abs(original).max())
    assert a.metadata == {"seed": 0, "command": "test"}
    assert a.config == VAEConfig()


def test_batching_does_not_change_latents(encoder_file, frames):
    enc = FrozenEncoder.load(encoder_file)
    np.testing.assert_allclose(
        enc.encode(frames[:7], batch_size=2), enc.encode(frames[:7]), rtol=1e-5, atol=1e-5
    )
    assert enc.encode(frames[:0]).shape == (0, 95)


def test_file_is_small_float16(encoder_file):
    size_mb = os.path.getsize(encoder_file) / 1e6
    assert 15 < size_mb < 25
    state = torch.load(encoder_file, weights_only=True)["state_dict"]
    assert state["fc.0.weight"].dtype == torch.float16


def test_encode_leaves_torch_threads_and_grad_mode_alone(encoder_file, frames):
    enc = FrozenEncoder.load(encoder_file)
    torch.set_num_threads(1)
    enc.encode(frames[:2])
    assert torch.get_num_threads() == 1
    assert torch.is_grad_enabled()
    assert not enc.module.training


def test_encode_rejects_wrong_frames(encoder_file):
    enc = FrozenEncoder.load(encoder_file)
    with pytest.raises(ValueError, match="shape"):
        enc.encode(np.zeros((2, 80, 80, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        enc.encode(np.zeros((2, 80, 160, 3), np.float32))


def test_missing_file_names_the_path(tmp_path):
    path = tmp_path / "nope" / "encoder.pt"
    with pytest.raises(FileNotFoundError, match="nope"):
        FrozenEncoder.load(path)


@pytest.mark.parametrize(
    "damage", ["truncated", "garbage", "empty", "wrong_format", "wrong_shapes"]
)
def test_corrupt_file_is_a_clear_error(damage, encoder_file, tmp_path):
    path = tmp_path / "encoder.pt"
    data = encoder_file.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(b"definitely not a torch file" * 100)
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "wrong_format":
        torch.save({"model": torch.zeros(3)}, path)
    else:  # a file for another latent size, with the tensors of this one
        payload = torch.load(encoder_file, weights_only=True)
        payload["config"]["latent_dim"] = 7
        torch.save(payload, path)
    with pytest.raises(EncoderFileError, match=str(path)):
        FrozenEncoder.load(path)


def test_failed_save_keeps_the_old_file_and_leaves_no_temp(
    encoder_file, trained_like_vae, tmp_path, monkeypatch
):
    path = tmp_path / "encoder.pt"
    path.write_bytes(encoder_file.read_bytes())
    before = path.read_bytes()

    def exploding_save(obj, f, *args, **kwargs):
        f.write(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", exploding_save)
    with pytest.raises(OSError, match="No space"):
        save_frozen_encoder(trained_like_vae.encoder, path, {})
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["encoder.pt"]
