"""Typed configuration of ``python -m crrl_mj.train`` (Hydra structured config).

The dataclasses are the schema registered in Hydra's ConfigStore, so a wrong type
(``lr=abc``) or an unknown key (``episode=3``) fails at composition with Hydra's message;
:func:`validate` adds the range checks. Every field's ``help`` is what ``--help`` prints.
No torch / mujoco import here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from crrl_mj.envs import ALL_SCENARIOS

SELECTORS = ("causal", "heuristic")
PRIORS = ("marginal", "BDeu")
STAGE_NAMES = ("artifacts", "collect", "fit", "train")
PRESETS = ("default", "paper", "smoke")
REWARD_RULES = ("default", "paper_literal")


@dataclass
class TaskConfig:
    name: str = field(default="tjunction", metadata={"help": "scenario (pick with task=straight|roundabout|tjunction)"})


@dataclass
class TrainConfig:
    task: TaskConfig = field(default_factory=TaskConfig)
    episodes: int = field(default=100, metadata={"help": "causal-training episodes of V2 (paper preset: 2000)"})
    max_steps: int = field(default=500, metadata={"help": "control steps (50 ms) per episode (paper: 500)"})
    worlds: int = field(default=2, metadata={"help": "parallel worlds (one process each, or worlds_per_process)"})
    worlds_per_process: int = field(default=1, metadata={"help": "worlds per worker process (must divide worlds): each process steps its worlds in turn and encodes all their frames in one batch; worlds=4 worlds_per_process=2 is the fastest causal training on 2 cores (docs/performance.md). Latents differ at ~2e-6 between settings"})
    seed: int = field(default=0, metadata={"help": "seed of every stage"})
    lr: float = field(default=1e-4, metadata={"help": "PPO learning rate (paper: 1e-4)"})
    action_std: float = field(default=0.6, metadata={"help": "fixed Gaussian action std in causal training (paper: 0.6)"})
    mini_batches: int = field(default=4, metadata={"help": "PPO mini-batches per epoch (7 epochs per update)"})
    gae_lambda: float = field(default=0.95, metadata={"help": "GAE lambda of causal training; 1.0 = Monte Carlo returns (paper preset)"})
    reward_scale: float = field(default=0.1, metadata={"help": "factor on the rewards PPO learns from (critic targets ~+-15 instead of ~+-150); logs keep env units"})
    reward_rules: str = field(default="default", metadata={"help": "causal-training reward: default (a recovery step never pays more than cruising: the progress bonus is cut, the causal term kept; crrl_mj.train.reward) | paper_literal (the paper's sum, which pays recovery at 3-5 km/h up to 1.7 against cruising's 1.5)"})
    causal_coef: float = field(default=0.5, metadata={"help": "weight of the causal shaping term (1 - P(failure | s, a)) while recovering (paper: 0.5); 0 trains without it (the C0 ablation)"})
    value_clip: bool = field(default=False, metadata={"help": "rsl-rl's clipped value loss (+-0.2 per update) in causal training"})
    selector: str = field(default="causal", metadata={"help": "recovery selection while training: causal (risk-ranked) | heuristic (cycling)"})
    risk_scoring: str = field(default="whole_pool", metadata={"help": "risk-ranked selection scores: whole_pool (every candidate of the speed band's pool at each decision) | window (the paper's 3 at a time, cycling)"})
    collect_episodes: int = field(default=18, metadata={"help": "episodes of logs for the causal model (held-out "
                                                                "Brier skill 0.14 with 6, 0.34 with 18: issue 12)"})
    collect_interventions: int = field(default=20, metadata={"help": "restored recovery states of the collect stage's interventional collection (python -m crrl_mj.envs.intervention mode=collect draws=8 rollouts=5 on the run's scenario, no cameras; ~1 min of CPU at 20) whose forced rollouts the fit stage adds to the collision CPD; 0 = observational logs only"})
    collect_noise: float = field(default=0.3, metadata={"help": "std of the exploration noise on V2 while collecting"})
    causal_prior: str = field(default="marginal", metadata={"help": "CPD prior: marginal | BDeu"})
    fit_refine: bool = field(default=True, metadata={"help": "refine the expert DAG by constrained structure learning"})
    fit_time_budget_s: float = field(default=60.0, metadata={"help": "time budget of the structure refinement, s"})
    stages: list[str] = field(default_factory=lambda: list(STAGE_NAMES),
                              metadata={"help": "stages to run, e.g. stages=[fit,train]: artifacts, collect, fit, train"})
    out: str = field(default="runs/train", metadata={"help": "run folder root (a fresh folder is made; never overwritten)"})
    resume: str = field(default="", metadata={"help": "existing run folder to continue in place (skips finished stages)"})
    encoder: str = field(default="", metadata={"help": "frozen encoder file (default: crrl_mj/artifacts/encoder.pt)"})
    pretrained: str = field(default="", metadata={"help": "pretrained driver checkpoint (default: crrl_mj/artifacts/driver.pt)"})
    regenerate: bool = field(default=False, metadata={"help": "regenerate encoder + driver instead of using the shipped ones"})
    regen_episodes: int = field(default=75, metadata={"help": "frame-collection episode slots (of 1,000 steps, all scenarios) when regenerating"})
    regen_vae_epochs: int = field(default=8, metadata={"help": "VAE epochs when regenerating"})
    regen_ppo_iterations: int = field(default=30, metadata={"help": "PPO pretraining iterations when regenerating"})
    npcs: int = field(default=30, metadata={"help": "NPC cars per world"})
    pedestrians: int = field(default=10, metadata={"help": "pedestrians per world"})
    vehicle: str = field(default="default", metadata={"help": "the egos' dynamics preset: default | ford_escort | bmw_320i | vw_vanagon | a .json parameter file (crrl_mj.envs.tyres)"})
    log_images: bool = field(default=False, metadata={"help": "log segmentation frames (every 5th step) to MCAP"})
    vectorization: str = field(default="async", metadata={"help": "async (processes) | sync (in-process) | ray (Ray actors, one per world; RAY_ADDRESS)"})
    progress: bool = field(default=True, metadata={"help": "show progress bars"})
    encoder_precision: str = field(default="", metadata={"help": "encoder inference path: auto (the default: mixed on a CPU with native bfloat16, AVX-512 BF16 / AMX, else int8fc) | mixed (bf16 convolutions + int8 Linear; latent error 3.2e-3, actions within 0.005 of fp32) | int8fc (fp32 convolutions + int8 x int8 Linear per frame; latent error 1.2e-2, actions within 0.016) | fp32 (exact) | bf16 | int8; empty: CRRL_ENCODER_PRECISION, else auto. The concrete value used is saved in config.json"})
    update_threads: int = field(default=-1, metadata={"help": "torch threads in the PPO update: 1 (the default) | 0 (torch's own setting) | n; -1: CRRL_UPDATE_THREADS, else 1. Results differ at ~1e-7 between settings"})
    tb_video_every: int = field(default=10, metadata={"help": "every this many iterations, a 5 s clip of V2 driving the checkpoint just written goes to TensorBoard (Images tab; 0 = off)"})


#: Inclusive bounds of the integer options (a value beyond them is a typo or would exhaust the
#: machine: ``worlds=100000`` starts that many processes).
COUNT_BOUNDS: dict[str, tuple[int, int]] = {
    "episodes": (1, 1_000_000), "max_steps": (1, 100_000), "worlds": (1, 256), "mini_batches": (1, 1_000_000),
    "collect_episodes": (1, 100_000), "npcs": (0, 10_000), "pedestrians": (0, 10_000),
    "regen_episodes": (0, 100_000), "regen_vae_epochs": (0, 10_000), "regen_ppo_iterations": (0, 100_000),
    "tb_video_every": (0, 1_000_000), "collect_interventions": (0, 100_000),
}
#: Upper bounds of the options that must be finite and > 0.
POSITIVE_BOUNDS: dict[str, float] = {"lr": 1.0, "action_std": 100.0, "fit_time_budget_s": 86_400.0 * 7,
                                     "reward_scale": 1e6}


def validate(cfg: TrainConfig) -> None:
    """Range and choice checks Hydra's type checks do not cover; ``ValueError`` on the first bad value."""
    if cfg.task.name not in ALL_SCENARIOS:
        raise ValueError(f"task={cfg.task.name!r} is not a scenario; valid: {', '.join(ALL_SCENARIOS)}")
    for name, (lo, hi) in COUNT_BOUNDS.items():
        value = getattr(cfg, name)
        if not lo <= value <= hi:
            raise ValueError(f"{name}={value} must be >= {lo} and <= {hi}")
    if not 0.0 <= cfg.gae_lambda <= 1.0:
        raise ValueError(f"gae_lambda={cfg.gae_lambda} must be in [0, 1]")
    for name, hi in POSITIVE_BOUNDS.items():
        value = getattr(cfg, name)
        if not (0 < value <= hi and math.isfinite(value)):
            raise ValueError(f"{name}={value} must be > 0, finite and <= {hi:g}")
    if cfg.reward_rules not in REWARD_RULES:
        raise ValueError(f"reward_rules={cfg.reward_rules!r}; valid: {', '.join(REWARD_RULES)}")
    if not (math.isfinite(cfg.causal_coef) and cfg.causal_coef >= 0):
        raise ValueError(f"causal_coef={cfg.causal_coef} must be finite and >= 0 (0: no causal shaping)")
    if not (0 <= cfg.collect_noise <= 10.0 and math.isfinite(cfg.collect_noise)):
        raise ValueError(f"collect_noise={cfg.collect_noise} must be a finite number in [0, 10]")
    if not cfg.out.strip():
        raise ValueError("out= must not be empty (the run folder root, e.g. out=runs/train)")
    if cfg.selector not in SELECTORS:
        raise ValueError(f"selector={cfg.selector!r}; valid: {', '.join(SELECTORS)}")
    from crrl_mj.train.recovery import RISK_SCORING

    if cfg.risk_scoring not in RISK_SCORING:
        raise ValueError(f"risk_scoring={cfg.risk_scoring!r}; valid: {', '.join(RISK_SCORING)}")
    if cfg.causal_prior not in PRIORS:
        raise ValueError(f"causal_prior={cfg.causal_prior!r}; valid: {', '.join(PRIORS)}")
    if cfg.vectorization not in ("async", "sync", "ray"):
        raise ValueError(f"vectorization={cfg.vectorization!r}; valid: async, sync, ray")
    if cfg.vectorization == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ValueError("vectorization=ray needs ray: pip install 'crrl_mj[cluster]' (or pip install ray==2.60.0)") from None
    from crrl_mj.train.policy import PRECISIONS

    if cfg.encoder_precision not in ("", *PRECISIONS):
        raise ValueError(f"encoder_precision={cfg.encoder_precision!r}; valid: {', '.join(PRECISIONS)}")
    if cfg.update_threads > 1024:
        raise ValueError(f"update_threads={cfg.update_threads} must be <= 1024")
    if cfg.update_threads < -1:
        raise ValueError(f"update_threads={cfg.update_threads} must be >= 0 (0: torch's setting; -1: from CRRL_UPDATE_THREADS)")
    bad = [s for s in cfg.stages if s not in STAGE_NAMES]
    if bad or not cfg.stages:
        raise ValueError(f"stages={list(cfg.stages)}: valid stages are {', '.join(STAGE_NAMES)}")
    from pathlib import Path

    for name in ("encoder", "pretrained"):
        value = getattr(cfg, name)
        if value and not Path(value).is_file():
            raise ValueError(f"{name}={value!r}: no such file")
    if cfg.worlds_per_process < 1 or cfg.worlds_per_process > cfg.worlds or cfg.worlds % cfg.worlds_per_process:
        raise ValueError(f"worlds_per_process={cfg.worlds_per_process} must be >= 1 and divide worlds={cfg.worlds}")
    if cfg.worlds_per_process > 1 and cfg.vectorization != "async":
        raise ValueError(f"worlds_per_process={cfg.worlds_per_process} needs vectorization=async "
                         f"(got {cfg.vectorization})")
    if cfg.mini_batches > cfg.worlds * cfg.max_steps:
        raise ValueError(f"mini_batches={cfg.mini_batches} must be <= worlds x max_steps = "
                         f"{cfg.worlds * cfg.max_steps} (samples per PPO update)")
    if cfg.resume:
        if not (Path(cfg.resume) / "config.json").is_file():
            raise ValueError(f"resume={cfg.resume!r}: not a crrl_mj.train run folder (no config.json)")
    else:
        stages = set(cfg.stages)
        if "train" in stages and "fit" not in stages:
            raise ValueError("stages: 'train' needs the causal model of this run: include 'fit' "
                             "(or continue an existing run with resume=<run folder>)")
        if "fit" in stages and "collect" not in stages:
            raise ValueError("stages: 'fit' needs this run's logs: include 'collect' "
                             "(or continue an existing run with resume=<run folder>)")


