"""GT database format: entries in the box frame, round trips, determinism, zarr compatibility, validation."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from _gtdb_samples import DT, Obj, box_at, make_db, make_sample, pose

import nusc_flowgt.gtdb.store as store
from nusc_flowgt.constants import BoxSource
from nusc_flowgt.gtdb import GTDatabase, bev_overlap, extract_entries, points_in_box, validate_gtdb
from nusc_flowgt.schema import file_digest

OBJS = [
    Obj((12.0, 3.0, -1.0), velocity=(10.0, 0.0), token="car-fast"),
    Obj((-8.0, 14.0, -1.2), yaw=2.6, velocity=(2.0, 4.0), yaw_rate=0.8, token="car-turn"),
    Obj((20.0, -12.0, -0.5), size=(3.0, 11.0, 3.2), yaw=-0.4, token="bus", cls="bus", first_sweep_missing=4),
    Obj((-15.0, -6.0, -1.0), size=(0.7, 0.7, 1.8), velocity=(0.0, 1.4), token="ped", cls="pedestrian",
        points_per_sweep=2),
]


def local(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Points in a yaw box's frame: Rz(-yaw) (p - c)."""
    d = np.asarray(points, np.float64)[:, :3] - box[:3]
    c, s = np.cos(box[6]), np.sin(box[6])
    return np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]]


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    root = tmp_path_factory.mktemp("db")
    samples = [make_sample(OBJS, token="s0", seed=1), make_sample(OBJS[:2], token="s1", seed=2, num_sweeps=3)]
    make_db(root, samples, margin=0.1, min_points=5)
    return root, samples


def test_entries_hold_the_source_points_in_the_keyframe_box_frame(built) -> None:
    """What the database stores equals the closed form of each object (boxes, motions, velocity, point
    counts), so a GT or a database error fails here."""
    root, samples = built
    db = GTDatabase(root)
    s = samples[0]
    # ped has 2 points a sweep x 10 sweeps = 20 >= 5: all four objects are entries of s0.
    assert db.sample_tokens.tolist()[:4] == ["s0"] * 4
    for e_id, i in enumerate(range(4)):
        e = db[e_id]
        o = OBJS[i]
        b0 = box_at(o, 0)                                     # closed-form keyframe box: the entry's frame
        np.testing.assert_allclose(e.box[0], b0, atol=1e-9)
        sel = s.instance == i
        order = np.lexsort((np.arange(sel.sum()), s.sweep_index[sel]))
        want = local(s.points[sel][order], b0)
        np.testing.assert_allclose(e.xyz, want, atol=1e-5)
        np.testing.assert_array_equal(e.sweep_index, s.sweep_index[sel][order])
        np.testing.assert_array_equal(e.intensity, s.points[sel][order, 3])
        np.testing.assert_allclose(e.time_lag, e.sweep_index * DT, atol=1e-6)
        # Flow in the box frame is the W flow rotated; rectified points land in the keyframe box.
        c, sn = np.cos(b0[6]), np.sin(b0[6])
        f = s.flow[sel][order]
        np.testing.assert_allclose(e.flow, np.c_[c * f[:, 0] + sn * f[:, 1], -sn * f[:, 0] + c * f[:, 1], f[:, 2]],
                                   atol=1e-5)
        assert e.flow_valid.all()
        half = np.array([b0[4], b0[3], b0[5]]) / 2
        assert np.all(np.abs(e.xyz + e.flow) <= half + 1e-4)
        # Motion in the box frame: R_box @ p_box == p_box + flow_box.
        t = e.motion[0, e.sweep_index].astype(np.float64)
        np.testing.assert_allclose(np.einsum("nij,nj->ni", t[:, :3, :3], e.xyz) + t[:, :3, 3], e.xyz + e.flow,
                                   atol=1e-4)
        # Relative boxes and motions: closed form of the constant-velocity, constant-turn object. An object
        # first seen at sweep 3 (bus, first_sweep_missing=4) is annotated from this keyframe on: the GT
        # (GTConfig: outside="extrapolate", extrapolated_valid=True) extrapolates its track to the older
        # sweeps, so it has boxes (the closed form) and valid motions there, but no points at sweeps >= 4.
        last = 10 if o.first_sweep_missing is None else o.first_sweep_missing
        np.testing.assert_array_equal(e.num_points_sweep[0], [o.points_per_sweep] * last + [0] * (10 - last))
        assert e.box_source[0, 0] == BoxSource.EXACT
        older = BoxSource.EXTRAPOLATED if o.first_sweep_missing else BoxSource.INTERPOLATED
        assert (e.box_source[0, 1:] == older).all()
        assert e.motion_valid[0].all()
        for k in range(10):
            bk = box_at(o, k)
            np.testing.assert_allclose(e.box_rel[0, k, :3], local(bk[None, :3], b0)[0], atol=1e-9)
            np.testing.assert_allclose(e.box_rel[0, k, 3], -o.yaw_rate * k * DT, atol=1e-9)
            # box_T_W (b0 @ inv(bk)) W_T_box = inv(bk) @ b0
            np.testing.assert_allclose(e.motion[0, k], np.linalg.inv(pose(bk[:3], bk[6])) @ pose(b0[:3], b0[6]),
                                       atol=1e-5)
        np.testing.assert_allclose(e.velocity[0], local(np.r_[o.velocity, 0.0][None], np.r_[0, 0, 0, 0, 0, 0,
                                                                                               b0[6]])[0],
                                   atol=1e-5)
    assert db[0].dynamic[0] and not db[2].dynamic[0]
    np.testing.assert_allclose(db[0].displacement[0], 10.0 * 9 * DT, rtol=1e-5)


