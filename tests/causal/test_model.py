import subprocess
import sys
import warnings

import numpy as np
import pytest
from pgmpy.inference import VariableElimination

from crrl_mj.causal import model, preprocess, validation
from crrl_mj.causal.model import RiskModel

POOL = np.array([[0.0, -0.3], [-0.3, -0.3], [0.3, -0.3], [0.0, 0.4], [-0.4, 0.35], [0.4, 0.35]])


CLASSES = ["none", "vehicle", "pedestrian", "static", "wall"]


def _random_state(rng, keep: float = 0.7) -> dict:
    full = {
        "speed_kmh": rng.uniform(0, 30),
        "distance_m": rng.uniform(0, 60),
        "ttc_s": rng.choice([rng.uniform(0, 10), np.inf]),
        "other_motion": str(rng.choice(["stopped", "toward", "crossing", "away"])),
        "front_obstacle_m": rng.uniform(0, 20),
        "front_obstacle_closing_mps": rng.uniform(-5, 5),
        "front_obstacle_class": str(rng.choice(CLASSES)),
        "rear_obstacle_m": rng.uniform(0, 20),
        "rear_obstacle_closing_mps": rng.uniform(-5, 5),
        "rear_obstacle_class": str(rng.choice(CLASSES)),
        "closing_speed_mps": rng.uniform(-8, 8),
        "heading_diff_rad": rng.uniform(-4, 4),
        "relative_position": str(rng.choice(["ahead", "behind", "beside"])),
        "approaching": bool(rng.integers(2)),
        "recovering": bool(rng.integers(2)),
        "in_contact": bool(rng.integers(2)),
        "contact_with": str(rng.choice(["none", "vehicle", "pedestrian", "static"])),
    }
    out = {k: v for k, v in full.items() if rng.random() < keep}
    if out.get("in_contact") and rng.random() < 0.5:
        out["contact_moving"] = True  # the contact is with a moving vehicle
    elif rng.random() < keep:
        out["contact_moving"] = False
    return out


def _full_state(rng) -> dict:
    return _random_state(rng, keep=1.1)


def test_compiled_risk_equals_variable_elimination_on_full_random_evidence(fitted):
    rng = np.random.default_rng(0)
    ve = VariableElimination(fitted.network)
    worst = 0.0
    for _ in range(8):
        state = _full_state(rng)
        cands = rng.uniform(-1, 1, (3, 2))
        fast = fitted.risk(state, cands)
        assert fast.valid.all()
        for k, action in enumerate(cands):
            ev = fitted.evidence(state, tuple(action))
            for node, got in (("v2_collision", fast.collision[k]), ("v2_failure", fast.failure[k])):
                ref = ve.query([node], evidence=ev, show_progress=False).get_value(**{node: 1})
                worst = max(worst, abs(got - ref))
    assert worst <= 1e-12


def test_the_hot_path_gives_the_slow_paths_numbers_for_any_value_types(fitted):
    rng = np.random.default_rng(3)
    for _ in range(20):
        state = _full_state(rng)
        cands = rng.uniform(-1, 1, (3, 2))
        fast = fitted.risk(state, cands)
        assert fitted._offsets(state, "v2") is not None  # plain floats / str / bool: the hot path
        # numpy scalars take the validating slow path; same table cells
        odd = {k: (np.float32(v) if isinstance(v, float) and np.isfinite(v) else np.str_(v) if isinstance(v, str)
                   else np.bool_(v) if isinstance(v, bool) else v) for k, v in state.items()}  # fmt: skip
        slow = fitted.risk(odd, cands)
        assert slow.valid.all() and fitted.last_error is None
        np.testing.assert_allclose(slow.collision, fast.collision, rtol=0, atol=1e-6)  # float32 rounding of bins only
        codes, error = fitted._state_codes(state)
        assert error is None
        assert fitted._offsets(state, "v2") == fitted._offsets_of(codes, fitted._tables["v2"][2])
    # the car touching something changes the answer (the compiled contact axis)
    state = {**_full_state(rng), "front_obstacle_m": 0.2, "front_obstacle_class": "static", "speed_kmh": 0.2}
    touching = fitted.risk({**state, "in_contact": True}, POOL).collision
    free = fitted.risk({**state, "in_contact": False}, POOL).collision
    assert not np.array_equal(touching, free)
    moving = fitted.risk({**state, "in_contact": True, "contact_moving": True}, POOL).collision
    assert not np.array_equal(moving, touching)  # the third contact level is its own axis state
    np.testing.assert_array_equal(fitted.risk({**state, "in_contact": True, "contact_moving": False}, POOL).collision,
                                  touching)  # contact_moving defaults to False
    bad = fitted.risk({**state, "in_contact": False, "contact_moving": True}, POOL)
    assert not bad.valid.any() and fitted.last_error == "contact_moving=True needs in_contact=True"
    bad = fitted.risk({**state, "in_contact": "yes"}, POOL)
    assert not bad.valid.any() and "in_contact must be a bool" in fitted.last_error
    bad = fitted.risk({**state, "contact_with": "tree"}, POOL)
    assert not bad.valid.any() and "contact_with must be one of" in fitted.last_error


