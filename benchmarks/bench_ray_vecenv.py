"""Ray-hosted worlds vs the local vector env: env steps/s and the actor round trip (docs/cluster.md).

Run: ``python benchmarks/bench_ray_vecenv.py [--worlds 2] [--steps 100] [--npcs 30] [--pedestrians 10]
[--repeats 2]``

Each backend steps the same ``DrivingVecEnv`` configuration (``--worlds`` worlds of
tjunction, both segmentation cameras rendered, every frame encoded in the main process by the
shipped encoder, random actions) for ``--steps`` steps after 5 warm-up steps, interleaved over
``--repeats`` (medians):

- ``sync``: every world in this process;
- ``async``: Gymnasium ``AsyncVectorEnv``, one spawned process per world (frames encoded in
  the main process too, ``encode_in_workers=False``, so the three backends do the same work);
- ``ray``: :class:`crrl_mj.train.ray_vecenv.RayDrivingVecEnv`, one actor per world on
  ``ray.init(num_cpus=<worlds>)``.

It also prints the per-step overhead of the actor round trip: an empty remote call to every
actor (``ping``), and the Ray step time minus the async step time. Needs ``ray``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def _run(env, steps: int) -> float:
    import torch

    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        env.step(torch.rand((env.num_envs, 2), generator=gen) * 2 - 1)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(torch.rand((env.num_envs, 2), generator=gen) * 2 - 1)
    return (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--worlds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--npcs", type=int, default=30)
    ap.add_argument("--pedestrians", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()

    import ray

    from crrl_mj.train.policy import ObservationEncoder
    from crrl_mj.train.ray_vecenv import RayDrivingVecEnv
    from crrl_mj.train.vecenv import DrivingVecEnv

    ray.init(num_cpus=args.worlds, include_dashboard=False, log_to_driver=False)
    encoder = ObservationEncoder()
    common = dict(encoder=encoder, seed=0, max_steps=10_000, rollout_steps=None,
                  env_kwargs={"num_npcs": args.npcs, "num_pedestrians": args.pedestrians})
    scenarios = ["tjunction"] * args.worlds
    times: dict[str, list[float]] = {"sync": [], "async": [], "ray": []}
    pings: list[float] = []
    for _ in range(args.repeats):
        for name in times:
            if name == "ray":
                env = RayDrivingVecEnv(scenarios, **common)
            else:
                env = DrivingVecEnv(scenarios, vectorization=name, encode_in_workers=False, **common)
            try:
                times[name].append(_run(env, args.steps))
                if name == "ray":
                    env.vec.ping()
                    t0 = time.perf_counter()
                    for _ in range(200):
                        env.vec.ping()
                    pings.append((time.perf_counter() - t0) / 200)
            finally:
                env.close()
    ray.shutdown()
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{args.worlds} worlds (tjunction, {args.npcs} NPCs, {args.pedestrians} pedestrians, both cameras, "
          f"encoder in the main process), {args.steps} steps x {args.repeats} repeats, medians:")
    for name, t in med.items():
        print(f"  {name:<6} {args.worlds / t:7.1f} env steps/s  ({t * 1e3:6.1f} ms per vector step)")
    ping = statistics.median(pings)
    print(f"  actor round trip (empty call to all {args.worlds} actors): {ping * 1e3:.2f} ms per step")
    print(f"  ray step - async step: {(med['ray'] - med['async']) * 1e3:+.2f} ms per step")


if __name__ == "__main__":
    main()
