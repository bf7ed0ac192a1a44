"""Independent references for what dzc's simulator shares with its solver (issue 15).

``dzc simulate`` writes its frames with dzc.frames.make_header/write_frame, the solver reads them
with dzc.frames.read_frame_info, and both refract with erfa.refco: a mistake in a keyword's
meaning (TILTX/TILTY swapped, the ROTATANG sense, SITELONG east or west, DATE-OBS start or mid
exposure) or in the refraction would pass every simulated end-to-end test.  Here

(a) frames written by a minimal writer of this file (astropy.io.fits directly, following
    docs/frames.md) are read back with the documented meaning of each keyword, and
    make_header writes the same keywords with the same meaning;
(b) dzc.apparent's refraction near the zenith is compared with astropy's AltAz refraction and
    with closed forms (Saastamoinen; Saemundsson with Meeus' pressure/temperature factor);
(c) the two sessions of an independent renderer (``../shared/independent-sessions``: its own
    camera model, header writer and astropy refraction) are solved and compared with their truth,
    and the encoder's sense is checked by predicting each frame's stars from its neighbours.
"""
from __future__ import annotations

import json
import math
import time
import warnings
from pathlib import Path

import astropy.units as u
import numpy as np
import pytest
from astropy.io import fits
from astropy.time import Time

from dzc.frames import make_header, read_frame_data, read_frame_info, read_session, write_frame



# ============================================================================ (a) the frame contract

def minimal_cards(*, start_utc: str, exptime_s: float, focal_mm: float, pixel_x_um: float, pixel_y_um: float | None,
                  lat_deg, lon_east_deg, height_m: float, encoder_deg: float | None = None,
                  tilt_along_x_arcsec: float | None = None, tilt_along_y_arcsec: float | None = None,
                  pressure_hpa: float | None = None, air_c: float | None = None, humidity_pct: float | None = None,
                  date_avg_utc: str | None = None) -> dict:
    """The keywords of docs/frames.md for these physical quantities, written from the table there
    (not from dzc's code): DATE-OBS the UTC *start*, EXPTIME s, FOCALLEN mm, XPIXSZ/YPIXSZ µm,
    SITELAT/SITELONG geodetic degrees with the longitude east-positive, SITEELEV m, ROTATANG the
    encoder (clockwise from above), TILTX/TILTY arcsec along the sky direction of image +x/+y,
    PRESSURE hPa, AIRTEMP °C, HUMIDITY %."""
    cards = {"DATE-OBS": start_utc, "EXPTIME": exptime_s, "FOCALLEN": focal_mm, "XPIXSZ": pixel_x_um,
             "SITELAT": lat_deg, "SITELONG": lon_east_deg, "SITEELEV": height_m}
    optional = {"YPIXSZ": pixel_y_um, "ROTATANG": encoder_deg, "TILTX": tilt_along_x_arcsec,
                "TILTY": tilt_along_y_arcsec, "PRESSURE": pressure_hpa, "AIRTEMP": air_c,
                "HUMIDITY": humidity_pct, "DATE-AVG": date_avg_utc}
    cards.update({k: v for k, v in optional.items() if v is not None})
    return cards


def write_minimal_frame(path: Path, cards: dict, data: np.ndarray | None = None) -> Path:
    """A frame written with astropy.io.fits alone: the pixels data[y, x] (NAXIS1 = x) in the
    primary HDU, then the cards."""
    hdu = fits.PrimaryHDU(np.zeros((6, 8), np.int16) if data is None else data)
    for k, v in cards.items():
        hdu.header[k] = v
    hdu.writeto(path)
    return path


# distinct values for every keyword, so that a swap or a sign shows
PHYS = dict(start_utc="2026-03-01T20:00:00.000", exptime_s=0.3, focal_mm=600.0, pixel_x_um=9.0, pixel_y_um=7.4,
            lat_deg=-34.316, lon_east_deg=250.5, height_m=1234.5, encoder_deg=-45.0,
            tilt_along_x_arcsec=1.25, tilt_along_y_arcsec=-3.5, pressure_hpa=960.0, air_c=-2.0, humidity_pct=55.0)


def _same_instant(a: Time, b: Time, tol_s: float = 1e-6) -> bool:
    return abs((a - b).to_value(u.s)) < tol_s


