"""Benchmark flowdet: forward latency with / without the corrector, loader speed.

1. **Latency** at the ``paper`` config (512 x 512 pillars) on a nuScenes-size sample (~300k points
   of 10 sweeps, from a build of the synthetic world): median forward time in inference mode
   (network + decode) of the model with the scene-flow corrector against ``--no-corrector``, the
   same weights initialisation seed, measured in the same run (target: ratio <= 1.25).
2. **Training step** at the ``--step-config`` config (default ``cpu``): forward, loss, backward and
   optimizer step on a batch of two full-window samples, the corrected model against the baseline,
   alternately in the same run (median seconds and their ratio; target <= 1.5).
2b. **SECOND**: the latency comparison of 1. at ``--second-config`` (default ``second``: 0.1 x 0.1 x
   0.2 m voxels, 3D sparse encoder), and the training step of the SECOND model at
   ``--second-step-config`` (default ``second-cpu``) against the PointPillars model at
   ``--pillar-step-config`` (default ``cpu``), both with the corrector, alternately in the same run
   (ratio SECOND / PointPillars; target <= 2). ``--skip-second`` leaves them out, ``--only-second``
   runs only them.
3. **Loader**: samples per second of one DataLoader worker reading the build's shards (with the
   training augmentation), against reading the same samples with the devkit and computing the
   labels on the fly the way a ``__getitem__`` would without a build (multi-sweep loading as
   ``LidarPointCloud.from_file_multisweep`` does, ``NuScenes.get_boxes`` per sweep,
   ``points_in_box`` per box, flow ``R p - p``); the devkit's table load is done once, untimed.

The synthetic dataroot and its build are made once under ``--work`` (default ``bench/_work/model``).

Usage::

    .venv/bin/python bench/bench_model.py [--device cpu|cuda] [--reps 5] [--loader-samples 6] [--threads N]
        [--step-config cpu] [--step-reps 5] [--skip-second | --only-second] [--clock wall|cpu]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _devkit_reference import devkit_labels  # noqa: E402  (bench/ is on sys.path when run as a script)
from flowdet.config import apply_overrides, load_config  # noqa: E402
from flowdet.data import BuildSource, FlowDetDataset, collate  # noqa: E402
from flowdet.losses import FlowDetLoss  # noqa: E402
from flowdet.model import FlowDet  # noqa: E402

VERSION = "v1.0-mini"


def ensure_build(work: Path, scenes: int, duration: float) -> tuple[Path, Path]:
    """A synthetic dataroot and its build under ``work`` (made once)."""
    from nusc_flowgt.build import BuildConfig, build_infos
    from nusc_flowgt.synthetic import make_synthetic

    root, out = work / "nuscenes", work / "out"
    if not (root / VERSION).is_dir():
        make_synthetic(root, VERSION, scenes=scenes, duration=duration, seed=0)
    if not (out / "manifest.json").is_file():
        build_infos(root, VERSION, out, BuildConfig())
    return root, out


#: the clock of the model timings: wall time (``--clock wall``, default) or this process's CPU time
#: (``--clock cpu``: all its threads together; on a machine shared with other jobs it counts only the
#: time the measured code really ran, so use it with ``--threads 1``).
_CLOCK: dict[str, Any] = {"fn": time.perf_counter}


def clock() -> float:
    """Seconds on the selected clock (see :data:`_CLOCK`)."""
    return _CLOCK["fn"]()


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def latency(cfg_name: str, batch: Any, device: torch.device, reps: int,
            overrides: tuple[str, ...] = ()) -> dict[str, Any]:
    """Forward + decode seconds with and without the corrector (inference mode).

    The two models run alternately, ``reps`` times each after one warm-up run, so that load
    from other processes hits both alike; the median and the minimum are reported.
    """
    models = {}
    for key, corrector in (("corrector", True), ("no_corrector", False)):
        cfg = apply_overrides(load_config(cfg_name), [*overrides, f"model.corrector={str(corrector).lower()}"])
        torch.manual_seed(0)
        models[key] = FlowDet(cfg).to(device).eval()
    return _alternate_latency(models, batch, device, reps, "corrector", "no_corrector")


def _alternate_latency(models: dict[str, FlowDet], batch: Any, device: torch.device, reps: int,
                       num: str, den: str) -> dict[str, Any]:
    """Forward + decode seconds of ``models`` run alternately (inference mode); ratios ``num / den``."""
    batch = batch.to(device)
    times: dict[str, list[float]] = {k: [] for k in models}
    with torch.inference_mode():
        for i in range(reps + 1):
            for key, model in models.items():
                sync(device)
                t0 = clock()
                model.detect(model(batch))
                sync(device)
                if i:  # the first round warms up allocators and kernels
                    times[key].append(clock() - t0)
    res: dict[str, Any] = {k: {"median_s": statistics.median(v), "min_s": min(v), "reps": reps,
                               "params": sum(p.numel() for p in models[k].parameters())}
                           for k, v in times.items()}
    res["ratio_median"] = res[num]["median_s"] / res[den]["median_s"]
    res["ratio_min"] = res[num]["min_s"] / res[den]["min_s"]
    return res


def train_step_time(cfg_name: str, batch: Any, device: torch.device, reps: int,
                    overrides: tuple[str, ...] = ()) -> dict[str, Any]:
    """Seconds of one training step (forward, loss, backward, AdamW step) with and without the corrector.

    The two models alternate, ``reps`` times each after one warm-up step, so that load from other
    processes hits both alike; the median and the minimum are reported, and their ratios.
    """
    runs = {}
    for key, corrector in (("corrector", True), ("no_corrector", False)):
        cfg = apply_overrides(load_config(cfg_name), [*overrides, f"model.corrector={str(corrector).lower()}"])
        torch.manual_seed(0)
        model = FlowDet(cfg).to(device).train()
        runs[key] = (model, FlowDetLoss(cfg), torch.optim.AdamW(model.parameters(), lr=1e-4))
    return _alternate_steps(runs, batch, device, reps, "corrector", "no_corrector")


def backbone_step_time(second_cfg: str, pillar_cfg: str, batch: Any, device: torch.device, reps: int,
                       overrides: tuple[str, ...] = ()) -> dict[str, Any]:
    """Training-step seconds of the SECOND model against the PointPillars model (both with the corrector,
    each at its own config), alternately in one run; ratios SECOND / PointPillars."""
    runs = {}
    for key, name in (("second", second_cfg), ("pillars", pillar_cfg)):
        cfg = apply_overrides(load_config(name), list(overrides))
        torch.manual_seed(0)
        model = FlowDet(cfg).to(device).train()
        runs[key] = (model, FlowDetLoss(cfg), torch.optim.AdamW(model.parameters(), lr=1e-4))
    return _alternate_steps(runs, batch, device, reps, "second", "pillars")


def _alternate_steps(runs: dict[str, tuple[FlowDet, FlowDetLoss, torch.optim.Optimizer]], batch: Any,
                     device: torch.device, reps: int, num: str, den: str) -> dict[str, Any]:
    """Training-step seconds of ``runs`` (model, loss, optimizer) alternately; ratios ``num / den``."""
    batch = batch.to(device)
    times: dict[str, list[float]] = {k: [] for k in runs}
    for i in range(reps + 1):
        for key, (model, crit, opt) in runs.items():
            sync(device)
            t0 = clock()
            loss, _ = crit(model, model(batch), batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sync(device)
            if i:
                times[key].append(clock() - t0)
    res: dict[str, Any] = {k: {"median_s": statistics.median(v), "min_s": min(v), "reps": reps}
                           for k, v in times.items()}
    res["ratio_median"] = res[num]["median_s"] / res[den]["median_s"]
    res["ratio_min"] = res[num]["min_s"] / res[den]["min_s"]
    return res


def sparse_vs_dense(cfg_name: str, batch: Any, device: torch.device, reps: int, channels: int = 16) -> dict[str, Any]:
    """One submanifold 3x3x3 conv (``channels`` -> ``channels``) on the voxels of ``batch`` at the voxel
    grid of ``cfg_name`` against ``torch.nn.functional.conv3d`` on the same grid made dense, forward and
    forward + backward, alternately (median seconds). The rulebook is built once, untimed, as every
    submanifold layer of a stage after the first reuses it; its build time is reported apart."""
    import torch.nn.functional as F

    from flowdet.model.pillars import BEVGrid
    from flowdet.model.sparse import SubMConv3d, submanifold_rulebook
    from flowdet.model.voxel import MeanVFE, VoxelGrid

    cfg = load_config(cfg_name)
    grid = VoxelGrid.from_config(cfg.grid)
    pts = batch.points.to(device)
    keep = BEVGrid.from_config(cfg).in_range(pts[:, :3])
    vox = MeanVFE(grid)(pts[keep], batch.point_batch.to(device)[keep], batch.batch_size)
    gen = torch.Generator().manual_seed(0)
    feats = torch.randn(vox.features.shape[0], channels, generator=gen).to(device)
    x = vox.replace_features(feats.requires_grad_(True))
    torch.manual_seed(0)
    conv = SubMConv3d(channels, channels).to(device)
    sync(device)
    t0 = clock()
    submanifold_rulebook(x, conv.kernel)
    sync(device)
    rulebook_s = clock() - t0
    conv(x)                                               # builds and caches the rulebook
    dense = x.dense().detach().requires_grad_(True)
    weight = conv.dense_weight().detach().requires_grad_(True)
    runs = {"sparse_fwd": lambda: conv(x),
            "dense_fwd": lambda: F.conv3d(dense, weight, padding=1),
            "sparse_fwd_bwd": lambda: conv(x).features.sum().backward(),
            "dense_fwd_bwd": lambda: F.conv3d(dense, weight, padding=1).sum().backward()}
    times: dict[str, list[float]] = {k: [] for k in runs}
    for i in range(reps + 1):
        for key, fn in runs.items():
            sync(device)
            t0 = clock()
            if key.endswith("fwd"):
                with torch.no_grad():
                    fn()
            else:
                fn()
            sync(device)
            if i:
                times[key].append(clock() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    nz, ny, nx = grid.shape
    return {"config": cfg_name, "voxels": int(x.features.shape[0]), "grid": [nz, ny, nx],
            "active_fraction": x.features.shape[0] / (batch.batch_size * nz * ny * nx), "channels": channels,
            "rulebook_s": rulebook_s, "median_s": med, "reps": reps,
            "dense_over_sparse_fwd": med["dense_fwd"] / med["sparse_fwd"],
            "dense_over_sparse_fwd_bwd": med["dense_fwd_bwd"] / med["sparse_fwd_bwd"]}


def loader_rate(out: Path, split: str, n: int, augment: bool) -> float:
    """Samples per second of one DataLoader worker over the first ``n`` samples of the split."""
    from torch.utils.data import DataLoader, Subset

    cfg = load_config("paper", [f"data.augment={str(augment).lower()}"])
    ds = FlowDetDataset(BuildSource(out, split), cfg.data, train=True)
    loader = DataLoader(Subset(ds, list(range(n))), batch_size=1, num_workers=1, collate_fn=collate)
    it = iter(loader)
    next(it)                                   # worker start-up and the first sample, untimed
    t0 = time.perf_counter()
    got = sum(1 for _ in it)
    return got / (time.perf_counter() - t0)


def devkit_rate(root: Path, tokens: list[str], nsweeps: int, margin: float, threshold: float) -> float:
    """Samples per second of the on-the-fly devkit pipeline (one process, tables loaded untimed)."""
    from nuscenes import NuScenes

    nusc = NuScenes(VERSION, str(root), verbose=False)
    devkit_labels(nusc, tokens[0], nsweeps, margin, threshold)        # warm-up, untimed
    t0 = time.perf_counter()
    for tok in tokens[1:]:
        devkit_labels(nusc, tok, nsweeps, margin, threshold)
    return (len(tokens) - 1) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="paper")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--loader-samples", type=int, default=6)
    ap.add_argument("--work", type=Path, default=ROOT / "bench" / "_work" / "model")
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--skip-loader", action="store_true")
    ap.add_argument("--step-config", default="cpu", help="config of the training-step comparison")
    ap.add_argument("--step-reps", type=int, default=5)
    ap.add_argument("--skip-step", action="store_true")
    ap.add_argument("--second-config", default="second", help="config of the SECOND latency comparison")
    ap.add_argument("--second-step-config", default="second-cpu",
                    help="SECOND config of the SECOND / PointPillars training-step comparison")
    ap.add_argument("--pillar-step-config", default="cpu",
                    help="PointPillars config of the SECOND / PointPillars training-step comparison")
    ap.add_argument("--skip-second", action="store_true", help="no SECOND measurements")
    ap.add_argument("--only-second", action="store_true", help="only the SECOND measurements")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="model timings in wall seconds or in this process's CPU seconds (cpu: for a machine "
                         "shared with other jobs, with --threads 1)")
    ap.add_argument("--set", action="append", default=[], help="config override for both models (repeatable)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.clock == "cpu":
        _CLOCK["fn"] = time.process_time
    device = torch.device(args.device)
    root, out = ensure_build(args.work, args.scenes, args.duration)
    src = BuildSource(out)
    from nusc_flowgt.io import BuildReader

    sweeps = BuildReader(out).infos(src.split).column("num_sweeps").to_pylist()
    full = sweeps.index(max(sweeps))                 # a sample with the whole 10-sweep window
    batch = collate([src.read(full)])
    report: dict[str, Any] = {"device": str(device), "torch_threads": torch.get_num_threads(), "clock": args.clock,
                              "loadavg_start": os.getloadavg()[0], "points": int(batch.points.shape[0])}
    second = sweeps.index(max(sweeps), full + 1) if sweeps.count(max(sweeps)) > 1 else full
    pair = collate([src.read(full), src.read(second)])
    if not args.only_second:
        report["latency"] = latency(args.config, batch, device, args.reps, tuple(args.set))
        lat = report["latency"]
        print(f"[latency] {args.config} config, {report['points']} points, {device}: corrector "
              f"{lat['corrector']['median_s'] * 1e3:.0f} ms, no-corrector "
              f"{lat['no_corrector']['median_s'] * 1e3:.0f} ms, "
              f"ratio {lat['ratio_median']:.3f} (min-based {lat['ratio_min']:.3f}; target <= 1.25)")
    if not args.skip_second:
        report["sparse_conv"] = sc = sparse_vs_dense(args.second_step_config, batch, device, args.reps)
        print(f"[sparse conv] {sc['config']} voxel grid {sc['grid']}, {sc['voxels']} voxels "
              f"({100 * sc['active_fraction']:.2f} % active), {sc['channels']} channels, {device}: submanifold "
              f"{sc['median_s']['sparse_fwd'] * 1e3:.0f} ms forward / {sc['median_s']['sparse_fwd_bwd'] * 1e3:.0f} ms "
              f"forward+backward, dense conv3d {sc['median_s']['dense_fwd'] * 1e3:.0f} / "
              f"{sc['median_s']['dense_fwd_bwd'] * 1e3:.0f} ms: {sc['dense_over_sparse_fwd']:.1f}x / "
              f"{sc['dense_over_sparse_fwd_bwd']:.1f}x; rulebook {sc['rulebook_s'] * 1e3:.0f} ms once per stage")
        report["second_latency"] = lat = latency(args.second_config, batch, device, args.reps, tuple(args.set))
        print(f"[SECOND latency] {args.second_config} config, {report['points']} points, {device}: corrector "
              f"{lat['corrector']['median_s'] * 1e3:.0f} ms, no-corrector "
              f"{lat['no_corrector']['median_s'] * 1e3:.0f} ms, "
              f"ratio {lat['ratio_median']:.3f} (min-based {lat['ratio_min']:.3f}; target <= 1.25)")
        report["second_step"] = st = backbone_step_time(args.second_step_config, args.pillar_step_config, pair,
                                                        device, args.step_reps, tuple(args.set))
        print(f"[SECOND / PointPillars step] {args.second_step_config} against {args.pillar_step_config}, "
              f"batch of 2 ({int(pair.points.shape[0])} points), {device}: SECOND "
              f"{st['second']['median_s']:.2f} s, PointPillars {st['pillars']['median_s']:.2f} s, "
              f"ratio {st['ratio_median']:.2f} (min-based {st['ratio_min']:.2f}; target <= 2)")
    if not args.skip_step and not args.only_second:
        report["train_step"] = st = train_step_time(args.step_config, pair, device, args.step_reps, tuple(args.set))
        print(f"[train step] {args.step_config} config, batch of 2 ({int(pair.points.shape[0])} points), {device}: "
              f"corrector {st['corrector']['median_s']:.2f} s, no-corrector {st['no_corrector']['median_s']:.2f} s, "
              f"ratio {st['ratio_median']:.2f} (min-based {st['ratio_min']:.2f}; target <= 1.5)")
    if not args.skip_loader and not args.only_second:
        n = min(args.loader_samples, len(src))
        bcfg = BuildReader(out).config
        gt = bcfg.get("gt", {})
        report["loader"] = {
            "samples": n,
            "build_per_worker_sps": loader_rate(out, src.split, n, augment=False),
            "build_augmented_per_worker_sps": loader_rate(out, src.split, n, augment=True),
            "devkit_on_the_fly_sps": devkit_rate(root, src.tokens()[:n], int(bcfg["nsweeps"]),
                                                 float(gt.get("box_margin", 0.1)),
                                                 float(gt.get("dynamic_threshold", 0.5))),
        }
        ld = report["loader"]
        ld["speedup"] = ld["build_per_worker_sps"] / ld["devkit_on_the_fly_sps"]
        print(f"[loader] per worker: build {ld['build_per_worker_sps']:.2f} samples/s "
              f"({ld['build_augmented_per_worker_sps']:.2f} with augmentation), devkit on the fly "
              f"{ld['devkit_on_the_fly_sps']:.2f} samples/s: {ld['speedup']:.1f}x")
    report["loadavg_end"] = os.getloadavg()[0]
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
