"""Runs the ablation's episodes in worker processes, then reads the metrics from MCAP.

Work is split into :class:`EpisodeTask` s: by default one per (condition, scenario), or
chunks of ``episodes_per_task`` episodes. A task builds one ``DrivingGymEnv`` (V1 without
recovery, V2 with the condition's recovery mode, no terminations, telemetry to one MCAP
file) and the two frozen policies (V1 pretrained; V2 pretrained for A/B, causal-trained for
C/D), plays its episodes with deterministic actions, closes the file and reads the per-episode
metrics back from it (:func:`crrl_mj.eval.metrics.episode_metrics`). Tasks run in a
``spawn`` process pool (``workers`` processes, one torch/BLAS thread each); ``workers=0``
runs them in this process.

Pairing: episode *k* of scenario *s* gets the seed ``episode_seeds(seed, s)[k]`` in every
condition and the world seed is ``seed`` everywhere, so ``reset(seed=...)`` starts paired
episodes alike (what differs afterwards is the policy and the recovery).

The environment and the policy loader are injectable (``env_factory(task)`` and
``policy_loader(path)``, picklable top-level callables) so the runner can be tested with
small fakes; the defaults use ``crrl_mj.train.gym_env.DrivingGymEnv`` and
``crrl_mj.train.policy.DrivingPolicy``.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import time
import traceback
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from crrl_mj.cli import fresh_dir

from .conditions import CONDITIONS, V1_RECOVERY
from .config import EvalConfig, scenario_path, seeded
from .errors import EvalError
from .metrics import episode_metrics

EnvFactory = Callable[["EpisodeTask"], Any]
PolicyLoader = Callable[[str], Any]


@dataclass(frozen=True)
class EpisodeTask:
    """One worker job: some episodes of one condition in one scenario, one MCAP file."""

    index: int
    condition: str
    scenario: str
    part: int
    episode_ids: tuple[int, ...]
    """Episode indices within the (condition, scenario) cell, shared across conditions."""
    episode_seeds: tuple[int, ...]
    mcap_path: str
    world_seed: int
    max_steps: int
    policies: tuple[str, str]
    """Checkpoint paths for (V1, V2)."""
    recovery: tuple[str, str]
    """Recovery modes for (V1, V2)."""
    risk_model: str | None
    recovery_timeout: int
    reward: str
    log_images: bool
    train_seed: int | None = None
    """The training seed whose models this task plays (``seeds=[...]``); None without seeds."""
    video_path: str | None = None
    """Record the task's first episode (both chase cameras) to this file (mp4 or gif)."""
    recovery_rules: str = "default"
    """``default`` or ``paper_literal`` (:meth:`RecoveryConfig.paper_literal`)."""

    @property
    def label(self) -> str:
        seed = "" if self.train_seed is None else f" seed {self.train_seed}"
        return f"{self.condition}/{self.scenario}{seed}" + (f" part {self.part}" if self.part else "")

    def metadata(self) -> dict[str, Any]:
        """Extra MCAP run metadata: what this file is within the evaluation."""
        return {
            "eval": json.dumps({
                "condition": self.condition, "scenario": self.scenario, "part": self.part,
                "episode_ids": list(self.episode_ids), "episode_seeds": list(self.episode_seeds),
                "policies": list(self.policies), "recovery": list(self.recovery),
                "risk_model": self.risk_model, "recovery_timeout": self.recovery_timeout,
                "recovery_rules": self.recovery_rules, "reward": self.reward, "train_seed": self.train_seed,
            }),
        }


@dataclass
class EvalResult:
    """What :func:`run_evaluation` produced."""

    run_dir: Path
    report_path: Path
    episodes: pd.DataFrame
    timing: dict[str, float]


def episode_seeds(seed: int, scenario: str, episodes: int) -> list[int]:
    """Per-episode reset seeds of a scenario: the same in every condition.

    A prefix property holds: the first k seeds do not depend on ``episodes``, so a short run
    replays the first episodes of a long one.
    """
    sequence = np.random.SeedSequence([int(seed), zlib.crc32(scenario.encode())])
    return [int(s) for s in sequence.generate_state(int(episodes), dtype=np.uint32)]


