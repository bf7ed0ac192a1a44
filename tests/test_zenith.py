"""The pair's fixed point, the tilt correction and the session mean, on camera models whose
answers are known (written here, independent of dzc.simulate and dzc.plate).  The test camera's
local east/north/up axes and its tiltmeter readings are closed forms written here (geodetic
formulas, the encoder's azimuths), checked against astropy's EarthLocation/AltAz — not
dzc.zenith's own ``local_en`` or ``sky_axes``."""
import math

import numpy as np
import pytest

from dzc.geometry import ARCSEC_PER_RAD, lonlat_deg
from dzc.zenith import (
    axis_covariance, axis_point, deflection_arcsec, honest_factor, joint_adjustment, pair_tilt_vector, plumb_line,
    student_factor,
    pair_variance_scale, session_mean, sky_axes,
)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def enu(lon_deg, lat_deg):
    """Closed-form local east, north, up (ITRS unit vectors) at geodetic (lon, lat): the up is
    the ellipsoid normal (cosφ cosλ, cosφ sinλ, sinφ), east (−sinλ, cosλ, 0),
    north (−sinφ cosλ, −sinφ sinλ, cosφ)."""
    la, lo = math.radians(lat_deg), math.radians(lon_deg)
    E = np.array([-math.sin(lo), math.cos(lo), 0.0])
    N = np.array([-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la)])
    U = np.array([math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)])
    return E, N, U


def horizontal(E, N, az_deg):
    """The horizontal direction at azimuth az (from north through east)."""
    a = math.radians(az_deg)
    return math.sin(a) * E + math.cos(a) * N


