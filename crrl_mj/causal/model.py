"""``RiskModel``: exact, compiled P(collision | do(action), state) for the recovery arbiter.

Evidence. For the queried car ``{v}`` the compiled axes are the three action nodes
(``{v}_steer_cat``, ``{v}_throttle_cat`` = |throttle| bins, ``{v}_direction`` = forward /
reverse from the throttle's sign), the car's speed, the distance and TTC to the other car,
how the other car moves (``{v}_other_motion``), and the obstacle in the *commanded path*:
``{v}_path_dist_cat`` / ``_closing_cat`` / ``_class`` are the front obstacle for a forward
candidate and the rear obstacle for a reverse one (``crrl_mj.envs.obstacles``). So a reverse
and a forward candidate are scored against different obstacles.

Exact and fast. The fitted network is constrained so that every parent of ``{v}_collision``
and ``{v}_off_road`` is one of those axes and none of them descends from an outcome. Given a
full evidence vector E the answer is then the outcome CPD's column itself:
P(collision | E) = P(collision | pa), P(failure | E) = 1 - (1 - P(c | pa_c))(1 - P(off | pa_off))
(collision and off-road are independent given their observed parents), which is what
variable elimination returns (tests hold them within 1e-12). And because every parent of the
outcome is observed, it is also P(collision | do(action), E): cutting the edges into the
action nodes changes nothing once the outcome's parents are all given. ``risk`` indexes
these tables for all candidates at once (~2-4 us a candidate). A state that leaves out a
compiled key is answered by an exact per-candidate do-query instead (``risk_do``, ms).

State keys outside the compiled axes (closing speed, heading difference, relative position,
approaching, recovering) are validated and then not needed: given the compiled axes they are
d-separated from the outcomes.

Bad evidence never raises and never yields NaN: an unknown state key, a value that is not a
number / outside its range / not a declared state marks the candidate ``valid=False`` with
risk 1.0 (the paper skips such candidates), and the reason is kept in ``last_error``.

File format (``save``/``load``): a zip archive (``.npz`` layout, readable by
``numpy.load(allow_pickle=False)``) holding ``header.json`` (format, version, bins, graph, CPD
descriptions, metadata, the SHA-256 of every array and of the header itself) and one ``.npy``
per distinct CPD table. Nothing is unpickled; every digest is checked on load, so a flipped
byte is refused. ``convert_pickle`` turns a file of the old gzip-pickle format into this one
(a restricted unpickler that refuses every global but pgmpy/networkx/numpy data classes).
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import math
import os
import time
import warnings
import zipfile
from bisect import bisect_right
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from pgmpy.factors.discrete import TabularCPD
from pgmpy.models import DiscreteBayesianNetwork

from crrl_mj.causal import features, graph, preprocess
from crrl_mj.causal.preprocess import Bins
from crrl_mj.fsutil import atomic_write

FORMAT_NAME = "crrl_mj.causal.RiskModel"
FORMAT_VERSION = 2
#: File name suffix of saved models.
SUFFIX = ".npz"
CONVERT_COMMAND = "python -m crrl_mj.causal convert OLD.pkl NEW.npz --trust"

#: Raw state keys ``risk`` accepts. All optional; absent (or None) = unknown. Any other key is
#: an error. ``COMPILED_KEYS`` are the ones the compiled tables are indexed by.
STATE_KEYS_DOC: dict[str, str] = {
    "speed_kmh": "own |v| * 3.6, >= 0",
    "distance_m": "centre distance to the other car, >= 0",
    "ttc_s": "time to collision with the other car, >= 0; inf = not closing",
    "other_motion": "the other car seen from this one: stopped / toward / crossing / away",
    "in_contact": "bool: the car touches something this step (features.in_contact)",
    "contact_moving": "bool, default False: that contact is with a vehicle moving > 1 m/s "
                      "(crrl_mj.envs.proximity; True needs in_contact=True)",
    "contact_with": "what it touches: none / vehicle / pedestrian / static (not needed given in_contact)",
    "front_obstacle_m": "gap from the front bumper to the nearest obstacle ahead, >= 0 (20 = none); "
                        "with proximity the nearer of it and the party beside the front half "
                        "(features.obstacle_state)",
    "front_obstacle_closing_mps": "closing speed on it, > 0 = the gap shrinks",
    "front_obstacle_class": "none / vehicle / pedestrian / static / wall",
    "rear_obstacle_m": "the same behind the car",
    "rear_obstacle_closing_mps": "closing speed on the rear obstacle (reversing into it > 0)",
    "rear_obstacle_class": "class of the rear obstacle",
    "closing_speed_mps": "closing speed to the other car (not needed given ttc)",
    "heading_diff_rad": "heading difference to the other car (not needed)",
    "relative_position": "ahead / behind / beside, V2 seen from V1 (not needed)",
    "approaching": "bool (not needed)",
    "recovering": "bool: the car is in a recovery phase (not needed)",
}
#: State key -> node of the compiled axes (``{v}`` = the queried car).
SIMPLE_KEYS: dict[str, str] = {
    "speed_kmh": "{v}_speed_cat",
    "distance_m": "distance_cat",
    "ttc_s": "ttc_cat",
    "other_motion": "{v}_other_motion",
    "in_contact": "{v}_contact_now",
}
#: Path-obstacle kinds: (key suffix, node kind).
OBSTACLE_KEYS = (("obstacle_m", "dist_cat"), ("obstacle_closing_mps", "closing_cat"), ("obstacle_class", "class"))
COMPILED_KEYS: tuple[str, ...] = (
    *SIMPLE_KEYS, *(f"{side}_{k}" for side in ("front", "rear") for k, _ in OBSTACLE_KEYS),
)  # fmt: skip
#: Backwards-compatible name: the state keys and the node each sets.
STATE_NODES: dict[str, str] = {
    **SIMPLE_KEYS,
    **{f"{side}_{k}": f"{{v}}_{side}_{n}" for side in ("front", "rear") for k, n in OBSTACLE_KEYS},
    "closing_speed_mps": "relative_velocity_cat",
    "heading_diff_rad": "heading_diff_cat",
    "relative_position": "v2_relative_to_v1",
    "approaching": "is_approaching",
    "recovering": "{v}_recovering",
}
#: Tolerance on the [-1, 1] action range (float noise from blending).
ACTION_LIMIT = 1.0 + 1e-9
#: Up to this many candidates ``risk`` indexes in plain Python (faster than numpy there).
_SMALL_K = 16
_ACTION_AXES = 3  # steer, throttle, direction
#: Stride names of the compiled axes, in ``RiskModel.evidence_nodes`` order.
_AXIS_KEYS = ("steer", "throttle", "direction", *SIMPLE_KEYS, "path_dist", "path_closing", "path_class")
#: Hot-path value kinds (``RiskModel._fast_spec``).
_NONNEG, _FINITE_BINNED, _LABEL, _FINITE, _BOOL, _LABEL_CHECKED, _BOOL_CODE = range(7)


#: Weight of one forced rollout (``fit_risk_model(interventions=...)``) against one logged
#: step (weight 1) in the collision CPD's fit: the outcome horizon in steps. A logged step's
#: outcome window (the next 20 steps) overlaps its 19 neighbours', so a stretch of 20 logged
#: steps holds about one independent outcome, while every forced rollout is an independent
#: draw with its own 20-step window. Derived, not tuned on any interventional figure.
INTERVENTION_WEIGHT = float(preprocess.OUTCOME_HORIZON_STEPS)


class ModelFileError(ValueError):
    """A model file that cannot be loaded (damaged, old format, wrong version); one line."""


@dataclass(frozen=True)
class RiskResult:
    """Per-candidate P(collision=1), P(failure=1) and whether the query was valid.

    Invalid candidates carry 1.0 in both risk arrays, never NaN.
    """

    collision: np.ndarray
    failure: np.ndarray
    valid: np.ndarray


def _default_bins() -> dict[str, Bins]:
    return {**preprocess.VEHICLE_BINS, **preprocess.SHARED_BINS}


def mutilated(network: DiscreteBayesianNetwork, nodes: list[str]) -> DiscreteBayesianNetwork:
    """The network with every edge into ``nodes`` cut and their CPDs uniform (do-surgery)."""
    out = DiscreteBayesianNetwork()
    out.add_nodes_from(network.nodes())
    out.add_edges_from((a, b) for a, b in network.edges() if b not in nodes)
    cpds = []
    for cpd in network.get_cpds():
        if cpd.variable in nodes:
            r = int(cpd.variable_card)
            cpds.append(TabularCPD(cpd.variable, r, np.full((r, 1), 1.0 / r),
                                   state_names={cpd.variable: list(cpd.state_names[cpd.variable])}))
        else:
            cpds.append(cpd)
    out.add_cpds(*cpds)
    return out


def do_query(
    network: DiscreteBayesianNetwork,
    target: str,
    do: Mapping[str, object],
    evidence: Mapping[str, object] | None = None,
    *,
    ve: Any = None,
) -> np.ndarray:
    """P(target | do(do), evidence) by graph surgery + variable elimination (exact).

    The intervened nodes lose their parents (``mutilated``) and are then conditioned on, i.e.
    the truncated factorisation; when no evidence node descends from an intervened one this
    is the back-door adjustment sum_z P(target | a, s, z) P(z | s) over the actions' parents
    z. Unlike pgmpy 1.1.2's ``CausalInference.query`` it keeps the caller's evidence.
    Returns the distribution in the target's state order. ``ve``: a cached
    ``VariableElimination`` of ``mutilated(network, list(do))``.
    """
    from pgmpy.inference import VariableElimination

    if ve is None:
        ve = VariableElimination(mutilated(network, list(do)))
    factor = ve.query([target], evidence={**(evidence or {}), **do}, show_progress=False)
    want = list(network.get_cpds(target).state_names[target])
    got = list(factor.state_names[target])
    return np.asarray(factor.values, dtype=float)[[got.index(w) for w in want]]


class RiskModel:
    """A fitted network plus compiled risk tables. See the module docstring."""

    STATE_KEYS: tuple[str, ...] = tuple(STATE_KEYS_DOC)

    def __init__(
        self,
        network: DiscreteBayesianNetwork,
        *,
        vehicle: str = "v2",
        bins: Mapping[str, Bins] | None = None,
        metadata: Mapping[str, Any] | None = None,
    ) -> None:
        if vehicle not in preprocess.VEHICLES:
            raise ValueError(f"vehicle must be one of {preprocess.VEHICLES}, got {vehicle!r}")
        self.network = network
        self.vehicle = vehicle
        self.bins: dict[str, Bins] = dict(_default_bins() if bins is None else bins)
        self.metadata: dict[str, Any] = dict(metadata or {})
        self.last_error: str | None = None
        #: The file this model was loaded from (None: built in memory).
        self.source: str | None = None
        self._num_bins = {
            "speed_kmh": self.bins["speed_cat"], "distance_m": self.bins["distance_cat"],
            "ttc_s": self.bins["ttc_cat"],
            "obstacle_m": self.bins["path_dist_cat"], "obstacle_closing_mps": self.bins["path_closing_cat"],
        }  # fmt: skip
        self._steer_edges = self.bins["steer_cat"].edges
        self._throttle_edges = self.bins["throttle_cat"].edges
        self._labels: dict[str, list] = {}
        self._tables: dict[str, tuple[np.ndarray, np.ndarray, dict[str, int], np.ndarray]] = {}
        self._fast: dict[str, dict[str, tuple[int, Any, int, int]]] = {}
        self._ve: dict[str, Any] = {}
        for v in preprocess.VEHICLES:
            self._check_nodes(v)
        self._labels["other_motion"] = self._states(f"{self.vehicle}_other_motion")
        self._labels["obstacle_class"] = self._states(f"{self.vehicle}_path_class")
        self._labels["direction"] = self._states(f"{self.vehicle}_direction")
        self._reverse_code = self._labels["direction"].index("reverse")
        self._forward_code = self._labels["direction"].index("forward")
        # contact_now: 0 none, 1 touching, 2 a moving vehicle (a model fitted before the third
        # level reads a moving-vehicle contact as touching)
        self._moving_code = 1 if len(self._states(f"{self.vehicle}_contact_now")) > 2 else 0
        self._key_spec = self._build_key_spec()
        self._tables[self.vehicle] = self._compile(self.vehicle)

    def _states(self, node: str) -> list:
        return list(self.network.get_cpds(node).state_names[node])

    @property
    def action_parents(self) -> tuple[str, ...]:
        """The action nodes among the parents of the queried car's collision node. Empty:
        the model gives every candidate of a state the same risk apart from the obstacle in
        its path, and risk-ranked selection refuses it
        (``crrl_mj.train.recovery.check_ranks_actions``)."""
        v = self.vehicle
        parents = set(self.network.get_parents(f"{v}_collision"))
        return tuple(n for n in (f"{v}_steer_cat", f"{v}_throttle_cat", f"{v}_direction") if n in parents)

    @property
    def label(self) -> str:
        """How error messages name this model (its file when it was loaded from one)."""
        return f"risk model {self.source}" if self.source else "this risk model"

    # ----------------------------------------------------------------- compile
    def evidence_nodes(self, vehicle: str | None = None) -> list[str]:
        """Axes of the compiled tables: three action nodes, then the state nodes."""
        v = vehicle or self.vehicle
        return [f"{v}_steer_cat", f"{v}_throttle_cat", f"{v}_direction", f"{v}_speed_cat", "distance_cat",
                "ttc_cat", f"{v}_other_motion", f"{v}_contact_now", f"{v}_path_dist_cat", f"{v}_path_closing_cat",
                f"{v}_path_class"]

    def _check_nodes(self, v: str) -> None:
        needed = [f"{v}_collision", f"{v}_off_road", f"{v}_failure", *self.evidence_nodes(v),
                  *(f"{v}_{side}_{n}" for side in ("front", "rear") for _, n in OBSTACLE_KEYS)]
        missing = [n for n in needed if n not in self.network.nodes]
        if missing:
            raise ValueError(f"network lacks nodes {missing} needed for {v}'s risk "
                             "(fitted by an older crrl_mj? refit with python -m crrl_mj.causal fit)")
        axes = set(self.evidence_nodes(v))
        import networkx as nx

        g = nx.DiGraph(self.network.edges())
        for outcome in (f"{v}_collision", f"{v}_off_road"):
            extra = set(self.network.get_parents(outcome)) - axes
            if extra:
                raise ValueError(f"{outcome} has parents {sorted(extra)} outside the compiled axes; "
                                 "fit with the constrained outcome structure (graph.fixed_parent_nodes)")
            if axes & nx.descendants(g, outcome):
                raise ValueError(f"an evidence node descends from {outcome}")
        failure = self.network.get_cpds(f"{v}_failure")
        if set(failure.variables[1:]) != {f"{v}_collision", f"{v}_off_road"}:
            raise ValueError(f"{v}_failure must be the OR of {v}_collision and {v}_off_road")

    def _gather(self, node: str, v: str) -> np.ndarray:
        """P(node=1 | parents) broadcast onto the evidence axes (shape of the axes)."""
        cpd = self.network.get_cpds(node)
        axes = self.evidence_nodes(v)
        card = [len(self._states(a)) for a in axes]
        one = list(cpd.state_names[node]).index(1)
        values = np.asarray(cpd.values, dtype=float)[one]  # axes = cpd.variables[1:]
        parents = list(cpd.variables[1:])
        # reorder each parent axis to the declared state order of the evidence node
        for i, p in enumerate(parents):
            got, want = list(cpd.state_names[p]), self._states(p)
            if got != want:
                values = np.take(values, [got.index(w) for w in want], axis=i)
        order = sorted(range(len(parents)), key=lambda i: axes.index(parents[i]))
        values = np.transpose(values, order) if parents else values
        shape = [card[i] if a in parents else 1 for i, a in enumerate(axes)]
        return np.broadcast_to(values.reshape(shape), card)

    def _compile(self, v: str) -> tuple[np.ndarray, np.ndarray, dict[str, int], np.ndarray]:
        """Flattened P(collision=1 | E), P(failure=1 | E) over the evidence axes, their strides,
        and both stacked (``(2, N + 1)``, last column the invalid candidate's 1.0)."""
        pc = self._gather(f"{v}_collision", v)
        po = self._gather(f"{v}_off_road", v)
        fail_cpd = self.network.get_cpds(f"{v}_failure")
        # failure = OR(collision, off_road) checked in _check_nodes; use the CPD's numbers
        vals = fail_cpd.get_values()[list(fail_cpd.state_names[f"{v}_failure"]).index(1)]
        names = fail_cpd.variables[1:]
        sn = fail_cpd.state_names
        grid = np.asarray(vals, dtype=float).reshape(2, 2)
        if names[0] != f"{v}_collision":
            grid = grid.T
        ci, oi = (list(sn[f"{v}_collision"]).index(1), list(sn[f"{v}_off_road"]).index(1))
        g = {(a, b): grid[ci if a else 1 - ci, oi if b else 1 - oi] for a in (0, 1) for b in (0, 1)}
        pf = (g[1, 1] * pc * po + g[1, 0] * pc * (1 - po) + g[0, 1] * (1 - pc) * po
              + g[0, 0] * (1 - pc) * (1 - po))  # fmt: skip
        shape = pc.shape
        strides = {k: int(np.prod(shape[i + 1:], dtype=np.int64)) for i, k in enumerate(_AXIS_KEYS)}
        # One (2, N + 1) array: row 0 collision, row 1 failure, and a last column of 1.0 that
        # invalid candidates index (risk 1.0), so one ``take`` answers a whole query.
        both = np.ones((2, pc.size + 1))
        both[0, :-1] = np.ascontiguousarray(pc).ravel()
        both[1, :-1] = np.ascontiguousarray(pf).ravel()
        return both[0, :-1], both[1, :-1], strides, both

    # -------------------------------------------------------------- evidence
    def _build_key_spec(self) -> dict[str, tuple[int, Any]]:
        """Per state key: (kind, argument) for the validation / binning hot path.

        kinds: 0 number >= 0 binned (inf allowed for ttc_s), 1 finite number binned,
        2 label -> code, 3 finite number (not compiled), 4 bool (not compiled), 5 label (not compiled),
        6 bool -> code 0/1.
        """
        spec: dict[str, tuple[int, Any]] = {}
        for key in STATE_KEYS_DOC:
            kind = key.split("_", 1)[1] if key.startswith(("front_", "rear_")) else key
            if kind in ("other_motion", "obstacle_class"):
                spec[key] = (2, {lab: i for i, lab in enumerate(self._labels[kind])})
            elif kind == "relative_position":
                spec[key] = (5, set(preprocess.SHARED_CATEGORICAL["v2_relative_to_v1"]))
            elif kind == "contact_with":
                spec[key] = (5, set(features.CONTACT_CLASSES))
            elif kind in ("approaching", "recovering"):
                spec[key] = (4, None)
            elif kind in ("in_contact", "contact_moving"):
                spec[key] = (6, None)
            elif kind == "obstacle_closing_mps":
                spec[key] = (1, self._num_bins[kind].edges)
            elif kind in ("heading_diff_rad", "closing_speed_mps"):
                spec[key] = (3, None)
            else:
                spec[key] = (0, self._num_bins[kind].edges)
        return spec

    def _state_codes(self, state: Mapping[str, object]) -> tuple[dict[str, int], str | None]:
        """Codes per present compiled key (other known keys validated), or an error message."""
        codes: dict[str, int] = {}
        spec = self._key_spec
        for key, value in state.items():
            entry = spec.get(key)
            if entry is None:
                return codes, f"unknown state key {key!r}; expected one of {list(self.STATE_KEYS)}"
            if value is None:
                continue
            kind, arg = entry
            if kind == 2 or kind == 5:
                if kind == 2:
                    code = arg.get(value) if isinstance(value, str) else None
                    if code is None:
                        return codes, f"{key} must be one of {list(arg)}, got {value!r}"
                    codes[key] = code
                elif not (isinstance(value, str) and value in arg):
                    return codes, f"{key} must be one of {sorted(arg)}, got {value!r}"
                continue
            if kind == 4 or kind == 6:
                if not (isinstance(value, (bool, np.bool_, int, np.integer)) and int(value) in (0, 1)):
                    return codes, f"{key} must be a bool, got {value!r}"
                if kind == 6:
                    codes[key] = int(value)
                continue
            if type(value) is float:
                x = value
            elif isinstance(value, (bool, np.bool_, str)):
                return codes, f"{key} must be a number, got {value!r}"
            else:
                try:
                    x = float(value)  # type: ignore[arg-type]
                except (TypeError, ValueError):
                    return codes, f"{key} must be a number, got {value!r}"
            if kind == 0:
                if not x >= 0.0 or (x == math.inf and key != "ttc_s"):  # False for NaN
                    return codes, f"{key} must be >= 0 and finite, got {value!r}"
                codes[key] = bisect_right(arg, x)
            else:
                if not math.isfinite(x):
                    return codes, f"{key} must be finite, got {value!r}"
                if kind == 1:
                    codes[key] = bisect_right(arg, x)
        moving = codes.pop("contact_moving", 0)
        if moving:
            if not codes.get("in_contact"):
                return codes, "contact_moving=True needs in_contact=True"
            codes["in_contact"] += self._moving_code
        return codes, None

    def _action_codes(self, steer: float, throttle: float) -> tuple[int, int, int]:
        rev = throttle < -preprocess.FORWARD_THROTTLE
        return (bisect_right(self._steer_edges, steer), bisect_right(self._throttle_edges, abs(throttle)),
                self._reverse_code if rev else self._forward_code)

    def evidence(
        self, state: Mapping[str, object], action: tuple[float, float], vehicle: str | None = None
    ) -> dict[str, object]:
        """Node evidence for one (state, action), as pgmpy takes it (front and rear obstacle
        nodes, not the derived path nodes). Raises ``ValueError`` for evidence ``risk`` would
        mark invalid."""
        v = vehicle or self.vehicle
        codes, error = self._state_codes(state)
        if error:
            raise ValueError(error)
        steer, throttle = float(action[0]), float(action[1])
        if not (abs(steer) <= ACTION_LIMIT and abs(throttle) <= ACTION_LIMIT):
            raise ValueError(f"action {action!r} outside [-1, 1]^2")
        s, t, d = self._action_codes(steer, throttle)
        ev: dict[str, object] = {
            f"{v}_steer_cat": self._states(f"{v}_steer_cat")[s],
            f"{v}_throttle_cat": self._states(f"{v}_throttle_cat")[t],
            f"{v}_direction": self._labels["direction"][d],
        }
        for key, code in codes.items():
            node = STATE_NODES[key].format(v=v)
            ev[node] = self._states(node)[code]
        return ev

    # ------------------------------------------------------------------ risk
    def risk(
        self, state: Mapping[str, object], candidates: np.ndarray, vehicle: str | None = None
    ) -> RiskResult:
        """P(collision=1 | do(action), state) and P(failure=1 | ...) for each candidate.

        ``candidates``: (K, 2) of (steer, throttle) in [-1, 1]; a single (2,) action is
        accepted too. ``state``: raw values under ``STATE_KEYS``. With every key of
        ``COMPILED_KEYS`` given this is a table look-up; otherwise ``risk_do`` answers. A
        wrong candidates shape is a programming error (``ValueError``); everything else is
        data and is reported per candidate through ``valid``.
        """
        cand = np.asarray(candidates, dtype=float)
        if cand.ndim == 1 and cand.shape[0] == 2:
            cand = cand[None, :]
        if cand.ndim != 2 or cand.shape[1] != 2:
            raise ValueError(f"candidates must have shape (K, 2), got {np.shape(candidates)}")
        v = vehicle or self.vehicle
        k = cand.shape[0]
        self.last_error = None
        if v not in preprocess.VEHICLES:
            return self._invalid(k, f"unknown vehicle {v!r}")
        if type(state) is not dict and not isinstance(state, Mapping):
            return self._invalid(k, f"state must be a mapping, got {type(state).__name__}")
        table = self._tables.get(v)
        if table is None:
            table = self._tables[v] = self._compile(v)
            self._fast.pop(v, None)
        both, st = table[3], table[2]
        offsets = self._offsets(state, v)
        if offsets is None:  # a bad value, a compiled key missing or an unusual type: the slow path
            codes, error = self._state_codes(state)
            if error:
                return self._invalid(k, error)
            if len(codes) < len(COMPILED_KEYS):
                return self.risk_do(state, cand, v)
            offsets = self._offsets_of(codes, st)
        front, rear = offsets
        if k <= _SMALL_K:
            return self._risk_small(cand, front, rear, both, st)
        steer = cand[:, 0]
        throttle = cand[:, 1]
        mag = np.abs(throttle)
        ok = (np.abs(steer) <= ACTION_LIMIT) & (mag <= ACTION_LIMIT)  # False for NaN
        rev = throttle < -preprocess.FORWARD_THROTTLE
        idx = (
            np.where(rev, rear + self._reverse_code * st["direction"], front + self._forward_code * st["direction"])
            + np.searchsorted(self._steer_edges, steer, side="right") * st["steer"]
            + np.searchsorted(self._throttle_edges, mag, side="right") * st["throttle"]
        )
        idx[~ok] = both.shape[1] - 1
        out = both.take(idx, axis=1)
        if not ok.all():
            self.last_error = "action outside [-1, 1]^2 or not finite"
        return RiskResult(out[0], out[1], ok)

    def _fast_spec(self, v: str) -> dict[str, tuple[int, Any, int, int]]:
        """Per state key: (kind, bin edges / label codes, slot, stride) for ``_offsets``.
        slot 0 = an axis every candidate shares, 1 = the front obstacle's (forward
        candidates), 2 = the rear obstacle's (reverse candidates), -1 = validated only."""
        st = self._tables[v][2]
        kinds = {0: _NONNEG, 1: _FINITE_BINNED, 2: _LABEL, 3: _FINITE, 4: _BOOL, 5: _LABEL_CHECKED, 6: _BOOL_CODE}
        stride_of = {**{key: st[key] for key in SIMPLE_KEYS},
                     **{f"{side}_{k}": st[f"path_{n.split('_')[0]}"] for side in ("front", "rear")
                        for k, n in OBSTACLE_KEYS}}  # fmt: skip
        spec = {}
        for key, (kind, arg) in self._key_spec.items():
            slot = -1 if key not in COMPILED_KEYS else (1 if key.startswith("front_") else
                                                         2 if key.startswith("rear_") else 0)
            if key == "contact_moving":  # adds _moving_code to in_contact's code (checked after the loop)
                slot = 3
            spec[key] = (kinds[kind], arg, slot, stride_of.get(key, 0))
        return spec

    def _offsets(self, state: Mapping[str, object], v: str) -> tuple[int, int] | None:
        """The hot path of ``risk``: validate the state and fold every compiled key straight
        into the two table offsets (forward candidates index the front obstacle, reverse
        ones the rear one). ``None`` when a value is bad or a compiled key is missing
        (``_state_codes`` then says why / ``risk_do`` answers)."""
        spec = self._fast.get(v)
        if spec is None:
            spec = self._fast[v] = self._fast_spec(v)
        shared = front = rear = 0
        seen = 0
        moving = False
        inf = math.inf
        for key, value in state.items():
            entry = spec.get(key)
            if entry is None:
                return None
            if value is None:
                continue
            kind, arg, slot, stride = entry
            if kind == _LABEL:
                if type(value) is not str:
                    return None
                code = arg.get(value)
                if code is None:
                    return None
            elif kind <= _FINITE:
                if type(value) is not float:
                    if isinstance(value, (bool, np.bool_, str)):
                        return None
                    try:
                        value = float(value)  # type: ignore[arg-type]
                    except (TypeError, ValueError):
                        return None
                if kind == _NONNEG:
                    if not value >= 0.0 or (value == inf and key != "ttc_s"):  # False for NaN
                        return None
                elif not -inf < value < inf:
                    return None
                if kind == _FINITE:
                    continue
                code = bisect_right(arg, value)
            elif kind == _BOOL_CODE or kind == _BOOL:
                if value is True or value is False:
                    code = 1 if value else 0
                elif isinstance(value, (bool, np.bool_, int, np.integer)) and int(value) in (0, 1):
                    code = int(value)
                else:
                    return None
                if kind == _BOOL:
                    continue
                if slot == 3:
                    moving = code == 1
                    continue
            else:
                if not (type(value) is str and value in arg):
                    return None
                continue
            seen += 1
            if slot == 0:
                shared += code * stride
            elif slot == 1:
                front += code * stride
            else:
                rear += code * stride
        if seen < len(COMPILED_KEYS):
            return None
        if moving:
            if state.get("in_contact") is not True:
                return None  # the slow path says why (or handles numpy bools)
            shared += self._moving_code * spec["in_contact"][3]
        return shared + front, shared + rear

    @staticmethod
    def _offsets_of(codes: Mapping[str, int], st: Mapping[str, int]) -> tuple[int, int]:
        """``_offsets`` from ``_state_codes``' codes (the same numbers, the slow way)."""
        shared = sum(codes[key] * st[key] for key in SIMPLE_KEYS)
        side = {s_: sum(codes[f"{s_}_{k}"] * st[f"path_{n.split('_')[0]}"] for k, n in OBSTACLE_KEYS)
                for s_ in ("front", "rear")}
        return shared + side["front"], shared + side["rear"]

    def _risk_small(self, cand: np.ndarray, front: int, rear: int, both: np.ndarray, st) -> RiskResult:
        """Plain-Python indexing for the arbiter's few candidates: numpy's per-call
        overhead (~1 us per ufunc) would dominate at K <= 16. One ``take`` gathers the
        collision and failure risks of every candidate."""
        s_stride, t_stride, d_stride = st["steer"], st["throttle"], st["direction"]
        s_edges, t_edges = self._steer_edges, self._throttle_edges
        front += self._forward_code * d_stride
        rear += self._reverse_code * d_stride
        limit = -preprocess.FORWARD_THROTTLE
        invalid = both.shape[1] - 1
        idx = []
        all_ok = True
        for steer, throttle in cand.tolist():
            mag = abs(throttle)
            if abs(steer) <= ACTION_LIMIT and mag <= ACTION_LIMIT:  # False for NaN
                idx.append((rear if throttle < limit else front) + bisect_right(s_edges, steer) * s_stride
                           + bisect_right(t_edges, mag) * t_stride)  # fmt: skip
            else:
                idx.append(invalid)
                all_ok = False
        out = both.take(idx, axis=1)
        if all_ok:
            valid = np.ones(len(idx), dtype=bool)
        else:
            valid = np.array([i != invalid for i in idx], dtype=bool)
            self.last_error = "action outside [-1, 1]^2 or not finite"
        return RiskResult(out[0], out[1], valid)

    def table_risk(self, table: pd.DataFrame, vehicle: str | None = None) -> np.ndarray:
        """P(collision=1 | E) for every row of a ``preprocess`` table from its node columns
        (the evidence of that row as logged; NaN where a node is missing). Same numbers as
        ``risk`` on the row's raw state."""
        v = vehicle or self.vehicle
        if v not in self._tables:
            self._tables[v] = self._compile(v)
        coll, _, st, _ = self._tables[v]
        keys = _AXIS_KEYS
        idx = np.zeros(len(table), dtype=np.int64)
        ok = np.ones(len(table), dtype=bool)
        for key, node in zip(keys, self.evidence_nodes(v), strict=True):
            lookup = {s_: i for i, s_ in enumerate(self._states(node))}
            codes = table[node].map(lookup).to_numpy(dtype=float)
            ok &= ~np.isnan(codes)
            idx += np.nan_to_num(codes).astype(np.int64) * st[key]
        return np.where(ok, coll[np.where(ok, idx, 0)], np.nan)

    def _invalid(self, k: int, reason: str) -> RiskResult:
        self.last_error = reason
        return RiskResult(np.ones(k), np.ones(k), np.zeros(k, dtype=bool))

    def risk_ve(
        self, state: Mapping[str, object], candidates: np.ndarray, vehicle: str | None = None
    ) -> RiskResult:
        """Reference: observational P(outcome | action, state), one pgmpy
        ``VariableElimination`` query per candidate (slow)."""
        from pgmpy.inference import VariableElimination

        if "observe" not in self._ve:
            self._ve["observe"] = VariableElimination(self.network)
        ve = self._ve["observe"]
        return self._per_candidate(state, candidates, vehicle, lambda node, ev, action_ev: _dist(
            ve.query([node], evidence={**ev, **action_ev}, show_progress=False), node, self._states(node)))

    def risk_do(
        self, state: Mapping[str, object], candidates: np.ndarray, vehicle: str | None = None
    ) -> RiskResult:
        """P(outcome=1 | do(action), state) by ``do_query`` (surgery on the action nodes +
        variable elimination, exact). Equal to ``risk`` when every compiled key is given;
        with keys missing it adjusts for the action nodes' parents (the logged policy's
        dependence on the state), which conditioning would not."""
        v = vehicle or self.vehicle
        actions = [f"{v}_steer_cat", f"{v}_throttle_cat", f"{v}_direction"]
        key = f"do_{v}"
        if key not in self._ve:
            from pgmpy.inference import VariableElimination

            self._ve[key] = VariableElimination(mutilated(self.network, actions))
        ve = self._ve[key]
        return self._per_candidate(state, candidates, v, lambda node, ev, action_ev: do_query(
            self.network, node, action_ev, ev, ve=ve))

    def _per_candidate(self, state, candidates, vehicle, query) -> RiskResult:
        v = vehicle or self.vehicle
        cand = np.atleast_2d(np.asarray(candidates, dtype=float))
        out = np.ones((2, len(cand)))
        valid = np.zeros(len(cand), dtype=bool)
        for i, action in enumerate(cand):
            try:
                ev = self.evidence(state, (action[0], action[1]), v)
                action_ev = {n: ev.pop(n) for n in (f"{v}_steer_cat", f"{v}_throttle_cat", f"{v}_direction")}
                with warnings.catch_warnings():
                    warnings.simplefilter("error", RuntimeWarning)
                    for j, node in enumerate((f"{v}_collision", f"{v}_failure")):
                        dist = query(node, ev, action_ev)
                        p = float(dist[self._states(node).index(1)])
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
        """Write the model file atomically (see the module docstring for the format).

        Refuses to replace an existing file unless ``overwrite``.
        """
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists (pass overwrite=True / force=true to replace it)")
        _write_archive(path, *_serialise(self.network, self.bins, self.metadata, self.vehicle))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> RiskModel:
        """Load a file written by ``save`` (no code execution; every digest checked).

        Raises ``FileNotFoundError`` or ``ModelFileError`` (a ``ValueError``) with a one-line
        message: damaged file, digest mismatch, the old pickle format (with the converter
        command), wrong version.
        """
        path = Path(path)
        if not path.is_file():
            if path.exists():
                raise ModelFileError(f"{path} is not a file")
            raise FileNotFoundError(f"no such risk model file: {path}")
        header, arrays = _read_file(path)
        try:
            network = _network_from(header, arrays)
            bins = {k: Bins(tuple(float(e) for e in b["edges"]), tuple(b["labels"]), b.get("unit", ""))
                    for k, b in header["bins"].items()}
            model = cls(network, vehicle=header["vehicle"], bins=bins, metadata=header.get("metadata", {}))
            model.source = str(path)
            return model
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None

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
            "collision_parents": sorted(self.network.get_parents(f"{self.vehicle}_collision")),
            "vehicle": self.vehicle,
            "metadata": self.metadata,
        }


