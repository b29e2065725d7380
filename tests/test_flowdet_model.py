"""flowdet network: shapes and dtypes, the ops it is built from, targets/decoding round trip."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from nusc_flowgt.constants import DETECTION_CLASSES
from nusc_flowgt.geometry import quat_to_rotmat as np_quat_to_rotmat

from _gt_samples import make_synthetic_sample
from flowdet.config import apply_overrides, tiny_config
from flowdet.data import collate
from flowdet.geometry import quat_to_rotmat
from flowdet.model import FlowDet
from flowdet.model.center_head import build_center_targets, circle_nms, decode_detections, gaussian_radius
from flowdet.model.object_head import make_local_groups
from flowdet.model.ops import segment_max, segment_mean
from flowdet.model.pillars import BEVGrid, PillarFeatureNet
from flowdet.model.point_head import bilinear_sample


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():  # type: ignore[no-untyped-def]
    """Tiny models gain nothing from intra-op threads, and on a shared machine they only wait."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def batch():  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(3)
    return collate([make_synthetic_sample(rng, token="s0"),
                    make_synthetic_sample(rng, token="s1", num_objects=3, num_vanished=1, num_sweeps=6)])


def test_forward_shapes_train_mode(batch) -> None:  # type: ignore[no-untyped-def]
    cfg = tiny_config()
    torch.manual_seed(0)
    model = FlowDet(cfg).train()
    out = model(batch)
    in_range = ((batch.points[:, :2].abs() < 25.6).all(1) & (batch.points[:, 2] >= -5)
                & (batch.points[:, 2] < 3))
    assert torch.equal(out.point_rows, torch.nonzero(in_range).squeeze(1))
    pk = out.point_rows.shape[0]
    h = w = 128 // cfg.model.out_stride
    assert len(out.heads) == 1
    hm, box = out.heads[0]
    assert hm.shape == (2, 10, h, w) and box.shape == (2, 10, h, w)
    assert hm.dtype == torch.float32 and box.dtype == torch.float32
    assert out.seg_logits.shape == (pk, 3) and out.offset.shape == (pk, 3) and out.flow.shape == (pk, 3)
    assert out.dynamic.dtype == torch.bool and out.dynamic.shape == (pk,)
    assert out.fusion_weights.shape == (2, 2, h, w)
    assert torch.allclose(out.fusion_weights.sum(1), torch.ones(2, h, w))
    # flow is the offset where predicted dynamic, else 0
    assert torch.equal(out.flow[~out.dynamic], torch.zeros_like(out.flow[~out.dynamic]))
    assert torch.equal(out.flow[out.dynamic], out.offset[out.dynamic])
    obj = out.objects
    assert obj is not None
    g = obj.groups.num_groups
    # one group per (dynamic annotated instance, sweep) that has points
    rows = out.point_rows
    inst, sweep = batch.instance[rows], batch.sweep_index[rows]
    usable = (inst >= 0) & batch.flow_valid[rows]
    usable &= batch.inst_dynamic[inst.clamp_min(0)] & batch.motion_valid[inst.clamp_min(0), sweep]
    expected = set(zip(inst[usable].tolist(), sweep[usable].tolist()))
    assert g == len(expected) > 0
    assert set(zip(obj.groups.group_instance.tolist(), obj.groups.group_sweep.tolist())) == expected
    assert obj.translation.shape == (g, 3) and obj.quat.shape == (g, 4) and obj.rotation.shape == (g, 3, 3)
    assert torch.allclose(obj.quat.norm(dim=1), torch.ones(g), atol=1e-6)


def test_object_head_absent_in_eval_mode(batch) -> None:  # type: ignore[no-untyped-def]
    model = FlowDet(tiny_config()).eval()
    with torch.no_grad():
        out = model(batch)
    assert out.objects is None
    assert out.seg_logits is not None and out.fusion_weights is not None
    dets = model.detect(out)
    assert len(dets) == 2
    for d in dets:
        assert d.boxes.shape[1] == 7 and d.boxes.dtype == np.float32
        assert d.labels.dtype == np.int64 and np.all((d.labels >= 0) & (d.labels < 10))
        assert np.all(np.diff(d.scores) <= 0) and len(d.scores) <= 500


