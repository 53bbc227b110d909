"""crrl_mj: causal-guided PPO with a rule-based recovery module, on MuJoCo + dm-control.

Importing the package selects headless EGL rendering for MuJoCo unless the user has
already chosen a backend (``MUJOCO_GL``); this has to happen before ``mujoco`` is first
imported, which is why it lives here. OSMesa is not available on the target machines.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

__version__ = "0.1.0"
