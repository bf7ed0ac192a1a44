"""No confident wrong answer (issue 13): the honest σ for any number of pairs, per axis; missing
or wrong tilt readings; frames of several set-ups; implausible header positions.

Each case ends in a clear refusal or a result within 3σ of the simulator's truth."""
import json
import math
import shutil

import numpy as np
import pytest
from astropy.io import fits

from dzc.cli import main
from dzc.errors import SolveError
from dzc.simulate import SimConfig, simulate_session
from sphere import err_arcsec
from dzc.solve import solve_session, solve_sessions
from dzc.zenith import (
    MODEL_FLOOR_ARCSEC, PLATE_COMMON_FACTOR, PRIOR_DOF, PRIOR_PAIR_SIGMA_ARCSEC, check_tilt_readings, honest_factor, honest_sigma, tilt_gain,
    pair_variance_scale,
    within_pair_residuals, within_weight_damping,
)


def within_3_sigma(r: dict, truth: dict) -> bool:
    e_lat, e_lon = err_arcsec(r, truth)
    return abs(e_lat) < 3 * r["sigma_latitude_arcsec"] and abs(e_lon) < 3 * r["sigma_longitude_arcsec"]


# --------------------------------------------------------------------------- the model alone

def _draw(rng, n, s_lat, s_lon):
    """n pairs' errors (lat, lon) and their within-pair counterparts, as the frames make them."""
    e = rng.normal(0, 1, (n, 2)) * [s_lat, s_lon]
    w = rng.normal(0, 1, (n, 2)) * [s_lat, s_lon]
    w = w - w.mean(axis=0) if n > 1 else w * 0          # a common pixel is fitted
    return e, w


@pytest.mark.parametrize("s_lat,s_lon", [(0.18, 0.18), (0.18, 0.7)])   # 0.7": 80 ms timing jitter at 34°
def test_honest_sigma_covers_for_any_number_of_pairs(s_lat, s_lon):
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 4, 8, 16):
        z, sig = [], []
        err = []
        for _ in range(1500):
            e, w = _draw(rng, n, s_lat, s_lon)
            m = e.mean(axis=0)
            u = honest_sigma(e - m, w if n > 1 else None, np.full((n, 2), 0.01))
            s = np.array([u.sigma_lat_arcsec, u.sigma_lon_arcsec])
            z.append(m / s)
            sig.append(s)
            err.append(m)
        z, sig, err = np.array(z), np.array(sig), np.array(err)
        beyond3 = np.mean(np.abs(z) > 3, axis=0)
        # ≤ 1 % for every n, the 0.7″ axis too (2.8 × the 0.25″ prior): from 2 pairs on the data's
        # own Student-t bound holds σ up when the pairs happen to agree (before it, 1.1–1.3 % at
        # 2–3 pairs); 0.3–0.6 % under the model (docs/method.md §8)
        assert (beyond3 <= 0.01).all(), (n, beyond3)
        if n >= 4:   # honest, not by being huge (issue 13: σ ≤ 1.5 × the RMS error from 4 pairs on)
            ratio = sig.mean(axis=0) / np.sqrt(np.mean(err ** 2, axis=0))
            assert (ratio <= 1.5).all(), (n, ratio)


def test_honest_sigma_unequal_pairs():
    """Pairs of unequal quality (few stars: formal σ 0.01–1.1″ within a session): the mean weighted
    by 1/g_k (dzc.zenith.pair_variance_scale) and σ from the scaled scatter.  Under that model
    (pair k's error variance τ² + f_k², τ = 0.2″) the weighted mean is more accurate than the plain
    one, and its σ still covers: ≤ 1 % beyond 3σ, σ ≤ 1.5 × the RMS error from 8 pairs (at 4
    pairs 1.51–1.54 with this seed: the weights and the scale assume the prior's τ0 = 0.25″, and
    the good pairs, which carry the mean, scatter with 0.2″)."""
    rng = np.random.default_rng(11)
    for n in (2, 4, 8):
        err_w, err_p, sig = [], [], []
        for _ in range(1500):
            f = np.repeat(np.where(rng.random(n) < 0.3, rng.uniform(0.3, 1.1, n), rng.uniform(0.01, 0.03, n))[:, None], 2, 1)
            v = 0.2 ** 2 + f ** 2
            e = rng.normal(0, 1, (n, 2)) * np.sqrt(v)
            w = rng.normal(0, 1, (n, 2)) * np.sqrt(v)
            w -= w.mean(axis=0)
            g = pair_variance_scale(f)
            m = np.sum(e / g, axis=0) / np.sum(1 / g, axis=0)
            u = honest_sigma(e - m, w, f)
            err_w.append(m)
            err_p.append(e.mean(axis=0))
            sig.append([u.sigma_lat_arcsec, u.sigma_lon_arcsec])
        err_w, err_p, sig = map(np.array, (err_w, err_p, sig))
        rms_w, rms_p = np.sqrt(np.mean(err_w ** 2, axis=0)), np.sqrt(np.mean(err_p ** 2, axis=0))
        assert (rms_w < 0.85 * rms_p).all(), (n, rms_w, rms_p)
        assert (np.mean(np.abs(err_w / sig) > 3, axis=0) <= 0.01).all(), n
        if n >= 4:
            assert (sig.mean(axis=0) / rms_w <= (1.5 if n >= 8 else 1.6)).all(), (n, sig.mean(axis=0) / rms_w)
    # alike pairs: the weighted model is the plain one
    e = rng.normal(0, 0.2, (6, 2))
    a = honest_sigma(e - e.mean(0), None, np.full((6, 2), 0.02))
    b = honest_sigma(e - e.mean(0), None, np.full((6, 2), 0.02), weighted=False)
    assert a.sigma_lat_arcsec == pytest.approx(b.sigma_lat_arcsec, rel=1e-12) and a.effective_pairs_lat == pytest.approx(6)


