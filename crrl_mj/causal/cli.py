"""``python -m crrl_mj.causal fit|inspect`` (key=value options, like the training CLI)."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

USAGE = """\
usage:
  python -m crrl_mj.causal fit LOGS... out=MODEL.npz [option=value ...]
  python -m crrl_mj.causal inspect MODEL.npz [image=GRAPH.png] [force=true]
  python -m crrl_mj.causal validate LOGS... [folds=5] [plot=RELIABILITY.png] [interventions=TABLE.csv]
  python -m crrl_mj.causal convert OLD.pkl NEW.npz --trust [--force]

fit: read driving logs (.mcap through crrl_mj.telemetry.reader, or .csv/.parquet tables in
the reader's long format), build the causal table, refine the expert DAG, fit the CPDs,
compile the risk tables and save one model file (arrays + JSON, SHA-256 checked on load).
inspect: print node/edge counts, edge families, CPD sizes, fit metadata and example risk
queries; optionally draw the graph to an image.
validate: leave-episodes-out calibration of the collision risk the arbiter ranks by (Brier
skill over the base rate, AUC, a reliability plot), action sensitivity on held-out
recovery-speed states (risk spread over the very-slow pool, reverse vs forward, exact ties),
and, given interventions= (the CSV of python -m crrl_mj.envs.intervention), the
interventional table with Spearman's rho overall and within one direction and the
shuffled-model control. It ends with one PASS/FAIL line per criterion and exits 2 when any
criterion fails (0 when all pass, 1 on bad input).
convert: rewrite a model file of the old pickle format in the current format. Reading a
pickle through a data-only allowlist (pgmpy/networkx/numpy classes; any other global is refused
unread): --trust is required, since the data is taken as it is.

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
    "out": Option(str, None, "fit: output model file (.npz; required; refuses to overwrite)", ("fit",)),
    "time_budget_s": Option(_positive_float, 60.0, "fit: wall-clock bound on structure learning, s", ("fit",)),
    "max_iter": Option(_positive_int, 200, "fit: max hill-climbing iterations", ("fit",)),
    "refine": Option(_bool, True, "fit: refine the expert DAG by structure learning (never changes the "
                     "outcome CPDs; validate fits without it)", ("fit",)),
    "ess": Option(_positive_float, 10.0, "fit: equivalent sample size of the tabular CPD prior", ("fit",)),
    "prior": Option(_choice("marginal", "BDeu"), "marginal", "fit/validate: tabular CPD prior, marginal or BDeu",
                    ("fit", "validate")),
    "vehicle": Option(_choice("v1", "v2"), "v2", "fit/validate: car for risk queries", ("fit", "validate")),
    "kalman": Option(_bool, True, "fit/validate: Kalman-filtered TTC (false: finite differences)", ("fit", "validate")),
    "folds": Option(_positive_int, 5, "validate: episode folds (leave-episodes-out)", ("validate",)),
    "plot": Option(str, None, "validate: reliability plot image (.png)", ("validate",)),
    "interventions": Option(str, None, "fit: forced-rollout tables (python -m crrl_mj.envs.intervention "
                            "mode=collect; comma-separated) fitted into the collision CPD; validate: the "
                            "table to check the model against", ("fit", "validate")),
    "intervention_weight": Option(_positive_float, None, "fit: weight of one forced rollout against one logged "
                                  "step (default: the outcome horizon, 20; crrl_mj.causal.model."
                                  "INTERVENTION_WEIGHT)", ("fit",)),
    "baselines": Option(_bool, True, "validate: also fit the state_only and shuffled-label baselines per fold and "
                        "compare them with the full model on held-out recovery decisions", ("validate",)),
    "fit_interventions": Option(str, None, "validate: forced-rollout tables fitted into every fold's collision CPD "
                                "(as fit interventions=); keep them apart from the interventions= check table",
                                ("validate",)),
    "labels": Option(_choice("observed", "shuffled"), "observed", "fit: observed | shuffled (the outcome labels "
                     "permuted across episodes and cars, crrl_mj.causal.baselines.shuffled_labels, and the forced "
                     "rollouts' outcomes across rows: a control model with no skill, the evaluation's condition Ds)",
                     ("fit",)),
    "shuffle_seed": Option(int, 0, "fit: seed of the labels=shuffled permutation", ("fit",)),
    "image": Option(str, None, "inspect: draw the graph to this image file (.png/.svg/.pdf)", ("inspect",)),
    "trust": Option(_bool, False, "convert: the old file is trusted (required; its data is taken as it is)",
                    ("convert",)),
    "force": Option(_bool, False, "fit/inspect/validate/convert: allow replacing an existing output file",
                    ("fit", "inspect", "validate", "convert")),
}
#: Flag spellings accepted as key=true.
FLAGS = {"--force": "force", "--trust": "trust"}


