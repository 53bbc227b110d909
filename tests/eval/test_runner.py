"""The episode runner on a fake DrivingGymEnv/DrivingPolicy: a tiny ablation in this process
and in spawned workers writes every table and plot; metrics come from the MCAP files; paired
episodes start alike; run folders are never overwritten."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from eval_fakes import load_fake_policy, make_fake_env, write_fake_checkpoints

from crrl_mj.eval.config import EvalConfig, validate
from crrl_mj.eval.errors import EvalError
from crrl_mj.eval.metrics import episode_metrics
from crrl_mj.eval.runner import episode_seeds, plan_tasks, run_evaluation
from crrl_mj.telemetry import episode_table, read_metadata

TABLES = ("rq1_baseline", "rq2_c_vs_a", "rq3_recovery_utilisation", "zero_recovery_c_vs_a",
          "d_vs_b", "recovery_quality_b_vs_d", "zero_recovery_b_vs_d", "rq5_collision_tradeoff",
          "cohens_d", "cohens_d_holm", "statistics", "summary")
PLOTS = ("reward_violins", "c_vs_b_boxplots", "d_vs_c_boxplots", "four_condition_bars",
         "tjunction_deep_dive")


def _cfg(tmp_path: Path, **overrides) -> EvalConfig:
    files = write_fake_checkpoints(tmp_path / "models")
    cfg = EvalConfig(episodes=2, max_steps=60, workers=0, progress=False,
                     out=str(tmp_path / "run"), **files)
    return validate(replace(cfg, **overrides))


def _run(cfg: EvalConfig):
    return run_evaluation(cfg, env_factory=make_fake_env, policy_loader=load_fake_policy,
                          versions_used={"python": "test"})


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tiny")
    return _run(_cfg(tmp))


def test_tiny_ablation_writes_every_output(tiny) -> None:
    run_dir = tiny.run_dir
    for name in TABLES:
        assert (run_dir / "tables" / f"{name}.md").is_file(), name
        assert (run_dir / "tables" / f"{name}.csv").is_file(), name
    for name in PLOTS:
        assert (run_dir / "plots" / f"{name}.png").is_file(), name
    for name in ("report.md", "config.yaml", "episodes.csv", "timing.json"):
        assert (run_dir / name).is_file(), name
    assert len(list((run_dir / "mcap").glob("*.mcap"))) == 4 * 3
    assert tiny.timing["episodes"] == 4 * 3 * 2
    assert tiny.timing["control_steps"] == 4 * 3 * 2 * 60


def test_episode_table_is_what_the_mcap_files_say(tiny) -> None:
    episodes = pd.read_csv(tiny.run_dir / "episodes.csv")
    assert len(episodes) == 4 * 3 * 2 * 2  # conditions x scenarios x episodes x vehicles
    row = episodes[(episodes["condition"] == "C") & (episodes["scenario"] == "roundabout")
                   & (episodes["episode"] == 1) & (episodes["vehicle"] == "v2")].iloc[0]
    from_file = episode_metrics(tiny.run_dir / row["mcap"])
    again = from_file[(from_file["episode"] == row["local_episode"]) & (from_file["vehicle"] == "v2")]
    for metric in ("distance_m", "reward", "stalled_pct", "recoveries", "recovery_actions"):
        assert again.iloc[0][metric] == pytest.approx(row[metric]), metric
    assert (episodes["steps"] == 60).all()


def test_conditions_drive_as_configured(tiny) -> None:
    episodes = tiny.episodes
    v2 = episodes[episodes["vehicle"] == "v2"]
    assert (v2[v2["condition"] == "A"]["recoveries"] == 0).all()  # A has no recovery module
    assert v2[v2["condition"] != "A"]["recoveries"].sum() > 0
    assert (episodes[episodes["vehicle"] == "v1"]["recoveries"] == 0).all()  # V1 never recovers
    meta = read_metadata(tiny.run_dir / "mcap" / "D_tjunction.mcap")
    assert '"recovery": ["none", "causal"]' in meta["eval"]


def test_paired_episodes_start_alike(tiny) -> None:
    starts = {}
    for condition in "ABCD":
        table = episode_table(tiny.run_dir / "mcap" / f"{condition}_straight.mcap", vehicle="v2")
        starts[condition] = table[table["step"] == 0][["episode", "position_x", "position_y"]]
    for condition in "BCD":
        pd.testing.assert_frame_equal(starts["A"].reset_index(drop=True),
                                      starts[condition].reset_index(drop=True))
    assert starts["A"]["position_x"].nunique() == 2  # the two episodes differ


def test_seeds_are_shared_and_prefix_stable(tmp_path: Path) -> None:
    assert episode_seeds(0, "straight", 3) == episode_seeds(0, "straight", 20)[:3]
    assert episode_seeds(0, "straight", 3) != episode_seeds(0, "tjunction", 3)
    assert episode_seeds(0, "straight", 3) != episode_seeds(1, "straight", 3)
    tasks = plan_tasks(_cfg(tmp_path, episodes=5, episodes_per_task=2), tmp_path / "run")
    assert len(tasks) == 4 * 3 * 3
    a = [t for t in tasks if t.condition == "A" and t.scenario == "roundabout"]
    d = [t for t in tasks if t.condition == "D" and t.scenario == "roundabout"]
    assert [t.episode_ids for t in a] == [(0, 1), (2, 3), (4,)]
    assert [t.episode_seeds for t in a] == [t.episode_seeds for t in d]
    assert a[0].episode_seeds + a[1].episode_seeds + a[2].episode_seeds == tuple(
        episode_seeds(0, "roundabout", 5))
    assert a[0].policies[1] != d[0].policies[1]  # pretrained vs causal-trained for V2
    assert a[0].recovery == ("none", "none") and d[0].recovery == ("none", "causal")


def test_spawned_workers_give_the_same_metrics(tmp_path: Path) -> None:
    inline = _run(_cfg(tmp_path / "a", conditions=["A", "B"], scenarios=["straight"],
                       episodes=3, episodes_per_task=2))
    pooled = _run(_cfg(tmp_path / "b", conditions=["A", "B"], scenarios=["straight"],
                       episodes=3, episodes_per_task=2, workers=2))
    columns = ["condition", "scenario", "episode", "vehicle", "distance_m", "reward",
               "stalled_pct", "recoveries", "collisions"]
    pd.testing.assert_frame_equal(inline.episodes[columns], pooled.episodes[columns])
    assert pooled.timing["tasks"] == 4


def test_run_folder_is_never_overwritten(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path, conditions=["A"], scenarios=["straight"], episodes=1, max_steps=5)
    first = _run(cfg)
    second = _run(cfg)
    assert first.run_dir != second.run_dir
    assert second.run_dir.name == f"{first.run_dir.name}_1"
    assert (first.run_dir / "report.md").is_file() and (second.run_dir / "report.md").is_file()


def _broken_env(task):
    raise RuntimeError("simulator exploded\nsecond line")


def test_a_failing_task_is_one_line_error_with_a_log(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path, conditions=["A"], scenarios=["straight"], episodes=1, max_steps=5)
    with pytest.raises(EvalError, match=r"A/straight: RuntimeError: simulator exploded") as info:
        run_evaluation(cfg, env_factory=_broken_env, policy_loader=load_fake_policy)
    assert "\n" not in str(info.value)
    assert "simulator exploded" in (Path(cfg.out) / "error.log").read_text()


def test_scenario_placeholder_picks_per_scenario_models(tmp_path: Path) -> None:
    files = write_fake_checkpoints(tmp_path / "models")
    for scenario in ("straight", "tjunction"):
        (tmp_path / scenario).mkdir()
        (tmp_path / scenario / "last.pt").write_text(Path(files["causal_trained"]).read_text())
    template = str(tmp_path / "{scenario}" / "last.pt")
    cfg = validate(EvalConfig(conditions=["A", "C"], scenarios=["straight", "tjunction"],
                              episodes=1, pretrained=files["pretrained"], causal_trained=template,
                              out=str(tmp_path / "run")))
    tasks = {(t.condition, t.scenario): t for t in plan_tasks(cfg, tmp_path / "run")}
    assert tasks[("C", "tjunction")].policies[1] == str(tmp_path / "tjunction" / "last.pt")
    assert tasks[("C", "straight")].policies[1] == str(tmp_path / "straight" / "last.pt")
    assert tasks[("A", "straight")].policies == (files["pretrained"], files["pretrained"])
    from crrl_mj.cli import CliError

    with pytest.raises(CliError, match=r"roundabout/last.pt: no such file \(scenario roundabout\)"):
        validate(replace(cfg, scenarios=["straight", "roundabout"]))


def test_literal_recovery_rules_reach_the_evaluation_env(tmp_path: Path) -> None:
    from crrl_mj.eval.runner import make_env

    cfg = _cfg(tmp_path, conditions=["B"], scenarios=["straight"], episodes=1,
               recovery_rules="paper_literal", recovery_timeout=30)
    (task,) = plan_tasks(cfg, tmp_path / "run")
    task = replace(task, risk_model=None)  # the fake checkpoints' risk model is not a real one
    env = make_env(replace(task, mcap_path=str(tmp_path / "b.mcap")))
    try:
        rc = env.recovery_config
        # the paper's word: per-step cycling, success on speed alone, no respawn, timeout 30
        assert (rc.trigger_mode, rc.recovery_hold, rc.success_requires_clear,
                rc.respawn_after_failed_recovery, rc.timeout_steps) == ("per_step", 1, False, False, 30)
    finally:
        env.close()
    default = make_env(replace(task, recovery_rules="default", mcap_path=str(tmp_path / "d.mcap")))
    try:
        assert default.recovery_config.trigger_mode == "event"
        assert default.recovery_config.recovery_hold > 1
    finally:
        default.close()


def test_the_report_reads_the_recovery_diagnostics_from_the_runs_mcap_files(tiny) -> None:
    # episodes.csv names the MCAP files relative to the run folder; the report must find them
    # there whatever the working directory is
    text = (tiny.run_dir / "report.md").read_text()
    assert "## Recovery diagnostics" in text
    for condition in "ABCD":
        assert f"### Condition {condition}" in text
        assert (tiny.run_dir / "plots" / f"recovery_{condition}.png").is_file()


def test_a_finished_evaluation_s_report_rebuilds_from_its_own_files(tiny, tmp_path) -> None:
    import shutil

    from crrl_mj.eval.rebuild import main as rebuild_main
    from crrl_mj.eval.rebuild import rebuild

    copy = tmp_path / "run"
    shutil.copytree(tiny.run_dir, copy)
    shutil.rmtree(copy / "tables")
    shutil.rmtree(copy / "plots")
    before = (copy / "episodes.csv").read_bytes()
    text = rebuild(copy).read_text()
    for csv in sorted((tiny.run_dir / "tables").glob("*.csv")):
        pd.testing.assert_frame_equal(pd.read_csv(copy / "tables" / csv.name), pd.read_csv(csv), obj=csv.name)
    assert (copy / "episodes.csv").read_bytes() == before  # read, never written
    assert "| python | test |" in text  # the versions the episodes were played with
    assert "report rebuilt at commit" in text and "## Recovery diagnostics" in text
    with pytest.raises(Exception, match="no episodes.csv"):
        rebuild(tmp_path / "nowhere")
    assert rebuild_main([f"run={copy}"]) == 0


def test_merge_replaces_one_scenario_and_keeps_the_others_row_for_row(tiny, tmp_path) -> None:
    """A scenario re-run after a fix that changed only it supersedes that scenario's
    episodes; every other row is the base evaluation's, in its order, and the report rebuilds."""
    import yaml

    from crrl_mj.eval.merge import merge

    same = {"pretrained": yaml.safe_load((tiny.run_dir / "config.yaml").read_text())["pretrained"]}
    again = _run(_cfg(tmp_path / "again", scenarios=["roundabout"], **same))
    changed = pd.read_csv(again.run_dir / "episodes.csv")
    changed["reward"] += 1000.0  # stands for the re-run's different outcomes
    changed.to_csv(again.run_dir / "episodes.csv", index=False)
    base = pd.read_csv(tiny.run_dir / "episodes.csv")

    out = tmp_path / "merged"
    merged = pd.read_csv(merge(tiny.run_dir, again.run_dir, out))
    assert len(merged) == len(base)
    keys = ["condition", "scenario", "episode", "vehicle"]
    assert merged[keys].equals(base[keys])  # the base's row order
    rb = merged["scenario"] == "roundabout"
    pd.testing.assert_frame_equal(merged[~rb].reset_index(drop=True), base[base["scenario"] != "roundabout"]
                                  .reset_index(drop=True))
    assert np.allclose(merged.loc[rb, "reward"].to_numpy(), changed["reward"].to_numpy())
    assert all((out / p).is_file() for p in merged["mcap"])
    assert (out / "report.md").is_file()
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert set(cfg["scenarios"]) == set(base["scenario"])
    assert cfg["merged_from"]["replaced_scenarios"] == ["roundabout"]
    with pytest.raises(Exception, match="exists already"):
        merge(tiny.run_dir, again.run_dir, out)
    other = _run(_cfg(tmp_path / "other", scenarios=["roundabout"], recovery_timeout=7, **same))
    with pytest.raises(Exception, match="differ in recovery_timeout"):
        merge(tiny.run_dir, other.run_dir, tmp_path / "merged2")
