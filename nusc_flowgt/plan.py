"""From a loaded ``nuscenes.NuScenes`` to small per-scene build plans (plain arrays and strings).

The devkit tables are loaded once, in the main process (docs/design.md section 4). Everything a worker
needs to build one scene's shard is gathered here into a :class:`ScenePlan`: the LIDAR_TOP
sample_data chain with poses, the keyframe samples with their sweep windows and annotations, and the
instance tracks in the global frame. A plan holds no devkit objects and pickles in a few kB per scene.

Conventions (docs/design.md section 2): transforms are ``dst_T_src`` float64 ``(4, 4)``; timestamps are
microseconds; ``W`` is the LIDAR_TOP frame at a sample's keyframe time; window index ``k`` counts
sweeps back from the keyframe (0 = keyframe).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final, Sequence

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF64, NDArrayI64, NDArrayInt
from nusc_flowgt.constants import LIDAR_CHANNEL, detection_class
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.geometry import inv_transform, matmul, transform_from_pose
from nusc_flowgt.gt import Track

if TYPE_CHECKING:  # pragma: no cover
    from nuscenes.nuscenes import NuScenes

#: A devkit table record (one row of a nuScenes JSON table).
Record = dict[str, Any]

#: The devkit splits that partition each official version (others fall back to train/val/test).
VERSION_SPLITS: dict[str, tuple[str, ...]] = {
    "v1.0-mini": ("mini_train", "mini_val"),
    "v1.0-trainval": ("train", "val"),
    "v1.0-test": ("test",),
}


def version_splits(version: str) -> tuple[str, ...]:
    """The devkit split names that partition the scenes of ``version`` (e.g. mini_train, mini_val)."""
    return VERSION_SPLITS.get(version, ("train", "val", "test"))


def scene_split_map(version: str) -> dict[str, str]:
    """Scene name -> split name, from the devkit's ``create_splits_scenes`` for ``version``."""
    from nuscenes.utils.splits import create_splits_scenes

    table = create_splits_scenes()
    out: dict[str, str] = {}
    for split in version_splits(version):
        for name in table[split]:
            out.setdefault(name, split)
    return out


@dataclass
class SamplePlan:
    """One keyframe sample: its sweep window and its annotations (``A`` annotated instances).

    Attributes:
        token: sample token.
        timestamp: keyframe time, microseconds.
        index_in_scene: 0-based position of the sample in its scene.
        chain_index: index of the keyframe sweep in the scene's sample_data chain.
        window: ``(S,)`` int64 chain indices of the window's sweeps, ``window[k]`` is k sweeps back
            (``S <= nsweeps``; shorter at a scene's start, never padded or duplicated).
        prev_token, next_token: neighbouring sample tokens (``""`` at the scene's ends).
        ann_tokens: ``A`` sample_annotation tokens of the sample's annotations (every category), table order.
        ann_instance: ``(A,)`` int64 indices into the scene's instance list.
        attribute: ``A`` attribute names (``""`` where none; the first attribute if several).
        visibility: ``A`` visibility levels (e.g. ``"v80-100"``, ``""`` where none).
        num_lidar_pts: ``(A,)`` int64 from the annotation.
        num_radar_pts: ``(A,)`` int64 from the annotation.
        velocity_global: ``(A, 3)`` float64 m/s in the global frame from ``NuScenes.box_velocity``
            (NaN where the devkit cannot estimate it).
        vanished: ``(V,)`` int64 scene instance indices annotated at an earlier keyframe that covers
            the window but not at this one (see :func:`vanished_instances`); sorted by instance token.
    """

    token: str
    timestamp: int
    index_in_scene: int
    chain_index: int
    window: NDArrayInt
    prev_token: str
    next_token: str
    ann_tokens: list[str]
    ann_instance: NDArrayInt
    attribute: list[str]
    visibility: list[str]
    num_lidar_pts: NDArrayInt
    num_radar_pts: NDArrayInt
    velocity_global: NDArrayF64
    vanished: NDArrayInt

    @property
    def num_sweeps(self) -> int:
        """How many sweeps the window really has (``1..nsweeps``)."""
        return int(self.window.shape[0])

    @property
    def instances(self) -> NDArrayInt:
        """``(A + V,)`` scene instance indices of the sample's instance list: annotated first, then vanished."""
        return np.concatenate([self.ann_instance, self.vanished]).astype(np.int64)

    @property
    def annotated(self) -> NDArrayBool:
        """``(A + V,)`` bool, True for the instances annotated at this keyframe."""
        return np.concatenate([np.ones(len(self.ann_tokens), bool), np.zeros(len(self.vanished), bool)])


