"""The synthetic world generator: one scene's world from its random generator (pure, no I/O).

:func:`generate_world` draws, in a fixed order from one generator: the roads
(:mod:`~nusc_flowgt.synthetic.roads`), the ground slope, the ego's drive
(:mod:`~nusc_flowgt.synthetic.ego`), the static structures (:mod:`~nusc_flowgt.synthetic.structures`),
then the agents family by family in order of priority (:mod:`~nusc_flowgt.synthetic.construction`,
:mod:`~nusc_flowgt.synthetic.pedestrians`, :mod:`~nusc_flowgt.synthetic.cyclists`,
:mod:`~nusc_flowgt.synthetic.vehicles`, placed by :mod:`~nusc_flowgt.synthetic.placement`), and
last the world pose; the objects without a detection class come from a second generator
(:mod:`~nusc_flowgt.synthetic.ignore_objects`).

The world description and its exact states are :mod:`nusc_flowgt.synthetic.state` (frames, box
convention) and :mod:`nusc_flowgt.synthetic.paths`; their names, :func:`bev_overlap` and the
speed ranges of the ``ignore`` objects are importable from here too.
"""
from __future__ import annotations

import math

import numpy as np

from nusc_flowgt._types import NDArrayF64
from nusc_flowgt.synthetic.construction import place_construction_zone
from nusc_flowgt.synthetic.cyclists import cyclist
from nusc_flowgt.synthetic.ego import ego_drive
from nusc_flowgt.synthetic.ignore_objects import ANIMAL_SPEED, EMERGENCY_SPEED, STROLLER_SPEED, place_ignore_objects
from nusc_flowgt.synthetic.paths import Path, SpeedProfile
from nusc_flowgt.synthetic.pedestrians import near_pedestrian, pedestrian, sidewalk_bin
from nusc_flowgt.synthetic.placement import Placement, Placer, bev_overlap
from nusc_flowgt.synthetic.roads import road_layout
from nusc_flowgt.synthetic.state import (
    BIKE_OFFSET, EGO_CENTER_AHEAD, EGO_SIZE, LANE_OFFSET, PARKING_OFFSET, ROAD_HALF_WIDTH, SIDEWALK_OFFSET,
    SIDEWALK_WIDTH, STATIC_BUILDING, STATIC_POLE, STATIC_WALL, STOP_LINE, Agent, ObjectStates, SceneWorld,
    ego_poses_global, ego_poses_local, ground_height, ground_plane_global, object_states, road_polygons_global,
    static_boxes_global, wrap_angle,
)
from nusc_flowgt.synthetic.structures import static_structures
from nusc_flowgt.synthetic.vehicles import fast_large_vehicle, follower, lead_car, parked_vehicle, traffic, turner

__all__ = [
    "ANIMAL_SPEED", "BIKE_OFFSET", "EGO_CENTER_AHEAD", "EGO_SIZE", "EMERGENCY_SPEED", "LANE_OFFSET",
    "PARKING_OFFSET", "ROAD_HALF_WIDTH", "SIDEWALK_OFFSET", "SIDEWALK_WIDTH", "STATIC_BUILDING", "STATIC_POLE",
    "STATIC_WALL", "STOP_LINE", "STROLLER_SPEED", "Agent", "ObjectStates", "Path", "SceneWorld", "SpeedProfile",
    "bev_overlap", "ego_poses_global", "ego_poses_local", "generate_world", "ground_height", "ground_plane_global",
    "object_states", "road_polygons_global", "static_boxes_global", "wrap_angle",
]