def test_entry_filters(built) -> None:
    _, samples = built
    s = samples[0]
    assert len(extract_entries(s, min_points=21)) == 3              # ped (20 points) drops out
    s2 = s.replace(instance_annotated=np.array([True, False, True, True]),
                   instance_class=["car", "car", "movable_object.debris", "pedestrian"],
                   pasted=np.array([False, False, False, True]))
    assert extract_entries(s2, min_points=1).instance_token.tolist() == ["car-fast"]


def test_batches_keep_order_and_limit_sweeps(built) -> None:
    root, _ = built
    db = GTDatabase(root)
    b = db.batch([5, 0, 3], max_sweeps=2)
    assert b.instance_token.tolist() == [db.instance_tokens[i] for i in (5, 0, 3)]
    assert b.sweep_index.max() == 1
    assert b.num_points == int(db.counts_cum[[5, 0, 3], 1].sum())
    full = [db[i] for i in (5, 0, 3)]
    np.testing.assert_array_equal(b.xyz, np.concatenate([e.xyz[e.sweep_index < 2] for e in full]))


def test_same_entries_give_byte_identical_files(built, tmp_path: Path) -> None:
    root, samples = built
    make_db(tmp_path, samples, margin=0.1, min_points=5)
    for name in ("index.parquet", "points.zarr.zip", "manifest.json"):
        assert (tmp_path / "gtdb" / name).read_bytes() == (root / "gtdb" / name).read_bytes()


