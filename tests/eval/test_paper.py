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


# ------------------------------------------------------------------ every value against the tex
# The paper's table rows, quoted verbatim from crrl-paper.tex (checked against the file itself
# below when it is on this machine), and the paper.py values each row must give, in its order.
_TEX_ROWS = {
    "tab:rq1": [
        (r"Stalled time (\%) & 26.89 & 36.36 & 67.45 \\", paper.RQ1["stalled_pct"]),
        (r"Off-road time (\%) & 45.51 & 0.25 & 37.04 \\", paper.RQ1["off_road_pct"]),
        (r"Distance (m) & 36.09 & 30.45 & 16.20 \\", paper.RQ1["distance_m"]),
        (r"Reward & 92.39 & 56.56 & $-$47.95 \\", paper.RQ1["reward"]),
        (r"Collisions & 0.85 & 0.75 & 1.00 \\", paper.RQ1["collisions"]),
    ],
    "tab:rq2": [
        (r"Stalled (\%) & 26.89 & 39.56 & 36.36 & 24.79 & 67.45 & 32.54 \\", paper.RQ2["stalled_pct"]),
        (r"Off-road (\%) & 45.51 & 32.13 & 0.25 & 0.81 & 37.04 & 20.86 \\", paper.RQ2["off_road_pct"]),
        (r"Distance (m) & 36.09 & 38.75 & 30.45 & 47.68 & 16.20 & 23.73 \\", paper.RQ2["distance_m"]),
        (r"Reward & 92.39 & 50.68 & 56.56 & 98.57 & $-$47.95 & $-$4.26 \\", paper.RQ2["reward"]),
        (r"Velocity (km/h) & 4.41 & 4.77 & 3.87 & 6.05 & 2.14 & 3.17 \\", paper.RQ2["mean_speed_kmh"]),
    ],
    "tab:rq3": [
        (r"Recoveries/episode & 7.40 & 5.15 & 8.70 \\", paper.RQ3["recoveries"]),
        (r"Successful recoveries & 3.75 & 0.35 & 1.65 \\", paper.RQ3["successful_recoveries"]),
        (r"Success rate (\%) & 62.85 & 6.42 & 16.54 \\", paper.RQ3["success_rate_pct"]),
        (r"Interventions (actions) & 109.10 & 136.20 & 202.35 \\", paper.RQ3["recovery_actions"]),
        (r"Avg recovery duration (steps) & 11.67 & 14.56 & 25.05 \\", paper.RQ3["mean_recovery_duration"]),
        (r"Zero-recovery episodes & 0/20 & 9/20 & 0/20 \\",
         [(k, n) for k, n in zip(paper.RQ3["zero_recovery_episodes"], paper.RQ3_EPISODES, strict=True)]),
    ],
    "tab:zero_recovery": [
        (r"Distance (m) & 36.36 & 66.53 & +83.0\% \\", paper.ZERO_C_VS_A["distance_m"]),
        (r"Reward & 94.43 & 337.51 & +257.4\% \\", paper.ZERO_C_VS_A["reward"]),
        (r"Stalled (\%) & 30.56 & 5.11 & $-$83.3\% \\", paper.ZERO_C_VS_A["stalled_pct"]),
    ],
    "tab:d_vs_b": [
        (r"Stalled (\%) & 40.39 & 40.84 & 23.75 & 30.07 & 59.04 & 34.00 \\", paper.D_VS_B["stalled_pct"]),
        (r"Off-road (\%) & 37.49 & 27.01 & 0.00 & 0.02 & 51.26 & 28.85 \\", paper.D_VS_B["off_road_pct"]),
        (r"Distance (m) & 22.34 & 38.20 & 32.98 & 44.38 & 9.49 & 22.53 \\", paper.D_VS_B["distance_m"]),
        (r"Reward & $-$44.33 & 34.06 & $-$3.89 & 69.92 & $-$66.67 & 31.69 \\", paper.D_VS_B["reward"]),
        (r"Velocity (km/h) & 2.78 & 4.77 & 4.30 & 5.75 & 1.36 & 3.21 \\", paper.D_VS_B["mean_speed_kmh"]),
    ],
    "tab:recovery_quality": [
        (r"Recoveries/ep & 10.25 & 7.30 & 5.05 & 5.30 & 12.70 & 7.75 \\", paper.RECOVERY_QUALITY["recoveries"]),
        (r"Success rate (\%) & 30.27 & 46.89 & 1.67 & 5.65 & 31.44 & 26.27 \\",
         paper.RECOVERY_QUALITY["success_rate_pct"]),
        (r"Actions/ep & 232.65 & 131.30 & 140.75 & 142.80 & 293.80 & 164.90 \\",
         paper.RECOVERY_QUALITY["recovery_actions"]),
        (r"Avg duration (steps) & 21.07 & 15.77 & 20.52 & 16.32 & 20.72 & 19.15 \\",
         paper.RECOVERY_QUALITY["mean_recovery_duration"]),
    ],
    "tab:zero_recovery_bd": [
        (r"Distance (m) & 47.09 & 58.77 & +24.8\% \\", paper.ZERO_B_VS_D["distance_m"]),
        (r"Reward & 209.57 & 341.80 & +63.1\% \\", paper.ZERO_B_VS_D["reward"]),
        (r"Stalled (\%) & 7.73 & 6.40 & $-$17.2\% \\", paper.ZERO_B_VS_D["stalled_pct"]),
    ],
    "tab:rq5": [
        (r"Straight & +364.7\% & $-$103.70 & Negative & +27.0\% & +58.39 & Positive \\", paper.RQ5["straight"]),
        (r"Roundabout & +606.7\% & $-$48.99 & Negative & +4.7\% & +68.81 & Positive \\", paper.RQ5["roundabout"]),
        (r"T-Junction & +155.0\% & +12.69 & Positive & +31.6\% & +92.36 & Positive \\", paper.RQ5["tjunction"]),
    ],
}
_STAT_ALL = {  # tab:stat_all: columns B vs A (S, R, T), C vs B, D vs C, D vs A
    "reward": r"Reward & $-$1.14$^{**}$ & $-$0.41 & $-$0.27 & 0.73$^{*}$ & 0.45 & 0.97$^{**}$ & $-$0.12 & $-$0.11 & 0.48$^{*}$ & $-$0.47 & 0.07 & 1.01$^{***}$ \\",
    "distance_m": r"Distance & $-$0.89$^{**}$ & 0.16 & $-$0.75$^{*}$ & 1.20$^{***}$ & 0.76$^{*}$ & 1.59$^{***}$ & $-$0.04 & $-$0.15 & $-$0.11 & 0.14 & 0.73$^{*}$ & 0.57 \\",
    "mean_speed_kmh": r"Velocity & $-$0.90$^{**}$ & 0.21 & $-$0.62$^{*}$ & 1.25$^{***}$ & 0.71$^{*}$ & 1.44$^{***}$ & $-$0.00 & $-$0.10 & 0.02 & 0.20 & 0.77$^{*}$ & 0.67 \\",
    "stalled_pct": r"Stalled & 0.62 & $-$0.61 & $-$0.50$^{**}$ & $-$0.05 & 0.05 & $-$1.86$^{***}$ & 0.10 & 0.22 & 0.08 & 0.72$^{*}$ & $-$0.25 & $-$1.61$^{***}$ \\",
    "off_road_pct": r"Off-road & $-$0.30 & $-$0.33 & 0.47 & $-$0.24 & 0.33$^{*}$ & $-$1.36$^{***}$ & $-$0.23 & $-$0.33 & 0.32 & $-$0.70$^{*}$ & $-$0.30 & $-$0.26 \\",
}


