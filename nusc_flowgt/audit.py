"""GT fidelity: the built GT scored against the synthetic world's exact truth, pure numpy.

A build derives its flow GT from 2 Hz keyframe annotations (docs/design.md section 3). The synthetic world
(docs/design.md section 5) knows every object's exact pose at every sweep and the object behind every
LiDAR point (``data_schema/synthetic_truth.md``), so the GT can be scored point by point:

* **True flow** of a point ``p`` (in W) of sweep ``k`` whose ray hit object ``j``:
  ``o_true = R_true @ p - p`` with ``R_true = W_T_j(t) @ inv(W_T_j(t - k))`` and
  ``W_T_j(.) = inv(global_T_W) @ global_T_j(.)`` from the truth poses at the two sweep timestamps.
  Ground and static structures have ``o_true = 0``. This is the GT definition with the exact poses
  in place of the interpolated boxes, applied to the same stored float32 point.
* **Error** of a point: ``||o_gt - o_true||`` (metres), over points whose GT is ``flow_valid``
  (what training and the metrics use). Points the GT marks invalid are counted, not scored.
* **True instance**: the point's truth object (of any category), none for ground and structures; the
  GT instance is right when it is that object (matched through the instance token), or none for none.
* **True segment**: 0 for ground and static structures; for an object (whatever its category: one
  without a detection class has class ``ignore`` and flow GT like the others) 2 if its true center
  moves more than the build's ``dynamic_threshold`` between the oldest sweep of the window and the
  keyframe, else 1 (the GT definition on the exact poses).

Points are grouped by

* **class** (:data:`CLASS_NAMES`): the truth object's detection class; for an object without one
  its category, as ``ignore (<category>)`` (``ignore`` alone for a category outside nuScenes v1.0);
  or ``background`` (ground and static structures);
* **motion** (:class:`Motion`) of the object over the keyframe interval(s) the window spans (from the
  keyframe at or before the window's oldest sweep to the sample's keyframe), from the exact speeds
  and yaw rates at every sweep of that span: ``static``, ``constant_velocity`` (straight at
  constant speed: linear interpolation is exact), ``accelerating`` (straight, speed changing) or
  ``turning`` (yaw rate not 0);
* **box source** (:class:`PolicySource`) of the GT box of the point's true object at the point's
  sweep: the build's :class:`~nusc_flowgt.constants.BoxSource` codes, plus ``vanished`` (the
  instance is not annotated at the keyframe: flow invalid by policy) and ``unlisted`` (the object
  is not among the sample's instances: never annotated near the window, so the GT calls it
  background). This is what the appear / disappear policy costs.

**Foreground precision / recall** (membership alone, flows aside): a point is truly foreground when it
hit an object (any category), and GT foreground when the build gives it an instance. Per class,
precision is the share of the GT foreground points of that class's instances that are truly
foreground (any object: which object is the instance score), recall the share of the truly foreground
points of that class that the GT calls foreground. Both come from one matrix of point counts, GT class
(of the point's GT instance, ``background`` for none) by true class (:attr:`AuditResult.fg_matrix`).

Statistics are pooled over all points of all samples audited (sums, never means of means). Means
and maxima are exact; the 95th percentile comes from a histogram with :data:`HIST_BINS_PER_DECADE`
log-spaced bins per decade from :data:`HIST_MIN_M` to :data:`HIST_MAX_M` (log-interpolated inside
its bin, so within about 1.2 % of the exact order statistic); when it falls below
:data:`HIST_MIN_M` (float32 rounding of the stored flows is about 1e-7 m) the upper bound
``min(HIST_MIN_M, max error)`` is given.

Nothing here changes the world or the GT: the audit only reads a finished build and the truth.
"""
from __future__ import annotations

import dataclasses
import json
import math
import shutil
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any, Final

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF64, NDArrayI64, NDArrayInt, NDArrayStr
from nusc_flowgt.constants import DETECTION_CLASSES, IGNORE_CATEGORIES, IGNORE_CLASS, Segment, detection_class
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.geometry import inv_transform, transform_from_pose
from nusc_flowgt.sample import Sample

#: Folder of the truth sidecar inside a synthetic dataroot.
TRUTH_DIR: Final[str] = "synthetic_truth"
#: Speed change (m/s) or speed below which motion counts as constant / still.
SPEED_TOL: Final[float] = 1e-3
#: Yaw rate (rad/s) below which an object counts as not turning.
YAW_RATE_TOL: Final[float] = 1e-3

