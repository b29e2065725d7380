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
"""
from __future__ import annotations

import datetime as _dt
import math
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable

import numpy as np

from nusc_flowgt._types import NDArrayF64, NDArrayFloat, NDArrayInt, NDArrayU8
from nusc_flowgt.constants import CATEGORY_TO_DETECTION, DETECTION_CLASSES, IGNORE_CLASS, detection_class
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.geometry import quat_from_yaw, rotmat_to_quat, transform_from_pose
from nusc_flowgt.lock import LOCK_NAME, FolderLock, ensure_unlocked
from nusc_flowgt.synthetic import lidar as lidar_mod
from nusc_flowgt.synthetic.catalog import VERSIONS, LogInfo, scene_log, select_scenes
from nusc_flowgt.synthetic.tables import (
    LIDAR_TRANSLATION, LIDAR_YAW_PITCH_ROLL_DEG, TABLE_NAMES, Record, attribute_name, attribute_token,
    category_token, chain, fixed_tables, floats, make_token, sensor_token, visibility_token, write_json,
    write_map_png, write_npz, write_table,
)
from nusc_flowgt.synthetic.world import (
    ego_poses_global, generate_world, ground_plane_global, object_states,
    road_polygons_global, static_boxes_global,
)

#: Generator format version, recorded in the manifest and the truth files.
FORMAT_VERSION = 1
SWEEP_HZ = 20
KEYFRAME_EVERY = 10
TILE_M = 256.0
MAP_RESOLUTION = 0.1
STAGING_PREFIX = ".flowgt-synthetic-tmp-"
MANIFEST = Path("synthetic_truth") / "manifest.json"

#: ``progress(done, total, label)``: ``done`` of ``total`` sweeps written; ``label`` names the scene.
ProgressFn = Callable[[int, int, str], None]


@dataclass(frozen=True)
class SyntheticSummary:
    """What :func:`make_synthetic` wrote.

    Attributes:
        out: the dataroot.
        version: ``v1.0-mini`` or ``v1.0-trainval``.
        scenes: scene names, sorted.
        splits: scene name -> devkit split name.
        n_samples, n_sweeps, n_annotations, n_instances: table sizes (sweeps = LIDAR_TOP sample_data).
        annotations_by_class: detection class (or ``"ignore"``) -> annotation count.
        points_per_sweep: ``(mean, min, max)`` points per sweep file.
        n_objects: simulated objects (annotated or not).
        seconds: wall time.
    """

    out: Path
    version: str
    scenes: list[str]
    splits: dict[str, str]
    n_samples: int
    n_sweeps: int
    n_annotations: int
    n_instances: int
    annotations_by_class: dict[str, int]
    points_per_sweep: tuple[float, int, int]
    n_objects: int
    seconds: float


@dataclass(frozen=True)
class SceneJob:
    """Everything one worker needs to generate a scene (small and picklable)."""

    name: str
    split: str
    version: str
    seed: int
    duration: float
    anchor_xy: tuple[float, float]
    staging: str
    log: LogInfo
    namespace: str


@dataclass
class SceneOutput:
    """A generated scene's table records and stats (returned by a worker)."""

    name: str
    location: str
    records: dict[str, list[Record]]
    road_polygons: list[NDArrayF64]
    points_per_sweep: list[int]
    n_objects: int
    annotations_by_class: dict[str, int] = field(default_factory=dict)


def _rng_for(seed: int, name: str, stream: str) -> np.random.Generator:
    """An independent generator per (seed, scene, stream)."""
    digest = make_token("rng", seed, name, stream)
    return np.random.default_rng(np.random.SeedSequence([int(digest[i:i + 8], 16) for i in range(0, 32, 8)]))


def _log_start_us(log: LogInfo) -> int:
    """Microseconds since the epoch of the log's local capture time."""
    local = _dt.datetime.strptime(f"{log.date} {log.time}", "%Y-%m-%d %H-%M-%S")
    sign = 1 if log.tz[0] == "+" else -1
    offset = _dt.timedelta(hours=int(log.tz[1:3]), minutes=int(log.tz[3:5])) * sign
    utc = (local - offset).replace(tzinfo=_dt.timezone.utc)
    return int(utc.timestamp()) * 1_000_000


