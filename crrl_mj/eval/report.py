"""Everything the run folder gets from the per-episode metrics: tables, plots, ``report.md``.

:func:`build_report` depends only on the per-episode frame (as read from the MCAP files by
:mod:`crrl_mj.eval.metrics`) and the run's config, so a report can be rebuilt from
``episodes.csv`` alone.

Layout of a run folder::

    config.yaml          the resolved config
    episodes.csv         per-episode metrics, both vehicles (tables use V2)
    tables/<name>.md     the paper's tables, Markdown ...
    tables/<name>.csv    ... and CSV
    tables/beside_paper.*      our numbers beside the paper's (crrl_mj.eval.paper)
    tables/paper_agreement.*   per paper table, how many comparisons point the paper's way
    plots/<name>.png     the figures
    mcap/                one MCAP file per worker task (every step of every episode)
    report.md            all of it together, with the config and the versions used
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import platform
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pandas as pd

from .conditions import COMPARISON_PURPOSE, COMPARISONS, CONDITIONS
from .config import MODEL_KEYS, SCENARIO_PLACEHOLDER, scenario_path
from .metrics import CORE_METRICS, MAX_PLAUSIBLE_SPEED_KMH, STALL_SPEED_KMH
from .multiseed import collapse_seed_replicates, seed_independent_conditions
from .paper import agreement_lines, beside_the_paper
from .plots import build_plots
from .stats import compare
from .tables import Table, build_tables, to_markdown

EVALUATED_VEHICLE = "v2"

VERSION_PACKAGES = (
    "crrl_mj", "numpy", "scipy", "pandas", "matplotlib", "hydra-core", "omegaconf", "mujoco",
    "dm-control", "torch", "gymnasium", "mcap", "rsl-rl-lib", "pgmpy",
)


@dataclass
class ReportResult:
    """What :func:`build_report` wrote."""

    report_path: Path
    tables: dict[str, tuple[Path, Path]] = field(default_factory=dict)
    plots: list[Path] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    statistics: pd.DataFrame | None = None
    excluded: pd.DataFrame | None = None
    """The episodes left out as invalid (:func:`exclude_invalid`), one row per episode."""


EPISODE_KEYS = ("scenario", "episode", "train_seed")
"""What names an episode across conditions (``train_seed`` only with several seeds)."""


def exclude_invalid(episodes: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Leave out every episode whose physics diverged, in *every* condition.

    An episode is invalid when any of its vehicles has ``diverged`` true (a step flagged
    ``physics_diverged``, a non-finite or an implausible speed; see
    :mod:`crrl_mj.eval.metrics`); frames from before that column existed are judged by
    ``max_speed_kmh`` / ``mean_speed_kmh`` above :data:`MAX_PLAUSIBLE_SPEED_KMH`. The same
    episode (scenario, episode index and training seed) is dropped from all conditions, so the
    conditions keep equal, paired samples; a blow-up says nothing about any condition.

    Returns ``(kept, excluded)``: ``excluded`` has one row per invalid (condition, episode key)
    with the reason.
    """
    bad = pd.Series(False, index=episodes.index)
    reasons = pd.Series("", index=episodes.index)
    if "diverged" in episodes:
        flag = episodes["diverged"].fillna(False).astype(bool)
        bad |= flag
        reasons[flag] = "physics diverged"
    for column in ("max_speed_kmh", "mean_speed_kmh"):
        if column in episodes:
            fast = pd.to_numeric(episodes[column], errors="coerce") > MAX_PLAUSIBLE_SPEED_KMH
            reasons[fast & ~bad] = f"{column} > {MAX_PLAUSIBLE_SPEED_KMH:g}"
            bad |= fast
    keys = [k for k in EPISODE_KEYS if k in episodes]
    columns = ["condition", *keys, "vehicle", "reason"]
    if not bad.any():
        return episodes, pd.DataFrame(columns=columns)
    offenders = episodes.loc[bad, keys].drop_duplicates()
    hit = episodes[keys].merge(offenders.assign(_bad=True), on=keys, how="left")["_bad"]
    drop = hit.fillna(False).astype(bool).to_numpy()
    excluded = episodes.loc[bad].assign(reason=reasons[bad])
    excluded = excluded[[c for c in columns if c in excluded]]
    return episodes.loc[~drop], excluded.reset_index(drop=True)


def versions() -> dict[str, str]:
    """Python, platform, git revision and the installed versions of the relevant packages."""
    from crrl_mj.telemetry import git_revision

    out = {"python": sys.version.split()[0], "platform": platform.platform(),
           "git_rev": git_revision()}
    for name in VERSION_PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def file_digest(path: str | Path | None) -> str:
    """``sha256:<first 16 hex>`` of a file, or ``"-"``."""
    if path is None or not Path(path).is_file():
        return "-"
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()[:16]


def _yaml(config: Mapping[str, Any]) -> str:
    from omegaconf import OmegaConf

    return OmegaConf.to_yaml(OmegaConf.create(json.loads(json.dumps(dict(config), default=str))))