def check_keys(composed: dict) -> None:
    """``ValueError`` naming the first key of a composed config that :class:`TrainConfig` lacks.

    Hydra's ``+key=value`` appends keys the structured schema does not declare, and
    ``OmegaConf.to_object`` then drops them silently; this refuses them instead.
    """
    allowed = {f.name for f in fields(TrainConfig)}
    task_allowed = {f.name for f in fields(TaskConfig)}
    for key, value in composed.items():
        if key not in allowed:
            raise ValueError(f"{key}={value}: no such option; valid options: task, preset, {', '.join(sorted(allowed - {'task'}))}")
        if key == "task" and isinstance(value, dict):
            for sub in value:
                if sub not in task_allowed:
                    raise ValueError(f"task.{sub}={value[sub]}: no such option; valid: {', '.join(f'task.{k}' for k in task_allowed)}")


#: Options that must keep the value a run started with when it is resumed (exact resume).
FIXED_ON_RESUME = ("task", "worlds", "max_steps", "seed", "lr", "action_std", "mini_batches", "selector",
                   "gae_lambda", "reward_scale", "value_clip", "reward_rules", "causal_coef",
                   "encoder", "pretrained", "npcs", "pedestrians", "causal_prior", "collect_noise")

def reward_config(cfg: TrainConfig):
    """The :class:`crrl_mj.train.reward.CausalRewardConfig` of a run's ``reward_rules`` and
    ``causal_coef``."""
    from crrl_mj.train.reward import CausalRewardConfig

    return CausalRewardConfig(causal_coefficient=float(cfg.causal_coef),
                              recovery_at_most_cruise=cfg.reward_rules == "default")