#: Error histogram (for the 95th percentile): log-spaced bins between these bounds (metres).
HIST_MIN_M: Final[float] = 1e-9
HIST_MAX_M: Final[float] = 1e2
HIST_BINS_PER_DECADE: Final[int] = 200
_N_DECADES: Final[int] = int(round(math.log10(HIST_MAX_M / HIST_MIN_M)))
#: Bin 0 holds errors below HIST_MIN_M; bin b >= 1 holds [MIN * 10^((b-1)/bpd), MIN * 10^(b/bpd)).
N_HIST_BINS: Final[int] = 1 + _N_DECADES * HIST_BINS_PER_DECADE

#: Class rows: the 10 detection classes; the categories without one (class ``ignore``), each as
#: ``ignore (<category>)``, then ``ignore`` for any other category; then ``background``.
CLASS_NAMES: Final[tuple[str, ...]] = (DETECTION_CLASSES + tuple(f"{IGNORE_CLASS} ({c})" for c in IGNORE_CATEGORIES)
                                       + (IGNORE_CLASS, "background"))
#: Codes of the rows of objects without a detection class (class ``ignore``).
IGNORE_CODES: Final[tuple[int, ...]] = tuple(range(len(DETECTION_CLASSES), len(CLASS_NAMES) - 1))
#: Codes of every object row (detection classes and ``ignore``).
OBJECT_CODES: Final[tuple[int, ...]] = tuple(range(len(CLASS_NAMES) - 1))
BACKGROUND_CLASS: Final[int] = len(CLASS_NAMES) - 1


def class_code(class_name: str, category: str) -> int:
    """Row of :data:`CLASS_NAMES` of an object of class ``class_name`` (a detection class or ``ignore``)
    and nuScenes ``category``."""
    if class_name in DETECTION_CLASSES:
        return DETECTION_CLASSES.index(class_name)
    if category in IGNORE_CATEGORIES:
        return len(DETECTION_CLASSES) + IGNORE_CATEGORIES.index(category)
    return CLASS_NAMES.index(IGNORE_CLASS)                  # a category outside nuScenes v1.0


class Motion(IntEnum):
    """How a point's true object moves over the keyframe interval(s) of the window."""

    WORLD = 0              #: ground or static structure
    STATIC = 1             #: an object that does not move
    CONSTANT_VELOCITY = 2  #: straight at constant speed
    ACCELERATING = 3       #: straight, speed changing
    TURNING = 4            #: yaw rate not 0


class PolicySource(IntEnum):
    """Where the GT box of a point's true object at the point's sweep comes from.

    Values 0-4 are :class:`nusc_flowgt.constants.BoxSource`; 5 and 6 are the instance-level policies.
    """

    NONE = 0
    EXACT = 1
    INTERPOLATED = 2
    EXTRAPOLATED = 3
    HELD = 4
    VANISHED = 5   #: instance not annotated at the keyframe (annotated before): flow invalid
    UNLISTED = 6   #: object not among the sample's instances: the GT calls it background


_N_CLS: Final[int] = len(CLASS_NAMES)
_N_MOT: Final[int] = len(Motion)
_N_SRC: Final[int] = len(PolicySource)
#: Group key = ((class * N_MOT + motion) * N_SRC + source) * 2 + flow_valid.
N_KEYS: Final[int] = _N_CLS * _N_MOT * _N_SRC * 2
# Per-key sums: count, sum error, sum |true flow|, true instance, true segment.
_N_STATS: Final[int] = 5


# ---------------------------------------------------------------- truth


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


