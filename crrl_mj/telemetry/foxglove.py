"""Foxglove 3D scene, camera calibration and log messages built from a MuJoCo model.

Pure builders (MuJoCo arrays in, Foxglove protobuf messages out), used by
:class:`~crrl_mj.telemetry.wrapper.TelemetryWrapper`:

- :class:`SceneBuilder` splits the model's visible geoms once into *static* ones (the road
  meshes, kerbs, sidewalks, buildings, poles, trees: every geom of the world body) and
  *moving* ones (the geoms of mocap bodies: NPC cars and pedestrians). ``static_update`` is one
  ``SceneUpdate`` with the road and props as triangle lists / cubes / cylinders / spheres plus
  the lane centre lines; ``moving_update(data)`` places every NPC car and pedestrian in the
  world frame (parked agents, far below the ground, are left out). The ego cars stay the
  frame-locked cubes of :meth:`McapRunWriter.log_scene`, which follow ``/{v}/pose``.
- :func:`camera_calibration` and :func:`camera_transform`: a pinhole ``CameraCalibration`` for
  each segmentation camera (from the camera's ``fovy`` and the image size) and the transform
  from the car's frame to the camera's optical frame (+z forward, +x right, +y down, as
  Foxglove and ROS expect), so the Image panel can project the 3D scene onto the frames.
- :func:`recovery_log`: a recovery event as a ``foxglove.Log`` line for the Log panel.

Nothing here imports the simulator package: a ``mujoco.MjModel`` / ``MjData`` (or anything
with the same arrays) is passed in.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp

from . import schemas

# mjtGeom values (stable across MuJoCo versions; avoids importing mujoco here)
GEOM_PLANE, GEOM_SPHERE, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_CYLINDER, GEOM_BOX, GEOM_MESH = 0, 2, 3, 4, 5, 6, 7
PARKED_BELOW_Z = -10.0
"""Mocap agents below this height are parked (unused) and not drawn."""
LANE_RGBA = (1.0, 0.85, 0.1, 0.9)
LANE_Z_M = 0.05
STATIC_ENTITY = "world/static"
LANES_ENTITY = "world/lanes"
TRAFFIC_ENTITY = "world/traffic"


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def _color(rgba: Sequence[float]) -> Color:
    r, g, b, a = (float(c) for c in rgba)
    return Color(r=r, g=g, b=b, a=a)


def _mat_to_quat(mat: np.ndarray) -> Quaternion:
    """3x3 rotation matrix -> unit quaternion (Shepperd's method)."""
    m = np.asarray(mat, dtype=np.float64).reshape(3, 3)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return Quaternion(w=w, x=x, y=y, z=z)


def _pose(pos: np.ndarray, mat: np.ndarray) -> Pose:
    x, y, z = (float(v) for v in pos)
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_mat_to_quat(mat))


def _primitive(entity: SceneEntity, gtype: int, size: np.ndarray, pos: np.ndarray, mat: np.ndarray,
               rgba: np.ndarray) -> Any:
    """Add one primitive geom to ``entity`` and return it (the stored copy); None for types drawn
    elsewhere (planes, meshes)."""
    pose, color = _pose(pos, mat), _color(rgba)
    if gtype == GEOM_BOX:
        container = entity.cubes
        container.append(CubePrimitive(pose=pose, size=Vector3(x=2 * size[0], y=2 * size[1], z=2 * size[2]),
                                       color=color))
    elif gtype in (GEOM_CYLINDER, GEOM_CAPSULE):
        length = 2 * size[1] + (2 * size[0] if gtype == GEOM_CAPSULE else 0.0)
        container = entity.cylinders
        container.append(CylinderPrimitive(pose=pose, size=Vector3(x=2 * size[0], y=2 * size[0], z=length),
                                           bottom_scale=1.0, top_scale=1.0, color=color))
    elif gtype in (GEOM_SPHERE, GEOM_ELLIPSOID):
        radii = size[:3] if gtype == GEOM_ELLIPSOID else np.repeat(size[0], 3)
        container = entity.spheres
        container.append(SpherePrimitive(pose=pose, size=Vector3(x=2 * radii[0], y=2 * radii[1], z=2 * radii[2]),
                                         color=color))
    else:
        return None
    return container[-1]  # protobuf copies on append: the stored element is the one to update


