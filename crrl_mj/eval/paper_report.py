"""``python -m crrl_mj.eval.paper_report``: the paper's experiment as one report (docs/evaluation.md).

Reads what ``benchmarks/paper_experiment.sh`` made and writes ``<out>/README.md`` with its
figures and tables beside it:

- **scale, commits, machine, wall times**: every training run's saved config (episodes, steps,
  worlds, seed, ``git_rev``), the evaluations' configs, ``timing.txt`` of the script;
- **beside the paper**: the multi-seed ablation's ``tables/beside_paper`` and
  ``paper_agreement`` (:mod:`crrl_mj.eval.paper`: every comparison of two conditions, ours
  beside the paper's, with whether the signs agree), one sentence per paper table counting
  the agreements, and the hand-written reading of them from ``notes=`` (a Markdown file kept
  next to the report: *why* a sign agrees or not is a judgement, so it is written by a person
  and regenerated into the report, never made up by this code);
- **over training seeds**: the aggregate (IQM, stratified bootstrap CI) and the paired
  Wilcoxon tests with Holm's correction, and the training curves with 95 % bands
  (:mod:`crrl_mj.eval.seeds_report`);
- **training runs**: per scenario and seed, V2's last-50-episode figures, the recovery
  diagnostics of the training logs and the stage wall times;
- **the risk model's calibration**: each run's fitted model (the one its training and
  condition D used) scored on that run's own causal-training logs, which it never saw
  (Brier skill over the base rate of its fitting data, AUC, a pooled reliability plot);
- **the sensitivity row**: condition D vs B on the T-junction under the default recovery
  rules and under the paper's literal rules (``recovery_rules=paper_literal``), side by side;
- **excluded episodes**: every diverged or implausible episode left out of the evaluations
  (:func:`crrl_mj.eval.report.exclude_invalid`), listed.

An evaluation folder the eval CLI re-made gets a ``_1``, ``_2`` ... sibling; the newest
complete one (with ``report.md``) is used unless ``ablation=`` / ``literal=`` name one. The
output folder is refused when it holds a report already, unless ``force=true``.
"""

from __future__ import annotations

import json
import os
import platform
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from crrl_mj.cli import CliError, parse_key_values, run_cli

from .report import exclude_invalid, versions
from .tables import fmt, to_markdown

PROG = "python -m crrl_mj.eval.paper_report"
PAPER_SCALE = "2,000 episodes x 500 steps, 1 training seed (CARLA Town07)"
SCENARIO_ORDER = ("straight", "roundabout", "tjunction")


@dataclass
class PaperReportConfig:
    experiment: str = field(default="runs/paper_experiment",
                            metadata={"help": "training runs: <experiment>/<scenario>/seed_<k>/"})
    evaluation: str = field(default="runs/paper_experiment_eval",
                            metadata={"help": "the script's evaluation folder (ablation/, literal_tjunction/, timing.txt)"})
    ablation: str = field(default="", metadata={"help": "the multi-seed ablation folder (default: newest <evaluation>/ablation*)"})
    literal: str = field(default="", metadata={"help": "the literal-rules D vs B folder (default: newest <evaluation>/literal_tjunction*)"})
    out: str = field(default="docs/results/paper", metadata={"help": "report folder (README.md, tables/, plots/)"})
    notes: str = field(default="", metadata={"help": "Markdown file with the hand-written reading of the comparisons (inserted)"})
    calibration: bool = field(default=True, metadata={"help": "score each run's risk model on its training logs (~20 s a run)"})
    force: bool = field(default=False, metadata={"help": "replace a report already in out"})


# ---------------------------------------------------------------------------- inputs
def newest_complete(parent: Path, stem: str) -> Path | None:
    """``parent/stem`` or its newest ``stem_N`` sibling that holds ``report.md``."""
    found: list[tuple[int, Path]] = []
    for path in parent.glob(f"{stem}*"):
        m = re.fullmatch(re.escape(stem) + r"(?:_(\d+))?", path.name)
        if m and (path / "report.md").is_file():
            found.append((int(m.group(1) or 0), path))
    return max(found)[1] if found else None


