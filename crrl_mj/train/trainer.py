"""The PPO training loop around rsl-rl 5.x: atomic checkpoints, exact resume, std schedule.

rsl-rl's ``OnPolicyRunner`` builds the algorithm from the 5.x config; this module runs the
iterations itself (same calls as ``OnPolicyRunner.learn``: ``act`` -> ``env.step`` ->
``process_env_step`` per step, ``compute_returns`` + ``update`` per iteration; by default the
per-step calls are interleaved with the worlds' step, same operations and numbers:
:meth:`Trainer._overlapped_rollout`) so that it can:

- write checkpoints atomically (temp file + ``os.replace``) with the RNG states (torch, numpy,
  python), the env's iteration counter, the train config and the encoder path;
- resume: ``Trainer.load(path)`` restores all of that and restarts the worlds at that
  iteration's seeded episodes, so ``2 + 2`` iterations equal ``4`` exactly on CPU;
- set the action std per iteration (pretraining decays 0.2 -> 0.05; causal training keeps 0.6);
- hold the actor during ``critic_warmup`` iterations (a warm-started actor is not wrecked by
  an untrained critic);
- stop cleanly between iterations (``request_stop``, used by the SIGINT/SIGTERM handlers);
- log scalars to TensorBoard and keep every finished episode's summary for plots.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rsl_rl.runners import OnPolicyRunner

from crrl_mj.fsutil import atomic_write
from crrl_mj.train.policy import load_checkpoint, set_action_std
from crrl_mj.train.schema import resolved_train_cfg

CHECKPOINT_FORMAT = "crrl_mj.checkpoint"


def default_train_cfg(*, stage: str = "causal", num_steps_per_env: int = 500, num_mini_batches: int = 4,
                      learning_rate: float = 1e-4, init_std: float = 0.6, lam: float = 0.95,
                      clipped_value_loss: bool | None = None) -> dict[str, Any]:
    """rsl-rl 5.x config with the paper's PPO table (docs/training.md).

    Actor/critic MLP 500-300-100 tanh, lr 1e-4 fixed schedule, gamma 0.99, clip 0.2, entropy
    0.01, value coefficient 0.5, 7 epochs. ``stage`` picks the algorithm class (pretraining is
    plain PPO, causal training stores executed actions) and the value loss: rsl-rl's clipped
    value loss bounds each update's value change to +-``clip_param`` (0.2) around the
    rollout's values, in reward units; against causal-training returns of +-100 the critic
    could not follow (at 41f5a76 it spanned +-18, RMSE ~74), so causal training uses the plain
    squared error (``clipped_value_loss`` overrides). ``lam``: GAE lambda (1.0 = Monte Carlo
    returns, the paper's; ``preset=paper``).
    """
    if clipped_value_loss is None:
        clipped_value_loss = stage != "causal"
    return {
        "algorithm": {
            "class_name": "crrl_mj.train.ppo:ExecutedActionPPO" if stage == "causal" else "PPO",
            "learning_rate": float(learning_rate),
            "schedule": "fixed",
            "gamma": 0.99,
            "lam": float(lam),
            "clip_param": 0.2,
            "entropy_coef": 0.01,
            "value_loss_coef": 0.5,
            "num_learning_epochs": 7,
            "num_mini_batches": int(num_mini_batches),
            "max_grad_norm": 1.0,
            "desired_kl": 0.01,
            "use_clipped_value_loss": bool(clipped_value_loss),
        },
        "actor": {
            "class_name": "MLPModel",
            "hidden_dims": [500, 300, 100],
            "activation": "tanh",
            "obs_normalization": True,
            "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": float(init_std),
                                 "learn_std": False},
        },
        "critic": {
            "class_name": "MLPModel",
            "hidden_dims": [500, 300, 100],
            "activation": "tanh",
            "obs_normalization": True,
        },
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "num_steps_per_env": int(num_steps_per_env),
        "save_interval": 1,
        "check_for_nan": True,
    }


@dataclass
class StdSchedule:
    """Linear action-std schedule: ``start`` at iteration 0 to ``end`` at ``iterations``."""

    start: float
    end: float
    iterations: int

    def __call__(self, iteration: int) -> float:
        if self.iterations <= 0:
            return self.end
        frac = min(max(iteration / self.iterations, 0.0), 1.0)
        return self.start + (self.end - self.start) * frac


@contextlib.contextmanager
def _torch_threads(n: int | None):
    """Run the block with ``n`` torch threads (``None``: unchanged), then restore."""
    before = torch.get_num_threads()
    if n is None or n == before:
        yield
        return
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def update_threads_from_env() -> int | None:
    """``CRRL_UPDATE_THREADS`` (default 1; ``0``: torch's own setting) as a thread count or None."""
    raw = os.environ.get("CRRL_UPDATE_THREADS", "").strip()
    if raw == "":
        return 1
    try:
        n = int(raw)
    except ValueError:
        n = -1
    if n < 0:
        raise ValueError(f"CRRL_UPDATE_THREADS must be an integer >= 0 (0: torch's setting), got {raw!r}")
    return None if n == 0 else n


def atomic_torch_save(payload: Any, path: Path) -> Path:
    """``torch.save`` with the file's SHA-256 digest inside (:mod:`crrl_mj.digest`, checked by
    :func:`~crrl_mj.train.policy.load_checkpoint`), through :func:`crrl_mj.fsutil.atomic_write`."""
    from crrl_mj.digest import with_digest

    with atomic_write(path) as f:
        buf = io.BytesIO()
        torch.save(payload, buf)
        f.write(with_digest(buf.getvalue()))
    return Path(path)


class Trainer:
    """PPO on a :class:`~crrl_mj.train.vecenv.DrivingVecEnv` (or any VecEnv with
    ``set_iteration`` and ``extras["episodes"]``); see the module docstring.

    ``rollout_threads`` (default 1; ``None`` leaves torch's setting): torch threads while the
    rollout runs, used only when the env encodes its frames in its worker processes
    (``env.encode_in_workers``); the update has its own setting (``update_threads``). Then the
    rollout's tensors in this process are a few rows of the policy MLPs, which two OpenMP
    threads only slow down (each op wakes the sleeping second thread): 0.45-0.69 -> 0.40 CPU ms
    per V1 + V2 forward of 2 rows, more under load, on the critical path (the worlds wait for
    the actions). The same numbers either way (tested with 2 worker worlds). Where this process
    encodes the frames itself, the convolutions' results depend on the thread count, so the
    setting is left alone there.

    ``update_threads`` (default 1, from ``CRRL_UPDATE_THREADS``; ``0`` or ``None``: leave torch's
    setting, the behaviour before the one-thread default): torch threads during the PPO
    update (7 epochs of minibatches of a few hundred rows through 100-500-300-100 MLPs and
    Adam). These ops are too small for two OpenMP threads: every op wakes the second thread,
    and when the other core is busy the first one waits for it. Measured with
    ``bench_train.py``'s configuration (2 worlds, 100 steps per iteration, 200 samples), main
    process CPU per update, loaded machine (load 6.5): 0.50 s with 1 thread against 6.19 s
    with 2, wall 4.2 s against 17.2 s per iteration. The worlds wait for the update, so it is
    on the critical path. The update's float summation order depends on the thread count
    (weights differ at ~1e-7 after one update), so a run with ``CRRL_UPDATE_THREADS=0`` on a
    2-core machine does not reproduce a default run bit for bit; each setting is
    deterministic and resumes exactly.
    """

    rollout_threads: int | None = 1
    #: overlap the main process's per-step bookkeeping with the worlds' step (same numbers;
    #: :meth:`_overlapped_rollout`); False: the serial loop
    overlap_rollout: bool = True

    def __init__(self, env, train_cfg: dict[str, Any], run_dir: str | Path | None, *, seed: int = 0,
                 std_schedule: Callable[[int], float] | None = None, critic_warmup: int = 0,
                 tensorboard: bool = True, metadata: dict[str, Any] | None = None,
                 reward_scale: float = 1.0, metrics_log: str | Path | None = None) -> None:
        if env.rollout_steps != train_cfg["num_steps_per_env"]:
            raise ValueError("env.rollout_steps must equal num_steps_per_env (iterations start at episode boundaries)")
        self.seed = int(seed)
        self.update_threads: int | None = update_threads_from_env()  # an attribute: settable per trainer
        _seed_everything(self.seed)
        self.env = env
        self.train_cfg = copy.deepcopy(train_cfg)
        with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints both models
            # rsl-rl gets the classes the project maps the config's names to, never a name to import
            self.runner = OnPolicyRunner(env, resolved_train_cfg(train_cfg), log_dir=None, device="cpu")
        self.alg = self.runner.alg
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.std_schedule = std_schedule
        self.critic_warmup = int(critic_warmup)
        if not (reward_scale > 0 and np.isfinite(reward_scale)):
            raise ValueError(f"reward_scale must be a finite number > 0, got {reward_scale}")
        self.reward_scale = float(reward_scale)
        self.metadata = dict(metadata or {})
        self.iteration = 0
        self.episodes: list[dict[str, Any]] = []
        self.history: list[dict[str, float]] = []
        self._stop = False
        self._obs = env.get_observations()
        self.writer = None
        if tensorboard and self.run_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(log_dir=str(self.run_dir / "tensorboard"))
        # the same per-iteration scalars as TensorBoard, as /train/metrics in an MCAP file (a
        # Foxglove Plot panel reads them next to the worlds' logs); flushed every iteration
        self.metrics_log = None
        if metrics_log is not None:
            from crrl_mj.telemetry import McapRunWriter

            self.metrics_log = McapRunWriter(metrics_log, {
                "scenario": ",".join(getattr(env, "scenarios", ())) or "unknown", "seed": self.seed,
                "step_limit": int(getattr(env, "max_episode_length", 0)),
                "config": {"train_cfg": self.train_cfg, "reward_scale": self.reward_scale},
                **{k: v for k, v in self.metadata.items() if k in ("stage", "task")}})

    @property
    def actor(self) -> torch.nn.Module:
        return self.alg.get_policy()

    # ------------------------------------------------------------------ loop
    def request_stop(self) -> None:
        """Finish the running iteration, then stop (signal handlers call this)."""
        self._stop = True

    @property
    def stop_requested(self) -> bool:
        return self._stop

    def iterate(self) -> dict[str, float]:
        """One PPO iteration (rollout of ``num_steps_per_env`` steps + update)."""
        t0 = time.perf_counter()
        if self.std_schedule is not None:
            set_action_std(self.actor, self.std_schedule(self.iteration))
        alg, env = self.alg, self.env
        obs = self._obs
        alg.train_mode()
        episodes: list[dict[str, Any]] = []
        reward_sum = 0.0
        overridden = 0.0
        steps = int(self.train_cfg["num_steps_per_env"])
        threads = self.rollout_threads if getattr(env, "encode_in_workers", False) else None
        check = self.train_cfg.get("check_for_nan", True)

        def record(obs, rewards, dones, extras) -> None:
            nonlocal reward_sum, overridden
            if check:
                check_finite(obs, rewards)
            # PPO learns from scaled rewards (critic targets of a size it can fit);
            # every logged reward stays in the env's units
            scaled = rewards * self.reward_scale if self.reward_scale != 1.0 else rewards
            alg.process_env_step(obs, scaled, dones, extras)
            reward_sum += float(rewards.sum())
            overridden += float(getattr(alg, "overridden_fraction", 0.0))
            for e in extras.get("episodes", ()):
                episodes.append(dict(e, iteration=self.iteration))

        with _torch_threads(threads), torch.inference_mode():
            if self._can_overlap():
                obs = self._overlapped_rollout(obs, steps, record, check)
            else:
                for _ in range(steps):
                    actions = alg.act(obs)
                    obs, rewards, dones, extras = env.step(actions)
                    record(obs, rewards, dones, extras)
            alg.compute_returns(obs)
            explained_variance = value_explained_variance(alg.storage.values, alg.storage.returns)
        collect_s = time.perf_counter() - t0
        held = copy.deepcopy(self.actor.state_dict()) if self.iteration < self.critic_warmup else None
        with _torch_threads(self.update_threads):
            loss = alg.update()
        if held is not None:
            self.actor.load_state_dict(held)
        self._obs = obs
        self.iteration += 1
        self.episodes.extend(episodes)
        n_samples = steps * env.num_envs
        stats: dict[str, float] = {
            "iteration": float(self.iteration),
            "mean_step_reward": reward_sum / n_samples,
            "episodes": float(len(episodes)),
            "collect_s": collect_s,
            "update_s": time.perf_counter() - t0 - collect_s,
            "env_steps_per_s": steps * env.num_worlds / max(collect_s, 1e-9),
            "action_std": float(self.actor.output_std.mean()) if hasattr(self.actor, "distribution") else 0.0,
            "recovery_action_share": overridden / steps,
            "value_explained_variance": explained_variance,
            **{f"loss/{k}": float(v) for k, v in loss.items()},
        }
        for key in {k for e in episodes for k, v in e.items() if isinstance(v, float)}:
            vals = [e[key] for e in episodes if isinstance(e.get(key), float)]
            stats[f"episode/{key}"] = float(np.mean(vals))
        self.history.append(stats)
        if self.writer is not None:
            for k, v in stats.items():
                if k != "iteration":
                    self.writer.add_scalar(k if "/" in k else f"train/{k}", v, self.iteration)
            self.writer.flush()
        if self.metrics_log is not None:
            # a NaN is "no value this iteration" (e.g. no episode ended): left out, not a warning
            self.metrics_log.log_metrics({**{k: v for k, v in stats.items() if k != "iteration" and np.isfinite(v)},
                                          "iteration": self.iteration}, time.time_ns())
            self.metrics_log.flush()
        return stats

    def _can_overlap(self) -> bool:
        """Whether :meth:`_overlapped_rollout` applies: asked for, an env with
        ``step_async``/``step_wait_deferred``, rsl-rl's own ``PPO.act``, an MLP actor with a
        Gaussian distribution (whose rollout-time distribution is restored, not recomputed)."""
        from rsl_rl.algorithms import PPO
        from rsl_rl.modules.distribution import GaussianDistribution

        alg = self.alg
        return (self.overlap_rollout and hasattr(self.env, "step_async") and hasattr(self.env, "step_wait_deferred")
                and type(alg).act is PPO.act and not alg.actor.is_recurrent and not alg.critic.is_recurrent
                and getattr(alg, "rnd", None) is None
                and type(getattr(alg.actor, "distribution", None)) is GaussianDistribution)

    def _overlapped_rollout(self, obs, steps: int, record, check: bool):
        """The rollout with the main process's per-step work moved off the critical path.

        The worlds step while this process would otherwise wait for them, so the work that does
        not decide the next actions runs then: the critic's value and the sampled action's
        log-probability of step t (after the actions are sent), and the bookkeeping of step t-1
        (the env's rewards / extras, ``process_env_step``, the finiteness check of the rewards).
        The operations are those of the serial loop (``PPO.act``, then ``env.step``, then
        ``process_env_step``), on the same tensors, and no random number is drawn outside
        ``PPO.act``'s actor call, so the stored rollout and the update are bit for bit the same
        (tested). ``process_env_step`` of step t-1 runs after step t's actor call, so the actor's
        distribution of step t-1 is put back around it (``ExecutedActionPPO`` reads the executed
        action's log-probability from it).
        """
        alg, env = self.alg, self.env
        actor, critic = alg.actor, alg.critic
        transition_cls = type(alg.transition)
        pending = None  # (transition, distribution, obs, finish) of the step in flight's predecessor

        def finish(item) -> None:
            tr, dist, nobs, done_fn = item
            rewards, dones, extras = done_fn()
            current, current_dist = alg.transition, actor.distribution._distribution
            alg.transition, actor.distribution._distribution = tr, dist
            try:
                record(nobs, rewards, dones, extras)
            finally:
                alg.transition, actor.distribution._distribution = current, current_dist

        for _ in range(steps):
            # PPO.act, split: the actions first (they are what the worlds wait for)
            tr = alg.transition
            tr.hidden_states = (actor.get_hidden_state(), critic.get_hidden_state())
            tr.actions = actor(obs, stochastic_output=True).detach()
            env.step_async(tr.actions)
            tr.values = critic(obs).detach()
            tr.actions_log_prob = actor.get_output_log_prob(tr.actions).detach()
            tr.distribution_params = tuple(p.detach() for p in actor.output_distribution_params)
            tr.observations = obs
            dist = actor.distribution._distribution
            alg.transition = transition_cls()
            if pending is not None:
                finish(pending)
            obs, done_fn = env.step_wait_deferred()
            if check:  # the observations feed the next actions: checked now
                check_finite(obs, torch.zeros(1))
            pending = (tr, dist, obs, done_fn)
        if pending is not None:
            finish(pending)
        return obs

    def learn(self, iterations: int, *, keep_every: int = 10,
              callback: Callable[[dict[str, float]], None] | None = None) -> int:
        """Run up to ``iterations`` more iterations (fewer if a stop is requested); returns how
        many ran. After every iteration ``run_dir/checkpoints/last.pt`` is rewritten
        (atomically); ``model_{it}.pt`` is kept every ``keep_every`` iterations and at the end."""
        done = 0
        for _ in range(int(iterations)):
            if self._stop:
                break
            stats = self.iterate()
            done += 1
            if self.run_dir is not None:
                keep = self.iteration % max(keep_every, 1) == 0 or self._stop or done == iterations
                self.save_checkpoint(keep=keep)
            if callback is not None:
                callback(stats)
        return done

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict[str, Any]:
        payload = self.alg.save()
        payload["iter"] = self.iteration
        payload["infos"] = None
        payload["crrl_mj"] = {
            "format": CHECKPOINT_FORMAT,
            "iteration": self.iteration,
            "seed": self.seed,
            "train_cfg": self.train_cfg,
            "encoder": str(self.env.encoder.path) if getattr(self.env.encoder, "path", None) else None,
            "metadata": self.metadata,
            "rng": _rng_state(),
            "history": self.history,
            "episodes": self.episodes,
        }
        return payload

    def save_checkpoint(self, path: str | Path | None = None, *, keep: bool = True) -> Path:
        """Write ``path`` (default: ``run_dir/checkpoints/model_{it}.pt`` when ``keep``, and
        always ``last.pt`` next to it); returns the path written last."""
        payload = self.state()
        if path is not None:
            return atomic_torch_save(payload, Path(path))
        if self.run_dir is None:
            raise ValueError("no run_dir: give a checkpoint path")
        folder = self.run_dir / "checkpoints"
        if keep:
            atomic_torch_save(payload, folder / f"model_{self.iteration}.pt")
        return atomic_torch_save(payload, folder / "last.pt")

    def load(self, path: str | Path, *, resume: bool = True) -> None:
        """``resume=True``: restore everything (weights, optimizer, RNG, iteration, env seeds).
        ``resume=False``: weights only (actor, critic, normalisers), iteration stays 0."""
        payload = load_checkpoint(path)
        if resume:
            check_resumable(payload, path)
        elif payload["crrl_mj"].get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{path}: not a crrl_mj training checkpoint")
        if resume:
            self.alg.load(payload, None, True)
            meta = payload["crrl_mj"]
            self.iteration = int(meta["iteration"])
            self.history = list(meta.get("history", []))
            self.episodes = list(meta.get("episodes", []))
            _set_rng_state(meta["rng"])
            self.env.set_iteration(self.iteration)
            self._obs = self.env.get_observations()
        else:
            self.alg.load(payload, {"actor": True, "critic": True}, True)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.metrics_log is not None:
            self.metrics_log.close()
            self.metrics_log = None

    def write_json(self, name: str, obj: Any) -> Path | None:
        if self.run_dir is None:
            return None
        path = self.run_dir / name
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(obj, indent=2, default=str))
        os.replace(tmp, path)
        return path


def check_resumable(payload: dict[str, Any], path: str | Path) -> None:
    """``ValueError`` (one line) unless ``payload`` is a full training checkpoint (weights,
    optimizer, RNG states, iteration): an exported driver holds only the weights."""
    meta = payload["crrl_mj"]
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a crrl_mj training checkpoint")
    missing = [k for k in ("optimizer_state_dict", "critic_state_dict") if k not in payload]
    missing += [f"crrl_mj.{k}" for k in ("rng", "iteration") if k not in meta]
    if missing:
        what = "an exported driver" if "exported_from" in meta else "not a full training checkpoint"
        raise ValueError(f"{path}: {what} (no {', '.join(missing)}), so training cannot resume from it; "
                         f"resume from a checkpoints/model_<it>.pt of the run, or pass it as pretrained=")


def last_good_checkpoint(folder: str | Path) -> Path | None:
    """The newest ``model_<it>.pt`` in ``folder`` that loads as a resumable checkpoint, if any."""
    found = []
    for p in Path(folder).glob("model_*.pt"):
        it = p.stem.removeprefix("model_")
        if it.isdigit():
            found.append((int(it), p))
    for _, p in sorted(found, reverse=True):
        try:
            check_resumable(load_checkpoint(p), p)
        except (OSError, ValueError):
            continue
        return p
    return None


def check_resume_folder(run_dir: str | Path) -> None:
    """Before resuming a run whose training stage has started (``checkpoints/``, ``history.json``
    or ``episodes.json`` exist): ``ValueError`` (one line, naming the file and the last good
    ``model_<it>.pt``) unless ``checkpoints/last.pt`` is a readable training checkpoint, so a
    resume never starts training over silently."""
    run_dir = Path(run_dir)
    folder = run_dir / "checkpoints"
    last = folder / "last.pt"
    started = folder.is_dir() and any(folder.iterdir())
    started = started or (run_dir / "history.json").is_file() or (run_dir / "episodes.json").is_file()
    if not started and not last.exists():
        return
    try:
        if not last.is_file():
            raise ValueError(f"{last} is missing but training had started in {run_dir}")
        check_resumable(load_checkpoint(last), last)
    except (OSError, ValueError) as exc:
        good = last_good_checkpoint(folder)
        hint = (f"the last good checkpoint is {good}: copy it to {last} to resume from it" if good
                else f"no readable model_<it>.pt in {folder}; start a fresh run instead")
        raise ValueError(f"cannot resume: {exc}; {hint}") from None


def value_explained_variance(values: torch.Tensor, returns: torch.Tensor) -> float:
    """``1 - Var(returns - values) / Var(returns)`` over a rollout: how much of the return
    targets the critic's rollout-time predictions explain (1 perfect, 0 no better than a
    constant, negative worse). NaN when the returns are constant."""
    v = values.detach().reshape(-1).double()
    r = returns.detach().reshape(-1).double()
    var = float(r.var(unbiased=False))
    if not var > 0.0:
        return float("nan")
    return 1.0 - float((r - v).var(unbiased=False)) / var


def check_finite(obs, rewards: torch.Tensor) -> None:
    """``ValueError`` naming the observation group (or the rewards) holding NaN or inf."""
    for key, tensor in obs.items():
        if not torch.isfinite(tensor).all():
            raise ValueError(f"the environment returned non-finite values (NaN or inf) in observation group {key!r}")
    if not torch.isfinite(rewards).all():
        raise ValueError("the environment returned non-finite rewards (NaN or inf)")


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _rng_state() -> dict[str, Any]:
    return plain_rng_state({"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
                            "python": random.getstate()})


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    npy = state["numpy"]
    np.random.set_state((npy["bit_generator"], npy["keys"].numpy().astype(np.uint32), npy["pos"],
                         npy["has_gauss"], npy["cached_gaussian"]))
    py = state["python"]
    random.setstate((py["version"], tuple(py["state"]), py["gauss_next"]))


def plain_rng_state(state: dict[str, Any]) -> dict[str, Any]:
    """RNG states as tensors and plain data, so that checkpoints load with ``weights_only=True``:
    numpy's ``get_state()`` tuple (with its uint32 key array, which ``weights_only`` refuses)
    becomes a dict holding an int64 tensor, python's ``getstate()`` a dict holding a list.
    Also converts the states of checkpoints written before this layout."""
    if isinstance(state.get("numpy"), dict):
        return state
    name, keys, pos, has_gauss, cached = state["numpy"]
    version, mt, gauss_next = state["python"]
    return {"torch": state["torch"],
            "numpy": {"bit_generator": str(name), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
                      "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
            "python": {"version": int(version), "state": [int(x) for x in mt], "gauss_next": gauss_next}}
