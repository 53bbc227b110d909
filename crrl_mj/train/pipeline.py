"""The main job's stages: artefacts -> collect logs -> fit causal model -> causal training.

Called by ``python -m crrl_mj.train`` (Hydra front end in ``__main__.py``) with a validated
:class:`~crrl_mj.train.config.TrainConfig`. Every stage writes into the run folder:

| stage | output | skipped / resumed when |
|---|---|---|
| ``artifacts`` | uses the shipped ``crrl_mj/artifacts/{encoder,driver}.pt`` (or ``encoder=``/``pretrained=``); regenerates them into ``artifacts/`` when missing or ``regenerate=true`` | the files exist |
| ``collect`` | ``logs/world_*.mcap``: both egos drive the pretrained policy (V2 with exploration noise and heuristic recovery); ``logs/interventions.csv``: forced rollouts from restored recovery states (``collect_interventions``) | ``logs/COMPLETE`` / the CSV exists |
| ``fit`` | ``causal_model.npz`` (+ ``causal_model.json`` summary) | the file exists |
| ``train`` | ``checkpoints/`` (atomic, ``last.pt``), ``train_logs/session_*/world_*.mcap`` (with recovery events), ``train_logs/metrics_session_*.mcap`` (``/train/metrics``), ``tensorboard/``, ``episodes.json``, ``training_curve.png``, ``summary.md`` | resumes from ``checkpoints/last.pt`` |

``resume=<run folder>`` continues a run in place; otherwise a fresh folder is made (an existing
one is never overwritten).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from crrl_mj.train.config import TrainConfig, reward_config

STAGES = ("artifacts", "collect", "fit", "train")


class Pipeline:
    def __init__(self, cfg: TrainConfig, run_dir: Path, *, progress: bool = True) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.progress = progress
        self.times: dict[str, float] = {}
        self.encoder_path: Path | None = None
        self.driver_path: Path | None = None
        self.model_path = self.run_dir / "causal_model.npz"
        self.exit_code = 0
        self.summary: dict[str, Any] = {}

    # ------------------------------------------------------------------ driver
    def run(self) -> int:
        from crrl_mj.telemetry.writer import git_revision
        from crrl_mj.train.config import apply_runtime

        apply_runtime(self.cfg)

        cfg_path = self.run_dir / "config.json"
        record = {"config": asdict(self.cfg), "git_rev": git_revision(), "argv": sys.argv[1:]}
        if cfg_path.exists():  # resume: keep the original, record this invocation next to it
            k = 1
            while (self.run_dir / f"config.resume_{k}.json").exists():
                k += 1
            cfg_path = self.run_dir / f"config.resume_{k}.json"
        cfg_path.write_text(json.dumps(record, indent=2, default=list))
        for stage in STAGES:
            if stage not in self.cfg.stages:
                continue
            t0 = time.perf_counter()
            getattr(self, f"stage_{stage}")()
            self.times[stage] = time.perf_counter() - t0
            if self.exit_code:
                break
        self.write_summary()
        return self.exit_code

    def _log(self, msg: str) -> None:
        print(f"[crrl_mj.train] {msg}", flush=True)

    # ------------------------------------------------------------------ stage 1
    def stage_artifacts(self) -> None:
        from crrl_mj.train import artifacts

        cfg = self.cfg
        art = self.run_dir / "artifacts"
        enc = Path(cfg.encoder) if cfg.encoder else artifacts.shipped_encoder_path(check=False)
        if cfg.regenerate or not enc.is_file():
            enc = art / "vae" / "encoder.pt"
            if not enc.is_file():
                self._log(f"no encoder at hand: regenerating it into {art} (collect frames + train the VAE)")
                frames = art / "frames.npz"
                if not frames.is_file():
                    self._run([sys.executable, "-m", "crrl_mj.perception.collect", f"out={frames}",
                               f"episodes={cfg.regen_episodes}", f"seed={cfg.seed}"])
                self._run([sys.executable, "-m", "crrl_mj.perception.train_vae", f"frames={frames}",
                           f"out={art / 'vae'}", f"epochs={cfg.regen_vae_epochs}", f"seed={cfg.seed}"])
                enc = art / "vae" / "encoder.pt"
        drv = Path(cfg.pretrained) if cfg.pretrained else artifacts.shipped_driver_path(check=False)
        if cfg.regenerate or not drv.is_file():
            drv = art / "pretrain" / artifacts.DRIVER_FILE
            if not drv.is_file():
                self._log("no pretrained driver at hand: regenerating it (behaviour cloning + PPO pretraining)")
                from crrl_mj.train.pretrain import PretrainConfig, run_pretraining

                frames = art / "frames.npz"
                last = art / "pretrain" / "checkpoints" / "last.pt"
                pre = PretrainConfig(out=str(art / "pretrain"), encoder=str(enc),
                                     frames=str(frames) if frames.is_file() else "",
                                     iterations=cfg.regen_ppo_iterations, seed=cfg.seed,
                                     npcs=cfg.npcs, pedestrians=cfg.pedestrians,
                                     resume=str(last) if last.is_file() else "")
                (art / "pretrain").mkdir(parents=True, exist_ok=True)
                summary = run_pretraining(pre, art / "pretrain", progress=self.progress)
                if summary.get("exit_code"):
                    self.exit_code = summary["exit_code"]
        self.encoder_path, self.driver_path = enc, drv
        self._log(f"encoder: {enc}")
        self._log(f"pretrained driver: {drv}")

    def _ensure_artifacts(self) -> None:
        if self.encoder_path is None or self.driver_path is None:
            from crrl_mj.train import artifacts

            self.encoder_path = Path(self.cfg.encoder) if self.cfg.encoder else artifacts.shipped_encoder_path()
            self.driver_path = Path(self.cfg.pretrained) if self.cfg.pretrained else artifacts.shipped_driver_path()

    def _run(self, cmd: list[str]) -> None:
        self._log("$ " + " ".join(cmd[1:]))
        rc = subprocess.call(cmd)
        if rc:
            raise RuntimeError(f"command failed with exit code {rc}: {' '.join(cmd)}")

    # ------------------------------------------------------------------ stage 2
    def stage_collect(self) -> None:
        """Driving logs (``logs/COMPLETE`` once done), then the interventional collection."""
        logs = self.run_dir / "logs"
        if (logs / "COMPLETE").exists():
            self._log(f"collect: {logs} already complete, skipped")
        else:
            self._collect_logs(logs)
        self._collect_interventions(logs)

    def _collect_interventions(self, logs: Path) -> None:
        """Forced rollouts from restored recovery states of the run's scenario
        (``crrl_mj.envs.intervention``, ``mode=collect``): ``collect_interventions`` states,
        8 random draws from the whole recovery pool each, 5 rollouts a draw, the scripted
        drivers with default traffic, no cameras. Written to ``logs/interventions.csv``
        (atomically: an interrupted collection is redone on resume)."""
        from crrl_mj.envs.intervention import InterventionConfig, run

        cfg = self.cfg
        out = logs / "interventions.csv"
        if cfg.collect_interventions == 0 or out.exists():
            return
        tmp = logs / "interventions.partial.csv"
        tmp.unlink(missing_ok=True)
        t0 = time.monotonic()
        table = run(InterventionConfig(mode="collect", tasks=cfg.task.name, states=cfg.collect_interventions,
                                       draws=8, rollouts=5, seed=cfg.seed, out=str(tmp)),
                    progress=lambda *_: None)
        table.to_csv(tmp, index=False)
        tmp.replace(out)
        self._log(f"collect: {len(table)} forced candidates ({int(table['rollouts'].sum()) if len(table) else 0} "
                  f"rollouts) at {table['state_id'].nunique() if len(table) else 0} restored states -> {out} "
                  f"({time.monotonic() - t0:.0f} s)")

    def _collect_logs(self, logs: Path) -> None:
        import torch
        from tqdm import tqdm

        from crrl_mj.train.policy import DrivingPolicy, ObservationEncoder
        from crrl_mj.train.vecenv import DrivingVecEnv

        cfg = self.cfg
        self._ensure_artifacts()
        log_dir = _fresh_log_folder(logs)
        encoder = ObservationEncoder(self.encoder_path)
        policy = DrivingPolicy.load(self.driver_path, encoder)
        worlds = min(cfg.worlds, cfg.collect_episodes)
        env = DrivingVecEnv([cfg.task.name] * worlds, learners=("v2",), encoder=encoder, other_policy=policy,
                            seed=cfg.seed + 10_000, max_steps=cfg.max_steps, rollout_steps=cfg.max_steps,
                            env_kwargs=self._env_kwargs(recovery=("heuristic", "heuristic"), risk=False),
                            telemetry_dir=log_dir, vectorization=cfg.vectorization,
                            worlds_per_process=math.gcd(worlds, cfg.worlds_per_process))
        rounds = math.ceil(cfg.collect_episodes / worlds)
        gen = torch.Generator().manual_seed(cfg.seed)
        try:
            obs = env.get_observations()["policy"]
            bar = tqdm(total=rounds * cfg.max_steps, desc="collect logs", unit="step", disable=not self.progress)
            for _ in range(rounds * cfg.max_steps):
                a = policy.act_obs(obs)
                a = a + cfg.collect_noise * torch.randn(a.shape, generator=gen)
                td, _, _, _ = env.step(a)
                obs = td["policy"]
                bar.update(1)
            bar.close()
        finally:
            env.close()
        (logs / "COMPLETE").write_text(json.dumps({"episodes": rounds * worlds, "files": [str(p) for p in env.telemetry_paths]}))
        self._log(f"collect: {rounds * worlds} episodes -> {log_dir}")

    # ------------------------------------------------------------------ stage 3
    def stage_fit(self) -> None:
        from crrl_mj.causal import model, preprocess

        cfg = self.cfg
        if self.model_path.exists():
            self._log(f"fit: {self.model_path} exists, skipped")
            return
        complete = self.run_dir / "logs" / "COMPLETE"
        if complete.is_file():  # only the log folder that finished (not an interrupted one)
            files = [Path(p) for p in json.loads(complete.read_text())["files"]]
            files = [p if p.is_absolute() else Path.cwd() / p for p in files]
        else:
            files = sorted((self.run_dir / "logs").rglob("*.mcap"))
        if not files:
            raise RuntimeError(f"fit: no logs under {self.run_dir / 'logs'}; run the collect stage first")
        long = preprocess.load_logs(files)
        table = preprocess.table_from_telemetry(long)
        inter_path = self.run_dir / "logs" / "interventions.csv"
        interventions = None
        if cfg.collect_interventions and inter_path.is_file():
            import pandas as pd

            interventions = pd.read_csv(inter_path)
        fitted = model.fit_risk_model(table, refine=cfg.fit_refine, time_budget_s=cfg.fit_time_budget_s,
                                      prior=cfg.causal_prior, vehicle="v2", interventions=interventions)
        fitted.metadata["logs"] = [str(p) for p in files]
        if interventions is not None:
            fitted.metadata["interventions"] = [str(inter_path)]
        fitted.save(self.model_path)
        md = fitted.metadata
        (self.run_dir / "causal_model.json").write_text(json.dumps(
            {k: md[k] for k in md if isinstance(md[k], (int, float, str, bool, list))}, indent=2, default=str))
        self._log(f"fit: {md['rows']} rows, {fitted.network.number_of_edges()} edges -> {self.model_path}")

    # ------------------------------------------------------------------ stage 4
    def _env_kwargs(self, *, recovery: tuple[str, str], risk: bool) -> dict[str, Any]:
        cfg = self.cfg
        kw: dict[str, Any] = {"num_npcs": cfg.npcs, "num_pedestrians": cfg.pedestrians, "vehicle": cfg.vehicle,
                              "terminate_on": (),
                              "reward": "causal", "recovery": recovery, "log_images": cfg.log_images}
        if risk:
            kw["risk_model"] = str(self.model_path)
        kw["reward_config"] = reward_config(cfg)
        if cfg.risk_scoring != "whole_pool":
            from crrl_mj.train.recovery import RecoveryConfig

            kw["recovery_config"] = RecoveryConfig(risk_scoring=cfg.risk_scoring)
        return kw

    def stage_train(self) -> None:
        from tqdm import tqdm

        from crrl_mj.train.plots import plot_training_curve
        from crrl_mj.train.policy import DrivingPolicy, ObservationEncoder, set_action_std
        from crrl_mj.train.signals import graceful_stop
        from crrl_mj.train.trainer import Trainer, default_train_cfg
        from crrl_mj.train.vecenv import DrivingVecEnv

        cfg = self.cfg
        self._ensure_artifacts()
        if not self.model_path.exists():
            raise RuntimeError(f"train: no causal model at {self.model_path}; run the fit stage first")
        encoder = ObservationEncoder(self.encoder_path)
        v1 = DrivingPolicy.load(self.driver_path, encoder)
        iterations = math.ceil(cfg.episodes / cfg.worlds)
        train_cfg = default_train_cfg(stage="causal", num_steps_per_env=cfg.max_steps, num_mini_batches=cfg.mini_batches,
                                      learning_rate=cfg.lr, init_std=cfg.action_std, lam=cfg.gae_lambda,
                                      clipped_value_loss=cfg.value_clip)
        log_dir = _fresh_log_folder(self.run_dir / "train_logs")
        env = DrivingVecEnv([cfg.task.name] * cfg.worlds, learners=("v2",), encoder=encoder, other_policy=v1,
                            seed=cfg.seed, max_steps=cfg.max_steps, rollout_steps=cfg.max_steps,
                            env_kwargs=self._env_kwargs(recovery=("none", cfg.selector), risk=True),
                            telemetry_dir=log_dir, vectorization=cfg.vectorization,
                            worlds_per_process=cfg.worlds_per_process)
        try:
            trainer = Trainer(env, train_cfg, self.run_dir, seed=cfg.seed, reward_scale=cfg.reward_scale,
                              metrics_log=log_dir.parent / f"metrics_{log_dir.name}.mcap",
                              metadata={"stage": "causal", "task": cfg.task.name, "config": asdict(cfg),
                                        "pretrained": str(self.driver_path), "causal_model": str(self.model_path)})
            last = self.run_dir / "checkpoints" / "last.pt"
            if last.is_file():
                trainer.load(last)  # also restores the episode summaries
                self._log(f"train: resumed at iteration {trainer.iteration} from {last}")
            else:
                trainer.load(self.driver_path, resume=False)  # V2 starts from V1's weights
            set_action_std(trainer.actor, cfg.action_std)  # fixed in causal training
            bar = tqdm(total=iterations, initial=min(trainer.iteration, iterations), desc=f"causal training ({cfg.task.name})",
                       unit="it", disable=not self.progress)

            def show(stats: dict[str, float]) -> None:
                bar.update(1)
                eps = trainer.episodes[-50:]
                r1 = np.mean([e["reward_v1"] for e in eps]) if eps else float("nan")
                r2 = np.mean([e["reward_v2"] for e in eps]) if eps else float("nan")
                rec = np.mean([e.get("recoveries_v2", 0.0) for e in eps]) if eps else float("nan")
                bar.set_postfix(refresh=False, R_v1=f"{r1:.0f}", R_v2=f"{r2:.0f}", rec_ep=f"{rec:.1f}",
                                rec_share=f"{stats['recovery_action_share']:.2f}", sps=f"{stats['env_steps_per_s']:.0f}")
                trainer.write_json("episodes.json", trainer.episodes)
                if cfg.tb_video_every and trainer.iteration % cfg.tb_video_every == 0:
                    self._tensorboard_clip(trainer, last)

            with graceful_stop(trainer.request_stop) as stop:
                trainer.learn(max(iterations - trainer.iteration, 0), callback=show)
            bar.close()
            if not last.is_file():
                trainer.save_checkpoint()
            trainer.write_json("episodes.json", trainer.episodes)
            trainer.write_json("history.json", trainer.history)
            trainer.close()
            self.exit_code = stop.exit_code
            if stop.exit_code:
                self._log(f"train: stopped by signal at iteration {trainer.iteration}; resume with "
                          f"python -m crrl_mj.train resume={self.run_dir} (the run's own config is reused)")
        finally:
            env.close()
        if trainer.episodes:
            plot_training_curve(trainer.episodes, self.run_dir / "training_curve.png", title=f"CRRL causal training: {cfg.task.name}")
        self.summary["train"] = _train_summary(trainer.episodes, trainer.history)
        self.summary["recovery"] = self._recovery_diagnostics()
        self.summary["train"]["iterations"] = trainer.iteration
        self.summary["train"]["checkpoint"] = str(last)
        self.summary["train"]["telemetry"] = str(log_dir)

    def _tensorboard_clip(self, trainer: Any, checkpoint: Path) -> None:
        """A 5 s clip of V2 driving ``checkpoint`` (written just before) to TensorBoard
        (:mod:`crrl_mj.train.video`). Never fatal: a clip is a view, not a result."""
        if trainer.writer is None or not checkpoint.is_file():
            return
        from crrl_mj.train.video import add_tensorboard_clip, policy_clip

        cfg = self.cfg
        try:
            frames = policy_clip(checkpoint, cfg.task.name, seed=cfg.seed, steps=100, recovery=cfg.selector,
                                 risk_model=str(self.model_path) if cfg.selector == "causal" else None,
                                 num_npcs=cfg.npcs, num_pedestrians=cfg.pedestrians)
            add_tensorboard_clip(trainer.writer, "policy/v2_chase_camera", frames, trainer.iteration)
        except Exception as exc:  # noqa: BLE001 - the run goes on without its clip
            self._log(f"tensorboard clip at iteration {trainer.iteration} skipped: {exc}")

    def _recovery_diagnostics(self) -> dict[str, Any] | None:
        """Recovery diagnostics of every training log folder's MCAP logs (V2, the learner):
        ``recovery_diagnostics.json`` + ``.png``. A log that cannot be read is reported, not
        fatal: the run's checkpoint and summary matter more."""
        from crrl_mj.eval.metrics import recovery_diagnostics
        from crrl_mj.train.plots import plot_recovery_diagnostics

        files = sorted((self.run_dir / "train_logs").glob("session_*/*.mcap"))
        if not files:
            return None
        try:
            diag = recovery_diagnostics(files)
        except Exception as exc:  # noqa: BLE001 - a damaged log must not cost the summary
            self._log(f"recovery diagnostics: could not read the training logs ({exc})")
            return None
        (self.run_dir / "recovery_diagnostics.json").write_text(json.dumps(diag, indent=1, default=float))
        plot_recovery_diagnostics(diag, self.run_dir / "recovery_diagnostics.png",
                                  title=f"Recovery diagnostics: causal training, {self.cfg.task.name}")
        return diag

    # ------------------------------------------------------------------ summary
    def write_summary(self) -> None:
        rows = [("stage", "seconds")] + [(k, f"{v:.1f}") for k, v in self.times.items()]
        lines = ["# crrl_mj.train summary", "", f"run folder: `{self.run_dir}`", "",
                 "| stage | wall time (s) |", "|---|---|"] + [f"| {a} | {b} |" for a, b in rows[1:]]
        tr = self.summary.get("train")
        if tr:
            lines += ["", "| metric | V1 (frozen pretrained) | V2 (causal training) |", "|---|---|---|"]
            for name, key in (("episode reward, first 50 (mean)", "reward_first"),
                              ("episode reward, last 50 (mean)", "reward_last"),
                              ("distance per episode, last 50 (m)", "distance_last"),
                              ("collisions (events: contact onsets) per episode, last 50", "collisions_last"),
                              ("contact steps per episode, last 50", "contact_steps_last"),
                              ("longest continuous contact, whole run (steps)", "longest_contact_max"),
                              ("respawns per episode, last 50", "respawns_last")):
                lines.append(f"| {name} | {tr[key + '_v1']:.2f} | {tr[key + '_v2']:.2f} |")
            lines += [f"| recoveries per episode, last 50 | - | {tr['recoveries_last']:.2f} |",
                      f"| recovery success rate, last 50 | - | {tr['success_last']:.2f} |",
                      f"| recovery timeouts per episode, last 50 | - | {tr['timeouts_last']:.2f} |",
                      f"| reverse recovery steps per episode, last 50 | - | {tr['reverse_last']:.2f} |",
                      f"| value explained variance, mean of the last 20 iterations | - | {tr['value_ev_last20']:.3f} |",
                      "", f"episodes: {tr['episodes']}, iterations: {tr['iterations']}",
                      f"checkpoint: `{tr['checkpoint']}`", f"MCAP logs: `{tr['telemetry']}`"]
            if (self.run_dir / "training_curve.png").is_file():
                lines.append(f"training curve: `{self.run_dir / 'training_curve.png'}`")
        rec = self.summary.get("recovery")
        if rec:
            from crrl_mj.eval.metrics import recovery_table

            lines += ["", "## Recovery diagnostics (all training episodes, both egos' logs)", "",
                      recovery_table(rec), "",
                      f"plot: `{self.run_dir / 'recovery_diagnostics.png'}`, "
                      f"data: `{self.run_dir / 'recovery_diagnostics.json'}`"]
        text = "\n".join(lines) + "\n"
        (self.run_dir / "summary.md").write_text(text)
        self._write_summary_json()
        print("\n" + text)

    def _write_summary_json(self) -> None:
        """``summary.json``: this invocation's stage times, their totals over every invocation of
        the run (a resumed run adds to the earlier ones'), the training and recovery figures.
        Written atomically; read by ``crrl_mj.eval.paper_report``."""
        path = self.run_dir / "summary.json"
        total: dict[str, float] = {}
        if path.is_file():
            try:
                total = {k: float(v) for k, v in json.loads(path.read_text()).get("stage_seconds_total", {}).items()}
            except (ValueError, AttributeError, TypeError):
                total = {}
        for stage, seconds in self.times.items():
            total[stage] = total.get(stage, 0.0) + seconds
        train = {k: v for k, v in (self.summary.get("train") or {}).items() if isinstance(v, (int, float, str))}
        rec = {k: v for k, v in (self.summary.get("recovery") or {}).items() if isinstance(v, (int, float))}
        record = {"stage_seconds": self.times, "stage_seconds_total": total, "train": train, "recovery": rec}
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(record, indent=1, default=float, allow_nan=True))
        tmp.replace(path)


