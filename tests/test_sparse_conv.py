"""The pure-torch sparse convolutions against ``torch.nn.functional.conv3d`` on small dense grids."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from flowdet.model.second import height_compression
from flowdet.model.sparse import (SparseConv3d, SparseTensor, SubMConv3d, apply_rulebook, strided_rulebook,
                                  submanifold_rulebook)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _random_sparse(shape: tuple[int, int, int], c: int, batch: int = 2, density: float = 0.3,
                   seed: int = 0, dtype: torch.dtype = torch.float32) -> SparseTensor:
    """A sparse tensor with about ``density`` of the ``batch x shape`` sites active, random features."""
    gen = torch.Generator().manual_seed(seed)
    active = torch.rand((batch, *shape), generator=gen) < density
    idx = torch.nonzero(active)
    perm = torch.randperm(idx.shape[0], generator=gen)            # rows in no particular order
    idx = idx[perm]
    feats = torch.randn(idx.shape[0], c, generator=gen, dtype=dtype)
    return SparseTensor(feats, idx, shape, batch)


def _site_values(dense: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``(N, C)`` values of a ``(B, C, D, H, W)`` grid at ``(N, 4)`` sites."""
    return dense[idx[:, 0], :, idx[:, 1], idx[:, 2], idx[:, 3]]


@pytest.mark.parametrize("kernel", [3, (3, 1, 3), 5])
def test_submanifold_equals_conv3d_at_the_active_sites(kernel: int | tuple[int, int, int]) -> None:
    x = _random_sparse((5, 6, 7), 3)
    conv = SubMConv3d(3, 4, kernel, bias=True)
    feats = x.features.clone().requires_grad_(True)
    y = conv(x.replace_features(feats))
    assert torch.equal(y.indices, x.indices)
    gen = torch.Generator().manual_seed(1)
    probe = torch.randn(y.features.shape, generator=gen)
    (y.features * probe).sum().backward()

    dense_in = SparseTensor(x.features, x.indices, x.spatial_shape, 2).dense().requires_grad_(True)
    w = conv.dense_weight().detach().requires_grad_(True)
    pad = tuple(k // 2 for k in conv.kernel)
    ref = F.conv3d(dense_in, w, conv.bias.detach(), padding=pad)
    want = _site_values(ref, x.indices)
    assert torch.allclose(y.features, want, atol=1e-5)
    (want * probe).sum().backward()
    assert torch.allclose(feats.grad, _site_values(dense_in.grad, x.indices), atol=1e-5)
    assert torch.allclose(conv.weight.grad.permute(2, 1, 0).reshape(w.shape), w.grad, atol=1e-4)


@pytest.mark.parametrize("kernel,stride,padding", [
    (3, 2, 1), ((3, 1, 1), (2, 1, 1), 0), (3, (2, 1, 1), 1), (2, 2, 0), (3, 1, 1)])
def test_strided_equals_conv3d_on_the_whole_grid(kernel, stride, padding) -> None:  # type: ignore[no-untyped-def]
    x = _random_sparse((7, 6, 9), 3, density=0.15)
    conv = SparseConv3d(3, 4, kernel, stride=stride, padding=padding)
    feats = x.features.clone().requires_grad_(True)
    y = conv(x.replace_features(feats))

    dense_in = x.dense().requires_grad_(True)
    w = conv.dense_weight().detach().requires_grad_(True)
    ref = F.conv3d(dense_in, w, stride=conv.stride, padding=conv.padding)
    assert y.spatial_shape == tuple(ref.shape[2:])
    assert torch.allclose(y.dense(), ref, atol=1e-5)       # zero wherever no output site is
    # the output sites are exactly the places some active input reaches
    occ = F.conv3d(x.dense().ne(0).any(1, keepdim=True).float(), torch.ones(1, 1, *conv.kernel),
                   stride=conv.stride, padding=conv.padding) > 0
    assert torch.equal(torch.nonzero(occ[:, 0]), y.indices)

    gen = torch.Generator().manual_seed(2)
    probe = torch.randn(ref.shape, generator=gen)
    (y.dense() * probe).sum().backward()
    (ref * probe).sum().backward()
    assert torch.allclose(feats.grad, _site_values(dense_in.grad, x.indices), atol=1e-5)
    assert torch.allclose(conv.weight.grad.permute(2, 1, 0).reshape(w.shape), w.grad, atol=1e-4)


def test_gradcheck_float64() -> None:
    x = _random_sparse((3, 4, 4), 2, batch=1, density=0.4, dtype=torch.float64)
    rulebooks = [submanifold_rulebook(x, (3, 3, 3)), strided_rulebook(x, (3, 3, 3), (2, 2, 2), (1, 1, 1))[0],
                 strided_rulebook(x, (3, 1, 1), (2, 1, 1), (0, 0, 0))[0]]
    gen = torch.Generator().manual_seed(3)
    for rules, vol in zip(rulebooks, (27, 27, 3)):
        feats = x.features.clone().requires_grad_(True)
        weight = torch.randn(vol, 2, 3, generator=gen, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda f, w, r=rules: apply_rulebook(f, w, r), (feats, weight),
                                        eps=1e-6, atol=1e-6)


def test_submanifold_layers_of_one_level_share_the_rulebook() -> None:
    x = _random_sparse((4, 5, 5), 2)
    a, b = SubMConv3d(2, 3), SubMConv3d(3, 3)
    y = b(a(x))
    keys = [k for k in x.cache if k != "sorted_keys"]
    assert keys == [("subm", (3, 3, 3), (1, 1, 1))] and y.cache is x.cache
    rb = x.cache[keys[0]]
    assert sum(rb.splits) == rb.in_rows.numel() and rb.identity == 13


def test_empty_input_gives_empty_output() -> None:
    x = SparseTensor(torch.zeros(0, 2), torch.zeros(0, 4, dtype=torch.long), (4, 4, 4), 1)
    assert SubMConv3d(2, 3)(x).features.shape == (0, 3)
    y = SparseConv3d(2, 3, 3, stride=2, padding=1)(x)
    assert y.features.shape == (0, 3) and y.spatial_shape == (2, 2, 2)
    assert y.dense().shape == (1, 3, 2, 2, 2)


def test_height_compression_concatenates_the_z_slices() -> None:
    x = _random_sparse((3, 4, 5), 2, density=0.4)
    bev = height_compression(x)
    dense = x.dense()                                       # (B, C, D, H, W)
    assert torch.equal(bev, dense.reshape(2, 2 * 3, 4, 5))
