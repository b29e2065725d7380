"""Objects without a detection class (class ``ignore``): scene-flow GT like any object, no detection target.

Hand cases go through the real planning code (:func:`nusc_flowgt.plan.make_scene_plan` on a tiny table
set shaped like the devkit's) and the real GT code, with answers computed here: a scene with the ego
standing still at the origin (so ``W`` is the global frame), keyframes 0.5 s apart and sweeps at 20 Hz.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from nusc_flowgt.constants import (CATEGORY_TO_DETECTION, DETECTION_CLASSES, IGNORE_CATEGORIES, IGNORE_CLASS,
                                   Segment, detection_class)
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.gt import GTConfig, compute_sample_gt
from nusc_flowgt.plan import make_scene_plan

from _gtdb_samples import Obj, make_sample

T0 = 1_500_000_000_000_000          # us, first sweep
SWEEP_US = 50_000                    # 20 Hz
NSWEEPS = 10
LAGS = np.arange(NSWEEPS) * SWEEP_US * 1e-6   # time lag of sweep k of the second keyframe's window, s


# ---------------------------------------------------------------- a tiny devkit-shaped table set


class _Tables:
    """The few devkit calls :func:`make_scene_plan` makes (``get``, ``box_velocity``), over dicts."""

    def __init__(self, tables: dict[str, dict[str, dict[str, Any]]]) -> None:
        self.tables = tables

    def get(self, table: str, token: str) -> dict[str, Any]:
        return self.tables[table][token]

    def box_velocity(self, token: str) -> tuple[float, float, float]:  # pragma: no cover - never needed here
        raise AssertionError("every annotation's neighbours are in the scene")


#: category -> (center at the first keyframe, velocity m/s along x, size w, l, h)
OBJECTS: dict[str, tuple[tuple[float, float, float], float, tuple[float, float, float]]] = {
    "vehicle.emergency.ambulance": ((10.0, 5.0, 1.2), 15.0, (2.35, 6.40, 2.75)),
    "human.pedestrian.stroller": ((5.0, -8.0, 0.55), 1.4, (0.62, 0.98, 1.10)),
    "static_object.bicycle_rack": ((-6.0, 3.0, 0.5), 0.0, (1.10, 3.60, 1.05)),
    "vehicle.car": ((-15.0, -10.0, 0.8), 0.0, (1.95, 4.62, 1.73)),
}


def _scene_tables() -> tuple[_Tables, dict[str, Any]]:
    """One scene: 11 LIDAR_TOP sweeps (keyframes at sweeps 0 and 10), identity ego pose and calibration,
    and the objects of :data:`OBJECTS` annotated at both keyframes (yaw 0, straight along x)."""
    t: dict[str, dict[str, dict[str, Any]]] = {k: {} for k in (
        "sample", "sample_data", "ego_pose", "calibrated_sensor", "log", "sample_annotation", "instance",
        "category", "attribute", "visibility")}
    t["calibrated_sensor"]["cal"] = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    t["log"]["log"] = {"location": "boston-seaport"}
    t["visibility"]["4"] = {"level": "v80-100"}
    for i in range(11):
        tok = f"sd{i}"
        t["ego_pose"][tok] = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
        t["sample_data"][tok] = {"token": tok, "timestamp": T0 + i * SWEEP_US, "prev": f"sd{i - 1}" if i else "",
                                 "next": f"sd{i + 1}" if i < 10 else "", "ego_pose_token": tok,
                                 "calibrated_sensor_token": "cal", "is_key_frame": i in (0, 10),
                                 "filename": f"sweeps/LIDAR_TOP/{tok}.pcd.bin"}
    keys = ("s0", "s1")
    for j, (cat, (c0, v, size)) in enumerate(OBJECTS.items()):
        t["category"][f"cat{j}"] = {"name": cat}
        t["instance"][f"inst{j}"] = {"category_token": f"cat{j}"}
        for k, s in enumerate(keys):
            t["sample_annotation"][f"a{j}{s}"] = {
                "token": f"a{j}{s}", "instance_token": f"inst{j}", "sample_token": s,
                "translation": [c0[0] + v * 0.5 * k, c0[1], c0[2]], "rotation": [1.0, 0.0, 0.0, 0.0],
                "size": list(size), "prev": f"a{j}s0" if k else "", "next": "" if k else f"a{j}s1",
                "attribute_tokens": [], "visibility_token": "4", "num_lidar_pts": 30, "num_radar_pts": 0}
    for k, s in enumerate(keys):
        t["sample"][s] = {"token": s, "timestamp": T0 + 10 * k * SWEEP_US, "data": {"LIDAR_TOP": f"sd{10 * k}"},
                          "anns": [f"a{j}{s}" for j in range(len(OBJECTS))], "prev": "s0" if k else "",
                          "next": "" if k else "s1"}
    scene = {"token": "scene", "name": "scene-0103", "first_sample_token": "s0", "log_token": "log"}
    return _Tables(t), scene


def _center_at(cat: str, lag: float) -> np.ndarray:
    """The object's true center at ``lag`` s before the second keyframe (constant velocity along x)."""
    c0, v, _ = OBJECTS[cat]
    return np.array([c0[0] + v * (0.5 - lag), c0[1], c0[2]])


