"""Configuration of flowdet: dataclasses, the ``paper`` and ``tiny`` presets, file and CLI overrides.

A config is a tree of small dataclasses (:class:`FlowDetConfig` at the root). It is built from a
preset name (``"paper"`` or ``"tiny"``) or from a JSON/YAML file, then patched by ``key=value``
overrides with dotted keys (``train.lr_max=0.002``, ``model.corrector=false``). A file may name
its preset under ``"base"`` and give only the keys it changes::

    {"base": "tiny", "train": {"epochs": 40}, "model": {"head_channels": 48}}

Unknown keys are errors (:class:`nusc_flowgt.errors.FlowGTError`), never silently ignored.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from nusc_flowgt.constants import DETECTION_CLASSES
from nusc_flowgt.errors import FlowGTError

#: CenterPoint's six class groups on nuScenes (one heatmap per group, one regression per group).
CENTERPOINT_GROUPS: tuple[tuple[str, ...], ...] = (
    ("car",), ("truck", "construction_vehicle"), ("bus", "trailer"), ("barrier",),
    ("motorcycle", "bicycle"), ("pedestrian", "traffic_cone"),
)


@dataclass
class GridConfig:
    """The point-cloud range and pillar grid, in W (metres).

    Attributes:
        point_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)``; points outside are ignored.
        pillar_size: ``(dx, dy)`` of a pillar; the BEV canvas is ``ny x nx`` pillars.
    """

    point_range: tuple[float, float, float, float, float, float] = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)
    pillar_size: tuple[float, float] = (0.2, 0.2)
    #: ``(dx, dy, dz)`` of a voxel of the ``second`` backbone (``model.backbone="second"``; unused by pillars).
    voxel_size: tuple[float, float, float] = (0.1, 0.1, 0.2)

    @property
    def voxel_shape(self) -> tuple[int, int, int]:
        """``(nz, ny, nx)`` voxels of ``voxel_size`` over the point range."""
        r, v = self.point_range, self.voxel_size
        return (int(round((r[5] - r[2]) / v[2])), int(round((r[4] - r[1]) / v[1])),
                int(round((r[3] - r[0]) / v[0])))

    @property
    def nx(self) -> int:
        """Pillars along x (canvas width)."""
        return int(round((self.point_range[3] - self.point_range[0]) / self.pillar_size[0]))

    @property
    def ny(self) -> int:
        """Pillars along y (canvas height)."""
        return int(round((self.point_range[4] - self.point_range[1]) / self.pillar_size[1]))


@dataclass
class ModelConfig:
    """Network sizes. See :mod:`flowdet.model` for what each part does.

    ``upsample_strides`` below 1 mean a strided convolution (``0.5`` halves the resolution);
    every level must reach the same output stride ``prod(backbone_strides[:i+1]) / upsample_strides[i]``.
    """

    #: ``"pillars"`` (PointPillars: pillar feature net -> canvas) or ``"second"`` (SECOND: mean voxel
    #: features -> 3D sparse convolutions -> height compression; :mod:`flowdet.model.second`).
    backbone: str = "pillars"
    pfn_channels: int = 64
    #: SECOND's sparse middle encoder: channels per stage (stage 0 at the voxel resolution), submanifold
    #: convs per stage, the xy stride of the strided conv opening stages 1.. (z stride 2 each), and the
    #: channels of the last conv (kernel 3 x 1 x 1, z stride 2) before height compression.
    sparse_channels: list[int] = field(default_factory=lambda: [16, 32, 64, 64])
    sparse_blocks: list[int] = field(default_factory=lambda: [1, 2, 2, 2])
    sparse_xy_strides: list[int] = field(default_factory=lambda: [2, 2, 2])
    sparse_out_channels: int = 128
    backbone_layer_nums: list[int] = field(default_factory=lambda: [3, 5, 5])
    backbone_strides: list[int] = field(default_factory=lambda: [2, 2, 2])
    backbone_filters: list[int] = field(default_factory=lambda: [64, 128, 256])
    upsample_strides: list[float] = field(default_factory=lambda: [0.5, 1.0, 2.0])
    upsample_filters: list[int] = field(default_factory=lambda: [128, 128, 128])
    #: scene-flow corrector (Point Head, Object Head, BEV rectification); False = plain baseline.
    corrector: bool = True
    #: per-point inputs of the pillar net and of the Point Head scaled to unit order
    #: (:data:`flowdet.model.pillars.POINT_SCALE`); False feeds the raw values.
    input_norm: bool = True
    #: what the Point Head reads beside the sampled BEV feature: ``"lag"`` (the point's own time lag and
    #: position in its cell, scaled), ``"point"`` (also z and intensity) or ``"none"`` (the BEV feature only).
    point_inputs: str = "lag"
    #: ``"point"``: the Point Head's MLP runs on every point's sampled feature (the paper); ``"cell"``: on
    #: every BEV cell, its outputs sampled at the points (much cheaper; needs ``offset_param="velocity"``).
    point_head: str = "point"
    #: ``"velocity"``: the Point Head predicts a velocity and ``o = time_lag * v`` (zero at the keyframe);
    #: ``"direct"``: it predicts ``o`` itself.
    offset_param: str = "velocity"
    #: the offsets the rectified image I1 is built with: ``"pred"`` (the Point Head's, where it predicts
    #: dynamic), ``"gt"`` (the GT flow: an upper bound) or ``"zero"`` (every point where it is).
    rectify_with: str = "pred"
    #: points scattered into I1: ``"all"`` (the paper: every point, the dynamic ones moved) or ``"dynamic"``.
    i1_points: str = "all"
    #: ``"nearest"``: each point adds to its cell; ``"bilinear"``: to the four nearest cell centres with
    #: bilinear weights, so the detection loss reaches the offsets.
    splat: str = "nearest"
    point_bev_channels: int = 64     #: I0 reduced to this many channels before bilinear sampling
    point_hidden: int = 32           #: Point Head MLP width (these point features make I1)
    object_hidden: int = 64          #: Object Head MLP width
    object_points_per_group: int = 256  #: points of each (instance, sweep) group the Object Head sees (0 = all)
    fusion_hidden: int = 32          #: channels of the first fusion-weight conv
    head_channels: int = 64          #: CenterPoint shared conv width
    class_groups: list[list[str]] = field(default_factory=lambda: [list(g) for g in CENTERPOINT_GROUPS])
    gaussian_overlap: float = 0.1    #: CenterNet radius: min IoU of a box shifted by the radius
    min_gaussian_radius: int = 2     #: heatmap cells
    decode_topk: int = 500           #: candidates per class group and sample before NMS
    score_threshold: float = 0.1
    #: circle-NMS radius (metres) per class group (CenterPoint's nuScenes values for its 6 groups).
    nms_radius: list[float] = field(default_factory=lambda: [4.0, 12.0, 10.0, 1.0, 0.85, 0.175])
    nms_max_per_group: int = 83
    max_detections: int = 500        #: per sample (the devkit's limit)

    @property
    def out_stride(self) -> int:
        """Stride of the BEV image I0 relative to the pillar canvas."""
        strides = []
        acc = 1
        for s, u in zip(self.backbone_strides, self.upsample_strides):
            acc *= s
            strides.append(acc / u)
        if any(abs(s - strides[0]) > 1e-9 for s in strides) or abs(strides[0] - round(strides[0])) > 1e-9:
            raise FlowGTError(f"model: backbone/upsample strides give different output strides {strides}; "
                              "choose upsample_strides so every level reaches the same stride")
        return int(round(strides[0]))


@dataclass
class LossConfig:
    """Loss weights (L = L_objects + L_points + L_RPN, each a weighted sum of terms)."""

    seg_class_weights: tuple[float, float, float] = (1.0, 3.0, 6.0)  #: background, static fg, dynamic fg
    w_seg_ce: float = 1.0
    w_lovasz: float = 1.0
    #: cross-entropy and Lovasz-Softmax over a random subset of this many flow-valid points per batch
    #: (0 = all of them; sorting every point for Lovasz costs more than the rest of the point losses)
    seg_points: int = 65536
    w_offset: float = 1.0
    #: the offset term on GT-static foreground points (their GT flow, about 0); 0 = dynamic points only
    w_offset_static: float = 0.0
    w_consistency: float = 1.0
    #: the consistency weight ramps linearly from 0 to ``w_consistency`` between these fractions of training
    #: (the Object Head learns from its own GT terms first).
    consistency_ramp: tuple[float, float] = (0.3, 0.6)
    #: consistency moves the Point Head's offsets towards the Object Head's transform, not the reverse.
    consistency_detach_object: bool = True
    w_obj_translation: float = 1.0
    w_obj_rotation: float = 1.0
    w_obj_reconstruction: float = 1.0
    w_heatmap: float = 1.0
    w_box: float = 0.25
    #: per box-regression channel: offset x, y, z, log w, l, h, sin, cos, vx, vy (CenterPoint's).
    code_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)
    smooth_l1_beta: float = 0.1      #: metres; quadratic below, linear above
    focal_alpha: float = 2.0
    focal_beta: float = 4.0


@dataclass
class DataConfig:
    """Augmentation of training samples (docs/design.md section 7: everything transforms consistently)."""

    augment: bool = True
    flip_x: bool = True              #: mirror across the x axis (y -> -y) with probability 0.5
    flip_y: bool = True              #: mirror across the y axis (x -> -x) with probability 0.5
    rotation: tuple[float, float] = (-math.pi / 8, math.pi / 8)   #: uniform, radians about z
    scaling: tuple[float, float] = (0.95, 1.05)                    #: uniform global scale
    gt_sampling: bool = True         #: paste GT-database trajectories when the build has ``gtdb/``
    #: objects to paste per sample and class (CenterPoint's nuScenes sample groups).
    gt_sample_counts: dict[str, int] = field(default_factory=lambda: {
        "car": 2, "truck": 3, "construction_vehicle": 7, "bus": 4, "trailer": 6, "barrier": 2,
        "motorcycle": 6, "bicycle": 6, "pedestrian": 2, "traffic_cone": 2})
    gt_min_points: int = 5           #: database entries with fewer points are not pasted
    train_split: str = ""            #: "" = "train" or "mini_train", whichever the build has


@dataclass
class TrainConfig:
    """Optimisation: AdamW + one-cycle, gradient clipping, checkpoints every epoch."""

    epochs: int = 20
    batch_size: int = 4
    lr_max: float = 1e-3
    weight_decay: float = 0.01
    pct_start: float = 0.4
    div_factor: float = 10.0
    final_div_factor: float = 1e4
    grad_clip: float = 35.0
    seed: int = 0
    num_workers: int = 2
    keep_checkpoints: int = 3        #: per-epoch checkpoint files kept (``last.pt`` always)
    #: torch deterministic algorithms during training (bit-exact resume on CPU; ops with no
    #: deterministic CUDA kernel only warn).
    deterministic: bool = True


@dataclass
class FlowDetConfig:
    """The whole configuration of a run (saved as ``RUN/config.json``)."""

    name: str = "paper"
    grid: GridConfig = field(default_factory=GridConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    @property
    def canvas(self) -> tuple[float, float, int, int]:
        """``(dx, dy, nx, ny)`` of the BEV canvas the 2D backbone reads: the pillar grid, or for
        ``model.backbone="second"`` the voxel grid after the sparse encoder's xy strides."""
        g, m = self.grid, self.model
        if m.backbone != "second":
            return g.pillar_size[0], g.pillar_size[1], g.nx, g.ny
        s = math.prod(m.sparse_xy_strides)
        _, ny, nx = g.voxel_shape
        return g.voxel_size[0] * s, g.voxel_size[1] * s, nx // s, ny // s

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def _validate_second(self) -> None:
        """The voxel grid and sparse-encoder fields of ``model.backbone="second"``."""
        g, m = self.grid, self.model
        r = g.point_range
        for axis, n, size, lo, hi in zip("zyx", g.voxel_shape, g.voxel_size[::-1], r[2::-1], r[5:2:-1]):
            if size <= 0 or abs(n * size - (hi - lo)) > 1e-6:
                raise FlowGTError(f"grid.voxel_size: the {axis} range {hi - lo} m is not a whole number of "
                                  f"{size} m voxels")
        if not m.sparse_channels or len(m.sparse_blocks) != len(m.sparse_channels) \
                or len(m.sparse_xy_strides) != len(m.sparse_channels) - 1:
            raise FlowGTError("model: sparse_channels and sparse_blocks need one value per stage and "
                              "sparse_xy_strides one per stage after the first")
        if any(s not in (1, 2) for s in m.sparse_xy_strides):
            raise FlowGTError(f"model.sparse_xy_strides {m.sparse_xy_strides}: each must be 1 or 2")
        s = math.prod(m.sparse_xy_strides)
        _, ny, nx = g.voxel_shape
        if nx % s or ny % s:
            raise FlowGTError(f"grid: {nx}x{ny} voxels are not divisible by the sparse encoder's xy stride {s}")

    def validate(self) -> "FlowDetConfig":
        """Check cross-field consistency; raise :class:`FlowGTError` naming the bad option."""
        g = self.grid
        if g.point_range[3] <= g.point_range[0] or g.point_range[4] <= g.point_range[1] \
                or g.point_range[5] <= g.point_range[2]:
            raise FlowGTError(f"grid.point_range {g.point_range} must be (x_min, y_min, z_min, x_max, y_max, z_max)")
        for axis, n, size, lo, hi in (("x", g.nx, g.pillar_size[0], g.point_range[0], g.point_range[3]),
                                      ("y", g.ny, g.pillar_size[1], g.point_range[1], g.point_range[4])):
            if abs(n * size - (hi - lo)) > 1e-6:
                raise FlowGTError(f"grid: the {axis} range {hi - lo} m is not a whole number of {size} m pillars")
        m = self.model
        if m.backbone not in ("pillars", "second"):
            raise FlowGTError(f"model.backbone={m.backbone!r}: use one of pillars, second")
        stride = m.out_stride
        if m.backbone == "second":
            self._validate_second()
        _, _, cnx, cny = self.canvas
        if cnx % stride or cny % stride:
            raise FlowGTError(f"grid {cnx}x{cny} is not divisible by the model's output stride {stride}")
        if not (len(m.backbone_layer_nums) == len(m.backbone_strides) == len(m.backbone_filters)
                == len(m.upsample_strides) == len(m.upsample_filters)):
            raise FlowGTError("model: backbone_layer_nums, backbone_strides, backbone_filters, "
                              "upsample_strides and upsample_filters must have the same length")
        seen = [c for grp in m.class_groups for c in grp]
        unknown = sorted(set(seen) - set(DETECTION_CLASSES))
        if unknown or len(seen) != len(set(seen)):
            raise FlowGTError(f"model.class_groups: unknown or repeated classes {unknown or seen}; "
                              f"use each of {list(DETECTION_CLASSES)} at most once")
        if len(m.nms_radius) != len(m.class_groups):
            raise FlowGTError(f"model.nms_radius needs one radius per class group ({len(m.class_groups)})")
        if m.point_head == "cell" and m.offset_param != "velocity":
            raise FlowGTError("model.point_head=cell needs model.offset_param=velocity (the lag enters as o = lag * v)")
        for key, value, allowed in (("point_inputs", m.point_inputs, ("lag", "point", "none")),
                                    ("point_head", m.point_head, ("point", "cell")),
                                    ("offset_param", m.offset_param, ("velocity", "direct")),
                                    ("rectify_with", m.rectify_with, ("pred", "gt", "zero")),
                                    ("i1_points", m.i1_points, ("all", "dynamic")),
                                    ("splat", m.splat, ("nearest", "bilinear"))):
            if value not in allowed:
                raise FlowGTError(f"model.{key}={value!r}: use one of {', '.join(allowed)}")
        lo, hi = self.loss.consistency_ramp
        if not 0.0 <= lo <= hi <= 1.0:
            raise FlowGTError(f"loss.consistency_ramp {self.loss.consistency_ramp}: needs 0 <= start <= end <= 1")
        if len(self.loss.code_weights) != 10:
            raise FlowGTError("loss.code_weights needs 10 values (offset xy, z, log wlh, sin, cos, vx, vy)")
        return self


