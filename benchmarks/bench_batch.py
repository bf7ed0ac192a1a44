"""Throughput of ``dzc batch`` with 1 and 2 local Dask worker processes.

    .venv/bin/python benchmarks/bench_batch.py [--sessions 6] [--repeats 2] [--workers 1 2] [--check [--no-timing]]

Simulates N small sessions (preset "small", 1024 x 1024 px, 4 frames = 2 opposite pairs each)
once, then for each worker count starts a ``distributed.LocalCluster`` (processes, 1 thread
each), runs one untimed batch to warm the workers (imports, numba caches, catalogue), and
times ``run_batch(..., force=True)`` into a fresh database ``--repeats`` times; the best time
counts (the machine is shared: noise only ever adds).  Prints sessions per minute and the
scaling ratio against the first worker count.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

from _claims import add_check_args, check

# README, "Survey scale" (6 small 4-frame sessions): "| 1 | 96.6 | 1.00 |", "| 2 | 180.8 | 1.87 |"
# (workers | sessions / min | scaling); no target: at least ~1/2.5 of the rates, and scaling with
# 2 workers on the 2 cores ≥ 1.5.  (A failed batch exits non-zero anyway.)
CLAIMS = {
    "sessions / min, 1 worker": (">=", 40.0, "timing"),
    "sessions / min, 2 workers": (">=", 72.0, "timing"),
    "scaling, 2 workers against 1": (">=", 1.5, "timing"),
}


def simulate(root: Path, n: int) -> None:
    from dzc.simulate import SimConfig, simulate_session

    for k in range(n):
        cfg = SimConfig.preset("small", scheme="pairs", n_frames=4, seed=100 + k,
                               lat_deg=30.0 + 4.0 * k, lon_deg=10.0 + 15.0 * k)
        out = root / f"ST{k:02d}" / "night1"
        simulate_session(out, cfg)
        (out / "truth.json").unlink()


def bench(root: Path, n_workers: int, repeats: int, tmp: Path) -> dict:
    from distributed import Client, LocalCluster

    from dzc.batch import run_batch

    t0 = time.perf_counter()
    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                      dashboard_address=":0", silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        client.wait_for_workers(n_workers)
        t_start = time.perf_counter() - t0
        t1 = time.perf_counter()
        warm = run_batch(root, tmp / f"warm{n_workers}.sqlite", client=client, frame_parallel=False)
        t_warm = time.perf_counter() - t1
        if warm.failed:
            raise SystemExit(f"warm-up batch failed: {warm.sessions}")
        times = []
        for r in range(repeats):
            db = tmp / f"w{n_workers}r{r}.sqlite"
            t1 = time.perf_counter()
            s = run_batch(root, db, client=client, force=True, frame_parallel=False)
            times.append(time.perf_counter() - t1)
            if s.ok != s.total:
                raise SystemExit(f"batch with {n_workers} worker(s) failed: {s.sessions}")
    best = min(times)
    return {"workers": n_workers, "startup_s": t_start, "warm_s": t_warm, "times": times, "best_s": best,
            "per_min": 60.0 * s.total / best, "n": s.total}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    add_check_args(ap)
    args = ap.parse_args(argv)
    from astropy.utils import iers
    iers.conf.auto_download = False
    logging.getLogger("dzc").setLevel(logging.WARNING)

    with tempfile.TemporaryDirectory(prefix="dzc-bench-batch-") as d:
        tmp = Path(d)
        root = tmp / "survey"
        t0 = time.perf_counter()
        simulate(root, args.sessions)
        print(f"simulated {args.sessions} small sessions (1024x1024 px, 4 frames each) "
              f"in {time.perf_counter() - t0:.1f} s; {os.cpu_count()} cores; "
              f"load average {os.getloadavg()[0]:.1f}")
        rows = [bench(root, w, args.repeats, tmp) for w in args.workers]
    base = rows[0]["per_min"]
    print()
    print(f"{'workers':>7}  {'cluster start s':>15}  {'warm-up s':>9}  {'batch s (all repeats)':>24}  "
          f"{'best s':>7}  {'sessions/min':>12}  {'scaling':>7}")
    for r in rows:
        reps = ", ".join(f"{t:.1f}" for t in r["times"])
        print(f"{r['workers']:>7}  {r['startup_s']:>15.1f}  {r['warm_s']:>9.1f}  {reps:>24}  "
              f"{r['best_s']:>7.2f}  {r['per_min']:>12.1f}  {r['per_min'] / base:>7.2f}")
    print(f"\nscaling ratio {rows[-1]['workers']} vs {rows[0]['workers']} worker(s): "
          f"{rows[-1]['per_min'] / base:.2f} (ideal {rows[-1]['workers'] / rows[0]['workers']:.2f})")
    figs = [(f"sessions / min, {r['workers']} worker{'s' * (r['workers'] > 1)}", r["per_min"]) for r in rows]
    if [r["workers"] for r in rows] == [1, 2]:
        figs.append(("scaling, 2 workers against 1", rows[1]["per_min"] / base))
    return check(args, CLAIMS, [f for f in figs if f[0] in CLAIMS])


if __name__ == "__main__":
    sys.exit(main())
