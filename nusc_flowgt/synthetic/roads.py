"""The synthetic town's roads: a main road with a curve into a 4-way intersection, and its lanes.

All in the scene's local frame ``L`` (the main road starts at the origin along +x). Each road
has, from its centerline outwards on both sides (offsets in :mod:`nusc_flowgt.synthetic.state`),
a travel lane, a cycle lane edge, a parking lane and a sidewalk walking line.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nusc_flowgt.synthetic.paths import Path
from nusc_flowgt.synthetic.state import (
    BIKE_OFFSET, LANE_OFFSET, PARKING_OFFSET, ROAD_HALF_WIDTH, SIDEWALK_OFFSET, SIDEWALK_WIDTH,
)


@dataclass
class Lanes:
    """The two roads and their lanes.

    Attributes:
        main, cross: the road centerlines.
        s_int_main, s_int_cross: arclength of the intersection center on each.
        lanes: lane name -> path, names ``"{M|C}_{tag}"`` (main / cross road) with tags ``fwd``,
            ``bwd`` (travel lanes), ``park_r``, ``park_l`` (parking lanes), ``walk_r``, ``walk_l``
            (sidewalks), ``edge_r``, ``edge_l`` (cycle lanes); ``_r`` to the right of the road's
            direction, ``_l`` to its left. Lanes on the left (``bwd``, ``park_l``, ``edge_l``) run the
            other way, as their traffic does; the sidewalks run with the road.
        s_int: lane name -> arclength abeam the intersection center.
    """

    main: Path
    cross: Path
    s_int_main: float
    s_int_cross: float
    lanes: dict[str, Path]
    s_int: dict[str, float]

    def road_surfaces(self) -> tuple[tuple[Path, float], ...]:
        """``(centerline, half_width)`` of each road, drivable surface plus sidewalks."""
        return ((self.main, ROAD_HALF_WIDTH + SIDEWALK_WIDTH), (self.cross, ROAD_HALF_WIDTH + SIDEWALK_WIDTH))


def road_layout(rng: np.random.Generator) -> Lanes:
    """The main road (300 m straight, a 45-90 m radius curve of 20-50 degrees, 28-38 m straight, then
    the intersection and 260 m more) and a straight 520 m cross road centered on the intersection.

    Draws, in order: the curve radius, its angle, its direction, the straight after it.
    """
    radius = rng.uniform(45.0, 90.0)
    bend = rng.uniform(math.radians(20), math.radians(50)) * (1 if rng.random() < 0.5 else -1)
    lead, after_bend, beyond = 300.0, rng.uniform(28.0, 38.0), 260.0
    main = Path(0.0, 0.0, 0.0, (lead, radius * abs(bend), after_bend, beyond),
                (0.0, math.copysign(1.0 / radius, bend), 0.0, 0.0))
    s_int_main = main.segment_end(2)
    ix, iy, ith, _ = main.pose(s_int_main)
    cross_half = 260.0
    cth = float(ith) + math.pi / 2
    cross = Path(float(ix) - cross_half * math.cos(cth), float(iy) - cross_half * math.sin(cth), cth,
                 (2 * cross_half,), (0.0,))
    return make_lanes(main, s_int_main, cross, cross_half)


def make_lanes(main: Path, s_int_main: float, cross: Path, s_int_cross: float) -> Lanes:
    """The lanes of roads ``main`` and ``cross``, which intersect at their arclengths ``s_int_main, s_int_cross``."""
    lanes: dict[str, Path] = {}
    s_int: dict[str, float] = {}
    for name, road, si in (("M", main, s_int_main), ("C", cross, s_int_cross)):
        for tag, d in (("fwd", -LANE_OFFSET), ("bwd", LANE_OFFSET), ("park_r", -PARKING_OFFSET),
                       ("park_l", PARKING_OFFSET), ("walk_r", -SIDEWALK_OFFSET),
                       ("walk_l", SIDEWALK_OFFSET), ("edge_r", -BIKE_OFFSET), ("edge_l", BIKE_OFFSET)):
            p = road.offset(d)
            # arclength abeam the intersection, on the offset curve
            sp = float(p.project(road.xy(si)[None])[0])
            if tag in ("bwd", "park_l", "edge_l"):   # traffic on the left drives the other way
                p, sp = p.reversed(), p.length - sp
            lanes[f"{name}_{tag}"] = p
            s_int[f"{name}_{tag}"] = sp
    return Lanes(main, cross, s_int_main, s_int_cross, lanes, s_int)
