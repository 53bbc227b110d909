"""Evaluation over several training seeds: ``{seed}`` in the model paths, ``seeds=[...]``,
per-seed results, the aggregate with bootstrap intervals and the seed-paired Wilcoxon test —
checked against hand-computed answers, then end to end on the fake env."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from eval_fakes import load_fake_policy, make_fake_env, write_fake_checkpoints

from crrl_mj.cli import CliError
from crrl_mj.eval.config import EvalConfig, validate
from crrl_mj.eval.metrics import CORE_METRICS
from crrl_mj.eval.runner import plan_tasks, run_evaluation
from crrl_mj.eval.seeds_report import build_multiseed_report

SCENARIOS = ("straight", "tjunction")


def _hand_made() -> pd.DataFrame:
    """B and C, training seeds 0 and 1, two scenarios, four episodes each; C's reward is B's
    + 2 on every paired episode, and seed 1 is 10 better than seed 0."""
    rows = []
    for condition, shift in (("B", 0.0), ("C", 2.0)):
        for seed in (0, 1):
            for s_idx, scenario in enumerate(SCENARIOS):
                for episode in range(4):
                    base = 10.0 * seed + 100.0 * s_idx + episode
                    row = {"condition": condition, "scenario": scenario, "train_seed": seed, "episode": episode,
                           "seed": 1000 + episode, "vehicle": "v2"}
                    row.update({m: base for m in CORE_METRICS})
                    row["reward"] = base + shift
                    rows.append(row)
                    rows.append({**row, "vehicle": "v1", "reward": -999.0})  # never counted
    return pd.DataFrame(rows)


def test_two_seeds_aggregate_correctly_on_hand_made_inputs(tmp_path):
    episodes = _hand_made()
    (tmp_path / "report.md").write_text("# report\n")
    path = build_multiseed_report(tmp_path, episodes, config={"causal_trained": "m/seed_{seed}.pt"}, reps=500)
    per_seed = pd.read_csv(tmp_path / "tables" / "multiseed_per_seed.csv")
    row = per_seed[(per_seed.condition == "C") & (per_seed.train_seed == 1) & (per_seed.scenario == "tjunction")]
    assert row["episodes"].item() == 4
    assert row["reward"].item() == pytest.approx(10 + 100 + 1.5 + 2)  # mean of 0..3 + offsets + shift
    agg = pd.read_csv(tmp_path / "tables" / "multiseed_aggregate.csv")
    c = agg[(agg.condition == "C") & (agg.metric == "reward")].iloc[0]
    cells = [1.5 + 2, 101.5 + 2, 11.5 + 2, 111.5 + 2]  # seed x scenario means
    assert c["n_seeds"] == 2 and c["n_scenarios"] == 2
    assert c["mean"] == pytest.approx(np.mean(cells))
    assert c["iqm"] == pytest.approx(np.mean(sorted(cells)[1:3]))
    assert c["mean_low"] <= c["mean"] <= c["mean_high"]
    # the bootstrap resamples seeds within a scenario only: the mean stays within the
    # average of the per-scenario extremes
    assert c["mean_low"] >= np.mean([3.5, 103.5]) - 1e-9 and c["mean_high"] <= np.mean([13.5, 113.5]) + 1e-9
    paired = pd.read_csv(tmp_path / "tables" / "multiseed_paired.csv")
    cb = paired[(paired.comparison == "C vs B") & (paired.metric == "reward")].iloc[0]
    assert cb["pairs"] == 16  # 2 seeds x 2 scenarios x 4 episodes
    assert cb["mean_diff"] == pytest.approx(2.0)
    assert cb["wilcoxon_p"] < 0.001  # every pair +2: the paired test sees it ...
    assert cb["mannwhitney_p"] > 0.05  # ... the unpaired one, swamped by the seed/scenario spread, does not
    same = paired[(paired.comparison == "C vs B") & (paired.metric == "distance_m")].iloc[0]
    assert same["wilcoxon_p"] == 1.0 and same["mean_diff"] == 0.0
    text = path.read_text()
    assert "Training seeds 0, 1" in text and "m/seed_0.pt" in text and "m/seed_1.pt" in text
    assert "## Training seeds" in (tmp_path / "report.md").read_text()


def test_training_curves_average_the_seeds_runs_with_a_band(tmp_path):
    # three seeds' training runs on the T-junction: V2 rewards 1, 2, 3 (constant per seed, so the
    # moving average is the constant); seed 2's run is longer and is cut to the others' length
    for seed, length in ((0, 4), (1, 4), (2, 6)):
        run = tmp_path / "train" / "tjunction" / f"seed_{seed}"
        (run / "checkpoints").mkdir(parents=True)
        (run / "episodes.json").write_text(json.dumps(
            [{"scenario": "tjunction", "reward_v1": 0.0, "reward_v2": float(seed + 1)}] * length))
    episodes = _hand_made()
    episodes = episodes[episodes["scenario"] == "tjunction"].copy()
    extra = episodes[episodes["train_seed"] == 1].assign(train_seed=2)
    episodes = pd.concat([episodes, extra], ignore_index=True)
    config = {"causal_trained": str(tmp_path / "train" / "{scenario}" / "seed_{seed}" / "checkpoints" / "last.pt")}
    path = build_multiseed_report(tmp_path, episodes, config=config, reps=200)
    curves = pd.read_csv(tmp_path / "tables" / "training_curves_seeds.csv")
    v2 = curves[curves["vehicle"] == "v2"]
    assert v2["episode"].tolist() == [1, 2, 3, 4]  # cut to the shortest run
    assert v2["mean"].tolist() == pytest.approx([2.0] * 4) and set(v2["seeds"]) == {3}
    half = 4.302652729911275 * 1.0 / np.sqrt(3)  # t(0.975, 2) x sd 1 / sqrt(3)
    assert v2["high"].iloc[0] - 2.0 == pytest.approx(half)
    assert (tmp_path / "plots" / "training_curves_seeds.png").stat().st_size > 0
    assert "## Training curves over seeds" in path.read_text()


def _seeded_models(tmp_path: Path, seeds=(0, 1)) -> dict[str, str]:
    for s in seeds:
        files = write_fake_checkpoints(tmp_path / "models" / f"seed_{s}")
        causal = json.loads(Path(files["causal_trained"]).read_text())
        causal["throttle"] = 0.4 + 0.2 * s  # each seed's model drives differently
        Path(files["causal_trained"]).write_text(json.dumps(causal))
    base = tmp_path / "models" / "seed_{seed}"
    return {"pretrained": str(tmp_path / "models" / "seed_0" / "pretrained.pt"),
            "causal_trained": str(base / "causal.pt"), "risk_model": str(base / "risk.pkl")}


def test_seed_options_are_checked_before_anything_is_written(tmp_path):
    models = _seeded_models(tmp_path)
    base = EvalConfig(episodes=1, max_steps=5, workers=0, progress=False, out=str(tmp_path / "run"))
    with pytest.raises(CliError, match=r"has \{seed\}; give the training seeds"):
        validate(replace(base, **models))
    plain = write_fake_checkpoints(tmp_path / "plain")
    with pytest.raises(CliError, match=r"no model path has \{seed\}"):
        validate(replace(base, seeds=[0, 1], **plain))
    with pytest.raises(CliError, match=r"seed_2/causal.pt: no such file"):
        validate(replace(base, seeds=[0, 2], **models))
    with pytest.raises(CliError, match="more than once"):
        validate(replace(base, seeds=[1, 1], **models))
    with pytest.raises(CliError, match="seeds=-1"):
        validate(replace(base, seeds=[-1], **models))
    assert not (tmp_path / "run").exists()


def test_eval_over_two_training_seeds_end_to_end(tmp_path):
    models = _seeded_models(tmp_path)
    cfg = validate(EvalConfig(conditions=["B", "C"], scenarios=["straight"], episodes=2, max_steps=40, workers=0,
                              progress=False, out=str(tmp_path / "run"), seeds=[0, 1], **models))
    tasks = plan_tasks(cfg, tmp_path / "run")
    by = {(t.condition, t.train_seed): t for t in tasks}
    assert len(tasks) == 4
    assert by[("C", 1)].policies[1].endswith("seed_1/causal.pt") and by[("C", 0)].policies[1].endswith("seed_0/causal.pt")
    assert by[("C", 0)].episode_seeds == by[("C", 1)].episode_seeds == by[("B", 1)].episode_seeds
    result = run_evaluation(cfg, env_factory=make_fake_env, policy_loader=load_fake_policy,
                            versions_used={"python": "test"})
    run = result.run_dir
    episodes = pd.read_csv(run / "episodes.csv")
    assert sorted(episodes["train_seed"].unique()) == [0, 1]
    assert len(list((run / "mcap" / "seed_1").glob("*.mcap"))) == 2
    v2 = episodes[episodes.vehicle == "v2"]
    c0 = v2[(v2.condition == "C") & (v2.train_seed == 0)]["distance_m"].mean()
    c1 = v2[(v2.condition == "C") & (v2.train_seed == 1)]["distance_m"].mean()
    assert c1 != pytest.approx(c0)  # each seed's own model was played
    per_seed = pd.read_csv(run / "tables" / "multiseed_per_seed.csv")
    got = per_seed[(per_seed.condition == "C") & (per_seed.train_seed == 1)]["distance_m"].item()
    assert got == pytest.approx(c1)
    paired = pd.read_csv(run / "tables" / "multiseed_paired.csv")
    # B plays the one pretrained policy for both seeds: its 2 episodes count once, C averaged
    assert set(paired["comparison"]) == {"C vs B"} and (paired["pairs"] == 2).all()
    assert (run / "multiseed.md").is_file() and "## Training seeds" in (run / "report.md").read_text()
    # the report rebuilds from the run's own files, the seed tables with it
    from crrl_mj.eval.rebuild import rebuild

    tables = {f.name: pd.read_csv(f) for f in (run / "tables").glob("multiseed_*.csv")}
    (run / "multiseed.md").unlink()
    text = rebuild(run).read_text()
    assert text.count("## Training seeds") == 1 and (run / "multiseed.md").is_file()
    for name, frame in tables.items():
        pd.testing.assert_frame_equal(pd.read_csv(run / "tables" / name), frame, obj=name)


def test_paired_tests_pair_only_episodes_with_the_same_episode_seed(tmp_path):
    # same (training seed, scenario, episode index) but another reset seed: not the same episode
    episodes = _hand_made()
    other = (episodes["condition"] == "C") & (episodes["episode"] == 3)
    episodes.loc[other, "seed"] = 7
    (tmp_path / "report.md").write_text("# report\n")
    build_multiseed_report(tmp_path, episodes, config={}, reps=50)
    paired = pd.read_csv(tmp_path / "tables" / "multiseed_paired.csv", keep_default_na=False)
    cb = paired[(paired.comparison == "C vs B") & (paired.metric == "reward")].iloc[0]
    assert cb["pairs"] == 0 and "no partner" in cb["note"] and "seed" in cb["note"]


def _replayed(seeds=(0, 1, 2)) -> pd.DataFrame:
    """test_report's synthetic ablation once per training seed: A and B (the one pretrained
    policy) the same numbers every time, C and D each seed's own model (other numbers)."""
    from test_report import synthetic_episodes

    base = synthetic_episodes(seed=0)
    frames = []
    for seed in seeds:
        frame = base.copy()
        own = synthetic_episodes(seed=10 + seed)
        cd = frame["condition"].isin(["C", "D"])
        frame.loc[cd] = own.loc[cd].to_numpy()
        frames.append(frame.assign(train_seed=seed))
    return pd.concat(frames, ignore_index=True)


