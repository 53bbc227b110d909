"""The paper's result tables, built from per-episode metrics, written as Markdown and CSV.

Every builder takes the per-episode frame of the evaluated vehicle (columns ``condition``,
``scenario``, ``episode`` and the metrics of :mod:`crrl_mj.eval.metrics`) and returns a
:class:`Table`, or ``None`` when a condition it needs was not run. Cells are means over the
episodes of a condition and scenario (NaN-aware: e.g. the success rate averages the episodes
that had a recovery). The CSV holds the numbers; the Markdown the same table formatted like
the paper (two decimals, ``k/n`` counts, significance stars).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .conditions import COMPARISONS, SCENARIO_LABELS
from .metrics import CORE_METRICS, METRICS
from .stats import STAR_LEVELS, stars

NA = "n/a"


@dataclass
class Table:
    """A result table: numbers for the CSV, formatted strings for the Markdown."""

    name: str
    """File stem: ``<name>.md`` and ``<name>.csv``."""
    title: str
    data: pd.DataFrame
    display: pd.DataFrame
    notes: list[str] = field(default_factory=list)

    def markdown(self, heading: str = "##") -> str:
        lines = [f"{heading} {self.title}", "", to_markdown(self.display)]
        if self.notes:
            lines += ["", *(f"_{note}_" for note in self.notes)]
        return "\n".join(lines) + "\n"

    def write(self, folder: str | Path) -> tuple[Path, Path]:
        """Write ``<name>.md`` and ``<name>.csv`` into ``folder``; returns both paths."""
        folder = Path(folder)
        md, csv = folder / f"{self.name}.md", folder / f"{self.name}.csv"
        md.write_text(self.markdown("#"))
        self.data.to_csv(csv, index=False)
        return md, csv


def to_markdown(frame: pd.DataFrame) -> str:
    """A GitHub Markdown table of ``frame`` (all cells as given, ``|`` escaped)."""
    def cell(value) -> str:
        return str(value).replace("|", "\\|").replace("\n", " ")

    header = [cell(c) for c in frame.columns]
    lines = ["| " + " | ".join(header) + " |",
             "|" + "|".join(":---" if i == 0 else "---:" for i in range(len(header))) + "|"]
    for row in frame.itertuples(index=False):
        lines.append("| " + " | ".join(cell(v) for v in row) + " |")
    return "\n".join(lines)


def fmt(value, digits: int = 2) -> str:
    """Two decimals, ``n/a`` for NaN/None, minus sign kept."""
    if value is None:
        return NA
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    try:
        x = float(value)
    except (TypeError, ValueError):
        return str(value)
    if not math.isfinite(x):
        return NA if math.isnan(x) else ("+inf" if x > 0 else "-inf")
    return f"{x:.{digits}f}"


def fmt_pct_change(value) -> str:
    text = fmt(value, 1)
    return text if text == NA or text.startswith("-") else f"+{text}"


def scenario_label(scenario: str) -> str:
    return SCENARIO_LABELS.get(scenario, scenario)


# ----------------------------------------------------------------------------- helpers
def _group(episodes: pd.DataFrame, condition: str, scenario: str) -> pd.DataFrame:
    return episodes[(episodes["condition"] == condition) & (episodes["scenario"] == scenario)]


def _mean(frame: pd.DataFrame, metric: str) -> float:
    if metric not in frame:  # an episodes.csv written before the metric existed
        return float("nan")
    values = pd.to_numeric(frame[metric], errors="coerce").to_numpy(np.float64)
    values = values[np.isfinite(values)]
    return float(values.mean()) if len(values) else float("nan")


def _has(episodes: pd.DataFrame, *conditions: str) -> bool:
    present = set(episodes["condition"])
    return all(c in present for c in conditions)


def _scenarios(episodes: pd.DataFrame, scenarios: Sequence[str] | None) -> list[str]:
    return list(scenarios) if scenarios is not None else list(dict.fromkeys(episodes["scenario"]))


def pct_change(new: float, old: float) -> float:
    """``100 * (new - old) / |old|``; NaN when ``old`` is 0 or NaN."""
    if not (math.isfinite(new) and math.isfinite(old)) or old == 0:
        return float("nan")
    return 100.0 * (new - old) / abs(old)


_PAPER_ROWS = {
    "stalled_pct": "Stalled (%)",
    "off_road_pct": "Off-road (%)",
    "distance_m": "Distance (m)",
    "reward": "Reward",
    "driving_reward": "Reward without recovery terms",
    "mean_speed_kmh": "Velocity (km/h)",
    "collisions": "Collisions",
}


def _metric_rows_table(episodes, condition: str, metrics, scenarios, name, title, notes=()):
    data_rows, display_rows = [], []
    for metric in metrics:
        row = {"metric": metric}
        shown = {"Metric": _PAPER_ROWS.get(metric, METRICS[metric].title)}
        for scenario in scenarios:
            value = _mean(_group(episodes, condition, scenario), metric)
            row[scenario] = value
            shown[scenario_label(scenario)] = fmt(value)
        data_rows.append(row)
        display_rows.append(shown)
    return Table(name, title, pd.DataFrame(data_rows), pd.DataFrame(display_rows), list(notes))


def _side_by_side(episodes, first: str, second: str, metrics, scenarios, name, title, notes=()):
    """Rows = metrics, columns = scenario x (first, second): the paper's RQ2 / D-vs-B shape."""
    data_rows, display_rows = [], []
    for metric in metrics:
        row = {"metric": metric}
        shown = {"Metric": _PAPER_ROWS.get(metric, METRICS[metric].title)}
        for scenario in scenarios:
            for condition in (first, second):
                value = _mean(_group(episodes, condition, scenario), metric)
                row[f"{scenario}_{condition}"] = value
                shown[f"{scenario_label(scenario)} {condition}"] = fmt(value)
        data_rows.append(row)
        display_rows.append(shown)
    return Table(name, title, pd.DataFrame(data_rows), pd.DataFrame(display_rows), list(notes))


