"""Is dzc's σ honest on realistic sessions?  A statistical test over many seeded sessions, able to
fail when σ is 30 % too small (issue 15, "Tests that can fail").

Design
------
32 rendered sessions of the README's "Is σ honest?" scenario: the small preset (1024² px of
36 µm, f = 600 mm, 12.4"/px) with the *typical* detector defects and the simulator's realistic
defaults (photon + read noise, image motion 0.25" per frame, axis wobble 0.3", tiltmeter noise
0.05", tilt zero offsets, 0.3 px distortion, faint non-catalogue stars, hot pixels, cosmics), one
16-frame cycle = 8 opposite pairs each, random ξ, η, each at another sidereal time (67 min apart),
made as ``benchmarks/bench_coverage.py`` makes them.  Each is solved by ``solve_session``; the
errors against the simulator's truth divided by the σ dzc states give 2 × 32 = 64 values
z = error/σ (latitude, longitude·cos Φ).

What to expect: dzc's σ at 8 pairs is a Student-t interval with a prior's dof (docs/method.md §8,
``dzc.zenith.honest_sigma``), a little conservative: the README table gives mean σ ÷ RMS error =
1.09, 1.09 for 8 pairs (realistic), i.e. RMS(z) ≈ 0.92; 60 other sessions of this set-up (seeds
100-159, made the same way) gave RMS(z) = 0.971 (latitude 0.89, longitude 1.05), largest |z|
2.3.  A σ 30 % too small makes RMS(z) 0.971 / 0.7 = 1.39: what separates the two is the ratio 1/0.7
(not 1.1 against 1.43).

The statistic: the RMS of N = 64 values has a relative standard error ≈ 1/sqrt(2N) = 0.088 for
normal z (0.066 for dzc's z, whose tails are lighter: bootstrap of the 60 sessions), so the two
cases are ln(1/0.7) / 0.088 = 4.0 (normal) to 5.4 (bootstrap) standard errors apart, and the limit
RMS(z) < 1.15, about their geometric mean, tells them apart:

    Monte Carlo, 10⁵ sets of 32 sessions:    z normal, RMS 0.971    bootstrap of the 60 sessions
    P(fail | σ as it is)                          1.8 %                     0.15 %
    P(pass | σ × 0.7, 30 % too small)             2.7 %                     0.6 %

(the normal-z column is recomputed by ``test_the_design_can_fail``).  A limit of 1.3 would pass a
σ 30 % too small 26 % of the time (normal z).  Also asserted: RMS(z) > 0.5 (σ not inflated
twofold; for honest σ the chance of RMS < 0.5 is < 10⁻⁹); per axis RMS(z) < 1.3 (one axis 30 %
too small; 32 values, a coarser check: 0.4 % false alarms, finds it 2 times in 3); no |z| > 4
(0.2 % expected for normal z) and at most one |z| > 3 (0.13 expected, two or more 0.7 %);
|mean z| < 0.6 per axis (3.5 standard errors of a mean of 32: no systematic error ≥ 0.6 σ).

Measured with these seeds: RMS(z) 0.868 (latitude 0.937, longitude 0.794), largest |z| 2.45,
mean z +0.16, +0.11.  With dzc's σ × 0.7 (``dzc.solve.honest_sigma`` patched in an experiment):
RMS(z) 1.240 (latitude 1.338), largest |z| 3.50: the test fails.

Cost: a session renders in ~4.5 s and solves in ~2 s of one core (~205 s of CPU for the 32); two
processes, ~105 s on 2 otherwise idle cores.  The frames are deleted as soon as a session is solved.
"""
from __future__ import annotations

import math
import multiprocessing
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

SEEDS = tuple(range(3001, 3033))          # 32 sessions, fixed
RMS_MAX, RMS_MIN, RMS_AXIS_MAX = 1.15, 0.5, 1.3
EXPECTED_RMS = 0.971                        # measured, 60 sessions (seeds 100-159), see the docstring


