"""Plate solution (dzc.plate): exact recovery, robust fitting, conventions, WCS, errors.

The star directions are made with astropy.wcs (a TAN projection with a CD matrix) and closed-form
sphere geometry (tests/sphere.py), not with dzc.plate's own gnomonic projection, so a mistake shared
by the projection and the fit would show."""
import math
import zlib

import numpy as np
import pytest

from dzc.errors import SolveError
from dzc.geometry import ARCSEC_PER_RAD
from dzc.plate import fit_plate
from sphere import angle as _angle, east_north as _east_north, radec as _radec, tan_wcs, vec as _vec  # written apart from dzc

SHAPE = (600, 800)  # (ny, nx)
CPX = np.array([(SHAPE[1] - 1) / 2, (SHAPE[0] - 1) / 2])
S = math.radians(20.0 / 3600)  # 20"/px


def _sky_dirs(w, pixels):
    ra, dec = w.all_pix2world(pixels[:, 0], pixels[:, 1], 0)
    return _vec(ra, dec)


def _tan_inverse(z, center):
    """Directions of the standard coordinates z (N, 2; ξ east, η north; radians) about center,
    through astropy's TAN projection (CD = the identity in radians)."""
    return _sky_dirs(tan_wcs(center, np.eye(2), (0.0, 0.0)), np.asarray(z, float))


def _rot(th):
    return np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])


def _truth(model, rng, flip=1):
    th = rng.uniform(0, 2 * math.pi)
    if model == "similarity":
        A = S * _rot(th) @ np.diag([1.0, flip])
    else:
        A = S * _rot(th) @ np.array([[1.0, 0.003], [-0.002, 1.004]]) @ np.diag([1.0, flip])
    k1 = 2e-8 if model == "affine+radial" else 0.0
    return A, k1


def _stars(rng, A, k1, center, n=150, noise_arcsec=0.0):
    """Stars at random pixels and their directions by astropy's TAN WCS with CD = A, the radial
    term k1 moving each pixel radially by k1·r² before the projection, noise in (ξ, η)."""
    xy = rng.uniform([0, 0], [SHAPE[1] - 1, SHAPE[0] - 1], (n, 2))
    d = xy - CPX
    d = d * (1 + k1 * np.sum(d * d, axis=1))[:, None]
    noise = rng.normal(0, noise_arcsec / ARCSEC_PER_RAD, (n, 2))
    d = d + np.linalg.solve(A, noise.T).T
    return xy, _sky_dirs(tan_wcs(center, A, CPX), CPX + d)


def test_sky_generator_conventions_in_closed_form():
    """The generator, checked against closed-form gnomonic geometry: the pixel A⁻¹·(tan 50″, 0)
    from the centre is 50″ east of the tangent point (towards increasing RA), A⁻¹·(0, tan 50″)
    50″ north, and the centre pixel is the tangent point."""
    A = S * _rot(0.7) @ np.diag([1.0, -1.0])
    c = _vec(200.0, -30.0)
    e, n = _east_north(c)
    t = math.tan(math.radians(50.0 / 3600))
    px = CPX + np.linalg.solve(A, np.array([[0.0, 0.0], [t, 0.0], [0.0, t]]).T).T
    got = _sky_dirs(tan_wcs(c, A, CPX), px)
    d = math.radians(50.0 / 3600)
    want = np.array([c, math.cos(d) * c + math.sin(d) * e, math.cos(d) * c + math.sin(d) * n])
    assert float(np.max(_angle(got, want))) * ARCSEC_PER_RAD < 1e-6


@pytest.mark.parametrize("model", ["similarity", "affine", "affine+radial"])
@pytest.mark.parametrize("flip", [1, -1])
def test_exact_recovery_noise_free(model, flip):
    rng = np.random.default_rng(zlib.crc32(f"{model}/{flip}".encode()))
    center = _vec(rng.uniform(0, 360), rng.uniform(-80, 80))
    A, k1 = _truth(model, rng, flip)
    xy, dirs = _stars(rng, A, k1, center)
    # start far from the truth: the tangent point must be iterated to the centre's direction
    sol = fit_plate(xy, dirs, model=model, shape=SHAPE, tangent=center + [0.01, 0, 0])
    assert sol.inliers.all()
    assert sol.rms_arcsec < 1e-6
    assert np.allclose(sol.linear_matrix, A, rtol=0, atol=1e-12 * S)
    assert sol.radial_k1_px2 == pytest.approx(k1, abs=1e-15)
    assert float(_angle(sol.tangent, center)) * ARCSEC_PER_RAD < 1e-6
    assert float(_angle(sol.center_dir, center)) * ARCSEC_PER_RAD < 1e-6
    assert sol.scale_arcsec_per_px == pytest.approx(math.sqrt(abs(np.linalg.det(A))) * ARCSEC_PER_RAD, rel=1e-10)
    # round trips
    assert np.abs(sol.dir_to_pixel(dirs) - xy).max() < 1e-6
    assert float(np.max(_angle(sol.pixel_to_dir(xy), dirs))) * ARCSEC_PER_RAD < 1e-6


