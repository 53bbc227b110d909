"""Paired episodes: heuristic cycling vs causal risk-ranked (whole pool) vs the oracle on V2.

    python benchmarks/causal_paired_episodes.py model=MODEL.npz [tasks=tjunction,roundabout]
        [episodes=10] [steps=400] [seed=500] [oracle_rollouts=2] [out=paired.csv]

Both egos drive the scripted lane followers (perturbation bursts 0.03, default traffic, no
cameras); V2 runs the recovery arbiter (default rules) with each selector in turn from the same
seeded start, so the three runs of an episode are paired until their recoveries differ. The
oracle (``crrl_mj.envs.intervention.oracle_selector``) rolls every candidate out from the
restored state at each decision. Respawns the arbiter asks for are counted, not done (the env
is the plain simulator). Per episode: V2's collisions (contact onsets) after its first
recovery started, recoveries, successful recoveries; then per scenario the means and paired
Wilcoxon signed-rank tests (risk-ranked vs heuristic) with Holm's correction over the two
metrics, and the share of the heuristic-to-oracle gap in success share the risk-ranked
selector closes.
"""

from __future__ import annotations

import sys
import time
import warnings

import numpy as np

warnings.filterwarnings("ignore", category=FutureWarning)

SELECTORS = ("heuristic", "risk_ranked", "oracle")


def episode(task: str, seed: int, steps: int, selector: str, model, oracle_rollouts: int) -> dict:
    from crrl_mj.causal.features import in_contact
    from crrl_mj.envs.drivers import joint_action
    from crrl_mj.envs.intervention import RestoredStateSimulator, _risk_state, oracle_selector
    from crrl_mj.train.recovery import (
        RecoveryArbiter,
        RecoveryConfig,
        StretchTracker,
        VehicleState,
        make_selector,
    )

    sim = RestoredStateSimulator(task, seed=seed, horizon=20)
    try:
        config = RecoveryConfig()
        if selector == "oracle":
            arb = RecoveryArbiter(config, oracle_selector(sim, oracle_rollouts), None)
        elif selector == "risk_ranked":
            arb = RecoveryArbiter(config, make_selector("causal_risk_ranked", config), model)
        else:
            arb = RecoveryArbiter(config, make_selector("heuristic_cycling", config), None)
        contact = StretchTracker(config.contact_gap_steps)
        obs = sim._obs
        after, started, respawns = 0, False, 0
        for _ in range(steps):
            a = joint_action(sim.drivers, obs)
            risk_state = _risk_state(obs, 1) if selector == "risk_ranked" else None
            out = arb.step(VehicleState.from_observation(obs, "v2", risk_state), a[1])
            respawns += int(out.respawn)
            started |= out.recovering
            a[1] = out.action
            obs = sim.env.step(a).observation
            sim._obs = obs
            onset = contact.update(in_contact(obs["v2/collision_impulse"], obs["v2/collision_with"]))
            after += int(onset and started)
        s = arb.stats
        return {"task": task, "seed": seed, "selector": selector, "collisions_after_recovery": after,
                "recoveries": s.recoveries, "successes": s.successes,
                "success_share": s.successes / s.recoveries if s.recoveries else np.nan, "respawn_requests": respawns}
    finally:
        sim.close()


def holm(pvalues: list[float]) -> list[float]:
    order = np.argsort(pvalues)
    out, running = [0.0] * len(pvalues), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(pvalues) - rank) * pvalues[i]))
        out[i] = running
    return out


def main(argv: list[str]) -> int:
    if any(a in ("-h", "--help", "help") for a in argv):
        print(__doc__)
        return 0
    opts = dict(a.split("=", 1) for a in argv if "=" in a)
    allowed = {"model", "tasks", "episodes", "steps", "seed", "oracle_rollouts", "out"}
    if set(opts) - allowed or "model" not in opts:
        print(f"error: need model=MODEL.npz; allowed options: {', '.join(sorted(allowed))}", file=sys.stderr)
        return 1
    import pandas as pd
    from scipy.stats import wilcoxon

    from crrl_mj.causal.model import RiskModel

    model = RiskModel.load(opts["model"])
    tasks = opts.get("tasks", "tjunction,roundabout").split(",")
    n, steps, seed0 = int(opts.get("episodes", 10)), int(opts.get("steps", 400)), int(opts.get("seed", 500))
    rows = []
    t0 = time.monotonic()
    for task in tasks:
        for e in range(n):
            for sel in SELECTORS:
                rows.append(episode(task, seed0 + e, steps, sel, model, int(opts.get("oracle_rollouts", 2))))
            print(f"{task} seed {seed0 + e}: " + ", ".join(
                f"{r['selector']} {r['collisions_after_recovery']} coll / {r['successes']} of {r['recoveries']}"
                for r in rows[-3:]), flush=True)
    df = pd.DataFrame(rows)
    if "out" in opts:
        df.to_csv(opts["out"], index=False)
    for task in tasks:
        d = df[df["task"] == task]
        wide = {m: d.pivot(index="seed", columns="selector", values=m) for m in
                ("collisions_after_recovery", "successes", "recoveries")}
        print(f"\n{task}: {n} paired episodes of {steps} steps")
        for sel in SELECTORS:
            share = wide["successes"][sel].sum() / max(wide["recoveries"][sel].sum(), 1)
            print(f"  {sel:12s} collisions after recovery {wide['collisions_after_recovery'][sel].mean():.2f}/episode, "
                  f"recoveries {wide['recoveries'][sel].mean():.2f}, success share {share:.3f}")
        pvals = []
        for m in ("collisions_after_recovery", "successes"):
            diff = wide[m]["risk_ranked"] - wide[m]["heuristic"]
            pvals.append(float(wilcoxon(diff).pvalue) if (diff != 0).any() else 1.0)
        adj = holm(pvals)
        print(f"  risk_ranked vs heuristic, paired Wilcoxon (Holm): collisions after recovery p={adj[0]:.3f}, "
              f"successful recoveries p={adj[1]:.3f}")
        shares = {s: wide["successes"][s].sum() / max(wide["recoveries"][s].sum(), 1) for s in SELECTORS}
        gap = shares["oracle"] - shares["heuristic"]
        closed = (shares["risk_ranked"] - shares["heuristic"]) / gap if abs(gap) > 1e-12 else float("nan")
        print(f"  share of the heuristic-to-oracle success-share gap closed by risk_ranked: {closed:.2f}")
    print(f"({time.monotonic() - t0:.0f} s wall)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
