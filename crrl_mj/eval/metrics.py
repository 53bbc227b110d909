"""Per-episode evaluation metrics, computed from MCAP telemetry files only.

One row per (episode, vehicle) of a file, read with :func:`crrl_mj.telemetry.episode_table`
(``/{v}/telemetry``) and :func:`crrl_mj.telemetry.recovery_events` (``/{v}/recovery``). Nothing
comes from in-memory counters, so a metric can always be recomputed from the logs.

Definitions (the steps of an episode are its telemetry rows with ``step >= 1``: the results
of the executed actions; step 0 is the reset and only gives the start position):

========================== ==================================================================
``steps``                  number of control steps
``stalled_pct``            100 x share of steps with ``speed_kmh < 0.5`` (the paper's "stalled"
                           speed; the recovery's stall *trigger* additionally needs 50 such
                           steps in a row, this metric counts every slow step)
``off_road_pct``           100 x share of steps with ``off_road`` true
``distance_m``             path length of the chassis in the ground plane: sum of
                           ``hypot(dx, dy)`` between consecutive rows (step 0 included); a jump
                           into a row flagged ``respawned`` (an ego put back at its spawn) is not
                           driven distance and is left out
``reward``                 sum of the telemetry ``reward`` over the steps (the env's reward mode:
                           the causal reward of docs/training.md in evaluation, the paper's literal sum)
``driving_reward``         the same sum without the recovery-only terms: the ``velocity`` and
                           ``collision`` terms of the ``/{v}/reward`` channel (what any car
                           earns, recovering or not); NaN when the file logs no reward terms
``mean_speed_kmh``         mean ``speed_kmh`` over the steps
``collisions``             collision events: steps whose ``collision`` is true and the previous
                           step's is not (a contact lasting several steps counts once)
``collision_steps``        steps with ``collision`` true
``longest_contact``        longest run of consecutive steps with ``collision`` true
``respawns``               steps flagged ``respawned`` after the reset (an ego put back at its
                           spawn by the respawn rules, docs/recovery.md)
``recoveries``             recovery ``start`` events
``successful_recoveries``  ``end`` events with outcome ``success`` (speed > 5 km/h)
``timeouts``               ``end`` events with outcome ``timeout``
``interrupted``            recoveries still running when the episode ended
``success_rate_pct``       100 x successful / started recoveries; NaN without recoveries
``failed_recoveries``      every failure of the recovery to free the car, a respawn counted as
                           one: timed-out recoveries, recoveries ended by a respawn, and respawns
                           with no recovery running (a contact respawn outside recovery). A
                           respawn that follows a timed-out recovery (on its step or the next)
                           is that timeout, not a second failure
``success_rate_incl_respawns_pct``
                           100 x successful / (successful + failed_recoveries): the success rate
                           with every respawn a failure; NaN when neither happened, and for a
                           vehicle no recovery module drove (condition A's V2, every V1)
``recovery_actions``       recovery ``action`` events (control steps under recovery)
``recovering_steps``       telemetry steps flagged ``recovering`` (cross-check of the above)
``reverse_actions``        recovery ``action`` events whose executed throttle is negative
``mean_recovery_duration`` mean ``duration_steps`` of the finished (success or timeout)
                           recoveries, steps; NaN when none finished
``zero_recovery``          no recovery started in the episode
``max_speed_kmh``          highest finite ``speed_kmh`` of the steps
``diverged``               the physics broke in the episode: a step flagged
                           ``physics_diverged``, a non-finite speed, or a speed above
                           :data:`MAX_PLAUSIBLE_SPEED_KMH`. Reports leave such episodes out
                           (:func:`crrl_mj.eval.report.exclude_invalid`)
========================== ==================================================================
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from crrl_mj.telemetry import episode_table, iter_messages, read_metadata, recovery_events, schemas

STALL_SPEED_KMH = 0.5
"""The paper's stalled speed: below 0.5 km/h."""

MAX_PLAUSIBLE_SPEED_KMH = 150.0
"""Faster than this is a physics blow-up (the car tops out at 60 km/h on full drive); the same
bound as :data:`crrl_mj.envs.task.MAX_PLAUSIBLE_SPEED_KMH`, repeated so that the metrics need
no simulator import. Logs written before the env flagged ``physics_diverged`` are caught by it."""


@dataclass(frozen=True)
class Metric:
    """A per-episode metric column: its label in the paper's tables and its good direction."""

    name: str
    label: str
    unit: str = ""
    lower_is_better: bool = False

    @property
    def title(self) -> str:
        return f"{self.label} ({self.unit})" if self.unit else self.label


