"""Synthetic two-car telemetry in the long format of ``telemetry.reader.episode_table``.

For tests and benchmarks until real MCAP logs exist. Two kinematic bicycles start facing
each other 8-45 m apart with piecewise-constant random commands (forward and reverse),
blended 0.9/0.1 like the real controls. Collisions are drawn from a known rule so a fitted
model can be checked against it: near the other car (< 10 m) a hard-left steer collides far
more often than any other steer (the shape of the paper's worked example).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from crrl_mj.causal.features import DT_S

STEER_CHOICES = np.array([-0.4, -0.3, -0.1, 0.0, 0.0, 0.1, 0.3, 0.4])
THROTTLE_CHOICES = np.array([-0.3, 0.0, 0.2, 0.35, 0.7])


def collision_probability(distance_m: np.ndarray, steer: np.ndarray) -> np.ndarray:
    """The generating rule: per-step collision probability for one car."""
    close = distance_m < 10.0
    return (
        0.002
        + close * (0.05 + 0.45 * (steer < -0.2))
        + (distance_m < 5.0) * 0.2
    )


def synthetic_telemetry(
    n_episodes: int = 20,
    steps: int = 250,
    *,
    seed: int = 0,
    drop_fraction: float = 0.01,
) -> pd.DataFrame:
    """Long-format telemetry (one row per car per step), ``2 * n_episodes * steps`` rows
    minus ``drop_fraction`` of V2's messages (to exercise the outer join)."""
    rng = np.random.default_rng(seed)
    E = n_episodes
    start = rng.uniform(8.0, 45.0, E)
    x = np.stack([np.zeros(E), start], 1)  # (E, 2 cars)
    y = np.stack([np.zeros(E), rng.uniform(-3.0, 3.0, E)], 1)
    yaw = np.stack([rng.normal(0, 0.2, E), np.pi + rng.normal(0, 0.2, E)], 1)
    u = rng.uniform(0.0, 4.0, (E, 2))  # signed longitudinal speed, m/s
    steer_cmd = np.zeros((E, 2))
    thr_cmd = np.zeros((E, 2))
    steer = np.zeros((E, 2))
    thr = np.zeros((E, 2))
    rows: list[dict[str, np.ndarray]] = []
    for t in range(steps):
        switch = (rng.random((E, 2)) < 0.05) | (t == 0)
        steer_cmd = np.where(switch, rng.choice(STEER_CHOICES, (E, 2)), steer_cmd)
        thr_cmd = np.where(switch, rng.choice(THROTTLE_CHOICES, (E, 2)), thr_cmd)
        steer = 0.9 * steer + 0.1 * steer_cmd
        thr = 0.9 * thr + 0.1 * thr_cmd
        u = np.clip(u + (6.0 * thr - 0.3 * u) * DT_S, -4.0, 8.0)
        yaw = yaw + u * np.tan(0.6 * steer) / 2.7 * DT_S
        x = x + u * np.cos(yaw) * DT_S
        y = y + u * np.sin(yaw) * DT_S
        dist = np.hypot(x[:, 1] - x[:, 0], y[:, 1] - y[:, 0])
        speed_kmh = np.abs(u) * 3.6
        # the other car as the obstacle ahead / behind (within a +-30 deg cone)
        obstacles = {}
        for c in range(2):
            o = 1 - c
            ddx, ddy = x[:, o] - x[:, c], y[:, o] - y[:, c]
            fwd = np.cos(yaw[:, c]) * ddx + np.sin(yaw[:, c]) * ddy
            bearing = np.abs(np.arctan2(-np.sin(yaw[:, c]) * ddx + np.cos(yaw[:, c]) * ddy, fwd))
            gap = np.maximum(dist - 4.5, 0.0)
            rel_v = (u[:, c] * np.cos(yaw[:, c]) - u[:, o] * np.cos(yaw[:, o])) * np.sign(ddx + 1e-9)
            ahead, behind = bearing < np.radians(30), bearing > np.radians(150)
            obstacles[c] = {
                "front_obstacle_m": np.where(ahead & (gap < 20), gap, 20.0),
                "front_obstacle_closing_mps": np.where(ahead & (gap < 20), rel_v, 0.0),
                "front_obstacle_class": np.where(ahead & (gap < 20), "vehicle", "none"),
                "rear_obstacle_m": np.where(behind & (gap < 20), gap, 20.0),
                "rear_obstacle_closing_mps": np.where(behind & (gap < 20), -rel_v, 0.0),
                "rear_obstacle_class": np.where(behind & (gap < 20), "vehicle", "none"),
            }
        p_col = collision_probability(dist[:, None], steer)
        collision = rng.random((E, 2)) < p_col
        off_road = rng.random((E, 2)) < 0.002 + 0.03 * ((np.abs(steer) > 0.2) & (speed_kmh > 5))
        reward = np.minimum(speed_kmh / 15.0, 1.0) - 10.0 * collision
        recovering = (speed_kmh < 3.0) & (rng.random((E, 2)) < 0.5)
        for c, name in enumerate(("v1", "v2")):
            rows.append(
                {
                    "episode": np.arange(E),
                    "step": np.full(E, t),
                    "vehicle": np.full(E, name, dtype=object),
                    "speed_kmh": speed_kmh[:, c],
                    "position_x": x[:, c],
                    "position_y": y[:, c],
                    "position_z": np.zeros(E),
                    "velocity_x": u[:, c] * np.cos(yaw[:, c]),
                    "velocity_y": u[:, c] * np.sin(yaw[:, c]),
                    "velocity_z": np.zeros(E),
                    "yaw": yaw[:, c],
                    "steer": steer[:, c],
                    "throttle": thr[:, c],
                    "brake": np.zeros(E),
                    "reverse": thr[:, c] < 0,
                    "off_road": off_road[:, c],
                    "collision": collision[:, c],
                    "collision_impulse": collision[:, c] * 50.0,
                    "collision_with": np.where(collision[:, c], "vehicle", "none"),
                    "reward": reward[:, c],
                    "respawned": np.full(E, t == 0),
                    "recovering": recovering[:, c],
                    **obstacles[c],
                }
            )
    df = pd.concat([pd.DataFrame(r) for r in rows], ignore_index=True)
    if drop_fraction > 0:
        drop = (df["vehicle"] == "v2") & (rng.random(len(df)) < drop_fraction)
        df = df[~drop]
    return df.sort_values(["episode", "step", "vehicle"], kind="stable").reset_index(drop=True)
