"""The fast paths agree with the exact ones within their documented tolerances."""

from __future__ import annotations

import numpy as np
import pytest

import crrl_mj  # noqa: F401  (MUJOCO_GL=egl before mujoco)
import crrl_mj.envs as envs
from crrl_mj.envs.drivers import joint_action, pair_drivers
from crrl_mj.envs.sensors import CollisionSensor, SegmentationCamera
from crrl_mj.envs.traffic import Traffic


def _drive(env, steps, every):
    """Yield every ``every``-th step of a scripted drive (both egos lane-following)."""
    ts = env.reset()
    drivers = pair_drivers(env)
    for k in range(steps):
        ts = env.step(joint_action(drivers, ts.observation))
        if ts.last():
            ts = env.reset()
        if k % every == 0:
            yield ts


@pytest.fixture(scope="module")
def cameras():
    env = envs.load("tjunction", seed=0, camera=False, max_steps=10_000, terminate_on=())
    env.reset()
    m = env.physics.model.ptr
    ids = tuple(c.camera_id for c in env.physics.fleet.cars)
    cams = {
        "exact": SegmentationCamera(m, ids, render_path="renderer"),
        "none": SegmentationCamera(m, ids, render_path="fast", cull="none", merge=False),
        "frustum": SegmentationCamera(m, ids, render_path="fast", cull="frustum", merge=False),
        "distance": SegmentationCamera(m, ids, render_path="fast", cull="frustum+distance", cull_distance_m=80.0,
                                       merge=False),
        "size": SegmentationCamera(m, ids, render_path="fast", cull="frustum+size", merge=False),
        "merge": SegmentationCamera(m, ids),  # the default: frustum culling + merged static meshes
    }
    yield env, cams
    for c in cams.values():
        c.close()
    env.close()


def test_culled_frames_match_the_exact_renderer(cameras):
    env, cams = cameras
    d = env.physics.data.ptr
    worst = {k: 0.0 for k in cams}
    culled_any = False
    for _ in _drive(env, 240, 12):
        ref = cams["exact"].render(d)
        ref_cls = cams["exact"].render_classes(d)
        for name, cam in cams.items():
            img = cam.render(d)
            worst[name] = max(worst[name], max(float((a != b).any(-1).mean()) for a, b in zip(img, ref, strict=True)))
        # the class-id images agree too
        for a, b in zip(cams["frustum"].render_classes(d), ref_cls, strict=True):
            np.testing.assert_array_equal(a, b)
        culled_any |= cams["frustum"].fast.culled > 0
    assert culled_any, "frustum culling never culled anything: the test would not test it"
    assert cams["merge"].fast.merge, "the default camera should draw the merged static meshes"
    # behind-camera / outside-frustum culling and the low-level path are pixel-identical
    assert worst["none"] == 0.0
    assert worst["frustum"] == 0.0
    # documented tolerances (docs/performance.md): merged meshes differ only on edge / tie
    # pixels (measured at most 3 of 12,800 per frame), the approximate culls more
    assert worst["merge"] <= 0.0005
    assert worst["distance"] <= 0.05
    assert worst["size"] <= 0.005


def test_merged_static_meshes_replace_the_primitives_only_in_the_fast_cameras(cameras):
    """The merged meshes (group 4, no collisions) change neither the physics nor any other
    view; the fast camera draws them instead of the primitives (fewer scene geoms)."""
    import mujoco

    from crrl_mj.assets.roads import build_road
    from crrl_mj.assets.scene import compose
    from crrl_mj.envs.render import merged_geoms

    world = build_road("tjunction", 0)
    plain, _ = compose(world, merge_static=False)
    merged, _ = compose(world, merge_static=True)
    is_merged, absorbed = merged_geoms(merged)
    assert is_merged.sum() >= 5 and absorbed.sum() > 100
    assert not merged_geoms(plain)[0].any()
    assert (merged.geom_contype[is_merged] == 0).all() and (merged.geom_conaffinity[is_merged] == 0).all()
    rng = np.random.default_rng(0)
    d0, d1 = mujoco.MjData(plain), mujoco.MjData(merged)
    lo, hi = plain.actuator_ctrlrange.T
    for _ in range(100):
        d0.ctrl[:] = d1.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(plain, d0)
        mujoco.mj_step(merged, d1)
    np.testing.assert_array_equal(d0.qpos, d1.qpos)
    env, cams = cameras
    d = env.physics.data.ptr
    cams["merge"].render(d)
    cams["frustum"].render(d)
    assert cams["merge"].fast._scene.ngeom < cams["frustum"].fast._scene.ngeom