def plan_tasks(cfg: EvalConfig, run_dir: str | Path) -> list[EpisodeTask]:
    """The worker tasks of a validated config, MCAP files under ``run_dir/mcap`` (with
    ``seeds=[...]``: ``run_dir/mcap/seed_<s>`` for each training seed, every seed playing the
    same episode seeds, so episodes are paired across conditions *and* training seeds)."""
    if not cfg.seeds:
        return _plan(cfg, Path(run_dir) / "mcap", [], None)
    tasks: list[EpisodeTask] = []
    for train_seed in cfg.seeds:
        _plan(seeded(cfg, train_seed), Path(run_dir) / "mcap" / f"seed_{train_seed}", tasks, train_seed)
    return tasks


def _plan(cfg: EvalConfig, mcap_dir: Path, tasks: list[EpisodeTask], train_seed: int | None) -> list[EpisodeTask]:
    chunk = cfg.episodes_per_task or cfg.episodes
    # run_dir/mcap[/seed_s] -> run_dir/videos[/seed_s]
    video_dir = (mcap_dir.parent / "videos" if train_seed is None
                 else mcap_dir.parent.parent / "videos" / f"seed_{train_seed}")
    for scenario in cfg.scenarios:
        seeds = episode_seeds(cfg.seed, scenario, cfg.episodes)
        pretrained = scenario_path(cfg.pretrained, scenario)
        for condition_name in cfg.conditions:
            condition = CONDITIONS[condition_name]
            risk_path = getattr(cfg, condition.risk_key) or cfg.risk_model
            risk_model = scenario_path(risk_path, scenario) if risk_path else None
            v2_policy = (pretrained if condition.policy == "pretrained"
                         else scenario_path(getattr(cfg, condition.policy), scenario))
            parts = range(0, cfg.episodes, chunk)
            for part, start in enumerate(parts):
                ids = tuple(range(start, min(start + chunk, cfg.episodes)))
                suffix = f"_part{part}" if len(parts) > 1 else ""
                tasks.append(EpisodeTask(
                    index=len(tasks),
                    condition=condition_name,
                    scenario=scenario,
                    part=part if len(parts) > 1 else 0,
                    episode_ids=ids,
                    episode_seeds=tuple(seeds[i] for i in ids),
                    mcap_path=str(mcap_dir / f"{condition_name}_{scenario}{suffix}.mcap"),
                    world_seed=int(cfg.seed),
                    max_steps=int(cfg.max_steps),
                    policies=(str(pretrained), str(v2_policy)),
                    recovery=(V1_RECOVERY, condition.recovery),
                    # Given to every condition when configured, so that the causal reward's
                    # shaping term is computed the same way wherever a recovery runs (Ds gets
                    # its shuffled-label model instead).
                    risk_model=risk_model,
                    recovery_timeout=int(cfg.recovery_timeout),
                    recovery_rules=str(cfg.recovery_rules),
                    reward=cfg.reward,
                    log_images=bool(cfg.log_images),
                    train_seed=train_seed,
                    video_path=(str(video_dir / f"{condition_name}_{scenario}.{cfg.video}")
                                if cfg.video != "none" and start == 0 else None),
                ))
    return tasks


# ------------------------------------------------------------------ defaults (real env/policy)
def make_env(task: EpisodeTask) -> Any:
    """The evaluation ``DrivingGymEnv`` of a task (no terminations, MCAP telemetry)."""
    from crrl_mj.train.gym_env import DrivingGymEnv
    from crrl_mj.train.recovery import RecoveryConfig
    from crrl_mj.train.reward import CausalRewardConfig

    return DrivingGymEnv(
        scenario=task.scenario,
        seed=task.world_seed,
        max_steps=task.max_steps,
        recovery=task.recovery,
        risk_model=task.risk_model,
        recovery_config=(RecoveryConfig.paper_literal(timeout_steps=task.recovery_timeout)
                         if task.recovery_rules == "paper_literal"
                         else RecoveryConfig(timeout_steps=task.recovery_timeout)),
        reward=task.reward,
        # the paper's literal reward, so the reward column compares with the paper's tables
        # (training caps recovery at cruising by default; metrics add driving_reward)
        reward_config=CausalRewardConfig(recovery_at_most_cruise=False),
        terminate_on=(),
        telemetry=task.mcap_path,
        telemetry_metadata=task.metadata(),
        log_images=task.log_images,
    )


