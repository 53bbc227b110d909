"""``python -m crrl_mj.train.convert_checkpoint OLD.pt NEW.pt --trust``: convert a trusted old checkpoint.

Checkpoints are read with ``torch.load(weights_only=True)`` (tensors and plain data only), so
opening a file never runs code. Trainer checkpoints written before that stored numpy's and
python's RNG states as pickled numpy objects and are refused with a line naming this command.
This command reads ``OLD.pt`` with ``weights_only=True`` plus an allowlist of data-only globals
(numpy arrays, scalars and dtypes, paths): a file naming anything else is refused unread, so
nothing in it ever runs. ``--trust`` is still required: the data is taken as it is. It writes ``NEW.pt`` with
the RNG states as tensors / plain lists, checks that ``NEW.pt`` loads with
``weights_only=True``, and never overwrites ``OLD.pt`` or an existing ``NEW.pt``.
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


_NUMPY_DATA = ("_reconstruct", "scalar", "ndarray", "dtype")
_PATHS = ("pathlib.PosixPath", "pathlib.WindowsPath", "pathlib.PurePosixPath", "pathlib.PureWindowsPath", "pathlib.Path")


def _convertible(name: str) -> bool:
    """Globals an old checkpoint may hold that only rebuild data (numpy arrays, dtypes, paths)."""
    if name in _PATHS or name.startswith("numpy.dtypes."):
        return True
    return name.startswith("numpy.") and name.rsplit(".", 1)[-1] in _NUMPY_DATA


def _resolve(name: str):
    import importlib

    module, attr = name.rsplit(".", 1)
    return getattr(importlib.import_module(module), attr)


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
        found = torch.serialization.get_unsafe_globals_in_checkpoint(old)
        refused = [name for name in found if not _convertible(name)]
        if refused:
            raise ValueError(f"{old}: holds {', '.join(refused)}, which the converter does not load "
                             f"(it converts numpy arrays, scalars and dtypes and paths only)")
        import numpy as np

        # numpy dtypes rebuild as their numpy.dtypes class, which the scan does not list
        dtype_classes = [getattr(np.dtypes, n) for n in dir(np.dtypes) if n.endswith("DType")]
        with torch.serialization.safe_globals([_resolve(name) for name in found] + dtype_classes):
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


def main(argv: list[str] | None = None) -> int:
    from crrl_mj.cli import one_line_argument_parser, quiet_library_warnings

    quiet_library_warnings()
    parser = one_line_argument_parser(prog="python -m crrl_mj.train.convert_checkpoint",
                                     description=__doc__.split("\n\n", 1)[1], epilog=USAGE_EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("old", type=Path, metavar="OLD.pt", help="the old checkpoint (must be trusted)")
    parser.add_argument("new", type=Path, metavar="NEW.pt", help="where to write the converted checkpoint")
    parser.add_argument("--trust", action="store_true",
                        help="confirm that OLD.pt is trusted: unpickling it runs any code it holds")
    args = parser.parse_args(argv)
    if not args.trust:
        print(f"error: converting {args.old} unpickles it, which runs any code it holds; "
              "pass --trust if you made it or otherwise trust it", file=sys.stderr)
        return 1
    try:
        out = convert(args.old, args.new)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {out} (loads with torch.load(weights_only=True))")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
