"""``RiskModel``: exact, compiled P(collision | action, state) for the recovery arbiter.

Exact: for each car the model runs *one* pgmpy ``VariableElimination`` joint query,
P(collision, failure, E), over the evidence variables E = the car's action nodes plus the
state nodes the arbiter knows (``EVIDENCE_NODES``). A risk is then a ratio of two cells of
that table, which is what VE computes for the same evidence, up to float rounding
(``risk_ve`` is the per-query reference; tests hold them within 1e-9). A state key the
caller leaves out is summed out of the joint table, which is again exact.

Fast: ``risk`` discretises the raw state once and indexes precomputed conditional tables
for all candidates at once (numpy), instead of a ~1 ms pgmpy query per candidate.

Bad evidence never raises and never yields NaN: an unknown state key, a value that is not
a number / outside its range / not a declared state, or evidence of probability zero marks
the candidate ``valid=False`` with risk 1.0 (the paper skips such candidates), and the
reason is kept in ``last_error``.
"""

from __future__ import annotations

import gzip
import math
import os
import pickle
import time
import warnings
from bisect import bisect_right
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from pgmpy.models import DiscreteBayesianNetwork

from crrl_mj.causal import graph, preprocess
from crrl_mj.causal.preprocess import Bins
from crrl_mj.fsutil import atomic_write

FORMAT_NAME = "crrl_mj.causal.RiskModel"
FORMAT_VERSION = 1

#: Raw state keys ``risk`` accepts -> the node they set (``{v}`` = the queried car).
#: Numeric values are discretised with the model's stored bins. All are optional: a key
#: that is absent (or None) is marginalised out. Any other key is an error.
STATE_NODES: dict[str, str] = {
    "speed_kmh": "{v}_speed_cat",  # own |v| * 3.6, >= 0
    "distance_m": "distance_cat",  # centre distance to the other car, >= 0
    "ttc_s": "ttc_cat",  # time to collision, >= 0; inf = not closing (no_risk)
    "closing_speed_mps": "relative_velocity_cat",  # > 0 = getting closer
    "heading_diff_rad": "heading_diff_cat",  # any angle; |wrapped| is used
    "relative_position": "v2_relative_to_v1",  # "ahead" / "behind" / "beside" (V2 seen from V1)
    "approaching": "is_approaching",  # bool
    "recovering": "{v}_recovering",  # bool: the car is in a recovery phase
}
#: Tolerance on the [-1, 1] action range (float noise from blending).
ACTION_LIMIT = 1.0 + 1e-9
#: Up to this many candidates ``risk`` indexes in plain Python (faster than numpy there).
_SMALL_K = 16


@dataclass(frozen=True)
class RiskResult:
    """Per-candidate P(collision=1), P(failure=1) and whether the query was valid.

    Invalid candidates carry 1.0 in both risk arrays, never NaN.
    """

    collision: np.ndarray
    failure: np.ndarray
    valid: np.ndarray


@dataclass
class _Table:
    """Conditional tables (flattened) for one car and one set of marginalised keys."""

    collision: np.ndarray
    failure: np.ndarray
    valid: np.ndarray
    strides: dict[str, int]


def _state_bins(bins: Mapping[str, Bins]) -> dict[str, Bins]:
    return {
        "speed_kmh": bins["speed_cat"],
        "distance_m": bins["distance_cat"],
        "ttc_s": bins["ttc_cat"],
        "closing_speed_mps": bins["relative_velocity_cat"],
        "heading_diff_rad": bins["heading_diff_cat"],
    }


def _default_bins() -> dict[str, Bins]:
    return {**preprocess.VEHICLE_BINS, **preprocess.SHARED_BINS}


