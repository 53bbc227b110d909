"""``straight``: a 750 m two-lane road; V1 and V2 face each other 41 m apart (paper)."""

from __future__ import annotations

import numpy as np
import trimesh

from crrl_mj.assets.roads.common import (
    LANE_WIDTH_M,
    LINE_Z,
    ROAD_HALF_WIDTH_M,
    ROAD_Z,
    Pose2D,
    RoadWorld,
    VisualMesh,
    dashes,
    kerb_and_sidewalk,
    rectangle,
    roadside_props,
)
from crrl_mj.assets.roads.lanes import Lane, LaneGraph
from crrl_mj.semantics import SemanticClass as C

LENGTH_M = 750.0
EGO_GAP_M = 41.0


def build(seed: int) -> RoadWorld:
    rng = np.random.default_rng(seed)
    half = LENGTH_M / 2
    y = LANE_WIDTH_M / 2
    lanes = LaneGraph([
        Lane(0, "eastbound", np.array([[-half, -y], [half, -y]])),
        Lane(1, "westbound", np.array([[half, y], [-half, y]])),
    ])
    surface = rectangle(-half, half, -ROAD_HALF_WIDTH_M, ROAD_HALF_WIDTH_M, ROAD_Z)
    centre = np.array([[-half, 0.0], [half, 0.0]])
    lines = trimesh.util.concatenate([
        dashes(centre, 0.15, LINE_Z),
        rectangle(-half, half, -ROAD_HALF_WIDTH_M + 0.1, -ROAD_HALF_WIDTH_M + 0.25, LINE_Z),
        rectangle(-half, half, ROAD_HALF_WIDTH_M - 0.25, ROAD_HALF_WIDTH_M - 0.1, LINE_Z),
    ])
    jitter = rng.uniform(-1.0, 1.0, size=3)
    v1 = Pose2D(-EGO_GAP_M / 2 + jitter[0], -y + 0.3 * jitter[1], np.deg2rad(2.0) * jitter[2])
    v2 = Pose2D(EGO_GAP_M / 2 + jitter[0], y - 0.3 * jitter[1], np.pi - np.deg2rad(2.0) * jitter[2])
    keep_clear = [(v1.x, v1.y, 6.0), (v2.x, v2.y, 6.0)]
    geoms = []
    for side, sign in (("south", -1.0), ("north", 1.0)):
        out = np.array([0.0, sign])
        p0, p1 = np.array([-half, 0.0]), np.array([half, 0.0])
        geoms += kerb_and_sidewalk(f"{side}", p0, p1, out, ROAD_HALF_WIDTH_M)
        # Props only where cars can get within an episode (+-250 m): keeps the step lean.
        geoms += roadside_props(rng, f"{side}", np.array([-250.0, 0.0]), np.array([250.0, 0.0]),
                                out, ROAD_HALF_WIDTH_M, keep_clear)
    sidewalk_y = ROAD_HALF_WIDTH_M + 0.2 + 1.5
    paths = [np.array([[-250.0, s * sidewalk_y], [250.0, s * sidewalk_y]]) for s in (-1, 1)]
    # Zebra crossings away from the spawn points.
    for x in rng.choice([-120.0, -80.0, 70.0, 110.0, 160.0], size=3, replace=False):
        paths.append(np.array([[x, -sidewalk_y], [x, sidewalk_y]]))
    return RoadWorld(
        name="straight", seed=seed,
        meshes=[VisualMesh("road-surface", C.ROAD, surface), VisualMesh("road_line-markings", C.ROAD_LINE, lines)],
        geoms=geoms, lanes=lanes, ego_spawns={"v1": v1, "v2": v2}, npc_source_lanes=[0, 1],
        pedestrian_paths=paths, half_extent_m=half + 30.0, keep_clear=keep_clear,
    )