def rot(axis, ang):
    """Right-handed rotation matrix about ``axis`` by ``ang`` (rad)."""
    a = _unit(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K


class Camera:
    """A gnomonic camera at the plumb line (lon, lat), rotation axis tilted by (tilt_e, tilt_n)
    arcsec, optical axis off the rotation axis, principal point off centre, given parity.

    At turn 0 image +x points (on the sky, at the zenith) to azimuth az0 + 90°, and +y to
    azimuth az0 (parity +1: ey = up × ex, 90° before ex in azimuth) or az0 + 180° (parity −1).
    A turn θ clockwise from above (north through east) adds θ to both azimuths."""

    def __init__(self, lon=10.0, lat=45.0, tilt_e=3.0, tilt_n=-2.0, off_arcmin=(4.0, -3.0), f_px=1e4, pp=(520.0, 505.0),
                 az0_deg=20.0, parity=1):
        self.E, self.N, self.U = enu(lon, lat)
        E, N = self.E, self.N
        self.tilt_en = (tilt_e, tilt_n)
        self.az0, self.parity = az0_deg, parity
        self.A = _unit(self.U + (tilt_e * E + tilt_n * N) / ARCSEC_PER_RAD)
        # camera at turn 0: optical axis off A, sensor axes at azimuth az0
        o = _unit(self.A + (off_arcmin[0] * E + off_arcmin[1] * N) / 60 / 180 * math.pi)
        ex = horizontal(E, N, az0_deg + 90.0)
        ex = _unit(ex - (ex @ o) * o)
        ey = parity * np.cross(o, ex)
        self.frame0 = np.stack([ex, ey, o])
        self.f, self.pp = f_px, np.asarray(pp)

    def frame(self, theta_deg):
        R = rot(self.A, -math.radians(theta_deg))     # clockwise seen from above
        return self.frame0 @ R.T

    def pixel_to_dir(self, theta_deg):
        F = self.frame(theta_deg)

        def m(xy):
            xy = np.atleast_2d(xy)
            X = (xy[:, 0] - self.pp[0]) / self.f
            Y = (xy[:, 1] - self.pp[1]) / self.f
            v = X[:, None] * F[0] + Y[:, None] * F[1] + F[2]
            return _unit(v)
        return m

    def dir_to_pixel(self, theta_deg, v):
        F = self.frame(theta_deg)
        w = v @ F[2]
        return np.stack([self.pp[0] + self.f * (v @ F[0]) / w, self.pp[1] + self.f * (v @ F[1]) / w], -1)

    def sensor_azimuths(self, theta_deg):
        """Azimuths (deg, north through east) of the sky directions of image +x and +y at turn θ."""
        az_x = self.az0 + 90.0 + theta_deg
        return az_x, az_x - 90.0 * self.parity

    def sky_xy(self, theta_deg):
        """Closed-form sky directions of image +x, +y (horizontal at the site, from the azimuths)."""
        az_x, az_y = self.sensor_azimuths(theta_deg)
        return horizontal(self.E, self.N, az_x), horizontal(self.E, self.N, az_y)

    def tilt_reading(self, theta_deg, zero=(0.7, -1.1)):
        """TILTX/Y = component of (A − U) along the sky direction of image +x/+y, plus a zero offset:
        t_E sin(az) + t_N cos(az) with the azimuths of +x, +y (docs/frames.md, TILTX/TILTY)."""
        te, tn = self.tilt_en
        out = []
        for az, z in zip(self.sensor_azimuths(theta_deg), zero):
            a = math.radians(az)
            out.append(te * math.sin(a) + tn * math.cos(a) + z)
        return tuple(out)


def test_local_axes_match_astropy_altaz():
    """The closed-form east/north/up are astropy's AltAz directions az = 90°, az = 0°, alt = 90° at
    the geodetic site, and the azimuths of ``horizontal`` are astropy's (north through east)."""
    import astropy.units as u
    from astropy.coordinates import ITRS, AltAz, EarthLocation, SkyCoord
    from astropy.time import Time

    t = Time("2024-03-01T20:00:00", scale="utc")
    for lon, lat in [(10.0, 45.0), (-109.1, -34.3), (24.4, 60.2)]:
        loc = EarthLocation.from_geodetic(lon * u.deg, lat * u.deg, 100 * u.m)
        az = np.array([90.0, 0.0, 0.0, 137.0])
        alt = np.array([0.0, 0.0, 90.0, 0.0])
        c = SkyCoord(az=az * u.deg, alt=alt * u.deg, frame=AltAz(obstime=t, location=loc))
        v = c.transform_to(ITRS(obstime=t, location=loc)).cartesian.xyz.value.T
        v = _unit(v)
        E, N, U = enu(lon, lat)
        for got, want in zip(v, [E, N, U, horizontal(E, N, 137.0)]):
            assert np.linalg.norm(got - want) * ARCSEC_PER_RAD < 1e-3, (lon, lat, got, want)


@pytest.mark.parametrize("parity", [1, -1])
@pytest.mark.parametrize("theta", [0.0, 45.0, 135.0, 290.0])
def test_sky_axes_are_the_sensor_azimuths(parity, theta):
    """dzc.zenith.sky_axes at the axis pixel gives the sky directions of image +x, +y that the
    encoder's azimuths give: the same azimuths, to the camera's 5′ optical-axis offset (sky_axes'
    vectors are tangent at the axis A, 3.6″ from the zenith: compare in the plane normal to A)."""
    cam = Camera(parity=parity)
    ex, ey = sky_axes(cam.pixel_to_dir(theta), cam.dir_to_pixel(theta, cam.A))
    for got, want in zip((ex, ey), cam.sky_xy(theta)):
        want = _unit(want - (want @ cam.A) * cam.A)
        assert np.linalg.norm(got - want) < 2e-6, (got, want)     # measured 6e-7 rad (0.12″)


@pytest.mark.parametrize("parity", [1, -1])
@pytest.mark.parametrize("theta", [0.0, 45.0, 135.0, 290.0])
def test_axis_point_is_the_rotation_axis(parity, theta):
    cam = Camera(parity=parity)
    mi, mj = cam.pixel_to_dir(theta), cam.pixel_to_dir(theta + 180.3)   # not exactly 180°: still the axis
    ap = axis_point(mi, mj, (512, 512))
    true_px = cam.dir_to_pixel(theta, cam.A)
    assert np.allclose(ap.pixel, true_px, atol=1e-6)
    assert np.linalg.norm(np.cross(ap.direction, cam.A)) * ARCSEC_PER_RAD < 1e-6
    assert ap.mismatch_arcsec < 1e-6 and ap.iterations <= 6


@pytest.mark.parametrize("parity", [1, -1])
def test_tilt_correction_gives_the_plumb_line(parity):
    cam = Camera(parity=parity, tilt_e=5.0, tilt_n=-7.0)
    for theta in (0.0, 90.0, 225.0):
        mi, mj = cam.pixel_to_dir(theta), cam.pixel_to_dir(theta + 180.0)
        ap = axis_point(mi, mj, (512, 512))
        ex, ey = sky_axes(mi, ap.pixel)
        t = pair_tilt_vector(cam.tilt_reading(theta), cam.tilt_reading(theta + 180.0), ex, ey)
        u = plumb_line(ap.direction, t)
        err = np.linalg.norm(np.cross(u, cam.U)) * ARCSEC_PER_RAD
        assert err < 1e-4, err
        lon, lat = lonlat_deg(u)
        assert lon == pytest.approx(10.0, abs=1e-8) and lat == pytest.approx(45.0, abs=1e-8)


def test_tilt_sign():
    """A reading of +2" along +x means the axis leans 2" towards the sky direction of +x: the plumb
    line is 2" the other way from the axis."""
    cam = Camera(tilt_e=0.0, tilt_n=0.0)
    m = cam.pixel_to_dir(0.0)
    p = cam.dir_to_pixel(0.0, cam.A)
    ex, ey = sky_axes(m, p)
    t = pair_tilt_vector((2.0 + 0.5, 0.5), (-2.0 + 0.5, 0.5), ex, ey)
    u = plumb_line(cam.A, t)
    # +x at turn 0 points to azimuth az0 + 90° = 110°: the plumb line is 2" towards azimuth 290°
    wx, wy = cam.sky_xy(0.0)
    assert cam.sensor_azimuths(0.0)[0] == 110.0
    assert (u - cam.A) @ wx * ARCSEC_PER_RAD == pytest.approx(-2.0, abs=1e-5)
    assert abs((u - cam.A) @ wy) * ARCSEC_PER_RAD < 1e-5
    assert (u - cam.A) @ cam.E * ARCSEC_PER_RAD == pytest.approx(-2.0 * math.sin(math.radians(110.0)), abs=1e-5)
    assert (u - cam.A) @ cam.N * ARCSEC_PER_RAD == pytest.approx(-2.0 * math.cos(math.radians(110.0)), abs=1e-5)


def test_axis_covariance_half_for_opposite():
    cam = Camera()
    ap = axis_point(cam.pixel_to_dir(0.0), cam.pixel_to_dir(180.0), (512, 512))
    C = np.diag([4.0, 1.0])
    cov = axis_covariance(ap, C, C)
    assert np.allclose(cov, C / 2, rtol=1e-3)


def test_deflection_signs():
    xi, eta = deflection_arcsec(45.0 + 10 / 3600, 10.0 - 5 / 3600, 45.0, 10.0)
    assert xi == pytest.approx(10.0) and eta == pytest.approx(-5 * math.cos(math.radians(45)))
    _, eta = deflection_arcsec(0.0, -179.9999, 0.0, 179.9999)    # across the antimeridian
    assert eta == pytest.approx(0.72, abs=1e-6)


def test_session_mean_robust_and_honest():
    rng = np.random.default_rng(1)
    lat = 34.316 + rng.normal(0, 0.2, 8) / 3600
    lon = 109.121 + rng.normal(0, 0.2, 8) / 3600 / math.cos(math.radians(34.316))
    lat[3] += 20 / 3600     # one bad pair
    m = session_mean(lat, lon)
    assert not m.used[3] and m.n_used == 7
    assert abs(m.lat_deg - 34.316) * 3600 < 0.3 and abs(m.lon_deg - 109.121) * 3600 < 0.5
    assert m.sigma_lat_arcsec > m.std_lat_arcsec / math.sqrt(7)   # inflated for 6 dof
    assert honest_factor(1000) == pytest.approx(1.0, abs=0.01) and student_factor(1000) == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize("npairs,alpha", [(2, 0.0), (3, 0.0), (8, 0.0), (4, 0.01), (8, 0.01)])
def test_session_mean_coverage(npairs, alpha):
    """Errors beyond 3σ about 0.3 % of the time (isotropic Gaussian pair errors, as image motion
    gives), for the papers' 8 pairs and for sessions with very few pairs."""
    rng = np.random.default_rng(7 + npairs)
    bad = 0
    n = 4000
    for _ in range(n):
        lat = 10.0 + rng.normal(0, 0.3, npairs) / 3600
        lon = 20.0 + rng.normal(0, 0.3, npairs) / 3600 / math.cos(math.radians(10.0))
        m = session_mean(lat, lon, outlier_alpha=alpha)
        bad += abs(m.lat_deg - 10.0) * 3600 > 3 * m.sigma_lat_arcsec
        bad += abs(m.lon_deg - 20.0) * 3600 * math.cos(math.radians(10.0)) > 3 * m.sigma_lon_arcsec
    assert 0.0005 < bad / (2 * n) < 0.007


def test_session_mean_keeps_a_two_sigma_pair():
    """Four pairs, three agreeing closely: the fourth at ~2σ of image motion is no outlier."""
    lat = 34.0 + np.array([0.324, -0.017, -0.057, -0.007]) / 3600
    lon = 109.0 + np.array([-0.42, -0.065, -0.133, 0.105]) / 3600 / math.cos(math.radians(34))
    assert session_mean(lat, lon).used.all()


def test_session_mean_keeps_isotropic_scatter():
    """A pair that is far off in latitude only, but not beyond the scatter the other pairs show in
    longitude, is not an outlier (pair errors are isotropic)."""
    lat = 34.0 + np.array([0.04, 0.05, -0.01, -0.01, -0.23, 0.03, -0.02, -0.01]) / 3600
    lon = 109.0 + np.array([0.41, -0.08, 0.31, 0.19, -0.04, -0.01, 0.14, -0.04]) / 3600 / math.cos(math.radians(34))
    m = session_mean(lat, lon)
    assert m.used.all() and m.sigma_lat_arcsec == m.sigma_lon_arcsec


def test_session_mean_weights_a_poor_pair_down():
    """Pairs of unequal quality (few stars): a pair whose formal σ is 1″ counts 1/(0.25² + 1²)
    against 1/(0.25² + 0.01²) for the others, so its 1″ error barely moves the mean (equal
    weights: by 0.25″); equal formal σ give the plain mean, the same as no weights."""
    lat = 34.0 + np.array([0.05, -0.05, 0.02, -1.0]) / 3600
    lon = 109.0 + np.zeros(4) / 3600
    formal = np.array([[0.01, 0.01]] * 3 + [[1.0, 1.0]])
    g = pair_variance_scale(formal)
    assert g.mean(axis=0) == pytest.approx([1.0, 1.0]) and g[3, 0] / g[0, 0] == pytest.approx((0.25 ** 2 + 1) / (0.25 ** 2 + 1e-4))
    plain = session_mean(lat, lon, outlier_alpha=0.0)
    weighted = session_mean(lat, lon, weights=1 / g, outlier_alpha=0.0)
    assert (plain.lat_deg - 34.0) * 3600 == pytest.approx(-0.245, abs=1e-9)
    w = 1 / g[:, 0]
    assert (weighted.lat_deg - 34.0) * 3600 == pytest.approx(np.sum(w * [0.05, -0.05, 0.02, -1.0]) / w.sum(), abs=1e-9)
    assert abs(weighted.lat_deg - 34.0) * 3600 < 0.07
    same = session_mean(lat, lon, weights=np.full(4, 3.0), outlier_alpha=0.0)
    assert same.lat_deg == pytest.approx(plain.lat_deg, abs=1e-12) and same.sigma_lat_arcsec == pytest.approx(plain.sigma_lat_arcsec)
    # the outlier test, weighted: the poor pair's 1″ is within its own σ (no rejection) while the
    # same 1″ in a good pair is rejected
    assert session_mean(lat, lon, weights=1 / g).used.all()
    assert not session_mean(lat, lon, weights=1 / pair_variance_scale(np.full((4, 2), 0.01))).used[3]
    with pytest.raises(ValueError, match="weights"):
        session_mean(lat, lon, weights=[1, 1, 0, 1])


def test_joint_adjustment_recovers_plumb():
    cam = Camera(tilt_e=4.0, tilt_n=1.0)
    thetas = [0, 45, 90, 135, 180, 225, 270, 315]
    maps = [cam.pixel_to_dir(t) for t in thetas]
    tilts = [cam.tilt_reading(t) for t in thetas]
    j = joint_adjustment(maps, (512, 512), tilts_arcsec=tilts)
    assert np.allclose(j.pixel, cam.dir_to_pixel(0.0, cam.A), atol=1e-4)
    assert np.linalg.norm(np.cross(j.plumb, cam.U)) * ARCSEC_PER_RAD < 1e-3


def test_joint_adjustment_minimum_is_scipy_least_squares():
    """The joint adjustment's own Gauss–Newton (no scipy.optimize import in a solve) finds the
    minimum scipy.optimize.least_squares finds, from a start 40 px off, with image motion."""
    from scipy.optimize import least_squares

    from dzc.geometry import gnomonic, unit
    from dzc.zenith import _gauss_newton_2

    rng = np.random.default_rng(8)
    cam = Camera(tilt_e=-3.0, tilt_n=2.0)
    thetas = [0, 45, 90, 135, 180, 225, 270, 315]

    def moved(m, delta_rad):      # a frame's image motion: all its directions shifted alike
        return lambda xy: unit(m(xy) + delta_rad)

    maps = [moved(cam.pixel_to_dir(t), rng.normal(0, 0.3 / ARCSEC_PER_RAD, 3)) for t in thetas]

    def resid(p):
        d = np.array([m(p[None])[0] for m in maps])
        return gnomonic(d, unit(d.mean(axis=0)))[0].ravel() * ARCSEC_PER_RAD

    p0 = np.array(cam.dir_to_pixel(0.0, cam.A)) + [40.0, -25.0]
    ref = least_squares(resid, p0, x_scale=100.0, xtol=1e-12, ftol=1e-12).x
    got = _gauss_newton_2(resid, p0)
    assert np.allclose(got, ref, atol=1e-6)
    assert np.sum(resid(got) ** 2) <= np.sum(resid(ref) ** 2) * (1 + 1e-9)      # both at the residuals' rounding