def paper_config() -> FlowDetConfig:
    """The paper's setting: +-51.2 m x [-5, 3] m, 0.2 m pillars (512 x 512), CenterPoint-PointPillars sizes."""
    return FlowDetConfig(name="paper").validate()


def tiny_config() -> FlowDetConfig:
    """A small model that trains on CPU: +-25.6 m, 0.4 m pillars (128 x 128), few channels, one class group."""
    return FlowDetConfig(
        name="tiny",
        grid=GridConfig(point_range=(-25.6, -25.6, -5.0, 25.6, 25.6, 3.0), pillar_size=(0.4, 0.4)),
        model=ModelConfig(
            pfn_channels=16,
            backbone_layer_nums=[1, 1, 1], backbone_strides=[2, 2, 2], backbone_filters=[16, 32, 64],
            upsample_strides=[1.0, 2.0, 4.0], upsample_filters=[32, 32, 32],
            point_bev_channels=32, point_hidden=32, object_hidden=32, fusion_hidden=16, head_channels=32,
            class_groups=[list(DETECTION_CLASSES)], nms_radius=[1.0], decode_topk=200,
        ),
        train=TrainConfig(epochs=20, batch_size=2, lr_max=2e-3, num_workers=0),
    ).validate()


def cpu_config() -> FlowDetConfig:
    """Sized for a 2-core CPU: the ``tiny`` grid (+-25.6 m, 0.4 m pillars), CenterPoint's 6 class groups,
    the Point Head run per BEV cell and an Object Head on 64 points per group, 12 epochs; the offset
    term weighted 3 (so the flow is learned within this short schedule: with weight 1 it only starts to
    fall after about 450 of its 768 steps), the offsets of static objects held near 0 (weight 1:
    without it the stronger offset term makes the Point Head call many static objects dynamic) and the
    consistency with the Object Head weighted 3 (on the demo build, dynamic EPE 0.41x zero flow against
    0.48x with weight 1 and 0.63x with 0).

    On the demo build (synthetic v1.0-mini, 128 training samples of 10 sweeps) the default schedule
    trains in about a quarter of an hour on two cores (``bench/bench_model.py`` gives the step times).
    """
    tiny, default = tiny_config(), ModelConfig()
    model = dataclasses.replace(
        tiny.model, pfn_channels=32, backbone_layer_nums=[1, 2, 2], backbone_filters=[32, 64, 128],
        point_head="cell", object_points_per_group=64, class_groups=default.class_groups,
        nms_radius=default.nms_radius)
    return FlowDetConfig(name="cpu", grid=tiny.grid, model=model,
                         loss=LossConfig(w_offset=3.0, w_offset_static=1.0, w_consistency=3.0),
                         train=dataclasses.replace(tiny.train, epochs=12)).validate()


