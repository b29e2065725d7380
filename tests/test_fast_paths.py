"""The fast arithmetic of the build against plain formulas (known answers, no timing).

* membership (the compiled kernel): exactly the float64 test of ``assign_points_to_boxes``' docstring,
  evaluated here in numpy point by point against every box: at the faces of tilted boxes far from
  the origin, on the faces of axis-aligned boxes (one float step inside / outside), at near-ties,
  for NaN / inf points and groups out of range, with huge coordinates and a grid of huge cells;
* flows: ``(R - I)(p - q) + (R q + t - q)`` in float32 equals ``R p + t - p`` in float64 to 2e-6 m
  and is the float32 formula of the docstrings to the bit; a static box's flow is exactly 0;
  float32 and float64 points (and uint8 / int64 sweeps) give the same ground truth to the bit;
* the per-sweep float32 transform equals the float64 one, also with a non-finite ring column;
* the shard writer: cached zarr metadata equals zarr's own, the streamed digest equals the file's,
  the shuffle policy is what each zarr.json records.
"""
from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import zarr
import zarr.storage
from pyquaternion import Quaternion

from nusc_flowgt.gt._kernels import SWEEP_BLOCK_ROWS, sweep_to_W
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.geometry import make_transform, quat_from_yaw, quat_to_rotmat
from nusc_flowgt.gt import (GTConfig, LabelPlan, Track, assign_points_to_boxes, compute_sample_gt, plan_sample_gt,
                            point_flows)
from nusc_flowgt.gt.membership import MAX_GROUPS, TIE_TOLERANCE_M
from nusc_flowgt.gt.motion import FLOW_NOISE, flow_table
from nusc_flowgt.io import (_ALL_ROWS, SHUFFLE_BY_ARRAY, UNCOMPRESSED_ARRAYS, ShardCodec, ShardFile, ShardWriter,
                            time_lag_seconds)
from nusc_flowgt.schema import array_shape, shard_arrays, file_digest


def _slack_ref(p: np.ndarray, grp: np.ndarray, c: np.ndarray, r: np.ndarray, he: np.ndarray) -> np.ndarray:
    """``(M, N)`` float64 ``min_a (he_a - |l_a|)`` of every point against box ``(m, grp[n])``, with the
    docstring's operations in their order: ``d = p - c``, ``l_a = (R_0a d_0 + R_1a d_1) + R_2a d_2``."""
    g = np.clip(grp, 0, c.shape[1] - 1)
    rg = r[:, g]
    with np.errstate(invalid="ignore", over="ignore"):                      # NaN / inf / huge points
        d = np.asarray(p, dtype=np.float64)[None] - c[:, g]
        s = [he[:, g, a] - np.abs((rg[..., 0, a] * d[..., 0] + rg[..., 1, a] * d[..., 1]) + rg[..., 2, a] * d[..., 2])
             for a in range(3)]
    return np.minimum(np.minimum(s[0], s[1]), s[2])


def _membership_ref(p: np.ndarray, grp: np.ndarray, c: np.ndarray, r: np.ndarray, half: np.ndarray,
                    valid: np.ndarray, margin: float) -> np.ndarray:
    """``assign_points_to_boxes`` by its docstring, brute force: every point against every box of its group."""
    grp = np.asarray(grp, dtype=np.int64)
    slack = _slack_ref(p, grp, c, r, half + margin)
    ok_group = (grp >= 0) & (grp < c.shape[1])
    inside = (slack >= 0) & valid[:, np.clip(grp, 0, c.shape[1] - 1)] & ok_group[None]   # NaN: never inside
    depth = np.where(inside, slack - margin, -np.inf)
    win = inside & (depth >= depth.max(axis=0) - TIE_TOLERANCE_M)
    return np.where(inside.any(axis=0), np.argmax(win, axis=0), -1)


