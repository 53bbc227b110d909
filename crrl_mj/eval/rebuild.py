"""``python -m crrl_mj.eval.rebuild run=<evaluation folder>``: its report again, from its own files.

An evaluation's tables, plots and ``report.md`` (and with ``seeds=[...]`` its ``multiseed.md``)
depend only on ``episodes.csv``, ``config.yaml`` and the MCAP files (:func:`build_report`), so a
fix to the report code reaches a finished evaluation without playing an episode again: this
command rewrites ``tables/``, ``plots/``, ``report.md`` and ``multiseed.md`` of ``run`` in
place. ``episodes.csv``, ``config.yaml``, ``timing.json`` and ``mcap/`` are read, never written.
The report keeps the package versions the episodes were played with (its ``## Versions``
table) and names the commit that rebuilt it.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from crrl_mj.cli import CliError, parse_key_values, run_cli

PROG = "python -m crrl_mj.eval.rebuild"


@dataclass
class RebuildConfig:
    run: str = field(default="", metadata={"help": "an evaluation folder (episodes.csv, config.yaml)"})


def recorded_versions(report: Path) -> dict[str, str] | None:
    """The ``## Versions`` table of an evaluation's ``report.md`` (None without one)."""
    if not report.is_file():
        return None
    text = report.read_text()
    section = re.search(r"^## Versions\n\n(.*?)(?:\n\n|\n## |\Z)", text, flags=re.S | re.M)
    if section is None:
        return None
    rows = re.findall(r"^\| ([^|]+?) \| ([^|]*?) \|$", section.group(1), flags=re.M)
    out = {k: v for k, v in rows if k != "Package" and not set(k) <= {":", "-"}}
    return out or None


#: columns every evaluation's ``episodes.csv`` has
REQUIRED_COLUMNS = ("condition", "scenario")


def path_inside(folder: Path, rel: str, what: str) -> Path:
    """``folder / rel`` for a relative path ``rel`` read from a data file that stays inside
    ``folder`` (after resolving ``..`` and symbolic links); ``CliError`` naming ``what``
    otherwise, so no file named in a data file is read or written outside its folder."""
    candidate = Path(rel)
    root = folder.resolve()
    if candidate.is_absolute() or not (root / candidate).resolve().is_relative_to(root):
        raise CliError(f"{what}: path {rel!r} leaves the folder {folder}; paths in an evaluation's files "
                       "must be relative and stay inside it")
    return folder / candidate


def load_evaluation(folder: Path, name: str = "run") -> tuple[dict[str, Any], pd.DataFrame]:
    """An evaluation folder's ``config.yaml`` and ``episodes.csv``; a one-line error naming
    ``name=folder`` when either is missing, unreadable, lacks :data:`REQUIRED_COLUMNS`, or names
    an MCAP file outside the folder (:func:`path_inside`)."""
    import yaml

    folder = Path(folder)
    for file in ("episodes.csv", "config.yaml"):
        if not (folder / file).is_file():
            raise CliError(f"{name}={folder}: no {file} there (an evaluation folder of python -m crrl_mj.eval)")
    try:
        config = yaml.safe_load((folder / "config.yaml").read_text()) or {}
    except (yaml.YAMLError, UnicodeDecodeError, OSError) as exc:
        raise CliError(f"{name}={folder}: config.yaml is not readable YAML ({type(exc).__name__})") from None
    if not isinstance(config, dict):
        raise CliError(f"{name}={folder}: config.yaml is a {type(config).__name__}, not a mapping")
    try:
        episodes = pd.read_csv(folder / "episodes.csv")
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, OSError, ValueError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CliError(f"{name}={folder}: episodes.csv is not a readable table ({first})") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in episodes.columns]
    if missing:
        raise CliError(f"{name}={folder}: episodes.csv lacks the column(s) {', '.join(missing)}")
    if "mcap" in episodes.columns:
        for rel in episodes["mcap"]:
            if isinstance(rel, str) and rel:
                path_inside(folder, rel, f"{name}={folder} episodes.csv mcap=")
    return config, episodes


def rebuild(run: str | Path) -> Path:
    """Rewrite ``run``'s report from its ``episodes.csv`` and ``config.yaml``; ``report.md``'s path."""

    from crrl_mj.telemetry import git_revision

    from .report import build_report, exclude_invalid, versions

    run = Path(run)
    config, episodes = load_evaluation(run, "run")
    timing = json.loads((run / "timing.json").read_text()) if (run / "timing.json").is_file() else {}
    used = recorded_versions(run / "report.md") or versions()
    timing = {**timing, "report rebuilt at commit": git_revision()}
    result = build_report(run, episodes, config=config, versions_used=used, timing=timing,
                          holm_family=str(config.get("holm_family", "all")))
    if config.get("seeds"):
        from .seeds_report import build_multiseed_report

        build_multiseed_report(run, exclude_invalid(episodes)[0], config=config,
                               conditions=config.get("conditions"))
    return result.report_path


def main(argv: list[str]) -> int:
    cfg = parse_key_values(argv, RebuildConfig, prog=PROG, doc=__doc__)
    if not cfg.run:
        raise CliError("run= is required (an evaluation folder)")
    print(f"report: {rebuild(cfg.run)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_cli(main))


__all__ = ["REQUIRED_COLUMNS", "RebuildConfig", "load_evaluation", "path_inside", "rebuild", "recorded_versions"]
