"""Atomic file writes: a crash or Ctrl-C never leaves a partial file under the final name.

    with atomic_write(path) as f:      # a binary file in the same folder
        f.write(data)

The data goes to a temporary file next to ``path``, is flushed and fsynced, then moved into
place with ``os.replace`` (atomic on POSIX) and the folder is fsynced so the rename survives a
power cut. On any exception the temporary file is removed and a previous ``path`` is intact.
A failed write (a full disk, a read-only folder) is an ``OSError`` whose message names
``path`` and says that the previous file is intact, also where the writer (e.g. torch's zip
writer: "unexpected pos 704 vs 598") reports it as a ``RuntimeError``.
Pure standard library (used by every subpackage, including the torch-free ``causal``).
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO


@contextmanager
def atomic_write(path: str | os.PathLike[str], *, shared: bool = False) -> Iterator[BinaryIO]:
    """Yield a binary file that becomes ``path`` when the block ends without an exception.

    ``shared=True`` gives the file the usual umask permissions (``mkstemp`` makes it 0600).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise _naming(exc, path) from exc
    try:
        if shared:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise _naming(exc, path) from exc
    except RuntimeError as exc:
        Path(tmp).unlink(missing_ok=True)
        if _disk_full(path.parent) or "unexpected pos" in str(exc) or "iostream" in str(exc):
            raise _naming(OSError(errno.ENOSPC if _disk_full(path.parent) else errno.EIO, str(exc)), path) from exc
        raise
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _disk_full(folder: Path) -> bool:
    try:
        return shutil.disk_usage(folder).free < 1 << 20
    except OSError:
        return False


def _naming(exc: OSError, path: Path) -> OSError:
    """``exc`` as an OSError of the same errno whose one-line message names ``path``."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    if exc.errno == errno.ENOSPC and "space" not in reason.lower():
        reason = f"no space left on device ({reason})"
    prev = "the previous file is intact" if path.exists() else "nothing was written"
    return OSError(exc.errno, f"cannot write {path}: {reason}; {prev}")


def fsync_dir(folder: str | os.PathLike[str]) -> None:
    """Make a rename in ``folder`` durable; a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
