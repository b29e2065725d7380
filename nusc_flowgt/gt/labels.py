"""Per-sample ground truth: membership, rectification transforms, dynamic flag, segment, flow, validity.

Definitions: docs/design.md section 3. What a build runs, per keyframe sample
(:func:`nusc_flowgt.build.compute_sample_arrays`):

* :func:`plan_sample_gt` - everything that depends on the boxes alone: boxes in W
  (:func:`~nusc_flowgt.gt._kernels.poses_in_frame`), :func:`rectification_transforms`
  (``R = W_T_O(t) @ inv(W_T_O(t-k))``), motion validity, :func:`center_displacement` (the dynamic
  flag's measure), each instance's segment, the membership prefilter grid (:class:`_BoxGrid`) and the
  flow table (:func:`_flow_table`, with ``q`` = the box centre);
* per sweep, :func:`~nusc_flowgt.gt._kernels.sweep_to_W` finds each point's candidate boxes as it moves
  the points to W, and :meth:`LabelPlan.label_into` labels them
  (:func:`~nusc_flowgt.gt._kernels.labels_from_entries`: the membership test and tie rule in
  ``_box_of`` / ``_slack``, the flow ``o = R @ p - p`` in ``_flow_into``).

:func:`assign_points_to_boxes` (membership), :func:`point_flows` (flows, with ``q`` = the mean of the
member points) and :func:`compute_sample_gt` (all of it for points already in W) apply the same rules
through the same kernels; the GT sampler and the tests use them, the build does not.

Frames: ``W`` is the keyframe LIDAR_TOP frame (docs/design.md section 2); tracks are GLOBAL.

The loops over the points (membership, labels, flows) are compiled (:mod:`nusc_flowgt.gt._kernels`,
numba); the arithmetic of each is given in its function's docstring here.

Instances and validity (the policy for objects that appear or vanish):

* ``annotated[m]`` True: annotated at the keyframe ``t`` (a detection target). Its box at every
  sweep of the window comes from :func:`~nusc_flowgt.gt.interp.boxes_at_times`; before its first
  annotation (it appeared between keyframes) the box is EXTRAPOLATED or HELD by
  ``GTConfig.outside``. Its motions are valid at every sweep of the window, except that with
  ``GTConfig.extrapolated_valid=False`` sweeps whose box is EXTRAPOLATED or HELD are invalid.
* ``annotated[m]`` False: annotated at an earlier keyframe of the window but not at ``t`` (it
  vanished). Its boxes past its last annotation are held / extrapolated by the same policy and
  used **for membership only**: its points are assigned to it (``instance = m``, segment static or
  dynamic by its displacement) with ``flow_valid`` False, and ``motion_valid[m]`` is all False.
  Such points are never silently called background.
* Background points have flow 0 and ``flow_valid`` True (their rectification offset is 0 by
  definition). ``motions`` is the identity wherever ``motion_valid`` is False (never zeros).
"""
from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final, NamedTuple

import numpy as np
import numpy.typing as npt

from nusc_flowgt._types import NDArrayBool, NDArrayF32, NDArrayF64, NDArrayFloat, NDArrayInt, NDArrayU8
from nusc_flowgt.constants import BoxSource, Segment
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.geometry import inv_transform, yaw_from_rotmat
from nusc_flowgt.gt import _kernels
from nusc_flowgt.gt.interp import PackedTracks, SweepBoxes, Track, check_interp_options

NDArrayI32 = npt.NDArray[np.int32]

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
#: Coefficients of :func:`_flow_table` (``R - I`` entries, rad; ``R q + t - q``, m) below this are
#: rounding noise (a static box's ``W_T_O(t) @ inv(W_T_O(t-k))`` is I to 1e-16) and count as 0.
FLOW_NOISE: Final[float] = 1e-9


