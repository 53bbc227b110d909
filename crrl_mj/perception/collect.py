"""Collect segmentation frames (and driving labels) from the simulator for the VAE (SPEC 4).

    python -m crrl_mj.perception.collect out=data/frames.npz seed=0 static_every=3

(the shipped encoder's data set: 14,688 frames of 45 world slots of 1,000 steps, 5.7 minutes
on a 2-core CPU that other jobs shared; without ``static_every=3`` the defaults give 11,878;
see ``crrl_mj/artifacts/PROVENANCE.md``).

Drives both egos of every scenario with the scripted pure-pursuit ``LaneFollower``, perturbed
by random bursts (hard steer, stop, reverse, drift, chasing the other ego; see
``crrl_mj.envs.drivers.PERTURBATION_KINDS``) so the frames also show off-lane, stalled and
near-collision states. Failed egos (by default: a collision, more than 3 m off the lane)
are respawned and the episode goes on. Episode slot ``e`` (of ``episodes``, ``steps`` control
steps each) runs scenario ``scenarios[e % len]`` in world ``seed + e``, so every slot is a
different world. An episode that gets stuck (an ego respawning on 20 consecutive steps because
its spawn point is occupied, or slower than 1 km/h for 20 s) or whose physics diverges is cut
and the rest of the slot runs as a new episode (new id, env reset) in the same world.

Every ``every``-th control step both egos' frames are kept. Obstacles are a few per cent of
the pixels of such frames (issue 13), so ``obstacle_every=K`` (default 10) also keeps both egos'
frames on every K-th step on which either ego's camera has a vehicle, pedestrian or static
prop 5-30 m ahead in its field of view (``OBSTACLE_RANGE_M``), and ``static_every=K`` (default
0: off) keeps, every K-th step, the frame of each camera that has a static prop 5-30 m ahead
(props are the rarest class: ~12 % of the default frames, 0.04 % of the pixels); with the default 20
pedestrians per world (the env's default is 10) about half of the frames show an obstacle
at close range. The ``.npz`` (written atomically,
never over an existing file unless ``overwrite=true``) holds, per kept frame:

    classes          (N, 80, 160) uint8    semantic class ids (``crrl_mj.semantics``; colours:
                                           ``PALETTE[classes]``, what the env's
                                           ``{v}/segmentation`` shows)
    nav              (N, 5) float32        the ``{v}/nav`` observation of that step
    expert_action    (N, 2) float32        clean pure-pursuit (steer, throttle) for that state
    executed_action  (N, 2) float32        what was sent to the env (perturbed or not)
    perturbed        (N,) bool             executed_action came from a perturbation burst
    perturbation     (N,) int8             index into ``perturbation_names``, -1 when none
    episode          (N,) int64            unique per episode in the file (both egos share it)
    scenario         (N,) int64            index into ``crrl_mj.envs.ALL_SCENARIOS``
    vehicle          (N,) int64            0 = V1, 1 = V2
    step             (N,) int64            control step within the episode
    world_seed       (N,) int64            ``seed`` passed to ``crrl_mj.envs.load``
    off_road         (N,) bool             the ``{v}/off_road`` flag
    collision        (N,) int8             ``{v}/collision_with`` (0 none, 1 vehicle, 2 ped., 3 static)
    ahead_vehicle_m  (N,) float32          distance (m, ground plane, from the segmentation camera)
                                           to the nearest vehicle (NPC or the other ego) inside the
                                           camera's horizontal field of view and in front of it;
                                           ``inf`` when none (see ``obstacles_in_view``)
    ahead_pedestrian_m (N,) float32        the same for pedestrians
    ahead_static_m   (N,) float32          the same for static props (geoms of class ``static``)
    obstacle_frame   (N,) bool             kept only by the ``obstacle_every`` rule (below)
    yield_action     (N, 2) float32        ``expert_action`` with the throttle capped for the
                                           nearest NPC car or pedestrian in the lane corridor
                                           ahead, by the follower's own car-following rule
                                           (``yield_action``); the scripted follower yields to
                                           the other ego only
    safe_action      (N, 2) float32        only with ``expert=safe``: the privileged
                                           ``SafeExpert``'s action for that state (what
                                           drove the car between perturbation bursts; its
                                           throttle may be negative: braking)

plus ``scenario_names``, ``perturbation_names`` (string arrays) and ``config`` (a JSON
string with the command line, every key and the git revision). ``train_vae`` reads the file
directly (``classes`` + ``episode`` for a by-episode held-out split).
"""