# ----------------------------------------------------------------------------- the tables
def rq1_baseline(episodes: pd.DataFrame, scenarios=None) -> Table | None:
    """Condition A per scenario: stalled, off-road, distance, reward, collisions."""
    if not _has(episodes, "A"):
        return None
    return _metric_rows_table(
        episodes, "A",
        ("stalled_pct", "off_road_pct", "distance_m", "reward", "collisions"),
        _scenarios(episodes, scenarios), "rq1_baseline",
        "RQ1: Condition A baseline performance (pretrained PPO, no recovery)",
    )


def rq2_c_vs_a(episodes: pd.DataFrame, scenarios=None) -> Table | None:
    if not _has(episodes, "A", "C"):
        return None
    return _side_by_side(
        episodes, "A", "C",
        ("stalled_pct", "off_road_pct", "distance_m", "reward", "driving_reward", "mean_speed_kmh"),
        _scenarios(episodes, scenarios), "rq2_c_vs_a",
        "RQ2: Hybrid system effectiveness, Condition C vs Condition A",
    )


def d_vs_b(episodes: pd.DataFrame, scenarios=None) -> Table | None:
    if not _has(episodes, "B", "D"):
        return None
    return _side_by_side(
        episodes, "B", "D",
        ("stalled_pct", "off_road_pct", "distance_m", "reward", "driving_reward", "mean_speed_kmh"),
        _scenarios(episodes, scenarios), "d_vs_b",
        "Full system (D) vs heuristic-only (B)",
    )


def rq3_recovery_utilisation(episodes: pd.DataFrame, scenarios=None) -> Table | None:
    """Condition C: recoveries, successes, success rate, actions, duration, zero-recovery k/n."""
    if not _has(episodes, "C"):
        return None
    scenarios = _scenarios(episodes, scenarios)
    rows = [
        ("recoveries", "Recoveries/episode"),
        ("successful_recoveries", "Successful recoveries"),
        ("success_rate_pct", "Success rate (%)"),
        ("respawns", "Respawns/episode"),
        ("success_rate_incl_respawns_pct", "Success rate, respawn = failure (%)"),
        ("recovery_actions", "Interventions (actions)"),
        ("mean_recovery_duration", "Avg recovery duration (steps)"),
    ]
    data_rows, display_rows = [], []
    for metric, label in rows:
        row, shown = {"metric": metric}, {"Metric": label}
        for scenario in scenarios:
            value = _mean(_group(episodes, "C", scenario), metric)
            row[scenario], shown[scenario_label(scenario)] = value, fmt(value)
        data_rows.append(row)
        display_rows.append(shown)
    zero, total = {"metric": "zero_recovery_episodes"}, {"metric": "episodes"}
    shown = {"Metric": "Zero-recovery episodes"}
    for scenario in scenarios:
        group = _group(episodes, "C", scenario)
        k, n = int(group["zero_recovery"].astype(bool).sum()), len(group)
        zero[scenario], total[scenario] = k, n
        shown[scenario_label(scenario)] = f"{k}/{n}"
    data_rows += [zero, total]
    display_rows.append(shown)
    return Table(
        "rq3_recovery_utilisation", "RQ3: Recovery module utilisation (Condition C)",
        pd.DataFrame(data_rows), pd.DataFrame(display_rows),
        ["Success rate and duration average the episodes that had (finished) recoveries."],
    )


