"""Physics and environment throughput per scenario, and scene build time.

    python benchmarks/bench_physics.py [--steps 1000]
    python benchmarks/bench_physics.py --steps 500 --camera-steps 100 --render   # docs/performance.md figures, ~2-3 min
    python benchmarks/bench_physics.py --ratio-only --steps 500 --repeats 5      # env.step / mj_step only

Prints, for each scenario with 2 egos, 30 NPC cars and 10 pedestrians:
- scene build time (road + compose + compile), and env construction time;
- raw mj_step rate (simulated s per wall s) and control steps/s of the bare physics
  (5 substeps per 50 ms control step, no Python task logic);
- env.step() control steps/s with camera=False (physics + traffic + sensors + reward);
- env.step() control steps/s with both segmentation cameras (EGL);
- the ratio of env.step (camera=False) to bare mj_step CPU time per control step (target
  <= 2.0) on three paths, interleaved with the bare mj_step runs (same load): "after"
  (the defaults), "before" (``CRRL_STEP_FAST=0``: the reference forms of the step's fast
  paths) and "reference traffic" (also ``CRRL_TRAFFIC_FAST=0``); the paths are first checked
  to give the same observations and rewards over the timed drive; then a per-stage CPU
  breakdown (traffic, actuation, substeps, collision sensor, lane query, obstacle rays,
  proximity, observation assembly) of "after" and "before".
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


#: The physics-only env.step paths compared by ``step_ratio`` (environment variables set while
#: each env is built): "after" = the defaults; "before" = ``CRRL_STEP_FAST=0``, the reference forms
#: of the step's fast paths (obstacle mocap velocities, shared ego read-outs,
#: observation assembly); "reference traffic" also ``CRRL_TRAFFIC_FAST=0`` (the
#: per-agent traffic update). All three give the same observations and rewards (checked here).
STEP_PATHS = {"after": {"CRRL_STEP_FAST": "1", "CRRL_TRAFFIC_FAST": "1"},
              "before": {"CRRL_STEP_FAST": "0", "CRRL_TRAFFIC_FAST": "1"},
              "reference traffic": {"CRRL_STEP_FAST": "0", "CRRL_TRAFFIC_FAST": "0"}}
#: (label, object attribute path, method) timed by the per-stage breakdown; indented = inside the one above
STAGES = (("before_step", "task", "before_step"), ("  traffic", "task.traffic", "step"),
          ("  actuate", "physics.fleet", "actuate"), ("physics.step", "physics", "step"),
          ("  collision sensor", "physics.collisions", "accumulate"), ("after_step", "task", "after_step"),
          ("  lane query", "physics.lanes", "query"), ("get_reward", "task", "get_reward"),
          ("get_observation", "task", "get_observation"), ("  obstacle rays", "task._obstacle_sensor", "measure"),
          ("  proximity", "task._proximity_sensor", "measure"))


def _build(name: str, path: str):
    saved = {k: os.environ.get(k) for k in STEP_PATHS[path]}
    os.environ.update(STEP_PATHS[path])
    try:
        return envs.load(name, seed=0, camera=False, max_steps=100_000, terminate_on=())
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _instrument(env) -> dict:
    """Wrap the ``STAGES`` methods of one env with CPU-time accumulators; returns them."""
    spent = {}
    for label, owner, attr in STAGES:
        obj = env
        for part in owner.split("."):
            obj = getattr(obj, part)
        f = getattr(obj, attr)
        spent[label] = 0.0

        def timed(*a, _f=f, _label=label, **kw):
            t0 = time.process_time()
            try:
                return _f(*a, **kw)
            finally:
                spent[_label] += time.process_time() - t0

        setattr(obj, attr, timed)
    return spent


def step_ratio(name: str, steps: int, repeats: int = 5) -> dict:
    """CPU ms per control step of bare ``mj_step`` (5 substeps) and of ``env.step`` on every
    ``STEP_PATHS`` path (same actions; bare and the paths interleaved, ``repeats`` rounds,
    medians), plus each path's per-stage breakdown from one instrumented pass."""
    src = _build(name, "after")
    ts = src.reset()
    drivers = pair_drivers(src)
    actions = []
    for _ in range(steps):  # the scripted drive's actions, replayed on every path
        a = joint_action(drivers, ts.observation)
        actions.append(a)
        ts = src.step(a)
    src.close()
    built = {path: _build(name, path) for path in STEP_PATHS}
    # the paths give the same observations and rewards
    first = {path: env.reset() for path, env in built.items()}
    for i, a in enumerate(actions):
        out = {path: env.step(a) for path, env in built.items()}
        ref = out["after"]
        for path, t in out.items():
            np.testing.assert_array_equal(t.reward, ref.reward, err_msg=f"{name} {path} step {i} reward")
            for key, value in ref.observation.items():
                np.testing.assert_array_equal(t.observation[key], value, err_msg=f"{name} {path} step {i} {key}")
    del first
    m, d = built["after"].physics.model.ptr, built["after"].physics.data.ptr
    times = {"bare": [], **{path: [] for path in built}}
    for _ in range(repeats):
        t = time.process_time()
        mujoco.mj_step(m, d, 5 * steps)
        times["bare"].append((time.process_time() - t) / steps)
        for path, env in built.items():
            env.reset()
            t = time.process_time()
            for a in actions:
                env.step(a)
            times[path].append((time.process_time() - t) / steps)
    result = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    stages = {}
    for path, env in built.items():
        env.reset()
        spent = _instrument(env)
        t = time.process_time()
        for a in actions:
            env.step(a)
        total = (time.process_time() - t) / steps
        stages[path] = {"instrumented total": 1e3 * total, **{k: 1e3 * v / steps for k, v in spent.items()}}
        env.close()
    result["stages"] = stages
    return result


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
    os.environ.setdefault("LP_NUM_THREADS", "0")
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
    p.add_argument("--repeats", type=int, default=5, help="interleaved rounds of the env.step / mj_step ratio")
    p.add_argument("--ratio-only", action="store_true",
                   help="only the physics-only env.step / mj_step ratio and its breakdown (no build / camera rates)")
    p.add_argument("--render", action="store_true", help="also compare the render paths / cull modes")
    p.add_argument("--side-by-side", type=int, default=0, metavar="STEPS",
                   help="also run two camera envs (tjunction) in parallel processes for STEPS steps each")
    args = p.parse_args()
    load = os.getloadavg()
    print(f"machine: {os.cpu_count()} CPUs, load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1/5/15 min); "
          "CPU-time figures (process_time) below, wall rates depend on the load")
    if not args.ratio_only:
        print(f"{'scenario':<11} {'build s':>8} {'env s':>6} {'sim s/s':>8} {'bare ctl/s':>10} "
              f"{'env ctl/s':>10} {'env+cam ctl/s':>13}")
    for name in () if args.ratio_only else envs.ALL_SCENARIOS:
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
    print(f"physics-only env.step vs bare mj_step, CPU ms per control step (5 substeps), {args.repeats} interleaved "
          f"rounds of {args.steps} steps, medians (target: env.step <= 2.0x bare, >= 2,500 control steps/s on "
          "tjunction); 'before' = CRRL_STEP_FAST=0, 'after' = the defaults, same actions, same observations:")
    breakdowns = {}
    for name in envs.ALL_SCENARIOS:
        r = step_ratio(name, args.steps, args.repeats)
        bare = r["bare"]
        print(f"  {name:<11} bare mj_step {bare:.3f} ms ({1e3 / bare:,.0f} ctl/s)")
        for path in STEP_PATHS:
            ms = r[path]
            print(f"  {'':<11} {path:<18} env.step {ms:.3f} ms ({1e3 / ms:,.0f} ctl/s)  {ms / bare:.2f}x bare")
        breakdowns[name] = r["stages"]
    print("per-stage breakdown, CPU ms per control step (one instrumented pass per path; indented stages are "
          "inside the one above):")
    paths = list(STEP_PATHS)
    print(f"  {'stage':<22}" + "".join(f"{name[:10] + ' ' + p[:6]:>19}" for name in envs.ALL_SCENARIOS
                                          for p in ("after", "before")))
    labels = ["instrumented total"] + [label for label, _, _ in STAGES]
    for label in labels:
        print(f"  {label:<22}" + "".join(f"{breakdowns[name][p][label]:19.3f}" for name in envs.ALL_SCENARIOS
                                         for p in paths[:2]))
    if args.side_by_side and not args.ratio_only:
        for path, merge in (("fast", "1"), ("fast", "0"), ("renderer", "0")):
            os.environ["CRRL_RENDER_PATH"], os.environ["CRRL_RENDER_MERGE"] = path, merge
            total, cpu_ms = side_by_side("tjunction", args.side_by_side)
            print(f"camera env (both cameras), two processes side by side, render path {path}"
                  f"{' + merged static meshes' if merge == '1' else ''}: {total:.0f} control steps/s wall in all "
                  f"(target >= 400); {cpu_ms:.2f} CPU ms per control step -> {2e3 / cpu_ms:.0f} control steps/s on "
                  "2 free cores")
        os.environ.pop("CRRL_RENDER_PATH", None)
        os.environ.pop("CRRL_RENDER_MERGE", None)
    if args.render and not args.ratio_only:
        print("segmentation render paths, CPU per frame vs the exact path:")
        for name in envs.ALL_SCENARIOS:
            render_check(name)
    load = os.getloadavg()
    print(f"load average at the end {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}")


if __name__ == "__main__":
    main()
