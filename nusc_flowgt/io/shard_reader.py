"""Reading a shard: :class:`ShardFile` (the layout :class:`~nusc_flowgt.io.shard_writer.ShardWriter`
writes, decoded straight from the zip), zarr itself for any other layout, and a shard's index."""
from __future__ import annotations

import json
import struct
import zipfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Final, NamedTuple, Protocol

import numpy as np
import pyarrow as pa

from nusc_flowgt._types import NDArrayAny, NDArrayBool, NDArrayF32, NDArrayF64, NDArrayI32, NDArrayI64
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.io.zipstore import crc32, zip_data_offset
from nusc_flowgt.schema import shard_arrays


def open_shard(path: Path | str) -> tuple[Any, Any]:
    """Open a shard read-only with zarr alone: ``(zarr.Group, ZipStore)`` (close the store when done)."""
    import zarr
    import zarr.storage

    store = zarr.storage.ZipStore(path, mode="r")
    return zarr.open_group(store, mode="r"), store


class ShardRows(Protocol):
    """What :meth:`ShardFile.open` returns: a :class:`ShardFile`, or the same reads done by zarr."""

    @property
    def attrs(self) -> dict[str, Any]:
        """The root group's attributes."""
        ...

    def rows(self, name: str, start: int, stop: int) -> NDArrayAny:
        """Rows ``start:stop`` of array ``name`` (a new array)."""
        ...

    def close(self) -> None:
        """Close the file."""
        ...


#: The per-instance arrays of a shard's index (:func:`read_shard_index`, :attr:`ShardWriter.index`).
INDEX_ARRAYS: Final[tuple[str, ...]] = ("boxes", "dynamic", "displacement", "annotated", "num_points")


@dataclass(frozen=True, eq=False)
class ShardIndex(Mapping[str, Any]):
    """A shard's attributes and its per-sample and per-instance arrays (everything but the per-point rows
    and the per-(instance, sweep) arrays): what the build's infos are made of.

    ``P`` samples, ``K`` sweeps, ``I`` instances (all samples' instances, sample by sample). Also read by
    schema name, as a mapping ``"attrs"`` / array name -> value (the names of ``data_schema/v3/shard.json``).

    Attributes:
        attrs: the root group's attributes (``sample_tokens``, ``scene_name``, ...), as JSON reads them.
        point_offset, point_count, instance_offset, instance_count: ``(P,)`` int64 rows of each sample.
        num_sweeps: ``(P,)`` int32. sweep_num_points: ``(P, K)`` int32 (0 past ``num_sweeps``).
        sweep_time_lag: ``(P, K)`` float32 s (NaN past ``num_sweeps``). num_dropped_points: ``(P,)`` int32.
        boxes: ``(I, 7)`` float64 keyframe boxes in W. dynamic: ``(I,)`` bool. displacement: ``(I,)``
            float64 m. annotated: ``(I,)`` bool. num_points: ``(I,)`` int32.
    """

    attrs: dict[str, Any]
    point_offset: NDArrayI64
    point_count: NDArrayI64
    instance_offset: NDArrayI64
    instance_count: NDArrayI64
    num_sweeps: NDArrayI32
    sweep_num_points: NDArrayI32
    sweep_time_lag: NDArrayF32
    num_dropped_points: NDArrayI32
    boxes: NDArrayF64
    dynamic: NDArrayBool
    displacement: NDArrayF64
    annotated: NDArrayBool
    num_points: NDArrayI32

    @property
    def sample_tokens(self) -> list[str]:
        """The shard's sample tokens, in shard order."""
        return list(self.attrs["sample_tokens"])

    def __getitem__(self, name: str) -> Any:
        if name not in _INDEX_FIELDS:
            raise KeyError(name)
        return getattr(self, name)

    def __iter__(self) -> Iterator[str]:
        return iter(_INDEX_FIELDS)

    def __len__(self) -> int:
        return len(_INDEX_FIELDS)


#: The fields of :class:`ShardIndex`, its mapping's keys.
_INDEX_FIELDS: Final[tuple[str, ...]] = tuple(f.name for f in fields(ShardIndex))


