"""Facts the synthetic world copies from nuScenes: categories, attributes, sizes, scene names, places.

Everything here is plain data (no I/O). Sizes are nuScenes-like mean box sizes ``(w, l, h)`` in
metres per detection class; category, attribute and visibility names are the official v1.0 names.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Final

from nusc_flowgt.errors import FlowGTError

#: The 23 nuScenes v1.0 categories with a short description of each.
CATEGORIES: Final[tuple[tuple[str, str], ...]] = (
    ("human.pedestrian.adult", "Adult subcategory."),
    ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.wheelchair", "Wheelchairs. If a person is in the wheelchair, include in the annotation."),
    ("human.pedestrian.stroller", "Strollers. If a person is in the stroller, include in the annotation."),
    ("human.pedestrian.personal_mobility",
     "A small, low-speed vehicle to carry one person (skateboard, scooter, segway)."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.construction_worker", "Construction worker."),
    ("animal", "All animals, e.g. cats, rats, dogs, deer, birds."),
    ("vehicle.car", "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, vans, SUVs."),
    ("vehicle.motorcycle", "Gasoline or electric powered 2-wheeled vehicle designed to move rapidly."),
    ("vehicle.bicycle", "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds."),
    ("vehicle.bus.bendy", "Bendy bus subcategory. Annotate each section of the bendy bus individually."),
    ("vehicle.bus.rigid", "Rigid bus subcategory."),
    ("vehicle.truck", "Vehicles primarily designed to haul cargo including pick-ups, lorries, trucks."),
    ("vehicle.construction", "Vehicles primarily designed for construction. Typically very slow moving."),
    ("vehicle.emergency.ambulance", "All types of ambulances."),
    ("vehicle.emergency.police", "All types of police vehicles."),
    ("vehicle.trailer", "Any vehicle trailer, both for trucks, cars and motorcycles."),
    ("movable_object.barrier", "Temporary road barrier placed in the scene in order to redirect traffic."),
    ("movable_object.trafficcone", "All types of traffic cones."),
    ("movable_object.pushable_pullable",
     "Objects that a pedestrian may push or pull, e.g. dolleys, wheel barrows, garbage bins."),
    ("movable_object.debris", "Movable object that is left on the driveable surface."),
    ("static_object.bicycle_rack", "Area or device intended to park or secure the bicycles in a row."),
)

#: The 8 nuScenes attributes with descriptions.
ATTRIBUTES: Final[tuple[tuple[str, str], ...]] = (
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move."),
    ("vehicle.parked", "Vehicle is stationary (usually for a longer duration) with no immediate intent to move."),
    ("cycle.with_rider", "There is a rider on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO rider on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
)

#: Visibility levels: (token, level, description); the token is the official one-digit string.
VISIBILITIES: Final[tuple[tuple[str, str, str], ...]] = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)

#: nuScenes-like mean box sizes ``(w, l, h)`` in metres, per detection class, and for a few categories
#: without one (the bin, the emergency vehicles, the stroller, the animal, the bicycle rack).
MEAN_SIZE: Final[dict[str, tuple[float, float, float]]] = {
    "car": (1.95, 4.62, 1.73),
    "truck": (2.51, 6.93, 2.84),
    "construction_vehicle": (2.85, 6.37, 3.19),
    "bus": (2.94, 10.5, 3.47),
    "trailer": (2.90, 12.29, 3.87),
    "barrier": (2.53, 0.50, 0.98),
    "motorcycle": (0.77, 2.11, 1.47),
    "bicycle": (0.60, 1.70, 1.28),
    "pedestrian": (0.67, 0.73, 1.77),
    "traffic_cone": (0.41, 0.41, 1.07),
    "pushable_pullable": (0.62, 0.70, 1.10),
    # categories without a detection class (class ``ignore``)
    "ambulance": (2.35, 6.40, 2.75),
    "police": (1.95, 4.95, 1.65),
    "stroller": (0.62, 0.98, 1.10),
    "animal": (0.36, 0.86, 0.62),
    "bicycle_rack": (1.10, 3.60, 1.05),
}

#: Official v1.0-mini scenes: name -> location (the split comes from the devkit's lists).
MINI_SCENE_LOCATIONS: Final[dict[str, str]] = {
    "scene-0061": "singapore-onenorth",
    "scene-0103": "boston-seaport",
    "scene-0553": "boston-seaport",
    "scene-0655": "boston-seaport",
    "scene-0757": "boston-seaport",
    "scene-0796": "singapore-queenstown",
    "scene-0916": "singapore-queenstown",
    "scene-1077": "singapore-hollandvillage",
    "scene-1094": "singapore-hollandvillage",
    "scene-1100": "singapore-hollandvillage",
}

LOCATIONS: Final[tuple[str, ...]] = (
    "boston-seaport", "singapore-onenorth", "singapore-queenstown", "singapore-hollandvillage",
)

VERSIONS: Final[tuple[str, ...]] = ("v1.0-mini", "v1.0-trainval")


@dataclass(frozen=True)
class LogInfo:
    """A log record's facts: vehicle, local capture date and time, timezone, location."""

    vehicle: str
    date: str         #: ``YYYY-MM-DD``
    time: str         #: ``HH-MM-SS`` local
    tz: str           #: ``+0800`` / ``-0400``
    location: str

    @property
    def logfile(self) -> str:
        """nuScenes-style log name, e.g. ``n015-2018-07-24-11-22-45+0800``."""
        return f"{self.vehicle}-{self.date}-{self.time}{self.tz}"


