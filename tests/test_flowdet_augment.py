"""Augmentation keeps every GT field consistent; the Dataset's draws are reproducible."""
from __future__ import annotations

import math

import numpy as np
import pytest

from nusc_flowgt.gtdb.boxes import points_in_box

from _gt_samples import make_synthetic_sample
from flowdet.augment import GlobalAug, apply_global_aug, augment_sample, transform_boxes
from flowdet.config import DataConfig
from flowdet.data import FlowDetDataset, ListSource, collate

AUGS = [GlobalAug(), GlobalAug(flip_x=True), GlobalAug(flip_y=True), GlobalAug(True, True, 0.3, 1.04),
        GlobalAug(False, True, -math.pi / 8, 0.95), GlobalAug(True, False, 0.1, 1.05)]


@pytest.fixture(scope="module")
def sample():  # type: ignore[no-untyped-def]
    return make_synthetic_sample(np.random.default_rng(7), num_objects=5, num_vanished=1, num_sweeps=8)


def _rectify(motions: np.ndarray, inst: np.ndarray, sweep: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    m = motions[inst, sweep].astype(np.float64)
    return np.einsum("nij,nj->ni", m[:, :3, :3], xyz) + m[:, :3, 3]


@pytest.mark.parametrize("aug", AUGS, ids=lambda a: f"fx{a.flip_x:d}fy{a.flip_y:d}a{a.angle:.2f}s{a.scale:.2f}")
def test_gt_rectified_points_land_in_augmented_keyframe_boxes(sample, aug: GlobalAug) -> None:  # type: ignore[no-untyped-def]
    out = apply_global_aug(sample, aug)
    fg = (out.instance >= 0) & out.flow_valid
    inst, sweep = out.instance[fg], out.sweep_index[fg].astype(np.int64)
    assert out.motion_valid[inst, sweep].all()
    xyz = out.points[fg, :3].astype(np.float64)
    rect = _rectify(out.motions, inst, sweep, xyz)
    assert points_in_box(rect, out.boxes[inst], margin=1e-3).all()
    # and before rectification each sweep's points lie in that sweep's augmented box
    for k in np.unique(sweep):
        sel = sweep == k
        assert points_in_box(xyz[sel], out.boxes_sweep[inst[sel], k], margin=1e-3).all()
    # flows are R p - p of the augmented transforms
    assert np.allclose(xyz + out.flow[fg], rect, atol=2e-4)
    # background flow stays 0
    assert np.all(out.flow[out.instance < 0] == 0)


@pytest.mark.parametrize("aug", AUGS[1:], ids=str)
def test_motions_stay_rigid_and_conjugated(sample, aug: GlobalAug) -> None:  # type: ignore[no-untyped-def]
    out = apply_global_aug(sample, aug)
    r = out.motions[..., :3, :3].astype(np.float64)
    assert np.allclose(r @ np.swapaxes(r, -1, -2), np.eye(3), atol=1e-5)
    assert np.allclose(np.linalg.det(r), 1.0, atol=1e-5)
    a = np.eye(4)
    a[:3, :3] = aug.matrix()
    assert np.allclose(out.motions, a @ sample.motions.astype(np.float64) @ np.linalg.inv(a), atol=1e-4)
    # invalid (identity) motions stay identity
    assert np.allclose(out.motions[~out.motion_valid], np.eye(4))


@pytest.mark.parametrize("aug", AUGS, ids=str)
def test_velocity_matches_the_augmented_box_track(sample, aug: GlobalAug) -> None:  # type: ignore[no-untyped-def]
    """The keyframe velocity (the build's centred difference of the neighbouring annotations, on
    constant-velocity tracks) is (c(t) - c(t - dt)) / dt of the box track; after augmentation the same holds."""
    out = apply_global_aug(sample, aug)
    m = out.instance_annotated
    from_track = (out.boxes_sweep[m, 0, :3] - out.boxes_sweep[m, 1, :3]) / 0.05
    assert np.allclose(out.velocity[m], from_track, atol=1e-3)
    assert np.isnan(out.boxes_sweep[:, 8:]).all()  # NaN sweeps stay NaN


def test_box_heading_under_flips_and_rotation() -> None:
    box = np.array([[1.0, 2.0, 0.5, 2.0, 4.0, 1.5, 0.3]])
    fx = transform_boxes(box, GlobalAug(flip_x=True).matrix())[0]          # y -> -y: yaw -> -yaw
    assert np.allclose(fx, [1.0, -2.0, 0.5, 2.0, 4.0, 1.5, -0.3])
    fy = transform_boxes(box, GlobalAug(flip_y=True).matrix())[0]          # x -> -x: yaw -> pi - yaw
    assert np.allclose(fy[:6], [-1.0, 2.0, 0.5, 2.0, 4.0, 1.5]) and np.isclose(fy[6], math.pi - 0.3)
    rs = transform_boxes(box, GlobalAug(angle=math.pi / 2, scale=2.0).matrix())[0]
    assert np.allclose(rs, [-4.0, 2.0, 1.0, 4.0, 8.0, 3.0, 0.3 + math.pi / 2])


def test_global_T_W_keeps_global_coordinates(sample) -> None:  # type: ignore[no-untyped-def]
    out = apply_global_aug(sample, GlobalAug(True, False, 0.2, 1.03))
    def to_global(s):  # type: ignore[no-untyped-def]
        return s.points[:, :3].astype(np.float64) @ s.global_T_W[:3, :3].T + s.global_T_W[:3, 3]
    assert np.allclose(to_global(out), to_global(sample), atol=1e-3)


def test_sampler_hook_runs_before_the_global_transform(sample) -> None:  # type: ignore[no-untyped-def]
    seen = []

    def sampler(s, rng):  # type: ignore[no-untyped-def]
        seen.append(s.points.copy())
        return s.replace(pasted=np.ones(len(s.instance_tokens), dtype=bool))

    out = augment_sample(sample, np.random.default_rng(0), sampler=sampler)
    assert np.array_equal(seen[0], sample.points)   # the sampler saw the untransformed sample
    assert out.pasted.all()


def test_dataset_draws_depend_only_on_seed_epoch_index(sample) -> None:  # type: ignore[no-untyped-def]
    ds = FlowDetDataset(ListSource([sample, sample]), DataConfig(), train=True, seed=5)
    a0 = ds[1]
    again = FlowDetDataset(ListSource([sample, sample]), DataConfig(), train=True, seed=5)[1]
    assert np.array_equal(a0.points, again.points)
    assert not np.array_equal(ds[0].points, a0.points)           # another index, another draw
    ds.set_epoch(1)
    assert not np.array_equal(ds[1].points, a0.points)           # another epoch, another draw
    plain = FlowDetDataset(ListSource([sample]), DataConfig(), train=False)[0]
    assert np.array_equal(plain.points, sample.points)


def test_collate_offsets_instances_and_pads_sweeps() -> None:
    rng = np.random.default_rng(2)
    s0 = make_synthetic_sample(rng, num_objects=2, token="a", num_background=5, points_per_sweep=3)
    s1 = make_synthetic_sample(rng, num_objects=3, token="b", num_background=5, points_per_sweep=3,
                               nsweeps=6, num_sweeps=4)
    b = collate([s0, s1])
    assert b.batch_size == 2 and b.tokens == ["a", "b"]
    assert b.motions.shape == (5, 10, 4, 4) and b.motion_valid.shape == (5, 10)
    assert not b.motion_valid[2:, 6:].any()
    n0 = len(s0.points)
    assert np.array_equal(b.instance[n0:].numpy(), np.where(s1.instance >= 0, s1.instance + 2, -1))
    assert np.array_equal(b.point_batch.numpy(), np.r_[np.zeros(n0), np.ones(len(s1.points))])
    assert b.inst_batch.tolist() == [0, 0, 1, 1, 1]
