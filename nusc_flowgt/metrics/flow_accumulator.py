"""Pooling the scene-flow metrics of :mod:`nusc_flowgt.metrics.flow` over batches of points.

:class:`FlowAccumulator` keeps sums and counts only (per segment, per av2 class, per class group and
speed bucket), so adding a split batch by batch gives the mean over its points, never a mean of
per-sample means, and two accumulators merge exactly (DataLoader workers, ranks).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Final

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF64, NDArrayFloat, NDArrayInt
from nusc_flowgt.constants import Segment
from nusc_flowgt.metrics.flow import (ACC_RELAX_THRESHOLD, ACC_STRICT_THRESHOLD, AV2_BOX_HALF_SIZE, AV2_DYNAMIC_SPEED,
                                      BUCKET_REFERENCE_LAG, MEAN_GROUPS, MIN_SPEED_TIME_LAG, OUTLIER_EPE, OUTLIER_REL,
                                      REL_EPS, REPORTED_GROUPS, ROUTLIER_EPE, ROUTLIER_REL, SPEED_BUCKET_EDGES,
                                      Av2ThreeWayEPE, BucketedEPE, ClassGroup, FlowMetrics, PointSetMetrics,
                                      point_errors, point_speed)


def _check_inputs(flow_pred: NDArrayFloat, flow_gt: NDArrayFloat, valid: NDArrayBool,
                  segment: NDArrayInt) -> int:
    """Check the shapes at the boundary; return ``N``."""
    fp, fg = np.shape(flow_pred), np.shape(flow_gt)
    if len(fg) != 2 or fg[1] != 3:
        raise ValueError(f"flow_gt must be (N, 3), got {fg}")
    n = fg[0]
    if fp != fg:
        raise ValueError(f"flow_pred must be ({n}, 3) like flow_gt, got {fp}")
    for name, arr in (("valid", valid), ("segment", segment)):
        if np.shape(arr) != (n,):
            raise ValueError(f"{name} must be ({n},), got {np.shape(arr)}")
    return n


_N_SEG: Final[int] = len(Segment)
# Columns of the per-segment sums: count, sum epe, n AccS, n AccR, n Outliers, n ROutliers.
_N_STATS: Final[int] = 6
# ClassGroup code + 1 -> row in the bucket tables (-1: not reported).
_GROUP_ROW: Final[NDArrayInt] = np.full(max(int(g) for g in ClassGroup) + 2, -1, dtype=np.int64)
for _row, _g in enumerate(REPORTED_GROUPS):
    _GROUP_ROW[int(_g) + 1] = _row


# av2 three-way classes (rows of the av2 sums): background, foreground static, foreground dynamic.
_AV2_BS, _AV2_FS, _AV2_FD = 0, 1, 2
# Columns of the bucket sums: count, sum epe, sum ||o_gt||, sum speed.
_N_BUCKET_STATS: Final[int] = 4


@dataclass(eq=False)
class FlowAccumulator:
    """Pools scene-flow statistics over batches; :meth:`result` gives the metrics over all points.

    Example::

        acc = FlowAccumulator()
        for s, pred in zip(samples, predictions):
            acc.add(pred, s.flow, s.flow_valid, s.segment,
                    speed=point_speed(s.flow, s.points[:, 4]),
                    class_group=point_class_group(s.instance, s.instance_class),
                    time_lag=s.points[:, 4], position=s.points[:, :2])
        print(acc.result().to_markdown())

    Attributes:
        eps: relative-error ``eps``, metres (:data:`REL_EPS`; av2 uses :data:`AV2_REL_EPS`).
        speed_bucket_edges: speed buckets of the bucketed metric, m/s.
        av2_dynamic_speed: GT point speed (m/s) from which the av2 three-way calls a foreground point dynamic.
        av2_box_half_size: half size (m) of the ``|x|, |y|`` box of the av2 three-way in the box.
        reference_lag: the lag (s) that the bucketed metric's second variant scales every flow to.
    """

    eps: float = REL_EPS
    speed_bucket_edges: tuple[float, ...] = SPEED_BUCKET_EDGES
    av2_dynamic_speed: float = AV2_DYNAMIC_SPEED
    av2_box_half_size: float = AV2_BOX_HALF_SIZE
    reference_lag: float = BUCKET_REFERENCE_LAG
    _seg: NDArrayF64 = field(init=False, repr=False)
    _past: NDArrayF64 = field(init=False, repr=False)
    _av2: NDArrayF64 = field(init=False, repr=False)
    _buckets: NDArrayF64 = field(init=False, repr=False)
    _has_buckets: bool = field(init=False, repr=False, default=False)
    _has_ref_buckets: bool = field(init=False, repr=False, default=False)
    _has_lag: bool = field(init=False, repr=False, default=False)
    _has_box: bool = field(init=False, repr=False, default=False)

    def __post_init__(self) -> None:
        edges = np.asarray(self.speed_bucket_edges, dtype=np.float64)
        if edges.ndim != 1 or edges.size < 2 or edges[0] != 0.0 or np.any(np.diff(edges) <= 0):
            raise ValueError(f"speed_bucket_edges must increase from 0 with >= 2 entries, got {edges}")
        if not self.eps >= 0:
            raise ValueError(f"eps must be >= 0, got {self.eps}")
        for name in ("av2_dynamic_speed", "av2_box_half_size", "reference_lag"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        self._seg = np.zeros((_N_SEG, _N_STATS), dtype=np.float64)
        self._past = np.zeros(_N_STATS, dtype=np.float64)
        self._av2 = np.zeros((2, 3, 2), dtype=np.float64)   # (all points, in the box) x class x (count, sum epe)
        # (own lag, reference lag) x (count, epe, ||o_gt||, speed) x group x bucket
        self._buckets = np.zeros((2, _N_BUCKET_STATS, len(REPORTED_GROUPS), edges.size - 1), dtype=np.float64)

    def add(self, flow_pred: NDArrayFloat, flow_gt: NDArrayFloat, valid: NDArrayBool,
            segment: NDArrayInt, speed: NDArrayFloat | None = None,
            class_group: NDArrayInt | None = None, time_lag: NDArrayFloat | None = None,
            position: NDArrayFloat | None = None) -> None:
        """Add a batch of points (any number of samples concatenated).

        Args:
            flow_pred: ``(N, 3)`` predicted offsets in W, metres.
            flow_gt: ``(N, 3)`` GT offsets in W, metres.
            valid: ``(N,)`` bool, GT known (``Sample.flow_valid``); other points are ignored.
            segment: ``(N,)`` :class:`Segment` codes.
            speed: ``(N,)`` GT speed, m/s (:func:`point_speed`); NaN points are left out of the
                bucketed metric. Give it together with ``class_group`` or not at all.
            class_group: ``(N,)`` :class:`ClassGroup` codes (:func:`point_class_group`).
            time_lag: ``(N,)`` seconds, ``t_keyframe - t_sweep`` (``Sample.points[:, 4]``): adds the
                dynamic metrics without the keyframe sweep, the av2 three-way EPE and (with ``speed``)
                the bucketed metric at :attr:`reference_lag`.
            position: ``(N, >=2)`` point coordinates in W, metres (x, y first; ``Sample.points``):
                adds the av2 three-way EPE in the box. Needs ``time_lag``.
        """
        n = _check_inputs(flow_pred, flow_gt, valid, segment)
        if (speed is None) != (class_group is None):
            raise ValueError("give speed and class_group together (or neither)")
        if position is not None and time_lag is None:
            raise ValueError("position needs time_lag")
        v = np.asarray(valid, dtype=bool)
        seg = np.asarray(segment, dtype=np.int64)[v]
        if seg.size and (seg.min() < 0 or seg.max() >= _N_SEG):
            raise ValueError(f"segment codes must be 0, 1 or 2, got [{seg.min()}, {seg.max()}]")
        gt = np.asarray(flow_gt, dtype=np.float64)[v]
        epe, rel = point_errors(np.asarray(flow_pred, dtype=np.float64)[v], gt, self.eps)
        stats = np.stack([
            np.ones_like(epe), epe,
            (epe < ACC_STRICT_THRESHOLD) | (rel < ACC_STRICT_THRESHOLD),
            (epe < ACC_RELAX_THRESHOLD) | (rel < ACC_RELAX_THRESHOLD),
            (epe > OUTLIER_EPE) | (rel > OUTLIER_REL),
            (epe > ROUTLIER_EPE) & (rel > ROUTLIER_REL),
        ], axis=1).astype(np.float64)
        for j in range(_N_STATS):  # 6 bincounts, each vectorised over points
            self._seg[:, j] += np.bincount(seg, weights=stats[:, j], minlength=_N_SEG)

        lag: NDArrayF64 | None = None
        if time_lag is not None:
            lag = np.asarray(time_lag, dtype=np.float64)
            if lag.shape != (n,):
                raise ValueError(f"time_lag must be ({n},), got {lag.shape}")
            lag = lag[v]
            if np.any(~(lag >= 0)):
                raise ValueError("time_lag must be finite and >= 0")
            pos = None
            if position is not None:
                pos = np.asarray(position, dtype=np.float64)
                if pos.ndim != 2 or pos.shape[0] != n or pos.shape[1] < 2:
                    raise ValueError(f"position must be ({n}, >=2), got {pos.shape}")
                pos = pos[v]
            self._add_with_lag(seg, gt, epe, stats, lag, pos)

        if speed is not None and class_group is not None:
            self._add_bucketed(n, v, speed, class_group, gt, epe, lag)

    def _add_bucketed(self, n: int, v: NDArrayBool, speed: NDArrayFloat, class_group: NDArrayInt, gt: NDArrayF64,
                      epe: NDArrayF64, lag: NDArrayF64 | None) -> None:
        """The bucketed metric's sums: the valid points (``v`` ``(N,)``; ``gt``, ``epe``, ``lag`` are
        theirs, ``(M, 3)`` / ``(M,)``) by class group and GT speed bucket, at their own lag and (with
        ``lag``) scaled to :attr:`reference_lag`."""
        sp = np.asarray(speed, dtype=np.float64)
        grp = np.asarray(class_group, dtype=np.int64)
        if sp.shape != (n,) or grp.shape != (n,):
            raise ValueError(f"speed and class_group must be ({n},), got {sp.shape} and {grp.shape}")
        sp, grp = sp[v], grp[v]
        if np.any(sp < 0):
            raise ValueError("speed must be >= 0 (or NaN to skip a point)")
        if grp.size and (grp.min() < -1 or grp.max() >= _GROUP_ROW.size - 1):
            raise ValueError(f"class_group codes must be ClassGroup values, got [{grp.min()}, {grp.max()}]")
        row = _GROUP_ROW[grp + 1]
        keep = (row >= 0) & np.isfinite(sp)
        edges = np.asarray(self.speed_bucket_edges, dtype=np.float64)
        nb = edges.size - 1
        bucket = np.clip(np.searchsorted(edges, sp, side="right") - 1, 0, nb - 1)
        disp = np.linalg.norm(gt, axis=1)
        self._add_buckets(0, (row * nb + bucket)[keep], epe[keep], disp[keep], sp[keep])
        self._has_buckets = True
        if lag is not None:
            # every flow scaled to the reference lag: epe and ||o_gt|| times reference_lag / lag
            keep_ref = keep & (lag >= MIN_SPEED_TIME_LAG)
            scale = self.reference_lag / lag[keep_ref]
            self._add_buckets(1, (row * nb + bucket)[keep_ref], epe[keep_ref] * scale, disp[keep_ref] * scale,
                              sp[keep_ref])
            self._has_ref_buckets = True

    def _add_with_lag(self, seg: NDArrayInt, gt: NDArrayF64, epe: NDArrayF64, stats: NDArrayF64,
                      lag: NDArrayF64, pos: NDArrayF64 | None) -> None:
        """The sums that need each valid point's time lag ``(M,)`` s (and its position ``(M, >=2)`` in W)."""
        past = lag >= MIN_SPEED_TIME_LAG
        self._past += stats[past & (seg == Segment.DYNAMIC_FG)].sum(axis=0)
        speed = point_speed(gt, lag)
        cls = np.where(seg == Segment.BACKGROUND, _AV2_BS,
                       np.where(speed >= self.av2_dynamic_speed, _AV2_FD, _AV2_FS))
        self._av2[0, :, 0] += np.bincount(cls[past], minlength=3)
        self._av2[0, :, 1] += np.bincount(cls[past], weights=epe[past], minlength=3)
        self._has_lag = True
        if pos is None:
            return
        h = self.av2_box_half_size
        box = past & (np.abs(pos[:, 0]) < h) & (np.abs(pos[:, 1]) < h)
        self._av2[1, :, 0] += np.bincount(cls[box], minlength=3)
        self._av2[1, :, 1] += np.bincount(cls[box], weights=epe[box], minlength=3)
        self._has_box = True

    def _add_buckets(self, variant: int, cell: NDArrayInt, epe: NDArrayF64, disp: NDArrayF64,
                     speed: NDArrayF64) -> None:
        """Add points ``(K,)`` to the bucket sums of ``variant`` (0 own lag, 1 reference lag)."""
        shape = self._buckets.shape[2:]
        size = shape[0] * shape[1]
        for j, w in enumerate((None, epe, disp, speed)):
            self._buckets[variant, j] += np.bincount(cell, weights=w, minlength=size).reshape(shape)

    def merge(self, other: "FlowAccumulator") -> None:
        """Add another accumulator's sums to this one (same eps, bucket edges, av2 and reference settings)."""
        settings = ("eps", "av2_dynamic_speed", "av2_box_half_size", "reference_lag")
        if (any(getattr(other, k) != getattr(self, k) for k in settings)
                or tuple(other.speed_bucket_edges) != tuple(self.speed_bucket_edges)):
            raise ValueError("can only merge accumulators with the same eps, speed_bucket_edges, "
                             "av2_dynamic_speed, av2_box_half_size and reference_lag")
        self._seg += other._seg
        self._past += other._past
        self._av2 += other._av2
        self._buckets += other._buckets
        self._has_buckets |= other._has_buckets
        self._has_ref_buckets |= other._has_ref_buckets
        self._has_lag |= other._has_lag
        self._has_box |= other._has_box

    def result(self) -> FlowMetrics:
        """The metrics over every point added so far."""
        by_seg = {seg: _point_set_metrics(self._seg[int(seg)]) for seg in Segment}
        overall = _point_set_metrics(self._seg.sum(axis=0))
        parts = [by_seg[Segment.BACKGROUND].epe, by_seg[Segment.STATIC_FG].epe, by_seg[Segment.DYNAMIC_FG].epe]
        return FlowMetrics(overall=overall, by_segment=MappingProxyType(by_seg), epe_bs=parts[0],
                           epe_fs=parts[1], epe_fd=parts[2], epe_threeway=_mean_of_finite(parts),
                           bucketed=self._bucketed(0, None) if self._has_buckets else None,
                           dynamic_past=_point_set_metrics(self._past) if self._has_lag else None,
                           av2=self._av2_result(0, None) if self._has_lag else None,
                           av2_box=self._av2_result(1, self.av2_box_half_size) if self._has_box else None,
                           bucketed_ref=self._bucketed(1, self.reference_lag) if self._has_ref_buckets else None,
                           eps=self.eps)

    def _av2_result(self, row: int, box: float | None) -> Av2ThreeWayEPE:
        cnt, tot = self._av2[row, :, 0], self._av2[row, :, 1]
        epe = [float(tot[c] / cnt[c]) if cnt[c] > 0 else math.nan for c in (_AV2_BS, _AV2_FS, _AV2_FD)]
        return Av2ThreeWayEPE(count_bs=int(cnt[_AV2_BS]), count_fs=int(cnt[_AV2_FS]), count_fd=int(cnt[_AV2_FD]),
                              epe_bs=epe[0], epe_fs=epe[1], epe_fd=epe[2], epe_threeway=_mean_of_finite(epe),
                              dynamic_speed=self.av2_dynamic_speed, box_half_size=box)

    def _bucketed(self, variant: int, reference_lag: float | None) -> BucketedEPE:
        cnt, sum_epe, sum_disp, sum_speed = self._buckets[variant]
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_epe = np.where(cnt > 0, sum_epe / cnt, np.nan)
            mean_speed = np.where(cnt > 0, sum_speed / cnt, np.nan)
            norm = np.where((cnt > 0) & (sum_disp > 0), sum_epe / sum_disp, np.nan)
        static = mean_epe[:, 0].copy()
        dyn = norm[:, 1:]
        has = np.isfinite(dyn)
        ndyn = has.sum(axis=1)
        dynamic = np.where(ndyn > 0, np.where(has, dyn, 0.0).sum(axis=1) / np.maximum(ndyn, 1), np.nan)
        in_mean = [REPORTED_GROUPS.index(g) for g in MEAN_GROUPS]
        return BucketedEPE(edges=np.asarray(self.speed_bucket_edges, dtype=np.float64),
                           groups=tuple(g.name for g in REPORTED_GROUPS), count=cnt.astype(np.int64),
                           mean_epe=mean_epe, mean_speed=mean_speed, normalized_epe=norm,
                           static_epe=static, dynamic_norm_epe=dynamic,
                           mean_static_epe=_mean_of_finite(list(static[in_mean])),
                           mean_dynamic_norm_epe=_mean_of_finite(list(dynamic[in_mean])),
                           reference_lag=reference_lag)


