"""``python -m crrl_mj.train.export``: a trained driver as one self-contained TorchScript or ONNX file.

The exported module is the whole policy a deployment needs: the frozen VAE encoder (BatchNorm
folded, posterior mean) followed by the actor's deterministic output (rsl-rl's ``as_jit`` /
``as_onnx`` view of the MLP), clipped to the action box::

    actions = module(segmentation, nav)
    # segmentation: (B, 80, 160, 3) uint8 CityScapes-coloured frames (the env's observation)
    # nav:          (B, 5) float32 nav features
    # actions:      (B, 2) float32 (steer, throttle) in [-1, 1]

It computes the same actions as :meth:`crrl_mj.train.policy.DrivingPolicy.act` (tested to float
rounding). TorchScript files load with ``torch.jit.load`` (no crrl_mj needed); ONNX files
(opset 18) with any ONNX runtime, inputs named ``segmentation`` and ``nav``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from crrl_mj.cli import CliError, parse_key_values, run_cli
from crrl_mj.train.policy import DrivingPolicy, fuse_encoder

FORMATS = ("torchscript", "onnx")


class ExportedDriver(nn.Module):
    """Encoder + actor as one module: ``(segmentation uint8, nav) -> clipped (steer, throttle)``."""

    def __init__(self, policy: DrivingPolicy) -> None:
        super().__init__()
        self.encoder = fuse_encoder(policy.encoder.encoder.module)
        self.actor = policy.actor.as_jit()

    def forward(self, segmentation: torch.Tensor, nav: torch.Tensor) -> torch.Tensor:
        x = segmentation.permute(0, 3, 1, 2).to(torch.float32)
        latent = self.encoder(x)
        actions = self.actor(torch.cat([latent, nav.to(torch.float32)], dim=1))
        return torch.clamp(actions, -1.0, 1.0)


def export_driver(checkpoint: str | Path, out: str | Path, fmt: str = "torchscript") -> Path:
    """Write ``checkpoint``'s driver (with the encoder it names) to ``out`` in ``fmt``."""
    if fmt not in FORMATS:
        raise CliError(f"format={fmt!r} is not allowed; choose one of: {', '.join(FORMATS)}")
    checkpoint, out = Path(checkpoint), Path(out)
    if out.resolve() == checkpoint.resolve():
        raise CliError(f"out={out} is the input checkpoint; choose another path")
    if out.exists():
        raise CliError(f"out={out} exists; choose a new path (nothing is overwritten)")
    module = ExportedDriver(DrivingPolicy.load(checkpoint)).eval()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    try:
        if fmt == "torchscript":
            import io

            from crrl_mj.digest import with_digest

            buf = io.BytesIO()
            torch.jit.save(torch.jit.script(module), buf)
            tmp.write_bytes(with_digest(buf.getvalue()))  # the file's SHA-256 in its zip comment
        else:
            seg = torch.zeros(1, 80, 160, 3, dtype=torch.uint8)
            nav = torch.zeros(1, 5)
            with warnings.catch_warnings():
                # the TorchScript-based exporter is the one that needs no onnxscript: we choose it
                warnings.simplefilter("ignore", DeprecationWarning)
                torch.onnx.export(module, (seg, nav), str(tmp), opset_version=18, dynamo=False,
                                  input_names=["segmentation", "nav"], output_names=["actions"],
                                  dynamic_axes={"segmentation": {0: "batch"}, "nav": {0: "batch"},
                                                "actions": {0: "batch"}})
        tmp.replace(out)
        if fmt == "onnx":  # protobuf has no comment field: the digest goes next to the file
            from crrl_mj.digest import write_sidecar

            write_sidecar(out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


def load_exported(path: str | Path):
    """An exported driver, its SHA-256 digest checked first (``DamagedFileError`` naming the file
    and "damaged" otherwise): a TorchScript file as its ``torch.jit`` module, an ONNX file
    (``.onnx``; digest in ``<file>.sha256``) as its bytes for an ONNX runtime."""
    import io

    from crrl_mj.digest import check_sidecar, verified_bytes

    path = Path(path)
    if path.suffix == ".onnx":
        return check_sidecar(path, what="ONNX export")
    return torch.jit.load(io.BytesIO(verified_bytes(path, what="TorchScript export")), map_location="cpu")


@dataclass
class ExportConfig:
    checkpoint: str = field(default="", metadata={"help": "trainer checkpoint or shipped driver.pt (required)"})
    out: str = field(default="", metadata={"help": "output file, must not exist (required)"})
    format: str = field(default="torchscript", metadata={"help": "torchscript | onnx"})

    def __post_init__(self) -> None:
        for name in ("checkpoint", "out"):
            if not getattr(self, name):
                raise ValueError(f"{name}= is required")
        if self.format not in FORMATS:
            raise ValueError(f"format={self.format!r} is not allowed; choose one of: {', '.join(FORMATS)}")
        if not Path(self.checkpoint).is_file():
            raise ValueError(f"checkpoint={self.checkpoint!r}: no such file")


def main(argv: list[str]) -> int:
    cfg = parse_key_values(argv, ExportConfig, prog="python -m crrl_mj.train.export", doc=__doc__ or "")
    try:
        path = export_driver(cfg.checkpoint, cfg.out, cfg.format)
    except (OSError, ValueError, RuntimeError) as exc:  # RuntimeError: EncoderFileError
        raise CliError(str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None
    print(f"wrote {path} ({cfg.format}; inputs: segmentation (B,80,160,3) uint8, nav (B,5) float32)")
    return 0


def cli() -> int:
    """Console-script entry point."""
    return run_cli(main)


__all__ = ["FORMATS", "ExportConfig", "ExportedDriver", "export_driver", "load_exported", "main"]

if __name__ == "__main__":
    raise SystemExit(run_cli(main))
