"""Real-camera defects (issue 12): does a session with detector defects give its clean twin's answer?

    .venv/bin/python benchmarks/bench_defects.py [--preset small|kaf16803|both] [--frames 200]
        [--defects typical,harsh] [--seed 100] [--workdir DIR] [--check]

For each session the simulator renders the same sky twice: without defects and with the
``typical`` or ``harsh`` preset (hot pixels at a fixed level and saturated, warm clusters, hot and
cold columns, trails, ~60 cosmic-ray tracks a frame, bleeding stars below the full well,
vignetting, amplifier glow, bias offsets; docs/simulate.md); the simulator's noise streams are
per purpose, so stars, noise and geometry are identical.  Both are solved (defect map from the
session, ``defects="session"``; nothing written to the instrument cache).  Printed per preset:

* frames identified (of those rendered), and frames refused;
* matched stars that are artefacts: an identified detection more than 1 px from where the
  simulator put that catalogue star while the twin's detection of it is not (a hot pixel, a
  cosmic, a trail taken for it, or a star pulled by one; saturated stars counted apart: the
  centre of a long bleed is a less certain place);
* the difference of Φ, Λ·cos Φ from the twins (largest over the sessions): the *optical twin*
  has no detector defect but the same vignetting, amplifier glow and bias offsets (they change
  the signal and so the noise of every star, not what is a star), the *ideal twin* none of
  them; and the errors against the truth in units of the reported σ;
* the extraction time of one frame: raw (no defect map), with the session's map applied, and
  the defect-free twin's, best of 5.

``--check`` compares the figures with the README's (CLAIMS below) and exits 1 when one is missed;
``--check --no-timing`` leaves out the extraction and defect-map times.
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

from dzc.errors import DzcError
from dzc.extract import extract
from dzc.frames import read_frame_data
from dzc.simulate import SimConfig, simulate_session
from dzc.solve import SolveSettings, solve_session

from _claims import add_check_args, check

# README, "Real camera frames" (table of bench_defects, per preset and defects); a figure without
# a target there is checked against about 2–3 × the largest value measured:
#   "frames identified | 208 / 208 ... 112 / 112" (and no session refused)
#   "off-place detections among the matched stars (saturated) | 3 (0) of 27,831 | 9 (17) of 26,615 |
#   1 (0) of 16,015 | 5 (3) of 15,840" (≤ 0.034 %, saturated ≤ 0.064 %)
#   "max abs ΔΦ, ΔΛ·cos Φ from the optical twin | ... ≤ 0.0096″" (issue 12's target: ≤ 0.01″)
#   "from the ideal twin | ... ≤ 0.0121″"; "RMS error/σ vs truth | 0.67–0.77"
#   "extraction of 1 frame: raw / with the defect map / twin | 40 / 28 / 23 ... 363 / 230 / 134 ms"
#   (map / twin 1.2–2.0); "Defect-map pass: ... (13 ms for 1024², ~0.13 s for 4096²)"
CLAIMS = {
    "frames identified (fraction)": ("==", 1.0),
    "sessions refused": ("==", 0),
    "off-place detections (fraction of the matched)": ("<=", 0.001),
    "off-place saturated detections (fraction of the matched)": ("<=", 0.002),
    "max abs ΔΦ, ΔΛ·cos Φ from the optical twin [\"]": ("<=", 0.01),
    "max abs ΔΦ, ΔΛ·cos Φ from the ideal twin [\"]": ("<=", 0.03),
    "RMS error/σ vs truth": ("<=", 1.5),
    "extraction with the defect map / the twin's": ("<=", 4.0, "timing"),
    "defect-map pass, 1 frame [ms] (small)": ("<=", 40.0, "timing"),
    "defect-map pass, 1 frame [ms] (kaf16803)": ("<=", 400.0, "timing"),
}
ARTEFACT_PX = 1.0


def ensure(d: Path, cfg: SimConfig) -> dict:
    if (d / "truth.json").exists():
        t = json.loads((d / "truth.json").read_text())
        if t.get("config") == json.loads(json.dumps(cfg.to_dict())):
            return t
    return simulate_session(d, cfg, overwrite=True)


def _off(works, truth) -> dict:
    """{(frame, catalog_id): (distance of the identified detection from the true position, saturated)}."""
    from dzc.extract import FLAG_SATURATED

    out = {}
    for w, tf in zip(works, truth["frames"]):
        if w.img_idx is None:
            continue
        ts = tf["stars"]
        true = {c: (x, y) for c, x, y in zip(ts["catalog_id"], ts["x_px"], ts["y_px"]) if c is not None}
        for i, cid in zip(w.img_idx, w.cat["catalog_id"]):
            cid = int(cid)
            s = w.stars[i]
            d = math.hypot(s["x_px"] - true[cid][0], s["y_px"] - true[cid][1]) if cid in true else math.inf
            out[(tf["file"], cid)] = (d, bool(s["flags"] & FLAG_SATURATED))
    return out


def artefacts(works, twin_works, truth) -> tuple[int, int, int]:
    """Identified detections further than ARTEFACT_PX from their catalogue star's true position
    where the twin's detection of that star is not (the defects made them): (unsaturated,
    saturated, identified)."""
    mine, twin = _off(works, truth), _off(twin_works, truth) if twin_works is not None else {}
    bad = bad_sat = 0
    for key, (d, sat) in mine.items():
        if d > ARTEFACT_PX and twin.get(key, (0.0, False))[0] <= ARTEFACT_PX:
            if sat:
                bad_sat += 1
            else:
                bad += 1
    return bad, bad_sat, len(mine)


def errors(r: dict, truth: dict) -> tuple[float, float]:
    lat = truth["astronomical_latitude_deg"]
    return ((r["astronomical_latitude_deg"] - lat) * 3600.0,
            ((r["astronomical_longitude_deg"] - truth["astronomical_longitude_deg"] + 180) % 360 - 180) * 3600.0
            * math.cos(math.radians(lat)))


def best_time(fn, n=5) -> float:
    best = math.inf
    for _ in range(n):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def run_preset(preset: str, kind: str, n_frames: int, seed0: int, work: Path, workers: int) -> dict:
    n_sessions = max(1, math.ceil(n_frames / 16))
    rows = []
    for k in range(n_sessions):
        seed = seed0 + k
        lat = [34.316, -33.9, 60.2, 5.0, 47.4, -20.0, 70.0][k % 7]
        base = dict(seed=seed, lat_deg=lat, lon_deg=(37.0 * k) % 360 - 180,
                    start_utc=f"2026-0{1 + k % 9}-1{k % 10}T2{k % 4}:00:00.000")
        cfg0 = SimConfig.preset(preset, **base)
        cfg1 = SimConfig.preset(preset, defects=kind, **base)
        # the optical twin: no detector defect, but the same vignetting, amplifier glow and bias
        # offsets (they change the signal and its noise, not what is a star)
        optics = {k: cfg1.defect_params()[k] for k in ("defect_vignetting", "defect_glow_e_per_s", "defect_bias_jitter_adu")}
        cfg2 = SimConfig.preset(preset, **base, **optics)
        dirs = {"none": work / f"{preset}-none-{seed}", kind: work / f"{preset}-{kind}-{seed}",
                "optics": work / f"{preset}-{kind}-optics-{seed}"}
        truth = ensure(dirs["none"], cfg0)
        ensure(dirs[kind], cfg1)
        ensure(dirs["optics"], cfg2)
        out = {"seed": seed, "lat": lat}
        for tag, d in dirs.items():
            try:
                sr = solve_session(d, settings=SolveSettings(plate_model="affine+radial", defects="session"), workers=workers)
                out[tag] = sr.to_dict()
                out[tag + "_works"] = sr.works
            except DzcError as exc:
                out[tag] = {"error": str(exc)}
        rows.append((out, truth, dirs[kind]))
    # figures
    res = {"preset": preset, "defects": kind, "sessions": len(rows), "frames": 0, "identified": 0,
           "artefacts": 0, "artefacts_sat": 0, "matched": 0, "d_lat": [], "d_lon": [], "d0_lat": [], "d0_lon": [],
           "z": [], "refused": []}
    for out, truth, d1 in rows:
        r = out[kind]
        if "error" in r:
            res["refused"].append(f"seed {out['seed']}: {r['error']}")
            res["frames"] += len(truth["frames"])
            continue
        res["frames"] += len(r["frames"])
        res["identified"] += sum(1 for f in r["frames"] if f["status"] == "ok")
        a, a_sat, n = artefacts(out[kind + "_works"], out.get("optics_works"), truth)
        res["artefacts"] += a
        res["artefacts_sat"] += a_sat
        res["matched"] += n
        e1 = errors(r, truth)
        for tag, kl, ko in (("optics", "d_lat", "d_lon"), ("none", "d0_lat", "d0_lon")):
            if "error" not in out[tag]:
                e0 = errors(out[tag], truth)
                res[kl].append(e1[0] - e0[0])
                res[ko].append(e1[1] - e0[1])
        el, eo = errors(r, truth)
        res["z"] += [el / r["sigma_latitude_arcsec"], eo / r["sigma_longitude_arcsec"]]
    # extraction time on the first frame of the last session
    out, truth, d1 = rows[-1]
    f1 = sorted(d1.glob("frame_*.fits"))[0]
    f0 = Path(str(f1).replace(f"-{kind}-", "-none-"))
    raw = read_frame_data(f1)
    twin = read_frame_data(f0)
    from dzc.defects import build_defect_map, frame_outliers

    dm = build_defect_map([frame_outliers(read_frame_data(p)) for p in sorted(d1.glob("frame_*.fits"))])
    masked = dm.apply(raw)
    extract(raw)
    res["t_raw"] = best_time(lambda: extract(raw))
    res["t_map"] = best_time(lambda: extract(masked))
    res["t_twin"] = best_time(lambda: extract(twin))
    res["t_outliers"] = best_time(lambda: frame_outliers(raw))
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="both", choices=["small", "kaf16803", "both"])
    ap.add_argument("--frames", type=int, default=None, help="frames per preset (default: 200 small, 112 kaf16803)")
    ap.add_argument("--defects", default="typical,harsh")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--workdir", type=Path, default=None, help="keep the rendered sessions here (re-used)")
    add_check_args(ap)
    a = ap.parse_args(argv)
    presets = ["small", "kaf16803"] if a.preset == "both" else [a.preset]
    work = a.workdir or Path(tempfile.mkdtemp(prefix="dzc-bench-defects-"))
    work.mkdir(parents=True, exist_ok=True)
    results = []
    for preset in presets:
        n = a.frames or (200 if preset == "small" else 112)
        for kind in a.defects.split(","):
            t0 = time.perf_counter()
            r = run_preset(preset, kind.strip(), n, a.seed, work, a.workers)
            r["elapsed_s"] = time.perf_counter() - t0
            results.append(r)
            print(f"  ({preset} {kind}: {r['elapsed_s']:.0f} s)", file=sys.stderr, flush=True)
    print()
    print("| preset | defects | sessions | frames identified | artefacts among matched stars (saturated) | "
          "max abs ΔΦ, ΔΛ·cos Φ from the optical twin | from the ideal twin | RMS error/σ | "
          "extraction raw / with map / twin (1 frame) |")
    print("|---|---|---|---|---|---|---|---|---|")
    figs = []
    for r in results:
        dl = max((abs(v) for v in r["d_lat"]), default=float("nan"))
        do = max((abs(v) for v in r["d_lon"]), default=float("nan"))
        dl0 = max((abs(v) for v in r["d0_lat"]), default=float("nan"))
        do0 = max((abs(v) for v in r["d0_lon"]), default=float("nan"))
        z = np.asarray(r["z"])
        rms_z = float(np.sqrt(np.mean(z ** 2))) if z.size else float("nan")
        print(f"| {r['preset']} | {r['defects']} | {r['sessions']} | {r['identified']} / {r['frames']} | "
              f"{r['artefacts']} ({r['artefacts_sat']}) of {r['matched']} | {dl:.4f}\", {do:.4f}\" | "
              f"{dl0:.4f}\", {do0:.4f}\" | {rms_z:.2f} | "
              f"{r['t_raw'] * 1e3:.0f} / {r['t_map'] * 1e3:.0f} / {r['t_twin'] * 1e3:.0f} ms |")
        for msg in r["refused"]:
            print(f"    refused: {msg}")
        row = f"{r['preset']} {r['defects']}"
        figs += [("frames identified (fraction)", r["identified"] / r["frames"], row),
                 ("sessions refused", len(r["refused"]), row),
                 ("off-place detections (fraction of the matched)", r["artefacts"] / max(r["matched"], 1), row),
                 ("off-place saturated detections (fraction of the matched)", r["artefacts_sat"] / max(r["matched"], 1), row),
                 ("max abs ΔΦ, ΔΛ·cos Φ from the optical twin [\"]", max(dl, do), row),
                 ("max abs ΔΦ, ΔΛ·cos Φ from the ideal twin [\"]", max(dl0, do0), row),
                 ("RMS error/σ vs truth", rms_z, row),
                 ("extraction with the defect map / the twin's", r["t_map"] / r["t_twin"], row),
                 (f"defect-map pass, 1 frame [ms] ({r['preset']})", r["t_outliers"] * 1e3, row)]
    print()
    print("Defect-map pass (dzc.defects.frame_outliers) per frame: "
          + ", ".join(f"{r['preset']} {r['t_outliers'] * 1e3:.0f} ms" for r in results))
    print(f"sessions rendered in {work}")
    return check(a, CLAIMS, figs)


if __name__ == "__main__":
    sys.exit(main())
