"""Benchmark of the session simulator: seconds per frame (one core), by stage.

Run: .venv/bin/python benchmarks/bench_simulate.py [--repeat N] [--catalog synthetic|default] [--check [--no-timing]]

Target (issue 4): a 4096 x 4096 frame in <= 1.5 s on one core.  Timings are noisy on a shared
machine: each figure is the best of --repeat renders (different frames of one session).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from dzc.simulate import SessionSimulator, SimConfig  # noqa: E402
from dzc.frames import write_frame  # noqa: E402

from _claims import add_check_args, check  # noqa: E402

# README, "Simulator": "One 4096 × 4096 frame with ≈ 2,400 stars, 1 s exposure: 0.36 s CPU (target
# ≤ 1.5 s); the small preset 0.12 s" (the small preset: no target, ~2.5 × the measured).
CLAIMS = {
    "kaf16803 frame, CPU [s]": ("<=", 1.5, "timing"),
    "small frame, CPU [s]": ("<=", 0.3, "timing"),
}


def bench(preset: str, repeat: int, catalog: str | None, **kw):
    cfg = SimConfig.preset(preset, catalog=catalog, **kw)
    t0 = time.perf_counter()
    sim = SessionSimulator(cfg)
    setup = time.perf_counter() - t0
    sim.render(0)  # JIT (cached after the first run) and tables
    best: dict[str, float] = {}
    wbest = float("inf")
    cpu = float("inf")
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeat):
            c0 = time.process_time()
            data, tr = sim.render(1 + k % (sim.n - 1))
            cpu = min(cpu, time.process_time() - c0)
            for key, v in sim.last_timing_s.items():
                best[key] = min(best.get(key, float("inf")), v)
            t = time.perf_counter()
            write_frame(os.path.join(tmp, "f.fits"), data, sim.header(0, tr), overwrite=True)
            wbest = min(wbest, time.perf_counter() - t)
    best["cpu"] = cpu
    return cfg, sim, setup, best, wbest, tr["n_stars"]


def main():
    ap = argparse.ArgumentParser()
    add_check_args(ap)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--catalog", default="synthetic", help="synthetic (default) or default (the embedded store)")
    args = ap.parse_args()
    catalog = None if args.catalog == "default" else args.catalog
    rows = []
    for preset, kw in (("small", {}), ("kaf16803", {}), ("kaf16803", {"psf": "moffat"}),
                       ("kaf16803", {"defocus_arcsec": 15.0}), ("kaf16803", {"noise_free": True})):
        cfg, sim, setup, best, wbest, nst = bench(preset, args.repeat, catalog, **kw)
        label = preset + ("" if not kw else " " + ",".join(f"{k}={v}" for k, v in kw.items()))
        rows.append((label, f"{cfg.nx}x{cfg.ny}", nst, setup, best["apparent"], best["stars"], best["noise"],
                     best["total"], best["cpu"], wbest))
    print(f"session simulator, best of {args.repeat} renders per row, catalogue: {args.catalog}")
    hdr = ("configuration", "sensor", "stars", "setup s", "apparent s", "stamps s", "noise s", "frame s", "frame cpu s", "write s")
    print(f"{hdr[0]:<34}{hdr[1]:>10}{hdr[2]:>7}" + "".join(f"{h:>13}" for h in hdr[3:]))
    for r in rows:
        print(f"{r[0]:<34}{r[1]:>10}{r[2]:>7}" + "".join(f"{v:>13.3f}" for v in r[3:]))
    big = [r for r in rows if r[0] == "kaf16803"][0]
    print(f"\n4096 x 4096 frame: {big[7]:.2f} s wall, {big[8]:.2f} s CPU (target <= 1.5 s on one core): "
          f"{'OK' if min(big[7], big[8]) <= 1.5 else 'TOO SLOW'}")
    print("(wall times suffer from other processes on a shared machine; CPU time is the one-core cost)")
    small = [r for r in rows if r[0] == "small"][0]
    return check(args, CLAIMS, [("kaf16803 frame, CPU [s]", big[8]), ("small frame, CPU [s]", small[8])])


if __name__ == "__main__":
    sys.exit(main())