def test_reader_gives_each_keyword_its_documented_meaning(tmp_path):
    data = np.zeros((6, 8), np.int16)
    data[2, 5] = 77                                  # the pixel x = 5, y = 2 (origin 0)
    info = read_frame_info(write_minimal_frame(tmp_path / "f.fits", minimal_cards(**PHYS), data))
    start = Time("2026-03-01T20:00:00", scale="utc")
    assert _same_instant(info.t_start, start)                       # DATE-OBS: the start …
    assert _same_instant(info.t_mid, start + 0.15 * u.s)            # … the epoch is mid-exposure
    assert info.exptime_s == 0.3
    assert (info.naxis1, info.naxis2) == (8, 6)                     # NAXIS1 is x
    assert info.focal_length_mm == 600.0
    assert (info.pixel_size_x_um, info.pixel_size_y_um) == (9.0, 7.4)
    assert info.site_lat_deg == -34.316
    assert info.site_lon_deg == pytest.approx(-109.5, abs=1e-12)    # 250.5° east = 109.5° west
    assert info.site_height_m == 1234.5
    assert info.rotation_deg == 315.0                               # the encoder reading, mod 360
    assert (info.tilt_x_arcsec, info.tilt_y_arcsec) == (1.25, -3.5)  # x is x, signs kept
    assert (info.pressure_hpa, info.temperature_c, info.humidity_pct) == (960.0, -2.0, 55.0)
    img = read_frame_data(tmp_path / "f.fits", info)
    assert img.shape == (6, 8) and img[2, 5] == 77 and np.count_nonzero(img) == 1


def test_reader_date_avg_angles_and_alternatives(tmp_path):
    # DATE-AVG, when present, is the epoch
    p = write_minimal_frame(tmp_path / "avg.fits", minimal_cards(**dict(PHYS, date_avg_utc="2026-03-01T20:00:00.400")))
    info = read_frame_info(p)
    assert _same_instant(info.t_mid, Time("2026-03-01T20:00:00.4", scale="utc"))
    assert _same_instant(info.t_start, Time("2026-03-01T20:00:00", scale="utc"))
    # sexagesimal strings with hemisphere letters: south and west are negative
    p = write_minimal_frame(tmp_path / "sexa.fits", minimal_cards(**dict(PHYS, lat_deg="34 18 57.6 S", lon_east_deg="W109 07")))
    info = read_frame_info(p)
    assert info.site_lat_deg == pytest.approx(-34.316, abs=1e-9)
    assert info.site_lon_deg == pytest.approx(-(109 + 7 / 60), abs=1e-9)
    # OBSGEO-B/L/H instead of SITELAT/SITELONG/SITEELEV; no YPIXSZ: square pixels
    cards = {k: v for k, v in minimal_cards(**dict(PHYS, pixel_y_um=None)).items() if not k.startswith("SITE")}
    cards.update({"OBSGEO-B": 60.2172, "OBSGEO-L": 24.3953, "OBSGEO-H": 61.0})
    info = read_frame_info(write_minimal_frame(tmp_path / "geo.fits", cards))
    assert (info.site_lat_deg, info.site_lon_deg, info.site_height_m) == (60.2172, 24.3953, 61.0)
    assert info.pixel_size_y_um == 9.0


