"""``python -m crrl_mj.telemetry``: inspect an MCAP telemetry file or export an episode to CSV.

Exit status: 0 on success (a cut-short file included: it is reported, then read), 1 with a
one-line ``error:`` message on stderr for a missing, corrupt or non-MCAP file, an episode or
vehicle that is not in the file, an --out file that exists without --force or that is the
input file. ``inspect`` on a damaged file (not merely cut short) prints what it recovered
(every CRC-valid chunk, also after the damage) with a ``DAMAGED:`` line, then exits 1.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from .errors import TelemetryFileError, TelemetryWarning
from .reader import Summary, episode_table, format_ranges, summarize

EPILOG = """\
Options are also accepted as key=value like every crrl_mj command line: episode=3 out=ep3.csv
vehicle=v1 force=true json=true verify=true.

examples:
  python -m crrl_mj.telemetry inspect runs/straight_s0/telemetry.mcap
  python -m crrl_mj.telemetry export runs/straight_s0/telemetry.mcap episode=3 out=ep3.csv
  python -m crrl_mj.telemetry export runs/straight_s0/telemetry.mcap --episode 3 --out ep3.csv
  python -m crrl_mj.telemetry export FILE.mcap --episode 0 --vehicle v1 --out ep0_v1.csv --force
"""


_MAX_EPISODE_LINES = 20


def _build_parser() -> argparse.ArgumentParser:
    from crrl_mj.cli import one_line_argument_parser

    parser = one_line_argument_parser(
        prog="python -m crrl_mj.telemetry",
        description="Inspect crrl_mj MCAP telemetry files and export episodes to CSV. "
        "Files are CRC-checked; a file cut short by a crash is read up to its last complete "
        "chunk and reported as CUT SHORT; a corrupt file is refused (exit 1).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                     parser_class=type(parser))
    inspect = commands.add_parser(
        "inspect",
        help="summarise a file: channels, message counts, episodes, duration, metadata",
        description="Print the channels (schema, message count), episodes and steps, "
        "duration and run metadata of FILE, and whether it was cut short.",
    )
    inspect.add_argument("file", type=Path, metavar="FILE.mcap", help="the MCAP file to read")
    inspect.add_argument(
        "--json", action="store_true", help="print the summary as JSON instead of text"
    )
    inspect.add_argument(
        "--verify", action="store_true",
        help="decode and CRC-check every chunk and message instead of answering from the "
        "summary section (the default for a complete file whose CRCs all check; a cut-short "
        "or damaged file is always scanned in full)",
    )
    export = commands.add_parser(
        "export",
        help="write one episode's per-step telemetry table to CSV",
        description="Write the per-step telemetry of one episode (one row per step and "
        "vehicle; position/velocity/action flattened to _x/_y/_z, _steer/_throttle) to CSV.",
    )
    export.add_argument("file", type=Path, metavar="FILE.mcap", help="the MCAP file to read")
    export.add_argument("--episode", type=int, required=True, metavar="N", help="episode index")
    export.add_argument("--out", type=Path, required=True, metavar="CSV", help="output CSV path")
    export.add_argument(
        "--vehicle", default=None, metavar="V", help="only this vehicle (e.g. v1); default all"
    )
    export.add_argument(
        "--force", action="store_true", help="overwrite --out if it already exists"
    )
    return parser


def _format_summary(summary: Summary) -> str:
    lines = [f"file: {summary.path}"]
    for problem in summary.damage:
        lines.append(f"DAMAGED: {problem}")
    if summary.damage:
        lines.append(
            f"recovered: {summary.message_count} CRC-checked messages in {summary.chunk_count} chunks"
            + (f", plus {summary.orphan_messages} whose channel record was lost"
               if summary.orphan_messages else "")
        )
    if summary.truncated:
        lines.append(
            "CUT SHORT: the writer did not finish (crash or full disk); showing every complete "
            "chunk, the messages after the last one are lost"
        )
    lines.append(
        f"duration: {summary.duration_s:.3f} s   messages: {summary.message_count}   "
        f"chunks: {summary.chunk_count}"
    )
    steps = sum(summary.steps_per_episode.values())
    lines.append(
        f"episodes: {len(summary.episodes)} ({format_ranges(summary.episodes)})   "
        f"steps: {steps}   vehicles: {', '.join(summary.vehicles) or 'none'}"
    )
    shown = list(summary.steps_per_episode.items())
    for episode, n in shown[:_MAX_EPISODE_LINES]:
        lines.append(f"  episode {episode}: {n} steps")
    if len(shown) > _MAX_EPISODE_LINES:
        lines.append(f"  ... {len(shown) - _MAX_EPISODE_LINES} more episodes")
    lines.append("channels:")
    width = max((len(t) for t in summary.channels), default=0)
    for channel in summary.channels.values():
        lines.append(
            f"  {channel.topic:<{width}}  {channel.message_count:>8}  "
            f"{channel.schema_name} ({channel.message_encoding})"
        )
    lines.append("metadata (run):")
    if not summary.metadata:
        lines.append("  (none)")
    for key, value in summary.metadata.items():
        lines.append(f"  {key}: {value}")
    for name, record in summary.other_metadata.items():
        lines.append(f"metadata ({name}):")
        for key, value in record.items():
            lines.append(f"  {key}: {value}")
    return "\n".join(lines)


def _summary_json(summary: Summary) -> str:
    data = {
        "path": summary.path,
        "truncated": summary.truncated,
        "duration_s": summary.duration_s,
        "message_count": summary.message_count,
        "chunk_count": summary.chunk_count,
        "episodes": summary.episodes,
        "steps_per_episode": {str(k): v for k, v in summary.steps_per_episode.items()},
        "vehicles": summary.vehicles,
        "channels": {
            c.topic: {"schema": c.schema_name, "encoding": c.message_encoding,
                      "messages": c.message_count}
            for c in summary.channels.values()
        },
        "metadata": summary.metadata,
        "other_metadata": summary.other_metadata,
        "damage": list(summary.damage),
        "orphan_messages": summary.orphan_messages,
    }
    return json.dumps(data, indent=2)


def _inspect(args: argparse.Namespace) -> int:
    summary = summarize(args.file, recover=True, from_summary=not args.verify)
    print(_summary_json(summary) if args.json else _format_summary(summary))
    if summary.damage:  # reported in full above; still an error: the file is not intact
        print(f"error: {summary.path}: damaged, not merely cut short (see DAMAGED above); recovered "
              f"{summary.message_count} CRC-checked messages in {summary.chunk_count} chunks", file=sys.stderr)
        return 1
    return 0


def _export(args: argparse.Namespace) -> int:
    from crrl_mj.cli import CliError, check_distinct_paths
    from crrl_mj.fsutil import atomic_write

    out: Path = args.out
    try:
        check_distinct_paths({"FILE": args.file}, {"--out": out})
    except CliError as exc:
        raise _UsageError(f"{exc} (--force never overwrites the input)") from None
    if out.exists() and not args.force:
        raise _UsageError(f"{out} already exists; pass --force to overwrite it")
    if out.exists() and out.is_dir():
        raise _UsageError(f"--out {out} is a folder; give a .csv file path")
    try:
        table = episode_table(args.file, episode=args.episode, vehicle=args.vehicle)
    except ValueError as exc:
        raise _UsageError(str(exc)) from None
    # temp file + rename: never a half-written CSV under the requested name, nor a temp file
    # left behind when writing fails (full disk, read-only folder)
    with atomic_write(out, shared=True) as f:
        f.write(table.to_csv(index=False).encode())
    print(f"wrote {len(table)} rows x {len(table.columns)} columns to {out}")
    return 0


class _UsageError(Exception):
    pass


#: key=value spellings (the idiom of every other crrl_mj command line) of the flags above.
_KEY_VALUE_OPTIONS = {"episode": "--episode", "out": "--out", "vehicle": "--vehicle"}
_KEY_VALUE_FLAGS = {"json": "--json", "verify": "--verify", "force": "--force"}


def _key_values_to_flags(argv: Sequence[str]) -> list[str]:
    """``episode=3 out=ep.csv force=true`` -> ``--episode 3 --out ep.csv --force``, so this CLI
    takes key=value options like the others (the ``--flag`` forms keep working). A FILE path
    containing ``=`` still works: only the known keys are translated."""
    out: list[str] = []
    for arg in argv:
        key, sep, value = arg.partition("=")
        if sep and key in _KEY_VALUE_OPTIONS:
            out += [_KEY_VALUE_OPTIONS[key], value]
        elif sep and key in _KEY_VALUE_FLAGS:
            flag = value.strip().lower()
            if flag not in ("true", "false"):
                raise _UsageError(f"{arg!r}: {key} takes true or false")
            out += [_KEY_VALUE_FLAGS[key]] if flag == "true" else []
        else:
            out.append(arg)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    from crrl_mj.cli import quiet_library_warnings

    quiet_library_warnings()
    try:
        argv = _key_values_to_flags(sys.argv[1:] if argv is None else argv)
    except _UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    args = _build_parser().parse_args(argv)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TelemetryWarning)
        try:
            status = _inspect(args) if args.command == "inspect" else _export(args)
        except (TelemetryFileError, _UsageError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = 1
        except OSError as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = 1
    for warning in caught:
        if issubclass(warning.category, TelemetryWarning):
            print(f"warning: {warning.message}", file=sys.stderr)
        else:
            warnings.showwarning(
                warning.message, warning.category, warning.filename, warning.lineno
            )
    return status
