"""Rule-based recovery arbiter (paper: "Rule-Based Recovery Module", docs/training.md).

The arbiter sits between the PPO policy and the environment, one instance per ego vehicle.
Each control step it receives the vehicle's state and the PPO action, decides whether a
recovery is running (triggers: collision, off-road, stall), and returns the command to send
to the environment together with JSON-ready events for the ``/{v}/recovery`` MCAP channel.

Pure numpy on purpose: it is used inside training, evaluation and plain rollouts, and must not
pull in the simulator or torch. The causal risk model is any object with a ``risk`` method
(see :class:`RiskModelLike`); the real one lives in ``crrl_mj.causal``.

Action convention: ``(steer, throttle)`` in ``[-1, 1]``; negative throttle is reverse. The
arbiter outputs the *pre-smoothing* command. The environment applies the same 0.9/0.1
exponential smoothing to whatever it receives (paper: "the action is applied with the same
smoothing as normal driving"), so the arbiter must not smooth again.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "ArbiterOutput",
    "CausalRiskRanked",
    "EpisodeRecoveryStats",
    "HeuristicCycling",
    "OracleSelector",
    "RecoveryArbiter",
    "RecoveryConfig",
    "RecoverySelector",
    "RiskModelLike",
    "RiskResultLike",
    "Selection",
    "StretchTracker",
    "OFF_ROAD_CANDIDATES",
    "TRIGGER_MODES",
    "Trigger",
    "VehicleState",
    "candidate_pool",
    "check_ranks_actions",
    "RISK_SCORING",
    "lane_seek_steer",
    "make_selector",
    "LANE_SEEK_POOL_THREE",
]

Action = tuple[float, float]

#: Three lane seekers, ``(approach_deg, throttle)`` (the earlier default): as good on the
#: off-road scene as the default two, but with both steers saturated their first commands share
#: one (steer, throttle) cell of the risk model, so risk-ranked selection tied between them
#: (docs/recovery.md). ``RecoveryConfig(lane_seek_pool=LANE_SEEK_POOL_THREE)``.
LANE_SEEK_POOL_THREE: tuple[Action, ...] = ((45.0, 0.45), (30.0, 0.45), (60.0, 0.4))

_EMPTY_MAPPING: Mapping[str, object] = MappingProxyType({})


# --------------------------------------------------------------------------------------------
# Risk model protocol (contract: docs/CONTRACTS.md, "Risk model")
# --------------------------------------------------------------------------------------------
@runtime_checkable
class RiskResultLike(Protocol):
    """What ``RiskModel.risk`` returns: per-candidate arrays of shape ``(K,)``."""

    collision: np.ndarray
    failure: np.ndarray
    valid: np.ndarray


@runtime_checkable
class RiskModelLike(Protocol):
    """Anything that scores candidate actions, e.g. ``crrl_mj.causal.RiskModel``.

    ``risk(state, candidates)`` takes the raw runtime state mapping and a ``(K, 2)`` array of
    ``(steer, throttle)`` candidates and returns P(collision | a, s), P(failure | a, s) and a
    validity mask; invalid entries carry ``valid=False`` (and risk 1.0, never NaN).
    """

    def risk(self, state: Mapping[str, object], candidates: np.ndarray) -> RiskResultLike:
        """Score ``candidates`` in ``state``."""
        ...


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RecoveryConfig:
    """Every number and rule of the recovery module (docs/recovery.md).

    Speeds are km/h, durations are control steps (20 Hz). The defaults are the *working*
    variant; :meth:`paper_literal` gives the paper's rules read word for word, which degenerate
    in this simulator (measured on the default run at 41f5a76: 90 % of recoveries lasted one
    step, reverse was never engaged, an ego stayed pinned in contact for 357 steps).

    Rules of the default variant and why:

    - **Collisions are events.** A contact *stretch* is a run of contact steps in which gaps
      of fewer than ``contact_gap_steps`` contact-free steps are bridged (a car grinding along
      a wall flickers in and out of contact). Its first step is the collision *onset*: the
      collision trigger fires once per stretch, the causal reward charges -20 once per stretch,
      and counters report onsets ("collisions") and contact steps separately. Off-road stretches
      are delimited the same way and trigger once each (``trigger_mode="event"``).
    - **Success means the trigger cleared.** A recovery succeeds when speed > 5 km/h *and* its
      trigger has cleared: the contact stretch ended (collision), the car is back within 2 m
      of its lane (off-road; the same 2 m that defines off-road), or the car moves (stall:
      the speed test itself). Paper-literal: speed alone (``success_requires_clear=False``).
    - **Respawn** (the paper's graph has collision -> respawned). An ego is put back at its
      episode spawn pose (or, when blocked, the nearest clear lane waypoint:
      ``crrl_mj.envs.task.RESPAWN_CLEARANCE_M``) when (a) a collision or off-road recovery
      timed out with its trigger still active (``respawn_after_failed_recovery``), or (b) it
      has been in one contact stretch for ``respawn_contact_steps`` steps, with or without
      recovery (the frozen V1 has none; it also covers the caps being spent). (b) bounds
      continuous contact to 40 steps (2 s) unless every respawn pose is blocked. Every
      respawn is a ``/{v}/recovery`` event ``"respawn"``, a telemetry row with ``respawned``
      true, and counted per episode (:class:`~crrl_mj.train.gym_env.DrivingGymEnv` does it).
    - **Hold.** Each selected candidate is executed for ``recovery_hold`` consecutive steps
      (default 40, 2 s) before the selector picks again; ``recovery_hold=1`` is the paper's
      per-step cycling. Why 40: the env smooths commands 0.9/0.1, so a car pushing with
      throttle 0.7 needs ~12 steps of a -0.3 command before the applied throttle turns
      negative (0.7 * 0.9^n = 0.3 * (1 - 0.9^n) at n = 11.4), and reverse -0.3 tops out at
      4.5 km/h; any shorter hold averages reverse and forward away. Measured on the wall
      scene (:mod:`crrl_mj.train.recovery_scenes`: V2 pinned nose-first against a building,
      PPO pushing 0.5-1.0; ``python benchmarks/bench_recovery_dynamics.py --wall``), trials
      out of 10 that backed off >= 1 m and succeeded, heuristic / risk-ranked with a
      reverse-preferring model: paper-literal 0 / 0 (0.15 m median), hold 12: 0 / 0,
      hold 30: 8 / 7 (1.02 m), hold 40: 10 / 10 (1.65 / 1.63 m, success after 64 steps),
      hold 50: 10 / 10 (2.27 m, 75 steps). 40 is the shortest hold that backs off >= 1 m
      every time. Risk-ranked selection holds its choice the same way (the risk model is
      queried once per hold).
    - **Off-road recovery seeks the lane** (``off_road_candidates="lane_seek"``). The fixed
      moving pool (straight ahead or +-0.15 steer) rarely brings a car back within 2 m of its
      lane: on the merged default run 37 of 40 off-road recoveries ran 61-90 steps and timed
      out. For the off-road trigger the forward candidates are therefore closed-loop lane
      seekers, one per ``lane_seek_pool`` entry ``(approach_deg, throttle)``: each step the
      steer turns the car towards the nearest lane centre, read from the observation's
      ``lane_offset_m`` / ``heading_error_rad`` (target heading: ``approach_deg`` towards the
      lane, tapering to parallel over the last ``lane_seek_ramp_m``), and is recomputed on
      every held step, so the 40-step hold keeps the candidate, not a stale steer. Below
      5 km/h the speed pool's reverse candidates stay in the off-road pool (a car stopped
      nose-first off the road can still back off). The risk model ranks the lane seekers by
      the ``(steer, throttle)`` they command in the current state. Without lane values in the
      state (``VehicleState`` built without them) the speed pool is used.
      ``off_road_candidates="pool"`` (paper-literal) keeps the speed pools for every trigger.
      A lane seeker drives alone (``lane_seek_blend`` = 1.0, no PPO share). A collision during
      an off-road recovery hands over to a collision recovery
      (``collision_preempts_off_road``), whose pools can reverse off the obstacle.
    - **Timeout** ``timeout_steps`` = 90 recovery actions (4.5 s, paper: 30): a back-off
      needs ~40 steps reversing plus ~20 forward to pass the 5 km/h success speed (reverse
      alone never does, it tops out at 4.5 km/h), 64 steps on the wall scene; 30 cannot fit it.
    - **Caps** count recoveries started (all triggers) and successful ones per episode. A
      reached cap stops *collision and off-road* triggers only; stall detection is never
      switched off (``caps_apply_to_stall=False``): its 50-slow-step window already spaces
      stall attempts at least 2.5 s apart. With caps spent, a contact stretch ends by respawn.
    """

    # Triggers
    stall_speed_kmh: float = 0.5
    """Below this speed a step counts towards the stall counter (paper: 0.5 km/h)."""
    stall_steps: int = 50
    """Stall triggers when the counter exceeds this, i.e. on the 51st slow step (paper: 50)."""
    stall_reset_speed_kmh: float = 2.0
    """Above this speed the stall counter resets to 0 (paper: 2.0 km/h). Between
    ``stall_speed_kmh`` and this value the counter *holds*: creeping at 1 km/h neither adds
    to nor clears it, so a car rocking back and forth at low speed still ends up stalled."""
    trigger_on_collision: bool = True
    trigger_on_off_road: bool = True
    trigger_on_stall: bool = True

    # Candidate pools by speed: v < pool_slow_kmh -> very slow pool, v < pool_moving_kmh -> slow
    # pool, else moving pool (paper: 1.0 and 5.0 km/h).
    pool_slow_kmh: float = 1.0
    pool_moving_kmh: float = 5.0
    very_slow_pool: tuple[Action, ...] = (
        (0.0, -0.3),
        (-0.3, -0.3),
        (0.3, -0.3),
        (0.0, 0.4),
        (-0.4, 0.35),
        (0.4, 0.35),
    )
    """v < 1 km/h: three reverse + three forward candidates, values from the paper."""
    slow_pool: tuple[Action, ...] = (
        (0.0, 0.4),
        (-0.3, 0.35),
        (0.3, 0.35),
        (0.0, -0.2),
    )
    """1 <= v < 5 km/h: three forward with varying steer plus the paper's light reverse
    (0, -0.2). The paper gives no values for the forward three; we reuse the very-slow
    forward throttles with slightly smaller steer (our choice)."""
    moving_pool: tuple[Action, ...] = (
        (0.0, 0.3),
        (-0.15, 0.3),
        (0.15, 0.3),
    )
    """v >= 5 km/h: three forward candidates with gentle steering corrections. The paper gives
    no values; these are our choice (gentle = |steer| <= 0.15)."""
    off_road_candidates: str = "lane_seek"
    """Forward candidates of an off-road recovery: ``"lane_seek"`` (closed-loop steer towards
    the lane, :func:`lane_seek_steer`; class docstring) or ``"pool"`` (the speed pools, as
    for every other trigger; paper-literal)."""
    lane_seek_pool: tuple[Action, ...] = (
        (45.0, 0.45),
        (30.0, 0.6),
    )
    """Lane seekers as ``(approach_deg, throttle)``: the heading, relative to the lane, at which
    the car is steered back towards it, and its throttle (our choice, measured on the off-road
    scene, docs/recovery.md). The two throttles lie in different bins of the risk
    model's ``throttle_cat`` (medium < 0.5 <= high, ``crrl_mj.causal.preprocess.THROTTLE_BINS``)
    so that risk-ranked selection can tell them apart when both steers saturate, which they do
    for most off-road states: the earlier three seekers (:data:`LANE_SEEK_POOL_THREE`) shared
    one table cell there and tied in 18-32 % of a training run's risk-ranked decisions."""
    lane_seek_ramp_m: float = 2.0
    """Within this distance of the lane centre the target approach angle tapers linearly to 0
    (parallel to the lane), so the car does not overshoot to the other side."""
    lane_seek_gain: float = 2.0
    """Wheel angle per radian of heading error. 2.0 turns harder than the heading error itself
    to make up for the 0.9/0.1 command smoothing (gain 1.0 took ~15 steps to turn the car)."""
    full_steer_rad: float = 0.6
    """Wheel angle of steer 1.0 (``crrl_mj.assets.vehicle.MAX_STEER_RAD``)."""
    lane_seek_blend: float = 1.0
    """Share of a lane seeker in its executed command (the rest is PPO's action). 1.0: the
    seeker drives alone, as reverse does; ``forward_blend`` (0.8) let PPO's steer take up to
    0.2 off a full lock, and the cars that left a T-junction across the road needed the lock
    for their 100-140 deg turn back within the timeout."""
    collision_preempts_off_road: bool = True
    """A new contact stretch during an off-road recovery ends it (outcome null, ``reason:
    "collision"``) and a collision recovery (speed pools, reverse) starts; the same off-road
    stretch may trigger again afterwards. False (paper-literal): the off-road recovery keeps
    pushing its forward candidate into the obstacle until it times out."""

    # Selection
    risk_scoring: str = "whole_pool"
    """What risk-ranked selection scores at each decision: ``"whole_pool"`` (every candidate
    of the current pool; the default) or ``"window"`` (the paper's ``candidates_per_query``
    consecutive candidates, cycling through the pool across decisions). Why whole pool: the
    pools list reverse candidates next to each other and forward ones next to each other, so
    a three-wide window compares reverse with reverse or forward with forward in most
    decisions, the choice where a risk model has least to say; the risk-ranked pick then
    follows the cycling order much like the heuristic's."""
    candidates_per_query: int = 3
    """``risk_scoring="window"``: candidates scored per decision (paper: 3)."""

    # Execution
    forward_blend: float = 0.8
    """Forward recovery actions: executed = blend * recovery + (1 - blend) * PPO (paper: 0.8)."""

    # Termination and caps
    success_speed_kmh: float = 5.0
    """A recovery succeeds once speed exceeds this (paper: 5.0 km/h) and its trigger cleared."""
    success_requires_clear: bool = True
    """Success also needs the trigger cleared (contact stretch over / back within 2 m of the
    lane / moving). Paper-literal: False (speed alone, which ends a recovery in contact)."""
    timeout_steps: int = 90
    """A recovery ends as a timeout after this many recovery actions (paper: 30; see the class
    docstring for why 90)."""
    max_successful_recoveries: int = 5
    """After this many successes in an episode no new recovery starts (paper: 5)."""
    max_recoveries: int = 10
    """Cap on recoveries started per episode, successful or not, against endless
    trigger/timeout loops (paper: "a limit", no number; V2 in training ranged 0-10 recoveries
    per episode, so 10 is our choice)."""

    caps_apply_to_stall: bool = False
    """Paper-literal True: a spent cap also stops stall recoveries for the rest of the episode."""

    # Event semantics, hold, respawn
    trigger_mode: str = "event"
    """``"event"``: one recovery per contact / off-road stretch; ``"per_step"`` (paper-literal):
    every contact / off-road step may start a recovery when none is running."""
    contact_gap_steps: int = 5
    """Contact-free steps that end a contact (or off-road) stretch; shorter gaps are bridged
    (0.25 s). 1 = every contact-free step ends it."""
    recovery_hold: int = 40
    """Steps each selected candidate is held; 1 = the paper's per-step cycling."""
    respawn_after_failed_recovery: bool = True
    """Respawn an ego whose collision / off-road recovery timed out with the trigger active."""
    respawn_contact_steps: int = 40
    """Respawn an ego after this many steps of one contact stretch (0 = never)."""

    query_failure_risk: bool = True
    """With a risk model, also query P(failure | s, a_executed) for every recovery action and
    hand it out in :class:`ArbiterOutput` for the causal reward shaping term."""

    def __post_init__(self) -> None:
        """Reject values that would make the state machine meaningless."""
        for name in ("forward_blend", "lane_seek_blend"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.stall_reset_speed_kmh < self.stall_speed_kmh:
            raise ValueError("stall_reset_speed_kmh must be >= stall_speed_kmh")
        if not self.pool_slow_kmh <= self.pool_moving_kmh:
            raise ValueError("pool_slow_kmh must be <= pool_moving_kmh")
        if self.risk_scoring not in RISK_SCORING:
            raise ValueError(f"risk_scoring must be one of {', '.join(RISK_SCORING)}, got {self.risk_scoring!r}")
        if self.trigger_mode not in TRIGGER_MODES:
            raise ValueError(
                f"trigger_mode must be one of {', '.join(TRIGGER_MODES)}, got {self.trigger_mode!r}"
            )
        if self.respawn_contact_steps < 0:
            raise ValueError(f"respawn_contact_steps must be >= 0, got {self.respawn_contact_steps}")
        for name in ("stall_steps", "timeout_steps", "candidates_per_query", "contact_gap_steps",
                     "recovery_hold"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("max_successful_recoveries", "max_recoveries"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.off_road_candidates not in OFF_ROAD_CANDIDATES:
            raise ValueError(f"off_road_candidates must be one of {', '.join(OFF_ROAD_CANDIDATES)}, "
                             f"got {self.off_road_candidates!r}")
        seekers = np.asarray(self.lane_seek_pool, dtype=np.float64)
        if (seekers.ndim != 2 or seekers.shape[1] != 2 or len(seekers) == 0
                or not np.all(np.isfinite(seekers))
                or np.any((seekers[:, 0] <= 0.0) | (seekers[:, 0] >= 90.0))
                or np.any((seekers[:, 1] <= 0.0) | (seekers[:, 1] > 1.0))):
            raise ValueError("lane_seek_pool must be a non-empty sequence of (approach_deg in (0, 90), "
                             f"throttle in (0, 1]), got {self.lane_seek_pool!r}")
        for name in ("lane_seek_ramp_m", "lane_seek_gain", "full_steer_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        for name in ("very_slow_pool", "slow_pool", "moving_pool"):
            pool = np.asarray(getattr(self, name), dtype=np.float64)
            if pool.ndim != 2 or pool.shape[1] != 2 or len(pool) == 0:
                raise ValueError(f"{name} must be a non-empty sequence of (steer, throttle)")
            if not np.all(np.isfinite(pool)) or np.any(np.abs(pool) > 1.0):
                raise ValueError(f"{name} entries must be finite and within [-1, 1]")


    @classmethod
    def paper_literal(cls, **overrides: Any) -> RecoveryConfig:
        """The paper's rules word for word: per-step triggers and cycling, success on speed
        alone, 30-step timeout, caps that also stop stall detection, no respawn, the speed
        pools for the off-road trigger too."""
        values: dict[str, Any] = {
            "trigger_mode": "per_step",
            "success_requires_clear": False,
            "timeout_steps": 30,
            "caps_apply_to_stall": True,
            "contact_gap_steps": 1,
            "recovery_hold": 1,
            "respawn_after_failed_recovery": False,
            "respawn_contact_steps": 0,
            "off_road_candidates": "pool",
            "collision_preempts_off_road": False,
            "risk_scoring": "window",
        }
        values.update(overrides)
        return cls(**values)


TRIGGER_MODES = ("event", "per_step")
RISK_SCORING = ("whole_pool", "window")
OFF_ROAD_CANDIDATES = ("lane_seek", "pool")


class StretchTracker:
    """Runs of a per-step flag (contact, off-road) as events, with a gap tolerance.

    ``update(flag)`` once per control step. A stretch starts on a flagged step while none is
    active (``onset`` is then True for that step) and ends after ``gap_steps`` consecutive
    unflagged steps; shorter gaps belong to the stretch. ``length`` counts the steps of the
    active stretch from its onset to its latest flagged step (bridged gaps included),
    ``longest`` the longest so far, ``index`` numbers the stretches of the episode from 1. Pure Python, shared by the arbiter, the causal reward and the env's
    counters so they agree on what one collision is.
    """

    __slots__ = ("gap_steps", "active", "onset", "length", "free", "index", "longest")

    def __init__(self, gap_steps: int = 1) -> None:
        if gap_steps < 1:
            raise ValueError(f"gap_steps must be >= 1, got {gap_steps}")
        self.gap_steps = int(gap_steps)
        self.reset()

    def reset(self) -> None:
        """Forget everything (new episode, or the ego was respawned)."""
        self.active = False
        self.onset = False
        self.length = 0
        self.free = 0
        self.index = 0
        self.longest = 0

    def end(self) -> None:
        """End the active stretch now (respawn), keeping ``index`` and ``longest``."""
        self.active = False
        self.onset = False
        self.length = 0
        self.free = 0

    def update(self, flag: bool) -> bool:
        """Feed this step's flag; returns whether it is a stretch onset."""
        self.onset = False
        if flag:
            if not self.active:
                self.active = True
                self.onset = True
                self.index += 1
                self.length = 0
                self.free = 0
            self.length += self.free + 1  # a bridged gap belongs to the stretch
            self.free = 0
            self.longest = max(self.longest, self.length)
        elif self.active:
            self.free += 1
            if self.free >= self.gap_steps:
                self.end()
        return self.onset


def _frozen_pool(pool: Sequence[Action]) -> np.ndarray:
    array = np.asarray(pool, dtype=np.float64).reshape(-1, 2)
    array.setflags(write=False)  # shared between steps and events: nobody may edit it
    return array


def candidate_pool(speed_kmh: float, config: RecoveryConfig | None = None) -> np.ndarray:
    """Velocity-dependent candidate pool, shape ``(K, 2)`` of ``(steer, throttle)``, read-only."""
    config = config or RecoveryConfig()
    return _PoolTable(config).pool(speed_kmh)


class _PoolTable:
    """The three pools as read-only arrays, built once per config (no per-step allocation)."""

    __slots__ = ("_slow_kmh", "_moving_kmh", "very_slow", "slow", "moving")

    def __init__(self, config: RecoveryConfig) -> None:
        self._slow_kmh = config.pool_slow_kmh
        self._moving_kmh = config.pool_moving_kmh
        self.very_slow = _frozen_pool(config.very_slow_pool)
        self.slow = _frozen_pool(config.slow_pool)
        self.moving = _frozen_pool(config.moving_pool)

    def pool(self, speed_kmh: float) -> np.ndarray:
        if speed_kmh < self._slow_kmh:
            return self.very_slow
        if speed_kmh < self._moving_kmh:
            return self.slow
        return self.moving


def lane_seek_steer(lane_offset_m: float, heading_error_rad: float, approach_deg: float,
                    config: RecoveryConfig | None = None) -> float:
    """Steer command in [-1, 1] (positive = right, CARLA's convention) that turns a car
    driving forward back towards the nearest lane centre.

    ``lane_offset_m`` is the signed offset from the lane centre (left positive) and
    ``heading_error_rad`` the yaw minus the lane heading (CONTRACTS.md). A car facing against
    the lane (|heading error| > 90 deg) is steered onto the lane axis in its own direction,
    never into a U-turn. Target heading relative to the lane: ``approach_deg`` towards the
    centre, tapering linearly to 0 within ``lane_seek_ramp_m``; the wheel angle is
    ``lane_seek_gain`` times the heading error to that target.
    """
    config = config or RecoveryConfig()
    offset, error = float(lane_offset_m), float(heading_error_rad)
    if abs(error) > math.pi / 2:  # drive along the lane axis the way the car is facing
        error = math.remainder(error - math.pi, 2 * math.pi)
        offset = -offset
    ramp = max(-1.0, min(1.0, offset / config.lane_seek_ramp_m))
    target = -math.radians(approach_deg) * ramp  # left of the lane: head right (negative)
    wheel = config.lane_seek_gain * (error - target)  # pointing left of the target: steer right
    return max(-1.0, min(1.0, wheel / config.full_steer_rad))


# --------------------------------------------------------------------------------------------
# Vehicle state
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VehicleState:
    """What the arbiter needs from one vehicle at one control step.

    ``collision`` is this step's collision *event* (impulse > 0 during the step), ``off_road``
    the current off-road flag. ``risk_state`` is handed unchanged to the risk model
    (``RiskModel.STATE_KEYS``: raw runtime values such as speed, distance, TTC).
    ``lane_offset_m`` / ``heading_error_rad`` (observation keys of the same names; NaN when
    unknown) steer the off-road lane seekers (``RecoveryConfig.off_road_candidates``).
    """

    speed_kmh: float
    collision: bool = False
    off_road: bool = False
    risk_state: Mapping[str, object] = field(default_factory=lambda: _EMPTY_MAPPING)
    lane_offset_m: float = math.nan
    heading_error_rad: float = math.nan

    @property
    def knows_lane(self) -> bool:
        """Whether the lane offset and heading error are known (finite)."""
        return math.isfinite(self.lane_offset_m) and math.isfinite(self.heading_error_rad)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> VehicleState:
        """Build from a plain mapping with ``speed_kmh`` and optional ``collision``,
        ``off_road``, ``risk_state``, ``lane_offset_m`` and ``heading_error_rad`` (defaults:
        no event, empty risk state, lane unknown)."""
        return cls(
            speed_kmh=float(values["speed_kmh"]),
            collision=bool(values.get("collision", False)),
            off_road=bool(values.get("off_road", False)),
            risk_state=values.get("risk_state", _EMPTY_MAPPING),
            lane_offset_m=float(values.get("lane_offset_m", math.nan)),
            heading_error_rad=float(values.get("heading_error_rad", math.nan)),
        )

    @classmethod
    def from_observation(
        cls,
        observation: Mapping[str, Any],
        vehicle: str,
        risk_state: Mapping[str, object] | None = None,
    ) -> VehicleState:
        """Build from a ``crrl_mj.envs`` observation dict (keys ``{vehicle}/...``, CONTRACTS.md)."""
        impulse = float(observation.get(f"{vehicle}/collision_impulse", 0.0))
        other = int(observation.get(f"{vehicle}/collision_with", 0))
        return cls(
            speed_kmh=float(observation[f"{vehicle}/speed_kmh"]),
            collision=impulse > 0.0 or other != 0,
            off_road=bool(observation.get(f"{vehicle}/off_road", False)),
            risk_state=risk_state if risk_state is not None else _EMPTY_MAPPING,
            lane_offset_m=float(observation.get(f"{vehicle}/lane_offset_m", math.nan)),
            heading_error_rad=float(observation.get(f"{vehicle}/heading_error_rad", math.nan)),
        )


class Trigger:
    """Trigger names as written into recovery events."""

    COLLISION = "collision"
    OFF_ROAD = "off_road"
    STALLED = "stalled"
    ALL = (COLLISION, OFF_ROAD, STALLED)


# --------------------------------------------------------------------------------------------
# Selection strategies
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Selection:
    """One selector decision: ``index`` into the pool, plus what was scored (for the log).

    ``scored`` are pool indices whose risk was asked for; ``risks`` the matching
    P(collision | a, s), ``None`` where the query failed or was invalid.
    """

    index: int
    scored: tuple[int, ...] = ()
    risks: tuple[float | None, ...] = ()
    fallback: bool = False


class RecoverySelector(Protocol):
    """Chooses a candidate from a pool each recovery step."""

    name: str
    needs_risk_model: bool

    def reset(self) -> None:
        """Start of an episode."""
        ...

    def select(
        self, pool: np.ndarray, state: VehicleState, risk_model: RiskModelLike | None
    ) -> Selection:
        """Pick a pool index for this recovery step."""
        ...


class HeuristicCycling:
    """Round-robin over the pool: ``a_t = pool[k mod |pool|]``, ``k += 1`` each recovery step.

    ``k`` persists across recoveries within an episode (paper: "persistent counter
    incremented at each recovery step") and is reset with the episode, so a seeded episode
    is reproducible whatever ran before it. Not risk-aware (conditions B and C).
    """

    name = "heuristic_cycling"
    needs_risk_model = False

    def __init__(self) -> None:
        self.counter = 0

    def reset(self) -> None:
        """Restart the cycle at the first candidate."""
        self.counter = 0

    def select(
        self, pool: np.ndarray, state: VehicleState, risk_model: RiskModelLike | None
    ) -> Selection:
        """Next candidate in round-robin order."""
        index = self.counter % len(pool)
        self.counter += 1
        return Selection(index=index)


class CausalRiskRanked:
    """Argmin of P(collision | a, s) over the pool (condition D).

    ``candidates_per_query=None`` (the default, ``RecoveryConfig.risk_scoring="whole_pool"``):
    every candidate of the pool is scored at each decision, in one ``risk`` call. An integer
    k (``risk_scoring="window"``, the paper's 3): k consecutive pool entries starting at a
    persistent cursor (wrapping), so successive decisions cover the whole pool. Candidates
    whose query failed (exception, ``valid=False``, non-finite value) are skipped; if none is
    left, the first candidate of the pool is used (paper: "defaults to the first candidate in
    the pool"). Ties go to the earlier-scored candidate, keeping the choice deterministic.
    Every scored candidate and its risk are in the :class:`Selection` (the recovery event's
    ``candidates`` / ``risks``).
    """

    name = "causal_risk_ranked"
    needs_risk_model = True

    def __init__(self, candidates_per_query: int | None = None) -> None:
        if candidates_per_query is not None and candidates_per_query < 1:
            raise ValueError("candidates_per_query must be >= 1 (or None: the whole pool)")
        self.candidates_per_query = candidates_per_query
        self.cursor = 0
        self._all: dict[int, tuple[int, ...]] = {}

    def reset(self) -> None:
        """Restart subset cycling at the start of the pool."""
        self.cursor = 0

    def _subset(self, pool_size: int) -> tuple[int, ...]:
        if self.candidates_per_query is None:
            whole = self._all.get(pool_size)
            if whole is None:
                whole = self._all[pool_size] = tuple(range(pool_size))
            return whole
        count = min(self.candidates_per_query, pool_size)
        start = self.cursor % pool_size
        self.cursor = (start + count) % pool_size
        return tuple((start + offset) % pool_size for offset in range(count))

    def select(
        self, pool: np.ndarray, state: VehicleState, risk_model: RiskModelLike | None
    ) -> Selection:
        """Score the pool (or the window) and return the lowest-risk valid candidate."""
        scored = self._subset(len(pool))
        candidates = pool if self.candidates_per_query is None else pool[list(scored)]
        risks = _query_collision(risk_model, state.risk_state, candidates)
        best_index, best_risk = -1, math.inf
        for index, risk in zip(scored, risks, strict=True):
            if risk is not None and risk < best_risk:
                best_index, best_risk = index, risk
        if best_index < 0:
            return Selection(index=0, scored=scored, risks=risks, fallback=True)
        return Selection(index=best_index, scored=scored, risks=risks)


class OracleSelector:
    """Upper bound: at each decision, roll every candidate of the pool out in the simulator
    from the current state and take the lowest measured collision rate (ties to the first).

    ``rollout_rates(candidates) -> rates`` does the simulating: it must save the simulator's
    state, force each candidate for the risk model's horizon a few times, and restore the
    state before returning (``crrl_mj.envs.intervention.oracle_selector`` builds one from a
    :class:`~crrl_mj.envs.intervention.RestoredStateSimulator`). Slow (hundreds of simulated
    steps per decision); it exists to bound what a risk model could gain. The measured rates
    are logged as the candidates' risks.
    """

    name = "oracle"
    needs_risk_model = False

    def __init__(self, rollout_rates: Any) -> None:
        if not callable(rollout_rates):
            raise ValueError("OracleSelector needs rollout_rates(candidates) -> rates, a simulator callback")
        self.rollout_rates = rollout_rates

    def reset(self) -> None:
        """Nothing to reset: every decision is simulated afresh."""

    def select(
        self, pool: np.ndarray, state: VehicleState, risk_model: RiskModelLike | None
    ) -> Selection:
        """Simulate every candidate; argmin of the measured collision rates."""
        scored = tuple(range(len(pool)))
        try:
            rates = np.asarray(self.rollout_rates(np.asarray(pool)), dtype=float).reshape(-1)
        except Exception:  # a failed simulation is a failed query, as for the risk model
            return Selection(index=0, scored=scored, risks=(None,) * len(pool), fallback=True)
        if len(rates) != len(pool):
            return Selection(index=0, scored=scored, risks=(None,) * len(pool), fallback=True)
        risks = tuple(float(r) if math.isfinite(r) else None for r in rates)
        ok = [i for i in scored if risks[i] is not None]
        if not ok:
            return Selection(index=0, scored=scored, risks=risks, fallback=True)
        return Selection(index=min(ok, key=lambda i: (risks[i], i)), scored=scored, risks=risks)


def check_ranks_actions(risk_model: object, selector_name: str = "causal_risk_ranked") -> None:
    """Refuse a risk model whose outcome does not depend on the action (one-line
    ``ValueError``): a model that says which action nodes are parents of its collision node
    (``action_parents``, as ``crrl_mj.causal.RiskModel`` does) and lists none gives every
    candidate the same risk, so risk-ranked selection would silently be "first candidate"."""
    parents = getattr(risk_model, "action_parents", None)
    if parents is not None and len(tuple(parents)) == 0:
        label = getattr(risk_model, "label", None) or type(risk_model).__name__
        raise ValueError(f"selector {selector_name!r} needs a risk model with action nodes among the collision "
                         f"node's parents; {label} has none (a state_only model cannot rank candidates)")


def _valid_values(result: RiskResultLike, attribute: str, count: int) -> list[float | None]:
    """Per-candidate values of ``result.<attribute>``, ``None`` where unusable."""
    values = np.asarray(getattr(result, attribute), dtype=np.float64).reshape(-1)
    valid = np.asarray(result.valid, dtype=bool).reshape(-1)
    if values.shape[0] != count or valid.shape[0] != count:
        return [None] * count  # malformed answer: treat the whole query as failed
    return [
        float(value) if ok and math.isfinite(value) else None
        for value, ok in zip(values.tolist(), valid.tolist(), strict=True)
    ]


def _query(
    risk_model: RiskModelLike | None,
    risk_state: Mapping[str, object],
    candidates: np.ndarray,
    attribute: str,
) -> list[float | None]:
    if risk_model is None:
        return [None] * len(candidates)
    try:
        result = risk_model.risk(risk_state, candidates)
        return _valid_values(result, attribute, len(candidates))
    except Exception:  # any failed query only skips its candidates (paper), never the step
        return [None] * len(candidates)


def _query_collision(
    risk_model: RiskModelLike | None, risk_state: Mapping[str, object], candidates: np.ndarray
) -> tuple[float | None, ...]:
    return tuple(_query(risk_model, risk_state, candidates, "collision"))


def make_selector(name: str, config: RecoveryConfig | None = None) -> RecoverySelector:
    """Selector by name: ``"heuristic_cycling"`` or ``"causal_risk_ranked"``. ``"oracle"``
    needs a simulator and is refused here (``crrl_mj.envs.intervention.oracle_selector``)."""
    config = config or RecoveryConfig()
    if name == OracleSelector.name:
        raise ValueError("selector 'oracle' rolls candidates out in the simulator from restored states: build it "
                         "with crrl_mj.envs.intervention.oracle_selector(simulator); it is not available by name")
    if name == HeuristicCycling.name:
        return HeuristicCycling()
    if name == CausalRiskRanked.name:
        return CausalRiskRanked(config.candidates_per_query if config.risk_scoring == "window" else None)
    raise ValueError(
        f"unknown selector {name!r}; choose {HeuristicCycling.name!r} or {CausalRiskRanked.name!r}"
    )


# --------------------------------------------------------------------------------------------
# Arbiter
# --------------------------------------------------------------------------------------------
@dataclass
class EpisodeRecoveryStats:
    """Per-episode recovery counters (docs/evaluation.md metrics)."""

    recoveries: int = 0
    """Recoveries started."""
    successes: int = 0
    timeouts: int = 0
    interrupted: int = 0
    """Recoveries still running when the episode was reset."""
    recovery_actions: int = 0
    """Control steps executed under recovery."""
    durations: list[int] = field(default_factory=list)
    """Recovery actions per finished (success / timeout / interrupted) recovery."""
    triggers: dict[str, int] = field(default_factory=lambda: dict.fromkeys(Trigger.ALL, 0))
    fallbacks: int = 0
    """Risk-ranked steps where every query failed and the first candidate was used."""
    reverse_actions: int = 0
    """Recovery actions whose executed throttle was negative (reverse)."""
    respawns_requested: int = 0
    """Recoveries that timed out with their trigger still active and asked for a respawn."""
    trigger_durations: dict[str, list[int]] = field(
        default_factory=lambda: {name: [] for name in Trigger.ALL}
    )
    """Durations of the finished recoveries, per trigger."""

    @property
    def success_rate(self) -> float:
        """Successes / recoveries started, 0.0 when none started."""
        return self.successes / self.recoveries if self.recoveries else 0.0

    @property
    def mean_duration(self) -> float:
        """Mean recovery duration in steps, 0.0 when none finished."""
        return float(np.mean(self.durations)) if self.durations else 0.0

    def as_dict(self) -> dict[str, float | int]:
        """Flat scalars for metric logging."""
        return {
            "recoveries": self.recoveries,
            "successes": self.successes,
            "timeouts": self.timeouts,
            "interrupted": self.interrupted,
            "recovery_actions": self.recovery_actions,
            "success_rate": self.success_rate,
            "mean_duration": self.mean_duration,
            "fallbacks": self.fallbacks,
            "reverse_actions": self.reverse_actions,
            "respawns_requested": self.respawns_requested,
            "one_step_recoveries": sum(1 for d in self.durations if d <= 1),
            **{f"trigger_{name}": count for name, count in self.triggers.items()},
        }


@dataclass(frozen=True)
class ArbiterOutput:
    """Result of one arbiter step.

    ``action`` is the pre-smoothing ``(steer, throttle)`` command for the environment and the
    action PPO should store. ``recovering`` says whether it came from the recovery module.
    ``events`` are zero or more ``/{v}/recovery`` JSON events, in order ("end" of a finished
    recovery, "start" of a new one, "action" for the executed recovery step). ``failure_risk``
    is P(failure | s, a_executed) for recovery steps when a risk model answered, else None.
    """

    action: np.ndarray
    recovering: bool
    events: tuple[dict[str, Any], ...] = ()
    failure_risk: float | None = None
    trigger: str | None = None
    respawn: bool = False
    """A recovery just timed out with its trigger still active and
    ``respawn_after_failed_recovery`` is on: the caller should respawn the ego now."""


def _as_list(action: np.ndarray | Sequence[float]) -> list[float]:
    return [float(value) for value in action]


class RecoveryArbiter:
    """Per-vehicle recovery state machine (rules: :class:`RecoveryConfig`, docs/recovery.md).

    Per step (``step``): update the stall counter and the contact / off-road stretch trackers;
    if a recovery is running, end it on success (speed > 5 km/h and, by default, its trigger
    cleared) or timeout; if none is running and the caps allow, start one on collision /
    off-road (once per stretch by default) or stall; while recovering, execute the held
    candidate or, every ``recovery_hold`` steps, select a new one from the speed-dependent
    pool, and blend it with PPO (forward) or apply it directly (reverse). Otherwise the PPO
    action is returned unchanged.

    The stall counter keeps counting during a recovery but is cleared when a recovery starts:
    a stall re-triggers only after another ``stall_steps`` slow steps, which gives PPO a
    window to act between attempts.
    """

    def __init__(
        self,
        config: RecoveryConfig | None = None,
        selector: RecoverySelector | None = None,
        risk_model: RiskModelLike | None = None,
    ) -> None:
        self.config = config or RecoveryConfig()
        self.selector = selector if selector is not None else HeuristicCycling()
        if self.selector.needs_risk_model and risk_model is None:
            raise ValueError(f"selector {self.selector.name!r} needs a risk_model")
        if self.selector.needs_risk_model:
            check_ranks_actions(risk_model, self.selector.name)
        self.risk_model = risk_model
        self._pools = _PoolTable(self.config)
        self.contact = StretchTracker(self.config.contact_gap_steps)
        self.off_road = StretchTracker(self.config.contact_gap_steps)
        self.episode = -1
        self.recovering = False
        self.reset()

    # -- episode bookkeeping -----------------------------------------------------------------
    def reset(self, episode: int | None = None) -> dict[str, Any] | None:
        """Start a new episode; returns the "end" event of an interrupted recovery, if any.

        Args:
            episode: index written into events; default: previous index + 1.
        """
        interrupted = self._interrupt()
        self.episode = self.episode + 1 if episode is None else int(episode)
        self.step_index = 0
        self.stall_counter = 0
        self.recovering = False
        self.recovery_trigger: str | None = None
        self.recovery_steps = 0
        self.stats = EpisodeRecoveryStats()
        self.selector.reset()
        self.contact.reset()
        self.off_road.reset()
        self._triggered = {Trigger.COLLISION: 0, Trigger.OFF_ROAD: 0}
        self._held: np.ndarray | None = None
        self._held_seek: Action | None = None
        self._hold_left = 0
        return interrupted

    def _interrupt(self, reason: str | None = None) -> dict[str, Any] | None:
        if not self.recovering:
            return None
        self.stats.interrupted += 1
        self.stats.durations.append(self.recovery_steps)
        event = self._event("end", outcome=None)
        if reason is not None:
            event["reason"] = reason
        self.recovering = False
        self.recovery_trigger = None
        self._held, self._held_seek, self._hold_left = None, None, 0
        return event

    def on_respawn(self) -> dict[str, Any] | None:
        """The ego was put back at its spawn: end a running recovery (an "end" event with
        outcome null and ``reason: "respawn"``, returned), forget the stretches and the stall
        counter. The caps and the episode's counters stay."""
        event = self._interrupt("respawn")
        self.contact.end()
        self.off_road.end()
        self.stall_counter = 0
        return event

    @property
    def can_start_recovery(self) -> bool:
        """False once either per-episode cap is reached (stall may still start one unless
        ``caps_apply_to_stall``)."""
        return (
            self.stats.successes < self.config.max_successful_recoveries
            and self.stats.recoveries < self.config.max_recoveries
        )

    # -- the per-step decision ---------------------------------------------------------------
    def detect_trigger(self, state: VehicleState) -> str | None:
        """The first firing trigger (collision, off-road, stalled) for ``state``, else None.

        Reads the stall counter and the stretch trackers as already updated for this step.
        In ``"event"`` mode a contact / off-road stretch fires only once; spent caps silence
        collision and off-road (and stall only with ``caps_apply_to_stall``).
        """
        config = self.config
        capped = not self.can_start_recovery
        if not capped:
            if config.trigger_mode == "event":
                if (config.trigger_on_collision and self.contact.active
                        and self._triggered[Trigger.COLLISION] != self.contact.index):
                    return Trigger.COLLISION
                if (config.trigger_on_off_road and self.off_road.active
                        and self._triggered[Trigger.OFF_ROAD] != self.off_road.index):
                    return Trigger.OFF_ROAD
            else:
                if config.trigger_on_collision and state.collision:
                    return Trigger.COLLISION
                if config.trigger_on_off_road and state.off_road:
                    return Trigger.OFF_ROAD
        if capped and config.caps_apply_to_stall:
            return None
        if config.trigger_on_stall and self.stall_counter > config.stall_steps:
            return Trigger.STALLED
        return None

    def trigger_cleared(self, state: VehicleState, trigger: str | None = None) -> bool:
        """Whether the running recovery's trigger no longer holds: contact stretch over
        (collision), within 2 m of the lane (off-road), or faster than the success speed."""
        trigger = trigger or self.recovery_trigger
        if trigger == Trigger.COLLISION:
            return not self.contact.active
        if trigger == Trigger.OFF_ROAD:
            return not self.off_road.active
        return state.speed_kmh > self.config.success_speed_kmh

    def _update_stall_counter(self, speed_kmh: float) -> None:
        if speed_kmh < self.config.stall_speed_kmh:
            self.stall_counter += 1
        elif speed_kmh > self.config.stall_reset_speed_kmh:
            self.stall_counter = 0
        # in between: hold (documented in RecoveryConfig.stall_reset_speed_kmh)

    def step(
        self,
        state: VehicleState | Mapping[str, Any],
        ppo_action: np.ndarray | Sequence[float],
    ) -> ArbiterOutput:
        """Decide this control step's command.

        Args:
            state: the vehicle's state *before* the action is applied.
            ppo_action: the policy's ``(steer, throttle)``; returned unchanged outside recovery.

        Returns:
            The command and its events; see :class:`ArbiterOutput`.
        """
        if not isinstance(state, VehicleState):
            state = VehicleState.from_mapping(state)
        config = self.config
        speed = state.speed_kmh
        events: list[dict[str, Any]] = []
        self._update_stall_counter(speed)
        self.contact.update(state.collision)
        self.off_road.update(state.off_road)
        respawn = False

        if (self.recovering and self.recovery_trigger == Trigger.OFF_ROAD
                and config.collision_preempts_off_road and config.trigger_mode == "event"
                and self.contact.active and self._triggered[Trigger.COLLISION] != self.contact.index):
            # a new collision ends the off-road recovery; the collision recovery takes over
            # below and the same off-road stretch may trigger again once it is done
            events.append(self._interrupt("collision"))
            self._triggered[Trigger.OFF_ROAD] = -1

        if self.recovering:
            outcome = None
            cleared = self.trigger_cleared(state)
            if speed > config.success_speed_kmh and (cleared or not config.success_requires_clear):
                outcome = "success"
            elif self.recovery_steps >= config.timeout_steps:
                outcome = "timeout"
                respawn = (config.respawn_after_failed_recovery and not cleared
                           and self.recovery_trigger in (Trigger.COLLISION, Trigger.OFF_ROAD))
            if outcome is not None:
                events.append(self._finish(outcome, respawn=respawn))

        if not self.recovering and not respawn:
            trigger = self.detect_trigger(state)
            if trigger is not None:
                events.append(self._start(trigger, state))

        if not self.recovering:
            self.step_index += 1
            action = ppo_action if isinstance(ppo_action, np.ndarray) else np.asarray(ppo_action)
            return ArbiterOutput(action=action, recovering=False, events=tuple(events),
                                 respawn=respawn)

        pool, seekers = self._pool(state)
        held = self._held is not None and self._hold_left > 0
        if held:
            chosen = self._held
            if self._held_seek is not None and state.knows_lane:  # closed loop: fresh steer
                chosen = self._seek_action(self._held_seek, state)
                self._held = chosen
            selection = Selection(index=-1)
            self._hold_left -= 1
        else:
            selection = self.selector.select(pool, state, self.risk_model)
            chosen = pool[selection.index]
            self._held, self._hold_left = chosen, config.recovery_hold - 1
            self._held_seek = seekers[selection.index] if seekers is not None else None
        executed = self._execute(chosen, ppo_action,
                                 self.config.lane_seek_blend if self._held_seek is not None else None)
        self.recovery_steps += 1
        self.stats.recovery_actions += 1
        self.stats.fallbacks += int(selection.fallback)
        self.stats.reverse_actions += int(executed[1] < 0.0)

        failure_risk = None
        if config.query_failure_risk and self.risk_model is not None:
            failure_risk = _query(
                self.risk_model, state.risk_state, executed.reshape(1, 2), "failure"
            )[0]

        event = self._event(
            "action",
            pool=pool,
            candidates=list(selection.scored),
            risks=list(selection.risks),
            chosen=chosen,
            executed=executed,
            fallback=selection.fallback,
        )
        event["held"] = held
        events.append(event)
        self.step_index += 1
        return ArbiterOutput(
            action=executed,
            recovering=True,
            events=tuple(events),
            failure_risk=failure_risk,
            trigger=self.recovery_trigger,
        )

    def _pool(self, state: VehicleState) -> tuple[np.ndarray, tuple[Action | None, ...] | None]:
        """This step's candidate pool and, per row, the lane seeker ``(approach_deg, throttle)``
        that produced it (None: a fixed candidate; ``seekers`` None: no lane seekers at all).

        Off-road recoveries with ``off_road_candidates="lane_seek"`` and a known lane get the
        lane seekers, followed below the moving speed by the speed pool's reverse candidates;
        everything else gets the speed pool (RecoveryConfig docstring)."""
        speed_pool = self._pools.pool(state.speed_kmh)
        config = self.config
        if (self.recovery_trigger != Trigger.OFF_ROAD or config.off_road_candidates != "lane_seek"
                or not state.knows_lane):
            return speed_pool, None
        seekers: list[Action | None] = [(float(a), float(t)) for a, t in config.lane_seek_pool]
        rows = [self._seek_action(spec, state) for spec in seekers]
        if state.speed_kmh < config.pool_moving_kmh:
            for row in speed_pool:
                if row[1] < 0.0:
                    rows.append(np.asarray(row, dtype=np.float64))
                    seekers.append(None)
        return np.stack(rows), tuple(seekers)

    def _seek_action(self, seeker: Action, state: VehicleState) -> np.ndarray:
        approach, throttle = seeker
        steer = lane_seek_steer(state.lane_offset_m, state.heading_error_rad, approach, self.config)
        return np.array([steer, throttle], dtype=np.float64)

    def _execute(self, chosen: np.ndarray, ppo_action: np.ndarray | Sequence[float],
                 blend: float | None = None) -> np.ndarray:
        """Forward: blend with PPO (clipped to the action box first; ``blend`` default
        ``forward_blend``); reverse: apply directly."""
        if chosen[1] < 0.0:
            # Reverse is rule-based and bounded (paper: PPO never learned reverse control).
            return chosen.copy()
        blend = self.config.forward_blend if blend is None else blend
        ppo = np.clip(np.asarray(ppo_action, dtype=np.float64).reshape(2), -1.0, 1.0)
        # Gaussian PPO samples can leave [-1, 1]; clip so the blend stays a valid command.
        return np.clip(blend * chosen + (1.0 - blend) * ppo, -1.0, 1.0)

    def _start(self, trigger: str, state: VehicleState) -> dict[str, Any]:
        self.recovering = True
        self.recovery_trigger = trigger
        self.recovery_steps = 0
        self.stall_counter = 0
        self._held, self._held_seek, self._hold_left = None, None, 0
        if trigger == Trigger.COLLISION:
            self._triggered[trigger] = self.contact.index
        elif trigger == Trigger.OFF_ROAD:
            self._triggered[trigger] = self.off_road.index
        self.stats.recoveries += 1
        self.stats.triggers[trigger] += 1
        return self._event("start", pool=self._pool(state)[0])

    def _finish(self, outcome: str, *, respawn: bool = False) -> dict[str, Any]:
        if outcome == "success":
            self.stats.successes += 1
        else:
            self.stats.timeouts += 1
        self.stats.durations.append(self.recovery_steps)
        if self.recovery_trigger in self.stats.trigger_durations:
            self.stats.trigger_durations[self.recovery_trigger].append(self.recovery_steps)
        event = self._event("end", outcome=outcome)
        event["respawn"] = bool(respawn)
        self.stats.respawns_requested += int(respawn)
        self.recovering = False
        self.recovery_trigger = None
        self._held, self._held_seek, self._hold_left = None, None, 0
        return event

    def _event(
        self,
        kind: str,
        *,
        pool: np.ndarray | None = None,
        candidates: list[int] | None = None,
        risks: list[float | None] | None = None,
        chosen: np.ndarray | None = None,
        executed: np.ndarray | None = None,
        outcome: str | None = None,
        fallback: bool = False,
    ) -> dict[str, Any]:
        """A ``/{v}/recovery`` event (CONTRACTS.md); plain Python types, JSON-serialisable.

        Beyond the contract's fields: ``executed`` (the command after blending) and
        ``fallback`` (every causal query failed). Failed risks are ``None`` (JSON null).
        """
        return {
            "episode": self.episode,
            "step": self.step_index,
            "event": kind,
            "trigger": self.recovery_trigger,
            "pool": [_as_list(row) for row in pool] if pool is not None else [],
            "candidates": candidates or [],
            "risks": risks or [],
            "chosen": _as_list(chosen) if chosen is not None else None,
            "executed": _as_list(executed) if executed is not None else None,
            "fallback": fallback,
            "outcome": outcome,
            "duration_steps": self.recovery_steps,
        }
