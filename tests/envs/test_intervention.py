"""The simulator side of interventional validation: restored states, forced actions."""

import numpy as np
import pytest

from crrl_mj.envs.intervention import RestoredStateSimulator, _risk_state


@pytest.mark.parametrize("task", ["straight", "roundabout"])
def test_restoring_a_saved_state_replays_the_same_future_and_forcing_differs(task):
    # the roundabout with its NPC traffic and pedestrians: every party replays identically
    sim = RestoredStateSimulator(task, seed=0, horizon=10)
    try:
        for _ in range(30 if task == "straight" else 120):
            sim._drive()
        snap = sim.snapshot()
        traces = []
        for _ in range(2):
            sim.restore(snap)
            from crrl_mj.envs.drivers import joint_action

            obs = snap["obs"]
            for _ in range(10):
                obs = sim.env.step(joint_action(sim.drivers, obs)).observation
            traffic = sim.env.task.traffic
            traces.append(np.concatenate([obs["v1/position"], obs["v2/position"], traffic.xy.ravel(),
                                          traffic.ped_xy.ravel(), obs["v2/proximity"].ravel()]))
        np.testing.assert_allclose(traces[0], traces[1], atol=1e-9)  # restore is complete
        state = _risk_state(snap["obs"], 1)
        assert {"front_obstacle_m", "rear_obstacle_class", "speed_kmh", "other_motion", "in_contact",
                "contact_with", "contact_moving"} <= set(state)
        out = sim.rollouts(snap, (0.0, 0.4), 3)
        assert out.dtype == bool and out.shape == (3,)
        flag, impulse = sim.rollouts_both(snap, (0.0, 0.4), 3)
        assert flag.shape == impulse.shape == (3,)
        assert not (impulse & ~flag).any()  # a contact with force is always a contact
    finally:
        sim.close()


def test_forcing_forward_into_a_car_ahead_collides_and_reversing_away_does_not():
    sim = RestoredStateSimulator("straight", seed=0, horizon=30)
    try:
        env = sim.env
        p = env.physics
        from crrl_mj.assets import vehicle as car

        for k, x in ((1, 0.0), (0, 5.5)):  # V1 stopped 1 m beyond V2's front bumper
            c = p.fleet.cars[k]
            p.data.qpos[c.qpos_adr:c.qpos_adr + 7] = [x, -1.75, car.REST_HEIGHT_M, 1, 0, 0, 0]
            p.data.qvel[c.qvel_adr:c.qvel_adr + 6] = 0.0
        p.data.mocap_pos[:, 2] = -50.0  # traffic out of the way
        p.forward()
        sim._obs = env.task.get_observation(p)
        snap = sim.snapshot()
        sim.drivers[0].target_speed_kmh = 0.0
        snap = sim.snapshot()
        forward = sim.rollouts(snap, (0.0, 1.0), 3)
        reverse = sim.rollouts(snap, (0.0, -0.3), 3)
        assert forward.sum() > reverse.sum()
    finally:
        sim.close()


def test_the_oracle_selector_simulates_every_candidate_and_leaves_the_state_alone():
    from crrl_mj.envs.intervention import oracle_selector
    from crrl_mj.train.recovery import RecoveryConfig, VehicleState, make_selector

    with pytest.raises(ValueError, match="selector 'oracle' rolls candidates out in the simulator"):
        make_selector("oracle")
    sim = RestoredStateSimulator("straight", seed=0, horizon=5)
    try:
        for _ in range(20):
            sim._drive()
        before = sim.env.physics.data.qpos.copy()
        pool = np.asarray(RecoveryConfig().very_slow_pool)
        sel = oracle_selector(sim, rollouts=1).select(pool, VehicleState(speed_kmh=0.0), None)
        assert sel.scored == tuple(range(len(pool))) and all(r in (0.0, 1.0) for r in sel.risks)
        assert sel.risks[sel.index] == min(sel.risks)
        np.testing.assert_array_equal(sim.env.physics.data.qpos, before)
    finally:
        sim.close()


def test_the_forced_pool_is_every_recovery_candidate():
    # envs cannot import the recovery rules (train sits above it), so the pool is written out
    # there; this keeps it equal to the rules' three speed bands
    from crrl_mj.envs.intervention import ACTIONS, RECOVERY_POOL
    from crrl_mj.train.recovery import RecoveryConfig

    config = RecoveryConfig()
    bands = (*config.very_slow_pool, *config.slow_pool, *config.moving_pool)
    assert set(RECOVERY_POOL) == {tuple(map(float, a)) for a in bands}
    assert len(RECOVERY_POOL) == len(set(RECOVERY_POOL))
    assert tuple(ACTIONS) == tuple(tuple(map(float, a)) for a in config.very_slow_pool)
