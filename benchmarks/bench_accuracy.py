"""Robustness and honesty of `dzc solve` over instruments and sites (simulated 16-frame sessions).

    .venv/bin/python benchmarks/bench_accuracy.py [--preset small] [--seeds 20] [--dir DIR] [--check [--no-timing]]

1. Latitudes −60° … +70°, both parities, radial distortion 0.5 px at the corners, the
   approximate position off by 1° (in latitude and longitude): error and σ of each session.
2. The approximate position off by 20°: a clear refusal (or a correct answer), never a wrong one.
3. Coverage of the reported σ: realistic sessions with different seeds; the fraction of
   |error| > 3σ (per coordinate) should be about 0.3 %.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from dzc.errors import DzcError
from dzc.simulate import SimConfig, simulate_session
from dzc.solve import solve_session

from _claims import add_check_args, check

# README, "Sites, parities, distortion, approximate position": "all 24 combinations of latitude
# −60° … 70° and both parities solve, every error within 3σ (|ΔΦ|, |ΔΛ·cos Φ| ≤ 0.15", σ 0.04–0.09").
# The approximate position 20° off is refused with a one-line reason ..., never a wrong answer."
# The σ range was measured with dzc 0.1.0's σ (the README says so): checked within ½ … 2 × it.
# The coverage part has no README figure; what its sample (2 coordinates a seed) can show: at most
# one coordinate beyond 3σ (an honest σ gives 0.1 in 40), RMS error/σ within 1/1.5 … 1.5 (issue 13).
CLAIMS = {
    "sites: sessions refused": ("==", 0),
    "sites: sessions with an error beyond 3σ": ("==", 0),
    "sites: max |ΔΦ|, |ΔΛ·cos Φ| [\"]": ("<=", 0.15),
    "sites: smallest σ [\"]": (">=", 0.02),
    "sites: largest σ [\"]": ("<=", 0.18),
    "20° off: wrong answers (solved, error beyond 3σ)": ("==", 0),
    "coverage: coordinates beyond 3σ": ("<=", 1),
    "coverage: RMS of error/σ (at most)": ("<=", 1.5),
    "coverage: RMS of error/σ (at least)": (">=", 0.67),
}


def ensure(d: Path, cfg: SimConfig) -> dict:
    if (d / "truth.json").exists():
        return json.loads((d / "truth.json").read_text())
    return simulate_session(d, cfg, overwrite=True)


def errors(r: dict, truth: dict) -> tuple[float, float]:
    dlat = (r["astronomical_latitude_deg"] - truth["astronomical_latitude_deg"]) * 3600
    dlon = ((r["astronomical_longitude_deg"] - truth["astronomical_longitude_deg"] + 180) % 360 - 180) * 3600
    return dlat, dlon * math.cos(math.radians(truth["astronomical_latitude_deg"]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--dir", default="/tmp/dzc-bench-accuracy")
    ap.add_argument("--plate-model", default="affine+radial")
    add_check_args(ap)
    args = ap.parse_args()
    base = Path(args.dir) / args.preset
    print(f"\n## Sites, parities, distortion 0.5 px, approximate position off by 1° ({args.preset}, {args.plate_model})\n")
    print("| latitude | parity | approx. offset | ΔΦ [\"] | ΔΛ·cosΦ [\"] | σΦ [\"] | σΛ [\"] | pairs | status |")
    print("|---|---|---|---|---|---|---|---|---|")
    t0 = time.perf_counter()
    refused = beyond = wrong = 0
    worst, sigmas = 0.0, []
    for lat in (-60.0, -30.0, 0.0, 34.316, 50.0, 70.0):
        for parity in (1, -1):
            cfg = SimConfig.preset(args.preset, seed=int(1000 + lat * 10 + parity), lat_deg=lat, lon_deg=-70.0 + lat,
                                   parity=parity, distortion_corner_px=0.5)
            d = base / f"lat{lat:+.0f}_p{parity:+d}"
            truth = ensure(d, cfg)
            for off in ((1.0, 0.0), (0.0, 1.0)):
                try:
                    r = solve_session(d, plate_model=args.plate_model, approx_lat_deg=truth["geodetic_latitude_deg"] + off[0],
                                      approx_lon_deg=truth["geodetic_longitude_deg"] + off[1]).to_dict()
                    dlat, dlon = errors(r, truth)
                    ok = abs(dlat) <= 3 * r["sigma_latitude_arcsec"] and abs(dlon) <= 3 * r["sigma_longitude_arcsec"]
                    beyond += not ok
                    worst = max(worst, abs(dlat), abs(dlon))
                    sigmas += [r["sigma_latitude_arcsec"], r["sigma_longitude_arcsec"]]
                    print(f"| {lat:+.1f} | {parity:+d} | {off[0]:.0f}° lat, {off[1]:.0f}° lon | {dlat:+.3f} | {dlon:+.3f} | "
                          f"{r['sigma_latitude_arcsec']:.3f} | {r['sigma_longitude_arcsec']:.3f} | {r['pairs_used']} | {'ok' if ok else 'beyond 3σ'} |")
                except DzcError as exc:
                    refused += 1
                    print(f"| {lat:+.1f} | {parity:+d} | {off} | — | — | — | — | 0 | refused: {exc} |")
            sys.stdout.flush()
    print(f"\n## Approximate position off by 20° ({args.preset})\n")
    d = base / "lat+34_p+1_far"
    truth = ensure(d, SimConfig.preset(args.preset, seed=77))
    for off in ((20.0, 0.0), (0.0, 20.0)):
        try:
            r = solve_session(d, approx_lat_deg=truth["geodetic_latitude_deg"] + off[0],
                              approx_lon_deg=truth["geodetic_longitude_deg"] + off[1]).to_dict()
            dlat, dlon = errors(r, truth)
            print(f"- offset {off}: solved, error {dlat:+.3f}\", {dlon:+.3f}\" (σ {r['sigma_latitude_arcsec']:.3f}\")")
            wrong += abs(dlat) > 3 * r["sigma_latitude_arcsec"] or abs(dlon) > 3 * r["sigma_longitude_arcsec"]
        except DzcError as exc:
            print(f"- offset {off}: refused: `{exc}`")
    print(f"\n## Coverage of the reported σ ({args.seeds} realistic sessions, {args.preset})\n")
    n_out = n = 0
    ratios = []
    for s in range(args.seeds):
        d = base / f"cov{s:03d}"
        truth = ensure(d, SimConfig.preset(args.preset, seed=5000 + s))
        r = solve_session(d, plate_model=args.plate_model).to_dict()
        dlat, dlon = errors(r, truth)
        for e, sg in ((dlat, r["sigma_latitude_arcsec"]), (dlon, r["sigma_longitude_arcsec"])):
            n += 1
            ratios.append(abs(e) / sg)
            n_out += abs(e) > 3 * sg
    ratios.sort()
    rms = math.sqrt(sum(x * x for x in ratios) / len(ratios))
    print(f"| coordinates | beyond 3σ | RMS of error/σ | median error/σ | max error/σ |")
    print("|---|---|---|---|---|")
    print(f"| {n} | {n_out} ({100 * n_out / n:.1f} %) | {rms:.2f} | {ratios[len(ratios) // 2]:.2f} | {ratios[-1]:.2f} |")
    print(f"\n(total {time.perf_counter() - t0:.0f} s)")
    return check(args, CLAIMS, [
        ("sites: sessions refused", refused), ("sites: sessions with an error beyond 3σ", beyond),
        ("sites: max |ΔΦ|, |ΔΛ·cos Φ| [\"]", worst if sigmas else None),
        ("sites: smallest σ [\"]", min(sigmas, default=None)), ("sites: largest σ [\"]", max(sigmas, default=None)),
        ("20° off: wrong answers (solved, error beyond 3σ)", wrong),
        ("coverage: coordinates beyond 3σ", n_out),
        ("coverage: RMS of error/σ (at most)", rms), ("coverage: RMS of error/σ (at least)", rms)])


if __name__ == "__main__":
    sys.exit(main())
