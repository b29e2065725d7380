"""The groups the audit pools points by: class rows, :class:`Motion`, :class:`PolicySource`, and the group key.

A point's group key is ``((class * N_MOTIONS + motion) * N_SOURCES + source) * 2 + flow_valid``
(:data:`N_KEYS` keys); :func:`key_grid` decodes every key back into its four parts.
"""
from __future__ import annotations

from enum import IntEnum
from typing import Final

import numpy as np

from nusc_flowgt._types import NDArrayInt
from nusc_flowgt.constants import DETECTION_CLASSES, IGNORE_CATEGORIES, IGNORE_CLASS

#: Class rows: the 10 detection classes; the categories without one (class ``ignore``), each as
#: ``ignore (<category>)``, then ``ignore`` for any other category; then ``background``.
CLASS_NAMES: Final[tuple[str, ...]] = (DETECTION_CLASSES + tuple(f"{IGNORE_CLASS} ({c})" for c in IGNORE_CATEGORIES)
                                       + (IGNORE_CLASS, "background"))
#: Codes of the rows of objects without a detection class (class ``ignore``).
IGNORE_CODES: Final[tuple[int, ...]] = tuple(range(len(DETECTION_CLASSES), len(CLASS_NAMES) - 1))
#: Codes of every object row (detection classes and ``ignore``).
OBJECT_CODES: Final[tuple[int, ...]] = tuple(range(len(CLASS_NAMES) - 1))
BACKGROUND_CLASS: Final[int] = len(CLASS_NAMES) - 1


def class_code(class_name: str, category: str) -> int:
    """Row of :data:`CLASS_NAMES` of an object of class ``class_name`` (a detection class or ``ignore``)
    and nuScenes ``category``."""
    if class_name in DETECTION_CLASSES:
        return DETECTION_CLASSES.index(class_name)
    if category in IGNORE_CATEGORIES:
        return len(DETECTION_CLASSES) + IGNORE_CATEGORIES.index(category)
    return CLASS_NAMES.index(IGNORE_CLASS)                  # a category outside nuScenes v1.0


class Motion(IntEnum):
    """How a point's true object moves over the keyframe interval(s) of the window."""

    WORLD = 0              #: ground or static structure
    STATIC = 1             #: an object that does not move
    CONSTANT_VELOCITY = 2  #: straight at constant speed
    ACCELERATING = 3       #: straight, speed changing
    TURNING = 4            #: yaw rate not 0


class PolicySource(IntEnum):
    """Where the GT box of a point's true object at the point's sweep comes from.

    Values 0-4 are :class:`nusc_flowgt.constants.BoxSource`; 5 and 6 are the instance-level policies.
    """

    NONE = 0
    EXACT = 1
    INTERPOLATED = 2
    EXTRAPOLATED = 3
    HELD = 4
    VANISHED = 5   #: instance not annotated at the keyframe (annotated before): flow invalid
    UNLISTED = 6   #: object not among the sample's instances: the GT calls it background


N_CLASSES: Final[int] = len(CLASS_NAMES)
N_MOTIONS: Final[int] = len(Motion)
N_SOURCES: Final[int] = len(PolicySource)
#: Group key = ((class * N_MOTIONS + motion) * N_SOURCES + source) * 2 + flow_valid.
N_KEYS: Final[int] = N_CLASSES * N_MOTIONS * N_SOURCES * 2


def key_grid() -> tuple[NDArrayInt, NDArrayInt, NDArrayInt, NDArrayInt]:
    """Class, motion, source and valid of every group key, each ``(N_KEYS,)``."""
    k = np.arange(N_KEYS)
    return k // (2 * N_SOURCES * N_MOTIONS), (k // (2 * N_SOURCES)) % N_MOTIONS, (k // 2) % N_SOURCES, k % 2
