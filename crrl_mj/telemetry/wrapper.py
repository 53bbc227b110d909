"""A dm_env wrapper that logs every step of a crrl_mj environment to MCAP.

Telemetry is an observer (STYLE.md): the wrapper reads the observation keys of
docs/CONTRACTS.md and the per-vehicle reward of each TimeStep, and passes everything through
unchanged. Per step and vehicle it writes ``/{v}/telemetry``, ``/{v}/pose``, ``/{v}/reward``
(not on the reset step, which has no reward), ``/{v}/segmentation`` when the observation holds
``{v}/segmentation`` (every ``image_every`` steps), and one ``/scene`` update.

Counting: episodes are numbered from 0 in the order of resets (an auto-reset, i.e. a FIRST
time step returned by ``step``, starts a new episode too); the reset step is step 0 with
``respawned`` true.

Time: ``time_s`` is the physics time of the step (``env.physics.data.time`` when the
environment has one, else ``step * control_timestep``, 0.05 s by default). Message log times
are ``origin + episode start + (time_s - time_s at reset)`` in ns, with each episode starting
one control step after the previous episode's last message, so log times increase strictly
across the whole file. ``origin`` is the wall clock when the file was opened (Foxglove then
shows the run's real date, not 1970); pass ``time_origin_ns=0`` for byte-reproducible files.

Foxglove without setup (when the environment has MuJoCo ``physics``): at every episode start the
road meshes, props and lane lines (``/scene``, entities ``world/static`` and ``world/lanes``)
and each segmentation camera's ``/{v}/camera_calibration`` + ``/{v}/camera_transform``; every
``traffic_every`` steps the NPC cars and pedestrians (``/scene``, entity ``world/traffic``);
recovery starts and ends also as ``foxglove.Log`` lines on ``/log``. A layout for these topics
ships as ``crrl_mj/telemetry/foxglove_layout.json`` (Foxglove: Layouts -> Import from file).

``recovering`` and ``action`` default to False and the action row given to ``step``; the
recovery module overrides them (or adds fields) for the next step with :meth:`annotate`.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import dm_env
import numpy as np

from . import schemas
from .foxglove import SceneBuilder, camera_calibration, camera_transform, recovery_log
from .writer import McapRunWriter

DEFAULT_CONTROL_TIMESTEP_S = 0.05
"""20 Hz control, as in the paper; used when the environment reports no physics time."""

_OBSERVED_KEYS = (
    "speed_kmh", "position", "velocity", "yaw", "controls", "lane_offset_m",
    "heading_error_rad", "off_road", "collision_impulse", "collision_with", "stalled_steps",
)


def _scalar(value: Any) -> float | None:
    return None if value is None else float(value)


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def _vector(value: Any) -> list[float] | None:
    return None if value is None else np.asarray(value, dtype=np.float64).ravel().tolist()


class TelemetryWrapper(dm_env.Environment):
    """Wraps a ``dm_env.Environment`` and logs each step to an MCAP file.

    Args:
        env: the environment (action (2, 2) rows v1, v2, columns steer, throttle; reward (2,)).
        path: the ``.mcap`` file to create (see :class:`McapRunWriter`).
        metadata: the run metadata (scenario, seed, step_limit, config, git_rev).
        log_images: log ``{v}/segmentation`` frames when the observation has them.
        image_every: log a frame every this many steps of an episode (step 0 included).
        scene_every: log the ``/scene`` car cubes for Foxglove's 3D panel at each episode
            start and every this many steps (the cubes follow ``/{v}/pose``); 0 disables.
        traffic_every: log the NPC cars and pedestrians every this many steps; 0 disables
            (also the static road scene and camera calibrations, logged per episode).
        time_origin_ns: log time of the file's first message; default: the wall clock now.
        vehicles: vehicle names, in the row order of action and reward.
        **writer_options: passed to :class:`McapRunWriter` (chunk_size, compression,
            overwrite, max_chunk_age_s, car_size_m).
    """

    def __init__(
        self,
        env: dm_env.Environment,
        path: str | os.PathLike[str],
        metadata: Mapping[str, Any],
        *,
        log_images: bool = True,
        image_every: int = 1,
        scene_every: int = 20,
        traffic_every: int = 1,
        time_origin_ns: int | None = None,
        vehicles: Sequence[str] = schemas.VEHICLES,
        **writer_options: Any,
    ) -> None:
        if image_every < 1:
            raise ValueError(f"image_every must be >= 1, got {image_every}")
        self._env = env
        self._vehicles = tuple(schemas.check_vehicle(v) for v in vehicles)
        self._log_images = log_images
        self._image_every = int(image_every)
        if scene_every < 0:
            raise ValueError(f"scene_every must be >= 0, got {scene_every}")
        self._scene_every = int(scene_every)
        if traffic_every < 0:
            raise ValueError(f"traffic_every must be >= 0, got {traffic_every}")
        self._traffic_every = int(traffic_every)
        self._scene_builder: SceneBuilder | None = None
        self._scene_checked = False
        self.writer = McapRunWriter(path, metadata, **writer_options)
        """The underlying writer (e.g. for ``log_metrics`` or its ``failed`` flag)."""
        self.episode = -1
        """Index of the current episode (-1 before the first reset)."""
        self.step_in_episode = 0
        """Step index within the current episode (0 = the reset step)."""
        self._annotations: dict[str, dict[str, Any]] = {}
        self._reward_terms: dict[str, Mapping[str, Any]] = {}
        self._last_t_ns = -1
        origin = time.time_ns() if time_origin_ns is None else int(time_origin_ns)
        if origin < 0:
            raise ValueError(f"time_origin_ns must be >= 0, got {origin}")
        self._episode_start_ns = origin
        self._episode_time0_s = 0.0
        self._missing_warned = False
        control_timestep = getattr(env, "control_timestep", None)
        dt = control_timestep() if callable(control_timestep) else DEFAULT_CONTROL_TIMESTEP_S
        self._dt_s = float(dt)

    # ------------------------------------------------------------------ dm_env API
    def reset(self) -> dm_env.TimeStep:
        """Reset the environment and log the reset step (step 0, ``respawned`` true)."""
        timestep = self._env.reset()
        self._begin_episode()
        self._log_step(timestep, None)
        return timestep

    def step(self, action: Any) -> dm_env.TimeStep:
        """Step the environment and log the resulting step for every vehicle."""
        timestep = self._env.step(action)
        if timestep.first():
            # dm_env auto-reset after a LAST step: the action was not executed.
            self._begin_episode()
            self._log_step(timestep, None)
            return timestep
        self.step_in_episode += 1
        self._log_step(timestep, action)
        if timestep.last():
            # Close the chunk at the episode boundary, so a crash later never costs a
            # finished episode.
            self.writer.flush()
        return timestep

    def action_spec(self) -> Any:
        return self._env.action_spec()

    def observation_spec(self) -> Any:
        return self._env.observation_spec()

    def reward_spec(self) -> Any:
        return self._env.reward_spec()

    def discount_spec(self) -> Any:
        return self._env.discount_spec()

    def close(self) -> None:
        """Finish the MCAP file, then close the environment."""
        try:
            self.writer.close()
        finally:
            self._env.close()

    def __getattr__(self, name: str) -> Any:
        # Only called for attributes the wrapper lacks (physics, task, ...).
        if name == "_env":
            raise AttributeError(name)
        return getattr(self._env, name)

    # ------------------------------------------------------------------ recovery hooks
    def annotate(self, vehicle: str, fields: Mapping[str, Any]) -> None:
        """Set telemetry fields of ``vehicle`` for the next logged step only.

        Typically ``{"recovering": True, "action": policy_action}`` from the recovery module
        before it steps with its own action. Other keys become extra telemetry fields.
        """
        self._annotations.setdefault(schemas.check_vehicle(vehicle), {}).update(fields)

    def set_reward_terms(self, vehicle: str, terms: Mapping[str, Any]) -> None:
        """Set the ``terms`` of the next ``/{vehicle}/reward`` message."""
        self._reward_terms[schemas.check_vehicle(vehicle)] = terms

    def log_recovery_event(self, vehicle: str, event: Mapping[str, Any]) -> None:
        """Log a ``/{vehicle}/recovery`` event stamped with the last logged step.

        ``episode`` and ``step`` are filled in unless the event gives them.
        """
        record = {"episode": self.episode, "step": self.step_in_episode, **event}
        t_ns = max(self._last_t_ns, 0)
        self.writer.log_recovery_event(vehicle, record, t_ns)
        line = recovery_log(vehicle, record, t_ns)
        if line is not None:
            self.writer.log_foxglove(schemas.LOG_TOPIC, line, t_ns)

    # ------------------------------------------------------------------ internals
    def _begin_episode(self) -> None:
        self.episode += 1
        self.step_in_episode = 0
        if self._last_t_ns >= 0:
            self._episode_start_ns = self._last_t_ns + round(self._dt_s * 1e9)
        physics_time = self._physics_time()
        self._episode_time0_s = 0.0 if physics_time is None else physics_time

    def _physics_time(self) -> float | None:
        physics = getattr(self._env, "physics", None)
        data = getattr(physics, "data", None)
        t = getattr(data, "time", None)
        return None if t is None else float(t)

    def _times(self) -> tuple[float, int]:
        physics_time = self._physics_time()
        if physics_time is None:
            time_s = self.step_in_episode * self._dt_s
            elapsed_s = time_s
        else:
            time_s = physics_time
            elapsed_s = physics_time - self._episode_time0_s
        t_ns = self._episode_start_ns + round(elapsed_s * 1e9)
        # A physics reset inside an episode (divergence) must not move time backwards.
        t_ns = max(t_ns, self._last_t_ns + 1)
        self._last_t_ns = t_ns
        return time_s, t_ns

    def _warn_missing(self, observation: Mapping[str, Any]) -> None:
        missing = [
            f"{v}/{k}" for v in self._vehicles for k in _OBSERVED_KEYS if f"{v}/{k}" not in observation
        ]
        if missing:
            warnings.warn(
                f"telemetry: observation lacks {missing}; those fields are logged as null",
                stacklevel=4,
            )

    def _log_step(self, timestep: dm_env.TimeStep, action: Any) -> None:
        if self.writer.failed or self.writer.closed:
            return
        observation = timestep.observation
        if not self._missing_warned:
            self._missing_warned = True
            self._warn_missing(observation)
        time_s, t_ns = self._times()
        respawned = timestep.first()
        reward = timestep.reward
        rewards = None
        if reward is not None:
            rewards = np.asarray(reward, dtype=np.float64).ravel().tolist()
            if len(rewards) == 1:  # a scalar reward is shared by the vehicles
                rewards = rewards * len(self._vehicles)
        actions = None if action is None else np.asarray(action, dtype=np.float64).tolist()
        diverged = bool(observation.get("physics_diverged", False))
        with_images = (
            self._log_images and self.step_in_episode % self._image_every == 0
        )
        for i, vehicle in enumerate(self._vehicles):
            prefix = f"{vehicle}/"
            get = observation.get
            controls = get(prefix + "controls")
            steer = throttle = brake = None
            reverse = False
            if controls is not None:
                steer, throttle, brake, reverse_flag = (float(c) for c in controls[:4])
                reverse = reverse_flag > 0.5
            impulse = _scalar(get(prefix + "collision_impulse"))
            code = get(prefix + "collision_with")
            collision_code = 0 if code is None else int(code)
            position = _vector(get(prefix + "position"))
            yaw = _scalar(get(prefix + "yaw"))
            stalled = get(prefix + "stalled_steps")
            off_road = get(prefix + "off_road")
            record: dict[str, Any] = {
                "episode": self.episode,
                "step": self.step_in_episode,
                "time_s": time_s,
                "vehicle": vehicle,
                "speed_kmh": _scalar(get(prefix + "speed_kmh")),
                "position": position,
                "velocity": _vector(get(prefix + "velocity")),
                "yaw": yaw,
                "steer": steer,
                "throttle": throttle,
                "brake": brake,
                "reverse": reverse,
                "lane_offset_m": _scalar(get(prefix + "lane_offset_m")),
                "heading_error_rad": _scalar(get(prefix + "heading_error_rad")),
                "off_road": bool(off_road) if off_road is not None else False,
                "collision": collision_code != 0 or (impulse is not None and impulse > 0.0),
                "collision_impulse": impulse,
                "collision_with": schemas.COLLISION_WITH_NAMES[collision_code],
                "stalled_steps": 0 if stalled is None else int(stalled),
                "reward": None if rewards is None else float(rewards[i]),
                # the env also flags a failed ego put back at its spawn mid-episode
                "respawned": respawned or bool(observation.get(f"{vehicle}/respawned", False)),
                "recovering": False,
                "action": None if actions is None else actions[i][:2],
                "physics_diverged": diverged,
            }
            obstacles = get(prefix + "obstacles")
            if obstacles is not None:  # nearest obstacle ahead / behind (crrl_mj.envs.obstacles)
                for row, side in zip(np.asarray(obstacles, dtype=np.float64).reshape(2, 3), ("front", "rear"), strict=True):
                    record[f"{side}_obstacle_m"] = _finite(row[0])
                    record[f"{side}_obstacle_closing_mps"] = _finite(row[1])
                    record[f"{side}_obstacle_class"] = schemas.OBSTACLE_CLASS_NAMES[int(row[2])]
            proximity = get(prefix + "proximity")
            if proximity is not None:  # nearest party beside each footprint half (crrl_mj.envs.proximity)
                for row, side in zip(np.asarray(proximity, dtype=np.float64).reshape(2, 3), ("front", "rear"), strict=True):
                    record[f"{side}_near_m"] = _finite(row[0])
                    record[f"{side}_near_closing_mps"] = _finite(row[1])
                    record[f"{side}_near_class"] = schemas.OBSTACLE_CLASS_NAMES[int(row[2])]
                record["contact_moving"] = bool(get(prefix + "contact_moving", False))
            annotation = self._annotations.pop(vehicle, None)
            if annotation:
                record.update(annotation)
            self.writer.log_telemetry(vehicle, record, t_ns)
            if rewards is not None:
                terms = self._reward_terms.pop(vehicle, {})
                self.writer.log_reward(
                    vehicle,
                    {"episode": self.episode, "step": self.step_in_episode,
                     "reward": record["reward"], "terms": terms},
                    t_ns,
                )
            if position is not None and yaw is not None:
                self.writer.log_pose(vehicle, position, yaw, t_ns)
            if with_images:
                image = get(prefix + "segmentation")
                if image is not None:
                    self.writer.log_image(vehicle, image, t_ns)
        if self._scene_every and self.step_in_episode % self._scene_every == 0:
            self.writer.log_scene(self._vehicles, t_ns)
        if self._traffic_every:
            self._log_world(t_ns)

    def _raw_model(self) -> tuple[Any, Any] | None:
        physics = getattr(self._env, "physics", None)
        if physics is None or not hasattr(physics, "model"):
            return None
        model, data = physics.model, physics.data
        return getattr(model, "ptr", model), getattr(data, "ptr", data)

    def _log_world(self, t_ns: int) -> None:
        """Road/props/lanes and cameras at episode start, NPCs and pedestrians every few steps."""
        if not self._scene_checked:
            self._scene_checked = True
            raw = self._raw_model()
            if raw is not None and hasattr(raw[0], "geom_bodyid"):
                task = getattr(self._env, "task", None)
                graph = getattr(getattr(task, "world", None), "lanes", None)
                lanes = [lane.points for lane in getattr(graph, "lanes", ())]
                self._scene_builder = SceneBuilder(raw[0], lanes)
        builder = self._scene_builder
        if builder is None:
            return
        model, data = self._raw_model()
        if self.step_in_episode == 0:
            self.writer.log_foxglove(schemas.SCENE_TOPIC, builder.static_update(t_ns), t_ns)
            self._log_cameras(model, t_ns)
        if self.step_in_episode % self._traffic_every == 0:
            self.writer.log_foxglove(schemas.SCENE_TOPIC, builder.moving_update(data, t_ns), t_ns)

    def _log_cameras(self, model: Any, t_ns: int) -> None:
        import mujoco  # the env has MuJoCo physics, so this is already loaded

        from crrl_mj.assets import vehicle as car

        for vehicle in self._vehicles:
            cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, f"{vehicle}/segmentation")
            if cam < 0:
                continue
            calibration = camera_calibration(vehicle, float(model.cam_fovy[cam]), car.CAMERA_WIDTH,
                                             car.CAMERA_HEIGHT, t_ns)
            self.writer.log_foxglove(schemas.camera_calibration_topic(vehicle), calibration, t_ns)
            transform = camera_transform(vehicle, model.cam_pos[cam], model.cam_quat[cam], t_ns)
            self.writer.log_foxglove(schemas.camera_transform_topic(vehicle), transform, t_ns)