def test_zarr_alone_reads_what_the_memory_map_reads(built) -> None:
    import zarr
    import zarr.storage

    root, _ = built
    db = GTDatabase(root)
    assert db.memory_mapped
    mem = GTDatabase(root, use_mmap=False)
    zs = zarr.storage.ZipStore(root / "gtdb" / "points.zarr.zip", mode="r")
    g = zarr.open_group(zs, mode="r")
    ids = np.arange(len(db))[::-1]
    a, b = db.batch(ids), mem.batch(ids)
    rows, _ = db.rows_of(ids)
    for f in ("xyz", "intensity", "time_lag", "sweep_index", "flow", "flow_valid"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        np.testing.assert_array_equal(getattr(a, f), g[f][...][rows])
    zs.close()
    import zipfile

    from nusc_flowgt.gtdb.store import ZIP_ALIGN
    from nusc_flowgt.io import zip_data_offset
    with open(root / "gtdb" / "points.zarr.zip", "rb") as f, zipfile.ZipFile(f) as zf:
        assert all(zip_data_offset(f, i.header_offset, i.filename) % ZIP_ALIGN == 0 for i in zf.infolist())
    t = pq.read_table(root / "gtdb" / "index.parquet")
    assert t.num_rows == len(db) and t.column("num_points").to_pylist() == db.counts_cum[:, -1].tolist()


def test_many_shards(built, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _, samples = built
    monkeypatch.setattr(store, "SHARD_ROWS", 32)
    monkeypatch.setattr(store, "CHUNK_ROWS", 8)
    monkeypatch.setattr(store, "MIN_CHUNK_ROWS", 8)
    make_db(tmp_path, samples, margin=0.1, min_points=5)
    db = GTDatabase(tmp_path)
    assert db.manifest["layout"] == {"shard_rows": 32, "chunk_rows": 8}
    assert db.memory_mapped and len(db._points["xyz"].blocks) > 10
    mem = GTDatabase(tmp_path, use_mmap=False)
    ids = np.array([3, 0, 5, 1, 4, 2])
    for f in ("xyz", "flow", "sweep_index", "flow_valid"):
        np.testing.assert_array_equal(getattr(db.batch(ids), f), getattr(mem.batch(ids), f))
    assert validate_gtdb(tmp_path) == []


def test_validate_finds_corruption(built, tmp_path: Path) -> None:
    root, samples = built
    assert validate_gtdb(root) == []
    make_db(tmp_path, samples)
    pts = tmp_path / "gtdb" / "points.zarr.zip"
    raw = bytearray(pts.read_bytes())
    raw[200] ^= 0xFF
    pts.write_bytes(bytes(raw))
    assert any("xxh3_128" in p for p in validate_gtdb(tmp_path))
    # A wrong column, with the checksum updated so that only the schema check can see it.
    make_db(tmp_path, samples)
    idx = tmp_path / "gtdb" / "index.parquet"
    pq.write_table(pq.read_table(idx).drop_columns(["dynamic"]), idx)
    man = json.loads((tmp_path / "gtdb" / "manifest.json").read_text())
    man["files"]["index.parquet"] = {"bytes": idx.stat().st_size, "xxh3_128": file_digest(idx)}
    (tmp_path / "gtdb" / "manifest.json").write_text(json.dumps(man))
    assert any("columns" in p for p in validate_gtdb(tmp_path))
    assert validate_gtdb(tmp_path / "nothing")[0].startswith("gtdb/manifest.json: missing")


def test_validate_checks_the_content(built, tmp_path: Path) -> None:
    import zipfile

    from nusc_flowgt.gtdb.store import load_part, save_part, write_gtdb
    from nusc_flowgt.io import zip_data_offset
    _, samples = built
    make_db(tmp_path, samples)
    # A point moved by 5 m in a part, the database written from it (checksums and CRCs all consistent):
    # only the content check (flow == motion @ p - p) can see it.
    part = tmp_path / "parts" / "part-000000.npz"
    batch = load_part(part)
    row = 200 + 30                                         # a sweep-1 point of the turning car (entry 1)
    assert batch.instance_token[1] == "car-turn" and batch.sweep_index[row] == 1
    batch.xyz[row, 0] += 5.0
    save_part(batch, part)
    man = json.loads((tmp_path / "gtdb" / "manifest.json").read_text())
    meta = {key: man[key] for key in ("config", "build")} | {"counts": {"samples": 2}}
    write_gtdb(tmp_path / "gtdb", sorted((tmp_path / "parts").glob("part-*.npz")), 10, meta)
    problems = validate_gtdb(tmp_path)
    assert len(problems) == 1 and "stored flow differs" in problems[0]
    # A flipped byte inside a zip entry with the manifest updated: reported (bad CRC), not raised.
    pts = tmp_path / "gtdb" / "points.zarr.zip"
    with open(pts, "rb") as f, zipfile.ZipFile(f) as zf:
        off = zip_data_offset(f, zf.getinfo("xyz/c/0/0").header_offset, "xyz") + 40
    raw = bytearray(pts.read_bytes())
    raw[off] ^= 0xFF
    pts.write_bytes(bytes(raw))
    man = json.loads((tmp_path / "gtdb" / "manifest.json").read_text())
    man["files"]["points.zarr.zip"] = {"bytes": pts.stat().st_size, "xxh3_128": file_digest(pts)}
    (tmp_path / "gtdb" / "manifest.json").write_text(json.dumps(man))
    assert any("cannot be read" in p for p in validate_gtdb(tmp_path))


def test_box_margin_below_is_optional_in_the_manifest(built, tmp_path: Path) -> None:
    """``build.box_margin_below`` is checked where present; a database written before it (no such key)
    validates and reads with ``box_margin`` below too."""
    root, samples = built
    assert "box_margin_below" not in json.loads((root / "gtdb" / "manifest.json").read_text())["build"]
    assert validate_gtdb(root) == [] and GTDatabase(root).box_margin_below == GTDatabase(root).box_margin
    make_db(tmp_path, samples, margin=0.1, margin_below=0.0)
    assert validate_gtdb(tmp_path) == [] and GTDatabase(tmp_path).box_margin_below == 0.0
    man = json.loads((tmp_path / "gtdb" / "manifest.json").read_text())
    man["build"]["box_margin_below"] = "0"
    (tmp_path / "gtdb" / "manifest.json").write_text(json.dumps(man))
    assert any("box_margin_below" in p and "number" in p for p in validate_gtdb(tmp_path))


def test_missing_database_is_a_user_error(tmp_path: Path) -> None:
    from nusc_flowgt.errors import FlowGTError

    with pytest.raises(FlowGTError, match="build-gtdb"):
        GTDatabase(tmp_path)


# ---------------------------------------------------------------- box math

def test_points_in_box_margin_below() -> None:
    box = np.array([0.0, 0.0, 0.0, 2.0, 4.0, 1.0, 0.3])            # z -0.5 .. 0.5
    pts = np.array([[0, 0, -0.55], [0, 0, 0.55], [0, 0, -0.45], [0, 0, -0.58]])
    assert points_in_box(pts, box, 0.1).tolist() == [True, True, True, True]
    assert points_in_box(pts, box, 0.1, margin_below=0.0).tolist() == [False, True, True, False]
    assert points_in_box(pts, box, 0.0, margin_below=0.06).tolist() == [True, False, True, False]
    assert not points_in_box(pts, np.full(7, np.nan), 0.1, margin_below=0.0).any()


def test_bev_overlap_known_cases() -> None:
    sq = np.array([0, 0, 0, 2, 2, 1, 0.0])
    at = lambda x, yaw=0.0: np.array([x, 0, 0, 2, 2, 1, yaw])  # noqa: E731
    assert bev_overlap(sq, at(2.0)) and not bev_overlap(sq, at(2.01))          # touching counts
    assert bev_overlap(sq, at(2.19), margin=0.1) and not bev_overlap(sq, at(2.21), margin=0.1)
    # A square turned 45 degrees reaches sqrt(2) from its center along x.
    assert bev_overlap(sq, at(1 + np.sqrt(2) - 0.01, np.pi / 4))
    assert not bev_overlap(sq, at(1 + np.sqrt(2) + 0.01, np.pi / 4))
    # Corner-to-corner near miss along the diagonal: the boxes' bounding circles overlap, the boxes do not.
    assert not bev_overlap(sq, np.array([2.05, 2.05, 0, 2, 2, 1, 0.0]))
    assert not bev_overlap(sq, np.full(7, np.nan))
    # Long thin boxes crossing in an X overlap although no corner is inside the other box.
    assert bev_overlap(np.array([0, 0, 0, 0.5, 10, 1, 0.0]), np.array([0, 0, 0, 0.5, 10, 1, np.pi / 2]))


def test_bev_overlap_agrees_with_dense_sampling() -> None:
    rng = np.random.default_rng(0)
    n = 300
    a = np.c_[rng.uniform(-3, 3, (n, 2)), np.zeros(n), rng.uniform(0.5, 3, (n, 2)), np.ones(n), rng.uniform(-4, 4, n)]
    b = np.c_[rng.uniform(-3, 3, (n, 2)), np.zeros(n), rng.uniform(0.5, 3, (n, 2)), np.ones(n), rng.uniform(-4, 4, n)]
    u = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 60), np.linspace(-0.5, 0.5, 60)), -1).reshape(-1, 2)
    got = bev_overlap(a, b)
    for i in range(n):
        c, s = np.cos(a[i, 6]), np.sin(a[i, 6])
        loc = u * [a[i, 4], a[i, 3]]
        pts = np.c_[a[i, 0] + c * loc[:, 0] - s * loc[:, 1], a[i, 1] + s * loc[:, 0] + c * loc[:, 1], np.zeros(len(u))]
        sampled = points_in_box(pts, b[i]).any()
        if sampled:
            assert got[i]
        else:  # no sample of a inside b: they may still overlap in a sliver thinner than the grid
            grown = points_in_box(pts, b[i], margin=0.11).any()
            assert (not got[i]) or grown


def test_empty_database(built, tmp_path: Path) -> None:
    from nusc_flowgt.gtdb import SequenceGTSampler

    _, samples = built
    make_db(tmp_path, samples, min_points=10_000)
    db = GTDatabase(tmp_path)
    assert len(db) == 0 and db.manifest["counts"]["points"] == 0
    assert validate_gtdb(tmp_path) == []
    assert db.batch([]).num_points == 0
    a = SequenceGTSampler(db, {"car": 2})(samples[0], np.random.default_rng(0))
    np.testing.assert_array_equal(a.points, samples[0].points)
    assert a.pasted.tolist() == [False] * 4
