"""The differentiable pieces written here, in float64: gradcheck, and quaternions against pyquaternion.

``torch.autograd.gradcheck`` compares the analytic Jacobian of a function with finite differences;
each case keeps its inputs away from the kinks of the function (integer cell coordinates of a
bilinear weight, a cell weight of exactly 1 in a clamped mean), where a finite difference is not a
derivative.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from pyquaternion import Quaternion
from torch.autograd import gradcheck

from flowdet.geometry import quat_to_rotmat, transform_points
from flowdet.model.pillars import BEVGrid
from flowdet.model.point_head import bilinear_sample
from flowdet.model.rectify import BEVRectifier

pytestmark = pytest.mark.usefixtures("one_torch_thread")

#: a 6 x 5 cell grid over x in [0, 3), y in [-1, 1.5): 0.5 m cells
GRID = BEVGrid(0.0, -1.0, -2.0, 3.0, 1.5, 2.0, 0.5, 0.5, 6, 5)


def _off_kinks(u: torch.Tensor, margin: float = 0.05) -> torch.Tensor:
    """Move continuous cell coordinates at least ``margin`` away from integers (bilinear kinks)."""
    frac = u - torch.floor(u)
    return torch.floor(u) + frac.clamp(margin, 1 - margin)


def test_quat_to_rotmat_equals_pyquaternion_for_random_and_unnormalised_quaternions() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(64, 4)) * rng.uniform(0.2, 5.0, size=(64, 1))   # any scale: normalised inside
    got = quat_to_rotmat(torch.from_numpy(q)).numpy()
    for qi, r in zip(q, got):
        expected = Quaternion(qi / np.linalg.norm(qi)).rotation_matrix
        np.testing.assert_allclose(r, expected, atol=1e-12)
    # and a point turned by it, as pyquaternion's rotate()
    p = rng.normal(size=(64, 3))
    moved = transform_points(torch.from_numpy(got), torch.zeros(64, 3, dtype=torch.float64), torch.from_numpy(p))
    for qi, pi, mi in zip(q, p, moved.numpy()):
        np.testing.assert_allclose(mi, Quaternion(qi / np.linalg.norm(qi)).rotate(pi), atol=1e-12)


def test_quat_to_rotmat_gradcheck() -> None:
    q = torch.tensor([[0.9, 0.1, -0.3, 0.2], [0.2, -0.7, 0.5, 0.4], [1.5, 0.0, 0.0, 0.3]],
                     dtype=torch.float64, requires_grad=True)
    assert gradcheck(quat_to_rotmat, (q,), eps=1e-6, atol=1e-7)


def test_bilinear_sample_gradcheck_in_the_image_and_the_positions() -> None:
    g = torch.Generator().manual_seed(1)
    bev = torch.randn(2, 3, 5, 6, dtype=torch.float64, generator=g, requires_grad=True)
    batch = torch.tensor([0, 0, 0, 1, 1, 1, 1])
    u = _off_kinks(torch.rand(7, dtype=torch.float64, generator=g) * 4.0 + 0.3).requires_grad_()
    v = _off_kinks(torch.rand(7, dtype=torch.float64, generator=g) * 3.0 + 0.3).requires_grad_()
    assert gradcheck(lambda b, uu, vv: bilinear_sample(b, batch, uu, vv), (bev, u, v), eps=1e-6, atol=1e-7)


def test_bilinear_sample_hits_cell_centres_and_interpolates_linearly() -> None:
    bev = torch.arange(30, dtype=torch.float64).view(1, 1, 5, 6)          # value = 6 * row + col
    batch = torch.zeros(3, dtype=torch.long)
    u = torch.tensor([2.0, 2.25, 4.5], dtype=torch.float64)
    v = torch.tensor([1.0, 3.5, 0.0], dtype=torch.float64)
    out = bilinear_sample(bev, batch, u, v)[:, 0]
    torch.testing.assert_close(out, 6 * v + u)                             # linear image: exact


def _rectifier() -> BEVRectifier:
    torch.manual_seed(3)
    r = BEVRectifier(GRID, c_bev=4, c_point=3, hidden=5, splat="bilinear").double().eval()
    return r


def test_bilinear_splat_gradcheck_in_the_features_and_the_positions() -> None:
    rect = _rectifier()
    g = torch.Generator().manual_seed(4)
    n = 9
    feats = torch.randn(n, 3, dtype=torch.float64, generator=g, requires_grad=True)
    # positions strictly inside, away from cell-centre lines (u, v not near integers)
    u = _off_kinks(torch.rand(n, dtype=torch.float64, generator=g) * 4.0 + 0.5, 0.1)
    v = _off_kinks(torch.rand(n, dtype=torch.float64, generator=g) * 3.0 + 0.5, 0.1)
    xyz = torch.stack([(u + 0.5) * GRID.dx + GRID.x_min, (v + 0.5) * GRID.dy + GRID.y_min,
                       torch.zeros(n, dtype=torch.float64)], dim=1).requires_grad_()
    batch = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1, 1])
    use = torch.ones(n, dtype=torch.bool)

    def splat(f: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        return rect.mean_image(f, p, batch, use, 2)

    # a cell whose weights sum to exactly 1 is a kink of max(sum w, 1): none here
    _, wsum = rect._bilinear_sums(feats.detach(), xyz.detach(), batch, 2 * GRID.ny * GRID.nx)
    assert bool(((wsum - 1.0).abs() > 1e-3).all())
    assert gradcheck(splat, (feats, xyz), eps=1e-6, atol=1e-7)


def test_bilinear_splat_of_one_point_on_a_cell_centre_fills_that_cell_only() -> None:
    rect = _rectifier()
    feats = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    xyz = torch.tensor([[GRID.x_min + 2.5 * GRID.dx, GRID.y_min + 1.5 * GRID.dy, 0.0]], dtype=torch.float64)
    img = rect.mean_image(feats, xyz, torch.zeros(1, dtype=torch.long), torch.ones(1, dtype=torch.bool), 1)
    assert img.shape == (1, 3, GRID.ny, GRID.nx)
    torch.testing.assert_close(img[0, :, 1, 2], feats[0])
    assert float(img.abs().sum()) == pytest.approx(6.0)


def test_nearest_scatter_mean_gradcheck_and_known_cell_means() -> None:
    rect = BEVRectifier(GRID, c_bev=4, c_point=2, hidden=5, splat="nearest").double().eval()
    feats = torch.tensor([[1.0, 0.0], [3.0, 2.0], [5.0, -1.0]], dtype=torch.float64, requires_grad=True)
    xyz = torch.tensor([[0.1, -0.9, 0.0], [0.4, -0.6, 0.0], [2.9, 1.4, 0.0]], dtype=torch.float64)
    batch = torch.zeros(3, dtype=torch.long)
    use = torch.ones(3, dtype=torch.bool)
    img = rect.mean_image(feats, xyz, batch, use, 1)
    torch.testing.assert_close(img[0, :, 0, 0], torch.tensor([2.0, 1.0], dtype=torch.float64))  # two points
    torch.testing.assert_close(img[0, :, 4, 5], torch.tensor([5.0, -1.0], dtype=torch.float64))
    assert gradcheck(lambda f: rect.mean_image(f, xyz, batch, use, 1), (feats,), eps=1e-6, atol=1e-7)


def test_fusion_gradcheck_in_both_images() -> None:
    rect = _rectifier()
    g = torch.Generator().manual_seed(5)
    i0 = torch.randn(1, 4, GRID.ny, GRID.nx, dtype=torch.float64, generator=g, requires_grad=True)
    mean = torch.randn(1, 3, GRID.ny, GRID.nx, dtype=torch.float64, generator=g, requires_grad=True)
    assert gradcheck(lambda a, b: rect(a, b)[0], (i0, mean), eps=1e-6, atol=1e-6)
