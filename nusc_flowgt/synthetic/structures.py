"""Static structures of a synthetic scene: buildings, low walls and poles along the roads.

They line both sides of both roads wherever a road comes within 115 m of the ego's route, set
back beyond the sidewalks and clear of the road surfaces and of each other. Boxes are in the
scene's local frame ``L``, ``(x, y, z, w, l, h, yaw)``, sunk into the ground a little.
"""
from __future__ import annotations

import math

import numpy as np

from nusc_flowgt._types import NDArrayF64, NDArrayU8
from nusc_flowgt.geometry import box_corners_bev
from nusc_flowgt.synthetic.paths import Path
from nusc_flowgt.synthetic.placement import bev_overlap
from nusc_flowgt.synthetic.roads import Lanes
from nusc_flowgt.synthetic.state import STATIC_BUILDING, STATIC_POLE, STATIC_WALL


def static_structures(rng: np.random.Generator, lanes: Lanes, ego_xy: NDArrayF64,
                      world_ground: tuple[float, float, float]) -> tuple[NDArrayF64, NDArrayU8, NDArrayF64]:
    """Buildings and walls along both sides of both roads, poles along the sidewalks.

    Along each road and side in turn (where the road is within 115 m of the ego): a row of
    buildings (85 %) and low walls (:func:`_building_row`), then a row of poles (:func:`_pole_row`).

    Args:
        rng: the scene's generator.
        lanes: the roads.
        ego_xy: ``(T, 2)`` ego positions in L over the scene.
        world_ground: ``(a, b, c)``, the ground ``z = a x + b y + c`` in L.

    Returns:
        ``boxes`` ``(S, 7)`` in L, ``kinds`` ``(S,)`` uint8 ``STATIC_*`` codes, ``reflectivity`` ``(S,)``.
    """
    placed = _Structures(np.concatenate([lanes.main.sample(1.0)[1], lanes.cross.sample(1.0)[1]]), world_ground)
    for road in (lanes.main, lanes.cross):
        s_all, p_all = road.sample(2.0)
        near = np.sqrt(((p_all[:, None] - ego_xy[None]) ** 2).sum(-1)).min(1) < 115.0
        if not near.any():
            continue
        s_lo, s_hi = float(s_all[near].min()), float(s_all[near].max())
        for side in (-1.0, 1.0):
            _building_row(rng, road, side, s_lo, s_hi, placed)
            _pole_row(rng, road, side, s_lo, s_hi, placed)
    if not placed.boxes:
        return np.zeros((0, 7)), np.zeros(0, np.uint8), np.zeros(0)
    return np.stack(placed.boxes), np.asarray(placed.kinds, np.uint8), np.asarray(placed.refl, np.float64)


class _Structures:
    """The structures accepted so far, and the tests a new one must pass.

    Attributes:
        road_pts: ``(P, 2)`` points along both road centerlines (1 m apart, L).
        ground: ``(a, b, c)``, the ground ``z = a x + b y + c``.
        boxes, kinds, refl: the accepted ``(7,)`` boxes in L, their ``STATIC_*`` codes and reflectivities.
    """

    def __init__(self, road_pts: NDArrayF64, ground: tuple[float, float, float]) -> None:
        self.road_pts = road_pts
        self.ground = ground
        self.boxes: list[NDArrayF64] = []
        self.kinds: list[int] = []
        self.refl: list[float] = []

    def ground_z(self, x: float, y: float) -> float:
        """Ground height at ``(x, y)`` in L."""
        a, b, c = self.ground
        return a * x + b * y + c

    def fits(self, box: NDArrayF64, min_d: float) -> bool:
        """Whether ``box`` (``(7,)``, L) keeps ``min_d`` m from the road centerlines (at its corners, edge
        midpoints and center) and overlaps no accepted structure."""
        corners = box_corners_bev(box[None])[0]
        pts = np.concatenate([corners, 0.5 * (corners + np.roll(corners, 1, 0)), box[None, :2]])
        d = np.sqrt(((pts[:, None] - self.road_pts[None]) ** 2).sum(-1)).min()
        if not bool(d >= min_d):
            return False
        if not self.boxes:
            return True
        bb = np.stack(self.boxes)
        return not bool(bev_overlap(box[[0, 1, 3, 4, 6]][None], bb[:, [0, 1, 3, 4, 6]]).any())

    def add(self, box: NDArrayF64, kind: int, refl: float) -> None:
        """Accept ``box`` of ``kind`` with reflectivity ``refl``."""
        self.boxes.append(box)
        self.kinds.append(kind)
        self.refl.append(refl)


def _building_row(rng: np.random.Generator, road: Path, side: float, s_lo: float, s_hi: float,
                  placed: _Structures) -> None:
    """Buildings (8-30 m long, 5-22 m tall, set back 10.9-15 m) and low walls (15 %, at 10.2-10.8 m)
    along ``road`` from arclength ``s_lo`` to ``s_hi`` on ``side`` (+1 left, -1 right), 1-8 m apart
    (15 % of gaps 10-16 m); one reaching a road surface or an earlier structure is dropped."""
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
        zc = placed.ground_z(cx, cy)
        box = np.array([cx, cy, zc + (h - 1.0) / 2, depth, ln, h + 1.0, th])  # 1 m below ground
        if placed.fits(box, 10.0 if kind == STATIC_WALL else 10.4):
            placed.add(box, kind, rf)
        s += ln + (rng.uniform(1.0, 8.0) if rng.random() < 0.85 else rng.uniform(10.0, 16.0))


def _pole_row(rng: np.random.Generator, road: Path, side: float, s_lo: float, s_hi: float,
              placed: _Structures) -> None:
    """Poles (street lights, sign posts; 4-8 m tall) on the sidewalk of ``road`` on ``side``, 9.6 m
    from the centerline, every 18-30 m from arclength ``s_lo`` to ``s_hi``."""
    s = s_lo + rng.uniform(0, 10)
    while s < s_hi:
        pose_x, pose_y, pose_th, _ = road.pose(s)
        x, y, th = float(pose_x), float(pose_y), float(pose_th)
        px, py = x - side * 9.6 * math.sin(th), y + side * 9.6 * math.cos(th)
        h = rng.uniform(4.0, 8.0)
        zc = placed.ground_z(px, py)
        box = np.array([px, py, zc + (h - 0.5) / 2, 0.3, 0.3, h + 0.5, th])
        if placed.fits(box, 7.0):
            placed.add(box, STATIC_POLE, rng.uniform(40, 90))
        s += rng.uniform(18.0, 30.0)