def sample_truth(sample: Sample, info: Mapping[str, Any], truth: SceneTruth, dynamic_threshold: float,
                 dataroot: Path | None = None) -> PointTruth:
    """The truth of every point of a built sample (see the module docstring for the definitions).

    Args:
        sample: the sample as the build stores it (:meth:`nusc_flowgt.io.BuildReader.read`).
        info: its infos row (``sweep_tokens``, ``sweep_num_points``, ``sweep_paths``).
        truth: the sidecar of the sample's scene.
        dynamic_threshold: m, the build's threshold for the true segment.
        dataroot: needed only when the build dropped non-finite points.
    """
    try:
        rows = np.array([truth.row_of_token[str(t)] for t in info["sweep_tokens"]], dtype=np.int64)
    except KeyError as err:
        raise FlowGTError(f"sample {sample.token}: sweep {err.args[0]} is not in the truth of {truth.scene}; "
                          "the build does not come from this dataroot") from None
    obj = _window_point_objects(truth, rows, info["sweep_num_points"], info["sweep_paths"], dataroot)
    n = sample.points.shape[0]
    if obj.shape[0] != n:
        raise FlowGTError(f"sample {sample.token}: {n} points in the build, {obj.shape[0]} in the truth; "
                          "the build does not come from this dataroot")
    m_true = truth.num_objects
    obj_class = np.array([class_code(detection_class(c), c) for c in truth.object_category.tolist()]
                         + [BACKGROUND_CLASS], dtype=np.int8)
    fg = obj >= 0
    sweep = sample.sweep_index.astype(np.int64)

    # true flow
    flow = np.zeros((n, 3), dtype=np.float64)
    if np.any(fg) and m_true:
        rect = true_rectifications(truth.global_T_object, rows, sample.global_T_W)    # (M, S, 4, 4)
        t = rect[obj[fg], sweep[fg]]
        p = sample.points[fg, :3].astype(np.float64)
        flow[fg] = np.einsum("pij,pj->pi", t[:, :3, :3], p) + t[:, :3, 3] - p

    # motion over the keyframe interval(s) the window spans
    key_rows = np.flatnonzero(truth.is_key_frame)
    oldest = int(rows[-1])
    lo = int(key_rows[key_rows <= oldest].max()) if np.any(key_rows <= oldest) else 0
    span = np.arange(lo, int(rows[0]) + 1)
    motion_obj = np.append(classify_motion(truth.velocity[span], truth.yaw_rate[span]), Motion.WORLD).astype(np.int8)

    # true segment
    center = truth.global_T_object[:, :, :3, 3]
    disp = np.linalg.norm(center[rows[0]] - center[oldest], axis=1) if m_true else np.zeros(0)
    seg_obj = np.where(disp > dynamic_threshold, Segment.DYNAMIC_FG, Segment.STATIC_FG)
    seg_obj = np.append(seg_obj, Segment.BACKGROUND).astype(np.uint8)

    # the sample's instances -> truth objects; policy source of each true object at each sweep
    m = len(sample.instance_tokens)
    inst_obj = np.array([truth.object_of_token.get(str(tok), -1) for tok in sample.instance_tokens] + [-1],
                        dtype=np.int64)
    gt_obj = inst_obj[np.where(sample.instance >= 0, sample.instance, m)]
    instance_ok = gt_obj == np.where(fg, obj, -1)

    k = sample.box_source.shape[1]
    src_table = np.full((m_true + 1, k), PolicySource.UNLISTED, dtype=np.int8)
    listed = inst_obj[:m] >= 0
    src_inst = np.where(sample.instance_annotated[:, None], sample.box_source.astype(np.int8),
                        np.int8(PolicySource.VANISHED))
    src_table[inst_obj[:m][listed]] = src_inst[listed]
    src_table[m_true] = PolicySource.NONE                       # the background row
    idx = np.where(fg, obj, m_true)
    source = src_table[idx, sweep]
    return PointTruth(obj=obj, flow=flow, class_code=obj_class[idx], motion=motion_obj[idx], source=source,
                      segment=seg_obj[idx], instance_ok=instance_ok)


# ---------------------------------------------------------------- accumulation


def hist_bin(err: NDArrayF64) -> NDArrayInt:
    """Histogram bin (``0 .. N_HIST_BINS - 1``) of each error (metres); see :data:`N_HIST_BINS`."""
    with np.errstate(divide="ignore"):
        b = np.floor(np.log10(np.maximum(err, 1e-300) / HIST_MIN_M) * HIST_BINS_PER_DECADE).astype(np.int64) + 1
    return np.clip(np.where(err < HIST_MIN_M, 0, b), 0, N_HIST_BINS - 1)


def hist_edges() -> NDArrayF64:
    """``(N_HIST_BINS + 1,)`` bin edges, metres (bin 0 from 0)."""
    return np.concatenate([[0.0], HIST_MIN_M * 10.0 ** (np.arange(N_HIST_BINS) / HIST_BINS_PER_DECADE)])


