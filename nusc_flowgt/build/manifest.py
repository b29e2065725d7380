"""A finished build's record, ``manifest.json`` (keys in ``data_schema/v3/manifest.json``):
:class:`Manifest`, what :func:`nusc_flowgt.build.build_infos` returns, and its parts."""
from __future__ import annotations

import json
from dataclasses import dataclass, fields
from importlib import metadata
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow as pa

from nusc_flowgt import __version__
from nusc_flowgt.build.config import BuildConfig
from nusc_flowgt.schema import BUILD_FORMAT, DIGEST, SCHEMA_VERSION


def _record(entry: Any) -> dict[str, Any]:
    """A manifest record of a dataclass: its fields in declaration order (the order written), ``digest``
    under the name :data:`~nusc_flowgt.schema.DIGEST`, tuples as lists."""
    out: dict[str, Any] = {}
    for f in fields(entry):
        value = getattr(entry, f.name)
        out[DIGEST if f.name == "digest" else f.name] = list(value) if isinstance(value, tuple) else value
    return out


@dataclass(frozen=True)
class ShardEntry:
    """One shard of the manifest's ``shards`` list (keys in ``data_schema/v3/manifest.json``)."""

    scene: str
    split: str
    path: str
    digest: str
    bytes: int
    samples: int
    points: int
    instances: int
    dropped_nan_points: int
    input_bytes: int
    skip: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        """The manifest's record (key order as written)."""
        return _record(self)


@dataclass(frozen=True)
class InfosEntry:
    """One infos file of the manifest's ``infos`` list."""

    split: str
    path: str
    digest: str
    samples: int

    def to_json(self) -> dict[str, Any]:
        """The manifest's record (key order as written)."""
        return _record(self)


@dataclass(frozen=True)
class SkippedSample:
    """One sample of the manifest's ``skipped_samples`` list (left out with ``skip_invalid``).

    Attributes:
        token: the sample token. scene: its scene's name.
        problems: what is wrong with its window's files, one ``"<path under the dataroot>: <problem>"`` each.
    """

    token: str
    scene: str
    problems: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        """The manifest's record (key order as written)."""
        return _record(self)


@dataclass(frozen=True)
class BuildCounts:
    """The manifest's ``counts``: totals over the build's shards.

    Attributes:
        scenes: shards written. samples: samples in them. points: points in them (all sweeps).
        instances: instance rows in them. dropped_nan_points: input rows dropped for a non-finite value.
        skipped_samples: samples left out (``skip_invalid``). input_bytes: bytes of the ``.pcd.bin``
        files the samples read. shard_bytes: bytes of the shard files.
    """

    scenes: int
    samples: int
    points: int
    instances: int
    dropped_nan_points: int
    skipped_samples: int
    input_bytes: int
    shard_bytes: int

    def to_json(self) -> dict[str, int]:
        """The manifest's record (key order as written)."""
        return _record(self)


@dataclass(frozen=True)
class Manifest:
    """A finished build, as its ``manifest.json`` records it (:meth:`to_json`); ``format`` and
    ``schema_version`` are those this package writes (:data:`~nusc_flowgt.schema.BUILD_FORMAT`,
    :data:`~nusc_flowgt.schema.SCHEMA_VERSION`).

    Attributes:
        software: versions of the packages that wrote it (:func:`_software`).
        dataset_version: e.g. ``v1.0-mini``. dataroot_name: the dataroot folder's name.
        config: the build config. splits: the splits built. skip_invalid: as the build was asked.
        counts: totals. infos: the infos files, one per split. shards: the shards, one per scene.
        skipped_samples: the samples left out, in scene order.
    """

    software: dict[str, str]
    dataset_version: str
    dataroot_name: str
    config: BuildConfig
    splits: tuple[str, ...]
    skip_invalid: bool
    counts: BuildCounts
    infos: tuple[InfosEntry, ...]
    shards: tuple[ShardEntry, ...]
    skipped_samples: tuple[SkippedSample, ...]

    def to_json(self) -> dict[str, Any]:
        """The plain-JSON form (key order as written to ``manifest.json``)."""
        return {
            "format": BUILD_FORMAT, "schema_version": SCHEMA_VERSION, "software": self.software,
            "dataset": {"version": self.dataset_version, "dataroot_name": self.dataroot_name},
            "config": self.config.to_dict(), "config_sha256": self.config.sha256(),
            "splits": list(self.splits), "skip_invalid": self.skip_invalid,
            "counts": self.counts.to_json(),
            "infos": [e.to_json() for e in self.infos], "shards": [e.to_json() for e in self.shards],
            "skipped_samples": [e.to_json() for e in self.skipped_samples],
        }

    def file_bytes(self) -> bytes:
        """The bytes of ``manifest.json``."""
        return (json.dumps(self.to_json(), indent=2) + "\n").encode()


def make_manifest(*, version: str, dataroot: Path, config: BuildConfig, software: dict[str, str],
                  want_splits: Sequence[str], skip_invalid: bool, shards: Sequence[ShardEntry],
                  infos: Sequence[InfosEntry], skipped: Sequence[SkippedSample]) -> Manifest:
    """The manifest of a finished build (the counts summed over its shards)."""
    counts = BuildCounts(
        scenes=len(shards), samples=sum(e.samples for e in shards), points=sum(e.points for e in shards),
        instances=sum(e.instances for e in shards),
        dropped_nan_points=sum(e.dropped_nan_points for e in shards), skipped_samples=len(skipped),
        input_bytes=sum(e.input_bytes for e in shards), shard_bytes=sum(e.bytes for e in shards))
    return Manifest(software=software, dataset_version=version, dataroot_name=dataroot.name, config=config,
                    splits=tuple(want_splits), skip_invalid=bool(skip_invalid), counts=counts, infos=tuple(infos),
                    shards=tuple(shards), skipped_samples=tuple(skipped))


def _software() -> dict[str, str]:
    """Versions of the packages whose code decides a build's bytes (recorded in the manifest and, per
    shard, in the resume journal)."""
    import zarr

    def ver(dist: str) -> str:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "unknown"

    return {"nusc_flowgt": __version__, "numpy": np.__version__, "zarr": zarr.__version__,
            "pyarrow": pa.__version__, "nuscenes_devkit": ver("nuscenes-devkit")}
