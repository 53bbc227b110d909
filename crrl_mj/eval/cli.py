"""``python -m crrl_mj.eval [key=value ...]``: the four-condition ablation (Hydra).

The overrides are composed and checked first (Hydra's structured-config schema for unknown
keys and types, :func:`crrl_mj.eval.config.validate` for ranges and files). A bad option
prints one ``error: ...`` line on stderr and exits 1 before anything is written. A good one
runs through ``hydra.main`` (so ``--cfg job``, ``--info`` and ``--hydra-help`` work), with
Hydra kept out of the working directory: no chdir, no ``outputs/``, no ``.hydra/``, no log
files. Ctrl-C stops the workers and exits 130.

``-m`` / ``--multirun`` sweeps (``-m seed=0,1 episodes=5,10 [hydra/launcher=joblib]``) with
every job composed and validated first; each job's run folder is its Hydra job folder
``<out>/multirun/<date_time>/<job number>``, and
``sweep_summary.md`` lists them (:mod:`crrl_mj.sweep`).
"""

from __future__ import annotations

import re
import sys
import typing
from collections.abc import Sequence

from crrl_mj.cli import CliError

from .config import EvalConfig, help_text, validate

SCHEMA_NAME = "eval_schema"
HELP_NAME = "crrl_eval_help"
CONFIG_MODULE = "crrl_mj.eval.conf"
PROG = "python -m crrl_mj.eval"

_HYDRA_FLAGS = ("--help", "-h", "--hydra-help", "--cfg", "-c", "--info", "-i", "--shell-completion",
                "-sc", "--resolve", "--package", "-p", "--version")
_MULTIRUN_FLAGS = ("--multirun", "-m")


def register_configs() -> None:
    """Put the schema and the help page into Hydra's ConfigStore (idempotent)."""
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    store.store(name=SCHEMA_NAME, node=EvalConfig)
    store.store(
        group="hydra/help",
        name=HELP_NAME,
        node={"app_name": "crrl_mj.eval", "header": "", "footer": "", "template": help_text()},
    )


def one_line(exc: BaseException) -> str:
    """A Hydra/OmegaConf error as one line: the first meaningful line of it and its causes."""
    parts: list[str] = []
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        text = str(e).strip()
        if text:
            # OmegaConf appends "full_key: ...\nobject_type=..." detail lines: drop them.
            lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
            lines = [ln for ln in lines if not re.match(r"^(full_key|object_type|reference_type)\s*[:=]", ln)]
            line = " ".join(lines)
            line = re.sub(r"\s+", " ", line)
            if line and line != "None" and all(line not in p and p not in line for p in parts):
                parts.append(line)
        e = e.__cause__ or e.__context__
    message = "; ".join(parts) or type(exc).__name__
    message = message.replace("To append to your config use +", "(did you mean an option from --help?) +")
    return message