class SceneBuilder:
    """Static road/props and moving NPCs/pedestrians of one model as Foxglove scene updates.

    Args:
        model: a ``mujoco.MjModel``.
        lanes: optional lane centre lines, a sequence of ``(N, 2)`` arrays (the lane graph).
        skip_bodies: body ids whose geoms are drawn by someone else (the ego cars).
    """

    def __init__(self, model: Any, lanes: Sequence[np.ndarray] = (), skip_bodies: Sequence[int] = ()) -> None:
        self.model = model
        body = np.asarray(model.geom_bodyid)
        skipped = set(int(b) for b in skip_bodies)
        mocap_body = np.asarray(model.body_mocapid) >= 0
        visible = np.asarray(model.geom_rgba)[:, 3] > 0
        self.static_geoms = np.flatnonzero((body == 0) & visible)
        moving = [g for g in range(model.ngeom) if mocap_body[body[g]] and visible[g] and int(body[g]) not in skipped]
        self.moving_geoms = np.asarray(moving, dtype=np.int64)
        self.lanes = [np.asarray(points, dtype=np.float64) for points in lanes]
        self._moving: SceneUpdate | None = None
        self._moving_poses: list = []

    def _mesh_triangles(self, geom: int) -> TriangleListPrimitive | None:
        m = self.model
        mesh = int(m.geom_dataid[geom])
        if mesh < 0:
            return None
        v0, nv = int(m.mesh_vertadr[mesh]), int(m.mesh_vertnum[mesh])
        f0, nf = int(m.mesh_faceadr[mesh]), int(m.mesh_facenum[mesh])
        verts = np.asarray(m.mesh_vert[v0:v0 + nv], dtype=np.float64)
        faces = np.asarray(m.mesh_face[f0:f0 + nf], dtype=np.int64)
        # MuJoCo stores mesh vertices in the mesh frame; the geom pose places them in the body (world)
        rot = np.zeros(9)
        quat = np.asarray(m.geom_quat[geom], dtype=np.float64)
        _quat_to_mat(quat, rot)
        world = verts @ rot.reshape(3, 3).T + np.asarray(m.geom_pos[geom])
        pts = world[faces.reshape(-1)]
        return TriangleListPrimitive(
            pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
            points=[Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in pts],
            color=_color(m.geom_rgba[geom]),
        )

    def static_update(self, t_ns: int) -> SceneUpdate:
        """The road meshes, props and lane lines (world frame), one entity each, no lifetime."""
        m = self.model
        stamp = _stamp(t_ns)
        props = SceneEntity(timestamp=stamp, frame_id=schemas.WORLD_FRAME, id=STATIC_ENTITY)
        for g in self.static_geoms:
            gtype = int(m.geom_type[g])
            if gtype == GEOM_MESH:
                tri = self._mesh_triangles(int(g))
                if tri is not None:
                    props.triangles.append(tri)
                continue
            if gtype == GEOM_PLANE:
                continue  # the infinite ground: Foxglove's grid stands in for it
            rot = np.zeros(9)
            _quat_to_mat(np.asarray(m.geom_quat[g], dtype=np.float64), rot)
            _primitive(props, gtype, np.asarray(m.geom_size[g]), np.asarray(m.geom_pos[g]), rot, m.geom_rgba[g])
        lanes = SceneEntity(timestamp=stamp, frame_id=schemas.WORLD_FRAME, id=LANES_ENTITY)
        for points in self.lanes:
            lanes.lines.append(LinePrimitive(
                type=LinePrimitive.Type.LINE_STRIP, pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
                thickness=0.15, scale_invariant=False,
                points=[Point3(x=float(x), y=float(y), z=LANE_Z_M) for x, y in points[:, :2]],
                color=_color(LANE_RGBA)))
        return SceneUpdate(entities=[props, lanes])

    def moving_update(self, data: Any, t_ns: int) -> SceneUpdate:
        """Every NPC car and pedestrian at its current world pose.

        The message is built once and its poses are updated in place (building ~40 protobuf
        primitives per step cost ~4 ms; updating them costs a fraction of that). Parked agents
        keep their place far below the ground, out of sight.
        """
        m = self.model
        if self._moving is None:
            entity = SceneEntity(frame_id=schemas.WORLD_FRAME, id=TRAFFIC_ENTITY)
            self._moving_poses = []
            update = SceneUpdate(entities=[entity])
            entity = update.entities[0]  # the stored copy
            for g in self.moving_geoms:
                prim = _primitive(entity, int(m.geom_type[g]), np.asarray(m.geom_size[g]), np.zeros(3),
                                  np.eye(3), m.geom_rgba[g])
                self._moving_poses.append(None if prim is None else prim.pose)
            self._moving = update
        update = self._moving
        update.entities[0].timestamp.CopyFrom(_stamp(t_ns))
        if len(self.moving_geoms):
            pos = np.asarray(data.geom_xpos)[self.moving_geoms]
            quat = _quat_mul(np.asarray(data.xquat)[np.asarray(m.geom_bodyid)[self.moving_geoms]],
                             np.asarray(m.geom_quat)[self.moving_geoms])
            for pose, p, q in zip(self._moving_poses, pos.tolist(), quat.tolist(), strict=True):
                if pose is None:
                    continue
                pose.position.x, pose.position.y, pose.position.z = p
                pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z = q
        return update


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamilton product of (N, 4) quaternions (w, x, y, z)."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=1)


