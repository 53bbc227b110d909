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
                           the causal reward of SPEC 6 in evaluation)
``mean_speed_kmh``         mean ``speed_kmh`` over the steps
``collisions``             collision events: steps whose ``collision`` is true and the previous
                           step's is not (a contact lasting several steps counts once)
``collision_steps``        steps with ``collision`` true
``recoveries``             recovery ``start`` events
``successful_recoveries``  ``end`` events with outcome ``success`` (speed > 5 km/h)
``timeouts``               ``end`` events with outcome ``timeout``
``interrupted``            recoveries still running when the episode ended
``success_rate_pct``       100 x successful / started recoveries; NaN without recoveries
``recovery_actions``       recovery ``action`` events (control steps under recovery)
``recovering_steps``       telemetry steps flagged ``recovering`` (cross-check of the above)
``mean_recovery_duration`` mean ``duration_steps`` of the finished (success or timeout)
                           recoveries, steps; NaN when none finished
``zero_recovery``          no recovery started in the episode
========================== ==================================================================
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from crrl_mj.telemetry import episode_table, recovery_events

STALL_SPEED_KMH = 0.5
"""The paper's stalled speed: below 0.5 km/h."""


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
        Metric("mean_speed_kmh", "Velocity", "km/h"),
        Metric("collisions", "Collisions", lower_is_better=True),
        Metric("collision_steps", "Collision steps", lower_is_better=True),
        Metric("recoveries", "Recoveries/episode"),
        Metric("successful_recoveries", "Successful recoveries"),
        Metric("timeouts", "Timed-out recoveries"),
        Metric("interrupted", "Interrupted recoveries"),
        Metric("success_rate_pct", "Success rate", "%"),
        Metric("recovery_actions", "Recovery actions"),
        Metric("recovering_steps", "Recovering steps"),
        Metric("mean_recovery_duration", "Avg recovery duration", "steps", lower_is_better=True),
        Metric("zero_recovery", "Zero-recovery episode"),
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
            "recovering_steps": int(np.count_nonzero(_bool_column(steps, "recovering"))),
        })
    return pd.DataFrame(rows)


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
               "interrupted", "recovery_actions", "mean_recovery_duration"]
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
        rows.append({
            "episode": int(episode),
            "vehicle": str(vehicle),
            "recoveries": starts,
            "successful_recoveries": int((outcome == "success").sum()),
            "timeouts": int((outcome == "timeout").sum()),
            # an "end" without outcome, or a start never ended (the file ended first)
            "interrupted": max(starts - len(finished), 0),
            "recovery_actions": int((kind == "action").sum()),
            "mean_recovery_duration": float(durations.mean()) if len(durations) else float("nan"),
        })
    return pd.DataFrame(rows, columns=columns)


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
                 "recovery_actions"):
        merged[name] = merged[name].fillna(0).astype(int)
    merged["mean_recovery_duration"] = merged["mean_recovery_duration"].astype(float)
    merged["success_rate_pct"] = np.where(
        merged["recoveries"] > 0,
        100.0 * merged["successful_recoveries"] / merged["recoveries"].clip(lower=1),
        np.nan,
    )
    merged["zero_recovery"] = merged["recoveries"] == 0
    return merged[list(METRIC_COLUMNS)].sort_values(["episode", "vehicle"]).reset_index(drop=True)
