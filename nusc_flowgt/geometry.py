"""Rigid-transform and quaternion math on arrays (pure functions, no I/O).

Conventions (docs/design.md section 2):

* A transform is a ``(4, 4)`` (or batched ``(..., 4, 4)``) float64 matrix named ``dst_T_src``;
  it maps points expressed in ``src`` into ``dst``. Compose by matching names:
  ``a_T_c = a_T_b @ b_T_c``.
* Quaternions are ``(..., 4)`` arrays in nuScenes order ``(w, x, y, z)``.
* Boxes are ``(x, y, z, w, l, h, yaw)``: center, nuScenes size (width along the box's y axis,
  length along its x axis, height along z), heading about z.

Same bits on every machine: products of matrices are :func:`matmul` (elementwise multiplies and adds
in a fixed order) rather than ``@`` / ``einsum``, whose BLAS kernels are chosen per CPU (OpenBLAS
picks Haswell, SkylakeX, Zen, ... code that sums in other orders, with or without FMA); and the
transcendental functions of the build's path come from :mod:`nusc_flowgt._libm` (the C library's,
value by value) rather than numpy's, which on CPUs with AVX-512 switch to SIMD approximations that
differ in the last bit.
"""
from __future__ import annotations

import numpy as np

from nusc_flowgt._libm import arccos, arctan2, sin
from nusc_flowgt._types import NDArrayF64, NDArrayFloat


