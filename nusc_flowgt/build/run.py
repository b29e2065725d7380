""":func:`build_infos`: the build from a dataroot to a finished output folder, step after step (the
package docstring lists them), with the folder locked throughout."""
from __future__ import annotations

import errno
import functools
import gc
from pathlib import Path
from typing import Any, Callable, ParamSpec, Sequence

from nusc_flowgt.build.config import BuildConfig, BuildProgress, ProgressFn
from nusc_flowgt.build.infos import assemble_infos, write_infos
from nusc_flowgt.build.jobs import plan_jobs
from nusc_flowgt.build.journal import BuildJournal, JournalEntry, _check_out, _identity, _remove_build
from nusc_flowgt.build.manifest import Manifest, SkippedSample, _software, make_manifest
from nusc_flowgt.build.dataroot import Preflight, load_nuscenes, preflight
from nusc_flowgt.build.scene import SceneResult, build_scene
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.executor import ExecutorConfig, run_tasks
from nusc_flowgt.io.durable import remove_path, write_atomic
from nusc_flowgt.io.shard_reader import ShardIndex
from nusc_flowgt.lock import FolderLock, busy_hint
from nusc_flowgt.plan import ScenePlan, make_plans, version_splits
from nusc_flowgt.schema import MANIFEST_NAME

_P = ParamSpec("_P")


def _os_errors_stop_the_build(fn: Callable[_P, Manifest]) -> Callable[_P, Manifest]:
    """``fn`` with an ``OSError`` (a full or failing disk, a file gone or unreadable) turned into a
    :class:`FlowGTError` that names the error, its errno and the file, and what to do (the ``OSError``
    is its cause). Only ``ENOSPC`` and ``EDQUOT`` are called a full disk. The shard being written is
    removed by its writer; the finished ones stay for ``--resume``."""
    @functools.wraps(fn)
    def run(*args: _P.args, **kwargs: _P.kwargs) -> Manifest:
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
    # Local workers import the task's module once, before they fork.
    gc.freeze()
    try:
        run_tasks(build_scene, [(job,) for job in jp.jobs], lambda _i, res: record(res), ex,
                  on_event=counter.on_sample, preload=(build_scene.__module__,))
    finally:
        gc.unfreeze()

    # Infos, then the manifest (written last: its presence marks a finished build).
    rows_by_split, shard_entries = assemble_infos(out, jp, indexes, want_splits, progress)
    keep = set(jp.shard_rel.values())
    for f in (out / "shards").glob("*.zarr.zip"):
        if f"shards/{f.name}" not in keep:
            remove_path(f)  # a scene that no longer has a good sample
    infos_entries = write_infos(out, rows_by_split)
    skipped = [SkippedSample(token=s.token, scene=p.scene_name, problems=tuple(pre.bad_samples[s.token]))
               for p in plans for s in p.samples if s.token in pre.bad_samples]
    manifest = make_manifest(version=version, dataroot=dataroot, config=config, software=software,
                             want_splits=want_splits, skip_invalid=skip_invalid, shards=shard_entries,
                             infos=infos_entries, skipped=skipped)
    write_atomic(out / MANIFEST_NAME, manifest.file_bytes())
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