def _hash_int(text: str) -> int:
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big")


def scene_location(name: str) -> str:
    """The location of a scene: the official one for mini scenes, a stable hash pick otherwise."""
    if name in MINI_SCENE_LOCATIONS:
        return MINI_SCENE_LOCATIONS[name]
    return LOCATIONS[_hash_int("location/" + name) % len(LOCATIONS)]


def scene_log(name: str) -> LogInfo:
    """A fixed, plausible log for a scene (vehicle by city, date and time from a hash of the name)."""
    loc = scene_location(name)
    boston = loc.startswith("boston")
    h = _hash_int("log/" + name)
    month = 7 + (h % 3)
    day = 1 + (h >> 4) % 28
    hour = 9 + (h >> 9) % 9
    minute = (h >> 14) % 60
    second = (h >> 20) % 60
    return LogInfo(vehicle="n008" if boston else "n015", date=f"2018-{month:02d}-{day:02d}",
                   time=f"{hour:02d}-{minute:02d}-{second:02d}", tz="-0400" if boston else "+0800",
                   location=loc)


def select_scenes(version: str, n: int | None) -> list[tuple[str, str]]:
    """Pick ``n`` official scene names for ``version`` so that both of its splits are non-empty.

    Args:
        version: ``"v1.0-mini"`` or ``"v1.0-trainval"``.
        n: number of scenes (``None``: 10).

    Returns:
        ``[(scene_name, split), ...]`` sorted by name; split is the devkit's split name
        (``mini_train``/``mini_val`` or ``train``/``val``).

    Raises:
        FlowGTError: unknown version or an impossible count.
    """
    from nuscenes.utils.splits import create_splits_scenes

    if version not in VERSIONS:
        raise FlowGTError(f"--version {version!r} is not supported; use one of {', '.join(VERSIONS)}.")
    n = 10 if n is None else int(n)
    splits = create_splits_scenes()
    train_key, val_key = ("mini_train", "mini_val") if version == "v1.0-mini" else ("train", "val")
    train, val = list(splits[train_key]), list(splits[val_key])
    if n < 1:
        raise FlowGTError(f"--scenes {n}: need at least 1 scene.")
    if version == "v1.0-mini" and n > len(train) + len(val):
        raise FlowGTError(f"--scenes {n}: v1.0-mini has only {len(train) + len(val)} scenes; "
                          "use --version v1.0-trainval for more.")
    if version == "v1.0-trainval":
        if n < 2:
            raise FlowGTError("--scenes 1: v1.0-trainval needs at least 2 scenes so that both the train "
                              "and the val split are non-empty.")
        if n > len(train) + len(val):
            raise FlowGTError(f"--scenes {n}: the trainval splits hold {len(train) + len(val)} scenes.")
    if n == 1:
        n_val = 0
    else:
        n_val = min(len(val), max(1, round(n * len(val) / (len(train) + len(val)))))
    n_train = n - n_val
    if n_train > len(train):
        n_train, n_val = len(train), n - len(train)
    picked = [(s, train_key) for s in train[:n_train]] + [(s, val_key) for s in val[:n_val]]
    return sorted(picked)
