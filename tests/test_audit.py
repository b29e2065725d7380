"""GT audit against the synthetic truth: exact answers by hand, then the audit of a real synthetic build."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from nusc_flowgt.audit import (BACKGROUND_CLASS, CLASS_NAMES, HIST_MIN_M, OBJECT_CODES, N_HIST_BINS, AuditAccumulator, AuditResult, Motion,
                               PolicySource, SceneTruth, hist_bin, audit_build, audit_interpolators, classify_motion,
                               class_code, fg_matrix, hist_percentile, sample_truth, true_rectifications)
from nusc_flowgt.build import BuildConfig
from nusc_flowgt.constants import DETECTION_CLASSES
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.geometry import make_transform, quat_from_yaw, quat_to_rotmat, transform_from_pose
from nusc_flowgt.gt import GTConfig
from nusc_flowgt.io import BuildReader

from _build_support import cached_build

DET = range(len(DETECTION_CLASSES))


def _rz(yaw: float) -> np.ndarray:
    return quat_to_rotmat(quat_from_yaw(yaw))


def test_true_rectification_by_hand() -> None:
    """An object 2 m back along x and turned by 90 degrees: R maps its old points onto its keyframe pose."""
    # global_T_object at sweep rows 0 (keyframe, k = 0) and 1 (k = 1): (1, 2 objects, 4, 4) each
    g = np.zeros((2, 1, 4, 4))
    g[0, 0] = make_transform(_rz(np.pi / 2), np.array([10.0, 0.0, 0.0]))   # keyframe: at x=10, facing +y
    g[1, 0] = make_transform(_rz(0.0), np.array([8.0, 0.0, 0.0]))          # one sweep back: x=8, facing +x
    R = true_rectifications(g, np.array([0, 1]), np.eye(4))
    assert np.allclose(R[0, 0], np.eye(4))
    # the point 1 m ahead of the object at k=1 (9, 0) is 1 m ahead of it at the keyframe: (10, 1)
    p = R[0, 1] @ np.array([9.0, 0.0, 0.5, 1.0])
    assert np.allclose(p, [10.0, 1.0, 0.5, 1.0])
    # in another W the same physical motion, conjugated: R_W = inv(gW) R_global gW
    gW = transform_from_pose(np.array([100.0, -50.0, 2.0]), quat_from_yaw(0.7))
    R_w = true_rectifications(g, np.array([0, 1]), gW)
    assert np.allclose(R_w[0, 1], np.linalg.inv(gW) @ R[0, 1] @ gW)


def test_classify_motion_by_hand() -> None:
    t = 5
    v = np.zeros((t, 5, 3))
    w = np.zeros((t, 5))
    v[:, 1] = [3.0, 0.0, 0.0]                            # constant velocity
    v[:, 2, 0] = np.linspace(3.0, 4.0, t)                # accelerating
    v[:, 3] = [3.0, 0.0, 0.0]
    w[:, 3] = 0.2                                        # turning
    v[:, 4, 1] = 0.5 * 1e-3                              # slower than the tolerance: static
    assert classify_motion(v, w).tolist() == [Motion.STATIC, Motion.CONSTANT_VELOCITY, Motion.ACCELERATING,
                                              Motion.TURNING, Motion.STATIC]


def test_hist_percentile_matches_numpy() -> None:
    rng = np.random.default_rng(0)
    err = 10 ** rng.uniform(-6, 1, size=20000)
    hist = np.bincount(hist_bin(err), minlength=N_HIST_BINS)
    for q in (50.0, 95.0, 99.0):
        assert hist_percentile(hist, q) == pytest.approx(np.percentile(err, q), rel=0.012)
    zeros = np.bincount(hist_bin(np.zeros(10)), minlength=N_HIST_BINS)
    assert hist_percentile(zeros, 95.0) == HIST_MIN_M           # an upper bound below the histogram
    assert math.isnan(hist_percentile(np.zeros(N_HIST_BINS), 95.0))


def test_foreground_precision_and_recall_by_hand() -> None:
    """Points by GT class (row) and true class (column): precision per GT class, recall per true class."""
    car, ped, bg = DETECTION_CLASSES.index("car"), DETECTION_CLASSES.index("pedestrian"), BACKGROUND_CLASS
    other = class_code("ignore", "animal")
    assert CLASS_NAMES[bg] == "background" and CLASS_NAMES[other] == "ignore (animal)"
    sample = type("S", (), {})()
    sample.instance_class = ["car", "pedestrian"]
    sample.instance_category = ["vehicle.car", "human.pedestrian.adult"]
    #                           car points      ground under the car   pedestrian  missed car  an animal (ignore)
    sample.instance = np.array([0, 0, 0, 0, 0, 0, 0, 0, 1, 1, -1, -1, 1])
    truth = type("T", (), {})()
    truth.class_code = np.array([car, car, car, car, car, car, bg, bg, ped, ped, car, car, other])
    m = fg_matrix(sample, truth)
    assert m.shape == (len(CLASS_NAMES),) * 2 and m.sum() == 13
    assert m[car, car] == 6 and m[car, bg] == 2 and m[ped, ped] == 2 and m[ped, other] == 1 and m[bg, car] == 2
    res = dataclasses.replace(AuditAccumulator().result(), fg_matrix=m)
    f_car, f_ped, f_all = res.foreground([car]), res.foreground([ped]), res.foreground()
    assert (f_car.gt_fg, f_car.true_pos, f_car.false_ground, f_car.true_fg, f_car.found) == (8, 6, 2, 8, 6)
    assert f_car.precision == pytest.approx(75.0) and f_car.recall == pytest.approx(75.0)
    # the animal's point in the pedestrian's box is truly foreground (an object, another instance)
    assert (f_ped.gt_fg, f_ped.true_pos, f_ped.false_ground) == (3, 3, 0)
    assert f_ped.precision == pytest.approx(100.0) and f_ped.recall == pytest.approx(100.0)
    assert (f_all.gt_fg, f_all.true_pos, f_all.true_fg, f_all.found) == (11, 9, 11, 9)
    assert [c for c, _ in res.foreground_by_class()] == ["car", "pedestrian", "ignore (animal)", "all"]
    assert math.isnan(res.foreground([DETECTION_CLASSES.index("bus")]).precision)
    assert res.to_dict()["foreground"][0] == {"class": "car", "gt_fg": 8, "true_pos": 6, "true_fg": 8, "found": 6,
                                              "false_ground": 2, "precision": 75.0, "recall": 75.0}


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory, synthetic_mini: Path) -> Path:
    return cached_build(tmp_path_factory, synthetic_mini)


@pytest.fixture(scope="module")
def linear(build: Path, synthetic_mini: Path) -> AuditResult:
    return audit_build(build, synthetic_mini)


def test_audit_numbers_are_finite_and_complete(linear: AuditResult, build: Path) -> None:
    with BuildReader(build) as r:
        n_points = sum(int(sum(r.infos(s).column("point_count").to_pylist())) for s in r.splits)
        n_samples = sum(len(r.sample_tokens(s)) for s in r.splits)
    assert linear.samples == n_samples
    assert linear.group().points == n_points                  # every point audited once
    rows = linear.by_class_motion()
    assert sum(g.points for _, _, g in rows) == n_points
    for _, _, g in rows:
        assert 0 <= g.instance_ok <= 100 and 0 <= g.segment_ok <= 100
        if g.valid:
            assert all(math.isfinite(x) for x in (g.mean_error, g.p95_error, g.max_error, g.mean_true_flow))
            assert 0 <= g.mean_error <= g.max_error and g.p95_error <= g.max_error
    # the synthetic world has every kind of motion the table reports
    s = linear.summary()
    for m in ("static", "constant_velocity", "turning", "moving objects"):
        assert s[m].valid > 0, m
    json.dumps(linear.to_dict())                               # JSON-ready


def test_foreground_counts_match_the_build(linear: AuditResult, build: Path) -> None:
    with BuildReader(build) as r:
        n_fg = sum(int((r.read(t).instance >= 0).sum()) for s in r.splits for t in r.sample_tokens(s))
    f = linear.foreground()
    assert f.gt_fg == n_fg and f.true_fg == linear.group(OBJECT_CODES).points
    assert 95 < f.precision <= 100 and 95 < f.recall <= 100
    assert sum(g.gt_fg for c, g in linear.foreground_by_class() if c != "all") == f.gt_fg
    md = linear.to_markdown()
    assert "| class | GT fg points | precision % |" in md and "| all | " in md


def test_no_margin_below_the_box_keeps_the_ground_background(tmp_path_factory: pytest.TempPathFactory,
                                                             synthetic_mini: Path, linear: AuditResult) -> None:
    """The default (no margin under the bottom face) against the old every-face margin: far fewer ground
    returns called foreground, the object points almost all kept."""
    assert linear.config["box_margin_below"] == 0.0
    old_build = cached_build(tmp_path_factory, synthetic_mini, "below-0.1",
                             config=BuildConfig(gt=GTConfig(box_margin_below=0.1)))
    old = audit_build(old_build, synthetic_mini)
    assert old.config["box_margin_below"] == 0.1
    new_f, old_f = linear.foreground(), old.foreground()
    assert new_f.true_fg == old_f.true_fg                       # the same points, another GT
    assert new_f.false_ground < 0.7 * old_f.false_ground and new_f.precision > old_f.precision
    assert new_f.recall > old_f.recall - 0.1
    assert linear.group([BACKGROUND_CLASS]).mean_error < old.group([BACKGROUND_CLASS]).mean_error  # less false flow
    assert "0.1 m (sides, top) / 0.0 m (below)" in linear.to_markdown()


def test_linear_interpolation_is_exact_for_constant_velocity(build: Path, synthetic_mini: Path,
                                                             linear: AuditResult) -> None:
    """Known answer: for a straight constant-velocity object, lerp + slerp between keyframes is the
    true pose, so on its correctly assigned points GT flow = true flow up to float32 rounding."""
    g = linear.group(DET, [Motion.CONSTANT_VELOCITY], [PolicySource.INTERPOLATED])
    assert g.valid > 1000 and g.mean_true_flow > 0.5            # they really move
    # The group's mean also holds the few object returns that range noise puts under the bottom face:
    # with no margin below (the default) membership calls them background (flow 0, the whole true flow
    # as error), so the group is checked by its 95th percentile and its share of true instances; the
    # exactness itself point by point below, on the correctly assigned points.
    assert g.p95_error < 1e-5 and g.instance_ok > 99.9
    checked = 0
    with BuildReader(build) as r:
        thr = float(r.config["gt"]["dynamic_threshold"])
        for tok in r.sample_tokens(r.splits[0]):
            s = r.read(tok)
            truth = SceneTruth.load(synthetic_mini / "synthetic_truth" / f"{s.scene}.npz")
            pt = sample_truth(s, r.info(tok), truth, thr)
            sel = ((pt.class_code < len(DETECTION_CLASSES)) & (pt.motion == Motion.CONSTANT_VELOCITY)
                   & (pt.source == PolicySource.INTERPOLATED) & pt.instance_ok & s.flow_valid)
            err = np.linalg.norm(s.flow[sel] - pt.flow[sel], axis=1)
            assert err.size == 0 or err.max() < 1e-5, (tok, err.max())
            checked += int(sel.sum())
    assert checked > 1000


def test_zero_gt_scores_the_whole_true_flow(build: Path, synthetic_mini: Path) -> None:
    """A GT of zeros everywhere: each group's error is exactly its mean true displacement."""
    acc = AuditAccumulator()
    with BuildReader(build) as r:
        tok = r.sample_tokens(r.splits[0])[-1]
        s = r.read(tok)
        truth = SceneTruth.load(synthetic_mini / "synthetic_truth" / f"{s.scene}.npz")
        pt = sample_truth(s, r.info(tok), truth, 0.5)
    zero = s.replace(flow=np.zeros_like(s.flow), flow_valid=np.ones_like(s.flow_valid))
    acc.add(zero, pt)
    res = acc.result()
    for _, _, g in res.by_class_motion():
        assert g.valid == g.points
        assert g.mean_error == pytest.approx(g.mean_true_flow, rel=1e-9, abs=1e-12)
    assert res.group().max_error == pytest.approx(np.linalg.norm(pt.flow, axis=1).max(), rel=1e-12)
    assert res.group(motions=[Motion.WORLD]).max_error == 0.0   # ground and structures do not move


