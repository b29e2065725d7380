"""Sparse 3D convolution in pure PyTorch: a sparse voxel tensor, submanifold and strided convolutions.

A :class:`SparseTensor` holds the active sites of a batch of 3D grids: ``indices`` ``(N, 4)`` int64
``(b, z, y, x)`` and ``features`` ``(N, C)``, over a ``spatial_shape`` ``(nz, ny, nx)``. A site not
listed is zero.

A convolution is computed from a *rulebook*: for every kernel offset ``k`` the pairs
``(input row, output row)`` that offset connects. The output is

    ``out[o] = sum_k sum_{(i, o) in rules_k} features[i] @ W[k]``

computed per offset as gather (``features[i_k]``) -> matmul -> ``index_add_`` into the output rows.
Gathers and ``index_add_`` are differentiable, so autograd gives the gradients of the features and
of the weights (the backward of a gather is a scatter-add and the reverse).

Rulebooks are built by hashing coordinates: each site gets the linear key
``((b * nz + z) * ny + y) * nx + x``; the keys are sorted once and the neighbour a kernel offset
asks for is found with :func:`torch.searchsorted` (a binary search; a hit is a key that matches).

* **Submanifold** (:class:`SubMConv3d`): the output sites are the input sites; output ``q`` reads the
  inputs at ``q + d - c`` for the kernel offsets ``d`` (``c`` the kernel centre), which equals a dense
  ``conv3d`` with ``padding = kernel // 2`` evaluated at the active sites only. Its rulebook depends
  only on the sites and the kernel, so it is built once per level and cached on the tensor
  (:attr:`SparseTensor.cache`) for every submanifold layer that follows.
* **Strided** (:class:`SparseConv3d`): output ``q`` reads the inputs at ``q * s - p + d``; the active
  outputs are every ``q`` some active input reaches, i.e. the strided image of the inputs. On those
  sites it equals a dense ``conv3d`` with the same kernel, stride and padding, and the dense result is
  zero everywhere else.

Convolution weights are ``(K, C_in, C_out)`` with ``K = kz * ky * kx`` offsets in ``(z, y, x)``
row-major order (``torch.nn.functional.conv3d``'s ``(C_out, C_in, kz, ky, kx)`` permuted).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

Triple = tuple[int, int, int]


def _triple(v: int | tuple[int, int, int] | list[int]) -> Triple:
    """``v`` as a ``(z, y, x)`` triple."""
    if isinstance(v, int):
        return (v, v, v)
    t = tuple(int(a) for a in v)
    if len(t) != 3:
        raise ValueError(f"needs 3 values (z, y, x), got {v!r}")
    return t  # type: ignore[return-value]


def linear_keys(indices: Tensor, spatial_shape: Triple) -> Tensor:
    """``(N,)`` int64 keys ``((b * nz + z) * ny + y) * nx + x`` of ``(N, 4)`` ``(b, z, y, x)`` sites."""
    nz, ny, nx = spatial_shape
    return ((indices[:, 0] * nz + indices[:, 1]) * ny + indices[:, 2]) * nx + indices[:, 3]


def kernel_offsets(kernel: Triple, device: torch.device | None = None) -> Tensor:
    """``(K, 3)`` int64 offsets ``(dz, dy, dx)`` of a kernel, ``0 <= d < kernel``, row-major in (z, y, x)."""
    kz, ky, kx = kernel
    grid = torch.meshgrid(torch.arange(kz, device=device), torch.arange(ky, device=device),
                          torch.arange(kx, device=device), indexing="ij")
    return torch.stack([g.reshape(-1) for g in grid], dim=1)


@dataclass
class Rulebook:
    """Which input row feeds which output row through which kernel offset.

    Attributes:
        in_rows: ``(R,)`` int64 input rows, grouped by offset.
        out_rows: ``(R,)`` int64 output rows.
        splits: ``K`` pair counts per offset (``sum = R``); offset ``k``'s pairs are the ``k``-th block.
        num_out: ``M``, output sites.
        identity: the offset whose pairs are every row with itself (a submanifold kernel's centre), or
            None; its block is applied as one product, without gather or scatter.
    """

    in_rows: Tensor
    out_rows: Tensor
    splits: list[int]
    num_out: int
    identity: int | None = None


@dataclass
class SparseTensor:
    """Active sites of a batch of 3D grids.

    Attributes:
        features: ``(N, C)`` feature of each site.
        indices: ``(N, 4)`` int64 ``(b, z, y, x)``, unique rows.
        spatial_shape: ``(nz, ny, nx)``.
        batch_size: ``B``.
        cache: rulebooks (and sorted keys) of these sites, shared by every tensor with the same sites.
    """

    features: Tensor
    indices: Tensor
    spatial_shape: Triple
    batch_size: int
    cache: dict = field(default_factory=dict)

    def replace_features(self, features: Tensor) -> "SparseTensor":
        """The same sites (and cache) with new ``(N, C')`` features."""
        return SparseTensor(features, self.indices, self.spatial_shape, self.batch_size, self.cache)

    def sorted_keys(self) -> tuple[Tensor, Tensor]:
        """``(N,)`` sorted linear keys and the ``(N,)`` rows they come from (cached)."""
        if "sorted_keys" not in self.cache:
            keys = linear_keys(self.indices, self.spatial_shape)
            sk, order = torch.sort(keys)
            self.cache["sorted_keys"] = (sk, order)
        return self.cache["sorted_keys"]

    def lookup(self, coords: Tensor) -> Tensor:
        """Rows of the sites at ``(Q, 4)`` ``(b, z, y, x)`` coordinates, ``-1`` where inactive or outside."""
        nz, ny, nx = self.spatial_shape
        inside = ((coords[:, 1] >= 0) & (coords[:, 1] < nz) & (coords[:, 2] >= 0) & (coords[:, 2] < ny)
                  & (coords[:, 3] >= 0) & (coords[:, 3] < nx))
        sk, order = self.sorted_keys()
        if sk.numel() == 0:
            return torch.full_like(coords[:, 0], -1)
        q = linear_keys(coords, self.spatial_shape)
        pos = torch.searchsorted(sk, q).clamp_(max=sk.numel() - 1)
        hit = inside & (sk[pos] == q)
        return torch.where(hit, order[pos], torch.full_like(pos, -1))

    def dense(self) -> Tensor:
        """``(B, C, nz, ny, nx)`` dense grid, zero at inactive sites."""
        nz, ny, nx = self.spatial_shape
        c = self.features.shape[1]
        flat = linear_keys(self.indices, self.spatial_shape)
        n = nz * ny * nx
        out = self.features.new_zeros((self.batch_size, c, n))
        out[flat // n, :, flat % n] = self.features
        return out.view(self.batch_size, c, nz, ny, nx)

    @classmethod
    def from_dense(cls, grid: Tensor) -> "SparseTensor":
        """The sites of ``(B, C, nz, ny, nx)`` where any channel is non-zero (for tests)."""
        b, c, nz, ny, nx = grid.shape
        active = grid.ne(0).any(dim=1)
        idx = torch.nonzero(active, as_tuple=False)
        feats = grid.permute(0, 2, 3, 4, 1)[active]
        return cls(feats, idx, (nz, ny, nx), b)


def submanifold_rulebook(x: SparseTensor, kernel: Triple, dilation: Triple = (1, 1, 1)) -> Rulebook:
    """Rulebook of a submanifold convolution: output rows = input rows; offset ``d`` pairs output ``q``
    with the input at ``q + (d - kernel // 2) * dilation`` (odd kernels)."""
    if any(k % 2 == 0 for k in kernel):
        raise ValueError(f"a submanifold convolution needs an odd kernel, got {kernel}")
    idx = x.indices
    dev = idx.device
    offs = (kernel_offsets(kernel, dev) - torch.tensor(kernel, device=dev) // 2) * torch.tensor(dilation, device=dev)
    n, k_vol = idx.shape[0], offs.shape[0]
    centre = int(torch.nonzero((offs == 0).all(dim=1))[0])
    q = idx[None].repeat(k_vol, 1, 1)                                     # (K, N, 4)
    q[:, :, 1:] += offs[:, None]
    src = x.lookup(q.view(-1, 4)).view(k_vol, n)                          # (K, N) input row or -1
    src[centre] = torch.arange(n, device=dev)                             # every site is its own centre
    kk, out_rows = torch.nonzero(src >= 0, as_tuple=True)                 # grouped by offset
    splits = torch.bincount(kk, minlength=k_vol).tolist()
    return Rulebook(src[kk, out_rows], out_rows, splits, n, identity=centre)


def strided_rulebook(x: SparseTensor, kernel: Triple, stride: Triple, padding: Triple,
                     dilation: Triple = (1, 1, 1)) -> tuple[Rulebook, Tensor, Triple]:
    """Rulebook of a (non-submanifold) convolution and its output sites.

    Output ``q`` reads the input at ``q * stride - padding + d * dilation``, so an input at ``c``
    reaches ``q = (c + padding - d * dilation) / stride`` where that is a whole number inside the
    output grid ``floor((n + 2 p - dilation * (k - 1) - 1) / s) + 1``.

    Returns:
        the rulebook, the ``(M, 4)`` int64 output sites ``(b, z, y, x)`` (sorted by linear key) and
        the output spatial shape.
    """
    out_shape = tuple((n + 2 * p - d * (k - 1) - 1) // s + 1
                      for n, k, s, p, d in zip(x.spatial_shape, kernel, stride, padding, dilation))
    if any(n <= 0 for n in out_shape):
        raise ValueError(f"convolution of a {x.spatial_shape} grid gives an empty output {out_shape}")
    dev = x.indices.device
    offs = kernel_offsets(kernel, dev)                                      # (K, 3)
    st, pd, dl = (torch.tensor(v, device=dev) for v in (stride, padding, dilation))
    hi = torch.tensor(out_shape, device=dev)
    num = x.indices[:, 1:][None] + pd - offs[:, None] * dl                  # (K, N, 3)
    q = torch.div(num, st, rounding_mode="floor")
    ok = ((q * st == num) & (q >= 0) & (q < hi)).all(dim=2)                 # (K, N)
    kk, rows = torch.nonzero(ok, as_tuple=True)                             # sorted by offset, then row
    coords = torch.cat([x.indices[rows, :1], q[kk, rows]], dim=1)           # (R, 4)
    keys = linear_keys(coords, out_shape)                                   # type: ignore[arg-type]
    uniq, out_rows = torch.unique(keys, return_inverse=True)
    nz, ny, nx = out_shape
    out_idx = torch.stack([uniq // (nz * ny * nx), (uniq // (ny * nx)) % nz, (uniq // nx) % ny, uniq % nx], 1)
    splits = torch.bincount(kk, minlength=offs.shape[0]).tolist()
    return Rulebook(rows, out_rows, splits, uniq.numel()), out_idx, out_shape  # type: ignore[return-value]


def apply_rulebook(features: Tensor, weight: Tensor, rules: Rulebook) -> Tensor:
    """``(M, C_out)`` = ``sum_k index_add(out_rows_k, features[in_rows_k] @ weight[k])``.

    Args:
        features: ``(N, C_in)``.
        weight: ``(K, C_in, C_out)``.
        rules: the convolution's rulebook.
    """
    out = features.new_zeros((rules.num_out, weight.shape[2]))
    ins = torch.split(rules.in_rows, rules.splits)
    outs = torch.split(rules.out_rows, rules.splits)
    for k, (i, o) in enumerate(zip(ins, outs)):
        if k == rules.identity:
            out.add_(features @ weight[k])
        elif i.numel():
            out.index_add_(0, o, features.index_select(0, i) @ weight[k])
    return out


class _SparseConvBase(nn.Module):
    """Weights ``(K, C_in, C_out)`` (+ optional bias) initialised as ``nn.Conv3d`` does (Kaiming uniform)."""

    def __init__(self, c_in: int, c_out: int, kernel: int | Triple, bias: bool) -> None:
        super().__init__()
        self.c_in, self.c_out = c_in, c_out
        self.kernel = _triple(kernel)
        vol = math.prod(self.kernel)
        self.weight = nn.Parameter(torch.empty(vol, c_in, c_out))
        self.bias = nn.Parameter(torch.empty(c_out)) if bias else None
        bound = 1.0 / math.sqrt(c_in * vol)     # nn.Conv3d's default: kaiming_uniform(a=sqrt(5))
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def dense_weight(self) -> Tensor:
        """The weight as ``torch.nn.functional.conv3d`` takes it: ``(C_out, C_in, kz, ky, kx)``."""
        return self.weight.permute(2, 1, 0).reshape(self.c_out, self.c_in, *self.kernel)

    def _finish(self, out: Tensor) -> Tensor:
        return out if self.bias is None else out + self.bias


class SubMConv3d(_SparseConvBase):
    """Submanifold sparse 3D convolution: output sites = input sites (odd kernel, stride 1).

    Layers given the same ``key`` at one level share the cached rulebook (built by the first).
    """

    def __init__(self, c_in: int, c_out: int, kernel: int | Triple = 3, bias: bool = False,
                 dilation: int | Triple = 1) -> None:
        super().__init__(c_in, c_out, kernel, bias)
        self.dilation = _triple(dilation)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """``(N, C_in)`` features at ``N`` sites -> ``(N, C_out)`` at the same sites."""
        key = ("subm", self.kernel, self.dilation)
        if key not in x.cache:
            x.cache[key] = submanifold_rulebook(x, self.kernel, self.dilation)
        return x.replace_features(self._finish(apply_rulebook(x.features, self.weight, x.cache[key])))


class SparseConv3d(_SparseConvBase):
    """Strided (regular) sparse 3D convolution: the output sites are the strided image of the inputs."""

    def __init__(self, c_in: int, c_out: int, kernel: int | Triple = 3, stride: int | Triple = 2,
                 padding: int | Triple = 1, bias: bool = False, dilation: int | Triple = 1) -> None:
        super().__init__(c_in, c_out, kernel, bias)
        self.stride, self.padding, self.dilation = _triple(stride), _triple(padding), _triple(dilation)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """``(N, C_in)`` features -> ``(M, C_out)`` at the ``M`` output sites (a new tensor, new cache)."""
        key = ("conv", self.kernel, self.stride, self.padding, self.dilation)
        if key not in x.cache:
            x.cache[key] = strided_rulebook(x, self.kernel, self.stride, self.padding, self.dilation)
        rules, out_idx, out_shape = x.cache[key]
        out = self._finish(apply_rulebook(x.features, self.weight, rules))
        return SparseTensor(out, out_idx, out_shape, x.batch_size)


class SparseBNReLU(nn.Module):
    """BatchNorm1d (over the active sites) + ReLU on a sparse tensor's features."""

    def __init__(self, channels: int, eps: float = 1e-3, momentum: float = 0.1) -> None:
        super().__init__()
        self.norm = nn.BatchNorm1d(channels, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """``(N, C)`` -> ``(N, C)``."""
        return x.replace_features(torch.relu(self.norm(x.features)))


class SparseSequential(nn.Sequential):
    """``nn.Sequential`` over :class:`SparseTensor` layers (a type-documenting alias)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        for layer in self:
            x = layer(x)
        return x