@pytest.fixture(scope="module")
def hand_gt() -> tuple[Any, Any, dict[str, int], np.ndarray, np.ndarray]:
    """Plan of the scene, the GT of its second keyframe for 5 points per object and sweep (the center
    and 4 points 0.2 m inside the box), and the category -> instance index, per-point category index
    and sweep index."""
    nusc, scene = _scene_tables()
    plan = make_scene_plan(nusc, scene, "mini_val", NSWEEPS)    # type: ignore[arg-type]
    sample = plan.samples[1]
    offsets = np.array([[0.0, 0.0, 0.0], [0.2, 0.2, 0.0], [-0.2, -0.2, 0.1], [0.2, -0.2, -0.1], [-0.2, 0.2, 0.0]])
    pts, sweep, cat_of = [], [], []
    for j, cat in enumerate(OBJECTS):
        for k in range(NSWEEPS):
            pts.append(_center_at(cat, LAGS[k]) + offsets)
            sweep += [k] * len(offsets)
            cat_of += [j] * len(offsets)
    inst = sample.instances
    gt = compute_sample_gt(np.concatenate(pts), np.array(sweep, np.uint8), plan.sweep_times_of(sample),
                           plan.global_T_W(sample), [plan.tracks[i] for i in inst], sample.annotated, NSWEEPS,
                           GTConfig())
    index = {plan.instance_category[int(i)]: n for n, i in enumerate(inst)}
    return plan, gt, index, np.array(cat_of), np.array(sweep)


def test_the_plan_keeps_every_category_with_class_ignore_where_it_has_no_detection_class(hand_gt: Any) -> None:
    plan = hand_gt[0]
    assert plan.instance_category == list(OBJECTS)
    assert plan.instance_class == ["ignore", "ignore", "ignore", "car"]
    assert [len(s.ann_tokens) for s in plan.samples] == [4, 4]


def test_fast_ambulance_is_dynamic_and_its_flow_is_its_motion(hand_gt: Any) -> None:
    """15 m/s along x: displacement 15 * 0.45 = 6.75 m over the window; a point of sweep k moves by
    15 * 0.05 k m along x to the keyframe (a translation: every point of the box alike)."""
    _, gt, index, cat_of, sweep = hand_gt
    i = index["vehicle.emergency.ambulance"]
    sel = cat_of == list(OBJECTS).index("vehicle.emergency.ambulance")
    assert gt.dynamic[i] and gt.displacement[i] == pytest.approx(6.75, abs=1e-9)
    assert np.all(gt.instance[sel] == i) and np.all(gt.segment[sel] == Segment.DYNAMIC_FG)
    assert np.all(gt.flow_valid[sel])
    expected = np.zeros((int(sel.sum()), 3))
    expected[:, 0] = 15.0 * 0.05 * sweep[sel]
    np.testing.assert_allclose(gt.flow[sel], expected, atol=1e-5)
    assert gt.flow[sel][sweep[sel] == 9][0, 0] == pytest.approx(6.75, abs=1e-5)


