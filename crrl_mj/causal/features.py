"""Inter-vehicle features from the two telemetry streams (docs/causal.md, "Logs").

Everything here is plain numpy + filterpy: distance, closing speed (relative velocity along
the line of sight), heading difference, where V2 is in V1's heading frame, an approaching
flag, and a time-to-collision estimated by a constant-velocity Kalman filter that tracks the
other vehicle's position *relative to* V1 from (possibly noisy) positions.

Conventions: positions in metres, world frame, yaw in radians with 0 = +x (CONTRACTS.md);
``closing_speed_mps`` is positive when the cars get closer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

#: Control period of the environment (20 Hz, docs/environments.md).
DT_S = 0.05
#: Closing speeds with magnitude below this count as "steady" (m/s); above it the cars are
#: approaching. Shared with the relative-velocity bins in ``preprocess``.
APPROACH_SPEED_MPS = 0.5
#: Half-angle of the "ahead" cone in V1's frame; "behind" is the mirrored cone (degrees).
AHEAD_HALF_ANGLE_DEG = 45.0
#: Kalman defaults: position measurement noise (m, 1 sigma) and the white-noise relative
#: acceleration that drives the constant-velocity model (m/s^2, 1 sigma).
MEASUREMENT_STD_M = 0.1
ACCEL_STD_MPS2 = 2.0

RELATIVE_POSITIONS = ("ahead", "behind", "beside")
#: Below this speed the other car counts as "stopped" (m/s, 1 km/h).
OTHER_STOPPED_MPS = 1.0 / 3.6


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def heading_difference(yaw_a: np.ndarray | float, yaw_b: np.ndarray | float) -> np.ndarray:
    """Absolute heading difference in [0, pi] (0 = same direction, pi = head-on)."""
    return np.abs(wrap_angle(np.asarray(yaw_b, dtype=float) - np.asarray(yaw_a, dtype=float)))


def relative_position_label(
    dx: np.ndarray, dy: np.ndarray, yaw1: np.ndarray
) -> np.ndarray:
    """Where V2 is seen from V1's heading frame: "ahead", "behind" or "beside".

    ``dx, dy`` are V2 minus V1 in the world frame. NaN inputs give ``None``.
    """
    dx, dy, yaw1 = (np.asarray(a, dtype=float) for a in (dx, dy, yaw1))
    forward = np.cos(yaw1) * dx + np.sin(yaw1) * dy
    left = -np.sin(yaw1) * dx + np.cos(yaw1) * dy
    bearing = np.degrees(np.abs(np.arctan2(left, forward)))
    out = np.full(bearing.shape, "beside", dtype=object)
    out[bearing <= AHEAD_HALF_ANGLE_DEG] = "ahead"
    out[bearing >= 180.0 - AHEAD_HALF_ANGLE_DEG] = "behind"
    out[~np.isfinite(bearing)] = None
    return out


def closing_speed(dp: np.ndarray, dv: np.ndarray) -> np.ndarray:
    """Rate at which the distance shrinks, -d|dp|/dt = -(dp . dv) / |dp| (m/s).

    ``dp``/``dv`` are relative position/velocity, shape (..., 2). Coincident cars give 0.
    """
    dp = np.asarray(dp, dtype=float)
    dv = np.asarray(dv, dtype=float)
    dist = np.linalg.norm(dp, axis=-1)
    dot = np.sum(dp * dv, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(dist > 1e-9, -dot / np.where(dist > 1e-9, dist, 1.0), 0.0)
    return out


def time_to_collision(distance_m: np.ndarray, closing_speed_mps: np.ndarray) -> np.ndarray:
    """distance / closing speed while closing faster than ``APPROACH_SPEED_MPS``, else inf.

    inf is the "no_risk" case of ``ttc_cat``; NaN inputs stay NaN.
    """
    d = np.asarray(distance_m, dtype=float)
    c = np.asarray(closing_speed_mps, dtype=float)
    closing = c > APPROACH_SPEED_MPS
    with np.errstate(invalid="ignore", divide="ignore"):
        ttc = np.where(closing, d / np.where(closing, c, 1.0), np.inf)
    return np.where(np.isnan(d) | np.isnan(c), np.nan, ttc)


def pair_state(
    ego_position: Sequence[float],
    ego_velocity: Sequence[float],
    ego_yaw: float,
    other_position: Sequence[float],
    other_velocity: Sequence[float],
    other_yaw: float,
    *,
    ego_is_v1: bool = False,
) -> dict[str, object]:
    """Raw inter-vehicle state for one step, in the keys ``RiskModel.STATE_KEYS`` expects.

    For the runtime arbiter, which knows both cars' exact poses and velocities: TTC here
    uses the exact relative velocity instead of the Kalman estimate. ``relative_position``
    is always V2 seen from V1 (the node is ``v2_relative_to_v1``), so pass
    ``ego_is_v1`` to say which car is the ego. Own speed is not included (``speed_kmh``), nor
    are the obstacle keys (``obstacle_state``).
    """
    p_e, p_o = np.asarray(ego_position, float)[:2], np.asarray(other_position, float)[:2]
    v_e, v_o = np.asarray(ego_velocity, float)[:2], np.asarray(other_velocity, float)[:2]
    dp, dv = p_o - p_e, v_o - v_e
    distance = float(np.linalg.norm(dp))
    closing = float(closing_speed(dp, dv))
    if ego_is_v1:
        rel = relative_position_label(dp[0], dp[1], ego_yaw)
    else:
        rel = relative_position_label(-dp[0], -dp[1], other_yaw)
    # the other car's motion seen from the ego (same rule as preprocess.other_motion_label)
    speed_o = float(np.linalg.norm(v_o))
    cos = float(-dp @ v_o) / (speed_o * distance) if speed_o > 0 and distance > 0 else 0.0
    if speed_o < OTHER_STOPPED_MPS:
        motion = "stopped"
    elif cos > 0.5:
        motion = "toward"
    elif cos < -0.5:
        motion = "away"
    else:
        motion = "crossing"
    return {
        "distance_m": distance,
        "other_motion": motion,
        "closing_speed_mps": closing,
        "ttc_s": float(time_to_collision(distance, closing)),
        "heading_diff_rad": float(heading_difference(ego_yaw, other_yaw)),
        "relative_position": str(rel.item()),
        "approaching": bool(closing > APPROACH_SPEED_MPS),
    }


class RelativeTracker:
    """Constant-velocity Kalman filter on V2's position relative to V1 (2-D).

    State ``[dx, dvx, dy, dvy]``; measurements are noisy relative positions ``[dx, dy]``.
    The filter turns jittery positions into a smooth relative velocity, which is what TTC
    needs (a finite difference of positions at 20 Hz amplifies noise by 20x).
    """

    def __init__(
        self,
        dt_s: float = DT_S,
        measurement_std_m: float = MEASUREMENT_STD_M,
        accel_std_mps2: float = ACCEL_STD_MPS2,
    ) -> None:
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.F = np.array([[1, dt_s, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt_s], [0, 0, 0, 1]], float)
        kf.H = np.array([[1, 0, 0, 0], [0, 0, 1, 0]], float)
        kf.R = np.eye(2) * measurement_std_m**2
        q = Q_discrete_white_noise(dim=2, dt=dt_s, var=accel_std_mps2**2)
        kf.Q = np.zeros((4, 4))
        kf.Q[:2, :2] = q
        kf.Q[2:, 2:] = q
        self._kf = kf
        self._measurement_std = measurement_std_m
        self.initialised = False

    def reset(self) -> None:
        """Forget the track (new episode, respawn, or a gap in the data)."""
        self.initialised = False

    def step(self, dx: float, dy: float) -> tuple[float, float, float, float]:
        """Predict one period and update with a relative position (NaN = no measurement).

        Returns the filtered ``(dx, dy, dvx, dvy)``; NaNs until the first measurement.
        """
        kf = self._kf
        measured = math.isfinite(dx) and math.isfinite(dy)
        if not self.initialised:
            if not measured:
                return (math.nan,) * 4
            # Start at the measurement with an uninformative velocity: the first few TTC
            # estimates are "no_risk" until the velocity has converged.
            kf.x = np.array([[dx], [0.0], [dy], [0.0]])
            kf.P = np.diag([self._measurement_std**2, 100.0, self._measurement_std**2, 100.0])
            self.initialised = True
        else:
            kf.predict()
            if measured:
                kf.update(np.array([[dx], [dy]]))
        x = kf.x[:, 0]
        return float(x[0]), float(x[2]), float(x[1]), float(x[3])


def kalman_ttc(
    episode: np.ndarray,
    step: np.ndarray,
    dx: np.ndarray,
    dy: np.ndarray,
    reset: np.ndarray | None = None,
    *,
    dt_s: float = DT_S,
    measurement_std_m: float = MEASUREMENT_STD_M,
    accel_std_mps2: float = ACCEL_STD_MPS2,
) -> tuple[np.ndarray, np.ndarray]:
    """Kalman-filtered closing speed and TTC for rows sorted by (episode, step).

    The track restarts at every new episode, where ``reset`` is true (a respawn), and after
    gaps of more than one step; a missing measurement (NaN) is bridged by prediction only
    and that row's outputs are NaN. Returns ``(closing_speed_mps, ttc_s)``; distance for TTC is the filtered distance.
    """
    n = len(episode)
    closing = np.full(n, np.nan)
    ttc = np.full(n, np.nan)
    tracker = RelativeTracker(dt_s, measurement_std_m, accel_std_mps2)
    episode = np.asarray(episode)
    step = np.asarray(step)
    dx = np.asarray(dx, dtype=float)
    dy = np.asarray(dy, dtype=float)
    reset_flags = np.zeros(n, bool) if reset is None else np.asarray(reset, dtype=bool)
    for i in range(n):
        if i == 0 or episode[i] != episode[i - 1] or reset_flags[i] or step[i] - step[i - 1] != 1:
            tracker.reset()
        fx, fy, fvx, fvy = tracker.step(dx[i], dy[i])
        if math.isnan(fx) or math.isnan(dx[i]) or math.isnan(dy[i]):
            # Unmatched step (one car missing): keep the track alive, report nothing, so
            # every shared feature of that row is missing alike.
            continue
        dp = np.array([fx, fy])
        c = float(closing_speed(dp, np.array([fvx, fvy])))
        closing[i] = c
        ttc[i] = float(time_to_collision(math.hypot(fx, fy), c))
    return closing, ttc


#: ``{v}/obstacles`` class index -> the risk model's class label.
OBSTACLE_CLASS_LABELS = ("none", "vehicle", "pedestrian", "static", "wall")


#: ``{v}/proximity`` gap meaning "nothing beside this half" (``crrl_mj.envs.proximity.MISS_M``).
NEAR_MISS_M = 20.0


def fold_near(dist, closing, cls, near_m, near_closing, near_cls):
    """The obstacle a direction of travel reaches: the ray fan's hit ahead of (behind) the
    bumper, or the party beside the front (rear) half of the footprint when that is nearer
    (``crrl_mj.envs.proximity``: a pedestrian at the front corner that no ray sees). Works on
    scalars and arrays; returns (gap_m, closing_mps, class)."""
    dist, near_m = np.asarray(dist, dtype=float), np.asarray(near_m, dtype=float)
    use = near_m < dist
    return (np.where(use, near_m, dist), np.where(use, np.asarray(near_closing, dtype=float), closing),
            np.where(use, np.asarray(near_cls, dtype=object), np.asarray(cls, dtype=object)))


def obstacle_state(obstacles: Sequence[Sequence[float]],
                   proximity: Sequence[Sequence[float]] | None = None) -> dict[str, object]:
    """Risk-model keys from a ``{v}/obstacles`` observation ((2, 3): rows front, rear;
    columns distance_m, closing_mps, class index) and, when given, the ``{v}/proximity``
    observation of the same layout (rows front / rear half of the footprint): each side then
    reports the nearer of the two (``fold_near``, as ``preprocess`` folds the logs)."""
    a = np.asarray(obstacles, dtype=float).reshape(2, 3)
    near = None if proximity is None else np.asarray(proximity, dtype=float).reshape(2, 3)
    out: dict[str, object] = {}
    for i, side in enumerate(("front", "rear")):
        row = a[i] if near is None or not near[i, 0] < a[i, 0] else near[i]
        out[f"{side}_obstacle_m"] = float(row[0])
        out[f"{side}_obstacle_closing_mps"] = float(row[1])
        out[f"{side}_obstacle_class"] = OBSTACLE_CLASS_LABELS[int(row[2])]
    return out


#: ``{v}/collision_with`` code -> the risk model's contact class (what the car touches this step).
CONTACT_CLASSES = ("none", "vehicle", "pedestrian", "static")


def in_contact(impulse: float | None, party: int | None = None) -> bool:
    """The risk model's ``in_contact`` key from a ``{v}/collision_impulse`` (and optional
    ``{v}/collision_with`` code) observation: the telemetry's ``collision`` flag, i.e. the
    car touches something this step."""
    return bool((impulse is not None and float(impulse) > 0.0) or (party is not None and int(party) != 0))
