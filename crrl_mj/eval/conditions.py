"""The four ablation conditions of the paper (Table "ablation conditions") and its comparisons.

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
    """``"pretrained"`` or ``"causal_trained"``: the config key naming the checkpoint."""
    recovery: str
    """V2's recovery mode in ``DrivingGymEnv``: ``"none"``, ``"heuristic"`` or ``"causal"``."""
    label: str
    purpose: str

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
    )
}
CONDITION_NAMES: tuple[str, ...] = tuple(CONDITIONS)

V1_RECOVERY = "none"
"""V1 never gets a recovery module (it is the pretrained traffic partner)."""

COMPARISONS: tuple[tuple[str, str], ...] = (("B", "A"), ("C", "B"), ("D", "C"), ("D", "A"))
"""The paper's pairwise comparisons, first-named condition first (B vs A, ...)."""

COMPARISON_PURPOSE: dict[tuple[str, str], str] = {
    ("B", "A"): "recovery module",
    ("C", "B"): "causal training (key comparison)",
    ("D", "C"): "causal inference at runtime",
    ("D", "A"): "full system",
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
}
