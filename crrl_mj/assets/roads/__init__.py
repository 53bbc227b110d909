"""Procedural road scenarios (trimesh meshes + primitive kerbs/props + a lane graph)."""

from __future__ import annotations

from collections.abc import Callable

from crrl_mj.assets.roads import roundabout, straight, tjunction
from crrl_mj.assets.roads.common import Pose2D, RoadWorld, StaticGeom, VisualMesh
from crrl_mj.assets.roads.lanes import Lane, LaneGraph, LaneQuery

BUILDERS: dict[str, Callable[[int], RoadWorld]] = {
    "straight": straight.build,
    "roundabout": roundabout.build,
    "tjunction": tjunction.build,
}


def build_road(name: str, seed: int = 0) -> RoadWorld:
    """Build scenario ``name`` deterministically from ``seed``."""
    try:
        builder = BUILDERS[name]
    except KeyError:
        raise ValueError(f"unknown road {name!r}; valid: {', '.join(BUILDERS)}") from None
    return builder(int(seed))


__all__ = ["BUILDERS", "Lane", "LaneGraph", "LaneQuery", "Pose2D", "RoadWorld", "StaticGeom",
           "VisualMesh", "build_road"]
