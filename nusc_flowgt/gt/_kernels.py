"""Compiled (numba) passes of a build: membership, labels and flows (:mod:`nusc_flowgt.gt.membership`,
:mod:`nusc_flowgt.gt.motion`, :mod:`nusc_flowgt.gt.labels`), moving a sweep's points to W and finding
their cells (:func:`sweep_to_W`, used by :mod:`nusc_flowgt.build`), and the per-box math of one sample (poses in W, rectification transforms,
flow table, grid layout), which numpy's many small-array calls made slow.

Plain loops, no temporaries per point. The arithmetic is plain IEEE float64 / float32 in a fixed
order (no ``fastmath``, so no reassociation and no fused multiply-add; no ``parallel``): the results
are the same on every machine and equal, operation by operation, to the formulas in the docstrings.
Loops the compiler can turn into SIMD code are kept simple and in functions of their own (rows split
into columns, fills, gathers): merged with each other or with branchy loops, they ran up to several
times slower (measured).

The callers fix the dtypes, so few signatures are compiled: points ``(N, D >= 3)`` C-contiguous
float32 or float64 (one signature each), everything else one dtype as documented. Compiled code is
cached in ``__pycache__`` (``cache=True``): a new process loads it instead of compiling it.

The definitions live in :mod:`nusc_flowgt.gt.membership` (membership rule) and
:mod:`nusc_flowgt.gt.motion` (flow formula, rectification); this module holds only their loops.
"""
from __future__ import annotations

import numba
import numpy as np

from nusc_flowgt._types import (NDArrayBool, NDArrayF32, NDArrayF64, NDArrayFloat, NDArrayI32, NDArrayI64, NDArrayInt,
                                NDArrayU8)

#: Rows :func:`sweep_to_W` moves at a time (its ``(4, rows)`` float32 columns then fit in the L1 cache).
SWEEP_BLOCK_ROWS = 2048


@numba.njit(cache=True, nogil=True)
def grid_cells(ix0: NDArrayI64, ix1: NDArrayI64, iy0: NDArrayI64,
               iy1: NDArrayI64, box_g: NDArrayI64, ny: int, cells: int, groups: int
               ) -> tuple[NDArrayI32, NDArrayI32, NDArrayI32]:
    """The cell tables of :func:`member_boxes` from the cell rectangles of ``B`` boxes.

    Box ``b`` of group ``box_g[b]`` covers cells ``ix0[b] .. ix1[b]`` x ``iy0[b] .. iy1[b]`` (keys
    ``box_g[b] * cells + ix * (ny + 2) + iy``). Returns ``cell_box`` ``((groups + 1) * cells,)``
    (-1 no box, ``b`` the one box, ``-2 - j`` several), ``multi_start`` ``(J + 1,)`` and
    ``multi_box`` ``(pairs,)`` (the boxes of the ``j``-th cell with several, ascending), all int32;
    ``j`` numbers those cells in the order their second box is met (ascending box). Only the covered
    cells are visited, never the whole table (most of it is empty).
    """
    nyb = ny + 2
    cell_box = np.full((groups + 1) * cells, -1, dtype=np.int32)
    pairs = 0
    for b in range(ix0.shape[0]):
        pairs += (ix1[b] - ix0[b] + 1) * (iy1[b] - iy0[b] + 1)
    count = np.zeros(pairs, dtype=np.int32)      # boxes of the j-th cell with several (at most pairs)
    several = 0
    for b in range(ix0.shape[0]):                # first box: cell_box = b; second: a new j
        base = box_g[b] * cells
        for ix in range(ix0[b], ix1[b] + 1):
            for iy in range(iy0[b], iy1[b] + 1):
                key = base + ix * nyb + iy
                v = cell_box[key]
                if v == -1:
                    cell_box[key] = b
                elif v >= 0:
                    cell_box[key] = -2 - several
                    count[several] = 2
                    several += 1
                else:
                    count[-2 - v] += 1
    multi_start = np.zeros(several + 1, dtype=np.int32)
    for j in range(several):
        multi_start[j + 1] = multi_start[j] + count[j]
    fill = multi_start[:-1].copy()
    multi_box = np.empty(multi_start[several], dtype=np.int32)
    for b in range(ix0.shape[0]):                # ascending b: each cell's boxes in ascending order
        base = box_g[b] * cells
        for ix in range(ix0[b], ix1[b] + 1):
            for iy in range(iy0[b], iy1[b] + 1):
                v = cell_box[base + ix * nyb + iy]
                if v < -1:
                    multi_box[fill[-2 - v]] = b
                    fill[-2 - v] += 1
    return cell_box, multi_start, multi_box


