"""build-infos end to end on the synthetic mini dataset: round trips, devkit references, layout."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr
import zarr.storage
from _build_support import SPLITS, VERSION, cached_build

from nusc_flowgt.build import BuildConfig, compute_sample_arrays
from nusc_flowgt.constants import CATEGORY_TO_DETECTION, BoxSource, Segment
from nusc_flowgt.io import BuildReader
from nusc_flowgt.plan import annotation_velocity, make_plans, sweep_window, vanished_instances
from nusc_flowgt.schema import infos_arrow_schema, load_schema, shard_arrays, validate_build


@pytest.fixture(scope="module")
def nusc(synthetic_mini_nusc: Any) -> Any:
    return synthetic_mini_nusc


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory, synthetic_mini: Path) -> Path:
    return cached_build(tmp_path_factory, synthetic_mini)


@pytest.fixture(scope="module")
def reader(build: Path) -> BuildReader:
    return BuildReader(build)


# ------------------------------------------------------------------ plan units (hand-made)

def test_sweep_window_walks_prev_and_never_pads() -> None:
    assert sweep_window(25, 10).tolist() == list(range(25, 15, -1))
    assert sweep_window(0, 10).tolist() == [0]          # a scene's first keyframe: one sweep
    assert sweep_window(3, 10).tolist() == [3, 2, 1, 0]  # shorter, no duplicates


def test_vanished_are_instances_of_covering_keyframes_missing_now() -> None:
    times = np.array([0, 500_000, 1_000_000, 1_500_000], np.int64)
    ann = [{0, 1, 2}, {0, 1}, {0, 3}, {3}]
    # 10 sweeps at 20 Hz before t=1.0 s reach back to 0.55 s: the keyframe at 0.5 s covers the window.
    assert vanished_instances(times, 2, 550_000, ann) == [1]
    # A window of one sweep is covered by no earlier keyframe.
    assert vanished_instances(times, 2, 1_000_000, ann) == []
    # A long window reaching 0.2 s is covered by the keyframes at 0 and 0.5 s.
    assert vanished_instances(times, 2, 200_000, ann) == [1, 2]


# ------------------------------------------------------------------ against the devkit

def _devkit_multisweep(nusc: Any, token: str, nsweeps: int) -> tuple[np.ndarray, np.ndarray]:
    """Reference points (N, 4) in W and time lags (N,) from the devkit's own multi-sweep loader."""
    from nuscenes.utils.data_classes import LidarPointCloud

    rec = nusc.get("sample", token)
    pc, times = LidarPointCloud.from_file_multisweep(nusc, rec, "LIDAR_TOP", "LIDAR_TOP", nsweeps=nsweeps,
                                                     min_distance=0.0)
    return pc.points.T, times[0]


def test_points_and_time_lags_equal_devkit_multisweep(nusc: Any, reader: BuildReader) -> None:
    """Points in W and time lags equal LidarPointCloud.from_file_multisweep (no close-point removal)."""
    tokens = reader.sample_tokens(SPLITS[0])
    for token in tokens[:3] + tokens[-2:]:
        s = reader.read(token)
        ref, lag = _devkit_multisweep(nusc, token, reader.nsweeps)
        assert s.points.shape[0] == ref.shape[0]
        np.testing.assert_allclose(s.points[:, :3], ref[:, :3], atol=2e-4)
        np.testing.assert_array_equal(s.points[:, 3], ref[:, 3])
        np.testing.assert_allclose(s.points[:, 4], lag, atol=1e-6)
        assert np.all(np.diff(s.sweep_index.astype(int)) >= 0)


def test_first_sample_of_a_scene_has_one_sweep_and_no_duplicates(nusc: Any, reader: BuildReader) -> None:
    from nuscenes.utils.data_classes import LidarPointCloud

    table = reader.infos(SPLITS[0]).to_pydict()
    firsts = [i for i, k in enumerate(table["index_in_scene"]) if k == 0]
    assert len(firsts) == len(set(table["scene_name"]))
    for i in firsts:
        s = reader.read(table["token"][i])
        assert s.num_sweeps == 1 and set(np.unique(s.sweep_index)) == {0}
        sd = nusc.get("sample_data", nusc.get("sample", s.token)["data"]["LIDAR_TOP"])
        raw = LidarPointCloud.from_file(str(Path(nusc.dataroot) / sd["filename"])).points.T
        assert s.points.shape[0] == raw.shape[0]
        assert np.unique(s.points[:, :3], axis=0).shape[0] == np.unique(raw[:, :3], axis=0).shape[0]
        assert not s.motion_valid[:, 1:].any() and np.all(s.box_source[:, 1:] == BoxSource.NONE)