def second_config() -> FlowDetConfig:
    """The paper's SECOND setting: +-51.2 m x [-5, 3] m, 0.1 x 0.1 x 0.2 m voxels (40 x 1024 x 1024),
    the sparse encoder 16, 32, 64, 64 channels (strides 1, 2, 2, 2) to a 0.8 m canvas of 2 x 128
    channels, CenterPoint-SECOND's 2D backbone (5 + 5 convs, 128 / 256 channels, I0 of 512 channels
    at 0.8 m, as the paper's pillar model) and lr 0.003."""
    return FlowDetConfig(
        name="second",
        model=ModelConfig(
            backbone="second",
            backbone_layer_nums=[5, 5], backbone_strides=[1, 2], backbone_filters=[128, 256],
            upsample_strides=[1.0, 2.0], upsample_filters=[256, 256]),
        train=TrainConfig(lr_max=3e-3),
    ).validate()


def second_cpu_config() -> FlowDetConfig:
    """SECOND sized for a 2-core CPU beside the ``cpu`` pillar preset: its range (+-25.6 m), its I0
    grid (64 x 64 cells of 0.8 m), heads, losses and schedule, with SECOND's 3D part on
    0.2 x 0.2 x 0.4 m voxels (20 x 256 x 256; xy strides 2, 2, 1) and a two-level 2D backbone."""
    cpu = cpu_config()
    model = dataclasses.replace(
        cpu.model, backbone="second", sparse_channels=[16, 32, 64, 64], sparse_blocks=[1, 1, 1, 1],
        sparse_xy_strides=[2, 2, 1], sparse_out_channels=64,
        backbone_layer_nums=[1, 2], backbone_strides=[1, 2], backbone_filters=[64, 128],
        upsample_strides=[1.0, 2.0], upsample_filters=[48, 48])
    grid = dataclasses.replace(cpu.grid, voxel_size=(0.2, 0.2, 0.4))
    return FlowDetConfig(name="second-cpu", grid=grid, model=model, loss=cpu.loss, data=cpu.data,
                         train=cpu.train).validate()