@numba.njit(cache=True, nogil=True, error_model="numpy")
def member_boxes(pts: NDArrayFloat, grp: NDArrayU8, grid: NDArrayF64,
                 ny: int, group_offset: NDArrayI64, cell_box: NDArrayI32, multi_start: NDArrayI32,
                 multi_box: NDArrayI32, box: NDArrayF64, margin: float, margin_below: float,
                 tie: float, box_id: NDArrayI32, out: NDArrayI32) -> None:
    """Membership of each point in the boxes of a BEV grid (:class:`~nusc_flowgt.gt.membership.BoxGrid`).

    Per point ``i``, in one pass, :func:`_cell_of` finds its cell and :func:`_box_of` tests the
    cell's candidate boxes:

    * cell ``ix = floor(max(min((x - x0) * (1 / cell), nx + 1), 0))`` in float64 (NaN -> ``nx + 1``),
      same for ``y``; key ``group_offset[grp[i]] + ix * (ny + 2) + iy``. The product by the
      reciprocal is within 2 float64 units of the quotient, far inside the grid's padding, so it
      finds the same candidates;
    * ``v = cell_box[key]``: -1 no candidate; ``b >= 0`` the one candidate box; ``-2 - j`` the
      candidates ``multi_box[multi_start[j] : multi_start[j + 1]]`` (ascending box);
    * a candidate ``b`` holds the point when its slacks ``s_0 = he_0 - |l_0|``, ``s_1 = he_1 - |l_1|``,
      ``s_top = he_top - l_2``, ``s_bottom = he_bottom + l_2`` are all ``>= 0``, in float64 with
      ``d = p - c``, ``l_a = (R_0a d_0 + R_1a d_1) + R_2a d_2`` (NaN / inf coordinates hold in no box);
    * several holding candidates: depth ``min(min(s_0, s_1, s_top) - margin, s_bottom - margin_below)``
      (against the un-enlarged box); the first candidate whose depth is ``>= max depth - tie`` wins.
      With ``margin_below == margin`` (``he_top == he_bottom``) the slacks and depths are, bit for bit,
      those of the symmetric test ``he_2 - |l_2|`` and ``min_a s_a - margin``.

    Args:
        pts: ``(N, D >= 3)`` float32 or float64, C-contiguous (columns 0..2 are x, y, z).
        grp: ``(N,)`` uint8 group of each point.
        grid: ``(5,)`` float64 ``x0, y0, cell`` (m), ``nx + 1, ny + 1``.
        ny: cells ``0 .. nx + 1`` x ``0 .. ny + 1`` per group.
        group_offset: ``(256,)`` int64 first key of each group value (an empty group past the last).
        cell_box: ``(keys,)`` int32 as above. multi_start: ``(J + 1,)`` int32. multi_box: ``(pairs,)`` int32.
        box: ``(B, 16)`` float64 rows ``c (3), R^T row-major (9: R_0a, R_1a, R_2a for a = 0, 1, 2),
            he_0, he_1, he_top (half extents along x, y and up z with ``margin`` added), he_bottom (the half
            height with ``margin_below`` added)``.
        margin: m, the margin inside ``he_0, he_1, he_top``. margin_below: m, the margin inside ``he_bottom``.
        tie: m, the tie tolerance of depths.
        box_id: ``(B,)`` int32 what to write for box ``b``.
        out: ``(N,)`` int32, written: ``box_id[b]`` of the point's box, -1 for none.
    """
    nyb, x0, y0, inv, lastx, lasty = _grid_consts(grid, ny)
    for i in range(pts.shape[0]):
        v = _cell_of(pts, i, grp, x0, y0, inv, lastx, lasty, nyb, group_offset, cell_box)
        b = _box_of(pts, i, v, multi_start, multi_box, box, margin, margin_below, tie)
        out[i] = box_id[b] if b >= 0 else -1


@numba.njit(cache=True, nogil=True, error_model="numpy")
def cell_entries(pts: NDArrayFloat, grp: NDArrayU8, grid: NDArrayF64, ny: int,
                 group_offset: NDArrayI64, cell_box: NDArrayI32, entry: NDArrayI32) -> None:
    """``entry[i] = cell_box[key of point i]`` (the cell lookup of :func:`member_boxes`) for every point.

    Args:
        pts .. cell_box: as :func:`member_boxes`.
        entry: ``(N,)`` int32, written (the input of :func:`labels_from_entries`).
    """
    nyb, x0, y0, inv, lastx, lasty = _grid_consts(grid, ny)
    for i in range(pts.shape[0]):
        entry[i] = _cell_of(pts, i, grp, x0, y0, inv, lastx, lasty, nyb, group_offset, cell_box)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def labels_from_entries(pts: NDArrayFloat, entry: NDArrayI32, multi_start: NDArrayI32,
                        multi_box: NDArrayI32, box: NDArrayF64, margin: float, margin_below: float,
                        tie: float, box_id: NDArrayI32, instance_of: NDArrayI32, segment_of: NDArrayU8,
                        table: NDArrayF32, motion_valid: NDArrayBool, instance: NDArrayInt,
                        segment: NDArrayU8, flow: NDArrayF32,
                        flow_valid: NDArrayBool, box_points: NDArrayI64) -> None:
    """The membership of :func:`member_boxes` from each point's cell entry, and the labels of every point
    from its box: background first for all (:func:`background_into`), then :func:`_member_into` for the
    points inside a box (only those whose cell lists candidates are tested).

    Args:
        pts: as :func:`member_boxes`. entry: ``(N,)`` int32 cell entries (:func:`cell_entries`, or
            :func:`sweep_to_W`). multi_start .. box_id: as :func:`member_boxes`; ``box_id[b]`` is the
            flat ``m * K + k`` of box ``b``.
        instance_of: ``(MK,)`` int32. segment_of: ``(MK,)`` uint8. table: ``(MK, 16)`` float32 flow
            table. motion_valid: ``(MK,)`` bool.
        instance: ``(N,)`` int32 or int16, segment: ``(N,)`` uint8, flow: ``(N, 3)`` float32 C-contiguous,
            flow_valid: ``(N,)`` bool, written. box_points: ``(MK,)`` int64, incremented.
    """
    background_into(instance, segment, flow, flow_valid)
    _members_into(pts, entry, multi_start, multi_box, box, margin, margin_below, tie, box_id, instance_of, segment_of, table,
                  motion_valid, instance, segment, flow, flow_valid, box_points)