def test_partial_evidence_is_answered_exactly_too(fitted):
    rng = np.random.default_rng(1)
    ve = VariableElimination(fitted.network)
    for _ in range(3):
        state = _random_state(rng, keep=0.5)
        r = fitted.risk(state, POOL[:2])
        for k, action in enumerate(POOL[:2]):
            ev = fitted.evidence(state, tuple(action))
            ref = ve.query(["v2_collision"], evidence=ev, show_progress=False).get_value(v2_collision=1)
            assert abs(r.collision[k] - ref) <= 1e-9  # the expert graph's actions are roots: do = conditioning


def test_reverse_and_forward_are_scored_against_the_rear_and_the_front_obstacle(fitted):
    base = {"speed_kmh": 0.0, "distance_m": 30.0, "ttc_s": np.inf, "other_motion": "stopped"}
    wall_ahead = {**base, "front_obstacle_m": 0.2, "front_obstacle_closing_mps": 0.0, "front_obstacle_class": "vehicle",
                  "rear_obstacle_m": 20.0, "rear_obstacle_closing_mps": 0.0, "rear_obstacle_class": "none"}
    wall_behind = {**base, "front_obstacle_m": 20.0, "front_obstacle_closing_mps": 0.0, "front_obstacle_class": "none",
                   "rear_obstacle_m": 0.2, "rear_obstacle_closing_mps": 0.0, "rear_obstacle_class": "vehicle"}
    fwd, rev = np.array([[0.0, 0.4]]), np.array([[0.0, -0.3]])
    # the risk of going forward depends on what is ahead, of reversing on what is behind
    assert fitted.risk(wall_ahead, fwd).collision[0] > fitted.risk(wall_behind, fwd).collision[0]
    assert fitted.risk(wall_behind, rev).collision[0] > fitted.risk(wall_ahead, rev).collision[0]
    # and the front obstacle does not change a reverse candidate's risk at all
    far_ahead = {**wall_ahead, "front_obstacle_m": 15.0}
    assert fitted.risk(far_ahead, rev).collision[0] == fitted.risk(wall_ahead, rev).collision[0]


def test_risk_for_the_other_car_and_risk_ve_agree(fitted):
    state = {"speed_kmh": 3.0, "distance_m": 7.0}
    a = fitted.risk(state, POOL, vehicle="v1")
    b = fitted.risk_ve(state, POOL, vehicle="v1")
    np.testing.assert_allclose(a.collision, b.collision, atol=1e-9)
    np.testing.assert_allclose(a.failure, b.failure, atol=1e-9)


@pytest.mark.parametrize(
    "bad_state",
    [
        {"speed_kph": 3.0},  # unknown key
        {"speed_kmh": "fast"},  # not a number
        {"speed_kmh": float("nan")},
        {"speed_kmh": -1.0},
        {"distance_m": float("inf")},
        {"relative_position": "left"},  # not a declared state
        {"approaching": "yes"},
        {"heading_diff_rad": float("inf")},
    ],
)
def test_bad_evidence_is_marked_invalid_and_the_engine_stays_usable(fitted, bad_state):
    bad = fitted.risk(bad_state, POOL)
    assert not bad.valid.any()
    assert np.all(bad.collision == 1.0) and np.all(bad.failure == 1.0)
    assert fitted.last_error
    assert not fitted.risk_ve(bad_state, POOL[:1]).valid.any()
    good = fitted.risk({"speed_kmh": 3.0, "distance_m": 7.0}, POOL)
    assert good.valid.all() and np.isfinite(good.collision).all()
    assert fitted.last_error is None


def test_bad_candidates_are_invalid_individually(fitted):
    cands = np.array([[0.0, -0.3], [np.nan, 0.1], [0.0, 5.0], [np.inf, 0.0]])
    r = fitted.risk({"speed_kmh": 3.0}, cands)
    assert list(r.valid) == [True, False, False, False]
    assert np.isfinite(r.collision).all() and (r.collision[1:] == 1.0).all()
    with pytest.raises(ValueError, match="shape"):
        fitted.risk({}, np.zeros((3, 3)))


def test_zero_probability_evidence_never_yields_nan(fitted):
    # Make "fast" impossible for V2: P(v2_speed_cat = fast | ...) = 0 in every column.
    network = fitted.network.copy()
    cpd = network.get_cpds("v2_speed_cat").copy()
    values = cpd.get_values()
    values[3, :] = 0.0
    values /= values.sum(axis=0, keepdims=True)
    cpd.values = values.reshape(cpd.cardinality)
    network.remove_cpds(network.get_cpds("v2_speed_cat"))
    network.add_cpds(cpd)
    zero = RiskModel(network)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # partial evidence goes through inference: impossible evidence is invalid, never NaN
        r = zero.risk({"speed_kmh": 40.0, "distance_m": 7.0}, POOL)
        assert not np.isnan(r.collision).any() and not np.isnan(r.failure).any()
        assert r.valid.all() or zero.last_error
        # full evidence reads the outcome CPD: finite whatever P(evidence) is
        full = _full_state(np.random.default_rng(5))
        full["speed_kmh"] = 40.0
        assert np.isfinite(zero.risk(full, POOL).collision).all()
        ok = zero.risk({"speed_kmh": 3.0, "distance_m": 7.0}, POOL)
        assert ok.valid.all()


