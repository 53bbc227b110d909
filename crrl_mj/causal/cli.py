"""``python -m crrl_mj.causal fit|inspect`` (key=value options, like the training CLI)."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

USAGE = """\
usage:
  python -m crrl_mj.causal fit LOGS... out=MODEL.pkl [option=value ...]
  python -m crrl_mj.causal inspect MODEL.pkl [image=GRAPH.png] [force=true]

fit: read driving logs (.mcap through crrl_mj.telemetry.reader, or .csv/.parquet tables in
the reader's long format), build the causal table, refine the expert DAG, fit the CPDs,
compile the risk tables and save one model file.
inspect: print node/edge counts, edge families, CPD sizes, fit metadata and example risk
queries; optionally draw the graph to an image.

options:
{options}
"""


def _bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise ValueError("expected true or false")


def _positive_float(text: str) -> float:
    x = float(text)
    if not x > 0:
        raise ValueError("expected a number > 0")
    return x


def _positive_int(text: str) -> int:
    x = int(text)
    if x <= 0:
        raise ValueError("expected an integer > 0")
    return x


def _choice(*choices: str) -> Callable[[str], str]:
    def parse(text: str) -> str:
        if text not in choices:
            raise ValueError(f"expected one of {list(choices)}")
        return text

    return parse


@dataclass(frozen=True)
class Option:
    parse: Callable[[str], Any]
    default: Any
    help: str
    commands: tuple[str, ...]


OPTIONS: dict[str, Option] = {
    "out": Option(str, None, "fit: output model file (required; refuses to overwrite)", ("fit",)),
    "time_budget_s": Option(_positive_float, 60.0, "fit: wall-clock bound on structure learning, s", ("fit",)),
    "max_iter": Option(_positive_int, 200, "fit: max hill-climbing iterations", ("fit",)),
    "refine": Option(_bool, True, "fit: refine the expert DAG by structure learning", ("fit",)),
    "ess": Option(_positive_float, 10.0, "fit: equivalent sample size of the CPD prior", ("fit",)),
    "prior": Option(_choice("BDeu", "marginal"), "BDeu", "fit: CPD prior, BDeu or marginal", ("fit",)),
    "vehicle": Option(_choice("v1", "v2"), "v2", "fit: default car for risk queries", ("fit",)),
    "kalman": Option(_bool, True, "fit: Kalman-filtered TTC (false: finite differences)", ("fit",)),
    "image": Option(str, None, "inspect: draw the graph to this image file (.png/.svg/.pdf)", ("inspect",)),
    "force": Option(_bool, False, "fit/inspect: allow replacing an existing output file", ("fit", "inspect")),
}


class CliError(Exception):
    """A user error: printed as one line, exit status 1."""


def _usage() -> str:
    lines = [
        f"  {name}=<{o.default if o.default is not None else '...'}>".ljust(26) + o.help
        for name, o in OPTIONS.items()
    ]
    return USAGE.format(options="\n".join(lines))


def parse_args(command: str, argv: Sequence[str]) -> tuple[list[str], dict[str, Any]]:
    """Split positionals from key=value options and type-check the options."""
    positional: list[str] = []
    options = {k: o.default for k, o in OPTIONS.items() if command in o.commands}
    for arg in argv:
        if "=" not in arg:
            positional.append(arg)
            continue
        key, _, value = arg.partition("=")
        if key not in options:
            allowed = ", ".join(options)
            raise CliError(f"unknown option {key!r} for {command}; allowed: {allowed}")
        try:
            options[key] = OPTIONS[key].parse(value)
        except ValueError as exc:
            raise CliError(f"bad value {value!r} for {key}: {exc}") from None
    return positional, options


def _check_output(path: Path, force: bool) -> None:
    if path.exists() and not force:
        raise CliError(f"{path} exists; pass force=true to replace it")
    if not path.parent.exists():
        raise CliError(f"output folder {path.parent} does not exist")


def cmd_fit(argv: Sequence[str]) -> int:
    logs, opts = parse_args("fit", argv)
    if not logs:
        raise CliError("fit needs at least one log file")
    if not opts["out"]:
        raise CliError("fit needs out=MODEL.pkl")
    out = Path(opts["out"])
    _check_output(out, opts["force"])
    for log_path in logs:
        if not Path(log_path).is_file():
            raise CliError(f"no such log file: {log_path}")
        if Path(log_path).suffix.lower() not in (".mcap", ".csv", ".parquet"):
            raise CliError(f"unsupported log type {log_path} (use .mcap, .csv or .parquet)")

    from crrl_mj.causal import model, preprocess

    try:
        long = preprocess.load_logs(logs)
        table = preprocess.table_from_telemetry(long, kalman=opts["kalman"])
    except (ValueError, OSError, ImportError) as exc:
        raise CliError(f"cannot read logs: {exc}") from None
    fitted = model.fit_risk_model(
        table,
        refine=opts["refine"],
        time_budget_s=opts["time_budget_s"],
        max_iter=opts["max_iter"],
        equivalent_sample_size=opts["ess"],
        prior=opts["prior"],
        vehicle=opts["vehicle"],
    )
    fitted.metadata["logs"] = [str(p) for p in logs]
    fitted.save(out, overwrite=opts["force"])
    md = fitted.metadata
    print(
        f"saved {out}: {fitted.network.number_of_nodes()} nodes, "
        f"{fitted.network.number_of_edges()} edges ({len(md['edges_added'])} learned), "
        f"{md['rows']} rows, structure {md['structure_seconds']} s"
        f"{' (time budget hit)' if md['structure_timed_out'] else ''}, CPDs {md['cpd_seconds']} s"
    )
    return 0


#: Example queries for ``inspect``: the worked example of the paper plus a far-away car.
EXAMPLE_STATES = {
    "slow, other car close": {"speed_kmh": 3.0, "distance_m": 7.0},
    "stopped, other car close, closing": {"speed_kmh": 0.0, "distance_m": 7.0, "ttc_s": 2.5, "approaching": True},
    "cruising, other car far": {"speed_kmh": 18.0, "distance_m": 60.0, "ttc_s": float("inf")},
}
EXAMPLE_CANDIDATES = ((0.0, -0.3), (-0.3, -0.3), (0.3, -0.3), (0.0, 0.4), (-0.4, 0.35), (0.4, 0.35))


def draw_graph(network: Any, path: Path) -> None:
    """Draw the DAG with nodes coloured by category (matplotlib Agg, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import networkx as nx

    from crrl_mj.causal import graph

    def category(node: str) -> str:
        if node in graph.SHARED_NODES:
            return "spatial"
        suffix = node[3:]
        if suffix in graph.ACTION_SUFFIXES:
            return "action"
        if suffix.endswith(("_prev", "_next")):
            return "temporal"
        if suffix in ("speed_cat", "accel_cat"):
            return "state"
        if suffix in ("collision", "off_road", "respawned", "failure"):
            return "outcome"
        return "reward"

    colours = {"action": "#6fa8dc", "state": "#93c47d", "outcome": "#e06666",
               "reward": "#f6b26b", "temporal": "#8e7cc3", "spatial": "#b7b7b7"}  # fmt: skip
    g = nx.DiGraph(network.edges())
    g.add_nodes_from(network.nodes())
    pos = nx.spring_layout(g, seed=0, k=1.2)
    fig, ax = plt.subplots(figsize=(18, 12))
    nx.draw_networkx(
        g, pos, ax=ax, node_color=[colours[category(n)] for n in g.nodes],
        node_size=900, font_size=7, arrowsize=8, edge_color="#888888",
    )  # fmt: skip
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def cmd_inspect(argv: Sequence[str]) -> int:
    paths, opts = parse_args("inspect", argv)
    if len(paths) != 1:
        raise CliError("inspect needs exactly one model file")
    image = Path(opts["image"]) if opts["image"] else None
    if image is not None:
        _check_output(image, opts["force"])

    import numpy as np

    from crrl_mj.causal.model import RiskModel

    try:
        fitted = RiskModel.load(paths[0])
    except FileNotFoundError:
        raise CliError(f"no such model file: {paths[0]}") from None
    except ValueError as exc:
        raise CliError(str(exc)) from None
    summary = fitted.summary()
    print(f"model {paths[0]}: {summary['nodes']} nodes, {summary['edges']} edges, "
          f"{summary['cpd_cells_total']} CPD cells, default vehicle {summary['vehicle']}")  # fmt: skip
    print("edge families: " + ", ".join(
        f"{fam} {'ok' if ok else 'MISSING'}" for fam, ok in summary["families_present"].items()
    ))  # fmt: skip
    print("largest CPDs (cells): " + ", ".join(
        f"{n} {c}" for n, c in list(summary["cpd_cells"].items())[:8]
    ))  # fmt: skip
    for key, value in summary["metadata"].items():
        print(f"  {key}: {value}")
    cands = np.array(EXAMPLE_CANDIDATES)
    print("example queries, P(collision=1 | action, state) for (steer, throttle):")
    for name, state in EXAMPLE_STATES.items():
        result = fitted.risk(state, cands)
        cells = ", ".join(
            f"({s:+.1f},{t:+.2f}) {p:.3f}{'' if ok else ' invalid'}"
            for (s, t), p, ok in zip(cands, result.collision, result.valid, strict=True)
        )
        print(f"  {name}: {cells}")
    if image is not None:
        draw_graph(fitted.network, image)
        print(f"graph drawn to {image}")
    return 0


COMMANDS = {"fit": cmd_fit, "inspect": cmd_inspect}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if argv else 1
    command, rest = argv[0], argv[1:]
    if any(a in ("-h", "--help") for a in rest):
        print(_usage())
        return 0
    if command not in COMMANDS:
        print(f"error: unknown command {command!r}; use one of {list(COMMANDS)}", file=sys.stderr)
        return 1
    try:
        return COMMANDS[command](rest)
    except CliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
