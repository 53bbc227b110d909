"""CPU cost of one risk-ranked recovery decision (``CausalRiskRanked.select``).

    python benchmarks/bench_selector.py [model=MODEL.npz] [decisions=20000]

Scores each speed band's pool with the arbiter's full runtime state, whole pool (the default,
``RecoveryConfig.risk_scoring="whole_pool"``) and the paper's three-wide window, and prints
this thread's CPU time per decision (``time.thread_time``: independent of what else the
machine runs). Target (issue 29): < 50 us per whole-pool decision. Without ``model=`` the
model is fitted on synthetic rows first (expert DAG, no refinement).
"""

from __future__ import annotations

import os
import sys
import time
import warnings

warnings.filterwarnings("ignore", category=FutureWarning)

from crrl_mj.train.recovery import RecoveryConfig, VehicleState, make_selector  # noqa: E402

#: What DrivingGymEnv._risk_state hands the arbiter (as benchmarks/bench_causal.py).
STATE = {"speed_kmh": 0.3, "distance_m": 7.0, "ttc_s": 2.5, "closing_speed_mps": 2.0, "other_motion": "toward",
         "heading_diff_rad": 3.0, "relative_position": "ahead", "approaching": True, "recovering": True,
         "front_obstacle_m": 1.2, "front_obstacle_closing_mps": 0.4, "front_obstacle_class": "vehicle",
         "rear_obstacle_m": 6.0, "rear_obstacle_closing_mps": 0.0, "rear_obstacle_class": "static",
         "in_contact": True, "contact_moving": False}  # fmt: skip


def main(argv: list[str]) -> int:
    if any(a in ("-h", "--help", "help") for a in argv):
        print(__doc__)
        return 0
    opts = dict(a.split("=", 1) for a in argv if "=" in a)
    bad = set(opts) - {"model", "decisions"}
    if bad:
        print(f"error: unknown option {sorted(bad)[0]!r}; allowed: model, decisions", file=sys.stderr)
        return 1
    decisions = int(opts.get("decisions", 20000))
    from crrl_mj.causal import model as causal_model
    from crrl_mj.causal import preprocess, synthetic

    if "model" in opts:
        risk_model = causal_model.RiskModel.load(opts["model"])
        source = opts["model"]
    else:
        table = preprocess.table_from_telemetry(synthetic.synthetic_telemetry(n_episodes=40, steps=300, seed=3))
        risk_model = causal_model.fit_risk_model(table, refine=False)
        source = "fitted on 40 synthetic episodes"
    print(f"risk model: {source}")
    config = RecoveryConfig()
    pools = {"very slow (v < 1 km/h)": config.very_slow_pool, "slow (1-5 km/h)": config.slow_pool,
             "moving (>= 5 km/h)": config.moving_pool}
    import numpy as np

    for scoring in ("whole_pool", "window"):
        cfg = RecoveryConfig(risk_scoring=scoring)
        for name, pool in pools.items():
            arr = np.asarray(pool, dtype=float)
            arr.setflags(write=False)
            selector = make_selector("causal_risk_ranked", cfg)
            state = VehicleState(speed_kmh=0.3, risk_state=STATE)
            for _ in range(200):  # warm-up
                selector.select(arr, state, risk_model)
            t0 = time.thread_time()
            for _ in range(decisions):
                selector.select(arr, state, risk_model)
            us = (time.thread_time() - t0) / decisions * 1e6
            scored = len(arr) if scoring == "whole_pool" else min(cfg.candidates_per_query, len(arr))
            print(f"{scoring:10s} {name:24s} {scored} candidates scored: {us:6.1f} us CPU per decision")
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
