"""One synthetic scene on disk: its sweep files, its truth file and its nuScenes table records.

:func:`generate_scene` is what a worker runs for a :class:`SceneJob`: it generates the world
(:func:`nusc_flowgt.synthetic.world.generate_world`), ray-casts every sweep, writes the
``.pcd.bin`` files and ``synthetic_truth/<scene>.npz`` into the staging folder and returns the
scene's records (:class:`SceneOutput`); :mod:`nusc_flowgt.synthetic.writer` puts the scenes together.

Random streams per scene (:func:`_rng_for`): ``world`` (layout and agents), ``ignore-objects``
(the objects without a detection class), ``lidar`` (range noise, dropout, intensity) and
``time`` (timestamps).
"""
from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from nusc_flowgt._types import NDArrayAny, NDArrayBool, NDArrayF64, NDArrayFloat, NDArrayI64, NDArrayInt, NDArrayU8
from nusc_flowgt.constants import CATEGORY_TO_DETECTION, detection_class
from nusc_flowgt.geometry import quat_from_yaw, rotmat_to_quat, transform_from_pose
from nusc_flowgt.synthetic import lidar as lidar_mod
from nusc_flowgt.synthetic.catalog import LogInfo
from nusc_flowgt.synthetic.state import (
    ObjectStates, SceneWorld, ego_poses_global, ground_plane_global, object_states, road_polygons_global,
    static_boxes_global,
)
from nusc_flowgt.synthetic.tables import (
    LIDAR_TRANSLATION, LIDAR_YAW_PITCH_ROLL_DEG, Record, attribute_name, attribute_token, category_token,
    chain, floats, make_token, sensor_token, visibility_token, write_npz,
)
from nusc_flowgt.synthetic.world import generate_world

#: Generator format version, recorded in the manifest and the truth files.
FORMAT_VERSION = 1
SWEEP_HZ = 20
KEYFRAME_EVERY = 10

#: ``progress(done, total, label)``: ``done`` of ``total`` sweeps written; ``label`` names the scene.
ProgressFn = Callable[[int, int, str], None]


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


@dataclass(frozen=True)
class _SweepClock:
    """When each sweep of a scene is taken.

    Attributes:
        stamps: ``(N,)`` int64 timestamps (microseconds since the epoch, 20 Hz with jitter).
        times: ``(N,)`` float64 seconds since the first sweep.
        is_kf: ``(N,)`` bool, keyframe sweeps (every :data:`KEYFRAME_EVERY`-th).
        kf_idx: ``(K,)`` sweep indices of the keyframes.
    """

    stamps: NDArrayI64
    times: NDArrayF64
    is_kf: NDArrayBool
    kf_idx: NDArrayInt


@dataclass(frozen=True)
class _SceneMotion:
    """Poses and states of one scene at its sweep times, as stored (global frame).

    Attributes:
        ego_t, ego_q: ``(N, 3)`` translations and ``(N, 4)`` ``wxyz`` rotations of ``global_T_ego``.
        global_T_ego: ``(N, 4, 4)`` rebuilt from ``ego_t, ego_q`` (so that files and tables agree).
        cal_t, cal_q: LIDAR_TOP translation and ``wxyz`` rotation in the ego frame.
        ego_T_lidar: ``(4, 4)`` rebuilt from ``cal_t, cal_q``.
        states: the agents' exact states (``M`` agents).
        static: ``(S, 7)`` static boxes.
        ground: ``(4,)`` ground plane ``(nx, ny, nz, c)``.
        refl: ``(S + M,)`` intensity scale of the static boxes, then of the agents.
        obj_quat: ``(N, M, 4)`` ``wxyz`` rotations of the agents' boxes.
    """

    ego_t: NDArrayF64
    ego_q: NDArrayF64
    global_T_ego: NDArrayF64
    cal_t: list[float]
    cal_q: list[float]
    ego_T_lidar: NDArrayF64
    states: ObjectStates
    static: NDArrayF64
    ground: NDArrayF64
    refl: NDArrayF64
    obj_quat: NDArrayF64