def test_culling_restores_the_geom_groups(cameras):
    env, cams = cameras
    before = env.physics.model.geom_group.copy()
    cams["distance"].render(env.physics.data.ptr)
    np.testing.assert_array_equal(env.physics.model.geom_group, before)


def test_bad_render_settings_are_one_line_errors(cameras, monkeypatch):
    env, _ = cameras
    m = env.physics.model.ptr
    with pytest.raises(ValueError, match="render_path 'gpu'"):
        SegmentationCamera(m, (0,), render_path="gpu")
    with pytest.raises(ValueError, match="cull mode 'all'"):
        SegmentationCamera(m, (0,), cull="all")
    monkeypatch.setenv("CRRL_CULL_DISTANCE_M", "far")
    with pytest.raises(ValueError, match="CRRL_CULL_DISTANCE_M"):
        SegmentationCamera(m, (0,))
    monkeypatch.delenv("CRRL_CULL_DISTANCE_M")
    monkeypatch.setenv("CRRL_RENDER_MERGE", "yes")
    with pytest.raises(ValueError, match="CRRL_RENDER_MERGE must be 0 or 1, got 'yes'"):
        SegmentationCamera(m, (0,))


@pytest.mark.parametrize("scenario", envs.ALL_SCENARIOS)
def test_fast_traffic_is_bit_identical_to_the_per_agent_update(scenario):
    env = envs.load(scenario, seed=0, camera=False)
    world = env.task.world
    fast, ref = Traffic(world, 30, 10, fast=True), Traffic(world, 30, 10, fast=False)
    fast.reset(np.random.default_rng(3), world.keep_clear)
    ref.reset(np.random.default_rng(3), world.keep_clear)
    ego = np.array([[world.ego_spawns[v].x, world.ego_spawns[v].y] for v in ("v1", "v2")])
    changes = 0
    for _ in range(2000):
        s_before = fast.s.copy()
        fast.step(0.05, ego)
        ref.step(0.05, ego)
        changes += int((fast.s < s_before).sum())  # a lane change or respawn restarts s
        for a, b in ((fast.xy, ref.xy), (fast.yaw, ref.yaw), (fast.speed, ref.speed), (fast.lane, ref.lane),
                     (fast.ped_xy, ref.ped_xy), (fast.ped_yaw, ref.ped_yaw)):
            np.testing.assert_array_equal(a, b)
    assert changes > 0  # lane changes / respawns happened, so the rewritten branch ran
    env.close()


def _reference_accumulate(sensor: CollisionSensor, model, data, impulse, party, peak):
    """The original numpy implementation of CollisionSensor.accumulate."""
    import mujoco

    ncon = data.ncon
    if ncon == 0:
        return
    g = data.contact.geom[:ncon]
    bits = sensor._lut[g[:, 0], g[:, 1]]
    force = np.zeros(6)
    for i in np.flatnonzero(bits):
        mujoco.mj_contactForce(model, data, int(i), force)
        fn = abs(force[0])
        for e in range(sensor.num_egos):
            if bits[i] & (1 << e):
                impulse[e] += fn * model.opt.timestep
                if fn >= peak[e]:
                    peak[e] = fn
                    party[e] = sensor._party_of[e][g[i, 0], g[i, 1]]