def test_stroller_is_dynamic_at_its_walking_speed(hand_gt: Any) -> None:
    """1.4 m/s: 0.63 m over the 0.45 s window (above the 0.5 m threshold); flow 1.4 * lag along x."""
    _, gt, index, cat_of, sweep = hand_gt
    i = index["human.pedestrian.stroller"]
    sel = cat_of == list(OBJECTS).index("human.pedestrian.stroller")
    assert gt.dynamic[i] and gt.displacement[i] == pytest.approx(0.63, abs=1e-9)
    assert np.all(gt.instance[sel] == i) and np.all(gt.segment[sel] == Segment.DYNAMIC_FG)
    np.testing.assert_allclose(gt.flow[sel][:, 0], 1.4 * LAGS[sweep[sel]], atol=1e-6)
    np.testing.assert_allclose(gt.flow[sel][:, 1:], 0.0, atol=1e-6)


def test_bicycle_rack_is_static_foreground_with_zero_flow(hand_gt: Any) -> None:
    _, gt, index, cat_of, _ = hand_gt
    i = index["static_object.bicycle_rack"]
    sel = cat_of == list(OBJECTS).index("static_object.bicycle_rack")
    assert not gt.dynamic[i] and gt.displacement[i] == 0.0
    assert np.all(gt.instance[sel] == i) and np.all(gt.segment[sel] == Segment.STATIC_FG)
    assert np.all(gt.flow_valid[sel]) and np.abs(gt.flow[sel]).max() < 1e-6


def test_category_mapping_is_the_devkits() -> None:
    """The devkit's DetectionEval loads its GT with this mapping and drops categories without a class:
    ``ignore`` objects are never in its GT."""
    from nuscenes.eval.detection.utils import category_to_detection_name

    from nusc_flowgt.synthetic.catalog import CATEGORIES

    for name, _ in CATEGORIES:
        assert CATEGORY_TO_DETECTION.get(name) == category_to_detection_name(name), name
        assert detection_class(name) == (category_to_detection_name(name) or IGNORE_CLASS)
    assert set(IGNORE_CATEGORIES) == {n for n, _ in CATEGORIES if category_to_detection_name(n) is None}
    assert len(IGNORE_CATEGORIES) == 9 and detection_class("vehicle.emergency.police") == "ignore"


# ---------------------------------------------------------------- detection skips it


def _mixed_sample() -> Any:
    """A car at (10.2, 0.2) and an ambulance (class ignore) at (-10, 5), both moving; a stroller at (0, -12)."""
    s = make_sample([Obj((10.2, 0.2, -0.8), velocity=(5.0, 0.0), token="car"),
                     Obj((-10.0, 5.0, -0.5), size=(2.35, 6.4, 2.75), velocity=(15.0, 0.0), cls="ignore",
                         token="amb"),
                     Obj((0.0, -12.0, -1.0), size=(0.62, 0.98, 1.1), velocity=(0.0, 1.4), cls="ignore",
                         token="stroller")])
    return s.replace(instance_category=["vehicle.car", "vehicle.emergency.ambulance", "human.pedestrian.stroller"])


def test_ignore_instances_get_no_heatmap_target() -> None:
    from flowdet.data import NO_CLASS, class_indices, collate
    from flowdet.model.center_head import build_center_targets
    from flowdet.model.pillars import BEVGrid

    batch = collate([_mixed_sample()])
    assert batch.inst_class.tolist() == [DETECTION_CLASSES.index("car"), NO_CLASS, NO_CLASS]
    grid = BEVGrid(-25.6, -25.6, -5.0, 25.6, 25.6, 3.0, 0.8, 0.8, 64, 64)
    every_class = [list(range(len(DETECTION_CLASSES)))]
    tg = build_center_targets(batch.boxes, batch.velocity, batch.inst_class, batch.inst_batch, batch.inst_annotated,
                              grid, every_class, 1, 0.1, 2)[0]
    # the car only: cell (x, y) = ((10.2 + 25.6) / 0.8, (0.2 + 25.6) / 0.8) = (44.75, 32.25) -> (44, 32)
    assert tg.index.tolist() == [32 * 64 + 44]
    assert int((tg.heatmap == 1).sum()) == 1
    # around the ambulance's cell ((-10 + 25.6) / 0.8, (5 + 25.6) / 0.8) = (19.5, 38.25) the heatmap is 0
    iu, iv = 19, 38
    assert float(tg.heatmap[0, :, iv - 3:iv + 4, iu - 3:iu + 4].max()) == 0.0
    # the same boxes called cars would be targets: it is the class that keeps them out
    as_cars = torch.zeros_like(batch.inst_class)
    assert build_center_targets(batch.boxes, batch.velocity, as_cars, batch.inst_batch, batch.inst_annotated,
                                grid, every_class, 1, 0.1, 2)[0].index.numel() == 3
    with pytest.raises(ValueError, match="unknown class 'tram'"):
        class_indices(["car", "tram"])


