"""Topic names and JSON schemas of the MCAP telemetry channels (docs/CONTRACTS.md).

Kept in one module so the writer, the reader and the wrapper never repeat a topic string.
The JSON schemas are what Foxglove shows for the channel; the reader does not validate
messages against them (the chunk CRCs already guarantee the bytes are what was written).
"""

from __future__ import annotations

import json
import re
from typing import Any

VEHICLES: tuple[str, ...] = ("v1", "v2")
"""Ego vehicle names, in the row order of the environment's (2, 2) action."""

WORLD_FRAME = "world"
SCENE_TOPIC = "/scene"
LOG_TOPIC = "/log"
"""foxglove.Log lines (recovery starts/ends) for Foxglove's Log panel."""
METRICS_TOPIC = "/train/metrics"
RUN_METADATA_NAME = "run"
INDEX_METADATA_NAME = "crrl_mj.index"
"""Metadata record the writer adds at close: episodes, steps per episode and vehicles of the
``/{v}/telemetry`` channels, so ``inspect`` can answer from the summary section."""
RUN_METADATA_REQUIRED = ("scenario", "seed", "step_limit")
"""Keys the caller must give; ``config`` defaults to ``"{}"`` and ``git_rev`` is detected."""

COLLISION_WITH_NAMES: tuple[str, ...] = ("none", "vehicle", "pedestrian", "static")
"""``{v}/collision_with`` observation code -> telemetry string, by index."""

OBSTACLE_CLASS_NAMES: tuple[str, ...] = ("none", "vehicle", "pedestrian", "static", "wall")
"""Class index of ``{v}/obstacles`` (``crrl_mj.envs.obstacles.OBSTACLE_CLASSES``) -> telemetry string."""

_VEHICLE_RE = re.compile(r"^[A-Za-z0-9_]+$")


def check_vehicle(vehicle: str) -> str:
    """Return ``vehicle`` if it can be a topic segment, else raise ValueError."""
    if vehicle in VEHICLES:  # the per-step fast path
        return vehicle
    if not isinstance(vehicle, str) or not _VEHICLE_RE.match(vehicle):
        raise ValueError(f"vehicle name must match [A-Za-z0-9_]+ (e.g. 'v1'), got {vehicle!r}")
    return vehicle


def telemetry_topic(vehicle: str) -> str:
    """``/{v}/telemetry``: one JSON record per control step."""
    return f"/{vehicle}/telemetry"


def segmentation_topic(vehicle: str) -> str:
    """``/{v}/segmentation``: foxglove.RawImage, rgb8."""
    return f"/{vehicle}/segmentation"


def pose_topic(vehicle: str) -> str:
    """``/{v}/pose``: foxglove.FrameTransform world -> vehicle."""
    return f"/{vehicle}/pose"


def camera_calibration_topic(vehicle: str) -> str:
    """``/{v}/camera_calibration``: foxglove.CameraCalibration of the segmentation camera."""
    return f"/{vehicle}/camera_calibration"


def camera_transform_topic(vehicle: str) -> str:
    """``/{v}/camera_transform``: foxglove.FrameTransform car -> camera optical frame."""
    return f"/{vehicle}/camera_transform"


def recovery_topic(vehicle: str) -> str:
    """``/{v}/recovery``: JSON recovery events."""
    return f"/{vehicle}/recovery"


def reward_topic(vehicle: str) -> str:
    """``/{v}/reward``: JSON reward with its terms."""
    return f"/{vehicle}/reward"


def split_vehicle_topic(topic: str) -> tuple[str, str] | None:
    """``"/v1/telemetry"`` -> ``("v1", "telemetry")``; None for non per-vehicle topics."""
    parts = topic.split("/")
    if len(parts) == 3 and parts[0] == "" and parts[1] != "train" and _VEHICLE_RE.match(parts[1]):
        return parts[1], parts[2]
    return None


_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_INT = {"type": "integer"}
_BOOL = {"type": "boolean"}


def _vec(n: int, item: dict[str, Any] = _NUM) -> dict[str, Any]:
    return {"type": "array", "items": item, "minItems": n, "maxItems": n}


