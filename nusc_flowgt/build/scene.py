"""One scene's shard, sample by sample: what a build's task does (:func:`build_scene`, run by
:func:`nusc_flowgt.executor.run_tasks` in this process, in a worker process or as a Ray task) and
its per-sample step (:func:`compute_sample_arrays`): load a window's sweeps, drop non-finite points,
move them to ``W`` and compute their GT.

``S`` = sweeps of a sample's window, ``N`` = its points (all sweeps, after dropping), ``M`` = its
instances, ``K`` = the build's ``nsweeps``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from nusc_flowgt._types import NDArrayAny, NDArrayF32, NDArrayI32, NDArrayI64
from nusc_flowgt.build.config import BuildConfig
from nusc_flowgt.constants import PCD_BIN_POINT_BYTES
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.executor import emit
from nusc_flowgt.gt import GTConfig, PackedTracks, SweepBoxes, plan_sample_gt, time_lag_seconds
from nusc_flowgt.io.pcd import prefetch, read_pcd_bin
from nusc_flowgt.io.shard_reader import ShardIndex
from nusc_flowgt.io.shard_writer import ShardWriter
from nusc_flowgt.plan import SamplePlan, ScenePlan
from nusc_flowgt.schema import array_shape, shard_arrays

MAX_INSTANCES_PER_SAMPLE = np.iinfo(np.int16).max


@dataclass
class SampleArrays:
    """One sample's rows as the shard stores them (see ``data_schema/v3/shard.json``).

    Attributes:
        points: the shard's ``point`` arrays by name, ``(N, ...)`` each, in ``W``.
        instances: the shard's ``instance`` arrays by name, ``(M, ...)`` each (boxes in ``W``).
        sweep_num_points: ``(S,)`` int64 points kept of each sweep.
        sweep_time_lag: ``(S,)`` float32 seconds from each sweep to the keyframe.
        num_dropped_points: rows of the window's files dropped for a non-finite value.
    """

    points: dict[str, NDArrayAny]
    instances: dict[str, NDArrayAny]
    sweep_num_points: NDArrayI64
    sweep_time_lag: NDArrayF32
    num_dropped_points: int


def window_paths(dataroot: Path | str, plan: ScenePlan, sample: SamplePlan) -> list[str]:
    """The ``S`` files of a sample's window under ``dataroot`` (index k = k steps back), as plain strings
    (cheaper than ``Path`` objects on the per-sample path)."""
    root = os.fspath(dataroot)
    return [os.path.join(root, rel) for rel in plan.window_files(sample)]


class WorkBuffers:
    """Work arrays of :func:`compute_sample_arrays`, kept from sample to sample (a new array per sample
    costs its page faults again each time)."""

    def __init__(self) -> None:
        self._entries: NDArrayI32 = np.empty(0, dtype=np.int32)
        self._raw: NDArrayF32 = np.empty(0, dtype=np.float32)

    def raw(self, rows: int) -> NDArrayF32:
        """``(>= 5 rows,)`` float32 to read one sweep file into (:func:`~nusc_flowgt.io.read_pcd_bin`)."""
        if self._raw.shape[0] < 5 * rows:
            self._raw = np.empty(5 * rows, dtype=np.float32)
        return self._raw

    def entries(self, rows: int) -> NDArrayI32:
        """``(>= rows,)`` int32 for the cell entries of one sweep (:meth:`~nusc_flowgt.gt.LabelPlan.label_sweep`;
        contents undefined)."""
        if self._entries.shape[0] < rows:
            self._entries = np.empty(rows, dtype=np.int32)
        return self._entries


def compute_sample_arrays(dataroot: Path, plan: ScenePlan, sample: SamplePlan, config: BuildConfig,
                          scene_boxes: SweepBoxes | None = None,
                          buffers: Callable[[int], dict[str, NDArrayAny]] | None = None,
                          work: WorkBuffers | None = None) -> SampleArrays:
    """Load a sample's window, drop non-finite points, move every sweep to W and compute its GT.

    Points are ordered sweep 0 (keyframe) first, each sweep in file order. The GT is computed on the
    float32 coordinates that are stored, so flows and memberships refer to exactly those points.
    ``scene_boxes``: the boxes of all of ``plan.tracks`` at every sweep of the scene
    (:func:`scene_sweep_boxes`, once per scene), or None to interpolate them here. ``buffers``: given
    a number of rows, ``(rows, ...)`` arrays to write the per-point arrays into (e.g.
    :meth:`ShardWriter.sample_buffers`); the returned per-point arrays are then leading rows of them.
    ``work``: work arrays to reuse (new ones if None).
    """
    inst = sample.instances
    if inst.size > MAX_INSTANCES_PER_SAMPLE:
        raise FlowGTError(f"sample {sample.token} has {inst.size} instances, more than the shard's int16 "
                          f"instance index holds ({MAX_INSTANCES_PER_SAMPLE})")
    annotated = sample.annotated
    sweep_times = plan.sweep_times_of(sample)
    # (the plan's index arrays are int64: np.asarray copies nothing)
    tracks = (scene_boxes.take(np.asarray(inst, np.int64), np.asarray(sample.window, np.int64))
              if scene_boxes is not None else [plan.tracks[i] for i in inst])
    # The boxes' part of the GT first: each sweep's points then find their candidate boxes as they are moved to W.
    labeler = plan_sample_gt(sweep_times, plan.global_T_W(sample), tracks, annotated, plan.nsweeps, config.gt)
    W_T_sweep = plan.W_T_sweep(sample)
    rot32 = W_T_sweep[:, :3, :3].astype(np.float32)                 # (S, 3, 3) W_R_sweep, as sweep_to_W takes it
    trans32 = W_T_sweep[:, :3, 3].astype(np.float32)                # (S, 3)
    identity = np.all(W_T_sweep == np.eye(4), axis=(1, 2))          # (S,) exactly the identity (the keyframe)
    paths = window_paths(dataroot, plan, sample)
    rows = [os.stat(path).st_size // PCD_BIN_POINT_BYTES for path in paths]
    total = int(sum(rows))
    if buffers is not None:
        out = buffers(total)
    else:
        out = {spec["name"]: np.empty(array_shape(spec, {"N": total, "K": plan.nsweeps}), spec["dtype"])
               for spec in shard_arrays("point")}
    xyz, intensity, sweep_index = out["xyz"], out["intensity"], out["sweep_index"]
    work = work if work is not None else WorkBuffers()
    entries = work.entries(max(rows, default=0))
    raw_buf = work.raw(max(rows, default=0) + 1)      # a row more: a file that grew reads as too long
    instance, segment, flow, flow_valid = out["instance"], out["segment"], out["flow"], out["flow_valid"]
    box_points = labeler.new_counts()
    counts = []
    start = 0
    for k, (path, n_rows) in enumerate(zip(paths, rows)):
        # Each sweep is moved to W right after it is read (while its rows are in the CPU cache), then labelled.
        raw = read_pcd_bin(path, raw_buf)
        if raw.shape[0] != n_rows:
            raise FlowGTError(f"{path} changed size while the build was reading it; rerun with --resume")
        kept = labeler.label_sweep(k, raw, rot32[k], trans32[k], bool(identity[k]), xyz[start:], intensity[start:],
                                   entries, (instance[start:], segment[start:], flow[start:], flow_valid[start:]),
                                   box_points)
        end = start + kept
        sweep_index[start:end] = k
        counts.append(kept)
        start = end
    dropped = total - start  # rows with a NaN / inf x, y, z or intensity (the ring column is unused)
    points = {name: a[:start] for name, a in out.items()}
    gt = labeler.result((instance[:start], segment[:start], flow[:start], flow_valid[:start]), box_points)
    num_points = gt.num_points
    return SampleArrays(
        points=points,
        instances={"motions": gt.motions, "motion_valid": gt.motion_valid, "boxes": gt.boxes,
                   "boxes_sweep": gt.boxes_sweep, "box_source": gt.box_source, "dynamic": gt.dynamic,
                   "displacement": gt.displacement, "annotated": annotated, "num_points": num_points},
        sweep_num_points=np.asarray(counts, np.int64),
        sweep_time_lag=time_lag_seconds(sample.timestamp, sweep_times),
        num_dropped_points=dropped,
    )


def scene_sweep_boxes(plan: ScenePlan, config: GTConfig) -> SweepBoxes | None:
    """Boxes ``(I, C)`` of every instance of the scene at every sweep of its chain (global frame), with
    the configured interpolator and outside policy; None for a scene without instances."""
    if not plan.tracks:
        return None
    packed = PackedTracks.from_tracks(plan.tracks, config.interp)
    return packed.boxes_at(np.asarray(plan.sweep_times, np.int64), config.interp, config.outside)


@dataclass
class SceneJob:
    """What one worker gets: a scene plan, where to read and write, the config (as the manifest records
    it, read back), samples to skip."""

    plan: ScenePlan
    dataroot: str
    shard_path: str
    config: BuildConfig
    skip: tuple[str, ...]


@dataclass
class SceneResult:
    """What a worker returns."""

    scene: str
    digest: str
    samples: int
    #: The shard's index as :func:`~nusc_flowgt.io.shard_reader.read_shard_index` reads it (so the infos
    #: need no re-read).
    index: ShardIndex | None = None


def build_scene(job: SceneJob, on_sample: Callable[[str], None] | None = None) -> SceneResult:
    """Build one scene's shard, streaming sample by sample (an executor task, or called directly).

    After each sample the scene name goes to ``on_sample`` if given, else to
    :func:`nusc_flowgt.executor.emit` (the progress of the build that runs this task).
    """
    config = job.config
    plan = job.plan
    dataroot = Path(job.dataroot)
    writer = ShardWriter(Path(job.shard_path), config.nsweeps, config.codec, {
        "scene_name": plan.scene_name, "scene_token": plan.scene_token, "split": plan.split,
        "nsweeps": int(config.nsweeps), "config_sha256": config.sha256()})
    skip = set(job.skip)
    n = 0
    from numcodecs import blosc

    threads = blosc.set_nthreads(1)  # one core per worker (the chunk bytes do not depend on it)
    try:
        todo = [s for s in plan.samples if s.token not in skip]
        boxes = scene_sweep_boxes(plan, config.gt)
        work = WorkBuffers()
        for i, sample in enumerate(todo):
            if i + 1 < len(todo):  # the disk reads the next window while this one is computed
                prefetch(window_paths(dataroot, plan, todo[i + 1]))
            arrs = compute_sample_arrays(dataroot, plan, sample, config, boxes, writer.sample_buffers, work)
            writer.add_sample(sample.token, arrs.points, arrs.instances, arrs.sweep_num_points,
                              arrs.sweep_time_lag, arrs.num_dropped_points)
            n += 1
            if on_sample is not None:
                on_sample(plan.scene_name)
            else:
                emit(plan.scene_name)
        digest = writer.finish()
    except BaseException:
        writer.abort()
        raise
    finally:
        blosc.set_nthreads(threads)
    return SceneResult(scene=plan.scene_name, digest=digest, samples=n, index=writer.index)