class RiskModel:
    """A fitted network plus compiled risk tables for both cars. See the module docstring."""

    STATE_KEYS: tuple[str, ...] = tuple(STATE_NODES)

    def __init__(
        self,
        network: DiscreteBayesianNetwork,
        *,
        vehicle: str = "v2",
        bins: Mapping[str, Bins] | None = None,
        metadata: Mapping[str, Any] | None = None,
        _joint: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        if vehicle not in preprocess.VEHICLES:
            raise ValueError(f"vehicle must be one of {preprocess.VEHICLES}, got {vehicle!r}")
        self.network = network
        self.vehicle = vehicle
        self.bins: dict[str, Bins] = dict(_default_bins() if bins is None else bins)
        self.metadata: dict[str, Any] = dict(metadata or {})
        self.last_error: str | None = None
        self._state_bins = _state_bins(self.bins)
        self._steer_edges = np.asarray(self.bins["steer_cat"].edges)
        self._throttle_edges = np.asarray(self.bins["throttle_cat"].edges)
        self._ve = None
        self._relative_labels = list(
            network.get_cpds("v2_relative_to_v1").state_names["v2_relative_to_v1"]
        )
        self._joint: dict[str, np.ndarray] = {}
        self._tables: dict[tuple[str, frozenset[str]], _Table] = {}
        for v in preprocess.VEHICLES:
            self._check_nodes(v)
            self._joint[v] = (
                np.asarray(_joint[v]) if _joint is not None and v in _joint else self._compile(v)
            )

    # ----------------------------------------------------------------- compile
    def evidence_nodes(self, vehicle: str | None = None) -> list[str]:
        """Axes of the compiled table: the car's two action nodes, then one per state key."""
        v = vehicle or self.vehicle
        return [f"{v}_steer_cat", f"{v}_throttle_cat"] + [
            STATE_NODES[k].format(v=v) for k in self.STATE_KEYS
        ]

    def _check_nodes(self, v: str) -> None:
        needed = [f"{v}_collision", f"{v}_failure", *self.evidence_nodes(v)]
        missing = [n for n in needed if n not in self.network.nodes]
        if missing:
            raise ValueError(f"network lacks nodes {missing} needed for {v}'s risk")

    def _compile(self, v: str) -> np.ndarray:
        """P(collision, failure, E) by one joint VE query; axes (c, f, *evidence_nodes)."""
        from pgmpy.inference import VariableElimination

        axes = [f"{v}_collision", f"{v}_failure", *self.evidence_nodes(v)]
        factor = VariableElimination(self.network).query(
            axes, joint=True, show_progress=False
        )
        order = [factor.variables.index(a) for a in axes]
        values = np.transpose(np.asarray(factor.values, dtype=float), order)
        # Reorder each axis to the declared state order (VE keeps the CPD's state order,
        # which is ours, but do not rely on it).
        for i, a in enumerate(axes):
            got = list(factor.state_names[a])
            want = list(self.network.get_cpds(a).state_names[a])
            if got != want:
                values = np.take(values, [got.index(s) for s in want], axis=i)
        return np.ascontiguousarray(values)

    def _table(self, v: str, missing: frozenset[str]) -> _Table:
        key = (v, missing)
        table = self._tables.get(key)
        if table is not None:
            return table
        joint = self._joint[v]
        keys = ["steer", "throttle", *self.STATE_KEYS]
        sum_axes = tuple(2 + keys.index(k) for k in missing)
        if sum_axes:
            joint = joint.sum(axis=sum_axes, keepdims=True)
        p_cE = joint.sum(axis=1)  # (c, *E)
        p_fE = joint.sum(axis=0)  # (f, *E)
        p_E = p_cE.sum(axis=0)
        ok = p_E > 0.0
        safe = np.where(ok, p_E, 1.0)
        # Zero-probability evidence: mark invalid instead of dividing (no NaN, no warning).
        collision = np.where(ok, p_cE[1] / safe, 1.0)
        failure = np.where(ok, p_fE[1] / safe, 1.0)
        shape = p_E.shape
        strides = {k: int(np.prod(shape[i + 1 :], dtype=np.int64)) for i, k in enumerate(keys)}
        table = _Table(collision.ravel(), failure.ravel(), ok.ravel(), strides)
        self._tables[key] = table
        return table

    # -------------------------------------------------------------- evidence
    def _state_codes(self, state: Mapping[str, object], v: str) -> tuple[dict[str, int], str | None]:
        """Codes per present state key, or an error message."""
        codes: dict[str, int] = {}
        for key, value in state.items():
            node = STATE_NODES.get(key)
            if node is None:
                return codes, f"unknown state key {key!r}; expected one of {list(self.STATE_KEYS)}"
            if value is None:
                continue
            if key == "relative_position":
                labels = self._relative_labels
                if not isinstance(value, str) or value not in labels:
                    return codes, f"relative_position must be one of {list(labels)}, got {value!r}"
                codes[key] = labels.index(value)
            elif key in ("approaching", "recovering"):
                if isinstance(value, (bool, np.bool_, int, np.integer)) and int(value) in (0, 1):
                    codes[key] = int(value)
                else:
                    return codes, f"{key} must be a bool, got {value!r}"
            else:
                try:
                    x = float(value)  # type: ignore[arg-type]
                except (TypeError, ValueError):
                    return codes, f"{key} must be a number, got {value!r}"
                if key == "heading_diff_rad":
                    if not math.isfinite(x):
                        return codes, f"{key} must be finite, got {value!r}"
                    x = abs((x + math.pi) % (2 * math.pi) - math.pi)
                elif key == "closing_speed_mps":
                    if not math.isfinite(x):
                        return codes, f"{key} must be finite, got {value!r}"
                elif x != x or x < 0 or (x == math.inf and key != "ttc_s"):
                    return codes, f"{key} must be >= 0 and finite, got {value!r}"
                codes[key] = self._state_bins[key].code(x)
        return codes, None

    def evidence(
        self, state: Mapping[str, object], action: tuple[float, float], vehicle: str | None = None
    ) -> dict[str, object]:
        """The node evidence for one (state, action), as pgmpy takes it.

        Raises ``ValueError`` for evidence ``risk`` would mark invalid.
        """
        v = vehicle or self.vehicle
        codes, error = self._state_codes(state, v)
        if error:
            raise ValueError(error)
        steer, throttle = float(action[0]), float(action[1])
        if not (abs(steer) <= ACTION_LIMIT and abs(throttle) <= ACTION_LIMIT):
            raise ValueError(f"action {action!r} outside [-1, 1]^2")
        ev: dict[str, object] = {
            f"{v}_steer_cat": self.bins["steer_cat"].labels[self.bins["steer_cat"].code(steer)],
            f"{v}_throttle_cat": self.bins["throttle_cat"].labels[
                self.bins["throttle_cat"].code(abs(throttle))
            ],
        }
        for key, code in codes.items():
            node = STATE_NODES[key].format(v=v)
            ev[node] = self.network.get_cpds(node).state_names[node][code]
        return ev

    # ------------------------------------------------------------------ risk
    def risk(
        self, state: Mapping[str, object], candidates: np.ndarray, vehicle: str | None = None
    ) -> RiskResult:
        """P(collision=1 | action, state) and P(failure=1 | ...) for each candidate.

        ``candidates``: (K, 2) of (steer, throttle) in [-1, 1]; a single (2,) action is
        accepted too. ``state``: raw values under ``STATE_KEYS``. A wrong candidates shape
        is a programming error (``ValueError``); everything else is data and is reported
        per candidate through ``valid``.
        """
        cand = np.asarray(candidates, dtype=float)
        if cand.ndim == 1 and cand.shape[0] == 2:
            cand = cand[None, :]
        if cand.ndim != 2 or cand.shape[1] != 2:
            raise ValueError(f"candidates must have shape (K, 2), got {np.shape(candidates)}")
        v = vehicle or self.vehicle
        k = cand.shape[0]
        self.last_error = None
        if v not in self._joint:
            return self._invalid(k, f"unknown vehicle {v!r}")
        if not isinstance(state, Mapping):
            return self._invalid(k, f"state must be a mapping, got {type(state).__name__}")
        codes, error = self._state_codes(state, v)
        if error:
            return self._invalid(k, error)
        missing = frozenset(key for key in self.STATE_KEYS if key not in codes)
        table = self._table(v, missing)
        strides = table.strides
        offset = 0
        for key, code in codes.items():
            offset += code * strides[key]
        if k <= _SMALL_K:
            return self._risk_small(cand, offset, table)
        steer = cand[:, 0]
        throttle = np.abs(cand[:, 1])
        ok = (np.abs(steer) <= ACTION_LIMIT) & (throttle <= ACTION_LIMIT)  # False for NaN
        idx = (
            offset
            + np.searchsorted(self._steer_edges, steer, side="right") * strides["steer"]
            + np.searchsorted(self._throttle_edges, throttle, side="right") * strides["throttle"]
        )
        idx[~ok] = 0
        valid = ok & table.valid[idx]
        collision = np.where(valid, table.collision[idx], 1.0)
        failure = np.where(valid, table.failure[idx], 1.0)
        if not valid.all():
            self._explain_invalid(bool(ok.all()))
        return RiskResult(collision, failure, valid)

    def _risk_small(self, cand: np.ndarray, offset: int, table: _Table) -> RiskResult:
        """Plain-Python indexing for the arbiter's few candidates: numpy's per-call
        overhead (~1 us per ufunc) would dominate at K <= 16."""
        s_stride = table.strides["steer"]
        t_stride = table.strides["throttle"]
        s_edges = self.bins["steer_cat"].edges
        t_edges = self.bins["throttle_cat"].edges
        coll, fail, val = [], [], []
        all_ok = True
        for steer, throttle in cand.tolist():
            throttle = abs(throttle)
            if abs(steer) <= ACTION_LIMIT and throttle <= ACTION_LIMIT:  # False for NaN
                i = offset + bisect_right(s_edges, steer) * s_stride + bisect_right(t_edges, throttle) * t_stride
                if table.valid[i]:
                    coll.append(float(table.collision[i]))
                    fail.append(float(table.failure[i]))
                    val.append(True)
                    continue
            else:
                all_ok = False
            coll.append(1.0)
            fail.append(1.0)
            val.append(False)
        if not all(val):
            self._explain_invalid(all_ok)
        return RiskResult(np.array(coll), np.array(fail), np.array(val, dtype=bool))

    def _explain_invalid(self, actions_ok: bool) -> None:
        self.last_error = (
            "evidence has probability zero under the network"
            if actions_ok
            else "action outside [-1, 1]^2 or not finite"
        )

    def _invalid(self, k: int, reason: str) -> RiskResult:
        self.last_error = reason
        return RiskResult(np.ones(k), np.ones(k), np.zeros(k, dtype=bool))

    def risk_ve(
        self, state: Mapping[str, object], candidates: np.ndarray, vehicle: str | None = None
    ) -> RiskResult:
        """Reference: one pgmpy ``VariableElimination`` query per candidate (slow).

        Note: pgmpy prunes d-separated evidence CPDs, so for evidence of probability zero it
        may return a finite number rather than NaN; ``risk`` checks P(evidence) > 0 itself.
        """
        from pgmpy.inference import VariableElimination

        if self._ve is None:
            self._ve = VariableElimination(self.network)
        return self._per_candidate(
            state, candidates, vehicle, lambda node, ev, action_ev: self._ve.query(
                [node], evidence={**ev, **action_ev}, show_progress=False
            )
        )

    def risk_do(
        self, state: Mapping[str, object], candidates: np.ndarray, vehicle: str | None = None
    ) -> RiskResult:
        """P(collision=1 | do(action), state) via pgmpy ``CausalInference`` (validation).

        Equal to ``risk`` when the action nodes have no parents (the expert graph); differs
        when structure learning gave them parents that also reach the outcome.
        """
        from pgmpy.inference import CausalInference

        ci = CausalInference(self.network)
        return self._per_candidate(
            state, candidates, vehicle, lambda node, ev, action_ev: ci.query(
                [node], do=action_ev, evidence=ev or None, show_progress=False
            )
        )

    def _per_candidate(self, state, candidates, vehicle, query) -> RiskResult:
        v = vehicle or self.vehicle
        cand = np.atleast_2d(np.asarray(candidates, dtype=float))
        out = np.ones((2, len(cand)))
        valid = np.zeros(len(cand), dtype=bool)
        for i, action in enumerate(cand):
            try:
                ev = self.evidence(state, (action[0], action[1]), v)
                action_ev = {n: ev.pop(n) for n in (f"{v}_steer_cat", f"{v}_throttle_cat")}
                with warnings.catch_warnings():
                    # pgmpy turns zero-probability evidence into NaN plus a RuntimeWarning.
                    warnings.simplefilter("error", RuntimeWarning)
                    for j, node in enumerate((f"{v}_collision", f"{v}_failure")):
                        factor = query(node, ev, action_ev)
                        p = float(factor.values[list(factor.state_names[node]).index(1)])
                        if not math.isfinite(p):
                            raise ValueError("non-finite probability")
                        out[j, i] = p
                valid[i] = True
            except Exception as exc:  # any failure = skipped candidate, as in the paper
                self.last_error = f"{type(exc).__name__}: {exc}"
                out[:, i] = 1.0
        return RiskResult(out[0], out[1], valid)

    # ----------------------------------------------------------- persistence
    def save(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        """Write one gzip-compressed pickle atomically (temp file + ``os.replace``).

        Refuses to replace an existing file unless ``overwrite``. The compiled tables are
        stored, so a loaded model gives bit-identical risks without recompiling.
        """
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists (pass overwrite=True / force=true to replace it)")
        payload = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "vehicle": self.vehicle,
            "network": self.network,
            "bins": self.bins,
            "joint": self._joint,
            "metadata": self.metadata,
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path) as raw, gzip.GzipFile(fileobj=raw, mode="wb", compresslevel=1) as f:
            # The CPDs are large but mostly identical prior cells: gzip -1 shrinks them
            # ~100x in a fraction of a second.
            pickle.dump(payload, f, protocol=pickle.HIGHEST_PROTOCOL)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> RiskModel:
        """Load a file written by ``save``. Only load files you trust (it is a pickle).

        Raises ``FileNotFoundError`` or ``ValueError`` (not a model file / wrong version).
        """
        path = Path(path)
        try:
            with gzip.open(path, "rb") as f:
                payload = pickle.load(f)
        except FileNotFoundError:
            raise
        except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ImportError) as exc:
            raise ValueError(f"{path} is not a readable risk model file ({exc})") from exc
        if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
            raise ValueError(f"{path} is not a risk model file")
        if payload.get("version") != FORMAT_VERSION:
            raise ValueError(
                f"{path} has format version {payload.get('version')}, this code reads {FORMAT_VERSION}"
            )
        return cls(
            payload["network"],
            vehicle=payload["vehicle"],
            bins=payload["bins"],
            metadata=payload["metadata"],
            _joint=payload["joint"],
        )

    # --------------------------------------------------------------- summary
    def summary(self) -> dict[str, Any]:
        """Node/edge counts and CPD sizes (for ``inspect``)."""
        cpds = {c.variable: int(np.prod(c.cardinality)) for c in self.network.get_cpds()}
        return {
            "nodes": self.network.number_of_nodes(),
            "edges": self.network.number_of_edges(),
            "cpd_cells_total": int(sum(cpds.values())),
            "cpd_cells": dict(sorted(cpds.items(), key=lambda kv: -kv[1])),
            "families_present": graph.all_families_present(self.network.edges()),
            "vehicle": self.vehicle,
            "metadata": self.metadata,
        }


