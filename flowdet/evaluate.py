"""``flowdet eval``: scene flow of the Point Head and detection of a trained run on one split of a build.

* **Scene flow** (docs/design.md section 6; :mod:`nusc_flowgt.metrics.flow`): the model's predicted
  flow (the Point Head's offset where it predicts "dynamic", 0 elsewhere: what the BEV
  rectification uses) against the GT rectification offsets, on the points inside the model's
  point range with valid GT, pooled over the split. The **zero-flow** baseline (plain EMC, every
  offset 0) is scored on exactly the same points, in the same table. The headline dynamic EPE is
  the one without the keyframe sweep's points (their GT flow is 0 by definition); the av2 three-way
  EPE (per-point speed, and in the 35 m box) and the bucketed EPE at 0.1 s flows are reported too.
* **Detection by 3D IoU** (:func:`nusc_flowgt.metrics.evaluate_iou_ap`, thresholds of docs/design.md
  section 6), in W: the annotated keyframe boxes with at least one LiDAR point and a center inside
  the model's BEV range, against every decoded detection.
* **Detection by the devkit** when a dataroot is given: the detections in the global frame as a
  nuScenes result file, scored by ``nuscenes.eval.detection.evaluate.DetectionEval`` with the
  ``detection_cvpr_2019`` config (center-distance matching, its own class ranges): mAP, NDS,
  per-class AP and TP errors.

Writes ``metrics.json``, ``metrics.md``, ``results_nusc.json`` and two plots (``pr_curves.png``:
precision-recall per class; ``epe_vs_speed.png``: EPE against GT point speed) into the output folder.
"""
from __future__ import annotations

import contextlib
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from nusc_flowgt.constants import DETECTION_CLASSES
from nusc_flowgt.errors import FlowGTError
from nusc_flowgt.lock import FolderLock
from nusc_flowgt.metrics import (IOU_THRESHOLDS, REL_EPS, FlowAccumulator, FlowMetrics, IoUAPMetrics,
                                 evaluate_iou_ap, point_class_group, point_speed)
from nusc_flowgt.metrics.flow import ClassGroup, REPORTED_GROUPS
from nusc_flowgt.progress import progress_bar
from nusc_flowgt.sample import Sample

from flowdet.config import FlowDetConfig
from flowdet.data import BuildSource, FlowDetDataset, SampleSource, collate
from flowdet.model import FlowDet
from flowdet.predict import RESULT_META, detections_to_nusc, load_run
from flowdet.report import (IOU_MAP_MEANING, IOU_MAP_NAME, DEVKIT_MAP_NAME, devkit_md, flow_comparison_md,
                            flow_verdict, iou_md)

#: The devkit's detection config used for mAP / NDS.
DEVKIT_CONFIG = "detection_cvpr_2019"