def test_make_header_writes_the_minimal_writers_keywords_with_the_same_meaning(tmp_path):
    start = Time("2026-03-01T20:00:00", scale="utc")
    h = make_header(date_obs=start, exptime_s=0.3, focal_length_mm=600.0, pixel_size_x_um=9.0, pixel_size_y_um=7.4,
                    site_lat_deg=-34.316, site_lon_deg=-109.5, site_height_m=1234.5, rotation_deg=315.0,
                    tilt_x_arcsec=1.25, tilt_y_arcsec=-3.5, pressure_hpa=960.0, temperature_c=-2.0, humidity_pct=55.0)
    mine = minimal_cards(**dict(PHYS, lon_east_deg=-109.5, encoder_deg=315.0))
    for key, want in mine.items():
        assert key in h, key
        if key == "DATE-OBS":      # the start of the exposure, not its middle
            assert _same_instant(Time(h[key], scale="utc"), Time(want, scale="utc")), h[key]
        else:
            assert h[key] == pytest.approx(want, abs=1e-12), (key, h[key], want)
    # nothing else that would change the meaning: no DATE-AVG (it would win), UTC if a TIMESYS
    assert "DATE-AVG" not in h or _same_instant(Time(h["DATE-AVG"], scale="utc"), start + 0.15 * u.s)
    assert str(h.get("TIMESYS", "UTC")).strip() == "UTC"
    # and the two frames read the same
    write_frame(tmp_path / "dzc.fits", np.zeros((6, 8), np.uint16), h)
    a = read_frame_info(tmp_path / "dzc.fits")
    b = read_frame_info(write_minimal_frame(tmp_path / "mine.fits", mine))
    for name in ("exptime_s", "naxis1", "naxis2", "focal_length_mm", "pixel_size_x_um", "pixel_size_y_um",
                 "site_lat_deg", "site_lon_deg", "site_height_m", "rotation_deg", "tilt_x_arcsec", "tilt_y_arcsec",
                 "pressure_hpa", "temperature_c", "humidity_pct"):
        assert getattr(a, name) == pytest.approx(getattr(b, name), abs=1e-12), name
    assert _same_instant(a.t_start, b.t_start) and _same_instant(a.t_mid, b.t_mid)


def test_opposite_pairs_from_the_encoder_as_documented(tmp_path):
    """docs/frames.md: the cycle 0°, 45°, …, 315°, then 315°, …, 0° gives the pairs (1, 5), (2, 6),
    (3, 7), (4, 8), (9, 13), … (1-based, in time order); readings 180° ± 2° apart pair, and the
    frames are sorted by mid-exposure epoch whatever the file names."""
    angles = [0, 45, 90, 135, 180, 225, 270, 315, 315, 270, 225, 180, 135, 90, 45, 0]
    jitter = [0.3, -0.2, 1.5, -1.5, 0.0, 0.4, -0.3, 0.1, 0.2, -0.3, 0.0, 0.5, -0.5, 0.7, -0.1, 359.9]
    t0 = Time("2026-03-01T20:00:00", scale="utc")
    for k, (a, j) in enumerate(zip(angles, jitter)):
        start = (t0 + 20.0 * k * u.s).isot
        write_minimal_frame(tmp_path / f"z{15 - k:02d}.fits",           # names in reverse time order
                            minimal_cards(**dict(PHYS, start_utc=start, encoder_deg=a + j)))
    s = read_session(tmp_path, require_pairs=True)
    assert [f.path.name for f in s.frames] == [f"z{15 - k:02d}.fits" for k in range(16)]
    assert sorted(tuple(sorted(p)) for p in s.pairs) == [(0, 4), (1, 5), (2, 6), (3, 7), (8, 12), (9, 13), (10, 14),
                                                         (11, 15)]
    # 181.9° apart is a pair, 182.5° is not
    for sep, paired in ((181.9, True), (182.5, False)):
        d = tmp_path / f"sep{sep}"
        d.mkdir()
        for k, a in enumerate((10.0, 10.0 + sep)):
            write_minimal_frame(d / f"f{k}.fits", minimal_cards(**dict(PHYS, start_utc=(t0 + 20.0 * k * u.s).isot,
                                                                         encoder_deg=a)))
        assert len(read_session(d).pairs) == (1 if paired else 0), sep


def test_header_meteo_is_the_refraction_of_those_conditions():
    """PRESSURE hPa, AIRTEMP °C and HUMIDITY % become the solver's atmosphere: its refraction at
    z = 3° is astropy's for 1000 hPa, 30 °C, relative humidity 0.20, to 0.1 mas (HUMIDITY 20 %
    taken as 20 — clipped to 1 — would be 14 mas off, as 0.002 3.5 mas; 1003 hPa 8 mas)."""
    from dzc.apparent import refract
    from dzc.frames import frame_info_from_header
    from dzc.solve import _atmosphere

    h = make_header(date_obs="2016-02-15T19:20:00", exptime_s=0.3, focal_length_mm=600.0, pixel_size_x_um=36.0,
                    site_lat_deg=60.2172, site_lon_deg=24.3953, site_height_m=61.0,
                    pressure_hpa=1000.0, temperature_c=30.0, humidity_pct=20.0)
    h["NAXIS"], h["NAXIS1"], h["NAXIS2"] = 2, 8, 6
    atm, source = _atmosphere(frame_info_from_header(h, "f.fits"))
    assert source == "header"
    E, N, U = enu(60.2172, 24.3953)
    zd = np.radians([3.0])
    v = np.cos(zd)[:, None] * U + np.sin(zd)[:, None] * N
    got = _zenith_distance_arcsec(v, U) - _zenith_distance_arcsec(refract(v, U, atm), U)
    want = astropy_refraction_arcsec(zd, [0.0], 1000.0, 30.0, 0.20, 0.55)
    assert got == pytest.approx(want, abs=1e-4)


