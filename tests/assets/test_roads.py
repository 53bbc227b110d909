"""Procedural roads: determinism and nearest-waypoint queries."""

import numpy as np
import pytest

from crrl_mj.assets.roads import BUILDERS, build_road
from crrl_mj.assets.roads.straight import EGO_GAP_M
from crrl_mj.semantics import SemanticClass, class_of_name


@pytest.mark.parametrize("name", list(BUILDERS))
def test_same_seed_same_world_other_seed_other_props(name):
    a, b, c = build_road(name, 3), build_road(name, 3), build_road(name, 4)
    sig = lambda w: [(g.name, g.pos, g.size) for g in w.geoms]  # noqa: E731
    assert sig(a) == sig(b)
    assert sig(a) != sig(c)
    classes = {g.cls for g in a.geoms} | {m.cls for m in a.meshes}
    assert {SemanticClass.ROAD, SemanticClass.ROAD_LINE, SemanticClass.KERB, SemanticClass.SIDEWALK,
            SemanticClass.POLE, SemanticClass.VEGETATION, SemanticClass.BUILDING} <= classes


def test_unknown_road_lists_valid_names():
    with pytest.raises(ValueError, match="straight, roundabout, tjunction"):
        build_road("highway")


def test_straight_spawns_face_each_other_41m_apart():
    w = build_road("straight", 0)
    v1, v2 = w.ego_spawns["v1"], w.ego_spawns["v2"]
    assert np.hypot(v1.x - v2.x, v1.y - v2.y) == pytest.approx(EGO_GAP_M, abs=1.0)
    assert abs(abs(np.angle(np.exp(1j * (v1.yaw - v2.yaw)))) - np.pi) < np.deg2rad(5)


def test_roundabout_egos_approach_at_165_degrees():
    w = build_road("roundabout", 0)
    d = np.rad2deg(abs(np.angle(np.exp(1j * (w.ego_spawns["v1"].yaw - w.ego_spawns["v2"].yaw)))))
    assert d == pytest.approx(165.0, abs=5.0)


def test_straight_centre_line_and_off_lane_queries():
    lanes = build_road("straight", 0).lanes
    q = lanes.query(np.array([10.0, -1.75]), 0.0)
    assert abs(q.lateral_offset_m) < 1e-6 and abs(q.heading_error_rad) < 1e-6
    assert lanes.lanes[int(q.lane_id)].name == "eastbound"
    # facing west in the westbound lane measures against the westbound lane
    q = lanes.query(np.array([10.0, 1.75]), np.pi)
    assert lanes.lanes[int(q.lane_id)].name == "westbound" and abs(q.heading_error_rad) < 1e-6
    # 2.5 m off the outer edge of the lane: off the driving lanes
    q = lanes.query(np.array([10.0, -1.75 - 2.5]), 0.0)
    assert q.distance_m > 2.0 and q.lateral_offset_m == pytest.approx(-2.5, abs=1e-6)
    # a 0.3 rad heading error is reported with its sign
    assert lanes.query(np.array([0.0, -1.75]), 0.3).heading_error_rad == pytest.approx(0.3)


def test_roundabout_ring_query():
    from crrl_mj.assets.roads.roundabout import RING_RADIUS_M

    lanes = build_road("roundabout", 0).lanes
    a = np.deg2rad(50.0)  # between the 0 and 90 degree arms
    p = RING_RADIUS_M * np.array([np.cos(a), np.sin(a)])
    q = lanes.query(p, a + np.pi / 2)  # counter-clockwise
    assert lanes.lanes[int(q.lane_id)].name.startswith("ring")
    assert abs(q.lateral_offset_m) < 0.05 and abs(q.heading_error_rad) < 0.05
    q = lanes.query(p * (RING_RADIUS_M + 1.0) / RING_RADIUS_M, a + np.pi / 2)
    assert q.lateral_offset_m == pytest.approx(-1.0, abs=0.05)  # outside = right of CCW travel


def test_tjunction_queries_through_the_junction():
    lanes = build_road("tjunction", 0).lanes
    q = lanes.query(np.array([0.0, -1.75]), 0.0)  # crossing the junction eastbound
    assert lanes.lanes[int(q.lane_id)].name == "east_through" and abs(q.lateral_offset_m) < 1e-6
    q = lanes.query(np.array([1.75, -20.0]), np.pi / 2)  # coming up the stem
    assert lanes.lanes[int(q.lane_id)].name == "north_in"
    # successors make a connected graph: every lane is reachable or a source
    g = build_road("tjunction", 0)
    for ln in g.lanes.lanes:
        for s in ln.successors:
            end, start = ln.points[-1], g.lanes.lanes[s].points[0]
            assert np.linalg.norm(end - start) < 1e-6


def test_geom_names_carry_semantic_classes():
    assert class_of_name("v1/vehicle-chassis_collision") == SemanticClass.VEHICLE
    assert class_of_name("road_line-markings") == SemanticClass.ROAD_LINE
    assert class_of_name("no_tag") == SemanticClass.UNLABELED
