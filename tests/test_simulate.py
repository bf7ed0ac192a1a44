"""Tests of the session simulator (dzc.simulate): forward geometry, rendering, noise, files, CLI.

All on the "small" preset (1024 x 1024 px of 36 um, same 3.5 deg field) with a synthetic
catalogue, so they need neither the catalogue store nor much time.
"""
from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from dzc.errors import DzcError, SessionError
from dzc.simulate import (ARCSEC, SessionSimulator, SimConfig, local_frame, plumb_line_deg,
                          rotation_angles_deg, simulate_session, synthetic_catalog)
from dzc import simulate_render as sr

# no faint stars, no instrument imperfections: the geometry on its own
IDEAL = dict(catalog="synthetic", faint_mag_max=10.0, axis_tilt_east_arcsec=0.0, axis_tilt_north_arcsec=0.0,
             axis_wobble_arcsec=0.0, optical_offset_x_arcmin=0.0, optical_offset_y_arcmin=0.0,
             distortion_corner_px=0.0, rotation_error_arcsec=0.0, encoder_noise_arcsec=0.0,
             image_motion_arcsec=0.0, tilt_noise_arcsec=0.0)


def small(**kw) -> SimConfig:
    return SimConfig.preset("small", **{"catalog": "synthetic", "faint_mag_max": 11.0, **kw})


@pytest.fixture(scope="module")
def ideal_sim():
    cfg = small(**IDEAL, xi_arcsec=0.0, eta_arcsec=0.0, azimuth_zero_deg=0.0, exptime_s=0.0,
                interval_s=10.0, scheme="list", rotation_angles_deg=(0.0, 0.0, 90.0, 180.0), noise_free=True,
                principal_offset_x_px=7.0, principal_offset_y_px=-3.0)
    return SessionSimulator(cfg)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "night"
    cfg = small(faint_mag_max=12.0, clouds=(3,), seed=5)
    truth = simulate_session(out, cfg)
    return out, cfg, truth


# --------------------------------------------------------------------------- geometry

def test_plumb_line_formula():
    phi, lam = plumb_line_deg(34.0, 109.0, 3.6, -7.2)
    assert phi == pytest.approx(34.001)
    assert (lam - 109.0) * math.cos(math.radians(34.0)) * 3600 == pytest.approx(-7.2)
    E, N, U = local_frame(34.0, 109.0)
    assert np.allclose(np.cross(E, N), U) and np.allclose(np.cross(N, U), E)


def test_plumb_line_falls_on_principal_point(ideal_sim):
    for i in range(ideal_sim.n):
        g = ideal_sim.frame_geometry(i)
        assert g["zenith_x_px"] == pytest.approx(g["principal_x_px"], abs=1e-9)
        assert g["zenith_y_px"] == pytest.approx(g["principal_y_px"], abs=1e-9)
        assert g["axis_x_px"] == pytest.approx(g["principal_x_px"], abs=1e-9)
        assert g["principal_x_px"] == pytest.approx(511.5 + 7.0) and g["principal_y_px"] == pytest.approx(511.5 - 3.0)


