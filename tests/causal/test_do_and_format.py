"""do-queries against a hand-computed network, the model file format, logistic outcome CPDs."""

import gzip
import pickle
import zipfile

import numpy as np
import pytest
from pgmpy.factors.discrete import TabularCPD
from pgmpy.models import DiscreteBayesianNetwork

from crrl_mj.causal import cli, graph, model, validation
from crrl_mj.causal.model import ModelFileError, RiskModel, do_query

POOL = validation.VERY_SLOW_POOL


def _confounded():
    """Z -> A, Z -> C, A -> C, S -> C: the action A has a parent that also causes C."""
    net = DiscreteBayesianNetwork([("Z", "A"), ("Z", "C"), ("A", "C"), ("S", "C")])
    pz = np.array([0.7, 0.3])
    ps = np.array([0.4, 0.6])
    pa_z = np.array([[0.9, 0.2], [0.1, 0.8]])  # rows A, cols Z
    # P(C=1 | A, S, Z), axes (A, S, Z)
    pc1 = np.array([[[0.1, 0.5], [0.2, 0.6]], [[0.3, 0.9], [0.4, 0.95]]])
    net.add_cpds(
        TabularCPD("Z", 2, pz[:, None]), TabularCPD("S", 2, ps[:, None]),
        TabularCPD("A", 2, pa_z, evidence=["Z"], evidence_card=[2]),
        TabularCPD("C", 2, np.vstack([1 - pc1.ravel(), pc1.ravel()]), evidence=["A", "S", "Z"], evidence_card=[2, 2, 2]),
    )  # fmt: skip
    return net, pz, pa_z, pc1


def test_do_query_matches_the_hand_computed_adjustment_and_keeps_the_evidence():
    net, pz, pa_z, pc1 = _confounded()
    for a in (0, 1):
        for s in (0, 1):
            # back-door adjustment over Z (S is independent of Z): sum_z P(C=1 | a, s, z) P(z)
            want = sum(pc1[a, s, z] * pz[z] for z in (0, 1))
            got = do_query(net, "C", {"A": a}, {"S": s})[1]
            assert got == pytest.approx(want, abs=1e-12)
            # conditioning instead weighs Z by P(z | a): different here
            pz_a = pz * pa_z[a] / (pz * pa_z[a]).sum()
            cond = sum(pc1[a, s, z] * pz_a[z] for z in (0, 1))
            assert abs(cond - want) > 1e-3
    # the state evidence matters (pgmpy 1.1.2's CausalInference.query dropped it)
    assert do_query(net, "C", {"A": 1}, {"S": 0})[1] != do_query(net, "C", {"A": 1}, {"S": 1})[1]


def test_risk_do_adjusts_when_an_action_node_has_a_parent(fitted, table):
    # Give v2's steering a parent that also reaches collision (speed): do != conditioning
    # once speed is unobserved; with the full state the compiled table is the do-answer.
    dag = graph.expert_dag()
    dag.add_edge("v2_speed_cat", "v2_steer_cat")
    from crrl_mj.causal import preprocess

    net = graph.fit_cpds(dag, preprocess.node_frame(table))
    m = RiskModel(net)
    partial = {"distance_m": 7.0}
    do = m.risk_do(partial, POOL)
    cond = m.risk_ve(partial, POOL)
    assert np.abs(do.collision - cond.collision).max() > 1e-6
    np.testing.assert_allclose(m.risk(partial, POOL).collision, do.collision, atol=1e-12)
    full = validation.runtime_state(table.dropna(subset=validation._state_columns("v2")).iloc[5])
    np.testing.assert_allclose(m.risk(full, POOL).collision, m.risk_do(full, POOL).collision, atol=1e-12)


def test_logistic_cpd_generalises_to_unseen_parent_configurations(fitted, table):
    cpd = fitted.network.get_cpds("v2_collision")
    values = cpd.get_values()[1]
    base = float(table["v2_collision"].dropna().astype(float).mean())
    # hundreds of thousands of configurations, almost none seen, yet they are not one prior value
    assert values.size > 100_000
    assert np.unique(np.round(values, 12)).size > 0.5 * values.size
    assert np.mean(np.abs(values - base) < 1e-6) < 0.01
    assert fitted.metadata["logistic_fit"]["collision"]["rows"] > 1000


