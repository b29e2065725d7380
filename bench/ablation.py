"""Ablation of the scene-flow corrector on the synthetic benchmark: is motion compensation what helps?

One command makes a synthetic nuScenes dataset (the world places fast buses, trucks with
trailers, cars, cyclists and pedestrians in every scene), builds the GT (infos + shards) and the
trajectory GT database, and trains four variants with the *same* config, data, seeds and step
budget:

* ``baseline``: no corrector (``model.corrector=false``);
* ``learned``: the corrector, I1 built with the Point Head's own flow (``model.rectify_with=pred``);
* ``gt_bound``: the same network, I1 built with the GT flow at training and test time
  (``rectify_with=gt``): the most motion compensation can give here;
* ``zero_bound``: the same network, I1 built with every point where it is (``rectify_with=zero``):
  what the corrector's extra branch gives without any motion compensation.

With ``--second`` it also trains the paper's second detector, SECOND (``--second-config``, default
``second-cpu``), as a pair on the same data and seeds: ``second_baseline`` (no corrector) and
``second_learned`` (the corrector with the learned flow), and reports their paired delta.

It evaluates each on the val split and writes one Markdown report and one JSON file
(``OUT/ablation.md``, ``OUT/ablation.json``): per-class AP by the devkit (``detection_cvpr_2019``,
center-distance matching, mean over the 0.5/1/2/4 m thresholds) and by 3D IoU, mAP, NDS, each as
mean and sample standard deviation over the seeds with paired deltas; the learned flow against
zero flow (dynamic EPE with and without the keyframe sweep's points, whose GT flow is 0); and with
``--diagnose`` the learned models re-evaluated with their offsets set to 0 (``zero_offset``) or
replaced by the GT flow (``gt_offset``) at inference only.

Everything is done through the project's APIs (``make_synthetic``, ``build_infos``,
``build_gtdb``, ``flowdet.train.train``, ``flowdet.evaluate.evaluate_run``); finished stages are
reused when ``OUT`` already holds them with the same options (delete ``OUT`` to start over).

Usage::

    .venv/bin/python bench/ablation.py --out bench/_work/ablation --seeds 0 1 2 --steps 240 \
        --scenes 10 --duration 5 --nsweeps 5 --config cpu --diagnose
    .venv/bin/python bench/ablation.py --quick          # smoke size: a few minutes
    .venv/bin/python bench/ablation.py ... --second    # also the SECOND pair (second-cpu config)
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nusc_flowgt.constants import DETECTION_CLASSES  # noqa: E402

#: The variants compared: name -> config overrides (on top of the ablation's config).
VARIANTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("baseline", ("model.corrector=false",)),
    ("learned", ("model.corrector=true", "model.rectify_with=pred")),
    ("gt_bound", ("model.corrector=true", "model.rectify_with=gt")),
    ("zero_bound", ("model.corrector=true", "model.rectify_with=zero")),
)
#: The SECOND pair run with ``--second`` (at ``--second-config``, default ``second-cpu``): name -> overrides.
SECOND_VARIANTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("second_baseline", ("model.corrector=false",)),
    ("second_learned", ("model.corrector=true", "model.rectify_with=pred")),
)
#: The deltas reported, ``(name, minuend, subtrahend)``, paired by seed.
DELTAS: tuple[tuple[str, str, str], ...] = (
    ("learned - baseline", "learned", "baseline"), ("gt_bound - baseline", "gt_bound", "baseline"),
    ("gt_bound - zero_bound", "gt_bound", "zero_bound"), ("learned - zero_bound", "learned", "zero_bound"),
    ("second_learned - second_baseline", "second_learned", "second_baseline"),
)
#: Classes of the per-class table (the paper's claim is about large moving ones).
TABLE_CLASSES: tuple[str, ...] = ("car", "truck", "bus", "trailer", "pedestrian", "bicycle")
#: Classes the paper's claim is about (large, fast vehicles).
LARGE_MOVING: tuple[str, ...] = ("bus", "truck", "trailer", "car")
#: Flow rows of the table: label -> function of an eval's ``metrics["flow"][model|zero_flow]``.
FLOW_ROWS: tuple[tuple[str, Callable[[dict[str, Any]], float | None]], ...] = (
    ("EPE all points (m)", lambda f: f["overall"]["EPE"]),
    ("EPE background (m)", lambda f: f["by_segment"]["background"]["EPE"]),
    ("EPE static foreground (m)", lambda f: f["by_segment"]["static_fg"]["EPE"]),
    ("EPE dynamic foreground (m)", lambda f: f["by_segment"]["dynamic_fg"]["EPE"]),
    ("EPE dynamic foreground, sweeps k > 0 (m)", lambda f: (f.get("past") or {}).get("EPE")),
    ("AccR dynamic foreground (%)", lambda f: f["by_segment"]["dynamic_fg"]["AccR"]),
    ("EPE 3-way (m)", lambda f: f["threeway"]["EPE_3way"]),
    ("mean dynamic normalized EPE", lambda f: (f["bucketed"] or {}).get("mean_dynamic_norm_EPE")),
)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Command-line options (``--quick`` shrinks every size to a smoke run unless given explicitly)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "_work" / "ablation",
                   help="work and result folder (dataset, build, runs, ablation.md/json)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="training seeds (default 0 1 2)")
    p.add_argument("--steps", type=int, default=None,
                   help="optimizer steps per model, rounded up to whole epochs (default 240)")
    p.add_argument("--scenes", type=int, default=None, help="synthetic scenes, train + val (default 10)")
    p.add_argument("--duration", type=float, default=None, help="seconds per scene (default 5)")
    p.add_argument("--version", default="v1.0-trainval", choices=("v1.0-trainval", "v1.0-mini"))
    p.add_argument("--nsweeps", type=int, default=None, help="LiDAR sweeps per sample in the build (default 5)")
    p.add_argument("--data-seed", type=int, default=0, help="seed of the synthetic world")
    p.add_argument("--config", default="cpu", help="flowdet config preset or file (default cpu)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   help="config override section.key=value (repeatable; applied to every variant)")
    p.add_argument("--workers", type=int, default=2, help="processes for dataset, build and GT database")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--diagnose", action="store_true",
                   help="also re-evaluate each learned model with its offsets set to 0 or to the GT at inference")
    p.add_argument("--quick", action="store_true", help="smoke size: 4 scenes of 2 s, 1 seed, 20 steps")
    p.add_argument("--second", action="store_true",
                   help="also train and evaluate the SECOND pair (no corrector / learned corrector)")
    p.add_argument("--second-config", default="second-cpu",
                   help="flowdet config of the SECOND pair (default second-cpu; --set applies to it too)")
    a = p.parse_args(argv)
    quick = {"seeds": [0], "steps": 20, "scenes": 4, "duration": 2.0, "nsweeps": 5}
    full = {"seeds": [0, 1, 2], "steps": 240, "scenes": 10, "duration": 5.0, "nsweeps": 5}
    for k, v in (quick if a.quick else full).items():
        if getattr(a, k) is None:
            setattr(a, k, v)
    if a.steps < 1 or a.scenes < 2 or a.duration <= 0 or not a.seeds or not 1 <= a.nsweeps <= 255:
        p.error("need --steps >= 1, --scenes >= 2, --duration > 0, 1 <= --nsweeps <= 255 and at least one seed")
    return a


# ----------------------------------------------------------------------------------------------
# Stages (each skipped when its output exists with the same options)
# ----------------------------------------------------------------------------------------------
def _stamp_ok(path: Path, options: dict[str, Any]) -> bool:
    return path.is_file() and json.loads(path.read_text()) == options


def make_data(a: argparse.Namespace, log: Callable[[str], None]) -> tuple[Path, Path, str, str]:
    """Synthetic dataroot, GT build and GT database under ``a.out``: (dataroot, build, train split, val split)."""
    from nusc_flowgt.build import BuildConfig, build_infos
    from nusc_flowgt.gtdb import build_gtdb
    from nusc_flowgt.io import BuildReader
    from nusc_flowgt.synthetic import make_synthetic

    root, build = a.out / "nuscenes", a.out / "build"
    opts = {"version": a.version, "scenes": a.scenes, "duration": a.duration, "seed": a.data_seed,
            "nsweeps": a.nsweeps}
    stamp = a.out / "data_options.json"
    if not _stamp_ok(stamp, opts):
        shutil.rmtree(build, ignore_errors=True)
        t = time.time()
        s = make_synthetic(root, a.version, a.scenes, a.duration, a.data_seed, workers=a.workers, overwrite=True)
        log(f"synthetic dataset: {s} ({time.time() - t:.0f} s)")
        t = time.time()
        build_infos(root, a.version, build, BuildConfig(nsweeps=a.nsweeps), workers=a.workers)
        log(f"GT build ({time.time() - t:.0f} s)")
        stamp.write_text(json.dumps(opts))
    train_split, val_split = ("mini_train", "mini_val") if a.version == "v1.0-mini" else ("train", "val")
    if not (build / "gtdb" / "manifest.json").is_file():
        t = time.time()
        build_gtdb(build, split=train_split, workers=a.workers)
        log(f"GT database ({time.time() - t:.0f} s)")
    reader = BuildReader(build)
    assert train_split in reader.splits and val_split in reader.splits, reader.splits
    reader.close()
    return root, build, train_split, val_split


def active_variants(a: argparse.Namespace) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """The variants this run trains: :data:`VARIANTS`, and :data:`SECOND_VARIANTS` with ``--second``."""
    return VARIANTS + (SECOND_VARIANTS if getattr(a, "second", False) else ())


def config_name(a: argparse.Namespace, name: str) -> str:
    """The config a variant starts from: ``a.second_config`` for the SECOND pair, else ``a.config``."""
    return a.second_config if name.startswith("second_") else a.config


def variant_config(a: argparse.Namespace, variant: Sequence[str], seed: int, n_train: int,
                   config: str | None = None) -> tuple[Any, int]:
    """The config of one variant (``config``, default ``a.config``, + ``a.overrides`` + seed, the
    variant's overrides, epochs) and its steps.

    The step budget is rounded up to whole epochs (``epochs = ceil(steps / batches per epoch)``) so
    that the one-cycle schedule runs to its end; returns ``(config, epochs * batches per epoch)``.
    """
    from flowdet.config import apply_overrides, load_config
    from flowdet.train import steps_per_epoch

    cfg = load_config(config or a.config, list(a.overrides))
    spe = steps_per_epoch(n_train, cfg.train.batch_size)
    epochs = max(1, math.ceil(a.steps / spe))
    cfg = apply_overrides(cfg, [f"train.seed={seed}", *variant, f"train.epochs={epochs}"])
    return cfg, epochs * spe


def train_and_eval(a: argparse.Namespace, root: Path, build: Path, train_split: str, val_split: str,
                   name: str, variant: Sequence[str], seed: int, log: Callable[[str], None]) -> dict[str, Any]:
    """Train one variant with one seed (reused if finished) and evaluate it: the eval's metrics dict."""
    from flowdet.data import BuildSource, make_gt_sampler
    from flowdet.evaluate import evaluate_run
    from flowdet.train import read_run_config, train

    run = a.out / "runs" / f"{name}_seed{seed}"
    source = BuildSource(build, train_split)
    cfg, steps = variant_config(a, variant, seed, len(source), config_name(a, name))
    done = run / "done.json"
    if not (done.is_file() and read_run_config(run).to_dict() == cfg.to_dict()
            and json.loads(done.read_text())["steps"] == steps):
        shutil.rmtree(run, ignore_errors=True)
        t = time.time()
        state = train(cfg, source, run, max_steps=steps, gt_sampler=make_gt_sampler(build, cfg.data),
                      progress=False)
        done.write_text(json.dumps({"steps": state.global_step, "train_s": round(time.time() - t, 1)}))
        log(f"trained {name} seed {seed}: {state.global_step} steps in {time.time() - t:.0f} s")
    ev_path = run / f"eval_{val_split}" / "metrics.json"
    if not ev_path.is_file() or ev_path.stat().st_mtime < done.stat().st_mtime:
        t = time.time()
        evaluate_run(run, build, val_split, dataroot=root)
        log(f"evaluated {name} seed {seed} ({time.time() - t:.0f} s)")
    metrics = json.loads(ev_path.read_text())
    metrics["train"] = json.loads(done.read_text())
    metrics["final_loss"] = _final_losses(run / "metrics.jsonl")
    return metrics


#: Inference-time edits of a trained learned-flow model: name -> ``model.rectify_with`` at inference.
DIAGNOSES: dict[str, str] = {"zero_offset": "zero", "gt_offset": "gt"}


def diagnose_run(run: Path, build: Path, root: Path, val_split: str, mode: str) -> dict[str, Any]:
    """Evaluate a trained learned-flow run with I1 built another way at inference (no retraining).

    ``zero_offset``: every point stays where it is (the learned offsets set to 0); ``gt_offset``:
    the points move by the GT flow. A detection change against the unedited model measures what
    the predicted flow contributes, and what a perfect flow would add to this trained network.
    """
    import flowdet.evaluate as fe

    def edited(run_dir: Any, device: str = "cpu", checkpoint: Any = None) -> Any:
        from flowdet.predict import load_run
        cfg, model = load_run(run_dir, device, checkpoint)
        model.cfg.model.rectify_with = DIAGNOSES[mode]
        return cfg, model

    original = fe.load_run
    fe.load_run = edited
    try:
        return fe.evaluate_run(run, build, val_split, out_dir=run / f"diag_{mode}", dataroot=root).metrics
    finally:
        fe.load_run = original


def _final_losses(path: Path, last: int = 20) -> dict[str, float]:
    """Mean of each logged loss term over the last ``last`` training steps."""
    recs = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    steps = [r for r in recs if r.get("event") == "step"][-last:]
    keys = [k for k, v in (steps[0] if steps else {}).items() if isinstance(v, (int, float))
            and k not in ("epoch", "step", "global_step", "lr", "grad_norm", "time_s")]
    return {k: round(statistics.fmean(r[k] for r in steps), 5) for k in keys}


# ----------------------------------------------------------------------------------------------
# Table: pure functions of the per-run metrics dicts (tested on fake metrics)
# ----------------------------------------------------------------------------------------------
def detection_values(m: dict[str, Any]) -> dict[str, float | None]:
    """Flat detection numbers of one eval: ``dist/<class>``, ``iou/<class>`` APs, mAPs and NDS (AP in %)."""
    out: dict[str, float | None] = {}
    nus = m["detection"]["nuscenes"]
    iou = m["detection"]["iou"]
    for c in DETECTION_CLASSES:
        ap = iou["classes"][c]["AP"]
        out[f"iou/{c}"] = None if ap is None else 100.0 * ap
        d = None if nus is None else nus["mean_dist_aps"].get(c)
        out[f"dist/{c}"] = None if d is None else 100.0 * d
    out["iou/mAP"] = None if iou["mAP"] is None else 100.0 * iou["mAP"]
    out["dist/mAP"] = None if nus is None or nus["mean_ap"] is None else 100.0 * nus["mean_ap"]
    out["NDS"] = None if nus is None or nus["nd_score"] is None else 100.0 * nus["nd_score"]
    return out


def summarize(values: Sequence[float | None]) -> dict[str, Any]:
    """Mean, sample std (0 for one value), min, max and n of the non-missing values (all None if none)."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    if not v:
        return {"mean": None, "std": None, "min": None, "max": None, "n": 0}
    return {"mean": statistics.fmean(v), "std": statistics.stdev(v) if len(v) > 1 else 0.0,
            "min": min(v), "max": max(v), "n": len(v)}


def _flow_of(m: dict[str, Any], which: str) -> dict[str, Any]:
    """An eval's flow metrics of ``which`` (``model`` / ``zero_flow``), with ``past`` = the dynamic
    foreground of the sweeps before the keyframe (None for evals without it)."""
    f = dict(m["flow"][which])
    f["past"] = f.get("dynamic_fg_past_sweeps")
    return f


def aggregate(per_run: dict[str, dict[int, dict[str, Any]]]) -> dict[str, Any]:
    """Per-variant summaries over seeds, the paired deltas of :data:`DELTAS`, and the flow rows.

    Args:
        per_run: ``{variant: {seed: eval metrics dict}}``; deltas are computed for the pairs whose
            variants are both present, on the seeds they share.
    """
    variants = [v for v in per_run if per_run[v]]
    seeds = sorted(set.intersection(*(set(per_run[v]) for v in variants)))
    det = {v: {s: detection_values(per_run[v][s]) for s in seeds} for v in variants}
    keys = list(det[variants[0]][seeds[0]])
    detection: dict[str, Any] = {}
    for k in keys:
        row: dict[str, Any] = {v: summarize([det[v][s][k] for s in seeds]) for v in variants}
        row["per_seed"] = {v: [det[v][s][k] for s in seeds] for v in variants}
        for name, x, y in DELTAS:
            if x in det and y in det:
                d = [None if det[x][s][k] is None or det[y][s][k] is None else det[x][s][k] - det[y][s][k]
                     for s in seeds]
                row[name] = summarize(d)
        detection[k] = row
    flow: dict[str, Any] = {}
    flowed = [v for v in variants if "flow" in per_run[v][seeds[0]] and per_run[v][seeds[0]].get("corrector", True)
              and not v.endswith("baseline")]
    for label, get in FLOW_ROWS:
        row = {}
        zero = [get(_flow_of(per_run[flowed[0]][s], "zero_flow")) for s in seeds] if flowed else []
        row["zero_flow"] = summarize(zero)
        for v in flowed:
            mod = [get(_flow_of(per_run[v][s], "model")) for s in seeds]
            row[v] = summarize(mod)
            row[f"{v}/zero"] = summarize([None if m is None or z is None or z == 0 else m / z
                                          for m, z in zip(mod, zero)])
        flow[label] = row
    counts = {c: per_run[variants[0]][seeds[0]]["detection"]["iou"]["classes"][c]["num_gt"] for c in DETECTION_CLASSES}
    return {"seeds": seeds, "variants": variants, "detection": detection, "flow": flow, "num_gt_iou": counts}


def _fmt(s: dict[str, Any] | None, digits: int = 1, sign: bool = False) -> str:
    if s is None or s["mean"] is None:
        return "-"
    f = f"{{:{'+' if sign else ''}.{digits}f}}"
    return f.format(s["mean"]) + (f" ± {s['std']:.{digits}f}" if s["n"] > 1 else "")


def table_markdown(agg: dict[str, Any]) -> str:
    """The ablation tables (Markdown): AP per variant, the paired deltas, then the flow rows."""
    n = len(agg["seeds"])
    variants = agg["variants"]
    deltas = [name for name, x, y in DELTAS if x in variants and y in variants]
    d = agg["detection"]
    rows = [(f"dist/{c}", c) for c in TABLE_CLASSES] + [("dist/mAP", "**mAP**"), ("NDS", "**NDS**")]
    lines = [f"Mean ± sample std over {n} seed(s) {agg['seeds']}; deltas paired by seed. AP in %, devkit "
             "center-distance AP (mean over 0.5/1/2/4 m); `val GT` counts the boxes in the model's BEV range.", "",
             "| class | val GT | " + " | ".join(variants) + " |", "|---|---:|" + "---:|" * len(variants)]
    for key, label in rows:
        cls = key.split("/")[-1]
        gt = agg["num_gt_iou"].get(cls, "")
        lines.append(f"| {label} | {gt} | " + " | ".join(_fmt(d[key][v]) for v in variants) + " |")
    if deltas:
        lines += ["", "| class | " + " | ".join(deltas) + " |", "|---|" + "---:|" * len(deltas)]
        for key, label in rows:
            lines.append(f"| {label} | " + " | ".join(_fmt(d[key][name], sign=True) for name in deltas) + " |")
    lines += ["", "3D-IoU AP@R40 (same GT):", "", "| class | " + " | ".join(variants) + " |",
              "|---|" + "---:|" * len(variants)]
    for c in TABLE_CLASSES + ("mAP",):
        lines.append(f"| {c} | " + " | ".join(_fmt(d[f'iou/{c}'][v]) for v in variants) + " |")
    flowed = [v for v in variants if v != "baseline" and v in next(iter(agg["flow"].values()), {})]
    if agg["flow"] and flowed:
        lines += ["", "Scene flow of each corrected model's Point Head against zero flow (same val points; "
                  "`/zero` = ratio):", "",
                  "| metric | zero flow | " + " | ".join(f"{v} | {v}/zero" for v in flowed) + " |",
                  "|---|---:|" + "---:|---:|" * len(flowed)]
        for label, row in agg["flow"].items():
            dg = 1 if "%" in label else 3
            lines.append(f"| {label} | {_fmt(row['zero_flow'], dg)} | "
                         + " | ".join(f"{_fmt(row.get(v), dg)} | {_fmt(row.get(f'{v}/zero'), 2)}" for v in flowed)
                         + " |")
    return "\n".join(lines) + "\n"


def claims_markdown(agg: dict[str, Any]) -> str:
    """The claim, checked on the numbers: motion compensation's gain (GT bound over zero bound) on the
    large moving classes against the seed spread, and the share of it the learned flow recovers."""
    d = agg["detection"]
    if not all(k in agg["variants"] for k in ("learned", "gt_bound", "zero_bound")):
        return ""
    lines = ["", "The claim on these numbers (devkit AP, points; spread = sample std of the paired deltas):", "",
             "| class | gt_bound - zero_bound | learned - zero_bound | learned share of the GT gain |",
             "|---|---:|---:|---:|"]
    for c in ("car", "truck", "bus", "trailer", "mAP"):
        row = d[f"dist/{c}"]
        gain, got = row["gt_bound - zero_bound"], row["learned - zero_bound"]
        share = "-"
        if gain["mean"] is not None and got["mean"] is not None and gain["mean"] > 0:
            share = f"{got['mean'] / gain['mean']:.2f}"
        lines.append(f"| {c} | {_fmt(gain, sign=True)} | {_fmt(got, sign=True)} | {share} |")
    return "\n".join(lines) + "\n"


def diagnose_markdown(diag: dict[str, Any]) -> str:
    """Table of the inference-time edits: AP change of each against the unedited learned-flow model."""
    keys = [f"dist/{c}" for c in TABLE_CLASSES] + ["dist/mAP", "NDS", "iou/mAP"]
    lines = ["", "Inference-time edits of the trained learned-flow models (Δ against the unedited model, "
             "paired by seed; `zero_offset`: offsets set to 0, every point stays; `gt_offset`: points moved by "
             "the GT flow):", "", "| metric | learned | " + " | ".join(f"Δ {m}" for m in diag) + " |",
             "|---|---:|" + "---:|" * len(diag)]
    for k in keys:
        first = next(iter(diag.values()))[k]
        lines.append(f"| {k} | {_fmt(first['learned'])} | "
                     + " | ".join(_fmt(dd[k]["edited - learned"], sign=True) for dd in diag.values()) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the whole ablation; print the table; write ``OUT/ablation.md`` and ``OUT/ablation.json``."""
    a = parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    log_path = a.out / "ablation.log"

    def log(msg: str) -> None:
        line = f"[{time.time() - t0:7.1f} s] {msg}"
        print(line, flush=True)
        with log_path.open("a") as f:
            f.write(line + "\n")

    log(f"options: {vars(a)}")
    root, build, train_split, val_split = make_data(a, log)
    variants = active_variants(a)
    per_run: dict[str, dict[int, dict[str, Any]]] = {v: {} for v, _ in variants}
    for seed in a.seeds:
        for name, variant in variants:
            per_run[name][seed] = train_and_eval(a, root, build, train_split, val_split, name, variant, seed, log)
    agg = aggregate(per_run)
    diag_md = ""
    if a.diagnose:
        agg["diagnose"] = {}
        for mode in DIAGNOSES:
            edited = {s: diagnose_run(a.out / "runs" / f"learned_seed{s}", build, root, val_split, mode)
                      for s in agg["seeds"]}
            d = {k: {"learned": summarize(v["per_seed"]["learned"]),
                     "edited - learned": summarize([None if e is None or x is None else e - x
                                                    for e, x in zip([detection_values(edited[s])[k]
                                                                     for s in agg["seeds"]],
                                                                    v["per_seed"]["learned"])])}
                 for k, v in agg["detection"].items()}
            agg["diagnose"][mode] = d
            log(f"diagnosis {mode} done")
        diag_md = diagnose_markdown(agg["diagnose"])
    from flowdet.data import BuildSource
    n_train, n_val = len(BuildSource(build, train_split)), len(BuildSource(build, val_split))
    steps = per_run["baseline"][a.seeds[0]]["train"]["steps"]   # the budget rounded up to whole epochs
    budget = {"version": a.version, "scenes": a.scenes, "duration_s": a.duration, "nsweeps": a.nsweeps,
              "train_samples": n_train, "val_samples": n_val, "config": a.config, "overrides": a.overrides,
              "steps_asked": a.steps, "steps": steps, "seeds": a.seeds, "threads": a.threads,
              "wall_s": round(time.time() - t0, 1),
              "second_config": a.second_config if a.second else None,
              "train_s": {f"{v}_seed{s}": per_run[v][s]["train"]["train_s"] for v, _ in variants for s in a.seeds},
              "final_loss": {f"{v}_seed{s}": per_run[v][s]["final_loss"] for v, _ in variants for s in a.seeds}}
    md = (f"# Corrector ablation ({a.version} synthetic, {a.scenes} scenes x {a.duration:g} s, {a.nsweeps} sweeps: "
          f"{n_train} train / {n_val} val samples; config `{a.config}`"
          + (f" (SECOND pair: `{a.second_config}`)" if a.second else "")
          + f" {' '.join(a.overrides)}; {steps} steps)\n\n"
          + table_markdown(agg) + claims_markdown(agg) + diag_md)
    (a.out / "ablation.md").write_text(md)
    (a.out / "ablation.json").write_text(json.dumps({"budget": budget, **agg}, indent=1))
    log(f"done in {time.time() - t0:.0f} s; wrote {a.out / 'ablation.md'} and {a.out / 'ablation.json'}")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
