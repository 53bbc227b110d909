"""Behaviour of the recovery arbiter: triggers, pools, selection, execution, termination.

Selection mechanics are tested with ``recovery_hold=1`` (the paper's per-step cycling) so each
step shows one selection; the default rules (events, hold, clearing, respawn, caps) have their
own tests below, and ``RecoveryConfig.paper_literal()`` keeps the paper's rules testable.
"""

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
    StretchTracker,
    Trigger,
    VehicleState,
    candidate_pool,
    make_selector,
)
from crrl_mj.train.recovery_scenes import wall_scene_env, wall_trial

CONFIG = RecoveryConfig()
PER_STEP = RecoveryConfig(recovery_hold=1)
PAPER = RecoveryConfig.paper_literal()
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
    config = RecoveryConfig.paper_literal(timeout_steps=4)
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
    arbiter = RecoveryArbiter(PER_STEP, selector=CausalRiskRanked(3), risk_model=model)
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


def test_risk_ranked_scores_the_whole_pool_by_default_and_logs_every_risk() -> None:
    pool = candidate_pool(0.0)
    # the lowest risk is a forward candidate: a three-wide window starting at the reverse
    # candidates would pick a reverse one first
    risks = dict(zip(map(tuple, pool), [0.5, 0.2, 0.4, 0.9, 0.1, 0.05], strict=True))
    model = TableRisk(risks)
    arbiter = RecoveryArbiter(PER_STEP, selector=make_selector("causal_risk_ranked"), risk_model=model)
    for _ in range(3):
        event = (start_recovery(arbiter) if not arbiter.recovering else arbiter.step(stopped(), PPO_ACTION)).events[-1]
        assert event["candidates"] == [0, 1, 2, 3, 4, 5]
        assert event["risks"] == [0.5, 0.2, 0.4, 0.9, 0.1, 0.05]
        assert event["chosen"] == pool[5].tolist()
    json.dumps(event)


def test_whole_pool_choice_is_held_and_scored_once_per_hold() -> None:
    pool = candidate_pool(0.0)
    model = TableRisk(dict(zip(map(tuple, pool), [0.5, 0.2, 0.4, 0.9, 0.1, 0.05], strict=True)))
    config = RecoveryConfig(recovery_hold=4)
    arbiter = RecoveryArbiter(config, selector=make_selector("causal_risk_ranked", config), risk_model=model)
    events = [start_recovery(arbiter).events[-1]] + [arbiter.step(stopped(), PPO_ACTION).events[-1] for _ in range(4)]
    assert [e["held"] for e in events] == [False, True, True, True, False]
    assert all(e["chosen"] == pool[5].tolist() for e in events)
    assert [len(c) for c in model.calls if len(c) > 1] == [6, 6]  # one whole-pool query per hold


def test_risk_ranked_refuses_a_model_without_action_nodes() -> None:
    class StateOnly(TableRisk):
        action_parents = ()
        label = "risk model state.npz"

    model = StateOnly({})
    with pytest.raises(ValueError, match="state.npz has none") as err:
        RecoveryArbiter(selector=make_selector("causal_risk_ranked"), risk_model=model)
    assert "\n" not in str(err.value)
    RecoveryArbiter(selector=HeuristicCycling(), risk_model=model)  # the heuristic needs no ranking


def test_risk_ranked_wraps_when_pool_is_not_a_multiple_of_three() -> None:
    slow_pool = candidate_pool(3.0)
    model = TableRisk(dict.fromkeys(map(tuple, slow_pool), 0.5))
    arbiter = RecoveryArbiter(PER_STEP, selector=CausalRiskRanked(3), risk_model=model)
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
    arbiter = RecoveryArbiter(PER_STEP, selector=CausalRiskRanked(3), risk_model=model)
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
    assert make_selector("causal_risk_ranked").candidates_per_query is None  # whole pool
    assert (
        make_selector(
            "causal_risk_ranked", RecoveryConfig(risk_scoring="window", candidates_per_query=2)
        ).candidates_per_query
        == 2
    )
    assert make_selector("causal_risk_ranked", PAPER).candidates_per_query == 3
    with pytest.raises(ValueError, match="risk_scoring must be one of whole_pool, window, got 'all'"):
        RecoveryConfig(risk_scoring="all")
    with pytest.raises(ValueError, match="unknown selector"):
        make_selector("random")


