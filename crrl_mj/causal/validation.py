"""Interventional validation: model P(collision | do(action), state) vs forced rollouts.

The simulator side is a callback, so this module stays free of the simulator:
``simulate(state, action, n) -> outcomes`` forces ``action`` from a state matching ``state``
(``n`` times) and returns one collision flag per rollout. ``sample_states`` draws such
states from a preprocessed log table.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from crrl_mj.causal.model import RiskModel

Simulator = Callable[[Mapping[str, object], tuple[float, float], int], Sequence[bool] | np.ndarray]


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial rate (well-behaved at 0 and n)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def sample_states(
    table: pd.DataFrame, n: int, *, vehicle: str = "v2", seed: int = 0
) -> list[dict[str, object]]:
    """``n`` raw runtime states (the keys ``runtime_state`` builds) drawn from complete rows
    of a table made by ``preprocess.table_from_telemetry``."""
    rows = table.dropna(subset=_state_columns(vehicle))
    rows = rows[np.isfinite(rows["distance_m"].to_numpy(float))]
    if rows.empty:
        return []
    picked = rows.sample(n=min(n, len(rows)), random_state=seed)
    return [runtime_state(r, vehicle) for _, r in picked.iterrows()]


def interventional_table(
    model: RiskModel,
    states: Sequence[Mapping[str, object]],
    actions: np.ndarray,
    simulate: Simulator,
    *,
    rollouts: int = 20,
    vehicle: str | None = None,
) -> pd.DataFrame:
    """One row per (state, action): model do-probability, conditional risk, measured rate.

    Columns: state_id, steer, throttle, p_do, p_conditional, valid, rollouts, collisions,
    measured_rate, ci_low, ci_high, within_ci (the model's do-probability inside the 95 %
    Wilson interval of the measured rate).
    """
    actions = np.atleast_2d(np.asarray(actions, dtype=float))
    rows = []
    for i, state in enumerate(states):
        do = model.risk(state, actions, vehicle)  # P(collision | do(a), s), see RiskModel
        cond = model.risk_ve(state, actions, vehicle)
        for j, (steer, throttle) in enumerate(actions):
            outcomes = np.asarray(simulate(state, (float(steer), float(throttle)), rollouts), bool)
            hits, n = int(outcomes.sum()), int(outcomes.size)
            lo, hi = wilson_interval(hits, n)
            rows.append(
                {
                    "state_id": i,
                    "steer": float(steer),
                    "throttle": float(throttle),
                    "p_do": float(do.collision[j]),
                    "p_conditional": float(cond.collision[j]),
                    "valid": bool(do.valid[j]),
                    "rollouts": n,
                    "collisions": hits,
                    "measured_rate": hits / n if n else float("nan"),
                    "ci_low": lo,
                    "ci_high": hi,
                    "within_ci": bool(do.valid[j] and lo <= do.collision[j] <= hi),
                }
            )
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------- calibration
#: Very-slow recovery pool (``crrl_mj.train.recovery.RecoveryConfig.very_slow_pool``).
VERY_SLOW_POOL = np.array([[0.0, -0.3], [-0.3, -0.3], [0.3, -0.3], [0.0, 0.4], [-0.4, 0.35], [0.4, 0.35]])
#: Held-out "recovery states": below this speed the arbiter uses the very-slow pool.
RECOVERY_SPEED_KMH = 1.0
#: Rows this close to an episode start are the car waiting at its spawn, not a recovery.
SKIP_START_STEPS = 20
#: How many candidates the arbiter scores per decision (``RecoveryConfig.candidates_per_query``).
CANDIDATES_PER_QUERY = 3


def brier_skill(p: np.ndarray, y: np.ndarray, base_rate: float) -> float:
    """1 - Brier(p) / Brier(base rate): > 0 beats always predicting the base rate."""
    p, y = np.asarray(p, float), np.asarray(y, float)
    ref = np.mean((base_rate - y) ** 2)
    return float(1.0 - np.mean((p - y) ** 2) / ref) if ref > 0 else float("nan")


def auc(p: np.ndarray, y: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney, ties counted half)."""
    from scipy.stats import rankdata

    p, y = np.asarray(p, float), np.asarray(y, bool)
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    ranks = rankdata(p)
    return float((ranks[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def runtime_state(row: Mapping[str, object] | pd.Series, vehicle: str = "v2") -> dict[str, object]:
    """The arbiter's raw state (``RiskModel.STATE_KEYS``) rebuilt from one table row."""
    s: dict[str, object] = {
        "speed_kmh": float(row[f"{vehicle}_speed_kmh"]),
        "distance_m": float(row["distance_m"]),
        "ttc_s": float(row["ttc_s"]),
        "other_motion": row[f"{vehicle}_other_motion"],
        "in_contact": bool(int(row[f"{vehicle}_contact_now"])),
        "contact_moving": int(row[f"{vehicle}_contact_now"]) == 2,
    }
    for side in ("front", "rear"):
        s[f"{side}_obstacle_m"] = float(row[f"{vehicle}_{side}_obstacle_m"])
        s[f"{side}_obstacle_closing_mps"] = float(row[f"{vehicle}_{side}_obstacle_closing_mps"])
        s[f"{side}_obstacle_class"] = row[f"{vehicle}_{side}_class"]
    return s


def _state_columns(vehicle: str) -> list[str]:
    return [f"{vehicle}_speed_kmh", "distance_m", "ttc_s", f"{vehicle}_other_motion", f"{vehicle}_contact_now",
            *(f"{vehicle}_{side}_{c}" for side in ("front", "rear")
              for c in ("obstacle_m", "obstacle_closing_mps", "class"))]  # fmt: skip


def recovery_states(table: pd.DataFrame, vehicle: str = "v2") -> pd.DataFrame:
    """Rows where the arbiter would use the very-slow pool: the car below
    ``RECOVERY_SPEED_KMH``, not at an episode's start, every state column present."""
    cols = _state_columns(vehicle)
    rows = table[(table[f"{vehicle}_speed_kmh"] < RECOVERY_SPEED_KMH) & (table["step"] >= SKIP_START_STEPS)]
    rows = rows.dropna(subset=cols)
    return rows[np.isfinite(rows["distance_m"].to_numpy(float))]


def action_sensitivity(model: RiskModel, states: pd.DataFrame, vehicle: str = "v2",
                       pool: np.ndarray = VERY_SLOW_POOL) -> dict[str, object]:
    """Risk spread over the pool, reverse vs forward, and exact ties among the arbiter's
    decisions (it scores ``CANDIDATES_PER_QUERY`` consecutive pool entries per decision and
    picks the lowest risk) on the given states."""
    spreads, differ, ties, decisions = [], 0, 0, 0
    reverse = pool[:, 1] < 0
    for _, row in states.iterrows():
        r = model.risk(runtime_state(row, vehicle), pool).collision
        spreads.append(float(r.max() - r.min()))
        if reverse.any() and (~reverse).any():
            differ += abs(float(r[reverse].min()) - float(r[~reverse].min())) > 1e-9
        for start in range(0, len(pool), CANDIDATES_PER_QUERY):
            sub = r[start:start + CANDIDATES_PER_QUERY]
            decisions += 1
            ties += int(np.sum(sub == sub.min()) > 1)
    n = len(spreads)
    return {
        "states": n,
        "median_spread": float(np.median(spreads)) if n else float("nan"),
        "mean_spread": float(np.mean(spreads)) if n else float("nan"),
        "reverse_forward_differ": differ / n if n else float("nan"),
        "decisions": decisions,
        "tie_fraction": ties / decisions if decisions else float("nan"),
    }


def log_loss(p: np.ndarray, y: np.ndarray) -> float:
    """Mean negative log-likelihood of binary outcomes (p clipped to [1e-6, 1 - 1e-6])."""
    p = np.clip(np.asarray(p, float), 1e-6, 1 - 1e-6)
    y = np.asarray(y, float)
    return float(-np.mean(y * np.log(p) + (1 - y) * np.log(1 - p))) if len(y) else float("nan")


#: The models ``cross_validate(baselines=True)`` compares on held-out recovery decisions.
BASELINES = ("full", "state_only", "shuffled")


def bootstrap_difference(loss_a: np.ndarray, loss_b: np.ndarray, groups: np.ndarray, *, resamples: int = 1000,
                         seed: int = 0, weights: np.ndarray | None = None) -> tuple[float, float, float]:
    """Weighted mean of ``loss_a - loss_b`` (per-row losses; ``weights`` default 1) and its
    95 % percentile interval from a bootstrap over ``groups`` (episodes or restored states:
    rows of one drive or one state are not independent)."""
    d = np.asarray(loss_a, float) - np.asarray(loss_b, float)
    if len(d) == 0:
        return float("nan"), float("nan"), float("nan")
    w = np.ones(len(d)) if weights is None else np.asarray(weights, float)
    codes, inverse = np.unique(groups, return_inverse=True)
    sums = np.bincount(inverse, weights=d * w, minlength=len(codes))
    counts = np.bincount(inverse, weights=w, minlength=len(codes))
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(codes), (resamples, len(codes)))
    means = sums[picks].sum(1) / np.maximum(counts[picks].sum(1), 1e-12)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float((d * w).sum() / w.sum()), float(lo), float(hi)


def _row_log_loss(p: np.ndarray, y: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, float), 1e-6, 1 - 1e-6)
    return -(y * np.log(p) + (1 - y) * np.log(1 - p))


def cross_validate(table: pd.DataFrame, *, folds: int = 5, vehicle: str = "v2", refine: bool = False,
                   prior: str = "marginal", seed: int = 0, fit_kwargs: Mapping[str, object] | None = None,
                   baselines: bool = False, interventions: pd.DataFrame | None = None,
                   resamples: int = 1000) -> dict[str, object]:
    """Leave-episodes-out evaluation: episodes split into ``folds`` groups; each group is
    predicted by a model fitted on the others. Returns pooled held-out predictions
    (``p``, ``y``), Brier skill over the training folds' base rate, AUC, per-fold figures and
    ``action_sensitivity`` on the held-out recovery states.

    ``interventions``: forced-rollout rows fitted into every fold's collision CPD (they are
    not logged episodes, so no fold holds them out). ``baselines=True`` also fits, per fold,
    ``baselines.StateOnlyModel`` and the full model on ``baselines.shuffled_labels`` (and
    shuffled interventions), and compares the three on the held-out recovery decisions
    (``recovery_states``: the rows where the arbiter would choose from the very-slow pool):
    log-loss, Brier, Brier skill, AUC, and bootstrap intervals (over episodes) of the
    log-loss differences state_only - full and shuffled - full (``report["baselines"]``)."""
    from crrl_mj.causal import baselines as bl
    from crrl_mj.causal import preprocess
    from crrl_mj.causal.model import INTERVENTION_WEIGHT, fit_risk_model

    fit_kwargs = dict(fit_kwargs or {})
    weight = float(fit_kwargs.get("intervention_weight", INTERVENTION_WEIGHT))
    inter_rows = None
    if interventions is not None and len(interventions):
        inter_rows = preprocess.intervention_rows(interventions)
        inter_rows["weight"] *= weight
        fit_kwargs["interventions"] = interventions
    rec_p: dict[str, list[np.ndarray]] = {m: [] for m in BASELINES}
    rec_y, rec_ep, rec_base = [], [], []

    episodes = np.array(sorted(pd.unique(table["episode"])))
    rng = np.random.default_rng(seed)
    rng.shuffle(episodes)
    groups = np.array_split(episodes, folds)
    target = f"{vehicle}_collision"
    ps, ys, bases, per_fold, held_states = [], [], [], [], []
    sens_rows = []
    for k, held in enumerate(groups):
        test_mask = table["episode"].isin(held).to_numpy()
        train, test = table[~test_mask], table[test_mask]
        model = fit_risk_model(train, refine=refine, prior=prior, vehicle=vehicle, **fit_kwargs)
        y_train = pd.to_numeric(train[target], errors="coerce")
        base = float(y_train.mean())
        p = model.table_risk(test, vehicle)
        y = pd.to_numeric(test[target], errors="coerce").to_numpy(float)
        ok = np.isfinite(p) & np.isfinite(y)
        ps.append(p[ok])
        ys.append(y[ok])
        bases.append(np.full(int(ok.sum()), base))
        per_fold.append({"fold": k, "episodes": len(held), "rows": int(ok.sum()), "positives": int(y[ok].sum()),
                         "brier_skill": brier_skill(p[ok], y[ok], base), "auc": auc(p[ok], y[ok])})
        rec = recovery_states(test, vehicle)
        held_states.append(len(rec))
        if len(rec):
            s = action_sensitivity(model, rec, vehicle)
            sens_rows.append(s)
        if baselines and len(rec):
            y_rec = pd.to_numeric(rec[target], errors="coerce").to_numpy(float)
            keep = np.isfinite(y_rec)
            preds = {"full": model.table_risk(rec, vehicle)}
            preds["state_only"] = bl.StateOnlyModel(vehicle).fit(train, inter_rows).table_risk(rec, vehicle)
            shuffled_kw = dict(fit_kwargs)
            if interventions is not None and len(interventions):
                shuffled_kw["interventions"] = bl.shuffled_interventions(interventions, seed=seed + k)
            preds["shuffled"] = fit_risk_model(bl.shuffled_labels(train, seed=seed + k), refine=False, prior=prior,
                                               vehicle=vehicle, **shuffled_kw).table_risk(rec, vehicle)
            for m in BASELINES:
                keep &= np.isfinite(preds[m])
            for m in BASELINES:
                rec_p[m].append(preds[m][keep])
            rec_y.append(y_rec[keep])
            rec_ep.append(rec["episode"].to_numpy()[keep])
            rec_base.append(np.full(int(keep.sum()), base))
    p, y, base = np.concatenate(ps), np.concatenate(ys), np.concatenate(bases)
    ref = np.mean((base - y) ** 2)
    skill = float(1.0 - np.mean((p - y) ** 2) / ref) if ref > 0 else float("nan")
    n_states = sum(s["states"] for s in sens_rows)

    def pooled(key: str) -> float:
        w = [s["states"] for s in sens_rows]
        return float(np.average([s[key] for s in sens_rows], weights=w)) if n_states else float("nan")

    decisions = sum(s["decisions"] for s in sens_rows)
    comparison = None
    if baselines:
        y_r = np.concatenate(rec_y) if rec_y else np.zeros(0)
        ep_r = np.concatenate(rec_ep) if rec_ep else np.zeros(0)
        base_r = np.concatenate(rec_base) if rec_base else np.zeros(0)
        ref = float(np.mean((base_r - y_r) ** 2)) if len(y_r) else float("nan")
        comparison = {"rows": len(y_r), "positives": int(y_r.sum()), "episodes": len(np.unique(ep_r)), "models": {}}
        losses = {}
        for m in BASELINES:
            p_m = np.concatenate(rec_p[m]) if rec_p[m] else np.zeros(0)
            losses[m] = _row_log_loss(p_m, y_r)
            brier = float(np.mean((p_m - y_r) ** 2)) if len(y_r) else float("nan")
            comparison["models"][m] = {
                "log_loss": float(losses[m].mean()) if len(y_r) else float("nan"), "brier": brier,
                "brier_skill": 1.0 - brier / ref if ref and ref > 0 else float("nan"), "auc": auc(p_m, y_r)}
        for other in ("state_only", "shuffled"):
            comparison[f"{other}_minus_full"] = bootstrap_difference(losses[other], losses["full"], ep_r,
                                                                     resamples=resamples, seed=seed)
    return {
        "vehicle": vehicle, "folds": folds, "episodes": len(episodes), "rows": len(y),
        "positives": int(y.sum()), "base_rate": float(y.mean()), "brier_skill": skill, "auc": auc(p, y),
        "per_fold": per_fold, "p": p, "y": y,
        "recovery_states": n_states,
        # medians cannot be pooled from folds: recompute from the pooled spreads' folds
        "median_spread": float(np.median([s["median_spread"] for s in sens_rows])) if sens_rows else float("nan"),
        "reverse_forward_differ": pooled("reverse_forward_differ"),
        "tie_fraction": (sum(s["tie_fraction"] * s["decisions"] for s in sens_rows) / decisions
                         if decisions else float("nan")),
        "decisions": decisions,
        "baselines": comparison,
    }  # fmt: skip


def reliability_table(p: np.ndarray, y: np.ndarray, bins: int = 10) -> pd.DataFrame:
    """Equal-count bins of predicted risk: mean prediction vs observed frequency."""
    order = np.argsort(p, kind="stable")
    rows = []
    for chunk in np.array_split(order, bins):
        if len(chunk):
            rows.append({"n": len(chunk), "mean_predicted": float(p[chunk].mean()),
                         "observed": float(y[chunk].mean())})
    return pd.DataFrame(rows)


def reliability_plot(report: Mapping[str, object], path) -> None:
    """Reliability diagram of the held-out predictions (matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rel = reliability_table(np.asarray(report["p"]), np.asarray(report["y"]))
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot([0, 1], [0, 1], "--", color="#888888", label="perfect calibration")
    ax.plot(rel["mean_predicted"], rel["observed"], "o-", label="held-out episodes")
    ax.set_xlabel(f"predicted P({report['vehicle']} collision within 1 s)")
    ax.set_ylabel("observed frequency")
    ax.set_title(f"Brier skill {report['brier_skill']:.3f}, AUC {report['auc']:.3f}")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


@dataclass(frozen=True)
class Criterion:
    """One pass/fail line of ``python -m crrl_mj.causal validate`` (any failure: exit 2)."""

    name: str
    value: float
    rule: str
    passed: bool

    def line(self) -> str:
        value = "nan" if not math.isfinite(self.value) else f"{self.value:.3f}"
        return f"  {'PASS' if self.passed else 'FAIL'}  {self.name} {value} (criterion {self.rule})"


def _at_least(name: str, value: float, bound: float) -> Criterion:
    return Criterion(name, float(value), f">= {bound:g}", bool(math.isfinite(value) and value >= bound))


def _at_most(name: str, value: float, bound: float) -> Criterion:
    return Criterion(name, float(value), f"<= {bound:g}", bool(math.isfinite(value) and value <= bound))


#: Calibration criteria of the held-out predictions (``cross_validate``).
BRIER_SKILL_CRITERION = 0.2
AUC_CRITERION = 0.8


#: The shuffled-label control must have no more Brier skill than this on recovery decisions.
SHUFFLED_SKILL_MAX = 0.05
#: Logged recovery decisions with a collision the held-out comparison needs.
MIN_RECOVERY_POSITIVES = 20


def report_criteria(report: Mapping[str, object]) -> list[Criterion]:
    """The pass/fail criteria of a ``cross_validate`` report: calibration on all held-out
    rows and, with baselines, the full model beating state_only on recovery decisions (the
    bootstrap interval of the log-loss difference above 0) and the shuffled control having
    no skill."""
    out = [
        _at_least("held-out Brier skill", float(report["brier_skill"]), BRIER_SKILL_CRITERION),  # type: ignore[arg-type]
        _at_least("held-out AUC", float(report["auc"]), AUC_CRITERION),  # type: ignore[arg-type]
    ]
    comp = report.get("baselines")
    if comp and comp["positives"] < MIN_RECOVERY_POSITIVES:  # type: ignore[index]
        out.append(Criterion("held-out logged recovery decisions with a collision", float(comp["positives"]),  # type: ignore[index]
                             f">= {MIN_RECOVERY_POSITIVES} (fewer: the logs cannot tell the models apart)", False))
    elif comp:
        mean, lo, hi = comp["state_only_minus_full"]  # type: ignore[index]
        out.append(Criterion("recovery decisions: log-loss state_only - full, 95 % interval low end", lo,
                             f"> 0 (mean {mean:.4f}, interval {lo:.4f} .. {hi:.4f})", bool(np.isfinite(lo) and lo > 0)))
        out.append(_at_most("recovery decisions: Brier skill of the shuffled control",
                            comp["models"]["shuffled"]["brier_skill"], SHUFFLED_SKILL_MAX))  # type: ignore[index]
    return out


def format_criteria(criteria: Sequence[Criterion]) -> str:
    """The criteria block and its verdict line."""
    failed = [c.name for c in criteria if not c.passed]
    verdict = (f"criteria: {len(criteria)} passed" if not failed else
               f"criteria: {len(failed)} of {len(criteria)} FAILED ({', '.join(failed)})")
    return "\n".join(["criteria:", *(c.line() for c in criteria), verdict])


def format_report(report: Mapping[str, object]) -> str:
    lines = [
        f"leave-episodes-out calibration of P({report['vehicle']}_collision within 1 s | do(action), state): "
        f"{report['folds']} folds over {report['episodes']} episodes, {report['rows']} held-out rows, "
        f"{report['positives']} positive (base rate {report['base_rate']:.4f})",
        f"  Brier skill {report['brier_skill']:.3f}, AUC {report['auc']:.3f}",
    ]
    for f in report["per_fold"]:  # type: ignore[union-attr]
        lines.append(f"    fold {f['fold']}: {f['rows']} rows, {f['positives']} positive, "
                     f"Brier skill {f['brier_skill']:.3f}, AUC {f['auc']:.3f}")
    rel = reliability_table(np.asarray(report["p"]), np.asarray(report["y"]))
    lines.append("  reliability (equal-count bins): " + ", ".join(
        f"{r.mean_predicted:.3f}->{r.observed:.3f}" for r in rel.itertuples()))
    lines += [
        f"action sensitivity on {report['recovery_states']} held-out recovery states (speed < "
        f"{RECOVERY_SPEED_KMH} km/h, very-slow pool; diagnostics, not criteria: a model fitted on "
        "shuffled labels shows them too):",
        f"  median risk spread {report['median_spread']:.3f}, reverse and forward differ in "
        f"{100 * report['reverse_forward_differ']:.1f} %, exact ties in "
        f"{100 * report['tie_fraction']:.1f} % of {report['decisions']} arbiter decisions",
    ]
    comp = report.get("baselines")
    if comp:
        lines.append(f"held-out recovery decisions ({comp['rows']} rows of {comp['episodes']} episodes, "
                     f"{comp['positives']} positive): full vs state_only (same state evidence, no action nodes) "
                     "vs shuffled (labels permuted across episodes and cars)")
        for m, f in comp["models"].items():
            lines.append(f"  {m:10s} log-loss {f['log_loss']:.4f}  Brier {f['brier']:.4f}  Brier skill "
                         f"{f['brier_skill']:.3f}  AUC {f['auc']:.3f}")
        for other in ("state_only", "shuffled"):
            mean, lo, hi = comp[f"{other}_minus_full"]
            lines.append(f"  log-loss {other} - full {mean:+.4f} (95 % bootstrap interval over episodes "
                         f"{lo:+.4f} .. {hi:+.4f})")
    return "\n".join(lines)


# ------------------------------------------------------------------ interventional check
#: Spearman's rho the model must reach against the simulator (and the shuffled control miss).
SPEARMAN_CRITERION = 0.6
#: Spearman's rho within one direction (forward vs forward, reverse vs reverse in a state).
SPEARMAN_DIRECTION_CRITERION = 0.4
MIN_CELLS = 20
#: Forced rollouts per cell the interventional criteria need.
MIN_ROLLOUTS = 20


def _spearman(a: pd.Series | np.ndarray, b: pd.Series | np.ndarray) -> float:
    from scipy.stats import spearmanr

    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 3 or len(np.unique(a)) < 2 or len(np.unique(b)) < 2:
        return float("nan")
    return float(spearmanr(a, b).statistic)


def _centred(rows: pd.DataFrame, col: str, keys: list[str]) -> np.ndarray:
    g = rows.groupby(keys)[[col, "measured_rate"]]
    return (rows[[col, "measured_rate"]] - g.transform("mean")).to_numpy(float)


def interventional_check(rows: pd.DataFrame) -> dict[str, object]:
    """Spearman's rho between the model's and the simulator's collision rates over the
    (state, action) cells of ``python -m crrl_mj.envs.intervention``, for the model
    (``p_model``) and the shuffled control (``p_shuffled``); and within one direction: both
    rates centred on the mean of their (state, direction) group, so only the ranking of
    forward against forward and reverse against reverse candidates in the same state counts.
    A ``p_state_only`` column (a model without action nodes) is reported alongside."""
    need = {"p_model", "p_shuffled", "measured_rate", "rollouts"}
    missing = need - set(rows.columns)
    if missing:
        raise KeyError(f"columns {sorted(missing)} missing")
    for col in ("p_model", "p_shuffled"):
        if len(rows) and not np.isfinite(pd.to_numeric(rows[col], errors="coerce")).any():
            # a mode=collect table made without model=: nothing to check, not a vacuous pass
            raise ValueError(f"the interventions table has no {col} values (a mode=collect table made "
                             "without model=?); score it first: python -m crrl_mj.envs.intervention "
                             "rescore=TABLE.csv model=MODEL.npz")
    cells = len(rows)
    r_model = _spearman(rows["p_model"], rows["measured_rate"])
    r_shuffled = _spearman(rows["p_shuffled"], rows["measured_rate"])
    min_rollouts = int(rows["rollouts"].min()) if cells else 0
    enough = cells >= MIN_CELLS and min_rollouts >= MIN_ROLLOUTS
    means = within = direction = direction_shuffled = float("nan")
    if "state_id" in rows.columns and cells >= 3:
        m = rows.groupby("state_id")[["p_model", "measured_rate"]].mean()
        if len(m) >= 3:
            means = _spearman(m["p_model"], m["measured_rate"])
        c = _centred(rows, "p_model", ["state_id"])
        within = _spearman(c[:, 0], c[:, 1])
        keyed = rows.assign(_direction=np.where(rows["throttle"].to_numpy(float) < 0, "reverse", "forward")
                            if "throttle" in rows.columns else "unknown")
        for col in ("p_model", "p_shuffled") if "throttle" in rows.columns else ():
            c = _centred(keyed, col, ["state_id", "_direction"])
            value = _spearman(c[:, 0], c[:, 1])
            if col == "p_model":
                direction = value
            else:
                direction_shuffled = value
    state_only = (_spearman(rows["p_state_only"], rows["measured_rate"])
                  if "p_state_only" in rows.columns else float("nan"))
    regret = oracle_regret(rows) if "state_id" in rows.columns else None
    return {
        "regret": regret,
        "rows": rows, "cells": cells, "min_rollouts": min_rollouts, "enough": enough,
        "spearman_model": r_model, "spearman_shuffled": r_shuffled, "spearman_state_only": state_only,
        "spearman_state_means": means, "spearman_within_states": within,
        "spearman_within_direction": direction, "spearman_within_direction_shuffled": direction_shuffled,
        "model_passes": bool(enough and r_model >= SPEARMAN_CRITERION),
        "shuffled_passes": bool(enough and r_shuffled >= SPEARMAN_CRITERION),
    }  # fmt: skip


def _state_from_row(row: Mapping[str, object]) -> dict[str, object]:
    """The runtime state kept in a row's ``state.*`` columns (NaN cells = absent)."""
    out: dict[str, object] = {}
    for col, value in row.items():
        if not str(col).startswith("state.") or value is None or (isinstance(value, float) and math.isnan(value)):
            continue
        key = str(col)[len("state."):]
        if key in ("in_contact", "contact_moving", "recovering", "approaching"):
            value = value if isinstance(value, (bool, np.bool_)) else str(value).strip().lower() in ("true", "1", "1.0")
        elif isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            value = float(value)
        out[key] = value
    return out


def interventional_comparison(rows: pd.DataFrame, models: Mapping[str, object], *, base_rate: float,
                              resamples: int = 1000, seed: int = 0) -> dict[str, object]:
    """Held-out forced rollouts as recovery decisions with known actions: per model, the
    log-loss and Brier score per rollout of its P(collision | do(a), s) against the
    rollouts' outcomes (cell ``collisions`` of ``rollouts``), Brier skill over
    ``base_rate``, AUC over the cells' rates, and bootstrap intervals (over restored states)
    of the log-loss difference of every other model minus the first."""
    need = {"steer", "throttle", "rollouts", "collisions", "state_id"}
    missing = need - set(rows.columns)
    if missing:
        raise KeyError(f"columns {sorted(missing)} missing")
    n = rows["rollouts"].to_numpy(float)
    k = rows["collisions"].to_numpy(float)
    states = [_state_from_row(r) for _, r in rows.iterrows()]
    actions = rows[["steer", "throttle"]].to_numpy(float)
    out: dict[str, object] = {"cells": len(rows), "rollouts": int(n.sum()), "collisions": int(k.sum()),
                              "states": int(rows["state_id"].nunique()), "models": {}}
    losses = {}
    b = float(np.clip(base_rate, 1e-6, 1 - 1e-6))
    ref = float(((k * (1 - b) ** 2 + (n - k) * b**2).sum()) / n.sum())
    for name, m in models.items():
        p = np.array([float(m.risk(st, a.reshape(1, 2)).collision[0]) for st, a in zip(states, actions, strict=True)])
        pc = np.clip(p, 1e-6, 1 - 1e-6)
        losses[name] = -(k * np.log(pc) + (n - k) * np.log(1 - pc)) / n
        brier = float(((k * (1 - p) ** 2 + (n - k) * p**2).sum()) / n.sum())
        out["models"][name] = {"log_loss": float((losses[name] * n).sum() / n.sum()), "brier": brier,
                               "brier_skill": 1.0 - brier / ref if ref > 0 else float("nan"),
                               "spearman": _spearman(p, k / n)}
    first = next(iter(models))
    for name in list(models)[1:]:
        out[f"{name}_minus_{first}"] = bootstrap_difference(losses[name], losses[first], rows["state_id"].to_numpy(),
                                                            resamples=resamples, seed=seed, weights=n)
    return out


def comparison_criteria(comp: Mapping[str, object]) -> list[Criterion]:
    """The full model beats state_only on held-out forced rollouts (interval above 0) and the
    shuffled control has no skill there."""
    out = []
    if "state_only_minus_full" in comp:
        mean, lo, hi = comp["state_only_minus_full"]  # type: ignore[misc]
        out.append(Criterion("held-out forced rollouts: log-loss state_only - full, 95 % interval low end", lo,
                             f"> 0 (mean {mean:.4f}, interval {lo:.4f} .. {hi:.4f})", bool(np.isfinite(lo) and lo > 0)))
    if "shuffled" in comp["models"]:  # type: ignore[operator]
        out.append(_at_most("held-out forced rollouts: Brier skill of the shuffled control",
                            comp["models"]["shuffled"]["brier_skill"], SHUFFLED_SKILL_MAX))  # type: ignore[index]
    return out


def format_comparison(comp: Mapping[str, object]) -> str:
    lines = [f"held-out forced rollouts as recovery decisions ({comp['cells']} cells, {comp['rollouts']} rollouts, "
             f"{comp['collisions']} collisions, {comp['states']} restored states):"]
    for name, f in comp["models"].items():  # type: ignore[union-attr]
        lines.append(f"  {name:10s} log-loss {f['log_loss']:.4f}  Brier {f['brier']:.4f}  Brier skill "
                     f"{f['brier_skill']:.3f}  Spearman {f['spearman']:.3f}")
    for key, value in comp.items():
        if key.endswith("_minus_full"):
            mean, lo, hi = value  # type: ignore[misc]
            lines.append(f"  log-loss {key[:-len('_minus_full')]} - full {mean:+.4f} (95 % bootstrap interval over "
                         f"states {lo:+.4f} .. {hi:+.4f})")
    return "\n".join(lines)


def oracle_regret(rows: pd.DataFrame) -> pd.DataFrame:
    """Per scenario, the mean regret of a pick against the oracle's over the table's states:
    the measured collision rate of the candidate picked minus the lowest measured rate in
    that state (the oracle restores the state and rolls every candidate out, so its pick is
    the argmin of the measured rates). Picks: the model's and the shuffled control's argmin
    (ties to the first candidate, as the selector), heuristic cycling's first candidate
    (the pool's first entry), and a uniformly random candidate (the mean rate)."""
    out = []
    scen = rows["scenario"] if "scenario" in rows.columns else pd.Series("-", index=rows.index)
    for (scenario, _), g in rows.assign(_scenario=scen).groupby(["_scenario", "state_id"], sort=False):
        rate = g["measured_rate"].to_numpy(float)
        best = rate.min()
        rec = {"scenario": scenario, "model": rate[int(np.argmin(g["p_model"].to_numpy(float)))] - best,
               "heuristic_first": rate[0] - best, "random": rate.mean() - best}
        if "p_shuffled" in g.columns:
            rec["shuffled"] = rate[int(np.argmin(g["p_shuffled"].to_numpy(float)))] - best
        out.append(rec)
    per_state = pd.DataFrame(out)
    if per_state.empty:
        return per_state
    table = per_state.groupby("scenario", sort=False).mean()
    table["states"] = per_state.groupby("scenario", sort=False).size()
    overall = per_state.drop(columns="scenario").mean()
    overall["states"] = len(per_state)
    table.loc["all"] = overall
    return table


def intervention_criteria(check: Mapping[str, object]) -> list[Criterion]:
    """Pass/fail criteria of an ``interventional_check``: enough cells and rollouts, the
    model's Spearman overall and within one direction, and the shuffled control failing."""
    enough = bool(check["enough"])
    return [
        Criterion("interventional cells x rollouts", float(check["cells"]),
                  f">= {MIN_CELLS} cells of >= {MIN_ROLLOUTS} rollouts (min {check['min_rollouts']})", enough),
        _at_least("interventional Spearman, model", float(check["spearman_model"]), SPEARMAN_CRITERION),  # type: ignore[arg-type]
        _at_least("interventional Spearman within one direction, model",
                  float(check["spearman_within_direction"]), SPEARMAN_DIRECTION_CRITERION),  # type: ignore[arg-type]
        Criterion("interventional Spearman, shuffled control", float(check["spearman_shuffled"]),  # type: ignore[arg-type]
                  f"< {SPEARMAN_CRITERION:g}", not bool(check["shuffled_passes"])),
        *([Criterion("regret vs the oracle, model (all scenarios)", float(check["regret"].loc["all", "model"]),
                     f"< a random pick's {float(check['regret'].loc['all', 'random']):.3f}",
                     bool(check["regret"].loc["all", "model"] < check["regret"].loc["all", "random"]))]
          if check.get("regret") is not None and len(check["regret"]) else []),
    ]


def format_interventions(check: Mapping[str, object]) -> str:
    rows: pd.DataFrame = check["rows"]  # type: ignore[assignment]
    cols = [c for c in ("scenario", "state_id", "steer", "throttle", "p_model", "p_state_only", "p_shuffled",
                        "rollouts", "collisions", "measured_rate", "ci_low", "ci_high") if c in rows.columns]
    return "\n".join([
        "interventional table (model vs forced rollouts from restored simulator states):",
        rows[cols].to_string(index=False, float_format=lambda x: f"{x:.3f}"),
        f"  {check['cells']} cells, >= {check['min_rollouts']} rollouts each; Spearman model vs simulator "
        f"{check['spearman_model']:.3f} ({'PASS' if check['model_passes'] else 'FAIL'}, criterion >= "
        f"{SPEARMAN_CRITERION} over >= {MIN_CELLS} cells); shuffled control {check['spearman_shuffled']:.3f} "
        f"({'passes: the check cannot tell' if check['shuffled_passes'] else 'fails, as it must'})",
        f"  within one direction (centred on each state's forward / reverse mean): model "
        f"{check['spearman_within_direction']:.3f} (criterion >= {SPEARMAN_DIRECTION_CRITERION}), shuffled "
        f"{check['spearman_within_direction_shuffled']:.3f}",
        f"  diagnostics: Spearman of the state means {check['spearman_state_means']:.3f}, within states "
        f"(centred on each state's mean) {check['spearman_within_states']:.3f}"
        + (f", state_only model {check['spearman_state_only']:.3f}" if "p_state_only" in rows.columns else ""),
        *(["  regret vs the oracle (measured rate of the pick - the state's lowest), mean over states:",
            check["regret"].to_string(float_format=lambda x: f"{x:.3f}")]
          if check.get("regret") is not None and len(check["regret"]) else []),
    ])  # fmt: skip


def shuffled_model(model: RiskModel, seed: int = 0) -> RiskModel:
    """Control: the same network with the columns of every outcome CPD (collision, off-road)
    randomly permuted across parent configurations (the same marginal numbers attached to
    the wrong states)."""
    from pgmpy.factors.discrete import TabularCPD
    from pgmpy.models import DiscreteBayesianNetwork

    rng = np.random.default_rng(seed)
    net = DiscreteBayesianNetwork()
    net.add_nodes_from(model.network.nodes())
    net.add_edges_from(model.network.edges())
    cpds = []
    for cpd in model.network.get_cpds():
        if cpd.variable[3:] in ("collision", "off_road") and len(cpd.variables) > 1:
            values = cpd.get_values()[:, rng.permutation(cpd.get_values().shape[1])]
            cpd = TabularCPD(cpd.variable, int(cpd.variable_card), values, evidence=list(cpd.variables[1:]),
                             evidence_card=list(cpd.cardinality[1:]), state_names=cpd.state_names)
        cpds.append(cpd)
    net.add_cpds(*cpds)
    return RiskModel(net, vehicle=model.vehicle, bins=model.bins, metadata={"shuffled_control_of": model.metadata})
