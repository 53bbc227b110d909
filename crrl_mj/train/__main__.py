"""``python -m crrl_mj.train task=tjunction``: the main job (see ``crrl_mj.train.pipeline``).

Stages: pretrained artefacts (shipped, or regenerated) -> collect logs -> fit the causal model
-> causal training of V2 next to the frozen pretrained V1. Configuration is Hydra (structured
config ``crrl_mj.train.config.TrainConfig``, groups ``task`` and ``preset``), composed with
Hydra's compose API so that a bad value is one line on stderr and exit code 1 before anything
is written. SIGINT / SIGTERM finish the running iteration, save, close the MCAP files and exit
130 / 143; ``resume=<run folder>`` continues.

Run folders are ``<out>/<task>/seed_<seed>`` (``_1``, ``_2``, ... when taken), claimed
atomically (:func:`crrl_mj.cli.fresh_dir`), so processes started together never share one. A
job that a scheduler requeues (SLURM: same job id, or ``CRRL_JOB_ID``) finds the folder it
claimed before and continues it by itself when the config is the same (:func:`run_folder`).
``-m`` / ``--multirun`` sweeps through Hydra's launchers: :mod:`crrl_mj.sweep`.
"""

from __future__ import annotations

import sys
from pathlib import Path

USAGE = """usage: python -m crrl_mj.train [task=straight|roundabout|tjunction] [preset=default|paper|smoke] [key=value ...]

Trains CRRL on one scenario: uses the shipped VAE encoder and pretrained driver (or regenerates
them), collects two-vehicle logs, fits the causal Bayesian network, then trains V2 with the
recovery arbiter and the causal reward while V1 replays the frozen pretrained policy.
Outputs go to a fresh folder <out>/<task>/seed_<seed> (printed at the end): config.json, logs/,
causal_model.npz, checkpoints/, train_logs/ (MCAP), tensorboard/, training_curve.png, summary.md.

Sweeps (Hydra multirun): python -m crrl_mj.train -m task=straight,tjunction seed=0,1 [hydra/launcher=joblib|
submitit_local|submitit_slurm|ray]; the paper's grid: -m grid=paper. Each job gets its own seeded run
folder; <out>/multirun/<date_time>/sweep_summary.md lists them (docs/cluster.md).

"""


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    keep = []
    for ln in lines:
        if ln.startswith(("Config search path", "provider=", "Set the environment variable")):
            break
        if ln.startswith(("full_key:", "object_type=", "reference_type=")):
            continue
        keep.append(ln)
    out = " ".join(keep) if keep else type(exc).__name__
    if exc.__cause__ is not None and str(exc.__cause__).strip():
        out += ": " + _one_line(exc.__cause__)
    if out.startswith("Could not override"):
        out = out.split(". To append")[0] + ": no such option (see --help)"
    return out


CONFIG_MODULE = "crrl_mj.train.conf"


def register_schema() -> None:
    from hydra.core.config_store import ConfigStore

    from crrl_mj.train.config import TrainConfig

    ConfigStore.instance().store(name="train_schema", node=TrainConfig)


def compose(argv: list[str]):
    """Hydra-compose ``argv`` overrides into a validated :class:`TrainConfig` object."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    register_schema()
    bad = [a for a in argv if "=" not in a]
    if bad:
        raise ValueError(f"argument {bad[0]!r} is not key=value; try --help (sweeps: add -m)")
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module=CONFIG_MODULE, version_base="1.3"):
        cfg = hydra_compose(config_name="config", overrides=list(argv))
    return finish(cfg, argv)


def finish(cfg, argv: list[str]):
    """A composed DictConfig (no ``hydra`` node) -> a validated :class:`TrainConfig`;
    ``argv`` are the overrides it was composed with (``resume=`` reapplies only those)."""
    from omegaconf import OmegaConf

    from crrl_mj.train.config import check_keys, validate

    check_keys(OmegaConf.to_container(cfg, resolve=False))
    obj = OmegaConf.to_object(cfg)
    _check_seed(obj.seed)
    validate(obj)
    if obj.resume:
        from crrl_mj.train.config import resume_config
        from crrl_mj.train.trainer import check_resume_folder

        obj = resume_config(obj, argv)
        validate(obj)
        check_resume_folder(obj.resume)
    from crrl_mj.train.config import resolve_runtime

    obj = resolve_runtime(obj)
    import crrl_mj.envs as envs

    try:  # the scene's NPC / pedestrian capacity, before any folder exists
        envs.check_options(obj.task.name, obj.seed, num_npcs=obj.npcs, num_pedestrians=obj.pedestrians,
                           vehicle=obj.vehicle)
    except ValueError as exc:
        raise ValueError(str(exc).replace("num_npcs=", "npcs=").replace("num_pedestrians=", "pedestrians=")) from None
    if obj.encoder:  # opened now (digest, schema), not after the run folder exists
        from crrl_mj.perception import FrozenEncoder

        try:
            FrozenEncoder.load(obj.encoder)
        except (OSError, ValueError, RuntimeError) as exc:
            raise ValueError(f"encoder={obj.encoder}: {exc}") from None
    if obj.pretrained:  # opened now (weights_only: runs no code), not after the run folder exists
        from crrl_mj.train.policy import load_checkpoint

        try:
            load_checkpoint(obj.pretrained)
        except (OSError, ValueError) as exc:
            raise ValueError(f"pretrained={obj.pretrained}: {exc}") from None
    return obj


#: The seed of every stage; collection adds 10,000 and each world its index, all within what
#: ``np.random`` takes (2**32 - 1).
TRAIN_SEED_MAX = 2**31 - 1


def _check_seed(seed: int) -> None:
    from crrl_mj.cli import check_value

    check_value("seed", seed, int, min=0, max=TRAIN_SEED_MAX)


def main(argv: list[str] | None = None) -> int:
    from crrl_mj.cli import quiet_library_warnings

    quiet_library_warnings()
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        from crrl_mj.train.config import help_text

        print(USAGE + help_text())
        return 0
    from crrl_mj.sweep import is_multirun

    if is_multirun(argv):
        return multirun(argv)
    try:
        from hydra.errors import HydraException
        from omegaconf.errors import OmegaConfBaseException

        try:
            cfg = compose(argv)
        except (HydraException, OmegaConfBaseException, ValueError) as exc:
            print(f"error: {_one_line(exc)}", file=sys.stderr)
            return 1
    except ImportError as exc:  # pragma: no cover - broken install
        print(f"error: {exc}", file=sys.stderr)
        return 1

    try:
        run_dir = run_folder(cfg)
    except (ValueError, OSError) as exc:  # OSError: the folder cannot be made or locked (read-only, ...)
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return run_in(cfg, run_dir)


def _checked_compose(overrides: list[str]):
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        return compose(overrides)
    except (HydraException, OmegaConfBaseException, ValueError) as exc:
        raise ValueError(_one_line(exc)) from None


def multirun(argv: list[str]) -> int:
    """``-m``: every job composed and checked first, then Hydra's sweeper and launcher
    (:mod:`crrl_mj.sweep`); 1 if any job failed."""
    from crrl_mj.cli import CliError
    from crrl_mj.sweep import run_multirun, train_job

    register_schema()
    try:
        return run_multirun(argv, prog="python -m crrl_mj.train", config_module=CONFIG_MODULE,
                            task_function=train_job, validate_one=_checked_compose)
    except CliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


class _Terminated(BaseException):
    """SIGTERM outside the training stage's own handlers (which finish the iteration first)."""