def _json_safe(x: Any) -> Any:
    """Nested structure with NaN/inf -> None and numpy scalars -> Python numbers."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    return x


@dataclass
class FlowEvaluation:
    """Scene-flow metrics of the model and of the zero-flow baseline on the same points.

    The headline dynamic EPE, ``model.dynamic_past`` (``FlowMetrics.headline_dynamic``), leaves the
    keyframe sweep's points out: their GT flow is 0 by definition, so they only dilute the dynamic
    EPE of a model that predicts 0 there; ``model.by_segment[DYNAMIC_FG]`` keeps them.
    """

    model: FlowMetrics
    zero_flow: FlowMetrics


@dataclass
class DetectionInputs:
    """Per-sample boxes gathered for detection metrics (all in each sample's W).

    Attributes:
        gt_boxes, gt_classes: per sample the evaluated GT boxes ``(G, 7)`` and class names.
        pred_boxes, pred_classes, pred_scores: per sample the detections.
        results: nuScenes result records per sample token (global frame).
    """

    gt_boxes: list[np.ndarray]
    gt_classes: list[list[str]]
    pred_boxes: list[np.ndarray]
    pred_classes: list[list[str]]
    pred_scores: list[np.ndarray]
    results: dict[str, list[dict[str, Any]]]


@dataclass
class EvalResult:
    """What :func:`evaluate_run` computed and wrote."""

    metrics: dict[str, Any]
    flow: FlowEvaluation
    iou: IoUAPMetrics
    out_dir: Path
    files: dict[str, Path]


def in_range_mask(cfg: FlowDetConfig, points: np.ndarray) -> np.ndarray:
    """``(N,)`` bool, points inside the model's point range (half-open in x, y, z, as the model's grid)."""
    r = cfg.grid.point_range
    p = np.asarray(points)
    return ((p[:, 0] >= r[0]) & (p[:, 0] < r[3]) & (p[:, 1] >= r[1]) & (p[:, 1] < r[4])
            & (p[:, 2] >= r[2]) & (p[:, 2] < r[5]))


def gt_boxes_for_eval(cfg: FlowDetConfig, sample: Sample) -> tuple[np.ndarray, list[str]]:
    """The sample's GT boxes scored by the IoU AP: of a detection class (not ``ignore``), annotated, with
    >= 1 LiDAR point, center in the BEV range.

    The devkit's DetectionEval reads its own GT from the dataroot and keeps only annotations whose
    category maps to a detection class, so both detection metrics leave ``ignore`` objects out.

    Returns:
        ``(G, 7)`` float64 boxes ``x, y, z, w, l, h, yaw`` in the sample's W, and their ``G`` class names.
    """
    r = cfg.grid.point_range
    b = sample.boxes
    detection = np.array([c in DETECTION_CLASSES for c in sample.instance_class], dtype=bool)
    keep = (detection & sample.instance_annotated & (sample.num_lidar_pts > 0) & (b[:, 0] >= r[0])
            & (b[:, 0] < r[3]) & (b[:, 1] >= r[1]) & (b[:, 1] < r[4]))
    return b[keep], [sample.instance_class[i] for i in np.flatnonzero(keep)]


def _add_flow(acc_model: FlowAccumulator, acc_zero: FlowAccumulator, sample: Sample, pred: np.ndarray,
              mask: np.ndarray) -> None:
    """Add one sample's points of ``mask`` to both accumulators."""
    gt = sample.flow[mask]
    lag = sample.points[mask, 4]
    speed = point_speed(gt, lag)
    group = point_class_group(sample.instance[mask], sample.instance_class)
    args = (gt, sample.flow_valid[mask], sample.segment[mask])
    kw = {"speed": speed, "class_group": group, "time_lag": lag, "position": sample.points[mask, :3]}
    acc_model.add(pred[mask], *args, **kw)
    acc_zero.add(np.zeros_like(gt), *args, **kw)


def _collate_keep_samples(samples: Sequence[Sample]) -> tuple[list[Sample], Any]:
    """The samples themselves (for their numpy GT) and their collated :class:`flowdet.data.Batch`."""
    return list(samples), collate(samples)


@torch.no_grad()
def run_model(model: FlowDet, source: SampleSource, *, batch_size: int = 1, num_workers: int = 0,
              progress: bool = False, rel_eps: float = REL_EPS) -> tuple[FlowEvaluation, DetectionInputs]:
    """Run the model over ``source``: pooled flow metrics and the boxes for the detection metrics.

    ``rel_eps`` is the ``eps`` of the flow metrics' relative error (metres; av2 uses 1e-10).
    """
    model.eval()
    cfg = model.cfg
    dev = next(model.parameters()).device
    dataset = FlowDetDataset(source, cfg.data, train=False)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers,
                        collate_fn=_collate_keep_samples)
    acc_model, acc_zero = FlowAccumulator(eps=rel_eps), FlowAccumulator(eps=rel_eps)
    det = DetectionInputs([], [], [], [], [], {})
    with progress_bar(enabled=progress, unit="samples") as bar:
        task = bar.add_task("eval", total=len(source), losses="")
        for samples, batch in loader:
            out = model(batch.to(dev))
            flow = out.full_flow(batch.points.shape[0]).float().cpu().numpy()
            offsets = np.cumsum([0] + [len(s.points) for s in samples])
            for b, (s, d) in enumerate(zip(samples, model.detect(out))):
                mask = in_range_mask(cfg, s.points)
                _add_flow(acc_model, acc_zero, s, flow[offsets[b]:offsets[b + 1]], mask)
                g, gc = gt_boxes_for_eval(cfg, s)
                det.gt_boxes.append(g)
                det.gt_classes.append(gc)
                det.pred_boxes.append(d.boxes.astype(np.float64))
                det.pred_classes.append([DETECTION_CLASSES[int(i)] for i in d.labels])
                det.pred_scores.append(d.scores.astype(np.float64))
                det.results[s.token] = detections_to_nusc(d, s.token, s.global_T_W)
            bar.update(task, advance=len(samples))
    return FlowEvaluation(acc_model.result(), acc_zero.result()), det


