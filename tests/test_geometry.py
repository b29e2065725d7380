"""Round trips and references (pyquaternion, the devkit) for nusc_flowgt.geometry."""
from __future__ import annotations

import numpy as np
import pytest
from nuscenes.eval.common.utils import quaternion_yaw
from nuscenes.utils.data_classes import Box
from pyquaternion import Quaternion

from nusc_flowgt.geometry import (
    box_corners_bev,
    inv_transform,
    make_transform,
    matmul,
    quat_from_yaw,
    quat_to_rotmat,
    rotmat_to_quat,
    slerp,
    transform_from_pose,
    transform_points,
    yaw_from_quat,
    yaw_from_rotmat,
)


def _random_quats(n: int, seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _random_transforms(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_transform(quat_to_rotmat(_random_quats(n, seed)), rng.uniform(-2000, 2000, (n, 3)))


def test_transform_times_its_inverse_is_identity() -> None:
    t = _random_transforms(100, 0)
    eye = np.broadcast_to(np.eye(4), t.shape)
    np.testing.assert_allclose(t @ inv_transform(t), eye, atol=1e-11)   # translations up to 2 km
    np.testing.assert_allclose(inv_transform(t) @ t, eye, atol=1e-11)
    np.testing.assert_allclose(inv_transform(t), np.linalg.inv(t), atol=1e-9)


def test_quat_rotmat_round_trip_and_pyquaternion() -> None:
    q = _random_quats(500, 1)
    r = quat_to_rotmat(q)
    for qi, ri in zip(q[:50], r[:50]):
        np.testing.assert_allclose(ri, Quaternion(qi).rotation_matrix, atol=1e-12)
    np.testing.assert_allclose(np.swapaxes(r, 1, 2) @ r, np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    back = rotmat_to_quat(r)
    assert np.all(back[:, 0] >= 0)
    np.testing.assert_allclose(back, q * np.sign(q[:, :1]), atol=1e-12)   # q and -q are the same rotation
    np.testing.assert_allclose(quat_to_rotmat(back), r, atol=1e-12)


def test_rotmat_to_quat_near_180_degrees() -> None:
    # Every pivot branch: rotations by ~pi about x, y, z, and the identity.
    for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]):
        for angle in (np.pi, np.pi - 1e-7, 0.0):
            q = Quaternion(axis=axis, angle=angle)
            got = rotmat_to_quat(q.rotation_matrix)
            np.testing.assert_allclose(quat_to_rotmat(got), q.rotation_matrix, atol=1e-9)


def test_slerp_matches_pyquaternion() -> None:
    rng = np.random.default_rng(2)
    q0, q1 = _random_quats(200, 3), _random_quats(200, 4)
    amount = rng.uniform(0, 1, 200)
    got = slerp(q0, q1, amount)
    for g, a, b, t in zip(got, q0, q1, amount):
        ref = Quaternion.slerp(Quaternion(a), Quaternion(b), t)
        np.testing.assert_allclose(quat_to_rotmat(g), ref.rotation_matrix, atol=1e-12)
    np.testing.assert_allclose(slerp(q0, q1, np.zeros(200)), q0, atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(slerp(q0, q1, np.ones(200))), quat_to_rotmat(q1), atol=1e-12)


def test_slerp_takes_the_shortest_arc_and_extrapolates_at_constant_rate() -> None:
    q0, q1 = quat_from_yaw(0.2), quat_from_yaw(0.5)
    np.testing.assert_allclose(yaw_from_quat(slerp(q0, -q1, 0.5)), 0.35, atol=1e-12)
    np.testing.assert_allclose(yaw_from_quat(slerp(q0, q1, np.array([-1.0, 2.0, 3.0]))), [-0.1, 0.8, 1.1], atol=1e-12)
    # Nearly equal quaternions: no division by ~0.
    np.testing.assert_allclose(yaw_from_quat(slerp(q0, quat_from_yaw(0.2 + 1e-12), 0.5)), 0.2, atol=1e-12)


def test_yaw_matches_devkit_quaternion_yaw() -> None:
    for q in _random_quats(200, 5):
        assert yaw_from_quat(q) == pytest.approx(quaternion_yaw(Quaternion(q)), abs=1e-12)
    yaw = np.linspace(-np.pi + 1e-6, np.pi - 1e-6, 37)
    np.testing.assert_allclose(yaw_from_quat(quat_from_yaw(yaw)), yaw, atol=1e-12)
    np.testing.assert_allclose(yaw_from_rotmat(quat_to_rotmat(quat_from_yaw(yaw))), yaw, atol=1e-12)
    for y in yaw[::6]:
        np.testing.assert_allclose(quat_from_yaw(y), Quaternion(axis=[0, 0, 1], angle=y).q, atol=1e-12)


def test_transform_from_pose_and_transform_points_match_pyquaternion() -> None:
    rng = np.random.default_rng(6)
    for q in _random_quats(20, 7):
        t = rng.uniform(-100, 100, 3)
        ref = Quaternion(q).transformation_matrix
        ref[:3, 3] = t
        got = transform_from_pose(t, q)
        np.testing.assert_allclose(got, ref, atol=1e-12)
        pts = rng.uniform(-50, 50, (30, 5)).astype(np.float32)   # extra columns are ignored
        np.testing.assert_allclose(transform_points(got, pts), (ref @ np.c_[pts[:, :3], np.ones(30)].T).T[:, :3],
                                   atol=1e-9)
        np.testing.assert_allclose(transform_points(inv_transform(got), transform_points(got, pts)), pts[:, :3],
                                   atol=1e-9)


def test_composition_by_matching_names() -> None:
    a_T_b, b_T_c = _random_transforms(1, 8)[0], _random_transforms(1, 9)[0]
    p_c = np.random.default_rng(10).normal(size=(10, 3))
    np.testing.assert_allclose(transform_points(a_T_b @ b_T_c, p_c), transform_points(a_T_b, transform_points(b_T_c, p_c)),
                               atol=1e-9)


def test_box_corners_bev_match_devkit_box_corners() -> None:
    rng = np.random.default_rng(11)
    boxes = np.c_[rng.uniform(-50, 50, (20, 3)), rng.uniform(0.5, 10, (20, 3)), rng.uniform(-np.pi, np.pi, 20)]
    got = box_corners_bev(boxes)
    for b, g in zip(boxes, got):
        # Devkit corners 1, 0, 4, 5: front-right (+l, -w), front-left, rear-left, rear-right.
        dev = Box(b[:3], b[3:6], Quaternion(axis=[0, 0, 1], angle=b[6])).corners()[:2, [1, 0, 4, 5]].T
        np.testing.assert_allclose(g, dev, atol=1e-9)
        # Counter-clockwise: positive signed area = l * w.
        x, y = g[:, 0], g[:, 1]
        area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
        assert area == pytest.approx(b[3] * b[4], rel=1e-9)


# ------------------------------------------------------------------ the same bits on every CPU

def test_matmul_sums_in_a_fixed_order_and_equals_the_matrix_product() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(5, 2, 4, 4)), rng.normal(size=(2, 4, 3))
    out = matmul(a, b)
    assert out.shape == (5, 2, 4, 3)
    np.testing.assert_allclose(out, a @ b, rtol=0, atol=1e-14)
    # entry (i, j) is ((a_i0 b_0j + a_i1 b_1j) + a_i2 b_2j) + a_i3 b_3j, rounded step by step
    i, j = 2, 1
    x, y = a[3, 1, i], b[1, :, j]
    want = ((x[0] * y[0] + x[1] * y[1]) + x[2] * y[2]) + x[3] * y[3]
    assert out[3, 1, i, j] == want
    with pytest.raises(ValueError, match="matmul of shapes"):
        matmul(a, b.swapaxes(-1, -2))


