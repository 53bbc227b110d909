"""Property-based fuzzing of the command lines' option handling (hypothesis).

Any argument list either parses into a valid config or is refused with ONE line naming the
problem; no other exception (a traceback) escapes. The CLIs' own parse/validate functions are
called in-process (fast); a few subprocess cases check the exit code and that nothing is
left behind. Example counts are bounded so the file runs in well under a minute.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import subprocess
import sys

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from crrl_mj.cli import CliError, parse_key_values

FUZZ = settings(max_examples=int(__import__("os").environ.get("CRRL_FUZZ_EXAMPLES", "40")), deadline=None, suppress_health_check=[HealthCheck.too_slow])

# values a hostile or careless user types: numbers out of range, non-numbers, booleans spelt
# oddly, empty strings, Hydra syntax, huge and non-finite numbers
_TRICKY = st.sampled_from(["", "-1", "-50", "0", "1e309", "nan", "inf", "-inf", "no", "false", "True", "yes",
                           "maybe", "[a,b]", "[]", "null", "None", "${oc.env:HOME}", "99999999999999999999",
                           "2147483648", "4294967296", "1.5", "0x10", "straight", "tjunction", "/", "..",
                           "'quoted'", "a=b", "\\", "{}", "[[", "%", "~"])
_VALUE = st.one_of(_TRICKY, st.integers(-10**12, 10**12).map(str),
                   st.floats(allow_nan=True, allow_infinity=True).map(str),
                   st.text(st.characters(blacklist_categories=("Cs", "Cc")), max_size=12))


def _argv(keys: list[str]) -> st.SearchStrategy[list[str]]:
    key = st.one_of(st.sampled_from(keys), st.text("abcdefghijklmnopqrstuvwxyz_.+~", min_size=1, max_size=10))
    return st.lists(st.tuples(key, _VALUE).map(lambda kv: f"{kv[0]}={kv[1]}"), min_size=1, max_size=4)


def _one_line(message: str) -> None:
    assert message.strip(), "empty error message"
    assert "\n" not in message.strip(), message
    assert "Traceback" not in message


# ------------------------------------------------------------------ key=value CLIs (rollout)
def _rollout_keys() -> list[str]:
    from crrl_mj.envs.rollout import RolloutConfig

    return [f.name for f in dataclasses.fields(RolloutConfig)]


@FUZZ
@given(argv=_argv(_rollout_keys()))
def test_rollout_options_parse_or_one_line_error(argv):
    from crrl_mj.envs.rollout import RolloutConfig

    try:
        cfg = parse_key_values(argv, RolloutConfig, prog="rollout", doc="")
    except CliError as exc:
        _one_line(str(exc))
        return
    assert cfg.speed > 0 and cfg.steps >= 1 and 0 <= cfg.seed and cfg.npcs >= 0  # what passed is valid


# ------------------------------------------------------------------ envs.load options (Python API)
_PY_VALUE = st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12), st.floats(), st.text(max_size=6),
                      st.lists(st.sampled_from(["collision", "lane", "crash", ""]), max_size=3))


@FUZZ
@given(options=st.dictionaries(st.sampled_from(["camera", "respawn", "spawn_jitter", "num_npcs", "num_pedestrians",
                                                "max_steps", "terminate_on", "seed", "npcs"]), _PY_VALUE, max_size=4),
       name=st.sampled_from(["straight", "roundabout", "tjunction", "highway"]))
def test_envs_load_options_check_or_one_line_error(options, name):
    import crrl_mj.envs as envs

    seed = options.pop("seed", 0)
    try:
        checked = envs.check_options(name, seed, **options)
    except ValueError as exc:
        _one_line(str(exc))
        return
    for key in ("camera", "respawn", "spawn_jitter"):
        if key in checked:
            assert isinstance(checked[key], bool)  # never a truthy string


# ------------------------------------------------------------------ Hydra CLIs (train, eval)
def _train_keys() -> list[str]:
    from crrl_mj.train.config import TrainConfig

    return [f.name for f in dataclasses.fields(TrainConfig)] + ["task", "preset", "+foo", "task.name"]


@FUZZ
@given(argv=_argv(_train_keys()))
def test_train_options_compose_or_one_line_error(argv, tmp_path_factory):
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from crrl_mj.train.__main__ import _one_line as train_one_line
    from crrl_mj.train.__main__ import compose

    try:
        compose(argv)
    except (HydraException, OmegaConfBaseException, ValueError) as exc:
        _one_line(train_one_line(exc))


def _eval_keys() -> list[str]:
    from crrl_mj.eval.config import OPTION_NAMES

    return list(OPTION_NAMES) + ["+foo", "hydra.run.dir"]


@FUZZ
@given(argv=_argv(_eval_keys()))
def test_eval_options_compose_or_one_line_error(argv):
    from crrl_mj.eval.cli import compose

    try:
        compose(argv)
    except CliError as exc:
        _one_line(str(exc))


# ------------------------------------------------------------------ argparse CLI (telemetry)
@FUZZ
@given(argv=st.lists(st.one_of(st.sampled_from(["inspect", "export", "--episode", "--out", "--vehicle", "--force",
                                                "--json", "/nonexistent.mcap", "-1", "x"]), _VALUE), max_size=6))
def test_telemetry_arguments_run_or_one_line_error(argv):
    from crrl_mj.telemetry.cli import main

    argv = [a for a in argv if a not in ("-h", "--help")]
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse
            code = exc.code
    lines = [ln for ln in err.getvalue().splitlines() if ln.startswith("error:")]
    assert code != 0 or not lines
    if code:
        assert len(lines) == 1 and "Traceback" not in err.getvalue(), err.getvalue()


# ------------------------------------------------------------------ a few real processes
@pytest.mark.parametrize(("module", "args", "message"), [
    ("crrl_mj.envs.rollout", ["speed=-50"], "speed=-50.0 must be >= 1.0"),
    ("crrl_mj.envs.rollout", ["npcs=100000"], "holds at most 59 NPC cars"),
    ("crrl_mj.envs.rollout", ["seed=-1"], "seed=-1 must be >= 0"),
    ("crrl_mj.envs.rollout", ["camera=no", "video=true"], "video=true view=segmentation needs camera=true"),
    ("crrl_mj.train", ["+foo=3"], "foo=3: no such option"),
])
def test_cli_process_exits_1_with_one_line_and_leaves_nothing(module, args, message, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", module, *args, f"out={out}"], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    assert proc.returncode == 1, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr[-2000:]
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == []
