"""Write a synthetic dataset in the official nuScenes v1.0 layout (the I/O side of the generator).

Layout under ``out``::

    v1.0-mini/*.json                 13 tables (written last)
    samples/LIDAR_TOP/*.pcd.bin      keyframe sweeps, 5 float32 per point
    sweeps/LIDAR_TOP/*.pcd.bin       the other sweeps
    maps/<token>.png                 one semantic-prior map per location
    synthetic_truth/<scene>.npz      exact truth per sweep (data_schema/synthetic_truth.md)
    synthetic_truth/manifest.json    what was generated (also marks the folder as synthetic output)

Everything is first written into a staging folder inside ``out`` and moved into place at the
end, tables last, so an interrupted run never leaves a dataset that looks complete.

This module holds :func:`make_synthetic` and the assembly of the scenes into one dataset (tiles,
maps, tables, manifest); one scene is :mod:`nusc_flowgt.synthetic.scene_writer`, the folder
checks and the final move are :mod:`nusc_flowgt.synthetic.output`, the summaries
:mod:`nusc_flowgt.synthetic.summary`. Their public names are importable from here too.
"""
from __future__ import annotations

import math
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from nusc_flowgt.constants import DETECTION_CLASSES
from nusc_flowgt.lock import FolderLock
from nusc_flowgt.synthetic import lidar as lidar_mod
from nusc_flowgt.synthetic.catalog import LogInfo, scene_log, select_scenes
from nusc_flowgt.synthetic.output import MANIFEST, STAGING_PREFIX, check_options, check_out, commit_staging
from nusc_flowgt.synthetic.scene_writer import (
    FORMAT_VERSION, KEYFRAME_EVERY, SWEEP_HZ, ProgressFn, SceneJob, SceneOutput, _rng_for, _run_job,
    count_points_in_annotation, generate_scene, lidar_calibration, lidar_to_global_devkit,
)
from nusc_flowgt.synthetic.summary import LoadedSummary, SyntheticSummary, summarize_loaded
from nusc_flowgt.synthetic.tables import (
    TABLE_NAMES, Record, fixed_tables, make_token, write_json, write_map_png, write_table,
)

__all__ = [
    "FORMAT_VERSION", "KEYFRAME_EVERY", "MANIFEST", "MAP_RESOLUTION", "STAGING_PREFIX", "SWEEP_HZ", "TILE_M",
    "LoadedSummary", "ProgressFn", "SceneJob", "SceneOutput", "SyntheticSummary", "_rng_for", "check_options",
    "count_points_in_annotation", "generate_scene", "lidar_calibration", "lidar_to_global_devkit",
    "make_synthetic", "summarize_loaded",
]

TILE_M = 256.0
MAP_RESOLUTION = 0.1


@dataclass(frozen=True)
class _Tiles:
    """Where each scene sits: each location's scenes side by side on its map, ``TILE_M`` apart.

    Attributes:
        logs: scene name -> its log.
        by_loc: location -> scene names, in order.
        grid: scene name -> ``(column, row from the bottom, index in its location)``.
        loc_shape: location -> ``(columns, rows)`` of its map.
    """

    logs: dict[str, LogInfo]
    by_loc: dict[str, list[str]]
    grid: dict[str, tuple[int, int, int]]
    loc_shape: dict[str, tuple[int, int]]

    def anchor_xy(self, name: str) -> tuple[float, float]:
        """Global ``(x, y)`` (m) of scene ``name``'s tile center (the ego there at mid-scene)."""
        return (self.grid[name][0] + 0.5) * TILE_M, (self.grid[name][1] + 0.5) * TILE_M


