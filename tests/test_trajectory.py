"""Tests of dzc.trajectory and `dzc trajectory` (paper 001, eqs. 1–9)."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dzc.cli import main
from dzc.errors import SolveError
from dzc.trajectory import (
    EARTH_ROTATION_RATE_RAD_PER_S,
    axis_from_plates,
    earth_rotation_rad,
    fit_trajectory,
    on_sensor,
    physical_coefficients,
    physical_trajectory,
    refraction_constant_arcsec,
    rigorous_predict,
)

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "paper-tables"
TABLE2 = SHARED / "common_stars_image1_image2.csv"
TABLE1 = SHARED / "fov_image2_stars.csv"
F_PX = 600.0 / 0.009          # paper: f = 600 mm, 9 µm pixels


def _table2():
    if not TABLE2.exists():
        pytest.skip(f"paper tables not found at {SHARED} (shared/ must sit beside the repository)")
    rows = list(csv.DictReader(TABLE2.open()))
    ids = np.array([int(r["catalog_id"]) for r in rows])
    xy1 = np.array([[float(r["x1"]), float(r["y1"])] for r in rows])
    xy2 = np.array([[float(r["x2"]), float(r["y2"])] for r in rows])
    return ids, xy1, xy2


def _write(path, ids, xy, extra=True):
    with open(path, "w") as fh:
        fh.write("# pixel origin 0: centre of the first pixel\n")
        fh.write("catalog_id,x,y,flux\n" if extra else "catalog_id,x,y\n")
        for i, (x, y) in zip(ids, xy):
            fh.write(f"{i},{x},{y}" + (",100.0\n" if extra else "\n"))


# ----------------------------------------------------------------------------- paper table 2

def test_paper_table2_library():
    ids, xy1, xy2 = _table2()
    t = fit_trajectory(xy1, xy2, (2048, 2048), clip_sigma=None)
    # the paper prints a = 0.7086, b = 0.7058, c1 = −194.1574, c2 = 96.0100 from the same table;
    # the table's coordinates are rounded to 0.01 px, so c1/c2 can differ by ~0.01 px
    assert round(t.a, 4) == 0.7086
    assert round(t.b, 4) == 0.7058
    assert t.c1 == pytest.approx(-194.1574, abs=0.01)
    assert t.c2 == pytest.approx(96.0100, abs=0.01)
    assert t.n == 15
    # the default (clipped) fit keeps all 15 stars: none is an outlier
    assert fit_trajectory(xy1, xy2, (2048, 2048)).n == 15


def test_paper_table2_cli_json(tmp_path, capsys):
    ids, xy1, xy2 = _table2()
    _write(tmp_path / "A.csv", ids, xy1)
    _write(tmp_path / "B.csv", ids[::-1], xy2[::-1], extra=False)     # order must not matter
    rc = main(["trajectory", "--from", str(tmp_path / "A.csv"), "--to", str(tmp_path / "B.csv"),
               "--center", "2048,2048", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert round(out["a"], 4) == 0.7086 and round(out["b"], 4) == 0.7058
    assert abs(out["c1"] + 194.1574) < 0.01 and abs(out["c2"] - 96.0100) < 0.01
    assert out["n_common"] == 15 and out["rms_px"] < 0.5 and out["pixel_origin"] == 0


def test_paper_table2_cli_table(tmp_path, capsys):
    ids, xy1, xy2 = _table2()
    _write(tmp_path / "A.csv", ids, xy1)
    _write(tmp_path / "B.csv", ids, xy2)
    assert main(["trajectory", "--from", str(tmp_path / "A.csv"), "--to", str(tmp_path / "B.csv"),
                 "--center", "2048,2048"]) == 0
    out = capsys.readouterr().out
    assert "0.7086" in out and "-194.16" in out and "15 common" in out


def test_centre_changes_only_c():
    ids, xy1, xy2 = _table2()
    t1 = fit_trajectory(xy1, xy2, (2048, 2048))
    t2 = fit_trajectory(xy1, xy2, (0, 0))
    assert t1.a == pytest.approx(t2.a, abs=1e-12) and t1.b == pytest.approx(t2.b, abs=1e-12)
    assert t1.c1 != pytest.approx(t2.c1, abs=1.0)
    q = np.array([[100.0, 3000.0], [4000.0, 50.0]])
    np.testing.assert_allclose(t1.predict(q), t2.predict(q), atol=1e-8)


def test_leave_out_table2():
    """Fit on some common stars, predict the others (the paper's experiment and leave-one-out)."""
    ids, xy1, xy2 = _table2()
    if TABLE1.exists():   # the paper's own split: the 'missing' stars of table 1 are predicted
        missing = {int(r["catalog_id"]) for r in csv.DictReader(TABLE1.open()) if r["removed_as_missing"] == "1"}
        m = np.isin(ids, list(missing))
        t = fit_trajectory(xy1[~m], xy2[~m], (2048, 2048), clip_sigma=None)
        err = np.linalg.norm(t.predict(xy1[m]) - xy2[m], axis=1)
        print(f"\npaper split: fit on {(~m).sum()} stars, predict {m.sum()}: "
              f"RMS {np.sqrt(np.mean(err**2)):.3f} px, max {err.max():.3f} px")
        assert m.sum() == 7 and np.sqrt(np.mean(err ** 2)) < 1.0 and err.max() < 1.5
    errs = []
    for k in range(len(ids)):
        keep = np.arange(len(ids)) != k
        t = fit_trajectory(xy1[keep], xy2[keep], (2048, 2048), clip_sigma=None)
        errs.append(np.linalg.norm(t.predict(xy1[k:k + 1])[0] - xy2[k]))
    errs = np.array(errs)
    print(f"leave-one-out on 15 stars: RMS {np.sqrt(np.mean(errs**2)):.3f} px, max {errs.max():.3f} px")
    # the fit's own residual RMS is 0.37 px (length); leave-one-out is somewhat larger
    assert 0.3 < np.sqrt(np.mean(errs ** 2)) < 0.8


# ----------------------------------------------------------------------------- fit details

def test_fit_exact_and_inverse():
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 1000, (20, 2))
    a, b, c1, c2 = 0.6, 0.8, 12.5, -7.25
    c = np.array([500.0, 400.0])
    d = xy - c
    xy2 = np.column_stack([a * d[:, 0] - b * d[:, 1] + c1, b * d[:, 0] + a * d[:, 1] + c2]) + c
    t = fit_trajectory(xy, xy2, c)
    assert (t.a, t.b, t.c1, t.c2) == pytest.approx((a, b, c1, c2), abs=1e-9)
    assert t.rms_px < 1e-9 and t.rotation_deg == pytest.approx(np.degrees(np.arctan2(b, a)))
    np.testing.assert_allclose(t.inverse().predict(t.predict(xy)), xy, atol=1e-8)