def training_runs(experiment: Path) -> list[dict[str, Any]]:
    """Every ``<scenario>/seed_<k>`` training run with a saved config, scenario order first."""
    runs = []
    for cfg_path in sorted(experiment.glob("*/seed_*/config.json")):
        run = cfg_path.parent
        saved = json.loads(cfg_path.read_text())
        cfg = saved.get("config", saved)
        runs.append({"dir": run, "scenario": cfg["task"]["name"], "seed": int(cfg["seed"]), "config": cfg,
                     "git_rev": saved.get("git_rev", ""), "argv": saved.get("argv", [])})
    order = {s: i for i, s in enumerate(SCENARIO_ORDER)}
    return sorted(runs, key=lambda r: (order.get(r["scenario"], 99), r["scenario"], r["seed"]))


def stage_times(run: Path) -> dict[str, float]:
    """Stage wall times of a run: ``summary.json`` (summed over a run's resumed starts), else the
    table of ``summary.md``."""
    sj = run / "summary.json"
    if sj.is_file():
        data = json.loads(sj.read_text())
        return {k: float(v) for k, v in data.get("stage_seconds_total", data.get("stage_seconds", {})).items()}
    md = run / "summary.md"
    times: dict[str, float] = {}
    if md.is_file():
        for name, value in re.findall(r"^\| (\w+) \| ([0-9.]+) \|$", md.read_text(), flags=re.M):
            times[name] = float(value)
    return times


RESUME_PREFIX = "resume_"
"""``timing.txt``'s name for a command that continued a run folder (``resume_train_<scenario>_seed_<k>``)."""


def read_timing(path: Path) -> pd.DataFrame:
    """``timing.txt`` of the script: ``<UTC time> <stage> <seconds> s`` per line.

    Columns ``finished, stage, seconds, kind``: kind ``resumed`` for a ``resume_<stage>`` line
    (the script continued an existing run folder) and, in files from before that name, for a
    line whose stage already appeared above (the script logged its continuation under the
    training's own name); such a line's stage is given the ``resume_`` name."""
    rows = []
    seen: set[str] = set()
    if path.is_file():
        for line in path.read_text().splitlines():
            parts = line.split()
            if len(parts) >= 3:
                try:
                    seconds = float(parts[2])
                except ValueError:
                    continue
                stage = parts[1]
                resumed = stage.startswith(RESUME_PREFIX) or stage in seen
                seen.add(stage)
                if resumed and not stage.startswith(RESUME_PREFIX):
                    stage = RESUME_PREFIX + stage
                rows.append({"finished": parts[0], "stage": stage, "seconds": seconds,
                             "kind": "resumed" if resumed else "run"})
    return pd.DataFrame(rows, columns=["finished", "stage", "seconds", "kind"])


def timing_totals(timing: pd.DataFrame) -> pd.DataFrame:
    """Per stage (``resume_`` folded into the stage it continued), in first-seen order: the
    seconds of its first run, of its resumed commands and their count, and the total."""
    rows: dict[str, dict[str, Any]] = {}
    for r in timing.itertuples(index=False):
        base = r.stage[len(RESUME_PREFIX):] if r.stage.startswith(RESUME_PREFIX) else r.stage
        row = rows.setdefault(base, {"stage": base, "run s": 0.0, "resumed s": 0.0, "resumed": 0})
        if r.kind == "resumed":
            row["resumed s"] += r.seconds
            row["resumed"] += 1
        else:
            row["run s"] += r.seconds
    out = pd.DataFrame(list(rows.values()), columns=["stage", "run s", "resumed s", "resumed"])
    out["total s"] = out["run s"] + out["resumed s"]
    return out