METRICS: dict[str, Metric] = {
    m.name: m
    for m in (
        Metric("stalled_pct", "Stalled", "%", lower_is_better=True),
        Metric("off_road_pct", "Off-road", "%", lower_is_better=True),
        Metric("distance_m", "Distance", "m"),
        Metric("reward", "Reward"),
        Metric("driving_reward", "Driving reward"),
        Metric("mean_speed_kmh", "Velocity", "km/h"),
        Metric("collisions", "Collisions", lower_is_better=True),
        Metric("collision_steps", "Collision steps", lower_is_better=True),
        Metric("longest_contact", "Longest contact", "steps", lower_is_better=True),
        Metric("respawns", "Respawns", lower_is_better=True),
        Metric("recoveries", "Recoveries/episode"),
        Metric("successful_recoveries", "Successful recoveries"),
        Metric("timeouts", "Timed-out recoveries"),
        Metric("interrupted", "Interrupted recoveries"),
        Metric("success_rate_pct", "Success rate", "%"),
        Metric("failed_recoveries", "Failed recoveries (respawn = failure)", lower_is_better=True),
        Metric("success_rate_incl_respawns_pct", "Success rate, respawn = failure", "%"),
        Metric("recovery_actions", "Recovery actions"),
        Metric("recovering_steps", "Recovering steps"),
        Metric("reverse_actions", "Reverse recovery actions"),
        Metric("mean_recovery_duration", "Avg recovery duration", "steps", lower_is_better=True),
        Metric("zero_recovery", "Zero-recovery episode"),
        Metric("max_speed_kmh", "Max speed", "km/h"),
        Metric("diverged", "Diverged episode", lower_is_better=True),
    )
}
"""Every per-episode metric, in the order of ``episodes.csv``."""

CORE_METRICS: tuple[str, ...] = (
    "reward", "distance_m", "mean_speed_kmh", "stalled_pct", "off_road_pct", "collisions",
)
"""The metrics of the statistics table (the paper's five plus collisions, RQ5)."""

METRIC_COLUMNS: tuple[str, ...] = ("episode", "vehicle", "steps", *METRICS)


def _telemetry_metrics(table: pd.DataFrame) -> pd.DataFrame:
    """Driving metrics per (episode, vehicle) from an :func:`episode_table` frame."""
    rows = []
    for (episode, vehicle), group in table.groupby(["episode", "vehicle"], sort=True):
        group = group.sort_values("step", kind="stable")
        steps = group[group["step"] >= 1]
        n = len(steps)
        speed = _numeric(steps, "speed_kmh")
        finite_speed = speed[np.isfinite(speed)]
        off_road = _bool_column(steps, "off_road")
        collision = _bool_column(steps, "collision")
        onsets = collision & ~np.concatenate(([False], collision[:-1]))
        reward = _numeric(steps, "reward")
        max_speed = float(finite_speed.max()) if len(finite_speed) else float("nan")
        diverged = bool(_bool_column(steps, "physics_diverged").any()
                        or ("speed_kmh" in steps and len(finite_speed) < n)  # null = non-finite
                        or (len(finite_speed) and max_speed > MAX_PLAUSIBLE_SPEED_KMH))
        rows.append({
            "episode": int(episode),
            "vehicle": str(vehicle),
            "steps": n,
            "stalled_pct": _pct(np.count_nonzero(finite_speed < STALL_SPEED_KMH), len(finite_speed)),
            "off_road_pct": _pct(np.count_nonzero(off_road), n),
            "distance_m": _path_length(group),
            "reward": float(np.nansum(reward)) if n else 0.0,
            "mean_speed_kmh": float(finite_speed.mean()) if len(finite_speed) else float("nan"),
            "collisions": int(np.count_nonzero(onsets)),
            "collision_steps": int(np.count_nonzero(collision)),
            "longest_contact": _longest_run(collision),
            "respawns": int(np.count_nonzero(_bool_column(steps, "respawned"))),
            "recovering_steps": int(np.count_nonzero(_bool_column(steps, "recovering"))),
            "max_speed_kmh": max_speed,
            "diverged": diverged,
        })
    return pd.DataFrame(rows)


def _longest_run(flags: np.ndarray) -> int:
    """Longest run of consecutive True values."""
    longest = run = 0
    for flag in np.asarray(flags, dtype=bool).tolist():
        run = run + 1 if flag else 0
        longest = max(longest, run)
    return longest


