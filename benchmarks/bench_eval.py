"""Evaluation throughput: the full default ablation's wall time and 1 -> 2 worker scaling.

Run: ``python benchmarks/bench_eval.py`` (both figures), ``--skip-full`` (scaling only), or
``--full-only``. Prints:

- ``scaling``: episodes/s of the same small ablation (conditions A and B, one scenario,
  ``--scaling-episodes`` each, two tasks per condition) with 1 and with 2 worker processes,
  and the speed-up;
- ``full``: wall time of the default ablation (4 conditions x 3 scenarios x 20 episodes x
  500 steps = 240 episodes, 120,000 control steps) with ``--workers`` processes, and its
  episodes/s and control steps/s.

Models: ``--pretrained``, ``--causal-trained``, ``--risk-model``; defaults are the shipped
driver, the same driver standing in for the causal-trained weights (the cost of a forward
pass does not depend on the weights), and a risk model fitted on synthetic telemetry (the
compiled risk query costs the same). Without a shipped driver/encoder, ``--untrained`` builds
a randomly initialised checkpoint of the paper's architecture so the timing can still run.
The run folders go under ``--out`` (default ``runs/bench_eval``).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def untrained_checkpoint(folder: Path) -> Path:
    """A random-weights driver checkpoint (paper architecture) with its own random encoder."""
    import torch

    from crrl_mj.perception.encoder import save_frozen_encoder
    from crrl_mj.perception.vae import Encoder, VAEConfig
    from crrl_mj.train.policy import build_actor
    from crrl_mj.train.trainer import default_train_cfg

    folder.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    encoder_path = save_frozen_encoder(Encoder(VAEConfig()).eval(), folder / "encoder.pt")
    train_cfg = default_train_cfg(stage="pretrain")
    actor = build_actor(train_cfg)
    checkpoint = folder / "driver_untrained.pt"
    torch.save({"actor_state_dict": actor.state_dict(), "iter": 0,
                "crrl_mj": {"train_cfg": train_cfg, "encoder": str(encoder_path)}}, checkpoint)
    return checkpoint


def synthetic_risk_model(folder: Path) -> Path:
    from crrl_mj.causal import model, preprocess, synthetic

    path = folder / "risk_synthetic.pkl"
    if not path.is_file():
        table = preprocess.table_from_telemetry(synthetic.synthetic_telemetry(10, 200, seed=0))
        model.fit_risk_model(table, refine=False).save(path)
    return path


def _models(args: argparse.Namespace) -> dict[str, str]:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pretrained = args.pretrained
    if pretrained is None:
        from crrl_mj.train.artifacts import shipped_driver_path, shipped_encoder_path

        shipped = shipped_driver_path(check=False)
        if shipped.is_file() and shipped_encoder_path(check=False).is_file():
            pretrained = str(shipped)
        elif args.untrained:
            pretrained = str(untrained_checkpoint(out / "models"))
        else:
            raise SystemExit("no shipped driver/encoder: pass --pretrained PATH or --untrained")
    risk = args.risk_model or str(synthetic_risk_model(out))
    return {"pretrained": pretrained, "causal_trained": args.causal_trained or pretrained,
            "risk_model": risk}


def _run(cfg):
    from crrl_mj.eval.config import validate
    from crrl_mj.eval.runner import run_evaluation

    start = time.perf_counter()
    result = run_evaluation(validate(cfg))
    return result, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--skip-full", action="store_true", help="only the 1 -> 2 worker scaling")
    parser.add_argument("--full-only", action="store_true", help="only the full default ablation")
    parser.add_argument("--workers", type=int, default=2, help="workers of the full ablation")
    parser.add_argument("--scaling-episodes", type=int, default=4)
    parser.add_argument("--scaling-steps", type=int, default=500)
    parser.add_argument("--scaling-scenario", default="tjunction")
    parser.add_argument("--episodes", type=int, default=20, help="full ablation: per cell")
    parser.add_argument("--max-steps", type=int, default=500, help="full ablation: per episode")
    parser.add_argument("--pretrained")
    parser.add_argument("--causal-trained")
    parser.add_argument("--risk-model")
    parser.add_argument("--untrained", action="store_true",
                        help="random-weights checkpoint when no shipped driver exists")
    parser.add_argument("--out", default="runs/bench_eval")
    args = parser.parse_args()

    from crrl_mj.eval.config import EvalConfig

    models = _models(args)
    base = EvalConfig(out=str(Path(args.out) / "run"), progress=False, **models)
    print(f"models: {models}")
    if not args.full_only:
        small = replace(base, conditions=["A", "B"], scenarios=[args.scaling_scenario],
                        episodes=args.scaling_episodes, max_steps=args.scaling_steps,
                        episodes_per_task=max(1, args.scaling_episodes // 2))
        rates = {}
        for workers in (1, 2):
            result, wall = _run(replace(small, workers=workers))
            n = result.timing["episodes"]
            rates[workers] = n / result.timing["episodes_wall_s"]
            print(f"scaling: workers={workers}: {n} episodes x {args.scaling_steps} steps in "
                  f"{result.timing['episodes_wall_s']:.1f} s (total {wall:.1f} s with report) -> "
                  f"{rates[workers]:.3f} episodes/s, {result.timing['steps_per_s']:.1f} steps/s")
        print(f"scaling: speed-up 1 -> 2 workers: {rates[2] / rates[1]:.2f}x (os.cpu_count()="
              f"{os.cpu_count()})")
    if not args.skip_full:
        full = replace(base, episodes=args.episodes, max_steps=args.max_steps, workers=args.workers)
        result, wall = _run(full)
        t = result.timing
        print(f"full: {t['episodes']} episodes ({t['control_steps']} control steps), "
              f"workers={args.workers}: episodes {t['episodes_wall_s']:.1f} s, total {wall:.1f} s "
              f"({wall / 60:.1f} min) -> {t['episodes_per_s']:.3f} episodes/s, "
              f"{t['steps_per_s']:.1f} steps/s; report {result.report_path}")


if __name__ == "__main__":  # the spawned workers re-import this file: guard the work
    main()
