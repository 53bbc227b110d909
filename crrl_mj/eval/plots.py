"""The paper's figures from per-episode metrics (matplotlib, Agg backend, PNG files).

- ``reward_violins.png``: reward distributions of every condition, one panel per scenario
  (violins, individual episodes as dots, means as black diamonds);
- ``c_vs_b_boxplots.png``: C vs B, the key comparison (same recovery, different weights);
- ``d_vs_c_boxplots.png``: D vs C, the effect of causal inference at runtime;
- ``four_condition_bars.png``: mean of each metric per condition and scenario, std error bars;
- ``tjunction_deep_dive.png``: all four conditions at the T-junction, per-episode boxplots.

Each function returns the written path, or None when the conditions/scenarios it needs were
not run.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless; must precede pyplot

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from .conditions import CONDITION_COLOURS  # noqa: E402
from .metrics import METRICS  # noqa: E402
from .tables import scenario_label  # noqa: E402

BOX_METRICS = ("reward", "distance_m", "mean_speed_kmh", "stalled_pct", "off_road_pct")
DEEP_DIVE_METRICS = (*BOX_METRICS, "collisions")
DPI = 110


def _values(episodes: pd.DataFrame, condition: str, scenario: str, metric: str) -> np.ndarray:
    group = episodes[(episodes["condition"] == condition) & (episodes["scenario"] == scenario)]
    values = pd.to_numeric(group[metric], errors="coerce").to_numpy(np.float64)
    return values[np.isfinite(values)]


def _present(episodes: pd.DataFrame, conditions: Sequence[str]) -> list[str]:
    have = set(episodes["condition"])
    return [c for c in conditions if c in have]


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _jitter(n: int, centre: float, seed: int) -> np.ndarray:
    return centre + np.random.default_rng(seed).uniform(-0.08, 0.08, n)


def reward_violins(episodes: pd.DataFrame, folder: Path, conditions: Sequence[str],
                   scenarios: Sequence[str]) -> Path | None:
    conditions = _present(episodes, conditions)
    if not conditions or not scenarios:
        return None
    fig, axes = plt.subplots(1, len(scenarios), figsize=(4.2 * len(scenarios), 3.8), squeeze=False)
    for ax, scenario in zip(axes[0], scenarios, strict=True):
        for i, condition in enumerate(conditions):
            values = _values(episodes, condition, scenario, "reward")
            colour = CONDITION_COLOURS.get(condition, "grey")
            if len(values) >= 2 and np.ptp(values) > 0:  # a KDE needs spread
                body = ax.violinplot([values], positions=[i], widths=0.8, showextrema=False)
                for patch in body["bodies"]:
                    patch.set_facecolor(colour)
                    patch.set_alpha(0.35)
            if len(values):
                ax.scatter(_jitter(len(values), i, i), values, s=10, color=colour, alpha=0.8, zorder=3)
                ax.scatter([i], [values.mean()], marker="D", s=40, color="black", zorder=4)
        ax.set_xticks(range(len(conditions)), conditions)
        ax.set_title(scenario_label(scenario))
        ax.set_ylabel("Episode reward")
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle("Reward distributions per condition (dots: episodes, diamonds: means)")
    return _save(fig, folder / "reward_violins.png")


def paired_boxplots(episodes: pd.DataFrame, folder: Path, pair: tuple[str, str],
                    scenarios: Sequence[str], name: str, title: str,
                    metrics: Sequence[str] = BOX_METRICS) -> Path | None:
    """Rows = scenarios, columns = metrics; the two conditions side by side in each panel."""
    if len(_present(episodes, pair)) < 2 or not scenarios:
        return None
    fig, axes = plt.subplots(len(scenarios), len(metrics),
                             figsize=(3.0 * len(metrics), 2.6 * len(scenarios)), squeeze=False)
    for r, scenario in enumerate(scenarios):
        for c, metric in enumerate(metrics):
            ax = axes[r][c]
            data = [_values(episodes, cond, scenario, metric) for cond in pair]
            _boxes(ax, data, pair)
            if r == 0:
                ax.set_title(METRICS[metric].title, fontsize=9)
            if c == 0:
                ax.set_ylabel(scenario_label(scenario))
    fig.suptitle(title)
    return _save(fig, folder / name)


def _boxes(ax, data: list[np.ndarray], conditions: Sequence[str]) -> None:
    positions = list(range(len(conditions)))
    kept = [(p, d) for p, d in zip(positions, data, strict=True) if len(d)]
    if kept:
        box = ax.boxplot([d for _, d in kept], positions=[p for p, _ in kept], widths=0.6,
                         patch_artist=True, showfliers=False)
        for patch, (p, _) in zip(box["boxes"], kept, strict=True):
            patch.set_facecolor(CONDITION_COLOURS.get(conditions[p], "grey"))
            patch.set_alpha(0.45)
        for p, d in kept:
            ax.scatter(_jitter(len(d), p, p), d, s=6, color="black", alpha=0.6, zorder=3)
    ax.set_xticks(positions, list(conditions))
    ax.grid(axis="y", alpha=0.3)


def four_condition_bars(episodes: pd.DataFrame, folder: Path, conditions: Sequence[str],
                        scenarios: Sequence[str], metrics: Sequence[str] = DEEP_DIVE_METRICS
                        ) -> Path | None:
    conditions = _present(episodes, conditions)
    if not conditions or not scenarios:
        return None
    ncols = min(3, len(metrics))
    nrows = -(-len(metrics) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.4 * ncols, 3.4 * nrows), squeeze=False)
    for ax in axes.flat[len(metrics):]:
        ax.set_visible(False)
    width = 0.8 / len(conditions)
    x = np.arange(len(scenarios))
    for ax, metric in zip(axes.flat, metrics, strict=False):
        for i, condition in enumerate(conditions):
            stats = [_values(episodes, condition, s, metric) for s in scenarios]
            means = [v.mean() if len(v) else np.nan for v in stats]
            stds = [v.std(ddof=1) if len(v) > 1 else 0.0 for v in stats]
            ax.bar(x + (i - (len(conditions) - 1) / 2) * width, means, width, yerr=stds,
                   capsize=2, label=condition, color=CONDITION_COLOURS.get(condition, "grey"),
                   alpha=0.85)
        ax.set_xticks(x, [scenario_label(s) for s in scenarios], fontsize=8)
        ax.set_title(METRICS[metric].title, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Four-condition comparison (mean over episodes, error bars: std)")
    return _save(fig, folder / "four_condition_bars.png")


def tjunction_deep_dive(episodes: pd.DataFrame, folder: Path, conditions: Sequence[str],
                        scenarios: Sequence[str], metrics: Sequence[str] = DEEP_DIVE_METRICS
                        ) -> Path | None:
    conditions = _present(episodes, conditions)
    if "tjunction" not in scenarios or not conditions:
        return None
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.0 * len(metrics), 3.4), squeeze=False)
    for ax, metric in zip(axes[0], metrics, strict=True):
        _boxes(ax, [_values(episodes, c, "tjunction", metric) for c in conditions], conditions)
        ax.set_title(METRICS[metric].title, fontsize=9)
    fig.suptitle("T-junction: all conditions, per-episode distributions")
    return _save(fig, folder / "tjunction_deep_dive.png")


def build_plots(episodes: pd.DataFrame, folder: str | Path, conditions: Sequence[str],
                scenarios: Sequence[str]) -> tuple[list[Path], list[str]]:
    """Write every figure the run allows into ``folder``; returns the paths and skip notes."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    jobs = (
        ("reward_violins.png", lambda: reward_violins(episodes, folder, conditions, scenarios),
         "any condition"),
        ("c_vs_b_boxplots.png", lambda: paired_boxplots(
            episodes, folder, ("B", "C"), scenarios, "c_vs_b_boxplots.png",
            "C vs B: effect of causal training (same heuristic recovery)"), "conditions B and C"),
        ("d_vs_c_boxplots.png", lambda: paired_boxplots(
            episodes, folder, ("C", "D"), scenarios, "d_vs_c_boxplots.png",
            "D vs C: effect of causal inference at runtime (same weights)"), "conditions C and D"),
        ("four_condition_bars.png", lambda: four_condition_bars(episodes, folder, conditions, scenarios),
         "any condition"),
        ("tjunction_deep_dive.png", lambda: tjunction_deep_dive(episodes, folder, conditions, scenarios),
         "scenario tjunction"),
    )
    paths, skipped = [], []
    for name, job, needs in jobs:
        path = job()
        if path is None:
            skipped.append(f"{name}: needs {needs}")
        else:
            paths.append(path)
    return paths, skipped
