"""SequenceGTSampler on hand-made samples with known trajectories."""
from __future__ import annotations

import numpy as np
import pytest
from _gtdb_samples import DT, Obj, box_at, make_db, make_sample, pose

from nusc_flowgt.constants import BoxSource, Segment
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.gtdb import GTDatabase, SequenceGTSampler, bev_overlap, points_in_box

MARGIN = 0.1

SOURCE_OBJS = [
    Obj((12.0, 3.0, -1.0), velocity=(10.0, 0.0), token="car-fast", points_per_sweep=30),
    Obj((-8.0, 14.0, -1.2), yaw=1.1, velocity=(2.0, 4.0), yaw_rate=0.6, token="car-turn", points_per_sweep=25),
    Obj((20.0, -12.0, -0.5), size=(3.0, 11.0, 3.2), yaw=-0.4, token="bus-parked", cls="bus"),
    Obj((-15.0, -6.0, -1.0), size=(0.7, 0.7, 1.8), velocity=(0.0, 1.4), token="ped", cls="pedestrian"),
]


@pytest.fixture(scope="module")
def db(tmp_path_factory: pytest.TempPathFactory) -> GTDatabase:
    root = tmp_path_factory.mktemp("gtdb")
    make_db(root, [make_sample(SOURCE_OBJS, token="src", seed=3)], margin=MARGIN)
    return GTDatabase(root)


def empty_target(nsweeps: int = 10, num_sweeps: int | None = None) -> object:
    """A target sample with one far-away parked car and sparse ground points."""
    rng = np.random.default_rng(7)
    bg = np.c_[rng.uniform(-40, 40, (400, 2)), np.full(400, -1.8)]
    sweeps = nsweeps if num_sweeps is None else num_sweeps      # ground points only in sweeps the sample has
    return make_sample([Obj((45.0, 45.0, -1.0), token="tgt-car")], nsweeps=nsweeps, num_sweeps=num_sweeps,
                       token="tgt", background=bg, background_sweep=rng.integers(0, sweeps, 400), seed=11)


def pasted_view(a, j):
    """Points (mask) of the pasted instance with global index ``j``."""
    return a.instance == j


@pytest.mark.parametrize("yaw_range", [0.0, np.pi])
def test_flow_lands_pasted_points_in_their_keyframe_box(db: GTDatabase, yaw_range: float) -> None:
    tgt = empty_target()
    sampler = SequenceGTSampler(db, {"car": 2, "bus": 1, "pedestrian": 1}, min_points=5, yaw_range=yaw_range)
    a = sampler(tgt, np.random.default_rng(0))
    m0 = len(tgt.instance_tokens)
    assert a.pasted.tolist() == [False] + [True] * (len(a.instance_tokens) - m0)
    # Without rotation all four fit; rotated about the sensor, two may land on each other.
    assert len(a.instance_tokens) == m0 + 4 if yaw_range == 0 else len(a.instance_tokens) >= m0 + 3
    for j in range(m0, len(a.instance_tokens)):
        sel = pasted_view(a, j) & a.flow_valid
        assert sel.sum() >= 5
        rectified = a.points[sel, :3].astype(np.float64) + a.flow[sel]
        assert points_in_box(rectified, a.boxes[j], MARGIN + 1e-4).all()
        # Each sweep's points lie in that sweep's box, and R_new maps the box at k onto the keyframe box.
        for k in range(a.nsweeps):
            pk = pasted_view(a, j) & (a.sweep_index == k)
            if not pk.any():
                continue
            assert points_in_box(a.points[pk], a.boxes_sweep[j, k], MARGIN + 1e-4).all()
            bk = pose(a.boxes_sweep[j, k, :3], a.boxes_sweep[j, k, 6])
            b0 = pose(a.boxes[j, :3], a.boxes[j, 6])
            np.testing.assert_allclose(a.motions[j, k].astype(np.float64) @ bk, b0, atol=1e-4)