def _tex_cells(line: str) -> list:
    """A LaTeX table row's value cells: floats, ``(k, n)`` for ``k/n``, ``(d, stars)`` for
    ``d$^{**}$``; words (the verdicts) are dropped."""
    import re

    cells = []
    for cell in line.rstrip("\\ ").split("&")[1:]:
        cell = cell.strip().replace("$-$", "-").replace(r"\%", "")
        if m := re.fullmatch(r"(\d+)/(\d+)", cell):
            cells.append((int(m.group(1)), int(m.group(2))))
        elif m := re.fullmatch(r"([-+]?\d+\.\d+)\$\^\{(\*+)\}\$", cell):
            cells.append((float(m.group(1)), len(m.group(2))))
        elif re.fullmatch(r"[-+]?\d+\.\d+", cell):
            cells.append(float(cell))
        else:
            assert cell.isalpha(), f"unparsed cell {cell!r} in {line!r}"
    return cells


def _flat(values) -> list:
    out = []
    for v in values:
        out += _flat(v) if isinstance(v, tuple | list) and not _is_count(v) else [v]
    return out


def _is_count(v) -> bool:
    return isinstance(v, tuple) and len(v) == 2 and isinstance(v[1], int)


def _paper_tex() -> Path | None:
    here = Path(__file__).resolve().parents[2]
    for candidate in (os.environ.get("CRRL_PAPER_TEX", ""), here / "shared" / "paper" / "crrl-paper.tex",
                      "/work/shared/paper/crrl-paper.tex"):
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    return None


