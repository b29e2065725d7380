"""The synthetic world: roads, sloped ground, static structures, the ego and agents (pure, no I/O).

Every moving thing follows a :class:`Path` (straight lines and circular arcs, exact in closed form)
with a :class:`SpeedProfile` (piecewise-constant acceleration), so its pose, velocity and yaw rate
are known exactly at any time. Frames:

* ``L``: the scene's local frame, in which the layout is generated (main road starts along +x).
* ``global``: ``global = global_T_local @ L``, a rotation about z plus a translation in the plane
  (``z`` is unchanged), so yaws add ``world_yaw`` and the ground stays a plane.

Boxes are ``(x, y, z, w, l, h, yaw)``: center, nuScenes size (``w`` along the box's y axis, ``l``
along its x axis) and heading about +z. Objects stand on the ground: ``z = ground(x, y) + h / 2``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Final, Sequence

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF64, NDArrayFloat, NDArrayU8
from nusc_flowgt.geometry import box_corners_bev, make_transform
from nusc_flowgt.synthetic.catalog import MEAN_SIZE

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


# ----------------------------------------------------------------------------------------------
# Paths and speed profiles
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Path:
    """A planar curve of straight lines and circular arcs, parameterised by arclength ``s``.

    Beyond its ends (``s < 0`` or ``s > length``) it continues as a straight line along the end
    headings, so any ``s`` has a pose.

    Attributes:
        x0, y0, theta0: start pose in L (metres, radians).
        lengths: segment arclengths (metres, > 0).
        curvatures: segment curvatures (1/m; 0 for a line, > 0 turns left).
    """

    x0: float
    y0: float
    theta0: float
    lengths: tuple[float, ...]
    curvatures: tuple[float, ...]
    _cum: NDArrayF64 = field(init=False, repr=False, compare=False)
    _starts: NDArrayF64 = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.lengths) != len(self.curvatures) or not self.lengths:
            raise ValueError("a Path needs one curvature per segment and at least one segment")
        if min(self.lengths) <= 0:
            raise ValueError(f"segment lengths must be positive, got {self.lengths}")
        starts = np.empty((len(self.lengths) + 1, 3), dtype=np.float64)
        starts[0] = (self.x0, self.y0, self.theta0)
        for i, (ln, k) in enumerate(zip(self.lengths, self.curvatures)):
            starts[i + 1] = _advance(starts[i], ln, k)
        object.__setattr__(self, "_cum", np.concatenate([[0.0], np.cumsum(self.lengths)]))
        object.__setattr__(self, "_starts", starts)

    @property
    def length(self) -> float:
        """Total arclength (metres)."""
        return float(self._cum[-1])

    @property
    def end_pose(self) -> tuple[float, float, float]:
        """``(x, y, theta)`` at ``s = length``."""
        e = self._starts[-1]
        return float(e[0]), float(e[1]), float(e[2])

    def segment_end(self, i: int) -> float:
        """Arclength at the end of segment ``i``."""
        return float(self._cum[i + 1])

    def pose(self, s: NDArrayFloat | float) -> tuple[NDArrayF64, NDArrayF64, NDArrayF64, NDArrayF64]:
        """Pose at arclengths ``s``.

        Args:
            s: ``(...)`` arclengths (metres).

        Returns:
            ``x, y, theta, kappa``, each ``(...)`` float64: position in L, heading (radians) and
            signed curvature (0 on the straight extensions).
        """
        s = np.asarray(s, dtype=np.float64)
        n = len(self.lengths)
        idx = np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, n - 1)
        k = np.asarray(self.curvatures, dtype=np.float64)[idx]
        before, after = s < 0.0, s > self._cum[-1]
        k = np.where(before | after, 0.0, k)
        st = self._starts[idx]
        ds = s - self._cum[idx]
        # extensions: from the start pose backwards, from the end pose forwards
        st = np.where(after[..., None], self._starts[-1], st)
        ds = np.where(after, s - self._cum[-1], ds)
        xi, yi, ti = st[..., 0], st[..., 1], st[..., 2]
        theta = ti + k * ds
        line = np.abs(k) < 1e-12
        ksafe = np.where(line, 1.0, k)
        x = xi + np.where(line, ds * np.cos(ti), (np.sin(theta) - np.sin(ti)) / ksafe)
        y = yi + np.where(line, ds * np.sin(ti), (np.cos(ti) - np.cos(theta)) / ksafe)
        return x, y, theta, k

    def xy(self, s: NDArrayFloat | float) -> NDArrayF64:
        """``(..., 2)`` positions at arclengths ``s``."""
        x, y, _, _ = self.pose(s)
        return np.stack([x, y], axis=-1)

    def sample(self, step: float = 1.0) -> tuple[NDArrayF64, NDArrayF64]:
        """Arclengths ``(N,)`` every ``step`` metres (ends included) and their ``(N, 2)`` positions."""
        s = np.linspace(0.0, self.length, max(2, int(math.ceil(self.length / step)) + 1))
        return s, self.xy(s)

    def project(self, xy: NDArrayFloat) -> NDArrayF64:
        """Arclength of the nearest path point (1 cm grid) to each of ``(N, 2)`` points: ``(N,)``."""
        pts = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        s, p = self.sample(0.5)
        d2 = ((pts[:, None, :] - p[None]) ** 2).sum(-1)
        s0 = s[np.argmin(d2, axis=1)]
        fine = s0[:, None] + np.linspace(-0.5, 0.5, 101)[None]
        d2f = ((self.xy(fine) - pts[:, None, :]) ** 2).sum(-1)
        result: NDArrayF64 = fine[np.arange(len(pts)), np.argmin(d2f, axis=1)]
        return result

    def offset(self, d: float) -> "Path":
        """The parallel curve at lateral offset ``d`` (metres, + left), parameterised by its own arclength."""
        lengths, curvs = [], []
        for ln, k in zip(self.lengths, self.curvatures):
            f = 1.0 - k * d
            if f <= 0:
                raise ValueError(f"offset {d} m exceeds an arc radius {1 / k:.2f} m")
            lengths.append(ln * f)
            curvs.append(k / f)
        return Path(self.x0 - d * math.sin(self.theta0), self.y0 + d * math.cos(self.theta0),
                    self.theta0, tuple(lengths), tuple(curvs))

    def reversed(self) -> "Path":
        """The same curve traversed from its end to its start."""
        x, y, t = self.end_pose
        return Path(x, y, t + math.pi, tuple(reversed(self.lengths)),
                    tuple(-k for k in reversed(self.curvatures)))

    def truncated(self, s_end: float) -> "Path":
        """The first ``s_end`` metres of the path (``0 < s_end <= length``)."""
        if not 0.0 < s_end <= self.length + 1e-9:
            raise ValueError(f"cannot truncate a {self.length:.1f} m path at {s_end:.1f} m")
        lengths, curvs = [], []
        for i, (ln, k) in enumerate(zip(self.lengths, self.curvatures)):
            start = float(self._cum[i])
            if start >= s_end - 1e-9:
                break
            lengths.append(min(ln, s_end - start))
            curvs.append(k)
        return Path(self.x0, self.y0, self.theta0, tuple(lengths), tuple(curvs))

    def extended(self, lengths: Sequence[float], curvatures: Sequence[float]) -> "Path":
        """This path followed by more segments."""
        return Path(self.x0, self.y0, self.theta0, self.lengths + tuple(lengths),
                    self.curvatures + tuple(curvatures))

    def turn_at(self, s_corner: float, angle: float, radius: float, out_length: float) -> "Path":
        """Leave this path with a circular fillet of ``radius`` turning by ``angle`` at ``s_corner``.

        The fillet is tangent to this (straight) path and to the line through the corner point
        ``xy(s_corner)`` with heading ``heading(s_corner) + angle``; ``out_length`` metres of that
        line follow.
        """
        s_a = s_corner - radius * math.tan(abs(angle) / 2.0)
        return self.truncated(s_a).extended([radius * abs(angle), out_length],
                                            [math.copysign(1.0 / radius, angle), 0.0])


def _advance(pose: NDArrayF64, length: float, k: float) -> NDArrayF64:
    x, y, t = pose
    if abs(k) < 1e-12:
        return np.array([x + length * math.cos(t), y + length * math.sin(t), t])
    t1 = t + k * length
    return np.array([x + (math.sin(t1) - math.sin(t)) / k, y + (math.cos(t) - math.cos(t1)) / k, t1])


@dataclass(frozen=True)
class SpeedProfile:
    """Speed along a path: piecewise-constant acceleration phases starting at ``t = 0``.

    Before 0 the speed is ``v0``; after the last phase it stays constant. Speeds never go negative.
    """

    v0: float
    durations: tuple[float, ...] = ()
    accels: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if len(self.durations) != len(self.accels):
            raise ValueError("one acceleration per phase")
        v = self.v0
        for d, a in zip(self.durations, self.accels):
            if d < 0:
                raise ValueError(f"negative phase duration {d}")
            v += a * d
            if v < -1e-6:
                raise ValueError(f"speed profile goes negative ({v:.3f} m/s)")

    @staticmethod
    def constant(v: float) -> "SpeedProfile":
        """A constant speed (0 for a standing object)."""
        return SpeedProfile(v0=float(v))

    def at(self, t: NDArrayFloat | float) -> tuple[NDArrayF64, NDArrayF64]:
        """Distance travelled since ``t = 0`` and speed at times ``t`` (seconds): two ``(...)`` arrays."""
        t = np.asarray(t, dtype=np.float64)
        tk = np.concatenate([[0.0], np.cumsum(self.durations)])
        a = np.asarray(self.accels + (0.0,), dtype=np.float64)
        vk = np.empty(len(tk))
        uk = np.empty(len(tk))
        vk[0], uk[0] = self.v0, 0.0
        for i, d in enumerate(self.durations):
            vk[i + 1] = max(vk[i] + a[i] * d, 0.0)
            uk[i + 1] = uk[i] + vk[i] * d + 0.5 * a[i] * d * d
        idx = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, len(tk) - 1)
        dt = t - tk[idx]
        ai = np.where(t < 0, 0.0, a[idx])
        v = np.maximum(vk[idx] + ai * dt, 0.0)
        u = uk[idx] + vk[idx] * dt + 0.5 * ai * dt * dt
        return u, v


# ----------------------------------------------------------------------------------------------
# World description
# ----------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------
# Box overlap (for placing agents without collisions)
# ----------------------------------------------------------------------------------------------
def bev_overlap(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayBool:
    """Whether BEV rectangles overlap (separating-axis test), broadcast over leading dims.

    Args:
        a, b: ``(..., 5)`` rectangles ``(x, y, w, l, yaw)``.

    Returns:
        ``(...)`` bool.
    """
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    shape = a.shape[:-1]
    a2, b2 = a.reshape(-1, 5), b.reshape(-1, 5)

    def to7(r: NDArrayF64) -> NDArrayF64:
        return np.stack([r[:, 0], r[:, 1], np.zeros(len(r)), r[:, 2], r[:, 3], np.zeros(len(r)), r[:, 4]], 1)

    ca, cb = box_corners_bev(to7(a2)), box_corners_bev(to7(b2))          # (N, 4, 2)
    sep = np.zeros(len(a2), dtype=bool)
    for r in (a2, b2):
        for ang in (r[:, 4], r[:, 4] + np.pi / 2):
            ax = np.stack([np.cos(ang), np.sin(ang)], 1)[:, None, :]       # (N, 1, 2)
            pa, pb = (ca * ax).sum(-1), (cb * ax).sum(-1)
            sep |= (pa.max(1) < pb.min(1)) | (pb.max(1) < pa.min(1))
    result: NDArrayBool = (~sep).reshape(shape)
    return result


# ----------------------------------------------------------------------------------------------
# Scene generation
# ----------------------------------------------------------------------------------------------
@dataclass
class _Lanes:
    main: Path
    cross: Path
    s_int_main: float
    s_int_cross: float
    lanes: dict[str, Path]
    s_int: dict[str, float]   # arclength of the point abeam the intersection center, per lane


def _make_lanes(main: Path, s_int_main: float, cross: Path, s_int_cross: float) -> _Lanes:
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
    return _Lanes(main, cross, s_int_main, s_int_cross, lanes, s_int)


def _size(rng: np.random.Generator, cls: str, rel: float = 0.06) -> tuple[float, float, float]:
    m = np.asarray(MEAN_SIZE[cls])
    s = m * np.clip(1.0 + rel * rng.standard_normal(3), 0.8, 1.2)
    return float(round(s[0], 3)), float(round(s[1], 3)), float(round(s[2], 3))


class _Placer:
    """Accepts agents that do not collide (at any sampled time) and are seen near the ego."""

    def __init__(self, times: NDArrayF64, kf_times: NDArrayF64, ego_path: Path, ego_s0: float,
                 ego_profile: SpeedProfile, static_fp: NDArrayF64) -> None:
        self.times = times
        self.kf = np.searchsorted(times, kf_times).clip(0, len(times) - 1)
        u, _ = ego_profile.at(times)
        x, y, th, _ = ego_path.pose(ego_s0 + u)
        self.ego_xy = np.stack([x, y], 1)
        self.lidar_xy = self.ego_xy + 0.94 * np.stack([np.cos(th), np.sin(th)], 1)
        ego_c = self.ego_xy + EGO_CENTER_AHEAD * np.stack([np.cos(th), np.sin(th)], 1)
        self.fps: list[NDArrayF64] = [np.concatenate(
            [ego_c, np.full((len(times), 1), EGO_SIZE[0] + 0.4), np.full((len(times), 1), EGO_SIZE[1] + 0.6),
             th[:, None]], 1)]
        self.static_fp = static_fp
        self.agents: list[Agent] = []

    def footprint(self, ag: Agent, margin: float) -> NDArrayF64:
        u, _ = ag.profile.at(self.times)
        x, y, th, _ = ag.path.pose(ag.s0 + u)
        n = len(self.times)
        return np.stack([x, y, np.full(n, ag.size[0] + 2 * margin), np.full(n, ag.size[1] + 2 * margin),
                         th + ag.heading_offset], 1)

    def collides(self, fp: NDArrayF64, others: list[NDArrayF64]) -> bool:
        rad = 0.5 * np.hypot(fp[:, 2], fp[:, 3])
        if len(self.static_fp):
            st = self.static_fp
            srad = 0.5 * np.hypot(st[:, 2], st[:, 3])
            d = np.hypot(fp[:, None, 0] - st[None, :, 0], fp[:, None, 1] - st[None, :, 1])
            ti, si = np.nonzero(d < rad[:, None] + srad[None])
            if len(ti) and bev_overlap(fp[ti], st[si]).any():
                return True
        if others:
            oth = np.stack(others, 1)                                    # (T, A, 5)
            orad = 0.5 * np.hypot(oth[..., 2], oth[..., 3])
            d = np.hypot(fp[:, None, 0] - oth[..., 0], fp[:, None, 1] - oth[..., 1])
            ti, ai = np.nonzero(d < rad[:, None] + orad)
            if len(ti) and bev_overlap(fp[ti], oth[ti, ai]).any():
                return True
        return False

    def try_add(self, group: list[Agent], max_dist: float, min_keyframes: int, margin: float) -> bool:
        fps: list[NDArrayF64] = []
        for ag in group:
            fp = self.footprint(ag, margin)
            d = np.hypot(*(fp[self.kf, :2] - self.lidar_xy[self.kf]).T)
            if int((d < max_dist).sum()) < min(min_keyframes, len(self.kf)):
                return False
            if self.collides(fp, self.fps + fps):
                return False
            fps.append(fp)
        self.fps.extend(fps)
        self.agents.extend(group)
        return True


def _pick_s_near(lane: Path, targets_xy: NDArrayF64, max_dist: float, rng: np.random.Generator,
                 avoid: list[tuple[float, float]] | None = None) -> float | None:
    """A random arclength on ``lane`` within ``max_dist`` of any of ``targets_xy`` (``(K, 2)``)."""
    s, p = lane.sample(1.0)
    d = np.sqrt(((p[:, None, :] - targets_xy[None]) ** 2).sum(-1)).min(1)
    ok = d < max_dist
    for lo, hi in avoid or []:
        ok &= (s < lo) | (s > hi)
    if not ok.any():
        return None
    return float(rng.choice(s[ok]) + rng.uniform(-0.5, 0.5))


def _static_structures(rng: np.random.Generator, lanes: _Lanes, ego_xy: NDArrayF64,
                       world_ground: tuple[float, float, float]) -> tuple[NDArrayF64, NDArrayU8, NDArrayF64]:
    """Buildings and walls along both sides of both roads, poles along the sidewalks."""
    a, b, c = world_ground
    road_pts = np.concatenate([lanes.main.sample(1.0)[1], lanes.cross.sample(1.0)[1]])

    def clear_of_roads(box: NDArrayF64, min_d: float) -> bool:
        corners = box_corners_bev(box[None])[0]
        pts = np.concatenate([corners, 0.5 * (corners + np.roll(corners, 1, 0)), box[None, :2]])
        d = np.sqrt(((pts[:, None] - road_pts[None]) ** 2).sum(-1)).min()
        return bool(d >= min_d)

    boxes: list[NDArrayF64] = []
    kinds: list[int] = []
    refl: list[float] = []

    def overlaps_existing(box: NDArrayF64) -> bool:
        if not boxes:
            return False
        bb = np.stack(boxes)
        return bool(bev_overlap(box[[0, 1, 3, 4, 6]][None], bb[:, [0, 1, 3, 4, 6]]).any())

    for road in (lanes.main, lanes.cross):
        s_all, p_all = road.sample(2.0)
        near = np.sqrt(((p_all[:, None] - ego_xy[None]) ** 2).sum(-1)).min(1) < 115.0
        if not near.any():
            continue
        s_lo, s_hi = float(s_all[near].min()), float(s_all[near].max())
        for side in (-1.0, 1.0):
            s = s_lo + rng.uniform(0, 6)
            while s < s_hi:
                ln = rng.uniform(8.0, 30.0)
                smid = s + ln / 2
                pose_x, pose_y, pose_th, _ = road.pose(smid)
                x, y, th = float(pose_x), float(pose_y), float(pose_th)
                nx, ny = -math.sin(th), math.cos(th)
                if rng.random() < 0.15:   # a low wall along the sidewalk
                    setback, depth, h, kind = rng.uniform(10.2, 10.8), 0.3, rng.uniform(1.0, 2.2), STATIC_WALL
                    rf = rng.uniform(20, 50)
                else:
                    setback, depth, h, kind = rng.uniform(10.9, 15.0), rng.uniform(8.0, 18.0), \
                        rng.uniform(5.0, 22.0), STATIC_BUILDING
                    rf = rng.uniform(15, 60)
                off = side * (setback + depth / 2)
                cx, cy = x + off * nx, y + off * ny
                zc = a * cx + b * cy + c
                box = np.array([cx, cy, zc + (h - 1.0) / 2, depth, ln, h + 1.0, th])  # 1 m below ground
                if clear_of_roads(box, 10.0 if kind == STATIC_WALL else 10.4) and not overlaps_existing(box):
                    boxes.append(box)
                    kinds.append(kind)
                    refl.append(rf)
                s += ln + (rng.uniform(1.0, 8.0) if rng.random() < 0.85 else rng.uniform(10.0, 16.0))
            # poles (street lights, sign posts) on the sidewalk
            s = s_lo + rng.uniform(0, 10)
            while s < s_hi:
                pose_x, pose_y, pose_th, _ = road.pose(s)
                x, y, th = float(pose_x), float(pose_y), float(pose_th)
                px, py = x - side * 9.6 * math.sin(th), y + side * 9.6 * math.cos(th)
                h = rng.uniform(4.0, 8.0)
                zc = a * px + b * py + c
                box = np.array([px, py, zc + (h - 0.5) / 2, 0.3, 0.3, h + 0.5, th])
                if clear_of_roads(box, 7.0) and not overlaps_existing(box):
                    boxes.append(box)
                    kinds.append(STATIC_POLE)
                    refl.append(rng.uniform(40, 90))
                s += rng.uniform(18.0, 30.0)
    if not boxes:
        return np.zeros((0, 7)), np.zeros(0, np.uint8), np.zeros(0)
    return np.stack(boxes), np.asarray(kinds, np.uint8), np.asarray(refl, np.float64)


def _ped_category(rng: np.random.Generator, worker: bool = False) -> tuple[str, tuple[float, float, float]]:
    if worker:
        return "human.pedestrian.construction_worker", _size(rng, "pedestrian")
    r = rng.random()
    if r < 0.1:
        w, l_, h = _size(rng, "pedestrian")
        return "human.pedestrian.child", (round(w * 0.75, 3), round(l_ * 0.75, 3), round(h * 0.72, 3))
    if r < 0.13:
        return "human.pedestrian.police_officer", _size(rng, "pedestrian")
    return "human.pedestrian.adult", _size(rng, "pedestrian")


def _wander_path(rng: np.random.Generator, x: float, y: float, th: float, n_turns: int) -> Path:
    """A walking path: straight stretches joined by tight turns of 20-70 degrees (heading changes)."""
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


#: Speed ranges (m/s) of the moving objects without a detection class.
EMERGENCY_SPEED: Final[tuple[float, float]] = (13.0, 17.0)
STROLLER_SPEED: Final[tuple[float, float]] = (1.3, 1.6)
ANIMAL_SPEED: Final[tuple[float, float]] = (1.5, 2.5)


def _place_ignore_objects(rng: np.random.Generator, attempt: Callable[..., bool], mover: Callable[..., Agent],
                          static_on: Callable[..., Agent], lanes: dict[str, Path], placer: _Placer,
                          times: NDArrayF64, kf_xy: NDArrayF64, duration: float) -> None:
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
        attempt, mover, static_on: :func:`generate_world`'s placement helpers.
        lanes: the lanes by name. placer: the scene's placer. times: ``(T,)`` s, the placer's times.
        kf_xy: ``(K, 2)`` the LiDAR position at the keyframes. duration: scene length, s.
    """
    def emergency() -> list[Agent] | None:
        lane = str(rng.choice(["M_bwd", "C_fwd", "C_bwd"], p=[0.6, 0.2, 0.2]))
        v = rng.uniform(*EMERGENCY_SPEED)
        t_meet = rng.uniform(0.2, 0.8) * duration
        i = int(np.searchsorted(times, t_meet))
        s = _pick_s_near(lanes[lane], placer.lidar_xy[i:i + 1], 20.0, rng)
        if s is None:
            return None
        kind = "ambulance" if rng.random() < 0.5 else "police"
        return [mover(lane, f"vehicle.emergency.{kind}", _size(rng, kind), SpeedProfile.constant(v), s, t_meet,
                      refl=rng.uniform(40, 90))]

    def sidewalk() -> tuple[str, float] | None:
        lane = str(rng.choice(["M_walk_r", "M_walk_l", "C_walk_r", "C_walk_l"]))
        s = _pick_s_near(lanes[lane], kf_xy, 35.0, rng)
        return None if s is None else (lane, s)

    def stroller() -> list[Agent] | None:
        at = sidewalk()
        if at is None:
            return None
        lane, s = at
        base = lanes[lane] if rng.random() < 0.5 else lanes[lane].reversed()
        sb = s if base is lanes[lane] else lanes[lane].length - s
        return [mover(lane, "human.pedestrian.stroller", _size(rng, "stroller", 0.04),
                      SpeedProfile.constant(rng.uniform(*STROLLER_SPEED)), sb, 0.0, refl=rng.uniform(15, 40),
                      path=base)]

    def animal() -> list[Agent] | None:
        at = sidewalk()
        if at is None:
            return None
        lane, s = at
        x, y, th, _ = lanes[lane].pose(s)
        th2 = float(th) + (math.pi if rng.random() < 0.5 else 0.0)
        return [Agent("animal", _size(rng, "animal", 0.1), _wander_path(rng, float(x), float(y), th2, 4), 0.0,
                      SpeedProfile.constant(rng.uniform(*ANIMAL_SPEED)), reflectivity=rng.uniform(10, 30))]

    def bicycle_rack() -> list[Agent] | None:
        at = sidewalk()
        if at is None:
            return None
        lane, s = at
        return [static_on(lane, s, "static_object.bicycle_rack", _size(rng, "bicycle_rack", 0.05),
                          lateral=float(rng.choice([-1.3, 1.3])), refl=rng.uniform(60, 120))]

    attempt(emergency, 80, 45.0, 2, 0.2)
    attempt(stroller, 20, 40.0, 2, 0.1)
    attempt(animal, 20, 40.0, 1, 0.1)
    attempt(bicycle_rack, 20, 40.0, 1, 0.1)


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
    ``rng_ignore``, a few objects without a detection class (:func:`_place_ignore_objects`).

    Args:
        rng: the scene's random generator (the only source of randomness).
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
    # --- roads: a main road with a curve, then a 4-way intersection with a straight cross road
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
    lanes = _make_lanes(main, s_int_main, cross, cross_half)
    slope = (float(rng.uniform(-0.02, 0.02)), float(rng.uniform(-0.02, 0.02)))

    # --- ego: cruise, brake to a stop at the stop line, wait, pull away through a turn
    v_c = rng.uniform(7.0, 10.0)
    a_b = rng.uniform(2.0, 3.0)
    a_a = rng.uniform(1.2, 2.0)
    v_2 = rng.uniform(6.0, 9.0)
    turn = str(rng.choice(["left", "right", "straight"], p=[0.4, 0.4, 0.2]))
    ego_lane = lanes.lanes["M_fwd"]
    si = lanes.s_int["M_fwd"]
    s_stop = si - STOP_LINE - (EGO_CENTER_AHEAD + EGO_SIZE[1] / 2)
    t_b = 0.3 * duration
    t_b = min(t_b, max(0.0, (s_stop - 40.0 - v_c * v_c / (2 * a_b)) / v_c))
    u_stop = v_c * t_b + v_c * v_c / (2 * a_b)
    t_stop = t_b + v_c / a_b
    t_go = max(t_stop + rng.uniform(1.0, 2.5), 0.5 * duration)
    ego_profile = SpeedProfile(v_c, (t_b, v_c / a_b, t_go - t_stop, v_2 / a_a), (0.0, -a_b, 0.0, a_a))
    ego_s0 = s_stop - u_stop
    if turn == "right":
        ego_path = ego_lane.turn_at(si - LANE_OFFSET, -math.pi / 2, rng.uniform(5.5, 6.5), 300.0)
    elif turn == "left":
        ego_path = ego_lane.turn_at(si + LANE_OFFSET, math.pi / 2, rng.uniform(8.0, 9.5), 300.0)
    else:
        ego_path = ego_lane

    times = np.arange(0.0, duration + 1e-9, 0.1)
    ue, _ = ego_profile.at(times)
    ego_xy = ego_path.xy(ego_s0 + ue)
    mid = ego_xy[len(times) // 2]
    ground = (slope[0], slope[1], float(-(slope[0] * mid[0] + slope[1] * mid[1])))   # z = 0 under the ego at mid-scene

    static_boxes, static_kind, static_refl = _static_structures(rng, lanes, ego_xy, ground)
    static_fp = static_boxes[:, [0, 1, 3, 4, 6]] if len(static_boxes) else np.zeros((0, 5))
    placer = _Placer(times, np.asarray(kf_times, np.float64), ego_path, ego_s0, ego_profile, static_fp)
    kf_xy = placer.lidar_xy[placer.kf]
    start_xy = placer.lidar_xy[:1]

    L = lanes.lanes
    SI = lanes.s_int

    def ego_s_on(lane: str, t: float) -> float:
        i = int(np.clip(np.searchsorted(times, t), 0, len(times) - 1))
        return float(L[lane].project(placer.ego_xy[i:i + 1])[0])

    def attempt(make: Callable[[], list[Agent] | None], tries: int, max_dist: float, min_kf: int,
                margin: float) -> bool:
        for _ in range(tries):
            group = make()
            if group and placer.try_add(group, max_dist, min_kf, margin):
                return True
        return False

    def static_on(lane: str, s: float, category: str, size: tuple[float, float, float],
                  heading_offset: float = 0.0, parked: bool = False, refl: float = 30.0,
                  lateral: float = 0.0) -> Agent:
        pose_x, pose_y, pose_th, _ = L[lane].pose(s)
        x, y, th = float(pose_x), float(pose_y), float(pose_th)
        x, y = x - lateral * math.sin(th), y + lateral * math.cos(th)
        return Agent(category, size, Path(x, y, th, (1.0,), (0.0,)), 0.0, SpeedProfile.constant(0.0),
                     heading_offset=heading_offset, parked=parked, reflectivity=refl)

    def mover(lane: str, category: str, size: tuple[float, float, float], profile: SpeedProfile,
              s_at: float, t_at: float, rider: bool = False, refl: float = 30.0,
              path: Path | None = None) -> Agent:
        u, _ = profile.at(np.array([t_at]))
        return Agent(category, size, path or L[lane], s_at - float(u[0]), profile, rider=rider,
                     reflectivity=refl)

    features: list[str] = []

    # --- must-haves: a construction zone just ahead of the ego
    def construction_zone() -> list[Agent] | None:
        side = "r" if rng.random() < 0.6 else "l"
        lane = f"M_park_{side}"
        s_e = ego_s_on(lane, 0.0)
        s_cv = s_e + (rng.uniform(14.0, 24.0) if side == "r" else rng.uniform(-5.0, 22.0))
        cv = static_on(lane, s_cv, "vehicle.construction", _size(rng, "construction_vehicle"),
                       heading_offset=float(rng.normal(0, 0.05)), parked=rng.random() < 0.5,
                       refl=rng.uniform(40, 80))
        group = [cv]
        lat = PARKING_OFFSET - BIKE_OFFSET   # towards the travel lane (left of a parking lane's heading)
        n_bar = int(rng.integers(3, 6))
        s = s_cv - cv.size[1] / 2 - 2.0
        for _ in range(n_bar):
            group.append(static_on(lane, s, "movable_object.barrier", _size(rng, "barrier", 0.04),
                                   heading_offset=math.pi / 2, lateral=lat, refl=rng.uniform(60, 120)))
            s -= MEAN_SIZE["barrier"][0] + rng.uniform(0.2, 0.6)
        n_cone = int(rng.integers(4, 7))
        s = s_cv + cv.size[1] / 2 + 1.5
        for _ in range(n_cone):
            group.append(static_on(lane, s, "movable_object.trafficcone", _size(rng, "traffic_cone", 0.05),
                                   lateral=lat + rng.uniform(-0.15, 0.15), refl=rng.uniform(100, 180)))
            s += rng.uniform(2.0, 3.0)
        zone.clear()
        zone.extend([lane, str(s_cv)])
        return group

    zone: list[str] = []
    if attempt(construction_zone, 60, 28.0, 2, 0.1):
        features.append("construction zone")

        def worker() -> list[Agent] | None:
            cat, size = _ped_category(rng, worker=True)
            pose_x, pose_y, pose_th, _ = L[zone[0]].pose(float(zone[1]) + rng.uniform(-6.0, 6.0))
            x, y, th = float(pose_x), float(pose_y), float(pose_th)
            wx, wy = x + 2.6 * math.sin(th), y - 2.6 * math.cos(th)      # curb side of the vehicle
            v = rng.uniform(0.3, 0.8)
            prof = SpeedProfile(v, (rng.uniform(0.5, 3.0), v / 1.0, rng.uniform(1.0, 3.0), v / 1.0),
                                (0.0, -1.0, 0.0, 1.0))
            return [Agent(cat, size, _wander_path(rng, wx, wy, th + rng.uniform(-1, 1), 3), 0.0, prof,
                          reflectivity=rng.uniform(15, 40))]

        attempt(worker, 30, 30.0, 1, 0.1)

    def near_ped(moving: bool) -> list[Agent] | None:
        lane = "M_walk_r" if rng.random() < 0.5 else "M_walk_l"
        s = _pick_s_near(L[lane], start_xy, 22.0, rng)
        if s is None:
            return None
        cat, size = _ped_category(rng)
        if moving:
            prof = SpeedProfile.constant(rng.uniform(1.0, 1.6))
            if rng.random() < 0.5:
                x, y, th, _ = L[lane].pose(s)
                return [Agent(cat, size, _wander_path(rng, float(x), float(y),
                                                      float(th) + rng.uniform(-0.3, 0.3), 5), 0.0, prof,
                              reflectivity=rng.uniform(15, 40))]
            return [mover(lane, cat, size, prof, s, 0.0, refl=rng.uniform(15, 40))]
        return [static_on(lane, s, cat, size, heading_offset=rng.uniform(-math.pi, math.pi),
                          refl=rng.uniform(15, 40), lateral=rng.uniform(-1.0, 1.0))]

    attempt(lambda: near_ped(True), 40, 30.0, 2, 0.1)
    attempt(lambda: near_ped(False), 40, 30.0, 2, 0.1)

    def cyclist(kind: str, ridden: bool) -> list[Agent] | None:
        cls = "bicycle" if kind == "vehicle.bicycle" else "motorcycle"
        size = _size(rng, cls)
        if ridden:
            size = (size[0], size[1], round(max(size[2], 1.55) + rng.uniform(0.1, 0.25), 3))
            lane = str(rng.choice(["M_edge_r", "M_edge_l"]) if cls == "bicycle" else
                       rng.choice(["M_fwd", "M_bwd", "C_fwd", "C_bwd"]))
            v = rng.uniform(3.0, 6.0) if cls == "bicycle" else rng.uniform(7.0, 12.0)
            t_at = rng.uniform(0.0, duration)
            s = _pick_s_near(L[lane], placer.lidar_xy[np.searchsorted(times, t_at):][:1], 25.0, rng)
            if s is None:
                return None
            return [mover(lane, kind, size, SpeedProfile.constant(v), s, t_at, rider=True,
                          refl=rng.uniform(20, 60))]
        lane = str(rng.choice(["M_walk_r", "M_walk_l"]) if cls == "bicycle" else
                   rng.choice(["M_park_r", "M_park_l"]))
        s = _pick_s_near(L[lane], start_xy, 25.0, rng)
        if s is None:
            return None
        off = float(rng.uniform(-1.0, 1.0)) if cls == "bicycle" else 0.0
        return [static_on(lane, s, kind, (size[0], size[1], round(min(size[2], 1.2), 3)),
                          heading_offset=float(rng.choice([0.0, math.pi / 2, math.pi]) + rng.normal(0, 0.1)),
                          lateral=off, refl=rng.uniform(20, 60))]

    if not attempt(lambda: cyclist("vehicle.bicycle", True), 40, 32.0, 2, 0.1):
        attempt(lambda: cyclist("vehicle.bicycle", False), 40, 32.0, 2, 0.1)
    if not attempt(lambda: cyclist("vehicle.motorcycle", rng.random() < 0.5), 40, 32.0, 2, 0.1):
        attempt(lambda: cyclist("vehicle.motorcycle", False), 40, 32.0, 2, 0.1)

    def parked(cls: str, category: str, near: NDArrayF64, dist: float, waiting: bool = False) -> list[Agent] | None:
        side = "r" if rng.random() < 0.5 else "l"
        road = "M" if rng.random() < 0.75 else "C"
        lane = f"{road}_park_{side}"
        s = _pick_s_near(L[lane], near, dist, rng, avoid=[(SI[lane] - 14.0, SI[lane] + 14.0)])
        if s is None:
            return None
        return [static_on(lane, s, category, _size(rng, cls), heading_offset=float(rng.normal(0, 0.03)),
                          parked=not waiting, refl=rng.uniform(15, 70))]

    attempt(lambda: parked("truck", "vehicle.truck", start_xy, 30.0), 40, 40.0, 2, 0.15)
    attempt(lambda: parked("trailer", "vehicle.trailer", start_xy, 35.0), 40, 42.0, 2, 0.15)

    # fast large vehicles passing the ego (strong shadow effect): a bus and a truck with a trailer
    def fast_large(kind: str, trailer: bool = True) -> list[Agent] | None:
        road_lane = str(rng.choice(["M_bwd", "C_fwd", "C_bwd"], p=[0.6, 0.2, 0.2]))
        v = rng.uniform(10.0, 15.0)
        t_meet = rng.uniform(0.25, 0.75) * duration
        i = int(np.searchsorted(times, t_meet))
        s = _pick_s_near(L[road_lane], placer.lidar_xy[i:i + 1], 18.0, rng)
        if s is None:
            return None
        prof = SpeedProfile.constant(v)
        if kind == "bus":
            cat = "vehicle.bus.bendy" if rng.random() < 0.15 else "vehicle.bus.rigid"
            return [mover(road_lane, cat, _size(rng, "bus"), prof, s, t_meet, refl=rng.uniform(30, 80))]
        truck = mover(road_lane, "vehicle.truck", _size(rng, "truck"), prof, s, t_meet, refl=rng.uniform(30, 80))
        if not trailer:
            return [truck]
        tr_size = _size(rng, "trailer")
        gap = truck.size[1] / 2 + tr_size[1] / 2 + 1.0
        trailer_ag = Agent("vehicle.trailer", tr_size, truck.path, truck.s0 - gap, prof,
                           reflectivity=rng.uniform(30, 80))
        return [truck, trailer_ag]

    if attempt(lambda: fast_large("bus"), 60, 45.0, 2, 0.1):
        features.append("fast bus")
    else:   # a bus waiting at a stop by the curb
        attempt(lambda: parked("bus", "vehicle.bus.rigid", start_xy, 35.0, waiting=True), 40, 45.0, 2, 0.1)
    if attempt(lambda: fast_large("truck"), 60, 45.0, 2, 0.1):
        features.append("truck with trailer")
    else:
        attempt(lambda: fast_large("truck", trailer=False), 40, 45.0, 2, 0.1)

    # --- the rest, scaled by how much road the scene sees
    route_len = float(ue[-1] - ue[0])
    scale = float(np.clip((route_len + 80.0) / 200.0, 0.4, 1.0))

    def n(k: float) -> int:
        return max(1, int(round(k * scale * rng.uniform(0.8, 1.2))))

    for _ in range(n(16)):
        attempt(lambda: parked("car", "vehicle.car", kf_xy, 55.0), 6, 60.0, 1, 0.2)
    if rng.random() < 0.5:
        attempt(lambda: parked("truck", "vehicle.truck", kf_xy, 55.0), 6, 60.0, 1, 0.15)

    # lead vehicle ahead of the ego, accelerating away
    def lead_car() -> list[Agent] | None:
        s_e = ego_s_on("M_fwd", 0.0)
        acc = rng.uniform(0.3, 1.5)
        prof = SpeedProfile(v_c + rng.uniform(0.0, 1.5), (rng.uniform(2.0, 6.0),), (acc,))
        return [mover("M_fwd", "vehicle.car", _size(rng, "car"), prof, s_e + rng.uniform(14.0, 30.0), 0.0,
                      refl=rng.uniform(15, 70))]

    if attempt(lead_car, 10, 60.0, 1, 0.25):
        features.append("following a car")

    # follower: brakes and waits behind the ego, then drives straight on
    def follower() -> list[Agent] | None:
        gap = rng.uniform(9.0, 15.0)
        return [Agent("vehicle.car", _size(rng, "car"), ego_lane, ego_s0 - gap, ego_profile,
                      reflectivity=rng.uniform(15, 70))]

    attempt(follower, 5, 60.0, 1, 0.25)

    # turning vehicles (constant speed through the arc: constant turn rate)
    def turner() -> list[Agent] | None:
        lane = str(rng.choice(["M_bwd", "C_fwd", "C_bwd"]))
        left = rng.random() < 0.5
        si_l = SI[lane]
        path = L[lane].turn_at(si_l + LANE_OFFSET if left else si_l - LANE_OFFSET,
                               (1 if left else -1) * math.pi / 2,
                               rng.uniform(8.0, 9.5) if left else rng.uniform(5.5, 6.5), 300.0)
        v = rng.uniform(4.0, 7.0)
        t_at = rng.uniform(0.1, 0.9) * duration
        s_arc = si_l - 2.0
        return [mover(lane, "vehicle.car", _size(rng, "car"), SpeedProfile.constant(v), s_arc, t_at,
                      path=path, refl=rng.uniform(15, 70))]

    if attempt(turner, 20, 60.0, 1, 0.25):
        features.append("turning car")
    for _ in range(n(1)):
        attempt(turner, 8, 60.0, 1, 0.25)

    # oncoming and crossing traffic, some braking to a stop and pulling away again
    def traffic(lane_choices: Sequence[str]) -> list[Agent] | None:
        lane = str(rng.choice(list(lane_choices)))
        t_at = rng.uniform(0.0, duration)
        i = int(np.searchsorted(times, t_at))
        s = _pick_s_near(L[lane], placer.lidar_xy[i:i + 1], 45.0, rng)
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
        return [mover(lane, "vehicle." + cls, _size(rng, cls), prof, s, t_at, refl=rng.uniform(15, 70))]

    for _ in range(n(4)):
        attempt(lambda: traffic(["M_bwd"]), 8, 60.0, 1, 0.25)
    for _ in range(n(5)):
        attempt(lambda: traffic(["C_fwd", "C_bwd"]), 8, 60.0, 1, 0.25)

    # pedestrians: walkers along sidewalks, wanderers, standing, crossing the road
    def ped() -> list[Agent] | None:
        road = "M" if rng.random() < 0.7 else "C"
        lane = f"{road}_walk_{'r' if rng.random() < 0.5 else 'l'}"
        s = _pick_s_near(L[lane], kf_xy, 40.0, rng)
        if s is None:
            return None
        cat, size = _ped_category(rng)
        r = rng.random()
        refl = rng.uniform(15, 40)
        pose_x, pose_y, pose_th, _ = L[lane].pose(s)
        x, y, th = float(pose_x), float(pose_y), float(pose_th)
        if r < 0.25:   # standing
            return [static_on(lane, s, cat, size, heading_offset=rng.uniform(-math.pi, math.pi), refl=refl,
                              lateral=rng.uniform(-1.2, 1.2))]
        if r < 0.45:   # wandering: frequent heading changes
            th2 = th + (math.pi if rng.random() < 0.5 else 0.0)
            return [Agent(cat, size, _wander_path(rng, x, y, th2, 6), 0.0,
                          SpeedProfile.constant(rng.uniform(0.8, 1.5)), reflectivity=refl)]
        base = L[lane] if rng.random() < 0.5 else L[lane].reversed()
        sb = s if base is L[lane] else L[lane].length - s
        v = rng.uniform(1.0, 1.6)
        if r < 0.65:   # stop and go
            prof = SpeedProfile(v, (rng.uniform(0.1, 0.6) * duration, v / 1.5, rng.uniform(1.0, 3.0), v / 1.0),
                                (0.0, -1.5, 0.0, 1.0))
            return [mover(lane, cat, size, prof, sb, 0.0, refl=refl, path=base)]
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
            return [mover(lane, cat, size, prof, s_mid, rng.uniform(0.0, duration), refl=refl, path=path)]
        return [mover(lane, cat, size, SpeedProfile.constant(v), sb, 0.0, refl=refl, path=base)]

    for _ in range(n(12)):
        attempt(ped, 6, 45.0, 1, 0.1)

    for _ in range(n(2)):
        attempt(lambda: cyclist(str(rng.choice(["vehicle.bicycle", "vehicle.motorcycle"])),
                                rng.random() < 0.7), 6, 45.0, 1, 0.2)

    def bin_() -> list[Agent] | None:
        lane = str(rng.choice(["M_walk_r", "M_walk_l", "C_walk_r", "C_walk_l"]))
        s = _pick_s_near(L[lane], kf_xy, 40.0, rng)
        if s is None:
            return None
        return [static_on(lane, s, "movable_object.pushable_pullable", _size(rng, "pushable_pullable"),
                          heading_offset=rng.uniform(-math.pi, math.pi), lateral=rng.choice([-1.2, 1.2]),
                          refl=rng.uniform(20, 50))]

    for _ in range(n(3)):
        attempt(bin_, 6, 45.0, 1, 0.1)

    n_ped = sum(ag.category.startswith("human") for ag in placer.agents)
    if rng_ignore is not None:
        _place_ignore_objects(rng_ignore, attempt, mover, static_on, L, placer, times, kf_xy, duration)
    desc = [f"Synthetic town, {turn} turn at intersection" if turn != "straight"
            else "Synthetic town, straight through intersection",
            "ego brakes and waits", f"{n_ped} peds"] + features + ["parked cars", "cross traffic"]
    roads = ((main, ROAD_HALF_WIDTH + SIDEWALK_WIDTH), (cross, ROAD_HALF_WIDTH + SIDEWALK_WIDTH))
    world_yaw = float(rng.uniform(-math.pi, math.pi))
    mid = placer.ego_xy[len(times) // 2]
    cw, sw = math.cos(world_yaw), math.sin(world_yaw)
    world_xy = (float(anchor_xy[0] - (cw * mid[0] - sw * mid[1])), float(anchor_xy[1] - (sw * mid[0] + cw * mid[1])))
    return SceneWorld(world_yaw=world_yaw, world_xy=world_xy, ground=ground,
                      roads=roads, static_boxes=static_boxes, static_kind=static_kind,
                      static_reflectivity=static_refl, ego_path=ego_path, ego_s0=float(ego_s0),
                      ego_profile=ego_profile, agents=tuple(placer.agents), description=", ".join(desc))
