"""Synthetic segmentation frames for tests and benchmarks (no simulator needed).

Each frame is a crude road scene in CityScapes colours: a sky band on top, buildings and
vegetation on the horizon, a road trapezoid towards a random vanishing point with sidewalks,
kerbs, terrain, dashed lane lines, and a few boxes for cars, poles and pedestrians. They
exercise the VAE with the same colours and the same kind of large flat regions plus thin
structures as the rendered camera, which is all the tests need.
"""

from __future__ import annotations

import numpy as np

from crrl_mj.perception.vae import FRAME_HW
from crrl_mj.semantics import SemanticClass as C
from crrl_mj.semantics import colorize


def synthetic_class_ids(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 80, 160) uint8 class-id maps of random road scenes."""
    rows, cols = FRAME_HW
    yy, xx = np.mgrid[0:rows, 0:cols]
    out = np.empty((n, rows, cols), np.uint8)
    for i in range(n):
        horizon = int(rng.integers(22, 38))
        vanish_x = float(rng.uniform(50, 110))
        ids = np.full((rows, cols), C.TERRAIN, np.uint8)
        ids[yy < horizon] = C.SKY
        # skyline: buildings and trees of random widths and heights standing on the horizon
        x = 0
        while x < cols:
            width = int(rng.integers(8, 30))
            top = horizon - int(rng.integers(3, 18))
            cls = C.BUILDING if rng.random() < 0.7 else C.VEGETATION
            ids[top:horizon, x : x + width] = cls
            x += width + int(rng.integers(0, 6))
        # road: half-width grows linearly from the vanishing point to the bottom row
        depth = np.clip((yy - horizon) / (rows - horizon), 0.0, None)
        half_road = depth * float(rng.uniform(60, 90))
        centre = vanish_x + (cols / 2 - vanish_x) * depth
        off = xx - centre
        below = yy >= horizon
        ids[below & (np.abs(off) < half_road * 1.35)] = C.SIDEWALK
        ids[below & (np.abs(off) < half_road * 1.08)] = C.KERB
        ids[below & (np.abs(off) < half_road)] = C.ROAD
        dashed = ((yy // 4) % 2 == 0) & (np.abs(off) < 0.5 + 1.5 * depth)
        ids[below & dashed & (depth > 0.1)] = C.ROAD_LINE
        # objects: boxes scaled by their depth in the image
        for _ in range(int(rng.integers(0, 4))):
            cls = rng.choice([C.VEHICLE, C.VEHICLE, C.PEDESTRIAN, C.POLE, C.STATIC])
            bottom = int(rng.integers(horizon + 3, rows))
            d = (bottom - horizon) / (rows - horizon)
            h, w = {
                C.VEHICLE: (4 + 22 * d, 8 + 40 * d),
                C.PEDESTRIAN: (6 + 25 * d, 2 + 8 * d),
                C.POLE: (15 + 30 * d, 1 + 2 * d),
                C.STATIC: (3 + 10 * d, 4 + 12 * d),
            }[cls]
            left = int(rng.integers(0, cols))
            ids[max(bottom - int(h), 0) : bottom, left : left + int(w)] = cls
        out[i] = ids
    return out


def synthetic_frames(n: int, seed: int = 0) -> np.ndarray:
    """(n, 80, 160, 3) uint8 CityScapes-coloured random road scenes, reproducible from ``seed``."""
    return colorize(synthetic_class_ids(n, np.random.default_rng(seed)))
