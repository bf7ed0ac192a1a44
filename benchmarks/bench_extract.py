"""Benchmark of dzc.extract against SEP on simulated frames with known truth.

Prints tables (not a test):

1. accuracy: centroid error per axis / Cramer-Rao bound, bias, pixel-phase bias, for isolated
   unsaturated stars, per SNR bin -- Gaussian and Moffat PSFs, dzc and SEP (background +
   extract + winpos) on the same frames;
2. completeness per SNR bin, spurious detections (hot pixels, cosmic-ray tracks, noise);
   2b. faint stars with a hot pixel / hot pair / cosmic-ray track 0-5 px away: fraction found;
3. speed on a 4096 x 4096 uint16 frame, one core, from the array in memory: dzc vs SEP in the
   same run (best of several repeats), and dzc's peak memory;
4. (if ``dzc.simulate`` exists) the same accuracy figures on a simulated session frame.

Run:  .venv/bin/python benchmarks/bench_extract.py [--quick] [--no-sep] [--no-speed] [--check [--no-timing]]
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import erf

from dzc.extract import FLAG_BLENDED, FLAG_EDGE, FLAG_SATURATED, FLAG_SUSPECT, extract

from _claims import add_check_args, check

# README, "Star extraction" (rows: quantity | dzc | SEP | target); figures of dzc (not dzc+gain, SEP)
CLAIMS = {
    # "centroid error / Cramér–Rao bound per axis, isolated unsaturated stars, SNR ≥ 10 (4 PSFs) | 0.99–1.09 | 1.04–1.30 | ≤ 1.2"
    "centroid error / CRB, SNR ≥ 10 (worst PSF and axis)": ("<=", 1.2),
    # "bias | ≤ 0.0037 px | — | ≤ 0.005 px" (SNR ≥ 10, worst PSF and axis)
    "bias, SNR ≥ 10 [px]": ("<=", 0.005),
    # the same with --quick (one 512² frame a PSF, ± 0.004–0.005 px): the bias beyond 3 × its ±
    "bias beyond 3 × its uncertainty, SNR ≥ 10 [px] (--quick)": ("<=", 0.005),
    # "completeness SNR 10–20 (Gaussian 2.2 / 3.5 px, Moffat 2.2 / 3.5 px) | 100 / 100 / 100 / 100 % | 98.4 % | ≥ 98 %"
    "completeness SNR 10–20 (worst PSF)": (">=", 0.98),
    # the same with --quick (about 20 stars a PSF in the bin: one lost is 5 %)
    "completeness SNR 10–20 (worst PSF, --quick)": (">=", 0.90),
    # "faint stars 0–5 px from a hot pixel, hot pair or cosmic-ray track | 97.3 % found" (no target:
    # at most ~2 × the 2.7 % lost)
    "faint stars next to an artefact, found": (">=", 0.95),
    # "spurious detections from hot pixels and cosmics | 5 of 2719 (0.18 %) | 11.5 % | ≤ 1 %"
    "spurious detections (fraction of all)": ("<=", 0.01),
    # "time, 4096 × 4096 uint16, one core, from memory | 0.150 s (0.23 × SEP) | 0.64 s | ≤ ½ SEP (goal ¼)"
    "time / SEP's (same run)": ("<=", 0.5, "timing"),
    "time, 4096² [s] (no target: ~2.5 × 0.150 s)": ("<=", 0.4, "timing"),
    # "peak memory above the frame | ≈ 4 MB | — | ≤ 3 × frame in float32"
    "peak memory above the frame / the frame in float32": ("<=", 3.0),
}

FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


# ---------------------------------------------------------------------------------------------
# synthetic frames: pixel-integrated Gaussian / Moffat stars, Poisson + read noise, hot pixels,
# cosmic-ray tracks, a sky gradient and a bias pedestal
# ---------------------------------------------------------------------------------------------
def psf_stamp(x, y, fwhm, kind, x0, x1, y0, y1, beta=3.0, sub=5):
    """Unit-flux PSF integrated over pixels x0..x1-1, y0..y1-1 (centre x, y; origin 0)."""
    if kind == "gauss":
        s = fwhm / FWHM_PER_SIGMA
        k = 1.0 / (math.sqrt(2.0) * s)
        xi = np.arange(x0, x1)
        yi = np.arange(y0, y1)
        ex = 0.5 * (erf((xi + 0.5 - x) * k) - erf((xi - 0.5 - x) * k))
        ey = 0.5 * (erf((yi + 0.5 - y) * k) - erf((yi - 0.5 - y) * k))
        return np.outer(ey, ex)
    # Moffat, supersampled sub x sub per pixel
    alpha = fwhm / (2.0 * math.sqrt(2.0 ** (1.0 / beta) - 1.0))
    off = (np.arange(sub) + 0.5) / sub - 0.5
    xs = (np.arange(x0, x1)[:, None] + off[None, :]).ravel()
    ys = (np.arange(y0, y1)[:, None] + off[None, :]).ravel()
    r2 = (ys[:, None] - y) ** 2 + (xs[None, :] - x) ** 2
    p = (beta - 1.0) / (math.pi * alpha**2) * (1.0 + r2 / alpha**2) ** (-beta) / sub**2
    return p.reshape(y1 - y0, sub, x1 - x0, sub).sum(axis=(1, 3))


class Truth:
    pass


def make_frame(H, W, n_stars, *, fwhm=3.0, kind="gauss", sky=800.0, gain=1.5, rn_e=8.0,
               bias=500.0, gradient=0.3, fmin=300.0, fmax=3e6, n_hot=0, n_cosmic=0, seed=1,
               full_well_adu=65535, min_sep_px=0.0):
    rng = np.random.default_rng(seed)
    t = Truth()
    margin = 3
    if min_sep_px > 0:  # rejection sampling for isolated stars
        pts = []
        tries = 0
        while len(pts) < n_stars and tries < 50 * n_stars:
            p = rng.uniform([margin, margin], [W - margin, H - margin])
            tries += 1
            if pts and np.min(np.hypot(*(np.asarray(pts) - p).T)) < min_sep_px:
                continue
            pts.append(p)
        pts = np.asarray(pts)
        xs, ys = pts[:, 0], pts[:, 1]
    else:
        xs = rng.uniform(margin, W - margin, n_stars)
        ys = rng.uniform(margin, H - margin, n_stars)
    n = xs.size
    flux = np.exp(rng.uniform(np.log(fmin), np.log(fmax), n))  # ADU
    yy, xx = np.mgrid[0:H, 0:W]
    sky_map = sky * (1.0 + gradient * (xx / W - 0.5) + 0.5 * gradient * (yy / H - 0.5))
    img = sky_map.astype(np.float64)
    h = int(math.ceil(4 * fwhm)) + 2
    if kind != "gauss":
        h = int(math.ceil(8 * fwhm)) + 2
    for x, y, f in zip(xs, ys, flux):
        x0, x1 = max(0, int(x) - h), min(W, int(x) + h + 1)
        y0, y1 = max(0, int(y) - h), min(H, int(y) + h + 1)
        img[y0:y1, x0:x1] += f * psf_stamp(x, y, fwhm, kind, x0, x1, y0, y1)
    expected = img.copy()
    e = rng.poisson(np.clip(img, 0, None) * gain).astype(np.float64) / gain
    e += rng.normal(0.0, rn_e / gain, img.shape) + bias
    # hot pixels (single and pairs) and cosmic-ray tracks
    hot = np.column_stack([rng.integers(2, W - 2, n_hot), rng.integers(2, H - 2, n_hot)])
    for k, (x, y) in enumerate(hot):
        v = rng.uniform(200, 20000)
        e[y, x] += v
        if k % 4 == 0:
            e[y, x + 1] += 0.7 * v
    cos = []
    for _ in range(n_cosmic):
        x, y = rng.uniform(10, W - 10), rng.uniform(10, H - 10)
        ang = rng.uniform(0, np.pi)
        length = rng.uniform(1, 8)
        v = rng.uniform(500, 30000)
        for s in np.linspace(0, length, max(2, int(length * 2))):
            px, py = int(round(x + s * math.cos(ang))), int(round(y + s * math.sin(ang)))
            if 0 <= px < W and 0 <= py < H:
                e[py, px] += v / 2
        cos.append((x, y))
    raw = np.clip(np.round(e), 0, full_well_adu).astype(np.uint16)
    t.x, t.y, t.flux = xs, ys, flux
    t.hot = hot.astype(float)
    t.cosmic = np.asarray(cos, float).reshape(-1, 2)
    t.fwhm, t.kind, t.gain, t.rn_adu, t.bias = fwhm, kind, gain, rn_e / gain, bias
    t.sky_map = sky_map
    t.expected = expected
    t.sat = full_well_adu
    return raw, t


def cramer_rao(t, H, W):
    """Per star: CRB sigma of x and y (px) and the optimal SNR, for x, y, F unknown (PSF, sky known)."""
    crb = np.zeros((t.x.size, 2))
    snr = np.zeros(t.x.size)
    h = int(math.ceil(3 * t.fwhm)) + 2
    d = 1e-3
    for k, (x, y, f) in enumerate(zip(t.x, t.y, t.flux)):
        x0, x1 = max(0, int(x) - h), min(W, int(x) + h + 1)
        y0, y1 = max(0, int(y) - h), min(H, int(y) + h + 1)
        p = psf_stamp(x, y, t.fwhm, t.kind, x0, x1, y0, y1)
        var = t.expected[y0:y1, x0:x1] / t.gain + t.rn_adu**2
        dx = f * (psf_stamp(x + d, y, t.fwhm, t.kind, x0, x1, y0, y1) - psf_stamp(x - d, y, t.fwhm, t.kind, x0, x1, y0, y1)) / (2 * d)
        dy = f * (psf_stamp(x, y + d, t.fwhm, t.kind, x0, x1, y0, y1) - psf_stamp(x, y - d, t.fwhm, t.kind, x0, x1, y0, y1)) / (2 * d)
        J = np.stack([dx.ravel(), dy.ravel(), p.ravel()])
        F = (J / var.ravel()) @ J.T
        C = np.linalg.inv(F)
        crb[k] = np.sqrt([C[0, 0], C[1, 1]])
        snr[k] = f / math.sqrt(C[2, 2])
    return crb, snr


# ---------------------------------------------------------------------------------------------
# the two extractors
# ---------------------------------------------------------------------------------------------
def run_dzc(raw, gain=None):
    s = extract(raw, gain_e_per_adu=gain)
    return np.column_stack([s["x_px"], s["y_px"]]), s


def run_sep(raw, fwhm, thresh=1.5):
    import sep
    data = raw.astype(np.float32)
    bkg = sep.Background(data)
    sub = data - bkg
    sep.set_extract_pixstack(5_000_000)
    sep.set_sub_object_limit(4096)
    objs = sep.extract(sub, thresh, err=bkg.globalrms)
    sig = np.full(len(objs), fwhm / FWHM_PER_SIGMA)
    xw, yw, fl = sep.winpos(sub, objs["x"], objs["y"], sig)
    return np.column_stack([xw, yw]), objs


def match(pos, t, r=1.5):
    """Index of the true star per detection (-1: none) and per true star the detection (-1)."""
    tree = cKDTree(np.column_stack([t.x, t.y]))
    d, i = tree.query(pos, distance_upper_bound=r) if len(pos) else (np.zeros(0), np.zeros(0, int))
    det2true = np.where(np.isfinite(d), i, -1)
    true2det = np.full(t.x.size, -1)
    best = np.full(t.x.size, np.inf)
    for k, (dd, ii) in enumerate(zip(d, i)):
        if np.isfinite(dd) and dd < best[ii]:
            best[ii] = dd
            true2det[ii] = k
    return det2true, true2det


def accuracy_rows(name, pos, t, crb, snr, H, W, flags=None):
    det2true, true2det = match(pos, t)
    # isolated, unsaturated, not near an artefact or the edge
    allpts = np.column_stack([t.x, t.y])
    tree = cKDTree(allpts)
    nn = tree.query(allpts, k=2)[0][:, 1]
    art = np.vstack([t.hot, t.cosmic]) if (t.hot.size + t.cosmic.size) else np.zeros((0, 2))
    near_art = np.zeros(t.x.size, bool)
    if len(art):
        near_art = cKDTree(art).query(allpts)[0] < 4 * t.fwhm
    peak_raw = t.expected[np.clip(np.round(t.y).astype(int), 0, H - 1), np.clip(np.round(t.x).astype(int), 0, W - 1)] + t.bias
    unsat = peak_raw + 5 * np.sqrt(peak_raw / t.gain) < 0.95 * t.sat
    inner = (t.x > 3 * t.fwhm) & (t.x < W - 3 * t.fwhm) & (t.y > 3 * t.fwhm) & (t.y < H - 3 * t.fwhm)
    iso = (nn > 4 * t.fwhm) & ~near_art & unsat & inner
    rows = []
    bins = [(10, 30), (30, 100), (100, 1000), (1000, 1e9), (10, 1e9)]
    for lo, hi in bins:
        sel = iso & (snr >= lo) & (snr < hi) & (true2det >= 0)
        tot = iso & (snr >= lo) & (snr < hi)
        if flags is not None:
            sel &= np.isin(true2det, np.flatnonzero((flags & (FLAG_SATURATED | FLAG_BLENDED | FLAG_EDGE)) == 0)) | (true2det < 0)
        k = true2det[sel]
        if k.size < 3:
            continue
        ex = pos[k, 0] - t.x[sel]
        ey = pos[k, 1] - t.y[sel]
        rx = np.sqrt(np.mean((ex / crb[sel, 0]) ** 2))
        ry = np.sqrt(np.mean((ey / crb[sel, 1]) ** 2))
        # pixel-phase bias: mean error in 4 bins of the true sub-pixel phase
        ph = t.x[sel] - np.round(t.x[sel])
        pb = max((abs(np.mean(ex[(ph >= a) & (ph < a + 0.25)])) for a in (-0.5, -0.25, 0, 0.25)
                  if ((ph >= a) & (ph < a + 0.25)).sum() > 2), default=np.nan)
        rows.append((name, f"{lo:g}-{hi:g}" if hi < 1e8 else f">={lo:g}", int(sel.sum()), int(tot.sum()),
                     float(np.median(crb[sel, 0])), rx, ry, float(np.mean(ex)), float(np.mean(ey)),
                     float(np.std(ex) / math.sqrt(ex.size)), pb))
    return rows


def print_accuracy(rows):
    print(f"{'extractor':<14}{'SNR':>10}{'n':>6}{'of':>6}{'CRB px':>10}{'err/CRB x':>11}{'err/CRB y':>11}"
          f"{'bias x':>10}{'bias y':>10}{'±':>9}{'phase b.':>10}")
    for r in rows:
        print(f"{r[0]:<14}{r[1]:>10}{r[2]:>6}{r[3]:>6}{r[4]:>10.4f}{r[5]:>11.3f}{r[6]:>11.3f}"
              f"{r[7]:>10.4f}{r[8]:>10.4f}{r[9]:>9.4f}{r[10]:>10.4f}")


def completeness_rows(name, pos, t, snr, flags=None):
    det2true, true2det = match(pos, t)
    rows = []
    for lo, hi in [(5, 10), (10, 20), (20, 1e9)]:
        sel = (snr >= lo) & (snr < hi)
        if sel.sum() == 0:
            continue
        rows.append((name, f"{lo:g}-{hi:g}" if hi < 1e8 else f">={lo:g}", int(sel.sum()),
                     float(np.mean(true2det[sel] >= 0))))
    # spurious: detections matching no star; those on an injected artefact separately
    un = det2true < 0
    art = np.vstack([t.hot, t.cosmic]) if (t.hot.size + t.cosmic.size) else np.zeros((0, 2))
    on_art = np.zeros(len(pos), bool)
    if len(art) and len(pos):
        on_art = cKDTree(art).query(pos)[0] < 10
    n_det = len(pos)
    return rows, dict(name=name, detections=n_det, unmatched=int(un.sum()), on_artefact=int((un & on_art).sum()),
                      artefacts=len(art))


def accuracy_section(args):
    H = W = 1024 if not args.quick else 512
    print("\n== 1. accuracy on isolated unsaturated stars (err/CRB = rms of error / Cramér–Rao bound, per axis)")
    print(f"   frame {W}x{H}, bias 500 ADU, gain 1.5 e/ADU, read noise 8 e, sky 800 ADU with a 30 % gradient;")
    print("   CRB for x, y, flux unknown with the true PSF and sky; SNR = flux / CRB(flux)")
    all_rows = []
    comp = []
    spur = []
    for kind in ("gauss", "moffat"):
        for fwhm in ((2.2, 3.5) if not args.quick else (3.0,)):
            rows_d, rows_dg, rows_s = [], [], []
            crbs = []
            for seed in range(args.repeats):
                raw, t = make_frame(H, W, 400 if not args.quick else 150, fwhm=fwhm, kind=kind,
                                    min_sep_px=6 * fwhm, seed=seed + 10, fmin=150.0, fmax=2e6,
                                    n_hot=30, n_cosmic=15)
                crb, snr = cramer_rao(t, H, W)
                pos, s = run_dzc(raw)
                rows_d += [(raw, t, crb, snr, pos, s["flags"])]
                pos_g, sg = run_dzc(raw, gain=t.gain)
                rows_dg += [(raw, t, crb, snr, pos_g, sg["flags"])]
                if not args.no_sep:
                    pos_s, o = run_sep(raw, fwhm)
                    rows_s += [(raw, t, crb, snr, pos_s, None)]
            for label, runs in ((f"dzc", rows_d), (f"dzc+gain", rows_dg), (f"SEP", rows_s)):
                if not runs:
                    continue
                # pool the repeats
                t_all = Truth()
                t0 = runs[0][1]
                for attr in ("fwhm", "kind", "gain", "rn_adu", "bias", "sat"):
                    setattr(t_all, attr, getattr(t0, attr))
                pos_all, crb_all, snr_all, xs, ys, fl, flags = [], [], [], [], [], [], []
                rows = []
                for raw, t, crb, snr, pos, fl_ in runs:
                    rows += accuracy_rows(label, pos, t, crb, snr, H, W, fl_)
                    c_rows, sp = completeness_rows(label, pos, t, snr)
                    comp.append((kind, fwhm, c_rows))
                    spur.append((kind, fwhm, sp))
                # combine rows of repeats per bin (weighted)
                by = {}
                for r in rows:
                    by.setdefault(r[1], []).append(r)
                for b, rs in by.items():
                    n = sum(r[2] for r in rs)
                    tot = sum(r[3] for r in rs)
                    w = [r[2] / n for r in rs]
                    all_rows.append((f"{label} {kind[0]}{fwhm}", b, n, tot, sum(wi * r[4] for wi, r in zip(w, rs)),
                                     math.sqrt(sum(wi * r[5] ** 2 for wi, r in zip(w, rs))),
                                     math.sqrt(sum(wi * r[6] ** 2 for wi, r in zip(w, rs))),
                                     sum(wi * r[7] for wi, r in zip(w, rs)), sum(wi * r[8] for wi, r in zip(w, rs)),
                                     math.sqrt(sum((wi * r[9]) ** 2 for wi, r in zip(w, rs))),
                                     max(r[10] for r in rs)))
    print_accuracy(all_rows)
    mine = [r for r in all_rows if r[0].split()[0] == "dzc" and r[1] == ">=10"]
    figs = [("centroid error / CRB, SNR ≥ 10 (worst PSF and axis)", max(max(r[5], r[6]) for r in mine))]
    if args.quick:
        figs.append(("bias beyond 3 × its uncertainty, SNR ≥ 10 [px] (--quick)",
                     max(max(abs(r[7]), abs(r[8])) - 3 * r[9] for r in mine)))
    else:
        figs.append(("bias, SNR ≥ 10 [px]", max(max(abs(r[7]), abs(r[8])) for r in mine)))
    print("\n== 2. completeness (fraction of true stars found within 1.5 px) and spurious detections")
    agg = {}
    for kind, fwhm, rows in comp:
        for name, b, n, f in rows:
            k = (name, f"{kind[0]}{fwhm}", b)
            a = agg.setdefault(k, [0, 0.0])
            a[0] += n
            a[1] += f * n
    print(f"{'extractor':<12}{'psf':>7}{'SNR':>9}{'stars':>8}{'complete':>10}")
    for (name, psf, b), (n, f) in agg.items():
        print(f"{name:<12}{psf:>7}{b:>9}{n:>8}{f / n:>10.3f}")
    figs.append((f"completeness SNR 10–20 (worst PSF{', --quick' if args.quick else ''})",
                 min(f / n for (name, psf, b), (n, f) in agg.items() if name == "dzc" and b == "10-20")))
    sp_agg = {}
    for kind, fwhm, sp in spur:
        k = (sp["name"], f"{kind[0]}{fwhm}")
        a = sp_agg.setdefault(k, [0, 0, 0, 0])
        a[0] += sp["detections"]
        a[1] += sp["unmatched"]
        a[2] += sp["on_artefact"]
        a[3] += sp["artefacts"]
    print(f"\n{'extractor':<12}{'psf':>7}{'detections':>12}{'unmatched':>11}{'on hot/CR':>11}{'injected':>10}{'spurious %':>12}")
    for (name, psf), (d, u, o, a) in sp_agg.items():
        print(f"{name:<12}{psf:>7}{d:>12}{u:>11}{o:>11}{a:>10}{100.0 * u / max(d, 1):>12.2f}")
    mine = [v for (name, psf), v in sp_agg.items() if name == "dzc"]
    figs.append(("spurious detections (fraction of all)", sum(v[1] for v in mine) / sum(v[0] for v in mine)))
    return figs


def speed_section(args):
    H = W = 4096
    n = 3000
    print(f"\n== 3. speed: {W}x{H} uint16, {n} stars + 300 hot pixels + 100 cosmics, one core, array in memory")
    raw, t = make_frame(H, W, n, fwhm=3.0, kind="moffat", seed=3, n_hot=300, n_cosmic=100, fmin=300, fmax=3e6)
    extract(raw[:512, :512])  # JIT warm-up (cached)
    times_d, times_s, times_s_conv, times_m = [], [], [], []
    n_d = n_s = n_m = 0
    for _ in range(args.speed_repeats):
        t0 = time.perf_counter()
        s = extract(raw)
        times_d.append(time.perf_counter() - t0)
        n_d = s.size
        t0 = time.perf_counter()
        n_m = extract(raw, measure_max=600).size   # as a solve could call it (the brightest ~600 fitted)
        times_m.append(time.perf_counter() - t0)
        if not args.no_sep:
            import sep
            t0 = time.perf_counter()
            data = raw.astype(np.float32)
            t1 = time.perf_counter()
            bkg = sep.Background(data)
            sub = data - bkg
            sep.set_extract_pixstack(5_000_000)
            sep.set_sub_object_limit(4096)
            objs = sep.extract(sub, 1.5, err=bkg.globalrms)
            xw, yw, _ = sep.winpos(sub, objs["x"], objs["y"], np.full(len(objs), 3.0 / FWHM_PER_SIGMA))
            t2 = time.perf_counter()
            times_s.append(t2 - t1)
            times_s_conv.append(t2 - t0)
            n_s = len(objs)
    peak = peak_memory(raw)
    frame_f32 = raw.size * 4
    print(f"{'':<34}{'best s':>9}{'median s':>10}{'stars':>8}")
    print(f"{'dzc extract (uint16 in)':<34}{min(times_d):>9.3f}{np.median(times_d):>10.3f}{n_d:>8}")
    print(f"{'dzc extract, measure_max=600':<34}{min(times_m):>9.3f}{np.median(times_m):>10.3f}{n_m:>8}")
    if times_s:
        print(f"{'SEP bkg+extract+winpos (f32 in)':<34}{min(times_s):>9.3f}{np.median(times_s):>10.3f}{n_s:>8}")
        print(f"{'SEP incl. uint16->f32':<34}{min(times_s_conv):>9.3f}{np.median(times_s_conv):>10.3f}")
        print(f"dzc / SEP time (best of {args.speed_repeats}): {min(times_d) / min(times_s):.3f}")
    print(f"dzc peak memory above the loaded frame (RSS high-water mark, own process): {peak / 1e6:.1f} MB = "
          f"{peak / frame_f32:.2f} x the frame in float32 ({frame_f32 / 1e6:.0f} MB)")
    figs = [("time, 4096² [s] (no target: ~2.5 × 0.150 s)", min(times_d)),
            ("peak memory above the frame / the frame in float32", peak / frame_f32)]
    if times_s:
        figs.append(("time / SEP's (same run)", min(times_d) / min(times_s)))
    return figs


_MEM_CHILD = """
import resource, sys, numpy as np
from dzc.extract import extract
extract(np.random.default_rng(0).poisson(1000, (256, 256)).astype(np.uint16))  # JIT (cached), imports
raw = np.load(sys.argv[1])
import gc; gc.collect()
with open('/proc/self/status') as f:
    rss = [int(l.split()[1]) for l in f if l.startswith('VmRSS')][0]