def test_honest_sigma_is_continuous_and_per_axis():
    # one pair: the prior with its dof, formal σ added
    u = honest_sigma(np.zeros((1, 2)), None, np.array([[0.01, 0.01]]))
    exp = math.sqrt(PRIOR_PAIR_SIGMA_ARCSEC ** 2 + 0.01 ** 2) * honest_factor(PRIOR_DOF)   # HONEST_LEVEL
    # plus the plate solutions' common error (PLATE_COMMON_FACTOR × the rms formal σ) and the floor
    plate = PLATE_COMMON_FACTOR * 0.01
    assert u.sigma_lat_arcsec == pytest.approx(math.sqrt(exp ** 2 + plate ** 2 + MODEL_FLOOR_ARCSEC ** 2), rel=1e-9)
    assert u.plate_common_lat_arcsec == pytest.approx(plate)
    assert u.n_pairs == 1 and not u.pooled
    # a much noisier longitude (timing errors): not pooled, σ per axis
    rng = np.random.default_rng(1)
    e, w = _draw(rng, 8, 0.1, 0.9)
    u = honest_sigma(e - e.mean(0), w, np.full((8, 2), 0.01))
    assert not u.pooled and u.sigma_arcsec is None
    assert u.sigma_lon_arcsec > 3 * u.sigma_lat_arcsec
    # equal axes: pooled, one σ for both
    e, w = _draw(rng, 8, 0.2, 0.2)
    u = honest_sigma(e - e.mean(0), w, np.full((8, 2), 0.01))
    if u.pooled:   # one dof for both; each axis keeps its own variance when that is the larger
        assert u.dof_lat == u.dof_lon and u.sigma_arcsec == max(u.sigma_lat_arcsec, u.sigma_lon_arcsec)
    # a pooled axis is never below its own estimate: the same data, not pooled, give no larger σ
    # on the axis with the larger scatter
    e = np.c_[np.linspace(-0.3, 0.3, 8), np.linspace(-0.25, 0.25, 8)[::-1]]
    w = e[::-1] * 0.9
    u = honest_sigma(e, w, np.full((8, 2), 0.01))
    assert u.pooled
    v = honest_sigma(e, w, np.full((8, 2), 0.01), anisotropy_alpha=1.01)     # never pooled
    assert not v.pooled
    assert u.pair_sigma_lat_arcsec == pytest.approx(v.pair_sigma_lat_arcsec)
    assert u.pair_sigma_lon_arcsec > v.pair_sigma_lon_arcsec
    assert u.sigma_lat_arcsec < v.sigma_lat_arcsec          # the pooled dof: a smaller t factor
    # noise-free pairs: never below the model floor; an assumed level is not averaged down
    u = honest_sigma(np.zeros((16, 2)), np.zeros((16, 2)), np.full((16, 2), 1e-5), systematic_arcsec=(2.0, 2.0))
    assert u.sigma_lat_arcsec >= 2.0 and u.sigma_lon_arcsec >= 2.0
    u = honest_sigma(np.zeros((16, 2)), np.zeros((16, 2)), np.full((16, 2), 1e-5))
    assert u.sigma_lat_arcsec >= MODEL_FLOOR_ARCSEC


def test_quiet_axis_of_an_anisotropic_session_is_not_held_by_the_prior():
    """4 pairs, 0.1″ latitude and 0.5″ longitude scatter, the within-pair dof shared by leverage
    as the frames share them (2.4 latitude, 3.6 longitude: 5.4 and 6.6 dof, 6 on average).  The
    F-test finds the axes different; the quiet axis yields to its data on the axes' mean dof, so
    its σ is the data's own Student-t bound, not the 0.25″ prior's (1.45 × that bound when it
    yielded only at 6 dof of its own).  The same in a pooled session (the prior held its axis
    with 5.4 dof there until 2026-12-25: 1.45 × the bound)."""
    s = np.array([1.0, -1.0, 1.0, -1.0])
    B = np.c_[0.1 * math.sqrt(3 / 4) * s, 0.5 * math.sqrt(3 / 4) * s[::-1]]
    W = np.c_[0.1 * math.sqrt(2.4 / 4) * s[[0, 0, 1, 1]], 0.5 * math.sqrt(3.6 / 4) * s[[0, 1, 1, 0]]]
    F = np.full((4, 2), 0.005)
    u = honest_sigma(B, W, F, within_dof=(2.4, 3.6))
    assert not u.pooled
    assert u.sigma_lat_arcsec <= 1.15 * u.data_bound_lat_arcsec, (u.sigma_lat_arcsec, u.data_bound_lat_arcsec)
    assert u.sigma_lat_arcsec >= u.data_bound_lat_arcsec
    # the same scatter on both axes: pooled, and the axis with 5.4 dof yields on the mean too
    Bi, Wi = np.c_[B[:, 0], B[:, 0][::-1]], np.c_[W[:, 0], W[:, 0][::-1]]
    v = honest_sigma(Bi, Wi, F, within_dof=(2.4, 3.6))
    assert v.pooled and v.sigma_lat_arcsec <= 1.15 * v.data_bound_lat_arcsec, (v.sigma_lat_arcsec, v.data_bound_lat_arcsec)