def load_policy(path: str) -> Any:
    """A frozen ``DrivingPolicy`` (one torch thread: the workers are the parallelism)."""
    import torch

    torch.set_num_threads(1)
    from crrl_mj.train.policy import DrivingPolicy

    return DrivingPolicy.load(path)


# ------------------------------------------------------------------ one task
_POLICY_CACHE: dict[tuple[Any, str], Any] = {}


def _policy(loader: PolicyLoader, path: str) -> Any:
    key = (loader, str(Path(path).resolve()))
    if key not in _POLICY_CACHE:
        _POLICY_CACHE[key] = loader(path)
    return _POLICY_CACHE[key]


def _act(v1_policy: Any, v2_policy: Any, obs: dict[str, np.ndarray]) -> np.ndarray:
    seg, nav = obs.get("segmentation"), obs["nav"]
    if v1_policy is v2_policy:  # one batched call for both cars
        return np.asarray(v1_policy.act(seg, nav), dtype=np.float64).reshape(2, 2)
    a1 = v1_policy.act(None if seg is None else seg[:1], nav[:1])
    a2 = v2_policy.act(None if seg is None else seg[1:], nav[1:])
    return np.concatenate([np.asarray(a1, np.float64).reshape(1, 2),
                           np.asarray(a2, np.float64).reshape(1, 2)])


def run_task(
    task: EpisodeTask,
    env_factory: EnvFactory | None = None,
    policy_loader: PolicyLoader | None = None,
    on_episode: Callable[[int], None] | None = None,
) -> pd.DataFrame:
    """Play a task's episodes, then return their metrics as read from its MCAP file.

    Columns: ``condition, scenario, episode, seed, vehicle, mcap, local_episode`` and the
    metric columns. Raises EvalError if the file does not hold the task's episodes.
    """
    env_factory = env_factory or make_env
    policy_loader = policy_loader or load_policy
    start = time.perf_counter()
    v1_policy = _policy(policy_loader, task.policies[0])
    v2_policy = _policy(policy_loader, task.policies[1])
    env = env_factory(task)
    steps = 0
    cameras = video = None
    try:
        for k, seed in enumerate(task.episode_seeds):
            obs, _ = env.reset(seed=int(seed))
            if k == 0 and task.video_path is not None:
                cameras, video = _open_video(env, task.video_path)
                video.append(cameras.frame(None))
            for _ in range(task.max_steps):
                obs, _, terminated, truncated, _ = env.step(_act(v1_policy, v2_policy, obs))
                steps += 1
                if video is not None:
                    video.append(cameras.frame(None))
                if terminated or truncated:
                    break
            if video is not None:
                video.close()
                cameras.close()
                cameras = video = None
            if on_episode is not None:
                on_episode(steps)
    finally:
        if video is not None:
            video.close()
        if cameras is not None:
            cameras.close()
        env.close()
    run_s = time.perf_counter() - start
    return _task_metrics(task, run_s, steps)


def _open_video(env: Any, path: str) -> tuple[Any, Any]:
    """Chase cameras of both egos (``v1/track`` | ``v2/track``) on the env's physics, and the
    streaming writer (:class:`crrl_mj.envs.rollout.VideoWriter`) for ``path``."""
    from crrl_mj.envs.rollout import VideoFrames, VideoWriter

    physics_env = getattr(env, "_base", env)  # DrivingGymEnv wraps the dm_control env
    if not hasattr(physics_env, "physics"):
        raise EvalError(f"video={Path(path).suffix[1:]}: this environment has no physics to render")
    return VideoFrames(physics_env, "track"), VideoWriter(path, Path(path).suffix[1:])