def fit_risk_model(
    table: pd.DataFrame,
    *,
    refine: bool = True,
    time_budget_s: float = 60.0,
    max_iter: int = 200,
    equivalent_sample_size: float = 10.0,
    prior: str = "BDeu",
    vehicle: str = "v2",
) -> RiskModel:
    """Fit a ``RiskModel`` from a ``preprocess.table_from_telemetry`` table.

    Expert DAG -> (optional) BIC refinement bounded by ``time_budget_s`` / ``max_iter`` ->
    smoothed CPDs (``prior``, see ``graph.PRIORS``) -> compiled risk tables.
    """
    t0 = time.monotonic()
    data = preprocess.node_frame(table)
    if refine:
        dag, report = graph.refine_structure(
            data, time_budget_s=time_budget_s, max_iter=max_iter,
            exclude=[f"{v}_failure" for v in preprocess.VEHICLES],
        )  # fmt: skip
    else:
        dag, report = graph.expert_dag(), graph.RefineReport(rows=len(data))
    t1 = time.monotonic()
    network = graph.fit_cpds(
        dag, data, equivalent_sample_size=equivalent_sample_size, prior=prior
    )
    t2 = time.monotonic()
    metadata = {
        "rows": len(data),
        "episodes": int(table["episode"].nunique()) if "episode" in table else None,
        "refined": refine,
        "edges_added": report.added,
        "edges_removed": report.removed,
        "structure_seconds": round(t1 - t0, 3),
        "structure_timed_out": report.timed_out,
        "cpd_seconds": round(t2 - t1, 3),
        "equivalent_sample_size": equivalent_sample_size,
        "prior": prior,
        "created_unix": time.time(),
    }
    model = RiskModel(network, vehicle=vehicle, metadata=metadata)
    model.metadata["compile_seconds"] = round(time.monotonic() - t2, 3)
    return model
