"""The linear probe: AUC, whole-episode folds, labels from the collected distances."""

from __future__ import annotations

import numpy as np
import pytest

from crrl_mj.perception.probe import episode_folds, probe_auc, probe_labels, roc_auc


def test_roc_auc_matches_pairwise_counting_with_ties():
    rng = np.random.default_rng(0)
    labels = rng.random(60) < 0.4
    scores = rng.integers(0, 6, 60).astype(float)  # many ties
    pos, neg = scores[labels], scores[~labels]
    pairs = (pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean()
    assert roc_auc(labels, scores) == pytest.approx(pairs)
    assert roc_auc([0, 0, 1, 1], [0.1, 0.2, 0.3, 0.4]) == 1.0
    assert roc_auc([1, 1, 0, 0], [0.1, 0.2, 0.3, 0.4]) == 0.0
    with pytest.raises(ValueError, match="both"):
        roc_auc([1, 1], [0.1, 0.2])


def test_folds_hold_out_whole_episodes_and_cover_every_frame():
    groups = np.repeat(np.arange(12), 7)
    folds = episode_folds(groups, k=4, seed=3)
    assert len(folds) == 4
    assert sorted(np.concatenate(folds).tolist()) == list(range(len(groups)))
    for held in folds:
        inside = set(groups[held])
        assert not inside & set(np.delete(groups, held))
    with pytest.raises(ValueError, match="k=20"):
        episode_folds(groups, k=20)


def test_probe_finds_a_linear_signal_and_not_noise():
    rng = np.random.default_rng(1)
    n, d = 600, 95
    groups = np.arange(n) // 20
    labels = rng.random(n) < 0.5
    latents = rng.normal(size=(n, d))
    signal = latents.copy()
    signal[:, 7] += 2.5 * labels  # one latent direction carries the label (ideal AUC 0.96)
    assert np.mean(probe_auc(signal, labels, groups, k=5)) > 0.85
    assert abs(np.mean(probe_auc(latents, labels, groups, k=5)) - 0.5) < 0.1


def test_labels_are_an_obstacle_within_15_m_in_view():
    data = {
        "ahead_vehicle_m": np.array([3.0, np.inf, 20.0, np.inf], np.float32),
        "ahead_pedestrian_m": np.array([np.inf, 14.9, 16.0, np.inf], np.float32),
    }
    assert probe_labels(data).tolist() == [True, True, False, False]
    with pytest.raises(KeyError, match="ahead_pedestrian_m"):
        probe_labels({"ahead_vehicle_m": data["ahead_vehicle_m"]})
