"""Scripted ego drivers: a pure-pursuit lane follower with simple car following.

Used to collect data (VAE frames, causal logs, behaviour-cloning pairs), as the rollout
command's default driver and as a reference policy. Perturbation bursts (``PERTURBATION_KINDS``)
make the data cover the off-lane, stalled and near-collision states the learned policies will
visit; ``LaneFollower.last_expert_action`` keeps the clean pure-pursuit action next to the
executed one, so perturbed data still carries expert labels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crrl_mj.assets import vehicle as car
from crrl_mj.assets.roads.lanes import LaneGraph, wrap_angle

KMH_PER_THROTTLE = car.MAX_THROTTLE * car.FORWARD_TOP_SPEED_KMH  # 24 km/h per unit action

#: Perturbation bursts a LaneFollower can draw (what each does to the executed action):
#: ``steer``   hard constant steer (|steer| 0.4-1.0) at throttle 0.6, 5-29 steps: off-lane;
#: ``stop``    zero steer and throttle, 5-29 steps: stalled;
#: ``reverse`` steer +-0.3, throttle -0.3 (reverse gear), 5-29 steps;
#: ``drift``   the expert's action plus a constant steer offset (|offset| 0.15-0.35), 20-68
#:             steps: sustained off-centre driving that stays mostly on the road;
#: ``chase``   pure pursuit aimed at the other ego at throttle 0.7, no yielding, 10-34 steps:
#:             near-collision and collision states (falls back to ``steer`` without a target).
PERTURBATION_KINDS = ("steer", "stop", "reverse", "drift", "chase")
#: The kinds drawn by default (the original three; keeps earlier seeded runs unchanged).
DEFAULT_PERTURBATION_KINDS = ("steer", "stop", "reverse")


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
    perturb_kinds: tuple[str, ...] = DEFAULT_PERTURBATION_KINDS  # drawn uniformly

    def __post_init__(self) -> None:
        self.rng = self.rng or np.random.default_rng(0)
        bad = [k for k in self.perturb_kinds if k not in PERTURBATION_KINDS]
        if bad or not self.perturb_kinds:
            raise ValueError(f"perturb_kinds {tuple(self.perturb_kinds)!r}: each must be one of "
                             f"{', '.join(PERTURBATION_KINDS)} (at least one)")
        self.perturb_kinds = tuple(self.perturb_kinds)
        self._burst = 0
        self._burst_kind = ""
        self._burst_action = np.zeros(2)
        #: (steer, throttle) the unperturbed pure pursuit chose at the last ``act`` call
        self.last_expert_action = np.zeros(2)
        #: whether the last ``act`` returned a perturbation instead of the expert action
        self.last_perturbed = False
        #: kind of the perturbation returned by the last ``act`` ("" when unperturbed)
        self.last_perturbation = ""

    def reset(self) -> None:
        self._burst = 0
        self._burst_kind = ""
        self.last_expert_action = np.zeros(2)
        self.last_perturbed = False
        self.last_perturbation = ""

    def _pursuit_steer(self, xy: np.ndarray, yaw: float, target: np.ndarray) -> float:
        """Pure-pursuit steer action (right positive, in [-1, 1]) towards ``target``."""
        alpha = float(wrap_angle(np.arctan2(target[1] - xy[1], target[0] - xy[0]) - yaw))
        ld = max(float(np.linalg.norm(target - xy)), 1e-3)
        delta = np.arctan(2.0 * car.WHEELBASE_M * np.sin(alpha) / ld)  # left positive
        return float(np.clip(-delta / car.MAX_STEER_RAD, -1.0, 1.0))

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
        """(steer, throttle) for this vehicle from an environment observation dict.

        Also sets ``last_expert_action`` (the clean pure-pursuit action for this observation,
        whatever is returned), ``last_perturbed`` and ``last_perturbation``. A burst drawn at
        one step starts at the next.
        """
        v = self.vehicle
        xy = np.asarray(obs[f"{v}/position"])[:2]
        yaw = float(obs[f"{v}/yaw"])
        steer = self._pursuit_steer(xy, yaw, self.lookahead_point(xy, yaw))
        speed = self.target_speed_kmh
        if other_xy is not None:
            rel = np.asarray(other_xy)[:2] - xy
            ahead = rel @ np.array([np.cos(yaw), np.sin(yaw)])
            lateral = abs(rel @ np.array([-np.sin(yaw), np.cos(yaw)]))
            if 0.0 < ahead < self.follow_distance_m and lateral < 2.5:
                speed = min(speed, max(0.0, (ahead - 6.0) * 3.0))
        action = np.array([steer, np.clip(speed / KMH_PER_THROTTLE, 0.0, 1.0)])
        self.last_expert_action = action.copy()
        if self._burst > 0:
            self._burst -= 1
            self.last_perturbed, self.last_perturbation = True, self._burst_kind
            if self._burst_kind == "drift":  # an offset on the expert, re-applied every step
                return np.clip(action + self._burst_action, -1.0, 1.0)
            if self._burst_kind == "chase" and other_xy is not None:
                return np.array([self._pursuit_steer(xy, yaw, np.asarray(other_xy)[:2]), 0.7])
            return self._burst_action.copy()
        self.last_perturbed, self.last_perturbation = False, ""
        if self.perturb_prob and self.rng.random() < self.perturb_prob:
            self._start_burst(chase_possible=other_xy is not None)
        return action

    def _start_burst(self, *, chase_possible: bool) -> None:
        rng = self.rng
        # draw order (length, kind, parameters) as in the original three-kind driver, so a
        # seeded run with the default kinds is unchanged
        length = int(rng.integers(5, 30))
        kind = self.perturb_kinds[int(rng.integers(len(self.perturb_kinds)))]
        if kind == "chase" and not chase_possible:
            kind = "steer"
        self._burst = length
        if kind == "steer":
            self._burst_action = np.array([rng.choice([-1.0, 1.0]) * rng.uniform(0.4, 1.0), 0.6])
        elif kind == "stop":
            self._burst_action = np.array([0.0, 0.0])
        elif kind == "reverse":
            self._burst_action = np.array([rng.uniform(-0.3, 0.3), -0.3])
        elif kind == "drift":
            self._burst = 2 * length + 10  # 20-68 steps
            self._burst_action = np.array([rng.choice([-1.0, 1.0]) * rng.uniform(0.15, 0.35), 0.0])
        else:  # chase: the action is recomputed every step from the other ego's position
            self._burst = length + 5  # 10-34 steps
            self._burst_action = np.zeros(2)
        self._burst_kind = kind


def pair_drivers(env, *, target_speed_kmh: float = 20.0, perturb_prob: float = 0.0,
                 seed: int = 0, perturb_kinds: tuple[str, ...] = DEFAULT_PERTURBATION_KINDS,
                 ) -> tuple[LaneFollower, LaneFollower]:
    """Lane followers for V1 and V2 of a crrl_mj environment."""
    lanes = env.task.world.lanes
    rng = np.random.default_rng(seed)
    return tuple(LaneFollower(lanes, v, target_speed_kmh=target_speed_kmh, perturb_prob=perturb_prob,
                              rng=np.random.default_rng(rng.integers(2**31)),
                              perturb_kinds=tuple(perturb_kinds)) for v in ("v1", "v2"))


def joint_action(drivers, obs: dict) -> np.ndarray:
    """(2, 2) action for both egos, each following its lane and yielding to the other."""
    p1, p2 = obs["v1/position"], obs["v2/position"]
    return np.stack([drivers[0].act(obs, p2), drivers[1].act(obs, p1)])
