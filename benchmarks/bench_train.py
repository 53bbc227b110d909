"""End-to-end training throughput and peak memory (issue 4 / issue 6 benchmarks).

Run: ``python benchmarks/bench_train.py [--worlds 2] [--iterations 3] [--steps 100] [--model M.pkl]``

Measures the causal-training loop as ``python -m crrl_mj.train`` runs it: ``--worlds`` worker
processes rendering both segmentation cameras, the frozen encoder on every ego's frame, V1 on
the frozen pretrained policy, V2 learning with the recovery arbiter (risk-ranked with
``--model``, heuristic cycling without), the causal reward, MCAP telemetry, and PPO updates
(7 epochs). Prints env steps/s (world steps per wall second, updates included), the same for
the pretraining configuration (both egos learn, no recovery), the overhead of the arbiter +
causal reward per step, and the peak resident memory of the main process plus workers, then
extrapolates the default (60 episodes) and paper (2,000 episodes) presets.
Uses the shipped encoder/driver when present, else random weights (same cost).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def vm_hwm_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def build(args, tmp: Path, *, pretrain: bool):
    import torch

    from crrl_mj.perception import Encoder, FrozenEncoder, VAEConfig
    from crrl_mj.train import artifacts
    from crrl_mj.train.policy import DrivingPolicy, ObservationEncoder
    from crrl_mj.train.trainer import Trainer, default_train_cfg
    from crrl_mj.train.vecenv import DrivingVecEnv

    enc_path = artifacts.shipped_encoder_path(check=False)
    encoder = ObservationEncoder(enc_path if enc_path.is_file() else FrozenEncoder(Encoder(VAEConfig())))
    drv = artifacts.shipped_driver_path(check=False)
    env_kwargs = {"terminate_on": (), "reward": "causal",
                  "recovery": ("none", "causal" if args.model else "heuristic")}
    if args.model:
        env_kwargs["risk_model"] = args.model
    if pretrain:
        env_kwargs = {"terminate_on": ("collision", "lane", "stall", "overspeed"), "reward": "pretrain"}
    other = None
    if not pretrain and drv.is_file():
        other = DrivingPolicy.load(drv, encoder)
    env = DrivingVecEnv(["tjunction"] * args.worlds, learners=("v1", "v2") if pretrain else ("v2",),
                        encoder=encoder, other_policy=other, max_steps=args.steps, rollout_steps=args.steps,
                        env_kwargs=env_kwargs, telemetry_dir=None if pretrain else tmp / "mcap",
                        vectorization="async")
    cfg = default_train_cfg(stage="pretrain" if pretrain else "causal", num_steps_per_env=args.steps)
    torch.set_num_threads(2)
    return env, Trainer(env, cfg, None, tensorboard=False)


def measure(args, tmp: Path, *, pretrain: bool) -> dict[str, float]:
    env, trainer = build(args, tmp, pretrain=pretrain)
    try:
        trainer.iterate()  # warm-up (first frames, allocator)
        t0 = time.perf_counter()
        collect = update = 0.0
        for _ in range(args.iterations):
            s = trainer.iterate()
            collect += s["collect_s"]
            update += s["update_s"]
        wall = time.perf_counter() - t0
        steps = args.iterations * args.steps * env.num_worlds
        pids = [os.getpid()] + [p.pid for p in getattr(env.vec, "processes", [])]
        mem = sum(vm_hwm_kib(p) for p in pids) / 2**20
        return {"steps_per_s": steps / wall, "collect_share": collect / wall, "update_s_per_it": update / args.iterations,
                "peak_gib": mem, "samples_per_s": steps * len(env.learner_idx) / wall}
    finally:
        env.close()


def overhead(args) -> tuple[float, float]:
    """ms per DrivingGymEnv step without and with arbiter + causal reward (camera on)."""
    import numpy as np

    from crrl_mj.train.gym_env import DrivingGymEnv

    out = []
    for kw in ({"reward": "pretrain", "recovery": "none"},
               {"reward": "causal", "recovery": ("heuristic", "causal" if args.model else "heuristic"),
                "risk_model": args.model or None}):
        env = DrivingGymEnv("tjunction", seed=0, terminate_on=(), **kw)
        env.reset(seed=0)
        a = np.zeros((2, 2))  # standing still: the stall trigger keeps the arbiter busy
        for _ in range(60):
            env.step(a)
        t0 = time.perf_counter()
        for _ in range(200):
            env.step(a)
        out.append((time.perf_counter() - t0) / 200 * 1e3)
        env.close()
    return out[0], out[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worlds", type=int, default=2)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--steps", type=int, default=100, help="steps per world per iteration")
    p.add_argument("--model", default="", help="fitted causal model (.pkl) for risk-ranked recovery")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        causal = measure(args, Path(tmp), pretrain=False)
        pre = measure(args, Path(tmp), pretrain=True)
    base, rec = overhead(args)
    print(f"causal training ({args.worlds} worlds, V2 learns, V1 frozen policy, recovery + MCAP): "
          f"{causal['steps_per_s']:.1f} env steps/s (target >= 150), PPO update {causal['update_s_per_it']:.2f} s/iteration "
          f"of {args.steps * args.worlds} samples, peak memory {causal['peak_gib']:.2f} GiB (target <= 4)")
    print(f"pretraining ({args.worlds} worlds, both egos learn): {pre['steps_per_s']:.1f} env steps/s = "
          f"{pre['samples_per_s']:.1f} samples/s, peak memory {pre['peak_gib']:.2f} GiB")
    print(f"env step with camera: {base:.2f} ms plain, {rec:.2f} ms with arbiters + causal reward "
          f"(overhead {100 * (rec - base) / base:+.1f} %, target <= 5 %)")
    for name, episodes in (("default", 60), ("paper", 2000)):
        minutes = episodes * 500 / causal["steps_per_s"] / 60
        print(f"preset={name}: {episodes} episodes x 500 steps -> ~{minutes:.0f} min of causal training at this rate")


if __name__ == "__main__":
    main()
