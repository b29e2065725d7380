"""Per-sample ground truth: instance, segment, flow and validity of each point, and the per-instance
motions, boxes and dynamic flag of one keyframe sample.

Definitions: docs/design.md section 3. What a build runs, per keyframe sample
(:func:`nusc_flowgt.build.scene.compute_sample_arrays`):

* :func:`plan_sample_gt` - everything that depends on the boxes alone: boxes in W
  (:func:`~nusc_flowgt.gt._kernels.poses_in_frame`),
  :func:`~nusc_flowgt.gt.motion.rectification_transforms` (``R = W_T_O(t) @ inv(W_T_O(t-k))``), motion
  validity, :func:`~nusc_flowgt.gt.motion.center_displacement` (the dynamic flag's measure), each
  instance's segment, the membership prefilter grid (:class:`~nusc_flowgt.gt.membership.BoxGrid`) and
  the flow table (:func:`~nusc_flowgt.gt.motion.flow_table`, with ``q`` = the box centre);
* per sweep, :func:`~nusc_flowgt.gt._kernels.sweep_to_W` finds each point's candidate boxes as it moves
  the points to W, and :meth:`LabelPlan.label_into` labels them
  (:func:`~nusc_flowgt.gt._kernels.labels_from_entries`: the membership test and tie rule in
  ``_box_of`` / ``_slack``, the flow ``o = R @ p - p`` in ``_flow_into``).

:func:`~nusc_flowgt.gt.membership.assign_points_to_boxes` (membership),
:func:`~nusc_flowgt.gt.motion.point_flows` (flows, with ``q`` = the mean of the member points) and
:func:`compute_sample_gt` (all of it for points already in W) apply the same rules through the same
kernels; the GT sampler and the tests use them, the build does not.

Frames: ``W`` is the keyframe LIDAR_TOP frame (docs/design.md section 2); tracks are GLOBAL.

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

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from nusc_flowgt._types import (NDArrayBool, NDArrayF32, NDArrayF64, NDArrayFloat, NDArrayI32, NDArrayI64, NDArrayInt,
                                NDArrayU8)
from nusc_flowgt.constants import BoxSource, Segment
from nusc_flowgt.geometry import inv_transform, yaw_from_rotmat
from nusc_flowgt.gt import _kernels
from nusc_flowgt.gt.config import GTConfig
from nusc_flowgt.gt.interp import PackedTracks, SweepBoxes, Track
from nusc_flowgt.gt.membership import EMPTY_SWEEP_CELLS, BoxGrid, SweepCells, box_grid, kernel_groups, kernel_points
from nusc_flowgt.gt.motion import center_displacement, flow_table, rectification_transforms

#: The per-point labels ``instance, segment, flow, flow_valid`` of some points (``out`` of
#: :func:`compute_sample_gt`): ``(n,)`` int32 or int16, ``(n,)`` uint8, ``(n, 3)`` float32, ``(n,)`` bool.
PointLabels = tuple[NDArrayInt, NDArrayU8, NDArrayF32, NDArrayBool]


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

    instance: NDArrayInt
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


def _label_outputs(n: int, out: PointLabels | None) -> PointLabels:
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
    entries while it moves them to W and labels them (:meth:`label_sweep`); then :meth:`result`.
    :meth:`label` does all of it for points already in W.

    Attributes:
        sweeps: ``S``, sweeps of the window.
        motions, motion_valid, boxes_sweep, box_source, dynamic, displacement: as :class:`SampleGT`
            (``motions`` float64 here; ``K`` = ``motion_valid.shape[1]``).
        grid: the prefilter grid of the boxes (:class:`~nusc_flowgt.gt.membership.BoxGrid`), None when
            there is no box.
        box_id: ``(B,)`` int32 flat ``m * K + k`` of each grid box. instance_of: ``(M * K,)`` int32,
            segment_of: ``(M * K,)`` uint8, what a member point of ``(m, k)`` gets. table: ``(M * K, 16)``
            float32 flow table (:func:`~nusc_flowgt.gt.motion.flow_table`). flat_valid: ``(M * K,)`` bool.
    """

    sweeps: int
    motions: NDArrayF64
    motion_valid: NDArrayBool
    boxes_sweep: NDArrayF64
    box_source: NDArrayU8
    dynamic: NDArrayBool
    displacement: NDArrayF64
    grid: BoxGrid | None
    box_id: NDArrayI32
    instance_of: NDArrayI32
    segment_of: NDArrayU8
    table: NDArrayF32
    flat_valid: NDArrayBool

    def sweep_cells(self, k: int) -> SweepCells:
        """The cell table of sweep ``k`` for :func:`~nusc_flowgt.gt._kernels.sweep_to_W` (a one-cell
        empty grid when there is no box: every entry -1)."""
        if self.grid is None:
            return EMPTY_SWEEP_CELLS
        return self.grid.sweep_cells(k)

    def label_sweep(self, k: int, raw: NDArrayF32, W_R_sweep: NDArrayF32, W_t_sweep: NDArrayF32, identity: bool,
                    xyz: NDArrayF32, intensity: NDArrayF32, entries: NDArrayI32,
                    out: PointLabels, box_points: NDArrayI64) -> int:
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
        kept: int = _kernels.sweep_to_W(raw, W_R_sweep, W_t_sweep, identity, c.grid, c.ny, c.key0, c.cell_box, xyz,
                                        intensity, entries)
        instance, segment, flow, flow_valid = out
        self.label_into(xyz[:kept], entries[:kept], (instance[:kept], segment[:kept], flow[:kept], flow_valid[:kept]),
                        box_points)
        return kept

    def label(self, points_W: NDArrayFloat, sweep_index: NDArrayInt,
              out: PointLabels | None = None) -> SampleGT:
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
        kpts = kernel_points(pts)
        entries = np.full(n, -1, dtype=np.int32)
        if self.grid is not None and n:
            g = self.grid
            _kernels.cell_entries(kpts, kernel_groups(sweep, self.motion_valid.shape[1]), g.grid, g.ny,
                                  g.group_offset, g.cell_box, entries)
        box_points = self.new_counts()
        self.label_into(kpts, entries, labels, box_points)
        return self.result(labels, box_points)

    def new_counts(self) -> NDArrayI64:
        """``(M * K,)`` int64 zeros: the per-box point counts :meth:`label_into` increments."""
        return np.zeros(self.table.shape[0], dtype=np.int64)

    def label_into(self, points: NDArrayFloat, entries: NDArrayI32,
                   out: PointLabels, box_points: NDArrayI64) -> None:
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
        g = self.grid
        _kernels.labels_from_entries(points, entries, g.multi_start, g.multi_box, g.box, g.margin, g.margin_below,
                                     g.tie, self.box_id, self.instance_of,
                                     self.segment_of, self.table, self.flat_valid, instance, segment, flow, flow_valid,
                                     box_points)

    def result(self, out: PointLabels, box_points: NDArrayI64) -> SampleGT:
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
    grid, box_id = box_grid(W_T_O[..., :3, 3], W_T_O[..., :3, :3], half, has_box, config.box_margin,
                            config.box_margin_below, np.arange(m * k_all, dtype=np.int32).reshape(m, k_all))
    instance_of = np.repeat(np.arange(m, dtype=np.int32), k_all)
    segment_of = np.repeat(np.where(dynamic, np.uint8(Segment.DYNAMIC_FG), np.uint8(Segment.STATIC_FG)), k_all)
    table, flat_valid = flow_table(motions, motion_valid, W_T_O[..., :3, 3])
    return LabelPlan(sweeps=s, motions=motions, motion_valid=motion_valid, boxes_sweep=boxes_sweep,
                     box_source=source, dynamic=dynamic, displacement=displacement, grid=grid, box_id=box_id,
                     instance_of=instance_of, segment_of=segment_of, table=table, flat_valid=flat_valid)


def compute_sample_gt(points_W: NDArrayFloat, sweep_index: NDArrayInt, sweep_times_us: NDArrayInt,
                      global_T_W: NDArrayFloat, tracks: Sequence[Track] | PackedTracks | SweepBoxes,
                      annotated: NDArrayBool, nsweeps: int, config: GTConfig,
                      out: PointLabels | None = None) -> SampleGT:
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
