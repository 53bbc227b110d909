"""Foxglove-ready MCAP from a real world: road, lanes, every agent, cameras, logs, wall-clock times."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

import crrl_mj
import crrl_mj.envs as envs
from crrl_mj.telemetry import TelemetryWrapper
from crrl_mj.telemetry.foxglove import LANES_ENTITY, STATIC_ENTITY, TRAFFIC_ENTITY, _quat_to_mat
from crrl_mj.telemetry.reader import iter_messages

META = {"scenario": "tjunction", "seed": 0, "step_limit": 500}
NPCS, PEDS = 5, 3


def _record(path: Path, steps: int = 4) -> tuple[int, int]:
    env = envs.load("tjunction", seed=0, camera=False, num_npcs=NPCS, num_pedestrians=PEDS)
    before = time.time_ns()
    wrapped = TelemetryWrapper(env, path, META, log_images=False)
    wrapped.reset()
    for _ in range(steps):
        wrapped.step(np.array([[0.0, 0.5], [0.0, 0.5]]))
    wrapped.log_recovery_event("v2", {"event": "start", "trigger": "stalled"})
    wrapped.close()
    return before, time.time_ns()


def test_scene_has_road_lanes_and_every_agent(tmp_path):
    path = tmp_path / "run.mcap"
    _record(path)
    entities: dict[str, list] = {}
    for topic, _, message in iter_messages(path):
        if topic == "/scene":
            for entity in message.entities:
                entities.setdefault(entity.id, []).append(entity)
    static = entities[STATIC_ENTITY]
    assert len(static) == 1  # once per episode
    assert len(static[0].triangles) >= 1 and sum(len(t.points) for t in static[0].triangles) >= 300  # road mesh
    assert len(static[0].cubes) > 0  # kerbs, sidewalks, buildings
    assert len(entities[LANES_ENTITY][0].lines) >= 2
    traffic = entities[TRAFFIC_ENTITY]
    assert len(traffic) == 5  # reset step + 4 steps
    last = traffic[-1]
    assert len(last.cubes) == NPCS and len(last.cylinders) == PEDS
    # NPCs drive: their poses change between the first and last update
    first_x = [c.pose.position.x for c in traffic[0].cubes]
    last_x = [c.pose.position.x for c in last.cubes]
    assert any(abs(a - b) > 0.1 for a, b in zip(first_x, last_x, strict=True))
    assert {"v1", "v2"} <= set(entities)  # the egos' frame-locked cubes


def test_camera_calibration_and_optical_frame(tmp_path):
    path = tmp_path / "run.mcap"
    _record(path, steps=1)
    messages = {topic: message for topic, _, message in iter_messages(path)}
    calib = messages["/v2/camera_calibration"]
    assert (calib.width, calib.height) == (160, 80) and calib.frame_id == "v2/camera"
    fx = calib.K[0]
    # 125 deg horizontal field of view (SPEC 1): 80 px / tan(62.5 deg)
    assert abs(2 * np.degrees(np.arctan(80 / fx)) - 125.0) < 0.5
    tf = messages["/v2/camera_transform"]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("v2", "v2/camera")
    rot = np.zeros(9)
    _quat_to_mat([tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z], rot)
    rot = rot.reshape(3, 3)
    assert rot[0, 2] > 0.95  # optical +z looks forward along the car's +x
    assert rot[1, 0] < -0.95  # optical +x is the car's right (-y)
    assert rot[2, 1] < -0.95  # optical +y points down


def test_log_times_are_wall_clock_and_recovery_is_a_log_line(tmp_path):
    path = tmp_path / "run.mcap"
    before, after = _record(path)
    times, logs = [], []
    for topic, t_ns, message in iter_messages(path):
        times.append(t_ns)
        if topic == "/log":
            logs.append(message)
    assert before <= min(times) <= after  # the run's real date, not 1970
    assert len(logs) == 1 and "v2 recovery start" in logs[0].message and "stalled" in logs[0].message


def test_shipped_foxglove_layout_names_logged_topics(tmp_path):
    layout_path = Path(crrl_mj.__file__).parent / "telemetry" / "foxglove_layout.json"
    layout = json.loads(layout_path.read_text())
    path = tmp_path / "run.mcap"
    env = envs.load("tjunction", seed=0, num_npcs=2, num_pedestrians=1)
    wrapped = TelemetryWrapper(env, path, META, log_images=True)
    wrapped.reset()
    wrapped.step(np.zeros((2, 2)))
    wrapped.log_recovery_event("v2", {"event": "start", "trigger": "stalled"})
    wrapped.close()
    logged = {topic for topic, _, _ in iter_messages(path)}
    named = set()
    for config in layout["configById"].values():
        for key in ("imageTopic", "calibrationTopic"):
            if key in config.get("imageMode", {}):
                named.add(config["imageMode"][key])
        named |= set(config.get("topics", {}))
        named |= {p["value"].split(".")[0] for p in config.get("paths", [])}
        for key in ("topicToRender", "topicPath"):
            if key in config:
                named.add(config[key])
    assert named and named <= logged, sorted(named - logged)
