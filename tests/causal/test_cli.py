import subprocess
import sys

import pytest

from crrl_mj.causal import cli
from crrl_mj.causal.model import RiskModel


@pytest.fixture(scope="module")
def log_csv(tmp_path_factory, telemetry):
    path = tmp_path_factory.mktemp("logs") / "run.csv"
    telemetry[telemetry["episode"] < 10].to_csv(path, index=False)
    return path


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "crrl_mj.causal", *args], capture_output=True, text=True, timeout=400
    )


def test_help_lists_every_option():
    r = _run("--help")
    assert r.returncode == 0
    for name in cli.OPTIONS:
        assert f"{name}=" in r.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["fit", "missing.csv", "out=m.npz"], "no such log file"),
        (["fit", "x.csv", "out=m.npz", "time_budget_s=abc"], "bad value 'abc' for time_budget_s"),
        (["fit", "x.csv", "out=m.npz", "colour=red"], "unknown option 'colour'"),
        (["fit", "out=m.npz"], "at least one log file"),
        (["inspect", "missing.npz"], "no such model file"),
        (["frobnicate"], "unknown command"),
    ],
)
def test_bad_inputs_exit_1_with_one_line(args, message, capsys):
    assert cli.main(args) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_bad_key_exits_1_as_a_process():
    r = _run("fit", "x.csv", "out=m.npz", "colour=red")
    assert r.returncode == 1 and "unknown option" in r.stderr


def test_fit_then_inspect(tmp_path, log_csv, capsys):
    out = tmp_path / "model.npz"
    assert cli.main(["fit", str(log_csv), f"out={out}", "time_budget_s=1", "max_iter=2"]) == 0
    assert "saved" in capsys.readouterr().out
    model = RiskModel.load(out)
    assert model.metadata["logs"] == [str(log_csv)]
    # Never overwrite silently.
    before = out.stat().st_mtime_ns
    assert cli.main(["fit", str(log_csv), f"out={out}", "refine=false"]) == 1
    assert "exists" in capsys.readouterr().err
    assert out.stat().st_mtime_ns == before
    assert cli.main(["fit", str(log_csv), f"out={out}", "refine=false", "force=true"]) == 0

    image = tmp_path / "graph.png"
    assert cli.main(["inspect", str(out), f"image={image}"]) == 0
    text = capsys.readouterr().out
    assert "62 nodes" in text and "example queries" in text and "MISSING" not in text
    assert "collision parents:" in text and "v2_path_dist_cat" in text
    assert image.stat().st_size > 10_000
    assert cli.main(["inspect", str(out), f"image={image}"]) == 1  # image exists


def test_inspect_rejects_a_non_model_file(tmp_path, capsys):
    junk = tmp_path / "junk.npz"
    junk.write_text("hello")
    assert cli.main(["inspect", str(junk)]) == 1
    assert "not a risk model file" in capsys.readouterr().err


def _one_line_error(r):
    lines = [ln for ln in r.stderr.strip().splitlines() if not ln.startswith("warning: ")]
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr and len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


@pytest.mark.parametrize("content", [b"", b"not an mcap at all", b"\x89MCAP0\r\n" + b"\x00" * 40])
def test_fit_on_an_empty_non_mcap_or_corrupt_mcap_is_one_line(tmp_path, content):
    log = tmp_path / "run.mcap"
    log.write_bytes(content)
    err = _one_line_error(_run("fit", str(log), f"out={tmp_path / 'm.npz'}"))
    assert "run.mcap" in err or "log" in err
    assert not (tmp_path / "m.npz").exists()


def test_fit_refuses_its_own_input_even_with_force_and_a_read_only_folder(tmp_path, log_csv):
    err = _one_line_error(_run("fit", str(log_csv), f"out={log_csv}", "--force"))
    assert "also an input" in err
    # a folder nobody can create files in (works as root too)
    err = _one_line_error(_run("fit", str(log_csv), "out=/proc/m.npz"))
    assert "cannot write /proc/m.npz" in err


