"""The ablation conditions: the paper's four (Table "ablation conditions") and the controls
that attribute their effects, with the comparisons between them.

``C0`` trains V2 exactly like ``C`` (same PPO, recovery, seeds) with the causal shaping term
off (``python -m crrl_mj.train causal_coef=0``), so ``C`` vs ``C0`` measures what the causal
reward adds to the training effect. ``Ds`` is ``D`` with a risk model fitted on shuffled labels
(``python -m crrl_mj.causal fit ... labels=shuffled``: same logs, outcomes permuted across
episodes and cars, no skill), so ``D`` vs ``Ds`` measures what the model's signal adds to
risk-ranked selection beyond scoring the pool at all. The shuffled model also computes Ds's
causal shaping term, so its ``reward`` column differs from D's by that term as well;
``driving_reward`` and the recovery metrics do not depend on it. The default evaluation runs the paper's four; controls are
asked for by name (``conditions=[A,B,C,D,C0]``).

A condition fixes what drives V2, the evaluated vehicle: which policy weights and which
recovery selector. V1 drives the pretrained policy without recovery in every condition, as in
causal training, so the two cars meet the same kind of traffic partner everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Condition:
    """One ablation condition: V2's policy weights and recovery mode."""

    name: str
    policy: str
    """The evaluation config key naming V2's checkpoint: ``"pretrained"``, ``"causal_trained"``
    or ``"causal_trained_c0"``."""
    recovery: str
    """V2's recovery mode in ``DrivingGymEnv``: ``"none"``, ``"heuristic"`` or ``"causal"``."""
    label: str
    purpose: str
    risk_key: str = "risk_model"
    """The evaluation config key naming the risk model this condition's env gets."""

    @property
    def needs_risk_model(self) -> bool:
        return self.recovery == "causal"


CONDITIONS: dict[str, Condition] = {
    c.name: c
    for c in (
        Condition("A", "pretrained", "none", "Pretrained, no recovery", "pure baseline"),
        Condition("B", "pretrained", "heuristic", "Pretrained + heuristic cycling", "module alone"),
        Condition("C", "causal_trained", "heuristic", "Causal-trained + heuristic cycling",
                  "training effect"),
        Condition("D", "causal_trained", "causal", "Causal-trained + causal risk-ranked",
                  "full system"),
        Condition("C0", "causal_trained_c0", "heuristic",
                  "Causal-trained without the causal reward + heuristic cycling",
                  "control: training without causal shaping"),
        Condition("Ds", "causal_trained", "causal",
                  "Causal-trained + risk-ranked on a shuffled-label risk model",
                  "control: a risk model without signal", risk_key="risk_model_shuffled"),
    )
}
CONDITION_NAMES: tuple[str, ...] = tuple(CONDITIONS)
PAPER_CONDITIONS: tuple[str, ...] = ("A", "B", "C", "D")
"""The paper's four, the evaluation's default."""
POLICY_KEYS: tuple[str, ...] = tuple(dict.fromkeys(c.policy for c in CONDITIONS.values()))
"""Every config key that names a V2 checkpoint."""
RISK_KEYS: tuple[str, ...] = tuple(dict.fromkeys(c.risk_key for c in CONDITIONS.values()))
"""Every config key that names a risk model."""

V1_RECOVERY = "none"
"""V1 never gets a recovery module (it is the pretrained traffic partner)."""

COMPARISONS: tuple[tuple[str, str], ...] = (("B", "A"), ("C", "B"), ("D", "C"), ("D", "A"), ("C", "C0"),
                                            ("D", "Ds"))
"""The paper's pairwise comparisons, first-named condition first (B vs A, ...), then the
controls'; a comparison whose conditions were not run is left out."""

COMPARISON_PURPOSE: dict[tuple[str, str], str] = {
    ("B", "A"): "recovery module",
    ("C", "B"): "causal training (key comparison)",
    ("D", "C"): "causal inference at runtime",
    ("D", "A"): "full system",
    ("C", "C0"): "causal reward's share of the training effect",
    ("D", "Ds"): "the risk model's signal in risk-ranked selection",
}

SCENARIO_LABELS: dict[str, str] = {
    "straight": "Straight",
    "roundabout": "Roundabout",
    "tjunction": "T-Junction",
}

CONDITION_COLOURS: dict[str, str] = {
    "A": "#1f77b4",  # blue, as in the paper's violins
    "B": "#ff7f0e",  # orange
    "C": "#2ca02c",  # green
    "D": "#d62728",  # red
    "C0": "#98df8a",  # light green: C without the causal reward
    "Ds": "#ff9896",  # light red: D on a shuffled-label model
}
