"""Checkpoints are data (RELIABILITY rows 20-22, 26-27): a class name, a size or a number in a
file never decides what code runs, a damaged torch file is refused in one line naming it, the
shipped artefacts are checked against their recorded digests, and a run folder runs one
process at a time.

A payload here names ``crrl_gadget:run``: a module put on ``sys.path`` that creates a marker
file when it is imported, so "nothing was imported by a name from the file" is checked, not
assumed; the payload files carry a valid digest (an attacker can compute one), so it is the
schema that refuses them."""

from __future__ import annotations

import copy
import io
import json
import os
import subprocess
import sys

import pytest
import torch

from crrl_mj import digest
from crrl_mj.train import artifacts
from crrl_mj.train.policy import DrivingPolicy, load_checkpoint
from crrl_mj.train.schema import TrainConfigSchemaError, validate_train_cfg
from crrl_mj.train.trainer import atomic_torch_save, default_train_cfg

GADGET = "crrl_gadget:run"


@pytest.fixture
def gadget(tmp_path, monkeypatch):
    """``crrl_gadget`` on sys.path: importing it creates ``marker``."""
    marker = tmp_path / "gadget_ran"
    (tmp_path / "crrl_gadget.py").write_text(f"open({str(marker)!r}, 'w').close()\nrun = print\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(tmp_path), os.environ.get("PYTHONPATH")) if p))
    yield marker
    sys.modules.pop("crrl_gadget", None)


@pytest.fixture(scope="module")
def driver_payload():
    return load_checkpoint(artifacts.shipped_driver_path())


def _set(cfg: dict, dotted: str, value) -> None:
    keys = dotted.split(".")
    for k in keys[:-1]:
        cfg = cfg[k]
    cfg[keys[-1]] = value


#: (key path in train_cfg, value) of crafted configs; every one must be refused unbuilt
PAYLOADS = [
    ("actor.distribution_cfg.class_name", GADGET),
    ("algorithm.class_name", GADGET),
    ("actor.class_name", "crrl_gadget.run"),
    ("critic.class_name", "os:system"),
    ("actor.distribution_cfg.class_name", "subprocess:Popen"),
    ("actor.activation", GADGET),
    ("actor.cnn_cfg", {"class_name": GADGET}),  # a key the schema does not have
    ("algorithm.rnd_cfg", {"class_name": GADGET}),
    ("obs_groups.actor", [GADGET]),
    ("actor.hidden_dims", [10**9]),  # a multi-gigabyte layer
    ("actor.hidden_dims", [65_536] * 16),  # every layer allowed, 256 GB of weights together
    ("actor.distribution_cfg.init_std", float("nan")),
    ("algorithm.learning_rate", float("inf")),
    ("num_steps_per_env", True),
]


def _crafted(path, payload, key, value):
    bad = copy.deepcopy(payload)
    _set(bad["crrl_mj"]["train_cfg"], key, value)
    return atomic_torch_save(bad, path)


@pytest.mark.parametrize(("key", "value"), PAYLOADS, ids=[k for k, _ in PAYLOADS])
def test_a_crafted_train_cfg_is_refused_before_anything_is_built(key, value, tmp_path, gadget, driver_payload):
    path = _crafted(tmp_path / "evil.pt", driver_payload, key, value)
    for load in (load_checkpoint, DrivingPolicy.load):
        with pytest.raises(TrainConfigSchemaError) as info:
            load(path)
        message = str(info.value)
        assert "\n" not in message and str(path) in message and key.split(".")[-1] in message, message
    assert not gadget.exists()


def test_unknown_checkpoint_entries_and_non_tensor_weights_are_refused(tmp_path, driver_payload):
    extra = dict(copy.deepcopy(driver_payload), hook={"class_name": GADGET})
    with pytest.raises(ValueError, match="unknown checkpoint entry 'hook'"):
        load_checkpoint(atomic_torch_save(extra, tmp_path / "a.pt"))
    weights = copy.deepcopy(driver_payload)
    weights["actor_state_dict"]["mlp.0.weight"] = [1.0, 2.0]
    with pytest.raises(ValueError, match="not a tensor"):
        load_checkpoint(atomic_torch_save(weights, tmp_path / "b.pt"))


def test_every_entry_point_refuses_a_crafted_checkpoint(tmp_path, gadget, driver_payload, capsys):
    import gymnasium as gym

    import crrl_mj  # noqa: F401  (registers the Gymnasium ids)
    from crrl_mj.envs import rollout
    from crrl_mj.train import export

    evil = _crafted(tmp_path / "evil.pt", driver_payload, "actor.distribution_cfg.class_name", GADGET)
    with pytest.raises(ValueError, match="not allowed"):
        export.export_driver(evil, tmp_path / "x.ts")
    with pytest.raises(ValueError, match="not allowed"):
        gym.make("crrl_mj/Straight-v0", v1_driver="pretrained", v1_checkpoint=str(evil))
    for main, argv in ((export.main, [f"checkpoint={evil}", f"out={tmp_path / 'y.ts'}"]),
                       (rollout.main, ["task=straight", "camera=true", f"policy={evil}", f"out={tmp_path / 'r'}"])):
        from crrl_mj.cli import run_cli

        assert run_cli(main, argv) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "not allowed" in err[0], err
    assert not gadget.exists() and not (tmp_path / "x.ts").exists() and not (tmp_path / "r").exists()


@pytest.mark.parametrize("module", ["crrl_mj.train", "crrl_mj.eval"])
def test_the_train_and_eval_clis_refuse_a_crafted_pretrained_in_one_line(module, tmp_path, gadget, driver_payload):
    evil = _crafted(tmp_path / "evil.pt", driver_payload, "algorithm.class_name", GADGET)
    out = tmp_path / "out"
    args = ["task=straight"] if module == "crrl_mj.train" else ["conditions=[A]", "scenarios=[straight]"]
    proc = subprocess.run([sys.executable, "-m", module, *args, f"pretrained={evil}", f"out={out}"],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(lines) == 1 and "not allowed" in lines[0], proc.stderr[-2000:]
    assert not gadget.exists() and not out.exists()


def test_a_resumed_config_json_is_checked(tmp_path, gadget, driver_payload):
    """resume= takes the run's config.json: an unknown key, a wrong type or a crafted
    pretrained checkpoint named there is refused in one line."""
    evil = _crafted(tmp_path / "evil.pt", driver_payload, "actor.class_name", GADGET)
    from dataclasses import asdict

    from crrl_mj.train.config import TrainConfig

    base = json.loads(json.dumps(asdict(TrainConfig()), default=list))
    cases = {"unknown": dict(base, hook="x"), "type": dict(base, lr="1e-4"),
             "pretrained": dict(base, pretrained=str(evil)), "lr": dict(base, lr=float("inf"))}
    for name, config in cases.items():
        run = tmp_path / name
        run.mkdir()
        (run / "config.json").write_text(json.dumps({"config": config}))
        proc = subprocess.run([sys.executable, "-m", "crrl_mj.train", f"resume={run}"], capture_output=True,
                              text=True, timeout=300, cwd=tmp_path)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 1 and len(lines) == 1, (name, proc.stderr[-2000:])
        assert {"unknown": "hook", "type": "lr=", "pretrained": "not allowed", "lr": "lr=inf"}[name] in lines[0]
    assert not gadget.exists()


def test_schema_accepts_the_project_configs():
    for stage in ("pretrain", "causal"):
        validate_train_cfg(default_train_cfg(stage=stage))


# ---------------------------------------------------------------------------------- digests
def _flips(data: bytes) -> list[int]:
    """Positions across the file: the zip header, the pickle, tensor bytes, the end record,
    the digest itself."""
    n = len(data)
    return sorted({14, 200, n // 3, n // 2, n - 200, n - 95, n - 60, n - 3})


def _assert_refused(load, path, data, exc_type=ValueError):
    for i in _flips(data):
        bad = bytearray(data)
        bad[i] ^= 0x04
        path.write_bytes(bytes(bad))
        with pytest.raises(exc_type) as info:
            load(path)
        message = str(info.value)
        assert "damaged" in message and str(path) in message and "\n" not in message, (i, message)


def test_flipped_checkpoints_are_refused_as_damaged(tmp_path, driver_payload):
    good = atomic_torch_save(driver_payload, tmp_path / "last.pt")
    data = good.read_bytes()
    assert digest.embedded_digest(data) is not None
    load_checkpoint(good)
    _assert_refused(load_checkpoint, tmp_path / "flipped.pt", data)


def test_flipped_encoder_files_are_refused_as_damaged(tmp_path, encoder_file):
    from crrl_mj.perception import FrozenEncoder
    from crrl_mj.perception.encoder import EncoderFileError

    data = encoder_file.read_bytes()
    FrozenEncoder.load(encoder_file)
    _assert_refused(FrozenEncoder.load, tmp_path / "encoder.pt", data, EncoderFileError)


def test_flipped_exports_are_refused_as_damaged(tmp_path):
    from crrl_mj.train.export import export_driver, load_exported

    path = export_driver(artifacts.shipped_driver_path(), tmp_path / "driver_ts.pt", "torchscript")
    data = path.read_bytes()
    load_exported(path)
    torch.jit.load(str(path))  # still a plain TorchScript file for torch.jit.load
    _assert_refused(load_exported, tmp_path / "flipped_ts.pt", data)


def test_onnx_digest_file(tmp_path):
    path = tmp_path / "m.onnx"
    path.write_bytes(b"onnx model bytes")
    digest.write_sidecar(path)
    assert digest.check_sidecar(path) == b"onnx model bytes"
    path.write_bytes(b"onnx model bytez")
    with pytest.raises(digest.DamagedFileError, match="damaged"):
        digest.check_sidecar(path)


def test_shipped_artefacts_match_their_recorded_digests(tmp_path, monkeypatch, capsys):
    import shutil

    sums = digest.shipped_sums()
    assert set(sums) == {"driver.pt", "encoder.pt"}
    load_checkpoint(artifacts.shipped_driver_path())
    assert capsys.readouterr().err == ""  # verified by SHA256SUMS: no warning
    # a damaged copy in the shipped folder is refused (the folder stands in for crrl_mj/artifacts)
    shipped = tmp_path / "artifacts"
    shipped.mkdir()
    shutil.copy(digest.SHIPPED_SUMS, shipped / "SHA256SUMS")
    data = artifacts.shipped_driver_path().read_bytes()
    monkeypatch.setattr(digest, "SHIPPED_DIR", shipped.resolve())
    monkeypatch.setattr(digest, "SHIPPED_SUMS", shipped / "SHA256SUMS")
    bad = bytearray(data)
    bad[len(bad) // 2] ^= 0x01
    (shipped / "driver.pt").write_bytes(bytes(bad))
    with pytest.raises(digest.DigestMismatchError, match="shipped checkpoint damaged"):
        load_checkpoint(shipped / "driver.pt")


def test_a_file_from_before_digests_loads_with_one_warning_and_converts(tmp_path, driver_payload, capsys):
    from crrl_mj.train.convert_checkpoint import main as convert_main

    old = tmp_path / "old.pt"
    torch.save(driver_payload, old)  # the layout written before digests
    load_checkpoint(old)
    load_checkpoint(old)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no SHA-256 digest" in err[0] and "--add-digest" in err[0]
    new = tmp_path / "new.pt"
    assert convert_main(["--add-digest", str(old), str(new)]) == 0
    capsys.readouterr()
    assert new.read_bytes()[: len(old.read_bytes()) - 2] == old.read_bytes()[:-2]  # same bytes + digest
    got = load_checkpoint(new)
    assert capsys.readouterr().err == ""
    for k, v in driver_payload["actor_state_dict"].items():
        assert torch.equal(got["actor_state_dict"][k], v)
    assert convert_main(["--add-digest", str(new), str(tmp_path / "again.pt")]) == 1  # already has one


def test_resume_of_a_flipped_last_pt_is_refused(tmp_path, driver_payload):
    from crrl_mj.train.trainer import check_resume_folder

    folder = tmp_path / "run" / "checkpoints"
    full = copy.deepcopy(driver_payload)
    last = atomic_torch_save(full, folder / "last.pt")
    data = bytearray(last.read_bytes())
    data[len(data) // 2] ^= 0x01
    last.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="cannot resume.*damaged"):
        check_resume_folder(tmp_path / "run")


# ------------------------------------------------------------------------- --trust converts
def _torch_file_with_pickle(path, pickle_bytes: bytes):
    """A torch zip file whose data.pkl is ``pickle_bytes`` (a crafted old checkpoint)."""
    import zipfile

    buf = io.BytesIO()
    torch.save({"x": 1}, buf)
    src = zipfile.ZipFile(io.BytesIO(buf.getvalue()))
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            data = pickle_bytes if info.filename.endswith("data.pkl") else src.read(info)
            dst.writestr(info.filename, data)
    return path


@pytest.mark.parametrize("global_ref", [b"subprocess\nPopen", b"zipfile\nZipFile", b"numpy.f2py\nscalar",
                                        b"numpy.crrl_gadget\n_reconstruct", b"pathlib\nPath.write_text"])
def test_convert_trust_decodes_only_exact_data_globals(global_ref, tmp_path, gadget):
    from crrl_mj.train.convert_checkpoint import main as convert_main

    marker = tmp_path / "popen_ran"
    payload = b"\x80\x02c" + global_ref + b"\n(V" + str(marker).encode() + b"\ntR."
    old = _torch_file_with_pickle(tmp_path / "old.pt", payload)
    before = set(sys.modules)
    assert convert_main([str(old), str(tmp_path / "new.pt"), "--trust"]) == 1
    assert not marker.exists() and not (tmp_path / "new.pt").exists()
    assert not {m for m in set(sys.modules) - before if m.startswith(("numpy.f2py", "numpy.crrl"))}
