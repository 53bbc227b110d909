"""Ego sensors: off-screen segmentation camera and the collision sensor."""

from __future__ import annotations

import os

import mujoco
import numpy as np

from crrl_mj.assets import vehicle as car
from crrl_mj.semantics import SemanticClass, class_of_name

# collision_with codes (observation `{v}/collision_with`)
NONE, VEHICLE, PEDESTRIAN, STATIC = 0, 1, 2, 3
PARTY_NAMES = ("none", "vehicle", "pedestrian", "static")
# a plain int: comparing an array with the pybind enum falls back to per-element Python calls
_GEOM_TYPE = int(mujoco.mjtObj.mjOBJ_GEOM)


def step_fast(fast: bool | None = None) -> bool:
    """Resolve the physics-step fast paths (obstacle mocap velocities and ray
    buffers, ego read-outs shared by the lane query, the sensors and the observation, observation
    assembly; all bit-identical to their reference forms, tested in
    ``tests/envs/test_fast_paths.py``): the argument, else ``CRRL_STEP_FAST`` (``1`` default /
    ``0``: the reference forms), else on."""
    if fast is not None:
        return bool(fast)
    raw = os.environ.get("CRRL_STEP_FAST") or "1"
    if raw not in ("0", "1"):
        raise ValueError(f"CRRL_STEP_FAST must be 0 or 1, got {raw!r}")
    return raw == "1"


def geom_classes(model: mujoco.MjModel) -> np.ndarray:
    """Semantic class id per geom, from the class tag in each geom's name."""
    return np.array([class_of_name(model.geom(i).name) for i in range(model.ngeom)], dtype=np.int64)


RENDER_PATHS = ("fast", "renderer")
#: Environment variables that set the defaults of :class:`SegmentationCamera` (they reach the
#: vector env's worker processes): ``CRRL_RENDER_PATH`` (``fast`` | ``renderer``),
#: ``CRRL_RENDER_CULL`` (``none`` | ``frustum`` | ``frustum+distance``), ``CRRL_CULL_DISTANCE_M``,
#: ``CRRL_RENDER_MERGE`` (``1`` default: merged static meshes; ``0``: one draw per primitive).
RENDER_ENV_VARS = ("CRRL_RENDER_PATH", "CRRL_RENDER_CULL", "CRRL_CULL_DISTANCE_M", "CRRL_RENDER_MERGE")


def render_merge(merge: bool | None = None) -> bool:
    """Resolve the fast path's static-mesh merging: the argument, else ``CRRL_RENDER_MERGE``
    (``1``/``0``), else on."""
    if merge is not None:
        return bool(merge)
    raw = os.environ.get("CRRL_RENDER_MERGE") or "1"
    if raw not in ("0", "1"):
        raise ValueError(f"CRRL_RENDER_MERGE must be 0 or 1, got {raw!r}")
    return raw == "1"


def render_settings(render_path: str | None = None, cull: str | None = None,
                    cull_distance_m: float | None = None) -> tuple[str, str, float]:
    """Resolve the camera's render settings: arguments, else ``RENDER_ENV_VARS``, else defaults
    (``"fast"``, ``"frustum"``, 80 m)."""
    render_path = render_path or os.environ.get("CRRL_RENDER_PATH") or "fast"
    cull = cull or os.environ.get("CRRL_RENDER_CULL") or "frustum"
    if cull_distance_m is None:
        raw = os.environ.get("CRRL_CULL_DISTANCE_M") or "80"
        try:
            cull_distance_m = float(raw)
        except ValueError:
            raise ValueError(f"CRRL_CULL_DISTANCE_M must be a number of metres, got {raw!r}") from None
    return render_path, cull, float(cull_distance_m)


