"""Baselines that bound the risk model (``python -m crrl_mj.causal validate``).

- ``StateOnlyModel``: P(collision | state) from the same state evidence as the risk model
  (own speed, distance and TTC to the other car, how it moves, contact now, and *both* the
  front and the rear obstacle: gap, closing speed, class), with no action node at all: a
  logistic model with the risk model's kind of pairwise interactions, fitted on the same rows
  (both cars pooled, interventional rows with the same weights). It gives every candidate of
  a state the same risk, so the risk-ranked selector refuses it (``action_parents`` is
  empty); it is what the full model must beat on held-out recovery decisions to show that
  its action inputs carry information.
- ``shuffled_labels``: the outcome labels permuted across episodes *and* cars (whole label
  sequences move, so their time structure is kept but attached to the wrong drive); a model
  fitted on them is a control whose skill must be ~0.
- ``shuffled_interventions``: the same for forced-rollout tables (outcome counts permuted
  across rows).

No simulator here: the ``oracle`` selector, which rolls candidates out from restored states,
lives in ``crrl_mj.envs.intervention``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from crrl_mj.causal import graph, preprocess

#: Generic state nodes of ``StateOnlyModel`` (``{v}_`` dropped where per vehicle).
STATE_ONLY_FEATURES = ("speed_cat", "distance_cat", "ttc_cat", "other_motion", "contact_now",
                       "front_dist_cat", "front_closing_cat", "front_class",
                       "rear_dist_cat", "rear_closing_cat", "rear_class")  # fmt: skip
#: Its pairwise interactions: the risk model's state pairs with the path obstacle read as the
#: front and as the rear one.
STATE_ONLY_INTERACTIONS = tuple(
    pair for side in ("front", "rear") for pair in (
        (f"{side}_dist_cat", f"{side}_closing_cat"), (f"{side}_dist_cat", f"{side}_class"),
        (f"{side}_dist_cat", "speed_cat"), (f"{side}_closing_cat", "speed_cat"),
        ("contact_now", f"{side}_dist_cat"), ("distance_cat", f"{side}_class"),
        ("distance_cat", f"{side}_dist_cat"),
    )
) + (("distance_cat", "ttc_cat"), ("distance_cat", "other_motion"), ("other_motion", "ttc_cat"),
     ("contact_now", "speed_cat"), ("front_dist_cat", "rear_dist_cat"))  # fmt: skip
_SHARED = {"distance_cat", "ttc_cat"}
OUTCOME_COLUMNS = ("collision", "off_road", "failure", "respawned")


def _column(generic: str, vehicle: str) -> str:
    return generic if generic in _SHARED else f"{vehicle}_{generic}"


class StateOnlyModel:
    """P(collision within 1 s | state), no action nodes (module docstring)."""

    action_parents: tuple[str, ...] = ()
    label = "the state_only baseline"

    def __init__(self, vehicle: str = "v2", l2: float = graph.LOGISTIC_L2) -> None:
        self.vehicle = vehicle
        self.l2 = l2
        states = preprocess.node_states()
        self._states = {g: states[_column(g, vehicle)] for g in STATE_ONLY_FEATURES}
        self._card = {g: len(s) for g, s in self._states.items()}
        self._groups = [(g,) for g in STATE_ONLY_FEATURES] + [tuple(p) for p in STATE_ONLY_INTERACTIONS]
        self._cards_by_group = {g: int(np.prod([self._card[m] for m in g])) for g in self._groups}
        self.intercept = 0.0
        self.weights: np.ndarray | None = None

    def _flat(self, frame: pd.DataFrame) -> tuple[dict[tuple[str, ...], np.ndarray], np.ndarray]:
        codes = {g: graph._codes(frame[g], self._states[g]) for g in STATE_ONLY_FEATURES}
        valid = np.ones(len(frame), dtype=bool)
        for c in codes.values():
            valid &= c >= 0
        per_group = {}
        for g in self._groups:
            flat = np.zeros(int(valid.sum()), dtype=np.int64)
            for m in g:
                flat = flat * self._card[m] + codes[m][valid]
            per_group[g] = flat
        return per_group, valid

    def _generic(self, table: pd.DataFrame, vehicle: str) -> pd.DataFrame:
        return pd.DataFrame({g: table[_column(g, vehicle)].to_numpy(object) for g in STATE_ONLY_FEATURES})

    def fit(self, table: pd.DataFrame, interventions: pd.DataFrame | None = None) -> StateOnlyModel:
        """Fit on a ``preprocess.table_from_telemetry`` table (both cars' rows) and optional
        weighted ``preprocess.intervention_rows``."""
        parts, ys, ws = [], [], []
        for v in preprocess.VEHICLES:
            frame = self._generic(table, v)
            y = graph._codes(table[f"{v}_collision"], [0, 1])
            per_group, valid = self._flat(frame)
            valid_y = y[valid] >= 0
            parts.append({g: c[valid_y] for g, c in per_group.items()})
            ys.append(y[valid][valid_y])
            ws.append(np.ones(int(valid_y.sum())))
        if interventions is not None and len(interventions):
            per_group, valid = self._flat(interventions)
            parts.append(per_group)
            ys.append(interventions["collision"].to_numpy(np.int64)[valid])
            ws.append(interventions["weight"].to_numpy(float)[valid])
        merged = {g: np.concatenate([p[g] for p in parts]) for g in self._groups}
        y, w = np.concatenate(ys), np.concatenate(ws)
        x, _, _ = graph._logistic_design(self._groups, merged, self._cards_by_group, len(y))
        self.intercept, self.weights = graph.fit_logistic(x, y, self.l2, sample_weight=w)
        return self

    def _predict(self, frame: pd.DataFrame) -> np.ndarray:
        if self.weights is None:
            raise RuntimeError("StateOnlyModel.fit first")
        per_group, valid = self._flat(frame)
        x, _, _ = graph._logistic_design(self._groups, per_group, self._cards_by_group, int(valid.sum()))
        out = np.full(len(frame), np.nan)
        z = self.intercept + x @ self.weights
        out[valid] = 0.5 * (1.0 + np.tanh(0.5 * z))
        return out

    def table_risk(self, table: pd.DataFrame, vehicle: str | None = None) -> np.ndarray:
        """P(collision=1 | state) per row of a ``preprocess`` table (NaN where a node is missing)."""
        return self._predict(self._generic(table, vehicle or self.vehicle))

    def risk(self, state: Mapping[str, object], candidates: np.ndarray):
        """The same P(collision | state) for every candidate (``RiskModel.risk``'s shape)."""
        from crrl_mj.causal.model import RiskResult

        cand = np.asarray(candidates, dtype=float).reshape(-1, 2)
        row = pd.DataFrame([{**{f"state.{k}": v for k, v in state.items()}, "steer": 0.0, "throttle": 0.0}])
        p = float(self._predict(preprocess.state_action_nodes(row))[0])
        ok = np.isfinite(p)
        value = np.full(len(cand), p if ok else 1.0)
        return RiskResult(collision=value, failure=value.copy(), valid=np.full(len(cand), ok))


def shuffled_labels(table: pd.DataFrame, seed: int = 0) -> pd.DataFrame:
    """The table with every outcome column (``{v}_collision``, ``_off_road``, ``_failure``,
    ``_respawned`` and their ``_now`` flags) replaced by those of another (episode, car),
    drawn by one permutation of all (episode, car) label sequences; rows past the end of the
    donor's sequence get missing labels (skipped by the fit)."""
    rng = np.random.default_rng(seed)
    out = table.copy()
    episodes = pd.unique(table["episode"])
    slots = [(e, v) for e in episodes for v in preprocess.VEHICLES]
    donors = [slots[i] for i in rng.permutation(len(slots))]
    cols = [c for c in OUTCOME_COLUMNS for c in (c, f"{c}_now")]
    by_episode = {e: g for e, g in table.groupby("episode", sort=False)}
    for (e, v), (de, dv) in zip(slots, donors, strict=True):
        rows = by_episode[e].index
        donor = by_episode[de]
        for c in cols:
            src, dst = f"{dv}_{c}", f"{v}_{c}"
            if src not in table.columns or dst not in table.columns:
                continue
            values = np.full(len(rows), np.nan)
            n = min(len(rows), len(donor))
            values[:n] = pd.to_numeric(donor[src], errors="coerce").to_numpy(float)[:n]
            out.loc[rows, dst] = values
    return out


def shuffled_interventions(table: pd.DataFrame, seed: int = 0) -> pd.DataFrame:
    """A forced-rollout table with the (rollouts, collisions) counts permuted across rows."""
    rng = np.random.default_rng(seed)
    out = table.copy()
    order = rng.permutation(len(table))
    for c in ("rollouts", "collisions", "measured_rate"):
        if c in out.columns:
            out[c] = table[c].to_numpy()[order]
    return out
