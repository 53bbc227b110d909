"""Causal training reward on crafted steps (SPEC 6, paper "Multi-Modal Reward Architecture")."""

from __future__ import annotations

import math

import pytest

from crrl_mj.train.reward import CausalRewardConfig, causal_reward, velocity_reward

PAPER = CausalRewardConfig(recovery_at_most_cruise=False)
"""The paper's literal sum of terms (what the evaluation reports)."""


@pytest.mark.parametrize(
    ("speed", "expected"),
    [
        (25.0, 1.5),
        (15.01, 1.5),
        (15.0, 1.0),
        (10.5, 1.0),
        (10.0, 0.5),
        (5.5, 0.5),
        (5.0, 0.2),
        (2.5, 0.2),
        (2.0, 0.0),
        (1.0, 0.0),
        (0.5, 0.0),
        (0.49, -0.3),
        (0.0, -0.3),
    ],
)
def test_speed_tiers(speed: float, expected: float) -> None:
    assert velocity_reward(speed) == expected
    assert causal_reward(speed, collision=False, recovering=False).total == expected


def test_collision_penalty() -> None:
    result = causal_reward(12.0, collision=True, recovering=False)
    assert result.terms["collision"] == -20.0 and result.total == pytest.approx(1.0 - 20.0)


def test_recovery_progress_bonus_only_while_recovering_above_3kmh() -> None:
    assert causal_reward(4.0, False, recovering=True, config=PAPER).terms["recovery"] == 1.0
    assert causal_reward(3.0, False, recovering=True, config=PAPER).terms["recovery"] == 0.0
    assert causal_reward(4.0, False, recovering=False, config=PAPER).terms["recovery"] == 0.0
    # by default the bonus is cut so the step cannot beat cruising: 1.5 - 0.2 - 0.5
    assert causal_reward(4.0, False, recovering=True).terms["recovery"] == pytest.approx(0.8)


def test_causal_shaping_while_recovering_above_1kmh() -> None:
    result = causal_reward(1.5, False, recovering=True, failure_risk=0.2)
    assert result.terms["causal"] == pytest.approx(0.4)
    assert result.total == pytest.approx(0.0 + 0.4)
    assert causal_reward(1.0, False, True, failure_risk=0.2).terms["causal"] == 0.0


def test_no_shaping_outside_recovery() -> None:
    result = causal_reward(8.0, False, recovering=False, failure_risk=0.0)
    assert result.terms["causal"] == 0.0 and result.terms["recovery"] == 0.0
    assert result.total == 0.5


def test_full_recovery_step_sums_all_terms() -> None:
    result = causal_reward(12.0, collision=True, recovering=True, failure_risk=0.6, config=PAPER)
    assert result.terms == pytest.approx(
        {"velocity": 1.0, "collision": -20.0, "recovery": 1.0, "causal": 0.2}
    )
    assert result.total == pytest.approx(sum(result.terms.values()))


@pytest.mark.parametrize("risk", [None, math.nan, math.inf])
def test_failed_risk_query_gives_no_shaping_and_no_nan(risk: float | None) -> None:
    result = causal_reward(6.0, False, recovering=True, failure_risk=risk)
    assert result.terms["causal"] == 0.0 and math.isfinite(result.total)


def test_never_nan_even_for_nan_speed_and_clamps_probabilities() -> None:
    assert math.isfinite(causal_reward(math.nan, True, True, 0.5).total)
    assert causal_reward(6.0, False, True, failure_risk=1.3).terms["causal"] == 0.0
    assert causal_reward(6.0, False, True, failure_risk=-0.1).terms["causal"] == 0.5


def test_config_overrides_and_validation() -> None:
    config = CausalRewardConfig(collision_penalty=-5.0, causal_coefficient=1.0,
                                recovery_at_most_cruise=False)
    assert causal_reward(6.0, True, True, 0.5, config).terms == pytest.approx(
        {"velocity": 0.5, "collision": -5.0, "recovery": 1.0, "causal": 0.5}
    )
    with pytest.raises(ValueError):
        CausalRewardConfig(speed_tiers=((2.0, 0.2), (15.0, 1.5)))
    for bad in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="causal_coefficient"):
            CausalRewardConfig(causal_coefficient=bad)


SPEEDS = [0.0, 0.4, 1.5, 2.5, 3.5, 4.9, 5.5, 9.0, 12.0, 16.0, 30.0]
RISKS = [None, 0.0, 0.3, 0.7, 1.0]


