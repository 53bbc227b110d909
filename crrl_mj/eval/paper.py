"""The paper's reported results, as data, and our evaluation's tables placed beside them.

Every number below is transcribed from ``crrl-paper.tex`` (CARLA Town07, one training seed,
20 episodes per condition and scenario); the comment on each block names the LaTeX table label.
:func:`beside_the_paper` takes the :class:`~crrl_mj.eval.tables.Table` objects an evaluation
built and returns, for every paper table it can match, a comparison table: our value, the paper's
value and, for every quantity that compares two conditions (a difference of means, a percentage
change, a Cohen's d, a verdict), whether our sign agrees with the paper's.

Why the signs and not the values: our simulator is not CARLA, our reward is the paper's reward
on our own tracks and episode length, and our pretrained driver is far better than the paper's
(the paper's condition A is stalled 26.9-67.5 % of the time), so absolute values differ by design.
What should carry over, if the paper's conclusions hold, is *which condition is better* on each
metric. A comparison row "agrees" when both signs are the same; it is left blank when either
side is zero or missing, or (for Cohen's d) when neither side is significant at p < 0.05.

Sign convention for Cohen's d: the paper's caption says "positive d indicates improvement for
the first-named condition", but its values follow the raw convention (d = (mean first - mean
second) / pooled sd): e.g. C vs B stalled at the T-junction is -1.86 where C stalls less
(32.54 % vs 59.04 % in its Table 6). Ours (:func:`crrl_mj.eval.stats.cohens_d`) is the raw
convention too, so the two compare directly.

Table RQ5's "net reward" is not the difference of the rewards (C vs A at the T-junction: -4.26 -
(-47.95) = +43.69, printed +12.69): it charges the paper's -20 collision penalty once more per
extra collision per episode (43.69 - 20 x 1.00 x 155.0 % = 12.69; every cell of the table fits),
so ours is compared in the same form (``*_net_reward_charged`` of
:func:`crrl_mj.eval.tables.rq5_collision_tradeoff`).

RQ3's zero-recovery count (9 of 20 roundabout episodes) is compared as a share of the episodes,
since ours pools every training seed's episodes (e.g. 60 for three seeds).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import pandas as pd

from .tables import Table, fmt, scenario_label

SCENARIOS = ("straight", "roundabout", "tjunction")
PAPER_SOURCE = "crrl-paper.tex (CARLA Town07, 1 training seed, n = 20 episodes per cell)"

# ------------------------------------------------------------------ the paper's values
# tab:rq1 -- Condition A (pretrained PPO, no recovery)
RQ1 = {
    "stalled_pct": (26.89, 36.36, 67.45),
    "off_road_pct": (45.51, 0.25, 37.04),
    "distance_m": (36.09, 30.45, 16.20),
    "reward": (92.39, 56.56, -47.95),
    "collisions": (0.85, 0.75, 1.00),
}
# tab:rq2 -- C vs A: (A, C) per scenario
RQ2 = {
    "stalled_pct": ((26.89, 39.56), (36.36, 24.79), (67.45, 32.54)),
    "off_road_pct": ((45.51, 32.13), (0.25, 0.81), (37.04, 20.86)),
    "distance_m": ((36.09, 38.75), (30.45, 47.68), (16.20, 23.73)),
    "reward": ((92.39, 50.68), (56.56, 98.57), (-47.95, -4.26)),
    "mean_speed_kmh": ((4.41, 4.77), (3.87, 6.05), (2.14, 3.17)),
}
# tab:rq3 -- recovery utilisation, condition C
RQ3 = {
    "recoveries": (7.40, 5.15, 8.70),
    "successful_recoveries": (3.75, 0.35, 1.65),
    "success_rate_pct": (62.85, 6.42, 16.54),
    "recovery_actions": (109.10, 136.20, 202.35),
    "mean_recovery_duration": (11.67, 14.56, 25.05),
    "zero_recovery_episodes": (0, 9, 0),
}
RQ3_EPISODES = (20, 20, 20)
"""The ``n`` of RQ3's ``k/n`` zero-recovery counts (``0/20``, ``9/20``, ``0/20``)."""
# tab:d_vs_b -- (B, D) per scenario
D_VS_B = {
    "stalled_pct": ((40.39, 40.84), (23.75, 30.07), (59.04, 34.00)),
    "off_road_pct": ((37.49, 27.01), (0.00, 0.02), (51.26, 28.85)),
    "distance_m": ((22.34, 38.20), (32.98, 44.38), (9.49, 22.53)),
    "reward": ((-44.33, 34.06), (-3.89, 69.92), (-66.67, 31.69)),
    "mean_speed_kmh": ((2.78, 4.77), (4.30, 5.75), (1.36, 3.21)),
}
# tab:recovery_quality -- (B, D) per scenario
RECOVERY_QUALITY = {
    "recoveries": ((10.25, 7.30), (5.05, 5.30), (12.70, 7.75)),
    "success_rate_pct": ((30.27, 46.89), (1.67, 5.65), (31.44, 26.27)),
    "recovery_actions": ((232.65, 131.30), (140.75, 142.80), (293.80, 164.90)),
    "mean_recovery_duration": ((21.07, 15.77), (20.52, 16.32), (20.72, 19.15)),
}
# tab:zero_recovery (C's 9 zero-recovery roundabout episodes vs A) and
# tab:zero_recovery_bd (B's 6 and D's 7 zero-recovery roundabout episodes): (first, second)
ZERO_C_VS_A = {"distance_m": (36.36, 66.53), "reward": (94.43, 337.51), "stalled_pct": (30.56, 5.11)}
ZERO_B_VS_D = {"distance_m": (47.09, 58.77), "reward": (209.57, 341.80), "stalled_pct": (7.73, 6.40)}
# tab:rq5 -- per scenario: (collision change %, net reward) for C vs A and for D vs B
RQ5 = {
    "straight": ((364.7, -103.70), (27.0, 58.39)),
    "roundabout": ((606.7, -48.99), (4.7, 68.81)),
    "tjunction": ((155.0, 12.69), (31.6, 92.36)),
}
# tab:stat_all -- Cohen's d (S, R, T) and the number of stars (uncorrected p) per comparison
_D = {
    ("B", "A"): {
        "reward": ((-1.14, 2), (-0.41, 0), (-0.27, 0)),
        "distance_m": ((-0.89, 2), (0.16, 0), (-0.75, 1)),
        "mean_speed_kmh": ((-0.90, 2), (0.21, 0), (-0.62, 1)),
        "stalled_pct": ((0.62, 0), (-0.61, 0), (-0.50, 2)),
        "off_road_pct": ((-0.30, 0), (-0.33, 0), (0.47, 0)),
    },
    ("C", "B"): {
        "reward": ((0.73, 1), (0.45, 0), (0.97, 2)),
        "distance_m": ((1.20, 3), (0.76, 1), (1.59, 3)),
        "mean_speed_kmh": ((1.25, 3), (0.71, 1), (1.44, 3)),
        "stalled_pct": ((-0.05, 0), (0.05, 0), (-1.86, 3)),
        "off_road_pct": ((-0.24, 0), (0.33, 1), (-1.36, 3)),
    },
    ("D", "C"): {
        "reward": ((-0.12, 0), (-0.11, 0), (0.48, 1)),
        "distance_m": ((-0.04, 0), (-0.15, 0), (-0.11, 0)),
        "mean_speed_kmh": ((-0.00, 0), (-0.10, 0), (0.02, 0)),
        "stalled_pct": ((0.10, 0), (0.22, 0), (0.08, 0)),
        "off_road_pct": ((-0.23, 0), (-0.33, 0), (0.32, 0)),
    },
    ("D", "A"): {
        "reward": ((-0.47, 0), (0.07, 0), (1.01, 3)),
        "distance_m": ((0.14, 0), (0.73, 1), (0.57, 0)),
        "mean_speed_kmh": ((0.20, 0), (0.77, 1), (0.67, 0)),
        "stalled_pct": ((0.72, 1), (-0.25, 0), (-1.61, 3)),
        "off_road_pct": ((-0.70, 1), (-0.30, 0), (-0.26, 0)),
    },
}
COHENS_D = _D

