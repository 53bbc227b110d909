"""Static primitives merged into one render-only mesh per semantic class (issue 14).

Software OpenGL (llvmpipe) pays ~20-55 us of fixed cost per drawn geom, and a scene has
130-190 static primitives (kerbs, sidewalks, poles, trees, buildings, props). For the
segmentation cameras only the class of a pixel matters, so the composer adds, per class, one
mesh holding every static primitive of that class, tessellated exactly as MuJoCo's renderer
tessellates the primitive (``render_context.c``: unit box, sphere and cylinder with
``visual.quality.numslices`` / ``numstacks``), in world coordinates. The meshes live on one
fixed body (``MERGED_BODY``, welded to the world), in geom group ``MERGED_GROUP`` (4), with
no collisions: the physics, the obstacle rays (groups 0, 1, 3), ``mujoco.Renderer`` and every
RGB view (groups 0-2) never see them. :class:`crrl_mj.envs.render.FastSegmentation` with
``merge=True`` (default) draws the merged meshes instead of the individual primitives. The
mesh vertices go through a different float transform than the unit primitives, so a pixel
whose centre lies on an edge, or where two surfaces tie in depth, can flip: measured mean
0.004-0.006 % of pixels, at most 3 of 12,800 per frame (``benchmarks/bench_physics.py
--render``); ``tests/envs/test_fast_paths.py`` checks the class images against the exact
``mujoco.Renderer`` path within 0.05 %.
"""

from __future__ import annotations

import math

import numpy as np

from crrl_mj.assets.roads.common import StaticGeom
from crrl_mj.semantics import SemanticClass

MERGED_BODY = "static_merged"
MERGED_GROUP = 4
MERGED_PART = "static_merged"  # geom / mesh name: tag(cls, MERGED_PART)


def _unit_box() -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    # two triangles per face (the index of corner (x, y, z) is 4 * (x > 0) + 2 * (y > 0) + (z > 0))
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return v, np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])


def _ring(nslice: int, z: float, r: float) -> np.ndarray:
    az = np.array([np.float32(2.0 * math.pi * j / nslice) for j in range(nslice)], dtype=np.float32)
    return np.column_stack([np.cos(az) * np.float32(r), np.sin(az) * np.float32(r),
                            np.full(nslice, z, dtype=np.float32)]).astype(float)


def _unit_sphere(nslice: int, nstack: int) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo's ``sphere()``: rings at elevation pi/2 * i / (nstack // 2), a pole triangle fan."""
    half = nstack // 2
    rings = []
    for i in range(-(half - 1), half):
        el = np.float32(0.5 * math.pi * i / half)
        rings.append(_ring(nslice, float(np.sin(el)), float(np.cos(el))))
    v = np.vstack(rings + [np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])])
    bottom, top = len(v) - 2, len(v) - 1
    faces = []
    for r in range(len(rings) - 1):
        for j in range(nslice):
            a, b = r * nslice + j, r * nslice + (j + 1) % nslice
            faces += [(a, b, b + nslice), (a, b + nslice, a + nslice)]
    last = (len(rings) - 1) * nslice
    for j in range(nslice):
        faces += [(j, bottom, (j + 1) % nslice), (last + j, last + (j + 1) % nslice, top)]
    return v, np.array(faces)


def _unit_cylinder(nslice: int) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo's closed cylinder (z from -1 to 1, radius 1): its side stacks and disk rings are
    coplanar subdivisions, so the prism with the same ``nslice`` corners covers the same pixels."""
    v = np.vstack([_ring(nslice, -1.0, 1.0), _ring(nslice, 1.0, 1.0), [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]])
    bottom, top = 2 * nslice, 2 * nslice + 1
    faces = []
    for j in range(nslice):
        a, b = j, (j + 1) % nslice
        faces += [(a, b, b + nslice), (a, b + nslice, a + nslice), (a, bottom, b), (a + nslice, b + nslice, top)]
    return v, np.array(faces)


def _outward(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Wind every triangle of a convex unit shape counter-clockwise seen from outside (back
    faces are culled)."""
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    flip = np.einsum("ij,ij->i", n, v[f].mean(axis=1)) < 0
    f = f.copy()
    f[flip] = f[flip][:, ::-1]
    return f


def primitive_mesh(g: StaticGeom, nslice: int, nstack: int) -> tuple[np.ndarray, np.ndarray]:
    """World-frame (vertices, faces) of one static primitive as MuJoCo draws it."""
    if g.type == "box":
        v, f = _unit_box()
        scale = np.array(g.size[:3], dtype=float)
    elif g.type == "sphere":
        v, f = _unit_sphere(nslice, nstack)
        scale = np.full(3, float(g.size[0]))
    elif g.type == "cylinder":
        v, f = _unit_cylinder(nslice)
        scale = np.array([g.size[0], g.size[0], g.size[1]], dtype=float)
    else:
        raise ValueError(f"cannot merge a {g.type!r} geom ({g.name}); mergeable: box, sphere, cylinder")
    f = _outward(v, f)
    c, s = math.cos(g.yaw), math.sin(g.yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (v * scale) @ rot.T + np.asarray(g.pos, dtype=float), f


MERGEABLE = ("box", "sphere", "cylinder")


def merged_meshes(geoms: list[StaticGeom], nslice: int, nstack: int) -> dict[SemanticClass, tuple[np.ndarray, np.ndarray]]:
    """Per class, the (vertices, faces) of all mergeable static primitives of that class."""
    parts: dict[SemanticClass, list] = {}
    for g in geoms:
        if g.type in MERGEABLE:
            parts.setdefault(g.cls, []).append(primitive_mesh(g, nslice, nstack))
    out = {}
    for cls, pieces in parts.items():
        verts, faces, n = [], [], 0
        for v, f in pieces:
            verts.append(v)
            faces.append(f + n)
            n += len(v)
        out[cls] = (np.vstack(verts), np.vstack(faces))
    return out