@dataclass
class ScenePlan:
    """Everything a worker needs to build one scene (``C`` sweeps in the chain, ``I`` instances).

    Attributes:
        scene_token, scene_name, split: identity; split is the devkit split name.
        location: the log's map location (e.g. ``"singapore-onenorth"``).
        nsweeps: the build's window length ``K``.
        sweep_tokens: ``C`` LIDAR_TOP sample_data tokens of the chain, in time order.
        sweep_filenames: ``C`` file names relative to the dataroot (``samples/LIDAR_TOP/...``).
        sweep_times: ``(C,)`` int64 timestamps, microseconds, ascending.
        sweep_is_key_frame: ``(C,)`` bool.
        global_T_lidar: ``(C, 4, 4)`` float64 ``global_T_ego @ ego_T_lidar`` of each sweep, each with
            its own ego pose.
        instance_tokens: ``I`` instance tokens of the annotated instances (every category), in
            first-seen order.
        instance_class: ``I`` detection class names, ``"ignore"`` for a category without one
            (:func:`nusc_flowgt.constants.detection_class`).
        instance_category: ``I`` full nuScenes category names (e.g. ``"vehicle.emergency.police"``).
        tracks: ``I`` :class:`nusc_flowgt.gt.Track` (all keyframe annotations of the instance in
            the scene, global frame, ascending time).
        samples: the keyframe samples in time order.
    """

    scene_token: str
    scene_name: str
    split: str
    location: str
    nsweeps: int
    sweep_tokens: list[str]
    sweep_filenames: list[str]
    sweep_times: NDArrayInt
    sweep_is_key_frame: NDArrayBool
    global_T_lidar: NDArrayF64
    instance_tokens: list[str]
    instance_class: list[str]
    instance_category: list[str]
    tracks: list[Track]
    samples: list[SamplePlan] = field(default_factory=list)

    def global_T_W(self, sample: SamplePlan) -> NDArrayF64:
        """``(4, 4)`` the sample's keyframe LIDAR_TOP frame in the global frame."""
        result: NDArrayF64 = self.global_T_lidar[sample.chain_index]
        return result

    def W_T_sweep(self, sample: SamplePlan) -> NDArrayF64:
        """``(S, 4, 4)`` float64 transforms from each window sweep's LIDAR_TOP frame into ``W``.

        ``W_T_sweep[k] = inv(global_T_ego(t) @ ego_T_lidar) @ global_T_ego(t-k) @ ego_T_lidar``.
        """
        return matmul(inv_transform(self.global_T_W(sample))[None], self.global_T_lidar[sample.window])

    def sweep_times_of(self, sample: SamplePlan) -> NDArrayInt:
        """``(S,)`` int64 timestamps of the window's sweeps (index k = k steps back)."""
        return self.sweep_times[sample.window]

    def window_files(self, sample: SamplePlan) -> list[str]:
        """The ``S`` relative file names of the window's sweeps (index k = k steps back)."""
        return [self.sweep_filenames[i] for i in sample.window]


def sweep_window(chain_index: int, nsweeps: int) -> NDArrayInt:
    """``(S,)`` chain indices of a keyframe's window walking ``prev``: ``[i, i-1, ..., max(0, i-K+1)]``.

    Shorter at the start of the chain; never padded or duplicated (docs/design.md section 7).
    """
    if nsweeps < 1:
        raise ValueError(f"nsweeps must be >= 1, got {nsweeps}")
    lo = max(0, chain_index - nsweeps + 1)
    return np.arange(chain_index, lo - 1, -1, dtype=np.int64)


