"""Appending rows to one zarr array chunk by chunk: each chunk encoded and written into a
:class:`~nusc_flowgt.io.zipstore.ZipZarrWriter` when it is full."""
from __future__ import annotations

import json
from typing import Any, Final

import numpy as np

from nusc_flowgt._types import NDArrayAny
from nusc_flowgt.io.codec import ShardCodec
from nusc_flowgt.io.zipstore import ZipZarrWriter


#: Samples a per-point staging buffer holds when it grows (:meth:`ChunkStream.reserve`): few, so that
#: the buffer stays small for the CPU caches, at the price of moving the pending rows to the front
#: about every other sample.
_STAGING_SAMPLES: Final[int] = 2
#: Leading bytes of an uncompressed chunk tested before the whole chunk is scanned for all zeros.
_FILL_PROBE_BYTES: Final[int] = 4096


#: The encoding of an all-zero chunk per (codec configuration, dtype, shape), per process: made once
#: rather than again for every array of every scene's shard.
_FILL_ENCODINGS: dict[tuple[str, str, tuple[int, ...]], bytes] = {}


def _fill_encoding(encoder: Any, block: NDArrayAny) -> bytes:
    """``encoder.encode`` of an all-zero array like ``block`` (a numcodecs codec: its config is the key)."""
    key = (json.dumps(encoder.get_config(), sort_keys=True), block.dtype.str, block.shape)
    enc = _FILL_ENCODINGS.get(key)
    if enc is None:
        enc = _FILL_ENCODINGS.setdefault(key, bytes(encoder.encode(np.zeros_like(block))))
    return enc


class ChunkStream:
    """Appends rows to one array along axis 0, encoding and writing each chunk when it is full.

    The rows not yet written (fewer than a chunk) wait at the front of a staging buffer. A caller may
    also produce a sample's rows right behind them (:meth:`reserve`, then :meth:`append` of that view):
    full chunks are then encoded from where they lie, with no copy. A chunk whose values all equal
    the fill value is not written (zarr reads it as the fill value).
    """

    def __init__(self, out: ZipZarrWriter, name: str, trailing: tuple[int, ...], dtype: np.dtype[Any], chunk: int,
                 codec: ShardCodec, fill: Any) -> None:
        self.out, self.name, self.chunk, self.fill_value = out, name, chunk, fill
        self.trailing = trailing
        self.dtype = np.dtype(dtype)
        self.encoder = codec.encoder(self.dtype, name)
        self.buf = np.full((chunk,) + trailing, fill, dtype=self.dtype.newbyteorder("<"))
        self.start = 0          # the pending rows are buf[start : start + fill]
        self.fill = 0
        self.n_chunks = 0
        self.suffix = "/0" * len(trailing)
        self._fill_encoded: bytes | None = None   # the encoding of an all-fill chunk (compressed arrays)

    def _to_front(self) -> None:
        """Move the pending rows to the front of the staging buffer."""
        if self.start:
            self.buf[:self.fill] = self.buf[self.start:self.start + self.fill]
            self.start = 0

    def reserve(self, n: int) -> NDArrayAny:
        """A writable ``(n, ...)`` view of the staging rows right after the pending ones; fill (a leading
        part of) it, then pass that part to :meth:`append`. Valid until the next ``reserve`` or ``append``.

        The buffer holds a few samples: the pending rows move to its front only when the next sample
        does not fit behind them (not after every sample)."""
        if self.start + self.fill + n > self.buf.shape[0]:
            self._to_front()
            need = self.fill + n
            if need > self.buf.shape[0]:
                grown = np.empty((max(_STAGING_SAMPLES * need, 2 * self.buf.shape[0]),) + self.trailing,
                                 dtype=self.buf.dtype)
                grown[:self.fill] = self.buf[:self.fill]
                self.buf = grown
        at = self.start + self.fill
        return self.buf[at:at + n]

    def append(self, rows: NDArrayAny) -> None:
        n = rows.shape[0]
        at = self.start + self.fill
        if n and rows.dtype == self.buf.dtype and at + n <= self.buf.shape[0] \
                and rows.ctypes.data == self.buf[at:].ctypes.data:
            # Rows produced in place (reserve): encode the full chunks where they lie, keep the rest.
            self.fill += n
            full = self.fill // self.chunk
            for c in range(full):
                a = self.start + c * self.chunk
                self._write(self.buf[a:a + self.chunk])
            self.start += full * self.chunk
            self.fill -= full * self.chunk
            return
        self._to_front()
        i = 0
        while i < n:
            if self.fill == 0 and n - i >= self.chunk and rows.dtype == self.buf.dtype:
                self._write(np.ascontiguousarray(rows[i:i + self.chunk]))  # a whole chunk: no copy into buf
                i += self.chunk
                continue
            take = min(self.chunk - self.fill, n - i)
            self.buf[self.fill:self.fill + take] = rows[i:i + take]
            self.fill += take
            i += take
            if self.fill == self.chunk:
                self._write(self.buf[:self.chunk])
                self.fill = 0

    def _write(self, block: NDArrayAny) -> None:
        # Skip a chunk that is all fill value (the fill is 0 / False: compare the bytes, so -0.0 is kept).
        # Compressed: the encoding is a function of the bytes and lossless, so a chunk is all fill exactly
        # when its encoding equals that of an all-fill chunk (no scan of the chunk). Uncompressed: only a
        # chunk whose first bytes are all 0 is scanned.
        data = self.encoder.encode(block)
        if self.encoder.clevel == 0:
            is_fill = not block.reshape(-1).view(np.uint8)[:_FILL_PROBE_BYTES].any() \
                and not block.view(np.uint8).any()
        else:
            if self._fill_encoded is None:
                self._fill_encoded = _fill_encoding(self.encoder, block)
            is_fill = data == self._fill_encoded
        if not is_fill:
            self.out.put(f"{self.name}/c/{self.n_chunks}{self.suffix}", data)
        self.n_chunks += 1

    def finish(self) -> int:
        """Write the last partial chunk; returns the number of rows."""
        total = self.n_chunks * self.chunk + self.fill
        self._to_front()                     # the buffer never holds fewer than a chunk of rows
        if self.fill:
            block = self.buf[:self.chunk]
            block[self.fill:] = self.fill_value  # zarr stores edge chunks at full size
            self._write(block)
            self.fill = 0
        return total
