"""Hydra multirun for ``python -m crrl_mj.train`` and ``python -m crrl_mj.eval``.

``python -m crrl_mj.train -m task=straight,tjunction seed=0,1 preset=smoke`` runs one job per
combination through Hydra's sweeper and the chosen launcher:

- ``hydra/launcher=basic`` (default): one job after the other in this process;
- ``hydra/launcher=joblib``: parallel local processes (``hydra-joblib-launcher``;
  ``hydra.launcher.n_jobs=2``);
- ``hydra/launcher=submitit_slurm``: a SLURM job array (``hydra-submitit-launcher``;
  ``submitit_local`` runs the same jobs on this machine);
- ``hydra/launcher=ray``: a Ray cluster (``hydra-ray-launcher``).

The launchers are optional extras: a missing one is one line naming the package to install
(:func:`check_launcher`). Every job is composed and validated *before* any job starts
(:func:`expand`), so a bad value in one combination fails the whole sweep up front, with nothing
written. Each job writes ``job.json`` (its overrides, exit code, run folder, headline figures)
into its Hydra job folder ``<sweep dir>/<job number>``; at the end of the multirun
:class:`SweepSummary` gathers them into ``sweep_summary.md`` / ``sweep_summary.json`` in the
sweep folder (``<out>/multirun/<date_time>``), and the command exits 1 if any job failed.

The paper's grid ships as a sweep config: ``python -m crrl_mj.train -m grid=paper`` (3 tasks x
5 seeds at the paper's scale); command-line values win over the grid's
(``grid=paper seed=0,1 preset=smoke``).
"""

from __future__ import annotations

import importlib.util
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from crrl_mj.cli import CliError


def atomic_write_text(path: Path, text: str) -> None:
    from crrl_mj.fsutil import atomic_write

    with atomic_write(path, shared=True) as f:
        f.write(text.encode())

MULTIRUN_FLAGS = ("-m", "--multirun")

#: The optional-dependency extra holding every launcher plugin.
EXTRA = "cluster"

#: ``hydra/launcher=<name>`` -> (plugin module, PyPI distribution, version tested).
LAUNCHERS: dict[str, tuple[str, str, str]] = {
    "joblib": ("hydra_plugins.hydra_joblib_launcher", "hydra-joblib-launcher", "1.2.0"),
    "submitit_local": ("hydra_plugins.hydra_submitit_launcher", "hydra-submitit-launcher", "1.2.0"),
    "submitit_slurm": ("hydra_plugins.hydra_submitit_launcher", "hydra-submitit-launcher", "1.2.0"),
    "ray": ("hydra_plugins.hydra_ray_launcher", "hydra-ray-launcher", "1.2.2"),
    "ray_aws": ("hydra_plugins.hydra_ray_launcher", "hydra-ray-launcher", "1.2.2"),
}

JOB_FILE = "job.json"
SUMMARY_MD = "sweep_summary.md"
SUMMARY_JSON = "sweep_summary.json"


def is_multirun(argv: Sequence[str]) -> bool:
    return any(a in MULTIRUN_FLAGS for a in argv)


def without_flags(argv: Sequence[str]) -> list[str]:
    return [a for a in argv if a not in MULTIRUN_FLAGS]


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def check_launcher(argv: Sequence[str]) -> None:
    """:class:`CliError` (one line) when ``hydra/launcher=<name>`` needs a plugin that is not
    installed, naming the extra and the package."""
    for arg in argv:
        key, sep, value = arg.lstrip("+").partition("=")
        if sep and key == "hydra/launcher" and value in LAUNCHERS:
            module, dist, version = LAUNCHERS[value]
            if not _installed(module):
                # the Ray launcher has its own extra: it pins an old cloudpickle (pyproject.toml)
                extra = "ray-launcher" if dist == "hydra-ray-launcher" else EXTRA
                raise CliError(f"hydra/launcher={value} needs the optional {dist} plugin: "
                               f"pip install 'crrl_mj[{extra}]' (or pip install {dist}=={version})")


def is_hydra_override(arg: str) -> bool:
    return arg.lstrip("+~").startswith(("hydra.", "hydra/"))


def expand(argv: Sequence[str], config_module: str, sweep_params: Callable[[list[str]], dict[str, str]] | None = None
           ) -> list[list[str]]:
    """The override list of every job of a multirun (Hydra's basic sweeper's expansion,
    ``hydra.*`` overrides left out): ``task=a,b seed=0,1`` -> four lists.

    ``sweep_params(non_sweep_overrides)`` returns ``hydra.sweeper.params`` of the composed config
    (a sweep config such as ``grid=paper`` sets them); the command line wins over them.
    """
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    parser = OverridesParser.create()
    try:
        parsed = parser.parse_overrides(list(argv))
    except HydraException as exc:
        raise CliError(f"cannot parse the options: {str(exc).splitlines()[0]}") from None
    params: dict[str, str] = {}
    if sweep_params is not None:
        fixed = [o.input_line for o in parsed if not o.is_sweep_override() and not is_hydra_override(o.input_line)]
        fixed += [f"{o.get_key_element()}={next(iter(o.sweep_string_iterator()))}" for o in parsed
                  if o.is_sweep_override() and o.is_discrete_sweep() and not is_hydra_override(o.input_line)]
        params = sweep_params(fixed)
    lines = [f"{k}={v}" for k, v in params.items()] + list(argv)
    try:
        batches = BasicSweeper.split_arguments(parser.parse_overrides(lines), max_batch_size=None)
    except HydraException as exc:
        raise CliError(str(exc).splitlines()[0]) from None
    jobs = [[o for o in job if not is_hydra_override(o)] for batch in batches for job in batch]
    return jobs or [[]]


