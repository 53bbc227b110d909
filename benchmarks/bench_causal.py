"""Risk-query latency (compiled vs pgmpy VE) and fit time on ~100k synthetic rows.

    python benchmarks/bench_causal.py [rows=100000] [time_budget_s=60] [model=MODEL.npz]
    python benchmarks/bench_causal.py proximity=straight,roundabout,tjunction [steps=400]

Targets: <= 10 us per candidate for ``RiskModel.risk`` with the arbiter's full
runtime state at the arbiter's K (3), measured as this thread's CPU time (``time.thread_time``:
the figure that does not depend on what else the machine runs), exactly equal to variable
elimination; fit < 60 s on 100k rows. ``model=`` times a fitted model file instead of fitting
one on synthetic rows.

``proximity=`` times the proximity sensor (``crrl_mj.envs.proximity``) inside real
scripted-driver rollouts instead: this thread's CPU per env step spent in
``ProximitySensor.measure`` (both egos; zero-cost steps where both drive at >= 10 km/h
included), per step where it measured, and the whole env step for scale.
"""

from __future__ import annotations

import os
import sys
import time
import warnings

import numpy as np

warnings.filterwarnings("ignore", category=FutureWarning)

from crrl_mj.causal import model, preprocess, synthetic  # noqa: E402

POOL = np.array([[0.0, -0.3], [-0.3, -0.3], [0.3, -0.3], [0.0, 0.4], [-0.4, 0.35], [0.4, 0.35]])
#: What DrivingGymEnv._risk_state hands the arbiter (pair_state + obstacle_state + speed).
STATE = {"speed_kmh": 0.3, "distance_m": 7.0, "ttc_s": 2.5, "closing_speed_mps": 2.0, "other_motion": "toward",
         "heading_diff_rad": 3.0, "relative_position": "ahead", "approaching": True, "recovering": True,
         "front_obstacle_m": 1.2, "front_obstacle_closing_mps": 0.4, "front_obstacle_class": "vehicle",
         "rear_obstacle_m": 6.0, "rear_obstacle_closing_mps": 0.0, "rear_obstacle_class": "static",
         "in_contact": True, "contact_moving": False}  # fmt: skip
#: The arbiter's K (``RecoveryConfig.candidates_per_query``).
ARBITER_K = 3


def bench_proximity(tasks: list[str], steps: int) -> None:
    import crrl_mj.envs as envs
    import crrl_mj.envs.proximity as prox
    from crrl_mj.envs.drivers import joint_action, pair_drivers

    measure = prox.ProximitySensor.measure
    acc = {"cpu": 0.0, "calls": 0, "active": 0}

    def timed(self, physics, traffic, party, dt=0.05, speed_kmh=None):
        t0 = time.thread_time()
        out = measure(self, physics, traffic, party, dt, speed_kmh)
        acc["cpu"] += time.thread_time() - t0
        acc["calls"] += 1
        acc["active"] += speed_kmh is None or min(speed_kmh) < prox.ACTIVE_BELOW_KMH
        return out

    prox.ProximitySensor.measure = timed
    try:
        for task in tasks:
            acc.update(cpu=0.0, calls=0, active=0)
            env = envs.load(task, seed=2, camera=False, respawn=False)
            obs = env.reset().observation
            drivers = pair_drivers(env, perturb_prob=0.03, seed=2)
            cpu0 = time.thread_time()
            for _ in range(steps):
                ts = env.step(joint_action(drivers, obs))
                obs = ts.observation
                if ts.last():
                    obs = env.reset().observation
            step_us = (time.thread_time() - cpu0) / steps * 1e6
            per_call = acc["cpu"] / acc["calls"] * 1e6
            per_active = acc["cpu"] / max(acc["active"], 1) * 1e6
            print(f"{task}: proximity {per_call:.1f} us CPU per env step (both egos; {acc['active']} of "
                  f"{acc['calls']} steps had an ego below {prox.ACTIVE_BELOW_KMH:g} km/h: {per_active:.1f} us "
                  f"each), env step {step_us:.0f} us CPU ({100 * per_call / step_us:.1f} %)")
            env.close()
    finally:
        prox.ProximitySensor.measure = measure
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")


