"""``build_infos``: from a nuScenes dataroot to a build (Parquet infos + per-scene Zarr shards + manifest).

Steps (docs/design.md section 4):

1. Check the dataroot, the version folder and the tables; load the devkit tables once, here.
2. Plan every scene (:mod:`nusc_flowgt.plan`): small arrays, no devkit objects.
3. Preflight: every sweep file a window needs exists and has a size that is a multiple of 20 bytes
   (5 float32 per point). All problems are reported at once; with ``skip_invalid`` the affected
   samples are skipped and recorded, otherwise nothing is written.
4. Build one shard per scene, as one task per scene (:mod:`nusc_flowgt.executor`: in this process,
   in local worker processes, or as Ray tasks on a cluster); a task gets one scene plan and streams
   sample by sample: load the window's sweeps, drop non-finite points, move them to
   W, compute the GT (:func:`nusc_flowgt.gt.plan_sample_gt`, then per point), append to the shard. Each shard is
   written under a temporary name and renamed when complete; a journal records finished shards with
   their digest (``xxh3_128``) so ``resume`` skips them (after checking the checksum).
5. Write ``infos/<split>.parquet`` and, last, ``manifest.json``.

Output bytes depend only on the inputs and the config (not on the executor, workers, interruptions or time).

Modules:

- :mod:`~nusc_flowgt.build.config`: :class:`BuildConfig` and the :class:`BuildProgress` events.
- :mod:`~nusc_flowgt.build.dataroot`: steps 1 and 3, the checks of the inputs (:func:`load_nuscenes`,
  :func:`preflight`).
- :mod:`~nusc_flowgt.build.scene`: step 4's task, one scene's shard (:func:`build_scene`), and its
  per-sample step (:func:`compute_sample_arrays`); the module the worker processes import.
- :mod:`~nusc_flowgt.build.journal`: the output folder's state: which build it holds, whether a
  build may write there, the journal of finished shards (``resume``).
- :mod:`~nusc_flowgt.build.jobs`: which scenes to build and which finished shards to keep.
- :mod:`~nusc_flowgt.build.infos`: step 5's infos and the manifest's shard entries.
- :mod:`~nusc_flowgt.build.manifest`: the :class:`Manifest` that a build writes and returns.
- :mod:`~nusc_flowgt.build.run`: :func:`build_infos`, the steps in order, with the folder locked.
"""
from nusc_flowgt.build.config import BuildConfig, BuildProgress, ProgressFn
from nusc_flowgt.build.manifest import BuildCounts, InfosEntry, Manifest, ShardEntry, SkippedSample
from nusc_flowgt.build.dataroot import TABLE_NAMES, Preflight, load_nuscenes, preflight
from nusc_flowgt.build.run import build_infos
from nusc_flowgt.build.scene import SampleArrays, WorkBuffers, build_scene, compute_sample_arrays, scene_sweep_boxes

__all__ = [
    "TABLE_NAMES", "BuildConfig", "BuildCounts", "BuildProgress", "InfosEntry", "Manifest", "Preflight",
    "ProgressFn", "SampleArrays", "ShardEntry", "SkippedSample", "WorkBuffers", "build_infos", "build_scene",
    "compute_sample_arrays", "load_nuscenes", "preflight", "scene_sweep_boxes",
]
