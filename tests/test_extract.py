"""Tests of dzc.extract and ``dzc extract`` (small synthetic frames, known truth)."""
from __future__ import annotations

import math
import re

import numpy as np
import pytest
from scipy.special import erf

from dzc.errors import DzcError, FrameError
from dzc.extract import (FLAG_BLENDED, FLAG_EDGE, FLAG_SATURATED, FLAG_SUSPECT, STAR_DTYPE,
                         estimate_background, extract, flag_names)

SIG = 3.0 / 2.3548  # FWHM 3 px


def star(img, x, y, flux, sigma=SIG):
    """Add a pixel-integrated Gaussian (origin 0: pixel centres at integers)."""
    H, W = img.shape
    k = 1.0 / (math.sqrt(2.0) * sigma)
    xi = np.arange(W)
    yi = np.arange(H)
    ex = 0.5 * (erf((xi + 0.5 - x) * k) - erf((xi - 0.5 - x) * k))
    ey = 0.5 * (erf((yi + 0.5 - y) * k) - erf((yi - 0.5 - y) * k))
    img += flux * np.outer(ey, ex)


def frame(stars=(), shape=(128, 160), sky=1000.0, gain=2.0, rn_adu=4.0, seed=0, dtype=np.uint16, sat=65535):
    rng = np.random.default_rng(seed)
    img = np.full(shape, sky, float)
    for x, y, f in stars:
        star(img, x, y, f)
    img = rng.poisson(img * gain) / gain + rng.normal(0, rn_adu, shape)
    img = np.clip(img, 0, sat)
    if np.dtype(dtype).kind in "ui":
        img = np.round(img)
    return img.astype(dtype)


def nearest(stars, x, y):
    d = np.hypot(stars["x_px"] - x, stars["y_px"] - y)
    i = int(np.argmin(d)) if d.size else -1
    return (stars[i], d[i]) if i >= 0 else (None, np.inf)


def test_dtype_and_sorting():
    img = frame([(40.3, 50.7, 20000), (100.6, 80.2, 60000), (130.1, 30.9, 8000)])
    s = extract(img)
    assert s.dtype == STAR_DTYPE
    assert s.size == 3
    assert np.all(np.diff(s["flux"]) <= 0)
    assert s["flags"].tolist() == [0, 0, 0]


def test_centroid_accuracy_and_origin():
    rng = np.random.default_rng(5)
    truth = [(rng.uniform(15, 145), rng.uniform(15, 113), 30000.0) for _ in range(6)]
    # keep them apart
    truth = [t for i, t in enumerate(truth) if all(math.hypot(t[0] - u[0], t[1] - u[1]) > 12 for u in truth[:i])]
    errs, sig = [], []
    for seed in range(4):
        s = extract(frame(truth, seed=seed), gain_e_per_adu=2.0)
        for x, y, _ in truth:
            m, d = nearest(s, x, y)
            assert d < 0.2
            errs.append((m["x_px"] - x, m["y_px"] - y))
            sig.append((m["sigma_x_px"], m["sigma_y_px"]))
    errs = np.array(errs)
    sig = np.array(sig)
    # errors consistent with the stated uncertainties (~0.01 px here); 48 values: RMS(error/σ) 1.01
    # measured (± 0.10), largest |error/σ| 2.4, largest σ 0.0103 px (were: 1.6, 5σ + 0.002 px, 0.03 px).
    # The statistics with many stars and the Cramér-Rao bound: test_centroid_error_at_the_cramer_rao_bound
    assert np.all(np.abs(errs) < 4 * sig)
    assert np.sqrt(np.mean((errs / sig) ** 2)) < 1.35
    assert np.max(sig) < 0.015