def recovery_quality_b_vs_d(episodes: pd.DataFrame, scenarios=None) -> Table | None:
    if not _has(episodes, "B", "D"):
        return None
    table = _side_by_side(
        episodes, "B", "D",
        ("recoveries", "success_rate_pct", "respawns", "success_rate_incl_respawns_pct",
         "recovery_actions", "mean_recovery_duration"),
        _scenarios(episodes, scenarios), "recovery_quality_b_vs_d",
        "Recovery quality: heuristic cycling (B) vs causal risk-ranked (D)",
    )
    labels = {"Recoveries/episode": "Recoveries/ep", "Success rate (%)": "Success rate (%)",
              "Recovery actions": "Actions/ep", "Avg recovery duration (steps)": "Avg duration (steps)"}
    table.display["Metric"] = [labels.get(m, m) for m in table.display["Metric"]]
    return table


_ZERO_METRICS = (("distance_m", "Distance (m)"), ("reward", "Reward"), ("stalled_pct", "Stalled (%)"))


def zero_recovery_c_vs_a(episodes: pd.DataFrame, scenarios=None) -> Table | None:
    """C's zero-recovery episodes vs A on the *same* episodes (paired by episode seed)."""
    if not _has(episodes, "A", "C"):
        return None
    data_rows, display_rows = [], []
    for scenario in _scenarios(episodes, scenarios):
        c = _group(episodes, "C", scenario)
        c_zero = c[c["zero_recovery"].astype(bool)]
        a = _group(episodes, "A", scenario)
        a_paired = a[a["episode"].isin(set(c_zero["episode"]))]
        for metric, label in _ZERO_METRICS:
            va, vc = _mean(a_paired, metric), _mean(c_zero, metric)
            change = pct_change(vc, va)
            data_rows.append({"scenario": scenario, "metric": metric, "A": va, "C": vc,
                              "improvement_pct": change, "episodes": len(c_zero),
                              "episodes_total": len(c)})
            display_rows.append({"Scenario": scenario_label(scenario), "Metric": label,
                                 "A (no recovery)": fmt(va), "C (0 used)": fmt(vc),
                                 "Improvement": fmt_pct_change(change) + ("%" if math.isfinite(change) else ""),
                                 "Episodes": f"{len(c_zero)}/{len(c)}"})
    return Table(
        "zero_recovery_c_vs_a", "Zero-recovery episodes: C (no recovery used) vs A",
        pd.DataFrame(data_rows), pd.DataFrame(display_rows),
        ["A is averaged over the same episodes (same seeds, same start) as C's zero-recovery "
         "episodes; n/a where C had none."],
    )


def zero_recovery_b_vs_d(episodes: pd.DataFrame, scenarios=None) -> Table | None:
    """B's zero-recovery episodes vs D's zero-recovery episodes (each its own set)."""
    if not _has(episodes, "B", "D"):
        return None
    data_rows, display_rows = [], []
    for scenario in _scenarios(episodes, scenarios):
        b, d = _group(episodes, "B", scenario), _group(episodes, "D", scenario)
        b0, d0 = b[b["zero_recovery"].astype(bool)], d[d["zero_recovery"].astype(bool)]
        for metric, label in _ZERO_METRICS:
            vb, vd = _mean(b0, metric), _mean(d0, metric)
            change = pct_change(vd, vb)
            data_rows.append({"scenario": scenario, "metric": metric, "B": vb, "D": vd,
                              "improvement_pct": change, "episodes_B": len(b0),
                              "episodes_D": len(d0), "episodes_total": len(b)})
            display_rows.append({"Scenario": scenario_label(scenario), "Metric": label,
                                 "B (0 recovery)": fmt(vb), "D (0 recovery)": fmt(vd),
                                 "Improvement": fmt_pct_change(change) + ("%" if math.isfinite(change) else ""),
                                 "Episodes B / D": f"{len(b0)}/{len(b)} / {len(d0)}/{len(d)}"})
    return Table(
        "zero_recovery_b_vs_d", "Zero-recovery episodes: B vs D (differences are policy weights only)",
        pd.DataFrame(data_rows), pd.DataFrame(display_rows),
        ["Each condition averages its own zero-recovery episodes; n/a where it had none."],
    )


