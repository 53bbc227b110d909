import numpy as np
import pandas as pd
import pytest

from crrl_mj.causal import preprocess as pp


@pytest.mark.parametrize(
    ("bins", "values", "labels"),
    [
        (pp.SPEED_KMH_BINS, [0.0, 0.99, 1.0, 4.9, 5.0, 14.9, 15.0, 80.0],
         ["stopped", "stopped", "slow", "slow", "medium", "medium", "fast", "fast"]),
        (pp.STEER_BINS, [-1.0, -0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.4],
         ["hard_left", "hard_left", "left", "left", "straight", "right", "hard_right", "hard_right"]),
        (pp.THROTTLE_BINS, [0.0, 0.04, 0.3, 0.5, 1.0], ["no_throttle", "no_throttle", "medium", "high", "high"]),
        (pp.DISTANCE_M_BINS, [0.0, 4.9, 5.0, 12.0, 25.0, 41.0],
         ["critical", "critical", "close", "near", "moderate", "far"]),
        (pp.TTC_S_BINS, [0.5, 2.0, 4.0, 100.0, np.inf], ["imminent", "urgent", "warning", "safe", "no_risk"]),
        (pp.ACCEL_MPS2_BINS, [-5.0, -1.0, 0.0, 1.0, 5.0],
         ["hard_brake", "decel", "constant", "accel", "hard_accel"]),
        (pp.REWARD_BINS, [-10.0, 0.0, 0.3, 0.9], ["negative", "zero", "positive", "high"]),
        (pp.HEADING_DIFF_BINS, [0.1, 1.57, 3.0], ["aligned", "crossing", "opposite"]),
        (pp.RELATIVE_VELOCITY_BINS, [-2.0, 0.0, 2.0, 8.0], ["separating", "steady", "closing", "closing_fast"]),
    ],
)  # fmt: skip
def test_bins_on_hand_made_values(bins, values, labels):
    assert list(bins.discretise(np.array(values))) == labels
    assert [bins.labels[bins.code(v)] for v in values] == labels


def test_nan_is_missing_not_a_bin():
    assert pp.SPEED_KMH_BINS.discretise(np.array([np.nan]))[0] is None
    assert pp.SPEED_KMH_BINS.code(float("nan")) == -1


def test_every_cat_node_has_declared_states():
    states = pp.node_states()
    assert len(states) == 62
    assert states["v2_contact_now"] == [0, 1, 2]  # none / touching / a moving vehicle
    assert states["v1_path_closing_cat"] == ["receding", "steady", "closing", "closing_fast"]
    assert states["v2_direction"] == ["forward", "reverse"]
    assert states["v2_path_class"] == ["none", "vehicle", "pedestrian", "static", "wall"]
    assert states["v1_front_dist_cat"] == ["contact", "close", "near", "far", "clear"]
    assert states["v1_speed_cat"] == ["stopped", "slow", "medium", "fast"]
    assert states["ttc_cat"] == ["imminent", "urgent", "warning", "safe", "no_risk"]
    assert states["v2_collision"] == [0, 1]


def _long(rows):
    base = {"speed_kmh": 10.0, "position_x": 0.0, "position_y": 0.0, "yaw": 0.0, "steer": 0.0,
            "throttle": 0.3, "collision": False, "off_road": False}  # fmt: skip
    return pd.DataFrame([{**base, **r} for r in rows])


def test_outer_join_keeps_steps_seen_by_one_car():
    df = _long(
        [{"episode": 0, "step": s, "vehicle": "v1", "position_x": float(s)} for s in range(4)]
        + [{"episode": 0, "step": s, "vehicle": "v2", "position_x": 30.0} for s in (0, 1, 3, 4)]
    )
    t = pp.table_from_telemetry(df)
    assert list(t["step"]) == [0, 1, 2, 3, 4]
    assert pd.isna(t.loc[2, "v2_speed_cat"]) and t.loc[2, "v1_speed_cat"] == "medium"
    assert pd.isna(t.loc[4, "v1_speed_cat"]) and t.loc[4, "v2_speed_cat"] == "medium"
    assert pd.isna(t.loc[2, "distance_cat"]) and t.loc[0, "distance_cat"] == "moderate"


