"""The paper's VAE for 80x160 CityScapes-coloured segmentation frames (SPEC 4).

Encoder (exactly the paper's): 4 convolutions 3->32->64->128->256, kernel 3, stride 2, no
padding, each followed by BatchNorm + LeakyReLU, which turns 80x160 into 256x4x9 = 9,216
features; FC 9,216 -> 1,024 (LeakyReLU); two heads 1,024 -> ``latent_dim`` (95) for the
posterior mean and log-variance; the reparameterisation trick samples the latent.

Decoder (ours, for training only): the mirror image, FC latent -> 1,024 -> 9,216, reshape to
256x4x9, 4 transposed convolutions (kernel 3, stride 2; ``output_padding=1`` on the last one
makes 39x79 -> 80x160 exactly).

Reconstruction target. The frames are not photographs: every pixel is one of
``NUM_CLASSES`` palette colours. We therefore decode per-class logits
(``recon="class"``, the default) and train them with cross-entropy against the pixel's
class. Compared with BCE/MSE on RGB this (a) optimises the quantity we report,
per-pixel class accuracy, directly; (b) does not depend on arbitrary palette distances
(building (70,70,70) and sky (70,130,180) differ by 120 in blue, vehicle and pedestrian by
hundreds), so every class costs the same to get wrong; (c) keeps thin, rare classes (road
lines, poles, pedestrians) from being averaged into their surroundings. ``recon="rgb"``
(3 sigmoid channels, BCE on [0, 1] pixels) is kept for comparison. The encoder, and thus the
frozen encoder the policy sees, is identical in both modes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from crrl_mj.semantics import NUM_CLASSES, PALETTE, decolorize

#: Frame geometry the architecture is built for (rows, columns); SPEC 3 camera.
FRAME_HW: tuple[int, int] = (80, 160)
#: Encoder feature map after the 4 stride-2 convolutions (channels, rows, columns).
FEATURE_SHAPE: tuple[int, int, int] = (256, 4, 9)
FLAT_FEATURES = FEATURE_SHAPE[0] * FEATURE_SHAPE[1] * FEATURE_SHAPE[2]  # 9,216
CONV_CHANNELS: tuple[int, ...] = (3, 32, 64, 128, 256)

# exp(logvar) overflows / underflows float32 outside roughly +-80; a much tighter clamp
# keeps the first, untrained steps from producing inf KL without limiting a trained model.
_LOGVAR_RANGE = (-20.0, 10.0)

ReconMode = Literal["class", "rgb"]


@dataclass(frozen=True)
class VAEConfig:
    """Architecture hyperparameters; stored in every encoder file so it can be rebuilt."""

    latent_dim: int = 95
    hidden_dim: int = 1024  # the FC layer between the 9,216 features and the latent heads
    leaky_slope: float = 0.01  # torch's LeakyReLU default
    recon: ReconMode = "class"

    def __post_init__(self) -> None:
        if self.latent_dim < 1 or self.hidden_dim < 1:
            raise ValueError(f"latent_dim and hidden_dim must be >= 1, got {self}")
        if self.recon not in ("class", "rgb"):
            raise ValueError(f"recon must be 'class' or 'rgb', got {self.recon!r}")

    @property
    def decoder_channels(self) -> int:
        """Output channels of the decoder: class logits or RGB logits."""
        return NUM_CLASSES if self.recon == "class" else 3

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VAEConfig:
        """Inverse of ``to_dict``; unknown keys are an error (a newer, incompatible file)."""
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown VAEConfig keys {sorted(unknown)}")
        return cls(**data)


class Posterior(NamedTuple):
    mu: torch.Tensor
    logvar: torch.Tensor


class Encoder(nn.Module):
    """Frames (B, 3, 80, 160) float in [0, 1] -> posterior mean and log-variance (B, latent)."""

    def __init__(self, config: VAEConfig | None = None) -> None:
        super().__init__()
        self.config = config or VAEConfig()
        slope = self.config.leaky_slope
        layers: list[nn.Module] = []
        for c_in, c_out in zip(CONV_CHANNELS[:-1], CONV_CHANNELS[1:], strict=True):
            layers += [
                # bias is redundant before BatchNorm (it is cancelled by the mean)
                nn.Conv2d(c_in, c_out, kernel_size=3, stride=2, padding=0, bias=False),
                nn.BatchNorm2d(c_out),
                nn.LeakyReLU(slope),
            ]
        self.conv = nn.Sequential(*layers)
        self.fc = nn.Sequential(
            nn.Linear(FLAT_FEATURES, self.config.hidden_dim), nn.LeakyReLU(slope)
        )
        self.mu = nn.Linear(self.config.hidden_dim, self.config.latent_dim)
        self.logvar = nn.Linear(self.config.hidden_dim, self.config.latent_dim)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Flattened convolutional features (B, 9,216)."""
        return self.conv(x).flatten(1)

    def forward(self, x: torch.Tensor) -> Posterior:
        h = self.fc(self.features(x))
        return Posterior(self.mu(h), self.logvar(h).clamp(*_LOGVAR_RANGE))


