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
        [sys.executable, "-m", "crrl_mj.causal", *args], capture_output=True, text=True, timeout=120
    )


def test_help_lists_every_option():
    r = _run("--help")
    assert r.returncode == 0
    for name in cli.OPTIONS:
        assert f"{name}=" in r.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["fit", "missing.csv", "out=m.pkl"], "no such log file"),
        (["fit", "x.csv", "out=m.pkl", "time_budget_s=abc"], "bad value 'abc' for time_budget_s"),
        (["fit", "x.csv", "out=m.pkl", "colour=red"], "unknown option 'colour'"),
        (["fit", "out=m.pkl"], "at least one log file"),
        (["inspect", "missing.pkl"], "no such model file"),
        (["frobnicate"], "unknown command"),
    ],
)
def test_bad_inputs_exit_1_with_one_line(args, message, capsys):
    assert cli.main(args) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_bad_key_exits_1_as_a_process():
    r = _run("fit", "x.csv", "out=m.pkl", "colour=red")
    assert r.returncode == 1 and "unknown option" in r.stderr


def test_fit_then_inspect(tmp_path, log_csv, capsys):
    out = tmp_path / "model.pkl"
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
    assert "38 nodes" in text and "example queries" in text and "MISSING" not in text
    assert image.stat().st_size > 10_000
    assert cli.main(["inspect", str(out), f"image={image}"]) == 1  # image exists


def test_inspect_rejects_a_non_model_file(tmp_path, capsys):
    junk = tmp_path / "junk.pkl"
    junk.write_text("hello")
    assert cli.main(["inspect", str(junk)]) == 1
    assert "not a readable risk model" in capsys.readouterr().err
