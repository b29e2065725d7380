"""Pedestrians of a synthetic scene, and the other small things on the sidewalks (bins).

Pedestrians walk along a sidewalk, wander (frequent heading changes), stand, stop and go, or
cross the road; construction workers are placed with their zone
(:mod:`~nusc_flowgt.synthetic.construction`). Each builder returns a candidate group for
:meth:`~nusc_flowgt.synthetic.placement.Placement.attempt` (None: no room found) and draws from
the generator it is given, in a fixed order. Geometry in the scene's local frame ``L``.
"""
from __future__ import annotations

import math

import numpy as np

from nusc_flowgt.synthetic.paths import Path, SpeedProfile
from nusc_flowgt.synthetic.placement import Placement, Size, object_size, pick_s_near
from nusc_flowgt.synthetic.state import SIDEWALK_OFFSET, Agent


def ped_category(rng: np.random.Generator, worker: bool = False) -> tuple[str, Size]:
    """A pedestrian's category and size: a construction worker if ``worker``, else 10 % children
    (three-quarter width and length, 72 % height), 3 % police officers, the rest adults.

    Draws one ``rng.random()`` (not for a worker), then the size.
    """
    if worker:
        return "human.pedestrian.construction_worker", object_size(rng, "pedestrian")
    r = rng.random()
    if r < 0.1:
        w, l_, h = object_size(rng, "pedestrian")
        return "human.pedestrian.child", (round(w * 0.75, 3), round(l_ * 0.75, 3), round(h * 0.72, 3))
    if r < 0.13:
        return "human.pedestrian.police_officer", object_size(rng, "pedestrian")
    return "human.pedestrian.adult", object_size(rng, "pedestrian")


def wander_path(rng: np.random.Generator, x: float, y: float, th: float, n_turns: int) -> Path:
    """A walking path from ``(x, y)`` heading ``th`` (L): straight stretches joined by ``n_turns``
    tight turns of 20-70 degrees (0.4-1.2 m radius), alternating left and right."""
    lengths: list[float] = [rng.uniform(1.5, 5.0)]
    curvs: list[float] = [0.0]
    sign = 1.0 if rng.random() < 0.5 else -1.0
    for _ in range(n_turns):
        r = rng.uniform(0.4, 1.2)
        ang = rng.uniform(math.radians(20), math.radians(70))
        lengths += [r * ang, rng.uniform(1.0, 4.0)]
        curvs += [sign / r, 0.0]
        sign = -sign
    return Path(x, y, th, tuple(lengths), tuple(curvs))


def near_pedestrian(rng: np.random.Generator, ctx: Placement, moving: bool) -> list[Agent] | None:
    """A pedestrian on a main-road sidewalk within 22 m of the ego's start: walking (half of them
    wandering) at 1.0-1.6 m/s if ``moving``, else standing."""
    L = ctx.lanes
    lane = "M_walk_r" if rng.random() < 0.5 else "M_walk_l"
    s = pick_s_near(L[lane], ctx.start_xy, 22.0, rng)
    if s is None:
        return None
    cat, size = ped_category(rng)
    if moving:
        prof = SpeedProfile.constant(rng.uniform(1.0, 1.6))
        if rng.random() < 0.5:
            x, y, th, _ = L[lane].pose(s)
            return [Agent(cat, size, wander_path(rng, float(x), float(y),
                                                 float(th) + rng.uniform(-0.3, 0.3), 5), 0.0, prof,
                          reflectivity=rng.uniform(15, 40))]
        return [ctx.mover(lane, cat, size, prof, s, 0.0, refl=rng.uniform(15, 40))]
    return [ctx.static_on(lane, s, cat, size, heading_offset=rng.uniform(-math.pi, math.pi),
                          refl=rng.uniform(15, 40), lateral=rng.uniform(-1.0, 1.0))]