# ------------------------------------------------------------ centroid statistics (CRB, bias)
# Many isolated stars of known sub-pixel position, rendered here (not by dzc's simulator): a
# pixel-integrated Gaussian PSF (FWHM 3 px), sky 1000 ADU, gain 2 e/ADU, read noise 4 ADU, Poisson
# + Gaussian noise, float pixels; 24 x 24 stars per 1024² frame (≥ 34 px apart: isolated), flux
# log-uniform 2200-15000 ADU = matched-filter SNR 20-105.  12 frames: 6912 stars.
#   * error / CRB per axis: the relative standard error of an RMS over N values is 1/sqrt(2N) =
#     0.0085 here: a 10 % difference is 12 standard errors, and the limits 0.95 and 1.10 (README:
#     0.99-1.09) are 6 and 12 standard errors from the measured 1.00.
#   * bias: the CRB-weighted mean error per axis has the standard error 1/sqrt(Σ CRB⁻²) ≈ 0.00036 px
#     (unweighted: 0.047 px rms / sqrt(6912) = 0.00057 px), so a bias of 0.002 px is 5.5 SE.
#     (4000 stars gave 0.00048 px and once +0.0012 px, 2.5 SE, by chance: hence 6912.)
#   * a pixel-phase (S-curve) bias averages out of the mean: its sin(2π phase) amplitude is fitted
#     separately (standard error ≈ 0.0005 px).
_C_SIG = 3.0 / 2.3548
_C_SKY, _C_GAIN, _C_RN = 1000.0, 2.0, 4.0
_C_GRID, _C_HALF, _C_SIZE = 24, 10, 1024


def _gauss_1d(c: float, n: int, sigma: float):
    """A pixel-integrated unit 1-D Gaussian centred at c on pixels 0..n-1 (centres at integers) and
    its derivatives by c and by sigma."""
    i = np.arange(n)
    k = 1.0 / (math.sqrt(2.0) * sigma)
    a, b = (i + 0.5 - c) * k, (i - 0.5 - c) * k
    ga, gb = np.exp(-a * a) / math.sqrt(math.pi), np.exp(-b * b) / math.sqrt(math.pi)
    return 0.5 * (erf(a) - erf(b)), -(ga - gb) * k, -(ga * a - gb * b) / sigma


def _crb_frame(rng):
    """One frame of isolated stars; their true x, y, the CRB of x and y, and the matched-filter SNR."""
    g = (np.arange(_C_GRID) + 0.5) * (_C_SIZE / _C_GRID)
    X, Y = np.meshgrid(g, g)
    x = X.ravel() + rng.uniform(-4, 4, X.size)
    y = Y.ravel() + rng.uniform(-4, 4, X.size)
    flux = np.exp(rng.uniform(math.log(2200.0), math.log(15000.0), X.size))
    img = np.full((_C_SIZE, _C_SIZE), _C_SKY)
    crb, snr = np.zeros((x.size, 2)), np.zeros(x.size)
    n = 2 * _C_HALF + 1
    for j in range(x.size):
        x0, y0 = int(round(x[j])) - _C_HALF, int(round(y[j])) - _C_HALF
        px, dpx, spx = _gauss_1d(x[j] - x0, n, _C_SIG)
        py, dpy, spy = _gauss_1d(y[j] - y0, n, _C_SIG)
        mu = flux[j] * np.outer(py, px)
        img[y0:y0 + n, x0:x0 + n] += mu
        # Fisher information of (x, y, flux, sigma), the parameters dzc fits (background known):
        # sum over pixels of dμ/dθ_a dμ/dθ_b / var, var = Poisson (in ADU²) + read noise²
        var = (_C_SKY + mu) / _C_GAIN + _C_RN ** 2
        D = np.stack([flux[j] * np.outer(py, dpx), flux[j] * np.outer(dpy, px), np.outer(py, px),
                      flux[j] * (np.outer(spy, px) + np.outer(py, spx))]).reshape(4, -1)
        fisher = (D / var.ravel()) @ D.T
        crb[j] = np.sqrt(np.diag(np.linalg.inv(fisher))[:2])
        snr[j] = flux[j] / math.sqrt(np.linalg.inv(fisher[:3, :3])[2, 2])
    img = rng.poisson(img * _C_GAIN) / _C_GAIN + rng.normal(0.0, _C_RN, img.shape)
    return img, x, y, crb, snr


