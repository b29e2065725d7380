"""Writing one scene's shard (:class:`ShardWriter`): per-point rows streamed chunk by chunk, the
per-instance and per-sample arrays and the metadata at the end, then fsync and rename."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nusc_flowgt._types import NDArrayAny, NDArrayF32, NDArrayInt
from nusc_flowgt.io.chunk_stream import ChunkStream
from nusc_flowgt.io.codec import ShardCodec
from nusc_flowgt.io.durable import fsync_dir, remove_path
from nusc_flowgt.io.shard_reader import INDEX_ARRAYS, ShardIndex
from nusc_flowgt.io.zipstore import ArrayMeta, ZipZarrWriter
from nusc_flowgt.schema import SCHEMA_VERSION, SHARD_FORMAT, array_shape, shard_arrays


@dataclass
class ShardSampleRecord:
    """What a shard stores per sample, apart from the per-point and per-instance rows."""

    token: str
    point_offset: int
    point_count: int
    instance_offset: int
    instance_count: int
    num_sweeps: int
    sweep_num_points: NDArrayInt   # (S,)
    sweep_time_lag: NDArrayF32     # (S,)
    num_dropped_points: int


class ShardWriter:
    """Writes one scene's shard: ``add_sample`` for each sample in order, then ``finish``.

    Per-point rows are encoded chunk by chunk as samples arrive and written into a temporary zip
    next to ``final_path`` (memory: one chunk per array plus the current sample); per-instance and
    per-sample arrays (small) are written by ``finish``, then the metadata; the zip is fsynced and
    renamed to ``final_path`` (atomic on POSIX), so an interrupted build never leaves a file that
    looks finished.

    Args:
        final_path: ``OUT/shards/<scene>.zarr.zip``.
        nsweeps: ``K``.
        codec: chunking and compression.
        attributes: root-group attributes (``format`` and ``schema_version`` are added).
    """

    def __init__(self, final_path: Path, nsweeps: int, codec: ShardCodec, attributes: dict[str, Any]) -> None:
        self.final_path = Path(final_path)
        self.tmp_zip = self.final_path.with_name(f".tmp-{self.final_path.name}")
        remove_path(self.tmp_zip)
        self.nsweeps = nsweeps
        self.codec = codec
        self.attributes = {"format": SHARD_FORMAT, "schema_version": SCHEMA_VERSION, **attributes}
        self.out = ZipZarrWriter(self.tmp_zip)
        self.points: dict[str, ChunkStream] = {}
        for spec in shard_arrays("point"):
            trailing = array_shape(spec, {"N": 0, "K": nsweeps})[1:]
            self.points[spec["name"]] = ChunkStream(self.out, spec["name"], trailing, np.dtype(spec["dtype"]),
                                                     codec.point_chunk, codec, _fill(spec["dtype"]))
        self.instances: dict[str, list[NDArrayAny]] = {s["name"]: [] for s in shard_arrays("instance")}
        self.samples: list[ShardSampleRecord] = []
        #: After :meth:`finish`: the shard's index (as :func:`~nusc_flowgt.io.shard_reader.read_shard_index`
        #: reads it back from the file).
        self.index: ShardIndex | None = None
        self.n_points = 0
        self.n_instances = 0

    def sample_buffers(self, n: int) -> dict[str, NDArrayAny]:
        """Writable ``(n, ...)`` arrays for the next sample's per-point rows, one per ``point`` array of the
        shard schema, inside the writer's staging buffers: fill them (or their first rows) and pass those
        to :meth:`add_sample`, which then encodes them where they lie instead of copying them. Valid
        until the next ``sample_buffers`` or ``add_sample``."""
        return {name: stream.reserve(n) for name, stream in self.points.items()}

    def add_sample(self, token: str, point_arrays: dict[str, NDArrayAny], instance_arrays: dict[str, NDArrayAny],
                   sweep_num_points: NDArrayInt, sweep_time_lag: NDArrayF32, num_dropped_points: int) -> None:
        """Append one sample's rows.

        Args:
            token: sample token.
            point_arrays: every ``point`` array of the shard schema, ``(n, ...)`` each.
            instance_arrays: every ``instance`` array of the shard schema, ``(m, ...)`` each (``K`` = nsweeps).
            sweep_num_points: ``(S,)`` points kept per sweep (sums to ``n``).
            sweep_time_lag: ``(S,)`` float32 seconds.
            num_dropped_points: non-finite points dropped from the window's files.
        """
        n = int(point_arrays["xyz"].shape[0])
        m = int(instance_arrays["boxes"].shape[0])
        pts = {s["name"]: np.asarray(point_arrays[s["name"]]) for s in shard_arrays("point")}
        ins = {s["name"]: np.ascontiguousarray(instance_arrays[s["name"]], dtype=s["dtype"])
               for s in shard_arrays("instance")}
        for group, arrays, sizes in (("point", pts, {"N": n}), ("instance", ins, {"I": m})):
            for spec in shard_arrays(group):
                want = array_shape(spec, {**sizes, "K": self.nsweeps})
                if arrays[spec["name"]].shape != want:
                    raise ValueError(f"{group} array {spec['name']} has shape {arrays[spec['name']].shape}, "
                                     f"expected {want}")
        if int(np.sum(sweep_num_points)) != n:
            raise ValueError("sweep_num_points must add up to the sample's points")
        for name, a in pts.items():
            self.points[name].append(a)
        for name, a in ins.items():
            self.instances[name].append(a)
        self.samples.append(ShardSampleRecord(
            token=token, point_offset=self.n_points, point_count=n, instance_offset=self.n_instances,
            instance_count=m, num_sweeps=int(len(sweep_num_points)),
            sweep_num_points=np.asarray(sweep_num_points), sweep_time_lag=np.asarray(sweep_time_lag, np.float32),
            num_dropped_points=int(num_dropped_points)))
        self.n_points += n
        self.n_instances += m

    def _sample_arrays(self) -> dict[str, NDArrayAny]:
        p, k = len(self.samples), self.nsweeps
        snp = np.zeros((p, k), np.int32)
        lag = np.full((p, k), np.nan, np.float32)
        for i, s in enumerate(self.samples):
            snp[i, :s.num_sweeps] = s.sweep_num_points
            lag[i, :s.num_sweeps] = s.sweep_time_lag
        return {
            "point_offset": np.array([s.point_offset for s in self.samples], np.int64),
            "point_count": np.array([s.point_count for s in self.samples], np.int64),
            "instance_offset": np.array([s.instance_offset for s in self.samples], np.int64),
            "instance_count": np.array([s.instance_count for s in self.samples], np.int64),
            "num_sweeps": np.array([s.num_sweeps for s in self.samples], np.int32),
            "sweep_num_points": snp, "sweep_time_lag": lag,
            "num_dropped_points": np.array([s.num_dropped_points for s in self.samples], np.int32),
        }

    def finish(self) -> str:
        """Write the remaining rows and the metadata, fsync and rename the shard; returns its digest
        (:data:`~nusc_flowgt.schema.DIGEST`).

        Afterwards :attr:`index` holds what :func:`read_shard_index` would read back from the file.
        """
        meta: dict[str, ArrayMeta] = {}
        for spec in shard_arrays("point"):
            stream = self.points[spec["name"]]
            rows = stream.finish()
            meta[spec["name"]] = ArrayMeta((rows,) + stream.trailing, (self.codec.point_chunk,) + stream.trailing,
                                           spec["dtype"], _fill(spec["dtype"]),
                                           self.codec.zarr_codec(np.dtype(spec["dtype"]), spec["name"]))
        sizes = {"I": self.n_instances, "P": len(self.samples), "K": self.nsweeps}
        data = {name: (np.concatenate(parts) if parts else None) for name, parts in self.instances.items()}
        data.update(self._sample_arrays())
        for spec in shard_arrays("instance") + shard_arrays("sample"):
            shape = array_shape(spec, sizes)
            arr = data[spec["name"]]
            stream = ChunkStream(self.out, spec["name"], shape[1:], np.dtype(spec["dtype"]),
                                  self.codec.instance_chunk, self.codec, _fill(spec["dtype"]))
            if arr is not None and arr.size:
                stream.append(arr.reshape(shape))
            stream.finish()
            meta[spec["name"]] = ArrayMeta(shape, (self.codec.instance_chunk,) + shape[1:], spec["dtype"],
                                           _fill(spec["dtype"]),
                                           self.codec.zarr_codec(np.dtype(spec["dtype"]), spec["name"]))
        attrs = {**self.attributes, "sample_tokens": [s.token for s in self.samples]}
        self.out.put_metadata(meta, attrs)
        self.out.close()
        self.index = ShardIndex(attrs=json.loads(json.dumps(attrs)), **{
            name: np.asarray(data[name] if data[name] is not None else np.zeros(meta[name].shape),
                             dtype=meta[name].dtype).reshape(meta[name].shape)
            for name in INDEX_ARRAYS + tuple(s["name"] for s in shard_arrays("sample"))})
        digest = self.out.digest
        os.replace(self.tmp_zip, self.final_path)
        fsync_dir(self.final_path.parent)
        return digest

    def abort(self) -> None:
        """Close and remove the temporary file."""
        try:
            self.out.abort()
        except Exception:  # noqa: BLE001 - best effort on an error path
            pass
        remove_path(self.tmp_zip)


def _fill(dtype: str) -> Any:
    return False if dtype == "bool" else 0