TELEMETRY_SCHEMA: dict[str, Any] = {
    "title": "crrl_mj.Telemetry",
    "description": "One control step of one ego vehicle (docs/CONTRACTS.md). "
    "Non-finite numbers are written as null.",
    "type": "object",
    "properties": {
        "episode": _INT,
        "step": _INT,
        "time_s": {"type": "number", "description": "physics time since the episode's reset, s"},
        "vehicle": {"type": "string"},
        "speed_kmh": _NUM_OR_NULL,
        "position": _vec(3, _NUM_OR_NULL),
        "velocity": _vec(3, _NUM_OR_NULL),
        "yaw": _NUM_OR_NULL,
        "steer": _NUM_OR_NULL,
        "throttle": _NUM_OR_NULL,
        "brake": _NUM_OR_NULL,
        "reverse": _BOOL,
        "lane_offset_m": _NUM_OR_NULL,
        "heading_error_rad": _NUM_OR_NULL,
        "off_road": _BOOL,
        "collision": _BOOL,
        "collision_impulse": _NUM_OR_NULL,
        "collision_with": {"type": "string", "enum": list(COLLISION_WITH_NAMES)},
        "stalled_steps": _INT,
        "reward": {**_NUM_OR_NULL, "description": "null on the reset step"},
        "respawned": _BOOL,
        "recovering": _BOOL,
        "action": {
            "type": ["array", "null"],
            "items": _NUM_OR_NULL,
            "description": "[steer, throttle] the policy asked for; null on the reset step",
        },
        "physics_diverged": _BOOL,
        # nearest obstacle in the ego's path ahead / behind (crrl_mj.envs.obstacles)
        **{f"{d}_obstacle_{k}": t for d in ("front", "rear") for k, t in (
            ("m", {**_NUM_OR_NULL, "description": f"gap from the {d} bumper to the nearest obstacle, m (20 = none)"}),
            ("closing_mps", {**_NUM_OR_NULL, "description": "positive when the gap shrinks, m/s"}),
            ("class", {"type": "string", "enum": list(OBSTACLE_CLASS_NAMES)}),
        )},
        # nearest party beside the front / rear half of the footprint (crrl_mj.envs.proximity)
        **{f"{d}_near_{k}": t for d in ("front", "rear") for k, t in (
            ("m", {**_NUM_OR_NULL, "description": f"gap from the {d} half of the footprint to the nearest "
                                                  "party within 3 m, m (20 = none or the car at >= 10 km/h)"}),
            ("closing_mps", {**_NUM_OR_NULL, "description": "the gap's shrink rate since the last step, m/s"}),
            ("class", {"type": "string", "enum": list(OBSTACLE_CLASS_NAMES)}),
        )},
        "contact_moving": {**_BOOL, "description": "this step's contact is with a vehicle moving faster than 1 m/s"},
    },
    "required": ["episode", "step", "vehicle"],
}

RECOVERY_SCHEMA: dict[str, Any] = {
    "title": "crrl_mj.RecoveryEvent",
    "type": "object",
    "properties": {
        "episode": _INT,
        "step": _INT,
        "event": {"type": "string", "enum": ["start", "action", "end", "respawn"]},
        "trigger": {"type": ["string", "null"]},
        "pool": {"type": "array", "items": _vec(2, _NUM_OR_NULL)},
        "candidates": {"type": "array"},
        "risks": {"type": "array"},
        "chosen": {"type": ["array", "null"], "items": _NUM_OR_NULL},
        "outcome": {"type": ["string", "null"], "enum": ["success", "timeout", None]},
        "duration_steps": {"type": ["integer", "null"]},
    },
    "required": ["episode", "step", "event"],
}

REWARD_SCHEMA: dict[str, Any] = {
    "title": "crrl_mj.Reward",
    "type": "object",
    "properties": {
        "episode": _INT,
        "step": _INT,
        "reward": _NUM_OR_NULL,
        "terms": {"type": "object", "additionalProperties": _NUM_OR_NULL},
    },
    "required": ["episode", "step", "reward"],
}

METRICS_SCHEMA: dict[str, Any] = {
    "title": "crrl_mj.TrainMetrics",
    "type": "object",
    "properties": {"iteration": _INT},
    "additionalProperties": _NUM_OR_NULL,
    "required": ["iteration"],
}


def schema_bytes(schema: dict[str, Any]) -> bytes:
    """The bytes stored in the MCAP Schema record (sorted keys, so files are reproducible)."""
    return json.dumps(schema, sort_keys=True).encode()
