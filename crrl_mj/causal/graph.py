"""The causal graph: expert DAG, constrained refinement, CPD fitting (docs/causal.md, "Edges").

``EDGE_FAMILIES`` is the paper's section "Edge Structure" as data, one template list per
family with ``{v}`` = the vehicle and ``{o}`` = the other vehicle; ``expert_edges()``
instantiates it for both cars. Two small families are ours and say so: the paper lists
off_road as an outcome without parents, and the failure flag (collision OR off-road) that
the risk model also answers for.

Refinement is pgmpy's hill climbing on BIC ("bic-d") with the expert edges required, the
causally impossible directions forbidden (``forbidden_edges``) and a wall-clock budget
(pgmpy has no timeout; ``_BudgetedHillClimb`` stops the search when it runs out).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import networkx as nx
import numpy as np
import pandas as pd
from pgmpy.causal_discovery import ExpertKnowledge, HillClimbSearch
from pgmpy.factors.discrete import TabularCPD
from pgmpy.models import DiscreteBayesianNetwork
from pgmpy.parameter_estimator import DiscreteBayesianEstimator
from pgmpy.structure_score import BIC

from crrl_mj.causal import preprocess

log = logging.getLogger(__name__)

VEHICLES = preprocess.VEHICLES
SHARED_NODES = ("distance_cat", "ttc_cat", "relative_velocity_cat", "heading_diff_cat",
                "v2_relative_to_v1", "is_approaching")  # fmt: skip
#: Shared nodes with edges into both cars' collision and reward (the paper's list).
SPATIAL_CAUSES = ("distance_cat", "ttc_cat", "heading_diff_cat", "v2_relative_to_v1", "is_approaching")
#: The spatial causes kept as direct parents of collision (the constrained outcome family, see
#: ``OUTCOME_PARENTS``); the other three reach reward only.
COLLISION_SPATIAL_CAUSES = ("distance_cat", "ttc_cat")

ACTION_SUFFIXES = ("throttle_cat", "steer_cat", "direction")
#: Deterministic nodes: failure = collision OR off-road; path_* = the front_* or rear_* node
#: chosen by the direction of travel.
PATH_KINDS = ("dist_cat", "closing_cat", "class")
OUTCOME_SUFFIXES = ("collision", "off_road", "respawned", "failure", "reward_cat")
PREV_SUFFIXES = ("throttle_prev", "steer_prev", "reward_prev")
NEXT_SUFFIXES = ("throttle_next", "steer_next")

#: The paper's edge families (section "Edge Structure"), plus our two marked ``(ours)``.
EDGE_FAMILIES: dict[str, list[tuple[str, str]]] = {
    # 1. Action-to-state and state-to-outcome.
    "intra_vehicle": [
        ("{v}_throttle_cat", "{v}_accel_cat"),
        ("{v}_accel_cat", "{v}_speed_cat"),
        ("{v}_throttle_cat", "{v}_speed_cat"),
        ("{v}_speed_cat", "{v}_collision"),
        ("{v}_steer_cat", "{v}_collision"),
        ("{v}_speed_cat", "{v}_reward_cat"),
    ],
    # (ours) 1b. The obstacle in the commanded path (crrl_mj.envs.obstacles): the direction
    # picks the front or the rear obstacle; its gap, closing speed and class, and how hard
    # the car is driven into it (throttle magnitude and direction), reach collision.
    "obstacle_path": [
        *[(f"{{v}}_{side}_{kind}", f"{{v}}_path_{kind}") for side in ("front", "rear") for kind in PATH_KINDS],
        *[("{v}_direction", f"{{v}}_path_{kind}") for kind in PATH_KINDS],
        *[(f"{{v}}_path_{kind}", "{v}_collision") for kind in PATH_KINDS],
        ("{v}_front_class", "{v}_front_closing_cat"),
        ("{v}_rear_class", "{v}_rear_closing_cat"),
        ("{v}_direction", "{v}_collision"),
        ("{v}_throttle_cat", "{v}_collision"),
    ],
    # (ours) 1c. Contact now: a car touching something (seen by the rays or not) is more
    # likely still touching it in 1 s, and its contact is what starts a recovery.
    "contact_state": [
        ("{v}_contact_now", "{v}_collision"),
        ("{v}_contact_now", "{v}_recovering"),
    ],
    # 2. Reward feedback and value.
    "reward_feedback": [
        ("{v}_reward_cat", "{v}_throttle_next"),
        ("{v}_reward_cat", "{v}_steer_next"),
        ("{v}_throttle_prev", "{v}_reward_cat"),
        ("{v}_steer_prev", "{v}_reward_cat"),
        ("{v}_reward_prev", "{v}_reward_cat"),
        ("{v}_state_value", "{v}_throttle_next"),
        ("{v}_state_value", "{v}_steer_next"),
    ],
    # 3. Recovery and failure propagation.
    "recovery_failure": [
        ("{v}_collision", "{v}_reward_cat"),
        ("{v}_collision", "{v}_respawned"),
        ("{v}_respawned", "{v}_throttle_next"),
        ("{v}_respawned", "{v}_steer_next"),
        ("{v}_recovering", "{v}_throttle_next"),
        ("{v}_recovering", "{v}_steer_next"),
        ("{v}_recovering", "{v}_reward_cat"),
    ],
    # 4a. Cross-vehicle: the other car's speed, steering and acceleration reach this car's
    # collision; its collision reaches this car's next actions; its recovery this reward.
    # The other car's speed, steering and acceleration reach this car's collision through
    # how it moves relative to this car (``{v}_other_motion``, ours: a constrained structure
    # with one node instead of three extra collision parents).
    "cross_vehicle": [
        ("{o}_speed_cat", "{v}_other_motion"),
        ("{o}_steer_cat", "{v}_other_motion"),
        ("{o}_accel_cat", "{v}_other_motion"),
        ("{v}_other_motion", "{v}_collision"),
        ("{o}_collision", "{v}_throttle_next"),
        ("{o}_collision", "{v}_steer_next"),
        ("{o}_recovering", "{v}_reward_cat"),
    ],
    # 4b. Spatial: shared nodes -> both cars' collision and reward; speed -> relative
    # velocity -> TTC. distance -> TTC and relative velocity -> approaching are ours (TTC is
    # distance / closing speed, approaching is closing speed > 0.5 m/s by construction).
    "spatial": [
        *[(s, "{v}_collision") for s in COLLISION_SPATIAL_CAUSES],
        *[(s, "{v}_reward_cat") for s in SPATIAL_CAUSES],
        ("{v}_speed_cat", "relative_velocity_cat"),
        ("relative_velocity_cat", "ttc_cat"),
        ("distance_cat", "ttc_cat"),
        ("relative_velocity_cat", "is_approaching"),
    ],
    # (ours) off-road needs causes: speed and steering, as for collision.
    "off_road_outcome": [
        ("{v}_speed_cat", "{v}_off_road"),
        ("{v}_steer_cat", "{v}_off_road"),
        ("{v}_direction", "{v}_off_road"),
    ],
    # (ours) failure = collision OR off_road, a deterministic definition (docs/causal.md).
    "failure_definition": [
        ("{v}_collision", "{v}_failure"),
        ("{v}_off_road", "{v}_failure"),
    ],
}
PAPER_FAMILIES = ("intra_vehicle", "reward_feedback", "recovery_failure", "cross_vehicle", "spatial")
#: Outcome nodes whose parents are fixed by the expert families (constrained structure):
#: structure learning never changes them.
OUTCOME_NODES = ("collision", "off_road", "failure")


def fixed_parent_nodes() -> list[str]:
    """Nodes kept out of structure learning: outcomes and the deterministic path nodes."""
    return [f"{v}_{n}" for v in VEHICLES for n in (*OUTCOME_NODES, *(f"path_{k}" for k in PATH_KINDS))]


def _instantiate(template: tuple[str, str], v: str) -> tuple[str, str]:
    o = "v2" if v == "v1" else "v1"
    return template[0].format(v=v, o=o), template[1].format(v=v, o=o)


def family_edges(family: str) -> list[tuple[str, str]]:
    """The edges of one family for both vehicles (deduplicated, order kept)."""
    edges = [_instantiate(t, v) for v in VEHICLES for t in EDGE_FAMILIES[family]]
    return list(dict.fromkeys(edges))


def nodes() -> list[str]:
    """Every node of the graph, per-vehicle nodes first."""
    return list(preprocess.node_states())


def expert_edges() -> list[tuple[str, str]]:
    """All expert edges of every family, both vehicles."""
    return list(dict.fromkeys(e for fam in EDGE_FAMILIES for e in family_edges(fam)))


def expert_dag() -> nx.DiGraph:
    """The expert DAG over ``nodes()``; raises if a family edit ever introduces a cycle."""
    g = nx.DiGraph()
    g.add_nodes_from(nodes())
    g.add_edges_from(expert_edges())
    unknown = set(g.nodes) - set(nodes())
    if unknown:
        raise ValueError(f"edge families use undeclared nodes {sorted(unknown)}")
    if not nx.is_directed_acyclic_graph(g):
        raise ValueError(f"expert graph has a cycle: {nx.find_cycle(g)}")
    return g


def forbidden_edges(node_list: Iterable[str] | None = None) -> set[tuple[str, str]]:
    """Directions structure learning may never add.

    - anything -> a ``*_prev`` node (the past is exogenous);
    - a ``*_next`` node -> anything (the future causes nothing now);
    - an outcome (collision, off_road, respawned, failure, reward) -> an action of the same
      step, of either car (actions are chosen before the step's outcome exists).
    """
    node_list = list(nodes() if node_list is None else node_list)
    prev = [n for n in node_list if n.endswith(PREV_SUFFIXES)]
    nxt = [n for n in node_list if n.endswith(NEXT_SUFFIXES)]
    outcomes = [n for n in node_list if n.endswith(OUTCOME_SUFFIXES)]
    actions = [n for n in node_list if n.endswith(ACTION_SUFFIXES)]
    forbidden = {(a, p) for p in prev for a in node_list if a != p}
    forbidden |= {(n, b) for n in nxt for b in node_list if b != n}
    forbidden |= {(o, a) for o in outcomes for a in actions}
    return forbidden


#: CPD priors of the tabular CPDs. "marginal" (the default everywhere: ``fit_risk_model``,
#: ``python -m crrl_mj.causal fit`` and the training pipeline): BDeu's pseudo-count mass
#: centred on the node's marginal, so an unseen parent configuration predicts the base
#: rate. "BDeu" (pgmpy's): an unseen configuration predicts a uniform distribution.
#: The outcome CPDs (collision, off-road) are logistic, see ``logistic_cpd``.
PRIORS = ("marginal", "BDeu")
DEFAULT_PRIOR = "marginal"


class _BudgetedHillClimb(HillClimbSearch):
    """HillClimbSearch that stops when a wall-clock deadline passes.

    pgmpy evaluates candidate operations lazily through ``_legal_operations_dag``; once the
    deadline has passed we stop yielding, so the current iteration applies the best
    operation seen so far (still a legal, improving move) and the next one finds none and
    ends the search. Granularity: one local score.
    """

    deadline: float = float("inf")
    timed_out: bool = False

    def _legal_operations_dag(self, *args, **kwargs):  # type: ignore[override]
        for item in super()._legal_operations_dag(*args, **kwargs):
            if time.monotonic() > self.deadline:
                self.timed_out = True
                return
            yield item


@dataclass
class RefineReport:
    """What structure learning did."""

    added: list[tuple[str, str]] = field(default_factory=list)
    removed: list[tuple[str, str]] = field(default_factory=list)
    seconds: float = 0.0
    timed_out: bool = False
    rows: int = 0


def refine_structure(
    data: pd.DataFrame,
    *,
    time_budget_s: float = 60.0,
    max_iter: int = 200,
    max_indegree: int | None = 12,
    exclude: Iterable[str] = (),
) -> tuple[nx.DiGraph, RefineReport]:
    """Expert DAG refined by BIC hill climbing with expert edges required.

    ``data`` holds the node columns (rows with a missing cell are dropped for the search;
    BIC needs complete cases). Nodes in ``exclude`` (deterministic ones such as
    ``*_failure``) are kept out of the search and get their expert edges back afterwards.
    """
    t0 = time.monotonic()
    exclude = set(exclude)
    expert = expert_dag()
    search_nodes = [n for n in nodes() if n not in exclude]
    complete = data[search_nodes].dropna()
    report = RefineReport(rows=len(complete))
    if len(complete) < 2:
        log.warning("structure learning skipped: no complete rows")
        return expert, report
    required = {e for e in expert.edges if e[0] not in exclude and e[1] not in exclude}
    knowledge = ExpertKnowledge(
        required_edges=required, forbidden_edges=forbidden_edges(search_nodes) - required
    )
    states = preprocess.node_states()
    # A score instance (same "bic-d" BIC) so the declared states count in the penalty.
    score = BIC(complete, state_names={n: states[n] for n in search_nodes})
    search = _BudgetedHillClimb(
        scoring_method=score,
        expert_knowledge=knowledge,
        return_type="dag",
        max_iter=max_iter,
        max_indegree=max_indegree,
        show_progress=False,
    )
    search.deadline = t0 + time_budget_s
    search.fit(complete)
    learned = nx.DiGraph(search.causal_graph_.edges())
    learned.add_nodes_from(search_nodes)
    result = nx.DiGraph()
    result.add_nodes_from(nodes())
    result.add_edges_from(learned.edges)
    result.add_edges_from(e for e in expert.edges if e[0] in exclude or e[1] in exclude)
    missing_required = set(expert.edges) - set(result.edges)
    if missing_required or not nx.is_directed_acyclic_graph(result):
        # Never expected (pgmpy keeps required edges); fall back rather than ship a bad graph.
        log.warning("structure learning broke the expert constraints; using the expert DAG")
        return expert, report
    report.added = sorted(set(result.edges) - set(expert.edges))
    report.removed = sorted(set(expert.edges) - set(result.edges))
    report.seconds = time.monotonic() - t0
    report.timed_out = search.timed_out
    return result, report


def failure_cpd(vehicle: str) -> TabularCPD:
    """Deterministic P(failure | collision, off_road) = collision OR off_road."""
    parents = [f"{vehicle}_collision", f"{vehicle}_off_road"]
    # Columns in pgmpy order: (collision, off_road) = (0,0), (0,1), (1,0), (1,1).
    p1 = np.array([0.0, 1.0, 1.0, 1.0])
    return TabularCPD(
        f"{vehicle}_failure",
        2,
        np.vstack([1.0 - p1, p1]),
        evidence=parents,
        evidence_card=[2, 2],
        state_names={f"{vehicle}_failure": [0, 1], parents[0]: [0, 1], parents[1]: [0, 1]},
    )


def _codes(column: pd.Series, states: list) -> np.ndarray:
    """Integer codes of ``column`` in the declared ``states``; -1 for missing/unknown."""
    lookup = {state: i for i, state in enumerate(states)}
    return column.map(lookup).fillna(-1).to_numpy(dtype=np.int64)


def bdeu_cpd(
    node: str,
    parents: Iterable[str],
    data: pd.DataFrame,
    states: dict[str, list],
    equivalent_sample_size: float,
    codes: dict[str, np.ndarray] | None = None,
    prior: str = DEFAULT_PRIOR,
) -> TabularCPD:
    """BDeu-smoothed CPD, the same numbers as pgmpy's ``DiscreteBayesianEstimator``.

    pgmpy's estimator builds a pandas MultiIndex over every parent configuration; the
    paper's graph has nodes with ~10^6 configurations, where that takes minutes. Here the
    counts come from one ``np.bincount`` over flat codes. Same conventions as pgmpy:
    parents sorted, pseudo-count ``ESS / (r * q)`` per cell, rows with a missing cell in
    the family skipped. ``tests/causal/test_graph.py`` checks equality with pgmpy.

    ``prior="marginal"`` (not pgmpy's) centres the same pseudo-count mass on the node's
    marginal instead of the uniform distribution; see ``PRIORS``.
    """
    parents = sorted(parents)
    codes = {} if codes is None else codes
    for name in (node, *parents):
        if name not in codes:
            codes[name] = _codes(data[name], states[name])
    cards = [len(states[p]) for p in parents]
    r = len(states[node])
    q = int(np.prod(cards, dtype=np.int64))
    x = codes[node]
    valid = x >= 0
    flat = np.zeros(len(x), dtype=np.int64)
    for p, card in zip(parents, cards, strict=True):  # C order: last parent fastest (pgmpy's)
        c = codes[p]
        valid &= c >= 0
        flat = flat * card + c
    counts = np.bincount(x[valid] * q + flat[valid], minlength=r * q).reshape(r, q)
    if prior == "BDeu":
        alpha = float(equivalent_sample_size) / (r * q)
        values = counts + alpha
    elif prior == "marginal":
        # BDeu's total pseudo-count, spread by the node's (Laplace-smoothed) marginal
        # instead of uniformly: an unseen parent configuration predicts the base rate.
        base = (np.bincount(x[x >= 0], minlength=r) + 1.0) / ((x >= 0).sum() + r)
        values = counts + float(equivalent_sample_size) * base[:, None] / q
    else:
        raise ValueError(f"prior must be one of {PRIORS}, got {prior!r}")
    values /= values.sum(axis=0, keepdims=True)
    return TabularCPD(
        node,
        r,
        values,
        evidence=parents or None,
        evidence_card=cards or None,
        state_names={n: list(states[n]) for n in (node, *parents)},
    )


#: Interactions of the logistic outcome CPDs, by generic name (``{v}_`` dropped): pairs and
#: a few triples. Main effects of every parent are always in. Beyond the paper's spatial pairs
#: they say how the physics combines the evidence: the contact now with the direction, the
#: path's gap and the action (pushing on vs backing off a contact); the gap with the speed and
#: the throttle (a standing car 0.3 m from an obstacle at low throttle, not one rolling at it);
#: the path's gap with its closing speed and class (a steady prop vs a car driving off); the
#: direction with the other car's motion and distance (pulling out in front of it); the other
#: car's distance with the path's class and gap (the vehicle in the path is the other ego).
LOGISTIC_INTERACTIONS: dict[str, tuple[tuple[str, ...], ...]] = {
    "collision": (
        ("path_dist_cat", "throttle_cat"), ("path_dist_cat", "path_closing_cat"),
        ("path_dist_cat", "path_class"), ("path_dist_cat", "speed_cat"),
        ("path_dist_cat", "direction"), ("path_dist_cat", "steer_cat"),
        ("path_closing_cat", "speed_cat"), ("distance_cat", "ttc_cat"),
        ("distance_cat", "other_motion"), ("direction", "speed_cat"),
        ("contact_now", "direction"), ("contact_now", "path_dist_cat"), ("contact_now", "steer_cat"),
        ("contact_now", "throttle_cat"), ("contact_now", "speed_cat"),
        ("direction", "other_motion"), ("direction", "distance_cat"), ("direction", "ttc_cat"),
        ("other_motion", "ttc_cat"), ("distance_cat", "path_class"), ("distance_cat", "path_dist_cat"),
        ("speed_cat", "path_dist_cat", "throttle_cat"), ("contact_now", "direction", "path_dist_cat"),
        ("path_dist_cat", "path_closing_cat", "path_class"), ("direction", "other_motion", "distance_cat"),
        # the action with the closing speed and class of the obstacle in its path and with
        # the car's own speed (what forced rollouts from restored states measure)
        ("path_closing_cat", "direction"), ("path_closing_cat", "throttle_cat"),
        ("path_class", "direction"), ("path_class", "throttle_cat"), ("path_class", "steer_cat"),
        ("throttle_cat", "speed_cat"), ("steer_cat", "speed_cat"), ("steer_cat", "direction"),
    ),
    "off_road": (("speed_cat", "steer_cat"), ("direction", "speed_cat")),
}  # fmt: skip
#: L2 penalty of the logistic CPDs (on every weight but the intercept), in units of rows.
LOGISTIC_L2 = 1.0


def _generic(name: str) -> str:
    return name[3:] if name[:3] in ("v1_", "v2_") else name


def _logistic_design(groups, codes_by_group, cards_by_group, n):
    """Sparse one-hot design: one column block per group (a parent or a pair of parents)."""
    from scipy import sparse

    cols, offsets, total = [], [], 0
    for g in groups:
        offsets.append(total)
        cols.append(codes_by_group[g] + total)
        total += cards_by_group[g]
    data = np.ones(n * len(groups))
    indices = np.stack(cols, 1).ravel() if cols else np.zeros(0, dtype=np.int64)
    indptr = np.arange(0, n * len(groups) + 1, len(groups))
    return sparse.csr_matrix((data, indices, indptr), shape=(n, total)), offsets, total


def fit_logistic(x, y, l2: float = LOGISTIC_L2, sample_weight=None) -> tuple[float, np.ndarray]:
    """L2-regularised logistic regression by L-BFGS: returns (intercept, weights).
    ``sample_weight``: per-row weights (default 1), the penalty is in units of weight."""
    from scipy.optimize import minimize

    y = np.asarray(y, dtype=float)
    n, d = x.shape
    sw = np.ones(n) if sample_weight is None else np.asarray(sample_weight, dtype=float)
    base = np.clip(np.average(y, weights=sw) if n and sw.sum() > 0 else 0.5, 1e-4, 1 - 1e-4)
    theta0 = np.zeros(d + 1)
    theta0[0] = np.log(base / (1 - base))

    def loss(theta):
        z = theta[0] + x @ theta[1:]
        # log(1 + e^z) - y z, stable
        ll = sw * (np.logaddexp(0.0, z) - y * z)
        p = 0.5 * (1.0 + np.tanh(0.5 * z))
        r = sw * (p - y)
        grad = np.concatenate([[r.sum()], x.T @ r + l2 * theta[1:]])
        return ll.sum() + 0.5 * l2 * float(theta[1:] @ theta[1:]), grad

    res = minimize(loss, theta0, jac=True, method="L-BFGS-B", options={"maxiter": 2000})
    return float(res.x[0]), res.x[1:]


def logistic_cpd(
    node: str,
    parents: Iterable[str],
    data: pd.DataFrame,
    states: dict[str, list],
    *,
    pooled: Iterable[str] = (),
    l2: float = LOGISTIC_L2,
    codes: dict[str, np.ndarray] | None = None,
    interactions: Iterable[tuple[str, ...]] | None = None,
    extra: pd.DataFrame | None = None,
) -> tuple[TabularCPD, dict]:
    """Binary outcome CPD from a logistic model, compiled to a full table.

    logit P(node=1 | parents) = b + sum of one weight per parent state (main effects) + one
    weight per joint state of each pair in ``LOGISTIC_INTERACTIONS`` (L2-shrunk towards 0, so
    a parent configuration never seen in the logs is predicted from the main effects and
    the interactions it shares with seen ones, not from a prior). ``pooled`` names the
    other vehicles whose rows (same generic columns) are fitted together with this one's
    (both cars share one collision model). ``extra``: more rows in generic column names
    (no ``v1_``/``v2_`` prefix) with a ``weight`` column, fitted with the logs' rows (weight
    1 each): the interventional rows of ``preprocess.intervention_rows``. Returns the CPD
    (parents sorted, pgmpy column order) and a fit summary.
    """
    parents = sorted(parents)
    generic = [_generic(p) for p in parents]
    gnode = _generic(node)
    vehicle = node[:2]
    groups: list[tuple[str, ...]] = [(g,) for g in generic]
    for term in LOGISTIC_INTERACTIONS.get(gnode, ()) if interactions is None else interactions:
        if all(m in generic for m in term):
            groups.append(tuple(term))
    card = {g: len(states[p]) for g, p in zip(generic, parents, strict=True)}
    cards_by_group = {g: int(np.prod([card[m] for m in g])) for g in groups}

    def actual(g: str, v: str) -> str:
        return g if g in data.columns and f"{v}_{g}" not in data.columns else f"{v}_{g}"

    codes = {} if codes is None else codes
    xs, ys, ws = [], [], []
    for v in dict.fromkeys([vehicle, *pooled]):
        cols = {g: actual(g, v) for g in generic}
        target = f"{v}_{gnode}"
        for name in (target, *cols.values()):
            if name not in codes:
                key = name if name in states else (f"{vehicle}_{_generic(name)}")
                codes[name] = _codes(data[name], states[key])
        valid = codes[target] >= 0
        for c in cols.values():
            valid &= codes[c] >= 0
        per_group = {}
        for g in groups:
            flat = np.zeros(int(valid.sum()), dtype=np.int64)
            for m in g:
                flat = flat * card[m] + codes[cols[m]][valid]
            per_group[g] = flat
        xs.append(per_group)
        ys.append(codes[target][valid])
        ws.append(np.ones(int(valid.sum())))
    n_logged = sum(len(y) for y in ys)
    if extra is not None and len(extra):
        lacking = [c for c in (gnode, *generic, "weight") if c not in extra.columns]
        if lacking:
            raise ValueError(f"extra rows for {node} lack columns {lacking}")
        ecodes = {g: _codes(extra[g], states[p]) for g, p in zip(generic, parents, strict=True)}
        target_codes = _codes(extra[gnode], states[node])
        valid = target_codes >= 0
        for c in ecodes.values():
            valid &= c >= 0
        per_group = {}
        for g in groups:
            flat = np.zeros(int(valid.sum()), dtype=np.int64)
            for m in g:
                flat = flat * card[m] + ecodes[m][valid]
            per_group[g] = flat
        xs.append(per_group)
        ys.append(target_codes[valid])
        ws.append(pd.to_numeric(extra["weight"], errors="coerce").to_numpy(float)[valid])
    n = sum(len(y) for y in ys)
    merged = {g: np.concatenate([x[g] for x in xs]) for g in groups}
    y = np.concatenate(ys) if ys else np.zeros(0)
    sw = np.concatenate(ws) if ws else np.zeros(0)
    x, offsets, _ = _logistic_design(groups, merged, cards_by_group, n)
    intercept, w = fit_logistic(x, y, l2, sample_weight=sw)
    # compile: logits over the full parent grid (sorted parents, C order)
    shape = [card[g] for g in generic]
    logit = np.full(shape, intercept)
    for g, off in zip(groups, offsets, strict=True):
        block = w[off: off + cards_by_group[g]].reshape([card[m] for m in g])
        axes = [generic.index(m) for m in g]
        order = sorted(range(len(axes)), key=axes.__getitem__)
        block = np.transpose(block, order)
        axes = [axes[i] for i in order]
        view = [1] * len(shape)
        for a in axes:
            view[a] = shape[a]
        logit = logit + block.reshape(view)
    p1 = (0.5 * (1.0 + np.tanh(0.5 * logit))).ravel()
    p1 = np.clip(p1, 1e-9, 1 - 1e-9)
    cpd = TabularCPD(
        node, 2, np.vstack([1.0 - p1, p1]),
        evidence=parents or None,
        evidence_card=[card[g] for g in generic] or None,
        state_names={n_: list(states[n_]) for n_ in (node, *parents)},
    )  # fmt: skip
    info = {"rows": int(n), "positives": int(y.sum()), "weights": int(len(w)),
            "groups": ["*".join(g) for g in groups], "l2": l2,
            "interventional_rows": int(n - n_logged), "interventional_weight": float(sw[n_logged:].sum())}  # fmt: skip
    return cpd, info


#: Outcome-CPD models: "logistic" (the default) main effects + ``LOGISTIC_INTERACTIONS``,
#: "gbm" gradient-boosted trees on the parents' codes (learns the joint effects itself; ~5x
#: slower to fit, since every one of the table's columns is predicted by the trees). Both are
#: compiled to the full table.
OUTCOME_MODELS = ("logistic", "gbm")
DEFAULT_OUTCOME_MODEL = "logistic"
#: Boosted-tree settings of the "gbm" outcome CPDs (scikit-learn's HistGradientBoosting,
#: log loss, every parent a categorical feature). Shallow trees (<= 15 leaves) and a minimum
#: of 50 rows a leaf keep the joint effects to what the logs support; L2 on the leaf values.
GBM_PARAMS = {"max_iter": 150, "learning_rate": 0.1, "max_leaf_nodes": 15, "min_samples_leaf": 50,
              "l2_regularization": 1.0, "early_stopping": False}


def gbm_cpd(
    node: str,
    parents: Iterable[str],
    data: pd.DataFrame,
    states: dict[str, list],
    *,
    pooled: Iterable[str] = (),
    codes: dict[str, np.ndarray] | None = None,
    seed: int = 0,
) -> tuple[TabularCPD, dict]:
    """Binary outcome CPD from gradient-boosted trees, compiled to a full table.

    The trees split on the parents' states (categorical), so the joint effects the physics
    has (how far the obstacle in the path is x which way the car moves x whether it already
    touches something) are learnt from the rows instead of being listed by hand; a parent
    configuration never seen in the logs gets the trees' answer for the states it shares with
    seen ones. Rows as in ``logistic_cpd`` (both cars pooled). The table is exact for the
    network it becomes: every column is the fitted model's P(node=1 | parents).
    """
    from sklearn.ensemble import HistGradientBoostingClassifier

    parents = sorted(parents)
    generic = [_generic(p) for p in parents]
    gnode = _generic(node)
    vehicle = node[:2]
    card = [len(states[p]) for p in parents]

    def actual(g: str, v: str) -> str:
        return g if g in data.columns and f"{v}_{g}" not in data.columns else f"{v}_{g}"

    codes = {} if codes is None else codes
    xs, ys = [], []
    for v in dict.fromkeys([vehicle, *pooled]):
        cols = [actual(g, v) for g in generic]
        target = f"{v}_{gnode}"
        for name in (target, *cols):
            if name not in codes:
                key = name if name in states else (f"{vehicle}_{_generic(name)}")
                codes[name] = _codes(data[name], states[key])
        valid = codes[target] >= 0
        for c in cols:
            valid &= codes[c] >= 0
        xs.append(np.stack([codes[c][valid] for c in cols], 1) if cols else np.zeros((int(valid.sum()), 0)))
        ys.append(codes[target][valid])
    x = np.concatenate(xs).astype(np.float64)
    y = np.concatenate(ys)
    grid = np.indices(card, dtype=np.int16).reshape(len(card), -1).T if card else np.zeros((1, 0))
    if len(np.unique(y)) < 2 or not card:
        p1 = np.full(len(grid), np.clip(y.mean() if len(y) else 0.5, 1e-9, 1 - 1e-9))
        info = {"rows": int(len(y)), "positives": int(y.sum()), "model": "constant"}
    else:
        clf = HistGradientBoostingClassifier(categorical_features=np.ones(len(card), dtype=bool),
                                             random_state=seed, **GBM_PARAMS)
        # every declared state is a category the trees may meet, seen in the rows or not
        clf.fit(x, y)
        p1 = np.empty(len(grid))
        for lo in range(0, len(grid), 500_000):
            chunk = grid[lo:lo + 500_000].astype(np.float64)
            p1[lo:lo + len(chunk)] = clf.predict_proba(chunk)[:, list(clf.classes_).index(1)]
        info = {"rows": int(len(y)), "positives": int(y.sum()), "model": "gbm", "trees": int(clf.n_iter_),
                **{k: v for k, v in GBM_PARAMS.items()}}
    p1 = np.clip(p1, 1e-9, 1 - 1e-9)
    cpd = TabularCPD(
        node, 2, np.vstack([1.0 - p1, p1]),
        evidence=parents or None, evidence_card=card or None,
        state_names={n_: list(states[n_]) for n_ in (node, *parents)},
    )  # fmt: skip
    return cpd, info


def path_cpd(vehicle: str, kind: str, states: dict[str, list]) -> TabularCPD:
    """Deterministic P(path_X | direction, front_X, rear_X): front_X when forward, else rear_X."""
    node = f"{vehicle}_path_{kind}"
    parents = sorted([f"{vehicle}_direction", f"{vehicle}_front_{kind}", f"{vehicle}_rear_{kind}"])
    labels = states[node]
    r = len(labels)
    dirs = states[f"{vehicle}_direction"]
    values = np.zeros((r, len(dirs), r, r))
    for d, name in enumerate(dirs):
        for f in range(r):
            for b in range(r):
                values[f if name == "forward" else b, d, f, b] = 1.0
    return TabularCPD(
        node, r, values.reshape(r, -1), evidence=parents, evidence_card=[len(dirs), r, r],
        state_names={n: list(states[n]) for n in (node, *parents)},
    )  # fmt: skip


def fit_cpds(
    dag: nx.DiGraph, data: pd.DataFrame, *, equivalent_sample_size: float = 10.0,
    prior: str = DEFAULT_PRIOR, logistic: bool = True, fit_info: dict | None = None,
    outcome_model: str | None = None, interventions: pd.DataFrame | None = None,
) -> DiscreteBayesianNetwork:
    """CPDs over the declared states: ``*_failure`` exact OR gates, ``*_path_*`` exact
    selections, collision and off-road logistic (``logistic_cpd``; both cars pooled when their
    parent sets match; ``logistic=False`` gives smoothed tables instead), every other node a
    smoothed table (``prior``, see ``PRIORS``).

    Declared states mean a bin never seen in the logs still has a (small) probability, so
    no evidence the arbiter can send is impossible under the fitted network.

    ``interventions``: weighted rows of forced actions (``preprocess.intervention_rows``,
    generic columns): they enter the collision CPD's logistic fit only. Every other CPD
    describes how the logged drivers behave, which forced rollouts do not show.
    """
    outcome_model = outcome_model or DEFAULT_OUTCOME_MODEL
    if interventions is not None and len(interventions) and (not logistic or outcome_model != "logistic"):
        raise ValueError("interventional rows are fitted by the logistic outcome CPD: use outcome_model='logistic'")
    states = preprocess.node_states()
    network = DiscreteBayesianNetwork()
    network.add_nodes_from(dag.nodes)
    network.add_edges_from(dag.edges)
    codes: dict[str, np.ndarray] = {}
    cpds = []
    logistic_cache: dict[tuple[str, tuple[str, ...]], TabularCPD] = {}
    for node in dag.nodes:
        parents = list(dag.predecessors(node))
        v = node[:2]
        suffix = _generic(node)
        if node.endswith("_failure") and set(parents) == {f"{v}_collision", f"{v}_off_road"}:
            cpds.append(failure_cpd(v))
        elif suffix.startswith("path_") and suffix[5:] in PATH_KINDS and set(parents) == {
            f"{v}_direction", f"{v}_front_{suffix[5:]}", f"{v}_rear_{suffix[5:]}"
        }:
            cpds.append(path_cpd(v, suffix[5:], states))
        elif logistic and suffix in ("collision", "off_road") and v in VEHICLES:
            others = [o for o in VEHICLES if o != v]
            generic = tuple(sorted(_generic(p) for p in parents))
            pooled = [o for o in others if f"{o}_{suffix}" in dag
                      and tuple(sorted(_generic(p) for p in dag.predecessors(f"{o}_{suffix}"))) == generic]
            key = (suffix, generic)
            if key in logistic_cache and pooled:
                # same model for both cars: relabel the fitted table
                src = logistic_cache[key]
                rename = {p: p.replace(src.variable[:3], f"{v}_", 1) if p[:3] in ("v1_", "v2_") else p
                          for p in src.scope()}
                cpds.append(TabularCPD(
                    node, 2, src.get_values(),
                    evidence=[rename[p] for p in src.scope()[1:]] or None,
                    evidence_card=list(src.cardinality[1:]) or None,
                    state_names={rename[k]: list(val) for k, val in src.state_names.items()},
                ))  # fmt: skip
                continue
            if outcome_model == "gbm":
                cpd, info = gbm_cpd(node, parents, data, states, pooled=pooled, codes=codes)
            elif outcome_model == "logistic":
                cpd, info = logistic_cpd(node, parents, data, states, pooled=pooled, codes=codes,
                                         extra=interventions if suffix == "collision" else None)
            else:
                raise ValueError(f"outcome_model must be one of {OUTCOME_MODELS}, got {outcome_model!r}")
            logistic_cache[key] = cpd
            if fit_info is not None:
                fit_info[suffix] = info
            cpds.append(cpd)
        else:
            cpds.append(bdeu_cpd(node, parents, data, states, equivalent_sample_size, codes, prior))
    network.add_cpds(*cpds)
    network.check_model()
    return network


def pgmpy_fit_cpds(
    dag: nx.DiGraph, data: pd.DataFrame, *, equivalent_sample_size: float = 10.0
) -> DiscreteBayesianNetwork:
    """Reference fit with pgmpy's own ``DiscreteBayesianEstimator`` (small graphs only)."""
    states = preprocess.node_states()
    network = DiscreteBayesianNetwork()
    network.add_nodes_from(dag.nodes)
    network.add_edges_from(dag.edges)
    estimator = DiscreteBayesianEstimator(
        state_names={n: states[n] for n in dag.nodes},
        prior_type="BDeu",
        equivalent_sample_size=equivalent_sample_size,
    )
    network.fit(data[list(dag.nodes)].astype(object), estimator=estimator)
    return network


def all_families_present(edges: Iterable[tuple[str, str]]) -> dict[str, bool]:
    """Per family: are all of its edges in ``edges``? (for tests and ``inspect``)."""
    edge_set = set(edges)
    return {fam: set(family_edges(fam)) <= edge_set for fam in EDGE_FAMILIES}
