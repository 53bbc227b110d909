"""The training-seed part of an evaluation (``seeds=[...]``): ``multiseed.md`` and its tables.

With several training seeds, :func:`crrl_mj.eval.runner.run_evaluation` plays every seed's
models on the same episode seeds and calls :func:`build_multiseed_report`, which writes (V2's
metrics, the evaluated vehicle):

- ``tables/multiseed_per_seed.{md,csv}``: per condition, training seed and scenario, the mean of
  each core metric over that seed's episodes;
- ``tables/multiseed_aggregate.{md,csv}``: per condition and metric, the interquartile mean and
  the mean over the seed x scenario score matrix with stratified bootstrap 95 % intervals
  (:func:`crrl_mj.eval.multiseed.aggregate`, rliable's recipe);
- ``tables/multiseed_paired.{md,csv}``: per comparison (B vs A, C vs B, D vs C, D vs A) and
  metric, the two-sided Wilcoxon signed-rank test over episodes paired on (training seed,
  scenario, episode) next to the independent-samples Mann-Whitney U on the same episodes, with
  Holm-adjusted Wilcoxon p-values over the table;
- ``multiseed.md`` with all three and the models of every seed (path + digest), and a short
  "Training seeds" section appended to ``report.md`` pointing at it.

The episode-level tables of ``report.md`` pool the episodes of every seed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .conditions import COMPARISON_PURPOSE, COMPARISONS
from .config import MODEL_KEYS, SCENARIO_PLACEHOLDER, scenario_path, seed_path
from .metrics import CORE_METRICS
from .multiseed import (
    DEFAULT_REPS,
    aggregate,
    collapse_seed_replicates,
    paired_wilcoxon,
    seed_independent_conditions,
)
from .stats import holm, mann_whitney
from .tables import Table, fmt, to_markdown

SEED_COL = "train_seed"
PAIR_KEYS = (SEED_COL, "scenario", "episode")
EPISODE_SEED_COL = "seed"
"""The episode's reset seed (``episodes.csv``): also a pair key where the frame has it, so a pair
is the same episode seed, not only the same episode index."""


def _v2(episodes: pd.DataFrame, vehicle: str) -> pd.DataFrame:
    ev = episodes[episodes["vehicle"] == vehicle] if "vehicle" in episodes else episodes
    if SEED_COL not in ev.columns:
        raise ValueError(f"episodes have no {SEED_COL!r} column (evaluate with seeds=[...])")
    return ev


def per_seed_table(ev: pd.DataFrame, metrics: Sequence[str] = CORE_METRICS) -> Table:
    data = (ev.groupby(["condition", SEED_COL, "scenario"], sort=True)
            .agg(episodes=("episode", "size"), **{m: (m, "mean") for m in metrics}).reset_index())
    display = data.copy()
    for m in metrics:
        display[m] = [fmt(v) for v in data[m]]
    return Table("multiseed_per_seed", "Per training seed: mean over each seed's episodes", data, display,
                 ["one row per condition, training seed and scenario (V2)"])


def aggregate_table(ev: pd.DataFrame, metrics: Sequence[str] = CORE_METRICS, *, reps: int = DEFAULT_REPS,
                    boot_seed: int = 0) -> Table:
    data = pd.concat([aggregate(ev, m, seed_col=SEED_COL, reps=reps, seed=boot_seed) for m in metrics],
                     ignore_index=True)
    display = pd.DataFrame({
        "condition": data["condition"], "metric": data["metric"], "seeds": data["n_seeds"],
        "scenarios": data["n_scenarios"],
        "IQM [95% CI]": [f"{fmt(a)} [{fmt(lo)}, {fmt(hi)}]" for a, lo, hi in zip(data["iqm"], data["iqm_low"], data["iqm_high"], strict=True)],
        "mean [95% CI]": [f"{fmt(a)} [{fmt(lo)}, {fmt(hi)}]" for a, lo, hi in zip(data["mean"], data["mean_low"], data["mean_high"], strict=True)],
    })
    return Table("multiseed_aggregate", "Aggregate over training seeds: IQM and mean, stratified bootstrap CIs",
                 data, display,
                 [f"score matrix: training seeds x scenarios, each cell the mean over that seed's episodes; "
                  f"{reps} bootstrap replicates resampling seeds within each scenario (percentile 95 % CI)"])


def paired_table(ev: pd.DataFrame, metrics: Sequence[str] = CORE_METRICS,
                 comparisons: Sequence[tuple[str, str]] = COMPARISONS,
                 seed_independent: Sequence[str] = ()) -> Table:
    """Per comparison and metric, the paired Wilcoxon and the Mann-Whitney U. A comparison
    with a ``seed_independent`` side (:func:`crrl_mj.eval.multiseed.seed_independent_conditions`:
    the same episode played once per seed) pairs episodes, each side averaged over the training
    seeds, so a replayed episode counts once; otherwise (D vs C) it pairs (training seed,
    episode)."""
    present = set(ev["condition"])
    with_seed = (*PAIR_KEYS, EPISODE_SEED_COL) if EPISODE_SEED_COL in ev.columns else PAIR_KEYS
    rows: list[dict[str, Any]] = []
    for a, b in comparisons:
        if a not in present or b not in present:
            continue
        first, second = ev[ev["condition"] == a], ev[ev["condition"] == b]
        keys = with_seed
        unit = "training seed x episode"
        if a in seed_independent or b in seed_independent:
            first, second = collapse_seed_replicates(first, {a}), collapse_seed_replicates(second, {b})
            keys = tuple(k for k in with_seed if k != SEED_COL)
            unit = "episode (mean over training seeds)"
        for m in metrics:
            try:
                w, p_w, n = paired_wilcoxon(first, second, m, keys=keys)
            except ValueError as exc:  # unpaired episodes: reported, not silently tested
                w, p_w, n = float("nan"), float("nan"), 0
                note = str(exc)
            else:
                note = ""
            u, p_u = mann_whitney(first[m], second[m])
            rows.append({"comparison": f"{a} vs {b}", "purpose": COMPARISON_PURPOSE.get((a, b), ""), "metric": m,
                         "unit": unit, "pairs": n, "mean_first": float(first[m].mean()),
                         "mean_second": float(second[m].mean()),
                         "mean_diff": float(first[m].mean() - second[m].mean()),
                         "wilcoxon_W": w, "wilcoxon_p": p_w, "mannwhitney_U": u, "mannwhitney_p": p_u,
                         "note": note})
    data = pd.DataFrame(rows)
    if data.empty:
        data = pd.DataFrame(columns=["comparison", "purpose", "metric", "unit", "pairs", "mean_first", "mean_second",
                                     "mean_diff", "wilcoxon_W", "wilcoxon_p", "wilcoxon_p_holm",
                                     "mannwhitney_U", "mannwhitney_p", "note"])
    else:
        data.insert(data.columns.get_loc("wilcoxon_p") + 1, "wilcoxon_p_holm", holm(data["wilcoxon_p"].to_numpy()))
    display = pd.DataFrame({
        "comparison": data["comparison"], "metric": data["metric"], "pair unit": data["unit"], "pairs": data["pairs"],
        "first": [fmt(v) for v in data["mean_first"]], "second": [fmt(v) for v in data["mean_second"]],
        "Wilcoxon W": [fmt(v, 1) for v in data["wilcoxon_W"]], "Wilcoxon p": [_p(v) for v in data["wilcoxon_p"]],
        "Wilcoxon p (Holm)": [_p(v) for v in data["wilcoxon_p_holm"]],
        "Mann-Whitney p": [_p(v) for v in data["mannwhitney_p"]],
    })
    return Table("multiseed_paired", "Paired test over seed-paired episodes (Wilcoxon) next to Mann-Whitney U",
                 data, display,
                 ["pairs: the same (training seed, scenario, episode seed) under both conditions, or where a "
                  "condition plays the same policy for every seed (the pretrained A and B) the same (scenario, "
                  "episode seed), each side averaged over the seeds, so a replayed episode counts once; the "
                  "Mann-Whitney U on the same values; two-sided tests; Holm over every Wilcoxon test of this table"])


def _p(value) -> str:
    if value is None or not np.isfinite(value):
        return "n/a"
    return f"{value:.2g}" if value < 0.001 else f"{value:.3f}"


def _models(config: Mapping[str, Any], seeds: Sequence[int], scenarios: Sequence[str]) -> pd.DataFrame:
    from .report import file_digest

    rows = []
    for seed in seeds:
        for role in MODEL_KEYS:
            path = seed_path(config.get(role), seed)
            if not path:
                continue
            for scenario in scenarios if SCENARIO_PLACEHOLDER in path else [None]:
                resolved = scenario_path(path, scenario) if scenario else path
                rows.append({"seed": seed, "role": role + (f" ({scenario})" if scenario else ""),
                             "path": resolved, "digest": file_digest(resolved)})
    return pd.DataFrame(rows)


TRAINING_CURVE_WINDOW = 50
"""Episodes in the trailing moving average of the training curves (the paper's figure: 50)."""


def training_run_dir(checkpoint: str | Path | None) -> Path | None:
    """The training run folder of a checkpoint ``<run>/checkpoints/<name>.pt`` (which holds the
    per-episode ``episodes.json``), or None when ``checkpoint`` is not laid out that way."""
    if not checkpoint:
        return None
    path = Path(checkpoint)
    run = path.parent.parent if path.parent.name == "checkpoints" else path.parent
    return run if (run / "episodes.json").is_file() else None


def training_curves(config: Mapping[str, Any], seeds: Sequence[int], scenarios: Sequence[str], *,
                    role: str = "causal_trained", window: int = TRAINING_CURVE_WINDOW
                    ) -> pd.DataFrame:
    """Per scenario and training episode: the V1 and V2 episode-reward moving averages of every
    seed's training run (found from the ``role`` checkpoint paths), their mean over seeds and a
    95 % t-interval over seeds. Long frame; empty when no seed's run folder has
    ``episodes.json``. Seeds are cut to the shortest run of the scenario so every point
    averages the same seeds."""
    import json

    from scipy import stats as sps

    from crrl_mj.train.plots import moving_average

    rows = []
    for scenario in scenarios:
        per_vehicle: dict[str, list[np.ndarray]] = {"v1": [], "v2": []}
        used = []
        for seed in seeds:
            path = seed_path(config.get(role), seed)
            run = training_run_dir(scenario_path(path, scenario) if path else None)
            if run is None:
                continue
            episodes = [e for e in json.loads((run / "episodes.json").read_text())
                        if e.get("scenario", scenario) == scenario]
            if not episodes:
                continue
            used.append(seed)
            for v in per_vehicle:
                per_vehicle[v].append(moving_average([float(e.get(f"reward_{v}", np.nan)) for e in episodes],
                                                     window))
        if not used:
            continue
        n = min(len(c) for c in per_vehicle["v2"])
        for v, curves in per_vehicle.items():
            stack = np.stack([c[:n] for c in curves])
            mean = stack.mean(axis=0)
            if len(curves) > 1:
                half = sps.t.ppf(0.975, len(curves) - 1) * stack.std(axis=0, ddof=1) / np.sqrt(len(curves))
            else:
                half = np.full(n, np.nan)
            rows += [{"scenario": scenario, "vehicle": v, "episode": i + 1, "seeds": len(curves),
                      "mean": float(mean[i]), "low": float(mean[i] - half[i]), "high": float(mean[i] + half[i]),
                      **{f"seed_{s}": float(stack[k, i]) for k, s in enumerate(used)}}
                     for i in range(n)]
    return pd.DataFrame(rows)


def plot_training_curves(curves: pd.DataFrame, path: str | Path, *, window: int = TRAINING_CURVE_WINDOW) -> Path:
    """One panel per scenario: every seed's V2 curve (thin), the mean over seeds with its 95 %
    band for V2 and V1."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = list(dict.fromkeys(curves["scenario"]))
    fig, axes = plt.subplots(1, len(scenarios), figsize=(max(6.5, 5 * len(scenarios)), 4), squeeze=False)
    for ax, scenario in zip(axes[0], scenarios, strict=True):
        for v, label, colour in (("v1", "V1 frozen pretrained", "tab:blue"), ("v2", "V2 causal training", "tab:red")):
            c = curves[(curves["scenario"] == scenario) & (curves["vehicle"] == v)]
            seed_cols = [k for k in c.columns if k.startswith("seed_") and c[k].notna().any()]
            if v == "v2":
                for k in seed_cols:
                    ax.plot(c["episode"], c[k], color=colour, lw=0.6, alpha=0.35)
            n_seeds = int(c["seeds"].iloc[0]) if len(c) else 0
            ax.plot(c["episode"], c["mean"], color=colour, lw=2, label=f"{label}, mean of {n_seeds} seeds")
            if n_seeds > 1:
                ax.fill_between(c["episode"], c["low"], c["high"], color=colour, alpha=0.2)
        ax.set_title(scenario)
        ax.set_xlabel("training episode")
        ax.set_ylabel(f"episode reward ({window}-episode moving average)")
        ax.legend(fontsize=8)
    fig.suptitle("Causal training over seeds (band: 95 % t-interval over seeds)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def build_multiseed_report(run_dir: str | Path, episodes: pd.DataFrame, *, config: Mapping[str, Any],
                           conditions: Sequence[str] | None = None, vehicle: str = "v2",
                           reps: int = DEFAULT_REPS, boot_seed: int = 0) -> Path:
    """Write the multi-seed tables and ``multiseed.md`` into ``run_dir``; its path."""
    run_dir = Path(run_dir)
    ev = _v2(episodes, vehicle)
    if conditions:
        ev = ev[ev["condition"].isin(conditions)]
    seeds = sorted(int(s) for s in ev[SEED_COL].unique())
    scenarios = list(dict.fromkeys(ev["scenario"]))
    replayed = seed_independent_conditions(config, sorted(set(ev["condition"])))
    tables = [per_seed_table(ev), aggregate_table(ev, reps=reps, boot_seed=boot_seed),
              paired_table(ev, seed_independent=replayed)]
    (run_dir / "tables").mkdir(parents=True, exist_ok=True)
    for table in tables:
        table.write(run_dir / "tables")
    lines = ["# CRRL evaluation over training seeds", "",
             f"Training seeds {', '.join(map(str, seeds))}; scenarios {', '.join(scenarios)}; conditions "
             f"{', '.join(sorted(set(ev['condition'])))}. Every seed's models played the same episode seeds, so "
             "episodes are paired across conditions and seeds. Metrics are V2's.", ""]
    for table in tables:
        lines += [table.markdown("##"), f"Files: `tables/{table.name}.md`, `tables/{table.name}.csv`", ""]
    curves = training_curves(config, seeds, scenarios)
    if not curves.empty:
        curves.to_csv(run_dir / "tables" / "training_curves_seeds.csv", index=False)
        plot = plot_training_curves(curves, run_dir / "plots" / "training_curves_seeds.png")
        last = curves.groupby(["scenario", "vehicle"]).tail(1)
        lines += ["## Training curves over seeds", "",
                  f"V1 and V2 episode reward during causal training, {TRAINING_CURVE_WINDOW}-episode moving "
                  "average, mean over the seeds' runs with a 95 % t-interval (from each seed's "
                  "`episodes.json` next to its `causal_trained` checkpoint). Last point:", "",
                  to_markdown(pd.DataFrame({
                      "scenario": last["scenario"], "vehicle": last["vehicle"], "episode": last["episode"],
                      "seeds": last["seeds"], "mean [95% CI]": [f"{fmt(m)} [{fmt(lo)}, {fmt(hi)}]" for m, lo, hi in
                                                             zip(last["mean"], last["low"], last["high"], strict=True)]})),
                  "", f"![training curves over seeds](plots/{plot.name})", ""]
    models = _models(config, seeds, scenarios)
    if not models.empty:
        lines += ["## Models per seed", "", to_markdown(models), ""]
    path = run_dir / "multiseed.md"
    path.write_text("\n".join(lines))
    report = run_dir / "report.md"
    if report.is_file():
        with report.open("a") as f:
            f.write("\n## Training seeds\n\n"
                    f"{len(seeds)} training seeds ({', '.join(map(str, seeds))}); the tables above pool their "
                    "episodes. Per-seed results, the aggregate (IQM, stratified bootstrap CIs) and the paired "
                    "Wilcoxon tests: `multiseed.md`.\n\n" + tables[1].markdown("###"))
    return path


__all__ = ["aggregate_table", "build_multiseed_report", "paired_table", "per_seed_table",
           "plot_training_curves", "training_curves", "training_run_dir"]