def test_collision_sensor_matches_the_numpy_reference():
    env = envs.load("tjunction", seed=0, camera=False, max_steps=10_000, terminate_on=(), num_npcs=30)
    phys = env.physics
    sensor = phys.collisions
    ref = {"impulse": np.zeros(2), "party": np.zeros(2, np.int32), "peak": np.zeros(2)}
    fast_accumulate = sensor.accumulate

    def both(model, data):
        fast_accumulate(model, data)
        _reference_accumulate(sensor, model, data, ref["impulse"], ref["party"], ref["peak"])

    sensor.accumulate = both
    original_clear = sensor.clear

    def clear():
        original_clear()
        for v in ref.values():
            v[:] = 0

    sensor.clear = clear
    env.reset()
    hits = 0
    for _ in range(400):  # full throttle, slight right steer: into kerbs, props and traffic
        ts = env.step(np.array([[0.3, 1.0], [0.3, 1.0]]))
        if ts.last():
            env.reset()
            continue
        np.testing.assert_array_equal(sensor.impulse, ref["impulse"])
        np.testing.assert_array_equal(sensor.party, ref["party"])
        hits += int((sensor.impulse > 0).any())
    assert hits > 0
    env.close()


@pytest.fixture(scope="module")
def frames():
    env = envs.load("tjunction", seed=1, max_steps=10_000, terminate_on=())
    out, nav = [], []
    for ts in _drive(env, 120, 5):
        for v in ("v1", "v2"):
            out.append(ts.observation[f"{v}/segmentation"])
            nav.append(ts.observation[f"{v}/nav"])
    env.close()
    return np.stack(out), np.stack(nav).astype(np.float32)


def test_encoder_options_agree_with_the_exact_encoder(frames):
    torch = pytest.importorskip("torch")
    from crrl_mj.perception import Encoder, FrozenEncoder, VAEConfig
    from crrl_mj.train import artifacts
    from crrl_mj.train.policy import DrivingPolicy, ObservationEncoder

    seg, nav = frames
    path = artifacts.shipped_encoder_path(check=False)
    base = path if path.is_file() else FrozenEncoder(Encoder(VAEConfig()))
    exact = ObservationEncoder(base, precision="fp32", channels_last=False)
    z = exact.latents(seg).numpy()
    cl = ObservationEncoder(base, precision="fp32", channels_last=True).latents(seg).numpy()
    q = ObservationEncoder(base, precision="int8", channels_last=True)
    zq = q.latents(seg).numpy()
    zb = ObservationEncoder(base, precision="bf16").latents(seg).numpy()
    # bf16 (documented: relative error ~4e-3)
    assert 0.0 < np.linalg.norm(zb - z) / np.linalg.norm(z) <= 0.02
    # channels-last: float rounding only
    assert np.abs(cl - z).max() <= 1e-4 * max(1.0, np.abs(z).max())
    # int8 (documented: relative error ~2.5 %, max |err| ~0.12, driver actions within ~0.012)
    rel = np.linalg.norm(zq - z) / np.linalg.norm(z)
    assert 0.0 < rel <= 0.06
    assert np.abs(zq - z).max() <= 0.3 * max(1.0, np.abs(z).max())
    drv = artifacts.shipped_driver_path(check=False)
    if path.is_file() and drv.is_file():
        policy = DrivingPolicy.load(drv, exact)
        navt = torch.from_numpy(nav)
        a = policy.act_obs(torch.cat([torch.from_numpy(z), navt], 1)).numpy()
        aq = policy.act_obs(torch.cat([torch.from_numpy(zq), navt], 1)).numpy()
        assert np.abs(np.clip(aq, -1, 1) - np.clip(a, -1, 1)).max() <= 0.05
    assert q.options == {"precision": "int8", "channels_last": True}
    # the full observation keeps its layout
    obs = q(seg[:2], nav[:2])
    assert tuple(obs.shape) == (2, 100)


_CPUINFO = "processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma {}\nbogomips\t: 4000\n"