def test_dof_thresholds_are_met_within_rounding():
    """4 pairs' leverage dof sum to 2n − 2 = 6 only up to rounding (6 − 1.8e-15 in 14 % of the
    rendered 4-pair sessions): such a session is pooled, and an anisotropic one yields, exactly
    as one with 6."""
    s = np.array([1.0, -1.0, 1.0, -1.0])
    F = np.full((4, 2), 0.005)
    for B, W, pooled in [(np.c_[0.1 * s, 0.1 * s[::-1]], np.c_[0.1 * s[[0, 0, 1, 1]], 0.1 * s[[0, 1, 1, 0]]], True),
                         (np.c_[0.1 * s, 0.5 * s[::-1]], np.c_[0.1 * s[[0, 0, 1, 1]], 0.5 * s[[0, 1, 1, 0]]], False)]:
        exact = honest_sigma(B, W, F, within_dof=(3.0, 3.0))
        rounded = honest_sigma(B, W, F, within_dof=(3.0 - 1.8e-15, 3.0))     # (the quiet axis)
        assert exact.pooled is pooled and rounded.pooled is pooled and rounded.anisotropy_p is not None
        assert rounded.sigma_lat_arcsec == pytest.approx(exact.sigma_lat_arcsec, rel=1e-9)
        assert rounded.sigma_lon_arcsec == pytest.approx(exact.sigma_lon_arcsec, rel=1e-9)


def test_quiet_night_at_four_pairs_is_not_held_by_the_prior():
    """A quiet night (0.08″ per pair on both axes, a third of the prior's 0.25″), 4 pairs, the
    within-pair residuals made as dzc.solve makes them: the axis pixels of pairs turned by 45°
    steps, the common pixel fitted with damped weights, the dof shared by leverage.  Leverage puts
    one axis below 6 dof in practically every session (5.7–6.0); when that axis yielded only on its
    own dof, the prior held it: σ/RMS 1.69 on this test's draws (1.66 in bench_sigma_model.py
    --axis-fit), 1.35 now (1.32)."""
    from dzc.geometry import ARCSEC_PER_RAD
    from dzc.zenith import within_pair_arcsec

    rng = np.random.default_rng(11)
    n, sp = 4, 0.08
    F = np.full((n, 2), 0.017)
    M = []
    for k in range(n):                    # pair k's sensor turned by 45°·k, mirrored; 12.4″/px
        c, s_ = math.cos(math.radians(45 * k)), math.sin(math.radians(45 * k))
        M.append(np.array([[c, s_], [s_, -c]]) * 12.4 / ARCSEC_PER_RAD)
    err, sig = [], []
    for _ in range(1500):
        e = rng.normal(0, math.hypot(sp, 0.017), (n, 2))
        m = e.mean(axis=0)
        eps = rng.normal(0, math.hypot(sp, 0.017), (n, 2)) / ARCSEC_PER_RAD
        P = [np.linalg.solve(mk, x) + 512.0 for mk, x in zip(M, eps)]
        w, dof = within_pair_arcsec(M, P, None, e - m, F)
        u = honest_sigma(e - m, w, F, within_dof=dof)
        err.append(m)
        sig.append((u.sigma_lat_arcsec, u.sigma_lon_arcsec))
    err, sig = np.array(err), np.array(sig)
    ratio = sig.mean(axis=0) / np.sqrt(np.mean(err ** 2, axis=0))
    assert np.all(ratio < 1.45), ratio            # 1.66 with the old rule
    assert np.mean(np.abs(err) > 3 * sig) < 0.01


def test_within_pair_residuals_measure_the_pair_variance():
    """The axis pixels' scatter, mapped to the sky, has the variance of the pairs' axis errors."""
    rng = np.random.default_rng(7)
    scale = 12.4 / 206264.8
    out = []
    for _ in range(300):
        M, P = [], []
        for k in range(8):
            a = math.radians(45 * (k % 4))
            R = scale * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
            d = rng.normal(0, 0.2 / 206264.8, 2)         # (δd_j − δd_i)/2 on the sky
            M.append(R)
            P.append(np.array([500.0, 480.0]) + np.linalg.solve(R, d))
        r = within_pair_residuals(M, P) * 206264.8
        out.append(np.sum(r ** 2, axis=0) / 7)
    assert np.sqrt(np.mean(out, axis=0)) == pytest.approx([0.2, 0.2], rel=0.05)