# The training run's figures quoted in the text (sec:training_convergance, sec:Recovery_dynamics,
# fig:recovery_dynamics): one 2,000-episode run; the recovery figures are the straight road's,
# the reward figures name no scenario.
TRAINING = {
    "v2_reward": 260.6,  # "a mean episode reward of 260.6 ($\sigma = 139.7$) for V2"
    "v1_reward": 57.9,  # "versus 57.9 ($\sigma = 97.7$) for V1"
    "v2_over_v1": 4.5,  # "which is a $4.5\times$ improvement"
    "recoveries_per_episode": 2.1,  # "V2 averages 2.1 recovery interventions per episode (range 0--10)"
    "recovery_success_pct": 58.2,  # "The recovery success rate averages 58.2\% across all episodes"
}

PAPER_TABLES = {
    "rq1_baseline": ("tab:rq1", "condition A baseline"),
    "rq2_c_vs_a": ("tab:rq2", "C vs A"),
    "rq3_recovery_utilisation": ("tab:rq3", "recovery utilisation in C"),
    "zero_recovery_c_vs_a": ("tab:zero_recovery", "zero-recovery episodes, C vs A (roundabout)"),
    "d_vs_b": ("tab:d_vs_b", "D vs B"),
    "recovery_quality_b_vs_d": ("tab:recovery_quality", "recovery quality, B vs D"),
    "zero_recovery_b_vs_d": ("tab:zero_recovery_bd", "zero-recovery episodes, B vs D (roundabout)"),
    "rq5_collision_tradeoff": ("tab:rq5", "collision trade-off"),
    "cohens_d": ("tab:stat_all", "Cohen's d, Mann-Whitney U (uncorrected p)"),
}
"""Our table name -> (the paper's LaTeX label, what the table shows)."""


