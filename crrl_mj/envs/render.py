"""Fast segmentation rendering: the low-level MuJoCo path with per-camera culling.

:class:`FastSegmentation` renders the same frames as the exact ``mujoco.Renderer`` path of
:class:`~crrl_mj.envs.sensors.SegmentationCamera` (``render_path="renderer"``) at less CPU:

- **Low-level path**: ``mjv_updateScene`` + ``mjr_render`` + ``mjr_readPixels`` into the
  160x80 offscreen buffer, one MjvScene per camera. In ID-colour mode a pixel's colour is the
  index of its geom in the scene + 1; the scene holds the visible geoms in id order (then the
  two ego IMU sites, which the exact path also shows as background), so a per-frame lookup
  table built from the visibility mask maps pixels to classes with one numpy index (no
  per-geom Python loop). The mapping is checked against the scene's own ``objid`` on the first
  frame and whenever the scene's geom count differs from the expected one (then the scene is
  read geom by geom, the exact path's way).
- **Frustum culling** (``cull="frustum"``, default): before each camera's scene update every
  geom whose bounding sphere (``geom_xpos``, ``geom_rbound``) lies entirely behind the camera,
  in front of its near plane, or outside one of the four side planes of its view frustum is
  moved into a hidden geom group; planes (``rbound`` 0) and meshes (the road surface) are
  never culled. Such a geom cannot cover a pixel, so the frames are pixel-identical (checked
  in ``tests/envs/test_fast_paths.py``). Measured (``python benchmarks/bench_physics.py
  --render``, CPU ms per frame, medians, loaded 2-core machine): 3.99 / 4.21 / 3.23 on
  straight / roundabout / tjunction against 5.72 / 6.02 / 4.94 for ``mujoco.Renderer``
  (-30 to -35 %); the low-level path without culling -12 to -16 %.
- **Distance culling** (``cull="frustum+distance"``, option): also culls geoms whose nearest
  point is farther than ``cull_distance_m`` (80 m) from the camera. Approximate: far buildings
  and trees are still several pixels tall at 160x80: 0.44-1.66 % of pixels change on average,
  up to 3.4 % (roundabout), for -43 to -52 % CPU against ``mujoco.Renderer``.
- **Size culling** (``cull="frustum+size"``, option): also culls geoms whose bounding sphere
  projects to a radius under ``cull_min_px`` pixels (0.5). Approximate, like distance culling,
  but drops only what is sub-pixel, so far buildings and trees stay: 0.010-0.016 % of pixels
  change on average, at most 0.039 % (5 of 12,800), for -36 to -40 % CPU.
- Shadows, reflections, skybox, fog and haze are off (segmentation draws flat ID colours;
  they only cost time).

- **Merged static meshes** (``merge=True``, default; ``CRRL_RENDER_MERGE=0`` / ``merge=False``
  draws the primitives one by one): software GL pays a fixed ~20-55 us per drawn geom, and
  130-190 of a scene's geoms are static primitives (kerbs, sidewalks, poles, trees, buildings,
  props). ``crrl_mj.assets.merge`` adds one render-only mesh per class holding all of them,
  tessellated as MuJoCo draws the primitives; this camera draws those meshes and hides the
  primitives. Only pixels on an edge or a depth tie can change (the mesh's vertices go through
  another float transform): mean 0.004-0.006 %, at most 3 of 12,800 pixels per frame (0.023 %),
  for 1.27 / 1.39 / 1.61 ms per frame on tjunction / straight / roundabout against 1.77 / 2.12
  / 2.39 with frustum culling alone (-28 to -34 %) and 2.86 / 3.05 / 3.54 for
  ``mujoco.Renderer`` (-55 %) (``bench_physics.py --render``, CPU, load average 11-12).

``cull="none"`` keeps the low-level path without culling.
"""

from __future__ import annotations

import math
import os

import mujoco
import numpy as np

from crrl_mj.assets.merge import MERGEABLE, MERGED_BODY, MERGED_GROUP
from crrl_mj.semantics import PALETTE, SemanticClass

CULL_MODES = ("none", "frustum", "frustum+distance", "frustum+size")
DEFAULT_CULL_DISTANCE_M = 80.0
DEFAULT_CULL_MIN_PX = 0.5
_HIDDEN_GROUP = 5  # not in the drawn groups (0-2)
_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)
_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)


