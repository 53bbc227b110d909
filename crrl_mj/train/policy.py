"""Policy observations (frozen VAE latent + nav features) and the frozen driving policy.

- :class:`ObservationEncoder`: segmentation frames + nav features of any number of cars ->
  the 100-d policy observation (95-d posterior mean of the frozen encoder, then the 5 nav
  features of SPEC 3), batched in one encoder call.
- :class:`DrivingPolicy`: a trained actor (from one of our rsl-rl checkpoints) plus its
  encoder; ``act(segmentation, nav)`` returns deterministic (mean) actions. This is how V1
  replays the frozen pretrained driver and how evaluation runs every condition.
- :func:`build_actor`: the rsl-rl 5.x ``MLPModel`` a config describes, outside a runner.

Checkpoint files are what :class:`crrl_mj.train.trainer.Trainer` writes: rsl-rl's dict
(``actor_state_dict``, ``critic_state_dict``, ``optimizer_state_dict``, ``iter``) plus a
``crrl_mj`` entry with the training config, the encoder path and RNG states.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from crrl_mj.perception import FrozenEncoder
from crrl_mj.train import artifacts

LATENT_DIM = 95
NAV_DIM = 5
OBS_DIM = LATENT_DIM + NAV_DIM
OBS_GROUP = "policy"


#: Environment variables that set :class:`ObservationEncoder`'s defaults (they reach the vector
#: env's worker processes and every place that builds an encoder): ``CRRL_ENCODER_PRECISION``
#: (``auto`` default | ``mixed`` | ``int8fc`` | ``fp32`` exact | ``bf16`` | ``int8``),
#: ``CRRL_ENCODER_CHANNELS_LAST`` (``1`` default | ``0``). ``CRRL_ENCODER_PRECISION=fp32``
#: returns the exact float32 encoder.
ENCODER_ENV_VARS = ("CRRL_ENCODER_PRECISION", "CRRL_ENCODER_CHANNELS_LAST")
PRECISIONS = ("auto", "mixed", "int8fc", "fp32", "bf16", "int8")
DEFAULT_PRECISION = "auto"
#: CPU flags (``/proc/cpuinfo``) with native bfloat16 arithmetic, which ``mixed`` needs to be fast
BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")


def _read_cpuinfo() -> str:
    """``/proc/cpuinfo``'s text; empty where it cannot be read (not Linux)."""
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def cpu_has_native_bf16(cpuinfo: str | None = None) -> bool:
    """Whether this CPU computes bfloat16 natively (AVX-512 BF16 or AMX; ``/proc/cpuinfo``
    flags, or ``cpuinfo``'s text). False where the file cannot be read (not Linux)."""
    if cpuinfo is None:
        cpuinfo = _read_cpuinfo()
    flags = {f for line in cpuinfo.splitlines() if line.startswith("flags") for f in line.split(":", 1)[-1].split()}
    return any(f in flags for f in BF16_CPU_FLAGS)


def auto_precision(cpuinfo: str | None = None, engines: list[str] | None = None) -> str:
    """What ``precision="auto"`` resolves to on this machine: ``mixed`` on a CPU with native
    bfloat16 (its bfloat16 convolutions are emulated, 3.7x slower than ``fp32``, elsewhere),
    else ``int8fc`` where torch has an x86 int8 engine (fbgemm), else the exact ``fp32``.
    ``cpuinfo`` / ``engines``: this machine's ``/proc/cpuinfo`` text and
    ``torch.backends.quantized.supported_engines`` unless given (then the answer is read
    once per process)."""
    if cpuinfo is None and engines is None:
        return _machine_auto_precision()
    if cpu_has_native_bf16(cpuinfo):
        return "mixed"
    engines = set(torch.backends.quantized.supported_engines if engines is None else engines)
    return "int8fc" if engines & {"fbgemm", "x86"} else "fp32"


@functools.cache
def _machine_auto_precision() -> str:
    """:func:`auto_precision` of this machine (every encoder built resolves it; read once)."""
    return auto_precision(_read_cpuinfo(), list(torch.backends.quantized.supported_engines))


