"""``rsl_rl.env.VecEnv`` over N scenario worlds (Gymnasium vector env underneath).

Each world is a :class:`~crrl_mj.train.gym_env.DrivingGymEnv` with both egos; the worlds run
in worker processes through Gymnasium's ``AsyncVectorEnv`` (``vectorization="async"``, shared
memory for the frames, same-step auto-reset; ``worlds_per_process=K`` puts K worlds in each
process and encodes their frames in one batch, :mod:`crrl_mj.train.world_group`) or in-process
(``"sync"``, for tests and single-world runs). The learning egos (``learners``, default V2 only) are the rows PPO sees:
``num_envs = worlds x len(learners)``, world-major. An ego that does not learn is driven by
``other_policy`` (a frozen :class:`~crrl_mj.train.policy.DrivingPolicy`, e.g. V1 replaying the
pretrained driver, evaluated here in the main process on the same batched encoder call) or,
without one, by the scripted lane follower inside its world.

Observations are ``TensorDict({"policy": (num_envs, 100)})``: the frozen encoder's 95-d
posterior mean of the ego's segmentation frame + its 5 nav features. Frames of every world and
ego are encoded in one batched call in the main process.

``step`` is ``step_async`` (the frozen driver's actions, then the worlds start) followed by
``step_wait_deferred`` (the worlds' results, iteration-boundary resets, the next observations)
and the function it returns (rewards, dones, extras). The trainer's overlapped rollout calls
them apart, so the main process's bookkeeping of one step runs while the worlds compute the
next (:meth:`crrl_mj.train.trainer.Trainer._overlapped_rollout`; the same numbers).

Iteration boundaries (``rollout_steps``): every ``rollout_steps`` steps all worlds are reset to
fresh episodes seeded by ``(seed, iteration, world)``, and the step reports them done with
``time_outs`` set (a truncation, so PPO bootstraps). Each PPO iteration therefore starts from
a state that depends only on the seed and the iteration index, which is what makes a resumed
run identical to an uninterrupted one. ``set_iteration(k)`` jumps there (used on resume).

``extras``: ``time_outs`` (num_envs,), ``log`` (means of the episodes that ended this step,
``Episode/...`` keys for rsl-rl's logger), ``episodes`` (one summary dict per ended episode
with ``world`` and ``scenario``), ``executed_actions`` / ``executed_mask`` (the commands the
recovery arbiter actually sent, for :class:`~crrl_mj.train.ppo.ExecutedActionPPO`).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from crrl_mj.envs import ALL_SCENARIOS
from crrl_mj.envs.task import EGO_NAMES
from crrl_mj.train.gym_env import DrivingGymEnv
from crrl_mj.train.policy import OBS_GROUP, DrivingPolicy, ObservationEncoder

VECTORIZATIONS = ("async", "sync", "ray")


def episode_seed(seed: int, iteration: int, world: int) -> int:
    """Seed of the episode world ``world`` starts at iteration ``iteration``."""
    return int(np.random.SeedSequence([int(seed), int(iteration), int(world), 0x5EED]).generate_state(1)[0])


class _SpacesOnly(gym.Env):
    """What ``AsyncVectorEnv`` builds in the main process to read the spaces: no simulator,
    no EGL context, no MCAP file (the real world is built once, in its worker)."""

    def __init__(self, camera: bool, latent: bool) -> None:
        self.observation_space, self.action_space = DrivingGymEnv.spaces(camera, latent)


def _make_world(kwargs: dict[str, Any], spaces_only_in_main: bool = False, main_process: bool = False) -> gym.Env:
    import multiprocessing

    if spaces_only_in_main and multiprocessing.parent_process() is None:
        return _SpacesOnly(bool(kwargs.get("camera", True)), kwargs.get("latent_encoder") is not None)
    from crrl_mj.train.world_group import worker_setup

    # in a worker: signals left to the main process; everywhere: one thread per library and
    # triton's import stack before the first render
    worker_setup(main_process=main_process)
    return DrivingGymEnv(**kwargs)


class DrivingVecEnv(VecEnv):
    """See the module docstring.

    Args:
        scenarios: one scenario name per world (or one name and ``num_worlds``).
        num_worlds: worlds when ``scenarios`` is a single name.
        learners: egos whose rows PPO controls, e.g. ``("v2",)`` or ``("v1", "v2")``.
        encoder: the observation encoder (default: shipped encoder).
        other_policy: frozen driver of the non-learning ego(s); None = scripted driver.
        seed: base seed (worlds' props: ``seed + world``; episodes: :func:`episode_seed`).
        max_steps: episode step limit.
        rollout_steps: steps per PPO iteration (None: no forced resets).
        env_kwargs: more :class:`DrivingGymEnv` arguments (recovery, reward, terminate_on,
            risk_model path, num_npcs, ...), the same for every world.
        telemetry_dir: write ``world_{i}_{scenario}.mcap`` there (None: no MCAP).
        vectorization: ``"async"`` (processes), ``"sync"`` (in-process) or ``"ray"`` (Ray
            actors, one per world; :class:`crrl_mj.train.ray_vecenv.RayDrivingVecEnv` for
            more worlds per actor).
        encode_in_workers: with ``"async"``, each world process encodes its own two frames
            (default; rendering and encoding of different worlds overlap, ~2x the steps/s
            of encoding in the main process, which then only runs the MLPs). Needs an
            encoder loaded from a file. The latents are the same either way.
        worlds_per_process: with ``"async"``, worlds per worker process (default 1; it must
            divide the number of worlds): each process steps its worlds one after the other
            and encodes all their frames in one batch (:mod:`crrl_mj.train.world_group`;
            faster where there are fewer cores than worlds, e.g. 4 worlds in 2 processes on a
            2-core machine). Given the same actions the transitions are those of one world
            per process; only the latents' float rounding depends on the encoder's batch
            (~2e-6; see the module's docstring).
    """

    def __init__(
        self,
        scenarios: str | Sequence[str],
        *,
        num_worlds: int = 1,
        learners: Sequence[str] = ("v2",),
        encoder: ObservationEncoder | None = None,
        other_policy: DrivingPolicy | None = None,
        seed: int = 0,
        max_steps: int = 500,
        rollout_steps: int | None = None,
        env_kwargs: dict[str, Any] | None = None,
        telemetry_dir: str | Path | None = None,
        vectorization: str = "async",
        encode_in_workers: bool = True,
        worlds_per_process: int = 1,
        device: str = "cpu",
        cfg: dict | None = None,
    ) -> None:
        if isinstance(scenarios, str):
            scenarios = [scenarios] * int(num_worlds)
        self.scenarios = list(scenarios)
        if not self.scenarios:
            raise ValueError("need at least one world")
        for s in self.scenarios:
            if s not in ALL_SCENARIOS:
                raise ValueError(f"unknown scenario {s!r}; valid scenarios: {', '.join(ALL_SCENARIOS)}")
        bad = [v for v in learners if v not in EGO_NAMES]
        if bad or not learners or len(set(learners)) != len(learners):
            raise ValueError(f"learners must be distinct names from {EGO_NAMES}, got {tuple(learners)}")
        if vectorization not in VECTORIZATIONS:
            raise ValueError(f"unknown vectorization {vectorization!r}; allowed: {', '.join(VECTORIZATIONS)}")
        if int(worlds_per_process) < 1 or len(self.scenarios) % int(worlds_per_process):
            raise ValueError(f"worlds_per_process={worlds_per_process} must be >= 1 and divide the number of worlds "
                             f"({len(self.scenarios)})")
        if int(worlds_per_process) > 1 and vectorization != "async":
            raise ValueError(f"worlds_per_process={worlds_per_process} needs vectorization='async' (got {vectorization!r})")
        self.worlds_per_process = int(worlds_per_process)
        if rollout_steps is not None and int(rollout_steps) < 1:
            raise ValueError(f"rollout_steps must be >= 1, got {rollout_steps}")
        self.learner_idx = [EGO_NAMES.index(v) for v in learners]
        self.other_idx = [k for k in range(len(EGO_NAMES)) if k not in self.learner_idx]
        self.learners = tuple(learners)
        self.encoder = encoder or ObservationEncoder()
        self.other_policy = other_policy
        self.seed = int(seed)
        self.num_worlds = len(self.scenarios)
        self.num_envs = self.num_worlds * len(self.learner_idx)
        self.num_actions = 2
        self.max_episode_length = int(max_steps)
        self.rollout_steps = None if rollout_steps is None else int(rollout_steps)
        self.device = device
        self.cfg = cfg or {}
        self.episode_length_buf = torch.zeros(self.num_envs, dtype=torch.long)
        self.iteration = 0
        self._t_in_iteration = 0

        env_kwargs = dict(env_kwargs or {})
        self.encode_in_workers = bool(encode_in_workers and vectorization == "async" and len(self.scenarios) > 1
                                      and self.encoder.path is not None)
        if self.encode_in_workers:
            env_kwargs["latent_encoder"] = str(self.encoder.path)
            env_kwargs["latent_options"] = self.encoder.options  # the same inference path there
        drivers = ["policy" if (k in self.learner_idx or other_policy is not None) else "scripted"
                   for k in range(len(EGO_NAMES))]
        fns = []
        self.telemetry_paths: list[Path] = []
        for w, scenario in enumerate(self.scenarios):
            kw = dict(env_kwargs, scenario=scenario, seed=self.seed + w, max_steps=self.max_episode_length,
                      drivers=tuple(drivers))
            if telemetry_dir is not None:
                path = Path(telemetry_dir) / f"world_{w}_{scenario}.mcap"
                self.telemetry_paths.append(path)
                kw["telemetry"] = str(path)
                meta = dict(kw.get("telemetry_metadata") or {})
                meta.setdefault("world", w)
                kw["telemetry_metadata"] = meta
            fns.append(kw)
        self._sent: tuple[torch.Tensor, np.ndarray | None] | None = None  # a step sent, not collected
        self._closed = True  # until the worlds exist
        self.vec = self._make_vec(fns, vectorization)
        from crrl_mj.train.world_group import GroupedWorlds

        self._async = isinstance(self.vec, (AsyncVectorEnv, GroupedWorlds))
        self._closed = False
        with self._worker_errors():
            raw, _ = self.vec.reset(seed=self._seeds(0))
        self._obs_all = self._encode(raw)

    @contextlib.contextmanager
    def _worker_errors(self):
        """A world process that died (a pipe closed under the main process: "Connection reset
        by peer", EOF) is a one-line ``ChildProcessError`` (an ``OSError``, which the CLIs print
        as one line) saying which process and how it ended."""
        try:
            yield
        except (EOFError, ConnectionResetError, BrokenPipeError) as exc:
            from crrl_mj.train.worker import dead_workers

            dead = dead_workers(getattr(self.vec, "processes", ()))
            raise ChildProcessError(f"a world process died ({dead or type(exc).__name__})") from None

    def _make_vec(self, world_kwargs: list[dict[str, Any]], vectorization: str):
        """The vector env over the worlds' ``DrivingGymEnv`` kwargs; ``"ray"``: one Ray actor per
        world (:mod:`crrl_mj.train.ray_vecenv`, frames encoded here)."""
        if vectorization == "ray":
            from crrl_mj.train.ray_vecenv import RayWorlds

            return RayWorlds(world_kwargs)
        if vectorization == "async" and self.worlds_per_process > 1:
            from crrl_mj.train.world_group import GroupedWorlds

            return GroupedWorlds(world_kwargs, self.worlds_per_process)
        if vectorization == "async" and self.num_worlds > 1:
            return AsyncVectorEnv([functools.partial(_make_world, kw, True) for kw in world_kwargs], shared_memory=True,
                                  context="spawn", autoreset_mode=AutoresetMode.SAME_STEP)
        return SyncVectorEnv([functools.partial(_make_world, kw, main_process=True) for kw in world_kwargs],
                             autoreset_mode=AutoresetMode.SAME_STEP)

    # ------------------------------------------------------------------ rsl-rl API
    def get_observations(self) -> TensorDict:
        return self._learner_obs(self._obs_all)

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        self.step_async(actions)
        obs, finish = self.step_wait_deferred()
        rewards, dones, extras = finish()
        return obs, rewards, dones, extras

    def step_async(self, actions: torch.Tensor) -> None:
        """Send the learners' ``actions`` (and the frozen driver's, computed here) to the worlds
        without waiting for them; :meth:`step_wait_deferred` collects the step."""
        actions = actions.detach().to("cpu", torch.float32)
        if actions.shape != (self.num_envs, self.num_actions):
            raise ValueError(f"actions must have shape {(self.num_envs, self.num_actions)}, got {tuple(actions.shape)}")
        if self._sent is not None:
            raise RuntimeError("step_async called twice without step_wait_deferred")
        W, L = self.num_worlds, len(self.learner_idx)
        full = np.zeros((W, len(EGO_NAMES), 2), dtype=np.float32)
        full[:, self.learner_idx] = actions.numpy().reshape(W, L, 2)
        if self.other_policy is not None and self.other_idx:
            other_obs = self._obs_all[:, self.other_idx].reshape(-1, self._obs_all.shape[-1])
            other_act = self.other_policy.act_obs(other_obs).numpy()
            full[:, self.other_idx] = np.clip(other_act, -1.0, 1.0).reshape(W, len(self.other_idx), 2)
        if self._async:
            with self._worker_errors():
                self.vec.step_async(full)
            self._sent = (actions, None)
        else:  # in-process (or Ray) worlds: stepped in step_wait_deferred
            self._sent = (actions, full)

    def step_wait_deferred(self) -> tuple[TensorDict, Callable[[], tuple[torch.Tensor, torch.Tensor, dict]]]:
        """Wait for the step :meth:`step_async` sent; return the next observations and a function
        that returns ``(rewards, dones, extras)`` of that step (what :meth:`step` returns besides
        the observations). The iteration-boundary resets and everything that talks to the worlds
        happen here; the function only reads this step's results, so a caller may run it while
        the worlds compute the next step (the trainer's overlapped rollout). Call it before the
        next ``step_wait_deferred``."""
        if self._sent is None:
            raise RuntimeError("step_wait_deferred called without step_async")
        actions, full = self._sent
        self._sent = None
        with self._worker_errors():
            raw, _, term, trunc, infos = self.vec.step(full) if full is not None else self.vec.step_wait()
        W, L = self.num_worlds, len(self.learner_idx)
        ended = np.logical_or(term, trunc)
        final = infos.get("final_info", {})
        episodes = self._episodes(final, ended)

        self._t_in_iteration += 1
        boundary = self.rollout_steps is not None and self._t_in_iteration >= self.rollout_steps
        running = ~ended
        if boundary:
            # iteration boundary: every world restarts from its (seed, iteration) episode; the
            # worlds that just ended were already auto-reset with that seed (set_next_seed)
            summaries = self._summaries() if np.any(running) else []
            for w in np.flatnonzero(running):
                summary = dict(summaries[w])
                summary.update(world=int(w), scenario=self.scenarios[w], truncated_by_iteration=True)
                episodes.append(summary)
            self.iteration += 1
            self._t_in_iteration = 0
            if np.any(running):
                fresh, _ = self._reset_worlds(running, self._seeds(self.iteration))
                for key in raw:
                    raw[key][running] = fresh[key][running]
        if self.rollout_steps is not None and self._t_in_iteration == self.rollout_steps - 1:
            # a world that ends on the boundary step auto-resets straight into the next
            # iteration's seeded episode (no second reset, no one-row episode in the logs)
            self._set_next_seeds(self._seeds(self.iteration + 1))
        self._obs_all = self._encode(raw)

        def finish() -> tuple[torch.Tensor, torch.Tensor, dict]:
            rewards_w = self._merge(infos, final, "rewards", ended, (W, len(EGO_NAMES)))
            executed_w = self._merge(infos, final, "executed", ended, (W, len(EGO_NAMES), 2))
            recovering_w = self._merge(infos, final, "recovering", ended, (W, len(EGO_NAMES))).astype(bool)
            failed_w = self._merge(infos, final, "failed", ended, (W, len(EGO_NAMES))).astype(bool)
            # per ego row: a terminated episode is terminal only for the ego whose failure ended
            # it (the other ego was cut short: a truncation, PPO bootstraps its value)
            timeout_e = np.logical_and(ended[:, None], ~np.logical_and(term[:, None], failed_w))
            done_w = ended
            if boundary:
                timeout_e = np.logical_or(timeout_e, running[:, None])
                done_w = np.ones(W, dtype=bool)
            rewards = torch.as_tensor(rewards_w[:, self.learner_idx].reshape(-1), dtype=torch.float32)
            dones = torch.as_tensor(np.repeat(done_w, L), dtype=torch.long)
            time_outs = torch.as_tensor(timeout_e[:, self.learner_idx].reshape(-1), dtype=torch.long)
            self.episode_length_buf += 1
            self.episode_length_buf[dones.bool()] = 0
            mask = torch.as_tensor(recovering_w[:, self.learner_idx].reshape(-1))
            executed = torch.as_tensor(executed_w[:, self.learner_idx].reshape(-1, 2), dtype=torch.float32)
            extras: dict[str, Any] = {
                "time_outs": time_outs,
                # rows that were not overridden carry the policy's action bit for bit
                "executed_actions": torch.where(mask.unsqueeze(-1), executed, actions),
                "executed_mask": mask,
                "episodes": episodes,
            }
            if episodes:
                keys = [k for k, v in episodes[0].items() if isinstance(v, (int, float)) and not isinstance(v, bool)
                        and k != "world"]
                extras["log"] = {f"Episode/{k}": float(np.mean([e[k] for e in episodes if k in e])) for k in keys}
            return rewards, dones, extras

        return self._learner_obs(self._obs_all), finish

    # ------------------------------------------------------------------ control
    def set_iteration(self, iteration: int) -> None:
        """Restart every world at the first episode of ``iteration`` (resume)."""
        self.iteration = int(iteration)
        self._t_in_iteration = 0
        with self._worker_errors():
            raw, _ = self.vec.reset(seed=self._seeds(self.iteration))
        self._obs_all = self._encode(raw)
        self.episode_length_buf.zero_()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.vec.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ internals
    def _seeds(self, iteration: int) -> list[int]:
        return [episode_seed(self.seed, iteration, w) for w in range(self.num_worlds)]

    def _encode(self, raw: dict[str, np.ndarray]) -> torch.Tensor:
        """(W, 2, 100) observations of every ego (non-learners zero when scripted)."""
        W, E = self.num_worlds, len(EGO_NAMES)
        if "latent" in raw:  # encoded in the workers
            obs = np.concatenate([raw["latent"], raw["nav"]], axis=-1)
            return torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
        needed = self.learner_idx + (self.other_idx if self.other_policy is not None else [])
        needed = sorted(needed)
        seg = raw["segmentation"][:, needed].reshape(-1, *raw["segmentation"].shape[2:])
        nav = raw["nav"][:, needed].reshape(-1, raw["nav"].shape[-1])
        enc = self.encoder(seg, nav).reshape(W, len(needed), -1)
        out = torch.zeros(W, E, enc.shape[-1])
        out[:, needed] = enc
        return out

    def _learner_obs(self, obs_all: torch.Tensor) -> TensorDict:
        x = obs_all[:, self.learner_idx].reshape(self.num_envs, -1)
        return TensorDict({OBS_GROUP: x}, batch_size=[self.num_envs])

    @staticmethod
    def _merge(infos: dict, final: dict, key: str, done: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        out = np.zeros(shape, dtype=np.float64)
        if key in infos:
            live = infos.get(f"_{key}", np.ones(shape[0], bool))
            out[live] = np.stack(list(infos[key][live])) if np.any(live) else out[live]
        if np.any(done) and key in final:
            mask = final.get(f"_{key}", done)
            sel = np.logical_and(done, mask)
            if np.any(sel):
                out[sel] = np.stack(list(final[key][sel]))
        return out

    def _episodes(self, final: dict, done: np.ndarray) -> list[dict[str, Any]]:
        out = []
        ep = final.get("episode")
        if ep is None or not np.any(done):
            return out
        mask = final.get("_episode", done)
        for w in np.flatnonzero(np.logical_and(done, mask)):
            rec = {k: float(v[w]) for k, v in ep.items() if not k.startswith("_")}
            rec.update(world=int(w), scenario=self.scenarios[w], truncated_by_iteration=False)
            out.append(rec)
        return out

    def _set_next_seeds(self, seeds: list[int]) -> None:
        if isinstance(self.vec, SyncVectorEnv):
            for env, seed in zip(self.vec.envs, seeds, strict=True):
                env.unwrapped.set_next_seed(seed)
        else:
            self.vec.set_attr("_pending_seed", list(seeds))

    def _reset_worlds(self, mask: np.ndarray, seeds: list[int]):
        """Reset only the worlds in ``mask`` (the others keep their fresh auto-reset)."""
        # an explicit seed takes precedence over (and clears) a pending one
        seeds = [s if m else None for s, m in zip(seeds, mask, strict=True)]
        with self._worker_errors():
            return self.vec.reset(seed=seeds, options={"reset_mask": np.asarray(mask, dtype=bool)})

    def _summaries(self) -> list[dict[str, Any]]:
        if isinstance(self.vec, SyncVectorEnv):
            return [dict(e.unwrapped.episode_summary()) for e in self.vec.envs]
        return [dict(r) for r in self.vec.call("episode_summary")]