def test_pasted_fields_follow_the_source(db: GTDatabase) -> None:
    tgt = empty_target()
    a = SequenceGTSampler(db, {"car": 2, "bus": 1, "pedestrian": 1})(tgt, np.random.default_rng(1))
    src = make_sample(SOURCE_OBJS, token="src", seed=3)
    m0 = len(tgt.instance_tokens)
    for j in range(m0, len(a.instance_tokens)):
        i = src.instance_tokens.index(a.instance_tokens[j])
        # yaw_range 0: the source pose is kept, boxes and velocities are the source's.
        np.testing.assert_allclose(a.boxes[j], src.boxes[i], atol=1e-9)
        np.testing.assert_allclose(a.boxes_sweep[j], src.boxes_sweep[i], atol=1e-9)
        np.testing.assert_allclose(a.velocity[j], src.velocity[i], atol=1e-6)
        assert a.instance_class[j] == src.instance_class[i]
        assert a.instance_dynamic[j] == src.instance_dynamic[i] and a.instance_annotated[j]
        assert np.array_equal(a.box_source[j], src.box_source[i])
        want_seg = Segment.DYNAMIC_FG if src.instance_dynamic[i] else Segment.STATIC_FG
        assert np.all(a.segment[a.instance == j] == want_seg)
        # Same points as the source (matched by their unique intensities), same flows and sweeps.
        got = np.c_[a.points[a.instance == j], a.flow[a.instance == j], a.sweep_index[a.instance == j]]
        ref = np.c_[src.points[src.instance == i], src.flow[src.instance == i], src.sweep_index[src.instance == i]]
        got, ref = got[np.argsort(got[:, 3])], ref[np.argsort(ref[:, 3])]
        np.testing.assert_allclose(got, ref, atol=2e-5)
    # Scene instances are untouched and come first.
    assert a.instance_tokens[:m0] == tgt.instance_tokens
    np.testing.assert_array_equal(a.boxes[:m0], tgt.boxes)


def test_rotated_paste_rotates_velocity_and_keeps_range(db: GTDatabase) -> None:
    tgt = empty_target()
    a = SequenceGTSampler(db, {"car": 2}, yaw_range=np.pi)(tgt, np.random.default_rng(5))
    src = make_sample(SOURCE_OBJS, token="src", seed=3)
    for j in np.flatnonzero(a.pasted):
        i = src.instance_tokens.index(a.instance_tokens[j])
        np.testing.assert_allclose(np.linalg.norm(a.velocity[j]), np.linalg.norm(src.velocity[i]), rtol=1e-5)
        rel_new = np.arctan2(a.velocity[j, 1], a.velocity[j, 0]) - a.boxes[j, 6]
        rel_src = np.arctan2(src.velocity[i, 1], src.velocity[i, 0]) - src.boxes[i, 6]
        assert abs(np.angle(np.exp(1j * (rel_new - rel_src)))) < 1e-5
        np.testing.assert_allclose(np.linalg.norm(a.boxes[j, :2]), np.linalg.norm(src.boxes[i, :2]), rtol=1e-9)
        np.testing.assert_allclose(a.boxes[j, 2], src.boxes[i, 2], atol=1e-9)


def test_object_colliding_only_along_its_trajectory_is_rejected(tmp_path) -> None:
    # Source: a car at 10 m/s along +x; at sweep 6 (0.3 s back) it was 3 m behind its keyframe box.
    mover = Obj((0.0, 0.0, -1.0), velocity=(10.0, 0.0), token="mover")
    make_db(tmp_path, [make_sample([mover], token="src")], margin=MARGIN)
    db = GTDatabase(tmp_path)
    # Target: a parked car 7.5 m behind the mover's keyframe center (free at the keyframe).
    parked = Obj((-7.5, 0.0, -1.0), token="parked")
    tgt = make_sample([parked], token="tgt")
    kf = np.array(box_at(mover, 0))
    assert not bev_overlap(kf, tgt.boxes[0], MARGIN)            # no collision at the keyframe...
    k_hit = next(k for k in range(10) if bev_overlap(box_at(mover, k), tgt.boxes_sweep[0, k], MARGIN))
    assert k_hit > 0                                            # ...but at an older sweep
    sampler = SequenceGTSampler(db, {"car": 1}, nsweeps=10)
    a = sampler(tgt, np.random.default_rng(0))
    assert not a.pasted.any() and len(a.instance_tokens) == 1
    np.testing.assert_array_equal(a.points, tgt.points)
    # With a training window that ends before the colliding sweep, the same entry is pasted.
    b = SequenceGTSampler(db, {"car": 1}, nsweeps=k_hit)(tgt, np.random.default_rng(0))
    assert b.pasted.tolist() == [False, True]


def test_two_candidates_crossing_at_one_sweep_paste_once(tmp_path) -> None:
    # Two movers of different scenes whose trajectories cross the same place at sweep 5 only.
    a_obj = Obj((2.5, 0.0, -1.0), velocity=(10.0, 0.0), token="east")      # at k=5: x = 0
    b_obj = Obj((0.0, 2.5 + 2.0, -1.0), yaw=np.pi / 2, velocity=(0.0, 10.0), token="north")
    make_db(tmp_path, [make_sample([a_obj], token="s1"), make_sample([b_obj], token="s2", scene="scene-0002")],
            margin=MARGIN)
    db = GTDatabase(tmp_path)
    assert not bev_overlap(box_at(a_obj, 0), box_at(b_obj, 0), MARGIN)
    assert any(bev_overlap(box_at(a_obj, k), box_at(b_obj, k), MARGIN) for k in range(10))
    tgt = make_sample([Obj((40.0, 40.0, -1.0), token="far")], token="tgt")
    out = SequenceGTSampler(db, {"car": 2})(tgt, np.random.default_rng(0))
    assert int(out.pasted.sum()) == 1