# ------------------------------------------------------------------ comparison rows
def _sign(x: float | None) -> int:
    if x is None or not math.isfinite(x) or x == 0:
        return 0
    return 1 if x > 0 else -1


def _agree(ours: float | None, paper: float | None) -> str:
    a, b = _sign(ours), _sign(paper)
    if a == 0 or b == 0:
        return ""
    return "yes" if a == b else "no"


def _num(value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        return float("nan")
    return x


def _row(table, scenario, metric, quantity, ours, paper, kind):
    """One comparison row; ``kind`` is "level" (no direction) or "direction"."""
    return {"table": table, "scenario": scenario, "metric": metric, "quantity": quantity,
            "ours": ours, "paper": paper,
            "agrees": _agree(ours, paper) if kind == "direction" else "", "kind": kind}


def _lookup(frame: pd.DataFrame, metric: str, column: str) -> float:
    hit = frame.loc[frame["metric"] == metric, column] if column in frame else pd.Series(dtype=float)
    return _num(hit.iloc[0]) if len(hit) else float("nan")


def _single(name, frame, paper, scenarios):
    rows = []
    for metric, values in paper.items():
        for scenario in scenarios:
            value = values[SCENARIOS.index(scenario)]
            if metric == "zero_recovery_episodes":  # k of n: a share, n differs (pooled seeds)
                n = _lookup(frame, "episodes", scenario)
                ours = 100.0 * _lookup(frame, metric, scenario) / n if n > 0 else float("nan")
                rows.append(_row(name, scenario, metric, "share of episodes %", ours,
                                 100.0 * value / RQ3_EPISODES[SCENARIOS.index(scenario)], "level"))
                continue
            rows.append(_row(name, scenario, metric, "value", _lookup(frame, metric, scenario),
                             value, "level"))
    return rows


def _pair_rows(name, scenario, metric, first, second, ours, paper):
    """Both conditions' levels and the (second - first) direction row; ``ours``/``paper`` are
    ``(first value, second value)``."""
    (o_first, o_second), (p_first, p_second) = ours, paper
    return [_row(name, scenario, metric, first, o_first, p_first, "level"),
            _row(name, scenario, metric, second, o_second, p_second, "level"),
            _row(name, scenario, metric, f"{second} - {first}", o_second - o_first,
                 p_second - p_first, "direction")]


def _paired(name, frame, paper, scenarios, first, second):
    rows = []
    for metric, per_scenario in paper.items():
        for scenario in scenarios:
            ours = (_lookup(frame, metric, f"{scenario}_{first}"),
                    _lookup(frame, metric, f"{scenario}_{second}"))
            rows += _pair_rows(name, scenario, metric, first, second, ours,
                               per_scenario[SCENARIOS.index(scenario)])
    return rows


def _zero(name, frame, paper, first, second):
    scenario = "roundabout"  # the paper reports zero-recovery episodes on the roundabout only
    sub = frame[frame["scenario"] == scenario] if "scenario" in frame else frame.iloc[0:0]
    rows = []
    for metric, values in paper.items():
        ours = (_lookup(sub, metric, first), _lookup(sub, metric, second))
        rows += _pair_rows(name, scenario, metric, first, second, ours, values)
    return rows


def _rq5(name, frame, scenarios):
    rows = []
    for scenario in scenarios:
        sub = frame[frame["scenario"] == scenario] if "scenario" in frame else frame.iloc[0:0]
        (ca_delta, ca_net), (db_delta, db_net) = RQ5[scenario]
        for key, label, delta, net in (("c_vs_a", "C vs A", ca_delta, ca_net),
                                       ("d_vs_b", "D vs B", db_delta, db_net)):
            col_delta, col_net = f"{key}_collision_delta_pct", f"{key}_net_reward_charged"
            o_delta = _num(sub[col_delta].iloc[0]) if col_delta in sub and len(sub) else float("nan")
            o_net = _num(sub[col_net].iloc[0]) if col_net in sub and len(sub) else float("nan")
            rows.append(_row(name, scenario, "collisions", f"{label} change %", o_delta, delta,
                             "direction"))
            rows.append(_row(name, scenario, "reward", f"{label} net reward", o_net, net,
                             "direction"))
    return rows


def _cohens(name, frame, scenarios):
    rows = []
    for (first, second), metrics in COHENS_D.items():
        for metric, per_scenario in metrics.items():
            for scenario in scenarios:
                p_d, p_stars = per_scenario[SCENARIOS.index(scenario)]
                key = f"{first}_vs_{second}_{scenario}"
                o_d = _lookup(frame, metric, f"{key}_d")
                o_p = _lookup(frame, metric, f"{key}_p")
                row = _row(name, scenario, metric, f"d {first} vs {second}", o_d, p_d, "direction")
                ours_sig = math.isfinite(o_p) and o_p < 0.05
                row["ours_significant"] = ours_sig
                row["paper_significant"] = p_stars > 0
                if not (ours_sig or p_stars > 0):
                    row["agrees"] = ""  # neither side claims an effect: nothing to agree on
                rows.append(row)
    return rows


def comparison_rows(tables: Iterable[Table], scenarios: Sequence[str] | None = None) -> pd.DataFrame:
    """Long frame: one row per (our table, scenario, metric, quantity) with ours, paper, agrees.

    ``tables`` are the evaluation's tables (:func:`crrl_mj.eval.tables.build_tables`); only the
    scenarios the paper has (straight, roundabout, tjunction) that our tables hold are compared.
    """
    by_name = {t.name: t.data for t in tables}
    rows: list[dict] = []
    for name in PAPER_TABLES:
        frame = by_name.get(name)
        if frame is None:
            continue
        present = [s for s in SCENARIOS if s in scenarios] if scenarios is not None else [
            s for s in SCENARIOS
            if s in set(frame.get("scenario", [])) or any(s in str(c) for c in frame.columns)]
        if name == "rq1_baseline":
            rows += _single(name, frame, RQ1, present)
        elif name == "rq3_recovery_utilisation":
            rows += _single(name, frame, RQ3, present)
        elif name == "rq2_c_vs_a":
            rows += _paired(name, frame, RQ2, present, "A", "C")
        elif name == "d_vs_b":
            rows += _paired(name, frame, D_VS_B, present, "B", "D")
        elif name == "recovery_quality_b_vs_d":
            rows += _paired(name, frame, RECOVERY_QUALITY, present, "B", "D")
        elif name == "zero_recovery_c_vs_a" and "roundabout" in present:
            rows += _zero(name, frame, ZERO_C_VS_A, "A", "C")
        elif name == "zero_recovery_b_vs_d" and "roundabout" in present:
            rows += _zero(name, frame, ZERO_B_VS_D, "B", "D")
        elif name == "rq5_collision_tradeoff":
            rows += _rq5(name, frame, present)
        elif name == "cohens_d":
            rows += _cohens(name, frame, present)
    columns = ["table", "scenario", "metric", "quantity", "ours", "paper", "agrees", "kind",
               "ours_significant", "paper_significant"]
    return pd.DataFrame(rows, columns=columns)


def agreement_summary(rows: pd.DataFrame) -> pd.DataFrame:
    """Per paper table: direction rows compared, how many agree, and the share."""
    out = []
    for name in PAPER_TABLES:
        sub = rows[(rows["table"] == name) & (rows["agrees"] != "")]
        if not len(rows[rows["table"] == name]):
            continue
        agree = int((sub["agrees"] == "yes").sum())
        label, title = PAPER_TABLES[name]
        out.append({"table": name, "paper_table": f"{label}: {title}", "compared": len(sub),
                    "agree": agree,
                    "agree_pct": 100.0 * agree / len(sub) if len(sub) else float("nan")})
    return pd.DataFrame(out, columns=["table", "paper_table", "compared", "agree", "agree_pct"])


def beside_the_paper(tables: Iterable[Table], scenarios: Sequence[str] | None = None
                     ) -> list[Table]:
    """The comparison as tables: ``beside_paper`` (every row) and ``paper_agreement`` (per
    paper table, how many comparative signs agree). Empty when no paper table can be matched."""
    rows = comparison_rows(list(tables), scenarios)
    if rows.empty:
        return []
    summary = agreement_summary(rows)
    shown = pd.DataFrame({
        "Paper table": [PAPER_TABLES[n][0] for n in rows["table"]],
        "Scenario": [scenario_label(s) for s in rows["scenario"]],
        "Metric": rows["metric"],
        "Quantity": rows["quantity"],
        "Ours": [fmt(v) for v in rows["ours"]],
        "Paper": [fmt(v) for v in rows["paper"]],
        "Same sign": [a if a else ("-" if k == "direction" else "") for a, k in
                      zip(rows["agrees"], rows["kind"], strict=True)],
    })
    summary_shown = pd.DataFrame({
        "Paper table": summary["paper_table"],
        "Comparisons with a sign": summary["compared"],
        "Same sign as the paper": [f"{a}/{n} ({p:.0f} %)" if n else "levels only" for a, n, p in
                                   zip(summary["agree"], summary["compared"], summary["agree_pct"],
                                       strict=True)],
    })
    note = ("Absolute values are not comparable (CARLA vs MuJoCo, other reward scale, a far "
            "stronger pretrained driver); a comparison row (a difference, a change, a d) agrees "
            "when its sign is the paper's. '-': one side is zero or missing, or for Cohen's d "
            "neither side is significant (p < 0.05). Paper: " + PAPER_SOURCE + ".")
    return [
        Table("paper_agreement", "Beside the paper: how many comparisons point the same way",
              summary, summary_shown, [note]),
        Table("beside_paper", "Beside the paper: every number", rows, shown, [note]),
    ]


def agreement_lines(tables: Sequence[Table]) -> list[str]:
    """report.md lines for the comparison (empty without it)."""
    if not tables:
        return []
    summary = next(t for t in tables if t.name == "paper_agreement")
    return ["## Beside the paper", "", summary.markdown("###"),
            "Every number: `tables/beside_paper.md` / `.csv`.", ""]


__all__ = [
    "COHENS_D", "D_VS_B", "PAPER_TABLES", "RECOVERY_QUALITY", "RQ1", "RQ2", "RQ3", "RQ3_EPISODES", "RQ5", "TRAINING",
    "ZERO_B_VS_D", "ZERO_C_VS_A", "agreement_lines", "agreement_summary", "beside_the_paper",
    "comparison_rows",
]
