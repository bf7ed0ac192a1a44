"""Benchmark: star-image filling (paper 001) — the paper's 4-parameter trajectory against the
rigorous predictor (plate solution + encoder turn + Earth rotation), and the effect on Φ, Λ.

    .venv/bin/python benchmarks/bench_fill.py [--quick] [--check]

Synthetic sessions (geometry only, no refraction): a camera with the paper's optics (f = 600 mm,
9 µm pixels → F = 66 667 px, 3.09″/px) turning about an axis along the plumb line at
(34.316°, 109.121°), optical axis 30″ off the rotation axis, principal point 13/−8 px off the
sensor centre; 16 frames, 8 positions 45° apart clockwise then 8 back, ``dt`` seconds apart;
stars fixed on the sky, centroid noise 0.05 px, 3 % of the stars missed at random.  Clouds cover
the left half (x < NX/2) of frames 3, 9 and 12.

Table 1: prediction error of the filled stars against their true positions (px) for sensor
sizes and frame intervals, one or two neighbours.
Table 3: the same with dzc.simulate's geometry (astropy apparent places and refraction, axis
wobble, distortion, encoder noise), without rendering pixels.
Table 2: (also with clouds over 90 % of the three frames) per-pair and session Φ, Λ from plate solutions (dzc.plate, affine) and the axis point of
each opposite pair (dzc.zenith.axis_point): clear sky, clouds without filling, clouds filled by
the paper's model and by the rigorous predictor.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
from scipy.spatial.transform import Rotation

from dzc.fill import fill_frame
from dzc.plate import fit_plate
from dzc.trajectory import EARTH_ROTATION_RATE_RAD_PER_S, axis_from_plates
from dzc.geometry import lonlat_deg
from dzc.zenith import axis_point

from _claims import add_check_args, check

# docs/fill.md §5 (the README's "Filling" row points there): "The paper's model stays below the
# issue's 0.3 px ... The rigorous predictor sits at the noise floor" (filled stars 0.052–0.063 px
# RMS, tables 1 and 3; the noise of one neighbour's position 0.071 px), and under 90 % clouds "the
# rigorous predictor restores the session to ~1 mas" (≤ 0.0021″ from the clear sky, table 2).
CLAIMS = {
    "paper fill: filled-star error [px RMS]": ("<=", 0.3),
    "rigorous fill: filled-star error [px RMS]": ("<=", 0.1),
    "rigorous fill: session Φ, Λ·cos Φ from the clear sky [\"]": ("<=", 0.005),
}

F_PX = 600.0 / 0.009
SCALE_ARCSEC = 206264.806 / F_PX
LAT, LON = 34.316, 109.121
NOISE_PX = 0.05
CLOUDY = (3, 9, 12)


def make_session(size, dt_s, seed=0, density_per_deg2=14.0):
    nx, ny = size
    rng = np.random.default_rng(seed)
    la, lo = np.radians(LAT), np.radians(LON)
    U = np.array([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)])
    E = np.array([-np.sin(lo), np.cos(lo), 0.0])
    N = np.cross(U, E)
    axis = U
    ez = axis + np.radians(30 / 3600) * (0.8 * E + 0.6 * N)
    ez /= np.linalg.norm(ez)
    ex = np.cross(N, ez)
    ex /= np.linalg.norm(ex)
    M0 = np.array([ex, np.cross(ez, ex), ez])
    c = np.array([(nx - 1) / 2 + 13.0, (ny - 1) / 2 - 8.0])
    half = np.hypot(nx, ny) / 2 / F_PX + np.radians(0.6)       # sky radius to cover (rad)
    drift = EARTH_ROTATION_RATE_RAD_PER_S * 16 * dt_s * np.cos(la)   # the sky moves west
    n_stars = int(density_per_deg2 * np.degrees(2 * half + drift) * np.degrees(2 * half))
    off = np.column_stack([rng.uniform(-half, half + drift, n_stars), rng.uniform(-half, half, n_stars)])
    s0 = U + off[:, :1] * E + off[:, 1:] * N
    s0 /= np.linalg.norm(s0, axis=1)[:, None]
    ids = np.arange(n_stars) + 1_000_000
    rotations = [45.0 * i for i in range(8)] + [45.0 * i for i in range(7, -1, -1)]
    frames = []
    for k, r in enumerate(rotations):
        t = k * dt_s
        M = M0 @ Rotation.from_rotvec(-axis * np.radians(r)).as_matrix().T
        d = s0 @ Rotation.from_rotvec([0, 0, -EARTH_ROTATION_RATE_RAD_PER_S * t]).as_matrix().T
        q = d @ M.T
        xy = c + F_PX * q[:, :2] / q[:, 2:3]
        on = (xy[:, 0] >= 0) & (xy[:, 0] <= nx - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= ny - 1) & (q[:, 2] > 0)
        det = on & (rng.random(n_stars) < 0.97)
        frames.append({"ids": ids[det], "xy": xy[det] + rng.normal(0, NOISE_PX, (det.sum(), 2)),
                       "rotation_deg": r, "t_mid": t, "truth_xy": dict(zip(ids.tolist(), xy)),
                       "dir_of": d, "id0": ids[0]})
    return frames, U


def clouded(fr, nx, cover=0.5):
    keep = fr["xy"][:, 0] >= cover * nx
    return dict(fr, ids=fr["ids"][keep], xy=fr["xy"][keep])


def plate_of(fr, size, extra=None):
    xy, ids = fr["xy"], fr["ids"]
    w = np.full(len(ids), 1.0 / (NOISE_PX * SCALE_ARCSEC) ** 2)
    if extra is not None and extra.n_filled:
        f = extra.filled
        xy = np.vstack([xy, extra.xy[f]])
        ids = np.concatenate([ids, extra.ids[f]])
        sig = np.hypot(np.nan_to_num(extra.sigma_px[f], nan=0.1), NOISE_PX)   # weight filled stars
        w = np.concatenate([w, 1.0 / (sig * SCALE_ARCSEC) ** 2])
    dirs = fr["dir_of"][ids - fr["id0"]]
    return fit_plate(xy, dirs, weights=w, model="affine", shape=(size[1], size[0]))


def fill_errors(res, fr):
    f = res.filled
    return np.array([np.linalg.norm(p - fr["truth_xy"][i]) for i, p in zip(res.ids[f].tolist(), res.xy[f])])


def rms(e):
    return float(np.sqrt(np.mean(np.square(e)))) if len(e) else float("nan")


def fill_session(frames, cloudy_frames, size, method):
    """Fill each cloudy frame from its time neighbours; returns {k: FillResult}."""
    out = {}
    for k in CLOUDY:
        nbs = []
        for j in (k - 1, k + 1):
            nb = dict(cloudy_frames[j])
            if method == "rigorous":
                nb["plate"] = plate_of(cloudy_frames[j], size)
            nbs.append(nb)
        out[k] = fill_frame(cloudy_frames[k], nbs, size, method=method)
    return out


def session_position(frames, size, extras=None):
    plates = [plate_of(fr, size, None if extras is None else extras.get(k)) for k, fr in enumerate(frames)]
    c = ((size[0] - 1) / 2, (size[1] - 1) / 2)
    pairs = [(i, i + 4) for i in range(4)] + [(8 + i, 12 + i) for i in range(4)]
    lat, lon = [], []
    for i, j in pairs:
        ap = axis_point(plates[i].pixel_to_dir, plates[j].pixel_to_dir, c)
        lo, la = lonlat_deg(ap.direction)
        lat.append(la)
        lon.append(lo)
    return np.array(lat), np.array(lon), pairs


def table1(sizes, dts):
    print("Table 1 — prediction error of filled stars vs truth (px), clouds over half of frames "
          f"{CLOUDY}, centroid noise {NOISE_PX} px")
    print(f"{'sensor':>10} {'dt_s':>5} {'n_fill':>6} | {'paper 1nb':>9} {'paper 2nb':>9} {'max 2nb':>8} | "
          f"{'rig 1nb':>8} {'rig 2nb':>8} {'max 2nb':>8} | {'rig 2nb, axis=plumb+5″':>22}")
    figs = []
    for size in sizes:
        for dt in dts:
            frames, U = make_session(size, dt)
            cl = [clouded(f, size[0]) if k in CLOUDY else f for k, f in enumerate(frames)]
            e = {m: [] for m in ("p1", "p2", "r1", "r2", "r2ax")}
            nfill = 0
            for k in CLOUDY:
                a, b = dict(cl[k - 1]), dict(cl[k + 1])
                a["plate"], b["plate"] = plate_of(cl[k - 1], size), plate_of(cl[k + 1], size)
                axis, _ = axis_from_plates(a["plate"], b["plate"], size)
                r = fill_frame(cl[k], [a, b], size)
                nfill += r.n_filled
                e["p2"].append(fill_errors(r, frames[k]))
                e["p1"].append(fill_errors(fill_frame(cl[k], [a], size), frames[k]))
                e["r2"].append(fill_errors(fill_frame(cl[k], [a, b], size, method="rigorous"), frames[k]))
                e["r1"].append(fill_errors(fill_frame(cl[k], [a], size, method="rigorous", axis_itrs=axis), frames[k]))
                # the axis taken as the plumb line with a 5″ error (e.g. an untested deflection)
                E = np.cross([0, 0, 1.0], U)
                E /= np.linalg.norm(E)
                wrong = U + np.radians(5 / 3600) * E
                e["r2ax"].append(fill_errors(fill_frame(cl[k], [a, b], size, method="rigorous", axis_itrs=wrong), frames[k]))
            e = {m: np.concatenate(v) for m, v in e.items()}
            print(f"{size[0]:>5}x{size[1]:<4} {dt:>5.0f} {nfill:>6d} | {rms(e['p1']):>9.3f} {rms(e['p2']):>9.3f} "
                  f"{e['p2'].max():>8.3f} | {rms(e['r1']):>8.3f} {rms(e['r2']):>8.3f} {e['r2'].max():>8.3f} | "
                  f"{rms(e['r2ax']):>22.3f}")
            row = f"table 1, {size[0]}², {dt:.0f} s"
            figs += [("paper fill: filled-star error [px RMS]", max(rms(e["p1"]), rms(e["p2"])), row),
                     ("rigorous fill: filled-star error [px RMS]", max(rms(e["r1"]), rms(e["r2"])), row)]
    print("  RMS = root mean square of the position error length; 'max' = largest error; 1nb = "
          "the earlier neighbour only; the noise floor of one neighbour's position is "
          f"{NOISE_PX * np.sqrt(2):.3f} px (length)\n")
    return figs


def table2(size, dt, seed=0, cover=0.5):
    frames, U = make_session(size, dt, seed=seed)
    cl = [clouded(f, size[0], cover) if k in CLOUDY else f for k, f in enumerate(frames)]
    t0 = time.perf_counter()
    paper = fill_session(frames, cl, size, "paper")
    t_paper = time.perf_counter() - t0
    t0 = time.perf_counter()
    rig = fill_session(frames, cl, size, "rigorous")
    t_rig = time.perf_counter() - t0
    true_lon, true_lat = lonlat_deg(U)
    rows = [("clear sky", frames, None), ("clouds, no filling", cl, None),
            ("clouds, paper fill", cl, paper), ("clouds, rigorous fill", cl, rig)]
    res = {}
    for name, fr, ex in rows:
        lat, lon, pairs = session_position(fr, size, ex)
        res[name] = (lat, lon)
    lat_c, lon_c = res["clear sky"]
    cosf = np.cos(np.radians(LAT))
    figs, row = [], f"table 2, {size[0]}², seed {seed}, clouds {100 * cover:.0f} %"
    print(f"Table 2 — Φ, Λ of the session ({size[0]}x{size[1]}, dt {dt:.0f} s, seed {seed}); "
          f"clouds over {100 * cover:.0f}% of frames {CLOUDY} (x < {cover:.2f}·NX; "
          f"{min(len(cl[k]['ids']) for k in CLOUDY)}+ stars left); pairs containing a cloudy frame: "
          f"{[p for p in pairs if set(p) & set(CLOUDY)]}")
    print(f"{'':24} {'mean dΦ″':>9} {'mean dΛcosΦ″':>13} | {'vs clear: dΦ″':>13} {'dΛcosΦ″':>8} | "
          f"{'worst pair vs clear: dΦ″':>24} {'dΛcosΦ″':>8} | {'fill px RMS':>11}")
    for name, _, ex in rows:
        lat, lon = res[name]
        dphi = (lat.mean() - true_lat) * 3600
        dlam = (lon.mean() - true_lon) * 3600 * cosf
        vphi = (lat.mean() - lat_c.mean()) * 3600
        vlam = (lon.mean() - lon_c.mean()) * 3600 * cosf
        pphi = (lat - lat_c) * 3600
        plam = (lon - lon_c) * 3600 * cosf
        w = int(np.argmax(np.hypot(pphi, plam)))
        fe_px = math.nan if ex is None else rms(np.concatenate([fill_errors(ex[k], frames[k]) for k in CLOUDY]))
        fe = "" if ex is None else f"{fe_px:.3f}"
        print(f"{name:24} {dphi:>9.4f} {dlam:>13.4f} | {vphi:>13.4f} {vlam:>8.4f} | {pphi[w]:>24.4f} {plam[w]:>8.4f} | {fe:>11}")
        if ex is not None:
            method = "paper" if ex is paper else "rigorous"
            figs.append((f"{method} fill: filled-star error [px RMS]", fe_px, row))
        if ex is rig:
            figs.append(("rigorous fill: session Φ, Λ·cos Φ from the clear sky [\"]", max(abs(vphi), abs(vlam)), row))
    print(f"  filling 3 frames took {t_paper * 1e3:.0f} ms (paper) / {t_rig * 1e3:.0f} ms (rigorous, "
          "incl. 6 neighbour plate fits)\n")
    return figs


def sim_frames(seed, interval_s):
    """Frames from dzc.simulate's geometry (no pixel rendering): astropy apparent places with
    refraction, axis tilt and per-frame wobble, optical-axis offset, radial distortion, true turn
    with positioning scatter and ROTATANG with encoder noise; catalogue stars only, centroid
    noise NOISE_PX, 3 % missed at random."""
    from dzc.simulate import SessionSimulator, SimConfig

    cfg = SimConfig(catalog="synthetic", seed=seed, interval_s=interval_s)
    sim = SessionSimulator(cfg)
    idx = np.flatnonzero(sim.star_in_cat)
    rng = np.random.default_rng(100 + seed)
    frames = []
    for i in range(sim.n):
        d = sim.star_directions(i, idx, fractions=(0.5,))[0]
        x, y = sim.poses[i].project(d)
        xy = np.column_stack([x, y])
        on = (x >= 0) & (x <= cfg.nx - 1) & (y >= 0) & (y <= cfg.ny - 1)
        det = on & (rng.random(len(idx)) < 0.97)
        ids = sim.star_id[idx]
        frames.append({"ids": ids[det], "xy": xy[det] + rng.normal(0, NOISE_PX, (det.sum(), 2)),
                       "rotation_deg": float(sim.rotatang_deg[i]), "t_mid": sim.t_mid[i],
                       "truth_xy": dict(zip(ids.tolist(), xy)), "dir_of": dict(zip(ids.tolist(), d))})
    return frames, sim, cfg


def sim_plate(fr, size):
    dirs = np.array([fr["dir_of"][i] for i in fr["ids"].tolist()])
    return fit_plate(fr["xy"], dirs, model="affine+radial", shape=(size[1], size[0]))


def table3(seeds=(1, 2), intervals=(20.0, 40.0)):
    from dzc.trajectory import refraction_constant_arcsec

    print("Table 3 — dzc.simulate geometry (refraction, axis wobble 0.3″/frame, distortion 0.3 px at "
          f"the corner, encoder noise 1″), 4096², clouds over half of frames {CLOUDY}; plates "
          "affine+radial; error of the filled stars vs truth (px RMS / max)")
    print(f"{'seed':>4} {'dt_s':>5} {'n_fill':>6} | {'paper 2nb':>14} | {'rigorous 2nb':>14} | "
          f"{'rigorous, no shift':>18} | {'rigorous, no refraction':>23}")
    figs = []
    for seed in seeds:
        for dt in intervals:
            frames, sim, cfg = sim_frames(seed, dt)
            size = (cfg.nx, cfg.ny)
            r0 = refraction_constant_arcsec(cfg.pressure_used_hpa, cfg.temperature_c)
            e = {"p": [], "r": [], "rs": [], "r0": []}
            n = 0
            for k in CLOUDY:
                tgt = clouded(frames[k], size[0])
                nbs = [dict(frames[j], plate=sim_plate(frames[j], size)) for j in (k - 1, k + 1)]
                rp = fill_frame(tgt, nbs, size)
                rr = fill_frame(tgt, nbs, size, method="rigorous", refraction_arcsec=r0)
                rn = fill_frame(tgt, nbs, size, method="rigorous")
                rs = fill_frame(tgt, nbs, size, method="rigorous", refraction_arcsec=r0, rigorous_shift=False)
                e["rs"].append(fill_errors(rs, frames[k]))
                n += rp.n_filled
                e["p"].append(fill_errors(rp, frames[k]))
                e["r"].append(fill_errors(rr, frames[k]))
                e["r0"].append(fill_errors(rn, frames[k]))
            e = {m: np.concatenate(v) for m, v in e.items()}
            f = {m: f"{rms(v):.3f} / {v.max():.3f}" for m, v in e.items()}
            print(f"{seed:>4} {dt:>5.0f} {n:>6d} | {f['p']:>14} | {f['r']:>14} | {f['rs']:>18} | {f['r0']:>23}")
            row = f"table 3, seed {seed}, {dt:.0f} s"
            figs += [("paper fill: filled-star error [px RMS]", rms(e["p"]), row),
                     ("rigorous fill: filled-star error [px RMS]", rms(e["r"]), row)]
    print("  'no shift': without the mean offset of the common stars, the simulator's per-frame "
          "instrument wobble (0.3″ rms per axis) moves the image by F·δ ≈ 0.14 px — what a frame "
          "clouded over entirely gets\n")
    return figs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one sensor size and interval")
    add_check_args(ap)
    args = ap.parse_args(argv)
    if args.quick:
        figs = table1([(2048, 2048)], [40.0])
        figs += table2((2048, 2048), 40.0)
        figs += table3(seeds=(1,), intervals=(20.0,))
    else:
        figs = table3()
        figs += table1([(2048, 2048), (4096, 4096)], [20.0, 40.0, 80.0])
        for seed in (0, 1, 2):
            figs += table2((4096, 4096), 40.0, seed=seed)
        for seed in (0, 1):
            figs += table2((4096, 4096), 40.0, seed=seed, cover=0.9)
    return check(args, CLAIMS, figs)


if __name__ == "__main__":
    sys.exit(main())