def test_ignore_points_keep_their_flow_in_the_batch() -> None:
    """The flow losses read batch.segment / flow / flow_valid per point: the ignore objects' points are there
    with their GT (15 m/s and 1.4 m/s over each point's lag)."""
    from flowdet.data import collate

    s = _mixed_sample()
    b = collate([s])
    amb = (b.instance == 1).numpy()
    assert amb.sum() == 200 and np.all(b.segment.numpy()[amb] == Segment.DYNAMIC_FG) and bool(b.flow_valid[amb].all())
    np.testing.assert_allclose(b.flow.numpy()[amb][:, 0], 15.0 * b.points.numpy()[amb][:, 4], atol=1e-5)
    stroller = (b.instance == 2).numpy()
    np.testing.assert_allclose(b.flow.numpy()[stroller][:, 1], 1.4 * b.points.numpy()[stroller][:, 4], atol=1e-5)


def test_ignore_instances_are_not_in_the_evaluated_gt_boxes() -> None:
    from flowdet.config import FlowDetConfig
    from flowdet.evaluate import gt_boxes_for_eval

    boxes, classes = gt_boxes_for_eval(FlowDetConfig(), _mixed_sample())
    assert classes == ["car"]
    np.testing.assert_allclose(boxes, [[10.2, 0.2, -0.8, 2.0, 4.5, 1.6, 0.0]], atol=1e-9)   # the GT box, float rounding


def test_ignore_objects_are_not_gt_database_entries() -> None:
    from nusc_flowgt.gtdb.entries import extract_entries

    e = extract_entries(_mixed_sample())
    assert e.class_name.tolist() == ["car"] and e.category.tolist() == ["vehicle.car"]


def test_flow_metrics_give_ignore_points_their_own_group_out_of_the_means() -> None:
    """Car points: epe 0.1 at |o| 0.5 (normalized 0.2); ignore points: epe 0.4 at |o| 0.5 (0.8), same speed
    bucket (5 m/s). The ignore row shows 0.8; the headline mean over groups stays the car's 0.2."""
    from nusc_flowgt.metrics import ClassGroup, FlowAccumulator, point_class_group

    group = point_class_group(np.array([0, 0, 1, 1, -1]), ["car", "ignore"])
    assert group.tolist() == [ClassGroup.CAR, ClassGroup.CAR, ClassGroup.NO_DETECTION_CLASS,
                              ClassGroup.NO_DETECTION_CLASS, ClassGroup.BACKGROUND]
    gt = np.array([[0.5, 0, 0], [0.5, 0, 0], [0.5, 0, 0], [0.5, 0, 0], [0, 0, 0]])
    pred = gt + np.array([[0.1, 0, 0], [0.0, 0.1, 0], [0.4, 0, 0], [0, -0.4, 0], [0, 0, 0]])
    acc = FlowAccumulator()
    seg = np.array([2, 2, 2, 2, 0])
    acc.add(pred, gt, np.ones(5, bool), seg, speed=np.array([5.0, 5.0, 5.0, 5.0, 0.0]), class_group=group)
    b = acc.result().bucketed
    assert b is not None and b.groups[-1] == "NO_DETECTION_CLASS"
    assert b.dynamic_norm_epe[-1] == pytest.approx(0.8) and b.dynamic_norm_epe[1] == pytest.approx(0.2)
    assert b.mean_dynamic_norm_epe == pytest.approx(0.2)
    assert acc.result().by_segment[Segment.DYNAMIC_FG].epe == pytest.approx(0.25)   # every point counts


# ---------------------------------------------------------------- schema


