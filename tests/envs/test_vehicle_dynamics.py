"""Vehicle dynamics of the tyre model (crrl_mj.envs.tyres): brakes that hold, a saturating,
load-dependent and heading-independent tyre, tyres on the road at full lock, presets."""

import json
import math
from dataclasses import asdict

import mujoco
import numpy as np
import pytest

import crrl_mj  # noqa: F401  (selects EGL before mujoco renders)
import crrl_mj.envs as envs
from crrl_mj.assets import vehicle as car
from crrl_mj.envs import tyres
from crrl_mj.envs.vehicle import CarFleet, ackermann

SUBSTEPS = 5
G = 9.81


def flat_car(vehicle="default", yaw=0.0):
    model = tyres.car_model(vehicle)
    model.opt.timestep = 0.01
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    data.qpos[3:7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    fleet = CarFleet(model, ("",))
    data.ctrl[list(fleet.cars[0].brake_act)] = 1.0
    tyres.step(model, data, 100)  # settle on springs and tyres
    return model, data, fleet


def set_speed(data, fleet, v):
    h = float(fleet.yaw(data)[0])
    data.qvel[0:3] = [v * math.cos(h), v * math.sin(h), 0.0]


def tyre_loads(model, data, tyre_geoms):
    """MuJoCo's contact normal force on each tyre."""
    out = np.zeros(len(tyre_geoms))
    f6 = np.zeros(6)
    for i in range(data.ncon):
        for k, g in enumerate(tyre_geoms):
            if g in data.contact.geom[i]:
                mujoco.mj_contactForce(model, data, i, f6)
                out[k] += f6[0]
    return out


def brake(model, data, fleet, value, seconds, stop_speed=None):
    data.ctrl[list(fleet.cars[0].drive_act)] = 0.0
    data.ctrl[list(fleet.cars[0].brake_act)] = value
    for _ in range(int(seconds / 0.01)):
        tyres.step(model, data, 1)
        if stop_speed is not None and np.linalg.norm(data.qvel[0:2]) < stop_speed:
            break


def test_car_brakes_to_a_stop_and_holds_on_a_10_percent_grade():
    model, data, fleet = flat_car()
    th = math.atan(0.10)
    model.opt.gravity[:] = [-G * math.sin(th), 0.0, -G * math.cos(th)]  # downhill is -x
    set_speed(data, fleet, -5.0)  # rolling downhill at 18 km/h
    data.ctrl[list(fleet.cars[0].brake_act)] = 0.0
    data.act[:] = 0.0
    brake(model, data, fleet, 1.0, 5.0)
    assert np.linalg.norm(data.qvel[0:2]) < 0.01  # stopped
    p0 = data.qpos[0:2].copy()
    brake(model, data, fleet, 1.0, 10.0)
    assert np.linalg.norm(data.qpos[0:2] - p0) < 0.01  # < 1 cm in 10 s
    # released, it rolls downhill
    brake(model, data, fleet, 0.0, 2.0)
    assert data.qpos[0] - p0[0] < -0.5


def test_lateral_force_saturates_with_slip_angle_and_scales_with_load():
    model = tyres.car_model()
    s = tyres.system(model)
    fz0 = s.p["fz0"][0]
    angles = np.radians(np.arange(0.0, 20.01, 0.25))

    def curve(load):
        return np.array([tyres.tyre_forces(s, 0, 20.0, -20.0 * math.tan(a), load)[1] for a in angles])

    f = curve(fz0)
    assert f[0] == pytest.approx(0.0, abs=1e-9)
    peak = int(np.argmax(f))
    assert 4.0 <= math.degrees(angles[peak]) <= 10.0  # rises, then saturates
    assert np.all(np.diff(f[: peak + 1]) > 0)
    assert f[-1] < f[peak] and f[-1] > 0.8 * f[peak]  # sliding keeps most of the grip
    assert f[peak] <= s.p["mu"][0] * fz0 * 1.0001
    f_heavy, f_light = curve(1.5 * fz0), curve(0.5 * fz0)
    assert f_heavy.max() > 1.3 * f.max() > 1.3 * 1.3 * f_light.max()
    # cornering stiffness of a passenger-car tyre, 50-100 kN/rad at the static load
    c_alpha = f[1] / angles[1]
    assert 50e3 <= c_alpha <= 100e3


def test_drive_and_brake_share_the_friction_ellipse():
    s = tyres.system(tyres.car_model())
    fz = s.p["fz0"][2]  # a driven rear wheel
    _, lat_free = tyres.tyre_forces(s, 2, 20.0, -20.0 * math.tan(math.radians(8)), fz)
    long_drive, lat_drive = tyres.tyre_forces(s, 2, 20.0, -20.0 * math.tan(math.radians(8)), fz, torque=650.0)
    assert long_drive > 1000.0
    assert abs(lat_drive) < abs(lat_free)
    assert math.hypot(long_drive, lat_drive) <= s.p["mu"][2] * fz * 1.0001


@pytest.mark.parametrize("v0", [60 / 3.6])
def test_grip_is_the_same_at_headings_0_and_45_deg(v0):
    dist = []
    for yaw in (0.0, math.pi / 4):
        model, data, fleet = flat_car(yaw=yaw)
        set_speed(data, fleet, v0)
        data.act[:] = 0.0
        p0 = data.qpos[0:2].copy()
        brake(model, data, fleet, 1.0, 6.0, stop_speed=0.02)
        dist.append(np.linalg.norm(data.qpos[0:2] - p0))
    assert 10.0 < dist[0] < 25.0  # ~8-10 m/s^2 from 60 km/h
    assert dist[1] == pytest.approx(dist[0], rel=0.02)


def test_no_tyre_off_the_ground_at_full_lock_at_the_policys_top_speed():
    model, data, fleet = flat_car()
    data.ctrl[list(fleet.cars[0].brake_act)] = 0.0
    geoms = [model.geom(f"vehicle-{c}_tyre").id for c in car.CORNERS]
    loads, speeds = [], []
    for step in range(300):  # 15 s of full lock and full forward action, through CarFleet
        fleet.command(np.array([[1.0, 1.0]]))
        fleet.actuate(data)
        for _ in range(SUBSTEPS):
            tyres.step(model, data, 1)
            if step >= 60:
                loads.append(tyre_loads(model, data, geoms))
        speeds.append(fleet.speed_kmh(data)[0])
    loads = np.array(loads)
    assert np.mean(speeds[-40:]) > 19.0  # the policy's top speed (full action cruises at ~24 km/h)
    assert (loads > 0.0).all(), f"a tyre left the road in {(loads <= 0).any(1).mean():.1%} of substeps"


def test_steer_servo_and_ackermann_reach_the_wheels():
    model, data, fleet = flat_car()
    left, right = ackermann(np.array([-1.0]))
    data.ctrl[list(fleet.cars[0].steer_act)] = [left[0], right[0]]
    tyres.step(model, data, 100)
    q = [data.qpos[model.jnt_qposadr[model.joint(n).id]] for n in car.STEER_JOINTS]
    np.testing.assert_allclose(q, [left[0], right[0]], atol=0.01)


def test_compiled_kernel_matches_the_numpy_reference():
    if tyres.kernel() is None:
        pytest.skip("no C compiler: the numpy reference is the only path")
    model, data, fleet = flat_car()
    data.ctrl[list(fleet.cars[0].brake_act)] = 0.0
    for _ in range(60):  # a turning, accelerating car: every term non-zero
        fleet.command(np.array([[0.7, 1.0]]))
        fleet.actuate(data)
        tyres.step(model, data, SUBSTEPS)
    data.ctrl[list(fleet.cars[0].brake_act)] = 0.5
    tyres.step(model, data, 3)
    mujoco.mj_step1(model, data)
    ref = mujoco.MjData(model)
    mujoco.mj_copyData(ref, model, data)
    s = tyres.system(model)
    data.xfrc_applied[:] = 0.0
    s.apply(model, data)  # kernel: qfrc_applied through the knuckle Jacobians
    s.apply_numpy(model, ref)  # reference: xfrc_applied of the knuckles
    qfrc_ref = np.zeros(model.nv)
    for b in np.flatnonzero(np.abs(ref.xfrc_applied).sum(1)):
        mujoco.mj_applyFT(model, ref, ref.xfrc_applied[b, :3], ref.xfrc_applied[b, 3:], ref.xipos[b], b, qfrc_ref)
    assert np.abs(data.qfrc_applied).max() > 100.0
    np.testing.assert_allclose(data.qfrc_applied, qfrc_ref, rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(data.ctrl, ref.ctrl, rtol=1e-12, atol=1e-12)
    # and the two paths step the same (the reference's forces are its xfrc_applied only)
    ref.qfrc_applied[:] = 0.0
    for d in (data, ref):
        mujoco.mj_step2(model, d)
    np.testing.assert_allclose(data.qvel, ref.qvel, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", ["default", "ford_escort", "bmw_320i", "vw_vanagon"])
def test_presets_set_mass_inertia_and_axles(name):
    vp = tyres.preset(name)
    model = tyres.car_model(name)
    ch = model.body("chassis").id
    assert model.body_subtreemass[ch] == pytest.approx(vp.mass_kg)
    xs = [model.body_pos[model.body(b).id][0] for b in ("fl_knuckle", "rl_carrier")]
    assert xs[0] - xs[1] == pytest.approx(vp.wheelbase_m)
    assert tyres.system(model).params[""] == vp
    # rests on its springs and tyres
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    tyres.step(model, data, 200)
    assert abs(data.qpos[2] - car.REST_HEIGHT_M) < 0.02
    assert np.abs(data.qvel).max() < 0.05


def test_env_loads_a_preset_and_keeps_the_action_calibration():
    env = envs.load("straight", seed=0, camera=False, num_npcs=0, num_pedestrians=0, vehicle="bmw_320i",
                    max_steps=400, terminate_on=())
    try:
        model = env.physics.model.ptr
        assert model.body_subtreemass[model.body("v1/chassis").id] == pytest.approx(1093.2952)
        env.reset()
        for _ in range(300):
            env.step(np.array([[0.0, 1.0], [0.0, 1.0]]))
        speed = env.physics.speed_kmh()
        assert np.all((speed >= 20.0) & (speed <= 28.0)), speed
    finally:
        env.close()


def test_bad_vehicle_is_a_one_line_error(tmp_path):
    with pytest.raises(ValueError, match=r"unknown vehicle 'tesla'; valid: default, ford_escort"):
        envs.load("straight", vehicle="tesla")
    with pytest.raises(ValueError, match="vehicle=3: expected a string"):
        envs.check_options("straight", vehicle=3)
    good = asdict(tyres.PRESETS["bmw_320i"])
    good.pop("name")
    for change, message in (({"mass_kg": -1200.0}, "mass_kg=-1200.0: must be > 0"),
                            ({"wheelbase_m": 0.0}, "wheelbase_m=0.0: must be > 0"),
                            ({"mu": None}, "missing parameter 'mu'"),
                            ({"wings": 2}, "unknown parameter 'wings'"),
                            ({"mass_kg": 100.0}, "mass_kg=100.0: must exceed"),
                            ({"yaw_inertia": 10.0}, "yaw_inertia=10.0: must exceed the wheels"),
                            ({"cg_height_m": 0.01}, "cg_height_m=0.01: must be above 0.2 m")):
        params = {**good, **change}
        if change.get("mu", 0) is None:
            params.pop("mu")
        path = tmp_path / "car.json"
        path.write_text(json.dumps(params))
        with pytest.raises(ValueError, match=message) as err:
            envs.check_options("straight", vehicle=str(path))
        assert "\n" not in str(err.value)
    path.write_text(json.dumps(good))
    assert tyres.preset(str(path)).mass_kg == pytest.approx(1093.2952)


def test_training_config_key_vehicle_is_checked_before_anything_is_written(tmp_path, capsys):
    from crrl_mj.train.__main__ import main

    out = tmp_path / "runs"
    assert main(["vehicle=tesla", f"out={out}"]) == 1
    err = capsys.readouterr().err
    assert "unknown vehicle 'tesla'" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_without_abs_a_wheel_braked_beyond_its_grip_locks_and_slides():
    model = tyres.car_model()
    tyres.configure(model, tyres.VehicleParams(abs=False))
    s = tyres.system(model)
    assert not s.abs_all
    fz = s.p["fz0"][0]
    slip = -5.0 * math.tan(math.radians(4))
    long_abs, lat_abs = tyres.tyre_forces(tyres.system(tyres.car_model()), 0, 5.0, slip, fz, brake=1.0)
    long_lock, lat_lock = tyres.tyre_forces(s, 0, 5.0, slip, fz, brake=1.0)
    # locked: the whole sliding force opposes the patch velocity, mostly backwards (plus a few N
    # of drag); with ABS the wheel keeps steering (a larger lateral share) at a larger total force
    assert math.hypot(long_lock, lat_lock) == pytest.approx(s.p["mu_slide"][0] * fz, rel=2e-3)
    assert abs(lat_lock) < abs(lat_abs)
    assert math.hypot(long_abs, lat_abs) > math.hypot(long_lock, lat_lock)


def test_the_tyre_law_uses_the_parameters_the_model_was_built_with(tmp_path):
    custom = tyres.VehicleParams(name="custom", mu=0.5, mu_slide=0.4, mass_kg=2000.0)
    model = tyres.car_model(custom)
    assert tyres.system(model).mu_a[0] == pytest.approx(0.5 * (1.0 + custom.load_sensitivity))
    # a parameter file edited or removed after the model was built changes nothing
    params = asdict(tyres.PRESETS["bmw_320i"])
    params.pop("name")
    path = tmp_path / "car.json"
    path.write_text(json.dumps(params))
    model = tyres.car_model(str(path))
    path.unlink()
    data = mujoco.MjData(model)
    tyres.step(model, data, 5)
    assert np.isfinite(data.qpos).all()


def test_a_changed_timestep_rebuilds_the_tyre_system():
    model = tyres.car_model("default")
    first = tyres.system(model)
    model.opt.timestep = first.dt * 2
    assert tyres.system(model).dt == pytest.approx(first.dt * 2)
