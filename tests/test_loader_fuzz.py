"""Property-based fuzzing of the file loaders (hypothesis): checkpoints, frozen encoders,
TorchScript exports, run configs and MCAP logs.

For random bytes and for random valid-looking structures (plain data with the project's key
names, class names that point at a module which marks its own import, tensors), every loader
either loads a file that fits its schema or refuses it with ONE line; nothing is imported by a
name from a file, and a file changed after it was written (one byte) never loads silently.
Example counts are bounded (``CRRL_FUZZ_EXAMPLES``, default 25) so the file runs in seconds.
"""

from __future__ import annotations

import copy
import os
import sys
import warnings

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

FUZZ = settings(max_examples=int(os.environ.get("CRRL_FUZZ_EXAMPLES", "25")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
GADGET_MODULE = "crrl_fuzz_gadget"


@pytest.fixture(scope="module")
def gadget(tmp_path_factory):
    """A module on sys.path that creates ``marker`` when imported: if any loader imported a
    name from a file, the marker would appear."""
    folder = tmp_path_factory.mktemp("gadget")
    marker = folder / "imported"
    (folder / f"{GADGET_MODULE}.py").write_text(f"open({str(marker)!r}, 'w').close()\nrun = print\n")
    sys.path.insert(0, str(folder))
    yield marker
    sys.path.remove(str(folder))
    sys.modules.pop(GADGET_MODULE, None)


def _one_line(exc: BaseException) -> None:
    message = str(exc).strip()
    assert message and "\n" not in message and "Traceback" not in message, repr(message)


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory):
    """A valid (tiny) trainer checkpoint with its digest: 8-unit MLPs."""
    from crrl_mj.train.policy import build_actor
    from crrl_mj.train.trainer import CHECKPOINT_FORMAT, atomic_torch_save, default_train_cfg

    cfg = default_train_cfg(stage="pretrain", num_steps_per_env=4)
    for part in ("actor", "critic"):
        cfg[part]["hidden_dims"] = [8]
    actor = build_actor(cfg)
    payload = {"actor_state_dict": actor.state_dict(), "iter": 0, "infos": None,
               "crrl_mj": {"format": CHECKPOINT_FORMAT, "iteration": 0, "seed": 0, "train_cfg": cfg,
                           "encoder": None, "metadata": {}}}
    path = tmp_path_factory.mktemp("ckpt") / "small.pt"
    atomic_torch_save(payload, path)
    return path, payload


_NAMES = st.sampled_from([f"{GADGET_MODULE}:run", f"{GADGET_MODULE}.run", "os:system", "subprocess:Popen",
                          "builtins:eval", "PPO", "MLPModel", "GaussianDistribution", "tanh", "policy", ""])
_KEYS = st.sampled_from(["actor_state_dict", "critic_state_dict", "crrl_mj", "train_cfg", "algorithm", "actor",
                         "critic", "class_name", "distribution_cfg", "hidden_dims", "activation", "format",
                         "config", "state_dict", "version", "metadata", "obs_groups", "num_steps_per_env",
                         "learning_rate", "init_std", "latent_dim", "hidden_dim", "recon", "iter", "x"])
_LEAF = st.one_of(st.none(), st.booleans(), st.integers(-2**40, 2**40), st.just(10**400), st.floats(allow_nan=True),
                  _NAMES,
                  st.text(max_size=8), st.just(torch.zeros(2)), st.just(torch.ones(3, dtype=torch.int64)))
_STRUCT = st.recursive(_LEAF, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                      st.dictionaries(_KEYS, inner, max_size=5)), max_leaves=25)
#: a config path inside train_cfg and a value to put there
_MUTATION = st.tuples(st.sampled_from(["algorithm", "actor", "critic", "actor.distribution_cfg", "obs_groups", ""]),
                      _KEYS, _STRUCT)


def _loaders():
    from crrl_mj.perception import FrozenEncoder
    from crrl_mj.train.export import load_exported
    from crrl_mj.train.policy import load_checkpoint

    return {"checkpoint": load_checkpoint, "encoder": FrozenEncoder.load, "export": load_exported}


