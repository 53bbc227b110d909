"""Run folders under concurrency: processes started together never share a folder, the seed is
in the folder name, a requeued scheduler job continues the folder it claimed by itself."""

from __future__ import annotations

import json
import multiprocessing as mp
from dataclasses import asdict
from pathlib import Path

import pytest

from crrl_mj.cli import CLAIM_FILE, claimed_dirs, fresh_dir, job_identity


def _race(base: str, barrier, queue) -> None:
    barrier.wait()
    queue.put(str(fresh_dir(base)))


def test_concurrent_starts_never_share_a_folder(tmp_path):
    """Eight processes released together on the same path (a SLURM array's tasks) each get
    their own folder: the old check let all of them into an existing empty folder."""
    base = tmp_path / "runs" / "tjunction" / "seed_0"
    base.mkdir(parents=True)  # the case that broke: an empty folder already there
    ctx = mp.get_context("fork")
    n = 8
    barrier, queue = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=_race, args=(str(base), barrier, queue)) for _ in range(n)]
    for p in procs:
        p.start()
    got = [queue.get(timeout=60) for _ in range(n)]
    for p in procs:
        p.join(timeout=60)
    assert len(set(got)) == n
    assert set(got) == {str(base)} | {f"{base}_{k}" for k in range(1, n)}
    for folder in got:  # each holds exactly one claim, naming a different process
        assert sorted(p.name for p in Path(folder).iterdir()) == [CLAIM_FILE]
    pids = {json.loads((Path(f) / CLAIM_FILE).read_text())["pid"] for f in got}
    assert len(pids) == n


def test_fresh_dir_skips_folders_with_content_and_claimed_ones(tmp_path):
    mine = tmp_path / "x"
    mine.mkdir()
    (mine / "notes.txt").write_text("a user's file")
    assert fresh_dir(mine) == tmp_path / "x_1"
    assert fresh_dir(mine) == tmp_path / "x_2"
    assert (mine / "notes.txt").read_text() == "a user's file"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert fresh_dir(empty) == empty  # an empty folder someone made for the run is used


def test_job_identity_from_the_scheduler_environment():
    assert job_identity({}) == ""
    assert job_identity({"SLURM_JOB_ID": "77"}) == "SLURM_JOB_ID=77"
    array = {"SLURM_JOB_ID": "78", "SLURM_ARRAY_JOB_ID": "70", "SLURM_ARRAY_TASK_ID": "3"}
    assert job_identity(array) == "SLURM_ARRAY_JOB_ID=70:SLURM_ARRAY_TASK_ID=3"
    assert job_identity({"CRRL_JOB_ID": "my-batch-7"}) == "CRRL_JOB_ID=my-batch-7"


def _compose(*args):
    from crrl_mj.train.__main__ import compose

    return compose(["task=straight", "preset=smoke", *args])


def _started(folder: Path, cfg) -> None:
    """What the pipeline writes first into a run folder."""
    (folder / "config.json").write_text(json.dumps({"config": asdict(cfg)}, default=list))


def test_seed_in_the_folder_name_and_a_requeued_job_continues_its_own_folder(tmp_path, monkeypatch):
    from crrl_mj.train.__main__ import run_folder

    for var in ("SLURM_JOB_ID", "SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID", "CRRL_JOB_ID", "SUBMITIT_LOCAL_JOB_ID"):
        monkeypatch.delenv(var, raising=False)
    cfg = _compose(f"out={tmp_path}", "seed=3")
    monkeypatch.setenv("SLURM_JOB_ID", "4242")
    first = run_folder(cfg)
    assert first == tmp_path / "straight" / "seed_3"
    _started(first, cfg)
    assert run_folder(cfg) == first  # requeued: same job id, same config -> same folder
    assert claimed_dirs(tmp_path / "straight" / "seed_3", "SLURM_JOB_ID=4242") == [first]
    other = _compose(f"out={tmp_path}", "seed=3", "lr=0.0003")
    assert run_folder(other) == tmp_path / "straight" / "seed_3_1"  # another config: fresh
    monkeypatch.setenv("SLURM_JOB_ID", "4243")
    assert run_folder(cfg) == tmp_path / "straight" / "seed_3_2"  # another job: fresh
    monkeypatch.delenv("SLURM_JOB_ID")
    assert run_folder(cfg) == tmp_path / "straight" / "seed_3_3"  # no scheduler: always fresh


def test_a_requeued_job_with_a_damaged_checkpoint_is_refused_not_restarted(tmp_path, monkeypatch):
    from crrl_mj.train.__main__ import main, run_folder

    monkeypatch.setenv("SLURM_JOB_ID", "99")
    cfg = _compose(f"out={tmp_path}")
    folder = run_folder(cfg)
    _started(folder, cfg)
    (folder / "checkpoints").mkdir()
    (folder / "checkpoints" / "last.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot resume"):
        run_folder(cfg)
    assert main(["task=straight", "preset=smoke", f"out={tmp_path}"]) == 1