def _task_metrics(task: EpisodeTask, run_s: float, steps: int) -> pd.DataFrame:
    metrics = episode_metrics(task.mcap_path)
    local = sorted(metrics["episode"].unique())
    if local != list(range(len(task.episode_ids))):
        raise EvalError(
            f"{task.mcap_path}: holds episodes {local}, expected 0-{len(task.episode_ids) - 1}"
        )
    metrics = metrics.rename(columns={"episode": "local_episode"})
    metrics.insert(0, "episode", [task.episode_ids[i] for i in metrics["local_episode"]])
    metrics.insert(0, "scenario", task.scenario)
    metrics.insert(0, "condition", task.condition)
    metrics.insert(3, "seed", [task.episode_seeds[i] for i in metrics["local_episode"]])
    if task.train_seed is not None:
        metrics.insert(2, "train_seed", int(task.train_seed))
    metrics["mcap"] = task.mcap_path
    metrics.attrs["run_s"] = run_s
    metrics.attrs["steps"] = steps
    return metrics


# ------------------------------------------------------------------ the process pool
_PROGRESS_QUEUE: Any = None


def _init_worker(queue: Any) -> None:
    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = queue
    # One thread per library and process: the processes are the parallelism. LP_NUM_THREADS
    # is Mesa llvmpipe's render thread count (software EGL); several workers each spawning
    # one thread per core would oversubscribe the CPU. Set before mujoco/EGL load (the
    # worker has imported neither yet); an explicit user setting of LP_NUM_THREADS wins.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    os.environ.setdefault("LP_NUM_THREADS", "0")  # 0: rasterise in this thread (see world_group.worker_setup)
    from crrl_mj.train.worker import preload_compiler_stack

    preload_compiler_stack()  # triton's import stack before the first render (CUDA builds of torch)


def _worker_run(task: EpisodeTask, env_factory: EnvFactory, policy_loader: PolicyLoader
                ) -> dict[str, Any]:
    def report(_steps: int) -> None:
        if _PROGRESS_QUEUE is not None:
            _PROGRESS_QUEUE.put(task.index)

    try:
        metrics = run_task(task, env_factory, policy_loader, on_episode=report)
        return {"metrics": metrics, "run_s": metrics.attrs["run_s"], "steps": metrics.attrs["steps"]}
    except BaseException as exc:  # noqa: BLE001 - reported to the parent as one line + log
        return {"error": f"{type(exc).__name__}: {exc}".splitlines()[0],
                "traceback": traceback.format_exc()}


def _drain(queue: Any, bar: Any) -> None:
    import queue as queue_module

    while True:
        try:
            queue.get_nowait()
        except (queue_module.Empty, OSError, EOFError):
            return
        bar.update(1)


def execute_tasks(
    tasks: Sequence[EpisodeTask],
    workers: int,
    *,
    env_factory: EnvFactory | None = None,
    policy_loader: PolicyLoader | None = None,
    progress: bool = True,
    error_log: str | Path | None = None,
) -> list[dict[str, Any]]:
    """Run every task; results in task order. One failed task stops the run (EvalError).

    ``workers=0`` runs in this process; otherwise a ``spawn`` pool of
    ``min(workers, len(tasks))`` processes. ``None`` factories mean :func:`make_env` and
    :func:`load_policy`.
    """
    from tqdm.auto import tqdm

    env_factory = env_factory or make_env
    policy_loader = policy_loader or load_policy
    total = sum(len(t.episode_ids) for t in tasks)
    results: list[dict[str, Any] | None] = [None] * len(tasks)
    with tqdm(total=total, unit="episode", desc="evaluation", disable=not progress,
              dynamic_ncols=True) as bar:
        if workers == 0:  # in this process: triton's stack before the first render (CUDA builds of torch)
            from crrl_mj.train.worker import preload_compiler_stack

            preload_compiler_stack()
            for task in tasks:
                results[task.index] = _worker_run_inline(task, env_factory, policy_loader, bar)
                _raise_if_failed(task, results[task.index], error_log)
            return results  # type: ignore[return-value]
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        pool = ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=ctx,
                                   initializer=_init_worker, initargs=(queue,))
        try:
            futures = {pool.submit(_worker_run, t, env_factory, policy_loader): t for t in tasks}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
                _drain(queue, bar)
                for future in done:
                    task = futures[future]
                    try:
                        result = future.result()
                    except Exception as exc:  # noqa: BLE001 - e.g. a worker killed by the OS
                        from crrl_mj.train.worker import dead_workers

                        dead = dead_workers(list(getattr(pool, "_processes", {}).values()))
                        result = {"error": f"worker process failed: {type(exc).__name__}: {exc}"
                                           + (f" ({dead})" if dead else ""),
                                  "traceback": traceback.format_exc()}
                    results[task.index] = result
                    _raise_if_failed(task, result, error_log)
            _drain(queue, bar)
            bar.update(total - bar.n)
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
        queue.close()
    return results  # type: ignore[return-value]