def test_no_corrector_baseline(batch) -> None:  # type: ignore[no-untyped-def]
    cfg = apply_overrides(tiny_config(), ["model.corrector=false"])
    model = FlowDet(cfg).train()
    assert not hasattr(model, "point_head") and not hasattr(model, "object_head")
    out = model(batch)
    assert out.seg_logits is None and out.objects is None and out.fusion_weights is None
    assert out.heads[0][0].shape == (2, 10, 64, 64)
    assert torch.equal(out.full_flow(batch.points.shape[0]), torch.zeros_like(batch.points[:, :3]))


def test_segment_ops_match_a_loop() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(50, 4, generator=g)
    seg = torch.randint(0, 7, (50,), generator=g)
    seg[seg == 5] = 6  # segment 5 empty
    mx, mean = segment_max(x, seg, 8), segment_mean(x, seg, 8)
    for s in range(8):
        rows = x[seg == s]
        if len(rows):
            assert torch.equal(mx[s], rows.max(0).values)
            assert torch.allclose(mean[s], rows.mean(0), atol=1e-6)
        else:
            assert torch.equal(mx[s], torch.zeros(4)) and torch.equal(mean[s], torch.zeros(4))


def test_bilinear_sample_reproduces_a_linear_image() -> None:
    # f(u, v) = 2 u - 3 v + 1 at cell centres; bilinear interpolation of a linear function is exact
    h, w = 5, 6
    vv, uu = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    img = torch.stack([2 * uu - 3 * vv + 1, uu * 0 + 7])[None].repeat(2, 1, 1, 1)
    img[1] *= 10
    u = torch.tensor([0.0, 1.25, 4.5, 3.9, 2.0])
    v = torch.tensor([0.0, 2.75, 0.5, 3.1, 4.0])
    b = torch.tensor([0, 0, 1, 1, 0])
    out = bilinear_sample(img, b, u, v)
    expected0 = (2 * u - 3 * v + 1) * torch.where(b == 1, 10.0, 1.0)
    assert torch.allclose(out[:, 0], expected0, atol=1e-5)
    assert torch.allclose(out[:, 1], torch.where(b == 1, 70.0, 7.0))
    # outside the image: the border value
    out = bilinear_sample(img, torch.tensor([0]), torch.tensor([-3.0]), torch.tensor([1.0]))
    assert torch.allclose(out[0, 0], torch.tensor(1.0 - 3.0))


def test_pillar_scatter_places_features_at_the_right_cell() -> None:
    grid = BEVGrid(-4.0, -4.0, -5.0, 4.0, 4.0, 3.0, 1.0, 1.0, 8, 8)
    pfn = PillarFeatureNet(grid, 4).eval()
    pts = torch.tensor([[-3.5, 2.2, 0.0, 1.0, 0.0], [1.1, -0.4, 0.0, 1.0, 0.0], [1.9, -0.9, 0.5, 2.0, 0.1]])
    canvas = pfn(pts, torch.tensor([0, 1, 1]), 2)
    assert canvas.shape == (2, 4, 8, 8)
    nonzero = {(int(b), int(y), int(x)) for b, y, x in torch.nonzero(canvas.abs().sum(1) > 0)}
    # point 0: ix = floor(0.5) = 0, iy = floor(6.2) = 6; points 1, 2 share ix = 5, iy = 3
    assert nonzero <= {(0, 6, 0), (1, 3, 5)}
    assert canvas[:, :, [6, 3], [0, 5]].abs().sum() > 0


