"""flowgt render: the figure's geometry by hand, then real PNGs of a synthetic build (size and content)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread
from typer.testing import CliRunner

from nusc_flowgt.io import BuildReader
from nusc_flowgt.render import (figure_size, heading_spread, instance_displacement, pick_sample,
                                pick_zoom_instances, render_sample)
from nusc_flowgt.sample import Sample

from _build_support import cached_build
from _gt_samples import make_synthetic_sample   # numpy only (no torch)


def _sample() -> Sample:
    return make_synthetic_sample(np.random.default_rng(3), num_objects=6, num_background=3000, extent=15.0,
                                 speed=(4.0, 12.0), static_fraction=0.34, points_per_sweep=60)


def test_figure_size_by_hand() -> None:
    # 2 variants x 6 in wide; 0.7 in title + 6 in main row + 2 zoom rows of 3 in; 100 dpi
    assert figure_size(2, 4, False) == (1200, 1270)
    assert figure_size(3, 3, True) == (1800, 1670)            # 2 zoom rows, + 4 in of features
    assert figure_size(2, 0, False) == (1200, 670)


def test_zoom_picks_the_fastest_dynamic_objects() -> None:
    s = _sample()
    disp = instance_displacement(s)
    # constant velocity in W: displacement over the window = speed * oldest lag (9 sweeps of 50 ms)
    speed = np.linalg.norm(s.velocity[:, :2], axis=1)
    assert np.allclose(disp, speed * 0.45, atol=1e-9)
    picked = pick_zoom_instances(s, n=3, min_points=1)
    dynamic = np.flatnonzero(s.instance_dynamic)
    assert picked == [int(i) for i in dynamic[np.argsort(-disp[dynamic])][:3]]


def test_heading_spread_shows_the_shadow_and_its_removal() -> None:
    s = _sample()
    for j in np.flatnonzero(s.instance_dynamic):
        mine = s.instance == j
        yaw, length, d = s.boxes[j, 6], s.boxes[j, 4], instance_displacement(s)[j]
        before = heading_spread(s.points[mine, :3], yaw)
        after = heading_spread(s.points[mine, :3] + s.flow[mine], yaw)
        assert after <= 0.94 * length + 1e-4                    # points drawn within +-0.47 l of the center
        # the smear adds the motion along the heading (the yaw rate turns the heading a little)
        assert before > after + 0.8 * d * abs(np.cos(0.4 * 0.45))


def test_render_synthetic_sample_png(tmp_path: Path) -> None:
    s = _sample()
    res = render_sample(s, tmp_path / "a" / "fig.png", predicted_flow=s.flow, view_range=25.0)
    img = imread(res.path)
    assert img.shape[:2] == (res.height_px, res.width_px) == figure_size(3, len(res.zoom_instances), False)[::-1]
    assert len(res.zoom_instances) == 4
    for sp in res.spreads:                                       # EMC, GT rectified, predicted (= GT here)
        assert sp[1] < sp[0] and sp[2] == sp[1]


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory, synthetic_mini: Path) -> Path:
    return cached_build(tmp_path_factory, synthetic_mini)


def test_render_built_sample_has_content(build: Path, tmp_path: Path) -> None:
    with BuildReader(build) as r:
        tok = pick_sample(r)
        s = r.read(tok)
        dyn_pts = [int(r.read(t).segment.__eq__(2).sum()) for t in r.sample_tokens("mini_val")]
    assert int((s.segment == 2).sum()) == max(dyn_pts)          # the sample with the most dynamic points
    ext = (-25.6, 25.6, -25.6, 25.6)
    feats = {"I0": np.random.default_rng(0).random((64, 64))}
    res = render_sample(s, tmp_path / "fig.png", feature_images=feats, feature_extent=ext)
    img = imread(res.path)[..., :3]
    assert img.shape[:2] == figure_size(2, len(res.zoom_instances), True)[::-1]
    assert len(res.zoom_instances) > 0
    non_white = np.any(img < 0.97, axis=2)
    assert non_white.mean() > 0.05                              # points, boxes, text
    colours = np.unique((img[non_white] * 31).astype(np.int32), axis=0)
    assert len(colours) > 100                                   # time-lag colours, not a blank frame
    # the EMC and GT-rectified main panels differ where the shadow was
    top = int(res.height_px * 0.06), int(res.height_px * 0.5)
    emc, rect = img[top[0]:top[1], :res.width_px // 2], img[top[0]:top[1], res.width_px // 2:]
    assert np.abs(emc - rect).sum(axis=2).mean() > 0.005
    assert all(sp[1] < sp[0] for sp in res.spreads)


def test_cli_writes_png(build: Path, tmp_path: Path) -> None:
    from cli.flowgt import app

    out = tmp_path / "cli.png"
    res = CliRunner().invoke(app, ["render", "--build", str(build), "--png", str(out), "--zoom", "2"])
    assert res.exit_code == 0, res.output
    assert out.is_file() and "wrote" in res.output and "spread along its heading" in res.output
    assert imread(out).shape[:2] == figure_size(2, 2, False)[::-1]