SAVED_BEFORE_KEY = {"reward_rules": "paper_literal", "causal_coef": 0.5}
"""What a run saved before a key existed did (its config.json lacks the key): resuming it
keeps that behaviour instead of taking today's default."""


_FIELD_TYPES = {"int": (int,), "float": (int, float), "str": (str,), "bool": (bool,), "list[str]": (list,)}


def load_saved_config(path) -> dict:
    """The ``config`` entry of a run folder's ``config.json``, checked against :class:`TrainConfig`:
    ``ValueError`` (one line naming the file and the key) for unreadable JSON, an unknown key or
    a value of the wrong type. The values' ranges are checked by :func:`validate` afterwards."""
    import json
    from pathlib import Path

    path = Path(path)
    try:
        saved = json.loads(path.read_text())["config"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a readable run config ({type(exc).__name__}); "
                         "start a fresh run instead of resume=") from None
    if not isinstance(saved, dict):
        raise ValueError(f"{path}: config is a {type(saved).__name__}, not a mapping")
    if "task" not in saved:
        raise ValueError(f"{path}: the saved config has no task; start a fresh run instead of resume=")
    kinds = {f.name: f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
             for f in fields(TrainConfig)}
    for key, value in saved.items():
        if key not in kinds:
            raise ValueError(f"{path}: unknown key {key!r} in the saved config; valid: {', '.join(kinds)}")
        if key == "task":
            if not (isinstance(value, dict) and set(value) == {"name"} and isinstance(value["name"], str)):
                raise ValueError(f"{path}: task={value!r} is not {{'name': <scenario>}}")
            continue
        allowed = _FIELD_TYPES.get(kinds[key], (object,))
        ok = isinstance(value, allowed) and (kinds[key] == "bool" or not isinstance(value, bool))
        if ok and kinds[key] == "list[str]":
            ok = all(isinstance(v, str) for v in value)
        if not ok:
            raise ValueError(f"{path}: {key}={value!r} in the saved config is not a {kinds[key]}")
    return saved


