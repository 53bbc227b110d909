"""The critic can fit causal-training returns: no +-0.2 value clipping, reward scaling, GAE
lambda per preset (Monte Carlo in ``preset=paper``), explained variance logged."""

from __future__ import annotations

import pytest
import torch

from crrl_mj.train.__main__ import compose
from crrl_mj.train.trainer import default_train_cfg, value_explained_variance


def test_explained_variance_of_perfect_constant_and_noisy_critics() -> None:
    returns = torch.linspace(-50.0, 150.0, 1000).reshape(500, 2, 1)
    assert value_explained_variance(returns, returns) == pytest.approx(1.0)
    assert value_explained_variance(torch.full_like(returns, 40.0), returns) == pytest.approx(0.0)
    # a critic off by a constant still explains all the variance
    assert value_explained_variance(returns - 30.0, returns) == pytest.approx(1.0)
    assert value_explained_variance(-returns, returns) < -1.0
    assert value_explained_variance(torch.zeros(4, 1), torch.ones(4, 1)) != value_explained_variance(
        torch.zeros(4, 1), torch.ones(4, 1))  # NaN for constant returns


def test_causal_training_has_no_value_clipping_and_takes_lambda() -> None:
    causal = default_train_cfg(stage="causal")["algorithm"]
    assert causal["use_clipped_value_loss"] is False and causal["lam"] == 0.95
    assert default_train_cfg(stage="causal", lam=1.0)["algorithm"]["lam"] == 1.0
    assert default_train_cfg(stage="causal", clipped_value_loss=True)["algorithm"]["use_clipped_value_loss"]
    assert default_train_cfg(stage="pretrain")["algorithm"]["use_clipped_value_loss"] is True


def test_presets_pick_monte_carlo_returns_for_the_paper() -> None:
    default, paper = compose([]), compose(["preset=paper"])
    assert default.gae_lambda == 0.95 and paper.gae_lambda == 1.0
    assert default.reward_scale == paper.reward_scale == 0.1 and not default.value_clip
    with pytest.raises(ValueError, match="gae_lambda=1.5"):
        compose(["gae_lambda=1.5"])
    with pytest.raises(ValueError, match="reward_scale=0.0"):
        compose(["reward_scale=0"])
