"""Motion of the boxes (docs/design.md section 3): rectification transforms ``R = W_T_O(t) @ inv(W_T_O(t-k))``,
the dynamic flag's measure (:func:`center_displacement`) and the flow ``o = R @ p - p`` of member points
(:func:`flow_table`, :func:`point_flows`).

A build evaluates the flows through the flow table of :class:`~nusc_flowgt.gt.labels.LabelPlan` (with
``q`` = the box centre); :func:`point_flows` does the same for points already in W. The loops are
compiled (:mod:`nusc_flowgt.gt._kernels`); the arithmetic of each is given in its function's docstring.
"""
from __future__ import annotations

from typing import Final

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF32, NDArrayF64, NDArrayFloat, NDArrayInt
from nusc_flowgt.gt import _kernels
from nusc_flowgt.gt.membership import kernel_points

#: Coefficients of :func:`flow_table` (``R - I`` entries, rad; ``R q + t - q``, m) below this are
#: rounding noise (a static box's ``W_T_O(t) @ inv(W_T_O(t-k))`` is I to 1e-16) and count as 0.
FLOW_NOISE: Final[float] = 1e-9


def rectification_transforms(W_T_O: NDArrayFloat, valid: NDArrayBool) -> NDArrayF64:
    """Rectification transforms ``R[m, k] = W_T_O[m, 0] @ inv(W_T_O[m, k])`` (docs/design.md section 3).

    A point ``p`` (in W) of instance m in sweep k is rectified to ``R @ p``, where the object is at
    the keyframe. ``R[m, 0]`` is the identity.

    Args:
        W_T_O: ``(M, K, 4, 4)`` box poses in W at each sweep (column 0 = keyframe).
        valid: ``(M, K)`` bool, where the transform is defined and valid.

    Returns:
        ``(M, K, 4, 4)`` float64, the identity where ``valid`` is False. The rigid inverse and the product
        are fixed-order float64 sums (:func:`~nusc_flowgt.gt._kernels.rectify_into`): the same values on
        every machine.
    """
    t = np.ascontiguousarray(W_T_O, dtype=np.float64)
    v = np.ascontiguousarray(valid, dtype=bool)
    if t.ndim != 4 or t.shape[2:] != (4, 4) or v.shape != t.shape[:2]:
        raise ValueError(f"need W_T_O (M, K, 4, 4) and valid (M, K), got {t.shape} and {v.shape}")
    out = np.empty_like(t)
    _kernels.rectify_into(t, v, out)     # rigid inverse; fixed-order sums (see the kernel)
    return out


def center_displacement(centers: NDArrayFloat, has_box: NDArrayBool, missing: float = 0.0) -> NDArrayF64:
    """Dynamic-flag measure: ``||c[m, 0] - c[m, k_old]||`` with ``k_old`` the oldest sweep having a box.

    Center displacement between the oldest sweep of the window where the instance has a box and the
    keyframe (column 0), not the translation part of ``R`` (a box turning in place far from the
    origin has a large translation in ``R`` while its center does not move).

    Args:
        centers: ``(M, K, 3)`` box centers (any one frame). has_box: ``(M, K)`` bool.
        missing: the value where nothing can be measured: no keyframe box, or no box before it
            (0, the dynamic rule's "does not move"; a display passes NaN).

    Returns:
        ``(M,)`` float64 m.
    """
    c = np.asarray(centers, dtype=np.float64)
    hb = np.asarray(has_box, dtype=bool)
    m, k = hb.shape
    if m == 0:
        return np.zeros(0)
    oldest = k - 1 - np.argmax(hb[:, ::-1], axis=1)
    ok = hb[:, 0] & (oldest > 0)
    disp = np.linalg.norm(c[np.arange(m), 0] - c[np.arange(m), oldest], axis=1)
    return np.where(ok, disp, missing)


