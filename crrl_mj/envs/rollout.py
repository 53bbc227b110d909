"""Viewer-free rollouts: ``python -m crrl_mj.envs.rollout task=straight episodes=2 out=runs/rollout``.

Drives both egos with the scripted lane follower (optionally perturbed) and writes every step
to ``<out>/rollout.mcap`` (telemetry, segmentation frames, poses; open it with
``python -m crrl_mj.telemetry inspect`` or Foxglove); ``video=true`` also writes a GIF of the
V1 and V2 segmentation cameras per episode. An existing ``out`` folder is never overwritten:
a new ``out_1``, ``out_2``... is used instead.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import numpy as np

from crrl_mj.cli import SEED_MAX, CliError, fresh_dir, parse_key_values, run_cli

#: The scripted driver's target speed range, km/h (the car tops out near 60 km/h).
SPEED_RANGE_KMH = (1.0, 60.0)


@dataclass
class RolloutConfig:
    task: str = field(default="straight", metadata={"help": "scenario: straight | roundabout | tjunction"})
    episodes: int = field(default=1, metadata={"help": "number of episodes (>= 1)", "min": 1, "max": 100_000})
    steps: int = field(default=500, metadata={"help": "control steps per episode at 20 Hz (>= 1)", "min": 1,
                                              "max": 1_728_000})
    seed: int = field(default=0, metadata={"help": f"world + episode seed (0..{SEED_MAX})", "min": 0, "max": SEED_MAX})
    out: str = field(default="runs/rollout", metadata={"help": "output folder (a fresh one is made)"})
    camera: bool = field(default=True, metadata={"help": "render and log the segmentation cameras"})
    video: bool = field(default=False, metadata={"help": "write a GIF of both cameras per episode"})
    npcs: int = field(default=30, metadata={"help": "NPC cars (0 .. the scene's capacity)", "min": 0})
    pedestrians: int = field(default=10, metadata={"help": "pedestrians (0 .. the scene's capacity)", "min": 0})
    speed: float = field(default=20.0, metadata={"help": "scripted driver target speed, km/h (1..60)",
                                                 "min": SPEED_RANGE_KMH[0], "max": SPEED_RANGE_KMH[1]})
    perturb: float = field(default=0.0, metadata={"help": "per-step probability of a perturbation burst (0..1)",
                                                  "min": 0.0, "max": 1.0})
    respawn: bool = field(default=False, metadata={"help": "respawn failed egos instead of ending the episode"})

    def __post_init__(self) -> None:
        from crrl_mj.envs import ALL_SCENARIOS

        if self.task not in ALL_SCENARIOS:
            raise CliError(f"task={self.task!r} is not a scenario; valid: {', '.join(ALL_SCENARIOS)}")
        if self.video and not self.camera:
            raise CliError("video=true needs camera=true")
        import crrl_mj.envs as envs

        try:  # types, ranges and the scene's NPC / pedestrian capacity, before any folder is made
            envs.check_options(self.task, self.seed, camera=self.camera, max_steps=self.steps,
                               num_npcs=self.npcs, num_pedestrians=self.pedestrians, respawn=self.respawn)
        except ValueError as exc:
            raise CliError(str(exc).replace("num_npcs=", "npcs=").replace("num_pedestrians=", "pedestrians=")) from None


def main(argv: list[str]) -> int:
    cfg = parse_key_values(argv, RolloutConfig, prog="python -m crrl_mj.envs.rollout", doc=__doc__)
    from tqdm import tqdm

    import crrl_mj.envs as envs
    from crrl_mj.envs.drivers import joint_action, pair_drivers
    from crrl_mj.telemetry.wrapper import TelemetryWrapper

    out = fresh_dir(cfg.out)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    env = envs.load(cfg.task, seed=cfg.seed, camera=cfg.camera, max_steps=cfg.steps,
                    num_npcs=cfg.npcs, num_pedestrians=cfg.pedestrians, respawn=cfg.respawn)
    drivers = pair_drivers(env, target_speed_kmh=cfg.speed, perturb_prob=cfg.perturb, seed=cfg.seed)
    meta = {"scenario": cfg.task, "seed": cfg.seed, "step_limit": cfg.steps, "config": asdict(cfg)}
    logged = TelemetryWrapper(env, out / "rollout.mcap", meta, log_images=cfg.camera)
    summary = []
    try:
        for ep in range(cfg.episodes):
            ts = logged.reset()
            for d in drivers:
                d.reset()
            frames, distance, steps = [], np.zeros(2), 0
            prev = np.stack([ts.observation["v1/position"], ts.observation["v2/position"]])
            with tqdm(total=cfg.steps, desc=f"{cfg.task} episode {ep}", unit="step", mininterval=1.0) as bar:
                while not ts.last():
                    ts = logged.step(joint_action(drivers, ts.observation))
                    pos = np.stack([ts.observation["v1/position"], ts.observation["v2/position"]])
                    distance += np.linalg.norm((pos - prev)[:, :2], axis=1)
                    prev, steps = pos, steps + 1
                    if cfg.video:
                        frames.append(np.concatenate([ts.observation["v1/segmentation"],
                                                      ts.observation["v2/segmentation"]], axis=1))
                    bar.update(1)
                    bar.set_postfix(refresh=False, v1=f"{ts.observation['v1/speed_kmh']:.1f}km/h",
                                    v2=f"{ts.observation['v2/speed_kmh']:.1f}km/h")
            summary.append({"episode": ep, "steps": steps, "v1_distance_m": round(float(distance[0]), 1),
                            "v2_distance_m": round(float(distance[1]), 1),
                            "ended": "time limit" if ts.discount == 1.0 else "terminal"})
            if frames:
                import imageio.v2 as imageio

                imageio.mimsave(out / f"episode_{ep}.gif", frames[::2], duration=0.1, loop=0)
    finally:
        logged.close()
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    for row in summary:
        print(row)
    print(f"wrote {out / 'rollout.mcap'} (inspect: python -m crrl_mj.telemetry inspect {out / 'rollout.mcap'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
