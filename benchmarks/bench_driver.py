"""Quality of the pretrained driver: Condition-A style rollouts (no recovery).

Run: ``python benchmarks/bench_driver.py [--driver PATH [--encoder PATH] | --expert {yield_action,safe}] [--episodes 20] [--steps 500] [--workers 2]``

``--expert`` drives both egos with a scripted expert from simulator truth (no camera, same
worlds and seeds): the ceiling a clone of that expert can reach.

``--encoder`` pairs a driver with the encoder it was trained on (default: the one the driver file
names, ``crrl_mj/artifacts/encoder.pt`` for the shipped driver); a driver from before an encoder
was replaced needs its old encoder (e.g. ``git show <rev>:crrl_mj/artifacts/encoder.pt``).

Both egos drive the frozen policy (deterministic mean action), no recovery, no terminations
(episodes always run ``--steps`` control steps), 30 NPC cars and 10 pedestrians, fixed episode
seeds (``--seed-base`` + 0 .. episodes - 1; 1000 by default). Per scenario it prints, for V1 and V2 pooled: mean speed (km/h), distance (m, median and
mean), stalled % (steps below 0.5 km/h), off-road % (not on a lane or > 2 m from it),
collisions per episode (coll/ep: collision events, a contact that starts) and control steps in
contact per episode (contact/ep: an ego pinned against a wall for 300 steps counts 300). The bars: on ``straight`` the median distance is >= 100 m and
off-road <= 20 %; for the shipped pair, on ``straight`` >= 120 m, on ``tjunction`` >= 100 m with off-road
<= 5 % (and fewer collisions per episode than the driver it replaced: run both, see
``--encoder``).
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor

os.environ.setdefault("MUJOCO_GL", "egl")


def run_episodes(scenario: str, seeds: list[int], driver: str, steps: int,
                 encoder: str = "", expert: str = "") -> list[dict[str, float]]:
    import numpy as np
    import torch

    torch.set_num_threads(1)
    from crrl_mj.train.gym_env import DrivingGymEnv

    if expert:  # the scripted expert drives from simulator truth: no camera needed
        from crrl_mj.perception.expert import make_expert

        env = DrivingGymEnv(scenario, seed=0, max_steps=steps, terminate_on=(), reward="pretrain", camera=False)
    else:
        from crrl_mj.train.policy import DrivingPolicy

        policy = DrivingPolicy.load(driver, encoder or None)
        env = DrivingGymEnv(scenario, seed=0, max_steps=steps, terminate_on=(), reward="pretrain")
    rows = []
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            if expert:
                # the adapter's raw observation and task: the expert reads simulator truth
                scripted = make_expert(expert, env._base)
            for _ in range(steps):
                act = scripted.act(env._obs) if expert else policy.act(obs["segmentation"], obs["nav"])
                obs, _, term, trunc, info = env.step(act)
                if term or trunc:
                    break
            ep = info["episode"]
            for v in ("v1", "v2"):
                rows.append({"scenario": scenario, "seed": seed, "vehicle": v,
                             "mean_speed_kmh": ep[f"mean_speed_kmh_{v}"], "distance_m": ep[f"distance_m_{v}"],
                             "stalled_pct": ep[f"stalled_pct_{v}"], "off_road_pct": ep[f"off_road_pct_{v}"],
                             "collisions": ep[f"collisions_{v}"],
                             "contact_steps": ep.get(f"contact_steps_{v}", float("nan")), "reward": ep[f"reward_{v}"]})
    finally:
        env.close()
    del np
    return rows


def main() -> None:
    import numpy as np
    import pandas as pd

    from crrl_mj.envs import ALL_SCENARIOS
    from crrl_mj.train.artifacts import shipped_driver_path

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--driver", default="", help="driver checkpoint (default: the shipped one)")
    p.add_argument("--encoder", default="", help="encoder for the driver (default: the one its file names)")
    p.add_argument("--expert", default="", choices=("yield_action", "safe"),
                   help="drive both egos with a scripted expert instead of a driver file: yield_action "
                   "(the lane follower + yield_action labels the drivers were cloned from) | safe "
                   "(crrl_mj.perception.expert.SafeExpert); simulator truth, no camera")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--scenarios", default=",".join(ALL_SCENARIOS))
    p.add_argument("--csv", default="", help="also write the per-episode rows here")
    p.add_argument("--seed-base", type=int, default=1000,
                   help="episode seeds are seed-base + i (default 1000, the reported figures; "
                   "use others, e.g. 2000, to choose between drivers without tuning on those)")
    args = p.parse_args()
    if args.episodes < 1 or args.steps < 1 or args.seed_base < 0:
        p.error(f"need --episodes >= 1, --steps >= 1, --seed-base >= 0; got {args.episodes}, "
                f"{args.steps}, {args.seed_base}")
    if args.expert and (args.driver or args.encoder):
        p.error("--expert drives without a driver file: drop --driver / --encoder")
    driver = f"expert:{args.expert}" if args.expert else (args.driver or str(shipped_driver_path()))
    seeds = [args.seed_base + i for i in range(args.episodes)]
    jobs = []
    for s in args.scenarios.split(","):
        half = (len(seeds) + 1) // 2
        jobs += [(s, seeds[:half]), (s, seeds[half:])]
    t0 = time.perf_counter()
    import multiprocessing

    with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(run_episodes, s, chunk, driver, args.steps, args.encoder, args.expert) for s, chunk in jobs if chunk]
        rows = [r for f in futures for r in f.result()]
    wall = time.perf_counter() - t0
    df = pd.DataFrame(rows)
    if args.csv:
        df.to_csv(args.csv, index=False)
    print(f"driver: {driver}{f' (encoder {args.encoder})' if args.encoder else ''}; {args.episodes} episodes x {args.steps} steps per scenario, both egos, "
          f"no recovery; wall {wall / 60:.1f} min with {args.workers} workers")
    print(f"{'scenario':<11} {'speed km/h':>10} {'dist med m':>10} {'dist mean':>9} {'stalled %':>9} "
          f"{'off-road %':>10} {'coll/ep':>7} {'contact/ep':>10} {'reward':>7}")
    for s, g in df.groupby("scenario", sort=False):
        print(f"{s:<11} {g.mean_speed_kmh.mean():>10.1f} {g.distance_m.median():>10.1f} {g.distance_m.mean():>9.1f} "
              f"{g.stalled_pct.mean():>9.1f} {g.off_road_pct.mean():>10.1f} {g.collisions.mean():>7.2f} "
              f"{g.contact_steps.mean():>10.2f} {g.reward.mean():>7.1f}")
    if "straight" in set(df.scenario):
        g = df[df.scenario == "straight"]
        ok = g.distance_m.median() >= 100 and g.off_road_pct.mean() <= 20
        print(f"bar on straight (median distance >= 100 m, off-road <= 20 %): {'met' if ok else 'NOT met'}")
        ok = g.distance_m.median() >= 120
        print(f"issue 13 bar on straight (median distance >= 120 m): {'met' if ok else 'NOT met'}")
    if "tjunction" in set(df.scenario):
        g = df[df.scenario == "tjunction"]
        ok = g.distance_m.median() >= 100 and g.off_road_pct.mean() <= 5
        print(f"issue 13 bar on tjunction (median distance >= 100 m, off-road <= 5 %): {'met' if ok else 'NOT met'}")
    del np


if __name__ == "__main__":
    main()