PAPER_COLLISION_CHARGE = -20.0
"""The paper's ``R_collision`` (-20 per collision): its RQ5 "net reward" is the difference of
mean episode rewards plus this charge per extra collision per episode (every cell of its
tab:rq5 satisfies it, e.g. C vs A T-junction: 43.69 - 20 x 1.55 = 12.69)."""


def rq5_collision_tradeoff(episodes: pd.DataFrame, scenarios=None) -> Table | None:
    """Collision change (%) and net reward for C vs A and D vs B: the plain difference of mean
    rewards (``*_net_reward``) and the paper's collision-charged one (``*_net_reward_charged``,
    :data:`PAPER_COLLISION_CHARGE` per extra collision), whose sign is the verdict."""
    pairs = [p for p in (("C", "A"), ("D", "B")) if _has(episodes, *p)]
    if not pairs:
        return None
    data_rows, display_rows = [], []
    for scenario in _scenarios(episodes, scenarios):
        row, shown = {"scenario": scenario}, {"Scenario": scenario_label(scenario)}
        for new, old in pairs:
            g_new, g_old = _group(episodes, new, scenario), _group(episodes, old, scenario)
            c_new, c_old = _mean(g_new, "collisions"), _mean(g_old, "collisions")
            delta = pct_change(c_new, c_old)
            net = _mean(g_new, "reward") - _mean(g_old, "reward")
            charged = net + PAPER_COLLISION_CHARGE * (c_new - c_old)
            verdict = NA if not math.isfinite(charged) else (
                "Positive" if charged > 0 else "Negative" if charged < 0 else "Neutral")
            key = f"{new.lower()}_vs_{old.lower()}"
            row.update({f"{key}_collisions_{new}": c_new, f"{key}_collisions_{old}": c_old,
                        f"{key}_collision_delta_pct": delta, f"{key}_net_reward": net,
                        f"{key}_net_reward_charged": charged, f"{key}_verdict": verdict})
            shown[f"{new} vs {old} collision Δ"] = (
                fmt_pct_change(delta) + "%" if math.isfinite(delta) else NA)
            shown[f"{new} vs {old} reward Δ"] = fmt_pct_change(net) if math.isfinite(net) else NA
            shown[f"{new} vs {old} net reward"] = (fmt_pct_change(charged) if math.isfinite(charged)
                                                   else NA)
            shown[f"{new} vs {old} verdict"] = verdict
        data_rows.append(row)
        display_rows.append(shown)
    return Table(
        "rq5_collision_tradeoff", "RQ5: Collision analysis and net reward trade-off",
        pd.DataFrame(data_rows), pd.DataFrame(display_rows),
        ["Collision Δ: change of mean collisions per episode (n/a where the baseline had no "
         "collisions); reward Δ: difference of mean episode rewards; net reward: the paper's, the "
         f"reward Δ plus {PAPER_COLLISION_CHARGE:g} per extra collision per episode (our reward "
         "already charges each collision onset, so this counts it twice, as the paper does); "
         "verdict: the net reward's sign."],
    )


def statistics_table(stats: pd.DataFrame) -> Table:
    """The long statistics table: every comparison x scenario x metric test."""
    display = pd.DataFrame({
        "Comparison": stats["comparison"],
        "Scenario": [scenario_label(s) for s in stats["scenario"]],
        "Metric": [_PAPER_ROWS.get(m, METRICS[m].title) if m in METRICS else m for m in stats["metric"]],
        "Mean first": [fmt(v) for v in stats["mean_first"]],
        "Mean second": [fmt(v) for v in stats["mean_second"]],
        "U": [fmt(v, 1) for v in stats["u_statistic"]],
        "p": [_fmt_p(v) for v in stats["p_value"]],
        "Sig.": stats["stars"],
        "p (Holm)": [_fmt_p(v) for v in stats["p_holm"]],
        "Sig. (Holm)": stats["stars_holm"],
        "Cohen's d": [fmt(v) for v in stats["cohens_d"]],
    })
    return Table(
        "statistics", "Pairwise statistics: Mann-Whitney U (two-sided), Holm-corrected p, Cohen's d",
        stats.copy(), display,
        [_stars_note(), "Cohen's d = (mean first - mean second) / pooled sd."],
    )


