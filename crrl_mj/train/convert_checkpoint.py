"""``python -m crrl_mj.train.convert_checkpoint OLD.pt NEW.pt --trust``: convert a trusted old checkpoint;
``... --add-digest OLD.pt NEW.pt``: the same file with its SHA-256 digest added.

Checkpoints are read with ``torch.load(weights_only=True)`` (tensors and plain data only), so
opening a file never runs code. Trainer checkpoints written before that stored numpy's and
python's RNG states as pickled numpy objects and are refused with a line naming this command.
This command reads ``OLD.pt`` with ``weights_only=True`` plus an allowlist of exact
(module, name) pairs of data-only globals (numpy's array and scalar rebuild functions, numeric
dtypes, pathlib paths: :func:`convertible_globals`, each mapped to its object by this module,
nothing allowed by a package prefix): a file naming anything else is refused unread, so
nothing in it ever runs. ``--trust`` is still required: the data is taken as it is. It writes ``NEW.pt`` with
the RNG states as tensors / plain lists, checks that ``NEW.pt`` loads with
``weights_only=True``, and never overwrites ``OLD.pt`` or an existing ``NEW.pt``.

``--add-digest`` takes a checkpoint, driver or frozen encoder file written before files held a
SHA-256 digest (which load with a warning line): it checks that the file loads as one (plain
data, the project's schema), then writes ``NEW.pt`` as the same bytes plus the digest in the
zip archive's comment, so the weights are bit for bit the same (:mod:`crrl_mj.digest`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

USAGE_EPILOG = "example: python -m crrl_mj.train.convert_checkpoint runs/old/last.pt runs/old/last_v2.pt --trust"


def plain(obj: Any) -> Any:
    """``obj`` with numpy arrays/scalars as tensors/Python numbers and paths as strings."""
    import numpy as np
    import torch

    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [plain(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(plain(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


#: numpy dtype classes whose pickles rebuild a numeric dtype (no object dtype: its arrays
#: would hold pickled objects)
_NUMPY_DTYPE_CLASSES = ("BoolDType", "Int8DType", "Int16DType", "Int32DType", "Int64DType", "UInt8DType",
                        "UInt16DType", "UInt32DType", "UInt64DType", "Float16DType", "Float32DType", "Float64DType",
                        "LongDType", "ULongDType", "LongLongDType", "ULongLongDType", "IntDType", "UIntDType",
                        "ByteDType", "UByteDType", "ShortDType", "UShortDType")


def convertible_globals() -> dict[str, Any]:
    """The exact ``module.name`` globals an old checkpoint may hold, each mapped to the object
    the project's own code takes from numpy / pathlib (never imported by the file's string):
    numpy's array and scalar rebuild functions under both their numpy 1 (``numpy.core``) and
    numpy 2 (``numpy._core``) names, ``numpy.ndarray``, ``numpy.dtype``, numeric dtype classes,
    and pathlib's path classes. Nothing under a package prefix is allowed."""
    import pathlib

    import numpy as np

    multiarray = np._core.multiarray if hasattr(np, "_core") else np.core.multiarray
    allowed: dict[str, Any] = {"numpy.ndarray": np.ndarray, "numpy.dtype": np.dtype}
    for package in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[f"{package}._reconstruct"] = multiarray._reconstruct
        allowed[f"{package}.scalar"] = multiarray.scalar
    for name in _NUMPY_DTYPE_CLASSES:
        if hasattr(np.dtypes, name):
            allowed[f"numpy.dtypes.{name}"] = getattr(np.dtypes, name)
    for name in ("Path", "PosixPath", "WindowsPath", "PurePath", "PurePosixPath", "PureWindowsPath"):
        allowed[f"pathlib.{name}"] = getattr(pathlib, name)
    return allowed


