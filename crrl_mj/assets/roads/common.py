"""Shared pieces of the procedural road builders: the world description and mesh helpers.

A builder returns a :class:`RoadWorld`: visual meshes (road surface, lane markings; trimesh,
visual only because MuJoCo would collide a mesh as its convex hull), static primitive geoms
(kerbs, sidewalks, islands, poles, trees, buildings, props; these collide), the lane graph,
ego spawn poses, NPC source lanes and pedestrian paths. Every geom carries a semantic class.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from crrl_mj.assets.roads.lanes import LaneGraph
from crrl_mj.semantics import SemanticClass as C

LANE_WIDTH_M = 3.5
ROAD_HALF_WIDTH_M = LANE_WIDTH_M  # two lanes
KERB_WIDTH_M = 0.2
KERB_HEIGHT_M = 0.15
SIDEWALK_WIDTH_M = 3.0
SIDEWALK_HEIGHT_M = 0.14
ROAD_Z = 0.01  # road surface mesh floats 1 cm above the collision plane (visual only)
LINE_Z = 0.02


@dataclass
class StaticGeom:
    """A static primitive in the world body. ``size`` follows MuJoCo's half-size convention."""

    name: str
    cls: C
    type: str  # "box" | "cylinder" | "sphere" | "capsule"
    size: tuple[float, ...]
    pos: tuple[float, float, float]
    yaw: float = 0.0
    collide: bool = True


@dataclass
class VisualMesh:
    name: str
    cls: C
    mesh: trimesh.Trimesh


@dataclass(frozen=True)
class Pose2D:
    x: float
    y: float
    yaw: float


@dataclass
class RoadWorld:
    """Everything a scene composer needs to put cars and pedestrians on a road."""

    name: str
    seed: int
    meshes: list[VisualMesh]
    geoms: list[StaticGeom]
    lanes: LaneGraph
    ego_spawns: dict[str, Pose2D]  # "v1", "v2"
    npc_source_lanes: list[int]  # lanes where NPCs may (re)spawn
    pedestrian_paths: list[np.ndarray]  # polylines (N, 2) walked back and forth
    half_extent_m: float
    keep_clear: list[tuple[float, float, float]] = field(default_factory=list)  # (x, y, r)


# ---- mesh helpers -------------------------------------------------------------------------
def strip(polyline: np.ndarray, half_width: float, z: float, closed: bool = False) -> trimesh.Trimesh:
    """A flat ribbon of ``2 * half_width`` along a polyline (N, 2), facing +z."""
    p = np.asarray(polyline, dtype=float)
    if closed:
        p = np.vstack([p, p[:1]])
    d = np.gradient(p, axis=0)
    if closed:
        d[0] = d[-1] = p[1] - p[-2]
    t = d / np.linalg.norm(d, axis=1, keepdims=True)
    n = np.column_stack([-t[:, 1], t[:, 0]])
    left, right = p + half_width * n, p - half_width * n
    m = len(p)
    verts = np.zeros((2 * m, 3))
    verts[0::2, :2], verts[1::2, :2] = left, right
    verts[:, 2] = z
    faces = []
    for i in range(m - 1):
        a, b, c, e = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
        faces += [[a, b, c], [c, b, e]]  # counter-clockwise seen from above
    return trimesh.Trimesh(verts, np.array(faces), process=False)


def rectangle(x0: float, x1: float, y0: float, y1: float, z: float) -> trimesh.Trimesh:
    verts = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=float)
    return trimesh.Trimesh(verts, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def annulus(r0: float, r1: float, z: float, segments: int = 96) -> trimesh.Trimesh:
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.column_stack([np.cos(a), np.sin(a)]) * (r0 + r1) / 2
    return strip(ring, (r1 - r0) / 2, z, closed=True)


def dashes(polyline: np.ndarray, width: float, z: float, dash: float = 3.0, gap: float = 6.0,
           closed: bool = False) -> trimesh.Trimesh:
    """Dashed lane marking along a polyline."""
    p = np.asarray(polyline, dtype=float)
    if closed:
        p = np.vstack([p, p[:1]])
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    pieces = []
    start = gap / 2
    while start + dash <= s[-1]:
        t = np.linspace(start, start + dash, 3)
        pts = np.column_stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])])
        pieces.append(strip(pts, width / 2, z))
        start += dash + gap
    return trimesh.util.concatenate(pieces)


