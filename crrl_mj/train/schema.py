"""The schema of a training config held in data (a checkpoint's ``train_cfg``), checked before
anything is built from it.

rsl-rl's configs name classes by string (``class_name``) and rsl-rl imports whatever a string
names (``resolve_callable`` accepts ``"module:attr"``), so a config read from a file could name
``os:system``. Nothing read from a file reaches that: :func:`validate_train_cfg` accepts only
the project's layout (the keys :func:`crrl_mj.train.trainer.default_train_cfg` writes), numbers
in range, names from fixed allowlists, and :func:`resolved_train_cfg` replaces each allowed
``class_name`` by the class the project maps it to, so rsl-rl gets classes, never strings.

Errors are :class:`TrainConfigSchemaError` (a ``ValueError``) with one line naming the source,
the key path, the bad value and what is allowed.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping
from typing import Any

#: rsl-rl activation names the project's MLPs may use (rsl_rl.utils.resolve_nn_activation)
ACTIVATIONS = ("elu", "selu", "relu", "crelu", "lrelu", "tanh", "sigmoid", "softplus", "gelu", "swish", "mish",
               "identity")
OBS_GROUP_NAMES = ("policy",)
MAX_HIDDEN_LAYERS = 16
MAX_LAYER_WIDTH = 65_536
MAX_HIDDEN_WEIGHTS = 50_000_000
"""Bound on the weights between hidden layers (sum of width_i x width_i+1): ~200 MB of float32,
100x the paper's 500-300-100 MLP; a file asking for more would exhaust memory while the model is
built, before its weights could be compared with the file's."""
MAX_STEPS_PER_ENV = 1_000_000


def _ppo() -> type:
    from rsl_rl.algorithms import PPO

    return PPO


def _executed_action_ppo() -> type:
    from crrl_mj.train.ppo import ExecutedActionPPO

    return ExecutedActionPPO


def _mlp_model() -> type:
    from rsl_rl.models import MLPModel

    return MLPModel


def _gaussian() -> type:
    from rsl_rl.modules.distribution import GaussianDistribution

    return GaussianDistribution


#: class names a config may hold, each mapped by the project to its class (imported by the
#: project's own code, never by the string)
ALGORITHM_CLASSES: dict[str, Callable[[], type]] = {
    "PPO": _ppo,
    "crrl_mj.train.ppo:ExecutedActionPPO": _executed_action_ppo,
}
MODEL_CLASSES: dict[str, Callable[[], type]] = {"MLPModel": _mlp_model}
DISTRIBUTION_CLASSES: dict[str, Callable[[], type]] = {"GaussianDistribution": _gaussian}


class TrainConfigSchemaError(ValueError):
    """A training config (from a checkpoint or a run folder) outside the project's schema."""


def _fail(source: str, key: str, value: Any, allowed: str) -> TrainConfigSchemaError:
    shown = repr(value)
    if len(shown) > 80:
        shown = shown[:77] + "..."
    return TrainConfigSchemaError(f"{source}: {key}={shown} is not allowed ({allowed}); refused before anything was built")


def _number(source: str, key: str, value: Any, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False, integer: bool = False) -> None:
    kind = int if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kind) or (isinstance(value, float) and not math.isfinite(value)):
        raise _fail(source, key, value, "an integer" if integer else "a finite number")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise _fail(source, key, value, f"{'>' if lo_open else '>='} {lo}")
    if hi is not None and value > hi:
        raise _fail(source, key, value, f"<= {hi}")


def _choice(source: str, key: str, value: Any, allowed: tuple[str, ...] | Mapping[str, Any]) -> None:
    if not isinstance(value, str) or value not in allowed:
        raise _fail(source, key, value, "one of: " + ", ".join(allowed))