def test_orientation_conventions():
    """North up (+y = north) and east left (+x = west): parity +1, rotation 0; mirrored: −1."""
    rng = np.random.default_rng(3)
    center = _vec(10.0, 20.0)
    for A, parity, rot in [
        (S * np.array([[-1.0, 0.0], [0.0, 1.0]]), 1, 0.0),      # east left, north up
        (S * np.array([[1.0, 0.0], [0.0, 1.0]]), -1, 0.0),      # east right: mirrored
        (S * np.array([[0.0, 1.0], [1.0, 0.0]]), 1, 90.0),      # +y points east
        (S * np.array([[1.0, 0.0], [0.0, -1.0]]), 1, 180.0),    # rotated by 180°
    ]:
        xy, dirs = _stars(rng, A, 0.0, center, n=30)
        sol = fit_plate(xy, dirs, model="affine", shape=SHAPE)
        assert sol.parity == parity
        assert (sol.rotation_deg - rot + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-8)
        # +x of the image at the centre: RA increases (east) iff A[0, 0] > 0
        ra0, _ = _radec(sol.pixel_to_dir(CPX[None])[0])
        ra1, _ = _radec(sol.pixel_to_dir((CPX + [10, 0])[None])[0])
        assert np.sign(((ra1 - ra0 + 180) % 360) - 180) == np.sign(A[0, 0]) or A[0, 0] == 0


@pytest.mark.parametrize("robust", ["clip", "huber"])
def test_outliers_removed(robust):
    rng = np.random.default_rng(7)
    center = _vec(200.0, -30.0)
    A, k1 = _truth("affine", rng)
    xy, dirs = _stars(rng, A, k1, center, n=120, noise_arcsec=0.2)
    bad = rng.choice(len(xy), 8, replace=False)
    shift = rng.normal(0, 20.0, (8, 2)) / ARCSEC_PER_RAD + np.sign(rng.normal(size=(8, 2))) * 5.0 / ARCSEC_PER_RAD
    for k, dz in zip(bad, shift):   # move the star by dz in (ξ, η) about itself (tangent plane at it)
        dirs[k] = _tan_inverse(dz[None], dirs[k])[0]
    sol = fit_plate(xy, dirs, model="affine", shape=SHAPE, robust=robust)
    assert not sol.inliers[bad].any()
    assert np.count_nonzero(sol.inliers) >= 120 - 8 - 4
    assert 0.15 < sol.rms_arcsec < 0.3
    assert float(_angle(sol.center_dir, center)) * ARCSEC_PER_RAD < 0.1
    # without robustness the outliers spoil the fit
    plain = fit_plate(xy, dirs, model="affine", shape=SHAPE, robust=None)
    assert plain.inliers.all() and plain.rms_arcsec > 1.0


def test_weights_and_covariance_are_honest():
    """With correct weights sigma0 ≈ 1 and the scatter of the centre matches param_cov."""
    rng = np.random.default_rng(11)
    center = _vec(80.0, 45.0)
    A, k1 = _truth("affine+radial", rng)
    xy0 = rng.uniform([0, 0], [SHAPE[1] - 1, SHAPE[0] - 1], (80, 2))
    sig = rng.uniform(0.1, 0.5, len(xy0))  # arcsec per coordinate
    d = xy0 - CPX
    z0 = (d * (1 + k1 * np.sum(d * d, axis=1))[:, None]) @ A.T
    offs, s0, covs = [], [], []
    for _ in range(60):
        z = z0 + rng.normal(0, 1, z0.shape) * sig[:, None] / ARCSEC_PER_RAD
        sol = fit_plate(xy0, _tan_inverse(z, center), weights=1 / sig**2, model="affine+radial",
                        shape=SHAPE, robust=None, tangent=center)
        c = sol.center_dir
        e1, e2 = _east_north(center)
        offs.append([c @ e1, c @ e2])
        s0.append(sol.sigma0)
        covs.append(sol.pixel_to_standard_cov(CPX[None])[0])
    offs = np.array(offs) * ARCSEC_PER_RAD
    formal = np.sqrt(np.mean([np.diag(c) for c in covs], axis=0)) * ARCSEC_PER_RAD
    assert np.mean(s0) == pytest.approx(1.0, abs=0.1)
    assert np.allclose(offs.std(axis=0) / formal, 1.0, atol=0.3)


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(5)
    center = _vec(300.0, 60.0)
    A, k1 = _truth("affine+radial", rng)
    xy, dirs = _stars(rng, A, k1, center, n=60, noise_arcsec=0.1)
    sol = fit_plate(xy, dirs, model="affine+radial", shape=SHAPE)
    pts = np.array([[10.0, 20.0], [400.0, 300.0], [790.0, 590.0]])
    J = sol.pixel_to_dir_jacobian(pts)
    p0 = sol.params.copy()
    for k in range(len(p0)):
        h = {4: 1e-7, 5: 1e-7, 6: 1e-11}.get(k, 1e-3 * abs(p0[k]) + 1e-9)
        sol.params = p0.copy(); sol.params[k] += h
        up = sol.pixel_to_dir(pts)
        sol.params = p0.copy(); sol.params[k] -= h
        dn = sol.pixel_to_dir(pts)
        assert np.allclose((up - dn) / (2 * h), J[:, :, k], rtol=1e-4, atol=1e-6 * np.abs(J[:, :, k]).max())
    sol.params = p0
    Jx = sol.pixel_to_dir_dxy(pts)
    for k in range(2):
        e = np.zeros(2); e[k] = 1e-3
        num = (sol.pixel_to_dir(pts + e) - sol.pixel_to_dir(pts - e)) / 2e-3
        assert np.allclose(num, Jx[:, :, k], rtol=1e-6, atol=1e-15)
    cov = sol.pixel_to_dir_cov(pts)
    assert cov.shape == (3, 3, 3) and np.all(np.linalg.eigvalsh(cov) > -1e-25)