def resolve_precision(precision: str | None = None) -> str:
    """The encoder path to use: ``precision`` if given, else ``CRRL_ENCODER_PRECISION``, else
    :data:`DEFAULT_PRECISION`, with ``auto`` made concrete (:func:`auto_precision`; runs save
    the concrete value); ``ValueError`` naming the source for an unknown one."""
    value = precision or os.environ.get("CRRL_ENCODER_PRECISION") or DEFAULT_PRECISION
    if value not in PRECISIONS:
        source = "encoder_precision" if precision else "CRRL_ENCODER_PRECISION"
        raise ValueError(f"unknown encoder precision {value!r} ({source}); allowed: {', '.join(PRECISIONS)}")
    return auto_precision() if value == "auto" else value


def _env_flag(name: str, default: bool) -> bool:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    if raw not in ("0", "1"):
        raise ValueError(f"{name} must be 0 or 1, got {raw!r}")
    return raw == "1"


class ObservationEncoder:
    """Frames + nav -> 100-d policy observations, one batched encoder call.

    Inference runs the BatchNorm-folded copy of the encoder (:func:`fuse_encoder`). Options
    (defaults from ``ENCODER_ENV_VARS``), measured against the exact float32 NCHW path on 600
    rendered frames of the three scenarios (200 each, both egos, the shipped encoder and driver;
    ``python benchmarks/bench_train.py --encoder-error``). CPU ms per call of 2 frames (one world
    step), one thread, medians, 2-core Xeon with AVX-512 BF16 / AMX, warm / with 64 MB touched
    between calls as rendering does (``cold``):

    - ``precision="auto"`` (default): ``mixed`` on a CPU with native bfloat16 (AVX-512 BF16 or
      AMX flags in ``/proc/cpuinfo``), else ``int8fc`` (x86 with fbgemm), else ``fp32``
      (:func:`auto_precision`). ``mixed`` is not the default everywhere because a CPU without
      native bfloat16, e.g. a 2-core AMD EPYC with AVX2 and no AVX-512, emulates its
      bfloat16 convolutions: 17.6 ms per 2 frames against 4.7 for ``fp32``, and end-to-end
      training at 65 env steps/s against 105 (``python benchmarks/bench_train.py --paths
      mixed,fast32``). Runs save the concrete value, so a repeat takes the same path.
    - ``precision="mixed"`` (approximate): the first convolution in float32, the
      other three in bfloat16 (oneDNN AMX / AVX-512 BF16 kernels), the 9,216 x 1,024 Linear with
      int8 weights (per output row, scale = max |w| / 127) times bfloat16 activations
      (``torch._weight_int8pack_mm``, a weight-only kernel: 9.4 MB of weights read per call
      instead of 37.7 MB, no activation quantisation, so a frame's latent does not depend on the
      other frames in its batch), its bias, LeakyReLU and the 1,024 -> 95 head in float32.
      Relative latent error 3.2e-3 (max |err| 0.014), the shipped driver's actions within
      0.0051 (mean 0.0004); 2.86 ms warm / 3.44 cold, against 4.47 / 5.68 for ``fp32``.
      The first convolution stays float32 because it carries most of bfloat16's error
      (4.7e-3 of the 5.8e-3 of ``bf16`` alone) for 0.03 ms of its gain. On a CPU without
      AVX-512 BF16 the bfloat16 convolutions are emulated: same numbers, slower.
    - ``precision="int8fc"`` (approximate; ``auto`` on CPUs without native bfloat16): the
      convolutions in float32, the 9,216 x 1,024 Linear as fbgemm's int8 x int8 product
      (weights per output row; activations quantised per frame with 7-bit range, all frames in
      one GEMM, so a latent does not depend on its batch), the head in float32
      (:class:`Int8LinearEncoder`). Measured on the AVX2 EPYC (600 frames, one thread):
      relative latent error 1.16e-2 (max |err| 0.049), the shipped driver's actions within
      0.0155 (mean 0.0015); 1.94 / 1.41 ms per frame at batch 2 / 4 against 3.23 / 2.52 for
      ``fp32``, 9.05 / 8.83 for ``mixed`` and 2.09 / 1.70 for ``int8`` in the same run. The
      error is the activation quantisation's: per-tensor weight scales give the same 1.2e-2.
    - ``precision="fp32"`` (exact): float32 throughout (the path every earlier run used).
    - ``channels_last`` (default True): convolutions in NHWC memory layout (the frames arrive
      as NHWC, so no transpose copy): the same numbers to float rounding (max |latent error|
      1.4e-6, the shipped driver's actions identical).
    - ``precision="bf16"`` (approximate, opt-in): the whole folded encoder in bfloat16:
      relative latent error 5.8e-3 (max 0.027), the driver's actions within 0.027 (mean
      0.0014); 3.49 ms warm / 4.62 cold.
    - ``precision="int8"`` (approximate, opt-in): ``torch.ao`` dynamic int8 quantisation of
      the two Linear layers (weights per tensor, activations per batch, so a latent depends on
      the batch it is in): relative latent error 2.0e-2 (max 0.087), the driver's actions
      within 0.055 (mean 0.0029); 3.17 ms warm / 3.62 cold.

    ``ObservationEncoder(path, precision="fp32", channels_last=False)`` is the exact path
    (``CRRL_ENCODER_PRECISION=fp32 CRRL_ENCODER_CHANNELS_LAST=0`` in the environment).
    """

    def __init__(self, encoder: FrozenEncoder | str | os.PathLike[str] | None = None, *,
                 precision: str | None = None, channels_last: bool | None = None) -> None:
        if encoder is None:
            encoder = artifacts.shipped_encoder_path()
        if not isinstance(encoder, FrozenEncoder):
            encoder = FrozenEncoder.load(encoder)
        if encoder.latent_dim != LATENT_DIM:
            raise ValueError(f"encoder latent_dim is {encoder.latent_dim}, the policy expects {LATENT_DIM}")
        precision = resolve_precision(precision)
        self.encoder = encoder
        self.precision = precision
        self.channels_last = _env_flag("CRRL_ENCODER_CHANNELS_LAST", True) if channels_last is None else bool(channels_last)
        fused = fuse_encoder(encoder.module)
        if self.channels_last:
            fused = fused.to(memory_format=torch.channels_last)
        if precision == "int8":
            fused = quantize_linear(fused)
        elif precision == "bf16":
            fused = fused.to(torch.bfloat16)
        elif precision == "mixed":
            fused = MixedPrecisionEncoder(fused)
        elif precision == "int8fc":
            fused = Int8LinearEncoder(fused)
        self.fused = fused
        self._dtype = torch.bfloat16 if precision == "bf16" else torch.float32

    @property
    def path(self) -> Path | None:
        return self.encoder.path

    @property
    def options(self) -> dict[str, Any]:
        """The keyword options that rebuild this encoder's inference path (for workers)."""
        return {"precision": self.precision, "channels_last": self.channels_last}

    def latents(self, segmentation: np.ndarray) -> torch.Tensor:
        """(B, 80, 160, 3) uint8 -> (B, 95) float32 posterior means."""
        seg = np.ascontiguousarray(segmentation)
        if seg.ndim != 4 or seg.shape[1:] != (80, 160, 3) or seg.dtype != np.uint8:
            raise ValueError(f"segmentation must be (B, 80, 160, 3) uint8, got {seg.shape} {seg.dtype}")
        with torch.inference_mode():
            x = torch.from_numpy(seg).permute(0, 3, 1, 2).to(self._dtype)  # NHWC memory = channels_last
            if not self.channels_last:
                x = x.contiguous()
            return self.fused(x).float()

    def __call__(self, segmentation: np.ndarray, nav: np.ndarray) -> torch.Tensor:
        """(B, 80, 160, 3) uint8 and (B, 5) -> (B, 100) float32 tensor."""
        nav = np.asarray(nav, dtype=np.float32)
        seg = np.asarray(segmentation)
        if seg.ndim != 4 or seg.shape[1:] != (80, 160, 3) or seg.dtype != np.uint8:
            raise ValueError(f"segmentation must be (B, 80, 160, 3) uint8, got {seg.shape} {seg.dtype}")
        if seg.shape[0] != nav.shape[0] or nav.shape[1:] != (NAV_DIM,):
            raise ValueError(f"segmentation {seg.shape} and nav {nav.shape} must be (B, 80, 160, 3) and (B, 5)")
        latent = self.latents(seg)
        return torch.cat([latent, torch.from_numpy(nav)], dim=1)


