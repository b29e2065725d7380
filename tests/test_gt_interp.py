"""Boxes at sweep times (nusc_flowgt.gt.interp) against closed forms and pyquaternion + np.interp."""
from __future__ import annotations

import numpy as np
import pytest
from pyquaternion import Quaternion

from nusc_flowgt.constants import BoxSource
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.geometry import quat_from_yaw, quat_to_rotmat, yaw_from_quat
from nusc_flowgt.gt import PackedTracks, Track, boxes_at_times, center_tangents

T0 = 1_533_151_603_547_590  # a nuScenes-like timestamp, microseconds
HALF_S = 500_000


def _rot_close(q_a: np.ndarray, q_b: np.ndarray, atol: float) -> None:
    np.testing.assert_allclose(quat_to_rotmat(q_a), quat_to_rotmat(q_b), atol=atol)


def _random_quats(rng: np.random.Generator, k: int, spread: float) -> np.ndarray:
    """Quaternions with a random yaw walk plus small pitch/roll (a full 3D rotation)."""
    out = []
    yaw = rng.uniform(-np.pi, np.pi)
    for _ in range(k):
        yaw += rng.uniform(-spread, spread)
        q = (Quaternion(axis=[0, 0, 1], angle=yaw) * Quaternion(axis=[0, 1, 0], angle=rng.uniform(-0.1, 0.1))
             * Quaternion(axis=[1, 0, 0], angle=rng.uniform(-0.1, 0.1)))
        out.append(q.q * rng.choice([-1.0, 1.0]))  # either sign: slerp must take the shortest arc
    return np.array(out)


def _random_track(rng: np.random.Generator, k: int, spread: float) -> Track:
    times = T0 + np.cumsum(rng.integers(450_000, 550_000, k))
    centers = rng.uniform(-500, 500, 3) + np.cumsum(rng.normal(0, 3, (k, 3)), axis=0)
    sizes = rng.uniform(0.5, 10, (k, 3))
    return Track(times, centers, _random_quats(rng, k, spread), sizes)


@pytest.mark.parametrize("spread", [1.0, 0.02])  # large turns, and small ones (pyquaternion's nlerp branch)
def test_linear_equals_pyquaternion_slerp_and_np_interp(spread: float) -> None:
    rng = np.random.default_rng(1)
    tr = _random_track(rng, 6, spread)
    query = rng.integers(tr.times_us[0] + 1, tr.times_us[-1], 200)
    c, q, s, src = boxes_at_times(tr, query, "linear", "hold")
    assert np.all(src == BoxSource.INTERPOLATED)
    for i, t in enumerate(query):
        j = np.searchsorted(tr.times_us, t) - 1
        t0, t1 = tr.times_us[j], tr.times_us[j + 1]
        ref_c = [np.interp(t, [t0, t1], [tr.centers[j, d], tr.centers[j + 1, d]]) for d in range(3)]
        ref_q = Quaternion.slerp(Quaternion(tr.quats[j]), Quaternion(tr.quats[j + 1]), (t - t0) / (t1 - t0))
        np.testing.assert_allclose(c[i], ref_c, atol=1e-9, rtol=0)
        # pyquaternion switches to a normalised lerp for angles under ~3.6 degrees (error < 1e-5).
        _rot_close(q[i], ref_q.q, atol=1e-12 if spread > 0.5 else 1e-5)
        np.testing.assert_array_equal(s[i], tr.sizes[j + 1])  # the later annotation's size, as get_boxes


@pytest.mark.parametrize("method", ["linear", "cubic"])
@pytest.mark.parametrize("outside", ["extrapolate", "hold"])
def test_exact_at_keyframe_times(method: str, outside: str) -> None:
    tr = _random_track(np.random.default_rng(2), 5, 0.5)
    c, q, s, src = boxes_at_times(tr, tr.times_us[::-1], method, outside)
    assert np.all(src == BoxSource.EXACT)
    np.testing.assert_array_equal(c, tr.centers[::-1])
    np.testing.assert_array_equal(s, tr.sizes[::-1])
    _rot_close(q, tr.quats[::-1], atol=1e-15)


def _constant_motion_track(times_us: np.ndarray, v: np.ndarray, yaw_rate: float) -> Track:
    dt = (times_us - T0) * 1e-6
    centers = np.array([10.0, -20.0, 1.0]) + dt[:, None] * v
    return Track(times_us, centers, quat_from_yaw(0.3 + yaw_rate * dt), np.tile([2.0, 4.5, 1.6], (len(dt), 1)))