def _dist(factor, node: str, states: list) -> np.ndarray:
    got = list(factor.state_names[node])
    return np.asarray(factor.values, dtype=float)[[got.index(s) for s in states]]


# --------------------------------------------------------------------------- file format
def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _array_digest(a: np.ndarray) -> str:
    return _sha256(f"{a.dtype.str}{a.shape}".encode() + np.ascontiguousarray(a).tobytes())


def _header_digest(header: Mapping[str, Any]) -> str:
    body = {k: v for k, v in header.items() if k != "digest"}
    return _sha256(json.dumps(body, sort_keys=True).encode())


def _json_state(x: Any) -> Any:
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def _serialise(network, bins, metadata, vehicle) -> tuple[dict, dict[str, np.ndarray]]:
    arrays: dict[str, np.ndarray] = {}
    cpds = []
    for cpd in network.get_cpds():
        values = np.ascontiguousarray(cpd.get_values(), dtype=np.float64)
        digest = _array_digest(values)
        name = f"cpd/{digest[:32]}.npy"
        arrays[name] = values
        cpds.append({
            "variable": cpd.variable,
            "evidence": list(cpd.variables[1:]),
            "cardinality": [int(c) for c in cpd.cardinality],
            "state_names": {k: [_json_state(s) for s in v] for k, v in cpd.state_names.items()},
            "values": name,
            "shape": list(values.shape),
            "sha256": digest,
        })  # fmt: skip
    header = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "vehicle": vehicle,
        "nodes": list(network.nodes()),
        "edges": [list(e) for e in network.edges()],
        "cpds": cpds,
        "bins": {k: {"edges": [float(e) for e in b.edges], "labels": list(b.labels), "unit": b.unit}
                 for k, b in bins.items()},
        "metadata": json.loads(json.dumps(metadata, default=_json_default)),
    }
    header["digest"] = _header_digest(header)
    return header, arrays


