"""Benchmark build-infos scaling: 1 and 2 workers on the local executor and on Ray, in one run.

On one synthetic dataset, in one process and one run, builds the same output four ways:
``local`` with 1 and 2 workers (in-process / a 2-process pool) and ``ray`` with 1 and 2 tasks in flight
on a local Ray instance of ``--ray-cpus`` CPUs (started once; its start-up time is reported
apart). Every build must give the same bytes (checked). Each configuration runs ``--repeats``
times in rotation and keeps its fastest run; times are for the whole ``build_infos`` call and for
its build stage alone (first to last per-sample progress event: the shard work that the executor
schedules; table load, planning, preflight and infos are the same for all).

Printed: samples/s per configuration and the ratios

* scaling   = throughput(2 workers) / throughput(1 worker), per executor (ideal: 2.0 on 2 free cores);
* Ray cost  = time(ray) / time(local) at the same worker count (1.0 = no overhead).

Usage::

    .venv/bin/python bench/bench_scale.py [--scenes 10] [--duration 4] [--repeats 2] [--ray-cpus 2]
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core per worker

import argparse  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nusc_flowgt.build import BuildProgress, build_infos  # noqa: E402

VERSION = "v1.0-mini"
CONFIGS: tuple[tuple[str, int], ...] = (("local", 1), ("local", 2), ("ray", 1), ("ray", 2))


def tree_digest(root: Path) -> str:
    """One sha256 over every file's relative path and bytes."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(root).as_posix().encode())
            h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def timed_build(data: Path, out: Path, executor: str, workers: int) -> tuple[float, float, int]:
    """(whole call s, build stage s, samples) of one fresh build."""
    shutil.rmtree(out, ignore_errors=True)
    marks: list[float] = []

    def progress(ev: BuildProgress) -> None:
        if ev.stage == "build":
            marks.append(time.perf_counter())

    t0 = time.perf_counter()
    m = build_infos(data, VERSION, out, workers=workers, executor=executor, progress=progress)
    t1 = time.perf_counter()
    return t1 - t0, marks[-1] - marks[0], m.counts.samples


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--ray-cpus", type=int, default=2)
    ap.add_argument("--work", type=Path, default=ROOT / "bench" / "_work" / "scale")
    args = ap.parse_args()

    try:
        import ray
    except ImportError:
        sys.exit("bench_scale needs Ray: pip install .[ray]")
    from nusc_flowgt.synthetic import make_synthetic

    data = args.work / "nuscenes"
    stamp = args.work / "dataset.json"
    opts = {"scenes": args.scenes, "duration": args.duration, "seed": args.seed}
    if not (stamp.is_file() and json.loads(stamp.read_text()) == opts):
        print(f"generating {args.scenes} scenes x {args.duration} s into {data} ...", flush=True)
        make_synthetic(data, VERSION, overwrite=True, **opts)
        stamp.write_text(json.dumps(opts))

    t = time.perf_counter()
    ray.init(num_cpus=args.ray_cpus, include_dashboard=False, logging_level="WARNING")
    t_ray_init = time.perf_counter() - t

    # Warm-up (page cache, forkserver, Ray workers), then the timed rotation.
    timed_build(data, args.work / "out-warm", "local", 1)
    timed_build(data, args.work / "out-warm", "ray", 2)
    best: dict[tuple[str, int], tuple[float, float]] = {}
    digests: dict[tuple[str, int], str] = {}
    n = 0
    for _ in range(args.repeats):
        for cfg in CONFIGS:
            out = args.work / f"out-{cfg[0]}-{cfg[1]}"
            whole, stage, n = timed_build(data, out, *cfg)
            old = best.get(cfg, (float("inf"), float("inf")))
            best[cfg] = (min(old[0], whole), min(old[1], stage))
            digests[cfg] = tree_digest(out)
    ray.shutdown()
    same = len(set(digests.values())) == 1

    print()
    print(f"dataset: {args.scenes} scenes x {args.duration} s, {n} samples; machine: {os.cpu_count()} cores; "
          f"Ray: local instance, {args.ray_cpus} CPUs (start-up {t_ray_init:.1f} s, excluded)")
    print(f"byte-identical outputs across the 4 configurations: {'yes' if same else 'NO'}")
    print()
    print("executor  workers   whole s   samples/s   build-stage s   samples/s")
    for cfg in CONFIGS:
        whole, stage = best[cfg]
        print(f"{cfg[0]:8s}  {cfg[1]:7d}  {whole:8.2f}  {n / whole:10.2f}  {stage:14.2f}  {n / stage:10.2f}")
    print()
    for ex in ("local", "ray"):
        w, s = best[(ex, 1)][0] / best[(ex, 2)][0], best[(ex, 1)][1] / best[(ex, 2)][1]
        print(f"scaling 1 -> 2 workers, {ex:5s}: {w:.2f}x whole, {s:.2f}x build stage (ideal 2.00)")
    for k in (1, 2):
        w, s = best[("ray", k)][0] / best[("local", k)][0], best[("ray", k)][1] / best[("local", k)][1]
        print(f"Ray cost at {k} worker(s): time ray / local = {w:.2f}x whole, {s:.2f}x build stage")
    for d in [args.work / f"out-{a}-{b}" for a, b in CONFIGS] + [args.work / "out-warm"]:
        shutil.rmtree(d, ignore_errors=True)
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
