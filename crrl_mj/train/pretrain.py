"""Pretraining of the PPO driver without recovery (docs/environments.md reward, docs/training.md PPO, std 0.2 -> 0.05).

    python -m crrl_mj.train.pretrain frames=data/frames.npz iterations=60 out=runs/pretrain

Two phases, both recorded in the run folder:

1. **Behaviour-cloning warm start** (optional, ``frames=``): the actor's mean is fitted to the
   scripted lane follower's clean actions on the frames of
   ``python -m crrl_mj.perception.collect``, seen through the frozen encoder. The data was
   collected with perturbations, so it also shows how to steer back from off-lane states. With
   ``bc_target=yield_action`` the throttle of those actions is capped for NPC cars and
   pedestrians in the lane ahead as well (the follower itself yields only to the other ego), so
   the clone learns to slow for what its latent shows; ``bc_target=safe_action``
   clones the privileged ``crrl_mj.perception.expert.SafeExpert`` (frames collected with
   ``collect expert=safe``: it brakes with negative throttle, yields to crossing traffic and
   pedestrians about to enter its path); ``auto`` (default) picks the first of safe_action,
   yield_action, expert_action the file has. ``bc_loss=l1`` fits the median action instead of
   the mean (safe_action's throttle is bimodal, cruise or brake: a mean fit half-brakes
   wherever the latent leaves it unsure, which slows the clone on free road too). This
   replaces the paper's long PPO-from-scratch run, which does not fit a 2-core CPU; PPO then
   trains on top of it with the paper's reward and hyperparameters.

   ``dagger_rounds=N`` (default 0: off) then runs DAgger (Ross et al. 2011) on the clone: each
   round drives ``dagger_episodes`` episodes with the current actor (deterministic mean, both
   egos, no terminations, in worlds ``dagger_world_base + i`` that neither the frames file nor
   ``bench_driver`` uses), labels every ``dagger_every``-th visited state of each ego with the
   scripted expert's action for that state (the same ``bc_target`` rule as the frames: the
   lane follower's action, throttle capped for obstacles ahead with ``yield_action``; with
   ``safe_action`` the privileged ``crrl_mj.perception.expert.SafeExpert``'s),
   aggregates the labels with everything so far and refits the actor for ``dagger_epochs``.
   A clone only ever saw the expert's (perturbed) states; its own small errors take it to
   states the expert never visited, where it errs more (compounding errors). DAgger
   labels exactly those states. Per-round rollout figures (collisions, off-road, distance)
   go into ``bc.json``.
2. **PPO** on the driving task without recovery: docs/environments.md reward and terminations, both egos
   learn with the shared policy (two samples per rendered world step), action std decaying
   linearly 0.2 -> 0.05, the critic warmed up for ``critic_warmup`` iterations with the actor
   held, checkpoints atomic and resumable (``resume=<run>/checkpoints/last.pt``).

Outputs in a fresh folder (never overwritten): ``config.json`` (this config, git revision and
the encoder's resolved inference path),
``bc.json``, ``checkpoints/``, ``tensorboard/``, ``history.json``, ``driver.pt`` (the final
actor + critic without optimizer state: what ``ship=true`` copies to
``crrl_mj/artifacts/driver.pt``). Run ``--help`` for every key.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from crrl_mj.cli import CliError, fresh_dir, parse_key_values, run_cli

PRETRAIN_TERMINATIONS = ("collision", "lane", "stall", "overspeed")
BC_TARGETS = ("auto", "yield_action", "expert_action", "safe_action")
BC_LOSSES = ("mse", "l1")


@dataclass
class PretrainConfig:
    out: str = field(default="runs/pretrain", metadata={"help": "run folder (a fresh one is made)"})
    encoder: str = field(default="", metadata={"help": "frozen encoder file (default: the shipped one)"})
    frames: str = field(default="", metadata={"help": "collect .npz for the behaviour-cloning warm start ('' = none)"})
    bc_epochs: int = field(default=40, metadata={"help": "behaviour-cloning epochs (0 = skip)"})
    bc_lr: float = field(default=1e-3, metadata={"help": "behaviour-cloning learning rate"})
    bc_target: str = field(default="auto", metadata={
        "help": "frames-file actions to clone: yield_action (the scripted follower's, also yielding to NPC "
                "cars and pedestrians ahead; collect files since issue 13) | expert_action (the follower's, "
                "which yields to the other ego only; what the driver before issue 13 cloned) | safe_action "
                "(crrl_mj.perception.expert.SafeExpert's: follows, yields to pedestrians and crossing "
                "traffic, brakes, steers around props; collect expert=safe files) | auto "
                "(safe_action, else yield_action, else expert_action, whichever the file has first)"})
    bc_loss: str = field(default="mse", metadata={
        "help": "behaviour-cloning loss (also for the DAgger refits): mse (fits the mean action) | l1 (fits "
                "the median: where the latent leaves it unsure whether the expert brakes, the mean is a "
                "half-brake that slows the clone everywhere, the median is the usual action)"})
    dagger_rounds: int = field(default=0, metadata={"help": "DAgger rounds after behaviour cloning (0 = none; needs frames=)"})
    dagger_episodes: int = field(default=12, metadata={"help": "learner episodes per DAgger round (cycling through scenarios=)"})
    dagger_steps: int = field(default=500, metadata={"help": "control steps per DAgger episode"})
    dagger_every: int = field(default=2, metadata={"help": "label every K-th visited state of each ego"})
    dagger_epochs: int = field(default=15, metadata={"help": "refit epochs on the aggregate after each round"})
    dagger_world_base: int = field(default=8000, metadata={"help": "DAgger episode i of all rounds runs in world dagger_world_base + i"})
    dagger_workers: int = field(default=2, metadata={"help": "processes for the DAgger rollouts"})
    iterations: int = field(default=60, metadata={"help": "PPO iterations (0 = behaviour cloning only)"})
    steps_per_iteration: int = field(default=500, metadata={"help": "steps per world per PPO iteration (= episode limit)"})
    scenarios: tuple[str, ...] = field(default=("straight", "roundabout"), metadata={"help": "one world per entry, comma-separated"})
    learners: tuple[str, ...] = field(default=("v1", "v2"), metadata={"help": "egos that learn (the others are scripted)"})
    std_start: float = field(default=0.2, metadata={"help": "action std at iteration 0"})
    std_end: float = field(default=0.05, metadata={"help": "action std at the last iteration"})
    lr: float = field(default=1e-4, metadata={"help": "PPO learning rate (paper: 1e-4)"})
    critic_warmup: int = field(default=5, metadata={"help": "first iterations that update the critic only"})
    mini_batches: int = field(default=4, metadata={"help": "PPO mini-batches per epoch"})
    npcs: int = field(default=30, metadata={"help": "NPC cars per world"})
    pedestrians: int = field(default=10, metadata={"help": "pedestrians per world"})
    seed: int = field(default=0, metadata={"help": "seed of everything (worlds, episodes, torch)"})
    resume: str = field(default="", metadata={"help": "checkpoint to resume from (e.g. <run>/checkpoints/last.pt)"})
    vectorization: str = field(default="async", metadata={"help": "async (one process per world) | sync"})
    ship: bool = field(default=False, metadata={"help": "copy the result to crrl_mj/artifacts/driver.pt"})

    def __post_init__(self) -> None:
        from crrl_mj.envs import ALL_SCENARIOS

        for s in self.scenarios:
            if s not in ALL_SCENARIOS:
                raise CliError(f"scenarios: {s!r} is not a scenario; valid: {', '.join(ALL_SCENARIOS)}")
        if not self.scenarios:
            raise CliError("scenarios must name at least one world")
        for v in self.learners:
            if v not in ("v1", "v2"):
                raise CliError(f"learners: {v!r} is not an ego; valid: v1, v2")
        for name in ("bc_epochs", "iterations", "critic_warmup", "npcs", "pedestrians", "dagger_rounds",
                     "dagger_epochs", "dagger_world_base"):
            if getattr(self, name) < 0:
                raise CliError(f"{name}={getattr(self, name)} must be >= 0")
        for name in ("steps_per_iteration", "mini_batches", "dagger_episodes", "dagger_steps", "dagger_every",
                     "dagger_workers"):
            if getattr(self, name) < 1:
                raise CliError(f"{name}={getattr(self, name)} must be >= 1")
        for name in ("std_start", "std_end", "lr", "bc_lr"):
            if not getattr(self, name) > 0:
                raise CliError(f"{name}={getattr(self, name)} must be > 0")
        if self.bc_target not in BC_TARGETS:
            raise CliError(f"bc_target={self.bc_target!r}; valid: {', '.join(BC_TARGETS)}")
        if self.bc_loss not in BC_LOSSES:
            raise CliError(f"bc_loss={self.bc_loss!r}; valid: {', '.join(BC_LOSSES)}")
        if self.vectorization not in ("async", "sync"):
            raise CliError(f"vectorization={self.vectorization!r}; valid: async, sync")
        if self.dagger_rounds and not (self.frames and self.bc_epochs > 0):
            raise CliError(f"dagger_rounds={self.dagger_rounds} needs the behaviour-cloning warm start "
                           "(frames=... and bc_epochs > 0)")
        if self.frames and not Path(self.frames).is_file():
            raise CliError(f"frames={self.frames!r}: no such file (make one with python -m crrl_mj.perception.collect)")
        if self.resume and not Path(self.resume).is_file():
            raise CliError(f"resume={self.resume!r}: no such checkpoint")
        if self.resume:
            # refuse a crafted, truncated or exported file before any run folder exists
            from crrl_mj.train.policy import load_checkpoint
            from crrl_mj.train.trainer import check_resumable

            try:
                check_resumable(load_checkpoint(self.resume), self.resume)
            except (OSError, ValueError) as exc:
                raise CliError(f"resume={self.resume!r}: {exc}") from None
        if self.encoder and not Path(self.encoder).is_file():
            raise CliError(f"encoder={self.encoder!r}: no such file")
        if self.encoder:  # opened now (digest, schema), not after the run folder exists
            from crrl_mj.perception import FrozenEncoder

            try:
                FrozenEncoder.load(self.encoder)
            except (OSError, ValueError, RuntimeError) as exc:
                raise CliError(f"encoder={self.encoder!r}: {exc}") from None
        if self.frames:
            check_frames_file(self.frames)


def check_frames_file(path: str | Path) -> None:
    """``CliError`` (one line naming ``path``) unless ``path`` is an ``.npz`` of arrays (no
    pickled objects) holding ``classes`` and ``nav`` of one length (a ``collect`` file)."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as data:
            files = set(getattr(data, "files", ()))
            if not {"classes", "nav"} <= files:
                raise CliError(f"frames={str(path)!r}: lacks {sorted({'classes', 'nav'} - files)} "
                               "(not a crrl_mj.perception.collect file)")
            if len(data["classes"]) != len(data["nav"]):
                raise CliError(f"frames={str(path)!r}: classes and nav differ in length (damaged?)")
    except CliError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CliError(f"frames={str(path)!r}: not a readable frames file (damaged, or not a .npz of "
                       f"crrl_mj.perception.collect): {first[:160]}") from None


