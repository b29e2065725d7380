"""Pillar feature net and scatter to the BEV canvas (dynamic pillars: no point cap per pillar).

Each point gets ``x, y, z, intensity, time_lag``, its offset to the mean of its pillar's points
(3) and to the pillar's centre (x, y): 10 features. A shared linear + BN + ReLU lifts them to
``C`` channels and a per-pillar max (``scatter_reduce`` amax) gives the pillar feature, written
into a zero canvas ``(B, C, ny, nx)`` (row = y index, column = x index).

With ``normalize`` the five point values are first multiplied by :data:`POINT_SCALE` (and the
offsets divided by the pillar size), so that every feature is of order 1: raw nuScenes intensity
(0-255, standard deviation about 20) would otherwise drown the time lag (0-0.5 s) that tells the
network which sweep a point comes from.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from flowdet.config import FlowDetConfig
from flowdet.model.layers import LinearBNReLU
from flowdet.model.ops import segment_max, segment_mean

#: Per-point scale of ``x, y, z, intensity, time_lag`` (metres, metres, metres, sensor units, seconds)
#: that brings each to order 1 on nuScenes LIDAR_TOP data: x, y over 50 m, z over 2 m, intensity over
#: 20 (its standard deviation), the lag over 0.25 s (a 10-sweep window spans 0.45 s).
POINT_SCALE: tuple[float, float, float, float, float] = (1 / 50.0, 1 / 50.0, 1 / 2.0, 1 / 20.0, 1 / 0.25)


def scale_points(points: Tensor) -> Tensor:
    """``(P, 5)`` points ``x, y, z, intensity, time_lag`` times :data:`POINT_SCALE` -> ``(P, 5)``."""
    return points * points.new_tensor(POINT_SCALE)


@dataclass(frozen=True)
class BEVGrid:
    """A regular BEV grid over the point range: cell ``(iy, ix)`` covers
    ``[x_min + ix * dx, x_min + (ix + 1) * dx) x [y_min + iy * dy, ...)``."""

    x_min: float
    y_min: float
    z_min: float
    x_max: float
    y_max: float
    z_max: float
    dx: float
    dy: float
    nx: int
    ny: int

    @classmethod
    def from_config(cls, cfg: FlowDetConfig, stride: int = 1) -> "BEVGrid":
        """The canvas grid (:attr:`FlowDetConfig.canvas`: the pillar grid, or SECOND's strided voxel
        grid; ``stride`` 1) or a coarser one with cells ``stride`` canvas cells wide."""
        r = cfg.grid.point_range
        dx, dy, nx, ny = cfg.canvas
        return cls(r[0], r[1], r[2], r[3], r[4], r[5], dx * stride, dy * stride, nx // stride, ny // stride)

    def in_range(self, xyz: Tensor) -> Tensor:
        """``(P,)`` bool: inside the point range (half-open in x, y, z)."""
        return ((xyz[:, 0] >= self.x_min) & (xyz[:, 0] < self.x_max) & (xyz[:, 1] >= self.y_min)
                & (xyz[:, 1] < self.y_max) & (xyz[:, 2] >= self.z_min) & (xyz[:, 2] < self.z_max))

    def cell(self, xy: Tensor) -> tuple[Tensor, Tensor]:
        """Integer ``(ix, iy)`` ``(P,)`` int64 of points (clamped into the grid)."""
        ix = torch.floor((xy[:, 0] - self.x_min) / self.dx).long().clamp_(0, self.nx - 1)
        iy = torch.floor((xy[:, 1] - self.y_min) / self.dy).long().clamp_(0, self.ny - 1)
        return ix, iy

    def flat_index(self, batch: Tensor, xy: Tensor) -> Tensor:
        """``(P,)`` int64 ``b * ny * nx + iy * nx + ix``."""
        ix, iy = self.cell(xy)
        return (batch * self.ny + iy) * self.nx + ix

    def continuous(self, xy: Tensor) -> tuple[Tensor, Tensor]:
        """Continuous cell coordinates ``(u, v)`` with cell centres at integers (for bilinear sampling)."""
        return (xy[:, 0] - self.x_min) / self.dx - 0.5, (xy[:, 1] - self.y_min) / self.dy - 0.5


def canvas_from_rows(rows: Tensor, flat: Tensor, batch_size: int, ny: int, nx: int) -> Tensor:
    """Write ``(U, C)`` rows at unique flat cells ``(U,)`` (``b * ny * nx + cell``) into a zero
    ``(B, C, ny, nx)`` canvas (written channels-first directly, no transposed copy)."""
    canvas = rows.new_zeros((batch_size, rows.shape[1], ny * nx))
    canvas[flat // (ny * nx), :, flat % (ny * nx)] = rows
    return canvas.view(batch_size, rows.shape[1], ny, nx)


class PillarFeatureNet(nn.Module):
    """Points -> BEV pseudo-image.

    Args:
        grid: the pillar grid.
        channels: ``C``, output channels.
    """

    IN_FEATURES = 10

    def __init__(self, grid: BEVGrid, channels: int, normalize: bool = True) -> None:
        super().__init__()
        self.grid = grid
        self.channels = channels
        self.normalize = normalize
        self.layer = LinearBNReLU(self.IN_FEATURES, channels)

    def forward(self, points: Tensor, batch: Tensor, batch_size: int) -> Tensor:
        """Pillar features on the canvas.

        Args:
            points: ``(P, 5)`` in-range points ``x, y, z, intensity, time_lag`` in W.
            batch: ``(P,)`` int64 sample of each point.
            batch_size: ``B``.

        Returns:
            ``(B, C, ny, nx)`` float32.
        """
        g = self.grid
        flat = g.flat_index(batch, points[:, :2])
        uniq, pillar = torch.unique(flat, return_inverse=True)
        mean = segment_mean(points[:, :3], pillar, uniq.shape[0])
        ix, iy = g.cell(points[:, :2])
        cx = g.x_min + (ix.to(points.dtype) + 0.5) * g.dx
        cy = g.y_min + (iy.to(points.dtype) + 0.5) * g.dy
        rel_mean = points[:, :3] - mean[pillar]
        rel_centre = torch.stack([points[:, 0] - cx, points[:, 1] - cy], 1)
        if self.normalize:
            size = points.new_tensor([g.dx, g.dy])
            feats = torch.cat([scale_points(points), rel_mean / points.new_tensor([g.dx, g.dy, 1.0]),
                               rel_centre / size], dim=1)
        else:
            feats = torch.cat([points, rel_mean, rel_centre], dim=1)
        h = self.layer(feats)
        pillars = segment_max(h, pillar, uniq.shape[0])
        return canvas_from_rows(pillars, uniq, batch_size, g.ny, g.nx)
