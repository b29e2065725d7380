"""The build's Parquet infos (``infos/<split>.parquet``, one row per sample, columns in
``data_schema/v3/infos.json``) and the manifest's shard entries, from each scene's plan and its
shard's index."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow as pa

from nusc_flowgt.build.config import BuildProgress, ProgressFn
from nusc_flowgt.build.jobs import JobPlan
from nusc_flowgt.build.manifest import InfosEntry, ShardEntry
from nusc_flowgt.geometry import matmul
from nusc_flowgt.io.durable import write_parquet_atomic
from nusc_flowgt.io.shard_reader import ShardIndex, read_shard_index
from nusc_flowgt.plan import ScenePlan
from nusc_flowgt.schema import file_digest, infos_arrow_schema


def _infos_rows(plan: ScenePlan, shard_rel: str, index: ShardIndex, skip: set[str]) -> list[dict[str, Any]]:
    """Infos rows of one scene from its plan and its shard's index arrays."""
    tokens = index.sample_tokens
    pos = {t: i for i, t in enumerate(tokens)}
    rows = []
    for sample in plan.samples:
        if sample.token in skip:
            continue
        si = pos[sample.token]
        i0, m = int(index.instance_offset[si]), int(index.instance_count[si])
        s = sample.num_sweeps
        g_T_w = plan.global_T_W(sample)
        a = len(sample.ann_tokens)
        v = len(sample.vanished)
        vel_w = matmul(sample.velocity_global, g_T_w[:3, :3])  # rotate only: v_W = W_R_global @ v_global
        vel = np.concatenate([vel_w, np.full((v, 3), np.nan)]).astype(np.float32)
        inst = sample.instances
        rows.append({
            "token": sample.token, "scene_token": plan.scene_token, "scene_name": plan.scene_name,
            "split": plan.split, "location": plan.location, "timestamp": sample.timestamp,
            "index_in_scene": sample.index_in_scene, "prev_token": sample.prev_token,
            "next_token": sample.next_token, "lidar_token": plan.sweep_tokens[sample.chain_index],
            "global_T_W": g_T_w.reshape(16).tolist(), "num_sweeps": s,
            "sweep_tokens": [plan.sweep_tokens[i] for i in sample.window],
            "sweep_paths": plan.window_files(sample),
            "sweep_timestamps": plan.sweep_times_of(sample).tolist(),
            "W_T_sweep": plan.W_T_sweep(sample).reshape(s, 16).tolist(),
            "sweep_num_points": index.sweep_num_points[si, :s].tolist(),
            "num_dropped_points": int(index.num_dropped_points[si]),
            "num_annotated": a,
            "instance_tokens": [plan.instance_tokens[i] for i in inst],
            "annotation_tokens": list(sample.ann_tokens) + [""] * v,
            "instance_annotated": [True] * a + [False] * v,
            "gt_names": [plan.instance_class[i] for i in inst],
            "category": [plan.instance_category[i] for i in inst],
            "gt_boxes": index.boxes[i0:i0 + m].tolist(),
            "gt_velocity": vel.tolist(),
            "num_lidar_pts": sample.num_lidar_pts.tolist() + [0] * v,
            "num_radar_pts": sample.num_radar_pts.tolist() + [0] * v,
            "attribute": list(sample.attribute) + [""] * v,
            "visibility": list(sample.visibility) + [""] * v,
            "instance_dynamic": index.dynamic[i0:i0 + m].tolist(),
            "instance_displacement": index.displacement[i0:i0 + m].tolist(),
            "instance_num_points": index.num_points[i0:i0 + m].tolist(),
            "shard": shard_rel, "shard_sample_index": si,
            "point_offset": int(index.point_offset[si]), "point_count": int(index.point_count[si]),
            "instance_offset": i0, "instance_count": m,
        })
        if m != inst.size:
            raise RuntimeError(f"shard {shard_rel} has {m} instances for sample {sample.token}, plan has {inst.size}")
    return rows


def _rows_to_table(rows: list[dict[str, Any]]) -> pa.Table:
    schema = infos_arrow_schema()
    cols = {name: [r[name] for r in rows] for name in schema.names}
    return pa.Table.from_pydict(cols, schema=schema)


def assemble_infos(out: Path, jp: JobPlan, indexes: dict[str, ShardIndex], want_splits: Sequence[str],
                   progress: ProgressFn | None) -> tuple[dict[str, list[dict[str, Any]]], list[ShardEntry]]:
    """The infos rows of every split and the manifest's shard entries, scene by scene, from each shard's
    index (handed back by its worker, else read back from the file: a kept shard)."""
    rows_by_split: dict[str, list[dict[str, Any]]] = {s: [] for s in want_splits}
    entries: list[ShardEntry] = []
    for i, p in enumerate(jp.active):
        rel = jp.shard_rel[p.scene_name]
        index = indexes.pop(p.scene_name, None) or read_shard_index(out / rel)
        rows = _infos_rows(p, rel, index, set(jp.skips[p.scene_name]))
        rows_by_split[p.split].extend(rows)
        entries.append(ShardEntry(
            scene=p.scene_name, split=p.split, path=rel, digest=jp.digests[p.scene_name],
            bytes=(out / rel).stat().st_size, samples=len(rows),
            points=int(index.point_count.sum()), instances=int(index.instance_count.sum()),
            dropped_nan_points=int(index.num_dropped_points.sum()),
            input_bytes=jp.keys[p.scene_name].input_bytes, skip=jp.skips[p.scene_name]))
        if progress:
            progress(BuildProgress("infos", i + 1, len(jp.active), p.scene_name))
    return rows_by_split, entries


def write_infos(out: Path, rows_by_split: dict[str, list[dict[str, Any]]]) -> list[InfosEntry]:
    """Write ``infos/<split>.parquet`` of each split (in the order given)."""
    entries = []
    for split, rows in rows_by_split.items():
        rel = f"infos/{split}.parquet"
        write_parquet_atomic(_rows_to_table(rows), out / rel)
        entries.append(InfosEntry(split=split, path=rel, digest=file_digest(out / rel), samples=len(rows)))
    return entries
