"""Behaviour of the recovery arbiter: triggers, pools, selection, execution, termination."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Mapping

import numpy as np
import pytest

from crrl_mj.train.recovery import (
    ArbiterOutput,
    CausalRiskRanked,
    HeuristicCycling,
    RecoveryArbiter,
    RecoveryConfig,
    RiskModelLike,
    Trigger,
    VehicleState,
    candidate_pool,
    make_selector,
)

CONFIG = RecoveryConfig()
PPO_ACTION = np.array([0.5, 1.0])


class TableRisk:
    """Fake risk model: collision risk per candidate from a dict, invalid when missing."""

    def __init__(self, collision: Mapping[tuple[float, float], float], failure: float = 0.3):
        self.collision = {tuple(np.round(k, 6)): v for k, v in collision.items()}
        self.failure_value = failure
        self.calls: list[np.ndarray] = []

    def risk(self, state: Mapping[str, object], candidates: np.ndarray):
        self.calls.append(np.array(candidates))
        keys = [tuple(np.round(row, 6)) for row in candidates]
        valid = np.array([k in self.collision for k in keys])
        collision = np.array([self.collision.get(k, 1.0) for k in keys])
        failure = np.full(len(keys), self.failure_value)
        return _Result(collision, failure, valid)


class _Result:
    def __init__(self, collision: np.ndarray, failure: np.ndarray, valid: np.ndarray):
        self.collision, self.failure, self.valid = collision, failure, valid


class BrokenRisk:
    """Risk model whose every query raises (e.g. unseen evidence crashing inference)."""

    def risk(self, state: Mapping[str, object], candidates: np.ndarray):
        raise KeyError("unseen evidence")


def stopped(**kwargs: object) -> VehicleState:
    return VehicleState(speed_kmh=0.0, **kwargs)  # type: ignore[arg-type]


def cruising(**kwargs: object) -> VehicleState:
    return VehicleState(speed_kmh=20.0, **kwargs)  # type: ignore[arg-type]


def start_recovery(arbiter: RecoveryArbiter, speed_kmh: float = 0.0) -> ArbiterOutput:
    out = arbiter.step(VehicleState(speed_kmh=speed_kmh, collision=True), PPO_ACTION)
    assert out.recovering
    return out


# ----------------------------------------------------------------------------------- triggers
def test_no_trigger_while_driving_normally() -> None:
    arbiter = RecoveryArbiter()
    for _ in range(200):
        out = arbiter.step(cruising(), PPO_ACTION)
        assert not out.recovering and out.events == ()
        np.testing.assert_array_equal(out.action, PPO_ACTION)
    assert arbiter.stats.recoveries == 0


@pytest.mark.parametrize(
    ("state", "trigger"),
    [
        (cruising(collision=True), Trigger.COLLISION),
        (cruising(off_road=True), Trigger.OFF_ROAD),
    ],
)
def test_event_triggers_fire_immediately(state: VehicleState, trigger: str) -> None:
    arbiter = RecoveryArbiter()
    out = arbiter.step(state, PPO_ACTION)
    assert out.recovering and out.trigger == trigger
    assert [e["event"] for e in out.events] == ["start", "action"]
    assert out.events[0]["trigger"] == trigger


def test_triggers_can_be_disabled() -> None:
    config = RecoveryConfig(trigger_on_collision=False, trigger_on_off_road=False)
    arbiter = RecoveryArbiter(config)
    assert not arbiter.step(cruising(collision=True, off_road=True), PPO_ACTION).recovering


def test_stall_fires_after_more_than_50_slow_steps() -> None:
    arbiter = RecoveryArbiter()
    for _ in range(CONFIG.stall_steps):
        assert not arbiter.step(VehicleState(speed_kmh=0.4), PPO_ACTION).recovering
    out = arbiter.step(VehicleState(speed_kmh=0.4), PPO_ACTION)
    assert out.recovering and out.trigger == Trigger.STALLED


def test_stall_counter_holds_between_thresholds_and_resets_above_2kmh() -> None:
    arbiter = RecoveryArbiter()
    for _ in range(40):
        arbiter.step(VehicleState(speed_kmh=0.1), PPO_ACTION)
    for _ in range(100):  # creeping at 1-2 km/h: counter holds, no trigger
        assert not arbiter.step(VehicleState(speed_kmh=1.5), PPO_ACTION).recovering
    assert arbiter.stall_counter == 40
    arbiter.step(VehicleState(speed_kmh=2.0), PPO_ACTION)  # not *above* 2.0: still holds
    assert arbiter.stall_counter == 40
    arbiter.step(VehicleState(speed_kmh=2.1), PPO_ACTION)
    assert arbiter.stall_counter == 0
    for _ in range(CONFIG.stall_steps):
        assert not arbiter.step(VehicleState(speed_kmh=0.0), PPO_ACTION).recovering
    assert arbiter.step(VehicleState(speed_kmh=0.0), PPO_ACTION).recovering


def test_stall_after_holding_counts_on_from_held_value() -> None:
    arbiter = RecoveryArbiter()
    for _ in range(45):
        arbiter.step(VehicleState(speed_kmh=0.0), PPO_ACTION)
    arbiter.step(VehicleState(speed_kmh=1.0), PPO_ACTION)
    outs = [arbiter.step(VehicleState(speed_kmh=0.0), PPO_ACTION) for _ in range(6)]
    assert [o.recovering for o in outs] == [False] * 5 + [True]


def test_state_can_be_a_plain_mapping_or_an_env_observation() -> None:
    arbiter = RecoveryArbiter()
    assert arbiter.step({"speed_kmh": 10.0, "off_road": True}, PPO_ACTION).trigger == "off_road"
    obs = {
        "v2/speed_kmh": np.float64(3.0),
        "v2/collision_impulse": np.float64(12.5),
        "v2/collision_with": np.int32(1),
        "v2/off_road": np.bool_(False),
    }
    state = VehicleState.from_observation(obs, "v2", risk_state={"distance_m": 4.0})
    assert state == VehicleState(
        3.0, collision=True, off_road=False, risk_state={"distance_m": 4.0}
    )


# -------------------------------------------------------------------------------------- pools
@pytest.mark.parametrize(
    ("speed", "expected"),
    [
        (0.0, [(0, -0.3), (-0.3, -0.3), (0.3, -0.3), (0, 0.4), (-0.4, 0.35), (0.4, 0.35)]),
        (0.99, [(0, -0.3), (-0.3, -0.3), (0.3, -0.3), (0, 0.4), (-0.4, 0.35), (0.4, 0.35)]),
    ],
)
def test_very_slow_pool_is_the_papers(speed: float, expected: list[tuple[float, float]]) -> None:
    np.testing.assert_allclose(candidate_pool(speed), expected)


@pytest.mark.parametrize("speed", [1.0, 3.0, 4.99])
def test_slow_pool_three_forward_with_varying_steer_plus_light_reverse(speed: float) -> None:
    pool = candidate_pool(speed)
    assert pool.shape == (4, 2)
    forward = pool[pool[:, 1] > 0]
    assert len(forward) == 3 and len(set(forward[:, 0])) == 3
    np.testing.assert_allclose(pool[pool[:, 1] < 0], [(0.0, -0.2)])


@pytest.mark.parametrize("speed", [5.0, 12.0, 40.0])
def test_moving_pool_three_forward_gentle_steer(speed: float) -> None:
    pool = candidate_pool(speed)
    assert pool.shape == (3, 2)
    assert np.all(pool[:, 1] > 0) and np.all(np.abs(pool[:, 0]) <= 0.2)
    assert len(set(pool[:, 0])) == 3


def test_pools_are_read_only() -> None:
    with pytest.raises(ValueError):
        candidate_pool(0.0)[0, 0] = 1.0


def test_pool_follows_current_speed_during_recovery() -> None:
    arbiter = RecoveryArbiter()
    start_recovery(arbiter, speed_kmh=0.0)
    out = arbiter.step(VehicleState(speed_kmh=3.0), PPO_ACTION)
    assert len(out.events[-1]["pool"]) == 4


# ---------------------------------------------------------------------------------- selection
def test_heuristic_cycling_is_round_robin_and_persists_across_recoveries() -> None:
    config = RecoveryConfig(timeout_steps=4)
    arbiter = RecoveryArbiter(config, HeuristicCycling())
    pool = candidate_pool(0.0)
    chosen = [start_recovery(arbiter).events[-1]["chosen"]]
    for _ in range(3):
        chosen.append(arbiter.step(stopped(), PPO_ACTION).events[-1]["chosen"])
    # 5th step: timeout ends the first recovery, the collision starts the second one
    out = arbiter.step(stopped(collision=True), PPO_ACTION)
    assert [e["event"] for e in out.events] == ["end", "start", "action"]
    chosen.append(out.events[-1]["chosen"])
    chosen.append(arbiter.step(stopped(), PPO_ACTION).events[-1]["chosen"])
    expected = [pool[k % len(pool)].tolist() for k in range(6)]
    assert chosen == expected


def test_heuristic_cycling_is_deterministic_per_episode() -> None:
    def run(arbiter: RecoveryArbiter) -> list[list[float]]:
        actions = [start_recovery(arbiter).action.tolist()]
        actions += [arbiter.step(stopped(), PPO_ACTION).action.tolist() for _ in range(10)]
        return actions

    arbiter = RecoveryArbiter()
    first = run(arbiter)
    arbiter.reset()
    assert run(arbiter) == first
    assert run(RecoveryArbiter()) == first


def test_risk_ranked_picks_argmin_of_scored_subset_and_cycles_subsets() -> None:
    pool = candidate_pool(0.0)
    risks = dict(zip(map(tuple, pool), [0.5, 0.2, 0.4, 0.9, 0.1, 0.05], strict=True))
    model = TableRisk(risks)
    arbiter = RecoveryArbiter(selector=CausalRiskRanked(3), risk_model=model)
    first = start_recovery(arbiter).events[-1]
    assert first["candidates"] == [0, 1, 2]
    assert first["risks"] == [0.5, 0.2, 0.4]
    assert first["chosen"] == pool[1].tolist()
    second = arbiter.step(stopped(), PPO_ACTION).events[-1]
    assert second["candidates"] == [3, 4, 5]
    assert second["chosen"] == pool[5].tolist()
    third = arbiter.step(stopped(), PPO_ACTION).events[-1]
    assert third["candidates"] == [0, 1, 2]
    # never more than 3 candidates per collision query (plus one failure query per step)
    assert all(len(c) <= 3 for c in model.calls)


def test_risk_ranked_wraps_when_pool_is_not_a_multiple_of_three() -> None:
    slow_pool = candidate_pool(3.0)
    model = TableRisk(dict.fromkeys(map(tuple, slow_pool), 0.5))
    arbiter = RecoveryArbiter(selector=CausalRiskRanked(3), risk_model=model)
    start_recovery(arbiter, speed_kmh=3.0)
    second = arbiter.step(VehicleState(speed_kmh=3.0), PPO_ACTION).events[-1]
    assert second["candidates"] == [3, 0, 1]


def test_risk_ranked_skips_invalid_candidates() -> None:
    pool = candidate_pool(0.0)
    # candidate 1 would be the argmin but is invalid (missing from the table)
    model = TableRisk({tuple(pool[0]): 0.6, tuple(pool[2]): 0.3})
    arbiter = RecoveryArbiter(selector=CausalRiskRanked(3), risk_model=model)
    event = start_recovery(arbiter).events[-1]
    assert event["risks"] == [0.6, None, 0.3]
    assert event["chosen"] == pool[2].tolist() and not event["fallback"]
    json.dumps(event)  # None, not NaN: valid JSON for the telemetry writer


def test_risk_ranked_all_invalid_falls_back_to_first_candidate() -> None:
    pool = candidate_pool(0.0)
    model = TableRisk({tuple(pool[0]): 0.1})  # only candidate 0 is known
    arbiter = RecoveryArbiter(selector=CausalRiskRanked(3), risk_model=model)
    start_recovery(arbiter)
    event = arbiter.step(stopped(), PPO_ACTION).events[-1]  # scores 3, 4, 5: all invalid
    assert event["candidates"] == [3, 4, 5] and event["risks"] == [None, None, None]
    assert event["fallback"] and event["chosen"] == pool[0].tolist()
    assert arbiter.stats.fallbacks == 1


def test_risk_ranked_survives_a_raising_model_and_nan_answers() -> None:
    arbiter = RecoveryArbiter(selector=CausalRiskRanked(3), risk_model=BrokenRisk())
    out = start_recovery(arbiter)
    assert out.events[-1]["fallback"] and out.failure_risk is None
    np.testing.assert_allclose(out.action, candidate_pool(0.0)[0])

    class NanRisk(TableRisk):
        def risk(self, state, candidates):
            result = super().risk(state, candidates)
            result.collision = np.full(len(candidates), np.nan)
            result.failure = np.full(len(candidates), np.nan)
            return result

    pool = candidate_pool(0.0)
    arbiter = RecoveryArbiter(
        selector=CausalRiskRanked(3), risk_model=NanRisk(dict.fromkeys(map(tuple, pool), 0.0))
    )
    out = start_recovery(arbiter)
    assert out.events[-1]["fallback"] and out.failure_risk is None


def test_risk_ranked_needs_a_risk_model() -> None:
    with pytest.raises(ValueError, match="risk_model"):
        RecoveryArbiter(selector=CausalRiskRanked())


def test_fake_models_satisfy_the_protocol() -> None:
    assert isinstance(TableRisk({}), RiskModelLike)


def test_make_selector_by_name() -> None:
    assert isinstance(make_selector("heuristic_cycling"), HeuristicCycling)
    assert (
        make_selector(
            "causal_risk_ranked", RecoveryConfig(candidates_per_query=2)
        ).candidates_per_query
        == 2
    )
    with pytest.raises(ValueError, match="unknown selector"):
        make_selector("random")


# ---------------------------------------------------------------------------------- execution
def test_forward_actions_blend_80_20_with_ppo() -> None:
    pool = candidate_pool(0.0)
    config = RecoveryConfig()
    arbiter = RecoveryArbiter(config)
    start_recovery(arbiter)  # k=0 reverse
    for _ in range(2):
        arbiter.step(stopped(), PPO_ACTION)  # k=1, 2 reverse
    ppo = np.array([-0.5, 0.25])
    out = arbiter.step(stopped(), ppo)  # k=3: (0, 0.4) forward
    np.testing.assert_allclose(out.action, 0.8 * pool[3] + 0.2 * ppo)
    assert out.events[-1]["chosen"] == pool[3].tolist()
    assert out.events[-1]["executed"] == pytest.approx(out.action.tolist())


def test_forward_blend_clips_out_of_box_ppo_samples() -> None:
    arbiter = RecoveryArbiter(RecoveryConfig(very_slow_pool=((0.0, 0.4),)))
    out = start_recovery(arbiter, speed_kmh=0.0)
    ppo_sample = np.array([3.0, -2.5])  # Gaussian samples can leave [-1, 1]
    out = arbiter.step(stopped(), ppo_sample)
    np.testing.assert_allclose(out.action, 0.8 * np.array([0.0, 0.4]) + 0.2 * np.array([1.0, -1.0]))


def test_reverse_actions_pass_through_unblended() -> None:
    arbiter = RecoveryArbiter()
    for k in range(3):  # the first three very-slow candidates are reverse
        out = start_recovery(arbiter) if k == 0 else arbiter.step(stopped(), PPO_ACTION)
        np.testing.assert_array_equal(out.action, candidate_pool(0.0)[k])


def test_failure_risk_of_executed_action_is_reported() -> None:
    model = TableRisk({}, failure=0.25)
    arbiter = RecoveryArbiter(risk_model=model)  # heuristic cycling + causal reward (cond. C)
    out = start_recovery(arbiter)
    np.testing.assert_array_equal(model.calls[-1], out.action.reshape(1, 2))
    # TableRisk marks unknown candidates invalid: no failure value
    assert out.failure_risk is None
    model = TableRisk({(0.0, -0.3): 0.9}, failure=0.25)
    out = start_recovery(RecoveryArbiter(risk_model=model))
    assert out.failure_risk == pytest.approx(0.25)


# -------------------------------------------------------------------------------- termination
def test_success_above_5kmh_returns_control_to_ppo() -> None:
    arbiter = RecoveryArbiter()
    start_recovery(arbiter)
    arbiter.step(VehicleState(speed_kmh=5.0), PPO_ACTION)  # not *above* 5
    out = arbiter.step(VehicleState(speed_kmh=5.1), PPO_ACTION)
    assert not out.recovering
    np.testing.assert_array_equal(out.action, PPO_ACTION)
    (end,) = out.events
    assert end["event"] == "end" and end["outcome"] == "success" and end["duration_steps"] == 2
    assert end["trigger"] == Trigger.COLLISION
    assert arbiter.stats.successes == 1 and arbiter.stats.durations == [2]


def test_timeout_after_30_recovery_actions() -> None:
    arbiter = RecoveryArbiter()
    outs = [start_recovery(arbiter)]
    outs += [arbiter.step(stopped(), PPO_ACTION) for _ in range(30)]
    assert all(o.recovering for o in outs[:30]) and not outs[30].recovering
    (end,) = outs[30].events
    assert end["outcome"] == "timeout" and end["duration_steps"] == 30
    assert arbiter.stats.timeouts == 1 and arbiter.stats.recovery_actions == 30


def test_ppo_may_retrigger_after_a_recovery() -> None:
    arbiter = RecoveryArbiter()
    start_recovery(arbiter)
    arbiter.step(VehicleState(speed_kmh=8.0), PPO_ACTION)
    out = arbiter.step(VehicleState(speed_kmh=8.0, off_road=True), PPO_ACTION)
    assert out.recovering and out.trigger == Trigger.OFF_ROAD
    assert arbiter.stats.recoveries == 2


def test_stall_retriggers_only_after_another_full_stall_window() -> None:
    arbiter = RecoveryArbiter(RecoveryConfig(timeout_steps=5))
    for _ in range(51):
        out = arbiter.step(stopped(), PPO_ACTION)
    assert out.recovering
    steps_until_retrigger = 0
    while True:
        steps_until_retrigger += 1
        out = arbiter.step(stopped(), PPO_ACTION)
        if out.events and out.events[0]["event"] == "start":
            break
    assert steps_until_retrigger == 51  # counter cleared at the start, counts during recovery


def test_success_cap_of_five_per_episode() -> None:
    arbiter = RecoveryArbiter()
    for _ in range(CONFIG.max_successful_recoveries):
        start_recovery(arbiter)
        assert not arbiter.step(VehicleState(speed_kmh=9.0), PPO_ACTION).recovering
    assert arbiter.stats.successes == 5 and not arbiter.can_start_recovery
    out = arbiter.step(stopped(collision=True), PPO_ACTION)
    assert not out.recovering and out.events == ()
    arbiter.reset()
    assert start_recovery(arbiter).recovering


def test_total_recovery_cap_per_episode() -> None:
    config = RecoveryConfig(timeout_steps=1, max_recoveries=3)
    arbiter = RecoveryArbiter(config)
    starts = 0
    for _ in range(50):
        out = arbiter.step(stopped(collision=True), PPO_ACTION)
        starts += sum(e["event"] == "start" for e in out.events)
    assert starts == 3 and arbiter.stats.recoveries == 3 and arbiter.stats.timeouts == 3
    assert RecoveryConfig().max_recoveries == 10


def test_reset_reports_an_interrupted_recovery_and_clears_counters() -> None:
    arbiter = RecoveryArbiter()
    start_recovery(arbiter)
    arbiter.step(stopped(), PPO_ACTION)
    end = arbiter.reset(episode=7)
    assert end is not None and end["outcome"] is None and end["duration_steps"] == 2
    assert not arbiter.recovering and arbiter.stats.recoveries == 0 and arbiter.stall_counter == 0
    assert arbiter.episode == 7 and arbiter.reset() is None and arbiter.episode == 8


def test_events_follow_the_telemetry_contract() -> None:
    arbiter = RecoveryArbiter()
    events = list(start_recovery(arbiter).events)
    events += arbiter.step(VehicleState(speed_kmh=6.0), PPO_ACTION).events
    required = {
        "episode",
        "step",
        "event",
        "trigger",
        "pool",
        "candidates",
        "risks",
        "chosen",
        "outcome",
        "duration_steps",
    }
    assert [e["event"] for e in events] == ["start", "action", "end"]
    for event in events:
        assert required <= event.keys()
        json.loads(json.dumps(event, allow_nan=False))
    assert events[0]["step"] == events[1]["step"] == 0 and events[2]["step"] == 1


def test_stats_summary() -> None:
    arbiter = RecoveryArbiter()
    start_recovery(arbiter)
    arbiter.step(VehicleState(speed_kmh=6.0), PPO_ACTION)
    summary = arbiter.stats.as_dict()
    assert summary["recoveries"] == 1 and summary["success_rate"] == 1.0
    assert summary["trigger_collision"] == 1 and summary["mean_duration"] == 1.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"forward_blend": 1.5},
        {"timeout_steps": 0},
        {"stall_reset_speed_kmh": 0.1},
        {"moving_pool": ()},
        {"slow_pool": ((0.0, 2.0),)},
    ],
)
def test_config_rejects_nonsense(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        RecoveryConfig(**kwargs)  # type: ignore[arg-type]


def test_arbiter_and_reward_import_without_torch_or_mujoco() -> None:
    """Usable outside training: neither module may pull in the simulator or torch."""
    code = (
        "import sys, crrl_mj.train.recovery, crrl_mj.train.reward; "
        "bad = sorted({'torch', 'mujoco', 'dm_control'} & set(sys.modules)); "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
