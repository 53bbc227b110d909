"""Physics and environment throughput per scenario, and scene build time.

    python benchmarks/bench_physics.py [--steps 1000]
    python benchmarks/bench_physics.py --steps 500 --camera-steps 100 --render   # issue 14 figures, ~2-3 min

Prints, for each scenario with 2 egos, 30 NPC cars and 10 pedestrians:
- scene build time (road + compose + compile), and env construction time;
- raw mj_step rate (simulated s per wall s) and control steps/s of the bare physics
  (5 substeps per 50 ms control step, no Python task logic);
- env.step() control steps/s with camera=False (physics + traffic + sensors + reward);
- env.step() control steps/s with both segmentation cameras (EGL);
- the ratio of env.step (camera=False) to bare mj_step CPU time per control step (issue 14
  target <= 2.0), for the fast traffic update and the reference one (``CRRL_TRAFFIC_FAST=0``).
``--render`` also prints, per scenario, CPU ms per segmentation frame of every render path /
cull mode and the share of pixels that differ from the exact ``mujoco.Renderer`` path (frames
every 10th step of a 400-step scripted drive, both cameras, medians).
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


def env_rate(name: str, steps: int, camera: bool, cpu: list | None = None) -> float:
    """Control steps per wall second of ``env.step`` (``cpu``: appends CPU s per step)."""
    env = envs.load(name, seed=0, camera=camera, max_steps=10_000, terminate_on=())
    ts = env.reset()
    drivers = pair_drivers(env)
    actions = []
    for _ in range(steps):  # pre-compute the driver's actions so only env.step is timed
        a = joint_action(drivers, ts.observation)
        actions.append(a)
        ts = env.step(a)
    env.reset()
    t, c = time.perf_counter(), time.process_time()
    for a in actions:
        env.step(a)
    rate = steps / (time.perf_counter() - t)
    if cpu is not None:
        cpu.append((time.process_time() - c) / steps)
    env.close()
    return rate


def step_ratio(name: str, steps: int) -> tuple[float, float, float, float]:
    """(bare CPU ms per control step, env.step CPU ms fast traffic, reference traffic, CPU ms of
    the obstacle sensor inside the fast env.step)."""
    out = []
    sensor_ms = float("nan")
    for fast in ("1", "0"):
        os.environ["CRRL_TRAFFIC_FAST"] = fast
        env = envs.load(name, seed=0, camera=False, max_steps=100_000, terminate_on=())
        ts = env.reset()
        drivers = pair_drivers(env)
        actions = []
        for _ in range(steps):
            a = joint_action(drivers, ts.observation)
            actions.append(a)
            ts = env.step(a)
        m, d = env.physics.model.ptr, env.physics.data.ptr
        sensor = env.task._obstacle_sensor
        measure, spent = sensor.measure, [0.0]

        def timed(*a, _measure=measure, _spent=spent, **kw):
            t0 = time.process_time()
            try:
                return _measure(*a, **kw)
            finally:
                _spent[0] += time.process_time() - t0

        sensor.measure = timed
        bare, step, obstacles = [], [], []
        for _ in range(3):  # interleaved, medians
            t = time.process_time()
            mujoco.mj_step(m, d, 5 * steps)
            bare.append((time.process_time() - t) / steps)
            env.reset()
            spent[0] = 0.0
            t = time.process_time()
            for a in actions:
                env.step(a)
            step.append((time.process_time() - t) / steps)
            obstacles.append(spent[0] / steps)
        out.append((float(np.median(bare)), float(np.median(step))))
        if fast == "1":
            sensor_ms = 1e3 * float(np.median(obstacles))
        env.close()
    os.environ.pop("CRRL_TRAFFIC_FAST", None)
    return 1e3 * out[0][0], 1e3 * out[0][1], 1e3 * out[1][1], sensor_ms


def render_check(name: str) -> None:
    from crrl_mj.envs.sensors import SegmentationCamera

    env = envs.load(name, seed=0, camera=False, max_steps=10_000, terminate_on=())
    ts = env.reset()
    m, d = env.physics.model.ptr, env.physics.data.ptr
    cams = tuple(c.camera_id for c in env.physics.fleet.cars)
    modes = {"renderer (exact)": {"render_path": "renderer"},
             "fast, cull=none": {"render_path": "fast", "cull": "none", "merge": False},
             "fast, cull=frustum": {"render_path": "fast", "cull": "frustum", "merge": False},
             "fast, frustum + merged (default)": {"render_path": "fast", "cull": "frustum", "merge": True},
             "fast, frustum+distance 80 m": {"render_path": "fast", "cull": "frustum+distance", "cull_distance_m": 80.0,
                                             "merge": False},
             "fast, frustum+size 0.5 px": {"render_path": "fast", "cull": "frustum+size", "merge": False}}
    r = {k: SegmentationCamera(m, cams, **v) for k, v in modes.items()}
    drivers = pair_drivers(env)
    times = {k: [] for k in r}
    diff = {k: [] for k in r}
    for step in range(400):
        ts = env.step(joint_action(drivers, ts.observation))
        if ts.last():
            ts = env.reset()
        if step % 10:
            continue
        ref = None
        for k, cam in r.items():  # interleaved per frame
            t = time.process_time()
            img = cam.render(d)
            times[k].append((time.process_time() - t) / len(cams))
            ref = img if ref is None else ref
            diff[k].append(max(float((a != b).any(-1).mean()) for a, b in zip(img, ref, strict=True)))
    base = float(np.median(times["renderer (exact)"]))
    for k in r:
        t = float(np.median(times[k]))
        print(f"  {name:<11} {k:<32} {1e3 * t:6.2f} ms/frame ({100 * (t / base - 1):+5.1f} %)  pixels changed: "
              f"mean {100 * np.mean(diff[k]):.3f} %, max {100 * np.max(diff[k]):.3f} %")
        r[k].close()
    env.close()


def _camera_worker(args: tuple[str, int, int]) -> tuple[float, float]:
    name, steps, seed = args
    os.environ.setdefault("LP_NUM_THREADS", "1")
    cpu: list[float] = []
    rate = env_rate(name, steps, camera=True, cpu=cpu)
    return rate, cpu[0]


def side_by_side(name: str, steps: int, procs: int = 2) -> tuple[float, float]:
    """(control steps/s summed over ``procs`` camera envs in parallel processes, CPU ms per control
    step of one process, mean over the processes)."""
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(procs) as pool:
        res = pool.map(_camera_worker, [(name, steps, s) for s in range(procs)])
    rates = [r for r, _ in res]
    cpu_ms = 1e3 * float(np.mean([c for _, c in res]))
    # each worker's own rate covers its timed loop; their sum is the side-by-side throughput
    return float(sum(rates)), cpu_ms


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=1000, help="control steps per measurement")
    p.add_argument("--camera-steps", type=int, default=200, help="control steps with cameras")
    p.add_argument("--render", action="store_true", help="also compare the render paths / cull modes")
    p.add_argument("--side-by-side", type=int, default=0, metavar="STEPS",
                   help="also run two camera envs (tjunction) in parallel processes for STEPS steps each")
    args = p.parse_args()
    load = os.getloadavg()
    print(f"machine: {os.cpu_count()} CPUs, load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1/5/15 min); "
          "CPU-time figures (process_time) below, wall rates depend on the load")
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
    print("physics-only env.step vs bare mj_step, CPU ms per control step (5 substeps), medians of 3 interleaved runs:")
    for name in envs.ALL_SCENARIOS:
        bare_ms, fast_ms, ref_ms, obst_ms = step_ratio(name, args.steps)
        print(f"  {name:<11} bare {bare_ms:.3f}  env.step {fast_ms:.3f} ({fast_ms / bare_ms:.2f}x, target <= 2.0x, "
              f"{1e3 / fast_ms:.0f} ctl/s)  reference traffic {ref_ms:.3f} ({ref_ms / bare_ms:.2f}x)  of which the "
              f"obstacle ray sensor {obst_ms:.3f} (without it {(fast_ms - obst_ms) / bare_ms:.2f}x)")
    if args.side_by_side:
        for path, merge in (("fast", "1"), ("fast", "0"), ("renderer", "0")):
            os.environ["CRRL_RENDER_PATH"], os.environ["CRRL_RENDER_MERGE"] = path, merge
            total, cpu_ms = side_by_side("tjunction", args.side_by_side)
            print(f"camera env (both cameras), two processes side by side, render path {path}"
                  f"{' + merged static meshes' if merge == '1' else ''}: {total:.0f} control steps/s wall in all "
                  f"(target >= 400); {cpu_ms:.2f} CPU ms per control step -> {2e3 / cpu_ms:.0f} control steps/s on "
                  "2 free cores")
        os.environ.pop("CRRL_RENDER_PATH", None)
        os.environ.pop("CRRL_RENDER_MERGE", None)
    if args.render:
        print("segmentation render paths, CPU per frame vs the exact path:")
        for name in envs.ALL_SCENARIOS:
            render_check(name)
    load = os.getloadavg()
    print(f"load average at the end {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}")


if __name__ == "__main__":
    main()
