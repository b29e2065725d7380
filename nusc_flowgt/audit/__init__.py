"""GT fidelity: the built GT scored against the synthetic world's exact truth, pure numpy.

A build derives its flow GT from 2 Hz keyframe annotations (docs/design.md section 3). The synthetic world
(docs/design.md section 5) knows every object's exact pose at every sweep and the object behind every
LiDAR point (``data_schema/synthetic_truth.md``), so the GT can be scored point by point:

* **True flow** of a point ``p`` (in W) of sweep ``k`` whose ray hit object ``j``:
  ``o_true = R_true @ p - p`` with ``R_true = W_T_j(t) @ inv(W_T_j(t - k))`` and
  ``W_T_j(.) = inv(global_T_W) @ global_T_j(.)`` from the truth poses at the two sweep timestamps.
  Ground and static structures have ``o_true = 0``. This is the GT definition with the exact poses
  in place of the interpolated boxes, applied to the same stored float32 point.
* **Error** of a point: ``||o_gt - o_true||`` (metres), over points whose GT is ``flow_valid``
  (what training and the metrics use). Points the GT marks invalid are counted, not scored.
* **True instance**: the point's truth object (of any category), none for ground and structures; the
  GT instance is right when it is that object (matched through the instance token), or none for none.
* **True segment**: 0 for ground and static structures; for an object (whatever its category: one
  without a detection class has class ``ignore`` and flow GT like the others) 2 if its true center
  moves more than the build's ``dynamic_threshold`` between the oldest sweep of the window and the
  keyframe, else 1 (the GT definition on the exact poses).

Points are grouped by

* **class** (:data:`CLASS_NAMES`): the truth object's detection class; for an object without one
  its category, as ``ignore (<category>)`` (``ignore`` alone for a category outside nuScenes v1.0);
  or ``background`` (ground and static structures);
* **motion** (:class:`Motion`) of the object over the keyframe interval(s) the window spans (from the
  keyframe at or before the window's oldest sweep to the sample's keyframe), from the exact speeds
  and yaw rates at every sweep of that span: ``static``, ``constant_velocity`` (straight at
  constant speed: linear interpolation is exact), ``accelerating`` (straight, speed changing) or
  ``turning`` (yaw rate not 0);
* **box source** (:class:`PolicySource`) of the GT box of the point's true object at the point's
  sweep: the build's :class:`~nusc_flowgt.constants.BoxSource` codes, plus ``vanished`` (the
  instance is not annotated at the keyframe: flow invalid by policy) and ``unlisted`` (the object
  is not among the sample's instances: never annotated near the window, so the GT calls it
  background). This is what the appear / disappear policy costs.

**Foreground precision / recall** (membership alone, flows aside): a point is truly foreground when it
hit an object (any category), and GT foreground when the build gives it an instance. Per class,
precision is the share of the GT foreground points of that class's instances that are truly
foreground (any object: which object is the instance score), recall the share of the truly foreground
points of that class that the GT calls foreground. Both come from one matrix of point counts, GT class
(of the point's GT instance, ``background`` for none) by true class (:attr:`AuditResult.fg_matrix`).

Statistics are pooled over all points of all samples audited (sums, never means of means). Means
and maxima are exact; the 95th percentile comes from a histogram with :data:`HIST_BINS_PER_DECADE`
log-spaced bins per decade from :data:`HIST_MIN_M` to :data:`HIST_MAX_M` (log-interpolated inside
its bin, so within about 1.2 % of the exact order statistic); when it falls below
:data:`HIST_MIN_M` (float32 rounding of the stored flows is about 1e-7 m) the upper bound
``min(HIST_MIN_M, max error)`` is given.

Nothing here changes the world or the GT: the audit only reads a finished build and the truth.

Modules: :mod:`~nusc_flowgt.audit.codes` (the class rows, motions, box sources and group keys),
:mod:`~nusc_flowgt.audit.truth` (the truth sidecar and the exact truth of one sample),
:mod:`~nusc_flowgt.audit.histogram` (the error histogram), :mod:`~nusc_flowgt.audit.accumulate`
(pooling over samples), :mod:`~nusc_flowgt.audit.result` (the pooled statistics and their tables),
:mod:`~nusc_flowgt.audit.report` (``audit.json`` / ``audit.md``) and :mod:`~nusc_flowgt.audit.run`
(the audit of a build, and of its rebuilds with other interpolators).
"""
from __future__ import annotations

from nusc_flowgt.audit.accumulate import AuditAccumulator, fg_matrix
from nusc_flowgt.audit.codes import (BACKGROUND_CLASS, CLASS_NAMES, IGNORE_CODES, N_KEYS, OBJECT_CODES, Motion,
                                     PolicySource, class_code)
from nusc_flowgt.audit.histogram import (HIST_BINS_PER_DECADE, HIST_MAX_M, HIST_MIN_M, N_HIST_BINS, hist_bin,
                                         hist_edges, hist_percentile)
from nusc_flowgt.audit.report import comparison_markdown, write_audit
from nusc_flowgt.audit.result import AuditResult, FgStats, GroupStats
from nusc_flowgt.audit.run import AuditProgress, audit_build, audit_interpolators, check_synthetic_dataroot
from nusc_flowgt.audit.truth import (SPEED_TOL, TRUTH_DIR, YAW_RATE_TOL, PointTruth, SceneTruth, classify_motion,
                                     sample_truth, true_rectifications)

__all__ = [
    "BACKGROUND_CLASS", "CLASS_NAMES", "HIST_BINS_PER_DECADE", "HIST_MAX_M", "HIST_MIN_M", "IGNORE_CODES",
    "N_HIST_BINS", "N_KEYS", "OBJECT_CODES", "SPEED_TOL", "TRUTH_DIR", "YAW_RATE_TOL", "AuditAccumulator",
    "AuditProgress", "AuditResult", "FgStats", "GroupStats", "Motion", "PointTruth", "PolicySource", "SceneTruth",
    "audit_build", "audit_interpolators", "check_synthetic_dataroot", "class_code", "classify_motion",
    "comparison_markdown", "fg_matrix", "hist_bin", "hist_edges", "hist_percentile", "sample_truth",
    "true_rectifications", "write_audit",
]