# The two passes of labels_from_entries are separate functions: compiled as one, the member loop runs
# several times slower (measured), and each fill loop here compiles to wide stores.
@numba.njit(cache=True, nogil=True)
def background_into(instance: NDArrayInt, segment: NDArrayU8, flow: NDArrayF32,
                     flow_valid: NDArrayBool) -> None:
    """Every point background: instance -1, segment 0, flow 0, flow valid (``flow`` C-contiguous)."""
    n = instance.shape[0]
    for i in range(n):
        instance[i] = -1
    for i in range(n):
        segment[i] = 0
    for i in range(n):
        flow_valid[i] = True
    flat = flow.reshape(-1)
    for i in range(3 * n):
        flat[i] = 0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _members_into(pts: NDArrayFloat, entry: NDArrayI32, multi_start: NDArrayI32, multi_box: NDArrayI32,
                  box: NDArrayF64, margin: float, margin_below: float, tie: float, box_id: NDArrayI32,
                  instance_of: NDArrayI32, segment_of: NDArrayU8, table: NDArrayF32,
                  motion_valid: NDArrayBool, instance: NDArrayInt, segment: NDArrayU8,
                  flow: NDArrayF32, flow_valid: NDArrayBool,
                  box_points: NDArrayI64) -> None:
    """:func:`_member_into` for every point inside a box (the others are left as they are)."""
    for i in range(pts.shape[0]):
        v = entry[i]
        if v == -1:
            continue
        b = _box_of(pts, i, v, multi_start, multi_box, box, margin, margin_below, tie)
        if b >= 0:
            _member_into(pts, i, box_id[b], instance_of, segment_of, table, motion_valid, instance, segment, flow,
                         flow_valid, box_points)


