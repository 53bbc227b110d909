"""The nearest obstacle ahead / behind each ego (crrl_mj.envs.obstacles)."""

import numpy as np

import crrl_mj.envs as envs
from crrl_mj.assets import vehicle as car
from crrl_mj.envs.obstacles import OBSTACLE_CLASSES, RANGE_M


def _place(env, k, x, y, yaw, speed_mps=0.0):
    p = env.physics
    c = p.fleet.cars[k]
    p.data.qpos[c.qpos_adr:c.qpos_adr + 7] = [x, y, car.REST_HEIGHT_M, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    p.data.qvel[c.qvel_adr:c.qvel_adr + 6] = [speed_mps * np.cos(yaw), speed_mps * np.sin(yaw), 0, 0, 0, 0]
    p.forward()


def test_the_other_car_ahead_is_seen_with_its_gap_closing_speed_and_class():
    env = envs.load("straight", camera=False, num_npcs=0, num_pedestrians=0, spawn_jitter=False)
    env.reset()
    spec = env.observation_spec()
    assert spec["v2/obstacles"].shape == (2, 3)
    _place(env, 1, 0.0, -1.75, 0.0, speed_mps=2.0)  # V2 heading +x at 2 m/s
    _place(env, 0, 8.0, -1.75, 0.0)  # V1 stopped 8 m ahead (centre to centre)
    obs = env.task.get_observation(env.physics)
    front, rear = obs["v2/obstacles"]
    gap = 8.0 - car.LENGTH_M  # bumper to bumper
    assert abs(front[0] - gap) < 0.3
    assert OBSTACLE_CLASSES[int(front[2])] == "vehicle"
    assert 1.5 < front[1] < 2.5  # closing at V2's speed
    assert rear[0] == RANGE_M and OBSTACLE_CLASSES[int(rear[2])] == "none"
    # and V1 sees V2 behind it, the gap shrinking
    v1_front, v1_rear = obs["v1/obstacles"]
    assert abs(v1_rear[0] - gap) < 0.3 and OBSTACLE_CLASSES[int(v1_rear[2])] == "vehicle"
    assert v1_rear[1] > 1.5


def test_obstacles_are_logged_to_telemetry(tmp_path):
    from crrl_mj.telemetry import reader
    from crrl_mj.telemetry.wrapper import TelemetryWrapper

    env = envs.load("tjunction", camera=False, max_steps=5)
    logged = TelemetryWrapper(env, tmp_path / "t.mcap", {"scenario": "tjunction", "seed": 0, "step_limit": 5})
    ts = logged.reset()
    while not ts.last():
        ts = logged.step(np.zeros((2, 2)))
    logged.close()
    df = reader.episode_table(tmp_path / "t.mcap")
    for side in ("front", "rear"):
        assert df[f"{side}_obstacle_m"].between(0, RANGE_M).all()
        assert set(df[f"{side}_obstacle_class"]) <= set(OBSTACLE_CLASSES)