class Decoder(nn.Module):
    """Latent (B, latent) -> logits (B, C, 80, 160); C = NUM_CLASSES ("class") or 3 ("rgb").

    The decoder returns logits; the sigmoid of the RGB mode is applied by
    ``binary_cross_entropy_with_logits`` in the loss (numerically stable) and by
    ``VAE.reconstruct`` when producing images.
    """

    def __init__(self, config: VAEConfig | None = None) -> None:
        super().__init__()
        self.config = config or VAEConfig()
        slope = self.config.leaky_slope
        self.fc = nn.Sequential(
            nn.Linear(self.config.latent_dim, self.config.hidden_dim),
            nn.LeakyReLU(slope),
            nn.Linear(self.config.hidden_dim, FLAT_FEATURES),
            nn.LeakyReLU(slope),
        )
        # (in - 1) * 2 + 3 + output_padding: rows 4->9->19->39->80, columns 9->19->39->79->160
        channels = list(reversed(CONV_CHANNELS[1:]))  # 256, 128, 64, 32
        layers: list[nn.Module] = []
        for c_in, c_out in zip(channels[:-1], channels[1:], strict=True):
            layers += [
                nn.ConvTranspose2d(c_in, c_out, kernel_size=3, stride=2, bias=False),
                nn.BatchNorm2d(c_out),
                nn.LeakyReLU(slope),
            ]
        layers.append(
            nn.ConvTranspose2d(
                channels[-1], self.config.decoder_channels, 3, stride=2, output_padding=1
            )
        )
        self.deconv = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.deconv(self.fc(z).view(-1, *FEATURE_SHAPE))


class VAEOutput(NamedTuple):
    logits: torch.Tensor  # (B, C, 80, 160)
    mu: torch.Tensor
    logvar: torch.Tensor


class LossTerms(NamedTuple):
    """Per-frame averages over the batch (sums over pixels / latent dimensions)."""

    total: torch.Tensor
    recon: torch.Tensor
    kl: torch.Tensor


class VAE(nn.Module):
    """Encoder + decoder; only the encoder is kept after training (``FrozenEncoder``)."""

    def __init__(self, config: VAEConfig | None = None) -> None:
        super().__init__()
        self.config = config or VAEConfig()
        self.encoder = Encoder(self.config)
        self.decoder = Decoder(self.config)

    def forward(
        self, x: torch.Tensor, *, sample: bool = True, generator: torch.Generator | None = None
    ) -> VAEOutput:
        """Encode, sample z = mu + sigma * eps (or z = mu with ``sample=False``), decode.

        ``generator`` drives eps, so training noise is reproducible without touching
        torch's global RNG.
        """
        mu, logvar = self.encoder(x)
        if sample:
            eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
            z = mu + torch.exp(0.5 * logvar) * eps
        else:
            z = mu
        return VAEOutput(self.decoder(z), mu, logvar)

    @torch.inference_mode()
    def reconstruct(self, frames: np.ndarray, batch_size: int = 64) -> np.ndarray:
        """(N, 80, 160, 3) uint8 frames -> decoded colours (N, 80, 160, 3) uint8, from z = mu.

        Class mode colours the argmax class with ``PALETTE``; RGB mode rounds the sigmoid.
        Runs in eval mode and restores the previous mode afterwards.
        """
        was_training = self.training
        self.eval()
        device = next(self.parameters()).device
        out = []
        try:
            for start in range(0, len(frames), batch_size):
                x = frames_to_tensor(frames[start : start + batch_size], device)
                logits = self(x, sample=False).logits
                out.append(decode_logits(logits, self.config.recon))
        finally:
            self.train(was_training)
        return np.concatenate(out) if out else np.zeros((0, *FRAME_HW, 3), np.uint8)


def decode_logits(logits: torch.Tensor, recon: ReconMode) -> np.ndarray:
    """Decoder logits (B, C, 80, 160) -> (B, 80, 160, 3) uint8 colours."""
    if recon == "class":
        ids = logits.argmax(1).cpu().numpy()
        return PALETTE[ids]
    rgb = torch.sigmoid(logits).mul(255.0).round().to(torch.uint8)
    return rgb.permute(0, 2, 3, 1).cpu().numpy()


def predicted_class_ids(logits: torch.Tensor, recon: ReconMode) -> np.ndarray:
    """Decoder logits -> (B, 80, 160) class ids (argmax, or nearest palette colour for RGB)."""
    if recon == "class":
        return logits.argmax(1).cpu().numpy()
    return frames_to_class_ids(decode_logits(logits, recon))