def bezier(p0, h0: float, p1, h1: float, n: int = 24) -> np.ndarray:
    """Cubic Bezier from pose (p0, h0) to (p1, h1), handles a third of the chord long."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    k = np.linalg.norm(p1 - p0) / 3.0
    c0 = p0 + k * np.array([np.cos(h0), np.sin(h0)])
    c1 = p1 - k * np.array([np.cos(h1), np.sin(h1)])
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


def arc(radius: float, a0: float, a1: float, n: int | None = None) -> np.ndarray:
    """Points on a circle around the origin from angle a0 to a1 (radians, either direction)."""
    n = n or max(int(abs(a1 - a0) * radius / 0.5), 2)
    a = np.linspace(a0, a1, n)
    return np.column_stack([np.cos(a), np.sin(a)]) * radius


# ---- static geometry helpers --------------------------------------------------------------
def segment_box(name: str, cls: C, p0, p1, half_width: float, half_height: float,
                z_centre: float | None = None) -> StaticGeom:
    """A box lying along the 2-D segment p0 -> p1 (e.g. a kerb piece)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    mid = (p0 + p1) / 2
    d = p1 - p0
    return StaticGeom(name, cls, "box", (float(np.linalg.norm(d)) / 2, half_width, half_height),
                      (float(mid[0]), float(mid[1]), half_height if z_centre is None else z_centre),
                      float(np.arctan2(d[1], d[0])))


def kerb_and_sidewalk(prefix: str, p0, p1, outward: np.ndarray, road_half_width: float) -> list[StaticGeom]:
    """Kerb strip at the road edge plus a raised sidewalk behind it, along p0 -> p1."""
    out = np.asarray(outward, float) / np.linalg.norm(outward)
    k = road_half_width + KERB_WIDTH_M / 2
    w = road_half_width + KERB_WIDTH_M + SIDEWALK_WIDTH_M / 2
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    return [
        segment_box(f"{prefix}_kerb", C.KERB, p0 + k * out, p1 + k * out, KERB_WIDTH_M / 2,
                    KERB_HEIGHT_M / 2),
        segment_box(f"{prefix}_sidewalk", C.SIDEWALK, p0 + w * out, p1 + w * out,
                    SIDEWALK_WIDTH_M / 2, SIDEWALK_HEIGHT_M / 2),
    ]


def roadside_props(rng: np.random.Generator, prefix: str, p0, p1, outward: np.ndarray,
                   road_half_width: float, keep_clear: list[tuple[float, float, float]],
                   pole_every: float = 30.0, tree_every: float = 25.0,
                   building_every: float = 28.0, prop_prob: float = 0.15) -> list[StaticGeom]:
    """Poles and bins on the sidewalk, trees on the verge, buildings behind, along p0 -> p1.

    The seed decides positions, sizes and which slots are filled; nothing is placed inside a
    ``keep_clear`` disc (junction mouths, spawn points).
    """
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    t = d / length
    out = np.asarray(outward, float) / np.linalg.norm(outward)
    yaw = float(np.arctan2(t[1], t[0]))
    edge = road_half_width + KERB_WIDTH_M + SIDEWALK_WIDTH_M
    geoms: list[StaticGeom] = []

    def clear(xy: np.ndarray, margin: float) -> bool:
        return all(np.hypot(xy[0] - x, xy[1] - y) > r + margin for x, y, r in keep_clear)

    for i, s in enumerate(np.arange(rng.uniform(2, pole_every), length, pole_every)):
        xy = p0 + s * t + (road_half_width + KERB_WIDTH_M + 0.6) * out
        if clear(xy, 1.0):
            geoms.append(StaticGeom(f"{prefix}_pole{i}", C.POLE, "cylinder", (0.12, 3.0),
                                    (xy[0], xy[1], 3.0)))
        if rng.random() < prop_prob:
            xy2 = p0 + (s + pole_every / 2) * t + (road_half_width + KERB_WIDTH_M + 1.0) * out
            if clear(xy2, 1.0) and s + pole_every / 2 < length:
                geoms.append(StaticGeom(f"{prefix}_bin{i}", C.STATIC, "box", (0.4, 0.4, 0.5),
                                        (xy2[0], xy2[1], 0.5), yaw))
    for i, s in enumerate(np.arange(rng.uniform(0, tree_every), length, tree_every)):
        xy = p0 + s * t + (edge + rng.uniform(1.5, 4.0)) * out
        if clear(xy, 2.0):
            h = rng.uniform(2.0, 3.5)
            geoms.append(StaticGeom(f"{prefix}_trunk{i}", C.VEGETATION, "cylinder", (0.2, h / 2),
                                    (xy[0], xy[1], h / 2)))
            r = rng.uniform(1.4, 2.4)
            geoms.append(StaticGeom(f"{prefix}_crown{i}", C.VEGETATION, "sphere", (r,),
                                    (xy[0], xy[1], h + r * 0.8), collide=False))
    for i, s in enumerate(np.arange(rng.uniform(0, building_every), length, building_every)):
        depth, width, height = rng.uniform(6, 12), rng.uniform(8, 18), rng.uniform(6, 25)
        if s + width / 2 > length:
            break
        xy = p0 + s * t + (edge + 7.0 + depth / 2) * out
        if clear(xy, max(depth, width) / 2 + 2.0) and rng.random() < 0.8:
            geoms.append(StaticGeom(f"{prefix}_building{i}", C.BUILDING, "box",
                                    (width / 2, depth / 2, height / 2), (xy[0], xy[1], height / 2),
                                    yaw))
    return geoms
