"""The σ model alone (``dzc.zenith.honest_sigma``), by Monte Carlo: how often is the error of a
session mean beyond 3σ, and how large is σ against the true RMS error, for 1 to 16 pairs?

Each trial draws n pairs' errors (latitude, longitude) with a known per-pair σ per axis, their
within-pair counterparts (the axis pixels' scatter: the same variance, independent, n − 1 dof
after the common pixel), the plate solutions' formal σ and an error common to the session (not
averaged down; few stars), and asks ``honest_sigma`` for the σ of the mean.  No frames are
rendered: this isolates the statistics (the prior, the data bound, the pooling of the axes) from
the measurement, which ``bench_coverage.py`` checks on rendered sessions.  Its samples are 20–60
times larger, so a beyond-3σ rate of 0.3 % and one of 0.6 % can be told apart (±0.05 %).

Scenarios (per-pair σ lat, lon in arcsec): equal axes as the realistic preset makes them (0.18),
quiet (0.08) and noisy (0.5) nights, 80 ms and 120 ms of timing jitter (0.68, 1.0 in longitude),
anisotropic image motion (0.10/0.35), mild anisotropies the F-test can miss (1.5:1, 2:1), few
stars (formal σ 0.06″ and a common error 0.04″), and pairs of unequal quality (few stars with
failing frames: 30 % of the pairs with a formal σ of 0.3–1.1″, the others 0.01–0.03″; the mean
weighted as dzc weights it, by 1 / dzc.zenith.pair_variance_scale).

    python benchmarks/bench_sigma_model.py                 # 10,000 trials per cell (~80 s on 2 cores)
    python benchmarks/bench_sigma_model.py --check         # compare with the README (CLAIMS)
    python benchmarks/bench_sigma_model.py --scenarios "equal 0.18" "timing 80 ms"

With fewer trials a cell's beyond-3σ rate is a noisy figure (±0.15 % at 2,000 for a rate of
0.5 %), and a 1 % check then fails by chance: the README quotes 10,000.

``--axis-fit``: the within-pair counterparts are not drawn as independent residuals with n − 1
dof each but made as dzc makes them: each pair's axis pixel is drawn with the frames' noise on
the sky through a DZC's geometry (pair k's sensor turned by 45°·k, mirrored, 12.4″/px) and
``dzc.zenith.within_pair_arcsec`` fits the common pixel, with the axis weights damped by the
pairs' scatter and the prior and the dof shared by leverage, the call ``dzc.solve`` makes.
That fit is where an anisotropic night's noisy axis leaks into the quiet one (through the
common pixel), which the plain draw leaves out.  About 25 times slower (2.5 ms a trial):

    python benchmarks/bench_sigma_model.py --axis-fit --trials 4000 --scenarios "timing 80 ms" anisotropic
"""
from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from _claims import add_check_args, check

CLAIMS = {
    "beyond 3σ (worse axis), the model alone": ("<=", 0.01),
    "mean σ / RMS error (worse axis), ≥ 4 pairs, the model alone": ("<=", 1.5),
}
# name: (per-pair σ latitude, longitude; formal σ; error common to the session), arcsec
SCENARIOS = {
    "equal 0.18": (0.18, 0.19, 0.017, 0.0),
    "quiet 0.08": (0.08, 0.08, 0.017, 0.0),
    "noisy 0.5": (0.5, 0.5, 0.017, 0.0),
    "timing 80 ms": (0.18, 0.68, 0.017, 0.0),
    "timing 120 ms": (0.18, 1.0, 0.017, 0.0),
    "anisotropic": (0.10, 0.35, 0.017, 0.02),
    "mild 1.5:1": (0.15, 0.225, 0.017, 0.0),
    "mild 2:1": (0.12, 0.24, 0.017, 0.0),
    "few stars": (0.19, 0.20, 0.06, 0.04),
    "unequal pairs": (0.19, 0.20, None, 0.0),      # formal σ drawn per pair (above)
}
PAIRS = (1, 2, 3, 4, 5, 8, 16)


#: the axis pixels' geometry of --axis-fit: arcsec per pixel, and the turn between pairs (deg)
AXIS_FIT_SCALE_ARCSEC_PX = 12.4
AXIS_FIT_STEP_DEG = 45.0


def pair_jacobians(n: int) -> list[np.ndarray]:
    """M_k (rad per px) of n opposite pairs of a DZC: pair k's sensor turned by 45°·k (repeating
    after 4, as the second half of a cycle does), mirrored as a sensor seen through a telescope."""
    from dzc.geometry import ARCSEC_PER_RAD

    out = []
    for k in range(n):
        a = np.radians(AXIS_FIT_STEP_DEG * (k % 4))
        c, s_ = np.cos(a), np.sin(a)
        out.append(np.array([[c, s_], [s_, -c]]) * AXIS_FIT_SCALE_ARCSEC_PX / ARCSEC_PER_RAD)
    return out


