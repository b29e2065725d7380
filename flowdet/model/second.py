"""SECOND's 3D part: mean voxel features -> sparse middle encoder -> height compression -> BEV canvas.

::

    points (P, 5) --MeanVFE--> voxels (V, 5) over (nz, ny, nx)
      stage 0: submanifold conv 5 -> c_0, then ``blocks[0]`` submanifold convs       (stride 1)
      stage i: strided conv c_{i-1} -> c_i (kernel 3, stride (2, s_i, s_i), padding 1),
               then ``blocks[i]`` submanifold convs at the new sites                    (i = 1, 2, 3)
      out:     strided conv c_3 -> c_out (kernel (3, 1, 1), stride (2, 1, 1), no padding)
    --dense--> (B, c_out, D, H, W) --height compression--> canvas (B, c_out * D, H, W)

Every conv is followed by BatchNorm + ReLU and has no bias. With SECOND's layout (channels 16, 32,
64, 64; xy strides 1, 2, 2, 2) a 0.1 m grid becomes a 0.8 m canvas: on the ``second`` config
(+-51.2 m x [-5, 3] m, 0.1 x 0.1 x 0.2 m voxels: 40 x 1024 x 1024) the encoder ends on
``2 x 128 x 128`` sites of 128 channels and the canvas has 256 channels, which the same 2D backbone
(:class:`flowdet.model.backbone.SECONDFPN`), corrector and CenterPoint head as the pillar model read.
The canvas rows are y, the columns x, as in :func:`flowdet.model.pillars.canvas_from_rows`, so the
BEV grid that the Point Head samples and the head decodes on is the same construction for both.

The submanifold convs of one stage share one rulebook (built by the first, cached on the stage's
sites); each strided conv builds its own.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from flowdet.model.sparse import (SparseBNReLU, SparseConv3d, SparseSequential, SparseTensor, SubMConv3d,
                                  linear_keys)
from flowdet.model.voxel import MeanVFE, VoxelGrid


def _conv_out_size(n: int, kernel: int, stride: int, padding: int) -> int:
    return (n + 2 * padding - kernel) // stride + 1


class SparseMiddleEncoder(nn.Module):
    """SECOND's 3D sparse encoder: ``(V, c_in)`` voxel features -> ``(M, c_out)`` at ``out_shape`` sites.

    Args:
        c_in: voxel feature channels.
        spatial_shape: ``(nz, ny, nx)`` of the voxel grid.
        channels: channels per stage.
        blocks: submanifold convs per stage (after the stage's input conv).
        xy_strides: the xy stride of the strided conv opening each stage after the first.
        out_channels: channels of the final z-strided conv.
    """

    def __init__(self, c_in: int, spatial_shape: tuple[int, int, int], channels: list[int], blocks: list[int],
                 xy_strides: list[int], out_channels: int) -> None:
        super().__init__()
        nz, ny, nx = spatial_shape
        stages: list[nn.Module] = []
        layers: list[nn.Module] = [SubMConv3d(c_in, channels[0]), SparseBNReLU(channels[0])]
        for _ in range(blocks[0]):
            layers += [SubMConv3d(channels[0], channels[0]), SparseBNReLU(channels[0])]
        stages.append(SparseSequential(*layers))
        for i in range(1, len(channels)):
            s = xy_strides[i - 1]
            layers = [SparseConv3d(channels[i - 1], channels[i], 3, stride=(2, s, s), padding=1),
                      SparseBNReLU(channels[i])]
            for _ in range(blocks[i]):
                layers += [SubMConv3d(channels[i], channels[i]), SparseBNReLU(channels[i])]
            stages.append(SparseSequential(*layers))
            nz, ny, nx = _conv_out_size(nz, 3, 2, 1), _conv_out_size(ny, 3, s, 1), _conv_out_size(nx, 3, s, 1)
        self.stages = nn.ModuleList(stages)
        if nz < 3:
            raise ValueError(f"the sparse encoder leaves {nz} z sites before its last conv (kernel 3 in z): "
                             "use a finer grid.voxel_size z or a larger z range")
        self.conv_out = SparseSequential(SparseConv3d(channels[-1], out_channels, (3, 1, 1), stride=(2, 1, 1),
                                                      padding=0), SparseBNReLU(out_channels))
        self.out_shape = (_conv_out_size(nz, 3, 2, 0), ny, nx)
        self.out_channels = out_channels

    def forward(self, x: SparseTensor) -> SparseTensor:
        """``(V, c_in)`` at ``spatial_shape`` -> ``(M, out_channels)`` at ``out_shape``."""
        for stage in self.stages:
            x = stage(x)
        return self.conv_out(x)


def height_compression(x: SparseTensor) -> Tensor:
    """Sparse ``(M, C)`` over ``(D, H, W)`` -> dense BEV ``(B, C * D, H, W)``.

    The ``D`` z slices are concatenated into channels, channel ``c * D + d`` holding channel ``c`` of
    slice ``d`` (the dense ``(B, C, D, H, W)`` reshaped); written directly, never as a dense 3D grid.
    """
    d, h, w = x.spatial_shape
    c = x.features.shape[1]
    flat = linear_keys(x.indices, x.spatial_shape)        # ((b * D + z) * H + y) * W + x
    b_idx, z = flat // (d * h * w), (flat // (h * w)) % d
    cell = flat % (h * w)
    out = x.features.new_zeros((x.batch_size, c, d, h * w))
    out[b_idx, :, z, cell] = x.features
    return out.view(x.batch_size, c * d, h, w)


class SECONDEncoder(nn.Module):
    """Points -> BEV canvas through SECOND's 3D part (the counterpart of
    :class:`flowdet.model.pillars.PillarFeatureNet`).

    Args:
        grid: the voxel grid.
        channels, blocks, xy_strides, out_channels: see :class:`SparseMiddleEncoder`.
        normalize: scale the voxel means to order 1.
    """

    def __init__(self, grid: VoxelGrid, channels: list[int], blocks: list[int], xy_strides: list[int],
                 out_channels: int, normalize: bool = True) -> None:
        super().__init__()
        self.vfe = MeanVFE(grid, normalize=normalize)
        self.middle = SparseMiddleEncoder(MeanVFE.OUT_FEATURES, grid.shape, channels, blocks, xy_strides,
                                          out_channels)
        d, self.ny, self.nx = self.middle.out_shape
        #: channels of the canvas: ``out_channels * D`` for the ``D`` z slices left
        self.out_channels = out_channels * d

    def forward(self, points: Tensor, batch: Tensor, batch_size: int) -> Tensor:
        """BEV canvas.

        Args:
            points: ``(P, 5)`` in-range points ``x, y, z, intensity, time_lag`` in W.
            batch: ``(P,)`` int64 sample of each point.
            batch_size: ``B``.

        Returns:
            ``(B, out_channels, ny / S, nx / S)`` float32, ``S`` the product of the xy strides.
        """
        return height_compression(self.middle(self.vfe(points, batch, batch_size)))
