"""``tjunction``: a through road (x axis) with a perpendicular stem from the south.

V1 drives east on the through road, V2 north up the stem; both are ~25 m from the junction,
so they meet where V2 merges (the paper's hardest scenario). Right-hand traffic.
"""

from __future__ import annotations

import numpy as np
import trimesh

from crrl_mj.assets.roads.common import (
    KERB_WIDTH_M,
    LANE_WIDTH_M,
    LINE_Z,
    ROAD_HALF_WIDTH_M,
    ROAD_Z,
    SIDEWALK_WIDTH_M,
    Pose2D,
    RoadWorld,
    StaticGeom,
    VisualMesh,
    bezier,
    dashes,
    kerb_and_sidewalk,
    rectangle,
    roadside_props,
)
from crrl_mj.assets.roads.lanes import Lane, LaneGraph
from crrl_mj.semantics import SemanticClass as C

HALF_LENGTH_M = 200.0  # through road from -200 to 200 m
STEM_LENGTH_M = 200.0
JUNCTION_M = 7.0  # lanes are cut this far from the junction centre; connectors fill the box
EGO_DISTANCE_M = 25.0
CORNER_M = ROAD_HALF_WIDTH_M + 3.0  # kerbs stop this far from the junction axes


def build(seed: int) -> RoadWorld:
    rng = np.random.default_rng(seed)
    y = LANE_WIDTH_M / 2
    j, H, S = JUNCTION_M, HALF_LENGTH_M, STEM_LENGTH_M
    E, N, W, So = 0.0, np.pi / 2, np.pi, -np.pi / 2
    spec = [  # name, points
        ("east_in", [[-H, -y], [-j, -y]]),
        ("east_through", [[-j, -y], [j, -y]]),
        ("east_out", [[j, -y], [H, -y]]),
        ("west_in", [[H, y], [j, y]]),
        ("west_through", [[j, y], [-j, y]]),
        ("west_out", [[-j, y], [-H, y]]),
        ("north_in", [[y, -S], [y, -j]]),
        ("south_out", [[-y, -j], [-y, -S]]),
        ("east_right", bezier((-j, -y), E, (-y, -j), So)),  # eastbound turns into the stem
        ("west_left", bezier((j, y), W, (-y, -j), So)),
        ("north_right", bezier((y, -j), N, (j, -y), E)),
        ("north_left", bezier((y, -j), N, (-j, y), W)),
    ]
    lanes = [Lane(i, name, np.asarray(pts, float)) for i, (name, pts) in enumerate(spec)]
    ids = {ln.name: ln.lane_id for ln in lanes}
    succ = {
        "east_in": ["east_through", "east_right"], "east_through": ["east_out"],
        "west_in": ["west_through", "west_left"], "west_through": ["west_out"],
        "north_in": ["north_right", "north_left"], "east_right": ["south_out"],
        "west_left": ["south_out"], "north_right": ["east_out"], "north_left": ["west_out"],
    }
    for name, nxt in succ.items():
        lanes[ids[name]].successors = [ids[n] for n in nxt]
    graph = LaneGraph(lanes)

    r = ROAD_HALF_WIDTH_M
    surface = trimesh.util.concatenate([
        rectangle(-H, H, -r, r, ROAD_Z),
        rectangle(-r, r, -S, -r + 0.5, ROAD_Z + 0.001),
    ])
    lines = trimesh.util.concatenate([
        dashes(np.array([[-H, 0.0], [-CORNER_M, 0.0]]), 0.15, LINE_Z),
        dashes(np.array([[CORNER_M, 0.0], [H, 0.0]]), 0.15, LINE_Z),
        dashes(np.array([[0.0, -S], [0.0, -CORNER_M]]), 0.15, LINE_Z),
        rectangle(0.0, r, -CORNER_M - 0.4, -CORNER_M, LINE_Z),  # stop line on the stem
    ])
    v1 = graph.by_name("east_in")
    v2 = graph.by_name("north_in")

    def spawn(lane: Lane) -> Pose2D:
        (x, yy), h = lane.pose_at(lane.length - EGO_DISTANCE_M + rng.uniform(-1.5, 1.5))
        return Pose2D(float(x), float(yy), float(h + np.deg2rad(rng.uniform(-2, 2))))

    spawns = {"v1": spawn(v1), "v2": spawn(v2)}
    keep_clear = [(0.0, 0.0, CORNER_M + 8.0)] + [(p.x, p.y, 6.0) for p in spawns.values()]
    geoms: list[StaticGeom] = []
    c = CORNER_M
    # through road: north side continuous, south side interrupted by the stem
    geoms += kerb_and_sidewalk("north", (-H, 0), (H, 0), np.array([0.0, 1.0]), r)
    geoms += kerb_and_sidewalk("south_w", (-H, 0), (-c, 0), np.array([0.0, -1.0]), r)
    geoms += kerb_and_sidewalk("south_e", (c, 0), (H, 0), np.array([0.0, -1.0]), r)
    geoms += kerb_and_sidewalk("stem_w", (0, -S), (0, -c), np.array([-1.0, 0.0]), r)
    geoms += kerb_and_sidewalk("stem_e", (0, -S), (0, -c), np.array([1.0, 0.0]), r)
    geoms += roadside_props(rng, "north", (-150, 0), (150, 0), np.array([0.0, 1.0]), r, keep_clear)
    geoms += roadside_props(rng, "south_w", (-150, 0), (-c, 0), np.array([0.0, -1.0]), r, keep_clear)
    geoms += roadside_props(rng, "south_e", (c, 0), (150, 0), np.array([0.0, -1.0]), r, keep_clear)
    geoms += roadside_props(rng, "stem_w", (0, -150), (0, -c), np.array([-1.0, 0.0]), r, keep_clear)
    geoms += roadside_props(rng, "stem_e", (0, -150), (0, -c), np.array([1.0, 0.0]), r, keep_clear)
    side = r + KERB_WIDTH_M + SIDEWALK_WIDTH_M / 2
    paths = [
        np.array([[-150.0, side], [150.0, side]]),
        np.array([[-150.0, -side], [-c, -side]]),
        np.array([[c, -side], [150.0, -side]]),
        np.array([[-side, -150.0], [-side, -c]]),
        np.array([[side, -150.0], [side, -c]]),
        np.array([[-side, -c - 4.0], [side, -c - 4.0]]),  # crossing the stem
        np.array([[-c - 10.0 - rng.uniform(0, 10), -side], [-c - 10.0, side]]),
    ]
    return RoadWorld(
        name="tjunction", seed=seed,
        meshes=[VisualMesh("road-surface", C.ROAD, surface),
                VisualMesh("road_line-markings", C.ROAD_LINE, lines)],
        geoms=geoms, lanes=graph, ego_spawns=spawns,
        npc_source_lanes=[ids["east_in"], ids["west_in"], ids["north_in"]],
        pedestrian_paths=paths, half_extent_m=H + 30.0, keep_clear=keep_clear,
    )
