"""The report builder on synthetic per-episode metrics: every table (md + csv), plot and
report.md, with values that can be recomputed from the input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from crrl_mj.eval.conditions import PAPER_CONDITIONS
from crrl_mj.eval.metrics import METRICS
from crrl_mj.eval.report import build_report
from crrl_mj.eval.stats import cohens_d

SCENARIOS = ("straight", "roundabout", "tjunction")
EPISODES = 8
TABLES = ("rq1_baseline", "rq2_c_vs_a", "rq3_recovery_utilisation", "zero_recovery_c_vs_a",
          "d_vs_b", "recovery_quality_b_vs_d", "zero_recovery_b_vs_d", "rq5_collision_tradeoff",
          "cohens_d", "cohens_d_holm", "statistics", "summary")
PLOTS = ("reward_violins", "c_vs_b_boxplots", "d_vs_c_boxplots", "four_condition_bars",
         "tjunction_deep_dive")


def synthetic_episodes(seed: int = 0) -> pd.DataFrame:
    """4 conditions x 3 scenarios x EPISODES, both vehicles; later conditions drive better."""
    rng = np.random.default_rng(seed)
    rows = []
    for ci, condition in enumerate(PAPER_CONDITIONS):
        for scenario in SCENARIOS:
            for episode in range(EPISODES):
                for vehicle in ("v1", "v2"):
                    recoveries = 0 if condition == "A" else int(rng.integers(0, 4))
                    if condition in ("C", "D") and episode < 3:
                        recoveries = 0  # some zero-recovery episodes
                    successes = int(rng.integers(0, recoveries + 1)) if recoveries else 0
                    row = {
                        "condition": condition, "scenario": scenario, "episode": episode,
                        "seed": 1000 + episode, "vehicle": vehicle, "steps": 500,
                        "stalled_pct": float(rng.uniform(20, 60) - 5 * ci),
                        "off_road_pct": float(rng.uniform(0, 40)),
                        "distance_m": float(rng.normal(30 + 5 * ci, 5)),
                        "reward": float(rng.normal(10 * ci, 20)),
                        "mean_speed_kmh": float(rng.uniform(2, 6) + 0.5 * ci),
                        "collisions": int(rng.integers(0, 3)),
                        "collision_steps": int(rng.integers(0, 6)),
                        "longest_contact": int(rng.integers(0, 6)),
                        "respawns": int(rng.integers(0, 2)),
                        "recoveries": recoveries,
                        "successful_recoveries": successes,
                        "timeouts": recoveries - successes,
                        "interrupted": 0,
                        "success_rate_pct": 100.0 * successes / recoveries if recoveries else np.nan,
                        "recovery_actions": 12 * recoveries,
                        "recovering_steps": 12 * recoveries,
                        "reverse_actions": 4 * recoveries,
                        "mean_recovery_duration": float(rng.uniform(5, 30)) if recoveries else np.nan,
                        "zero_recovery": recoveries == 0,
                        "max_speed_kmh": float(rng.uniform(20, 40)),
                        "diverged": False,
                    }
                    # derived, no draw: the other columns keep their values
                    row["driving_reward"] = row["reward"] - 1.5 * recoveries
                    row["failed_recoveries"] = recoveries - successes + row["respawns"]
                    attempts = successes + row["failed_recoveries"]
                    row["success_rate_incl_respawns_pct"] = 100.0 * successes / attempts if attempts else np.nan
                    rows.append(row)
    return pd.DataFrame(rows)


CONFIG = {"conditions": list(PAPER_CONDITIONS), "scenarios": list(SCENARIOS), "episodes": EPISODES,
          "pretrained": None, "causal_trained": None, "risk_model": None}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("report")
    episodes = synthetic_episodes()
    result = build_report(run_dir, episodes, config=CONFIG, versions_used={"python": "3.x"},
                          timing={"episodes_wall_s": 1.5})
    return run_dir, episodes, result


def test_every_table_plot_and_report_is_written(built) -> None:
    run_dir, _, result = built
    for name in TABLES:
        for ext in ("md", "csv"):
            path = run_dir / "tables" / f"{name}.{ext}"
            assert path.is_file() and path.stat().st_size > 0, path
    for name in PLOTS:
        path = run_dir / "plots" / f"{name}.png"
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    assert result.skipped == []
    report = (run_dir / "report.md").read_text()
    for name in TABLES:
        assert f"tables/{name}.csv" in report
    for name in PLOTS:
        assert f"plots/{name}.png" in report
    assert "## Config" in report and "## Versions" in report and "episodes_wall_s" in report


def _v2(episodes: pd.DataFrame, condition: str, scenario: str) -> pd.DataFrame:
    return episodes[(episodes["vehicle"] == "v2") & (episodes["condition"] == condition)
                    & (episodes["scenario"] == scenario)]


def test_rq1_values_are_v2_means(built) -> None:
    run_dir, episodes, _ = built
    table = pd.read_csv(run_dir / "tables" / "rq1_baseline.csv").set_index("metric")
    for scenario in SCENARIOS:
        group = _v2(episodes, "A", scenario)
        assert table.loc["stalled_pct", scenario] == pytest.approx(group["stalled_pct"].mean())
        assert table.loc["collisions", scenario] == pytest.approx(group["collisions"].mean())
    md = (run_dir / "tables" / "rq1_baseline.md").read_text()
    assert "| Stalled (%) |" in md and "T-Junction" in md


def test_zero_recovery_table_pairs_a_with_cs_zero_episodes(built) -> None:
    run_dir, episodes, _ = built
    table = pd.read_csv(run_dir / "tables" / "zero_recovery_c_vs_a.csv")
    row = table[(table["scenario"] == "roundabout") & (table["metric"] == "reward")].iloc[0]
    c = _v2(episodes, "C", "roundabout")
    zero = set(c[c["zero_recovery"]]["episode"])
    a = _v2(episodes, "A", "roundabout")
    assert row["episodes"] == len(zero)
    assert row["A"] == pytest.approx(a[a["episode"].isin(zero)]["reward"].mean())
    assert row["C"] == pytest.approx(c[c["zero_recovery"]]["reward"].mean())
    assert row["improvement_pct"] == pytest.approx(100 * (row["C"] - row["A"]) / abs(row["A"]))


def test_rq3_success_rate_averages_episodes_with_recoveries(built) -> None:
    run_dir, episodes, _ = built
    table = pd.read_csv(run_dir / "tables" / "rq3_recovery_utilisation.csv").set_index("metric")
    c = _v2(episodes, "C", "tjunction")
    assert table.loc["success_rate_pct", "tjunction"] == pytest.approx(c["success_rate_pct"].mean())
    assert table.loc["zero_recovery_episodes", "tjunction"] == c["zero_recovery"].sum()
    assert f"{int(c['zero_recovery'].sum())}/{EPISODES}" in (
        run_dir / "tables" / "rq3_recovery_utilisation.md").read_text()


def test_collision_tradeoff(built) -> None:
    run_dir, episodes, _ = built
    table = pd.read_csv(run_dir / "tables" / "rq5_collision_tradeoff.csv").set_index("scenario")
    for scenario in SCENARIOS:
        c, a = _v2(episodes, "C", scenario), _v2(episodes, "A", scenario)
        net = c["reward"].mean() - a["reward"].mean()
        assert table.loc[scenario, "c_vs_a_net_reward"] == pytest.approx(net)
        delta = 100 * (c["collisions"].mean() - a["collisions"].mean()) / a["collisions"].mean()
        assert table.loc[scenario, "c_vs_a_collision_delta_pct"] == pytest.approx(delta)
        # the paper's net reward (and its verdict): -20 more per extra collision per episode
        charged = net - 20 * (c["collisions"].mean() - a["collisions"].mean())
        assert table.loc[scenario, "c_vs_a_net_reward_charged"] == pytest.approx(charged)
        assert table.loc[scenario, "c_vs_a_verdict"] == ("Positive" if charged > 0 else "Negative")


def test_cohens_d_table_matches_statistics(built) -> None:
    run_dir, episodes, result = built
    d_table = pd.read_csv(run_dir / "tables" / "cohens_d.csv").set_index("metric")
    c, b = _v2(episodes, "C", "tjunction"), _v2(episodes, "B", "tjunction")
    expected = cohens_d(c["distance_m"], b["distance_m"])
    assert d_table.loc["distance_m", "C_vs_B_tjunction_d"] == pytest.approx(expected)
    stats = pd.read_csv(run_dir / "tables" / "statistics.csv")
    assert len(stats) == 4 * 3 * 6  # comparisons x scenarios x core metrics
    assert {"p_value", "stars", "p_holm", "stars_holm", "cohens_d"} <= set(stats.columns)
    assert (stats["p_holm"] >= stats["p_value"] - 1e-12).all()
    md = (run_dir / "tables" / "cohens_d.md").read_text()
    assert "Sig. count" in md and "C vs B T-Junction" in md


def test_missing_conditions_skip_tables_with_a_note(tmp_path: Path) -> None:
    episodes = synthetic_episodes()
    only_a = episodes[episodes["condition"] == "A"]
    result = build_report(tmp_path, only_a, config={**CONFIG, "conditions": ["A"]},
                          versions_used={})
    assert (tmp_path / "tables" / "rq1_baseline.csv").is_file()
    assert not (tmp_path / "tables" / "rq2_c_vs_a.csv").exists()
    assert not (tmp_path / "plots" / "c_vs_b_boxplots.png").exists()
    assert any("rq2_c_vs_a" in s for s in result.skipped)
    assert "## Not produced" in (tmp_path / "report.md").read_text()


def test_summary_covers_every_metric(built) -> None:
    run_dir, episodes, _ = built
    summary = pd.read_csv(run_dir / "tables" / "summary.csv")
    assert set(summary["metric"]) == set(METRICS)
    row = summary[(summary["condition"] == "D") & (summary["scenario"] == "straight")
                  & (summary["metric"] == "reward")].iloc[0]
    group = _v2(episodes, "D", "straight")
    assert row["mean"] == pytest.approx(group["reward"].mean())
    assert row["std"] == pytest.approx(group["reward"].std(ddof=1))
    assert not math.isnan(row["median"])


def test_premise_table_gives_each_condition_its_stalled_share(built) -> None:
    run_dir, episodes, _ = built
    premise = pd.read_csv(run_dir / "tables" / "premise.csv")
    assert list(premise.columns) == ["condition", "scenario", "episodes", "stalled_share", "distance_m",
                                     "collisions", "respawns"]
    assert len(premise) == 4 * 3
    row = premise[(premise["condition"] == "A") & (premise["scenario"] == "straight")].iloc[0]
    group = _v2(episodes, "A", "straight")
    assert row["stalled_share"] == pytest.approx(group["stalled_pct"].mean() / 100.0)
    assert row["respawns"] == pytest.approx(group["respawns"].mean())
    assert row["episodes"] == len(group)