def test_star_pixels_match_independent_gnomonic_of_altaz(ideal_sim):
    """Azimuth zero 0, parity +1, no tilt: +y = north, +x = west, and a star at (alt, az) is at
    x − x0 = −f·cot(alt)·sin(az), y − y0 = f·cot(alt)·cos(az)."""
    import astropy.units as u
    from astropy.coordinates import AltAz, EarthLocation

    sim = ideal_sim
    data, tr = sim.render(0)
    st = tr["stars"]
    assert tr["n_stars"] > 30
    # the same stars through astropy here, without dzc's local frame
    idx = np.flatnonzero(sim.star_vec @ sim.zenith_vec[0] >= math.cos(math.radians(sim.frame_radius_deg)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # erfa: "distance overridden" for parallax-less stars
        c = sim.coords[idx].apply_space_motion(new_obstime=sim.t_start[0])
    cfg = sim.cfg
    loc = EarthLocation.from_geodetic(sim.lam_deg * u.deg, sim.phi_deg * u.deg, cfg.height_m * u.m)
    aa = c.transform_to(AltAz(obstime=sim.t_start[0], location=loc, pressure=cfg.pressure_used_hpa * u.hPa,
                              temperature=cfg.temperature_c * u.deg_C, relative_humidity=cfg.humidity_pct / 100,
                              obswl=cfg.wavelength_um * u.um))
    f = cfg.focal_length_mm * 1e3 / cfg.pixel_size_x_um
    cot = 1.0 / np.tan(aa.alt.rad)
    x = tr["principal_x_px"] - f * cot * np.sin(aa.az.rad)
    y = tr["principal_y_px"] + f * cot * np.cos(aa.az.rad)
    by_id = {int(sim.star_id[k]): (x[n], y[n]) for n, k in enumerate(idx)}
    for cid, xs, ys in zip(st["catalog_id"], st["x_px"], st["y_px"]):
        ex, ey = by_id[cid]
        assert xs == pytest.approx(ex, abs=1e-6) and ys == pytest.approx(ey, abs=1e-6)


def test_stars_drift_west_and_parity_mirrors():
    kw = dict(**IDEAL, azimuth_zero_deg=0.0, exptime_s=0.0, interval_s=30.0, scheme="list",
              rotation_angles_deg=(0.0, 0.0), noise_free=True)
    for parity in (1, -1):
        sim = SessionSimulator(small(**kw, parity=parity))
        (_, a), (_, b) = sim.render(0), sim.render(1)
        common = set(a["stars"]["catalog_id"]) & set(b["stars"]["catalog_id"])
        pa = {c: (x, y) for c, x, y in zip(a["stars"]["catalog_id"], a["stars"]["x_px"], a["stars"]["y_px"])}
        pb = {c: (x, y) for c, x, y in zip(b["stars"]["catalog_id"], b["stars"]["x_px"], b["stars"]["y_px"])}
        dx = np.array([pb[c][0] - pa[c][0] for c in common])
        dy = np.array([pb[c][1] - pa[c][1] for c in common])
        # 30 s of Earth rotation at 34 deg: 15.04"/s * cos(34.3 deg) * 30 s / 12.37"/px ~ 30 px westwards
        expect = 15.041 * math.cos(math.radians(34.3)) * 30 / sim.scale_x_arcsec
        assert np.median(dx) == pytest.approx(parity * expect, rel=0.02)
        assert abs(np.median(dy)) < 0.05 * expect


def test_rotation_is_clockwise_from_above(ideal_sim):
    """θ = 90°: the sky direction of image +y turns from north to east (north through east)."""
    E, N, U = ideal_sim.E, ideal_sim.N, ideal_sim.U
    p0, p90, p180 = ideal_sim.poses[0], ideal_sim.poses[2], ideal_sim.poses[3]
    assert np.allclose(p0.uy, N, atol=1e-12) and np.allclose(p0.ux, -E, atol=1e-12)  # +x = west: seen from below
    assert np.allclose(p90.uy, E, atol=1e-12) and np.allclose(p90.ux, N, atol=1e-12)
    assert np.allclose(p180.uy, -N, atol=1e-12)


def _opposite_residual(cfg, theta=(0.0, 180.0)):
    sim = SessionSimulator(cfg.replace(scheme="list", rotation_angles_deg=theta, exptime_s=0.0, interval_s=10.0))
    idx = np.flatnonzero(sim.star_vec @ sim.zenith_vec[0] >= math.cos(math.radians(1.7)))
    s = sim.star_directions(0, idx, (0.0,))[0]  # same sky for both turns
    x0, y0 = sim.poses[0].project(s)
    x1, y1 = sim.poses[1].project(s)
    g = sim.frame_geometry(0)
    assert sim.frame_geometry(1)["axis_x_px"] == pytest.approx(g["axis_x_px"], abs=1e-8)
    return np.hypot(x0 + x1 - 2 * g["axis_x_px"], y0 + y1 - 2 * g["axis_y_px"]), g


def test_opposite_frames_turn_180_about_the_axis_pixel():
    r, g = _opposite_residual(small(**IDEAL, principal_offset_x_px=20.0))
    assert r.max() < 1e-6
    # with the default instrument (tilt, 3' optical offset, distortion) still ~180° about the axis
    r, g = _opposite_residual(small(catalog="synthetic", faint_mag_max=10.0, axis_wobble_arcsec=0.0))
    assert r.max() < 0.1
    assert math.hypot(g["axis_x_px"] - g["principal_x_px"], g["axis_y_px"] - g["principal_y_px"]) > 10  # offset is real


def test_opposite_frames_in_rendered_truth():
    cfg = small(**IDEAL, exptime_s=0.01, interval_s=0.01, principal_offset_x_px=9.0)
    sim = SessionSimulator(cfg.replace(scheme="list", rotation_angles_deg=(0.0, 180.0)))
    (_, a), (_, b) = sim.render(0), sim.render(1)
    pb = {c: (x, y) for c, x, y in zip(b["stars"]["catalog_id"], b["stars"]["x_px"], b["stars"]["y_px"])}
    n = 0
    for c, x, y in zip(a["stars"]["catalog_id"], a["stars"]["x_px"], a["stars"]["y_px"]):
        if c in pb:
            n += 1
            assert x + pb[c][0] == pytest.approx(2 * a["axis_x_px"], abs=0.05)  # 10 ms of sky motion: 0.01 px
            assert y + pb[c][1] == pytest.approx(2 * a["axis_y_px"], abs=0.05)
    assert n > 20


def test_truth_is_the_time_average_of_the_trail():
    """The quadratic trail between three astropy epochs against 21 astropy epochs."""
    cfg = small(faint_mag_max=10.0, exptime_s=5.0, interval_s=10.0, image_motion_arcsec=0.3)
    sim = SessionSimulator(cfg)
    _, tr = sim.render(1)
    ids = np.array([c for c in tr["stars"]["catalog_id"]])
    idx = np.array([int(np.flatnonzero(sim.star_id == c)[0]) for c in ids[:40]])
    s = sim.star_directions(1, idx, np.linspace(0, 1, 21))
    x, y = sim.poses[1].project(s)
    w = np.full(21, 1.0)
    w[0] = w[-1] = 0.5  # trapezoid: the time average over the exposure
    mx = (x * w[:, None]).sum(0) / w.sum() + tr["image_motion_x_px"]
    my = (y * w[:, None]).sum(0) / w.sum() + tr["image_motion_y_px"]
    assert np.abs(mx - np.array(tr["stars"]["x_px"][:40])).max() < 1e-3
    assert np.abs(my - np.array(tr["stars"]["y_px"][:40])).max() < 1e-3
    assert np.hypot(x[-1] - x[0], y[-1] - y[0]).min() > 4  # 5 s of trail: ~5 px


def test_tiltmeter_cancels_between_opposite_frames():
    cfg = small(catalog="synthetic", faint_mag_max=10.0, axis_wobble_arcsec=0.0, tilt_noise_arcsec=0.0,
                scheme="list", rotation_angles_deg=(0.0, 90.0, 180.0, 270.0))
    sim = SessionSimulator(cfg)
    g = [sim.frame_geometry(i) for i in range(4)]
    tilt = math.hypot(cfg.axis_tilt_east_arcsec, cfg.axis_tilt_north_arcsec)
    for a, b in ((0, 2), (1, 3)):
        assert g[a]["tilt_x_arcsec"] + g[b]["tilt_x_arcsec"] == pytest.approx(2 * cfg.tilt_zero_x_arcsec, abs=1e-3)
        assert g[a]["tilt_y_arcsec"] + g[b]["tilt_y_arcsec"] == pytest.approx(2 * cfg.tilt_zero_y_arcsec, abs=1e-3)
    for gi in g:
        assert math.hypot(gi["tilt_true_x_arcsec"], gi["tilt_true_y_arcsec"]) == pytest.approx(tilt, rel=1e-3)
    # the plumb-line pixel circles the axis pixel at the tilt's radius
    r_px = [math.hypot(gi["zenith_x_px"] - gi["axis_x_px"], gi["zenith_y_px"] - gi["axis_y_px"]) for gi in g]
    assert np.allclose(r_px, tilt / sim.scale_x_arcsec, rtol=0.01)


def test_rotation_schemes():
    c16 = rotation_angles_deg("cycle16")
    assert list(c16) == [0, 45, 90, 135, 180, 225, 270, 315, 315, 270, 225, 180, 135, 90, 45, 0]
    assert len(rotation_angles_deg("cycle16", 20)) == 20
    assert list(rotation_angles_deg("pairs", 4)) == [0, 180, 0, 180]
    assert list(rotation_angles_deg("list", None, [10, 190])) == [10, 190]


# --------------------------------------------------------------------------- pixels

def _isolated(tr, fwhm_px, nx, margin):
    st = tr["stars"]
    x, y, f = (np.array(st[k]) for k in ("x_px", "y_px", "flux_e"))
    good = []
    for i in range(len(x)):
        d = np.hypot(x - x[i], y - y[i])
        near = (d < 10 * fwhm_px) & (d > 0) & (f > 1e-4 * f[i])
        if not near.any() and margin < x[i] < nx - 1 - margin and margin < y[i] < nx - 1 - margin:
            good.append(i)
    return good, x, y, f


@pytest.mark.parametrize("defocus", [0.0, 40.0])
def test_noise_free_centroid_equals_truth(defocus):
    cfg = small(faint_mag_max=10.0, noise_free=True, dtype="float32", exptime_s=2.0, defocus_arcsec=defocus,
                sky_gradient=0.3, image_motion_arcsec=0.5)
    sim = SessionSimulator(cfg)
    data, tr = sim.render(1)
    a, bx, by = sim.sky_plane
    yy, xx = np.mgrid[0:cfg.ny, 0:cfg.nx]
    img = (data.astype(float) - cfg.bias_adu) * cfg.gain_e_per_adu - (a + bx * xx + by * yy)
    good, x, y, f = _isolated(tr, sim.fwhm_px, cfg.nx, 20)
    peak_ok = f / (2 * math.pi * (sim.fwhm_px / 2.355) ** 2) < 0.5 * cfg.full_well_e
    good = [i for i in good if peak_ok[i] and f[i] > 1e3]
    assert len(good) >= 10
    h = int(math.ceil(3 * sim.fwhm_px + 3 + defocus / sim.scale_x_arcsec))
    errs = []
    for i in good:
        cx, cy = int(round(x[i])), int(round(y[i]))
        w = img[cy - h:cy + h + 1, cx - h:cx + h + 1]
        gy, gx = np.mgrid[cy - h:cy + h + 1, cx - h:cx + h + 1]
        s = w.sum()
        assert s == pytest.approx(f[i], rel=1e-3)  # flux conserved
        errs.append(math.hypot((w * gx).sum() / s - x[i], (w * gy).sum() / s - y[i]))
    assert max(errs) < 0.01


def test_moffat_flux_and_centroid():
    cfg = small(faint_mag_max=10.0, noise_free=True, dtype="float32", psf="moffat", moffat_beta=3.0, exptime_s=1.0)
    sim = SessionSimulator(cfg)
    stars = synthetic_catalog(sim.cone_ra_deg, sim.cone_dec_deg, sim.cone_radius_deg, seed=2)
    sim = SessionSimulator(cfg, catalog=stars[stars["mag"] > 8.5])  # no bright stars' wide wings
    data, tr = sim.render(0)
    a, bx, by = sim.sky_plane
    yy, xx = np.mgrid[0:cfg.ny, 0:cfg.nx]
    img = (data.astype(float) - cfg.bias_adu) * cfg.gain_e_per_adu - (a + bx * xx + by * yy)
    good, x, y, f = _isolated(tr, sim.fwhm_px, cfg.nx, 40)
    good = [i for i in good if 1e3 < f[i] < 1e5]
    assert good
    for i in good[:10]:
        cx, cy = int(round(x[i])), int(round(y[i]))
        h = 16
        w = img[cy - h:cy + h + 1, cx - h:cx + h + 1]
        gy, gx = np.mgrid[cy - h:cy + h + 1, cx - h:cx + h + 1]
        assert w.sum() == pytest.approx(f[i], rel=0.03)  # β = 3 wings beyond 5 FWHM: < 3 %
        assert (w * gx).sum() / w.sum() == pytest.approx(x[i], abs=0.02)
        assert (w * gy).sum() / w.sum() == pytest.approx(y[i], abs=0.02)


def test_noise_is_exact_in_distribution():
    """The fast sampler against direct Poisson + Gaussian draws, sky with a gradient and stars."""
    shape = (400, 500)
    a, bx, by = 30.0, 0.01, 0.02
    nm = sr.NoiseModel(shape, a, bx, by, gain_e_per_adu=1.7, read_noise_e=6.0, bias_adu=500.0,
                       full_well_e=2000.0, adc_max=1600)
    star = np.zeros(shape, np.float32)
    star[:, 400:] = 50.0
    star[:, 480:] = 5000.0  # saturating: full well 2000 e- -> 500 + 2000/1.7 = 1676 > adc 1600
    img = nm.expose(star, seed=3).astype(float)
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    lam = a + bx * xx + by * yy + star
    e = np.minimum(rng.poisson(lam), 2000.0) + 6.0 * rng.standard_normal(shape)
    ref = np.clip(np.floor(500.0 + e / 1.7 + 0.5), 0, 1600)
    for sl in (np.s_[:, :400], np.s_[:, 400:480]):
        m1, m2 = img[sl], ref[sl]
        assert m1.mean() == pytest.approx(m2.mean(), abs=4 * m2.std() / math.sqrt(m2.size) * 1.5)
        assert m1.var() == pytest.approx(m2.var(), rel=0.03)
    assert (img[:, 480:] == 1600).all()
    # histogram of a band of almost constant sky against the exact law (chi-square)
    band = img[:50, :400].ravel()
    lam_band = (a + bx * xx + by * yy)[:50, :400].ravel()
    from scipy import special, stats
    n = np.arange(band.min() - 2, band.max() + 3)
    k = np.arange(0, 200)
    g = special.ndtr(((n[:, None] + 0.5 - 500) * 1.7 - k) / 6.0) - special.ndtr(((n[:, None] - 0.5 - 500) * 1.7 - k) / 6.0)
    lam_grid = np.linspace(lam_band.min(), lam_band.max(), 41)
    w = np.histogram(lam_band, bins=np.append(lam_grid - 1e-9, lam_grid[-1] + 1e-9)[::1][:41])[0]
    p = (g @ stats.poisson.pmf(k[:, None], lam_grid[None, :40]) * w[None, :40]).sum(1)
    p /= p.sum()
    obs = np.array([(band == v).sum() for v in n])
    expct = p * band.size
    use = expct > 20
    chi2 = ((obs[use] - expct[use]) ** 2 / expct[use]).sum()
    assert chi2 < stats.chi2.ppf(0.9999, use.sum() - 1)


def test_noise_sampler_tables_are_cdfs():
    cdf, guide, adu0 = sr.adu_tables(np.array([0.5, 10.0, 200.0]), 1.5, 5.0, 100.0, 65535)
    assert np.all(np.diff(cdf, axis=1) >= 0) and np.all(cdf[:, -1] == 1.0)
    ncol = guide.shape[1]
    for j in range(3):
        for i in (0, ncol // 3, ncol - 1):
            g = guide[j, i]
            assert cdf[j, g] > i / ncol and (g == 0 or cdf[j, g - 1] <= i / ncol)


def test_same_seed_same_frame_and_hot_pixels_fixed():
    cfg = small(faint_mag_max=10.0, hot_pixel_fraction=1e-3, exptime_s=2.0)
    d1, t1 = SessionSimulator(cfg).render(2)
    sim = SessionSimulator(cfg)
    d2, t2 = sim.render(2)
    assert np.array_equal(d1, d2) and t1 == t2
    d3, _ = sim.render(3)
    assert not np.array_equal(d2, d3)
    hot = (sim.hot_y, sim.hot_x)
    bright = sim.hot_rate_e_per_s * cfg.exptime_s > 20 * cfg.read_noise_e
    assert bright.sum() > 50
    for d in (d2, d3):
        v = (d[hot].astype(float) - cfg.bias_adu) * cfg.gain_e_per_adu
        assert np.median(v[bright] / (sim.hot_rate_e_per_s[bright] * cfg.exptime_s)) == pytest.approx(1.0, abs=0.2)


def test_clouds_hide_stars():
    cfg = small(faint_mag_max=10.0, clouds=(1,), cloud_transmission=0.0)
    sim = SessionSimulator(cfg)
    _, tr = sim.render(1)
    c = tr["cloud"]
    assert c["kind"] == "opaque"
    t = np.array(tr["stars"]["transmission"])
    f = np.array(tr["stars"]["flux_e"])
    assert (t < 1e-3).sum() > 10 and (t > 0.999).sum() > 10
    assert np.all(f[t == 0] < 0.1)  # transmission rounded to 1e-6 in the truth
    assert sim.render(0)[1]["cloud"] is None


# --------------------------------------------------------------------------- files

def test_session_files_follow_the_frame_contract(session):
    from dzc.frames import read_frame, read_session

    out, cfg, truth = session
    s = read_session(out, require_pairs=True)
    assert len(s) == 16 and len(s.pairs) == 8
    assert [p.name for p in s.paths] == [f"frame_{i:03d}.fits" for i in range(16)]
    assert not (set(p.name for p in s.paths) & {"truth.json"})
    info, data = read_frame(out / "frame_003.fits")
    assert data.dtype == np.uint16 and data.shape == (1024, 1024)
    ft = truth["frames"][3]
    assert info.rotation_deg == pytest.approx(ft["rotatang_deg"] % 360, abs=1e-9)
    assert info.tilt_x_arcsec == pytest.approx(ft["tilt_x_arcsec"], abs=1e-4)
    assert info.t_mid.isot == ft["t_mid_utc"]
    assert info.site_lat_deg == cfg.lat_deg and info.site_lon_deg == pytest.approx(cfg.lon_deg, abs=1e-12)
    assert info.pressure_hpa == pytest.approx(cfg.pressure_used_hpa, abs=1e-9)
    assert info.header["BZERO"] == 32768


def test_truth_json_complete(session):
    out, cfg, truth = session
    on_disk = json.loads((out / "truth.json").read_text())
    assert on_disk["frames"][5]["stars"]["x_px"] == truth["frames"][5]["stars"]["x_px"]
    for k in ("pixel_origin", "config", "astronomical_latitude_deg", "astronomical_longitude_deg",
              "xi_arcsec", "eta_arcsec", "geodetic_latitude_deg", "derived"):
        assert k in on_disk
    phi, lam = plumb_line_deg(cfg.lat_deg, cfg.lon_deg, cfg.xi_arcsec, cfg.eta_arcsec)
    assert on_disk["astronomical_latitude_deg"] == phi and on_disk["astronomical_longitude_deg"] == lam
    assert on_disk["config"]["seed"] == 5 and on_disk["pixel_origin"] == 0
    for f in on_disk["frames"]:
        for k in ("file", "rotation_deg", "rotatang_deg", "axis_x_px", "axis_y_px", "zenith_x_px", "image_motion_x_px",
                  "tilt_x_arcsec", "cloud", "stars", "t_mid_utc"):
            assert k in f
        st = f["stars"]
        n = len(st["x_px"])
        assert n == f["n_stars"] > 100
        assert all(len(st[k]) == n for k in ("catalog_id", "in_catalog", "y_px", "mag", "flux_e", "transmission"))
        assert all((c is None) == (not ic) for c, ic in zip(st["catalog_id"], st["in_catalog"]))
        assert 0 < sum(st["in_catalog"]) < n  # catalogue and non-catalogue stars
    assert on_disk["frames"][3]["cloud"] is not None and on_disk["frames"][2]["cloud"] is None
    ax = [f["axis_x_px"] for f in on_disk["frames"]]
    assert max(ax) - min(ax) < 1e-6  # the rotation axis stays on one pixel


def test_synthetic_catalogue_written_beside_the_frames(session):
    from dzc.catalog import Catalog

    out, cfg, truth = session
    assert truth["derived"]["catalog_store"] == "synthetic_catalog.dzcat"
    cat = Catalog.open(out / "synthetic_catalog.dzcat")
    ids = set(cat.stars["catalog_id"].tolist())
    used = {c for f in truth["frames"] for c in f["stars"]["catalog_id"] if c is not None}
    assert used and used <= ids


def test_rendered_stars_are_where_the_truth_says(session):
    """A noisy frame: bright isolated stars' moments agree with the truth to ~0.05 px."""
    from dzc.frames import read_frame

    out, cfg, truth = session
    _, data = read_frame(out / "frame_000.fits")
    ft = truth["frames"][0]
    img = data.astype(float) - np.median(data)
    good, x, y, f = _isolated(ft, cfg.fwhm_px, cfg.nx, 15)
    good = [i for i in good if 2e4 < f[i] < 2e5]
    assert len(good) >= 3
    for i in good:
        cx, cy = int(round(x[i])), int(round(y[i]))
        w = img[cy - 6:cy + 7, cx - 6:cx + 7]
        gy, gx = np.mgrid[cy - 6:cy + 7, cx - 6:cx + 7]
        assert (w * gx).sum() / w.sum() == pytest.approx(x[i], abs=0.1)
        assert (w * gy).sum() / w.sum() == pytest.approx(y[i], abs=0.1)


def test_refuses_existing_frames(session, tmp_path):
    out, cfg, _ = session
    with pytest.raises(SessionError, match="already"):
        simulate_session(out, cfg)
    (tmp_path / "other.txt").write_text("x")  # a non-frame file does not block
    cfg2 = small(faint_mag_max=10.0, n_frames=2, scheme="pairs")
    simulate_session(tmp_path, cfg2)
    truth = simulate_session(tmp_path, cfg2.replace(n_frames=1), overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame_000.fits", "other.txt", "synthetic_catalog.dzcat",
                                                          "truth.json"]
    assert len(truth["frames"]) == 1


# --------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("kw, word", [
    (dict(lat_deg=91.0), "lat_deg"), (dict(parity=0), "parity"), (dict(exptime_s=-1.0), "exptime_s"),
    (dict(interval_s=0.5, exptime_s=1.0), "interval_s"), (dict(interval_s=1e-4, exptime_s=0.0), "interval_s"), (dict(scheme="spiral"), "scheme"),
    (dict(scheme="list"), "rotation_angles_deg"), (dict(clouds=(99,)), "clouds"), (dict(nx=4), "nx"),
    (dict(psf="airy"), "psf"), (dict(start_utc="yesterday"), "start_utc"), (dict(xi_arcsec=1e4), "xi_arcsec"),
    (dict(focal_length_mm=0.0), "focal_length_mm"), (dict(psf_fwhm_arcsec=1.0), "psf_fwhm_arcsec"),
    (dict(dtype="int8"), "dtype"), (dict(cloud_transmission=2.0), "cloud_transmission"),
    (dict(defects="nasty"), "defects"), (dict(defect_hot_pixels=-1), "defect_hot_pixels"),
    (dict(defect_hot_columns=1.5), "defect_hot_columns"), (dict(defect_trail_fraction=2.0), "defect_trail_fraction"),
    (dict(defects="harsh", noise_free=True), "defects"), (dict(defect_vignetting=1.0), "defect_vignetting"),
    (dict(defect_fixed_level_max_adu=70000.0), "defect_fixed_level"),
    (dict(timing_jitter_s=-0.1), "timing_jitter_s"), (dict(timing_jitter_s=10.5), "timing_jitter_s"),
    (dict(timing_jitter_s=float("nan")), "timing_jitter_s"), (dict(timing_jitter_s=float("inf")), "timing_jitter_s"),
    (dict(image_motion_east_arcsec=-1.0), "image_motion_east_arcsec"),
    (dict(image_motion_north_arcsec=float("inf")), "image_motion_north_arcsec"),
    (dict(image_motion_east_arcsec=float("nan")), "image_motion_east_arcsec"),
])
def test_bad_options_one_line_error(kw, word):
    with pytest.raises(DzcError, match=word) as exc:
        small(**kw)
    assert "\n" not in str(exc.value)


def test_bad_preset_and_parameter():
    with pytest.raises(DzcError, match="preset"):
        SimConfig.preset("hubble")
    with pytest.raises(DzcError, match="unknown simulation parameter"):
        SimConfig.preset("small", colour="red")


def test_epoch_outside_iers_table():
    from dzc.errors import EOPError

    with pytest.raises(EOPError, match="IERS"):
        SessionSimulator(small(faint_mag_max=10.0, start_utc="2090-01-01T00:00:00"))


def test_cli(tmp_path, capsys):
    from dzc.cli import main

    out = tmp_path / "s"
    rc = main(["-q", "simulate", str(out), "--preset", "small", "--catalog", "synthetic", "--frames", "2",
               "--scheme", "0,180", "--xi", "2.5", "--eta", "-1", "--lat", "40", "--lon", "-3.5", "--seed", "9",
               "--noise-free", "--set", "faint_mag_max=10", "--set", "sky_gradient=0.2", "--clouds", "1",
               "--image-motion-arcsec", "0.1", "--parity", "-1", "--exptime", "0.5", "--interval", "5"])
    assert rc == 0
    truth = json.loads((out / "truth.json").read_text())
    c = truth["config"]
    assert (c["xi_arcsec"], c["eta_arcsec"], c["lat_deg"], c["lon_deg"], c["parity"]) == (2.5, -1.0, 40.0, -3.5, -1)
    assert c["rotation_angles_deg"] == [0.0, 180.0] and c["sky_gradient"] == 0.2 and c["clouds"] == [1]
    assert len(truth["frames"]) == 2
    capsys.readouterr()
    for argv, word in ([str(out)], "already"), ([str(tmp_path / "t"), "--lat", "95"], "lat_deg"), \
            ([str(tmp_path / "t"), "--set", "nope=1"], "nope"), ([str(tmp_path / "t"), "--scheme", "a,b"], "scheme"), \
            ([str(tmp_path / "t"), "--preset", "tiny"], "preset"), ([str(tmp_path / "t"), "--set", "seed=x"], "seed"):
        rc = main(["simulate", *argv])
        err = capsys.readouterr().err
        assert rc == 2 and err.startswith("dzc: error:") and word in err and err.count("\n") == 1


def test_with_the_default_catalogue_store():
    """With the embedded store (when it is built; the catalogue's own tests build it)."""
    from dzc.catalog import default_store_path

    if not default_store_path().exists():
        pytest.skip("default catalogue store not built yet")
    sim = SessionSimulator(SimConfig.preset("small", exptime_s=0.5, faint_mag_max=10.0))
    _, tr = sim.render(0)
    ids = [c for c in tr["stars"]["catalog_id"] if c is not None]
    assert sim.catalog_limit_mag == pytest.approx(10.0, abs=0.11)
    assert 40 < len(ids) < 2000 and len(set(ids)) == len(ids)
    assert "dzc-default" in sim.catalog_name


def test_cloud_cover_fraction():
    """cloud_cover puts the cloud's edge so that the given fraction of the sensor is covered."""
    import numpy as np
    from dzc.simulate import SessionSimulator, SimConfig

    for cover in (0.3, 0.9):
        sim = SessionSimulator(SimConfig.preset("small", clouds=(1,), cloud_cover=cover))
        gx, gy = np.meshgrid(np.arange(0, 1024, 8), np.arange(0, 1024, 8))
        frac = (SessionSimulator.cloud_transmission(sim.clouds[1], gx, gy) < 0.5).mean()
        assert abs(frac - cover) < 0.02


# --------------------------------------------------------------------------- detector defects

def _defect_mask(sim, ft) -> np.ndarray:
    """Every pixel a defect of frame ``ft`` touches (from the truth alone)."""
    cfg = sim.cfg
    m = np.zeros((cfg.ny, cfg.nx), bool)
    d, fd = sim.defects_truth(), ft["defects"]
    m[d["hot_pixels"]["y_px"], d["hot_pixels"]["x_px"]] = True
    w = d["warm_clusters"]
    for x0, y0, n in zip(w["x0_px"], w["y0_px"], w["size_px"]):
        m[y0:y0 + n, x0:x0 + n] = True
    for c in d["hot_columns"] + d["cold_columns"]:
        m[c["y_start_px"]:c["y_end_px"] + 1, c["x_px"]] = True
    for px, py in zip(fd["cosmics"]["pixels_x"], fd["cosmics"]["pixels_y"]):
        m[py, px] = True
    for b in fd["bleeding"]:
        m[b["y_min_px"]:b["y_max_px"] + 1, b["x_min_px"]:b["x_max_px"] + 1] = True
    yy, xx = np.mgrid[0:cfg.ny, 0:cfg.nx]
    for t in fd["trails"]:
        dx, dy = t["x1_px"] - t["x0_px"], t["y1_px"] - t["y0_px"]
        m |= np.abs((xx - t["x0_px"]) * dy - (yy - t["y0_px"]) * dx) / math.hypot(dx, dy) < 6 * t["sigma_px"]
    return m


#: the local defects only (no vignetting, glow or bias offsets): the twin is exact elsewhere
LOCAL_ONLY = dict(defect_vignetting=0.0, defect_glow_e_per_s=0.0, defect_bias_jitter_adu=0.0)


@pytest.fixture(scope="module")
def harsh_pair():
    cfg = small(faint_mag_max=11.0, seed=6)
    return SessionSimulator(cfg), SessionSimulator(cfg.replace(defects="harsh"))


def test_defects_none_is_the_defect_free_renderer():
    """defects none (the default) = the renderer as it was: same pixels, bit for bit; a preset
    with every amount set to zero too."""
    import hashlib

    cfg = small(faint_mag_max=11.0, seed=2)
    assert cfg.defects == "none" and not cfg.defects_active
    d0, t0 = SessionSimulator(cfg).render(0)
    # frame 0 of this configuration rendered before the defects existed (same machine stack)
    assert hashlib.sha256(d0.tobytes()).hexdigest() == \
        "7ef726c7e3ad21244c292dc590b4b0a892536fd41157cdc18e91b5a7bfa74f57"
    zero = {k: (False if k == "defect_blooming" else 0) for k in
            ("defect_hot_pixels", "defect_fixed_pixels", "defect_saturated_pixels", "defect_warm_clusters",
             "defect_hot_columns", "defect_cold_columns", "defect_trail_fraction", "defect_cosmics_per_frame",
             "defect_full_well_e", "defect_blooming", "defect_vignetting", "defect_glow_e_per_s",
             "defect_bias_jitter_adu")}
    for c in (cfg.replace(defects="none"), cfg.replace(defects="harsh", **zero)):
        assert not c.defects_active
        d1, t1 = SessionSimulator(c).render(0)
        assert np.array_equal(d0, d1) and t0 == t1


def test_defect_streams_are_new_purposes():
    """Every defect kind draws from its own stream, none of them an existing one's."""
    import re
    import inspect
    import dzc.simulate as sim_mod

    names = set(re.findall(r'_rng\("([a-z_]+)"', inspect.getsource(sim_mod)))
    assert {"instrument", "seeing", "faint", "sensor", "cloud", "cosmic", "pixels"} <= names
    assert {n for n in names if n.startswith("defect_")} >= {"defect_hot", "defect_fixed", "defect_warm",
                                                          "defect_columns", "defect_glow", "defect_bias",
                                                          "defect_trail_frames", "defect_trail", "defect_cosmic",
                                                          "defect_noise"}
    code = [sum((k + 1) * ord(ch) for k, ch in enumerate(n)) for n in names]
    assert len(set(code)) == len(code)


def test_harsh_minimum_counts_on_both_presets():
    for preset in ("small", "kaf16803"):
        p = SimConfig.preset(preset, defects="harsh").defect_params()
        assert p["defect_hot_pixels"] + p["defect_fixed_pixels"] + p["defect_saturated_pixels"] >= 1500
        assert p["defect_fixed_pixels"] > 0 and p["defect_saturated_pixels"] > 0 and p["defect_warm_clusters"] > 0
        assert p["defect_hot_columns"] == 3 and p["defect_trails_per_frame"] == 2
        assert p["defect_trail_fraction"] == 0.25 and p["defect_cosmics_per_frame"] == 60
        assert p["defect_blooming"] and p["defect_vignetting"] > 0 and p["defect_glow_e_per_s"] > 0
        assert p["defect_bias_jitter_adu"] > 0
        t = SimConfig.preset(preset, defects="typical").defect_params()
        assert 100 <= t["defect_hot_pixels"] + t["defect_fixed_pixels"] + t["defect_saturated_pixels"] < 1000
        assert t["defect_hot_columns"] == 1 and 15 <= t["defect_cosmics_per_frame"] <= 20
    kaf = SimConfig.preset("kaf16803", defects="harsh").defect_params()
    assert kaf["defect_hot_pixels"] > SimConfig.preset("small", defects="harsh").defect_params()["defect_hot_pixels"]
    # a --set value overrides the preset's
    assert SimConfig.preset("small", defects="harsh", defect_hot_pixels=7).defect_params()["defect_hot_pixels"] == 7


def test_harsh_frames_have_the_defects(harsh_pair):
    sn, sh = harsh_pair
    d = sh.defects_truth()
    hp = d["hot_pixels"]
    assert len(hp["x_px"]) >= 1500 and {"dark", "fixed", "saturated"} == set(hp["kind"])
    assert len(d["hot_columns"]) == 3 and len(d["cold_columns"]) == 1 and len(d["warm_clusters"]["x0_px"]) >= 30
    assert len(d["trail_frames"]) == 4  # a quarter of the 16 frames
    assert d["vignetting"]["corner_falloff"] > 0 and d["glow"]["peak_e"] > 0 and any(d["bias_offset_adu"])
    assert d["full_well_e"] < sh.cfg.full_well_e and d["blooming"]
    for i in (0, d["trail_frames"][0]):
        data, ft = sh.render(i)
        fd = ft["defects"]
        assert fd["cosmics"]["source"].count("defect") >= 40
        assert fd["bias_offset_adu"] == d["bias_offset_adu"][i]
        assert sum(r["star_index"] is not None and r["bleeding"] for r in fd["bleeding"]) >= 1
        assert (data == 65535).sum() >= 120
    # the frame header says nothing about the defects (nor SATURATE)
    h = sh.header(0)
    assert h == sn.header(0) and "SATURATE" not in h


def test_fixed_level_pixels_are_constant(harsh_pair):
    _, sh = harsh_pair
    d = sh.defects_truth()["hot_pixels"]
    kind = np.array(d["kind"])
    x, y = np.array(d["x_px"]), np.array(d["y_px"])
    fixed, sat = kind == "fixed", kind == "saturated"
    level = np.array([v if v is not None else -1 for v in d["level_adu"]])
    assert np.all((level[fixed] >= 52000) & (level[fixed] <= 60000)) and np.all(level[sat] == 65535)
    assert len(set(level[fixed].tolist())) > 10  # each pixel its own level
    for i in (1, 2):
        data, _ = sh.render(i)
        assert np.array_equal(data[y[fixed], x[fixed]], level[fixed])
        assert np.all(data[y[sat], x[sat]] == 65535)


def test_hot_and_cold_columns(harsh_pair):
    _, sh = harsh_pair
    data, ft = sh.render(1)
    img = data.astype(float)
    d = sh.defects_truth()
    for c in d["hot_columns"]:
        ys = np.s_[c["y_start_px"]:c["y_end_px"] + 1]
        raised = np.median(img[ys, c["x_px"]]) - np.median(np.concatenate([img[ys, c["x_px"] - 2], img[ys, c["x_px"] + 2]]))
        assert raised == pytest.approx(c["offset_adu"], abs=3)
        if c["y_start_px"] > 10:  # a partial column: normal below its start
            below = np.median(img[:c["y_start_px"], c["x_px"]]) - np.median(img[:c["y_start_px"], c["x_px"] + 2])
            assert abs(below) < 3
    for c in d["cold_columns"]:
        ys = np.s_[c["y_start_px"]:c["y_end_px"] + 1]
        level0 = sh.cfg.bias_adu + ft["defects"]["bias_offset_adu"]
        assert np.median(img[ys, c["x_px"]]) - level0 < 0.5 * (np.median(img[ys, c["x_px"] + 2]) - level0)


def test_bleeding_star_gives_a_column_of_saturated_pixels():
    """Without anti-blooming a star above the full well spills along its column, up and down;
    with it (defect_blooming false) the saturated core stays compact."""
    cfg = small(faint_mag_max=11.0, seed=6, defects="harsh", **LOCAL_ONLY)
    sim = SessionSimulator(cfg)
    data, ft = sim.render(0)
    regions = [r for r in ft["defects"]["bleeding"] if r["star_index"] is not None]
    r = max(regions, key=lambda r: r["flux_e"])
    fw = sim.defect_full_well_e
    assert r["flux_e"] > 10 * fw
    height, width = r["y_max_px"] - r["y_min_px"] + 1, r["x_max_px"] - r["x_min_px"] + 1
    assert height >= 6 and height > width + 3
    col = int(round(r["x_px"]))
    seg = data[r["y_min_px"]:r["y_max_px"] + 1, col].astype(float)
    full = cfg.bias_adu + fw / cfg.gain_e_per_adu
    noise = cfg.read_noise_e / cfg.gain_e_per_adu
    run = np.abs(seg - full) < 5 * noise  # saturated: the full well + read noise
    assert run.sum() >= 5
    assert r["y_min_px"] < r["y_px"] - 2 and r["y_max_px"] > r["y_px"] + 2  # up and down
    # the same star with anti-blooming: clipped at the full well, no spill
    data2, ft2 = SessionSimulator(cfg.replace(defect_blooming=False)).render(0)
    r2 = [q for q in ft2["defects"]["bleeding"] if q["star_index"] == r["star_index"]][0]
    assert r2["y_max_px"] - r2["y_min_px"] + 1 <= width + 2 and not r2["bleeding"]


def test_twin_without_defects_is_identical_away_from_them(harsh_pair):
    """harsh and none with the same seed: the same stars, geometry, epochs, header; with only
    the local defects the pixels are identical wherever no defect lies; with the smooth ones
    (vignetting, glow, bias offset) the same random numbers still decide most pixels."""
    sn, _ = harsh_pair
    sl = SessionSimulator(sn.cfg.replace(defects="harsh", **LOCAL_ONLY))
    for i in (0, sl.trail_frames[0]):
        dn, tn = sn.render(i)
        dl, tl = sl.render(i)
        assert tn["stars"] == tl["stars"] and sn.header(i, tn) == sl.header(i, tl)
        assert {k: v for k, v in tn.items() if k not in ("defects", "stars")} == \
            {k: v for k, v in tl.items() if k not in ("defects", "stars")}
        m = _defect_mask(sl, tl)
        assert 0.005 < m.mean() < 0.2
        assert np.array_equal(dn[~m], dl[~m])
        assert (dn[m] != dl[m]).mean() > 0.5
    _, sh = harsh_pair
    dn, tn = sn.render(0)
    dh, th = sh.render(0)
    assert tn["stars"] == th["stars"]
    c = np.s_[412:612, 412:612]  # the centre: hardly vignetted, far from the glow
    m = _defect_mask(sh, th)[c]
    same = (dh[c].astype(int) - th["defects"]["bias_offset_adu"] == dn[c].astype(int))[~m]
    assert same.mean() > 0.6


def test_vignetting_dims_sky_and_stars():
    cfg = small(faint_mag_max=11.0, seed=6)
    sn, sv = SessionSimulator(cfg), SessionSimulator(cfg.replace(defect_vignetting=0.25))
    (dn, tn), (dv, tv) = sn.render(0), sv.render(0)
    st = tn["stars"]
    x, y, f = np.array(st["x_px"]), np.array(st["y_px"]), np.array(st["flux_e"])
    vg = sv.defects_truth()["vignetting"]
    v = 1 - vg["k_per_px2"] * ((x - vg["center_x_px"]) ** 2 + (y - vg["center_y_px"]) ** 2)
    g, b = cfg.gain_e_per_adu, cfg.bias_adu
    good, *_ = _isolated(tn, cfg.fwhm_px, cfg.nx, 15)
    good = [i for i in good if 3e4 < f[i] < 2e5]
    assert len(good) >= 5
    for i in good:
        xi, yi = int(round(x[i])), int(round(y[i]))
        w = np.s_[yi - 6:yi + 7, xi - 6:xi + 7]
        ratio = ((dv[w] - b) * g).sum() / ((dn[w].astype(float) - b) * g).sum()
        assert ratio == pytest.approx(v[i], abs=0.02)
    corner = np.s_[0:80, 0:80]
    sky = (dv[corner].astype(float) - b) * g
    sky = sky[np.abs(sky - np.median(sky)) < 5 * 20]
    lam = sv._defect_noise.lmap[corner].mean()
    assert sky.mean() == pytest.approx(lam, abs=5 * 20 / math.sqrt(sky.size))
    assert lam < 0.85 * sn.sky_e


def test_trails_only_on_the_listed_frames(harsh_pair):
    sn, sh = harsh_pair
    listed = sh.defects_truth()["trail_frames"]
    others = [i for i in range(sh.n) if i not in listed]
    g = sh.cfg.gain_e_per_adu
    for i in (listed[0], listed[-1], others[0]):
        dn, _ = sn.render(i)
        dh, th = sh.render(i)
        tr = th["defects"]["trails"]
        if i not in listed:
            assert tr == []
            continue
        assert len(tr) == 2
        for t in tr:
            # the trail crosses the frame: its end points lie on the edges
            for x, y in ((t["x0_px"], t["y0_px"]), (t["x1_px"], t["y1_px"])):
                assert min(abs(x + 0.5), abs(x - 1023.5), abs(y + 0.5), abs(y - 1023.5)) < 1e-6
            s = np.linspace(0.1, 0.9, 60)
            px = np.rint(t["x0_px"] + s * (t["x1_px"] - t["x0_px"])).astype(int)
            py = np.rint(t["y0_px"] + s * (t["y1_px"] - t["y0_px"])).astype(int)
            gain = np.median((dh[py, px].astype(float) - dn[py, px]) * g)
            assert gain > 0.3 * t["e_per_px"] / (math.sqrt(2 * math.pi) * t["sigma_px"])


def test_cli_defects(tmp_path, capsys):
    from dzc.cli import main

    out = tmp_path / "h"
    rc = main(["-q", "simulate", str(out), "--preset", "small", "--defects", "harsh", "--catalog", "synthetic",
               "--frames", "2", "--set", "faint_mag_max=10", "--set", "defect_cosmics_per_frame=30"])
    assert rc == 0
    truth = json.loads((out / "truth.json").read_text())
    d = truth["defects"]
    assert d["preset"] == "harsh" and truth["config"]["defects"] == "harsh"
    assert d["parameters"]["defect_cosmics_per_frame"] == 30.0 and len(d["hot_pixels"]["x_px"]) >= 1500
    for f in truth["frames"]:
        assert {"bias_offset_adu", "trails", "cosmics", "bleeding"} <= set(f["defects"])
    capsys.readouterr()
    for argv, word in (["--defects", "nasty"], "defects"), (["--set", "defect_hot_pixels=-5"], "defect_hot_pixels"), \
            (["--defects", "typical", "--noise-free"], "defects"):
        rc = main(["simulate", str(tmp_path / "t"), "--preset", "small", *argv])
        err = capsys.readouterr().err
        assert rc == 2 and err.startswith("dzc: error:") and word in err and err.count("\n") == 1


# --------------------------------------------------------------------------- clock errors, sky image motion

def _positions(tr) -> dict:
    st = tr["stars"]
    return {c: (x, y) for c, x, y in zip(st["catalog_id"], st["x_px"], st["y_px"]) if c is not None}


def _shift(a, b):
    """Per-star (dx, dy) of truth records b − a over their common catalogue stars."""
    pa, pb = _positions(a), _positions(b)
    common = sorted(set(pa) & set(pb))
    assert len(common) > 20
    return (np.array([pb[c][0] - pa[c][0] for c in common]), np.array([pb[c][1] - pa[c][1] for c in common]),
            common)


def test_timing_jitter_zero_header_is_the_true_start():
    from astropy.time import Time

    cfg = small(faint_mag_max=10.0, seed=2)
    assert cfg.timing_jitter_s == 0.0
    sim = SessionSimulator(cfg)
    _, tr = sim.render(0)
    h = sim.header(0, tr)
    assert h["DATE-OBS"] == tr["t_start_utc"] == tr["t_start_header_utc"] == "2025-10-15T14:00:00.000"
    assert tr["timing_error_s"] == 0.0
    for i in range(sim.n):
        assert sim.header(i)["DATE-OBS"] == sim.t_start[i].isot
        assert Time(sim.header(i)["DATE-OBS"], scale="utc") == sim.t_start[i] and sim.timing_error_s[i] == 0.0


def test_timing_jitter_only_the_header_lies():
    """jitter > 0: DATE-OBS = true start + the recorded error (ms); pixels and stars are those of
    the true epoch (identical to the session without jitter); a session started at the header's
    epoch would put the stars elsewhere (they drift ~1 px/s on the small preset)."""
    from astropy.time import Time

    kw = dict(**IDEAL, noise_free=True, dtype="float32", exptime_s=0.5, seed=4, azimuth_zero_deg=0.0)
    cfg0 = small(**kw, scheme="list", rotation_angles_deg=(0.0, 90.0, 180.0, 270.0))
    sim0 = SessionSimulator(cfg0)
    stars = sim0.catalog_stars  # the same stars for every session below (a synthetic cone follows the epoch)
    sim = SessionSimulator(cfg0.replace(timing_jitter_s=1.0), catalog=stars)
    errs = []
    for i in range(sim.n):
        ft = {"t_start_utc": sim.t_start[i].isot, "t_start_header_utc": sim.t_start_header[i].isot,
              "timing_error_s": float(sim.timing_error_s[i])}
        h = sim.header(i, sim.frame_geometry(i))
        assert h["DATE-OBS"] == ft["t_start_header_utc"] and len(h["DATE-OBS"].split(".")[1]) == 3
        assert sim.t_start[i] == sim0.t_start[i]
        dt = (Time(h["DATE-OBS"], scale="utc") - Time(ft["t_start_utc"], scale="utc")).to_value("s")
        assert dt == pytest.approx(ft["timing_error_s"], abs=1e-6)
        assert abs(dt - sim.timing_error_drawn_s[i]) <= 0.0005 + 1e-9  # the draw, rounded to ms
        errs.append(dt)
    assert np.std(errs) > 0.1 and max(map(abs, errs)) > 0.3
    assert np.array_equal(sim.timing_error_drawn_s, np.random.default_rng(
        [4, sum((k + 1) * ord(ch) for k, ch in enumerate("timing")), 0]).normal(0, 1.0, sim.n))
    d0, t0 = sim0.render(0)
    d1, t1 = sim.render(0)
    assert np.array_equal(d0, d1) and t0["stars"] == t1["stars"]
    assert t1["t_start_utc"] == t0["t_start_utc"] and t1["t_mid_utc"] == t0["t_mid_utc"]
    assert t1["timing_error_s"] == pytest.approx(errs[0], abs=1e-9) and t0["timing_error_s"] == 0.0
    assert {k: v for k, v in t1.items() if k not in ("t_start_header_utc", "timing_error_s")} == \
        {k: v for k, v in t0.items() if k not in ("t_start_header_utc", "timing_error_s")}
    assert sim.header(0, t1)["DATE-OBS"] != sim0.header(0, t0)["DATE-OBS"] or errs[0] == 0.0
    # the header's epoch would be wrong: a session really started then has the stars shifted
    hdr = small(**kw, scheme="list", rotation_angles_deg=(0.0, 90.0, 180.0, 270.0),
                start_utc=sim.t_start_header[0].isot)
    _, th = SessionSimulator(hdr, catalog=stars).render(0)
    dx, dy, _ = _shift(t1, th)
    drift = 15.041 * math.cos(math.radians(hdr.plumb_line_deg[0])) * errs[0] / sim.scale_x_arcsec  # westwards = +x
    assert abs(drift) > 0.2
    assert np.median(dx) == pytest.approx(drift, rel=0.03) and abs(np.median(dy)) < 0.05 * abs(drift) + 1e-3


def test_image_motion_on_the_sky_sign():
    """A star displaced towards east has its direction moved towards +E: with +y = north,
    +x = west (parity +1, θ = 0) east motion lowers x; at θ = 90° (+y = east) it raises y;
    north motion raises y at θ = 0.  Truth positions, pose.project of directions moved east and
    the rendered centroids agree."""
    kw = dict(**IDEAL, azimuth_zero_deg=0.0, exptime_s=1.0, noise_free=True, dtype="float32",
              scheme="list", rotation_angles_deg=(0.0, 90.0), seed=3, sky_gradient=0.0)
    sim0 = SessionSimulator(small(**kw))
    assert not sim0.image_motion_on_sky and np.all(sim0.motion_px == 0.0)
    sim = SessionSimulator(small(**kw, image_motion_east_arcsec=20.0, image_motion_north_arcsec=0.0))
    assert sim.image_motion_on_sky
    scale = sim.scale_x_arcsec
    # the seeing stream's normals, scaled per sky axis
    z = np.random.default_rng([3, sum((k + 1) * ord(ch) for k, ch in enumerate("seeing")), 0]).normal(0, 1, (2, 2))
    assert np.allclose(sim.motion_en_arcsec, z * [20.0, 0.0], rtol=0, atol=1e-12)
    for i, (ax, sgn) in enumerate(((0, -1.0), (1, +1.0))):
        d0, a = sim0.render(i)
        d1, b = sim.render(i)
        e = b["image_motion_east_arcsec"]
        assert abs(e) > 2.0 and b["image_motion_north_arcsec"] == 0.0
        dx, dy, common = _shift(a, b)
        want = np.zeros(2)
        want[ax] = sgn * e / scale
        assert np.allclose(dx, want[0], atol=1e-3 + 2e-3 * abs(e) / scale)
        assert np.allclose(dy, want[1], atol=1e-3 + 2e-3 * abs(e) / scale)
        assert (b["image_motion_x_px"], b["image_motion_y_px"]) == pytest.approx(tuple(want), abs=1e-4)
        assert b["image_motion_x_arcsec"] == pytest.approx(b["image_motion_x_px"] * scale, rel=1e-9)
        # independently: pose.project of the star directions moved towards +E by e
        pose = sim.poses[i]
        s = sim.star_directions(i, fractions=(0.0,))[0]
        x0, y0 = pose.project(s)
        central = np.hypot(x0 - 511.5, y0 - 511.5) < 150
        s_e = s + e * ARCSEC * sim.E
        x1, y1 = pose.project(s_e / np.linalg.norm(s_e, axis=1, keepdims=True))
        assert central.sum() > 3
        assert np.allclose(x1[central] - x0[central], b["image_motion_x_px"], atol=0.01)
        assert np.allclose(y1[central] - y0[central], b["image_motion_y_px"], atol=0.01)
        # the rendered pixels moved too: centroid of the brightest isolated star
        good, x, y, f = _isolated(a, sim.fwhm_px, 1024, 30)
        j = max(good, key=lambda k: f[k])
        cx, cy, h = int(round(x[j])), int(round(y[j])), int(math.ceil(4 * sim.fwhm_px + abs(e) / scale))
        cent = []
        cfg = sim.cfg
        for d in (d0, d1):
            w = (d[cy - h:cy + h + 1, cx - h:cx + h + 1].astype(float) - cfg.bias_adu) * cfg.gain_e_per_adu \
                - sim.sky_plane[0]
            gy, gx = np.mgrid[cy - h:cy + h + 1, cx - h:cx + h + 1]
            cent.append(((w * gx).sum() / w.sum(), (w * gy).sum() / w.sum()))
        assert cent[1][0] - cent[0][0] == pytest.approx(want[0], abs=0.05)
        assert cent[1][1] - cent[0][1] == pytest.approx(want[1], abs=0.05)
    # north at θ = 0: +y
    simn = SessionSimulator(small(**kw, image_motion_east_arcsec=0.0, image_motion_north_arcsec=20.0))
    n = simn.motion_en_arcsec[0, 1]
    assert simn.motion_px[0] == pytest.approx((0.0, n / scale), abs=1e-4)


def test_image_motion_other_component_defaults_and_truth_in_both_modes():
    kw = dict(faint_mag_max=10.0, seed=8, image_motion_arcsec=0.4, exptime_s=0.5)
    old = SessionSimulator(small(**kw))
    assert np.array_equal(old.motion_arcsec, np.random.default_rng(
        [8, sum((k + 1) * ord(ch) for k, ch in enumerate("seeing")), 0]).normal(0, 0.4, (old.n, 2)))
    new = SessionSimulator(small(**kw, image_motion_east_arcsec=1.2))  # north: image_motion_arcsec
    assert np.allclose(new.motion_en_arcsec, old.motion_arcsec * [3.0, 1.0], rtol=1e-12)
    for sim in (old, new):
        for i in range(sim.n):
            J = sim.sky_motion_jacobian(i)
            assert J @ sim.motion_en_arcsec[i] == pytest.approx(sim.motion_px[i], abs=1e-6)
        _, tr = sim.render(2)
        for k in ("image_motion_x_px", "image_motion_y_px", "image_motion_x_arcsec", "image_motion_y_arcsec",
                  "image_motion_east_arcsec", "image_motion_north_arcsec"):
            assert isinstance(tr[k], float)
        assert math.hypot(tr["image_motion_east_arcsec"], tr["image_motion_north_arcsec"]) == pytest.approx(
            math.hypot(tr["image_motion_x_arcsec"], tr["image_motion_y_arcsec"]), rel=1e-3)
    assert old.truth_header()["derived"]["image_motion_mode"].startswith("image")
    assert new.truth_header()["derived"]["image_motion_mode"].startswith("sky")


def test_cli_timing_and_sky_motion(tmp_path):
    from astropy.io import fits
    from dzc.cli import main

    out = tmp_path / "s"
    rc = main(["-q", "simulate", str(out), "--preset", "small", "--catalog", "synthetic", "--frames", "1",
               "--scheme", "0", "--noise-free", "--set", "faint_mag_max=9", "--timing-jitter", "0.25",
               "--image-motion-east", "0.6", "--image-motion-north", "0.1", "--seed", "5"])
    assert rc == 0
    truth = json.loads((out / "truth.json").read_text())
    c, ft = truth["config"], truth["frames"][0]
    assert (c["timing_jitter_s"], c["image_motion_east_arcsec"], c["image_motion_north_arcsec"]) == (0.25, 0.6, 0.1)
    assert fits.getheader(out / "frame_000.fits")["DATE-OBS"] == ft["t_start_header_utc"]
    assert ft["timing_error_s"] != 0.0 and ft["t_start_utc"] == "2025-10-15T14:00:00.000"
    assert {"image_motion_east_arcsec", "image_motion_north_arcsec"} <= set(ft)
