"""Coverage of dzc's σ: is the truth within ±3σ as often as σ says, for 1 to 16 pairs?

Renders realistic sessions (``dzc.simulate``, the small preset with the typical detector
defects, two 16-frame cycles = 16 opposite pairs), solves each once (the per-frame work kept in
a cache), then solves disjoint subsets of its pairs: 16 single pairs, 8 × 2, 5 × 3, 4 × 4,
2 × 8 and 1 × 16 pairs per session.  Scenarios: the realistic preset (image motion 0.25" per
frame, axis wobble 0.3", tiltmeter noise 0.05"), 80 ms timing jitter per frame, anisotropic
image motion (0.5" east, 0.12" north), few stars (catalogue stars to G = 7.5 only).

Printed per scenario and number of pairs used (1, 2, 3, 4-7, 8-15, 16+: a subset can lose a pair
to a frame that fails or to the outlier test): samples, the fraction of errors beyond 2σ and 3σ per
axis, the RMS of error/σ, and mean σ / RMS error.  Targets (issue 13): beyond 3σ ≤ 1 % for
every pair count; mean σ ≤ 1.5 × the RMS error for ≥ 4 pairs.

    python benchmarks/bench_coverage.py                  # 12 sessions per scenario (~40 min on 2 cores)
    python benchmarks/bench_coverage.py --sessions 3 --scenarios realistic timing
    python benchmarks/bench_coverage.py --json coverage.json
    python benchmarks/bench_coverage.py --check         # exit 1 when a target is missed
    python benchmarks/bench_coverage.py --recompute coverage.json   # the same run, mean and σ by today's model
    python benchmarks/bench_coverage.py --recompute a.json b.json   # runs of other seeds as one table
    python benchmarks/bench_coverage.py --recompute a.json --draws  # + the drawn image motion's part of each error
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from _claims import add_check_args, check
from dzc.trajectory import EARTH_ROTATION_RATE_RAD_PER_S

# README, "Is σ honest?" (the targets of issue 13; "Targets of issue 13 not yet all met"):
# beyond 3σ (worse axis) ≤ 1 % for every pair count; mean σ ≤ 1.5 × the RMS error (each axis) from
# 4 pairs on.  Every cell of the table is checked.
CLAIMS = {
    "beyond 3σ (worse axis)": ("<=", 0.01),
    "mean σ / RMS error (worse axis), ≥ 4 pairs": ("<=", 1.5),
    "sessions that failed (a one-line refusal is not a failure)": ("==", 0),
}

SCENARIOS = {
    "realistic": {},
    "timing": {"timing_jitter_s": 0.08},
    "anisotropic": {"image_motion_east_arcsec": 0.5, "image_motion_north_arcsec": 0.12},
    "few-stars": {"catalog_mag_max": 7.5, "faint_mag_max": 9.0},
}
PAIR_COUNTS = (1, 2, 3, 4, 8, 16)


def session_config(scenario: str, seed: int):
    """The simulator's configuration of the session ``seed`` of ``scenario`` (dzc.simulate.SimConfig)."""
    from astropy.time import Time
    import astropy.units as u

    from dzc.simulate import SimConfig

    rng = np.random.default_rng(seed)
    # each session at another sidereal time: another star field (67 min apart)
    start = (Time("2025-10-15T14:00:00", scale="utc") + (seed % 1000) * 67 * u.min).isot[:23]
    return SimConfig.preset("small", defects="typical", n_frames=32, seed=seed, start_utc=start,
                            xi_arcsec=float(rng.uniform(-20, 20)), eta_arcsec=float(rng.uniform(-20, 20)),
                            **SCENARIOS[scenario])


