"""Reading the GT database (:class:`GTDatabase`): random access to whole trajectories.

The point arrays of ``gtdb/points.zarr.zip`` are memory-mapped where the file allows it (STORED zip
members, the sharding codec without compression, contiguous inner chunks: what :func:`write_gtdb`
writes): reading an entry copies exactly its rows and DataLoader workers share the pages. Any other
layout is read whole through zarr (the reference reader). Layout: :mod:`nusc_flowgt.gtdb.store`.
"""
from __future__ import annotations

import json
import mmap
import os
import zipfile
from pathlib import Path
from typing import Any, NamedTuple, Sequence, cast

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from nusc_flowgt._types import NDArrayAny, NDArrayBool, NDArrayF32, NDArrayInt, NDArrayU8
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.gtdb.entries import EntryBatch
from nusc_flowgt.gtdb.store import (GTDB_FORMAT, INDEX_NAME, MANIFEST_NAME, POINTS_NAME, column_numpy, gtdb_arrays,
                                    gtdb_dir)
from nusc_flowgt.io import DAMAGED_FILE_ERRORS, zip_data_offset
from nusc_flowgt.schema import SCHEMA_VERSION


class SegmentedArray:
    """One point array as a few contiguous row blocks (memory-mapped shards, or one in-memory array)."""

    def __init__(self, blocks: list[NDArrayAny], block_rows: int) -> None:
        self.blocks = blocks
        self.block_rows = block_rows

    def take(self, rows: NDArrayInt) -> NDArrayAny:
        """Copy of the rows ``rows`` ``(n,)`` (any order)."""
        if len(self.blocks) == 1:
            return self.blocks[0][rows]
        blk = rows // self.block_rows
        first = int(blk.min()) if rows.size else 0
        if rows.size == 0 or first == int(blk.max()):
            one: NDArrayAny = self.blocks[first][rows - first * self.block_rows]
            return one
        out = np.empty((rows.size,) + self.blocks[0].shape[1:], dtype=self.blocks[0].dtype)
        for b in np.unique(blk):
            sel = blk == b
            out[sel] = self.blocks[b][rows[sel] - b * self.block_rows]
        return out

    def span(self, start: int, stop: int) -> NDArrayAny:
        """Rows ``start:stop``: a view (read-only where memory-mapped) when they lie in one block."""
        b = start // self.block_rows
        if len(self.blocks) == 1 or (stop - 1) // self.block_rows == b or stop <= start:
            b = 0 if len(self.blocks) == 1 else b
            o = b * self.block_rows
            return self.blocks[b][start - o:stop - o]
        return self.take(np.arange(start, stop))