def _raise_terminated(signum, frame) -> None:
    raise _Terminated


def run_in(cfg, run_dir: Path) -> int:
    """Run the pipeline of a composed config in ``run_dir``; the exit code.

    SIGINT / SIGTERM in a stage other than training (which finishes its iteration and saves,
    ``crrl_mj.train.signals``) stop the run with one line naming how to resume it, exit 130 /
    143; a stage's output counts only once it is complete, so a resume redoes the stopped stage."""
    import signal

    from crrl_mj.train.pipeline import Pipeline

    print(f"[crrl_mj.train] run folder: {run_dir}", flush=True)
    previous, installed = signal.getsignal(signal.SIGTERM), True
    try:
        signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:  # not the main thread (an in-process launcher): leave the handler alone
        installed = False
    try:
        code = Pipeline(cfg, run_dir, progress=cfg.progress).run()
    except OSError as exc:  # a full disk or a read-only folder: the message names the file
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, _Terminated) as exc:
        name, code = ("SIGTERM", 143) if isinstance(exc, _Terminated) else ("SIGINT", 130)
        print(f"error: stopped by {name}; continue with: python -m crrl_mj.train resume={run_dir}", file=sys.stderr)
        return code
    finally:
        if installed:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
        from crrl_mj.cli import unlock_run_dir

        unlock_run_dir(run_dir)
    print(f"[crrl_mj.train] outputs in {run_dir} (summary: {run_dir / 'summary.md'})")
    return code


#: Options that may differ between a job's first start and its requeued start.
_IGNORED_ON_REQUEUE = ("resume", "progress")


def _same_config(folder: Path, cfg) -> bool:
    import json
    from dataclasses import asdict

    path = folder / "config.json"
    if not path.exists():
        return True  # claimed, nothing written yet: the job died right after starting
    try:
        saved = json.loads(path.read_text())["config"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    mine = json.loads(json.dumps(asdict(cfg), default=list))
    return all(saved.get(k) == v for k, v in mine.items() if k not in _IGNORED_ON_REQUEUE)


def run_folder(cfg) -> Path:
    """The folder a composed config runs in.

    ``resume=`` names it; otherwise, inside a scheduler job (:func:`crrl_mj.cli.job_identity`),
    a folder this same job claimed before with the same config is continued (a requeued job
    resumes by itself; ``ValueError`` when its ``checkpoints/last.pt`` is unreadable); otherwise
    a fresh ``<out>/<task>/seed_<seed>`` is claimed atomically.
    """
    from crrl_mj.cli import (
        claimed_dirs,
        fresh_locked_dir,
        job_identity,
        lock_holder,
        lock_run_dir,
        unlock_run_dir,
    )

    if cfg.resume:
        folder = Path(cfg.resume)
        if not lock_run_dir(folder):
            pid = lock_holder(folder)
            raise ValueError(f"resume={cfg.resume}: the run is in use by another process"
                             f"{f' (pid {pid})' if pid else ''}; resume it once that process has ended")
        return folder
    base = Path(cfg.out) / cfg.task.name / f"seed_{cfg.seed}"
    identity = job_identity()
    for folder in claimed_dirs(base, identity):
        # a folder of this job id that a running process holds is another run, never shared
        if _same_config(folder, cfg) and lock_run_dir(folder):
            from crrl_mj.train.trainer import check_resume_folder

            try:
                check_resume_folder(folder)
            except ValueError:
                unlock_run_dir(folder)
                raise
            print(f"[crrl_mj.train] job {identity} restarted: continuing its run folder {folder}", flush=True)
            return folder
    return fresh_locked_dir(base)


if __name__ == "__main__":
    raise SystemExit(main())