def test_auto_precision_picks_mixed_only_on_a_cpu_with_native_bf16(monkeypatch):
    """``auto`` (the default): ``mixed`` where bfloat16 is native (AVX-512 BF16 or AMX), else
    ``int8fc`` (its bf16 convolutions are emulated elsewhere: 3.7x slower than fp32 on AVX2)."""
    pytest.importorskip("torch")
    from crrl_mj.train import policy

    assert policy.cpu_has_native_bf16(_CPUINFO.format("avx512f avx512_bf16"))
    assert policy.cpu_has_native_bf16(_CPUINFO.format("amx_tile amx_bf16"))
    assert not policy.cpu_has_native_bf16(_CPUINFO.format("avx512f avx512bw"))
    assert not policy.cpu_has_native_bf16("")
    assert policy.auto_precision(_CPUINFO.format("avx512_bf16"), ["none", "qnnpack"]) == "mixed"
    assert policy.auto_precision(_CPUINFO.format(""), ["none", "onednn", "x86", "fbgemm"]) == "int8fc"
    assert policy.auto_precision(_CPUINFO.format(""), ["none", "qnnpack"]) == "fp32"  # e.g. aarch64
    monkeypatch.delenv("CRRL_ENCODER_PRECISION", raising=False)
    real_auto = policy.auto_precision
    monkeypatch.setattr(policy, "auto_precision", lambda cpuinfo=None, engines=None: "mixed")
    assert policy.resolve_precision() == "mixed"
    assert policy.resolve_precision("auto") == "mixed"
    monkeypatch.setattr(policy, "auto_precision", lambda cpuinfo=None, engines=None: "int8fc")
    assert policy.resolve_precision() == "int8fc"
    assert policy.resolve_precision("fp32") == "fp32"  # an explicit path is never replaced
    monkeypatch.setenv("CRRL_ENCODER_PRECISION", "auto")
    assert policy.resolve_precision() == "int8fc"
    # an encoder built with no option runs what auto resolves to on this machine, never "auto"
    from crrl_mj.perception import Encoder, FrozenEncoder, VAEConfig

    monkeypatch.setattr(policy, "auto_precision", real_auto)
    monkeypatch.delenv("CRRL_ENCODER_PRECISION", raising=False)
    built = policy.ObservationEncoder(FrozenEncoder(Encoder(VAEConfig())))
    assert built.options["precision"] == real_auto() != "auto"


def _needs_fbgemm():
    torch = pytest.importorskip("torch")
    if not {"fbgemm", "x86"} & set(torch.backends.quantized.supported_engines):
        pytest.skip("int8fc needs torch's x86 int8 engine (fbgemm)")


def _check_approximate_encoder(frames, precision: str, rel_bound: tuple[float, float], action_bound: float):
    """An approximate encoder path against the exact one on rendered frames: relative latent
    error within ``rel_bound`` (shipped encoder, random weights), a frame's latent independent
    of its batch, deterministic, the shipped driver's actions within ``action_bound``.
    Returns (encoder source, exact latents, this path's latents)."""
    torch = pytest.importorskip("torch")
    from crrl_mj.perception import Encoder, FrozenEncoder, VAEConfig
    from crrl_mj.train import artifacts
    from crrl_mj.train.policy import DrivingPolicy, ObservationEncoder

    seg, nav = frames
    path = artifacts.shipped_encoder_path(check=False)
    shipped = path.is_file()
    base = path if shipped else FrozenEncoder(Encoder(VAEConfig()))
    exact = ObservationEncoder(base, precision="fp32", channels_last=False)
    enc = ObservationEncoder(base, precision=precision)
    assert enc.options == {"precision": precision, "channels_last": True}
    z, zq = exact.latents(seg).numpy(), enc.latents(seg).numpy()
    rel = np.linalg.norm(zq - z) / np.linalg.norm(z)
    assert 0.0 < rel <= rel_bound[0 if shipped else 1]
    one_by_one = np.concatenate([enc.latents(seg[i:i + 1]).numpy() for i in range(6)])
    np.testing.assert_allclose(one_by_one, zq[:6], rtol=0, atol=1e-4 * max(1.0, np.abs(z).max()))
    np.testing.assert_array_equal(enc.latents(seg).numpy(), zq)
    drv = artifacts.shipped_driver_path(check=False)
    if shipped and drv.is_file():
        policy = DrivingPolicy.load(drv, exact)
        navt = torch.from_numpy(nav)
        a = policy.act_obs(torch.cat([torch.from_numpy(z), navt], 1)).numpy()
        aq = policy.act_obs(torch.cat([torch.from_numpy(zq), navt], 1)).numpy()
        assert np.abs(np.clip(aq, -1, 1) - np.clip(a, -1, 1)).max() <= action_bound
    assert tuple(enc(seg[:3], nav[:3]).shape) == (3, 100)
    return base, z, zq


