"""The dm_env contract and the physical behaviour seen through the environment API."""

import numpy as np
import pytest
from absl.testing import absltest  # noqa: F401  (dm_env's mixin is unittest-based)
from dm_env import StepType, test_utils

import crrl_mj.envs as envs
from crrl_mj.envs.sensors import STATIC
from crrl_mj.semantics import PALETTE, SemanticClass


def _env(name="straight", **kw):
    kw.setdefault("camera", False)
    return envs.load(name, seed=kw.pop("seed", 0), **kw)


class _Conformance(test_utils.EnvironmentTestMixin):
    scenario = "straight"

    def make_object_under_test(self):
        return envs.load(self.scenario, seed=0, num_npcs=10, num_pedestrians=4, max_steps=30)


class StraightConformance(_Conformance, absltest.TestCase):
    scenario = "straight"


class RoundaboutConformance(_Conformance, absltest.TestCase):
    scenario = "roundabout"


class TjunctionConformance(_Conformance, absltest.TestCase):
    scenario = "tjunction"


def test_all_scenarios_and_unknown_name():
    assert envs.ALL_SCENARIOS == ("straight", "roundabout", "tjunction")
    with pytest.raises(ValueError, match="straight, roundabout, tjunction"):
        envs.load("highway")


@pytest.mark.parametrize("name", envs.ALL_SCENARIOS)
def test_same_seed_same_trajectory_other_seed_differs(name):
    def rollout(seed):
        env = _env(name, seed=seed)
        env.reset()
        out = []
        rng = np.random.default_rng(1)
        for _ in range(30):
            ts = env.step(rng.uniform(-1, 1, (2, 2)))
            out.append(np.concatenate([ts.observation["v1/position"], ts.observation["v2/position"],
                                       env.physics.data.mocap_pos.ravel()]))
        return np.array(out)

    a, b, c = rollout(0), rollout(0), rollout(1)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_reset_rerandomises_spawns_and_traffic():
    env = _env()
    p1 = env.reset().observation["v1/position"].copy()
    m1 = env.physics.data.mocap_pos.copy()
    p2 = env.reset().observation["v1/position"].copy()
    assert not np.array_equal(p1, p2)
    assert not np.array_equal(m1, env.physics.data.mocap_pos)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_raises_and_leaves_state_unchanged(bad):
    env = _env()
    env.reset()
    qpos = env.physics.data.qpos.copy()
    action = np.zeros((2, 2))
    action[1, 0] = bad
    with pytest.raises(ValueError, match="finite"):
        env.step(action)
    np.testing.assert_array_equal(qpos, env.physics.data.qpos)


@pytest.mark.parametrize("shape", [(2,), (4,), (2, 3), (1, 2)])
def test_wrong_action_shape_names_the_expected_one(shape):
    env = _env()
    env.reset()
    with pytest.raises(ValueError, match=r"shape \(2, 2\)"):
        env.step(np.zeros(shape))


def test_out_of_range_action_is_clipped():
    def final(action):
        env = _env(num_npcs=0, num_pedestrians=0)
        env.reset()
        for _ in range(5):
            ts = env.step(action)
        return ts.observation["v1/position"]

    big = np.array([[10.0, 10.0], [-10.0, -10.0]])
    np.testing.assert_array_equal(final(big), final(np.clip(big, -1, 1)))


def test_throttle_drives_forward_along_yaw_and_negative_reverses():
    env = _env(num_npcs=0, num_pedestrians=0)
    ts = env.reset()
    start, yaw = ts.observation["v1/position"].copy(), float(ts.observation["v1/yaw"])
    for _ in range(60):
        ts = env.step(np.array([[0.0, 1.0], [0.0, 0.0]]))
    heading = np.array([np.cos(yaw), np.sin(yaw)])
    assert (ts.observation["v1/position"] - start)[:2] @ heading > 10.0
    ts = env.reset()
    start, yaw = ts.observation["v1/position"].copy(), float(ts.observation["v1/yaw"])
    for _ in range(40):
        ts = env.step(np.array([[0.0, -0.3], [0.0, 0.0]]))
    assert (ts.observation["v1/position"] - start)[:2] @ np.array([np.cos(yaw), np.sin(yaw)]) < -0.5
    assert ts.observation["v1/controls"][3] == 1.0  # reverse flag


