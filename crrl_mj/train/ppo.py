"""PPO that learns from the action the environment actually executed.

rsl-rl's :class:`~rsl_rl.algorithms.PPO` stores the action it *sampled* and that action's
log-probability. With the recovery arbiter in the loop, the executed action differs on
recovery steps (blended 0.8/0.2 or a rule-based reverse), and the paper trains on the
executed one ("the PPO buffer stores the action that was executed, with its log-probability
recomputed"). Editing the action tensor in place inside the env would store the executed
action with the *sampled* action's log-prob, a silently wrong ratio; hence this subclass.

How the executed actions reach it: the ``VecEnv`` adapter returns them from ``step`` as
``extras["executed_actions"]``, a ``(num_envs, num_actions)`` tensor holding, for every env,
the command it sent to the simulator before the env's own smoothing. Rows that were not
overridden must hold the policy's action exactly as received (not clipped), so their
log-probability is unchanged. Optionally ``extras["executed_mask"]`` ``(num_envs,)`` bool
limits the replacement to the flagged rows. Without ``executed_actions`` it is plain PPO.

Use it from the rsl-rl 5.x config with
``cfg["algorithm"]["class_name"] = "crrl_mj.train.ppo:ExecutedActionPPO"``.
"""

from __future__ import annotations

import torch
from rsl_rl.algorithms import PPO
from tensordict import TensorDict

__all__ = ["EXECUTED_ACTIONS_KEY", "EXECUTED_MASK_KEY", "ExecutedActionPPO"]

EXECUTED_ACTIONS_KEY = "executed_actions"
"""``extras`` key of the executed actions, ``(num_envs, num_actions)``."""
EXECUTED_MASK_KEY = "executed_mask"
"""Optional ``extras`` key, ``(num_envs,)`` bool: which rows of the executed actions to use."""


class ExecutedActionPPO(PPO):
    """:class:`rsl_rl.algorithms.PPO` storing executed actions with recomputed log-probs.

    The log-probability is taken under the same policy distribution that produced the
    sampled action (the rollout-time policy), so the update's ratio is
    ``pi_new(a_exec | s) / pi_old(a_exec | s)``. The stored distribution parameters (used for
    the KL / adaptive learning rate) stay those of ``pi_old(. | s)``, which is still correct.
    """

    overridden_fraction: float = 0.0
    """Share of env rows whose action was replaced in the last step (for logging)."""

    def process_env_step(
        self,
        obs: TensorDict,
        rewards: torch.Tensor,
        dones: torch.Tensor,
        extras: dict[str, torch.Tensor],
    ) -> None:
        """Swap in ``extras["executed_actions"]`` (if present), then record the step as PPO."""
        executed = extras.get(EXECUTED_ACTIONS_KEY)
        if executed is not None:
            self._store_executed_actions(executed, extras.get(EXECUTED_MASK_KEY))
        else:
            self.overridden_fraction = 0.0
        super().process_env_step(obs, rewards, dones, extras)

    def _store_executed_actions(self, executed: torch.Tensor, mask: torch.Tensor | None) -> None:
        sampled = self.transition.actions
        if sampled is None:
            raise RuntimeError("process_env_step called before act(): no transition to amend")
        executed = torch.as_tensor(executed).to(device=sampled.device, dtype=sampled.dtype)
        if executed.shape != sampled.shape:
            raise ValueError(
                f"extras[{EXECUTED_ACTIONS_KEY!r}] has shape {tuple(executed.shape)}, "
                f"expected {tuple(sampled.shape)} (num_envs, num_actions)"
            )
        if not torch.isfinite(executed).all():
            raise ValueError(f"extras[{EXECUTED_ACTIONS_KEY!r}] contains NaN or inf")
        if mask is not None:
            mask = torch.as_tensor(mask).to(device=sampled.device, dtype=torch.bool).reshape(-1, 1)
            executed = torch.where(mask, executed, sampled)
        self._ensure_rollout_distribution()
        self.transition.actions = executed
        self.transition.actions_log_prob = self.actor.get_output_log_prob(executed).detach()  # type: ignore[assignment]
        changed = (executed != sampled).any(dim=-1)
        self.overridden_fraction = float(changed.float().mean())

    def _ensure_rollout_distribution(self) -> None:
        """Make sure the actor's current distribution is the one ``act()`` sampled from.

        ``get_output_log_prob`` reads the distribution of the actor's *last* forward pass. If
        anything ran the actor between ``act`` and ``process_env_step`` (e.g. an adapter that
        reuses the learner for another vehicle), rebuild it from the stored observations.
        """
        stored = self.transition.distribution_params
        current = self.actor.output_distribution_params
        if stored is not None and all(
            a.shape == b.shape and torch.equal(a, b) for a, b in zip(stored, current, strict=True)
        ):
            return
        if self.actor.is_recurrent:
            # A second forward pass would advance the hidden state; refuse instead of guessing.
            raise RuntimeError(
                "the actor ran between act() and process_env_step(); cannot recompute the "
                "executed action's log-prob for a recurrent actor"
            )
        self.actor(self.transition.observations, stochastic_output=True)