REPLAY_CONFIG = {"seeds": [0, 1, 2], "conditions": ["A", "B", "C", "D"], "pretrained": "models/pretrained.pt",
                 "causal_trained": "models/seed_{seed}/causal.pt"}


def test_an_episode_replayed_for_every_seed_counts_once_in_the_tests(tmp_path):
    from scipy import stats as sps

    from crrl_mj.eval.multiseed import seed_independent_conditions
    from crrl_mj.eval.report import build_report

    assert seed_independent_conditions(REPLAY_CONFIG) == {"A", "B"}
    assert seed_independent_conditions({**REPLAY_CONFIG, "seeds": None}) == set()
    episodes = _replayed()
    result = build_report(tmp_path, episodes, config=REPLAY_CONFIG, versions_used={"python": "test"})
    stats = result.statistics.set_index(["comparison", "metric"])
    stats = stats[stats["scenario"] == "straight"]
    ba = stats.loc[("B vs A", "reward")]
    v2 = episodes[(episodes.vehicle == "v2") & (episodes.scenario == "straight")]
    a = v2[(v2.condition == "A") & (v2.train_seed == 0)]["reward"]
    b = v2[(v2.condition == "B") & (v2.train_seed == 0)]["reward"]
    assert (ba["n_first"], ba["n_second"]) == (8, 8)  # not 24: the same 8 episodes, thrice
    assert ba["p_value"] == pytest.approx(sps.mannwhitneyu(b, a, alternative="two-sided").pvalue)
    cb = stats.loc[("C vs B", "reward")]
    assert (cb["n_first"], cb["n_second"]) == (24, 8)  # C's three models' episodes, B's once
    assert cb["mean_second"] == pytest.approx(b.mean())  # means unchanged
    assert "counts once here" in result.report_path.read_text()
    build_multiseed_report(tmp_path, episodes, config=REPLAY_CONFIG, reps=50)
    paired = pd.read_csv(tmp_path / "tables" / "multiseed_paired.csv").set_index(["comparison", "metric"])
    v2 = episodes[episodes.vehicle == "v2"]
    a_all = v2[(v2.condition == "A") & (v2.train_seed == 0)].sort_values(["scenario", "episode"])["reward"]
    b_all = v2[(v2.condition == "B") & (v2.train_seed == 0)].sort_values(["scenario", "episode"])["reward"]
    assert paired.loc[("B vs A", "reward"), "pairs"] == 24  # not 72: each episode once
    assert paired.loc[("B vs A", "reward"), "wilcoxon_p"] == pytest.approx(
        sps.wilcoxon(b_all.to_numpy(), a_all.to_numpy()).pvalue)
    # C vs B: each episode's C averaged over the seeds' models, against B's one play of it
    c_mean = v2[v2.condition == "C"].groupby(["scenario", "episode"])["reward"].mean()
    assert paired.loc[("C vs B", "reward"), "pairs"] == 24  # 3 scenarios x 8 episodes, once each
    assert paired.loc[("C vs B", "reward"), "wilcoxon_p"] == pytest.approx(
        sps.wilcoxon(c_mean.sort_index().to_numpy(), b_all.to_numpy()).pvalue)
    assert paired.loc[("D vs C", "reward"), "pairs"] == 72  # both seed-dependent: seed x episode
    assert paired.loc[("D vs C", "reward"), "unit"] == "training seed x episode"
