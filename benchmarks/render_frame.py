"""Render the README's picture: V2's chase camera above its segmentation camera, T-junction.

    python benchmarks/render_frame.py [--out docs/results/tjunction_frame.png] [--steps 60]

Headless (EGL), through the public Gymnasium interface: world seed 0, reset seed 0, V1 on the
scripted driver, V2 holding a constant command (straight, throttle 0.5) for ``--steps`` control
steps. The segmentation frame (80x160) is scaled 2x with nearest-neighbour pixels so its classes
stay visible.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/results/tjunction_frame.png"))
    parser.add_argument("--steps", type=int, default=60, help="control steps before the picture (20 Hz)")
    args = parser.parse_args()
    if args.steps < 0:
        parser.error(f"--steps={args.steps}: must be >= 0")

    import gymnasium as gym
    import imageio.v3 as iio

    import crrl_mj  # noqa: F401  (registers the Gymnasium ids, selects EGL)

    env = gym.make("crrl_mj/TJunction-v0", render_mode="rgb_array", observation="segmentation")
    obs, _ = env.reset(seed=0)
    for _ in range(args.steps):
        obs, _, terminated, truncated, _ = env.step(np.array([0.0, 0.5], dtype=np.float32))
        if terminated or truncated:
            break
    chase = np.asarray(env.render())                      # (240, 320, 3)
    seg = np.asarray(obs["segmentation"]).repeat(2, axis=0).repeat(2, axis=1)   # (160, 320, 3)
    env.close()
    gap = np.full((4, chase.shape[1], 3), 255, dtype=np.uint8)
    picture = np.concatenate([chase, gap, seg[:, : chase.shape[1]]], axis=0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(args.out, picture)
    print(f"wrote {args.out} ({picture.shape[1]}x{picture.shape[0]})")


if __name__ == "__main__":
    main()
