"""A Zarr v3 hierarchy written straight into a zip file: a hand-written STORED zip writer (zip64 where
needed), hashed as it is written, and zarr's metadata documents made once per set of arrays."""
from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any, BinaryIO, Final, NamedTuple

from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.io.durable import SyncedWriter
from nusc_flowgt.schema import new_digest


class _HashingWriter(SyncedWriter):
    """A :class:`SyncedWriter` that hashes what it writes.

    Written front to back (:class:`_StoredZip` never seeks), so the digest
    (:data:`~nusc_flowgt.schema.DIGEST`) of the bytes written is the file's, with no second read.
    """

    def __init__(self, f: Any) -> None:
        super().__init__(f)
        self.digest = new_digest()

    def write(self, data: Any) -> int:
        self.digest.update(data)
        return super().write(data)


# CRC-32 of the zip entries (written here, checked by the shard reader): ISA-L's SIMD implementation
# (about 7x zlib's), the same values. Exported (``as crc32``) for the readers.
try:
    from isal.isal_zlib import crc32 as crc32
except ImportError:  # pragma: no cover - isal is a dependency; zlib gives the same numbers, slower
    from zlib import crc32 as crc32

#: Past these, a zip needs zip64 records: entries in the directory, and 32-bit sizes and offsets.
_ZIP64_ENTRIES: Final[int] = 0xFFFF
_ZIP64_LIMIT: Final[int] = 0xFFFFFFFF
#: MS-DOS date and time fields of every entry: 1980-01-01 00:00:00 (the format's epoch).
_DOS_DATE, _DOS_TIME = (1 << 5) | 1, 0
#: Id of the local-header extra field that pads an entry's data to :class:`_StoredZip`'s alignment.
_PAD_EXTRA_ID: Final[int] = 0xD935


def zip_data_offset(f: BinaryIO, header_offset: int, what: str) -> int:
    """Where the data of a zip entry start in the open binary file ``f``: after its local header
    (at ``header_offset``), file name and extra field (``what`` names the entry in the error)."""
    f.seek(header_offset)
    header = f.read(30)
    if len(header) != 30 or header[:4] != b"PK\x03\x04":
        raise FlowGTError(f"{what} has no local zip header: the file is corrupted; run `flowgt validate` on its "
                          "build and rebuild what it names")
    name_len, extra_len = struct.unpack("<HH", header[26:30])
    return header_offset + 30 + int(name_len) + int(extra_len)


class _StoredZip:
    """A zip archive of STORED (uncompressed) entries, written front to back into a forward-only file.

    Each entry's bytes are at hand when it is written, so its local header carries its CRC-32 and
    size (no data descriptor); the central directory follows at :meth:`close`, with zip64 records
    where an offset, a size or the number of entries needs them. Every entry has the same date
    (1980-01-01) and Unix mode 0644, so the archive's bytes depend only on the names and contents.
    Any zip reader opens it (zarr's ``ZipStore`` through :mod:`zipfile`, ``unzip``).

    With ``align > 1`` each entry's data start at a multiple of ``align`` bytes (padding in an extra
    field of the local header, which readers skip), so a memory map of the file can view them as
    typed arrays.
    """

    def __init__(self, f: Any, align: int = 1) -> None:
        self._f = f
        self._align = align
        self._dir: list[tuple[bytes, int, int, int, int]] = []   # name, flags, crc, size, offset

    def put(self, name: str, data: Any) -> None:
        """Append entry ``name`` (a relative path) with bytes ``data``."""
        raw = name.encode("utf-8")
        flags = 0 if name.isascii() else 0x800                   # bit 11: the name is UTF-8
        size = memoryview(data).nbytes
        if size >= _ZIP64_LIMIT:
            raise ValueError(f"zip entry {name} has {size} bytes; entries must stay under 4 GiB")
        crc = crc32(data)
        offset = self._f.tell()
        extra = b""
        if self._align > 1:
            pad = (-(offset + 30 + len(raw) + 4)) % self._align
            extra = struct.pack("<HH", _PAD_EXTRA_ID, pad) + bytes(pad)
        self._f.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, flags, 0, _DOS_TIME, _DOS_DATE, crc, size, size,
                                  len(raw), len(extra)) + raw + extra)
        self._f.write(data)
        self._dir.append((raw, flags, crc, size, offset))

    def close(self) -> None:
        """Write the central directory and the end records (the file stays open)."""
        start = self._f.tell()
        for raw, flags, crc, size, offset in self._dir:
            extra, version = b"", 20
            if offset >= _ZIP64_LIMIT:                           # zip64 extra field: the 64-bit offset
                extra, version, offset = struct.pack("<HHQ", 1, 8, offset), 45, 0xFFFFFFFF
            self._f.write(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, (3 << 8) | version, version, flags, 0,
                                      _DOS_TIME, _DOS_DATE, crc, size, size, len(raw), len(extra), 0, 0, 0,
                                      0o644 << 16, offset) + raw + extra)
        end = self._f.tell()
        count, size = len(self._dir), end - start
        if count >= _ZIP64_ENTRIES or start >= _ZIP64_LIMIT or size >= _ZIP64_LIMIT:
            # zip64 end record and its locator; the classic end record then holds the "see zip64" values
            self._f.write(struct.pack("<IQHHIIQQQQ", 0x06064B50, 44, (3 << 8) | 45, 45, 0, 0, count, count, size,
                                      start))
            self._f.write(struct.pack("<IIQI", 0x07064B50, 0, end, 1))
            count, size, start = 0xFFFF, 0xFFFFFFFF, 0xFFFFFFFF
        self._f.write(struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, count, count, size, start, 0))


