"""``python -m crrl_mj.telemetry``: output and exit codes, run as a user would (subprocess)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from telemetry_fakes import METADATA, FakeDrivingEnv, chunk_data_offsets, flip_byte

from crrl_mj.telemetry import TelemetryWrapper
from crrl_mj.telemetry.cli import main


def _cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "crrl_mj.telemetry", *map(str, args)],
        capture_output=True, text=True, timeout=60,
    )


@pytest.fixture()
def rollout(tmp_path: Path) -> Path:
    path = tmp_path / "rollout.mcap"
    with TelemetryWrapper(FakeDrivingEnv(episode_len=4), path, METADATA, chunk_size=8192) as env:
        for _ in range(2):
            env.reset()
            for _ in range(4):
                env.step(np.zeros((2, 2)))
    return path


def test_inspect(rollout: Path) -> None:
    proc = _cli("inspect", rollout)
    assert proc.returncode == 0 and proc.stderr == ""
    out = proc.stdout
    assert "CUT SHORT" not in out
    assert "episodes: 2 (0-1)" in out and "episode 1: 5 steps" in out
    assert "duration: " in out and "scenario: straight" in out and "seed: 7" in out
    for topic in ("/v1/telemetry", "/v2/segmentation", "/v1/pose", "/scene", "/v2/reward"):
        assert topic in out
    assert "foxglove.RawImage" in out and "crrl_mj.Telemetry (json)" in out


def test_inspect_json(rollout: Path) -> None:
    import json

    data = json.loads(_cli("inspect", rollout, "--json").stdout)
    assert data["episodes"] == [0, 1] and data["channels"]["/v1/telemetry"]["messages"] == 10


def test_export_round_trips_to_csv(rollout: Path, tmp_path: Path) -> None:
    out = tmp_path / "ep.csv"
    proc = _cli("export", rollout, "--episode", "1", "--out", out)
    assert proc.returncode == 0, proc.stderr
    table = pd.read_csv(out)
    assert len(table) == 10 and set(table["vehicle"]) == {"v1", "v2"}
    assert (table["episode"] == 1).all() and table["step"].tolist() == [s for s in range(5) for _ in "ab"]
    assert {"position_x", "action_throttle", "collision_with"} <= set(table.columns)

    only_v1 = tmp_path / "v1.csv"
    assert _cli("export", rollout, "--episode", "0", "--vehicle", "v1", "--out", only_v1).returncode == 0
    assert set(pd.read_csv(only_v1)["vehicle"]) == {"v1"}


def test_export_errors(rollout: Path, tmp_path: Path) -> None:
    out = tmp_path / "ep.csv"
    proc = _cli("export", rollout, "--episode", "7", "--out", out)
    assert proc.returncode == 1 and "available: 0-1" in proc.stderr and not out.exists()
    assert len(proc.stderr.strip().splitlines()) == 1

    out.write_text("precious")
    proc = _cli("export", rollout, "--episode", "0", "--out", out)
    assert proc.returncode == 1 and "--force" in proc.stderr and out.read_text() == "precious"
    assert _cli("export", rollout, "--episode", "0", "--out", out, "--force").returncode == 0
    assert out.read_text().startswith("episode,step,vehicle")


@pytest.mark.parametrize("kind", ["missing", "empty", "not-mcap", "bit-flip"])
def test_unreadable_file_exits_1_with_one_line(rollout: Path, tmp_path: Path, kind: str) -> None:
    path = tmp_path / "bad.mcap"
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "not-mcap":
        path.write_text("a,b,c\n1,2,3\n")
    elif kind == "bit-flip":
        path.write_bytes(rollout.read_bytes())
        offset, length = chunk_data_offsets(path)[0]
        flip_byte(path, offset + length // 3)
    for args in (("inspect", path), ("export", path, "--episode", "0", "--out", tmp_path / "o.csv")):
        proc = _cli(*args)
        assert proc.returncode == 1
        if kind == "bit-flip" and args[0] == "inspect":  # reports what it recovered, as damaged
            assert "DAMAGED" in proc.stdout and "recovered" in proc.stderr
        else:
            assert proc.stdout == ""
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: {path}")
    assert not (tmp_path / "o.csv").exists()


def test_help_and_usage_errors(capsys: pytest.CaptureFixture[str]) -> None:
    proc = _cli("--help")
    assert proc.returncode == 0 and "inspect" in proc.stdout and "export" in proc.stdout
    assert "--force" in _cli("export", "--help").stdout
    with pytest.raises(SystemExit) as info:
        main(["export", "x.mcap"])  # --episode and --out are required
    assert info.value.code == 1


def test_export_never_overwrites_its_own_input(rollout: Path) -> None:
    before = rollout.read_bytes()
    for out in (rollout, rollout.parent / "." / rollout.name):
        proc = _cli("export", rollout, "--episode", "0", "--out", out, "--force")
        assert proc.returncode == 1 and "is the input" in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1
    assert rollout.read_bytes() == before


def test_failed_export_leaves_no_partial_file(rollout: Path, tmp_path: Path, monkeypatch, capsys) -> None:
    import errno

    import pandas

    out = tmp_path / "csv" / "ep.csv"

    def full_disk(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pandas.DataFrame, "to_csv", full_disk)
    assert main(["export", str(rollout), "--episode", "0", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out) in err[0] and "No space left" in err[0]
    assert list(out.parent.iterdir()) == []  # no .partial, no temp file, no CSV


def test_argument_errors_are_one_line(rollout: Path) -> None:
    for args in (("export", rollout, "--episode", "x", "--out", "o.csv"), ("inspect",), ("frobnicate",)):
        proc = _cli(*args)
        assert proc.returncode == 1 and "Traceback" not in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_inspect_from_summary_equals_verify(rollout: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`inspect` answers from the summary section; `--verify` decodes every message; the user
    sees the same report either way (and a damaged file is caught by both: see above)."""
    assert main(["inspect", str(rollout), "--json"]) == 0
    fast = capsys.readouterr().out
    assert main(["inspect", str(rollout), "--json", "--verify"]) == 0
    assert capsys.readouterr().out == fast


def test_key_value_options_like_every_other_cli(rollout: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "ep1.csv"
    assert main(["export", str(rollout), "episode=1", f"out={out}", "vehicle=v2"]) == 0
    table = pd.read_csv(out)
    assert set(table["vehicle"]) == {"v2"} and set(table["episode"]) == {1}
    assert main(["export", str(rollout), "episode=1", f"out={out}"]) == 1  # exists: no overwrite
    assert main(["export", str(rollout), "episode=1", f"out={out}", "force=true"]) == 0
    assert main(["inspect", str(rollout), "verify=maybe"]) == 1
    assert capsys.readouterr().err.strip().splitlines()[-1] == "error: 'verify=maybe': verify takes true or false"
