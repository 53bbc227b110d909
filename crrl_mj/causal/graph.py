"""The causal graph: expert DAG, constrained refinement, CPD fitting (SPEC 5, "Edges").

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

ACTION_SUFFIXES = ("throttle_cat", "steer_cat")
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
    "cross_vehicle": [
        ("{o}_speed_cat", "{v}_collision"),
        ("{o}_steer_cat", "{v}_collision"),
        ("{o}_accel_cat", "{v}_collision"),
        ("{o}_collision", "{v}_throttle_next"),
        ("{o}_collision", "{v}_steer_next"),
        ("{o}_recovering", "{v}_reward_cat"),
    ],
    # 4b. Spatial: shared nodes -> both cars' collision and reward; speed -> relative
    # velocity -> TTC. distance -> TTC and relative velocity -> approaching are ours (TTC is
    # distance / closing speed, approaching is closing speed > 0.5 m/s by construction).
    "spatial": [
        *[(s, "{v}_collision") for s in SPATIAL_CAUSES],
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
    ],
    # (ours) failure = collision OR off_road, a deterministic definition (SPEC 5).
    "failure_definition": [
        ("{v}_collision", "{v}_failure"),
        ("{v}_off_road", "{v}_failure"),
    ],
}
PAPER_FAMILIES = ("intra_vehicle", "reward_feedback", "recovery_failure", "cross_vehicle", "spatial")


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


#: CPD priors. "BDeu" (default, pgmpy's): an unseen parent configuration predicts a
#: uniform distribution, so with the paper's ~10^6 collision-parent configurations most of
#: P(collision) sits near 0.5. "marginal": same pseudo-count mass centred on the node's
#: marginal, so unseen configurations predict the base rate (better calibrated absolute
#: risks; same ranking direction).
PRIORS = ("BDeu", "marginal")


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
    prior: str = "BDeu",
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


def fit_cpds(
    dag: nx.DiGraph, data: pd.DataFrame, *, equivalent_sample_size: float = 10.0, prior: str = "BDeu"
) -> DiscreteBayesianNetwork:
    """Smoothed CPDs over the declared states; ``*_failure`` CPDs are exact OR gates.

    Declared states mean a bin never seen in the logs still has a (small) probability, so
    no evidence the arbiter can send is impossible under the fitted network.
    """
    states = preprocess.node_states()
    network = DiscreteBayesianNetwork()
    network.add_nodes_from(dag.nodes)
    network.add_edges_from(dag.edges)
    codes: dict[str, np.ndarray] = {}
    cpds = []
    for node in dag.nodes:
        parents = list(dag.predecessors(node))
        v = node[:2]
        if node.endswith("_failure") and set(parents) == {f"{v}_collision", f"{v}_off_road"}:
            cpds.append(failure_cpd(v))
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
