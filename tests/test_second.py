"""The SECOND backbone: voxelisation, the sparse encoder's shapes, the presets, overfitting one sample."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from nusc_flowgt.constants import DETECTION_CLASSES
from nusc_flowgt.errors import FlowGTError

from flowdet.config import GridConfig, apply_overrides, load_config
from flowdet.data import collate
from flowdet.model import FlowDet
from flowdet.model.pillars import scale_points
from flowdet.model.voxel import MeanVFE, VoxelGrid, voxelize
from _gt_samples import make_synthetic_sample
from _runs import overfit_one_sample  # tests/ is on sys.path under pytest

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _grid() -> VoxelGrid:
    return VoxelGrid.from_config(GridConfig(point_range=(-2.0, -2.0, -1.0, 2.0, 2.0, 1.0), voxel_size=(1.0, 1.0, 0.5)))


def test_voxelize_round_trips_known_points() -> None:
    g = _grid()
    assert g.shape == (4, 4, 4)
    # three points in voxel (z=2, y=2, x=2) of sample 0, one in (z=0, y=0, x=3) of sample 0, two in
    # (z=3, y=3, x=0) of sample 1; the first two voxels differ only by the sample in the last case
    pts = torch.tensor([[0.1, 0.2, 0.1, 10.0, 0.0], [0.5, 0.9, 0.3, 20.0, 0.05], [0.9, 0.1, 0.2, 30.0, 0.1],
                        [1.5, -1.5, -0.9, 5.0, 0.2],
                        [-1.9, 1.9, 0.9, 1.0, 0.0], [-1.1, 1.1, 0.6, 3.0, 0.4]])
    batch = torch.tensor([0, 0, 0, 0, 1, 1])
    vox = voxelize(pts[:, :3], batch, g)
    assert vox.indices.tolist() == [[0, 0, 0, 3], [0, 2, 2, 2], [1, 3, 3, 0]]
    assert vox.counts.tolist() == [1.0, 3.0, 2.0]
    assert vox.point_voxel.tolist() == [1, 1, 1, 0, 2, 2]
    assert torch.equal(torch.sort(vox.keys).values, vox.keys)

    x = MeanVFE(g, normalize=False)(pts, batch, 2)
    want = torch.stack([pts[3], pts[:3].mean(0), pts[4:].mean(0)])
    assert torch.allclose(x.features, want)
    assert x.spatial_shape == (4, 4, 4) and x.batch_size == 2
    assert torch.allclose(MeanVFE(g)(pts, batch, 2).features, scale_points(want))
    # every site finds itself through the cached sorted keys
    assert torch.equal(x.lookup(x.indices), torch.arange(3))


def test_second_presets_and_canvas() -> None:
    for name, canvas, d in (("second", (0.8, 0.8, 128, 128), 2), ("second-cpu", (0.8, 0.8, 64, 64), 1)):
        cfg = load_config(name)
        assert cfg.model.backbone == "second" and cfg.name == name
        assert cfg.canvas == pytest.approx(canvas)
        model = FlowDet(cfg)
        assert model.sparse_encoder.middle.out_shape[0] == d
        assert model.sparse_encoder.out_channels == cfg.model.sparse_out_channels * d
        assert model.bev_grid.dx == pytest.approx(0.8) and not hasattr(model, "pfn")
    paper = load_config("second")
    assert paper.grid.voxel_size == (0.1, 0.1, 0.2) and paper.grid.voxel_shape == (40, 1024, 1024)
    assert paper.train.lr_max == pytest.approx(3e-3)
    assert paper.model.sparse_channels == [16, 32, 64, 64] and paper.model.sparse_xy_strides == [2, 2, 2]
    # the pillar presets keep the pillar backbone; a saved config without the new keys still loads
    cpu = load_config("cpu")
    assert cpu.model.backbone == "pillars" and cpu.canvas == (0.4, 0.4, 128, 128)
    with pytest.raises(FlowGTError, match="backbone"):
        load_config("cpu", ["model.backbone=voxels"])
    with pytest.raises(FlowGTError, match="voxel"):
        load_config("second-cpu", ["grid.voxel_size=[0.3,0.3,0.4]"])
    with pytest.raises(FlowGTError, match="sparse"):
        load_config("second-cpu", ["model.sparse_xy_strides=[2,2]"])
    saved = load_config("second-cpu").to_dict()
    assert json.loads(json.dumps(saved))["model"]["backbone"] == "second"


def test_second_forward_shapes_and_gradients() -> None:
    sample = make_synthetic_sample(np.random.default_rng(0), num_objects=3, num_background=1500)
    cfg = load_config("second-cpu")
    torch.manual_seed(0)
    model = FlowDet(cfg).train()
    batch = collate([sample, sample])
    out = model(batch)
    h, w = model.bev_grid.ny, model.bev_grid.nx
    assert (h, w) == (64, 64)
    for heat, box in out.heads:
        assert heat.shape[0] == 2 and heat.shape[2:] == (h, w) and box.shape == (2, 10, h, w)
    assert out.offset is not None and out.offset.shape == (out.point_rows.numel(), 3)
    sum(hm.sum() + bx.sum() for hm, bx in out.heads).backward()
    first = model.sparse_encoder.middle.stages[0][0].weight
    assert first.grad is not None and first.grad.abs().sum() > 0
    canvas = model.canvas(batch.points[out.point_rows], batch.point_batch[out.point_rows], 2)
    assert canvas.shape == (2, model.sparse_encoder.out_channels, 64, 64)
    # the two copies of the sample give the same canvas
    assert torch.allclose(canvas[0], canvas[1], atol=1e-5)


def test_second_overfits_one_sample(tmp_path: Path) -> None:
    """Total loss falls >= 80 %; the predicted flow's EPE on dynamic points < half the zero-flow EPE."""
    steps = 100
    sample = make_synthetic_sample(np.random.default_rng(1), num_objects=5, num_background=3000)
    cfg = apply_overrides(load_config("second-cpu"), [
        "train.epochs=1", "train.batch_size=1", "data.augment=false", "train.lr_max=0.003", "train.num_workers=0",
        # a narrower network than the preset (one class group, as the tiny pillar config): same code paths
        "model.sparse_channels=[8,16,32,32]", "model.sparse_out_channels=32", "model.backbone_filters=[32,64]",
        "model.upsample_filters=[32,32]", f"model.class_groups={json.dumps([list(DETECTION_CLASSES)])}",
        "model.nms_radius=[1.0]"])
    first, last, epe, zero_epe, model = overfit_one_sample(cfg, sample, steps, tmp_path / "run")
    print(f"SECOND overfit: total loss {first:.3f} -> {last:.3f}")
    assert last <= 0.2 * first, (first, last)
    assert model.cfg.model.backbone == "second"
    print(f"SECOND overfit: dynamic EPE {epe:.3f} m, zero flow {zero_epe:.3f} m")
    assert epe < 0.5 * zero_epe, (epe, zero_epe)