@pytest.mark.parametrize("model", ["affine", "affine+radial"])
def test_wcs_round_trip(model, tmp_path):
    from astropy.io import fits
    from astropy.wcs import WCS

    rng = np.random.default_rng(9)
    center = _vec(359.9, 12.0)  # RA wraps at 0/360
    A, k1 = _truth(model, rng)
    if model == "affine+radial":
        k1 = 5e-8
    xy, dirs = _stars(rng, A, k1, center)
    sol = fit_plate(xy, dirs, model=model, shape=SHAPE)
    w = sol.to_wcs(SHAPE)
    assert w.pixel_shape == (SHAPE[1], SHAPE[0])
    path = tmp_path / "w.fits"
    fits.PrimaryHDU(np.zeros(SHAPE, np.float32), header=w.to_header(relax=True)).writeto(path)
    w2 = WCS(fits.getheader(path))
    ra, dec = _radec(dirs)
    for ww in (w, w2):
        px = np.column_stack(ww.all_world2pix(ra, dec, 0))
        assert np.abs(px - xy).max() < 1e-4
        wra, wdec = ww.all_pix2world(xy[:, 0], xy[:, 1], 0)
        sep = _angle(_vec(wra, wdec), dirs) * ARCSEC_PER_RAD
        assert sep.max() < 1e-3
    # the WCS reference pixel is the frame centre in FITS (1-based) pixels
    assert np.allclose(w2.wcs.crpix, CPX + 1, atol=1e-6)
    assert ("SIP" in w2.wcs.ctype[0]) == (model == "affine+radial")


def test_bad_input():
    rng = np.random.default_rng(1)
    center = _vec(1.0, 2.0)
    xy, dirs = _stars(rng, S * np.eye(2), 0.0, center, n=10)
    with pytest.raises(SolveError, match="shape"):
        fit_plate(xy[:, :1], dirs)
    with pytest.raises(SolveError, match="directions must have shape"):
        fit_plate(xy, dirs[:5])
    with pytest.raises(SolveError, match="NaN"):
        fit_plate(np.where(np.arange(10)[:, None] == 3, np.nan, xy), dirs)
    with pytest.raises(SolveError, match="unit vectors"):
        fit_plate(xy, dirs * 2)
    with pytest.raises(SolveError, match="unknown plate model"):
        fit_plate(xy, dirs, model="poly9")
    with pytest.raises(SolveError, match="too few"):
        fit_plate(xy[:2], dirs[:2], model="affine")
    with pytest.raises(SolveError, match="weights"):
        fit_plate(xy, dirs, weights=-np.ones(10))
    with pytest.raises(SolveError, match="singular"):
        line = np.column_stack([np.arange(10.0), 2 * np.arange(10.0)])
        fit_plate(line, dirs, model="affine")
    for exc in (SolveError,):
        try:
            fit_plate(xy, dirs, model="poly9")
        except exc as e:
            assert "\n" not in str(e)