@pytest.fixture(scope="module")
def crb_stars():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(20240515)
    rec = {k: [] for k in ("err", "crb", "sig", "snr", "phase", "flags")}
    n_true = n_missed = 0
    spurious: list[float] = []
    for _ in range(12):
        img, x, y, crb, snr = _crb_frame(rng)
        s = extract(img, gain_e_per_adu=_C_GAIN)
        d, i = cKDTree(np.c_[s["x_px"], s["y_px"]]).query(np.c_[x, y])
        ok = d < 1.0
        n_true += x.size
        n_missed += int(np.count_nonzero(~ok))
        d_det = cKDTree(np.c_[x, y]).query(np.c_[s["x_px"], s["y_px"]])[0]
        spurious += d_det[d_det >= 1.0].tolist()    # detections ≥ 1 px from every true star
        m = s[i[ok]]
        rec["err"].append(np.c_[m["x_px"] - x[ok], m["y_px"] - y[ok]])
        rec["crb"].append(crb[ok])
        rec["sig"].append(np.c_[m["sigma_x_px"], m["sigma_y_px"]])
        rec["snr"].append(snr[ok])
        rec["phase"].append(np.c_[x[ok] - np.round(x[ok]), y[ok] - np.round(y[ok])])
        rec["flags"].append(m["flags"])
    out = {k: np.concatenate(v) for k, v in rec.items()}
    out.update(n_true=n_true, n_missed=n_missed, spurious_dist_px=np.array(spurious))
    return out


def test_crb_stars_all_found_none_spurious(crb_stars):
    c = crb_stars
    sp = c["spurious_dist_px"]
    print(f"\n{c['n_true']} stars, SNR {c['snr'].min():.1f}-{c['snr'].max():.1f}: missed {c['n_missed']}, "
          f"spurious {sp.size} ({sp.round(1)} px from the nearest star), flagged {np.count_nonzero(c['flags'])}")
    assert c["n_true"] == 6912 and 19 < c["snr"].min() and c["snr"].max() < 110
    assert c["n_missed"] == 0                       # SNR ≥ 20, isolated: every star
    # spurious: only the rare noise peak past the 5σ threshold in 12.6 Mpx (3 measured, 15-21 px from
    # any star), never a star measured twice or split
    assert sp.size <= 8 and (sp.size == 0 or sp.min() > 6.0), sp
    assert np.count_nonzero(c["flags"]) == 0        # isolated, unsaturated, off the edges


def test_centroid_error_at_the_cramer_rao_bound(crb_stars):
    z = crb_stars["err"] / crb_stars["crb"]
    ratio = np.sqrt(np.mean(z ** 2, axis=0))
    stated = np.sqrt(np.mean((crb_stars["err"] / crb_stars["sig"]) ** 2, axis=0))
    sig_over_crb = np.median(crb_stars["sig"] / crb_stars["crb"], axis=0)
    print(f"\nerror/CRB x, y {ratio.round(4)} (± {1 / math.sqrt(2 * len(z)):.4f}); error/σ {stated.round(4)}; "
          f"σ/CRB {sig_over_crb.round(4)}; max |error/CRB| {np.abs(z).max():.2f}")
    # the maximum-likelihood fit reaches the bound: 1.00 measured, README 0.99-1.09 (was: error/σ < 1.6)
    assert np.all((0.95 < ratio) & (ratio < 1.10)), ratio
    # and the σ it states is that bound: σ/CRB 1.04, error/σ 0.96-0.97 measured
    assert np.all((0.97 < sig_over_crb) & (sig_over_crb < 1.10)), sig_over_crb
    assert np.all((0.90 < stated) & (stated < 1.10)), stated
    # no outlier among 13,824 values (|z| > 5: 0.008 expected for a normal law; 4.53 the largest measured)
    assert np.abs(z).max() < 5.0