@numba.njit(cache=True, nogil=True, inline="always")
def _grid_consts(grid: NDArrayF64, ny: int) -> tuple[int, float, float, float, float, float]:
    """``ny + 2``, ``x0``, ``y0``, ``1 / cell``, ``nx + 1``, ``ny + 1`` of a :func:`member_boxes` grid."""
    return ny + 2, grid[0], grid[1], 1.0 / grid[2], grid[3], grid[4]


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _cell_key(x: float, y: float, x0: float, y0: float, inv: float, lastx: float, lasty: float, nyb: int) -> np.int32:
    """The key of float64 point ``x, y`` within its group's cells (:func:`member_boxes`), int32.

    The clamped cell coordinates are converted to int32, not int64: x86-64 has SIMD conversions of
    float64 to int32 only (before AVX-512), so a loop of these keys compiles to SIMD code (about twice
    as fast, measured); the values are the same (a group's keys are far below 2**31)."""
    fx = (x - x0) * inv
    fy = (y - y0) * inv
    fx = fx if fx <= lastx else lastx    # noqa: FURB136 - not min(): NaN -> last
    fx = fx if fx >= 0.0 else 0.0        # noqa: FURB136
    fy = fy if fy <= lasty else lasty    # noqa: FURB136
    fy = fy if fy >= 0.0 else 0.0        # noqa: FURB136
    return np.int32(fx) * np.int32(nyb) + np.int32(fy)


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _cell_of(pts: NDArrayFloat, i: int, grp: NDArrayU8, x0: float, y0: float, inv: float,
             lastx: float, lasty: float, nyb: int, group_offset: NDArrayI64, cell_box: NDArrayI32) -> int:
    """``cell_box[key of point i]`` (:func:`member_boxes`)."""
    entry: int = cell_box[group_offset[grp[i]] + _cell_key(np.float64(pts[i, 0]), np.float64(pts[i, 1]), x0, y0,
                                                           inv, lastx, lasty, nyb)]
    return entry


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _box_of(pts: NDArrayFloat, i: int, v: int, multi_start: NDArrayI32, multi_box: NDArrayI32,
            box: NDArrayF64, margin: float, margin_below: float, tie: float) -> int:
    """Pass 2 of :func:`member_boxes` for point ``i`` with cell entry ``v``: its box row, -1 for none."""
    if v == -1:
        return -1
    px = np.float64(pts[i, 0])
    py = np.float64(pts[i, 1])
    pz = np.float64(pts[i, 2])
    if v >= 0:
        ok, _ = _slack(box, v, px, py, pz, margin, margin_below)
        return v if ok else -1
    st = multi_start[-2 - v]
    en = multi_start[-1 - v]
    best = -np.inf
    for j in range(st, en):
        ok, depth = _slack(box, multi_box[j], px, py, pz, margin, margin_below)
        if ok and depth > best:
            best = depth
    if best > -np.inf:
        for j in range(st, en):
            ok, depth = _slack(box, multi_box[j], px, py, pz, margin, margin_below)
            if ok and depth >= best - tie:
                winner: int = multi_box[j]
                return winner
    return -1


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _slack(box: NDArrayF64, b: int, px: float, py: float, pz: float, margin: float,
           margin_below: float) -> tuple[bool, float]:
    """Whether float64 point ``p`` is in box row ``b`` of :func:`member_boxes` (every slack ``s_0, s_1,
    s_top, s_bottom >= 0``; False for NaN) and its depth against the un-enlarged box,
    ``min(min(s_0, s_1, s_top) - margin, s_bottom - margin_below)``."""
    d0 = px - box[b, 0]
    d1 = py - box[b, 1]
    d2 = pz - box[b, 2]
    s0 = box[b, 12] - abs((box[b, 3] * d0 + box[b, 4] * d1) + box[b, 5] * d2)
    s1 = box[b, 13] - abs((box[b, 6] * d0 + box[b, 7] * d1) + box[b, 8] * d2)
    l2 = (box[b, 9] * d0 + box[b, 10] * d1) + box[b, 11] * d2
    top = box[b, 14] - l2
    bottom = box[b, 15] + l2
    return ((s0 >= 0) & (s1 >= 0) & (top >= 0) & (bottom >= 0),
            min(min(s0, s1, top) - margin, bottom - margin_below))


@numba.njit(cache=True, nogil=True, inline="always")
def _flow_into(pts: NDArrayFloat, i: int, table: NDArrayF32, mk: int,
               flow: NDArrayF32) -> None:
    """``flow[i] = (R - I) (p - q) + (R q + t - q)`` in float32 from row ``mk`` of the flow table
    (``R - I`` row-major, ``R q + t - q``, ``q``, moving flag); exactly 0 where the flag is 0.

    ``d_a = float32(p_a - q_a)`` (float32 math for float32 points, rounded once for float64 ones),
    then ``o_a = ((T_a0 d_0 + T_a1 d_1) + T_a2 d_2) + delta_a``, every step rounded to float32.
    """
    if table[mk, 15] == 0:
        flow[i, 0] = 0
        flow[i, 1] = 0
        flow[i, 2] = 0
        return
    d0 = np.float32(pts[i, 0] - table[mk, 12])
    d1 = np.float32(pts[i, 1] - table[mk, 13])
    d2 = np.float32(pts[i, 2] - table[mk, 14])
    for a in range(3):
        o = table[mk, 3 * a] * d0
        o += table[mk, 3 * a + 1] * d1
        o += table[mk, 3 * a + 2] * d2
        o += table[mk, 9 + a]
        flow[i, a] = o


@numba.njit(cache=True, nogil=True)
def flows_into(pts: NDArrayFloat, mk: NDArrayI32, table: NDArrayF32,
               motion_valid: NDArrayBool, flow: NDArrayF32,
               flow_valid: NDArrayBool) -> None:
    """Flow and validity of every point: for ``mk[i] >= 0`` (flat ``m * K + k``) ``flow[i]`` by
    :func:`_flow_into` and ``flow_valid[i] = motion_valid[mk[i]]``; for ``mk[i] < 0`` 0 and True.

    Args:
        pts: ``(N, D >= 3)`` float32 / float64 C-contiguous. mk: ``(N,)`` int32, -1 none.
        table: ``(MK, 16)`` float32 flow table. motion_valid: ``(MK,)`` bool.
        flow: ``(N, 3)`` float32, written. flow_valid: ``(N,)`` bool, written.
    """
    for i in range(pts.shape[0]):
        _flow_valid_into(pts, i, mk[i], table, motion_valid, flow, flow_valid)