def _bool(source: str, key: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise _fail(source, key, value, "true or false")


def _keys(source: str, prefix: str, value: Any, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> None:
    if not isinstance(value, dict):
        raise _fail(source, prefix, type(value).__name__, "a mapping")
    for key in value:
        if not isinstance(key, str) or key not in required + optional:
            raise _fail(source, f"{prefix}.{key}", value[key], "no such key; keys: " + ", ".join(required + optional))
    missing = [k for k in required if k not in value]
    if missing:
        raise TrainConfigSchemaError(f"{source}: {prefix} lacks {', '.join(missing)}; refused before anything was built")


_ALGORITHM_NUMBERS = {
    # key: (lo, hi, lo_open, integer)
    "learning_rate": (0.0, 1.0, True, False),
    "gamma": (0.0, 1.0, False, False),
    "lam": (0.0, 1.0, False, False),
    "clip_param": (0.0, 10.0, True, False),
    "entropy_coef": (0.0, 100.0, False, False),
    "value_loss_coef": (0.0, 100.0, False, False),
    "num_learning_epochs": (1, 10_000, False, True),
    "num_mini_batches": (1, 1_000_000, False, True),
    "max_grad_norm": (0.0, 1e6, True, False),
    "desired_kl": (0.0, 100.0, True, False),
}
_ALGORITHM_BOOLS = ("use_clipped_value_loss", "normalize_advantage_per_mini_batch")


def _model(source: str, prefix: str, cfg: Any, *, actor: bool) -> None:
    optional = ("obs_normalization", "distribution_cfg") if actor else ("obs_normalization",)
    _keys(source, prefix, cfg, ("class_name", "hidden_dims", "activation"), optional)
    _choice(source, f"{prefix}.class_name", cfg["class_name"], MODEL_CLASSES)
    dims = cfg["hidden_dims"]
    if not isinstance(dims, (list, tuple)) or not 1 <= len(dims) <= MAX_HIDDEN_LAYERS:
        raise _fail(source, f"{prefix}.hidden_dims", dims, f"a list of 1 to {MAX_HIDDEN_LAYERS} layer widths")
    for i, width in enumerate(dims):
        _number(source, f"{prefix}.hidden_dims[{i}]", width, lo=1, hi=MAX_LAYER_WIDTH, integer=True)
    weights = sum(int(a) * int(b) for a, b in zip(dims[:-1], dims[1:], strict=False))
    if weights > MAX_HIDDEN_WEIGHTS:
        raise _fail(source, f"{prefix}.hidden_dims", dims,
                    f"layers with at most {MAX_HIDDEN_WEIGHTS:,} weights between them (asks for {weights:,})")
    _choice(source, f"{prefix}.activation", cfg["activation"], ACTIVATIONS)
    if "obs_normalization" in cfg:
        _bool(source, f"{prefix}.obs_normalization", cfg["obs_normalization"])
    if actor:
        dist = cfg.get("distribution_cfg")
        if dist is None:
            raise TrainConfigSchemaError(f"{source}: {prefix} lacks distribution_cfg; refused before anything was built")
        _keys(source, f"{prefix}.distribution_cfg", dist, ("class_name", "init_std"), ("learn_std", "std_type"))
        _choice(source, f"{prefix}.distribution_cfg.class_name", dist["class_name"], DISTRIBUTION_CLASSES)
        _number(source, f"{prefix}.distribution_cfg.init_std", dist["init_std"], lo=0.0, hi=1e3, lo_open=True)
        if "learn_std" in dist:
            _bool(source, f"{prefix}.distribution_cfg.learn_std", dist["learn_std"])
        if "std_type" in dist:
            _choice(source, f"{prefix}.distribution_cfg.std_type", dist["std_type"], ("scalar", "log"))


def validate_train_cfg(cfg: Any, source: str = "train_cfg") -> None:
    """``TrainConfigSchemaError`` (one line, naming ``source`` and the key) unless ``cfg`` is an
    rsl-rl 5.x config of the project's layout: the algorithm, actor, critic and distribution
    ``class_name`` from :data:`ALGORITHM_CLASSES` / :data:`MODEL_CLASSES` /
    :data:`DISTRIBUTION_CLASSES`, every number finite and in range, no other key."""
    _keys(source, "train_cfg", cfg, ("algorithm", "actor", "critic", "num_steps_per_env"),
          ("obs_groups", "save_interval", "check_for_nan"))
    alg = cfg["algorithm"]
    _keys(source, "train_cfg.algorithm", alg, ("class_name", "learning_rate"),
          ("schedule", *(k for k in _ALGORITHM_NUMBERS if k != "learning_rate"), *_ALGORITHM_BOOLS))
    _choice(source, "train_cfg.algorithm.class_name", alg["class_name"], ALGORITHM_CLASSES)
    for key, (lo, hi, lo_open, integer) in _ALGORITHM_NUMBERS.items():
        if key in alg:
            _number(source, f"train_cfg.algorithm.{key}", alg[key], lo=lo, hi=hi, lo_open=lo_open, integer=integer)
    for key in _ALGORITHM_BOOLS:
        if key in alg:
            _bool(source, f"train_cfg.algorithm.{key}", alg[key])
    if "schedule" in alg:
        _choice(source, "train_cfg.algorithm.schedule", alg["schedule"], ("fixed", "adaptive"))
    _model(source, "train_cfg.actor", cfg["actor"], actor=True)
    _model(source, "train_cfg.critic", cfg["critic"], actor=False)
    _number(source, "train_cfg.num_steps_per_env", cfg["num_steps_per_env"], lo=1, hi=MAX_STEPS_PER_ENV, integer=True)
    if "save_interval" in cfg:
        _number(source, "train_cfg.save_interval", cfg["save_interval"], lo=1, hi=10**9, integer=True)
    if "check_for_nan" in cfg:
        _bool(source, "train_cfg.check_for_nan", cfg["check_for_nan"])
    groups = cfg.get("obs_groups")
    if groups is not None:
        _keys(source, "train_cfg.obs_groups", groups, (), ("actor", "critic"))
        for name, members in groups.items():
            if not isinstance(members, (list, tuple)) or not members:
                raise _fail(source, f"train_cfg.obs_groups.{name}", members, "a non-empty list of observation groups")
            for m in members:
                _choice(source, f"train_cfg.obs_groups.{name}", m, OBS_GROUP_NAMES)


def resolved_train_cfg(cfg: dict[str, Any], source: str = "train_cfg") -> dict[str, Any]:
    """A deep copy of ``cfg`` (validated first, :func:`validate_train_cfg`) with every
    ``class_name`` replaced by the class the project maps it to: what rsl-rl is given, so it
    never imports a name itself."""
    validate_train_cfg(cfg, source)
    out = copy.deepcopy(cfg)
    out["algorithm"]["class_name"] = ALGORITHM_CLASSES[cfg["algorithm"]["class_name"]]()
    for part in ("actor", "critic"):
        out[part]["class_name"] = MODEL_CLASSES[cfg[part]["class_name"]]()
    dist = out["actor"]["distribution_cfg"]
    dist["class_name"] = DISTRIBUTION_CLASSES[cfg["actor"]["distribution_cfg"]["class_name"]]()
    return out


__all__ = ["ACTIVATIONS", "ALGORITHM_CLASSES", "DISTRIBUTION_CLASSES", "MODEL_CLASSES", "TrainConfigSchemaError",
           "resolved_train_cfg", "validate_train_cfg"]