def make_synthetic(out: Path | str, version: str = "v1.0-mini", scenes: int | None = None,
                   duration: float = 20.0, seed: int = 0, *, progress: ProgressFn | None = None,
                   workers: int = 1, overwrite: bool = False) -> SyntheticSummary:
    """Generate a synthetic nuScenes dataset that the devkit loads unchanged.

    Args:
        out: dataroot to write (created; see the module docstring for the layout).
        version: ``"v1.0-mini"`` (the 10 official mini scene names) or ``"v1.0-trainval"``.
        scenes: number of scenes (default 10); names come from the devkit's splits so that both
            of the version's splits are non-empty.
        duration: seconds per scene (20 Hz sweeps, a keyframe every 10 sweeps).
        seed: random seed; the same seed and options give byte-identical files.
        progress: optional ``progress(done, total, label)`` callback, called as sweeps are written.
        workers: scenes generated in parallel processes (the output does not depend on it).
        overwrite: allow writing into a non-empty folder that is not earlier synthetic output.

    Returns:
        A :class:`SyntheticSummary`.

    Raises:
        FolderBusyError: another process is writing ``out`` (its lock, :class:`nusc_flowgt.lock.FolderLock`,
            is held from the first write to the end).
        FlowGTError: bad options or an output folder that must not be written into.
    """
    started = time.time()
    out = Path(out)
    check_options(out, version, duration, workers, overwrite)
    picked = select_scenes(version, scenes)
    with FolderLock(out, what="flowgt make-synthetic"):
        return _write_dataset(out, version, picked, duration, seed, progress, workers, overwrite, started)


def _write_dataset(out: Path, version: str, picked: list[tuple[str, str]], duration: float, seed: int,
                   progress: ProgressFn | None, workers: int, overwrite: bool, started: float) -> SyntheticSummary:
    """:func:`make_synthetic` once the caller holds the lock of ``out``."""
    previous = check_out(out, overwrite)  # again, now that no other process can change the folder
    for old in out.iterdir():
        if old.name.startswith(STAGING_PREFIX):
            shutil.rmtree(old, ignore_errors=True)
    staging = out / f"{STAGING_PREFIX}{os.getpid()}"
    staging.mkdir()
    namespace = f"flowgt-synthetic/{FORMAT_VERSION}/{version}/{seed}"
    tiles = _tile_layout(picked)
    jobs = [SceneJob(name=n, split=sp, version=version, seed=int(seed), duration=float(duration),
                     anchor_xy=tiles.anchor_xy(n), staging=str(staging), log=tiles.logs[n], namespace=namespace)
            for n, sp in picked]
    try:
        outputs = _run_scenes(jobs, workers, len(jobs) * max(1, int(round(duration * SWEEP_HZ))), progress)
        ordered = [outputs[n] for n, _ in picked]
        tables, map_files = _dataset_tables(staging, namespace, tiles, ordered)
        manifest = {
            "generator": "nusc_flowgt.synthetic", "format_version": FORMAT_VERSION, "version": version,
            "seed": int(seed), "duration": float(duration), "scenes": [n for n, _ in picked],
            "splits": {n: sp for n, sp in picked}, "maps": map_files,
            "lidar": {"channel": "LIDAR_TOP", "hz": SWEEP_HZ, "keyframe_every": KEYFRAME_EVERY,
                      "beams": lidar_mod.LidarModel().n_beams, "azimuth_steps": lidar_mod.LidarModel().n_azimuth},
        }
        write_json(staging / MANIFEST, manifest)
        (staging / version).mkdir()
        for t in TABLE_NAMES:
            write_table(staging / version / f"{t}.json", tables[t])
        commit_staging(staging, out, version, previous, map_files)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return _summary(out, version, picked, tables, ordered, started)


