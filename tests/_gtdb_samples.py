"""Hand-made :class:`Sample` objects for the GT-database tests: a known answer, GT from the real GT code.

The *known answer*: every object moves at a constant velocity in W and a constant yaw rate, so its box
at any time is known in closed form (:func:`box_at`, :func:`box_at_lag`); the tests compare what the
database stores (boxes, motions, point counts) against it.

The *scene* is made from it: each object is annotated at 2 Hz keyframes (a GLOBAL-frame
:class:`~nusc_flowgt.gt.interp.Track` through its closed-form boxes) and has ``points_per_sweep``
points drawn inside its closed-form box at every sweep where it exists (``|local| <= 0.475`` of each
size). Every GT array of the returned Sample (instance, segment, flow, flow_valid, motions,
motion_valid, boxes, boxes_sweep, box_source, dynamic flags) is what
:func:`nusc_flowgt.gt.compute_sample_gt` gives for those points and tracks with the build's default
:class:`~nusc_flowgt.gt.GTConfig`, assembled as :func:`_gt_samples.labelled_sample` assembles it; the
keyframe velocity is the devkit's ``box_velocity`` rule (:func:`_gt_samples.keyframe_velocity`). Linear
interpolation (and extrapolation) of a constant-velocity, constant-turn track is exact, so the GT
boxes equal the closed form within float rounding.

Annotations: an object is annotated at the keyframe, the one after it and, unless it appeared later,
enough before it to cover the window (its boxes are EXACT at sweep 0, INTERPOLATED before). An object
with ``first_sweep_missing = f`` appeared between sweeps ``f`` and ``f - 1``: it is annotated from the
first keyframe at which it exists (this one, for a window shorter than the keyframe interval), so with
``GTConfig().outside == "extrapolate"`` the GT gives it EXTRAPOLATED boxes (still the closed form)
with valid motions (``extrapolated_valid``) at every older sweep, and it has no points at sweeps ``>= f``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from _gt_samples import (KEYFRAME_INTERVAL_US, KEYFRAME_US, keyframe_track, keyframe_velocity, keyframes_before,
                         labelled_sample, random_global_T_W)

from nusc_flowgt.gtdb.entries import EntryBatch, extract_entries
from nusc_flowgt.gtdb.store import save_part, write_gtdb
from nusc_flowgt.sample import Sample

DT = 0.05  # s between sweeps
#: ``(4, 4)`` keyframe LIDAR_TOP frame in global of every sample (the tracks are GLOBAL, the boxes in W).
GLOBAL_T_W = random_global_T_W(np.random.default_rng(0))


@dataclass
class Obj:
    """One object: keyframe box and constant motion (velocity in W, m/s; yaw rate rad/s)."""

    center: tuple[float, float, float]
    size: tuple[float, float, float] = (2.0, 4.5, 1.6)   # w, l, h
    yaw: float = 0.0
    velocity: tuple[float, float] = (0.0, 0.0)
    yaw_rate: float = 0.0
    cls: str = "car"
    token: str = "inst"
    points_per_sweep: int = 20
    first_sweep_missing: int | None = None   # not there at sweeps >= this (appeared later): no points there


def pose(center: np.ndarray, yaw: float) -> np.ndarray:
    """4x4 yaw box pose."""
    c, s = np.cos(yaw), np.sin(yaw)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:3, 3] = center
    return t


def box_at_lag(o: Obj, lag_s: float) -> np.ndarray:
    """``(7,)`` closed-form box ``x, y, z, w, l, h, yaw`` in W of ``o`` at ``lag_s`` s before the keyframe
    (negative: after it)."""
    c = np.array(o.center, float) - np.array([o.velocity[0], o.velocity[1], 0.0]) * lag_s
    return np.array([*c, *o.size, o.yaw - o.yaw_rate * lag_s])


def box_at(o: Obj, k: int) -> np.ndarray:
    """(7,) closed-form box of ``o`` at sweep k (time lag ``k * DT``)."""
    return box_at_lag(o, k * DT)


def _annotated_keyframes(o: Obj, key_j: np.ndarray) -> np.ndarray:
    """The keyframes of ``key_j`` (``t + j * KEYFRAME_INTERVAL_US``) at which ``o`` exists: all of them, or
    with ``first_sweep_missing = f`` those no older than its sweep ``f - 1``."""
    if o.first_sweep_missing is None:
        return key_j
    if o.first_sweep_missing < 1:
        raise ValueError(f"{o.token}: first_sweep_missing must be >= 1 (annotated at the keyframe)")
    oldest_us = round((o.first_sweep_missing - 1) * DT * 1e6)
    return key_j[-key_j * KEYFRAME_INTERVAL_US <= oldest_us]


def make_sample(objs: list[Obj], nsweeps: int = 10, num_sweeps: int | None = None, token: str = "s0",
                scene: str = "scene-0001", background: np.ndarray | None = None,
                background_sweep: np.ndarray | None = None, seed: int = 0) -> Sample:
    """A sample with ``objs`` and optional background points ``(B, 3)`` in W in given sweeps ``(B,)``
    (each ``< num_sweeps``, and in no object's box with the GT's membership margins).

    ``nsweeps`` is the build's window ``K``; ``num_sweeps`` (default ``K``) sweeps really exist, sweep
    ``k`` at ``k * DT`` s before the keyframe. Points are ordered object by object, sweep by sweep, then
    the background. Raises ValueError if a background point is labelled as an object's.
    """
    rng = np.random.default_rng(seed)
    k_all = nsweeps
    s = k_all if num_sweeps is None else num_sweeps
    m = len(objs)
    sweep_times = KEYFRAME_US - np.round(np.arange(s) * DT * 1e6).astype(np.int64)   # (S,) us
    key_j = np.arange(-keyframes_before(float(KEYFRAME_US - sweep_times[-1]) * 1e-6), 2)
    tracks, velocity = [], np.zeros((m, 3))
    pts, sw = [], []
    for i, o in enumerate(objs):
        js = _annotated_keyframes(o, key_j)
        key_poses = np.stack([pose(b[:3], b[6]) for b in (box_at_lag(o, -j * KEYFRAME_INTERVAL_US * 1e-6)
                                                          for j in js)])
        tracks.append(keyframe_track(KEYFRAME_US + js * KEYFRAME_INTERVAL_US, key_poses, GLOBAL_T_W,
                                     np.array(o.size, float)))
        velocity[i] = keyframe_velocity(tracks[-1], js, token, GLOBAL_T_W)
        last = s if o.first_sweep_missing is None else min(s, o.first_sweep_missing)
        w, l_, h = o.size
        for k in range(last):
            b = box_at(o, k)
            bk = pose(b[:3], b[6])
            local = rng.uniform(-0.5, 0.5, size=(o.points_per_sweep, 3)) * [l_ * 0.95, w * 0.95, h * 0.95]
            pts.append(local @ bk[:3, :3].T + bk[:3, 3])
            sw.append(np.full(o.points_per_sweep, k))
    n_obj = sum(len(p) for p in pts)
    if background is not None:
        bg_sweep = np.asarray(background_sweep)
        if bg_sweep.size and bg_sweep.max() >= s:
            raise ValueError(f"background points in sweep {bg_sweep.max()}, the sample has {s}")
        pts.append(np.asarray(background, float).reshape(-1, 3))
        sw.append(bg_sweep)
    xyz = (np.concatenate(pts) if pts else np.zeros((0, 3))).astype(np.float32)          # (N, 3) W
    sweep = (np.concatenate(sw) if sw else np.zeros(0)).astype(np.uint8)                 # (N,)
    sample = labelled_sample(
        xyz, sweep, rng.uniform(0, 100, len(xyz)), sweep_times, GLOBAL_T_W, tracks, np.ones(m, bool), k_all,
        token=token, scene=scene, instance_tokens=[o.token for o in objs], instance_class=[o.cls for o in objs],
        velocity=velocity, num_lidar_pts=np.array([o.points_per_sweep for o in objs]),
        attribute=["vehicle.moving"] * m)
    if (sample.instance[n_obj:] >= 0).any():
        raise ValueError("a background point lies in an object's box (with the GT's membership margins)")
    return sample


def make_db(root, samples: list[Sample], margin: float = 0.1, min_points: int = 5,
            margin_below: float | None = None) -> None:
    """Write ``root/gtdb`` from ``samples`` (what build_gtdb does, without a build). ``margin_below`` None
    leaves ``build.box_margin_below`` out of the manifest (a database written before that field)."""
    parts = []
    (root / "parts").mkdir(parents=True, exist_ok=True)
    k = samples[0].nsweeps
    for i, s in enumerate(samples):
        p = root / "parts" / f"part-{i:06d}.npz"
        save_part(EntryBatch.concat([extract_entries(s, min_points)], k), p)
        parts.append(p)
    meta = {"config": {"split": "train", "min_points": min_points},
            "build": {"manifest_xxh3_128": "0" * 32, "config_sha256": "0" * 64, "nsweeps": k, "box_margin": margin},
            "counts": {"samples": len(samples)}}
    if margin_below is not None:
        meta["build"]["box_margin_below"] = margin_below
    write_gtdb(root / "gtdb", parts, k, meta)
