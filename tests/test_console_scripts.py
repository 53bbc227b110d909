"""Every console script in pyproject.toml points at a function that runs its CLI."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

SCRIPTS = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]["scripts"]


def test_the_documented_scripts_exist() -> None:
    assert {"crrl-train", "crrl-eval", "crrl-rollout", "crrl-telemetry"} <= set(SCRIPTS)


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_console_script_prints_its_help(name: str) -> None:
    """What pip's generated wrapper does: import the target, call it with sys.argv set."""
    module, func = SCRIPTS[name].split(":")
    code = (f"import sys; sys.argv = [{name!r}, '--help']; from {module} import {func}; "
            f"raise SystemExit({func}())")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "usage" in proc.stdout.lower()