def test_local_groups_by_instance_and_sweep() -> None:
    inst = torch.tensor([3, 3, 3, -1, 5, 5, 3])
    sweep = torch.tensor([0, 0, 2, 0, 1, 1, 2])
    usable = torch.tensor([True, True, True, True, True, False, True])
    g = make_local_groups(inst, sweep, usable, num_sweeps=4)
    assert g.point_rows.tolist() == [0, 1, 2, 4, 6]
    pairs = list(zip(g.group_instance.tolist(), g.group_sweep.tolist()))
    assert pairs == [(3, 0), (3, 2), (5, 1)]
    assert g.group.tolist() == [0, 0, 1, 2, 1]


def test_torch_quat_to_rotmat_matches_numpy() -> None:
    q = np.random.default_rng(0).normal(size=(20, 4))
    assert np.allclose(quat_to_rotmat(torch.from_numpy(q)).numpy(), np_quat_to_rotmat(q), atol=1e-12)


def test_gaussian_radius_known_value() -> None:
    # 10 x 10 cells, min IoU 0.1: the three CenterNet cases give 14.26, 26.32 and sqrt(40) - 2
    r = gaussian_radius(torch.tensor([10.0]), torch.tensor([10.0]), 0.1)
    assert r.item() == pytest.approx(np.sqrt(40.0) - 2, rel=1e-6)