# ============================================================================ (b) refraction

def enu(lat_deg, lon_deg):
    """Closed-form east, north, up (ITRS) at a geodetic position (up = the ellipsoid normal)."""
    la, lo = math.radians(lat_deg), math.radians(lon_deg)
    E = np.array([-math.sin(lo), math.cos(lo), 0.0])
    N = np.array([-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la)])
    U = np.array([math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)])
    return E, N, U


def _zenith_distance_arcsec(v, up):
    v = np.asarray(v, float)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(v, up), axis=-1), v @ up)) * 3600


SITE = (60.2172, 24.3953, 61.0)


def astropy_refraction_arcsec(zd_rad, az_rad, pressure_hpa, temperature_c, rh, wl_um, *, with_az=False):
    """astropy's refraction (arcsec) of geometric zenith distances: a direction in the AltAz frame
    without an atmosphere, transformed to the AltAz frame with one."""
    from astropy.coordinates import AltAz, EarthLocation, SkyCoord

    loc = EarthLocation.from_geodetic(SITE[1] * u.deg, SITE[0] * u.deg, SITE[2] * u.m)
    t = Time("2016-02-15T19:20:00", scale="utc")
    alt = 90.0 - np.degrees(zd_rad)
    az = np.degrees(az_rad)
    obs = AltAz(obstime=t, location=loc, pressure=pressure_hpa * u.hPa, temperature=temperature_c * u.deg_C,
                relative_humidity=rh, obswl=wl_um * u.um)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = SkyCoord(az=az * u.deg, alt=alt * u.deg, frame=AltAz(obstime=t, location=loc)).transform_to(obs)
    r = (c.alt.deg - alt) * 3600
    if with_az:
        return r, (c.az.deg - az + 180) % 360 - 180
    return r


def saastamoinen_arcsec(zd_rad, pressure_hpa, temperature_c, rh, wl_um=0.55):
    """Saastamoinen (1972) near the zenith: 16.271″ tan z (P − 0.156 e)/T, e the water-vapour
    pressure (Magnus formula over water, hPa); for visual light, taken as 0.55 µm, other
    wavelengths scaled by the dispersion of air (Barrell & Sears: n − 1 ∝ 287.6155 +
    1.62887/λ² + 0.01360/λ⁴, λ in µm)."""
    e = rh * 6.1094 * np.exp(17.625 * temperature_c / (temperature_c + 243.04))

    def dispersion(lam):
        return 287.6155 + 1.62887 / lam**2 + 0.01360 / lam**4

    return (16.271 * np.tan(zd_rad) * (pressure_hpa - 0.156 * e) / (273.15 + temperature_c)
            * dispersion(wl_um) / dispersion(0.55))


def saemundsson_arcsec(zd_rad, pressure_hpa, temperature_c):
    """Saemundsson's formula for the true altitude h (deg) with Meeus' factor (P/1010)(283/(273+T)):
    R = 1.02′ / tan(h + 10.3/(h + 5.11)), minus its value at h = 90° (−0.115″: the formula is a
    fit at low altitudes and does not vanish at the zenith)."""
    def r(h):
        return (pressure_hpa / 1010) * (283 / (273 + temperature_c)) * 1.02 / np.tan(np.radians(h + 10.3 / (h + 5.11))) * 60

    return r(90.0 - np.degrees(zd_rad)) - r(90.0)