def _split_fused(fused: torch.nn.Module, what: str, *, min_conv_modules: int):
    """A :func:`fuse_encoder` model's copied modules as (the convolution part before ``Flatten``,
    the first Linear after it, the modules after that); ``ValueError`` naming ``what`` when the
    model is not convolutions, ``Flatten``, then Linear layers."""
    import copy

    from torch import nn

    mods = [copy.deepcopy(m) for m in fused]
    flat = next((i for i, m in enumerate(mods) if isinstance(m, nn.Flatten)), None)
    if flat is None or flat < min_conv_modules or not isinstance(mods[0], nn.Conv2d):
        raise ValueError(f"{what} expects convolutions, Flatten, then Linear layers")
    tail: list[nn.Module] = []
    for m in mods[flat + 1:]:
        tail += list(m) if isinstance(m, nn.Sequential) else [m]
    if not tail or not isinstance(tail[0], nn.Linear):
        raise ValueError(f"{what} expects a Linear layer right after Flatten")
    return mods[:flat], tail[0], tail[1:]


class MixedPrecisionEncoder(torch.nn.Module):
    """The ``precision="mixed"`` inference copy of a :func:`fuse_encoder` model (see
    :class:`ObservationEncoder`): first convolution float32, the other convolutions bfloat16,
    the first Linear after ``Flatten`` weight-only int8 (per output row) times bfloat16
    activations, everything after it float32. Input: (B, 3, H, W) float32 (NCHW or
    channels-last), output (B, latent) float32."""

    def __init__(self, fused: torch.nn.Module) -> None:
        from torch import nn

        super().__init__()
        if not hasattr(torch, "_weight_int8pack_mm"):
            raise RuntimeError("encoder precision 'mixed' needs torch._weight_int8pack_mm (torch >= 2.3); "
                               "set CRRL_ENCODER_PRECISION=fp32")
        convs, fc, rest = _split_fused(fused, "mixed precision", min_conv_modules=2)
        self.first = nn.Sequential(*convs[:2])  # conv + activation, float32
        self.convs = nn.Sequential(*convs[2:]).to(torch.bfloat16).to(memory_format=torch.channels_last)
        w = fc.weight.detach().float()
        scale = w.abs().amax(dim=1).clamp_min(torch.finfo(torch.float32).tiny) / 127.0
        self.register_buffer("fc_weight", torch.round(w / scale[:, None]).clamp(-127, 127).to(torch.int8).contiguous())
        self.register_buffer("fc_scale", scale.to(torch.bfloat16))
        self.register_buffer("fc_bias", (fc.bias.detach().float() if fc.bias is not None
                                         else torch.zeros(w.shape[0])))
        self.rest = nn.Sequential(*rest)  # activation, latent head: float32
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.convs(self.first(x).to(torch.bfloat16))
        h = h.contiguous().flatten(1)  # NCHW order, as Flatten sees it in the exact path
        y = torch._weight_int8pack_mm(h, self.fc_weight, self.fc_scale).float() + self.fc_bias
        return self.rest(y)


