"""The command lines hide third-party deprecation notices and nothing else."""

from __future__ import annotations

import os
import subprocess
import sys

CODE = """
import warnings
from crrl_mj.cli import quiet_library_warnings
quiet_library_warnings()
warnings.warn_explicit("pgmpy api churn", FutureWarning, "pgmpy/estimators/__init__.py", 4,
                       module="pgmpy.estimators")
warnings.warn_explicit("torch api churn", DeprecationWarning, "torch/ao/q.py", 9, module="torch.ao.q")
warnings.warn_explicit("ours", FutureWarning, "crrl_mj/x.py", 1, module="crrl_mj.x")
warnings.warn_explicit("a real problem", UserWarning, "pgmpy/models.py", 2, module="pgmpy.models")
"""


def _stderr(extra_env: dict[str, str] | None = None, flags: tuple[str, ...] = ()) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONWARNINGS", "CRRL_MJ_LIBRARY_WARNINGS")}
    env.update(extra_env or {})
    proc = subprocess.run([sys.executable, *flags, "-c", CODE], capture_output=True, text=True,
                          env=env, timeout=60, check=True)
    return proc.stderr


def test_entry_points_hide_library_deprecations_only() -> None:
    err = _stderr()
    assert "api churn" not in err
    assert "ours" in err and "a real problem" in err


def test_python_w_or_the_env_variable_bring_them_back() -> None:
    assert "pgmpy api churn" in _stderr(flags=("-W", "default"))
    assert "pgmpy api churn" in _stderr({"CRRL_MJ_LIBRARY_WARNINGS": "1"})
