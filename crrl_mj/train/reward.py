"""Causal training reward (paper: "Multi-Modal Reward Architecture", docs/training.md).

``R = R_velocity + R_collision + R_recovery (+ R_causal while recovering)``:

- velocity tiers on speed (km/h): > 15: 1.5, > 10: 1.0, > 5: 0.5, > 2: 0.2, < 0.5: -0.3
  (stalled), otherwise (0.5 <= v <= 2) 0 - the paper's table has no tier there;
- collision: -20 on a step with a collision event. By default the event is the *onset* of
  a contact stretch (``charge_collision_once``; docs/recovery.md): an ego that stays in
  contact pays once, not once per contact step (which made episode reward a contact counter,
  R^2 = 0.999 at 41f5a76). The caller decides what it passes as ``collision``:
  :class:`crrl_mj.train.gym_env.DrivingGymEnv` passes the onset, or every contact step with
  ``charge_collision_once=False`` (paper-literal reading);
- recovery progress: +1.0 on a recovery step with v > 3 km/h;
- causal shaping: (1 - P(failure | s, a)) * 0.5 on a recovery step with v > 1 km/h, when the
  risk model answered. No shaping outside recovery (the model is not even queried there).

Recovery never pays more than cruising (``recovery_at_most_cruise``, the default). Read
literally, the paper's terms pay a recovery step up to 0.2 + 1.0 + 0.5 = 1.7 at 3-5 km/h, 2.0
at 5-10, 2.5 at 10-15 and 3.0 above 15 km/h, more than the 1.5 of cruising above 15 km/h: a
policy is paid more for a recovery step than for the best driving there is. By default the
progress bonus is cut to ``top tier - velocity - causal_reserve`` (never below 0) and the
causal term to what is left under the top tier, so that no recovery step earns more than the
top velocity tier. ``causal_reserve`` (0.5, the paper's causal coefficient) does not follow
``causal_coefficient``, so that a run with ``causal_coefficient=0`` (the ``C0`` control) gets
the same velocity and progress terms as one with the causal term and differs by the causal
term alone. The causal term keeps its range ``causal_coefficient x (1 - P)`` below 15 km/h for
any ``causal_coefficient <= causal_reserve``, so the shaping still ranks recovery actions by
risk there; above 15 km/h (recovery has succeeded at 5 km/h by then) it is 0.

What the cut does not do: below 15 km/h a recovery step can still pay more than driving at the
same speed outside recovery (3-15 km/h: up to 1.5 against 0.2-1.0). That is the paper's progress
bonus doing what it is for (paying a stuck car for regaining motion); entering recovery needs a
collision (-20), a 50-step stall (-0.3 a step) or leaving the road, and lasts at most the
recovery timeout. ``recovery_at_most_cruise=False`` is the paper's literal sum (what the
evaluation reports, so its reward column stays the paper's).

Timing, as the training loop must wire it: ``recovering`` and ``failure_risk`` belong to the
action of step t (from :class:`crrl_mj.train.recovery.ArbiterOutput`, P(failure | s_t, a_t)),
``speed_kmh`` and ``collision`` to the state the environment returned after that action.

Pure Python/numpy; the total is finite for any input (a NaN risk or speed adds no term).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

__all__ = ["CausalRewardConfig", "RewardBreakdown", "causal_reward", "velocity_reward"]


@dataclass(frozen=True)
class CausalRewardConfig:
    """Every number of the causal training reward, defaults from the paper / docs/training.md."""

    speed_tiers: tuple[tuple[float, float], ...] = (
        (15.0, 1.5),
        (10.0, 1.0),
        (5.0, 0.5),
        (2.0, 0.2),
    )
    """(threshold km/h, reward), highest first: the first tier with v > threshold applies."""
    stalled_speed_kmh: float = 0.5
    stalled_reward: float = -0.3
    """Reward for v < ``stalled_speed_kmh``."""
    collision_penalty: float = -20.0
    charge_collision_once: bool = True
    """Charge the penalty on the onset of a contact stretch only (default); False charges it
    on every contact step."""
    recovery_progress_speed_kmh: float = 3.0
    recovery_progress_bonus: float = 1.0
    causal_speed_kmh: float = 1.0
    """Causal shaping applies only above this speed (the car has regained some motion)."""
    causal_coefficient: float = 0.5
    """0 turns the causal shaping off (the ``C0`` ablation: causal training without it)."""
    recovery_at_most_cruise: bool = True
    """Cut the progress bonus so that a recovery step never pays more than the top velocity
    tier (module docstring); False: the paper's literal sum."""
    causal_reserve: float = 0.5
    """The part of the top tier kept free for the causal term when the progress bonus is cut;
    fixed (not ``causal_coefficient``), so that the ``C0`` control changes the causal term only."""

    def __post_init__(self) -> None:
        """Tiers must be sorted highest first, or lower tiers would shadow higher ones."""
        thresholds = [threshold for threshold, _ in self.speed_tiers]
        if thresholds != sorted(thresholds, reverse=True):
            raise ValueError("speed_tiers must be sorted by threshold, highest first")
        if not (math.isfinite(self.causal_coefficient) and self.causal_coefficient >= 0.0):
            raise ValueError(f"causal_coefficient={self.causal_coefficient} must be finite and >= 0")
        if not (math.isfinite(self.causal_reserve) and self.causal_reserve >= 0.0):
            raise ValueError(f"causal_reserve={self.causal_reserve} must be finite and >= 0")

    @property
    def cruise_reward(self) -> float:
        """The top velocity tier's reward (what cruising earns per step)."""
        return max((reward for _, reward in self.speed_tiers), default=0.0)