def point_flows(points: NDArrayFloat, sweep_index: NDArrayInt, instance: NDArrayInt, motions: NDArrayFloat,
                motion_valid: NDArrayBool) -> tuple[NDArrayF32, NDArrayBool]:
    """Flow target ``o = R[m, k] @ p - p`` of each point (docs/design.md section 3).

    Evaluated as ``o = (R - I) (p - q) + (R q + t - q)`` (the same offset for any point ``q``; see
    :func:`flow_table`) with ``q`` the mean of the points of ``(m, k)``, so that float32 arithmetic
    keeps the error to about 1e-6 m: ``p - q`` rounded once to float32, then float32 products and
    sums in a fixed order, in one compiled pass (:func:`~nusc_flowgt.gt._kernels.flows_into`).

    Args:
        points: ``(N, 3)`` (or ``(N, >=3)``) in W. sweep_index: ``(N,)`` sweep k of each point.
        instance: ``(N,)``, -1 background, else ``< M``. motions: ``(M, K, 4, 4)`` rectification
            transforms in W. motion_valid: ``(M, K)`` bool.

    Returns:
        flow ``(N, 3)`` float32 in W (0 for background and for points with invalid motion) and
        flow_valid ``(N,)`` bool (True for background, ``motion_valid[m, k]`` for member points).
    """
    pts = kernel_points(points)
    inst = np.asarray(instance).reshape(-1)
    sweep = np.asarray(sweep_index).reshape(-1)
    n = pts.shape[0]
    if inst.shape != (n,) or sweep.shape != (n,):
        raise ValueError(f"instance and sweep_index must be ({n},), got {inst.shape} and {sweep.shape}")
    mot = np.asarray(motions)
    m, k = mot.shape[:2]
    fg = np.flatnonzero(inst >= 0)
    fg_inst, fg_sweep = np.take(inst, fg), np.take(sweep, fg)
    if fg.size and (int(fg_inst.max()) >= m or int(fg_sweep.min()) < 0 or int(fg_sweep.max()) >= k):
        raise ValueError(f"member points need instance < {m} and 0 <= sweep_index < {k}")
    mk = fg_inst.astype(np.intp) * k + fg_sweep
    xyz = np.take(pts, fg, axis=0)[:, :3].astype(np.float64)
    count = np.maximum(np.bincount(mk, minlength=m * k), 1)
    ref = np.stack([np.bincount(mk, weights=xyz[:, a], minlength=m * k) / count for a in range(3)], axis=1)
    table, mv = flow_table(mot, motion_valid, ref)
    mk_all = np.full(n, -1, dtype=np.int32)
    mk_all[fg] = mk
    flow = np.empty((n, 3), dtype=np.float32)                              # every entry written
    valid = np.empty(n, dtype=bool)
    _kernels.flows_into(pts, mk_all, table, mv, flow, valid)
    return flow, valid


def flow_table(motions: NDArrayFloat, motion_valid: NDArrayBool, ref: NDArrayFloat
               ) -> tuple[NDArrayF32, NDArrayBool]:
    """Float32 flow coefficients of each ``(m, k)``, indexed by ``m * K + k``.

    ``R @ p - p = (R - I) (p - q) + (R q + t - q)`` for any point ``q``: with ``q`` near the
    points of ``(m, k)`` (its box center) every term is small (``|R - I|`` is the rotation angle,
    ``R q + t - q`` the motion of ``q``), so float32 arithmetic keeps about 1e-6 m where
    ``R p + t - p`` in float32 would lose up to ``|t|`` float32 units.

    Args:
        motions: ``(M, K, 4, 4)`` rectification transforms ``R | t``. motion_valid: ``(M, K)`` bool.
        ref: ``(M * K, 3)`` the points ``q`` (float64).

    Returns:
        ``(M * K, 16)`` float32 rows ``R - I`` (row-major), ``R q + t - q`` (entries under
        :data:`FLOW_NOISE` set to 0; all 0 where not valid), ``q``, and 1 where a coefficient is
        not 0 (else the flow is exactly 0); ``(M * K,)`` bool validity. Computed in float64 row by row,
        as :func:`~nusc_flowgt.gt._kernels.flow_table_into` gives the operations.
    """
    mot = np.ascontiguousarray(motions, dtype=np.float64).reshape(-1, 4, 4)
    mv = np.ascontiguousarray(motion_valid, dtype=bool).reshape(-1)
    # q as float32 holds it (the same q in both terms: p - q is then exact for p near q). A static box's R
    # is I up to rounding: coefficients under FLOW_NOISE are 0, so its flow is exactly 0.
    q = np.ascontiguousarray(ref, dtype=np.float64).reshape(-1, 3)
    table = np.empty((mot.shape[0], 16), dtype=np.float32)
    _kernels.flow_table_into(mot, mv, q, FLOW_NOISE, table)
    return table, mv