class FastSegmentation:
    """Per-camera culled, low-level segmentation renderer (see the module docstring).

    Args:
        model: the compiled model.
        camera_ids: the cameras to render, in output order.
        classes: (ngeom,) semantic class id per geom.
        width, height: frame size.
        cull: one of ``CULL_MODES``.
        cull_distance_m: distance beyond which ``"frustum+distance"`` drops geoms.
        cull_min_px: projected radius (pixels) under which ``"frustum+size"`` drops geoms.
        geomgroup: the drawn geom groups (6 flags).
        merge: draw the per-class merged static meshes (``crrl_mj.assets.merge``) instead of
            the individual static primitives, when the model has them (see the module docstring).
    """

    def __init__(self, model: mujoco.MjModel, camera_ids: tuple[int, ...], classes: np.ndarray, *,
                 width: int, height: int, cull: str = "frustum",
                 cull_distance_m: float = DEFAULT_CULL_DISTANCE_M,
                 cull_min_px: float = DEFAULT_CULL_MIN_PX,
                 geomgroup: tuple[int, ...] = (1, 1, 1, 0, 0, 0), merge: bool = True) -> None:
        if cull not in CULL_MODES:
            raise ValueError(f"unknown cull mode {cull!r}; allowed: {', '.join(CULL_MODES)}")
        if not cull_distance_m > 0:
            raise ValueError(f"cull_distance_m must be > 0, got {cull_distance_m}")
        self.model = model
        self.camera_ids = tuple(int(c) for c in camera_ids)
        self.cull = cull
        self.cull_distance_m = float(cull_distance_m)
        if not cull_min_px > 0:
            raise ValueError(f"cull_min_px must be > 0, got {cull_min_px}")
        self.cull_min_px = float(cull_min_px)
        self.width, self.height = int(width), int(height)
        self._gl = mujoco.GLContext(self.width, self.height)
        self._gl.make_current()
        try:
            self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        except mujoco.FatalError as exc:
            self._gl.free()
            raise RuntimeError(
                f"off-screen rendering failed ({exc}); MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}. "
                "Import crrl_mj before mujoco (or set MUJOCO_GL=egl), or pass camera=False") from exc
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._ctx)
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, model.ngeom + 100))
        f = self._scene.flags
        for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_FOG", "mjRND_HAZE"):
            f[getattr(mujoco.mjtRndFlag, flag).value] = 0
        f[mujoco.mjtRndFlag.mjRND_SEGMENT.value] = 1
        f[mujoco.mjtRndFlag.mjRND_IDCOLOR.value] = 1
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = geomgroup
        # merged static meshes: drawn instead of the primitives they hold (always hidden then)
        merged, absorbed = merged_geoms(model)
        self.merge = bool(merge) and bool(merged.any())
        if self.merge:
            self._option.geomgroup[MERGED_GROUP] = 1
        self._cams = []
        for cid in self.camera_ids:
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED.value
            cam.fixedcamid = cid
            self._cams.append(cam)
        self._catmask = mujoco.mjtCatBit.mjCAT_ALL.value
        self._rgb = np.empty((self.height, self.width, 3), np.uint8)

        self.classes = np.asarray(classes, dtype=np.int64)
        self._group = model.geom_group  # a live view: hidden-group marks go straight into the model
        self._group0 = self._group.copy()
        drawn = np.asarray(geomgroup, dtype=bool)
        self._drawable = (self._group0 >= 0) & (self._group0 < len(drawn)) & drawn[np.clip(self._group0, 0, len(drawn) - 1)]
        self._absorbed = absorbed & self._drawable if self.merge else np.zeros(model.ngeom, dtype=bool)
        self._drawable = (self._drawable | (merged if self.merge else False)) & ~self._absorbed
        self._any_absorbed = bool(self._absorbed.any())
        self._cullable = self._drawable & (model.geom_type != _PLANE) & (model.geom_type != _MESH) & (model.geom_rbound > 0)
        self._rbound = model.geom_rbound.copy()
        self._near = float(model.vis.map.znear * model.stat.extent)
        # per camera: tan of the vertical / horizontal half angles -> side plane normals
        self._planes = []
        aspect = self.width / self.height
        for cid in self.camera_ids:
            a = math.radians(float(model.cam_fovy[cid])) / 2.0
            b = math.atan(math.tan(a) * aspect)
            self._planes.append((math.cos(a), math.sin(a), math.cos(b), math.sin(b)))
        # focal length in pixels (vertical; pixels are square) per camera
        self._focal_px = [self.height / 2.0 / math.tan(math.radians(float(model.cam_fovy[c])) / 2.0)
                          for c in self.camera_ids]
        self._extra: int | None = None  # non-geom scene entries (sites) after the geoms
        self.frames = 0
        self.culled = 0  # geoms culled, summed over frames (diagnostics)

    # ------------------------------------------------------------------ culling
    def _visible(self, data: mujoco.MjData, k: int) -> np.ndarray:
        """Mask of geoms drawn by camera ``k`` after culling."""
        if self.cull == "none":
            return self._drawable
        cid = self.camera_ids[k]
        pos = data.cam_xpos[cid]
        mat = data.cam_xmat[cid].reshape(3, 3)  # columns: camera x (right), y (up), z (backwards)
        rel = data.geom_xpos - pos
        cam = rel @ mat  # (ngeom, 3) in camera axes
        x, y, depth = cam[:, 0], cam[:, 1], -cam[:, 2]
        r = self._rbound
        ca, sa, cb, sb = self._planes[k]
        out = (depth < self._near - r)  # behind the camera / before the near plane
        out |= (y * ca - depth * sa > r) | (-y * ca - depth * sa > r)
        out |= (x * cb - depth * sb > r) | (-x * cb - depth * sb > r)
        if self.cull == "frustum+distance":
            out |= np.sqrt(np.einsum("ij,ij->i", rel, rel)) - r > self.cull_distance_m
        elif self.cull == "frustum+size":
            # projected radius (pixels) of the bounding sphere, an upper bound
            gap = np.maximum(np.sqrt(np.einsum("ij,ij->i", rel, rel)) - r, 1e-6)
            out |= self._focal_px[k] * r < self.cull_min_px * gap
        return self._drawable & ~(out & self._cullable)

    # ------------------------------------------------------------------ rendering
    def _scene_ids(self, data: mujoco.MjData, k: int) -> np.ndarray:
        """Render camera ``k``; (H, W) per-pixel geom id + 1 (0 = background), top row first."""
        visible = self._visible(data, k)
        culled = self._drawable & ~visible
        hidden = culled | self._absorbed if self._any_absorbed else culled
        if hidden.any():
            self._group[hidden] = _HIDDEN_GROUP
        try:
            mujoco.mjv_updateScene(self.model, data, self._option, None, self._cams[k], self._catmask, self._scene)
        finally:
            if hidden.any():
                self._group[hidden] = self._group0[hidden]
        self.culled += int(culled.sum())
        self.frames += 1
        mujoco.mjr_render(self._rect, self._scene, self._ctx)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._ctx)
        order = np.flatnonzero(visible)
        nscene = self._scene.ngeom
        if self._extra is None or nscene != len(order) + self._extra:
            order = self._read_scene(nscene, order)
        lut = np.zeros(nscene + 1, dtype=np.int64)
        lut[1:len(order) + 1] = order + 1
        rgb = self._rgb[::-1]  # OpenGL rows are bottom-up
        if nscene < 255:
            seg = rgb[..., 0]
        else:
            seg = rgb[..., 0].astype(np.int64) | (rgb[..., 1].astype(np.int64) << 8) | (rgb[..., 2].astype(np.int64) << 16)
        return lut[seg]

    def _read_scene(self, nscene: int, order: np.ndarray) -> np.ndarray:
        """Geom id per scene entry from the scene itself (-1 for non-geoms); learns how many
        non-geom entries follow the geoms."""
        geoms = self._scene.geoms
        ids = np.array([g.objid if (g.objtype == _GEOM and g.segid == i) else -1
                        for i, g in enumerate(geoms[:nscene])], dtype=np.int64)
        n = len(order)
        if nscene >= n and np.array_equal(ids[:n], order) and (ids[n:] == -1).all():
            self._extra = nscene - n
        return ids

    def render_ids(self, data: mujoco.MjData) -> list[np.ndarray]:
        """One (H, W) image of geom id + 1 (0 = background) per camera: index the
        (ngeom + 1)-row tables of :func:`class_luts` with it."""
        self._gl.make_current()
        return [self._scene_ids(data, k) for k in range(len(self.camera_ids))]

    def close(self) -> None:
        if self._ctx is not None:
            self._gl.make_current()
            self._ctx.free()
            self._ctx = None
            self._gl.free()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass


