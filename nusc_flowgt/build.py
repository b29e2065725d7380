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
"""
from __future__ import annotations

import dataclasses
import errno
import functools
import gc
import hashlib
import json
import os
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from nusc_flowgt import __version__
from nusc_flowgt.constants import PCD_BIN_POINT_BYTES
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.executor import ExecutorConfig, emit, run_tasks
from nusc_flowgt.geometry import matmul
from nusc_flowgt.gt import GTConfig, PackedTracks, SweepBoxes, plan_sample_gt, time_lag_seconds
from nusc_flowgt.io.codec import ShardCodec
from nusc_flowgt.io.durable import remove_path, write_atomic, write_parquet_atomic
from nusc_flowgt.io.pcd import prefetch, read_pcd_bin
from nusc_flowgt.io.shard_reader import ShardIndex, read_shard_index
from nusc_flowgt.io.shard_writer import ShardWriter
from nusc_flowgt.lock import LOCK_NAME, FolderLock, busy_hint
from nusc_flowgt.plan import SamplePlan, ScenePlan, make_plans, version_splits
from nusc_flowgt.schema import (BUILD_FORMAT, DIGEST, MANIFEST_NAME, SCHEMA_VERSION, array_shape, canonical_json,
                                file_digest, infos_arrow_schema, shard_arrays)

#: The 13 tables of the official v1.0 layout (what the devkit loads).
TABLE_NAMES: tuple[str, ...] = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
                                "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")
PARTIAL_DIR = ".flowgt-partial"
MAX_INSTANCES_PER_SAMPLE = np.iinfo(np.int16).max
BLOSC_CNAMES: tuple[str, ...] = ("lz4", "lz4hc", "zstd", "zlib", "blosclz")


@dataclass(frozen=True)
class BuildConfig:
    """Everything that determines a build's bytes besides the input data (recorded in the manifest).

    Attributes:
        nsweeps: ``K``, sweeps per keyframe sample (walking ``prev``; 1..255).
        gt: ground-truth options (:class:`nusc_flowgt.gt.GTConfig`).
        codec: shard chunking and compression (:class:`nusc_flowgt.io.ShardCodec`).
    """

    nsweeps: int = 10
    gt: GTConfig = field(default_factory=GTConfig)
    codec: ShardCodec = field(default_factory=ShardCodec)

    def __post_init__(self) -> None:
        if not isinstance(self.nsweeps, (int, np.integer)) or not 1 <= int(self.nsweeps) <= 255:
            raise FlowGTError(f"--nsweeps must be an integer from 1 to 255, got {self.nsweeps!r}")
        if self.codec.point_chunk < 1 or self.codec.instance_chunk < 1:
            raise FlowGTError("shard chunk sizes must be >= 1")
        if self.codec.cname not in BLOSC_CNAMES or not 0 <= self.codec.clevel <= 9:
            raise FlowGTError(f"shard compression {self.codec.cname!r} level {self.codec.clevel}: use one of "
                              f"{', '.join(BLOSC_CNAMES)} with a level from 0 to 9")
        names = [spec["name"] for spec in shard_arrays("point")]
        unknown = sorted(set(self.codec.uncompressed) - set(names))
        if unknown:
            raise FlowGTError(f"codec.uncompressed names {', '.join(unknown)}: only per-point arrays can be stored "
                              f"uncompressed ({', '.join(names)})")

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (as stored in the manifest)."""
        codec = dataclasses.asdict(self.codec)
        codec["uncompressed"] = list(codec["uncompressed"])
        return {"nsweeps": int(self.nsweeps), "gt": dataclasses.asdict(self.gt), "codec": codec}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "BuildConfig":
        """Inverse of :meth:`to_dict`. A codec without ``uncompressed`` (builds from before that option)
        compressed every array; a ``gt`` without ``box_margin_below`` enlarged the bottom face by
        ``box_margin`` (:meth:`nusc_flowgt.gt.GTConfig.from_dict`)."""
        codec = {"uncompressed": (), **d["codec"]}
        return cls(nsweeps=int(d["nsweeps"]), gt=GTConfig.from_dict(d["gt"]), codec=ShardCodec(**codec))

    def sha256(self) -> str:
        """sha256 of :meth:`to_dict` as canonical JSON."""
        return hashlib.sha256(canonical_json(self.to_dict()).encode()).hexdigest()