def test_outlier_clipped():
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 2000, (30, 2))
    rot = np.radians(45.0)
    R = np.array([[np.cos(rot), -np.sin(rot)], [np.sin(rot), np.cos(rot)]])
    xy2 = (xy - 1000) @ R.T + 1000 + [150.0, -30.0] + rng.normal(0, 0.05, xy.shape)
    xy2[7] += [25.0, -10.0]                      # a mis-identified star
    t = fit_trajectory(xy, xy2, (1000, 1000))
    assert not t.used[7] and t.n == 29 and t.rms_px < 0.15
    plain = fit_trajectory(xy, xy2, (1000, 1000), clip_sigma=None)
    assert plain.n == 30 and plain.rms_px > 3
    # σ of the prediction is about the noise
    s = t.predict_sigma(xy[:3])
    assert np.all((s > 0.03) & (s < 0.1))


def test_fit_errors():
    with pytest.raises(SolveError, match="at least 2"):
        fit_trajectory([[1.0, 2.0]], [[3.0, 4.0]])
    with pytest.raises(SolveError, match="differ in shape"):
        fit_trajectory(np.zeros((3, 2)), np.zeros((4, 2)))
    with pytest.raises(SolveError, match="NaN"):
        fit_trajectory([[1.0, 2.0], [np.nan, 1.0]], [[3.0, 4.0], [1.0, 1.0]])
    with pytest.raises(SolveError, match="degenerate"):
        fit_trajectory([[1.0, 2.0], [1.0, 2.0]], [[3.0, 4.0], [1.0, 1.0]])
    with pytest.raises(SolveError, match=r"shape \(N, 2\)"):
        fit_trajectory(np.zeros((3, 3)), np.zeros((3, 3)))


