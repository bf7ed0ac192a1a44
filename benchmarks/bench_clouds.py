"""Clouds and filling inside `dzc solve` (paper 001): what clouds cost, with and without filling.

    .venv/bin/python benchmarks/bench_clouds.py [--preset small|kaf16803] [--seeds 3] [--clouds 3,6,10] [--check [--no-timing]]

For each seed: the same session rendered twice, without clouds and with opaque clouds over half
of the given frames (the simulator's noise streams are per purpose, so everything else is
identical). The cloudy session is solved with the paper's filling, the rigorous predictor and
without filling; the table gives the difference of Φ, Λ from the clear session's solution, the
stars filled and the filled stars' prediction error against the simulator's true positions.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from dzc.errors import DzcError
from dzc.simulate import SimConfig, simulate_session
from dzc.solve import solve_session

from _claims import add_check_args, check

# README, "Filling" (bench_clouds table: largest |ΔΦ|, |ΔΛ·cos Φ| of the cloudy session from the
# clear one over the seeds, and the filled stars' error against the truth, px RMS); a figure without
# a target is checked against about 2–3 × the measured value, except the README's own bound (the
# rigorous predictor "keeps the session within 0.03"" under 85 % clouds). Clouds on frames 3, 6, 10.
CLAIMS = {
    # "half of 3 frames, kaf16803 (2 seeds) | ≤ 0.0016", 0.02–0.03 px | ≤ 0.0087", 0.05–0.07 px | ≤ 0.0047""
    "kaf16803, half: fill: rigorous [\"]": ("<=", 0.004),
    "kaf16803, half: fill: rigorous [px]": ("<=", 0.075),
    "kaf16803, half: fill: paper [\"]": ("<=", 0.02),
    "kaf16803, half: fill: paper [px]": ("<=", 0.15),
    "kaf16803, half: no fill [\"]": ("<=", 0.01),
    # "half of 3 frames, small (4 seeds) | ≤ 0.0087", 0.02–0.04 px | ≤ 0.016", 0.03–0.04 px | ≤ 0.016""
    "small, half: fill: rigorous [\"]": ("<=", 0.02),
    "small, half: fill: rigorous [px]": ("<=", 0.1),
    "small, half: fill: paper [\"]": ("<=", 0.04),
    "small, half: fill: paper [px]": ("<=", 0.1),
    "small, half: no fill [\"]": ("<=", 0.04),
    # "85 % of 3 frames, small (3 seeds) | ≤ 0.027", 0.03–0.04 px | ≤ 0.073", 0.05–0.11 px | ≤ 0.096""
    "small, 85 %: fill: rigorous [\"]": ("<=", 0.03),
    "small, 85 %: fill: rigorous [px]": ("<=", 0.1),
    "small, 85 %: fill: paper [\"]": ("<=", 0.15),
    "small, 85 %: fill: paper [px]": ("<=", 0.25),
    "small, 85 %: no fill [\"]": ("<=", 0.2),
}


def ensure(d: Path, cfg: SimConfig) -> dict:
    if (d / "truth.json").exists():
        return json.loads((d / "truth.json").read_text())
    return simulate_session(d, cfg, overwrite=True)


def filled_error_px(r: dict, truth: dict) -> tuple[int, float]:
    errs = []
    for f, tf in zip(r["frames"], truth["frames"]):
        st = f["stars"]
        ts = tf["stars"]   # columnar
        true = {c: (x, y) for c, x, y in zip(ts["catalog_id"], ts["x_px"], ts["y_px"]) if c is not None}
        for x, y, cid, kind in zip(st["x_px"], st["y_px"], st["catalog_id"], st["kind"]):
            if kind == "filled" and cid in true:
                errs.append(math.hypot(x - true[cid][0], y - true[cid][1]))
    return len(errs), (float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--clouds", default="3,6,10")
    ap.add_argument("--cover", type=float, default=None, help="fraction of each cloudy frame covered (default: about half)")
    ap.add_argument("--dir", default="/tmp/dzc-bench-clouds")
    ap.add_argument("--plate-model", default="affine+radial")
    add_check_args(ap)
    args = ap.parse_args()
    clouds = tuple(int(c) for c in args.clouds.split(","))
    base = Path(args.dir) / args.preset
    cover_txt = "half" if args.cover is None else f"{100 * args.cover:.0f} %"
    print(f"\n## Clouds over {cover_txt} of frames {clouds} ({args.preset}, {args.plate_model}): difference from the clear session\n")
    print("| seed | solution | ΔΦ [\"] | ΔΛ·cosΦ [\"] | σΦ [\"] | stars filled | filled-star error [px RMS] | pairs |")
    print("|---|---|---|---|---|---|---|---|")
    worst, worst_px = {}, {}
    for seed in range(args.seeds):
        cfg = SimConfig.preset(args.preset, seed=900 + seed)
        ensure(base / f"s{seed}_clear", cfg)
        cdir = base / (f"s{seed}_cloudy" if args.cover is None else f"s{seed}_cloudy{100 * args.cover:.0f}")
        truth = ensure(cdir, cfg.replace(clouds=clouds, cloud_cover=args.cover))
        clear = solve_session(base / f"s{seed}_clear", plate_model=args.plate_model).to_dict()
        lat_c = math.cos(math.radians(clear["astronomical_latitude_deg"]))
        for name, kw in (("fill: paper", dict(fill=True, fill_method="paper")),
                         ("fill: rigorous", dict(fill=True, fill_method="rigorous")),
                         ("no fill", dict(fill=False))):
            try:
                r = solve_session(cdir, plate_model=args.plate_model, **kw).to_dict()
            except DzcError as exc:
                print(f"| {seed} | {name} | refused: {exc} | | | | | |")
                continue
            dlat = (r["astronomical_latitude_deg"] - clear["astronomical_latitude_deg"]) * 3600
            dlon = (r["astronomical_longitude_deg"] - clear["astronomical_longitude_deg"]) * 3600 * lat_c
            nf, ef = filled_error_px(r, truth)
            worst[name] = max(worst.get(name, 0.0), abs(dlat), abs(dlon))
            if nf:
                worst_px[name] = max(worst_px.get(name, 0.0), ef)
            print(f"| {seed} | {name} | {dlat:+.4f} | {dlon:+.4f} | {r['sigma_latitude_arcsec']:.3f} | "
                  f"{sum(f['stars_filled'] for f in r['frames'])} | {ef:.3f} | {r['pairs_used']} |")
        sys.stdout.flush()
    print("\nlargest |difference| from the clear session: " + ", ".join(f"{k} {v:.4f}\"" for k, v in worst.items()))
    figs = []
    for name in ("fill: rigorous", "fill: paper", "no fill"):
        figs.append((f"{args.preset}, {cover_txt}: {name} [\"]", worst.get(name)))
        if name != "no fill":
            figs.append((f"{args.preset}, {cover_txt}: {name} [px]", worst_px.get(name)))
    figs = [f for f in figs if f[0] in CLAIMS and clouds == (3, 6, 10)]
    if args.check and not figs:
        print(f"\n(no README figure for {args.preset}, {cover_txt} of frames {clouds}: nothing to check)")
    return check(args, CLAIMS, figs)


if __name__ == "__main__":
    sys.exit(main())