# ---------------------------------------------------------------------------- calibration
def run_calibration(run: Path, vehicle: str = "v2") -> dict[str, Any] | None:
    """The run's fitted risk model scored on the run's causal-training logs.

    The model was fitted on the run's collect stage (``logs/``); the training logs
    (``train_logs/``) are V2 under causal training, never seen by the fit. Brier skill is over
    the collision base rate of the fitting data (what was known when the model was made), as in
    :func:`crrl_mj.causal.validation.cross_validate`. None when a file is missing."""
    from crrl_mj.causal import preprocess
    from crrl_mj.causal.model import RiskModel

    model_path = run / "causal_model.npz"
    fit_logs = sorted((run / "logs").glob("session_*/*.mcap"))
    train_logs = sorted((run / "train_logs").glob("session_*/*.mcap"))
    if not model_path.is_file() or not fit_logs or not train_logs:
        return None
    model = RiskModel.load(model_path)
    fit_table = preprocess.table_from_telemetry(preprocess.load_logs(fit_logs))
    table = preprocess.table_from_telemetry(preprocess.load_logs(train_logs))
    return score_calibration(model, fit_table, table, vehicle)


def score_calibration(model, fit_table: pd.DataFrame, table: pd.DataFrame, vehicle: str = "v2") -> dict[str, Any]:
    """``model``'s collision risk on ``table`` (rows it was not fitted on) against what
    happened; the Brier skill's reference is the collision rate of ``fit_table``, the model's
    own fitting data."""
    from crrl_mj.causal.validation import auc, brier_skill

    target = f"{vehicle}_collision"
    p = np.asarray(model.table_risk(table, vehicle), dtype=float)
    y = pd.to_numeric(table[target], errors="coerce").to_numpy(float)
    ok = np.isfinite(p) & np.isfinite(y)
    base = float(pd.to_numeric(fit_table[target], errors="coerce").mean())
    return {"rows": int(ok.sum()), "positives": int(y[ok].sum()), "fit_base_rate": base,
            "base_rate": float(y[ok].mean()) if ok.any() else float("nan"),
            "mean_risk": float(p[ok].mean()) if ok.any() else float("nan"),
            "brier_skill": brier_skill(p[ok], y[ok], base), "auc": auc(p[ok], y[ok]), "p": p[ok], "y": y[ok]}


