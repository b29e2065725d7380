"""Ground-truth math of a build (DESIGN.md section 3): numpy, with the per-point loops compiled by
numba (:mod:`nusc_flowgt.gt._kernels`).

* :mod:`nusc_flowgt.gt.interp` - boxes of an instance at the sweep times (:func:`boxes_at_times`).
* :mod:`nusc_flowgt.gt.labels` - membership, rectification transforms, dynamic flag, segment, flow
  and validity of one keyframe sample (:func:`compute_sample_gt`).
"""
from nusc_flowgt.gt.interp import (
    INTERP_METHODS,
    OUTSIDE_POLICIES,
    PackedTracks,
    SweepBoxes,
    Track,
    boxes_at_times,
    center_tangents,
    check_interp_options,
)
from nusc_flowgt.gt.labels import (
    GTConfig,
    LabelPlan,
    SampleGT,
    assign_points_to_boxes,
    center_displacement,
    compute_sample_gt,
    plan_sample_gt,
    point_flows,
    rectification_transforms,
)

__all__ = [
    "INTERP_METHODS", "OUTSIDE_POLICIES", "GTConfig", "LabelPlan", "PackedTracks", "SampleGT", "SweepBoxes", "Track",
    "assign_points_to_boxes", "boxes_at_times", "center_displacement", "center_tangents",
    "check_interp_options", "compute_sample_gt", "plan_sample_gt", "point_flows", "rectification_transforms",
]
