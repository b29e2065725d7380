"""FlowDet: PointPillars + CenterPoint with the scene-flow correction module (docs/design.md section 1).

::

    points (P, 5) --PillarFeatureNet--> canvas (B, C_pfn, ny, nx) --SECONDFPN--> I0 (B, C, H, W)
       (model.backbone="second": --SECONDEncoder (mean VFE, 3D sparse convs, height compression)-->
        canvas (B, C_out * D, ny_v / S, nx_v / S) over the voxel grid, S the product of the sparse
        xy strides, 8 in SECOND's layout; see :mod:`flowdet.model.second`)
    corrector:  I0 + points --PointHead--> f_i (P, C_p), seg logits (P, 3), offsets o (P, 3)
                [train] f_i + GT groups --ObjectHead--> (t, q) per (instance, sweep)
                I0 + f_i at the corrected cloud (p + o for predicted-dynamic points, p for the
                others) --BEVRectifier--> fused (B, C, H, W)
    fused (or I0 without corrector) --CenterHead--> heatmaps + boxes per class group

``H = ny / out_stride``, ``W = nx / out_stride`` (``ny``, ``nx`` those of the canvas,
:attr:`flowdet.config.FlowDetConfig.canvas`). Points outside the point range are ignored;
``point_rows`` says which batch points the per-point outputs belong to.

``model.rectify_with`` chooses the offsets I1 is built with: the Point Head's (``pred``), the GT
flow (``gt``: what perfect motion compensation gives, at training and test time alike) or none
(``zero``: the same I1 construction with every point where it is). The two bounds keep the Point
Head and its losses, so every variant trains the same network.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from nusc_flowgt.constants import DETECTION_CLASSES, Segment

from flowdet.config import FlowDetConfig
from flowdet.data import Batch
from flowdet.model.backbone import SECONDFPN
from flowdet.model.center_head import CenterHead, Detections, decode_detections
from flowdet.model.object_head import ObjectHead, ObjectPrediction, make_local_groups
from flowdet.model.pillars import BEVGrid, PillarFeatureNet
from flowdet.model.point_head import PointHead
from flowdet.model.rectify import BEVRectifier
from flowdet.model.second import SECONDEncoder
from flowdet.model.voxel import VoxelGrid


@dataclass
class FlowDetOutput:
    """Network outputs for a batch.

    Attributes:
        point_rows: ``(Pk,)`` int64 rows of ``batch.points`` inside the point range.
        heads: per class group (heatmap logits ``(B, n_g, H, W)``, box map ``(B, 10, H, W)``).
        seg_logits: ``(Pk, 3)`` or None without corrector.
        offset: ``(Pk, 3)`` predicted offsets o in W, or None.
        flow: ``(Pk, 3)`` scene-flow prediction: o where predicted dynamic, else 0; or None.
        dynamic: ``(Pk,)`` bool, argmax of seg_logits is dynamic; or None.
        fusion_weights: ``(B, 2, H, W)`` or None.
        objects: Object Head predictions (training with corrector only), else None.
    """

    point_rows: Tensor
    heads: list[tuple[Tensor, Tensor]]
    seg_logits: Tensor | None = None
    offset: Tensor | None = None
    flow: Tensor | None = None
    dynamic: Tensor | None = None
    fusion_weights: Tensor | None = None
    objects: ObjectPrediction | None = None

    def full_flow(self, num_points: int) -> Tensor:
        """``(P, 3)`` flow for every batch point (0 outside the range or without corrector)."""
        out = self.heads[0][0].new_zeros((num_points, 3))
        if self.flow is not None:
            out[self.point_rows] = self.flow.to(out.dtype)
        return out


class FlowDet(nn.Module):
    """The detector. ``cfg.model.corrector`` False gives the plain CenterPoint-PointPillars baseline;
    ``cfg.model.backbone="second"`` replaces the pillar feature net by SECOND's 3D sparse encoder."""

    def __init__(self, cfg: FlowDetConfig) -> None:
        super().__init__()
        cfg.validate()
        m = cfg.model
        self.cfg = cfg
        self.grid = BEVGrid.from_config(cfg)                          # the canvas
        self.bev_grid = BEVGrid.from_config(cfg, m.out_stride)
        self.class_groups = [[DETECTION_CLASSES.index(c) for c in grp] for grp in m.class_groups]
        self.backbone_kind = m.backbone
        if m.backbone == "second":
            self.voxel_grid = VoxelGrid.from_config(cfg.grid)
            self.sparse_encoder = SECONDEncoder(self.voxel_grid, m.sparse_channels, m.sparse_blocks,
                                                m.sparse_xy_strides, m.sparse_out_channels, normalize=m.input_norm)
            assert (self.sparse_encoder.ny, self.sparse_encoder.nx) == (self.grid.ny, self.grid.nx)
            c_canvas = self.sparse_encoder.out_channels
        else:
            self.pfn = PillarFeatureNet(self.grid, m.pfn_channels, normalize=m.input_norm)
            c_canvas = m.pfn_channels
        self.backbone = SECONDFPN(c_canvas, m.backbone_layer_nums, m.backbone_strides,
                                  m.backbone_filters, m.upsample_strides, m.upsample_filters)
        c = self.backbone.out_channels
        self.corrector = m.corrector
        if self.corrector:
            self.point_head = PointHead(self.bev_grid, c, m.point_bev_channels, m.point_hidden,
                                        inputs=m.point_inputs, normalize=m.input_norm, offset_param=m.offset_param,
                                        mode=m.point_head)
            self.object_head = ObjectHead(m.point_hidden, m.object_hidden)
            self.rectifier = BEVRectifier(self.bev_grid, c, m.point_hidden, m.fusion_hidden, splat=m.splat)
        self.head = CenterHead(c, m.head_channels, [len(g) for g in self.class_groups])

    def forward(self, batch: Batch) -> FlowDetOutput:
        """Run the network on a batch (GT membership is used only by the Object Head in training)."""
        pts_all = batch.points
        rows = torch.nonzero(self.grid.in_range(pts_all[:, :3]), as_tuple=False).squeeze(1)
        pts, bidx = pts_all[rows], batch.point_batch[rows]
        bsz = batch.batch_size
        i0 = self.backbone(self.canvas(pts, bidx, bsz))
        if not self.corrector:
            return FlowDetOutput(point_rows=rows, heads=self.head(i0))
        ph = self.point_head(i0, pts, bidx)
        seg, offset = ph.seg_logits, ph.offset
        dynamic = seg.argmax(1) == int(Segment.DYNAMIC_FG)
        flow = offset * dynamic[:, None].to(offset.dtype)
        rect_offset = self.rectify_offsets(flow, batch, rows)
        corrected = pts[:, :3] + rect_offset
        use = dynamic if self.cfg.model.i1_points == "dynamic" else torch.ones_like(dynamic)
        if ph.feature_map is not None:      # the Point Head's features live on the BEV cells
            moved = (rect_offset != 0).any(dim=1)
            mean = self.rectifier.rebinned_mean_image(ph.feature_map, pts[:, :3], corrected, bidx, moved, use)
        else:
            assert ph.features is not None
            mean = self.rectifier.mean_image(ph.features, corrected, bidx, use, bsz)
        fused, weights = self.rectifier(i0, mean)
        objects = None
        if self.training:
            inst = batch.instance[rows]
            sweep = batch.sweep_index[rows]
            if batch.inst_batch.numel():
                safe = inst.clamp_min(0)
                usable = (batch.flow_valid[rows] & (inst >= 0) & batch.inst_dynamic[safe]
                          & batch.motion_valid[safe, sweep])
            else:
                usable = torch.zeros_like(inst, dtype=torch.bool)
            groups = make_local_groups(inst, sweep, usable, batch.motion_valid.shape[1],
                                       self.cfg.model.object_points_per_group)
            feats = self.point_head.features_at(ph, groups.point_rows, pts, bidx)
            objects = self.object_head(feats, pts[:, :3], groups, sweep)
        return FlowDetOutput(point_rows=rows, heads=self.head(fused), seg_logits=seg, offset=offset,
                             flow=flow, dynamic=dynamic, fusion_weights=weights, objects=objects)

    def canvas(self, points: Tensor, batch: Tensor, batch_size: int) -> Tensor:
        """``(B, C_canvas, ny, nx)`` BEV canvas of ``(P, 5)`` in-range points (W frame): pillar features
        or SECOND's height-compressed sparse encoder output, on :attr:`grid`."""
        if self.backbone_kind == "second":
            return self.sparse_encoder(points, batch, batch_size)
        return self.pfn(points, batch, batch_size)

    def rectify_offsets(self, flow: Tensor, batch: Batch, rows: Tensor) -> Tensor:
        """``(Pk, 3)`` offsets that build I1: ``flow`` (predicted), the GT flow or 0 (``model.rectify_with``)."""
        mode = self.cfg.model.rectify_with
        if mode == "gt":
            return batch.flow[rows] * batch.flow_valid[rows, None].to(flow.dtype)
        if mode == "zero":
            return torch.zeros_like(flow)
        return flow

    @torch.no_grad()
    def detect(self, out: FlowDetOutput) -> list[Detections]:
        """Decode the head outputs into per-sample detections in W (NMS, thresholds from the config)."""
        m = self.cfg.model
        return decode_detections(out.heads, self.bev_grid, self.class_groups, m.decode_topk,
                                 m.score_threshold, m.nms_radius, m.nms_max_per_group, m.max_detections)
