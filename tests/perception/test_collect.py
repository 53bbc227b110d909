"""Frame collection CLI: file contents, episode ids, refusing to overwrite, bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import crrl_mj.envs as envs
from crrl_mj.cli import run_cli
from crrl_mj.perception import collect as collect_mod
from crrl_mj.perception.collect import FIELDS, main
from crrl_mj.semantics import NUM_CLASSES, PALETTE

TINY = ["npcs=2", "pedestrians=0", "obstacle_every=0", "progress=false"]


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """2 episodes (straight, tjunction) of 12 steps, every 3rd step kept: 16 frames."""
    out = tmp_path_factory.mktemp("collect") / "frames.npz"
    argv = [
        f"out={out}",
        "episodes=2",
        "steps=12",
        "every=3",
        "seed=4",
        "perturb=0.3",
        "scenarios=straight,tjunction",
        *TINY,
    ]
    assert run_cli(main, argv) == 0
    with np.load(out, allow_pickle=False) as data:
        return out, {k: data[k] for k in data.files}


def test_file_has_consistent_fields_and_shapes(collected):
    _, d = collected
    n = 2 * 4 * 2  # episodes x kept steps (0, 3, 6, 9) x egos
    assert set(FIELDS) <= set(d)
    assert d["classes"].shape == (n, 80, 160) and d["classes"].dtype == np.uint8
    assert int(d["classes"].max()) < NUM_CLASSES
    assert d["nav"].shape == (n, 5) and d["nav"].dtype == np.float32
    for key in ("expert_action", "executed_action"):
        assert d[key].shape == (n, 2) and d[key].dtype == np.float32
        assert np.all(np.abs(d[key]) <= 1.0)
    for key in ("episode", "scenario", "vehicle", "step", "perturbed", "world_seed"):
        assert d[key].shape == (n,)
    assert d["perturbed"].dtype == bool
    # executed == expert exactly where no perturbation ran
    clean = ~d["perturbed"]
    np.testing.assert_array_equal(d["executed_action"][clean], d["expert_action"][clean])
    assert np.all((d["perturbation"] >= 0) == d["perturbed"])
    config = json.loads(str(d["config"]))
    assert config["every"] == 3 and config["seed"] == 4 and "collect" in config["command"]


def test_episode_ids_are_unique_per_episode_and_scenario(collected):
    _, d = collected
    names = [str(s) for s in d["scenario_names"]]
    assert tuple(names) == envs.ALL_SCENARIOS
    assert sorted(np.unique(d["episode"])) == [0, 1]
    for ep in (0, 1):
        m = d["episode"] == ep
        assert len(np.unique(d["scenario"][m])) == 1  # one scenario and world per episode
        assert len(np.unique(d["world_seed"][m])) == 1
        for v in (0, 1):  # both egos at the same kept steps
            np.testing.assert_array_equal(d["step"][m & (d["vehicle"] == v)], [0, 3, 6, 9])
    assert names[d["scenario"][d["episode"] == 0][0]] == "straight"
    assert names[d["scenario"][d["episode"] == 1][0]] == "tjunction"
    assert list(np.unique(d["world_seed"])) == [4, 5]  # seed + episode slot


def test_frames_are_what_the_env_shows(collected):
    """The first frame of episode 0 equals the env's own ``v1/segmentation`` after reset."""
    _, d = collected
    env = envs.load("straight", seed=4, num_npcs=2, num_pedestrians=0)
    try:
        obs = env.reset().observation
    finally:
        env.close()
    first = (d["episode"] == 0) & (d["step"] == 0)
    v1, v2 = (
        np.flatnonzero(first & (d["vehicle"] == 0))[0],
        np.flatnonzero(first & (d["vehicle"] == 1))[0],
    )
    np.testing.assert_array_equal(PALETTE[d["classes"][v1]], obs["v1/segmentation"])
    np.testing.assert_array_equal(PALETTE[d["classes"][v2]], obs["v2/segmentation"])
    np.testing.assert_allclose(d["nav"][v1], obs["v1/nav"], rtol=1e-6)


def test_train_vae_reads_a_collected_file(collected):
    from crrl_mj.perception.train_vae import load_frames

    path, d = collected
    frames, episodes = load_frames(path)
    assert frames.shape == (len(d["classes"]), 80, 160, 3) and frames.dtype == np.uint8
    np.testing.assert_array_equal(frames, PALETTE[d["classes"]])
    np.testing.assert_array_equal(episodes, d["episode"])


def test_refuses_to_overwrite_unless_asked(tmp_path, capsys):
    out = tmp_path / "frames.npz"
    out.write_bytes(b"precious")
    argv = [f"out={out}", "episodes=1", "steps=2", "every=1", "scenarios=straight", *TINY]
    assert run_cli(main, argv) == 1
    assert "already exists" in capsys.readouterr().err
    assert out.read_bytes() == b"precious"
    assert run_cli(main, [*argv, "overwrite=true"]) == 0
    with np.load(out) as data:
        assert data["classes"].shape == (4, 80, 160)  # 2 steps x 2 egos
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames.npz"]  # no temp files left