from __future__ import annotations

import json
import os
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from crrl_mj.cli import CliError, parse_key_values, run_cli
from crrl_mj.fsutil import atomic_write
from crrl_mj.perception.train_vae import _git_revision

_ALL_SCENARIOS = ("straight", "roundabout", "tjunction")  # == crrl_mj.envs.ALL_SCENARIOS
_ALL_KINDS = ("steer", "stop", "reverse", "drift", "chase")  # == drivers.PERTURBATION_KINDS
_RESPAWN_ON = ("collision", "lane", "stall", "overspeed")  # == task.TERMINATIONS
_EXPERTS = ("lane", "safe")

#: An ego respawned on this many consecutive steps is stuck in a respawn loop (its spawn
#: point is occupied, e.g. by an NPC that stopped there), and one slower than 1 km/h for this
#: many steps is wedged (20 s; perturbation stops last at most 29 steps): the episode is cut.
STUCK_RESPAWN_STEPS = 20
STUCK_STALL_STEPS = 400

#: Array names of a collected file, in the order they are written.
FIELDS = (
    "classes",
    "nav",
    "expert_action",
    "executed_action",
    "perturbed",
    "perturbation",
    "episode",
    "scenario",
    "vehicle",
    "step",
    "world_seed",
    "off_road",
    "collision",
    "ahead_vehicle_m",
    "ahead_pedestrian_m",
    "ahead_static_m",
    "obstacle_frame",
    "yield_action",
)

#: ``obstacle_every`` keeps frames with an obstacle this far (m) ahead in the camera's view.
OBSTACLE_RANGE_M = (5.0, 30.0)


def yield_action(
    expert: np.ndarray,
    xy: np.ndarray,
    yaw: float,
    obstacles_xy: np.ndarray,
    *,
    follow_distance_m: float = 12.0,
    half_width_m: float = 2.5,
) -> np.ndarray:
    """``expert`` (steer, throttle) with the throttle capped for obstacles in the corridor ahead.

    The ``LaneFollower``'s car-following rule (target speed ``(ahead - 6 m) * 3`` km/h for an
    object ``ahead`` m in front, less than ``follow_distance_m`` ahead and ``half_width_m``
    to the side of the ego's heading), applied to every obstacle in ``obstacles_xy`` (NPC cars
    and pedestrians), not only to the other ego. The steering is the expert's.
    """
    from crrl_mj.envs.drivers import KMH_PER_THROTTLE

    out = np.asarray(expert, np.float64).copy()
    if len(obstacles_xy):
        rel = np.asarray(obstacles_xy)[:, :2] - np.asarray(xy)[:2]
        ahead = rel @ np.array([np.cos(yaw), np.sin(yaw)])
        lateral = np.abs(rel @ np.array([-np.sin(yaw), np.cos(yaw)]))
        near = (ahead > 0.0) & (ahead < follow_distance_m) & (lateral < half_width_m)
        if near.any():
            speed = max(0.0, (float(ahead[near].min()) - 6.0) * 3.0)
            out[1] = min(out[1], float(np.clip(speed / KMH_PER_THROTTLE, 0.0, 1.0)))
    return out


