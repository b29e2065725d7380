"""Sequence GT sampling: paste whole object trajectories from the GT database into a sample.

Placement: an entry is pasted at its source keyframe pose, read as coordinates of the target
sample's W (the usual GT-sampling convention), optionally rotated about W's z axis (through the
sensor, so its range and the sensor's view of it are kept) by an angle drawn uniformly from
``[-yaw_range, yaw_range]``. With ``A`` that rotation and ``B0`` the entry's keyframe box frame
(:mod:`nusc_flowgt.gtdb.entries`), the new keyframe box pose is ``B = A @ B0`` and

* its box at sweep ``k``: ``B @ (inv(B0) @ B_k)``; its points: ``B @ p_box``;
* its rectification in W: ``R_new = B @ R_box @ inv(B)``; its flows ``R_new @ p - p``
  (:func:`nusc_flowgt.gt.point_flows`), so the GT flow still moves every pasted point onto the
  pasted keyframe box;
* its velocity ``rot(B) @ v_box`` (rotated, never translated).

Consistency rules (docs/design.md section 7):

* collisions are tested on rotated footprints, each enlarged by the build's ``box_margin`` (horizontal),
  between boxes of the same sweep, at every sweep ``k < K_eff`` of the trajectory, against every
  box of the sample (annotated or not) and every object pasted before; a candidate touching any of
  them at any sweep is dropped (the next candidate is tried; fewer objects than asked may be pasted);
* scene points of sweep ``k`` inside a pasted object's box at sweep ``k`` (enlarged as the build's
  membership rule :func:`nusc_flowgt.gt.assign_points_to_boxes` enlarges it: the margin on the sides
  and the top, the build's ``box_margin_below`` under the bottom, so the ground under the object stays)
  are removed;
* only sweeps ``k < K_eff = min(nsweeps, sample.num_sweeps, K of the database, K of the sample)``
  are pasted; the sample's own points are not filtered by sweep;
* pasted points take the target sample's time lag of their sweep (so time_lag stays a function of
  the sweep inside a sample, as in a build), or their own where the sample has no point in that sweep;
* pasted instances are appended after the sample's instances (``pasted`` True, ``instance_annotated``
  True); segment 2 for dynamic entries else 1; flow validity is the stored validity and the motion's.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF64, NDArrayInt
from nusc_flowgt.constants import DETECTION_CLASSES, BoxSource, Segment
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.geometry import inv_transform, make_transform
from nusc_flowgt.gt import assign_points_to_boxes, point_flows
from nusc_flowgt.gtdb.boxes import bev_overlap, box_to_transform, rotz, transform_to_box
from nusc_flowgt.gtdb.reader import GTDatabase
from nusc_flowgt.sample import Sample


def rel_to_transform(box_rel: NDArrayF64) -> NDArrayF64:
    """``(..., 4, 4)`` ``B0_T_Bk`` from ``(..., 4)`` ``dx, dy, dz, dyaw`` (NaN stays NaN)."""
    r = np.asarray(box_rel, dtype=np.float64)
    return make_transform(rotz(r[..., 3]), r[..., :3])


def first_collisions(cand: NDArrayF64, existing: NDArrayF64, margin: float) -> NDArrayInt:
    """Greedy collision filter over whole trajectories.

    Args:
        cand: ``(C, K, 7)`` candidate boxes at each sweep, in W (NaN where none), in priority order.
        existing: ``(M, K, 7)`` boxes already in the scene at the same sweeps (NaN where none).
        margin: m added to every side of every footprint.

    Returns:
        ``(A,)`` indices of the accepted candidates, ascending: a candidate is accepted when its
        footprint at no sweep ``k`` overlaps an existing box at ``k`` or an accepted candidate at ``k``.
    """
    c = cand.shape[0]
    if c == 0:
        return np.zeros(0, dtype=np.int64)
    hit = bev_overlap(cand[:, None], existing[None], margin).any(axis=(1, 2)) if existing.shape[0] else \
        np.zeros(c, dtype=bool)
    pair = bev_overlap(cand[:, None], cand[None], margin).any(axis=2)   # (C, C)
    accepted: list[int] = []
    for i in range(c):
        if not hit[i] and not pair[i, accepted].any():
            accepted.append(i)
    return np.asarray(accepted, dtype=np.int64)


class SequenceGTSampler:
    """Pastes database trajectories into samples, keeping every GT field consistent (module docstring).

    Example::

        db = GTDatabase(OUT)
        sampler = SequenceGTSampler(db, class_counts={"bus": 4, "bicycle": 6}, min_points=5, nsweeps=10)
        augmented = sampler(sample, np.random.default_rng(0))

    Args:
        db: the database (usually of the train split of the same build).
        class_counts: objects to paste per sample for each detection class (candidates drawn;
            collisions may leave fewer). With ``fill`` True, a target count per class including the
            sample's annotated objects of that class (mmdetection3d's ``sample_groups``).
        min_points: an entry is a candidate when it has at least this many points in sweeps ``< K_eff``.
        nsweeps: the training window; ``None`` = the database's ``K``.
        fill: see ``class_counts``.
        yaw_range: radians; each pasted entry is rotated about W's z axis by U(-yaw_range, yaw_range).
            0 (default) keeps the source pose and draws nothing for it.
        margin: footprint margin and removal margin of the sides and top, m; ``None`` = the build's
            ``box_margin``.
        margin_below: removal margin under the bottom face, m; ``None`` = the build's ``box_margin_below``.
    """

    def __init__(self, db: GTDatabase, class_counts: Mapping[str, int], min_points: int = 5,
                 nsweeps: int | None = None, fill: bool = False, yaw_range: float = 0.0,
                 margin: float | None = None, margin_below: float | None = None) -> None:
        bad = [c for c in class_counts if c not in DETECTION_CLASSES]
        if bad:
            raise FlowGTError(f"class_counts has unknown classes {bad}; use detection classes "
                              f"{list(DETECTION_CLASSES)}")
        if any(int(n) < 0 for n in class_counts.values()):
            raise FlowGTError(f"class_counts must be >= 0, got {dict(class_counts)}")
        if nsweeps is not None and nsweeps < 1:
            raise FlowGTError(f"nsweeps must be >= 1, got {nsweeps}")
        self.db = db
        self.class_counts = {c: int(n) for c, n in class_counts.items()}
        self.min_points = int(min_points)
        self.nsweeps = int(db.nsweeps if nsweeps is None else nsweeps)
        self.fill = bool(fill)
        self.yaw_range = float(yaw_range)
        self.margin = float(db.box_margin if margin is None else margin)
        self.margin_below = float(db.box_margin_below if margin_below is None else margin_below)
        self._pools: dict[tuple[str, int], NDArrayInt] = {}

    def pool(self, class_name: str, k_eff: int) -> NDArrayInt:
        """Entry ids of a class with at least ``min_points`` points in sweeps ``< k_eff`` (cached)."""
        key = (class_name, k_eff)
        if key not in self._pools:
            ok = (self.db.class_names == class_name) & (self.db.counts_cum[:, k_eff - 1] >= self.min_points)
            self._pools[key] = np.flatnonzero(ok)
        return self._pools[key]

    def draw(self, sample: Sample, rng: np.random.Generator, k_eff: int) -> NDArrayInt:
        """Candidate entry ids in priority order (class by class in ``class_counts`` order).

        Entries of instances already in the sample, or drawn before, are skipped.
        """
        taken = set(sample.instance_tokens)
        annotated = np.asarray(sample.instance_annotated, bool)
        classes = np.asarray(sample.instance_class, dtype=object)
        out: list[int] = []
        for cls, n in self.class_counts.items():
            if self.fill:
                n = max(0, n - int(np.sum(annotated & (classes == cls))))
            pool = self.pool(cls, k_eff)
            if n == 0 or pool.size == 0:
                continue
            picks = pool[rng.choice(pool.size, size=min(pool.size, n + len(taken)), replace=False)]
            got = 0
            for e in picks:
                tok = str(self.db.instance_tokens[e])
                if tok in taken:
                    continue
                taken.add(tok)
                out.append(int(e))
                got += 1
                if got == n:
                    break
        return np.asarray(out, dtype=np.int64)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        """A copy of ``sample`` with pasted objects (every field of a Sample, ``pasted`` per instance)."""
        m, k_s = len(sample.instance_tokens), sample.nsweeps
        k_eff = min(self.nsweeps, int(sample.num_sweeps), self.db.nsweeps, k_s)
        pasted_flag = np.zeros(m, bool) if sample.pasted.shape != (m,) else np.asarray(sample.pasted, bool)
        if k_eff < 1 or not self.class_counts:
            return sample.replace(pasted=pasted_flag.copy())
        ids = self.draw(sample, rng, k_eff)
        meta = self.db.batch(ids, max_sweeps=0)
        c = len(ids)
        angles = rng.uniform(-self.yaw_range, self.yaw_range, size=c) if self.yaw_range > 0 else np.zeros(c)
        W_T_B = make_transform(rotz(angles), np.zeros((c, 3))) @ box_to_transform(meta.box)   # (C, 4, 4)
        has = np.isfinite(meta.box_rel[:, :k_eff]).all(axis=-1)                              # (C, k)
        traj_T = W_T_B[:, None] @ rel_to_transform(meta.box_rel[:, :k_eff])
        traj = transform_to_box(traj_T, meta.box[:, None, 3:6])                               # (C, k, 7)
        traj[~has] = np.nan
        existing = np.array(sample.boxes_sweep[:, :k_eff], dtype=np.float64)
        if m:
            no_kf = ~np.isfinite(existing[:, 0]).all(axis=1)
            existing[no_kf, 0] = sample.boxes[no_kf]
        acc = first_collisions(traj, existing, self.margin)
        if acc.size == 0:
            return sample.replace(pasted=pasted_flag.copy())
        return self._paste(sample, ids[acc], W_T_B[acc], traj[acc], has[acc], k_eff, pasted_flag)

    def _paste(self, sample: Sample, ids: NDArrayInt, W_T_B: NDArrayF64, traj: NDArrayF64, has: NDArrayBool,
               k_eff: int, pasted_flag: NDArrayBool) -> Sample:
        m, k_s = len(sample.instance_tokens), sample.nsweeps
        e = self.db.batch(ids, max_sweeps=0)                 # per-entry fields only
        views = [self.db.points(int(i), max_sweeps=k_eff) for i in ids]   # points: views, no copy
        j = len(ids)
        # Scene points inside a pasted box at their own sweep go (the build's membership rule).
        rot = traj_rotations(traj)
        half = np.nan_to_num(traj[..., [4, 3, 5]] / 2)
        inside = assign_points_to_boxes(sample.points[:, :3], sample.sweep_index, np.nan_to_num(traj[..., :3]),
                                        rot, half, has, self.margin, self.margin_below) >= 0
        keep = np.flatnonzero(~inside) if inside.any() else slice(None)
        # Pasted points in W.
        counts = np.array([v.xyz.shape[0] for v in views], dtype=np.int64)
        owner = np.repeat(np.arange(j), counts)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        xyz = np.empty((int(bounds[-1]), 3))
        for i, v in enumerate(views):  # B @ p_box, one block of contiguous points per pasted object
            xyz[bounds[i]:bounds[i + 1]] = v.xyz.astype(np.float64) @ W_T_B[i, :3, :3].T + W_T_B[i, :3, 3]
        sweep = np.concatenate([v.sweep_index for v in views])
        R_new = W_T_B[:, None] @ e.motion[:, :k_eff].astype(np.float64) @ inv_transform(W_T_B)[:, None]
        mv = e.motion_valid[:, :k_eff]
        R_new[~mv] = np.eye(4)
        flow, fvalid = point_flows(xyz, sweep, owner, R_new, mv)
        fvalid &= np.concatenate([v.flow_valid for v in views])
        flow[~fvalid] = 0.0
        lag = sweep_time_lags(sample, k_eff)
        p_lag = lag[sweep.astype(np.int64)]
        if not np.isfinite(p_lag).all():
            p_lag = np.where(np.isfinite(p_lag), p_lag, np.concatenate([v.time_lag for v in views]))
        pts = np.empty((xyz.shape[0], 5), np.float32)
        pts[:, :3] = xyz
        pts[:, 3] = np.concatenate([v.intensity for v in views])
        pts[:, 4] = p_lag
        seg = np.where(e.dynamic, Segment.DYNAMIC_FG, Segment.STATIC_FG).astype(np.uint8)[owner]
        # Per-instance rows, K_s columns (only k < k_eff filled).
        motions = np.broadcast_to(np.eye(4, dtype=np.float32), (j, k_s, 4, 4)).copy()
        motions[:, :k_eff] = R_new.astype(np.float32)
        motion_valid = np.zeros((j, k_s), bool)
        motion_valid[:, :k_eff] = mv
        boxes_sweep = np.full((j, k_s, 7), np.nan)
        boxes_sweep[:, :k_eff] = traj
        box_source = np.full((j, k_s), BoxSource.NONE, np.uint8)
        box_source[:, :k_eff] = e.box_source[:, :k_eff]
        boxes = transform_to_box(W_T_B, e.box[:, 3:6])
        velocity = np.einsum("jab,jb->ja", W_T_B[:, :3, :3], e.velocity.astype(np.float64)).astype(np.float32)
        return sample.replace(
            points=np.concatenate([sample.points[keep], pts]).astype(np.float32, copy=False),
            sweep_index=np.concatenate([sample.sweep_index[keep], sweep]).astype(np.uint8, copy=False),
            instance=np.concatenate([sample.instance[keep], m + owner]).astype(np.int32, copy=False),
            segment=np.concatenate([sample.segment[keep], seg]).astype(np.uint8, copy=False),
            flow=np.concatenate([sample.flow[keep], flow]).astype(np.float32, copy=False),
            flow_valid=np.concatenate([sample.flow_valid[keep], fvalid]),
            instance_tokens=list(sample.instance_tokens) + [str(x) for x in e.instance_token],
            instance_class=list(sample.instance_class) + [str(x) for x in e.class_name],
            instance_dynamic=np.concatenate([sample.instance_dynamic, e.dynamic]).astype(bool, copy=False),
            instance_annotated=np.concatenate([sample.instance_annotated, np.ones(j, bool)]),
            motions=np.concatenate([sample.motions, motions]).astype(np.float32, copy=False),
            motion_valid=np.concatenate([sample.motion_valid, motion_valid]),
            boxes=np.concatenate([sample.boxes, boxes]),
            boxes_sweep=np.concatenate([sample.boxes_sweep, boxes_sweep]),
            box_source=np.concatenate([sample.box_source, box_source]).astype(np.uint8, copy=False),
            velocity=np.concatenate([sample.velocity, velocity]).astype(np.float32, copy=False),
            num_lidar_pts=np.concatenate([sample.num_lidar_pts, e.num_lidar_pts]).astype(np.int32, copy=False),
            attribute=list(sample.attribute) + [str(x) for x in e.attribute],
            instance_category=list(sample.instance_category) + [str(x) for x in e.category],
            pasted=np.concatenate([pasted_flag, np.ones(j, bool)]),
        )


def traj_rotations(boxes: NDArrayF64) -> NDArrayF64:
    """``(..., 3, 3)`` rotations of ``(..., 7)`` yaw boxes (identity where NaN)."""
    return rotz(np.nan_to_num(np.asarray(boxes)[..., 6]))


def sweep_time_lags(sample: Sample, k: int) -> NDArrayF64:
    """``(k,)`` time lag of each sweep ``< k`` of a sample, from its points (NaN for a sweep without points).

    All points of a sweep share its time lag in a build; the mean over the sweep's points is returned.
    """
    sw = np.asarray(sample.sweep_index)
    cnt = np.bincount(sw, minlength=k)[:k]
    total = np.bincount(sw, weights=sample.points[:, 4], minlength=k)[:k]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, total / np.maximum(cnt, 1), np.nan)


__all__ = ["SequenceGTSampler", "first_collisions", "rel_to_transform", "sweep_time_lags"]
