"""Scene-flow metrics on per-point rectification offsets (docs/design.md section 6), numpy only.

Everything is computed over points with valid GT (``flow_valid``) and pooled over all points ever
added to a :class:`~nusc_flowgt.metrics.flow_accumulator.FlowAccumulator`: sums and counts are
accumulated batch by batch, so the result over a split is the mean over its points, never a mean of
per-sample means. This module holds the definitions (thresholds, per-point errors, class groups,
result records); the pooling is :mod:`nusc_flowgt.metrics.flow_accumulator`.

Per point, with ``o_pred``, ``o_gt`` the ``(3,)`` predicted and GT offsets in W (metres):

* ``epe = ||o_pred - o_gt||`` and ``rel = epe / (||o_gt|| + eps)`` (``eps`` = :data:`REL_EPS`).
* **EPE**: mean ``epe``.
* **AccS**: percent of points with ``epe < 0.05`` or ``rel < 0.05``.
* **AccR**: percent of points with ``epe < 0.10`` or ``rel < 0.10``.
* **Outliers**: percent of points with ``epe > 0.3`` or ``rel > 0.1``.
* **ROutliers**: percent of points with ``epe > 0.3`` and ``rel > 0.3``.

All inequalities are strict, as written. Accuracies and outlier rates are percentages (0-100).
Note that a background point (``o_gt = 0``) has ``rel = epe / eps``: it is accurate only by the
absolute criterion and an outlier as soon as ``epe > 0.1 * eps``; this is the definition, not a bug.

These metrics are reported per segment (:class:`nusc_flowgt.constants.Segment`: background,
static foreground, dynamic foreground) and over all valid points. From the per-segment EPE come

* the **three-way EPE** (Chodosh et al., "Re-evaluating scene flow", WACV 2024): EPE on
  background-static (BS), foreground-static (FS) and foreground-dynamic (FD) points, and their
  mean. Here BS / FS / FD are the segments 0 / 1 / 2 of docs/design.md section 3 (Chodosh split
  foreground by a 0.5 m/s point-speed threshold instead; our static/dynamic label is the
  instance's center displacement over the window). The mean is over the categories that have points.

and, given a per-point speed and class group,

* the **bucket-normalized EPE** (Khatri et al., ECCV 2024, "I Can't Believe It's Not Scene Flow!"):
  points are binned by class group (:class:`ClassGroup`) and GT speed (:data:`SPEED_BUCKET_EDGES`,
  m/s). In each (group, bucket) cell, the *normalized EPE* is ``sum(epe) / sum(||o_gt||)``, i.e. the
  mean EPE divided by the mean GT displacement (Khatri divide by the mean per-frame flow magnitude;
  our offsets span a point's own time lag, so its displacement plays that role). Per group the
  **static EPE** is the mean EPE of the first bucket (speed < 0.4 m/s, not normalized) and the
  **dynamic normalized EPE** is the mean of the normalized EPE over the other buckets that have
  points. Their means over groups (NaN-skipping) are the headline numbers.

Given each point's time lag (``Sample.points[:, 4]``) as well, come also

* the **dynamic EPE without the keyframe sweep** (the headline dynamic EPE): the five point
  metrics on dynamic-foreground points of the sweeps before the keyframe (lag >=
  :data:`MIN_SPEED_TIME_LAG`). Keyframe-sweep points have a GT offset of 0 by definition, so they
  lower the dynamic EPE of a model that predicts 0 there without saying anything about motion;
* the **av2 three-way EPE** (Argoverse 2 scene-flow challenge, ZeroFlow): foreground (segment 1
  or 2) is split per point by its own GT speed ``||o_gt|| / time_lag`` >= :data:`AV2_DYNAMIC_SPEED`
  (dynamic) or below (static); background is segment 0. Keyframe-sweep points (no speed) are left
  out. Each part is the mean ``epe`` over its points (NaN if it has none); the three-way value is
  the mean of the parts that have points, as av2 averages the classes present. It is computed on
  every point given and, with the points' positions, also on the points with ``|x|, |y| <``
  :data:`AV2_BOX_HALF_SIZE` in W (av2's evaluation box; this one is the number to set beside
  published av2 numbers);
* the **bucket-normalized EPE at a reference lag** (:data:`BUCKET_REFERENCE_LAG`, 0.1 s, the frame
  spacing of Argoverse 2 that Khatri et al.'s flows span): each point's ``epe`` and ``||o_gt||``
  are scaled by ``reference_lag / time_lag`` before they are pooled, so every point weighs as a
  0.1 s flow and the static EPE is in metres per 0.1 s (this assumes the error grows in
  proportion to the lag, as a velocity error does). The normalized EPE of a cell whose points
  share one lag is the same in both variants; they differ where lags mix.

The relative-error ``eps`` is a parameter everywhere: :data:`REL_EPS` (1e-4 m, the HPLFlowNet /
FLOT convention) by default, :data:`AV2_REL_EPS` (1e-10 m) is av2's. Only ``rel`` and the four
rates that use it depend on it; no EPE does.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum, IntEnum
from types import MappingProxyType
from typing import Any, Final

import numpy as np

from nusc_flowgt._types import NDArrayF64, NDArrayFloat, NDArrayInt
from nusc_flowgt.constants import DETECTION_CLASSES, IGNORE_CLASS, Segment

#: Default ``eps`` of ``rel = epe / (||o_gt|| + eps)``, metres (HPLFlowNet's value).
REL_EPS: Final[float] = 1e-4
#: The ``eps`` of the Argoverse 2 scene-flow evaluation, metres (give it as ``eps`` to compare).
AV2_REL_EPS: Final[float] = 1e-10
#: AccS: ``epe`` (m) or ``rel`` strictly below this.
ACC_STRICT_THRESHOLD: Final[float] = 0.05
#: AccR: ``epe`` (m) or ``rel`` strictly below this.
ACC_RELAX_THRESHOLD: Final[float] = 0.10
#: Outliers: ``epe > OUTLIER_EPE`` (m) or ``rel > OUTLIER_REL``.
OUTLIER_EPE: Final[float] = 0.3
OUTLIER_REL: Final[float] = 0.1
#: ROutliers: ``epe > ROUTLIER_EPE`` (m) and ``rel > ROUTLIER_REL``.
ROUTLIER_EPE: Final[float] = 0.3
ROUTLIER_REL: Final[float] = 0.3

#: Speed bucket edges in m/s (Khatri et al.'s Argoverse 2 challenge setting: 51 buckets, 50 of
#: 0.4 m/s from 0 to 20 m/s and one open bucket above). Bucket ``b`` holds ``edges[b] <= s < edges[b+1]``;
#: bucket 0 (below 0.4 m/s) is the static bucket.
SPEED_BUCKET_EDGES: Final[tuple[float, ...]] = tuple(
    [0.4 * i for i in range(51)] + [math.inf])

#: Minimum time lag (s) for a point's speed to be defined by :func:`point_speed` (the keyframe
#: sweep has lag 0 and an offset of 0 by definition: it carries no speed information).
MIN_SPEED_TIME_LAG: Final[float] = 1e-3

#: av2 three-way EPE: a foreground point is dynamic if its GT speed ``||o_gt|| / time_lag`` is at
#: least this, m/s.
AV2_DYNAMIC_SPEED: Final[float] = 0.5
#: av2 three-way EPE in the box: points with ``|x| < 35`` and ``|y| < 35`` (m, in W).
AV2_BOX_HALF_SIZE: Final[float] = 35.0
#: Time span (s) the bucketed metric's reference-lag variant scales every flow to (Argoverse 2's
#: 10 Hz frame spacing).
BUCKET_REFERENCE_LAG: Final[float] = 0.1


class ClassGroup(IntEnum):
    """Class groups of the bucket-normalized EPE (Khatri et al.'s Argoverse 2 meta-categories).

    ``IGNORED`` points (barrier, traffic cone: Khatri ignore cones, barrels and signs) are left
    out of the bucketed metric; they still count in every other metric. ``NO_DETECTION_CLASS``
    holds the points of objects of class ``ignore`` (no detection class: emergency vehicles,
    strollers, wheelchairs, animals, debris, bicycle racks...): their own row of the bucketed table,
    left out of its means over groups (:data:`MEAN_GROUPS`) so the headline numbers keep Khatri's
    five meta-categories.
    """

    IGNORED = -1
    BACKGROUND = 0
    CAR = 1
    OTHER_VEHICLES = 2
    PEDESTRIAN = 3
    WHEELED_VRU = 4
    NO_DETECTION_CLASS = 5


#: The groups reported by the bucketed metric, in table order.
REPORTED_GROUPS: Final[tuple[ClassGroup, ...]] = (
    ClassGroup.BACKGROUND, ClassGroup.CAR, ClassGroup.OTHER_VEHICLES,
    ClassGroup.PEDESTRIAN, ClassGroup.WHEELED_VRU, ClassGroup.NO_DETECTION_CLASS,
)
#: The groups the bucketed metric's means over groups average (Khatri et al.'s meta-categories).
MEAN_GROUPS: Final[tuple[ClassGroup, ...]] = REPORTED_GROUPS[:-1]

#: nuScenes detection class -> class group.
CLASS_GROUP_OF: Final[Mapping[str, ClassGroup]] = MappingProxyType({
    "car": ClassGroup.CAR,
    "truck": ClassGroup.OTHER_VEHICLES,
    "construction_vehicle": ClassGroup.OTHER_VEHICLES,
    "bus": ClassGroup.OTHER_VEHICLES,
    "trailer": ClassGroup.OTHER_VEHICLES,
    "pedestrian": ClassGroup.PEDESTRIAN,
    "bicycle": ClassGroup.WHEELED_VRU,
    "motorcycle": ClassGroup.WHEELED_VRU,
    "barrier": ClassGroup.IGNORED,
    "traffic_cone": ClassGroup.IGNORED,
    IGNORE_CLASS: ClassGroup.NO_DETECTION_CLASS,
})


class FlowMetric(str, Enum):
    """Names of the scene-flow metrics (keys of :meth:`FlowMetrics.to_dict`)."""

    COUNT = "count"
    EPE = "EPE"
    ACC_S = "AccS"
    ACC_R = "AccR"
    OUTLIERS = "Outliers"
    R_OUTLIERS = "ROutliers"
    EPE_BS = "EPE_BS"
    EPE_FS = "EPE_FS"
    EPE_FD = "EPE_FD"
    EPE_THREEWAY = "EPE_3way"
    STATIC_EPE = "static_EPE"
    DYNAMIC_NORM_EPE = "dynamic_norm_EPE"
    MEAN_STATIC_EPE = "mean_static_EPE"
    MEAN_DYNAMIC_NORM_EPE = "mean_dynamic_norm_EPE"
    COUNT_BS = "count_BS"
    COUNT_FS = "count_FS"
    COUNT_FD = "count_FD"


def _json_float(x: float) -> float | None:
    """``x`` as a JSON-safe float (NaN/inf -> None)."""
    return float(x) if math.isfinite(x) else None


def _fmt(x: float, digits: int = 4) -> str:
    return "-" if not math.isfinite(x) else f"{x:.{digits}f}"


def point_errors(flow_pred: NDArrayFloat, flow_gt: NDArrayFloat,
                 eps: float = REL_EPS) -> tuple[NDArrayF64, NDArrayF64]:
    """Per-point end-point error and relative error.

    Args:
        flow_pred: ``(N, 3)`` predicted offsets in W, metres.
        flow_gt: ``(N, 3)`` GT offsets in W, metres.
        eps: added to ``||o_gt||`` in the relative error.

    Returns:
        ``epe (N,)`` float64 metres, ``rel (N,)`` float64 ``epe / (||o_gt|| + eps)``.
    """
    pred = np.asarray(flow_pred, dtype=np.float64)
    gt = np.asarray(flow_gt, dtype=np.float64)
    epe = np.linalg.norm(pred - gt, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):  # only reachable with eps = 0
        rel = epe / (np.linalg.norm(gt, axis=-1) + eps)
    return epe, rel


def point_speed(flow_gt: NDArrayFloat, time_lag: NDArrayFloat,
                min_time_lag: float = MIN_SPEED_TIME_LAG) -> NDArrayF64:
    """GT speed of each point, ``||o_gt|| / time_lag`` in m/s (NaN where ``time_lag < min_time_lag``).

    Args:
        flow_gt: ``(N, 3)`` GT rectification offsets in W, metres (span the point's time lag).
        time_lag: ``(N,)`` seconds, ``t_keyframe - t_sweep`` (``Sample.points[:, 4]``).
        min_time_lag: lags below this (the keyframe sweep) give NaN: left out of the bucketed metric.

    Returns:
        ``(N,)`` float64 m/s.
    """
    lag = np.asarray(time_lag, dtype=np.float64)
    norm = np.linalg.norm(np.asarray(flow_gt, dtype=np.float64), axis=-1)
    ok = lag >= min_time_lag
    return np.where(ok, norm / np.where(ok, lag, 1.0), np.nan)


def point_class_group(instance: NDArrayInt, instance_class: Sequence[str]) -> NDArrayInt:
    """Class group code (:class:`ClassGroup`) of each point.

    Args:
        instance: ``(N,)`` instance index per point, -1 for background (``Sample.instance``).
        instance_class: ``M`` class names (``Sample.instance_class``: a detection class or ``ignore``).

    Returns:
        ``(N,)`` int8 :class:`ClassGroup` codes; background points get ``BACKGROUND``.
    """
    try:
        table = np.array([int(CLASS_GROUP_OF[c]) for c in instance_class] + [int(ClassGroup.BACKGROUND)],
                         dtype=np.int8)
    except KeyError as err:
        raise ValueError(f"unknown detection class {err.args[0]!r}; expected one of {DETECTION_CLASSES} "
                         f"or {IGNORE_CLASS!r}") from None
    idx = np.asarray(instance, dtype=np.int64)
    if idx.size and (idx.max(initial=-1) >= len(instance_class) or idx.min(initial=0) < -1):
        raise ValueError(f"instance indices must lie in [-1, {len(instance_class)}), got "
                         f"[{idx.min()}, {idx.max()}]")
    result: NDArrayInt = table[np.where(idx < 0, len(instance_class), idx)]
    return result


@dataclass(frozen=True)
class PointSetMetrics:
    """The five point metrics over one set of points (a segment, or all valid points).

    ``epe`` in metres; the other four in percent (0-100). NaN where ``count`` is 0.
    """

    count: int
    epe: float
    acc_s: float
    acc_r: float
    outliers: float
    r_outliers: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict keyed by :class:`FlowMetric` values (NaN -> None)."""
        return {FlowMetric.COUNT.value: self.count, FlowMetric.EPE.value: _json_float(self.epe),
                FlowMetric.ACC_S.value: _json_float(self.acc_s),
                FlowMetric.ACC_R.value: _json_float(self.acc_r),
                FlowMetric.OUTLIERS.value: _json_float(self.outliers),
                FlowMetric.R_OUTLIERS.value: _json_float(self.r_outliers)}


@dataclass(frozen=True, eq=False)
class BucketedEPE:
    """Bucket-normalized EPE (Khatri et al. 2024) per class group and speed bucket.

    ``G`` = ``len(groups)``, ``B`` = ``len(edges) - 1``.

    Attributes:
        edges: ``(B+1,)`` speed bucket edges, m/s.
        groups: ``G`` class group names (:data:`REPORTED_GROUPS`).
        count: ``(G, B)`` int64 points per cell.
        mean_epe: ``(G, B)`` mean EPE per cell, metres (NaN where empty).
        mean_speed: ``(G, B)`` mean GT speed per cell, m/s (NaN where empty).
        normalized_epe: ``(G, B)`` ``sum(epe) / sum(||o_gt||)`` per cell (NaN where empty or
            the GT displacement sums to 0, e.g. a static bucket of background).
        static_epe: ``(G,)`` ``mean_epe[:, 0]``.
        dynamic_norm_epe: ``(G,)`` NaN-mean of ``normalized_epe[:, 1:]`` (NaN if no dynamic cell).
        mean_static_epe: NaN-mean of ``static_epe`` over the groups of :data:`MEAN_GROUPS`.
        mean_dynamic_norm_epe: NaN-mean of ``dynamic_norm_epe`` over the groups of :data:`MEAN_GROUPS`.
        reference_lag: None when each point's ``epe`` and ``||o_gt||`` span its own time lag; a
            lag in seconds when both were scaled to it (``mean_epe`` is then in metres per that lag).
    """

    edges: NDArrayF64
    groups: tuple[str, ...]
    count: NDArrayInt
    mean_epe: NDArrayF64
    mean_speed: NDArrayF64
    normalized_epe: NDArrayF64
    static_epe: NDArrayF64
    dynamic_norm_epe: NDArrayF64
    mean_static_epe: float
    mean_dynamic_norm_epe: float
    reference_lag: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN -> None; the open last edge as ``None``)."""
        def rows(a: NDArrayF64) -> list[list[float | None]]:
            return [[_json_float(float(v)) for v in r] for r in a]
        return {
            "reference_lag_s": None if self.reference_lag is None else float(self.reference_lag),
            "speed_bucket_edges_mps": [_json_float(float(e)) for e in self.edges],
            "groups": list(self.groups),
            "count": self.count.tolist(),
            "mean_epe": rows(self.mean_epe),
            "mean_speed_mps": rows(self.mean_speed),
            "normalized_epe": rows(self.normalized_epe),
            FlowMetric.STATIC_EPE.value: {g: _json_float(float(v)) for g, v in zip(self.groups, self.static_epe)},
            FlowMetric.DYNAMIC_NORM_EPE.value: {g: _json_float(float(v))
                                                for g, v in zip(self.groups, self.dynamic_norm_epe)},
            FlowMetric.MEAN_STATIC_EPE.value: _json_float(self.mean_static_epe),
            FlowMetric.MEAN_DYNAMIC_NORM_EPE.value: _json_float(self.mean_dynamic_norm_epe),
        }


@dataclass(frozen=True)
class Av2ThreeWayEPE:
    """The av2 three-way EPE (Argoverse 2 scene-flow challenge) over the points given.

    Classes by point: BS background (segment 0), FS foreground with GT speed
    ``||o_gt|| / time_lag < dynamic_speed``, FD foreground at or above it. Keyframe-sweep points
    (no speed) are not counted.

    Attributes:
        count_bs, count_fs, count_fd: points per class.
        epe_bs, epe_fs, epe_fd: mean ``epe`` per class, metres (NaN where the class has no point).
        epe_threeway: mean of the parts that have points (NaN if none has).
        dynamic_speed: the speed threshold, m/s.
        box_half_size: None for all points; else the half size (m) of the ``|x|, |y|`` box in W.
    """

    count_bs: int
    count_fs: int
    count_fd: int
    epe_bs: float
    epe_fs: float
    epe_fd: float
    epe_threeway: float
    dynamic_speed: float
    box_half_size: float | None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict keyed by :class:`FlowMetric` values (NaN -> None) plus the two settings."""
        return {FlowMetric.EPE_BS.value: _json_float(self.epe_bs),
                FlowMetric.EPE_FS.value: _json_float(self.epe_fs),
                FlowMetric.EPE_FD.value: _json_float(self.epe_fd),
                FlowMetric.EPE_THREEWAY.value: _json_float(self.epe_threeway),
                FlowMetric.COUNT_BS.value: self.count_bs, FlowMetric.COUNT_FS.value: self.count_fs,
                FlowMetric.COUNT_FD.value: self.count_fd,
                "dynamic_speed_mps": float(self.dynamic_speed),
                "box_half_size_m": None if self.box_half_size is None else float(self.box_half_size)}


@dataclass(frozen=True)
class FlowMetrics:
    """Scene-flow metrics over all points added to a
    :class:`~nusc_flowgt.metrics.flow_accumulator.FlowAccumulator`.

    Attributes:
        overall: metrics over all valid points.
        by_segment: metrics per :class:`Segment` (all three keys always present).
        epe_bs, epe_fs, epe_fd: three-way EPE parts (metres; NaN where the segment is empty).
        epe_threeway: mean of the non-NaN parts.
        bucketed: the bucket-normalized EPE, or None if no speeds / class groups were given.
        dynamic_past: metrics on the dynamic-foreground points of the sweeps before the keyframe
            (time lag >= :data:`MIN_SPEED_TIME_LAG`), or None if no time lags were given.
        av2: av2 three-way EPE on every point with a speed, or None if no time lags were given.
        av2_box: the same inside the av2 box, or None if no positions were given.
        bucketed_ref: the bucket-normalized EPE with every flow scaled to ``bucketed_ref.reference_lag``,
            or None if no time lags (or no speeds / class groups) were given.
        eps: the relative-error ``eps`` used, metres.
    """

    overall: PointSetMetrics
    by_segment: Mapping[Segment, PointSetMetrics]
    epe_bs: float
    epe_fs: float
    epe_fd: float
    epe_threeway: float
    bucketed: BucketedEPE | None = None
    dynamic_past: PointSetMetrics | None = None
    av2: Av2ThreeWayEPE | None = None
    av2_box: Av2ThreeWayEPE | None = None
    bucketed_ref: BucketedEPE | None = None
    eps: float = REL_EPS

    @property
    def headline_dynamic(self) -> PointSetMetrics:
        """The headline dynamic metrics: :attr:`dynamic_past` where known, else the dynamic segment's."""
        return self.dynamic_past if self.dynamic_past is not None else self.by_segment[Segment.DYNAMIC_FG]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: ``overall``, ``by_segment`` (keyed by segment name), ``threeway``, ``bucketed``,
        ``dynamic_fg_past_sweeps``, ``av2_threeway``, ``av2_threeway_box``, ``bucketed_ref_lag``, ``rel_eps``."""
        return {
            "overall": self.overall.to_dict(),
            "by_segment": {s.name.lower(): m.to_dict() for s, m in self.by_segment.items()},
            "threeway": {FlowMetric.EPE_BS.value: _json_float(self.epe_bs),
                         FlowMetric.EPE_FS.value: _json_float(self.epe_fs),
                         FlowMetric.EPE_FD.value: _json_float(self.epe_fd),
                         FlowMetric.EPE_THREEWAY.value: _json_float(self.epe_threeway)},
            "bucketed": None if self.bucketed is None else self.bucketed.to_dict(),
            "dynamic_fg_past_sweeps": None if self.dynamic_past is None else self.dynamic_past.to_dict(),
            "av2_threeway": None if self.av2 is None else self.av2.to_dict(),
            "av2_threeway_box": None if self.av2_box is None else self.av2_box.to_dict(),
            "bucketed_ref_lag": None if self.bucketed_ref is None else self.bucketed_ref.to_dict(),
            "rel_eps": float(self.eps),
        }

    def to_markdown(self, title: str | None = None) -> str:
        """Markdown tables: point metrics per segment and overall, the three-way EPEs, the bucketed EPE."""
        out: list[str] = []
        if title:
            out += [f"### {title}", ""]
        out += [f"| points (rel eps {self.eps:g} m) | count | EPE (m) | AccS (%) | AccR (%) | Outliers (%) | "
                "ROutliers (%) |", "|---|---:|---:|---:|---:|---:|---:|"]
        rows = [(s.name.lower(), m) for s, m in self.by_segment.items()] + [("all", self.overall)]
        if self.dynamic_past is not None:
            rows.append(("dynamic_fg, keyframe sweep left out", self.dynamic_past))
        for name, m in rows:
            out.append(f"| {name} | {m.count} | {_fmt(m.epe)} | {_fmt(m.acc_s, 2)} | {_fmt(m.acc_r, 2)} | "
                       f"{_fmt(m.outliers, 2)} | {_fmt(m.r_outliers, 2)} |")
        out += ["", "| three-way EPE | EPE_BS (m) | EPE_FS (m) | EPE_FD (m) | EPE 3-way (m) | points BS / FS / FD |",
                "|---|---:|---:|---:|---:|---:|",
                f"| segments (dynamic = instance displacement) | {_fmt(self.epe_bs)} | {_fmt(self.epe_fs)} | "
                f"{_fmt(self.epe_fd)} | {_fmt(self.epe_threeway)} | "
                + " / ".join(str(self.by_segment[s].count) for s in Segment) + " |"]
        for a in (self.av2, self.av2_box):
            if a is None:
                continue
            where = "" if a.box_half_size is None else f", \\|x\\|, \\|y\\| < {a.box_half_size:g} m"
            out.append(f"| av2 (dynamic = point speed >= {a.dynamic_speed:g} m/s{where}) | {_fmt(a.epe_bs)} | "
                       f"{_fmt(a.epe_fs)} | {_fmt(a.epe_fd)} | {_fmt(a.epe_threeway)} | "
                       f"{a.count_bs} / {a.count_fs} / {a.count_fd} |")
        if self.bucketed is not None:
            b, r = self.bucketed, self.bucketed_ref
            head = "| class group | points | static EPE (m) | dynamic normalized EPE |"
            sep = "|---|---:|---:|---:|"
            if r is not None:
                head += f" static EPE per {r.reference_lag:g} s (m) | dynamic normalized EPE, {r.reference_lag:g} s flows |"
                sep += "---:|---:|"
            out += ["", head, sep]
            for g, name in enumerate(b.groups):
                line = (f"| {name} | {int(b.count[g].sum())} | {_fmt(float(b.static_epe[g]))} | "
                        f"{_fmt(float(b.dynamic_norm_epe[g]))} |")
                if r is not None:
                    line += f" {_fmt(float(r.static_epe[g]))} | {_fmt(float(r.dynamic_norm_epe[g]))} |"
                out.append(line)
            line = f"| mean | {int(b.count.sum())} | {_fmt(b.mean_static_epe)} | {_fmt(b.mean_dynamic_norm_epe)} |"
            if r is not None:
                line += f" {_fmt(r.mean_static_epe)} | {_fmt(r.mean_dynamic_norm_epe)} |"
            out.append(line)
        return "\n".join(out) + "\n"