def test_targets_decode_round_trip() -> None:
    """Head outputs equal to the targets decode back to the GT boxes (in W)."""
    grid = BEVGrid(-25.6, -25.6, -5.0, 25.6, 25.6, 3.0, 0.8, 0.8, 64, 64)
    boxes = torch.tensor([[3.3, -7.1, -0.9, 1.9, 4.6, 1.7, 0.4], [-12.0, 10.5, -0.8, 0.7, 0.7, 1.8, -2.0],
                          [20.1, 20.2, -1.0, 2.5, 7.0, 2.9, 3.0], [40.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    vel = torch.tensor([[1.0, 2.0, 0.0], [float("nan")] * 3, [-3.0, 0.5, 0.0], [0.0, 0.0, 0.0]])
    cls = torch.tensor([DETECTION_CLASSES.index(c) for c in ("car", "pedestrian", "truck", "car")])
    batch = torch.tensor([0, 1, 1, 0])
    valid = torch.tensor([True, True, True, True])
    groups = [[0, 1], [8]]  # car+truck, pedestrian
    tg = build_center_targets(boxes, vel, cls, batch, valid, grid, groups, 2, 0.1, 2)
    assert tg[0].heatmap.shape == (2, 2, 64, 64) and tg[1].heatmap.shape == (2, 1, 64, 64)
    assert tg[0].index.shape == (2,) and tg[1].index.shape == (1,)   # the 4th box lies outside the grid
    assert int((tg[0].heatmap == 1).sum()) == 2 and float(tg[0].heatmap.max()) == 1.0
    assert torch.equal(tg[1].weight[0, 8:], torch.zeros(2)) and torch.equal(tg[0].weight, torch.ones(2, 10))
    preds = []
    for t in tg:
        hm = torch.logit(t.heatmap.clamp(1e-6, 1 - 1e-6))
        bx = torch.zeros(2, 10, 64, 64)
        flat = bx.permute(0, 2, 3, 1).reshape(-1, 10)
        flat[t.index] = t.box
        preds.append((hm, flat.view(2, 64, 64, 10).permute(0, 3, 1, 2)))
    dets = decode_detections(preds, grid, groups, topk=50, score_threshold=0.99, nms_radius=[1.0, 0.5],
                             max_per_group=83, max_detections=500)
    assert [len(d.scores) for d in dets] == [1, 2]
    by_label = [{int(lbl): (bb, vv) for bb, lbl, vv in zip(d.boxes, d.labels, d.velocity)} for d in dets]
    for i, sample in ((0, 0), (1, 1), (2, 1)):
        b, v = by_label[sample][int(cls[i])]
        assert np.allclose(b, boxes[i].numpy(), atol=1e-4)
        if i != 1:  # box 1 has an unknown velocity (its target weight is 0)
            assert np.allclose(v, vel[i, :2].numpy(), atol=1e-6)


def test_circle_nms_greedy() -> None:
    centers = np.array([[0.0, 0.0], [0.5, 0.0], [1.2, 0.0], [5.0, 5.0]])
    scores = np.array([0.5, 0.9, 0.3, 0.1])
    # 0.9 at x=0.5 suppresses x=0 (0.5 m) and x=1.2 (0.7 m) with radius 1; (5, 5) survives
    assert circle_nms(centers, scores, 1.0).tolist() == [1, 3]
    # radius 0.6: 0.9 suppresses 0.5 only; 1.2 is 0.7 away and stays
    assert circle_nms(centers, scores, 0.6).tolist() == [1, 2, 3]


def test_fused_computations_equal_the_plain_definitions(batch) -> None:  # type: ignore[no-untyped-def]
    """Eval-mode BN folding, the first-layer-before-sampling trick and the split fusion conv
    compute exactly the plain formulas of the docstrings."""
    torch.manual_seed(1)
    model = FlowDet(tiny_config())
    for mod in model.modules():   # non-trivial running statistics
        if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.2, 0.2)
    model.eval()
    ph, rect = model.point_head, model.rectifier
    with torch.no_grad():
        rows = torch.nonzero(model.grid.in_range(batch.points[:, :3])).squeeze(1)
        pts, bidx = batch.points[rows], batch.point_batch[rows]
        i0 = model.backbone(model.pfn(pts, bidx, 2))
        out = ph(i0, pts, bidx)
        f, seg, off = out.features, out.seg_logits, out.offset
        # plain: sample the reduced image, then Linear(cat) -> BN -> ReLU -> Linear -> BN -> ReLU;
        # the point part reads the scaled time lag and the position in the cell; o = lag * 10 m/s * v
        u, v = ph.grid.continuous(pts[:, :2])
        sampled = bilinear_sample(ph.reduce(i0), bidx, u, v)
        own = torch.cat([pts[:, 4:5] / 0.25, torch.stack([u - torch.round(u), v - torch.round(v)], 1)], 1)
        w1 = torch.cat([ph.bev_linear.weight[:, :, 0, 0], ph.point_linear.weight], 1)
        h = torch.relu(ph.norm1(torch.cat([sampled, own], 1) @ w1.t()))
        f_plain = torch.relu(ph.layer2.norm(ph.layer2.linear(h)))
        assert torch.allclose(f, f_plain, atol=1e-4, rtol=1e-4)
        assert torch.allclose(off, ph.out(f_plain)[:, 3:] * pts[:, 4:5] * 10.0, atol=1e-4, rtol=1e-4)
        # plain fusion: softmax(convs(cat(I0, I1))), w0 I0 + w1 I1
        dyn = seg.argmax(1) == 2
        corrected = pts[:, :3] + off
        mean_img = rect.mean_image(f, corrected, bidx, dyn, 2)
        fused, w = rect(i0, mean_img)
        i1 = rect.rectified_image(f, corrected, bidx, dyn, 2)
        w_plain = torch.softmax(rect.weight_convs(torch.cat([i0, i1], 1)), 1)
        assert torch.allclose(w, w_plain, atol=1e-5)
        assert torch.allclose(fused, w_plain[:, :1] * i0 + w_plain[:, 1:] * i1, atol=1e-5)
        # I1 is the mean of the scattered points' features per cell of p + o
        cell = rect.grid.flat_index(bidx[dyn], corrected[dyn, :2])
        inside = ((corrected[dyn, :2].abs() < 25.6).all(1))
        k = int(cell[inside][0])
        members = f[dyn][inside][cell[inside] == k]
        b_, y_, x_ = k // (64 * 64), (k // 64) % 64, k % 64
        assert torch.allclose(mean_img[b_, :, y_, x_], members.mean(0), atol=1e-5)
        # the fused PFN layer in eval mode equals Linear -> BN -> ReLU
        x = torch.randn(7, 10)
        lay = model.pfn.layer
        assert torch.allclose(lay(x), torch.relu(lay.norm(lay.linear(x))), atol=1e-5)
