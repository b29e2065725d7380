"""The shard writer on hand-made arrays: zarr alone reads back exactly what was written."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr
import zarr.storage

from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.io import ShardCodec, ShardFile, ShardWriter, read_pcd_bin, read_shard_index, time_lag_seconds
from nusc_flowgt.schema import array_shape, shard_arrays, file_digest

K = 3


def _sample(rng: np.random.Generator, n: int, m: int, zero_flow: bool = False) -> tuple[dict, dict]:
    pts = {
        "xyz": rng.normal(0, 30, (n, 3)).astype(np.float32),
        "intensity": rng.integers(0, 255, n).astype(np.float32),
        "sweep_index": np.sort(rng.integers(0, K, n)).astype(np.uint8),
        "instance": rng.integers(-1, max(m, 1), n).astype(np.int16) if m else np.full(n, -1, np.int16),
        "segment": rng.integers(0, 3, n).astype(np.uint8),
        "flow_valid": rng.random(n) < 0.9,
        "flow": np.zeros((n, 3), np.float32) if zero_flow else rng.normal(0, 1, (n, 3)).astype(np.float32),
    }
    inst = {}
    for spec in shard_arrays("instance"):
        shape = array_shape(spec, {"I": m, "K": K})
        if spec["dtype"] == "bool":
            inst[spec["name"]] = rng.random(shape) < 0.5
        else:
            inst[spec["name"]] = (rng.normal(size=shape) * 10).astype(spec["dtype"])
    return pts, inst


@pytest.mark.parametrize("chunk", [7, 64, 1000])
def test_round_trip_with_edge_and_empty_chunks(tmp_path: Path, chunk: int) -> None:
    rng = np.random.default_rng(chunk)
    codec = ShardCodec(point_chunk=chunk, instance_chunk=5)
    path = tmp_path / "scene.zarr.zip"
    w = ShardWriter(path, K, codec, {"scene_name": "s", "scene_token": "t", "split": "x", "nsweeps": K,
                                     "config_sha256": "0" * 64})
    samples = [_sample(rng, 150, 4), _sample(rng, 0, 0), _sample(rng, 220, 7, zero_flow=True), _sample(rng, 33, 1)]
    samples[2][0]["flow"][100, 1] = -0.0  # in an otherwise all-zero chunk: kept (chunks are compared by bytes)
    for i, (pts, inst) in enumerate(samples):
        n = pts["xyz"].shape[0]
        w.add_sample(f"tok{i}", pts, inst, np.array([n]), time_lag_seconds(10, np.array([10])), i)
    digest = w.finish()
    assert digest == file_digest(path) and not (tmp_path / ".tmp-scene.zarr.zip").exists()

    g = zarr.open_group(zarr.storage.ZipStore(path, mode="r"), mode="r")
    assert g.attrs["sample_tokens"] == ["tok0", "tok1", "tok2", "tok3"]
    for name in ("xyz", "intensity", "sweep_index", "instance", "segment", "flow_valid", "flow"):
        want = np.concatenate([p[name] for p, _ in samples])
        got = g[name][...]
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes(), name
    for name in ("motions", "boxes_sweep", "annotated", "num_points"):
        want = np.concatenate([i[name] for _, i in samples])
        assert g[name][...].tobytes() == want.tobytes(), name
    np.testing.assert_array_equal(g["point_count"][...], [150, 0, 220, 33])
    np.testing.assert_array_equal(g["point_offset"][...], [0, 150, 150, 370])
    np.testing.assert_array_equal(g["instance_offset"][...], [0, 4, 4, 11])
    np.testing.assert_array_equal(g["num_dropped_points"][...], [0, 1, 2, 3])
    lag = g["sweep_time_lag"][...]
    assert lag.shape == (4, K) and np.all(lag[:, 0] == 0) and np.all(np.isnan(lag[:, 1:]))
    _assert_index_equals_file(w, path)
    _assert_fast_rows_equal_zarr(path, g)


@pytest.mark.parametrize("chunk", [7, 64, 1000])
def test_rows_written_into_the_writers_buffers_give_the_same_shard_bytes(tmp_path: Path, chunk: int) -> None:
    # build-infos fills ShardWriter.sample_buffers (no copy of full chunks) and sometimes passes only their
    # first rows (dropped NaN points); a sample larger than the staging buffer makes it grow, and the
    # pending rows move to its front when the next sample does not fit behind them. The file must be
    # byte-identical to giving the writer the same rows as separate arrays.
    rng = np.random.default_rng(100 + chunk)
    samples = [_sample(rng, 150, 4), _sample(rng, 0, 0), _sample(rng, 2500, 7), _sample(rng, 33, 1),
               _sample(rng, 990, 2)]
    kept = [150, 0, 2400, 33, 990]                     # rows kept of each sample; the others are NaN rows
    for _ in range(10):                                # many more samples: the buffer is reused, moved, grown
        n = int(rng.integers(1, 3000))
        samples.append(_sample(rng, n, 2))
        kept.append(n - int(rng.integers(0, 3)))
    attrs = {"scene_name": "s", "scene_token": "t", "split": "x", "nsweeps": K, "config_sha256": "0" * 64}
    codec = ShardCodec(point_chunk=chunk, instance_chunk=5)
    digests = []
    for mode in ("arrays", "buffers", "mixed"):
        path = tmp_path / mode / "scene.zarr.zip"
        path.parent.mkdir()
        w = ShardWriter(path, K, codec, attrs)
        for i, ((pts, inst), n) in enumerate(zip(samples, kept)):
            if mode == "arrays" or (mode == "mixed" and i % 2):
                rows = {name: a[:n] for name, a in pts.items()}
            else:
                bufs = w.sample_buffers(pts["xyz"].shape[0])
                for name, a in pts.items():
                    bufs[name][...] = a
                rows = {name: b[:n] for name, b in bufs.items()}
            inst = {name: a[:samples[i][1]["boxes"].shape[0]] for name, a in inst.items()}
            w.add_sample(f"tok{i}", rows, inst, np.array([n]), time_lag_seconds(10, np.array([10])), 0)
        digests.append(w.finish())
        g = zarr.open_group(zarr.storage.ZipStore(path, mode="r"), mode="r")
        for name in pts:
            want = np.concatenate([p[name][:n] for (p, _), n in zip(samples, kept)])
            assert g[name][...].tobytes() == want.tobytes(), (mode, name)
    assert digests[0] == digests[1] == digests[2]


def _assert_fast_rows_equal_zarr(path: Path, g: zarr.Group) -> None:
    """ShardFile (what BuildReader reads with) gives zarr's rows for every array and many row ranges,
    including ranges across chunk borders, inside never-written (all-fill) chunks and past the end."""
    f = ShardFile.open(path)
    assert isinstance(f, ShardFile)
    try:
        assert f.attrs == dict(g.attrs)
        for name in g.array_keys():
            n = g[name].shape[0]
            for a, b in [(0, n), (0, 0), (1, n - 1), (n // 3, 2 * n // 3), (n - 1, n), (0, n + 5)]:
                want = g[name][a:b]
                got = f.rows(name, a, b)
                assert got.dtype == want.dtype and got.shape == want.shape, (name, a, b)
                assert got.tobytes() == want.tobytes(), (name, a, b)
    finally:
        f.close()


def test_shard_file_falls_back_to_zarr_for_another_layout(tmp_path: Path) -> None:
    path = tmp_path / "other.zarr.zip"
    store = zarr.storage.ZipStore(path, mode="w")
    g = zarr.open_group(store, mode="w", attributes={"k": 1})
    from zarr.codecs import ZstdCodec

    data = np.arange(300, dtype=np.float32).reshape(100, 3)
    g.create_array("xyz", shape=data.shape, chunks=(16, 3), dtype="float32", compressors=ZstdCodec())[...] = data
    store.close()
    f = ShardFile.open(path)
    try:
        assert not isinstance(f, ShardFile) and f.attrs == {"k": 1}
        np.testing.assert_array_equal(f.rows("xyz", 10, 50), data[10:50])
    finally:
        f.close()


def _assert_index_equals_file(w: ShardWriter, path: Path) -> None:
    """The writer's in-memory index (what the build's infos use) is what read_shard_index reads back."""
    back = read_shard_index(path)
    assert w.index is not None and set(w.index) == set(back)
    assert w.index["attrs"] == back["attrs"]
    for name, want in back.items():
        if name != "attrs":
            got = w.index[name]
            assert got.dtype == want.dtype and got.shape == want.shape, name
            np.testing.assert_array_equal(got, want, err_msg=name)


def test_same_content_same_bytes_and_empty_shard(tmp_path: Path) -> None:
    digests = []
    for name in ("a", "b"):
        rng = np.random.default_rng(0)
        w = ShardWriter(tmp_path / f"{name}.zarr.zip", K, ShardCodec(point_chunk=50), {"scene_name": "s"})
        pts, inst = _sample(rng, 120, 3)
        w.add_sample("t", pts, inst, np.array([60, 60]), np.zeros(2, np.float32), 0)
        digests.append(w.finish())
    assert digests[0] == digests[1]
    w = ShardWriter(tmp_path / "empty.zarr.zip", K, ShardCodec(), {"scene_name": "s"})
    w.finish()
    _assert_index_equals_file(w, tmp_path / "empty.zarr.zip")
    g = zarr.open_group(zarr.storage.ZipStore(tmp_path / "empty.zarr.zip", mode="r"), mode="r")
    assert g["xyz"].shape == (0, 3) and g["motions"].shape == (0, K, 4, 4)


def test_bad_shapes_are_rejected(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    w = ShardWriter(tmp_path / "x.zarr.zip", K, ShardCodec(), {})
    pts, inst = _sample(rng, 10, 2)
    pts["flow"] = pts["flow"][:, :2]
    with pytest.raises(ValueError, match="flow"):
        w.add_sample("t", pts, inst, np.array([10]), np.zeros(1, np.float32), 0)
    pts, inst = _sample(rng, 10, 2)
    with pytest.raises(ValueError, match="sweep_num_points"):
        w.add_sample("t", pts, inst, np.array([9]), np.zeros(1, np.float32), 0)
    w.abort()
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("zip64", [False, True])
def test_stored_zip_reads_back_with_zipfile_and_unzip_also_with_zip64_records(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, zip64: bool) -> None:
    import io as pyio
    import shutil
    import subprocess
    import zipfile
    import zlib

    import nusc_flowgt.io.zipstore as nio

    if zip64:  # lower the thresholds so that offsets, the directory and the entry count all need zip64
        monkeypatch.setattr(nio, "_ZIP64_LIMIT", 200)
        monkeypatch.setattr(nio, "_ZIP64_ENTRIES", 3)
    rng = np.random.default_rng(1)
    entries = {f"a/c/{i}": rng.bytes(int(rng.integers(0, 150))) for i in range(6)}
    entries["zarr.json"] = b"{}"
    entries["é/名"] = b"utf-8 name"
    buf = pyio.BytesIO()
    z = nio._StoredZip(buf)
    for k, v in entries.items():
        z.put(k, v)
    z.close()
    path = tmp_path / "t.zip"
    path.write_bytes(buf.getvalue())
    with zipfile.ZipFile(path) as zf:
        assert zf.testzip() is None                               # every CRC-32 checks out
        assert zf.namelist() == list(entries)
        for info in zf.infolist():
            assert zf.read(info) == entries[info.filename] and info.CRC == zlib.crc32(entries[info.filename])
            assert info.date_time == (1980, 1, 1, 0, 0, 0) and info.compress_type == zipfile.ZIP_STORED
    if shutil.which("unzip"):
        assert subprocess.run(["unzip", "-tq", str(path)], capture_output=True).returncode == 0


def test_shard_file_reports_a_corrupted_chunk(tmp_path: Path) -> None:
    from nusc_flowgt.errors import FlowGTError

    rng = np.random.default_rng(3)
    path = tmp_path / "s.zarr.zip"
    w = ShardWriter(path, K, ShardCodec(point_chunk=64), {"scene_name": "s"})
    pts, inst = _sample(rng, 200, 2)
    w.add_sample("t", pts, inst, np.array([200]), np.zeros(1, np.float32), 0)
    w.finish()
    f = ShardFile.open(path)
    np.testing.assert_array_equal(f.rows("xyz", 0, 200), pts["xyz"])
    f.close()
    raw = bytearray(path.read_bytes())
    import zipfile

    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("xyz/c/1/0")
    raw[info.header_offset + 30 + len(info.filename) + 20] ^= 0xFF   # one byte inside a chunk's data
    path.write_bytes(bytes(raw))
    f = ShardFile.open(path)
    with pytest.raises(FlowGTError, match=r"xyz/c/1/0 fails its CRC-32 check.*flowgt validate"):
        f.rows("xyz", 0, 200)
    f.close()


def test_read_pcd_bin_into_a_reused_buffer(tmp_path: Path) -> None:
    rows = np.random.default_rng(0).normal(size=(37, 5)).astype(np.float32)
    path = tmp_path / "a.pcd.bin"
    rows.tofile(path)
    np.testing.assert_array_equal(read_pcd_bin(path), rows)
    buf = np.full(5 * 40, np.nan, dtype=np.float32)
    got = read_pcd_bin(path, buf)
    assert got.shape == (37, 5) and np.shares_memory(got, buf)
    np.testing.assert_array_equal(got, rows)
    assert read_pcd_bin(path, buf[:5 * 36]).shape == (36, 5)      # at most what the buffer holds
    rows[:3].tofile(path)                                          # a shorter file: its rows only
    np.testing.assert_array_equal(read_pcd_bin(path, buf), rows[:3])
    path.write_bytes(rows[:3].tobytes() + b"\0" * 8)               # not whole points
    with pytest.raises(FlowGTError, match="not a whole number"):
        read_pcd_bin(path, buf)


def test_a_shard_is_synced_behind_its_writes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A background thread makes the shard durable while it is written (not only at the end); the final
    fsync comes after the last background sync, and the file is byte-identical to one written without."""
    import os
    import threading

    import nusc_flowgt.io.durable as io

    events: list[tuple[str, str]] = []             # (call, thread name) in order
    real_datasync, real_fsync = os.fdatasync, os.fsync

    def datasync(fd: int) -> None:
        real_datasync(fd)
        events.append(("fdatasync", threading.current_thread().name))

    def fsync(fd: int) -> None:
        real_fsync(fd)
        events.append(("fsync", threading.current_thread().name))

    rng = np.random.default_rng(4)
    samples = [_sample(rng, 3000, 3) for _ in range(6)]

    def write(path: Path) -> None:
        w = ShardWriter(path, K, ShardCodec(point_chunk=500), {"scene_name": "s"})
        for i, (pts, inst) in enumerate(samples):
            w.add_sample(f"t{i}", pts, inst, np.array([3000]), np.zeros(1, np.float32), 0)
        w.finish()

    write(tmp_path / "plain.zarr.zip")            # default SYNC_BYTES: more than this shard, no background sync
    monkeypatch.setattr(os, "fdatasync", datasync)
    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(io, "SYNC_BYTES", 20_000)
    write(tmp_path / "synced.zarr.zip")
    calls = [c for c, _ in events]
    assert calls.count("fdatasync") >= 1 and calls.index("fsync") > max(i for i, c in enumerate(calls)
                                                                        if c == "fdatasync")
    assert {t for c, t in events if c == "fdatasync"} == {"flowgt-shard-sync"}
    assert events[calls.index("fsync")][1] == threading.current_thread().name
    assert (tmp_path / "synced.zarr.zip").read_bytes() == (tmp_path / "plain.zarr.zip").read_bytes()
    w = ShardWriter(tmp_path / "given-up.zarr.zip", K, ShardCodec(point_chunk=500), {"scene_name": "s"})
    w.add_sample("t0", *samples[0], np.array([3000]), np.zeros(1, np.float32), 0)
    w.abort()
    assert not list(tmp_path.glob("*given-up*"))
    assert not [t for t in threading.enumerate() if t.name == "flowgt-shard-sync"]   # every sync thread stopped


def test_background_sync_reports_a_failed_sync(tmp_path: Path) -> None:
    import os

    from nusc_flowgt.io import BackgroundSync

    with open(tmp_path / "f", "wb") as f:
        sync = BackgroundSync(f.fileno())
        f.write(b"x" * 100)
        f.flush()
        sync.advance(100)
        sync.close()                              # returns once the first 100 bytes are synced
    r, w = os.pipe()                              # fdatasync of a pipe fails (EINVAL)
    try:
        sync = BackgroundSync(w)
        sync.advance(1)
        with pytest.raises(OSError):
            sync.close()
    finally:
        os.close(r)
        os.close(w)