def obstacles_in_view(
    physics, task, camera_ids: tuple[int, ...], static_xy: np.ndarray
) -> np.ndarray:
    """(num cameras, 3) float: nearest vehicle, pedestrian and static prop in each view (m).

    Ground-plane distance from the camera to the object's centre, for objects in front of
    the camera and inside its horizontal field of view (MuJoCo cameras look along their -z
    axis; ``tan(hfov / 2) = tan(fovy / 2) * width / height``); ``inf`` when there is none.
    Vehicles are the active NPC cars and the other egos; occlusion is not modelled.
    """
    from crrl_mj.assets import vehicle as car

    traffic = task.traffic
    egos = physics.ego_positions()[:, :2]
    npcs = traffic.xy[traffic.active]
    out = np.full((len(camera_ids), 3), np.inf)
    data, model = physics.data, physics.model
    for k, cam in enumerate(camera_ids):
        vehicles = np.concatenate([npcs, np.delete(egos, k, axis=0)])
        pos = np.asarray(data.cam_xpos[cam])
        rot = np.asarray(data.cam_xmat[cam]).reshape(3, 3)  # columns: camera axes in world
        tan_half = np.tan(np.deg2rad(float(model.cam_fovy[cam])) / 2) * (
            car.CAMERA_WIDTH / car.CAMERA_HEIGHT
        )
        for j, xy in enumerate((vehicles, traffic.ped_xy, static_xy)):
            if not len(xy):
                continue
            rel = np.column_stack([xy - pos[:2], np.zeros(len(xy))])
            local = rel @ rot  # (x right, y up, z backwards) per object
            forward, lateral = -local[:, 2], local[:, 0]
            seen = (forward > 0.0) & (np.abs(lateral) <= forward * tan_half)
            if seen.any():
                out[k, j] = float(np.hypot(rel[seen, 0], rel[seen, 1]).min())
    return out


@dataclass
class CollectConfig:
    out: str = field(
        default="", metadata={"help": "output .npz path (required); parent folders are created"}
    )
    episodes: int = field(
        default=45,
        metadata={"help": "episode slots (one world each), cycling through the scenarios (>= 1)"},
    )
    steps: int = field(default=1000, metadata={"help": "control steps per episode at 20 Hz (>= 1)"})
    every: int = field(
        default=15, metadata={"help": "keep both egos' frames every K-th step (>= 1)"}
    )
    obstacle_every: int = field(
        default=10,
        metadata={
            "help": "also keep both egos' frames every K-th step on which a vehicle, pedestrian "
            "or prop is 5-30 m ahead in either camera's view (>= 0; 0: off)"
        },
    )
    static_every: int = field(
        default=0,
        metadata={
            "help": "also keep, every K-th step, the frame of each camera that has a static prop "
            "5-30 m ahead in its view (only that camera's; >= 0; 0: off)"
        },
    )
    seed: int = field(
        default=0,
        metadata={"help": "base seed: episode e uses world seed+e; drivers are seeded from it"},
    )
    perturb: float = field(
        default=0.02,
        metadata={
            "help": "per-step, per-ego probability of starting a perturbation burst, in [0, 1]"
        },
    )
    kinds: tuple[str, ...] = field(
        default=_ALL_KINDS,
        metadata={"help": "perturbation kinds to draw, comma-separated: " + ",".join(_ALL_KINDS)},
    )
    scenarios: tuple[str, ...] = field(
        default=_ALL_SCENARIOS,
        metadata={"help": "comma-separated subset of " + ",".join(_ALL_SCENARIOS)},
    )
    npcs: int = field(default=30, metadata={"help": "NPC cars per world (>= 0)"})
    pedestrians: int = field(default=20, metadata={"help": "pedestrians per world (>= 0)"})
    speed: float = field(
        default=20.0, metadata={"help": "scripted driver target speed, km/h (> 0)"}
    )
    # not "stall" by default: the env's stall test (< 1 km/h after the first 10 s) is true
    # again right after a respawn at standstill, so it would respawn the ego at every step
    respawn_on: tuple[str, ...] = field(
        default=("collision", "lane"),
        metadata={
            "help": "failures that respawn an ego (the episode goes on), comma-separated subset of "
            + ",".join(_RESPAWN_ON)
            + "; empty: never"
        },
    )
    expert: str = field(
        default="lane",
        metadata={
            "help": "who drives between perturbation bursts: lane (the scripted lane follower; "
            "the frames of every encoder so far) | safe (crrl_mj.perception.expert.SafeExpert, "
            "from simulator truth; also writes its labels as safe_action)"
        },
    )
    overwrite: bool = field(default=False, metadata={"help": "replace an existing output file"})
    progress: bool = field(default=True, metadata={"help": "show a tqdm progress bar"})

    def __post_init__(self) -> None:
        if not self.out:
            raise CliError("missing required key out=PATH.npz (see --help)")
        if not self.out.endswith(".npz"):
            raise CliError(f"out={self.out!r} must end in .npz")
        for name in ("episodes", "steps", "every"):
            if getattr(self, name) < 1:
                raise CliError(f"{name}={getattr(self, name)} must be >= 1")
        for name in ("npcs", "pedestrians", "obstacle_every", "static_every"):
            if getattr(self, name) < 0:
                raise CliError(f"{name}={getattr(self, name)} must be >= 0")
        if not 0.0 <= self.perturb <= 1.0:
            raise CliError(f"perturb={self.perturb} must be in [0, 1]")
        if not self.speed > 0.0:
            raise CliError(f"speed={self.speed} must be > 0")
        self.scenarios = tuple(self.scenarios)
        self.kinds = tuple(self.kinds)
        self.respawn_on = tuple(self.respawn_on)
        for name, allowed, may_be_empty in (
            ("scenarios", _ALL_SCENARIOS, False),
            ("kinds", _ALL_KINDS, False),
            ("respawn_on", _RESPAWN_ON, True),
        ):
            values = getattr(self, name)
            bad = [v for v in values if v not in allowed]
            if bad or (not values and not may_be_empty):
                raise CliError(
                    f"{name}={','.join(values)!r}: each must be one of "
                    f"{', '.join(allowed)}" + ("" if may_be_empty else " (at least one)")
                )
        if self.expert not in _EXPERTS:
            raise CliError(f"expert={self.expert!r}; valid: {', '.join(_EXPERTS)}")
        if self.steps < self.every:
            raise CliError(f"steps={self.steps} < every={self.every}: no frame would be kept")
        if Path(self.out).exists() and not self.overwrite:
            raise CliError(f"{self.out} already exists; pass overwrite=true or choose another out=")


