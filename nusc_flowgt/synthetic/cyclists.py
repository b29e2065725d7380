"""Cyclists of a synthetic scene: bicycles and motorcycles, ridden or standing.

A ridden bicycle keeps to a cycle lane, a ridden motorcycle to a travel lane, and either meets
the ego at a random time; a standing bicycle is on a sidewalk, a standing motorcycle in a
parking lane, near the ego's start. The builder returns a candidate group for
:meth:`~nusc_flowgt.synthetic.placement.Placement.attempt` (None: no room found). Geometry in the
scene's local frame ``L``.
"""
from __future__ import annotations

import math

import numpy as np

from nusc_flowgt.synthetic.paths import SpeedProfile
from nusc_flowgt.synthetic.placement import Placement, object_size, pick_s_near
from nusc_flowgt.synthetic.state import Agent


def cyclist(rng: np.random.Generator, ctx: Placement, kind: str, ridden: bool) -> list[Agent] | None:
    """A ``kind`` (``"vehicle.bicycle"`` or ``"vehicle.motorcycle"``), with a rider if ``ridden``.

    Ridden: 1.55 m or more plus 0.1-0.25 m tall, 3-6 m/s (bicycle) or 7-12 m/s (motorcycle), within
    25 m of the LiDAR at a random time. Standing: at most 1.2 m tall, within 25 m of the ego's
    start, along, across or against its lane (bicycles up to 1 m off the sidewalk's line).
    """
    L = ctx.lanes
    cls = "bicycle" if kind == "vehicle.bicycle" else "motorcycle"
    size = object_size(rng, cls)
    if ridden:
        size = (size[0], size[1], round(max(size[2], 1.55) + rng.uniform(0.1, 0.25), 3))
        lane = str(rng.choice(["M_edge_r", "M_edge_l"]) if cls == "bicycle" else
                   rng.choice(["M_fwd", "M_bwd", "C_fwd", "C_bwd"]))
        v = rng.uniform(3.0, 6.0) if cls == "bicycle" else rng.uniform(7.0, 12.0)
        t_at = rng.uniform(0.0, ctx.duration)
        s = pick_s_near(L[lane], ctx.placer.lidar_xy[np.searchsorted(ctx.times, t_at):][:1], 25.0, rng)
        if s is None:
            return None
        return [ctx.mover(lane, kind, size, SpeedProfile.constant(v), s, t_at, rider=True,
                          refl=rng.uniform(20, 60))]
    lane = str(rng.choice(["M_walk_r", "M_walk_l"]) if cls == "bicycle" else
               rng.choice(["M_park_r", "M_park_l"]))
    s = pick_s_near(L[lane], ctx.start_xy, 25.0, rng)
    if s is None:
        return None
    off = float(rng.uniform(-1.0, 1.0)) if cls == "bicycle" else 0.0
    return [ctx.static_on(lane, s, kind, (size[0], size[1], round(min(size[2], 1.2), 3)),
                          heading_offset=float(rng.choice([0.0, math.pi / 2, math.pi]) + rng.normal(0, 0.1)),
                          lateral=off, refl=rng.uniform(20, 60))]
