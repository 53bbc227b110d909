"""The outcome CPDs: n-way logistic interactions and boosted trees compiled to tables, and
re-scoring an interventional table with another model."""

import numpy as np
import pandas as pd
import pytest

from crrl_mj.causal import graph, preprocess

PARENTS = ["v2_path_dist_cat", "v2_contact_now", "v2_direction"]


def _rows(n: int = 6000, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    states = preprocess.node_states()
    d = pd.DataFrame({
        "v2_path_dist_cat": rng.choice(states["v2_path_dist_cat"], n),
        "v2_contact_now": rng.integers(0, 2, n),
        "v2_direction": rng.choice(states["v2_direction"], n),
    })  # fmt: skip
    # contact after 1 s only when pushing forward, already touching, into an obstacle at contact range
    hit = (d["v2_direction"] == "forward") & (d["v2_contact_now"] == 1) & (d["v2_path_dist_cat"] == "contact")
    d["v2_collision"] = np.where(rng.random(n) < np.where(hit, 0.9, 0.05), 1, 0)
    return d.astype(object)


def _column(cpd, **assignment) -> float:
    return float(cpd.get_value(v2_collision=1, **assignment))


@pytest.mark.parametrize("kind", ["logistic3", "gbm"])
def test_a_three_way_effect_is_learnt_and_compiled_onto_the_right_axes(kind):
    data, states = _rows(), preprocess.node_states()
    if kind == "gbm":
        cpd, info = graph.gbm_cpd("v2_collision", PARENTS, data, states)
        assert info["model"] == "gbm"
    else:  # the triple listed in an order unlike the sorted parents: the block is transposed
        cpd, _ = graph.logistic_cpd("v2_collision", PARENTS, data, states, l2=0.1,
                                    interactions=[("path_dist_cat", "contact_now", "direction")])
    assert cpd.variables[1:] == sorted(PARENTS)
    hit = _column(cpd, v2_path_dist_cat="contact", v2_contact_now=1, v2_direction="forward")
    assert hit > 0.8
    for dist, contact, direction in (("contact", 1, "reverse"), ("contact", 0, "forward"), ("clear", 1, "forward")):
        assert _column(cpd, v2_path_dist_cat=dist, v2_contact_now=contact, v2_direction=direction) < 0.15


def test_main_effects_alone_cannot_say_it():
    data, states = _rows(), preprocess.node_states()
    cpd, _ = graph.logistic_cpd("v2_collision", PARENTS, data, states, l2=0.1, interactions=[])
    # the AND of three parents spread over their main effects: the hit cell is under-predicted
    assert _column(cpd, v2_path_dist_cat="contact", v2_contact_now=1, v2_direction="forward") < 0.8


def test_an_unknown_outcome_model_is_refused():
    with pytest.raises(ValueError, match="outcome_model must be one of"):
        graph.fit_cpds(graph.expert_dag(), preprocess.node_frame(_table_for_fit()), outcome_model="forest")


def _table_for_fit():
    from crrl_mj.causal import synthetic

    return preprocess.table_from_telemetry(synthetic.synthetic_telemetry(4, 60, seed=1))


def test_rescore_recomputes_the_model_columns_from_the_stored_states(fitted):
    from crrl_mj.envs.intervention import rescore, state_columns

    states = [
        {"speed_kmh": 0.3, "distance_m": 30.0, "ttc_s": np.inf, "other_motion": "away", "in_contact": True,
         "contact_with": "static", "recovering": True, "front_obstacle_m": 0.1, "front_obstacle_closing_mps": 0.0,
         "front_obstacle_class": "wall", "rear_obstacle_m": 20.0, "rear_obstacle_closing_mps": 0.0,
         "rear_obstacle_class": "none"},
        {"speed_kmh": 0.8, "distance_m": 6.0, "ttc_s": 2.0, "other_motion": "toward", "in_contact": False,
         "contact_with": "none", "recovering": True, "front_obstacle_m": 20.0, "front_obstacle_closing_mps": 0.0,
         "front_obstacle_class": "none", "rear_obstacle_m": 0.4, "rear_obstacle_closing_mps": 1.0,
         "rear_obstacle_class": "vehicle"},
    ]  # fmt: skip
    actions = [(0.0, -0.3), (0.0, 0.4)]
    rows = [{"state_id": i, "steer": a[0], "throttle": a[1], "p_model": -1.0, "p_shuffled": -1.0,
             "rollouts": 30, "collisions": 0, "measured_rate": 0.0, **state_columns(s)}
            for i, s in enumerate(states) for a in actions]  # fmt: skip
    table = pd.read_csv(__import__("io").StringIO(pd.DataFrame(rows).to_csv(index=False)))  # a CSV round trip
    out = rescore(table, fitted)
    for (_, row), (i, a) in zip(out.iterrows(), [(i, a) for i in range(2) for a in actions], strict=True):
        assert row["p_model"] == pytest.approx(float(fitted.risk(states[i], np.array([a])).collision[0]), abs=1e-15)
        assert 0.0 <= row["p_shuffled"] <= 1.0
    assert fitted.last_error is None  # every stored key was understood
    with pytest.raises(Exception, match="no state"):
        rescore(table.drop(columns=[c for c in table.columns if c.startswith("state.")]), fitted)
