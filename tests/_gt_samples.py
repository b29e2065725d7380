"""Samples for the flowdet tests: a hand-made scene whose GT comes from the real GT code.

The *scene* is made here: each object moves with a constant velocity and yaw rate in W, is annotated
at 2 Hz keyframes (GLOBAL-frame :class:`~nusc_flowgt.gt.interp.Track`), and has points drawn inside its
box at every sweep; ground points lie on a plane below every box's bottom face. Every GT array of the
returned :class:`~nusc_flowgt.sample.Sample` (instance, segment, flow, flow_valid, motions,
motion_valid, boxes, boxes_sweep, box_source, dynamic flags) is what
:func:`nusc_flowgt.gt.labels.compute_sample_gt` gives for those points and tracks with the build's
default :class:`~nusc_flowgt.gt.config.GTConfig`; the time lags are
:func:`nusc_flowgt.gt.labels.time_lag_seconds` and the keyframe velocity is the devkit's ``box_velocity`` rule
(:func:`nusc_flowgt.plan.annotation_velocity`) rotated to W as the build's infos do. The Sample is
assembled field by field as :meth:`nusc_flowgt.io.BuildReader.read` assembles a stored one, so a test
on it runs on GT a build would store. The steps other hand-made scenes share are here too:
:func:`keyframe_track`, :func:`keyframes_before`, :func:`keyframe_velocity` and :func:`labelled_sample`
(the GT and the assembly).

The scene is drawn so that the GT code labels it as intended: objects never overlap at any sweep,
points lie well inside their box (``|local| <= 0.47`` of each size), and the ground lies at least
5 cm below every box's bottom face (the build's default ``box_margin_below`` is 0). Annotated
instances have annotations at the keyframe, the one after it, and enough before it to cover the
window (so their boxes are EXACT at sweep 0, INTERPOLATED before); vanished instances are annotated
only before the keyframe (their boxes in the window are EXTRAPOLATED, their points flow-invalid).
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from nusc_flowgt.geometry import make_transform, matmul, quat_to_rotmat, rotmat_to_quat
from nusc_flowgt.gt import GTConfig, Track, compute_sample_gt, time_lag_seconds
from nusc_flowgt.gtdb.boxes import bev_overlap, rotz
from nusc_flowgt.plan import annotation_velocity
from nusc_flowgt.sample import Sample

#: Typical (w, l, h) per class, metres.
CLASS_SIZES: dict[str, tuple[float, float, float]] = {
    "car": (1.9, 4.6, 1.7), "truck": (2.5, 7.0, 2.9), "construction_vehicle": (2.8, 6.5, 3.2),
    "bus": (2.9, 11.0, 3.5), "trailer": (2.9, 12.0, 3.9), "barrier": (2.5, 0.5, 1.0),
    "motorcycle": (0.8, 2.1, 1.5), "bicycle": (0.6, 1.7, 1.3), "pedestrian": (0.7, 0.7, 1.8),
    "traffic_cone": (0.4, 0.4, 1.1),
}
#: Height of the ground plane in W, m; box bottoms are ``GROUND_GAP_M`` above it.
GROUND_Z = -1.8
#: m between the ground plane and every box's bottom face.
GROUND_GAP_M = 0.1
#: Largest |noise| of the ground points' heights, m (well under ``GROUND_GAP_M``).
GROUND_NOISE_M = 0.05
#: Keyframe timestamp of every sample, microseconds, and the keyframe (annotation) interval.
KEYFRAME_US = 10_000_000
KEYFRAME_INTERVAL_US = 500_000
#: Points of an object are drawn in ``[-POINT_FILL, POINT_FILL]`` of each box size (box frame).
POINT_FILL = 0.47
#: m each footprint is enlarged by when objects are checked for overlap at every sweep.
PLACEMENT_GAP_M = 0.5


def random_global_T_W(rng: np.random.Generator) -> np.ndarray:
    """A plausible ``(4, 4)`` float64 ``global_T_W``: a city-scale offset, any heading, a slight tilt."""
    yaw = rng.uniform(-np.pi, np.pi)
    tilt = rng.normal(0.0, 0.02, size=2)
    rot = matmul(rotz(yaw), quat_to_rotmat(np.array([1.0, tilt[0], tilt[1], 0.0])))
    return make_transform(rot, np.array([rng.uniform(300, 2000), rng.uniform(300, 2000), 1.8]))


def _place(rng: np.random.Generator, m: int, extent: float,
           sweep_boxes: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """``(m, 2)`` keyframe BEV centres in W, drawn in ``[-extent, extent]^2`` one object after the other:
    at least 8 m apart at the keyframe and no two footprints (enlarged by :data:`PLACEMENT_GAP_M`)
    overlapping at any sweep, ``sweep_boxes`` mapping the first ``i`` objects' centres ``(i, 2)`` to their
    boxes ``(i, S, 7)`` at the sweeps. After 200 draws an object keeps its last one."""
    centers = np.zeros((m, 2))
    for i in range(m):
        for _ in range(200):
            centers[i] = rng.uniform(-extent, extent, size=2)
            if i == 0:
                break
            far = np.all(np.linalg.norm(centers[:i] - centers[i], axis=1) > 8.0)
            boxes = sweep_boxes(centers[: i + 1])                     # (i + 1, S, 7)
            if far and not bev_overlap(boxes[:i], boxes[i:i + 1], margin=PLACEMENT_GAP_M).any():
                break
    return centers


def keyframe_track(times_us: np.ndarray, W_T_O: np.ndarray, global_T_W: np.ndarray, size: np.ndarray) -> Track:
    """GLOBAL-frame :class:`Track` of box poses ``W_T_O`` ``(A, 4, 4)`` at ``times_us`` ``(A,)`` int64 us
    (ascending), size ``(3,)`` ``w, l, h`` at every annotation; ``global_T_W`` ``(4, 4)``."""
    g_T_o = matmul(global_T_W, W_T_O)
    return Track(times_us=times_us, centers=g_T_o[:, :3, 3], quats=rotmat_to_quat(g_T_o[:, :3, :3]),
                 sizes=np.repeat(size[None], len(times_us), axis=0))


def keyframes_before(oldest_lag_s: float) -> int:
    """How many keyframes before this one (at least 1) an instance annotated since before the window
    needs so that every sweep of a window reaching ``oldest_lag_s`` s back lies inside its annotations."""
    return max(1, math.ceil(oldest_lag_s * 1e6 / KEYFRAME_INTERVAL_US - 1e-9))


def keyframe_velocity(track: Track, key_j: np.ndarray, token: str, global_T_W: np.ndarray) -> np.ndarray:
    """``(3,)`` float64 m/s velocity in W of ``track`` at this keyframe, as a build's infos hold it.

    The track's annotations are at keyframes ``key_j`` ``(A,)`` (``t + j * KEYFRAME_INTERVAL_US``,
    ascending, 0 among them), linked ``prev`` / ``next`` as the devkit's tables link them; the velocity
    is the devkit's ``box_velocity`` rule (:func:`nusc_flowgt.plan.annotation_velocity`) in GLOBAL,
    rotated to W by ``global_T_W`` ``(4, 4)``. ``token`` names the keyframe samples."""
    g_c = track.centers
    sample_time = {f"{token}-key{j}": int(t) for j, t in zip(key_j, track.times_us)}
    recs = {f"a{j}": {"token": f"a{j}", "sample_token": f"{token}-key{j}", "translation": g_c[n].tolist(),
                      "prev": f"a{j - 1}" if n > 0 else "", "next": f"a{j + 1}" if n + 1 < len(key_j) else ""}
            for n, j in enumerate(key_j)}
    v_global = annotation_velocity(recs["a0"], recs, sample_time)
    assert v_global is not None
    return matmul(np.asarray(v_global, dtype=np.float64)[None], global_T_W[:3, :3])[0]   # W_R_global v


def labelled_sample(xyz: np.ndarray, sweep_index: np.ndarray, intensity: np.ndarray, sweep_times_us: np.ndarray,
                    global_T_W: np.ndarray, tracks: list[Track], annotated: np.ndarray, nsweeps: int, *,
                    token: str, scene: str, instance_tokens: list[str], instance_class: list[str],
                    velocity: np.ndarray, num_lidar_pts: np.ndarray, attribute: list[str]) -> Sample:
    """The :class:`Sample` of a hand-made scene, its GT from the real GT code.

    Every GT array (instance, segment, flow, flow_valid, motions, motion_valid, boxes, boxes_sweep,
    box_source, dynamic flags) is what :func:`compute_sample_gt` with ``GTConfig()`` gives for the
    points and tracks, as a build computes it (on the stored float32 coordinates); the time lags are
    :func:`time_lag_seconds`; the fields are assembled as :meth:`nusc_flowgt.io.BuildReader.read`
    assembles a stored sample.

    Args:
        xyz: ``(N, 3)`` float32 points in W. sweep_index: ``(N,)`` uint8, each ``< S``.
        intensity: ``(N,)`` intensities.
        sweep_times_us: ``(S,)`` int64 sweep timestamps, ``[0]`` the keyframe's (and the sample's).
        global_T_W: ``(4, 4)`` float64 keyframe LIDAR_TOP frame in global.
        tracks: ``M`` GLOBAL-frame tracks. annotated: ``(M,)`` bool, annotated at this keyframe.
        nsweeps: the build's window length ``K`` (``>= S``).
        token, scene, instance_tokens, instance_class, attribute: the sample's and instances' names.
        velocity: ``(M, 3)`` m/s in W. num_lidar_pts: ``(M,)`` the annotations' point counts.
    """
    gt = compute_sample_gt(xyz, sweep_index, sweep_times_us, global_T_W, tracks, annotated, nsweeps, GTConfig())
    t_key = int(sweep_times_us[0])
    lag32 = time_lag_seconds(t_key, sweep_times_us)
    n = xyz.shape[0]
    points = np.empty((n, 5), np.float32)
    points[:, :3] = xyz
    points[:, 3] = intensity
    points[:, 4] = lag32[sweep_index] if n else 0
    return Sample(
        token=token, scene=scene, timestamp=t_key, global_T_W=global_T_W, num_sweeps=len(sweep_times_us),
        points=points, sweep_index=sweep_index, instance=gt.instance.astype(np.int32), segment=gt.segment,
        flow=gt.flow, flow_valid=gt.flow_valid, instance_tokens=instance_tokens, instance_class=instance_class,
        instance_dynamic=gt.dynamic, instance_annotated=annotated,
        motions=gt.motions, motion_valid=gt.motion_valid, boxes=gt.boxes, boxes_sweep=gt.boxes_sweep,
        box_source=gt.box_source, velocity=np.asarray(velocity).astype(np.float32),
        num_lidar_pts=np.asarray(num_lidar_pts).astype(np.int32), attribute=attribute,
    )


def make_synthetic_sample(
    rng: np.random.Generator,
    *,
    num_objects: int = 4,
    nsweeps: int = 10,
    num_sweeps: int | None = None,
    points_per_sweep: int = 40,
    num_background: int = 2000,
    extent: float = 20.0,
    sweep_dt: float = 0.05,
    classes: tuple[str, ...] = ("car", "pedestrian", "truck", "bicycle"),
    speed: tuple[float, float] = (3.0, 10.0),
    static_fraction: float = 0.25,
    num_vanished: int = 0,
    global_T_W: np.ndarray | None = None,
    token: str = "synthetic-0",
) -> Sample:
    """A sample of ``num_objects`` annotated objects (some moving) and ``num_vanished`` vanished ones.

    Args:
        rng: random generator (the sample is a pure function of its state and the arguments).
        num_objects: annotated instances; the first ``round(static_fraction * num_objects)`` are parked.
        nsweeps: the build's window length ``K``; ``num_sweeps`` (default ``K``) sweeps really exist.
        points_per_sweep: points drawn inside each object's box at each sweep.
        num_background: ground points, spread over the sweeps.
        extent: objects' keyframe centres lie in ``[-extent, extent]^2`` (metres, W).
        sweep_dt: s between sweeps (sweep ``k`` is at ``t - k * sweep_dt``; whole microseconds).
        classes: detection class of object ``i`` is ``classes[i % len(classes)]``.
        speed: m/s range of the moving objects (any heading; yaw rate in ``[-0.4, 0.4]`` rad/s).
        num_vanished: extra instances annotated only at earlier keyframes (not at this one): their
            points are theirs (``instance``) but flow-invalid, their motions invalid.
        global_T_W: ``(4, 4)`` float64 keyframe LIDAR_TOP frame in global; random by default.
        token: sample token; instance tokens are ``f"{token}-inst{i}"``.

    Returns:
        A :class:`Sample` (``N`` points in W, ``M = num_objects + num_vanished`` instances, ``K =
        nsweeps``) whose GT arrays are those of :func:`compute_sample_gt` with ``GTConfig()``.
    """
    k_all = nsweeps
    k_real = nsweeps if num_sweeps is None else num_sweeps
    if not 1 <= k_real <= k_all:
        raise ValueError(f"need 1 <= num_sweeps <= nsweeps, got {k_real} and {k_all}")
    m_total = num_objects + num_vanished
    names = [str(classes[i % len(classes)]) for i in range(m_total)]
    sizes = np.array([CLASS_SIZES[n] for n in names], dtype=np.float64).reshape(m_total, 3)  # (M, 3) w, l, h
    yaw0 = rng.uniform(-np.pi, np.pi, size=m_total)
    n_static = int(round(static_fraction * num_objects))
    spd = rng.uniform(*speed, size=m_total)
    spd[:n_static] = 0.0
    yaw_rate = rng.uniform(-0.4, 0.4, size=m_total)
    yaw_rate[:n_static] = 0.0
    vel = np.zeros((m_total, 3))                                          # (M, 3) m/s in W
    vel[:, 0], vel[:, 1] = spd * np.cos(yaw0), spd * np.sin(yaw0)
    z0 = GROUND_Z + GROUND_GAP_M + sizes[:, 2] / 2                        # (M,) centre heights

    def boxes_at(centers_xy: np.ndarray, lags_s: np.ndarray) -> np.ndarray:
        """``(m, L, 7)`` boxes in W of the first ``m`` objects (keyframe centres ``(m, 2)``) at time lags
        ``(L,)`` s (negative: after the keyframe)."""
        m = centers_xy.shape[0]
        ctr = np.concatenate([centers_xy, z0[:m, None]], axis=1)
        c = ctr[:, None, :] - vel[:m, None, :] * lags_s[None, :, None]           # (m, L, 3)
        yaw = yaw0[:m, None] - yaw_rate[:m, None] * lags_s[None]                  # (m, L)
        wlh = np.broadcast_to(sizes[:m, None], c.shape)
        return np.concatenate([c, wlh, yaw[..., None]], axis=2)

    sweep_times = KEYFRAME_US - np.round(np.arange(k_real) * sweep_dt * 1e6).astype(np.int64)   # (S,) us
    lags = (KEYFRAME_US - sweep_times) * 1e-6                                                   # (S,) s
    centers = _place(rng, m_total, extent, lambda c: boxes_at(c, lags))                       # (M, 2)

    # Annotations (2 Hz keyframes): annotated instances from before the window to the next keyframe,
    # vanished ones up to the keyframe before this one (at least two, so the window's boxes extrapolate).
    n_prev = keyframes_before(float(lags[-1]))
    key_j = np.arange(-n_prev - 1, 2)                                    # keyframes t + j * interval
    key_us = KEYFRAME_US + key_j * KEYFRAME_INTERVAL_US
    g_T_w = random_global_T_W(rng) if global_T_W is None else np.asarray(global_T_W, dtype=np.float64)
    annotated = np.arange(m_total) < num_objects
    ann_boxes = boxes_at(centers, (KEYFRAME_US - key_us) * 1e-6)          # (M, J, 7) in W
    ann_poses = make_transform(rotz(ann_boxes[..., 6]), ann_boxes[..., :3])
    tracks, velocity = [], np.full((m_total, 3), np.nan)
    for i in range(m_total):
        keep = key_j >= -n_prev if annotated[i] else key_j < 0             # vanished: n_prev + 1 >= 2 of them
        tracks.append(keyframe_track(key_us[keep], ann_poses[i, keep], g_T_w, sizes[i]))
        if annotated[i]:
            velocity[i] = keyframe_velocity(tracks[-1], key_j[keep], token, g_T_w)

    # The scene's points: inside each object's box at each sweep (box frame -> W), then the ground.
    sweep_boxes = boxes_at(centers, lags)                                  # (M, S, 7) in W
    W_T_O = make_transform(rotz(sweep_boxes[..., 6]), sweep_boxes[..., :3])
    parts: list[np.ndarray] = []
    part_sweep: list[np.ndarray] = []
    bg_sweep = rng.integers(0, k_real, size=num_background)
    r = np.sqrt(rng.uniform(1.0, (1.4 * extent) ** 2, size=num_background))
    a = rng.uniform(-np.pi, np.pi, size=num_background)
    ground = np.stack([r * np.cos(a), r * np.sin(a),
                       GROUND_Z + np.clip(rng.normal(0, 0.03, size=num_background), -GROUND_NOISE_M,
                                          GROUND_NOISE_M)], axis=1)
    for k in range(k_real):
        local = rng.uniform(-POINT_FILL, POINT_FILL, size=(m_total, points_per_sweep, 3)) * sizes[:, None, [1, 0, 2]]
        world = np.einsum("mij,mpj->mpi", W_T_O[:, k, :3, :3], local) + W_T_O[:, k, None, :3, 3]
        parts += [world.reshape(-1, 3), ground[bg_sweep == k]]
        part_sweep += [np.full(m_total * points_per_sweep, k), np.full(int((bg_sweep == k).sum()), k)]
    xyz = np.concatenate(parts).astype(np.float32)                         # (N, 3) W, sweep 0 first
    sweep_index = np.concatenate(part_sweep).astype(np.uint8)              # (N,)
    intensity = rng.uniform(0, 100, size=xyz.shape[0])
    return labelled_sample(
        xyz, sweep_index, intensity, sweep_times, g_T_w, tracks, annotated, k_all, token=token,
        scene="scene-synthetic", instance_tokens=[f"{token}-inst{i}" for i in range(m_total)], instance_class=names,
        velocity=velocity, num_lidar_pts=np.where(annotated, points_per_sweep, 0),
        attribute=["" for _ in range(m_total)])