def run_session(scenario: str, seed: int, workdir: str) -> list[dict]:
    """Render one session, solve it and its pair subsets; return one record per subset."""
    os.environ.setdefault("DZC_DEFECTS_DIR", str(Path(workdir) / "defects"))
    from dzc.simulate import simulate_session

    cfg = session_config(scenario, seed)
    out = Path(workdir) / f"{scenario}-{seed}"
    simulate_session(out, cfg, overwrite=True)
    truth = json.loads((out / "truth.json").read_text())
    lat_t, lon_t = truth["astronomical_latitude_deg"], truth["astronomical_longitude_deg"]
    import dzc.solve as _solve

    captured: list = []
    pending: dict = {}
    _honest = _solve.honest_sigma
    _within = _solve.within_pair_arcsec

    def capture_within(M, p_px, tilt_half_sum_rad, between, formal, prior_pair_sigma_arcsec=None):
        pending["within_inputs"] = {      # the axis pixels' inputs (rad per px, px, rad)
            "M": np.asarray(M, float).tolist(), "p_px": np.asarray(p_px, float).tolist(),
            "tilt_half_sum_rad": None if tilt_half_sum_rad is None else np.asarray(tilt_half_sum_rad, float).tolist(),
            "prior_pair_sigma_arcsec": prior_pair_sigma_arcsec}
        return _within(M, p_px, tilt_half_sum_rad, between, formal, prior_pair_sigma_arcsec)

    def capture(between, within, formal, **kw):    # the σ model's inputs, for --json (offline studies)
        captured.append({"between": np.asarray(between).tolist(),
                         "within": None if within is None else np.asarray(within).tolist(),
                         "formal": np.asarray(formal).tolist(), "systematic": list(kw.get("systematic_arcsec", (0, 0))),
                         "within_dof": None if kw.get("within_dof") is None else np.asarray(kw["within_dof"]).tolist(),
                         "within_inputs": pending.pop("within_inputs", None) if within is not None else None})
        pending.clear()
        return _honest(between, within, formal, **kw)

    _solve.honest_sigma = capture
    _solve.within_pair_arcsec = capture_within
    try:
        return _solve_subsets(scenario, seed, out, lat_t, lon_t, captured)
    finally:        # (the pool's worker solves the next session with fresh wrappers)
        _solve.honest_sigma = _honest
        _solve.within_pair_arcsec = _within


