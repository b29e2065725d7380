"""flowdet eval and report: pooled flow metrics checked point by point, then the whole command on a build."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from nusc_flowgt.constants import DETECTION_CLASSES, Segment
from nusc_flowgt.io import BuildReader

from _build_support import cached_build
from _gt_samples import make_synthetic_sample
from flowdet.config import apply_overrides, tiny_config
from flowdet.data import ListSource, collate
from flowdet.evaluate import in_range_mask, run_model
from flowdet.predict import load_run
from flowdet.train import train


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A barely trained tiny model (2 steps): eval must work whatever the model's quality."""
    rng = np.random.default_rng(7)
    samples = [make_synthetic_sample(rng, token=f"t{i}", num_objects=4, num_background=600) for i in range(2)]
    cfg = apply_overrides(tiny_config(), ["train.epochs=1", "train.batch_size=1", "model.score_threshold=0.0",
                                          "model.max_detections=100"])
    out = tmp_path_factory.mktemp("run") / "run"
    train(cfg, ListSource(samples), out, max_steps=2, progress=False)
    return out


def test_pooled_flow_metrics_point_by_point(run: Path) -> None:
    """Zero-flow EPE = mean ||o_gt||, model EPE = mean ||o_pred - o_gt||, over in-range valid points."""
    rng = np.random.default_rng(11)
    samples = [make_synthetic_sample(rng, token=f"e{i}", num_objects=5, num_background=800, extent=30.0,
                                     num_vanished=1) for i in range(3)]
    _, model = load_run(run)
    flow, det = run_model(model, ListSource(samples), batch_size=2)
    gt, pred, seg, past, lag, xy = [], [], [], [], [], []
    for s in samples:
        with torch.no_grad():
            o = model(collate([s])).full_flow(len(s.points)).numpy()
        keep = in_range_mask(model.cfg, s.points) & s.flow_valid
        gt.append(s.flow[keep])
        pred.append(o[keep])
        seg.append(s.segment[keep])
        past.append(s.sweep_index[keep] > 0)
        lag.append(s.points[keep, 4])
        xy.append(s.points[keep, :2])
    gt_a, pred_a, seg_a, past_a = np.concatenate(gt), np.concatenate(pred), np.concatenate(seg), np.concatenate(past)
    lag_a, xy_a = np.concatenate(lag).astype(np.float64), np.concatenate(xy)
    assert 0 < flow.zero_flow.overall.count == len(gt_a) < sum(len(s.points) for s in samples)
    norm = np.linalg.norm(gt_a.astype(np.float64), axis=1)
    assert flow.zero_flow.overall.epe == pytest.approx(norm.mean(), rel=1e-9)
    dyn = seg_a == Segment.DYNAMIC_FG
    assert dyn.sum() > 0
    assert flow.zero_flow.by_segment[Segment.DYNAMIC_FG].epe == pytest.approx(norm[dyn].mean(), rel=1e-9)
    epe = np.linalg.norm(pred_a.astype(np.float64) - gt_a, axis=1)
    assert flow.model.overall.epe == pytest.approx(epe.mean(), rel=1e-5)
    # the same without the keyframe sweep's points (GT 0 there): the zero-flow dynamic EPE rises
    dyn_past = dyn & past_a
    assert 0 < dyn_past.sum() < dyn.sum()
    assert norm[dyn_past].mean() > norm[dyn].mean()
    # the headline dynamic EPE is that number, kept inside each FlowMetrics
    assert flow.zero_flow.dynamic_past.epe == pytest.approx(norm[dyn_past].mean(), rel=1e-9)
    assert flow.model.headline_dynamic.epe == pytest.approx(epe[dyn_past].mean(), rel=1e-5)
    # av2 three-way in the 35 m box, recomputed: foreground split by ||o_gt|| / lag >= 0.5 m/s
    moving = lag_a >= 1e-3
    fast = np.zeros_like(norm, dtype=bool)
    fast[moving] = norm[moving] / lag_a[moving] >= 0.5
    box = moving & (np.abs(xy_a[:, 0]) < 35) & (np.abs(xy_a[:, 1]) < 35)
    fg = seg_a != Segment.BACKGROUND
    a = flow.zero_flow.av2_box
    assert a is not None and a.count_fd == int((box & fg & fast).sum()) > 0
    assert a.count_bs == int((box & ~fg).sum()) and a.count_fs == int((box & fg & ~fast).sum())
    assert a.epe_fd == pytest.approx(norm[box & fg & fast].mean(), rel=1e-9)
    assert flow.model.av2_box.epe_fs == pytest.approx(epe[box & fg & ~fast].mean(), rel=1e-5)
    assert flow.model.av2.count_fd == int((moving & fg & fast).sum())
    # detection inputs: one entry per sample, GT only inside the BEV range
    assert len(det.gt_boxes) == len(det.pred_boxes) == len(samples) == len(det.results)
    lim = model.cfg.grid.point_range
    for g in det.gt_boxes:
        assert np.all((g[:, 0] >= lim[0]) & (g[:, 0] < lim[3]) & (g[:, 1] >= lim[1]) & (g[:, 1] < lim[4]))
    assert sum(len(g) for g in det.gt_boxes) < sum(int(s.instance_annotated.sum()) for s in samples)


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory, synthetic_mini: Path) -> Path:
    return cached_build(tmp_path_factory, synthetic_mini)


