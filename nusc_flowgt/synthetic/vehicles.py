"""Vehicles of a synthetic scene: parked, passing fast, leading, following, turning and through traffic.

Each builder returns a candidate group for
:meth:`~nusc_flowgt.synthetic.placement.Placement.attempt` (None: no room found) and draws from
the generator it is given, in a fixed order. Moving vehicles follow the lanes of
:class:`~nusc_flowgt.synthetic.roads.Lanes` (or a turn off them) with a
:class:`~nusc_flowgt.synthetic.paths.SpeedProfile`. Geometry in the scene's local frame ``L``.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from nusc_flowgt._types import NDArrayF64
from nusc_flowgt.synthetic.paths import SpeedProfile
from nusc_flowgt.synthetic.placement import Placement, object_size, pick_s_near
from nusc_flowgt.synthetic.state import LANE_OFFSET, Agent


def parked_vehicle(rng: np.random.Generator, ctx: Placement, cls: str, category: str, near: NDArrayF64,
                   dist: float, waiting: bool = False) -> list[Agent] | None:
    """A vehicle of detection class ``cls`` and ``category`` in a parking lane (75 % the main road's).

    It stands within ``dist`` m of one of ``near`` (``(K, 2)`` positions in L), not within 14 m of
    the intersection, attribute ``vehicle.parked`` unless ``waiting`` (e.g. a bus at a stop).
    """
    side = "r" if rng.random() < 0.5 else "l"
    road = "M" if rng.random() < 0.75 else "C"
    lane = f"{road}_park_{side}"
    si = ctx.s_int[lane]
    s = pick_s_near(ctx.lanes[lane], near, dist, rng, avoid=[(si - 14.0, si + 14.0)])
    if s is None:
        return None
    return [ctx.static_on(lane, s, category, object_size(rng, cls), heading_offset=float(rng.normal(0, 0.03)),
                          parked=not waiting, refl=rng.uniform(15, 70))]


def fast_large_vehicle(rng: np.random.Generator, ctx: Placement, kind: str,
                       trailer: bool = True) -> list[Agent] | None:
    """The fast pass: a bus (``kind == "bus"``, 15 % bendy) or a truck, towing a trailer if
    ``trailer``, at 10-15 m/s on an oncoming or crossing lane, within 18 m of the LiDAR at a time in
    the middle half of the scene (a strong shadow sweeping past the ego)."""
    L = ctx.lanes
    road_lane = str(rng.choice(["M_bwd", "C_fwd", "C_bwd"], p=[0.6, 0.2, 0.2]))
    v = rng.uniform(10.0, 15.0)
    t_meet = rng.uniform(0.25, 0.75) * ctx.duration
    i = int(np.searchsorted(ctx.times, t_meet))
    s = pick_s_near(L[road_lane], ctx.placer.lidar_xy[i:i + 1], 18.0, rng)
    if s is None:
        return None
    prof = SpeedProfile.constant(v)
    if kind == "bus":
        cat = "vehicle.bus.bendy" if rng.random() < 0.15 else "vehicle.bus.rigid"
        return [ctx.mover(road_lane, cat, object_size(rng, "bus"), prof, s, t_meet, refl=rng.uniform(30, 80))]
    truck = ctx.mover(road_lane, "vehicle.truck", object_size(rng, "truck"), prof, s, t_meet,
                      refl=rng.uniform(30, 80))
    if not trailer:
        return [truck]
    tr_size = object_size(rng, "trailer")
    gap = truck.size[1] / 2 + tr_size[1] / 2 + 1.0
    trailer_ag = Agent("vehicle.trailer", tr_size, truck.path, truck.s0 - gap, prof,
                       reflectivity=rng.uniform(30, 80))
    return [truck, trailer_ag]


def lead_car(rng: np.random.Generator, ctx: Placement) -> list[Agent] | None:
    """A car 14-30 m ahead of the ego in its lane at the start, a little faster than the ego's
    cruise, accelerating away (0.3-1.5 m/s2 for 2-6 s)."""
    s_e = ctx.ego_s_on("M_fwd", 0.0)
    acc = rng.uniform(0.3, 1.5)
    prof = SpeedProfile(ctx.ego.cruise_speed + rng.uniform(0.0, 1.5), (rng.uniform(2.0, 6.0),), (acc,))
    return [ctx.mover("M_fwd", "vehicle.car", object_size(rng, "car"), prof, s_e + rng.uniform(14.0, 30.0), 0.0,
                      refl=rng.uniform(15, 70))]


def follower(rng: np.random.Generator, ctx: Placement) -> list[Agent] | None:
    """A car 9-15 m behind the ego on its lane with the ego's schedule: it brakes and waits behind
    the ego, then drives straight on (whichever way the ego turns)."""
    ego = ctx.ego
    gap = rng.uniform(9.0, 15.0)
    return [Agent("vehicle.car", object_size(rng, "car"), ego.lane, ego.s0 - gap, ego.profile,
                  reflectivity=rng.uniform(15, 70))]


def turner(rng: np.random.Generator, ctx: Placement) -> list[Agent] | None:
    """A car turning left or right at the intersection from an oncoming or crossing lane, at a
    constant 4-7 m/s (so a constant turn rate through the arc), reaching the turn at a random time."""
    lane = str(rng.choice(["M_bwd", "C_fwd", "C_bwd"]))
    left = rng.random() < 0.5
    si_l = ctx.s_int[lane]
    path = ctx.lanes[lane].turn_at(si_l + LANE_OFFSET if left else si_l - LANE_OFFSET,
                                   (1 if left else -1) * math.pi / 2,
                                   rng.uniform(8.0, 9.5) if left else rng.uniform(5.5, 6.5), 300.0)
    v = rng.uniform(4.0, 7.0)
    t_at = rng.uniform(0.1, 0.9) * ctx.duration
    s_arc = si_l - 2.0
    return [ctx.mover(lane, "vehicle.car", object_size(rng, "car"), SpeedProfile.constant(v), s_arc, t_at,
                      path=path, refl=rng.uniform(15, 70))]


def traffic(rng: np.random.Generator, ctx: Placement, lane_choices: Sequence[str]) -> list[Agent] | None:
    """A car (80 %) or truck at 7-13 m/s on one of ``lane_choices``, within 45 m of the LiDAR at a
    random time; 35 % stop and go (brake to a stop, wait 1-4 s, pull away), some of the others
    speed up or slow down for 1-4 s."""
    duration = ctx.duration
    lane = str(rng.choice(list(lane_choices)))
    t_at = rng.uniform(0.0, duration)
    i = int(np.searchsorted(ctx.times, t_at))
    s = pick_s_near(ctx.lanes[lane], ctx.placer.lidar_xy[i:i + 1], 45.0, rng)
    if s is None:
        return None
    v = rng.uniform(7.0, 13.0)
    if rng.random() < 0.35:   # stop-and-go
        ab, aa = rng.uniform(1.5, 3.0), rng.uniform(1.0, 2.0)
        t1 = rng.uniform(0.0, 0.5 * duration)
        prof = SpeedProfile(v, (t1, v / ab, rng.uniform(1.0, 4.0), v / aa), (0.0, -ab, 0.0, aa))
    elif rng.random() < 0.3:
        prof = SpeedProfile(v, (rng.uniform(1.0, 4.0),), (rng.uniform(-1.5, 1.5),))
    else:
        prof = SpeedProfile.constant(v)
    cls = "car" if rng.random() < 0.8 else "truck"
    return [ctx.mover(lane, "vehicle." + cls, object_size(rng, cls), prof, s, t_at, refl=rng.uniform(15, 70))]
