"""One scenario world, both egos, as a Gymnasium environment (the unit the VecEnv vectorises).

``DrivingGymEnv`` wraps a ``crrl_mj.envs`` dm_env environment and adds what training and
evaluation need around it, per ego vehicle (row 0 = V1, row 1 = V2):

- **drivers**: ``"policy"`` (the row of the step's action is used) or ``"scripted"`` (the
  pure-pursuit :class:`~crrl_mj.envs.drivers.LaneFollower` drives that car, the action row is
  ignored);
- **recovery**: ``"none"``, ``"heuristic"`` (cycling) or ``"causal"`` (risk-ranked), one
  :class:`~crrl_mj.train.recovery.RecoveryArbiter` per ego that sits between the action and
  the simulator; every decision is a ``/{v}/recovery`` MCAP event;
- **reward**: ``"pretrain"`` (docs/environments.md, the environment's own) or ``"causal"`` (docs/training.md, speed
  tiers, collision, recovery progress and causal shaping with P(failure | s, a));
- **telemetry**: an optional MCAP file with every step of every episode.

Observations: ``{"segmentation": (2, 80, 160, 3) uint8, "nav": (2, 5) float32}``. The reward
returned by ``step`` is V2's (Gymnasium wants a scalar); ``info["rewards"]`` has both, and
``info["executed"]`` the ``(2, 2)`` pre-smoothing commands that reached the simulator (equal to
the action rows outside recovery). ``terminated`` is a failure under ``terminate_on``;
``truncated`` is the step limit or a physics divergence.

Seeding: ``seed`` fixes the world (props); ``reset(seed=s)`` re-seeds the episode stream (spawn
jitter, traffic, scripted perturbations), so the same ``s`` starts the same episode. A reset
without a seed continues the stream. torch is imported only with ``latent_encoder``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import dm_env
import gymnasium as gym
import numpy as np

import crrl_mj  # noqa: F401  (selects MUJOCO_GL=egl before mujoco is imported)
from crrl_mj.assets import vehicle as car
from crrl_mj.causal.features import obstacle_state, pair_state
from crrl_mj.envs import ALL_SCENARIOS, load
from crrl_mj.envs.drivers import LaneFollower
from crrl_mj.envs.task import EGO_NAMES, TERMINATIONS
from crrl_mj.train.recovery import (
    RecoveryArbiter,
    RecoveryConfig,
    StretchTracker,
    VehicleState,
    make_selector,
)
from crrl_mj.train.reward import CausalRewardConfig, causal_reward

RECOVERY_MODES = ("none", "heuristic", "causal")
DRIVER_MODES = ("policy", "scripted")
REWARD_MODES = ("pretrain", "causal")
_SELECTOR = {"heuristic": "heuristic_cycling", "causal": "causal_risk_ranked"}


def _per_ego(value: str | Sequence[str], allowed: tuple[str, ...], name: str) -> tuple[str, str]:
    values = (value, value) if isinstance(value, str) else tuple(value)
    if len(values) != len(EGO_NAMES):
        raise ValueError(f"{name} needs one entry per ego (v1, v2), got {values!r}")
    for v in values:
        if v not in allowed:
            raise ValueError(f"unknown {name} {v!r}; allowed: {', '.join(allowed)}")
    return values  # type: ignore[return-value]


def encode_observations(raws: Sequence[Mapping[str, np.ndarray]], encoder: Any,
                        drivers: Sequence[str]) -> list[dict[str, np.ndarray]]:
    """``{"nav", "segmentation"}`` observations of one or more worlds -> ``{"nav", "latent"}``,
    all their frames in one batched encoder call (``encoder``: an
    :class:`~crrl_mj.train.policy.ObservationEncoder`). Only the policy-driven egos
    (``drivers``) need a latent; a scripted ego's row stays zero."""
    rows = [k for k, d in enumerate(drivers) if d == "policy"]
    out = [{"nav": r["nav"], "latent": np.zeros((len(EGO_NAMES), 95), np.float32)} for r in raws]
    if rows and raws:
        seg = np.concatenate([np.asarray(r["segmentation"])[rows] for r in raws])
        latents = encoder.latents(seg).numpy()
        for i, o in enumerate(out):
            o["latent"][rows] = latents[i * len(rows):(i + 1) * len(rows)]
    return out


