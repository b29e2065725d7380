"""Placing agents in a synthetic scene: sizes, collision-free acceptance and the shared helpers.

Every actor family (:mod:`~nusc_flowgt.synthetic.vehicles`, :mod:`~nusc_flowgt.synthetic.pedestrians`,
...) builds candidate agent groups from its own random draws and hands them to
:meth:`Placement.attempt`, which accepts the first candidate that overlaps nothing placed
earlier (the ego, the static structures, other agents; at every 0.1 s step) and is seen near
the ego at enough keyframes. All geometry is in the scene's local frame ``L``.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF64, NDArrayFloat
from nusc_flowgt.geometry import box_corners_bev
from nusc_flowgt.synthetic.catalog import MEAN_SIZE
from nusc_flowgt.synthetic.ego import EgoDrive
from nusc_flowgt.synthetic.paths import Path, SpeedProfile
from nusc_flowgt.synthetic.roads import Lanes
from nusc_flowgt.synthetic.state import EGO_CENTER_AHEAD, EGO_SIZE, Agent

#: Size of an agent: ``(w, l, h)`` metres.
Size = tuple[float, float, float]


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


def object_size(rng: np.random.Generator, cls: str, rel: float = 0.06) -> tuple[float, float, float]:
    """A ``(w, l, h)`` size (m, rounded to mm) near the mean size of detection class ``cls``.

    Each axis is the mean times ``1 + rel * N(0, 1)``, clipped to 0.8-1.2. Draws ``rng.standard_normal(3)``.
    """
    m = np.asarray(MEAN_SIZE[cls])
    s = m * np.clip(1.0 + rel * rng.standard_normal(3), 0.8, 1.2)
    return float(round(s[0], 3)), float(round(s[1], 3)), float(round(s[2], 3))


class Placer:
    """Accepts agents that do not collide (at any sampled time) and are seen near the ego.

    Attributes:
        times: ``(T,)`` the sampled times (s); kf: ``(K,)`` the first index into ``times`` at or after
            each keyframe.
        ego_xy, lidar_xy: ``(T, 2)`` ego origin and LiDAR position in L.
        fps: accepted footprints, each ``(T, 5)`` ``(x, y, w, l, yaw)`` in L (the first one the ego's,
            with a margin).
        static_fp: ``(S, 5)`` footprints of the static structures.
        agents: the accepted agents, in order.
    """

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
        """``(T, 5)`` BEV rectangles ``(x, y, w, l, yaw)`` in L of ``ag`` grown by ``margin`` m, at ``times``."""
        u, _ = ag.profile.at(self.times)
        x, y, th, _ = ag.path.pose(ag.s0 + u)
        n = len(self.times)
        return np.stack([x, y, np.full(n, ag.size[0] + 2 * margin), np.full(n, ag.size[1] + 2 * margin),
                         th + ag.heading_offset], 1)

    def collides(self, fp: NDArrayF64, others: list[NDArrayF64]) -> bool:
        """Whether footprint ``fp`` (``(T, 5)``) overlaps a structure, or one of ``others`` at the same time."""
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
        """Accept ``group`` (all or none) if each agent is within ``max_dist`` m of the LiDAR at
        ``min_keyframes`` keyframes (or all, if fewer) and overlaps nothing accepted so far, nor
        the rest of the group (footprints grown by ``margin`` m)."""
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


def pick_s_near(lane: Path, targets_xy: NDArrayF64, max_dist: float, rng: np.random.Generator,
                avoid: list[tuple[float, float]] | None = None) -> float | None:
    """A random arclength on ``lane`` within ``max_dist`` of any of ``targets_xy`` (``(K, 2)``, L).

    Draws ``rng.choice`` then ``rng.uniform`` (nothing when no arclength qualifies, then None).
    ``avoid``: ``(lo, hi)`` arclength intervals to leave out.
    """
    s, p = lane.sample(1.0)
    d = np.sqrt(((p[:, None, :] - targets_xy[None]) ** 2).sum(-1)).min(1)
    ok = d < max_dist
    for lo, hi in avoid or []:
        ok &= (s < lo) | (s > hi)
    if not ok.any():
        return None
    return float(rng.choice(s[ok]) + rng.uniform(-0.5, 0.5))


class Placement:
    """The scene being populated and the helpers every actor family places agents with.

    None of the helpers draws random numbers: each family passes in the draws of its own
    generator, so the order of the draws is the families' alone.

    Attributes:
        lanes: lane name (``"M_fwd"``, ``"C_walk_l"``, ... see :class:`~nusc_flowgt.synthetic.roads.Lanes`)
            -> path in L.
        s_int: lane name -> arclength abeam the intersection center.
        ego: the ego's drive.
        placer: the acceptance test and the agents accepted so far.
        times: ``(T,)`` the placer's times (s, 0.1 s steps).
        duration: scene length (s).
        kf_xy: ``(K, 2)`` LiDAR positions in L at the keyframes.
        start_xy: ``(1, 2)`` LiDAR position in L at the scene start.
    """

    def __init__(self, lanes: Lanes, ego: EgoDrive, placer: Placer, duration: float) -> None:
        self.lanes = lanes.lanes
        self.s_int = lanes.s_int
        self.ego = ego
        self.placer = placer
        self.times = placer.times
        self.duration = duration
        self.kf_xy = placer.lidar_xy[placer.kf]
        self.start_xy = placer.lidar_xy[:1]

    def ego_s_on(self, lane: str, t: float) -> float:
        """Arclength on ``lane`` of the point nearest the ego origin at time ``t`` (s)."""
        i = int(np.clip(np.searchsorted(self.times, t), 0, len(self.times) - 1))
        return float(self.lanes[lane].project(self.placer.ego_xy[i:i + 1])[0])

    def attempt(self, make: Callable[[], list[Agent] | None], tries: int, max_dist: float, min_kf: int,
                margin: float) -> bool:
        """Up to ``tries`` candidates from ``make()``; the first accepted one is placed (True).

        ``max_dist, min_kf, margin``: as in :meth:`Placer.try_add`. A candidate of None (no room
        found) counts as a failed try.
        """
        for _ in range(tries):
            group = make()
            if group and self.placer.try_add(group, max_dist, min_kf, margin):
                return True
        return False

    def static_on(self, lane: str, s: float, category: str, size: Size, heading_offset: float = 0.0,
                  parked: bool = False, refl: float = 30.0, lateral: float = 0.0) -> Agent:
        """A standing agent at arclength ``s`` of ``lane``, ``lateral`` m to its left, yawed by ``heading_offset``."""
        pose_x, pose_y, pose_th, _ = self.lanes[lane].pose(s)
        x, y, th = float(pose_x), float(pose_y), float(pose_th)
        x, y = x - lateral * math.sin(th), y + lateral * math.cos(th)
        return Agent(category, size, Path(x, y, th, (1.0,), (0.0,)), 0.0, SpeedProfile.constant(0.0),
                     heading_offset=heading_offset, parked=parked, reflectivity=refl)

    def mover(self, lane: str, category: str, size: Size, profile: SpeedProfile, s_at: float, t_at: float,
              rider: bool = False, refl: float = 30.0, path: Path | None = None) -> Agent:
        """An agent on ``path`` (default: ``lane``'s) that is at arclength ``s_at`` at time ``t_at`` (s)."""
        u, _ = profile.at(np.array([t_at]))
        return Agent(category, size, path or self.lanes[lane], s_at - float(u[0]), profile, rider=rider,
                     reflectivity=refl)
