"""Benchmark of dzc.identify (and dzc.plate.fit_plate) on synthetic frames.

    .venv/bin/python benchmarks/bench_identify.py [--repeat 7] [--frames 10] [--check]

Prints a table: per configuration (sensor, image stars, reference stars in the window, offset of
the approximate centre in fields, spurious fraction, cloud loss) the success rate, wrong pairs,
and the best / median wall time and the median CPU time (process_time, less sensitive to other
load) per frame of identify, and the time of the affine plate fit.  Times are the
best over --repeat runs of each frame (the machine is shared; the best is the least disturbed).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_identify import make_sky  # noqa: E402

from _claims import add_check_args, check  # noqa: E402

from dzc.identify import identify  # noqa: E402
from dzc.plate import fit_plate  # noqa: E402

# README, "Identification and plate solution": "Synthetic skies: 0 failures and 0 wrong matches in
# 650+ cases (any rotation, both parities, 30 % spurious detections, half the stars lost, centre off
# by up to a field, ±5 % scale)"
CLAIMS = {
    "frames not identified": ("==", 0),
    "wrong pairs": ("==", 0),
}

CONFIGS = [
    # name, nx, scale "/px, image stars, refs, offset (fields), spurious, lost
    ("zenith 4096² 3.1\"/px", 4096, 3.09, 150, 1000, 0.5, 0.0, 0.0),
    ("zenith, 30% spurious", 4096, 3.09, 300, 3000, 0.5, 0.3, 0.0),
    ("zenith, half lost", 4096, 3.09, 200, 3000, 0.5, 0.0, 0.5),
    ("zenith, off 1 field, spur+lost", 4096, 3.09, 300, 5000, 1.0, 0.3, 0.5),
    ("wide 1024² 40\"/px", 1024, 40.0, 300, 5000, 0.5, 0.0, 0.0),
]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--frames", type=int, default=8)
    add_check_args(ap)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(2026)
    # warm up (numba compile / cache load)
    sky = make_sky(rng)
    identify(sky["xy"], sky["flux"], sky["dirs"], sky["mag"], center_dir=sky["c_apx"], scale_rad_per_px=sky["scale"],
             center_px=sky["cpx"], max_offset_rad=0.05)
    print(f"{'configuration':34s} {'N img':>6s} {'M ref':>6s} {'ok':>5s} {'wrong':>5s} "
          f"{'id best ms':>10s} {'id med ms':>10s} {'id cpu ms':>10s} {'plate ms':>8s}")
    failed = wrong = 0
    for name, nx, scale, nimg, nref, off, spur, lost in CONFIGS:
        best, cpu, oks, wrongs, nimgs, plate_t = [], [], 0, 0, [], []
        for _ in range(args.frames):
            sky = make_sky(rng, nx=nx, ny=nx, scale_arcsec=scale, n_img_max=nimg, n_ref=nref,
                           offset_fields=off, spurious=spur, lost=lost)
            nimgs.append(len(sky["xy"]))
            kw = dict(center_dir=sky["c_apx"], scale_rad_per_px=sky["scale"], center_px=sky["cpx"],
                      max_offset_rad=sky["offset"] * 1.2 + 0.1 * sky["field"], shape=sky["shape"])
            ts, cs = [], []
            for _ in range(args.repeat):
                t, c = time.perf_counter(), time.process_time()
                res = identify(sky["xy"], sky["flux"], sky["dirs"], sky["mag"], **kw)
                ts.append(time.perf_counter() - t)
                cs.append(time.process_time() - c)
            best.append(min(ts))
            cpu.append(min(cs))
            oks += res.ok
            if res.ok:
                wrongs += int(np.count_nonzero(sky["truth"][res.img_idx] != res.ref_idx))
                tp = []
                for _ in range(args.repeat):
                    t = time.perf_counter()
                    fit_plate(sky["xy"][res.img_idx], sky["dirs"][res.ref_idx], model="affine", shape=sky["shape"])
                    tp.append(time.perf_counter() - t)
                plate_t.append(min(tp))
        print(f"{name:34s} {np.mean(nimgs):6.0f} {nref:6d} {oks:2d}/{args.frames:<2d} {wrongs:5d} "
              f"{1e3 * min(best):10.1f} {1e3 * np.median(best):10.1f} {1e3 * np.median(cpu):10.1f} "
              f"{1e3 * np.median(plate_t) if plate_t else float('nan'):8.1f}")
        failed += args.frames - oks
        wrong += wrongs
    return check(args, CLAIMS, [("frames not identified", failed), ("wrong pairs", wrong)])


if __name__ == "__main__":
    sys.exit(main())
