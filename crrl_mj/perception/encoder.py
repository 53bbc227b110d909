"""The frozen encoder file and its runtime wrapper (segmentation frames -> 95-d latents).

File format (``torch.save`` of a plain dict, loadable with ``weights_only=True``):

    {
      "format": "crrl_mj.frozen_encoder",
      "version": 1,
      "config": VAEConfig.to_dict(),           # rebuilds the architecture
      "state_dict": {name: tensor},            # Encoder weights; floating point as float16
      "metadata": {...},                       # seed, epochs, class_accuracy, command, ...
    }

Only the encoder is stored (the decoder is a training aid). float16 halves the file
(~19 MB instead of ~38 MB, nearly all of it the 9,216 x 1,024 layer); weights are cast back to
float32 on load, so inference itself is float32.
"""

from __future__ import annotations

import errno
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from crrl_mj.fsutil import atomic_write
from crrl_mj.perception.vae import Encoder, VAEConfig, check_frames, frames_to_tensor

FORMAT = "crrl_mj.frozen_encoder"
FORMAT_VERSION = 1
#: File name ``train_vae`` writes into its output folder.
ENCODER_FILENAME = "encoder.pt"


#: Commands that rebuild the shipped encoder (details: ``crrl_mj/artifacts/PROVENANCE.md``).
#: The joint VAE run makes the encoder's weights; the decoder-only run on it (same weights)
#: makes the file's per-class figures. On today's code the collection gives other frames than
#: the shipped file's, so this rebuilds the recipe, not those weights (``PROVENANCE.md``).
REGENERATE_COMMANDS = (
    "python -m crrl_mj.perception.collect out=data/frames.npz seed=0 static_every=3",
    "python -m crrl_mj.perception.train_vae frames=data/frames.npz out=runs/vae epochs=10 "
    "seed=0 threads=2 class_weighting=sqrt_inverse weight_power_end=0.3",
    "python -m crrl_mj.perception.collect out=data/frames_test.npz seed=1000 episodes=15 "
    "static_every=3",
    "python -m crrl_mj.perception.train_vae frames=data/frames.npz out=runs/vae_dec "
    "frozen_encoder=runs/vae/encoder.pt test_frames=data/frames_test.npz epochs=8 seed=0 "
    "threads=2 class_weighting=sqrt_inverse weight_power_end=0.4 select_epoch=criteria",
    "cp runs/vae_dec/encoder.pt crrl_mj/artifacts/encoder.pt",
)


def shipped_encoder_path() -> Path:
    """Path of the frozen encoder shipped with the package (``crrl_mj/artifacts/encoder.pt``).

    Raises ``FileNotFoundError`` naming the commands that regenerate it if it is missing
    (e.g. a source checkout without the artifact).
    """
    path = Path(__file__).resolve().parent.parent / "artifacts" / ENCODER_FILENAME
    if not path.is_file():
        raise FileNotFoundError(
            errno.ENOENT,
            "the shipped frozen encoder is missing; regenerate it with: "
            + " && ".join(REGENERATE_COMMANDS),
            str(path),
        )
    return path


class EncoderFileError(RuntimeError):
    """An encoder file exists but cannot be used (corrupt, truncated, wrong format)."""