# ---------------------------------------------------------------------------------- execution
def test_forward_actions_blend_80_20_with_ppo() -> None:
    pool = candidate_pool(0.0)
    arbiter = RecoveryArbiter(PER_STEP)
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
    arbiter = RecoveryArbiter(PER_STEP)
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
def test_paper_literal_success_above_5kmh_returns_control_to_ppo() -> None:
    arbiter = RecoveryArbiter(PAPER)
    start_recovery(arbiter)
    arbiter.step(VehicleState(speed_kmh=5.0), PPO_ACTION)  # not *above* 5
    out = arbiter.step(VehicleState(speed_kmh=5.1), PPO_ACTION)
    assert not out.recovering
    np.testing.assert_array_equal(out.action, PPO_ACTION)
    (end,) = out.events
    assert end["event"] == "end" and end["outcome"] == "success" and end["duration_steps"] == 2
    assert end["trigger"] == Trigger.COLLISION
    assert arbiter.stats.successes == 1 and arbiter.stats.durations == [2]


def test_paper_literal_timeout_after_30_recovery_actions() -> None:
    arbiter = RecoveryArbiter(PAPER)
    outs = [start_recovery(arbiter)]
    outs += [arbiter.step(stopped(), PPO_ACTION) for _ in range(30)]
    assert all(o.recovering for o in outs[:30]) and not outs[30].recovering
    (end,) = outs[30].events
    assert end["outcome"] == "timeout" and end["duration_steps"] == 30
    assert arbiter.stats.timeouts == 1 and arbiter.stats.recovery_actions == 30


def test_ppo_may_retrigger_after_a_recovery() -> None:
    arbiter = RecoveryArbiter(PAPER)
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


def test_paper_literal_success_cap_of_five_per_episode() -> None:
    arbiter = RecoveryArbiter(PAPER)
    for _ in range(CONFIG.max_successful_recoveries):
        start_recovery(arbiter)
        assert not arbiter.step(VehicleState(speed_kmh=9.0), PPO_ACTION).recovering
    assert arbiter.stats.successes == 5 and not arbiter.can_start_recovery
    out = arbiter.step(stopped(collision=True), PPO_ACTION)
    assert not out.recovering and out.events == ()
    arbiter.reset()
    assert start_recovery(arbiter).recovering


def test_total_recovery_cap_per_episode() -> None:
    config = RecoveryConfig.paper_literal(timeout_steps=1, max_recoveries=3)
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
    arbiter = RecoveryArbiter(PAPER)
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
    arbiter = RecoveryArbiter(PAPER)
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


# ------------------------------------------------------------------- default rules (events)
def test_stretch_tracker_bridges_short_gaps_and_counts_one_onset_per_stretch() -> None:
    tracker = StretchTracker(gap_steps=3)
    flags = [1, 1, 0, 0, 1, 1, 0, 0, 0, 1, 0]
    onsets = [tracker.update(bool(f)) for f in flags]
    # the 2-step gap is bridged (one stretch of 6 steps), the 3-step gap ends it
    assert onsets == [True, False, False, False, False, False, False, False, False, True, False]
    assert tracker.index == 2 and tracker.longest == 6 and tracker.active
    tracker.end()
    assert not tracker.active and tracker.index == 2 and tracker.longest == 6
    with pytest.raises(ValueError):
        StretchTracker(0)