before = max(rss, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
extract(raw)
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print((after - before) * 1024)
"""


def peak_memory(raw):
    """Peak resident memory extract() adds on top of the frame (KiB-resolution, Linux)."""
    import subprocess
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        f = os.path.join(tmp, "frame.npy")
        np.save(f, raw)
        out = subprocess.run([sys.executable, "-c", _MEM_CHILD, f], capture_output=True, text=True, check=True)
        return int(out.stdout.strip().splitlines()[-1])


def artefact_section(args):
    """Faint stars (SNR ~ 10-20) each with a hot pixel, hot pair or cosmic-ray track 0-5 px away."""
    H, W = 170, 200
    n_frames = 30 if not args.quick else 8
    print(f"\n== 2b. faint stars next to artefacts: {n_frames} frames {W}x{H}, 30 Gaussian stars of FWHM 3 px,"
          " SNR ~ 10-20, each with a hot pixel / hot pair / cosmic-ray track 0-5 px away")
    rng = np.random.default_rng(1)
    found = total = spurious = 0
    by_kind = np.zeros((3, 2), int)
    for trial in range(n_frames):
        stars = [(20 + 30 * i + rng.uniform(-2, 2), 20 + 30 * j + rng.uniform(-2, 2), rng.uniform(1000, 2000))
                 for i in range(6) for j in range(5)]
        img = np.full((H, W), 1000.0)
        for x, y, f in stars:
            img += f * psf_stamp(x, y, 3.0, "gauss", 0, W, 0, H)
        frng = np.random.default_rng(trial)
        img = frng.poisson(img * 2.0) / 2.0 + frng.normal(0, 4.0, img.shape)
        kinds = []
        for x, y, f in stars:
            d, a = rng.uniform(0.0, 5.0), rng.uniform(0, 2 * np.pi)
            hx, hy = int(round(x + d * math.cos(a))), int(round(y + d * math.sin(a)))
            kind = int(rng.integers(3))
            v = rng.uniform(300, 20000)
            kinds.append(kind)
            if kind == 0:
                img[hy, hx] += v
            elif kind == 1:
                img[hy, hx] += v
                img[hy, hx + 1] += 0.7 * v
            else:
                ang, length = rng.uniform(0, np.pi), rng.uniform(1, 8)
                for t in np.linspace(0, length, max(2, int(length * 2))):
                    img[int(round(hy + t * math.sin(ang))), int(round(hx + t * math.cos(ang)))] += v / 2
        raw = np.clip(np.round(img), 0, 65535).astype(np.uint16)
        st = extract(raw, fwhm_px=3.0)
        pos = np.column_stack([st["x_px"], st["y_px"]])
        tpos = np.array([(x, y) for x, y, _ in stars])
        if len(pos):
            d_t = cKDTree(pos).query(tpos)[0]
            spurious += int((cKDTree(tpos).query(pos)[0] > 1.5).sum())
        else:
            d_t = np.full(len(stars), np.inf)
        for k, dd in zip(kinds, d_t):
            by_kind[k] += (int(dd < 1.5), 1)
        found += int((d_t < 1.5).sum())
        total += len(stars)
    print(f"   found {found} of {total} ({found / total:.3f}); hot pixel {by_kind[0, 0]}/{by_kind[0, 1]}, "
          f"hot pair {by_kind[1, 0]}/{by_kind[1, 1]}, track {by_kind[2, 0]}/{by_kind[2, 1]}; "
          f"spurious detections {spurious}")
    return [("faint stars next to an artefact, found", found / total)]


def simulate_section(args):
    try:
        from dzc import simulate
    except Exception:
        print("\n== 4. dzc.simulate not available: skipped")
        return
    import json
    import tempfile
    from astropy.io import fits
    print("\n== 4. a frame of the session simulator (dzc.simulate preset 'small')")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            cfg = simulate.SimConfig.preset("small") if hasattr(simulate.SimConfig, "preset") else simulate.SimConfig()
            simulate.simulate_session(tmp, cfg)
            truth = json.load(open(os.path.join(tmp, "truth.json")))
            files = sorted(f for f in os.listdir(tmp) if f.endswith(".fits"))
            print(f"   {len(files)} frames; truth keys: {sorted(truth)[:8]}")
            # the format of truth.json is the simulator's; report counts only if positions are found
            frames = truth.get("frames", [])
            rows = []
            for fr in frames[:4]:
                name = fr.get("file")
                stars = fr.get("stars", {})
                xs = np.asarray(stars.get("x_px", []), float)
                ys = np.asarray(stars.get("y_px", []), float)
                if not name or xs.size == 0:
                    continue
                from dzc.frames import read_frame_data
                raw = read_frame_data(os.path.join(tmp, name))
                s = extract(raw)
                tree = cKDTree(np.column_stack([xs, ys]))
                d, i = tree.query(np.column_stack([s["x_px"], s["y_px"]]))
                ok = d < 1.5
                ex = s["x_px"][ok] - xs[i[ok]]
                ey = s["y_px"][ok] - ys[i[ok]]
                inside = (xs > 5) & (xs < raw.shape[1] - 5) & (ys > 5) & (ys < raw.shape[0] - 5)
                rows.append((name, int(inside.sum()), s.size, int(ok.sum()), float(np.median(s["sigma_x_px"][ok])) if ok.any() else np.nan,
                             float(np.sqrt(np.mean(ex**2))) if ok.any() else np.nan, float(np.mean(ex)) if ok.any() else np.nan,
                             float(np.mean(ey)) if ok.any() else np.nan))
            print(f"{'frame':<16}{'true':>6}{'found':>7}{'match':>7}{'med σx':>9}{'rms err x':>11}{'bias x':>9}{'bias y':>9}")
            for r in rows:
                print(f"{r[0]:<16}{r[1]:>6}{r[2]:>7}{r[3]:>7}{r[4]:>9.4f}{r[5]:>11.4f}{r[6]:>9.4f}{r[7]:>9.4f}")
    except Exception as exc:  # the simulator is another engineer's; report, don't fail
        print(f"   simulator run failed: {type(exc).__name__}: {exc}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-sep", action="store_true")
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument("--no-accuracy", action="store_true")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--speed-repeats", type=int, default=5)
    add_check_args(ap)
    args = ap.parse_args()
    if not args.no_sep:
        try:
            import sep  # noqa: F401
        except ImportError:
            print("sep not installed: dzc only")
            args.no_sep = True
    figs = []
    if not args.no_accuracy:
        figs += accuracy_section(args)
        figs += artefact_section(args)
    if not args.no_speed:
        figs += speed_section(args)
    simulate_section(args)
    return check(args, CLAIMS, figs)


if __name__ == "__main__":
    sys.exit(main())
