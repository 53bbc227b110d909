"""Test doubles for the telemetry tests: a fake crrl_mj driving env and file helpers.

The fake follows docs/CONTRACTS.md (keys, shapes, dtypes) with values that are simple
functions of (episode, step, vehicle), so tests can recompute what must have been logged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import dm_env
import numpy as np
from dm_env import specs
from mcap.reader import make_reader

VEHICLES = ("v1", "v2")
IMAGE_SHAPE = (80, 160, 3)
METADATA = {"scenario": "straight", "seed": 7, "step_limit": 5, "config": {"lr": 3e-4}}


def expected_speed(episode: int, step: int, vehicle_index: int) -> float:
    return 10.0 * episode + step + 0.5 * vehicle_index


def expected_position(episode: int, step: int, vehicle_index: int) -> list[float]:
    return [float(step), float(vehicle_index), 0.25 * episode]


def expected_image(episode: int, step: int, vehicle_index: int) -> np.ndarray:
    image = np.zeros(IMAGE_SHAPE, np.uint8)
    image[:, :, 0] = step % 256
    image[:, :, 1] = vehicle_index
    image[:40, :, 2] = episode % 256
    return image


class _FakeData:
    def __init__(self) -> None:
        self.time = 0.0


class _FakePhysics:
    def __init__(self) -> None:
        self.data = _FakeData()


class FakeDrivingEnv(dm_env.Environment):
    """Two-vehicle env with the contract's observation keys; episodes of ``episode_len`` steps.

    Collides v2 with a pedestrian on step 3. With ``physics=True`` it exposes
    ``physics.data.time`` advancing 0.05 s per step from 1.0 s at reset (so tests can tell
    physics time from the step-count fallback).
    """

    def __init__(self, episode_len: int = 5, camera: bool = True, physics: bool = True) -> None:
        self.episode_len = episode_len
        self.camera = camera
        if physics:
            self.physics = _FakePhysics()
        self.episode = -1
        self.step_count = 0
        self.closed = False
        self._needs_reset = True

    def _observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = {}
        for i, v in enumerate(VEHICLES):
            e, s = self.episode, self.step_count
            speed = expected_speed(e, s, i)
            if self.camera:
                obs[f"{v}/segmentation"] = expected_image(e, s, i)
            obs[f"{v}/nav"] = np.array([0.1, speed, speed / 22, 0.0, 0.0])
            obs[f"{v}/speed_kmh"] = np.array(speed)
            obs[f"{v}/position"] = np.array(expected_position(e, s, i))
            obs[f"{v}/yaw"] = np.array(0.1 * s)
            obs[f"{v}/velocity"] = np.array([speed / 3.6, 0.0, 0.0])
            obs[f"{v}/controls"] = np.array([0.2, -0.5 if i else 0.5, 0.0, 1.0 if i else 0.0])
            obs[f"{v}/lane_offset_m"] = np.array(-0.3 * i)
            obs[f"{v}/heading_error_rad"] = np.array(0.01 * s)
            obs[f"{v}/collision_impulse"] = np.array(5.0 if (i == 1 and s == 3) else 0.0)
            obs[f"{v}/collision_with"] = np.array(2 if (i == 1 and s == 3) else 0, np.int32)
            obs[f"{v}/off_road"] = np.array(s == 4 and i == 0)
            obs[f"{v}/stalled_steps"] = np.array(s, np.int32)
        obs["physics_diverged"] = np.array(False)
        return obs

    def reset(self) -> dm_env.TimeStep:
        self.episode += 1
        self.step_count = 0
        self._needs_reset = False
        if hasattr(self, "physics"):
            self.physics.data.time = 1.0
        return dm_env.restart(self._observation())

    def step(self, action: Any) -> dm_env.TimeStep:
        if self._needs_reset:
            return self.reset()
        action = np.asarray(action)
        assert action.shape == (2, 2)
        self.step_count += 1
        if hasattr(self, "physics"):
            self.physics.data.time += 0.05
        reward = np.array([self.step_count, -self.step_count], dtype=np.float64)
        if self.step_count >= self.episode_len:
            self._needs_reset = True
            return dm_env.truncation(reward, self._observation())
        return dm_env.transition(reward, self._observation())

    def action_spec(self) -> specs.BoundedArray:
        return specs.BoundedArray((2, 2), np.float64, -1.0, 1.0, name="action")

    def observation_spec(self) -> dict[str, specs.Array]:
        return {k: specs.Array(np.shape(v), np.asarray(v).dtype, name=k)
                for k, v in self._observation().items()}

    def reward_spec(self) -> specs.Array:
        return specs.Array((2,), np.float64, name="reward")

    def close(self) -> None:
        self.closed = True


def chunk_data_offsets(path: Path) -> list[tuple[int, int]]:
    """(offset, length) of each chunk's compressed payload in a complete file."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None:
        raise ValueError(f"{path} has no summary section: chunk offsets need a complete file")
    return [
        (c.chunk_start_offset + c.chunk_length - c.compressed_size, c.compressed_size)
        for c in summary.chunk_indexes
    ]


def flip_byte(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))
