"""The GT database on disk (``OUT/gtdb/``): its layout and writing it.

Reading: :mod:`nusc_flowgt.gtdb.reader` (:class:`~nusc_flowgt.gtdb.reader.GTDatabase`); validating:
:mod:`nusc_flowgt.gtdb.validate`.

Layout (described column by column in ``data_schema/v3/gtdb.json``):

* ``gtdb/index.parquet`` - one row per entry (sample x instance), see :class:`EntryBatch`;
* ``gtdb/points.zarr.zip`` - a Zarr v3 group with one array per point field (``xyz``, ``intensity``,
  ``time_lag``, ``sweep_index``, ``flow``, ``flow_valid``), the entries' points one after another.
  Arrays use the sharding codec without compression, so each shard is one contiguous block in the
  (uncompressed) zip and :class:`~nusc_flowgt.gtdb.reader.GTDatabase` memory-maps it: reading an entry copies exactly its
  rows, and DataLoader workers share the pages. zarr alone reads the same file;
* ``gtdb/manifest.json`` - config, counts and the digest (``xxh3_128``) of both files, written last.

The folder is assembled as ``OUT/.gtdb-tmp/gtdb`` and renamed to ``OUT/gtdb`` when complete.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow as pa

from nusc_flowgt import __version__
from nusc_flowgt._types import NDArrayAny, NDArrayInt
from nusc_flowgt.gtdb.entries import EntryBatch
from nusc_flowgt.io import ZipZarrWriter, remove_path, write_atomic, write_parquet_atomic
from nusc_flowgt.schema import DIGEST, SCHEMA_VERSION, arrow_type, file_digest, load_schema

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


def gtdb_dir(out: Path | str) -> Path:
    """``OUT/gtdb``."""
    return Path(out) / GTDB_DIR


__all__ = ["write_gtdb", "save_part", "load_part", "gtdb_dir", "index_arrow_schema", "batch_to_table",
           "column_numpy", "GTDB_DIR", "GTDB_FORMAT"]