def vanished_instances(sample_times: NDArrayInt, sample_idx: int, oldest_sweep_time: int,
                       annotated_sets: Sequence[set[int]]) -> list[int]:
    """Instances annotated at an earlier keyframe covering the window but not at this keyframe.

    The keyframes that cover a window are those whose annotations the box interpolation of its
    sweeps uses: every earlier keyframe with a timestamp in ``[t_cover, t)``, where ``t_cover`` is the
    latest keyframe time ``<=`` the window's oldest sweep time. With the default 10 sweeps at 20 Hz
    this is the previous keyframe; with a 1-sweep window it is none.

    Args:
        sample_times: ``(n,)`` int64 keyframe times of the scene's samples, ascending.
        sample_idx: the sample whose window is considered.
        oldest_sweep_time: timestamp of the window's oldest sweep, microseconds.
        annotated_sets: per sample, the set of scene instance indices annotated there.

    Returns:
        Scene instance indices (unsorted, unique) annotated at a covering keyframe but not at ``t``.
    """
    t = int(sample_times[sample_idx])
    upto = sample_times[:sample_idx + 1]
    at_or_before = np.nonzero(upto <= oldest_sweep_time)[0]
    first = int(at_or_before[-1]) if at_or_before.size else 0
    seen: set[int] = set()
    for j in range(first, sample_idx):
        if int(sample_times[j]) < t:
            seen |= annotated_sets[j]
    return sorted(seen - annotated_sets[sample_idx])


def _lidar_chain(nusc: "NuScenes", first_sample_token: str) -> list[Record]:
    """The LIDAR_TOP sample_data records of a scene in time order (walk prev to the start, then next)."""
    sample = nusc.get("sample", first_sample_token)
    if LIDAR_CHANNEL not in sample["data"]:
        raise FlowGTError(f"sample {first_sample_token} has no {LIDAR_CHANNEL} sample_data: "
                          "the dataset's sample_data table is incomplete; restore it")
    sd = nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])
    while sd["prev"]:
        sd = nusc.get("sample_data", sd["prev"])
    chain = [sd]
    while sd["next"]:
        sd = nusc.get("sample_data", sd["next"])
        chain.append(sd)
    return chain


def annotation_velocity(ann: Record, by_token: dict[str, Record], sample_time_us: dict[str, int],
                        max_time_diff: float = 1.5) -> tuple[float, float, float] | None:
    """m/s velocity ``(vx, vy, vz)`` of an annotation in the global frame, by the devkit's ``box_velocity``
    rule, from records already at hand (None if a ``prev`` / ``next`` annotation is not in ``by_token``).

    Centered difference of the ``prev`` and ``next`` annotations (one-sided with only one of them; NaN
    with neither, or when they are more than ``max_time_diff`` s apart, twice that when centered), in
    the same float64 operations as ``NuScenes.box_velocity`` (Python floats are IEEE float64: the
    differences and quotients equal numpy's elementwise ones), so the values are equal.

    Args:
        ann: a ``sample_annotation`` record. by_token: annotation records by token.
        sample_time_us: sample timestamps by sample token.
    """
    has_prev, has_next = ann["prev"] != "", ann["next"] != ""
    if not has_prev and not has_next:
        return _NAN3
    first = by_token.get(ann["prev"]) if has_prev else ann
    last = by_token.get(ann["next"]) if has_next else ann
    if first is None or last is None or first["sample_token"] not in sample_time_us \
            or last["sample_token"] not in sample_time_us:
        return None
    time_diff = 1e-6 * sample_time_us[last["sample_token"]] - 1e-6 * sample_time_us[first["sample_token"]]
    if time_diff > (2 * max_time_diff if has_prev and has_next else max_time_diff):
        return _NAN3
    (x1, y1, z1), (x0, y0, z0) = last["translation"], first["translation"]
    return (float(x1) - float(x0)) / time_diff, (float(y1) - float(y0)) / time_diff, (float(z1) - float(z0)) / time_diff


_NAN3: Final[tuple[float, float, float]] = (math.nan, math.nan, math.nan)