@FUZZ
@given(data=st.binary(max_size=4096), prefix=st.sampled_from([b"", b"PK\x03\x04", b"\x80\x02", b"\x89MCAP0\r\n"]))
def test_random_bytes_are_refused_in_one_line(data, prefix, tmp_path_factory, gadget):
    from crrl_mj.telemetry import TelemetryFileError, TruncatedFileWarning, summarize

    path = tmp_path_factory.mktemp("bytes") / "file.pt"
    path.write_bytes(prefix + data)
    for _name, load in _loaders().items():
        with pytest.raises((ValueError, RuntimeError)) as info:
            load(path)
        _one_line(info.value)
    mcap = path.with_suffix(".mcap")
    mcap.write_bytes(prefix + data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TruncatedFileWarning)  # a random tail reads as a cut file
            summarize(mcap)
    except TelemetryFileError as exc:
        _one_line(exc)
    assert not gadget.exists()


@FUZZ
@given(payload=_STRUCT)
def test_random_structures_load_only_when_they_fit_the_schema(payload, tmp_path_factory, gadget):
    from crrl_mj.train.trainer import atomic_torch_save

    path = tmp_path_factory.mktemp("struct") / "file.pt"
    atomic_torch_save(payload, path)  # a valid digest: the schema has to refuse it
    for name, load in _loaders().items():
        if name == "export":
            continue  # not a TorchScript archive: torch.jit refuses it (checked in the bytes test)
        with pytest.raises((ValueError, RuntimeError)) as info:
            load(path)
        _one_line(info.value)
    assert not gadget.exists()


@FUZZ
@given(mutations=st.lists(_MUTATION, min_size=1, max_size=3))
def test_mutated_train_configs_are_refused_or_build_only_allowed_classes(mutations, small_checkpoint,
                                                                         tmp_path_factory, gadget):
    from crrl_mj.train.policy import build_actor, load_checkpoint
    from crrl_mj.train.schema import ALGORITHM_CLASSES, MODEL_CLASSES, resolved_train_cfg
    from crrl_mj.train.trainer import atomic_torch_save

    _, payload = small_checkpoint
    bad = copy.deepcopy(payload)
    cfg = bad["crrl_mj"]["train_cfg"]
    for where, key, value in mutations:
        node = cfg
        for part in filter(None, where.split(".")):
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node[key] = value
    path = tmp_path_factory.mktemp("mutated") / "file.pt"
    atomic_torch_save(bad, path)
    try:
        loaded = load_checkpoint(path)
    except ValueError as exc:
        _one_line(exc)
    else:
        resolved = resolved_train_cfg(loaded["crrl_mj"]["train_cfg"])
        allowed = {f() for f in (*ALGORITHM_CLASSES.values(), *MODEL_CLASSES.values())}
        assert resolved["algorithm"]["class_name"] in allowed and resolved["actor"]["class_name"] in allowed
        try:
            build_actor(loaded["crrl_mj"]["train_cfg"])
        except (ValueError, RuntimeError) as exc:  # e.g. the weights no longer fit the widths
            _one_line(exc)
    assert not gadget.exists()


@FUZZ
@given(position=st.floats(0.0, 1.0), bit=st.integers(0, 7))
def test_a_changed_byte_never_loads_silently(position, bit, small_checkpoint, tmp_path_factory):
    from crrl_mj.train.policy import load_checkpoint

    good, _ = small_checkpoint
    data = bytearray(good.read_bytes())
    i = min(int(position * len(data)), len(data) - 1)
    data[i] ^= 1 << bit
    path = tmp_path_factory.mktemp("flip") / "file.pt"
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="damaged") as info:
        load_checkpoint(path)
    _one_line(info.value)


@FUZZ
@given(saved=st.dictionaries(st.sampled_from(["task", "lr", "episodes", "stages", "pretrained", "out", "hook",
                                               "worlds", "seed", "encoder"]), _STRUCT, max_size=5))
def test_random_run_configs_are_checked(saved, tmp_path_factory):
    import json

    from crrl_mj.train.config import load_saved_config

    path = tmp_path_factory.mktemp("cfg") / "config.json"
    path.write_text(json.dumps({"config": saved}, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    try:
        load_saved_config(path)
    except ValueError as exc:
        _one_line(exc)
