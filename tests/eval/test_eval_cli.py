"""``python -m crrl_mj.eval``: --help explains every option; bad input exits 1 with one line
and writes nothing; a good run goes through Hydra without touching the working directory."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from eval_fakes import load_fake_policy, make_fake_env, write_fake_checkpoints

from crrl_mj.eval import cli, runner
from crrl_mj.eval.config import OPTION_NAMES

REPO = Path(__file__).resolve().parents[2]


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-m", "crrl_mj.eval", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)


def test_help_explains_every_option(tmp_path: Path) -> None:
    result = _run(["--help"], tmp_path)
    assert result.returncode == 0, result.stderr
    for name in OPTION_NAMES:
        assert f"  {name}=" in result.stdout, name
    lines = result.stdout.splitlines()
    for i, line in enumerate(lines):  # every option line is followed by its explanation
        if line.startswith("  ") and "=" in line and line.split("=")[0].strip() in OPTION_NAMES:
            assert lines[i + 1].strip(), line
    assert list(tmp_path.iterdir()) == []


BAD_INPUTS = [
    (["conditions=[A,E]"], "conditions: unknown ['E']"),
    (["episdoes=3"], "unknown option 'episdoes'"),
    (["+colour=red"], "unknown option 'colour'"),
    (["episodes=many"], "bad value episodes='many': expected an integer"),
    (["workers=1.5"], "bad value workers='1.5': expected an integer"),
    (["progress=perhaps"], "expected true or false"),
    (["conditions=A"], "expected a list"),
    (["conditions=A,B"], "conditions=[A,B]"),
    (["episodes=-2"], "episodes=-2: must be >= 1"),
    (["recovery_timeout=0"], "recovery_timeout=0: must be >= 1"),
    (["scenarios=[moon]"], "scenarios: unknown ['moon']"),
    (["reward=money"], "reward='money'"),
    (["recovery_rules=strict"], "recovery_rules='strict': valid: ['default', 'paper_literal']"),
]


@pytest.mark.parametrize("args, message", BAD_INPUTS)
def test_bad_input_is_one_line_exit_1_and_writes_nothing(tmp_path: Path, args, message) -> None:
    files = write_fake_checkpoints(tmp_path / "models")
    before = sorted(p.name for p in tmp_path.iterdir())
    result = _run([*args, f"pretrained={files['pretrained']}",
                   f"causal_trained={files['causal_trained']}",
                   f"risk_model={files['risk_model']}", f"out={tmp_path / 'run'}"], tmp_path)
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ") and message in lines[0], lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no run folder, no outputs/


def test_missing_models_name_the_option(tmp_path: Path) -> None:
    files = write_fake_checkpoints(tmp_path / "models")
    cases = [
        ([f"pretrained={files['pretrained']}", "conditions=[C]"],
         "causal_trained=PATH is required by condition(s) C"),
        ([f"pretrained={files['pretrained']}", f"causal_trained={files['causal_trained']}",
          "conditions=[A,D]"], "risk_model=PATH is required by condition(s) D"),
        ([f"pretrained={files['pretrained']}", "conditions=[C,C0]",
          f"causal_trained={files['causal_trained']}"],
         "causal_trained_c0=PATH is required by condition(s) C0"),
        ([f"pretrained={files['pretrained']}", "conditions=[D,Ds]", f"causal_trained={files['causal_trained']}",
          f"risk_model={files['risk_model']}"], "risk_model_shuffled=PATH is required by condition(s) Ds"),
        ([f"pretrained={tmp_path / 'nope.pt'}", "conditions=[A]"], "no such file"),
    ]
    for args, message in cases:
        result = _run([*args, f"out={tmp_path / 'run'}"], tmp_path)
        assert result.returncode == 1 and message in result.stderr, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_good_run_through_hydra_leaves_cwd_alone(tmp_path: Path, monkeypatch, capsys) -> None:
    files = write_fake_checkpoints(tmp_path / "models")
    monkeypatch.setattr(runner, "make_env", make_fake_env)
    monkeypatch.setattr(runner, "load_policy", load_fake_policy)
    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv("CRRL_ENCODER_PRECISION", "fp32")  # the variable decides where no option does
    rc = cli.main(["conditions=[A,B]", "scenarios=[straight]", "episodes=2", "max_steps=20",
                   "workers=0", "progress=false", f"pretrained={files['pretrained']}",
                   f"out={tmp_path / 'run'}"])
    assert rc == 0, capsys.readouterr().err
    assert Path.cwd() == work  # no chdir
    assert list(work.iterdir()) == []  # no outputs/, .hydra/ or log files
    assert (tmp_path / "run" / "report.md").is_file()
    assert "report.md" in capsys.readouterr().out
    config = (tmp_path / "run" / "config.yaml").read_text()
    assert "max_steps: 20" in config and "- B" in config
    assert "encoder_precision: fp32" in config  # the encoder path used is on record


def _play_controls(tmp_path: Path, monkeypatch, capsys, conditions: str, extra) -> tuple[dict, dict]:
    """A fake-env evaluation of ``conditions`` with the fake models plus ``extra(files)``; each
    condition's ``eval`` metadata (from its MCAP file) and the model files."""
    import json

    from crrl_mj.telemetry import read_metadata

    files = write_fake_checkpoints(tmp_path / "models")
    monkeypatch.setattr(runner, "make_env", make_fake_env)
    monkeypatch.setattr(runner, "load_policy", load_fake_policy)
    monkeypatch.setenv("CRRL_ENCODER_PRECISION", "fp32")
    rc = cli.main([f"conditions=[{conditions}]", "scenarios=[straight]", "episodes=2", "max_steps=20",
                   "workers=0", "progress=false", f"pretrained={files['pretrained']}",
                   f"causal_trained={files['causal_trained']}", *extra(files), f"out={tmp_path / 'run'}"])
    assert rc == 0, capsys.readouterr().err
    meta = {}
    for mcap in (tmp_path / "run" / "mcap").glob("*.mcap"):
        record = json.loads(read_metadata(mcap)["eval"])
        meta[record["condition"]] = record
    return meta, files