def compose(overrides: Sequence[str]) -> EvalConfig:
    """Compose the config from ``overrides`` and validate it; raises :class:`CliError`."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    register_configs()
    overrides = [o for o in overrides if not o.lstrip("+~").startswith(("hydra.", "hydra/"))]
    for o in overrides:
        if o.startswith("~"):
            raise CliError(f"{o}: options cannot be deleted; set a value instead (see --help)")
    try:
        with initialize_config_module(config_module=CONFIG_MODULE, version_base="1.3"):
            dict_cfg = hydra_compose(config_name="config", overrides=list(overrides))
            cfg = to_config(dict_cfg)
    except CliError:
        raise
    except Exception as exc:  # noqa: BLE001 - every Hydra/OmegaConf failure is a bad option
        raise CliError(_explain(exc, overrides)) from None
    return validate(cfg)


def to_config(dict_cfg) -> EvalConfig:
    """The composed DictConfig as an :class:`EvalConfig`; ``+key=...`` additions are refused
    (Hydra lets ``+`` add keys even to a structured config)."""
    from omegaconf import OmegaConf

    from .config import OPTION_NAMES

    extra = [str(k) for k in dict_cfg.keys() if k not in OPTION_NAMES and k != "hydra"]
    if extra:
        raise CliError(f"unknown option {extra[0]!r}; valid options: {', '.join(OPTION_NAMES)}")
    cfg = OmegaConf.to_object(dict_cfg)
    if not isinstance(cfg, EvalConfig):
        raise CliError(f"internal: composed config is a {type(cfg).__name__}, not EvalConfig")
    return cfg


def _expected(key: str) -> str:
    hints = typing.get_type_hints(EvalConfig)
    typ = hints.get(key)
    if typ is None:
        return "a valid value"
    if typing.get_origin(typ) is list:
        return f"a list such as {key}=[...]"
    args = [a for a in typing.get_args(typ) if a is not type(None)]
    base = args[0] if args else typ
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(
        base, getattr(base, "__name__", str(base))
    ) + (" or null" if type(None) in typing.get_args(typ) else "")


def _explain(exc: BaseException, overrides: Sequence[str]) -> str:
    """Hydra's multi-line errors -> one line naming the option and what it accepts."""
    from .config import OPTION_NAMES

    text = one_line(exc)
    match = re.search(r"Could not (?:override|append to config)\W+'?([A-Za-z0-9_.]+)", text)
    key_match = re.search(r"Key '([^']+)' (?:is )?not in", text)
    if key_match or (match and match.group(1) not in OPTION_NAMES):
        key = key_match.group(1) if key_match else match.group(1)
        return f"unknown option {key!r}; valid options: {', '.join(OPTION_NAMES)}"
    match = re.search(r"Error merging override (\S+?)=(\S*)", text)
    if match:
        key, value = match.group(1).lstrip("+~"), match.group(2).rstrip(";")
        if key in OPTION_NAMES:
            return f"bad value {key}={value!r}: expected {_expected(key)}"
    match = re.search(r"Ambiguous value for argument '([^'=]+)=([^']*)'", text)
    if match:
        return (f"{match.group(1)}={match.group(2)}: a list is written {match.group(1)}=[...] "
                f"(e.g. {match.group(1)}=[{match.group(2)}]); sweeps need --multirun")
    if "override_grammar" in text or "Error parsing override" in text:
        text = re.sub(r"\s*See https://hydra\.cc\S*\s*for details", "", text)
        return f"cannot parse the options ({text}); write key=value, lists as key=[a,b]"
    return text.replace("$VALUE", "value")


_RESULT: dict[str, int] = {}


def _hydra_app():
    import hydra
    from omegaconf import DictConfig

    @hydra.main(version_base="1.3", config_path="conf", config_name="config")
    def app(dict_cfg: DictConfig) -> None:
        try:
            cfg = validate(to_config(dict_cfg))
            _RESULT["rc"] = run(cfg)
        except CliError as exc:
            print(f"error: {exc}", file=sys.stderr)
            _RESULT["rc"] = 1

    return app


def multirun_job(dict_cfg) -> int:
    """Hydra task function of one job of an ``-m`` sweep (:func:`crrl_mj.sweep.eval_job`)."""
    from .. import sweep

    try:
        cfg = validate(to_config(dict_cfg))
    except CliError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return sweep.eval_job(cfg)


def run(cfg: EvalConfig) -> int:
    """Run the evaluation of a validated config; prints where the report is."""
    from .errors import EvalError
    from .runner import run_evaluation

    try:
        result = run_evaluation(cfg)
    except EvalError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted: the MCAP files written so far are in the run folder", file=sys.stderr)
        return 130
    print(f"wrote {result.report_path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (0 ok, 1 bad option or failed evaluation)."""
    from crrl_mj.cli import quiet_library_warnings

    quiet_library_warnings()
    args = list(sys.argv[1:] if argv is None else argv)
    register_configs()
    hydra_flags = [a for a in args if a.split("=", 1)[0] in _HYDRA_FLAGS + _MULTIRUN_FLAGS]
    if any(a in ("--help", "-h") for a in args):
        print(help_text())
        return 0
    if any(a.split("=", 1)[0] in _MULTIRUN_FLAGS for a in args):
        from .. import sweep

        try:
            return sweep.run_multirun(args, prog=PROG, config_module=CONFIG_MODULE,
                                      task_function=multirun_job, validate_one=compose)
        except CliError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
    if not hydra_flags:
        try:
            compose(args)
        except CliError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
    _RESULT.clear()
    saved = sys.argv
    sys.argv = [PROG, *args]
    try:
        _hydra_app()()
    except SystemExit as exc:  # Hydra exits 1 after printing its own error (flags path)
        return int(exc.code or 0) if not isinstance(exc.code, str) else 1
    finally:
        sys.argv = saved
    return _RESULT.get("rc", 0)