def _worker_run_inline(task, env_factory, policy_loader, bar) -> dict[str, Any]:
    try:
        metrics = run_task(task, env_factory, policy_loader, on_episode=lambda _s: bar.update(1))
        return {"metrics": metrics, "run_s": metrics.attrs["run_s"], "steps": metrics.attrs["steps"]}
    except Exception as exc:  # noqa: BLE001 - same reporting as the pool path
        return {"error": f"{type(exc).__name__}: {exc}".splitlines()[0],
                "traceback": traceback.format_exc()}


def _raise_if_failed(task: EpisodeTask, result: dict[str, Any], error_log) -> None:
    if "error" not in result:
        return
    where = ""
    if error_log is not None:
        Path(error_log).write_text(f"task {task.label}\n{result.get('traceback', '')}")
        where = f" (traceback in {error_log})"
    raise EvalError(f"{task.label}: {result['error']}{where}")


# ------------------------------------------------------------------ the whole evaluation
def run_evaluation(
    cfg: EvalConfig,
    *,
    env_factory: EnvFactory | None = None,
    policy_loader: PolicyLoader | None = None,
    versions_used: dict[str, str] | None = None,
) -> EvalResult:
    """Run a validated config end to end: episodes -> MCAP -> metrics -> report.

    The run folder is ``fresh_dir(cfg.out)`` (never an existing, non-empty folder).
    """
    from omegaconf import OmegaConf

    from .report import build_report, exclude_invalid

    total_start = time.perf_counter()
    if getattr(cfg, "encoder_precision", ""):  # the workers build their encoders from it
        os.environ["CRRL_ENCODER_PRECISION"] = cfg.encoder_precision
    run_dir = fresh_dir(cfg.out)
    config = dataclasses.asdict(cfg)
    config["out"] = str(run_dir)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(config)))
    tasks = plan_tasks(cfg, run_dir)
    (run_dir / "mcap").mkdir(exist_ok=True)
    for parent in sorted({Path(t.mcap_path).parent for t in tasks}):
        parent.mkdir(parents=True, exist_ok=True)

    start = time.perf_counter()
    results = execute_tasks(tasks, cfg.workers, env_factory=env_factory,
                            policy_loader=policy_loader, progress=cfg.progress,
                            error_log=run_dir / "error.log")
    episodes_s = time.perf_counter() - start

    episodes = pd.concat([r["metrics"] for r in results], ignore_index=True)
    episodes["mcap"] = [os.path.relpath(p, run_dir) for p in episodes["mcap"]]
    order = ["condition", "scenario", *(["train_seed"] if cfg.seeds else []), "episode", "vehicle"]
    episodes = episodes.sort_values(order, kind="stable").reset_index(drop=True)
    episodes.to_csv(run_dir / "episodes.csv", index=False)

    n_episodes = sum(len(t.episode_ids) for t in tasks)
    n_steps = int(sum(r["steps"] for r in results))
    timing = {
        "episodes": n_episodes,
        "control_steps": n_steps,
        "workers": cfg.workers,
        "tasks": len(tasks),
        "episodes_wall_s": episodes_s,
        "episodes_per_s": n_episodes / episodes_s if episodes_s > 0 else float("nan"),
        "steps_per_s": n_steps / episodes_s if episodes_s > 0 else float("nan"),
        "task_busy_s": float(sum(r["run_s"] for r in results)),
    }
    report = build_report(run_dir, episodes, config=config, versions_used=versions_used,
                          timing=timing, holm_family=cfg.holm_family)
    if cfg.seeds:
        from .seeds_report import build_multiseed_report

        build_multiseed_report(run_dir, exclude_invalid(episodes)[0], config=config,
                               conditions=cfg.conditions)
    timing["total_wall_s"] = time.perf_counter() - total_start
    (run_dir / "timing.json").write_text(json.dumps(timing, indent=2))
    return EvalResult(run_dir, report.report_path, episodes, timing)
