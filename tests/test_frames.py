"""The frame contract (docs/frames.md): good frames read, each kind of bad header refused."""
import numpy as np
import pytest
from astropy.io import fits

from dzc.errors import FrameError, SessionError
from dzc.frames import (
    find_opposite_pairs, make_header, normalize_lon_deg, parse_angle_deg, read_frame,
    read_frame_data, read_frame_info, read_session, write_frame,
)


def good_header(**over):
    kw = dict(date_obs="2026-03-01T20:00:00.000", exptime_s=0.2, focal_length_mm=600.0,
              pixel_size_x_um=36.0, site_lat_deg=34.316, site_lon_deg=109.121, site_height_m=400.0,
              rotation_deg=0.0, tilt_x_arcsec=1.0, tilt_y_arcsec=-2.0, pressure_hpa=960.0,
              temperature_c=5.0, humidity_pct=40.0)
    kw.update(over)
    return make_header(**kw)


def write(tmp_path, name="f.fits", header=None, data=None):
    data = np.zeros((48, 64), np.uint16) if data is None else data
    p = tmp_path / name
    write_frame(p, data, good_header() if header is None else header)
    return p


def test_good_frame_reads(tmp_path):
    p = write(tmp_path)
    info, data = read_frame(p)
    assert info.shape == (48, 64) and data.shape == (48, 64) and data.dtype == np.uint16
    assert info.naxis1 == 64 and info.naxis2 == 48
    assert info.center_px == (31.5, 23.5)
    assert abs((info.t_mid - info.t_start).sec - 0.1) < 1e-6   # DATE-OBS + EXPTIME/2
    assert info.tilt_x_arcsec == 1.0 and info.tilt_y_arcsec == -2.0
    assert info.has_meteo and info.pixel_size_y_um == 36.0
    assert info.pixel_scale_x_arcsec == pytest.approx(12.3755, rel=1e-4)


def test_uint16_roundtrip_and_bscale(tmp_path):
    d = np.array([[0, 1, 65535, 32768]] * 3, np.uint16)
    p = write(tmp_path, data=d)
    assert np.array_equal(read_frame_data(p), d)
    h = good_header()
    h["BSCALE"] = 2.0
    h["BZERO"] = 10.0
    p2 = tmp_path / "s.fits"
    hdu = fits.PrimaryHDU(np.array([[1, 2], [3, 4]], np.int16), header=h)
    hdu.scale("int16", bzero=10.0, bscale=2.0)
    hdu.header["BSCALE"], hdu.header["BZERO"] = 2.0, 10.0
    fits.HDUList([hdu]).writeto(p2)
    raw = fits.getdata(p2)
    assert np.allclose(read_frame_data(p2), raw)


def test_float_and_extension(tmp_path):
    h = good_header()
    p = tmp_path / "ext.fits"
    prim = fits.PrimaryHDU(header=h)
    img = fits.ImageHDU(np.full((10, 12), np.nan, np.float64))
    fits.HDUList([prim, img]).writeto(p)
    info, data = read_frame(p)           # keywords from the primary, pixels from the extension
    assert info.hdu_index == 1 and data.dtype == np.float32 and np.isnan(data).all()


def test_date_avg_wins(tmp_path):
    h = good_header()
    h["DATE-AVG"] = "2026-03-01T20:00:05.000"
    info = read_frame_info(write(tmp_path, header=h))
    assert abs((info.t_mid - info.t_start).sec - 5.0) < 1e-6


@pytest.mark.parametrize("value,expected", [
    ("+52 23 13.2", 52 + 23 / 60 + 13.2 / 3600), ("-33:52:00", -(33 + 52 / 60)),
    ("13 22 10 W", -(13 + 22 / 60 + 10 / 3600)), (12.5, 12.5), ("7.25", 7.25)])
def test_sexagesimal(value, expected):
    assert parse_angle_deg(value) == pytest.approx(expected, abs=1e-12)


def test_longitude_normalised_east_positive(tmp_path):
    info = read_frame_info(write(tmp_path, header=good_header(site_lon_deg=350.0)))
    assert info.site_lon_deg == pytest.approx(-10.0)
    assert normalize_lon_deg(-180.0) == 180.0


def test_obsgeo_accepted(tmp_path):
    h = good_header()
    for k in ("SITELAT", "SITELONG", "SITEELEV"):
        del h[k]
    h["OBSGEO-B"], h["OBSGEO-L"], h["OBSGEO-H"] = 47.0, 8.5, 500.0
    info = read_frame_info(write(tmp_path, header=h))
    assert (info.site_lat_deg, info.site_lon_deg, info.site_height_m) == (47.0, 8.5, 500.0)


def _bad(**changes):
    h = good_header()
    for k, v in changes.items():
        k = k.replace("_", "-")
        if v is None:
            del h[k]
        else:
            h[k] = v
    return h


