"""Exported drivers (TorchScript / ONNX) compute the same actions as DrivingPolicy."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from crrl_mj.train import artifacts
from crrl_mj.train.export import export_driver
from crrl_mj.train.policy import DrivingPolicy


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(0)
    seg = rng.integers(0, 256, size=(3, 80, 160, 3), dtype=np.uint8)
    nav = rng.normal(size=(3, 5)).astype(np.float32)
    return seg, nav


@pytest.fixture
def exact_encoder(monkeypatch):
    """The export holds the float32 encoder: compare with DrivingPolicy on the exact path (its
    default is an approximate path, see ObservationEncoder)."""
    monkeypatch.setenv("CRRL_ENCODER_PRECISION", "fp32")


def test_torchscript_export_matches_policy(tmp_path, frames, exact_encoder):
    seg, nav = frames
    path = export_driver(artifacts.shipped_driver_path(), tmp_path / "driver_ts.pt", "torchscript")
    module = torch.jit.load(str(path))
    got = module(torch.from_numpy(seg), torch.from_numpy(nav)).numpy()
    want = DrivingPolicy.load(artifacts.shipped_driver_path()).act(seg, nav)
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert np.all(np.abs(got) <= 1.0)


def test_onnx_export_matches_policy(tmp_path, frames, exact_encoder):
    from onnx import reference as onnx_reference  # onnx comes with rsl-rl-lib
    seg, nav = frames
    path = export_driver(artifacts.shipped_driver_path(), tmp_path / "driver.onnx", "onnx")
    session = onnx_reference.ReferenceEvaluator(str(path))
    (got,) = session.run(None, {"segmentation": seg[:2], "nav": nav[:2]})
    want = DrivingPolicy.load(artifacts.shipped_driver_path()).act(seg[:2], nav[:2])
    np.testing.assert_allclose(got, want, atol=1e-4)


def test_export_cli_refuses_existing_output_and_bad_format(tmp_path):
    existing = tmp_path / "taken.pt"
    existing.write_bytes(b"keep me")
    base = [sys.executable, "-m", "crrl_mj.train.export", f"checkpoint={artifacts.shipped_driver_path()}"]
    r = subprocess.run([*base, f"out={existing}"], capture_output=True, text=True)
    assert r.returncode == 1 and "exists" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert existing.read_bytes() == b"keep me"
    r = subprocess.run([*base, f"out={tmp_path / 'x.pt'}", "format=tflite"], capture_output=True, text=True)
    assert r.returncode == 1 and "tflite" in r.stderr and not (tmp_path / "x.pt").exists()
