"""End-to-end training throughput, per-stage breakdown and peak memory (docs/performance.md).

Run: ``python benchmarks/bench_train.py [--worlds 2] [--worlds-per-process 1] [--iterations 2] [--steps 500]
[--model M.npz] [--paths fast,int8,exact] [--quick] [--encoder-error]``

Measures the causal-training loop as ``python -m crrl_mj.train`` runs it: ``--worlds`` worker
processes rendering both segmentation cameras and encoding their frames, V1 on the frozen
pretrained policy, V2 learning with the recovery arbiter (risk-ranked with ``--model``,
heuristic cycling without), the causal reward, MCAP telemetry, and PPO updates (7 epochs).

For each inference path in ``--paths`` (run interleaved, A/B/A/B over ``--repeats``; medians):

- ``exact``: ``mujoco.Renderer`` segmentation, float32 NCHW encoder, reference traffic update,
  the reference forms of the physics step's bookkeeping (``CRRL_STEP_FAST=0``, same numbers);
- ``fast``: the defaults (culled low-level rendering with the merged static meshes,
  channels-last encoder at ``auto`` precision: ``mixed`` on a CPU with native bfloat16, else
  ``int8fc``, fast traffic);
- ``mixed`` / ``int8fc``: ``fast`` with that encoder precision (whatever the CPU);
- ``fast32``: ``fast`` with the exact float32 encoder;
- ``serial``: ``fast`` with the trainer's serial rollout loop (``Trainer.overlap_rollout =
  False``; the same numbers, see ``Trainer._overlapped_rollout``);
- ``prev``: the defaults before the mixed encoder and the overlapped rollout (``fast32`` with the PPO update on
  torch's thread count, ``CRRL_UPDATE_THREADS=0``, and the serial rollout);
- ``nomerge``: ``fast`` with one draw per static primitive (``CRRL_RENDER_MERGE=0``);
- ``bf16``: ``fast`` with the whole encoder in bfloat16 (approximate, opt-in);
- ``int8``: ``fast`` with dynamic int8 Linear layers in the encoder (approximate, opt-in);

it prints env steps/s (world steps per wall second, PPO updates included), the CPU time all
processes spent per env step (main + workers, from /proc: the figure that does not depend on
what else runs on the machine) and the rate that CPU time allows on two free cores, the
per-stage CPU breakdown per env step (physics, render, encode, recovery + causal reward,
MCAP, policy, PPO, IPC; the first five measured in one process on the same configuration,
policy/PPO in the main process of the training run, IPC as the AsyncVectorEnv round trip of
no-op worlds with the same spaces), the critical-path rate (the worlds step in parallel, then
wait for the main process's actions and PPO update: their sum per step of all worlds bounds the
wall rate on 2 free cores, which the total-CPU rate does not see), and the projected wall time of ``preset=paper``
(2,000 episodes x 500 steps = 1 M env steps). ``--quick`` skips the pretraining-configuration
run and the arbiter overhead; ``--encoder-error`` also prints the int8 / channels-last encoder
and bf16 encoder error against the exact path (latent and the shipped driver's actions, 600
rendered frames).
Uses the shipped encoder/driver when present, else random weights (same cost).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

_FAST = {"CRRL_RENDER_PATH": "fast", "CRRL_ENCODER_CHANNELS_LAST": "1", "CRRL_ENCODER_PRECISION": "auto",
         "CRRL_TRAFFIC_FAST": "1", "CRRL_STEP_FAST": "1", "CRRL_RENDER_MERGE": "1", "CRRL_UPDATE_THREADS": "1",
         "CRRL_BENCH_OVERLAP": "1"}
PATHS = {
    "exact": dict(_FAST, CRRL_RENDER_PATH="renderer", CRRL_ENCODER_CHANNELS_LAST="0", CRRL_ENCODER_PRECISION="fp32",
                  CRRL_TRAFFIC_FAST="0", CRRL_STEP_FAST="0", CRRL_RENDER_MERGE="0"),
    "fast": dict(_FAST),
    "fast32": dict(_FAST, CRRL_ENCODER_PRECISION="fp32"),
    "mixed": dict(_FAST, CRRL_ENCODER_PRECISION="mixed"),
    "int8fc": dict(_FAST, CRRL_ENCODER_PRECISION="int8fc"),
    "serial": dict(_FAST, CRRL_BENCH_OVERLAP="0"),
    "prev": dict(_FAST, CRRL_ENCODER_PRECISION="fp32", CRRL_UPDATE_THREADS="0", CRRL_BENCH_OVERLAP="0"),
    "nomerge": dict(_FAST, CRRL_RENDER_MERGE="0"),
    "bf16": dict(_FAST, CRRL_ENCODER_PRECISION="bf16"),
    "int8": dict(_FAST, CRRL_ENCODER_PRECISION="int8"),
}
PAPER_STEPS = 2000 * 500
_TICK = os.sysconf("SC_CLK_TCK")


def use_path(name: str) -> None:
    """Select an inference path through the environment variables the workers inherit."""
    os.environ.update(PATHS[name])


def vm_hwm_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (its threads included)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / _TICK
    except (OSError, IndexError, ValueError):
        return 0.0


def _encoder():
    from crrl_mj.perception import Encoder, FrozenEncoder, VAEConfig
    from crrl_mj.train import artifacts
    from crrl_mj.train.policy import ObservationEncoder

    enc_path = artifacts.shipped_encoder_path(check=False)
    return ObservationEncoder(enc_path if enc_path.is_file() else FrozenEncoder(Encoder(VAEConfig())))


def _env_kwargs(args, pretrain: bool) -> dict:
    if pretrain:
        return {"terminate_on": ("collision", "lane", "stall", "overspeed"), "reward": "pretrain"}
    kw = {"terminate_on": (), "reward": "causal", "recovery": ("none", "causal" if args.model else "heuristic")}
    if args.model:
        kw["risk_model"] = args.model
    return kw


def build(args, tmp: Path, *, pretrain: bool):
    import torch

    from crrl_mj.train import artifacts
    from crrl_mj.train.policy import DrivingPolicy
    from crrl_mj.train.trainer import Trainer, default_train_cfg
    from crrl_mj.train.vecenv import DrivingVecEnv

    encoder = _encoder()
    drv = artifacts.shipped_driver_path(check=False)
    other = None
    if not pretrain and drv.is_file():
        other = DrivingPolicy.load(drv, encoder)
    env = DrivingVecEnv(["tjunction"] * args.worlds, learners=("v1", "v2") if pretrain else ("v2",),
                        encoder=encoder, other_policy=other, max_steps=args.steps, rollout_steps=args.steps,
                        env_kwargs=_env_kwargs(args, pretrain),
                        telemetry_dir=None if pretrain else tempfile.mkdtemp(prefix="mcap_", dir=tmp),
                        vectorization="async", encode_in_workers=args.encode == "workers",
                        worlds_per_process=args.worlds_per_process)
    cfg = default_train_cfg(stage="pretrain" if pretrain else "causal", num_steps_per_env=args.steps)
    torch.set_num_threads(2)
    trainer = Trainer(env, cfg, None, tensorboard=False)
    trainer.overlap_rollout = os.environ.get("CRRL_BENCH_OVERLAP", "1") == "1"
    return env, trainer


class _Clock:
    """Adds the CPU time of calls to ``obj.name`` to ``self.s``."""

    def __init__(self, obj, name: str, skip=None) -> None:
        self.s, self.calls, self.active = 0.0, 0, False
        fn = getattr(obj, name)

        def timed(*a, **kw):
            if skip is not None and skip():
                return fn(*a, **kw)
            t = time.process_time()
            self.active = True
            try:
                return fn(*a, **kw)
            finally:
                self.active = False
                self.s += time.process_time() - t
                self.calls += 1

        setattr(obj, name, timed)


def _wrap_finish(env, clock: list[float]) -> None:
    """Add the CPU of the functions ``env.step_wait_deferred`` returns to ``clock[0]``."""
    wait = env.step_wait_deferred

    def timed_wait():
        obs, finish = wait()

        def timed_finish():
            t = time.process_time()
            try:
                return finish()
            finally:
                clock[0] += time.process_time() - t

        return obs, timed_finish

    env.step_wait_deferred = timed_wait


def measure(args, tmp: Path, *, pretrain: bool) -> dict[str, float]:
    env, trainer = build(args, tmp, pretrain=pretrain)
    try:
        trainer.iterate()  # warm-up (first frames, allocator)
        alg = trainer.alg
        ppo = _Clock(alg, "update")  # CPU of the update (main process, all its threads)
        overlap = trainer._can_overlap()
        deferred, finish = [], [0.0]
        if overlap:  # PPO.act is split there: the forwards of the rollout (not of the update)
            policy = [_Clock(alg.actor, "forward", lambda: ppo.active)]
            critic = _Clock(alg.critic, "forward", lambda: ppo.active)
            policy.append(critic)
            # what runs while the worlds step (Trainer._overlapped_rollout)
            deferred = [critic, _Clock(alg, "process_env_step")]
            _wrap_finish(env, finish)
        else:
            policy = [_Clock(alg, "act")]
        if env.other_policy is not None:
            policy.append(_Clock(env.other_policy, "act_obs"))
        pids = [os.getpid()] + [p.pid for p in getattr(env.vec, "processes", [])]
        cpu0 = [cpu_s(p) for p in pids]
        t0 = time.perf_counter()
        collect = update = 0.0
        for _ in range(args.iterations):
            s = trainer.iterate()
            collect += s["collect_s"]
            update += s["update_s"]
        wall = time.perf_counter() - t0
        used = [cpu_s(p) - c for p, c in zip(pids, cpu0, strict=True)]
        cpu = sum(used)
        steps = args.iterations * args.steps * env.num_worlds
        mem = sum(vm_hwm_kib(p) for p in pids) / 2**20
        return {"steps_per_s": steps / wall, "cpu_ms_per_step": 1e3 * cpu / steps,
                "main_cpu_ms_per_step": 1e3 * used[0] / steps,
                "world_cpu_ms_per_step": 1e3 * sum(used[1:]) / steps,
                "collect_share": collect / wall, "update_s_per_it": update / args.iterations,
                "ppo_ms_per_step": 1e3 * ppo.s / steps, "ppo_wall_ms_per_step": 1e3 * update / steps,
                "policy_ms_per_step": 1e3 * sum(c.s for c in policy) / steps,
                "overlapped_ms_per_step": 1e3 * (sum(c.s for c in deferred) + finish[0]) / steps,
                "peak_gib": mem, "samples_per_s": steps * len(env.learner_idx) / wall}
    finally:
        env.close()


def stage_breakdown(args, tmp: Path, steps: int) -> dict[str, float]:
    """CPU ms per env step of the world-side stages, in this process: one world, or with
    ``--worlds-per-process K`` a :class:`~crrl_mj.train.world_group.WorldGroup` of K worlds
    (their frames encoded in one batch, as in a grouped worker)."""
    import numpy as np
    import torch

    from crrl_mj.train.gym_env import DrivingGymEnv
    from crrl_mj.train.world_group import WorldGroup

    torch.set_num_threads(1)  # as in a worker
    enc = _encoder()
    kw = dict(_env_kwargs(args, False), scenario="tjunction", max_steps=10_000,
              latent_encoder=str(enc.path) if enc.path else None, latent_options=enc.options)
    k = args.worlds_per_process  # validated in main()
    paths = [tmp / f"breakdown_{time.monotonic_ns()}_{w}.mcap" for w in range(k)]
    if k == 1:
        group = None
        worlds = [DrivingGymEnv(seed=0, telemetry=str(paths[0]), **kw)]
        encoder = worlds[0]._latent
    else:
        group = WorldGroup([dict(kw, seed=w, telemetry=str(paths[w])) for w in range(k)])
        worlds, encoder = group.worlds, group._encoder
    try:
        for w, env in enumerate(worlds):
            env.reset(seed=w)
        names = ("render", "base", "telemetry", "gym", "override")
        clocks = {n: [] for n in names}
        for env in worlds:
            base = env._base
            clocks["render"].append(_Clock(base.task.camera, "render"))
            clocks["base"].append(_Clock(base, "step"))
            clocks["telemetry"].append(_Clock(env.telemetry, "step"))
            clocks["gym"].append(_Clock(env, "step"))
            if env._override is not None:
                clocks["override"].append(_Clock(env._override, "step"))
        encode = _Clock(encoder, "latents")
        rng = np.random.default_rng(0)
        for _ in range(steps):
            a = np.stack([np.column_stack([rng.uniform(-0.2, 0.2, 2), rng.uniform(0.3, 1.0, 2)]) for _ in worlds])
            if group is None:
                worlds[0].step(a[0])
            else:
                group.step(a)
        n = steps * len(worlds)
        c = {key: sum(x.s for x in v) * 1e3 / n for key, v in clocks.items()}
        c["encode"] = encode.s * 1e3 / n
        below_tel = c["override"] if clocks["override"] else c["base"]
        gym_own = c["gym"] - (c["encode"] if group is None else 0.0)  # a lone world encodes inside its step
        return {"physics": c["base"] - c["render"], "render": c["render"], "encode": c["encode"],
                "recovery+reward": (gym_own - c["telemetry"]) + (below_tel - c["base"]),
                "mcap": c["telemetry"] - below_tel}
    finally:
        (group if group is not None else worlds[0]).close()


class _NoopWorld:
    """A world with the training spaces that does nothing: the IPC round trip alone."""

    def __new__(cls):
        import gymnasium as gym
        import numpy as np

        from crrl_mj.train.gym_env import DrivingGymEnv

        class Noop(gym.Env):
            def __init__(self):
                self.observation_space, self.action_space = DrivingGymEnv.spaces(True, latent=True)
                self._obs = self.observation_space.sample()

            def reset(self, *, seed=None, options=None):
                return self._obs, {}

            def step(self, action):
                info = {"rewards": np.zeros(2), "executed": np.zeros((2, 2), np.float32),
                        "recovering": np.zeros(2, bool), "speed_kmh": np.zeros(2), "diverged": False,
                        "failed": np.zeros(2, bool)}
                return self._obs, 0.0, False, False, info

        return Noop()


def ipc_ms(worlds: int, steps: int = 300) -> float:
    """CPU ms (main + worker processes, from /proc) per env step of an AsyncVectorEnv round trip
    with no-op worlds that have the training spaces: the inter-process copies and wake-ups."""
    import numpy as np
    from gymnasium.vector import AsyncVectorEnv, AutoresetMode

    vec = AsyncVectorEnv([_NoopWorld] * worlds, shared_memory=True, context="spawn",
                         autoreset_mode=AutoresetMode.SAME_STEP)
    try:
        vec.reset(seed=0)
        a = np.zeros((worlds, 2, 2), np.float32)
        for _ in range(20):
            vec.step(a)
        pids = [os.getpid()] + [p.pid for p in vec.processes]
        cpu0 = [cpu_s(p) for p in pids]
        for _ in range(steps):
            vec.step(a)
        return 1e3 * sum(cpu_s(p) - c for p, c in zip(pids, cpu0, strict=True)) / steps / worlds
    finally:
        vec.close()


def overhead(args) -> tuple[float, float]:
    """ms per DrivingGymEnv step without and with arbiter + causal reward (camera on)."""
    import numpy as np

    from crrl_mj.train.gym_env import DrivingGymEnv

    out = []
    for kw in ({"reward": "pretrain", "recovery": "none"},
               {"reward": "causal", "recovery": ("heuristic", "causal" if args.model else "heuristic"),
                "risk_model": args.model or None}):
        env = DrivingGymEnv("tjunction", seed=0, terminate_on=(), **kw)
        env.reset(seed=0)
        a = np.zeros((2, 2))  # standing still: the stall trigger keeps the arbiter busy
        for _ in range(60):
            env.step(a)
        t0 = time.perf_counter()
        for _ in range(200):
            env.step(a)
        out.append((time.perf_counter() - t0) / 200 * 1e3)
        env.close()
    return out[0], out[1]


def encoder_error(per_scenario: int = 200) -> None:
    """Latent / action error of the encoder options against the exact float32 NCHW path."""
    import numpy as np
    import torch

    import crrl_mj.envs as envs
    from crrl_mj.envs.drivers import joint_action, pair_drivers
    from crrl_mj.train import artifacts
    from crrl_mj.train.policy import DrivingPolicy, ObservationEncoder

    torch.set_num_threads(1)
    frames, navs = [], []
    for name in envs.ALL_SCENARIOS:
        env = envs.load(name, seed=0, max_steps=100_000, terminate_on=())
        ts, drivers, k = env.reset(), pair_drivers(env), 0
        while len(frames) < per_scenario * (1 + envs.ALL_SCENARIOS.index(name)):
            ts = env.step(joint_action(drivers, ts.observation))
            k += 1
            if ts.last():
                ts = env.reset()
            if k % 2 == 0:
                for v in ("v1", "v2"):
                    frames.append(ts.observation[f"{v}/segmentation"])
                    navs.append(ts.observation[f"{v}/nav"])
        env.close()
    fr, nav = np.stack(frames), torch.from_numpy(np.stack(navs).astype(np.float32))
    from crrl_mj.train.policy import auto_precision

    auto = auto_precision()
    variants = {"exact": ("fp32", False), "channels_last": ("fp32", True),
                **{(f"{pr} (auto)" if pr == auto else pr): (pr, True) for pr in ("mixed", "int8fc", "bf16", "int8")}}
    encs = {k: ObservationEncoder(None, precision=pr, channels_last=c) for k, (pr, c) in variants.items()}
    drv = artifacts.shipped_driver_path(check=False)
    policy = DrivingPolicy.load(drv, encs["exact"]) if drv.is_file() else None
    z = {k: e.latents(fr).numpy() for k, e in encs.items()}
    print(f"encoder options vs the exact path on {len(fr)} rendered frames (3 scenarios):")
    for k, e in encs.items():
        d = z[k] - z["exact"]
        line = (f"  {k:<19} latent max |err| {np.abs(d).max():.2e}, mean {np.abs(d).mean():.2e}, "
                f"relative {np.linalg.norm(d) / np.linalg.norm(z['exact']):.2e}")
        if policy is not None:
            act = {n: np.clip(policy.act_obs(torch.cat([torch.from_numpy(z[n]), nav], 1)).numpy(), -1, 1)
                   for n in ("exact", k)}
            da = np.abs(act[k] - act["exact"])
            line += f"; driver action max |diff| {da.max():.4f}, mean {da.mean():.5f}"
        times = {}
        for batch in (2, 4):
            ts = []
            for _ in range(40):
                t = time.process_time()
                e.latents(fr[:batch])
                ts.append(time.process_time() - t)
            times[batch] = 1e3 * float(np.median(ts)) / batch
        print(line + f"; {times[2]:.2f} / {times[4]:.2f} ms CPU per frame at batch 2 / 4")


def main() -> None:
    import numpy as np

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worlds", type=int, default=2)
    p.add_argument("--worlds-per-process", type=int, default=1,
                   help="worlds per worker process (must divide --worlds; `worlds_per_process` of the training "
                        "CLI): e.g. --worlds 4 --worlds-per-process 2 = 2 processes, each encoding 4 frames per call")
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--steps", type=int, default=500,
                   help="steps per world per iteration (500: the training default, one episode per world per "
                        "PPO update; fewer steps overweight the iteration-boundary resets)")
    p.add_argument("--model", default="", help="fitted causal model (.npz) for risk-ranked recovery")
    p.add_argument("--paths", default="fast", help=f"comma-separated inference paths from {list(PATHS)}")
    p.add_argument("--repeats", type=int, default=1, help="interleaved end-to-end runs per path")
    p.add_argument("--breakdown-steps", type=int, default=300)
    p.add_argument("--quick", action="store_true", help="skip the pretraining run and the arbiter overhead")
    p.add_argument("--encoder-error", action="store_true")
    p.add_argument("--encode", choices=("workers", "main"), default="workers",
                   help="where the frames are encoded: in each world process (default, batch 2) or all worlds' "
                        "frames in one batch in the main process (the world-side breakdown then has no encode)")
    args = p.parse_args()
    paths = [s for s in args.paths.split(",") if s]
    bad = [s for s in paths if s not in PATHS]
    if bad or not paths:
        p.error(f"unknown --paths {bad or args.paths!r}; allowed: {', '.join(PATHS)}")
    load0 = os.getloadavg()
    print(f"machine: {os.cpu_count()} CPUs, load average at start {load0[0]:.1f} / {load0[1]:.1f} / {load0[2]:.1f} "
          "(1/5/15 min); wall rates depend on it, the CPU-time projections much less", flush=True)
    from crrl_mj.train.policy import auto_precision, cpu_has_native_bf16

    print(f"CPU: native bfloat16 {'yes' if cpu_has_native_bf16() else 'no'} -> encoder precision auto = "
          f"{auto_precision()}", flush=True)
    if args.encoder_error:
        use_path("fast")
        encoder_error()
    if args.worlds_per_process < 1 or args.worlds % args.worlds_per_process:
        p.error(f"--worlds-per-process {args.worlds_per_process} must be >= 1 and divide --worlds {args.worlds}")
    # a group's round trip costs what one world's does (a few more bytes): per env step, 1/K of it
    ipc = ipc_ms(args.worlds // args.worlds_per_process) / args.worlds_per_process
    with tempfile.TemporaryDirectory() as tmp:
        runs: dict[str, list[dict]] = {k: [] for k in paths}
        stages: dict[str, dict] = {}
        for _ in range(args.repeats):
            for name in paths:  # interleaved A/B
                use_path(name)
                runs[name].append(measure(args, Path(tmp), pretrain=False))
                r = runs[name][-1]
                print(f"  run [{name}]: {r['steps_per_s']:.1f} env steps/s wall, {r['cpu_ms_per_step']:.2f} CPU ms "
                      "per env step", flush=True)
        for name in paths:
            use_path(name)
            stages[name] = stage_breakdown(args, Path(tmp), args.breakdown_steps)
        pre = None
        if not args.quick:
            use_path(paths[0])
            pre = measure(args, Path(tmp), pretrain=True)
    for name in paths:
        med = {k: float(np.median([r[k] for r in runs[name]])) for k in runs[name][0]}
        st = dict(stages[name], policy=med["policy_ms_per_step"], PPO=med["ppo_ms_per_step"], IPC=ipc)
        total = sum(st.values())
        hours = PAPER_STEPS / med["steps_per_s"] / 3600
        free = 2e3 / med["cpu_ms_per_step"]
        procs = f", {args.worlds_per_process} per process" if args.worlds_per_process > 1 else ""
        print(f"[{name}] causal training ({args.worlds} worlds{procs}, V2 learns, V1 frozen policy, recovery + MCAP): "
              f"{med['steps_per_s']:.1f} env steps/s wall (target >= 150); CPU {med['cpu_ms_per_step']:.2f} ms per "
              f"env step over all processes ({med['main_cpu_ms_per_step']:.2f} in the main process) -> {free:.0f} "
              f"env steps/s on 2 free cores; PPO update "
              f"{med['update_s_per_it']:.2f} s/iteration of {args.steps * args.worlds} samples, peak memory "
              f"{med['peak_gib']:.2f} GiB (target <= 4)")
        print(f"[{name}] per env step, CPU ms: " + ", ".join(f"{k} {v:.2f}" for k, v in st.items())
              + f"; sum {total:.2f} vs {med['cpu_ms_per_step']:.2f} measured over all processes (world stages in one "
              f"process, policy/PPO in the training run's main process, IPC: CPU of a no-op round trip; PPO wall "
              f"{med['ppo_wall_ms_per_step']:.2f})")
        # the worlds step in parallel and then wait while the main process computes the next
        # actions (and, once per iteration, the PPO update on its 2 threads): those two phases
        # add up per step of all worlds, so the rate is bounded by their sum, not by total CPU
        # with the overlapped rollout, the main process's work that runs while the worlds step
        # (critic values, the previous step's bookkeeping) leaves the critical path but shares
        # the 2 cores with the worlds: half of it is added to their phase
        W = args.worlds
        world_phase = med["world_cpu_ms_per_step"] * max(1.0, W / 2)  # ms per step of all worlds
        main_phase = W * (med["main_cpu_ms_per_step"] - med["ppo_ms_per_step"] + med["ppo_wall_ms_per_step"])
        hidden = W * med["overlapped_ms_per_step"]
        crit = 1e3 * W / (world_phase + hidden / 2 + main_phase - hidden)
        print(f"[{name}] critical path on 2 free cores: worlds {world_phase:.2f} ms (in parallel) + main process "
              f"{main_phase:.2f} ms (actions, bookkeeping, PPO at its wall time)"
              + (f" of which {hidden:.2f} ms overlap the worlds' step (counted half)" if hidden else "")
              + f" per step of all {W} worlds -> {crit:.0f} env steps/s; 150/s needs the sum <= "
              f"{1e3 * W / 150:.1f} ms")
        print(f"[{name}] preset=paper: 2000 episodes x 500 steps = 1 M env steps -> {hours:.2f} h at the measured "
              f"wall rate, {PAPER_STEPS / free / 3600:.2f} h at the CPU-time rate on 2 free cores (target <= 2 h)")
    load1 = os.getloadavg()
    print(f"load average at the end {load1[0]:.1f} / {load1[1]:.1f} / {load1[2]:.1f}")
    if pre is not None:
        print(f"pretraining ({args.worlds} worlds, both egos learn, path {paths[0]}): {pre['steps_per_s']:.1f} env "
              f"steps/s = {pre['samples_per_s']:.1f} samples/s, peak memory {pre['peak_gib']:.2f} GiB")
        base, rec = overhead(args)
        print(f"env step with camera: {base:.2f} ms plain, {rec:.2f} ms with arbiters + causal reward "
              f"(overhead {100 * (rec - base) / base:+.1f} %, target <= 5 %)")
        med = float(np.median([r["steps_per_s"] for r in runs[paths[0]]]))
        for preset, episodes in (("default", 60), ("paper", 2000)):
            minutes = episodes * 500 / med / 60
            print(f"preset={preset}: {episodes} episodes x 500 steps -> ~{minutes:.0f} min of causal training at this rate")


if __name__ == "__main__":
    main()
