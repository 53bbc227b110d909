"""Proximity evidence (crrl_mj.envs.proximity): what is beside each ego's footprint halves."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from crrl_mj.assets import vehicle as car
from crrl_mj.envs.proximity import (
    ACTIVE_BELOW_KMH,
    MISS_M,
    PEDESTRIAN,
    VEHICLE,
    ProximitySensor,
    _gaps_to_halves,
)

HL, HW = car.LENGTH_M / 2, car.WIDTH_M / 2


def _circle(x, y, r):
    return (x, y, 0.0, 0.0, 0.0, r)


def _rect(x, y, yaw, hx, hy):
    return (x, y, yaw, hx, hy, 0.0)


def test_gaps_to_each_half_of_the_footprint_by_hand():
    # ego at the origin heading +x; a pedestrian 0.5 m left of the front-left corner
    (front, rear), = _gaps_to_halves(0.0, 0.0, 1.0, 0.0, [_circle(HL - 0.2, HW + 0.75, 0.25)])
    assert front == pytest.approx(0.5)
    assert rear == pytest.approx(math.hypot(HL - 0.2, 0.75) - 0.25)
    # the same for an ego heading +y at (10, 5): the frame turns with the car
    (front2, rear2), = _gaps_to_halves(10.0, 5.0, 0.0, 1.0, [_circle(10.0 - HW - 0.75, 5.0 + HL - 0.2, 0.25)])
    assert (front2, rear2) == pytest.approx((front, rear))
    # a car parked alongside, 0.4 m off the right side, spans both halves
    (f, r), = _gaps_to_halves(0.0, 0.0, 1.0, 0.0, [_rect(0.0, -(HW + 0.4 + 0.95), 0.0, 2.25, 0.95)])
    assert f == pytest.approx(0.4) and r == pytest.approx(0.4)
    # a box turned 45 deg whose corner points at the middle of the left side: only the
    # box's own vertex is nearest (the vertex-to-rectangle rule both ways)
    h = 1.0
    (f, r), = _gaps_to_halves(0.0, 0.0, 1.0, 0.0, [_rect(0.0, HW + 0.3 + h * math.sqrt(2), math.pi / 4, h, h)])
    assert f == pytest.approx(0.3) and r == pytest.approx(0.3)
    # overlapping: 0; far ahead of the front bumper: the front half is nearer than the rear
    (f, r), = _gaps_to_halves(0.0, 0.0, 1.0, 0.0, [_rect(1.0, 0.0, 0.3, 2.25, 0.95)])
    assert f == 0.0
    (f, r), = _gaps_to_halves(0.0, 0.0, 1.0, 0.0, [_circle(HL + 1.0, 0.0, 0.0)])
    assert f == pytest.approx(1.0) and r == pytest.approx(HL + 1.0)


@pytest.fixture(scope="module")
def scene():
    import crrl_mj.envs as envs

    env = envs.load("straight", seed=0, camera=False, respawn=False)
    env.reset()
    yield env
    env.close()


def _traffic(env, npc_xy=None, npc_speed=0.0, ped_xy=None):
    t = env.task.traffic
    out = SimpleNamespace(xy=np.full_like(t.xy, 1e4), yaw=np.zeros_like(t.yaw), active=np.zeros_like(t.active),
                          speed=np.zeros_like(t.speed), ped_xy=np.full_like(t.ped_xy, 1e4))
    if npc_xy is not None:
        out.xy[0], out.active[0], out.speed[0] = npc_xy, True, npc_speed
    if ped_xy is not None:
        out.ped_xy[0] = ped_xy
    return out


def test_a_pedestrian_at_the_front_corner_no_ray_sees_and_a_moving_contact_party(scene):
    p = scene.physics
    sensor = ProximitySensor(p.model.ptr, p.data.ptr, p.fleet, scene.task.traffic.num_npcs, scene.task.traffic.num_peds)
    pos = p.fleet.position(p.data.ptr)
    yaw = float(p.fleet.yaw(p.data.ptr)[1])
    c, s = math.cos(yaw), math.sin(yaw)
    # a pedestrian 0.3 m beside V2's front-left corner
    along, left = HL - 0.3, HW + 0.3 + 0.25
    ped = (pos[1, 0] + along * c - left * s, pos[1, 1] + along * s + left * c)
    out, moving = sensor.measure(p, _traffic(scene, ped_xy=ped), [0, 0])
    assert out[1, 0, 0] == pytest.approx(0.3, abs=1e-6) and out[1, 0, 2] == PEDESTRIAN
    assert out[1, 1, 0] > out[1, 0, 0]
    # the next step it is 0.1 m closer: closing 2 m/s at 20 Hz
    ped2 = (ped[0] + 0.1 * s, ped[1] - 0.1 * c)
    out, _ = sensor.measure(p, _traffic(scene, ped_xy=ped2), [0, 0])
    assert out[1, 0, 1] == pytest.approx(2.0, abs=1e-6)
    # a car touching V2's right side: moving -> contact_moving, parked -> not
    beside = (pos[1, 0] + (HW + 0.95 + 0.05) * s, pos[1, 1] - (HW + 0.95 + 0.05) * c)
    for speed, expect in ((6.0, True), (0.0, False)):
        t = _traffic(scene, npc_xy=beside, npc_speed=speed)
        t.yaw[0] = yaw
        out, moving = sensor.measure(p, t, [0, 1])
        assert out[1, 0, 2] == VEHICLE and out[1, 0, 0] == pytest.approx(0.05, abs=1e-6)
        assert bool(moving[1]) is expect
        _, moving = sensor.measure(p, t, [0, 0])  # no contact this step: nothing is moving into it
        assert not moving.any()
    # parking-sensor rule: a car at or above ACTIVE_BELOW_KMH reads nothing
    out, _ = sensor.measure(p, _traffic(scene, ped_xy=ped), [0, 0], speed_kmh=[0.0, ACTIVE_BELOW_KMH])
    assert out[1, 0, 0] == MISS_M and out[1, 0, 2] == 0


def test_the_environment_reports_proximity_and_the_risk_state_folds_it(scene):
    from crrl_mj.causal.features import obstacle_state

    obs = scene.task.get_observation(scene.physics)
    for v in ("v1", "v2"):
        assert obs[f"{v}/proximity"].shape == (2, 3)
        assert obs[f"{v}/contact_moving"].dtype == np.bool_
    rays = np.array([[20.0, 0.0, 0.0], [6.0, 1.0, 1.0]])
    near = np.array([[0.4, 0.5, 2.0], [20.0, 0.0, 0.0]])
    state = obstacle_state(rays, near)
    assert (state["front_obstacle_m"], state["front_obstacle_class"]) == (0.4, "pedestrian")
    assert (state["rear_obstacle_m"], state["rear_obstacle_class"]) == (6.0, "vehicle")
    assert obstacle_state(rays) == obstacle_state(rays, None)  # the old form: the rays only


def test_the_telemetry_logs_proximity_and_the_risk_model_reads_it(tmp_path):
    import crrl_mj.envs as envs
    from crrl_mj.causal import preprocess
    from crrl_mj.telemetry.wrapper import TelemetryWrapper

    env = envs.load("tjunction", seed=0, camera=False, respawn=False)
    logged = TelemetryWrapper(env, tmp_path / "p.mcap", {"scenario": "tjunction", "seed": 0, "step_limit": 5},
                              log_images=False)
    try:
        logged.reset()
        for _ in range(4):
            logged.step(np.zeros((2, 2)))
    finally:
        logged.close()
    df = preprocess.read_log(tmp_path / "p.mcap")
    for col in ("front_near_m", "front_near_closing_mps", "front_near_class", "rear_near_m", "rear_near_class",
                "contact_moving"):
        assert col in df.columns
    assert (df["front_near_m"].astype(float) <= MISS_M).all()  # cars at rest: the sensor reads
    assert set(df["front_near_class"]) <= {"none", "vehicle", "pedestrian", "static", "wall"}
    t = preprocess.table_from_telemetry(df)
    assert set(t["v2_contact_now"]) <= {0, 1, 2}