def collect(cfg: CollectConfig, *, command: str | None = None) -> dict[str, np.ndarray]:
    """Drive the episodes ``cfg`` describes and return the arrays (see the module docstring)."""
    from tqdm import tqdm

    import crrl_mj.envs as envs
    from crrl_mj.envs.drivers import PERTURBATION_KINDS, joint_action, pair_drivers
    from crrl_mj.envs.sensors import SegmentationCamera, geom_classes
    from crrl_mj.semantics import SemanticClass

    assert envs.ALL_SCENARIOS == _ALL_SCENARIOS and PERTURBATION_KINDS == _ALL_KINDS
    rows: dict[str, list] = {name: [] for name in FIELDS + ("safe_action",)}
    kind_index = {k: i for i, k in enumerate(PERTURBATION_KINDS)}
    total = cfg.episodes * cfg.steps
    cuts: list[dict] = []  # episodes cut short (see STUCK_*), for the file's config record
    bar = tqdm(total=total, desc="collect", unit="step", mininterval=1.0, disable=not cfg.progress)
    next_episode = 0
    try:
        for slot in range(cfg.episodes):
            name = cfg.scenarios[slot % len(cfg.scenarios)]
            world_seed = cfg.seed + slot
            # camera=False: the env would render both cameras every step; we render only the
            # kept steps with the same SegmentationCamera (same pixels, ~3x faster collection)
            env = envs.load(
                name,
                seed=world_seed,
                camera=False,
                max_steps=cfg.steps,
                num_npcs=cfg.npcs,
                num_pedestrians=cfg.pedestrians,
                terminate_on=cfg.respawn_on,
                respawn=True,
            )
            physics = env.physics
            camera_ids = tuple(c.camera_id for c in physics.fleet.cars)
            camera = SegmentationCamera(physics.model.ptr, camera_ids)
            try:
                drivers = pair_drivers(
                    env,
                    target_speed_kmh=cfg.speed,
                    perturb_prob=cfg.perturb,
                    seed=cfg.seed * 1_000_003 + slot,
                    perturb_kinds=cfg.kinds,
                )
                ts, episode, step, respawn_run = env.reset(), next_episode, 0, np.zeros(2, int)
                next_episode += 1
                safe = None
                if cfg.expert == "safe":
                    from crrl_mj.perception.expert import SafeExpert

                    safe = SafeExpert.for_env(env)
                static_xy = np.asarray(physics.data.geom_xpos)[
                    geom_classes(physics.model.ptr) == SemanticClass.STATIC, :2
                ].copy()
                lo, hi = OBSTACLE_RANGE_M
                for t in range(cfg.steps):
                    obs = ts.observation
                    action = joint_action(drivers, obs)  # also advances the perturbation bursts
                    if safe is not None:
                        safe_action = safe.act(obs)
                        for k, d in enumerate(drivers):
                            if not d.last_perturbed:
                                action[k] = safe_action[k]
                    regular = step % cfg.every == 0
                    ahead = None
                    obstacle_step = bool(cfg.obstacle_every) and step % cfg.obstacle_every == 0
                    static_step = bool(cfg.static_every) and step % cfg.static_every == 0
                    if regular or obstacle_step or static_step:
                        ahead = obstacles_in_view(physics, env.task, camera_ids, static_xy)
                    keep: list[int] = []
                    if ahead is not None:
                        close = (ahead >= lo) & (ahead <= hi)  # (camera, kind)
                        if regular or (obstacle_step and close.any()):
                            keep = [0, 1]
                        elif static_step:  # only the cameras that see a prop
                            keep = [k for k in range(2) if close[k, 2]]
                    if keep:
                        images = camera.render_classes(physics.data.ptr)
                        for k in keep:
                            v = ("v1", "v2")[k]
                            d = drivers[k]
                            rows["classes"].append(images[k].astype(np.uint8))
                            rows["nav"].append(obs[f"{v}/nav"])
                            rows["expert_action"].append(d.last_expert_action)
                            rows["executed_action"].append(action[k])
                            rows["perturbed"].append(d.last_perturbed)
                            rows["perturbation"].append(kind_index.get(d.last_perturbation, -1))
                            rows["episode"].append(episode)
                            rows["scenario"].append(_ALL_SCENARIOS.index(name))
                            rows["vehicle"].append(k)
                            rows["step"].append(step)
                            rows["world_seed"].append(world_seed)
                            rows["off_road"].append(bool(obs[f"{v}/off_road"]))
                            rows["collision"].append(int(obs[f"{v}/collision_with"]))
                            rows["ahead_vehicle_m"].append(ahead[k, 0])
                            rows["ahead_pedestrian_m"].append(ahead[k, 1])
                            rows["ahead_static_m"].append(ahead[k, 2])
                            rows["obstacle_frame"].append(not regular)
                            if safe is not None:
                                rows["safe_action"].append(safe_action[k])
                            traffic = env.task.traffic
                            rows["yield_action"].append(
                                yield_action(
                                    d.last_expert_action,
                                    obs[f"{v}/position"],
                                    float(obs[f"{v}/yaw"]),
                                    np.concatenate([traffic.xy[traffic.active], traffic.ped_xy]),
                                    follow_distance_m=d.follow_distance_m,
                                )
                            )
                    ts = env.step(action)
                    step += 1
                    bar.update(1)
                    obs = ts.observation
                    respawned = np.array([bool(obs["v1/respawned"]), bool(obs["v2/respawned"])])
                    respawn_run = np.where(respawned, respawn_run + 1, 0)
                    stalled = max(int(obs["v1/stalled_steps"]), int(obs["v2/stalled_steps"]))
                    reason = (
                        "diverged"
                        if bool(obs["physics_diverged"])
                        else "respawn loop"
                        if respawn_run.max() >= STUCK_RESPAWN_STEPS
                        else "stalled"
                        if stalled >= STUCK_STALL_STEPS
                        else ""
                    )
                    if reason and t + 1 < cfg.steps:
                        cuts.append(
                            {"slot": slot, "episode": int(episode), "step": step, "reason": reason}
                        )
                        ts, episode, step, respawn_run = (
                            env.reset(),
                            next_episode,
                            0,
                            np.zeros(2, int),
                        )
                        next_episode += 1
                        for d in drivers:
                            d.reset()
                        if safe is not None:
                            safe.reset()
                bar.set_postfix(refresh=False, frames=len(rows["episode"]), scenario=name)
            finally:
                camera.close()
                env.close()
    finally:
        bar.close()
    dtypes = {
        "classes": np.uint8,
        "nav": np.float32,
        "expert_action": np.float32,
        "executed_action": np.float32,
        "perturbed": bool,
        "perturbation": np.int8,
        "episode": np.int64,
        "scenario": np.int64,
        "vehicle": np.int64,
        "step": np.int64,
        "world_seed": np.int64,
        "off_road": bool,
        "collision": np.int8,
        "ahead_vehicle_m": np.float32,
        "ahead_pedestrian_m": np.float32,
        "ahead_static_m": np.float32,
        "obstacle_frame": bool,
        "yield_action": np.float32,
    }
    data = {name: np.asarray(rows[name], dtype=dtypes[name]) for name in FIELDS}
    if cfg.expert == "safe":
        data["safe_action"] = np.asarray(rows["safe_action"], np.float32).reshape(-1, 2)
    if len(data["classes"]) == 0:  # keeps the shapes right for an (impossible) empty run
        data["classes"] = np.zeros((0, 80, 160), np.uint8)
        data["yield_action"] = np.zeros((0, 2), np.float32)
    data["scenario_names"] = np.array(_ALL_SCENARIOS)
    data["perturbation_names"] = np.array(PERTURBATION_KINDS)
    data["config"] = np.array(
        json.dumps(
            {**asdict(cfg), "command": command, "git_rev": _git_revision(), "cut_episodes": cuts}
        )
    )
    return data