def read_shard_index(path: Path | str) -> ShardIndex:
    """The :class:`ShardIndex` of a shard file."""
    reader = ShardFile.open(path)
    try:
        names = [spec["name"] for spec in shard_arrays("sample")] + list(INDEX_ARRAYS)
        return ShardIndex(attrs=dict(reader.attrs), **{name: reader.rows(name, 0, _ALL_ROWS) for name in names})
    finally:
        reader.close()


#: A ``stop`` past the end of any array (:meth:`ShardFile.rows` reads to the end).
_ALL_ROWS: Final[int] = 1 << 62


class ChunkLayout(NamedTuple):
    """How one array of a shard lies in its chunks (:meth:`ShardFile.meta`).

    Attributes:
        shape: the array's shape. rows: rows per chunk (chunked along axis 0 only).
        dtype: little-endian numpy dtype. fill: the fill value of chunks never written.
    """

    shape: tuple[int, ...]
    rows: int
    dtype: np.dtype[Any]
    fill: Any


#: The codec pipelines :class:`ShardFile` decodes itself (what :class:`ShardWriter` writes).
_FAST_CODECS: Final[tuple[tuple[str, ...], ...]] = (("bytes", "blosc"), ("bytes",))


class ShardFile:
    """Rows of a shard's arrays, read straight from the zip: the chunk entries are located once, CRC-checked
    and Blosc-decoded (or taken as they are) here, without zarr's per-read machinery (about 4x faster
    for one sample).

    Only the layout :class:`ShardWriter` writes is decoded here (Zarr v3, C order, chunked along axis 0
    only, ``bytes`` little-endian + ``blosc`` codecs or ``bytes`` alone, default ``c/`` chunk keys, STORED
    zip entries);
    :meth:`open` falls back to zarr for anything else. The last decoded chunk of each array is kept,
    so reading the samples of a shard in order decodes each chunk once.

    Args:
        path: a ``.zarr.zip`` shard.

    Raises:
        ValueError: the shard's layout is not the one described above (use zarr instead).
    """

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._f = open(self.path, "rb")
        try:
            self._zip = zipfile.ZipFile(self._f)
            self._entries = {i.filename: i for i in self._zip.infolist()}
            if any(i.compress_type != zipfile.ZIP_STORED for i in self._entries.values()):
                raise ValueError(f"{self.path}: compressed zip entries")
        except BaseException:
            self._f.close()
            raise
        self._starts: dict[str, int] = {}
        self._meta: dict[str, ChunkLayout] = {}
        self._blosc: dict[str, bool] = {}
        self._last: dict[str, tuple[int, NDArrayAny]] = {}
        self._attrs: dict[str, Any] | None = None

    @classmethod
    def open(cls, path: Path | str) -> ShardRows:
        """A :class:`ShardFile`, or a zarr-backed reader with the same ``rows`` / ``attrs`` / ``close``."""
        try:
            reader = cls(path)
        except (ValueError, zipfile.BadZipFile):
            return _ZarrShard(path)
        try:
            reader.attrs  # noqa: B018 - parse the root metadata now, so a foreign layout falls back here
            for spec in shard_arrays("point") + shard_arrays("instance") + shard_arrays("sample"):
                reader.meta(spec["name"])
        except (ValueError, KeyError):
            reader.close()
            return _ZarrShard(path)
        return reader

    def _bytes(self, key: str) -> bytes | None:
        """The bytes of entry ``key`` (None if there is none), checked against its CRC-32."""
        info = self._entries.get(key)
        if info is None:
            return None
        start = self._starts.get(key)
        if start is None:                        # the data follow the local header and its name / extra
            start = self._starts[key] = zip_data_offset(self._f, info.header_offset, f"{self.path}: entry {key}")
        self._f.seek(start)
        data = self._f.read(info.file_size)
        if len(data) != info.file_size or crc32(data) != info.CRC:
            raise FlowGTError(f"{self.path}: entry {key} fails its CRC-32 check: the file is corrupted; "
                              "run `flowgt validate` on the build and rebuild what it names")
        return data

    @property
    def attrs(self) -> dict[str, Any]:
        """The root group's attributes."""
        if self._attrs is None:
            raw = self._bytes("zarr.json")
            if raw is None:
                raise ValueError(f"{self.path}: no zarr.json")
            doc = json.loads(raw)
            if doc.get("zarr_format") != 3 or doc.get("node_type") != "group":
                raise ValueError(f"{self.path}: not a Zarr v3 group")
            self._attrs = dict(doc.get("attributes", {}))
        return self._attrs

    def meta(self, name: str) -> ChunkLayout:
        """The :class:`ChunkLayout` of array ``name``."""
        if name not in self._meta:
            raw = self._bytes(f"{name}/zarr.json")
            if raw is None:
                raise KeyError(f"{self.path}: no array {name!r}")
            doc = json.loads(raw)
            shape = tuple(int(d) for d in doc["shape"])
            chunks = tuple(int(d) for d in doc["chunk_grid"]["configuration"]["chunk_shape"])
            codecs = doc.get("codecs", [])
            if (doc.get("node_type") != "array" or doc["chunk_grid"].get("name") != "regular"
                    or chunks[1:] != shape[1:] or tuple(c.get("name") for c in codecs) not in _FAST_CODECS
                    or codecs[0].get("configuration", {}).get("endian", "little") != "little"
                    or doc.get("chunk_key_encoding") != {"name": "default", "configuration": {"separator": "/"}}
                    or doc.get("storage_transformers")):
                raise ValueError(f"{self.path}: array {name} has a layout this reader does not decode")
            dtype = np.dtype(doc["data_type"]).newbyteorder("<")
            self._meta[name] = ChunkLayout(shape, chunks[0], dtype, doc.get("fill_value", 0))
            self._blosc[name] = len(codecs) == 2
        return self._meta[name]

    def _chunk(self, name: str, c: int) -> NDArrayAny:
        last = self._last.get(name)
        if last is not None and last[0] == c:
            return last[1]
        shape, rows, dtype, fill = self.meta(name)
        raw = self._bytes(f"{name}/c/{c}" + "/0" * (len(shape) - 1))
        if raw is None:                          # never written: all fill value
            arr = np.full((rows,) + shape[1:], fill, dtype=dtype)
        elif self._blosc[name]:
            from numcodecs import blosc

            arr = np.frombuffer(blosc.decompress(raw), dtype=dtype).reshape((rows,) + shape[1:])
        else:
            arr = np.frombuffer(raw, dtype=dtype).reshape((rows,) + shape[1:])
        self._last[name] = (c, arr)
        return arr

    def rows(self, name: str, start: int, stop: int) -> NDArrayAny:
        """Rows ``start:stop`` of array ``name`` (a new array)."""
        shape, rows, dtype, _ = self.meta(name)
        stop = min(stop, shape[0])
        out = np.empty((max(stop - start, 0),) + shape[1:], dtype=dtype.newbyteorder("="))
        i = start
        while i < stop:
            c = i // rows
            j = min(stop, (c + 1) * rows)
            out[i - start:j - start] = self._chunk(name, c)[i - c * rows:j - c * rows]
            i = j
        return out

    def close(self) -> None:
        """Close the file."""
        self._last.clear()
        self._zip.close()
        self._f.close()


class _ZarrShard:
    """:class:`ShardFile`'s interface over zarr itself (any layout zarr reads)."""

    def __init__(self, path: Path | str) -> None:
        self._group, self._store = open_shard(path)
        self.attrs = dict(self._group.attrs)

    def rows(self, name: str, start: int, stop: int) -> NDArrayAny:
        return np.asarray(self._group[name][start:stop])

    def close(self) -> None:
        self._store.close()


#: What reading a damaged (truncated, overwritten) file raises in zipfile, struct, json, pyarrow, zarr or
#: numcodecs; the readers turn these into a FlowGTError naming the file. Programming errors
#: (NameError, TypeError, AttributeError) are not among them.
DAMAGED_FILE_ERRORS: Final[tuple[type[BaseException], ...]] = (
    OSError, ValueError, KeyError, IndexError, EOFError, RuntimeError, struct.error, zipfile.BadZipFile,
    pa.ArrowException)
