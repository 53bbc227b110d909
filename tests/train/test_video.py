"""TensorBoard clips of a checkpoint: real frames from the chase camera, a playable animation."""

from __future__ import annotations

import io

import imageio.v2 as imageio
import numpy as np

from crrl_mj.train.artifacts import shipped_driver_path
from crrl_mj.train.video import CLIP_FPS, add_tensorboard_clip, policy_clip


def test_clip_of_the_shipped_driver_reaches_tensorboard_as_an_animation(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torch.utils.tensorboard import SummaryWriter

    frames = policy_clip(shipped_driver_path(), "straight", seed=3, steps=8, num_npcs=2, num_pedestrians=1)
    assert frames.shape == (9, 120, 160, 3) and frames.dtype == np.uint8
    assert frames.std() > 10  # a rendered scene, not a blank buffer
    assert np.abs(frames[-1].astype(int) - frames[0]).mean() > 0  # the car moved / the view changed

    writer = SummaryWriter(log_dir=str(tmp_path))
    add_tensorboard_clip(writer, "policy/v2_chase_camera", frames, step=10)
    writer.close()
    events = EventAccumulator(str(tmp_path), size_guidance={"images": 0})
    events.Reload()
    (image,) = events.Images("policy/v2_chase_camera")
    assert image.step == 10 and (image.height, image.width) == (120, 160)
    decoded = imageio.mimread(io.BytesIO(image.encoded_image_string), format="GIF")
    assert len(decoded) == 9
    meta = imageio.get_reader(io.BytesIO(image.encoded_image_string), format="GIF").get_meta_data()
    assert meta["duration"] == 1000 / CLIP_FPS  # ms per frame: plays at the control rate
