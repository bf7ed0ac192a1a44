"""Benchmark: catalogue store build and windowed queries (target: 6 deg x 5 deg window < 1 ms).

Run: .venv/bin/python benchmarks/bench_catalog.py [--check [--no-timing]]   (uses $DZC_CACHE_DIR; best of repeats)
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time

import numpy as np

from dzc import catalog as C

from _claims import add_check_args, check

# README, "Apparent places and catalogue": "| 6° × 5° catalogue window | 0.24 ms | < 1 ms |" (every
# 6° × 5° box below, best time) and "| default store (482,780 stars: Gaia DR3 G ≤ 10 + Hipparcos-2,
# 109,617 cross-matched) build / open | 1.95 s / 1.8 ms | seconds |" (open: ~2.5 × the measured)
CLAIMS = {
    "stars in the default store": ("==", 482780),
    "cross-matched Hipparcos-2 stars": ("==", 109617),
    "6° × 5° window [ms] (slowest box, best of repeats)": ("<", 1.0, "timing"),
    "fresh build [s]": ("<=", 10.0, "timing"),
    "open [ms]": ("<=", 5.0, "timing"),
}


def best(f, repeats=200):
    f()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return min(ts) * 1e3, float(np.median(ts)) * 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_check_args(ap)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        C.build_default_store(C.Path(d) / "bench.dzcat")
        build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    cat = C.Catalog.open()
    open_ms = (time.perf_counter() - t0) * 1e3
    print(f"default store: {len(cat)} stars; fresh build {build_s:.2f} s; open {open_ms:.2f} ms")
    rng = np.random.default_rng(1)
    centres = [(rng.uniform(0, 360), rng.uniform(-60, 60)) for _ in range(50)]
    print(f"{'query':44s} {'stars':>7s} {'best ms':>9s} {'median ms':>10s}")
    cases = [
        ("box 6x5 deg at (120, 34)", lambda: cat.query_box(120.0, 34.0, 3.0, 2.5)),
        ("box 6x5 deg across RA 0/360 at (0.5, 10)", lambda: cat.query_box(0.5, 10.0, 3.0, 2.5)),
        ("box 6x5 deg, mag_max 9", lambda: cat.query_box(120.0, 34.0, 3.0, 2.5, mag_max=9.0)),
        ("box 6x5 deg near the pole (dec 87)", lambda: cat.query_box(10.0, 87.0, 3.0, 2.5)),
        ("cone r=3 deg at (120, 34)", lambda: cat.query_cone(120.0, 34.0, 3.0)),
        ("box 6x5 deg, 50 random centres (per query)",
         lambda: [cat.query_box(r, dd, 3.0, 2.5) for r, dd in centres]),
    ]
    box_ms = []
    for name, f in cases:
        n = len(f()) if "random" not in name else int(np.mean([len(x) for x in f()]))
        b, med = best(f, 20 if "random" in name else 200)
        if "random" in name:
            b, med = b / len(centres), med / len(centres)
        print(f"{name:44s} {n:7d} {b:9.3f} {med:10.3f}")
        if name.startswith("box 6x5"):
            box_ms.append(b)
    return check(args, CLAIMS, [("stars in the default store", len(cat)),
                                ("cross-matched Hipparcos-2 stars", cat.describe().get("match", {}).get("matched")),
                                ("6° × 5° window [ms] (slowest box, best of repeats)", max(box_ms)),
                                ("fresh build [s]", build_s), ("open [ms]", open_ms)])


if __name__ == "__main__":
    sys.exit(main())
