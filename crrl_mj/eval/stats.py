"""Statistics of the ablation: Mann-Whitney U, Cohen's d, significance stars, Holm correction.

The paper compares conditions pairwise (B vs A, C vs B, D vs C, D vs A) per scenario and metric
with the two-sided Mann-Whitney U test (``scipy.stats.mannwhitneyu``, independent samples, n=20)
and Cohen's d with the pooled standard deviation. ``d = (mean(first) - mean(second)) / s_pooled``
with ``s_pooled = sqrt(((n1-1) s1^2 + (n2-1) s2^2) / (n1 + n2 - 2))`` (sample variances): d > 0
means the first-named condition has the larger mean (for stalled, off-road and collisions,
lower is better). Stars: * p < 0.05, ** p < 0.01, *** p < 0.001.

Holm's step-down correction controls the family-wise error over many tests; the family is
chosen by the caller (every test of the table, or each pairwise comparison).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd
from scipy import stats as sps

STAR_LEVELS: tuple[tuple[float, str], ...] = ((0.001, "***"), (0.01, "**"), (0.05, "*"))

STAT_COLUMNS: tuple[str, ...] = (
    "comparison", "first", "second", "scenario", "metric", "n_first", "n_second",
    "mean_first", "mean_second", "std_first", "std_second", "difference", "u_statistic",
    "p_value", "stars", "p_holm", "stars_holm", "cohens_d",
)


def _clean(values: Iterable[float]) -> np.ndarray:
    array = np.asarray(list(values), dtype=np.float64).ravel()
    return array[np.isfinite(array)]


def cohens_d(first: Iterable[float], second: Iterable[float]) -> float:
    """Cohen's d of ``first`` vs ``second`` with the pooled (sample) standard deviation.

    Non-finite values are dropped. NaN when a group has fewer than 2 values, or when both
    groups are constant with different means (d is unbounded); 0.0 when both are constant and
    equal.
    """
    x, y = _clean(first), _clean(second)
    n1, n2 = len(x), len(y)
    if n1 < 2 or n2 < 2:
        return float("nan")
    diff = float(x.mean() - y.mean())
    pooled_var = ((n1 - 1) * x.var(ddof=1) + (n2 - 1) * y.var(ddof=1)) / (n1 + n2 - 2)
    pooled = float(np.sqrt(pooled_var))
    if pooled == 0.0 or not np.isfinite(pooled):
        return 0.0 if diff == 0.0 else float("nan")
    return diff / pooled


def mann_whitney(first: Iterable[float], second: Iterable[float]) -> tuple[float, float]:
    """Two-sided Mann-Whitney U test: ``(U of first, p)``; NaNs when a group is empty.

    scipy chooses the exact distribution for small samples without ties and the normal
    approximation (with tie and continuity correction) otherwise.
    """
    x, y = _clean(first), _clean(second)
    if len(x) == 0 or len(y) == 0:
        return float("nan"), float("nan")
    result = sps.mannwhitneyu(x, y, alternative="two-sided")
    return float(result.statistic), float(result.pvalue)


def stars(p: float) -> str:
    """``"***"``, ``"**"``, ``"*"`` or ``""`` for p-value ``p`` (NaN: ``""``)."""
    if p is None or not np.isfinite(p):
        return ""
    for level, mark in STAR_LEVELS:
        if p < level:
            return mark
    return ""


def holm(p_values: Sequence[float]) -> np.ndarray:
    """Holm step-down adjusted p-values, same order as the input.

    ``p_(i) * (m - i + 1)`` over the ascending p-values, made monotone by a running maximum and
    capped at 1. NaN entries are not tests: they stay NaN and do not count towards m.
    """
    p = np.asarray(p_values, dtype=np.float64)
    adjusted = np.full(p.shape, np.nan)
    valid = np.flatnonzero(np.isfinite(p))
    m = len(valid)
    if m == 0:
        return adjusted
    order = valid[np.argsort(p[valid], kind="stable")]
    scaled = p[order] * (m - np.arange(m))
    adjusted[order] = np.minimum(np.maximum.accumulate(scaled), 1.0)
    return adjusted


def compare(
    episodes: pd.DataFrame,
    comparisons: Iterable[tuple[str, str]],
    metrics: Sequence[str],
    scenarios: Sequence[str] | None = None,
    *,
    holm_family: str = "all",
) -> pd.DataFrame:
    """One row per (comparison, scenario, metric): means, U, p, stars, Holm p, Cohen's d.

    Args:
        episodes: per-episode metrics with ``condition`` and ``scenario`` columns (one vehicle).
        comparisons: ``(first, second)`` condition pairs; pairs with a missing condition are
            skipped.
        metrics: metric columns to test.
        scenarios: scenario order (default: as they appear).
        holm_family: ``"all"`` corrects over every row, ``"comparison"`` within each pair.
    """
    if holm_family not in ("all", "comparison"):
        raise ValueError(f"holm_family must be 'all' or 'comparison', got {holm_family!r}")
    present = set(episodes["condition"])
    if scenarios is None:
        scenarios = list(dict.fromkeys(episodes["scenario"]))
    groups = {key: g for key, g in episodes.groupby(["condition", "scenario"])}
    rows = []
    for first, second in comparisons:
        if first not in present or second not in present:
            continue
        for scenario in scenarios:
            a = groups.get((first, scenario))
            b = groups.get((second, scenario))
            if a is None or b is None:
                continue
            for metric in metrics:
                x, y = _clean(a[metric]), _clean(b[metric])
                u, p = mann_whitney(x, y)
                rows.append({
                    "comparison": f"{first} vs {second}",
                    "first": first,
                    "second": second,
                    "scenario": scenario,
                    "metric": metric,
                    "n_first": len(x),
                    "n_second": len(y),
                    "mean_first": float(x.mean()) if len(x) else np.nan,
                    "mean_second": float(y.mean()) if len(y) else np.nan,
                    "std_first": float(x.std(ddof=1)) if len(x) > 1 else np.nan,
                    "std_second": float(y.std(ddof=1)) if len(y) > 1 else np.nan,
                    "difference": (float(x.mean() - y.mean()) if len(x) and len(y) else np.nan),
                    "u_statistic": u,
                    "p_value": p,
                    "stars": stars(p),
                    "cohens_d": cohens_d(x, y),
                })
    table = pd.DataFrame(rows, columns=[c for c in STAT_COLUMNS if c not in ("p_holm", "stars_holm")])
    table["p_holm"] = np.nan
    if not table.empty:
        if holm_family == "all":
            table["p_holm"] = holm(table["p_value"].to_numpy())
        else:
            for _, index in table.groupby("comparison").groups.items():
                table.loc[index, "p_holm"] = holm(table.loc[index, "p_value"].to_numpy())
    table["stars_holm"] = [stars(p) for p in table["p_holm"]]
    return table[list(STAT_COLUMNS)]