@numba.njit(cache=True, nogil=True, inline="always")
def _flow_valid_into(pts: NDArrayFloat, i: int, b: int, table: NDArrayF32,
                     motion_valid: NDArrayBool, flow: NDArrayF32,
                     flow_valid: NDArrayBool) -> None:
    """``flow[i]`` and ``flow_valid[i]`` of point ``i`` of flat box ``b``: by :func:`_flow_into` and
    ``motion_valid[b]``; for ``b < 0`` (background) 0 and True."""
    if b < 0:
        flow[i, 0] = 0
        flow[i, 1] = 0
        flow[i, 2] = 0
        flow_valid[i] = True
        return
    flow_valid[i] = motion_valid[b]
    _flow_into(pts, i, table, b, flow)


@numba.njit(cache=True, nogil=True, inline="always")
def _member_into(pts: NDArrayFloat, i: int, b: int, instance_of: NDArrayI32,
                 segment_of: NDArrayU8, table: NDArrayF32,
                 motion_valid: NDArrayBool, instance: NDArrayInt, segment: NDArrayU8,
                 flow: NDArrayF32, flow_valid: NDArrayBool,
                 box_points: NDArrayI64) -> None:
    """Labels of point ``i`` of flat box ``b >= 0`` (``m * K + k``): ``instance_of[b]``, ``segment_of[b]``,
    flow and validity as :func:`flows_into`, ``box_points[b] += 1``."""
    instance[i] = instance_of[b]
    segment[i] = segment_of[b]
    box_points[b] += 1
    _flow_valid_into(pts, i, b, table, motion_valid, flow, flow_valid)


@numba.njit(cache=True, nogil=True)
def sweep_to_W(raw: NDArrayF32, rot: NDArrayF32, trans: NDArrayF32,
               identity: bool, grid: NDArrayF64, ny: int, key0: int, cell_box: NDArrayI32,
               xyz: NDArrayF32, intensity: NDArrayF32, entry: NDArrayI32) -> int:
    """Move one sweep's rows to W, dropping rows with a NaN / inf ``x, y, z`` or intensity, and look up
    the cell entry of each kept point in the sweep's group of a :func:`member_boxes` grid.

    For each kept row ``i`` (in file order, written to the next free row ``j``):
    ``xyz[j, a] = ((rot[a, 0] x + rot[a, 1] y) + rot[a, 2] z) + trans[a]``, every step rounded to
    float32 (within a few float32 units of the float64 result: about 1e-5 m at 80 m), or ``x, y, z``
    unchanged when ``identity`` (the keyframe sweep); ``intensity[j]`` = column 3; ``entry[j]`` =
    ``cell_box[key0 + key of xyz[j]]`` as :func:`cell_entries` (``key0`` = the group's first key). The
    ring column (4) is not read.

    The work is split into simple loops over ``x``, ``y``, ``z``, intensity columns of
    :data:`SWEEP_BLOCK_ROWS` rows, which the compiler turns into SIMD code; the arithmetic of each value
    is the same as one row at a time.

    Args:
        raw: ``(n, 5)`` float32 ``.pcd.bin`` rows in the sensor frame, C-contiguous.
        rot: ``(3, 3)`` float32 ``W_R_sweep``. trans: ``(3,)`` float32 ``W_t_sweep``.
        identity: whether ``W_T_sweep`` is the identity.
        grid, ny, cell_box: as :func:`member_boxes`. key0: the first key of the sweep's group.
        xyz: ``(>= n, 3)`` float32, written (rows ``0 .. kept - 1``). intensity: ``(>= n,)`` float32 and
            entry: ``(>= n,)`` int32, written (rows ``0 .. kept - 1``).

    Returns:
        The number of rows kept.
    """
    flat = raw.reshape(-1)
    out = xyz.reshape(-1)
    cols = np.empty((4, SWEEP_BLOCK_ROWS), dtype=np.float32)
    xs, ys, zs, ws = cols[0], cols[1], cols[2], cols[3]
    j = 0
    for i0 in range(0, raw.shape[0], SWEEP_BLOCK_ROWS):     # blocks of rows: the columns stay in the CPU cache
        i1 = min(i0 + SWEEP_BLOCK_ROWS, raw.shape[0])
        n = i1 - i0
        _columns_to_W(flat[5 * i0:5 * i1], n, rot, trans, identity, xs, ys, zs, ws)
        if _any_non_finite(xs, ys, zs, ws, n):
            n = _keep_finite_rows(raw[i0:i1], xs, ys, zs, ws)
        _interleave_into(xs, ys, zs, ws, n, out[3 * j:3 * (j + n)], intensity[j:j + n])
        _column_keys(xs, ys, n, grid, ny, key0, entry[j:j + n])
        _entries_of_keys(entry[j:j + n], n, cell_box)
        j += n
    return j


# The loops of sweep_to_W are separate functions, each simple enough to compile to SIMD code (the cell
# lookup written as one loop, key and gather together, ran about 3 times slower than the two loops, measured).
@numba.njit(cache=True, nogil=True, error_model="numpy")
def _column_keys(xs: NDArrayF32, ys: NDArrayF32, n: int, grid: NDArrayF64,
                 ny: int, key0: int, key: NDArrayI32) -> None:
    """``key[i] = key0 + key of (xs[i], ys[i])`` (:func:`_cell_key`) for ``i < n``."""
    nyb, x0, y0, inv, lastx, lasty = _grid_consts(grid, ny)
    k0 = np.int32(key0)
    for i in range(n):
        key[i] = k0 + _cell_key(np.float64(xs[i]), np.float64(ys[i]), x0, y0, inv, lastx, lasty, nyb)