def test_indicators_failure_prev_next_and_accel():
    rows = []
    for s, (steer, thr, spd, col, off) in enumerate(
        [(0.0, 0.3, 10.0, 0, 0), (-0.5, -0.3, 10.0, 1, 0), (0.0, 0.0, 0.0, 0, 1), (0.3, 0.8, 0.5, 0, 0)]
    ):
        for v in ("v1", "v2"):
            rows.append({"episode": 0, "step": s, "vehicle": v, "steer": steer, "throttle": thr,
                         "speed_kmh": spd, "collision": col, "off_road": off, "brake": 0.5 * (s == 2)})  # fmt: skip
    t = pp.table_from_telemetry(_long(rows))
    assert list(t["v1_is_forward"]) == [1, 0, 0, 1]
    assert list(t["v1_is_turn"]) == [0, 1, 0, 1]
    assert list(t["v1_is_brake"]) == [0, 0, 1, 0]
    # outcomes look ahead (the last 5 of steps t+1 .. t+20); the same-step flags stay in *_now
    assert list(t["v1_collision_now"]) == [0, 1, 0, 0]
    assert list(t["v1_collision"]) == [0, 0, 0, 0]  # the contact at step 1 ended before t+16
    assert list(t["v1_direction"]) == ["forward", "reverse", "forward", "forward"]
    assert list(t["v1_steer_prev"]) == ["straight", "straight", "hard_left", "straight"]
    assert list(t["v1_throttle_next"]) == ["medium", "no_throttle", "high", "high"]
    # 10 km/h -> 0 in one 50 ms step is -55 m/s^2; 0 -> 0.5 km/h is +2.8 m/s^2.
    assert list(t["v1_accel_cat"]) == ["constant", "constant", "hard_brake", "accel"]
    assert list(t["v1_reward_prev"]) == ["zero"] * 4


def test_respawned_node_marks_the_step_before_a_reset():
    rows = [{"episode": e, "step": s, "vehicle": v, "respawned": s == 0, "collision": (e, s) == (0, 2)}
            for e in (0, 1) for s in range(3) for v in ("v1", "v2")]  # fmt: skip
    t = pp.table_from_telemetry(_long(rows))
    assert list(t["v1_respawned"]) == [0, 0, 1, 0, 0, 0]


def test_bad_tables_raise_clear_errors():
    with pytest.raises(ValueError, match="lacks columns"):
        pp.table_from_telemetry(pd.DataFrame({"episode": [0]}))
    with pytest.raises(ValueError, match="unknown vehicle"):
        pp.table_from_telemetry(_long([{"episode": 0, "step": 0, "vehicle": "v3"}]))


def test_load_logs_makes_episodes_unique_across_files(tmp_path, telemetry):
    part = telemetry[telemetry["episode"] < 2]
    part.to_csv(tmp_path / "a.csv", index=False)
    part.to_csv(tmp_path / "b.csv", index=False)
    long = pp.load_logs([tmp_path / "a.csv", tmp_path / "b.csv"])
    assert long["episode"].nunique() == 4
    with pytest.raises(FileNotFoundError):
        pp.load_logs([tmp_path / "missing.csv"])


def test_outcome_horizon_stops_at_a_respawn_and_the_episode_end():
    episode = np.zeros(30, dtype=int)
    episode[25:] = 1
    flags = np.zeros(30)
    flags[10] = 1  # a collision at step 10 of the first life
    respawned = np.zeros(30, dtype=bool)
    respawned[11] = True  # the car was reset after it
    out = pp.future_any(flags, episode, respawned, horizon=5)
    assert list(np.flatnonzero(out)) == [5, 6, 7, 8, 9]
    flags[:] = 0
    flags[26] = 1  # in episode 1: episode 0's last rows must not see it
    out = pp.future_any(flags, episode, np.zeros(30, dtype=bool), horizon=5)
    assert list(np.flatnonzero(out)) == [25]
    # tail: only contact at the end of the window counts ...
    flags[:] = 0
    flags[3:6] = 1  # a contact over steps 3-5 that ends
    out = pp.future_any(flags, episode, np.zeros(30, dtype=bool), horizon=10, tail=3)
    assert list(np.flatnonzero(out)) == []  # every window (t+8 .. t+10) starts after it ended
    out = pp.future_any(flags, episode, np.zeros(30, dtype=bool), horizon=4, tail=2)
    assert list(np.flatnonzero(out)) == [0, 1, 2]
    # ... unless the life ended failing (an episode cut at its first collision)
    flags[:] = 0
    flags[24] = 1
    out = pp.future_any(flags, episode, np.zeros(30, dtype=bool), horizon=10, tail=3)
    assert list(np.flatnonzero(out)) == list(range(14, 24))


