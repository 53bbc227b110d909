"""Our tables beside the paper's: the transcribed numbers hang together, the signs are compared
the right way round, and the report carries the comparison."""

from __future__ import annotations

import math
import os
import subprocess
from pathlib import Path

import pandas as pd
import pytest
from test_report import EPISODES, synthetic_episodes

from crrl_mj.eval import paper
from crrl_mj.eval.report import build_report
from crrl_mj.eval.tables import Table


def test_the_transcription_agrees_with_itself_across_the_papers_tables():
    # RQ1's condition A is RQ2's A column; the zero-recovery table's improvements are the
    # printed percentages; RQ3's zero-recovery count is the 9/20 of the text.
    for metric, per_scenario in paper.RQ2.items():
        if metric in paper.RQ1:
            assert [a for a, _ in per_scenario] == list(paper.RQ1[metric])
    for (first, second), printed in zip(paper.ZERO_C_VS_A.values(), (83.0, 257.4, -83.3), strict=True):
        assert 100 * (second - first) / abs(first) == pytest.approx(printed, abs=0.06)
    for (first, second), printed in zip(paper.ZERO_B_VS_D.values(), (24.8, 63.1, -17.2), strict=True):
        assert 100 * (second - first) / abs(first) == pytest.approx(printed, abs=0.06)
    assert paper.RQ3["zero_recovery_episodes"] == (0, 9, 0)
    # the paper's d follows the raw (first - second) convention: at the T-junction C stalls
    # 32.54 % (its RQ2 table), B 59.04 % (its D-vs-B table), and C-vs-B's stalled d is negative
    assert paper.COHENS_D[("C", "B")]["stalled_pct"][2] == (-1.86, 3)


def _table(name, data):
    return Table(name, name, pd.DataFrame(data), pd.DataFrame(data))


def test_a_difference_agrees_only_when_its_sign_is_the_papers():
    # C vs A on the T-junction: paper distance 16.20 -> 23.73 (up), stalled 67.45 -> 32.54 (down)
    data = [{"metric": "distance_m", "tjunction_A": 10.0, "tjunction_C": 20.0},
            {"metric": "stalled_pct", "tjunction_A": 10.0, "tjunction_C": 30.0},
            {"metric": "off_road_pct", "tjunction_A": 5.0, "tjunction_C": 5.0}]
    rows = paper.comparison_rows([_table("rq2_c_vs_a", data)], ["tjunction"])
    diff = rows[rows["quantity"] == "C - A"].set_index("metric")
    assert diff.loc["distance_m", "agrees"] == "yes"
    assert diff.loc["stalled_pct", "agrees"] == "no"
    assert diff.loc["off_road_pct", "agrees"] == ""  # no change on our side: no sign to compare
    assert diff.loc["distance_m", "paper"] == pytest.approx(23.73 - 16.20)
    summary = paper.agreement_summary(rows).set_index("table")
    # reward and velocity are missing from our table: they are not counted either way
    assert (summary.loc["rq2_c_vs_a", "compared"], summary.loc["rq2_c_vs_a", "agree"]) == (2, 1)


def test_an_effect_size_is_compared_only_where_one_side_is_significant():
    # paper, C vs B at the T-junction: reward d 0.97 (**), D vs C straight reward -0.12 (n.s.)
    data = [{"metric": "reward", "C_vs_B_tjunction_d": -0.5, "C_vs_B_tjunction_p": 0.01,
             "D_vs_C_straight_d": 0.3, "D_vs_C_straight_p": 0.4}]
    rows = paper.comparison_rows([_table("cohens_d", data)], ["straight", "tjunction"])
    rows = rows[rows["metric"] == "reward"].set_index(["quantity", "scenario"])
    assert rows.loc[("d C vs B", "tjunction"), "agrees"] == "no"  # opposite sign, both significant
    assert rows.loc[("d D vs C", "straight"), "agrees"] == ""  # neither side significant
    assert math.isnan(rows.loc[("d B vs A", "straight"), "ours"])  # not in our table


def test_the_report_puts_our_numbers_beside_the_papers(tmp_path):
    episodes = synthetic_episodes()
    result = build_report(tmp_path, episodes, config={"conditions": ["A", "B", "C", "D"]})
    beside = pd.read_csv(tmp_path / "tables" / "beside_paper.csv")
    assert set(beside["table"]) == set(paper.PAPER_TABLES)
    # our side of RQ1 is the mean of condition A's V2 episodes
    a = episodes[(episodes["condition"] == "A") & (episodes["vehicle"] == "v2")
                 & (episodes["scenario"] == "tjunction")]
    hit = beside[(beside["table"] == "rq1_baseline") & (beside["scenario"] == "tjunction")
                 & (beside["metric"] == "distance_m")]
    assert hit["ours"].iloc[0] == pytest.approx(a["distance_m"].mean())
    assert hit["paper"].iloc[0] == pytest.approx(16.20)
    text = result.report_path.read_text()
    assert "## Beside the paper" in text and "tab:stat_all" in text


def test_a_diverged_episode_is_left_out_of_every_condition_and_reported(tmp_path):
    episodes = synthetic_episodes()
    blown = ((episodes["condition"] == "C") & (episodes["scenario"] == "roundabout")
             & (episodes["episode"] == 2) & (episodes["vehicle"] == "v1"))
    episodes.loc[blown, "diverged"] = True  # V1's physics broke: the world's episode is invalid
    result = build_report(tmp_path, episodes, config={"conditions": ["A", "B", "C", "D"]})
    assert result.excluded[["condition", "scenario", "episode"]].values.tolist() == [
        ["C", "roundabout", 2]]
    stats = result.statistics
    n = stats[(stats["scenario"] == "roundabout")]["n_first"]
    assert set(n) == {EPISODES - 1}  # dropped from A, B, C and D alike, pairs kept
    assert set(stats[stats["scenario"] == "straight"]["n_first"]) == {EPISODES}
    assert "## Excluded episodes" in result.report_path.read_text()


@pytest.mark.parametrize("env, message", [
    ({"STAGE": "bogus"}, "error: STAGE=bogus: expected all, train, eval or report"),
    ({"EPISODES": "many"}, "error: EPISODES=many: expected a positive integer"),
])
def test_the_experiment_script_refuses_bad_settings_in_one_line(tmp_path, env, message):
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "paper_experiment.sh"
    result = subprocess.run(["bash", str(script)], capture_output=True, text=True, timeout=60,
                            env={**os.environ, **env, "OUT": str(tmp_path / "t"),
                                 "EVAL_OUT": str(tmp_path / "e")})
    assert result.returncode == 1
    assert result.stderr.strip() == message
    assert not (tmp_path / "t").exists() and not (tmp_path / "e").exists()  # nothing written