def test_eval_and_report_cli(run: Path, build: Path, synthetic_mini: Path, tmp_path: Path) -> None:
    from cli.flowdet import app

    ev = tmp_path / "ev"
    res = CliRunner().invoke(app, ["eval", "--run", str(run), "--shards", str(build), "--dataroot",
                                   str(synthetic_mini), "--out", str(ev), "--quiet", "--rel-eps", "1e-10"])
    assert res.exit_code == 0, res.output
    assert "zero flow (EMC)" in res.output and "nuScenes mAP (devkit, center-distance matching)" in res.output
    assert "EPE dynamic_fg, keyframe sweep left out (m)" in res.output
    assert "EPE dynamic_fg, keyframe sweep included (m)" in res.output and "EPE 3-way, av2" in res.output
    assert "mAP by 3D IoU" in res.output
    res_eval_output = res.output
    m = json.loads((ev / "metrics.json").read_text())
    assert m["split"] == "mini_val" and set(m["flow"]) >= {"model", "zero_flow"}
    for side in ("model", "zero_flow"):
        assert set(m["flow"][side]) == {"overall", "by_segment", "threeway", "bucketed", "dynamic_fg_past_sweeps",
                                        "av2_threeway", "av2_threeway_box", "bucketed_ref_lag", "rel_eps"}
        assert set(m["flow"][side]["by_segment"]) == {"background", "static_fg", "dynamic_fg"}
        assert m["flow"][side]["rel_eps"] == 1e-10
        assert m["flow"][side]["av2_threeway_box"]["box_half_size_m"] == 35.0
        assert m["flow"][side]["bucketed_ref_lag"]["reference_lag_s"] == pytest.approx(0.1)
        # the headline leaves the keyframe sweep out (GT 0 there), so it is above the whole segment's
        assert m["flow"][side]["dynamic_fg_past_sweeps"]["count"] < m["flow"][side]["by_segment"]["dynamic_fg"]["count"]
    iou = m["detection"]["iou"]
    assert set(iou["classes"]) == set(DETECTION_CLASSES) and "mAP" in iou
    nus = m["detection"]["nuscenes"]
    assert 0.0 <= nus["mean_ap"] <= 1.0 and 0.0 <= nus["nd_score"] <= 1.0
    assert set(nus["label_aps"]) == set(DETECTION_CLASSES) and set(nus["tp_errors"]) >= {"trans_err", "vel_err"}

    # the zero-flow baseline, recomputed from the build: mean ||o_gt|| over in-range valid points
    cfg, _ = load_run(run)
    with BuildReader(build) as r:
        tokens = r.sample_tokens("mini_val")
        norms, dyn = [], []
        for t in tokens:
            s = r.read(t)
            keep = in_range_mask(cfg, s.points) & s.flow_valid
            norms.append(np.linalg.norm(s.flow[keep].astype(np.float64), axis=1))
            dyn.append(s.segment[keep] == Segment.DYNAMIC_FG)
    n, d = np.concatenate(norms), np.concatenate(dyn)
    z = m["flow"]["zero_flow"]
    assert z["overall"]["count"] == n.size and z["overall"]["EPE"] == pytest.approx(n.mean(), rel=1e-9)
    assert z["by_segment"]["dynamic_fg"]["EPE"] == pytest.approx(n[d].mean(), rel=1e-9)
    assert sorted(json.loads((ev / "results_nusc.json").read_text())["results"]) == sorted(tokens)
    for png in ("pr_curves.png", "epe_vs_speed.png"):
        assert (ev / png).stat().st_size > 10_000

    report = tmp_path / "rep" / "report.md"
    res = CliRunner().invoke(app, ["report", "--eval", str(ev), "--png", str(ev / "pr_curves.png"),
                                   "--out", str(report)])
    assert res.exit_code == 0, res.output
    assert str(report.resolve()) in res.output.replace("\n", "")
    text = report.read_text()
    assert "zero flow (EMC)" in text and "NDS" in text
    # both detection mAPs are named for what they are
    assert "mAP by 3D IoU" in text and "nuScenes mAP" in text and "center distance" in text
    # the verdict on the flow follows the headline numbers (dynamic points, keyframe sweep left out)
    dm = m["flow"]["model"]["dynamic_fg_past_sweeps"]["EPE"]
    dz = m["flow"]["zero_flow"]["dynamic_fg_past_sweeps"]["EPE"]
    verdict = "beats zero flow" if dm < dz else "no better than zero flow"
    assert verdict in text and verdict in res_eval_output
    assert "dynamic points of the sweeps before the keyframe" in text
    # the eval's plots appear once each, though pr_curves.png was also given with --png
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert sorted(Path(p).name for p in links) == ["epe_vs_speed.png", "pr_curves.png"]
    assert all((report.parent / p).is_file() for p in links)