@dataclass(frozen=True)
class GTConfig:
    """How the ground truth is derived (recorded in a build's manifest).

    Attributes:
        interp: box interpolator between keyframes, ``"linear"`` (center lerp + quaternion slerp,
            equal to the devkit's ``get_boxes``) or ``"cubic"`` (cubic Hermite centers through the
            neighbouring keyframes + slerp); see :mod:`nusc_flowgt.gt.interp`.
        outside: policy before the first / after the last annotation: ``"extrapolate"`` (constant
            velocity and turn rate from the 2 nearest annotations; 1 annotation -> hold) or ``"hold"``
            (what ``get_boxes`` does). Under ``"hold"`` an instance that appeared between keyframes
            does not move before its first annotation: flows 0 there and no displacement from them.
        box_margin: m, the side faces and the top face of every box are pushed out by this much for
            membership. 0.1 m covers the HDL-32E range noise (about 2 cm), annotation looseness of a
            few cm and the sub-decimetre error of interpolating between 2 Hz keyframes at urban
            speeds, while staying well under the gap between parked cars and taking in only a thin
            ring of ground around a box's footprint.
        box_margin_below: m, the bottom face is pushed down by this much (docs/design.md section 3).
            0 by default: a box's bottom sits on the ground, so any margin below takes in the ground
            returns under the whole footprint (measured with ``flowgt audit``: docs/design.md).
            Builds recorded before this option used ``box_margin`` below too
            (:meth:`from_dict` reads them so).
        dynamic_threshold: m, an instance is dynamic if its box center moves more than this between
            the oldest sweep of the window where it has a box and the keyframe.
        extrapolated_valid: whether motions (and flows) from EXTRAPOLATED / HELD boxes of annotated
            instances count as valid.
    """

    interp: str = "linear"
    outside: str = "extrapolate"
    box_margin: float = 0.1
    box_margin_below: float = 0.0
    dynamic_threshold: float = 0.5
    extrapolated_valid: bool = True

    def __post_init__(self) -> None:
        check_interp_options(self.interp, self.outside)
        if not (math.isfinite(self.box_margin) and self.box_margin >= 0):
            raise FlowGTError(f"--box-margin must be a finite number of metres >= 0, got {self.box_margin}")
        if not (math.isfinite(self.box_margin_below) and self.box_margin_below >= 0):
            raise FlowGTError(
                f"--box-margin-below must be a finite number of metres >= 0, got {self.box_margin_below}")
        if not (math.isfinite(self.dynamic_threshold) and self.dynamic_threshold >= 0):
            raise FlowGTError(
                f"--dynamic-threshold must be a finite number of metres >= 0, got {self.dynamic_threshold}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GTConfig:
        """The config as recorded in a manifest (``dataclasses.asdict`` form). A record without
        ``box_margin_below`` (builds from before that option) enlarged the bottom face by ``box_margin``
        too, and is read so."""
        fields = dict(d)
        if "box_margin_below" not in fields and "box_margin" in fields:
            fields["box_margin_below"] = fields["box_margin"]
        return cls(**fields)


@dataclass
class SampleGT:
    """Ground truth of one keyframe sample (``N`` points, ``M`` instances, ``K`` = the build's nsweeps).

    Columns ``k >= S`` (past the sweeps the window really has) have no box: NaN boxes, source NONE,
    identity motions, motion_valid False.

    Attributes:
        instance: ``(N,)`` int32 (or int16, see ``out`` of :func:`compute_sample_gt`), -1 none, else an
            index into the instance list passed in.
        segment: ``(N,)`` uint8 :class:`~nusc_flowgt.constants.Segment` codes 0/1/2.
        flow: ``(N, 3)`` float32 ``R @ p - p`` in W for member points with valid motion; 0 otherwise.
        flow_valid: ``(N,)`` bool; False for member points whose motion is not valid.
        motions: ``(M, K, 4, 4)`` float32 ``W_T_O(t) @ inv(W_T_O(t-k))``; identity where not valid.
        motion_valid: ``(M, K)`` bool.
        boxes: ``(M, 7)`` float64 keyframe box in W: ``x, y, z, w, l, h, yaw``.
        boxes_sweep: ``(M, K, 7)`` float64 box at each sweep time in W (NaN where none).
        box_source: ``(M, K)`` uint8 :class:`~nusc_flowgt.constants.BoxSource` codes.
        dynamic: ``(M,)`` bool, ``displacement > dynamic_threshold``.
        displacement: ``(M,)`` float64 m, center displacement oldest box -> keyframe box.
        num_points: ``(M,)`` int32 points of the window assigned to each instance.
    """

    instance: NDArrayI32
    segment: NDArrayU8
    flow: NDArrayF32
    flow_valid: NDArrayBool
    motions: NDArrayF32
    motion_valid: NDArrayBool
    boxes: NDArrayF64
    boxes_sweep: NDArrayF64
    box_source: NDArrayU8
    dynamic: NDArrayBool
    displacement: NDArrayF64
    num_points: NDArrayI32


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
    pts = _kernel_points(points)
    n = pts.shape[0]
    m, g_count = np.asarray(valid).shape
    grp = _kernel_groups(group, g_count)
    if grp.shape != (n,):
        raise ValueError(f"group must be ({n},), got {grp.shape}")
    out = np.full(n, -1, dtype=np.int32)
    grid, box_id = _box_grid(centers, rotations, half_extents, valid, margin,
                             margin if margin_below is None else margin_below, np.repeat(np.arange(m, dtype=np.int32), g_count).reshape(m, g_count))
    if grid is not None and n:
        a = grid.kernel_args
        _kernels.member_boxes(pts, grp, a.grid, a.ny, a.group_offset, a.cell_box, a.multi_start, a.multi_box, a.box,
                              a.margin, a.margin_below, a.tie, box_id, out)
    return out


def _kernel_points(points: NDArrayFloat) -> NDArrayFloat:
    """``(N, D >= 3)`` C-contiguous float32 (as given) or float64 (anything else) points for the kernels."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (N, >=3), got {pts.shape}")
    if pts.dtype != np.float32 and pts.dtype != np.float64:
        pts = pts.astype(np.float64)
    return np.ascontiguousarray(pts)


def _kernel_groups(group: NDArrayInt, groups: int) -> NDArrayU8:
    """``(N,)`` C-contiguous uint8 groups for the kernels: uint8 as given, other ints with every value
    outside ``[0, groups)`` (no box) mapped to 255, which is outside too (``groups <= 255``)."""
    grp = np.asarray(group).reshape(-1)
    if groups > MAX_GROUPS:
        raise ValueError(f"at most {MAX_GROUPS} groups (sweeps) of boxes, got {groups}")
    if grp.dtype != np.uint8:
        grp = np.where((grp >= 0) & (grp < groups), grp, MAX_GROUPS).astype(np.uint8)
    return np.ascontiguousarray(grp)


def _box_grid(centers: NDArrayFloat, rotations: NDArrayFloat, half_extents: NDArrayFloat, valid: NDArrayBool,
              margin: float, margin_below: float, label: NDArrayI32) -> tuple[_BoxGrid | None, NDArrayI32]:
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
    grid = _BoxGrid.build(np.asarray(centers, dtype=np.float64).reshape(-1, 3)[flat],
                          np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)[flat],
                          np.asarray(half_extents, dtype=np.float64).reshape(-1, 3)[flat], float(margin),
                          float(margin_below), flat % g_count, g_count)
    return grid, box_id


@dataclass(frozen=True)
class _BoxGrid:
    """The prefilter of :func:`assign_points_to_boxes`: boxes rasterised into a BEV grid per group.

    Cells ``1..nx`` x ``1..ny`` of each group cover the boxes' bounding rectangles; a border of
    empty cells (index 0 and ``nx + 1`` / ``ny + 1``, where cell indices are clipped) and an empty
    extra group ``G`` take every point that cannot be in a box. ``B`` boxes (the valid ``(m, g)``,
    m-major); a cell's key is ``(g * (nx + 2) + ix) * (ny + 2) + iy``.

    Attributes:
        x0, y0, cell: grid origin (m; cell 0 starts there) and cell size (m). nx, ny, groups: sizes.
        group_offset: ``(256,)`` int64 ``g * cells`` of each uint8 group (``G * cells`` past ``G``).
        cell_box: ``((G + 1) * cells,)`` int32 the candidates of each cell: -1 none, ``b >= 0`` the
            one box, ``-2 - j`` several: ``multi_box[multi_start[j] : multi_start[j + 1]]``.
        multi_start: ``(J + 1,)`` int32. multi_box: ``(pairs,)`` int32 boxes of the cells with several
            candidates, by cell then ascending box.
        box: ``(B, 16)`` float64 rows ``c, R^T (row-major), he``: centers, ``frame_R_box``
            transposed, and ``he`` = half length and width plus ``margin``, half height plus ``margin``
            (up) and half height plus ``margin_below`` (down).
        margin: m, the margin of the sides and the top. margin_below: m, the margin under the bottom.
    """

    x0: float
    y0: float
    cell: float
    nx: int
    ny: int
    groups: int
    group_offset: npt.NDArray[np.int64]
    cell_box: NDArrayI32
    multi_start: NDArrayI32
    multi_box: NDArrayI32
    box: NDArrayF64
    margin: float
    margin_below: float

    @classmethod
    def build(cls, c: NDArrayF64, r: NDArrayF64, half: NDArrayF64, margin: float, margin_below: float,
              box_g: NDArrayInt, groups: int) -> _BoxGrid:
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
        return cls(x0=x0 - cs, y0=y0 - cs, cell=cs, nx=nx, ny=ny, groups=groups,
                   group_offset=(np.minimum(np.arange(256), groups) * ncell).astype(np.int64), cell_box=cell_box,
                   multi_start=multi_start, multi_box=multi_box, box=box, margin=margin, margin_below=margin_below)

    @functools.cached_property
    def kernel_args(self) -> GridKernelArgs:
        """The grid as the kernels take it (:class:`GridKernelArgs`), made once."""
        return GridKernelArgs(
            grid=np.array([self.x0, self.y0, self.cell, self.nx + 1, self.ny + 1], dtype=np.float64), ny=self.ny,
            group_offset=self.group_offset, cell_box=self.cell_box, multi_start=self.multi_start,
            multi_box=self.multi_box, box=self.box, margin=self.margin, margin_below=self.margin_below,
            tie=TIE_TOLERANCE_M)


class GridKernelArgs(NamedTuple):
    """A :class:`_BoxGrid` as the compiled kernels take it (the arguments ``grid`` .. ``tie`` of
    :func:`~nusc_flowgt.gt._kernels.member_boxes`; each kernel is passed the fields it reads by name).

    Attributes:
        grid: ``(5,)`` float64 ``x0, y0, cell, nx + 1, ny + 1``. ny: cells along y.
        group_offset: ``(256,)`` int64 first cell key of each group. cell_box: ``((G + 1) * cells,)`` int32.
        multi_start: ``(J + 1,)`` int32. multi_box: ``(pairs,)`` int32. box: ``(B, 16)`` float64 (W frame).
        margin, margin_below: m. tie: m, :data:`TIE_TOLERANCE_M`.
    """

    grid: NDArrayF64
    ny: int
    group_offset: npt.NDArray[np.int64]
    cell_box: NDArrayI32
    multi_start: NDArrayI32
    multi_box: NDArrayI32
    box: NDArrayF64
    margin: float
    margin_below: float
    tie: float


class SweepCells(NamedTuple):
    """The cell table of one sweep's group, as :func:`~nusc_flowgt.gt._kernels.sweep_to_W` takes it.

    Attributes:
        grid: ``(5,)`` float64 ``x0, y0, cell, nx + 1, ny + 1``. ny: cells along y.
        key0: the first cell key of the sweep's group. cell_box: ``(keys,)`` int32 candidates per key.
    """

    grid: NDArrayF64
    ny: int
    key0: int
    cell_box: NDArrayI32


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
    :func:`_flow_table`) with ``q`` the mean of the points of ``(m, k)``, so that float32 arithmetic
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
    pts = _kernel_points(points)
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
    table, mv = _flow_table(mot, motion_valid, ref)
    mk_all = np.full(n, -1, dtype=np.int32)
    mk_all[fg] = mk
    flow = np.empty((n, 3), dtype=np.float32)                              # every entry written
    valid = np.empty(n, dtype=bool)
    _kernels.flows_into(pts, mk_all, table, mv, flow, valid)
    return flow, valid


def _flow_table(motions: NDArrayFloat, motion_valid: NDArrayBool, ref: NDArrayFloat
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


def _label_outputs(n: int, out: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The per-point outputs of :func:`compute_sample_gt`: ``out`` after checking it, or new arrays."""
    if out is None:
        return (np.empty(n, dtype=np.int32), np.empty(n, dtype=np.uint8), np.empty((n, 3), dtype=np.float32),
                np.empty(n, dtype=bool))
    specs = (("instance", (n,), (np.int32, np.int16)), ("segment", (n,), (np.uint8,)),
             ("flow", (n, 3), (np.float32,)), ("flow_valid", (n,), (np.bool_,)))
    for a, (name, shape, dtypes) in zip(out, specs):
        if a.shape != shape or a.dtype not in dtypes or not a.flags.c_contiguous or not a.flags.writeable:
            raise ValueError(f"out {name} must be a writable C-contiguous {shape} array of "
                             f"{' or '.join(np.dtype(d).name for d in dtypes)}, got {a.dtype} {a.shape}")
    return out


def time_lag_seconds(t_keyframe_us: int, t_sweeps_us: NDArrayInt) -> NDArrayF32:
    """``(S,)`` float32 ``(t_keyframe - t_sweep) * 1e-6`` seconds, computed in float64 (docs/design.md section 2)."""
    return ((int(t_keyframe_us) - np.asarray(t_sweeps_us, dtype=np.int64)) * 1e-6).astype(np.float32)


@dataclass(frozen=True)
class LabelPlan:
    """What labelling one keyframe sample's points needs, from its boxes alone (:func:`plan_sample_gt`):
    its per-instance ground truth and the prefilter grid and flow table of the per-point pass.

    A build makes it before reading the sample's sweeps; for each sweep it looks up the points' cell
    entries while it moves them to W and labels them (:meth:`label_sweep`); then :meth:`result`. :meth:`label` does all of it for points
    already in W.

    Attributes:
        sweeps: ``S``, sweeps of the window.
        motions, motion_valid, boxes_sweep, box_source, dynamic, displacement: as :class:`SampleGT`
            (``motions`` float64 here; ``K`` = ``motion_valid.shape[1]``).
        grid: the prefilter grid of the boxes (:class:`_BoxGrid`), None when there is no box.
        box_id: ``(B,)`` int32 flat ``m * K + k`` of each grid box. instance_of: ``(M * K,)`` int32,
            segment_of: ``(M * K,)`` uint8, what a member point of ``(m, k)`` gets. table: ``(M * K, 16)``
            float32 flow table (:func:`_flow_table`). flat_valid: ``(M * K,)`` bool.
    """

    sweeps: int
    motions: NDArrayF64
    motion_valid: NDArrayBool
    boxes_sweep: NDArrayF64
    box_source: NDArrayU8
    dynamic: NDArrayBool
    displacement: NDArrayF64
    grid: _BoxGrid | None
    box_id: NDArrayI32
    instance_of: NDArrayI32
    segment_of: NDArrayU8
    table: NDArrayF32
    flat_valid: NDArrayBool

    def sweep_cells(self, k: int) -> SweepCells:
        """The cell table of sweep ``k`` for :func:`~nusc_flowgt.gt._kernels.sweep_to_W` (a one-cell
        empty grid when there is no box: every entry -1)."""
        if self.grid is None:
            return _EMPTY_SWEEP_CELLS
        g = self.grid
        return SweepCells(grid=g.kernel_args.grid, ny=g.ny, key0=int(g.group_offset[k]), cell_box=g.cell_box)

    def label_sweep(self, k: int, raw: NDArrayF32, W_R_sweep: NDArrayF32, W_t_sweep: NDArrayF32, identity: bool,
                    xyz: NDArrayF32, intensity: NDArrayF32, entries: NDArrayI32,
                    out: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], box_points: npt.NDArray[np.int64]
                    ) -> int:
        """Move sweep ``k``'s rows to W, dropping non-finite rows, and label the kept points, while they
        are in the CPU cache (:func:`~nusc_flowgt.gt._kernels.sweep_to_W`, then :meth:`label_into`).

        Args:
            k: the sweep's index in the window (0 = keyframe).
            raw: ``(n, 5)`` float32 ``.pcd.bin`` rows in the sweep's sensor frame, C-contiguous.
            W_R_sweep: ``(3, 3)`` float32. W_t_sweep: ``(3,)`` float32. identity: whether ``W_T_sweep``
                is exactly the identity (the coordinates are then copied unchanged).
            xyz: ``(>= n, 3)`` float32 and intensity: ``(>= n,)`` float32, the rows in W, written
                (rows ``0 .. kept - 1``). entries: ``(>= n,)`` int32 work array (contents undefined).
            out: ``instance, segment, flow, flow_valid``, each with ``>= n`` rows, as ``out`` of
                :func:`compute_sample_gt`; rows ``0 .. kept - 1`` written.
            box_points: from :meth:`new_counts`, incremented by the points of each box.

        Returns:
            ``kept``, the number of rows kept (finite ``x, y, z`` and intensity).
        """
        c = self.sweep_cells(k)
        kept = _kernels.sweep_to_W(raw, W_R_sweep, W_t_sweep, identity, c.grid, c.ny, c.key0, c.cell_box, xyz,
                                   intensity, entries)
        instance, segment, flow, flow_valid = out
        self.label_into(xyz[:kept], entries[:kept], (instance[:kept], segment[:kept], flow[:kept], flow_valid[:kept]),
                        box_points)
        return kept

    def label(self, points_W: NDArrayFloat, sweep_index: NDArrayInt,
              out: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None) -> SampleGT:
        """The ground truth of the sample with its points (:func:`compute_sample_gt`).

        Args:
            points_W: ``(N, 3)`` (or ``(N, >=3)``) points in W. sweep_index: ``(N,)``, ``< S``.
            out: as :func:`compute_sample_gt`.
        """
        pts = np.asarray(points_W)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"points_W must be (N, >=3), got {pts.shape}")
        n = pts.shape[0]
        sweep = np.asarray(sweep_index)
        if sweep.shape != (n,):
            raise ValueError(f"sweep_index must be ({n},), got {sweep.shape}")
        if n and int(sweep.max()) >= self.sweeps:
            raise ValueError(f"sweep_index has {int(sweep.max())} but the window has only {self.sweeps} sweeps")
        labels = _label_outputs(n, out)                                     # every entry written below
        kpts = _kernel_points(pts)
        entries = np.full(n, -1, dtype=np.int32)
        if self.grid is not None and n:
            a = self.grid.kernel_args
            _kernels.cell_entries(kpts, _kernel_groups(sweep, self.motion_valid.shape[1]), a.grid, a.ny,
                                  a.group_offset, a.cell_box, entries)
        box_points = self.new_counts()
        self.label_into(kpts, entries, labels, box_points)
        return self.result(labels, box_points)

    def new_counts(self) -> npt.NDArray[np.int64]:
        """``(M * K,)`` int64 zeros: the per-box point counts :meth:`label_into` increments."""
        return np.zeros(self.table.shape[0], dtype=np.int64)

    def label_into(self, points: NDArrayFloat, entries: NDArrayI32,
                   out: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], box_points: npt.NDArray[np.int64]
                   ) -> None:
        """Labels of some of the sample's points (e.g. one sweep's, while they are in the CPU cache) into
        ``out``, without the checks of :meth:`label`.

        Args:
            points: ``(n, >=3)`` C-contiguous float32 / float64 points in W.
            entries: ``(n,)`` int32 C-contiguous, their cell entries (found with :meth:`sweep_cells` by
                :func:`~nusc_flowgt.gt._kernels.sweep_to_W`, or by ``cell_entries``).
            out: ``instance, segment, flow, flow_valid`` of these rows, as ``out`` of
                :func:`compute_sample_gt`, written.
            box_points: from :meth:`new_counts`, incremented by the points of each box.
        """
        instance, segment, flow, flow_valid = out
        if self.grid is None:                                             # every point is background
            _kernels.background_into(instance, segment, flow, flow_valid)
            return
        a = self.grid.kernel_args
        _kernels.labels_from_entries(points, entries, a.multi_start, a.multi_box, a.box, a.margin, a.margin_below,
                                     a.tie, self.box_id, self.instance_of,
                                     self.segment_of, self.table, self.flat_valid, instance, segment, flow, flow_valid,
                                     box_points)

    def result(self, out: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
               box_points: npt.NDArray[np.int64]) -> SampleGT:
        """The :class:`SampleGT` of the sample from its points' labels ``out`` (every row written by
        :meth:`label_into`) and their per-box counts."""
        instance, segment, flow, flow_valid = out
        m, k_all = self.motion_valid.shape
        return SampleGT(
            instance=instance, segment=segment, flow=flow, flow_valid=flow_valid,
            motions=self.motions.astype(np.float32), motion_valid=self.motion_valid,
            boxes=self.boxes_sweep[:, 0].copy(), boxes_sweep=self.boxes_sweep, box_source=self.box_source,
            dynamic=self.dynamic, displacement=self.displacement,
            num_points=box_points.reshape(m, k_all).sum(axis=1).astype(np.int32))


