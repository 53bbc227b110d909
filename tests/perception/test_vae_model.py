"""The VAE architecture: the paper's encoder shapes, decoder shapes, loss and sampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from crrl_mj.perception.vae import (
    FLAT_FEATURES,
    VAE,
    Encoder,
    VAEConfig,
    check_frames,
    frames_to_class_ids,
    frames_to_tensor,
    vae_loss,
)
from crrl_mj.semantics import NUM_CLASSES, PALETTE, decolorize


def test_encoder_is_the_papers_four_conv_stack():
    convs = [m for m in Encoder().conv if isinstance(m, nn.Conv2d)]
    assert [(c.in_channels, c.out_channels) for c in convs] == [
        (3, 32),
        (32, 64),
        (64, 128),
        (128, 256),
    ]
    for c in convs:
        assert c.kernel_size == (3, 3) and c.stride == (2, 2) and c.padding == (0, 0)
    norms = [m for m in Encoder().conv if isinstance(m, nn.BatchNorm2d)]
    assert len(norms) == 4


def test_encoder_flattens_80x160_to_9216_and_outputs_95d():
    encoder = Encoder().eval()
    x = torch.rand(3, 3, 80, 160)
    assert encoder.conv(x).shape == (3, 256, 4, 9)
    assert encoder.features(x).shape == (3, FLAT_FEATURES) == (3, 9216)
    assert encoder.fc[0].in_features == 9216 and encoder.fc[0].out_features == 1024
    mu, logvar = encoder(x)
    assert mu.shape == logvar.shape == (3, 95)


def test_latent_dim_is_configurable():
    mu, _ = Encoder(VAEConfig(latent_dim=16)).eval()(torch.rand(2, 3, 80, 160))
    assert mu.shape == (2, 16)


@pytest.mark.parametrize(("recon", "channels"), [("class", NUM_CLASSES), ("rgb", 3)])
def test_decoder_returns_full_resolution(recon, channels, frames):
    vae = VAE(VAEConfig(recon=recon))
    out = vae(frames_to_tensor(frames[:2], "cpu"))
    assert out.logits.shape == (2, channels, 80, 160)
    decoded = vae.reconstruct(frames[:3])
    assert decoded.shape == (3, 80, 160, 3) and decoded.dtype == np.uint8
    if recon == "class":  # class mode decodes to palette colours only
        assert set(map(tuple, decoded.reshape(-1, 3))) <= set(map(tuple, PALETTE))


def test_reparameterisation_samples_around_the_mean_reproducibly():
    vae = VAE().eval()
    x = torch.rand(2, 3, 80, 160)
    with torch.no_grad():
        mean_a = vae(x, sample=False).logits
        mean_b = vae(x, sample=False).logits
        s1 = vae(x, generator=torch.Generator().manual_seed(3)).logits
        s2 = vae(x, generator=torch.Generator().manual_seed(3)).logits
    assert torch.equal(mean_a, mean_b)
    assert torch.equal(s1, s2)
    assert not torch.equal(s1, mean_a)


def test_kl_is_zero_for_the_prior_and_loss_is_per_frame():
    vae = VAE()
    x = torch.rand(4, 3, 80, 160)
    ids = torch.randint(0, NUM_CLASSES, (4, 80, 160))
    with torch.no_grad():
        out = vae(x)
    prior = out._replace(mu=torch.zeros(4, 95), logvar=torch.zeros(4, 95))
    terms = vae_loss(prior, x, ids, beta=2.0)
    assert float(terms.kl) == pytest.approx(0.0, abs=1e-6)
    # per-frame sum over pixels: untrained logits are ~uniform, ~ln(13) nats per pixel
    assert float(terms.recon) == pytest.approx(80 * 160 * np.log(NUM_CLASSES), rel=0.5)
    with pytest.raises(ValueError, match="target_ids"):
        vae_loss(out, x, None, beta=1.0)


def test_class_ids_match_decolorize_including_off_palette_colours(frames):
    noisy = frames[:4].copy()
    noisy[:, ::7, ::5] = np.random.default_rng(0).integers(0, 256, noisy[:, ::7, ::5].shape)
    ids = frames_to_class_ids(noisy, chunk=1)
    assert ids.dtype == np.uint8
    np.testing.assert_array_equal(ids, decolorize(noisy))


def test_frames_are_validated():
    with pytest.raises(ValueError, match=r"frames\[None\]"):
        check_frames(np.zeros((80, 160, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        check_frames(np.zeros((1, 80, 160, 3), np.float32))
    with pytest.raises(ValueError, match="shape"):
        check_frames(np.zeros((1, 160, 80, 3), np.uint8))