_FLOAT32_EPS = float(torch.finfo(torch.float32).eps)


class Int8LinearEncoder(torch.nn.Module):
    """The ``precision="int8fc"`` inference copy of a :func:`fuse_encoder` model (see
    :class:`ObservationEncoder`): the convolutions in float32 (channels-last), the first Linear
    after ``Flatten`` (9,216 -> 1,024, 94 % of the encoder's weights) as an int8 x int8
    product (fbgemm: weights per output row, scale = max |w| / 127), everything after it in
    float32. For CPUs without native bfloat16, where it is the ``auto`` default.

    Activations are quantised per frame (7-bit, asymmetric, zero on the grid: torch's dynamic
    scheme applied to each frame alone), so a frame's latent does not depend on the other
    frames in its batch, yet all frames go through one GEMM, which reads the 9.4 MB of int8
    weights once per call instead of once per frame: each frame's codes ``q`` (0..127) are
    passed as ``q / 127`` with a padding row spanning [0, 1], so fbgemm's own per-batch
    quantisation (scale 1/127, zero point 0) recovers exactly those codes, and its output is
    mapped back with the frame's scale and zero point: ``y = 127 s (W_q q/127) - z s W_q 1 + b``.
    Equal to one fbgemm call per frame to 1e-7 relative (checked in the tests)."""

    def __init__(self, fused: torch.nn.Module) -> None:
        import warnings

        from torch import nn

        super().__init__()
        convs, fc, rest = _split_fused(fused, "int8fc", min_conv_modules=1)
        self.convs = nn.Sequential(*convs)
        w = fc.weight.detach().float()
        scale = (w.abs().amax(dim=1).clamp_min(torch.finfo(torch.float32).tiny) / 127.0).double()
        with warnings.catch_warnings():  # torch.ao's deprecation notices (the kernels are current)
            warnings.simplefilter("ignore")
            qw = torch.quantize_per_channel(w, scale, torch.zeros(w.shape[0], dtype=torch.long), 0, torch.qint8)
            self._packed = torch.ops.quantized.linear_prepack(qw, None)
        self.register_buffer("fc_bias", fc.bias.detach().float() if fc.bias is not None else torch.zeros(w.shape[0]))
        self.register_buffer("fc_row_sums", qw.dequantize().sum(dim=1))  # W_q 1
        pad = torch.zeros(1, w.shape[1])
        pad[0, 1::2] = 1.0  # spans [0, 1]: the batch's quantisation grid is the codes' own
        self.register_buffer("_pad", pad)
        self.rest = nn.Sequential(*rest)  # activation, latent head: float32
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.convs(x).contiguous().flatten(1)  # NCHW order, as Flatten sees it in the exact path
        return self.rest(self.linear_int8(h))

    def linear_int8(self, h: torch.Tensor) -> torch.Tensor:
        """The first Linear of (B, 9,216) activations, each row quantised on its own."""
        lo = h.amin(dim=1, keepdim=True).clamp_(max=0.0)
        hi = h.amax(dim=1, keepdim=True).clamp_(min=0.0)
        scale = ((hi - lo) / 127.0).clamp_(min=_FLOAT32_EPS)
        zero = torch.round(-lo / scale).clamp_(0.0, 127.0)
        codes = torch.round(h / scale).add_(zero).clamp_(0.0, 127.0).div_(127.0)
        # reduce_range: 7-bit activations, so fbgemm's AVX2 u8 x s8 pair sums cannot saturate
        core = torch.ops.quantized.linear_dynamic(torch.cat([codes, self._pad]), self._packed, True)[:-1]
        return core.mul_(127.0 * scale).sub_((zero * scale) * self.fc_row_sums).add_(self.fc_bias)