def reliability_plot(p: np.ndarray, y: np.ndarray, path: Path, bins: int = 10) -> Path:
    """Equal-count bins of predicted risk against the observed collision frequency."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from crrl_mj.causal.validation import reliability_table

    rel = reliability_table(p, y, bins=bins)
    fig, ax = plt.subplots(figsize=(4.5, 4.2), dpi=110)
    top = float(max(rel["mean_predicted"].max(), rel["observed"].max(), 0.05)) * 1.1
    ax.plot([0, top], [0, top], "--", color="#888888", label="perfect calibration")
    ax.plot(rel["mean_predicted"], rel["observed"], "o-", color="#1f77b4", label="all runs, pooled")
    ax.set_xlabel("predicted P(collision within 1 s)")
    ax.set_ylabel("observed frequency")
    ax.set_title("Risk models on their training runs' logs")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------- sections
def _sentence(label: str, agree: int, total: int, blank: int) -> str:
    if total == 0:
        return f"- **{label}**: no comparison has a sign on both sides ({blank} undetermined)."
    share = agree / total
    verdict = ("agrees with the paper" if share >= 0.75 else "disagrees with the paper" if share <= 0.25
               else "partly agrees with the paper")
    return (f"- **{label}**: {agree} of {total} comparisons with a sign on both sides point the paper's way "
            f"({blank} more undetermined): our result {verdict}.")


def agreement_section(ablation: Path) -> list[str]:
    """The per-table agreement counts and one sentence per paper table."""
    summary_csv, rows_csv = ablation / "tables" / "paper_agreement.csv", ablation / "tables" / "beside_paper.csv"
    if not summary_csv.is_file():
        return ["_No `tables/paper_agreement.csv` in the ablation folder._", ""]
    summary = pd.read_csv(summary_csv)
    rows = pd.read_csv(rows_csv, keep_default_na=False) if rows_csv.is_file() else pd.DataFrame()
    shown = pd.DataFrame({"paper table": summary["paper_table"], "compared": summary["compared"],
                          "same sign": summary["agree"],
                          "share": [f"{v:.0f} %" if np.isfinite(v) else "-" for v in summary["agree_pct"]]})
    lines = [to_markdown(shown), "", "In one sentence per table:", ""]
    for _, row in summary.iterrows():
        blank = 0
        if len(rows) and {"table", "kind", "agrees"} <= set(rows.columns):
            sub = rows[(rows["table"] == row["table"]) & (rows["kind"] == "direction")]
            blank = int((sub["agrees"].astype(str) == "").sum())
        lines.append(_sentence(str(row["paper_table"]), int(row["agree"]), int(row["compared"]), blank))
    return lines + [""]


def runs_table(runs: list[dict[str, Any]], calib: dict[Path, dict[str, Any] | None]) -> pd.DataFrame:
    rows = []
    for r in runs:
        run = r["dir"]
        summ = {}
        if (run / "summary.json").is_file():
            summ = json.loads((run / "summary.json").read_text()).get("train", {}) or {}
        diag = json.loads((run / "recovery_diagnostics.json").read_text()) if (run / "recovery_diagnostics.json").is_file() else {}
        times = stage_times(run)
        c = calib.get(run)
        rows.append({
            "scenario": r["scenario"], "seed": r["seed"], "episodes": r["config"].get("episodes"),
            "steps": r["config"].get("max_steps"), "commit": (r["git_rev"] or "")[:7],
            # a run saved before the key existed trained on the paper's literal reward
            "reward_rules": r["config"].get("reward_rules", "paper_literal"),
            "V2 reward, last 50": summ.get("reward_last_v2"), "V2 collisions/ep, last 50": summ.get("collisions_last_v2"),
            "V2 distance m, last 50": summ.get("distance_last_v2"), "value EV, last 20 it.": summ.get("value_ev_last20"),
            "recoveries": diag.get("recoveries"), "one-step share": diag.get("one_step_share"),
            "median recovery (steps)": diag.get("median_duration"), "success share": diag.get("success_share"),
            "timeout share": diag.get("timeout_share"), "reverse action share": diag.get("reverse_action_share"),
            "risk Brier skill": None if c is None else c["brier_skill"], "risk AUC": None if c is None else c["auc"],
            "collect s": times.get("collect"), "fit s": times.get("fit"), "train s": times.get("train"),
        })
    return pd.DataFrame(rows)


# (our figure, the paper.TRAINING figure it is compared with, label)
TRAINING_FIGURES = (
    ("v2_reward", "v2_reward", "V2 mean episode reward"),
    ("v1_reward", "v1_reward", "V1 mean episode reward"),
    ("v2_over_v1", "v2_over_v1", "V2 / V1 mean reward"),
    ("recoveries_per_episode", "recoveries_per_episode", "V2 recoveries per episode"),
    ("recovery_success_pct", "recovery_success_pct", "V2 recovery success % (episodes with a recovery)"),
    ("recovery_success_pooled_pct", "recovery_success_pct", "V2 recovery success % (all recoveries pooled)"),
)


def training_beside_paper(runs: list[dict[str, Any]]) -> pd.DataFrame:
    """Per scenario, every seed's training episodes (``episodes.json``) pooled: the figures the
    paper quotes for its one training run (:data:`crrl_mj.eval.paper.TRAINING`) beside ours."""
    from .paper import TRAINING

    by_scenario: dict[str, list[dict[str, Any]]] = {}
    for r in runs:
        path = r["dir"] / "episodes.json"
        if path.is_file():
            by_scenario.setdefault(r["scenario"], []).extend(json.loads(path.read_text()))
    rows = []
    for scenario, eps in by_scenario.items():
        def col(key: str, eps: list[dict[str, Any]] = eps) -> np.ndarray:
            return np.array([float(e.get(key, np.nan)) for e in eps], dtype=float)

        v1, v2 = np.nanmean(col("reward_v1")), np.nanmean(col("reward_v2"))
        recoveries, successes = col("recoveries_v2"), col("recovery_successes_v2")
        had = recoveries > 0
        ours = {"v2_reward": v2, "v1_reward": v1, "v2_over_v1": v2 / v1 if v1 > 0 else np.nan,
                "recoveries_per_episode": np.nanmean(recoveries),
                "recovery_success_pct": 100 * np.nanmean(successes[had] / recoveries[had]) if had.any() else np.nan,
                "recovery_success_pooled_pct": (100 * np.nansum(successes) / np.nansum(recoveries)
                                                if np.nansum(recoveries) > 0 else np.nan)}
        for key, paper_key, label in TRAINING_FIGURES:
            rows.append({"scenario": scenario, "figure": label, "episodes": len(eps), "ours": ours[key],
                         "paper": TRAINING[paper_key]})
    return pd.DataFrame(rows, columns=["scenario", "figure", "episodes", "ours", "paper"])


def _display(frame: pd.DataFrame) -> pd.DataFrame:
    out = frame.copy()
    for col in out.columns:
        if out[col].dtype.kind == "f" or out[col].map(lambda v: isinstance(v, float)).any():
            out[col] = [fmt(v, 3 if "share" in col or "skill" in col or "AUC" in col or "EV" in col else 1)
                        if isinstance(v, (float, int, np.floating)) and not isinstance(v, bool) else ("-" if v is None else v)
                        for v in out[col]]
    return out.fillna("-")


def sensitivity_table(ablation: Path, literal: Path | None) -> pd.DataFrame | None:
    """D vs B on the T-junction: the ablation (default rules) beside the literal-rules run."""
    frames = {}
    for label, folder in (("default rules", ablation), ("paper's literal rules", literal)):
        csv = None if folder is None else folder / "tables" / "d_vs_b.csv"
        if csv is None or not csv.is_file():
            continue
        t = pd.read_csv(csv).set_index("metric")
        if {"tjunction_B", "tjunction_D"} <= set(t.columns):
            frames[label] = t[["tjunction_B", "tjunction_D"]]
    if not frames:
        return None
    rows = []
    for metric in next(iter(frames.values())).index:
        row: dict[str, Any] = {"metric": metric}
        for label, t in frames.items():
            if metric in t.index:
                b, d = float(t.loc[metric, "tjunction_B"]), float(t.loc[metric, "tjunction_D"])
                row[f"B ({label})"], row[f"D ({label})"], row[f"D - B ({label})"] = fmt(b), fmt(d), fmt(d - b)
        rows.append(row)
    return pd.DataFrame(rows)


def excluded_episodes(folders: dict[str, Path | None]) -> tuple[pd.DataFrame, dict[str, int]]:
    parts, totals = [], {}
    for label, folder in folders.items():
        csv = None if folder is None else folder / "episodes.csv"
        if csv is None or not csv.is_file():
            continue
        episodes = pd.read_csv(csv)
        kept, excluded = exclude_invalid(episodes)
        totals[label] = int(len(episodes))
        if len(excluded):
            parts.append(excluded.assign(evaluation=label))
    frame = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
    return frame, totals


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kb = int(re.search(r"MemTotal:\s+(\d+)", Path("/proc/meminfo").read_text()).group(1))
        mem = f", {kb / 2**20:.0f} GiB memory"
    except (OSError, AttributeError):
        pass
    return f"{os.cpu_count()} CPU cores ({cpu}){mem}, {platform.system()} {platform.release()}, no GPU used"


def _commit() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             check=True, cwd=Path(__file__).resolve().parent).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=Path(__file__).resolve().parent).stdout.strip()
        return rev + (" (with uncommitted changes)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _eval_commit(folder: Path) -> str:
    """The ``git_rev`` an evaluation's ``report.md`` recorded (``unknown`` without one)."""
    from .rebuild import recorded_versions

    return (recorded_versions(folder / "report.md") or {}).get("git_rev", "unknown")