def save_frozen_encoder(
    encoder: Encoder, path: str | os.PathLike[str], metadata: Mapping[str, Any] | None = None
) -> Path:
    """Write ``encoder`` to ``path`` atomically; return the path.

    The file is written to a temporary file in the same folder and moved into place with
    ``os.replace``, so a crash mid-write leaves any previous file intact and no partial file
    under ``path``. ``metadata`` must be JSON-serialisable (``TypeError`` otherwise), which
    keeps the file loadable with ``weights_only=True``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        k: (v.detach().to("cpu", torch.float16) if v.is_floating_point() else v.detach().cpu())
        for k, v in encoder.state_dict().items()
    }
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "config": encoder.config.to_dict(),
        "state_dict": state,
        # a JSON round trip turns str subclasses, tuples and numpy scalars into the plain
        # types that ``weights_only`` loading accepts, and rejects anything else early
        "metadata": json.loads(json.dumps(dict(metadata or {}))),
    }
    import io

    from crrl_mj.digest import with_digest

    with atomic_write(path) as f:
        buf = io.BytesIO()
        torch.save(payload, buf)
        f.write(with_digest(buf.getvalue()))  # SHA-256 of the file, checked by FrozenEncoder.load
    return path


#: bounds of the architecture numbers an encoder file may hold (a file cannot ask for a
#: multi-gigabyte model): (type, lowest, highest)
_CONFIG_BOUNDS: dict[str, tuple[type, float, float]] = {
    "latent_dim": (int, 1, 4096), "hidden_dim": (int, 1, 65_536), "leaky_slope": (float, 0.0, 1.0),
}
_PAYLOAD_KEYS = ("format", "version", "config", "state_dict", "metadata")


def check_encoder_schema(payload: dict[str, Any], path: Path) -> None:
    """``EncoderFileError`` (one line naming ``path``) unless a loaded encoder file has the
    project's layout: known entries, architecture numbers of the right type within bounds,
    ``recon`` from the allowed names, a state dict of named tensors."""
    import math

    unknown = [k for k in payload if k not in _PAYLOAD_KEYS]
    if unknown:
        raise EncoderFileError(f"{path}: unknown encoder file entries {unknown!r}; entries: {', '.join(_PAYLOAD_KEYS)}")
    config = payload.get("config")
    if not isinstance(config, dict):
        raise EncoderFileError(f"{path}: encoder file config is a {type(config).__name__}, not a mapping")
    for key, value in config.items():
        if key == "recon":
            if value not in ("class", "rgb"):
                raise EncoderFileError(f"{path}: config.recon={value!r} is not allowed (class, rgb)")
            continue
        if key not in _CONFIG_BOUNDS:
            raise EncoderFileError(f"{path}: unknown config key {key!r}; keys: recon, {', '.join(_CONFIG_BOUNDS)}")
        kind, lo, hi = _CONFIG_BOUNDS[key]
        ok_type = isinstance(value, int) if kind is int else isinstance(value, (int, float))
        finite = not isinstance(value, float) or math.isfinite(value)
        if isinstance(value, bool) or not ok_type or not finite or not lo <= value <= hi:
            raise EncoderFileError(f"{path}: config.{key}={value!r} is not allowed "
                                   f"({'an integer' if kind is int else 'a number'} in [{lo}, {hi}])")
    state = payload.get("state_dict")
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise EncoderFileError(f"{path}: encoder file state_dict is not a mapping of names to tensors")
    if not isinstance(payload.get("metadata", {}), dict):
        raise EncoderFileError(f"{path}: encoder file metadata is not a mapping")


class FrozenEncoder:
    """A trained VAE encoder in eval mode: frames in, posterior means out.

    ``encode`` is deterministic (the posterior mean, no sampling; BatchNorm uses its running
    statistics) and runs under ``torch.inference_mode``. It uses however many threads torch
    is set to (``torch.set_num_threads``); it never changes that setting itself.
    """

    def __init__(
        self,
        encoder: Encoder,
        *,
        device: str | torch.device = "cpu",
        metadata: Mapping[str, Any] | None = None,
        path: Path | None = None,
    ) -> None:
        self.device = torch.device(device)
        self.module = encoder.float().to(self.device).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        self.config: VAEConfig = encoder.config
        self.metadata: dict[str, Any] = dict(metadata or {})
        self.path = path

    @property
    def latent_dim(self) -> int:
        return self.config.latent_dim

    @classmethod
    def load(
        cls, path: str | os.PathLike[str], device: str | torch.device = "cpu"
    ) -> FrozenEncoder:
        """Load an encoder file written by ``save_frozen_encoder`` / ``train_vae``.

        Raises ``FileNotFoundError`` if ``path`` does not exist and ``EncoderFileError``
        (naming the path) if it is not a usable encoder file.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(
                errno.ENOENT,
                "frozen encoder file not found (train one with "
                "`python -m crrl_mj.perception.train_vae frames=... out=...`)",
                str(path),
            )
        import io

        from crrl_mj.digest import DamagedFileError, checked_bytes, warn_unverified

        try:
            data, verified = checked_bytes(path, what="frozen encoder file")
        except DamagedFileError as exc:
            raise EncoderFileError(str(exc)) from None
        try:
            payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
        except Exception as exc:  # pickle, zip and torch errors alike mean "unusable file"
            first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
            raise EncoderFileError(
                f"{path}: not a readable frozen encoder file (damaged or truncated?): {first[:200]}"
            ) from None
        if not isinstance(payload, dict) or payload.get("format") != FORMAT:
            raise EncoderFileError(f"{path}: not a crrl_mj frozen encoder file (no {FORMAT!r} tag)")
        if payload.get("version") != FORMAT_VERSION:
            raise EncoderFileError(
                f"{path}: encoder file version {payload.get('version')!r}, "
                f"this code reads version {FORMAT_VERSION}"
            )
        check_encoder_schema(payload, path)
        try:
            encoder = Encoder(VAEConfig.from_dict(payload["config"]))
            state = {
                k: v.float() if v.is_floating_point() else v
                for k, v in payload["state_dict"].items()
            }
            encoder.load_state_dict(state, strict=True)
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
            first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)
            raise EncoderFileError(
                f"{path}: encoder file does not match the architecture: {first[:200]}"
            ) from None
        if not verified:
            warn_unverified(path, what="frozen encoder file")
        return cls(encoder, device=device, metadata=payload.get("metadata"), path=path)

    def encode(self, frames: np.ndarray, batch_size: int = 256) -> np.ndarray:
        """(N, 80, 160, 3) uint8 CityScapes frames -> (N, latent_dim) float32 posterior means.

        Frames are processed ``batch_size`` at a time to bound memory; pass all environments
        and both vehicles in one call, batching is much faster than frame-by-frame.
        """
        check_frames(frames)
        out = np.empty((len(frames), self.latent_dim), np.float32)
        with torch.inference_mode():
            for start in range(0, len(frames), batch_size):
                x = frames_to_tensor(frames[start : start + batch_size], self.device)
                out[start : start + len(x)] = self.module(x).mu.cpu().numpy()
        return out

    def __repr__(self) -> str:
        return (
            f"FrozenEncoder(path={self.path}, latent_dim={self.latent_dim}, device={self.device})"
        )
