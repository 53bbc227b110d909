"""Recovery dynamics of a training run, from its MCAP logs and outputs (the recovery targets of docs/recovery.md).

Run: ``python benchmarks/bench_recovery_dynamics.py RUN_DIR [--vehicle v2] [--plot PATH]``
(or ``--wall`` / ``--offroad``: the crafted-scene tables behind the default hold and the
lane-seeking off-road candidates, see below) where ``RUN_DIR`` is a ``python -m crrl_mj.train`` run folder (``<out>/<task>``). Prints,
each with its target:

- share of recoveries lasting one step (<= 25 %) and the median recovery duration (5-30 steps),
  from the ``/{v}/recovery`` events of ``train_logs/session_*/*.mcap``;
- the longest continuous contact of any ego (<= 40 steps), from the telemetry rows;
- R^2 of episode reward against contact steps over the run's episodes (<= 0.8), telemetry;
- the critic's value explained variance over the last 20 PPO iterations (>= 0.5), from
  ``history.json`` (or the checkpoint's history while the run is still going);

then the recovery diagnostics (duration histogram per trigger, success / timeout shares,
reverse usage, respawns) and writes the four-panel plot (default:
``RUN_DIR/recovery_diagnostics.png``). Exit code 0 whatever the figures: this reports.

``--wall``: for holds 1 (paper), 12, 30, 40 (default), 50 and both selectors, 10 seeded trials
of :func:`crrl_mj.train.recovery_scenes.wall_trial` (V2 pinned nose-first against a building):
how many backed off >= 1 m and succeeded, the distance backed off and the duration.

``--offroad``: for the lane-seeking off-road candidates (default) and the paper's speed pools
(``off_road_candidates="pool"``) and both selectors, 10 seeded trials of
:func:`crrl_mj.train.recovery_scenes.offroad_trial` (V2 3-4 m beside its lane, on the
sidewalk, 10-20 km/h): how many were back within 2 m with a success inside the timeout, the
final lane offset and the duration.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from crrl_mj.eval.metrics import recovery_diagnostics, recovery_table
from crrl_mj.train.plots import plot_recovery_diagnostics


def _history(run: Path) -> list[dict]:
    path = run / "history.json"
    if path.is_file():
        return json.loads(path.read_text())
    last = run / "checkpoints" / "last.pt"
    if last.is_file():  # the run is still going: its last checkpoint carries the history
        from crrl_mj.train.policy import load_checkpoint

        return list(load_checkpoint(last)["crrl_mj"].get("history", []))
    return []


def _check(value: float, low: float, high: float) -> str:
    if not math.isfinite(value):
        return "n/a"
    return "met" if low <= value <= high else "MISSED"


def wall_table(trials: int = 10) -> None:
    """Print the wall-scene figures per hold and selector."""
    from crrl_mj.train.recovery import RecoveryConfig
    from crrl_mj.train.recovery_scenes import wall_scene_env, wall_trial

    env = wall_scene_env()
    print(f"{'rules':16s} {'selector':20s} {'>=1 m + success':>15s} {'backed off m (min/median)':>26s} "
          f"{'duration (median)':>18s}")
    try:
        for hold in (1, 12, 30, 40, 50):
            config = (RecoveryConfig.paper_literal(trigger_on_off_road=False) if hold == 1
                      else RecoveryConfig(trigger_on_off_road=False, recovery_hold=hold))
            label = "paper-literal" if hold == 1 else f"hold {hold}" + (" (default)" if hold == 40 else "")
            for selector in ("heuristic_cycling", "causal_risk_ranked"):
                res = [wall_trial(env, seed, selector, config) for seed in range(trials)]
                good = sum(b >= 1.0 and o == "success" for b, o, _ in res)
                backed = [b for b, _, _ in res]
                print(f"{label:16s} {selector:20s} {good:>9d}/{trials:<5d} "
                      f"{min(backed):>12.2f} / {np.median(backed):<11.2f} "
                      f"{np.median([d for _, _, d in res]):>12.0f}")
    finally:
        env.close()


def offroad_table(trials: int = 10) -> None:
    """Print the off-road-scene figures per candidate rule and selector."""
    from crrl_mj.train.recovery import RecoveryConfig
    from crrl_mj.train.recovery_scenes import offroad_trial, wall_scene_env

    env = wall_scene_env()
    print(f"{'off-road candidates':28s} {'selector':20s} {'back <2 m + success':>19s} "
          f"{'start / final offset m (median)':>32s} {'duration (median, max)':>23s}")
    try:
        rows = [(mode + (" (default)" if mode == "lane_seek" else " (paper)"),
                 RecoveryConfig(off_road_candidates=mode)) for mode in ("lane_seek", "pool")]
        # a trial's first hold takes the pool's first seeker: each default seeker alone too
        rows += [(f"seeker {a:.0f} deg, {t:.2f} alone", RecoveryConfig(lane_seek_pool=((a, t),)))
                 for a, t in RecoveryConfig().lane_seek_pool]
        for label, config in rows:
            for selector in ("heuristic_cycling", "causal_risk_ranked"):
                res = [offroad_trial(env, seed, selector, config) for seed in range(trials)]
                good = sum(o == "success" and f < 2.0 and d < config.timeout_steps for _, f, o, d in res)
                durations = [d for *_, d in res]
                print(f"{label:28s} {selector:20s} {good:>13d}/{trials:<5d} "
                      f"{np.median([a for a, *_ in res]):>17.2f} / {np.median([f for _, f, *_ in res]):<12.2f} "
                      f"{np.median(durations):>14.1f}, {max(durations):<6d}")
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, nargs="?", help="run folder <out>/<task>")
    parser.add_argument("--wall", action="store_true", help="print the wall-scene table instead")
    parser.add_argument("--offroad", action="store_true", help="print the off-road-scene table instead")
    parser.add_argument("--vehicle", default="v2", help="the learner whose recoveries count (default v2)")
    parser.add_argument("--plot", type=Path, default=None)
    args = parser.parse_args()
    if args.wall or args.offroad:
        if args.wall:
            wall_table()
        if args.offroad:
            offroad_table()
        return
    if args.run is None:
        parser.error("give a run folder (or --wall / --offroad)")
    run = args.run
    files = sorted((run / "train_logs").glob("session_*/*.mcap"))
    if not files:
        raise SystemExit(f"{run}: no train_logs/session_*/*.mcap (not a crrl_mj.train run folder?)")
    config = run / "config.json"
    max_steps = json.loads(config.read_text())["config"]["max_steps"] if config.is_file() else 1
    # per-episode figures from finished episodes only (a running run is mid-episode)
    diag = recovery_diagnostics(files, vehicles=("v1", "v2"), recovery_vehicles=(args.vehicle,),
                                min_steps=max_steps)
    history = _history(run)
    ev = [float(h["value_explained_variance"]) for h in history if "value_explained_variance" in h]
    last20 = [x for x in ev[-20:] if math.isfinite(x)]
    ev_mean = float(np.mean(last20)) if last20 else float("nan")
    longest = max((v["longest_contact"] for v in diag["vehicles"].values()), default=0)
    r2 = diag["vehicles"].get(args.vehicle, {}).get("reward_vs_contact_r2", float("nan"))
    episodes = diag["vehicles"].get(args.vehicle, {}).get("episodes", 0)

    print(f"run: {run}  ({len(files)} MCAP files, {episodes} finished episodes of {args.vehicle}, "
          f"{len(history)} PPO iterations)")
    print(f"{'figure':58s} {'value':>10s}  target      verdict")
    rows = [
        ("share of recoveries lasting 1 step", 100 * diag["one_step_share"], "<= 25 %", 0.0, 25.0, "%"),
        ("median recovery duration (steps)", diag["median_duration"], "5-30", 5.0, 30.0, ""),
        ("longest continuous contact, any ego (steps)", float(longest), "<= 40", 0.0, 40.0, ""),
        (f"R^2 episode reward vs contact steps ({args.vehicle})", r2, "<= 0.8", -math.inf, 0.8, ""),
        (f"value explained variance, last {len(last20)} iterations", ev_mean, ">= 0.5", 0.5, math.inf, ""),
    ]
    for name, value, target, low, high, unit in rows:
        print(f"{name:58s} {value:9.3f}{unit:1s}  {target:10s}  {_check(value, low, high)}")
    if ev:
        print("value explained variance per iteration (last 20): "
              + " ".join(f"{x:.2f}" for x in ev[-20:]))
    print(f"\nrecovery diagnostics ({args.vehicle}):")
    print(recovery_table(diag))
    print("\ncontact and respawns (both egos):")
    for v, figures in sorted(diag["vehicles"].items()):
        print(f"  {v}: episodes {figures['episodes']}, collisions (onsets) {figures['collisions']}, "
              f"contact steps {figures['contact_steps']}, longest contact {figures['longest_contact']}, "
              f"respawned rows {figures['respawned_rows']}, R^2 reward~contact {figures['reward_vs_contact_r2']:.3f}")
    print(f"  respawn events of {args.vehicle} by reason: {diag['respawns'] or 'none'} "
          f"(respawned telemetry rows above count both egos)")
    plot = args.plot or run / "recovery_diagnostics.png"
    plot_recovery_diagnostics(diag, plot, vehicle=args.vehicle, title=f"Recovery diagnostics: {run}")
    print(f"\nplot: {plot}")


if __name__ == "__main__":
    main()