def test_centroid_unbiased(crb_stars):
    e, crb = crb_stars["err"], crb_stars["crb"]
    w = crb ** -2.0
    bias = (e * w).sum(axis=0) / w.sum(axis=0)
    se = 1.0 / np.sqrt(w.sum(axis=0))
    print(f"\nbias x, y {bias.round(5)} ± {se.round(5)} px (README: ≤ 0.0037 px)")
    assert se.max() < 0.0004                        # 0.002 px is ≥ 5 standard errors
    assert np.all(np.abs(bias) < 0.002), (bias, se)
    # pixel phase: error = A sin(2π φ) + B cos(2π φ) + C, weighted least squares per axis
    for a in range(2):
        ph = 2 * np.pi * crb_stars["phase"][:, a]
        A = np.c_[np.sin(ph), np.cos(ph), np.ones_like(ph)] / crb[:, a:a + 1]
        coef = np.linalg.lstsq(A, e[:, a] / crb[:, a], rcond=None)[0]
        se_a = math.sqrt(np.linalg.inv(A.T @ A)[0, 0])
        print(f"axis {'xy'[a]}: S-curve sin amplitude {coef[0]:+.5f} ± {se_a:.5f} px, cos {coef[1]:+.5f} px")
        assert se_a < 0.0006 and abs(coef[0]) < 0.003 and abs(coef[1]) < 0.003, (a, coef, se_a)


def test_centre_of_first_pixel_is_origin():
    img = np.zeros((41, 41), np.float32)
    star(img, 0.0 + 20, 0.0 + 20, 1e5)
    img += 100.0
    s = extract(img, fwhm_px=3.0)
    assert s.size == 1
    assert abs(s["x_px"][0] - 20.0) < 1e-3 and abs(s["y_px"][0] - 20.0) < 1e-3


def test_x_is_column_y_is_row():
    img = frame([(120.0, 30.0, 40000)])
    s = extract(img)
    assert abs(s["x_px"][0] - 120.0) < 0.05 and abs(s["y_px"][0] - 30.0) < 0.05


@pytest.mark.parametrize("dtype", [np.uint16, np.int16, np.int32, np.int64, np.float32, np.float64, np.uint8])
def test_dtypes(dtype):
    scale = 1.0 if dtype != np.uint8 else 0.05
    truth = [(50.2, 60.6, 30000 * scale), (110.7, 40.1, 15000 * scale)]
    img = frame(truth, sky=1000 * scale, rn_adu=4 * scale + 1, gain=2.0 / scale, dtype=dtype,
                sat=255 if dtype == np.uint8 else 65535)
    s = extract(img)
    assert s.size == 2
    for x, y, _ in truth:
        assert nearest(s, x, y)[1] < 0.1


def test_big_endian_and_noncontiguous():
    img = frame([(50.2, 60.6, 30000)])
    be = img.astype(">u2")
    s1 = extract(be)
    s2 = extract(np.asfortranarray(img))
    s3 = extract(img)
    assert s1.size == s2.size == s3.size == 1
    assert s1["x_px"][0] == pytest.approx(s3["x_px"][0]) == pytest.approx(s2["x_px"][0])


def test_saturated_star_kept_and_flagged():
    img = frame([(60.4, 64.3, 3e6), (120.2, 40.7, 20000)], sat=40000)
    s = extract(img)
    m, d = nearest(s, 60.4, 64.3)
    assert d < 0.3
    assert m["flags"] & FLAG_SATURATED
    m2, d2 = nearest(s, 120.2, 40.7)
    assert d2 < 0.1 and not (m2["flags"] & FLAG_SATURATED)
    # default saturation level: the frame's maximum (a plateau of many pixels)
    assert s.size == 2


def test_all_saturated_blob():
    img = frame([], sky=500.0)
    yy, xx = np.mgrid[0:128, 0:160]
    img[(yy - 50) ** 2 + (xx - 70) ** 2 <= 16] = 65535
    s = extract(img)
    assert s.size == 1
    assert s["flags"][0] & FLAG_SATURATED
    assert abs(s["x_px"][0] - 70) < 0.05 and abs(s["y_px"][0] - 50) < 0.05


def test_edge_flag():
    img = frame([(1.6, 60.2, 40000), (80.3, 60.7, 40000)])
    s = extract(img)
    m, d = nearest(s, 1.6, 60.2)
    assert d < 0.3 and m["flags"] & FLAG_EDGE
    m, d = nearest(s, 80.3, 60.7)
    assert d < 0.1 and not m["flags"] & FLAG_EDGE


