"""Statistics over training seeds: interquartile mean, stratified bootstrap CIs, paired tests.

One training seed says little about an RL method (Agarwal et al., 2021, "Deep RL at the edge of
the statistical precipice", the ``rliable`` library). For several training seeds this module
gives, per condition:

- a **score matrix** ``(n_seeds, n_scenarios)``: each cell the mean of a per-episode metric over
  that seed's evaluation episodes in that scenario (:func:`score_matrix`);
- its **interquartile mean** (IQM: the mean of the middle 50 % of all cells; robust to an outlier
  seed, less noisy than the median) and a **stratified bootstrap** percentile interval, which
  resamples seeds with replacement *within each scenario* (rliable's ``StratifiedBootstrap``)
  (:func:`aggregate`);
- a **paired test** between two conditions over seed-paired episodes: the evaluation runs the
  same episode seeds under every condition, so episode ``k`` of training seed ``s`` under C and
  under B form a pair; :func:`paired_wilcoxon` runs the two-sided Wilcoxon signed-rank test on
  the pairs (the independent-samples Mann-Whitney U of :mod:`crrl_mj.eval.stats` stays next to it).

Everything is deterministic for a given ``seed`` of the bootstrap generator.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats as sps

DEFAULT_REPS = 2000
DEFAULT_CONFIDENCE = 0.95


def iqm(values: np.ndarray | Sequence[float]) -> float:
    """Interquartile mean: the mean of the middle 50 % (25 % trimmed each side) of ``values``."""
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        return float("nan")
    return float(sps.trim_mean(x, 0.25))


def mean_score(values: np.ndarray | Sequence[float]) -> float:
    """The plain mean of the finite ``values`` (NaN when none)."""
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def _batched(statistic: Callable[[np.ndarray], float], samples: np.ndarray) -> np.ndarray | None:
    """``statistic`` of every replicate at once, for :func:`iqm` / :func:`mean_score` on finite
    scores (the same numbers as the per-replicate loop, ~100x faster); None otherwise."""
    if statistic not in (iqm, mean_score) or not np.isfinite(samples).all():
        return None
    flat = samples.reshape(samples.shape[0], -1)
    return sps.trim_mean(flat, 0.25, axis=1) if statistic is iqm else flat.mean(axis=1)


@dataclass(frozen=True)
class Interval:
    """A point estimate with a percentile bootstrap interval."""

    estimate: float
    low: float
    high: float
    n_seeds: int


def stratified_bootstrap(scores: np.ndarray, statistic: Callable[[np.ndarray], float] = iqm, *,
                         reps: int = DEFAULT_REPS, confidence: float = DEFAULT_CONFIDENCE,
                         seed: int = 0) -> Interval:
    """Percentile interval of ``statistic`` over a ``(n_seeds, n_scenarios)`` score matrix.

    Each replicate draws ``n_seeds`` rows with replacement independently for every scenario
    column (seeds are exchangeable within a scenario, scenarios are fixed strata).
    """
    matrix = np.asarray(scores, dtype=np.float64)
    if matrix.ndim == 1:
        matrix = matrix[:, None]
    if matrix.ndim != 2 or matrix.shape[0] < 1:
        raise ValueError(f"scores must be a (n_seeds, n_scenarios) matrix, got shape {matrix.shape}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    n_seeds, n_tasks = matrix.shape
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, n_seeds, size=(reps, n_seeds, n_tasks))
    cols = np.broadcast_to(np.arange(n_tasks), rows.shape)
    samples = matrix[rows, cols]  # (reps, n_seeds, n_tasks)
    values = _batched(statistic, samples)
    if values is None:
        values = np.array([statistic(sample) for sample in samples])
    alpha = (1.0 - confidence) / 2.0
    low, high = np.nanquantile(values, [alpha, 1.0 - alpha]) if np.isfinite(values).any() else (np.nan, np.nan)
    return Interval(float(statistic(matrix)), float(low), float(high), n_seeds)


def score_matrix(episodes: pd.DataFrame, metric: str, *, seed_col: str = "train_seed",
                 scenario_col: str = "scenario") -> pd.DataFrame:
    """Per (seed, scenario) mean of ``metric`` over episodes: seeds as rows, scenarios as columns.

    Raises ValueError if a seed lacks a scenario another seed has (the matrix must be complete).
    """
    for col in (metric, seed_col, scenario_col):
        if col not in episodes.columns:
            raise ValueError(f"column {col!r} missing; columns: {', '.join(map(str, episodes.columns))}")
    table = episodes.pivot_table(index=seed_col, columns=scenario_col, values=metric, aggfunc="mean")
    if table.isna().any().any():
        missing = [(s, c) for s in table.index for c in table.columns if pd.isna(table.loc[s, c])]
        raise ValueError(f"incomplete score matrix: no episodes for (seed, scenario) {missing}")
    return table


def aggregate(episodes: pd.DataFrame, metric: str, *, condition_col: str = "condition",
              seed_col: str = "train_seed", scenario_col: str = "scenario", reps: int = DEFAULT_REPS,
              confidence: float = DEFAULT_CONFIDENCE, seed: int = 0) -> pd.DataFrame:
    """Per condition: IQM and mean over the seed x scenario matrix with stratified bootstrap CIs."""
    rows = []
    for condition, group in episodes.groupby(condition_col, sort=True):
        matrix = score_matrix(group, metric, seed_col=seed_col, scenario_col=scenario_col).to_numpy()
        iq = stratified_bootstrap(matrix, iqm, reps=reps, confidence=confidence, seed=seed)
        mean = stratified_bootstrap(matrix, mean_score, reps=reps, confidence=confidence, seed=seed)
        rows.append({condition_col: condition, "metric": metric, "n_seeds": iq.n_seeds,
                     "n_scenarios": matrix.shape[1], "iqm": iq.estimate, "iqm_low": iq.low, "iqm_high": iq.high,
                     "mean": mean.estimate, "mean_low": mean.low, "mean_high": mean.high})
    return pd.DataFrame(rows)


def paired_wilcoxon(first: pd.DataFrame, second: pd.DataFrame, metric: str, *,
                    keys: Sequence[str] = ("train_seed", "scenario", "episode")) -> tuple[float, float, int]:
    """Two-sided Wilcoxon signed-rank test of ``metric`` over pairs matched on ``keys``.

    Returns ``(statistic, p_value, n_pairs)``. p is 1.0 when every pair is equal (no evidence
    of a difference) and NaN with fewer than one usable pair. ValueError when the two sides do
    not hold the same keys (unpaired episodes would silently bias the test).
    """
    keys = list(keys)
    for name, frame in (("first", first), ("second", second)):
        for col in (*keys, metric):
            if col not in frame.columns:
                raise ValueError(f"{name}: column {col!r} missing")
        if frame.duplicated(keys).any():
            raise ValueError(f"{name}: duplicate rows for keys {keys}")
    merged = first[[*keys, metric]].merge(second[[*keys, metric]], on=keys, how="outer",
                                          suffixes=("_first", "_second"), indicator=True)
    unpaired = merged[merged["_merge"] != "both"]
    if len(unpaired):
        raise ValueError(f"{len(unpaired)} episodes have no partner on keys {keys} (e.g. "
                         f"{unpaired[keys].iloc[0].tolist()})")
    a = merged[f"{metric}_first"].to_numpy(np.float64)
    b = merged[f"{metric}_second"].to_numpy(np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if a.size == 0:
        return float("nan"), float("nan"), 0
    if np.all(a == b):
        return 0.0, 1.0, int(a.size)
    result = sps.wilcoxon(a, b, alternative="two-sided")
    return float(result.statistic), float(result.pvalue), int(a.size)


def seed_independent_conditions(config, conditions=None) -> set[str]:
    """The conditions whose V2 plays the same policy for every training seed of ``config``
    (``seeds=[...]``, V2's weights path without ``{seed}``): A and B when ``pretrained`` is one
    file. Their episodes are one episode played once per seed (the same world and episode seeds,
    the same deterministic policy; only B's reward can differ, through the seed's risk model's
    shaping term), so they must count once in a test. Empty without seeds or a weights path."""
    from .conditions import CONDITIONS
    from .config import SEED_PLACEHOLDER

    if not config or not config.get("seeds"):
        return set()
    out = set()
    for name in conditions if conditions is not None else CONDITIONS:
        path = config.get(CONDITIONS[name].policy) if name in CONDITIONS else None
        if path and SEED_PLACEHOLDER not in str(path):
            out.add(name)
    return out


def collapse_seed_replicates(episodes: pd.DataFrame, conditions, *, seed_col: str = "train_seed") -> pd.DataFrame:
    """``episodes`` with each of ``conditions``' episodes counted once: its rows of the training
    seeds merged into one (numeric metrics averaged over the seeds, which leaves every mean of
    the condition unchanged; other columns from the first seed; ``seed_col`` NaN). Other
    conditions' rows are kept as they are."""
    conditions = set(conditions or ())
    if not conditions or seed_col not in episodes.columns:
        return episodes
    mask = episodes["condition"].isin(conditions)
    if not mask.any():
        return episodes
    keys = [k for k in ("condition", "scenario", "episode", "seed", "vehicle") if k in episodes.columns]
    rep = episodes[mask].sort_values(seed_col, kind="stable")
    agg = {c: ("mean" if pd.api.types.is_numeric_dtype(rep[c]) and not pd.api.types.is_bool_dtype(rep[c])
               else "first") for c in rep.columns if c not in keys and c != seed_col}
    merged = rep.groupby(keys, sort=False, dropna=False).agg(agg).reset_index()
    merged[seed_col] = np.nan
    out = pd.concat([episodes[~mask], merged[list(episodes.columns)]], ignore_index=True)
    return out


__all__ = ["Interval", "aggregate", "collapse_seed_replicates", "iqm", "mean_score", "paired_wilcoxon",
           "score_matrix", "seed_independent_conditions", "stratified_bootstrap"]