def quantize_linear(model: torch.nn.Module) -> torch.nn.Module:
    """Dynamic int8 copy of ``model``'s Linear layers (weights int8 per tensor, activations
    quantised per batch at run time; convolutions stay float32)."""
    import warnings

    with warnings.catch_warnings():  # torch.ao's deprecation notices (the API still works in 2.x)
        warnings.simplefilter("ignore")
        from torch.ao.quantization import quantize_dynamic

        return quantize_dynamic(model, {torch.nn.Linear}, dtype=torch.qint8)


def fuse_encoder(encoder: torch.nn.Module) -> torch.nn.Module:
    """Inference copy of a frozen :class:`~crrl_mj.perception.Encoder` that outputs the posterior
    mean, with each BatchNorm (running statistics) folded into its convolution and the
    uint8 -> [0, 1] scaling folded into the first one: the same numbers (to float rounding,
    checked in the tests) at about half the CPU time, which is on the per-step hot path."""
    import copy

    from torch import nn

    mods = list(encoder.conv)
    layers: list[nn.Module] = []
    for i in range(0, len(mods), 3):
        conv, bn, act = mods[i:i + 3]
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        weight = conv.weight * scale[:, None, None, None]
        bias = bn.bias - bn.running_mean * scale
        if conv.bias is not None:
            bias = bias + conv.bias * scale
        if i == 0:
            weight = weight / 255.0
        fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding, bias=True)
        with torch.no_grad():
            fused.weight.copy_(weight)
            fused.bias.copy_(bias)
        layers += [fused, nn.LeakyReLU(act.negative_slope)]
    model = nn.Sequential(*layers, nn.Flatten(1), copy.deepcopy(encoder.fc), copy.deepcopy(encoder.mu)).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def dummy_obs(batch: int = 1) -> TensorDict:
    """A zero observation TensorDict with the policy's layout (builds models outside an env)."""
    return TensorDict({OBS_GROUP: torch.zeros(batch, OBS_DIM)}, batch_size=[batch])


def build_actor(train_cfg: dict[str, Any], source: str = "train_cfg") -> torch.nn.Module:
    """The actor ``MLPModel`` of an rsl-rl 5.x train config (weights freshly initialised).

    The config is checked against the project's schema first and its class names are mapped
    to the project's classes (:func:`crrl_mj.train.schema.resolved_train_cfg`): a name outside
    the allowlist is a one-line ``TrainConfigSchemaError`` naming ``source``, never an import."""
    from crrl_mj.train.schema import resolved_train_cfg

    resolved = resolved_train_cfg(train_cfg, source)
    actor_cfg = dict(resolved["actor"])
    cls = actor_cfg.pop("class_name")
    obs_groups = resolved.get("obs_groups") or {"actor": [OBS_GROUP], "critic": [OBS_GROUP]}
    return cls(dummy_obs(), obs_groups, "actor", 2, **actor_cfg)