def test_blended_pair():
    img = frame([(60.0, 60.0, 40000), (64.5, 61.0, 25000)])
    s = extract(img, fwhm_px=3.0)
    a, da = nearest(s, 60.0, 60.0)
    b, db = nearest(s, 64.5, 61.0)
    assert da < 0.3 and db < 0.3
    assert a["flags"] & FLAG_BLENDED and b["flags"] & FLAG_BLENDED


def test_isolated_stars_not_blended():
    img = frame([(40.0, 60.0, 40000), (110.0, 61.0, 25000)])
    s = extract(img)
    assert s.size == 2 and np.all(s["flags"] == 0)


def test_hot_pixels_and_cosmic_rejected_or_flagged():
    img = frame([(40.4, 60.2, 30000), (120.3, 90.8, 30000)])
    img[20, 30] += 5000           # hot pixel
    img[100, 70] += 800           # faint hot pixel
    img[30, 100] += 3000          # hot pair
    img[30, 101] += 2000
    for k in range(6):            # cosmic-ray track
        img[80 + k, 20 + k] += 4000
    s = extract(img)
    assert s.size == 2
    for x, y, _ in [(40.4, 60.2, 0), (120.3, 90.8, 0)]:
        assert nearest(s, x, y)[1] < 0.1
    s2 = extract(img, keep_suspect=True)
    sus = s2[(s2["flags"] & FLAG_SUSPECT) > 0]
    assert sus.size == s2.size - 2 >= 1  # kept ones are flagged (the others fail the fit: dropped)
    for x, y in [(30, 20), (70, 100), (100.5, 30), (22.5, 82.5)]:
        m, d = nearest(s2, x, y)
        assert d > 4 or m["flags"] & FLAG_SUSPECT
    assert flag_names(FLAG_SUSPECT | FLAG_EDGE) == "edge|suspect"


def test_star_next_to_hot_pixel_survives():
    img = frame([(60.3, 60.6, 20000)])
    img[64, 64] += 30000  # a bright hot pixel 5 px away (closer ones hide the star: see docs/extract.md)
    s = extract(img)
    m, d = nearest(s, 60.3, 60.6)
    assert d < 0.15