def _quat_to_mat(quat: np.ndarray, out: np.ndarray) -> None:
    w, x, y, z = (float(q) for q in quat)
    n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    out[:] = [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
              2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
              2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]


def camera_frame(vehicle: str) -> str:
    """Frame id of ``vehicle``'s segmentation camera (optical convention)."""
    return f"{vehicle}/camera"


def camera_calibration(vehicle: str, fovy_deg: float, width: int, height: int, t_ns: int) -> CameraCalibration:
    """Pinhole calibration of an ideal MuJoCo camera: square pixels, centred principal point."""
    fy = (height / 2.0) / math.tan(math.radians(fovy_deg) / 2.0)
    fx = fy
    cx, cy = width / 2.0, height / 2.0
    return CameraCalibration(
        timestamp=_stamp(t_ns), frame_id=camera_frame(vehicle), width=int(width), height=int(height),
        distortion_model="plumb_bob", D=[0.0] * 5,
        K=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    )


def camera_transform(vehicle: str, cam_pos: np.ndarray, cam_quat: np.ndarray, t_ns: int) -> FrameTransform:
    """Car frame -> optical frame of its camera.

    MuJoCo cameras look along their -z with +y up; the optical frame looks along +z with +y
    down, i.e. the MuJoCo camera frame rotated by 180 deg about its x axis.
    """
    rot = np.zeros(9)
    _quat_to_mat(np.asarray(cam_quat, dtype=np.float64), rot)
    optical = rot.reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    x, y, z = (float(v) for v in cam_pos)
    return FrameTransform(timestamp=_stamp(t_ns), parent_frame_id=vehicle, child_frame_id=camera_frame(vehicle),
                          translation=Vector3(x=x, y=y, z=z), rotation=_mat_to_quat(optical))


_LEVELS = {"start": Log.Level.WARNING, "end": Log.Level.INFO, "respawn": Log.Level.WARNING}


def recovery_log(vehicle: str, event: Mapping[str, Any], t_ns: int) -> Log | None:
    """A recovery ``start``/``end`` (or respawn) event as one Log line; per-step actions give None."""
    kind = str(event.get("event", ""))
    if kind not in _LEVELS:
        return None
    parts = [f"{vehicle} recovery {kind}", f"episode {event.get('episode')}", f"step {event.get('step')}"]
    if event.get("trigger"):
        parts.append(f"trigger {event['trigger']}")
    if kind == "end":
        parts.append(f"outcome {event.get('outcome')} after {event.get('duration_steps')} steps")
    return Log(timestamp=_stamp(t_ns), level=_LEVELS[kind], message=", ".join(parts), name=f"crrl_mj/{vehicle}/recovery")


__all__ = ["SceneBuilder", "camera_calibration", "camera_frame", "camera_transform", "recovery_log"]
