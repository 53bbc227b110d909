"""SHA-256 digests inside the torch files the project writes (checkpoints, encoder, driver,
TorchScript exports), checked before a file is unpickled.

A ``torch.save`` / ``torch.jit.save`` file is a zip archive; the archive's end record has a
comment field that zip readers (torch's included) skip. :func:`with_digest` puts
``crrl_mj-sha256:<hex>`` there, the SHA-256 of every byte before the comment's length field, so
the digest covers the whole file: header, pickled data and tensor bytes. :func:`verified_bytes`
reads a file and checks it: one changed byte anywhere is :class:`DamagedFileError`
("... damaged ..."), never a silent load.

Files written before digests (their zip comment is empty) still load: the shipped artefacts are
checked against ``crrl_mj/artifacts/SHA256SUMS`` (so a damaged shipped file is refused too);
any other such file loads with one warning line naming the command that adds a digest
(``python -m crrl_mj.train.convert_checkpoint --add-digest OLD NEW``).

ONNX exports are protobuf files without a comment field: their digest is a ``<file>.sha256``
file next to them (``sha256sum`` format), checked by :func:`check_sidecar`.

Pure standard library (imported by ``crrl_mj.perception`` and ``crrl_mj.train``).
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

MAGIC = b"crrl_mj-sha256:"
_EOCD = b"PK\x05\x06"
_EOCD_SIZE = 22
_HEX_LEN = 64
COMMENT_LEN = len(MAGIC) + _HEX_LEN
ADD_DIGEST_COMMAND = "python -m crrl_mj.train.convert_checkpoint --add-digest"
SHIPPED_DIR = Path(__file__).resolve().parent / "artifacts"
SHIPPED_SUMS = SHIPPED_DIR / "SHA256SUMS"

_warned: set[str] = set()


class DamagedFileError(ValueError):
    """A file whose bytes do not match its digest (or do not form the file type at all)."""


class DigestMismatchError(DamagedFileError):
    """A file that holds a digest (or is a shipped artefact) whose bytes no longer match it."""


def _sha256(data: bytes | memoryview) -> str:
    return hashlib.sha256(data).hexdigest()


def with_digest(data: bytes) -> bytes:
    """``data`` (a zip archive with an empty end-record comment, as ``torch.save`` writes it) with
    the SHA-256 digest of the archive written into that comment."""
    if len(data) < _EOCD_SIZE or data[-_EOCD_SIZE:-_EOCD_SIZE + 4] != _EOCD or data[-2:] != b"\0\0":
        raise ValueError("not a zip archive with an empty comment (torch.save / torch.jit.save output expected)")
    body = data[:-2]
    comment = MAGIC + _sha256(body).encode("ascii")
    return body + len(comment).to_bytes(2, "little") + comment


def embedded_digest(data: bytes) -> str | None:
    """The digest :func:`with_digest` wrote into ``data``, checked; ``None`` for an archive without
    one (an empty comment). ``DamagedFileError`` (message without the path) when the digest does
    not match, or when ``data`` is neither (a changed comment, a cut file, not a zip archive)."""
    tail = data[-(COMMENT_LEN + _EOCD_SIZE + 64):]
    if MAGIC in tail:
        if len(data) < COMMENT_LEN + _EOCD_SIZE or data[-COMMENT_LEN:-_HEX_LEN] != MAGIC:
            raise DigestMismatchError("damaged: corrupt or truncated (its SHA-256 digest record is changed)")
        length = int.from_bytes(data[-COMMENT_LEN - 2:-COMMENT_LEN], "little")
        eocd = data[-COMMENT_LEN - _EOCD_SIZE:-COMMENT_LEN - _EOCD_SIZE + 4]
        if length != COMMENT_LEN or eocd != _EOCD:
            raise DigestMismatchError("damaged: corrupt or truncated (its zip end record is changed)")
        stored = data[-_HEX_LEN:].decode("ascii", "replace")
        actual = _sha256(memoryview(data)[:-COMMENT_LEN - 2])
        if stored != actual:
            raise DigestMismatchError(f"damaged: SHA-256 {actual[:12]}... does not match its digest {stored[:12]}... "
                                   "(bytes changed since it was written)")
        return stored
    if len(data) < _EOCD_SIZE or data[-_EOCD_SIZE:-_EOCD_SIZE + 4] != _EOCD or data[-2:] != b"\0\0":
        raise DamagedFileError("damaged: corrupt or truncated, or not a torch file (no zip end record)")
    return None


def shipped_sums() -> dict[str, str]:
    """``{file name: sha256}`` of the shipped artefacts (``crrl_mj/artifacts/SHA256SUMS``)."""
    sums: dict[str, str] = {}
    try:
        text = SHIPPED_SUMS.read_text()
    except OSError:
        return sums
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 2 and len(parts[0]) == _HEX_LEN:
            sums[parts[1].lstrip("*")] = parts[0]
    return sums


def _is_shipped(path: Path) -> bool:
    try:
        return path.resolve().parent == SHIPPED_DIR
    except OSError:
        return False


def checked_bytes(path: str | os.PathLike[str], *, what: str = "file") -> tuple[bytes, bool]:
    """``(bytes of path, verified)`` after the digest check of :func:`verified_bytes`, without its
    warning: ``verified`` is False for a file without a digest (not a shipped artefact), which
    the caller reports with :func:`warn_unverified` once it has loaded."""
    path = Path(path)
    data = path.read_bytes()
    try:
        digest = embedded_digest(data)
    except DamagedFileError as exc:
        raise type(exc)(f"{path}: {what} {exc}") from None
    if digest is not None:
        return data, True
    if _is_shipped(path):
        expected = shipped_sums().get(path.name)
        if expected is not None:
            actual = _sha256(data)
            if actual != expected:
                raise DigestMismatchError(f"{path}: shipped {what} damaged: SHA-256 {actual[:12]}... is not the "
                                       f"shipped {expected[:12]}... (crrl_mj/artifacts/SHA256SUMS)")
            return data, True
    return data, False


def warn_unverified(path: str | os.PathLike[str], *, what: str = "file") -> None:
    """One warning line on stderr (once per file and process): ``path`` has no digest."""
    path = Path(path)
    key = str(path.resolve())
    if key not in _warned:
        _warned.add(key)
        print(f"warning: {path}: {what} has no SHA-256 digest (written before digests), so damage cannot be "
              f"detected; add one with: {ADD_DIGEST_COMMAND} {path} NEW", file=sys.stderr)


def verified_bytes(path: str | os.PathLike[str], *, what: str = "file") -> bytes:
    """The bytes of ``path`` after its digest check (see the module docstring).

    ``DamagedFileError`` (one line naming ``path`` and "damaged") when a digest does not match;
    a file without a digest gives one warning line on stderr (once per file and process),
    except a shipped artefact whose bytes match ``SHA256SUMS`` (a shipped artefact that does
    not match is damaged). ``OSError`` propagates (missing or unreadable file).
    """
    data, verified = checked_bytes(path, what=what)
    if not verified:
        warn_unverified(path, what=what)
    return data


def write_sidecar(path: str | os.PathLike[str]) -> Path:
    """Write ``<path>.sha256`` (``sha256sum`` format) for a file without a comment field (ONNX)."""
    from crrl_mj.fsutil import atomic_write

    path = Path(path)
    side = path.with_name(path.name + ".sha256")
    with atomic_write(side, shared=True) as f:
        f.write(f"{_sha256(path.read_bytes())}  {path.name}\n".encode())
    return side


def check_sidecar(path: str | os.PathLike[str], *, what: str = "file") -> bytes:
    """The bytes of ``path`` checked against ``<path>.sha256``; ``DamagedFileError`` naming
    ``path`` when they differ or the digest file is missing or unreadable."""
    path = Path(path)
    side = path.with_name(path.name + ".sha256")
    data = path.read_bytes()
    try:
        stored = side.read_text().split()[0]
    except (OSError, IndexError, UnicodeDecodeError):
        raise DamagedFileError(f"{path}: {what} cannot be checked: its digest file {side} is missing or damaged") from None
    actual = _sha256(data)
    if stored != actual:
        raise DigestMismatchError(f"{path}: {what} damaged: SHA-256 {actual[:12]}... is not {side.name}'s {stored[:12]}...")
    return data


__all__ = ["ADD_DIGEST_COMMAND", "DamagedFileError", "DigestMismatchError", "check_sidecar", "checked_bytes",
           "embedded_digest", "shipped_sums", "verified_bytes", "warn_unverified", "with_digest", "write_sidecar"]