#: :meth:`LabelPlan.sweep_cells` without boxes: ``x0, y0, cell, nx + 1, ny + 1`` of a grid with
#: ``nx = ny = 0`` (its border cells only, keys 0 .. 3) and its cell table, all empty.
_EMPTY_SWEEP_CELLS: Final[SweepCells] = SweepCells(grid=np.array([0.0, 0.0, 1.0, 1.0, 1.0]), ny=0, key0=0,
                                                    cell_box=np.full(4, -1, dtype=np.int32))


def plan_sample_gt(sweep_times_us: NDArrayInt, global_T_W: NDArrayFloat,
                   tracks: Sequence[Track] | PackedTracks | SweepBoxes, annotated: NDArrayBool, nsweeps: int,
                   config: GTConfig) -> LabelPlan:
    """The per-instance ground truth of one keyframe sample and what labelling its points needs
    (:func:`compute_sample_gt` without the points; arguments as there)."""
    times = np.asarray(sweep_times_us, dtype=np.int64).reshape(-1)
    s = times.shape[0]
    k_all = int(nsweeps)
    if not 1 <= s <= k_all:
        raise ValueError(f"need 1 <= len(sweep_times_us) <= nsweeps, got {s} sweeps for nsweeps={k_all}")
    g_T_w = np.asarray(global_T_W, dtype=np.float64)
    if g_T_w.shape != (4, 4):
        raise ValueError(f"global_T_W must be (4, 4), got {g_T_w.shape}")
    ann = np.asarray(annotated, dtype=bool).reshape(-1)
    if isinstance(tracks, SweepBoxes):
        m = tracks.source.shape[0]
        if tracks.source.shape != (m, s):
            raise ValueError(f"the boxes must be at the {s} sweep times, got {tracks.source.shape[1]}")
    else:
        m = tracks.counts.shape[0] if isinstance(tracks, PackedTracks) else len(tracks)
    if ann.shape != (m,):
        raise ValueError(f"annotated must be ({m},), got {ann.shape}")

    # Boxes at the sweep times, global -> W.
    boxes_sweep = np.full((m, k_all, 7), np.nan)
    source = np.zeros((m, k_all), dtype=np.uint8)
    W_T_O = np.broadcast_to(np.eye(4), (m, k_all, 4, 4)).copy()
    half = np.zeros((m, k_all, 3))
    if m:
        if isinstance(tracks, SweepBoxes):
            c_g, q_g, size, src = tracks
        else:
            packed = tracks if isinstance(tracks, PackedTracks) else PackedTracks.from_tracks(tracks, config.interp)
            c_g, q_g, size, src = packed.boxes_at(times, config.interp, config.outside)
        W_T_g = inv_transform(g_T_w)
        poses = np.empty((m * s, 4, 4))
        _kernels.poses_in_frame(W_T_g, np.ascontiguousarray(c_g, dtype=np.float64).reshape(-1, 3),
                                np.ascontiguousarray(q_g, dtype=np.float64).reshape(-1, 4), poses)
        W_T_O[:, :s] = poses.reshape(m, s, 4, 4)                  # W_T_g @ global_T_O
        source[:, :s] = src
        boxes_sweep[:, :s, :3] = W_T_O[:, :s, :3, 3]
        boxes_sweep[:, :s, 3:6] = size
        boxes_sweep[:, :s, 6] = yaw_from_rotmat(W_T_O[:, :s, :3, :3])
        half[:, :s] = size[..., [1, 0, 2]] / 2          # (l, w, h) / 2 along box x, y, z
    has_box = source != np.uint8(BoxSource.NONE)     # numpy scalars: an IntEnum takes numpy's slow path

    # Motions and their validity.
    trusted = (source == np.uint8(BoxSource.EXACT)) | (source == np.uint8(BoxSource.INTERPOLATED))
    motion_valid = ann[:, None] & has_box
    if not config.extrapolated_valid:
        motion_valid &= trusted & trusted[:, :1]
    motions = rectification_transforms(W_T_O, motion_valid)

    # Dynamic flag.
    displacement = center_displacement(boxes_sweep[..., :3], has_box)
    dynamic = displacement > config.dynamic_threshold

    # Membership (assign_points_to_boxes) by flat (m, k) index; each member point's instance, segment and
    # flow (point_flows, with q = the box centers) by flat index.
    grid, box_id = _box_grid(W_T_O[..., :3, 3], W_T_O[..., :3, :3], half, has_box, config.box_margin,
                             config.box_margin_below, np.arange(m * k_all, dtype=np.int32).reshape(m, k_all))
    instance_of = np.repeat(np.arange(m, dtype=np.int32), k_all)
    segment_of = np.repeat(np.where(dynamic, np.uint8(Segment.DYNAMIC_FG), np.uint8(Segment.STATIC_FG)), k_all)
    table, flat_valid = _flow_table(motions, motion_valid, W_T_O[..., :3, 3])
    return LabelPlan(sweeps=s, motions=motions, motion_valid=motion_valid, boxes_sweep=boxes_sweep,
                     box_source=source, dynamic=dynamic, displacement=displacement, grid=grid, box_id=box_id,
                     instance_of=instance_of, segment_of=segment_of, table=table, flat_valid=flat_valid)