@dataclass(frozen=True)
class _SceneTokens:
    """Tokens of one scene's records.

    Attributes:
        scene, log, calib: the scene, log and LIDAR_TOP calibrated_sensor tokens.
        sample_data: ``N`` sweep tokens (also the ego_pose tokens).
        sample: keyframe sweep index -> sample token.
        sweep_sample: ``N`` sample tokens, the sample each sweep belongs to (the next keyframe's,
            the last one's for trailing sweeps).
    """

    scene: str
    log: str
    calib: str
    sample_data: list[str]
    sample: dict[int, str]
    sweep_sample: list[str]


@dataclass
class _Sweeps:
    """What casting a scene's sweeps gave (``N`` sweeps, ``K`` keyframes, ``M`` agents).

    Attributes:
        ego_recs, sd_recs: the ``ego_pose`` and ``sample_data`` records, one per sweep.
        point_obj: per sweep ``(P_i,)`` int16 agent index of each point (-1: none).
        point_kind: per sweep ``(P_i,)`` uint8 0 ground, 1 static structure, 2 agent.
        n_points: ``N`` point counts.
        kf_counts: ``(K, M)`` int64 devkit ``num_lidar_pts`` of each agent at each keyframe.
        kf_vis: ``(K, M)`` float64 fraction of the rays crossing an agent that hit it first.
    """

    ego_recs: list[Record]
    sd_recs: list[Record]
    point_obj: list[NDArrayInt]
    point_kind: list[NDArrayU8]
    n_points: list[int]
    kf_counts: NDArrayI64
    kf_vis: NDArrayF64


@dataclass
class _Annotations:
    """A scene's annotation records and what they cover (``N`` sweeps, ``M`` agents).

    Attributes:
        instances, annotations: ``instance`` and ``sample_annotation`` records (annotations in
            keyframe order).
        annotated: ``(N, M)`` bool, agent annotated at that (keyframe) sweep.
        instance_tokens: ``(M,)`` ``<U32`` instance token of each agent ("" if never annotated).
        by_class: detection class (or ``"ignore"``) -> annotation count.
    """

    instances: list[Record]
    annotations: list[Record]
    annotated: NDArrayBool
    instance_tokens: NDArrayAny
    by_class: dict[str, int]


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
    cz, sz = math.cos(yaw), math.sin(yaw)
    cy, sy = math.cos(pitch), math.sin(pitch)
    cx, sx = math.cos(roll), math.sin(roll)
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
    """Generate one scene: world, sweeps (files), truth file and the scene's table records.

    Args:
        job: the scene; files go under ``job.staging``.
        progress: called with ``(1, n_sweeps, scene name)`` after each sweep is written.

    Returns:
        The scene's :class:`SceneOutput`.
    """
    ns, name = job.namespace, job.name
    staging = Path(job.staging)
    rng_world = _rng_for(job.seed, name, "world")
    rng_lidar = _rng_for(job.seed, name, "lidar")
    rng_time = _rng_for(job.seed, name, "time")

    clock = _sweep_clock(job, rng_time)
    world = generate_world(rng_world, job.duration, clock.times[clock.kf_idx], job.anchor_xy,
                           rng_ignore=_rng_for(job.seed, name, "ignore-objects"))
    motion = _scene_motion(world, clock.times)
    tokens = _scene_tokens(ns, name, clock)
    calib_rec: Record = {"token": tokens.calib, "sensor_token": sensor_token("LIDAR_TOP"),
                         "translation": floats(motion.cal_t), "rotation": floats(motion.cal_q),
                         "camera_intrinsic": []}
    for d in ("samples/LIDAR_TOP", "sweeps/LIDAR_TOP"):
        (staging / d).mkdir(parents=True, exist_ok=True)
    sweeps = _write_sweeps(job, clock, motion, tokens, calib_rec, len(world.static_boxes), rng_lidar, progress)
    chain(sweeps.sd_recs)
    ann = _annotate(ns, name, world, clock, motion, tokens, sweeps.kf_counts, sweeps.kf_vis)

    sample_recs = [{"token": tokens.sample[int(i)], "timestamp": int(clock.stamps[i]), "scene_token": tokens.scene}
                   for i in clock.kf_idx]
    chain(sample_recs)
    scene_rec = {"token": tokens.scene, "log_token": tokens.log, "nbr_samples": len(sample_recs),
                 "first_sample_token": sample_recs[0]["token"], "last_sample_token": sample_recs[-1]["token"],
                 "name": name, "description": world.description}
    log_rec = {"token": tokens.log, "logfile": job.log.logfile, "vehicle": job.log.vehicle,
               "date_captured": job.log.date, "location": job.log.location}

    (staging / "synthetic_truth").mkdir(parents=True, exist_ok=True)
    write_npz(staging / "synthetic_truth" / f"{name}.npz", _truth_arrays(name, world, clock, motion, tokens,
                                                                          sweeps, ann))
    records = {"ego_pose": sweeps.ego_recs, "sample_data": sweeps.sd_recs, "sample": sample_recs,
               "scene": [scene_rec], "log": [log_rec], "calibrated_sensor": [calib_rec],
               "instance": ann.instances, "sample_annotation": ann.annotations}
    return SceneOutput(name=name, location=job.log.location, records=records,
                       road_polygons=road_polygons_global(world), points_per_sweep=sweeps.n_points,
                       n_objects=len(world.agents), annotations_by_class=ann.by_class)