def test_on_sensor_bounds():
    xy = np.array([[0.0, 0.0], [4095.0, 4095.0], [-0.01, 5.0], [5.0, 4095.01], [2000, 3000]])
    np.testing.assert_array_equal(on_sensor(xy, (4096, 4096)), [1, 1, 0, 0, 1])
    # NX and NY separately
    np.testing.assert_array_equal(on_sensor([[1500.0, 900.0], [900, 1500]], (2000, 1000)), [1, 0])
    np.testing.assert_array_equal(on_sensor(xy, (4096, 4096), margin_px=10), [0, 0, 0, 0, 1])


# ----------------------------------------------------------------------------- physics (eqs. 1–6)

def _enu(lat_deg, lon_deg):
    la, lo = np.radians(lat_deg), np.radians(lon_deg)
    U = np.array([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)])
    E = np.array([-np.sin(lo), np.cos(lo), 0.0])
    return E, np.cross(U, E), U


def _paper_camera_project(dirs_itrs, lat, lon, azimuth_deg, f):
    """Independent full computation: ITRS direction -> local (E, N, U) -> paper image (x0, y0)
    = −f (e, n)/u -> sensor (x, y) by eq. 1 inverted."""
    E, N, U = _enu(lat, lon)
    e, n, u = dirs_itrs @ E, dirs_itrs @ N, dirs_itrs @ U
    x0, y0 = -f * e / u, -f * n / u
    A = np.radians(azimuth_deg)
    return np.column_stack([x0 * np.cos(A) - y0 * np.sin(A), x0 * np.sin(A) + y0 * np.cos(A)])


@pytest.mark.parametrize("parity", [1, -1])
def test_physical_trajectory_vs_itrs_rotation(parity):
    """physical_trajectory (pole in the local frame) == rotating the ITRS directions about z."""
    lat, lon, A, phi, theta = 34.3, 109.1, 30.0, 45.0, 0.2
    rng = np.random.default_rng(5)
    E, N, U = _enu(lat, lon)
    off = rng.uniform(-0.025, 0.025, (40, 2))
    d1 = U + off[:, :1] * E + off[:, 1:] * N
    d1 /= np.linalg.norm(d1, axis=1)[:, None]
    d2 = d1 @ Rotation.from_rotvec([0, 0, -np.radians(theta)]).as_matrix().T   # Earth turned θ
    p1 = _paper_camera_project(d1, lat, lon, A, F_PX)
    p2 = _paper_camera_project(d2, lat, lon, A + phi, F_PX)
    if parity == -1:
        p1[:, 0] *= -1
        p2[:, 0] *= -1
    c = np.array([2047.5, 2047.5])
    pred = physical_trajectory(p1 + c, phi, theta, A, lat, F_PX, c, parity=parity)
    np.testing.assert_allclose(pred, p2 + c, atol=1e-6)


