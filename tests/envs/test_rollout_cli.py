"""The viewer-free rollout command: bad input exits 1 writing nothing; a run round-trips MCAP."""

import json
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
    (["video=true", "camera=false"], "video=true view=segmentation needs camera=true"),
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


def test_rollout_of_the_shipped_driver_writes_a_real_time_video(tmp_path):
    import imageio.v2 as imageio

    from crrl_mj.train import artifacts

    out = tmp_path / "video_run"
    r = subprocess.run([sys.executable, "-m", "crrl_mj.envs.rollout", "task=straight", "steps=20", "npcs=2",
                        "pedestrians=1", "video=true", "view=both", f"policy={artifacts.shipped_driver_path()}",
                        f"out={out}"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    reader = imageio.get_reader(out / "episode_0.mp4")
    assert reader.get_meta_data()["fps"] == 20  # the control rate: one video second = one driving second
    assert reader.count_frames() == 21  # reset frame + 20 steps
    assert reader.get_data(0).shape == (400, 640, 3)  # chase cameras above, segmentation below
    reader.close()
    # the driver drove: both egos covered ground in the one simulated second
    summary = json.loads((out / "summary.json").read_text())[0]
    assert summary["v1_distance_m"] > 0.5 and summary["v2_distance_m"] > 0.5
    gif_out = tmp_path / "gif_run"
    r = subprocess.run([sys.executable, "-m", "crrl_mj.envs.rollout", "task=straight", "steps=10", "npcs=0",
                        "pedestrians=0", "video=true", "video_format=gif", f"out={gif_out}"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    from PIL import Image

    with Image.open(gif_out / "episode_0.gif") as gif:
        assert gif.info["duration"] == 100  # ms per frame (every second control step): real time


def test_rollout_video_options_are_one_line_errors(tmp_path):
    for bad, needle in (("view=fisheye", "view='fisheye'"), ("policy=missing.pt", "policy='missing.pt'")):
        r = subprocess.run([sys.executable, "-m", "crrl_mj.envs.rollout", bad, f"out={tmp_path / 'x'}"],
                           capture_output=True, text=True)
        assert r.returncode == 1 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "x").exists()
