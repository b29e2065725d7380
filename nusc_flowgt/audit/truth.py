"""The exact truth of a built sample from the synthetic world's truth sidecar (definitions: :mod:`nusc_flowgt.audit`).

:class:`SceneTruth` reads one scene's ``synthetic_truth/<scene>.npz``; :func:`sample_truth` gives every
point of a built sample its true object, true flow, class row, motion, box source and true segment
(:class:`PointTruth`).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF64, NDArrayInt, NDArrayStr
from nusc_flowgt.audit.codes import BACKGROUND_CLASS, Motion, PolicySource, class_code
from nusc_flowgt.constants import Segment, detection_class
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.geometry import inv_transform, transform_from_pose
from nusc_flowgt.sample import Sample

#: Folder of the truth sidecar inside a synthetic dataroot.
TRUTH_DIR: Final[str] = "synthetic_truth"
#: Speed change (m/s) or speed below which motion counts as constant / still.
SPEED_TOL: Final[float] = 1e-3
#: Yaw rate (rad/s) below which an object counts as not turning.
YAW_RATE_TOL: Final[float] = 1e-3


@dataclass(frozen=True, eq=False)
class SceneTruth:
    """The truth sidecar of one scene (the arrays the audit needs; ``T`` sweeps, ``M`` objects).

    Attributes:
        scene: scene name.
        sample_data_token: ``(T,)`` LIDAR_TOP sample_data tokens, time order.
        is_key_frame: ``(T,)`` bool.
        instance_token: ``(M,)`` instance tokens (``""`` never annotated).
        object_category: ``(M,)`` nuScenes category names.
        global_T_object: ``(T, M, 4, 4)`` float64 exact object poses in the global frame.
        velocity: ``(T, M, 3)`` float64 m/s, global. yaw_rate: ``(T, M)`` float64 rad/s.
        point_offset: ``(T + 1,)`` int64. point_object: ``(P,)`` int16 object hit by each point (-1 none).
    """

    scene: str
    sample_data_token: NDArrayStr
    is_key_frame: NDArrayBool
    instance_token: NDArrayStr
    object_category: NDArrayStr
    global_T_object: NDArrayF64
    velocity: NDArrayF64
    yaw_rate: NDArrayF64
    point_offset: NDArrayInt
    point_object: NDArrayInt
    row_of_token: Mapping[str, int] = field(repr=False)
    object_of_token: Mapping[str, int] = field(repr=False)

    @classmethod
    def load(cls, path: Path | str) -> "SceneTruth":
        """Read ``synthetic_truth/<scene>.npz``."""
        p = Path(path)
        if not p.is_file():
            raise FlowGTError(f"{p}: truth file missing; the audit needs a dataroot written by "
                              "`flowgt make-synthetic` (real nuScenes has no truth to audit against)")
        with np.load(p, allow_pickle=False) as z:
            center = np.asarray(z["object_center"], dtype=np.float64)
            rot = np.asarray(z["object_rotation"], dtype=np.float64)
            tokens = np.asarray(z["sample_data_token"])
            inst = np.asarray(z["instance_token"])
            t, m = center.shape[:2]
            return cls(
                scene=str(z["scene_name"]), sample_data_token=tokens,
                is_key_frame=np.asarray(z["is_key_frame"], dtype=bool),
                instance_token=inst, object_category=np.asarray(z["object_category"]),
                global_T_object=transform_from_pose(center.reshape(-1, 3), rot.reshape(-1, 4)).reshape(t, m, 4, 4),
                velocity=np.asarray(z["object_velocity"], dtype=np.float64),
                yaw_rate=np.asarray(z["object_yaw_rate"], dtype=np.float64),
                point_offset=np.asarray(z["point_offset"], dtype=np.int64),
                point_object=np.asarray(z["point_object"]),
                row_of_token={str(tok): i for i, tok in enumerate(tokens)},
                object_of_token={str(tok): j for j, tok in enumerate(inst) if str(tok)},
            )

    @property
    def num_objects(self) -> int:
        """``M``."""
        return int(self.instance_token.shape[0])


def true_rectifications(global_T_object: NDArrayF64, rows: NDArrayInt, global_T_W: NDArrayF64) -> NDArrayF64:
    """Exact rectification transforms ``R[j, k] = W_T_j(t) @ inv(W_T_j(t - k))`` in W.

    Args:
        global_T_object: ``(T, M, 4, 4)`` exact object poses (global) at every sweep of the scene.
        rows: ``(S,)`` sweep rows of the window, ``rows[0]`` the keyframe (k = 0), ``rows[k]`` k back.
        global_T_W: ``(4, 4)`` the keyframe LIDAR_TOP frame in global.

    Returns:
        ``(M, S, 4, 4)`` float64 (``R[:, 0]`` is the identity up to rounding).
    """
    g = np.asarray(global_T_object, dtype=np.float64)[np.asarray(rows, dtype=np.int64)]   # (S, M, 4, 4)
    W_T_g = inv_transform(np.asarray(global_T_W, dtype=np.float64))
    W_T_O = np.swapaxes(W_T_g @ g, 0, 1)                                                # (M, S, 4, 4)
    result: NDArrayF64 = W_T_O[:, :1] @ inv_transform(W_T_O)
    return result


def classify_motion(velocity: NDArrayF64, yaw_rate: NDArrayF64, speed_tol: float = SPEED_TOL,
                    yaw_rate_tol: float = YAW_RATE_TOL) -> NDArrayInt:
    """:class:`Motion` code of each object from its exact velocities over a span of sweeps.

    Args:
        velocity: ``(T', M, 3)`` m/s at the span's sweeps. yaw_rate: ``(T', M)`` rad/s.

    Returns:
        ``(M,)`` int8: TURNING if ``max |yaw_rate| >= yaw_rate_tol``; else ACCELERATING if the velocity
        vector changes by ``>= speed_tol`` over the span; else STATIC if the speed stays below
        ``speed_tol``; else CONSTANT_VELOCITY.
    """
    v = np.asarray(velocity, dtype=np.float64)
    w = np.asarray(yaw_rate, dtype=np.float64)
    turning = np.abs(w).max(axis=0) >= yaw_rate_tol
    change = np.linalg.norm(v - v[:1], axis=2).max(axis=0) >= speed_tol
    still = np.linalg.norm(v, axis=2).max(axis=0) < speed_tol
    return np.where(turning, Motion.TURNING, np.where(change, Motion.ACCELERATING,
                    np.where(still, Motion.STATIC, Motion.CONSTANT_VELOCITY))).astype(np.int8)


@dataclass(frozen=True, eq=False)
class PointTruth:
    """Per-point truth of one sample (``N`` points, the sample's order).

    Attributes:
        obj: ``(N,)`` int32 truth object of each point, -1 for ground / static structures.
        flow: ``(N, 3)`` float64 true rectification offset in W (0 for the background).
        class_code: ``(N,)`` int8 index into :data:`CLASS_NAMES`.
        motion: ``(N,)`` int8 :class:`Motion`.
        source: ``(N,)`` int8 :class:`PolicySource`.
        segment: ``(N,)`` uint8 true :class:`~nusc_flowgt.constants.Segment`.
        instance_ok: ``(N,)`` bool, the GT instance is the true one (none for none).
    """

    obj: NDArrayInt
    flow: NDArrayF64
    class_code: NDArrayInt
    motion: NDArrayInt
    source: NDArrayInt
    segment: NDArrayInt
    instance_ok: NDArrayBool


def _window_point_objects(truth: SceneTruth, rows: Sequence[int] | NDArrayInt, counts: Sequence[int],
                          paths: Sequence[str], dataroot: Path | None) -> NDArrayInt:
    """Truth object of every point of the window, in the build's order (sweep 0 first, file order)."""
    parts = []
    for k, (i, n) in enumerate(zip(rows, counts)):
        obj = truth.point_object[truth.point_offset[i]:truth.point_offset[i + 1]]
        if obj.shape[0] != n:   # the build dropped non-finite points: find which from the file
            if dataroot is None:
                raise FlowGTError(f"{truth.scene}: sweep {paths[k]} has {obj.shape[0]} points in the truth and "
                                  f"{n} in the build; give the dataroot so the dropped points can be found")
            from nusc_flowgt.io import read_pcd_bin

            raw = read_pcd_bin(dataroot / paths[k])
            finite = np.isfinite(raw[:, :4]).all(axis=1)
            if raw.shape[0] != obj.shape[0] or int(finite.sum()) != n:
                raise FlowGTError(f"{dataroot / paths[k]}: {raw.shape[0]} points ({int(finite.sum())} finite), the "
                                  f"truth has {obj.shape[0]} and the build {n}: the build does not come from "
                                  "this dataroot; rebuild it or pass the dataroot it was built from")
            obj = obj[finite]
        parts.append(obj)
    return np.concatenate(parts).astype(np.int32) if parts else np.zeros(0, np.int32)



def _window_rows(sample: Sample, info: Mapping[str, Any], truth: SceneTruth) -> NDArrayInt:
    """``(S,)`` int64 truth rows of the window's sweeps (``info["sweep_tokens"]``), keyframe first."""
    try:
        return np.array([truth.row_of_token[str(t)] for t in info["sweep_tokens"]], dtype=np.int64)
    except KeyError as err:
        raise FlowGTError(f"sample {sample.token}: sweep {err.args[0]} is not in the truth of {truth.scene}; "
                          "the build does not come from this dataroot") from None


def _true_flow(sample: Sample, truth: SceneTruth, rows: NDArrayInt, obj: NDArrayInt,
               sweep: NDArrayInt) -> NDArrayF64:
    """``(N, 3)`` float64 true rectification offset in W of each point (0 for the background).

    Args:
        rows: ``(S,)`` truth rows of the window. obj: ``(N,)`` truth object per point (-1 none).
        sweep: ``(N,)`` int64 sweep index per point (0 = keyframe).
    """
    n = sample.points.shape[0]
    fg = obj >= 0
    flow = np.zeros((n, 3), dtype=np.float64)
    if np.any(fg) and truth.num_objects:
        rect = true_rectifications(truth.global_T_object, rows, sample.global_T_W)    # (M, S, 4, 4)
        t = rect[obj[fg], sweep[fg]]
        p = sample.points[fg, :3].astype(np.float64)
        flow[fg] = np.einsum("pij,pj->pi", t[:, :3, :3], p) + t[:, :3, 3] - p
    return flow


def _object_motion(truth: SceneTruth, rows: NDArrayInt) -> NDArrayInt:
    """``(M + 1,)`` int8 :class:`Motion` of each object over the keyframe interval(s) the window spans
    (from the keyframe at or before the oldest sweep to the sample's keyframe); row ``M`` is WORLD."""
    key_rows = np.flatnonzero(truth.is_key_frame)
    oldest = int(rows[-1])
    lo = int(key_rows[key_rows <= oldest].max()) if np.any(key_rows <= oldest) else 0
    span = np.arange(lo, int(rows[0]) + 1)
    return np.append(classify_motion(truth.velocity[span], truth.yaw_rate[span]), Motion.WORLD).astype(np.int8)


def _object_segment(truth: SceneTruth, rows: NDArrayInt, dynamic_threshold: float) -> NDArrayInt:
    """``(M + 1,)`` uint8 true :class:`~nusc_flowgt.constants.Segment` of each object (dynamic if its
    center moves more than ``dynamic_threshold`` m from the oldest sweep to the keyframe); row ``M``
    is the background."""
    center = truth.global_T_object[:, :, :3, 3]
    disp = np.linalg.norm(center[rows[0]] - center[int(rows[-1])], axis=1) if truth.num_objects else np.zeros(0)
    seg_obj = np.where(disp > dynamic_threshold, Segment.DYNAMIC_FG, Segment.STATIC_FG)
    return np.append(seg_obj, Segment.BACKGROUND).astype(np.uint8)


def _instance_objects(sample: Sample, truth: SceneTruth) -> NDArrayInt:
    """``(m + 1,)`` int64 truth object of each of the sample's ``m`` instances (-1 unknown), then -1
    for "no instance"."""
    return np.array([truth.object_of_token.get(str(tok), -1) for tok in sample.instance_tokens] + [-1],
                    dtype=np.int64)


def _source_table(sample: Sample, truth: SceneTruth, inst_obj: NDArrayInt) -> NDArrayInt:
    """``(M + 1, K)`` int8 :class:`PolicySource` of each truth object's GT box at each of the ``K``
    sweeps: the instance's box source, VANISHED when not annotated at the keyframe, UNLISTED when the
    object is none of the sample's instances; row ``M`` (the background) is NONE."""
    m = len(sample.instance_tokens)
    m_true = truth.num_objects
    k = sample.box_source.shape[1]
    src_table = np.full((m_true + 1, k), PolicySource.UNLISTED, dtype=np.int8)
    listed = inst_obj[:m] >= 0
    src_inst = np.where(sample.instance_annotated[:, None], sample.box_source.astype(np.int8),
                        np.int8(PolicySource.VANISHED))
    src_table[inst_obj[:m][listed]] = src_inst[listed]
    src_table[m_true] = PolicySource.NONE                       # the background row
    return src_table


def sample_truth(sample: Sample, info: Mapping[str, Any], truth: SceneTruth, dynamic_threshold: float,
                 dataroot: Path | None = None) -> PointTruth:
    """The truth of every point of a built sample (see :mod:`nusc_flowgt.audit` for the definitions).

    Args:
        sample: the sample as the build stores it (:meth:`nusc_flowgt.io.BuildReader.read`).
        info: its infos row (``sweep_tokens``, ``sweep_num_points``, ``sweep_paths``).
        truth: the sidecar of the sample's scene.
        dynamic_threshold: m, the build's threshold for the true segment.
        dataroot: needed only when the build dropped non-finite points.
    """
    rows = _window_rows(sample, info, truth)
    obj = _window_point_objects(truth, rows, info["sweep_num_points"], info["sweep_paths"], dataroot)
    n = sample.points.shape[0]
    if obj.shape[0] != n:
        raise FlowGTError(f"sample {sample.token}: {n} points in the build, {obj.shape[0]} in the truth; "
                          "the build does not come from this dataroot")
    obj_class = np.array([class_code(detection_class(c), c) for c in truth.object_category.tolist()]
                         + [BACKGROUND_CLASS], dtype=np.int8)
    fg = obj >= 0
    sweep = sample.sweep_index.astype(np.int64)
    inst_obj = _instance_objects(sample, truth)
    gt_obj = inst_obj[np.where(sample.instance >= 0, sample.instance, len(sample.instance_tokens))]
    idx = np.where(fg, obj, truth.num_objects)                  # the object's row, M for the background
    return PointTruth(obj=obj, flow=_true_flow(sample, truth, rows, obj, sweep), class_code=obj_class[idx],
                      motion=_object_motion(truth, rows)[idx],
                      source=_source_table(sample, truth, inst_obj)[idx, sweep],
                      segment=_object_segment(truth, rows, dynamic_threshold)[idx],
                      instance_ok=gt_obj == np.where(fg, obj, -1))
