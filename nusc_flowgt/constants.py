"""Project-wide constants: classes, segment codes, box-source codes, sensor facts."""
from enum import IntEnum
from typing import Final

#: The 10 nuScenes detection classes, in the devkit's order.
DETECTION_CLASSES: Final[tuple[str, ...]] = (
    "car", "truck", "construction_vehicle", "bus", "trailer",
    "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone",
)

#: nuScenes category -> detection class (the devkit's default mapping).
CATEGORY_TO_DETECTION: Final[dict[str, str]] = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}

#: The class of an annotated object whose category has no detection class (OpenPCDet's name): an
#: ambulance or police car, a wheelchair, stroller or personal mobility device, an animal, debris, a
#: pushable / pullable object, a bicycle rack. Its points get scene-flow GT like any object's;
#: detection training (heatmap targets, GT sampling) and detection evaluation skip it.
IGNORE_CLASS: Final[str] = "ignore"

#: The nuScenes v1.0 categories without a detection class (their instances have class ``ignore``).
IGNORE_CATEGORIES: Final[tuple[str, ...]] = (
    "human.pedestrian.wheelchair", "human.pedestrian.stroller", "human.pedestrian.personal_mobility",
    "animal", "vehicle.emergency.ambulance", "vehicle.emergency.police",
    "movable_object.pushable_pullable", "movable_object.debris", "static_object.bicycle_rack",
)


def detection_class(category: str) -> str:
    """The class of an annotation of nuScenes ``category``: its detection class (the devkit's mapping,
    :data:`CATEGORY_TO_DETECTION`), or :data:`IGNORE_CLASS` for every other category."""
    return CATEGORY_TO_DETECTION.get(category, IGNORE_CLASS)


class Segment(IntEnum):
    """Per-point segment label (docs/design.md section 3)."""

    BACKGROUND = 0
    STATIC_FG = 1
    DYNAMIC_FG = 2


class BoxSource(IntEnum):
    """Where a box at a sweep time came from (docs/design.md section 3)."""

    NONE = 0          #: no box (instance unknown at that time)
    EXACT = 1         #: an annotation at exactly that time (keyframe)
    INTERPOLATED = 2  #: interpolated between two annotations around the time
    EXTRAPOLATED = 3  #: extrapolated from the two nearest annotations (constant velocity / turn rate)
    HELD = 4          #: the nearest annotation, held fixed


LIDAR_CHANNEL: Final[str] = "LIDAR_TOP"
#: Floats per point in a nuScenes LiDAR .pcd.bin: x, y, z, intensity, ring.
PCD_BIN_FIELDS: Final[int] = 5
PCD_BIN_POINT_BYTES: Final[int] = 4 * PCD_BIN_FIELDS