@pytest.mark.parametrize("theta", [0.0, 0.05, 0.2, 0.4])
def test_physical_coefficients_first_order(theta):
    """Eq. 7's coefficients from the physics agree with a fit to the exact trajectory to
    second order in θ (and exactly for θ = 0)."""
    rng = np.random.default_rng(6)
    c = np.array([2047.5, 2047.5])
    xy = rng.uniform(0, 4095, (60, 2))
    for parity in (1, -1):
        exact = physical_trajectory(xy, 45.0, theta, 20.0, 34.3, F_PX, c, parity=parity)
        t = fit_trajectory(xy, exact, c, clip_sigma=None)
        a, b, c1, c2 = physical_coefficients(45.0, theta, 20.0, 34.3, F_PX, parity=parity)
        th = np.radians(theta)
        r = 2900.0                    # largest distance from the centre (px)
        # neglected: O(θ²) and the θ·x·y/f, θ·x²/f terms the fit absorbs partly
        tol_ab = th ** 2 + th * r / F_PX + 1e-12
        tol_c = F_PX * th ** 2 + th * r ** 2 / F_PX + 1e-6
        assert abs(t.a - a) <= tol_ab and abs(t.b - b) <= tol_ab
        assert abs(t.c1 - c1) <= tol_c and abs(t.c2 - c2) <= tol_c
        if theta == 0.0:
            assert (t.a, t.b, t.c1, t.c2) == pytest.approx((a, b, c1, c2), abs=1e-9)
        # the floor of the paper's model: the non-similar part θ·r²/f
        assert t.rms_px <= 2 * th * 2900 ** 2 / F_PX + 1e-9


def test_physical_matches_paper_magnitudes():
    """The paper's fitted a, b (rotation 44.886°) and |c| = 216.6 px fit φ = 45°, θ ≈ 0.2°."""
    a, b, c1, c2 = physical_coefficients(45.0, 0.2, 0.0, 34.316, F_PX)
    assert np.degrees(np.arctan2(b, a)) == pytest.approx(44.887, abs=0.01)
    assert np.hypot(c1, c2) == pytest.approx(192.4, abs=1.0)


# ----------------------------------------------------------------------------- rigorous predictor

class _Camera:
    """A test camera fixed in ITRS: pixel = c + F·(d·ex, d·ey)/(d·ez) with attitude (ex, ey, ez)."""

    def __init__(self, M, c, F):
        self.M = np.asarray(M)       # rows ex, ey, ez in ITRS
        self.c = np.asarray(c, float)
        self.F = F

    def dir_to_pixel(self, d):
        q = np.asarray(d) @ self.M.T
        return self.c + self.F * q[:, :2] / q[:, 2:3]

    def pixel_to_dir(self, xy):
        u = (np.asarray(xy) - self.c) / self.F
        v = np.column_stack([u, np.ones(len(u))]) @ self.M
        return v / np.linalg.norm(v, axis=1)[:, None]

    def turned(self, axis, turn_deg):
        """The camera after the instrument turned clockwise from above by turn_deg about axis."""
        R = Rotation.from_rotvec(-np.asarray(axis) * np.radians(turn_deg)).as_matrix()
        return _Camera(self.M @ R.T, self.c, self.F)


def _instrument(lat=34.3, lon=109.1, tilt_arcsec=(4.0, -3.0), collimation_arcsec=(40.0, 25.0)):
    E, N, U = _enu(lat, lon)
    t = np.radians(np.array(tilt_arcsec) / 3600)
    axis = U + t[0] * E + t[1] * N
    axis /= np.linalg.norm(axis)
    k = np.radians(np.array(collimation_arcsec) / 3600)
    ez = axis + k[0] * E + k[1] * N
    ez /= np.linalg.norm(ez)
    ex = np.cross(N, ez)
    ex /= np.linalg.norm(ex)
    ey = np.cross(ez, ex)
    return axis, _Camera(np.array([ex, ey, ez]), (1023.5, 767.5), F_PX), U


