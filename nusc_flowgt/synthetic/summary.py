"""What a synthetic dataset holds: the summary the generator returns and the one read back.

:class:`SyntheticSummary` is what :func:`nusc_flowgt.synthetic.make_synthetic` wrote;
:class:`LoadedSummary` and :func:`summarize_loaded` count what the nuScenes devkit loads from the dataroot.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nusc_flowgt.constants import DETECTION_CLASSES, IGNORE_CLASS, detection_class
from nusc_flowgt.errors import FlowGTError


@dataclass(frozen=True)
class SyntheticSummary:
    """What :func:`nusc_flowgt.synthetic.make_synthetic` wrote.

    Attributes:
        out: the dataroot.
        version: ``v1.0-mini`` or ``v1.0-trainval``.
        scenes: scene names, sorted.
        splits: scene name -> devkit split name.
        n_samples, n_sweeps, n_annotations, n_instances: table sizes (sweeps = LIDAR_TOP sample_data).
        annotations_by_class: detection class (or ``"ignore"``) -> annotation count.
        points_per_sweep: ``(mean, min, max)`` points per sweep file.
        n_objects: simulated objects (annotated or not).
        seconds: wall time.
    """

    out: Path
    version: str
    scenes: list[str]
    splits: dict[str, str]
    n_samples: int
    n_sweeps: int
    n_annotations: int
    n_instances: int
    annotations_by_class: dict[str, int]
    points_per_sweep: tuple[float, int, int]
    n_objects: int
    seconds: float



@dataclass(frozen=True)
class LoadedSummary:
    """Counts read back from a dataset loaded by the devkit (what the CLI prints).

    Attributes:
        scenes: scene names in table order.
        n_samples, n_sweeps, n_annotations: table sizes (sweeps = LIDAR_TOP sample_data records).
        annotations_by_class: detection class (``"ignore"`` for the rest) -> annotation count.
        points_per_sweep: ``(mean, min, max)`` from the ``.pcd.bin`` file sizes.
    """

    scenes: list[str]
    n_samples: int
    n_sweeps: int
    n_annotations: int
    annotations_by_class: dict[str, int]
    points_per_sweep: tuple[float, int, int]


def summarize_loaded(nusc: Any) -> LoadedSummary:
    """Count what a loaded ``nuscenes.NuScenes`` holds; every sweep file is checked to exist.

    Raises:
        FlowGTError: a sweep file is missing or not a whole number of 5-float points.
    """
    from nusc_flowgt.constants import PCD_BIN_POINT_BYTES

    by_class: dict[str, int] = {c: 0 for c in DETECTION_CLASSES}
    by_class[IGNORE_CLASS] = 0
    for ann in nusc.sample_annotation:
        c = detection_class(ann["category_name"])
        by_class[c] += 1
    sizes = []
    for sd in nusc.sample_data:
        p = Path(nusc.dataroot) / sd["filename"]
        try:
            n = p.stat().st_size
        except OSError:
            raise FlowGTError(f"{p}: sweep file listed in sample_data.json is missing; regenerate the dataset.")
        if n % PCD_BIN_POINT_BYTES:
            raise FlowGTError(f"{p}: size {n} is not a multiple of {PCD_BIN_POINT_BYTES} bytes (truncated?); "
                              "regenerate the dataset.")
        sizes.append(n // PCD_BIN_POINT_BYTES)
    pts = np.asarray(sizes or [0])
    return LoadedSummary(scenes=[s["name"] for s in nusc.scene], n_samples=len(nusc.sample),
                         n_sweeps=len(nusc.sample_data), n_annotations=len(nusc.sample_annotation),
                         annotations_by_class=by_class,
                         points_per_sweep=(float(pts.mean()), int(pts.min()), int(pts.max())))