def test_within_pair_residuals_keep_a_noisy_axis_out_of_the_quiet_one():
    """Timing errors are in longitude only: with the pairs' sensors turned by 45° steps, an
    unweighted common pixel carried them into the latitude residuals (at 4 pairs, 0.7″ / 0.18″
    noise read 0.64″ / 0.33″); weighted per axis, each axis keeps its own scatter."""
    rng = np.random.default_rng(11)
    for n, tol in ((4, 0.25), (8, 0.12), (16, 0.08)):
        out = []
        for _ in range(1500):
            M = [np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
                 for a in np.radians(45.0 * (np.arange(n) % 4))]
            e = np.c_[rng.normal(0, 0.7, n), rng.normal(0, 0.18, n)]      # (east, north)
            P = [np.linalg.solve(m, ek) for m, ek in zip(M, e)]
            out.append(np.sum(within_pair_residuals(M, P) ** 2, axis=0) / (n - 1))
        rms = np.sqrt(np.mean(out, axis=0))
        assert rms == pytest.approx([0.7, 0.18], rel=tol), (n, rms)


def test_within_pair_weights_do_not_collapse_an_axis():
    """Weighted by their own variance alone, the residuals feed back on their weights: at 4 pairs
    the axis that starts quieter is fitted closer and reads quieter still (8 % of isotropic draws
    below 0.1 of the true variance; a χ² with 3 dof gives 1.7 %).  Damped by the pairs' scatter
    between them and the prior (``other_ss_rad2``), as dzc.solve does, the low tail is near the
    χ²'s and the quiet axis of an anisotropic night is not inflated (issue 13: an anisotropic
    session's 4-pair σ was 3σ short in 1.8 % of 334 rendered subsets)."""
    rng = np.random.default_rng(5)
    n, rad = 4, 206264.8
    M = [np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]) / rad for a in np.radians(45.0 * np.arange(n))]
    for se, sn in ((0.18, 0.18), (0.36, 0.085)):        # (east, north) per-pair σ, arcsec
        own, damped = [], []
        for _ in range(1500):
            e = np.c_[rng.normal(0, se, n), rng.normal(0, sn, n)]
            b = np.c_[rng.normal(0, se, n), rng.normal(0, sn, n)]     # the between-pair scatter: independent
            b -= b.mean(axis=0)
            P = [np.linalg.solve(m, ek / rad) for m, ek in zip(M, e)]
            damping = within_weight_damping(b[:, ::-1], np.zeros((n, 2)))   # (lat, lon) in, as dzc.solve
            for out, kw in ((own, {}), (damped, {"other_ss_rad2": damping})):
                r, d = within_pair_residuals(M, P, return_dof=True, **kw)
                out.append(np.sum((r * rad) ** 2, axis=0) / d / np.array([se, sn]) ** 2)
        own, damped = np.array(own), np.array(damped)
        low_own, low_damped = np.mean(own < 0.1, axis=0), np.mean(damped < 0.1, axis=0)
        if se == sn:      # isotropic: the own weights collapse an axis 8 % of the time, damped ~2.4 %
            assert low_own.max() > 0.06 and low_damped.max() < 0.035, (low_own, low_damped)
        else:             # the noisy east axis read far too quiet: 3.5 % → ~2.0 %
            assert low_own[0] > 0.03 and low_damped[0] < 0.025, (low_own, low_damped)
        # and no axis' variance biased by more than 20 % on average (the own weights: the quiet
        # axis of the anisotropic night 1.5 ×)
        assert np.mean(damped, axis=0) == pytest.approx([1.0, 1.0], abs=0.2), np.mean(damped, axis=0)


def test_within_pair_dof_by_leverage():
    """A noisy and a quiet axis: the common pixel is fixed by the quiet one, so the noisy axis'
    residuals keep nearly n dof (n − 1 for both read its scatter 15 % high at 4 pairs)."""
    rng = np.random.default_rng(12)
    n = 4
    out, dofs = [], []
    for _ in range(1500):
        M = [np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
             for a in np.radians(45.0 * (np.arange(n) % 4))]
        e = np.c_[rng.normal(0, 0.7, n), rng.normal(0, 0.18, n)]      # (east, north)
        r, dof = within_pair_residuals(M, [np.linalg.solve(m, ek) for m, ek in zip(M, e)], return_dof=True)
        assert dof.sum() == pytest.approx(2 * n - 2)
        out.append(np.sum(r ** 2, axis=0) / dof)
        dofs.append(dof)
    assert np.mean(dofs, axis=0)[0] > 3.5 and np.mean(dofs, axis=0)[1] < 2.5
    rms = np.sqrt(np.mean(out, axis=0))
    assert rms[0] == pytest.approx(0.7, rel=0.05)
    # the quiet axis is over-estimated (0.21″ for 0.18″: the noisy axis' leakage through p̄ is
    # still in its residuals; README, "Is σ honest?"), never under-estimated
    assert 0.18 <= rms[1] <= 0.24
    # equal axes: n − 1 each
    M = [np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]) for a in np.radians([0, 45, 90, 135])]
    _, dof = within_pair_residuals(M, [np.zeros(2)] * 3 + [np.ones(2)], return_dof=True)
    assert dof.sum() == pytest.approx(6)