def test_every_transcribed_value_is_the_tex_rows_value():
    for label, rows in _TEX_ROWS.items():
        for line, ours in rows:
            cells = [c for c in _tex_cells(line)]
            if label == "tab:zero_recovery" or label == "tab:zero_recovery_bd":
                cells = cells[:2]  # the third cell is the printed improvement (checked above)
            assert _flat(ours) == pytest.approx(_flat(cells), abs=0), (label, line)
    for metric, line in _STAT_ALL.items():
        cells = [c if isinstance(c, tuple) else (c, 0) for c in _tex_cells(line)]
        ours = [paper.COHENS_D[pair][metric][k] for pair in paper.COHENS_D for k in range(3)]
        assert list(paper.COHENS_D) == [("B", "A"), ("C", "B"), ("D", "C"), ("D", "A")]
        assert ours == cells, metric


def test_the_quoted_rows_are_the_papers_own_lines():
    tex = _paper_tex()
    if tex is None:
        pytest.skip("crrl-paper.tex is not on this machine (set CRRL_PAPER_TEX)")
    lines = {line.strip() for line in tex.read_text().splitlines()}
    quoted = [line for rows in _TEX_ROWS.values() for line, _ in rows] + list(_STAT_ALL.values())
    assert [q for q in quoted if q not in lines] == []


def test_the_papers_net_reward_charges_20_per_extra_collision():
    # tab:rq5's C vs A net reward is RQ2's reward gain less 20 (the paper's R_collision) per
    # extra collision, the collisions being RQ1's A times the printed change: all three cells
    for k, scenario in enumerate(paper.SCENARIOS):
        (a_reward, c_reward), a_coll = paper.RQ2["reward"][k], paper.RQ1["collisions"][k]
        change_pct, net = paper.RQ5[scenario][0]
        assert c_reward - a_reward - 20 * a_coll * change_pct / 100 == pytest.approx(net, abs=0.05)
    # and D vs B's net reward is its reward gain less a whole multiple of 20
    for k, scenario in enumerate(paper.SCENARIOS):
        b_reward, d_reward = paper.D_VS_B["reward"][k]
        charge = (d_reward - b_reward - paper.RQ5[scenario][1][1]) / 20
        assert charge == pytest.approx(round(charge, 2), abs=1e-6) and charge > 0


def test_our_net_reward_is_compared_with_the_papers_collision_charged_one():
    data = [{"scenario": "tjunction", "c_vs_a_collision_delta_pct": 100.0, "c_vs_a_net_reward": 10.0,
             "c_vs_a_net_reward_charged": -10.0, "d_vs_b_collision_delta_pct": 50.0,
             "d_vs_b_net_reward": 30.0, "d_vs_b_net_reward_charged": 20.0}]
    rows = paper.comparison_rows([_table("rq5_collision_tradeoff", data)], ["tjunction"])
    net = rows[rows["metric"] == "reward"].set_index("quantity")
    assert net.loc["C vs A net reward", "ours"] == pytest.approx(-10.0)  # 10 - 20 x 1 extra
    assert net.loc["C vs A net reward", "agrees"] == "no"  # the paper's +12.69
    assert net.loc["D vs B net reward", "ours"] == pytest.approx(20.0)


def test_the_rq5_table_charges_20_per_extra_collision_like_the_paper():
    from crrl_mj.eval.tables import rq5_collision_tradeoff

    episodes = pd.DataFrame([
        {"condition": c, "scenario": "straight", "episode": e, "reward": r, "collisions": n}
        for c, r, n in (("A", 100.0, 1.0), ("C", 130.0, 3.0)) for e in range(2)])
    table = rq5_collision_tradeoff(episodes).data.iloc[0]
    assert table["c_vs_a_net_reward"] == pytest.approx(30.0)  # the plain difference, kept
    assert table["c_vs_a_net_reward_charged"] == pytest.approx(30.0 - 20 * 2)


def test_zero_recovery_episodes_compare_as_a_share_of_the_episodes():
    # the paper: 9 of 20 roundabout episodes; ours pooled over 3 seeds: 27 of 60 is the same share
    data = [{"metric": "zero_recovery_episodes", "roundabout": 27},
            {"metric": "episodes", "roundabout": 60}]
    rows = paper.comparison_rows([_table("rq3_recovery_utilisation", data)], ["roundabout"])
    hit = rows[rows["metric"] == "zero_recovery_episodes"].iloc[0]
    assert hit["quantity"] == "share of episodes %"
    assert (hit["ours"], hit["paper"]) == (pytest.approx(45.0), pytest.approx(45.0))
