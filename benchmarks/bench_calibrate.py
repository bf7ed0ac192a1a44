"""Benchmark: instrument calibration (``dzc calibrate``, docs/calibration.md).

    .venv/bin/python benchmarks/bench_calibrate.py [--seeds 3] [--preset small] [--image-motion 0.15]

Per seed, rendered sessions of one station (dzc.simulate) with a tiltmeter of scale
1.025/0.97 whose axes are turned 1.5°, an encoder with a 30″ eccentricity, a 50 ms clock offset,
radial (0.3 px at the corner) and decentering distortion: four sessions tilted 30″ north, east,
south and west are calibrated (with the station's true deflection as a reference), then a fifth
session at another tilt (25″) is solved

* without the calibration (forced past the tilt check, which refuses it: the error it would have),
* with the tiltmeter, encoder and reference calibration but not the camera model,
* with all of it (the camera model fixed, a similarity plate per frame),

and a sixth, few-stars session (a zero point 10× lower: 2.5 mag fewer stars) the same way.

Table 1: the calibration against the truth.  Table 2: the fifth and sixth sessions' errors and σ
(ξ, η, arcsec) and the camera model's gain on σ.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _claims import add_check_args, check

SCALES, ANGLE_DEG = (1.025, 0.97), 1.5
ECC, ECC_PHASE, CLOCK = 30.0, 40.0, 0.05
TILTS = ((0.0, 30.0), (30.0, 0.0), (0.0, -30.0), (-30.0, 0.0))
FIFTH = (14.0, -21.0)

# the "done when": scales within 0.01, the angle within 0.3°, the fifth session within
# 3σ and ≤ 0.1″ (the worst seed), without the calibration ≈ 1″ off
CLAIMS = {
    "tiltmeter scale error (worst) [1]": ("<=", 0.01),
    "tiltmeter angle error (worst) [deg]": ("<=", 0.3),
    "fifth session with calibration, worst |error| [\"]": ("<=", 0.1),
    "fifth session with calibration, worst |error|/σ": ("<=", 3.0),
    "fifth session without calibration, median |error| [\"]": (">=", 0.5),
}


def config(preset: str, seed: int, k: int, tilt, image_motion: float, **kw):
    from dzc.simulate import SimConfig

    return SimConfig.preset(preset, axis_tilt_east_arcsec=tilt[0], axis_tilt_north_arcsec=tilt[1], seed=seed * 100 + k,
                            start_utc=f"2025-10-{15 + k:02d}T14:00:00.000", tilt_scale_x=SCALES[0], tilt_scale_y=SCALES[1],
                            tilt_axes_angle_deg=ANGLE_DEG, encoder_eccentricity_arcsec=ECC,
                            encoder_eccentricity_phase_deg=ECC_PHASE, clock_offset_s=CLOCK, distortion_p1=4e-5,
                            distortion_p2=-2e-5, image_motion_arcsec=image_motion, **kw)


def render(root: Path, preset: str, seed: int, image_motion: float) -> list[Path]:
    from dzc.simulate import simulate_session

    dirs = []
    specs = [(t, {}) for t in TILTS] + [(FIFTH, {}), (FIFTH, {"zero_point_e_per_s_m2": 1.0e9})]
    for k, (tilt, kw) in enumerate(specs):
        d = root / f"seed{seed}" / f"s{k}"
        if not (d / "truth.json").exists():
            simulate_session(d, config(preset, seed, k, tilt, image_motion, **kw))
        dirs.append(d)
    return dirs


def solve_forced(path, **kw) -> dict:
    """The session solved with the tilt check switched off (what an uncalibrated meter gives)."""
    import dzc.solve as solve
    from dzc.zenith import TiltCheck

    orig = solve._tilt_check
    solve._tilt_check = lambda pairs, works: TiltCheck(None, None, True, "forced (benchmark)")
    try:
        return solve.solve_session(path, workers=2, **kw).to_dict()
    finally:
        solve._tilt_check = orig


def no_camera(doc: dict) -> dict:
    return dict(doc, camera=dict(doc["camera"], determined=False))


def err(res: dict, truth: dict) -> tuple[float, float]:
    return res["xi_arcsec"] - truth["xi_arcsec"], res["eta_arcsec"] - truth["eta_arcsec"]


def one_seed(root: Path, preset: str, seed: int, image_motion: float) -> dict:
    from dzc._io import write_json_atomic
    from dzc.calibrate import calibrate_sessions, solve_for_calibration
    from dzc.solve import solve_session

    dirs = render(root, preset, seed, image_motion)
    truth5 = json.loads((dirs[4] / "truth.json").read_text())
    t0 = time.perf_counter()
    sessions = solve_for_calibration(dirs[:4], workers=2)
    doc = calibrate_sessions(sessions, reference_deflection=(truth5["xi_arcsec"], truth5["eta_arcsec"]))
    t_cal = time.perf_counter() - t0
    full = write_json_atomic(root / f"seed{seed}" / "instrument.json", doc)
    tilt_only = write_json_atomic(root / f"seed{seed}" / "instrument-nocamera.json", no_camera(doc))
    out = {"seed": seed, "calibration": doc, "time_s": t_cal, "sessions": {}}
    for name, d in (("fifth", dirs[4]), ("few-stars", dirs[5])):
        truth = json.loads((d / "truth.json").read_text())
        runs = {"uncalibrated (forced)": solve_forced(d)}
        for label, path in (("tiltmeter+encoder+reference", tilt_only), ("all, with camera model", full)):
            try:
                runs[label] = solve_session(d, instrument=str(path), workers=2).to_dict()
            except Exception as exc:   # a benchmark reports what happened
                runs[label] = {"error": str(exc)}
        out["sessions"][name] = {k: ({"error": v["error"]} if "error" in v else
                                     {"err": err(v, truth), "sigma": (v["sigma_latitude_arcsec"], v["sigma_longitude_arcsec"]),
                                      "plate_rms": float(np.median([f["rms_arcsec"] for f in v["frames"] if f.get("rms_arcsec")])),
                                      "stars": float(np.median([f["stars_identified"] for f in v["frames"]]))})
                                 for k, v in runs.items()}
    return out


def print_tables(rows: list[dict]) -> dict:
    print("\nTable 1: the calibration (truth: scale 1.025/0.970, axes 1.5°, eccentricity 30″ at 40°, clock +50 ms)")
    print(f"{'seed':>4} {'scale_x':>14} {'scale_y':>14} {'angle [deg]':>14} {'ecc [″]':>12} {'clock [ms]':>12} "
          f"{'camera rms″ before→after':>26} {'time [s]':>8}")
    worst_s = worst_a = 0.0
    for r in rows:
        c = r["calibration"]
        t, e, ref, cam = c["tiltmeter"], c["encoder"], c["reference"], c["camera"]
        worst_s = max(worst_s, abs(t["scale_x"] - SCALES[0]), abs(t["scale_y"] - SCALES[1]))
        worst_a = max(worst_a, abs(t["axes_angle_deg"] - ANGLE_DEG))
        cam_txt = (f"{cam['rms_before_arcsec']:.3f}→{cam['rms_after_arcsec']:.3f}" if cam.get("rms_after_arcsec") is not None
                   else "not determined")
        print(f"{r['seed']:>4} {t['scale_x']:.4f}±{t['sigma_scale_x']:.4f} {t['scale_y']:.4f}±{t['sigma_scale_y']:.4f} "
              f"{t['axes_angle_deg']:7.3f}±{t['sigma_axes_angle_deg']:.3f} {e['eccentricity_arcsec']:6.1f}±"
              f"{e['sigma_eccentricity_arcsec']:.1f} {ref['clock_offset_s'] * 1e3:6.1f}±{ref['sigma_clock_offset_s'] * 1e3:.1f} "
              f"{cam_txt:>26} {r['time_s']:8.1f}")
    print("\nTable 2: sessions at a 25″ tilt: error ξ, η and σ (arcsec); median identified stars and plate rms per frame")
    print(f"{'seed':>4} {'session':<10} {'solved':<30} {'err ξ':>7} {'err η':>7} {'σ_lat':>6} {'σ_lon':>6} {'stars':>5} {'rms':>6}")
    worst5 = worst5n = 0.0
    unc = []
    for r in rows:
        for name, runs in r["sessions"].items():
            for label, v in runs.items():
                if "error" in v:
                    print(f"{r['seed']:>4} {name:<10} {label:<30} {v['error'][:60]}")
                    continue
                (ex, ey), (sx, sy) = v["err"], v["sigma"]
                print(f"{r['seed']:>4} {name:<10} {label:<30} {ex:+7.3f} {ey:+7.3f} {sx:6.3f} {sy:6.3f} {v['stars']:5.0f} {v['plate_rms']:6.3f}")
                if name == "fifth" and label.startswith("all"):
                    worst5 = max(worst5, abs(ex), abs(ey))
                    worst5n = max(worst5n, abs(ex) / sx, abs(ey) / sy)
                if name == "fifth" and label.startswith("uncal"):
                    unc.append(math.hypot(ex, ey))
    return {"tiltmeter scale error (worst) [1]": worst_s, "tiltmeter angle error (worst) [deg]": worst_a,
            "fifth session with calibration, worst |error| [\"]": worst5,
            "fifth session with calibration, worst |error|/σ": worst5n,
            "fifth session without calibration, median |error| [\"]": float(np.median(unc)) if unc else float("nan")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=61)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--image-motion", type=float, default=0.15, help="rms per image axis per frame (arcsec)")
    ap.add_argument("--dir", help="keep the rendered sessions here (default: a temporary folder)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    add_check_args(ap)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.dir or tmp)
        rows = [one_seed(root, args.preset, s, args.image_motion) for s in range(args.first_seed, args.first_seed + args.seeds)]
        figs = print_tables(rows)
    if args.json:
        Path(args.json).write_text(json.dumps({"figures": figs, "rows": [{k: v for k, v in r.items() if k != "calibration"}
                                                                         for r in rows]}, indent=1, default=str))
    return check(args, CLAIMS, list(figs.items()))


if __name__ == "__main__":
    sys.exit(main())