def hist_percentile(hist: NDArrayInt, q: float) -> float:
    """The ``q``-th percentile (0-100) of the errors in an audit histogram (NaN if empty).

    The rank ``q/100 * n`` falls in some bin; inside it the value is interpolated log-linearly.
    In bin 0 (below :data:`HIST_MIN_M`) the bin's upper edge is returned (an upper bound).
    """
    h = np.asarray(hist, dtype=np.float64)
    n = h.sum()
    if n <= 0:
        return math.nan
    rank = q / 100.0 * n
    cum = np.cumsum(h)
    b = int(np.searchsorted(cum, rank, side="left"))
    b = min(b, h.size - 1)
    before = cum[b - 1] if b > 0 else 0.0
    frac = 0.0 if h[b] == 0 else float(np.clip((rank - before) / h[b], 0.0, 1.0))
    edges = hist_edges()
    lo, hi = edges[b], edges[b + 1]
    return float(hi) if b == 0 else float(lo * (hi / lo) ** frac)


@dataclass(eq=False)
class AuditAccumulator:
    """Pools per-point audit statistics over samples (add samples, then :meth:`result`)."""

    stats: NDArrayF64 = field(default_factory=lambda: np.zeros((N_KEYS, _N_STATS)))
    max_err: NDArrayF64 = field(default_factory=lambda: np.zeros(N_KEYS))
    hist: NDArrayI64 = field(default_factory=lambda: np.zeros((N_KEYS, N_HIST_BINS), dtype=np.int64))
    fg_matrix: NDArrayI64 = field(default_factory=lambda: np.zeros((_N_CLS, _N_CLS), dtype=np.int64))
    samples: int = 0

    def add(self, sample: Sample, truth: PointTruth) -> None:
        """Add one sample's points (its GT against the truth computed by :func:`sample_truth`)."""
        err = np.linalg.norm(sample.flow.astype(np.float64) - truth.flow, axis=1)
        key = (((truth.class_code.astype(np.int64) * _N_MOT + truth.motion) * _N_SRC + truth.source) * 2
               + sample.flow_valid.astype(np.int64))
        cols = (np.ones_like(err), err, np.linalg.norm(truth.flow, axis=1), truth.instance_ok,
                sample.segment == truth.segment)
        for j, w in enumerate(cols):
            self.stats[:, j] += np.bincount(key, weights=np.asarray(w, dtype=np.float64), minlength=N_KEYS)
        np.maximum.at(self.max_err, key, err)
        self.hist += np.bincount(key * N_HIST_BINS + hist_bin(err),
                                 minlength=N_KEYS * N_HIST_BINS).reshape(N_KEYS, N_HIST_BINS)
        self.fg_matrix += fg_matrix(sample, truth)
        self.samples += 1

    def result(self, config: Mapping[str, Any] | None = None) -> "AuditResult":
        """The audit over every sample added so far; ``config`` records how the GT was built."""
        return AuditResult(stats=self.stats.copy(), max_err=self.max_err.copy(), hist=self.hist.copy(),
                           samples=self.samples, config=dict(config or {}), fg_matrix=self.fg_matrix.copy())


def fg_matrix(sample: Sample, truth: PointTruth) -> NDArrayInt:
    """``(C, C)`` int64 point counts (``C`` = ``len(CLASS_NAMES)``) of one sample: row = the class of the
    point's GT instance (:func:`class_code` of its class and category; ``background`` for none), column
    = its true class (``truth.class_code``)."""
    codes = np.array([class_code(c, cat) for c, cat in zip(sample.instance_class, sample.instance_category)]
                     + [BACKGROUND_CLASS], dtype=np.int64)
    m = len(sample.instance_class)
    gt = codes[np.where(sample.instance >= 0, sample.instance, m)]
    key = gt * _N_CLS + truth.class_code.astype(np.int64)
    return np.bincount(key, minlength=_N_CLS * _N_CLS).reshape(_N_CLS, _N_CLS).astype(np.int64)


# ---------------------------------------------------------------- results


def _key_grid() -> tuple[NDArrayInt, NDArrayInt, NDArrayInt, NDArrayInt]:
    """Class, motion, source and valid of every group key, each ``(N_KEYS,)``."""
    k = np.arange(N_KEYS)
    return k // (2 * _N_SRC * _N_MOT), (k // (2 * _N_SRC)) % _N_MOT, (k // 2) % _N_SRC, k % 2