def resume_config(cfg: TrainConfig, argv: list[str]) -> TrainConfig:
    """The resumed run's saved config, with only the keys given on the command line applied.

    Raises ``ValueError`` when one of :data:`FIXED_ON_RESUME` is given a different value or a
    preset is chosen (a preset would silently change many keys).
    """
    import dataclasses
    from pathlib import Path

    saved = load_saved_config(Path(cfg.resume) / "config.json")
    given = {a.split("=", 1)[0].lstrip("+~") for a in argv if "=" in a}
    if "preset" in given:
        raise ValueError("preset cannot be chosen when resuming; the run keeps its own config "
                         "(override single keys, e.g. episodes=200)")
    values = {}
    for f in fields(TrainConfig):
        if f.name == "task":
            values["task"] = TaskConfig(**saved["task"])
            if "task" in given and cfg.task.name != saved["task"]["name"]:
                raise ValueError(f"task={cfg.task.name!r} differs from the resumed run's task "
                                 f"{saved['task']['name']!r}")
            continue
        mine = getattr(cfg, f.name)
        # a key the saved config lacks: what the run did then, else the schema's default
        # (never the value given now, which would let a fixed key change unnoticed)
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        theirs = saved.get(f.name, SAVED_BEFORE_KEY.get(f.name, default))
        if f.name in given or f.name == "resume":
            if f.name in FIXED_ON_RESUME and mine != theirs:
                raise ValueError(f"{f.name}={mine!r} cannot change when resuming (the run used {theirs!r})")
            values[f.name] = mine
        else:
            values[f.name] = theirs
    return dataclasses.replace(cfg, **values)