def convert(old: str | Path, new: str | Path) -> Path:
    """Convert the trusted checkpoint ``old`` into ``new`` (see the module docstring)."""
    import torch

    from crrl_mj.train.policy import load_checkpoint
    from crrl_mj.train.trainer import atomic_torch_save, plain_rng_state

    old, new = Path(old), Path(new)
    if not old.is_file():
        raise ValueError(f"{old}: no such checkpoint")
    if new.exists():
        if new.resolve() == old.resolve():
            raise ValueError(f"NEW={new} is the input file; write the converted checkpoint to another path")
        raise ValueError(f"NEW={new} already exists; choose another path (nothing is overwritten)")
    try:
        # weights_only unpickling with a short allowlist of data-only globals: old files hold numpy
        # RNG arrays and paths, never code, so nothing in them is executed even with --trust
        allowed = convertible_globals()
        found = torch.serialization.get_unsafe_globals_in_checkpoint(old)
        refused = [name for name in found if name not in allowed]
        if refused:
            raise ValueError(f"{old}: holds {', '.join(refused[:5])}, which the converter does not load "
                             f"(it converts numpy arrays, scalars and numeric dtypes and paths only)")
        # every allowed global under its exact name: numpy dtypes rebuild as their numpy.dtypes
        # class, which the scan does not list
        with torch.serialization.safe_globals([(obj, name) for name, obj in allowed.items()]):
            payload = torch.load(old, map_location="cpu", weights_only=True)
    except ValueError:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure means "not a checkpoint"
        raise ValueError(f"{old}: not a readable checkpoint: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None
    if not isinstance(payload, dict) or not isinstance(payload.get("crrl_mj"), dict):
        raise ValueError(f"{old}: not a crrl_mj checkpoint (no crrl_mj entry)")
    meta = dict(payload["crrl_mj"])
    if "rng" in meta:
        meta["rng"] = plain_rng_state(meta["rng"])
    payload["crrl_mj"] = meta
    payload = plain(payload)
    atomic_torch_save(payload, new)
    try:
        load_checkpoint(new)
    except ValueError as exc:
        new.unlink(missing_ok=True)
        raise ValueError(f"{old}: holds objects that cannot be stored as plain data: {exc}") from None
    return new


def add_digest(old: str | Path, new: str | Path) -> Path:
    """Write ``new`` as ``old``'s bytes with a SHA-256 digest (see the module docstring)."""
    import io

    import torch

    from crrl_mj.digest import embedded_digest, with_digest
    from crrl_mj.fsutil import atomic_write
    from crrl_mj.perception.encoder import FORMAT as ENCODER_FORMAT
    from crrl_mj.perception.encoder import FrozenEncoder
    from crrl_mj.train.policy import load_checkpoint

    old, new = Path(old), Path(new)
    if not old.is_file():
        raise ValueError(f"{old}: no such file")
    if new.exists():
        raise ValueError(f"NEW={new} already exists; choose another path (nothing is overwritten)")
    data = old.read_bytes()
    if embedded_digest(data) is not None:
        raise ValueError(f"{old}: already holds a SHA-256 digest; nothing to add")
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any failure means "not a plain-data torch file"
        raise ValueError(f"{old}: not a plain-data torch file (convert an old checkpoint with --trust first): "
                         f"{type(exc).__name__}") from None
    encoder = isinstance(payload, dict) and payload.get("format") == ENCODER_FORMAT
    load = FrozenEncoder.load if encoder else load_checkpoint
    load(old)  # the schema check of what the file is (one-line errors); nothing is built from a name
    with atomic_write(new) as f:
        f.write(with_digest(data))
    load(new)
    return new


def main(argv: list[str] | None = None) -> int:
    from crrl_mj.cli import one_line_argument_parser, quiet_library_warnings

    quiet_library_warnings()
    parser = one_line_argument_parser(prog="python -m crrl_mj.train.convert_checkpoint",
                                     description=__doc__.split("\n\n", 1)[1], epilog=USAGE_EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("old", type=Path, metavar="OLD.pt", help="the old checkpoint (must be trusted)")
    parser.add_argument("new", type=Path, metavar="NEW.pt", help="where to write the converted checkpoint")
    parser.add_argument("--trust", action="store_true",
                        help="confirm that OLD.pt is trusted (its data is taken as it is)")
    parser.add_argument("--add-digest", action="store_true",
                        help="write OLD.pt's bytes with a SHA-256 digest added (files from before digests)")
    args = parser.parse_args(argv)
    if args.add_digest:
        try:
            out = add_digest(args.old, args.new)
        except (ValueError, OSError, RuntimeError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        print(f"wrote {out} (the same bytes as {args.old} plus its SHA-256 digest)")
        return 0
    if not args.trust:
        print(f"error: converting {args.old} takes the numpy arrays and paths it holds as they are "
              "(nothing else is decoded); pass --trust if you made it or otherwise trust it", file=sys.stderr)
        return 1
    try:
        out = convert(args.old, args.new)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {out} (loads with torch.load(weights_only=True), SHA-256 digest inside)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