def make_scene_plan(nusc: "NuScenes", scene: Record, split: str, nsweeps: int) -> ScenePlan:
    """Plan one scene: sweep chain with poses, keyframe windows, annotations and instance tracks.

    Args:
        nusc: loaded devkit database.
        scene: a ``scene`` table record.
        split: the scene's devkit split name.
        nsweeps: window length ``K`` (sweeps per keyframe sample).
    """
    chain = _lidar_chain(nusc, scene["first_sample_token"])
    times = np.array([sd["timestamp"] for sd in chain], dtype=np.int64)
    if np.any(np.diff(times) <= 0):
        raise FlowGTError(f"scene {scene['name']}: LIDAR_TOP sample_data timestamps are not strictly "
                          "increasing along the prev/next chain; the sample_data table is inconsistent")
    samples_rec = []                           # keyframe samples in time order
    tok = scene["first_sample_token"]
    while tok:
        rec = nusc.get("sample", tok)
        samples_rec.append(rec)
        tok = rec["next"]
    anns = _SceneAnnotations.collect(nusc, samples_rec)
    samples = _sample_plans(nusc, scene, samples_rec, anns, chain, times, nsweeps)
    log = nusc.get("log", scene["log_token"])
    return ScenePlan(
        scene_token=scene["token"], scene_name=scene["name"], split=split, location=log.get("location", ""),
        nsweeps=nsweeps,
        sweep_tokens=[sd["token"] for sd in chain],
        sweep_filenames=[sd["filename"] for sd in chain],
        sweep_times=times,
        sweep_is_key_frame=np.array([bool(sd["is_key_frame"]) for sd in chain], dtype=bool),
        global_T_lidar=_global_T_lidar(nusc, chain),
        instance_tokens=list(anns.index), instance_class=anns.classes,
        instance_category=anns.categories, tracks=anns.tracks(), samples=samples,
    )


def _global_T_lidar(nusc: "NuScenes", chain: Sequence[Record]) -> NDArrayF64:
    """``(S, 4, 4)`` float64 LiDAR -> global transform of every sweep of a chain (ego pose x calibration)."""
    ego = [nusc.get("ego_pose", sd["ego_pose_token"]) for sd in chain]
    cal = [nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]) for sd in chain]
    global_T_ego = transform_from_pose(np.array([e["translation"] for e in ego], dtype=np.float64),
                                       np.array([e["rotation"] for e in ego], dtype=np.float64))
    ego_T_lidar = transform_from_pose(np.array([c["translation"] for c in cal], dtype=np.float64),
                                      np.array([c["rotation"] for c in cal], dtype=np.float64))
    return matmul(global_T_ego, ego_T_lidar)


@dataclass
class _SceneAnnotations:
    """A scene's annotations grouped by instance (numbered in first-seen order) and by sample.

    Every category is kept: objects without a detection class get ``ignore``
    (:func:`nusc_flowgt.constants.detection_class`).
    """

    index: dict[str, int]                      # instance token -> instance number
    classes: list[str]                         # per instance: detection class or ``ignore``
    categories: list[str]                      # per instance: full nuScenes category
    by_instance: list[list[Record]]            # per instance: its annotation records
    by_sample: list[list[tuple[Record, int]]]  # per keyframe sample: (annotation, instance number)
    sample_time_us: dict[str, int]             # sample token -> timestamp

    @classmethod
    def collect(cls, nusc: "NuScenes", samples_rec: Sequence[Record]) -> "_SceneAnnotations":
        """Read the annotations of ``samples_rec`` (keyframe samples in time order)."""
        out = cls({}, [], [], [], [], {s["token"]: int(s["timestamp"]) for s in samples_rec})
        for rec in samples_rec:
            anns: list[tuple[Record, int]] = []
            for ann_tok in rec["anns"]:
                ann = nusc.get("sample_annotation", ann_tok)
                idx = out.index.get(ann["instance_token"])
                if idx is None:
                    inst = nusc.get("instance", ann["instance_token"])
                    category = nusc.get("category", inst["category_token"])["name"]
                    idx = len(out.classes)
                    out.index[ann["instance_token"]] = idx
                    out.classes.append(detection_class(category))
                    out.categories.append(category)
                    out.by_instance.append([])
                out.by_instance[idx].append(ann)
                anns.append((ann, idx))
            out.by_sample.append(anns)
        return out

    def tracks(self) -> list[Track]:
        """Every instance's keyframe track, in time order."""
        tracks = []
        for track_anns in self.by_instance:
            by_time = sorted(track_anns, key=lambda a: self.sample_time_us[a["sample_token"]])
            tracks.append(Track(
                times_us=np.array([self.sample_time_us[a["sample_token"]] for a in by_time], dtype=np.int64),
                centers=np.array([a["translation"] for a in by_time], dtype=np.float64),
                quats=np.array([a["rotation"] for a in by_time], dtype=np.float64),
                sizes=np.array([a["size"] for a in by_time], dtype=np.float64),
            ))
        return tracks


