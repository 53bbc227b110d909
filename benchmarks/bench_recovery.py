"""Per-step overhead of the recovery arbiter + causal reward (target <= 5 % of an env step).

Run: ``python benchmarks/bench_recovery.py [--steps N]``. The risk model is a fake that answers
in a few microseconds, so the numbers are the arbiter's own cost; add the real model's query
time (``crrl_mj.causal``) on top for condition D and causal-reward training.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Mapping

import numpy as np

from crrl_mj.train.recovery import (
    CausalRiskRanked,
    HeuristicCycling,
    RecoveryArbiter,
    RecoveryConfig,
    VehicleState,
)
from crrl_mj.train.reward import causal_reward


class _Result:
    __slots__ = ("collision", "failure", "valid")

    def __init__(self, collision: np.ndarray, failure: np.ndarray, valid: np.ndarray) -> None:
        self.collision, self.failure, self.valid = collision, failure, valid


class FakeRiskModel:
    """Constant-time stand-in for ``crrl_mj.causal.RiskModel`` (a table lookup's cost)."""

    def risk(self, state: Mapping[str, object], candidates: np.ndarray) -> _Result:
        count = len(candidates)
        collision = 0.1 + 0.1 * np.abs(candidates[:, 0])
        return _Result(collision, collision + 0.05, np.ones(count, dtype=bool))


def _time_per_call_us(function: Callable[[], object], steps: int) -> float:
    for _ in range(min(steps, 200)):  # warm-up
        function()
    start = time.perf_counter()
    for _ in range(steps):
        function()
    return (time.perf_counter() - start) / steps * 1e6


def main() -> None:
    """Print microseconds per step for each path and the share of a 5 / 20 ms env step."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=20_000)
    args = parser.parse_args()

    model = FakeRiskModel()
    risk_state = {"speed_kmh": 0.0, "distance_m": 8.0, "ttc_s": 3.0}
    ppo_action = np.array([0.1, 0.5])
    # Recovery never ends: speed stays 0 and the timeout/caps are out of reach.
    endless = RecoveryConfig(timeout_steps=10**9, max_recoveries=10**9)
    stuck = VehicleState(speed_kmh=0.0, collision=True, risk_state=risk_state)
    cruising = VehicleState(speed_kmh=20.0, risk_state=risk_state)

    fake_query_us = _time_per_call_us(lambda: model.risk(risk_state, np.zeros((3, 2))), args.steps)

    normal = RecoveryArbiter(RecoveryConfig(), HeuristicCycling(), model)
    heuristic = RecoveryArbiter(endless, HeuristicCycling(), model)
    ranked = RecoveryArbiter(endless, CausalRiskRanked(3), model)

    def normal_step() -> None:
        out = normal.step(cruising, ppo_action)
        causal_reward(20.0, False, out.recovering, out.failure_risk)

    def heuristic_step() -> None:
        out = heuristic.step(stuck, ppo_action)
        causal_reward(2.0, False, out.recovering, out.failure_risk)

    def ranked_step() -> None:
        out = ranked.step(stuck, ppo_action)
        causal_reward(2.0, False, out.recovering, out.failure_risk)

    rows = [
        ("normal driving (no recovery)", _time_per_call_us(normal_step, args.steps)),
        (
            "recovery, heuristic cycling + failure query",
            _time_per_call_us(heuristic_step, args.steps),
        ),
        (
            "recovery, causal risk-ranked + failure query",
            _time_per_call_us(ranked_step, args.steps),
        ),
        (
            "reward only",
            _time_per_call_us(lambda: causal_reward(4.0, False, True, 0.3), args.steps),
        ),
    ]
    print(f"fake risk query (3 candidates): {fake_query_us:.1f} us")
    print(f"{'path':46s} {'us/step':>8s} {'% of 5 ms':>10s} {'% of 20 ms':>11s}")
    for name, micros in rows:
        print(f"{name:46s} {micros:8.1f} {micros / 50:9.2f}% {micros / 200:10.2f}%")


if __name__ == "__main__":
    main()