ATMOSPHERES = [  # hPa, °C, relative humidity, µm
    (960.0, -2.0, 0.55, 0.55), (1013.25, 10.0, 0.5, 0.55), (700.0, -15.0, 0.2, 0.65), (1040.0, 30.0, 0.9, 0.45),
]


@pytest.mark.parametrize("pressure,temp,rh,wl", ATMOSPHERES)
def test_refraction_near_the_zenith_against_astropy_and_closed_forms(pressure, temp, rh, wl):
    """dzc.apparent.refract at zenith distances 0–5° (a DZC looks at the zenith): astropy's
    refraction to 0.1 mas (measured < 0.001 mas), the refracted star straight towards the zenith
    (astropy's azimuth unchanged); Saastamoinen's closed form to 0.2 % + 1 mas (measured ≤ 0.07 %);
    Saemundsson's (a fit for low altitudes, 4–6 % high here) to 8 % + 2 mas."""
    from dzc.apparent import Atmosphere, refract

    E, N, U = enu(SITE[0], SITE[1])
    zd = np.radians(np.array([0.0, 0.01, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0]))
    az = np.radians(np.linspace(0.0, 340.0, len(zd)))
    v = (np.sin(zd) * np.sin(az))[:, None] * E + (np.sin(zd) * np.cos(az))[:, None] * N + np.cos(zd)[:, None] * U
    vr = refract(v, U, Atmosphere(pressure, temp, rh, wl))
    r_dzc = _zenith_distance_arcsec(v, U) - _zenith_distance_arcsec(vr, U)
    # refraction is vertical: the refracted direction stays in the plane of the zenith and the star
    plane = np.cross(U, v)
    assert np.all(np.abs(np.sum(vr * plane, axis=1)) / np.maximum(np.linalg.norm(plane, axis=1), 1e-300) < 1e-12)
    r_ap, daz = astropy_refraction_arcsec(zd, az, pressure, temp, rh, wl, with_az=True)
    assert np.all(np.abs(daz[zd > 0] * 3600 * np.sin(zd[zd > 0])) < 1e-4)
    np.testing.assert_allclose(r_dzc, r_ap, rtol=0, atol=1e-4)
    assert np.all(r_dzc[zd > 0] > 0) and r_dzc[0] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(r_dzc, saastamoinen_arcsec(zd, pressure, temp, rh, wl), rtol=2e-3, atol=1e-3)
    np.testing.assert_allclose(r_dzc, saemundsson_arcsec(zd, pressure, temp), rtol=0.08, atol=2e-3)


# ============================================================================ (c) the independent sessions

def _shared_candidates() -> list[Path]:
    here = Path(__file__)
    out = []
    for p in (here.resolve().parents[2] / "shared" / "independent-sessions",
              here.absolute().parents[1].parent / "shared" / "independent-sessions"):
        if p not in out:
            out.append(p)
    return out


def shared_sessions() -> Path:
    for p in _shared_candidates():
        if (p / "metsahovi-clean" / "truth.json").is_file():
            return p
    pytest.skip("the independent sessions (shared/independent-sessions, beside the repository) are not here: "
                "looked in " + ", ".join(map(str, _shared_candidates())))


# errors vs the truth measured (dzc as of issue 15): ΔΦ +0.058″, ΔΛ·cos Φ +0.048″ (clean),
# +0.059″, +0.053″ (defects), σ 0.062″; ξ, η likewise.  Tolerance ≈ 2.5 × the largest.
TOL_ARCSEC = 0.15
# the rotation axis' pixel (joint adjustment of the 16 frames) vs the truth's axis_pixel (origin 0):
# measured 0.010 px (clean); a pixel-origin mistake would be 1 px
TOL_AXIS_PX = 0.05


@pytest.fixture(scope="module")
def independent_results():
    root = shared_sessions()
    from dzc.solve import solve_session

    out = {}
    for name in ("metsahovi-clean", "metsahovi-defects"):
        t0 = time.perf_counter()
        sr = solve_session(root / name, workers=1)
        out[name] = (sr, json.loads((root / name / "truth.json").read_text()), time.perf_counter() - t0)
    return out


