"""Recovery logs for the risk model, and live figures of the risk-ranked arbiter.

    python benchmarks/causal_recovery_run.py collect out=DIR [episodes=40 steps=500 seed=0 perturb=0.03]
    python benchmarks/causal_recovery_run.py live model=MODEL.npz [episodes=4 steps=500 seed=1000]
    python benchmarks/causal_recovery_run.py ties run=runs/train/tjunction/seed_0 [vehicle=v2]

``collect``: the training pipeline's collect configuration (``crrl_mj.train.pipeline``: both egos
in ``DrivingGymEnv`` with heuristic recovery, no terminations, traffic on) with the scripted lane
followers (perturbation bursts) in place of the pretrained policy and no cameras, so it runs on
2 CPU cores: one MCAP per scenario under ``DIR``. Unlike ``python -m crrl_mj.envs.rollout``
(episodes end at the first failure) these logs hold what happens *after* a collision: the car
stuck against an obstacle and the recovery manoeuvres, the states the arbiter ranks actions in.

``live``: V2 runs the causal risk-ranked arbiter with the given model (V1 heuristic), scripted
drivers, every scenario; every risk query is recorded. Prints the share of arbiter decisions
whose lowest risk is an exact tie between different commands (and apart, the ties between
identical commands: saturated lane seekers), and on the decisions made with the very-slow pool the
median risk spread over the whole pool and how often reverse and forward candidates differ.
``ties``: the same tie count on a training run's own MCAP logs (``train_logs/*.mcap``): every
recovery ``action`` event that scored more than one candidate with a risk (a risk-ranked
decision, not a held step) is one decision; the issue's "<= 20 % exact ties among risk-ranked
decisions in a training run".
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

warnings.filterwarnings("ignore", category=FutureWarning)

SCENARIOS = ("straight", "roundabout", "tjunction")


class RecordingModel:
    """Wraps a RiskModel; records every query the arbiter makes."""

    def __init__(self, model):
        self.model = model
        self.queries: list[tuple[dict, np.ndarray, np.ndarray]] = []

    def risk(self, state, candidates):
        result = self.model.risk(state, candidates)
        self.queries.append((dict(state), np.array(candidates), np.array(result.collision)))
        return result


def _env(scenario: str, seed: int, steps: int, perturb: float, **kw):
    from crrl_mj.train.gym_env import DrivingGymEnv

    return DrivingGymEnv(scenario, seed=seed, max_steps=steps, drivers="scripted", camera=False,
                         terminate_on=(), perturb_prob=perturb, reward="pretrain", **kw)


def collect(opts: dict[str, str]) -> None:
    out = Path(opts["out"])
    if out.exists():
        raise SystemExit(f"error: out={out} exists")
    out.mkdir(parents=True)
    episodes, steps = int(opts.get("episodes", 40)), int(opts.get("steps", 500))
    seed, perturb = int(opts.get("seed", 0)), float(opts.get("perturb", 0.03))
    for i, scenario in enumerate(SCENARIOS):
        t0 = time.perf_counter()
        env = _env(scenario, seed + 100 * i, steps, perturb, recovery="heuristic", telemetry=out / f"{scenario}.mcap")
        try:
            for ep in range(episodes):
                env.reset(seed=seed + 100 * i + ep)
                for _ in range(steps):
                    _, _, term, trunc, _ = env.step(np.zeros((2, 2)))
                    if term or trunc:
                        break
        finally:
            env.close()
        print(f"{scenario}: {episodes} episodes in {time.perf_counter() - t0:.0f} s -> {out / f'{scenario}.mcap'}")


def live(opts: dict[str, str]) -> None:
    from crrl_mj.causal import RiskModel
    from crrl_mj.causal.validation import VERY_SLOW_POOL

    model = RiskModel.load(opts["model"])
    episodes, steps = int(opts.get("episodes", 4)), int(opts.get("steps", 500))
    seed, perturb = int(opts.get("seed", 1000)), float(opts.get("perturb", 0.03))
    rec = RecordingModel(model)
    for i, scenario in enumerate(SCENARIOS):
        env = _env(scenario, seed + 100 * i, steps, perturb, recovery=("heuristic", "causal"), risk_model=rec)
        try:
            for ep in range(episodes):
                env.reset(seed=seed + 100 * i + ep)
                for _ in range(steps):
                    _, _, term, trunc, _ = env.step(np.zeros((2, 2)))
                    if term or trunc:  # stepping past the end would start a new episode unseen
                        break
        finally:
            env.close()
    decisions = [(s, c, r) for s, c, r in rec.queries if len(c) > 1]
    # A tie between different commands is the model failing to rank; a tie between identical
    # commands is not (far from the lane the lane seekers' steers saturate, e.g. 45 and 30
    # degrees both command [1.0, 0.45]; they differ only in how they steer later in the hold,
    # which the model does not see), so the criterion counts the former and both are printed.
    ties, identical = _count_ties([(c, r) for _, c, r in decisions])
    slow = [s for s, c, _ in decisions if s.get("speed_kmh", 99.0) < 1.0]
    reverse = VERY_SLOW_POOL[:, 1] < 0
    spreads, differ = [], 0
    for s in slow:
        r = model.risk(s, VERY_SLOW_POOL).collision
        spreads.append(float(r.max() - r.min()))
        differ += abs(float(r[reverse].min()) - float(r[~reverse].min())) > 1e-9
    print(f"live run: {episodes} episodes x {len(SCENARIOS)} scenarios, {len(rec.queries)} risk queries, "
          f"{len(decisions)} risk-ranked decisions")
    print(f"  exact ties for the lowest risk between different commands: {ties} of {len(decisions)} = "
          f"{100 * ties / max(len(decisions), 1):.1f} % (criterion <= 20 %)")
    print(f"  ties between identical commands only (saturated lane seekers): {identical} of "
          f"{len(decisions)} = {100 * identical / max(len(decisions), 1):.1f} %; all ties "
          f"{100 * (ties + identical) / max(len(decisions), 1):.1f} %")
    if slow:
        print(f"  {len(slow)} decisions with the very-slow pool: median risk spread over the pool "
              f"{np.median(spreads):.3f} (criterion >= 0.05); reverse and forward differ in "
              f"{100 * differ / len(slow):.1f} % (criterion >= 50 %)")


def _count_ties(decisions) -> tuple[int, int]:
    """(ties between different commands, ties between identical commands only) for
    ``(candidates, risks)`` pairs (see :func:`live`)."""
    ties = identical = 0
    for c, r in decisions:
        lowest = c[r == r.min()]
        if len(lowest) > 1:
            if len(np.unique(lowest, axis=0)) > 1:
                ties += 1
            else:
                identical += 1
    return ties, identical


def ties(opts: dict[str, str]) -> None:
    from crrl_mj.telemetry import recovery_events

    run = Path(opts["run"])
    vehicle = opts.get("vehicle", "v2")
    files = sorted((run / "train_logs").rglob("*.mcap")) if (run / "train_logs").is_dir() else [run]
    files = [f for f in files if not f.name.startswith("metrics_")]
    decisions = []
    for path in files:
        events = recovery_events(path)
        if events.empty:
            continue
        acts = events[(events["event"] == "action") & (events["vehicle"] == vehicle)]
        for pool, scored, risks in zip(acts["pool"], acts["candidates"], acts["risks"], strict=True):
            if not isinstance(risks, list) or len(risks) < 2 or any(r is None for r in risks):
                continue
            decisions.append((np.asarray(pool, dtype=float)[list(scored)], np.asarray(risks, dtype=float)))
    n = len(decisions)
    t, identical = _count_ties(decisions)
    print(f"{run}: {len(files)} MCAP files, {n} risk-ranked decisions of {vehicle}")
    print(f"  exact ties for the lowest risk between different commands: {t} of {n} = "
          f"{100 * t / max(n, 1):.1f} % (criterion <= 20 %)")
    print(f"  ties between identical commands only: {identical} of {n} = {100 * identical / max(n, 1):.1f} %")


def main(argv: list[str]) -> None:
    if not argv or argv[0] not in ("collect", "live", "ties"):
        print(__doc__)
        raise SystemExit(1)
    opts = dict(a.split("=", 1) for a in argv[1:])
    {"collect": collect, "live": live, "ties": ties}[argv[0]](opts)


if __name__ == "__main__":
    main(sys.argv[1:])
