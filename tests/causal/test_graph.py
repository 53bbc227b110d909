
import networkx as nx
import numpy as np
import pytest

from crrl_mj.causal import graph, preprocess


def test_expert_dag_has_every_edge_family_for_both_cars_and_is_acyclic():
    dag = graph.expert_dag()
    assert nx.is_directed_acyclic_graph(dag)
    assert set(dag.nodes) == set(preprocess.node_states())
    present = graph.all_families_present(dag.edges)
    assert all(present.values()), present
    assert set(graph.PAPER_FAMILIES) <= set(graph.EDGE_FAMILIES)
    edges = set(dag.edges)
    # One representative per family and direction, both cars.
    for v, o in (("v1", "v2"), ("v2", "v1")):
        assert (f"{v}_throttle_cat", f"{v}_accel_cat") in edges
        assert (f"{v}_reward_prev", f"{v}_reward_cat") in edges
        assert (f"{v}_collision", f"{v}_respawned") in edges
        assert (f"{o}_accel_cat", f"{v}_other_motion") in edges
        assert (f"{v}_other_motion", f"{v}_collision") in edges
        assert (f"{v}_direction", f"{v}_path_dist_cat") in edges
        assert (f"{v}_rear_dist_cat", f"{v}_path_dist_cat") in edges
        assert (f"{v}_path_dist_cat", f"{v}_collision") in edges
        assert (f"{o}_recovering", f"{v}_reward_cat") in edges
        assert ("ttc_cat", f"{v}_collision") in edges
        assert (f"{v}_speed_cat", "relative_velocity_cat") in edges
    assert ("relative_velocity_cat", "ttc_cat") in edges


def test_forbidden_directions_exclude_expert_edges():
    forbidden = graph.forbidden_edges()
    assert not forbidden & set(graph.expert_edges())
    assert ("v1_speed_cat", "v1_throttle_prev") in forbidden
    assert ("v1_throttle_next", "v1_speed_cat") in forbidden
    assert ("v2_collision", "v1_steer_cat") in forbidden


def test_refinement_keeps_expert_edges_adds_no_forbidden_edge_and_is_bounded(table):
    data = preprocess.node_frame(table)
    exclude = ["v1_failure", "v2_failure"]
    dag, report = graph.refine_structure(data, time_budget_s=2.0, max_iter=5, exclude=exclude)
    assert set(graph.expert_edges()) <= set(dag.edges)
    assert not set(report.added) & graph.forbidden_edges()
    assert nx.is_directed_acyclic_graph(dag)
    assert len(report.added) <= 5


def test_refinement_stops_at_the_time_budget(table):
    data = preprocess.node_frame(table)
    _, report = graph.refine_structure(data, time_budget_s=0.05, max_iter=1000, exclude=["v1_failure", "v2_failure"])
    assert report.timed_out  # stopped by the budget, not by max_iter or convergence


def test_fitted_cpds_sum_to_one_and_no_declared_state_is_impossible(fitted):
    for cpd in fitted.network.get_cpds():
        values = cpd.get_values()
        np.testing.assert_allclose(values.sum(axis=0), 1.0, atol=1e-12)
        if not cpd.variable.endswith("_failure") and "_path_" not in cpd.variable:  # deterministic on purpose
            assert (values > 0).all(), cpd.variable
        assert cpd.state_names[cpd.variable] == preprocess.node_states()[cpd.variable]


def test_numpy_bdeu_matches_pgmpy_estimator(table):
    sub = nx.DiGraph(
        [("v2_speed_cat", "v2_collision"), ("v2_steer_cat", "v2_collision"),
         ("distance_cat", "v2_collision"), ("v2_throttle_cat", "v2_speed_cat")]
    )  # fmt: skip
    data = preprocess.node_frame(table, list(sub.nodes))
    ours = graph.fit_cpds(sub, data, equivalent_sample_size=7.0, logistic=False, prior="BDeu")
    ref = graph.pgmpy_fit_cpds(sub, data, equivalent_sample_size=7.0)
    for node in sub.nodes:
        a, b = ours.get_cpds(node), ref.get_cpds(node)
        assert a.variables == b.variables
        assert a.state_names == b.state_names
        np.testing.assert_allclose(a.get_values(), b.get_values(), rtol=0, atol=1e-12)


def test_marginal_prior_predicts_base_rate_for_unseen_configurations(table):
    sub = nx.DiGraph([("v2_steer_cat", "v2_collision"), ("distance_cat", "v2_collision")])
    data = preprocess.node_frame(table, list(sub.nodes)).copy()
    data.loc[data["distance_cat"] == "critical", "distance_cat"] = "close"  # never "critical"
    cpd = graph.fit_cpds(sub, data, prior="marginal", logistic=False).get_cpds("v2_collision")
    base = (data["v2_collision"].dropna() == 1).mean()
    p = cpd.to_factor().get_value(v2_collision=1, v2_steer_cat="straight", distance_cat="critical")
    assert p == pytest.approx(base, abs=0.01)