@pytest.mark.parametrize("kind", ["hot", "pair", "track"])
def test_faint_star_next_to_artefact_found(kind):
    # SNR ~ 20 stars with a hot pixel, a hot pair or a cosmic-ray track 1.5-3 px away: the artefact
    # hides the star's own maximum; masking it and detecting again around it recovers the star
    truth = [(40.3, 40.6, 2000.0), (100.7, 41.2, 2000.0), (40.6, 100.3, 2000.0), (101.2, 99.6, 2000.0)]
    img = frame(truth, shape=(140, 140), seed=3).astype(np.int64)
    for (x, y, _), (dx, dy) in zip(truth, [(2, 1), (-1, 2), (2, -2), (-3, 0)]):
        hx, hy = int(round(x)) + dx, int(round(y)) + dy
        if kind == "hot":
            img[hy, hx] += 15000
        elif kind == "pair":
            img[hy, hx] += 8000
            img[hy, hx + 1] += 6000
        else:
            for k in range(5):
                img[hy + k - 2, hx + k // 2] += 6000
    img = np.clip(img, 0, 65535).astype(np.uint16)
    s = extract(img)
    for x, y, _ in truth:
        m, d = nearest(s, x, y)
        assert d < 0.6, (x, y, d)
        assert not m["flags"] & FLAG_SUSPECT
    assert s.size == len(truth)  # no artefact kept


def test_faint_stars_at_snr_10_found():
    # flux 1000 ADU at FWHM 3 px and 23 ADU rms: matched-filter SNR ~ 10; the cut on noise peaks
    # (fixed-width flux SNR >= threshold) must keep them
    truth = [(20.3 + 25 * i, 20.6 + 25 * j, 1000.0) for i in range(8) for j in range(8)]
    found = 0
    for seed in range(3):
        s = extract(frame(truth, shape=(210, 210), seed=seed), fwhm_px=3.0)
        found += sum(nearest(s, x, y)[1] < 1.0 for x, y, _ in truth)
        assert s.size <= len(truth)
    assert found >= 0.97 * 3 * len(truth)


def test_pure_noise_gives_no_stars():
    for seed in range(3):
        s = extract(frame([], shape=(256, 256), seed=seed))
        assert s.size == 0 and s.dtype == STAR_DTYPE


def test_empty_and_constant_frames():
    assert extract(np.zeros((64, 64), np.uint16)).size == 0
    assert extract(np.full((64, 64), 1000.0)).size == 0


def test_nans_and_mask():
    img = frame([(40.4, 60.2, 30000), (120.3, 90.8, 30000)]).astype(np.float32)
    img[:, 80:83] = np.nan        # a bad column block
    img[10:20, 10:20] = np.nan
    s = extract(img)
    assert s.size == 2
    assert np.isfinite(s["x_px"]).all()
    # a NaN next to a star: still measured, flagged
    img2 = frame([(40.4, 60.2, 30000)]).astype(np.float32)
    img2[60, 42] = np.nan
    s2 = extract(img2)
    m, d = nearest(s2, 40.4, 60.2)
    assert d < 0.1 and m["flags"] & FLAG_EDGE
    # the same through a mask on integer data
    raw = frame([(40.4, 60.2, 30000)])
    mask = np.zeros(raw.shape, bool)
    mask[60, 42] = True
    s3 = extract(raw, mask=mask)
    assert s3.size == 1 and s3["flags"][0] & FLAG_EDGE
    assert s3["x_px"][0] == pytest.approx(m["x_px"], abs=0.02)


def test_detection_frame_replaces_each_nan_by_the_background():
    from dzc.extract import _bkg_at, _detection_frame, background_cells

    rng = np.random.default_rng(5)
    img = frame([(40.4, 60.2, 30000)]).astype(np.float32)
    bad = rng.integers(0, img.size, 57)
    img.reshape(-1)[bad] = np.nan
    img[:, 0] = np.nan                      # a whole column, first and last rows included
    img[-1, :] = np.nan
    g = background_cells(img)
    det = _detection_frame(img, g)
    nan = np.isnan(img)
    assert det is not img and not np.isnan(det).any()
    assert np.array_equal(det[~nan], img[~nan])
    by, bx = np.nonzero(nan)
    assert np.array_equal(det[nan], _bkg_at(g, by, bx).astype(np.float32))
    clean = frame([(40.4, 60.2, 30000)]).astype(np.float32)
    assert _detection_frame(clean, background_cells(clean)) is clean     # no NaN: the frame itself


def test_all_nan_frame_is_an_error():
    with pytest.raises(FrameError, match="no valid pixel"):
        extract(np.full((32, 32), np.nan, np.float32))


@pytest.mark.parametrize("bad, match", [
    (np.zeros(10), "2-D"),
    (np.zeros((2, 50)), "at least 3 x 3"),
    (np.array([["a", "b", "c"]] * 3), "numeric"),
])
def test_bad_input(bad, match):
    with pytest.raises(DzcError, match=match):
        extract(bad)


def test_bad_parameters():
    img = frame([])
    with pytest.raises(FrameError, match="threshold_sigma"):
        extract(img, threshold_sigma=0)
    with pytest.raises(FrameError, match="fwhm_px"):
        extract(img, fwhm_px=0.1)
    with pytest.raises(FrameError, match="gain"):
        extract(img, gain_e_per_adu=-1)
    with pytest.raises(FrameError, match="mask shape"):
        extract(img, mask=np.zeros((3, 3), bool))


def test_max_stars_and_threshold():
    truth = [(30 + 25 * i, 64.0, 2000 * (i + 1)) for i in range(5)]
    img = frame(truth)
    assert extract(img, max_stars=2).size == 2
    s = extract(img)
    assert extract(img, threshold_sigma=50).size < s.size


def test_background_gradient_and_info():
    img = frame([(60.2, 60.7, 30000)], shape=(256, 256)).astype(np.float64)
    yy, xx = np.mgrid[0:256, 0:256]
    img += 2.0 * xx + 1.0 * yy  # strong gradient: 500 ADU across
    level, noise = estimate_background(img)
    assert level.shape == img.shape and level.dtype == np.float32
    truth = 1000 + 2.0 * xx + 1.0 * yy
    inner = (slice(40, 216), slice(40, 216))
    assert np.median(np.abs(level - truth)[inner]) < 3.0
    assert noise == pytest.approx(math.sqrt(1000 / 2 + 16), rel=0.15)
    s, info = extract(img, return_info=True)
    assert s.size == 1 and nearest(s, 60.2, 60.7)[1] < 0.05
    assert info.fwhm_px == pytest.approx(3.0, rel=0.1)
    assert info.gain_estimated


def test_fwhm_measured():
    img = frame([(40 + 30 * i, 64.0, 30000) for i in range(4)])
    s = extract(img)
    assert np.median(s["fwhm_px"]) == pytest.approx(3.0, rel=0.05)


# -------------------------------------------------------------------------------- CLI
def _write_fits(path, data, **hdr):
    from astropy.io import fits
    h = fits.Header()
    for k, v in hdr.items():
        h[k] = v
    fits.PrimaryHDU(data=data, header=h).writeto(path)


def test_cli_summary_and_csv(tmp_path, capsys):
    from dzc.cli import main
    f = tmp_path / "f.fits"
    _write_fits(f, frame([(40.4, 60.2, 30000), (120.3, 90.8, 20000)]), GAIN=2.0)
    assert main(["extract", str(f)]) == 0
    out = capsys.readouterr().out
    # one row per quantity, "name  value" (names padded to one width)
    rows = dict(re.fullmatch(r"(\S+(?: \S+)*?)\s{2,}(.*)", ln).groups() for ln in out.splitlines())
    assert list(rows) == ["frame", "stars", "median FWHM", "noise", "median sigma x, y", "brightest flux", "time"]
    assert rows["frame"] == f"{f} (160 x 128, uint16)"
    assert rows["stars"] == "2  (saturated 0, edge 0, blended 0)"
    fwhm = re.fullmatch(r"(\d+\.\d{3}) px", rows["median FWHM"])
    assert fwhm and float(fwhm[1]) == pytest.approx(3.0, rel=0.05)
    noise = re.fullmatch(r"(\d+\.\d{3}) ADU per pixel", rows["noise"])
    assert noise and float(noise[1]) == pytest.approx(math.sqrt(1000 / 2 + 16), rel=0.1)
    sx, sy = map(float, re.fullmatch(r"(\d\.\d{4}), (\d\.\d{4}) px", rows["median sigma x, y"]).groups())
    assert 0.005 < sx < 0.03 and 0.005 < sy < 0.03
    flux = re.fullmatch(r"(\S+) ADU", rows["brightest flux"])
    assert flux and float(flux[1]) == pytest.approx(30000, rel=0.02)
    assert re.fullmatch(r"\d+\.\d{3} s", rows["time"])
    csv = tmp_path / "s.csv"
    assert main(["extract", str(f), "--csv", str(csv)]) == 0
    lines = csv.read_text().splitlines()
    assert lines[0].startswith("# pixel origin 0: centre of the first pixel")
    hdr = [ln for ln in lines if not ln.startswith("#")][0]
    assert hdr.split(",")[:2] == ["x_px", "y_px"]
    body = [ln.split(",") for ln in lines if not ln.startswith("#")][1:]
    assert len(body) == 2
    xy = np.array([(float(r[0]), float(r[1])) for r in body], dtype=[("x_px", float), ("y_px", float)])
    assert nearest(xy, 40.4, 60.2)[1] < 0.1


def test_cli_bad_file(tmp_path, capsys):
    from dzc.cli import main
    bad = tmp_path / "bad.fits"
    bad.write_text("not a fits file")
    assert main(["extract", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dzc: error:") and "bad.fits" in err and "\n" not in err
    assert main(["extract", str(tmp_path / "missing.fits")]) == 2
    assert "missing.fits" in capsys.readouterr().err
