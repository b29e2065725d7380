"""The GT database on disk (``OUT/gtdb/``): writing it, reading it (:class:`GTDatabase`), validating it.

Layout (described column by column in ``data_schema/v3/gtdb.json``):

* ``gtdb/index.parquet`` - one row per entry (sample x instance), see :class:`EntryBatch`;
* ``gtdb/points.zarr.zip`` - a Zarr v3 group with one array per point field (``xyz``, ``intensity``,
  ``time_lag``, ``sweep_index``, ``flow``, ``flow_valid``), the entries' points one after another.
  Arrays use the sharding codec without compression, so each shard is one contiguous block in the
  (uncompressed) zip and :class:`GTDatabase` memory-maps it: reading an entry copies exactly its
  rows, and DataLoader workers share the pages. zarr alone reads the same file;
* ``gtdb/manifest.json`` - config, counts and the digest (``xxh3_128``) of both files, written last.

The folder is assembled as ``OUT/.gtdb-tmp/gtdb`` and renamed to ``OUT/gtdb`` when complete.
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

from nusc_flowgt import __version__
from nusc_flowgt._types import NDArrayAny, NDArrayBool, NDArrayF32, NDArrayInt, NDArrayU8
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.gtdb.entries import EntryBatch
from nusc_flowgt.io import (DAMAGED_FILE_ERRORS, ZipZarrWriter, remove_path, write_atomic, write_parquet_atomic,
                            zip_data_offset)
from nusc_flowgt.schema import (DIGEST, SCHEMA_VERSION, arrow_type, file_digest, json_field_problems, load_schema,
                                read_json_object)

GTDB_DIR = "gtdb"
GTDB_FORMAT = "flowgt-gtdb"
INDEX_NAME = "index.parquet"
POINTS_NAME = "points.zarr.zip"
MANIFEST_NAME = "manifest.json"
#: Rows per Zarr shard of the point arrays (a power of two) and per inner chunk.
SHARD_ROWS = 1 << 22
CHUNK_ROWS = 1 << 16
MIN_CHUNK_ROWS = 1 << 10
#: Data of every zip entry starts at a multiple of this many bytes (padding in a local-header extra field).
ZIP_ALIGN = 64
#: Tolerance (m) of the validator's check ``flow == motion @ p - p`` (float32 storage).
FLOW_CHECK_TOL_M = 1e-3


# ---------------------------------------------------------------- schema

def gtdb_columns() -> list[dict[str, Any]]:
    """Column specs of ``index.parquet`` (``data_schema/v3/gtdb.json``)."""
    return list(load_schema("gtdb")["columns"])


def gtdb_arrays() -> list[dict[str, Any]]:
    """Array specs of ``points.zarr.zip`` (``data_schema/v3/gtdb.json``)."""
    return list(load_schema("gtdb")["arrays"])


def index_arrow_schema(nsweeps: int) -> pa.Schema:
    """Arrow schema of ``index.parquet`` for a build of ``nsweeps`` sweeps."""
    fields = [pa.field(c["name"], arrow_type(c["type"].replace(",K>", f",{nsweeps}>")), nullable=False)
              for c in gtdb_columns()]
    return pa.schema(fields, metadata={b"flowgt_schema_version": SCHEMA_VERSION.encode()})


def _fixed_list(values: NDArrayAny, typ: pa.DataType) -> pa.Array:
    """A (nested) fixed-size-list Arrow array of ``typ`` from an ``(E, ...)`` numpy array."""
    if not pa.types.is_fixed_size_list(typ):
        return pa.array(values, type=typ)
    n = values.shape[0]
    inner = _fixed_list(values.reshape((n * typ.list_size,) + values.shape[2:])
                        if values.ndim > 2 else values.reshape(-1), typ.value_type)
    return pa.FixedSizeListArray.from_arrays(inner, typ.list_size)


def batch_to_table(batch: EntryBatch, point_offset: NDArrayInt, nsweeps: int) -> pa.Table:
    """The index rows of ``batch`` with its entries' first point rows ``point_offset`` ``(E,)``."""
    schema = index_arrow_schema(nsweeps)
    e = len(batch)
    cols: dict[str, Any] = {f: getattr(batch, f) for f in EntryBatch.ENTRY_FIELDS}
    cols["motion"] = batch.motion.reshape(e, nsweeps, 16)
    cols["num_points"] = batch.num_points_sweep.sum(axis=1).astype(np.int32)
    cols["point_offset"] = np.asarray(point_offset, dtype=np.int64)
    arrays = []
    for fld in schema:
        v = cols[fld.name]
        if pa.types.is_string(fld.type):
            arrays.append(pa.array([str(x) for x in v], type=pa.string()))
        else:
            arrays.append(_fixed_list(np.ascontiguousarray(v), fld.type))
    return pa.Table.from_arrays(arrays, schema=schema)


