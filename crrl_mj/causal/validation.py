"""Interventional validation: model P(collision | do(action), state) vs forced rollouts.

The simulator side is a callback, so this module stays free of the simulator:
``simulate(state, action, n) -> outcomes`` forces ``action`` from a state matching ``state``
(``n`` times) and returns one collision flag per rollout. ``sample_states`` draws such
states from a preprocessed log table.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from crrl_mj.causal.model import RiskModel

Simulator = Callable[[Mapping[str, object], tuple[float, float], int], Sequence[bool] | np.ndarray]


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial rate (well-behaved at 0 and n)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def sample_states(
    table: pd.DataFrame, n: int, *, vehicle: str = "v2", seed: int = 0
) -> list[dict[str, object]]:
    """``n`` raw states (``RiskModel.STATE_KEYS``) drawn from complete rows of a table
    made by ``preprocess.table_from_telemetry``."""
    cols = {
        "speed_kmh": f"{vehicle}_speed_kmh",
        "distance_m": "distance_m",
        "ttc_s": "ttc_s",
        "closing_speed_mps": "closing_speed_mps",
        "heading_diff_rad": "heading_diff_rad",
        "relative_position": "v2_relative_to_v1",
        "approaching": "is_approaching",
        "recovering": f"{vehicle}_recovering",
    }
    rows = table[list(cols.values())].dropna()
    if rows.empty:
        return []
    picked = rows.sample(n=min(n, len(rows)), random_state=seed)
    out = []
    for _, r in picked.iterrows():
        s: dict[str, object] = {k: r[c] for k, c in cols.items()}
        s["approaching"] = bool(s["approaching"])
        s["recovering"] = bool(s["recovering"])
        for k in ("speed_kmh", "distance_m", "ttc_s", "closing_speed_mps", "heading_diff_rad"):
            s[k] = float(s[k])  # type: ignore[arg-type]
        out.append(s)
    return out


def interventional_table(
    model: RiskModel,
    states: Sequence[Mapping[str, object]],
    actions: np.ndarray,
    simulate: Simulator,
    *,
    rollouts: int = 20,
    vehicle: str | None = None,
) -> pd.DataFrame:
    """One row per (state, action): model do-probability, conditional risk, measured rate.

    Columns: state_id, steer, throttle, p_do, p_conditional, valid, rollouts, collisions,
    measured_rate, ci_low, ci_high, within_ci (the model's do-probability inside the 95 %
    Wilson interval of the measured rate).
    """
    actions = np.atleast_2d(np.asarray(actions, dtype=float))
    rows = []
    for i, state in enumerate(states):
        do = model.risk_do(state, actions, vehicle)
        cond = model.risk(state, actions, vehicle)
        for j, (steer, throttle) in enumerate(actions):
            outcomes = np.asarray(simulate(state, (float(steer), float(throttle)), rollouts), bool)
            hits, n = int(outcomes.sum()), int(outcomes.size)
            lo, hi = wilson_interval(hits, n)
            rows.append(
                {
                    "state_id": i,
                    "steer": float(steer),
                    "throttle": float(throttle),
                    "p_do": float(do.collision[j]),
                    "p_conditional": float(cond.collision[j]),
                    "valid": bool(do.valid[j]),
                    "rollouts": n,
                    "collisions": hits,
                    "measured_rate": hits / n if n else float("nan"),
                    "ci_low": lo,
                    "ci_high": hi,
                    "within_ci": bool(do.valid[j] and lo <= do.collision[j] <= hi),
                }
            )
    return pd.DataFrame(rows)