def vae_loss(
    out: VAEOutput,
    x: torch.Tensor,
    target_ids: torch.Tensor | None,
    *,
    beta: float,
    class_weights: torch.Tensor | None = None,
) -> LossTerms:
    """Negative ELBO with a weighted KL: recon + beta * KL, both per frame.

    Reconstruction is summed over pixels (cross-entropy over classes, or BCE over the three
    colour channels) and KL over latent dimensions, then averaged over the batch, so
    ``beta=1`` is the plain VAE objective. ``target_ids`` (B, 80, 160) int64 is required in
    class mode; ``x`` (B, 3, 80, 160) in [0, 1] is the RGB target. ``class_weights``
    (NUM_CLASSES,) scales each pixel's cross-entropy by the weight of its true class (class
    mode only; see ``train_vae.class_weights_from_frequencies``).
    """
    batch = x.shape[0]
    if out.logits.shape[1] == 3:
        recon = F.binary_cross_entropy_with_logits(out.logits, x, reduction="sum") / batch
    else:
        if target_ids is None:
            raise ValueError("class-mode reconstruction needs target_ids")
        recon = (
            F.cross_entropy(out.logits, target_ids, weight=class_weights, reduction="sum") / batch
        )
    kl = -0.5 * torch.sum(1.0 + out.logvar - out.mu.pow(2) - out.logvar.exp()) / batch
    return LossTerms(recon + beta * kl, recon, kl)


def check_frames(frames: np.ndarray, name: str = "frames") -> np.ndarray:
    """Validate (N, 80, 160, 3) uint8 frames; return them unchanged."""
    if not isinstance(frames, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(frames).__name__}")
    if frames.ndim != 4 or frames.shape[1:] != (*FRAME_HW, 3):
        hint = " (a single frame? pass frames[None])" if frames.shape == (*FRAME_HW, 3) else ""
        raise ValueError(
            f"{name} must have shape (N, {FRAME_HW[0]}, {FRAME_HW[1]}, 3), got {frames.shape}{hint}"
        )
    if frames.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8 CityScapes colours, got dtype {frames.dtype}")
    return frames


def frames_to_tensor(frames: np.ndarray | torch.Tensor, device: torch.device | str) -> torch.Tensor:
    """(B, 80, 160, 3) uint8 -> (B, 3, 80, 160) float32 in [0, 1] on ``device``.

    The uint8 -> float conversion happens after the transfer: 4x less data to move to a GPU.
    """
    if isinstance(frames, np.ndarray):  # torch cannot wrap negative-stride (flipped) views
        frames = np.ascontiguousarray(frames)
    t = torch.as_tensor(frames).to(device, non_blocking=True)
    return t.permute(0, 3, 1, 2).float().div_(255.0).contiguous()


_PALETTE_PACKED = (
    (PALETTE[:, 0].astype(np.int32) << 16)
    | (PALETTE[:, 1].astype(np.int32) << 8)
    | PALETTE[:, 2].astype(np.int32)
)
_PACKED_ORDER = np.argsort(_PALETTE_PACKED)
_PACKED_SORTED = _PALETTE_PACKED[_PACKED_ORDER]


def frames_to_class_ids(frames: np.ndarray, chunk: int = 256) -> np.ndarray:
    """(..., 3) uint8 colours -> (...) uint8 class ids of the nearest palette colour.

    Same result as ``semantics.decolorize`` but linear in memory: exact palette colours
    (all of a rendered segmentation frame) are found with a sorted lookup; only other colours
    go through the nearest-colour search. ``decolorize`` alone on a 10k-frame data set would
    need a (128M, 13, 3) int32 temporary.
    """
    shape = frames.shape[:-1]
    flat = frames.reshape(-1, 3)
    out = np.empty(flat.shape[0], np.uint8)
    step = chunk * FRAME_HW[0] * FRAME_HW[1]
    for start in range(0, flat.shape[0], step):
        block = flat[start : start + step].astype(np.int32)
        packed = (block[:, 0] << 16) | (block[:, 1] << 8) | block[:, 2]
        pos = np.searchsorted(_PACKED_SORTED, packed).clip(0, len(_PACKED_SORTED) - 1)
        exact = _PACKED_SORTED[pos] == packed
        ids = _PACKED_ORDER[pos]
        if not exact.all():
            # near-miss colours (e.g. RGB-mode reconstructions): search each distinct one once
            uniq, inverse = np.unique(packed[~exact], return_inverse=True)
            colours = np.stack([uniq >> 16, (uniq >> 8) & 255, uniq & 255], -1).astype(np.uint8)
            ids[~exact] = decolorize(colours)[inverse]
        out[start : start + step] = ids
    return out.reshape(shape)
