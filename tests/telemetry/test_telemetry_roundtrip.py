"""Writer -> reader round trips: every channel type, summaries, tables and metadata."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from telemetry_fakes import METADATA

from crrl_mj.telemetry import (
    McapRunWriter,
    NonFiniteValueWarning,
    episode_table,
    iter_messages,
    raw_image_to_array,
    read_metadata,
    recovery_events,
    summarize,
)

STEP_NS = 50_000_000


def _telemetry(episode: int, step: int, vehicle: str) -> dict:
    return {
        "episode": episode, "step": step, "time_s": step * 0.05, "vehicle": vehicle,
        "speed_kmh": np.float64(3.0 * step), "position": np.array([step, 1.0, 0.5]),
        "velocity": [0.1, 0.2, 0.3], "yaw": np.float32(0.5), "steer": 0.1, "throttle": 0.9,
        "brake": 0.0, "reverse": np.bool_(False), "lane_offset_m": -0.2,
        "heading_error_rad": 0.01, "off_road": False, "collision": step == 2,
        "collision_impulse": 4.0 if step == 2 else 0.0,
        "collision_with": "vehicle" if step == 2 else "none", "stalled_steps": np.int32(0),
        "reward": None if step == 0 else 1.5, "respawned": step == 0, "recovering": False,
        "action": None if step == 0 else [0.1, 0.9], "physics_diverged": False,
    }


@pytest.fixture()
def full_file(tmp_path: Path) -> Path:
    """Two episodes x 3 steps x 2 vehicles of every channel, plus events and metrics."""
    path = tmp_path / "run.mcap"
    t = 0
    with McapRunWriter(path, METADATA, chunk_size=4096) as writer:
        for episode in range(2):
            for step in range(3):
                for i, v in enumerate(("v1", "v2")):
                    writer.log_telemetry(v, _telemetry(episode, step, v), t)
                    image = np.full((80, 160, 3), step, np.uint8)
                    image[0, 0] = (i, episode, 255)
                    writer.log_image(v, image, t)
                    writer.log_pose(v, [step, i, 0.0], math.pi / 2, t)
                    writer.log_reward(
                        v, {"episode": episode, "step": step, "reward": 1.0,
                            "terms": {"speed": 0.7, "lane": 0.3}}, t)
                writer.log_scene(("v1", "v2"), t)
                t += STEP_NS
        writer.log_recovery_event("v2", {
            "episode": 1, "step": 2, "event": "start", "trigger": "stalled",
            "pool": [[0.0, -1.0], [0.5, -1.0]], "candidates": [[0.0, -1.0]], "risks": [0.1],
            "chosen": [0.0, -1.0], "outcome": None, "duration_steps": None}, t)
        writer.log_recovery_event("v2", {
            "episode": 1, "step": 2, "event": "end", "trigger": "stalled", "pool": [],
            "candidates": [], "risks": [], "chosen": None, "outcome": "success",
            "duration_steps": 4}, t)
        writer.log_metrics({"iteration": 3, "loss": np.float32(0.25)}, t)
    return path


def test_every_channel_round_trips(full_file: Path) -> None:
    by_topic: dict[str, list] = {}
    for topic, log_time, message in iter_messages(full_file):
        by_topic.setdefault(topic, []).append((log_time, message))

    log_time, first = by_topic["/v1/telemetry"][0]
    assert log_time == 0
    assert first == json.loads(json.dumps(first))  # plain JSON types, numpy converted
    assert first["speed_kmh"] == 0.0 and first["position"] == [0.0, 1.0, 0.5]
    assert first["yaw"] == 0.5 and first["reverse"] is False and first["stalled_steps"] == 0
    assert first["reward"] is None and first["action"] is None and first["respawned"] is True

    _, image_msg = by_topic["/v2/segmentation"][4]  # episode 1, step 1
    image = raw_image_to_array(image_msg)
    assert image.shape == (80, 160, 3) and image.dtype == np.uint8
    assert image_msg.encoding == "rgb8" and image_msg.step == 160 * 3
    assert tuple(image[0, 0]) == (1, 1, 255) and image[5, 5, 0] == 1

    _, pose = by_topic["/v2/pose"][2]
    assert (pose.parent_frame_id, pose.child_frame_id) == ("world", "v2")
    assert (pose.translation.x, pose.translation.y) == (2.0, 1.0)
    assert pose.rotation.z == pytest.approx(math.sin(math.pi / 4))
    assert pose.timestamp.ToNanoseconds() == 2 * STEP_NS

    _, scene = by_topic["/scene"][1]
    assert [e.id for e in scene.entities] == ["v1", "v2"]
    entity = scene.entities[1]
    assert entity.frame_id == "v2" and entity.frame_locked  # follows the /v2/pose frame
    cube = entity.cubes[0]
    assert cube.pose.orientation.w == 1.0 and cube.size.x > cube.size.y > 0

    _, reward = by_topic["/v1/reward"][0]
    assert reward["terms"] == {"speed": 0.7, "lane": 0.3}
    events = [m for _, m in by_topic["/v2/recovery"]]
    assert [e["event"] for e in events] == ["start", "end"]
    assert events[0]["pool"] == [[0.0, -1.0], [0.5, -1.0]] and events[1]["outcome"] == "success"
    assert by_topic["/train/metrics"][0][1] == {"iteration": 3, "loss": 0.25}


def test_topics_filter(full_file: Path) -> None:
    topics = {t for t, _, _ in iter_messages(full_file, topics=["/v1/pose", "/scene"])}
    assert topics == {"/v1/pose", "/scene"}


def test_summary_counts_episodes_and_metadata(full_file: Path) -> None:
    summary = summarize(full_file)
    assert not summary.truncated
    counts = {t: c.message_count for t, c in summary.channels.items()}
    assert counts == {
        "/scene": 6, "/train/metrics": 1,
        **{f"/{v}/{k}": 6 for v in ("v1", "v2") for k in ("telemetry", "segmentation", "pose", "reward")},
        "/v2/recovery": 2,
    }
    assert summary.channels["/v1/segmentation"].schema_name == "foxglove.RawImage"
    assert summary.channels["/v1/pose"].schema_name == "foxglove.FrameTransform"
    assert summary.channels["/scene"].schema_name == "foxglove.SceneUpdate"
    assert summary.channels["/v1/telemetry"].schema_name == "crrl_mj.Telemetry"
    assert summary.channels["/v1/telemetry"].message_encoding == "json"
    assert summary.message_count == sum(counts.values())
    assert summary.episodes == [0, 1] and summary.steps_per_episode == {0: 3, 1: 3}
    assert summary.vehicles == ["v1", "v2"]
    assert summary.duration_s == pytest.approx(6 * STEP_NS / 1e9)
    assert summary.chunk_count > 1  # 4 KiB chunks
    assert summary.metadata["scenario"] == "straight"
    assert summary.metadata["seed"] == "7" and summary.metadata["step_limit"] == "5"
    assert json.loads(summary.metadata["config"]) == {"lr": 3e-4}
    assert summary.metadata["git_rev"]


def test_read_metadata_is_the_run_record(full_file: Path) -> None:
    meta = read_metadata(full_file)
    assert set(meta) == {"scenario", "seed", "step_limit", "config", "git_rev"}
    assert all(isinstance(v, str) for v in meta.values())
    assert read_metadata(full_file, name="absent") == {}


def test_episode_table_long_format(full_file: Path) -> None:
    table = episode_table(full_file)
    assert len(table) == 12
    assert list(table.columns[:5]) == ["episode", "step", "vehicle", "time_s", "log_time_ns"]
    assert list(table[["episode", "step", "vehicle"]].itertuples(index=False, name=None)) == [
        (e, s, v) for e in range(2) for s in range(3) for v in ("v1", "v2")
    ]
    for col in ("position_x", "position_y", "position_z", "velocity_z",
                "action_steer", "action_throttle"):
        assert col in table.columns
    assert "position" not in table.columns
    assert table["position_x"].tolist() == [float(s) for _ in range(2) for s in range(3) for _ in range(2)]
    first = table.iloc[0]
    assert math.isnan(first["action_steer"]) and pd.isna(first["reward"])
    assert table.iloc[2]["action_throttle"] == 0.9
    assert table.loc[table["collision"], "collision_with"].unique().tolist() == ["vehicle"]


def test_episode_table_filters(full_file: Path) -> None:
    one = episode_table(full_file, episode=1, vehicle="v2")
    assert one["episode"].unique().tolist() == [1] and one["vehicle"].unique().tolist() == ["v2"]
    assert one["step"].tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match=r"episode 9 .*available: 0-1"):
        episode_table(full_file, episode=9)
    with pytest.raises(ValueError, match="vehicle 'v3'.*v1, v2"):
        episode_table(full_file, vehicle="v3")


def test_recovery_events_table(full_file: Path) -> None:
    events = recovery_events(full_file)
    assert events["event"].tolist() == ["start", "end"]
    assert events["vehicle"].unique().tolist() == ["v2"]
    assert events.iloc[0]["chosen"] == [0.0, -1.0] and events.iloc[1]["duration_steps"] == 4


def test_nan_and_inf_are_written_as_null_with_one_warning(tmp_path: Path) -> None:
    path = tmp_path / "nan.mcap"
    with McapRunWriter(path, METADATA) as writer, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for step in range(3):
            writer.log_telemetry("v1", {"episode": 0, "step": step, "yaw": float("nan"),
                                        "position": np.array([1.0, np.inf, 2.0])}, step)
    assert [w.category for w in caught] == [NonFiniteValueWarning]
    records = [m for _, _, m in iter_messages(path)]
    assert records[0]["yaw"] is None and records[0]["position"] == [1.0, None, 2.0]


def test_unencodable_value_is_a_type_error(tmp_path: Path) -> None:
    with McapRunWriter(tmp_path / "bad.mcap", METADATA) as writer:
        with pytest.raises(TypeError, match="object"):
            writer.log_telemetry("v1", {"episode": 0, "step": 0, "x": object()}, 0)


def test_refuses_to_overwrite(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    McapRunWriter(path, METADATA).close()
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="overwrite=True") as info:
        McapRunWriter(path, METADATA)
    assert info.value.filename == str(path)
    assert path.read_bytes() == before
    with McapRunWriter(path, {**METADATA, "scenario": "tjunction"}, overwrite=True):
        pass
    assert read_metadata(path)["scenario"] == "tjunction"


def test_constructor_validation(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="step_limit"):
        McapRunWriter(tmp_path / "a.mcap", {"scenario": "straight", "seed": 0})
    with pytest.raises(ValueError, match="compression"):
        McapRunWriter(tmp_path / "b.mcap", METADATA, compression="gzip")
    with pytest.raises(ValueError, match="JSON"):
        McapRunWriter(tmp_path / "c.mcap", {**METADATA, "config": "not json"})
    assert not any(tmp_path.iterdir())  # nothing created on a refused config


def test_bad_calls_are_clear_errors(tmp_path: Path) -> None:
    writer = McapRunWriter(tmp_path / "a.mcap", METADATA)
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        writer.log_image("v1", np.zeros((80, 160), np.uint8), 0)
    with pytest.raises(ValueError, match="vehicle"):
        writer.log_pose("v/1", [0, 0, 0], 0.0, 0)
    with pytest.raises(ValueError, match="iteration"):
        writer.log_metrics({"loss": 1.0}, 0)
    writer.close()
    writer.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        writer.log_telemetry("v1", {"episode": 0, "step": 0}, 0)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_compressions_read_back(tmp_path: Path, compression: str) -> None:
    path = tmp_path / f"{compression}.mcap"
    with McapRunWriter(path, METADATA, compression=compression, chunk_size=512) as writer:
        for step in range(20):
            writer.log_telemetry("v1", _telemetry(0, step, "v1"), step)
    assert [m["step"] for _, _, m in iter_messages(path)] == list(range(20))


def test_summary_section_answers_like_the_full_scan(full_file: Path) -> None:
    """`inspect`'s fast path (summary section + the writer's index) gives the full scan's
    answer field for field on a complete file."""
    from crrl_mj.telemetry.reader import _summary_from_index

    assert _summary_from_index(full_file) is not None  # the fast path answered, no fallback
    assert summarize(full_file, from_summary=True) == summarize(full_file)


def test_summary_section_is_not_trusted_when_the_data_is_damaged(full_file: Path) -> None:
    """A flipped byte inside a chunk fails the data-section CRC, so the fast path falls back to
    the full scan, which names the damage instead of answering from the intact summary."""
    from crrl_mj.telemetry import TelemetryFileError

    data = bytearray(full_file.read_bytes())
    data[len(data) // 3] ^= 0xFF
    full_file.write_bytes(bytes(data))
    with pytest.raises(TelemetryFileError):
        summarize(full_file, from_summary=True)
    assert summarize(full_file, from_summary=True, recover=True).damage


def test_summary_section_of_a_cut_short_file_falls_back(full_file: Path) -> None:
    data = full_file.read_bytes()
    full_file.write_bytes(data[: len(data) // 2])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fast = summarize(full_file, from_summary=True)
        slow = summarize(full_file)
    assert fast.truncated and fast == slow
