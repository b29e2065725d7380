"""The scene-flow branch: it learns the flow, and each of its switches does what its docstring says.

Known answers: rebinning equals scattering the looked-up features, the consistency ramp and its
detached side, offsets zero at the keyframe, the GT / zero bounds, group capping.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from nusc_flowgt.errors import FlowGTError

from _gt_samples import make_synthetic_sample
from flowdet.config import apply_overrides, cpu_config, load_config, tiny_config
from flowdet.data import collate
from flowdet.losses import FlowDetLoss
from flowdet.model import FlowDet
from flowdet.model.object_head import make_local_groups
from flowdet.model.pillars import BEVGrid, POINT_SCALE, scale_points
from flowdet.model.rectify import BEVRectifier

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def sample():  # type: ignore[no-untyped-def]
    return make_synthetic_sample(np.random.default_rng(7), num_objects=5, num_background=3000,
                                 static_fraction=0.0, speed=(4.0, 8.0))


def _dynamic_epe(model: FlowDet, batch) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """Model and zero-flow EPE over the valid dynamic points of sweeps k > 0."""
    model.eval()
    with torch.no_grad():
        out = model(batch)
    rows = out.point_rows
    dyn = (batch.segment[rows] == 2) & batch.flow_valid[rows] & (batch.sweep_index[rows] > 0)
    gt = batch.flow[rows][dyn]
    return float((out.flow[dyn] - gt).norm(dim=1).mean()), float(gt.norm(dim=1).mean())


@pytest.mark.parametrize("point_head", ["point", "cell"])
def test_flow_branch_overfits_one_sample(sample, point_head: str) -> None:  # type: ignore[no-untyped-def]
    """The offset loss falls to <= 0.1x its start and the flow's EPE to <= 0.2x zero flow."""
    cfg = apply_overrides(tiny_config(), [f"model.point_head={point_head}", "data.augment=false"])
    batch = collate([sample])
    torch.manual_seed(0)
    model = FlowDet(cfg)
    crit = FlowDetLoss(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.01)
    steps = 150
    offsets = []
    for step in range(steps):
        model.train()
        crit.progress = step / steps
        loss, logs = crit(model, model(batch), batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        offsets.append(logs["offset"])
    start, end = offsets[0], float(np.mean(offsets[-5:]))
    assert end <= 0.1 * start, (start, end)
    epe, zero = _dynamic_epe(model, batch)
    assert zero > 0.5
    assert epe <= 0.2 * zero, (epe, zero)


def test_velocity_offsets_vanish_at_the_keyframe(sample) -> None:  # type: ignore[no-untyped-def]
    batch = collate([sample])
    torch.manual_seed(0)
    for name in ("tiny", "cpu"):
        model = FlowDet(load_config(name)).eval()
        with torch.no_grad():
            out = model(batch)
        key = batch.sweep_index[out.point_rows] == 0
        assert key.any() and (~key).any()
        assert torch.equal(out.offset[key], torch.zeros_like(out.offset[key]))
        assert out.offset[~key].abs().sum() > 0


def test_rebinned_image_equals_scattering_the_looked_up_features() -> None:
    g = BEVGrid(-4.0, -4.0, -5.0, 4.0, 4.0, 3.0, 1.0, 1.0, 8, 8)
    gen = torch.Generator().manual_seed(0)
    fmap = torch.randn(2, 5, 8, 8, generator=gen)
    xyz = torch.rand(300, 3, generator=gen) * 7.9 - 3.95
    batch = torch.randint(0, 2, (300,), generator=gen)
    moved = torch.rand(300, generator=gen) < 0.3
    use = torch.rand(300, generator=gen) < 0.9
    corrected = torch.where(moved[:, None], xyz + torch.randn(300, 3, generator=gen) * 2.0, xyz)
    rect = BEVRectifier(g, 4, 5, 3)
    got = rect.rebinned_mean_image(fmap, xyz, corrected, batch, moved, use)
    ix, iy = g.cell(xyz[:, :2])
    looked_up = fmap[batch, :, iy, ix]                                    # (P, 5) each point's own cell
    want = rect.mean_image(looked_up, corrected, batch, use, 2)
    assert torch.allclose(got, want, atol=1e-6)
    # a cell nobody lands in is 0; moved points outside the grid are dropped, not clamped
    assert (want.abs().sum(1) == 0).any()


def test_bilinear_splat_reaches_the_offsets() -> None:
    g = BEVGrid(-4.0, -4.0, -5.0, 4.0, 4.0, 3.0, 1.0, 1.0, 8, 8)
    rect = BEVRectifier(g, 4, 2, 3, splat="bilinear")
    feats = torch.tensor([[1.0, 2.0]])
    # at a cell centre (x = 0.5, y = -0.5 -> column 4, row 3) the splat is that cell alone
    centre = torch.tensor([[0.5, -0.5, 0.0]])
    img = rect.mean_image(feats, centre, torch.zeros(1, dtype=torch.long), torch.ones(1, dtype=torch.bool), 1)
    assert torch.allclose(img[0, :, 3, 4], feats[0]) and float(img.abs().sum()) == pytest.approx(3.0)
    # a quarter cell to the right: weights 0.75 / 0.25 to columns 4 / 5
    pos = torch.tensor([[0.75, -0.5, 0.0]], requires_grad=True)
    img = rect.mean_image(feats, pos, torch.zeros(1, dtype=torch.long), torch.ones(1, dtype=torch.bool), 1)
    assert torch.allclose(img[0, :, 3, 4], 0.75 * feats[0]) and torch.allclose(img[0, :, 3, 5], 0.25 * feats[0])
    img[0, 0, 3, 5].backward()
    assert pos.grad is not None and pos.grad[0, 0] == pytest.approx(1.0)    # d(u * f)/dx, f = 1, dx = 1


def test_consistency_ramp_and_detached_object_side(sample) -> None:  # type: ignore[no-untyped-def]
    cfg = apply_overrides(tiny_config(), ["loss.w_consistency=2.0", "loss.consistency_ramp=[0.2, 0.6]"])
    crit = FlowDetLoss(cfg)
    for progress, weight in ((0.0, 0.0), (0.2, 0.0), (0.4, 1.0), (0.6, 2.0), (1.0, 2.0), (None, 2.0)):
        crit.progress = progress
        assert crit.consistency_weight() == pytest.approx(weight)
    batch = collate([sample])
    torch.manual_seed(0)
    for detach in (True, False):
        model = FlowDet(apply_overrides(tiny_config(), [f"loss.consistency_detach_object={str(detach).lower()}"]))
        model.train()
        out = model(batch)
        terms = FlowDetLoss(model.cfg).point_terms(out, batch)
        model.zero_grad()
        terms["consistency"].backward()
        head_grad = sum(float(p.grad.abs().sum()) for p in model.object_head.parameters() if p.grad is not None)
        assert (head_grad == 0.0) == detach, (detach, head_grad)


def test_rectify_with_bounds(sample) -> None:  # type: ignore[no-untyped-def]
    batch = collate([sample])
    torch.manual_seed(0)
    flow = torch.randn(3, 3)
    rows = torch.tensor([0, 5, 9])
    for mode, want in (("pred", flow), ("zero", torch.zeros(3, 3)),
                       ("gt", batch.flow[rows] * batch.flow_valid[rows, None])):
        model = FlowDet(apply_overrides(tiny_config(), [f"model.rectify_with={mode}"]))
        assert torch.equal(model.rectify_offsets(flow, batch, rows), want)
    # with the GT flow, I1 differs from the zero bound's with the same weights
    images = {}
    for mode in ("gt", "zero"):
        torch.manual_seed(0)
        model = FlowDet(apply_overrides(tiny_config(), [f"model.rectify_with={mode}"])).eval()
        captured = {}
        model.rectifier.lift.register_forward_hook(lambda m, i, o: captured.__setitem__("I1", o))
        with torch.no_grad():
            model(batch)
        images[mode] = captured["I1"]
    assert not torch.allclose(images["gt"], images["zero"])


def test_groups_capped_per_instance_and_sweep() -> None:
    gen = torch.Generator().manual_seed(0)
    inst = torch.randint(-1, 4, (2000,), generator=gen)
    sweep = torch.randint(0, 3, (2000,), generator=gen)
    usable = torch.rand(2000, generator=gen) < 0.8
    full = make_local_groups(inst, sweep, usable, 3)
    torch.manual_seed(1)
    capped = make_local_groups(inst, sweep, usable, 3, max_per_group=20)
    assert torch.equal(capped.group_instance, full.group_instance) and torch.equal(capped.group_sweep, full.group_sweep)
    counts = torch.bincount(capped.group, minlength=capped.num_groups)
    full_counts = torch.bincount(full.group, minlength=full.num_groups)
    assert torch.equal(counts, full_counts.clamp_max(20))
    assert set(capped.point_rows.tolist()) <= set(full.point_rows.tolist())
    assert bool((capped.point_rows[1:] > capped.point_rows[:-1]).all())         # point order kept
    key = inst[capped.point_rows] * 3 + sweep[capped.point_rows]
    assert torch.equal(key, (capped.group_instance * 3 + capped.group_sweep)[capped.group])


def test_point_scale_brings_inputs_to_order_one() -> None:
    pts = torch.tensor([[50.0, -50.0, 2.0, 20.0, 0.25]])
    assert torch.allclose(scale_points(pts), torch.tensor([[1.0, -1.0, 1.0, 1.0, 1.0]]))
    assert len(POINT_SCALE) == 5


def test_cpu_config_and_bad_switches() -> None:
    cfg = cpu_config()
    assert len(cfg.model.class_groups) == 6 and cfg.model.point_head == "cell"
    with pytest.raises(FlowGTError, match="offset_param=velocity"):
        apply_overrides(cpu_config(), ["model.offset_param=direct"])
    with pytest.raises(FlowGTError, match="rectify_with"):
        apply_overrides(tiny_config(), ["model.rectify_with=magic"])
    with pytest.raises(FlowGTError, match="consistency_ramp"):
        apply_overrides(tiny_config(), ["loss.consistency_ramp=[0.8, 0.2]"])