def test_recovery_never_pays_more_than_cruising_by_default() -> None:
    cruise = causal_reward(20.0, False, recovering=False).total
    best = max(causal_reward(v, False, True, risk).total for v in SPEEDS for risk in RISKS)
    assert best == pytest.approx(cruise)
    assert best <= cruise + 1e-12
    # the paper's literal sum pays a recovery step more than cruising (the exploit)
    literal = max(causal_reward(v, False, True, risk, PAPER).total for v in SPEEDS for risk in RISKS)
    assert literal > cruise + 0.4


@pytest.mark.parametrize("speed", [1.5, 4.0, 6.0, 12.0, 14.9])
def test_capped_reward_still_ranks_actions_by_risk_below_15_kmh(speed: float) -> None:
    safe = causal_reward(speed, False, True, failure_risk=0.1).total
    risky = causal_reward(speed, False, True, failure_risk=0.9).total
    assert safe - risky == pytest.approx(0.8 * 0.5)
    # above the top tier's threshold the step pays cruising whatever the risk
    assert causal_reward(20.0, False, True, 0.1).total == causal_reward(20.0, False, True, 0.9).total == 1.5


@pytest.mark.parametrize("speed", SPEEDS)
@pytest.mark.parametrize("risk", RISKS)
def test_c0_differs_from_c_by_the_causal_term_alone(speed: float, risk: float | None) -> None:
    with_causal = causal_reward(speed, True, True, risk)
    without = causal_reward(speed, True, True, risk, CausalRewardConfig(causal_coefficient=0.0))
    assert {k: v for k, v in with_causal.terms.items() if k != "causal"} == \
        {k: v for k, v in without.terms.items() if k != "causal"}
    assert without.terms["causal"] == 0.0


def test_a_large_causal_coefficient_is_cut_under_the_top_tier_too() -> None:
    strong = CausalRewardConfig(causal_coefficient=2.0)
    assert max(causal_reward(v, False, True, 0.0, strong).total for v in SPEEDS) == pytest.approx(1.5)


def test_causal_coefficient_zero_turns_shaping_off() -> None:
    off = CausalRewardConfig(causal_coefficient=0.0)
    assert causal_reward(4.0, False, True, 0.1, off).terms["causal"] == 0.0
    assert causal_reward(4.0, False, True, 0.1, off).total <= causal_reward(20.0, False, False).total


def test_training_config_maps_to_the_reward_and_old_runs_resume_literally(tmp_path) -> None:
    import json

    from crrl_mj.train.config import TrainConfig, resume_config, reward_config

    assert reward_config(TrainConfig()) == CausalRewardConfig()
    assert reward_config(TrainConfig(reward_rules="paper_literal", causal_coef=0.0)) == \
        CausalRewardConfig(recovery_at_most_cruise=False, causal_coefficient=0.0)
    # a run saved before reward_rules existed paid recovery the paper's way: resuming keeps it
    saved = {"task": {"name": "straight"}, "episodes": 3}
    (tmp_path / "config.json").write_text(json.dumps({"config": saved}))
    resumed = resume_config(TrainConfig(resume=str(tmp_path)), [f"resume={tmp_path}"])
    assert resumed.reward_rules == "paper_literal" and resumed.causal_coef == 0.5
    # a fixed key the old run lacks cannot be changed on the command line either
    for key, value in (("causal_coef", 0.0), ("reward_rules", "default")):
        with pytest.raises(ValueError, match=f"{key}=.* cannot change when resuming"):
            resume_config(TrainConfig(resume=str(tmp_path), **{key: value}), [f"resume={tmp_path}", f"{key}={value}"])


def test_training_worlds_get_the_runs_reward() -> None:
    from types import SimpleNamespace

    from crrl_mj.train.config import TrainConfig
    from crrl_mj.train.pipeline import Pipeline

    fake = SimpleNamespace(cfg=TrainConfig(causal_coef=0.0, reward_rules="paper_literal"), model_path="m.npz")
    kwargs = Pipeline._env_kwargs(fake, recovery=("none", "causal"), risk=True)
    assert kwargs["reward"] == "causal"
    assert kwargs["reward_config"] == CausalRewardConfig(causal_coefficient=0.0, recovery_at_most_cruise=False)