class Manifest(dict):  # type: ignore[type-arg]
    """The build's ``manifest.json`` as a dict (keys in ``data_schema/v3/manifest.json``)."""

    @property
    def counts(self) -> dict[str, int]:
        """Totals: scenes, samples, points, instances, dropped_nan_points, skipped_samples, bytes."""
        return dict(self["counts"])

    @property
    def config(self) -> BuildConfig:
        """The build config."""
        return BuildConfig.from_dict(self["config"])


@dataclass(frozen=True)
class BuildProgress:
    """A progress event: ``stage`` is ``tables``, ``plan``, ``preflight``, ``build`` or ``infos``;
    ``done``/``total`` count samples in ``build`` (scenes elsewhere)."""

    stage: str
    done: int
    total: int
    scene: str = ""


ProgressFn = Callable[[BuildProgress], None]


# ---------------------------------------------------------------- loading and checks

def load_nuscenes(dataroot: Path, version: str) -> Any:
    """Load the devkit tables after checking the dataroot, version folder and tables.

    Raises:
        FlowGTError: a wrong dataroot, a missing version folder, a missing or unreadable table.
    """
    if not dataroot.is_dir():
        raise FlowGTError(f"dataroot {dataroot} does not exist or is not a folder: pass --dataroot the "
                          f"folder that holds {version}/, samples/ and sweeps/")
    table_root = dataroot / version
    if not table_root.is_dir():
        found = sorted(p.name for p in dataroot.iterdir() if p.is_dir() and (p / "scene.json").is_file())
        raise FlowGTError(f"version folder {table_root} not found: pass --version one of {found} "
                          f"(the folders of {dataroot} holding scene.json)" if found else
                          f"version folder {table_root} not found and {dataroot} holds no table folder: "
                          "is --dataroot the nuScenes root (with v1.0-*/ samples/ sweeps/)?")
    missing = [str(table_root / f"{t}.json") for t in TABLE_NAMES if not (table_root / f"{t}.json").is_file()]
    if missing:
        raise FlowGTError("missing table file(s): " + ", ".join(missing) + "; restore them from the dataset "
                          "archive")
    from nuscenes.nuscenes import NuScenes

    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except Exception as err:  # noqa: BLE001 - turned into a message naming the file
        for t in TABLE_NAMES:
            path = table_root / f"{t}.json"
            try:
                with open(path, encoding="utf-8") as f:
                    data = json.load(f)
                if not isinstance(data, list):
                    raise ValueError("not a JSON list of records")
            except (OSError, ValueError) as table_err:
                raise FlowGTError(f"table {path} cannot be read ({table_err}); restore it from the dataset "
                                  "archive") from err
        raise FlowGTError(f"the nuScenes devkit cannot load {version} from {dataroot} "
                          f"({type(err).__name__}: {err}); check that the tables and maps are complete") from err


def _check_file(path: Path, scene: str, problems: list[str], sizes: dict[str, int], rel: str) -> str | None:
    """Check one sweep file; returns what is wrong (``None`` if fine) and records problems / sizes."""
    try:
        size = path.stat().st_size
    except OSError:
        problems.append(f"missing file {path} (sweep of {scene})")
        return "missing"
    if not path.is_file() or not os.access(path, os.R_OK):
        problems.append(f"unreadable file {path} (sweep of {scene}): not a readable regular file")
        return "unreadable"
    if size % PCD_BIN_POINT_BYTES:
        problems.append(f"truncated file {path}: {size} bytes is not a multiple of {PCD_BIN_POINT_BYTES} "
                        "(5 float32 per point)")
        return f"size {size} bytes is not a multiple of {PCD_BIN_POINT_BYTES}"
    sizes[rel] = size
    return None


@dataclass
class Preflight:
    """Result of checking every input file the build needs.

    Attributes:
        problems: one line per problem, with full paths (for the user).
        bad_samples: sample token -> problems with paths relative to the dataroot.
        file_bytes: relative path -> size in bytes of every good file.
    """

    problems: list[str]
    bad_samples: dict[str, list[str]]
    file_bytes: dict[str, int]


def preflight(dataroot: Path, plans: Sequence[ScenePlan], progress: ProgressFn | None = None) -> Preflight:
    """Check that every sweep file of every window exists and holds a whole number of points.

    Each file is checked once (stat only); a sample is bad if any file of its window is.
    """
    status: dict[str, str | None] = {}
    sizes: dict[str, int] = {}
    problems: list[str] = []
    bad: dict[str, list[str]] = {}
    for si, plan in enumerate(plans):
        for sample in plan.samples:
            for rel in plan.window_files(sample):
                if rel not in status:
                    status[rel] = _check_file(dataroot / rel, plan.scene_name, problems, sizes, rel)
                if status[rel] is not None:
                    bad.setdefault(sample.token, []).append(f"{rel}: {status[rel]}")
        if progress:
            progress(BuildProgress("preflight", si + 1, len(plans), plan.scene_name))
    return Preflight(problems=problems, bad_samples=bad, file_bytes=sizes)


