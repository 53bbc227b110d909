"""Small helpers shared by the ``key=value`` command lines."""

from __future__ import annotations

import dataclasses
import math
import sys
import typing
from pathlib import Path

#: Libraries whose deprecation notices are about their own API churn, not about anything a
#: crrl_mj user did (e.g. pgmpy 1.1's ``StructureScore`` FutureWarning at import).
NOISY_LIBRARIES = ("pgmpy", "torch", "tensorboard", "gymnasium", "pettingzoo", "networkx",
                   "dm_control", "absl", "hydra", "omegaconf", "ray", "pygame", "moviepy", "mcap")


def quiet_library_warnings() -> None:
    """Hide third-party DeprecationWarning / PendingDeprecationWarning / FutureWarning at the
    command lines' entry points (every ``crrl_mj`` CLI calls this first).

    Only those three categories and only from :data:`NOISY_LIBRARIES`; every other warning,
    ours included, is shown. A user who wants them back passes ``-W`` to Python (any
    ``-W`` / ``PYTHONWARNINGS`` setting disables this filter) or sets
    ``CRRL_MJ_LIBRARY_WARNINGS=1``. Tests and library use are unaffected (nothing is filtered
    on import)."""
    import os
    import warnings

    if sys.warnoptions or os.environ.get("CRRL_MJ_LIBRARY_WARNINGS"):
        return
    for library in NOISY_LIBRARIES:
        for category in (DeprecationWarning, PendingDeprecationWarning, FutureWarning):
            warnings.filterwarnings("ignore", category=category, module=rf"{library}(\..*)?$")


def one_line_argument_parser(**kwargs):
    """An ``argparse.ArgumentParser`` that reports a usage error like every other crrl_mj
    command line: one ``error: ...; see PROG --help`` line on stderr and exit status 1 (plain
    argparse prints the usage block and exits 2). Sub-parsers made with
    ``add_subparsers(parser_class=type(parser))`` behave the same."""
    import argparse

    class OneLineArgumentParser(argparse.ArgumentParser):
        def error(self, message: str):  # type: ignore[override]
            self.exit(1, f"error: {message}; see {self.prog} --help\n")

    return OneLineArgumentParser(**kwargs)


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


def convert_value(key: str, raw: str, typ):
    """``raw`` (the text after ``key=``) as ``typ``: the one conversion every key=value CLI uses
    (booleans true/false/yes/no/on/off/1/0, finite numbers, comma lists for tuples); a
    :class:`CliError` naming the key and the value otherwise."""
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
    quiet_library_warnings()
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
        values[key] = convert_value(key, raw, hints[key])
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


#: Written (exclusively, ``O_CREAT | O_EXCL``) into every run folder :func:`fresh_dir` makes:
#: whoever creates it owns the folder. JSON: host, pid, time and the scheduler job identity.
CLAIM_FILE = ".crrl_run.json"

#: Environment variables naming the scheduler job a process belongs to, first match wins. A
#: requeued SLURM job keeps its job id (and an array task its array job id + task id), so a
#: requeued job can find the folder it claimed before (:func:`claimed_dirs`). ``CRRL_JOB_ID``
#: is for other schedulers: set it to anything that stays the same across a job's restarts.
JOB_ID_VARS = (("SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID"), ("SLURM_JOB_ID",), ("CRRL_JOB_ID",),
               ("SUBMITIT_LOCAL_JOB_ID",))


def job_identity(environ=None) -> str:
    """The scheduler job this process runs in (``""`` outside one); see :data:`JOB_ID_VARS`."""
    import os

    env = os.environ if environ is None else environ
    for names in JOB_ID_VARS:
        if all(env.get(n) for n in names):
            return ":".join(f"{n}={env[n]}" for n in names)
    return ""