def compute_sample_gt(points_W: NDArrayFloat, sweep_index: NDArrayInt, sweep_times_us: NDArrayInt,
                      global_T_W: NDArrayFloat, tracks: Sequence[Track] | PackedTracks | SweepBoxes,
                      annotated: NDArrayBool, nsweeps: int, config: GTConfig,
                      out: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None) -> SampleGT:
    """All ground truth of one keyframe sample (docs/design.md section 3; policies in the module docstring):
    :func:`plan_sample_gt`, then :meth:`LabelPlan.label` of the points.

    Args:
        points_W: ``(N, 3)`` (or ``(N, >=3)``) float points in W, every sweep already moved to W.
        sweep_index: ``(N,)`` uint8, 0 = keyframe sweep, k = k steps back (``< S``).
        sweep_times_us: ``(S,)`` int64 sweep timestamps, index k = k steps back, ``1 <= S <= nsweeps``;
            ``[0]`` is the keyframe's LIDAR_TOP timestamp (= the sample's, so annotated boxes are EXACT).
        global_T_W: ``(4, 4)`` float64, the keyframe LIDAR_TOP frame in global.
        tracks: ``M`` instances' annotations (global frame), in the order of the instance list; or the
            same already packed with ``config.interp`` (:meth:`PackedTracks.from_tracks`); or their boxes
            at ``sweep_times_us`` already
            interpolated with ``config.interp`` and ``config.outside`` (``(M, S)``, e.g. at every sweep
            of a scene once, then :meth:`SweepBoxes.take`).
        annotated: ``(M,)`` bool, annotated at this keyframe.
        nsweeps: ``K``, the build's window length (second axis of the per-instance outputs).
        config: :class:`GTConfig`.
        out: where to write the per-point labels (e.g. a shard writer's buffers): C-contiguous
            ``instance`` ``(N,)`` int32 or int16, ``segment`` ``(N,)`` uint8, ``flow`` ``(N, 3)`` float32,
            ``flow_valid`` ``(N,)`` bool; None to allocate them (instance int32).

    Returns:
        :class:`SampleGT` (its per-point arrays are ``out`` when given).
    """
    pts = np.asarray(points_W)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points_W must be (N, >=3), got {pts.shape}")
    plan = plan_sample_gt(sweep_times_us, global_T_W, tracks, annotated, nsweeps, config)
    return plan.label(pts, sweep_index, out)
