"""Crash-tolerant MCAP writer for one run: JSON telemetry channels + Foxglove protobuf channels.

Layout and guarantees (see docs/CONTRACTS.md for the channel contract):

* Channels are registered lazily, on their first message. JSON channels use schema encoding
  ``jsonschema`` and message encoding ``json``; images, poses and the scene use the Foxglove
  protobuf schemas (``RawImage`` rgb8, ``FrameTransform``, ``SceneUpdate``).
* The MCAP metadata record ``run`` (scenario, seed, step_limit, config JSON, git_rev) is
  written right after the header, so even a file cut off a moment later says what it was.
* Bounded loss on a crash: messages are grouped in chunks of at most ``chunk_size`` bytes
  (uncompressed) and a chunk is also closed when it has been open for ``max_chunk_age_s``
  wall-clock seconds. Every closed chunk is handed to the OS at once (no user-space buffer),
  so a killed process loses at most the chunk in progress: ``min(chunk_size bytes,
  max_chunk_age_s seconds)`` of messages. There is no fsync: a power cut may lose what the OS
  had not written yet.
* Integrity: chunk CRCs, the data-section CRC and the summary CRC are all written, plus a
  ``crc32`` entry in each metadata record (metadata sits outside the chunks, and a cut-short
  file has no data-section CRC), so the reader can refuse a damaged file instead of
  returning wrong values.
* Disk full or any other OSError while writing: one :class:`TelemetryWriteWarning`, the writer
  sets ``failed`` and ignores every later call. It never raises into the training loop. What
  was written before the failure stays readable as a cut-short file.
* JSON values: numpy scalars and arrays are converted; NaN and +-inf are written as ``null``
  (JSON has no NaN, and Foxglove rejects the non-standard ``NaN`` token), with one
  :class:`NonFiniteValueWarning` per writer naming the topic. Objects JSON cannot represent
  raise TypeError: that is a bug in the caller, found on the first step.
"""

from __future__ import annotations

import errno
import functools
import json
import math
import os
import subprocess
import time
import warnings
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema as register_protobuf_schema

from . import schemas
from .errors import NonFiniteValueWarning, TelemetryWriteWarning

DEFAULT_CHUNK_SIZE = 256 << 10
"""256 KiB uncompressed: ~3 steps with two 80x160 images, ~150 steps without images.

Measured (benchmarks/bench_telemetry.py) to cost the same time and size per step as 1 MiB
chunks, so the smaller crash loss is free."""

DEFAULT_MAX_CHUNK_AGE_S = 2.0
"""A chunk open longer than this (wall clock) is closed at the next message."""

DEFAULT_CAR_SIZE_M = (4.7, 1.9, 1.5)
"""Length, width, height of the cubes drawn for the cars in ``/scene`` (display only)."""

CAR_COLOURS_RGBA: dict[str, tuple[float, float, float, float]] = {
    "v1": (0.12, 0.47, 0.71, 0.9),
    "v2": (0.84, 0.15, 0.16, 0.9),
}
_OTHER_CAR_RGBA = (0.5, 0.5, 0.5, 0.9)

_COMPRESSIONS = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}

PROFILE = "crrl_mj"


