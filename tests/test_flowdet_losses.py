"""flowdet losses against hand-computed values."""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch

from _gt_samples import make_synthetic_sample
from flowdet.config import FlowDetConfig, tiny_config
from flowdet.data import collate
from flowdet.geometry import quat_to_rotmat
from flowdet.losses import (FlowDetLoss, box_regression_loss, focal_heatmap_loss, lovasz_softmax,
                            rotation_frobenius, smooth_l1)
from flowdet.model import FlowDet
from flowdet.model.object_head import LocalGroups, ObjectPrediction


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def rot_z(a: float) -> torch.Tensor:
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_smooth_l1_values() -> None:
    d = torch.tensor([0.05, -0.05, 1.0, -2.0, 0.0])
    got = smooth_l1(d, torch.zeros(5), beta=0.1)
    assert torch.allclose(got, torch.tensor([0.0125, 0.0125, 0.95, 1.95, 0.0]))


@pytest.mark.parametrize("angle", [0.0, 0.3, math.pi / 2, math.pi])
def test_frobenius_of_known_rotations(angle: float) -> None:
    # ||Rz(a) - I||_F^2 = 2 (cos a - 1)^2 + 2 sin^2 a = 8 sin^2(a / 2)
    got = rotation_frobenius(rot_z(angle)[None], torch.eye(3, dtype=torch.float64)[None])
    assert got.item() == pytest.approx(2 * math.sqrt(2) * abs(math.sin(angle / 2)), abs=1e-6)


def test_frobenius_between_two_rotations_depends_on_relative_angle() -> None:
    r1, r2 = rot_z(0.2) @ torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64), rot_z(0.7)
    r2 = r2 @ torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64)
    # r2 = Rz(0.5) r1 -> distance 2 sqrt(2) sin(0.25)
    assert rotation_frobenius(r1[None], r2[None]).item() == pytest.approx(2 * math.sqrt(2) * math.sin(0.25))


def test_lovasz_softmax_tiny_case_by_hand() -> None:
    # labels (0, 1, 1), p(class 1) = (0.2, 0.9, 0.4).
    # class 0: errors (0.2, 0.1, 0.6) sorted -> fg (0, 1, 0); Jaccard steps (0.5, 0.5, 0) -> 0.4
    # class 1: errors (0.2, 0.1, 0.6) sorted -> fg (1, 0, 1); steps (1/2, 1/6, 1/3) -> 0.3 + 0.2/6 + 0.1/3
    p1 = torch.tensor([0.2, 0.9, 0.4])
    probs = torch.stack([1 - p1, p1], 1)
    got = lovasz_softmax(probs, torch.tensor([0, 1, 1]))
    assert got.item() == pytest.approx((0.4 + 0.3 + 0.2 / 6 + 0.1 / 3) / 2, abs=1e-6)


def test_lovasz_softmax_equals_jaccard_loss_on_hard_predictions() -> None:
    # labels (0, 0, 1, 1), predicted (0, 1, 1, 1): IoU class 0 = 1/2, class 1 = 2/3
    probs = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [0.0, 1.0]])
    got = lovasz_softmax(probs, torch.tensor([0, 0, 1, 1]))
    assert got.item() == pytest.approx(((1 - 1 / 2) + (1 - 2 / 3)) / 2)
    # classes absent from the labels are not averaged in
    probs3 = torch.cat([probs, torch.zeros(4, 1)], 1)
    assert lovasz_softmax(probs3, torch.tensor([0, 0, 1, 1])).item() == pytest.approx(got.item())


def test_focal_heatmap_loss_by_hand() -> None:
    # one positive at p = 0.5: 0.25 ln 2; one negative with y = 0.5 at p = 0.5: 0.5^4 0.5^2 ln 2
    logits = torch.zeros(1, 1, 1, 2)
    target = torch.tensor([[[[1.0, 0.5]]]])
    expected = (0.25 + 0.0625 * 0.25) * math.log(2)
    assert focal_heatmap_loss(logits, target).item() == pytest.approx(expected, rel=1e-5)
    # no positives: normalised by 1; a confident right answer costs (almost) nothing
    assert focal_heatmap_loss(torch.full((1, 1, 1, 1), -20.0), torch.zeros(1, 1, 1, 1)).item() < 1e-7


def test_box_regression_loss_by_hand() -> None:
    box = torch.zeros(1, 10, 2, 2)
    box[0, :, 1, 0] = 1.0                                   # cell index 2
    target = torch.zeros(1, 10)
    weight = torch.ones(1, 10)
    weight[0, 8:] = 0.0
    cw = torch.tensor([1.0] * 8 + [0.2, 0.2])
    assert box_regression_loss(box, torch.tensor([2]), target, weight, cw).item() == pytest.approx(8.0)
    weight[0, 8:] = 1.0
    assert box_regression_loss(box, torch.tensor([2]), target, weight, cw).item() == pytest.approx(8.4)


def _object_prediction(centroid: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor,
                       groups: LocalGroups) -> ObjectPrediction:
    from nusc_flowgt.geometry import rotmat_to_quat

    q = torch.from_numpy(rotmat_to_quat(rot.numpy())).float()
    return ObjectPrediction(groups=groups, translation=trans, quat=q, rotation=quat_to_rotmat(q), centroid=centroid)


