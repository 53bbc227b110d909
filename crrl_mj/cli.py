"""Small helpers shared by the ``key=value`` command lines."""

from __future__ import annotations

import dataclasses
import sys
import typing
from pathlib import Path


class CliError(ValueError):
    """A bad command-line value; the CLIs print it as one line and exit 1."""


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
            return typ(raw)
        except ValueError:
            raise CliError(f"{key}={raw!r}: expected {typ.__name__}") from None
    if origin is tuple:
        return tuple(x for x in raw.split(",") if x)
    return raw


def parse_key_values(argv: list[str], schema: type, *, prog: str, doc: str):
    """Parse ``key=value`` arguments into dataclass ``schema``; ``--help`` prints every field."""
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
    try:
        return schema(**values)
    except (TypeError, ValueError) as exc:
        raise CliError(str(exc)) from None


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
