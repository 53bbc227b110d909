"""Scripted ego drivers: a pure-pursuit lane follower with simple car following.

Used to collect data (VAE frames, causal logs), as the rollout command's default driver and
as a reference policy. Perturbations (random steer bursts, stops) make the data cover the
off-lane, stalled and near-collision states the learned policies will visit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crrl_mj.assets import vehicle as car
from crrl_mj.assets.roads.lanes import LaneGraph, wrap_angle

KMH_PER_THROTTLE = car.MAX_THROTTLE * car.FORWARD_TOP_SPEED_KMH  # 24 km/h per unit action


@dataclass
class LaneFollower:
    """Pure pursuit on the lane graph for one ego (``vehicle`` = "v1" or "v2")."""

    lanes: LaneGraph
    vehicle: str
    target_speed_kmh: float = 20.0
    lookahead_m: float = 6.0
    follow_distance_m: float = 12.0
    perturb_prob: float = 0.0  # chance per step of starting a perturbation burst
    rng: np.random.Generator | None = None

    def __post_init__(self) -> None:
        self.rng = self.rng or np.random.default_rng(0)
        self._burst = 0
        self._burst_action = np.zeros(2)

    def reset(self) -> None:
        self._burst = 0

    def lookahead_point(self, xy: np.ndarray, yaw: float) -> np.ndarray:
        q = self.lanes.query(xy, yaw)
        lane = self.lanes.lanes[int(q.lane_id)]
        s = lane.s[int(q.waypoint) - int(np.searchsorted(self.lanes.lane_of, q.lane_id))]
        ahead = s + self.lookahead_m
        while ahead > lane.length and lane.successors:
            ahead -= lane.length
            lane = self.lanes.lanes[lane.successors[0]]
        (pt, _) = lane.pose_at(ahead)
        return np.asarray(pt)

    def act(self, obs: dict, other_xy: np.ndarray | None = None) -> np.ndarray:
        """(steer, throttle) for this vehicle from an environment observation dict."""
        v = self.vehicle
        xy = np.asarray(obs[f"{v}/position"])[:2]
        yaw = float(obs[f"{v}/yaw"])
        target = self.lookahead_point(xy, yaw)
        alpha = float(wrap_angle(np.arctan2(target[1] - xy[1], target[0] - xy[0]) - yaw))
        ld = max(float(np.linalg.norm(target - xy)), 1e-3)
        delta = np.arctan(2.0 * car.WHEELBASE_M * np.sin(alpha) / ld)  # left positive
        steer = float(np.clip(-delta / car.MAX_STEER_RAD, -1.0, 1.0))  # action: right positive
        speed = self.target_speed_kmh
        if other_xy is not None:
            rel = np.asarray(other_xy)[:2] - xy
            ahead = rel @ np.array([np.cos(yaw), np.sin(yaw)])
            lateral = abs(rel @ np.array([-np.sin(yaw), np.cos(yaw)]))
            if 0.0 < ahead < self.follow_distance_m and lateral < 2.5:
                speed = min(speed, max(0.0, (ahead - 6.0) * 3.0))
        action = np.array([steer, np.clip(speed / KMH_PER_THROTTLE, 0.0, 1.0)])
        if self._burst > 0:
            self._burst -= 1
            return self._burst_action.copy()
        if self.perturb_prob and self.rng.random() < self.perturb_prob:
            self._burst = int(self.rng.integers(5, 30))
            kind = self.rng.integers(3)
            self._burst_action = (
                np.array([self.rng.choice([-1.0, 1.0]) * self.rng.uniform(0.4, 1.0), 0.6]) if kind == 0
                else np.array([0.0, 0.0]) if kind == 1 else np.array([self.rng.uniform(-0.3, 0.3), -0.3]))
        return action


def pair_drivers(env, *, target_speed_kmh: float = 20.0, perturb_prob: float = 0.0,
                 seed: int = 0) -> tuple[LaneFollower, LaneFollower]:
    """Lane followers for V1 and V2 of a crrl_mj environment."""
    lanes = env.task.world.lanes
    rng = np.random.default_rng(seed)
    return tuple(LaneFollower(lanes, v, target_speed_kmh=target_speed_kmh, perturb_prob=perturb_prob,
                              rng=np.random.default_rng(rng.integers(2**31))) for v in ("v1", "v2"))


def joint_action(drivers, obs: dict) -> np.ndarray:
    """(2, 2) action for both egos, each following its lane and yielding to the other."""
    p1, p2 = obs["v1/position"], obs["v2/position"]
    return np.stack([drivers[0].act(obs, p2), drivers[1].act(obs, p1)])