def _json_default(x: Any) -> Any:
    if isinstance(x, (np.integer, np.floating, np.bool_)):
        return x.item()
    if isinstance(x, (tuple, set)):
        return list(x)
    return str(x)


#: The archive's comment is the hex SHA-256 of every byte before it (all members, the
#: central directory and the end record), so any flipped byte anywhere is caught.
_DIGEST_LEN = 64


def _write_archive(path: Path, header: dict, arrays: Mapping[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        zf.writestr("header.json", json.dumps(header, sort_keys=True))
        for name, array in arrays.items():
            member = io.BytesIO()
            np.save(member, array, allow_pickle=False)
            zf.writestr(name, member.getvalue())
        zf.comment = b"0" * _DIGEST_LEN
    data = bytearray(buf.getvalue())
    data[-_DIGEST_LEN:] = _sha256(bytes(data[:-_DIGEST_LEN])).encode()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as raw:
        raw.write(bytes(data))


def _read_file(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ModelFileError(f"cannot read {path}: {exc.strerror or exc}") from None
    magic = data[:4]
    if magic[:2] == b"\x1f\x8b":
        raise ModelFileError(
            f"{path} is a risk model in the old pickle format, which is not loaded (a pickle can run "
            f"code); if you trust it, convert it: python -m crrl_mj.causal convert {path} "
            f"{path.with_suffix(SUFFIX)} --trust"
        )
    if magic != b"PK\x03\x04":
        raise ModelFileError(f"{path} is not a risk model file (expected a {SUFFIX} archive)")
    if len(data) <= _DIGEST_LEN or _sha256(data[:-_DIGEST_LEN]).encode() != data[-_DIGEST_LEN:]:
        raise ModelFileError(f"{path} is damaged or not a risk model file: file digest mismatch")
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            header = json.loads(zf.read("header.json"))
            if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
                raise ModelFileError(f"{path} is not a risk model file")
            if header.get("version") != FORMAT_VERSION:
                raise ModelFileError(f"{path} has format version {header.get('version')}, this code reads "
                                     f"{FORMAT_VERSION}; refit it with python -m crrl_mj.causal fit")
            if header.get("digest") != _header_digest(header):
                raise ModelFileError(f"{path} is damaged: header digest mismatch")
            arrays = {}
            for c in header["cpds"]:
                name = c["values"]
                if name in arrays:
                    continue
                a = np.load(io.BytesIO(zf.read(name)), allow_pickle=False)
                if _array_digest(a) != c["sha256"]:
                    raise ModelFileError(f"{path} is damaged: digest mismatch in {name}")
                arrays[name] = a
    except ModelFileError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, KeyError, EOFError, OSError, ValueError, TypeError,
            UnicodeDecodeError, json.JSONDecodeError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ModelFileError(f"{path} is damaged or not a risk model file ({msg})") from None
    except Exception as exc:  # zlib.error and other decoder failures
        raise ModelFileError(f"{path} is damaged ({type(exc).__name__}: {exc})") from None
    return header, arrays


def _network_from(header: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> DiscreteBayesianNetwork:
    network = DiscreteBayesianNetwork()
    network.add_nodes_from(header["nodes"])
    network.add_edges_from(tuple(e) for e in header["edges"])
    cpds = []
    for c in header["cpds"]:
        values = arrays[c["values"]]
        if list(values.shape) != list(c["shape"]) or not np.isfinite(values).all():
            raise ValueError(f"CPD of {c['variable']} has bad values")
        card = c["cardinality"]
        cpds.append(TabularCPD(
            c["variable"], card[0], values, evidence=c["evidence"] or None,
            evidence_card=card[1:] or None, state_names={k: list(v) for k, v in c["state_names"].items()},
        ))  # fmt: skip
    network.add_cpds(*cpds)
    network.check_model()
    return network


def convert_pickle(src: str | os.PathLike[str], dst: str | os.PathLike[str], *, trust: bool,
                   overwrite: bool = False) -> Path:
    """Convert a model file of the old gzip-pickle format into the current format.

    The pickle is read by :class:`_DataUnpickler` (data classes only; any other global is refused
    unread); ``trust=True`` is still required. The network, bins and metadata are carried over; a network fitted by an older
    crrl_mj without the obstacle/direction nodes converts, but ``RiskModel.load`` then says
    it needs refitting.
    """
    if not trust:
        raise ValueError("converting reads a pickle (through a data-only allowlist): pass trust=True "
                         "(--trust) only for a file you trust")
    import pickle

    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError(f"output {dst} is the input file")
    if dst.exists() and not overwrite:
        raise FileExistsError(f"{dst} exists (pass --force to replace it)")
    try:
        with gzip.open(src, "rb") as f:
            payload = _DataUnpickler(f).load()
    except (FileNotFoundError, pickle.UnpicklingError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise ValueError(f"{src}: {exc}") from None
    except Exception as exc:
        raise ValueError(f"{src} is not an old-format risk model ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
        raise ValueError(f"{src} is not an old-format risk model")
    header, arrays = _serialise(payload["network"], payload.get("bins") or _default_bins(),
                                payload.get("metadata") or {}, payload.get("vehicle", "v2"))
    _write_archive(dst, header, arrays)
    return dst


def _latin1_encode(text: str, encoding: str = "utf-8") -> bytes:
    """``_codecs.encode`` as protocol-2 pickles use it for bytes (``latin1`` only: a codec name
    from a file never picks a codec module)."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise ValueError(f"refused to decode bytes with codec {encoding!r} (an old risk model uses latin1)")
    return text.encode("latin1")


def _convertible_globals() -> dict[tuple[str, str], Any]:
    """The exact ``(module, name)`` globals an old-format risk model pickle may hold, mapped to
    the objects this module takes from numpy, networkx, pgmpy and the standard library itself."""
    import builtins
    import collections
    import copyreg

    import networkx.classes.coreviews as coreviews
    import networkx.classes.reportviews as reportviews
    from pgmpy.factors.discrete import CPD

    from crrl_mj.causal import preprocess

    allowed: dict[tuple[str, str], Any] = {}
    for name in ("set", "frozenset", "complex", "dict", "list", "tuple", "int", "float", "str", "bool", "bytes",
                 "bytearray", "object"):
        allowed[("builtins", name)] = getattr(builtins, name)
        allowed[("__builtin__", name)] = getattr(builtins, name)
    allowed[("__builtin__", "long")] = int
    allowed[("__builtin__", "unicode")] = str
    allowed[("_codecs", "encode")] = _latin1_encode
    allowed[("collections", "OrderedDict")] = collections.OrderedDict
    allowed[("collections", "defaultdict")] = collections.defaultdict
    allowed[("copyreg", "_reconstructor")] = copyreg._reconstructor
    allowed[("copy_reg", "_reconstructor")] = copyreg._reconstructor
    core = np._core if hasattr(np, "_core") else np.core
    for package in ("numpy.core", "numpy._core"):
        allowed[(f"{package}.multiarray", "_reconstruct")] = core.multiarray._reconstruct
        allowed[(f"{package}.multiarray", "scalar")] = core.multiarray.scalar
        allowed[(f"{package}.numeric", "_frombuffer")] = core.numeric._frombuffer
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    for name in ("BoolDType", "Int8DType", "Int16DType", "Int32DType", "Int64DType", "UInt8DType", "UInt16DType",
                 "UInt32DType", "UInt64DType", "Float16DType", "Float32DType", "Float64DType", "StrDType",
                 "LongDType", "ULongDType", "LongLongDType", "ULongLongDType"):
        if hasattr(np.dtypes, name):
            allowed[("numpy.dtypes", name)] = getattr(np.dtypes, name)
    allowed[("pgmpy.factors.discrete.CPD", "TabularCPD")] = CPD.TabularCPD
    allowed[("pgmpy.models.DiscreteBayesianNetwork", "DiscreteBayesianNetwork")] = DiscreteBayesianNetwork
    for name in ("NodeView", "NodeDataView", "OutEdgeView", "InEdgeView", "EdgeView", "OutEdgeDataView",
                 "InEdgeDataView", "EdgeDataView", "DiDegreeView", "InDegreeView", "OutDegreeView", "DegreeView"):
        if hasattr(reportviews, name):
            allowed[("networkx.classes.reportviews", name)] = getattr(reportviews, name)
    for name in ("AtlasView", "AdjacencyView"):
        allowed[("networkx.classes.coreviews", name)] = getattr(coreviews, name)
    allowed[("crrl_mj.causal.preprocess", "Bins")] = preprocess.Bins
    return allowed


class _DataUnpickler:
    """Unpickles an old-format model without running code from it: a global is looked up in
    :func:`_convertible_globals`, an allowlist of exact (module, name) pairs of data classes
    (pgmpy's network and CPD, networkx's graph views, the bins), numpy's array / dtype / scalar
    rebuilders and builtin containers, each mapped to its object by this module. Nothing is
    imported by a name from the file and nothing is allowed by a package prefix: any other
    global (``os.system``, ``builtins.open``, ``subprocess.Popen``, ...) is refused unread."""

    def __init__(self, file) -> None:
        import pickle

        outer = self
        self._allowed = _convertible_globals()

        class _Restricted(pickle.Unpickler):
            def find_class(self, module: str, name: str):
                return outer.find_class(module, name)

        self._unpickler = _Restricted(file)

    def find_class(self, module: str, name: str, load=None):
        import pickle

        obj = self._allowed.get((module, name))
        if obj is None:
            raise pickle.UnpicklingError(f"refused to load {module}.{name}: an old risk model holds only "
                                         "pgmpy/networkx/numpy/crrl_mj.causal data classes (exact names)")
        return obj

    def load(self):
        return self._unpickler.load()


def fit_risk_model(
    table: pd.DataFrame,
    *,
    refine: bool = True,
    time_budget_s: float = 60.0,
    max_iter: int = 200,
    equivalent_sample_size: float = 10.0,
    prior: str = graph.DEFAULT_PRIOR,
    vehicle: str = "v2",
    logistic: bool = True,
    outcome_model: str | None = None,
    interventions: pd.DataFrame | None = None,
    intervention_weight: float = INTERVENTION_WEIGHT,
) -> RiskModel:
    """Fit a ``RiskModel`` from a ``preprocess.table_from_telemetry`` table.

    Expert DAG -> (optional) BIC refinement of the non-outcome nodes bounded by
    ``time_budget_s`` / ``max_iter`` (outcome and path nodes keep their expert parents:
    the constrained structure) -> CPDs (logistic outcomes, ``prior``-smoothed tables
    elsewhere) -> compiled risk tables.

    ``interventions``: a table of forced rollouts from restored states (``python -m
    crrl_mj.envs.intervention``, ``mode=collect`` or ``check``). Its rows enter the collision
    CPD's logistic fit, each forced rollout with weight ``intervention_weight`` (a logged
    step weighs 1; see ``INTERVENTION_WEIGHT``); the other CPDs are fitted on the logs only.
    """
    t0 = time.monotonic()
    outcome_model = outcome_model or graph.DEFAULT_OUTCOME_MODEL
    data = preprocess.node_frame(table)
    extra = None
    if interventions is not None and len(interventions):
        if not (math.isfinite(intervention_weight) and intervention_weight > 0):
            raise ValueError(f"intervention_weight must be a finite number > 0, got {intervention_weight!r}")
        extra = preprocess.intervention_rows(interventions)
        extra["weight"] = extra["weight"] * intervention_weight
    if refine:
        dag, report = graph.refine_structure(
            data, time_budget_s=time_budget_s, max_iter=max_iter, exclude=graph.fixed_parent_nodes(),
        )  # fmt: skip
    else:
        dag, report = graph.expert_dag(), graph.RefineReport(rows=len(data))
    t1 = time.monotonic()
    fit_info: dict[str, Any] = {}
    network = graph.fit_cpds(dag, data, equivalent_sample_size=equivalent_sample_size, prior=prior,
                             logistic=logistic, fit_info=fit_info, outcome_model=outcome_model,
                             interventions=extra)
    t2 = time.monotonic()
    counts = {}
    for v in preprocess.VEHICLES:
        for o in ("collision_now", "off_road_now", "collision", "failure"):
            col = table.get(f"{v}_{o}")
            counts[f"{v}_{o}"] = int(pd.to_numeric(col, errors="coerce").fillna(0).sum()) if col is not None else 0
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
        "outcome_cpds": outcome_model if logistic else "tabular",
        "logistic_fit": fit_info,
        "outcome_horizon_steps": preprocess.OUTCOME_HORIZON_STEPS,
        "outcome_counts": counts,
        "interventional_rollouts": int(pd.to_numeric(interventions["rollouts"]).sum()) if extra is not None else 0,
        "intervention_weight": intervention_weight if extra is not None else None,
        "created_unix": time.time(),
    }
    model = RiskModel(network, vehicle=vehicle, metadata=metadata)
    model.metadata["compile_seconds"] = round(time.monotonic() - t2, 3)
    return model
