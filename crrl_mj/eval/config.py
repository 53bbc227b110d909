"""Typed configuration of ``python -m crrl_mj.eval`` (Hydra structured config).

:class:`EvalConfig` is the schema: Hydra rejects unknown keys and values of the wrong type;
:func:`validate` adds the range and consistency checks (and checks that the checkpoint and
risk-model files exist) before anything is written. Every field's ``help`` metadata feeds
``--help``.
"""

from __future__ import annotations

import dataclasses
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

from crrl_mj.cli import SEED_MAX, CliError, check_value
from crrl_mj.envs import ALL_SCENARIOS

from .conditions import CONDITION_NAMES, CONDITIONS, PAPER_CONDITIONS, POLICY_KEYS, RISK_KEYS

REWARD_MODES = ("causal", "pretrain")
HOLM_FAMILIES = ("all", "comparison")


def _help(text: str) -> dict[str, str]:
    return {"help": text}


@dataclass
class EvalConfig:
    """Every option of the four-condition evaluation; defaults follow the paper."""

    conditions: list[str] = field(
        default_factory=lambda: list(PAPER_CONDITIONS),
        metadata=_help(
            "ablation conditions to run, a list such as [A,D]: A pretrained/no recovery, "
            "B pretrained + heuristic cycling, C causal-trained + heuristic cycling, "
            "D causal-trained + causal risk-ranked (the default: these four); the control "
            "C0 causal-trained with causal_coef=0 + heuristic cycling (needs causal_trained_c0), "
            "Ds causal-trained + risk-ranked on a shuffled-label model (needs risk_model_shuffled)"
        ),
    )
    scenarios: list[str] = field(
        default_factory=lambda: list(ALL_SCENARIOS),
        metadata=_help(f"scenarios, a list from [{','.join(ALL_SCENARIOS)}]"),
    )
    episodes: int = field(default=20, metadata=_help("episodes per condition and scenario (>= 1)"))
    max_steps: int = field(
        default=500,
        metadata=_help("control steps (50 ms) per episode (>= 1); episodes never end early"),
    )
    seed: int = field(
        default=0,
        metadata=_help(
            "base seed (>= 0): world seed, and with the scenario it fixes the episode seeds, "
            "the same for every condition (paired episodes start alike)"
        ),
    )
    workers: int = field(
        default=2,
        metadata=_help("worker processes (>= 1; 0 runs the episodes in this process)"),
    )
    recovery_timeout: int = field(
        default=90,
        metadata=_help("recovery timeout in evaluation, recovery actions (>= 1); default 90 = the "
                       "training default (RecoveryConfig.timeout_steps: a held reverse back-off takes "
                       "~64 steps, docs/recovery.md); the paper's literal value is 30"),
    )
    encoder_precision: str = field(
        default="",
        metadata=_help("encoder inference path: auto (the default: mixed on a CPU with native bfloat16, "
                       "AVX-512 BF16 / AMX, else int8fc) | mixed (bf16 convolutions + int8 Linear; latent "
                       "error 3.2e-3, actions within 0.005 of fp32) | int8fc (fp32 convolutions + int8 x int8 "
                       "Linear per frame; latent error 1.2e-2, actions within 0.016) | fp32 (exact) | bf16 | "
                       "int8; empty: CRRL_ENCODER_PRECISION, else auto. The concrete value used is saved in "
                       "config.yaml"),
    )
    recovery_rules: str = field(
        default="default",
        metadata=_help(
            "recovery rules of B/C/D: default (the working rules: a held action per recovery, "
            "success needs the car clear, respawns; docs/recovery.md) or paper_literal "
            "(RecoveryConfig.paper_literal: per-step triggers and cycling, success on speed alone, "
            "no respawn), the sensitivity row of the paper comparison; the timeout is "
            "recovery_timeout in both (30 is the paper's)"
        ),
    )
    pretrained: str | None = field(
        default=None,
        metadata=_help(
            "pretrained driver checkpoint (V1, and V2 in A/B); default: the shipped one. In the "
            "model paths, {scenario} stands for each scenario's name (quote it for Hydra: "
            "'causal_trained=\"runs/train/{scenario}/checkpoints/last.pt\"')"
        ),
    )
    causal_trained: str | None = field(
        default=None,
        metadata=_help("causal-trained V2 checkpoint; required by conditions C and D"),
    )
    causal_trained_c0: str | None = field(
        default=None,
        metadata=_help("V2 checkpoint trained like causal_trained with causal_coef=0 (no causal "
                       "reward); required by condition C0"),
    )
    risk_model: str | None = field(
        default=None,
        metadata=_help(
            "fitted crrl_mj.causal RiskModel (.npz); required by condition D. When given, every "
            "condition's env gets it, so the causal reward's shaping term is computed alike"
        ),
    )
    risk_model_shuffled: str | None = field(
        default=None,
        metadata=_help("risk model fitted on shuffled labels (python -m crrl_mj.causal fit ... "
                       "labels=shuffled); required by condition Ds, whose env gets it instead of risk_model"),
    )
    out: str = field(
        default="runs/eval",
        metadata=_help("run folder; if it exists and is not empty, out_1, out_2, ... is used"),
    )
    reward: str = field(
        default="causal",
        metadata=_help(
            "reward summed into the 'reward' metric: causal (docs/training.md, the paper's evaluation "
            "reward) or pretrain (docs/environments.md)"
        ),
    )
    episodes_per_task: int = field(
        default=0,
        metadata=_help(
            "split each condition x scenario into worker tasks of at most this many episodes "
            "(one env and MCAP file each); 0: one task per condition x scenario"
        ),
    )
    holm_family: str = field(
        default="all",
        metadata=_help(
            "family of the Holm correction: all (every test of the statistics table) or "
            "comparison (each pairwise comparison separately)"
        ),
    )
    log_images: bool = field(
        default=False, metadata=_help("also log V1/V2 segmentation frames to the MCAP files")
    )
    video: str = field(
        default="none",
        metadata=_help(
            "none | mp4 | gif: record the first episode of each condition x scenario (V1 | V2 "
            "chase cameras side by side, at the control rate) to <out>/videos/"
            "<condition>_<scenario>.<format> (mp4 needs imageio-ffmpeg: pip install -e \".[video]\")"
        ),
    )
    progress: bool = field(default=True, metadata=_help("show a tqdm progress bar over episodes"))
    seeds: list[int] | None = field(
        default=None,
        metadata=_help(
            "training seeds, a list such as [0,1,2]: {seed} in the model paths stands for each, "
            "every seed's checkpoints play the same episodes, and multiseed.md adds per-seed "
            "results, their aggregate (interquartile mean with stratified bootstrap CIs) and a "
            "Wilcoxon signed-rank test over seed-paired episodes "
            "('causal_trained=\"runs/train/{scenario}/seed_{seed}/checkpoints/last.pt\"')"
        ),
    )