def _run_job(job: SceneJob) -> SceneOutput:
    """:func:`generate_scene` without progress (what a worker process runs)."""
    return generate_scene(job)


def _sweep_clock(job: SceneJob, rng_time: np.random.Generator) -> _SweepClock:
    """The scene's sweep timestamps: 20 Hz from a minute after the log start, +-0.4 ms jitter."""
    n_sweeps = max(1, int(round(job.duration * SWEEP_HZ)))
    jitter = rng_time.integers(-400, 401, size=n_sweeps)
    jitter[0] = 0
    t0 = _log_start_us(job.log) + 60_000_000 + int(rng_time.integers(0, 1_000_000))
    stamps = t0 + np.arange(n_sweeps, dtype=np.int64) * (1_000_000 // SWEEP_HZ) + jitter
    times = (stamps - stamps[0]) / 1e6
    is_kf = np.arange(n_sweeps) % KEYFRAME_EVERY == 0
    return _SweepClock(stamps=stamps, times=times, is_kf=is_kf, kf_idx=np.nonzero(is_kf)[0])


def _scene_motion(world: SceneWorld, times: NDArrayF64) -> _SceneMotion:
    """The ego poses, calibration and object states at ``(N,)`` sweep ``times`` (s), as stored."""
    e = ego_poses_global(world, times)
    ego_t = e[:, :3, 3]
    ego_q = rotmat_to_quat(e[:, :3, :3])
    cal_t, cal_q = lidar_calibration()
    states = object_states(world, times)
    return _SceneMotion(
        ego_t=ego_t, ego_q=ego_q, global_T_ego=transform_from_pose(ego_t, ego_q), cal_t=cal_t, cal_q=cal_q,
        ego_T_lidar=transform_from_pose(np.array(cal_t), np.array(cal_q)), states=states,
        static=static_boxes_global(world), ground=ground_plane_global(world),
        refl=np.concatenate([world.static_reflectivity, [a.reflectivity for a in world.agents]]),
        obj_quat=quat_from_yaw(states.yaw))


def _scene_tokens(ns: str, name: str, clock: _SweepClock) -> _SceneTokens:
    """The tokens of scene ``name``'s records in namespace ``ns``."""
    n_sweeps, kf_idx = len(clock.stamps), clock.kf_idx
    sample_tokens = {int(i): make_token(ns, "sample", name, int(i)) for i in kf_idx}
    next_kf = np.minimum(np.searchsorted(kf_idx, np.arange(n_sweeps)), len(kf_idx) - 1)
    return _SceneTokens(
        scene=make_token(ns, "scene", name), log=make_token(ns, "log", name),
        calib=make_token(ns, "calibrated_sensor", name, "LIDAR_TOP"),
        sample_data=[make_token(ns, "sample_data", name, i) for i in range(n_sweeps)],
        sample=sample_tokens, sweep_sample=[sample_tokens[int(kf_idx[k])] for k in next_kf])


def _write_sweeps(job: SceneJob, clock: _SweepClock, motion: _SceneMotion, tokens: _SceneTokens,
                  calib_rec: Record, n_static: int, rng_lidar: np.random.Generator,
                  progress: ProgressFn | None) -> _Sweeps:
    """Cast, write and record every sweep in time order (``rng_lidar`` consumed sweep by sweep).

    Boxes cast are the ``n_static`` static boxes, then the agents. Keyframe sweeps also get the
    agents' devkit point counts and visibilities (:func:`_keyframe_counts`).
    """
    model = lidar_mod.LidarModel()
    staging = Path(job.staging)
    states, static, n_obj = motion.states, motion.static, len(motion.states.size)
    n_sweeps = len(clock.stamps)
    out = _Sweeps(ego_recs=[], sd_recs=[], point_obj=[], point_kind=[], n_points=[],
                  kf_counts=np.zeros((len(clock.kf_idx), n_obj), dtype=np.int64),
                  kf_vis=np.zeros((len(clock.kf_idx), n_obj)))
    for i in range(n_sweeps):
        stamp, sd_token = int(clock.stamps[i]), tokens.sample_data[i]
        boxes = np.concatenate([static, states.boxes(i)]) if n_obj else static
        global_T_lidar = motion.global_T_ego[i] @ motion.ego_T_lidar
        hits = lidar_mod.cast(model, global_T_lidar, boxes, motion.ground)
        pts, hit, _ = lidar_mod.sample_returns(model, hits, motion.refl, rng_lidar)
        folder = "samples" if clock.is_kf[i] else "sweeps"
        fname = f"{folder}/LIDAR_TOP/{job.log.logfile}__LIDAR_TOP__{stamp}.pcd.bin"
        pts.tofile(staging / fname)
        out.point_obj.append(np.where(hit >= n_static, hit - n_static, -1).astype(np.int16))
        out.point_kind.append(np.where(hit == lidar_mod.HIT_GROUND, 0,
                                       np.where(hit >= n_static, 2, 1)).astype(np.uint8))
        out.n_points.append(len(pts))
        ego_rec = {"token": sd_token, "timestamp": stamp, "translation": floats(motion.ego_t[i]),
                   "rotation": floats(motion.ego_q[i])}
        out.ego_recs.append(ego_rec)
        out.sd_recs.append({"token": sd_token, "sample_token": tokens.sweep_sample[i], "ego_pose_token": sd_token,
                            "calibrated_sensor_token": tokens.calib, "timestamp": stamp,
                            "fileformat": "pcd", "is_key_frame": bool(clock.is_kf[i]), "height": 0, "width": 0,
                            "filename": fname})
        if clock.is_kf[i]:
            k = int(np.searchsorted(clock.kf_idx, i))
            pg = lidar_to_global_devkit(pts, ego_rec, calib_rec)
            _keyframe_counts(model, motion, i, global_T_lidar[:2, 3], pg, hits, n_static,
                             out.kf_counts[k], out.kf_vis[k])
        if progress is not None:
            progress(1, n_sweeps, job.name)
    return out


def _keyframe_counts(model: lidar_mod.LidarModel, motion: _SceneMotion, i: int, sensor_xy: NDArrayF64,
                     points_global: NDArrayF64, hits: lidar_mod.RayHits, n_static: int,
                     counts: NDArrayI64, vis: NDArrayF64) -> None:
    """Fill one keyframe's ``(M,)`` ``counts`` (devkit ``num_lidar_pts``) and ``vis`` rows in place.

    Args:
        model: the sensor. motion: the scene's states; ``i`` is the keyframe's sweep index.
        sensor_xy: ``(2,)`` global sensor position. points_global: ``(3, P)`` the sweep's points,
            transformed as the devkit does. hits: the sweep's cast (boxes: ``n_static`` static first).
        counts, vis: ``(M,)`` rows to fill (agents beyond ``max_range + 15`` m keep count 0).
    """
    cross = hits.n_crossing[n_static:]
    near = hits.n_nearest[n_static:]
    vis[:] = np.where(cross > 0, near / np.maximum(cross, 1), 0.0)
    states, obj_quat = motion.states, motion.obj_quat[i]
    dist = np.hypot(*(states.center[i, :, :2] - sensor_xy).T)
    for j in np.nonzero(dist < model.max_range + 15.0)[0]:
        counts[j] = count_points_in_annotation(
            points_global, floats(states.center[i, j]), floats(states.size[j]), floats(obj_quat[j]))


def _annotate(ns: str, name: str, world: SceneWorld, clock: _SweepClock, motion: _SceneMotion,
              tokens: _SceneTokens, kf_counts: NDArrayI64, kf_vis: NDArrayF64) -> _Annotations:
    """An agent is annotated from its first to its last keyframe with at least one point.

    Args:
        ns, name: token namespace and scene name. world, clock, motion, tokens: the scene.
        kf_counts, kf_vis: ``(K, M)`` point counts and visibilities of the agents at the keyframes.
    """
    states, kf_idx = motion.states, clock.kf_idx
    n_obj = len(world.agents)
    seen = kf_counts > 0
    ann = _Annotations(instances=[], annotations=[], annotated=np.zeros((len(clock.stamps), n_obj), dtype=bool),
                       instance_tokens=np.full(n_obj, "", dtype="<U32"), by_class={})
    ann_by_kf: dict[int, list[Record]] = {k: [] for k in range(len(kf_idx))}
    for j, ag in enumerate(world.agents):
        ks = np.nonzero(seen[:, j])[0]
        if len(ks) == 0:
            continue
        inst = make_token(ns, "instance", name, j)
        ann.instance_tokens[j] = inst
        chain_recs = []
        for k in range(int(ks[0]), int(ks[-1]) + 1):
            i = int(kf_idx[k])
            rec = {"token": make_token(ns, "sample_annotation", name, j, k),
                   "sample_token": tokens.sample[i], "instance_token": inst,
                   "visibility_token": visibility_token(float(kf_vis[k, j])),
                   "attribute_tokens": [], "translation": floats(states.center[i, j]),
                   "size": floats(states.size[j]), "rotation": floats(motion.obj_quat[i, j]),
                   "num_lidar_pts": int(kf_counts[k, j]), "num_radar_pts": 0}
            att = attribute_name(ag.category, float(states.speed[i, j]), ag.parked, ag.rider)
            if att:
                rec["attribute_tokens"] = [attribute_token(att)]
            chain_recs.append(rec)
            ann_by_kf[k].append(rec)
            ann.annotated[i, j] = True
        chain(chain_recs)
        cls = detection_class(ag.category)
        ann.by_class[cls] = ann.by_class.get(cls, 0) + len(chain_recs)
        ann.instances.append({"token": inst, "category_token": category_token(ag.category),
                              "nbr_annotations": len(chain_recs), "first_annotation_token": chain_recs[0]["token"],
                              "last_annotation_token": chain_recs[-1]["token"]})
    ann.annotations = [r for k in range(len(kf_idx)) for r in ann_by_kf[k]]
    return ann


def _truth_arrays(name: str, world: SceneWorld, clock: _SweepClock, motion: _SceneMotion, tokens: _SceneTokens,
                  sweeps: _Sweeps, ann: _Annotations) -> dict[str, NDArrayAny]:
    """The truth sidecar's arrays, in file order (``data_schema/synthetic_truth.md``)."""
    states = motion.states
    n_obj = len(world.agents)
    cat_names = [a.category for a in world.agents]
    offsets = np.concatenate([[0], np.cumsum(sweeps.n_points)]).astype(np.int64)
    return {
        "format_version": np.array(FORMAT_VERSION, dtype=np.int32),
        "scene_name": np.array(name),
        "sample_data_token": np.array(tokens.sample_data, dtype="<U32"),
        "sample_token": np.array(tokens.sweep_sample, dtype="<U32"),
        "timestamp": clock.stamps.astype(np.int64),
        "is_key_frame": clock.is_kf,
        "global_T_ego": motion.global_T_ego,
        "ego_T_lidar": motion.ego_T_lidar,
        "instance_token": ann.instance_tokens,
        "object_category": np.array(cat_names, dtype="<U40").reshape(n_obj),
        "object_class": np.array([CATEGORY_TO_DETECTION.get(c, "") for c in cat_names], dtype="<U24").reshape(n_obj),
        "object_size": states.size,
        "object_center": states.center,
        "object_rotation": motion.obj_quat,
        "object_yaw": states.yaw,
        "object_velocity": states.velocity,
        "object_yaw_rate": states.yaw_rate,
        "object_annotated": ann.annotated,
        "object_parked": np.array([a.parked for a in world.agents], dtype=bool).reshape(n_obj),
        "point_offset": offsets,
        "point_object": np.concatenate(sweeps.point_obj) if sweeps.point_obj else np.zeros(0, np.int16),
        "point_kind": np.concatenate(sweeps.point_kind) if sweeps.point_kind else np.zeros(0, np.uint8),
        "static_boxes": motion.static,
        "static_kind": world.static_kind,
        "ground_plane": motion.ground,
    }