def set_action_std(actor: torch.nn.Module, std: float) -> None:
    """Set the Gaussian action std of an rsl-rl actor (scalar or log parameterisation)."""
    dist = actor.distribution
    with torch.no_grad():
        if hasattr(dist, "std_param"):
            dist.std_param.fill_(float(std))
        else:
            dist.log_std_param.fill_(float(np.log(std)))


CONVERT_COMMAND = "python -m crrl_mj.train.convert_checkpoint"


class UnsafeCheckpointError(ValueError):
    """A checkpoint holding pickled objects beyond tensors and plain data: refused unread."""


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a checkpoint file written by the trainer; one-line errors for bad files.

    Checked, in order, before anything is built from it:

    1. its SHA-256 digest (:func:`crrl_mj.digest.verified_bytes`): a changed byte anywhere is
       a ``DamagedFileError`` naming the file and "damaged"; a file from before digests loads
       with one warning line (the shipped driver is checked against ``SHA256SUMS``);
    2. ``torch.load(weights_only=True)``: only tensors and plain data (dict, list, tuple, str,
       int, float, bool, None), so opening a file runs no code; a file holding other pickled
       objects (a checkpoint from before RNG states were plain data, or a crafted payload) is
       refused with a line naming the converter for files the user trusts;
    3. the schema (:func:`check_checkpoint_schema`): state dicts of tensors, the training
       config's numbers and class names from the project's allowlist
       (:mod:`crrl_mj.train.schema`), the metadata's types.
    """
    import io
    import pickle

    from crrl_mj.digest import checked_bytes, warn_unverified

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    data, verified = checked_bytes(path, what="checkpoint")
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # weights_only met a global it will not import (a class or function to call), or
        # pickle opcodes it does not run, in what is a pickle (zip checkpoints and protocol-2+
        # pickles start with PK / 0x80): refused. Anything else is just not a checkpoint.
        text = str(exc)
        head = data[:2]
        if "GLOBAL" in text or ("Unsupported operand" in text and head[:1] in (b"\x80", b"P")):
            raise UnsafeCheckpointError(
                f"{path}: refused: it holds pickled Python objects beyond tensors and plain data "
                f"(an old-format checkpoint, or a crafted file); if you trust it, convert it with: "
                f"{CONVERT_COMMAND} {path} NEW.pt --trust") from None
        if head[:1] not in (b"\x80", b"P"):
            raise ValueError(f"{path}: not a readable checkpoint (not a torch file, or damaged)") from None
        raise ValueError(f"{path}: not a readable checkpoint (damaged or truncated?): {_first_line(exc)}") from None
    except Exception as exc:  # noqa: BLE001 - zip, pickle and torch errors alike mean "unusable file"
        raise ValueError(f"{path}: not a readable checkpoint (damaged or truncated?): {_first_line(exc)}") from None
    if not isinstance(payload, dict) or "actor_state_dict" not in payload:
        raise ValueError(f"{path}: not an rsl-rl checkpoint (no actor_state_dict)")
    if not isinstance(payload.get("crrl_mj"), dict) or "train_cfg" not in payload["crrl_mj"]:
        raise ValueError(f"{path}: not a crrl_mj checkpoint (no crrl_mj.train_cfg); train it with crrl_mj")
    check_checkpoint_schema(payload, str(path))
    if not verified:
        warn_unverified(path, what="checkpoint")
    return payload


#: the top-level entries a checkpoint may hold, with the types each may have
_CHECKPOINT_KEYS: dict[str, tuple[type, ...]] = {
    "actor_state_dict": (dict,), "critic_state_dict": (dict,), "optimizer_state_dict": (dict,),
    "iter": (int,), "infos": (type(None), dict), "crrl_mj": (dict,),
}
_STATE_DICT_KEYS = ("actor_state_dict", "critic_state_dict")
#: the crrl_mj entry's fields with the types each may have
_META_KEYS: dict[str, tuple[type, ...]] = {
    "format": (str,), "iteration": (int,), "seed": (int,), "train_cfg": (dict,), "encoder": (str, type(None)),
    "metadata": (dict,), "rng": (dict,), "history": (list,), "episodes": (list,), "exported_from": (str,),
}


def check_checkpoint_schema(payload: dict[str, Any], source: str) -> None:
    """``ValueError`` (one line naming ``source`` and the entry) unless a loaded checkpoint has
    the project's layout: known top-level entries of the right types, state dicts mapping
    names to tensors, the ``crrl_mj`` fields' types and a training config inside the schema
    (:func:`crrl_mj.train.schema.validate_train_cfg`)."""
    from crrl_mj.train.schema import TrainConfigSchemaError, validate_train_cfg

    def check_entries(mapping, kinds, unknown, named) -> None:
        for key, value in mapping.items():
            allowed = kinds.get(key) if isinstance(key, str) else None
            if allowed is None:
                raise TrainConfigSchemaError(f"{source}: {unknown(key)}; entries: {', '.join(kinds)}")
            if isinstance(value, bool) or not isinstance(value, allowed):
                raise TrainConfigSchemaError(f"{source}: {named(key)} is a {type(value).__name__}, "
                                             f"not {' or '.join(t.__name__ for t in allowed)}")

    check_entries(payload, _CHECKPOINT_KEYS, lambda k: f"unknown checkpoint entry {k!r}",
                  lambda k: f"checkpoint entry {k!r}")
    for key in _STATE_DICT_KEYS:
        for name, tensor in payload.get(key, {}).items():
            if not isinstance(name, str) or not isinstance(tensor, torch.Tensor):
                raise TrainConfigSchemaError(f"{source}: {key} maps {name!r} to a {type(tensor).__name__}, "
                                             f"not a tensor")
    meta = payload["crrl_mj"]
    check_entries(meta, _META_KEYS, lambda k: f"unknown entry crrl_mj.{k}", lambda k: f"crrl_mj.{k}")
    validate_train_cfg(meta["train_cfg"], source)


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    if not lines:
        return type(exc).__name__
    return f"{type(exc).__name__}: {lines[0].split('. ')[0]}"


class DrivingPolicy:
    """A frozen driver: encoder + actor, deterministic actions.

    Args:
        actor: an rsl-rl ``MLPModel`` actor.
        encoder: its :class:`ObservationEncoder` (default: the shipped encoder).
    """

    def __init__(self, actor: torch.nn.Module, encoder: ObservationEncoder | None = None, *,
                 path: Path | None = None, metadata: dict[str, Any] | None = None) -> None:
        self.actor = actor.eval()
        for p in self.actor.parameters():
            p.requires_grad_(False)
        self.encoder = encoder or ObservationEncoder()
        self.path = path
        self.metadata = dict(metadata or {})

    @classmethod
    def load(cls, checkpoint: str | os.PathLike[str], encoder: str | os.PathLike[str] | ObservationEncoder | None = None
             ) -> DrivingPolicy:
        """Load a trainer checkpoint; the encoder defaults to the one the checkpoint names
        (if that file exists) else the shipped one."""
        payload = load_checkpoint(checkpoint)
        meta = payload["crrl_mj"]
        actor = build_actor(meta["train_cfg"], str(checkpoint))
        try:
            actor.load_state_dict(payload["actor_state_dict"])
        except RuntimeError as exc:
            raise ValueError(f"{checkpoint}: actor_state_dict does not match its train_cfg's actor: "
                             f"{_first_line(exc)}") from None
        if not isinstance(encoder, ObservationEncoder):
            if encoder is None:
                named = meta.get("encoder")
                encoder = named if named and Path(named).is_file() else None
            encoder = ObservationEncoder(encoder)
        return cls(actor, encoder, path=Path(checkpoint), metadata={k: v for k, v in meta.items() if k != "rng"})

    def observe(self, segmentation: np.ndarray, nav: np.ndarray) -> torch.Tensor:
        return self.encoder(segmentation, nav)

    def act_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic actions for (B, 100) observations (unclipped, as rsl-rl's actor)."""
        with torch.inference_mode():
            return self.actor(TensorDict({OBS_GROUP: obs}, batch_size=[obs.shape[0]]))

    def act(self, segmentation: np.ndarray, nav: np.ndarray) -> np.ndarray:
        """(B, 80, 160, 3) uint8 + (B, 5) -> (B, 2) float32 (steer, throttle) in [-1, 1]."""
        a = self.act_obs(self.observe(segmentation, nav))
        return np.clip(a.numpy().astype(np.float32), -1.0, 1.0)