class SegmentationCamera:
    """Renders each ego's front camera as CityScapes-coloured semantic segmentation.

    Only the visual groups are drawn (0-2), so the collision-only geoms of the cars never show;
    the background (no geom) is sky. The per-geom class lookup is built once.

    Args:
        model: the compiled model.
        camera_ids: the ego cameras, in output order.
        render_path: ``"fast"`` (default): :class:`crrl_mj.envs.render.FastSegmentation`, the
            low-level ``mjr_render`` path with per-camera culling (``cull="frustum"``:
            pixel-identical to the exact path) and the merged static meshes (see ``merge``);
            ``"renderer"``: the exact reference path, one ``mujoco.Renderer`` with its
            segmentation mode (~2.2x the CPU per frame of the default fast path).
        cull: culling of the fast path, see ``crrl_mj.envs.render.CULL_MODES``.
            ``"frustum+distance"`` (also drop geoms beyond ``cull_distance_m``) is approximate:
            0.4-1.7 % of pixels change on average at 80 m, up to 3.4 %; ``"frustum+size"``
            (drop sub-half-pixel geoms) changes at most 0.04 % (docs/performance.md).
        cull_distance_m: see ``cull``.
        merge: the fast path draws one merged mesh per class for the static primitives
            (``crrl_mj.assets.merge``; default) instead of one draw call per primitive: -28 to
            -34 % CPU per frame; only edge / depth-tie pixels can change (mean 0.004-0.006 %,
            at most 3 of 12,800 per frame, tested); ``False`` (or ``CRRL_RENDER_MERGE=0``) draws
            them one by one (pixel-identical to ``render_path="renderer"``).
    """

    def __init__(self, model: mujoco.MjModel, camera_ids: tuple[int, ...], *, render_path: str | None = None,
                 cull: str | None = None, cull_distance_m: float | None = None, merge: bool | None = None):
        from crrl_mj.envs.render import CULL_MODES, FastSegmentation, class_luts

        render_path, cull, cull_distance_m = render_settings(render_path, cull, cull_distance_m)
        merge = render_merge(merge)

        if render_path not in RENDER_PATHS:
            raise ValueError(f"unknown render_path {render_path!r}; allowed: {', '.join(RENDER_PATHS)}")
        if cull not in CULL_MODES:
            raise ValueError(f"unknown cull mode {cull!r}; allowed: {', '.join(CULL_MODES)}")
        self.camera_ids = camera_ids
        self.render_path = render_path
        classes = geom_classes(model)
        # index 0 = background (segid -1), then one entry per geom
        self._colour_lut, self._class_lut = class_luts(classes)
        self.renderer = self.fast = None
        if render_path == "fast":
            self.fast = FastSegmentation(model, camera_ids, classes, width=car.CAMERA_WIDTH,
                                         height=car.CAMERA_HEIGHT, cull=cull, cull_distance_m=cull_distance_m,
                                         merge=merge)
            return
        try:
            self.renderer = mujoco.Renderer(model, height=car.CAMERA_HEIGHT, width=car.CAMERA_WIDTH)
        except mujoco.FatalError as exc:
            raise RuntimeError(
                f"off-screen rendering failed ({exc}); MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}. "
                "Import crrl_mj before mujoco (or set MUJOCO_GL=egl), or pass camera=False"
            ) from exc
        self.renderer.enable_segmentation_rendering()
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = [1, 1, 1, 0, 0, 0]

    def _segids(self, data: mujoco.MjData, camera_id: int) -> np.ndarray:
        self.renderer.update_scene(data, camera=camera_id, scene_option=self._option)
        seg = self.renderer.render()
        ids = seg[..., 0]
        # only geoms (type 5) are drawn with our groups; anything else counts as background
        return np.where(seg[..., 1] == _GEOM_TYPE, ids, -1) + 1

    def _all_segids(self, data: mujoco.MjData) -> list[np.ndarray]:
        if self.fast is not None:
            return self.fast.render_ids(data)
        return [self._segids(data, cam) for cam in self.camera_ids]

    def render(self, data: mujoco.MjData) -> list[np.ndarray]:
        """One (80, 160, 3) uint8 image per ego camera."""
        return [self._colour_lut[ids] for ids in self._all_segids(data)]

    def render_classes(self, data: mujoco.MjData) -> list[np.ndarray]:
        """One (80, 160) class-id image per ego camera."""
        return [self._class_lut[ids] for ids in self._all_segids(data)]

    def close(self) -> None:
        if self.fast is not None:
            self.fast.close()
        if self.renderer is not None:
            self.renderer.close()


