"""Multi-seed statistics on hand-made inputs with known answers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from crrl_mj.eval.multiseed import (
    aggregate,
    iqm,
    paired_wilcoxon,
    score_matrix,
    stratified_bootstrap,
)


def test_iqm_is_the_mean_of_the_middle_half():
    assert iqm([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(np.mean([3, 4, 5, 6]))
    assert iqm([5.0, 5.0, 5.0, 5.0]) == 5.0
    assert np.isnan(iqm([]))


def test_bootstrap_interval_brackets_the_estimate_and_is_reproducible():
    rng = np.random.default_rng(1)
    scores = rng.normal(10.0, 1.0, size=(5, 3))
    a = stratified_bootstrap(scores, reps=500, seed=7)
    b = stratified_bootstrap(scores, reps=500, seed=7)
    assert a == b
    assert a.low <= a.estimate <= a.high and a.n_seeds == 5
    constant = stratified_bootstrap(np.full((4, 2), 3.0), reps=100)
    assert (constant.low, constant.estimate, constant.high) == (3.0, 3.0, 3.0)


def test_bootstrap_resamples_seeds_within_each_scenario_only():
    # scenario columns have disjoint ranges: a resample can never mix them, so the mean of
    # column means stays within the column ranges' means
    scores = np.array([[0.0, 100.0], [1.0, 101.0], [2.0, 102.0]])
    ci = stratified_bootstrap(scores, statistic=lambda m: float(m[:, 0].max()), reps=300, seed=0)
    assert ci.high <= 2.0  # column 0 resamples only draw from column 0


def _episodes(shift: float) -> pd.DataFrame:
    rows = []
    for seed in range(3):
        for scenario in ("straight", "tjunction"):
            for episode in range(4):
                rows.append({"train_seed": seed, "scenario": scenario, "episode": episode,
                             "condition": "C", "reward": 10.0 * seed + episode + shift})
    return pd.DataFrame(rows)


def test_score_matrix_and_aggregate_over_seeds():
    eps = _episodes(0.0)
    matrix = score_matrix(eps, "reward")
    assert matrix.shape == (3, 2)
    assert matrix.loc[1, "straight"] == pytest.approx(10.0 + 1.5)
    table = aggregate(eps, "reward", reps=200)
    row = table.iloc[0]
    assert row["n_seeds"] == 3 and row["n_scenarios"] == 2
    assert row["mean"] == pytest.approx(np.mean([1.5, 11.5, 21.5]))
    assert row["iqm_low"] <= row["iqm"] <= row["iqm_high"]
    with pytest.raises(ValueError, match="incomplete score matrix"):
        score_matrix(eps[~((eps.train_seed == 2) & (eps.scenario == "straight"))], "reward")


def test_paired_wilcoxon_detects_a_consistent_shift_and_refuses_unpaired_data():
    first, second = _episodes(0.0), _episodes(0.5)
    stat, p, n = paired_wilcoxon(second, first, "reward")
    assert n == 24 and p < 1e-4  # every pair differs by +0.5
    _, p_same, _ = paired_wilcoxon(first, first.copy(), "reward")
    assert p_same == 1.0
    with pytest.raises(ValueError, match="no partner"):
        paired_wilcoxon(first, second.iloc[1:], "reward")


def test_batched_bootstrap_gives_the_same_interval_as_the_per_replicate_loop():
    rng = np.random.default_rng(3)
    scores = rng.normal(0.0, 1.0, size=(4, 3))
    fast = stratified_bootstrap(scores, iqm, reps=300, seed=5)
    slow = stratified_bootstrap(scores, lambda m: iqm(m), reps=300, seed=5)  # not batched: a new function
    assert fast.low == pytest.approx(slow.low) and fast.high == pytest.approx(slow.high)
    assert fast.estimate == pytest.approx(slow.estimate)
