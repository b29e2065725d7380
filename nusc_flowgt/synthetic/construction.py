"""The construction zone of a synthetic scene: a construction vehicle, barriers, cones and a worker.

It is the first thing placed, in a main-road parking lane just ahead of the ego's start: the
vehicle, a row of barriers behind it and a row of traffic cones ahead of it, both on the
travel-lane side; then, if the zone fits, a construction worker wandering by the vehicle's curb
side. Geometry in the scene's local frame ``L``.
"""
from __future__ import annotations

import math

import numpy as np

from nusc_flowgt.synthetic.catalog import MEAN_SIZE
from nusc_flowgt.synthetic.paths import SpeedProfile
from nusc_flowgt.synthetic.pedestrians import ped_category, wander_path
from nusc_flowgt.synthetic.placement import Placement, object_size
from nusc_flowgt.synthetic.state import BIKE_OFFSET, PARKING_OFFSET, Agent


def place_construction_zone(rng: np.random.Generator, ctx: Placement) -> bool:
    """Place the zone (up to 60 candidates) and then its worker (up to 30); True if the zone fits.

    The vehicle stands 14-24 m ahead of the ego on the right (60 %), -5-22 m on the left; 3-5
    barriers and 4-6 cones, 1.75 m (``PARKING_OFFSET - BIKE_OFFSET``) towards the travel lane.
    """
    zone: list[tuple[str, float]] = []   # (lane, vehicle arclength) of the latest candidate

    def construction_zone() -> list[Agent] | None:
        side = "r" if rng.random() < 0.6 else "l"
        lane = f"M_park_{side}"
        s_e = ctx.ego_s_on(lane, 0.0)
        s_cv = s_e + (rng.uniform(14.0, 24.0) if side == "r" else rng.uniform(-5.0, 22.0))
        cv = ctx.static_on(lane, s_cv, "vehicle.construction", object_size(rng, "construction_vehicle"),
                           heading_offset=float(rng.normal(0, 0.05)), parked=rng.random() < 0.5,
                           refl=rng.uniform(40, 80))
        group = [cv]
        lat = PARKING_OFFSET - BIKE_OFFSET   # towards the travel lane (left of a parking lane's heading)
        n_bar = int(rng.integers(3, 6))
        s = s_cv - cv.size[1] / 2 - 2.0
        for _ in range(n_bar):
            group.append(ctx.static_on(lane, s, "movable_object.barrier", object_size(rng, "barrier", 0.04),
                                       heading_offset=math.pi / 2, lateral=lat, refl=rng.uniform(60, 120)))
            s -= MEAN_SIZE["barrier"][0] + rng.uniform(0.2, 0.6)
        n_cone = int(rng.integers(4, 7))
        s = s_cv + cv.size[1] / 2 + 1.5
        for _ in range(n_cone):
            group.append(ctx.static_on(lane, s, "movable_object.trafficcone", object_size(rng, "traffic_cone", 0.05),
                                       lateral=lat + rng.uniform(-0.15, 0.15), refl=rng.uniform(100, 180)))
            s += rng.uniform(2.0, 3.0)
        zone[:] = [(lane, s_cv)]
        return group

    if not ctx.attempt(construction_zone, 60, 28.0, 2, 0.1):
        return False
    lane, s_cv = zone[0]

    def worker() -> list[Agent] | None:
        cat, size = ped_category(rng, worker=True)
        pose_x, pose_y, pose_th, _ = ctx.lanes[lane].pose(s_cv + rng.uniform(-6.0, 6.0))
        x, y, th = float(pose_x), float(pose_y), float(pose_th)
        wx, wy = x + 2.6 * math.sin(th), y - 2.6 * math.cos(th)      # curb side of the vehicle
        v = rng.uniform(0.3, 0.8)
        prof = SpeedProfile(v, (rng.uniform(0.5, 3.0), v / 1.0, rng.uniform(1.0, 3.0), v / 1.0),
                            (0.0, -1.0, 0.0, 1.0))
        return [Agent(cat, size, wander_path(rng, wx, wy, th + rng.uniform(-1, 1), 3), 0.0, prof,
                      reflectivity=rng.uniform(15, 40))]

    ctx.attempt(worker, 30, 30.0, 1, 0.1)
    return True
