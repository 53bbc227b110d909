"""The viewer-free rollout command: bad input exits 1 writing nothing; a run round-trips MCAP."""

import subprocess
import sys

import pytest

from crrl_mj.telemetry.reader import episode_table, summarize


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "crrl_mj.envs.rollout", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


@pytest.mark.parametrize(("args", "message"), [
    (["task=highway"], "straight, roundabout, tjunction"),
    (["taks=straight"], "unknown option 'taks'"),
    (["episodes=abc"], "expected int"),
    (["episodes=-1"], "episodes=-1 must be >= 1"),
    (["video=true", "camera=false"], "video=true needs camera=true"),
])
def test_bad_input_exits_1_and_writes_nothing(tmp_path, args, message):
    out = tmp_path / "out"
    r = run(*args, f"out={out}")
    assert r.returncode == 1
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_help_lists_every_option():
    r = run("--help")
    assert r.returncode == 0
    for key in ("task=", "episodes=", "steps=", "seed=", "out=", "camera=", "video=", "perturb="):
        assert key in r.stdout


@pytest.mark.slow
def test_rollout_writes_an_mcap_that_the_inspector_reads_and_never_overwrites(tmp_path):
    out = tmp_path / "ro"
    args = ["task=straight", "episodes=2", "steps=15", "npcs=2", "pedestrians=1", f"out={out}"]
    r = run(*args)
    assert r.returncode == 0, r.stderr
    s = summarize(out / "rollout.mcap")
    assert s.episodes == [0, 1]
    assert s.channels["/v1/segmentation"].message_count == s.channels["/v1/telemetry"].message_count
    df = episode_table(out / "rollout.mcap", episode=1, vehicle="v2")
    assert len(df) == 16 and df["speed_kmh"].iloc[-1] > 1.0  # reset step + 15 steps, moving
    r = subprocess.run([sys.executable, "-m", "crrl_mj.telemetry", "inspect", str(out / "rollout.mcap")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "/v2/telemetry" in r.stdout
    # running again keeps the first run and writes a fresh folder
    assert run(*args[:-1], "episodes=1", f"out={out}").returncode == 0
    assert (out / "rollout.mcap").exists() and (tmp_path / "ro_1" / "rollout.mcap").exists()