_MERGEABLE_TYPES = tuple(int(getattr(mujoco.mjtGeom, f"mjGEOM_{t.upper()}")) for t in MERGEABLE)


def merged_geoms(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """(merged, absorbed) geom masks: the per-class merged static meshes of
    ``crrl_mj.assets.merge`` and the world-body primitives they hold (both empty when the model
    was composed with ``merge_static=False``)."""
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, MERGED_BODY)
    if body < 0:
        none = np.zeros(model.ngeom, dtype=bool)
        return none, none.copy()
    merged = (model.geom_bodyid == body) & (model.geom_type == _MESH) & (model.geom_group == MERGED_GROUP)
    absorbed = (model.geom_bodyid == 0) & np.isin(model.geom_type, _MERGEABLE_TYPES)
    return merged, absorbed


def class_luts(classes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(colour_lut (ngeom+1, 3), class_lut (ngeom+1,)): index 0 = background (sky)."""
    classes = np.asarray(classes, dtype=np.int64)
    return (np.vstack([PALETTE[SemanticClass.SKY][None], PALETTE[classes]]),
            np.concatenate([[SemanticClass.SKY], classes]))


class ChaseCamera:
    """A car's chase camera (``v1/track`` / ``v2/track``) rendered off-screen at ``size`` =
    (height, width) through ``mujoco.Renderer`` (for videos and ``render()``, not observations)."""

    def __init__(self, physics, size: tuple[int, int] = (240, 320), camera: str = "v2/track") -> None:
        height, width = size
        model = physics.model.ptr
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        self._physics, self._camera = physics, camera
        self._renderer = mujoco.Renderer(model, height, width)

    def render(self) -> np.ndarray:
        self._renderer.update_scene(self._physics.data.ptr, camera=self._camera)
        return self._renderer.render().copy()

    def close(self) -> None:
        self._renderer.close()
