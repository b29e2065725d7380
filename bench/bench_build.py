"""Benchmark `flowgt build-infos` on nuScenes-scale synthetic data.

Compares, per core and in one run:

* build-infos (``workers=1``) against a **reference pipeline** written here the way users compute the
  same labels today with the devkit: multi-sweep loading as ``LidarPointCloud.from_file_multisweep``
  does (one ``from_file`` + 4x4 chain per sweep), ``NuScenes.get_boxes`` per sweep, boxes moved into
  the reference LiDAR frame, ``points_in_box`` per box, flow ``R p - p`` per box, the dynamic flag from
  the box centers, and one ``.npz`` per sample (target: build >= 15x faster);
* build-infos against the **I/O floor**: read the same sweep files the way the build reads them
  (``read_pcd_bin`` into one reused buffer, the next sample's window prefetched while the current one
  is read) and write the same bytes (the shards') the way the build writes them: each sample's share
  after its reads, made durable behind the writes as the build does (``SyncedWriter``), one fsync and
  rename per shard (target: within 2x). Without the prefetch, or with each shard written whole and
  then fsynced, the floor would be slower (measured; the second is printed too), and the ratio would
  flatter the build;
* shard bytes against the input ``.pcd.bin`` bytes used (target: <= 0.75x, labels included).

Before each timed run the input files are dropped from the page cache (``posix_fadvise DONTNEED``
on the bench's own files), so every pipeline reads from disk. The table load (the same devkit
``NuScenes`` load for everyone) is timed separately and left out of the per-sample times. Both
pipelines are warmed up first (one untimed build, two untimed reference samples). ``--repeats N``
runs N rounds of (build, reference, floor), alternating so that the shared machine's load hits all
three alike; ratios are taken within each round and their median is reported (use N >= 3 on a busy
machine).

Usage::

    .venv/bin/python bench/bench_build.py [--scenes 2] [--duration 20] [--seed 0] [--repeats 3]
        [--work bench/_work/build]
"""
from __future__ import annotations

import os

# One core per pipeline: no BLAS threads (the devkit's points_in_box would otherwise use two).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, NamedTuple  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _devkit_reference import devkit_labels  # noqa: E402  (bench/ is on sys.path when run as a script)
from nusc_flowgt.build import BuildConfig, BuildProgress, Manifest, build_infos  # noqa: E402
from nusc_flowgt.io import SyncedWriter, advise_files, prefetch, read_pcd_bin  # noqa: E402

TRAINVAL_SAMPLES = 34_149
VERSION = "v1.0-mini"


def drop_cache(paths: list[Path]) -> None:
    """Evict files from the page cache (our own bench files only) so the next read comes from disk."""
    if hasattr(os, "POSIX_FADV_DONTNEED"):
        advise_files(paths, os.POSIX_FADV_DONTNEED, datasync=True)


def input_files(dataroot: Path) -> list[Path]:
    return sorted(p for sub in ("samples", "sweeps") for p in (dataroot / sub).rglob("*.pcd.bin"))


# ---------------------------------------------------------------- the reference pipeline

def reference_sample(nusc: Any, token: str, nsweeps: int, margin: float, threshold: float, out_dir: Path) -> int:
    """Labels and flows of one sample the devkit way, written to disk like a build; returns the number of points."""
    arrays = devkit_labels(nusc, token, nsweeps, margin, threshold)
    path = out_dir / f"{token}.npz"
    np.savez(path, **arrays)
    with open(path, "rb+") as f:
        os.fsync(f.fileno())
    return int(arrays["instance"].shape[0])


# ---------------------------------------------------------------- the I/O floor

