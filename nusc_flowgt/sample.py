"""`Sample`: one keyframe sample of a build, with its multi-sweep points and all GT labels.

This is what :meth:`nusc_flowgt.io.BuildReader.read` returns and what the GT sampler and
``flowdet`` consume. All geometry is in ``W``, the LIDAR_TOP frame at the keyframe time
(docs/design.md section 2). ``N`` = points of the sample (all sweeps), ``M`` = instances,
``K`` = the build's ``nsweeps`` (columns past the sweeps a sample really has are invalid).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nusc_flowgt._types import NDArrayBool, NDArrayF32, NDArrayF64, NDArrayInt, NDArrayU8


@dataclass
class Sample:
    """A keyframe sample with its sweep window and GT (docs/design.md sections 2-3).

    Attributes:
        token: nuScenes sample token.
        scene: scene name, e.g. ``"scene-0061"``.
        timestamp: keyframe time, microseconds.
        global_T_W: ``(4, 4)`` float64, the keyframe LIDAR_TOP frame in the global frame.
        num_sweeps: how many sweeps the window really has (``1..K``; shorter at a scene's start).
        points: ``(N, 5)`` float32 ``x, y, z, intensity, time_lag`` in W; time_lag in seconds
            (``t_keyframe - t_sweep``, 0 for the keyframe sweep).
        sweep_index: ``(N,)`` uint8, 0 = keyframe sweep, k = k sweeps back.
        instance: ``(N,)`` int32, -1 = no instance, else an index into ``instance_tokens``.
        segment: ``(N,)`` uint8, 0 background, 1 static foreground, 2 dynamic foreground.
        flow: ``(N, 3)`` float32 rectification offset ``R @ p - p`` in W (0 for background).
        flow_valid: ``(N,)`` bool, False where the point's true motion cannot be known.
        instance_tokens: ``M`` nuScenes instance tokens.
        instance_class: ``M`` detection class names, ``"ignore"`` for an object whose category has
            none (:data:`nusc_flowgt.constants.IGNORE_CLASS`: it has flow GT, detection skips it).
        instance_dynamic: ``(M,)`` bool, box center moved more than the threshold over the window.
        instance_annotated: ``(M,)`` bool, annotated at this keyframe (a detection target unless its
            class is ``ignore``). False for instances seen only at an earlier keyframe, kept so their
            points are marked invalid.
        motions: ``(M, K, 4, 4)`` float32 rectification transforms ``W_T_O(t) @ inv(W_T_O(t-k))``;
            identity where undefined.
        motion_valid: ``(M, K)`` bool.
        boxes: ``(M, 7)`` float64 ``x, y, z, w, l, h, yaw`` of each instance's keyframe box in W.
        boxes_sweep: ``(M, K, 7)`` float64 box at each sweep time in W (NaN where none).
        box_source: ``(M, K)`` uint8 :class:`nusc_flowgt.constants.BoxSource` codes.
        velocity: ``(M, 3)`` float32 keyframe velocity in W, m/s (NaN where unknown).
        num_lidar_pts: ``(M,)`` int32 from the annotation (0 for not-annotated instances).
        attribute: ``M`` attribute names (``""`` where none).
        pasted: ``(M,)`` bool, True for objects added by GT sampling.
        instance_category: ``M`` full nuScenes category names (e.g. ``"vehicle.emergency.ambulance"``;
            ``""`` where unknown). Left empty at construction, it is filled with ``""``.
    """

    token: str
    scene: str
    timestamp: int
    global_T_W: NDArrayF64
    num_sweeps: int
    points: NDArrayF32
    sweep_index: NDArrayU8
    instance: NDArrayInt
    segment: NDArrayU8
    flow: NDArrayF32
    flow_valid: NDArrayBool
    instance_tokens: list[str]
    instance_class: list[str]
    instance_dynamic: NDArrayBool
    instance_annotated: NDArrayBool
    motions: NDArrayF32
    motion_valid: NDArrayBool
    boxes: NDArrayF64
    boxes_sweep: NDArrayF64
    box_source: NDArrayU8
    velocity: NDArrayF32
    num_lidar_pts: NDArrayInt
    attribute: list[str]
    pasted: NDArrayBool = field(default_factory=lambda: np.zeros(0, dtype=bool))
    instance_category: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = self.points.shape[0]
        m = len(self.instance_tokens)
        if self.points.ndim != 2 or self.points.shape[1] != 5:
            raise ValueError(f"points must be (N, 5), got {self.points.shape}")
        for name in ("sweep_index", "instance", "segment", "flow_valid"):
            arr = getattr(self, name)
            if arr.shape != (n,):
                raise ValueError(f"{name} must be ({n},), got {arr.shape}")
        if self.flow.shape != (n, 3):
            raise ValueError(f"flow must be ({n}, 3), got {self.flow.shape}")
        if self.pasted.shape == (0,) and m:
            self.pasted = np.zeros(m, dtype=bool)
        if not self.instance_category and m:
            self.instance_category = [""] * m
        for name in ("instance_dynamic", "instance_annotated", "num_lidar_pts", "pasted"):
            arr = getattr(self, name)
            if arr.shape != (m,):
                raise ValueError(f"{name} must be ({m},), got {arr.shape}")
        if self.motions.ndim != 4 or self.motions.shape[0] != m or self.motions.shape[2:] != (4, 4):
            raise ValueError(f"motions must be ({m}, K, 4, 4), got {self.motions.shape}")
        k = self.motions.shape[1]
        if self.motion_valid.shape != (m, k) or self.box_source.shape != (m, k):
            raise ValueError(f"motion_valid and box_source must be ({m}, {k})")
        if self.boxes.shape != (m, 7) or self.boxes_sweep.shape != (m, k, 7):
            raise ValueError(f"boxes must be ({m}, 7) and boxes_sweep ({m}, {k}, 7)")
        if self.velocity.shape != (m, 3):
            raise ValueError(f"velocity must be ({m}, 3), got {self.velocity.shape}")
        if not (len(self.instance_class) == len(self.attribute) == len(self.instance_category) == m):
            raise ValueError("instance_class, instance_category and attribute must have one entry per instance")

    @property
    def nsweeps(self) -> int:
        """``K``, the build's window length (the second axis of ``motions``)."""
        return int(self.motions.shape[1])

    def replace(self, **changes: Any) -> "Sample":
        """A copy with some fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)