RECOVERY_RULES: tuple[str, ...] = ("default", "paper_literal")

OPTION_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(EvalConfig))


def _check_choices(key: str, values: list[str], allowed: tuple[str, ...]) -> None:
    if not values:
        raise CliError(f"{key} is empty; choose from {list(allowed)}")
    unknown = [v for v in values if v not in allowed]
    if unknown:
        raise CliError(f"{key}: unknown {unknown}; valid: {list(allowed)}")
    duplicated = sorted({v for v in values if values.count(v) > 1})
    if duplicated:
        raise CliError(f"{key}: {duplicated} given more than once")


SCENARIO_PLACEHOLDER = "{scenario}"
"""In the model paths (:data:`MODEL_KEYS`): replaced by each scenario's name, for
models trained per scenario (``python -m crrl_mj.train task=...`` writes one run per task)."""


def scenario_path(path: str | None, scenario: str) -> str | None:
    """``path`` with :data:`SCENARIO_PLACEHOLDER` replaced by ``scenario`` (None stays None)."""
    return None if path is None else str(path).replace(SCENARIO_PLACEHOLDER, scenario)


SEED_PLACEHOLDER = "{seed}"
"""In the model paths: replaced by each training seed of ``seeds=[...]`` (``python -m
crrl_mj.train`` writes ``<out>/<task>/seed_<seed>``)."""

MODEL_KEYS = (*POLICY_KEYS, *RISK_KEYS)


def seed_path(path: str | None, seed: int | None) -> str | None:
    """``path`` with :data:`SEED_PLACEHOLDER` replaced by ``seed`` (None stays None; a
    ``seed`` of None leaves the path as it is)."""
    if path is None or seed is None:
        return path
    return str(path).replace(SEED_PLACEHOLDER, str(int(seed)))


def seeded(cfg: EvalConfig, seed: int | None) -> EvalConfig:
    """``cfg`` with the model paths of training seed ``seed`` (``seeds`` cleared)."""
    return dataclasses.replace(cfg, seeds=None, **{k: seed_path(getattr(cfg, k), seed) for k in MODEL_KEYS})