def _collided(obs: Mapping[str, Any], vehicle: str) -> bool:
    """This step's collision event of ``vehicle``: the arbiter's own test."""
    return VehicleState.from_observation(obs, vehicle).collision


class _RewardOverride(dm_env.Environment):
    """Sits under the telemetry wrapper and swaps in the causal reward, so MCAP logs it.

    The collision term is charged on contact *onsets* (``CausalRewardConfig.
    charge_collision_once``): its own :class:`StretchTracker` per ego, fed the same contact
    flags and gap as the arbiter's, so reward, arbiter and counters agree on one collision.
    """

    def __init__(self, env: dm_env.Environment, config: CausalRewardConfig,
                 contact_gap_steps: int = 1) -> None:
        self._env = env
        self.config = config
        self.contacts = [StretchTracker(contact_gap_steps) for _ in EGO_NAMES]
        self.recovering = np.zeros(len(EGO_NAMES), dtype=bool)
        self.failure_risk: list[float | None] = [None] * len(EGO_NAMES)
        self.terms: list[dict[str, float]] = [{} for _ in EGO_NAMES]
        self.telemetry: Any = None  # set when a TelemetryWrapper sits above: it logs the terms

    def reset(self) -> dm_env.TimeStep:
        for tracker in self.contacts:
            tracker.reset()
        return self._env.reset()

    def step(self, action) -> dm_env.TimeStep:
        ts = self._env.step(action)
        if ts.first():
            return ts
        obs = ts.observation
        rewards = np.zeros(len(EGO_NAMES))
        diverged = bool(obs.get("physics_diverged", False))
        for k, v in enumerate(EGO_NAMES):
            contact = _collided(obs, v)
            if bool(obs.get(f"{v}/respawned", False)):
                self.contacts[k].end()
            onset = self.contacts[k].update(contact)
            charged = onset if self.config.charge_collision_once else contact
            r = causal_reward(float(obs[f"{v}/speed_kmh"]), charged, bool(self.recovering[k]),
                              self.failure_risk[k], self.config)
            rewards[k] = 0.0 if diverged else r.total
            self.terms[k] = dict(r.terms)
            if self.telemetry is not None:
                self.telemetry.set_reward_terms(v, self.terms[k])
        return ts._replace(reward=rewards)

    def action_spec(self):
        return self._env.action_spec()

    def observation_spec(self):
        return self._env.observation_spec()

    def reward_spec(self):
        return self._env.reward_spec()

    def discount_spec(self):
        return self._env.discount_spec()

    def close(self) -> None:
        self._env.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)