def _sample_plans(nusc: "NuScenes", scene: Record, samples_rec: Sequence[Record], anns: _SceneAnnotations,
                  chain: Sequence[Record], times: NDArrayI64, nsweeps: int) -> list[SamplePlan]:
    """One :class:`SamplePlan` per keyframe sample: its window in the chain, annotations, vanished instances.

    Args:
        chain: the scene's LiDAR sample_data records; times: ``(S,)`` int64 their timestamps (us).
    """
    sd_index = {sd["token"]: i for i, sd in enumerate(chain)}
    sample_times = np.array([s["timestamp"] for s in samples_rec], dtype=np.int64)
    ann_by_token = {a["token"]: a for track in anns.by_instance for a in track}

    def velocity(a: Record) -> Any:
        v = annotation_velocity(a, ann_by_token, anns.sample_time_us)
        return nusc.box_velocity(a["token"]) if v is None else v

    @functools.cache
    def attribute_name(token: str) -> str:
        return str(nusc.get("attribute", token)["name"])

    @functools.cache
    def visibility_level(token: str) -> str:
        return str(nusc.get("visibility", token)["level"])

    annotated_sets = [{idx for _, idx in sample_anns} for sample_anns in anns.by_sample]
    inst_tokens_list = list(anns.index)
    samples: list[SamplePlan] = []
    for si, rec in enumerate(samples_rec):
        kf_token = rec["data"].get(LIDAR_CHANNEL)
        if kf_token is None or kf_token not in sd_index:
            raise FlowGTError(f"scene {scene['name']}: sample {rec['token']} has no {LIDAR_CHANNEL} keyframe "
                              "in the scene's sample_data chain; the sample_data table is inconsistent")
        ci = sd_index[kf_token]
        window = sweep_window(ci, nsweeps)
        here = anns.by_sample[si]
        vanished = vanished_instances(sample_times, si, int(times[window[-1]]), annotated_sets)
        vanished.sort(key=lambda i: inst_tokens_list[i])
        samples.append(SamplePlan(
            token=rec["token"], timestamp=int(rec["timestamp"]), index_in_scene=si, chain_index=ci,
            window=window, prev_token=rec["prev"], next_token=rec["next"],
            ann_tokens=[a["token"] for a, _ in here],
            ann_instance=np.array([i for _, i in here], dtype=np.int64),
            attribute=[attribute_name(a["attribute_tokens"][0]) if a["attribute_tokens"] else "" for a, _ in here],
            visibility=[visibility_level(a["visibility_token"]) if a.get("visibility_token") else ""
                        for a, _ in here],
            num_lidar_pts=np.array([a["num_lidar_pts"] for a, _ in here], dtype=np.int64),
            num_radar_pts=np.array([a.get("num_radar_pts", 0) for a, _ in here], dtype=np.int64),
            velocity_global=np.array([velocity(a) for a, _ in here], dtype=np.float64).reshape(-1, 3),
            vanished=np.array(vanished, dtype=np.int64),
        ))
    return samples


def make_plans(nusc: "NuScenes", nsweeps: int, splits: Sequence[str] | None = None) -> list[ScenePlan]:
    """Plans for every scene of the requested splits, ordered by split then scene name.

    Args:
        nusc: loaded devkit database (its ``version`` selects the splits).
        nsweeps: window length ``K``.
        splits: devkit split names to build (default: all splits of the version).

    Raises:
        FlowGTError: an unknown split name, or no scene of the dataset in the requested splits.
    """
    available = version_splits(nusc.version)
    wanted = tuple(available if not splits else splits)
    unknown = [s for s in wanted if s not in available]
    if unknown:
        raise FlowGTError(f"unknown split(s) {unknown} for {nusc.version}: choose from {list(available)} "
                          "(--splits)")
    split_of = scene_split_map(nusc.version)
    chosen = [(wanted.index(split_of[s["name"]]), s["name"], s) for s in nusc.scene
              if split_of.get(s["name"]) in wanted]
    if not chosen:
        raise FlowGTError(f"no scene of {nusc.dataroot}/{nusc.version} belongs to split(s) {list(wanted)}: "
                          "scene names must be the official ones (devkit create_splits_scenes)")
    chosen.sort(key=lambda c: (c[0], c[1]))
    return [make_scene_plan(nusc, s, split_of[s["name"]], nsweeps) for _, _, s in chosen]