def main(argv: list[str]) -> None:
    opts = dict(a.split("=", 1) for a in argv)
    if "proximity" in opts:
        bench_proximity(opts["proximity"].split(","), int(opts.get("steps", 400)))
        return
    rows = int(opts.get("rows", 100_000))
    budget = float(opts.get("time_budget_s", 60))
    steps = 250
    episodes = max(1, rows // (2 * steps))

    if "model" in opts:
        t0 = time.perf_counter()
        fitted = model.RiskModel.load(opts["model"])
        print(f"loaded {opts['model']} in {time.perf_counter() - t0:.2f} s "
              f"({fitted.network.number_of_nodes()} nodes, collision CPD "
              f"{fitted.network.get_cpds(f'{fitted.vehicle}_collision').get_values().shape[1]} columns)")
    else:
        t0 = time.perf_counter()
        long = synthetic.synthetic_telemetry(episodes, steps, seed=0)
        t1 = time.perf_counter()
        table = preprocess.table_from_telemetry(long)
        t2 = time.perf_counter()
        fitted = model.fit_risk_model(table, refine=True, time_budget_s=budget)
        t3 = time.perf_counter()
        md = fitted.metadata
        print(f"telemetry rows: {len(long)} ({episodes} episodes), joined steps: {len(table)}")
        print(f"generate {t1 - t0:.2f} s | preprocess (incl. Kalman TTC) {t2 - t1:.2f} s | "
              f"fit {t3 - t2:.2f} s = structure {md['structure_seconds']} s "
              f"(timed out: {md['structure_timed_out']}, +{len(md['edges_added'])} edges) + "
              f"CPDs {md['cpd_seconds']} s + compile {md['compile_seconds']} s")  # fmt: skip
        print(f"total causal pipeline (preprocess + fit): {t3 - t1:.2f} s")

    # CPU time of this thread (time.thread_time), so other processes on a loaded machine do
    # not count; best of 5 repeats of 20,000 calls, and the wall-clock figure beside it.
    print(f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} CPUs")
    for k in (1, ARBITER_K, 6):
        cands = POOL[:k]
        n, cpu, wall = 20_000, [], []
        for _ in range(5):
            t_cpu, t_wall = time.thread_time(), time.perf_counter()
            for _ in range(n):
                fitted.risk(STATE, cands)
            cpu.append((time.thread_time() - t_cpu) / n)
            wall.append((time.perf_counter() - t_wall) / n)
        best, med = min(cpu), float(np.median(cpu))
        tag = " (the arbiter's K; criterion <= 10 us/candidate)" if k == ARBITER_K else ""
        print(f"compiled risk, K={k}: CPU {best * 1e6:.1f} us/call (median {med * 1e6:.1f}) = "
              f"{best / k * 1e6:.2f} us/candidate{tag}; wall {min(wall) * 1e6:.1f} us/call")
    assert fitted.risk(STATE, POOL[:ARBITER_K]).valid.all() and fitted._offsets(STATE, fitted.vehicle) is not None
    big = np.random.default_rng(0).uniform(-1, 1, (1000, 2))
    start = time.perf_counter()
    for _ in range(200):
        fitted.risk(STATE, big)
    print(f"compiled risk, K=1000: {(time.perf_counter() - start) / 200 / 1000 * 1e6:.3f} us/candidate")

    fitted.risk_ve(STATE, POOL[:1])  # build the VE engine outside the timing
    start = time.perf_counter()
    n = 10
    for _ in range(n):
        fitted.risk_ve(STATE, POOL[:1])
    # risk_ve issues two queries (collision and failure) per candidate.
    print(f"pgmpy VariableElimination: {(time.perf_counter() - start) / n / 2 * 1e3:.2f} ms/query")
    fitted.risk_do(STATE, POOL[:1])
    start = time.perf_counter()
    fitted.risk_do({"speed_kmh": 3.0, "distance_m": 7.0}, POOL[:1])
    print(f"do-query (surgery + VE, partial state): {(time.perf_counter() - start) / 2 * 1e3:.1f} ms/query")
    fast = fitted.risk(STATE, POOL)
    diff = max(np.abs(fast.collision - fitted.risk_ve(STATE, POOL).collision).max(),
               np.abs(fast.failure - fitted.risk_ve(STATE, POOL).failure).max())
    print(f"max |compiled - VE| on the pool (collision and failure): {diff:.2e}")
    diff_do = np.abs(fast.collision - fitted.risk_do(STATE, POOL).collision).max()
    print(f"max |compiled - do-query| on the pool: {diff_do:.2e}")


if __name__ == "__main__":
    main(sys.argv[1:])
