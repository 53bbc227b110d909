"""Every process that renders imports triton's stack (``tensordict`` -> ``torch._dynamo``) before
its first frame: with the CUDA build of torch, importing triton after Mesa's llvmpipe has
rendered crashes the process. CI has the CPU build, so these tests check the import order
itself, in fresh processes, at the moment the first GL context is made; and a world process
that dies is reported with how it ended."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

import pytest

#: run in a fresh interpreter: ENTRY, then the order in which modules were first imported
#: (``sys.modules`` keeps it): the EGL display is initialised when dm_control's EGL renderer or
#: MuJoCo's EGL module is imported (dm_control's at import time), which is what must come after
#: triton's stack
_PROBE = textwrap.dedent("""
    import json, sys, importlib.util
    ENTRY
    order = list(sys.modules)
    gl = [order.index(m) for m in ("dm_control._render.pyopengl.egl_renderer", "mujoco.egl") if m in order]
    first_gl = min(gl) if gl else None
    def before(m):
        return m in order and first_gl is not None and order.index(m) < first_gl
    seen = {"gl": first_gl is not None, "torch._dynamo": before("torch._dynamo"), "tensordict": before("tensordict"),
            "triton": before("triton") or importlib.util.find_spec("triton") is None}
    print("SEEN=" + json.dumps(seen))
""")

_ENTRIES = {
    # a world group worker (worlds_per_process >= 2): the encoder is imported after the worlds
    "world_group": """
from crrl_mj.train.world_group import _make_group
kw = dict(scenario="straight", num_npcs=1, num_pedestrians=0, seed=0, max_steps=5, latent_encoder=ENCODER)
env = _make_group([kw, dict(kw, seed=1)], 0)
env.reset(seed=[0, 1])
env.close()
""",
    # a world worker of vectorization=async / sync, and a Ray actor's worlds
    "world": """
from crrl_mj.train.vecenv import _make_world
env = _make_world(dict(scenario="straight", num_npcs=1, num_pedestrians=0, seed=0, max_steps=5))
env.reset(seed=0)
env.close()
""",
    # an evaluation worker: its initializer runs before any task builds a world
    "eval_worker": """
import queue
from crrl_mj.eval.runner import _init_worker
_init_worker(queue.Queue())
from crrl_mj.train.gym_env import DrivingGymEnv
env = DrivingGymEnv("straight", num_npcs=1, num_pedestrians=0, seed=0, max_steps=5)
env.reset(seed=0)
env.close()
""",
}


@pytest.mark.parametrize("entry", sorted(_ENTRIES))
def test_triton_stack_is_imported_before_the_first_render(entry, encoder_file):
    code = _PROBE.replace("ENTRY", _ENTRIES[entry].replace("ENCODER", repr(str(encoder_file))))
    env = dict(os.environ, MUJOCO_GL="egl")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("SEEN=")][-1]
    seen = json.loads(line.removeprefix("SEEN="))
    assert seen["gl"], "no EGL module was imported: the probe did not render"
    assert seen["torch._dynamo"], f"{entry}: torch._dynamo imported after the first render"
    assert seen["tensordict"], f"{entry}: tensordict imported after the first render"
    assert seen["triton"], f"{entry}: triton (installed) imported after the first render"


def test_a_world_process_that_dies_is_reported_with_its_signal(encoder_file):
    import torch

    from crrl_mj.train.policy import ObservationEncoder
    from crrl_mj.train.vecenv import DrivingVecEnv

    env = DrivingVecEnv(["straight", "straight"], encoder=ObservationEncoder(str(encoder_file)), seed=0, max_steps=5,
                        rollout_steps=5, env_kwargs={"num_npcs": 1, "num_pedestrians": 0}, vectorization="async")
    try:
        os.kill(env.vec.processes[1].pid, signal.SIGSEGV)
        env.vec.processes[1].join(timeout=30)
        with pytest.raises(ChildProcessError) as info:  # an OSError: the CLIs print it as one line
            for _ in range(3):
                env.step(torch.zeros(2, 2))
        message = str(info.value)
        assert "\n" not in message and "SIGSEGV" in message and "worker 1" in message, message
    finally:
        try:
            env.close()
        except Exception:  # noqa: BLE001 - the vector env is broken on purpose
            pass


def test_describe_exit_names_the_signal():
    from crrl_mj.train.worker import describe_exit

    assert describe_exit(-11) == "killed by signal SIGSEGV (exit code -11)"
    assert describe_exit(1) == "exit code 1"
    assert describe_exit(None) == "still running"


def test_worlds_in_the_main_process_keep_its_signal_handlers():
    """vectorization=sync builds its worlds in the main process: SIGINT / SIGTERM must still
    reach the run's handlers there (a world worker process ignores them instead)."""
    from crrl_mj.train.vecenv import _make_world

    handler = lambda signum, frame: None  # noqa: E731
    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        env = _make_world(dict(scenario="straight", num_npcs=1, num_pedestrians=0, camera=False, seed=0, max_steps=5),
                          main_process=True)
        env.close()
        assert signal.getsignal(signal.SIGINT) is handler and signal.getsignal(signal.SIGTERM) is handler
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