def test_rigorous_predict_exact_and_axis_from_plates():
    axis, cam0, U = _instrument()
    rng = np.random.default_rng(7)
    t0, dt = 0.0, 40.0
    cams = [cam0.turned(axis, 45.0 * i) for i in range(3)]
    times = [t0 + dt * i for i in range(3)]
    # stars fixed on the sky: ITRS directions at t=0 around the zenith
    E = np.cross([0, 0, 1.0], U)
    E /= np.linalg.norm(E)
    N = np.cross(U, E)
    off = rng.uniform(-0.03, 0.03, (200, 2))
    s0 = U + off[:, :1] * E + off[:, 1:] * N
    s0 /= np.linalg.norm(s0, axis=1)[:, None]

    def at(t):
        return s0 @ Rotation.from_rotvec([0, 0, -EARTH_ROTATION_RATE_RAD_PER_S * t]).as_matrix().T

    xy = [c.dir_to_pixel(at(t)) for c, t in zip(cams, times)]
    # the axis and the turn from the two outer frames' plates
    ax, turn = axis_from_plates(cams[0], cams[2], (2048, 1536), up_hint=U)
    # (the angle by atan2 of |a x b| and a.b: arccos cannot tell angles below ~3 mas from 0)
    from dzc.geometry import ARCSEC_PER_RAD, angle_between_rad

    assert float(angle_between_rad(ax, axis)) * ARCSEC_PER_RAD < 1e-3
    assert turn == pytest.approx(90.0, abs=1e-9)
    for k in (0, 2):
        p = rigorous_predict(cams[k], xy[k], 45.0 * k, 45.0, times[k], times[1], ax)
        np.testing.assert_allclose(p, xy[1], atol=1e-5)
    # an axis error δ costs ~ 0.77·F·δ px at a 45° turn: 1″ → ~0.25 px
    p = rigorous_predict(cams[0], xy[0], 0.0, 45.0, times[0], times[1], U)
    err = np.linalg.norm(p - xy[1], axis=1)
    tilt = np.degrees(np.arccos(U @ axis)) * 3600
    assert err.max() == pytest.approx(0.765 * F_PX * np.radians(tilt / 3600), rel=0.05)


def _astropy_refracted(dirs, lat_deg, lon_deg, pressure_hpa, temperature_c, relative_humidity=0.0, wl_um=0.55):
    """Observed (refracted) ITRS directions of the geometric directions ``dirs`` at a site whose
    zenith is the geodetic normal at (lat, lon): astropy's AltAz without → with an atmosphere
    (ERFA's refco/atioq inside astropy, not dzc's code).  Returns (observed dirs, R arcsec)."""
    import warnings

    import astropy.units as u
    from astropy.coordinates import AltAz, EarthLocation, SkyCoord
    from astropy.time import Time

    E, N, U = _enu(lat_deg, lon_deg)
    alt = np.degrees(np.arcsin(np.clip(dirs @ U, -1, 1)))
    az = np.degrees(np.arctan2(dirs @ E, dirs @ N))
    loc = EarthLocation.from_geodetic(lon_deg * u.deg, lat_deg * u.deg, 0 * u.m)
    t = Time("2024-03-01T20:00:00", scale="utc")
    geo = AltAz(obstime=t, location=loc)
    obs = AltAz(obstime=t, location=loc, pressure=pressure_hpa * u.hPa, temperature=temperature_c * u.deg_C,
                relative_humidity=relative_humidity, obswl=wl_um * u.um)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")      # no IERS download: the rotation cancels AltAz -> AltAz
        c = SkyCoord(az=az * u.deg, alt=alt * u.deg, frame=geo).transform_to(obs)
    a, z = c.alt.rad[:, None], c.az.rad[:, None]
    out = np.cos(a) * (np.sin(z) * E + np.cos(z) * N) + np.sin(a) * U
    return out, (c.alt.deg - alt) * 3600


def _saastamoinen_arcsec(zd_rad, pressure_hpa, temperature_c, relative_humidity=0.0):
    """Closed form near the zenith (Saastamoinen 1972): R = 16.271″ tan z (P − 0.156 e)/T,
    e the water-vapour pressure (Magnus formula over water)."""
    e = relative_humidity * 6.1094 * np.exp(17.625 * temperature_c / (temperature_c + 243.04))
    return 16.271 * np.tan(zd_rad) * (pressure_hpa - 0.156 * e) / (273.15 + temperature_c)