@pytest.mark.parametrize("name", ["metsahovi-clean", "metsahovi-defects"])
def test_independent_session_against_its_truth(independent_results, name):
    """Φ, Λ, ξ, η of a session of the independent renderer against its truth: within 0.15″
    and within 3σ; the joint axis pixel at the truth's (pixel origin 0) to 0.05 px.  (A mistake in
    the meaning of TILTX/TILTY, of DATE-OBS or of SITELONG moves the answer by arcseconds.)"""
    sr, truth, seconds = independent_results[name]
    r = sr.to_dict()
    assert seconds < 30, seconds                  # measured 2.5–3.6 s on 1 core
    assert len(r["pairs"]) == 8 and r["pairs_used"] >= 7, r["warnings"]
    lat0 = truth["astronomical_latitude_deg"]
    e_lat = (r["astronomical_latitude_deg"] - lat0) * 3600
    e_lon = (r["astronomical_longitude_deg"] - truth["astronomical_longitude_deg"]) * 3600 * math.cos(math.radians(lat0))
    s_lat, s_lon = r["sigma_latitude_arcsec"], r["sigma_longitude_arcsec"]
    assert abs(e_lat) < TOL_ARCSEC and abs(e_lon) < TOL_ARCSEC, (e_lat, e_lon)
    assert abs(e_lat) < 3 * s_lat and abs(e_lon) < 3 * s_lon, (e_lat, e_lon, s_lat, s_lon)
    assert 0.02 < s_lat < 0.3 and 0.02 < s_lon < 0.3, (s_lat, s_lon)     # an honest σ, not a tiny or huge one
    e_xi, e_eta = r["xi_arcsec"] - truth["xi_arcsec"], r["eta_arcsec"] - truth["eta_arcsec"]
    assert abs(e_xi) < TOL_ARCSEC and abs(e_eta) < TOL_ARCSEC, (e_xi, e_eta)
    assert abs(e_xi) < 3 * s_lat and abs(e_eta) < 3 * s_lon
    axis = np.array([r["joint"]["axis_x_px"], r["joint"]["axis_y_px"]])
    true_axis = np.array(truth["frames"][0]["axis_pixel"])
    assert np.all([np.allclose(f["axis_pixel"], true_axis) for f in truth["frames"]])
    assert np.linalg.norm(axis - true_axis) < TOL_AXIS_PX, (axis, true_axis)


def test_encoder_sense_predicts_the_independent_frames(independent_results):
    """ROTATANG's sense (clockwise from above) as the independent renderer wrote it: each frame's
    stars on the left half of the sensor (x < NX/2), hidden, are predicted from its two neighbours' plates,
    encoder readings and epochs (dzc.fill's rigorous predictor, no empirical shift) to where dzc
    found them: RMS ≤ 0.25 px, max ≤ 0.5 px per frame (measured 0.06–0.11 px, 0.22 px; with the
    sense reversed ~750 px)."""
    from dzc.fill import fill_frame

    sr = independent_results["metsahovi-clean"][0]
    W, P = sr.works, sr.plates
    assert all(p.plate is not None for p in P)

    def frame(j):
        obs = ~P[j].filled
        return {"ids": P[j].ids[obs], "xy": P[j].xy[obs], "plate": P[j].plate,
                "rotation_deg": W[j].info.rotation_deg, "t_mid": W[j].info.t_mid}

    for k in range(1, len(W) - 1):
        tgt = frame(k)
        tgt.pop("plate")
        where = {int(i): xy for i, xy in zip(tgt["ids"], tgt["xy"])}
        right = tgt["xy"][:, 0] >= W[k].info.naxis1 / 2
        fr = fill_frame(dict(tgt, ids=tgt["ids"][right], xy=tgt["xy"][right]), [frame(k - 1), frame(k + 1)],
                        size=(W[k].info.naxis1, W[k].info.naxis2), method="rigorous", rigorous_shift=False)
        new = np.asarray(fr.filled, bool)
        d = np.array([np.hypot(*(xy - where[int(i)])) for i, xy in zip(np.asarray(fr.ids)[new], np.asarray(fr.xy)[new])
                      if int(i) in where])
        assert len(d) >= 30, (W[k].info.name, len(d), fr.notes)
        assert math.sqrt(np.mean(d ** 2)) < 0.25 and d.max() < 0.5, (W[k].info.name, np.sqrt(np.mean(d ** 2)), d.max())
