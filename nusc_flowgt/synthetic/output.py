"""The output folder of :func:`nusc_flowgt.synthetic.make_synthetic`: checks, manifest and the final move.

A folder is written only when it is empty or holds earlier synthetic output (its
``synthetic_truth/manifest.json``), unless ``overwrite``. Everything is staged in a
``.flowgt-synthetic-tmp-<pid>`` folder inside it and moved into place at the end, tables last.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.lock import LOCK_NAME, ensure_unlocked
from nusc_flowgt.synthetic.catalog import VERSIONS

STAGING_PREFIX = ".flowgt-synthetic-tmp-"
MANIFEST = Path("synthetic_truth") / "manifest.json"


def _read_manifest(out: Path) -> dict[str, Any] | None:
    """The manifest of earlier synthetic output in ``out``, or None (missing, unreadable or foreign)."""
    import json

    p = out / MANIFEST
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("generator") == "nusc_flowgt.synthetic" else None


def check_out(out: Path, overwrite: bool) -> dict[str, Any] | None:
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


def commit_staging(staging: Path, out: Path, version: str, previous: dict[str, Any] | None,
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
    return check_out(Path(out), overwrite)