@functools.lru_cache(maxsize=1)
def git_revision() -> str:
    """The git revision of the crrl_mj checkout (``-dirty`` if modified), or ``"unknown"``."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        )
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here, capture_output=True, text=True, timeout=5,
        )
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


# --------------------------------------------------------------------------- JSON encoding
def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Mapping):
        return dict(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"cannot write a {type(obj).__name__} as JSON")


def _nonfinite_to_none(obj: Any) -> Any:
    """Copy of ``obj`` (already JSON-like or numpy) with NaN/inf replaced by None."""
    if isinstance(obj, float):  # includes np.float64
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.ndarray):
        return _nonfinite_to_none(obj.tolist())
    if isinstance(obj, np.generic):
        return _nonfinite_to_none(obj.item())
    if isinstance(obj, Mapping):
        return {k: _nonfinite_to_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_nonfinite_to_none(v) for v in obj]
    return obj


# allow_nan=False makes the fast C encoder raise on NaN instead of emitting invalid JSON;
# only then do we pay for the sanitising copy.
_ENCODER = json.JSONEncoder(allow_nan=False, default=_json_default, separators=(",", ":"))


def encode_json(record: Any) -> tuple[bytes, bool]:
    """Encode ``record`` as compact JSON; returns (bytes, whether a NaN/inf became null)."""
    try:
        return _ENCODER.encode(record).encode(), False
    except ValueError:
        return _ENCODER.encode(_nonfinite_to_none(record)).encode(), True


def _metadata_value(key: str, value: Any) -> str:
    if key == "config" and isinstance(value, str):
        try:
            json.loads(value)
        except json.JSONDecodeError as exc:
            raise ValueError(f"metadata 'config' must be a JSON string or a mapping: {exc}") from None
        return value
    if isinstance(value, str):
        return value
    data, _ = encode_json(value)
    return data.decode()


METADATA_CRC_KEY = "crc32"
"""Key of the CRC our writer adds to each metadata record.