#: Exit status of ``validate`` when it ran but a printed criterion failed (errors exit 1).
CRITERIA_FAILED = 2


class CliError(Exception):
    """A user error: printed as one line, exit status 1."""


def _usage() -> str:
    lines = [
        f"  {name}=<{o.default if o.default is not None else '...'}>".ljust(25) + " " + o.help
        for name, o in OPTIONS.items()
    ]
    return USAGE.format(options="\n".join(lines))


def parse_args(command: str, argv: Sequence[str]) -> tuple[list[str], dict[str, Any]]:
    """Split positionals from key=value options and type-check the options."""
    positional: list[str] = []
    options = {k: o.default for k, o in OPTIONS.items() if command in o.commands}
    for arg in argv:
        if arg in FLAGS and FLAGS[arg] in options:
            options[FLAGS[arg]] = True
            continue
        if arg.startswith("--"):
            raise CliError(f"unknown flag {arg!r} for {command}; allowed: "
                           + (", ".join(f for f, k in FLAGS.items() if k in options) or "none"))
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


def _check_output(path: Path, force: bool, inputs: Sequence[str | Path] = ()) -> None:
    """Refuse an output that is an input (whatever ``force`` says), exists without
    ``force``, or lies in a missing or read-only folder."""
    try:
        resolved = path.resolve()
        same = [str(i) for i in inputs if Path(i).resolve() == resolved]
    except OSError:
        same = []
    if same:
        raise CliError(f"output {path} is also an input file; choose another path")
    if path.exists() and not force:
        raise CliError(f"{path} exists; pass force=true to replace it")
    if path.is_dir():
        raise CliError(f"output {path} is a folder")
    if not path.parent.exists():
        raise CliError(f"output folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise CliError(f"cannot write {path}: permission denied")
    # the real test (read-only mounts, /proc, root on a read-only folder): create a file there
    import tempfile

    try:
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.", suffix=".probe"):
            pass
    except OSError as exc:
        raise CliError(f"cannot write {path}: {exc.strerror or exc}") from None


def _check_logs(logs: Sequence[str]) -> None:
    for log_path in logs:
        p = Path(log_path)
        if not p.is_file():
            raise CliError(f"no such log file: {log_path}")
        if p.suffix.lower() not in (".mcap", ".csv", ".parquet"):
            raise CliError(f"unsupported log type {log_path} (use .mcap, .csv or .parquet)")
        if p.stat().st_size == 0:
            raise CliError(f"log file {log_path} is empty")


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _read_table(logs: Sequence[str], kalman: bool):
    from crrl_mj.causal import preprocess

    try:
        long = preprocess.load_logs(logs)
        return preprocess.table_from_telemetry(long, kalman=kalman)
    except CliError:
        raise
    except Exception as exc:  # TelemetryFileError, ValueError, OSError, parser errors: one line
        raise CliError(f"cannot read logs: {_one_line(exc)}") from None


def _read_interventions(spec: str | None):
    """The forced-rollout tables named by ``interventions=`` (comma-separated), concatenated;
    a one-line error for a missing file or a table without the columns the fit needs."""
    if not spec:
        return None
    import pandas as pd

    from crrl_mj.causal import preprocess

    frames = []
    for name in spec.split(","):
        path = Path(name)
        if not path.is_file():
            raise CliError(f"no such interventions table: {name}")
        try:
            frame = pd.read_csv(path)
        except (ValueError, OSError) as exc:
            raise CliError(f"cannot read interventions table {name}: {_one_line(exc)}") from None
        missing = [c for c in preprocess.INTERVENTION_COLUMNS if c not in frame.columns]
        if missing:
            raise CliError(f"interventions table {name} lacks columns {missing} "
                           "(write it with python -m crrl_mj.envs.intervention mode=collect)")
        frames.append(frame)
    return pd.concat(frames, ignore_index=True)


def cmd_fit(argv: Sequence[str]) -> int:
    logs, opts = parse_args("fit", argv)
    if not logs:
        raise CliError("fit needs at least one log file")
    if not opts["out"]:
        raise CliError("fit needs out=MODEL.npz")
    out = Path(opts["out"])
    _check_logs(logs)
    _check_output(out, opts["force"], logs)
    table = _read_table(logs, opts["kalman"])
    from crrl_mj.causal import model

    if table.empty:
        raise CliError("cannot read logs: they hold no telemetry rows")
    interventions = _read_interventions(opts["interventions"])
    if opts["labels"] == "shuffled":
        from crrl_mj.causal import baselines

        table = baselines.shuffled_labels(table, seed=opts["shuffle_seed"])
        if interventions is not None:
            interventions = baselines.shuffled_interventions(interventions, seed=opts["shuffle_seed"])
    extra_kw = {} if opts["intervention_weight"] is None else {"intervention_weight": opts["intervention_weight"]}
    try:
        fitted = model.fit_risk_model(
            table,
            refine=opts["refine"],
            time_budget_s=opts["time_budget_s"],
            max_iter=opts["max_iter"],
            equivalent_sample_size=opts["ess"],
            prior=opts["prior"],
            vehicle=opts["vehicle"],
            interventions=interventions,
            **extra_kw,
        )
    except ValueError as exc:
        raise CliError(f"cannot fit: {_one_line(exc)}") from None
    if interventions is not None:
        fitted.metadata["interventions"] = opts["interventions"].split(",")
    fitted.metadata["logs"] = [str(p) for p in logs]
    fitted.metadata["labels"] = opts["labels"]
    if opts["labels"] == "shuffled":
        fitted.metadata["shuffle_seed"] = opts["shuffle_seed"]
    try:
        fitted.save(out, overwrite=opts["force"])
    except OSError as exc:
        raise CliError(f"cannot write {out}: {exc.strerror or _one_line(exc)}") from None
    md = fitted.metadata
    counts = md["outcome_counts"]
    v = opts["vehicle"]
    print(
        f"saved {out}: {fitted.network.number_of_nodes()} nodes, "
        f"{fitted.network.number_of_edges()} edges ({len(md['edges_added'])} learned), "
        f"{md['rows']} rows, {md['episodes']} episodes, {v} collisions {counts[f'{v}_collision_now']} steps, "
        f"{md['interventional_rollouts']} forced rollouts, structure {md['structure_seconds']} s"
        f"{' (time budget hit)' if md['structure_timed_out'] else ''}, CPDs {md['cpd_seconds']} s"
    )
    return 0


#: Example queries for ``inspect``: the worked example of the paper plus a far-away car.
_CLEAR = {"obstacle_m": 20.0, "obstacle_closing_mps": 0.0, "obstacle_class": "none"}
EXAMPLE_STATES = {
    "stopped, car 1 m ahead, wall 3 m behind": {
        "speed_kmh": 0.0, "distance_m": 6.0, "ttc_s": float("inf"), "other_motion": "stopped", "in_contact": False,
        "front_obstacle_m": 1.0, "front_obstacle_closing_mps": 0.0, "front_obstacle_class": "vehicle",
        "rear_obstacle_m": 3.0, "rear_obstacle_closing_mps": 0.0, "rear_obstacle_class": "wall"},
    "stopped, pedestrian 0.3 m behind, road ahead clear": {
        "speed_kmh": 0.0, "distance_m": 30.0, "ttc_s": float("inf"), "other_motion": "crossing", "in_contact": False,
        **{f"front_{k}": x for k, x in _CLEAR.items()},
        "rear_obstacle_m": 0.3, "rear_obstacle_closing_mps": 0.2, "rear_obstacle_class": "pedestrian"},
    "cruising, other car far, nothing in the way": {
        "speed_kmh": 18.0, "distance_m": 60.0, "ttc_s": float("inf"), "other_motion": "away", "in_contact": False,
        **{f"{side}_{k}": x for side in ("front", "rear") for k, x in _CLEAR.items()}},
}  # fmt: skip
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
        _check_output(image, opts["force"], paths)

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
    print("collision parents: " + ", ".join(summary["collision_parents"]))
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


def cmd_convert(argv: Sequence[str]) -> int:
    paths, opts = parse_args("convert", argv)
    if len(paths) != 2:
        raise CliError("convert needs OLD and NEW file paths")
    src, dst = Path(paths[0]), Path(paths[1])
    if not src.is_file():
        raise CliError(f"no such model file: {src}")
    if not opts["trust"]:
        raise CliError(f"convert reads {src} as a pickle (data-only allowlist): pass --trust only for a file you trust")
    _check_output(dst, opts["force"], [src])
    from crrl_mj.causal import model

    try:
        model.convert_pickle(src, dst, trust=True, overwrite=opts["force"])
    except (ValueError, OSError) as exc:
        raise CliError(_one_line(exc)) from None
    print(f"converted {src} -> {dst}")
    try:
        model.RiskModel.load(dst)
    except ValueError as exc:
        print(f"note: {_one_line(exc)}")
    return 0


def cmd_validate(argv: Sequence[str]) -> int:
    logs, opts = parse_args("validate", argv)
    if not logs:
        raise CliError("validate needs at least one log file")
    _check_logs(logs)
    plot = Path(opts["plot"]) if opts["plot"] else None
    if plot is not None:
        _check_output(plot, opts["force"], logs)
    inter = Path(opts["interventions"]) if opts["interventions"] else None
    if inter is not None and not inter.is_file():
        raise CliError(f"no such interventions table: {inter}")
    from crrl_mj.causal import validation

    table = _read_table(logs, opts["kalman"])
    episodes = table["episode"].nunique() if "episode" in table else 0
    if episodes < opts["folds"]:
        raise CliError(f"validate needs at least folds={opts['folds']} episodes, the logs hold {episodes}")
    fit_inter = _read_interventions(opts["fit_interventions"])
    report = validation.cross_validate(
        table, folds=opts["folds"], vehicle=opts["vehicle"], refine=False, prior=opts["prior"],
        baselines=opts["baselines"], interventions=fit_inter,
    )
    print(validation.format_report(report))
    criteria = validation.report_criteria(report)
    if plot is not None:
        validation.reliability_plot(report, plot)
        print(f"reliability plot: {plot}")
    if inter is not None:
        import pandas as pd

        try:
            check = validation.interventional_check(pd.read_csv(inter))
        except (ValueError, KeyError, OSError) as exc:
            raise CliError(f"cannot read interventions table {inter}: {_one_line(exc)}") from None
        print(validation.format_interventions(check))
        criteria += validation.intervention_criteria(check)
        if opts["baselines"]:
            comp = _compare_on_forced_rollouts(table, fit_inter, check["rows"], opts)
            print(validation.format_comparison(comp))
            criteria += validation.comparison_criteria(comp)
    print(validation.format_criteria(criteria))
    return 0 if all(c.passed for c in criteria) else CRITERIA_FAILED


def _compare_on_forced_rollouts(table, fit_inter, rows, opts):
    """Full, state_only and shuffled-label models fitted on all the logs (+ ``fit_interventions``),
    scored on the check table's forced rollouts (held out: other states, another seed)."""
    import numpy as np

    from crrl_mj.causal import baselines, model, preprocess, validation

    try:
        extra = None
        if fit_inter is not None:
            extra = preprocess.intervention_rows(fit_inter)
            extra["weight"] *= model.INTERVENTION_WEIGHT
            base = float(fit_inter["collisions"].sum() / fit_inter["rollouts"].sum())
        else:
            rec = validation.recovery_states(table, opts["vehicle"])
            base = float(np.nanmean(rec[f"{opts['vehicle']}_collision"].to_numpy(float))) if len(rec) else 0.0
        kw = {"refine": False, "prior": opts["prior"], "vehicle": opts["vehicle"]}
        models = {
            "full": model.fit_risk_model(table, interventions=fit_inter, **kw),
            "state_only": baselines.StateOnlyModel(opts["vehicle"]).fit(table, extra),
            "shuffled": model.fit_risk_model(
                baselines.shuffled_labels(table), **kw,
                interventions=None if fit_inter is None else baselines.shuffled_interventions(fit_inter)),
        }
        return validation.interventional_comparison(rows, models, base_rate=base)
    except (KeyError, ValueError) as exc:
        raise CliError(f"cannot compare the baselines on the interventions table: {_one_line(exc)}") from None


COMMANDS = {"fit": cmd_fit, "inspect": cmd_inspect, "validate": cmd_validate, "convert": cmd_convert}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    from crrl_mj.cli import quiet_library_warnings

    quiet_library_warnings()
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if argv else 1
    command, rest = argv[0], argv[1:]
    import warnings

    # warnings (e.g. a cut-short MCAP the reader recovers from) as one line each
    warnings.showwarning = lambda message, category, *a, **k: print(f"warning: {message}", file=sys.stderr)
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
