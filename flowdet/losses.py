"""Losses, as the paper states them: ``L = L_objects + L_points + L_RPN``.

* ``L_objects`` (Object Head, per local group ``L``, averaged over groups): smooth-L1 between the
  predicted and GT centroid-relative translations, the Frobenius norm ``||Rot(q) - R*||_F``, and a
  reconstruction term: smooth-L1 between the group's points moved by the predicted transform and
  by the GT one (``T p`` vs ``R* p``), averaged over the group's points.
* ``L_points``: weighted cross-entropy + Lovasz-Softmax on the 3 segment classes (flow-valid
  points; a random subset of ``loss.seg_points`` of them per batch, which estimates both terms at a
  fraction of the cost of sorting every point); offset smooth-L1 over GT-dynamic points (``p + o`` vs ``R* p``, i.e. ``o`` vs the GT
  flow) and, weighted by ``loss.w_offset_static``, over GT-static foreground points (GT flow about 0:
  a static object the Point Head takes for a moving one is then not moved far); consistency smooth-L1 between ``p + o`` and ``T p`` over the Object Head's points. Its
  weight ramps in over ``loss.consistency_ramp`` (fractions of training; :attr:`FlowDetLoss.progress`)
  and, with ``loss.consistency_detach_object``, ``T p`` is a fixed target: the Object Head learns
  from its own GT terms and guides the Point Head, and the two cannot agree on the identity
  (the zero-initialised Object Head's start) to lower the consistency term.
* ``L_RPN``: CenterPoint's focal heatmap loss (normalised by the number of objects) and weighted
  L1 box regression at object centres.

Smooth-L1 terms sum over x, y, z and average over points (or groups).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from nusc_flowgt.constants import Segment

from flowdet.config import FlowDetConfig
from flowdet.data import Batch
from flowdet.model.center_head import build_center_targets
from flowdet.model.flowdet import FlowDet, FlowDetOutput


def smooth_l1(pred: Tensor, target: Tensor, beta: float) -> Tensor:
    """Elementwise smooth-L1: ``0.5 d^2 / beta`` for ``|d| < beta``, else ``|d| - 0.5 beta``."""
    return F.smooth_l1_loss(pred, target, reduction="none", beta=beta)


def rotation_frobenius(r_pred: Tensor, r_gt: Tensor) -> Tensor:
    """``(G,)`` Frobenius norms ``||r_pred - r_gt||_F`` of ``(G, 3, 3)`` matrices.

    For rotations differing by an angle ``a`` this is ``2 sqrt(2) |sin(a / 2)|``.
    """
    return torch.sqrt(((r_pred - r_gt) ** 2).sum(dim=(-2, -1)) + 1e-12)


def lovasz_grad(gt_sorted: Tensor) -> Tensor:
    """Gradient of the Lovasz extension of the Jaccard loss for ``(P,)`` 0/1 labels sorted by error."""
    gts = gt_sorted.sum()
    intersection = gts - gt_sorted.cumsum(0)
    union = gts + (1.0 - gt_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    if gt_sorted.numel() > 1:
        jaccard = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])
    return jaccard


def lovasz_softmax(probs: Tensor, labels: Tensor) -> Tensor:
    """Lovasz-Softmax (Berman et al., CVPR 2018), averaged over the classes present in ``labels``.

    Args:
        probs: ``(P, C)`` class probabilities.
        labels: ``(P,)`` int64 in ``[0, C)``.
    """
    losses = []
    for c in range(probs.shape[1]):
        fg = (labels == c).to(probs.dtype)
        if fg.sum() == 0:
            continue
        errors = (fg - probs[:, c]).abs()
        errors_sorted, perm = torch.sort(errors, descending=True)
        losses.append(torch.dot(errors_sorted, lovasz_grad(fg[perm])))
    if not losses:
        return probs.sum() * 0.0
    return torch.stack(losses).mean()


def focal_heatmap_loss(logits: Tensor, target: Tensor, alpha: float = 2.0, beta: float = 4.0) -> Tensor:
    """CenterNet focal loss, summed and divided by the number of positives (cells with target 1).

    ``-(1 - p)^alpha log p`` at positives, ``-(1 - y)^beta p^alpha log(1 - p)`` elsewhere,
    with ``p = sigmoid(logits)`` clamped to ``[1e-4, 1 - 1e-4]``.
    """
    p = torch.sigmoid(logits.float()).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    pos_loss = -(torch.log(p) * (1 - p) ** alpha * pos).sum()
    neg_loss = -(torch.log(1 - p) * p ** alpha * (1 - target) ** beta * (1 - pos)).sum()
    return (pos_loss + neg_loss) / pos.sum().clamp_min(1.0)


def box_regression_loss(box_map: Tensor, index: Tensor, target: Tensor, weight: Tensor,
                        code_weights: Tensor) -> Tensor:
    """Weighted L1 at centre cells: ``sum |pred - target| * weight * code_weights / max(T, 1)``.

    Args:
        box_map: ``(B, 10, H, W)``; index: ``(T,)`` flat ``b * H * W + cell``; target, weight: ``(T, 10)``.
    """
    b, c, h, w = box_map.shape
    pred = box_map.permute(0, 2, 3, 1).reshape(b * h * w, c)[index]
    err = (pred - target).abs() * weight * code_weights
    return err.sum() / max(int(index.shape[0]), 1)


class FlowDetLoss:
    """The training objective for a :class:`FlowDet` model."""

    def __init__(self, cfg: FlowDetConfig) -> None:
        self.cfg = cfg
        self.lc = cfg.loss
        #: fraction of training done, in [0, 1] (the training loop sets it each step); None = trained.
        self.progress: float | None = None

    def consistency_weight(self) -> float:
        """``w_consistency`` times the ramp ``loss.consistency_ramp`` at :attr:`progress`."""
        lo, hi = self.lc.consistency_ramp
        if self.progress is None or self.progress >= hi:
            return self.lc.w_consistency
        if self.progress < lo:
            return 0.0
        return self.lc.w_consistency * (self.progress - lo) / (hi - lo)

    def __call__(self, model: FlowDet, out: FlowDetOutput, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        """Total loss and its terms (floats, for logging)."""
        lc = self.lc
        terms: dict[str, Tensor] = {}
        terms.update(self.rpn_terms(model, out, batch))
        if out.seg_logits is not None:
            terms.update(self.point_terms(out, batch))
        if out.objects is not None:
            terms.update(self.object_terms(out, batch))
        weights = {"heatmap": lc.w_heatmap, "box": lc.w_box, "seg_ce": lc.w_seg_ce, "lovasz": lc.w_lovasz,
                   "offset": lc.w_offset, "offset_static": lc.w_offset_static, "consistency": self.consistency_weight(),
                   "obj_translation": lc.w_obj_translation, "obj_rotation": lc.w_obj_rotation,
                   "obj_reconstruction": lc.w_obj_reconstruction}
        total = sum(weights[k] * v for k, v in terms.items())
        assert isinstance(total, Tensor)
        logs = {k: float(v.detach()) for k, v in terms.items()}
        logs["total"] = float(total.detach())
        return total, logs

    def rpn_terms(self, model: FlowDet, out: FlowDetOutput, batch: Batch) -> dict[str, Tensor]:
        """Focal heatmap loss and box L1, summed over class groups."""
        m = self.cfg.model
        targets = build_center_targets(batch.boxes, batch.velocity, batch.inst_class, batch.inst_batch,
                                       batch.inst_annotated, model.bev_grid, model.class_groups,
                                       batch.batch_size, m.gaussian_overlap, m.min_gaussian_radius)
        cw = torch.tensor(self.lc.code_weights, device=batch.points.device)
        hm_loss = sum(focal_heatmap_loss(hm, t.heatmap, self.lc.focal_alpha, self.lc.focal_beta)
                      for (hm, _), t in zip(out.heads, targets))
        box_loss = sum(box_regression_loss(bx, t.index, t.box, t.weight, cw)
                       for (_, bx), t in zip(out.heads, targets))
        return {"heatmap": hm_loss, "box": box_loss}  # type: ignore[dict-item]

    def point_terms(self, out: FlowDetOutput, batch: Batch) -> dict[str, Tensor]:
        """Segmentation (CE + Lovasz), offset and consistency terms."""
        assert out.seg_logits is not None and out.offset is not None
        rows = out.point_rows
        seg_all = batch.segment[rows]
        valid_rows = torch.nonzero(batch.flow_valid[rows], as_tuple=False).squeeze(1)
        seg_t = seg_all[valid_rows]
        dyn = valid_rows[seg_t == int(Segment.DYNAMIC_FG)]
        static = valid_rows[seg_t == int(Segment.STATIC_FG)] if self.lc.w_offset_static > 0 else None
        n_seg = self.lc.seg_points
        if 0 < n_seg < seg_t.numel():   # a random subset (torch's global generator) estimates both terms
            keep = torch.randperm(seg_t.numel(), device=seg_t.device)[:n_seg]
            valid_rows, seg_t = valid_rows[keep], seg_t[keep]
        logits = out.seg_logits[valid_rows]
        w = torch.tensor(self.lc.seg_class_weights, device=logits.device, dtype=logits.dtype)
        ce = F.cross_entropy(logits, seg_t, weight=w) if seg_t.numel() else logits.sum() * 0.0
        lov = lovasz_softmax(torch.softmax(logits, dim=1), seg_t)
        terms = {"seg_ce": ce, "lovasz": lov, "offset": self._offset_term(out, batch, dyn)}
        if static is not None:
            terms["offset_static"] = self._offset_term(out, batch, static)
        beta = self.lc.smooth_l1_beta
        if out.objects is not None:
            obj = out.objects
            g = obj.groups
            xyz = batch.points[rows[g.point_rows], :3]
            moved = obj.apply(xyz, g.group)
            if self.lc.consistency_detach_object:
                moved = moved.detach()
            corrected = xyz + out.offset[g.point_rows]
            terms["consistency"] = (smooth_l1(corrected, moved, beta).sum(1).mean() if g.point_rows.numel()
                                    else out.offset.sum() * 0.0)
        return terms

    def _offset_term(self, out: FlowDetOutput, batch: Batch, sel: Tensor) -> Tensor:
        """Mean over the in-range points ``sel`` (indices into ``out.point_rows``) of
        sum_xyz smooth-L1(o, GT flow); 0 (with a gradient path) when ``sel`` is empty."""
        assert out.offset is not None
        if not sel.numel():
            return out.offset.sum() * 0.0
        return smooth_l1(out.offset[sel], batch.flow[out.point_rows[sel]], self.lc.smooth_l1_beta).sum(1).mean()

    def object_terms(self, out: FlowDetOutput, batch: Batch) -> dict[str, Tensor]:
        """Object Head: translation, rotation (Frobenius) and reconstruction, averaged over local groups."""
        obj = out.objects
        assert obj is not None
        g = obj.groups
        if g.num_groups == 0:
            zero = obj.translation.sum() * 0.0
            return {"obj_translation": zero, "obj_rotation": zero, "obj_reconstruction": zero}
        beta = self.lc.smooth_l1_beta
        gt = batch.motions[g.group_instance, g.group_sweep]                        # (G, 4, 4)
        r_gt, t_gt = gt[:, :3, :3], gt[:, :3, 3]
        c = obj.centroid
        t_target = torch.einsum("gij,gj->gi", r_gt, c) + t_gt - c
        trans = smooth_l1(obj.translation, t_target, beta).sum(1).mean()
        rot = rotation_frobenius(obj.rotation, r_gt).mean()
        xyz = batch.points[out.point_rows[g.point_rows], :3]
        pred_p = obj.apply(xyz, g.group)
        gt_p = torch.einsum("pij,pj->pi", r_gt[g.group], xyz) + t_gt[g.group]
        per_point = smooth_l1(pred_p, gt_p, beta).sum(1)
        per_group = torch.zeros(g.num_groups, dtype=per_point.dtype, device=per_point.device)
        per_group = per_group.index_add(0, g.group, per_point)
        cnt = torch.zeros_like(per_group).index_add_(0, g.group, torch.ones_like(per_point))
        recon = (per_group / cnt.clamp_min(1.0)).mean()
        return {"obj_translation": trans, "obj_rotation": rot, "obj_reconstruction": recon}
