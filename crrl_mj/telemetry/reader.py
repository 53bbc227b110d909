"""Robust reading of crrl_mj MCAP telemetry files.

Every function reads the file in one linear pass with CRC validation, so the same code
handles the three cases a user meets:

* **complete** file (ends with a footer and the MCAP magic): chunk CRCs, the data-section
  CRC and the summary CRC are all checked; any mismatch raises :class:`TelemetryFileError`.
* **cut short** (the writer was killed, or the disk filled up): every complete chunk is read,
  with its CRC checked, and a :class:`TruncatedFileWarning` says the file was cut short. The
  messages of the chunk in progress at the cut are lost; the data-section CRC cannot be
  checked because it lives at the end, but the chunks carry their own CRCs.
* **unreadable** (missing, empty, not MCAP, a CRC mismatch, a damaged record): one
  :class:`TelemetryFileError` with a one-line message naming the path and the problem. No
  function returns data from a chunk whose CRC failed.

By default the summary section of the file is not trusted for data (it is only CRC-checked):
counts and episodes are computed from the messages themselves, so a cut-short file summarises
the same way as a complete one. ``summarize(..., from_summary=True)`` (what ``inspect`` uses)
answers from the summary section instead, but only for a complete file whose every CRC checks.
"""

from __future__ import annotations

import io
import json
import os
import struct
import warnings
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from mcap.data_stream import ReadDataStream
from mcap.decoder import DecoderFactory
from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    Schema,
)
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.well_known import MessageEncoding
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from . import schemas
from .errors import TelemetryFileError, TruncatedFileWarning
from .schemas import RUN_METADATA_NAME
from .writer import METADATA_CRC_KEY, PROFILE, metadata_crc

MCAP_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_RECORD_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset, crc
_FOOTER_OPCODE = 0x02

TELEMETRY_INDEX_COLUMNS = ("episode", "step", "vehicle")
RECOVERY_COLUMNS = (
    "episode", "step", "vehicle", "event", "trigger", "pool", "candidates", "risks",
    "chosen", "outcome", "duration_steps", "log_time_ns",
)
_LIST_FIELD_SUFFIXES: dict[str, tuple[str, ...]] = {
    "position": ("x", "y", "z"),
    "velocity": ("x", "y", "z"),
    "action": ("steer", "throttle"),
}


class JsonDecoderFactory(DecoderFactory):
    """mcap DecoderFactory for ``json`` channels (mcap ships none); decodes to dicts."""

    def decoder_for(
        self, message_encoding: str, schema: Schema | None
    ) -> Callable[[bytes], Any] | None:
        if message_encoding != MessageEncoding.JSON:
            return None
        return json.loads


# ------------------------------------------------------------------------- file scanning
@dataclass
class _FileState:
    path: Path
    size: int
    complete: bool


