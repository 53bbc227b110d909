"""The car behaves like a car: speed, heading, reverse, turning radius, brakes."""

import mujoco
import numpy as np
import pytest

import crrl_mj  # noqa: F401  (selects EGL before mujoco renders)
from crrl_mj.assets import vehicle as car
from crrl_mj.assets.roads import build_road
from crrl_mj.assets.scene import compose
from crrl_mj.envs import tyres
from crrl_mj.envs.vehicle import CarFleet, ackermann, powertrain_torque

SUBSTEPS = 5


def flat_car():
    model = mujoco.MjModel.from_xml_path(str(car.SCENE_XML))
    model.opt.timestep = 0.01
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    return model, data, CarFleet(model, ("",))


def drive(model, data, fleet, action, steps, brake=0.0):
    track = []
    for _ in range(steps):
        fleet.command(np.array([action], dtype=float), np.array([brake]))
        fleet.actuate(data)
        tyres.step(model, data, SUBSTEPS)
        track.append((fleet.position(data)[0].copy(), fleet.speed_kmh(data)[0],
                       fleet.forward_speed_kmh(data)[0]))
    return track


def test_every_element_is_named_and_home_keyframe_rests():
    model, data, _ = flat_car()
    for kind, n in ((mujoco.mjtObj.mjOBJ_GEOM, model.ngeom), (mujoco.mjtObj.mjOBJ_JOINT, model.njnt),
                    (mujoco.mjtObj.mjOBJ_ACTUATOR, model.nu), (mujoco.mjtObj.mjOBJ_BODY, model.nbody)):
        names = [mujoco.mj_id2name(model, kind, i) for i in range(1 if kind == mujoco.mjtObj.mjOBJ_BODY else 0, n)]
        assert all(names), f"unnamed {kind.name}"
    assert model.body_subtreemass[model.body("chassis").id] == pytest.approx(car.MASS_KG)
    tyres.step(model, data, 200)
    assert data.qpos[2] == pytest.approx(car.REST_HEIGHT_M, abs=0.01)


@pytest.mark.parametrize("scenario", ["straight", "roundabout", "tjunction"])
def test_scene_steps_random_control_without_warnings(scenario):
    model, _ = compose(build_road(scenario, 0))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    lo, hi = model.actuator_ctrlrange.T
    for _ in range(200):  # 2 s at 10 ms
        data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data)
    assert data.warning.number.sum() == 0
    assert np.isfinite(data.qpos).all()


def test_full_forward_action_cruises_between_20_and_28_kmh_and_keeps_heading():
    model, data, fleet = flat_car()
    track = drive(model, data, fleet, (0.0, 1.0), 400)  # 20 s
    speeds = np.array([s for _, s, _ in track])
    assert 20.0 <= speeds[-1] <= 28.0
    assert np.ptp(speeds[-60:]) < 0.5  # steady
    xy = np.array([p[:2] for p, _, _ in track])
    start = xy[0]
    after_100m = xy[np.argmax(np.linalg.norm(xy - start, axis=1) > 100.0)]
    assert np.linalg.norm(after_100m - start) > 100.0
    assert abs(after_100m[1] - start[1]) < 1.0


def test_negative_throttle_reverses_along_minus_heading():
    model, data, fleet = flat_car()
    track = drive(model, data, fleet, (0.0, -0.3), 60)
    moved = track[-1][0] - track[0][0]
    assert moved[0] < -1.0  # heading is +x
    assert track[-1][2] < -2.0  # signed speed, km/h: "a few km/h" backwards
    assert track[-1][2] > -8.0


@pytest.mark.parametrize("steer", [1.0, -1.0])
def test_full_steer_turning_radius_matches_wheelbase_and_lock(steer):
    model, data, fleet = flat_car()
    track = drive(model, data, fleet, (steer, 0.2), 400)
    xy = np.array([p[:2] for p, _, _ in track[150:]])
    a = np.column_stack([2 * xy, np.ones(len(xy))])
    cx, cy, c = np.linalg.lstsq(a, (xy**2).sum(1), rcond=None)[0]
    radius = np.sqrt(c + cx**2 + cy**2)
    rear_axle = car.WHEELBASE_M / np.tan(car.MAX_STEER_RAD)
    expected = np.hypot(rear_axle, car.WHEELBASE_M / 2)  # chassis centre sits mid-wheelbase
    assert radius == pytest.approx(expected, rel=0.25)
    # positive steer turns right (clockwise): the centre lies on the -y side
    assert np.sign(cy) == -np.sign(steer)


def test_braking_from_22_kmh_stops_the_car():
    model, data, fleet = flat_car()
    fleet.applied[:] = [0.0, 22.0 / 24.0]
    drive(model, data, fleet, (0.0, 22.0 / 24.0), 300)
    assert fleet.speed_kmh(data)[0] > 20.0
    track = drive(model, data, fleet, (0.0, 0.0), 80, brake=1.0)
    assert track[-1][1] < 0.5


def test_ackermann_inner_wheel_turns_more_and_commands_blend():
    left, right = ackermann(np.array([-1.0]))  # left turn: left wheel is inner
    assert left[0] > right[0] > 0
    model, data, fleet = flat_car()
    fleet.command(np.array([[1.0, 1.0]]))
    np.testing.assert_allclose(fleet.applied, [[0.1, 0.1]])
    fleet.command(np.array([[1.0, 1.0]]))
    np.testing.assert_allclose(fleet.applied, [[0.19, 0.19]])


def test_powertrain_reverse_gear_and_coasting():
    assert powertrain_torque(np.array([-0.3]), np.array([0.0]))[0] < 0
    assert powertrain_torque(np.array([1.0]), np.array([0.0]))[0] == pytest.approx(car.MAX_WHEEL_TORQUE_NM)
    coast = powertrain_torque(np.array([0.0]), np.array([20.0]))[0]
    assert -car.MAX_WHEEL_TORQUE_NM * car.REGEN_FRACTION - 1e-9 <= coast < 0
