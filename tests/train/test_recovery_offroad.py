"""Off-road recovery brings the car back to the lane (docs/recovery.md).

Crafted states for the lane-seeking candidates (pure arbiter) and the off-road scene on the
real simulator: V2 3-4 m beside its lane, on the sidewalk, must be back within 2 m and the
recovery must end as a success within the timeout, heuristic and risk-ranked alike.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from crrl_mj.causal.preprocess import STEER_BINS, THROTTLE_BINS
from crrl_mj.train.recovery import (
    LANE_SEEK_POOL_THREE,
    RecoveryArbiter,
    RecoveryConfig,
    VehicleState,
    candidate_pool,
    lane_seek_steer,
    make_selector,
)
from crrl_mj.train.recovery_scenes import offroad_trial, wall_scene_env


# ------------------------------------------------------------------ the steer law, signs
@pytest.mark.parametrize(
    ("offset", "heading", "sign"),
    [
        (3.0, 0.0, +1),  # left of the lane, parallel: steer right (positive)
        (-3.0, 0.0, -1),  # right of the lane: steer left
        (3.0, math.pi, -1),  # left of the lane but facing against it: its right is the lane
        (-3.0, -math.pi + 0.01, +1),
        (3.0, -math.radians(80.0), -1),  # already heading right too steeply: ease off
    ],
)
def test_lane_seek_steer_turns_towards_the_lane(offset: float, heading: float, sign: int) -> None:
    steer = lane_seek_steer(offset, heading, 45.0)
    assert np.sign(steer) == sign
    assert -1.0 <= steer <= 1.0


def test_lane_seek_steer_is_straight_on_the_lane_centre() -> None:
    assert lane_seek_steer(0.0, 0.0, 45.0) == 0.0
    # on the centre but pointing left of the lane: straighten up by steering right
    assert lane_seek_steer(0.0, 0.2, 45.0) > 0.0


# ------------------------------------------------------------ the arbiter, crafted states
def off_road_state(offset: float = -3.5, heading: float = 0.0, speed: float = 15.0,
                   lane: bool = True) -> VehicleState:
    if not lane:
        return VehicleState(speed_kmh=speed, off_road=True)
    return VehicleState(speed_kmh=speed, off_road=True, lane_offset_m=offset, heading_error_rad=heading)


def test_off_road_recovery_uses_lane_seekers_recomputed_every_held_step() -> None:
    config = RecoveryConfig()
    arbiter = RecoveryArbiter(config)
    out = arbiter.step(off_road_state(-3.5, 0.0), [0.0, 0.5])
    start = [e for e in out.events if e["event"] == "start"][0]
    assert start["trigger"] == "off_road"
    assert len(start["pool"]) == len(config.lane_seek_pool)  # moving: lane seekers only
    first = out.action.copy()
    assert first[0] < -0.5  # right of the lane: a hard left, not the moving pool's +-0.15
    # the car has turned towards the lane and come closer: the held seeker eases its steer
    out = arbiter.step(off_road_state(-2.5, math.radians(40.0)), [0.0, 0.5])
    action = [e for e in out.events if e["event"] == "action"][0]
    assert action["held"] is True
    assert out.action[0] > first[0] + 0.3


def test_slow_off_road_pool_keeps_the_reverse_candidates() -> None:
    config = RecoveryConfig()
    arbiter = RecoveryArbiter(config)
    out = arbiter.step(off_road_state(speed=0.3), [0.0, 0.0])
    pool = np.asarray([e for e in out.events if e["event"] == "start"][0]["pool"])
    reverse = candidate_pool(0.3, config)[candidate_pool(0.3, config)[:, 1] < 0]
    assert len(pool) == len(config.lane_seek_pool) + len(reverse)
    np.testing.assert_allclose(pool[len(config.lane_seek_pool):], reverse)


@pytest.mark.parametrize("config", [RecoveryConfig(off_road_candidates="pool"), RecoveryConfig.paper_literal()])
def test_paper_option_and_unknown_lane_keep_the_speed_pool(config: RecoveryConfig) -> None:
    for state in (off_road_state(), off_road_state(lane=False)):
        arbiter = RecoveryArbiter(config)
        out = arbiter.step(state, [0.0, 0.5])
        pool = np.asarray([e for e in out.events if e["event"] == "start"][0]["pool"])
        np.testing.assert_allclose(pool, candidate_pool(15.0, config))
    arbiter = RecoveryArbiter(RecoveryConfig())  # default rules, lane unknown: speed pool too
    out = arbiter.step(off_road_state(lane=False), [0.0, 0.5])
    np.testing.assert_allclose([e for e in out.events if e["event"] == "start"][0]["pool"],
                               candidate_pool(15.0))


class _PreferGentleSteer:
    """Risk grows with |steer|: risk-ranked selection must still pick a lane seeker."""

    def risk(self, state, candidates):
        c = np.asarray(candidates, dtype=float)
        value = 0.1 + 0.5 * np.abs(c[:, 0])

        class R:
            collision = value
            failure = value
            valid = np.ones(len(c), dtype=bool)

        return R()


def test_risk_ranked_ranks_the_lane_seekers_by_their_current_command() -> None:
    config = RecoveryConfig()
    arbiter = RecoveryArbiter(config, make_selector("causal_risk_ranked", config), _PreferGentleSteer())
    out = arbiter.step(off_road_state(-3.5, math.radians(10.0)), [0.0, 0.5])
    action = [e for e in out.events if e["event"] == "action"][0]
    pool = np.asarray(action["pool"])
    assert action["candidates"] == list(range(len(pool)))
    gentlest = int(np.argmin(np.abs(pool[:, 0])))
    np.testing.assert_allclose(action["chosen"], pool[gentlest])
    assert action["chosen"][0] < 0.0  # still towards the lane (left)


class _CellRisk:
    """Risk read from the (steer_cat, throttle_cat) cell of each candidate, as the fitted
    Bayesian network reads it: candidates in one cell get the same risk."""

    def risk(self, state, candidates):
        c = np.asarray(candidates, dtype=float)
        value = np.array([0.2 + 0.1 * STEER_BINS.code(s) + 0.03 * THROTTLE_BINS.code(abs(t))
                          for s, t in c])

        class R:
            collision = value
            failure = value
            valid = np.ones(len(c), dtype=bool)

        return R()


def _first_decision(config: RecoveryConfig) -> dict:
    arbiter = RecoveryArbiter(config, make_selector("causal_risk_ranked", config), _CellRisk())
    # 6 m beside the lane, parallel to it: every seeker asks for full lock first
    out = arbiter.step(off_road_state(-6.0, 0.0), [0.0, 0.5])
    return [e for e in out.events if e["event"] == "action"][0]


def test_risk_ranked_tells_the_default_lane_seekers_apart_when_their_steer_saturates() -> None:
    action = _first_decision(RecoveryConfig())
    pool, risks = np.asarray(action["pool"]), np.asarray(action["risks"])
    assert np.all(np.abs(pool[:, 0]) == 1.0)  # saturated
    assert len(np.unique(risks)) == len(risks)  # one cell each: no tie for the lowest risk
    np.testing.assert_allclose(action["chosen"], pool[int(np.argmin(risks))])
    # the seekers before: three saturated commands in one cell, so the lowest risk ties
    old = _first_decision(RecoveryConfig(lane_seek_pool=LANE_SEEK_POOL_THREE))
    assert np.sum(np.asarray(old["risks"]) == min(old["risks"])) == 3


def test_lane_seek_config_is_checked() -> None:
    with pytest.raises(ValueError, match="off_road_candidates"):
        RecoveryConfig(off_road_candidates="towards_lane")
    with pytest.raises(ValueError, match="lane_seek_pool"):
        RecoveryConfig(lane_seek_pool=((95.0, 0.4),))
    with pytest.raises(ValueError, match="lane_seek_gain"):
        RecoveryConfig(lane_seek_gain=0.0)


# --------------------------------------------------- the off-road scene (real physics, seeded)
@pytest.fixture(scope="module")
def scene_env():
    env = wall_scene_env()
    yield env
    env.close()


@pytest.mark.parametrize("selector", ["heuristic_cycling", "causal_risk_ranked"])
def test_default_recovery_brings_an_off_road_car_back_to_the_lane(scene_env, selector: str) -> None:
    config = RecoveryConfig()
    results = [offroad_trial(scene_env, seed, selector, config) for seed in range(10)]
    assert all(3.0 <= start <= 4.1 for start, *_ in results), results  # really 3-4 m off
    back = [o == "success" and final < 2.0 and d < config.timeout_steps for _, final, o, d in results]
    assert sum(back) >= 9, results


def test_fixed_gentle_pool_leaves_off_road_cars_off_the_road(scene_env) -> None:
    """The control: the speed pool's gentle steer times out on most of the same trials."""
    config = RecoveryConfig(off_road_candidates="pool")
    results = [offroad_trial(scene_env, seed, "heuristic_cycling", config) for seed in range(10)]
    assert sum(o == "success" for _, _, o, _ in results) <= 6, results