def test_driving_into_a_pole_reports_a_static_collision_with_impulse():
    env = _env(num_npcs=0, num_pedestrians=0, terminate_on=("collision",))
    env.reset()
    physics = env.physics
    pole = next(i for i in range(physics.model.ngeom) if physics.model.id2name(i, "geom").startswith("pole-"))
    px, py, _ = physics.model.geom_pos[pole]
    car = physics.fleet.cars[0]
    # put V1 6 m in front of the pole, facing it, and drive
    physics.data.qpos[car.qpos_adr:car.qpos_adr + 7] = [px - 6.0, py, 0.543, 1, 0, 0, 0]
    physics.forward()
    for _ in range(100):
        ts = env.step(np.array([[0.0, 1.0], [0.0, 0.0]]))
        if ts.observation["v1/collision_impulse"] > 0:
            break
    assert ts.observation["v1/collision_impulse"] > 100.0
    assert ts.observation["v1/collision_with"] == STATIC
    assert ts.last() and ts.discount == 0.0 and ts.reward[0] == -10.0


def test_steering_off_the_road_sets_off_road_within_a_few_steps():
    env = _env(num_npcs=0, num_pedestrians=0, terminate_on=())
    env.reset()
    steps_until = None
    for k in range(200):
        ts = env.step(np.array([[1.0, 1.0], [0.0, 0.0]]))  # hard right, towards the kerb
        if ts.observation["v1/off_road"]:
            steps_until = k
            break
    assert steps_until is not None and steps_until < 60  # under 3 s from a standstill
    assert abs(ts.observation["v1/lane_offset_m"]) > 2.0 or ts.observation["v1/nav"][3] > 0.6


def test_standing_still_counts_stalled_steps_and_stall_terminates_after_grace():
    env = _env(num_npcs=0, num_pedestrians=0, max_steps=400)
    env.reset()
    for _k in range(1, 11):
        ts = env.step(np.zeros((2, 2)))
    assert ts.observation["v1/stalled_steps"] == 10
    while not ts.last():
        ts = env.step(np.zeros((2, 2)))
    assert ts.discount == 0.0 and ts.observation["v1/stalled_steps"] == 201


def test_physics_divergence_truncates_with_flag_and_reset_recovers():
    env = _env()
    env.reset()
    env.physics.data.qvel[:] = 1e11
    ts = env.step(np.zeros((2, 2)))
    assert ts.step_type == StepType.LAST and ts.discount == 1.0
    assert bool(ts.observation["physics_diverged"])
    ts = env.reset()
    assert not ts.observation["physics_diverged"]
    for _ in range(3):
        ts = env.step(np.zeros((2, 2)))
    assert all(np.isfinite(v).all() for v in ts.observation.values())


def test_implausible_speed_counts_as_a_divergence():
    """A blow-up that MuJoCo does not flag yet (hundreds of km/h after a hard contact)."""
    env = _env()
    env.reset()
    car = env.physics.fleet.cars[1]
    env.physics.data.qvel[car.qvel_adr] = 80.0  # 288 km/h along x, finite
    ts = env.step(np.zeros((2, 2)))
    assert ts.step_type == StepType.LAST and ts.discount == 1.0
    assert bool(ts.observation["physics_diverged"])


def test_respawn_mode_keeps_the_episode_going():
    env = _env(num_npcs=0, num_pedestrians=0, respawn=True, max_steps=400)
    env.reset()
    seen = False
    for _ in range(300):
        ts = env.step(np.zeros((2, 2)))
        seen |= bool(ts.observation["v1/respawned"])
        assert not ts.last() or _ == 299
    assert seen  # the stall after 10 s respawned V1 instead of ending the episode