def _check_seeds(cfg: EvalConfig) -> None:
    with_seed = [k for k in MODEL_KEYS if getattr(cfg, k) and SEED_PLACEHOLDER in str(getattr(cfg, k))]
    if cfg.seeds is None:
        if with_seed:
            raise CliError(f"{with_seed[0]}={getattr(cfg, with_seed[0])}: has {SEED_PLACEHOLDER}; "
                           f"give the training seeds, e.g. seeds=[0,1,2]")
        return
    if not cfg.seeds:
        raise CliError("seeds is empty; give training seeds such as seeds=[0,1,2] (or leave seeds out)")
    cfg.seeds = [check_value("seeds", s, int, min=0, max=SEED_MAX) for s in cfg.seeds]
    duplicated = sorted({s for s in cfg.seeds if cfg.seeds.count(s) > 1})
    if duplicated:
        raise CliError(f"seeds: {duplicated} given more than once")
    if not with_seed:
        raise CliError(f"seeds={cfg.seeds}: no model path has {SEED_PLACEHOLDER}, so every seed would "
                       f"evaluate the same models; write it in causal_trained/risk_model, e.g. "
                       f"causal_trained=runs/train/tjunction/seed_{{seed}}/checkpoints/last.pt")


def _check_file(key: str, path: str | None, needed_by: str, scenarios: list[str]) -> None:
    if path is None or str(path).strip() == "":
        raise CliError(f"{key}=PATH is required by {needed_by}")
    for scenario in scenarios if SCENARIO_PLACEHOLDER in path else scenarios[:1]:
        resolved = scenario_path(path, scenario)
        if not Path(resolved).is_file():
            which = f" (scenario {scenario})" if SCENARIO_PLACEHOLDER in path else ""
            raise CliError(f"{key}={resolved}: no such file{which}")


EVAL_VIDEO_FORMATS = ("none", "mp4", "gif")


def validate(cfg: EvalConfig) -> EvalConfig:
    """Range and consistency checks Hydra's schema cannot express; raises :class:`CliError`.

    Also resolves ``pretrained`` to the shipped driver when not given. Nothing is written.
    """
    canonical = {name.upper(): name for name in CONDITION_NAMES}  # a, ds, DS ... -> A, Ds
    cfg.conditions = [canonical.get(str(c).upper(), str(c)) for c in cfg.conditions]
    _check_choices("conditions", cfg.conditions, CONDITION_NAMES)
    cfg.scenarios = [str(s) for s in cfg.scenarios]
    _check_choices("scenarios", cfg.scenarios, ALL_SCENARIOS)
    for key, minimum, maximum in (("episodes", 1, 1_000_000), ("max_steps", 1, 1_728_000),
                                  ("recovery_timeout", 1, None), ("seed", 0, SEED_MAX), ("workers", 0, 256),
                                  ("episodes_per_task", 0, None)):
        value = check_value(key, getattr(cfg, key), int)
        if value < minimum:
            raise CliError(f"{key}={value}: must be >= {minimum}")
        if maximum is not None and value > maximum:
            raise CliError(f"{key}={value}: must be <= {maximum}")
        setattr(cfg, key, value)
    from crrl_mj.train.policy import resolve_precision

    try:
        cfg.encoder_precision = resolve_precision(cfg.encoder_precision)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if cfg.recovery_rules not in RECOVERY_RULES:
        raise CliError(f"recovery_rules={cfg.recovery_rules!r}: valid: {list(RECOVERY_RULES)}")
    if cfg.reward not in REWARD_MODES:
        raise CliError(f"reward={cfg.reward!r}: valid: {list(REWARD_MODES)}")
    if cfg.video not in EVAL_VIDEO_FORMATS:
        raise CliError(f"video={cfg.video!r}: valid: {list(EVAL_VIDEO_FORMATS)}")
    if cfg.video == "mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise CliError('video=mp4 needs imageio-ffmpeg: pip install -e ".[video]" (or video=gif)') from None
    if cfg.holm_family not in HOLM_FAMILIES:
        raise CliError(f"holm_family={cfg.holm_family!r}: valid: {list(HOLM_FAMILIES)}")
    if not str(cfg.out).strip():
        raise CliError("out is empty; give a run folder")
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"out={cfg.out}: exists and is not a folder")

    # V1 drives the pretrained policy in every condition, so it is always needed.
    if cfg.pretrained is None:
        cfg.pretrained = str(default_pretrained_path())
    _check_seeds(cfg)
    for seed in cfg.seeds or [None]:
        _check_models(seeded(cfg, seed))
    return cfg