def test_interpolators_side_by_side(build: Path, synthetic_mini: Path, linear: AuditResult, tmp_path: Path) -> None:
    res = audit_interpolators(build, synthetic_mini, ["linear", "cubic"], workdir=tmp_path)
    assert list(res) == ["linear", "cubic"]
    assert [r.config["interp"] for r in res.values()] == ["linear", "cubic"]
    assert np.array_equal(res["linear"].stats, linear.stats)    # the build itself, not a rebuild
    assert res["cubic"].group().points == linear.group().points  # the same points, another GT
    assert list(tmp_path.iterdir()) == []                       # the temporary rebuild is gone
    # cubic Hermite reproduces constant acceleration: better than the chord on accelerating objects
    lin = res["linear"].group(DET, [Motion.ACCELERATING], [PolicySource.INTERPOLATED])
    cub = res["cubic"].group(DET, [Motion.ACCELERATING], [PolicySource.INTERPOLATED])
    assert lin.valid > 0 and cub.mean_error < lin.mean_error


def test_audit_needs_a_synthetic_dataroot(build: Path, tmp_path: Path) -> None:
    with pytest.raises(FlowGTError, match="make-synthetic"):
        audit_build(build, tmp_path)


def test_cli_prints_and_saves(build: Path, synthetic_mini: Path, tmp_path: Path) -> None:
    from cli.flowgt import app

    res = CliRunner().invoke(app, ["audit", "--dataroot", str(synthetic_mini), "--build", str(build),
                                   "--save", str(tmp_path / "audit")])
    assert res.exit_code == 0, res.output
    # the summary is printed; the full tables (by class and motion, by box source) go to the files
    assert "| constant_velocity |" in res.output and "| vanished |" not in res.output
    assert len(res.output.splitlines()) < 30
    doc = json.loads((tmp_path / "audit" / "audit.json").read_text())
    assert set(doc) == {"linear"} and doc["linear"]["summary"]["all points"]["points"] > 0
    md = (tmp_path / "audit" / "audit.md").read_text()
    assert "GT audit" in md and "| vanished |" in md and str(tmp_path / "audit" / "audit.md") in res.output