@dataclass(frozen=True)
class RewardBreakdown:
    """Total reward and its named terms (for the ``/{v}/reward`` channel)."""

    total: float
    terms: Mapping[str, float]


_DEFAULT_CONFIG = CausalRewardConfig()


def velocity_reward(speed_kmh: float, config: CausalRewardConfig = _DEFAULT_CONFIG) -> float:
    """Tiered speed reward; 0 between the stalled speed and the lowest tier, and for NaN."""
    for threshold, reward in config.speed_tiers:
        if speed_kmh > threshold:
            return reward
    if speed_kmh < config.stalled_speed_kmh:
        return config.stalled_reward
    return 0.0


def causal_reward(
    speed_kmh: float,
    collision: bool,
    recovering: bool,
    failure_risk: float | None = None,
    config: CausalRewardConfig = _DEFAULT_CONFIG,
) -> RewardBreakdown:
    """Causal-training reward of one vehicle for one control step.

    Args:
        speed_kmh: speed after the action, km/h.
        collision: a collision event happened during the step.
        recovering: the action was issued by the recovery module.
        failure_risk: P(failure | s_t, a_t) of the executed action, or None when the risk
            model was not asked or failed; a non-finite value counts as failed.
        config: reward constants.

    Returns:
        The total and the terms ``velocity``, ``collision``, ``recovery``, ``causal``.
    """
    velocity = velocity_reward(speed_kmh, config)
    collision_term = config.collision_penalty if collision else 0.0
    recovery = (
        config.recovery_progress_bonus
        if recovering and speed_kmh > config.recovery_progress_speed_kmh
        else 0.0
    )
    if recovery and config.recovery_at_most_cruise:
        recovery = min(recovery, max(config.cruise_reward - velocity - config.causal_reserve, 0.0))
    causal = 0.0
    if (
        recovering
        and speed_kmh > config.causal_speed_kmh
        and failure_risk is not None
        and math.isfinite(failure_risk)
    ):
        # Clamp: a slightly out-of-range probability must not flip the sign of the bonus.
        probability = min(max(float(failure_risk), 0.0), 1.0)
        causal = (1.0 - probability) * config.causal_coefficient
        if config.recovery_at_most_cruise:  # what is left under the top tier
            causal = min(causal, max(config.cruise_reward - velocity - recovery, 0.0))
    terms = {
        "velocity": velocity,
        "collision": collision_term,
        "recovery": recovery,
        "causal": causal,
    }
    return RewardBreakdown(total=velocity + collision_term + recovery + causal, terms=terms)