def test_flow_verdict_says_plainly_when_the_model_is_no_better_than_zero_flow() -> None:
    from flowdet.report import flow_verdict

    def side(epe: float, count: int = 10) -> dict:
        return {"by_segment": {"dynamic_fg": {"EPE": epe, "count": count}}}

    assert "no better than zero flow" in flow_verdict(side(0.8), side(0.8))
    assert "no better than zero flow" in flow_verdict(side(0.9), side(0.8))
    assert "beats zero flow" in flow_verdict(side(0.2), side(0.8)) and "75 % lower" in flow_verdict(side(0.2), side(0.8))
    assert "not compared" in flow_verdict(side(float("nan"), 0), side(float("nan"), 0))



def test_eval_without_a_single_detection_skips_the_devkit_with_a_note(run: Path, build: Path,
                                                                     synthetic_mini: Path, tmp_path: Path) -> None:
    """The devkit's DetectionEval fails on a result file without boxes: eval says why and goes on."""
    import shutil

    from cli.flowdet import app

    quiet_run = tmp_path / "run"
    shutil.copytree(run, quiet_run)
    cfg = json.loads((quiet_run / "config.json").read_text())
    cfg["model"]["score_threshold"] = 1.01            # sigmoid scores never reach it: no detection at all
    (quiet_run / "config.json").write_text(json.dumps(cfg))
    ev = tmp_path / "ev"
    res = CliRunner().invoke(app, ["eval", "--run", str(quiet_run), "--shards", str(build), "--dataroot",
                                   str(synthetic_mini), "--out", str(ev), "--quiet"])
    assert res.exit_code == 0, res.output
    assert "no detection above model.score_threshold (1.01)" in res.output
    m = json.loads((ev / "metrics.json").read_text())
    assert m["detection"]["nuscenes"] is None and "no detection" in m["detection"]["nuscenes_note"]
    assert all(len(v) == 0 for v in json.loads((ev / "results_nusc.json").read_text())["results"].values())
    assert "no detection above" in (ev / "metrics.md").read_text()
