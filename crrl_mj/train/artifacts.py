"""Where the shipped artefacts live (``crrl_mj/artifacts``) and how to regenerate them.

``encoder.pt`` (frozen VAE encoder) and ``driver.pt`` (pretrained PPO driver) are produced by
the project's own commands; ``PROVENANCE.md`` next to them says which command, config and
seed made each file and how long it took. No file is ever downloaded.
"""

from __future__ import annotations

from pathlib import Path

ARTIFACTS_DIR = Path(__file__).resolve().parents[1] / "artifacts"
ENCODER_FILE = "encoder.pt"
DRIVER_FILE = "driver.pt"

# Rerun on today's code, the collection gives other frames than the shipped encoder's (the env
# changed since), so these commands make an encoder of the same recipe, not the same weights;
# a driver must then be pretrained on it (see PROVENANCE.md).
REGENERATE_ENCODER = ("python -m crrl_mj.perception.collect out=data/frames.npz seed=0 static_every=3 && "
                      "python -m crrl_mj.perception.train_vae frames=data/frames.npz out=runs/vae epochs=10 seed=0 "
                      "threads=2 class_weighting=sqrt_inverse weight_power_end=0.3 && "
                      "python -m crrl_mj.perception.collect out=data/frames_test.npz seed=1000 episodes=15 "
                      "static_every=3 && "
                      "python -m crrl_mj.perception.train_vae frames=data/frames.npz out=runs/vae_dec "
                      "frozen_encoder=runs/vae/encoder.pt test_frames=data/frames_test.npz epochs=8 seed=0 "
                      "threads=2 class_weighting=sqrt_inverse weight_power_end=0.4 select_epoch=criteria && "
                      "cp runs/vae_dec/encoder.pt crrl_mj/artifacts/encoder.pt")
# The shipped driver predates issue 14's mixed-precision encoder and one-thread PPO update; the
# two variables give back the exact fp32 latents and torch's thread count it was made with.
REGENERATE_DRIVER = ("CRRL_ENCODER_PRECISION=fp32 CRRL_UPDATE_THREADS=0 "
                     "python -m crrl_mj.train.pretrain frames=data/frames.npz encoder=crrl_mj/artifacts/encoder.pt "
                     "iterations=25 scenarios=straight,roundabout,tjunction seed=0 bc_target=yield_action")


def shipped_encoder_path(check: bool = True) -> Path:
    """Path of the shipped frozen encoder; ``FileNotFoundError`` naming the command if missing."""
    path = ARTIFACTS_DIR / ENCODER_FILE
    if check and not path.is_file():
        raise FileNotFoundError(f"shipped encoder {path} is missing; regenerate it with: {REGENERATE_ENCODER}")
    return path


def shipped_driver_path(check: bool = True) -> Path:
    """Path of the shipped pretrained driver checkpoint; ``FileNotFoundError`` if missing."""
    path = ARTIFACTS_DIR / DRIVER_FILE
    if check and not path.is_file():
        raise FileNotFoundError(f"shipped pretrained driver {path} is missing; regenerate it with: {REGENERATE_DRIVER}")
    return path