class CollisionSensor:
    """Accumulates collision impulses of each ego over the substeps of a control step.

    A collision is any contact of an ego's body geoms with anything but the ground, or of its
    wheels with vehicles, pedestrians, poles, buildings, vegetation or props (wheels rolling
    onto kerbs and sidewalks are not collisions; that is what ``off_road`` reports). A
    (ngeom, ngeom) lookup table makes the per-substep test one vectorised index.
    """

    def __init__(self, model: mujoco.MjModel, ego_geoms: list[np.ndarray], wheel_geoms: list[np.ndarray]):
        n = model.ngeom
        classes = geom_classes(model)
        party = np.full(n, STATIC)
        party[classes == SemanticClass.VEHICLE] = VEHICLE
        party[classes == SemanticClass.PEDESTRIAN] = PEDESTRIAN
        ground_like = np.isin(classes, [SemanticClass.TERRAIN, SemanticClass.ROAD,
                                        SemanticClass.ROAD_LINE])
        curb_like = np.isin(classes, [SemanticClass.KERB, SemanticClass.SIDEWALK])
        self.num_egos = len(ego_geoms)
        # lut[a, b] = bitmask: bit e set when the pair is a collision for ego e
        lut = np.zeros((n, n), dtype=np.uint8)
        self._party_of = np.zeros((self.num_egos, n, n), dtype=np.uint8)
        for e, (geoms, wheels) in enumerate(zip(ego_geoms, wheel_geoms, strict=True)):
            body = np.setdiff1d(geoms, wheels)
            other = np.ones(n, dtype=bool)
            other[geoms] = False
            hit_body = other & ~ground_like
            hit_wheel = other & ~ground_like & ~curb_like
            for own, mask in ((body, hit_body), (wheels, hit_wheel)):
                lut[np.ix_(own, mask)] |= 1 << e
                lut[np.ix_(mask, own)] |= 1 << e
                self._party_of[e][np.ix_(own, mask)] = party[mask]
                self._party_of[e][np.ix_(mask, own)] = party[mask][:, None]
        self._lut = lut
        # one bytes row per geom: the per-substep test reads a handful of contacts in plain
        # Python (cheaper than numpy's fancy indexing at this size)
        self._lut_rows = [bytes(row) for row in lut]
        self._force = np.zeros(6)
        self.impulse = np.zeros(self.num_egos)
        self.party = np.zeros(self.num_egos, dtype=np.int32)
        self._peak = np.zeros(self.num_egos)

    def clear(self) -> None:
        self.impulse[:] = 0.0
        self.party[:] = NONE
        self._peak[:] = 0.0

    def accumulate(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        ncon = data.ncon
        if ncon == 0:
            return
        rows = self._lut_rows
        hits = None
        for i, (a, b) in enumerate(data.contact.geom[:ncon].tolist()):
            if rows[a][b]:
                if hits is None:
                    hits = []
                hits.append((i, a, b))
        if hits is None:
            return
        dt = model.opt.timestep
        for i, a, b in hits:
            mujoco.mj_contactForce(model, data, i, self._force)
            fn = abs(self._force[0])
            bits = rows[a][b]
            for e in range(self.num_egos):
                if bits & (1 << e):
                    self.impulse[e] += fn * dt
                    if fn >= self._peak[e]:  # the hardest contact names the other party
                        self._peak[e] = fn
                        self.party[e] = self._party_of[e][a, b]