def _session(seed: int, root: str) -> dict:
    """Render the session of ``seed``, solve it, return its errors and σ (arcsec)."""
    import astropy.units as u
    from astropy.time import Time

    from dzc.simulate import SimConfig, simulate_session
    from dzc.solve import solve_session

    rng = np.random.default_rng(seed)
    k = SEEDS.index(seed)
    start = (Time("2025-10-15T14:00:00", scale="utc") + k * 67 * u.min).isot[:23]
    cfg = SimConfig.preset("small", defects="typical", seed=seed, start_utc=start,
                           xi_arcsec=float(rng.uniform(-20, 20)), eta_arcsec=float(rng.uniform(-20, 20)))
    out = Path(root) / f"s{seed}"
    try:
        truth = simulate_session(out, cfg)
        # defects="session": the map from the session's own 16 frames, nothing read from or written
        # to the instrument's cache (the sessions are one "instrument" with other defects each)
        r = solve_session(out, workers=1, defects="session").to_dict()
    finally:
        shutil.rmtree(out, ignore_errors=True)
    lat_t, lon_t = truth["astronomical_latitude_deg"], truth["astronomical_longitude_deg"]
    e_lat = (r["astronomical_latitude_deg"] - lat_t) * 3600.0
    e_lon = ((r["astronomical_longitude_deg"] - lon_t + 180.0) % 360.0 - 180.0) * 3600.0 * math.cos(math.radians(lat_t))
    return {"seed": seed, "err": (e_lat, e_lon), "sigma": (r["sigma_latitude_arcsec"], r["sigma_longitude_arcsec"]),
            "pairs": len(r["pairs"]), "pairs_used": r["pairs_used"]}


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("sigma-sessions"))
    ctx = multiprocessing.get_context("fork") if "fork" in multiprocessing.get_all_start_methods() else None
    with ProcessPoolExecutor(max_workers=min(2, os.cpu_count() or 1), mp_context=ctx) as ex:
        recs = list(ex.map(_session, SEEDS, [root] * len(SEEDS)))
    err = np.array([r["err"] for r in recs])
    sig = np.array([r["sigma"] for r in recs])
    return {"recs": recs, "err": err, "sigma": sig, "z": err / sig}


def _rms(a, axis=None):
    return np.sqrt(np.mean(np.square(a), axis=axis))


def test_every_session_solved_with_8_pairs(sessions):
    for r in sessions["recs"]:
        assert r["pairs"] == 8 and r["pairs_used"] >= 7, r


def test_sigma_is_honest_rms_of_error_over_sigma(sessions):
    z = sessions["z"]
    rms, rms_axis = float(_rms(z)), _rms(z, axis=0)
    print(f"\n{len(z)} sessions: RMS(error/σ) {rms:.3f} (latitude {rms_axis[0]:.3f}, longitude {rms_axis[1]:.3f}); "
          f"max |error/σ| {np.abs(z).max():.2f}; mean σ {sessions['sigma'].mean(axis=0).round(4)}\"; "
          f"RMS error {_rms(sessions['err'], axis=0).round(4)}\"; with σ × 0.7: RMS {rms / 0.7:.3f}")
    assert z.shape == (len(SEEDS), 2)
    assert RMS_MIN < rms < RMS_MAX, rms
    assert np.all(rms_axis < RMS_AXIS_MAX), rms_axis


def test_no_error_beyond_4_sigma(sessions):
    z = np.abs(sessions["z"])
    assert z.max() < 4.0, sessions["recs"][int(np.argmax(z.max(axis=1)))]
    assert np.count_nonzero(z > 3.0) <= 1, z[z > 3.0]


def test_no_systematic_error(sessions):
    m = sessions["z"].mean(axis=0)
    print(f"\nmean error/σ: latitude {m[0]:+.3f}, longitude {m[1]:+.3f} (± {1 / math.sqrt(len(SEEDS)):.2f})")
    assert np.all(np.abs(m) < 0.6), m


def test_the_design_can_fail():
    """The numbers of the docstring: with normal z of the measured RMS, the limit RMS_MAX on 64
    values fails an honest σ rarely and a σ 30 % too small almost always."""
    rng = np.random.default_rng(1)
    n = 2 * len(SEEDS)
    rms = _rms(rng.normal(0.0, EXPECTED_RMS, (100_000, n)), axis=1)
    p_false_fail = float(np.mean(rms >= RMS_MAX))
    p_miss = float(np.mean(rms / 0.7 < RMS_MAX))
    print(f"\nP(fail | honest) {p_false_fail:.4f}, P(pass | σ × 0.7) {p_miss:.4f}")
    assert p_false_fail < 0.025 and p_miss < 0.035          # 1.8 %, 2.7 %
    assert float(np.mean(rms <= RMS_MIN)) == 0.0
