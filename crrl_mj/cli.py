"""Small helpers shared by the ``key=value`` command lines."""

from __future__ import annotations

import dataclasses
import math
import sys
import typing
from pathlib import Path


class CliError(ValueError):
    """A bad command-line value; the CLIs print it as one line and exit 1."""


#: Seeds the command lines accept: every seed feeds ``np.random`` (which takes [0, 2**32 - 1]),
#: with per-world and per-stage offsets added, so the CLIs stop at 2**31 - 1.
SEED_MAX = 2**31 - 1


def check_value(key: str, value, typ, *, min=None, max=None, choices=None, exclusive_min: bool = False):  # noqa: A002
    """The one check behind every option (CLIs and ``crrl_mj.envs.load``): ``value`` as ``typ``
    or a :class:`CliError` naming the option, the value and what is allowed.

    Types are strict: a bool is never an int or a float, a string is never a bool (``"no"``
    would be truthy), an integral float is accepted as an int, numbers must be finite.
    ``min``/``max`` bound numbers (``exclusive_min``: strictly above ``min``); ``choices``
    lists the allowed values.
    """
    import math
    import numbers

    import numpy as np

    def bad(allowed: str):
        return CliError(f"{key}={value!r}: {allowed}")

    if typ is bool:
        if not isinstance(value, (bool, np.bool_)):
            raise bad("expected a boolean (True/False)")
        value = bool(value)
    elif typ is int:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            raise bad("expected an integer")
        if isinstance(value, float | np.floating):
            if not math.isfinite(value) or value != int(value):
                raise bad("expected an integer")
        value = int(value)
    elif typ is float:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            raise bad("expected a number")
        value = float(value)
        if not math.isfinite(value):
            raise bad("expected a finite number")
    elif typ is str:
        if not isinstance(value, str):
            raise bad("expected a string")
    if min is not None and (value <= min if exclusive_min else value < min) or max is not None and value > max:
        lo = "" if min is None else (f"> {min}" if exclusive_min else f">= {min}")
        hi = "" if max is None else f"<= {max}"
        raise CliError(f"{key}={value!r} must be " + " and ".join(x for x in (lo, hi) if x))
    if choices is not None and value not in choices:
        raise bad(f"valid: {', '.join(map(str, choices))}")
    return value


#: Field-metadata keys :func:`parse_key_values` hands to :func:`check_value`.
CHECK_KEYS = ("min", "max", "choices", "exclusive_min")


def _convert(key: str, raw: str, typ):
    origin = typing.get_origin(typ)
    if typ is bool:
        low = raw.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise CliError(f"{key}={raw!r}: expected a boolean (true/false)")
    if typ in (int, float):
        try:
            value = typ(raw)
        except ValueError:
            raise CliError(f"{key}={raw!r}: expected {typ.__name__}") from None
        if typ is float and not math.isfinite(value):
            raise CliError(f"{key}={raw!r}: expected a finite number")
        return value
    if origin is tuple:
        return tuple(x for x in raw.split(",") if x)
    return raw


def check_distinct_paths(inputs: dict[str, object], outputs: dict[str, object]) -> None:
    """:class:`CliError` when an output path is one of the input files (same file on disk)."""
    for out_key, out in outputs.items():
        if not out:
            continue
        o = Path(str(out))
        for in_key, inp in inputs.items():
            if not inp:
                continue
            i = Path(str(inp))
            same = o.resolve() == i.resolve()
            if not same and o.exists() and i.exists():
                try:
                    same = o.samefile(i)
                except OSError:
                    same = False
            if same:
                raise CliError(f"{out_key}={out}: is the input {in_key}={inp}; write the output elsewhere")


def parse_key_values(argv: list[str], schema: type, *, prog: str, doc: str):
    """Parse ``key=value`` arguments into dataclass ``schema``; ``--help`` prints every field.

    Types come from the annotations (strict booleans, finite numbers), ranges and choices from
    the fields' ``min``/``max``/``choices`` metadata (:func:`check_value`); the schema's
    ``__post_init__`` adds what depends on several fields."""
    fields = {f.name: f for f in dataclasses.fields(schema)}
    hints = typing.get_type_hints(schema)
    if any(a in ("-h", "--help", "help") for a in argv):
        print(f"usage: {prog} [key=value ...]\n\n{doc.strip()}\n\noptions:")
        for name, f in fields.items():
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            help_ = f.metadata.get("help", "")
            print(f"  {name}={default!s:<14} {help_}")
        raise SystemExit(0)
    values = {}
    for arg in argv:
        key, sep, raw = arg.partition("=")
        if not sep:
            raise CliError(f"argument {arg!r} is not key=value; try --help")
        if key not in fields:
            raise CliError(f"unknown option {key!r}; valid options: {', '.join(fields)}")
        values[key] = _convert(key, raw, hints[key])
    for key, f in fields.items():
        rules = {k: f.metadata[k] for k in CHECK_KEYS if k in f.metadata}
        if rules and key in values:
            typ = hints[key]
            values[key] = check_value(key, values[key], typ if typ in (bool, int, float, str) else object, **rules)
    try:
        return schema(**values)
    except (TypeError, ValueError) as exc:
        raise CliError(_one_line(exc)) from None


def _one_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return " ".join(lines) if lines else type(exc).__name__


def fresh_dir(path: str | Path) -> Path:
    """``path`` if it does not exist yet, else ``path_1``, ``path_2``, ...: never overwrite a run."""
    p = Path(path)
    if not p.exists() or (p.is_dir() and not any(p.iterdir())):
        p.mkdir(parents=True, exist_ok=True)
        return p
    k = 1
    while Path(f"{p}_{k}").exists():
        k += 1
    q = Path(f"{p}_{k}")
    q.mkdir(parents=True)
    return q


def run_cli(main, argv: list[str] | None = None) -> int:
    """Run ``main(argv)`` turning CliError/ValueError into one line on stderr and exit 1."""
    try:
        return int(main(sys.argv[1:] if argv is None else argv) or 0)
    except CliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
