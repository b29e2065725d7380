"""``build_gtdb``: the GT database of one split of a finished build (reads the build, never the devkit).

Samples are processed in fixed groups of :data:`SAMPLES_PER_PART` (independent of the number of
workers), each group written as one part file under ``OUT/.gtdb-tmp/parts`` (temporary name, then
renamed). The parts are then assembled in order into ``OUT/.gtdb-tmp/gtdb``, which replaces
``OUT/gtdb`` when complete. ``resume=True`` keeps the finished parts of an interrupted run with the
same config. Same build and config give byte-identical files whatever the executor
(:mod:`nusc_flowgt.executor`: local processes or Ray tasks) and ``workers`` are.

The build folder is locked (:class:`nusc_flowgt.lock.FolderLock`, the lock ``flowgt build-infos``
takes) for the whole run: one database build at a time, never during a build of the folder itself.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable

from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.executor import ExecutorConfig, run_tasks
from nusc_flowgt.gtdb.entries import EntryBatch, extract_entries
from nusc_flowgt.gtdb.reader import read_gtdb_manifest
from nusc_flowgt.gtdb.store import GTDB_DIR, MANIFEST_NAME, save_part, write_gtdb
from nusc_flowgt.io import BuildReader, fsync_dir, remove_path, write_atomic
from nusc_flowgt.lock import FolderLock, busy_hint
from nusc_flowgt.schema import DIGEST, canonical_json, file_digest

#: Samples per part file (fixed, so the parts do not depend on the number of workers).
SAMPLES_PER_PART = 32
TMP_DIR = ".gtdb-tmp"
#: Where the database being replaced lies for a moment (between two renames).
OLD_DIR = ".gtdb-old"

ProgressFn = Callable[[int, int], None]

#: The build readers of a worker process, by build folder (a worker may serve several calls).
_WORKER_READER: dict[str, BuildReader] = {}


def _build_part(reader: BuildReader, tokens: list[str], min_points: int, path: Path) -> int:
    """Extract the entries of ``tokens`` and write them as part ``path``; returns the samples done."""
    batch = EntryBatch.concat([extract_entries(reader.read(t), min_points) for t in tokens], reader.nsweeps)
    save_part(batch, path)
    return len(tokens)


def _worker_part(out: str, tokens: list[str], min_points: int, path: str) -> int:
    """One part as an executor task (opens the build once per worker process)."""
    if out not in _WORKER_READER:
        _WORKER_READER[out] = BuildReader(out)
    return _build_part(_WORKER_READER[out], tokens, min_points, Path(path))


def gtdb_config(reader: BuildReader, split: str, min_points: int) -> dict[str, Any]:
    """What identifies a database: its options and the build it comes from (manifest ``config`` + ``build``)."""
    cfg = reader.config
    margin = cfg.get("gt", {}).get("box_margin")
    if margin is None:
        raise FlowGTError(f"{reader.out / 'manifest.json'} has no config.gt.box_margin: rebuild with "
                          "`flowgt build-infos`")
    # a build recorded before box_margin_below existed enlarged the bottom face by box_margin too
    below = cfg["gt"].get("box_margin_below", margin)
    return {
        "config": {"split": split, "min_points": int(min_points)},
        "build": {f"manifest_{DIGEST}": file_digest(reader.out / "manifest.json"),
                  "config_sha256": str(reader.manifest.get("config_sha256", "")),
                  "nsweeps": int(reader.nsweeps), "box_margin": float(margin), "box_margin_below": float(below)},
    }


def build_gtdb(out: Path | str, split: str | None = None, min_points: int = 5, workers: int = 1, resume: bool = False,
               progress: ProgressFn | None = None, executor: str = "local",
               ray_address: str | None = None) -> dict[str, Any]:
    """Build ``OUT/gtdb`` from the samples of ``split`` of the build in ``out``.

    Args:
        out: a finished build folder (``flowgt build-infos --out``).
        split: the split whose samples give the entries; default the build's own training split
            (``train`` of a v1.0-trainval build, ``mini_train`` of a v1.0-mini one, from its manifest).
        min_points: an entry needs at least this many points over its window.
        workers: parts built in parallel: local processes (1 = in this process); with ``executor="ray"``
            Ray tasks in flight at once (0 = all).
        resume: keep finished parts of an interrupted run with the same config.
        progress: called as ``progress(samples_done, samples_total)``.
        executor: ``local`` or ``ray`` (one Ray task per part; same bytes either way).
        ray_address: the Ray cluster for ``executor="ray"`` (see :mod:`nusc_flowgt.executor`).

    Returns:
        The database manifest (also in ``OUT/gtdb/manifest.json``).

    Raises:
        FolderBusyError: another process writes the build folder (a database or the build itself).
        FlowGTError: no build in ``out``, unknown split, bad options (Ray missing), or ``OUT/gtdb`` holds a
            database of another config (remove it to rebuild).
    """
    out = Path(out)
    if min_points < 0:
        raise FlowGTError(f"--min-points must be >= 0, got {min_points}")
    ex = ExecutorConfig(executor, workers, ray_address)
    with FolderLock(out, what="flowgt build-gtdb", hint=busy_hint(resume=True, out_option=None)):
        return _build_gtdb_locked(out, split, min_points, resume, progress, ex)


def _build_gtdb_locked(out: Path, split: str | None, min_points: int, resume: bool, progress: ProgressFn | None,
                       ex: ExecutorConfig) -> dict[str, Any]:
    """:func:`build_gtdb` once the caller holds the lock of ``out``."""
    reader = BuildReader(out)
    split = reader.choose_split(split, "train")
    meta = gtdb_config(reader, split, min_points)
    final = out / GTDB_DIR
    if (final / MANIFEST_NAME).is_file():
        old = read_gtdb_manifest(out)
        if {"config": old.get("config"), "build": old.get("build")} != meta:
            raise FlowGTError(f"{final} holds a GT database of another config or build "
                              f"({canonical_json(old.get('config'))}); remove {final} to rebuild it")
        if resume:
            if progress is not None:
                n = int(old["counts"]["samples"])
                progress(n, n)
            return old
    tokens = reader.sample_tokens(split)
    tmp = out / TMP_DIR
    parts_dir = tmp / "parts"
    cfg_path = tmp / "config.json"
    cfg_text = canonical_json(meta)
    if not (resume and cfg_path.is_file() and cfg_path.read_text(encoding="utf-8") == cfg_text):
        remove_path(tmp)
    parts_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(cfg_path, cfg_text.encode())
    groups = [tokens[i:i + SAMPLES_PER_PART] for i in range(0, len(tokens), SAMPLES_PER_PART)]
    paths = [parts_dir / f"part-{i:06d}.npz" for i in range(len(groups))]
    todo = [i for i, p in enumerate(paths) if not p.is_file()]
    done = len(tokens) - sum(len(groups[i]) for i in todo)
    if progress is not None:
        progress(done, len(tokens))

    def part_done(_i: int, samples: int) -> None:
        nonlocal done
        done += samples
        if progress is not None:
            progress(done, len(tokens))

    try:
        if ex.kind == "local" and (ex.workers == 1 or len(todo) <= 1):
            for i in todo:  # in this process, with the reader already open
                part_done(i, _build_part(reader, groups[i], min_points, paths[i]))
        else:
            root = out.resolve()  # absolute: a Ray worker's working folder is not ours
            run_tasks(_worker_part, [(str(root), groups[i], min_points, str(root / paths[i].relative_to(out)))
                                     for i in todo], part_done, ex, preload=("nusc_flowgt.gtdb.build",))
    except FlowGTError:
        remove_path(tmp)  # a damaged build: parts of it are worth nothing once it is rebuilt
        raise
    finally:
        reader.close()
    meta_counts = {**meta, "counts": {"samples": len(tokens)}}
    manifest = write_gtdb(tmp / GTDB_DIR, paths, reader.nsweeps, meta_counts)
    old_dir = out / OLD_DIR
    remove_path(old_dir)
    if final.exists():
        os.replace(final, old_dir)
    os.replace(tmp / GTDB_DIR, final)
    fsync_dir(out)
    remove_path(old_dir)
    remove_path(tmp)
    return manifest


__all__ = ["build_gtdb", "gtdb_config", "SAMPLES_PER_PART"]