def _fresh_log_folder(root: Path) -> Path:
    """A new ``<root>/session_<k>``: one log folder per invocation of the run (``session_*`` is
    the on-disk layout that readers glob)."""
    root.mkdir(parents=True, exist_ok=True)
    k = 0
    while (root / f"session_{k}").exists():
        k += 1
    path = root / f"session_{k}"
    path.mkdir()
    return path


def _train_summary(episodes: list[dict[str, Any]], history: list[dict[str, float]]) -> dict[str, Any]:
    def mean(items, key):
        vals = [e.get(key, 0.0) for e in items]
        return float(np.mean(vals)) if vals else float("nan")

    first, last = episodes[:50], episodes[-50:]
    out: dict[str, Any] = {"episodes": len(episodes)}
    for v in ("v1", "v2"):
        out[f"reward_first_{v}"] = mean(first, f"reward_{v}")
        out[f"reward_last_{v}"] = mean(last, f"reward_{v}")
        out[f"distance_last_{v}"] = mean(last, f"distance_m_{v}")
        out[f"collisions_last_{v}"] = mean(last, f"collisions_{v}")
        out[f"contact_steps_last_{v}"] = mean(last, f"contact_steps_{v}")
        out[f"respawns_last_{v}"] = mean(last, f"respawns_{v}")
        out[f"longest_contact_max_{v}"] = max((e.get(f"longest_contact_{v}", 0.0) for e in episodes), default=float("nan"))
    out["recoveries_last"] = mean(last, "recoveries_v2")
    out["success_last"] = mean(last, "recovery_success_rate_v2")
    out["timeouts_last"] = mean(last, "recovery_timeouts_v2")
    out["reverse_last"] = mean(last, "recovery_reverse_steps_v2")
    ev = [h["value_explained_variance"] for h in history[-20:] if "value_explained_variance" in h]
    ev = [x for x in ev if np.isfinite(x)]
    out["value_ev_last20"] = float(np.mean(ev)) if ev else float("nan")
    return out
