"""`flowgt build-infos`, `flowgt validate`, `flowgt inspect`: thin layers over nusc_flowgt.build / schema / summary."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Optional

import typer
from rich.table import Table

from nusc_flowgt.progress import progress_bar

from ._common import out_console

_STAGE_TEXT = {"tables": "loading tables", "plan": "planning scenes", "preflight": "checking input files",
               "build": "building shards", "infos": "writing infos"}


def _build_infos_cmd(
    dataroot: Path = typer.Option(..., "--dataroot", help="nuScenes root (holds <version>/, samples/, sweeps/)."),
    version: str = typer.Option("v1.0-trainval", "--version", help="Dataset version, e.g. v1.0-trainval, v1.0-mini."),
    out: Path = typer.Option(..., "--out", help="Output folder of the build."),
    nsweeps: int = typer.Option(10, "--nsweeps", help="Sweeps per keyframe sample (walking prev; 1..255)."),
    splits: Optional[list[str]] = typer.Option(None, "--splits", help="Devkit splits to build (repeatable or "
                                               "comma-separated); default: all splits of the version."),
    workers: int = typer.Option(1, "--workers", help="Worker processes (one scene each at a time); with "
                                "--executor ray: scenes in flight at once (0 = all, the cluster decides)."),
    executor: str = typer.Option("local", "--executor", help="local (processes on this machine) or ray "
                                 "(one Ray task per scene; needs `pip install .\\[ray]`). Same bytes either way."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", help="Ray cluster to join with --executor "
                                              "ray (auto, HOST:6379, ray://HOST:10001; default: RAY_ADDRESS or "
                                              "a new local instance). Paths must be the same on every node."),
    resume: bool = typer.Option(False, "--resume", help="Keep finished shards of an interrupted build."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a build of another config in --out (its "
                                   "infos, shards and GT database). Over a build of the same config the "
                                   "build runs again without it and writes the same bytes."),
    skip_invalid: bool = typer.Option(False, "--skip-invalid", help="Skip samples with missing/truncated sweep "
                                      "files (recorded in the manifest) instead of stopping."),
    interp: Optional[str] = typer.Option(None, "--interp", help="Box interpolator between keyframes: linear "
                                         "(default, = devkit get_boxes) or cubic."),
    outside: Optional[str] = typer.Option(None, "--outside", help="Boxes before the first / after the last "
                                          "annotation: extrapolate (default) or hold."),
    box_margin: Optional[float] = typer.Option(None, "--box-margin", help="Metres added to the side and top faces "
                                               "of every box for point membership (default 0.1)."),
    box_margin_below: Optional[float] = typer.Option(None, "--box-margin-below", help="Metres added under the "
                                                     "bottom face of every box for point membership (default 0: "
                                                     "ground returns under a box stay background)."),
    dynamic_threshold: Optional[float] = typer.Option(None, "--dynamic-threshold", help="Metres of center "
                                                      "displacement over the window above which an object is "
                                                      "dynamic (default 0.5)."),
    compress_xyz: bool = typer.Option(False, "--compress-xyz", help="Blosc-compress the point coordinates too "
                                      "(stored uncompressed by default): shards about a fifth smaller, "
                                      "builds about a ninth slower, reads slower."),
) -> None:
    """Build Parquet infos, per-scene Zarr shards (points in W + per-point GT + per-sweep motions) and a manifest.

    One build at a time writes a folder: a second one into it exits with status 2 at once.
    """
    from nusc_flowgt.build import BuildConfig, BuildProgress, build_infos
    from nusc_flowgt.gt import GTConfig
    from nusc_flowgt.io import ShardCodec

    overrides: dict[str, Any] = {
        k: v for k, v in (("interp", interp), ("outside", outside), ("box_margin", box_margin),
                          ("box_margin_below", box_margin_below), ("dynamic_threshold", dynamic_threshold))
        if v is not None}
    codec = ShardCodec(uncompressed=()) if compress_xyz else ShardCodec()
    config = BuildConfig(nsweeps=nsweeps, gt=dataclasses.replace(GTConfig(), **overrides), codec=codec)
    with progress_bar(console=out_console) as bar:
        tasks: dict[str, int] = {}

        def progress(ev: BuildProgress) -> None:
            if ev.stage not in tasks:
                tasks[ev.stage] = bar.add_task(_STAGE_TEXT.get(ev.stage, ev.stage), total=ev.total)
            bar.update(tasks[ev.stage], completed=ev.done, total=ev.total)

        wanted = [x for s in splits or [] for x in s.split(",") if x] or None
        manifest = build_infos(dataroot, version, out, config, workers=workers, resume=resume,
                               skip_invalid=skip_invalid, splits=wanted, progress=progress,
                               executor=executor, ray_address=ray_address, overwrite=overwrite)
    c = manifest.counts
    ratio = c.shard_bytes / c.input_bytes if c.input_bytes else math.nan
    out_console.print(f"[green]done[/green]: {c.scenes} scenes, {c.samples} samples, {c.points:,} points "
                      f"({c.dropped_nan_points} non-finite dropped, {c.skipped_samples} samples skipped); "
                      f"shards {c.shard_bytes / 1e6:.1f} MB = {ratio:.2f}x the input .pcd.bin bytes -> {out}")


def _codec_text(codec: dict[str, Any]) -> str:
    """One line for a manifest's ``config.codec``: the Blosc settings and the arrays stored uncompressed."""
    raw = codec.get("uncompressed", [])  # absent in builds from before the option: all compressed
    return (f"Blosc {codec['cname']} level {codec['clevel']}, shuffle {codec['shuffle_policy']}; uncompressed: "
            f"{', '.join(raw) if raw else 'none'}; {codec['point_chunk']:,} points per chunk")