def test_int8fc_encoder_agrees_with_the_exact_encoder_and_ignores_its_batch(frames):
    """``int8fc`` (``auto`` without native bf16): documented relative latent error 1.2e-2, the
    shipped driver's actions within 0.016; a frame's latent does not depend on its batch."""
    _needs_fbgemm()
    _check_approximate_encoder(frames, "int8fc", (0.03, 0.06), 0.04)


def test_int8fc_one_gemm_equals_one_fbgemm_call_per_frame():
    """int8fc quantises each frame's activations on its own but runs all frames through one
    GEMM (the padding-row construction of ``Int8LinearEncoder.linear_int8``): the result equals
    fbgemm's dynamic int8 Linear called on each frame alone."""
    _needs_fbgemm()
    torch = pytest.importorskip("torch")
    from crrl_mj.perception import Encoder, FrozenEncoder, VAEConfig
    from crrl_mj.train.policy import ObservationEncoder

    torch.manual_seed(0)
    enc = ObservationEncoder(FrozenEncoder(Encoder(VAEConfig())), precision="int8fc").fused
    # activations like the convolutions' (LeakyReLU outputs), rows of different ranges
    h = torch.nn.functional.leaky_relu(torch.randn(5, 9216) * torch.tensor([[0.5], [1.0], [3.0], [0.1], [8.0]]), 0.01)
    got = enc.linear_int8(h)
    ref = torch.cat([torch.ops.quantized.linear_dynamic(h[i:i + 1], enc._packed, True) for i in range(5)]) + enc.fc_bias
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5 * float(ref.abs().max()))
    torch.testing.assert_close(enc.linear_int8(h[2:3]), got[2:3], rtol=0, atol=1e-6 * float(ref.abs().max()))
    # and it is an approximation of the float Linear, not a copy of it
    exact = h @ enc._packed.unpack()[0].dequantize().T + enc.fc_bias
    rel = float((got - exact).norm() / exact.norm())
    assert 1e-4 < rel < 0.05


def test_mixed_precision_encoder_agrees_with_the_exact_encoder(frames, monkeypatch):
    """The ``mixed`` path (``auto`` on CPUs with native bf16): documented relative
    latent error 3.2e-3, the shipped driver's actions within 0.0051; a frame's latent does not
    depend on its batch (weight-only int8: no per-batch activation scale); fp32 is exact."""
    from crrl_mj.train.policy import ObservationEncoder, cpu_has_native_bf16

    monkeypatch.delenv("CRRL_ENCODER_PRECISION", raising=False)
    monkeypatch.delenv("CRRL_ENCODER_CHANNELS_LAST", raising=False)
    base, z, zm = _check_approximate_encoder(frames, "mixed", (0.01, 0.03), 0.02)
    seg, _ = frames
    # the NCHW input layout gives the same numbers to float rounding where bf16 is native; where
    # oneDNN emulates bf16 (AVX2) the two layouts round differently (seen: up to 9.5e-4)
    layout_tol = 1e-4 if cpu_has_native_bf16() else 3e-3
    np.testing.assert_allclose(ObservationEncoder(base, precision="mixed", channels_last=False).latents(seg).numpy(), zm,
                               rtol=0, atol=layout_tol * max(1.0, np.abs(z).max()))
    # the flag that returns the exact path
    monkeypatch.setenv("CRRL_ENCODER_PRECISION", "fp32")
    monkeypatch.setenv("CRRL_ENCODER_CHANNELS_LAST", "0")
    np.testing.assert_array_equal(ObservationEncoder(base).latents(seg).numpy(), z)


