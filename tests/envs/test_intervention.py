"""The simulator side of interventional validation forces actions from matched states."""

import numpy as np

from crrl_mj.envs.intervention import ForcedActionSimulator


def test_forcing_forward_into_a_car_ahead_collides_and_reversing_away_does_not():
    sim = ForcedActionSimulator(seed=0, horizon=30)
    state = {"distance_m": 6.0, "relative_position": "behind", "heading_diff_rad": 0.0, "speed_kmh": 0.0}
    forward = sim(state, (0.0, 1.0), 2)
    reverse = sim(state, (0.0, -0.3), 2)
    assert forward.all()
    assert not reverse.any()
    assert isinstance(forward, np.ndarray) and forward.dtype == bool
