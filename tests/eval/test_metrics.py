"""Per-episode metrics from a hand-made MCAP log with known stalls, off-road steps, distance,
collisions and recoveries (logged through the real TelemetryWrapper)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from eval_fakes import ScriptedEnv, VehicleScript

from crrl_mj.eval.metrics import (
    METRIC_COLUMNS,
    _r_squared,
    _recovery_metrics,
    duration_histogram,
    episode_metrics,
    recovery_diagnostics,
)
from crrl_mj.telemetry import TelemetryFileError, TelemetryWrapper

T0 = 10  # steps of episode 0
T1 = 4  # steps of episode 1


def _episode0_v2() -> VehicleScript:
    speeds = [0.0, 0.2, 0.4, 3.0, 6.0, 6.0, 0.1, 0.0, 6.0, 6.0, 6.0]
    xy = [(3.0 * t, 4.0 * t) for t in range(6)]  # 5 m per step
    xy += [(200.0 + 3.0 * (t - 6), 4.0 * (t - 6)) for t in range(6, T0 + 1)]  # respawn at row 6
    return VehicleScript(
        speed_kmh=speeds,
        xy=xy,
        off_road=[t in (3, 4, 5) for t in range(T0 + 1)],
        collision=[t in (2, 3, 7) for t in range(T0 + 1)],
        reward=[0.5 * t for t in range(1, T0 + 1)],
        respawned=[t == 6 for t in range(T0 + 1)],
    )


def _constant(steps: int, speed: float, dx: float, reward: float) -> VehicleScript:
    return VehicleScript(
        speed_kmh=[speed] * (steps + 1),
        xy=[(dx * t, 1.0) for t in range(steps + 1)],
        off_road=[False] * (steps + 1),
        collision=[False] * (steps + 1),
        reward=[reward] * steps,
    )


RECOVERY_SCHEDULE = {
    # step about to be taken -> events logged before it (as the arbiter does)
    2: [{"event": "start", "trigger": "stalled"}, {"event": "action"}],
    3: [{"event": "action", "executed": [0.0, -0.3]}],
    4: [{"event": "action", "executed": [0.1, 0.4]}],
    5: [{"event": "end", "outcome": "success", "duration_steps": 3}],
    6: [{"event": "respawn", "reason": "contact_steps"},
        {"event": "start", "trigger": "off_road"}, {"event": "action"}],
    7: [{"event": "action"}],
    8: [{"event": "action"}],
    9: [{"event": "action"}],
    10: [{"event": "end", "outcome": "timeout", "duration_steps": 4},
         {"event": "start", "trigger": "collision"}, {"event": "action"}],
}


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("metrics") / "handmade.mcap"
    scripts = [
        {"v1": _constant(T0, 8.0, 2.0, 1.0), "v2": _episode0_v2()},
        {"v1": _constant(T1, 8.0, 2.0, 1.0), "v2": _constant(T1, 10.0, 1.0, 1.5)},
    ]
    env = TelemetryWrapper(ScriptedEnv(scripts), path,
                           {"scenario": "straight", "seed": 0, "step_limit": T0}, log_images=False)
    action = np.zeros((2, 2))
    env.reset()
    for step in range(1, T0 + 1):
        for event in RECOVERY_SCHEDULE.get(step, []):
            env.log_recovery_event("v2", {"pool": [], "candidates": [], "risks": [], "chosen": None,
                                          "outcome": None, "duration_steps": None, **event})
        if any(e["event"] == "action" for e in RECOVERY_SCHEDULE.get(step, [])):
            env.annotate("v2", {"recovering": True})
        env.set_reward_terms("v2", {"velocity": 1.0, "collision": -20.0 if step == 2 else 0.0,
                                    "recovery": 0.5, "causal": 0.25})
        env.step(action)
    # the recovery still running is closed as interrupted at the next reset (no outcome)
    env.log_recovery_event("v2", {"event": "end", "outcome": None, "duration_steps": 1})
    env.reset()
    for _ in range(T1):
        env.step(action)
    env.close()
    return path


def _row(metrics, episode: int, vehicle: str):
    row = metrics[(metrics["episode"] == episode) & (metrics["vehicle"] == vehicle)]
    assert len(row) == 1
    return row.iloc[0]


def test_columns_and_rows(log: Path) -> None:
    metrics = episode_metrics(log)
    assert list(metrics.columns) == list(METRIC_COLUMNS)
    assert sorted(zip(metrics["episode"], metrics["vehicle"], strict=True)) == [
        (0, "v1"), (0, "v2"), (1, "v1"), (1, "v2")]


def test_driving_metrics_match_the_script(log: Path) -> None:
    r = _row(episode_metrics(log), 0, "v2")
    assert r["steps"] == T0
    assert r["stalled_pct"] == pytest.approx(40.0)  # 0.2, 0.4, 0.1, 0.0 km/h of 10 steps
    assert r["off_road_pct"] == pytest.approx(30.0)
    assert r["distance_m"] == pytest.approx(45.0)  # 5 + 4 segments of 5 m; the respawn jump is not driven
    assert r["reward"] == pytest.approx(27.5)
    assert r["mean_speed_kmh"] == pytest.approx(3.37)
    assert r["collisions"] == 2  # rows 2-3 are one contact, row 7 another
    assert r["collision_steps"] == 3


def test_recovery_metrics_match_the_events(log: Path) -> None:
    r = _row(episode_metrics(log), 0, "v2")
    assert r["recoveries"] == 3
    assert r["successful_recoveries"] == 1
    assert r["timeouts"] == 1
    assert r["interrupted"] == 1
    assert r["success_rate_pct"] == pytest.approx(100.0 / 3.0)
    assert r["recovery_actions"] == 8
    assert r["recovering_steps"] == 8
    assert r["mean_recovery_duration"] == pytest.approx(3.5)  # finished ones: 3 and 4
    assert not r["zero_recovery"]


def test_respawns_count_as_failed_recoveries(log: Path) -> None:
    r = _row(episode_metrics(log), 0, "v2")
    # the timeout at step 10 and the contact respawn at step 6 (no recovery running then);
    # the recovery the episode's end interrupted is neither success nor failure
    assert r["failed_recoveries"] == 2
    assert r["success_rate_incl_respawns_pct"] == pytest.approx(100.0 / 3.0)
    assert math.isnan(_row(episode_metrics(log), 1, "v2")["success_rate_incl_respawns_pct"])


def test_a_respawn_is_one_failure_not_two() -> None:
    def events(*rows):
        return pd.DataFrame([{"episode": 0, "vehicle": "v2", "step": i, "outcome": None, "reason": None,
                              "duration_steps": None, **row} for i, row in enumerate(rows)])

    # a respawn that ends a running recovery is that recovery's failure
    ended = _recovery_metrics(events({"event": "start"}, {"event": "respawn", "reason": "contact_steps"},
                                     {"event": "end", "reason": "respawn"}))
    # a respawn after a timed-out recovery is that timeout
    timed_out = _recovery_metrics(events({"event": "start"}, {"event": "end", "outcome": "timeout"},
                                         {"event": "respawn", "reason": "failed_recovery"}))
    # a contact respawn outside recovery is a failure of its own
    alone = _recovery_metrics(events({"event": "respawn", "reason": "contact_steps"}))
    # a contact respawn right after a timeout (same incident, the other rule) is that timeout
    same_incident = _recovery_metrics(events({"event": "start"}, {"event": "end", "outcome": "timeout"},
                                             {"event": "respawn", "reason": "contact_steps"}))
    assert [t["failed_recoveries"].item() for t in (ended, timed_out, alone, same_incident)] == [1, 1, 1, 1]


def test_a_car_without_a_recovery_module_has_no_recovery_success_rate(tmp_path: Path) -> None:
    import json

    path = tmp_path / "condition_a.mcap"
    v2 = _constant(4, 0.0, 0.0, -0.3)
    v2.respawned = [t == 2 for t in range(5)]
    env = TelemetryWrapper(ScriptedEnv([{"v1": _constant(4, 8.0, 2.0, 1.0), "v2": v2}]), path,
                           {"scenario": "straight", "seed": 0, "step_limit": 4,
                            "eval": json.dumps({"condition": "A", "recovery": ["none", "none"]})},
                           log_images=False)
    env.reset()
    for step in range(1, 5):
        if step == 2:
            env.log_recovery_event("v2", {"event": "respawn", "reason": "contact_steps", "pool": [],
                                          "candidates": [], "risks": [], "chosen": None, "outcome": None,
                                          "duration_steps": None})
        env.step(np.zeros((2, 2)))
    env.close()
    r = _row(episode_metrics(path), 0, "v2")
    assert r["respawns"] == 1 and r["failed_recoveries"] == 1  # the respawn is a failure ...
    assert math.isnan(r["success_rate_incl_respawns_pct"])  # ... of no recovery module


def test_driving_reward_leaves_out_the_recovery_terms(log: Path) -> None:
    r = _row(episode_metrics(log), 0, "v2")
    assert r["driving_reward"] == pytest.approx(T0 * 1.0 - 20.0)  # velocity + collision terms only
    assert math.isnan(_row(episode_metrics(log), 0, "v1")["driving_reward"])  # no terms logged


def test_zero_recovery_episode(log: Path) -> None:
    r = _row(episode_metrics(log), 1, "v2")
    assert r["steps"] == T1
    assert r["distance_m"] == pytest.approx(4.0)
    assert r["stalled_pct"] == 0.0 and r["off_road_pct"] == 0.0
    assert r["reward"] == pytest.approx(1.5 * T1)
    assert r["recoveries"] == 0 and r["zero_recovery"]
    assert math.isnan(r["success_rate_pct"]) and math.isnan(r["mean_recovery_duration"])


def test_v1_is_measured_separately(log: Path) -> None:
    r = _row(episode_metrics(log, vehicles=["v1"]), 0, "v1")
    assert r["distance_m"] == pytest.approx(2.0 * T0)
    assert r["mean_speed_kmh"] == pytest.approx(8.0)
    assert r["recoveries"] == 0 and r["collisions"] == 0


def test_unreadable_file_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(TelemetryFileError, match="no such file"):
        episode_metrics(tmp_path / "missing.mcap")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(TelemetryFileError, match="not an MCAP file"):
        episode_metrics(bad)


def test_contact_respawn_and_reverse_counts(log: Path) -> None:
    r = _row(episode_metrics(log), 0, "v2")
    assert r["longest_contact"] == 2  # rows 2-3
    assert r["respawns"] == 1  # row 6
    assert r["reverse_actions"] == 1  # one action executed with throttle < 0


def test_recovery_diagnostics_of_a_log(log: Path) -> None:
    d = recovery_diagnostics([log], recovery_vehicles=["v2"])
    assert d["recoveries"] == 3
    assert d["durations"] == {"collision": [], "off_road": [4], "stalled": [3]}
    assert d["histogram"]["stalled"]["3-5"] == 1 and d["histogram"]["off_road"]["3-5"] == 1
    assert d["one_step_share"] == 0.0 and d["median_duration"] == pytest.approx(3.5)
    assert d["success_share"] == pytest.approx(1 / 3) and d["timeout_share"] == pytest.approx(1 / 3)
    assert d["interrupted_share"] == pytest.approx(1 / 3)
    assert d["reverse_action_share"] == pytest.approx(1 / 8)
    assert d["recoveries_with_reverse_share"] == pytest.approx(1 / 3)
    assert d["respawns"] == {"contact_steps": 1}
    v2 = d["vehicles"]["v2"]
    assert (v2["episodes"], v2["longest_contact"], v2["collisions"], v2["contact_steps"]) == (2, 2, 2, 3)
    assert v2["respawned_rows"] == 1


def test_r_squared_and_histogram_bins() -> None:
    x = np.arange(10.0)
    assert _r_squared(x, -21.4 * x + 3.0) == pytest.approx(1.0)  # a pure contact counter
    assert _r_squared(x, np.array([1.0, -1.0] * 5)) < 0.2
    assert math.isnan(_r_squared(x[:2], x[:2]))
    hist = duration_histogram([1, 1, 2, 4, 30, 31, 200])
    assert hist["1"] == 2 and hist["2"] == 1 and hist["3-5"] == 1 and hist["21-30"] == 1
    assert hist["31-45"] == 1 and hist[">90"] == 1 and sum(hist.values()) == 7


def test_recovery_diagnostics_leave_out_unfinished_episodes(log: Path) -> None:
    d = recovery_diagnostics([log], recovery_vehicles=["v2"], min_steps=T0)
    assert d["vehicles"]["v2"]["episodes"] == 1  # the 4-step episode is not a finished one
    assert [e["episode"] for e in d["episodes"] if e["vehicle"] == "v2"] == [0]
    assert d["vehicles"]["v2"]["longest_contact"] == 2


def test_a_blown_up_episode_is_flagged_diverged_by_its_logged_speed():
    from crrl_mj.envs.task import MAX_PLAUSIBLE_SPEED_KMH as ENV_LIMIT
    from crrl_mj.eval.metrics import MAX_PLAUSIBLE_SPEED_KMH, _telemetry_metrics

    assert MAX_PLAUSIBLE_SPEED_KMH == ENV_LIMIT  # the metrics repeat the env's bound
    rows = []
    for episode, speeds, flags in ((0, [10.0, 12.0, 11.0], [False] * 3),
                                   (1, [10.0, 7013.0, 9.0], [False] * 3),
                                   (2, [10.0, 11.0, 9.0], [False, False, True]),
                                   (3, [10.0, float("nan"), 9.0], [False] * 3)):
        for step, (v, flag) in enumerate(zip([0.0, *speeds], [False, *flags], strict=True)):
            rows.append({"episode": episode, "vehicle": "v2", "step": step, "speed_kmh": v,
                         "physics_diverged": flag, "position_x": float(step), "position_y": 0.0})
    out = _telemetry_metrics(pd.DataFrame(rows)).set_index("episode")
    assert out["diverged"].tolist() == [False, True, True, True]
    assert out.loc[1, "max_speed_kmh"] == 7013.0
