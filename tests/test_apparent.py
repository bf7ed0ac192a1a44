"""Apparent places vs astropy's independent chain (≤ 0.005 mas near the zenith for ordinary stars;
a Barnard-like star differs by the light-time term astropy leaves out), refraction about a given
zenith, frames and conventions."""
from __future__ import annotations

import warnings
import zlib

import astropy.units as u
import numpy as np
import pytest
from astropy.constants import c as c_light
from astropy.time import Time

from dzc.apparent import (ApparentPlaces, Atmosphere, Site, refract, refraction_coefficients, star_directions_itrs,
                          zenith_radec_deg)
from dzc.geometry import local_frame, lonlat_deg, unit_from_lonlat_deg
from dzc.catalog import CATALOG_DTYPE
from dzc.eop import default_earth_orientation
from dzc.errors import DzcError

MAS = np.pi / 180 / 3.6e6


@pytest.fixture(scope="module")
def astropy_same_eop():
    """Make astropy use the same IERS table (bundled, no download) so the comparison tests the
    transformation, not the tables."""
    from astropy.utils import iers

    iers.conf.auto_download = False
    eo = default_earth_orientation()
    with iers.earth_orientation_table.set(eo.table):
        yield eo


def _stars_near(ra0, dec0, n, rng, radius_deg=3.0):
    s = np.zeros(n, CATALOG_DTYPE)
    r = np.radians(radius_deg) * np.sqrt(rng.random(n))
    th = rng.random(n) * 2 * np.pi
    # exact offsets on the sphere around (ra0, dec0)
    import erfa

    ra, dec = erfa.tpstv(r * np.cos(th), r * np.sin(th), erfa.s2c(np.radians(ra0), np.radians(dec0)))[..., 0], None
    v = erfa.tpstv(r * np.cos(th), r * np.sin(th), erfa.s2c(np.radians(ra0), np.radians(dec0)))
    ra, dec = erfa.c2s(v)
    s["ra_deg"] = np.degrees(erfa.anp(ra))
    s["dec_deg"] = np.degrees(dec)
    s["ref_epoch_jyear"] = 2016.0
    s["pmra_masyr"] = rng.normal(0, 40, n)
    s["pmdec_masyr"] = rng.normal(0, 40, n)
    s["parallax_mas"] = rng.uniform(0.5, 80, n)
    s["has_pm"] = True
    s[0]["pmdec_masyr"] = 10362.0  # a Barnard-like fast star
    s[0]["parallax_mas"] = 548.0
    return s


def _angle_mas(a, b):
    return np.linalg.norm(a - b, axis=-1) / MAS  # chord = angle at these sizes


CASES = [
    (Site(34.3160, 109.1210, 400.0), "2018-02-03T14:21:07.5", Atmosphere(965.0, -3.0, 0.45, 0.60)),
    (Site(-33.9345, 18.4766, 20.0), "2021-07-15T21:00:00", Atmosphere(1015.0, 12.0, 0.80, 0.55)),  # south
    (Site(78.2297, 15.4077, 500.0), "2023-12-21T23:59:30", Atmosphere(950.0, -25.0, 0.70, 0.70)),  # Svalbard
    (Site(-0.5, -78.5, 2800.0), "2025-09-30T03:30:00", Atmosphere.standard(2800.0)),  # equator, west
    (Site(52.38, 9.72, 55.0), "2027-03-01T20:00:00", Atmosphere(1000.0, 5.0, 0.5, 0.65)),  # predicted EOP
]