def test_segmentation_sees_road_ahead_sky_above_and_the_other_car():
    env = envs.load("straight", seed=0, num_npcs=0, num_pedestrians=0)
    obs = env.reset().observation
    img = obs["v1/segmentation"]
    assert img.shape == (80, 160, 3) and img.dtype == np.uint8

    def frac(region, cls):
        return np.mean(np.all(region == PALETTE[cls], axis=-1))

    assert frac(img[-12:, 60:100], SemanticClass.ROAD) > 0.5  # just ahead of the bonnet
    assert frac(img[:8], SemanticClass.SKY) > 0.5
    # put V2 8 m ahead of V1 in its lane: it fills the centre of the image
    physics = env.physics
    v1 = obs["v1/position"]
    yaw = float(obs["v1/yaw"])
    car = physics.fleet.cars[1]
    physics.data.qpos[car.qpos_adr:car.qpos_adr + 7] = [
        v1[0] + 8 * np.cos(yaw), v1[1] + 8 * np.sin(yaw), 0.543, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    physics.forward()
    img = env.step(np.zeros((2, 2))).observation["v1/segmentation"]
    assert frac(img[35:41, 72:88], SemanticClass.VEHICLE) > 0.8
    env.close()


# --------------------------------------------------------------------- one option check in envs.load
@pytest.mark.parametrize(("options", "message"), [
    ({"camera": "no"}, "camera='no': expected a boolean"),
    ({"respawn": "false"}, "respawn='false': expected a boolean"),
    ({"spawn_jitter": 1}, "spawn_jitter=1: expected a boolean"),
    ({"num_npcs": 2.5}, "num_npcs=2.5: expected an integer"),
    ({"num_npcs": True}, "num_npcs=True: expected an integer"),
    ({"num_npcs": -1}, "num_npcs=-1 must be >= 0"),
    ({"num_pedestrians": "3"}, "num_pedestrians='3': expected an integer"),
    ({"max_steps": 0}, "max_steps=0 must be >= 1"),
    ({"terminate_on": "collision"}, "terminate_on='collision': expected a tuple"),
    ({"terminate_on": ("crash",)}, "terminate_on='crash'"),
    ({"seed": -1}, "seed=-1 must be >= 0"),
    ({"seed": 2**40}, "seed=1099511627776 must be >= 0 and <= 4294967295"),
    ({"cameras": False}, "unknown option 'cameras'"),
])
def test_bad_options_are_one_line_errors_before_anything_is_built(options, message):
    with pytest.raises(ValueError) as info:
        envs.load("straight", **options)
    assert message in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("name", envs.ALL_SCENARIOS)
def test_npc_and_pedestrian_capacity_is_an_error_naming_it(name):
    max_npcs, max_peds = envs.capacity(name)
    assert max_npcs >= 30 and max_peds >= 100  # the defaults (and check_options' shortcut) fit every scene
    envs.check_options(name, num_npcs=max_npcs, num_pedestrians=max_peds)
    for options, allowed in (({"num_npcs": 1000}, f"at most {max_npcs} NPC cars"),
                             ({"num_npcs": 10_000}, f"0..{max_npcs}"),
                             ({"num_npcs": max_npcs + 1}, f"0..{max_npcs}"),
                             ({"num_pedestrians": max_peds + 1}, f"at most {max_peds} pedestrians")):
        with pytest.raises(ValueError, match=allowed):
            envs.load(name, **options)


def test_capacity_is_what_traffic_can_place():
    # Asking for the capacity places NPCs up to it and never more (the spawn rule's 12 m).
    from crrl_mj.assets.roads import build_road
    from crrl_mj.envs.traffic import Traffic

    max_npcs, _ = envs.capacity("tjunction")
    world = build_road("tjunction", 0)
    traffic = Traffic(world, 2 * max_npcs, 0)
    traffic.reset(np.random.default_rng(0), world.keep_clear)
    assert 0.6 * max_npcs <= traffic.active.sum() <= max_npcs


def test_numpy_integers_and_lists_are_accepted():
    env = envs.load("straight", seed=np.int64(3), camera=np.bool_(False), num_npcs=np.int32(2),
                    num_pedestrians=0, terminate_on=["collision"], max_steps=np.int64(5))
    try:
        assert env.reset().first()
    finally:
        env.close()


@pytest.mark.parametrize("max_steps", [3, 6, 7])
def test_an_episode_lasts_exactly_max_steps(max_steps):
    """dm_control's float step limit (3 * 0.05 / 0.05 > 3) used to add a step for 3 and 6."""
    env = envs.load("straight", max_steps=max_steps, camera=False, num_npcs=0, num_pedestrians=0)
    ts, n = env.reset(), 0
    while not ts.last():
        ts = env.step(np.array([[0.0, 0.3], [0.0, 0.3]]))
        n += 1
    assert n == max_steps and ts.discount == 1.0  # a truncation, not a failure
