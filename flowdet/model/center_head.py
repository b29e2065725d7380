"""CenterPoint head: heatmaps per class group, box regression, targets, decoding, circle NMS.

Per class group (CenterPoint's "task") the head predicts a heatmap ``(B, n_g, H, W)`` (one
channel per class of the group) and a box map ``(B, 10, H, W)`` with, at an object's centre cell:
sub-cell centre offset (x, y, in cells), z (m), log w, log l, log h, sin yaw, cos yaw, vx, vy
(m/s, W). Targets: a Gaussian per keyframe box on its class channel (CenterNet radius from the
box footprint in cells, at least ``min_radius``; sigma = (2 r + 1) / 6; overlapping Gaussians
take the max), regression at the centre cell. Decoding: top-k peaks per group, score threshold,
circle NMS (greedy by score, a peak suppresses lower ones within ``radius`` metres in BEV).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from flowdet.model.pillars import BEVGrid

BOX_CODE_SIZE = 10


class CenterHead(nn.Module):
    """Shared 3x3 conv, then per group a heatmap branch and a box branch (two 3x3 convs each).

    Args:
        c_in: channels of the fused BEV image.
        channels: width of the head's convolutions.
        group_sizes: number of classes in each group.
    """

    def __init__(self, c_in: int, channels: int, group_sizes: list[int]) -> None:
        super().__init__()
        self.shared = nn.Sequential(nn.Conv2d(c_in, channels, 3, padding=1, bias=False),
                                    nn.BatchNorm2d(channels, eps=1e-3), nn.ReLU(inplace=True))

        def branch(c_out: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1, bias=False),
                                 nn.BatchNorm2d(channels, eps=1e-3), nn.ReLU(inplace=True),
                                 nn.Conv2d(channels, c_out, 3, padding=1))

        self.heatmaps = nn.ModuleList()
        self.boxes = nn.ModuleList()
        for n in group_sizes:
            hm = branch(n)
            nn.init.constant_(hm[-1].bias, -2.19)   # prior probability ~0.1 (CenterNet)
            self.heatmaps.append(hm)
            self.boxes.append(branch(BOX_CODE_SIZE))

    def forward(self, x: Tensor) -> list[tuple[Tensor, Tensor]]:
        """``(B, C, H, W)`` -> per group (heatmap logits ``(B, n_g, H, W)``, box map ``(B, 10, H, W)``)."""
        x = self.shared(x)
        return [(hm(x), bx(x)) for hm, bx in zip(self.heatmaps, self.boxes)]


def gaussian_radius(height: Tensor, width: Tensor, min_overlap: float) -> Tensor:
    """CenterNet's radius: the largest corner shift keeping IoU >= ``min_overlap`` (three cases, min).

    Args:
        height, width: ``(T,)`` box footprint in cells.
    """
    a1, b1 = 1.0, height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt(b1 ** 2 - 4 * a1 * c1)) / 2
    a2, b2 = 4.0, 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + torch.sqrt(b2 ** 2 - 4 * a2 * c2)) / 2
    a3, b3 = 4 * min_overlap, -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + torch.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


@dataclass
class GroupTargets:
    """Targets of one class group.

    Attributes:
        heatmap: ``(B, n_g, H, W)`` in ``[0, 1]``, exactly 1 at object centres.
        index: ``(T,)`` int64 flat centre cells ``b * H * W + iy * W + ix``.
        box: ``(T, 10)`` regression targets.
        weight: ``(T, 10)`` 1, or 0 where the target is unknown (velocity NaN).
    """

    heatmap: Tensor
    index: Tensor
    box: Tensor
    weight: Tensor


def build_center_targets(boxes: Tensor, velocity: Tensor, classes: Tensor, batch: Tensor, valid: Tensor,
                         grid: BEVGrid, groups: list[list[int]], batch_size: int, min_overlap: float,
                         min_radius: int) -> list[GroupTargets]:
    """CenterPoint targets on the head's grid.

    Args:
        boxes: ``(M, 7)`` keyframe boxes ``x, y, z, w, l, h, yaw`` in W.
        velocity: ``(M, 3)`` m/s in W (NaN unknown).
        classes: ``(M,)`` int64 class index (``DETECTION_CLASSES`` order; -1 for ``ignore`` instances,
            which get no target: no heatmap peak, no box regression).
        batch: ``(M,)`` int64 sample.
        valid: ``(M,)`` bool, annotated at the keyframe (a detection target where ``classes >= 0``).
        grid: the head's grid.
        groups: class indices of each group.
    """
    dev = boxes.device
    cu = (boxes[:, 0] - grid.x_min) / grid.dx
    cv = (boxes[:, 1] - grid.y_min) / grid.dy
    inside = (cu >= 0) & (cu < grid.nx) & (cv >= 0) & (cv < grid.ny)
    valid = valid & (classes >= 0)                                  # class ``ignore``: no target
    out = []
    h, w = grid.ny, grid.nx
    for cls_ids in groups:
        ids = torch.tensor(cls_ids, dtype=torch.long, device=dev)
        sel = valid & inside & (classes[:, None] == ids[None]).any(1)
        chan = (classes[sel][:, None] == ids[None]).long().argmax(1)
        b = batch[sel]
        u, v = cu[sel], cv[sel]
        iu, iv = torch.floor(u).long(), torch.floor(v).long()
        bx = boxes[sel]
        radius = gaussian_radius(bx[:, 4] / grid.dx, bx[:, 3] / grid.dy, min_overlap)
        radius = torch.clamp(torch.floor(radius), min=min_radius).long()
        heat = torch.zeros(batch_size * len(cls_ids) * h * w, device=dev)
        if sel.any():
            r_max = int(radius.max())
            d = torch.arange(-r_max, r_max + 1, device=dev)
            dy, dx = torch.meshgrid(d, d, indexing="ij")
            dx, dy = dx.reshape(-1)[None], dy.reshape(-1)[None]            # (1, Q)
            sigma = ((2 * radius + 1).float() / 6)[:, None]
            val = torch.exp(-(dx ** 2 + dy ** 2).float() / (2 * sigma ** 2))
            x, y = iu[:, None] + dx, iv[:, None] + dy
            keep = ((dx.abs() <= radius[:, None]) & (dy.abs() <= radius[:, None]) & (x >= 0) & (x < w)
                    & (y >= 0) & (y < h) & (val > torch.finfo(torch.float32).eps))
            flat = (((b * len(cls_ids) + chan)[:, None] * h + y) * w + x)[keep]
            heat.scatter_reduce_(0, flat, val[keep], reduce="amax", include_self=True)
        vel = velocity[sel, :2]
        box_t = torch.stack([u - iu, v - iv, bx[:, 2], torch.log(bx[:, 3]), torch.log(bx[:, 4]),
                             torch.log(bx[:, 5]), torch.sin(bx[:, 6]), torch.cos(bx[:, 6]),
                             vel[:, 0], vel[:, 1]], dim=1)
        weight = torch.ones_like(box_t)
        weight[:, 8:] = torch.isfinite(vel).all(1, keepdim=True).float()
        box_t = torch.nan_to_num(box_t, nan=0.0)
        out.append(GroupTargets(heatmap=heat.view(batch_size, len(cls_ids), h, w),
                                index=(b * h + iv) * w + iu, box=box_t, weight=weight))
    return out


@dataclass
class Detections:
    """Decoded detections of one sample, in W.

    Attributes:
        boxes: ``(D, 7)`` float32 ``x, y, z, w, l, h, yaw``.
        scores: ``(D,)`` float32.
        labels: ``(D,)`` int64 index into ``DETECTION_CLASSES``.
        velocity: ``(D, 2)`` float32 ``vx, vy`` m/s.
    """

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    velocity: np.ndarray


def circle_nms(centers: np.ndarray, scores: np.ndarray, radius: float) -> np.ndarray:
    """Greedy NMS by BEV centre distance: indices kept, by decreasing score.

    Args:
        centers: ``(N, 2)``; scores: ``(N,)``; radius: metres (a kept box suppresses boxes closer than it).
    """
    order = np.argsort(-scores, kind="stable")
    c = centers[order]
    d2 = np.sum((c[:, None] - c[None]) ** 2, axis=-1)
    close = d2 < radius ** 2
    suppressed = np.zeros(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= close[i]
    return order[np.asarray(keep, dtype=np.int64)]


def decode_detections(preds: list[tuple[Tensor, Tensor]], grid: BEVGrid, groups: list[list[int]],
                      topk: int, score_threshold: float, nms_radius: list[float], max_per_group: int,
                      max_detections: int) -> list[Detections]:
    """Heatmap peaks -> boxes in W per sample (see module docstring).

    Args:
        preds: per group (heatmap logits ``(B, n_g, H, W)``, box map ``(B, 10, H, W)``).
        grid: the head's grid.
        groups: class indices of each group (channel order).
    """
    bsz = preds[0][0].shape[0]
    per_sample: list[list[tuple[np.ndarray, ...]]] = [[] for _ in range(bsz)]
    for (hm, box), cls_ids, radius in zip(preds, groups, nms_radius):
        _, n, h, w = hm.shape
        scores_all = torch.sigmoid(hm.float()).reshape(bsz, -1)
        k = min(topk, scores_all.shape[1])
        scores, idx = torch.topk(scores_all, k, dim=1)                       # (B, k)
        chan, cell = idx // (h * w), idx % (h * w)
        iv, iu = cell // w, cell % w
        code = box.float().reshape(bsz, BOX_CODE_SIZE, h * w)
        code = torch.gather(code, 2, cell[:, None].expand(-1, BOX_CODE_SIZE, -1))   # (B, 10, k)
        x = (iu + code[:, 0]) * grid.dx + grid.x_min
        y = (iv + code[:, 1]) * grid.dy + grid.y_min
        size = torch.exp(code[:, 3:6].clamp(max=5.0))
        yaw = torch.atan2(code[:, 6], code[:, 7])
        boxes = torch.cat([torch.stack([x, y, code[:, 2]], 1), size, yaw[:, None]], 1).permute(0, 2, 1)
        vel = code[:, 8:10].permute(0, 2, 1)
        labels = torch.tensor(cls_ids, device=hm.device)[chan]
        for b in range(bsz):
            m = scores[b] > score_threshold
            bb, ss = boxes[b][m].cpu().numpy(), scores[b][m].cpu().numpy()
            keep = circle_nms(bb[:, :2], ss, radius)[:max_per_group]
            per_sample[b].append((bb[keep], ss[keep], labels[b][m].cpu().numpy()[keep],
                                  vel[b][m].cpu().numpy()[keep]))
    out = []
    for parts in per_sample:
        bb, ss, ll, vv = (np.concatenate([p[i] for p in parts]) for i in range(4))
        order = np.argsort(-ss, kind="stable")[:max_detections]
        out.append(Detections(boxes=bb[order].astype(np.float32), scores=ss[order].astype(np.float32),
                              labels=ll[order].astype(np.int64), velocity=vv[order].astype(np.float32)))
    return out