def _check_file(path: str | os.PathLike[str]) -> _FileState:
    """Classify a file before reading it; raises TelemetryFileError if it cannot be MCAP."""
    p = Path(path)
    if not p.exists():
        raise TelemetryFileError(p, "no such file")
    if not p.is_file():
        raise TelemetryFileError(p, "not a regular file")
    try:
        size = p.stat().st_size
        with open(p, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
            tail = b""
            if size >= len(MCAP_MAGIC) * 2 + _FOOTER_RECORD_SIZE:
                f.seek(size - len(MCAP_MAGIC) - _FOOTER_RECORD_SIZE)
                tail = f.read()
    except OSError as exc:
        raise TelemetryFileError(p, f"cannot read: {exc.strerror or exc}") from None
    if size == 0:
        raise TelemetryFileError(p, "file is empty (0 bytes), not an MCAP file")
    if head != MCAP_MAGIC:
        if MCAP_MAGIC.startswith(head):
            raise TelemetryFileError(p, f"file is only {size} bytes, too short to be MCAP")
        raise TelemetryFileError(p, "not an MCAP file (bad magic bytes at the start)")
    complete = tail.endswith(MCAP_MAGIC)
    if complete:
        _check_footer(p, size, tail)
    return _FileState(p, size, complete)


def _check_footer(path: Path, size: int, tail: bytes) -> None:
    """Validate the footer record and the summary CRC of a complete file."""
    opcode, length, summary_start, summary_offset_start, summary_crc = struct.unpack(
        "<BQQQI", tail[:_FOOTER_RECORD_SIZE]
    )
    footer_offset = size - len(MCAP_MAGIC) - _FOOTER_RECORD_SIZE
    if opcode != _FOOTER_OPCODE or length != 20 or summary_start > footer_offset:
        raise TelemetryFileError(path, "corrupt: the MCAP footer record is damaged")
    if summary_crc == 0:
        return  # written without a summary CRC
    start = summary_start if summary_start else footer_offset
    with open(path, "rb") as f:
        f.seek(start)
        covered = f.read(footer_offset + _FOOTER_RECORD_SIZE - 4 - start)
    if zlib.crc32(covered) != summary_crc:
        raise TelemetryFileError(path, "corrupt: the summary section failed its CRC check")


class _StrictStreamReader(StreamReader):
    """StreamReader that refuses unknown record opcodes instead of skipping them.

    A flipped opcode bit would otherwise make the stock reader skip a whole chunk silently.
    """

    def _read_record(self, opcode: int, length: int) -> Any:
        if opcode not in _KNOWN_OPCODES:
            raise McapError(f"unknown record opcode {opcode:#04x}")
        return super()._read_record(opcode, length)


_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
_DATA_RECORDS = (Chunk, Message, Metadata, Attachment, MessageIndex)


@dataclass
class _Scan:
    """One validated linear pass over a file; collects metadata and counts as it goes.

    Besides the CRCs it checks the record structure our writer produces, so that damage the
    CRCs cannot see (a flipped opcode in a cut-short file, which has no data-section CRC)
    is refused too: a Header first; Chunks each followed by MessageIndex records that
    agree with the chunk's messages; a DataEnd (with a CRC, for our files) before any
    summary record or the Footer.
    """

    state: _FileState
    decode_chunks: bool = True
    recover: bool = False
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    chunk_count: int = 0
    ours: bool = False
    damage: list[str] = field(default_factory=list)
    orphan_messages: int = 0

    def _checked_metadata(self, record: Metadata) -> dict[str, str]:
        data = dict(record.metadata)
        stored = data.pop(METADATA_CRC_KEY, None)
        if stored is None and not self.ours:
            return data
        if stored != metadata_crc(data):
            raise TelemetryFileError(
                self.state.path, f"corrupt: metadata record {record.name!r} failed its CRC check"
            )
        return data

    def records(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """Yield (schema, channel, message) in file order, CRC-checked chunk by chunk.

        A record that cannot be read is either **the cut** (a cut-short file whose last
        record runs past the end and nothing valid follows) or **damage**: the bytes after it
        still hold a CRC-valid chunk (e.g. a record's length field was damaged, so the record
        seems to run past the end of a cut-short file) or the file is complete. Damage raises
        :class:`TelemetryFileError` naming the byte offset, unless ``recover`` is set: then
        the scan notes it in ``damage``, resumes at the next CRC-valid chunk and counts the
        messages whose channel definition was lost in ``orphan_messages``.
        """
        path = self.state.path
        size = self.state.size
        schemas_by_id: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        # log times per channel of the last chunk, for checking its message indexes
        chunk_log_times: dict[int, list[int]] | None = None
        seen_header = seen_data_end = False
        yielded = 0

        def corrupt(problem: str) -> TelemetryFileError:
            return TelemetryFileError(path, f"corrupt: {problem}")

        def inner(record: Any) -> Iterator[tuple[Schema | None, Channel, Message]]:
            if isinstance(record, Schema):
                schemas_by_id[record.id] = record
            elif isinstance(record, Channel):
                if record.schema_id and record.schema_id not in schemas_by_id:
                    if not self.damage:
                        raise corrupt(f"channel {record.topic!r} names a missing schema")
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    if not self.damage:
                        raise corrupt(f"message on unknown channel id {record.channel_id}")
                    # its channel record sat in the damaged part: count it under a stand-in
                    self.orphan_messages += 1
                    channel = Channel(id=record.channel_id, topic=f"(channel {record.channel_id}: "
                                      "record lost in the damage)", message_encoding="",
                                      schema_id=0, metadata={})
                    channels[record.channel_id] = channel
                if chunk_log_times is not None:
                    chunk_log_times.setdefault(record.channel_id, []).append(record.log_time)
                yield schemas_by_id.get(channel.schema_id), channel, record

        offset = 0
        while True:
            failure: TelemetryFileError | None = None
            cut = False
            with open(path, "rb") as f:
                f.seek(offset)
                # No valid record is larger than the file: a damaged length field then fails
                # fast instead of trying to allocate gigabytes.
                reader = _StrictStreamReader(
                    f, skip_magic=offset > 0, emit_chunks=True, validate_crcs=True,
                    record_size_limit=size,
                )
                stream = reader._stream
                record_start = offset  # where the record being read or checked starts
                next_start = offset + (0 if offset else len(MCAP_MAGIC))
                try:
                    for record in reader.records:
                        record_start, next_start = next_start, offset + stream.count
                        if not seen_header:
                            if not isinstance(record, Header):
                                raise corrupt("the file does not start with an MCAP header")
                            seen_header = True
                            self.ours = record.profile == PROFILE
                            continue
                        if seen_data_end:
                            if isinstance(record, _DATA_RECORDS):
                                raise corrupt(f"a {type(record).__name__} record after the data end")
                            if isinstance(record, (Schema, Channel)):
                                continue  # the summary's copies; the data section had them
                        if not isinstance(record, MessageIndex):
                            if chunk_log_times:
                                raise corrupt(f"chunk {self.chunk_count} lacks its message index")
                            chunk_log_times = None
                        if isinstance(record, Chunk):
                            if self.ours and RUN_METADATA_NAME not in self.metadata and not self.damage:
                                raise corrupt(f"the {RUN_METADATA_NAME!r} metadata record is missing")
                            if not self.decode_chunks:
                                self.chunk_count += 1
                                continue
                            inner_records = breakup_chunk(record, validate_crc=True)
                            self.chunk_count += 1
                            chunk_log_times = {}
                            for chunk_record in inner_records:
                                for item in inner(chunk_record):
                                    yielded += 1
                                    yield item
                        elif isinstance(record, MessageIndex):
                            if chunk_log_times is None:
                                if self.decode_chunks and not self.damage:
                                    raise corrupt("a message index that follows no chunk")
                                continue
                            times = chunk_log_times.pop(record.channel_id, None)
                            if times != [t for t, _ in record.records]:
                                raise corrupt(
                                    f"chunk {self.chunk_count} disagrees with its message index"
                                )
                        elif isinstance(record, Metadata):
                            self.metadata[record.name] = self._checked_metadata(record)
                        elif isinstance(record, DataEnd):
                            if self.ours and record.data_section_crc == 0:
                                raise corrupt("the data end record lost its CRC")
                            seen_data_end = True
                        elif isinstance(record, Footer):
                            if not seen_data_end:
                                raise corrupt("a footer record before the data end")
                            break
                        elif isinstance(record, (Schema, Channel, Message)):
                            if self.ours:  # our writer puts these only inside chunks
                                raise corrupt(f"a {type(record).__name__} record outside a chunk")
                            yield from inner(record)
                        elif not seen_data_end and not isinstance(record, Attachment):
                            raise corrupt(f"a {type(record).__name__} record inside the data")
                except TelemetryFileError as exc:
                    failure = exc
                except (EndOfFile, struct.error, RecordLengthLimitExceeded) as exc:
                    # A record longer than the rest of the file is the one being written at
                    # the cut, unless valid data follows it (checked below).
                    record_start = next_start
                    cut = not self.state.complete
                    failure = corrupt(f"a record runs past the end of the data ({_why(exc)})")
                except Exception as exc:  # noqa: BLE001 - every parse failure means corrupt
                    where = f" in chunk {self.chunk_count}" if self.chunk_count else ""
                    failure = TelemetryFileError(path, f"corrupt{where}: {_why(exc)}")
            if failure is None:
                break
            # also before the header: a damaged header (its length field, say) followed by
            # CRC-valid chunks is damage, never "cut short with 0 messages"
            resume_at = _next_valid_chunk(path, record_start + 1)
            if resume_at is not None and not seen_header:
                if not self.recover:
                    raise TelemetryFileError(
                        path, f"damaged: the header record at byte {record_start} cannot be read "
                        f"({failure.problem}), yet a CRC-valid chunk starts at byte {resume_at} "
                        "(python -m crrl_mj.telemetry inspect reports what can be recovered)")
                seen_header = True  # the chunks after the damaged header are read
            if resume_at is None:
                salvaged = _salvage_chunk(path, record_start, size) if cut else None
                if cut and salvaged is None:
                    break  # the cut: every complete chunk has been read
                if salvaged is not None:  # a whole, CRC-valid chunk whose length field is wrong
                    problem = (f"damaged, not cut short: the chunk at byte {record_start} is whole "
                               "(its CRC passes) but its record length claims more bytes than the file holds")
                    if not self.recover:
                        raise TelemetryFileError(
                            path, f"{problem}; {yielded} messages before it are intact "
                            "(python -m crrl_mj.telemetry inspect reports what can be recovered)")
                    self.damage.append(problem + "; its content was recovered")
                    self.chunk_count += 1
                    chunk_log_times = None
                    for chunk_record in salvaged:
                        for item in inner(chunk_record):
                            yielded += 1
                            yield item
                    return
                if not self.recover:
                    raise failure
                self.damage.append(f"{failure.problem} (at byte {record_start}); nothing valid after it")
                return
            if cut:
                problem = (f"damaged, not cut short: the record at byte {record_start} claims to run "
                           f"past the end of the file, yet a CRC-valid chunk starts at byte {resume_at} "
                           "(a damaged record length)")
            else:
                problem = f"{failure.problem} (record at byte {record_start})"
            if not self.recover:
                raise TelemetryFileError(
                    path, f"{problem}; {yielded} messages before it are intact "
                    "(python -m crrl_mj.telemetry inspect reports what can be recovered)")
            # A chunk whose outer length field is damaged still carries its own sizes and CRC:
            # when that CRC passes, its content is intact and is read too.
            salvaged = _salvage_chunk(path, record_start, resume_at)
            if salvaged is not None:
                problem += "; that chunk's content passed its CRC and was recovered"
                self.damage.append(problem)
                self.chunk_count += 1
                chunk_log_times = {}
                for chunk_record in salvaged:
                    for item in inner(chunk_record):
                        yielded += 1
                        yield item
            else:
                self.damage.append(f"{problem}; skipped bytes {record_start}..{resume_at}")
            chunk_log_times = None
            offset = resume_at
        if self.state.complete and not seen_data_end and not self.damage:
            raise corrupt("the data section has no end record")


def _salvage_chunk(path: Path, start: int, end: int) -> list[Any] | None:
    """The inner records of a chunk at ``start`` read by its own sizes (not the record's length
    field), if the chunk's CRC passes; else None."""
    with open(path, "rb") as f:
        f.seek(start)
        data = f.read(end - start)
    if len(data) < 9 or data[0] != int(Opcode.CHUNK):
        return None
    try:
        chunk = Chunk.read(ReadDataStream(io.BytesIO(data[9:])))
        if not chunk.uncompressed_crc:
            return None
        return breakup_chunk(chunk, validate_crc=True)
    except Exception:  # noqa: BLE001 - not an intact chunk
        return None


def _next_valid_chunk(path: Path, start: int) -> int | None:
    """Offset of the first Chunk record at or after ``start`` whose CRC checks, if any."""
    with open(path, "rb") as f:
        f.seek(start)
        data = f.read()
    pos = 0
    opcode = bytes([int(Opcode.CHUNK)])
    while True:
        i = data.find(opcode, pos)
        if i < 0 or i + 9 > len(data):
            return None
        pos = i + 1
        length = int.from_bytes(data[i + 1:i + 9], "little")
        if not 0 < length <= len(data) - i - 9:
            continue
        try:
            stream = ReadDataStream(io.BytesIO(data[i + 9:i + 9 + length]))
            chunk = Chunk.read(stream)
            if stream.count != length or not chunk.uncompressed_crc:
                continue
            breakup_chunk(chunk, validate_crc=True)
        except Exception:  # noqa: BLE001 - not a chunk here
            continue
        return start + i


def _why(exc: BaseException) -> str:
    if isinstance(exc, CRCValidationError):
        what = "data section" if isinstance(exc.record, DataEnd) else type(exc.record).__name__
        return (
            f"{what} CRC mismatch (stored {exc.expected:#010x}, computed {exc.actual:#010x})"
        )
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _open_scan(path: str | os.PathLike[str], *, decode_chunks: bool = True, recover: bool = False) -> _Scan:
    state = _check_file(path)
    if not state.complete:
        warnings.warn(
            TruncatedFileWarning(
                f"{state.path} was cut short (no MCAP footer: its writer did not finish); "
                "reading every complete chunk, messages after the last one are lost"
            ),
            stacklevel=3,
        )
    return _Scan(state, decode_chunks=decode_chunks, recover=recover)


class _Decoder:
    """Per-channel decoders: JSON -> dict, protobuf -> message object, other -> raw bytes."""

    def __init__(self, path: Path) -> None:
        self._path = path
        self._factories: tuple[DecoderFactory, ...] = (
            JsonDecoderFactory(),
            ProtobufDecoderFactory(),
        )
        self._by_channel: dict[int, Callable[[bytes], Any]] = {}

    def __call__(self, schema: Schema | None, channel: Channel, message: Message) -> Any:
        decode = self._by_channel.get(channel.id)
        if decode is None:
            decode = bytes
            for factory in self._factories:
                try:
                    found = factory.decoder_for(channel.message_encoding, schema)
                except Exception as exc:  # noqa: BLE001 - a bad schema record
                    raise TelemetryFileError(
                        self._path, f"cannot decode channel {channel.topic!r}: {_why(exc)}"
                    ) from None
                if found is not None:
                    decode = found
                    break
            self._by_channel[channel.id] = decode
        try:
            return decode(message.data)
        except Exception as exc:  # noqa: BLE001 - JSON/protobuf parse failure
            raise TelemetryFileError(
                self._path, f"message on {channel.topic!r} does not decode: {_why(exc)}"
            ) from None


def _is_telemetry(topic: str) -> bool:
    parts = schemas.split_vehicle_topic(topic)
    return parts is not None and parts[1] == "telemetry"


def _is_recovery(topic: str) -> bool:
    parts = schemas.split_vehicle_topic(topic)
    return parts is not None and parts[1] == "recovery"


def _iter_decoded(
    scan: _Scan, wanted: Callable[[str], bool] | None
) -> Iterator[tuple[str, int, Any]]:
    decode = _Decoder(scan.state.path)
    for schema, channel, message in scan.records():
        if wanted is not None and not wanted(channel.topic):
            continue
        yield channel.topic, message.log_time, decode(schema, channel, message)


# ------------------------------------------------------------------------- public API
def iter_messages(
    path: str | os.PathLike[str], topics: Iterable[str] | None = None
) -> Iterator[tuple[str, int, Any]]:
    """Yield ``(topic, log_time_ns, decoded)`` for every message, in file order.

    JSON channels decode to dicts, Foxglove channels to protobuf message objects (see
    :func:`raw_image_to_array`), unknown encodings to raw bytes. ``topics`` restricts the
    output. A cut-short file warns (:class:`TruncatedFileWarning`) before the first message;
    a corrupt one raises :class:`TelemetryFileError` (possibly after earlier, valid messages
    have been yielded: every yielded message comes from a chunk whose CRC passed).
    """
    scan = _open_scan(path)  # eager: a missing or corrupt header raises here, not at next()
    wanted = None
    if topics is not None:
        topic_set = {topics} if isinstance(topics, str) else set(topics)
        wanted = topic_set.__contains__
    return _iter_decoded(scan, wanted)


def read_metadata(path: str | os.PathLike[str], name: str = schemas.RUN_METADATA_NAME) -> dict[str, str]:
    """The MCAP metadata record ``name`` (default ``run``) as a string map; ``{}`` if absent.

    Reads the whole file so that, on a complete file, the data-section CRC covering the
    metadata record is checked (chunks are CRC-checked but not decompressed).
    """
    scan = _open_scan(path, decode_chunks=False)
    for _ in scan.records():
        pass
    return dict(scan.metadata.get(name, {}))


def raw_image_to_array(image: Any) -> np.ndarray:
    """A decoded foxglove.RawImage (rgb8) as an (H, W, 3) uint8 array (a copy)."""
    if image.encoding != "rgb8":
        raise ValueError(f"expected an rgb8 image, got encoding {image.encoding!r}")
    rows = np.frombuffer(image.data, dtype=np.uint8).reshape(image.height, image.step)
    return rows[:, : image.width * 3].reshape(image.height, image.width, 3).copy()


@dataclass(frozen=True)
class ChannelSummary:
    """One channel of a file: topic, schema name, message encoding and message count."""

    topic: str
    schema_name: str
    message_encoding: str
    message_count: int


@dataclass(frozen=True)
class Summary:
    """What :func:`summarize` found in a file.

    ``episodes`` and ``steps_per_episode`` come from the telemetry channels (the largest
    step seen + 1, per episode, over all vehicles); ``duration_s`` spans the first to the last
    message log time. ``truncated`` is true for a cut-short file.
    """

    path: str
    channels: dict[str, ChannelSummary]
    message_count: int
    chunk_count: int
    episodes: list[int]
    steps_per_episode: dict[int, int]
    vehicles: list[str]
    start_time_ns: int | None
    end_time_ns: int | None
    duration_s: float
    truncated: bool
    metadata: dict[str, str]
    other_metadata: dict[str, dict[str, str]]
    damage: tuple[str, ...] = ()
    orphan_messages: int = 0


def summarize(
    path: str | os.PathLike[str], *, recover: bool = False, from_summary: bool = False
) -> Summary:
    """Channels with counts and schema names, episodes, duration, cut-short flag, metadata.

    ``recover=True`` summarises a damaged file too instead of raising: every CRC-valid chunk
    (also those after the damage) is counted, ``damage`` says where the file is damaged and
    ``orphan_messages`` counts valid messages whose channel record was in the damaged part.

    ``from_summary=True`` answers from the file's summary section (statistics, channels,
    metadata index) and the writer's ``crrl_mj.index`` record instead of decoding every
    message: milliseconds instead of seconds for a long run. It is used only for a complete
    file whose footer, summary CRC **and data-section CRC** all check (the CRC is one pass
    over the raw bytes; nothing is decompressed or decoded), so its answer equals the full
    scan's; a cut-short file, a file by another writer (no index record) or any CRC mismatch
    falls back to the full scan.
    """
    if from_summary:
        fast = _summary_from_index(path)
        if fast is not None:
            return fast
    scan = _open_scan(path, recover=recover)
    decode = _Decoder(scan.state.path)
    counts: dict[int, int] = {}
    channel_info: dict[int, tuple[str, str, str]] = {}
    steps: dict[int, int] = {}
    vehicles: set[str] = set()
    start: int | None = None
    end: int | None = None
    for schema, channel, message in scan.records():
        counts[channel.id] = counts.get(channel.id, 0) + 1
        if channel.id not in channel_info:
            channel_info[channel.id] = (
                channel.topic, schema.name if schema else "", channel.message_encoding
            )
        t = message.log_time
        start = t if start is None else min(start, t)
        end = t if end is None else max(end, t)
        if _is_telemetry(channel.topic):
            record = decode(schema, channel, message)
            episode, step = int(record["episode"]), int(record["step"])
            steps[episode] = max(steps.get(episode, 0), step + 1)
            vehicles.add(str(record.get("vehicle", channel.topic.split("/")[1])))
    channels: dict[str, ChannelSummary] = {}
    for channel_id, (topic, schema_name, encoding) in channel_info.items():
        previous = channels.get(topic)
        count = counts[channel_id] + (previous.message_count if previous else 0)
        channels[topic] = ChannelSummary(topic, schema_name, encoding, count)
    return _summary(
        scan.state.path, channels, sum(counts.values()), scan.chunk_count, steps, vehicles, start, end,
        truncated=not scan.state.complete, metadata=scan.metadata,
        damage=tuple(scan.damage), orphan_messages=scan.orphan_messages,
    )


_OWN_METADATA = (schemas.RUN_METADATA_NAME, schemas.INDEX_METADATA_NAME)
_DATA_END_SIZE = 1 + 8 + 4  # opcode, length, data_section_crc


def _summary_from_index(path: str | os.PathLike[str]) -> Summary | None:
    """:func:`summarize` from the summary section; None where only a full scan can answer."""
    try:
        state = _check_file(path)  # footer + summary CRC
    except TelemetryFileError:
        return None  # the full scan reports it in its own words
    if not state.complete:
        return None
    try:
        with open(state.path, "rb") as f:
            footer_at = state.size - len(MCAP_MAGIC) - _FOOTER_RECORD_SIZE
            f.seek(footer_at + 1 + 8)
            summary_start = struct.unpack("<Q", f.read(8))[0]
            if summary_start < len(MCAP_MAGIC) + _DATA_END_SIZE:
                return None  # no summary section
            f.seek(summary_start - _DATA_END_SIZE)
            opcode, length, data_crc = struct.unpack("<BQI", f.read(_DATA_END_SIZE))
            if opcode != Opcode.DATA_END or length != 4 or data_crc == 0:
                return None
            f.seek(0)
            crc, left = 0, summary_start - _DATA_END_SIZE
            while left > 0:
                block = f.read(min(left, 1 << 22))
                if not block:
                    return None
                crc = zlib.crc32(block, crc)
                left -= len(block)
            if crc != data_crc:
                return None  # damaged: the full scan says where
            f.seek(0)
            reader = SeekingReader(f)  # reads the magic where the stream stands
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return None
            metadata: dict[str, dict[str, str]] = {}
            for record in reader.iter_metadata():
                data = dict(record.metadata)
                stored = data.pop(METADATA_CRC_KEY, None)
                if stored is not None and stored != metadata_crc(data):
                    return None
                metadata[record.name] = data
    except (OSError, McapError, EndOfFile, struct.error, ValueError):
        return None
    index = metadata.get(schemas.INDEX_METADATA_NAME)
    if index is None:
        return None
    try:
        steps = {int(k): int(v) for k, v in json.loads(index["steps_per_episode"]).items()}
        vehicles = [str(v) for v in json.loads(index["vehicles"])]
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    stats = summary.statistics
    channels: dict[str, ChannelSummary] = {}
    for channel_id, channel in summary.channels.items():
        count = stats.channel_message_counts.get(channel_id, 0)
        if count == 0:
            continue  # the full scan only sees channels that carry messages
        schema = summary.schemas.get(channel.schema_id)
        previous = channels.get(channel.topic)
        channels[channel.topic] = ChannelSummary(
            channel.topic, schema.name if schema else "", channel.message_encoding,
            count + (previous.message_count if previous else 0),
        )
    start = stats.message_start_time if stats.message_count else None
    end = stats.message_end_time if stats.message_count else None
    return _summary(state.path, channels, int(stats.message_count), int(stats.chunk_count), steps,
                    vehicles, start, end, truncated=False, metadata=metadata)


def _summary(path: Path, channels: dict[str, ChannelSummary], message_count: int, chunk_count: int,
             steps: dict[int, int], vehicles: Iterable[str], start: int | None, end: int | None, *,
             truncated: bool, metadata: dict[str, dict[str, str]], damage: tuple[str, ...] = (),
             orphan_messages: int = 0) -> Summary:
    """The :class:`Summary` both :func:`summarize` paths build, from what each one counted."""
    return Summary(
        path=str(path),
        channels=dict(sorted(channels.items())),
        message_count=message_count,
        chunk_count=chunk_count,
        episodes=sorted(steps),
        steps_per_episode=dict(sorted(steps.items())),
        vehicles=sorted(vehicles),
        start_time_ns=start,
        end_time_ns=end,
        duration_s=0.0 if start is None or end is None else (end - start) / 1e9,
        truncated=truncated,
        metadata=dict(metadata.get(schemas.RUN_METADATA_NAME, {})),
        other_metadata={k: v for k, v in metadata.items() if k not in _OWN_METADATA},
        damage=damage,
        orphan_messages=orphan_messages,
    )


def format_ranges(values: Iterable[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2, 5"`` (for messages listing episodes)."""
    ordered = sorted(set(values))
    if not ordered:
        return "none"
    parts: list[str] = []
    first = last = ordered[0]
    for v in ordered[1:]:
        if v == last + 1:
            last = v
            continue
        parts.append(f"{first}-{last}" if last > first else str(first))
        first = last = v
    parts.append(f"{first}-{last}" if last > first else str(first))
    return ", ".join(parts)


def _flatten(record: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in record.items():
        suffixes = _LIST_FIELD_SUFFIXES.get(key)
        if isinstance(value, list) and all(not isinstance(v, (list, dict)) for v in value):
            names = suffixes if suffixes and len(suffixes) == len(value) else range(len(value))
            for name, v in zip(names, value, strict=True):
                out[f"{key}_{name}"] = v
        elif value is None and suffixes:
            for name in suffixes:
                out[f"{key}_{name}"] = None
        else:
            out[key] = value
    return out


def episode_table(
    path: str | os.PathLike[str], episode: int | None = None, vehicle: str | None = None
) -> pd.DataFrame:
    """Per-step telemetry as a long DataFrame: one row per telemetry message.

    Columns start with ``episode, step, vehicle, time_s, log_time_ns``; list fields are
    flattened (``position_x/_y/_z``, ``velocity_x/_y/_z``, ``action_steer/_throttle``).
    JSON nulls (non-finite values, the reset step's reward and action) become NaN/None.
    Rows are sorted by episode, step, vehicle.

    Raises:
        ValueError: ``episode`` or ``vehicle`` is not in the file (the message lists the
            available ones).
        TelemetryFileError: the file cannot be read.
    """
    rows: list[dict[str, Any]] = []
    seen_episodes: set[int] = set()
    seen_vehicles: set[str] = set()
    for topic, log_time, record in _iter_decoded(_open_scan(path), _is_telemetry):
        ep = int(record["episode"])
        veh = str(record.get("vehicle", topic.split("/")[1]))
        seen_episodes.add(ep)
        seen_vehicles.add(veh)
        if (episode is not None and ep != episode) or (vehicle is not None and veh != vehicle):
            continue
        row = {"episode": ep, "step": int(record["step"]), "vehicle": veh,
               "time_s": record.get("time_s"), "log_time_ns": log_time}
        row.update(_flatten({k: v for k, v in record.items() if k not in row}))
        rows.append(row)
    if episode is not None and episode not in seen_episodes:
        raise ValueError(
            f"episode {episode} is not in {path}; episodes available: {format_ranges(seen_episodes)}"
        )
    if vehicle is not None and vehicle not in seen_vehicles:
        raise ValueError(
            f"vehicle {vehicle!r} is not in {path}; vehicles available: "
            f"{', '.join(sorted(seen_vehicles)) or 'none'}"
        )
    if not rows:
        return pd.DataFrame(columns=[*TELEMETRY_INDEX_COLUMNS, "time_s", "log_time_ns"])
    table = pd.DataFrame.from_records(rows)
    return table.sort_values(list(TELEMETRY_INDEX_COLUMNS), kind="stable").reset_index(drop=True)


def recovery_events(path: str | os.PathLike[str]) -> pd.DataFrame:
    """All ``/{v}/recovery`` events, one row each, sorted by episode, step, vehicle.

    List fields (``pool``, ``candidates``, ``risks``, ``chosen``) stay lists; the event order
    within a step is kept.
    """
    rows = []
    for topic, log_time, event in _iter_decoded(_open_scan(path), _is_recovery):
        row = {"vehicle": topic.split("/")[1], **event, "log_time_ns": log_time}
        rows.append(row)
    columns = list(RECOVERY_COLUMNS)
    if not rows:
        return pd.DataFrame(columns=columns)
    table = pd.DataFrame.from_records(rows)
    extra = [c for c in table.columns if c not in columns]
    table = table.reindex(columns=columns + extra)
    return table.sort_values(["episode", "step", "vehicle"], kind="stable").reset_index(drop=True)