def build_report(
    run_dir: str | Path,
    episodes: pd.DataFrame,
    *,
    config: Mapping[str, Any],
    versions_used: Mapping[str, str] | None = None,
    timing: Mapping[str, float] | None = None,
    holm_family: str = "all",
    vehicle: str = EVALUATED_VEHICLE,
) -> ReportResult:
    """Write ``tables/``, ``plots/`` and ``report.md`` into ``run_dir`` from per-episode metrics.

    Args:
        episodes: per-episode metrics with ``condition``, ``scenario``, ``episode`` and
            ``vehicle`` columns (other vehicles than ``vehicle`` are ignored).
        config: the run's config (written into the report).
        versions_used: default :func:`versions`.
        timing: optional figures for the report (``wall_s``, ``episodes_per_s``, ...).
        holm_family: ``"all"`` or ``"comparison"`` (see :func:`crrl_mj.eval.stats.compare`).
    """
    run_dir = Path(run_dir)
    episodes, excluded = exclude_invalid(episodes)
    tables_dir, plots_dir = run_dir / "tables", run_dir / "plots"
    tables_dir.mkdir(parents=True, exist_ok=True)
    plots_dir.mkdir(parents=True, exist_ok=True)
    ev = episodes[episodes["vehicle"] == vehicle] if "vehicle" in episodes else episodes
    if ev.empty:
        raise ValueError(f"no episodes of vehicle {vehicle!r} to report")
    conditions = [c for c in config.get("conditions", CONDITIONS) if c in set(ev["condition"])]
    scenarios = [s for s in config.get("scenarios", dict.fromkeys(ev["scenario"]))
                 if s in set(ev["scenario"])]
    # with seeds=[...], a condition that plays one policy for every seed (the pretrained A and
    # B) replays each episode once per seed: count it once in every table, plot and test
    replayed = sorted(seed_independent_conditions(config, conditions))
    ev = collapse_seed_replicates(ev, replayed)

    stats = compare(ev, COMPARISONS, CORE_METRICS, scenarios, holm_family=holm_family)
    tables, skipped_tables = build_tables(ev, stats, scenarios, conditions)
    written = {t.name: t.write(tables_dir) for t in tables}
    paper_tables = beside_the_paper(tables, scenarios)
    written.update({t.name: t.write(tables_dir) for t in paper_tables})
    plots, skipped_plots = build_plots(ev, plots_dir, conditions, scenarios)

    recovery_lines, recovery_plots = _recovery_section(ev, plots_dir, conditions, vehicle, run_dir)
    plots = [*plots, *recovery_plots]
    report_path = run_dir / "report.md"
    report_path.write_text(_report_text(
        run_dir, ev, tables, plots, skipped_tables + skipped_plots, config,
        dict(versions_used) if versions_used is not None else versions(), timing or {},
        holm_family, vehicle, conditions, scenarios, agreement_lines(paper_tables),
        excluded, replayed,
    ) + "\n".join(recovery_lines))
    return ReportResult(report_path, written, plots, skipped_tables + skipped_plots, stats,
                        excluded)


def _recovery_section(ev: pd.DataFrame, plots_dir: Path, conditions: Sequence[str],
                      vehicle: str, run_dir: Path | None = None) -> tuple[list[str], list[Path]]:
    """Per condition, the recovery diagnostics of its MCAP logs (docs/recovery.md):
    durations per trigger, outcomes, reverse usage, respawns, longest contact, reward vs
    contact steps; one plot each. Needs the ``mcap`` column (absent when the report is
    rebuilt from a bare frame: then nothing); a relative path is the run folder's
    (``episodes.csv`` names them so), not the working directory's."""
    if "mcap" not in ev:
        return [], []
    from crrl_mj.train.plots import plot_recovery_diagnostics

    from .metrics import recovery_diagnostics, recovery_table

    lines = ["", "## Recovery diagnostics", "",
             f"From the MCAP logs of each condition ({vehicle}'s recoveries, both egos' contact)."]
    plots: list[Path] = []
    for condition in conditions:
        paths = [Path(p) if run_dir is None or Path(p).is_absolute() else Path(run_dir) / p
                 for p in ev.loc[ev["condition"] == condition, "mcap"] if isinstance(p, str)]
        files = sorted({str(p) for p in paths if p.is_file()})
        if not files:
            continue
        diag = recovery_diagnostics(files, recovery_vehicles=[vehicle])
        plot = plot_recovery_diagnostics(diag, plots_dir / f"recovery_{condition}.png", vehicle=vehicle,
                                         title=f"Recovery diagnostics: condition {condition}")
        plots.append(plot)
        lines += ["", f"### Condition {condition}", "", recovery_table(diag), "",
                  f"![recovery diagnostics {condition}](plots/{plot.name})"]
    return (lines + [""], plots) if plots else ([], [])


def _count_range(counts: pd.Series) -> str:
    if counts.empty:
        return "0"
    low, high = int(counts.min()), int(counts.max())
    return str(low) if low == high else f"{low}-{high}"


