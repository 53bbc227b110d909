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


def test_ppo_learns_from_scaled_rewards_and_logs_env_units(encoder_file) -> None:
    from crrl_mj.train.policy import ObservationEncoder
    from crrl_mj.train.trainer import Trainer
    from crrl_mj.train.vecenv import DrivingVecEnv

    def run(scale: float):
        env = DrivingVecEnv("straight", learners=("v2",), encoder=ObservationEncoder(str(encoder_file)),
                            seed=3, max_steps=8, rollout_steps=8, vectorization="sync",
                            env_kwargs={"num_npcs": 0, "num_pedestrians": 0, "reward": "causal",
                                        "terminate_on": ()})
        try:
            trainer = Trainer(env, default_train_cfg(stage="causal", num_steps_per_env=8, num_mini_batches=1),
                              None, seed=0, tensorboard=False, reward_scale=scale)
            stats = trainer.iterate()
            return stats, trainer.alg.storage.rewards.clone()
        finally:
            env.close()

    plain, rewards = run(1.0)
    scaled, scaled_rewards = run(0.1)
    # same seeded rollout, scaled for PPO (the last step also carries rsl-rl's time-out
    # bootstrap gamma * V(s), which differs between the two critics' updates)
    assert torch.allclose(scaled_rewards[:-1], 0.1 * rewards[:-1])
    assert scaled["mean_step_reward"] == pytest.approx(plain["mean_step_reward"])  # logs: env units
    assert "value_explained_variance" in scaled
    with pytest.raises(ValueError, match="reward_scale"):
        run(0.0)
