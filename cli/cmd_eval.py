"""`flowdet eval` and `flowdet report`: thin layers over :mod:`flowdet.evaluate` and :mod:`flowdet.report`."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from nusc_flowgt.errors import FlowGTError

from ._common import require_build, require_run


def _eval_cmd(
    run: Path = typer.Option(..., "--run", help="Run folder written by flowdet train."),
    shards: Path = typer.Option(..., "--shards", help="Build folder written by flowgt build-infos."),
    split: Optional[str] = typer.Option(None, "--split", help="Split to evaluate (default: val or mini_val)."),
    dataroot: Optional[Path] = typer.Option(None, "--dataroot", help="The nuScenes root the build came from: "
                                            "adds the devkit's DetectionEval (mAP, NDS, TP errors)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder (default RUN/eval_<split>)."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="A checkpoint (default: RUN/last.pt)."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or auto."),
    batch_size: int = typer.Option(1, "--batch-size", min=1),
    workers: int = typer.Option(0, "--workers", min=0),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    rel_eps: float = typer.Option(1e-4, "--rel-eps", min=0.0, help="eps of the flow metrics' relative error "
                                  "epe / (|o_gt| + eps), metres (1e-4 as HPLFlowNet; av2 uses 1e-10)."),
) -> None:
    """Evaluate a checkpoint: scene flow (with the zero-flow baseline) and detection.

    Scene flow of the Point Head beside the zero-flow (plain EMC) baseline, detection AP by 3D IoU and,
    with --dataroot, the devkit's DetectionEval; writes metrics.json, metrics.md and PNG plots.
    """
    require_build(shards, "--shards")
    require_run(run, checkpoint)
    if dataroot is not None and not dataroot.is_dir():
        raise FlowGTError(f"--dataroot {dataroot}: no such folder; give the nuScenes root the build was made from")
    from flowdet.evaluate import evaluate_run
    from flowdet.report import DEVKIT_MAP_NAME, flow_comparison_md, flow_verdict, iou_md

    res = evaluate_run(run, shards, split, out_dir=out, dataroot=dataroot, checkpoint=checkpoint, device=device,
                       batch_size=batch_size, num_workers=workers, progress=not quiet, rel_eps=rel_eps)
    m = res.metrics
    typer.echo(flow_comparison_md(m["flow"]["model"], m["flow"]["zero_flow"]))
    typer.echo(flow_verdict(m["flow"]["model"], m["flow"]["zero_flow"]) + "\n")
    typer.echo(iou_md(res.iou.to_dict(curves=False)))
    nus = m["detection"]["nuscenes"]
    if nus is not None:
        typer.echo(f"{DEVKIT_MAP_NAME} (devkit, center-distance matching): {100 * nus['mean_ap']:.2f} %, "
                   f"NDS {100 * nus['nd_score']:.2f} %")
    elif m["detection"].get("nuscenes_note"):
        typer.echo(f"devkit DetectionEval {m['detection']['nuscenes_note']}")
    typer.echo(f"wrote {res.files['metrics']}, {res.files['markdown']}, {res.files['pr_curves'].name}, "
               f"{res.files['epe_vs_speed'].name}")


def _report_cmd(
    out: Path = typer.Option(..., "--out", help="Markdown file to write."),
    eval_dir: Optional[Path] = typer.Option(None, "--eval", help="A flowdet eval output folder (metrics.json)."),
    png: Optional[list[str]] = typer.Option(None, "--png", help="Pictures to show (repeatable), e.g. from "
                                            "flowgt render."),
    audit: Optional[Path] = typer.Option(None, "--audit", help="audit.md written by flowgt audit --save."),
    title: str = typer.Option("flowdet report", "--title"),
) -> None:
    """Write a short Markdown report (headline numbers, pictures, metric tables, GT audit); prints its path."""
    from flowdet.report import write_report

    path = write_report(out, eval_dir, [Path(p) for p in (png or [])], audit, title)
    typer.echo(f"report: {path.resolve()}")


def register(app: typer.Typer) -> None:
    """Add `eval` and `report` to the `flowdet` app."""
    app.command("eval")(_eval_cmd)
    app.command("report")(_report_cmd)
