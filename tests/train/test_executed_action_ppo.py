"""ExecutedActionPPO stores executed actions with consistent log-probs (rsl-rl 5.5.1)."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from rsl_rl.env import VecEnv
from rsl_rl.runners import OnPolicyRunner
from tensordict import TensorDict

from crrl_mj.train.ppo import EXECUTED_ACTIONS_KEY, EXECUTED_MASK_KEY, ExecutedActionPPO

torch.set_num_threads(1)

NUM_ENVS, OBS_DIM, NUM_ACTIONS, STEPS = 4, 6, 2, 8
OVERRIDE = torch.tensor([0.3, -0.3])  # a rule-based reverse action, like the recovery module's


class DummyVecEnv(VecEnv):
    """Tiny VecEnv: random-walk observations; envs 0 and 1 execute ``OVERRIDE`` instead.

    ``mode`` selects how executed actions are reported: "full" (all rows), "masked" (rows plus
    ``executed_mask``), or "none" (no extras key: plain PPO).
    """

    def __init__(self, mode: str = "full") -> None:
        self.num_envs, self.num_actions = NUM_ENVS, NUM_ACTIONS
        self.max_episode_length = 20
        self.episode_length_buf = torch.zeros(NUM_ENVS, dtype=torch.long)
        self.device = "cpu"
        self.cfg = {"name": "dummy"}
        self.mode = mode
        self.generator = torch.Generator().manual_seed(0)
        self.state = torch.zeros(NUM_ENVS, OBS_DIM)
        self.overridden = torch.tensor([True, True, False, False])
        self.received: list[torch.Tensor] = []
        self.executed: list[torch.Tensor] = []

    def get_observations(self) -> TensorDict:
        return TensorDict({"policy": self.state.clone()}, batch_size=[NUM_ENVS])

    def step(self, actions: torch.Tensor):
        received = actions.clone()
        executed = received.clone()
        executed[self.overridden] = OVERRIDE
        self.received.append(received)
        self.executed.append(executed)
        self.state = self.state + 0.1 * torch.randn(NUM_ENVS, OBS_DIM, generator=self.generator)
        self.episode_length_buf += 1
        dones = self.episode_length_buf >= self.max_episode_length
        self.episode_length_buf[dones] = 0
        rewards = -executed.pow(2).sum(dim=-1)
        extras: dict = {"time_outs": dones.clone(), "log": {}}
        if self.mode == "full":
            extras[EXECUTED_ACTIONS_KEY] = executed
        elif self.mode == "masked":
            garbage = torch.full_like(executed, 0.9)  # must be ignored where the mask is False
            extras[EXECUTED_ACTIONS_KEY] = torch.where(self.overridden[:, None], executed, garbage)
            extras[EXECUTED_MASK_KEY] = self.overridden
        return self.get_observations(), rewards, dones.long(), extras


def train_cfg(class_name: str = "crrl_mj.train.ppo:ExecutedActionPPO") -> dict:
    """rsl-rl 5.x layout with the paper's PPO numbers, shrunk to a tiny net."""
    model = {"class_name": "MLPModel", "hidden_dims": [16, 16], "activation": "tanh"}
    return {
        "algorithm": {
            "class_name": class_name,
            "learning_rate": 1e-4,
            "schedule": "fixed",
            "gamma": 0.99,
            "lam": 0.95,
            "clip_param": 0.2,
            "entropy_coef": 0.01,
            "value_loss_coef": 0.5,
            "num_learning_epochs": 7,
            "num_mini_batches": 2,
            "max_grad_norm": 1.0,
        },
        "actor": {
            **model,
            "distribution_cfg": {
                "class_name": "GaussianDistribution",
                "init_std": 0.6,
                "learn_std": False,
            },
        },
        "critic": copy.deepcopy(model),
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "num_steps_per_env": STEPS,
        "save_interval": 1,
        "logger": "tensorboard",
    }


def rollout(mode: str, class_name: str = "crrl_mj.train.ppo:ExecutedActionPPO"):
    """Fill one rollout buffer by hand, exactly as OnPolicyRunner.learn does."""
    torch.manual_seed(0)
    env = DummyVecEnv(mode)
    runner = OnPolicyRunner(env, train_cfg(class_name), log_dir=None)
    alg = runner.alg
    obs = env.get_observations()
    with torch.inference_mode():
        for _ in range(STEPS):
            actions = alg.act(obs)
            obs, rewards, dones, extras = env.step(actions)
            alg.process_env_step(obs, rewards, dones, extras)
    return env, alg