@pytest.mark.parametrize("changes,words", [
    (dict(DATE_OBS=None), "DATE-OBS"),
    (dict(DATE_OBS="yesterday"), "DATE-OBS"),
    (dict(DATE_OBS="2026-03-01"), "time of day"),
    (dict(EXPTIME=None), "EXPTIME"),
    (dict(EXPTIME="fast"), "EXPTIME"),
    (dict(EXPTIME=-1.0), "EXPTIME"),
    (dict(FOCALLEN=None), "FOCALLEN"),
    (dict(FOCALLEN=0.0), "FOCALLEN"),
    (dict(XPIXSZ=None), "XPIXSZ"),
    (dict(SITELAT=None), "SITELONG"),   # SITELAT and SITELONG go together
    (dict(SITELAT=95.0), "SITELAT"),
    (dict(SITELAT="north"), "SITELAT"),
    (dict(SITELONG=400.0), "SITELONG"),
    (dict(TIMESYS="TAI"), "TIMESYS"),
    (dict(TILTY=None), "TILTY"),
    (dict(PRESSURE=-5.0), "PRESSURE"),
    (dict(HUMIDITY=150.0), "HUMIDITY"),
    (dict(ROTATANG="east"), "ROTATANG"),
])
def test_bad_headers_one_line(tmp_path, changes, words):
    p = write(tmp_path, header=_bad(**changes))
    with pytest.raises(FrameError) as exc:
        read_frame_info(p)
    msg = str(exc.value)
    assert "\n" not in msg and str(p) in msg and words in msg


def test_nan_keyword(tmp_path):
    p = write(tmp_path)
    with fits.open(p, mode="update") as hdul:   # a NaN value cannot be written by astropy: poke the card
        hdul[0].header["FOCALLEN"] = "nan"
    with pytest.raises(FrameError, match="FOCALLEN"):
        read_frame_info(p)


def test_missing_site_entirely(tmp_path):
    p = write(tmp_path, header=_bad(SITELAT=None, SITELONG=None))
    with pytest.raises(FrameError, match="SITELAT"):
        read_frame_info(p)


def test_not_fits_and_missing_and_3d(tmp_path):
    junk = tmp_path / "junk.fits"
    junk.write_bytes(b"this is not a FITS file" * 200)
    with pytest.raises(FrameError, match="junk.fits"):
        read_frame_info(junk)
    with pytest.raises(FrameError, match="not found"):
        read_frame_info(tmp_path / "nope.fits")
    cube = tmp_path / "cube.fits"
    fits.PrimaryHDU(np.zeros((2, 4, 4), np.float32), header=good_header()).writeto(cube)
    with pytest.raises(FrameError, match="2-D"):
        read_frame_info(cube)
    trunc = tmp_path / "trunc.fits"
    src = write(tmp_path, name="full.fits", data=np.ones((200, 200), np.uint16))
    trunc.write_bytes(src.read_bytes()[:5000])
    with pytest.raises(FrameError, match="trunc.fits"):
        read_frame_data(trunc)


def test_session_pairs_cycle16(tmp_path):
    from astropy.time import Time
    import astropy.units as u
    angles = [0, 45, 90, 135, 180, 225, 270, 315, 315, 270, 225, 180, 135, 90, 45, 0]
    t0 = Time("2026-03-01T20:00:00", scale="utc")
    for k, a in enumerate(angles):
        write(tmp_path, f"f{k:02d}.fits", good_header(date_obs=t0 + 20 * k * u.s, rotation_deg=a + 0.3 * (k % 2)))
    s = read_session(tmp_path, require_pairs=True)
    assert len(s) == 16
    assert s.pairs == [(0, 4), (1, 5), (2, 6), (3, 7), (8, 12), (9, 13), (10, 14), (11, 15)]


def test_pairs_tolerance():
    assert find_opposite_pairs([0.0, 182.5], [0, 1]) == []
    assert find_opposite_pairs([359.0, 178.5], [0, 1]) == [(0, 1)]


def test_session_inconsistent(tmp_path):
    write(tmp_path, "a.fits", good_header())
    write(tmp_path, "b.fits", good_header(date_obs="2026-03-01T20:01:00", site_lat_deg=34.33))   # 1.5 km north
    with pytest.raises(SessionError, match="1 km"):
        read_session(tmp_path)
    (tmp_path / "b.fits").unlink()
    write(tmp_path, "c.fits", good_header(date_obs="2026-03-01T20:01:00", focal_length_mm=500.0))
    with pytest.raises(SessionError, match="FOCALLEN"):
        read_session(tmp_path)


def test_session_requires_pairs_and_frames(tmp_path):
    with pytest.raises(SessionError, match="no FITS frames"):
        read_session(tmp_path)
    write(tmp_path, "a.fits", good_header())
    with pytest.raises(SessionError, match="opposite pair"):
        read_session(tmp_path, require_pairs=True)
    write(tmp_path, "b.fits", good_header())
    with pytest.raises(SessionError, match="same epoch"):
        read_session(tmp_path)


def test_tile_compressed_uint16_reads_like_uncompressed(tmp_path):
    # .fits.fz (Rice, BZERO 32768): the integers come back raw and must be offset like an
    # uncompressed HDU's (they read 32768 too low before)
    rng = np.random.default_rng(12)
    d = rng.integers(0, 65535, size=(48, 64), dtype=np.uint16)
    d[0, :4] = [0, 384, 32768, 65535]
    p = tmp_path / "c.fits.fz"
    fits.HDUList([fits.PrimaryHDU(), fits.CompImageHDU(data=d, header=good_header())]).writeto(p)
    info, data = read_frame(p)
    assert info.shape == (48, 64)
    assert np.array_equal(np.asarray(data, np.float64), d.astype(np.float64))


def test_saturation_level_from_header(tmp_path):
    h = good_header()
    assert read_frame_info(write(tmp_path, "a.fits", header=h)).saturation_adu is None
    h["DATAMAX"] = 60000
    assert read_frame_info(write(tmp_path, "b.fits", header=h)).saturation_adu == 60000.0
    h["SATURATE"] = 52000.0
    assert read_frame_info(write(tmp_path, "c.fits", header=h)).saturation_adu == 52000.0
