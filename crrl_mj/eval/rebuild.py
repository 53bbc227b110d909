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


def load_evaluation(folder: Path, name: str = "run") -> tuple[dict[str, Any], pd.DataFrame]:
    """An evaluation folder's ``config.yaml`` and ``episodes.csv``; a one-line error naming
    ``name=folder`` when either is missing."""
    import yaml

    for file in ("episodes.csv", "config.yaml"):
        if not (folder / file).is_file():
            raise CliError(f"{name}={folder}: no {file} there (an evaluation folder of python -m crrl_mj.eval)")
    return yaml.safe_load((folder / "config.yaml").read_text()) or {}, pd.read_csv(folder / "episodes.csv")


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


__all__ = ["RebuildConfig", "load_evaluation", "rebuild", "recorded_versions"]
