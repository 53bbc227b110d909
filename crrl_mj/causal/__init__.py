"""Causal analysis (docs/causal.md): driving logs -> Bayesian network -> fast exact risk queries.

Reads logged tables only; never imports mujoco or torch itself (pgmpy 1.1.2 may import
torch on its own when it is installed). Public API, loaded lazily so that
``python -m crrl_mj.causal --help`` does not pay for pgmpy:

- ``table_from_telemetry(df)``, ``load_logs(paths)`` (``preprocess``)
- ``fit_risk_model(table, ...) -> RiskModel``; ``RiskModel.risk(state, candidates)``,
  ``RiskModel.save/load``, ``RiskModel.STATE_KEYS`` (``model``)
- ``expert_dag()``, ``EDGE_FAMILIES`` (``graph``); ``interventional_table`` (``validation``)
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "table_from_telemetry": "preprocess",
    "load_logs": "preprocess",
    "node_states": "preprocess",
    "RiskModel": "model",
    "RiskResult": "model",
    "STATE_NODES": "model",
    "fit_risk_model": "model",
    "expert_dag": "graph",
    "EDGE_FAMILIES": "graph",
    "interventional_table": "validation",
    "sample_states": "validation",
    "pair_state": "features",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'crrl_mj.causal' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"crrl_mj.causal.{module}"), name)
    globals()[name] = value
    return value
