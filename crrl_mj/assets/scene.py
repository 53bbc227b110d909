"""Scene composer: a road world + ego cars + kinematic NPC cars + pedestrians -> MjModel.

Composition uses MuJoCo's native model-editing API (``mujoco.MjSpec``): the car MJCF is
loaded once and attached under a prefix per ego vehicle (``"v1/"``, ``"v2/"``); road meshes,
static props, NPC cars and pedestrians are added programmatically. No XML strings are glued
together anywhere.

Physics choices (measured, see benchmarks/bench_physics.py): timestep 10 ms with the
implicitfast integrator and 5 substeps per 20 Hz control step; NPC cars and pedestrians are
mocap bodies (kinematic: they push the egos but cost nothing to integrate, and MuJoCo never
collides them with the static world); the ground is a plane and every collidable static piece
is a primitive, since MuJoCo collides meshes as convex hulls.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from crrl_mj.assets import vehicle as car
from crrl_mj.assets.merge import MERGED_BODY, MERGED_GROUP, MERGED_PART, merged_meshes
from crrl_mj.assets.roads.common import RoadWorld
from crrl_mj.semantics import PALETTE, SemanticClass, tag

TIMESTEP_S = 0.01
EGO_PREFIXES = ("v1/", "v2/")
NPC_HALF_SIZE = (2.25, 0.95, 0.75)
PEDESTRIAN_RADIUS_M = 0.25
PEDESTRIAN_HALF_LENGTH_M = 0.6
PARKED_Z = -50.0  # unused NPCs / pedestrians wait far below the ground

_GEOM_TYPES = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
}


def _rgba(cls: SemanticClass, alpha: float = 1.0) -> list[float]:
    return [*(PALETTE[cls] / 255.0), alpha]


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


@dataclass(frozen=True)
class SceneLayout:
    """Names and counts of what the composer put into the model."""

    ego_prefixes: tuple[str, ...]
    npc_bodies: tuple[str, ...]
    pedestrian_bodies: tuple[str, ...]


def compose(world: RoadWorld, *, num_npcs: int = 30, num_pedestrians: int = 10,
            ego_prefixes: tuple[str, ...] = EGO_PREFIXES,
            render_size: tuple[int, int] = (640, 480),
            merge_static: bool = True, vehicle: str = "default") -> tuple[mujoco.MjModel, SceneLayout]:
    """Compile the scene for ``world``. Egos start at the world's nominal spawn poses.

    ``vehicle`` names the egos' dynamics preset (``crrl_mj.envs.tyres.PRESETS``): its mass,
    inertia and axle positions are written into each attached car, its name into a text
    element ``<prefix>vehicle_preset`` that the tyre model reads.

    ``merge_static`` (default) also adds, per semantic class, one render-only mesh of all static
    primitives of that class (``crrl_mj.assets.merge``: geom group 4 on a fixed body, no
    collisions, invisible to physics, obstacle rays and RGB views) for the fast segmentation
    cameras; ``False`` compiles the scene without them.
    """
    spec = mujoco.MjSpec()
    spec.modelname = f"crrl_{world.name}"
    spec.option.timestep = TIMESTEP_S
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.quality.shadowsize = 0  # shadows cost ~10x per frame on software EGL
    spec.visual.quality.offsamples = 0
    # coarser tessellation of spheres/cylinders/capsules (trees, poles, wheels, pedestrians):
    # halves a segmentation frame on llvmpipe (9.8 -> 4.9 ms) with 99.7 % of pixels unchanged
    spec.visual.quality.numslices = 12
    spec.visual.quality.numstacks = 6
    spec.visual.global_.offwidth, spec.visual.global_.offheight = render_size
    spec.visual.map.zfar = 400.0
    spec.stat.extent = 50.0
    wb = spec.worldbody
    wb.add_light(name="sun", pos=[0, 0, 200], dir=[0.3, 0.2, -1.0],
                 type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
    e = world.half_extent_m
    # size[2] is the render grid spacing: a fine grid over 400 m costs ~15 ms a frame on llvmpipe
    wb.add_geom(name=tag(SemanticClass.TERRAIN, "ground"), type=mujoco.mjtGeom.mjGEOM_PLANE,
                size=[e, e, 25.0], rgba=_rgba(SemanticClass.TERRAIN), friction=[1.0, 0.01, 0.001])

    for m in world.meshes:
        spec.add_mesh(name=m.name, uservert=m.mesh.vertices.ravel().tolist(),
                      userface=m.mesh.faces.ravel().tolist(),
                      inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
        wb.add_geom(name=m.name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=m.name,
                    contype=0, conaffinity=0, group=2, rgba=_rgba(m.cls))

    for g in world.geoms:
        name = g.name if g.name.startswith(g.cls.name.lower() + "-") else tag(g.cls, g.name)
        size = list(g.size) + [0.0] * (3 - len(g.size))
        wb.add_geom(name=name, type=_GEOM_TYPES[g.type], size=size, pos=list(g.pos),
                    quat=yaw_quat(g.yaw).tolist(), rgba=_rgba(g.cls),
                    contype=1 if g.collide else 0, conaffinity=1 if g.collide else 0,
                    group=0 if g.collide else 2)

    if merge_static:
        body = wb.add_body(name=MERGED_BODY)  # no joint: welded to the world
        q = spec.visual.quality
        for cls, (verts, faces) in merged_meshes(world.geoms, q.numslices, q.numstacks).items():
            name = tag(cls, MERGED_PART)
            spec.add_mesh(name=name, uservert=verts.ravel().tolist(), userface=faces.ravel().tolist(),
                          inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
            body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, contype=0,
                          conaffinity=0, group=MERGED_GROUP, rgba=_rgba(cls), mass=0.0)

    from crrl_mj.envs.tyres import car_spec  # deferred: the tyre model imports the assets

    spawns = list(world.ego_spawns.values())
    for k, prefix in enumerate(ego_prefixes):
        pose = spawns[k % len(spawns)]
        frame = wb.add_frame(pos=[pose.x, pose.y, car.REST_HEIGHT_M],
                             quat=yaw_quat(pose.yaw).tolist())
        # attaching consumes the child spec's body, so each ego gets a fresh parse
        child = car_spec(vehicle)
        frame.attach_body(child.body(car.CHASSIS), prefix, "")  # carries <prefix>vehicle_preset

    npc_names = []
    hx, hy, hz = NPC_HALF_SIZE
    for i in range(num_npcs):
        body = wb.add_body(name=f"npc{i}", mocap=True, pos=[0, 0, PARKED_Z - i * 5])
        body.add_geom(name=tag(SemanticClass.VEHICLE, f"npc{i}"), type=mujoco.mjtGeom.mjGEOM_BOX,
                      size=[hx, hy, hz], pos=[0, 0, hz + 0.15], rgba=[0.6, 0.6, 0.65, 1.0])
        npc_names.append(body.name)
    ped_names = []
    for i in range(num_pedestrians):
        body = wb.add_body(name=f"ped{i}", mocap=True, pos=[0, 0, PARKED_Z - 2 - i * 5])
        body.add_geom(name=tag(SemanticClass.PEDESTRIAN, f"ped{i}"),
                      type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                      size=[PEDESTRIAN_RADIUS_M, PEDESTRIAN_HALF_LENGTH_M, 0],
                      pos=[0, 0, PEDESTRIAN_RADIUS_M + PEDESTRIAN_HALF_LENGTH_M],
                      rgba=[0.85, 0.2, 0.3, 1.0])
        ped_names.append(body.name)

    model = spec.compile()
    return model, SceneLayout(tuple(ego_prefixes), tuple(npc_names), tuple(ped_names))