def test_one_contact_stretch_is_one_trigger_and_a_failed_recovery_asks_for_respawn() -> None:
    arbiter = RecoveryArbiter()
    starts, outs = 0, []
    for _ in range(CONFIG.timeout_steps + 1):  # pinned: contact and 0 km/h every step
        out = arbiter.step(stopped(collision=True), PPO_ACTION)
        starts += sum(e["event"] == "start" for e in out.events)
        outs.append(out)
    assert starts == 1 and arbiter.stats.recoveries == 1
    assert all(o.recovering for o in outs[:-1]) and not outs[-1].recovering
    (end,) = outs[-1].events
    assert end["outcome"] == "timeout" and end["respawn"] is True and outs[-1].respawn
    assert end["duration_steps"] == CONFIG.timeout_steps
    # without the respawn the same stretch never triggers again (stall still may, later)
    more = [arbiter.step(stopped(collision=True), PPO_ACTION) for _ in range(CONFIG.stall_steps)]
    assert not any(e["event"] == "start" and e["trigger"] == Trigger.COLLISION
                   for o in more for e in o.events)


def test_paper_literal_contact_retriggers_every_step_after_one_step_successes() -> None:
    arbiter = RecoveryArbiter(PAPER)
    durations = []
    for _ in range(12):  # grinding along at 8 km/h in contact: the 1-step "successes"
        for e in arbiter.step(VehicleState(speed_kmh=8.0, collision=True), PPO_ACTION).events:
            if e["event"] == "end":
                durations.append(e["duration_steps"])
    assert durations == [1] * 5 and not arbiter.can_start_recovery


def test_collision_success_needs_the_contact_stretch_over_and_speed() -> None:
    arbiter = RecoveryArbiter()
    start_recovery(arbiter, speed_kmh=0.0)
    for _ in range(10):  # fast but still in contact: not a success
        assert arbiter.step(VehicleState(speed_kmh=8.0, collision=True), PPO_ACTION).recovering
    outcomes = []
    for _ in range(CONFIG.contact_gap_steps):
        out = arbiter.step(VehicleState(speed_kmh=8.0), PPO_ACTION)
        outcomes.append(out.recovering)
    # the stretch ends on the gap's last contact-free step: success there, not before
    assert outcomes == [True] * (CONFIG.contact_gap_steps - 1) + [False]
    assert arbiter.stats.successes == 1
    assert arbiter.stats.durations == [11 + CONFIG.contact_gap_steps - 1]
    # free of contact but slow is not a success either
    arbiter = RecoveryArbiter()
    start_recovery(arbiter)
    for _ in range(20):
        assert arbiter.step(VehicleState(speed_kmh=3.0), PPO_ACTION).recovering


def test_off_road_success_needs_the_lane_back_within_2m() -> None:
    arbiter = RecoveryArbiter()
    assert arbiter.step(VehicleState(speed_kmh=10.0, off_road=True), PPO_ACTION).trigger == "off_road"
    for _ in range(20):  # still more than 2 m from the lane, however fast
        assert arbiter.step(VehicleState(speed_kmh=10.0, off_road=True), PPO_ACTION).recovering
    outs = [arbiter.step(VehicleState(speed_kmh=10.0), PPO_ACTION) for _ in range(CONFIG.contact_gap_steps)]
    assert not outs[-1].recovering and outs[-1].events[0]["outcome"] == "success"


def test_stall_recovery_succeeds_when_moving() -> None:
    arbiter = RecoveryArbiter()
    for _ in range(CONFIG.stall_steps + 1):
        out = arbiter.step(stopped(), PPO_ACTION)
    assert out.trigger == Trigger.STALLED
    assert arbiter.step(VehicleState(speed_kmh=4.0), PPO_ACTION).recovering
    out = arbiter.step(VehicleState(speed_kmh=5.5), PPO_ACTION)
    assert not out.recovering and out.events[0]["outcome"] == "success" and not out.respawn