def cpu_seconds() -> float:
    """User + system CPU seconds of this process and its finished children."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def system_seconds() -> float:
    """System (kernel) CPU seconds of this process and its finished children: reads, writes, page cache."""
    t = os.times()
    return t.system + t.children_system


def io_floor(dataroot: Path, build_out: Path, out_dir: Path, interleaved: bool = True) -> tuple[float, float, float]:
    """Read every sweep file of every window as the build does (the same reader into one reused buffer,
    the next window prefetched while this one is read) and write the shards' bytes, one shard at a time.
    Returns wall, CPU and system seconds.

    ``interleaved`` (the floor the target is measured against): the build's write pattern without its
    computing. After each sample's reads, that sample's share of the shard's bytes is written, made
    durable behind the writes by the build's own writer (:class:`~nusc_flowgt.io.SyncedWriter`), and the
    shard is fsynced and renamed at its end. Without: each shard is written whole after its samples'
    reads, then fsynced (a looser floor, which waits for the whole shard's sync and so
    flatters the build)."""
    import pyarrow.parquet as pq

    manifest = json.loads((build_out / "manifest.json").read_text())
    payload = {e["path"]: (build_out / e["path"]).read_bytes() for e in manifest["shards"]}
    by_shard: dict[str, list[list[str]]] = {}
    for e in manifest["infos"]:
        t = pq.read_table(build_out / e["path"], columns=["shard", "sweep_paths"]).to_pydict()
        for shard, paths in zip(t["shard"], t["sweep_paths"]):
            by_shard.setdefault(shard, []).append(paths)
    out_dir.mkdir(parents=True, exist_ok=True)
    largest = max((dataroot / rel).stat().st_size for samples in by_shard.values() for paths in samples
                  for rel in paths)
    buf = np.empty(largest // 4 + 5, dtype=np.float32)  # one buffer for every file, as the build reads them
    t0, c0, s0 = time.perf_counter(), cpu_seconds(), system_seconds()
    for shard, samples in by_shard.items():
        data = memoryview(payload[shard])
        share = -(-len(data) // len(samples))   # bytes written after each sample's reads (interleaved)
        tmp = out_dir / (Path(shard).name + ".tmp")
        f = open(tmp, "wb")
        w = SyncedWriter(f) if interleaved else None
        for i, paths in enumerate(samples):
            if i + 1 < len(samples):
                prefetch([dataroot / rel for rel in samples[i + 1]])
            for rel in paths:
                read_pcd_bin(dataroot / rel, buf)
            if w is not None:
                w.write(data[i * share:(i + 1) * share])
        if w is not None:
            w.close()                            # flush, the background sync's rest, fsync, close
        else:
            with f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, out_dir / Path(shard).name)
    return time.perf_counter() - t0, cpu_seconds() - c0, system_seconds() - s0


# ---------------------------------------------------------------- main

def gt_math_seconds(nusc: Any, dataroot: Path) -> float:
    """CPU seconds of compute_sample_gt over every sample (inputs prepared outside the timing)."""
    from nusc_flowgt.build import compute_sample_arrays
    from nusc_flowgt.gt import compute_sample_gt
    from nusc_flowgt.plan import make_plans

    cfg = BuildConfig()
    total = 0.0
    for pi, plan in enumerate(make_plans(nusc, cfg.nsweeps)):
        for si, s in enumerate(plan.samples):
            arrs = compute_sample_arrays(dataroot, plan, s, cfg)
            tracks = [plan.tracks[i] for i in s.instances]
            args = (arrs.points["xyz"], arrs.points["sweep_index"], plan.sweep_times_of(s), plan.global_T_W(s),
                    tracks, s.annotated, cfg.nsweeps, cfg.gt)
            if pi == si == 0:
                compute_sample_gt(*args)    # untimed: a first call may compile its kernels (numba's cache)
            c0 = time.process_time()
            compute_sample_gt(*args)
            total += time.process_time() - c0
    return total


class BuildRun(NamedTuple):
    """One timed build-infos run."""

    wall: float          # seconds after the table load
    cpu: float           # CPU seconds after the table load
    sys: float           # of which system (kernel) seconds
    tables: float        # table-load seconds
    manifest: Manifest
    first_sample: float  # seconds from the table load to the first finished sample (worker start-up)


def timed_build(dataroot: Path, out: Path, workers: int) -> BuildRun:
    """Run build-infos into ``out`` (removed first) after dropping the inputs from the page cache."""
    shutil.rmtree(out, ignore_errors=True)
    marks: dict[str, float] = {}

    def progress(ev: BuildProgress) -> None:
        if ev.stage == "tables" and ev.done == 1:
            marks["tables_done"] = time.perf_counter()
            marks["tables_cpu"] = cpu_seconds()
            marks["tables_sys"] = system_seconds()
        if ev.stage == "build" and ev.done == 1 and "first_sample" not in marks:
            marks["first_sample"] = time.perf_counter()

    drop_cache(input_files(dataroot))
    t0 = time.perf_counter()
    manifest = build_infos(dataroot, VERSION, out, BuildConfig(), workers=workers, progress=progress)
    t1, c1, s1 = time.perf_counter(), cpu_seconds(), system_seconds()
    return BuildRun(wall=t1 - marks["tables_done"], cpu=c1 - marks["tables_cpu"], sys=s1 - marks["tables_sys"],
                    tables=marks["tables_done"] - t0,
                    manifest=manifest, first_sample=marks.get("first_sample", t1) - marks["tables_done"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--duration", type=float, default=20.0,
                    help="seconds per scene (20 = a nuScenes scene: 40 samples, so per-scene costs weigh as there)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=ROOT / "bench" / "_work" / "build")
    ap.add_argument("--reference-samples", type=int, default=0, help="samples for the reference (0 = all)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="rounds of (one-core build, reference, floor); medians of the per-round ratios are reported")
    args = ap.parse_args()

    from nusc_flowgt.synthetic import make_synthetic

    work = args.work.resolve()
    data = work / f"synthetic-{args.scenes}x{args.duration:g}s-seed{args.seed}"
    if not (data / VERSION / "sample.json").is_file():
        print(f"generating {args.scenes} scenes x {args.duration} s into {data} ...", flush=True)
        make_synthetic(data, VERSION, scenes=args.scenes, duration=args.duration, seed=args.seed, overwrite=True)

    from nuscenes.nuscenes import NuScenes
    import numcodecs  # noqa: F401  - one-off imports, not part of any per-sample time
    import pyarrow.parquet  # noqa: F401
    import zarr  # noqa: F401

    t0 = time.perf_counter()
    nusc = NuScenes(VERSION, str(data), verbose=False)
    t_tables = time.perf_counter() - t0
    tokens = [s["token"] for s in nusc.sample]
    files = input_files(data)
    pts_per_sweep = np.mean([f.stat().st_size / 20 for f in files])
    boxes_per_sample = np.mean([len(s["anns"]) for s in nusc.sample])

    cfg = BuildConfig().gt
    ref_tokens = tokens if args.reference_samples <= 0 else tokens[:args.reference_samples]
    ref_dir = work / "reference"
    reps = max(1, args.repeats)

    # 0. Warm-up, untimed and the same for both pipelines: a whole build and two reference samples, so
    #    that neither pays first-call costs (lazy imports, allocator growth, first numpy/BLAS calls) in
    #    its timing; a real build runs for hours, so its per-sample cost is the warm one.
    timed_build(data, work / "warmup", workers=1)
    shutil.rmtree(work / "warmup", ignore_errors=True)
    shutil.rmtree(ref_dir, ignore_errors=True)
    ref_dir.mkdir(parents=True)
    for t in tokens[:2]:
        reference_sample(nusc, t, BuildConfig().nsweeps, cfg.box_margin, cfg.dynamic_threshold, ref_dir)

    # 1-3. Rounds of: build-infos on one core (in-process), the reference pipeline, the I/O floor. The
    #      pipelines alternate so that a change in the shared machine's load hits all three alike; each
    #      ratio is taken within a round and the median over the rounds is reported.
    floor_dir = work / "floor"
    runs, ref_runs, floor_runs, plain_runs = [], [], [], []
    for _ in range(reps):
        runs.append(timed_build(data, work / "build-w1", workers=1))
        shutil.rmtree(ref_dir, ignore_errors=True)
        ref_dir.mkdir(parents=True)
        drop_cache(files)
        t0, c0 = time.perf_counter(), cpu_seconds()
        ref_points = sum(reference_sample(nusc, t, BuildConfig().nsweeps, cfg.box_margin, cfg.dynamic_threshold,
                                          ref_dir) for t in ref_tokens)
        ref_runs.append((time.perf_counter() - t0, cpu_seconds() - c0))
        shutil.rmtree(floor_dir, ignore_errors=True)
        drop_cache(files)
        floor_runs.append(io_floor(data, work / "build-w1", floor_dir))
        shutil.rmtree(floor_dir, ignore_errors=True)
        drop_cache(files)
        plain_runs.append(io_floor(data, work / "build-w1", floor_dir, interleaved=False))
    t_build, c_build = float(np.median([r.wall for r in runs])), float(np.median([r.cpu for r in runs]))
    t_build_tables, manifest = runs[-1].tables, runs[-1].manifest
    t_ref, c_ref = float(np.median([r[0] for r in ref_runs])), float(np.median([r[1] for r in ref_runs]))
    t_floor, c_floor = float(np.median([r[0] for r in floor_runs])), float(np.median([r[1] for r in floor_runs]))
    n = manifest.counts.samples
    nr = len(ref_tokens)
    # per-round ratios: (reference per sample) / (build per sample), (build) / (floor); wall and CPU
    speed_rounds = [(rr[0] / nr) / (br.wall / n) for br, rr in zip(runs, ref_runs)]
    floor_rounds = [br.wall / fr[0] for br, fr in zip(runs, floor_runs)]
    plain_floor = float(np.median([br.wall / fr[0] for br, fr in zip(runs, plain_runs)]))
    speed_wall = float(np.median(speed_rounds))
    speed_cpu = float(np.median([(rr[1] / nr) / (br.cpu / n) for br, rr in zip(runs, ref_runs)]))
    floor_wall = float(np.median(floor_rounds))
    floor_cpu = float(np.median([br.cpu / fr[1] for br, fr in zip(runs, floor_runs)]))
    rss_main_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    # 4. build-infos on 2 worker processes, once
    run2 = timed_build(data, work / "build-w2", workers=2)
    t_build2, first1, first2 = run2.wall, runs[-1].first_sample, run2.first_sample
    rss_child_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024

    # 5. the GT math alone (nusc_flowgt.gt.compute_sample_gt) on the same samples, for the breakdown
    c_gt = gt_math_seconds(nusc, data)

    c = manifest.counts
    per_build = t_build / n
    per_ref = t_ref / len(ref_tokens)
    per_floor = t_floor / n
    ratio_bytes = c.shard_bytes / c.input_bytes
    print()
    print(f"dataset: {len(nusc.scene)} scenes, {n} samples, {len(files)} sweeps, {pts_per_sweep:,.0f} points/sweep, "
          f"{boxes_per_sample:.1f} boxes/sample, {c.points / n:,.0f} points/sample")
    print(f"table load (devkit, same for all, excluded below): {t_tables:.2f} s here, "
          f"{t_build_tables:.2f} s inside build-infos")
    print(f"per sample, one core    wall ms    CPU ms   (after a warm-up; median of {reps} round(s))")
    print(f"build-infos           {per_build * 1e3:9.1f} {c_build / n * 1e3:9.1f}   ({t_build:.2f} s for {n} samples)")
    print(f"reference (devkit)    {per_ref * 1e3:9.1f} {c_ref / nr * 1e3:9.1f}   ({nr} samples, "
          f"{ref_points / nr:,.0f} points/sample)")
    print(f"I/O floor             {per_floor * 1e3:9.1f} {c_floor / n * 1e3:9.1f}")
    s_build = float(np.median([r.sys for r in runs]))
    s_floor = float(np.median([r[2] for r in floor_runs]))
    print(f"  CPU in the kernel   build {s_build / n * 1e3:.1f}, floor {s_floor / n * 1e3:.1f} ms/sample (system time: "
          f"reads, writes, page cache); in user code build {(c_build - s_build) / n * 1e3:.1f}, floor "
          f"{(c_floor - s_floor) / n * 1e3:.1f}")
    print(f"  of which GT math    {'':9s} {c_gt / n * 1e3:9.1f}   (nusc_flowgt.gt.compute_sample_gt)")
    print(f"build-infos, 2 workers: {t_build2 / n * 1e3:.1f} ms/sample wall (speed-up {t_build / t_build2:.2f}x; "
          f"{os.cpu_count()} cores, shared; {len(nusc.scene)} scenes, one per worker, so the worker start-up below "
          "weighs heavily: bench_scale.py measures scaling on more scenes)")
    print(f"  first sample done after {first2:.2f} s with 2 worker processes ({first1:.2f} s in-process): "
          "worker start-up, paid once per build")
    print(f"speed-up vs reference : {speed_wall:6.1f}x wall, {speed_cpu:6.1f}x CPU (target >= 15x; median of "
          f"the per-round ratios; rounds {min(speed_rounds):.1f}-{max(speed_rounds):.1f}x wall)")
    print(f"build / I/O floor     : {floor_wall:6.2f}x wall, {floor_cpu:6.1f}x CPU (target <= 2x; rounds "
          f"{min(floor_rounds):.2f}-{max(floor_rounds):.2f}x wall; the floor's CPU time is the page cache's work "
          "for its reads and writes, which the build pays too)")
    print("  per round, ms/sample wall: build " + " ".join(f"{r.wall / n * 1e3:.1f}" for r in runs)
          + " | floor " + " ".join(f"{f[0] / n * 1e3:.1f}" for f in floor_runs))
    print("  against the whole-shard floor (each shard written whole after its reads, then fsynced): "
          f"{plain_floor:.2f}x "
          "(floor " + " ".join(f"{f[0] / n * 1e3:.1f}" for f in plain_runs) + " ms/sample)")
    print(f"shard / input bytes   : {ratio_bytes:6.3f}    (target <= 0.75; {c.shard_bytes / 1e6:.1f} MB / "
          f"{c.input_bytes / 1e6:.1f} MB)")
    print(f"peak RSS: main process {rss_main_mb:.0f} MB (devkit tables included), "
          f"largest worker {rss_child_mb:.0f} MB")
    proj = TRAINVAL_SAMPLES * per_build / 2
    proj_ref = TRAINVAL_SAMPLES * per_ref / 2
    print(f"projected v1.0-trainval ({TRAINVAL_SAMPLES:,} samples) on 2 cores: {proj / 3600:.2f} h at perfect "
          f"scaling, {proj * 2 / 1.4 / 3600:.2f} h at the 1.4x that bench_scale.py measures here (+ table load); "
          f"reference {proj_ref / 3600:.1f} h")


if __name__ == "__main__":
    main()