def lidar_calibration() -> tuple[list[float], list[float]]:
    """``(translation, rotation_wxyz)`` of LIDAR_TOP in the ego frame (``ego_T_lidar``)."""
    yaw, pitch, roll = (math.radians(a) for a in LIDAR_YAW_PITCH_ROLL_DEG)
    cz, sz, cy, sy, cx, sx = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1.0]])
    ry = np.array([[cy, 0, sy], [0, 1.0, 0], [-sy, 0, cy]])
    rx = np.array([[1.0, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return list(LIDAR_TRANSLATION), floats(rotmat_to_quat(rz @ ry @ rx))


def lidar_to_global_devkit(points: NDArrayFloat, ego_pose: Record, calib: Record) -> NDArrayF64:
    """Sensor-frame points to global with the devkit's ``transform_matrix``, as the devkit user would.

    Args:
        points: ``(N, >=3)`` float32 points from a ``.pcd.bin``.
        ego_pose, calib: the sweep's ``ego_pose`` and ``calibrated_sensor`` records.

    Returns:
        ``(3, N)`` float64 global points (the layout ``points_in_box`` takes).
    """
    from nuscenes.utils.geometry_utils import transform_matrix
    from pyquaternion import Quaternion

    g = transform_matrix(ego_pose["translation"], Quaternion(ego_pose["rotation"])) @ \
        transform_matrix(calib["translation"], Quaternion(calib["rotation"]))
    out: NDArrayF64 = g[:3, :3] @ points[:, :3].T.astype(np.float64) + g[:3, 3:4]
    return out


def count_points_in_annotation(points_global: NDArrayF64, translation: list[float], size: list[float],
                               rotation: list[float]) -> int:
    """``num_lidar_pts`` of a box: the devkit's ``points_in_box`` on ``(3, N)`` global points."""
    from nuscenes.utils.data_classes import Box
    from nuscenes.utils.geometry_utils import points_in_box
    from pyquaternion import Quaternion

    c = np.asarray(translation, dtype=np.float64)
    r = 0.5 * math.sqrt(sum(s * s for s in size)) + 0.01
    near = ((points_global - c[:, None]) ** 2).sum(0) <= r * r      # exact superset of the box
    if not near.any():
        return 0
    box = Box(translation, size, Quaternion(rotation))
    return int(points_in_box(box, points_global[:, near]).sum())


def generate_scene(job: SceneJob, progress: ProgressFn | None = None) -> SceneOutput:
    """Generate one scene: world, sweeps (files), truth file and the scene's table records."""
    ns, name = job.namespace, job.name
    staging = Path(job.staging)
    rng_world = _rng_for(job.seed, name, "world")
    rng_lidar = _rng_for(job.seed, name, "lidar")
    rng_time = _rng_for(job.seed, name, "time")

    n_sweeps = max(1, int(round(job.duration * SWEEP_HZ)))
    jitter = rng_time.integers(-400, 401, size=n_sweeps)
    jitter[0] = 0
    t0 = _log_start_us(job.log) + 60_000_000 + int(rng_time.integers(0, 1_000_000))
    stamps = t0 + np.arange(n_sweeps, dtype=np.int64) * (1_000_000 // SWEEP_HZ) + jitter
    times = (stamps - stamps[0]) / 1e6
    is_kf = np.arange(n_sweeps) % KEYFRAME_EVERY == 0
    kf_idx = np.nonzero(is_kf)[0]

    world = generate_world(rng_world, job.duration, times[kf_idx], job.anchor_xy,
                           rng_ignore=_rng_for(job.seed, name, "ignore-objects"))
    model = lidar_mod.LidarModel()

    # --- poses as stored (quaternions rebuilt into matrices so that files and tables agree)
    e = ego_poses_global(world, times)
    ego_t = e[:, :3, 3]
    ego_q = rotmat_to_quat(e[:, :3, :3])
    global_T_ego = transform_from_pose(ego_t, ego_q)
    cal_t, cal_q = lidar_calibration()
    ego_T_lidar = transform_from_pose(np.array(cal_t), np.array(cal_q))
    states = object_states(world, times)
    static = static_boxes_global(world)
    ground = ground_plane_global(world)
    n_static, n_obj = len(static), len(world.agents)
    refl = np.concatenate([world.static_reflectivity, [a.reflectivity for a in world.agents]])
    obj_quat = quat_from_yaw(states.yaw)                                   # (T, M, 4)

    # --- tokens and records
    scene_token = make_token(ns, "scene", name)
    log_token = make_token(ns, "log", name)
    calib_token = make_token(ns, "calibrated_sensor", name, "LIDAR_TOP")
    sd_tokens = [make_token(ns, "sample_data", name, i) for i in range(n_sweeps)]
    sample_tokens = {int(i): make_token(ns, "sample", name, int(i)) for i in kf_idx}
    # the sample a sweep belongs to: the next keyframe's, the last one's for trailing sweeps
    next_kf = np.minimum(np.searchsorted(kf_idx, np.arange(n_sweeps)), len(kf_idx) - 1)
    sweep_sample = [sample_tokens[int(kf_idx[k])] for k in next_kf]

    calib_rec: Record = {"token": calib_token, "sensor_token": sensor_token("LIDAR_TOP"),
                         "translation": floats(cal_t), "rotation": floats(cal_q), "camera_intrinsic": []}
    ego_recs: list[Record] = []
    sd_recs: list[Record] = []
    point_obj: list[NDArrayInt] = []
    point_kind: list[NDArrayU8] = []
    n_pts_sweep: list[int] = []
    kf_counts = np.zeros((len(kf_idx), n_obj), dtype=np.int64)
    kf_vis = np.zeros((len(kf_idx), n_obj))
    for d in ("samples/LIDAR_TOP", "sweeps/LIDAR_TOP"):
        (staging / d).mkdir(parents=True, exist_ok=True)

    for i in range(n_sweeps):
        boxes = np.concatenate([static, states.boxes(i)]) if n_obj else static
        hits = lidar_mod.cast(model, global_T_ego[i] @ ego_T_lidar, boxes, ground)
        pts, hit, _ = lidar_mod.sample_returns(model, hits, refl, rng_lidar)
        folder = "samples" if is_kf[i] else "sweeps"
        fname = f"{folder}/LIDAR_TOP/{job.log.logfile}__LIDAR_TOP__{int(stamps[i])}.pcd.bin"
        pts.tofile(staging / fname)
        obj = np.where(hit >= n_static, hit - n_static, -1).astype(np.int16)
        kind = np.where(hit == lidar_mod.HIT_GROUND, 0, np.where(hit >= n_static, 2, 1)).astype(np.uint8)
        point_obj.append(obj)
        point_kind.append(kind)
        n_pts_sweep.append(len(pts))
        ego_rec = {"token": sd_tokens[i], "timestamp": int(stamps[i]), "translation": floats(ego_t[i]),
                   "rotation": floats(ego_q[i])}
        ego_recs.append(ego_rec)
        sd_recs.append({"token": sd_tokens[i], "sample_token": sweep_sample[i], "ego_pose_token": sd_tokens[i],
                        "calibrated_sensor_token": calib_token, "timestamp": int(stamps[i]),
                        "fileformat": "pcd", "is_key_frame": bool(is_kf[i]), "height": 0, "width": 0,
                        "filename": fname})
        if is_kf[i]:
            k = int(np.searchsorted(kf_idx, i))
            pg = lidar_to_global_devkit(pts, ego_rec, calib_rec)
            sensor_xy = (global_T_ego[i] @ ego_T_lidar)[:2, 3]
            cross = hits.n_crossing[n_static:]
            near = hits.n_nearest[n_static:]
            kf_vis[k] = np.where(cross > 0, near / np.maximum(cross, 1), 0.0)
            dist = np.hypot(*(states.center[i, :, :2] - sensor_xy).T)
            for j in np.nonzero(dist < model.max_range + 15.0)[0]:
                kf_counts[k, j] = count_points_in_annotation(
                    pg, floats(states.center[i, j]), floats(states.size[j]), floats(obj_quat[i, j]))
        if progress is not None:
            progress(1, n_sweeps, name)
    chain(sd_recs)

    # --- annotations: an object is annotated from its first to its last keyframe with >= 1 point
    cat_names = [a.category for a in world.agents]
    seen = kf_counts > 0
    inst_recs: list[Record] = []
    ann_by_kf: dict[int, list[Record]] = {k: [] for k in range(len(kf_idx))}
    annotated = np.zeros((n_sweeps, n_obj), dtype=bool)
    instance_tokens = np.full(n_obj, "", dtype="<U32")
    by_class: dict[str, int] = {}
    for j, ag in enumerate(world.agents):
        ks = np.nonzero(seen[:, j])[0]
        if len(ks) == 0:
            continue
        inst = make_token(ns, "instance", name, j)
        instance_tokens[j] = inst
        chain_recs = []
        for k in range(int(ks[0]), int(ks[-1]) + 1):
            i = int(kf_idx[k])
            rec = {"token": make_token(ns, "sample_annotation", name, j, k),
                   "sample_token": sample_tokens[i], "instance_token": inst,
                   "visibility_token": visibility_token(float(kf_vis[k, j])),
                   "attribute_tokens": [], "translation": floats(states.center[i, j]),
                   "size": floats(states.size[j]), "rotation": floats(obj_quat[i, j]),
                   "num_lidar_pts": int(kf_counts[k, j]), "num_radar_pts": 0}
            att = attribute_name(ag.category, float(states.speed[i, j]), ag.parked, ag.rider)
            if att:
                rec["attribute_tokens"] = [attribute_token(att)]
            chain_recs.append(rec)
            ann_by_kf[k].append(rec)
            annotated[i, j] = True
        chain(chain_recs)
        cls = detection_class(ag.category)
        by_class[cls] = by_class.get(cls, 0) + len(chain_recs)
        inst_recs.append({"token": inst, "category_token": category_token(ag.category),
                          "nbr_annotations": len(chain_recs), "first_annotation_token": chain_recs[0]["token"],
                          "last_annotation_token": chain_recs[-1]["token"]})
    ann_recs = [r for k in range(len(kf_idx)) for r in ann_by_kf[k]]

    sample_recs = [{"token": sample_tokens[int(i)], "timestamp": int(stamps[i]), "scene_token": scene_token}
                   for i in kf_idx]
    chain(sample_recs)
    scene_rec = {"token": scene_token, "log_token": log_token, "nbr_samples": len(sample_recs),
                 "first_sample_token": sample_recs[0]["token"], "last_sample_token": sample_recs[-1]["token"],
                 "name": name, "description": world.description}
    log_rec = {"token": log_token, "logfile": job.log.logfile, "vehicle": job.log.vehicle,
               "date_captured": job.log.date, "location": job.log.location}

    # --- truth sidecar
    offsets = np.concatenate([[0], np.cumsum(n_pts_sweep)]).astype(np.int64)
    truth = {
        "format_version": np.array(FORMAT_VERSION, dtype=np.int32),
        "scene_name": np.array(name),
        "sample_data_token": np.array(sd_tokens, dtype="<U32"),
        "sample_token": np.array(sweep_sample, dtype="<U32"),
        "timestamp": stamps.astype(np.int64),
        "is_key_frame": is_kf,
        "global_T_ego": global_T_ego,
        "ego_T_lidar": ego_T_lidar,
        "instance_token": instance_tokens,
        "object_category": np.array(cat_names, dtype="<U40").reshape(n_obj),
        "object_class": np.array([CATEGORY_TO_DETECTION.get(c, "") for c in cat_names], dtype="<U24").reshape(n_obj),
        "object_size": states.size,
        "object_center": states.center,
        "object_rotation": obj_quat,
        "object_yaw": states.yaw,
        "object_velocity": states.velocity,
        "object_yaw_rate": states.yaw_rate,
        "object_annotated": annotated,
        "object_parked": np.array([a.parked for a in world.agents], dtype=bool).reshape(n_obj),
        "point_offset": offsets,
        "point_object": np.concatenate(point_obj) if point_obj else np.zeros(0, np.int16),
        "point_kind": np.concatenate(point_kind) if point_kind else np.zeros(0, np.uint8),
        "static_boxes": static,
        "static_kind": world.static_kind,
        "ground_plane": ground,
    }
    (staging / "synthetic_truth").mkdir(parents=True, exist_ok=True)
    write_npz(staging / "synthetic_truth" / f"{name}.npz", truth)

    records = {"ego_pose": ego_recs, "sample_data": sd_recs, "sample": sample_recs, "scene": [scene_rec],
               "log": [log_rec], "calibrated_sensor": [calib_rec], "instance": inst_recs,
               "sample_annotation": ann_recs}
    return SceneOutput(name=name, location=job.log.location, records=records,
                       road_polygons=road_polygons_global(world), points_per_sweep=n_pts_sweep,
                       n_objects=n_obj, annotations_by_class=by_class)


def _run_job(job: SceneJob) -> SceneOutput:
    return generate_scene(job)


# ----------------------------------------------------------------------------------------------
# Output folder handling
# ----------------------------------------------------------------------------------------------
def _read_manifest(out: Path) -> dict[str, Any] | None:
    import json

    p = out / MANIFEST
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("generator") == "nusc_flowgt.synthetic" else None


def _check_out(out: Path, overwrite: bool) -> dict[str, Any] | None:
    """Refuse a non-empty folder that is not earlier synthetic output (unless ``overwrite``)."""
    if out.exists() and not out.is_dir():
        raise FlowGTError(f"--out {out} is a file, not a folder; pass a folder path.")
    previous = _read_manifest(out) if out.exists() else None
    if out.exists() and previous is None and not overwrite:
        others = [p.name for p in out.iterdir() if not p.name.startswith(STAGING_PREFIX) and p.name != LOCK_NAME]
        if others:
            raise FlowGTError(
                f"--out {out} is not empty and holds no earlier synthetic dataset "
                f"({out / MANIFEST} is missing); choose an empty folder or pass --overwrite "
                f"(which replaces the nuScenes tables, LIDAR_TOP folders, maps and synthetic_truth there).")
    return previous


def _commit(staging: Path, out: Path, version: str, previous: dict[str, Any] | None,
            map_files: list[str]) -> None:
    """Move the staged dataset into ``out``: remove old tables first, move data, move tables last."""
    old_versions = {version} | ({previous["version"]} if previous else set())
    for v in sorted(old_versions):
        if (out / v).exists():
            shutil.rmtree(out / v)
    for rel in ("synthetic_truth", "samples/LIDAR_TOP", "sweeps/LIDAR_TOP"):
        dst = out / rel
        if dst.exists():
            shutil.rmtree(dst)
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging / rel, dst)
    (out / "maps").mkdir(exist_ok=True)
    for old in (previous or {}).get("maps", []):
        p = out / old
        if p.is_file() and old not in map_files:
            p.unlink()
    for m in map_files:
        os.replace(staging / m, out / m)
    os.replace(staging / version, out / version)


def check_options(out: Path, version: str, duration: float, workers: int, overwrite: bool) -> dict[str, Any] | None:
    """The checks of :func:`make_synthetic`'s options that need no work (run before any is done).

    Returns:
        The manifest of earlier synthetic output in ``out``, or None.

    Raises:
        FlowGTError: an unknown version, a duration or worker count out of range, or an output folder
            that must not be written into.
    """
    if version not in VERSIONS:
        raise FlowGTError(f"--version {version!r} is not supported; use one of {', '.join(VERSIONS)}.")
    if not (0.5 <= float(duration) <= 120.0):
        raise FlowGTError(f"--duration {duration}: use 0.5 to 120 seconds.")
    if workers < 1:
        raise FlowGTError(f"--workers {workers}: use at least 1.")
    if Path(out).is_dir():
        ensure_unlocked(out)  # a dataset half written by another process is no foreign folder
    return _check_out(Path(out), overwrite)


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
    previous = _check_out(out, overwrite)  # again, now that no other process can change the folder
    for old in out.iterdir():
        if old.name.startswith(STAGING_PREFIX):
            shutil.rmtree(old, ignore_errors=True)
    staging = out / f"{STAGING_PREFIX}{os.getpid()}"
    staging.mkdir()
    namespace = f"flowgt-synthetic/{FORMAT_VERSION}/{version}/{seed}"

    # tiles: each location's scenes sit side by side on its map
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
    jobs = [SceneJob(name=n, split=sp, version=version, seed=int(seed), duration=float(duration),
                     anchor_xy=((grid[n][0] + 0.5) * TILE_M, (grid[n][1] + 0.5) * TILE_M),
                     staging=str(staging), log=logs[n], namespace=namespace) for n, sp in picked]
    n_sweeps_total = len(jobs) * max(1, int(round(duration * SWEEP_HZ)))
    done = 0

    def tick(k: int, _total: int, label: str) -> None:
        nonlocal done
        done += k
        if progress is not None:
            progress(done, n_sweeps_total, label)

    try:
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
        ordered = [outputs[n] for n, _ in picked]

        # maps (one per location) and the scene-independent tables
        (staging / "maps").mkdir(exist_ok=True)
        tables = fixed_tables()
        for t in TABLE_NAMES:
            tables.setdefault(t, [])
        map_files = []
        for loc in sorted(by_loc):
            tok = make_token(namespace, "map", loc)
            fname = f"maps/{tok}.png"
            map_files.append(fname)
            ncol, nrow = loc_shape[loc]
            tile_px = int(round(TILE_M / MAP_RESOLUTION))
            tiles = [(grid[o.name][0], grid[o.name][1], o.road_polygons) for o in ordered if o.location == loc]
            write_map_png(staging / fname, (ncol * tile_px, nrow * tile_px), tiles, tile_px, MAP_RESOLUTION)
            log_tokens = [o.records["log"][0]["token"] for o in ordered if o.location == loc]
            tables["map"].append({"token": tok, "category": "semantic_prior", "filename": fname,
                                  "log_tokens": log_tokens})
        for o in ordered:
            for t, recs in o.records.items():
                tables[t].extend(recs)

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
        _commit(staging, out, version, previous, map_files)
    finally:
        shutil.rmtree(staging, ignore_errors=True)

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


@dataclass(frozen=True)
class LoadedSummary:
    """Counts read back from a dataset loaded by the devkit (what the CLI prints).

    Attributes:
        scenes: scene names in table order.
        n_samples, n_sweeps, n_annotations: table sizes (sweeps = LIDAR_TOP sample_data records).
        annotations_by_class: detection class (``"ignore"`` for the rest) -> annotation count.
        points_per_sweep: ``(mean, min, max)`` from the ``.pcd.bin`` file sizes.
    """

    scenes: list[str]
    n_samples: int
    n_sweeps: int
    n_annotations: int
    annotations_by_class: dict[str, int]
    points_per_sweep: tuple[float, int, int]


def summarize_loaded(nusc: Any) -> LoadedSummary:
    """Count what a loaded ``nuscenes.NuScenes`` holds; every sweep file is checked to exist.

    Raises:
        FlowGTError: a sweep file is missing or not a whole number of 5-float points.
    """
    from nusc_flowgt.constants import PCD_BIN_POINT_BYTES

    by_class: dict[str, int] = {c: 0 for c in DETECTION_CLASSES}
    by_class[IGNORE_CLASS] = 0
    for ann in nusc.sample_annotation:
        c = detection_class(ann["category_name"])
        by_class[c] += 1
    sizes = []
    for sd in nusc.sample_data:
        p = Path(nusc.dataroot) / sd["filename"]
        try:
            n = p.stat().st_size
        except OSError:
            raise FlowGTError(f"{p}: sweep file listed in sample_data.json is missing; regenerate the dataset.")
        if n % PCD_BIN_POINT_BYTES:
            raise FlowGTError(f"{p}: size {n} is not a multiple of {PCD_BIN_POINT_BYTES} bytes (truncated?); "
                              "regenerate the dataset.")
        sizes.append(n // PCD_BIN_POINT_BYTES)
    pts = np.asarray(sizes or [0])
    return LoadedSummary(scenes=[s["name"] for s in nusc.scene], n_samples=len(nusc.sample),
                         n_sweeps=len(nusc.sample_data), n_annotations=len(nusc.sample_annotation),
                         annotations_by_class=by_class,
                         points_per_sweep=(float(pts.mean()), int(pts.min()), int(pts.max())))
