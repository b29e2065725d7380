"""Objects of a synthetic scene whose category has no detection class (class ``ignore``).

An emergency vehicle, a stroller, an animal and a bicycle rack, drawn from their own generator
(the ``ignore-objects`` stream) after every other agent, so the rest of the scene is the same
with or without them. Geometry in the scene's local frame ``L``.
"""
from __future__ import annotations

import math
from typing import Final

import numpy as np

from nusc_flowgt.synthetic.paths import SpeedProfile
from nusc_flowgt.synthetic.pedestrians import wander_path
from nusc_flowgt.synthetic.placement import Placement, object_size, pick_s_near
from nusc_flowgt.synthetic.state import Agent

#: Speed ranges (m/s) of the moving objects without a detection class.
EMERGENCY_SPEED: Final[tuple[float, float]] = (13.0, 17.0)
STROLLER_SPEED: Final[tuple[float, float]] = (1.3, 1.6)
ANIMAL_SPEED: Final[tuple[float, float]] = (1.5, 2.5)


def place_ignore_objects(rng: np.random.Generator, ctx: Placement) -> None:
    """At most one each of four objects whose category has no detection class (class ``ignore``):

    * an ambulance or a police car driving fast (:data:`EMERGENCY_SPEED`) on a travel lane, passing
      the ego: dynamic, a strong shadow effect;
    * a stroller pushed along a sidewalk (:data:`STROLLER_SPEED`): moving over 0.5 m in a 0.45 s
      window, so dynamic by the default threshold;
    * an animal (a dog) wandering on a sidewalk (:data:`ANIMAL_SPEED`);
    * a bicycle rack on a sidewalk, static.

    Each goes through the same placement as every other agent (no overlap with the ego, structures
    or earlier agents at any time, seen near the ego at a keyframe); one that does not fit is left out.

    Args:
        rng: their own generator (consumed only here).
        ctx: the scene being populated (every other agent already placed).
    """
    lanes = ctx.lanes

    def emergency() -> list[Agent] | None:
        lane = str(rng.choice(["M_bwd", "C_fwd", "C_bwd"], p=[0.6, 0.2, 0.2]))
        v = rng.uniform(*EMERGENCY_SPEED)
        t_meet = rng.uniform(0.2, 0.8) * ctx.duration
        i = int(np.searchsorted(ctx.times, t_meet))
        s = pick_s_near(lanes[lane], ctx.placer.lidar_xy[i:i + 1], 20.0, rng)
        if s is None:
            return None
        kind = "ambulance" if rng.random() < 0.5 else "police"
        return [ctx.mover(lane, f"vehicle.emergency.{kind}", object_size(rng, kind), SpeedProfile.constant(v),
                          s, t_meet, refl=rng.uniform(40, 90))]

    def sidewalk() -> tuple[str, float] | None:
        lane = str(rng.choice(["M_walk_r", "M_walk_l", "C_walk_r", "C_walk_l"]))
        s = pick_s_near(lanes[lane], ctx.kf_xy, 35.0, rng)
        return None if s is None else (lane, s)

    def stroller() -> list[Agent] | None:
        at = sidewalk()
        if at is None:
            return None
        lane, s = at
        base = lanes[lane] if rng.random() < 0.5 else lanes[lane].reversed()
        sb = s if base is lanes[lane] else lanes[lane].length - s
        return [ctx.mover(lane, "human.pedestrian.stroller", object_size(rng, "stroller", 0.04),
                          SpeedProfile.constant(rng.uniform(*STROLLER_SPEED)), sb, 0.0, refl=rng.uniform(15, 40),
                          path=base)]

    def animal() -> list[Agent] | None:
        at = sidewalk()
        if at is None:
            return None
        lane, s = at
        x, y, th, _ = lanes[lane].pose(s)
        th2 = float(th) + (math.pi if rng.random() < 0.5 else 0.0)
        return [Agent("animal", object_size(rng, "animal", 0.1), wander_path(rng, float(x), float(y), th2, 4),
                      0.0, SpeedProfile.constant(rng.uniform(*ANIMAL_SPEED)), reflectivity=rng.uniform(10, 30))]

    def bicycle_rack() -> list[Agent] | None:
        at = sidewalk()
        if at is None:
            return None
        lane, s = at
        return [ctx.static_on(lane, s, "static_object.bicycle_rack", object_size(rng, "bicycle_rack", 0.05),
                              lateral=float(rng.choice([-1.3, 1.3])), refl=rng.uniform(60, 120))]

    ctx.attempt(emergency, 80, 45.0, 2, 0.2)
    ctx.attempt(stroller, 20, 40.0, 2, 0.1)
    ctx.attempt(animal, 20, 40.0, 1, 0.1)
    ctx.attempt(bicycle_rack, 20, 40.0, 1, 0.1)