def _fmt_p(p) -> str:
    if p is None or not np.isfinite(p):
        return NA
    return f"{p:.4f}" if p >= 0.0001 else f"{p:.1e}"


def _stars_note() -> str:
    return "Stars: " + ", ".join(f"{mark} p < {level}" for level, mark in reversed(STAR_LEVELS)) + "."


def cohens_d_table(stats: pd.DataFrame, *, holm_corrected: bool = False,
                   metrics: Sequence[str] = CORE_METRICS) -> Table:
    """The paper's effect-size table: rows metrics, columns comparison x scenario, ``d`` with
    stars (from raw p, or from Holm-corrected p), and a significance count row."""
    star_col = "stars_holm" if holm_corrected else "stars"
    columns: list[tuple[str, str]] = []
    for first, second in COMPARISONS:
        for scenario in dict.fromkeys(stats["scenario"]):
            if ((stats["first"] == first) & (stats["second"] == second) & (stats["scenario"] == scenario)).any():
                columns.append((f"{first} vs {second}", scenario))
    data_rows, display_rows = [], []
    for metric in metrics:
        if metric not in set(stats["metric"]):
            continue
        row = {"metric": metric}
        shown = {"Metric": _PAPER_ROWS.get(metric, metric).split(" (")[0]}
        for comparison, scenario in columns:
            hit = stats[(stats["comparison"] == comparison) & (stats["scenario"] == scenario)
                        & (stats["metric"] == metric)]
            d = float(hit["cohens_d"].iloc[0]) if len(hit) else float("nan")
            mark = str(hit[star_col].iloc[0]) if len(hit) else ""
            key = f"{comparison.replace(' vs ', '_vs_')}_{scenario}"
            row[f"{key}_d"] = d
            row[f"{key}_p"] = float(hit["p_holm" if holm_corrected else "p_value"].iloc[0]) if len(hit) else np.nan
            shown[f"{comparison} {scenario_label(scenario)}"] = fmt(d) + mark
        data_rows.append(row)
        display_rows.append(shown)
    count = {"Metric": "Sig. count"}
    for comparison, scenario in columns:
        hit = stats[(stats["comparison"] == comparison) & (stats["scenario"] == scenario)
                    & stats["metric"].isin(metrics)]
        count[f"{comparison} {scenario_label(scenario)}"] = f"{int((hit[star_col] != '').sum())}/{len(hit)}"
    display_rows.append(count)
    which = "Holm-corrected p" if holm_corrected else "uncorrected p"
    return Table(
        "cohens_d_holm" if holm_corrected else "cohens_d",
        f"Cohen's d effect sizes for all ablation comparisons (stars from {which})",
        pd.DataFrame(data_rows), pd.DataFrame(display_rows),
        [f"Mann-Whitney U test (two-sided). {_stars_note()} d > 0: the first-named condition has "
         "the larger mean (lower is better for stalled, off-road and collisions)."],
    )


def summary_table(episodes: pd.DataFrame, scenarios=None, conditions=None) -> Table:
    """Every metric: mean, std, median, n per condition x scenario (long CSV; wide Markdown)."""
    scenarios = _scenarios(episodes, scenarios)
    conditions = list(conditions) if conditions is not None else sorted(set(episodes["condition"]))
    data_rows, display = [], {}
    metric_names = [m for m in METRICS if m in episodes]
    for condition in conditions:
        for scenario in scenarios:
            group = _group(episodes, condition, scenario)
            column = f"{condition} {scenario_label(scenario)}"
            cells = []
            for metric in metric_names:
                values = pd.to_numeric(group[metric], errors="coerce").to_numpy(np.float64)
                values = values[np.isfinite(values)]
                mean = float(values.mean()) if len(values) else np.nan
                std = float(values.std(ddof=1)) if len(values) > 1 else np.nan
                data_rows.append({"condition": condition, "scenario": scenario, "metric": metric,
                                  "mean": mean, "std": std,
                                  "median": float(np.median(values)) if len(values) else np.nan,
                                  "n": len(values)})
                cells.append(f"{fmt(mean)} ± {fmt(std)}")
            display[column] = cells
    shown = pd.DataFrame({"Metric": [METRICS[m].title for m in metric_names], **display})
    return Table("summary", "All metrics per condition and scenario (mean ± std over episodes)",
                 pd.DataFrame(data_rows), shown)


