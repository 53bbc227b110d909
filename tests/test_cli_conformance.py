"""Every command line behaves alike ("one CLI idiom"): ``--help`` prints a usage and
exits 0; an unknown ``key=value`` option is one ``error:`` line naming it, exit status 1.

Train and eval parse with Hydra (presets, multirun sweeps, launchers); every other command line
parses with the shared helpers in :mod:`crrl_mj.cli` (``parse_key_values`` for key=value
schemas, ``one_line_argument_parser`` for the two file-oriented tools). This test is what keeps
the two mechanisms indistinguishable to a user.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

#: module (+ sub-command / positional) of every command line of the package
CLIS = [
    ("crrl_mj.train",), ("crrl_mj.eval",), ("crrl_mj.envs.rollout",), ("crrl_mj.telemetry", "inspect", "x.mcap"),
    ("crrl_mj.causal", "fit"), ("crrl_mj.perception.train_vae",), ("crrl_mj.perception.collect",),
    ("crrl_mj.train.pretrain",), ("crrl_mj.train.export",), ("crrl_mj.envs.intervention",),
    ("crrl_mj.train.convert_checkpoint", "old.pt", "new.pt"), ("crrl_mj.eval.paper_report",),
]


def _run(args: tuple[str, ...], tmp_path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=180, cwd=tmp_path)


@pytest.mark.parametrize("cli", CLIS, ids=lambda c: c[0])
def test_unknown_option_is_one_error_line_and_exit_1(cli, tmp_path) -> None:
    proc = _run((*cli, "nosuchoption=1"), tmp_path)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 1, proc.stderr[-1500:]
    assert len(lines) == 1 and lines[0].startswith("error:") and "nosuchoption" in lines[0], proc.stderr
    assert not list(tmp_path.iterdir())  # nothing written for a refused command line


@pytest.mark.parametrize("cli", CLIS, ids=lambda c: c[0])
def test_help_prints_usage_and_exits_0(cli, tmp_path) -> None:
    proc = _run((cli[0], "--help"), tmp_path)
    assert proc.returncode == 0, proc.stderr[-1500:]
    assert "usage" in proc.stdout.lower()
