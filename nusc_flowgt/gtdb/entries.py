"""From one :class:`~nusc_flowgt.sample.Sample` to GT-database entries (pure numpy, no I/O).

An *entry* is one annotated object of one sample with its whole trajectory over the sample's sweep
window: every point the build assigned to it in every sweep, the box at every sweep and the
rectification transform of every sweep, all expressed in the object's *keyframe box frame*
``B0 = W_T_box`` (:func:`nusc_flowgt.gtdb.boxes.box_to_transform` of the keyframe box). With
``p_W`` a point in W, ``R_W`` its sweep's rectification and ``B_k`` the box at sweep ``k``:

* point ``p_box = inv(B0) @ p_W``; flow ``f_box = rot(inv(B0)) @ f_W``;
* motion ``R_box = inv(B0) @ R_W @ B0`` (so that ``R_box @ p_box = inv(B0) @ R_W @ p_W``);
* relative box pose ``inv(B0) @ B_k``, stored as ``dx, dy, dz, dyaw`` (boxes are yaw-only);
* keyframe velocity ``v_box = rot(inv(B0)) @ v_W`` (rotated only, never translated).

Placing an entry at any keyframe pose ``B`` in another sample's frame is then ``B @ p_box``,
``B @ R_box @ inv(B)``, ``B @ (inv(B0) @ B_k)`` and ``rot(B) @ v_box``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF32, NDArrayF64, NDArrayI64, NDArrayInt, NDArrayStr, NDArrayU8
from nusc_flowgt.constants import DETECTION_CLASSES
from nusc_flowgt.geometry import inv_transform, matmul
from nusc_flowgt.gt import center_displacement
from nusc_flowgt.gtdb.boxes import box_to_transform, wrap_angle
from nusc_flowgt.sample import Sample


@dataclass
class EntryBatch:
    """Entries of one or more samples: ``E`` entries, ``P`` points, ``K`` sweeps of the build.

    Per entry (``E`` rows): ``sample_token``, ``scene``, ``instance_token``, ``class_name`` (a detection
    class, never ``ignore``), ``category`` (the nuScenes category), ``attribute`` (``E`` str arrays); ``instance_index`` ``(E,)`` int32 (index in the source sample);
    ``num_lidar_pts`` ``(E,)`` int32; ``dynamic`` ``(E,)`` bool; ``displacement`` ``(E,)`` float32 m;
    ``box`` ``(E, 7)`` float64 keyframe box in the source W; ``box_rel`` ``(E, K, 4)`` float64
    ``dx, dy, dz, dyaw`` of the box at each sweep in the keyframe box frame (NaN where none);
    ``box_source`` ``(E, K)`` uint8; ``motion`` ``(E, K, 4, 4)`` float32 rectification in the box frame;
    ``motion_valid`` ``(E, K)`` bool; ``velocity`` ``(E, 3)`` float32 m/s in the box frame;
    ``num_points_sweep`` ``(E, K)`` int32.

    Per point (``P`` rows, entry after entry, sorted by sweep inside an entry): ``xyz`` ``(P, 3)``
    float32 and ``flow`` ``(P, 3)`` float32 in the keyframe box frame, ``intensity`` ``(P,)``
    float32, ``time_lag`` ``(P,)`` float32 s, ``sweep_index`` ``(P,)`` uint8, ``flow_valid`` ``(P,)`` bool.
    """

    sample_token: NDArrayStr
    scene: NDArrayStr
    instance_token: NDArrayStr
    class_name: NDArrayStr
    category: NDArrayStr
    attribute: NDArrayStr
    instance_index: NDArrayInt
    num_lidar_pts: NDArrayInt
    dynamic: NDArrayBool
    displacement: NDArrayF32
    box: NDArrayF64
    box_rel: NDArrayF64
    box_source: NDArrayU8
    motion: NDArrayF32
    motion_valid: NDArrayBool
    velocity: NDArrayF32
    num_points_sweep: NDArrayInt
    xyz: NDArrayF32
    intensity: NDArrayF32
    time_lag: NDArrayF32
    sweep_index: NDArrayU8
    flow: NDArrayF32
    flow_valid: NDArrayBool

    ENTRY_FIELDS = ("sample_token", "scene", "instance_token", "class_name", "category", "attribute",
                    "instance_index", "num_lidar_pts", "dynamic", "displacement", "box", "box_rel",
                    "box_source", "motion", "motion_valid", "velocity", "num_points_sweep")
    POINT_FIELDS = ("xyz", "intensity", "time_lag", "sweep_index", "flow", "flow_valid")

    def __len__(self) -> int:
        return int(self.instance_index.shape[0])

    @property
    def num_points(self) -> int:
        """``P``, the points of all entries."""
        return int(self.xyz.shape[0])

    @classmethod
    def concat(cls, batches: list["EntryBatch"], nsweeps: int) -> "EntryBatch":
        """Entries of several batches, in order (an empty list gives an empty batch of ``nsweeps``)."""
        if not batches:
            return empty_batch(nsweeps)
        return cls(**{f: np.concatenate([getattr(b, f) for b in batches], axis=0)
                      for f in cls.ENTRY_FIELDS + cls.POINT_FIELDS})


def empty_batch(nsweeps: int) -> EntryBatch:
    """An :class:`EntryBatch` with no entries and no points, for a build of ``nsweeps`` sweeps."""
    k = nsweeps
    s = np.zeros(0, dtype="<U1")
    return EntryBatch(
        sample_token=s, scene=s, instance_token=s, class_name=s, category=s, attribute=s,
        instance_index=np.zeros(0, np.int32), num_lidar_pts=np.zeros(0, np.int32),
        dynamic=np.zeros(0, bool), displacement=np.zeros(0, np.float32),
        box=np.zeros((0, 7)), box_rel=np.zeros((0, k, 4)), box_source=np.zeros((0, k), np.uint8),
        motion=np.zeros((0, k, 4, 4), np.float32), motion_valid=np.zeros((0, k), bool),
        velocity=np.zeros((0, 3), np.float32), num_points_sweep=np.zeros((0, k), np.int32),
        xyz=np.zeros((0, 3), np.float32), intensity=np.zeros(0, np.float32),
        time_lag=np.zeros(0, np.float32), sweep_index=np.zeros(0, np.uint8),
        flow=np.zeros((0, 3), np.float32), flow_valid=np.zeros(0, bool))


def extract_entries(sample: Sample, min_points: int = 5) -> EntryBatch:
    """The GT-database entries of one sample.

    One entry per instance that is annotated at the keyframe, has a detection class (class ``ignore``
    objects are never pasted: they are no detection target), a finite
    keyframe box, was not itself pasted, and has at least ``min_points`` points over all sweeps.
    Entries keep the sample's instance order; points keep the sample's order inside each sweep.

    Args:
        sample: a sample from :meth:`nusc_flowgt.io.BuildReader.read` (geometry in its W).
        min_points: minimum points of the instance over the whole window.

    Returns:
        An :class:`EntryBatch` (see there for the frames).
    """
    k = sample.nsweeps
    chosen = _select_entries(sample, min_points)
    if chosen is None:
        return empty_batch(k)
    ids, counts, order, bounds = chosen
    boxes = np.asarray(sample.boxes, dtype=np.float64)[ids]
    W_T_box = box_to_transform(boxes)                      # (E, 4, 4)
    box_T_W = inv_transform(W_T_box)
    rot_bw = box_T_W[:, :3, :3]                             # (E, 3, 3)
    pts = np.take(sample.points, order, axis=0)                 # (n, 5)
    xyz, flow = _to_box_frames(pts[:, :3].astype(np.float64),
                               np.take(sample.flow, order, axis=0).astype(np.float64), bounds, box_T_W)
    motion_w = np.asarray(sample.motions, dtype=np.float64)[ids]          # (E, K, 4, 4)
    motion = matmul(matmul(box_T_W[:, None], motion_w), W_T_box[:, None])
    bs = np.asarray(sample.boxes_sweep, dtype=np.float64)[ids]           # (E, K, 7)
    vel = matmul(rot_bw, np.asarray(sample.velocity, np.float64)[ids, :, None])[..., 0]

    def strs(values: list[str]) -> NDArrayStr:
        return np.array([values[i] for i in ids], dtype=np.str_)

    return EntryBatch(
        sample_token=np.array([sample.token] * ids.size, dtype=np.str_),
        scene=np.array([sample.scene] * ids.size, dtype=np.str_),
        instance_token=strs(sample.instance_tokens), class_name=strs(sample.instance_class),
        category=strs(sample.instance_category), attribute=strs(sample.attribute),
        instance_index=ids.astype(np.int32),
        num_lidar_pts=np.asarray(sample.num_lidar_pts, dtype=np.int32)[ids],
        dynamic=np.asarray(sample.instance_dynamic, dtype=bool)[ids],
        displacement=center_displacement(bs[..., :3], np.isfinite(bs).all(axis=-1)).astype(np.float32),
        box=boxes, box_rel=_box_relative(bs, boxes, rot_bw),
        box_source=np.asarray(sample.box_source, dtype=np.uint8)[ids],
        motion=motion.astype(np.float32),
        motion_valid=np.asarray(sample.motion_valid, dtype=bool)[ids],
        velocity=vel.astype(np.float32),
        num_points_sweep=counts[ids].astype(np.int32),
        xyz=xyz.astype(np.float32),
        intensity=np.ascontiguousarray(pts[:, 3], dtype=np.float32),
        time_lag=np.ascontiguousarray(pts[:, 4], dtype=np.float32),
        sweep_index=np.asarray(sample.sweep_index)[order].astype(np.uint8),
        flow=flow.astype(np.float32),
        flow_valid=np.take(np.asarray(sample.flow_valid, dtype=bool), order),
    )


def _select_entries(sample: Sample, min_points: int) -> tuple[NDArrayI64, NDArrayI64, NDArrayI64, NDArrayI64] | None:
    """Which instances become entries, and their points in entry order.

    Returns:
        None without entries, else ``ids`` ``(E,)`` the instances kept (sample order), ``counts``
        ``(M, K)`` points per instance and sweep, ``order`` ``(n,)`` the sample's point indices by
        entry, then sweep (stable: each sweep keeps the sample's point order), and ``bounds``
        ``(E + 1,)`` where each entry's points start in ``order``.
    """
    m, k = len(sample.instance_tokens), sample.nsweeps
    if m == 0:
        return None
    # Work on the member points only (most points are background): index, instance, sweep of each.
    fg = np.flatnonzero(np.asarray(sample.instance) >= 0)
    inst = np.asarray(sample.instance)[fg].astype(np.int64)
    sweep = np.asarray(sample.sweep_index)[fg].astype(np.int64)
    member = sweep < k
    fg, inst, sweep = fg[member], inst[member], sweep[member]
    counts = np.bincount(inst * k + sweep, minlength=m * k).reshape(m, k)
    is_det = np.array([c in DETECTION_CLASSES for c in sample.instance_class], dtype=bool)
    keep = (np.asarray(sample.instance_annotated, bool) & is_det & ~np.asarray(sample.pasted, bool)
            & np.isfinite(sample.boxes).all(axis=1) & (counts.sum(axis=1) >= min_points))
    ids = np.flatnonzero(keep)
    if ids.size == 0:
        return None
    rank = np.full(m, -1, dtype=np.int64)
    rank[ids] = np.arange(ids.size)
    pt_rank = rank[inst]
    sel = pt_rank >= 0
    order = fg[sel][np.argsort(pt_rank[sel] * k + sweep[sel], kind="stable")]
    bounds = np.concatenate([[0], np.cumsum(counts[ids].sum(axis=1))])
    return ids, counts, order, bounds


def _to_box_frames(p_w: NDArrayF64, f_w: NDArrayF64, bounds: NDArrayI64,
                   box_T_W: NDArrayF64) -> tuple[NDArrayF64, NDArrayF64]:
    """Points ``(n, 3)`` and flows ``(n, 3)`` in W -> each entry's keyframe box frame (entry ``e`` owns
    rows ``bounds[e]:bounds[e + 1]``; ``box_T_W`` ``(E, 4, 4)``); flows rotate only."""
    xyz = np.empty_like(p_w)
    flow = np.empty_like(f_w)
    rot_bw = box_T_W[:, :3, :3]
    for e in range(len(box_T_W)):  # one block of contiguous points per entry
        a, b = bounds[e], bounds[e + 1]
        xyz[a:b] = matmul(p_w[a:b], rot_bw[e].T) + box_T_W[e, :3, 3]
        flow[a:b] = matmul(f_w[a:b], rot_bw[e].T)
    return xyz, flow


def _box_relative(bs: NDArrayF64, boxes: NDArrayF64, rot_bw: NDArrayF64) -> NDArrayF64:
    """``(E, K, 4)`` each sweep's box ``bs`` ``(E, K, 7)`` relative to the keyframe box ``boxes`` ``(E, 7)``:
    centre offset in the keyframe box frame (``rot_bw`` ``(E, 3, 3)``: W -> box) and wrapped yaw change;
    NaN where the sweep has no box."""
    d = bs[..., :3] - boxes[:, None, :3]
    rel_xyz = matmul(d, np.swapaxes(rot_bw, 1, 2))
    rel_yaw = wrap_angle(bs[..., 6] - boxes[:, None, 6])
    box_rel = np.concatenate([rel_xyz, rel_yaw[..., None]], axis=-1)
    box_rel[~np.isfinite(box_rel).all(axis=-1)] = np.nan
    return box_rel

