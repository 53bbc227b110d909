"""Four-condition evaluation of CRRL (paper: "Four-Condition Ablation Evaluation Framework").

``python -m crrl_mj.eval [key=value ...]`` runs conditions A-D x scenarios x episodes in worker
processes, logs every step to MCAP, computes the per-episode metrics *from the MCAP files*, and
writes the paper's tables (Markdown + CSV), plots, statistics and ``report.md`` into a fresh
run folder. Modules:

- :mod:`~crrl_mj.eval.conditions`: the conditions A-D and the pairwise comparisons;
- :mod:`~crrl_mj.eval.config`: the Hydra schema ``EvalConfig`` and its checks;
- :mod:`~crrl_mj.eval.metrics`: per-episode metrics of an MCAP file;
- :mod:`~crrl_mj.eval.stats`: Mann-Whitney U, Cohen's d, stars, Holm;
- :mod:`~crrl_mj.eval.tables`, :mod:`~crrl_mj.eval.plots`, :mod:`~crrl_mj.eval.report`;
- :mod:`~crrl_mj.eval.runner`: the process pool and the episode loop.

Attributes are imported lazily, so ``import crrl_mj.eval`` stays cheap (no torch, no
matplotlib).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "COMPARISONS": "conditions",
    "CONDITIONS": "conditions",
    "Condition": "conditions",
    "EvalConfig": "config",
    "validate": "config",
    "EvalError": "errors",
    "METRICS": "metrics",
    "CORE_METRICS": "metrics",
    "STALL_SPEED_KMH": "metrics",
    "episode_metrics": "metrics",
    "cohens_d": "stats",
    "compare": "stats",
    "holm": "stats",
    "mann_whitney": "stats",
    "stars": "stats",
    "build_report": "report",
    "EpisodeTask": "runner",
    "EvalResult": "runner",
    "episode_seeds": "runner",
    "plan_tasks": "runner",
    "run_evaluation": "runner",
    "main": "cli",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'crrl_mj.eval' has no attribute {name!r}")
    return getattr(importlib.import_module(f"crrl_mj.eval.{module}"), name)