def test_a_build_of_an_older_schema_is_refused_with_what_to_do(tmp_path: Path) -> None:
    from nusc_flowgt.io import BuildReader
    from nusc_flowgt.schema import SCHEMA_VERSION, validate_build

    assert SCHEMA_VERSION == "3"
    (tmp_path / "manifest.json").write_text(json.dumps({
        "format": "flowgt-build", "schema_version": "2", "software": {"nusc_flowgt": "0.1.0"},
        "dataset": {"version": "v1.0-mini", "dataroot_name": "nuscenes"}}))
    with pytest.raises(FlowGTError) as err:
        BuildReader(tmp_path)
    msg = str(err.value)
    assert "schema version '2', this nusc_flowgt reads '3'" in msg
    assert f"flowgt build-infos --dataroot <path of nuscenes> --version v1.0-mini --out {tmp_path} --overwrite" in msg
    assert "'ignore'" in msg and "category" in msg and "(0.1.0)" in msg
    assert any("schema_version '2'" in p and "--overwrite" in p for p in validate_build(tmp_path))


def test_over_an_older_build_a_new_one_needs_overwrite(tmp_path: Path) -> None:
    """Its shards hold other instances: never resumed or silently redone, replaced with --overwrite."""
    from nusc_flowgt.build import BuildConfig
    from nusc_flowgt.build.journal import _check_out, _identity

    now = _identity(BuildConfig(), "v1.0-mini", ["mini_val"])
    (tmp_path / "manifest.json").write_text(json.dumps({
        "schema_version": "2", "config": now["config"], "dataset": {"version": "v1.0-mini"}, "splits": ["mini_val"]}))
    with pytest.raises(FlowGTError, match=r"schema version: '2' there, '3' now\): pass --overwrite"):
        _check_out(tmp_path, now)
    assert _check_out(tmp_path, now, overwrite=True) is True


def test_the_schema_files_describe_the_category_column() -> None:
    from nusc_flowgt.schema import infos_arrow_schema, load_schema

    names = infos_arrow_schema().names
    assert names.index("category") == names.index("gt_names") + 1
    assert str(infos_arrow_schema().field("category").type) == "list<item: string>"
    gtdb = [c["name"] for c in load_schema("gtdb")["columns"]]
    assert gtdb.index("category") == gtdb.index("class_name") + 1


# ---------------------------------------------------------------- the synthetic world and a build of it


def test_the_world_adds_them_from_their_own_stream() -> None:
    """The same seed gives the same world; with the extra stream every other object, the world pose and
    the description are unchanged and the new objects come last."""
    from nusc_flowgt.synthetic.world import (ANIMAL_SPEED, EMERGENCY_SPEED, STROLLER_SPEED, generate_world,
                                             object_states)

    kf = np.arange(0.0, 20.0, 0.5)
    base = generate_world(np.random.default_rng(2), 20.0, kf, (300.0, 400.0))
    a = generate_world(np.random.default_rng(2), 20.0, kf, (300.0, 400.0), rng_ignore=np.random.default_rng(7))
    b = generate_world(np.random.default_rng(2), 20.0, kf, (300.0, 400.0), rng_ignore=np.random.default_rng(7))
    assert a.agents == b.agents and a.world_xy == b.world_xy                 # deterministic by seed
    assert np.array_equal(a.static_boxes, base.static_boxes)
    n = len(base.agents)
    assert a.agents[:n] == base.agents and a.world_yaw == base.world_yaw and a.description == base.description
    extra = a.agents[n:]
    cats = [ag.category for ag in extra]
    assert cats == ["vehicle.emergency.ambulance", "human.pedestrian.stroller", "animal", "static_object.bicycle_rack"]
    speed = object_states(a, np.arange(0.0, 20.0, 0.1)).speed[:, n:]
    assert EMERGENCY_SPEED[0] <= speed[:, 0].min() and speed[:, 0].max() <= EMERGENCY_SPEED[1]
    assert STROLLER_SPEED[0] <= speed[:, 1].min() and speed[:, 1].max() <= STROLLER_SPEED[1]
    assert ANIMAL_SPEED[0] <= speed[:, 2].min() and speed[:, 2].max() <= ANIMAL_SPEED[1]
    assert speed[:, 3].max() == 0.0


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory, synthetic_mini: Path) -> Path:
    from _build_support import cached_build

    return cached_build(tmp_path_factory, synthetic_mini)


