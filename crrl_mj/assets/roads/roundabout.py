"""``roundabout``: a one-lane ring (counter-clockwise) with four angled two-lane entries.

Arms leave at 0, 90, 165 and 270 degrees, so V1 (east arm) and V2 (165-degree arm) approach
the ring at 165 degrees to each other, as in the paper.
"""

from __future__ import annotations

import numpy as np
import trimesh

from crrl_mj.assets.roads.common import (
    KERB_HEIGHT_M,
    KERB_WIDTH_M,
    LANE_WIDTH_M,
    LINE_Z,
    ROAD_HALF_WIDTH_M,
    ROAD_Z,
    Pose2D,
    RoadWorld,
    StaticGeom,
    VisualMesh,
    annulus,
    arc,
    bezier,
    dashes,
    kerb_and_sidewalk,
    roadside_props,
    segment_box,
)
from crrl_mj.assets.roads.lanes import Lane, LaneGraph
from crrl_mj.semantics import SemanticClass as C

RING_RADIUS_M = 20.0  # lane centre
RING_HALF_WIDTH_M = 3.5
ARM_ANGLES_DEG = (0.0, 90.0, 165.0, 270.0)
ARM_LENGTH_M = 150.0
ARM_START_M = RING_RADIUS_M + RING_HALF_WIDTH_M + 4.0  # where the straight arm lanes end
MERGE_DEG = 28.0  # entry / exit connectors join the ring this far from the arm axis
EGO_DISTANCE_M = 30.0  # ego spawn distance from the arm start


def _rot(a: float) -> np.ndarray:
    return np.array([np.cos(a), np.sin(a)])