def column_numpy(table: pa.Table, name: str) -> NDArrayAny:
    """A column of the index as numpy: ``(E, ...)`` for fixed-size lists, ``(E,)`` object for strings."""
    arr = table.column(name).combine_chunks()
    shape = [len(arr)]
    typ = arr.type
    while pa.types.is_fixed_size_list(typ):
        shape.append(typ.list_size)
        typ = typ.value_type
    if pa.types.is_string(typ):
        return np.array(arr.to_pylist(), dtype=object)
    flat = arr
    while pa.types.is_fixed_size_list(flat.type):
        flat = flat.flatten()
    out: NDArrayAny = flat.to_numpy(zero_copy_only=False).reshape(shape)
    return out


# ---------------------------------------------------------------- writing

class _PointsWriter:
    """Writes the point arrays as a zipped Zarr group, one whole shard at a time.

    zarr encodes each shard into a memory store; the bytes go straight into the zip and are
    dropped, so the writer holds one shard per array in memory and writes every byte once.
    """

    def __init__(self, path: Path, total: int) -> None:
        import zarr
        import zarr.storage

        self.mem: dict[str, Any] = {}
        self.zip = ZipZarrWriter(path, align=ZIP_ALIGN)
        self.group = zarr.open_group(zarr.storage.MemoryStore(self.mem), mode="w",
                                     attributes={"format": GTDB_FORMAT, "schema_version": SCHEMA_VERSION})
        self.total = total
        self.arrays: dict[str, Any] = {}
        self.bufs: dict[str, NDArrayAny] = {}
        # Small databases get small chunks (a chunk is stored whole, padded at the end).
        chunk = min(CHUNK_ROWS, max(MIN_CHUNK_ROWS, 1 << max(0, total - 1).bit_length()))
        shard = min(SHARD_ROWS, -(-max(total, 1) // chunk) * chunk)
        for spec in gtdb_arrays():
            tail = tuple(spec["shape"][1:])
            self.arrays[spec["name"]] = self.group.create_array(
                spec["name"], shape=(total,) + tail, shards=(shard,) + tail, chunks=(chunk,) + tail,
                dtype=spec["dtype"], compressors=None, filters=None,
                fill_value=False if spec["dtype"] == "bool" else 0, config={"write_empty_chunks": True})
            self.bufs[spec["name"]] = np.empty((shard,) + tail, dtype=spec["dtype"])
        self.shard = shard
        self.chunk = chunk
        self.fill = 0
        self.written = 0
        self._drain()

    def _drain(self) -> None:
        for key in sorted(self.mem):
            self.zip.put(key, self.mem.pop(key).to_bytes())

    def append(self, batch: EntryBatch) -> None:
        n, i = batch.num_points, 0
        while i < n:
            take = min(self.shard - self.fill, n - i)
            for name, buf in self.bufs.items():
                buf[self.fill:self.fill + take] = getattr(batch, name)[i:i + take]
            self.fill += take
            i += take
            if self.fill == self.shard:
                self._flush()

    def _flush(self) -> None:
        for name, buf in self.bufs.items():
            self.arrays[name][self.written:self.written + self.fill] = buf[:self.fill]
        self.written += self.fill
        self.fill = 0
        self._drain()

    def finish(self) -> None:
        if self.fill:
            self._flush()
        self._drain()
        self.zip.close()
        if self.written != self.total:
            raise RuntimeError(f"wrote {self.written} points, expected {self.total}")


def write_gtdb(dst: Path, batches: Sequence[Path], nsweeps: int, meta: dict[str, Any]) -> dict[str, Any]:
    """Assemble a GT database folder ``dst`` from part files (``.npz`` of :class:`EntryBatch`).

    Args:
        dst: the folder to create (``OUT/.gtdb-tmp/gtdb``); replaced if it exists.
        batches: part files in order (entries keep this order).
        nsweeps: ``K`` of the build.
        meta: manifest fields other than counts and files (``config``, ``build``).

    Returns:
        The manifest (also written as ``dst/manifest.json``, last).
    """
    remove_path(dst)
    dst.mkdir(parents=True)
    counts = [int(np.load(p, allow_pickle=False)["num_points_sweep"].sum()) for p in batches]
    total = int(sum(counts))
    writer = _PointsWriter(dst / POINTS_NAME, total)
    tables = []
    offset = 0
    by_class: dict[str, int] = {}
    try:
        for path in batches:
            batch = load_part(path)
            n_sweep = batch.num_points_sweep.sum(axis=1).astype(np.int64)
            starts = offset + np.cumsum(n_sweep) - n_sweep
            tables.append(batch_to_table(batch, starts, nsweeps))
            writer.append(batch)
            offset += int(n_sweep.sum())
            for c in batch.class_name:
                by_class[str(c)] = by_class.get(str(c), 0) + 1
        writer.finish()
    except BaseException:
        writer.zip.abort()
        raise
    table = pa.concat_tables(tables) if tables else index_arrow_schema(nsweeps).empty_table()
    write_parquet_atomic(table, dst / INDEX_NAME)
    manifest = {
        "format": GTDB_FORMAT, "schema_version": SCHEMA_VERSION, "software": {"nusc_flowgt": __version__},
        **meta,
        "layout": {"shard_rows": writer.shard, "chunk_rows": writer.chunk},
        "counts": {"samples": int(meta.get("counts", {}).get("samples", 0)), "entries": int(table.num_rows),
                   "points": total, "entries_by_class": dict(sorted(by_class.items()))},
        "files": {name: {"bytes": (dst / name).stat().st_size, DIGEST: digest}
                  for name, digest in ((INDEX_NAME, file_digest(dst / INDEX_NAME)), (POINTS_NAME, writer.zip.digest))},
    }
    write_atomic(dst / MANIFEST_NAME, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())
    return manifest


def save_part(batch: EntryBatch, path: Path) -> None:
    """Write an :class:`EntryBatch` as an uncompressed ``.npz`` under a temporary name, then rename it."""
    tmp = path.with_name(f".tmp-{path.name}")
    with open(tmp, "wb") as f:
        np.savez(f, **{k: getattr(batch, k) for k in EntryBatch.ENTRY_FIELDS + EntryBatch.POINT_FIELDS})
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_part(path: Path) -> EntryBatch:
    """Read a part written by :func:`save_part` (no pickles)."""
    with np.load(path, allow_pickle=False) as z:
        return EntryBatch(**{k: z[k] for k in EntryBatch.ENTRY_FIELDS + EntryBatch.POINT_FIELDS})


# ---------------------------------------------------------------- reading

class _Segmented:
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


def _mmap_arrays(path: Path) -> tuple[dict[str, _Segmented], mmap.mmap] | None:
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
        out[name] = _Segmented(views or [np.zeros((0,) + shape[1:], dtype)], shard_rows)
    return out, mm


def _zarr_arrays(path: Path) -> dict[str, _Segmented]:
    """The point arrays read whole through zarr (the reference reader; in memory)."""
    import zarr
    import zarr.storage

    store = zarr.storage.ZipStore(path, mode="r")
    try:
        g = zarr.open_group(store, mode="r")
        # the schema's members are arrays (cast: zarr types a member as array or group)
        return {s["name"]: _Segmented([np.asarray(cast("zarr.Array[Any]", g[s["name"]])[...])], 1 << 62)
                for s in gtdb_arrays()}
    finally:
        store.close()


def gtdb_dir(out: Path | str) -> Path:
    """``OUT/gtdb``."""
    return Path(out) / GTDB_DIR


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
        mapped = _mmap_arrays(root / POINTS_NAME) if self._use_mmap else None
        if mapped is not None:
            self._points, self._mm = mapped
        else:
            self._points = _zarr_arrays(root / POINTS_NAME)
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


# ---------------------------------------------------------------- validation

def validate_gtdb(out: Path | str) -> list[str]:
    """Check ``OUT/gtdb`` against ``data_schema/v3/gtdb.json``, its manifest's checksums and counts,
    and its own consistency (offsets, per-sweep counts, ``flow == motion @ p - p``, memory-mapped
    reads equal zarr's).

    Returns:
        Problems, one line each, paths relative to ``OUT``; empty when the database is valid.
    """
    out = Path(out)
    root = gtdb_dir(out)
    rel = GTDB_DIR
    manifest, problems = read_json_object(root / MANIFEST_NAME, f"{rel}/{MANIFEST_NAME}",
                                          f"{rel}/ holds no finished GT database (rerun flowgt build-gtdb)")
    if manifest is None:
        return problems
    if manifest.get("format") != GTDB_FORMAT or manifest.get("schema_version") != SCHEMA_VERSION:
        problems.append(f"{rel}/{MANIFEST_NAME}: format/schema_version {manifest.get('format')!r}/"
                        f"{manifest.get('schema_version')!r}, expected {GTDB_FORMAT!r}/{SCHEMA_VERSION!r}")
    problems += json_field_problems(manifest, load_schema("gtdb")["manifest_fields"], f"{rel}/{MANIFEST_NAME}")
    if problems:
        return problems
    for name in (INDEX_NAME, POINTS_NAME):
        path, want = root / name, manifest["files"].get(name, {})
        if not path.is_file():
            problems.append(f"{rel}/{name}: missing")
        elif path.stat().st_size != want.get("bytes") or file_digest(path) != want.get(DIGEST):
            problems.append(f"{rel}/{name}: size or {DIGEST} checksum differs from the manifest "
                            "(corrupted or replaced)")
    if problems:
        return problems
    k = int(manifest["build"]["nsweeps"])
    try:
        table = pq.read_table(root / INDEX_NAME)
    except Exception as err:  # noqa: BLE001 - any read failure is a problem to report
        return [f"{rel}/{INDEX_NAME}: cannot be read as Parquet ({err})"]
    expected = index_arrow_schema(k)
    if table.schema.names != expected.names:
        return [f"{rel}/{INDEX_NAME}: columns {table.schema.names} differ from the schema's {expected.names}"]
    for fld in expected:
        if not table.schema.field(fld.name).type.equals(fld.type):
            problems.append(f"{rel}/{INDEX_NAME}: column '{fld.name}' has type "
                            f"{table.schema.field(fld.name).type}, schema says {fld.type}")
    if problems:
        return problems
    e = table.num_rows
    nps = column_numpy(table, "num_points_sweep").astype(np.int64)
    num = column_numpy(table, "num_points").astype(np.int64)
    off = column_numpy(table, "point_offset")
    total = int(nps.sum())
    if e != manifest["counts"]["entries"] or total != manifest["counts"]["points"]:
        problems.append(f"{rel}/{INDEX_NAME}: {e} entries / {total} points, manifest says "
                        f"{manifest['counts']['entries']} / {manifest['counts']['points']}")
    if not np.array_equal(num, nps.sum(axis=1)):
        problems.append(f"{rel}/{INDEX_NAME}: num_points differs from the sum of num_points_sweep")
    if not np.array_equal(off, np.cumsum(num) - num):
        problems.append(f"{rel}/{INDEX_NAME}: point_offset is not contiguous over the entries")
    import zarr
    import zarr.storage

    try:
        store = zarr.storage.ZipStore(root / POINTS_NAME, mode="r")
        group = zarr.open_group(store, mode="r")
    except Exception as err:  # noqa: BLE001
        return problems + [f"{rel}/{POINTS_NAME}: cannot be opened as a zipped Zarr group ({err})"]
    try:
        arrays: dict[str, Any] = {}
        for spec in gtdb_arrays():
            want_shape = tuple(total if d == "P" else int(d) for d in spec["shape"])
            try:
                # a member named by the schema is an array (cast: a group there fails on .dtype below)
                arr = cast("zarr.Array[Any]", group[spec["name"]])
            except KeyError:
                problems.append(f"{rel}/{POINTS_NAME}: array '{spec['name']}' missing")
                continue
            if np.dtype(arr.dtype) != np.dtype(spec["dtype"]) or tuple(arr.shape) != want_shape:
                problems.append(f"{rel}/{POINTS_NAME}: array '{spec['name']}' is {arr.dtype} {tuple(arr.shape)}, "
                                f"schema says {spec['dtype']} {want_shape}")
                continue
            arrays[spec["name"]] = arr
        if problems:
            return problems
        mapped = _mmap_arrays(root / POINTS_NAME)
        if mapped is None:
            problems.append(f"{rel}/{POINTS_NAME}: shards are not contiguous uncompressed blocks "
                            "(GTDatabase would read it whole into memory)")
        try:
            problems += _check_points(rel, arrays, mapped[0] if mapped else None, table, k, total,
                                      int(manifest["layout"]["shard_rows"]))
        except Exception as err:  # noqa: BLE001 - a damaged file is a problem to report, not a crash
            problems.append(f"{rel}/{POINTS_NAME}: cannot be read ({type(err).__name__}: {err})")
    finally:
        store.close()
    return problems


def _check_points(rel: str, arrays: dict[str, Any], views: dict[str, _Segmented] | None, table: pa.Table,
                  k: int, total: int, step: int) -> list[str]:
    """Content checks of the point arrays, one shard of rows at a time (bounded memory): sorted by
    sweep inside each entry, per-sweep counts, ``flow == motion @ p - p``, memory map == zarr."""
    problems: list[str] = []
    e = table.num_rows
    nps = column_numpy(table, "num_points_sweep").astype(np.int64)
    ends = np.cumsum(nps.sum(axis=1))
    motion = column_numpy(table, "motion").reshape(e, k, 4, 4).astype(np.float64)
    motion_valid = column_numpy(table, "motion_valid")
    counts = np.zeros(e * k, np.int64)
    last_key = -1
    worst = 0.0
    mismatched: set[str] = set()
    for a in range(0, total, max(step, 1)):
        b = min(total, a + step)
        data = {name: np.asarray(arr[a:b]) for name, arr in arrays.items()}
        if views is not None:
            rows = np.arange(a, b)
            mismatched |= {n for n, ref in data.items() if not np.array_equal(views[n].take(rows), ref)}
        entry = np.searchsorted(ends, np.arange(a, b), side="right")
        sw = data["sweep_index"].astype(np.int64)
        if sw.max() >= k:
            return problems + [f"{rel}/{POINTS_NAME}: sweep_index >= K ({k})"]
        key = entry * k + sw
        if key[0] < last_key or np.any(np.diff(key) < 0):
            return problems + [f"{rel}/{POINTS_NAME}: points are not sorted by sweep inside an entry"]
        last_key = int(key[-1])
        counts += np.bincount(key, minlength=e * k)
        t = motion[entry, sw]
        p = data["xyz"].astype(np.float64)
        f = np.einsum("nij,nj->ni", t[:, :3, :3], p) + t[:, :3, 3] - p
        ok = motion_valid[entry, sw] & data["flow_valid"]
        if ok.any():
            worst = max(worst, float(np.abs(f - data["flow"])[ok].max()))
    if not np.array_equal(counts.reshape(e, k), nps):
        problems.append(f"{rel}/{POINTS_NAME}: per-sweep point counts differ from num_points_sweep")
    if worst > FLOW_CHECK_TOL_M:
        problems.append(f"{rel}/{POINTS_NAME}: stored flow differs from motion @ p - p by up to {worst:.4f} m")
    for name in sorted(mismatched):
        problems.append(f"{rel}/{POINTS_NAME}: memory-mapped '{name}' differs from zarr's reading")
    return problems


__all__ = ["GTDatabase", "validate_gtdb", "write_gtdb", "save_part", "load_part", "read_gtdb_manifest",
           "gtdb_dir", "index_arrow_schema", "batch_to_table", "column_numpy", "EntryPoints", "GTDB_DIR",
           "GTDB_FORMAT"]
