"""Short policy clips for TensorBoard: what the learner drives like at a checkpoint.

At every kept checkpoint of causal training (``tb_video_every`` iterations; 0 turns it off),
:func:`policy_clip` plays the checkpoint just written for a few seconds in a fresh world of the
run's scenario (V2 drives the checkpoint deterministically from its camera, with the run's
recovery selector; V1 is the scripted lane follower so the clip shows the learner, not a
second policy) and :func:`add_tensorboard_clip` puts the V2 chase-camera frames in TensorBoard
as an animated image (the Images tab plays it). Torch's own ``SummaryWriter.add_video`` needs
``moviepy.editor``, which moviepy 2.x removed; the clip is encoded here as a GIF with imageio
instead, the same summary TensorBoard's video support writes.

The world seed of a clip is fixed per run (``seed``), so the clips of successive checkpoints
start from the same state and differ only by the policy. The simulator is reached through the
Gymnasium adapter (:class:`crrl_mj.train.gym_env.DrivingGymEnv`), as everywhere in ``train``.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

CLIP_FPS = 20
"""Frames per second of a clip: the control rate, so clip time is driving time."""


def policy_clip(checkpoint: str | Path, scenario: str, *, seed: int = 0, steps: int = 100,
                size: tuple[int, int] = (120, 160), recovery: str = "heuristic",
                risk_model: Any = None, num_npcs: int = 30, num_pedestrians: int = 10) -> np.ndarray:
    """(T, H, W, 3) uint8 chase-camera frames of V2 driving ``checkpoint`` for ``steps`` steps
    (T = steps + 1: the reset frame, then one per control step). The episode ends early only if
    the env ends it (no terminations: recovery handles failures, as in causal training)."""
    # the policy (torch, tensordict) first: triton's stack before the EGL renderer (crrl_mj.train.worker)
    from crrl_mj.train.policy import DrivingPolicy  # isort: skip
    from crrl_mj.envs.render import ChaseCamera  # isort: skip
    from crrl_mj.train.gym_env import DrivingGymEnv

    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    policy = DrivingPolicy.load(checkpoint)
    env = DrivingGymEnv(scenario, seed=int(seed), max_steps=int(steps), drivers=("scripted", "policy"),
                        recovery=("none", recovery), risk_model=risk_model, terminate_on=(),
                        num_npcs=num_npcs, num_pedestrians=num_pedestrians)
    camera = None
    try:
        obs, _ = env.reset(seed=int(seed))
        camera = ChaseCamera(env._base.physics, size, "v2/track")
        frames = [camera.render()]
        for _ in range(int(steps)):
            action = np.zeros((2, 2))
            action[1] = policy.act(obs["segmentation"][1:], obs["nav"][1:])[0]
            obs, _, terminated, truncated, _ = env.step(action)
            frames.append(camera.render())
            if terminated or truncated:
                break
    finally:
        if camera is not None:
            camera.close()
        env.close()
    return np.stack(frames).astype(np.uint8)


def gif_bytes(frames: np.ndarray, fps: int = CLIP_FPS) -> bytes:
    """An animated GIF of ``frames`` (T, H, W, 3) uint8 at ``fps`` (looping)."""
    import imageio.v2 as imageio

    buffer = io.BytesIO()
    imageio.mimsave(buffer, list(frames), format="GIF", duration=1000.0 / fps, loop=0)
    return buffer.getvalue()


def add_tensorboard_clip(writer: Any, tag: str, frames: np.ndarray, step: int, fps: int = CLIP_FPS) -> None:
    """Write ``frames`` to a ``torch.utils.tensorboard.SummaryWriter`` as an animated image
    summary (what ``add_video`` writes when moviepy works)."""
    from tensorboard.compat.proto.summary_pb2 import Summary

    t, h, w, c = frames.shape
    image = Summary.Image(height=h, width=w, colorspace=c, encoded_image_string=gif_bytes(frames, fps))
    writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), int(step))
    writer.flush()