def test_missing_state_keys_are_marginalised_exactly(fitted):
    ve = VariableElimination(fitted.network)
    r = fitted.risk({}, POOL[:1])
    ev = fitted.evidence({}, tuple(POOL[0]))
    ref = ve.query(["v2_collision"], evidence=ev, show_progress=False).get_value(v2_collision=1)
    assert abs(r.collision[0] - ref) <= 1e-9


def test_save_load_round_trip_gives_identical_risks(fitted, tmp_path):
    path = fitted.save(tmp_path / "model.npz")
    loaded = RiskModel.load(path)
    rng = np.random.default_rng(3)
    for _ in range(5):
        state = _full_state(rng)
        a, b = fitted.risk(state, POOL), loaded.risk(state, POOL)
        assert np.array_equal(a.collision, b.collision) and np.array_equal(a.failure, b.failure)
    assert loaded.metadata == fitted.metadata
    with pytest.raises(FileExistsError):
        fitted.save(path)
    fitted.save(path, overwrite=True)
    assert [p.name for p in tmp_path.iterdir()] == ["model.npz"]  # no temp files left


def test_load_rejects_files_that_are_not_models(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a risk model file"):
        RiskModel.load(tmp_path / "junk.npz")
    with pytest.raises(FileNotFoundError):
        RiskModel.load(tmp_path / "missing.pkl")


def test_worked_example_hard_left_near_a_close_car_is_riskier(fitted, table):
    # The synthetic data collide far more often steering hard left within 10 m.
    v2 = table.dropna(subset=["v2_collision_now"])
    close = v2["distance_m"] < 10
    rate = lambda m: v2.loc[m, "v2_collision_now"].astype(float).mean()  # noqa: E731
    assert rate(close & (v2["v2_steer_cat"] == "hard_left")) > 2 * rate(close & (v2["v2_steer_cat"] == "straight"))
    state = {"speed_kmh": 3.0, "distance_m": 7.0}  # slow, close
    r = fitted.risk(state, np.array([[-0.3, -0.3], [0.0, -0.3]]))  # hard-left vs straight reverse
    assert r.valid.all()
    assert r.collision[0] > r.collision[1]


def test_do_query_equals_conditioning_when_actions_are_roots(fitted):
    state = {"speed_kmh": 3.0, "distance_m": 7.0}
    do = fitted.risk_do(state, POOL[:2])
    cond = fitted.risk(state, POOL[:2])
    np.testing.assert_allclose(do.collision, cond.collision, atol=1e-9)


def test_interventional_table_with_a_fake_simulator(fitted, table):
    states = validation.sample_states(table, 2, seed=0)
    assert set(states[0]) == {*model.COMPILED_KEYS, "contact_moving"} and set(states[0]) <= set(RiskModel.STATE_KEYS)
    rng = np.random.default_rng(0)

    def fake_simulator(state, action, n):
        return rng.random(n) < (0.6 if action[0] <= -0.2 else 0.1)

    out = validation.interventional_table(fitted, states, POOL[:2], fake_simulator, rollouts=40)
    assert len(out) == 4
    assert {"p_do", "measured_rate", "ci_low", "ci_high", "within_ci"} <= set(out.columns)
    assert (out["ci_low"] <= out["measured_rate"]).all() and (out["measured_rate"] <= out["ci_high"]).all()
    assert out["valid"].all()


def test_fit_from_a_dataframe_with_structure_learning(telemetry):
    small = preprocess.table_from_telemetry(telemetry[telemetry["episode"] < 8])
    m = model.fit_risk_model(small, refine=True, time_budget_s=2.0, max_iter=3)
    assert m.metadata["refined"] and len(m.metadata["edges_added"]) <= 3
    assert m.risk({"speed_kmh": 3.0}, POOL).valid.all()


def test_causal_package_imports_neither_mujoco_nor_torch_itself():
    code = (
        "import sys\n"
        "import pgmpy.models, pgmpy.inference, pgmpy.causal_discovery, filterpy.kalman\n"
        "torch_before = 'torch' in sys.modules\n"  # pgmpy 1.1.2 may import torch itself
        "import crrl_mj.causal\n"
        "from crrl_mj.causal import cli, features, graph, model, preprocess, synthetic, validation\n"
        "assert 'mujoco' not in sys.modules, 'mujoco imported'\n"
        "assert ('torch' in sys.modules) == torch_before, 'torch imported by crrl_mj.causal'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    # And no module of ours names them at all.
    import ast
    import pathlib

    import crrl_mj.causal as pkg

    for path in pathlib.Path(pkg.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            assert not any(n.split(".")[0] in ("mujoco", "torch") for n in names), path