def _compared(tmp_path: Path) -> set:
    stats = pd.read_csv(tmp_path / "run" / "tables" / "statistics.csv")
    return set(zip(stats["first"], stats["second"], strict=True))


def test_the_c0_control_plays_its_own_checkpoint_and_is_compared_with_c(tmp_path: Path, monkeypatch,
                                                                         capsys) -> None:
    def c0(files):
        path = tmp_path / "models" / "c0.pt"
        path.write_bytes(Path(files["causal_trained"]).read_bytes())
        return [f"causal_trained_c0={path}"]

    meta, files = _play_controls(tmp_path, monkeypatch, capsys, "C,C0", c0)
    v2_policy = {c: Path(m["policies"][1]).name for c, m in meta.items()}
    assert v2_policy == {"C": Path(files["causal_trained"]).name, "C0": "c0.pt"}
    episodes = pd.read_csv(tmp_path / "run" / "episodes.csv")
    assert set(episodes["condition"]) == {"C", "C0"}
    assert _compared(tmp_path) == {("C", "C0")}


def test_the_evaluation_env_reports_the_papers_literal_reward(monkeypatch) -> None:
    from crrl_mj.train import gym_env
    from crrl_mj.train.reward import CausalRewardConfig

    made = {}
    monkeypatch.setattr(gym_env, "DrivingGymEnv", lambda **kw: made.update(kw))
    task = runner.EpisodeTask(index=0, condition="B", scenario="straight", part=0, episode_ids=(0,),
                              episode_seeds=(1,), mcap_path="x.mcap", world_seed=0, max_steps=5,
                              policies=("a.pt", "a.pt"), recovery=("none", "heuristic"), risk_model=None,
                              recovery_timeout=30, reward="causal", log_images=False)
    runner.make_env(task)
    assert made["reward_config"] == CausalRewardConfig(recovery_at_most_cruise=False)


def test_the_ds_control_gets_its_shuffled_model_and_is_compared_with_d(tmp_path: Path, monkeypatch,
                                                                        capsys) -> None:
    def shuffled(files):
        path = tmp_path / "models" / "shuffled.npz"
        path.write_bytes(Path(files["risk_model"]).read_bytes())
        return [f"risk_model={files['risk_model']}", f"risk_model_shuffled={path}"]

    meta, files = _play_controls(tmp_path, monkeypatch, capsys, "D,Ds", shuffled)
    risk = {c: Path(m["risk_model"]).name for c, m in meta.items()}
    assert risk == {"D": Path(files["risk_model"]).name, "Ds": "shuffled.npz"}
    assert _compared(tmp_path) == {("D", "Ds")}
    assert "shuffled.npz" in (tmp_path / "run" / "report.md").read_text()  # the Models table