def _executed_throttle(value: object) -> float:
    if isinstance(value, (list, tuple)) and len(value) == 2 and value[1] is not None:
        return float(value[1])
    return float("nan")


def _numeric(frame: pd.DataFrame, name: str) -> np.ndarray:
    """A column as float64 (None/JSON null -> NaN); all-NaN when the column is missing."""
    if name not in frame:
        return np.full(len(frame), np.nan)
    return pd.to_numeric(frame[name], errors="coerce").to_numpy(np.float64)


def _bool_column(frame: pd.DataFrame, name: str) -> np.ndarray:
    if name not in frame:
        return np.zeros(len(frame), dtype=bool)
    values = frame[name]
    return values.fillna(False).astype(bool).to_numpy()


def _pct(count: int, total: int) -> float:
    return 100.0 * count / total if total else float("nan")


def _path_length(group: pd.DataFrame) -> float:
    if "position_x" not in group or "position_y" not in group:
        return float("nan")
    x, y = _numeric(group, "position_x"), _numeric(group, "position_y")
    if len(x) < 2:
        return 0.0
    segment = np.hypot(np.diff(x), np.diff(y))
    jumped = _bool_column(group, "respawned")[1:]  # the reset row is step 0, never a jump target
    keep = np.isfinite(segment) & ~jumped
    return float(segment[keep].sum())


def _recovery_metrics(events: pd.DataFrame) -> pd.DataFrame:
    """Recovery counts per (episode, vehicle) from a :func:`recovery_events` frame."""
    columns = ["episode", "vehicle", "recoveries", "successful_recoveries", "timeouts",
               "interrupted", "recovery_actions", "reverse_actions", "mean_recovery_duration",
               "failed_recoveries"]
    if events.empty:
        return pd.DataFrame(columns=columns)
    rows = []
    for (episode, vehicle), group in events.groupby(["episode", "vehicle"], sort=True):
        kind = group["event"].astype(str)
        ends = group[kind == "end"]
        outcome = ends["outcome"].where(ends["outcome"].notna(), None)
        finished = ends[outcome.isin(["success", "timeout"])]
        durations = pd.to_numeric(finished["duration_steps"], errors="coerce").dropna()
        starts = int((kind == "start").sum())
        respawn_ends = int((outcome.isna() & (ends["reason"] == "respawn")).sum()) if "reason" in ends else 0
        respawns = group[kind == "respawn"]
        # a respawn after a timed-out recovery is that timeout (whatever rule asked for it: a
        # contact respawn on the timeout's step or the next is the same incident); one that ended
        # a running recovery is that recovery's end; any other respawn is a failure on its own
        timeout_steps = set(pd.to_numeric(ends.loc[outcome == "timeout", "step"], errors="coerce").dropna().astype(int))
        reasons = respawns["reason"] if "reason" in respawns else pd.Series("", index=respawns.index)
        steps = pd.to_numeric(respawns["step"], errors="coerce").fillna(-10).astype(int)
        after_timeout = steps.isin(timeout_steps) | (steps - 1).isin(timeout_steps)
        outside = int(((reasons != "failed_recovery") & ~after_timeout).sum())
        timeouts = int((outcome == "timeout").sum())
        rows.append({
            "episode": int(episode),
            "vehicle": str(vehicle),
            "recoveries": starts,
            "successful_recoveries": int((outcome == "success").sum()),
            "timeouts": timeouts,
            # an "end" without outcome, or a start never ended (the file ended first)
            "interrupted": max(starts - len(finished), 0),
            "recovery_actions": int((kind == "action").sum()),
            "reverse_actions": _reverse_count(group[kind == "action"]),
            "mean_recovery_duration": float(durations.mean()) if len(durations) else float("nan"),
            "failed_recoveries": timeouts + respawn_ends + max(outside - respawn_ends, 0),
        })
    return pd.DataFrame(rows, columns=columns)


def _has_recovery_module(path: str | os.PathLike[str], events: pd.DataFrame) -> dict[str, bool]:
    """Per vehicle: whether a recovery module drove it. An evaluation file says so in its
    ``eval`` metadata (``recovery`` per vehicle, ``none`` without one); any other file, by a
    recovery having started in it. A vehicle without one has no recovery success rate (its
    respawns still count in ``failed_recoveries``)."""
    import json

    try:
        modes = json.loads(read_metadata(path).get("eval", "{}")).get("recovery")
    except (ValueError, AttributeError):
        modes = None
    if isinstance(modes, list) and len(modes) == len(schemas.VEHICLES):
        return {v: str(m) != "none" for v, m in zip(schemas.VEHICLES, modes, strict=True)}
    started = set(events.loc[events["event"] == "start", "vehicle"]) if not events.empty else set()
    return {v: v in started for v in schemas.VEHICLES}