def pedestrian(rng: np.random.Generator, ctx: Placement) -> list[Agent] | None:
    """A pedestrian on a sidewalk (70 % the main road's) within 40 m of a keyframe position.

    25 % stand, 20 % wander, 20 % stop and go; of the next 20 %, those facing the sidewalk's
    direction cross the road (a 90-degree turn onto the carriageway, near the intersection or
    where they are, and a turn back on the far side); the rest walk along at 1.0-1.6 m/s.
    """
    L, SI, duration = ctx.lanes, ctx.s_int, ctx.duration
    road = "M" if rng.random() < 0.7 else "C"
    lane = f"{road}_walk_{'r' if rng.random() < 0.5 else 'l'}"
    s = pick_s_near(L[lane], ctx.kf_xy, 40.0, rng)
    if s is None:
        return None
    cat, size = ped_category(rng)
    r = rng.random()
    refl = rng.uniform(15, 40)
    pose_x, pose_y, pose_th, _ = L[lane].pose(s)
    x, y, th = float(pose_x), float(pose_y), float(pose_th)
    if r < 0.25:   # standing
        return [ctx.static_on(lane, s, cat, size, heading_offset=rng.uniform(-math.pi, math.pi), refl=refl,
                              lateral=rng.uniform(-1.2, 1.2))]
    if r < 0.45:   # wandering: frequent heading changes
        th2 = th + (math.pi if rng.random() < 0.5 else 0.0)
        return [Agent(cat, size, wander_path(rng, x, y, th2, 6), 0.0,
                      SpeedProfile.constant(rng.uniform(0.8, 1.5)), reflectivity=refl)]
    base = L[lane] if rng.random() < 0.5 else L[lane].reversed()
    sb = s if base is L[lane] else L[lane].length - s
    v = rng.uniform(1.0, 1.6)
    if r < 0.65:   # stop and go
        prof = SpeedProfile(v, (rng.uniform(0.1, 0.6) * duration, v / 1.5, rng.uniform(1.0, 3.0), v / 1.0),
                            (0.0, -1.5, 0.0, 1.0))
        return [ctx.mover(lane, cat, size, prof, sb, 0.0, refl=refl, path=base)]
    if r < 0.85 and base is L[lane]:   # cross the road: turn 90 degrees left, cross, turn back
        rr = rng.uniform(0.5, 1.0)
        s_corner = SI[lane] - rng.uniform(9.0, 10.5) if rng.random() < 0.6 else sb
        if s_corner - rr <= 0:
            return None
        width = 2 * SIDEWALK_OFFSET
        path = base.truncated(s_corner - rr).extended(
            [rr * math.pi / 2, width - 2 * rr, rr * math.pi / 2, 40.0], [1 / rr, 0.0, -1 / rr, 0.0])
        s_mid = s_corner - rr + rr * math.pi / 2 + (width - 2 * rr) / 2
        prof = SpeedProfile.constant(v)
        return [ctx.mover(lane, cat, size, prof, s_mid, rng.uniform(0.0, duration), refl=refl, path=path)]
    return [ctx.mover(lane, cat, size, SpeedProfile.constant(v), sb, 0.0, refl=refl, path=base)]


def sidewalk_bin(rng: np.random.Generator, ctx: Placement) -> list[Agent] | None:
    """A bin (``movable_object.pushable_pullable``) at a sidewalk's edge within 40 m of a keyframe position."""
    lane = str(rng.choice(["M_walk_r", "M_walk_l", "C_walk_r", "C_walk_l"]))
    s = pick_s_near(ctx.lanes[lane], ctx.kf_xy, 40.0, rng)
    if s is None:
        return None
    return [ctx.static_on(lane, s, "movable_object.pushable_pullable", object_size(rng, "pushable_pullable"),
                          heading_offset=rng.uniform(-math.pi, math.pi), lateral=rng.choice([-1.2, 1.2]),
                          refl=rng.uniform(20, 50))]
