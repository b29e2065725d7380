"""The build's checks of its inputs, before anything is written: the dataroot, the version folder and
its tables (:func:`load_nuscenes`, which loads the devkit tables once), and every sweep file a window
reads (:func:`preflight`)."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from nusc_flowgt.build.config import BuildProgress, ProgressFn
from nusc_flowgt.constants import PCD_BIN_POINT_BYTES
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.plan import ScenePlan

#: The 13 tables of the official v1.0 layout (what the devkit loads).
TABLE_NAMES: tuple[str, ...] = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
                                "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")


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