class ArrayMeta(NamedTuple):
    """What the ``zarr.json`` of one array records (:meth:`ZipZarrWriter.put_metadata`).

    Attributes:
        shape: the array's shape. chunks: its chunk shape. dtype: numpy name (``"float32"``, ``"bool"``).
        fill: the fill value. codec: the zarr ``BloscCodec``, None for an uncompressed array.
    """

    shape: tuple[int, ...]
    chunks: tuple[int, ...]
    dtype: str
    fill: Any
    codec: Any


#: zarr's metadata documents of a set of arrays (everything but the length of axis 0), per process:
#: zarr takes about 1 ms per array to make them; for other lengths the document is the same but
#: for its ``shape``, and it is serialised as zarr serialises it (``json.dumps`` with zarr's indent).
_ZARR_DOCS: dict[str, dict[str, Any]] = {}


class ZipZarrWriter:
    """A Zarr v3 hierarchy written straight into a zip file, one entry per key, each key once.

    Chunks are encoded here (C order, little endian, Blosc or as they are) and written as they are produced;
    array and group metadata are generated by zarr itself (into a memory store) and written last.
    Entries are STORED in write order (:class:`_StoredZip`), so the bytes depend only on the
    content; their digest is computed as they are written. ``align``: as :class:`_StoredZip`.
    """

    def __init__(self, path: Path, align: int = 1) -> None:
        self.path = path
        self._raw = open(path, "wb")
        self._hashed = _HashingWriter(self._raw)
        self.zf = _StoredZip(self._hashed, align)

    @property
    def digest(self) -> str:
        """Hex :data:`~nusc_flowgt.schema.DIGEST` of the bytes written so far (of the whole file after
        :meth:`close`)."""
        return self._hashed.digest.hexdigest()

    def put(self, key: str, data: bytes) -> None:
        self.zf.put(key, data)

    def put_metadata(self, arrays: dict[str, ArrayMeta],
                     attributes: dict[str, Any]) -> None:
        """Write ``zarr.json`` of the root group and of each array ``name ->`` :class:`ArrayMeta`."""
        import zarr
        import zarr.storage

        kind = json.dumps([[name, list(shape[1:]), list(chunks), dtype, repr(fill), codec and codec.to_dict()]
                           for name, (shape, chunks, dtype, fill, codec) in arrays.items()], sort_keys=True)
        docs = _ZARR_DOCS.get(kind)
        if docs is None:
            store: dict[str, Any] = {}
            group = zarr.open_group(zarr.storage.MemoryStore(store), mode="w", attributes={})
            for name, (shape, chunks, dtype, fill, codec) in arrays.items():
                group.create_array(name, shape=(0,) + tuple(shape[1:]), chunks=chunks, dtype=dtype,
                                   compressors=codec, fill_value=fill)
            docs = _ZARR_DOCS.setdefault(kind, {key: json.loads(store[key].to_bytes()) for key in store})
        indent = zarr.config.get("json_indent")
        for key in sorted(docs):
            doc = dict(docs[key])
            if key == "zarr.json":
                doc["attributes"] = attributes
            else:
                doc["shape"] = list(arrays[key[:-len("/zarr.json")]][0])
            self.put(key, json.dumps(doc, allow_nan=True, indent=indent).encode())

    def close(self) -> None:
        """Write the zip's directory, make the file durable and close it."""
        self.zf.close()
        self._hashed.close()

    def abort(self) -> None:
        """Close the file as it is (the caller removes it)."""
        self._hashed.abort()
