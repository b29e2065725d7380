"""Detection AP by exact 3D IoU of yaw-rotated boxes (docs/design.md section 6), numpy only.

Boxes are ``(x, y, z, w, l, h, yaw)`` as in :mod:`nusc_flowgt.geometry`: center, width along the
box's y axis, length along its x axis, height along z, heading about +z; GT and predictions in the
same frame.

* **3D IoU**: the footprints' intersection is computed exactly by clipping one rotated rectangle
  with the other (Sutherland-Hodgman clipping of a convex polygon by the four half-planes of a
  counter-clockwise convex clip polygon, all pairs at once), its area by the shoelace formula,
  times the overlap of the two z intervals ``[z - h/2, z + h/2]``; IoU = intersection / union of
  the volumes. Boxes with zero volume have IoU 0 with everything.
* **Matching** (per class, per sample): predictions are taken by decreasing score (ties: input
  order); each is a true positive if the not yet matched GT box of its class in its sample with the
  highest IoU has ``IoU >= threshold`` (:data:`IOU_THRESHOLDS`), and that GT box is then matched;
  otherwise it is a false positive.
* **AP**: all predictions of a class over all samples ranked by score give precision and recall
  after each prediction; AP is the mean, over fixed recall points, of the interpolated precision
  ``max(precision[recall >= r])`` (0 where recall ``r`` is never reached). ``n_points=40``
  (default): KITTI's R40, ``r = 1/40, 2/40, ..., 1``; ``n_points=101``: COCO's ``r = 0, 0.01, ..., 1``.
  A class without GT boxes has AP NaN and is left out of the mAP; a class with GT but no
  predictions has AP 0. No range or point-count filter is applied here: give the boxes to evaluate.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from types import MappingProxyType
from typing import Any, Final

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF64, NDArrayFloat, NDArrayInt
from nusc_flowgt.geometry import box_corners_bev

#: IoU threshold per detection class for a true positive (docs/design.md section 6), in the order of
#: :data:`nusc_flowgt.constants.DETECTION_CLASSES`.
IOU_THRESHOLDS: Final[Mapping[str, float]] = MappingProxyType({
    "car": 0.7,
    "truck": 0.7,
    "construction_vehicle": 0.7,
    "bus": 0.7,
    "trailer": 0.7,
    "barrier": 0.5,
    "motorcycle": 0.5,
    "bicycle": 0.3,
    "pedestrian": 0.1,
    "traffic_cone": 0.5,
})

#: Recall-point schemes of :func:`interpolated_ap`.
AP_RECALL_POINTS: Final[tuple[int, ...]] = (40, 101)
DEFAULT_AP_POINTS: Final[int] = 40


class DetectionMetric(str, Enum):
    """Names of the IoU-AP metrics (keys of :meth:`IoUAPMetrics.to_dict`)."""

    AP = "AP"
    MAP = "mAP"
    NUM_GT = "num_gt"
    NUM_PRED = "num_pred"
    IOU_THRESHOLD = "iou_threshold"
    PRECISION = "precision"
    RECALL = "recall"
    SCORES = "scores"


def _check_boxes(name: str, boxes: NDArrayFloat) -> NDArrayF64:
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim == 1 and b.size == 0:
        b = b.reshape(0, 7)
    if b.ndim != 2 or b.shape[1] != 7:
        raise ValueError(f"{name} must be (M, 7) boxes (x, y, z, w, l, h, yaw), got {np.shape(boxes)}")
    return b


def polygon_area(vertices: NDArrayF64, count: NDArrayInt) -> NDArrayF64:
    """Signed shoelace area of padded polygons (positive for counter-clockwise).

    Args:
        vertices: ``(P, V, 2)`` vertices; only the first ``count[p]`` of row ``p`` are used.
        count: ``(P,)`` number of vertices per polygon (< 3 gives 0).

    Returns:
        ``(P,)`` float64 areas.
    """
    p, v = vertices.shape[:2]
    idx = np.arange(v)[None, :]
    valid = idx < count[:, None]
    nxt = np.where(idx + 1 < count[:, None], idx + 1, 0)
    q = vertices[np.arange(p)[:, None], nxt]
    cross = vertices[..., 0] * q[..., 1] - vertices[..., 1] * q[..., 0]
    result: NDArrayF64 = 0.5 * np.where(valid, cross, 0.0).sum(axis=1)
    return result


def clip_convex_polygons(subject: NDArrayF64, count: NDArrayInt,
                         clip: NDArrayF64) -> tuple[NDArrayF64, NDArrayInt]:
    """Intersect convex polygons pairwise by Sutherland-Hodgman clipping.

    Args:
        subject: ``(P, V, 2)`` padded convex polygons (vertices in cyclic order).
        count: ``(P,)`` vertices used per subject row.
        clip: ``(P, C, 2)`` convex clip polygons, counter-clockwise, all ``C`` vertices used.

    Returns:
        ``(P, V', 2)`` padded intersection polygons (same orientation as ``subject``) and
        ``(P,)`` their vertex counts (0 when empty).
    """
    poly = np.asarray(subject, dtype=np.float64)
    cnt = np.asarray(count, dtype=np.int64)
    p = poly.shape[0]
    rows = np.arange(p)[:, None]
    c = clip.shape[1]
    for e in range(c):
        a = clip[:, e][:, None, :]                 # (P,1,2)
        edge = clip[:, (e + 1) % c][:, None, :] - a
        v = poly.shape[1]
        idx = np.arange(v)[None, :]
        valid = idx < cnt[:, None]
        # Signed distance (times edge length) to the clip line; >= 0 is inside (left of a CCW edge).
        d = edge[..., 0] * (poly[..., 1] - a[..., 1]) - edge[..., 1] * (poly[..., 0] - a[..., 0])
        nxt = np.where(idx + 1 < cnt[:, None], idx + 1, 0)
        q = poly[rows, nxt]
        dq = d[rows, nxt]
        inside_p, inside_q = d >= 0, dq >= 0
        crosses = valid & (inside_p != inside_q)
        t = d / np.where(crosses, d - dq, 1.0)
        inter = poly + (q - poly) * t[..., None]
        # Per subject edge (P -> Q): the crossing point (if it crosses), then Q (if inside).
        cand = np.stack([inter, q], axis=2).reshape(p, 2 * v, 2)
        keep = np.stack([crosses, valid & inside_q], axis=2).reshape(p, 2 * v)
        order = np.argsort(~keep, axis=1, kind="stable")
        cnt = keep.sum(axis=1)
        width = max(int(cnt.max(initial=0)), 1)
        poly = cand[rows, order[:, :width]]
    return poly, cnt


def _pair_inter_area(a: NDArrayF64, b: NDArrayF64) -> NDArrayF64:
    """Footprint intersection areas of paired boxes ``a[i]``, ``b[i]`` (both ``(P, 7)``) -> ``(P,)``."""
    ca, cb = box_corners_bev(a), box_corners_bev(b)
    poly, cnt = clip_convex_polygons(ca, np.full(a.shape[0], 4), cb)
    area = np.abs(polygon_area(poly, cnt))
    cap = np.minimum(a[:, 3] * a[:, 4], b[:, 3] * b[:, 4])
    return np.clip(area, 0.0, cap)


def _pairwise(boxes_a: NDArrayFloat, boxes_b: NDArrayFloat, use_z: bool) -> NDArrayF64:
    a = _check_boxes("boxes_a", boxes_a)
    b = _check_boxes("boxes_b", boxes_b)
    na, nb = a.shape[0], b.shape[0]
    iou = np.zeros((na, nb), dtype=np.float64)
    if na == 0 or nb == 0:
        return iou
    # Only pairs whose circumscribed circles meet (and, in 3D, whose z ranges overlap) can intersect.
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    dist = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    cand = dist <= ra[:, None] + rb[None, :]
    if use_z:
        dz = (np.minimum(a[:, None, 2] + a[:, None, 5] / 2, b[None, :, 2] + b[None, :, 5] / 2)
              - np.maximum(a[:, None, 2] - a[:, None, 5] / 2, b[None, :, 2] - b[None, :, 5] / 2))
        cand &= dz > 0
    ia, ib = np.nonzero(cand)
    if ia.size == 0:
        return iou
    inter = _pair_inter_area(a[ia], b[ib])
    size_a, size_b = a[ia, 3] * a[ia, 4], b[ib, 3] * b[ib, 4]
    if use_z:
        inter = inter * dz[ia, ib]
        size_a, size_b = size_a * a[ia, 5], size_b * b[ib, 5]
    union = size_a + size_b - inter
    ok = (size_a > 0) & (size_b > 0) & (union > 0)
    iou[ia, ib] = np.where(ok, inter / np.where(ok, union, 1.0), 0.0)
    return iou


def box_iou_bev(boxes_a: NDArrayFloat, boxes_b: NDArrayFloat) -> NDArrayF64:
    """Exact bird's-eye-view IoU of rotated footprints, all pairs.

    Args:
        boxes_a: ``(A, 7)`` boxes ``(x, y, z, w, l, h, yaw)`` (z and h unused).
        boxes_b: ``(B, 7)`` boxes in the same frame.

    Returns:
        ``(A, B)`` float64 IoU in ``[0, 1]``.
    """
    return _pairwise(boxes_a, boxes_b, use_z=False)


def box_iou_3d(boxes_a: NDArrayFloat, boxes_b: NDArrayFloat) -> NDArrayF64:
    """Exact 3D IoU of yaw-rotated boxes, all pairs: footprint intersection times z overlap.

    Args:
        boxes_a: ``(A, 7)`` boxes ``(x, y, z, w, l, h, yaw)``, z the box center.
        boxes_b: ``(B, 7)`` boxes in the same frame.

    Returns:
        ``(A, B)`` float64 IoU in ``[0, 1]``.
    """
    return _pairwise(boxes_a, boxes_b, use_z=True)


def greedy_match(iou: NDArrayF64, scores: NDArrayFloat, threshold: float) -> tuple[NDArrayBool, NDArrayInt]:
    """Greedy score-ordered matching of predictions to GT boxes of one class in one sample.

    Args:
        iou: ``(P, G)`` IoU of each prediction with each GT box.
        scores: ``(P,)`` prediction scores.
        threshold: minimum IoU of a true positive.

    Returns:
        ``tp (P,)`` bool and ``gt_index (P,)`` int64 (the matched GT box, -1 for false positives),
        both in the input order of the predictions.
    """
    iou = np.asarray(iou, dtype=np.float64)
    p, g = iou.shape
    tp = np.zeros(p, dtype=bool)
    match = np.full(p, -1, dtype=np.int64)
    if p == 0 or g == 0:
        return tp, match
    free = np.ones(g, dtype=bool)
    for i in np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable"):  # one step per box
        cand = np.where(free, iou[i], -1.0)
        j = int(np.argmax(cand))
        if cand[j] >= threshold:
            tp[i], match[i], free[j] = True, j, False
    return tp, match


def interpolated_ap(precision: NDArrayFloat, recall: NDArrayFloat, n_points: int = DEFAULT_AP_POINTS) -> float:
    """AP as the mean interpolated precision at fixed recall points.

    Args:
        precision: ``(K,)`` precision after each ranked prediction.
        recall: ``(K,)`` recall after each ranked prediction (non-decreasing).
        n_points: 40 (``r = 1/40 .. 1``, KITTI R40) or 101 (``r = 0, 0.01, .., 1``, COCO).

    Returns:
        AP in ``[0, 1]`` (0 for ``K = 0``).
    """
    if n_points == 40:
        r = np.arange(1, 41) / 40
    elif n_points == 101:
        r = np.arange(101) / 100
    else:
        raise ValueError(f"n_points must be one of {AP_RECALL_POINTS}, got {n_points}")
    prec = np.asarray(precision, dtype=np.float64)
    rec = np.asarray(recall, dtype=np.float64)
    if prec.size == 0:
        return 0.0
    envelope = np.maximum.accumulate(prec[::-1])[::-1]   # max precision at this rank or later
    k = np.searchsorted(rec, r, side="left")             # first rank reaching recall r
    p = np.where(k < rec.size, envelope[np.minimum(k, rec.size - 1)], 0.0)
    return float(p.mean())


@dataclass(frozen=True, eq=False)
class ClassAP:
    """IoU-AP of one class, with its precision-recall curve.

    Attributes:
        name: detection class.
        iou_threshold: IoU of a true positive.
        ap: average precision in ``[0, 1]`` (NaN without GT boxes).
        num_gt, num_pred: GT boxes and predictions of the class over all samples.
        precision, recall: ``(K,)`` after each prediction ranked by decreasing score (``K = num_pred``).
        scores: ``(K,)`` the ranked scores (to pick an operating point).
    """

    name: str
    iou_threshold: float
    ap: float
    num_gt: int
    num_pred: int
    precision: NDArrayF64
    recall: NDArrayF64
    scores: NDArrayF64


@dataclass(frozen=True)
class IoUAPMetrics:
    """AP by 3D IoU per class and their mean (over classes with GT boxes)."""

    per_class: Mapping[str, ClassAP]
    mean_ap: float
    n_points: int

    def to_dict(self, curves: bool = True) -> dict[str, Any]:
        """JSON-ready dict (NaN -> None); ``curves`` adds the precision/recall/score arrays."""
        def f(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        classes: dict[str, Any] = {}
        for name, c in self.per_class.items():
            d: dict[str, Any] = {DetectionMetric.AP.value: f(c.ap), DetectionMetric.IOU_THRESHOLD.value: c.iou_threshold,
                                 DetectionMetric.NUM_GT.value: c.num_gt, DetectionMetric.NUM_PRED.value: c.num_pred}
            if curves:
                d[DetectionMetric.PRECISION.value] = c.precision.tolist()
                d[DetectionMetric.RECALL.value] = c.recall.tolist()
                d[DetectionMetric.SCORES.value] = c.scores.tolist()
            classes[name] = d
        return {DetectionMetric.MAP.value: f(self.mean_ap), "ap_recall_points": self.n_points, "classes": classes}

    def to_markdown(self, title: str | None = None) -> str:
        """Markdown table: class, IoU threshold, GT and prediction counts, AP (percent)."""
        out: list[str] = [f"### {title}", ""] if title else []
        out += [f"| class | IoU thr | GT | pred | AP@R{self.n_points} (%) |", "|---|---:|---:|---:|---:|"]
        for name, c in self.per_class.items():
            ap = "-" if not math.isfinite(c.ap) else f"{100 * c.ap:.2f}"
            out.append(f"| {name} | {c.iou_threshold:g} | {c.num_gt} | {c.num_pred} | {ap} |")
        m = "-" if not math.isfinite(self.mean_ap) else f"{100 * self.mean_ap:.2f}"
        out.append(f"| **mAP** | | | | **{m}** |")
        return "\n".join(out) + "\n"


def _class_array(name: str, i: int, classes: Sequence[str], n: int, known: Mapping[str, float]) -> NDArrayInt:
    """Class names of sample ``i`` -> ``(n,)`` indices into ``known`` (ValueError on unknown names)."""
    names = list(classes)
    if len(names) != n:
        raise ValueError(f"{name}[{i}] has {len(names)} entries for {n} boxes")
    order = {c: k for k, c in enumerate(known)}
    try:
        return np.array([order[c] for c in names], dtype=np.int64)
    except KeyError as err:
        raise ValueError(f"{name}[{i}]: unknown class {err.args[0]!r}; expected one of {tuple(known)}") from None


def evaluate_iou_ap(gt_boxes: Sequence[NDArrayFloat], gt_classes: Sequence[Sequence[str]],
                    pred_boxes: Sequence[NDArrayFloat], pred_classes: Sequence[Sequence[str]],
                    pred_scores: Sequence[NDArrayFloat], *,
                    thresholds: Mapping[str, float] = IOU_THRESHOLDS,
                    n_points: int = DEFAULT_AP_POINTS) -> IoUAPMetrics:
    """AP by 3D IoU per class over a list of samples (one entry per sample in every list).

    Args:
        gt_boxes: per sample ``(G_i, 7)`` GT boxes ``(x, y, z, w, l, h, yaw)``.
        gt_classes: per sample ``G_i`` class names.
        pred_boxes: per sample ``(P_i, 7)`` predicted boxes, same frame as the GT of that sample.
        pred_classes: per sample ``P_i`` class names.
        pred_scores: per sample ``(P_i,)`` scores.
        thresholds: IoU threshold per class; its keys are the classes evaluated (in that order)
            and every class name in the inputs must be one of them.
        n_points: recall points of the AP (40 or 101, see :func:`interpolated_ap`).

    Returns:
        :class:`IoUAPMetrics`.
    """
    if n_points not in AP_RECALL_POINTS:
        raise ValueError(f"n_points must be one of {AP_RECALL_POINTS}, got {n_points}")
    ns = len(gt_boxes)
    if not (len(gt_classes) == len(pred_boxes) == len(pred_classes) == len(pred_scores) == ns):
        raise ValueError("gt_boxes, gt_classes, pred_boxes, pred_classes and pred_scores need one entry per sample")
    names = list(thresholds)
    nc = len(names)
    num_gt = np.zeros(nc, dtype=np.int64)
    tps: list[list[NDArrayBool]] = [[] for _ in range(nc)]
    scs: list[list[NDArrayF64]] = [[] for _ in range(nc)]
    for i in range(ns):
        g = _check_boxes(f"gt_boxes[{i}]", gt_boxes[i])
        p = _check_boxes(f"pred_boxes[{i}]", pred_boxes[i])
        s = np.asarray(pred_scores[i], dtype=np.float64).reshape(-1)
        if s.shape != (p.shape[0],):
            raise ValueError(f"pred_scores[{i}] must be ({p.shape[0]},), got {np.shape(pred_scores[i])}")
        gc = _class_array("gt_classes", i, gt_classes[i], g.shape[0], thresholds)
        pc = _class_array("pred_classes", i, pred_classes[i], p.shape[0], thresholds)
        num_gt += np.bincount(gc, minlength=nc)
        for k in np.unique(np.concatenate([gc, pc])):
            gk, pk = g[gc == k], p[pc == k]
            sk = s[pc == k]
            tp, _ = greedy_match(box_iou_3d(pk, gk), sk, thresholds[names[k]])
            tps[k].append(tp)
            scs[k].append(sk)

    per_class: dict[str, ClassAP] = {}
    for k, name in enumerate(names):
        tp = np.concatenate(tps[k]) if tps[k] else np.zeros(0, dtype=bool)
        sc = np.concatenate(scs[k]) if scs[k] else np.zeros(0)
        order = np.argsort(-sc, kind="stable")
        tp, sc = tp[order], sc[order]
        ctp = np.cumsum(tp)
        precision = ctp / np.arange(1, tp.size + 1)
        if num_gt[k] > 0:
            recall = ctp / num_gt[k]
            ap = interpolated_ap(precision, recall, n_points)
        else:
            recall = np.full(tp.size, np.nan)
            ap = math.nan
        per_class[name] = ClassAP(name=name, iou_threshold=float(thresholds[name]), ap=ap, num_gt=int(num_gt[k]),
                                  num_pred=int(tp.size), precision=precision.astype(np.float64),
                                  recall=recall.astype(np.float64), scores=sc)
    aps = [c.ap for c in per_class.values() if math.isfinite(c.ap)]
    return IoUAPMetrics(per_class=MappingProxyType(per_class), mean_ap=float(np.mean(aps)) if aps else math.nan,
                        n_points=n_points)


__all__ = [
    "AP_RECALL_POINTS", "ClassAP", "DEFAULT_AP_POINTS", "DetectionMetric", "IOU_THRESHOLDS",
    "IoUAPMetrics", "box_iou_3d", "box_iou_bev", "clip_convex_polygons", "evaluate_iou_ap", "greedy_match",
    "interpolated_ap", "polygon_area",
]
