"""Shared fixtures for the perception tests: few threads, tiny synthetic data sets."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crrl_mj.perception.synthetic import synthetic_frames


@pytest.fixture(autouse=True)
def _two_torch_threads():
    """The test machine has 2 shared cores; also makes results comparable between runs."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def frames() -> np.ndarray:
    """48 synthetic CityScapes-coloured road scenes, (48, 80, 160, 3) uint8."""
    return synthetic_frames(48, seed=7)
