"""crrl_mj: causal-guided PPO with a rule-based recovery module, on MuJoCo + dm-control.

Importing the package selects headless EGL rendering for MuJoCo unless the user has
already chosen a backend (``MUJOCO_GL``); this has to happen before ``mujoco`` is first
imported, which is why it lives here. OSMesa is not available on the target machines.

It also sets ``OMP_WAIT_POLICY=PASSIVE`` (unless set): our processes share few cores with
simulator workers, and OpenMP threads that spin after every torch op starve them (measured on
2 cores next to another torch job: a 4-frame encoder call took 120 ms spinning, 11 ms passive).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"


def _register() -> None:
    # Gymnasium ids (crrl_mj/TJunction-v0, ...): entry points are strings, so nothing heavy loads
    from crrl_mj.gym_envs import register_gymnasium_envs

    register_gymnasium_envs()


_register()