def matmul(a: NDArrayFloat, b: NDArrayFloat) -> NDArrayF64:
    """``a @ b`` of ``(..., n, k)`` and ``(..., k, m)`` float64 matrices (batch axes broadcast), each
    entry summed as ``((a0 b0 + a1 b1) + a2 b2) + ...``: the same bits on every CPU (no BLAS, no FMA).

    Returns:
        ``(..., n, m)`` float64.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim < 2 or b.ndim < 2 or a.shape[-1] != b.shape[-2]:
        raise ValueError(f"matmul of shapes {a.shape} and {b.shape}")
    out = a[..., :, 0, None] * b[..., None, 0, :]
    for j in range(1, a.shape[-1]):
        out = out + a[..., :, j, None] * b[..., None, j, :]
    return out


def quat_to_rotmat(q: NDArrayFloat) -> NDArrayF64:
    """Rotation matrices from unit quaternions.

    Args:
        q: ``(..., 4)`` quaternions ``(w, x, y, z)``; normalised here.

    Returns:
        ``(..., 3, 3)`` rotation matrices.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3), dtype=np.float64)
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def rotmat_to_quat(r: NDArrayFloat) -> NDArrayF64:
    """Unit quaternions ``(w, x, y, z)`` with ``w >= 0`` from rotation matrices.

    Args:
        r: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(..., 4)`` quaternions.
    """
    r = np.asarray(r, dtype=np.float64)
    shape = r.shape[:-2]
    m = r.reshape(-1, 3, 3)
    q = np.empty((m.shape[0], 4), dtype=np.float64)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Branch-free choice of the largest pivot (Shepperd's method).
    cands = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    piv = np.argmax(cands, axis=1)
    for k in range(4):
        sel = piv == k
        if not np.any(sel):
            continue
        a = m[sel]
        if k == 0:
            s = np.sqrt(1.0 + tr[sel]) * 2
            q[sel] = np.stack([0.25 * s, (a[:, 2, 1] - a[:, 1, 2]) / s,
                               (a[:, 0, 2] - a[:, 2, 0]) / s, (a[:, 1, 0] - a[:, 0, 1]) / s], axis=1)
        elif k == 1:
            s = np.sqrt(1.0 + a[:, 0, 0] - a[:, 1, 1] - a[:, 2, 2]) * 2
            q[sel] = np.stack([(a[:, 2, 1] - a[:, 1, 2]) / s, 0.25 * s,
                               (a[:, 0, 1] + a[:, 1, 0]) / s, (a[:, 0, 2] + a[:, 2, 0]) / s], axis=1)
        elif k == 2:
            s = np.sqrt(1.0 + a[:, 1, 1] - a[:, 0, 0] - a[:, 2, 2]) * 2
            q[sel] = np.stack([(a[:, 0, 2] - a[:, 2, 0]) / s, (a[:, 0, 1] + a[:, 1, 0]) / s,
                               0.25 * s, (a[:, 1, 2] + a[:, 2, 1]) / s], axis=1)
        else:
            s = np.sqrt(1.0 + a[:, 2, 2] - a[:, 0, 0] - a[:, 1, 1]) * 2
            q[sel] = np.stack([(a[:, 1, 0] - a[:, 0, 1]) / s, (a[:, 0, 2] + a[:, 2, 0]) / s,
                               (a[:, 1, 2] + a[:, 2, 1]) / s, 0.25 * s], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(shape + (4,))


def quat_from_yaw(yaw: NDArrayFloat | float) -> NDArrayF64:
    """Quaternions ``(..., 4)`` of rotations by ``yaw`` radians about +z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    q = np.zeros(yaw.shape + (4,), dtype=np.float64)
    q[..., 0] = np.cos(yaw / 2)
    q[..., 3] = np.sin(yaw / 2)
    return q


def yaw_from_rotmat(r: NDArrayFloat) -> NDArrayF64:
    """Heading about z of ``(..., 3, 3)`` rotations: the angle of the rotated x axis in the xy plane."""
    r = np.asarray(r, dtype=np.float64)
    return arctan2(r[..., 1, 0], r[..., 0, 0])


def yaw_from_quat(q: NDArrayFloat) -> NDArrayF64:
    """Heading about z of ``(..., 4)`` quaternions (same definition as the devkit's ``quaternion_yaw``)."""
    return yaw_from_rotmat(quat_to_rotmat(q))


def make_transform(rotation: NDArrayFloat, translation: NDArrayFloat) -> NDArrayF64:
    """Build ``(..., 4, 4)`` transforms from ``(..., 3, 3)`` rotations and ``(..., 3)`` translations."""
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    shape = np.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    t = np.zeros(shape + (4, 4), dtype=np.float64)
    t[..., :3, :3] = rotation
    t[..., :3, 3] = translation
    t[..., 3, 3] = 1.0
    return t


def transform_from_pose(translation: NDArrayFloat, rotation_wxyz: NDArrayFloat) -> NDArrayF64:
    """``(..., 4, 4)`` transform from a nuScenes pose record (translation ``(..., 3)``, rotation ``(..., 4)``).

    For an ``ego_pose`` record this is ``global_T_ego``; for a ``calibrated_sensor`` record it is
    ``ego_T_sensor``; for a ``sample_annotation`` it is ``global_T_object``.
    """
    return make_transform(quat_to_rotmat(rotation_wxyz), translation)


def inv_transform(t: NDArrayFloat) -> NDArrayF64:
    """Inverse of rigid ``(..., 4, 4)`` transforms (``src_T_dst`` from ``dst_T_src``), exact for SE(3)."""
    t = np.asarray(t, dtype=np.float64)
    out = np.zeros(t.shape, dtype=np.float64)   # not make_transform: its broadcasting costs more than the math
    out[..., :3, :3] = np.swapaxes(t[..., :3, :3], -1, -2)
    out[..., :3, 3] = -matmul(out[..., :3, :3], t[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def transform_points(dst_T_src: NDArrayFloat, points: NDArrayFloat) -> NDArrayF64:
    """Map ``(N, 3)`` points (or ``(N, >=3)``, extra columns ignored) from ``src`` to ``dst``.

    Returns ``(N, 3)`` float64.
    """
    t = np.asarray(dst_T_src, dtype=np.float64)
    p = np.asarray(points)[:, :3].astype(np.float64, copy=False)
    return matmul(p, t[:3, :3].T) + t[:3, 3]


def slerp(q0: NDArrayFloat, q1: NDArrayFloat, amount: NDArrayFloat) -> NDArrayF64:
    """Spherical linear interpolation of unit quaternions, shortest arc.

    ``amount`` 0 gives ``q0``, 1 gives ``q1``; values outside ``[0, 1]`` extrapolate along the
    same great circle (constant angular rate). Same result as ``pyquaternion.Quaternion.slerp``
    inside ``[0, 1]``.

    Args:
        q0, q1: ``(..., 4)`` quaternions ``(w, x, y, z)``.
        amount: ``(...)`` interpolation fractions (broadcast).

    Returns:
        ``(..., 4)`` unit quaternions.
    """
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    q0 = q0 / np.linalg.norm(q0, axis=-1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    a = np.asarray(amount, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = arccos(dot)
    sin_t = sin(theta)
    small = sin_t < 1e-9
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - a, sin((1.0 - a) * theta) / safe)
    w1 = np.where(small, a, sin(a * theta) / safe)
    q = w0 * q0 + w1 * q1
    result: NDArrayF64 = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return result


def box_corners_bev(boxes: NDArrayFloat) -> NDArrayF64:
    """Footprint corners of ``(M, 7)`` boxes ``(x, y, z, w, l, h, yaw)``: ``(M, 4, 2)``, counter-clockwise."""
    b = np.asarray(boxes, dtype=np.float64)
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    hl, hw = b[:, 4] / 2, b[:, 3] / 2
    local = np.stack([np.stack([hl, hw], 1), np.stack([-hl, hw], 1),
                      np.stack([-hl, -hw], 1), np.stack([hl, -hw], 1)], axis=1)  # (M,4,2) as (along l, along w)
    x = local[..., 0] * c[:, None] - local[..., 1] * s[:, None] + b[:, None, 0]
    y = local[..., 0] * s[:, None] + local[..., 1] * c[:, None] + b[:, None, 1]
    corners = np.stack([x, y], axis=-1)
    result: NDArrayF64 = corners[:, [3, 0, 1, 2]]  # start at (+l, -w): CCW order
    return result
