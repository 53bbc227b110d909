"""MCAP logging cost at full logging: bytes per step and logging time per step.

Full logging = what ``TelemetryWrapper`` writes for the real env: per step and per vehicle
(2) a telemetry JSON record, a reward record, a FrameTransform pose and an 80x160 rgb8
segmentation frame, plus one SceneUpdate. The environment is a stand-in that returns
pre-built observations, so the time measured is the wrapper's alone (record building,
encoding, compression, writing). Target: <= 5 % of a control step (~5-20 ms with
cameras), i.e. well under 0.5 ms per step.

The segmentation frames are synthetic but shaped like the real ones: flat CityScapes colours
(sky, buildings, sidewalk, road with lane marks, cars, a pedestrian) that shift from step to
step, so the compressor sees realistic edges and frame-to-frame change.

Usage: python benchmarks/bench_telemetry.py [--steps 2000] [--configs zstd:1MiB lz4:1MiB ...]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings
from pathlib import Path

import dm_env
import numpy as np

from crrl_mj.telemetry import TelemetryWrapper, episode_table, summarize

H, W = 80, 160
COLOURS = {
    "sky": (70, 130, 180), "building": (70, 70, 70), "sidewalk": (244, 35, 232),
    "road": (128, 64, 128), "lane": (157, 234, 50), "car": (0, 0, 142),
    "person": (220, 20, 60), "vegetation": (107, 142, 35),
}


def segmentation_frame(step: int, vehicle: int) -> np.ndarray:
    """A road scene from a car's camera; the view drifts and the traffic moves with step."""
    img = np.empty((H, W, 3), np.uint8)
    img[:] = COLOURS["sky"]
    horizon = 34 + (step // 7 + vehicle) % 4
    shift = int(12 * np.sin(0.02 * step + vehicle))
    rows = np.arange(H)[:, None]
    cols = np.arange(W)[None, :]
    skyline = horizon - 6 - ((cols + 3 * step) // 11 % 5) * 3
    img[(rows >= skyline) & (rows < horizon)] = COLOURS["building"]
    img[(rows >= horizon - 3) & (rows < horizon) & ((cols // 9) % 3 == 0)] = COLOURS["vegetation"]
    below = rows >= horizon
    depth = np.maximum(rows - horizon, 1)
    half_width = 4 + depth * 1.9
    centre = W / 2 + shift
    road = below & (np.abs(cols - centre) <= half_width)
    img[below & ~road] = COLOURS["sidewalk"]
    img[road] = COLOURS["road"]
    dash = ((rows + step) // 4) % 2 == 0
    img[road & (np.abs(cols - centre) <= depth * 0.06 + 0.5) & dash] = COLOURS["lane"]
    cx = int(centre + 20 * np.sin(0.05 * step + 2 * vehicle))
    cy = horizon + 8 + (step % 20) // 2
    size = 6 + (step % 20) // 3
    img[cy : cy + size, max(cx - size, 0) : cx + size] = COLOURS["car"]
    px = (3 * step + 50 * vehicle) % W
    img[horizon + 2 : horizon + 14, px : px + 3] = COLOURS["person"]
    return img


class PrebuiltEnv(dm_env.Environment):
    """Returns pre-built contract observations; costs ~nothing, so only logging is timed."""

    def __init__(self, frames: int = 64, camera: bool = True) -> None:
        self._observations = []
        for step in range(frames):
            obs = {}
            for i, v in enumerate(("v1", "v2")):
                if camera:
                    obs[f"{v}/segmentation"] = segmentation_frame(step, i)
                obs[f"{v}/nav"] = np.array([0.5, 20.0, 20 / 22, 0.1, 0.05])
                obs[f"{v}/speed_kmh"] = np.array(20.0 + step % 7)
                obs[f"{v}/position"] = np.array([step * 0.3, 3.5 * i, 0.4])
                obs[f"{v}/yaw"] = np.array(0.01 * step)
                obs[f"{v}/velocity"] = np.array([5.5, 0.1, 0.0])
                obs[f"{v}/controls"] = np.array([0.05, 0.6, 0.0, 0.0])
                obs[f"{v}/lane_offset_m"] = np.array(0.2)
                obs[f"{v}/heading_error_rad"] = np.array(0.03)
                obs[f"{v}/collision_impulse"] = np.array(0.0)
                obs[f"{v}/collision_with"] = np.array(0, np.int32)
                obs[f"{v}/off_road"] = np.array(False)
                obs[f"{v}/stalled_steps"] = np.array(0, np.int32)
            obs["physics_diverged"] = np.array(False)
            self._observations.append(obs)
        self._reward = np.array([0.7, 0.6])
        self._i = 0

    def reset(self) -> dm_env.TimeStep:
        self._i = 0
        return dm_env.restart(self._observations[0])

    def step(self, action: np.ndarray) -> dm_env.TimeStep:
        self._i += 1
        return dm_env.transition(self._reward, self._observations[self._i % len(self._observations)])

    def action_spec(self):  # noqa: ANN201 - unused by the benchmark
        return None

    def observation_spec(self):  # noqa: ANN201
        return None


def _steps_per_s(env: dm_env.Environment, steps: int, action: np.ndarray) -> float:
    env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    return (time.perf_counter() - start) / steps


def bench(
    steps: int, compression: str, chunk_size: int, out_dir: Path, episode_len: int, camera: bool
) -> dict:
    """Time ``steps`` fully logged steps; returns per-step figures."""
    action = np.zeros((2, 2))
    bare_s = _steps_per_s(PrebuiltEnv(camera=camera), steps, action)
    path = out_dir / f"bench_{compression}_{chunk_size}.mcap"
    env = TelemetryWrapper(
        PrebuiltEnv(camera=camera), path, {"scenario": "bench", "seed": 0, "step_limit": episode_len},
        compression=compression, chunk_size=chunk_size, overwrite=True,
    )
    env.reset()
    start = time.perf_counter()
    for i in range(1, steps + 1):
        env.step(action)
        if i % episode_len == 0:
            env.writer.flush()  # what an episode end does
    logged_s = (time.perf_counter() - start) / steps
    close_start = time.perf_counter()
    env.close()
    close_s = time.perf_counter() - close_start
    size = os.path.getsize(path)
    read_start = time.perf_counter()
    summary = summarize(path)
    table = episode_table(path)
    read_s = time.perf_counter() - read_start
    fast_start = time.perf_counter()
    fast = summarize(path, from_summary=True)  # what `inspect` does (without --verify)
    inspect_fast_s = time.perf_counter() - fast_start
    slow_start = time.perf_counter()
    assert summarize(path) == fast  # `inspect --verify`: decodes every message
    inspect_full_s = time.perf_counter() - slow_start
    assert not summary.truncated and len(table) == 2 * (steps + 1)
    return {
        "config": f"{compression}, {chunk_size // 1024} KiB" + ("" if camera else ", no images"),
        "log_ms": (logged_s - bare_s) * 1e3,
        "bytes_per_step": size / (steps + 1),
        "raw_image_bytes": 2 * H * W * 3 if camera else 0,
        "close_ms": close_s * 1e3,
        "read_s": read_s,
        "inspect_fast_s": inspect_fast_s,
        "inspect_full_s": inspect_full_s,
        "messages": summary.message_count,
        "chunks": summary.chunk_count,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="logged steps per config")
    parser.add_argument(
        "--repeats", type=int, default=3,
        help="runs per config; the fastest is reported (the machine is shared)",
    )
    parser.add_argument("--episode-len", type=int, default=500, help="steps between flushes")
    parser.add_argument(
        "--configs", nargs="+",
        default=["zstd:256", "zstd:1024", "lz4:256", "none:256", "zstd:256:noimg"],
        help="compression:chunk_KiB[:noimg] to compare (first = the writer's default; noimg = "
        "camera=False rollouts, telemetry/pose/reward only)",
    )
    args = parser.parse_args()
    warnings.simplefilter("error")  # a warning while logging would be a bug here
    print(f"full logging, 2 vehicles, {args.steps} steps: telemetry + reward + pose + "
          f"{H}x{W} rgb8 image per vehicle per step, /scene every 20 steps")
    print(f"{'config':<28}{'log ms/step':>12}{'% of 5 ms':>10}{'% of 20 ms':>11}"
          f"{'bytes/step':>12}{'ratio':>7}{'chunks':>8}{'read s':>8}{'inspect s':>16}")
    with tempfile.TemporaryDirectory() as tmp:
        for config in args.configs:
            compression, chunk_kib, *flags = config.split(":")
            runs = [
                bench(args.steps, compression, int(chunk_kib) * 1024, Path(tmp),
                      args.episode_len, camera="noimg" not in flags)
                for _ in range(args.repeats)
            ]
            r = min(runs, key=lambda run: run["log_ms"])
            ratio = f"{r['raw_image_bytes'] / r['bytes_per_step']:.0f}x" if r["raw_image_bytes"] else "-"
            print(f"{r['config']:<28}{r['log_ms']:>12.3f}{r['log_ms'] / 5 * 100:>9.1f}%"
                  f"{r['log_ms'] / 20 * 100:>10.1f}%{r['bytes_per_step']:>12.0f}"
                  f"{ratio:>7}{r['chunks']:>8}"
                  f"{r['read_s']:>8.2f}"
                  f"{r['inspect_fast_s']:>8.3f}/{r['inspect_full_s']:<7.2f}")
    print(f"log ms/step = best of {args.repeats}: wrapped step time minus bare env step time; "
          "ratio = raw image bytes per step / file bytes per step; read s = summarize + "
          "episode_table over the whole file; inspect s = `inspect` from the summary section "
          "(data CRC + summary) / `inspect --verify` (every message decoded)")


if __name__ == "__main__":
    main()