# ---------------------------------------------------------------------- behaviour cloning
def load_bc_dataset(path: str | Path, encoder, target: str = "expert_action") -> dict[str, np.ndarray]:
    """Frames .npz (``collect`` format) -> policy observations and the ``target`` actions."""
    from crrl_mj.semantics import PALETTE

    with np.load(path, allow_pickle=False) as data:
        if target == "auto":
            target = next(t for t in ("safe_action", "yield_action", "expert_action") if t in data.files)
        missing = [k for k in ("classes", "nav", target) if k not in data.files]
        if missing:
            raise ValueError(f"{path}: lacks {missing} (not a crrl_mj.perception.collect file, or one "
                             "collected before issue 13 for yield_action, or without expert=safe for "
                             "safe_action?)")
        classes = data["classes"]
        nav = data["nav"].astype(np.float32)
        target_name = target
        target = data[target].astype(np.float32)
        episode = data["episode"] if "episode" in data.files else np.zeros(len(classes), int)
    obs = np.empty((len(classes), 100), np.float32)
    for start in range(0, len(classes), 512):
        chunk = PALETTE[classes[start:start + 512]]
        obs[start:start + len(chunk)] = encoder(chunk, nav[start:start + 512]).numpy()
    return {"obs": obs, "target": target, "episode": np.asarray(episode), "target_name": target_name}