Metadata records sit outside the chunks; only the data-section CRC at the end of a complete
file covers them, so a cut-short file would have none. The reader checks and removes it.
"""


def metadata_crc(record: Mapping[str, str]) -> str:
    """CRC-32 (8 hex digits) of a metadata string map, ignoring its own CRC key."""
    canonical = json.dumps(
        {k: v for k, v in record.items() if k != METADATA_CRC_KEY}, sort_keys=True
    )
    return f"{zlib.crc32(canonical.encode()):08x}"


def _with_crc(record: Mapping[str, str]) -> dict[str, str]:
    if METADATA_CRC_KEY in record:
        raise ValueError(f"metadata key {METADATA_CRC_KEY!r} is reserved for the writer's CRC")
    return {**record, METADATA_CRC_KEY: metadata_crc(record)}


def _timestamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def _check_time(t_ns: Any) -> int:
    t = int(t_ns)
    if t < 0:
        raise ValueError(f"t_ns must be >= 0, got {t_ns}")
    return t


def _yaw_quaternion(yaw: float) -> Quaternion:
    half = 0.5 * float(yaw)
    return Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))


class _FlushingFile:
    """The stream the mcap writer writes through: each write goes straight to the OS.

    The mcap writer only writes when it closes a chunk (or writes metadata), so flushing
    every write costs one syscall per chunk and means a SIGKILL loses nothing that was closed.
    """

    def __init__(self, f: Any) -> None:
        self._f = f
        self.last_write_s = time.monotonic()

    def write(self, data: bytes) -> int:
        if not data:
            return 0
        n = self._f.write(data)
        self._f.flush()
        self.last_write_s = time.monotonic()
        return n

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


class McapRunWriter:
    """Writes one run's telemetry to an MCAP file; a context manager.

    Args:
        path: the ``.mcap`` file to create. Parent folders are created.
        metadata: the run record; must hold ``scenario``, ``seed`` and ``step_limit``;
            ``config`` (mapping or JSON string) defaults to ``{}``, ``git_rev`` to
            :func:`git_revision`. Extra keys are kept. Non-string values are stored as JSON.
        chunk_size: uncompressed bytes per chunk; smaller loses less on a crash but
            compresses worse.
        compression: ``"zstd"`` (default), ``"lz4"`` or ``"none"``.
        overwrite: replace an existing file instead of raising FileExistsError.
        max_chunk_age_s: close a chunk that has been open this long (bounds the loss in time
            when logging is sparse); ``None`` disables it.
        car_size_m: size of the cubes drawn for the cars on ``/scene``.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is false.
        ValueError: missing metadata keys or an unknown compression.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        metadata: Mapping[str, Any],
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        overwrite: bool = False,
        max_chunk_age_s: float | None = DEFAULT_MAX_CHUNK_AGE_S,
        car_size_m: tuple[float, float, float] = DEFAULT_CAR_SIZE_M,
    ) -> None:
        if compression not in _COMPRESSIONS:
            raise ValueError(
                f"compression must be one of {sorted(_COMPRESSIONS)}, got {compression!r}"
            )
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0, got {chunk_size}")
        missing = [k for k in schemas.RUN_METADATA_REQUIRED if k not in metadata]
        if missing:
            raise ValueError(
                f"run metadata is missing {missing}; required: {list(schemas.RUN_METADATA_REQUIRED)}"
            )
        run = {"config": "{}", "git_rev": git_revision(), **metadata}
        self._run_metadata = {str(k): _metadata_value(str(k), v) for k, v in run.items()}
        _with_crc(self._run_metadata)  # refuse the reserved key before creating the file

        self.path = Path(path)
        self.failed = False
        """True once a write failed; the writer then ignores every call."""
        self.error: OSError | None = None
        """The OSError that stopped the writer, if any."""
        self.message_count = 0
        self._closed = False
        self._nonfinite_warned = False
        self._max_chunk_age_s = max_chunk_age_s
        self._car_size_m = tuple(float(s) for s in car_size_m)
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._json_schemas: dict[str, int] = {}
        self._proto_schemas: dict[type, int] = {}
        self._episode_steps: dict[int, int] = {}  # for the index record written at close
        self._vehicles: set[str] = set()

        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            # "x" creates atomically, so two runs can never both think they own the file.
            raw = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115 - closed in close()
        except FileExistsError:
            raise FileExistsError(
                errno.EEXIST,
                "telemetry file already exists; pass overwrite=True to replace it",
                str(self.path),
            ) from None
        self._file = _FlushingFile(raw)
        self._writer = McapWriter(
            self._file,
            chunk_size=chunk_size,
            compression=_COMPRESSIONS[compression],
            enable_crcs=True,
            enable_data_crcs=True,
        )
        try:
            self._writer.start(profile=PROFILE, library="crrl_mj.telemetry")
            self._writer.add_metadata(schemas.RUN_METADATA_NAME, _with_crc(self._run_metadata))
        except OSError as exc:
            self._fail(exc)

    # ------------------------------------------------------------------ context manager
    def __enter__(self) -> McapRunWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    @property
    def run_metadata(self) -> dict[str, str]:
        """The ``run`` metadata record as written (string map)."""
        return dict(self._run_metadata)

    # ------------------------------------------------------------------ internals
    def _fail(self, exc: OSError) -> None:
        self.failed = True
        self.error = exc
        warnings.warn(
            TelemetryWriteWarning(
                f"telemetry: writing {self.path} failed ({exc}); logging stopped, the run "
                f"goes on. Messages written before this are readable (file cut short)."
            ),
            stacklevel=3,
        )
        try:
            self._file.close()
        except OSError:
            pass  # the close of a full disk can fail too; nothing more to save

    def _active(self) -> bool:
        if self._closed:
            raise ValueError(f"telemetry writer for {self.path} is closed")
        return not self.failed

    def _json_channel(self, topic: str, schema: dict[str, Any]) -> int:
        channel_id = self._channels.get(topic)
        if channel_id is None:
            name = schema["title"]
            schema_id = self._json_schemas.get(name)
            if schema_id is None:
                schema_id = self._writer.register_schema(
                    name=name, encoding=SchemaEncoding.JSONSchema, data=schemas.schema_bytes(schema)
                )
                self._json_schemas[name] = schema_id
            channel_id = self._writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id
            )
            self._channels[topic] = channel_id
        return channel_id

    def _proto_channel(self, topic: str, message_type: type) -> int:
        channel_id = self._channels.get(topic)
        if channel_id is None:
            schema_id = self._proto_schemas.get(message_type)
            if schema_id is None:
                schema_id = register_protobuf_schema(self._writer, message_type)
                self._proto_schemas[message_type] = schema_id
            channel_id = self._writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=schema_id
            )
            self._channels[topic] = channel_id
        return channel_id

    def _add(self, channel_id: int, data: bytes, t_ns: int) -> None:
        seq = self._sequence.get(channel_id, 0)
        self._sequence[channel_id] = seq + 1
        self._writer.add_message(
            channel_id=channel_id, log_time=t_ns, data=data, publish_time=t_ns, sequence=seq
        )
        self.message_count += 1
        if (
            self._max_chunk_age_s is not None
            and time.monotonic() - self._file.last_write_s > self._max_chunk_age_s
        ):
            self._writer.flush()

    def _log_json(self, topic: str, schema: dict[str, Any], record: Any, t_ns: Any) -> None:
        if not self._active():
            return
        t = _check_time(t_ns)
        data, had_nonfinite = encode_json(record)
        if had_nonfinite and not self._nonfinite_warned:
            self._nonfinite_warned = True
            warnings.warn(
                NonFiniteValueWarning(
                    f"telemetry: NaN/inf on {topic} written as null (warned once per file)"
                ),
                stacklevel=3,
            )
        try:
            self._add(self._json_channel(topic, schema), data, t)
        except OSError as exc:
            self._fail(exc)

    def _log_proto(self, topic: str, message: Any, t_ns: int) -> None:
        try:
            self._add(self._proto_channel(topic, type(message)), message.SerializeToString(), t_ns)
        except OSError as exc:
            self._fail(exc)

    # ------------------------------------------------------------------ public logging
    def log_telemetry(self, vehicle: str, record: Mapping[str, Any], t_ns: int) -> None:
        """Log one step of ``/{vehicle}/telemetry`` (fields per docs/CONTRACTS.md).

        ``vehicle`` is added to the record when absent; a different one is a ValueError.
        """
        schemas.check_vehicle(vehicle)
        given = record.get("vehicle", vehicle)
        if given != vehicle:
            raise ValueError(f"record says vehicle {given!r} but is logged for {vehicle!r}")
        if "vehicle" not in record:
            record = {**record, "vehicle": vehicle}
        self._log_json(schemas.telemetry_topic(vehicle), schemas.TELEMETRY_SCHEMA, record, t_ns)
        if self._active():
            try:
                episode, step = int(record["episode"]), int(record["step"])
            except (KeyError, TypeError, ValueError):
                return  # not indexable; the reader's full scan still sees the record
            self._episode_steps[episode] = max(self._episode_steps.get(episode, 0), step + 1)
            self._vehicles.add(vehicle)

    def log_recovery_event(self, vehicle: str, event: Mapping[str, Any], t_ns: int) -> None:
        """Log a ``/{vehicle}/recovery`` event (start / action / end)."""
        schemas.check_vehicle(vehicle)
        self._log_json(schemas.recovery_topic(vehicle), schemas.RECOVERY_SCHEMA, event, t_ns)

    def log_reward(self, vehicle: str, record: Mapping[str, Any], t_ns: int) -> None:
        """Log ``/{vehicle}/reward``: ``episode``, ``step``, ``reward``, ``terms``."""
        schemas.check_vehicle(vehicle)
        self._log_json(schemas.reward_topic(vehicle), schemas.REWARD_SCHEMA, record, t_ns)

    def log_metrics(self, record: Mapping[str, Any], t_ns: int) -> None:
        """Log ``/train/metrics``: ``iteration`` then any scalar metrics."""
        if "iteration" not in record:
            raise ValueError("a /train/metrics record needs an 'iteration' key")
        self._log_json(schemas.METRICS_TOPIC, schemas.METRICS_SCHEMA, record, t_ns)

    def log_image(self, vehicle: str, rgb: np.ndarray, t_ns: int) -> None:
        """Log an HxWx3 uint8 segmentation frame as a foxglove.RawImage (rgb8)."""
        schemas.check_vehicle(vehicle)
        if not self._active():
            return
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(
                f"image must be (H, W, 3) uint8, got shape {rgb.shape} dtype {rgb.dtype}"
            )
        t = _check_time(t_ns)
        height, width = int(rgb.shape[0]), int(rgb.shape[1])
        message = RawImage(
            timestamp=_timestamp(t),
            frame_id=f"{vehicle}/camera",
            width=width,
            height=height,
            encoding="rgb8",
            step=width * 3,
            data=np.ascontiguousarray(rgb).tobytes(),
        )
        self._log_proto(schemas.segmentation_topic(vehicle), message, t)

    def log_pose(self, vehicle: str, position: Sequence[float], yaw: float, t_ns: int) -> None:
        """Log ``/{vehicle}/pose``: a foxglove.FrameTransform world -> vehicle (yaw about +z)."""
        schemas.check_vehicle(vehicle)
        if not self._active():
            return
        t = _check_time(t_ns)
        x, y, z = (float(c) for c in position)
        message = FrameTransform(
            timestamp=_timestamp(t),
            parent_frame_id=schemas.WORLD_FRAME,
            child_frame_id=vehicle,
            translation=Vector3(x=x, y=y, z=z),
            rotation=_yaw_quaternion(yaw),
        )
        self._log_proto(schemas.pose_topic(vehicle), message, t)

    def log_scene(self, vehicles: Sequence[str], t_ns: int) -> None:
        """Log ``/scene``: one SceneUpdate with a cube per car, attached to the car's frame.

        The cubes are ``frame_locked`` to the ``{vehicle}`` frames of ``/{v}/pose``, so
        Foxglove's 3D panel moves them with the transforms; the update only has to be
        repeated now and then (the wrapper sends one per episode start and every
        ``scene_every`` steps), which keeps its cost off the per-step budget.
        """
        if not self._active():
            return
        t = _check_time(t_ns)
        stamp = _timestamp(t)
        length, width, height = self._car_size_m
        entities = []
        for vehicle in vehicles:
            schemas.check_vehicle(vehicle)
            r, g, b, a = CAR_COLOURS_RGBA.get(vehicle, _OTHER_CAR_RGBA)
            cube = CubePrimitive(
                pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
                size=Vector3(x=length, y=width, z=height),
                color=Color(r=r, g=g, b=b, a=a),
            )
            entities.append(
                SceneEntity(
                    timestamp=stamp, frame_id=vehicle, id=vehicle, frame_locked=True,
                    cubes=[cube],
                )
            )
        self._log_proto(schemas.SCENE_TOPIC, SceneUpdate(entities=entities), t)

    def log_foxglove(self, topic: str, message: Any, t_ns: int) -> None:
        """Log any Foxglove protobuf ``message`` (SceneUpdate, CameraCalibration, Log, ...)."""
        if not self._active():
            return
        self._log_proto(topic, message, _check_time(t_ns))

    def log_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Write an extra MCAP metadata record (values stored as strings / JSON)."""
        if not self._active():
            return
        record = _with_crc({str(k): _metadata_value(str(k), v) for k, v in data.items()})
        try:
            self._writer.add_metadata(name, record)
        except OSError as exc:
            self._fail(exc)

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the OS (e.g. at the end of an episode)."""
        if not self._active():
            return
        try:
            self._writer.flush()
        except OSError as exc:
            self._fail(exc)

    def close(self) -> None:
        """Write the summary and footer and close the file; safe to call twice."""
        if self._closed:
            return
        # the index (episodes, steps, vehicles) lets `inspect` answer from the summary section
        # without decoding every message; the reader falls back to a full scan without it
        self.log_metadata(schemas.INDEX_METADATA_NAME, {
            "steps_per_episode": {str(k): v for k, v in sorted(self._episode_steps.items())},
            "vehicles": sorted(self._vehicles),
        })
        self._closed = True
        if self.failed:
            return
        try:
            self._writer.finish()
            self._file.close()
        except OSError as exc:
            self._fail(exc)