def _check_models(cfg: EvalConfig) -> None:
    """The model files of one training seed (paths without ``{seed}``) exist and are safe."""
    _check_file("pretrained", cfg.pretrained, "every condition (V1 drives it)", cfg.scenarios)
    for key in POLICY_KEYS[1:]:  # the pretrained one is checked above
        users = [c for c in cfg.conditions if CONDITIONS[c].policy == key]
        if users:
            _check_file(key, getattr(cfg, key), f"condition(s) {', '.join(users)}", cfg.scenarios)
        elif getattr(cfg, key):  # not used, but a typo should not go unnoticed
            _check_file(key, getattr(cfg, key), "", cfg.scenarios)
    for key in RISK_KEYS:
        risk = [c for c in cfg.conditions if CONDITIONS[c].needs_risk_model and CONDITIONS[c].risk_key == key]
        if risk:
            _check_file(key, getattr(cfg, key), f"condition(s) {', '.join(risk)}", cfg.scenarios)
        elif getattr(cfg, key):  # optional elsewhere (reward shaping), but then it must exist
            _check_file(key, getattr(cfg, key), "", cfg.scenarios)
    _refuse_unsafe_checkpoints(cfg)


def _refuse_unsafe_checkpoints(cfg: EvalConfig) -> None:
    """A checkpoint that would need unpickling arbitrary objects (a crafted or old-format file)
    is refused here, before the run folder exists; other unreadable files are reported by the
    worker that opens them. Reading with ``weights_only=True`` runs no code either way."""
    try:
        from crrl_mj.digest import DigestMismatchError
        from crrl_mj.train.policy import UnsafeCheckpointError, load_checkpoint
        from crrl_mj.train.schema import TrainConfigSchemaError
    except ImportError:  # pragma: no cover - torch missing: the workers will say so
        return
    for key in POLICY_KEYS:
        path = getattr(cfg, key)
        if not path:
            continue
        for scenario in cfg.scenarios if SCENARIO_PLACEHOLDER in path else cfg.scenarios[:1]:
            try:
                load_checkpoint(scenario_path(path, scenario))
            except UnsafeCheckpointError as exc:
                raise CliError(f"{key}={exc}") from None
            except (DigestMismatchError, TrainConfigSchemaError) as exc:  # damaged, or outside the schema
                raise CliError(f"{key}={exc}") from None
            except (OSError, ValueError):
                pass


def default_pretrained_path() -> Path:
    """The shipped pretrained driver checkpoint (``crrl_mj.train.artifacts``)."""
    try:
        from crrl_mj.train.artifacts import shipped_driver_path

        return Path(shipped_driver_path())
    except (ImportError, OSError) as exc:
        raise CliError(f"{exc} (or give pretrained=PATH)") from None


def help_text() -> str:
    """The ``--help`` page: usage, every option with its default, examples."""
    lines = [
        "usage: python -m crrl_mj.eval [key=value ...]",
        "",
        "Four-condition ablation (paper, section 'Four-Condition Ablation'): per condition and",
        "scenario, episodes of V1 (pretrained, no recovery) and V2 (the condition's policy and",
        "recovery); every step goes to MCAP, the per-episode metrics are computed from the MCAP",
        "files, then the paper's tables, plots, statistics and report.md go to the run folder.",
        "Metrics are V2's; V1's are kept in episodes.csv (vehicle=v1) for reference.",
        "",
        "options:",
    ]
    for f in dataclasses.fields(EvalConfig):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if isinstance(default, list):
            default = "[" + ",".join(default) + "]"
        elif default is None:
            default = "null"
        elif isinstance(default, bool):
            default = str(default).lower()
        lines.append(f"  {f.name}={default}")
        lines += textwrap.wrap(f.metadata.get("help", ""), width=94, initial_indent="      ",
                               subsequent_indent="      ", break_on_hyphens=False)
    lines += [
        "",
        "examples:",
        "  python -m crrl_mj.eval conditions=[A,B] episodes=5",
        "  python -m crrl_mj.eval causal_trained=runs/train/tjunction/seed_0/checkpoints/last.pt \\",
        "      risk_model=runs/train/tjunction/seed_0/causal_model.npz scenarios=[tjunction]",
        "  python -m crrl_mj.eval 'causal_trained=\"runs/train/{scenario}/seed_0/checkpoints/last.pt\"' \\",
        "      'risk_model=\"runs/train/{scenario}/seed_0/causal_model.npz\"'",
        "  python -m crrl_mj.eval seeds=[0,1,2] \\",
        "      'causal_trained=\"runs/train/{scenario}/seed_{seed}/checkpoints/last.pt\"' \\",
        "      'risk_model=\"runs/train/{scenario}/seed_{seed}/causal_model.npz\"'",
        "  python -m crrl_mj.eval -m conditions=[A,B] seed=0,1 hydra/launcher=joblib   # a sweep",
        "  python -m crrl_mj.eval pretrained=my_driver.pt causal_trained=v2.pt risk_model=m.npz "
        "out=runs/eval_mine",
        "",
        "Lists use Hydra syntax: key=[a,b]. Hydra flags: --cfg job (print the config), "
        "--hydra-help.",
    ]
    return "\n".join(lines)