@pytest.mark.parametrize(
    "args, message",
    [
        (["bogus=1"], "unknown option 'bogus'"),
        (["episodes=abc"], "expected int"),
        (["every=0"], "every=0 must be >= 1"),
        (["perturb=1.5"], "perturb=1.5 must be in [0, 1]"),
        (["scenarios=straight,moon"], "straight, roundabout, tjunction"),
        (["kinds=fly"], "steer, stop, reverse, drift, chase"),
        (["respawn_on=crash"], "collision, lane, stall, overspeed"),
        (["overwrite=perhaps"], "expected a boolean"),
        (["steps=3", "every=5"], "no frame would be kept"),
        (["out={tmp}/frames.txt"], "must end in .npz"),
        (["out="], "missing required key out"),
    ],
)
def test_bad_input_exits_1_and_writes_nothing(args, message, tmp_path, capsys):
    argv = [f"out={tmp_path}/frames.npz", "episodes=1", "steps=4"]
    argv += [a.format(tmp=tmp_path) for a in args]
    assert run_cli(main, argv) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert list(tmp_path.iterdir()) == []


def test_module_cli_exit_status_and_help(tmp_path):
    cmd = [sys.executable, "-m", "crrl_mj.perception.collect"]
    bad = subprocess.run(
        [*cmd, f"out={tmp_path}/f.npz", "episodes=-1"], capture_output=True, text=True, timeout=60
    )
    assert bad.returncode == 1 and "episodes=-1 must be >= 1" in bad.stderr
    assert list(tmp_path.iterdir()) == []
    ok = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0
    for key in (
        "out=",
        "episodes=",
        "steps=",
        "every=",
        "seed=",
        "perturb=",
        "scenarios=",
        "overwrite=",
    ):
        assert key in ok.stdout


def test_failed_write_leaves_no_file(tmp_path, monkeypatch):
    def broken(f, **arrays):
        f.write(b"half a file")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(collect_mod.np, "savez_compressed", broken)
    out = tmp_path / "frames.npz"
    with pytest.raises(OSError, match="No space"):
        collect_mod.write_npz_atomic(out, {"a": np.zeros(3)})
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------- obstacle labels


def test_obstacles_in_view_sees_what_is_ahead_and_not_what_is_behind():
    from crrl_mj.perception.collect import obstacles_in_view

    env = envs.load("straight", seed=0, camera=False, num_npcs=1, num_pedestrians=1)
    try:
        env.reset()
        physics, task = env.physics, env.task
        cams = tuple(c.camera_id for c in physics.fleet.cars)
        xy = physics.ego_positions()[0, :2]
        yaw = float(physics.ego_yaws()[0])
        fwd = np.array([np.cos(yaw), np.sin(yaw)])
        left = np.array([-fwd[1], fwd[0]])
        task.traffic.active[:] = True
        task.traffic.xy[0] = xy + 12.0 * fwd  # 12 m ahead of the car's centre
        task.traffic.ped_xy[0] = xy - 8.0 * fwd  # behind the car
        static = np.array([xy + 20.0 * fwd + 3.0 * left, xy + 5.0 * fwd + 30.0 * left])
        got = obstacles_in_view(physics, task, cams, static)[0]
        cam_xy = np.asarray(physics.data.cam_xpos[cams[0]])[:2]
        assert got[0] == pytest.approx(np.linalg.norm(task.traffic.xy[0] - cam_xy), abs=1e-6)
        assert 9.5 < got[0] < 10.5  # the camera sits 2 m ahead of the centre
        assert got[1] == np.inf  # the pedestrian behind is not in view
        # the prop 3 m to the side at 20 m is in the 125 deg view, the one 30 m abeam is not
        assert got[2] == pytest.approx(np.linalg.norm(static[0] - cam_xy), abs=1e-6)
        task.traffic.ped_xy[0] = xy + 7.0 * fwd
        assert obstacles_in_view(physics, task, cams, static)[0, 1] == pytest.approx(5.0, abs=0.3)
    finally:
        env.close()


def test_obstacle_rule_adds_frames_with_obstacles_close_ahead(tmp_path):
    out = tmp_path / "frames.npz"
    argv = [
        f"out={out}",
        "episodes=1",
        "steps=40",
        "every=20",
        "obstacle_every=4",
        "scenarios=roundabout",
        "npcs=30",
        "pedestrians=20",
        "progress=false",
    ]
    assert run_cli(main, argv) == 0
    with np.load(out) as d:
        extra, ahead = (
            d["obstacle_frame"],
            np.column_stack([d["ahead_vehicle_m"], d["ahead_pedestrian_m"], d["ahead_static_m"]]),
        )
        steps = d["step"]
    assert np.all(steps[~extra] % 20 == 0) and np.all(steps[extra] % 4 == 0)
    assert extra.sum() > 0
    # an extra step was kept because either ego saw an obstacle 5-30 m ahead
    close = ((ahead >= 5.0) & (ahead <= 30.0)).any(axis=1)
    for s in np.unique(steps[extra]):
        assert close[steps == s].any()


def test_static_rule_keeps_only_the_cameras_that_see_a_prop(tmp_path):
    out = tmp_path / "frames.npz"
    argv = [
        f"out={out}",
        "episodes=3",
        "steps=150",
        "every=150",
        "obstacle_every=0",
        "static_every=3",
        "npcs=2",
        "pedestrians=0",
        "progress=false",
    ]
    assert run_cli(main, argv) == 0
    with np.load(out) as d:
        extra, static_m, steps = d["obstacle_frame"], d["ahead_static_m"], d["step"]
    assert np.all(steps[~extra] == 0)
    assert extra.sum() > 0 and np.all(steps[extra] % 3 == 0)
    # every extra frame is one whose own camera has a prop 5-30 m ahead
    assert np.all((static_m[extra] >= 5.0) & (static_m[extra] <= 30.0))


def test_static_rule_rejects_a_negative_period(tmp_path, capsys):
    assert run_cli(main, [f"out={tmp_path / 'f.npz'}", "static_every=-1"]) == 1
    assert "static_every=-1 must be >= 0" in capsys.readouterr().err
