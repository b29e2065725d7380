"""A vectorised ray caster for a LIDAR_TOP-like spinning LiDAR (pure functions, no I/O).

The sensor has ``n_beams`` lasers at evenly spaced elevations and fires ``n_azimuth`` columns
per turn. Rays are numbered column-major, ``ray = column * n_beams + beam``: the order of the
points in a sweep file (azimuth first, then ring). The whole turn is cast at one instant (the
sweep's timestamp).

Scene geometry, all in the global frame: a ground plane and boxes ``(x, y, z, w, l, h, yaw)``
(yaw-only rotation). Each ray takes the nearest hit (occlusion). Boxes are culled per ray
column and beam range from their angular extent as seen from the sensor, so the slab test
runs on (ray, box) pairs that can possibly hit, not on all of them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF32, NDArrayF64, NDArrayFloat, NDArrayInt

#: Ray hit codes (``RayHits.hit``); values >= 0 are box indices.
HIT_NONE = -1
HIT_GROUND = -2


@dataclass(frozen=True)
class LidarModel:
    """Intrinsics and noise of the simulated LiDAR (HDL-32E-like, as LIDAR_TOP in nuScenes).

    Attributes:
        n_beams: lasers (rings); ring 0 is the lowest beam.
        elev_min_deg, elev_max_deg: elevation of the lowest / highest beam (degrees).
        n_azimuth: columns per turn.
        max_range, min_range: returns outside ``[min_range, max_range]`` metres are dropped.
        range_noise_std: standard deviation of the Gaussian range noise (metres).
        dropout_near, dropout_far: dropout probability at 0 m and at ``max_range`` (quadratic between).
        ground_reflectivity: intensity scale of the road surface.
    """

    n_beams: int = 32
    elev_min_deg: float = -30.67
    elev_max_deg: float = 10.67
    n_azimuth: int = 1084
    max_range: float = 80.0
    min_range: float = 0.8
    range_noise_std: float = 0.02
    dropout_near: float = 0.02
    dropout_far: float = 0.12
    ground_reflectivity: float = 12.0
    _dirs: NDArrayF64 = field(init=False, repr=False, compare=False)
    _soa: tuple[NDArrayF64, NDArrayF64, NDArrayF64] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        el = self.elevations()
        az = self.azimuths()
        ce = np.cos(el)
        d = np.stack([ce[None, :] * np.cos(az)[:, None], ce[None, :] * np.sin(az)[:, None],
                      np.broadcast_to(np.sin(el)[None, :], (len(az), len(el)))], axis=-1)
        object.__setattr__(self, "_dirs", d.reshape(-1, 3))
        object.__setattr__(self, "_soa", tuple(np.ascontiguousarray(d.reshape(-1, 3)[:, i]) for i in range(3)))

    @property
    def n_rays(self) -> int:
        """Rays per turn (``n_azimuth * n_beams``)."""
        return self.n_azimuth * self.n_beams

    @property
    def d_elev(self) -> float:
        """Elevation step between beams (radians)."""
        return math.radians(self.elev_max_deg - self.elev_min_deg) / (self.n_beams - 1)

    @property
    def d_az(self) -> float:
        """Azimuth step between columns (radians)."""
        return 2 * math.pi / self.n_azimuth

    def elevations(self) -> NDArrayF64:
        """``(n_beams,)`` beam elevations (radians), ring order."""
        result: NDArrayF64 = np.radians(np.linspace(self.elev_min_deg, self.elev_max_deg, self.n_beams))
        return result

    def azimuths(self) -> NDArrayF64:
        """``(n_azimuth,)`` column azimuths in the sensor frame (radians, ``atan2(y, x)``), from -pi."""
        return -np.pi + (np.arange(self.n_azimuth) + 0.5) * self.d_az

    def directions(self) -> NDArrayF64:
        """``(n_rays, 3)`` unit ray directions in the sensor frame, ray order."""
        return self._dirs


@dataclass(frozen=True)
class RayHits:
    """Nearest hit of every ray of one turn.

    Attributes:
        range: ``(R,)`` float64 distance to the hit (``inf`` where nothing within ``max_range``).
        hit: ``(R,)`` int32 box index, :data:`HIT_GROUND` or :data:`HIT_NONE`.
        cos_incidence: ``(R,)`` float64 cosine between the ray and the surface normal (0 where none).
        n_crossing: ``(B,)`` int64 rays whose line crosses box b within range (before occlusion).
        n_nearest: ``(B,)`` int64 rays for which box b is the nearest hit.
    """

    range: NDArrayF64
    hit: NDArrayInt
    cos_incidence: NDArrayF64
    n_crossing: NDArrayInt
    n_nearest: NDArrayInt


def box_corners(boxes: NDArrayFloat) -> NDArrayF64:
    """``(B, 8, 3)`` corners of yaw-only boxes ``(B, 7)`` ``(x, y, z, w, l, h, yaw)``."""
    b = np.asarray(boxes, dtype=np.float64)
    sx = np.array([1, 1, 1, 1, -1, -1, -1, -1], dtype=np.float64)
    sy = np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64)
    sz = np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64)
    lx = sx[None] * b[:, 4:5] / 2
    ly = sy[None] * b[:, 3:4] / 2
    lz = sz[None] * b[:, 5:6] / 2
    c, s = np.cos(b[:, 6:7]), np.sin(b[:, 6:7])
    return np.stack([b[:, 0:1] + c * lx - s * ly, b[:, 1:2] + s * lx + c * ly, b[:, 2:3] + lz], axis=-1)


def _box_ray_ranges(model: LidarModel, lidar_R_global: NDArrayF64, origin: NDArrayF64,
                    boxes: NDArrayF64) -> tuple[NDArrayInt, NDArrayInt, NDArrayInt, NDArrayInt]:
    """Column start, column count, first and last beam of the rays that may hit each box."""
    corners = (box_corners(boxes) - origin) @ lidar_R_global.T            # (B, 8, 3) sensor frame
    center = (boxes[:, :3] - origin) @ lidar_R_global.T                   # (B, 3)
    r_c = np.hypot(center[:, 0], center[:, 1])
    r_box = 0.5 * np.sqrt((boxes[:, 3:6] ** 2).sum(1))                     # bounding sphere radius
    r_min = np.maximum(r_c - r_box, 1e-3)
    r_max = r_c + r_box
    # azimuth interval of the corners, relative to the center's azimuth
    az_c = np.arctan2(center[:, 1], center[:, 0])
    az = np.arctan2(corners[..., 1], corners[..., 0])
    rel = np.pi - np.mod(np.pi - (az - az_c[:, None]), 2 * np.pi)
    lo, hi = az_c + rel.min(1), az_c + rel.max(1)
    around = (r_c <= r_box) | (hi - lo > np.pi - 1e-3)                       # sensor may be inside
    c0 = np.floor((lo + np.pi) / model.d_az - 0.5).astype(np.int64)
    c1 = np.ceil((hi + np.pi) / model.d_az - 0.5).astype(np.int64)
    ncol = np.where(around, model.n_azimuth, np.minimum(c1 - c0 + 1, model.n_azimuth))
    c0 = np.where(around, 0, c0)
    # elevation interval: extreme z at corners, extreme elevation at the nearest / farthest radius
    zmin, zmax = corners[..., 2].min(1), corners[..., 2].max(1)
    e_hi = np.where(zmax > 0, np.arctan2(zmax, r_min), np.arctan2(zmax, r_max))
    e_lo = np.where(zmin < 0, np.arctan2(zmin, r_min), np.arctan2(zmin, r_max))
    e_hi = np.where(around, np.pi / 2, e_hi)
    e_lo = np.where(around, -np.pi / 2, e_lo)
    e0 = math.radians(model.elev_min_deg)
    b0 = np.clip(np.floor((e_lo - e0) / model.d_elev), 0, model.n_beams).astype(np.int64)
    b1 = np.clip(np.ceil((e_hi - e0) / model.d_elev), -1, model.n_beams - 1).astype(np.int64)
    far = r_min > model.max_range
    ncol = np.where(far | (b1 < b0), 0, ncol)
    return c0, ncol, b0, b1


def cast(model: LidarModel, global_T_lidar: NDArrayFloat, boxes: NDArrayFloat,
         ground_plane: NDArrayFloat | None) -> RayHits:
    """Cast one turn of rays against a ground plane and boxes (nearest hit per ray).

    Args:
        model: the sensor.
        global_T_lidar: ``(4, 4)`` sensor pose at the sweep time.
        boxes: ``(B, 7)`` global boxes ``(x, y, z, w, l, h, yaw)``.
        ground_plane: ``(4,)`` ``(nx, ny, nz, c)``, unit normal pointing up, plane ``n . p = c``;
            ``None`` for no ground.

    Returns:
        :class:`RayHits` for the ``model.n_rays`` rays.
    """
    g = np.asarray(global_T_lidar, dtype=np.float64)
    rot, origin = g[:3, :3], g[:3, 3]
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    n_rays = model.n_rays
    # ray directions in the global frame, one contiguous array per axis (fast 1-D gathers)
    sx, sy, sz = model._soa
    dx = rot[0, 0] * sx + rot[0, 1] * sy + rot[0, 2] * sz
    dy = rot[1, 0] * sx + rot[1, 1] * sy + rot[1, 2] * sz
    dz = rot[2, 0] * sx + rot[2, 1] * sy + rot[2, 2] * sz
    best = np.full(n_rays, np.inf)
    hit = np.full(n_rays, HIT_NONE, dtype=np.int32)
    cos_inc = np.zeros(n_rays)
    if ground_plane is not None:
        _hit_ground(model, np.asarray(ground_plane, dtype=np.float64), origin, (dx, dy, dz), best, hit, cos_inc)
    n_boxes = len(boxes)
    n_cross: NDArrayInt = np.zeros(n_boxes, dtype=np.int64)
    n_near: NDArrayInt = np.zeros(n_boxes, dtype=np.int64)
    if n_boxes:
        box_id, ray = _ray_box_pairs(model, *_box_ray_ranges(model, rot.T, origin, boxes))
        if len(box_id):
            n_cross, n_near = _hit_boxes(model, origin, boxes, (dx, dy, dz), box_id, ray, best, hit, cos_inc)
    best[~np.isfinite(best) | (best > model.max_range)] = np.inf
    return RayHits(range=best, hit=hit, cos_incidence=cos_inc, n_crossing=n_cross, n_nearest=n_near)


def _hit_ground(model: LidarModel, plane: NDArrayF64, origin: NDArrayF64,
                dirs: tuple[NDArrayF64, NDArrayF64, NDArrayF64], best: NDArrayF64, hit: NDArrayInt,
                cos_inc: NDArrayF64) -> None:
    """Intersect every ray with the ground plane, writing the hits into ``best, hit, cos_inc``.

    Args:
        model: the sensor.
        plane: ``(4,)`` ``(nx, ny, nz, c)`` ground plane in the global frame (unit normal up).
        origin: ``(3,)`` sensor position (global).
        dirs: ``dx, dy, dz``, each ``(R,)``: global ray directions.
        best, hit, cos_inc: ``(R,)`` range, hit code and incidence cosine of each ray (updated in place).
    """
    dx, dy, dz = dirs
    nd = plane[0] * dx + plane[1] * dy + plane[2] * dz
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = (plane[3] - plane[:3] @ origin) / nd
    ok = (nd < -1e-9) & (tg > 0) & (tg <= model.max_range)
    best[ok] = tg[ok]
    hit[ok] = HIT_GROUND
    cos_inc[ok] = -nd[ok]


def _ray_box_pairs(model: LidarModel, c0: NDArrayInt, ncol: NDArrayInt, b0: NDArrayInt,
                   b1: NDArrayInt) -> tuple[NDArrayInt, NDArrayInt]:
    """The (ray, box) pairs to test: for box b, columns ``c0..c0+ncol-1`` (wrapping) x beams ``b0..b1``.

    Args:
        model: the sensor.
        c0, ncol, b0, b1: ``(B,)`` each, from :func:`_box_ray_ranges`.

    Returns:
        ``box_id, ray``: ``(P,)`` int64 each, box index and ray index of every pair.
    """
    nbeam = np.maximum(b1 - b0 + 1, 0)
    count = ncol * nbeam
    total = int(count.sum())
    box_id = np.repeat(np.arange(len(c0)), count)
    start = np.cumsum(count) - count
    k = np.arange(total) - start[box_id]
    nbr = nbeam[box_id]
    kc = k // nbr
    col = c0[box_id] + kc
    col[col >= model.n_azimuth] -= model.n_azimuth
    ray = col * model.n_beams + b0[box_id] + (k - kc * nbr)
    return box_id, ray


def _hit_boxes(model: LidarModel, origin: NDArrayF64, boxes: NDArrayF64,
               dirs: tuple[NDArrayF64, NDArrayF64, NDArrayF64], box_id: NDArrayInt, ray: NDArrayInt,
               best: NDArrayF64, hit: NDArrayInt, cos_inc: NDArrayF64) -> tuple[NDArrayInt, NDArrayInt]:
    """Slab-test the (ray, box) pairs; the nearest hits (nearer than ``best``) update ``best, hit, cos_inc``.

    Args:
        model: the sensor.
        origin: ``(3,)`` sensor position (global).
        boxes: ``(B, 7)`` global boxes ``(x, y, z, w, l, h, yaw)``.
        dirs: ``dx, dy, dz``, each ``(R,)``: global ray directions.
        box_id, ray: ``(P,)`` the pairs, from :func:`_ray_box_pairs` (``P > 0``).
        best, hit, cos_inc: ``(R,)`` range, hit code and incidence cosine of each ray (updated in place).

    Returns:
        ``n_crossing, n_nearest``: ``(B,)`` int64 each, as in :class:`RayHits`.
    """
    n_boxes = len(boxes)
    dx, dy, dz = dirs
    # slab test in each box's frame (yaw-only rotation), per axis on 1-D arrays
    cyaw, syaw = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    rx, ry, rz = origin[0] - boxes[:, 0], origin[1] - boxes[:, 1], origin[2] - boxes[:, 2]
    ox_b, oy_b = cyaw * rx + syaw * ry, -syaw * rx + cyaw * ry
    cb, sb = cyaw[box_id], syaw[box_id]
    gx, gy, gz = dx[ray], dy[ray], dz[ray]
    lx = cb * gx + sb * gy
    ly = cb * gy - sb * gx
    with np.errstate(divide="ignore", invalid="ignore"):
        tmins, tmaxs = [], []
        for ld, o_b, half in ((lx, ox_b, boxes[:, 4] / 2), (ly, oy_b, boxes[:, 3] / 2),
                              (gz, rz, boxes[:, 5] / 2)):
            inv = 1.0 / ld
            ob, hb = o_b[box_id], half[box_id]
            t1 = (-hb - ob) * inv
            t2 = (hb - ob) * inv
            tmins.append(np.minimum(t1, t2))
            tmaxs.append(np.maximum(t1, t2))
    tnear = np.maximum(np.maximum(tmins[0], tmins[1]), tmins[2])
    tfar = np.minimum(np.minimum(tmaxs[0], tmaxs[1]), tmaxs[2])
    ok = (tnear <= tfar) & (tnear > 0) & (tnear <= model.max_range)
    sel = np.nonzero(ok)[0]
    box_ok, ray_ok, t_ok = box_id[sel], ray[sel], tnear[sel]
    n_cross = np.bincount(box_ok, minlength=n_boxes).astype(np.int64)
    np.minimum.at(best, ray_ok, t_ok)
    win = t_ok == best[ray_ok]
    w = sel[win]
    hit[ray[w]] = box_id[w]
    # the entry face is the axis whose slab is entered last
    tw = tnear[w]
    cos_inc[ray[w]] = np.where(tmins[0][w] == tw, np.abs(lx[w]),
                               np.where(tmins[1][w] == tw, np.abs(ly[w]), np.abs(gz[w])))
    n_near = np.bincount(hit[hit >= 0], minlength=n_boxes).astype(np.int64)
    return n_cross, n_near


def sample_returns(model: LidarModel, hits: RayHits, reflectivity: NDArrayFloat,
                   rng: np.random.Generator) -> tuple[NDArrayF32, NDArrayInt, NDArrayBool]:
    """Turn ray hits into a noisy point cloud in the sensor frame.

    Range noise is Gaussian, dropout grows quadratically with range, intensity is
    ``reflectivity * (0.3 + 0.7 cos_incidence) / (1 + (r / 60)^2)`` plus noise, rounded to an
    integer in ``[0, 255]``. The generator is advanced by the same amount whatever the hits are.

    Args:
        model: the sensor.
        hits: the cast result.
        reflectivity: ``(B,)`` intensity scale of each box.
        rng: random generator (consumed: 3 draws of ``n_rays``).

    Returns:
        points: ``(N, 5)`` float32 ``x, y, z, intensity, ring`` in the sensor frame, ray order.
        hit: ``(N,)`` int32 box index or :data:`HIT_GROUND` of each point.
        keep: ``(R,)`` bool, which rays produced a point.
    """
    n = model.n_rays
    noise = rng.standard_normal(n, dtype=np.float32) * np.float32(model.range_noise_std)
    u_drop = rng.random(n, dtype=np.float32)
    i_noise = rng.standard_normal(n, dtype=np.float32)
    r = hits.range + noise
    frac = np.where(np.isfinite(hits.range), hits.range / model.max_range, 1.0)
    p_drop = model.dropout_near + (model.dropout_far - model.dropout_near) * frac ** 2
    keep = np.isfinite(hits.range) & (u_drop >= p_drop) & (r >= model.min_range) & (r <= model.max_range)
    idx = np.nonzero(keep)[0]
    h = hits.hit[idx]
    refl = np.asarray(reflectivity, dtype=np.float64)
    base = np.where(h >= 0, refl[np.maximum(h, 0)] if len(refl) else 0.0, model.ground_reflectivity)
    rr = r[idx]
    inten = base * (0.3 + 0.7 * hits.cos_incidence[idx]) / (1.0 + (rr / 60.0) ** 2) + 1.5 * i_noise[idx]
    inten = np.clip(np.rint(inten), 0, 255)
    pts = np.empty((len(idx), 5), dtype=np.float32)
    for a in range(3):
        pts[:, a] = model._soa[a][idx] * rr
    pts[:, 3] = inten
    pts[:, 4] = idx % model.n_beams
    return pts, h.astype(np.int32), keep
