"""Linear probe: what can a policy read from the 95-d latent? (issue 13)

The question the probe asks of an encoder: from the latent alone, is there "a vehicle or
pedestrian within ``PROBE_RANGE_M`` ahead in the camera's view"? Labels come from the
simulator (``crrl_mj.perception.collect`` records, per frame, the distance to the nearest
vehicle and pedestrian inside the camera's horizontal field of view: ``ahead_vehicle_m``,
``ahead_pedestrian_m``), not from the pixels.

The probe is an L2-regularised logistic regression on standardised latents (plain numpy,
Newton steps), scored by cross-validated ROC AUC with folds of whole episodes (consecutive
frames of one episode are near-duplicates; a per-frame split would measure memorisation).
"""

from __future__ import annotations

import numpy as np

#: Distance (m) under which an obstacle in view counts as "ahead" for the probe's label.
PROBE_RANGE_M = 15.0


def probe_labels(data: dict[str, np.ndarray], range_m: float = PROBE_RANGE_M) -> np.ndarray:
    """(N,) bool: a vehicle or pedestrian within ``range_m`` ahead in the frame's view."""
    for key in ("ahead_vehicle_m", "ahead_pedestrian_m"):
        if key not in data:
            raise KeyError(
                f"frames file has no {key!r}: collect it with `python -m "
                "crrl_mj.perception.collect` (issue 13 added the field)"
            )
    return np.minimum(data["ahead_vehicle_m"], data["ahead_pedestrian_m"]) < range_m


def roc_auc(labels: np.ndarray, scores: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with average ranks for ties)."""
    labels = np.asarray(labels, bool)
    scores = np.asarray(scores, np.float64)
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError("AUC needs both positive and negative labels")
    order = np.argsort(scores, kind="mergesort")
    ranks = np.empty(len(scores))
    sorted_scores = scores[order]
    i = 0
    while i < len(scores):  # average ranks over runs of equal scores
        j = i
        while j + 1 < len(scores) and sorted_scores[j + 1] == sorted_scores[i]:
            j += 1
        ranks[order[i : j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def fit_logistic(
    x: np.ndarray, y: np.ndarray, l2: float = 1e-2, iterations: int = 50
) -> tuple[np.ndarray, float]:
    """Weights and bias of an L2-regularised logistic regression (Newton's method).

    ``l2`` penalises the weights (not the bias) per training sample: the objective is the
    mean log-loss + ``l2 / 2 * |w|^2``.
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    n, d = x.shape
    xb = np.column_stack([x, np.ones(n)])
    w = np.zeros(d + 1)
    reg = np.full(d + 1, l2)
    reg[-1] = 0.0
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(xb @ w, -30, 30)))
        grad = xb.T @ (p - y) / n + reg * w
        hess = (xb * (p * (1 - p))[:, None]).T @ xb / n + np.diag(reg + 1e-9)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    return w[:-1], float(w[-1])


def episode_folds(groups: np.ndarray, k: int, seed: int = 0) -> list[np.ndarray]:
    """``k`` index arrays of held-out frames, each a seeded random set of whole groups."""
    unique = np.random.default_rng(seed).permutation(np.unique(groups))
    if len(unique) < k:
        raise ValueError(f"need at least k={k} episodes for {k}-fold CV, got {len(unique)}")
    return [np.flatnonzero(np.isin(groups, part)) for part in np.array_split(unique, k)]


def probe_auc(
    latents: np.ndarray,
    labels: np.ndarray,
    groups: np.ndarray,
    *,
    k: int = 5,
    l2: float = 1e-2,
    seed: int = 0,
) -> list[float]:
    """Held-out AUC of the linear probe per fold (``k`` folds of whole ``groups``).

    Features are standardised with the training fold's mean and standard deviation.
    A fold whose held-out frames are all of one label is skipped (no AUC exists).
    """
    latents = np.asarray(latents, np.float64)
    labels = np.asarray(labels, bool)
    aucs = []
    for held in episode_folds(np.asarray(groups), k, seed):
        train = np.ones(len(labels), bool)
        train[held] = False
        if labels[held].all() or not labels[held].any():
            continue
        mean = latents[train].mean(axis=0)
        std = latents[train].std(axis=0) + 1e-6
        w, b = fit_logistic((latents[train] - mean) / std, labels[train], l2=l2)
        aucs.append(roc_auc(labels[held], ((latents[held] - mean) / std) @ w + b))
    if not aucs:
        raise ValueError("no fold had both labels in its held-out frames")
    return aucs