def test_refraction_constant_against_astropy_and_a_closed_form():
    """R0 of ``R = R0 tan z`` against astropy's refraction near the zenith (its A of A tan z +
    B tan³ z, from ERFA) to 0.15 % (measured ≤ 0.05 %), and against Saastamoinen's closed form
    16.271″·P/T to 0.1 % (measured 0.006 %: the module's 16.27″ is that formula, rounded)."""
    zd = np.radians([0.5, 1.0, 2.0, 3.0])
    for p, t, rh in [(900.0, 0.0, 0.0), (1013.25, 10.0, 0.0), (700.0, -15.0, 0.0), (1040.0, 30.0, 0.0)]:
        r0 = refraction_constant_arcsec(p, t)
        dirs = np.cos(zd)[:, None] * _enu(34.3, 109.1)[2] + np.sin(zd)[:, None] * _enu(34.3, 109.1)[1]
        _, r_astropy = _astropy_refracted(dirs, 34.3, 109.1, p, t, rh)
        np.testing.assert_allclose(r0 * np.tan(zd), r_astropy, rtol=1.5e-3)
        np.testing.assert_allclose(r0 * np.tan(zd), _saastamoinen_arcsec(zd, p, t, rh), rtol=1e-3)


def test_rigorous_refraction_consistent():
    """With astropy's refraction in the 'truth' (not dzc's), the predictor with dzc's R0 is
    exact to < 1e-3 px (measured 1.6e-4 px); without refraction it is off by 0.01–0.2 px
    (measured 0.044 px)."""
    axis, cam0, U = _instrument(tilt_arcsec=(0, 0))
    r0_arcsec = refraction_constant_arcsec(900.0, 0.0)
    cam1 = cam0.turned(axis, 45.0)
    rng = np.random.default_rng(8)
    E = np.cross([0, 0, 1.0], U)
    E /= np.linalg.norm(E)
    N = np.cross(U, E)
    off = rng.uniform(-0.025, 0.025, (50, 2))
    s0 = U + off[:, :1] * E + off[:, 1:] * N
    s0 /= np.linalg.norm(s0, axis=1)[:, None]
    s1 = s0 @ Rotation.from_rotvec([0, 0, -EARTH_ROTATION_RATE_RAD_PER_S * 60]).as_matrix().T
    o0, r_0 = _astropy_refracted(s0, 34.3, 109.1, 900.0, 0.0)
    o1, _ = _astropy_refracted(s1, 34.3, 109.1, 900.0, 0.0)
    assert 0.5 < r_0.max() < 2.0          # ~ 53″ tan z at z ≤ 2°: lifted towards the zenith
    xy0 = cam0.dir_to_pixel(o0)
    xy1 = cam1.dir_to_pixel(o1)
    good = rigorous_predict(cam0, xy0, 0.0, 45.0, 0.0, 60.0, axis,
                            refraction_arcsec=r0_arcsec, zenith_itrs=U)
    bad = rigorous_predict(cam0, xy0, 0.0, 45.0, 0.0, 60.0, axis)
    assert np.abs(good - xy1).max() < 1e-3
    assert 0.01 < np.abs(bad - xy1).max() < 0.2


def test_earth_rotation_and_errors():
    from astropy.time import Time

    t0 = Time("2024-03-01T12:00:00", scale="utc")
    th = earth_rotation_rad(t0, t0 + 60.0 * __import__("astropy.units", fromlist=["s"]).s)
    assert np.degrees(th) * 3600 == pytest.approx(60 * 15.041067, rel=1e-6)
    assert earth_rotation_rad(0.0, 60.0) == pytest.approx(th, rel=1e-9)
    with pytest.raises(SolveError, match="both"):
        earth_rotation_rad(t0, 60.0)
    axis, cam0, U = _instrument()
    with pytest.raises(SolveError, match="cannot be determined"):
        axis_from_plates(cam0, cam0.turned(axis, 1.0), (2048, 1536))
    with pytest.raises(SolveError, match="non-zero"):
        rigorous_predict(cam0, [[1.0, 2.0]], 0, 45, 0, 40, [0, 0, 0])
