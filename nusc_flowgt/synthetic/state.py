"""The synthetic world's description and its exact states (pure, no I/O).

A :class:`SceneWorld` holds the layout (roads, ground plane, static structures), the ego's
path and speed profile and the :class:`Agent` objects, all in the scene's local frame; the
functions here turn it into global-frame ego poses, object states and boxes at any times.
Every moving thing follows a :class:`~nusc_flowgt.synthetic.paths.Path` with a
:class:`~nusc_flowgt.synthetic.paths.SpeedProfile`, so its pose, velocity and yaw rate are
known exactly. Frames:

* ``L``: the scene's local frame, in which the layout is generated (main road starts along +x).
* ``global``: ``global = global_T_local @ L``, a rotation about z plus a translation in the plane
  (``z`` is unchanged), so yaws add ``world_yaw`` and the ground stays a plane.

Boxes are ``(x, y, z, w, l, h, yaw)``: center, nuScenes size (``w`` along the box's y axis, ``l``
along its x axis) and heading about +z. Objects stand on the ground: ``z = ground(x, y) + h / 2``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nusc_flowgt._types import NDArrayF64, NDArrayFloat, NDArrayU8
from nusc_flowgt.geometry import make_transform
from nusc_flowgt.synthetic.paths import Path, SpeedProfile

#: Ego vehicle box ``(w, l, h)`` and the offset of its center ahead of the ego origin (rear axle).
EGO_SIZE: tuple[float, float, float] = (1.73, 4.08, 1.56)
EGO_CENTER_AHEAD: float = 1.39
#: Road cross-section (metres from a road's centerline, + left): travel lanes, cycle lanes, parking
#: lanes, then sidewalks (walking line at SIDEWALK_OFFSET) up to ROAD_HALF_WIDTH + SIDEWALK_WIDTH.
LANE_OFFSET: float = 1.75
BIKE_OFFSET: float = 3.9
PARKING_OFFSET: float = 5.6
ROAD_HALF_WIDTH: float = 6.9
SIDEWALK_OFFSET: float = 8.3
SIDEWALK_WIDTH: float = 3.0
#: Distance of the stop line before the intersection center, along the incoming lane.
STOP_LINE: float = 9.5

#: Static structure kinds (``static_kind`` codes).
STATIC_BUILDING, STATIC_WALL, STATIC_POLE = 1, 2, 3


@dataclass(frozen=True)
class Agent:
    """One annotated object: a box moving along a path.

    Attributes:
        category: nuScenes category name, e.g. ``"vehicle.car"``.
        size: ``(w, l, h)`` metres.
        path, s0, profile: the object is at ``path.pose(s0 + profile.at(t)[0])`` at time ``t``.
        heading_offset: box yaw relative to the path heading (radians; e.g. barriers along a lane).
        parked: a vehicle parked for the whole scene (attribute ``vehicle.parked``).
        rider: a bicycle/motorcycle with a rider (``cycle.with_rider``).
        reflectivity: LiDAR intensity scale of its surface (0-255 scale).
    """

    category: str
    size: tuple[float, float, float]
    path: Path
    s0: float
    profile: SpeedProfile
    heading_offset: float = 0.0
    parked: bool = False
    rider: bool = False
    reflectivity: float = 30.0


@dataclass(frozen=True)
class SceneWorld:
    """A generated scene. Geometry in L; :func:`to_global` gives global-frame quantities.

    Attributes:
        world_yaw, world_xy: ``global_T_local`` = rotation by ``world_yaw`` about z, then
            translation by ``(world_xy, 0)``.
        ground: ``(a, b, c)``: the ground is ``z = a x + b y + c`` in L.
        roads: ``(centerline, half_width)`` of each road (drivable surface plus sidewalks).
        static_boxes: ``(S, 7)`` boxes of buildings, walls and poles in L.
        static_kind: ``(S,)`` uint8 ``STATIC_*`` codes.
        static_reflectivity: ``(S,)`` float64 intensity scale.
        ego_path, ego_s0, ego_profile: the ego origin (rear axle, on the ground) follows the path.
        agents: the objects.
        description: a nuScenes-style scene description.
    """

    world_yaw: float
    world_xy: tuple[float, float]
    ground: tuple[float, float, float]
    roads: tuple[tuple[Path, float], ...]
    static_boxes: NDArrayF64
    static_kind: NDArrayU8
    static_reflectivity: NDArrayF64
    ego_path: Path
    ego_s0: float
    ego_profile: SpeedProfile
    agents: tuple[Agent, ...]
    description: str

    @property
    def global_T_local(self) -> NDArrayF64:
        """``(4, 4)`` transform from L to the global frame."""
        c, s = math.cos(self.world_yaw), math.sin(self.world_yaw)
        return make_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
                              np.array([self.world_xy[0], self.world_xy[1], 0.0]))


@dataclass(frozen=True)
class ObjectStates:
    """Exact object states at ``T`` times for ``M`` agents, in the global frame.

    Attributes:
        center: ``(T, M, 3)`` box centers (m).
        yaw: ``(T, M)`` box headings (rad, in ``(-pi, pi]``).
        velocity: ``(T, M, 3)`` center velocities (m/s).
        yaw_rate: ``(T, M)`` heading rates (rad/s).
        speed: ``(T, M)`` speed along the path (m/s, >= 0).
        size: ``(M, 3)`` ``(w, l, h)``.
    """

    center: NDArrayF64
    yaw: NDArrayF64
    velocity: NDArrayF64
    yaw_rate: NDArrayF64
    speed: NDArrayF64
    size: NDArrayF64

    def boxes(self, i: int) -> NDArrayF64:
        """``(M, 7)`` boxes ``(x, y, z, w, l, h, yaw)`` at time index ``i``."""
        return np.concatenate([self.center[i], self.size, self.yaw[i][:, None]], axis=1)


def wrap_angle(a: NDArrayFloat | float) -> NDArrayF64:
    """Angles wrapped to ``(-pi, pi]``."""
    a = np.asarray(a, dtype=np.float64)
    result: NDArrayF64 = np.pi - np.mod(np.pi - a, 2 * np.pi)
    return result


def ground_height(world: SceneWorld, x: NDArrayFloat, y: NDArrayFloat) -> NDArrayF64:
    """Ground height ``z`` at L positions ``x, y`` (same shapes)."""
    a, b, c = world.ground
    return a * np.asarray(x, dtype=np.float64) + b * np.asarray(y, dtype=np.float64) + c


def ground_plane_global(world: SceneWorld) -> NDArrayF64:
    """The ground plane in the global frame: ``(4,)`` ``(nx, ny, nz, c)`` with unit normal, ``n . p = c``."""
    a, b, c = world.ground
    n_l = np.array([-a, -b, 1.0]) / math.sqrt(a * a + b * b + 1.0)
    g = world.global_T_local
    n_g = g[:3, :3] @ n_l
    p_g = g[:3, :3] @ np.array([0.0, 0.0, c]) + g[:3, 3]
    return np.concatenate([n_g, [float(n_g @ p_g)]])


def ego_poses_local(world: SceneWorld, times: NDArrayFloat) -> NDArrayF64:
    """``(T, 4, 4)`` ``local_T_ego``: origin on the ground at the rear axle, z along the ground normal."""
    u, _ = world.ego_profile.at(times)
    x, y, th, _ = world.ego_path.pose(world.ego_s0 + u)
    a, b, _ = world.ground
    up = np.array([-a, -b, 1.0]) / math.sqrt(a * a + b * b + 1.0)
    f3 = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], axis=1)
    fwd = f3 - (f3 @ up)[:, None] * up[None]
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    left = np.cross(np.broadcast_to(up, fwd.shape), fwd)
    rot = np.stack([fwd, left, np.broadcast_to(up, fwd.shape)], axis=2)
    return make_transform(rot, np.stack([x, y, ground_height(world, x, y)], axis=1))


def ego_poses_global(world: SceneWorld, times: NDArrayFloat) -> NDArrayF64:
    """``(T, 4, 4)`` ``global_T_ego`` at ``times`` (seconds)."""
    return world.global_T_local[None] @ ego_poses_local(world, times)


def object_states(world: SceneWorld, times: NDArrayFloat) -> ObjectStates:
    """Exact states of all agents at ``times`` (``(T,)`` seconds), in the global frame."""
    times = np.asarray(times, dtype=np.float64)
    n_t, n_m = len(times), len(world.agents)
    center = np.zeros((n_t, n_m, 3))
    yaw = np.zeros((n_t, n_m))
    vel = np.zeros((n_t, n_m, 3))
    yaw_rate = np.zeros((n_t, n_m))
    speed = np.zeros((n_t, n_m))
    size = np.array([ag.size for ag in world.agents], dtype=np.float64).reshape(n_m, 3)
    a, b, _ = world.ground
    cw, sw = math.cos(world.world_yaw), math.sin(world.world_yaw)
    for j, ag in enumerate(world.agents):
        u, v = ag.profile.at(times)
        x, y, th, k = ag.path.pose(ag.s0 + u)
        vx, vy = v * np.cos(th), v * np.sin(th)
        z = ground_height(world, x, y) + ag.size[2] / 2.0
        center[:, j, 0] = cw * x - sw * y + world.world_xy[0]
        center[:, j, 1] = sw * x + cw * y + world.world_xy[1]
        center[:, j, 2] = z
        vel[:, j, 0] = cw * vx - sw * vy
        vel[:, j, 1] = sw * vx + cw * vy
        vel[:, j, 2] = a * vx + b * vy
        yaw[:, j] = wrap_angle(th + ag.heading_offset + world.world_yaw)
        yaw_rate[:, j] = k * v
        speed[:, j] = v
    return ObjectStates(center=center, yaw=yaw, velocity=vel, yaw_rate=yaw_rate, speed=speed, size=size)


def static_boxes_global(world: SceneWorld) -> NDArrayF64:
    """``(S, 7)`` static boxes in the global frame."""
    b = world.static_boxes.copy()
    cw, sw = math.cos(world.world_yaw), math.sin(world.world_yaw)
    x, y = b[:, 0].copy(), b[:, 1].copy()
    b[:, 0] = cw * x - sw * y + world.world_xy[0]
    b[:, 1] = sw * x + cw * y + world.world_xy[1]
    b[:, 6] = wrap_angle(b[:, 6] + world.world_yaw)
    return b


def road_polygons_global(world: SceneWorld, step: float = 2.0) -> list[NDArrayF64]:
    """Each road's surface (drivable area and sidewalks) as a ``(K, 2)`` global polygon."""
    g = world.global_T_local
    polys = []
    for path, half in world.roads:
        s = np.linspace(0.0, path.length, max(2, int(path.length / step) + 1))
        x, y, th, _ = path.pose(s)
        nx, ny = -np.sin(th), np.cos(th)
        left = np.stack([x + half * nx, y + half * ny], 1)
        right = np.stack([x - half * nx, y - half * ny], 1)
        poly = np.concatenate([left, right[::-1]], 0)
        polys.append(poly @ g[:2, :2].T + g[:2, 3])
    return polys