def sweep_params_of(config_module: str) -> Callable[[list[str]], dict[str, str]]:
    """``hydra.sweeper.params`` of the config composed with the given overrides."""

    def params(overrides: list[str]) -> dict[str, str]:
        from hydra import compose, initialize_config_module
        from hydra.core.global_hydra import GlobalHydra
        from omegaconf import OmegaConf

        GlobalHydra.instance().clear()
        try:
            with initialize_config_module(config_module=config_module, version_base="1.3"):
                cfg = compose(config_name="config", overrides=overrides, return_hydra_config=True)
        except Exception:  # noqa: BLE001 - the per-job validation names the bad value
            return {}
        finally:
            GlobalHydra.instance().clear()
        raw = OmegaConf.select(cfg, "hydra.sweeper.params")
        return {str(k): str(v) for k, v in (OmegaConf.to_container(raw) or {}).items()} if raw is not None else {}

    return params


def validate_jobs(jobs: list[list[str]], validate_one: Callable[[list[str]], Any]) -> None:
    """Run ``validate_one`` on every job's overrides; :class:`CliError` naming the first bad job."""
    for num, job in enumerate(jobs):
        try:
            validate_one(job)
        except (CliError, ValueError) as exc:
            message = str(exc).removeprefix("error: ")
            raise CliError(f"job #{num} ({' '.join(job)}): {message}") from None


# ------------------------------------------------------------------ per job
def job_context() -> tuple[Path, int, list[str]]:
    """(this job's Hydra folder, job number, its overrides) inside a running Hydra job."""
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    return Path(hc.runtime.output_dir), int(hc.job.num), [str(o) for o in hc.overrides.task]


def in_multirun() -> bool:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def record_job(record: dict[str, Any]) -> Path:
    """Write this job's :data:`JOB_FILE` into its Hydra job folder."""
    folder, num, overrides = job_context()
    record = {"job": num, "overrides": overrides, **record}
    path = folder / JOB_FILE
    atomic_write_text(path, json.dumps(record, indent=2, default=str))
    return path


def train_job(dict_cfg) -> int:
    """One ``python -m crrl_mj.train`` job of a multirun (Hydra task function)."""
    from crrl_mj.train import __main__ as train_main

    start = time.time()
    _, _, overrides = job_context()
    record: dict[str, Any] = {"command": "crrl_mj.train", "run_dir": None}
    try:
        cfg = train_main.finish(dict_cfg, overrides)
        run_dir = train_main.run_folder(cfg)
        record["run_dir"] = str(run_dir)
        record["task"], record["seed"] = cfg.task.name, cfg.seed
        rc = train_main.run_in(cfg, run_dir)
        record["figures"] = _train_figures(run_dir)
    except (CliError, ValueError, OSError, RuntimeError) as exc:
        print(f"error: {train_main._one_line(exc)}", file=sys.stderr)
        record["error"] = train_main._one_line(exc)
        rc = 1
    record["exit_code"] = rc
    record["wall_s"] = round(time.time() - start, 1)
    record_job(record)
    return rc


def _train_figures(run_dir: Path) -> dict[str, float]:
    from crrl_mj.train.pipeline import _train_summary

    try:
        episodes = json.loads((run_dir / "episodes.json").read_text())
    except (OSError, ValueError):
        return {}
    s = _train_summary(episodes, [])
    return {"episodes": s["episodes"], "reward_last_v1": s["reward_last_v1"], "reward_last_v2": s["reward_last_v2"],
            "collisions_last_v2": s["collisions_last_v2"], "recoveries_last": s["recoveries_last"]}


def eval_job(cfg) -> int:
    """One ``python -m crrl_mj.eval`` job of a multirun: its run folder is the job's Hydra
    folder ``<out>/multirun/<date_time>/<job number>`` (``out=`` places the sweep)."""
    import dataclasses

    from crrl_mj.eval.errors import EvalError
    from crrl_mj.eval.runner import run_evaluation

    start = time.time()
    folder, _, _ = job_context()
    cfg = dataclasses.replace(cfg, out=str(folder))
    record: dict[str, Any] = {"command": "crrl_mj.eval", "run_dir": None}
    try:
        result = run_evaluation(cfg)
        record["run_dir"], record["report"] = str(result.run_dir), str(result.report_path)
        v2 = result.episodes[result.episodes["vehicle"] == "v2"]
        record["figures"] = {f"{c}_reward_mean": float(g["reward"].mean()) for c, g in v2.groupby("condition")}
        print(f"wrote {result.report_path}")
        rc = 0
    except EvalError as exc:
        print(f"error: {exc}", file=sys.stderr)
        record["error"], rc = str(exc), 1
    record["exit_code"] = rc
    record["wall_s"] = round(time.time() - start, 1)
    record_job(record)
    return rc