def test_summary_json_adds_a_resumed_session_s_stage_times(tmp_path):
    """``summary.json`` keeps each start's stage times and their total over the starts of a
    resumed run (what the paper experiment's report quotes as a run's cost)."""
    from crrl_mj.train.config import TrainConfig
    from crrl_mj.train.pipeline import Pipeline

    first = Pipeline(TrainConfig(), tmp_path, progress=False)
    first.times = {"collect": 5.0, "fit": 2.0, "train": 30.0}
    first.summary = {"train": {"reward_last_v2": 500.0, "checkpoint": "c.pt", "curve": [1, 2]}}
    first._write_summary_json()
    data = json.loads((tmp_path / "summary.json").read_text())
    assert data["train"] == {"reward_last_v2": 500.0, "checkpoint": "c.pt"}  # scalars kept, lists left out
    second = Pipeline(TrainConfig(), tmp_path, progress=False)
    second.times = {"train": 12.5}
    second._write_summary_json()
    data = json.loads((tmp_path / "summary.json").read_text())
    assert data["stage_seconds"] == {"train": 12.5}
    assert data["stage_seconds_total"] == {"collect": 5.0, "fit": 2.0, "train": 42.5}


def _hold_lock(folder: str, ready, release) -> None:
    from crrl_mj.cli import lock_run_dir

    assert lock_run_dir(folder)
    ready.set()
    release.wait(60)


def _holding(folder: Path):
    """A process (forked) that holds ``folder``'s run lock until the returned event is set."""
    ctx = mp.get_context("fork")
    ready, release = ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_hold_lock, args=(str(folder), ready, release))
    proc.start()
    assert ready.wait(30)
    return proc, release


def test_a_second_resume_of_a_running_folder_is_refused(tmp_path, capsys):
    from crrl_mj.train.__main__ import main

    cfg = _compose(f"out={tmp_path}")
    folder = tmp_path / "run"
    folder.mkdir()
    _started(folder, cfg)
    proc, release = _holding(folder)
    try:
        assert main([f"resume={folder}"]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "in use by another process" in err[0] and str(proc.pid) in err[0], err
    finally:
        release.set()
        proc.join(30)
    from crrl_mj.cli import lock_run_dir, unlock_run_dir

    assert lock_run_dir(folder)  # the lock went with its process
    unlock_run_dir(folder)


def test_two_starts_with_one_job_id_get_two_folders(tmp_path, monkeypatch):
    """Two processes of one scheduler job (same id, same config): the folder the first one
    runs in is locked, so the second gets its own instead of sharing it."""
    from crrl_mj.train.__main__ import run_folder

    monkeypatch.setenv("CRRL_JOB_ID", "shared-7")
    cfg = _compose(f"out={tmp_path}")
    first = fresh_dir(tmp_path / "straight" / "seed_0")  # claimed by this job id, as a first start does
    proc, release = _holding(first)
    try:
        second = run_folder(cfg)
    finally:
        release.set()
        proc.join(30)
    assert second != first and second.parent == first.parent


@pytest.mark.parametrize(("arg", "message"), [
    ("lr=inf", "lr=inf must be > 0, finite"), ("lr=nan", "lr=nan must be > 0"), ("lr=-1", "lr=-1.0 must be > 0"),
    ("worlds=100000", "worlds=100000 must be >= 1 and <= 256"), ("episodes=0", "episodes=0 must be >= 1"),
    ("max_steps=10000000", "max_steps=10000000 must be >= 1 and <= 100000"), ("out=", "out= must not be empty"),
    ("reward_scale=inf", "reward_scale=inf must be > 0"), ("collect_noise=nan", "collect_noise=nan must be"),
])
def test_numeric_bounds_and_empty_out_are_one_line_errors(arg, message, tmp_path):
    from crrl_mj.train.__main__ import compose

    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        compose(["task=straight", f"out={tmp_path}", arg] if not arg.startswith("out=") else ["task=straight", arg])


@pytest.mark.slow
@pytest.mark.parametrize("signum", [2, 15], ids=["SIGINT", "SIGTERM"])
def test_a_signal_before_training_with_in_process_worlds_stops_in_one_line_and_resumes(signum, tmp_path):
    """vectorization=sync, one world: SIGINT / SIGTERM during the collect stage (worlds in the
    main process) stop the run with exit 130 / 143 and one line naming the resume; the resume
    finishes the run."""
    import signal
    import subprocess
    import sys
    import time

    args = [sys.executable, "-m", "crrl_mj.train", "task=straight", "preset=smoke", "vectorization=sync", "worlds=1",
            f"out={tmp_path}", "progress=false"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    folder = tmp_path / "straight" / "seed_0"
    deadline = time.time() + 240
    while not (folder / "logs").is_dir() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.5)  # the collect stage has started
    time.sleep(2.0)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=300)
    lines = err.strip().splitlines()
    assert proc.returncode == {signal.SIGINT: 130, signal.SIGTERM: 143}[signum], err[-2000:]
    assert len(lines) == 1 and f"resume={folder}" in lines[0], err[-2000:]
    again = subprocess.run([sys.executable, "-m", "crrl_mj.train", f"resume={folder}"], capture_output=True,
                           text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    assert (folder / "summary.md").is_file()