@numba.njit(cache=True, nogil=True)
def _entries_of_keys(key: NDArrayI32, n: int, cell_box: NDArrayI32) -> None:
    """``key[i] = cell_box[key[i]]`` for ``i < n`` (keys are >= 0: read as unsigned, no negative-index test)."""
    for i in range(n):
        key[i] = cell_box[np.uint64(key[i])]


@numba.njit(cache=True, nogil=True)
def _columns_to_W(flat: NDArrayF32, n: int, rot: NDArrayF32,
                  trans: NDArrayF32, identity: bool, xs: NDArrayF32,
                  ys: NDArrayF32, zs: NDArrayF32, ws: NDArrayF32) -> None:
    """:func:`sweep_to_W`'s transform of all ``n`` rows of ``flat`` (``(5 n,)``) into columns ``xs``, ``ys``,
    ``zs`` and intensity ``ws`` (rows with non-finite values included)."""
    if identity:
        for i in range(n):
            xs[i] = flat[5 * i]
            ys[i] = flat[5 * i + 1]
            zs[i] = flat[5 * i + 2]
            ws[i] = flat[5 * i + 3]
        return
    r00, r01, r02 = rot[0, 0], rot[0, 1], rot[0, 2]
    r10, r11, r12 = rot[1, 0], rot[1, 1], rot[1, 2]
    r20, r21, r22 = rot[2, 0], rot[2, 1], rot[2, 2]
    t0, t1, t2 = trans[0], trans[1], trans[2]
    for i in range(n):
        x = flat[5 * i]
        y = flat[5 * i + 1]
        z = flat[5 * i + 2]
        xs[i] = ((r00 * x + r01 * y) + r02 * z) + t0
        ys[i] = ((r10 * x + r11 * y) + r12 * z) + t1
        zs[i] = ((r20 * x + r21 * y) + r22 * z) + t2
        ws[i] = flat[5 * i + 3]


@numba.njit(cache=True, nogil=True)
def _any_non_finite(xs: NDArrayF32, ys: NDArrayF32, zs: NDArrayF32,
                    ws: NDArrayF32, n: int) -> bool:
    """Whether any of the first ``n`` values of the columns is NaN / inf (``v - v`` is 0 only for finite
    ``v``). A non-finite ``x``, ``y`` or ``z`` makes every transformed coordinate non-finite (its product
    by a coefficient, even 0, is NaN / inf), so the transformed columns tell as much as the rows."""
    bad = False
    for i in range(n):
        bad |= ((xs[i] - xs[i]) != 0) | ((ys[i] - ys[i]) != 0) | ((zs[i] - zs[i]) != 0) | ((ws[i] - ws[i]) != 0)
    return bad


@numba.njit(cache=True, nogil=True)
def _keep_finite_rows(raw: NDArrayF32, xs: NDArrayF32, ys: NDArrayF32,
                      zs: NDArrayF32, ws: NDArrayF32) -> int:
    """Move the columns' values of the rows of ``raw`` whose ``x, y, z`` and intensity are finite to the
    front (in order); returns how many."""
    j = 0
    for i in range(raw.shape[0]):
        if np.isfinite(raw[i, 0]) and np.isfinite(raw[i, 1]) and np.isfinite(raw[i, 2]) and np.isfinite(raw[i, 3]):
            xs[j] = xs[i]
            ys[j] = ys[i]
            zs[j] = zs[i]
            ws[j] = ws[i]
            j += 1
    return j


@numba.njit(cache=True, nogil=True)
def _interleave_into(xs: NDArrayF32, ys: NDArrayF32, zs: NDArrayF32,
                     ws: NDArrayF32, n: int, flat: NDArrayF32,
                     intensity: NDArrayF32) -> None:
    """``flat[3 i + 0, 1, 2] = xs[i], ys[i], zs[i]`` and ``intensity[i] = ws[i]`` for ``i < n`` (columns back
    to ``(n, 3)`` rows)."""
    for i in range(n):
        flat[3 * i] = xs[i]
        flat[3 * i + 1] = ys[i]
        flat[3 * i + 2] = zs[i]
    for i in range(n):
        intensity[i] = ws[i]


# ---------------------------------------------------------------- per-box math of one sample (small arrays)
# Fixed-order float64 sums (no fused multiply-add): the same values on every machine, unlike numpy's
# batched matrix products, whose summation differs with the CPU's BLAS / SIMD paths.