def _validate_cmd(out: Path = typer.Argument(..., help="Build folder (holds manifest.json).")) -> None:
    """Check a build against data_schema/ and its manifest's checksums and counts (exit 1 on problems)."""
    from nusc_flowgt.schema import validate_build

    with progress_bar(unit="files", transient=True, console=out_console) as bar:
        task = bar.add_task("validating", total=None)

        def progress(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        problems = validate_build(out, progress=progress)
        if (out / "gtdb").is_dir():
            from nusc_flowgt.gtdb import validate_gtdb

            bar.update(task, description="validating gtdb")
            problems += [f"gtdb: {p}" for p in validate_gtdb(out)]
    if problems:
        for p in problems:
            out_console.print(f"[red]x[/red] {p}", highlight=False, soft_wrap=True)
        out_console.print(f"[bold red]{len(problems)} problem(s)[/bold red] in {out}")
        raise typer.Exit(1)
    out_console.print(f"[green]ok[/green]: {out} is a valid build")


def _inspect_cmd(out: Path = typer.Argument(..., help="Build folder."),
                 sample: Optional[str] = typer.Option(None, "--sample", help="Show one sample's boxes and counts.")
                 ) -> None:
    """Print what a build holds: samples, points, foreground and dynamic fractions by class, sweeps per sample."""
    from nusc_flowgt.summary import build_summary, sample_summary

    if sample:
        _print_sample(sample_summary(out, sample))
        return
    s = build_summary(out)
    m = s["manifest"]
    c = m["counts"]
    head = Table(title=f"flowgt build: {out}", show_header=False)
    head.add_column("key", style="bold")
    head.add_column("value")
    gt = m["config"]["gt"]
    ratio = c["shard_bytes"] / c["input_bytes"] if c["input_bytes"] else math.nan
    for k, v in (("dataset", f"{m['dataset']['version']} ({m['dataset']['dataroot_name']})"),
                 ("software", f"nusc_flowgt {m['software']['nusc_flowgt']}, schema v{m['schema_version']}"),
                 ("nsweeps", str(m["config"]["nsweeps"])),
                 ("gt", ", ".join(f"{k2}={v2}" for k2, v2 in gt.items())),
                 ("scenes / samples", f"{c['scenes']} / {c['samples']}"),
                 ("points", f"{c['points']:,} ({c['dropped_nan_points']} non-finite dropped)"),
                 ("skipped samples", str(c["skipped_samples"])),
                 ("shard bytes", f"{c['shard_bytes'] / 1e6:.1f} MB ({ratio:.2f}x the input .pcd.bin bytes)"),
                 ("codec", _codec_text(m["config"]["codec"]))):
        head.add_row(k, v)
    out_console.print(head)

    sp = Table(title="splits")
    for col in ("split", "samples", "points", "points/sample", "instances (annotated)", "vanished",
                "sweeps per sample"):
        sp.add_column(col, justify="right" if col not in ("split", "sweeps per sample") else "left")
    for name, d in s["splits"].items():
        hist = ", ".join(f"{k}: {v}" for k, v in d["sweeps_hist"].items())
        per = d["points"] / d["samples"] if d["samples"] else 0
        sp.add_row(name, str(d["samples"]), f"{d['points']:,}", f"{per:,.0f}", str(d["annotated"]),
                   str(d["vanished"]), hist)
    out_console.print(sp)

    cl = Table(title="by class (annotated instances, all splits)")
    for col in ("class", "instances", "dynamic", "dynamic %", "points in boxes", "fg % of points", "dynamic points"):
        cl.add_column(col, justify="left" if col == "class" else "right")
    for name, d in s["classes"].items():
        cl.add_row(name, str(d["instances"]), str(d["dynamic_instances"]), f"{100 * d['dynamic_fraction']:.1f}",
                   f"{d['points']:,}", f"{100 * d['fg_fraction']:.2f}", f"{d['dynamic_points']:,}")
    tot_fg = sum(d["points"] for d in s["classes"].values())
    tot_dyn = sum(d["dynamic_points"] for d in s["classes"].values())
    pts = s["points"] or 1
    cl.add_row("[bold]all[/bold]", str(sum(d["instances"] for d in s["classes"].values())),
               str(sum(d["dynamic_instances"] for d in s["classes"].values())), "",
               f"{tot_fg:,}", f"{100 * tot_fg / pts:.2f}", f"{tot_dyn:,} ({100 * tot_dyn / pts:.2f}%)")
    out_console.print(cl)


def _print_sample(d: dict[str, Any]) -> None:
    head = Table(title=f"sample {d['token']}", show_header=False)
    head.add_column("key", style="bold")
    head.add_column("value")
    for k, v in (("scene / split", f"{d['scene']} / {d['split']}"), ("timestamp", str(d["timestamp"])),
                 ("sweeps", str(d["num_sweeps"])), ("points", f"{d['points']:,}"),
                 ("points per sweep", ", ".join(str(n) for n in d["sweep_num_points"])),
                 ("non-finite dropped", str(d["num_dropped_points"])),
                 ("segments", ", ".join(f"{k2} {v2:,}" for k2, v2 in d["segments"].items())),
                 ("flow valid", f"{d['flow_valid']:,} of {d['points']:,}")):
        head.add_row(k, v)
    out_console.print(head)
    t = Table(title="instances")
    # Text columns keep their full width (a narrow terminal wraps the numbers' headers instead).
    widths = {"class": max([len(i["class"]) for i in d["instances"]] + [5]), "instance": 8,
              "attribute": max([len(i["attribute"]) for i in d["instances"]] + [9])}
    for col in ("#", "class", "instance", "annotated", "dynamic", "moved m", "points", "num_lidar_pts",
                "x", "y", "z", "w", "l", "h", "yaw", "speed m/s", "attribute"):
        t.add_column(col, justify="left" if col in widths else "right", no_wrap=col in widths,
                     min_width=widths.get(col))
    for i, inst in enumerate(d["instances"]):
        b = inst["box"]
        t.add_row(str(i), inst["class"], inst["instance_token"][:8], "yes" if inst["annotated"] else "no",
                  "yes" if inst["dynamic"] else "no", f"{inst['displacement']:.2f}", str(inst["points"]),
                  str(inst["num_lidar_pts"]), *(f"{x:.2f}" for x in b), f"{inst['speed']:.2f}", inst["attribute"])
    out_console.print(t)


def register(app: typer.Typer) -> None:
    """Add `build-infos`, `validate` and `inspect` to the `flowgt` app."""
    app.command("build-infos")(_build_infos_cmd)
    app.command("validate")(_validate_cmd)
    app.command("inspect")(_inspect_cmd)

