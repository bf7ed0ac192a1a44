"""Accuracy and speed of the whole `dzc solve` on simulated 16-frame sessions, beside SEP.

    .venv/bin/python benchmarks/bench_solve.py [--preset kaf16803|small] [--dir DIR] [--workers 2] [--check [--no-timing]]

Simulates (once; reused when DIR already holds them) a clean session (noise-free, no image
motion, no wobble, no tilt noise: the software's own error) and a realistic one (photon and read
noise, 0.25" image motion, 0.3" axis wobble, tilt and zero offsets, faint non-catalogue stars,
hot pixels, cosmics, 0.3 px distortion), solves both, and times SEP's background + extract +
winpos on the same frames (one core, frames already in memory) in the same run.  Two speed
figures (issue 19), best of ``--repeat`` interleaved runs: ``solve_session`` inside this warm
process against SEP on frames in memory, and the command ``dzc solve`` from start to exit
(Python, imports, kernels, result.json) against SEP including its reading of the frames.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from dzc.frames import read_frame_data, read_session
from dzc.simulate import SimConfig, simulate_session
from dzc.solve import solve_session

from _claims import add_check_args, check

# README, "The whole solution" (16-frame KAF-16803 sessions); a measured figure without a target is
# checked against about 2–3 × its value:
#   "clean (no noise, ...): the software's own error | +0.0008" | −0.0013" | 0.0005" | 0.0005" | 8"
#   "realistic (photon + read noise, ...) | +0.062" | −0.015" | 0.062" | 0.062" | 8"
#   "The joint adjustment ... agrees with the pair mean to 0.0002" (clean) and 0.0000" (realistic)"
#   speed: "`dzc solve` of the 16 frames ... | 4.3 s | —", "ratio dzc solve / SEP extraction alone |
#   0.66 | ≤ 1", "identification, per frame ... | 12–14 ms | ≤ 10 ms", "peak resident memory ... |
#   633 MB | ≤ 2 GB" (the ratio and identification claims are the KAF-16803's: checked with it only)
CLAIMS = {
    "clean: |ΔΦ|, |ΔΛ·cos Φ| [\"]": ("<=", 0.004),
    # README: σ 0.005" on the clean session = the model floor of the honest σ (issue 13)
    "clean: σ Φ, σ Λ [\"] (kaf16803)": ("<=", 0.0075),
    "clean: σ Φ, σ Λ [\"] (small)": ("<=", 0.015),     # not in the README: 3 × the 0.0053" measured
    "realistic: |ΔΦ|, |ΔΛ·cos Φ| [\"]": ("<=", 0.15),
    "realistic: σ Φ, σ Λ [\"]": ("<=", 0.15),
    "|error| / σ (max)": ("<=", 3.0),
    "pairs": ("==", 8),
    "joint adjustment − pair mean [\"]": ("<=", 0.001),
    "peak resident memory [MB]": ("<=", 2048),
    "dzc solve of the realistic session [s] (no target: ~2.5 × 4.3 s)": ("<=", 11.0, "timing"),
    "dzc solve / SEP extraction alone": ("<=", 1.0, "timing"),
    "identification per frame [ms]": ("<=", 10.0, "timing"),
    # issue 19: the command a user runs, start to exit, against SEP including its reading
    "command dzc solve, start to exit / SEP with reading": ("<=", 0.3, "timing"),
}

CLEAN = dict(noise_free=True, image_motion_arcsec=0.0, axis_wobble_arcsec=0.0, tilt_noise_arcsec=0.0,
             distortion_corner_px=0.0)


def ensure(d: Path, cfg: SimConfig) -> dict:
    if (d / "truth.json").exists():
        return json.loads((d / "truth.json").read_text())
    t = time.perf_counter()
    truth = simulate_session(d, cfg, overwrite=True)
    print(f"  simulated {d} in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    return truth


def errors(r: dict, truth: dict) -> tuple[float, float]:
    dlat = (r["astronomical_latitude_deg"] - truth["astronomical_latitude_deg"]) * 3600
    dlon = ((r["astronomical_longitude_deg"] - truth["astronomical_longitude_deg"] + 180) % 360 - 180) * 3600
    return dlat, dlon * math.cos(math.radians(truth["astronomical_latitude_deg"]))


def sep_time(paths, reading: bool = False) -> float:
    """SEP's background + extract + winpos of the frames, one core; with ``reading`` the time to
    read each frame (astropy, as dzc does) and make it float32 is counted too."""
    import sep

    total = 0.0
    for p in paths:
        t0 = time.perf_counter()
        data = read_frame_data(p).astype(np.float32)
        t = t0 if reading else time.perf_counter()
        bkg = sep.Background(data)
        sub = data - bkg
        objs = sep.extract(sub, 5.0, err=bkg.globalrms)
        sig = 2.0 / 2.35 * np.maximum(objs["a"], 1.0)
        sep.winpos(sub, objs["x"], objs["y"], sig)
        total += time.perf_counter() - t
    return total


_LAUNCHER = ("import os, subprocess, sys\n"
             "c = subprocess.Popen(sys.argv[1:])\n"
             "_, status, usage = os.wait4(c.pid, 0)\n"
             "print(os.waitstatus_to_exitcode(status), usage.ru_maxrss)\n")


def _peak_rss_mb(cmd) -> float:
    """Peak resident memory of ``cmd`` (MB), as the child of a bare Python launcher."""
    out = subprocess.run([sys.executable, "-c", _LAUNCHER, *cmd], capture_output=True, text=True, check=True)
    code, kb = out.stdout.split()
    if int(code) != 0:
        raise SystemExit(f"{' '.join(cmd)} failed (exit {code})")
    return int(kb) / 1024


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="kaf16803")
    ap.add_argument("--dir", default="/tmp/dzc-bench-solve")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--plate-model", default="affine+radial")
    ap.add_argument("--repeat", type=int, default=3, help="timings: best of this many runs, solve and SEP interleaved")
    add_check_args(ap)
    args = ap.parse_args()
    base = Path(args.dir) / args.preset
    sessions = {
        "clean": ensure(base / "clean", SimConfig.preset(args.preset, seed=21, **CLEAN)),
        "realistic": ensure(base / "realistic", SimConfig.preset(args.preset, seed=22)),
    }
    rows, joint_rows = [], []
    for name, truth in sessions.items():
        d = base / name
        # warm-up outside the timing: numba caches, catalogue store
        t = time.perf_counter()
        r = solve_session(d, workers=args.workers, plate_model=args.plate_model).to_dict()
        wall = time.perf_counter() - t
        dlat, dlon = errors(r, truth)
        n = len(r["frames"])
        rows.append((name, dlat, dlon, r["sigma_latitude_arcsec"], r["sigma_longitude_arcsec"], r["pairs_used"], wall,
                     r["timing_s"]["per_frame"]["identify"] / n * 1000, r["timing_s"]["per_frame"]["extract"] / n * 1000))
        j = r.get("joint") or {}
        if j:
            jlat, jlon = errors(j, truth)
            joint_rows.append((name, jlat, jlon, j["sigma_latitude_arcsec"], j["sigma_longitude_arcsec"],
                               j["minus_pair_mean_latitude_arcsec"], j["minus_pair_mean_longitude_arcsec"]))
    paths = read_session(base / "realistic").paths
    walls, seps, cmds, seps_read = [rows[1][6]], [], [], []
    out = Path(args.dir) / "bench-result.json"
    cmd = [str(Path(sys.executable).with_name("dzc")), "solve", str(base / "realistic"), "--out", str(out), "-q",
           "--workers", str(args.workers), "--plate-model", args.plate_model]
    for _ in range(args.repeat):   # interleaved: in-process solve, SEP in memory, the command, SEP with reading
        seps.append(sep_time(paths))
        t = time.perf_counter()
        solve_session(base / "realistic", workers=args.workers, plate_model=args.plate_model)
        walls.append(time.perf_counter() - t)
        t = time.perf_counter()
        subprocess.run(cmd, check=True)
        cmds.append(time.perf_counter() - t)
        seps_read.append(sep_time(paths, reading=True))
    t_sep = min(seps, default=math.nan)   # --repeat 0: no SEP timing
    t_cmd, t_sep_read = min(cmds, default=math.nan), min(seps_read, default=math.nan)
    if cmds:
        same = json.loads(out.read_text())
        ref = solve_session(base / "realistic", workers=args.workers, plate_model=args.plate_model).to_dict()
        dcmd = max(abs(same[k] - ref[k]) * 3600 for k in ("astronomical_latitude_deg", "astronomical_longitude_deg"))
    else:
        dcmd = math.nan
    # the solve's own peak memory: the command started by a small launcher process.  A child's
    # ru_maxrss is the larger of its own peak and the resident memory it had before its exec, a
    # copy of its parent's at fork: started from this process (which simulated the sessions, holds
    # their frames for SEP and may have built the catalogue store) it reported this process'
    # ~750 MB, not the solve's ~490 MB; a bare Python launcher has ~10 MB
    peak_mb = _peak_rss_mb(cmd)
    print(f"\n## dzc solve, 16-frame {args.preset} sessions ({args.plate_model}, {args.workers} workers)\n")
    print("| session | dPhi [\"] | dLambda cos Phi [\"] | sigma Phi [\"] | sigma Lambda [\"] | pairs | |err|/sigma (max) | solve wall [s] | identify [ms/frame] | extract [ms/frame, CPU] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, dlat, dlon, sl, so, npair, wall, idt, ext in rows:
        ratio = max(abs(dlat) / sl, abs(dlon) / so)
        print(f"| {name} | {dlat:+.4f} | {dlon:+.4f} | {sl:.4f} | {so:.4f} | {npair} | {ratio:.2f} | {wall:.2f} | {idt:.1f} | {ext:.0f} |")
    print("\nJoint adjustment of all 16 frames (one axis pixel and direction, tilt and zero offset from all readings):\n")
    print("| session | dPhi [\"] | dLambda cos Phi [\"] | sigma Phi [\"] | sigma Lambda [\"] | joint - pair mean, lat / lon [\"] |")
    print("|---|---|---|---|---|---|")
    for name, jlat, jlon, sl, so, ml, mo in joint_rows:
        print(f"| {name} | {jlat:+.4f} | {jlon:+.4f} | {sl:.4f} | {so:.4f} | {ml:+.4f} / {mo:+.4f} |")
    wall_real = min(walls)
    print(f"\nbest of {args.repeat} (+1) runs, interleaved: dzc solve of the realistic session {wall_real:.2f} s "
          f"(all: {', '.join(f'{w:.2f}' for w in walls)})")
    print(f"SEP background + extract + winpos of the same 16 frames (1 core, in memory): {t_sep:.2f} s "
          f"(all: {', '.join(f'{w:.2f}' for w in seps)})")
    print(f"dzc solve (read + extract + identify + solve, {args.workers} workers) / SEP extraction alone: {wall_real / t_sep:.2f}")
    print(f"\nthe command `dzc solve` from start to exit (Python start, imports, workers, result.json), best of "
          f"{args.repeat}: {t_cmd:.2f} s (all: {', '.join(f'{w:.2f}' for w in cmds)})")
    print(f"SEP reading + background + extract + winpos of the same 16 frames (1 core): {t_sep_read:.2f} s "
          f"(all: {', '.join(f'{w:.2f}' for w in seps_read)})")
    print(f"command dzc solve / SEP with reading: {t_cmd / t_sep_read:.2f}   "
          f"(the command's Φ, Λ against the in-process solve: {dcmd:.1e}\")")
    print(f"peak resident memory of the command dzc solve (both worker threads): {peak_mb:.0f} MB")
    figs = []
    for name, dlat, dlon, sl, so, npair, wall, idt, ext in rows:
        sig = f"{name}: σ Φ, σ Λ [\"]" + (f" ({args.preset})" if name == "clean" else "")
        figs += [(f"{name}: |ΔΦ|, |ΔΛ·cos Φ| [\"]", max(abs(dlat), abs(dlon))), (sig, max(sl, so)),
                 ("|error| / σ (max)", max(abs(dlat) / sl, abs(dlon) / so), name), ("pairs", npair, name)]
    figs += [("joint adjustment − pair mean [\"]", max(abs(ml), abs(mo)), name) for name, *_, ml, mo in joint_rows]
    figs += [("peak resident memory [MB]", peak_mb),
             ("dzc solve of the realistic session [s] (no target: ~2.5 × 4.3 s)", wall_real)]
    if args.preset == "kaf16803":
        figs += [("dzc solve / SEP extraction alone", wall_real / t_sep), ("identification per frame [ms]", rows[1][7]),
                 ("command dzc solve, start to exit / SEP with reading", t_cmd / t_sep_read)]
    return check(args, CLAIMS, figs)


if __name__ == "__main__":
    sys.exit(main())