def test_extrapolate_is_constant_velocity_and_turn_rate() -> None:
    times = T0 + np.array([0, HALF_S, 2 * HALF_S])
    v, w = np.array([8.0, -3.0, 0.2]), 0.4
    tr = _constant_motion_track(times, v, w)
    query = np.array([T0 - 300_000, T0 - 50_000, T0 + 2 * HALF_S + 450_000])
    c, q, _, src = boxes_at_times(tr, query, "linear", "extrapolate")
    assert np.all(src == BoxSource.EXTRAPOLATED)
    dt = (query - T0) * 1e-6
    np.testing.assert_allclose(c, np.array([10.0, -20.0, 1.0]) + dt[:, None] * v, atol=1e-9)
    np.testing.assert_allclose(yaw_from_quat(q), 0.3 + w * dt, atol=1e-9)


def test_hold_returns_the_nearest_annotation() -> None:
    times = T0 + np.array([0, HALF_S])
    tr = _constant_motion_track(times, np.array([8.0, 0.0, 0.0]), 0.4)
    c, q, s, src = boxes_at_times(tr, np.array([T0 - 200_000, T0 + HALF_S + 100_000]), "linear", "hold")
    assert np.all(src == BoxSource.HELD)
    np.testing.assert_array_equal(c, tr.centers[[0, 1]])
    np.testing.assert_array_equal(s, tr.sizes[[0, 1]])
    _rot_close(q, tr.quats[[0, 1]], atol=1e-15)


def test_single_annotation_is_held_even_when_extrapolating() -> None:
    tr = Track(np.array([T0]), np.array([[1.0, 2.0, 3.0]]), quat_from_yaw(np.array([0.7])), np.array([[1.0, 2.0, 1.5]]))
    c, _, _, src = boxes_at_times(tr, np.array([T0 - 450_000, T0, T0 + 50_000]), "linear", "extrapolate")
    np.testing.assert_array_equal(src, [BoxSource.HELD, BoxSource.EXACT, BoxSource.HELD])
    np.testing.assert_array_equal(c, np.tile([1.0, 2.0, 3.0], (3, 1)))


def test_extrapolated_size_is_the_nearest_annotations() -> None:
    times = T0 + np.array([0, HALF_S, 2 * HALF_S])
    sizes = np.array([[1.0, 2.0, 3.0], [1.1, 2.1, 3.1], [1.2, 2.2, 3.2]])
    tr = Track(times, np.zeros((3, 3)), quat_from_yaw(np.zeros(3)), sizes)
    _, _, s, _ = boxes_at_times(tr, np.array([T0 - 1, T0 + 2 * HALF_S + 1]), "linear", "extrapolate")
    np.testing.assert_array_equal(s, sizes[[0, 2]])


def test_cubic_reproduces_constant_acceleration_and_linear_does_not() -> None:
    times = T0 + np.array([0, 480_000, 1_010_000, 1_500_000, 1_990_000])  # uneven keyframe spacing
    acc, v0 = np.array([2.0, -1.0, 0.1]), np.array([5.0, 1.0, 0.0])

    def truth(t_us: np.ndarray) -> np.ndarray:
        dt = (t_us - T0) * 1e-6
        return dt[:, None] * v0 + 0.5 * dt[:, None] ** 2 * acc

    tr = Track(times, truth(times), quat_from_yaw(np.zeros(5)), np.ones((5, 3)))
    query = np.arange(T0 + 1, times[-1], 50_000)
    c, _, _, src = boxes_at_times(tr, query, "cubic", "hold")
    assert np.all(src == BoxSource.INTERPOLATED)
    np.testing.assert_allclose(c, truth(query), atol=1e-9)
    c_lin, *_ = boxes_at_times(tr, query, "linear", "hold")
    assert np.max(np.abs(c_lin - truth(query))) > 0.05


