"""The collect stage's interventional collection: forced rollouts from restored states that the
fit stage adds to the collision CPD."""

from __future__ import annotations

import pandas as pd

from crrl_mj.causal.preprocess import INTERVENTION_COLUMNS
from crrl_mj.train.config import TaskConfig, TrainConfig
from crrl_mj.train.pipeline import Pipeline


def test_collect_writes_forced_rollouts_once_and_zero_turns_it_off(tmp_path):
    cfg = TrainConfig(task=TaskConfig(name="straight"), collect_interventions=1)
    logs = tmp_path / "logs"
    logs.mkdir()
    Pipeline(cfg, tmp_path, progress=False)._collect_interventions(logs)
    table = pd.read_csv(logs / "interventions.csv")
    assert set(INTERVENTION_COLUMNS) <= set(table.columns)
    assert len(table) == 8 and (table["rollouts"] == 5).all() and set(table["mode"]) == {"collect"}
    assert not (logs / "interventions.partial.csv").exists()
    before = (logs / "interventions.csv").stat().st_mtime_ns
    Pipeline(cfg, tmp_path, progress=False)._collect_interventions(logs)  # resume: kept
    assert (logs / "interventions.csv").stat().st_mtime_ns == before
    off = tmp_path / "off"
    off.mkdir()
    Pipeline(TrainConfig(collect_interventions=0), tmp_path, progress=False)._collect_interventions(off)
    assert not (off / "interventions.csv").exists()