def test_tilt_check_sees_a_reversed_sign_and_a_stuck_meter():
    rng = np.random.default_rng(5)
    scale = 12.4 / 206264.8
    n = 8
    M = [scale * np.eye(2) * (1 if k % 2 else -1) for k in range(n)]
    t = rng.normal(0, 0.3, (n, 2)) / 206264.8          # the pairs' mean tilts (they wobble)
    v = rng.normal(0, 0.3, (n, 2)) / 206264.8          # half the tilt differences within the pairs
    noise = lambda: rng.normal(0, 0.05, (n, 2)) / 206264.8  # noqa: E731
    A = t + noise()                                     # the astrometric axis follows the true tilt
    P = np.array([np.linalg.solve(M[k], -v[k] + noise()[k]) for k in range(n)]) + 500.0
    g, sg, dof = tilt_gain(A, t, M, P, v)
    assert g == pytest.approx(1.0, abs=0.15) and check_tilt_readings(rng.normal(0, 1, (16, 2)), g, sg, dof).ok
    g, sg, dof = tilt_gain(A, -t, M, P, -v)           # readings with the sign reversed
    chk = check_tilt_readings(rng.normal(0, 1, (16, 2)), g, sg, dof)
    assert g == pytest.approx(-1.0, abs=0.15) and not chk.ok and "reversed sign" in chk.reason
    chk = check_tilt_readings(np.tile([1.2, -0.4], (16, 1)), None, None, 0)
    assert not chk.ok and "stuck" in chk.reason
    # a gain below 0 that is not −1 (a zero drifting 1.5" in the session gave −0.23 ± 0.12) is no reversed sign
    chk = check_tilt_readings(rng.normal(0, 1, (16, 2)), -0.23, 0.12, 20)
    assert not chk.ok and "reversed" not in chk.reason and "drifting zero" in chk.reason


def test_a_tilt_that_stays_the_same_cannot_be_checked():
    """A constant tilt moves the axis and the readings by constants: reversed readings fit as well."""
    chk = check_tilt_readings(np.random.default_rng(1).normal(0, 1, (16, 2)), -0.37, 0.96, 18)
    assert chk.ok and not chk.checked and chk.to_dict()["checked"] is False
    chk = check_tilt_readings(np.random.default_rng(1).normal(0, 1, (16, 2)), 0.98, 0.05, 18)
    assert chk.ok and chk.checked


# --------------------------------------------------------------------------- rendered sessions

@pytest.fixture(scope="module")
def session(typical_session):
    """A realistic small-preset session with the typical detector defects (tests/conftest.py)."""
    return typical_session


def _copy(src, dst, edit=None, names=None):
    dst.mkdir(parents=True, exist_ok=True)
    for p in sorted(src.glob("frame_*.fits")):
        if names is not None and p.name not in names:
            continue
        q = dst / p.name
        shutil.copy(p, q)
        if edit is not None:
            with fits.open(q, mode="update") as hdul:
                edit(hdul[0].header)
    return dst


def test_one_pair_is_honest(session, one_pair_files):
    _, truth = session
    r = solve_session(one_pair_files, workers=1).to_dict()
    assert r["pairs_used"] == 1 and within_3_sigma(r, truth)
    # the a-priori per-pair σ with its 2.5 dof: no formal 0.015" any more
    assert r["sigma_latitude_arcsec"] > 0.5 and r["uncertainty"]["pairs"] == 1
    assert any("only 1 opposite pair" in w for w in r["warnings"])


def test_two_and_three_pairs_are_honest(session):
    d, truth = session
    for names in (["frame_000.fits", "frame_004.fits", "frame_001.fits", "frame_005.fits"],
                  ["frame_008.fits", "frame_012.fits", "frame_009.fits", "frame_013.fits", "frame_010.fits", "frame_014.fits"]):
        r = solve_session([str(d / n) for n in names], workers=1).to_dict()
        assert within_3_sigma(r, truth), (names, err_arcsec(r, truth), r["sigma_latitude_arcsec"])


def test_full_session_sigma_is_measured(session):
    d, truth = session
    r = solve_session(d, workers=1).to_dict()
    assert within_3_sigma(r, truth)
    u = r["uncertainty"]
    # both estimates of the per-pair scatter are there, each with 7 dof, and they agree
    assert u["between_pairs"]["dof"] == 7 and u["within_pairs"]["dof"] == 7
    for ax in ("latitude", "longitude"):
        b, w = u["between_pairs"][f"s_{ax}_arcsec"], u["within_pairs"][f"s_{ax}_arcsec"]
        assert 0.3 < b / w < 3.0
    # realistic image motion (0.25" per frame): σ is neither formal nor huge
    assert 0.03 < r["sigma_latitude_arcsec"] < 0.2
    assert r["tilt"]["check"]["ok"] and r["tilt"]["source"] == "header"
    # the axis wobbles (0.3" per frame): the readings were checked, no warning about them
    assert r["tilt"]["check"]["checked"] and not any("could not be checked" in w for w in r["warnings"])


def test_missing_tilt_refuses_or_counts_the_assumed_level(session, tmp_path):
    d, truth = session

    def strip(h):
        del h["TILTX"], h["TILTY"]

    s = _copy(d, tmp_path / "notilt", strip)
    with pytest.raises(SolveError, match="no TILTX/TILTY.*--assume-level"):
        solve_session(s, workers=1)
    assert main(["solve", str(s), "-o", str(tmp_path / "r.json")]) == 2
    assert not (tmp_path / "r.json").exists()
    r = solve_session(s, workers=1, assume_level_arcsec=5.0).to_dict()
    # the axis is 4.7" off the plumb line: inside the assumed 5" (σ per axis)
    assert r["sigma_latitude_arcsec"] >= 5.0 and within_3_sigma(r, truth)
    assert r["tilt"]["source"] == "assumed level" and r["tilt"]["pairs_corrected"] == 0


