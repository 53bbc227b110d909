import math

import numpy as np
import pytest

from crrl_mj.causal import features


def test_kalman_ttc_of_two_cars_closing_is_within_ten_percent():
    rng = np.random.default_rng(0)
    closing_speed = 8.0  # m/s: 4 m/s each, head-on
    steps = np.arange(80)
    gap = 60.0 - closing_speed * features.DT_S * steps
    dx = gap + rng.normal(0, features.MEASUREMENT_STD_M, steps.size)
    dy = 1.5 + rng.normal(0, features.MEASUREMENT_STD_M, steps.size)
    closing, ttc = features.kalman_ttc(np.zeros(steps.size, int), steps, dx, dy)
    truth = np.hypot(gap, 1.5) / closing_speed
    late = steps >= 40  # after the velocity estimate has converged
    assert np.all(np.abs(ttc[late] - truth[late]) <= 0.1 * truth[late])
    assert np.all(np.abs(closing[late] - closing_speed) < 0.1 * closing_speed)


def test_kalman_track_restarts_per_episode_and_skips_missing_measurements():
    dx = np.array([10.0, 9.6, np.nan, 8.8, 30.0, 30.0])
    closing, ttc = features.kalman_ttc(np.array([0, 0, 0, 0, 1, 1]), np.arange(6), dx, np.zeros(6))
    assert math.isnan(ttc[2]) and math.isnan(closing[2])
    assert math.isinf(ttc[4])  # new episode: no velocity yet -> not closing


def test_separating_cars_have_no_ttc():
    assert np.isinf(features.time_to_collision(10.0, -3.0))
    assert features.time_to_collision(10.0, 5.0) == pytest.approx(2.0)


def test_relative_position_and_heading_in_v1_frame():
    labels = features.relative_position_label(
        np.array([10.0, -10.0, 0.0, 0.0]), np.array([0.0, 0.0, 5.0, 0.0]), np.zeros(4)
    )
    assert list(labels[:3]) == ["ahead", "behind", "beside"]
    # V1 facing +y: a car at +x is beside, at +y ahead.
    assert features.relative_position_label(1.0, 0.0, math.pi / 2).item() == "beside"
    assert features.relative_position_label(0.0, 5.0, math.pi / 2).item() == "ahead"
    assert features.heading_difference(0.1, 0.1 + math.pi) == pytest.approx(math.pi)
    assert features.heading_difference(3.0, -3.0) == pytest.approx(2 * math.pi - 6.0)


def test_pair_state_head_on():
    s = features.pair_state((0, 0), (5, 0), 0.0, (20, 0), (-5, 0), math.pi, ego_is_v1=False)
    assert s["distance_m"] == pytest.approx(20.0)
    assert s["closing_speed_mps"] == pytest.approx(10.0)
    assert s["ttc_s"] == pytest.approx(2.0)
    assert s["approaching"] is True
    assert s["relative_position"] == "ahead"  # head-on: V2 (the ego) is ahead of V1
