"""The paper experiment's report assembler: it reads the experiment's files right and refuses bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from crrl_mj.causal import model, preprocess, synthetic
from crrl_mj.cli import CliError
from crrl_mj.eval import paper_report
from crrl_mj.eval.paper_report import PaperReportConfig, build, newest_complete, score_calibration

METRICS = ["stalled_pct", "collisions", "reward"]


def _run(root: Path, scenario: str, seed: int, reward: float) -> Path:
    run = root / scenario / f"seed_{seed}"
    run.mkdir(parents=True)
    cfg = {"task": {"name": scenario}, "seed": seed, "episodes": 40, "max_steps": 500, "worlds": 2}
    (run / "config.json").write_text(json.dumps({"config": cfg, "git_rev": "abc1234def", "argv": ["episodes=40"]}))
    (run / "summary.json").write_text(json.dumps({
        "stage_seconds": {"train": 10.0}, "stage_seconds_total": {"collect": 5.0, "fit": 2.0, "train": 30.0},
        "train": {"reward_last_v2": reward, "collisions_last_v2": 1.5, "distance_last_v2": 90.0,
                  "value_ev_last20": 0.7}}))
    (run / "recovery_diagnostics.json").write_text(json.dumps({
        "recoveries": 12, "one_step_share": 0.0, "median_duration": 17.0, "success_share": 0.6,
        "timeout_share": 0.1, "reverse_action_share": 0.2}))
    return run


def _evaluation(folder: Path, d_vs_b: dict[str, tuple[float, float]], diverged: bool = False) -> Path:
    (folder / "tables").mkdir(parents=True)
    (folder / "report.md").write_text("# report\n")
    rows = [{"metric": m, "straight_B": 0.0, "straight_D": 0.0, "tjunction_B": b, "tjunction_D": d}
            for m, (b, d) in d_vs_b.items()]
    pd.DataFrame(rows).to_csv(folder / "tables" / "d_vs_b.csv", index=False)
    episodes = []
    for cond in "BD":
        for ep in range(3):
            episodes.append({"condition": cond, "scenario": "tjunction", "episode": ep, "train_seed": 0,
                             "vehicle": "v2", "diverged": diverged and ep == 1, "max_speed_kmh": 30.0})
    pd.DataFrame(episodes).to_csv(folder / "episodes.csv", index=False)
    return folder


@pytest.fixture
def experiment(tmp_path):
    exp, ev = tmp_path / "exp", tmp_path / "eval"
    _run(exp, "tjunction", 1, 400.0)
    _run(exp, "straight", 0, 600.0)
    _run(exp, "tjunction", 0, 500.0)
    ablation = _evaluation(ev / "ablation", {"reward": (100.0, 140.0), "stalled_pct": (10.0, 6.0)}, diverged=True)
    (ablation / "report.md").write_text("# report\n\n## Versions\n\n| Package | Version |\n|:---|---:|\n"
                                        "| python | 3.11.7 |\n| git_rev | 1234abc |\n")
    pd.DataFrame([{"table": "rq2", "paper_table": "Table 2: C vs A", "compared": 4, "agree": 3, "agree_pct": 75.0},
                  {"table": "d_vs_b", "paper_table": "Table 6: D vs B", "compared": 2, "agree": 0,
                   "agree_pct": 0.0}]).to_csv(ablation / "tables" / "paper_agreement.csv", index=False)
    pd.DataFrame([{"table": "rq2", "kind": "direction", "agrees": a} for a in ["yes", "yes", "yes", "no", ""]]
                 + [{"table": "d_vs_b", "kind": "direction", "agrees": a} for a in ["no", "no"]]
                 + [{"table": "d_vs_b", "kind": "level", "agrees": ""}]).to_csv(
        ablation / "tables" / "beside_paper.csv", index=False)
    _evaluation(ev / "literal_tjunction", {"reward": (100.0, 90.0), "stalled_pct": (10.0, 12.0)})
    (ev / "timing.txt").write_text("2026-12-15T09:00:00Z train_tjunction_seed_0 1200 s\n"
                                   "2026-12-15T10:00:00Z ablation 3600 s\n")
    return exp, ev, tmp_path / "report"


def _build(exp, ev, out, **kw):
    return build(PaperReportConfig(experiment=str(exp), evaluation=str(ev), out=str(out), calibration=False, **kw),
                 progress=False)


def test_report_puts_each_file_s_figures_in_its_section(experiment):
    exp, ev, out = experiment
    text = _build(exp, ev, out).read_text()
    # the sensitivity row: D - B under both rule sets, from each evaluation's own d_vs_b table
    sens = pd.read_csv(out / "tables" / "sensitivity_literal_rules.csv").set_index("metric")
    assert sens.loc["reward", "D - B (default rules)"] == pytest.approx(40.0)
    assert sens.loc["reward", "D - B (paper's literal rules)"] == pytest.approx(-10.0)
    assert sens.loc["stalled_pct", "D - B (paper's literal rules)"] == pytest.approx(2.0)
    # the diverged episode is listed, with its reason
    excluded = pd.read_csv(out / "tables" / "excluded_episodes.csv")
    assert set(excluded["episode"]) == {1} and set(excluded["reason"]) == {"physics diverged"}
    # one sentence per paper table, counting agreements and the undetermined ones
    assert "**Table 2: C vs A**: 3 of 4" in text and "(1 more undetermined): our result agrees" in text
    assert "**Table 6: D vs B**: 0 of 2" in text and "disagrees with the paper" in text
    # training runs in scenario order then seed, with their own figures
    runs = pd.read_csv(out / "tables" / "training_runs.csv")
    assert list(zip(runs["scenario"], runs["seed"], strict=True)) == [("straight", 0), ("tjunction", 0), ("tjunction", 1)]
    assert list(runs["V2 reward, last 50"]) == [600.0, 500.0, 400.0]
    assert list(runs["train s"]) == [30.0, 30.0, 30.0]  # the totals over resumed starts
    assert "Total: 4,800 s = 1.33 h." in text
    assert "40 episodes x 500 steps per run" in text
    assert "evaluation commits (their reports' versions): ablation 1234abc, literal unknown." in text


def test_report_refuses_to_replace_a_report_and_bad_folders(experiment, tmp_path):
    exp, ev, out = experiment
    _build(exp, ev, out)
    with pytest.raises(CliError, match="holds a report already; pass force=true"):
        _build(exp, ev, out)
    _build(exp, ev, out, force=True)
    with pytest.raises(CliError, match="no finished evaluation"):
        _build(exp, tmp_path / "nowhere", tmp_path / "r2")
    with pytest.raises(CliError, match="no such folder"):
        _build(tmp_path / "nowhere", ev, tmp_path / "r3")


def test_newest_complete_evaluation_is_used(tmp_path):
    for name, done in (("ablation", True), ("ablation_1", True), ("ablation_2", False), ("ablation_old", True)):
        (tmp_path / name).mkdir()
        if done:
            (tmp_path / name / "report.md").write_text("x")
    assert newest_complete(tmp_path, "ablation") == tmp_path / "ablation_1"
    assert newest_complete(tmp_path, "literal_tjunction") is None


def test_calibration_scores_unseen_rows_against_the_fit_data_rate():
    table = preprocess.table_from_telemetry(synthetic.synthetic_telemetry(n_episodes=16, steps=150, seed=3))
    fit_rows, held = table[table["episode"] < 10], table[table["episode"] >= 10]
    fitted = model.fit_risk_model(fit_rows, refine=False)
    got = score_calibration(fitted, fit_rows, held)
    p = np.asarray(fitted.table_risk(held, "v2"), dtype=float)
    y = pd.to_numeric(held["v2_collision"], errors="coerce").to_numpy(float)
    ok = np.isfinite(p) & np.isfinite(y)
    p, y = p[ok], y[ok]
    base = pd.to_numeric(fit_rows["v2_collision"], errors="coerce").mean()
    assert 0.9 * len(held) < got["rows"] == len(y) and got["positives"] == int(y.sum()) > 0
    assert got["fit_base_rate"] == pytest.approx(base)
    assert got["brier_skill"] == pytest.approx(1 - np.mean((p - y) ** 2) / np.mean((base - y) ** 2))
    assert 0.5 < got["auc"] <= 1.0  # the synthetic logs' risk is learnable


def test_cli_bad_option_is_one_line(capsys):
    assert paper_report.run_cli(paper_report.main, ["outt=x"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: unknown option 'outt'") and "\n" not in err


def test_timing_labels_continued_runs_in_old_and_new_files(tmp_path):
    # a file from before the resume_ name: the ~27 s checks of a later invocation repeat the stage
    old = tmp_path / "old.txt"
    old.write_text("2026-12-15T13:36:10Z train_straight_seed_0 456 s\n"
                   "2026-12-15T13:44:42Z train_straight_seed_1 512 s\n"
                   "2026-12-15T14:35:38Z train_straight_seed_0 27 s\n"
                   "2026-12-15T14:36:05Z train_straight_seed_1 27 s\n"
                   "2026-12-15T14:50:00Z train_tjunction_seed_0 600 s\n"
                   "2026-12-15T16:00:00Z ablation 3600 s\n")
    new = tmp_path / "new.txt"
    new.write_text(old.read_text().replace("14:35:38Z train_", "14:35:38Z resume_train_")
                   .replace("14:36:05Z train_", "14:36:05Z resume_train_"))
    for path in (old, new):
        timing = paper_report.read_timing(path)
        assert list(timing["kind"]) == ["run", "run", "resumed", "resumed", "run", "run"]
        assert list(timing["stage"])[2:4] == ["resume_train_straight_seed_0", "resume_train_straight_seed_1"]
        totals = paper_report.timing_totals(timing).set_index("stage")
        assert list(totals.index) == ["train_straight_seed_0", "train_straight_seed_1",
                                      "train_tjunction_seed_0", "ablation"]  # each stage once
        assert tuple(totals.loc["train_straight_seed_0", ["run s", "resumed s", "resumed", "total s"]]) == (
            456.0, 27.0, 1, 483.0)
        assert totals.loc["ablation", "resumed"] == 0


def test_report_wall_times_list_each_stage_once_with_its_resumed_checks(experiment):
    exp, ev, out = experiment
    with (ev / "timing.txt").open("a") as f:
        f.write("2026-12-15T11:00:00Z train_tjunction_seed_0 27 s\n")  # an old file's continuation
    text = _build(exp, ev, out).read_text()
    assert "| train_tjunction_seed_0 | 1,200 | 1 (27 s) | 1,227 |" in text
    assert text.count("| train_tjunction_seed_0 |") == 1
    assert "of which 27 s in 1 resumed commands" in text
    assert pd.read_csv(out / "tables" / "timing.csv")["kind"].tolist() == ["run", "run", "resumed"]


def test_the_script_logs_a_continued_run_under_a_resume_name(tmp_path):
    import os
    import subprocess

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "paper_experiment.sh"
    shim = tmp_path / "bin"
    shim.mkdir()
    (shim / "python").write_text("#!/bin/sh\nexit 0\n")  # the training command, stubbed
    (shim / "python").chmod(0o755)
    out, ev = tmp_path / "t", tmp_path / "e"
    (out / "straight" / "seed_0").mkdir(parents=True)
    (out / "straight" / "seed_0" / "config.json").write_text("{}")  # a run folder that exists
    env = {**os.environ, "PATH": f"{shim}:{os.environ['PATH']}", "STAGE": "train", "SEEDS": "0 1",
           "SCENARIOS": "straight", "OUT": str(out), "EVAL_OUT": str(ev)}
    subprocess.run(["bash", str(script)], env=env, check=True, capture_output=True, timeout=60)
    stages = [line.split()[1] for line in (ev / "timing.txt").read_text().splitlines()]
    assert stages == ["resume_train_straight_seed_0", "train_straight_seed_1"]


def test_training_figures_are_put_beside_the_papers_quoted_ones(experiment):
    exp, ev, out = experiment
    for seed, rewards in ((0, (100.0, 300.0)), (1, (50.0, 200.0))):  # (V1, V2) per episode
        (exp / "tjunction" / f"seed_{seed}" / "episodes.json").write_text(json.dumps([
            {"scenario": "tjunction", "reward_v1": rewards[0], "reward_v2": rewards[1],
             "recoveries_v2": float(k), "recovery_successes_v2": float(k // 2)} for k in (0, 2, 4)]))
    text = _build(exp, ev, out).read_text()
    beside = pd.read_csv(out / "tables" / "training_beside_paper.csv").set_index("figure")
    assert set(beside["scenario"]) == {"tjunction"} and set(beside["episodes"]) == {6}
    assert beside.loc["V2 mean episode reward", "ours"] == pytest.approx(250.0)
    assert beside.loc["V2 / V1 mean reward", "ours"] == pytest.approx(250.0 / 75.0)
    assert beside.loc["V2 / V1 mean reward", "paper"] == pytest.approx(4.5)
    assert beside.loc["V2 recoveries per episode", "ours"] == pytest.approx(2.0)
    assert beside.loc["V2 recovery success % (episodes with a recovery)", "ours"] == pytest.approx(50.0)
    assert beside.loc["V2 recovery success % (all recoveries pooled)", "paper"] == pytest.approx(58.2)
    assert "### Training beside the paper" in text