def _tilted_boxes(rng: np.random.Generator, b: int, g: int, origin: list[float], spread: float = 40.0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(b, g, 3)`` centers within ``spread`` m of ``origin``, ``(b, g, 3, 3)`` rotations (half of the boxes yaw and up to
    0.2 rad of roll, as on a road; the others any 3D rotation), ``(b, g, 3)`` half sizes."""
    c = np.array(origin) + rng.uniform(-spread, spread, (b, g, 3)) * [1, 1, 0.02]
    road = [Quaternion(axis=[0, 0, 1], angle=rng.uniform(-3, 3)) * Quaternion(axis=[1, 0, 0],
                                                                              angle=rng.uniform(-0.2, 0.2))
            for _ in range(b * g - b * g // 2)]
    free = [Quaternion(rng.normal(size=4)).normalised for _ in range(b * g // 2)]
    r = quat_to_rotmat(np.array([q.q for q in road + free])).reshape(b, g, 3, 3)
    return c, r, rng.uniform(0.3, 3.0, (b, g, 3))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("origin,spread", [([420.0, -310.0, 2.0], 40.0), ([0.5, -0.3, 0.2], 1.0)])
def test_membership_is_the_float64_test_exactly_at_the_faces_of_tilted_boxes(dtype: type, origin: list[float],
                                                                             spread: float) -> None:
    """Far from the origin float32 cannot decide near the faces; near it (coordinates of a few m) the
    float64 rounding of the sums decides: the kernel must do the docstring's operations in its order."""
    rng = np.random.default_rng(5)
    b, g, n, margin = 12, 2, 6000, 0.1
    c, r, half = _tilted_boxes(rng, b, g, origin, spread)
    # Points on the enlarged faces, pushed in or out by 0 .. 3 mm (and exactly on them), and deep inside.
    box, grp = rng.integers(0, b, n), rng.integers(0, g, n)
    loc = rng.uniform(-1, 1, (n, 3)) * (half[box, grp] + margin)
    axis = rng.integers(0, 3, n)
    sign = np.sign(loc[np.arange(n), axis])
    push = np.where(rng.random(n) < 0.3, 0.0, rng.uniform(-3e-3, 3e-3, n))
    loc[np.arange(n), axis] = sign * (half[box, grp, axis] + margin + push)
    loc[:1000] *= 0.5
    pts = (np.einsum("nij,nj->ni", r[box, grp], loc) + c[box, grp]).astype(dtype)
    valid = np.ones((b, g), bool)
    valid[3, 1] = False
    got = assign_points_to_boxes(pts, grp.astype(np.uint8), c, r, half, valid, margin)
    np.testing.assert_array_equal(got, _membership_ref(pts, grp, c, r, half, valid, margin))
    slack = _slack_ref(pts, grp, c, r, half + margin)[box, np.arange(n)]
    assert np.sum(got == -1) > 500 and np.sum(got >= 0) > 2000
    assert np.sum(np.abs(slack) < 1e-3) > 2000                    # where float32 arithmetic could not decide
    if dtype == np.float64:
        assert np.sum(np.abs(slack) < 1e-12) > 500                # decided by float64 rounding itself
        assert np.sum(slack == 0) > 10                            # exactly on an enlarged face: inside


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_membership_on_the_faces_of_an_axis_aligned_box_one_float_step_in_and_out(dtype: type) -> None:
    # Box centre (1000, -2000, 2), half sizes (2, 1, 0.25), margin 0.25: its enlarged faces lie exactly at
    # x = 997.75 / 1002.25, y = -2001.25 / -1998.75, z = 1.5 / 2.5 (exact in float32 and float64), and
    # p - c is exact near them (p within a factor 2 of c), so one float step decides.
    c = np.array([[[1000.0, -2000.0, 2.0]]])
    half = np.array([[[2.0, 1.0, 0.25]]])
    on = np.array([[1002.25, -2000, 2], [997.75, -2000, 2], [1000, -1998.75, 2], [1000, -2001.25, 2],
                   [1000, -2000, 2.5], [1000, -2000, 1.5], [1002.25, -1998.75, 2.5]], dtype=dtype)
    outward = np.sign(on - c[0, 0]) * (np.abs(on - c[0, 0]) == half[0, 0] + 0.25)
    inside_step = np.nextafter(on, (on - outward).astype(dtype))
    outside_step = np.nextafter(on, (on + outward).astype(dtype))
    pts = np.concatenate([on, inside_step, outside_step])
    got = assign_points_to_boxes(pts, np.zeros(len(pts), np.uint8), c, np.eye(3)[None, None], half,
                                 np.ones((1, 1), bool), 0.25)
    np.testing.assert_array_equal(got, [0] * 14 + [-1] * 7)


def test_membership_near_ties_within_the_tolerance_go_to_the_lower_index() -> None:
    # Unit boxes (half size 1) at x = 0 and x = 1.5: a point at x = 0.75 + e is 0.25 - e deep in the first and
    # 0.25 + e in the second (y = z = 0: depth 1 on those axes).
    c = np.array([[[0.0, 0.0, 0.0]], [[1.5, 0.0, 0.0]]])
    half = np.ones((2, 1, 3))
    e = np.array([0.0, 0.2e-6, 0.45e-6, 0.6e-6, 2e-6, -2e-6, 0.01])
    pts = np.stack([0.75 + e, np.zeros_like(e), np.zeros_like(e)], axis=1)
    rot = np.broadcast_to(np.eye(3), (2, 1, 3, 3))
    got = assign_points_to_boxes(pts, np.zeros(len(e), np.uint8), c, rot, half, np.ones((2, 1), bool), 0.0)
    np.testing.assert_array_equal(got, [0, 0, 0, 1, 1, 0, 1])     # depth gap 2e: tie below 1e-6
    got_swapped = assign_points_to_boxes(pts, np.zeros(len(e), np.uint8), c[::-1], rot, half,
                                         np.ones((2, 1), bool), 0.0)
    np.testing.assert_array_equal(got_swapped, [0, 0, 0, 0, 0, 1, 0])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_membership_of_non_finite_points_and_groups_out_of_range_is_none(dtype: type) -> None:
    c, half = np.zeros((1, 2, 3)), np.ones((1, 2, 3))
    rot = np.broadcast_to(np.eye(3), (1, 2, 3, 3))
    nan, inf = np.nan, np.inf
    pts = np.array([[0.5, 0.5, 0.5], [nan, 0.5, 0.5], [0.5, nan, 0.5], [0.5, 0.5, nan], [0.5, 0.5, inf],
                    [-inf, 0.5, 0.5], [inf, 0.5, 0.5], [0.5, -inf, 0.5], [nan, nan, nan]], dtype=dtype)
    got = assign_points_to_boxes(pts, np.zeros(len(pts), np.uint8), c, rot, half, np.ones((1, 2), bool), 0.1)
    np.testing.assert_array_equal(got, [0] + [-1] * 8)
    inside = np.full((7, 3), 0.5, dtype=dtype)
    grp = np.array([0, 1, 2, -1, 255, 256, 10 ** 12])                # only 0 and 1 are groups here
    got_int = assign_points_to_boxes(inside, grp, c, rot, half, np.ones((1, 2), bool), 0.1)
    np.testing.assert_array_equal(got_int, [0, 0, -1, -1, -1, -1, -1])
    got_u8 = assign_points_to_boxes(inside[:5], np.array([0, 1, 2, 200, 255], np.uint8), c, rot, half,
                                    np.ones((1, 2), bool), 0.1)
    np.testing.assert_array_equal(got_u8, [0, 0, -1, -1, -1])
    with pytest.raises(ValueError, match=f"at most {MAX_GROUPS} groups"):
        assign_points_to_boxes(inside, grp, np.zeros((1, 256, 3)), np.broadcast_to(np.eye(3), (1, 256, 3, 3)),
                               np.ones((1, 256, 3)), np.ones((1, 256), bool), 0.1)


def test_membership_with_huge_coordinates_and_huge_cells() -> None:
    """Boxes 4000 km apart (the grid's cells grow to km) and points up to 1e300 m away: still the exact test."""
    rng = np.random.default_rng(9)
    b, g, n, margin = 10, 2, 4000, 0.1
    c, r, half = _tilted_boxes(rng, b, g, [0.0, 0.0, 0.0])
    c[:5] += [3.0e6, -2.5e6, 0.0]
    box, grp = rng.integers(0, b, n), rng.integers(0, g, n)
    loc = rng.uniform(-1.1, 1.1, (n, 3)) * (half[box, grp] + margin)           # inside and just outside
    pts = np.einsum("nij,nj->ni", r[box, grp], loc) + c[box, grp]
    pts[:40] = rng.choice([1e300, -1e300, 1e30, -3e38, 7e15], (40, 3))
    valid = np.ones((b, g), bool)
    got = assign_points_to_boxes(pts, grp, c, r, half, valid, margin)
    want = _membership_ref(pts, grp, c, r, half, valid, margin)
    np.testing.assert_array_equal(got, want)
    assert np.all(got[:40] == -1) and np.sum(want >= 0) > 2000 and np.sum(want[40:] == -1) > 600
    with np.errstate(over="ignore"):
        p32 = pts.astype(np.float32)                                         # ulp 0.25 m out there; 1e300 -> inf
    np.testing.assert_array_equal(assign_points_to_boxes(p32, grp, c, r, half, valid, margin),
                                  _membership_ref(p32, grp, c, r, half, valid, margin))


@pytest.mark.parametrize("far", [False, True])
def test_point_flows_equal_the_float64_formula(far: bool) -> None:
    """Rectification of boxes 300 m away (turning up to 0.5 rad, moving up to 10 m): 2e-6 m. Arbitrary
    rigid motions (rotations about the origin, offsets of 100 m and more): the float32 resolution."""
    rng = np.random.default_rng(6)
    m, k, n = 6, 4, 5000
    centers = np.array([300.0, -220.0, 1.0]) + rng.uniform(-40, 40, (m, 3)) * [1, 1, 0.02]
    motions = np.broadcast_to(np.eye(4), (m, k, 4, 4)).copy()
    for i in range(m):
        w_t_o0 = make_transform(quat_to_rotmat(quat_from_yaw(rng.uniform(-3, 3))), centers[i])
        for j in range(1, k):
            if far:
                rot = Quaternion(axis=rng.normal(size=3), angle=rng.uniform(0, 0.5)).rotation_matrix
                motions[i, j] = make_transform(rot, rng.uniform(-30, 30, 3))
            else:
                step = rng.uniform(-10, 10, 3) * [1, 1, 0.05]            # up to 10 m and 0.5 rad back in time
                d = make_transform(quat_to_rotmat(quat_from_yaw(rng.uniform(-0.5, 0.5))), step)
                motions[i, j] = w_t_o0 @ np.linalg.inv(w_t_o0 @ d)     # W_T_O(t) @ inv(W_T_O(t-k))
    valid = rng.random((m, k)) > 0.2
    valid[:, 0] = True
    motions[~valid] = np.eye(4)
    inst = rng.integers(-1, m, n)
    sweep = rng.integers(0, k, n).astype(np.uint8)
    pts = (centers[np.maximum(inst, 0)] + rng.normal(0, 2, (n, 3))).astype(np.float32)
    flow, fvalid = point_flows(pts, sweep, inst, motions, valid)
    p = pts.astype(np.float64)
    t = motions[np.maximum(inst, 0), sweep]
    want = np.einsum("nij,nj->ni", t[:, :3, :3], p) + t[:, :3, 3] - p
    fg = inst >= 0
    ok = fg & valid[np.maximum(inst, 0), sweep]
    np.testing.assert_array_equal(fvalid, ~fg | ok)
    assert np.abs(want[ok]).max() > (100 if far else 5)
    rtol = 8 * float(np.finfo(np.float32).eps) if far else 0.0   # a few float32 units of the result
    np.testing.assert_allclose(flow[ok], want[ok], atol=2e-6, rtol=rtol)
    assert np.all(flow[~ok] == 0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_flow_kernel_is_the_float32_formula_of_the_flow_table_to_the_bit(dtype: type) -> None:
    """``d = float32(p - q)``, ``o_a = ((T_a0 d_0 + T_a1 d_1) + T_a2 d_2) + delta_a`` in float32, 0 for rows
    with no coefficient above FLOW_NOISE, validity from the motion: evaluated here op by op in numpy."""
    from nusc_flowgt.gt import _kernels

    rng = np.random.default_rng(11)
    m, k, n = 6, 3, 6000
    q = np.array([300.0, -220.0, 1.0]) + rng.uniform(-40, 40, (m, k, 3))
    motions = np.broadcast_to(np.eye(4), (m, k, 4, 4)).copy()
    for i in range(1, m):                                   # instance 0 is static (exact identity)
        for j in range(k):
            rot = Quaternion(axis=rng.normal(size=3), angle=rng.uniform(0, 0.5)).rotation_matrix
            motions[i, j] = make_transform(rot, rng.uniform(-10, 10, 3))
    motions[1, 1] = make_transform(np.eye(3), [FLOW_NOISE / 2, 0, 0])   # under the noise floor: static
    valid = rng.random((m, k)) > 0.2
    table, mv = flow_table(motions, valid, q.reshape(-1, 3))
    mk = rng.integers(-1, m * k, n).astype(np.int32)
    pts = (q.reshape(-1, 3)[np.maximum(mk, 0)] + rng.normal(0, 2, (n, 3))).astype(dtype)
    flow, fvalid = np.full((n, 3), np.nan, np.float32), np.zeros(n, bool)
    _kernels.flows_into(pts, mk, table, mv, flow, fvalid)
    t = table[np.maximum(mk, 0)]
    d = (pts.astype(np.float64) - t[:, 12:15]).astype(np.float32) if dtype == np.float64 else pts - t[:, 12:15]
    want = np.empty((n, 3), np.float32)
    for a in range(3):
        o = t[:, 3 * a] * d[:, 0]
        o = o + t[:, 3 * a + 1] * d[:, 1]
        o = o + t[:, 3 * a + 2] * d[:, 2]
        want[:, a] = o + t[:, 9 + a]
    fg = mk >= 0
    want[~fg | (t[:, 15] == 0)] = 0
    assert want.dtype == np.float32 and np.sum(fg & (t[:, 15] == 0)) > 300 and np.sum(want != 0) > 3000
    np.testing.assert_array_equal(flow, want)
    np.testing.assert_array_equal(fvalid, ~fg | valid.reshape(-1)[np.maximum(mk, 0)])


def test_float32_and_float64_points_and_any_int_sweeps_give_the_same_gt_to_the_bit() -> None:
    """float32 points are widened exactly for membership, and ``float32(p - q)`` is the same whether the
    difference is taken in float32 or in float64 (double rounding 53 -> 24 bits is innocuous)."""
    t_key = 1_533_151_603_547_590
    g_T_w = make_transform(quat_to_rotmat(quat_from_yaw(0.8)), [612.0, 1804.5, 1.9])
    times = t_key + 500_000 * np.array([-2, -1, 0, 1])
    rng = np.random.default_rng(12)
    tracks, pts = [], []
    for i in range(6):                                     # moving and turning cars, 50 .. 300 m away
        c0 = (g_T_w @ np.r_[rng.uniform(-300, 300, 2), -0.9, 1.0])[:3]
        v = np.r_[rng.uniform(-12, 12, 2), 0.0] * (i % 3 != 0)
        yaw0, rate = rng.uniform(-3, 3), rng.uniform(-0.6, 0.6)
        dt = (times - t_key) * 1e-6
        tracks.append(Track(times, c0 + dt[:, None] * v, quat_from_yaw(yaw0 + rate * dt),
                            np.tile([1.9, 4.6, 1.7], (4, 1))))
        c_w = (np.linalg.inv(g_T_w) @ np.r_[c0, 1.0])[:3]
        pts.append(c_w + rng.uniform(-3, 3, (800, 3)) * [1, 1, 0.6])
    p32 = np.concatenate(pts).astype(np.float32)
    sweep = rng.integers(0, 10, len(p32)).astype(np.uint8)
    args = (t_key - 50_000 * np.arange(10), g_T_w, tracks, np.ones(6, bool), 10, GTConfig())
    a = compute_sample_gt(p32, sweep, *args)
    b = compute_sample_gt(p32.astype(np.float64), sweep.astype(np.int64), *args)
    assert np.sum(a.instance >= 0) > 400 and np.sum(a.instance == -1) > 2000 and np.abs(a.flow).max() > 1
    for name in ("instance", "segment", "flow", "flow_valid", "num_points", "motions", "dynamic"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_a_static_box_has_exactly_zero_flow() -> None:
    t_key = 1_533_151_603_547_590
    psi = 0.8
    g_T_w = make_transform(quat_to_rotmat(quat_from_yaw(psi)), [612.0, 1804.5, 1.9])
    c_g = (g_T_w @ np.array([30.0, -12.0, -0.9, 1.0]))[:3]
    times = t_key + 500_000 * np.array([-2, -1, 0])
    track = Track(times, np.tile(c_g, (3, 1)), np.tile(quat_from_yaw(1.3), (3, 1)), np.tile([1.9, 4.6, 1.7], (3, 1)))
    rng = np.random.default_rng(7)
    pts = (np.array([30.0, -12.0, -0.9]) + rng.uniform(-0.8, 0.8, (400, 3))).astype(np.float32)
    sweep = rng.integers(0, 10, 400).astype(np.uint8)
    gt = compute_sample_gt(pts, sweep, t_key - 50_000 * np.arange(10), g_T_w, [track], np.array([True]), 10,
                           GTConfig())
    assert np.all(gt.instance == 0) and np.all(gt.flow_valid) and not gt.dynamic[0]
    assert np.all(gt.flow == 0) and gt.num_points.tolist() == [400]


def _to_W(raw: np.ndarray, w_t_s: np.ndarray, labeler: LabelPlan | None = None, k: int = 0
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """``sweep_to_W`` of ``raw`` into NaN-filled outputs: kept xyz, intensity, cell entries (of sweep ``k``
    of ``labeler``'s grid; no boxes by default) and the count."""
    if labeler is None:
        labeler = plan_sample_gt([0], np.eye(4), [], np.zeros(0, bool), 1, GTConfig())
    n = raw.shape[0]
    xyz = np.full((n, 3), np.nan, np.float32)
    inten = np.full(n, np.nan, np.float32)
    entry = np.full(n, -7, np.int32)
    kept = sweep_to_W(raw, w_t_s[:3, :3].astype(np.float32), w_t_s[:3, 3].astype(np.float32),
                      bool(np.array_equal(w_t_s, np.eye(4))), *labeler.sweep_cells(k), xyz, inten, entry)
    assert np.all(entry[kept:] == -7) and np.all(np.isnan(inten[kept:]))      # nothing written past the kept rows
    return xyz[:kept], inten[:kept], entry[:kept], kept


def test_sweep_transform_equals_float64_drops_non_finite_rows_and_ignores_the_ring_column() -> None:
    rng = np.random.default_rng(8)
    raw = np.concatenate([rng.uniform(-80, 80, (3000, 3)), rng.uniform(0, 255, (3000, 1)),
                          rng.integers(0, 32, (3000, 1))], axis=1).astype(np.float32)
    w_t_s = make_transform(Quaternion(axis=[0.1, 0.2, 1], angle=0.3).rotation_matrix, [4.0, -3.0, 0.2])
    want = raw[:, :3].astype(np.float64) @ w_t_s[:3, :3].T + w_t_s[:3, 3]
    xyz, inten, entry, kept = _to_W(raw, w_t_s)
    assert kept == 3000 and np.all(entry == -1)        # no boxes: no candidates
    np.testing.assert_allclose(xyz, want, atol=3e-5, rtol=0)
    rot, t = w_t_s[:3, :3].astype(np.float32), w_t_s[:3, 3].astype(np.float32)
    x, y, z = raw[:, 0], raw[:, 1], raw[:, 2]
    for a in range(3):                                  # the docstring's float32 steps, to the bit
        np.testing.assert_array_equal(xyz[:, a], ((rot[a, 0] * x + rot[a, 1] * y) + rot[a, 2] * z) + t[a])
    np.testing.assert_array_equal(inten, raw[:, 3])
    bad = raw.copy()
    bad[::7, 4] = np.nan                                            # the unused ring column: kept
    bad[5, 0], bad[11, 2], bad[12, 3], bad[13, 1] = np.nan, np.inf, -np.inf, np.nan   # dropped
    bad[2900, 1] = np.inf                                           # in the second block of rows too
    xyz2, inten2, _, kept2 = _to_W(bad, w_t_s)
    keep = np.ones(3000, bool)
    keep[[5, 11, 12, 13, 2900]] = False
    assert SWEEP_BLOCK_ROWS < 2900 and kept2 == 2995
    np.testing.assert_array_equal(xyz2, xyz[keep])
    np.testing.assert_array_equal(inten2, raw[keep, 3])
    xyz3, _, _, _ = _to_W(raw, np.eye(4))                           # the keyframe: bit-exact copy
    assert xyz3.tobytes() == np.ascontiguousarray(raw[:, :3]).tobytes()


def test_cell_entries_found_while_moving_sweeps_to_W_give_the_labels_of_the_plain_lookup() -> None:
    """The build looks up each point's candidate boxes inside ``sweep_to_W`` and labels sweep by sweep;
    that must equal ``compute_sample_gt`` on the same points (which looks them up itself, all at once),
    including a sweep with dropped rows and the keyframe sweep."""
    t_key = 1_533_151_603_547_590
    g_T_w = make_transform(quat_to_rotmat(quat_from_yaw(0.3)), [400.0, 1200.0, 1.8])
    times = t_key - 50_000 * np.arange(4)
    rng = np.random.default_rng(21)
    tracks, centers = [], []
    for _ in range(5):                                     # cars 5 .. 25 m away, moving
        c_w = np.r_[rng.uniform(5, 25, 2) * rng.choice([-1, 1], 2), -0.9]
        centers.append(c_w)
        c_g = (g_T_w @ np.r_[c_w, 1.0])[:3]
        kt = t_key + 500_000 * np.array([-1, 0])
        v = np.r_[rng.uniform(-10, 10, 2), 0.0]
        tracks.append(Track(kt, np.stack([c_g - 0.5 * v, c_g]), np.tile(quat_from_yaw(rng.uniform(-3, 3)), (2, 1)),
                            np.tile([1.9, 4.6, 1.7], (2, 1))))
    labeler = plan_sample_gt(times, g_T_w, tracks, np.ones(5, bool), 10, GTConfig())
    xyz, inten, sweep, entries = [], [], [], []
    for k in range(4):
        w_t_s = np.eye(4) if k == 0 else make_transform(quat_to_rotmat(quat_from_yaw(0.01 * k)), [-0.4 * k, 0.1, 0])
        near = np.repeat(centers, 400, axis=0)[:, :2] + rng.uniform(-4, 4, (2000, 2))   # half of them near the cars
        raw = np.concatenate([np.concatenate([rng.uniform(-30, 30, (2000, 2)), near]), rng.uniform(-2, 1, (4000, 1)),
                              rng.uniform(0, 255, (4000, 2))], axis=1).astype(np.float32)
        if k == 2:
            raw[[3, 70, 3000], [0, 2, 3]] = [np.nan, np.inf, np.nan]
        p, i, e, kept = _to_W(raw, w_t_s, labeler, k)
        xyz.append(p), inten.append(i), sweep.append(np.full(kept, k, np.uint8)), entries.append(e)
    pts, sw, ent = np.concatenate(xyz), np.concatenate(sweep), np.concatenate(entries)
    assert len(pts) == 4 * 4000 - 3 and np.sum(ent != -1) > 1000
    box_points = labeler.new_counts()
    out = (np.empty(len(pts), np.int16), np.empty(len(pts), np.uint8), np.empty((len(pts), 3), np.float32),
           np.empty(len(pts), bool))
    at = 0
    for p in xyz:                                           # sweep by sweep, as the build labels them
        rows = slice(at, at + len(p))
        labeler.label_into(pts[rows], ent[rows], tuple(a[rows] for a in out), box_points)
        at += len(p)
    got = labeler.result(out, box_points)
    want = compute_sample_gt(pts, sw, times, g_T_w, tracks, np.ones(5, bool), 10, GTConfig())
    assert np.sum(got.instance >= 0) > 300 and np.sum(got.flow != 0) > 300
    for name in ("instance", "segment", "flow", "flow_valid", "num_points", "motions", "dynamic"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)


def test_poses_in_frame_uses_quat_to_rotmat_exactly_and_moves_poses_into_the_frame() -> None:
    """The kernel has its own copy of ``quat_to_rotmat``'s formula: with the identity frame its rotations must
    equal ``quat_to_rotmat`` to the bit (unnormalised quaternions included), and with a real frame the poses
    must be ``a @ [R | c]``."""
    from nusc_flowgt.gt import _kernels

    rng = np.random.default_rng(31)
    q = rng.normal(size=(200, 4)) * rng.uniform(0.5, 3.0, (200, 1))       # not unit: normalised by both
    c = rng.uniform(-500, 500, (200, 3))
    out = np.full((200, 4, 4), np.nan)
    _kernels.poses_in_frame(np.eye(4), c, q, out)
    assert np.array_equal(out[:, :3, :3], quat_to_rotmat(q)) and np.array_equal(out[:, :3, 3], c)
    assert np.array_equal(out[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (200, 1)))
    a = make_transform(quat_to_rotmat(quat_from_yaw(0.7)), [612.0, 1804.5, 1.9])
    _kernels.poses_in_frame(a, c, q, out)
    np.testing.assert_allclose(out, a @ make_transform(quat_to_rotmat(q), c), rtol=0, atol=1e-12)


def _write_shard(path: Path, samples: int, codec: ShardCodec) -> tuple[str, list[dict[str, np.ndarray]]]:
    rng = np.random.default_rng(samples)
    k = 3
    w = ShardWriter(path, k, codec, {"scene_name": "scène", "scene_token": "t", "split": "x", "nsweeps": k,
                                     "config_sha256": "0" * 64})
    rows = []
    for i in range(samples):
        n, m = int(rng.integers(50, 400)), int(rng.integers(0, 5))
        pts = {"xyz": rng.normal(0, 30, (n, 3)).astype(np.float32),
               "intensity": rng.integers(0, 255, n).astype(np.float32),
               "sweep_index": np.sort(rng.integers(0, k, n)).astype(np.uint8),
               "instance": rng.integers(-1, max(m, 1), n).astype(np.int16),
               "segment": rng.integers(0, 3, n).astype(np.uint8), "flow_valid": rng.random(n) < 0.9,
               "flow": rng.normal(0, 1, (n, 3)).astype(np.float32)}
        inst = {s["name"]: (rng.normal(size=array_shape(s, {"I": m, "K": k})) * 10).astype(s["dtype"])
                for s in shard_arrays("instance")}
        w.add_sample(f"tok{i}", pts, inst, np.array([n]), time_lag_seconds(10, np.array([10])), 0)
        rows.append(pts)
    return w.finish(), rows


@pytest.mark.parametrize(("policy", "uncompressed"), [("by-array", UNCOMPRESSED_ARRAYS), ("by-size", ()),
                                                      ("by-array", ("xyz", "flow"))])
def test_shard_metadata_is_zarrs_own_and_the_digest_is_the_files(tmp_path: Path, policy: str,
                                                                 uncompressed: tuple[str, ...]) -> None:
    codec = ShardCodec(point_chunk=256, instance_chunk=4, shuffle_policy=policy, uncompressed=uncompressed)
    for samples in (2, 5):                                          # two lengths: the second reuses the cache
        path = tmp_path / f"s{samples}.zarr.zip"
        digest, rows = _write_shard(path, samples, codec)
        assert digest == file_digest(path)
        with zipfile.ZipFile(path) as zf:
            docs = {n: zf.read(n) for n in zf.namelist() if n.endswith("zarr.json")}
        g = zarr.open_group(zarr.storage.ZipStore(path, mode="r"), mode="r")
        store: dict = {}
        ref = zarr.open_group(zarr.storage.MemoryStore(store), mode="w", attributes=dict(g.attrs))
        for name, arr in g.arrays():
            ref.create_array(name, shape=arr.shape, chunks=arr.chunks, dtype=arr.dtype, compressors=arr.compressors,
                             fill_value=arr.fill_value)
        assert set(docs) == set(store) and all(docs[key] == store[key].to_bytes() for key in docs)
        for name in ("xyz", "intensity", "instance", "flow"):
            want = np.concatenate([r[name] for r in rows])
            assert g[name][...].tobytes() == want.tobytes()
            reader = ShardFile(path)                                # our own decoder, either pipeline
            assert reader.rows(name, 0, _ALL_ROWS).tobytes() == want.tobytes()
            reader.close()
            codecs = json.loads(docs[f"{name}/zarr.json"])["codecs"]
            if name in uncompressed:                                # the chunks are the raw rows
                assert [c["name"] for c in codecs] == ["bytes"]
                with zipfile.ZipFile(path) as zf:
                    assert zf.read(f"{name}/c/0" + "/0" * (want.ndim - 1)) == want[:256].tobytes()
                continue
            assert [c["name"] for c in codecs] == ["bytes", "blosc"]
            by_size = "bitshuffle" if np.dtype(rows[0][name].dtype).itemsize == 1 else "shuffle"
            want_shuffle = SHUFFLE_BY_ARRAY[name] if policy == "by-array" else by_size
            assert codecs[1]["configuration"]["shuffle"] == want_shuffle


def test_an_all_zero_uncompressed_chunk_is_not_written_and_a_late_nonzero_byte_is_kept(tmp_path: Path) -> None:
    k, chunk = 2, 1024                                              # 12 kB xyz chunks: past the 4 kB probe
    codec = ShardCodec(point_chunk=chunk, instance_chunk=4, uncompressed=("xyz", "flow"))
    w = ShardWriter(tmp_path / "z.zarr.zip", k, codec, {"scene_name": "s", "nsweeps": k})
    n = 3 * chunk
    pts = {"xyz": np.zeros((n, 3), np.float32), "intensity": np.ones(n, np.float32),
           "sweep_index": np.zeros(n, np.uint8), "instance": np.full(n, -1, np.int16),
           "segment": np.zeros(n, np.uint8), "flow_valid": np.ones(n, bool), "flow": np.zeros((n, 3), np.float32)}
    pts["xyz"][chunk + chunk - 1, 2] = 5.0                          # chunk 1: only its very last value
    pts["flow"][2 * chunk:] = -0.0                                  # chunk 2: -0.0 is not the fill value 0
    inst = {s["name"]: np.zeros(array_shape(s, {"I": 0, "K": k}), s["dtype"]) for s in shard_arrays("instance")}
    w.add_sample("t", pts, inst, np.array([n]), time_lag_seconds(10, np.array([10])), 0)
    w.finish()
    with zipfile.ZipFile(tmp_path / "z.zarr.zip") as zf:
        names = set(zf.namelist())
    assert {"xyz/c/1/0"} == {f"xyz/c/{c}/0" for c in range(3)} & names
    assert {"flow/c/2/0"} == {f"flow/c/{c}/0" for c in range(3)} & names
    g = zarr.open_group(zarr.storage.ZipStore(tmp_path / "z.zarr.zip", mode="r"), mode="r")
    for name in ("xyz", "flow"):
        assert g[name][...].tobytes() == pts[name].tobytes()
        reader = ShardFile(tmp_path / "z.zarr.zip")
        assert reader.rows(name, 0, _ALL_ROWS).tobytes() == pts[name].tobytes()
        reader.close()


def test_a_compressed_chunk_is_skipped_exactly_when_it_is_all_fill(tmp_path: Path) -> None:
    # Compressed chunks are compared by their encoding with that of an all-fill chunk: a chunk that
    # compresses as well (all ones, all -0.0, zeros but for one byte) is still written.
    k, chunk = 2, 1024
    w = ShardWriter(tmp_path / "z.zarr.zip", k, ShardCodec(point_chunk=chunk, instance_chunk=4), {"scene_name": "s",
                                                                                                   "nsweeps": k})
    n = 4 * chunk
    pts = {"xyz": np.ones((n, 3), np.float32), "intensity": np.zeros(n, np.float32),
           "sweep_index": np.ones(n, np.uint8), "instance": np.zeros(n, np.int16),
           "segment": np.zeros(n, np.uint8), "flow_valid": np.zeros(n, bool), "flow": np.zeros((n, 3), np.float32)}
    pts["flow"][chunk:2 * chunk] = -0.0                             # chunk 1: -0.0 is not the fill value 0
    pts["flow"][3 * chunk - 1, 2] = 1e-30                           # chunk 2: one late value
    pts["segment"][2 * chunk + 5] = 1
    pts["flow_valid"][3 * chunk:] = True                            # chunk 3: all True, not the fill False
    inst = {s["name"]: np.zeros(array_shape(s, {"I": 0, "K": k}), s["dtype"]) for s in shard_arrays("instance")}
    w.add_sample("t", pts, inst, np.array([n]), time_lag_seconds(10, np.array([10])), 0)
    w.finish()
    with zipfile.ZipFile(tmp_path / "z.zarr.zip") as zf:
        names = set(zf.namelist())

    def written(name: str, trailing: str) -> set[int]:
        return {c for c in range(4) if f"{name}/c/{c}{trailing}" in names}

    assert written("flow", "/0") == {1, 2}
    assert written("segment", "") == {2}
    assert written("flow_valid", "") == {3}
    assert written("intensity", "") == set() and written("sweep_index", "") == {0, 1, 2, 3}
    g = zarr.open_group(zarr.storage.ZipStore(tmp_path / "z.zarr.zip", mode="r"), mode="r")
    for name in pts:
        assert g[name][...].tobytes() == pts[name].tobytes(), name


def test_unknown_shuffle_policy_is_refused() -> None:
    with pytest.raises(FlowGTError, match="shuffle policy"):
        ShardCodec(shuffle_policy="random")
