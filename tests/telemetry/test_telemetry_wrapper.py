"""TelemetryWrapper over a fake two-vehicle dm_env: message counts and field values."""

from __future__ import annotations

import warnings
from pathlib import Path

import dm_env
import numpy as np
import pytest
from telemetry_fakes import (
    METADATA,
    VEHICLES,
    FakeDrivingEnv,
    expected_image,
    expected_position,
    expected_speed,
)

from crrl_mj.telemetry import (
    TelemetryWrapper,
    episode_table,
    iter_messages,
    raw_image_to_array,
    recovery_events,
    summarize,
)

EPISODE_LEN = 5
EPISODES = 3


def _action(step: int) -> np.ndarray:
    return np.array([[0.1 * step, 0.5], [-0.1 * step, -0.5]])


def _run(path: Path, **kwargs) -> FakeDrivingEnv:
    """Three episodes of five steps; the third starts by dm_env auto-reset."""
    fake = FakeDrivingEnv(episode_len=EPISODE_LEN, physics=kwargs.pop("physics", True))
    with TelemetryWrapper(fake, path, METADATA, **kwargs) as env:
        for episode in range(EPISODES):
            timestep = env.reset() if episode < 2 else env.step(_action(0))
            assert timestep.first()
            for step in range(1, EPISODE_LEN + 1):
                if episode == 1 and step == 2:
                    env.annotate("v2", {"recovering": True, "action": [0.9, 0.9]})
                    env.set_reward_terms("v2", {"speed": 0.25})
                    env.log_recovery_event("v2", {"event": "start", "trigger": "stalled"})
                timestep = env.step(_action(step))
            assert timestep.last()
    return fake