def help_text() -> str:
    """Every option with its default and meaning (the body of ``--help``)."""
    lines = ["options (key=value, Hydra syntax):",
             f"  {'task':<22} {'tjunction':<12} scenario: {' | '.join(ALL_SCENARIOS)}",
             f"  {'preset':<22} {'default':<12} scale: default (about 14 min on 2 cores) | paper (2,000 episodes) | smoke (seconds)"]
    for f in fields(TrainConfig):
        if f.name == "task":
            continue
        default = f.default_factory() if f.default_factory is not dataclass_missing() else f.default
        if isinstance(default, list):
            default = "[" + ",".join(default) + "]"
        lines.append(f"  {f.name:<22} {str(default):<12} {f.metadata.get('help', '')}")
    return "\n".join(lines)


def dataclass_missing():
    import dataclasses

    return dataclasses.MISSING


def resolve_runtime(cfg: TrainConfig) -> TrainConfig:
    """``encoder_precision`` / ``update_threads`` left to the environment made concrete
    (``CRRL_ENCODER_PRECISION`` else ``auto``, made concrete for this CPU; ``CRRL_UPDATE_THREADS``
    else 1), so that the run's saved config says which path it used and a resumed or repeated
    run takes the same."""
    import dataclasses

    from crrl_mj.train.policy import resolve_precision
    from crrl_mj.train.trainer import update_threads_from_env

    precision = resolve_precision(cfg.encoder_precision)
    threads = cfg.update_threads
    if threads == -1:
        threads = update_threads_from_env() or 0
    return dataclasses.replace(cfg, encoder_precision=precision, update_threads=threads)


def apply_runtime(cfg: TrainConfig) -> None:
    """Export the resolved runtime settings to this process's environment, which the vector
    env's worker processes inherit (they build their encoders from it)."""
    import os

    if cfg.encoder_precision:
        os.environ["CRRL_ENCODER_PRECISION"] = cfg.encoder_precision
    if cfg.update_threads >= 0:
        os.environ["CRRL_UPDATE_THREADS"] = str(cfg.update_threads)
