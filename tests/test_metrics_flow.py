"""Scene-flow metrics against hand-computed answers (nusc_flowgt.metrics.flow)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from nusc_flowgt.constants import DETECTION_CLASSES, Segment
from nusc_flowgt.metrics.flow_accumulator import FlowAccumulator, evaluate_flow
from nusc_flowgt.metrics.flow import (
    AV2_REL_EPS,
    CLASS_GROUP_OF,
    REL_EPS,
    SPEED_BUCKET_EDGES,
    ClassGroup,
    FlowMetric,
    point_class_group,
    point_errors,
    point_speed,
)


def _points(gt_norms: list[float], errors: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """GT offsets along +y with the given norms, predictions off by ``errors`` along +x (exact in float64)."""
    n = len(gt_norms)
    gt = np.zeros((n, 3))
    gt[:, 1] = gt_norms
    pred = gt.copy()
    pred[:, 0] = errors
    return pred, gt


def _all(n: int, seg: int = Segment.DYNAMIC_FG) -> tuple[np.ndarray, np.ndarray]:
    return np.ones(n, dtype=bool), np.full(n, seg, dtype=np.uint8)


def test_epe_of_a_0_1_m_error_is_0_1() -> None:
    pred, gt = _points([1.0, 0.0, 3.0], [0.1, 0.1, 0.1])
    valid, seg = _all(3)
    m = evaluate_flow(pred, gt, valid, seg)
    assert m.overall.epe == pytest.approx(0.1, abs=1e-15)
    assert m.by_segment[Segment.DYNAMIC_FG].epe == pytest.approx(0.1, abs=1e-15)
    assert m.overall.count == 3


def test_point_errors_epe_and_rel() -> None:
    pred, gt = _points([0.5, 0.0], [0.2, 0.3])
    epe, rel = point_errors(pred, gt, eps=0.0)
    np.testing.assert_allclose(epe, [0.2, 0.3])
    assert rel[0] == pytest.approx(0.4)
    assert np.isinf(rel[1])
    _, rel_eps = point_errors(pred, gt, eps=1e-4)
    assert rel_eps[1] == pytest.approx(0.3 / 1e-4)


# (||o_gt||, epe, AccS, AccR, Outliers, ROutliers); eps = 0 so rel = epe / ||o_gt|| exactly.
BOUNDARY_CASES = [
    (0.5, 0.05, False, True, False, False),     # epe 0.05 (not < 0.05), rel 0.1 (not > 0.1)
    (0.5, 0.0499, True, True, False, False),    # epe just below 0.05
    (2.0, 0.1, False, True, False, False),      # rel exactly 0.05: not AccS; rel < 0.1: AccR
    (2.0, 0.0999, True, True, False, False),    # rel just below 0.05
    (1.0, 0.1, False, False, False, False),     # epe 0.1, rel 0.1: neither accurate nor outlier
    (1.0, 0.1001, False, False, True, False),   # rel just above 0.1: outlier
    (1.0, 0.3, False, False, True, False),      # rel 0.3 > 0.1, epe 0.3 not > 0.3; not ROutlier
    (1.0, 0.3001, False, False, True, True),    # epe and rel above 0.3: ROutlier
    (10.0, 0.5, False, True, True, False),      # epe > 0.3 but rel 0.05: outlier, not ROutlier
]


@pytest.mark.parametrize(("gt_norm", "err", "acc_s", "acc_r", "out", "rout"), BOUNDARY_CASES)
def test_accuracy_and_outlier_boundaries(gt_norm: float, err: float, acc_s: bool, acc_r: bool,
                                         out: bool, rout: bool) -> None:
    pred, gt = _points([gt_norm], [err])
    valid, seg = _all(1)
    m = evaluate_flow(pred, gt, valid, seg, eps=0.0).overall
    assert (m.acc_s, m.acc_r, m.outliers, m.r_outliers) == (100.0 * acc_s, 100.0 * acc_r, 100.0 * out, 100.0 * rout)


def test_percentages_over_several_points() -> None:
    cases = BOUNDARY_CASES
    pred, gt = _points([c[0] for c in cases], [c[1] for c in cases])
    valid, seg = _all(len(cases))
    m = evaluate_flow(pred, gt, valid, seg, eps=0.0).overall
    n = len(cases)
    assert m.acc_s == pytest.approx(100 * sum(c[2] for c in cases) / n)
    assert m.acc_r == pytest.approx(100 * sum(c[3] for c in cases) / n)
    assert m.outliers == pytest.approx(100 * sum(c[4] for c in cases) / n)
    assert m.r_outliers == pytest.approx(100 * sum(c[5] for c in cases) / n)
    assert m.epe == pytest.approx(np.mean([c[1] for c in cases]))


def test_background_point_rel_uses_eps() -> None:
    # o_gt = 0: rel = epe / eps, so a 1 cm error is accurate (by epe) and an outlier (by rel).
    pred, gt = _points([0.0], [0.01])
    valid, seg = _all(1, Segment.BACKGROUND)
    m = evaluate_flow(pred, gt, valid, seg).by_segment[Segment.BACKGROUND]
    assert (m.acc_s, m.acc_r, m.outliers, m.r_outliers) == (100.0, 100.0, 100.0, 0.0)
    exact = evaluate_flow(gt, gt, valid, seg).by_segment[Segment.BACKGROUND]
    assert (exact.epe, exact.acc_s, exact.outliers) == (0.0, 100.0, 0.0)


def test_pooling_over_batches_is_not_a_mean_of_means() -> None:
    acc = FlowAccumulator()
    pred, gt = _points([1.0], [1.0])             # one dynamic point, epe 1
    acc.add(pred, gt, *_all(1))
    pred, gt = _points([1.0, 1.0, 1.0], [0.0, 0.0, 0.0])  # three dynamic points, epe 0
    acc.add(pred, gt, *_all(3))
    m = acc.result()
    assert m.epe_fd == pytest.approx(0.25)        # a mean of per-batch means would give 0.5
    assert m.by_segment[Segment.DYNAMIC_FG].count == 4
    assert m.by_segment[Segment.DYNAMIC_FG].acc_s == pytest.approx(75.0)


def test_merge_equals_adding_to_one_accumulator() -> None:
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(50, 3))
    pred = gt + rng.normal(scale=0.2, size=(50, 3))
    seg = rng.integers(0, 3, size=50)
    valid = rng.random(50) > 0.2
    speed = rng.uniform(0, 15, size=50)
    grp = rng.integers(-1, 5, size=50)
    one = FlowAccumulator()
    one.add(pred, gt, valid, seg, speed, grp)
    a, b = FlowAccumulator(), FlowAccumulator()
    a.add(pred[:20], gt[:20], valid[:20], seg[:20], speed[:20], grp[:20])
    b.add(pred[20:], gt[20:], valid[20:], seg[20:], speed[20:], grp[20:])
    a.merge(b)
    assert json.dumps(a.result().to_dict()) == json.dumps(one.result().to_dict())


def test_segments_and_threeway_epe() -> None:
    pred, gt = _points([0.0, 0.0, 1.0, 1.0, 2.0], [0.1, 0.3, 0.2, 0.4, 0.9])
    seg = np.array([0, 0, 1, 1, 2])
    m = evaluate_flow(pred, gt, np.ones(5, dtype=bool), seg)
    assert m.epe_bs == pytest.approx(0.2)
    assert m.epe_fs == pytest.approx(0.3)
    assert m.epe_fd == pytest.approx(0.9)
    assert m.epe_threeway == pytest.approx((0.2 + 0.3 + 0.9) / 3)
    assert m.overall.epe == pytest.approx((0.1 + 0.3 + 0.2 + 0.4 + 0.9) / 5)   # point mean, not 3-way
    assert [m.by_segment[s].count for s in Segment] == [2, 2, 1]


def test_threeway_skips_an_empty_segment() -> None:
    pred, gt = _points([0.0, 1.0], [0.2, 0.4])
    m = evaluate_flow(pred, gt, np.ones(2, dtype=bool), np.array([0, 2]))
    assert math.isnan(m.epe_fs)
    assert m.by_segment[Segment.STATIC_FG].count == 0
    assert m.epe_threeway == pytest.approx(0.3)


def test_invalid_points_are_ignored() -> None:
    pred, gt = _points([1.0, 1.0, 1.0], [0.1, 0.1, 50.0])
    valid = np.array([True, True, False])
    m = evaluate_flow(pred, gt, valid, np.array([2, 2, 2]))
    assert m.overall.count == 2
    assert m.overall.epe == pytest.approx(0.1)
    assert m.overall.outliers == 0.0


def test_no_points_gives_nan_not_an_error() -> None:
    m = FlowAccumulator().result()
    assert m.overall.count == 0 and math.isnan(m.overall.epe) and math.isnan(m.epe_threeway)
    assert m.bucketed is None


def test_point_speed() -> None:
    flow = np.array([[0.3, 0.4, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    lag = np.array([0.5, 0.0, 0.25])
    sp = point_speed(flow, lag)
    assert sp[0] == pytest.approx(1.0)
    assert math.isnan(sp[1])           # keyframe sweep: no speed
    assert sp[2] == 0.0


def test_point_class_group() -> None:
    grp = point_class_group(np.array([-1, 0, 1, 2, 0]), ["car", "barrier", "bicycle"])
    assert grp.tolist() == [ClassGroup.BACKGROUND, ClassGroup.CAR, ClassGroup.IGNORED,
                            ClassGroup.WHEELED_VRU, ClassGroup.CAR]
    with pytest.raises(ValueError, match="unknown detection class"):
        point_class_group(np.array([0]), ["tram"])
    with pytest.raises(ValueError, match="instance indices"):
        point_class_group(np.array([3]), ["car"])


def test_class_groups_cover_the_detection_classes() -> None:
    assert set(CLASS_GROUP_OF) == set(DETECTION_CLASSES) | {"ignore"}
    assert CLASS_GROUP_OF["bus"] is ClassGroup.OTHER_VEHICLES
    assert CLASS_GROUP_OF["motorcycle"] is ClassGroup.WHEELED_VRU


def test_speed_bucket_edges() -> None:
    assert len(SPEED_BUCKET_EDGES) == 52          # 51 buckets
    assert SPEED_BUCKET_EDGES[1] == pytest.approx(0.4)
    assert SPEED_BUCKET_EDGES[-2] == pytest.approx(20.0) and math.isinf(SPEED_BUCKET_EDGES[-1])


def test_bucketed_normalized_epe() -> None:
    car, ped, bg, ign = ClassGroup.CAR, ClassGroup.PEDESTRIAN, ClassGroup.BACKGROUND, ClassGroup.IGNORED
    rows = [  # (group, speed m/s, ||o_gt|| m, epe m)
        (car, 0.2, 0.02, 0.1),      # static bucket
        (car, 1.3, 0.13, 0.01),     # bucket [1.2, 1.6)
        (car, 1.5, 0.15, 0.03),     # same bucket -> (0.01 + 0.03) / (0.13 + 0.15) = 1/7
        (car, 10.1, 1.0, 0.5),      # bucket [10.0, 10.4) -> 0.5
        (ped, 1.0, 0.4, 0.08),      # bucket [0.8, 1.2) -> 0.2; no static pedestrian point
        (bg, 0.0, 0.0, 0.02),       # background, static bucket
        (bg, 0.0, 0.0, 0.04),
        (ign, 5.0, 1.0, 9.0),       # barrier / cone: not in the bucketed metric
        (car, math.nan, 0.0, 9.0),  # keyframe sweep: no speed
        (car, 25.0, 2.5, 0.25),     # open last bucket [20, inf) -> 0.1
    ]
    pred, gt = _points([r[2] for r in rows], [r[3] for r in rows])
    n = len(rows)
    m = evaluate_flow(pred, gt, np.ones(n, dtype=bool), np.full(n, 2),
                      speed=np.array([r[1] for r in rows]), class_group=np.array([int(r[0]) for r in rows]))
    b = m.bucketed
    assert b is not None
    gi = {g: i for i, g in enumerate(b.groups)}
    c, p, g = gi["CAR"], gi["PEDESTRIAN"], gi["BACKGROUND"]
    assert b.count.sum() == 8
    assert b.count[c, 3] == 2 and b.count[c, 25] == 1 and b.count[c, 50] == 1
    assert b.normalized_epe[c, 3] == pytest.approx(1 / 7)
    assert b.mean_epe[c, 3] == pytest.approx(0.02)
    assert b.mean_speed[c, 3] == pytest.approx(1.4)
    assert b.normalized_epe[c, 50] == pytest.approx(0.1)
    assert b.static_epe[c] == pytest.approx(0.1)
    assert b.dynamic_norm_epe[c] == pytest.approx((1 / 7 + 0.5 + 0.1) / 3)
    assert math.isnan(b.static_epe[p])
    assert b.dynamic_norm_epe[p] == pytest.approx(0.2)
    assert b.static_epe[g] == pytest.approx(0.03)
    assert math.isnan(b.dynamic_norm_epe[g])
    assert b.mean_static_epe == pytest.approx((0.1 + 0.03) / 2)
    assert b.mean_dynamic_norm_epe == pytest.approx(((1 / 7 + 0.5 + 0.1) / 3 + 0.2) / 2)
    assert m.overall.count == n                   # the other metrics still see every valid point


def test_to_dict_is_strict_json_and_markdown_has_the_numbers() -> None:
    pred, gt = _points([1.0, 1.0, 0.0], [0.25, 0.25, 0.5])
    m = evaluate_flow(pred, gt, np.ones(3, dtype=bool), np.array([2, 2, 0]),
                      speed=np.array([2.0, 2.0, 0.0]), class_group=np.array([1, 1, 0]))
    d = json.loads(json.dumps(m.to_dict(), allow_nan=False))
    assert d["by_segment"]["dynamic_fg"][FlowMetric.EPE.value] == pytest.approx(0.25)
    assert d["by_segment"]["static_fg"][FlowMetric.EPE.value] is None
    assert d["threeway"][FlowMetric.EPE_THREEWAY.value] == pytest.approx(0.375)
    assert d["bucketed"][FlowMetric.DYNAMIC_NORM_EPE.value]["CAR"] == pytest.approx(0.25)
    assert d["bucketed"]["speed_bucket_edges_mps"][-1] is None
    md = m.to_markdown(title="flow")
    assert "| dynamic_fg | 2 | 0.2500 |" in md
    assert "| CAR | 2 | - | 0.2500 |" in md
    assert "0.3750" in md


def test_shape_checks() -> None:
    gt = np.zeros((4, 3))
    valid, seg = _all(4)
    with pytest.raises(ValueError, match="flow_pred"):
        evaluate_flow(np.zeros((3, 3)), gt, valid, seg)
    with pytest.raises(ValueError, match="segment"):
        evaluate_flow(gt, gt, valid, seg[:2])
    with pytest.raises(ValueError, match="together"):
        evaluate_flow(gt, gt, valid, seg, speed=np.zeros(4))
    with pytest.raises(ValueError, match="segment codes"):
        evaluate_flow(gt, gt, valid, np.full(4, 3))


# --- with time lags: the keyframe sweep, the av2 three-way EPE, the bucketed metric at 0.1 s -----------------

# (segment, ||o_gt|| m, epe m, time lag s, valid): the av2 class follows ||o_gt|| / lag, not the segment.
AV2_ROWS = [
    (0, 0.00, 0.1, 0.05, True),   # background -> BS
    (0, 0.00, 0.3, 0.30, True),   # background -> BS                       EPE_BS = (0.1 + 0.3) / 2 = 0.2
    (1, 0.04, 0.2, 0.10, True),   # static instance, 0.4 m/s -> FS
    (2, 0.04, 0.4, 0.10, True),   # dynamic instance, but this point at 0.4 m/s -> FS   EPE_FS = 0.3
    (2, 0.06, 0.5, 0.10, True),   # dynamic instance, 0.6 m/s -> FD
    (1, 1.00, 0.7, 0.50, True),   # static instance, yet this point at 2 m/s -> FD      EPE_FD = 0.6
    (2, 0.00, 0.9, 0.00, True),   # keyframe sweep: no speed, left out of av2 and of the headline
    (2, 1.00, 5.0, 0.20, False),  # invalid GT: left out of everything
]


def _lag_case(rows: list[tuple[int, float, float, float, bool]]) -> dict[str, np.ndarray]:
    pred, gt = _points([r[1] for r in rows], [r[2] for r in rows])
    return {"flow_pred": pred, "flow_gt": gt, "valid": np.array([r[4] for r in rows]),
            "segment": np.array([r[0] for r in rows]), "time_lag": np.array([r[3] for r in rows])}


def test_av2_threeway_by_hand() -> None:
    m = evaluate_flow(**_lag_case(AV2_ROWS))
    a = m.av2
    assert a is not None and m.av2_box is None                      # no positions: no box variant
    assert (a.count_bs, a.count_fs, a.count_fd) == (2, 2, 2)
    assert a.epe_bs == pytest.approx(0.2)
    assert a.epe_fs == pytest.approx(0.3)
    assert a.epe_fd == pytest.approx(0.6)
    assert a.epe_threeway == pytest.approx((0.2 + 0.3 + 0.6) / 3)
    # the project's three-way on the same points: segments, keyframe point included
    assert m.epe_fs == pytest.approx((0.2 + 0.7) / 2)
    assert m.epe_fd == pytest.approx((0.4 + 0.5 + 0.9) / 3)
    # the headline dynamic EPE leaves the keyframe point out
    assert m.dynamic_past is not None and m.dynamic_past.count == 2
    assert m.dynamic_past.epe == pytest.approx((0.4 + 0.5) / 2)
    assert m.headline_dynamic is m.dynamic_past
    d = json.loads(json.dumps(m.to_dict(), allow_nan=False))
    assert d["av2_threeway"]["EPE_FD"] == pytest.approx(0.6) and d["av2_threeway"]["count_FS"] == 2
    assert d["av2_threeway"]["dynamic_speed_mps"] == 0.5 and d["av2_threeway"]["box_half_size_m"] is None
    assert d["dynamic_fg_past_sweeps"]["EPE"] == pytest.approx(0.45)
    assert d["av2_threeway_box"] is None


def test_av2_speed_threshold_is_flow_over_lag() -> None:
    # 0.04 m at 0.1 s = 0.4 m/s: static; 0.06 m at 0.1 s = 0.6 m/s: dynamic; 0.06 m at 0.2 s = 0.3 m/s: static
    rows = [(2, 0.04, 0.1, 0.1, True), (2, 0.06, 0.2, 0.1, True), (2, 0.06, 0.4, 0.2, True)]
    a = evaluate_flow(**_lag_case(rows)).av2
    assert a is not None and (a.count_bs, a.count_fs, a.count_fd) == (0, 2, 1)
    assert a.epe_fs == pytest.approx(0.25) and a.epe_fd == pytest.approx(0.2)


def test_av2_empty_part_is_nan_and_the_mean_skips_it() -> None:
    a = evaluate_flow(**_lag_case([(0, 0.0, 0.2, 0.1, True), (2, 1.0, 0.4, 0.1, True)])).av2
    assert a is not None and a.count_fs == 0 and math.isnan(a.epe_fs)
    assert a.epe_threeway == pytest.approx(0.3)
    only_keyframe = evaluate_flow(**_lag_case([(2, 0.0, 0.4, 0.0, True)]))
    assert only_keyframe.av2 is not None and math.isnan(only_keyframe.av2.epe_threeway)
    assert only_keyframe.dynamic_past is not None and only_keyframe.dynamic_past.count == 0
    assert only_keyframe.by_segment[Segment.DYNAMIC_FG].count == 1
    assert json.loads(json.dumps(only_keyframe.to_dict(), allow_nan=False))["av2_threeway"]["EPE_3way"] is None


def test_av2_box_keeps_abs_x_and_abs_y_below_35_m() -> None:
    rows = [(0, 0.0, 0.1, 0.1, True), (0, 0.0, 0.5, 0.1, True), (2, 1.0, 0.2, 0.1, True),
            (2, 1.0, 0.6, 0.1, True), (2, 1.0, 0.8, 0.1, True), (1, 0.0, 0.3, 0.1, True)]
    xy = np.array([[34.9, -34.9],    # in
                   [35.0, 0.0],      # |x| = 35: out (strict)
                   [-10.0, 20.0],    # in
                   [0.0, -40.0],     # out
                   [-34.0, 34.0],    # in
                   [50.0, 50.0]])    # out
    m = evaluate_flow(**_lag_case(rows), position=np.c_[xy, np.zeros(len(rows))])
    box, every = m.av2_box, m.av2
    assert box is not None and every is not None and box.box_half_size == 35.0
    assert (box.count_bs, box.count_fs, box.count_fd) == (1, 0, 2)
    assert box.epe_bs == pytest.approx(0.1) and box.epe_fd == pytest.approx((0.2 + 0.8) / 2)
    assert math.isnan(box.epe_fs) and box.epe_threeway == pytest.approx((0.1 + 0.5) / 2)
    assert (every.count_bs, every.count_fs, every.count_fd) == (2, 1, 3)
    assert every.epe_fd == pytest.approx((0.2 + 0.6 + 0.8) / 3)
    with pytest.raises(ValueError, match="position needs time_lag"):
        evaluate_flow(*_points([0.0], [0.0]), *_all(1), position=np.zeros((1, 3)))


def test_bucketed_at_the_reference_lag_by_hand() -> None:
    # car points: (||o_gt|| m, epe m, lag s); speed = ||o_gt|| / lag
    rows = [(0.5, 0.10, 0.5),    # 1 m/s at 0.5 s: at 0.1 s epe 0.02, ||o_gt|| 0.1
            (0.1, 0.05, 0.1),    # 1 m/s at 0.1 s: unchanged
            (0.0, 0.05, 0.25),   # static: at 0.1 s epe 0.02
            (0.0, 0.01, 0.05),   # static: at 0.1 s epe 0.02
            (0.0, 0.70, 0.0)]    # keyframe sweep: no speed, in neither variant
    pred, gt = _points([r[0] for r in rows], [r[1] for r in rows])
    lag = np.array([r[2] for r in rows])
    n = len(rows)
    m = evaluate_flow(pred, gt, np.ones(n, dtype=bool), np.full(n, 2), speed=point_speed(gt, lag),
                      class_group=np.full(n, int(ClassGroup.CAR)), time_lag=lag)
    own, ref = m.bucketed, m.bucketed_ref
    assert own is not None and ref is not None
    c = own.groups.index("CAR")
    assert own.reference_lag is None and ref.reference_lag == pytest.approx(0.1)
    assert own.count[c, 2] == ref.count[c, 2] == 2 and own.count.sum() == ref.count.sum() == 4
    assert own.normalized_epe[c, 2] == pytest.approx((0.10 + 0.05) / (0.5 + 0.1))     # 0.25
    assert ref.normalized_epe[c, 2] == pytest.approx((0.02 + 0.05) / (0.1 + 0.1))     # 0.35
    assert own.static_epe[c] == pytest.approx(0.03)
    assert ref.static_epe[c] == pytest.approx(0.02)
    assert ref.mean_speed[c, 2] == pytest.approx(1.0)
    assert ref.mean_dynamic_norm_epe == pytest.approx(0.35)
    d = json.loads(json.dumps(m.to_dict(), allow_nan=False))
    assert d["bucketed_ref_lag"]["reference_lag_s"] == pytest.approx(0.1)
    assert d["bucketed_ref_lag"]["mean_dynamic_norm_EPE"] == pytest.approx(0.35)
    assert d["bucketed"]["reference_lag_s"] is None
    md = m.to_markdown()
    assert "0.3500" in md and "per 0.1 s" in md and "keyframe sweep left out" in md
    # without time lags: no reference-lag variant
    assert evaluate_flow(pred, gt, np.ones(n, dtype=bool), np.full(n, 2), speed=point_speed(gt, lag),
                         class_group=np.full(n, int(ClassGroup.CAR))).bucketed_ref is None


def test_rel_eps_is_a_parameter() -> None:
    # ||o_gt|| = 1e-4 m, epe = 1.5e-5 m: rel = 1.5e-5 / (1e-4 + eps)
    pred, gt = _points([1e-4], [1.5e-5])
    valid, seg = _all(1)
    _, rel_default = point_errors(pred, gt)
    _, rel_av2 = point_errors(pred, gt, eps=AV2_REL_EPS)
    assert REL_EPS == 1e-4 and AV2_REL_EPS == 1e-10
    assert rel_default[0] == pytest.approx(1.5e-5 / 2e-4)                # 0.075
    assert rel_av2[0] == pytest.approx(1.5e-5 / (1e-4 + 1e-10))          # 0.1499985
    # Outliers (rel > 0.1): not with eps 1e-4, yes with eps 1e-10; the EPE does not depend on eps
    a, b = FlowAccumulator(), FlowAccumulator(eps=AV2_REL_EPS)
    for acc in (a, b):
        acc.add(pred, gt, valid, seg)
    ma, mb = a.result(), b.result()
    assert (ma.overall.outliers, mb.overall.outliers) == (0.0, 100.0)
    assert ma.overall.epe == mb.overall.epe == pytest.approx(1.5e-5)
    assert (ma.eps, mb.eps) == (REL_EPS, AV2_REL_EPS) and mb.to_dict()["rel_eps"] == AV2_REL_EPS
    assert evaluate_flow(pred, gt, valid, seg, eps=AV2_REL_EPS).overall.outliers == 100.0
    with pytest.raises(ValueError, match="same eps"):
        a.merge(b)


def _flat(d: object, key: str = "") -> dict[str, object]:
    """Nested dicts / lists as one dict keyed by path."""
    if isinstance(d, dict):
        return {k: v for name, x in d.items() for k, v in _flat(x, f"{key}/{name}").items()}
    if isinstance(d, list):
        return {k: v for i, x in enumerate(d) for k, v in _flat(x, f"{key}/{i}").items()}
    return {key: d}


def test_merge_with_lags_and_positions_equals_one_accumulator() -> None:
    rng = np.random.default_rng(1)
    n = 60
    gt = rng.normal(scale=0.3, size=(n, 3))
    pred = gt + rng.normal(scale=0.1, size=(n, 3))
    seg = rng.integers(0, 3, size=n)
    valid = rng.random(n) > 0.2
    lag = rng.choice([0.0, 0.05, 0.1, 0.45], size=n)
    xy = rng.uniform(-50, 50, size=(n, 2))
    grp = rng.integers(-1, 5, size=n)
    speed = point_speed(gt, lag)
    one = FlowAccumulator()
    one.add(pred, gt, valid, seg, speed, grp, time_lag=lag, position=xy)
    a, b = FlowAccumulator(), FlowAccumulator()
    a.add(pred[:25], gt[:25], valid[:25], seg[:25], speed[:25], grp[:25], time_lag=lag[:25], position=xy[:25])
    b.add(pred[25:], gt[25:], valid[25:], seg[25:], speed[25:], grp[25:], time_lag=lag[25:], position=xy[25:])
    a.merge(b)
    merged, single = _flat(a.result().to_dict()), _flat(one.result().to_dict())   # equal up to summation order
    assert merged.keys() == single.keys() and len(merged) > 100
    for k, x in single.items():
        assert merged[k] == (x if x is None or isinstance(x, str) else pytest.approx(x, rel=1e-12)), k
    with pytest.raises(ValueError, match="time_lag must be"):
        one.add(pred, gt, valid, seg, time_lag=lag[:3])