def _driving_rewards(path: str | os.PathLike[str], wanted: set[str] | None) -> pd.DataFrame:
    """Per (episode, vehicle): the sum of the ``velocity`` + ``collision`` reward terms of the
    ``/{v}/reward`` channel over the steps (the reward without recovery-only terms)."""
    totals: dict[tuple[int, str], float] = {}
    for topic, _, record in iter_messages(path, [schemas.reward_topic(v) for v in schemas.VEHICLES]):
        if not isinstance(record, dict):
            continue
        vehicle = topic.split("/")[1]
        terms = record.get("terms") or {}
        if (wanted is not None and vehicle not in wanted) or int(record.get("step", 0)) < 1 \
                or "velocity" not in terms:
            continue
        value = sum(float(terms[k]) for k in ("velocity", "collision")
                    if isinstance(terms.get(k), (int, float)) and math.isfinite(terms[k]))
        key = (int(record["episode"]), vehicle)
        totals[key] = totals.get(key, 0.0) + value
    return pd.DataFrame([{"episode": e, "vehicle": v, "driving_reward": r} for (e, v), r in totals.items()],
                        columns=["episode", "vehicle", "driving_reward"])


def _reverse_count(actions: pd.DataFrame) -> int:
    if "executed" not in actions:
        return 0
    throttle = np.array([_executed_throttle(v) for v in actions["executed"]], dtype=float)
    return int(np.count_nonzero(throttle < 0.0))


def episode_metrics(
    path: str | os.PathLike[str], vehicles: Iterable[str] | None = None
) -> pd.DataFrame:
    """Per-episode metrics of every (episode, vehicle) in one MCAP file.

    Columns: :data:`METRIC_COLUMNS` (see the module docstring for each definition). Episodes
    are the file's own indices (0, 1, ... in reset order).

    Raises:
        ValueError: the file has no telemetry (for ``vehicles``, when given).
        TelemetryFileError: the file cannot be read.
    """
    table = episode_table(path)
    wanted = None if vehicles is None else {str(v) for v in vehicles}
    if wanted is not None:
        table = table[table["vehicle"].isin(wanted)]
    if table.empty:
        which = "" if wanted is None else f" for vehicle(s) {sorted(wanted)}"
        raise ValueError(f"{path}: no telemetry{which}")
    driving = _telemetry_metrics(table)
    events = recovery_events(path)
    if wanted is not None and not events.empty:
        events = events[events["vehicle"].isin(wanted)]
    recovery = _recovery_metrics(events)
    merged = driving.merge(recovery, on=["episode", "vehicle"], how="left")
    for name in ("recoveries", "successful_recoveries", "timeouts", "interrupted",
                 "recovery_actions", "reverse_actions", "failed_recoveries"):
        merged[name] = merged[name].fillna(0).astype(int)
    attempts = merged["successful_recoveries"] + merged["failed_recoveries"]
    with_module = merged["vehicle"].map(_has_recovery_module(path, events)).astype(bool)
    merged["success_rate_incl_respawns_pct"] = np.where(
        (attempts > 0) & with_module, 100.0 * merged["successful_recoveries"] / attempts.clip(lower=1), np.nan)
    merged = merged.merge(_driving_rewards(path, wanted), on=["episode", "vehicle"], how="left")
    merged["driving_reward"] = merged["driving_reward"].astype(float)
    merged["mean_recovery_duration"] = merged["mean_recovery_duration"].astype(float)
    merged["success_rate_pct"] = np.where(
        merged["recoveries"] > 0,
        100.0 * merged["successful_recoveries"] / merged["recoveries"].clip(lower=1),
        np.nan,
    )
    merged["zero_recovery"] = merged["recoveries"] == 0
    return merged[list(METRIC_COLUMNS)].sort_values(["episode", "vehicle"]).reset_index(drop=True)


# --------------------------------------------------------------------------------------------
# Recovery diagnostics over a set of runs (training or evaluation logs)
# --------------------------------------------------------------------------------------------
TRIGGERS: tuple[str, ...] = ("collision", "off_road", "stalled")
DURATION_BINS: tuple[int, ...] = (1, 2, 5, 10, 20, 30, 45, 60, 90, 10**9)
"""Upper bounds (inclusive) of the duration histogram bins, steps: 1, 2, 3-5, 6-10, ..."""