def test_a_collision_during_an_off_road_recovery_hands_over_to_a_collision_recovery() -> None:
    config = RecoveryConfig()
    arbiter = RecoveryArbiter(config)
    arbiter.step(off_road_state(-3.5, 0.0, speed=10.0), [0.0, 0.5])
    assert arbiter.recovery_trigger == "off_road"
    blocked = VehicleState(speed_kmh=0.2, off_road=True, collision=True, lane_offset_m=-3.5,
                           heading_error_rad=0.0)
    out = arbiter.step(blocked, [0.0, 0.5])
    kinds = [(e["event"], e["trigger"], e.get("reason")) for e in out.events]
    assert kinds[:2] == [("end", "off_road", "collision"), ("start", "collision", None)]
    assert arbiter.recovery_trigger == "collision"
    # the collision pools (very slow: reverse included) now drive, not the lane seekers
    np.testing.assert_allclose([e for e in out.events if e["event"] == "start"][0]["pool"],
                               candidate_pool(0.2, config))
    # contact over and moving again: the collision recovery succeeds, and the same off-road
    # stretch triggers a fresh off-road recovery
    free = VehicleState(speed_kmh=8.0, off_road=True, lane_offset_m=-3.0, heading_error_rad=0.3)
    outcomes = []
    for _ in range(config.contact_gap_steps + 1):
        out = arbiter.step(free, [0.0, 0.5])
        outcomes += [(e["event"], e["trigger"], e["outcome"]) for e in out.events if e["event"] != "action"]
    assert ("end", "collision", "success") in outcomes
    assert ("start", "off_road", None) in outcomes
    # paper-literal: no hand-over, the off-road recovery keeps running
    literal = RecoveryArbiter(RecoveryConfig(collision_preempts_off_road=False))
    literal.step(off_road_state(-3.5, 0.0, speed=10.0), [0.0, 0.5])
    out = literal.step(blocked, [0.0, 0.5])
    assert literal.recovery_trigger == "off_road"
    assert not [e for e in out.events if e["event"] in ("start", "end")]


def test_lane_seekers_drive_alone_by_default() -> None:
    arbiter = RecoveryArbiter(RecoveryConfig())
    out = arbiter.step(off_road_state(-3.5, 0.0), [1.0, -0.5])  # PPO pulls the other way
    action = [e for e in out.events if e["event"] == "action"][0]
    np.testing.assert_allclose(out.action, action["chosen"])
    blended = RecoveryArbiter(RecoveryConfig(lane_seek_blend=0.8))
    out = blended.step(off_road_state(-3.5, 0.0), [1.0, -0.5])
    chosen = np.asarray([e for e in out.events if e["event"] == "action"][0]["chosen"])
    np.testing.assert_allclose(out.action, np.clip(0.8 * chosen + 0.2 * np.array([1.0, -0.5]), -1, 1))