@pytest.mark.parametrize("kind", ["reversed", "stuck"])
def test_wrong_tilt_readings_are_caught(session, tmp_path, kind):
    d, truth = session

    def edit(h):
        if kind == "reversed":
            h["TILTX"], h["TILTY"] = -h["TILTX"], -h["TILTY"]
        else:
            h["TILTX"], h["TILTY"] = 1.25, -0.5

    s = _copy(d, tmp_path / kind, edit)
    with pytest.raises(SolveError, match="reversed sign" if kind == "reversed" else "stuck"):
        solve_session(s, workers=1)
    r = solve_session(s, workers=1, assume_level_arcsec=6.0).to_dict()
    assert within_3_sigma(r, truth) and not r["tilt"]["check"]["ok"]
    assert any("tilt readings not used" in w for w in r["warnings"])


def test_unchecked_tilt_readings_are_named(clean_session, tmp_path):
    """Without wobble the tilt check cannot tell reversed readings from right ones (both fit): the
    result says that Φ, Λ rely on the meter's signs and by how much (twice the correction)."""
    d, truth = clean_session

    def reverse(h):
        h["TILTX"], h["TILTY"] = -h["TILTX"], -h["TILTY"]

    for folder, right in ((d, True), (_copy(d, tmp_path / "reversed", reverse), False)):
        r = solve_session(folder, workers=1).to_dict()
        assert r["tilt"]["check"]["ok"] and not r["tilt"]["check"]["checked"]
        w = [w for w in r["warnings"] if "could not be checked" in w]
        assert len(w) == 1 and "reversed signs" in w[0], r["warnings"]
        size = float(w[0].split("moved the plumb line by ")[1].split("″")[0])
        assert size == pytest.approx(4.7, abs=0.1)      # the simulated axis tilt, (4.0, −2.5)″
        assert within_3_sigma(r, truth) == right
        if not right:    # the warning's bound holds
            assert max(abs(e) for e in err_arcsec(r, truth)) <= 2 * size + 0.05
    # a determined tiltmeter calibration has checked the meter's signs and axes: no warning
    ins = tmp_path / "instrument.json"
    ins.write_text(json.dumps({"format": "dzc-instrument", "format_version": 1,
                               "tiltmeter": {"determined": True, "matrix": [[1.0, 0.0], [0.0, 1.0]]}}))
    r = solve_session(d, workers=1, instrument=str(ins)).to_dict()
    assert not r["tilt"]["check"]["checked"] and not any("could not be checked" in w for w in r["warnings"])
    assert within_3_sigma(r, truth)


def test_two_nights_in_one_folder_are_two_sessions(session, tmp_path):
    d, truth1 = session
    both = _copy(d, tmp_path / "both")
    d2 = tmp_path / "night2"
    truth2 = simulate_session(d2, SimConfig.preset("small", seed=22, defects="typical", xi_arcsec=10.0, eta_arcsec=2.0,
                                                   start_utc="2025-10-16T15:00:00.000"))
    for p in sorted(d2.glob("frame_*.fits")):
        shutil.copy(p, both / p.name.replace("frame_", "night2_"))
    with pytest.raises(SolveError, match=r"form 2 sessions.*gap of 2\d.\d h"):
        solve_session(both, workers=1)
    res = solve_sessions(both, workers=1)
    assert [r.data["part"]["index"] for r in res] == [1, 2]
    for r, t in zip(res, (truth1, truth2)):
        d_ = r.to_dict()
        assert d_["part"]["frames"] == 16 and within_3_sigma(d_, t)
        assert d_["xi_arcsec"] == pytest.approx(t["xi_arcsec"], abs=3 * d_["sigma_latitude_arcsec"])
        assert any("form 2 sessions" in w for w in d_["warnings"])
    # the CLI solves each and says so; --one-session refuses
    out = tmp_path / "res.json"
    assert main(["solve", str(both), "-o", str(out), "--quiet"]) == 0
    assert (tmp_path / "res-1.json").exists() and (tmp_path / "res-2.json").exists() and not out.exists()
    assert main(["solve", str(both), "-o", str(out), "--one-session"]) == 2
    # a --max-gap longer than the gap joins them (the user's choice)
    one = solve_sessions(both, workers=1, max_gap_s=30 * 3600)
    assert len(one) == 1 and one[0].data["part"]["of"] == 1


@pytest.mark.parametrize("change,why", [({"optical_offset_x_arcmin": 4.5}, "pixel jumps"),
                                        ({"tilt_zero_x_arcsec": 6.5}, "zero offset jumps")])
def test_a_changed_set_up_without_a_gap_splits(tmp_path, change, why):
    """The camera moved in its mount, or the tiltmeter was re-zeroed, between two cycles."""
    a = tmp_path / "a"
    b = tmp_path / "b"
    base = dict(seed=31, xi_arcsec=3.0, eta_arcsec=-4.0, image_motion_arcsec=0.1)
    ta = simulate_session(a, SimConfig.preset("small", **base))
    tb = simulate_session(b, SimConfig.preset("small", **{**base, "seed": 32}, **change,
                                              start_utc="2025-10-15T14:06:00.000"))
    both = _copy(a, tmp_path / "both")
    for p in sorted(b.glob("frame_*.fits")):
        shutil.copy(p, both / p.name.replace("frame_", "later_"))
    res = solve_sessions(both, workers=1)
    assert len(res) == 2
    assert why in res[1].data["part"]["begins"] and res[1].data["part"]["first_frame"] == "later_000.fits"
    for r, t in zip(res, (ta, tb)):
        assert within_3_sigma(r.to_dict(), t)


