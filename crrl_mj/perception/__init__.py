"""Perception: the paper's VAE and the frozen encoder the policy sees (SPEC 4).

- ``FrozenEncoder.load(path).encode(frames)``: (N, 80, 160, 3) uint8 CityScapes frames ->
  (N, 95) float32 posterior means. The only piece the RL stages need;
  ``shipped_encoder_path()`` is the encoder trained on our simulator's frames that ships with
  the package (provenance: ``crrl_mj/artifacts/PROVENANCE.md``).
- ``python -m crrl_mj.perception.collect``: drives the scripted drivers through every scenario
  and writes the training frames (plus nav features and expert actions) to a ``.npz``.
- ``crrl_mj.perception.train_vae.train_vae(frames, ...)`` / ``python -m
  crrl_mj.perception.train_vae``: trains the VAE and writes the encoder file, a
  reconstruction preview and a JSON log. (Not re-exported here: the function shares its
  module's name, and importing it eagerly would also make ``python -m`` warn.)
- ``VAE``, ``Encoder``, ``Decoder``, ``VAEConfig``: the networks.

Nothing here imports the simulator at import time (``collect`` loads it when it runs):
frames arrive as numpy arrays.
"""

from crrl_mj.perception.encoder import (
    ENCODER_FILENAME,
    EncoderFileError,
    FrozenEncoder,
    save_frozen_encoder,
    shipped_encoder_path,
)
from crrl_mj.perception.vae import VAE, Decoder, Encoder, VAEConfig, vae_loss

__all__ = [
    "ENCODER_FILENAME",
    "Decoder",
    "Encoder",
    "EncoderFileError",
    "FrozenEncoder",
    "VAE",
    "VAEConfig",
    "save_frozen_encoder",
    "shipped_encoder_path",
    "vae_loss",
]