def devkit_detection(results_path: Path, dataroot: Path, version: str, split: str, out_dir: Path
                     ) -> tuple[dict[str, Any], Any]:
    """The devkit's DetectionEval on a result file: (serialized metrics, metric data list)."""
    from nuscenes import NuScenes
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    if not (dataroot / version).is_dir():
        raise FlowGTError(f"{dataroot / version} not found: --dataroot must be the nuScenes root the build "
                          f"was made from (it holds {version}/)")
    nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    out_dir.mkdir(parents=True, exist_ok=True)
    # The devkit draws tqdm bars on stderr even with verbose=False; off a terminal they end up glued to
    # the next output, so they go to a buffer.
    with contextlib.redirect_stderr(io.StringIO()):
        try:
            de = DetectionEval(nusc, config_factory(DEVKIT_CONFIG), str(results_path), eval_set=split,
                               output_dir=str(out_dir), verbose=False)
        except AssertionError as err:
            raise FlowGTError(f"the devkit's DetectionEval refused {results_path} for split {split!r} ({err}); "
                              "the build must cover every sample of the split (built without --skip-invalid "
                              "losses) and come from this dataroot") from None
        metrics, md_list = de.evaluate()
    summary = _json_safe(metrics.serialize())
    (out_dir / "metrics_summary.json").write_text(json.dumps(summary, indent=2))
    return summary, md_list


def plot_pr_curves(iou: IoUAPMetrics, png: Path, devkit_md: Any = None, devkit_threshold: float = 2.0) -> Path:
    """Precision-recall per class (3D-IoU matching; dashed: the devkit's center distance at 2 m)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(15, 6.4), dpi=100)
    axes = fig.subplots(2, 5, sharex=True, sharey=True)
    for ax, name in zip(axes.ravel(), DETECTION_CLASSES):
        c = iou.per_class[name]
        if c.num_gt > 0 and c.recall.size:
            ax.plot(np.r_[0.0, c.recall], np.r_[c.precision[0], c.precision], color="C0", lw=1.6,
                    label=f"IoU {c.iou_threshold:g}: AP {100 * c.ap:.1f}")
        if devkit_md is not None:
            md = devkit_md[(name, devkit_threshold)]
            ax.plot(md.recall, md.precision, color="C3", lw=1.2, ls="--", label=f"center {devkit_threshold:g} m")
        ax.set_title(f"{name} ({c.num_gt} GT, {c.num_pred} det.)", fontsize=9)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:      # no curve (no detection): no legend
            ax.legend(fontsize=7, loc="lower left")
    for ax in axes[1]:
        ax.set_xlabel("recall")
    for ax in axes[:, 0]:
        ax.set_ylabel("precision")
    fig.suptitle("Precision-recall per class", fontsize=11)
    fig.tight_layout()
    fig.savefig(png)
    return png


def _epe_by_speed(m: FlowMetrics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean speed, mean EPE and points per speed bucket over the object class groups (not background)."""
    b = m.bucketed
    assert b is not None
    rows = [i for i, g in enumerate(REPORTED_GROUPS) if g != ClassGroup.BACKGROUND]
    cnt = b.count[rows].astype(np.float64)
    tot = cnt.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        epe = np.nansum(np.nan_to_num(b.mean_epe[rows]) * cnt, axis=0) / tot
        spd = np.nansum(np.nan_to_num(b.mean_speed[rows]) * cnt, axis=0) / tot
    return spd, epe, tot