def test_scene_points_inside_pasted_boxes_are_removed_per_sweep(tmp_path) -> None:
    mover = Obj((0.0, 0.0, -1.0), velocity=(10.0, 0.0), token="mover", points_per_sweep=15)
    make_db(tmp_path, [make_sample([mover], token="src")], margin=MARGIN)
    db = GTDatabase(tmp_path)
    c0 = box_at(mover, 0)[:3]
    c6 = box_at(mover, 6)[:3]                   # 3 m behind
    # Background points: at the sweep-6 box center in sweep 6 (inside -> removed) and in sweep 0
    # (the box is elsewhere then -> kept); at the keyframe center in sweep 0 (removed); a far one (kept).
    bg = np.array([c6, c6, c0, [30.0, 30.0, -1.8]])
    bg_sweep = np.array([6, 0, 0, 3])
    tgt = make_sample([Obj((40.0, -40.0, -1.0), token="far")], token="tgt", background=bg, background_sweep=bg_sweep)
    a = SequenceGTSampler(db, {"car": 1})(tgt, np.random.default_rng(0))
    assert a.pasted.tolist() == [False, True]
    n_pasted = int((a.instance == 1).sum())
    assert n_pasted == 150
    assert a.points.shape[0] == tgt.points.shape[0] - 2 + n_pasted
    scene = a.instance != 1
    kept_bg = a.points[scene & (a.instance == -1), :3]
    kept_bg_sweep = a.sweep_index[scene & (a.instance == -1)]
    assert {(tuple(np.round(p.astype(np.float64), 3)), int(k)) for p, k in zip(kept_bg, kept_bg_sweep)} == {
        (tuple(np.round(c6, 3)), 0), ((30.0, 30.0, -1.8), 3)}
    # No scene point is left inside a pasted box at its own sweep.
    for k in range(10):
        sk = scene & (a.sweep_index == k)
        assert not points_in_box(a.points[sk], a.boxes_sweep[1, k], MARGIN).any()


@pytest.mark.parametrize("margin_below", [0.0, None])
def test_ground_under_a_pasted_box_stays_with_the_builds_margin_below(tmp_path, margin_below: float | None) -> None:
    """Scene points are removed by the build's membership rule: the margin on the sides and the top, the
    build's ``box_margin_below`` under the bottom (a database without it: ``box_margin`` there too)."""
    parked = Obj((0.0, 0.0, -1.0), token="parked", points_per_sweep=10)     # l 4.5, w 2, h 1.6: z -1.8 .. -0.2
    make_db(tmp_path, [make_sample([parked], token="src")], margin=MARGIN, margin_below=margin_below)
    db = GTDatabase(tmp_path)
    assert (db.box_margin, db.box_margin_below) == (MARGIN, MARGIN if margin_below is None else margin_below)
    bg = np.array([[0.0, 0.0, -1.8 - 0.05],         # 5 cm under the bottom face
                   [2.25 + 0.05, 0.0, -1.0],        # 5 cm outside the front face
                   [0.0, -1.0 - 0.05, -1.0],        # 5 cm outside a side face
                   [0.0, 0.0, -0.2 + 0.05],         # 5 cm above the top face
                   [30.0, 30.0, -1.8]])             # far away
    tgt = make_sample([Obj((40.0, -40.0, -1.0), token="far")], token="tgt", background=bg,
                      background_sweep=np.zeros(len(bg), int))
    a = SequenceGTSampler(db, {"car": 1})(tgt, np.random.default_rng(0))
    assert a.pasted.tolist() == [False, True]
    kept = {tuple(np.round(p.astype(np.float64), 3)) for p in a.points[a.instance == -1, :3]}
    under = tuple(np.round(bg[0], 3))
    assert kept == ({under, (30.0, 30.0, -1.8)} if margin_below == 0.0 else {(30.0, 30.0, -1.8)})
    # the sampler's own margins can still be set
    b = SequenceGTSampler(db, {"car": 1}, margin_below=0.1)(tgt, np.random.default_rng(0))
    assert {tuple(np.round(p.astype(np.float64), 3)) for p in b.points[b.instance == -1, :3]} == {(30.0, 30.0, -1.8)}


