"""Baselines that bound the risk model: state_only (no action nodes), shuffled labels, and the
held-out comparison on recovery decisions that ``validate`` reports."""

from __future__ import annotations

import numpy as np
import pytest

from crrl_mj.causal import baselines, validation
from crrl_mj.train.recovery import RecoveryArbiter, make_selector

POOL = np.array([[0.0, -0.3], [-0.3, -0.3], [0.3, -0.3], [0.0, 0.4], [-0.4, 0.35], [0.4, 0.35]])


@pytest.fixture(scope="module")
def state_only(table):
    return baselines.StateOnlyModel().fit(table)


def test_state_only_scores_every_candidate_alike_and_the_selector_refuses_it(state_only, table):
    row = validation.recovery_states(table).iloc[0]
    result = state_only.risk(validation.runtime_state(row), POOL)
    assert result.valid.all() and np.ptp(result.collision) == 0.0 and 0 < result.collision[0] < 1
    p = state_only.table_risk(validation.recovery_states(table).head(5))
    assert np.isfinite(p).all()
    with pytest.raises(ValueError, match="state_only baseline has none"):
        RecoveryArbiter(selector=make_selector("causal_risk_ranked"), risk_model=state_only)


def test_the_risk_model_says_which_action_nodes_it_ranks_by(fitted):
    assert set(fitted.action_parents) == {"v2_steer_cat", "v2_throttle_cat", "v2_direction"}
    RecoveryArbiter(selector=make_selector("causal_risk_ranked"), risk_model=fitted)


def test_shuffled_labels_move_whole_sequences_between_episodes_and_cars(table):
    shuffled = baselines.shuffled_labels(table, seed=3)
    assert (shuffled["v2_speed_kmh"].equals(table["v2_speed_kmh"]))  # the states stay
    col = "v2_collision"
    assert not np.array_equal(np.nan_to_num(shuffled[col].to_numpy(float), nan=-1),
                              np.nan_to_num(table[col].to_numpy(float), nan=-1))
    # every episode's new sequence is the start of some (episode, car)'s sequence
    sequences = {(e, v): g[f"{v}_collision"].to_numpy(float) for e, g in table.groupby("episode")
                 for v in ("v1", "v2")}
    for _e, g in shuffled.groupby("episode"):
        got = g[col].to_numpy(float)
        assert any(np.array_equal(s[:len(got)], got[:len(s)], equal_nan=True) for s in sequences.values())


def test_held_out_comparison_on_recovery_decisions_and_its_criteria(table):
    rep = validation.cross_validate(table, folds=2, baselines=True, resamples=200)
    comp = rep["baselines"]
    models = comp["models"]
    assert comp["rows"] > 50 and set(models) == {"full", "state_only", "shuffled"}
    mean, lo, hi = comp["state_only_minus_full"]
    assert lo <= mean <= hi
    assert mean == pytest.approx(models["state_only"]["log_loss"] - models["full"]["log_loss"])
    # labels attached to the wrong drives: no skill, and worse than the real model
    assert models["shuffled"]["brier_skill"] < 0.05 < models["full"]["brier_skill"]
    assert comp["shuffled_minus_full"][1] > 0
    criteria = {c.name: c.passed for c in validation.report_criteria(rep)}
    assert criteria["recovery decisions: Brier skill of the shuffled control"]
    # the full-vs-state_only criterion says what the interval says (on these synthetic logs
    # the full model is the worse one at standstill: the criterion fails)
    assert criteria["recovery decisions: log-loss state_only - full, 95 % interval low end"] == (lo > 0)
    text = validation.format_report(rep)
    assert "state_only" in text and "95 % bootstrap interval" in text


def test_bootstrap_interval_excludes_zero_only_for_a_real_difference():
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(40), 10)
    a = rng.normal(1.0, 0.5, 400)
    assert validation.bootstrap_difference(a + 0.3, a, groups)[1] > 0
    lo, hi = validation.bootstrap_difference(a + rng.normal(0, 0.1, 400), a, groups)[1:]
    assert lo < 0 < hi


def test_regret_against_the_oracle_per_scenario():
    import pandas as pd

    rows = pd.DataFrame({"scenario": ["a"] * 3 + ["b"] * 3, "state_id": [0, 0, 0, 1, 1, 1],
                         "measured_rate": [0.6, 0.2, 0.4, 0.1, 0.5, 0.9],
                         "p_model": [0.9, 0.1, 0.5, 0.9, 0.1, 0.5], "p_shuffled": [0.1, 0.2, 0.3, 0.1, 0.2, 0.3]})
    r = validation.oracle_regret(rows)
    assert r.loc["a", "model"] == pytest.approx(0.0) and r.loc["b", "model"] == pytest.approx(0.4)
    assert r.loc["a", "heuristic_first"] == pytest.approx(0.4) and r.loc["all", "states"] == 2
    assert r.loc["all", "random"] == pytest.approx(((0.4 - 0.2) + (0.5 - 0.1)) / 2)


class _Const:
    """A model that answers one risk per action direction."""

    def __init__(self, reverse: float, forward: float):
        self.reverse, self.forward = reverse, forward

    def risk(self, state, candidates):
        from crrl_mj.causal.model import RiskResult

        c = np.asarray(candidates, float).reshape(-1, 2)
        p = np.where(c[:, 1] < 0, self.reverse, self.forward)
        return RiskResult(collision=p, failure=p, valid=np.ones(len(c), bool))


def test_held_out_forced_rollouts_compare_models_and_the_criteria_follow_the_interval():
    import pandas as pd

    rng = np.random.default_rng(0)
    rows = []
    for sid in range(30):
        for throttle in (-0.3, 0.4):
            true = 0.8 if throttle < 0 else 0.1
            rows.append({"state_id": sid, "steer": 0.0, "throttle": throttle, "rollouts": 20,
                         "collisions": int(rng.binomial(20, true)), "state.speed_kmh": 0.0})
    table = pd.DataFrame(rows)
    models = {"full": _Const(0.8, 0.1), "state_only": _Const(0.45, 0.45), "shuffled": _Const(0.1, 0.8)}
    comp = validation.interventional_comparison(table, models, base_rate=0.45, resamples=300)
    assert comp["models"]["full"]["log_loss"] < comp["models"]["state_only"]["log_loss"]
    assert comp["state_only_minus_full"][1] > 0 and comp["models"]["shuffled"]["brier_skill"] < 0
    assert all(c.passed for c in validation.comparison_criteria(comp))
    swapped = validation.interventional_comparison(table, {"full": models["state_only"],
                                                           "state_only": models["full"]}, base_rate=0.45)
    assert not validation.comparison_criteria(swapped)[0].passed
    assert "log-loss state_only - full" in validation.format_comparison(comp)
