"""Box math of the GT database (pure numpy): yaw boxes as transforms, footprint overlap, containment.

Boxes are ``(..., 7)`` arrays ``x, y, z, w, l, h, yaw`` (nuScenes size order; ``l`` along the box's
x axis, ``w`` along its y axis; see :mod:`nusc_flowgt.geometry`). The *box frame* of a box is the
frame with origin at its center, x along its heading and z up: ``W_T_box = [Rz(yaw) | center]``.
A box whose values are NaN is "no box" everywhere in this module: it overlaps nothing and
contains nothing.
"""
from __future__ import annotations

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF64, NDArrayFloat
from nusc_flowgt.geometry import make_transform, yaw_from_rotmat


def rotz(yaw: NDArrayFloat | float) -> NDArrayF64:
    """``(..., 3, 3)`` rotations by ``yaw`` radians about +z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.zeros(yaw.shape + (3, 3), dtype=np.float64)
    r[..., 0, 0] = c
    r[..., 0, 1] = -s
    r[..., 1, 0] = s
    r[..., 1, 1] = c
    r[..., 2, 2] = 1.0
    return r


def box_to_transform(boxes: NDArrayFloat) -> NDArrayF64:
    """``W_T_box`` of ``(..., 7)`` boxes: ``(..., 4, 4)`` float64 (NaN where the box is NaN)."""
    b = np.asarray(boxes, dtype=np.float64)
    return make_transform(rotz(b[..., 6]), b[..., :3])


def transform_to_box(W_T_box: NDArrayFloat, sizes: NDArrayFloat) -> NDArrayF64:
    """Inverse of :func:`box_to_transform`: ``(..., 7)`` boxes from ``(..., 4, 4)`` transforms.

    Args:
        W_T_box: ``(..., 4, 4)`` box poses; only their heading about z is kept.
        sizes: ``(..., 3)`` ``w, l, h`` (broadcast).
    """
    t = np.asarray(W_T_box, dtype=np.float64)
    sizes = np.broadcast_to(np.asarray(sizes, dtype=np.float64), t.shape[:-2] + (3,))
    return np.concatenate([t[..., :3, 3], sizes, yaw_from_rotmat(t[..., :3, :3])[..., None]], axis=-1)


def wrap_angle(a: NDArrayFloat) -> NDArrayF64:
    """Angles wrapped to ``[-pi, pi)``."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


def bev_overlap(a: NDArrayFloat, b: NDArrayFloat, margin: float = 0.0) -> NDArrayBool:
    """Whether the rotated footprints of boxes ``a`` and ``b`` overlap (separating-axis test).

    Each footprint is enlarged by ``margin`` metres on every side before the test. Footprints
    that only touch count as overlapping. Broadcasts: ``a`` ``(..., 7)`` and ``b`` ``(..., 7)``
    give ``(...)`` bool. A NaN box overlaps nothing.

    Two rectangles are disjoint iff some edge normal of either separates them: for an axis ``u``
    of ``a``, ``|d . u| > r_a(u) + r_b(u)`` with ``d`` the center offset, ``r_a(u)`` the half
    extent of ``a`` along ``u`` and ``r_b(u) = hl_b |u . x_b| + hw_b |u . y_b|``.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d = b[..., :2] - a[..., :2]
    ca, sa = np.cos(a[..., 6]), np.sin(a[..., 6])
    cb, sb = np.cos(b[..., 6]), np.sin(b[..., 6])
    hla, hwa = a[..., 4] / 2 + margin, a[..., 3] / 2 + margin
    hlb, hwb = b[..., 4] / 2 + margin, b[..., 3] / 2 + margin
    # cos of the angle between the x axes and sin of it: |xa . xb| = |cos|, |xa . yb| = |sin|, ...
    cab = np.abs(ca * cb + sa * sb)
    sab = np.abs(sa * cb - ca * sb)
    sep = np.abs(d[..., 0] * ca + d[..., 1] * sa) > hla + hlb * cab + hwb * sab      # axis x_a
    sep |= np.abs(-d[..., 0] * sa + d[..., 1] * ca) > hwa + hlb * sab + hwb * cab    # axis y_a
    sep |= np.abs(d[..., 0] * cb + d[..., 1] * sb) > hlb + hla * cab + hwa * sab     # axis x_b
    sep |= np.abs(-d[..., 0] * sb + d[..., 1] * cb) > hwb + hla * sab + hwa * cab    # axis y_b
    valid = np.isfinite(a).all(axis=-1) & np.isfinite(b).all(axis=-1)
    result: NDArrayBool = ~sep & valid
    return result


def points_in_box(points: NDArrayFloat, box: NDArrayFloat, margin: float = 0.0,
                  margin_below: float | None = None) -> NDArrayBool:
    """Whether ``(N, >=3)`` points lie inside ``(7,)`` or per-point ``(N, 7)`` boxes, enlarged by ``margin``
    on the sides and the top and by ``margin_below`` (None = ``margin``) under the bottom.

    The box is yaw-only (a box of :class:`nusc_flowgt.sample.Sample`). Returns ``(N,)`` bool; all False for
    a NaN box.
    """
    p = np.asarray(points, dtype=np.float64)[:, :3]
    b = np.asarray(box, dtype=np.float64)
    d = p - b[..., :3]
    c, s = np.cos(b[..., 6]), np.sin(b[..., 6])
    lx = d[:, 0] * c + d[:, 1] * s
    ly = -d[:, 0] * s + d[:, 1] * c
    below = margin if margin_below is None else margin_below
    with np.errstate(invalid="ignore"):
        result: NDArrayBool = ((np.abs(lx) <= b[..., 4] / 2 + margin) & (np.abs(ly) <= b[..., 3] / 2 + margin)
                               & (d[:, 2] <= b[..., 5] / 2 + margin) & (-d[:, 2] <= b[..., 5] / 2 + below))
        return result