def test_libm_functions_equal_the_c_library_bit_for_bit() -> None:
    import math

    from nusc_flowgt import _libm

    rng = np.random.default_rng(4)
    x = np.concatenate([rng.uniform(-1, 1, 5000), [-1.0, -0.0, 0.0, 1.0, 1e-300, 0.9999999999999999]])
    t = rng.uniform(-40, 40, (50, 100))
    y = rng.normal(size=t.shape)
    assert _libm.arccos(x).tobytes() == np.array([math.acos(v) for v in x]).tobytes()
    assert _libm.sin(t).shape == t.shape
    assert _libm.sin(t).tobytes() == np.array([math.sin(v) for v in t.ravel()]).reshape(t.shape).tobytes()
    assert _libm.arctan2(y, t).tobytes() == np.array(
        [math.atan2(u, v) for u, v in zip(y.ravel(), t.ravel())]).reshape(t.shape).tobytes()
    assert _libm.arctan2(y[:, ::3], 0.5).shape == (50, 34)           # broadcast, strided input
    assert np.isnan(_libm.arccos(np.array([1.5])))[0]
    np.testing.assert_allclose(yaw_from_rotmat(quat_to_rotmat(quat_from_yaw(t.ravel()))),
                               np.arctan2(np.sin(t.ravel()), np.cos(t.ravel())), rtol=0, atol=1e-12)
