"""Hydra multirun of the train / eval CLIs: the jobs of a sweep, the launcher extras, the sweep
summary, and a real two-job local multirun (joblib) producing two seeded run folders."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from crrl_mj import sweep


def _train_jobs(*argv):
    from crrl_mj.train.__main__ import register_schema

    register_schema()
    return sweep.expand(list(argv), "crrl_mj.train.conf", sweep.sweep_params_of("crrl_mj.train.conf"))


def test_a_sweep_expands_to_one_job_per_combination_without_hydra_overrides():
    jobs = _train_jobs("task=straight,tjunction", "seed=0,1", "preset=smoke", "hydra/launcher=joblib")
    assert jobs == [["task=straight", "seed=0", "preset=smoke"], ["task=straight", "seed=1", "preset=smoke"],
                    ["task=tjunction", "seed=0", "preset=smoke"], ["task=tjunction", "seed=1", "preset=smoke"]]


def test_the_shipped_paper_grid_is_every_task_by_five_seeds_and_the_command_line_wins():
    jobs = _train_jobs("grid=paper")
    assert len(jobs) == 15
    combos = {(j[0], j[1]) for j in jobs}
    assert combos == {(f"task={t}", f"seed={s}") for t in ("straight", "roundabout", "tjunction") for s in range(5)}
    assert all("preset=paper" in j for j in jobs)
    quick = _train_jobs("grid=paper", "seed=0,1", "preset=smoke")
    assert len(quick) == 6 and all("preset=smoke" in j and "preset=paper" not in j for j in quick)


def test_a_missing_launcher_plugin_is_one_line_naming_the_extra(monkeypatch, capsys, tmp_path):
    from crrl_mj.eval.cli import main as eval_main
    from crrl_mj.train.__main__ import main as train_main

    monkeypatch.setattr(sweep, "_installed", lambda module: False)
    for main, name, dist, extra in ((train_main, "joblib", "hydra-joblib-launcher", "cluster"),
                                    (train_main, "submitit_slurm", "hydra-submitit-launcher", "cluster"),
                                    (eval_main, "ray", "hydra-ray-launcher", "ray-launcher")):
        assert main(["-m", "seed=0,1", f"hydra/launcher={name}", f"out={tmp_path}"]) == 1
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1
        assert f"hydra/launcher={name}" in err and f"crrl_mj[{extra}]" in err and dist in err
    assert list(tmp_path.iterdir()) == []


def test_a_bad_value_in_one_job_stops_the_sweep_before_anything_is_written(capsys, tmp_path):
    from crrl_mj.eval.cli import main as eval_main
    from crrl_mj.train.__main__ import main as train_main

    assert train_main(["-m", "task=straight", "seed=0,-1", "preset=smoke", f"out={tmp_path}"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "job #1" in err and "seed=-1" in err
    assert eval_main(["-m", "conditions=[A,B]", "episodes=2,0", f"out={tmp_path}"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "job #1" in err and "episodes=0" in err
    assert list(tmp_path.iterdir()) == []


def test_the_summary_lists_every_job_and_marks_one_that_left_no_record(tmp_path, monkeypatch):
    for num, (rc, reward) in enumerate([(0, 50.0), (1, None)]):
        (tmp_path / str(num)).mkdir()
        record = {"job": num, "overrides": [f"seed={num}"], "exit_code": rc, "run_dir": f"runs/x/seed_{num}",
                  "wall_s": 1.0, "figures": {"reward_last_v2": reward} if reward else {}}
        (tmp_path / str(num) / sweep.JOB_FILE).write_text(json.dumps(record))
    monkeypatch.setitem(sweep._LAST, "expected_jobs", [["seed=0"], ["seed=1"], ["seed=2"]])
    summary = sweep.summarize(tmp_path)
    assert summary["n_jobs"] == 3 and summary["n_failed"] == 2
    assert [j["exit_code"] for j in summary["jobs"]] == [0, 1, None]
    assert summary["jobs"][2]["overrides"] == ["seed=2"]
    text = (tmp_path / sweep.SUMMARY_MD).read_text()
    assert "3 jobs, 1 succeeded, 2 failed" in text and "| 0 | seed=0 | 0 |" in text and "50.00" in text
    assert json.loads((tmp_path / sweep.SUMMARY_JSON).read_text())["n_failed"] == 2


@pytest.mark.slow
def test_two_job_local_multirun_gives_two_seeded_run_folders_and_a_summary(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "crrl_mj.train", "-m", "task=straight", "seed=0,1", "preset=smoke",
           "episodes=1", "collect_episodes=1", "max_steps=20", "npcs=1", "pedestrians=0", "progress=false",
           f"out={out}", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for seed in (0, 1):
        run = out / "straight" / f"seed_{seed}"
        assert (run / "checkpoints" / "last.pt").is_file() and (run / "summary.md").is_file()
        assert json.loads((run / "config.json").read_text())["config"]["seed"] == seed
    assert not (out / "straight" / "seed_0_1").exists()  # two jobs, two folders, no collision
    (sweep_dir,) = (out / "multirun").iterdir()
    summary = json.loads((sweep_dir / sweep.SUMMARY_JSON).read_text())
    assert summary["n_jobs"] == 2 and summary["n_failed"] == 0
    assert sorted(j["run_dir"] for j in summary["jobs"]) == [str(out / "straight" / "seed_0"),
                                                            str(out / "straight" / "seed_1")]
    assert (sweep_dir / sweep.SUMMARY_MD).is_file() and str(sweep_dir / sweep.SUMMARY_MD) in proc.stdout
    assert not (tmp_path / "outputs").exists() and not (tmp_path / "multirun").exists()


@pytest.mark.slow
def test_eval_multirun_writes_one_run_folder_per_job_inside_the_sweep(tmp_path):
    out = tmp_path / "eval"
    cmd = [sys.executable, "-m", "crrl_mj.eval", "-m", "conditions=[A]", "scenarios=[straight]", "episodes=1",
           "max_steps=10", "workers=0", "seed=0,1", "progress=false", f"out={out}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (sweep_dir,) = (out / "multirun").iterdir()
    summary = json.loads((sweep_dir / sweep.SUMMARY_JSON).read_text())
    assert summary["n_jobs"] == 2 and summary["n_failed"] == 0
    for job in summary["jobs"]:
        run = sweep_dir / str(job["job"])
        assert job["run_dir"] == str(run) and (run / "report.md").is_file() and (run / "job.json").is_file()
    seeds = [(sweep_dir / str(j)).joinpath("config.yaml").read_text() for j in (0, 1)]
    assert "seed: 0" in seeds[0] and "seed: 1" in seeds[1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval"]  # nothing else written
