"""Benchmark of dzc.blind (identification without a prior) on synthetic frames of the real catalogue.

    .venv/bin/python benchmarks/bench_blind.py [--fields 100] [--rebuild] [--cache-dir DIR] [--check [--no-timing]]

Prints the one-off index build time (``--rebuild`` forces a build, else the time recorded when
the cached index was built), the index file size, and per sensor / spurious model the success
rate, wrong answers and the median / max wall time per frame of ``blind_identify`` (index
already loaded).  Frames: a random direction anywhere on the sky, random rotation and parity,
scale error ±2 %, 0.3 px noise, 20 % of the stars lost, 30 % spurious points (``bright``: a
tenth of them as bright as stars; ``harsh``: all of them).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_blind import make_field  # noqa: E402

from _claims import add_check_args, check  # noqa: E402

from dzc.blind import BlindIndex, blind_identify  # noqa: E402
from dzc.catalog import Catalog  # noqa: E402
from dzc.geometry import angle_between_rad  # noqa: E402

# README, "Blind identification": "399 of 400 random whole-sky fields solved, none wrong (the one
# failure a refusal); 0.015–0.03 s per frame (median) with the index loaded; the index for 3.5°
# fields is built once in ~22 s (69 MB in ~/.cache/dzc)"; no target: ≤ 1 % not solved (4 × the
# 0.25 % measured), times ≤ ~2.5 × those measured, the file ≤ 100 MB.
CLAIMS = {
    "fields solved (fraction, all configurations)": (">=", 0.99),
    "wrong answers": ("==", 0),
    "index file [MB]": ("<=", 100.0),
    "median time per frame [s] (slowest configuration)": ("<=", 0.075, "timing"),
    "index build [s]": ("<=", 60.0, "timing"),
}

CONFIGS = [
    # name, nx, scale "/px, fraction of spurious points as bright as stars
    ("4096² 3.09\"/px, 30 % spurious", 4096, 3.09, 0.1),
    ("4096² 3.09\"/px, harsh spurious", 4096, 3.09, 1.0),
    ("1024² 12.36\"/px, 30 % spurious", 1024, 12.36, 0.1),
    ("1024² 12.36\"/px, harsh spurious", 1024, 12.36, 1.0),
]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fields", type=int, default=100)
    ap.add_argument("--rebuild", action="store_true", help="build the index again (timed)")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--seed", type=int, default=2026)
    add_check_args(ap)
    args = ap.parse_args(argv)
    cat = Catalog.open()
    t = time.perf_counter()
    idx = BlindIndex.open(cat, fov_deg=3.5, cache_dir=args.cache_dir, rebuild=args.rebuild)
    t_open = time.perf_counter() - t
    print(f"index: {idx.path.name}")
    print(f"  radius {idx.radius_deg}°, {idx.n_stars} pattern stars, {idx.n_patterns} patterns, "
          f"file {idx.path.stat().st_size / 1e6:.1f} MB")
    print(f"  build time {idx.build_s:.1f} s (one-off), this open {t_open:.2f} s")
    rng = np.random.default_rng(args.seed)
    f = make_field(rng, cat.stars)  # warm-up (numba cache load)
    blind_identify(f["xy"], f["flux"], scale_rad_per_px=f["scale"], center_px=f["cpx"], shape=f["shape"],
                   catalog=cat, index=idx)
    print(f"\n{'configuration':34s} {'stars':>6s} {'ok':>8s} {'wrong':>5s} {'med s':>7s} {'max s':>7s} "
          f"{'centre err':>11s} {'hyp med':>7s}")
    n_ok = n_wrong = 0
    medians = []
    for name, nx, sc, sb in CONFIGS:
        times, ok, wrong, errs, nst, hyps = [], 0, 0, [], [], []
        for _ in range(args.fields):
            f = make_field(rng, cat.stars, nx=nx, scale_arcsec=sc, spurious_bright=sb)
            nst.append(len(f["xy"]))
            t = time.perf_counter()
            res = blind_identify(f["xy"], f["flux"], scale_rad_per_px=f["scale"], center_px=f["cpx"],
                                 shape=f["shape"], catalog=cat, index=idx)
            times.append(time.perf_counter() - t)
            if res.ok:
                err = math.degrees(float(angle_between_rad(res.center_dir_icrs, f["c_true"]))) * 3600
                if err < 60 and res.parity == f["parity"]:
                    ok += 1
                    errs.append(err)
                    hyps.append(res.n_hypotheses)
                else:
                    wrong += 1
        print(f"{name:34s} {np.median(nst):6.0f} {ok:4d}/{args.fields:<3d} {wrong:5d} {np.median(times):7.3f} "
              f"{np.max(times):7.3f} {np.median(errs) if errs else float('nan'):11.2f} "
              f"{np.median(hyps) if hyps else 0:7.0f}")
        n_ok, n_wrong = n_ok + ok, n_wrong + wrong
        medians.append(float(np.median(times)))
    return check(args, CLAIMS, [
        ("fields solved (fraction, all configurations)", n_ok / (args.fields * len(CONFIGS))),
        ("wrong answers", n_wrong), ("index file [MB]", idx.path.stat().st_size / 1e6),
        ("median time per frame [s] (slowest configuration)", max(medians)), ("index build [s]", idx.build_s)])


if __name__ == "__main__":
    sys.exit(main())