@numba.njit(cache=True, nogil=True)
def poses_in_frame(a: NDArrayF64, c: NDArrayF64, q: NDArrayF64,
                   out: NDArrayF64) -> None:
    """``out[n] = a @ [R(q[n]) | c[n]]``: poses given by centers and quaternions, moved into ``a``'s frame.

    ``R(q)`` is :func:`~nusc_flowgt.geometry.quat_to_rotmat`'s matrix of ``q / |q|`` (``|q|`` =
    ``sqrt(((w w + x x) + y y) + z z)``); then ``out_R[i, j] = (a_i0 R_0j + a_i1 R_1j) + a_i2 R_2j`` and
    ``out_t[i] = ((a_i0 c_0 + a_i1 c_1) + a_i2 c_2) + a_i3``; bottom row ``0 0 0 1``.

    Args:
        a: ``(4, 4)`` float64 rigid transform ``dst_T_src``. c: ``(n, 3)`` float64 centers in ``src``.
        q: ``(n, 4)`` float64 quaternions ``(w, x, y, z)`` in ``src``. out: ``(n, 4, 4)`` float64, written.
    """
    r = np.empty((3, 3))
    for n in range(c.shape[0]):
        w, x, y, z = q[n, 0], q[n, 1], q[n, 2], q[n, 3]
        norm = np.sqrt(((w * w + x * x) + y * y) + z * z)
        w, x, y, z = w / norm, x / norm, y / norm, z / norm
        r[0, 0] = 1 - 2 * (y * y + z * z)
        r[0, 1] = 2 * (x * y - z * w)
        r[0, 2] = 2 * (x * z + y * w)
        r[1, 0] = 2 * (x * y + z * w)
        r[1, 1] = 1 - 2 * (x * x + z * z)
        r[1, 2] = 2 * (y * z - x * w)
        r[2, 0] = 2 * (x * z - y * w)
        r[2, 1] = 2 * (y * z + x * w)
        r[2, 2] = 1 - 2 * (x * x + y * y)
        for i in range(3):
            for j in range(3):
                out[n, i, j] = (a[i, 0] * r[0, j] + a[i, 1] * r[1, j]) + a[i, 2] * r[2, j]
            out[n, i, 3] = ((a[i, 0] * c[n, 0] + a[i, 1] * c[n, 1]) + a[i, 2] * c[n, 2]) + a[i, 3]
        out[n, 3, 0] = 0.0
        out[n, 3, 1] = 0.0
        out[n, 3, 2] = 0.0
        out[n, 3, 3] = 1.0


@numba.njit(cache=True, nogil=True)
def rectify_into(t: NDArrayF64, valid: NDArrayBool, out: NDArrayF64) -> None:
    """``out[m, k] = t[m, 0] @ inv(t[m, k])`` where ``valid[m, k]`` (and ``k > 0``), else the identity.

    With ``A = t[m, 0]``, ``B = t[m, k]`` rigid: ``R_ij = (A_i0 B_j0 + A_i1 B_j1) + A_i2 B_j2``
    (``A_R B_R^T``) and ``t_i = A_i3 - ((R_i0 B_03 + R_i1 B_13) + R_i2 B_23)``; bottom row ``0 0 0 1``.

    Args:
        t: ``(M, K, 4, 4)`` float64 rigid transforms. valid: ``(M, K)`` bool. out: ``(M, K, 4, 4)`` float64, written.
    """
    for m in range(t.shape[0]):
        for k in range(t.shape[1]):
            for i in range(4):
                for j in range(4):
                    out[m, k, i, j] = 1.0 if i == j else 0.0
            if k == 0 or not valid[m, k]:
                continue
            for i in range(3):
                for j in range(3):
                    out[m, k, i, j] = (t[m, 0, i, 0] * t[m, k, j, 0] + t[m, 0, i, 1] * t[m, k, j, 1]) \
                        + t[m, 0, i, 2] * t[m, k, j, 2]
            for i in range(3):
                out[m, k, i, 3] = t[m, 0, i, 3] - ((out[m, k, i, 0] * t[m, k, 0, 3] + out[m, k, i, 1] * t[m, k, 1, 3])
                                                   + out[m, k, i, 2] * t[m, k, 2, 3])


@numba.njit(cache=True, nogil=True)
def flow_table_into(mot: NDArrayF64, valid: NDArrayBool, ref: NDArrayF64,
                    noise: float, table: NDArrayF32) -> None:
    """The flow table of :func:`~nusc_flowgt.gt.motion.flow_table`, row by row.

    Row ``r``: ``q = float64(float32(ref[r]))``, ``A = R - I``, ``delta_i = ((A_i0 q_0 + A_i1 q_1) + A_i2 q_2)
    + t_i``; each of ``A`` (row-major, 9) and ``delta`` (3) with ``|value| < noise`` set to 0, all 12 set to
    0 where not ``valid[r]``; then ``table[r] = float32(A, delta, q, any of the 12 != 0)``.

    Args:
        mot: ``(R, 4, 4)`` float64. valid: ``(R,)`` bool. ref: ``(R, 3)`` float64. noise: see above.
        table: ``(R, 16)`` float32, written.
    """
    coef = np.empty(12)
    q = np.empty(3)
    for r in range(mot.shape[0]):
        for i in range(3):
            q[i] = np.float64(np.float32(ref[r, i]))
        for i in range(3):
            for j in range(3):
                coef[3 * i + j] = mot[r, i, j] - (1.0 if i == j else 0.0)
        for i in range(3):
            coef[9 + i] = ((coef[3 * i] * q[0] + coef[3 * i + 1] * q[1]) + coef[3 * i + 2] * q[2]) + mot[r, i, 3]
        moving = False
        for i in range(12):
            if not valid[r] or abs(coef[i]) < noise:
                coef[i] = 0.0
            moving |= coef[i] != 0.0
            table[r, i] = coef[i]
        for i in range(3):
            table[r, 12 + i] = q[i]
        table[r, 15] = 1.0 if moving else 0.0