def _claim(q: Path) -> bool:
    """Make ``q`` (or take it if it exists and is empty) and own it by creating
    :data:`CLAIM_FILE` exclusively; False when it exists with anything in it or another
    process won the claim."""
    import json
    import os
    import socket
    import time

    try:
        os.mkdir(q)
    except FileExistsError:
        if not q.is_dir():
            return False
        try:
            if os.listdir(q):
                return False
        except OSError:
            return False
    try:
        fd = os.open(q / CLAIM_FILE, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:  # another process claimed it between our listdir and open
        return False
    with os.fdopen(fd, "w") as f:
        json.dump({"host": socket.gethostname(), "pid": os.getpid(), "time": time.time(),
                   "job": job_identity()}, f)
    return True


def fresh_dir(path: str | Path) -> Path:
    """``path`` if it does not exist yet (or is an empty folder), else ``path_1``, ``path_2``,
    ...: never overwrite a run, and never share one.

    Safe under concurrency: a folder belongs to the process that creates its
    :data:`CLAIM_FILE` (``os.open`` with ``O_EXCL``, atomic on local and NFSv3+ file systems),
    so processes started together (a SLURM array, a Hydra multirun) get distinct folders.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    k = 0
    while True:
        q = p if k == 0 else Path(f"{p}_{k}")
        if _claim(q):
            return q
        k += 1


#: The lock file of a run folder: a process running in the folder holds an exclusive
#: ``flock`` on it for its lifetime (released by the kernel when the process ends, also when it
#: is killed), so no second process runs in the same folder (:func:`lock_run_dir`).
LOCK_FILE = ".crrl_run.lock"
_held_locks: dict[str, int] = {}


def lock_run_dir(folder: str | Path) -> bool:
    """Take the exclusive lock of run folder ``folder`` for this process (see :data:`LOCK_FILE`);
    True when taken (or already held here), False when another running process holds it.
    Where ``flock`` is unavailable (not POSIX) it always succeeds."""
    import os

    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return True
    key = str(Path(folder).resolve())
    if key in _held_locks:
        return True
    try:
        fd = os.open(Path(folder) / LOCK_FILE, os.O_CREAT | os.O_RDWR, 0o644)
    except OSError as exc:
        raise OSError(exc.errno, f"cannot lock the run folder {folder}: {exc.strerror}") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return False
    os.set_inheritable(fd, False)
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    _held_locks[key] = fd
    return True


def lock_holder(folder: str | Path) -> str:
    """The pid written into ``folder``'s lock file by the process holding it ("" if unknown)."""
    try:
        return (Path(folder) / LOCK_FILE).read_text().strip()
    except OSError:
        return ""


def unlock_run_dir(folder: str | Path) -> None:
    """Release this process's lock of ``folder`` (a no-op if it holds none)."""
    import os

    fd = _held_locks.pop(str(Path(folder).resolve()), None)
    if fd is not None:
        os.close(fd)


def fresh_locked_dir(path: str | Path) -> Path:
    """:func:`fresh_dir` of ``path``, locked by this process (:func:`lock_run_dir`)."""
    while True:
        q = fresh_dir(path)
        if lock_run_dir(q):
            return q


def claimed_dirs(path: str | Path, identity: str) -> list[Path]:
    """The folders ``path``, ``path_<k>`` that :func:`fresh_dir` made for job ``identity``
    (empty for ``identity == ""``: outside a scheduler job nothing is resumed by itself)."""
    import json

    if not identity:
        return []
    p = Path(path)
    candidates = [p] + sorted(p.parent.glob(p.name + "_*"), key=lambda q: q.name) if p.parent.is_dir() else []
    out = []
    for q in candidates:
        if q != p and not q.name[len(p.name) + 1:].isdigit():
            continue
        try:
            claim = json.loads((q / CLAIM_FILE).read_text())
        except (OSError, ValueError):
            continue
        if isinstance(claim, dict) and claim.get("job") == identity:
            out.append(q)
    return out


def run_cli(main, argv: list[str] | None = None) -> int:
    """Run ``main(argv)`` turning CliError/ValueError into one line on stderr and exit 1."""
    try:
        return int(main(sys.argv[1:] if argv is None else argv) or 0)
    except CliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
