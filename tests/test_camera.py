"""Camera model (dzc.camera, issue 17): recovery of a known distortion, grid shape and principal
point from synthetic frames; the model's algebra; fit_plate and the WCS with a camera model.

The frames are made here, without the renderer and without dzc's projection: an ideal camera
(gnomonic projection about its optical axis, focal length F_PX px, the axis meeting the sensor at
the principal point) turned to different angles, a pixel grid with an aspect ratio and a skew, a
known distortion (radial about the principal point, offset from the sensor centre, a fifth-order
radial term and a decentering term) and pixel noise.

What the camera model can see of the truth is D_true minus the projection term (the plates
project about the direction of the sensor centre, not about the optical axis: a quadratic
pattern of ≈ 0.013 px at the corners here), up to the constant and linear terms every plate
absorbs; :func:`_visible_distortion_px` computes it by exact reprojection."""
import json
import math

import numpy as np
import pytest
from scipy.linalg import sqrtm

from dzc.camera import TERMS, CameraFrame, CameraModel, fit_camera_model
from dzc.errors import SolveError
from dzc.geometry import ARCSEC_PER_RAD
from dzc.plate import fit_plate
from sphere import angle as _angle, east_north as _east_north, radec as _radec, vec as _vec  # written apart from dzc

NX, NY = 1200, 900
SHAPE = (NY, NX)
REF = np.array([(NX - 1) / 2, (NY - 1) / 2])
NORM = float(np.hypot(*REF))
F_PX = 26850.0                                   # focal length: 7.68"/px
SCALE_ARCSEC = ARCSEC_PER_RAD / F_PX
NOISE_PX = 0.05
PP_OFFSET = np.array([15.0, -8.0])               # principal point − sensor centre (px)
K_PX = 0.3                                       # radial k1·N³: 0.3 px at the corner
K5_PX = 0.01                                     # fifth-order radial at the corner (px)
P_DEC_PX = np.array([0.004, 0.003])              # Brown decentering P1, P2 (px at r = N)
GRID = np.array([[1.0005, 2e-4], [0.0, 1.0]])    # focal plane (px) = GRID · (raw pixel − pp)
CAP_DEG = 1.7


def _true_distortion_px(p, decentering=True):
    """D (px) of the synthetic camera at raw-grid pixels p: measured = p + D(p)."""
    w = (np.asarray(p, float) - (REF + PP_OFFSET)) / NORM
    r2 = np.sum(w * w, axis=1)
    rad = (K_PX * r2 + K5_PX * r2 * r2)[:, None] * w
    p1, p2 = P_DEC_PX if decentering else (0.0, 0.0)
    dec = np.column_stack([p1 * (r2 + 2 * w[:, 0] ** 2) + 2 * p2 * w[:, 0] * w[:, 1],
                           p2 * (r2 + 2 * w[:, 1] ** 2) + 2 * p1 * w[:, 0] * w[:, 1]])
    return rad + dec


def _camera_dir(p):
    """Directions (camera frame: the optical axis is +z) of raw-grid pixels p."""
    q = (np.asarray(p, float) - (REF + PP_OFFSET)) @ GRID.T
    v = np.column_stack([q, np.full(len(q), F_PX)])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _visible_distortion_px(p):
    """D_true − (the pixel the plate's projection about the direction of REF puts p at − p)."""
    c = _camera_dir(REF[None])[0]
    b1 = np.array([1.0, 0.0, 0.0]) - c[0] * c
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(c, b1)
    v = _camera_dir(p)
    xi = F_PX * np.column_stack([v @ b1, v @ b2]) / (v @ c)[:, None]
    reprojected = np.linalg.solve(GRID, xi.T).T
    return _true_distortion_px(p) - (reprojected - np.asarray(p, float))


def _true_shape():
    s = np.real(sqrtm(GRID.T @ GRID))
    return s / math.sqrt(np.linalg.det(s))


def _frame(rng, axis, theta, mirror=-1, n=520, distortion=True, noise_px=NOISE_PX, decentering=True):
    """Stars within CAP_DEG of ``axis`` seen by the camera turned by ``theta`` (rad); those on
    the sensor: (xy_px, dirs)."""
    e1, e2 = _east_north(axis)
    ex = math.cos(theta) * e1 + math.sin(theta) * e2
    ey = mirror * (-math.sin(theta) * e1 + math.cos(theta) * e2)
    cr = rng.uniform(math.cos(math.radians(CAP_DEG)), 1.0, n)
    phi = rng.uniform(0, 2 * math.pi, n)
    sr = np.sqrt(1 - cr * cr)
    dirs = cr[:, None] * axis + sr[:, None] * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    q = F_PX * np.column_stack([dirs @ ex, dirs @ ey]) / (dirs @ axis)[:, None]
    p = REF + PP_OFFSET + np.linalg.solve(GRID, q.T).T
    xy = p + (_true_distortion_px(p, decentering) if distortion else 0.0) + rng.normal(0, noise_px, p.shape)
    on = (xy[:, 0] >= 0) & (xy[:, 0] <= NX - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= NY - 1)
    return xy[on], dirs[on]