def _point_set_metrics(s: NDArrayF64) -> PointSetMetrics:
    """:class:`PointSetMetrics` from ``(6,)`` sums: count, sum epe, n AccS, n AccR, n Outliers, n ROutliers."""
    c = s[0]
    if c == 0:
        return PointSetMetrics(0, math.nan, math.nan, math.nan, math.nan, math.nan)
    return PointSetMetrics(int(c), float(s[1] / c), float(100 * s[2] / c), float(100 * s[3] / c),
                           float(100 * s[4] / c), float(100 * s[5] / c))


def _mean_of_finite(values: Sequence[float]) -> float:
    """Mean of the finite values (NaN if there is none)."""
    f = [float(x) for x in values if math.isfinite(float(x))]
    return float(np.mean(f)) if f else math.nan


def evaluate_flow(flow_pred: NDArrayFloat, flow_gt: NDArrayFloat, valid: NDArrayBool, segment: NDArrayInt,
                  speed: NDArrayFloat | None = None, class_group: NDArrayInt | None = None,
                  eps: float = REL_EPS, time_lag: NDArrayFloat | None = None,
                  position: NDArrayFloat | None = None) -> FlowMetrics:
    """One-shot :class:`FlowMetrics` of one batch of points (see :meth:`FlowAccumulator.add`)."""
    acc = FlowAccumulator(eps=eps)
    acc.add(flow_pred, flow_gt, valid, segment, speed=speed, class_group=class_group, time_lag=time_lag,
            position=position)
    return acc.result()