PRESETS = {"paper": paper_config, "tiny": tiny_config, "cpu": cpu_config,
           "second": second_config, "second-cpu": second_cpu_config}


def _set_fields(obj: Any, values: dict[str, Any], where: str) -> None:
    """Recursively overwrite dataclass fields of ``obj`` from a nested dict (strict on keys)."""
    names = {f.name: f for f in dataclasses.fields(obj)}
    for key, val in values.items():
        if key not in names:
            raise FlowGTError(f"{where}: unknown config key {key!r}; known keys: {sorted(names)}")
        cur = getattr(obj, key)
        if dataclasses.is_dataclass(cur):
            if not isinstance(val, dict):
                raise FlowGTError(f"{where}: {key!r} must be a mapping, got {val!r}")
            _set_fields(cur, val, f"{where}.{key}")
        else:
            setattr(obj, key, _coerce(cur, val, f"{where}.{key}"))


def _coerce(current: Any, value: Any, where: str) -> Any:
    """Give ``value`` the type of the default it replaces (tuple/list/float/int/bool/str)."""
    try:
        if isinstance(current, bool):
            if isinstance(value, str):
                if value.lower() in ("true", "1", "yes"):
                    return True
                if value.lower() in ("false", "0", "no"):
                    return False
                raise ValueError(value)
            return bool(value)
        if isinstance(current, int):
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if isinstance(current, float):
            return float(value)
        if isinstance(current, tuple):
            if len(value) != len(current):
                raise ValueError(f"needs {len(current)} values")
            return tuple(_coerce(c, v, where) for c, v in zip(current, value))
        if isinstance(current, list):
            return list(value)
        if isinstance(current, dict):
            if not isinstance(value, dict):
                raise ValueError("needs a mapping")
            return {str(k): int(v) for k, v in value.items()}
        if isinstance(current, str):
            return str(value)
    except (TypeError, ValueError) as err:
        raise FlowGTError(f"{where}: bad value {value!r} (default {current!r}): {err}") from None
    return value


