"""Installable beside other tools: compatible ranges in pyproject.toml, exact pins only in
constraints.txt (the README's commands and .ci/run use it)."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def test_dependencies_are_ranges_and_the_constraints_file_pins_them() -> None:
    pins = {Requirement(line).name.lower(): Requirement(line) for line in (ROOT / "constraints.txt").read_text().splitlines()
            if line.strip() and not line.startswith("#")}
    for text in PROJECT["dependencies"]:
        req = Requirement(text)
        assert not any(s.operator == "==" for s in req.specifier), f"{text}: an exact pin in pyproject.toml"
        pin = pins.get(req.name.lower())
        assert pin is not None, f"{req.name} has no pin in constraints.txt"
        (spec,) = pin.specifier
        assert spec.operator == "==" and req.specifier.contains(spec.version, prereleases=True), (text, str(pin))


@pytest.mark.slow
def test_install_into_an_env_that_pins_an_older_numpy_resolves(tmp_path: Path) -> None:
    """The issue's failing case: ``pip install . numpy==2.3.5`` (an older numpy, as an existing
    Isaac Lab / CUDA environment pins) must resolve. pip's resolver runs for real (--dry-run:
    nothing is installed), against the package indexes pip is configured with (the ones .ci/run installs from)."""
    report = tmp_path / "report.json"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--quiet",
                           "--report", str(report), str(ROOT), "numpy==2.3.5", "torch==2.13.0"],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    chosen = {i["metadata"]["name"].lower(): i["metadata"]["version"] for i in json.loads(report.read_text())["install"]}
    assert chosen["numpy"] == "2.3.5" and ("crrl-mj" in chosen or "crrl_mj" in chosen)
