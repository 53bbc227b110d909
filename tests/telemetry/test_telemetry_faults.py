"""RELIABILITY rows 9, 10, 15: killed writers, corrupt files, full disks."""

from __future__ import annotations

import errno
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
from telemetry_fakes import METADATA, FakeDrivingEnv, chunk_data_offsets, flip_byte

from crrl_mj.telemetry import (
    McapRunWriter,
    TelemetryFileError,
    TelemetryWrapper,
    TelemetryWriteWarning,
    TruncatedFileWarning,
    episode_table,
    iter_messages,
    read_metadata,
    summarize,
)
from crrl_mj.telemetry import writer as writer_module

KILLED_WRITER = """
import os, signal, sys
from crrl_mj.telemetry import McapRunWriter
path, total, flush_at, chunk_size = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
w = McapRunWriter(path, {{"scenario": "straight", "seed": 1, "step_limit": total}},
                  chunk_size=chunk_size, max_chunk_age_s=None)
for step in range(total):
    w.log_telemetry("v1", {{"episode": 0, "step": step, "speed_kmh": step * 0.5}}, step * 1000)
    if step + 1 == flush_at:
        w.flush()
os.kill(os.getpid(), signal.SIGKILL)
"""


def _run_killed_writer(path: Path, total: int, flush_at: int, chunk_size: int) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(KILLED_WRITER.format()), str(path),
         str(total), str(flush_at), str(chunk_size)],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr


def _steps(path: Path) -> list[int]:
    with pytest.warns(TruncatedFileWarning, match="cut short"):
        return [m["step"] for _, _, m in iter_messages(path)]


def test_killed_writer_keeps_every_flushed_message(tmp_path: Path) -> None:
    # 200 messages flushed, then 5 more that stay in the open 64 KiB chunk: exactly the
    # first 200 must come back.
    path = tmp_path / "killed.mcap"
    _run_killed_writer(path, total=205, flush_at=200, chunk_size=1 << 16)
    assert _steps(path) == list(range(200))
    with pytest.warns(TruncatedFileWarning):
        summary = summarize(path)
    assert summary.truncated and summary.channels["/v1/telemetry"].message_count == 200
    with pytest.warns(TruncatedFileWarning):
        assert read_metadata(path)["step_limit"] == "205"


def test_killed_writer_loses_at_most_one_chunk(tmp_path: Path) -> None:
    path = tmp_path / "killed_small_chunks.mcap"
    _run_killed_writer(path, total=500, flush_at=-1, chunk_size=1024)
    steps = _steps(path)
    # ~100-byte messages, 1 KiB chunks: at most ~11 messages in the chunk at the kill.
    assert steps == list(range(len(steps))) and 500 - 15 <= len(steps) <= 500