def _solve_subsets(scenario, seed, out, lat_t, lon_t, captured) -> list[dict]:
    """Solve a rendered session whole, then its disjoint pair subsets; one record per subset."""
    from dzc.errors import DzcError
    from dzc.frames import read_session
    from dzc.solve import solve_session

    cache: dict = {}
    try:
        full = solve_session(out, cache=cache, workers=1)
    except DzcError as exc:   # refused in one line (e.g. too few catalogue stars to identify): honest
        import shutil

        shutil.rmtree(out, ignore_errors=True)
        return [{"scenario": scenario, "seed": seed, "n": 0, "session_refused": exc.message}]
    dmap = full.defect_map
    sess = read_session(out)
    pairs = sorted(sess.pairs, key=lambda ij: sess.frames[ij[0]].t_mid.jd)
    recs = []
    for n in PAIR_COUNTS:
        for g in range(len(pairs) // n):
            grp = pairs[g * n:(g + 1) * n]
            files = sorted({str(sess.frames[k].path) for ij in grp for k in ij})
            captured.clear()
            try:
                r = solve_session(files, cache=cache, workers=1, defect_map=dmap).to_dict()
            except DzcError as exc:
                recs.append({"scenario": scenario, "seed": seed, "n": n, "refused": exc.message})
                continue
            e_lat = (r["astronomical_latitude_deg"] - lat_t) * 3600.0
            e_lon = ((r["astronomical_longitude_deg"] - lon_t + 180) % 360 - 180) * 3600.0 * math.cos(math.radians(lat_t))
            recs.append({"scenario": scenario, "seed": seed, "n": n, "pairs_used": r["pairs_used"],
                         "err_lat": e_lat, "err_lon": e_lon,
                         "sig_lat": r["sigma_latitude_arcsec"], "sig_lon": r["sigma_longitude_arcsec"],
                         "pooled": r["uncertainty"]["pooled"], "tilt_ok": r["tilt"]["check"]["ok"],
                         "sigma_inputs": captured[0] if captured else None})   # [0]: the session's σ, before the per-cycle ones
    import shutil

    shutil.rmtree(out, ignore_errors=True)
    return recs


def table(recs: list[dict]) -> tuple[str, bool, list]:
    lines, figs = [], []
    ok_all = True
    hdr = (f"{'scenario':12s} {'pairs':>5s} {'n':>4s} {'>2σ lat':>8s} {'>2σ lon':>8s} {'>3σ lat':>8s} {'>3σ lon':>8s} "
           f"{'rms e/σ lat':>11s} {'rms e/σ lon':>11s} {'σ/rms lat':>9s} {'σ/rms lon':>9s} {'refused':>7s}  target")
    lines.append(hdr)
    lines.append("-" * len(hdr))
    for sc in SCENARIOS:
        for n, hi in zip(PAIR_COUNTS, PAIR_COUNTS[1:] + (None,)):
            # by the pairs the solution used (a subset of 4 that lost a pair to a failed frame or an
            # outlier counts as 3), in bins 1, 2, 3, 4-7, 8-15, 16+
            rs = [r for r in recs if r["scenario"] == sc and "err_lat" in r
                  and n <= r["pairs_used"] and (hi is None or r["pairs_used"] < hi)]
            nref = sum(1 for r in recs if r["scenario"] == sc and r["n"] == n and "refused" in r)
            if not rs:
                continue
            label = str(n) if hi == n + 1 else (f"{n}-{hi - 1}" if hi else f"{n}+")
            el, eo = np.array([r["err_lat"] for r in rs]), np.array([r["err_lon"] for r in rs])
            sl, so = np.array([r["sig_lat"] for r in rs]), np.array([r["sig_lon"] for r in rs])
            zl, zo = el / sl, eo / so
            b2l, b2o = np.mean(np.abs(zl) > 2) * 100, np.mean(np.abs(zo) > 2) * 100
            b3l, b3o = np.mean(np.abs(zl) > 3) * 100, np.mean(np.abs(zo) > 3) * 100
            rl, ro = math.sqrt(np.mean(zl ** 2)), math.sqrt(np.mean(zo ** 2))
            ql, qo = np.mean(sl) / math.sqrt(np.mean(el ** 2)), np.mean(so) / math.sqrt(np.mean(eo ** 2))
            ok = b3l <= 1.0 and b3o <= 1.0 and (n < 4 or (ql <= 1.5 and qo <= 1.5))
            ok_all &= ok
            figs.append(("beyond 3σ (worse axis)", max(b3l, b3o) / 100, f"{sc}, {label} pairs (n = {len(rs)})"))
            if n >= 4:
                figs.append(("mean σ / RMS error (worse axis), ≥ 4 pairs", max(ql, qo), f"{sc}, {label} pairs"))
            lines.append(f"{sc:12s} {label:>5s} {len(rs):4d} {b2l:7.1f}% {b2o:7.1f}% {b3l:7.1f}% {b3o:7.1f}% "
                         f"{rl:11.2f} {ro:11.2f} {ql:9.2f} {qo:9.2f} {nref:7d}  {'met' if ok else 'MISSED'}")
    lines.append(pooled_tail(recs, 8))
    return "\n".join(lines), ok_all, figs


def pooled_tail(recs: list[dict], min_pairs: int) -> str:
    """One line: the values beyond 3σ from ``min_pairs`` pairs on, all scenarios and both axes
    together, and how likely that many are for σ that is exactly a standard error (0.27 % each).
    A cell of 80 sessions misses the 1 % target with a single value beyond 3σ, which a right σ
    gives in 19 % of such cells; the pooled count says whether there are more than chance gives.
    (The 8-15 and 16+ cells share sessions, so the values are not all independent.)"""
    z = [abs(r[f"err_{a}"] / r[f"sig_{a}"]) for r in recs if "err_lat" in r and r["pairs_used"] >= min_pairs
         for a in ("lat", "lon")]
    if not z:
        return ""
    from scipy.special import bdtrc

    k = sum(1 for v in z if v > 3)
    tail = float(bdtrc(k - 1, len(z), 0.0027)) if k > 0 else 1.0     # P(X ≥ k), X ~ Binomial(n, 0.27 %)
    return (f"from {min_pairs} pairs on, all scenarios, both axes: {k} of {len(z)} values beyond 3σ "
            f"({100 * k / len(z):.2f} %); P(≥ {k} | 0.27 % each) = {tail:.2f}")


#: the longitude error of a time stamp late by 1 s: the Earth's rotation rate (arcsec of longitude
#: per second of UT1, dzc.trajectory's), times cos φ for the east-west arc
SIDEREAL_ARCSEC_PER_S = math.degrees(EARTH_ROTATION_RATE_RAD_PER_S) * 3600.0


def pair_frames(k: int) -> tuple[int, int]:
    """The frames (0-based) of the ``k``-th opposite pair in time order of a rendered session of
    two 16-frame cycles: frames ``8b + i`` and ``8b + i + 4`` (45° steps, 4 apart = 180°)."""
    b, i = divmod(k, 4)
    return 8 * b + i, 8 * b + i + 4


def draws_table(recs: list[dict]) -> str:
    """How much of each error is what the simulator drew, and what is left: dzc's own.

    For each subset of a session that kept all 16 pairs (its pairs are then known, :func:`pair_frames`),
    the mean over its frames of the image motion the simulator drew (``SessionSimulator(cfg)``
    redraws it from the seed without rendering: ``motion_en_arcsec``, along local east and north)
    and of the time stamps' errors (``timing_error_s``, as longitude).  An error of the mean that
    is only the drawn image motion and clock is ``e = −(mean motion) − 15.04″/s·cos φ·(mean clock
    error)``; ``e − that`` is the error dzc adds (plate solutions, centroids, model).  Printed per
    scenario and pair count: the RMS error, the RMS of the draws' part and what 0.25″/√(2n) etc.
    would give on average, their correlation, and the RMS of dzc's own part."""
    from collections import defaultdict

    from dzc.simulate import SessionSimulator

    by = defaultdict(list)
    for r in recs:
        by[(r["scenario"], r["seed"])].append(r)
    rows = defaultdict(list)          # (scenario, n) -> [(e_lat, e_lon, d_lat, d_lon, expected var lat, lon)]
    for (sc, seed), rs in sorted(by.items()):
        if not any(r["n"] == 16 and r.get("pairs_used") == 16 for r in rs):
            continue
        if any(sum(1 for r in rs if r["n"] == n) > 16 // n for n in PAIR_COUNTS):
            continue           # the same session in two records: its subsets' order is not known
        cfg = session_config(sc, seed)
        sim = SessionSimulator(cfg)
        m_en = np.asarray(sim.motion_en_arcsec, float)            # (32, 2) east, north
        clock = np.asarray(sim.timing_error_s, float)             # DATE-OBS − true start, s
        cos_lat = math.cos(math.radians(cfg.lat_deg))
        se = cfg.image_motion_arcsec if cfg.image_motion_east_arcsec is None else cfg.image_motion_east_arcsec
        sn = cfg.image_motion_arcsec if cfg.image_motion_north_arcsec is None else cfg.image_motion_north_arcsec
        k_of_n: dict = defaultdict(int)
        for r in rs:           # the records of a session are in the order of its subsets (n, then g)
            n = r["n"]
            g = k_of_n[n]
            k_of_n[n] += 1
            if "err_lat" not in r or r.get("pairs_used") != n:
                continue
            fr = np.array([f for k in range(g * n, (g + 1) * n) for f in pair_frames(k)])
            d_lat = -m_en[fr, 1].mean()
            d_lon = -m_en[fr, 0].mean() - SIDEREAL_ARCSEC_PER_S * cos_lat * clock[fr].mean()
            v_clock = (SIDEREAL_ARCSEC_PER_S * cos_lat * cfg.timing_jitter_s) ** 2
            rows[(sc, n)].append((r["err_lat"], r["err_lon"], d_lat, d_lon, sn ** 2 / fr.size,
                                  (se ** 2 + v_clock) / fr.size))
    out = [f"{'scenario':12s} {'pairs':>5s} {'n':>5s}   {'rms e':>6s} {'drawn':>6s} {'expect':>6s} {'corr':>5s} "
           f"{'dzc own':>7s}  (lat | lon, arcsec)"]
    for (sc, n), v in sorted(rows.items(), key=lambda kv: (list(SCENARIOS).index(kv[0][0]), kv[0][1])):
        a = np.array(v)
        cells = []
        for ax in (0, 1):
            e, d = a[:, ax], a[:, 2 + ax]
            c = float(np.corrcoef(e, d)[0, 1]) if len(e) > 2 and np.std(d) > 0 else float("nan")
            cells.append(f"{math.sqrt(np.mean(e ** 2)):6.4f} {math.sqrt(np.mean(d ** 2)):6.4f} "
                         f"{math.sqrt(np.mean(a[:, 4 + ax])):6.4f} {c:+5.2f} {math.sqrt(np.mean((e - d) ** 2)):7.4f}")
        out.append(f"{sc:12s} {n:5d} {len(a):5d}   " + " | ".join(cells))
    return "\n".join(out)


def recompute(args) -> int:
    """The table of a recorded run (``--json``) with each mean and σ recomputed by the current
    model, from the σ model's inputs the run recorded (the used pairs' values about their mean,
    their axis pixels' scatter and its dof, the formal σ, the systematic terms; in records from
    2026-12-25 on also the axis pixels themselves with their Jacobians and tilt half-sums, from
    which the scatter is redone by today's ``within_pair_residuals``) and the mean's
    error: each used pair's error is its value about the mean plus the mean's error, so the mean
    of the same pairs under today's weights (dzc.zenith.pair_variance_scale) and its error follow.
    The pairs the outlier test kept are the run's; the result is otherwise what the current dzc
    would have reported for the same frames."""
    from dzc.zenith import honest_sigma, pair_variance_scale, within_pair_arcsec

    recs = [r for f in args.recompute for r in json.loads(Path(f).read_text())]   # several runs: one table
    n_redone = 0
    for r in recs:
        si = r.get("sigma_inputs")
        if "err_lat" not in r or not si:
            continue
        F = np.asarray(si["formal"], float)
        e = np.asarray(si["between"], float) + [r["err_lat"], r["err_lon"]]   # each used pair's error
        w = 1.0 / pair_variance_scale(F)
        err = np.sum(w * e, axis=0) / np.sum(w, axis=0)
        within, within_dof = si["within"], si.get("within_dof")
        wi = si.get("within_inputs")
        if wi is not None:     # the axis pixels' residuals redone by today's dzc.zenith.within_pair_residuals
            tilt = None if wi["tilt_half_sum_rad"] is None else np.asarray(wi["tilt_half_sum_rad"])
            within, within_dof = within_pair_arcsec(np.asarray(wi["M"]), np.asarray(wi["p_px"]), tilt, e - err, F,
                                                    wi.get("prior_pair_sigma_arcsec"))
        u = honest_sigma(e - err, None if within is None else np.asarray(within),
                         F, within_dof=within_dof,
                         systematic_arcsec=tuple(si.get("systematic", (0.0, 0.0))))
        r["err_lat"], r["err_lon"] = float(err[0]), float(err[1])
        r["sig_lat"], r["sig_lon"] = u.sigma_lat_arcsec, u.sigma_lon_arcsec
        n_redone += 1
    seeds = sorted({(r["scenario"], r["seed"]) for r in recs})
    print(f"coverage of σ recomputed with the current model from {', '.join(args.recompute)}: {len(seeds)} sessions, "
          f"{n_redone} subsets")
    txt, ok, figs = table(recs)
    print(txt)
    print("targets: beyond 3σ <= 1 % for every pair count; mean σ <= 1.5 x RMS error for >= 4 pairs: "
          + ("all met" if ok else "NOT all met"))
    refused = [r for r in recs if "session_refused" in r]
    print(f"sessions refused in one line (no result, nothing to cover): {len(refused)}")
    if args.draws:
        print("\nthe errors against what the simulator drew (sessions that kept all 16 pairs; "
              "'drawn': the image motion's and the clock's part, 'dzc own': the rest):")
        print(draws_table(recs))
    return check(args, CLAIMS, figs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=12, help="sessions per scenario (default 12)")
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS))
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--json", help="write every subset's record here")
    ap.add_argument("--recompute", metavar="JSON", nargs="+",
                    help="render nothing: recompute every subset's mean and σ with the current model "
                         "(dzc.zenith.honest_sigma) from the σ inputs --json records hold (several: one table), "
                         "and print the same table")
    ap.add_argument("--draws", action="store_true",
                    help="with --recompute: split each error into what the simulator drew (image motion, "
                         "clock; redrawn from the seed) and dzc's own part")
    add_check_args(ap)
    args = ap.parse_args(argv)
    if args.draws and not args.recompute:
        ap.error("--draws works on recorded runs: give them with --recompute")
    if args.recompute:
        return recompute(args)
    t0 = time.perf_counter()
    recs: list[dict] = []
    n_failed = 0
    with tempfile.TemporaryDirectory(prefix="dzc-coverage-") as tmp:
        os.environ["DZC_DEFECTS_DIR"] = str(Path(tmp) / "defects")
        jobs = [(sc, args.seed + k) for sc in args.scenarios for k in range(args.sessions)]
        with ProcessPoolExecutor(max_workers=args.workers) as ex:
            futs = {ex.submit(run_session, sc, seed, tmp): (sc, seed) for sc, seed in jobs}
            for k, fut in enumerate(as_completed(futs), 1):
                sc, seed = futs[fut]
                try:
                    recs += fut.result()
                except Exception as exc:  # a session that cannot be rendered, or a crash (not a refusal)
                    n_failed += 1
                    print(f"session {sc} seed {seed}: {type(exc).__name__}: {exc}", file=sys.stderr)
                print(f"[{k}/{len(jobs)}] {sc} seed {seed}  ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    txt, ok, figs = table(recs)
    print(f"coverage of σ: {args.sessions} sessions of 16 pairs per scenario, small preset with typical defects "
          f"({time.perf_counter() - t0:.0f} s)")
    print(txt)
    print("targets: beyond 3σ <= 1 % for every pair count; mean σ <= 1.5 x RMS error for >= 4 pairs: "
          + ("all met" if ok else "NOT all met"))
    if args.json:
        Path(args.json).write_text(json.dumps(recs, indent=1))
    refused = [r for r in recs if "session_refused" in r]
    for r in refused:
        print(f"refused: {r['scenario']} seed {r['seed']}: {r['session_refused']}")
    print(f"sessions refused in one line (no result, nothing to cover): {len(refused)}; "
          f"sessions that failed otherwise: {n_failed}")
    return check(args, CLAIMS, figs + [("sessions that failed (a one-line refusal is not a failure)", n_failed)])


if __name__ == "__main__":
    sys.exit(main())
