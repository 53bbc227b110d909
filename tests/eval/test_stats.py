"""Statistics: Mann-Whitney U against scipy, Cohen's d on known values, Holm, stars."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy.stats import mannwhitneyu

from crrl_mj.eval.stats import cohens_d, compare, holm, mann_whitney, stars

X = [12.1, 15.3, 9.8, 20.4, 18.2, 11.0, 14.7, 16.9, 13.3, 17.5]
Y = [8.2, 10.1, 7.7, 12.9, 9.4, 11.8, 6.5, 10.6, 9.9, 8.8]
TIES = ([0, 0, 1, 1, 2, 3, 3, 3], [0, 1, 1, 1, 2, 2, 4, 5, 5])


@pytest.mark.parametrize("x, y", [(X, Y), (Y, X), TIES, (X[:3], Y[:4])])
def test_mann_whitney_matches_scipy(x, y) -> None:
    u, p = mann_whitney(x, y)
    expected = mannwhitneyu(x, y, alternative="two-sided")
    assert u == pytest.approx(expected.statistic)
    assert p == pytest.approx(expected.pvalue)


def test_mann_whitney_drops_nan_and_handles_empty() -> None:
    u, p = mann_whitney([1.0, np.nan, 2.0, 3.0], [4.0, 5.0, np.nan])
    expected = mannwhitneyu([1.0, 2.0, 3.0], [4.0, 5.0], alternative="two-sided")
    assert (u, p) == pytest.approx((expected.statistic, expected.pvalue))
    assert all(math.isnan(v) for v in mann_whitney([], [1.0, 2.0]))


def test_cohens_d_known_values() -> None:
    # means 3 and 5, both sample sds sqrt(2.5): d = -2 / sqrt(2.5)
    assert cohens_d([1, 2, 3, 4, 5], [3, 4, 5, 6, 7]) == pytest.approx(-2 / math.sqrt(2.5))
    # unequal sizes: pooled var ((3-1)*1 + (5-1)*4) / 6 = 3
    a, b = [9.0, 10.0, 11.0], [8.0, 10.0, 12.0, 14.0, 6.0]
    assert np.var(a, ddof=1) == 1.0 and np.var(b, ddof=1) == 10.0
    pooled = math.sqrt((2 * 1.0 + 4 * 10.0) / 6)
    assert cohens_d(a, b) == pytest.approx((10.0 - 10.0) / pooled)
    assert cohens_d([2.0, 4.0], [0.0, 2.0]) == pytest.approx(2 / math.sqrt(2.0))
    assert cohens_d(X, Y) == pytest.approx(-cohens_d(Y, X))


def test_cohens_d_degenerate_cases() -> None:
    assert math.isnan(cohens_d([1.0], [1.0, 2.0]))  # n < 2
    assert cohens_d([3.0, 3.0], [3.0, 3.0, 3.0]) == 0.0
    assert math.isnan(cohens_d([1.0, 1.0], [2.0, 2.0]))  # zero spread, different means


def test_holm_known_values() -> None:
    p = [0.01, 0.04, 0.03, 0.005]
    # sorted 0.005, 0.01, 0.03, 0.04 -> x4, x3, x2, x1 = 0.02, 0.03, 0.06, 0.04 -> monotone 0.06
    np.testing.assert_allclose(holm(p), [0.03, 0.06, 0.06, 0.02])
    np.testing.assert_allclose(holm([0.5, 0.9]), [1.0, 1.0])  # capped at 1
    adjusted = holm([0.02, np.nan, 0.01])
    assert math.isnan(adjusted[1])
    np.testing.assert_allclose(adjusted[[0, 2]], [0.02, 0.02])  # m = 2 tests, not 3


@pytest.mark.parametrize("p, mark", [(0.0004, "***"), (0.001, "**"), (0.009, "**"), (0.01, "*"),
                                     (0.049, "*"), (0.05, ""), (0.5, ""), (float("nan"), "")])
def test_stars(p, mark) -> None:
    assert stars(p) == mark


def _episodes() -> pd.DataFrame:
    rows = []
    for condition, values in (("A", X), ("B", Y), ("C", [v + 1 for v in X])):
        for scenario in ("straight", "tjunction"):
            for k, v in enumerate(values):
                rows.append({"condition": condition, "scenario": scenario, "episode": k,
                             "reward": v, "distance_m": 2 * v})
    return pd.DataFrame(rows)


def test_compare_rows_and_holm_families() -> None:
    episodes = _episodes()
    table = compare(episodes, [("B", "A"), ("C", "B"), ("D", "C")], ["reward", "distance_m"])
    assert set(table["comparison"]) == {"B vs A", "C vs B"}  # D was not run
    assert len(table) == 2 * 2 * 2
    row = table[(table["comparison"] == "B vs A") & (table["scenario"] == "straight")
                & (table["metric"] == "reward")].iloc[0]
    expected = mannwhitneyu(Y, X, alternative="two-sided")
    assert row["u_statistic"] == pytest.approx(expected.statistic)
    assert row["p_value"] == pytest.approx(expected.pvalue)
    assert row["cohens_d"] == pytest.approx(cohens_d(Y, X))
    assert row["mean_first"] == pytest.approx(np.mean(Y)) and row["stars"] == stars(row["p_value"])
    np.testing.assert_allclose(table["p_holm"], holm(table["p_value"]))
    per = compare(episodes, [("B", "A"), ("C", "B")], ["reward", "distance_m"],
                  holm_family="comparison")
    for _, group in per.groupby("comparison"):
        np.testing.assert_allclose(group["p_holm"], holm(group["p_value"]))
    assert list(per["stars_holm"]) == [stars(p) for p in per["p_holm"]]
