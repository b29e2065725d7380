"""The shards' codec policy: chunking, Blosc compressor and shuffle filter of each array, and the
arrays stored uncompressed."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from nusc_flowgt._types import NDArrayAny, NDArrayU8
from nusc_flowgt.errors import FlowGTError


#: Blosc shuffle filter of the per-point arrays under ``ShardCodec.shuffle_policy="by-array"``: for
#: each, the fastest filter that also compresses best with lz4 on nuScenes-scale data (measured by
#: bench/bench_build.py's data): byte shuffle for coordinates, bit shuffle for intensities and segment
#: codes, none for flows (mostly exact zeros), instance indices and sweep indices / flags (long runs).
SHUFFLE_BY_ARRAY: Final[dict[str, str]] = {
    "xyz": "shuffle", "intensity": "bitshuffle", "sweep_index": "noshuffle", "instance": "noshuffle",
    "segment": "bitshuffle", "flow_valid": "noshuffle", "flow": "noshuffle"}
#: Accepted ``ShardCodec.shuffle_policy`` values.
SHUFFLE_POLICIES: Final[tuple[str, ...]] = ("by-array", "by-size")
#: Arrays a shard stores uncompressed by default: the float32 coordinates. Their low mantissa bytes
#: are noise (every sweep but the keyframe is moved to W), so Blosc-lz4 with byte shuffle takes only
#: about a fifth of their bytes away, at about a ninth of a build's CPU time and a decompression at
#: every read (bench/bench_build.py). Shards stay under 0.75x the input bytes (the size target).
UNCOMPRESSED_ARRAYS: Final[tuple[str, ...]] = ("xyz",)


class _Uncompressed:
    """The chunk "encoder" of an uncompressed array: its bytes as they lie (``encode`` returns a
    ``uint8`` view, no copy); ``clevel`` 0 as numcodecs' ``Blosc`` has it."""

    clevel: Final[int] = 0

    @staticmethod
    def encode(block: NDArrayAny) -> NDArrayU8:
        return np.ascontiguousarray(block).reshape(-1).view(np.uint8)


@dataclass(frozen=True)
class ShardCodec:
    """How shard arrays are chunked and compressed (recorded in the build config).

    Attributes:
        point_chunk: rows per chunk of the per-point arrays.
        instance_chunk: rows per chunk of the per-instance and per-sample arrays.
        cname: Blosc compressor name (``lz4``, ``zstd``, ...).
        clevel: Blosc compression level 0-9.
        shuffle_policy: Blosc shuffle filter of each array: ``"by-array"`` (:data:`SHUFFLE_BY_ARRAY`
            for the per-point arrays, else ``"by-size"``) or ``"by-size"`` (byte shuffle for
            multi-byte types, bit shuffle for 1-byte types).
        uncompressed: arrays stored without Blosc (zarr codec ``bytes`` alone), default
            :data:`UNCOMPRESSED_ARRAYS`; ``()`` compresses every array.
    """

    point_chunk: int = 1 << 17
    instance_chunk: int = 1 << 12
    cname: str = "lz4"
    clevel: int = 5
    shuffle_policy: str = "by-array"
    uncompressed: tuple[str, ...] = UNCOMPRESSED_ARRAYS

    def __post_init__(self) -> None:
        if self.shuffle_policy not in SHUFFLE_POLICIES:
            raise FlowGTError(f"shard shuffle policy {self.shuffle_policy!r}: use one of {', '.join(SHUFFLE_POLICIES)}")
        object.__setattr__(self, "uncompressed", tuple(self.uncompressed))  # a list when read from JSON

    def shuffle(self, dtype: np.dtype[Any], name: str | None = None) -> str:
        """Blosc shuffle of array ``name`` of type ``dtype`` (``shuffle``, ``bitshuffle`` or ``noshuffle``)."""
        if self.shuffle_policy == "by-array" and name in SHUFFLE_BY_ARRAY:
            return SHUFFLE_BY_ARRAY[name]
        return "bitshuffle" if np.dtype(dtype).itemsize == 1 else "shuffle"

    def zarr_codec(self, dtype: np.dtype[Any], name: str | None = None) -> Any:
        """The zarr ``BloscCodec`` recorded in an array's metadata; None for an uncompressed array."""
        from zarr.codecs import BloscCname, BloscCodec, BloscShuffle

        if name in self.uncompressed:
            return None
        # the names as zarr's enums (what BloscCodec turns its string arguments into)
        return BloscCodec(cname=BloscCname(self.cname), clevel=self.clevel,
                          shuffle=BloscShuffle(self.shuffle(dtype, name)))

    def encoder(self, dtype: np.dtype[Any], name: str | None = None) -> Any:
        """The numcodecs ``Blosc`` that produces the same chunk bytes zarr's ``BloscCodec`` decodes
        (:class:`_Uncompressed` for an uncompressed array)."""
        from numcodecs import Blosc

        if name in self.uncompressed:
            return _Uncompressed()
        mode = {"bitshuffle": Blosc.BITSHUFFLE, "shuffle": Blosc.SHUFFLE, "noshuffle": Blosc.NOSHUFFLE}
        return Blosc(cname=self.cname, clevel=self.clevel, shuffle=mode[self.shuffle(dtype, name)], blocksize=0)