def test_object_terms_zero_for_the_gt_transform_and_frobenius_for_a_wrong_rotation() -> None:
    rng = np.random.default_rng(0)
    s = make_synthetic_sample(rng, num_objects=2, static_fraction=0.0, num_background=10, points_per_sweep=5)
    batch = collate([s])
    cfg = tiny_config()
    crit = FlowDetLoss(cfg)
    rows = torch.arange(batch.points.shape[0])
    groups = LocalGroups(point_rows=rows[batch.instance >= 0], group=torch.zeros(0, dtype=torch.long),
                         group_instance=torch.tensor([0, 1]), group_sweep=torch.tensor([3, 7]))
    sel = ((batch.instance == 0) & (batch.sweep_index == 3)) | ((batch.instance == 1) & (batch.sweep_index == 7))
    groups.point_rows = torch.nonzero(sel).squeeze(1)
    groups.group = (batch.instance[groups.point_rows] == 1).long()
    xyz = batch.points[groups.point_rows, :3]
    centroid = torch.stack([xyz[groups.group == g].mean(0) for g in range(2)])
    gt = batch.motions[groups.group_instance, groups.group_sweep]
    r_gt, t_gt = gt[:, :3, :3], gt[:, :3, 3]
    t_target = torch.einsum("gij,gj->gi", r_gt, centroid) + t_gt - centroid

    class Out:  # the fields object_terms reads
        point_rows = rows
        objects = _object_prediction(centroid, r_gt, t_target, groups)

    terms = crit.object_terms(Out(), batch)  # type: ignore[arg-type]
    assert all(v.item() == pytest.approx(0.0, abs=2e-4) for v in terms.values())
    # predicted rotation off by 0.1 rad about z (about the centroid), translation right
    wrong = torch.einsum("ij,gjk->gik", rot_z(0.1).float(), r_gt)
    Out.objects = _object_prediction(centroid, wrong, t_target, groups)
    terms = crit.object_terms(Out(), batch)  # type: ignore[arg-type]
    assert terms["obj_rotation"].item() == pytest.approx(2 * math.sqrt(2) * math.sin(0.05), rel=1e-3)
    assert terms["obj_translation"].item() == pytest.approx(0.0, abs=1e-4)
    assert terms["obj_reconstruction"].item() > 0


def _weighted_total(cfg: FlowDetConfig, logs: dict[str, float]) -> float:
    """The loss terms of ``logs`` weighted by hand (all but ``offset_static``; consistency at full weight)."""
    lc = cfg.loss
    return (lc.w_heatmap * logs["heatmap"] + lc.w_box * logs["box"] + lc.w_seg_ce * logs["seg_ce"]
            + lc.w_lovasz * logs["lovasz"] + lc.w_offset * logs["offset"]
            + lc.w_consistency * logs["consistency"] + lc.w_obj_translation * logs["obj_translation"]
            + lc.w_obj_rotation * logs["obj_rotation"] + lc.w_obj_reconstruction * logs["obj_reconstruction"])


def _forward(seed: int) -> tuple[FlowDetConfig, FlowDet, Any, Any]:
    """The tiny config, a model in training mode, its output and the batch of two samples (``seed``)."""
    rng = np.random.default_rng(seed)
    batch = collate([make_synthetic_sample(rng, token="a"), make_synthetic_sample(rng, token="b")])
    cfg = tiny_config()
    model = FlowDet(cfg).train()
    return cfg, model, model(batch), batch


def _offset_by_hand(out: Any, batch: Any, segment: int, beta: float) -> float:
    """The offset term by hand: mean over the flow-valid points of ``segment`` of sum_xyz smooth-L1(o, flow)."""
    rows = out.point_rows
    sel = (batch.segment[rows] == segment) & batch.flow_valid[rows]
    assert sel.sum() > 0
    return smooth_l1(out.offset[sel], batch.flow[rows][sel], beta).sum(1).mean().item()


def test_total_loss_is_the_weighted_sum_and_backpropagates() -> None:
    cfg, model, out, batch = _forward(1)
    total, logs = FlowDetLoss(cfg)(model, out, batch)
    assert logs["total"] == pytest.approx(_weighted_total(cfg, logs), rel=1e-5)
    # offset term: mean over GT-dynamic points of sum_xyz smooth-L1(o, flow)
    assert logs["offset"] == pytest.approx(_offset_by_hand(out, batch, 2, cfg.loss.smooth_l1_beta), rel=1e-5)
    total.backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert model.object_head.out_mlp[-1].weight.grad.abs().sum() > 0
    assert model.rectifier.weight_convs[0].weight.grad.abs().sum() > 0


def test_offset_term_on_static_foreground_points_is_weighted_in_only_when_asked() -> None:
    cfg, model, out, batch = _forward(2)
    _, logs = FlowDetLoss(cfg)(model, out, batch)
    assert "offset_static" not in logs            # default: dynamic points only
    cfg.loss.w_offset_static = 2.5
    total, logs = FlowDetLoss(cfg)(model, out, batch)
    assert logs["offset_static"] == pytest.approx(_offset_by_hand(out, batch, 1, cfg.loss.smooth_l1_beta),
                                                  rel=1e-5)
    assert logs["total"] == pytest.approx(_weighted_total(cfg, logs) + 2.5 * logs["offset_static"], rel=1e-5)
    total.backward()