def _text(value: object) -> str | None:
    """A string field of an event row; None for a missing value (None or pandas' NaN)."""
    return value if isinstance(value, str) and value else None


def _r_squared(x: np.ndarray, y: np.ndarray) -> float:
    """R^2 of the least-squares line y ~ x (squared Pearson correlation); NaN if degenerate."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1] ** 2)


def duration_histogram(durations: Iterable[int]) -> dict[str, int]:
    """Counts per :data:`DURATION_BINS` bin, labelled ``"1"``, ``"2"``, ``"3-5"``, ...,
    ``">90"``."""
    counts: dict[str, int] = {}
    lower = 1
    values = np.asarray(list(durations), dtype=float)
    for upper in DURATION_BINS:
        label = (f">{lower - 1}" if upper >= 10**9 else
                 str(upper) if upper == lower else f"{lower}-{upper}")
        counts[label] = int(np.count_nonzero((values >= lower) & (values <= upper)))
        lower = upper + 1
    return counts


def recovery_diagnostics(paths: Iterable[str | os.PathLike[str]],
                         vehicles: Iterable[str] = ("v1", "v2"),
                         recovery_vehicles: Iterable[str] | None = None,
                         min_steps: int = 1) -> dict:
    """What the recovery module did in a set of MCAP logs, per recovery and per episode.

    Returns a JSON-ready dict: ``recoveries`` (finished + interrupted), ``durations`` per
    trigger (finished recoveries: success or timeout; ``interrupted`` ones apart),
    ``histogram`` per trigger (:func:`duration_histogram`), ``one_step_share`` (finished
    recoveries that lasted <= 1 step), ``median_duration``, ``success_share`` /
    ``timeout_share`` / ``interrupted_share`` of started recoveries, ``reverse_action_share``
    (recovery actions with negative executed throttle) and ``recoveries_with_reverse_share``,
    ``respawns`` by reason (``/{v}/recovery`` "respawn" events) and ``respawned_rows``
    (telemetry), per vehicle ``longest_contact`` (consecutive contact steps), ``collisions``
    (onsets) and ``contact_steps`` totals, and ``reward_vs_contact_r2``: R^2 of episode reward
    against contact steps over the episodes, per vehicle (with the per-episode pairs in
    ``episodes``). Telemetry figures cover ``vehicles``; recovery figures cover
    ``recovery_vehicles`` (default: the same). Episodes with fewer than ``min_steps`` steps
    (the reset a vector env logs after its last episode; the episode a still-running or
    killed run was in) are left out of the per-episode figures (``episodes``, R^2, totals);
    the longest contact still covers them.
    """
    from crrl_mj.telemetry import episode_table, recovery_events

    wanted = {str(v) for v in vehicles}
    recovering = wanted if recovery_vehicles is None else {str(v) for v in recovery_vehicles}
    finished: dict[str, list[int]] = {t: [] for t in TRIGGERS}
    interrupted, reverse_actions, actions, with_reverse = 0, 0, 0, 0
    outcomes = {"success": 0, "timeout": 0, "interrupted": 0}
    respawns: dict[str, int] = {}
    per_episode: list[dict] = []
    per_vehicle: dict[str, dict[str, float]] = {}
    for index, path in enumerate(paths):
        events = recovery_events(path)
        events = events[events["vehicle"].isin(recovering)] if not events.empty else events
        if not events.empty:
            for _, group in events.groupby(["episode", "vehicle"], sort=True):
                running: dict | None = None
                for row in group.to_dict("records"):
                    kind = row.get("event")
                    if kind == "start":
                        running = {"trigger": _text(row.get("trigger")), "reverse": False}
                    elif kind == "action":
                        actions += 1
                        if _executed_throttle(row.get("executed")) < 0.0:
                            reverse_actions += 1
                            if running is not None:
                                running["reverse"] = True
                    elif kind == "end":
                        outcome = _text(row.get("outcome"))
                        trigger = _text(row.get("trigger")) or _text((running or {}).get("trigger"))
                        if outcome in ("success", "timeout"):
                            outcomes[outcome] += 1
                            if trigger in finished:
                                finished[trigger].append(int(row.get("duration_steps") or 0))
                        else:
                            outcomes["interrupted"] += 1
                            interrupted += 1
                        with_reverse += int(bool((running or {}).get("reverse")))
                        running = None
                    elif kind == "respawn":
                        reason = str(row.get("reason"))
                        respawns[reason] = respawns.get(reason, 0) + 1
                if running is not None:  # the file ended first
                    outcomes["interrupted"] += 1
                    with_reverse += int(running["reverse"])
        table = episode_table(path)
        table = table[table["vehicle"].isin(wanted)]
        for (episode, vehicle), group in table.groupby(["episode", "vehicle"], sort=True):
            steps = group[group["step"] >= 1].sort_values("step", kind="stable")
            if steps.empty:
                continue
            contact = _bool_column(steps, "collision")
            v = per_vehicle.setdefault(str(vehicle), {"episodes": 0, "longest_contact": 0,
                                                      "contact_steps": 0, "collisions": 0,
                                                      "respawned_rows": 0})
            v["longest_contact"] = max(v["longest_contact"], _longest_run(contact))
            if len(steps) < min_steps:
                continue
            onsets = contact & ~np.concatenate(([False], contact[:-1]))
            row = {"file": index, "episode": int(episode), "vehicle": str(vehicle),
                   "reward": float(np.nansum(_numeric(steps, "reward"))),
                   "contact_steps": int(contact.sum()), "collisions": int(onsets.sum()),
                   "longest_contact": _longest_run(contact),
                   "respawned_rows": int(_bool_column(steps, "respawned").sum())}
            per_episode.append(row)
            v["episodes"] += 1
            for key in ("contact_steps", "collisions", "respawned_rows"):
                v[key] += row[key]
    for vehicle, v in per_vehicle.items():
        rows = [e for e in per_episode if e["vehicle"] == vehicle]
        v["reward_vs_contact_r2"] = _r_squared(np.array([e["contact_steps"] for e in rows]),
                                               np.array([e["reward"] for e in rows]))
    all_durations = [d for ds in finished.values() for d in ds]
    started = sum(outcomes.values())
    share = (lambda n: n / started if started else float("nan"))  # noqa: E731
    return {
        "recoveries": started,
        "durations": finished,
        "histogram": {t: duration_histogram(ds) for t, ds in finished.items()},
        "one_step_share": (sum(1 for d in all_durations if d <= 1) / len(all_durations)
                           if all_durations else float("nan")),
        "median_duration": float(np.median(all_durations)) if all_durations else float("nan"),
        "success_share": share(outcomes["success"]),
        "timeout_share": share(outcomes["timeout"]),
        "interrupted_share": share(outcomes["interrupted"]),
        "reverse_action_share": reverse_actions / actions if actions else float("nan"),
        "recoveries_with_reverse_share": share(with_reverse),
        "recovery_actions": actions,
        "respawns": respawns,
        "vehicles": per_vehicle,
        "episodes": per_episode,
    }


def recovery_table(diag: dict) -> str:
    """Markdown table of the figures of :func:`crrl_mj.eval.metrics.recovery_diagnostics`."""
    pct = lambda x: f"{100 * x:.1f} %" if x == x else "n/a"  # noqa: E731
    rows = [("recoveries started", str(diag["recoveries"])),
            ("share of finished recoveries lasting 1 step", pct(diag["one_step_share"])),
            ("median recovery duration (steps)", f"{diag['median_duration']:.1f}"),
            ("success / timeout / interrupted", " / ".join(pct(diag[f"{k}_share"]) for k in ("success", "timeout", "interrupted"))),
            ("recovery actions in reverse", pct(diag["reverse_action_share"])),
            ("recoveries with a reverse action", pct(diag["recoveries_with_reverse_share"])),
            ("respawns (by reason)", ", ".join(f"{k}: {v}" for k, v in sorted(diag["respawns"].items())) or "0")]
    for trigger, hist in diag["histogram"].items():
        if sum(hist.values()):
            rows.append((f"durations, {trigger} (steps: count)", ", ".join(f"{k}: {v}" for k, v in hist.items() if v)))
    for v, figures in sorted(diag["vehicles"].items()):
        rows.append((f"{v}: longest continuous contact (steps)", str(figures["longest_contact"])))
        rows.append((f"{v}: collisions (onsets) / contact steps", f"{figures['collisions']} / {figures['contact_steps']}"))
        rows.append((f"{v}: R^2 of episode reward vs contact steps", f"{figures['reward_vs_contact_r2']:.3f}"))
    return "\n".join(["| figure | value |", "|---|---|"] + [f"| {a} | {b} |" for a, b in rows])