def test_cubic_follows_an_arc_better_than_the_chord() -> None:
    radius, speed = 15.0, 10.0
    times = T0 + HALF_S * np.arange(6)

    def truth(t_us: np.ndarray) -> np.ndarray:
        ang = (t_us - T0) * 1e-6 * speed / radius
        return np.stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros_like(ang)], 1)

    tr = Track(times, truth(times), quat_from_yaw(np.zeros(6)), np.ones((6, 3)))
    query = np.arange(T0 + 1, times[-1], 50_000)
    err_lin = np.linalg.norm(boxes_at_times(tr, query, "linear", "hold")[0] - truth(query), axis=1).max()
    err_cub = np.linalg.norm(boxes_at_times(tr, query, "cubic", "hold")[0] - truth(query), axis=1).max()
    # The chord's sagitta is r (1 - cos(theta/2)) with theta = 5 m / 15 m: about 0.21 m.
    assert err_lin == pytest.approx(radius * (1 - np.cos(speed * 0.5 / radius / 2)), rel=1e-3)
    assert err_cub < err_lin / 5


def test_cubic_equals_linear_with_two_annotations_and_for_constant_velocity() -> None:
    rng = np.random.default_rng(3)
    two = _random_track(rng, 2, 0.5)
    q2 = rng.integers(two.times_us[0] - 400_000, two.times_us[-1] + 400_000, 50)
    for a, b in zip(boxes_at_times(two, q2, "linear", "extrapolate"), boxes_at_times(two, q2, "cubic", "extrapolate")):
        np.testing.assert_allclose(a, b, atol=1e-9)
    times = T0 + np.array([0, 510_000, 990_000, 1_500_000])
    cv = _constant_motion_track(times, np.array([3.0, 4.0, 0.0]), 0.2)
    qc = np.arange(T0, times[-1], 50_000)
    np.testing.assert_allclose(boxes_at_times(cv, qc, "cubic", "hold")[0], boxes_at_times(cv, qc, "linear", "hold")[0],
                               atol=1e-9)


def test_center_tangents_three_point_derivative() -> None:
    times = T0 + np.array([0, 400_000, 1_000_000])
    t = (times - T0) * 1e-6
    centers = np.stack([t ** 2, 3 * t, np.ones(3)], 1)           # x'' = 2, y' = 3
    np.testing.assert_allclose(center_tangents(times, centers), np.stack([2 * t, 3 * np.ones(3), np.zeros(3)], 1),
                               atol=1e-12)
    np.testing.assert_allclose(center_tangents(times[:2], centers[:2]), [[0.4, 3, 0], [0.4, 3, 0]], atol=1e-12)
    np.testing.assert_array_equal(center_tangents(times[:1], centers[:1]), np.zeros((1, 3)))


def test_options_and_track_checks() -> None:
    tr = _random_track(np.random.default_rng(4), 3, 0.1)
    with pytest.raises(FlowGTError, match="--interp"):
        boxes_at_times(tr, tr.times_us, "spline", "hold")
    with pytest.raises(FlowGTError, match="outside"):
        boxes_at_times(tr, tr.times_us, "linear", "freeze")
    with pytest.raises(ValueError, match="ascending"):
        Track(tr.times_us[::-1], tr.centers, tr.quats, tr.sizes)
    with pytest.raises(ValueError, match="quats"):
        Track(tr.times_us, tr.centers, tr.quats[:, :3], tr.sizes)
    with pytest.raises(ValueError, match="at least one"):
        Track(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)))


@pytest.mark.parametrize("method", ["linear", "cubic"])
def test_boxes_taken_from_a_whole_scene_equal_boxes_queried_per_sample(method: str) -> None:
    # build-infos interpolates every track at every sweep of a scene once (SweepBoxes) and takes each
    # sample's instances and window sweeps from that table: each box must equal a per-sample query,
    # bit for bit, and the per-track function too.
    rng = np.random.default_rng(7)
    tracks = [_random_track(rng, k, 0.5) for k in (1, 2, 7, 3, 12, 5)]
    scene_times = np.sort(T0 + rng.integers(-2 * HALF_S, 14 * HALF_S, 40))
    rows = np.array([4, 0, 2, 5])
    window = np.array([30, 29, 27, 26, 25, 3])                        # k = 0 (newest) first, as a window
    for outside in ("extrapolate", "hold"):
        table = PackedTracks.from_tracks(tracks, method).boxes_at(scene_times, method, outside)
        got = table.take(rows, window)
        want = PackedTracks.from_tracks([tracks[i] for i in rows], method).boxes_at(scene_times[window], method,
                                                                                    outside)
        assert got.source.shape == (4, 6)
        for g, w in zip(got, want):
            assert g.dtype == w.dtype and np.array_equal(g, w)
        for j, i in enumerate(rows):
            one = boxes_at_times(tracks[i], scene_times[window], method, outside)
            for g, w in zip(got, one):
                assert np.array_equal(g[j], w)