def test_message_counts(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    fake = _run(path, image_every=2, scene_every=4)
    assert fake.closed  # closing the wrapper closes the env ...
    summary = summarize(path)
    assert not summary.truncated  # ... and finishes the file
    steps = EPISODES * (EPISODE_LEN + 1)
    images_per_episode = len(range(0, EPISODE_LEN + 1, 2))
    counts = {t: c.message_count for t, c in summary.channels.items()}
    # steps 0 and 4; the recovery start is also a foxglove.Log line (the fake has no MuJoCo
    # model, so no road scene, traffic or camera calibration)
    expected = {"/scene": EPISODES * 2, "/v2/recovery": 1, "/log": 1}
    for v in VEHICLES:
        expected |= {f"/{v}/telemetry": steps, f"/{v}/pose": steps,
                     f"/{v}/reward": EPISODES * EPISODE_LEN,
                     f"/{v}/segmentation": EPISODES * images_per_episode}
    assert counts == expected
    assert summary.episodes == [0, 1, 2]
    assert summary.steps_per_episode == {e: EPISODE_LEN + 1 for e in range(EPISODES)}
    assert summary.metadata["scenario"] == "straight"


def test_field_values(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _run(path)
    table = episode_table(path)
    assert len(table) == EPISODES * (EPISODE_LEN + 1) * 2
    for row in table.itertuples():
        i = VEHICLES.index(row.vehicle)
        e, s = row.episode, row.step
        assert row.speed_kmh == expected_speed(e, s, i)
        assert [row.position_x, row.position_y, row.position_z] == expected_position(e, s, i)
        assert row.velocity_x == pytest.approx(expected_speed(e, s, i) / 3.6)
        assert row.yaw == pytest.approx(0.1 * s)
        assert (row.steer, row.throttle, row.brake) == (0.2, -0.5 if i else 0.5, 0.0)
        assert row.reverse == bool(i)
        assert row.lane_offset_m == pytest.approx(-0.3 * i)
        assert row.stalled_steps == s
        assert row.off_road == (s == 4 and i == 0)
        hit = i == 1 and s == 3
        assert row.collision == hit and row.collision_impulse == (5.0 if hit else 0.0)
        assert row.collision_with == ("pedestrian" if hit else "none")
        assert row.respawned == (s == 0)
        assert row.physics_diverged is False or row.physics_diverged == 0
        assert row.time_s == pytest.approx(1.0 + 0.05 * s)  # the fake's physics clock
        annotated = e == 1 and s == 2 and row.vehicle == "v2"
        assert row.recovering == annotated
        if s == 0:
            assert np.isnan(row.reward) and np.isnan(row.action_steer)
        else:
            assert row.reward == (s if i == 0 else -s)
            wanted = [0.9, 0.9] if annotated else _action(s)[i].tolist()
            assert [row.action_steer, row.action_throttle] == pytest.approx(wanted)


def test_log_times_increase_across_episodes(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _run(path)
    table = episode_table(path, vehicle="v1")
    times = table["log_time_ns"].to_numpy()
    assert np.all(np.diff(times) > 0)
    assert np.diff(times)[:EPISODE_LEN] == pytest.approx(50_000_000, abs=1)


def test_step_count_time_without_physics(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _run(path, physics=False)
    table = episode_table(path, episode=1, vehicle="v2")
    assert table["time_s"].tolist() == pytest.approx([0.05 * s for s in range(EPISODE_LEN + 1)])


def test_images_and_poses(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _run(path)
    images = [(m, t) for _, t, m in iter_messages(path, topics=["/v2/segmentation"])]
    assert len(images) == EPISODES * (EPISODE_LEN + 1)
    np.testing.assert_array_equal(raw_image_to_array(images[7][0]), expected_image(1, 1, 1))
    poses = [m for _, _, m in iter_messages(path, topics=["/v1/pose"])]
    assert poses[3].translation.x == 3.0 and poses[3].child_frame_id == "v1"


def test_rewards_and_recovery_events(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    _run(path)
    rewards = [m for _, _, m in iter_messages(path, topics=["/v2/reward"])]
    assert rewards[0] == {"episode": 0, "step": 1, "reward": -1.0, "terms": {}}
    assert {"episode": 1, "step": 2, "reward": -2.0, "terms": {"speed": 0.25}} in rewards
    events = recovery_events(path)
    assert events[["episode", "step", "vehicle", "event"]].values.tolist() == [[1, 1, "v2", "start"]]


def test_no_images_without_camera_or_when_disabled(tmp_path: Path) -> None:
    fake = FakeDrivingEnv(camera=False)
    with TelemetryWrapper(fake, tmp_path / "a.mcap", METADATA) as env:
        env.reset()
        env.step(_action(1))
    assert "/v1/segmentation" not in summarize(tmp_path / "a.mcap").channels
    with TelemetryWrapper(FakeDrivingEnv(), tmp_path / "b.mcap", METADATA, log_images=False) as env:
        env.reset()
    assert "/v1/segmentation" not in summarize(tmp_path / "b.mcap").channels


def test_delegates_the_environment_api(tmp_path: Path) -> None:
    fake = FakeDrivingEnv()
    env = TelemetryWrapper(fake, tmp_path / "a.mcap", METADATA)
    assert isinstance(env, dm_env.Environment)
    assert env.action_spec() == fake.action_spec()
    assert env.reward_spec().shape == (2,)
    assert set(env.observation_spec()) == set(fake.observation_spec())
    assert env.physics is fake.physics  # other attributes pass through
    timestep = env.reset()
    assert timestep.observation is not None and "v1/nav" in timestep.observation
    env.close()


def test_missing_observation_keys_warn_and_log_null(tmp_path: Path) -> None:
    class Partial(FakeDrivingEnv):
        def _observation(self):
            obs = super()._observation()
            del obs["v1/lane_offset_m"]
            return obs

    path = tmp_path / "a.mcap"
    with TelemetryWrapper(Partial(), path, METADATA) as env:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            env.reset()
            env.step(_action(1))
    assert len(caught) == 1 and "v1/lane_offset_m" in str(caught[0].message)
    table = episode_table(path, vehicle="v1")
    assert table["lane_offset_m"].isna().all()


def test_refuses_an_existing_file(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    path.write_bytes(b"keep me")
    with pytest.raises(FileExistsError):
        TelemetryWrapper(FakeDrivingEnv(), path, METADATA)
    assert path.read_bytes() == b"keep me"
