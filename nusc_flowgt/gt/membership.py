"""Point-in-box membership (docs/design.md section 3): which box of its sweep each point lies in, and the
BEV grid of boxes (:class:`BoxGrid`) that lists each point's candidate boxes, so that no point is tested
against every box.

:func:`assign_points_to_boxes` gives the rule (margins, depth, ties) and runs it for points already in
W; a build runs the same grid and test through :class:`~nusc_flowgt.gt.labels.LabelPlan`. The loops are
compiled (:func:`~nusc_flowgt.gt._kernels.member_boxes`, ``_box_of`` / ``_slack``).
"""
from __future__ import annotations

from typing import Final, NamedTuple

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF64, NDArrayFloat, NDArrayI32, NDArrayI64, NDArrayInt, NDArrayU8
from nusc_flowgt.gt import _kernels

#: Depths (m) closer than this count as a tie in :func:`assign_points_to_boxes` (lower index wins).
TIE_TOLERANCE_M: Final[float] = 1e-6
#: Smallest BEV cell of the membership prefilter grid, m.
MIN_CELL_M: Final[float] = 1.0
#: m added to each box's bounding rectangle in the prefilter grid, so that the rounding of a point's
#: cell can never drop a box it lies in (exactness is kept: the grid only lists candidates).
CELL_PAD_M: Final[float] = 1e-3
#: Upper bound on cells per group (sweep) of the prefilter grid; the cell grows for huge extents.
MAX_CELLS_PER_GROUP: Final[int] = 1 << 17
#: Most groups (sweeps) of boxes :func:`assign_points_to_boxes` takes (groups are uint8 in the kernel).
MAX_GROUPS: Final[int] = 255


def assign_points_to_boxes(points: NDArrayFloat, group: NDArrayInt, centers: NDArrayFloat,
                           rotations: NDArrayFloat, half_extents: NDArrayFloat, valid: NDArrayBool,
                           margin: float, margin_below: float | None = None) -> NDArrayI32:
    """Membership: the box each point lies in, among the boxes of its group (its sweep).

    A point ``p`` of group ``g`` is inside box ``(m, g)`` when, with ``l = R^T (p - c)`` its
    coordinates in the box frame (full 3D rotation, as the devkit's ``points_in_box``),
    ``|l_a| <= h_a + margin`` on the axes ``a`` = x (length) and y (width), and
    ``-(h_z + margin_below) <= l_z <= h_z + margin`` along z (height): the margin on the sides and
    the top, ``margin_below`` under the bottom face.

    Rule for a point inside several enlarged boxes: it goes to the box it is deepest inside, depth
    ``d = min_a (h_a - |l_a|)`` in metres against the UN-enlarged box (positive inside it, minus the
    distance past the farthest face outside it); depths within :data:`TIE_TOLERANCE_M` of the
    best are ties, which go to the lower ``m`` (so float noise cannot decide a tie).

    Prefilter (no point is tested against every box): the boxes' BEV bounding rectangles are
    rasterised into a grid of cells (at least :data:`MIN_CELL_M` m) per group; each point looks up
    its cell and is tested only against the boxes listed there.

    Arithmetic: one compiled pass over the points (:func:`~nusc_flowgt.gt._kernels.member_boxes`).
    The test is evaluated for every (point, candidate box) pair in float64 (float32 points are
    widened exactly): ``d = p - c``, ``l_a = (R_0a d_0 + R_1a d_1) + R_2a d_2``, inside when
    the slacks ``h_a + margin - |l_a|`` (x, y), ``h_z + margin - l_z`` and ``h_z + margin_below + l_z`` all
    ``>= 0``, the depth their minimum after taking each one's margin off again. The cell lookup is
    float64 too; the grid's padding (:data:`CELL_PAD_M`) makes its rounding harmless.

    Args:
        points: ``(N, 3)`` (or ``(N, >=3)``) points in the frame of the boxes (e.g. W); float32
            and float64 are used as given, other dtypes as float64.
        group: ``(N,)`` ints, each point's group (sweep index); points of a group ``>= G`` (or
            negative) or with non-finite coordinates belong to no box.
        centers: ``(M, G, 3)`` box centers. rotations: ``(M, G, 3, 3)`` ``frame_R_box``.
        half_extents: ``(M, G, 3)`` half sizes along the box axes ``(l/2, w/2, h/2)``.
        valid: ``(M, G)`` bool, which boxes exist; ``G <= 255`` (:data:`MAX_GROUPS`).
        margin: m, pushed out on the side faces and the top face.
        margin_below: m, the bottom face pushed down; None = ``margin`` (every face alike).

    Returns:
        ``(N,)`` int32 box index ``m``, -1 for none.
    """
    pts = kernel_points(points)
    n = pts.shape[0]
    m, g_count = np.asarray(valid).shape
    grp = kernel_groups(group, g_count)
    if grp.shape != (n,):
        raise ValueError(f"group must be ({n},), got {grp.shape}")
    out = np.full(n, -1, dtype=np.int32)
    grid, box_id = box_grid(centers, rotations, half_extents, valid, margin,
                            margin if margin_below is None else margin_below,
                            np.repeat(np.arange(m, dtype=np.int32), g_count).reshape(m, g_count))
    if grid is not None and n:
        _kernels.member_boxes(pts, grp, grid.grid, grid.ny, grid.group_offset, grid.cell_box, grid.multi_start,
                              grid.multi_box, grid.box, grid.margin, grid.margin_below, grid.tie, box_id, out)
    return out