def _ablation_module():  # type: ignore[no-untyped-def]
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "bench" / "ablation.py"
    spec = importlib.util.spec_from_file_location("ablation_second", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _fake_metrics(bus_ap: float, epe_dyn: float, corrector: bool) -> dict:
    seg = {"count": 10, "EPE": epe_dyn, "AccS": 0.1, "AccR": 0.2}
    flow = {"overall": seg, "by_segment": {"background": seg, "static_fg": seg, "dynamic_fg": seg},
            "dynamic_fg_past_sweeps": seg, "threeway": {"EPE_3way": epe_dyn}, "bucketed": None}
    classes = {c: {"AP": 0.0, "num_gt": 3} for c in DETECTION_CLASSES}
    dist = {c: (bus_ap if c == "bus" else 0.0) for c in DETECTION_CLASSES}
    return {"detection": {"iou": {"mAP": 0.1, "classes": classes},
                          "nuscenes": {"mean_dist_aps": dist, "mean_ap": 0.2, "nd_score": 0.3}},
            "flow": {"model": flow, "zero_flow": dict(flow, overall=dict(seg, EPE=2.0))}, "corrector": corrector}


def test_ablation_second_pair_options_and_table() -> None:
    ab = _ablation_module()
    plain = ab.parse_args(["--quick"])
    assert [v for v, _ in ab.active_variants(plain)] == ["baseline", "learned", "gt_bound", "zero_bound"]
    a = ab.parse_args(["--quick", "--second"])
    names = [v for v, _ in ab.active_variants(a)]
    assert names[-2:] == ["second_baseline", "second_learned"]
    assert ab.config_name(a, "second_learned") == "second-cpu" and ab.config_name(a, "learned") == "cpu"
    cfg, steps = ab.variant_config(a, dict(ab.SECOND_VARIANTS)["second_learned"], 0, 16,
                                   ab.config_name(a, "second_learned"))
    base, base_steps = ab.variant_config(a, dict(ab.VARIANTS)["baseline"], 0, 16)
    assert cfg.model.backbone == "second" and cfg.model.corrector and base.model.backbone == "pillars"
    assert steps == base_steps                                   # the same step budget as the pillar rows
    per_run = {"baseline": {0: _fake_metrics(0.1, 2.0, False)}, "learned": {0: _fake_metrics(0.2, 1.0, True)},
               "second_baseline": {0: _fake_metrics(0.15, 2.0, False)},
               "second_learned": {0: _fake_metrics(0.25, 0.5, True)}}
    agg = ab.aggregate(per_run)
    delta = agg["detection"]["dist/bus"]["second_learned - second_baseline"]
    assert delta["mean"] == pytest.approx(10.0)
    assert set(agg["flow"]["EPE dynamic foreground (m)"]) == {"zero_flow", "learned", "learned/zero",
                                                              "second_learned", "second_learned/zero"}
    md = ab.table_markdown(agg)
    assert "second_learned - second_baseline" in md and "second_learned/zero" in md