def test_poses_instances_and_annotations_equal_devkit(nusc: Any, reader: BuildReader) -> None:
    from pyquaternion import Quaternion

    for token in reader.sample_tokens(SPLITS[0]):
        s = reader.read(token)
        rec = nusc.get("sample", token)
        sd = nusc.get("sample_data", rec["data"]["LIDAR_TOP"])
        ego = nusc.get("ego_pose", sd["ego_pose_token"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        g_T_e = np.eye(4)
        g_T_e[:3, :3] = Quaternion(ego["rotation"]).rotation_matrix
        g_T_e[:3, 3] = ego["translation"]
        e_T_l = np.eye(4)
        e_T_l[:3, :3] = Quaternion(cs["rotation"]).rotation_matrix
        e_T_l[:3, 3] = cs["translation"]
        np.testing.assert_allclose(s.global_T_W, g_T_e @ e_T_l, atol=1e-9)

        anns = [nusc.get("sample_annotation", a) for a in rec["anns"]]     # every category is an instance
        a = len(anns)
        assert s.instance_annotated.tolist() == [True] * a + [False] * (len(s.instance_tokens) - a)
        assert s.instance_tokens[:a] == [x["instance_token"] for x in anns]
        assert s.instance_category[:a] == [x["category_name"] for x in anns]
        assert s.instance_class[:a] == [CATEGORY_TO_DETECTION.get(x["category_name"], "ignore") for x in anns]
        assert s.num_lidar_pts[:a].tolist() == [x["num_lidar_pts"] for x in anns]
        for i, x in enumerate(anns):
            # velocity: devkit box_velocity rotated (never translated) into W
            v_g = nusc.box_velocity(x["token"])
            v_w = s.global_T_W[:3, :3].T @ v_g
            np.testing.assert_allclose(s.velocity[i], v_w, atol=1e-4, equal_nan=True)
            # keyframe box: the annotation moved into W
            c_w = np.linalg.inv(s.global_T_W) @ np.r_[x["translation"], 1.0]
            np.testing.assert_allclose(s.boxes[i, :3], c_w[:3], atol=1e-6)
            np.testing.assert_allclose(s.boxes[i, 3:6], x["size"], atol=1e-9)
            assert s.attribute[i] == (nusc.get("attribute", x["attribute_tokens"][0])["name"]
                                      if x["attribute_tokens"] else "")
        assert np.all(np.isnan(s.velocity[a:]))


def test_vanished_instances_keep_their_points_invalid(reader: BuildReader) -> None:
    """Instances annotated at the previous keyframe but not now: points kept, foreground, flow invalid."""
    found = 0
    for split in reader.splits:
        for token in reader.sample_tokens(split):
            s = reader.read(token)
            for m in np.nonzero(~s.instance_annotated)[0]:
                assert not s.motion_valid[m].any()
                pts = s.instance == m
                found += int(pts.sum())
                assert np.all(s.segment[pts] != Segment.BACKGROUND)
                assert not s.flow_valid[pts].any()
                assert np.all(s.flow[pts] == 0)
    if found == 0:
        pytest.skip("the synthetic mini_val has no points of a vanished instance")


# ------------------------------------------------------------------ round trip of the writer

def test_reader_returns_exactly_what_was_computed(nusc: Any, synthetic_mini: Path, reader: BuildReader) -> None:
    config = BuildConfig.from_dict(reader.manifest["config"])
    plans = make_plans(nusc, config.nsweeps, list(SPLITS))
    checked = 0
    for plan in plans:
        for sample in plan.samples[:3]:
            arrs = compute_sample_arrays(synthetic_mini, plan, sample, config)
            s = reader.read(sample.token)
            np.testing.assert_array_equal(s.points[:, :3], arrs.points["xyz"])
            np.testing.assert_array_equal(s.points[:, 3], arrs.points["intensity"])
            np.testing.assert_array_equal(s.sweep_index, arrs.points["sweep_index"])
            np.testing.assert_array_equal(s.instance, arrs.points["instance"].astype(np.int32))
            np.testing.assert_array_equal(s.segment, arrs.points["segment"])
            np.testing.assert_array_equal(s.flow, arrs.points["flow"])
            np.testing.assert_array_equal(s.flow_valid, arrs.points["flow_valid"])
            for name, got in (("motions", s.motions), ("motion_valid", s.motion_valid), ("boxes", s.boxes),
                              ("boxes_sweep", s.boxes_sweep), ("box_source", s.box_source),
                              ("dynamic", s.instance_dynamic), ("annotated", s.instance_annotated)):
                np.testing.assert_array_equal(got, arrs.instances[name], err_msg=name)
            assert s.instance.dtype == np.int32 and s.instance.min() >= -1
            assert s.instance.max() < len(s.instance_tokens)
            checked += 1
    assert checked >= 4


def test_raw_files_readable_without_our_code(build: Path, reader: BuildReader) -> None:
    """pyarrow alone reads the infos, zarr alone opens a shard; both agree with BuildReader."""
    table = pq.read_table(build / "infos" / f"{SPLITS[0]}.parquet")
    row = table.slice(1, 1).to_pylist()[0]
    store = zarr.storage.ZipStore(build / row["shard"], mode="r")
    g = zarr.open_group(store, mode="r")
    sl = slice(row["point_offset"], row["point_offset"] + row["point_count"])
    s = reader.read(row["token"])
    np.testing.assert_array_equal(g["xyz"][sl], s.points[:, :3])
    np.testing.assert_array_equal(g["flow"][sl], s.flow)
    lag = g["sweep_time_lag"][row["shard_sample_index"]]
    np.testing.assert_array_equal(lag[g["sweep_index"][sl]], s.points[:, 4])
    assert g.attrs["sample_tokens"][row["shard_sample_index"]] == row["token"]
    np.testing.assert_allclose(np.array(row["W_T_sweep"]).reshape(-1, 4, 4)[0], np.eye(4), atol=1e-9)
    assert sum(row["sweep_num_points"]) == row["point_count"]
    store.close()


# ------------------------------------------------------------------ layout, schema, manifest

def test_build_validates_and_matches_schema(build: Path) -> None:
    assert validate_build(build) == []
    for split in SPLITS:
        sch = pq.read_schema(build / "infos" / f"{split}.parquet")
        assert sch.names == [c["name"] for c in load_schema("infos")["columns"]]
        assert sch.remove_metadata().equals(infos_arrow_schema().remove_metadata())
    g = zarr.open_group(zarr.storage.ZipStore(next((build / "shards").glob("*.zarr.zip")), mode="r"), mode="r")
    for spec in shard_arrays():
        assert np.dtype(g[spec["name"]].dtype) == np.dtype(spec["dtype"]), spec["name"]
    assert {p.name for p in build.iterdir()} - {"gtdb"} == {"infos", "manifest.json", "shards"}  # no leftovers


def test_manifest_records_config_counts_and_checksums(build: Path, reader: BuildReader) -> None:
    m = json.loads((build / "manifest.json").read_text())
    assert m["config"] == BuildConfig().to_dict()
    assert m["dataset"] == {"version": VERSION, "dataroot_name": m["dataset"]["dataroot_name"]}
    assert "/" not in m["dataset"]["dataroot_name"]
    rows = sum(reader.infos(s).num_rows for s in reader.splits)
    points = sum(sum(reader.infos(s).column("point_count").to_pylist()) for s in reader.splits)
    assert m["counts"]["samples"] == rows and m["counts"]["points"] == points
    assert m["counts"]["scenes"] == len(list((build / "shards").glob("*.zarr.zip")))
    assert m["counts"]["input_bytes"] > 0 and m["counts"]["shard_bytes"] > 0
    assert {e["path"] for e in m["shards"]} == {f"shards/{p.name}" for p in (build / "shards").iterdir()}
    assert all(len(e["xxh3_128"]) == 32 for e in m["shards"] + m["infos"])


def _strings(obj: Any) -> list[str]:
    if isinstance(obj, str):
        return [obj]
    if isinstance(obj, dict):
        return [s for k, v in obj.items() for s in _strings(k) + _strings(v)]
    if isinstance(obj, (list, tuple)):
        return [s for v in obj for s in _strings(v)]
    return []


def test_no_absolute_paths_anywhere_in_the_build(build: Path, synthetic_mini: Path) -> None:
    roots = {str(build), str(build.resolve()), str(synthetic_mini), str(synthetic_mini.resolve()), str(Path.home())}
    strings: list[str] = []
    for f in sorted(build.rglob("*")):
        if not f.is_file():
            continue
        raw = f.read_bytes()
        for r in roots:
            assert r.encode() not in raw, f"{f.name} contains {r}"
        if f.suffix == ".parquet":
            strings += _strings(pq.read_table(f).to_pylist())
        elif f.name.endswith(".zarr.zip"):
            g = zarr.open_group(zarr.storage.ZipStore(f, mode="r"), mode="r")
            strings += _strings(dict(g.attrs))
        else:
            strings += _strings(json.loads(raw))
    assert strings
    bad = [s for s in strings if s.startswith("/") or any(r in s for r in roots)]
    assert bad == []


def test_plan_velocities_equal_the_devkits_box_velocity_bit_for_bit(nusc: Any) -> None:
    # The plan computes velocities from the annotations it fetched (no devkit call per annotation);
    # the values must be the devkit's own, NaN where the devkit gives NaN.
    plans = make_plans(nusc, 10)
    checked = nan = 0
    for plan in plans:
        for s in plan.samples:
            for tok, v in zip(s.ann_tokens, s.velocity_global):
                want = nusc.box_velocity(tok)
                assert np.array_equal(v, want, equal_nan=True), tok
                checked += 1
                nan += int(np.isnan(want).any())
    assert checked > 500 and 0 < nan < checked
    # one-sided and too-far cases on hand-made records
    a = {"token": "a", "prev": "", "next": "b", "sample_token": "s0", "translation": [0.0, 0.0, 0.0]}
    b = {"token": "b", "prev": "a", "next": "", "sample_token": "s1", "translation": [3.0, -1.0, 0.5]}
    times = {"s0": 1_000_000, "s1": 1_500_000}
    np.testing.assert_array_equal(annotation_velocity(a, {"b": b}, times), [6.0, -2.0, 1.0])
    assert np.isnan(annotation_velocity(a, {"b": b}, {"s0": 0, "s1": 2_000_000})).all()   # 2 s > 1.5 s
    assert annotation_velocity(a, {}, times) is None                                        # next not at hand