def _tile_layout(picked: list[tuple[str, str]]) -> _Tiles:
    """Each location's scenes on a near-square grid of tiles, in ``picked`` order (row by row)."""
    by_loc: dict[str, list[str]] = {}
    logs = {n: scene_log(n) for n, _ in picked}
    for n, _ in picked:
        by_loc.setdefault(logs[n].location, []).append(n)
    grid: dict[str, tuple[int, int, int]] = {}
    loc_shape: dict[str, tuple[int, int]] = {}
    for loc, names in by_loc.items():
        ncol = int(math.ceil(math.sqrt(len(names))))
        nrow = int(math.ceil(len(names) / ncol))
        loc_shape[loc] = (ncol, nrow)
        for i, n in enumerate(names):
            grid[n] = (i % ncol, i // ncol, i)
    return _Tiles(logs=logs, by_loc=by_loc, grid=grid, loc_shape=loc_shape)


def _run_scenes(jobs: list[SceneJob], workers: int, n_sweeps_total: int,
                progress: ProgressFn | None) -> dict[str, SceneOutput]:
    """Generate the scenes, here or in ``workers`` spawned processes; scene name -> output.

    ``progress(done, n_sweeps_total, scene)`` is called after each sweep (in this process) or
    after each scene (from workers).
    """
    done = 0

    def tick(k: int, _total: int, label: str) -> None:
        nonlocal done
        done += k
        if progress is not None:
            progress(done, n_sweeps_total, label)

    outputs: dict[str, SceneOutput] = {}
    if workers == 1 or len(jobs) == 1:
        for job in jobs:
            outputs[job.name] = generate_scene(job, tick)
    else:
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=get_context("spawn")) as ex:
            futs = {ex.submit(_run_job, job): job for job in jobs}
            for fut in as_completed(futs):
                res = fut.result()
                outputs[res.name] = res
                tick(len(res.points_per_sweep), n_sweeps_total, res.name)
    return outputs


def _dataset_tables(staging: Path, namespace: str, tiles: _Tiles,
                    ordered: list[SceneOutput]) -> tuple[dict[str, list[Record]], list[str]]:
    """Write the map PNGs (one per location) and gather every table's records.

    Returns:
        ``(tables, map_files)``: table name -> records (the scene-independent tables, the maps,
        then each scene's records in ``ordered`` order) and the map files relative to the dataroot.
    """
    (staging / "maps").mkdir(exist_ok=True)
    tables = fixed_tables()
    for t in TABLE_NAMES:
        tables.setdefault(t, [])
    map_files = []
    tile_px = int(round(TILE_M / MAP_RESOLUTION))
    for loc in sorted(tiles.by_loc):
        tok = make_token(namespace, "map", loc)
        fname = f"maps/{tok}.png"
        map_files.append(fname)
        ncol, nrow = tiles.loc_shape[loc]
        loc_tiles = [(tiles.grid[o.name][0], tiles.grid[o.name][1], o.road_polygons) for o in ordered
                     if o.location == loc]
        write_map_png(staging / fname, (ncol * tile_px, nrow * tile_px), loc_tiles, tile_px, MAP_RESOLUTION)
        log_tokens = [o.records["log"][0]["token"] for o in ordered if o.location == loc]
        tables["map"].append({"token": tok, "category": "semantic_prior", "filename": fname,
                              "log_tokens": log_tokens})
    for o in ordered:
        for t, recs in o.records.items():
            tables[t].extend(recs)
    return tables, map_files


def _summary(out: Path, version: str, picked: list[tuple[str, str]], tables: dict[str, list[Record]],
             ordered: list[SceneOutput], started: float) -> SyntheticSummary:
    """The :class:`SyntheticSummary` of a written dataset (``started``: its ``time.time()`` start)."""
    pts = [p for o in ordered for p in o.points_per_sweep]
    by_class: dict[str, int] = {c: 0 for c in DETECTION_CLASSES}
    for o in ordered:
        for c, k in o.annotations_by_class.items():
            by_class[c] = by_class.get(c, 0) + k
    return SyntheticSummary(
        out=out, version=version, scenes=[n for n, _ in picked], splits={n: sp for n, sp in picked},
        n_samples=len(tables["sample"]), n_sweeps=len(tables["sample_data"]),
        n_annotations=len(tables["sample_annotation"]), n_instances=len(tables["instance"]),
        annotations_by_class=by_class, points_per_sweep=(float(np.mean(pts)), int(np.min(pts)), int(np.max(pts))),
        n_objects=sum(o.n_objects for o in ordered), seconds=time.time() - started)
