"""Interventional rows in the fit: forced rollouts from restored states change the risk the
arbiter ranks by, and the compiled answer stays exact."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from pgmpy.inference import VariableElimination

from crrl_mj.causal import cli, model, preprocess, validation
from crrl_mj.envs.intervention import RECOVERY_POOL, state_columns


def _interventions(table: pd.DataFrame, reverse_collides: bool, states: int = 12) -> pd.DataFrame:
    """Forced rollouts of the whole recovery pool at logged recovery states, with a made-up
    simulator: reverse always collides (or never), forward never (or always)."""
    rec = validation.recovery_states(table).head(states)
    rows = []
    for sid, (_, r) in enumerate(rec.iterrows()):
        state = validation.runtime_state(r)
        for steer, throttle in RECOVERY_POOL:
            hit = (throttle < 0) == reverse_collides
            rows.append({"scenario": "synthetic", "state_id": sid, "steer": steer, "throttle": throttle,
                         "rollouts": 20, "collisions": 20 * hit, "measured_rate": float(hit),
                         **state_columns(state)})
    return pd.DataFrame(rows)


def test_intervention_rows_bin_like_the_arbiter(table):
    inter = _interventions(table, reverse_collides=True, states=2)
    rows = preprocess.intervention_rows(inter)
    assert set(rows["collision"]) == {0, 1} and (rows["weight"] == 20).all()
    assert set(rows["direction"]) == {"forward", "reverse"}
    rev = rows[rows["direction"] == "reverse"]
    assert (rev["path_dist_cat"] == rev["rear_dist_cat"]).all() and (rev["collision"] == 1).all()
    with pytest.raises(ValueError, match=r"lacks columns \['state.ttc_s'\]"):
        preprocess.intervention_rows(inter.drop(columns=["state.ttc_s"]))


@pytest.mark.parametrize("reverse_collides", [True, False])
def test_forced_rollouts_decide_the_direction_the_model_prefers(table, reverse_collides):
    inter = _interventions(table, reverse_collides)
    fitted = model.fit_risk_model(table, refine=False, interventions=inter)
    assert fitted.metadata["interventional_rollouts"] == len(inter) * 20
    pool = np.array(RECOVERY_POOL)
    reverse = pool[:, 1] < 0
    for _, r in validation.recovery_states(table).head(12).iterrows():
        risk = fitted.risk(validation.runtime_state(r), pool).collision
        assert (risk[reverse].mean() > risk[~reverse].mean()) == reverse_collides
    # still exact: the compiled table is the CPD column variable elimination returns
    ve = VariableElimination(fitted.network)
    state = validation.runtime_state(validation.recovery_states(table).iloc[0])
    got = fitted.risk(state, pool[:3]).collision
    for k, action in enumerate(pool[:3]):
        ev = fitted.evidence(state, tuple(action))
        ref = ve.query(["v2_collision"], evidence=ev, show_progress=False).get_value(v2_collision=1)
        assert abs(got[k] - ref) <= 1e-12


def test_fit_cli_reads_interventions_and_names_a_bad_table(telemetry, table, tmp_path, capsys):
    logs = tmp_path / "run.csv"
    telemetry[telemetry["episode"] < 10].to_csv(logs, index=False)
    inter = tmp_path / "inter.csv"
    _interventions(table, reverse_collides=True, states=3).to_csv(inter, index=False)
    out = tmp_path / "m.npz"
    assert cli.main(["fit", str(logs), f"out={out}", "refine=false", f"interventions={inter}"]) == 0
    assert "forced rollouts" in capsys.readouterr().out
    assert model.RiskModel.load(out).metadata["interventional_rollouts"] > 0
    bad = tmp_path / "bad.csv"
    pd.read_csv(inter).drop(columns=["collisions"]).to_csv(bad, index=False)
    assert cli.main(["fit", str(logs), f"out={tmp_path / 'm2.npz'}", f"interventions={bad}"]) == 1
    err = capsys.readouterr().err.strip()
    assert "bad.csv lacks columns ['collisions']" in err and "\n" not in err
