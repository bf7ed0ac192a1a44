"""Benchmark: apparent places, N stars x M epochs (target: 1,000 stars x 16 epochs <= 20 ms).

Run: .venv/bin/python benchmarks/bench_apparent.py [--check [--no-timing]]   (prints a table; best of several repeats)
"""
from __future__ import annotations

import argparse
import sys
import time

import astropy.units as u
import numpy as np
from astropy.time import Time

from dzc.apparent import ApparentPlaces, Atmosphere, Site, refract
from dzc.catalog import CATALOG_DTYPE
from dzc.eop import default_earth_orientation

from _claims import add_check_args, check

# README, "Apparent places and catalogue": "| 1,000 stars × 16 epochs | 5.1 ms | ≤ 20 ms |" (best
# time, EOP and refraction included).  The agreement with astropy (≤ 1 mas) is tests/test_apparent.py's.
CLAIMS = {
    "1,000 stars × 16 epochs [ms]": ("<=", 20.0, "timing"),
}


def stars(n, rng):
    s = np.zeros(n, CATALOG_DTYPE)
    s["ra_deg"] = rng.uniform(0, 360, n)
    s["dec_deg"] = rng.uniform(30, 40, n)
    s["ref_epoch_jyear"] = 2016.0
    s["pmra_masyr"] = rng.normal(0, 20, n)
    s["pmdec_masyr"] = rng.normal(0, 20, n)
    s["parallax_mas"] = rng.uniform(0, 10, n)
    return s


def best(f, repeats=15):
    f()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        out.append(time.perf_counter() - t0)
    return min(out) * 1e3, float(np.median(out)) * 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_check_args(ap)
    args = ap.parse_args(argv)
    figs = []
    rng = np.random.default_rng(0)
    site = Site(34.3, 109.1, 400.0)
    eop = default_earth_orientation()
    atm = Atmosphere.standard(400.0)
    t0 = Time("2025-03-10T15:00:00", scale="utc")
    print(f"{'case':56s} {'best ms':>9s} {'median ms':>10s}")
    for n, m in [(1000, 16), (1000, 1), (100, 16), (10000, 16)]:
        s = stars(n, rng)
        ts = t0 + np.arange(m) * 20.0 * u.s if m > 1 else t0

        def run_all():
            ap = ApparentPlaces(ts, site, eop)
            v = ap.directions_itrs(s)
            refract(v, site.up_itrs, atm)

        def run_epochs():
            ApparentPlaces(ts, site, eop)

        ap = ApparentPlaces(ts, site, eop)

        def run_stars():
            ap.directions_itrs(s)

        b, med = best(run_all)
        print(f"{f'{n} stars x {m} epochs, total (incl. EOP, refraction)':56s} {b:9.2f} {med:10.2f}")
        if (n, m) == (1000, 16):
            figs.append(("1,000 stars × 16 epochs [ms]", b))
        b, med = best(run_epochs)
        print(f"{'  per-epoch part (EOP + apco13)':56s} {b:9.2f} {med:10.2f}")
        b, med = best(run_stars)
        print(f"{'  per-star part (directions_itrs)':56s} {b:9.2f} {med:10.2f}")
    return check(args, CLAIMS, figs)


if __name__ == "__main__":
    sys.exit(main())