def _copy(src: Path, dst: Path) -> bool:
    if not src.is_file():
        return False
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    return True


def _demote(markdown: str, levels: int = 1) -> str:
    return re.sub(r"^(#+) ", lambda m: "#" * (len(m.group(1)) + levels) + " ", markdown, flags=re.M)


# ---------------------------------------------------------------------------- the report
def build(cfg: PaperReportConfig, *, progress: bool = True) -> Path:
    experiment, evaluation, out = Path(cfg.experiment), Path(cfg.evaluation), Path(cfg.out)
    if not experiment.is_dir():
        raise CliError(f"experiment={experiment}: no such folder (the training runs of benchmarks/paper_experiment.sh)")
    ablation = Path(cfg.ablation) if cfg.ablation else newest_complete(evaluation, "ablation")
    if ablation is None or not (ablation / "report.md").is_file():
        raise CliError(f"ablation={cfg.ablation or evaluation / 'ablation'}: no finished evaluation (report.md) there")
    literal = Path(cfg.literal) if cfg.literal else newest_complete(evaluation, "literal_tjunction")
    if cfg.literal and (literal is None or not (literal / "report.md").is_file()):
        raise CliError(f"literal={cfg.literal}: no finished evaluation (report.md) there")
    notes = Path(cfg.notes) if cfg.notes else None
    if notes is not None and not notes.is_file():
        raise CliError(f"notes={notes}: no such file")
    runs = training_runs(experiment)
    if not runs:
        raise CliError(f"experiment={experiment}: no <scenario>/seed_<k>/config.json training run in it")
    if (out / "README.md").exists() and not cfg.force:
        raise CliError(f"out={out}: holds a report already; pass force=true to replace it")
    out.mkdir(parents=True, exist_ok=True)

    calib: dict[Path, dict[str, Any] | None] = {}
    if cfg.calibration:
        from tqdm import tqdm

        for r in tqdm(runs, desc="risk calibration", disable=not progress):
            calib[r["dir"]] = run_calibration(r["dir"])
    table = runs_table(runs, calib)
    (out / "tables").mkdir(exist_ok=True)
    table.to_csv(out / "tables" / "training_runs.csv", index=False)

    ev_cfg = {}
    if (ablation / "config.yaml").is_file():
        import yaml

        ev_cfg = yaml.safe_load((ablation / "config.yaml").read_text()) or {}
    seeds = sorted({r["seed"] for r in runs})
    scenarios = list(dict.fromkeys(r["scenario"] for r in runs))
    episodes = sorted({r["config"].get("episodes") for r in runs})
    steps = sorted({r["config"].get("max_steps") for r in runs})
    worlds = sorted({r["config"].get("worlds") for r in runs})
    revs = sorted({r["git_rev"][:7] for r in runs if r["git_rev"]})
    timing = read_timing(evaluation / "timing.txt")

    lines = ["# The paper's experiment, re-run with several training seeds", "",
             f"Regenerate this report: `{PROG} experiment={experiment} evaluation={evaluation} out={out}"
             + (f" notes={notes}" if notes else "") + " force=true` (commit " + _commit() + ").", "",
             "## Scale, commands, machine", "",
             f"- Causal training: {', '.join(scenarios)} x training seeds {', '.join(map(str, seeds))}; "
             f"{'/'.join(map(str, episodes))} episodes x {'/'.join(map(str, steps))} steps per run, "
             f"worlds per run: {'/'.join(map(str, worlds))} (the paper: {PAPER_SCALE}).",
             f"- Training commits: {', '.join(revs) or 'unknown'}. Made by `benchmarks/paper_experiment.sh` "
             f"(`EPISODES={'/'.join(map(str, episodes))} SEEDS=\"{' '.join(map(str, seeds))}\" bash "
             "benchmarks/paper_experiment.sh`), each run by `python -m crrl_mj.train "
             f"{' '.join(runs[0]['argv'])}` with its own task and seed.",
             f"- Evaluation: `{ablation}`"
             + (f" ({ev_cfg.get('episodes')} episodes per condition, scenario and seed, "
                f"{ev_cfg.get('max_steps')} steps, recovery timeout {ev_cfg.get('recovery_timeout')})" if ev_cfg else "")
             + (f"; literal-rules row: `{literal}`" if literal else "; literal-rules row: not run")
             + "; evaluation commits (their reports' versions): "
             + ", ".join(f"{label} {_eval_commit(folder)}" for label, folder in (("ablation", ablation), ("literal", literal))
                         if folder is not None) + ".",
             f"- Machine (this report's): {machine()}.",
             "- Versions: " + ", ".join(f"{k} {v}" for k, v in versions().items()) + ".", ""]
    if len(timing):
        totals = timing_totals(timing)
        shown = pd.DataFrame({"stage": totals["stage"],
                              "first run s": [f"{v:,.0f}" for v in totals["run s"]],
                              "resumed checks": [f"{n} ({v:,.0f} s)" if n else "-"
                                                 for n, v in zip(totals["resumed"], totals["resumed s"], strict=True)],
                              "total s": [f"{v:,.0f}" for v in totals["total s"]]})
        lines += ["Wall times (`timing.txt`), per stage of the script: its first run and the commands that "
                  "continued its run folder in a later invocation (`resume_<stage>`: for a finished run a ~30 s "
                  "check that changes nothing):", "", to_markdown(shown), "",
                  f"Total: {timing['seconds'].sum():,.0f} s = {timing['seconds'].sum() / 3600:.2f} h"
                  + (f", of which {totals['resumed s'].sum():,.0f} s in {int(totals['resumed'].sum())} resumed "
                     "commands" if totals["resumed"].sum() else "") + ". Every command: `tables/timing.csv`.", ""]
        timing.to_csv(out / "tables" / "timing.csv", index=False)

    lines += ["## Beside the paper", "",
              "Our numbers beside the paper's for every table it reports (`tables/beside_paper.md`); a "
              "comparison of two conditions agrees when its sign is the paper's. Absolute values differ "
              "by design (another simulator, tracks, episode length and a much better pretrained driver; "
              "see `crrl_mj/eval/paper.py`).", ""]
    lines += agreement_section(ablation)
    for name in ("beside_paper", "paper_agreement"):
        for ext in ("md", "csv"):
            _copy(ablation / "tables" / f"{name}.{ext}", out / "tables" / f"{name}.{ext}")
    if notes is not None:
        lines += ["### Reading the comparisons", "", notes.read_text().strip(), ""]

    multiseed = ablation / "multiseed.md"
    if multiseed.is_file():
        text = multiseed.read_text()
        text = re.sub(r"^# .*\n", "", text, count=1)
        lines += ["## Over training seeds", "", _demote(text.strip()), ""]
        for png in (ablation / "plots").glob("training_curves_seeds.png"):
            _copy(png, out / "plots" / png.name)
        for table_file in (ablation / "tables").glob("multiseed_*.*"):
            _copy(table_file, out / "tables" / table_file.name)
        _copy(ablation / "tables" / "training_curves_seeds.csv", out / "tables" / "training_curves_seeds.csv")

    lines += ["## Training runs", "",
              "Per run: V2's figures over its last 50 training episodes (`summary.json`), the recovery "
              "diagnostics of its training logs (`recovery_diagnostics.json`), its risk model's calibration "
              "(next section) and its stage wall times. File: `tables/training_runs.csv`.", "",
              to_markdown(_display(table)), ""]

    beside = training_beside_paper(runs)
    if len(beside):
        beside.to_csv(out / "tables" / "training_beside_paper.csv", index=False)
        lines += ["### Training beside the paper", "",
                  "The figures the paper quotes for its one 2,000-episode training run (its recovery figures are "
                  "the straight road's; its reward figures name no scenario; its success rate's averaging is not "
                  "stated, so both of ours are shown) beside ours, every seed's training episodes of a scenario "
                  "pooled. V2 / V1 is n/a where V1's mean reward is not positive. File: "
                  "`tables/training_beside_paper.csv`.", "",
                  to_markdown(beside.assign(ours=[fmt(v) for v in beside["ours"]],
                                            paper=[fmt(v, 1) for v in beside["paper"]])), ""]

    scored = [c for c in calib.values() if c is not None]
    if scored:
        p = np.concatenate([c["p"] for c in scored])
        y = np.concatenate([c["y"] for c in scored])
        plot = reliability_plot(p, y, out / "plots" / "risk_reliability.png")
        lines += ["## The risk model's calibration", "",
                  "Each run's risk model was fitted on its collect stage's logs and is scored here on the "
                  "run's causal-training logs (V2, never seen by the fit): P(V2 collision within 1 s | "
                  "do(action), state) against what happened. Brier skill is over the collision rate of the "
                  "fitting data.", "",
                  to_markdown(pd.DataFrame([{
                      "scenario": r["scenario"], "seed": r["seed"], "rows": c["rows"], "collisions": c["positives"],
                      "observed rate": fmt(c["base_rate"], 4), "fit-data rate": fmt(c["fit_base_rate"], 4),
                      "mean predicted": fmt(c["mean_risk"], 4), "Brier skill": fmt(c["brier_skill"], 3),
                      "AUC": fmt(c["auc"], 3)} for r in runs if (c := calib.get(r["dir"])) is not None])), "",
                  f"![reliability]({plot.relative_to(out)})", ""]

    rec_png = sorted((ablation / "plots").glob("recovery_*.png"))
    for png in rec_png:
        _copy(png, out / "plots" / png.name)
    lines += ["## Recovery in the evaluation", "",
              f"The evaluation's recovery diagnostics per condition are in `{ablation}/report.md`"
              + (": " + ", ".join(f"![{p.stem}](plots/{p.name})" for p in rec_png) if rec_png else "") + ".", ""]

    sens = sensitivity_table(ablation, literal)
    lines += ["## Sensitivity: the paper's literal recovery rules", ""]
    if sens is None:
        lines += ["_Not run: no `literal_tjunction` evaluation with a D vs B table._", ""]
    else:
        sens.to_csv(out / "tables" / "sensitivity_literal_rules.csv", index=False)
        lines += ["Condition D vs B on the T-junction, the same trained models and episode seeds, under our "
                  "default recovery rules (the recovery holds its action until the car is clear; collision "
                  "respawn after sustained contact) and under the paper's literal ones "
                  "(`recovery_rules=paper_literal`). File: `tables/sensitivity_literal_rules.csv`.", "",
                  to_markdown(sens), ""]

    excluded, totals = excluded_episodes({"ablation": ablation, "literal rules": literal})
    lines += ["## Excluded episodes", ""]
    if excluded.empty:
        lines += [f"None: no episode diverged or exceeded the plausible speed ({', '.join(f'{k}: {v} episode rows' for k, v in totals.items())}).", ""]
    else:
        excluded.to_csv(out / "tables" / "excluded_episodes.csv", index=False)
        lines += ["Left out of every condition (the pairs stay paired); file `tables/excluded_episodes.csv`:", "",
                  to_markdown(excluded.astype(str)), ""]

    path = out / "README.md"
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    return path


def main(argv: list[str]) -> int:
    cfg = parse_key_values(argv, PaperReportConfig, prog=PROG, doc=__doc__)
    path = build(cfg)
    print(f"report: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_cli(main))


__all__ = ["PaperReportConfig", "build", "newest_complete", "read_timing", "run_calibration", "sensitivity_table",
           "stage_times", "timing_totals", "training_beside_paper", "training_runs"]
