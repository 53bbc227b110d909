"""Shared fixtures: one small synthetic log set and one fitted model per test session."""

from __future__ import annotations

import warnings

import pytest

from crrl_mj.causal import model, preprocess, synthetic

warnings.filterwarnings("ignore", category=FutureWarning, module="pgmpy")


@pytest.fixture(scope="session")
def telemetry():
    return synthetic.synthetic_telemetry(n_episodes=30, steps=200, seed=1)


@pytest.fixture(scope="session")
def table(telemetry):
    return preprocess.table_from_telemetry(telemetry)


@pytest.fixture(scope="session")
def fitted(table) -> model.RiskModel:
    # Expert DAG only: structure learning has its own (bounded) tests.
    return model.fit_risk_model(table, refine=False)