def test_a_synthetic_build_gives_their_points_instances_and_flows(build: Path) -> None:
    from nusc_flowgt.io import BuildReader
    from nusc_flowgt.schema import validate_build

    seen: dict[str, int] = {}
    moving = 0
    with BuildReader(build) as r:
        for split in r.splits:
            for tok in r.sample_tokens(split):
                s = r.read(tok)
                assert [detection_class(c) for c in s.instance_category] == s.instance_class
                for i, (cls, cat) in enumerate(zip(s.instance_class, s.instance_category)):
                    if cls != IGNORE_CLASS or not s.instance_annotated[i]:
                        continue
                    pts = s.instance == i
                    seen[cat] = seen.get(cat, 0) + int(pts.sum())
                    want = Segment.DYNAMIC_FG if s.instance_dynamic[i] else Segment.STATIC_FG
                    assert np.all(s.segment[pts] == want)
                    if s.instance_dynamic[i]:
                        past = pts & (s.sweep_index > 0) & s.flow_valid
                        moving += int(past.sum())
                        assert np.all(np.linalg.norm(s.flow[past], axis=1) > 0)
                    elif cat == "static_object.bicycle_rack":
                        assert np.abs(s.flow[pts]).max(initial=0.0) < 1e-6
    assert validate_build(build) == []
    assert {"human.pedestrian.stroller", "static_object.bicycle_rack"} <= set(seen), seen
    assert seen["human.pedestrian.stroller"] > 0 and seen["static_object.bicycle_rack"] > 0 and moving > 0


def test_audit_shows_them_by_category_against_the_truth(build: Path, synthetic_mini: Path) -> None:
    """A stroller walks straight at constant speed: linear interpolation is exact, so its GT flow equals
    the true flow (float32 rounding); the bicycle rack does not move: GT and true flow are 0."""
    from nusc_flowgt.audit import CLASS_NAMES, IGNORE_CODES, Motion, PolicySource, audit_build, class_code

    res = audit_build(build, synthetic_mini)
    stroller = class_code("ignore", "human.pedestrian.stroller")
    rack = class_code("ignore", "static_object.bicycle_rack")
    g = res.group([stroller], [Motion.CONSTANT_VELOCITY], [PolicySource.INTERPOLATED])
    assert g.valid > 0 and g.mean_true_flow > 0.1 and g.p95_error < 1e-5
    r = res.group([rack])
    assert r.valid > 0 and r.mean_true_flow < 1e-9 and r.max_error < 1e-5 and r.segment_ok > 99
    rows = {(c, m) for c, m, _ in res.by_class_motion()}
    assert ("ignore (human.pedestrian.stroller)", "constant_velocity") in rows
    assert ("ignore (static_object.bicycle_rack)", "static") in rows
    s = res.summary()["objects without a detection class (ignore)"]
    assert s.points == res.group(IGNORE_CODES).points > 0 and s.instance_ok > 95
    md = res.to_markdown()
    assert "| ignore (human.pedestrian.stroller) | constant_velocity |" in md
    assert CLASS_NAMES[stroller] == "ignore (human.pedestrian.stroller)"
    assert math.isfinite(s.mean_error)


def test_validate_checks_each_class_against_its_category() -> None:
    """An infos table whose ``gt_names`` disagree with ``category`` (or miss an entry) is reported."""
    import pyarrow as pa

    from nusc_flowgt.schema import _check_classes

    ok = pa.table({"token": ["s0"], "instance_count": [3],
                   "gt_names": [["car", "ignore", "pedestrian"]],
                   "category": [["vehicle.car", "animal", "human.pedestrian.adult"]]})
    assert _check_classes(ok, "infos/mini_val.parquet") == []
    wrong = pa.table({"token": ["s0", "s1"], "instance_count": [1, 2],
                      "gt_names": [["car"], ["pedestrian", "ignore"]],
                      "category": [["vehicle.car"], ["human.pedestrian.stroller", "vehicle.car"]]})
    assert _check_classes(wrong, "infos/mini_val.parquet") == [
        "infos/mini_val.parquet: sample s1: an instance of category 'human.pedestrian.stroller' has class "
        "'pedestrian', expected 'ignore'"]
    short = pa.table({"token": ["s0"], "instance_count": [2], "gt_names": [["car", "car"]],
                      "category": [["vehicle.car"]]})
    assert _check_classes(short, "x.parquet") == ["x.parquet: sample s0 has 2 instances but 2 gt_names and 1 categories"]