def test_a_glitch_of_one_reading_is_no_set_up_change():
    """The set-up split looks for a step in the pairs' series, not for one value far off: a
    glitch at the end of a short side made a 'step' of half its size (solve._change_point)."""
    from dzc.solve import _change_point

    rng = np.random.default_rng(3)
    Z = np.array([1.5, -0.8]) + rng.normal(0, 0.03, (8, 2))
    glitch = Z.copy()
    glitch[1, 0] += 5.0
    assert _change_point(glitch, 2.0) is None
    for at in (2, 4, 6):
        step = Z.copy()
        step[at:, 0] += 5.0
        cp = _change_point(step, 2.0)
        assert cp is not None and cp[1] == at and cp[0] == pytest.approx(5.0, abs=0.2)


def test_one_wrong_reading_or_encoder_value(session, tmp_path):
    """One frame's TILTX 10" off: its pair is rejected (not a re-zeroed meter splitting the
    session); one frame's ROTATANG 45° off: paired by its plate's turn, with a warning; a frame
    missing: its partner is named as unpaired."""
    d, truth = session

    def glitch(h):
        h["TILTX"] = h["TILTX"] + 10.0

    r = solve_session(_one_edited(d, tmp_path / "tilt", "frame_001.fits", glitch), workers=1).to_dict()
    assert r["part"]["of"] == 1 and r["part"]["begins"] is None and len(r["pairs"]) == 8
    assert [p["frames"] for p in r["pairs"] if not p["used"]] == [["frame_001.fits", "frame_005.fits"]]
    assert within_3_sigma(r, truth)

    def encoder(h):
        h["ROTATANG"] = (h["ROTATANG"] + 45.0) % 360.0

    r = solve_session(_one_edited(d, tmp_path / "rot", "frame_001.fits", encoder), workers=1).to_dict()
    assert r["pairs_used"] == 8 and within_3_sigma(r, truth)
    [w] = [w for w in r["warnings"] if "ROTATANG" in w]
    assert "frame_001.fits (ROTATANG 90.0°, its plate 45.0°)" in w and "paired by the plates' turn" in w
    assert ["frame_001.fits", "frame_005.fits"] in [p["frames"] for p in r["pairs"]]
    # a frame missing: its partner is named
    r = solve_session(_copy(d, tmp_path / "missing", names={f"frame_{k:03d}.fits" for k in range(16)} - {"frame_005.fits"}),
                      workers=1).to_dict()
    assert r["pairs_used"] == 7 and within_3_sigma(r, truth)
    [w] = [w for w in r["warnings"] if "without an opposite frame" in w]
    assert w.startswith("1 frame(s)") and w.endswith("frame_001.fits (ROTATANG 45.0°)")


def _one_edited(src, dst, name, edit):
    _copy(src, dst)
    with fits.open(dst / name, mode="update") as hdul:
        edit(hdul[0].header)
    return dst


def test_header_position_two_degrees_off(session, tmp_path):
    d, truth = session

    def shift(h):
        h["SITELAT"] = h["SITELAT"] + 2.0

    s = _copy(d, tmp_path / "off", shift)
    r = solve_session(s, workers=1).to_dict()
    assert r["xi_arcsec"] is None and r["eta_arcsec"] is None
    assert within_3_sigma(r, truth)
    assert any("not reported" in w and "SITELAT" in w and "Φ, Λ stand" in w for w in r["warnings"])


def test_longitude_step_finds_a_step_not_noise_or_a_drift():
    from dzc.solve import longitude_step

    rng = np.random.default_rng(7)
    false = sum(longitude_step(rng.normal(0, 1, 8)) is not None for _ in range(3000))
    assert false <= 12                                  # CLOCK_STEP_ALPHA 1e-3 (3 expected)
    d = rng.normal(0, 0.1, 8)
    d[5:] -= 1.5
    step, k = longitude_step(d)
    assert k == 5 and step == pytest.approx(-1.5, abs=0.2)
    assert longitude_step(rng.normal(0, 0.1, 16) + np.linspace(0, 1.5, 16)) is None   # a drift
    assert longitude_step(d[:4]) is None                # too few pairs to tell


def test_a_clock_that_jumps_mid_session(session, tmp_path):
    """The second cycle's time stamps 0.2 s late (a clock stepped): its four pairs' longitudes
    are 0.2 s × 15.04″ × cos φ off.  The step is found and named as the time it equals, and σ of
    Λ includes half of it: the result is within 3σ (it was at the edge, 3.0σ, on the
    independent session)."""
    import re
    from astropy.time import Time, TimeDelta

    d, truth = session

    def late(h):
        h["DATE-OBS"] = (Time(h["DATE-OBS"], scale="utc") + TimeDelta(0.2, format="sec")).isot

    dst = _copy(d, tmp_path / "jump")
    for k in range(8, 16):
        with fits.open(dst / f"frame_{k:03d}.fits", mode="update") as hdul:
            late(hdul[0].header)
    r = solve_session(dst, workers=1).to_dict()
    w = next(w for w in r["warnings"] if "longitudes step" in w)
    m = re.search(r"step by ([+-][0-9.]+)″ from the pair of frame_008.fits on \(as time stamps ([+-][0-9.]+) s late", w)
    assert m, w
    assert 0.15 < float(m.group(2)) < 0.25
    assert r["sigma_longitude_arcsec"] >= abs(float(m.group(1))) / 2
    assert within_3_sigma(r, truth)


