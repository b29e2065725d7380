"""What a caller hands a build: :class:`BuildConfig` (everything that decides its bytes besides the
input data) and the :class:`BuildProgress` events it reports."""
from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.gt import GTConfig
from nusc_flowgt.io.codec import ShardCodec
from nusc_flowgt.schema import canonical_json, shard_arrays

BLOSC_CNAMES: tuple[str, ...] = ("lz4", "lz4hc", "zstd", "zlib", "blosclz")


@dataclass(frozen=True)
class BuildConfig:
    """Everything that determines a build's bytes besides the input data (recorded in the manifest).

    Attributes:
        nsweeps: ``K``, sweeps per keyframe sample (walking ``prev``; 1..255).
        gt: ground-truth options (:class:`nusc_flowgt.gt.GTConfig`).
        codec: shard chunking and compression (:class:`nusc_flowgt.io.ShardCodec`).
    """

    nsweeps: int = 10
    gt: GTConfig = field(default_factory=GTConfig)
    codec: ShardCodec = field(default_factory=ShardCodec)

    def __post_init__(self) -> None:
        if not isinstance(self.nsweeps, (int, np.integer)) or not 1 <= int(self.nsweeps) <= 255:
            raise FlowGTError(f"--nsweeps must be an integer from 1 to 255, got {self.nsweeps!r}")
        if self.codec.point_chunk < 1 or self.codec.instance_chunk < 1:
            raise FlowGTError("shard chunk sizes must be >= 1")
        if self.codec.cname not in BLOSC_CNAMES or not 0 <= self.codec.clevel <= 9:
            raise FlowGTError(f"shard compression {self.codec.cname!r} level {self.codec.clevel}: use one of "
                              f"{', '.join(BLOSC_CNAMES)} with a level from 0 to 9")
        names = [spec["name"] for spec in shard_arrays("point")]
        unknown = sorted(set(self.codec.uncompressed) - set(names))
        if unknown:
            raise FlowGTError(f"codec.uncompressed names {', '.join(unknown)}: only per-point arrays can be stored "
                              f"uncompressed ({', '.join(names)})")

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (as stored in the manifest)."""
        codec = dataclasses.asdict(self.codec)
        codec["uncompressed"] = list(codec["uncompressed"])
        return {"nsweeps": int(self.nsweeps), "gt": dataclasses.asdict(self.gt), "codec": codec}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "BuildConfig":
        """Inverse of :meth:`to_dict`. A codec without ``uncompressed`` (builds from before that option)
        compressed every array; a ``gt`` without ``box_margin_below`` enlarged the bottom face by
        ``box_margin`` (:meth:`nusc_flowgt.gt.GTConfig.from_dict`)."""
        codec = {"uncompressed": (), **d["codec"]}
        return cls(nsweeps=int(d["nsweeps"]), gt=GTConfig.from_dict(d["gt"]), codec=ShardCodec(**codec))

    def sha256(self) -> str:
        """sha256 of :meth:`to_dict` as canonical JSON."""
        return hashlib.sha256(canonical_json(self.to_dict()).encode()).hexdigest()


@dataclass(frozen=True)
class BuildProgress:
    """A progress event: ``stage`` is ``tables``, ``plan``, ``preflight``, ``build`` or ``infos``;
    ``done``/``total`` count samples in ``build`` (scenes elsewhere)."""

    stage: str
    done: int
    total: int
    scene: str = ""


ProgressFn = Callable[[BuildProgress], None]