def test_default_hold_executes_each_candidate_for_recovery_hold_steps() -> None:
    pool = candidate_pool(0.0)
    arbiter = RecoveryArbiter(RecoveryConfig(timeout_steps=200))
    chosen = [start_recovery(arbiter).events[-1]["chosen"]]
    chosen += [arbiter.step(stopped(), PPO_ACTION).events[-1]["chosen"] for _ in range(99)]
    hold = CONFIG.recovery_hold
    expected = [pool[k // hold].tolist() for k in range(100)]
    assert chosen == expected
    # risk-ranked holds too: the collision risk is asked once per hold
    model = TableRisk(dict.fromkeys(map(tuple, pool), 0.5))
    arbiter = RecoveryArbiter(RecoveryConfig(timeout_steps=200, query_failure_risk=False),
                              CausalRiskRanked(3), model)
    events = [start_recovery(arbiter).events[-1]]
    events += [arbiter.step(stopped(), PPO_ACTION).events[-1] for _ in range(2 * hold - 1)]
    assert len(model.calls) == 2
    assert {tuple(e["chosen"]) for e in events[:hold]} == {tuple(pool[0])}
    assert [e["held"] for e in events[:2]] == [False, True]


def test_caps_never_switch_stall_detection_off() -> None:
    arbiter = RecoveryArbiter(RecoveryConfig(max_recoveries=2))
    for _ in range(2):  # two collision recoveries, each ended by success
        arbiter.step(stopped(collision=True), PPO_ACTION)
        for _ in range(CONFIG.contact_gap_steps):
            arbiter.step(VehicleState(speed_kmh=9.0), PPO_ACTION)
    assert arbiter.stats.recoveries == 2 and arbiter.stats.successes == 2
    assert not arbiter.can_start_recovery
    assert not arbiter.step(stopped(collision=True), PPO_ACTION).recovering  # capped
    outs = [arbiter.step(stopped(), PPO_ACTION) for _ in range(CONFIG.stall_steps + 1)]
    assert outs[-1].recovering and outs[-1].trigger == Trigger.STALLED
    # paper-literal: a spent cap silences the stall trigger for the rest of the episode
    arbiter = RecoveryArbiter(RecoveryConfig.paper_literal(max_recoveries=0))
    assert not any(arbiter.step(stopped(), PPO_ACTION).recovering for _ in range(300))


def test_respawn_ends_a_running_recovery_and_forgets_the_stretch() -> None:
    arbiter = RecoveryArbiter()
    start_recovery(arbiter)
    end = arbiter.on_respawn()
    assert end is not None and end["event"] == "end" and end["outcome"] is None
    assert end["reason"] == "respawn" and not arbiter.recovering
    assert arbiter.stats.interrupted == 1 and not arbiter.contact.active
    # a contact after the respawn is a new collision: it triggers again
    assert arbiter.step(stopped(collision=True), PPO_ACTION).trigger == Trigger.COLLISION
    assert arbiter.on_respawn() is not None and arbiter.on_respawn() is None


def test_paper_literal_config_is_the_papers_rules() -> None:
    paper = RecoveryConfig.paper_literal()
    assert (paper.recovery_hold, paper.timeout_steps, paper.trigger_mode) == (1, 30, "per_step")
    assert not paper.success_requires_clear and paper.caps_apply_to_stall
    assert paper.respawn_contact_steps == 0 and not paper.respawn_after_failed_recovery
    with pytest.raises(ValueError, match="trigger_mode"):
        RecoveryConfig(trigger_mode="sometimes")
    with pytest.raises(ValueError, match="recovery_hold"):
        RecoveryConfig(recovery_hold=0)


# ------------------------------------------------------- the wall scene (real physics, seeded)
@pytest.fixture(scope="module")
def wall_env():
    env = wall_scene_env()
    yield env
    env.close()


@pytest.mark.parametrize("selector", ["heuristic_cycling", "causal_risk_ranked"])
def test_default_hold_backs_a_stalled_car_off_a_wall(wall_env, selector: str) -> None:
    config = RecoveryConfig(trigger_on_off_road=False)  # the scene is beside the road
    results = [wall_trial(wall_env, seed, selector, config) for seed in range(10)]
    good = [b >= 1.0 and o == "success" for b, o, _ in results]
    assert sum(good) >= 8, results


def test_paper_per_step_cycling_does_not_back_off_the_wall(wall_env) -> None:
    """The control: the paper's per-step cycling averages reverse and forward away."""
    config = RecoveryConfig.paper_literal(trigger_on_off_road=False)
    results = [wall_trial(wall_env, seed, "heuristic_cycling", config) for seed in range(3)]
    assert all(b < 0.5 for b, _, _ in results), results


# ------------------------------------------------------------ respawn and counting in the env
def pinned_env(tmp_path, recovery: str, config: RecoveryConfig | None = None):
    """V2 nose-first against a building, V1 parked; causal reward, MCAP telemetry."""
    from crrl_mj.assets import vehicle as car
    from crrl_mj.train.gym_env import DrivingGymEnv

    env = DrivingGymEnv("straight", seed=0, recovery=("none", recovery), reward="causal",
                        recovery_config=config, num_npcs=0, num_pedestrians=0, camera=False,
                        terminate_on=(), max_steps=1000, telemetry=tmp_path / "pinned.mcap")
    env.reset(seed=0)
    task, physics = env._base.task, env._base.physics
    wall = next(g for g in task.world.geoms if g.name == "north_building9")
    task._spawn[1] = (wall.pos[0], wall.pos[1] - wall.size[1] - car.LENGTH_M / 2 - 0.2, np.pi / 2)
    task._place_ego(physics, 1)
    physics.forward()
    return env


def run_pinned(env, steps: int = 200) -> tuple[dict[str, float], list[dict]]:
    infos = []
    for _ in range(steps):
        _, _, _, _, info = env.step(np.array([[0.0, 0.0], [0.0, 0.7]]))
        infos.append(info)
    summary = env.episode_summary()
    env.close()
    return summary, infos


def test_an_ego_pinned_without_recovery_is_respawned_after_40_contact_steps(tmp_path) -> None:
    from crrl_mj.telemetry import episode_table, recovery_events

    env = pinned_env(tmp_path, "none")
    summary, infos = run_pinned(env)
    table = episode_table(tmp_path / "pinned.mcap", vehicle="v2")
    steps = table[table["step"] >= 1]
    contact = steps["collision"].astype(bool).to_numpy()
    runs, run = [], 0
    for c in contact:
        run = run + 1 if c else 0
        runs.append(run)
    assert max(runs) <= CONFIG.respawn_contact_steps
    respawned = steps["respawned"].astype(bool).to_numpy()
    assert respawned.sum() == summary["respawns_v2"] >= 3
    assert summary["respawns_contact_steps_v2"] == summary["respawns_v2"]
    # collisions are events: one onset per contact stretch, contact steps counted apart
    # (each respawn ended one; the last may still be running)
    assert summary["collisions_v2"] - summary["respawns_v2"] in (0, 1)
    assert summary["contact_steps_v2"] == contact.sum() > 3 * summary["collisions_v2"]
    assert summary["longest_contact_v2"] == CONFIG.respawn_contact_steps
    events = recovery_events(tmp_path / "pinned.mcap")
    respawns = events[events["event"] == "respawn"]
    assert len(respawns) == summary["respawns_v2"]
    assert set(respawns["reason"]) == {"contact_steps"} and set(respawns["vehicle"]) == {"v2"}
    # the causal reward charges -20 once per collision, not per contact step
    collision_terms = sum(1 for i in infos if i["rewards"][1] <= -19.0)
    assert collision_terms == summary["collisions_v2"]


def test_a_recovery_that_times_out_in_contact_respawns_the_ego(tmp_path) -> None:
    from crrl_mj.telemetry import recovery_events

    # forward-only pools: the arbiter cannot back off, so its recovery must fail
    config = RecoveryConfig(trigger_on_off_road=False, very_slow_pool=((0.0, 0.4),),
                            slow_pool=((0.0, 0.4),), timeout_steps=20, respawn_contact_steps=0)
    env = pinned_env(tmp_path, "heuristic", config)
    summary, _ = run_pinned(env, 120)
    events = recovery_events(tmp_path / "pinned.mcap")
    ends = events[events["event"] == "end"]
    ends = ends[ends["outcome"].notna()]  # not the one the episode's close may cut short
    assert (ends["outcome"] == "timeout").all() and ends["respawn"].astype(bool).all()
    respawns = events[events["event"] == "respawn"]
    assert len(respawns) == len(ends) == summary["respawns_failed_recovery_v2"] >= 2
    assert summary["recovery_timeouts_v2"] == len(ends)


def test_a_respawn_never_lands_on_another_car() -> None:
    from crrl_mj.envs.task import RESPAWN_CLEARANCE_M
    from crrl_mj.train.gym_env import DrivingGymEnv

    env = DrivingGymEnv("straight", seed=0, num_npcs=0, num_pedestrians=0, camera=False,
                        terminate_on=(), max_steps=100)
    env.reset(seed=0)
    task, physics = env._base.task, env._base.physics
    spawn = task._spawn[1]
    task._spawn[0] = spawn  # park V1 exactly on V2's spawn point
    task._place_ego(physics, 0)
    task._spawn[1] = (spawn[0] + 40.0 * np.cos(spawn[2]), spawn[1] + 40.0 * np.sin(spawn[2]), spawn[2])
    task._place_ego(physics, 1)
    task._spawn[1] = spawn
    physics.forward()
    task.request_respawn(1)
    env.step(np.zeros((2, 2)))
    assert task.respawned[1] and task.respawns[1] == 1
    gap = np.linalg.norm(physics.ego_positions()[1, :2] - physics.ego_positions()[0, :2])
    assert gap > RESPAWN_CLEARANCE_M
    env.close()


def test_a_blocked_respawn_waits_and_is_logged_when_it_happens(tmp_path, monkeypatch) -> None:
    from crrl_mj.telemetry import recovery_events

    env = pinned_env(tmp_path, "none")
    task = env._base.task
    real = task._clear_respawn_pose
    blocked = {"on": True}
    monkeypatch.setattr(task, "_clear_respawn_pose",
                        lambda physics, k: None if blocked["on"] else real(physics, k))
    infos = [env.step(np.array([[0.0, 0.0], [0.0, 0.7]]))[4] for _ in range(60)]
    assert task.respawn_requests[1] and task.respawns[1] == 0  # pinned past 40: still waiting
    assert env.episode_summary()["respawns_v2"] == 0
    blocked["on"] = False
    env.step(np.array([[0.0, 0.0], [0.0, 0.7]]))
    assert task.respawns[1] == 1 and env.episode_summary()["respawns_v2"] == 1
    env.close()
    respawns = recovery_events(tmp_path / "pinned.mcap").query("event == 'respawn'")
    assert len(respawns) == 1 and respawns["contact_steps"].iloc[0] > CONFIG.respawn_contact_steps
    assert infos  # the episode went on while blocked


def test_an_oracle_whose_simulation_fails_or_answers_short_falls_back_to_the_first_candidate():
    from crrl_mj.train.recovery import OracleSelector, VehicleState

    pool = np.array([[0.0, -0.3], [0.3, -0.3], [0.0, 0.4], [0.4, 0.35]])
    state = VehicleState(speed_kmh=0.2)

    def broken(candidates):
        raise RuntimeError("simulator gone")

    for callback in (lambda c: [0.5, 0.1], broken):  # 2 rates for 4 candidates; an exception
        selection = OracleSelector(callback).select(pool, state, None)
        assert selection.fallback and selection.index == 0 and selection.risks == (None,) * 4
    best = OracleSelector(lambda c: [0.5, 0.2, 0.1, 0.3]).select(pool, state, None)
    assert best.index == 2 and not best.fallback