def test_summary_says_whether_a_camera_model_was_used_and_standard_dxy():
    """``summary()["camera"]`` is False without a camera model; ``pixel_to_standard_dxy`` is
    ∂(ξ, η)/∂(x, y) (checked by finite differences, radial model)."""
    rng = np.random.default_rng(12)
    A, k1 = _truth("affine+radial", rng)
    xy, dirs = _stars(rng, A, k1, _vec(40.0, -10.0), n=60)
    sol = fit_plate(xy, dirs, model="affine+radial", shape=SHAPE)
    assert sol.summary()["camera"] is False and sol.camera is None
    pts = np.array([[5.0, 7.0], [700.0, 500.0]])
    jac = sol.pixel_to_standard_dxy(pts)
    for k in range(2):
        e = np.zeros(2)
        e[k] = 1e-3
        num = (sol.pixel_to_standard(pts + e) - sol.pixel_to_standard(pts - e)) / 2e-3
        assert np.allclose(num, jac[:, :, k], rtol=1e-7, atol=0)


@pytest.mark.parametrize("model", ["similarity", "affine", "affine+radial"])
def test_the_compiled_fit_step_agrees_with_scipy_least_squares(model):
    """dzc.plate._fit_once (the compiled kernel of dzc._plate_kernels) against scipy's
    least_squares on the same weighted residuals: noisy stars with unequal weights, a start
    away from the solution; the parameters to 1e-5 of their σ (Gauss–Newton stops when a step
    moves no model position by 1e-13 rad, ~1e-6 of a position's σ here), the model positions
    to 1e-7", (JᵀWJ)⁻¹ to 1e-7."""
    from scipy.optimize import least_squares

    from dzc.plate import _fit_once, _initial_params, _model_eval

    rng = np.random.default_rng(7)
    n = 300
    d = rng.uniform(-1500, 1500, (n, 2))
    th = 0.7
    A = S * _rot(th)
    p_true = {"similarity": np.array([A[0, 0], A[1, 0], 1e-4, -2e-4]),
              "affine": np.array([*(A * [[1.001, 1.0], [1.0, 0.999]]).ravel(), 1e-4, -2e-4]),
              "affine+radial": np.array([*A.ravel(), 1e-4, -2e-4, 3e-8])}[model]
    zeta, _ = _model_eval(model, p_true, d, 1)
    sig = rng.uniform(0.2, 1.0, n) / ARCSEC_PER_RAD
    zeta = zeta + rng.normal(0.0, 1.0, (n, 2)) * sig[:, None]
    w = 1.0 / sig ** 2
    p0, flip = _initial_params(model, d, zeta, w)
    if model == "affine+radial":
        p0[6] = -2e-8   # (the linear start has k1 = 0: start on the other side)
    params, cov = _fit_once(model, d, zeta, w, p0, flip)

    def resid(p):
        f, _ = _model_eval(model, p, d, flip)
        return ((f - zeta) * np.sqrt(w)[:, None]).ravel()

    def jac(p):
        _, J = _model_eval(model, p, d, flip)
        return (J * np.sqrt(w)[:, None, None]).reshape(2 * n, -1)

    ref = least_squares(resid, p0, jac=jac, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, x_scale="jac")
    J = jac(ref.x)
    cov_ref = np.linalg.inv(J.T @ J)
    err = np.sqrt(np.diag(cov_ref))
    assert np.max(np.abs(params - ref.x) / err) < 1e-5
    f, _ = _model_eval(model, params, d, flip)
    f_ref, _ = _model_eval(model, ref.x, d, flip)
    assert np.max(np.abs(f - f_ref)) * ARCSEC_PER_RAD < 1e-7
    assert np.max(np.abs(cov - cov_ref) / np.outer(err, err)) < 1e-7


def test_the_compiled_fit_step_refuses_a_singular_system():
    from dzc.plate import _fit_once

    d = np.c_[np.linspace(-100, 100, 20), np.zeros(20)]     # all stars on one row: y unconstrained
    zeta = d * S
    with pytest.raises(SolveError, match="singular"):
        _fit_once("affine", d, zeta, np.ones(20), np.zeros(6), 1)
    # nearly collinear (on the line y = x/2 but for 1e-6 px): invertible, but the condition
    # number of the (column-scaled) normal matrix refuses it
    d2 = d.copy()
    d2[:, 1] = 0.5 * d2[:, 0]
    d2[::2, 1] += 1e-6
    with pytest.raises(SolveError, match="singular"):
        _fit_once("affine", d2, d2 * S, np.ones(20), np.zeros(6), 1)
    # and a shape the compiled kernel would read past is refused before it
    with pytest.raises(SolveError, match="inconsistent shapes"):
        _fit_once("affine+radial", d, zeta, np.ones(20), np.zeros(6), 1)


def test_the_plate_models_codes_are_the_kernels():
    from dzc import _plate_kernels as K
    from dzc.plate import _MODEL_CODE, MODELS

    assert _MODEL_CODE == {"similarity": K.SIMILARITY, "affine": K.AFFINE, "affine+radial": K.AFFINE_RADIAL}
    assert set(_MODEL_CODE) == set(MODELS)
