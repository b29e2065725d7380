"""Voxelisation and the mean voxel feature encoder of the SECOND backbone.

Voxelisation is dynamic: every in-range point belongs to the voxel containing it, with no cap on
points per voxel and no cap on voxels. Voxel ``(iz, iy, ix)`` covers
``[x_min + ix * dx, x_min + (ix + 1) * dx) x [y_min + iy * dy, ...) x [z_min + iz * dz, ...)`` in W.

The mean VFE gives each non-empty voxel the mean of its points' ``x, y, z, intensity, time_lag``
(scaled to order 1 by :data:`flowdet.model.pillars.POINT_SCALE` with ``normalize``; the mean of the
scaled values equals the scaled mean, so the scaling is applied once per voxel).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from flowdet.config import GridConfig
from flowdet.model.ops import segment_count, segment_sum
from flowdet.model.pillars import scale_points
from flowdet.model.sparse import SparseTensor, linear_keys


@dataclass(frozen=True)
class VoxelGrid:
    """A regular 3D grid over the point range (W frame), ``nz x ny x nx`` voxels of ``dz x dy x dx`` m."""

    x_min: float
    y_min: float
    z_min: float
    dx: float
    dy: float
    dz: float
    nx: int
    ny: int
    nz: int

    @classmethod
    def from_config(cls, grid: GridConfig) -> "VoxelGrid":
        """The grid of ``grid.point_range`` with ``grid.voxel_size`` voxels."""
        r = grid.point_range
        nz, ny, nx = grid.voxel_shape
        dx, dy, dz = grid.voxel_size
        return cls(r[0], r[1], r[2], dx, dy, dz, nx, ny, nz)

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(nz, ny, nx)``."""
        return (self.nz, self.ny, self.nx)

    def coords(self, xyz: Tensor) -> Tensor:
        """``(P, 3)`` integer ``(iz, iy, ix)`` int64 of in-range points ``(P, 3)`` (clamped into the grid)."""
        ix = torch.floor((xyz[:, 0] - self.x_min) / self.dx).long().clamp_(0, self.nx - 1)
        iy = torch.floor((xyz[:, 1] - self.y_min) / self.dy).long().clamp_(0, self.ny - 1)
        iz = torch.floor((xyz[:, 2] - self.z_min) / self.dz).long().clamp_(0, self.nz - 1)
        return torch.stack([iz, iy, ix], dim=1)


@dataclass
class Voxels:
    """The non-empty voxels of a batch.

    Attributes:
        indices: ``(V, 4)`` int64 ``(b, z, y, x)``, sorted by linear key.
        keys: ``(V,)`` int64 sorted linear keys ``((b * nz + z) * ny + y) * nx + x``.
        point_voxel: ``(P,)`` int64 voxel row of each point.
        counts: ``(V,)`` float points per voxel.
    """

    indices: Tensor
    keys: Tensor
    point_voxel: Tensor
    counts: Tensor


def voxelize(xyz: Tensor, batch: Tensor, grid: VoxelGrid) -> Voxels:
    """Group in-range points into voxels.

    Args:
        xyz: ``(P, 3)`` in-range points in W.
        batch: ``(P,)`` int64 sample of each point.
        grid: the voxel grid.
    """
    keys = linear_keys(torch.cat([batch[:, None], grid.coords(xyz)], dim=1), grid.shape)
    uniq, inverse = torch.unique(keys, return_inverse=True)
    vol = grid.nz * grid.ny * grid.nx
    indices = torch.stack([uniq // vol, (uniq // (grid.ny * grid.nx)) % grid.nz,
                           (uniq // grid.nx) % grid.ny, uniq % grid.nx], dim=1)
    return Voxels(indices, uniq, inverse, segment_count(inverse, uniq.numel(), xyz.dtype))


class MeanVFE(nn.Module):
    """Points -> sparse voxel tensor whose feature is the mean of the voxel's points (no parameters).

    Args:
        grid: the voxel grid.
        normalize: scale the point values to order 1 (:data:`flowdet.model.pillars.POINT_SCALE`).
    """

    OUT_FEATURES = 5

    def __init__(self, grid: VoxelGrid, normalize: bool = True) -> None:
        super().__init__()
        self.grid = grid
        self.normalize = normalize

    def forward(self, points: Tensor, batch: Tensor, batch_size: int) -> SparseTensor:
        """Voxel features.

        Args:
            points: ``(P, 5)`` in-range points ``x, y, z, intensity, time_lag`` in W.
            batch: ``(P,)`` int64 sample of each point.
            batch_size: ``B``.

        Returns:
            a :class:`SparseTensor` with ``(V, 5)`` features over ``(nz, ny, nx)``.
        """
        vox = voxelize(points[:, :3], batch, self.grid)
        mean = segment_sum(points[:, :5], vox.point_voxel, vox.keys.numel()) / vox.counts[:, None]  # counts >= 1
        if self.normalize:
            mean = scale_points(mean)
        out = SparseTensor(mean, vox.indices, self.grid.shape, batch_size)
        # the keys come sorted from torch.unique: seed the lookup table of the first rulebooks
        out.cache["sorted_keys"] = (vox.keys, torch.arange(vox.keys.numel(), device=vox.keys.device))
        return out