def _frames(seed, n_frames=16, n=520, distortion=True, decentering=True):
    rng = np.random.default_rng(seed)
    axis0 = _vec(30.0, 50.0)
    out = []
    for k in range(n_frames):
        axis = _vec(30.0 + rng.normal(0, 0.05), 50.0 + rng.normal(0, 0.05))
        xy, dirs = _frame(rng, axis, math.radians(45.0 * k), n=n, distortion=distortion, decentering=decentering)
        w = np.full(len(xy), 1.0 / (NOISE_PX * SCALE_ARCSEC) ** 2)
        out.append(CameraFrame(xy, dirs, w, None, SHAPE, axis0, session=k // 8, name=f"frame_{k:03d}"))
    return out


@pytest.fixture(scope="module")
def fitted():
    """16 frames, ≈ 1500 stars each: at 0.05 px of noise the fitted field's σ at the sensor's
    corners is ≈ 0.005 px (≈ 0.01 px with the 400 stars a frame of a small camera has)."""
    return fit_camera_model(_frames(17, n=2800))


def _remove_affine(pts, d):
    """d (N, 2) minus its least-squares constant + linear part in pts."""
    design = np.column_stack([np.ones(len(pts)), (pts - REF) / NORM])
    coef, *_ = np.linalg.lstsq(design, d, rcond=None)
    return d - design @ coef


# --------------------------------------------------------------------------- recovery

def test_distortion_field_recovered(fitted):
    cam = fitted.model
    pts = cam.sensor_grid_px(31)
    truth = _visible_distortion_px(pts)
    assert np.max(np.hypot(*_true_distortion_px(pts).T)) > 0.25     # a realistic 0.3 px at the corners
    diff = _remove_affine(pts, cam.distortion_px(pts) - truth)
    assert np.max(np.hypot(*diff.T)) < 0.01
    s = fitted.summary
    assert s["n_frames"] == 16 and s["n_stars"] > 20000
    assert s["radial_k1_px2"] == pytest.approx(K_PX / NORM ** 3, abs=3 * s["sigma_radial_k1_px2"])
    assert 0.2 < s["max_correction_px"] < 0.4


def test_principal_point_recovered():
    """Without decentering (which is indistinguishable from a shift of the radial centre, see
    dzc.camera) the principal point is found within 3σ, σ a few px."""
    fit = fit_camera_model(_frames(23, n_frames=8, n=1000, decentering=False))
    s = fit.summary
    want = REF + PP_OFFSET
    for k, axis in enumerate("xy"):
        sig = s[f"sigma_principal_{axis}_px"]
        assert 0.3 < sig < 8.0
        assert abs(s[f"principal_{axis}_px"] - want[k]) < 3 * sig
    assert fit.undetermined == []


def test_shape_recovered(fitted):
    assert np.allclose(fitted.model.shape, _true_shape(), atol=2e-5, rtol=0)
    assert fitted.model.plate_model == "similarity"
    assert fitted.summary["scale_arcsec_per_px"] == pytest.approx(SCALE_ARCSEC * math.sqrt(np.linalg.det(GRID)), rel=1e-4)


def test_rms_before_after(fitted):
    """Per frame a similarity with the camera model reaches the pixel noise; each frame's own
    affine plate without it does not."""
    s = fitted.summary
    noise = NOISE_PX * SCALE_ARCSEC
    assert s["rms_after_arcsec"] == pytest.approx(noise, rel=0.05)
    assert s["rms_before_arcsec"] > 1.08 * s["rms_after_arcsec"]
    assert s["determined"] is True and "significant" in s["reason"]


def test_summary_and_diagnostics_are_strict_json(fitted):
    s = fitted.summary
    assert list(s) == [
        "determined", "reason", "model", "reference_px", "norm_px", "terms", "coefficients_x_px",
        "coefficients_y_px", "sigma_coefficients_x_px", "sigma_coefficients_y_px", "shape", "plate_model",
        "radial_k1_px2", "sigma_radial_k1_px2", "principal_x_px", "principal_y_px", "sigma_principal_x_px",
        "sigma_principal_y_px", "scale_arcsec_per_px", "sigma_scale_arcsec_per_px", "scale_rms_ppm",
        "n_frames", "n_stars", "rms_before_arcsec", "rms_after_arcsec", "max_correction_px"]
    json.dumps(s, allow_nan=False)
    json.dumps(fitted.diagnostics, allow_nan=False)
    assert s["model"] == "polynomial-3+r5" and s["terms"] == list(TERMS)
    assert np.allclose(s["reference_px"], REF) and s["norm_px"] == pytest.approx(NORM)
    d = fitted.diagnostics
    assert len(d["x_px"]) == 8 and len(d["y_px"]) == 8 and d["x_px"][0] == pytest.approx(NX / 16 - 0.5)
    assert np.array(d["n_stars"]).shape == (8, 8) and abs(np.sum(d["n_stars"]) - s["n_stars"]) < 0.01 * s["n_stars"]
    before = np.array(d["before_dx_px"], dtype=float)
    after = np.array(d["after_dx_px"], dtype=float)
    assert np.nanmax(np.abs(after)) < 0.5 * np.nanmax(np.abs(before))
    assert CameraModel.from_dict(s).to_dict() == fitted.model.to_dict()


def test_no_distortion_principal_point_not_determined():
    fit = fit_camera_model(_frames(3, n_frames=4, n=300, distortion=False), grid=(4, 3))
    s = fit.summary
    assert s["principal_x_px"] is None and s["sigma_principal_y_px"] is None
    assert [u["what"] for u in fit.undetermined] == ["camera.principal point"]
    assert "not significant" in fit.undetermined[0]["why"]
    assert s["max_correction_px"] < 0.05
    assert len(fit.diagnostics["x_px"]) == 4 and len(fit.diagnostics["after_dy_px"]) == 3
    json.dumps(s, allow_nan=False)


# --------------------------------------------------------------------------- the model's algebra

def _some_camera():
    rng = np.random.default_rng(2)
    s = _true_shape()
    return CameraModel(REF, NORM, rng.normal(0, 0.2, len(TERMS)), rng.normal(0, 0.2, len(TERMS)), s, "similarity")


def test_round_trip_dict_and_inverse():
    cam = _some_camera()
    back = CameraModel.from_dict(json.loads(json.dumps(cam.to_dict())))
    xy = np.random.default_rng(4).uniform([0, 0], [NX - 1, NY - 1], (50, 2))
    assert np.array_equal(back.correct(xy), cam.correct(xy))
    assert np.array_equal(back.shape, cam.shape) and back.plate_model == "similarity"
    assert np.abs(cam.distort(cam.correct(xy)) - xy).max() < 1e-10
    p = cam.undistort(xy)
    assert np.abs(p + cam.distortion_px(p) - xy).max() < 1e-10
    ident = CameraModel.identity(SHAPE)
    assert np.array_equal(ident.correct(xy), xy) and ident.sensor_shape == SHAPE
    with pytest.raises(SolveError, match="terms"):
        CameraModel.from_dict({**cam.to_dict(), "terms": ["u2"]})
    with pytest.raises(SolveError, match="det 1"):
        CameraModel(REF, NORM, np.zeros(8), np.zeros(8), 2 * np.eye(2))


def test_jacobians_match_finite_differences():
    cam = _some_camera()
    xy = np.array([[0.0, 0.0], [300.0, 700.0], [NX - 1.0, NY - 1.0], REF])
    jac = cam.jacobian(xy)
    h = 1e-3
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        num = (cam.correct(xy + e) - cam.correct(xy - e)) / (2 * h)
        assert np.allclose(num, jac[:, :, k], rtol=0, atol=1e-9)
    djac = cam.distortion_dxy(xy)
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        num = (cam.distortion_px(xy + e) - cam.distortion_px(xy - e)) / (2 * h)
        assert np.allclose(num, djac[:, :, k], rtol=0, atol=1e-10)


def test_sign_of_the_distortion():
    """measured = ideal + D: a +0.5 px x distortion (term u² at the right edge) means the
    corrected pixel lies 0.5 px to the left of the measured one."""
    cx = np.zeros(len(TERMS))
    cx[TERMS.index("u2")] = 0.5
    cam = CameraModel(REF, NORM, cx, np.zeros(len(TERMS)))
    ideal = REF + [NORM, 0.0]
    assert np.allclose(cam.distortion_px(ideal[None]), [[0.5, 0.0]])
    assert np.allclose(cam.correct((ideal + [0.5, 0.0])[None]), [ideal], atol=1e-12)
    assert np.allclose(cam.distort(ideal[None]), [ideal + [0.5, 0.0]], atol=1e-12)
    left = REF - [NORM, 0.0]            # u² is even: +0.5 px there too
    assert np.allclose(cam.correct((left + [0.5, 0.0])[None]), [left], atol=1e-12)


def test_sign_of_the_pixel_residuals():
    """The camera fit's pixel residuals are measured − model: a star moved by +1 px in x on the
    sensor has a residual of ≈ +1 px in x."""
    from dzc.camera import _pixel_residuals_px

    rng = np.random.default_rng(8)
    xy, dirs = _frame(rng, _vec(30.0, 50.0), 0.4, n=400, distortion=False, noise_px=0.0)
    xy[0] += [1.0, 0.0]
    sol = fit_plate(xy, dirs, model="affine", shape=SHAPE, robust=None)
    r = _pixel_residuals_px(sol, xy)
    assert r[0] == pytest.approx([1.0, 0.0], abs=0.02)


# --------------------------------------------------------------------------- fit_plate with a camera

def test_fit_plate_with_camera_round_trip_and_wcs(fitted, tmp_path):
    from astropy.io import fits
    from astropy.wcs import WCS

    rng = np.random.default_rng(21)
    axis = _vec(30.0, 50.0)
    xy, dirs = _frame(rng, axis, 1.1, n=520)
    cam = fitted.model
    sol = fit_plate(xy, dirs, model="similarity", shape=SHAPE, camera=cam)
    assert sol.camera is cam and sol.summary()["camera"] is True
    assert sol.rms_arcsec == pytest.approx(NOISE_PX * SCALE_ARCSEC, rel=0.15)
    grid = cam.sensor_grid_px(21)
    back = sol.dir_to_pixel(sol.pixel_to_dir(grid))
    assert np.abs(back - grid).max() < 1e-10
    # derivatives with the camera: w.r.t. pixels by finite differences
    pts = grid[[0, 200, 440]]
    jac = sol.pixel_to_dir_dxy(pts)
    for k in range(2):
        e = np.zeros(2)
        e[k] = 1e-3
        num = (sol.pixel_to_dir(pts + e) - sol.pixel_to_dir(pts - e)) / 2e-3
        assert np.allclose(num, jac[:, :, k], rtol=1e-6, atol=1e-15)
    assert sol.pixel_to_dir_cov(pts).shape == (3, 3, 3)
    # the TAN-SIP WCS reproduces the full map within 1 mas over the sensor, also from a header
    w = sol.to_wcs(SHAPE)
    assert "SIP" in w.wcs.ctype[0] and w.wcs_sip_error_arcsec < 1e-3
    path = tmp_path / "w.fits"
    fits.PrimaryHDU(np.zeros(SHAPE, np.float32), header=w.to_header(relax=True)).writeto(path)
    w2 = WCS(fits.getheader(path))
    check = cam.sensor_grid_px(40)
    want = sol.pixel_to_dir(check)
    for ww in (w, w2):
        ra, dec = ww.all_pix2world(check[:, 0], check[:, 1], 0)
        assert float(np.max(_angle(_vec(ra, dec), want))) * ARCSEC_PER_RAD < 1e-3
        wra, wdec = _radec(want)
        px = np.column_stack(ww.all_world2pix(wra, wdec, 0, tolerance=1e-9))
        assert np.abs(px - check).max() < 1e-4


def test_camera_of_another_sensor_refused():
    rng = np.random.default_rng(6)
    xy, dirs = _frame(rng, _vec(100.0, 20.0), 0.3, n=200)
    with pytest.raises(SolveError, match="camera model is for a sensor"):
        fit_plate(xy, dirs, shape=SHAPE, camera=CameraModel.identity((NY + 2, NX)))
    with pytest.raises(SolveError, match="CameraModel"):
        fit_plate(xy, dirs, shape=SHAPE, camera="none")


def test_identity_camera_changes_nothing():
    rng = np.random.default_rng(5)
    xy, dirs = _frame(rng, _vec(100.0, 20.0), 0.3, n=300)
    w = np.full(len(xy), 1.0 / (NOISE_PX * SCALE_ARCSEC) ** 2)
    plain = fit_plate(xy, dirs, weights=w, model="affine", shape=SHAPE)
    ident = fit_plate(xy, dirs, weights=w, model="affine", shape=SHAPE, camera=CameraModel.identity(SHAPE))
    assert plain.summary()["camera"] is False and plain.camera is None
    assert float(np.max(_angle(plain.pixel_to_dir(xy), ident.pixel_to_dir(xy)))) < 1e-12
    assert np.array_equal(plain.inliers, ident.inliers)
    assert np.abs(plain.dir_to_pixel(dirs) - ident.dir_to_pixel(dirs)).max() < 1e-9


def test_too_few_frames_and_bad_input():
    frames = _frames(1, n_frames=2, n=200)
    with pytest.raises(SolveError, match="too few") as e:
        fit_camera_model(frames)
    assert "\n" not in str(e.value)
    with pytest.raises(SolveError, match="base_model"):
        fit_camera_model(frames, base_model="affine+radial", min_frames=2)
    tiny = [CameraFrame(f.xy_px[:6], f.dirs[:6], f.weights[:6], None, SHAPE, None) for f in _frames(1, n_frames=3, n=200)]
    with pytest.raises(SolveError, match="too few") as e:
        fit_camera_model(tiny)
    assert "\n" not in str(e.value)