def write_npz_atomic(path: str | os.PathLike[str], arrays: dict[str, np.ndarray]) -> Path:
    """``np.savez_compressed`` to a temporary file next to ``path``, then ``os.replace``.

    A crash or Ctrl-C mid-write leaves no partial file under ``path`` (and any previous file
    intact); the temporary file is removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, shared=True) as f:  # a data set is for sharing
        np.savez_compressed(f, **arrays)
    return path


def summarise(data: dict[str, np.ndarray]) -> dict:
    """Counts that show what the data covers (printed by the CLI)."""
    n = len(data["episode"])
    names = [str(s) for s in data["scenario_names"]]
    nav = data["nav"]
    return {
        "frames": n,
        "episodes": int(len(np.unique(data["episode"]))),
        "frames_per_scenario": {s: int((data["scenario"] == i).sum()) for i, s in enumerate(names)},
        "perturbed_fraction": round(float(data["perturbed"].mean()) if n else 0.0, 3),
        "off_road_fraction": round(float(data["off_road"].mean()) if n else 0.0, 3),
        "collision_frames": int((data["collision"] > 0).sum()),
        "stalled_fraction (< 1 km/h)": round(float((nav[:, 1] < 1.0).mean()) if n else 0.0, 3),
        "lane_distance_over_1m_fraction": round(
            float((nav[:, 3] * 3.0 > 1.0).mean()) if n else 0.0, 3
        ),
    }


def main(argv: list[str]) -> int:
    cfg = parse_key_values(
        argv, CollectConfig, prog="python -m crrl_mj.perception.collect", doc=__doc__
    )
    command = shlex.join(["python", "-m", "crrl_mj.perception.collect", *argv])
    started = time.perf_counter()
    data = collect(cfg, command=command)
    if Path(cfg.out).exists() and not cfg.overwrite:  # appeared while we were collecting
        raise CliError(f"{cfg.out} already exists; pass overwrite=true or choose another out=")
    path = write_npz_atomic(cfg.out, data)
    summary = {
        **summarise(data),
        "seconds": round(time.perf_counter() - started, 1),
        "out": str(path),
        "bytes": path.stat().st_size,
    }
    print(json.dumps(summary, indent=2), file=sys.stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