# ------------------------------------------------------------------ the summary
_LAST: dict[str, Any] = {}


def summarize(sweep_dir: str | Path) -> dict[str, Any]:
    """Gather ``<sweep_dir>/*/job.json`` into ``sweep_summary.{json,md}``; the summary dict."""
    sweep_dir = Path(sweep_dir)
    jobs = []
    for path in sweep_dir.glob(f"*/{JOB_FILE}"):
        try:
            jobs.append(json.loads(path.read_text()))
        except (OSError, ValueError):
            jobs.append({"job": path.parent.name, "exit_code": None, "error": f"unreadable {path}"})
    expected = _expected_jobs(sweep_dir)
    done = {str(j.get("job")) for j in jobs}
    for num, overrides in enumerate(expected):  # a job that died without a record (killed, out of memory)
        if str(num) not in done:
            jobs.append({"job": num, "overrides": overrides, "exit_code": None,
                         "error": "no job.json: the job did not finish"})
    jobs.sort(key=lambda j: int(j["job"]) if str(j.get("job")).isdigit() else 1 << 30)
    failed = [j for j in jobs if j.get("exit_code") != 0]
    summary = {"sweep_dir": str(sweep_dir), "jobs": jobs, "n_jobs": len(jobs), "n_failed": len(failed)}
    atomic_write_text(sweep_dir / SUMMARY_JSON, json.dumps(summary, indent=2, default=str))
    figure_keys = sorted({k for j in jobs for k in (j.get("figures") or {})})
    lines = ["# Sweep summary", "", f"sweep folder: `{sweep_dir}`", "",
             f"{len(jobs)} jobs, {len(jobs) - len(failed)} succeeded, {len(failed)} failed", "",
             "| job | overrides | exit | wall (s) | run folder | " + " | ".join(figure_keys) + " |",
             "|---|---|---|---|---|" + "---|" * len(figure_keys)]
    for j in jobs:
        figs = j.get("figures") or {}
        cells = [_fmt(figs.get(k)) for k in figure_keys]
        exit_ = j.get("exit_code")
        lines.append(f"| {j.get('job')} | {' '.join(j.get('overrides', []))} | {'-' if exit_ is None else exit_} | "
                     f"{j.get('wall_s', '-')} | {j.get('run_dir') or '-'} | " + " | ".join(cells) + " |")
    errors = [j for j in jobs if j.get("error")]
    if errors:
        lines += ["", "errors:"] + [f"- job {j.get('job')}: {j['error']}" for j in errors]
    atomic_write_text(sweep_dir / SUMMARY_MD, "\n".join(lines) + "\n")
    return summary


def _expected_jobs(sweep_dir: Path) -> list[list[str]]:
    """The overrides of every job :func:`run_multirun` launched in this process ([] if unknown)."""
    return list(_LAST.get("expected_jobs") or [])


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.2f}"
    return str(value)


try:
    from hydra.experimental.callback import Callback as _Callback
except ImportError:  # pragma: no cover - hydra missing: the CLIs say so
    _Callback = object  # type: ignore[misc,assignment]


class SweepSummary(_Callback):
    """Hydra callback: at the end of a multirun, :func:`summarize` the sweep folder."""

    def on_multirun_end(self, config, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        summary = summarize(sweep_dir)
        _LAST["summary"] = summary
        print(f"[crrl_mj] sweep: {summary['n_jobs']} jobs, {summary['n_failed']} failed; "
              f"summary in {sweep_dir / SUMMARY_MD}", flush=True)


def run_multirun(argv: Sequence[str], *, prog: str, config_module: str, task_function,
                 validate_one: Callable[[list[str]], Any]) -> int:
    """Check the launcher, expand and validate every job, then run Hydra's multirun; the exit
    code is 1 if any job failed (or none ran)."""
    import hydra

    argv = list(argv)
    check_launcher(argv)
    jobs = expand(without_flags(argv), config_module, sweep_params_of(config_module))
    validate_jobs(jobs, validate_one)
    _LAST.clear()
    _LAST["expected_jobs"] = jobs
    app = hydra.main(version_base="1.3", config_path=f"pkg://{config_module}", config_name="config")(task_function)
    saved = sys.argv
    sys.argv = [prog, *argv]
    try:
        app()
    except SystemExit as exc:  # Hydra exits 1 after printing its own error
        code = exc.code
        if code:
            return int(code) if isinstance(code, int) else 1
    finally:
        sys.argv = saved
    summary = _LAST.get("summary")
    if summary is None:
        return 1
    return 1 if summary["n_failed"] else 0