@pytest.mark.parametrize("site,t_iso,atm", CASES)
def test_agrees_with_astropy_near_zenith(astropy_same_eop, site, t_iso, atm):
    from astropy.coordinates import AltAz, EarthLocation, ITRS, SkyCoord

    eo = astropy_same_eop
    t = Time(t_iso, scale="utc")
    zra, zdec = zenith_radec_deg(t, site.lat_deg, site.lon_deg, eo, site.height_m)
    s = _stars_near(zra, zdec, 40, np.random.default_rng(zlib.crc32(t_iso.encode())))
    ap = ApparentPlaces(t, site, eo)
    v = ap.directions_itrs(s)
    assert v.shape == (40, 3) and np.allclose(np.linalg.norm(v, axis=1), 1.0)

    loc = EarthLocation.from_geodetic(site.lon_deg * u.deg, site.lat_deg * u.deg, site.height_m * u.m)
    c = SkyCoord(s["ra_deg"] * u.deg, s["dec_deg"] * u.deg, distance=(1000.0 / s["parallax_mas"]) * u.pc,
                 pm_ra_cosdec=s["pmra_masyr"] * u.mas / u.yr, pm_dec=s["pmdec_masyr"] * u.mas / u.yr,
                 radial_velocity=0 * u.km / u.s, obstime=Time(2016.0, format="jyear", scale="tdb"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = c.apply_space_motion(new_obstime=t)
        # (1) no refraction: topocentric ITRS
        w = c.transform_to(ITRS(obstime=t, location=loc)).cartesian.xyz.value.T
        w /= np.linalg.norm(w, axis=1)[:, None]
        # (2) with refraction: AltAz through the geodetic local frame
        aa = c.transform_to(AltAz(obstime=t, location=loc, pressure=atm.pressure_hpa * u.hPa,
                                  temperature=atm.temperature_c * u.deg_C,
                                  relative_humidity=atm.relative_humidity, obswl=atm.wavelength_um * u.um))
    e, n, up = local_frame(site.lat_deg, site.lon_deg)
    alt, az = aa.alt.rad[:, None], aa.az.rad[:, None]
    wa = np.cos(alt) * (np.sin(az) * e + np.cos(az) * n) + np.sin(alt) * up
    vr = refract(v, up, atm)
    d_plain, d_refr = _angle_mas(v, w), _angle_mas(vr, wa)
    # the Barnard-like star 0 (10.4"/yr): erfa.pmpx moves it to the epoch at which its light passed
    # the barycentre (the Rømer delay, up to 499 s: (p·E_bary)/c), astropy's apply_space_motion to
    # the epoch itself, so the two differ by that delay times its proper motion (0.08-0.15 mas in
    # these cases); what remains is the chains' real difference
    from astropy.coordinates import get_body_barycentric

    ra0, dec0 = np.radians(s["ra_deg"][0]), np.radians(s["dec_deg"][0])
    p0 = np.array([np.cos(dec0) * np.cos(ra0), np.cos(dec0) * np.sin(ra0), np.sin(dec0)])
    earth_au = get_body_barycentric("earth", t).xyz.to_value(u.au)
    romer_mas = abs(p0 @ earth_au) * (u.au / c_light).to_value(u.yr) * np.hypot(s["pmra_masyr"][0], s["pmdec_masyr"][0])
    print(f"\n{t_iso}: ordinary stars max {d_plain[1:].max():.5f} mas (refracted {d_refr[1:].max():.5f}); "
          f"fast star {d_plain[0]:.4f} mas, minus its Rømer term {abs(d_plain[0] - romer_mas):.5f} mas")
    # measured over the 5 cases: ordinary stars ≤ 0.0019 mas (both); fast star ≤ 0.149 mas, ≤ 0.0023 mas
    # beyond its Rømer term (docs/apparent.md, "Accuracy"); limits ~2.5x (was 1 mas for all)
    assert d_plain[1:].max() <= 0.005 and d_refr[1:].max() <= 0.005, (d_plain[1:].max(), d_refr[1:].max())
    assert d_plain[0] <= 0.3 and d_refr[0] <= 0.3, (d_plain[0], d_refr[0])
    assert abs(d_plain[0] - romer_mas) <= 0.005 and abs(d_refr[0] - romer_mas) <= 0.005, (d_plain[0], romer_mas)
    # refraction itself is of the expected size (~ A tan z, a few arcsec at 3 deg)
    zd = np.arccos(np.clip(vr @ up, -1, 1))
    a, _ = refraction_coefficients(atm)
    assert np.allclose(_angle_mas(vr, v), a * np.tan(zd) / MAS, rtol=0.01, atol=1.0)
    assert np.all(zd < np.radians(3.2))


def test_zenith_radec_round_trip(astropy_same_eop):
    site = Site(34.3, 109.1, 400.0)
    t = Time("2025-03-10T15:00:00", scale="utc")
    zra, zdec = zenith_radec_deg(t, site.lat_deg, site.lon_deg, astropy_same_eop, site.height_m)
    s = np.zeros(1, CATALOG_DTYPE)
    s["ra_deg"], s["dec_deg"], s["ref_epoch_jyear"] = zra, zdec, 2016.0
    v = ApparentPlaces(t, site, astropy_same_eop).directions_itrs(s)
    lon, lat = lonlat_deg(v[0])
    assert abs(lon - site.lon_deg) * 3.6e6 * np.cos(np.radians(lat)) < 0.1
    assert abs(lat - site.lat_deg) * 3.6e6 < 0.1
    # arrays of epochs
    ts = t + np.arange(3) * 60 * u.s
    ras, decs = zenith_radec_deg(ts, site.lat_deg, site.lon_deg, astropy_same_eop)
    assert ras.shape == (3,)
    r1, d1 = zenith_radec_deg(ts[1], site.lat_deg, site.lon_deg, astropy_same_eop)
    assert (ras[1], decs[1]) == (r1, d1)
    # ~ the sidereal rate (60.16 s of RA per minute; the precessed pole adds ~0.1 s at J2025)
    assert abs((ras[1] - ras[0]) * 240 - 60.16) < 0.15


def test_multi_epoch_equals_single(astropy_same_eop):
    site = Site(-33.9, 18.5, 20.0)
    ts = Time("2024-05-05T22:00:00", scale="utc") + np.arange(4) * 30 * u.s
    s = _stars_near(150.0, -34.0, 25, np.random.default_rng(3))
    many = ApparentPlaces(ts, site, astropy_same_eop).directions_itrs(s)
    assert many.shape == (4, 25, 3)
    for k in range(4):
        one = ApparentPlaces(ts[k], site, astropy_same_eop).directions_itrs(s)
        assert _angle_mas(many[k], one).max() < 1e-6


def test_refraction_about_the_given_zenith():
    site = Site(45.0, 10.0, 0.0)
    atm = Atmosphere.standard(0.0)
    e, n, up = local_frame(site.lat_deg, site.lon_deg)
    zd = np.radians(2.0)
    v = np.cos(zd) * up + np.sin(zd) * n  # 2 deg north of the geodetic zenith
    # plumb line 10" south of the normal: refraction about it differs by ~ A * 10"/cos^2 z ~ 3 mas
    tilt = np.radians(10 / 3600)
    plumb = np.cos(tilt) * up - np.sin(tilt) * n
    d = _angle_mas(refract(v, up, atm), refract(v, plumb, atm))
    a, _ = refraction_coefficients(atm)
    assert 1.0 < d < 6.0 and d == pytest.approx(a * tilt / np.cos(zd) ** 2 / MAS, rel=0.05)
    # star at the given zenith: not moved; no atmosphere: not moved
    assert _angle_mas(refract(plumb, plumb, atm), plumb) < 1e-6
    assert np.array_equal(refract(v, up, None), v)
    assert _angle_mas(refract(v, up, Atmosphere.none()), v) < 1e-9
    # refraction lifts the star towards the zenith
    assert refract(v, up, atm) @ up > v @ up


def test_star_directions_convenience(astropy_same_eop):
    site = Site(10.0, -60.0, 0.0)
    t = Time("2022-01-01T05:00:00", scale="utc")
    s = _stars_near(*zenith_radec_deg(t, 10.0, -60.0, astropy_same_eop), 5, np.random.default_rng(1))
    plain = star_directions_itrs(s, t, site, astropy_same_eop)
    refr = star_directions_itrs(s, t, site, astropy_same_eop, Atmosphere.standard(0.0))
    assert np.allclose(refr, refract(plain, site.up_itrs, Atmosphere.standard(0.0)))


def test_frames_and_lonlat():
    e, n, up = local_frame(34.0, 109.0)
    assert np.allclose(np.cross(e, n), up) and np.isclose(e @ n, 0) and np.isclose(up @ n, 0)
    assert n[2] > 0 and e[2] == 0  # N points to the north pole, E is horizontal
    lon, lat = lonlat_deg(up)
    assert np.isclose(lon, 109.0) and np.isclose(lat, 34.0)
    lon, lat = lonlat_deg(unit_from_lonlat_deg(np.array([-179.5, 180.0, 0.0]), np.array([-89.0, 0.0, 89.9])))
    assert np.allclose(lon, [-179.5, 180.0, 0.0]) and np.allclose(lat, [-89.0, 0.0, 89.9])
    assert np.all((lon > -180) & (lon <= 180))


def test_atmosphere_and_site_validation():
    std = Atmosphere.standard(0.0)
    assert std.pressure_hpa == pytest.approx(1013.25) and std.temperature_c == 15.0
    high = Atmosphere.standard(3000.0)
    assert 690 < high.pressure_hpa < 710 and high.temperature_c == pytest.approx(-4.5)
    assert "standard atmosphere" in high.source
    with pytest.raises(DzcError, match="relative_humidity"):
        Atmosphere(1000, 10, 50, 0.55)  # percent instead of a fraction
    with pytest.raises(DzcError, match="pressure_hpa"):
        Atmosphere(float("nan"), 10, 0.5)
    with pytest.raises(DzcError, match="lat_deg"):
        Site(91.0, 0.0, 0.0)
    with pytest.raises(DzcError, match="height_m"):
        Site(0.0, 0.0, None)


def test_beyond_eop_table_is_refused():
    from dzc.errors import EOPError

    with pytest.raises(EOPError, match="allow-eop-extrapolation"):
        ApparentPlaces(Time("2040-01-01T00:00:00", scale="utc"), Site(0, 0, 0))