def build(seed: int) -> RoadWorld:
    rng = np.random.default_rng(seed)
    y = LANE_WIDTH_M / 2
    arms = np.deg2rad(ARM_ANGLES_DEG)
    merge = np.deg2rad(MERGE_DEG)
    # Ring split at every connector angle so lanes meet end-to-start.
    cuts = np.sort(np.concatenate([(arms + merge) % (2 * np.pi), (arms - merge) % (2 * np.pi)]))
    lanes: list[Lane] = []

    def add(name: str, pts: np.ndarray) -> int:
        lanes.append(Lane(len(lanes), name, pts))
        return len(lanes) - 1

    ring_ids = []
    for i, a0 in enumerate(cuts):
        a1 = cuts[(i + 1) % len(cuts)]
        if a1 <= a0:
            a1 += 2 * np.pi
        ring_ids.append(add(f"ring{i}", arc(RING_RADIUS_M, a0, a1)))

    def ring_starting_at(angle: float) -> int:
        return ring_ids[int(np.argmin(np.abs(((cuts - angle) + np.pi) % (2 * np.pi) - np.pi)))]

    sources = []
    for k, phi in enumerate(arms):
        u, n = _rot(phi), _rot(phi + np.pi / 2)
        far = ARM_START_M + ARM_LENGTH_M
        inbound = add(f"arm{k}_in", np.array([far * u + y * n, ARM_START_M * u + y * n]))
        outbound = add(f"arm{k}_out", np.array([ARM_START_M * u - y * n, far * u - y * n]))
        q_in = RING_RADIUS_M * _rot(phi + merge)
        entry = add(f"arm{k}_entry", bezier(ARM_START_M * u + y * n, phi + np.pi, q_in,
                                            phi + merge + np.pi / 2))
        q_out = RING_RADIUS_M * _rot(phi - merge)
        exit_ = add(f"arm{k}_exit", bezier(q_out, phi - merge + np.pi / 2,
                                           ARM_START_M * u - y * n, phi))
        lanes[inbound].successors = [entry]
        lanes[entry].successors = [ring_starting_at((phi + merge) % (2 * np.pi))]
        lanes[exit_].successors = [outbound]
        sources.append(inbound)
    # ring arcs: continue around, or take the exit that starts where they end
    for i, rid in enumerate(ring_ids):
        end = cuts[(i + 1) % len(cuts)]
        nxt = [ring_ids[(i + 1) % len(ring_ids)]]
        for k, phi in enumerate(arms):
            if np.isclose((phi - merge) % (2 * np.pi), end):
                nxt.append(next(ln.lane_id for ln in lanes if ln.name == f"arm{k}_exit"))
        lanes[rid].successors = nxt
    graph = LaneGraph(lanes)

    # ---- surfaces, markings, kerbs, island ----
    rin, rout = RING_RADIUS_M - RING_HALF_WIDTH_M, RING_RADIUS_M + RING_HALF_WIDTH_M
    surfaces = [annulus(rin, rout, ROAD_Z)]
    lines = [dashes(arc(rin + 0.2, 0, 2 * np.pi, 200), 0.15, LINE_Z, dash=2.0, gap=0.0)]
    geoms: list[StaticGeom] = [
        StaticGeom("kerb-island_edge", C.KERB, "cylinder", (rin - 0.05, KERB_HEIGHT_M / 2),
                   (0.0, 0.0, KERB_HEIGHT_M / 2)),
        StaticGeom("vegetation-island", C.VEGETATION, "cylinder", (rin - 0.6, 0.1),
                   (0.0, 0.0, 0.1)),
        StaticGeom("pole-island_sign", C.POLE, "cylinder", (0.15, 2.0), (0.0, 0.0, 2.0)),
    ]
    keep_clear = [(0.0, 0.0, rout + 6.0)]
    for k, phi in enumerate(arms):
        u, n = _rot(phi), _rot(phi + np.pi / 2)
        far = ARM_START_M + ARM_LENGTH_M
        # the arm surface reaches into the ring (overlap hidden under the annulus)
        p_in = (rout - 1.0) * u
        corners = [p_in + ROAD_HALF_WIDTH_M * n, p_in - ROAD_HALF_WIDTH_M * n,
                   far * u - ROAD_HALF_WIDTH_M * n, far * u + ROAD_HALF_WIDTH_M * n]
        verts = np.column_stack([np.array(corners), np.full(4, ROAD_Z + 0.001)])
        surfaces.append(trimesh.Trimesh(verts, [[0, 1, 2], [0, 2, 3]], process=False))
        lines.append(dashes(np.array([ARM_START_M * u, far * u]), 0.15, LINE_Z))
        # flared mouth: kerbs start a little away from the ring
        mouth = rout + 3.0
        for side, sgn in (("l", 1.0), ("r", -1.0)):
            geoms += kerb_and_sidewalk(f"arm{k}{side}", mouth * u, far * u, sgn * n, ROAD_HALF_WIDTH_M)
            geoms += roadside_props(rng, f"arm{k}{side}", (mouth + 5) * u, (mouth + 120) * u,
                                    sgn * n, ROAD_HALF_WIDTH_M, keep_clear)
    # outer ring kerb between the arm mouths
    half_gap = np.arcsin((ROAD_HALF_WIDTH_M + 2.0) / rout)
    srt = np.sort(arms)
    for k, a0 in enumerate(srt):
        a1 = srt[(k + 1) % len(srt)] + (2 * np.pi if k == len(srt) - 1 else 0.0)
        pts = arc(rout + KERB_WIDTH_M / 2, a0 + half_gap, a1 - half_gap,
                  n=max(int((a1 - a0) * rout / 3.0), 2))
        for j in range(len(pts) - 1):
            geoms.append(segment_box(f"kerb-ring{k}_{j}", C.KERB, pts[j], pts[j + 1],
                                     KERB_WIDTH_M / 2, KERB_HEIGHT_M / 2))

    # ---- spawns and pedestrians ----
    def spawn(k: int) -> Pose2D:
        lane = graph.by_name(f"arm{k}_in")
        (x, yy), h = lane.pose_at(lane.length - EGO_DISTANCE_M + rng.uniform(-1.5, 1.5))
        return Pose2D(float(x), float(yy), float(h + np.deg2rad(rng.uniform(-2, 2))))

    side = ROAD_HALF_WIDTH_M + 0.2 + 1.5
    paths = []
    for phi in arms:
        u, n = _rot(phi), _rot(phi + np.pi / 2)
        paths.append(np.array([(rout + 4) * u + side * n, (rout + 100) * u + side * n]))
        paths.append(np.array([(rout + 4) * u - side * n, (rout + 100) * u - side * n]))
        cross = rout + 12.0 + rng.uniform(0, 8)
        paths.append(np.array([cross * u + side * n, cross * u - side * n]))
    return RoadWorld(
        name="roundabout", seed=seed,
        meshes=[VisualMesh("road-surface", C.ROAD, trimesh.util.concatenate(surfaces)),
                VisualMesh("road_line-markings", C.ROAD_LINE, trimesh.util.concatenate(lines))],
        geoms=geoms, lanes=graph, ego_spawns={"v1": spawn(0), "v2": spawn(2)},
        npc_source_lanes=sources, pedestrian_paths=paths,
        half_extent_m=ARM_START_M + ARM_LENGTH_M + 30.0, keep_clear=keep_clear,
    )