def test_validate_prints_the_criteria(log_csv, tmp_path):
    r = _run("validate", str(log_csv), "folds=2", f"plot={tmp_path / 'rel.png'}", "baselines=false")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Brier skill" in r.stdout and "AUC" in r.stdout and "median risk spread" in r.stdout
    assert "FAIL" not in r.stdout and "criteria:" in r.stdout
    assert (tmp_path / "rel.png").exists()


def test_validate_exits_nonzero_when_a_printed_criterion_fails(telemetry, tmp_path, capsys):
    # collisions permuted across rows of both cars: nothing in the state predicts them
    import numpy as np

    noise = telemetry[telemetry["episode"] < 10].copy()
    cols = ["collision", "collision_impulse", "collision_with"]
    order = np.random.default_rng(0).permutation(len(noise))
    noise[cols] = noise[cols].to_numpy()[order]
    path = tmp_path / "noise.csv"
    noise.to_csv(path, index=False)
    assert cli.main(["validate", str(path), "folds=2"]) == cli.CRITERIA_FAILED
    out = capsys.readouterr().out
    assert "FAIL  held-out Brier skill" in out and "FAILED" in out.splitlines()[-1]
    assert "state_only" in out and "log-loss state_only - full" in out


def test_validate_fails_on_an_interventions_table_the_model_does_not_rank(log_csv, tmp_path, capsys):
    import numpy as np
    import pandas as pd

    rng = np.random.default_rng(0)
    rate = rng.uniform(0, 1, 24)
    table = pd.DataFrame({"state_id": np.repeat(np.arange(4), 6), "steer": 0.0,
                          "throttle": np.tile([-0.3, -0.3, -0.3, 0.4, 0.35, 0.35], 4),
                          "p_model": 1.0 - rate, "p_shuffled": rng.permutation(rate),
                          "rollouts": 30, "collisions": np.round(rate * 30), "measured_rate": rate})
    path = tmp_path / "inter.csv"
    table.to_csv(path, index=False)
    assert cli.main(["validate", str(log_csv), "folds=2", f"interventions={path}", "baselines=false"]) \
        == cli.CRITERIA_FAILED
    out = capsys.readouterr().out
    assert "regret vs the oracle" in out
    assert "FAIL  interventional Spearman, model -1.000" in out
    assert "FAIL  interventional Spearman within one direction" in out
    table.drop(columns=["p_model"]).to_csv(path, index=False)
    assert cli.main(["validate", str(log_csv), "folds=2", f"interventions={path}", "baselines=false"]) == 1
    assert "p_model" in capsys.readouterr().err


def test_fit_with_shuffled_labels_makes_the_control_model(tmp_path, log_csv, capsys):
    import numpy as np

    paths = {}
    for name, extra in (("observed", []), ("shuffled", ["labels=shuffled"]), ("again", ["labels=shuffled"]),
                        ("other", ["labels=shuffled", "shuffle_seed=1"])):
        paths[name] = tmp_path / f"{name}.npz"
        assert cli.main(["fit", str(log_csv), f"out={paths[name]}", "refine=false", *extra]) == 0
    models = {name: RiskModel.load(p) for name, p in paths.items()}
    assert models["observed"].metadata["labels"] == "observed"
    assert models["shuffled"].metadata["labels"] == "shuffled" and models["shuffled"].metadata["shuffle_seed"] == 0

    def collision_table(m):
        return m._tables[m.vehicle][0]

    # the labels moved, so the collision CPD learnt something else; the same seed, the same model
    assert not np.allclose(collision_table(models["observed"]), collision_table(models["shuffled"]))
    assert np.array_equal(collision_table(models["shuffled"]), collision_table(models["again"]))
    assert not np.array_equal(collision_table(models["shuffled"]), collision_table(models["other"]))
    assert cli.main(["fit", str(log_csv), f"out={tmp_path / 'x.npz'}", "labels=random"]) == 1
    assert "labels" in capsys.readouterr().err