def test_save_load_round_trip_and_no_pickle_inside(fitted, tmp_path):
    path = fitted.save(tmp_path / "m.npz")
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        assert "header.json" in names and all(n == "header.json" or n.endswith(".npy") for n in names)
    arrays = np.load(path, allow_pickle=False)  # a plain npz: no object arrays anywhere
    assert all(arrays[n].dtype == np.float64 for n in arrays.files if n.startswith("cpd/"))
    loaded = RiskModel.load(path)
    s = validation.runtime_state(
        {"v2_speed_kmh": 0.2, "distance_m": 8.0, "ttc_s": np.inf, "v2_other_motion": "stopped", "v2_contact_now": 1,
         "v2_front_obstacle_m": 1.0, "v2_front_obstacle_closing_mps": 0.0, "v2_front_class": "wall",
         "v2_rear_obstacle_m": 20.0, "v2_rear_obstacle_closing_mps": 0.0, "v2_rear_class": "none"})  # fmt: skip
    assert np.array_equal(loaded.risk(s, POOL).collision, fitted.risk(s, POOL).collision)


def test_flipped_bytes_are_refused_with_one_line(fitted, tmp_path):
    path = fitted.save(tmp_path / "m.npz")
    data = path.read_bytes()
    rng = np.random.default_rng(0)
    positions = sorted(set(rng.integers(0, len(data), 25).tolist()) | {len(data) // 2, 40, len(data) - 30})
    for i in positions:
        bad = bytearray(data)
        bad[i] ^= 0x10
        p = tmp_path / f"bad{i}.npz"
        p.write_bytes(bytes(bad))
        with pytest.raises(ModelFileError) as err:
            RiskModel.load(p)
        assert "\n" not in str(err.value) and str(p) in str(err.value)


def test_old_pickle_format_is_refused_and_the_converter_converts_trusted_files(tmp_path, fitted, capsys):
    marker = tmp_path / "ran"

    class Payload:  # would create the marker if unpickled
        def __reduce__(self):
            return (open, (str(marker), "w"))

    old = tmp_path / "old.pkl"
    with gzip.open(old, "wb") as f:
        pickle.dump({"format": model.FORMAT_NAME, "version": 1, "x": Payload()}, f)
    with pytest.raises(ModelFileError, match="old pickle format") as err:
        RiskModel.load(old)
    assert "python -m crrl_mj.causal convert" in str(err.value) and "\n" not in str(err.value)
    assert not marker.exists()
    # convert refuses without --trust and never reads the file
    assert cli.main(["convert", str(old), str(tmp_path / "new.npz")]) == 1
    assert "--trust" in capsys.readouterr().err and not marker.exists()
    # a trusted old file converts (here: an old-format pickle of a current network)
    good = tmp_path / "good.pkl"
    with gzip.open(good, "wb") as f:
        pickle.dump({"format": model.FORMAT_NAME, "version": 1, "vehicle": "v2", "network": fitted.network,
                     "bins": fitted.bins, "metadata": {"rows": 1}}, f)
    assert cli.main(["convert", str(good), str(good), "--trust", "--force"]) == 1  # never its own input
    assert "is also an input" in capsys.readouterr().err
    assert cli.main(["convert", str(good), str(tmp_path / "good.npz"), "--trust"]) == 0
    # even with --trust, a payload that names code is refused unread, never run
    assert cli.main(["convert", str(old), str(tmp_path / "evil.npz"), "--trust"]) == 1
    err = capsys.readouterr().err
    assert "refused to load" in err and "open" in err and not marker.exists()
    conv = RiskModel.load(tmp_path / "good.npz")
    s = {"speed_kmh": 0.0, "distance_m": 5.0, "ttc_s": 1.0, "other_motion": "toward",
         **{f"{side}_obstacle_{k}": v for side in ("front", "rear")
            for k, v in (("m", 3.0), ("closing_mps", 1.0), ("class", "static"))}}  # fmt: skip
    assert np.array_equal(conv.risk(s, POOL).collision, fitted.risk(s, POOL).collision)


def test_validation_metrics():
    y = np.array([0, 0, 1, 1])
    assert validation.auc(np.array([0.1, 0.2, 0.8, 0.9]), y) == 1.0
    assert validation.auc(np.array([0.5, 0.5, 0.5, 0.5]), y) == 0.5
    assert validation.brier_skill(np.full(4, 0.5), y, 0.5) == pytest.approx(0.0)
    assert validation.brier_skill(y.astype(float), y, 0.5) == pytest.approx(1.0)


def test_interventional_check_passes_a_tracking_model_and_fails_a_shuffled_one():
    import pandas as pd

    rng = np.random.default_rng(0)
    true = rng.uniform(0, 1, 24)
    rows = pd.DataFrame({"p_model": true + rng.normal(0, 0.05, 24), "p_shuffled": rng.permutation(true),
                         "rollouts": 30, "measured_rate": np.round(true * 30) / 30})
    check = validation.interventional_check(rows)
    assert check["model_passes"] and not check["shuffled_passes"]
    assert "fails, as it must" in validation.format_interventions(check)
    few = validation.interventional_check(rows.head(10))
    assert not few["model_passes"]  # fewer than 20 cells never pass
    # diagnostics: a model that ranks the actions within each state but not the states
    state = np.repeat(np.arange(4), 6)
    sim = np.tile(np.linspace(0, 0.5, 6), 4) + state * 0.1
    wrong = pd.DataFrame({"state_id": state, "p_model": np.tile(np.linspace(0, 0.5, 6), 4) - state * 0.2,
                          "p_shuffled": rng.permutation(sim), "rollouts": 30, "measured_rate": sim})
    diag = validation.interventional_check(wrong)
    assert diag["spearman_within_states"] > 0.95 and diag["spearman_state_means"] == pytest.approx(-1.0)
    assert "Spearman of the state means -1.000" in validation.format_interventions(diag)
    # within one direction: a model that only tells reverse from forward has no signal there
    throttle = np.tile([-0.3, -0.3, -0.3, 0.4, 0.35, 0.35], 4)
    within = np.tile([0.01, 0.02, 0.03, 0.03, 0.02, 0.01], 4)
    sim = within + 0.5 * (throttle > 0)
    coarse = pd.DataFrame({"state_id": state, "throttle": throttle, "p_model": 0.5 * (throttle > 0) - within,
                           "p_shuffled": rng.permutation(sim), "rollouts": 30, "measured_rate": sim})
    check = validation.interventional_check(coarse)
    assert check["spearman_model"] > 0.5 and check["spearman_within_direction"] == pytest.approx(-1.0)
    names = {c.name: c.passed for c in validation.intervention_criteria(check)}
    assert names["interventional cells x rollouts"]
    assert not names["interventional Spearman within one direction, model"]


def test_shuffled_model_keeps_the_numbers_but_not_their_states(fitted):
    ctrl = validation.shuffled_model(fitted, seed=1)
    a = fitted.network.get_cpds("v2_collision").get_values()
    b = ctrl.network.get_cpds("v2_collision").get_values()
    assert np.array_equal(np.sort(a[1]), np.sort(b[1])) and not np.array_equal(a, b)


def test_cross_validation_reports_calibration_and_action_sensitivity(table, tmp_path):
    rep = validation.cross_validate(table, folds=3)
    assert 0 < rep["rows"] <= len(table) and rep["positives"] > 0
    assert np.isfinite(rep["brier_skill"]) and 0.5 < rep["auc"] <= 1.0
    text = validation.format_report(rep)
    assert "Brier skill" in text and "median risk spread" in text and "exact ties" in text
    validation.reliability_plot(rep, tmp_path / "rel.png")
    assert (tmp_path / "rel.png").stat().st_size > 5000


def test_an_unscored_interventions_table_is_refused_not_passed():
    import numpy as np
    import pandas as pd

    from crrl_mj.causal import validation

    rows = pd.DataFrame({"state_id": [0, 0, 1, 1], "steer": [0.0, 0.3, 0.0, 0.3], "throttle": [-0.3] * 4,
                         "p_model": [np.nan] * 4, "p_shuffled": [np.nan] * 4,
                         "measured_rate": [0.1, 0.4, 0.2, 0.0], "rollouts": [20] * 4})
    with pytest.raises(ValueError, match="no p_model values.*rescore="):
        validation.interventional_check(rows)
