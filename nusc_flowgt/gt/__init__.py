"""Ground-truth math of a build (docs/design.md section 3): numpy, with the per-point loops compiled by
numba (:mod:`nusc_flowgt.gt._kernels`).

* :mod:`nusc_flowgt.gt.config` - how the ground truth is derived (:class:`GTConfig`).
* :mod:`nusc_flowgt.gt.interp` - boxes of instances at the sweep times (:meth:`PackedTracks.boxes_at`,
  which a build calls once per scene; :func:`boxes_at_times` for one track).
* :mod:`nusc_flowgt.gt.membership` - which box each point lies in (:func:`assign_points_to_boxes`) and
  the BEV grid of boxes that lists each point's candidates.
* :mod:`nusc_flowgt.gt.motion` - rectification transforms, the dynamic flag's measure and the flow of
  member points (:func:`rectification_transforms`, :func:`center_displacement`, :func:`point_flows`).
* :mod:`nusc_flowgt.gt.labels` - the ground truth of one keyframe sample (:func:`plan_sample_gt` and
  :class:`LabelPlan` in a build; :func:`compute_sample_gt` for points already in W).
"""
from nusc_flowgt.gt.config import GTConfig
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
from nusc_flowgt.gt.labels import LabelPlan, SampleGT, compute_sample_gt, plan_sample_gt, time_lag_seconds
from nusc_flowgt.gt.membership import assign_points_to_boxes
from nusc_flowgt.gt.motion import center_displacement, point_flows, rectification_transforms

__all__ = [
    "INTERP_METHODS", "OUTSIDE_POLICIES", "GTConfig", "LabelPlan", "PackedTracks", "SampleGT", "SweepBoxes", "Track",
    "assign_points_to_boxes", "boxes_at_times", "center_displacement", "center_tangents",
    "check_interp_options", "compute_sample_gt", "plan_sample_gt", "point_flows", "rectification_transforms",
    "time_lag_seconds",
]