@numba.njit(cache=True, nogil=True)
def grid_layout(c: NDArrayF64, r: NDArrayF64, he: NDArrayF64, pad: float,
                min_cell: float, max_cells: int, box: NDArrayF64
                ) -> tuple[float, float, float, int, int, NDArrayI64, NDArrayI64,
                           NDArrayI64, NDArrayI64]:
    """The layout of a prefilter grid (:meth:`~nusc_flowgt.gt.membership.BoxGrid.build`) of ``B`` boxes.

    Each box's BEV half extents ``ex = ((|r_00| he_0 + |r_01| he_1) + |r_02| he_z) + pad`` (``ey`` with row 1),
    ``he_z = max(he_top, he_bottom)`` (the larger of the box's two z extents from its centre);
    the grid spans ``x0 = min(c_x - ex) .. x1 = max(c_x + ex)`` (``y`` alike) with cells of
    ``cs = max(min_cell, sqrt((x1 - x0) (y1 - y0) / max_cells))``, ``nx = (x1 - x0) // cs + 1`` (``ny``
    alike); box ``b`` covers cells ``ix0 = floor((c_x - ex - x0) / cs) + 1 .. ix1 = min(floor((c_x + ex - x0)
    / cs) + 1, nx)`` (``iy`` alike).

    Args:
        c: ``(B, 3)``, r: ``(B, 3, 3)`` (``frame_R_box``), he: ``(B, 4)`` float64 centers, rotations and
            enlarged half extents ``he_0, he_1, he_top, he_bottom`` (z up and down from the centre); ``B >= 1``. pad: m added to ``ex`` / ``ey``. min_cell: m. max_cells: cells
            per group at most (about).
        box: ``(B, 16)`` float64, written: rows ``c, R^T row-major, he`` (the kernels' box table).

    Returns:
        ``x0, y0, cs, nx, ny`` and ``(B,)`` int64 ``ix0, ix1, iy0, iy1``.
    """
    nb = c.shape[0]
    ex = np.empty(nb)
    ey = np.empty(nb)
    x0, x1, y0, y1 = np.inf, -np.inf, np.inf, -np.inf
    for b in range(nb):
        hz = max(he[b, 2], he[b, 3])
        ex[b] = ((abs(r[b, 0, 0]) * he[b, 0] + abs(r[b, 0, 1]) * he[b, 1]) + abs(r[b, 0, 2]) * hz) + pad
        ey[b] = ((abs(r[b, 1, 0]) * he[b, 0] + abs(r[b, 1, 1]) * he[b, 1]) + abs(r[b, 1, 2]) * hz) + pad
        x0 = min(x0, c[b, 0] - ex[b])
        x1 = max(x1, c[b, 0] + ex[b])
        y0 = min(y0, c[b, 1] - ey[b])
        y1 = max(y1, c[b, 1] + ey[b])
        for a in range(3):
            box[b, a] = c[b, a]
            for j in range(3):
                box[b, 3 + 3 * a + j] = r[b, j, a]
        for a in range(4):
            box[b, 12 + a] = he[b, a]
    cs = max(min_cell, np.sqrt((x1 - x0) * (y1 - y0) / max_cells))
    nx = int((x1 - x0) // cs) + 1
    ny = int((y1 - y0) // cs) + 1
    ix0 = np.empty(nb, dtype=np.int64)
    ix1 = np.empty(nb, dtype=np.int64)
    iy0 = np.empty(nb, dtype=np.int64)
    iy1 = np.empty(nb, dtype=np.int64)
    for b in range(nb):
        ix0[b] = int(np.floor((c[b, 0] - ex[b] - x0) / cs)) + 1
        ix1[b] = min(int(np.floor((c[b, 0] + ex[b] - x0) / cs)) + 1, nx)
        iy0[b] = int(np.floor((c[b, 1] - ey[b] - y0) / cs)) + 1
        iy1[b] = min(int(np.floor((c[b, 1] + ey[b] - y0) / cs)) + 1, ny)
    return x0, y0, cs, nx, ny, ix0, ix1, iy0, iy1