def config_from_dict(values: dict[str, Any], where: str = "config") -> FlowDetConfig:
    """Build a config from a nested dict; ``values["base"]`` names the preset it patches (default paper)."""
    values = dict(values)
    base = values.pop("base", None)
    if base is None:  # a saved, complete config: any preset works as the base; prefer its own name
        base = values.get("name") if values.get("name") in PRESETS else "paper"
    if base not in PRESETS:
        raise FlowGTError(f"{where}: unknown base config {base!r}; use one of {sorted(PRESETS)}")
    cfg = PRESETS[base]()
    _set_fields(cfg, values, where)
    return cfg.validate()


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_overrides(cfg: FlowDetConfig, overrides: Sequence[str]) -> FlowDetConfig:
    """Apply ``key.sub=value`` overrides (values parsed as JSON where possible) in place."""
    for item in overrides:
        if "=" not in item:
            raise FlowGTError(f"override {item!r}: write it as section.key=value, e.g. train.lr_max=0.002")
        key, text = item.split("=", 1)
        parts = key.strip().split(".")
        nested: dict[str, Any] = {parts[-1]: _parse_value(text)}
        for p in reversed(parts[:-1]):
            nested = {p: nested}
        _set_fields(cfg, nested, f"override {item!r}")
    return cfg.validate()


def load_config(spec: str, overrides: Sequence[str] = ()) -> FlowDetConfig:
    """A config from a preset name or a JSON/YAML file, then ``overrides``.

    Args:
        spec: ``"paper"``, ``"tiny"``, or a path to a ``.json`` / ``.yaml`` / ``.yml`` file.
        overrides: ``key=value`` strings with dotted keys.
    """
    if spec in PRESETS:
        cfg = PRESETS[spec]()
    else:
        path = Path(spec)
        if not path.is_file():
            raise FlowGTError(f"config {spec!r}: neither a preset ({', '.join(sorted(PRESETS))}) nor a file")
        text = path.read_text()
        try:
            if path.suffix.lower() in (".yaml", ".yml"):
                import yaml  # a dependency of zarr's config stack; only needed for YAML files
                data = yaml.safe_load(text)
            else:
                data = json.loads(text)
        except Exception as err:  # noqa: BLE001 - any parse error is the user's file
            raise FlowGTError(f"config file {path}: cannot parse it ({err}); fix the syntax") from None
        if not isinstance(data, dict):
            raise FlowGTError(f"config file {path}: the top level must be a mapping")
        cfg = config_from_dict(data, where=str(path))
    return apply_overrides(cfg, overrides)
