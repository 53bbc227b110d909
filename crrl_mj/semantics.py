"""The one table of semantic classes, with their CityScapes colours.

Every builder tags its geoms with one of these classes (see ``class_of_name``); the
segmentation sensor maps MuJoCo geom ids to class ids once per model and then colours
pixels with ``PALETTE``. Colours follow CityScapes (and CARLA for ``road_line`` and
``static``); ``kerb`` uses Mapillary's curb colour because CityScapes has no kerb class.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class SemanticClass(IntEnum):
    UNLABELED = 0
    ROAD = 1
    ROAD_LINE = 2
    SIDEWALK = 3
    KERB = 4
    TERRAIN = 5
    VEGETATION = 6
    BUILDING = 7
    POLE = 8
    VEHICLE = 9
    PEDESTRIAN = 10
    SKY = 11
    STATIC = 12  # parked props, barriers, bins


#: RGB colour per class id (row index == ``SemanticClass`` value).
PALETTE = np.array(
    [
        (0, 0, 0),  # unlabeled
        (128, 64, 128),  # road
        (157, 234, 50),  # road line (CARLA)
        (244, 35, 232),  # sidewalk
        (196, 196, 196),  # kerb (Mapillary curb)
        (152, 251, 152),  # terrain
        (107, 142, 35),  # vegetation
        (70, 70, 70),  # building
        (153, 153, 153),  # pole
        (0, 0, 142),  # vehicle (car)
        (220, 20, 60),  # pedestrian (person)
        (70, 130, 180),  # sky
        (110, 190, 160),  # static (CARLA)
    ],
    dtype=np.uint8,
)

NUM_CLASSES = len(SemanticClass)
assert PALETTE.shape == (NUM_CLASSES, 3)

#: Geom names carry their class as a prefix, ``"<class>-<part>"``, e.g. ``"road-surface"``.
#: Attachment prefixes (``"v1/"``) are allowed in front: ``"v1/vehicle-chassis"``.
SEPARATOR = "-"


def tag(cls: SemanticClass, name: str) -> str:
    """Return the geom name that tags ``name`` with semantic class ``cls``."""
    return f"{cls.name.lower()}{SEPARATOR}{name}"


def class_of_name(geom_name: str | None) -> SemanticClass:
    """Semantic class encoded in a geom name; unknown or untagged names are UNLABELED."""
    if not geom_name:
        return SemanticClass.UNLABELED
    last = geom_name.rsplit("/", 1)[-1]
    head, sep, _ = last.partition(SEPARATOR)
    if not sep:
        return SemanticClass.UNLABELED
    try:
        return SemanticClass[head.upper()]
    except KeyError:
        return SemanticClass.UNLABELED


def colorize(class_ids: np.ndarray) -> np.ndarray:
    """(H, W) integer class ids -> (H, W, 3) uint8 CityScapes colours."""
    return PALETTE[class_ids]


def decolorize(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 colours -> (...) class ids of the nearest palette colour."""
    flat = rgb.reshape(-1, 3).astype(np.int32)
    d = ((flat[:, None, :] - PALETTE[None, :, :].astype(np.int32)) ** 2).sum(-1)
    return d.argmin(-1).reshape(rgb.shape[:-1])