class DrivingGymEnv(gym.Env):
    """Both egos of one ``crrl_mj.envs`` world; see the module docstring.

    Args:
        scenario: one of ``ALL_SCENARIOS``.
        seed: world seed (props) and the first episode stream's seed.
        max_steps: control steps (50 ms) per episode.
        drivers: per ego ``"policy"`` | ``"scripted"`` (a single string applies to both).
        recovery: per ego ``"none"`` | ``"heuristic"`` | ``"causal"``.
        risk_model: a fitted ``crrl_mj.causal.RiskModel`` or the path of one; needed by
            ``"causal"`` recovery, and (when given) also feeds the causal reward's shaping term.
        recovery_config: numbers of the recovery module (default: the paper's).
        reward: ``"pretrain"`` | ``"causal"``.
        reward_config: constants of the causal reward.
        terminate_on: failures that end an episode (default: docs/environments.md's pretraining set; use
            ``()`` for causal training and evaluation, where recovery handles failures).
        telemetry: path of an MCAP file to write (never overwritten), or None.
        telemetry_metadata: extra run metadata (``scenario``/``seed``/``step_limit`` are filled in).
        log_images: also log segmentation frames to MCAP (every ``image_every`` steps).
        num_npcs, num_pedestrians, camera, spawn_jitter, vehicle: passed to ``crrl_mj.envs.load``.
        target_speed_kmh, perturb_prob: scripted drivers' settings.
        latent_encoder: path of a frozen encoder file: the observation then carries
            ``"latent"`` (2, 95) float32 (the policy's latent of each ego's frame, computed
            here) instead of the frames. Vector envs use it to encode inside the worker
            processes, so rendering and encoding of different worlds overlap (imports torch).
        latent_options: keyword options of that encoder's inference path
            (:class:`~crrl_mj.train.policy.ObservationEncoder`: ``precision`` (``auto``
            default, ``mixed``, ``int8fc``, ``fp32`` exact, ``bf16``, ``int8``), ``channels_last``; default: its
            defaults). The vector env passes its own encoder's options.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        scenario: str = "tjunction",
        *,
        seed: int = 0,
        max_steps: int = 500,
        drivers: str | Sequence[str] = "policy",
        recovery: str | Sequence[str] = "none",
        risk_model: Any = None,
        recovery_config: RecoveryConfig | None = None,
        reward: str = "pretrain",
        reward_config: CausalRewardConfig | None = None,
        terminate_on: Sequence[str] = TERMINATIONS,
        telemetry: str | Path | None = None,
        telemetry_metadata: Mapping[str, Any] | None = None,
        log_images: bool = False,
        image_every: int = 5,
        num_npcs: int = 30,
        num_pedestrians: int = 10,
        camera: bool = True,
        spawn_jitter: bool = True,
        vehicle: str = "default",
        target_speed_kmh: float = 20.0,
        perturb_prob: float = 0.0,
        latent_encoder: str | Path | None = None,
        latent_options: Mapping[str, Any] | None = None,
    ) -> None:
        if scenario not in ALL_SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; valid scenarios: {', '.join(ALL_SCENARIOS)}")
        if reward not in REWARD_MODES:
            raise ValueError(f"unknown reward {reward!r}; allowed: {', '.join(REWARD_MODES)}")
        self.scenario = scenario
        self.drivers = _per_ego(drivers, DRIVER_MODES, "driver")
        self.recovery = _per_ego(recovery, RECOVERY_MODES, "recovery")
        self.reward_mode = reward
        self.max_steps = int(max_steps)
        if isinstance(risk_model, (str, Path)):
            from crrl_mj.causal import RiskModel

            risk_model = RiskModel.load(risk_model)
        if "causal" in self.recovery and risk_model is None:
            raise ValueError("recovery 'causal' needs risk_model (a fitted crrl_mj.causal model or its path)")
        self.risk_model = risk_model
        self.recovery_config = recovery_config or RecoveryConfig()
        self.camera = bool(camera)

        env = load(scenario, seed=int(seed), max_steps=self.max_steps, camera=self.camera,
                   num_npcs=num_npcs, num_pedestrians=num_pedestrians,
                   terminate_on=tuple(terminate_on), spawn_jitter=spawn_jitter, vehicle=vehicle)
        self._base = env
        gap = self.recovery_config.contact_gap_steps
        self._override = (_RewardOverride(env, reward_config or CausalRewardConfig(), gap)
                          if reward == "causal" else None)
        # the env's own contact stretches (counters and the contact respawn rule), every ego
        self._contacts = [StretchTracker(gap) for _ in EGO_NAMES]
        self._respawn_reason: list[str | None] = [None] * len(EGO_NAMES)
        inner = self._override or env
        self.telemetry = None
        if telemetry is not None:
            from crrl_mj.telemetry import TelemetryWrapper

            meta = {"scenario": scenario, "seed": int(seed), "step_limit": self.max_steps,
                    **dict(telemetry_metadata or {})}
            if "config" not in meta:
                meta["config"] = json.dumps({"drivers": self.drivers, "recovery": self.recovery,
                                             "reward": reward, "terminate_on": list(terminate_on),
                                             "num_npcs": num_npcs, "num_pedestrians": num_pedestrians})
            self.telemetry = TelemetryWrapper(inner, telemetry, meta, log_images=log_images,
                                              image_every=image_every)
            inner = self.telemetry
            if self._override is not None:
                self._override.telemetry = self.telemetry
        self._env = inner

        self.arbiters: list[RecoveryArbiter | None] = []
        for mode in self.recovery:
            if mode == "none":
                self.arbiters.append(None)
            else:
                sel = make_selector(_SELECTOR[mode], self.recovery_config)
                # heuristic cycling ignores the model for selection, but with one the arbiter
                # still reports P(failure | s, a) for the causal reward's shaping term
                self.arbiters.append(RecoveryArbiter(self.recovery_config, sel, risk_model))
        lanes = env.task.world.lanes
        self._followers = [LaneFollower(lanes, v, target_speed_kmh=target_speed_kmh, perturb_prob=perturb_prob)
                           if d == "scripted" else None for v, d in zip(EGO_NAMES, self.drivers, strict=True)]

        self._latent = None
        if latent_encoder is not None:
            if not self.camera:
                raise ValueError("latent_encoder needs camera=True")
            from crrl_mj.train.policy import ObservationEncoder  # torch, on request only

            self._latent = ObservationEncoder(latent_encoder, **dict(latent_options or {}))
        self.observation_space, self.action_space = self.spaces(self.camera, latent=self._latent is not None)
        self._obs: Mapping[str, Any] | None = None
        self._ended = False  # the last step ended the episode: step() needs a reset() first
        self._pending_seed: int | None = None
        self._episode_seed = int(seed)
        self._episodes = 0
        self._steps = 0
        self._stats = self._new_stats()
        self._seed_streams(int(seed))

    @staticmethod
    def spaces(camera: bool = True, latent: bool = False) -> tuple[gym.spaces.Dict, gym.spaces.Box]:
        """(observation_space, action_space) of an env with or without cameras / latents."""
        h, w = car.CAMERA_HEIGHT, car.CAMERA_WIDTH
        spaces = {"nav": gym.spaces.Box(-np.inf, np.inf, (2, 5), np.float32)}
        if latent:
            spaces["latent"] = gym.spaces.Box(-np.inf, np.inf, (2, 95), np.float32)
        elif camera:
            spaces["segmentation"] = gym.spaces.Box(0, 255, (2, h, w, 3), np.uint8)
        return gym.spaces.Dict(spaces), gym.spaces.Box(-1.0, 1.0, (2, 2), np.float32)

    # ------------------------------------------------------------------ seeding
    def _seed_streams(self, seed: int) -> None:
        ss = np.random.SeedSequence([seed, 0xC22])
        task_seed, *driver_seeds = ss.generate_state(1 + len(EGO_NAMES))
        self._base.task._random = np.random.RandomState(int(task_seed))
        for f, s in zip(self._followers, driver_seeds, strict=True):
            if f is not None:
                f.rng = np.random.default_rng(int(s))

    # ------------------------------------------------------------------ gym API
    def set_next_seed(self, seed: int | None) -> None:
        """Seed the next reset, also one the vector env triggers itself (auto-reset)."""
        self._pending_seed = None if seed is None else int(seed)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None and self._pending_seed is not None:
            seed = self._pending_seed
        self._pending_seed = None
        super().reset(seed=seed)
        if seed is not None:
            self._episode_seed = int(seed)
            self._seed_streams(int(seed))
        for k, arb in enumerate(self.arbiters):
            if arb is not None:
                end = arb.reset(self._episodes)
                if end is not None and self.telemetry is not None:
                    self.telemetry.log_recovery_event(EGO_NAMES[k], end)
        for f in self._followers:
            if f is not None:
                f.reset()
        ts = self._env.reset()
        for tracker in self._contacts:
            tracker.reset()
        self._respawn_reason = [None] * len(EGO_NAMES)
        self._episodes += 1
        self._steps = 0
        self._stats = self._new_stats()
        o = self._obs = ts.observation
        self._ended = False
        self._stats["last_xy"] = np.stack([np.asarray(o[f"{v}/position"])[:2] for v in EGO_NAMES])
        return self._observation(o), {"seed": self._episode_seed}

    def step(self, action):
        if self._obs is None:
            raise RuntimeError("step() called before reset()")
        if self._ended:
            raise RuntimeError("the episode has ended (terminated or truncated); call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2, 2) or not np.isfinite(a).all():
            raise ValueError(f"action must be a finite (2, 2) array (rows v1, v2; columns steer, throttle), got {a.tolist()}")
        obs = self._obs
        requested = a.copy()
        for k, f in enumerate(self._followers):
            if f is not None:
                other = obs[f"{EGO_NAMES[1 - k]}/position"]
                requested[k] = f.act(obs, other)
        executed = requested.copy()
        recovering = np.zeros(2, dtype=bool)
        failure_risk: list[float | None] = [None, None]
        for k, arb in enumerate(self.arbiters):
            v = EGO_NAMES[k]
            if self._respawn_reason[k] is not None:
                # respawned before this action: the arbiter's pre-respawn state is stale
                if arb is not None:
                    end = arb.on_respawn()
                    if end is not None and self.telemetry is not None:
                        self.telemetry.log_recovery_event(v, end)
                self._base.task.request_respawn(k)  # again, if a blocked spawn delayed it
                continue
            if arb is None:
                continue
            state = VehicleState.from_observation(obs, v, self._risk_state(obs, k) if self.risk_model is not None else None)
            out = arb.step(state, requested[k])
            executed[k] = out.action
            recovering[k] = out.recovering
            failure_risk[k] = out.failure_risk
            if self.telemetry is not None:
                for event in out.events:
                    self.telemetry.log_recovery_event(v, event)
            if out.respawn:
                self._respawn(k, "failed_recovery")
                self._base.task.request_respawn(k)
                arb.on_respawn()
        if self.telemetry is not None:
            for k, v in enumerate(EGO_NAMES):
                self.telemetry.annotate(v, {"recovering": bool(recovering[k]), "action": requested[k].tolist()})
        if self._override is not None:
            self._override.recovering = recovering
            self._override.failure_risk = failure_risk
        ts = self._env.step(executed)
        self._obs = ts.observation
        self._steps += 1
        rewards = np.asarray(ts.reward, dtype=np.float64)
        o = ts.observation
        diverged = bool(o.get("physics_diverged", False))
        terminated = bool(ts.last() and ts.discount == 0.0)
        truncated = bool(ts.last() and not terminated)
        for k, reason in enumerate(self._respawn_reason):
            if reason is not None and bool(o[f"{EGO_NAMES[k]}/respawned"]):
                # it happened this step (a blocked spawn delays it): log and count it now
                if self.telemetry is not None:
                    self.telemetry.log_recovery_event(EGO_NAMES[k], {
                        "event": "respawn", "trigger": None, "reason": reason, "outcome": None,
                        "contact_steps": int(self._contacts[k].length),
                        "position": [float(x) for x in np.asarray(o[f"{EGO_NAMES[k]}/position"])[:2]]})
                self._contacts[k].end()
                self._stats["respawns"][k] += 1
                self._stats["respawn_" + reason][k] += 1
                self._respawn_reason[k] = None
        self._update_stats(o, rewards, recovering, executed)
        limit = self.recovery_config.respawn_contact_steps
        if limit > 0 and not ts.last():
            for k, tracker in enumerate(self._contacts):
                if tracker.active and tracker.length >= limit:
                    self._respawn(k, "contact_steps")
        info: dict[str, Any] = {
            "rewards": rewards,
            "executed": executed.astype(np.float32),
            "recovering": recovering,
            "speed_kmh": np.array([o[f"{v}/speed_kmh"] for v in EGO_NAMES], dtype=np.float64),
            "diverged": diverged,
            # which ego's failure ended the episode (terminated): the other one was truncated
            "failed": np.asarray(self._base.task.failed, dtype=bool).copy() if terminated else np.zeros(2, bool),
        }
        if ts.last():
            info["episode"] = self.episode_summary()
            self._ended = True
        return self._observation(o), float(rewards[1]), terminated, truncated, info

    def _respawn(self, k: int, reason: str) -> None:
        """Respawn ego ``k`` at the start of the next step (docs/recovery.md)."""
        if self._respawn_reason[k] is None:
            self._respawn_reason[k] = reason

    def close(self) -> None:
        if self._env is not None:
            for k, arb in enumerate(self.arbiters):
                if arb is not None and arb.recovering and self.telemetry is not None:
                    end = arb.reset(self._episodes)
                    if end is not None:
                        self.telemetry.log_recovery_event(EGO_NAMES[k], end)
            self._env.close()
            self._env = None

    # ------------------------------------------------------------------ helpers
    def _observation(self, o: Mapping[str, Any]) -> dict[str, np.ndarray]:
        out = {"nav": np.stack([o[f"{v}/nav"] for v in EGO_NAMES]).astype(np.float32)}
        if self.camera:
            out["segmentation"] = np.stack([o[f"{v}/segmentation"] for v in EGO_NAMES])
            if self._latent is not None:
                out = encode_observations([out], self._latent, self.drivers)[0]
        return out

    def _risk_state(self, obs: Mapping[str, Any], k: int) -> dict[str, object]:
        me, other = EGO_NAMES[k], EGO_NAMES[1 - k]
        state = pair_state(obs[f"{me}/position"], obs[f"{me}/velocity"], float(obs[f"{me}/yaw"]),
                           obs[f"{other}/position"], obs[f"{other}/velocity"], float(obs[f"{other}/yaw"]),
                           ego_is_v1=(k == 0))
        state["speed_kmh"] = float(obs[f"{me}/speed_kmh"])
        # touching something this step (crrl_mj.causal.features.in_contact: the telemetry's
        # collision flag, the risk model's contact_now node)
        state["in_contact"] = bool(float(obs[f"{me}/collision_impulse"]) > 0.0 or int(obs.get(f"{me}/collision_with", 0)) != 0)
        # ... with a vehicle that moves (crrl_mj.envs.proximity: a passing car, usually gone in 1 s)
        state["contact_moving"] = state["in_contact"] and bool(obs.get(f"{me}/contact_moving", False))
        if f"{me}/obstacles" in obs:  # nearest obstacle ahead / behind (rays), or beside that half of the car
            state.update(obstacle_state(obs[f"{me}/obstacles"], obs.get(f"{me}/proximity")))
        # the risk model is only asked while a recovery runs
        state["recovering"] = True
        return state

    @staticmethod
    def _new_stats() -> dict[str, np.ndarray]:
        z = lambda dtype=np.float64: np.zeros(len(EGO_NAMES), dtype=dtype)  # noqa: E731
        return {"reward": z(), "distance_m": z(), "speed_sum": z(), "collisions": z(np.int64),
                "contact_steps": z(np.int64), "longest_contact": z(np.int64), "respawns": z(np.int64),
                "respawn_failed_recovery": z(np.int64), "respawn_contact_steps": z(np.int64),
                "reverse_steps": z(np.int64),
                "off_road_steps": z(np.int64), "stalled_steps": z(np.int64), "recovery_steps": z(np.int64),
                "last_xy": None}

    def _update_stats(self, o: Mapping[str, Any], rewards: np.ndarray, recovering: np.ndarray,
                      executed: np.ndarray | None = None) -> None:
        s = self._stats
        xy = np.stack([np.asarray(o[f"{v}/position"])[:2] for v in EGO_NAMES])
        if s["last_xy"] is not None:
            step = np.linalg.norm(xy - s["last_xy"], axis=1)
            s["distance_m"] += np.where(np.asarray([o[f"{v}/respawned"] for v in EGO_NAMES]), 0.0, step)
        s["last_xy"] = xy
        speed = np.array([o[f"{v}/speed_kmh"] for v in EGO_NAMES])
        s["reward"] += rewards
        s["speed_sum"] += speed
        contact = [_collided(o, v) for v in EGO_NAMES]
        for k, tracker in enumerate(self._contacts):
            s["collisions"][k] += tracker.update(contact[k])  # onsets: one per contact stretch
        s["contact_steps"] += np.array(contact)
        s["longest_contact"] = np.maximum(s["longest_contact"], [t.length for t in self._contacts])
        if executed is not None:
            s["reverse_steps"] += recovering & (np.asarray(executed)[:, 1] < 0.0)
        s["off_road_steps"] += np.array([bool(o[f"{v}/off_road"]) for v in EGO_NAMES])
        s["stalled_steps"] += speed < self.recovery_config.stall_speed_kmh
        s["recovery_steps"] += recovering

    def episode_summary(self) -> dict[str, float]:
        """Scalars of the episode so far, per ego (``{name}_{v}``); in-memory, for logging only
        (evaluation reads its metrics from the MCAP files)."""
        s, n = self._stats, max(self._steps, 1)
        out: dict[str, float] = {"length": float(self._steps)}
        for k, v in enumerate(EGO_NAMES):
            out[f"reward_{v}"] = float(s["reward"][k])
            out[f"distance_m_{v}"] = float(s["distance_m"][k])
            out[f"mean_speed_kmh_{v}"] = float(s["speed_sum"][k] / n)
            out[f"collisions_{v}"] = float(s["collisions"][k])  # events (contact onsets)
            out[f"contact_steps_{v}"] = float(s["contact_steps"][k])
            out[f"longest_contact_{v}"] = float(s["longest_contact"][k])
            out[f"respawns_{v}"] = float(s["respawns"][k])
            out[f"respawns_failed_recovery_{v}"] = float(s["respawn_failed_recovery"][k])
            out[f"respawns_contact_steps_{v}"] = float(s["respawn_contact_steps"][k])
            out[f"off_road_pct_{v}"] = 100.0 * float(s["off_road_steps"][k]) / n
            out[f"stalled_pct_{v}"] = 100.0 * float(s["stalled_steps"][k]) / n
            arb = self.arbiters[k]
            if arb is not None:
                st = arb.stats
                out[f"recoveries_{v}"] = float(st.recoveries)
                out[f"recovery_successes_{v}"] = float(st.successes)
                out[f"recovery_success_rate_{v}"] = float(st.success_rate)
                out[f"recovery_steps_{v}"] = float(s["recovery_steps"][k])
                out[f"recovery_timeouts_{v}"] = float(st.timeouts)
                out[f"recovery_reverse_steps_{v}"] = float(s["reverse_steps"][k])
                durations = st.durations
                out[f"recovery_one_step_{v}"] = float(sum(1 for d in durations if d <= 1))
                out[f"recovery_median_duration_{v}"] = float(np.median(durations)) if durations else float("nan")
                for trig, ds in st.trigger_durations.items():
                    out[f"recoveries_{trig}_{v}"] = float(st.triggers[trig])
                    out[f"recovery_duration_sum_{trig}_{v}"] = float(sum(ds))
        return out
