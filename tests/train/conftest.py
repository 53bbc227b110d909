"""Shared fixtures for the training tests: a small random-weight frozen encoder file."""

from __future__ import annotations

import pytest
import torch

from crrl_mj.perception import Encoder, VAEConfig, save_frozen_encoder


@pytest.fixture(scope="session")
def encoder_file(tmp_path_factory):
    """A frozen encoder with random (seeded) weights: the tests check plumbing, not vision."""
    torch.manual_seed(0)
    enc = Encoder(VAEConfig())
    # running stats of a never-trained BatchNorm are (0, 1): fine for a deterministic encoder
    path = tmp_path_factory.mktemp("encoder") / "encoder.pt"
    save_frozen_encoder(enc, path, {"note": "random weights for tests"})
    return path
