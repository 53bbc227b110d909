"""Telemetry table -> one discretised row per (episode, step) (docs/causal.md, "Preprocessing").

Input: the long format of ``crrl_mj.telemetry.reader.episode_table`` (one row per telemetry
message, column ``vehicle`` in {"v1", "v2"}). Output: a wide table with one row per
(episode, step), the V1 and V2 streams outer-joined so a step logged by only one car is
kept (the other car's columns are missing there; pgmpy skips missing cells per CPD).

Bin thresholds
--------------
The paper names the bins but gives no numbers; the thresholds below are ours, chosen from
the quantities the rest of the system pivots on (each constant says why). A value ``x``
falls in bin ``i`` when ``edges[i-1] <= x < edges[i]``.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from crrl_mj.causal import features

VEHICLES = ("v1", "v2")
BINARY_STATES = (0, 1)


@dataclass(frozen=True)
class Bins:
    """Right-open bins: ``labels[i]`` covers ``[edges[i-1], edges[i])``."""

    edges: tuple[float, ...]
    labels: tuple[str, ...]
    unit: str = ""

    def __post_init__(self) -> None:
        if len(self.labels) != len(self.edges) + 1:
            raise ValueError("Bins need exactly one more label than edges")
        if list(self.edges) != sorted(self.edges):
            raise ValueError("Bin edges must be increasing")

    def codes(self, values: np.ndarray) -> np.ndarray:
        """Bin index per value (int64); -1 for NaN."""
        x = np.asarray(values, dtype=float)
        idx = np.searchsorted(np.asarray(self.edges, dtype=float), x, side="right")
        return np.where(np.isnan(x), -1, idx)

    def code(self, value: float) -> int:
        """Scalar fast path (the risk hot path); -1 for NaN."""
        if value != value:  # NaN
            return -1
        return bisect.bisect_right(self.edges, value)

    def discretise(self, values: np.ndarray) -> np.ndarray:
        """Labels (object array); ``None`` for NaN."""
        lut = np.array([*self.labels, None], dtype=object)
        return lut[self.codes(values)]  # -1 picks the trailing None


#: Speed in km/h. 1 km/h is the stall threshold of the telemetry, 5 km/h the arbiter's
#: recovery-success speed and pool boundary, 15 km/h the lower edge of the cruise band
#: (pretraining reward is flat between 15 and 22 km/h).
SPEED_KMH_BINS = Bins((1.0, 5.0, 15.0), ("stopped", "slow", "medium", "fast"), "km/h")
#: Steering command in [-1, 1]; negative = left (CARLA's convention, which the recovery
#: pools follow). The paper files the pool's -0.3 "left-turn reverse" under hard_left, and
#: the 0.9/0.1 blending means an applied steer only approaches a -0.3 command, so hard turns
#: start at |0.2|; |steer| < 0.05 is straight.
STEER_BINS = Bins(
    (-0.2, -0.05, 0.05, 0.2), ("hard_left", "left", "straight", "right", "hard_right")
)
#: |throttle| in [0, 1] (reverse counts by magnitude: the paper files the -0.3 reverse
#: command under "medium"). Forward commands above 0.5 are "high".
THROTTLE_BINS = Bins((0.05, 0.5), ("no_throttle", "medium", "high"))
#: Longitudinal acceleration of |v| between consecutive steps, m/s^2. +-0.5 absorbs jitter;
#: 3 m/s^2 is a firm brake / strong launch for a 1.5 t car.
ACCEL_MPS2_BINS = Bins(
    (-3.0, -0.5, 0.5, 3.0), ("hard_brake", "decel", "constant", "accel", "hard_accel"), "m/s^2"
)
#: Per-step reward. Pretraining reward is in [0, 1] with -10 terminals; |r| < 0.01 is zero.
REWARD_BINS = Bins((-0.01, 0.01, 0.5), ("negative", "zero", "positive", "high"))
#: Critic-value proxy: (1 - gamma) * discounted return-to-go, i.e. the average future reward
#: per step in reward units (see ``state_value_proxy``), unless the log has a ``value``.
STATE_VALUE_BINS = Bins((0.25, 0.75), ("low", "medium", "high"))
#: Centre distance between the cars, m. A car is 4.5 m long: < 5 m is touching range;
#: straight-road spawns are 41 m apart (far).
DISTANCE_M_BINS = Bins((5.0, 10.0, 20.0, 40.0), ("critical", "close", "near", "moderate", "far"), "m")
#: Time to collision, s; inf (not closing) is no_risk.
TTC_S_BINS = Bins(
    (1.5, 3.0, 6.0, np.inf), ("imminent", "urgent", "warning", "safe", "no_risk"), "s"
)
#: Closing speed, m/s (positive = getting closer); 5 m/s = 18 km/h, about one car at cruise.
RELATIVE_VELOCITY_BINS = Bins(
    (-features.APPROACH_SPEED_MPS, features.APPROACH_SPEED_MPS, 5.0),
    ("separating", "steady", "closing", "closing_fast"),
    "m/s",
)
#: Absolute heading difference, rad: same direction, crossing (T-junction ~90 deg),
#: opposite (straight road 180 deg, roundabout 165 deg).
HEADING_DIFF_BINS = Bins(
    (np.radians(30.0), np.radians(150.0)), ("aligned", "crossing", "opposite"), "rad"
)
#: Gap from the bumper to the nearest obstacle in a direction of travel, m
#: (``crrl_mj.envs.obstacles``; 20 m = nothing seen). < 0.5 m is contact range, 2 m is what a
#: car covers in 1 s at 7 km/h, 5 m one car length, beyond 12 m nothing is reachable within
#: the 1 s outcome horizon at recovery speeds.
OBSTACLE_M_BINS = Bins((0.5, 2.0, 5.0, 12.0), ("contact", "close", "near", "far", "clear"), "m")
#: Closing speed on that obstacle, m/s (positive = the gap shrinks). |v| < 0.3 m/s is
#: "steady" (a prop or a queued car in front of a stopped ego), below -0.3 the obstacle
#: draws away (a car driving off after a rear-end touch: in the recovery logs a stopped car
#: facing a receding car almost never hits it within 1 s, facing a steady one it often does).
OBSTACLE_CLOSING_BINS = Bins((-0.3, 0.3, 3.0), ("receding", "steady", "closing", "closing_fast"), "m/s")
#: Obstacle classes (``crrl_mj.envs.obstacles.OBSTACLE_CLASSES``).
OBSTACLE_CLASSES = ("none", "vehicle", "pedestrian", "static", "wall")
#: Direction of the commanded motion: throttle below -FORWARD_THROTTLE (or the reverse
#: gear) is reverse; everything else, including no throttle, counts as forward.
DIRECTIONS = ("forward", "reverse")
#: How the other car moves, seen from this one: "stopped" below 1 km/h, else by the angle
#: between its velocity and the line from it to this car: "toward" (< 60 deg), "away"
#: (> 120 deg) or "crossing".
OTHER_MOTIONS = ("stopped", "toward", "crossing", "away")
OTHER_STOPPED_MPS = features.OTHER_STOPPED_MPS
#: Outcome horizon: ``{v}_collision`` / ``{v}_off_road`` / ``{v}_failure`` are about the next H
#: control steps (20 steps = 1 s, cut at a respawn), the question the arbiter asks of a
#: candidate it holds for several steps. The same-step flags stay in
#: ``{v}_collision_now`` / ``{v}_off_road_now`` (raw columns, not nodes).
OUTCOME_HORIZON_STEPS = 20
#: ... and "within" means in contact (off the road) in the last OUTCOME_TAIL_STEPS steps of
#: that window (t+16 .. t+20): after holding a candidate for 1 s, is the car still or newly
#: failing? (``future_any``). A car that touched an obstacle and reversed away scores 0; one
#: that keeps pushing into it scores 1.
OUTCOME_TAIL_STEPS = 5
#: Raw obstacle columns of the telemetry and the value assumed when a log lacks them.
OBSTACLE_DEFAULTS: dict[str, object] = {
    "front_obstacle_m": 20.0, "front_obstacle_closing_mps": 0.0, "front_obstacle_class": "none",
    "rear_obstacle_m": 20.0, "rear_obstacle_closing_mps": 0.0, "rear_obstacle_class": "none",
}  # fmt: skip

#: is_turn / is_brake / is_forward indicator thresholds.
TURN_STEER_ABS = 0.05
BRAKE_ON = 0.1
FORWARD_THROTTLE = 0.05
#: Discount for the state-value proxy (PPO gamma, docs/training.md).
VALUE_GAMMA = 0.99

#: Bins of every per-vehicle ``_cat``-like node, by node suffix.
VEHICLE_BINS: dict[str, Bins] = {
    "throttle_cat": THROTTLE_BINS,
    "steer_cat": STEER_BINS,
    "speed_cat": SPEED_KMH_BINS,
    "accel_cat": ACCEL_MPS2_BINS,
    "reward_cat": REWARD_BINS,
    "reward_prev": REWARD_BINS,
    "state_value": STATE_VALUE_BINS,
    "throttle_next": THROTTLE_BINS,
    "steer_next": STEER_BINS,
    "throttle_prev": THROTTLE_BINS,
    "steer_prev": STEER_BINS,
}
VEHICLE_BINS.update({
    "front_dist_cat": OBSTACLE_M_BINS, "rear_dist_cat": OBSTACLE_M_BINS, "path_dist_cat": OBSTACLE_M_BINS,
    "front_closing_cat": OBSTACLE_CLOSING_BINS, "rear_closing_cat": OBSTACLE_CLOSING_BINS,
    "path_closing_cat": OBSTACLE_CLOSING_BINS,
})  # fmt: skip
#: Per-vehicle categorical nodes that are not binned numbers.
VEHICLE_CATEGORICAL: dict[str, tuple[str, ...]] = {
    "direction": DIRECTIONS,
    "front_class": OBSTACLE_CLASSES,
    "rear_class": OBSTACLE_CLASSES,
    "path_class": OBSTACLE_CLASSES,
    "other_motion": OTHER_MOTIONS,
}
VEHICLE_BINARY = ("collision", "off_road", "respawned", "recovering", "failure")
#: ``{v}_contact_now``: 0 no contact this step, 1 touching something (a prop, a wall, a
#: pedestrian, a parked or slow car: such contacts mostly persist), 2 touching a vehicle that
#: moves faster than 1 m/s (``contact_moving`` in the telemetry, ``crrl_mj.envs.proximity``:
#: a passing car that grazes a stopped ego is usually gone 1 s later). Logs without the
#: column read every contact as 1.
CONTACT_STATES = (0, 1, 2)
#: Bins of the shared (inter-vehicle) nodes.
SHARED_BINS: dict[str, Bins] = {
    "distance_cat": DISTANCE_M_BINS,
    "ttc_cat": TTC_S_BINS,
    "relative_velocity_cat": RELATIVE_VELOCITY_BINS,
    "heading_diff_cat": HEADING_DIFF_BINS,
}
SHARED_CATEGORICAL: dict[str, tuple[str, ...]] = {"v2_relative_to_v1": features.RELATIVE_POSITIONS}
SHARED_BINARY = ("is_approaching",)

REQUIRED_COLUMNS = (
    "episode", "step", "vehicle", "speed_kmh", "position_x", "position_y", "yaw",
    "steer", "throttle", "collision", "off_road",
)  # fmt: skip
#: Optional columns and the value assumed when a log lacks them.
OPTIONAL_DEFAULTS: dict[str, object] = {
    "brake": 0.0,
    "reverse": False,
    "reward": 0.0,
    "respawned": False,
    "recovering": False,
}


def node_states() -> dict[str, list]:
    """Declared states of every node (so no bin is impossible, even if never seen)."""
    states: dict[str, list] = {}
    for v in VEHICLES:
        for suffix, bins in VEHICLE_BINS.items():
            states[f"{v}_{suffix}"] = list(bins.labels)
        for suffix, labels in VEHICLE_CATEGORICAL.items():
            states[f"{v}_{suffix}"] = list(labels)
        for suffix in VEHICLE_BINARY:
            states[f"{v}_{suffix}"] = list(BINARY_STATES)
        states[f"{v}_contact_now"] = list(CONTACT_STATES)
    for name, bins in SHARED_BINS.items():
        states[name] = list(bins.labels)
    for name, labels in SHARED_CATEGORICAL.items():
        states[name] = list(labels)
    for name in SHARED_BINARY:
        states[name] = list(BINARY_STATES)
    return states


def _binary(series: pd.Series) -> np.ndarray:
    """0/1 ints from bools, numbers or "true"/"false" strings (CSV round trips)."""
    if series.dtype == object:
        s = series.map(lambda x: str(x).strip().lower() in ("1", "true", "yes", "1.0"))
        return s.to_numpy(dtype=np.int64)
    return (pd.to_numeric(series, errors="coerce").fillna(0).to_numpy() != 0).astype(np.int64)


def _shifted(codes: pd.Series, groups: pd.Series, periods: int, fill: object) -> pd.Series:
    out = codes.groupby(groups, sort=False).shift(periods)
    return out.where(out.notna(), fill).astype(object)


def state_value_proxy(reward: np.ndarray, episode: np.ndarray, gamma: float = VALUE_GAMMA) -> np.ndarray:
    """(1 - gamma) * sum_k gamma^k r_{t+k} within each episode (rows sorted by step).

    A Monte-Carlo stand-in for the critic's V(s) when the log has no value column, scaled
    to per-step reward units so the bins do not depend on the episode length.
    """
    out = np.empty(len(reward))
    acc = 0.0
    for i in range(len(reward) - 1, -1, -1):
        if i == len(reward) - 1 or episode[i] != episode[i + 1]:
            acc = 0.0
        acc = reward[i] + gamma * acc
        out[i] = (1.0 - gamma) * acc
    return out


def future_any(flags: np.ndarray, episode: np.ndarray, respawned_flag: np.ndarray,
               horizon: int = OUTCOME_HORIZON_STEPS, tail: int | None = None) -> np.ndarray:
    """Outcome labels over a look-ahead window, per row of one vehicle's steps sorted by
    (episode, step). Returns int64.

    ``tail=None``: 1 where ``flags`` is set in any of the next ``horizon`` rows (t+1 .. t+H) of
    the same life. ``tail=k``: 1 where it is set in the last ``k`` rows of that window
    (t+H-k+1 .. t+H): "still / newly failing after holding the action for H steps", which
    separates an action that ends a contact from one that keeps pushing into the obstacle.
    A life ends at the row before a ``respawned_flag`` row or at the episode's end; when the
    window runs past a life that ended on a flagged row (an episode cut at its first
    failure), the failure is taken to persist. NaN flags count as 0.
    """
    f = np.nan_to_num(np.asarray(flags, dtype=float)) > 0
    n = len(f)
    life_end = np.empty(n, dtype=np.int64)
    end = n - 1
    for i in range(n - 1, -1, -1):
        if i < n - 1 and (episode[i + 1] != episode[i] or respawned_flag[i + 1]):
            end = i
        life_end[i] = end
    csum = np.concatenate([[0], np.cumsum(f)])
    idx = np.arange(n)
    win_hi = idx + horizon  # last row of the window (inclusive)
    cut = win_hi > life_end
    if tail is None:
        lo = np.minimum(idx + 1, life_end + 1)
    else:
        lo = np.minimum(idx + horizon - tail + 1, life_end + 1)
        # a window cut by a life that ended failing: any failure after t counts
        ended_failing = f[life_end]
        lo = np.where(cut & ended_failing, np.minimum(idx + 1, life_end + 1), lo)
    hi = np.minimum(win_hi + 1, life_end + 1)
    return ((csum[hi] - csum[np.minimum(lo, hi)]) > 0).astype(np.int64)


def other_motion_label(dp: np.ndarray, v_other: np.ndarray) -> np.ndarray:
    """``OTHER_MOTIONS`` label of the other car; ``dp`` = other minus this car, (..., 2)."""
    dp = np.asarray(dp, dtype=float)
    v = np.asarray(v_other, dtype=float)
    speed = np.linalg.norm(v, axis=-1)
    dist = np.linalg.norm(dp, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.sum(-dp * v, axis=-1) / (speed * dist)  # velocity towards this car
    out = np.full(speed.shape, "crossing", dtype=object)
    out[cos > 0.5] = "toward"
    out[cos < -0.5] = "away"
    out[speed < OTHER_STOPPED_MPS] = "stopped"
    out[~np.isfinite(speed) | ~np.isfinite(dist)] = None
    return out


def direction_label(throttle: np.ndarray, reverse: np.ndarray | None = None) -> np.ndarray:
    """"reverse" where throttle < -FORWARD_THROTTLE (or the reverse flag), else "forward"."""
    t = np.asarray(throttle, dtype=float)
    rev = t < -FORWARD_THROTTLE
    if reverse is not None:
        rev = rev | (np.asarray(reverse, dtype=bool) & (t < 0))
    out = np.where(rev, "reverse", "forward").astype(object)
    out[np.isnan(t)] = None
    return out


def vehicle_stream(df: pd.DataFrame, vehicle: str) -> pd.DataFrame:
    """Per-vehicle derived columns (unprefixed), sorted by (episode, step)."""
    d = df[df["vehicle"] == vehicle].copy()
    d = d.sort_values(["episode", "step"], kind="stable")
    # A re-sent message must not count twice.
    d = d.drop_duplicates(["episode", "step"], keep="last").reset_index(drop=True)
    for col, default in OPTIONAL_DEFAULTS.items():
        if col not in d.columns:
            d[col] = default
    for col in ("speed_kmh", "steer", "throttle", "brake", "reward", "yaw"):
        d[col] = pd.to_numeric(d[col], errors="coerce").astype(float)
    ep = d["episode"]
    steer = d["steer"].to_numpy()
    throttle = d["throttle"].to_numpy()
    reverse = _binary(d["reverse"]).astype(bool) | (throttle < 0)

    out = pd.DataFrame({"episode": ep, "step": d["step"]})
    for col in ("speed_kmh", "position_x", "position_y", "yaw", "steer", "throttle"):
        out[col] = pd.to_numeric(d[col], errors="coerce").astype(float)
    for col in ("velocity_x", "velocity_y"):
        if col in d.columns:
            out[col] = pd.to_numeric(d[col], errors="coerce").astype(float)
    out["reward"] = d["reward"].fillna(0.0)
    out["is_forward"] = ((throttle > FORWARD_THROTTLE) & ~reverse).astype(np.int64)
    out["is_turn"] = (np.abs(steer) > TURN_STEER_ABS).astype(np.int64)
    out["is_brake"] = (d["brake"].fillna(0.0).to_numpy() > BRAKE_ON).astype(np.int64)

    collision_now = _binary(d["collision"])
    off_road_now = _binary(d["off_road"])
    respawned_flag = _binary(d["respawned"])
    out["collision_now"] = collision_now
    out["off_road_now"] = off_road_now
    # The node: in contact this step (the state the arbiter sees when it ranks actions; a
    # car stuck against something it cannot see ahead or behind is in contact now).
    moving = _binary(d["contact_moving"]) if "contact_moving" in d.columns else np.zeros(len(d), dtype=np.int64)
    out["contact_now"] = collision_now * (1 + moving)
    ep_arr = ep.to_numpy()
    collision = future_any(collision_now, ep_arr, respawned_flag, tail=OUTCOME_TAIL_STEPS)
    off_road = future_any(off_road_now, ep_arr, respawned_flag, tail=OUTCOME_TAIL_STEPS)
    out["collision"] = collision
    out["off_road"] = off_road
    out["failure"] = collision | off_road
    out["recovering"] = _binary(d["recovering"])
    # The telemetry flags the *first step after* a reset; the node means "this step ends in
    # a reset", so collision -> respawned points forward in time.
    nxt = pd.Series(respawned_flag).shift(-1).fillna(0).astype(np.int64).to_numpy()
    out["respawned"] = nxt
    out["respawned_flag"] = respawned_flag

    # Acceleration of |v| from consecutive steps; undefined at an episode start, a respawn
    # or a gap, where it is taken as constant (the jump is a teleport, not a manoeuvre).
    speed_mps = out["speed_kmh"].to_numpy() / 3.6
    prev_speed = pd.Series(speed_mps).groupby(ep.to_numpy()).shift(1).to_numpy()
    dstep = d["step"].diff().to_numpy()
    with np.errstate(invalid="ignore"):
        accel = (speed_mps - prev_speed) / (features.DT_S * np.where(dstep > 0, dstep, np.nan))
    accel[respawned_flag.astype(bool) | np.isnan(accel)] = 0.0
    accel[np.isnan(speed_mps)] = np.nan
    out["accel_mps2"] = accel

    if "value" in d.columns:
        out["state_value_raw"] = pd.to_numeric(d["value"], errors="coerce").astype(float)
    else:
        out["state_value_raw"] = state_value_proxy(out["reward"].to_numpy(), ep.to_numpy())

    # Obstacles ahead / behind (crrl_mj.envs.obstacles) and the one in the commanded path.
    for col, default in OBSTACLE_DEFAULTS.items():
        if col not in d.columns:
            d[col] = default
    direction = direction_label(throttle, reverse)
    out["direction"] = direction
    forward = direction == "forward"
    for side in ("front", "rear"):
        dist = pd.to_numeric(d[f"{side}_obstacle_m"], errors="coerce").astype(float).to_numpy()
        closing = pd.to_numeric(d[f"{side}_obstacle_closing_mps"], errors="coerce").astype(float).to_numpy()
        cls = d[f"{side}_obstacle_class"].to_numpy(dtype=object)
        if f"{side}_near_m" in d.columns:  # the party beside this half of the car, if nearer
            near = pd.to_numeric(d[f"{side}_near_m"], errors="coerce").astype(float).fillna(features.NEAR_MISS_M)
            near_closing = pd.to_numeric(d[f"{side}_near_closing_mps"], errors="coerce").astype(float).fillna(0.0)
            dist, closing, cls = features.fold_near(dist, closing, cls, near.to_numpy(), near_closing.to_numpy(),
                                                    d[f"{side}_near_class"].to_numpy(dtype=object))
        cls = np.where(pd.Series(cls).isin(OBSTACLE_CLASSES).to_numpy(), cls, None)
        out[f"{side}_obstacle_m"] = dist
        out[f"{side}_obstacle_closing_mps"] = closing
        out[f"{side}_dist_cat"] = OBSTACLE_M_BINS.discretise(dist)
        out[f"{side}_closing_cat"] = OBSTACLE_CLOSING_BINS.discretise(closing)
        out[f"{side}_class"] = cls
    for kind in ("dist_cat", "closing_cat", "class"):
        out[f"path_{kind}"] = np.where(forward, out[f"front_{kind}"], out[f"rear_{kind}"])
        out.loc[pd.isna(direction), f"path_{kind}"] = None

    out["throttle_cat"] = THROTTLE_BINS.discretise(np.abs(throttle))
    out["steer_cat"] = STEER_BINS.discretise(steer)
    out["speed_cat"] = SPEED_KMH_BINS.discretise(out["speed_kmh"].to_numpy())
    out["accel_cat"] = ACCEL_MPS2_BINS.discretise(accel)
    out["reward_cat"] = REWARD_BINS.discretise(out["reward"].to_numpy())
    out["state_value"] = STATE_VALUE_BINS.discretise(out["state_value_raw"].to_numpy())
    # Before the first step the previous command is zero (blending starts from 0) and the
    # previous reward is zero; after the last step the next command is assumed held.
    out["throttle_prev"] = _shifted(out["throttle_cat"], ep, 1, "no_throttle")
    out["steer_prev"] = _shifted(out["steer_cat"], ep, 1, "straight")
    out["reward_prev"] = _shifted(out["reward_cat"], ep, 1, "zero")
    out["throttle_next"] = _shifted(out["throttle_cat"], ep, -1, None)
    out["steer_next"] = _shifted(out["steer_cat"], ep, -1, None)
    out["throttle_next"] = out["throttle_next"].where(out["throttle_next"].notna(), out["throttle_cat"])
    out["steer_next"] = out["steer_next"].where(out["steer_next"].notna(), out["steer_cat"])
    return out


def table_from_telemetry(df: pd.DataFrame, *, kalman: bool = True) -> pd.DataFrame:
    """Long telemetry table -> one row per (episode, step) with every node column.

    Node columns are named as in ``node_states()`` (``v1_speed_cat`` ..., shared
    ``distance_cat`` ...); raw helper columns (``v1_speed_kmh``, ``distance_m``,
    ``ttc_s`` ...) are kept for inspection and for matching states in interventional
    validation. ``kalman=False`` uses finite-difference velocities instead of the filter.

    Raises ``ValueError`` naming missing columns or unknown vehicle ids.
    """
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"telemetry table lacks columns {missing}")
    unknown = sorted(set(map(str, df["vehicle"].unique())) - set(VEHICLES))
    if unknown:
        raise ValueError(f"unknown vehicle ids {unknown}; expected {list(VEHICLES)}")

    streams = []
    for v in VEHICLES:
        s = vehicle_stream(df, v)
        streams.append(s.rename(columns={c: f"{v}_{c}" for c in s.columns if c not in ("episode", "step")}))
    # Outer join: a step seen by one car only is still data about that car.
    wide = pd.merge(streams[0], streams[1], on=["episode", "step"], how="outer", sort=True)
    wide = wide.reset_index(drop=True)

    dx = (wide["v2_position_x"] - wide["v1_position_x"]).to_numpy(dtype=float)
    dy = (wide["v2_position_y"] - wide["v1_position_y"]).to_numpy(dtype=float)
    wide["distance_m"] = np.hypot(dx, dy)
    wide["heading_diff_rad"] = features.heading_difference(
        wide["v1_yaw"].to_numpy(float), wide["v2_yaw"].to_numpy(float)
    )
    wide["v2_relative_to_v1"] = features.relative_position_label(dx, dy, wide["v1_yaw"].to_numpy(float))
    reset = (wide["v1_respawned_flag"].fillna(0) + wide["v2_respawned_flag"].fillna(0)).to_numpy() > 0
    if kalman:
        closing, ttc = features.kalman_ttc(
            wide["episode"].to_numpy(), wide["step"].to_numpy(), dx, dy, reset
        )
    else:
        ddx = pd.Series(dx).groupby(wide["episode"]).diff().to_numpy() / features.DT_S
        ddy = pd.Series(dy).groupby(wide["episode"]).diff().to_numpy() / features.DT_S
        closing = features.closing_speed(np.stack([dx, dy], -1), np.stack([ddx, ddy], -1))
        closing[np.isnan(ddx) | np.isnan(ddy)] = np.nan
        ttc = features.time_to_collision(wide["distance_m"].to_numpy(), closing)
    wide["closing_speed_mps"] = closing
    wide["ttc_s"] = ttc
    with np.errstate(invalid="ignore"):
        approaching = np.where(np.isnan(closing), np.nan, closing > features.APPROACH_SPEED_MPS)
    wide["distance_cat"] = DISTANCE_M_BINS.discretise(wide["distance_m"].to_numpy())
    wide["ttc_cat"] = TTC_S_BINS.discretise(ttc)
    wide["relative_velocity_cat"] = RELATIVE_VELOCITY_BINS.discretise(closing)
    wide["heading_diff_cat"] = HEADING_DIFF_BINS.discretise(wide["heading_diff_rad"].to_numpy())
    wide["is_approaching"] = pd.Series(approaching).map({0.0: 0, 1.0: 1}).astype(object)
    # The other car's motion seen from each car (velocities where logged, else positions'
    # finite differences).
    for v, o, sign in (("v1", "v2", 1.0), ("v2", "v1", -1.0)):
        if f"{o}_velocity_x" in wide.columns:
            vo = wide[[f"{o}_velocity_x", f"{o}_velocity_y"]].to_numpy(dtype=float)
        else:
            vo = np.stack([
                wide.groupby("episode")[f"{o}_position_{a}"].diff().to_numpy(dtype=float) / features.DT_S
                for a in ("x", "y")
            ], -1)  # fmt: skip
        dp = sign * np.stack([dx, dy], -1)  # other minus this car
        wide[f"{v}_other_motion"] = other_motion_label(dp, vo)

    # Binary node columns as objects of Python ints (NaN where the car is missing), so
    # they match the declared states [0, 1] exactly.
    for v in VEHICLES:
        for suffix in VEHICLE_BINARY:
            col = wide[f"{v}_{suffix}"]
            wide[f"{v}_{suffix}"] = col.map(lambda x: np.nan if pd.isna(x) else int(x)).astype(object)
    return wide


def node_frame(table: pd.DataFrame, nodes: list[str] | None = None) -> pd.DataFrame:
    """Just the node columns (the data the network is fitted on), as object dtype."""
    nodes = list(node_states()) if nodes is None else nodes
    missing = [n for n in nodes if n not in table.columns]
    if missing:
        raise ValueError(f"table lacks node columns {missing}; build it with table_from_telemetry")
    return table[nodes].astype(object)


def read_log(path: str | Path) -> pd.DataFrame:
    """One log file as a long telemetry table: .mcap (via ``crrl_mj.telemetry.reader``),
    .csv or .parquet (tables already in the reader's long format)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such log file: {path}")
    suffix = path.suffix.lower()
    if suffix == ".mcap":
        # Imported here: the reader is another subpackage and may pull in MCAP deps.
        from crrl_mj.telemetry import reader

        return reader.episode_table(path)
    if suffix == ".csv":
        return pd.read_csv(path)
    if suffix == ".parquet":
        return pd.read_parquet(path)
    raise ValueError(f"unsupported log type {path.suffix!r} for {path} (use .mcap, .csv or .parquet)")


def load_logs(paths: Iterable[str | Path]) -> pd.DataFrame:
    """Concatenate log files into one long table with episodes unique across files.

    Episode ids restart in every file, so each (file, episode) pair gets a new id; the
    originals are kept in ``source`` and ``source_episode``.
    """
    frames = []
    next_id = 0
    for path in paths:
        df = read_log(path).copy()
        if "episode" not in df.columns:
            raise ValueError(f"{path}: telemetry table has no 'episode' column")
        originals = pd.unique(df["episode"])
        mapping = {e: next_id + i for i, e in enumerate(originals)}
        next_id += len(originals)
        df["source"] = str(path)
        df["source_episode"] = df["episode"]
        df["episode"] = df["episode"].map(mapping)
        frames.append(df)
    if not frames:
        raise ValueError("no log files given")
    return pd.concat(frames, ignore_index=True)


# ------------------------------------------------------------------ interventional rows
#: Columns an interventions table (``python -m crrl_mj.envs.intervention``) must have for
#: ``intervention_rows``: the forced action, the rollout counts and the runtime state.
INTERVENTION_COLUMNS = (
    "steer", "throttle", "rollouts", "collisions", "state.speed_kmh", "state.distance_m", "state.ttc_s",
    "state.other_motion", "state.in_contact",
    *(f"state.{side}_obstacle_{k}" for side in ("front", "rear") for k in ("m", "closing_mps", "class")),
)  # fmt: skip


def _truthy(values: pd.Series) -> np.ndarray:
    return values.map(lambda x: x if isinstance(x, (bool, np.bool_)) else str(x).strip().lower()
                      in ("true", "1", "1.0")).to_numpy(dtype=bool)


def state_action_nodes(table: pd.DataFrame) -> pd.DataFrame:
    """Generic node columns (``steer_cat``, ``throttle_cat``, ``direction``, ``speed_cat``,
    ``distance_cat``, ``ttc_cat``, ``other_motion``, ``contact_now``, ``front_/rear_/path_``
    obstacle nodes) from rows holding a runtime state in ``state.*`` columns
    (``crrl_mj.envs.intervention.state_columns``) and an action in ``steer`` / ``throttle``,
    binned exactly as the logs and the arbiter's state are. Raises ``ValueError`` naming
    missing columns."""
    need = [c for c in INTERVENTION_COLUMNS if c not in ("rollouts", "collisions")]
    missing = [c for c in need if c not in table.columns]
    if missing:
        raise ValueError(f"interventions table lacks columns {missing} (write it with python -m "
                         "crrl_mj.envs.intervention)")
    t = table.reset_index(drop=True)
    num = {c: pd.to_numeric(t[c], errors="coerce").astype(float).to_numpy()
           for c in need if not c.endswith(("class", "other_motion", "in_contact"))}
    throttle, steer = num["throttle"], num["steer"]
    direction = direction_label(throttle)
    out = pd.DataFrame({
        "steer_cat": STEER_BINS.discretise(steer),
        "throttle_cat": THROTTLE_BINS.discretise(np.abs(throttle)),
        "direction": direction,
        "speed_cat": SPEED_KMH_BINS.discretise(num["state.speed_kmh"]),
        "distance_cat": DISTANCE_M_BINS.discretise(num["state.distance_m"]),
        "ttc_cat": TTC_S_BINS.discretise(num["state.ttc_s"]),
        "other_motion": t["state.other_motion"].where(t["state.other_motion"].isin(OTHER_MOTIONS), None).to_numpy(object),
    })  # fmt: skip
    contact = _truthy(t["state.in_contact"]).astype(np.int64)
    moving = _truthy(t["state.contact_moving"]) if "state.contact_moving" in t.columns else np.zeros(len(t), bool)
    out["contact_now"] = contact * (1 + moving.astype(np.int64))
    forward = direction == "forward"
    for side in ("front", "rear"):
        out[f"{side}_dist_cat"] = OBSTACLE_M_BINS.discretise(num[f"state.{side}_obstacle_m"])
        out[f"{side}_closing_cat"] = OBSTACLE_CLOSING_BINS.discretise(num[f"state.{side}_obstacle_closing_mps"])
        cls = t[f"state.{side}_obstacle_class"]
        out[f"{side}_class"] = cls.where(cls.isin(OBSTACLE_CLASSES), None).to_numpy(object)
    for kind in ("dist_cat", "closing_cat", "class"):
        out[f"path_{kind}"] = np.where(forward, out[f"front_{kind}"], out[f"rear_{kind}"])
    return out


def intervention_rows(table: pd.DataFrame) -> pd.DataFrame:
    """Rows of an interventions table as weighted outcome rows for the outcome CPDs.

    Each (state, forced action) row with ``rollouts`` n and ``collisions`` k becomes two
    rows of ``state_action_nodes`` columns, ``collision`` 1 with ``weight`` k and 0 with
    weight n - k. The action is the forced command (what the arbiter would ask about); the
    state is the one at the moment it was forced. Off-road is not measured there, so these
    rows only inform the collision CPD. Raises ``ValueError`` naming missing columns.
    """
    missing = [c for c in INTERVENTION_COLUMNS if c not in table.columns]
    if missing:
        raise ValueError(f"interventions table lacks columns {missing} (write it with python -m "
                         "crrl_mj.envs.intervention)")
    out = state_action_nodes(table)
    n = pd.to_numeric(table["rollouts"], errors="coerce").astype(float).to_numpy()
    k = pd.to_numeric(table["collisions"], errors="coerce").astype(float).to_numpy()
    if not (np.all(np.isfinite(n)) and np.all(np.isfinite(k)) and np.all((0 <= k) & (k <= n))):
        raise ValueError("interventions table: collisions must be between 0 and rollouts in every row")
    hit, miss = out.assign(collision=1, weight=k), out.assign(collision=0, weight=n - k)
    rows = pd.concat([hit, miss], ignore_index=True)
    return rows[rows["weight"] > 0].reset_index(drop=True)