def _report_text(run_dir: Path, ev: pd.DataFrame, tables: Sequence[Table], plots: Sequence[Path],
                 skipped: Sequence[str], config: Mapping[str, Any], versions_used: Mapping[str, str],
                 timing: Mapping[str, float], holm_family: str, vehicle: str,
                 conditions: Sequence[str], scenarios: Sequence[str],
                 paper_lines: Sequence[str] = (), excluded: pd.DataFrame | None = None,
                 replayed: Sequence[str] = ()) -> str:
    n_per = ev.groupby(["condition", "scenario"]).size()
    lines = [
        "# CRRL four-condition evaluation",
        "",
        f"Generated {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')} in `{run_dir}`.",
        f"Conditions {', '.join(conditions)}; scenarios {', '.join(scenarios)}; "
        f"{_count_range(n_per)} episodes per condition and scenario ({len(ev)} in all).",
        "",
        "## Conditions",
        "",
        to_markdown(pd.DataFrame([
            {"Condition": c.name, "V2 policy weights": c.policy, "V2 recovery": c.recovery,
             "Purpose": c.purpose}
            for c in CONDITIONS.values() if c.name in conditions
        ])),
        "",
        f"V1 drives the pretrained policy without recovery in every condition (as in causal "
        f"training); every metric is the evaluated vehicle's ({vehicle.upper()}). Episode *k* of a "
        "scenario starts from the same seed in every condition, so episodes are paired.",
        "",
        *([f"Training seeds {', '.join(map(str, config.get('seeds') or []))}: condition(s) "
           f"{', '.join(replayed)} play the same policy for every seed, so each of their episodes was "
           "played once per seed; it counts once here (its metrics averaged over the seeds, which "
           "leaves every mean unchanged), the other conditions' episodes once per seed.", ""]
          if replayed else []),
        "Metric definitions (computed from the MCAP files): stalled % = share of steps below "
        f"{STALL_SPEED_KMH} km/h; off-road % = share of steps flagged off-road; distance = planar "
        "path length of the chassis; reward = sum of the logged per-step reward; velocity = mean "
        "speed; collisions = collision onsets (a contact over several steps counts once); "
        "recoveries = recovery starts; success rate = successes / recoveries (NaN without "
        "recoveries; tables average the episodes that had some); success rate, respawn = failure "
        "= successes / (successes + timeouts + respawns); driving reward = the reward's velocity and "
        "collision terms only; mean duration = mean length of "
        "finished recoveries in steps. Full definitions: `crrl_mj/eval/metrics.py`. "
        "When a risk model is configured every condition's environment gets it, so the causal "
        "reward's shaping term (while recovering) is computed alike in B, C and D; only D uses "
        "it to choose recovery actions.",
        "",
        f"Statistics: two-sided Mann-Whitney U (scipy) and Cohen's d (pooled sd), pairs "
        f"{', '.join(f'{a} vs {b} ({COMPARISON_PURPOSE[(a, b)]})' for a, b in COMPARISONS if a in conditions and b in conditions)}; "
        f"Holm correction over {'every test of the statistics table' if holm_family == 'all' else 'each comparison'}.",
        "",
    ]
    if excluded is not None and len(excluded):
        keys = [k for k in EPISODE_KEYS if k in excluded]
        n = len(excluded[keys].drop_duplicates())
        lines += ["## Excluded episodes", "",
                  f"{n} episode(s) left out of every table, plot and test, in every condition "
                  "(the physics diverged; `exclude_invalid` in `crrl_mj/eval/report.py`). "
                  "`episodes.csv` keeps them.", "", to_markdown(excluded), ""]
    else:
        lines += ["No episode was excluded (none diverged).", ""]
    if timing:
        lines += ["## Run", "", to_markdown(pd.DataFrame(
            [{"Figure": k, "Value": (f"{v:.3f}" if isinstance(v, float) else str(v))}
             for k, v in timing.items()])), ""]
    lines += ["## Tables", ""]
    for table in tables:
        lines.append(table.markdown("###"))
        lines.append(f"Files: `tables/{table.name}.md`, `tables/{table.name}.csv`")
        lines.append("")
    lines += list(paper_lines)
    lines += ["## Plots", ""]
    for path in plots:
        lines += [f"### {path.stem.replace('_', ' ')}", "", f"![{path.stem}](plots/{path.name})", ""]
    if skipped:
        lines += ["## Not produced", "", *(f"- {s}" for s in skipped), ""]
    lines += ["## Config", "", "```yaml", _yaml(config).rstrip(), "```", ""]
    model_rows = []
    for role in MODEL_KEYS:
        path = config.get(role)
        if path and SCENARIO_PLACEHOLDER in str(path):
            model_rows += [{"Role": f"{role} ({s})", "Path": scenario_path(path, s),
                            "Digest": file_digest(scenario_path(path, s))} for s in scenarios]
        else:
            model_rows.append({"Role": role, "Path": path or "-", "Digest": file_digest(path)})
    lines += ["## Models", "", to_markdown(pd.DataFrame(model_rows)), ""]
    lines += ["## Versions", "", to_markdown(pd.DataFrame(
        [{"Package": k, "Version": v} for k, v in versions_used.items()])), ""]
    return "\n".join(lines)