@dataclass(frozen=True)
class GroupStats:
    """Audit numbers of one group of points.

    Attributes:
        points: all points of the group. valid: those with ``flow_valid`` GT.
        mean_true_flow: mean ``||o_true||`` over the valid points, m.
        mean_error, p95_error, max_error: of ``||o_gt - o_true||`` over the valid points, m.
        instance_ok, segment_ok: percent of all points with the true instance / true segment.
    """

    points: int
    valid: int
    mean_true_flow: float
    mean_error: float
    p95_error: float
    max_error: float
    instance_ok: float
    segment_ok: float

    @property
    def valid_pct(self) -> float:
        """Percent of the points with valid GT flow."""
        return 100.0 * self.valid / self.points if self.points else math.nan

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN -> None)."""
        return _json_ready({**dataclasses.asdict(self), "valid_pct": self.valid_pct})


@dataclass(frozen=True)
class FgStats:
    """Foreground precision / recall of one class (or of all objects), from :attr:`AuditResult.fg_matrix`.

    Attributes:
        gt_fg: points the GT assigns to instances of the class. true_pos: of those, truly foreground
            (an object of any class). true_fg: truly foreground points of the class. found: of
            those, GT foreground.
    """

    gt_fg: int
    true_pos: int
    true_fg: int
    found: int

    @property
    def false_ground(self) -> int:
        """GT foreground points (of the class's instances) that are truly ground or static structure
        (``background``): ``gt_fg - true_pos``."""
        return self.gt_fg - self.true_pos

    @property
    def precision(self) -> float:
        """Percent of ``gt_fg`` truly foreground (NaN if none)."""
        return 100.0 * self.true_pos / self.gt_fg if self.gt_fg else math.nan

    @property
    def recall(self) -> float:
        """Percent of ``true_fg`` the GT calls foreground (NaN if none)."""
        return 100.0 * self.found / self.true_fg if self.true_fg else math.nan

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN -> None)."""
        return _json_ready({**dataclasses.asdict(self), "false_ground": self.false_ground,
                            "precision": self.precision, "recall": self.recall})


def _json_ready(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` with non-finite floats as None (JSON has no NaN)."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def _fmt(x: float, spec: str = ".4f") -> str:
    return "-" if not math.isfinite(x) else format(x, spec)


def _err(x: float) -> str:
    """An error in metres, readable from micrometres to metres."""
    if not math.isfinite(x):
        return "-"
    return f"{x:.2e}" if 0 < x < 1e-3 else f"{x:.4f}"


@dataclass(frozen=True, eq=False)
class AuditResult:
    """Pooled audit statistics per group key (class, motion, source, valid); see the module docstring.

    Attributes:
        stats: ``(N_KEYS, 5)`` sums per key: points, error, ``||o_true||``, true instance, true segment.
        max_err: ``(N_KEYS,)`` maximum error per key (m).
        hist: ``(N_KEYS, N_HIST_BINS)`` error histogram per key.
        samples: samples audited.
        config: how the GT was built (the build's ``config.gt`` plus ``nsweeps``).
        fg_matrix: ``(C, C)`` int64 points by GT class (row; ``background`` = no instance) and true class
            (column), ``C`` = ``len(CLASS_NAMES)`` (:func:`fg_matrix`).
    """

    stats: NDArrayF64
    max_err: NDArrayF64
    hist: NDArrayInt
    samples: int
    config: dict[str, Any]
    fg_matrix: NDArrayInt = field(default_factory=lambda: np.zeros((_N_CLS, _N_CLS), dtype=np.int64))

    def group(self, classes: Iterable[int] | None = None, motions: Iterable[int] | None = None,
              sources: Iterable[int] | None = None) -> GroupStats:
        """Statistics of the points whose class, motion and source are in the given sets (None = any)."""
        cls, mot, src, valid = _key_grid()
        sel = np.ones(N_KEYS, dtype=bool)
        for codes, arr in ((classes, cls), (motions, mot), (sources, src)):
            if codes is not None:
                sel &= np.isin(arr, np.fromiter((int(c) for c in codes), dtype=np.int64))
        s_all = self.stats[sel].sum(axis=0)
        v = sel & (valid == 1)
        s_val = self.stats[v].sum(axis=0)
        n, nv = int(s_all[0]), int(s_val[0])
        mx = float(self.max_err[v].max()) if nv else math.nan
        return GroupStats(
            points=n, valid=nv,
            mean_true_flow=float(s_val[2] / nv) if nv else math.nan,
            mean_error=float(s_val[1] / nv) if nv else math.nan,
            p95_error=min(hist_percentile(self.hist[v].sum(axis=0), 95.0), mx) if nv else math.nan,
            max_error=mx,
            instance_ok=100.0 * float(s_all[3]) / n if n else math.nan,
            segment_ok=100.0 * float(s_all[4]) / n if n else math.nan)

    def by_class_motion(self) -> list[tuple[str, str, GroupStats]]:
        """Rows ``(class, motion, stats)`` for every class and motion with points, class order."""
        rows = []
        for c, name in enumerate(CLASS_NAMES):
            for mo in Motion:
                g = self.group([c], [mo])
                if g.points:
                    rows.append((name, mo.name.lower(), g))
        return rows

    def foreground(self, classes: Iterable[int] | None = None) -> FgStats:
        """Foreground precision / recall of the points of the given classes (:data:`CLASS_NAMES` codes;
        None = every object class, the 10 detection classes and ``ignore``)."""
        sel = np.zeros(_N_CLS, dtype=bool)
        sel[list(OBJECT_CODES) if classes is None else [int(c) for c in classes]] = True
        obj = np.zeros(_N_CLS, dtype=bool)
        obj[list(OBJECT_CODES)] = True
        m = self.fg_matrix
        return FgStats(gt_fg=int(m[sel].sum()), true_pos=int(m[sel][:, obj].sum()), true_fg=int(m[:, sel].sum()),
                       found=int(m[obj][:, sel].sum()))

    def foreground_by_class(self) -> list[tuple[str, FgStats]]:
        """Rows ``(class, stats)``: each object class with points (GT or true), then ``all``."""
        rows = [(CLASS_NAMES[c], f) for c in OBJECT_CODES if (f := self.foreground([c])).gt_fg or f.true_fg]
        return rows + [("all", self.foreground())]

    def by_source(self) -> list[tuple[str, GroupStats]]:
        """Rows ``(source, stats)`` over the points of objects, any class (the policy's cost)."""
        return [(s.name.lower(), g) for s in PolicySource if (g := self.group(OBJECT_CODES, sources=[s])).points]

    def summary(self) -> dict[str, GroupStats]:
        """Headline groups: all points, background, objects (the 10 classes; ``ignore``), moving objects,
        and per motion type (10 classes)."""
        det = range(len(DETECTION_CLASSES))
        moving = (Motion.CONSTANT_VELOCITY, Motion.ACCELERATING, Motion.TURNING)
        out = {"all points": self.group(),
               "background": self.group([BACKGROUND_CLASS]),
               "objects (10 classes)": self.group(det),
               "objects without a detection class (ignore)": self.group(IGNORE_CODES),
               "moving ignore objects": self.group(IGNORE_CODES, moving),
               "moving objects": self.group(det, moving),
               "moving, interpolated boxes": self.group(det, moving, [PolicySource.INTERPOLATED]),
               "moving, extrapolated / held boxes": self.group(det, moving,
                                                               [PolicySource.EXTRAPOLATED, PolicySource.HELD])}
        for mo in (Motion.STATIC,) + moving:
            out[mo.name.lower()] = self.group(det, [mo])
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: config, samples, summary, by_class_motion, by_source, foreground (precision /
        recall by class, ``all`` last)."""
        return {
            "config": self.config, "samples": self.samples,
            "summary": {k: g.to_dict() for k, g in self.summary().items()},
            "by_class_motion": [{"class": c, "motion": m, **g.to_dict()} for c, m, g in self.by_class_motion()],
            "by_source": [{"source": s, **g.to_dict()} for s, g in self.by_source()],
            "foreground": [{"class": c, **f.to_dict()} for c, f in self.foreground_by_class()],
        }

    def to_markdown(self, title: str | None = None, full: bool = True) -> str:
        """Four Markdown tables: summary, by class and motion, by box source (the policy), foreground
        precision / recall by class; the summary alone with ``full=False``."""
        cfg = self.config
        out: list[str] = [f"### {title}", ""] if title else []
        if cfg:
            below = cfg.get("box_margin_below", cfg.get("box_margin"))
            out += [f"GT config: interp `{cfg.get('interp')}`, outside `{cfg.get('outside')}`, box margin "
                    f"{cfg.get('box_margin')} m (sides, top) / {below} m (below), dynamic threshold "
                    f"{cfg.get('dynamic_threshold')} m; "
                    f"{self.samples} samples. Errors `||o_gt - o_true||` in metres over flow-valid points.", ""]
        head = ("| points | valid % | mean true \\|o\\| (m) | mean err (m) | p95 err (m) | max err (m) | "
                "true inst. % | true seg. % |")
        sep = "|---:|---:|---:|---:|---:|---:|---:|---:|"

        def cells(g: GroupStats) -> str:
            return (f"{g.points} | {_fmt(g.valid_pct, '.1f')} | {_fmt(g.mean_true_flow)} | {_err(g.mean_error)} | "
                    f"{_err(g.p95_error)} | {_err(g.max_error)} | {_fmt(g.instance_ok, '.2f')} | "
                    f"{_fmt(g.segment_ok, '.2f')} |")

        out += ["| group " + head, "|---" + sep]
        out += [f"| {name} | " + cells(g) for name, g in self.summary().items() if g.points]
        if not full:
            return "\n".join(out) + "\n"
        out += ["", "| class | motion " + head, "|---|---" + sep]
        out += [f"| {c} | {m} | " + cells(g) for c, m, g in self.by_class_motion()]
        out += ["", "Points of objects by where the GT box of their true object comes from "
                "(vanished: not annotated at the keyframe, flow invalid by policy; unlisted: not an instance "
                "of the sample, so GT background):", "",
                "| box source " + head, "|---" + sep]
        out += [f"| {s} | " + cells(g) for s, g in self.by_source()]
        out += ["", "Foreground (membership) by class: precision = % of the points the GT assigns to the class's "
                "instances that are truly foreground (false: ground / structure); recall = % of the class's "
                "truly foreground points the GT calls foreground:", "",
                "| class | GT fg points | precision % | false fg: ground | true fg points | recall % |",
                "|---|---:|---:|---:|---:|---:|"]
        out += [f"| {c} | {f.gt_fg} | {_fmt(f.precision, '.2f')} | {f.false_ground} | {f.true_fg} | "
                f"{_fmt(f.recall, '.2f')} |" for c, f in self.foreground_by_class()]
        return "\n".join(out) + "\n"


def comparison_markdown(results: Mapping[str, AuditResult]) -> str:
    """Interpolators side by side: mean / p95 error of moving objects by motion type, and shares."""
    cols = ["moving objects", "moving, interpolated boxes", "moving, extrapolated / held boxes",
            "constant_velocity", "accelerating", "turning", "static"]
    head = "| interp | " + " | ".join(f"{c}: mean / p95 (m)" for c in cols) + " | true inst. % | true seg. % |"
    out = [head, "|---" + "|---:" * (len(cols) + 2) + "|"]
    for name, r in results.items():
        s = r.summary()
        obj = s["objects (10 classes)"]
        row = " | ".join(f"{_err(s[c].mean_error)} / {_err(s[c].p95_error)}" for c in cols)
        out.append(f"| {name} | {row} | {_fmt(obj.instance_ok, '.2f')} | {_fmt(obj.segment_ok, '.2f')} |")
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------- drivers

AuditProgress = Callable[[int, int, str], None]


def check_synthetic_dataroot(dataroot: Path | str) -> Path:
    """The dataroot, after checking it holds a truth sidecar (FlowGTError otherwise)."""
    root = Path(dataroot)
    if not (root / TRUTH_DIR / "manifest.json").is_file():
        raise FlowGTError(f"{root / TRUTH_DIR / 'manifest.json'} not found: `flowgt audit` scores the GT against "
                          "the synthetic world's truth, so --dataroot must be a dataset written by "
                          "`flowgt make-synthetic` (real nuScenes has no truth to audit against)")
    return root


def audit_build(build: Path | str, dataroot: Path | str, splits: Sequence[str] | None = None,
                progress: AuditProgress | None = None) -> AuditResult:
    """Audit every sample of a finished build against the truth of the dataroot it was built from.

    Args:
        build: the build folder (``flowgt build-infos --out``).
        dataroot: the synthetic dataroot (with ``synthetic_truth/``).
        splits: splits to audit (default: all of the build's).
        progress: ``progress(done, total, scene)`` after each sample.
    """
    from nusc_flowgt.io import BuildReader

    root = check_synthetic_dataroot(dataroot)
    acc = AuditAccumulator()
    with BuildReader(build) as reader:
        gt_cfg = dict(reader.config["gt"])
        gt_cfg["nsweeps"] = reader.nsweeps
        threshold = float(gt_cfg["dynamic_threshold"])
        todo = [t for sp in (splits or reader.splits) for t in reader.sample_tokens(sp)]
        truth: SceneTruth | None = None
        for i, tok in enumerate(todo):
            sample = reader.read(tok)
            if truth is None or truth.scene != sample.scene:
                truth = SceneTruth.load(root / TRUTH_DIR / f"{sample.scene}.npz")
            acc.add(sample, sample_truth(sample, reader.info(tok), truth, threshold, root))
            if progress is not None:
                progress(i + 1, len(todo), sample.scene)
    return acc.result(gt_cfg)


def audit_interpolators(build: Path | str, dataroot: Path | str, interps: Sequence[str],
                        splits: Sequence[str] | None = None, workers: int = 1, workdir: Path | str | None = None,
                        progress: AuditProgress | None = None) -> dict[str, AuditResult]:
    """Audit the build, and the same build redone with each other interpolator, side by side.

    For an interpolator other than the build's, the build is redone with only ``gt.interp``
    changed (same dataroot, version, splits, sweeps and every other option) in a temporary folder
    under ``workdir`` (default: the system's), audited, and removed.

    Returns:
        interpolator -> :class:`AuditResult`, in the order of ``interps``.
    """
    from nusc_flowgt.build import BuildConfig, build_infos
    from nusc_flowgt.gt import check_interp_options
    from nusc_flowgt.io import BuildReader

    root = check_synthetic_dataroot(dataroot)
    with BuildReader(build) as reader:
        manifest = dict(reader.manifest)
    config = BuildConfig.from_dict(manifest["config"])
    for name in interps:
        check_interp_options(name, config.gt.outside)
    results: dict[str, AuditResult] = {}
    for name in dict.fromkeys(interps):
        if name == config.gt.interp:
            results[name] = audit_build(build, root, splits, progress)
            continue
        tmp = Path(tempfile.mkdtemp(prefix=f"flowgt-audit-{name}-", dir=workdir))
        try:
            other = dataclasses.replace(config, gt=dataclasses.replace(config.gt, interp=name))
            build_infos(root, manifest["dataset"]["version"], tmp / "build", other, workers=workers,
                        skip_invalid=bool(manifest.get("skip_invalid", False)),
                        splits=list(splits or manifest["splits"]))
            results[name] = audit_build(tmp / "build", root, splits, progress)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return results


def write_audit(results: Mapping[str, AuditResult], out_dir: Path | str) -> tuple[Path, Path]:
    """Write ``audit.json`` and ``audit.md`` (one section per interpolator, plus the comparison)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = {name: r.to_dict() for name, r in results.items()}
    jpath, mpath = out / "audit.json", out / "audit.md"
    jpath.write_text(json.dumps(doc, indent=1), encoding="utf-8")
    parts = ["## GT audit against the synthetic truth", ""]
    if len(results) > 1:
        parts += ["### Interpolators side by side", "", comparison_markdown(results)]
    for name, r in results.items():
        parts.append(r.to_markdown(f"interp {name}"))
    mpath.write_text("\n".join(parts), encoding="utf-8")
    return jpath, mpath


__all__ = [
    "BACKGROUND_CLASS", "CLASS_NAMES", "IGNORE_CODES", "OBJECT_CODES", "AuditAccumulator", "AuditResult", "FgStats", "GroupStats", "Motion", "PointTruth",
    "PolicySource", "SceneTruth", "audit_build", "audit_interpolators", "check_synthetic_dataroot",
    "class_code", "classify_motion", "comparison_markdown", "fg_matrix", "hist_bin", "hist_edges", "hist_percentile",
    "sample_truth", "true_rectifications", "write_audit",
]