def kernel_points(points: NDArrayFloat) -> NDArrayFloat:
    """``(N, D >= 3)`` C-contiguous float32 (as given) or float64 (anything else) points for the kernels."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (N, >=3), got {pts.shape}")
    if pts.dtype != np.float32 and pts.dtype != np.float64:
        pts = pts.astype(np.float64)
    return np.ascontiguousarray(pts)


def kernel_groups(group: NDArrayInt, groups: int) -> NDArrayU8:
    """``(N,)`` C-contiguous uint8 groups for the kernels: uint8 as given, other ints with every value
    outside ``[0, groups)`` (no box) mapped to 255, which is outside too (``groups <= 255``)."""
    grp = np.asarray(group).reshape(-1)
    if groups > MAX_GROUPS:
        raise ValueError(f"at most {MAX_GROUPS} groups (sweeps) of boxes, got {groups}")
    if grp.dtype != np.uint8:
        grp = np.where((grp >= 0) & (grp < groups), grp, MAX_GROUPS).astype(np.uint8)
    return np.ascontiguousarray(grp)


def box_grid(centers: NDArrayFloat, rotations: NDArrayFloat, half_extents: NDArrayFloat, valid: NDArrayBool,
             margin: float, margin_below: float, label: NDArrayI32) -> tuple[BoxGrid | None, NDArrayI32]:
    """The prefilter grid of the valid boxes of :func:`assign_points_to_boxes` (None if there is none)
    and ``(B,)`` int32 ``label[m, g]`` of each of its boxes (what the kernels write for a member point).

    Args:
        centers, rotations, half_extents, valid, margin, margin_below: as :func:`assign_points_to_boxes`
            (``margin_below`` a number).
        label: ``(M, G)`` int32.
    """
    g_count = np.asarray(valid).shape[1]
    flat = np.flatnonzero(valid)                 # m-major: ties resolve to the lower m
    box_id = np.ascontiguousarray(np.asarray(label, dtype=np.int32).reshape(-1)[flat])
    if flat.size == 0:
        return None, box_id
    grid = BoxGrid.build(np.asarray(centers, dtype=np.float64).reshape(-1, 3)[flat],
                         np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)[flat],
                         np.asarray(half_extents, dtype=np.float64).reshape(-1, 3)[flat], float(margin),
                         float(margin_below), flat % g_count, g_count)
    return grid, box_id


class BoxGrid(NamedTuple):
    """The prefilter of :func:`assign_points_to_boxes`: boxes rasterised into a BEV grid per group, held
    as the compiled kernels take it (the arguments ``grid`` .. ``tie`` of
    :func:`~nusc_flowgt.gt._kernels.member_boxes`; each kernel is passed the fields it reads by name).

    Cells ``1..nx`` x ``1..ny`` of each group cover the boxes' bounding rectangles; a border of
    empty cells (index 0 and ``nx + 1`` / ``ny + 1``, where cell indices are clipped) and an empty
    extra group ``G`` take every point that cannot be in a box. ``B`` boxes (the valid ``(m, g)``,
    m-major); a cell's key is ``(g * (nx + 2) + ix) * (ny + 2) + iy``. Made by :meth:`build`.

    Attributes:
        grid: ``(5,)`` float64 ``x0, y0, cell, nx + 1, ny + 1``: the grid origin (m, W frame; cell 0
            starts there), the cell size (m) and the last cell index along x and y.
        ny: cells along y (``1..ny``, without the border).
        group_offset: ``(256,)`` int64 ``g * cells`` of each uint8 group (``G * cells`` past ``G``), the
            first cell key of each group.
        cell_box: ``((G + 1) * cells,)`` int32 the candidates of each cell: -1 none, ``b >= 0`` the
            one box, ``-2 - j`` several: ``multi_box[multi_start[j] : multi_start[j + 1]]``.
        multi_start: ``(J + 1,)`` int32. multi_box: ``(pairs,)`` int32 boxes of the cells with several
            candidates, by cell then ascending box.
        box: ``(B, 16)`` float64 rows ``c, R^T (row-major), he`` in W: centers, ``frame_R_box``
            transposed, and ``he`` = half length and width plus ``margin``, half height plus ``margin``
            (up) and half height plus ``margin_below`` (down).
        margin: m, the margin of the sides and the top. margin_below: m, the margin under the bottom.
        tie: m, the tie tolerance of depths, :data:`TIE_TOLERANCE_M`.
    """

    grid: NDArrayF64
    ny: int
    group_offset: NDArrayI64
    cell_box: NDArrayI32
    multi_start: NDArrayI32
    multi_box: NDArrayI32
    box: NDArrayF64
    margin: float
    margin_below: float
    tie: float

    @classmethod
    def build(cls, c: NDArrayF64, r: NDArrayF64, half: NDArrayF64, margin: float, margin_below: float,
              box_g: NDArrayInt, groups: int) -> BoxGrid:
        """Grid of boxes ``c, r, half`` (``(B, ...)`` float64) enlarged by ``margin`` (sides, top) and
        ``margin_below`` (bottom), of groups ``box_g`` ``(B,)`` in ``[0, groups)``."""
        he = np.empty((c.shape[0], 4))
        he[:, :3] = half + margin
        he[:, 3] = half[:, 2] + margin_below
        # BEV bounding rectangles of the rotated enlarged boxes, padded so that the rounding of a point's
        # cell can never drop a box it lies in; the cells each covers (ascending box in each cell: ties
        # go to the lower m).
        box = np.empty((c.shape[0], 16))
        x0, y0, cs, nx, ny, ix0, ix1, iy0, iy1 = _kernels.grid_layout(
            np.ascontiguousarray(c), np.ascontiguousarray(r), he, CELL_PAD_M, MIN_CELL_M, MAX_CELLS_PER_GROUP, box)
        ncell = (nx + 2) * (ny + 2)
        cell_box, multi_start, multi_box = _kernels.grid_cells(ix0, ix1, iy0, iy1, np.asarray(box_g, dtype=np.int64),
                                                               ny, ncell, groups)
        return cls(grid=np.array([x0 - cs, y0 - cs, cs, nx + 1, ny + 1], dtype=np.float64), ny=ny,
                   group_offset=(np.minimum(np.arange(256), groups) * ncell).astype(np.int64), cell_box=cell_box,
                   multi_start=multi_start, multi_box=multi_box, box=box, margin=margin, margin_below=margin_below,
                   tie=TIE_TOLERANCE_M)

    def sweep_cells(self, g: int) -> SweepCells:
        """The cell table of group ``g`` (a sweep) for :func:`~nusc_flowgt.gt._kernels.sweep_to_W`."""
        return SweepCells(grid=self.grid, ny=self.ny, key0=int(self.group_offset[g]), cell_box=self.cell_box)


class SweepCells(NamedTuple):
    """The cell table of one sweep's group, as :func:`~nusc_flowgt.gt._kernels.sweep_to_W` takes it
    (:meth:`BoxGrid.sweep_cells`).

    Attributes:
        grid, ny, cell_box: those of the :class:`BoxGrid`. key0: the first cell key of the sweep's group.
    """

    grid: NDArrayF64
    ny: int
    key0: int
    cell_box: NDArrayI32


#: The cell table of a sweep when there is no box (no :class:`BoxGrid`): ``x0, y0, cell, nx + 1, ny + 1``
#: of a grid with ``nx = ny = 0`` (its border cells only, keys 0 .. 3) and its cell table, all empty.
EMPTY_SWEEP_CELLS: Final[SweepCells] = SweepCells(grid=np.array([0.0, 0.0, 1.0, 1.0, 1.0]), ny=0, key0=0,
                                                   cell_box=np.full(4, -1, dtype=np.int32))