def test_gps_time_stamps_show_as_a_clock_error_in_the_warning(session, tmp_path):
    """DATE-OBS in GPS time (UTC + 18 s): Λ moves by −ω·18 s (η by ~−135″·cos φ … beyond 120″),
    Φ does not; the warning names the clock error that makes the longitude difference, with its
    sign (a late time stamp makes Λ smaller)."""
    import re
    from astropy.time import Time, TimeDelta

    d, truth = session

    def gps(h):
        h["DATE-OBS"] = (Time(h["DATE-OBS"], scale="utc") + TimeDelta(18.0, format="sec")).isot

    r = solve_session(_copy(d, tmp_path / "gps", gps), workers=1).to_dict()
    assert r["xi_arcsec"] is None
    assert abs(r["astronomical_latitude_deg"] - truth["astronomical_latitude_deg"]) * 3600 < 3 * r["sigma_latitude_arcsec"]
    w = next(w for w in r["warnings"] if "not reported" in w)
    m = re.search(r"time stamps ([+-][0-9.]+) s off", w)
    assert m and "longitude alone" in w and "Λ is wrong as well" in w, w
    assert 17.0 < float(m.group(1)) < 19.5        # 18 s, give or take the session's own η / (ω cos φ)


def test_a_focal_length_off_in_the_header_is_named(session, tmp_path):
    """FOCALLEN 4 % long: the plates still fit (the identification holds to ±6 %), the result is
    right and a warning gives the focal length the plates find; 10 % long: a refusal whose line
    names the plate scale it assumed."""
    from dzc.solve import SCALE_WARN_FRACTION

    d, truth = session
    f0 = fits.getheader(next(d.glob("frame_*.fits")))["FOCALLEN"]

    def longer(factor):
        return lambda h: h.__setitem__("FOCALLEN", h["FOCALLEN"] * factor)

    r = solve_session(_copy(d, tmp_path / "f4", longer(1.04)), workers=1).to_dict()
    assert within_3_sigma(r, truth)
    w = [w for w in r["warnings"] if w.startswith("the plate scale is")]
    assert len(w) == 1 and "+4.0%" in w[0], r["warnings"]
    assert f"focal length is {f0:.1f} mm" in w[0]
    assert SCALE_WARN_FRACTION < 0.04
    r = solve_session(d, workers=1).to_dict()
    assert not any(w.startswith("the plate scale is") for w in r["warnings"])
    with pytest.raises(SolveError, match=r"its plate scale, [0-9.]+\"/px of FOCALLEN and XPIXSZ, to ±6%"):
        solve_session(_copy(d, tmp_path / "f10", longer(1.10)), workers=1, blind=False)


def test_max_deflection_option(session, tmp_path):
    d, truth = session
    r = solve_session(d, workers=1, max_deflection_arcsec=3.5).to_dict()   # |η| = 4" here
    assert r["xi_arcsec"] is None and any("--max-deflection" in w for w in r["warnings"])


def test_timing_jitter_gives_a_larger_longitude_sigma(tmp_path):
    d = tmp_path / "jitter"
    truth = simulate_session(d, SimConfig.preset("small", seed=41, n_frames=32, timing_jitter_s=0.08,
                                                 image_motion_arcsec=0.1))
    r = solve_session(d, workers=1).to_dict()
    assert within_3_sigma(r, truth)
    assert r["sigma_longitude_arcsec"] > 2 * r["sigma_latitude_arcsec"] and r["sigma_arcsec"] is None
    assert any("latitude and longitude" in w for w in r["warnings"])
    # a long occupation: the per-cycle time series
    assert len(r["cycles"]) == 2 and all(c["pairs_used"] >= 7 for c in r["cycles"])
    for c in r["cycles"]:
        assert within_3_sigma(c, truth)


def test_noise_free_sigma_has_a_floor(clean_session):
    d, truth = clean_session
    r = solve_session(d, workers=1).to_dict()
    assert r["sigma_latitude_arcsec"] >= MODEL_FLOOR_ARCSEC and within_3_sigma(r, truth)
    json.dumps(r)


def test_a_stray_frame_after_a_gap_is_not_a_session(session, tmp_path):
    d, truth = session
    s = _copy(d, tmp_path / "stray")

    def later(h):
        h["DATE-OBS"] = "2025-10-15T15:30:00.000"

    _copy(d, tmp_path / "stray_src", later, names={"frame_000.fits"})
    shutil.copy(tmp_path / "stray_src" / "frame_000.fits", s / "frame_099.fits")
    r = solve_session(s, workers=1).to_dict()
    assert r["part"]["of"] == 1 and r["part"]["frames"] == 16 and within_3_sigma(r, truth)
    assert any("frame_099.fits not used" in w for w in r["warnings"])