def mmap_point_arrays(path: Path) -> tuple[dict[str, SegmentedArray], mmap.mmap] | None:
    """Memory-mapped views of the point arrays, or None where the file does not allow it
    (compressed zip members, other codecs, non-contiguous shards): the caller then reads via zarr."""
    with open(path, "rb") as f, zipfile.ZipFile(f) as zf:
        infos = {i.filename: i for i in zf.infolist()}
        if any(i.compress_type != zipfile.ZIP_STORED for i in infos.values()):
            return None
        layout: dict[str, tuple[Any, ...]] = {}
        for spec in gtdb_arrays():
            name = spec["name"]
            meta = json.loads(zf.read(f"{name}/zarr.json"))
            codecs = meta.get("codecs", [])
            if len(codecs) != 1 or codecs[0].get("name") != "sharding_indexed":
                return None
            cfg = codecs[0]["configuration"]
            inner = cfg.get("codecs", [])
            if (len(inner) != 1 or inner[0].get("name") != "bytes"
                    or inner[0].get("configuration", {}).get("endian", "little") != "little"
                    or cfg.get("index_location", "end") != "end"):
                return None
            shape = tuple(meta["shape"])
            shard_rows = int(meta["chunk_grid"]["configuration"]["chunk_shape"][0])
            chunk_rows = int(cfg["chunk_shape"][0])
            dtype = np.dtype(spec["dtype"]).newbyteorder("<")
            row_bytes = dtype.itemsize * int(np.prod(shape[1:], dtype=np.int64))
            blocks = []
            for s in range(-(-shape[0] // shard_rows)):
                key = f"{name}/c/{s}" + "/0" * (len(shape) - 1)
                info = infos.get(key)
                if info is None:
                    return None
                rows = min(shard_rows, shape[0] - s * shard_rows)
                n_in = -(-rows // chunk_rows)
                n_idx = shard_rows // chunk_rows
                data_off = zip_data_offset(f, info.header_offset, f"{path}: entry {key}")
                f.seek(data_off + info.file_size - (16 * n_idx + 4))
                idx = np.frombuffer(f.read(16 * n_idx), dtype="<u8").reshape(n_idx, 2)[:n_in]
                cb = chunk_rows * row_bytes
                if not (np.array_equal(idx[:, 0], np.arange(n_in, dtype=np.uint64) * cb)
                        and np.all(idx[:, 1] == cb)):
                    return None
                blocks.append((data_off, rows))
            layout[name] = (dtype, shape, shard_rows, blocks)
        f.seek(0, os.SEEK_END)
        if f.tell() == 0:
            return None
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    out = {}
    for name, (dtype, shape, shard_rows, blocks) in layout.items():
        views = [np.frombuffer(mm, dtype=dtype, count=rows * int(np.prod(shape[1:], dtype=np.int64)),
                               offset=off).reshape((rows,) + shape[1:]) for off, rows in blocks]
        out[name] = SegmentedArray(views or [np.zeros((0,) + shape[1:], dtype)], shard_rows)
    return out, mm


def zarr_point_arrays(path: Path) -> dict[str, SegmentedArray]:
    """The point arrays read whole through zarr (the reference reader; in memory)."""
    import zarr
    import zarr.storage

    store = zarr.storage.ZipStore(path, mode="r")
    try:
        g = zarr.open_group(store, mode="r")
        # the schema's members are arrays (cast: zarr types a member as array or group)
        return {s["name"]: SegmentedArray([np.asarray(cast("zarr.Array[Any]", g[s["name"]])[...])], 1 << 62)
                for s in gtdb_arrays()}
    finally:
        store.close()


def read_gtdb_manifest(out: Path | str) -> dict[str, Any]:
    """The database's manifest; FlowGTError if ``OUT/gtdb`` holds no finished database."""
    path = gtdb_dir(out) / MANIFEST_NAME
    if not path.is_file():
        raise FlowGTError(f"{path} not found: no finished GT database in {out}; run "
                          f"`flowgt build-gtdb --build {out}` first")
    try:
        manifest: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise FlowGTError(f"{path} cannot be read ({err}): rebuild with `flowgt build-gtdb --build {out}`") from err
    if manifest.get("format") != GTDB_FORMAT or manifest.get("schema_version") != SCHEMA_VERSION:
        raise FlowGTError(f"{path} is format {manifest.get('format')!r} schema {manifest.get('schema_version')!r}; "
                          f"this nusc_flowgt reads {GTDB_FORMAT!r} schema {SCHEMA_VERSION!r}: rebuild it")
    return manifest


class EntryPoints(NamedTuple):
    """The points of one entry (sweeps below a limit), in its keyframe box frame (see :class:`EntryBatch`).

    Views into the database (read-only where memory-mapped): copy before changing them.
    """

    xyz: NDArrayF32          #: (n, 3) float32, BOX
    intensity: NDArrayF32    #: (n,) float32
    time_lag: NDArrayF32     #: (n,) float32 s
    sweep_index: NDArrayU8   #: (n,) uint8
    flow: NDArrayF32         #: (n, 3) float32, BOX
    flow_valid: NDArrayBool  #: (n,) bool


_STR_FIELDS = ("sample_token", "scene", "instance_token", "class_name", "category", "attribute")


class GTDatabase:
    """Read access to ``OUT/gtdb`` (random access to whole trajectories).

    Example::

        db = GTDatabase(OUT)
        len(db); db.index                  # pyarrow.Table, one row per entry
        p = db.points(3)                   # EntryPoints of entry 3 (views, box frame)
        e = db[3]                          # EntryBatch with one entry and its points
        b = db.batch([3, 17], max_sweeps=3)

    Args:
        out: the build folder holding ``gtdb/``.
        use_mmap: memory-map the point arrays (default); False reads them whole through zarr.

    Attributes:
        nsweeps: ``K`` of the build. box_margin: the build's membership margin of the box sides and top, m.
        box_margin_below: the build's membership margin under the bottom face, m (``box_margin`` for a
            database whose manifest does not record it: its build used that margin below too).
        class_names, instance_tokens, sample_tokens: ``(E,)`` str arrays.
        counts_cum: ``(E, K)`` int64, points of each entry in sweeps ``<= k``.
        point_offset: ``(E,)`` int64, first point row of each entry.
    """

    def __init__(self, out: Path | str, use_mmap: bool = True) -> None:
        self.out = Path(out)
        self.manifest = read_gtdb_manifest(out)
        self._use_mmap = use_mmap
        root = gtdb_dir(out)
        try:
            self._load(root)
        except DAMAGED_FILE_ERRORS as err:  # a damaged file fails in pyarrow, zipfile, json or zarr
            text = str(err).strip().splitlines()
            raise FlowGTError(f"the GT database {root} cannot be read ({type(err).__name__}: "
                              f"{text[0] if text else ''}): a file of it is damaged; run `flowgt validate "
                              f"{self.out}` and rebuild it with `flowgt build-gtdb --build {self.out}`") from None

    def _load(self, root: Path) -> None:
        self.index: pa.Table = pq.read_table(root / INDEX_NAME)
        self.nsweeps = int(self.manifest["build"]["nsweeps"])
        self.box_margin = float(self.manifest["build"]["box_margin"])
        self.box_margin_below = float(self.manifest["build"].get("box_margin_below", self.box_margin))
        e = int(self.index.num_rows)
        self._entry: dict[str, NDArrayAny] = {}
        for f in EntryBatch.ENTRY_FIELDS:
            v = column_numpy(self.index, f)
            self._entry[f] = np.array(v.tolist(), dtype=np.str_) if f in _STR_FIELDS and e else v
        if not e:
            for f in _STR_FIELDS:
                self._entry[f] = np.zeros(0, dtype="<U1")
        self._entry["motion"] = self._entry["motion"].reshape(e, self.nsweeps, 4, 4)
        self.class_names = self._entry["class_name"]
        self.instance_tokens = self._entry["instance_token"]
        self.sample_tokens = self._entry["sample_token"]
        self.point_offset = column_numpy(self.index, "point_offset").astype(np.int64)
        self.counts_cum = np.cumsum(self._entry["num_points_sweep"].astype(np.int64), axis=1)
        self._mm: mmap.mmap | None = None
        mapped = mmap_point_arrays(root / POINTS_NAME) if self._use_mmap else None
        if mapped is not None:
            self._points, self._mm = mapped
        else:
            self._points = zarr_point_arrays(root / POINTS_NAME)
        self._seg = tuple(self._points[f] for f in EntryPoints._fields)
        self._single = tuple(g.blocks[0] for g in self._seg) if all(len(g.blocks) == 1 for g in self._seg) else None
        self._starts: list[int] = self.point_offset.tolist()
        self._stops: list[int] = (self.point_offset + self.counts_cum[:, -1]).tolist() if e else []

    @property
    def memory_mapped(self) -> bool:
        """Whether the point arrays are memory-mapped (else held in memory)."""
        return self._mm is not None

    def __len__(self) -> int:
        return int(self.index.num_rows)

    def __getitem__(self, i: int) -> EntryBatch:
        if not -len(self) <= i < len(self):
            raise IndexError(f"entry {i} out of range for a database of {len(self)}")
        return self.batch(np.array([i % len(self)]))

    def points(self, i: int, max_sweeps: int | None = None) -> EntryPoints:
        """The points of entry ``i`` in sweeps ``< max_sweeps`` (all by default): views, no copy."""
        start = self._starts[i]
        if max_sweeps is None:
            stop = self._stops[i]
        else:
            k = max(0, min(int(max_sweeps), self.nsweeps))
            stop = start + (int(self.counts_cum[i, k - 1]) if k > 0 else 0)
        if self._single is not None:  # one block per array (the common case): plain slices
            return EntryPoints(*(b[start:stop] for b in self._single))
        return EntryPoints(*(seg.span(start, stop) for seg in self._seg))

    def rows_of(self, ids: NDArrayInt, max_sweeps: int | None = None) -> tuple[NDArrayInt, NDArrayInt]:
        """Point rows of entries ``ids`` ``(B,)``, sweeps ``< max_sweeps`` only: ``(rows (n,), counts (B,))``."""
        ids = np.asarray(ids, dtype=np.int64)
        k = self.nsweeps if max_sweeps is None else max(0, min(int(max_sweeps), self.nsweeps))
        counts = self.counts_cum[ids, k - 1] if k > 0 else np.zeros(ids.size, np.int64)
        total = int(counts.sum())
        starts = np.cumsum(counts) - counts
        rows = np.arange(total, dtype=np.int64) + np.repeat(self.point_offset[ids] - starts, counts)
        return rows, counts

    def batch(self, ids: Sequence[int] | NDArrayInt, max_sweeps: int | None = None) -> EntryBatch:
        """Entries ``ids`` with their points (sweeps ``< max_sweeps``), in the order given (copies).

        Per-entry arrays keep all ``K`` sweeps (``num_points_sweep`` included); the points hold the
        sweeps below ``max_sweeps``. Frames: see :class:`EntryBatch` (points in each keyframe box frame).
        """
        ids = np.asarray(ids, dtype=np.int64)
        k = self.nsweeps if max_sweeps is None else max(0, min(int(max_sweeps), self.nsweeps))
        starts = self.point_offset[ids]
        stops = starts + (self.counts_cum[ids, k - 1] if k > 0 else 0)
        fields = {f: v[ids] for f, v in self._entry.items()}
        spans = list(zip(starts.tolist(), stops.tolist()))
        for name, seg in zip(EntryPoints._fields, self._seg):
            # Contiguous runs copied one after another (memcpy speed; no per-row gather).
            parts = [seg.span(a, b) for a, b in spans]
            fields[name] = np.concatenate(parts) if parts else seg.span(0, 0).copy()
        return EntryBatch(**fields)

    def __getstate__(self) -> dict[str, Any]:
        return {"out": str(self.out), "use_mmap": self._use_mmap}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["out"], state["use_mmap"])  # type: ignore[misc]

    def close(self) -> None:
        """Release the memory map (views into it must not be used afterwards)."""
        self._points = {}
        self._seg = ()
        self._single = None
        if self._mm is not None:
            try:
                self._mm.close()
            except BufferError:  # views still alive; the map goes with them
                pass
            self._mm = None


__all__ = ["EntryPoints", "GTDatabase", "read_gtdb_manifest"]
