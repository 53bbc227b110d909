"""``python -m crrl_mj.eval.merge base=<evaluation> replace=<evaluation> out=<folder>``.

One evaluation folder from two: every scenario that ``replace`` played supersedes that
scenario's episodes in ``base``; the other scenarios keep ``base``'s episodes. This is how a
scenario is re-run after a fix that changes only that scenario (issue 18: the spawn-overlap fix
changes roundabout resets only; the straight and T-junction episodes are bit-identical under it,
``tests/envs/test_spawn_overlap.py``), without playing the unchanged scenarios again.

The two folders must agree on everything but the scenarios and the model paths (conditions,
episodes, steps, seeds, recovery rules and timeout, encoder path, reward); the merge refuses
otherwise. ``out`` gets the merged ``episodes.csv`` (``base``'s row order, the replaced
scenario's rows from ``replace``), a ``config.yaml`` that is ``replace``'s with the union of the
scenarios and a ``merged_from`` entry naming both folders, both ``timing.json`` files, and the
MCAP files each row names (hard links where the file system allows, else copies). Then the
report is rebuilt from them (:func:`crrl_mj.eval.rebuild.rebuild`). Nothing in ``base`` or
``replace`` is written; an existing ``out`` is refused.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from crrl_mj.cli import CliError, parse_key_values, run_cli

from .rebuild import load_evaluation, path_inside

PROG = "python -m crrl_mj.eval.merge"

# config keys that may differ between the two evaluations
_MAY_DIFFER = {"scenarios", "out", "causal_trained", "causal_trained_c0", "risk_model",
               "risk_model_shuffled", "progress", "workers"}


@dataclass
class MergeConfig:
    base: str = field(default="", metadata={"help": "the evaluation folder whose other scenarios are kept"})
    replace: str = field(default="", metadata={"help": "the evaluation folder whose scenarios supersede base's"})
    out: str = field(default="", metadata={"help": "the new evaluation folder (must not exist)"})


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def merge(base: str | Path, replace: str | Path, out: str | Path, *, rebuild_report: bool = True) -> Path:
    """Write the merged evaluation into ``out``; its ``episodes.csv`` path."""
    import yaml

    base, replace, out = Path(base), Path(replace), Path(out)
    if out.exists():
        raise CliError(f"out={out}: exists already; choose a new folder (nothing is overwritten)")
    cfg_b, ep_b = load_evaluation(base, "base")
    cfg_r, ep_r = load_evaluation(replace, "replace")
    differ = sorted(k for k in set(cfg_b) | set(cfg_r)
                    if k not in _MAY_DIFFER and cfg_b.get(k) != cfg_r.get(k))
    if differ:
        raise CliError(f"base={base} and replace={replace} differ in {', '.join(differ)}: "
                       "only scenarios, model paths, out, workers and progress may differ")
    replaced = list(dict.fromkeys(ep_r["scenario"]))
    unknown = [s for s in replaced if s not in set(ep_b["scenario"])]
    if unknown:
        raise CliError(f"replace={replace} plays {', '.join(unknown)}, which base={base} does not")
    kept = ep_b[~ep_b["scenario"].isin(replaced)]
    order = list(dict.fromkeys(ep_b["scenario"]))
    merged = pd.concat([kept.assign(_src=0), ep_r.assign(_src=1)], ignore_index=True)
    rest = [k for k in ("train_seed", "episode", "vehicle") if k in merged.columns]
    merged["_scen"] = merged["scenario"].map({s: i for i, s in enumerate(order)})
    merged["_cond"] = merged["condition"].map({c: i for i, c in enumerate(dict.fromkeys(ep_b["condition"]))})
    merged = merged.sort_values(["_cond", "_scen", *rest], kind="stable")
    src = merged.pop("_src").to_numpy()
    merged = merged.drop(columns=["_scen", "_cond"]).reset_index(drop=True)

    links = []
    if "mcap" in merged.columns:  # every path checked (inside its folder and inside out) before out exists
        for path, s in zip(merged["mcap"], src, strict=True):
            if isinstance(path, str) and path:
                origin = path_inside(replace if s else base, path, f"{'replace' if s else 'base'} episodes.csv mcap=")
                # only MCAP files under mcap/ are linked: a link to any other file (config.yaml,
                # episodes.csv, report.md) would let the files written below write through it
                if Path(path).suffix != ".mcap" or Path(path).parts[:1] != ("mcap",):
                    raise CliError(f"{'replace' if s else 'base'} episodes.csv mcap={path!r}: not an MCAP file "
                                   "under mcap/ (an evaluation's logs are mcap/<name>.mcap)")
                links.append((origin, path_inside(out, path, "out mcap=")))
    out.mkdir(parents=True)
    for origin, target in links:
        if origin.is_file() and not target.exists():
            _link_or_copy(origin, target)
    merged.to_csv(out / "episodes.csv", index=False)
    config = dict(cfg_r)
    config["scenarios"] = list(cfg_b.get("scenarios", order))
    config["out"] = str(out)
    config["merged_from"] = {"base": str(base), "replace": str(replace), "replaced_scenarios": replaced,
                             "base_models": {k: cfg_b.get(k) for k in ("causal_trained", "causal_trained_c0", "risk_model", "risk_model_shuffled")}}
    (out / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    timing = {}
    for name, folder in (("base", base), ("replace", replace)):
        if (folder / "timing.json").is_file():
            for k, v in json.loads((folder / "timing.json").read_text()).items():
                timing[f"{name} {k}"] = v
    (out / "timing.json").write_text(json.dumps(timing, indent=1))
    if rebuild_report:
        from .rebuild import rebuild

        rebuild(out)
    return out / "episodes.csv"


def main(argv: list[str]) -> int:
    cfg = parse_key_values(argv, MergeConfig, prog=PROG, doc=__doc__)
    for name in ("base", "replace", "out"):
        if not getattr(cfg, name):
            raise CliError(f"{name}= is required")
    path = merge(cfg.base, cfg.replace, cfg.out)
    print(f"merged: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_cli(main))


__all__ = ["MergeConfig", "merge"]