def test_path_obstacle_is_the_front_one_forward_and_the_rear_one_in_reverse():
    rows = []
    for s, thr in enumerate([0.3, -0.3]):
        for v in ("v1", "v2"):
            rows.append({"episode": 0, "step": s, "vehicle": v, "throttle": thr, "front_obstacle_m": 1.0,
                         "front_obstacle_closing_mps": 0.0, "front_obstacle_class": "static",
                         "rear_obstacle_m": 9.0, "rear_obstacle_closing_mps": 4.0, "rear_obstacle_class": "pedestrian"})
    t = pp.table_from_telemetry(_long(rows))
    assert list(t["v2_path_dist_cat"]) == ["close", "far"]
    assert list(t["v2_path_class"]) == ["static", "pedestrian"]
    assert list(t["v2_path_closing_cat"]) == ["steady", "closing_fast"]
    # logs without obstacle columns: nothing seen
    t2 = pp.table_from_telemetry(_long([{"episode": 0, "step": 0, "vehicle": v} for v in ("v1", "v2")]))
    assert t2.loc[0, "v1_front_class"] == "none" and t2.loc[0, "v1_front_dist_cat"] == "clear"


def test_other_motion_labels():
    dp = np.array([[10.0, 0.0]] * 4)  # the other car 10 m along +x
    v = np.array([[-5.0, 0.0], [5.0, 0.0], [0.0, 5.0], [0.1, 0.0]])
    assert list(pp.other_motion_label(dp, v)) == ["toward", "away", "crossing", "stopped"]


def test_contact_now_is_this_steps_contact_and_a_receding_obstacle_is_its_own_bin():
    rows = []
    for s_, (hit, closing) in enumerate([(False, -2.0), (True, 0.1), (False, 1.0)]):
        for v in ("v1", "v2"):
            rows.append({"episode": 0, "step": s_, "vehicle": v, "throttle": 0.3, "collision": hit and v == "v2",
                         "front_obstacle_m": 1.0, "front_obstacle_closing_mps": closing,
                         "front_obstacle_class": "vehicle"})
    t = pp.table_from_telemetry(_long(rows))
    assert list(t["v2_contact_now"]) == [0, 1, 0]
    assert list(t["v1_contact_now"]) == [0, 0, 0]
    # the car ahead driving off (gap opening) is not the same evidence as one standing there
    assert list(t["v2_path_closing_cat"]) == ["receding", "steady", "closing"]


def test_contact_kind_and_the_party_beside_the_car_fold_into_the_nodes():
    rows = []
    for s_ in range(4):
        for v in ("v1", "v2"):
            r = {"episode": 0, "step": s_, "vehicle": v, "speed_kmh": 0.5, "front_obstacle_m": 20.0,
                 "front_obstacle_closing_mps": 0.0, "front_obstacle_class": "none", "rear_obstacle_m": 3.0,
                 "rear_obstacle_closing_mps": 0.0, "rear_obstacle_class": "static",
                 "collision": s_ in (1, 2), "contact_moving": s_ == 2}
            if s_ < 3:  # the last row is from an older log: no proximity columns there
                r.update(front_near_m=0.3 if s_ else 20.0, front_near_closing_mps=0.5, front_near_class="pedestrian",
                         rear_near_m=4.0, rear_near_closing_mps=0.0, rear_near_class="vehicle")
            rows.append(r)
    t = pp.table_from_telemetry(_long(rows))
    assert list(t["v2_contact_now"]) == [0, 1, 2, 0]
    # a pedestrian 0.3 m beside the front half and no ray hit ahead: the front obstacle is it
    assert list(t["v2_front_class"]) == ["none", "pedestrian", "pedestrian", "none"]
    assert list(t["v2_front_dist_cat"]) == ["clear", "contact", "contact", "clear"]
    assert list(t["v2_front_closing_cat"]) == ["steady", "closing", "closing", "steady"]
    # behind, the ray's prop at 3 m is nearer than the car beside the rear half at 4 m
    assert list(t["v2_rear_class"]) == ["static"] * 4