def fitted_within(rng, sp_en: np.ndarray, F: np.ndarray, between: np.ndarray):
    """The within-pair residuals (n, 2; latitude, longitude, arcsec) and their dof as
    ``dzc.solve`` makes them: axis pixels with the frames' noise (east, north σ ``sp_en`` with the
    plate solutions' own error ``F``), the common pixel fitted by within_pair_residuals."""
    from dzc.geometry import ARCSEC_PER_RAD
    from dzc.zenith import within_pair_arcsec

    n = F.shape[0]
    M = pair_jacobians(n)
    eps = rng.normal(0, 1, (n, 2)) * np.sqrt(sp_en ** 2 + F[:, ::-1] ** 2) / ARCSEC_PER_RAD
    P = [np.linalg.solve(m, e) + 512.0 for m, e in zip(M, eps)]
    return within_pair_arcsec(M, P, None, between, F)


def run_cell(args) -> tuple[str, int, np.ndarray, np.ndarray]:
    name, n, trials, seed, axis_fit = args
    from dzc.zenith import honest_sigma, pair_variance_scale

    s_lat, s_lon, formal, common = SCENARIOS[name]
    sp = np.array([s_lat, s_lon])
    rng = np.random.default_rng([seed, n, list(SCENARIOS).index(name)])
    err = np.empty((trials, 2))
    sig = np.empty((trials, 2))
    for t in range(trials):
        if formal is None:   # unequal pairs: a poor pair's formal σ 0.3–1.1″ (30 %), else 0.01–0.03″
            f = np.where(rng.random(n) < 0.3, rng.uniform(0.3, 1.1, n), rng.uniform(0.01, 0.03, n))
            F = np.repeat(f[:, None], 2, axis=1)
        else:
            F = np.full((n, 2), formal)
        # a pair's error: image motion and its plate solutions' own error (the same in its axis pixel)
        e = rng.normal(0, 1, (n, 2)) * np.sqrt(sp ** 2 + F ** 2)
        if not axis_fit:
            w = rng.normal(0, 1, (n, 2)) * np.sqrt(sp ** 2 + F ** 2)
            w -= w.mean(axis=0)
        g = pair_variance_scale(F)
        m = np.sum(e / g, axis=0) / np.sum(1 / g, axis=0)        # the mean dzc takes
        err[t] = m + rng.normal(0, common, 2)
        if axis_fit and n > 1:
            w, wdof = fitted_within(rng, sp[::-1], F, e - m)
            u = honest_sigma(e - m, w, F, within_dof=wdof)
        else:
            u = honest_sigma(e - m, w if n > 1 else None, F)
        sig[t] = (u.sigma_lat_arcsec, u.sigma_lon_arcsec)
    beyond3 = np.mean(np.abs(err / sig) > 3, axis=0)
    ratio = sig.mean(axis=0) / np.sqrt(np.mean(err ** 2, axis=0))
    return name, n, beyond3, ratio


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=10000, help="trials per scenario and pair count")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS), metavar="NAME",
                    help="the scenarios to run (default all): " + ", ".join(SCENARIOS))
    ap.add_argument("--axis-fit", action="store_true",
                    help="make the within-pair residuals by fitting the common axis pixel as dzc does "
                         "(the noisy axis leaks into the quiet one); ~25 x slower")
    add_check_args(ap)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    cells = [(name, n, args.trials, args.seed, args.axis_fit) for name in args.scenarios for n in PAIRS]
    with ProcessPoolExecutor(max_workers=args.workers) as ex:
        res = list(ex.map(run_cell, cells))
    how = "the axis pixels fitted as dzc fits them" if args.axis_fit else "independent within-pair residuals"
    print(f"the σ model alone ({how}): {args.trials} trials per cell ({time.perf_counter() - t0:.0f} s)")
    hdr = f"{'scenario':14s} {'pairs':>5s} {'>3σ lat':>8s} {'>3σ lon':>8s} {'σ/rms lat':>9s} {'σ/rms lon':>9s}"
    print(hdr)
    print("-" * len(hdr))
    figs = []
    for name, n, b3, q in res:
        print(f"{name:14s} {n:5d} {b3[0] * 100:7.2f}% {b3[1] * 100:7.2f}% {q[0]:9.2f} {q[1]:9.2f}")
        figs.append(("beyond 3σ (worse axis), the model alone", float(b3.max()), f"{name}, {n} pairs"))
        if n >= 4:
            figs.append(("mean σ / RMS error (worse axis), ≥ 4 pairs, the model alone", float(q.max()), f"{name}, {n} pairs"))
    return check(args, CLAIMS, figs)


if __name__ == "__main__":
    sys.exit(main())