def test_inspector_reports_a_killed_writer(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    _run_killed_writer(path, total=105, flush_at=100, chunk_size=1 << 16)
    proc = subprocess.run(
        [sys.executable, "-m", "crrl_mj.telemetry", "inspect", str(path)],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert "CUT SHORT" in proc.stdout and "cut short" in proc.stderr
    assert "/v1/telemetry" in proc.stdout and " 100 " in proc.stdout


def _complete_file(tmp_path: Path, compression: str = "zstd", name: str = "run.mcap") -> Path:
    path = tmp_path / name
    rng = np.random.default_rng(0)
    with McapRunWriter(path, METADATA, chunk_size=2048, compression=compression) as w:
        for step in range(60):
            w.log_telemetry("v1", {"episode": 0, "step": step,
                                   "position": rng.normal(size=3)}, step * 1000)
    return path


@pytest.mark.parametrize("cut_fraction", [0.3, 0.55, 0.8])
def test_file_cut_mid_chunk_reads_complete_chunks(tmp_path: Path, cut_fraction: float) -> None:
    path = _complete_file(tmp_path)
    offsets = chunk_data_offsets(path)
    data = path.read_bytes()
    cut = int(len(data) * cut_fraction)
    path.write_bytes(data[:cut])
    whole_chunks_before_cut = sum(1 for off, length in offsets if off + length <= cut)
    steps = _steps(path)
    assert steps == list(range(len(steps)))  # a prefix, in order, nothing invented
    with pytest.warns(TruncatedFileWarning):
        assert summarize(path).chunk_count == whole_chunks_before_cut


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_bit_flip_inside_a_chunk_is_refused(tmp_path: Path, compression: str) -> None:
    path = _complete_file(tmp_path, compression)
    offset, length = chunk_data_offsets(path)[1]
    flip_byte(path, offset + length // 2)
    for read in (lambda p: list(iter_messages(p)), summarize, episode_table):
        with pytest.raises(TelemetryFileError, match="corrupt") as info:
            read(path)
        assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_bit_flip_in_a_cut_short_file_is_refused(tmp_path: Path) -> None:
    path = _complete_file(tmp_path, "none")
    offset, length = chunk_data_offsets(path)[0]
    flip_byte(path, offset + length // 2)
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.7)])
    with pytest.warns(TruncatedFileWarning), pytest.raises(TelemetryFileError, match="CRC"):
        list(iter_messages(path))


def test_bit_flip_in_metadata_is_caught_by_the_data_crc(tmp_path: Path) -> None:
    path = _complete_file(tmp_path)
    offset = path.read_bytes().index(b"straight")
    flip_byte(path, offset)
    with pytest.raises(TelemetryFileError, match="corrupt"):
        read_metadata(path)


def test_bit_flip_in_the_summary_is_caught(tmp_path: Path) -> None:
    path = _complete_file(tmp_path)
    size = path.stat().st_size
    flip_byte(path, size - 8 - 29 - 40)  # inside the summary section, before the footer
    with pytest.raises(TelemetryFileError, match="corrupt"):
        summarize(path)


@pytest.mark.parametrize(
    ("content", "problem"),
    [(b"", "empty"), (b"\x89MCA", "too short"), (b"hello, this is not mcap at all", "not an MCAP")],
)
def test_unreadable_files_raise_one_clear_error(tmp_path: Path, content: bytes, problem: str) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    for read in (iter_messages, summarize, episode_table, read_metadata):
        with pytest.raises(TelemetryFileError, match=problem) as info:
            read(path)
        assert str(info.value).startswith(str(path))


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(TelemetryFileError, match="no such file"):
        summarize(tmp_path / "absent.mcap")


def test_header_only_file_reads_as_cut_short_and_empty(tmp_path: Path) -> None:
    path = _complete_file(tmp_path)
    path.write_bytes(path.read_bytes()[:40])
    with pytest.warns(TruncatedFileWarning):
        summary = summarize(path)
    assert summary.truncated and summary.message_count == 0 and summary.episodes == []


class _DiskFull:
    """Replaces the writer's file writes; fails with ENOSPC once ``armed``."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.armed = False
        self.calls_after_failure = 0
        real_write = writer_module._FlushingFile.write

        def write(stream: writer_module._FlushingFile, data: bytes) -> int:
            if self.armed:
                self.calls_after_failure += 1
                raise OSError(errno.ENOSPC, "No space left on device")
            return real_write(stream, data)

        monkeypatch.setattr(writer_module._FlushingFile, "write", write)


def test_disk_full_warns_once_stops_logging_and_never_raises(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    disk = _DiskFull(monkeypatch)
    path = tmp_path / "full.mcap"
    writer = McapRunWriter(path, METADATA, chunk_size=256)
    for step in range(20):
        writer.log_telemetry("v1", {"episode": 0, "step": step, "pad": "x" * 100}, step)
    disk.armed = True
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for step in range(20, 60):
            writer.log_telemetry("v1", {"episode": 0, "step": step, "pad": "x" * 100}, step)
            writer.log_image("v1", np.zeros((8, 8, 3), np.uint8), step)
        writer.flush()
        writer.close()
    assert [w.category for w in caught] == [TelemetryWriteWarning]
    assert "No space left" in str(caught[0].message) and str(path) in str(caught[0].message)
    assert writer.failed and writer.error.errno == errno.ENOSPC
    assert disk.calls_after_failure == 1  # stopped writing after the first failure
    steps = _steps(path)
    assert steps == list(range(len(steps))) and 15 <= len(steps) <= 20


def test_disk_full_at_close(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    disk = _DiskFull(monkeypatch)
    writer = McapRunWriter(tmp_path / "full.mcap", METADATA)
    writer.log_telemetry("v1", {"episode": 0, "step": 0}, 0)
    disk.armed = True
    with pytest.warns(TelemetryWriteWarning):
        writer.close()
    assert writer.failed


def test_wrapper_keeps_stepping_on_a_full_disk(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    disk = _DiskFull(monkeypatch)
    env = TelemetryWrapper(FakeDrivingEnv(episode_len=50), tmp_path / "w.mcap", METADATA,
                           chunk_size=4096)
    env.reset()
    disk.armed = True
    with pytest.warns(TelemetryWriteWarning):
        for _ in range(30):
            timestep = env.step(np.zeros((2, 2)))
    assert timestep.observation["v1/speed_kmh"] == 30.0
    assert env.writer.failed
    env.close()


@pytest.mark.parametrize("cut", [False, True], ids=["complete", "cut-short"])
def test_no_single_bit_flip_returns_wrong_data(tmp_path: Path, cut: bool) -> None:
    """Flip one bit at a sample of offsets over a whole small file. A complete file must
    raise TelemetryFileError or read back identical; a cut-short one may also read as cut
    earlier (a damaged length looks like the cut), i.e. a prefix - never different values."""
    path = tmp_path / "small.mcap"
    with McapRunWriter(path, METADATA, chunk_size=300) as w:
        for step in range(10):
            w.log_telemetry("v1", {"episode": 0, "step": step, "x": step * 1.5}, step)
    original = path.read_bytes()
    if cut:
        original = original[: int(len(original) * 0.6)]
        path.write_bytes(original)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedFileWarning)
        good_messages, good_metadata = list(iter_messages(path)), read_metadata(path)
    assert len(good_messages) >= 3
    flipped = tmp_path / "flipped.mcap"
    offsets = range(0, len(original), 5)
    # A cut file ends in a torn record that the reader drops as the cut; a flip in it cannot
    # change what is read (asserted below). Every byte before it must be guarded.
    guarded = _complete_records_end(original)
    refused = refused_guarded = 0
    for offset in offsets:
        data = bytearray(original)
        data[offset] ^= 1 << (offset % 8)
        flipped.write_bytes(bytes(data))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TruncatedFileWarning)
            try:
                messages, metadata = list(iter_messages(flipped)), read_metadata(flipped)
            except TelemetryFileError:
                refused += 1
                refused_guarded += offset < guarded
                continue
        if cut:
            assert metadata in (good_metadata, {}), f"offset {offset}"
            assert messages == good_messages[: len(messages)], f"offset {offset}"
        else:
            assert (messages, metadata) == (good_messages, good_metadata), f"offset {offset}"
    if cut:
        assert guarded < len(original)  # the cut does tear a record
        assert refused_guarded > 0.95 * len(range(0, guarded, 5))
    else:
        assert guarded == len(original)
        assert refused > 0.95 * len(offsets)


def _complete_records_end(data: bytes) -> int:
    """Byte offset where the MCAP records that fit wholly in ``data`` end (after the 8-byte
    magic, each record is opcode u8 + length u64 little-endian + content; a complete file's
    closing magic is not a record and is counted as complete)."""
    pos = 8
    while pos + 9 <= len(data):
        end = pos + 9 + int.from_bytes(data[pos + 1:pos + 9], "little")
        if end > len(data):
            return pos
        pos = end
    return len(data) if data.endswith(b"\x89MCAP0\r\n") else pos


# ------------------------------------------------------------------------ cut short vs damaged
def _chunked_file(tmp_path: Path, steps: int = 300) -> tuple[Path, list]:
    from mcap.reader import make_reader

    path = tmp_path / "chunked.mcap"
    with McapRunWriter(path, METADATA, chunk_size=4096, max_chunk_age_s=None) as w:
        for step in range(steps):
            w.log_telemetry("v1", {"episode": 0, "step": step, "speed_kmh": step * 0.5}, step * 1000)
    with open(path, "rb") as f:
        return path, make_reader(f).get_summary().chunk_indexes


def _damage_length(data: bytearray, chunk_start: int) -> None:
    data[chunk_start + 1 + 6] ^= 0x40  # a high byte of the record's 8-byte length field


def _inspect(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "crrl_mj.telemetry", "inspect", str(path)],
                          capture_output=True, text=True, timeout=60)


def test_damaged_cut_short_file_reports_its_recovered_messages(tmp_path: Path) -> None:
    path, chunks = _chunked_file(tmp_path)
    data = bytearray(path.read_bytes()[: chunks[-1].chunk_start_offset + 10])  # cut in the last chunk
    good = tmp_path / "cut.mcap"
    good.write_bytes(bytes(data))
    with pytest.warns(TruncatedFileWarning):
        expected = summarize(good).message_count  # every message of the complete chunks
    assert expected > 200
    _damage_length(data, chunks[0].chunk_start_offset)
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))

    # strict readers refuse it, saying it is damaged rather than cut (no silent empty read)
    with pytest.warns(TruncatedFileWarning), pytest.raises(TelemetryFileError, match="damaged, not cut short"):
        list(iter_messages(damaged))
    with pytest.warns(TruncatedFileWarning):
        summary = summarize(damaged, recover=True)
    assert summary.damage and summary.message_count == expected and summary.steps_per_episode == {0: expected}

    proc = _inspect(damaged)
    assert proc.returncode == 1
    assert "DAMAGED" in proc.stdout and f"messages: {expected}" in proc.stdout and "CUT SHORT" in proc.stdout
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and f"recovered {expected}" in errors[0]
    # the plain cut-short file is still only "cut short": exit 0, nothing damaged
    proc = _inspect(good)
    assert proc.returncode == 0 and "DAMAGED" not in proc.stdout and f"messages: {expected}" in proc.stdout


def test_damaged_middle_chunk_is_skipped_and_the_rest_recovered(tmp_path: Path) -> None:
    path, chunks = _chunked_file(tmp_path)
    data = bytearray(path.read_bytes())
    start, length = chunks[2].chunk_start_offset, chunks[2].chunk_length
    data[start + length // 2] ^= 0xFF  # inside chunk 2's compressed payload: its CRC fails
    path.write_bytes(bytes(data))
    with pytest.raises(TelemetryFileError, match="CRC"):
        summarize(path)
    summary = summarize(path, recover=True)
    assert summary.damage and summary.chunk_count == len(chunks) - 1
    assert 0 < summary.message_count < 300
    steps = sorted(m["step"] for m in _recovered_steps(path))
    assert steps == sorted(set(steps))  # nothing duplicated


def _recovered_steps(path: Path) -> list[dict]:
    from crrl_mj.telemetry import reader

    scan = reader._open_scan(path, recover=True)
    decode = reader._Decoder(scan.state.path)
    return [decode(s, c, m) for s, c, m in scan.records()]


@pytest.mark.parametrize("byte", [9, 14, 16])
def test_flip_in_the_header_of_a_cut_short_file_is_damage_not_an_empty_file(tmp_path: Path, byte: int) -> None:
    """A flip in the header record's length field of a cut-short file: the CRC-valid chunks
    after it mean damage (one line; inspect recovers them and exits 1), never "0 messages"."""
    path = _complete_file(tmp_path, "none")
    data = bytearray(path.read_bytes()[: int(path.stat().st_size * 0.7)])
    data[byte] ^= 0x40
    path.write_bytes(bytes(data))
    for read in (lambda p: list(iter_messages(p)), summarize):
        with pytest.raises(TelemetryFileError, match="damaged") as info:
            read(path)
        assert str(path) in str(info.value) and "\n" not in str(info.value)
    proc = subprocess.run([sys.executable, "-m", "crrl_mj.telemetry", "inspect", str(path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "DAMAGED" in proc.stdout, proc.stdout + proc.stderr
    assert "0 messages" not in proc.stdout