def behaviour_clone(actor, critic, data: dict[str, np.ndarray], *, epochs: int, lr: float, seed: int,
                    batch_size: int = 256, loss: str = "mse") -> dict[str, Any]:
    """Fit the actor's mean to the expert actions; set both normalisers from the data.

    ``loss``: ``mse`` (the conditional mean) or ``l1`` (the conditional median, see
    ``PretrainConfig.bc_loss``). Held-out episodes (every 10th) measure the fit (MSE whatever
    the loss, plus the throttle's mean absolute error). Returns the loss history.
    """
    import torch

    if loss not in BC_LOSSES:  # before the normalisers below are overwritten
        raise ValueError(f"loss={loss!r}; valid: {', '.join(BC_LOSSES)}")
    x = torch.from_numpy(data["obs"])
    y = torch.from_numpy(data["target"])
    held = (data["episode"] % 10) == 9
    if held.all() or not held.any():
        held = np.arange(len(x)) % 10 == 9
    tr, va = torch.from_numpy(~held), torch.from_numpy(held)
    with torch.no_grad():
        mean, var = x[tr].mean(0, keepdim=True), x[tr].var(0, keepdim=True)
        for model in (actor, critic):
            norm = model.obs_normalizer
            norm._mean.copy_(mean)
            norm._var.copy_(var)
            norm._std.copy_(var.sqrt())
            norm.count.fill_(int(tr.sum()))
    params = list(actor.mlp.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    gen = torch.Generator().manual_seed(seed)
    xt, yt = x[tr], y[tr]
    fit_loss = torch.nn.functional.mse_loss if loss == "mse" else torch.nn.functional.l1_loss
    history = []
    for epoch in range(epochs):
        perm = torch.randperm(len(xt), generator=gen)
        total = 0.0
        for i in range(0, len(xt), batch_size):
            idx = perm[i:i + batch_size]
            pred = actor.mlp(actor.obs_normalizer(xt[idx]))
            value = fit_loss(pred, yt[idx])
            opt.zero_grad()
            value.backward()
            opt.step()
            total += float(value.detach()) * len(idx)
        with torch.no_grad():
            pv = actor.mlp(actor.obs_normalizer(x[va]))
            val = float(torch.nn.functional.mse_loss(pv, y[va]))
            steer_mae = float((pv[:, 0] - y[va][:, 0]).abs().mean())
            throttle_mae = float((pv[:, 1] - y[va][:, 1]).abs().mean())
        history.append({"epoch": epoch + 1, f"train_{loss}": total / len(xt), "val_mse": val,
                        "val_steer_mae": steer_mae, "val_throttle_mae": throttle_mae})
    return {"history": history, "n_train": int(tr.sum()), "n_val": int(va.sum())}


# ---------------------------------------------------------------------- DAgger
def expert_label(follower, raw_obs, traffic, k: int, target: str, safe=None) -> np.ndarray:
    """The scripted expert's (steer, throttle) for ego ``k``'s state in a raw env observation.

    ``target`` as ``bc_target``: ``expert_action`` is the lane follower's action (yielding to the
    other ego); ``yield_action`` also caps the throttle for NPC cars and pedestrians ahead, as
    ``crrl_mj.perception.collect`` labels its frames; ``safe_action`` is ``safe``'s (a
    ``crrl_mj.perception.expert.SafeExpert`` of the same env) action.
    """
    from crrl_mj.perception.collect import yield_action

    if target == "safe_action":
        return np.asarray(safe.act_one(raw_obs, k), np.float32)
    me, other = ("v1", "v2")[k], ("v1", "v2")[1 - k]
    expert = np.asarray(follower.act(raw_obs, raw_obs[f"{other}/position"]), np.float64)
    if target == "yield_action":
        expert = yield_action(expert, raw_obs[f"{me}/position"], float(raw_obs[f"{me}/yaw"]),
                              np.concatenate([traffic.xy[traffic.active], traffic.ped_xy]),
                              follow_distance_m=follower.follow_distance_m)
    return expert.astype(np.float32)


def dagger_rollouts(actor_state: dict, train_cfg: dict, encoder_path: str | None, jobs: list[tuple[str, int]], *,
                    steps: int, every: int, target: str, npcs: int, pedestrians: int) -> dict[str, Any]:
    """Drive ``jobs`` ((scenario, world seed) per episode) with the actor; label visited states.

    Returns ``obs`` (M, 100) (the policy's inputs), ``target`` (M, 2) expert labels, ``job``
    (M,) the index into ``jobs`` of each row, and per-episode ``episodes`` figures of the
    learner (collisions, off-road %, distance; pooled over both egos).
    """
    from crrl_mj.train.worker import preload_compiler_stack

    preload_compiler_stack()  # triton's import stack before the first render (CUDA builds of torch)
    import torch

    from crrl_mj.envs.drivers import LaneFollower
    from crrl_mj.train.gym_env import DrivingGymEnv
    from crrl_mj.train.policy import DrivingPolicy, ObservationEncoder, build_actor

    torch.set_num_threads(1)
    actor = build_actor(train_cfg)
    actor.load_state_dict(actor_state)
    policy = DrivingPolicy(actor, ObservationEncoder(encoder_path))
    obs_rows, labels, job_ids, episodes = [], [], [], []
    for j, (scenario, world) in enumerate(jobs):
        env = DrivingGymEnv(scenario, seed=world, max_steps=steps, terminate_on=(), reward="pretrain",
                            num_npcs=npcs, num_pedestrians=pedestrians)
        try:
            # the adapter's raw observation and task: the expert needs positions, lanes, obstacles
            base = env._base
            followers = [LaneFollower(base.task.world.lanes, v) for v in ("v1", "v2")]
            obs, _ = env.reset(seed=world)
            safe = None
            if target == "safe_action":
                from crrl_mj.perception.expert import SafeExpert

                safe = SafeExpert.for_env(base)
            info: dict[str, Any] = {}
            for t in range(steps):
                x = policy.observe(obs["segmentation"], obs["nav"])
                if t % every == 0:
                    raw = env._obs
                    for k in range(2):
                        obs_rows.append(x[k].numpy())
                        labels.append(expert_label(followers[k], raw, base.task.traffic, k, target, safe))
                        job_ids.append(j)
                act = np.clip(policy.act_obs(x).numpy(), -1.0, 1.0)
                obs, _, term, trunc, info = env.step(act)
                if term or trunc:
                    break
            ep = info.get("episode", env.episode_summary())
            episodes.append({"scenario": scenario, "world": world,
                             "collisions": float(np.mean([ep["collisions_v1"], ep["collisions_v2"]])),
                             "off_road_pct": float(np.mean([ep["off_road_pct_v1"], ep["off_road_pct_v2"]])),
                             "distance_m": float(np.mean([ep["distance_m_v1"], ep["distance_m_v2"]]))})
        finally:
            env.close()
    return {"obs": np.asarray(obs_rows, np.float32).reshape(-1, 100), "target": np.asarray(labels, np.float32).reshape(-1, 2),
            "job": np.asarray(job_ids, np.int64), "episodes": episodes}


def run_dagger(cfg: PretrainConfig, actor, critic, data: dict[str, np.ndarray], train_cfg: dict,
               encoder_path: str | None, *, progress: bool = True, on_round=None) -> list[dict[str, Any]]:
    """``cfg.dagger_rounds`` DAgger rounds on top of the clone in ``actor`` (see the module docstring).

    ``data`` (the behaviour-cloning set) grows by each round's labels (new episode ids, so
    the held-out rule of ``behaviour_clone`` keeps whole episodes out). Returns one dict per
    round: the learner's rollout figures before the refit and the refit's last epoch.
    ``on_round(r)`` (optional) is called with 0 before the first round and with ``r`` after
    round ``r``'s refit (to keep each round's actor).
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    rounds = []
    # DAgger episode i (of all rounds) gets id first_id + i
    first_id = int(np.max(data["episode"])) + 1 if len(data["episode"]) else 0
    if on_round is not None:
        on_round(0)
    for r in range(cfg.dagger_rounds):
        t0 = time.perf_counter()
        first = cfg.dagger_world_base + r * cfg.dagger_episodes
        jobs = [(cfg.scenarios[i % len(cfg.scenarios)], first + i) for i in range(cfg.dagger_episodes)]
        chunks = [jobs[w::cfg.dagger_workers] for w in range(cfg.dagger_workers)]
        state = {k: v.detach().clone() for k, v in actor.state_dict().items()}
        kwargs = {"steps": cfg.dagger_steps, "every": cfg.dagger_every, "target": data["target_name"],
                  "npcs": cfg.npcs, "pedestrians": cfg.pedestrians}
        if cfg.dagger_workers == 1:
            parts = [dagger_rollouts(state, train_cfg, encoder_path, jobs, **kwargs)]
            order = [jobs]
        else:
            from concurrent.futures.process import BrokenProcessPool

            with ProcessPoolExecutor(cfg.dagger_workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                futures = [pool.submit(dagger_rollouts, state, train_cfg, encoder_path, c, **kwargs)
                           for c in chunks if c]
                try:
                    parts = [f.result() for f in futures]
                except BrokenProcessPool:
                    from crrl_mj.train.worker import dead_workers

                    dead = dead_workers(list(getattr(pool, "_processes", {}).values()))
                    raise ChildProcessError(f"a DAgger worker process died in round {r + 1}"
                                       f"{f' ({dead})' if dead else ''}") from None
            order = [c for c in chunks if c]
        episodes = [e for p in parts for e in p["episodes"]]
        for part, chunk in zip(parts, order, strict=True):
            world = np.array([chunk[j][1] for j in part["job"]], np.int64)
            data["obs"] = np.concatenate([data["obs"], part["obs"]])
            data["target"] = np.concatenate([data["target"], part["target"]])
            data["episode"] = np.concatenate([data["episode"], first_id + world - cfg.dagger_world_base])
        t_roll = time.perf_counter() - t0
        fit = behaviour_clone(actor, critic, data, epochs=cfg.dagger_epochs, lr=cfg.bc_lr, seed=cfg.seed + 1 + r,
                              loss=cfg.bc_loss)
        row = {"round": r + 1, "episodes": len(episodes), "labels": int(sum(len(p["obs"]) for p in parts)),
               "aggregate": int(len(data["obs"])),
               "collisions_per_ego_episode": float(np.mean([e["collisions"] for e in episodes])),
               "off_road_pct": float(np.mean([e["off_road_pct"] for e in episodes])),
               "distance_m": float(np.mean([e["distance_m"] for e in episodes])),
               "rollout_seconds": round(t_roll, 1), "refit_seconds": round(time.perf_counter() - t0 - t_roll, 1),
               "refit": fit["history"][-1], "per_episode": episodes}
        rounds.append(row)
        if on_round is not None:
            on_round(r + 1)
        if progress:
            print(f"DAgger round {r + 1}/{cfg.dagger_rounds}: learner {row['collisions_per_ego_episode']:.2f} "
                  f"collisions / ego episode, off-road {row['off_road_pct']:.1f} %, {row['distance_m']:.0f} m; "
                  f"+{row['labels']} labels ({row['aggregate']} in all), refit val mse {fit['history'][-1]['val_mse']:.4f} "
                  f"({row['rollout_seconds']:.0f} + {row['refit_seconds']:.0f} s)", flush=True)
    return rounds


# ---------------------------------------------------------------------- export
def export_driver(checkpoint: str | Path, path: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """Copy a checkpoint without optimizer / RNG state (small, for shipping)."""
    from crrl_mj.train.policy import load_checkpoint
    from crrl_mj.train.trainer import atomic_torch_save

    payload = load_checkpoint(checkpoint)
    payload.pop("optimizer_state_dict", None)
    meta = dict(payload["crrl_mj"])
    meta.pop("rng", None)
    meta["exported_from"] = str(checkpoint)
    meta["metadata"] = {**meta.get("metadata", {}), **(extra or {})}
    payload["crrl_mj"] = meta
    return atomic_torch_save(payload, Path(path))


# ---------------------------------------------------------------------- main
def run_pretraining(cfg: PretrainConfig, out: Path, *, progress: bool = True) -> dict[str, Any]:
    """Both phases into the (existing, fresh) folder ``out``; returns a summary dict."""
    import torch
    from tqdm import tqdm

    from crrl_mj.telemetry.writer import git_revision
    from crrl_mj.train.artifacts import ARTIFACTS_DIR, DRIVER_FILE
    from crrl_mj.train.policy import ObservationEncoder
    from crrl_mj.train.signals import graceful_stop
    from crrl_mj.train.trainer import StdSchedule, Trainer, default_train_cfg
    from crrl_mj.train.vecenv import DrivingVecEnv

    torch.set_num_threads(2)
    t_start = time.perf_counter()
    encoder = ObservationEncoder(cfg.encoder or None)
    # the encoder's inference path as resolved on this CPU (CRRL_ENCODER_PRECISION, else auto)
    config = {"pretrain": asdict(cfg), "git_rev": git_revision(), "encoder_options": encoder.options}
    (out / "config.json").write_text(json.dumps(config, indent=2, default=list))
    train_cfg = default_train_cfg(stage="pretrain", num_steps_per_env=cfg.steps_per_iteration,
                                  num_mini_batches=cfg.mini_batches, learning_rate=cfg.lr, init_std=cfg.std_start)
    env = DrivingVecEnv(list(cfg.scenarios), learners=tuple(cfg.learners), encoder=encoder, seed=cfg.seed,
                        max_steps=cfg.steps_per_iteration, rollout_steps=cfg.steps_per_iteration,
                        env_kwargs={"num_npcs": cfg.npcs, "num_pedestrians": cfg.pedestrians,
                                    "terminate_on": PRETRAIN_TERMINATIONS, "reward": "pretrain"},
                        vectorization=cfg.vectorization)
    summary: dict[str, Any] = {"run_dir": str(out)}
    try:
        trainer = Trainer(env, train_cfg, out, seed=cfg.seed,
                          std_schedule=StdSchedule(cfg.std_start, cfg.std_end, max(cfg.iterations - 1, 1)),
                          critic_warmup=cfg.critic_warmup, metadata={"stage": "pretrain", "config": asdict(cfg)})
        if cfg.resume:
            trainer.load(cfg.resume)
            print(f"resumed from {cfg.resume} at iteration {trainer.iteration}")
        elif cfg.frames and cfg.bc_epochs > 0:
            t0 = time.perf_counter()
            data = load_bc_dataset(cfg.frames, encoder, cfg.bc_target)
            bc = behaviour_clone(trainer.actor, trainer.alg.critic, data, epochs=cfg.bc_epochs, lr=cfg.bc_lr,
                                 seed=cfg.seed, loss=cfg.bc_loss)
            bc["seconds"] = time.perf_counter() - t0
            bc["frames"] = cfg.frames
            bc["target"] = data["target_name"]
            if cfg.dagger_rounds:
                def keep_round(r: int) -> None:  # dagger/driver_round{r}.pt: 0 = the clone
                    ckpt = trainer.save_checkpoint(out / "dagger" / f"round{r}.pt")
                    export_driver(ckpt, out / "dagger" / f"driver_round{r}.pt",
                                  {"command": "python -m crrl_mj.train.pretrain", "dagger_round": r})
                    ckpt.unlink()

                bc["dagger"] = run_dagger(cfg, trainer.actor, trainer.alg.critic, data, train_cfg,
                                          str(encoder.path) if encoder.path else None, progress=progress,
                                          on_round=keep_round)
                bc["seconds_with_dagger"] = time.perf_counter() - t0
            (out / "bc.json").write_text(json.dumps(bc, indent=2))
            last = bc["history"][-1]
            print(f"behaviour cloning: {bc['n_train']} frames, val mse {last['val_mse']:.4f}, "
                  f"steer mae {last['val_steer_mae']:.3f} ({bc['seconds']:.0f} s)")
            summary["bc"] = last
        remaining = max(cfg.iterations - trainer.iteration, 0)
        bar = tqdm(total=cfg.iterations, initial=trainer.iteration, desc="pretrain PPO", unit="it",
                   disable=not progress)

        def show(stats: dict[str, float]) -> None:
            bar.update(1)
            bar.set_postfix(refresh=False, r_step=f"{stats['mean_step_reward']:.3f}",
                            ep_len=f"{stats.get('episode/length', float('nan')):.0f}",
                            std=f"{stats['action_std']:.3f}", sps=f"{stats['env_steps_per_s']:.0f}")

        with graceful_stop(trainer.request_stop) as stop:
            trainer.learn(remaining, callback=show)
        bar.close()
        if not (out / "checkpoints" / "last.pt").is_file():
            trainer.save_checkpoint()
        trainer.write_json("history.json", trainer.history)
        trainer.write_json("episodes.json", trainer.episodes)
        trainer.close()
        minutes = (time.perf_counter() - t_start) / 60
        summary.update(iterations=trainer.iteration, minutes=minutes, exit_code=stop.exit_code,
                       driver=None, checkpoint=str(out / "checkpoints" / "last.pt"))
        if stop.exit_code == 0:  # a stopped run is resumed, never exported as "the" driver
            driver = export_driver(out / "checkpoints" / "last.pt", out / DRIVER_FILE,
                                   {"command": "python -m crrl_mj.train.pretrain", "wall_minutes": round(minutes, 1),
                                    "iterations": trainer.iteration})
            summary["driver"] = str(driver)
            if cfg.ship:
                ARTIFACTS_DIR.mkdir(parents=True, exist_ok=True)
                tmp = ARTIFACTS_DIR / f".{DRIVER_FILE}.tmp"
                shutil.copyfile(driver, tmp)
                os.replace(tmp, ARTIFACTS_DIR / DRIVER_FILE)
                summary["shipped"] = str(ARTIFACTS_DIR / DRIVER_FILE)
    finally:
        env.close()
    return summary


def main(argv: list[str]) -> int:
    cfg = parse_key_values(argv, PretrainConfig, prog="python -m crrl_mj.train.pretrain", doc=__doc__)
    out = fresh_dir(cfg.out)
    try:
        summary = run_pretraining(cfg, out)
    except ChildProcessError as exc:  # a world or DAgger worker died: one line saying how
        raise CliError(f"{exc}; the run folder {out} keeps what was written") from None
    if summary["driver"]:
        print(f"pretrained driver: {summary['driver']} ({summary['iterations']} iterations, "
              f"{summary['minutes']:.1f} min); run folder: {out}")
    else:
        print(f"stopped at iteration {summary['iterations']}; resume with: python -m crrl_mj.train.pretrain "
              f"resume={summary['checkpoint']} out=... (same options)")
    return int(summary.get("exit_code", 0))


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