def test_nsweeps_three_pastes_only_the_first_three_sweeps(db: GTDatabase) -> None:
    tgt = empty_target()
    a = SequenceGTSampler(db, {"car": 2, "bus": 1}, nsweeps=3)(tgt, np.random.default_rng(2))
    pasted_pts = np.isin(a.instance, np.flatnonzero(a.pasted))
    assert pasted_pts.sum() > 0
    assert a.sweep_index[pasted_pts].max() < 3
    for j in np.flatnonzero(a.pasted):
        assert not a.motion_valid[j, 3:].any() and a.motion_valid[j, :3].all()
        assert np.isnan(a.boxes_sweep[j, 3:]).all() and (a.box_source[j, 3:] == BoxSource.NONE).all()
        np.testing.assert_array_equal(a.motions[j, 3:], np.broadcast_to(np.eye(4), (7, 4, 4)))
        i = db.instance_tokens.tolist().index(a.instance_tokens[j])
        assert (a.instance == j).sum() == db[i].num_points_sweep[0, :3].sum()


def test_scene_start_sample_gets_only_its_sweeps(db: GTDatabase) -> None:
    tgt = empty_target(num_sweeps=1)
    a = SequenceGTSampler(db, {"car": 1})(tgt, np.random.default_rng(0))
    j = int(np.flatnonzero(a.pasted)[0])
    assert set(a.sweep_index[a.instance == j].tolist()) == {0}


def test_time_lags_of_pasted_points_are_the_target_sweeps(db: GTDatabase) -> None:
    tgt = empty_target()
    tgt.points[:, 4] = tgt.sweep_index * (DT + 0.002)      # a target with slightly longer sweep gaps
    a = SequenceGTSampler(db, {"car": 2})(tgt, np.random.default_rng(0))
    pasted_pts = np.isin(a.instance, np.flatnonzero(a.pasted))
    np.testing.assert_allclose(a.points[pasted_pts, 4], a.sweep_index[pasted_pts] * (DT + 0.002), atol=1e-6)


def test_seeded_generator_is_deterministic(db: GTDatabase) -> None:
    tgt = empty_target()
    sampler = SequenceGTSampler(db, {"car": 1, "bus": 1, "pedestrian": 1}, yaw_range=np.pi)
    a = sampler(tgt, np.random.default_rng(42))
    b = sampler(tgt, np.random.default_rng(42))
    for f in ("points", "sweep_index", "instance", "segment", "flow", "flow_valid", "motions", "boxes",
              "boxes_sweep", "velocity", "pasted"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert a.instance_tokens == b.instance_tokens
    others = [sampler(tgt, np.random.default_rng(s)) for s in range(5)]
    assert any(not np.array_equal(o.boxes, a.boxes) for o in others)


def test_fill_counts_existing_objects(db: GTDatabase) -> None:
    tgt = make_sample([Obj((45.0, 45.0, -1.0), token="t1"), Obj((-45.0, 45.0, -1.0), token="t2")], token="tgt")
    a = SequenceGTSampler(db, {"car": 3}, fill=True)(tgt, np.random.default_rng(0))
    assert int(a.pasted.sum()) == 1
    b = SequenceGTSampler(db, {"car": 2}, fill=True)(tgt, np.random.default_rng(0))
    assert not b.pasted.any()


def test_min_points_and_existing_instances_filter_candidates(db: GTDatabase) -> None:
    # The pedestrian has 20 points a sweep: with min_points above 20 * 2 and nsweeps 2 it is no candidate.
    tgt = empty_target()
    a = SequenceGTSampler(db, {"pedestrian": 1}, min_points=41, nsweeps=2)(tgt, np.random.default_rng(0))
    assert not a.pasted.any()
    b = SequenceGTSampler(db, {"pedestrian": 1}, min_points=40, nsweeps=2)(tgt, np.random.default_rng(0))
    assert b.pasted.sum() == 1
    # An instance already in the sample is never pasted again.
    src = make_sample(SOURCE_OBJS, token="src2", seed=3)
    c = SequenceGTSampler(db, {"car": 2, "bus": 1, "pedestrian": 1})(src, np.random.default_rng(0))
    assert not c.pasted.any()


def test_bad_class_counts_are_user_errors(db: GTDatabase) -> None:
    with pytest.raises(FlowGTError, match="unknown classes"):
        SequenceGTSampler(db, {"cars": 2})
    with pytest.raises(FlowGTError, match=">= 0"):
        SequenceGTSampler(db, {"car": -1})


def test_sample_of_a_shorter_build_gets_its_own_window(db: GTDatabase) -> None:
    # A 10-sweep database serves a sample of a 3-sweep build: the pasted rows have the sample's K.
    tgt = empty_target(nsweeps=3)
    a = SequenceGTSampler(db, {"car": 2})(tgt, np.random.default_rng(0))
    assert a.pasted.sum() == 2 and a.motions.shape[1:] == (3, 4, 4) and a.boxes_sweep.shape[1] == 3
    assert a.sweep_index[np.isin(a.instance, np.flatnonzero(a.pasted))].max() == 2
