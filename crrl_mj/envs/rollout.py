"""Viewer-free rollouts: ``python -m crrl_mj.envs.rollout task=straight episodes=2 out=runs/rollout``.

Drives both egos with the scripted lane follower (optionally perturbed), or with a trained
driver (``policy=<checkpoint>``, e.g. the shipped ``crrl_mj/artifacts/driver.pt`` or a training
run's ``checkpoints/last.pt``: deterministic actions from each ego's own camera), and writes every
step to ``<out>/rollout.mcap`` (telemetry, segmentation frames, poses, the Foxglove scene; open it
with ``python -m crrl_mj.telemetry inspect`` or Foxglove).

``video=true`` also writes one video per episode of ``view=track`` (both chase cameras,
``v1/track`` | ``v2/track``), ``view=segmentation`` (both segmentation cameras, upscaled 2x) or
``view=both`` (chase cameras above, segmentation below). ``video_format=mp4`` (default; H.264
through imageio-ffmpeg, ``pip install -e ".[video]"``) plays at the control rate, 20 frames/s, so
a second of video is a second of driving; ``video_format=gif`` keeps every second frame at
100 ms a frame (10 frames/s, real time). An existing ``out`` folder is never overwritten: a new
``out_1``, ``out_2``... is used instead.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import numpy as np

from crrl_mj.cli import SEED_MAX, CliError, fresh_dir, parse_key_values, run_cli

#: The scripted driver's target speed range, km/h (the car tops out near 60 km/h).
SPEED_RANGE_KMH = (1.0, 60.0)
VIEWS = ("track", "segmentation", "both")
VIDEO_FORMATS = ("mp4", "gif")
CONTROL_HZ = 20
TRACK_SIZE = (240, 320)  # height, width of each chase-camera frame


@dataclass
class RolloutConfig:
    task: str = field(default="straight", metadata={"help": "scenario: straight | roundabout | tjunction"})
    episodes: int = field(default=1, metadata={"help": "number of episodes (>= 1)", "min": 1, "max": 100_000})
    steps: int = field(default=500, metadata={"help": "control steps per episode at 20 Hz (>= 1)", "min": 1,
                                              "max": 1_728_000})
    seed: int = field(default=0, metadata={"help": f"world + episode seed (0..{SEED_MAX})", "min": 0, "max": SEED_MAX})
    out: str = field(default="runs/rollout", metadata={"help": "output folder (a fresh one is made)"})
    camera: bool = field(default=True, metadata={"help": "render and log the segmentation cameras"})
    video: bool = field(default=False, metadata={"help": "write a video of every episode (see view, video_format)"})
    view: str = field(default="segmentation", metadata={"help": "video content: track | segmentation | both",
                                                        "choices": VIEWS})
    video_format: str = field(default="mp4", metadata={"help": "mp4 (20 fps, needs imageio-ffmpeg) | gif (10 fps)",
                                                        "choices": VIDEO_FORMATS})
    policy: str = field(default="scripted", metadata={"help": "scripted | a driver checkpoint (.pt) that drives both egos"})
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
        if self.view not in VIEWS:
            raise CliError(f"view={self.view!r} is not allowed; choose one of: {', '.join(VIEWS)}")
        if self.video_format not in VIDEO_FORMATS:
            raise CliError(f"video_format={self.video_format!r} is not allowed; choose one of: {', '.join(VIDEO_FORMATS)}")
        if self.video and self.view != "track" and not self.camera:
            raise CliError(f"video=true view={self.view} needs camera=true")
        if self.policy != "scripted":
            if not self.camera:
                raise CliError("policy=<checkpoint> drives from the cameras: it needs camera=true")
            from pathlib import Path

            if not Path(self.policy).is_file():
                raise CliError(f"policy={self.policy!r}: no such checkpoint (or use policy=scripted)")
            from crrl_mj.train.policy import load_checkpoint

            try:  # refuse a crafted or unreadable file before any folder exists
                load_checkpoint(self.policy)
            except (OSError, ValueError) as exc:
                raise CliError(f"policy={self.policy!r}: {exc}") from None
        if self.video and self.video_format == "mp4":
            try:
                import imageio_ffmpeg  # noqa: F401
            except ImportError:
                raise CliError('video_format=mp4 needs imageio-ffmpeg: pip install -e ".[video]" '
                               "(or use video_format=gif)") from None
        import crrl_mj.envs as envs

        try:  # types, ranges and the scene's NPC / pedestrian capacity, before any folder is made
            envs.check_options(self.task, self.seed, camera=self.camera, max_steps=self.steps,
                               num_npcs=self.npcs, num_pedestrians=self.pedestrians, respawn=self.respawn)
        except ValueError as exc:
            raise CliError(str(exc).replace("num_npcs=", "npcs=").replace("num_pedestrians=", "pedestrians=")) from None


class VideoFrames:
    """Frames of the chosen view from the env's physics and observation."""

    def __init__(self, env, view: str) -> None:
        from crrl_mj.envs.render import ChaseCamera

        self.view = view
        self.cameras = ([ChaseCamera(env.physics, TRACK_SIZE, f"{v}/track") for v in ("v1", "v2")]
                        if view in ("track", "both") else [])

    def _track(self) -> np.ndarray:
        return np.concatenate([camera.render() for camera in self.cameras], axis=1)

    @staticmethod
    def _segmentation(observation, scale: int) -> np.ndarray:
        seg = np.concatenate([observation["v1/segmentation"], observation["v2/segmentation"]], axis=1)
        return np.repeat(np.repeat(seg, scale, axis=0), scale, axis=1)

    def frame(self, observation) -> np.ndarray:
        if self.view == "segmentation":
            return self._segmentation(observation, 2)
        if self.view == "track":
            return self._track()
        track = self._track()
        seg = self._segmentation(observation, track.shape[1] // 320)
        return np.concatenate([track, seg], axis=0)

    def close(self) -> None:
        for camera in self.cameras:
            camera.close()


class VideoWriter:
    """Streams frames to an MP4 at the control rate (20 fps) or a GIF of every second frame at
    100 ms (imageio's GIF durations are milliseconds: the old ``duration=0.1`` wrote a 0 ms
    frame delay). Frames go to the encoder as they come, so a long episode never sits in memory
    (500 chase-camera frames would be ~230 MB); the file appears under its name only when
    closed (written to ``<stem>.part<suffix>`` first)."""

    def __init__(self, path, fmt: str) -> None:
        from pathlib import Path

        import imageio.v2 as imageio

        if fmt not in VIDEO_FORMATS:
            raise ValueError(f"video format {fmt!r} is not one of {VIDEO_FORMATS}")
        self.path = Path(path)
        self.fmt = fmt
        self.frames = 0
        # ffmpeg picks the container from the suffix: keep it last
        self._part = self.path.with_name(f"{self.path.stem}.part{self.path.suffix}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if fmt == "mp4":
            self._writer = imageio.get_writer(self._part, format="FFMPEG", fps=CONTROL_HZ, codec="libx264",
                                              quality=7, macro_block_size=16)
        else:
            self._writer = imageio.get_writer(self._part, format="GIF", mode="I",
                                              duration=1000.0 * 2 / CONTROL_HZ, loop=0)

    def append(self, frame: np.ndarray) -> None:
        if self.fmt == "mp4" or self.frames % 2 == 0:
            self._writer.append_data(np.ascontiguousarray(frame))
        self.frames += 1

    def close(self) -> None:
        if self._writer is None:
            return
        self._writer.close()
        self._writer = None
        if self.frames:
            self._part.replace(self.path)
        else:
            self._part.unlink(missing_ok=True)


def main(argv: list[str]) -> int:
    cfg = parse_key_values(argv, RolloutConfig, prog="python -m crrl_mj.envs.rollout", doc=__doc__)
    if cfg.policy != "scripted":  # torch is needed: triton's stack before the EGL renderer (CUDA builds)
        from crrl_mj.train.worker import preload_compiler_stack

        preload_compiler_stack()
    from tqdm import tqdm

    import crrl_mj.envs as envs
    from crrl_mj.envs.drivers import joint_action, pair_drivers
    from crrl_mj.telemetry.wrapper import TelemetryWrapper

    policy = None
    if cfg.policy != "scripted":  # loaded (and checked) before the run folder exists
        from crrl_mj.train.policy import DrivingPolicy

        try:
            policy = DrivingPolicy.load(cfg.policy)
        except (OSError, ValueError, RuntimeError) as exc:  # RuntimeError: EncoderFileError
            raise CliError(f"policy={cfg.policy}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    out = fresh_dir(cfg.out)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    env = envs.load(cfg.task, seed=cfg.seed, camera=cfg.camera, max_steps=cfg.steps,
                    num_npcs=cfg.npcs, num_pedestrians=cfg.pedestrians, respawn=cfg.respawn)
    drivers = pair_drivers(env, target_speed_kmh=cfg.speed, perturb_prob=cfg.perturb, seed=cfg.seed)
    video = VideoFrames(env, cfg.view) if cfg.video else None
    meta = {"scenario": cfg.task, "seed": cfg.seed, "step_limit": cfg.steps, "config": asdict(cfg)}
    logged = TelemetryWrapper(env, out / "rollout.mcap", meta, log_images=cfg.camera)
    summary = []
    frames = None
    try:
        for ep in range(cfg.episodes):
            ts = logged.reset()
            for d in drivers:
                d.reset()
            distance, steps = np.zeros(2), 0
            frames = VideoWriter(out / f"episode_{ep}.{cfg.video_format}", cfg.video_format) if video else None
            prev = np.stack([ts.observation["v1/position"], ts.observation["v2/position"]])
            with tqdm(total=cfg.steps, desc=f"{cfg.task} episode {ep}", unit="step", mininterval=1.0) as bar:
                if frames is not None:
                    frames.append(video.frame(ts.observation))
                while not ts.last():
                    if policy is None:
                        action = joint_action(drivers, ts.observation)
                    else:
                        o = ts.observation
                        action = policy.act(np.stack([o["v1/segmentation"], o["v2/segmentation"]]),
                                            np.stack([o["v1/nav"], o["v2/nav"]]))
                    ts = logged.step(action)
                    pos = np.stack([ts.observation["v1/position"], ts.observation["v2/position"]])
                    distance += np.linalg.norm((pos - prev)[:, :2], axis=1)
                    prev, steps = pos, steps + 1
                    if frames is not None:
                        frames.append(video.frame(ts.observation))
                    bar.update(1)
                    bar.set_postfix(refresh=False, v1=f"{ts.observation['v1/speed_kmh']:.1f}km/h",
                                    v2=f"{ts.observation['v2/speed_kmh']:.1f}km/h")
            summary.append({"episode": ep, "steps": steps, "v1_distance_m": round(float(distance[0]), 1),
                            "v2_distance_m": round(float(distance[1]), 1),
                            "ended": "time limit" if ts.discount == 1.0 else "terminal"})
            if frames is not None:
                frames.close()
    finally:
        if frames is not None:
            frames.close()  # a no-op after a normal close
        if video is not None:
            video.close()
        logged.close()
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    for row in summary:
        print(row)
    print(f"wrote {out / 'rollout.mcap'} (inspect: python -m crrl_mj.telemetry inspect {out / 'rollout.mcap'})")
    return 0


def cli() -> int:
    """Console-script entry point (``crrl-rollout``)."""
    return run_cli(main)


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