PREMISE_COLUMNS = ("condition", "scenario", "episodes", "stalled_share", "distance_m", "collisions",
                   "respawns")


def premise_table(episodes: pd.DataFrame, scenarios=None, conditions=None) -> Table:
    """Per condition x scenario (V2's episodes): the share of stalled steps (``stalled_pct`` /
    100), distance, collisions and respawns per episode: whether the paper's premise, a driver
    that stalls (its condition A: 26.9-67.5 % stalled), holds in a run."""
    scenarios = _scenarios(episodes, scenarios)
    conditions = list(conditions) if conditions is not None else sorted(set(episodes["condition"]))
    rows, shown = [], []
    for condition in conditions:
        for scenario in scenarios:
            group = _group(episodes, condition, scenario)
            if group.empty:
                continue
            row = {"condition": condition, "scenario": scenario, "episodes": len(group),
                   "stalled_share": _mean(group, "stalled_pct") / 100.0,
                   "distance_m": _mean(group, "distance_m"), "collisions": _mean(group, "collisions"),
                   "respawns": _mean(group, "respawns")}
            rows.append(row)
            shown.append({"Condition": condition, "Scenario": scenario_label(scenario),
                          "Episodes": str(len(group)), "Stalled (%)": f"{100.0 * row['stalled_share']:.1f}",
                          "Distance (m)": fmt(row["distance_m"]), "Collisions/ep": fmt(row["collisions"]),
                          "Respawns/ep": fmt(row["respawns"])})
    return Table("premise", "Premise: how much the drivers stall (V2, mean per episode)",
                 pd.DataFrame(rows, columns=list(PREMISE_COLUMNS)), pd.DataFrame(shown),
                 ["Stalled: share of steps below 0.5 km/h (the CSV's `stalled_share` is the fraction). "
                  "The paper's condition A stalls 26.9-67.5 % of its steps."])


def build_tables(episodes: pd.DataFrame, stats: pd.DataFrame, scenarios=None, conditions=None
                 ) -> tuple[list[Table], list[str]]:
    """Every table that the conditions run allow, and a note for each one skipped."""
    builders = (
        (rq1_baseline, "A"), (rq2_c_vs_a, "A and C"), (rq3_recovery_utilisation, "C"),
        (zero_recovery_c_vs_a, "A and C"), (d_vs_b, "B and D"),
        (recovery_quality_b_vs_d, "B and D"), (zero_recovery_b_vs_d, "B and D"),
        (rq5_collision_tradeoff, "A and C, or B and D"),
    )
    tables: list[Table] = []
    skipped: list[str] = []
    for builder, needs in builders:
        table = builder(episodes, scenarios)
        if table is None:
            skipped.append(f"{builder.__name__}: needs conditions {needs}")
        else:
            tables.append(table)
    if stats.empty:
        skipped.append("statistics, cohens_d, cohens_d_holm: need a pair of compared conditions "
                       "(B-A, C-B, D-C or D-A)")
    else:
        tables += [cohens_d_table(stats), cohens_d_table(stats, holm_corrected=True),
                   statistics_table(stats)]
    tables.append(premise_table(episodes, scenarios, conditions))
    tables.append(summary_table(episodes, scenarios, conditions))
    return tables, skipped


__all__ = [
    "Table", "build_tables", "cohens_d_table", "d_vs_b", "fmt", "pct_change", "premise_table",
    "recovery_quality_b_vs_d", "rq1_baseline", "rq2_c_vs_a", "rq3_recovery_utilisation",
    "rq5_collision_tradeoff", "statistics_table", "stars", "summary_table", "to_markdown",
    "zero_recovery_b_vs_d", "zero_recovery_c_vs_a",
]