def plot_epe_vs_speed(flow: FlowEvaluation, png: Path) -> Path:
    """EPE of the model and the zero-flow baseline against GT point speed (object points, 0.4 m/s buckets)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 4.5), dpi=100)
    ax = fig.subplots()
    ax2 = ax.twinx()
    if flow.model.bucketed is not None and flow.zero_flow.bucketed is not None:
        spd, epe_m, cnt = _epe_by_speed(flow.model)
        _, epe_z, _ = _epe_by_speed(flow.zero_flow)
        ok = cnt > 0
        edges = flow.model.bucketed.edges
        width = np.diff(edges[:-1]).min() if edges.size > 2 else 0.4
        ax2.bar(spd[ok], cnt[ok], width=0.8 * width, color="0.85", zorder=0, label="points")
        ax.plot(spd[ok], epe_z[ok], "o-", color="C3", ms=3, label="zero flow (EMC)")
        ax.plot(spd[ok], epe_m[ok], "o-", color="C0", ms=3, label="model (Point Head)")
    ax.set_zorder(ax2.get_zorder() + 1)
    ax.patch.set_visible(False)
    ax.set_xlabel("GT point speed ||o_gt|| / time lag (m/s)")
    ax.set_ylabel("mean EPE (m)")
    ax2.set_ylabel("points per bucket (log)")
    ax2.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("Scene-flow EPE against speed (object points, valid GT, in range)", fontsize=10)
    fig.tight_layout()
    fig.savefig(png)
    return png


def evaluate_run(run: Path | str, shards: Path | str, split: str | None = None, *, out_dir: Path | str | None = None,
                 dataroot: Path | str | None = None, checkpoint: Path | str | None = None, device: str = "cpu",
                 batch_size: int = 1, num_workers: int = 0, progress: bool = False,
                 rel_eps: float = REL_EPS) -> EvalResult:
    """Evaluate a run's checkpoint on a split of a build and write metrics, tables and plots.

    Args:
        run: run folder (``flowdet train --out``).
        shards: build folder (``flowgt build-infos --out``).
        split: split to evaluate (default: ``val`` or ``mini_val``, whichever the build has).
        out_dir: where to write (default ``RUN/eval_<split>``).
        dataroot: the nuScenes root the build came from; enables the devkit's DetectionEval.
        checkpoint: a checkpoint file (default ``RUN/last.pt``).
        rel_eps: ``eps`` of the flow metrics' relative error, metres (default 1e-4; av2 uses 1e-10).

    ``out_dir`` is locked (:class:`nusc_flowgt.lock.FolderLock`) before the model is loaded, until the
    last file is written: a second evaluation into it raises :class:`nusc_flowgt.lock.FolderBusyError`
    at once. A folder the lock created is removed again if the evaluation fails before writing.

    Returns:
        :class:`EvalResult` (``metrics`` is what ``metrics.json`` holds).
    """
    from nusc_flowgt.io import BuildReader

    run = Path(run)
    reader = BuildReader(shards)
    split = reader.choose_split(split, "val")
    version = str(reader.manifest["dataset"]["version"])
    reader.close()
    out = Path(out_dir) if out_dir is not None else run / f"eval_{split}"
    with FolderLock(out, what="flowdet eval"):  # the folder stays empty until the whole split was read
        return _evaluate_into(out, run, shards, split, version, dataroot, checkpoint, device, batch_size,
                              num_workers, progress, rel_eps)


def _evaluate_into(out: Path, run: Path, shards: Path | str, split: str, version: str,
                   dataroot: Path | str | None, checkpoint: Path | str | None, device: str, batch_size: int,
                   num_workers: int, progress: bool, rel_eps: float = REL_EPS) -> EvalResult:
    """:func:`evaluate_run` once the caller holds the lock of ``out`` (which it created if missing)."""
    source = BuildSource(shards, split)
    cfg, model = load_run(run, device, checkpoint)
    flow, det = run_model(model, source, batch_size=batch_size, num_workers=num_workers, progress=progress,
                          rel_eps=rel_eps)
    iou = evaluate_iou_ap(det.gt_boxes, det.gt_classes, det.pred_boxes, det.pred_classes, det.pred_scores)
    files: dict[str, Path] = {}
    files["results"] = out / "results_nusc.json"
    files["results"].write_text(json.dumps({"meta": dict(RESULT_META), "results": det.results}))
    devkit, md_list = (None, None)
    n_detections = sum(len(v) for v in det.results.values())
    devkit_note = None
    if dataroot is None:
        devkit_note = "not run (give --dataroot)"
    elif n_detections == 0:   # the devkit's DetectionEval fails on a result file without a single box
        devkit_note = (f"not run: the model made no detection above model.score_threshold "
                       f"({cfg.model.score_threshold}) on {split} (train longer, or lower the threshold)")
    else:
        devkit, md_list = devkit_detection(files["results"], Path(dataroot), version, split, out / "devkit")

    files["pr_curves"] = plot_pr_curves(iou, out / "pr_curves.png", md_list)
    files["epe_vs_speed"] = plot_epe_vs_speed(flow, out / "epe_vs_speed.png")
    metrics: dict[str, Any] = {
        "run": str(run), "checkpoint": str(checkpoint or run / "last.pt"), "shards": str(shards), "split": split,
        "dataset_version": version, "num_samples": len(source), "config": cfg.name,
        "corrector": bool(cfg.model.corrector),
        "flow": {
            "points": "inside the model's point range with flow_valid GT; predicted flow = Point Head offset where "
                      "it predicts dynamic, else 0",
            "headline_dynamic": "dynamic_fg_past_sweeps: dynamic foreground without the keyframe sweep's points "
                                "(GT flow 0 by definition); by_segment.dynamic_fg keeps them",
            "model": flow.model.to_dict(), "zero_flow": flow.zero_flow.to_dict()},
        "detection": {
            "iou": {**iou.to_dict(curves=False), "thresholds": dict(IOU_THRESHOLDS),
                    "gt_filter": "of a detection class (not ignore), annotated, num_lidar_pts > 0, center "
                                 "inside the model's BEV range"},
            "nuscenes": devkit, "nuscenes_note": devkit_note},
        "files": {k: p.name for k, p in files.items()},
    }
    files["metrics"] = out / "metrics.json"
    files["markdown"] = out / "metrics.md"
    metrics["files"].update({"metrics": "metrics.json", "markdown": "metrics.md"})
    files["metrics"].write_text(json.dumps(_json_safe(metrics), indent=1))
    files["markdown"].write_text(metrics_markdown(metrics, flow))
    return EvalResult(metrics=metrics, flow=flow, iou=iou, out_dir=out, files=files)


def metrics_markdown(metrics: dict[str, Any], flow: FlowEvaluation) -> str:
    """The Markdown tables of an evaluation (what ``metrics.md`` holds): comparison first, details after."""
    m = _json_safe(metrics)
    parts = [f"## flowdet eval: {m['split']} ({m['num_samples']} samples, config `{m['config']}`, "
             f"corrector {'on' if m['corrector'] else 'off'})", "",
             "### Scene flow: model vs zero-flow baseline (same points)", "",
             flow_verdict(m["flow"]["model"], m["flow"]["zero_flow"]), "",
             flow_comparison_md(m["flow"]["model"], m["flow"]["zero_flow"]),
             f"### Detection: {IOU_MAP_NAME} ({IOU_MAP_MEANING}; GT boxes in the model's BEV range with at least "
             "one point)", "",
             iou_md(m["detection"]["iou"])]
    if m["detection"]["nuscenes"] is not None:
        parts += [f"### Detection: {DEVKIT_MAP_NAME} (nuScenes devkit DetectionEval)", "",
                  devkit_md(m["detection"]["nuscenes"], DEVKIT_CONFIG)]
    else:
        parts += [f"Detection by the devkit: {m['detection'].get('nuscenes_note') or 'not run'}.", ""]
    parts += ["### Details", "", flow.model.to_markdown("Scene flow, model"),
              flow.zero_flow.to_markdown("Scene flow, zero-flow baseline")]
    return "\n".join(parts)


__all__ = ["DetectionInputs", "EvalResult", "FlowEvaluation", "devkit_detection", "evaluate_run",
           "gt_boxes_for_eval", "in_range_mask", "metrics_markdown", "plot_epe_vs_speed", "plot_pr_curves",
           "run_model"]