def generate_world(rng: np.random.Generator, duration: float, kf_times: NDArrayF64,
                   anchor_xy: tuple[float, float], rng_ignore: np.random.Generator | None = None) -> SceneWorld:
    """Generate one scene's world.

    Layout: a main road (straight, a curve of 45-90 m radius, straight) into a 4-way intersection
    with a straight cross road; buildings, low walls and poles along both; ground with a slope of up
    to 2 %. The ego cruises, brakes to the stop line, waits and pulls away (turning left or right, or
    straight on). Agents are placed in order of priority, each rejected if it would overlap the ego,
    a structure or an earlier agent at any time (0.1 s steps) or is never seen near the ego at a
    keyframe: a construction zone (vehicle, barriers, cones, worker) just ahead; pedestrians;
    cyclists; a parked truck and trailer; fast (10-15 m/s) bus and truck with trailer; then, scaled
    by the road length the scene sees, parked cars, a lead car accelerating away, a follower that
    brakes behind the ego, turning cars (constant turn rate), oncoming and crossing traffic (some
    stop and go), walking/wandering/standing/crossing pedestrians, cyclists and bins; last, with
    ``rng_ignore``, a few objects without a detection class
    (:func:`~nusc_flowgt.synthetic.ignore_objects.place_ignore_objects`).

    Args:
        rng: the scene's random generator (the only source of randomness besides ``rng_ignore``).
        duration: scene length in seconds (the ego schedule scales with it).
        kf_times: ``(K,)`` keyframe times in seconds from the scene start (agents are placed so
            that they are seen at keyframes).
        anchor_xy: the global position of the ego at mid-scene (it fixes ``world_xy``).
        rng_ignore: the generator of the objects without a detection class (None: none are placed).
            Their own stream: every other object, the roads and the world pose are the same with or
            without them.

    Returns:
        The :class:`SceneWorld`.
    """
    lanes = road_layout(rng)
    slope = (float(rng.uniform(-0.02, 0.02)), float(rng.uniform(-0.02, 0.02)))
    ego = ego_drive(rng, lanes, duration)

    times = np.arange(0.0, duration + 1e-9, 0.1)
    ue, _ = ego.profile.at(times)
    ego_xy = ego.path.xy(ego.s0 + ue)
    mid = ego_xy[len(times) // 2]
    # z = 0 under the ego at mid-scene
    ground = (slope[0], slope[1], float(-(slope[0] * mid[0] + slope[1] * mid[1])))

    static_boxes, static_kind, static_refl = static_structures(rng, lanes, ego_xy, ground)
    static_fp = static_boxes[:, [0, 1, 3, 4, 6]] if len(static_boxes) else np.zeros((0, 5))
    placer = Placer(times, np.asarray(kf_times, np.float64), ego.path, ego.s0, ego.profile, static_fp)
    ctx = Placement(lanes, ego, placer, duration)
    features = _place_priority_agents(rng, ctx)
    features += _place_scaled_agents(rng, ctx, float(ue[-1] - ue[0]))
    n_ped = sum(ag.category.startswith("human") for ag in placer.agents)
    if rng_ignore is not None:
        place_ignore_objects(rng_ignore, ctx)

    desc = [f"Synthetic town, {ego.turn} turn at intersection" if ego.turn != "straight"
            else "Synthetic town, straight through intersection",
            "ego brakes and waits", f"{n_ped} peds"] + features + ["parked cars", "cross traffic"]
    world_yaw, world_xy = _world_pose(rng, placer.ego_xy[len(times) // 2], anchor_xy)
    return SceneWorld(world_yaw=world_yaw, world_xy=world_xy, ground=ground,
                      roads=lanes.road_surfaces(), static_boxes=static_boxes, static_kind=static_kind,
                      static_reflectivity=static_refl, ego_path=ego.path, ego_s0=float(ego.s0),
                      ego_profile=ego.profile, agents=tuple(placer.agents), description=", ".join(desc))


def _place_priority_agents(rng: np.random.Generator, ctx: Placement) -> list[str]:
    """The agents every scene should have, near the ego: the construction zone, a walking and a
    standing pedestrian, a bicycle and a motorcycle (ridden, else standing), a parked truck and
    trailer, then the fast pass of a bus (else a bus waiting at a stop) and of a truck with a
    trailer (else without).

    Returns:
        The description's features of what was placed (``"construction zone"``, ``"fast bus"``,
        ``"truck with trailer"``).
    """
    features: list[str] = []
    if place_construction_zone(rng, ctx):
        features.append("construction zone")
    ctx.attempt(lambda: near_pedestrian(rng, ctx, True), 40, 30.0, 2, 0.1)
    ctx.attempt(lambda: near_pedestrian(rng, ctx, False), 40, 30.0, 2, 0.1)
    if not ctx.attempt(lambda: cyclist(rng, ctx, "vehicle.bicycle", True), 40, 32.0, 2, 0.1):
        ctx.attempt(lambda: cyclist(rng, ctx, "vehicle.bicycle", False), 40, 32.0, 2, 0.1)
    if not ctx.attempt(lambda: cyclist(rng, ctx, "vehicle.motorcycle", rng.random() < 0.5), 40, 32.0, 2, 0.1):
        ctx.attempt(lambda: cyclist(rng, ctx, "vehicle.motorcycle", False), 40, 32.0, 2, 0.1)
    start = ctx.start_xy
    ctx.attempt(lambda: parked_vehicle(rng, ctx, "truck", "vehicle.truck", start, 30.0), 40, 40.0, 2, 0.15)
    ctx.attempt(lambda: parked_vehicle(rng, ctx, "trailer", "vehicle.trailer", start, 35.0), 40, 42.0, 2, 0.15)

    # fast large vehicles passing the ego (strong shadow effect): a bus and a truck with a trailer
    if ctx.attempt(lambda: fast_large_vehicle(rng, ctx, "bus"), 60, 45.0, 2, 0.1):
        features.append("fast bus")
    else:   # a bus waiting at a stop by the curb
        ctx.attempt(lambda: parked_vehicle(rng, ctx, "bus", "vehicle.bus.rigid", start, 35.0, waiting=True),
                    40, 45.0, 2, 0.1)
    if ctx.attempt(lambda: fast_large_vehicle(rng, ctx, "truck"), 60, 45.0, 2, 0.1):
        features.append("truck with trailer")
    else:
        ctx.attempt(lambda: fast_large_vehicle(rng, ctx, "truck", trailer=False), 40, 45.0, 2, 0.1)
    return features


def _place_scaled_agents(rng: np.random.Generator, ctx: Placement, route_len: float) -> list[str]:
    """The rest, their numbers scaled by how much road the scene sees (``route_len``: the ego's
    distance driven, m): parked cars (and maybe a truck), a lead car, a follower, turning cars,
    oncoming and crossing traffic, pedestrians, cyclists and bins.

    Returns:
        The description's features of what was placed (``"following a car"``, ``"turning car"``).
    """
    features: list[str] = []
    scale = float(np.clip((route_len + 80.0) / 200.0, 0.4, 1.0))

    def n(k: float) -> int:
        return max(1, int(round(k * scale * rng.uniform(0.8, 1.2))))

    kf_xy = ctx.kf_xy
    for _ in range(n(16)):
        ctx.attempt(lambda: parked_vehicle(rng, ctx, "car", "vehicle.car", kf_xy, 55.0), 6, 60.0, 1, 0.2)
    if rng.random() < 0.5:
        ctx.attempt(lambda: parked_vehicle(rng, ctx, "truck", "vehicle.truck", kf_xy, 55.0), 6, 60.0, 1, 0.15)
    if ctx.attempt(lambda: lead_car(rng, ctx), 10, 60.0, 1, 0.25):
        features.append("following a car")
    ctx.attempt(lambda: follower(rng, ctx), 5, 60.0, 1, 0.25)
    if ctx.attempt(lambda: turner(rng, ctx), 20, 60.0, 1, 0.25):
        features.append("turning car")
    for _ in range(n(1)):
        ctx.attempt(lambda: turner(rng, ctx), 8, 60.0, 1, 0.25)
    for _ in range(n(4)):
        ctx.attempt(lambda: traffic(rng, ctx, ["M_bwd"]), 8, 60.0, 1, 0.25)
    for _ in range(n(5)):
        ctx.attempt(lambda: traffic(rng, ctx, ["C_fwd", "C_bwd"]), 8, 60.0, 1, 0.25)
    for _ in range(n(12)):
        ctx.attempt(lambda: pedestrian(rng, ctx), 6, 45.0, 1, 0.1)
    for _ in range(n(2)):
        ctx.attempt(lambda: cyclist(rng, ctx, str(rng.choice(["vehicle.bicycle", "vehicle.motorcycle"])),
                                    rng.random() < 0.7), 6, 45.0, 1, 0.2)
    for _ in range(n(3)):
        ctx.attempt(lambda: sidewalk_bin(rng, ctx), 6, 45.0, 1, 0.1)
    return features


def _world_pose(rng: np.random.Generator, mid_xy: NDArrayF64,
                anchor_xy: tuple[float, float]) -> tuple[float, tuple[float, float]]:
    """``(world_yaw, world_xy)`` of ``global_T_local``: a random yaw, and the translation that puts
    ``mid_xy`` (``(2,)``, the ego in L at mid-scene) at the global ``anchor_xy``."""
    world_yaw = float(rng.uniform(-math.pi, math.pi))
    cw, sw = math.cos(world_yaw), math.sin(world_yaw)
    return world_yaw, (float(anchor_xy[0] - (cw * mid_xy[0] - sw * mid_xy[1])),
                       float(anchor_xy[1] - (sw * mid_xy[0] + cw * mid_xy[1])))