# ---------------------------------------------------------------- per sample / per scene work

@dataclass
class SampleArrays:
    """One sample's rows as the shard stores them (see ``data_schema/v3/shard.json``)."""

    points: dict[str, np.ndarray]
    instances: dict[str, np.ndarray]
    sweep_num_points: np.ndarray   # (S,) int
    sweep_time_lag: np.ndarray     # (S,) float32 s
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
        self._entries = np.empty(0, dtype=np.int32)
        self._raw = np.empty(0, dtype=np.float32)

    def raw(self, rows: int) -> npt.NDArray[np.float32]:
        """``(>= 5 rows,)`` float32 to read one sweep file into (:func:`~nusc_flowgt.io.read_pcd_bin`)."""
        if self._raw.shape[0] < 5 * rows:
            self._raw = np.empty(5 * rows, dtype=np.float32)
        return self._raw

    def entries(self, rows: int) -> npt.NDArray[np.int32]:
        """``(>= rows,)`` int32 for the cell entries of one sweep (:meth:`~nusc_flowgt.gt.LabelPlan.label_sweep`;
        contents undefined)."""
        if self._entries.shape[0] < rows:
            self._entries = np.empty(rows, dtype=np.int32)
        return self._entries


def compute_sample_arrays(dataroot: Path, plan: ScenePlan, sample: SamplePlan, config: BuildConfig,
                          scene_boxes: SweepBoxes | None = None,
                          buffers: Callable[[int], dict[str, np.ndarray]] | None = None,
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
    tracks = scene_boxes.take(inst, sample.window) if scene_boxes is not None else [plan.tracks[i] for i in inst]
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
    return packed.boxes_at(plan.sweep_times, config.interp, config.outside)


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


# ---------------------------------------------------------------- output folder state

def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _identity(config: BuildConfig, version: str, splits: Sequence[str]) -> dict[str, Any]:
    """What makes two builds the same: config, dataset version, splits, and the schema version they
    write (a build of an older schema holds other instances and columns: it is never resumed)."""
    return {"config": config.to_dict(), "dataset_version": version, "splits": list(splits),
            "schema_version": SCHEMA_VERSION}


def _check_out(out: Path, ident: dict[str, Any], overwrite: bool = False) -> bool:
    """Refuse an output folder that holds something else than a build with the same identity (a build
    with another identity is accepted with ``overwrite``). Returns whether such a build is to be replaced."""
    if not out.exists():
        return False
    if not out.is_dir():
        raise FlowGTError(f"--out {out} exists and is not a folder: choose another output folder")
    manifest = _read_json(out / MANIFEST_NAME) if (out / MANIFEST_NAME).exists() else None
    state = _read_json(out / PARTIAL_DIR / "state.json") if (out / PARTIAL_DIR).exists() else None
    if (out / MANIFEST_NAME).exists() and manifest is None:
        raise FlowGTError(f"{out / MANIFEST_NAME} cannot be read: delete {out} or choose another --out")
    found = None
    if state is not None:
        found = state
    elif manifest is not None:
        found = {"config": manifest.get("config"), "dataset_version": manifest.get("dataset", {}).get("version"),
                 "splits": manifest.get("splits"), "schema_version": manifest.get("schema_version")}
    if found is None:
        if (out / PARTIAL_DIR).is_dir():
            return False  # killed before its state was written: nothing of it can be reused, nothing conflicts
        if any(p.name != LOCK_NAME for p in out.iterdir()):
            raise FlowGTError(f"--out {out} is not empty and holds no flowgt build: choose an empty or new folder")
        return False
    diffs = identity_diff(found, ident)
    if diffs and not overwrite:
        # named by what the recorded config means (settings added since it was written read as that build
        # used them), or as recorded where that reads the same as now (the record lacks a newer setting)
        named = identity_diff(_as_recorded_now(found), ident) or diffs
        raise FlowGTError(f"{out} holds a build with another config ({'; '.join(named)}): pass --overwrite to "
                          "replace it, choose another --out, or rerun with its options")
    return bool(diffs)


def _as_recorded_now(found: dict[str, Any]) -> dict[str, Any]:
    """A found build identity with its config in today's form (:meth:`BuildConfig.from_dict`: settings
    added since it was written get the value that build used), or as found where it does not parse."""
    try:
        return {**found, "config": BuildConfig.from_dict(found["config"]).to_dict()}
    except (FlowGTError, KeyError, TypeError, ValueError):
        return found


def identity_diff(there: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """The settings in which two build identities (config, dataset version, splits) differ, one
    ``"name: value there, value now"`` per setting; config settings by their dotted name in
    :meth:`BuildConfig.to_dict` (``nsweeps``, ``gt.box_margin``, ``codec.uncompressed``)."""
    out = _dict_diff(there.get("config"), now.get("config"), "")
    for key, name in (("dataset_version", "dataset version"), ("splits", "splits"),
                      ("schema_version", "schema version")):
        if there.get(key) != now.get(key):
            out.append(f"{name}: {there.get(key)!r} there, {now.get(key)!r} now")
    return out


def _dict_diff(there: Any, now: Any, prefix: str) -> list[str]:
    if isinstance(there, dict) and isinstance(now, dict):
        keys = list(now) + [k for k in there if k not in now]
        return [d for k in keys for d in _dict_diff(there.get(k), now.get(k), f"{prefix}{k}.")]
    if there == now:
        return []
    return [f"{prefix[:-1] or 'config'}: {there!r} there, {now!r} now"]


def _remove_build(out: Path) -> None:
    """Remove what a build (and its GT database) holds in ``out``; other files and the lock stay. The
    files that say which config the folder holds go last: interrupted, the folder still reads as the
    old build, which ``overwrite`` replaces again."""
    from nusc_flowgt.gtdb.build import OLD_DIR, TMP_DIR
    from nusc_flowgt.gtdb.store import GTDB_DIR

    for name in ("infos", "shards", GTDB_DIR, TMP_DIR, OLD_DIR, PARTIAL_DIR, MANIFEST_NAME):
        remove_path(out / name)


@dataclass(frozen=True)
class ShardKey:
    """What a scene's finished shard depends on besides the config: a shard is reused only if these match.

    Attributes:
        skip: tokens of the scene's samples skipped (bad input files), in scene order.
        input_bytes: bytes of the ``.pcd.bin`` files its samples read.
        software: versions of the packages that wrote it (:func:`_software`).
    """

    skip: tuple[str, ...]
    input_bytes: int
    software: dict[str, str]

    def to_json(self) -> dict[str, Any]:
        """The fields as a journal line records them."""
        return {"skip": list(self.skip), "input_bytes": self.input_bytes, "software": self.software}


@dataclass(frozen=True)
class JournalEntry:
    """A finished shard as the resume journal (or a finished build's manifest) records it; the fields
    other than ``scene`` and ``digest`` hold what was recorded, of any JSON type.

    Attributes:
        scene: scene name. digest: the shard file's :data:`~nusc_flowgt.schema.DIGEST`.
        skip, input_bytes, software: as :class:`ShardKey` when it was written.
    """

    scene: str
    digest: str
    skip: Any
    input_bytes: Any
    software: Any

    @classmethod
    def from_json(cls, e: Any) -> "JournalEntry":
        """From one journal line (raises ``KeyError`` / ``TypeError`` on a torn or foreign one)."""
        if not isinstance(e, dict):
            raise TypeError("not a journal entry")
        return cls(scene=e["scene"], digest=e[DIGEST], skip=e.get("skip"), input_bytes=e.get("input_bytes"),
                   software=e.get("software"))

    @classmethod
    def finished(cls, scene: str, digest: str, key: ShardKey) -> "JournalEntry":
        """The entry of a shard just written with ``key``."""
        k = key.to_json()
        return cls(scene=scene, digest=digest, skip=k["skip"], input_bytes=k["input_bytes"], software=k["software"])

    def matches(self, key: ShardKey) -> bool:
        """Whether the shard was written with the same :class:`ShardKey`."""
        return all(getattr(self, k) == v for k, v in key.to_json().items())

    def to_json(self) -> dict[str, Any]:
        """The journal line's fields (written with sorted keys)."""
        return {"scene": self.scene, DIGEST: self.digest, "skip": self.skip, "input_bytes": self.input_bytes,
                "software": self.software}


class BuildJournal:
    """The unfinished state of a build in ``out/.flowgt-partial``: ``state.json`` (the identity of the
    build being written, so that a rerun recognises it) and ``journal.jsonl`` (one line per finished
    shard, fsynced, so that ``resume`` reuses the shards finished before an interruption).

    Args:
        out: the build's output folder (locked by the caller).
    """

    def __init__(self, out: Path) -> None:
        self.out = out
        self.partial = out / PARTIAL_DIR
        self.path = self.partial / "journal.jsonl"

    def recorded(self) -> dict[str, JournalEntry]:
        """Scene -> the shards recorded as finished: by the manifest of a finished build, then by the
        journal of an unfinished one (later lines win; a torn last line is ignored)."""
        done: dict[str, JournalEntry] = {}
        old = _read_json(self.out / MANIFEST_NAME)
        if isinstance(old, dict):
            for e in old.get("shards", []):
                done[e["scene"]] = JournalEntry(scene=e["scene"], digest=e[DIGEST], skip=e.get("skip", []),
                                                input_bytes=e.get("input_bytes"), software=old.get("software"))
        if self.path.is_file():
            for line in self.path.read_text(encoding="utf-8").splitlines():
                try:
                    entry = JournalEntry.from_json(json.loads(line))
                    done[entry.scene] = entry
                except (ValueError, KeyError, TypeError):
                    continue  # a torn last line of a killed build
        return done

    def start(self, ident: dict[str, Any], done: dict[str, JournalEntry], resume: bool) -> None:
        """Mark ``out`` as an unfinished build of identity ``ident`` (the first write of a build): the
        state, no manifest, empty ``shards/`` and ``infos/`` temporaries, and the journal holding ``done``
        (without ``resume`` the old state is removed first)."""
        if not resume:
            remove_path(self.partial)
        self.partial.mkdir(parents=True, exist_ok=True)
        write_atomic(self.partial / "state.json", json.dumps(ident, sort_keys=True, indent=2).encode())
        remove_path(self.out / MANIFEST_NAME)
        (self.out / "shards").mkdir(exist_ok=True)
        (self.out / "infos").mkdir(exist_ok=True)
        for stale in list((self.out / "shards").glob(".tmp-*")) + list((self.out / "infos").glob(".tmp-*")):
            remove_path(stale)
        self.path.write_text("".join(json.dumps(e.to_json(), sort_keys=True) + "\n" for e in done.values()),
                             encoding="utf-8")

    def append(self, entry: JournalEntry) -> None:
        """Record a finished shard (fsynced: it survives a crash right after)."""
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(entry.to_json(), sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def finish(self) -> None:
        """Remove the unfinished state (after the manifest is written)."""
        remove_path(self.partial)


# ---------------------------------------------------------------- infos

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


def _software() -> dict[str, str]:
    import zarr

    def ver(dist: str) -> str:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "unknown"

    return {"nusc_flowgt": __version__, "numpy": np.__version__, "zarr": zarr.__version__,
            "pyarrow": pa.__version__, "nuscenes_devkit": ver("nuscenes-devkit")}


# ---------------------------------------------------------------- the build

def _os_errors_stop_the_build(fn: Callable[..., Manifest]) -> Callable[..., Manifest]:
    """``fn`` with an ``OSError`` (a full or failing disk, a file gone or unreadable) turned into a
    :class:`FlowGTError` that names the error, its errno and the file, and what to do (the ``OSError``
    is its cause). Only ``ENOSPC`` and ``EDQUOT`` are called a full disk. The shard being written is
    removed by its writer; the finished ones stay for ``--resume``."""
    @functools.wraps(fn)
    def run(*args: Any, **kwargs: Any) -> Manifest:
        try:
            return fn(*args, **kwargs)
        except OSError as err:
            raise FlowGTError(_os_error_message(err)) from err
    return run


def _os_error_message(err: OSError) -> str:
    """The one line for an ``OSError`` met while building: errno name, its text and the file."""
    code = err.errno or 0
    name = errno.errorcode.get(code, "no errno")
    where = f": {err.filename}" if err.filename else ""
    what = f"{name} ({err.strerror or err}{where})"
    if code in (errno.ENOSPC, errno.EDQUOT):
        return (f"the build failed on a write error, {what}: the disk or its quota is full. Free space there "
                "and run the same command with --resume to keep the shards already finished")
    return (f"the build failed on a read or write error, {what}. Fix its cause and run the same command "
            "again; with --resume the shards already finished are kept")


@_os_errors_stop_the_build
def build_infos(dataroot: Path | str, version: str, out: Path | str, config: BuildConfig | None = None,
                workers: int = 1, resume: bool = False, skip_invalid: bool = False,
                splits: Sequence[str] | None = None, progress: ProgressFn | None = None,
                executor: str = "local", ray_address: str | None = None, overwrite: bool = False) -> Manifest:
    """Build Parquet infos, per-scene Zarr shards and the manifest for a nuScenes dataroot.

    The output folder is locked (:class:`nusc_flowgt.lock.FolderLock`) before anything is read from it
    or written to it, until the manifest is written: a second build into it is refused at once.
    Over a build of the same config (finished or not) the build runs again and writes the same bytes
    for the same inputs (``resume`` keeps its shards after checking them); over a build of another
    config it is refused unless ``overwrite``.

    Args:
        dataroot: nuScenes root (``<version>/`` tables, ``samples/``, ``sweeps/``).
        version: e.g. ``v1.0-trainval``, ``v1.0-mini``.
        out: output folder (created; must be new, empty, or hold a build with the same config, or
            another config with ``overwrite``).
        config: :class:`BuildConfig` (default: 10 sweeps, default GT options).
        workers: scenes built in parallel: local processes (1 = in this process); with ``executor="ray"``
            Ray tasks in flight at once (0 = all; the cluster's free CPUs decide).
        resume: keep the finished shards of an interrupted (or finished) build after checking their
            digest; rebuild the rest. The result is byte-identical to an uninterrupted build.
        skip_invalid: skip samples with missing or truncated sweep files (recorded in the manifest)
            instead of stopping before writing anything.
        splits: devkit split names to build (default: all splits of the version).
        progress: called with :class:`BuildProgress` events.
        executor: ``local`` (processes on this machine) or ``ray`` (one Ray task per scene; Ray is the
            optional extra ``pip install .[ray]``). Same bytes, manifest, resume and checksums either way.
        ray_address: the Ray cluster to use with ``executor="ray"`` (default: the instance this process
            has initialised, else ``RAY_ADDRESS``, else a new local one); see :mod:`nusc_flowgt.executor`.
        overwrite: replace a build of another config (or dataset version, or splits) in ``out``: its
            manifest, infos, shards, GT database and unfinished state are removed once the inputs passed
            the preflight (a folder holding no build is still refused).

    Returns:
        The :class:`Manifest` (also written to ``out/manifest.json``).

    Raises:
        FolderBusyError: another process is writing ``out`` (nothing is read or written).
        FlowGTError: a wrong dataroot/version/table, invalid input files (without ``skip_invalid``),
            or an output folder holding something else (a build of another config without
            ``overwrite``: the message lists the settings that differ), an unknown executor, Ray
            missing; in all these cases nothing is written. Also a read or write error (``OSError``,
            its cause) met while building: the shard being written is removed, the finished ones are
            kept for ``resume``.
    """
    config = config or BuildConfig()
    dataroot = Path(dataroot).expanduser().resolve()
    out = Path(out).expanduser().resolve()
    ex = ExecutorConfig(executor, workers, ray_address)
    want_splits = list(splits) if splits else list(version_splits(version))
    ident = _identity(config, version, want_splits)
    if out.exists() and not out.is_dir():
        raise FlowGTError(f"--out {out} exists and is not a folder: choose another output folder")
    with FolderLock(out, what="flowgt build-infos", hint=busy_hint(resume=True)):
        replace = _check_out(out, ident, overwrite)  # before the (slow) table load
        return _build_locked(dataroot, version, out, config, ex, want_splits, ident,
                             resume=resume and not replace, replace=replace, skip_invalid=skip_invalid,
                             progress=progress)


@dataclass
class JobPlan:
    """The scenes a build writes and the shards it keeps (:func:`plan_jobs`).

    Attributes:
        active: the scenes with at least one good sample, in plan order (each gets a shard).
        skips: scene -> tokens of its skipped samples. keys: scene -> its :class:`ShardKey` (active scenes).
        shard_rel: scene -> ``shards/<scene>.zarr.zip`` (active scenes).
        jobs: the scenes to build now. digests: scene -> digest of each shard kept (filled in by the build
            for the others).
        total_samples: good samples of the active scenes. finished_samples: those in the kept shards.
    """

    active: list[ScenePlan]
    skips: dict[str, tuple[str, ...]]
    keys: dict[str, ShardKey]
    shard_rel: dict[str, str]
    jobs: list[SceneJob]
    digests: dict[str, str]
    total_samples: int
    finished_samples: int


def plan_jobs(plans: Sequence[ScenePlan], pre: Preflight, software: dict[str, str], done: dict[str, JournalEntry],
              *, resume: bool, out: Path, dataroot: Path, config: BuildConfig) -> JobPlan:
    """Which scenes to build: those with at least one good sample whose shard is not already finished
    (with ``resume``: the same inputs, skipped samples and software, and the file's digest as recorded)."""
    skips = {p.scene_name: tuple(s.token for s in p.samples if s.token in pre.bad_samples) for p in plans}
    active = [p for p in plans if len(skips[p.scene_name]) < len(p.samples)]
    keys: dict[str, ShardKey] = {}
    for p in active:
        used = sorted({f for s in p.samples if s.token not in skips[p.scene_name] for f in p.window_files(s)})
        keys[p.scene_name] = ShardKey(skip=skips[p.scene_name], input_bytes=int(sum(pre.file_bytes[f] for f in used)),
                                      software=software)
    shard_rel = {p.scene_name: f"shards/{p.scene_name}.zarr.zip" for p in active}
    jobs: list[SceneJob] = []
    digests: dict[str, str] = {}
    finished = 0
    recorded = BuildConfig.from_dict(config.to_dict())   # what the manifest records: the workers build with it
    for p in active:
        path = out / shard_rel[p.scene_name]
        e = done.get(p.scene_name)
        if (resume and e is not None and path.is_file() and e.matches(keys[p.scene_name])
                and file_digest(path) == e.digest):
            digests[p.scene_name] = e.digest
            finished += len(p.samples) - len(skips[p.scene_name])
            continue
        jobs.append(SceneJob(plan=p, dataroot=str(dataroot), shard_path=str(path), config=recorded,
                             skip=skips[p.scene_name]))
    total = sum(len(p.samples) - len(skips[p.scene_name]) for p in active)
    return JobPlan(active=active, skips=skips, keys=keys, shard_rel=shard_rel, jobs=jobs, digests=digests,
                   total_samples=total, finished_samples=finished)


class SampleCounter:
    """The ``build`` progress: samples done (those of the kept shards first) out of the build's total."""

    def __init__(self, done: int, total: int, progress: ProgressFn | None) -> None:
        self.done, self.total, self.progress = done, total, progress
        if progress:
            progress(BuildProgress("build", done, total))

    def on_sample(self, scene: str) -> None:
        """One more sample of ``scene`` is written."""
        self.done += 1
        if self.progress:
            self.progress(BuildProgress("build", self.done, self.total, scene))


@dataclass(frozen=True)
class ShardEntry:
    """One shard of the manifest's ``shards`` list (keys in ``data_schema/v3/manifest.json``)."""

    scene: str
    split: str
    path: str
    digest: str
    bytes: int
    samples: int
    points: int
    instances: int
    dropped_nan_points: int
    input_bytes: int
    skip: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        """The manifest's record (key order as written)."""
        return {"scene": self.scene, "split": self.split, "path": self.path, DIGEST: self.digest,
                "bytes": self.bytes, "samples": self.samples, "points": self.points, "instances": self.instances,
                "dropped_nan_points": self.dropped_nan_points, "input_bytes": self.input_bytes,
                "skip": list(self.skip)}


@dataclass(frozen=True)
class InfosEntry:
    """One infos file of the manifest's ``infos`` list."""

    split: str
    path: str
    digest: str
    samples: int

    def to_json(self) -> dict[str, Any]:
        """The manifest's record (key order as written)."""
        return {"split": self.split, "path": self.path, DIGEST: self.digest, "samples": self.samples}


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


def make_manifest(*, version: str, dataroot: Path, config: BuildConfig, software: dict[str, str],
                  want_splits: Sequence[str], skip_invalid: bool, shards: Sequence[ShardEntry],
                  infos: Sequence[InfosEntry], skipped: list[dict[str, Any]]) -> Manifest:
    """The manifest of a finished build (key order as written to ``manifest.json``)."""
    return Manifest({
        "format": BUILD_FORMAT, "schema_version": SCHEMA_VERSION, "software": software,
        "dataset": {"version": version, "dataroot_name": dataroot.name},
        "config": config.to_dict(), "config_sha256": config.sha256(),
        "splits": list(want_splits), "skip_invalid": bool(skip_invalid),
        "counts": {
            "scenes": len(shards), "samples": sum(e.samples for e in shards),
            "points": sum(e.points for e in shards),
            "instances": sum(e.instances for e in shards),
            "dropped_nan_points": sum(e.dropped_nan_points for e in shards),
            "skipped_samples": len(skipped),
            "input_bytes": sum(e.input_bytes for e in shards),
            "shard_bytes": sum(e.bytes for e in shards),
        },
        "infos": [e.to_json() for e in infos], "shards": [e.to_json() for e in shards], "skipped_samples": skipped,
    })


def _build_locked(dataroot: Path, version: str, out: Path, config: BuildConfig, ex: ExecutorConfig,
                  want_splits: list[str], ident: dict[str, Any], *, resume: bool, replace: bool,
                  skip_invalid: bool, progress: ProgressFn | None) -> Manifest:
    """The build of :func:`build_infos` into ``out``, whose lock the caller holds. ``replace``: ``out``
    holds a build of another config, removed before the first write."""
    plans, pre = _plan_and_check(dataroot, version, config, want_splits, skip_invalid, progress)
    software = _software()
    # From here on we write: first the state (it marks the folder as an unfinished build of this config).
    if replace:
        _remove_build(out)
    journal = BuildJournal(out)
    done = journal.recorded() if resume else {}
    journal.start(ident, done, resume)
    jp = plan_jobs(plans, pre, software, done, resume=resume, out=out, dataroot=dataroot, config=config)
    counter = SampleCounter(jp.finished_samples, jp.total_samples, progress)
    indexes: dict[str, ShardIndex] = {}

    def record(res: SceneResult) -> None:
        jp.digests[res.scene] = res.digest
        if res.index is not None:
            indexes[res.scene] = res.index
        journal.append(JournalEntry.finished(res.scene, res.digest, jp.keys[res.scene]))

    # One task per scene; a dead local worker fails the build with BrokenProcessPool (Ray retries a
    # task whose worker or node died); finished shards are kept for --resume either way.
    # Objects alive now (the plans, and whatever the caller holds, e.g. its own NuScenes) live through
    # the build: freeze them so the garbage collector does not walk them again and again meanwhile.
    gc.freeze()
    try:
        run_tasks(build_scene, [(job,) for job in jp.jobs], lambda _i, res: record(res), ex,
                  on_event=counter.on_sample, preload=("nusc_flowgt.build",))
    finally:
        gc.unfreeze()

    # Infos, then the manifest (written last: its presence marks a finished build).
    rows_by_split, shard_entries = assemble_infos(out, jp, indexes, want_splits, progress)
    keep = set(jp.shard_rel.values())
    for f in (out / "shards").glob("*.zarr.zip"):
        if f"shards/{f.name}" not in keep:
            remove_path(f)  # a scene that no longer has a good sample
    infos_entries = write_infos(out, rows_by_split)
    skipped = [{"token": s.token, "scene": p.scene_name, "problems": pre.bad_samples[s.token]}
               for p in plans for s in p.samples if s.token in pre.bad_samples]
    manifest = make_manifest(version=version, dataroot=dataroot, config=config, software=software,
                             want_splits=want_splits, skip_invalid=skip_invalid, shards=shard_entries,
                             infos=infos_entries, skipped=skipped)
    write_atomic(out / MANIFEST_NAME, (json.dumps(manifest, indent=2) + "\n").encode())
    journal.finish()
    return manifest


def _plan_and_check(dataroot: Path, version: str, config: BuildConfig, want_splits: list[str], skip_invalid: bool,
                    progress: ProgressFn | None) -> tuple[list[ScenePlan], Preflight]:
    """Load the tables, plan every scene and check the input files (nothing is written): the plans and
    the preflight. Raises :class:`FlowGTError` on problems with the input files unless ``skip_invalid``."""
    if progress:
        progress(BuildProgress("tables", 0, 1))
    nusc = load_nuscenes(dataroot, version)
    if progress:
        progress(BuildProgress("tables", 1, 1))
    plans = make_plans(nusc, config.nsweeps, want_splits)
    # The devkit's NuScenes and its explorer refer to each other: break the cycle so that the tables
    # (GBs for v1.0-trainval) are freed now, not whenever a full garbage collection gets to them.
    nusc.explorer = None
    del nusc
    if progress:
        progress(BuildProgress("plan", len(plans), len(plans)))
    pre = preflight(dataroot, plans, progress)
    if pre.problems and not skip_invalid:
        raise FlowGTError(f"{len(pre.problems)} problem(s) with the input files; nothing was written. Fix them "
                          "or pass --skip-invalid to skip the affected samples:\n  " + "\n  ".join(pre.problems))
    return plans, pre