def stored_log_prob_reference(alg, actions: torch.Tensor, step: int) -> torch.Tensor:
    """log N(actions; mean, std) from the distribution parameters stored at that step."""
    mean, std = (p[step] for p in alg.storage.distribution_params)
    return torch.distributions.Normal(mean, std).log_prob(actions).sum(dim=-1)


def test_config_string_resolves_to_the_subclass() -> None:
    _, alg = rollout("none")
    assert type(alg) is ExecutedActionPPO


@pytest.mark.parametrize("mode", ["full", "masked"])
def test_buffer_stores_executed_actions_with_matching_log_prob(mode: str) -> None:
    env, alg = rollout(mode)
    storage = alg.storage
    for step in range(STEPS):
        executed = env.executed[step]
        torch.testing.assert_close(storage.actions[step], executed)
        # overridden rows hold the recovery action, the others PPO's own sample
        assert torch.all(storage.actions[step, :2] == OVERRIDE)
        torch.testing.assert_close(storage.actions[step, 2:], env.received[step][2:])
        torch.testing.assert_close(
            storage.actions_log_prob[step, :, 0], stored_log_prob_reference(alg, executed, step)
        )
    assert alg.overridden_fraction == pytest.approx(0.5)


def test_without_executed_actions_it_is_plain_ppo() -> None:
    env, alg = rollout("none")
    _, reference = rollout("none", class_name="PPO")
    assert type(reference).__name__ == "PPO"
    for step in range(STEPS):
        torch.testing.assert_close(alg.storage.actions[step], env.received[step])
    torch.testing.assert_close(alg.storage.actions, reference.storage.actions)
    torch.testing.assert_close(alg.storage.actions_log_prob, reference.storage.actions_log_prob)
    assert alg.overridden_fraction == 0.0


def test_log_prob_uses_the_rollout_distribution_even_if_the_actor_ran_again() -> None:
    torch.manual_seed(0)
    env = DummyVecEnv("full")
    alg = OnPolicyRunner(env, train_cfg(), log_dir=None).alg
    obs = env.get_observations()
    with torch.inference_mode():
        actions = alg.act(obs)
        next_obs, rewards, dones, extras = env.step(actions)
        alg.actor(next_obs + 5.0, stochastic_output=True)  # e.g. an adapter reusing the actor
        alg.process_env_step(next_obs, rewards, dones, extras)
    torch.testing.assert_close(
        alg.storage.actions_log_prob[0, :, 0],
        stored_log_prob_reference(alg, env.executed[0], 0),
    )


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (torch.zeros(NUM_ENVS, 3), "shape"),
        (torch.full((NUM_ENVS, NUM_ACTIONS), float("nan")), "NaN"),
    ],
)
def test_malformed_executed_actions_fail_loudly(bad: torch.Tensor, message: str) -> None:
    torch.manual_seed(0)
    env = DummyVecEnv("none")
    alg = OnPolicyRunner(env, train_cfg(), log_dir=None).alg
    obs = env.get_observations()
    with torch.inference_mode():
        actions = alg.act(obs)
        next_obs, rewards, dones, extras = env.step(actions)
        extras[EXECUTED_ACTIONS_KEY] = bad
        with pytest.raises(ValueError, match=message):
            alg.process_env_step(next_obs, rewards, dones, extras)


def test_short_learn_runs_and_saves(tmp_path: Path) -> None:
    torch.manual_seed(0)
    env = DummyVecEnv("full")
    runner = OnPolicyRunner(env, train_cfg(), log_dir=str(tmp_path), device="cpu")
    before = [p.clone() for p in runner.alg.actor.parameters()]
    runner.learn(num_learning_iterations=2)
    assert isinstance(runner.alg, ExecutedActionPPO)
    after = list(runner.alg.actor.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
    assert (tmp_path / "model_1.pt").exists()
    # std fixed at 0.6 as in causal training (learn_std False)
    torch.testing.assert_close(
        runner.alg.get_policy().distribution.std_param, torch.full((2,), 0.6)
    )