def test_encoder_flags_from_the_environment(monkeypatch):
    pytest.importorskip("torch")
    from crrl_mj.perception import Encoder, FrozenEncoder, VAEConfig
    from crrl_mj.train.policy import ObservationEncoder

    enc = FrozenEncoder(Encoder(VAEConfig()))
    monkeypatch.setenv("CRRL_ENCODER_PRECISION", "int8")
    monkeypatch.setenv("CRRL_ENCODER_CHANNELS_LAST", "0")
    assert ObservationEncoder(enc).options == {"precision": "int8", "channels_last": False}
    monkeypatch.setenv("CRRL_ENCODER_PRECISION", "fp8")
    with pytest.raises(ValueError, match="unknown encoder precision 'fp8'"):
        ObservationEncoder(enc)
    monkeypatch.setenv("CRRL_ENCODER_PRECISION", "fp32")
    monkeypatch.setenv("CRRL_ENCODER_CHANNELS_LAST", "yes")
    with pytest.raises(ValueError, match="CRRL_ENCODER_CHANNELS_LAST must be 0 or 1"):
        ObservationEncoder(enc)


def test_per_step_python_equals_the_numpy_reference_forms():
    """The scalar rewrites of the env step (reward, actuation, read-outs, terminations) give
    bit-identical numbers to the public numpy functions they replace, over a drive with
    random actions mixed in (reversing, coasting, full throttle)."""
    from crrl_mj.assets.roads.lanes import wrap_angle
    from crrl_mj.envs.task import MAX_LANE_DISTANCE_M, TERMINAL_REWARD, pretraining_reward
    from crrl_mj.envs.vehicle import ackermann, powertrain_torque

    env = envs.load("roundabout", seed=2, camera=False, max_steps=10_000, terminate_on=("lane",))
    ts = env.reset()
    phys, task = env.physics, env.task
    fleet, d = phys.fleet, phys.data.ptr
    drivers = pair_drivers(env)
    rng = np.random.default_rng(1)
    failed_seen = 0
    for k in range(300):
        phase = (k // 25) % 3  # lane following, random (reversing, coasting), hard turns off the lane
        if phase == 0:
            a = joint_action(drivers, ts.observation)
        elif phase == 1:
            a = rng.uniform(-1.0, 1.0, (2, 2))
        else:
            a = np.array([[1.0, 1.0], [-1.0, 0.8]])
        ts = env.step(a)
        lane = task._lane
        ref = np.where(task.failed, TERMINAL_REWARD,
                       pretraining_reward(task._speed, lane.lateral_offset_m, lane.heading_error_rad))
        np.testing.assert_array_equal(ts.reward, ref)
        np.testing.assert_array_equal(task.failed, np.abs(lane.lateral_offset_m) > MAX_LANE_DISTANCE_M)
        failed_seen += int(task.failed.any())
        q = fleet.quaternion(d)
        w, x, y, z = q.T
        np.testing.assert_array_equal(fleet.yaw(d), np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
        np.testing.assert_array_equal(fleet.speed_kmh(d), np.linalg.norm(fleet.velocity(d), axis=1) * 3.6)
        fleet.actuate(d)
        left, right = ackermann(fleet.applied[:, 0])
        tau = powertrain_torque(fleet.applied[:, 1], fleet.forward_speed_kmh(d))
        for i, c in enumerate(fleet.cars):
            assert list(d.ctrl[list(c.steer_act)]) == [left[i], right[i]]
            assert set(d.ctrl[list(c.drive_act)].tolist()) == {tau[i]}
        # the lane query: same waypoint choice as the per-point form
        single = phys.lanes.query(fleet.position(d)[0, :2], fleet.yaw(d)[0])
        both = phys.lanes.query(fleet.position(d)[:, :2], fleet.yaw(d))
        assert single.waypoint == both.waypoint[0]
        assert abs(float(wrap_angle(single.heading_error_rad - both.heading_error_rad[0]))) == 0.0
        if ts.last():
            ts = env.reset()
    assert failed_seen > 0, 'no lane failure: the terminal-reward branch was not compared'
    env.close()


def _reference_obstacles(sensor, physics, dt):
    """The obstacle sensor's original form: one ``mj_ray`` per ray, origin and direction built
    one ray at a time (the contract the vectorised fan must reproduce bit for bit)."""
    import mujoco

    from crrl_mj.envs import obstacles as ob

    m, d = physics.model.ptr, physics.data.ptr
    sensor._update_mocap_velocity(d, dt)
    fleet = sensor.fleet
    pos, yaw, vel = fleet.position(d), fleet.yaw(d), fleet.velocity(d)
    out = np.zeros((len(fleet.cars), 2, 3))
    gid = np.zeros(1, dtype=np.int32)
    for k in range(len(fleet.cars)):
        c, s = np.cos(yaw[k]), np.sin(yaw[k])
        body = fleet.cars[k].body_id
        for j, sign in enumerate((1.0, -1.0)):
            best, best_geom, best_dir = ob.RANGE_M, -1, None
            for along, lateral, angle in sensor._rays:
                ox = pos[k, 0] + sign * along * c - lateral * s
                oy = pos[k, 1] + sign * along * s + lateral * c
                h = yaw[k] + (0.0 if sign > 0 else np.pi) + angle
                direction = np.array([np.cos(h), np.sin(h), 0.0])
                dist = mujoco.mj_ray(m, d, np.array([ox, oy, ob.RAY_HEIGHT_M]), direction, ob._GEOMGROUP, 1, body, gid)
                if 0.0 <= dist < best:
                    best, best_geom, best_dir = dist, int(gid[0]), direction
            if best_geom < 0:
                out[k, j] = (ob.RANGE_M, 0.0, ob.NONE)
                continue
            b = sensor._geom_body[best_geom]
            other = sensor._body_ego[b]
            if other >= 0:
                v_obs = vel[other]
            elif sensor._body_mocap[b] >= 0:
                v_obs = sensor._mocap_vel[sensor._body_mocap[b]]
            else:
                v_obs = np.zeros(3)
            out[k, j] = (best, float(np.dot(vel[k] - v_obs, best_dir)), sensor._class[best_geom])
    return out


@pytest.mark.parametrize("scenario", envs.ALL_SCENARIOS)
def test_obstacle_ray_fan_is_bit_identical_to_one_ray_at_a_time(scenario):
    from crrl_mj.envs.obstacles import ObstacleSensor

    env = envs.load(scenario, seed=1, camera=False, max_steps=10_000, terminate_on=())
    ts = env.reset()
    ref = ObstacleSensor(env.physics.model.ptr, env.physics.fleet)
    np.testing.assert_array_equal(_reference_obstacles(ref, env.physics, 0.05),
                                  np.stack([ts.observation[f"{v}/obstacles"] for v in ("v1", "v2")]))
    drivers = pair_drivers(env)
    classes = set()
    rng = np.random.default_rng(0)
    for k in range(500):
        action = joint_action(drivers, ts.observation)
        if k % 50 < 10:  # swerves: yaw angles and ray fans the lane follower alone never makes
            action = np.column_stack([rng.uniform(-1, 1, 2), rng.uniform(0, 1, 2)])
        ts = env.step(action)
        got = np.stack([ts.observation[f"{v}/obstacles"] for v in ("v1", "v2")])
        want = _reference_obstacles(ref, env.physics, 0.05)
        np.testing.assert_array_equal(got, want)
        classes.update(got[..., 2].ravel().tolist())
    assert len(classes) >= 3  # misses and at least two kinds of hit were compared
    env.close()


def _step_path_env(scenario, fast, monkeypatch, **options):
    monkeypatch.setenv("CRRL_STEP_FAST", "1" if fast else "0")
    env = envs.load(scenario, seed=3, camera=False, **options)
    monkeypatch.delenv("CRRL_STEP_FAST")
    return env


@pytest.mark.parametrize("scenario", envs.ALL_SCENARIOS)
def test_step_fast_paths_give_the_reference_observations_and_rewards(scenario, monkeypatch):
    """CRRL_STEP_FAST (default on: mocap velocities only for hit bodies, the egos' read-outs
    shared by after_step, the observation and the sensors) against its reference forms
    (CRRL_STEP_FAST=0): every observation, reward and step type bit for bit over 360 seeded
    steps with swerves, failures, respawns and episode ends."""
    options = dict(max_steps=120, respawn=True)
    fast = _step_path_env(scenario, True, monkeypatch, **options)
    ref = _step_path_env(scenario, False, monkeypatch, **options)
    assert fast.task._fast and not ref.task._fast
    tf, tr = fast.reset(), ref.reset()
    assert fast.task._obstacle_sensor.fast and not ref.task._obstacle_sensor.fast
    drivers = pair_drivers(fast)
    rng = np.random.default_rng(7)
    respawns = 0
    sensor = fast.task._obstacle_sensor
    mocap_hits = []  # the fast path's per-body mocap velocities (a ray hit an NPC or a pedestrian)
    per_body = sensor._mocap_velocity

    def counted(i, dt):
        v = per_body(i, dt)
        mocap_hits.append(bool(np.any(v != 0.0)))
        return v

    sensor._mocap_velocity = counted
    for k in range(360):
        for key, value in tr.observation.items():
            np.testing.assert_array_equal(tf.observation[key], value, err_msg=f"step {k} {key}")
        assert list(tf.observation) == list(tr.observation)
        action = joint_action(drivers, tf.observation)
        if k % 60 >= 50:  # random swerves: yaw angles and ray fans the lane follower never makes
            action = np.column_stack([rng.uniform(-1, 1, 2), rng.uniform(-0.5, 1, 2)])
        elif k % 60 >= 30:  # hard turns off the lane, into kerbs, props and traffic: failures, respawns
            action = np.array([[1.0, 1.0], [-1.0, 1.0]])
        if k == 100:  # a state snapshot round trip (crrl_mj.envs.intervention) keeps the fast sensor right
            from crrl_mj.envs.intervention import _set_state, _state_of

            _set_state(sensor, _state_of(sensor))
        tf, tr = fast.step(action), ref.step(action)
        assert tf.step_type == tr.step_type and tf.discount == tr.discount
        np.testing.assert_array_equal(tf.reward, tr.reward)
        respawns += sum(bool(tf.observation[f"{v}/respawned"]) for v in ("v1", "v2")) if not tf.first() else 0
        if tf.last():
            tf, tr = fast.reset(), ref.reset()
    assert respawns > 0, "no respawn: the read-out invalidation after a respawn was not compared"
    assert sum(mocap_hits) > 0, "no moving mocap body was hit: the per-body velocity was not compared"
    for key, value in tr.observation.items():
        np.testing.assert_array_equal(tf.observation[key], value)
    fast.close()
    ref.close()


def test_step_fast_flag_is_checked(monkeypatch):
    from crrl_mj.envs.sensors import step_fast

    monkeypatch.delenv("CRRL_STEP_FAST", raising=False)  # a benchmark shell may export it
    assert step_fast() is True
    assert step_fast(False) is False
    monkeypatch.setenv("CRRL_STEP_FAST", "0")
    assert step_fast() is False
    monkeypatch.setenv("CRRL_STEP_FAST", "yes")
    with pytest.raises(ValueError, match="CRRL_STEP_FAST must be 0 or 1, got 'yes'"):
        step_fast()


def test_step_fast_paths_survive_a_rewind_to_an_older_snapshot(monkeypatch):
    """The restored-state simulator (crrl_mj.envs.intervention) rewinds 40 steps to a saved
    state and drives on: the fast paths' per-step caches (shared read-outs, mocap history, ray
    buffers) must not carry the later state over the rewind, so fast and reference agree bit
    for bit after it."""
    from crrl_mj.envs.intervention import RestoredStateSimulator

    sims = {}
    for fast in (True, False):
        monkeypatch.setenv("CRRL_STEP_FAST", "1" if fast else "0")
        sims[fast] = RestoredStateSimulator("tjunction", seed=5)
    monkeypatch.delenv("CRRL_STEP_FAST")
    assert sims[True].env.task._fast and not sims[False].env.task._fast
    trace = {True: [], False: []}
    for fast, sim in sims.items():
        for _ in range(100):
            sim._drive()
        snap = sim.snapshot()
        for _ in range(40):
            sim._drive()
        sim.restore(snap)
        for _ in range(30):
            sim._drive()
            trace[fast].append(sim._obs)
    for k, (got, want) in enumerate(zip(trace[True], trace[False], strict=True)):
        for key, value in want.items():
            np.testing.assert_array_equal(got[key], value, err_msg=f"step {k} after the rewind: {key}")
    for sim in sims.values():
        sim.env.close()
