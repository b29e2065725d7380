"""Evaluation metrics, numpy only: scene flow (:mod:`.flow`) and AP by 3D IoU (:mod:`.detection`)."""
from nusc_flowgt.metrics.detection import (
    IOU_THRESHOLDS,
    ClassAP,
    DetectionMetric,
    IoUAPMetrics,
    box_iou_3d,
    box_iou_bev,
    evaluate_iou_ap,
    greedy_match,
    interpolated_ap,
)
from nusc_flowgt.metrics.flow import (
    AV2_BOX_HALF_SIZE,
    AV2_DYNAMIC_SPEED,
    AV2_REL_EPS,
    BUCKET_REFERENCE_LAG,
    CLASS_GROUP_OF,
    REL_EPS,
    SPEED_BUCKET_EDGES,
    Av2ThreeWayEPE,
    BucketedEPE,
    ClassGroup,
    FlowMetric,
    FlowMetrics,
    PointSetMetrics,
    point_class_group,
    point_errors,
    point_speed,
)
from nusc_flowgt.metrics.flow_accumulator import FlowAccumulator, evaluate_flow

__all__ = [
    "AV2_BOX_HALF_SIZE", "AV2_DYNAMIC_SPEED", "AV2_REL_EPS", "BUCKET_REFERENCE_LAG", "CLASS_GROUP_OF",
    "IOU_THRESHOLDS", "REL_EPS", "SPEED_BUCKET_EDGES", "Av2ThreeWayEPE", "BucketedEPE", "ClassAP", "ClassGroup",
    "DetectionMetric", "FlowAccumulator", "FlowMetric", "FlowMetrics", "IoUAPMetrics", "PointSetMetrics",
    "box_iou_3d", "box_iou_bev", "evaluate_flow", "evaluate_iou_ap", "greedy_match", "interpolated_ap",
    "point_class_group", "point_errors", "point_speed",
]
