"""Physics and environment throughput per scenario, and scene build time.

    python benchmarks/bench_physics.py [--steps 1000]

Prints, for each scenario with 2 egos, 30 NPC cars and 10 pedestrians:
- scene build time (road + compose + compile), and env construction time;
- raw mj_step rate (simulated s per wall s) and control steps/s of the bare physics
  (5 substeps per 50 ms control step, no Python task logic);
- env.step() control steps/s with camera=False (physics + traffic + sensors + reward);
- env.step() control steps/s with both segmentation cameras (EGL).
Single process, one core.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported (import sorting moves it up)

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import crrl_mj.envs as envs  # noqa: E402
from crrl_mj.assets.roads import build_road  # noqa: E402
from crrl_mj.assets.scene import compose  # noqa: E402
from crrl_mj.envs.drivers import joint_action, pair_drivers  # noqa: E402


def env_rate(name: str, steps: int, camera: bool) -> float:
    env = envs.load(name, seed=0, camera=camera, max_steps=10_000, terminate_on=())
    ts = env.reset()
    drivers = pair_drivers(env)
    actions = []
    for _ in range(steps):  # pre-compute the driver's actions so only env.step is timed
        a = joint_action(drivers, ts.observation)
        actions.append(a)
        ts = env.step(a)
    env.reset()
    t = time.perf_counter()
    for a in actions:
        env.step(a)
    rate = steps / (time.perf_counter() - t)
    env.close()
    return rate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1000, help="control steps per measurement")
    p.add_argument("--camera-steps", type=int, default=200, help="control steps with cameras")
    args = p.parse_args()
    print(f"{'scenario':<11} {'build s':>8} {'env s':>6} {'sim s/s':>8} {'bare ctl/s':>10} "
          f"{'env ctl/s':>10} {'env+cam ctl/s':>13}")
    for name in envs.ALL_SCENARIOS:
        t = time.perf_counter()
        model, _ = compose(build_road(name, 0))
        build = time.perf_counter() - t
        t = time.perf_counter()
        env = envs.load(name, seed=0, camera=False)
        env_build = time.perf_counter() - t
        env.reset()
        for _ in range(40):
            env.step(np.array([[0.0, 1.0], [0.0, 1.0]]))
        m, d = env.physics.model.ptr, env.physics.data.ptr
        n = args.steps * 5
        t = time.perf_counter()
        mujoco.mj_step(m, d, n)
        wall = time.perf_counter() - t
        sim_rate = n * m.opt.timestep / wall
        bare = args.steps / wall
        rate = env_rate(name, args.steps, camera=False)
        cam = env_rate(name, args.camera_steps, camera=True)
        print(f"{name:<11} {build:8.3f} {env_build:6.2f} {sim_rate:8.1f} {bare:10.0f} {rate:10.0f} {cam:13.0f}")


if __name__ == "__main__":
    main()
