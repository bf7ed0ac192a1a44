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


_S = -(34 + 18 / 60 + 57.6 / 3600)


@pytest.mark.parametrize("value,expected", [
    ("+52 23 13.2", 52 + 23 / 60 + 13.2 / 3600), ("-33:52:00", -(33 + 52 / 60)),
    ("13 22 10 W", -(13 + 22 / 60 + 10 / 3600)), (12.5, 12.5), ("7.25", 7.25),
    # issue 14: a final S is the hemisphere, not a seconds mark (read as +34.316 before)
    ("34 18 57.6 S", _S), ("34 18 57.6S", _S), ("S 34 18 57.6", _S), ("s34 18 57.6", _S), ("34:18:57.6 s", _S),
    ("34°18′57.6″S", _S), ("34°18'57.6\"S", _S), ("34°18'57.6''S", _S), ("34d18m57.6s S", _S), ("34d18m57.6sS", _S),
    ("S34d18m57.6s", _S), ("−34 18 57.6", _S), ("- 34:18:57.6", _S), ("34 18.96 S", _S), ("34.316S", _S),
    ("34d18m57.6s", -_S), ("34D18M57.6S", -_S), ("+34 18 57.6 N", -_S), ("34 18 57.6 n", -_S),
    ("W109 07", -(109 + 7 / 60)), ("109°07′W", -(109 + 7 / 60)), ("109 07 E", 109 + 7 / 60), ("E 109.1166", 109.1166),
    ("109d07m", 109 + 7 / 60), ("3.4316e1", 34.316), (".5", 0.5)])
def test_sexagesimal(value, expected):
    assert parse_angle_deg(value) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("value,kind,words", [
    ("-34 18 S", "lat", "sign"),                 # both a minus and S
    ("−34 18 S", "lat", "sign"),
    ("+34 18 S", "lat", "sign"),
    ("-34 18 N", None, "sign"),
    ("34 18 57.6 E", "lat", "longitude hemisphere"),
    ("109 07 N", "lon", "latitude hemisphere"),
    ("S 34 18 N", None, "two hemisphere"),
    ("34 60", None, "< 60"),
    ("34 18 61.5", None, "< 60"),
    ("34d18m57.6S", None, "ambiguous"),          # seconds mark or hemisphere?
    ("34 18'57.6s", None, "ambiguous"),          # (was read as south)
    ("34°18′57.6s", None, "ambiguous"),
    ("34.5 18", None, "last field"),
    ("34°:18", None, "not an angle"),
    ("34 18:", None, "not an angle"),
    ("north", None, "not an angle"),
    ("South 34", None, "not an angle"),
    ("34 18 57.6 7", None, "not an angle"),
    ("34,5", None, "not an angle"),
    ("nan", None, "not an angle"),
    ("7h16m", None, "not an angle"),
    ("", None, "empty"),
])
def test_angle_refusals_name_keyword_and_value(value, kind, words):
    with pytest.raises(FrameError) as exc:
        parse_angle_deg(value, keyword="SITELAT", kind=kind)
    msg = str(exc.value)
    assert "SITELAT" in msg and words in msg and "\n" not in msg
    if value:
        assert repr(value) in msg


def test_angle_kind_from_keyword():
    assert parse_angle_deg("34 18 S", keyword="SITELAT") == pytest.approx(-(34.3))
    with pytest.raises(FrameError, match="SITELONG"):
        parse_angle_deg("34 18 S", keyword="SITELONG")        # kind 'auto': a longitude keyword
    assert parse_angle_deg("34 18 S", keyword="SITELONG", kind=None) == pytest.approx(-34.3)
    with pytest.raises(ValueError):
        parse_angle_deg(1.0, kind="height")


def test_site_hemispheres_in_header(tmp_path):
    h = good_header()
    h["SITELAT"], h["SITELONG"] = "34 18 57.6 S", "109 07 15.6 W"
    info = read_frame_info(write(tmp_path, header=h))
    assert info.site_lat_deg == pytest.approx(_S, abs=1e-12)
    assert info.site_lon_deg == pytest.approx(-(109 + 7 / 60 + 15.6 / 3600), abs=1e-12)
    h["SITELAT"], h["SITELONG"] = "34 18 57.6 E", 109.0     # E on a latitude keyword: from _site, kind='lat'
    with pytest.raises(FrameError, match="SITELAT.*longitude hemisphere"):
        read_frame_info(write(tmp_path, "b.fits", header=h))
    h["SITELAT"], h["SITELONG"] = 34.0, "109 07 N"
    with pytest.raises(FrameError, match="SITELONG.*latitude hemisphere"):
        read_frame_info(write(tmp_path, "c.fits", header=h))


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


# --------------------------------------------------------------------------- DATE-OBS forms

def _date_obs(text):
    from dzc.frames import _time
    return _time({"DATE-OBS": text}, "DATE-OBS", "f.fits")


@pytest.mark.parametrize("text,iso", [
    ("2026-03-01T20:00:00", "2026-03-01T20:00:00.000"),
    ("2026-03-01T20:00:00.5", "2026-03-01T20:00:00.500"),
    ("2026-03-01T20:00:00.", "2026-03-01T20:00:00.000"),
    ("2026-03-01T20:00:00.123456789", "2026-03-01T20:00:00.123"),
    ("2026-03-01T20:00:00Z", "2026-03-01T20:00:00.000"),
    ("2026-03-01T20:00:00.25z", "2026-03-01T20:00:00.250"),
    ("2026-03-01T20:00:00+00:00", "2026-03-01T20:00:00.000"),
    ("2026-03-01T20:00:00.1-00:00", "2026-03-01T20:00:00.100"),
    ("2026-03-01T20:00:00+0000", "2026-03-01T20:00:00.000"),
    ("2026-03-01 20:00:00.75", "2026-03-01T20:00:00.750"),     # a space instead of T
    ("  2026-03-01t20:00:00  ", "2026-03-01T20:00:00.000"),
    ("2016-12-31T23:59:60.5", "2016-12-31T23:59:60.500"),     # a leap second
])
def test_date_obs_forms(text, iso):
    assert _date_obs(text).isot == iso


@pytest.mark.parametrize("text,words", [
    ("2026-03-01", "no time of day"),
    ("2026-03-01T20:00", "no seconds"),
    ("2026-03-01T21:00:00+01:00", "UTC offset +01:00"),
    ("2026-03-01T15:30:00-04:30", "UTC offset -04:30"),
    ("2026-02-30T20:00:00", "not a valid date"),
    ("2026-03-01T25:00:00", "not a valid date"),
    ("2026-01-01T23:59:60", "no leap second"),          # astropy alone would roll it over
    ("2016-12-31T23:59:61", "no leap second"),
    ("01/03/26", "ISO 8601"),
    ("2026-03-01T20:00:00 UTC", "ISO 8601"),
    ("2026-03-01T20-00-00", "ISO 8601"),
])
def test_date_obs_refusals(text, words):
    with pytest.raises(FrameError) as exc:
        _date_obs(text)
    msg = str(exc.value)
    assert "DATE-OBS" in msg and words in msg and "\n" not in msg


def test_date_obs_with_the_time_of_day_in_time_obs():
    """The older FITS convention: the date in DATE-OBS, the time of day in TIME-OBS."""
    from dzc.frames import _time

    t = _time({"DATE-OBS": "2016-02-15", "TIME-OBS": "19:20:00.125"}, "DATE-OBS", "f.fits")
    assert t.isot == "2016-02-15T19:20:00.125"
    for bad in ("19:20", "7:20:00", 72000.0):
        with pytest.raises(FrameError, match="TIME-OBS .* is not a time of day.*'2016-02-15' has the date alone"):
            _time({"DATE-OBS": "2016-02-15", "TIME-OBS": bad}, "DATE-OBS", "f.fits")
    # a full DATE-OBS wins over a TIME-OBS (which is then not read)
    t = _time({"DATE-OBS": "2016-02-15T19:20:01", "TIME-OBS": "00:00:00"}, "DATE-OBS", "f.fits")
    assert t.isot == "2016-02-15T19:20:01.000"


def test_date_obs_offset_refusal_gives_the_utc_instant():
    with pytest.raises(FrameError, match=r"'2026-03-01T20:00:00.000' is the same instant"):
        _date_obs("2026-03-01T21:00:00+01:00")


# --------------------------------------------------------------------------- property tests

from datetime import datetime  # noqa: E402

from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

PROPERTY = settings(max_examples=200, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])

#: (degree, minute, second) marks of the mark styles
_MARK_STYLES = [("d", "m", "s"), ("D", "M", "S"), ("°", "′", "″"), ("°", "'", '"'), ("°", "'", "''"), ("º", "'", '"')]


def _split(a: float, n_fields: int, n_dec: int) -> list[str]:
    """``a >= 0`` degrees printed as ``n_fields`` fields D [M [S]], the last one rounded to
    ``n_dec`` decimals (with the carries: 10.99999999 -> 11 0 0.00)."""
    scale = 10 ** n_dec
    units = round(a * 60 ** (n_fields - 1) * scale)     # the last field's units / scale
    if n_fields == 1:
        ints, last = [], units
    else:
        rest, last = divmod(units, 60 * scale)
        ints = [rest] if n_fields == 2 else list(divmod(rest, 60))
    text_last = f"{last // scale}.{last % scale:0{n_dec}d}" if n_dec else str(last)
    return [str(v) for v in ints] + [text_last]


@st.composite
def angle_texts(draw):
    kind = draw(st.sampled_from(["lat", "lon"]))
    value = draw(st.floats(-90.0, 90.0) if kind == "lat" else st.floats(-180.0, 360.0, exclude_max=True))
    n_fields = draw(st.integers(1, 3))
    n_dec = draw(st.integers(0, 6))
    parts = _split(abs(value), n_fields, n_dec)
    style = draw(st.sampled_from(["space", "colon", "marks"]))
    if style == "marks":
        marks = draw(st.sampled_from(_MARK_STYLES))
        gap = draw(st.sampled_from(["", " "]))
        body = gap.join(p + marks[k] for k, p in enumerate(parts))
    else:
        body = (" " if style == "space" else draw(st.sampled_from([":", " : "]))).join(parts)
    neg = value < 0
    how = draw(st.sampled_from(["sign", "before", "after"]))
    if how == "sign":
        sign = draw(st.sampled_from(["-", "\u2212", "- "])) if neg else draw(st.sampled_from(["", "+"]))
        text = sign + body
    else:
        letter = ("S" if neg else "N") if kind == "lat" else ("W" if neg else "E")
        letter = draw(st.sampled_from([letter, letter.lower()]))
        gap = draw(st.sampled_from(["", " "]))
        text = letter + gap + body if how == "before" else body + gap + letter   # '57.6sS': the mark, then S
    text = draw(st.sampled_from(["", " "])) + text + draw(st.sampled_from(["", "  "]))
    tol = 0.5 * 10.0 ** -n_dec / 60.0 ** (n_fields - 1) + 1e-9
    return value, text, tol, "SITELAT" if kind == "lat" else "SITELONG"


def test_split_helper():
    assert _split(34.316, 3, 1) == ["34", "18", "57.6"]
    assert _split(34.316, 2, 2) == ["34", "18.96"]
    assert _split(10.99999999, 3, 2) == ["11", "0", "0.00"]    # the carry
    assert _split(109.5, 1, 3) == ["109.500"] and _split(0.0, 3, 0) == ["0", "0", "0"]


@PROPERTY
@given(angle_texts())
def test_angles_round_trip(case):
    value, text, tol, keyword = case
    got = parse_angle_deg(text, keyword=keyword)
    assert abs(got - value) <= tol, (text, got, value)


@PROPERTY
@given(st.floats(-180.0, 360.0), st.integers(0, 12))
def test_decimal_degrees_round_trip(value, n_dec):
    text = f"{value:.{n_dec}f}"
    assert abs(parse_angle_deg(text, keyword="SITELONG") - value) <= 0.5 * 10.0 ** -n_dec + 1e-9


@pytest.mark.filterwarnings("ignore::erfa.ErfaWarning")   # the reference Time of future years
@PROPERTY
@given(st.datetimes(min_value=datetime(1972, 1, 1), max_value=datetime(2100, 12, 31, 23, 59, 59, 999999)),
       st.integers(0, 12), st.text("0123456789", min_size=6, max_size=6),
       st.sampled_from(["T", "t", " "]), st.sampled_from(["", "Z", "z", "+00:00", "-00:00", "+0000", "+00"]))
def test_date_obs_round_trip(dt, n_dec, extra, sep, suffix):
    from astropy.time import Time

    digits = (f"{dt.microsecond:06d}" + extra)[:n_dec]
    text = f"{dt:%Y-%m-%d}{sep}{dt:%H:%M:%S}" + (f".{digits}" if n_dec else "") + suffix
    got = _date_obs(text)
    want = Time(dt, scale="utc")
    tol = (10.0 ** -n_dec if n_dec < 6 else 1e-6) + 1e-9    # printed digits: truncated (beyond 6: extra digits)
    assert abs((got - want).sec) <= tol, (text, got.isot)


# --------------------------------------------------------------------------- damaged frames in a session

_ROT8 = [0, 45, 90, 135, 180, 225, 270, 315]


def write_session(folder, n=8, **over):
    from astropy.time import Time
    import astropy.units as u
    folder.mkdir(exist_ok=True)
    t0 = Time("2026-03-01T20:00:00", scale="utc")
    return [write(folder, f"f{k:02d}.fits", good_header(date_obs=t0 + 20 * k * u.s, rotation_deg=_ROT8[k % 8], **over),
                  data=np.full((48, 64), 1000 + k, np.uint16)) for k in range(n)]


def _poke_card(path, key, value: str):
    b = bytearray(path.read_bytes())
    i = bytes(b).index(key.ljust(8).encode() + b"=")
    b[i:i + 80] = f"{key:<8}= {value:>20}".ljust(80).encode()
    path.write_bytes(bytes(b))


def _damage(path, how):
    b = path.read_bytes()
    if how == "empty":
        path.write_bytes(b"")
    elif how == "header":                      # cut inside the header
        path.write_bytes(b[:1000])
    elif how == "long-header":                 # a 2-block header, cut in its second block
        h = fits.getheader(path)
        for k in range(40):
            h[f"NOTE{k}"] = "x" * 60
        d = fits.getdata(path)
        path.unlink()
        fits.PrimaryHDU(d, h).writeto(path)
        path.write_bytes(path.read_bytes()[:2880 + 1000])
    elif how == "data":                        # cut inside the pixels
        path.write_bytes(b[:2880 + 3000])
    elif how == "bitpix":
        _poke_card(path, "BITPIX", "-16")
    elif how == "junk":
        path.write_bytes(b"this is not a FITS file" * 200)
    elif how == "contract":                    # one frame fails the frame contract
        with fits.open(path, mode="update") as hdul:
            del hdul[0].header["DATE-OBS"]
    else:
        raise ValueError(how)


DAMAGES = {"empty": "empty file (0 bytes)", "header": "less than one FITS header block",
           "long-header": "no END card", "data": "truncated: the file has 5880 bytes",
           "bitpix": "BITPIX = -16 is not a FITS pixel type", "junk": "does not begin with the card SIMPLE",
           "contract": "missing header keyword DATE-OBS"}


@pytest.mark.parametrize("how", sorted(DAMAGES))
def test_damaged_frame_is_skipped_with_its_reason(tmp_path, capfd, how):
    """Issue 14: an empty or header-truncated frame refused the whole session (and astropy
    printed its multi-line warning); now every kind of damaged frame is skipped and listed."""
    paths = write_session(tmp_path / "s")
    _damage(paths[3], how)
    s = read_session(tmp_path / "s", require_pairs=True)
    assert len(s) == 7 and [p.name for p, _ in s.skipped] == ["f03.fits"]
    assert DAMAGES[how] in s.skipped[0][1]
    note = [w for w in s.warnings if w.startswith("f03.fits: skipped: ")]
    assert len(note) == 1 and DAMAGES[how] in note[0] and "\n" not in note[0]
    assert s.pairs == [(0, 3), (1, 4), (2, 5)]     # f03 gone: f07 has no partner
    # a single frame still raises, on one line naming the file
    with pytest.raises(FrameError) as exc:
        read_frame_info(paths[3])
    assert DAMAGES[how] in str(exc.value) and "f03.fits" in str(exc.value) and "\n" not in str(exc.value)
    out, err = capfd.readouterr()
    assert err == "" and out == ""                  # astropy's warnings are not printed


def test_every_frame_failing_alike_gives_that_reason(tmp_path):
    paths = write_session(tmp_path / "s1")
    for p in paths:
        _damage(p, "contract")
    with pytest.raises(SessionError) as exc:
        read_session(tmp_path / "s1")
    msg = str(exc.value)
    assert msg.startswith(f"{tmp_path / 's1'}: no usable frame: 8 of 8 frames skipped")
    assert "all for the same reason: missing header keyword DATE-OBS" in msg and "\n" not in msg


def test_no_usable_frame_lists_the_first_reasons(tmp_path):
    paths = write_session(tmp_path / "s1", n=4)
    for p, how in zip(paths, ["empty", "data", "contract", "contract"]):
        _damage(p, how)
    with pytest.raises(SessionError) as exc:
        read_session(tmp_path / "s1", require_pairs=True)
    msg = str(exc.value)
    assert "s1: no usable frame: 4 of 4 frames skipped (f00.fits: empty file (0 bytes); f01.fits: truncated" in msg
    assert "f02.fits and 1 more: missing header keyword DATE-OBS" in msg and "\n" not in msg


def test_no_pair_left_names_the_skipped_frames(tmp_path):
    paths = write_session(tmp_path / "s1")
    for p in paths[4:]:
        _damage(p, "empty")
    assert len(read_session(tmp_path / "s1")) == 4      # no pair needed: read
    with pytest.raises(SessionError) as exc:
        read_session(tmp_path / "s1", require_pairs=True)
    msg = str(exc.value)
    assert "no opposite pair" in msg and "4 of 8 frames skipped, all for the same reason: empty file (0 bytes)" in msg


def test_a_stuck_encoder_is_named(tmp_path):
    """Every frame at the same ROTATANG (an encoder stuck or not read): the refusal says so."""
    for p in write_session(tmp_path / "s1"):
        with fits.open(p, mode="update") as hdul:
            hdul[0].header["ROTATANG"] = 0.0
    with pytest.raises(SessionError, match=r"no opposite pair: .*: all 8 frames with ROTATANG read 0\.0° .*encoder "
                                           r"stuck or not read"):
        read_session(tmp_path / "s1", require_pairs=True)


def test_single_damaged_file_raises_its_frame_error(tmp_path):
    p = write_session(tmp_path / "s1", n=1)[0]
    _damage(p, "header")
    with pytest.raises(FrameError, match="f00.fits: not a FITS file"):
        read_session(p)


def test_split_parts_keep_the_skipped_notes(tmp_path):
    from dzc.frames import sessions_of
    paths = write_session(tmp_path / "a", n=4) + [
        write(tmp_path / "a", f"g{k:02d}.fits", good_header(date_obs=f"2026-03-01T22:00:{10 * k:02d}", rotation_deg=_ROT8[2 * k]))
        for k in range(4)]
    _damage(paths[1], "data")
    parts = sessions_of(read_session(tmp_path / "a", split=True))
    assert len(parts) == 2
    for sess, _ in parts:
        assert any(w.startswith("f01.fits: skipped: truncated") for w in sess.warnings)
        assert [p.name for p, _ in sess.skipped] == ["f01.fits"]


def test_damaged_pixels_raise_frame_error_not_astropy(tmp_path, capfd):
    p = write_session(tmp_path / "s", n=1)[0]
    info = read_frame_info(p)
    _damage(p, "data")                      # truncated after its header was read
    with pytest.raises(FrameError, match="f00.fits: truncated"):
        read_frame_data(p, info)
    assert capfd.readouterr().err == ""


def test_float64_nonsense_pixels_become_nan(tmp_path):
    d = np.full((16, 16), 100.0)
    d[0, :4] = [np.inf, -np.inf, 1e300, np.nan]
    p = tmp_path / "f64.fits"
    fits.PrimaryHDU(d, header=good_header()).writeto(p)
    out = read_frame_data(p)
    assert out.dtype == np.float32 and np.isnan(out[0, :4]).all() and (out[1:] == 100.0).all()


@pytest.mark.parametrize("bitpix", [8, -64])
def test_other_fits_pixel_types_are_frames(tmp_path, bitpix):
    d = (np.arange(48 * 64).reshape(48, 64) % 200).astype(np.uint8 if bitpix == 8 else np.float64)
    p = tmp_path / "t.fits"
    fits.PrimaryHDU(d, header=good_header()).writeto(p)
    info, data = read_frame(p)
    assert info.shape == (48, 64) and np.array_equal(np.asarray(data, float), d.astype(float))


def test_bscale_zero_is_refused(tmp_path):
    p = write(tmp_path)
    _poke_card(p, "BSCALE", "0")
    with pytest.raises(FrameError, match="BSCALE"):
        read_frame_info(p)


def test_iter_sessions_follows_links_once_and_skips_hidden_folders(tmp_path):
    """A survey links its nights together: linked folders are found, a link loop ends, hidden
    folders (.trash, .snapshots) are not entered."""
    from dzc._io import iter_sessions

    for sub in ("a", "b/c", ".hidden/d"):
        (tmp_path / sub).mkdir(parents=True)
        (tmp_path / sub / "f.fits").write_bytes(b"")
    elsewhere = tmp_path.parent / (tmp_path.name + "-elsewhere")
    (elsewhere / "night").mkdir(parents=True)
    (elsewhere / "night" / "f.fit").write_bytes(b"")
    (tmp_path / "linked").symlink_to(elsewhere / "night", target_is_directory=True)
    (tmp_path / "b" / "loop").symlink_to(tmp_path / "b", target_is_directory=True)
    found = [p.relative_to(tmp_path).as_posix() for p in iter_sessions(tmp_path)]
    assert found == ["a", "b/c", "linked"]


def test_gzip_compressed_frame_is_read(tmp_path):
    """A gzip-compressed file named .fits (astropy reads it transparently) is not 'truncated'
    (its size on disk is of the compressed stream)."""
    import gzip

    from dzc.frames import make_header, read_frame_data, read_frame_info, write_frame

    h = make_header(date_obs="2026-03-01T14:10:00", exptime_s=1.0, focal_length_mm=600.0, pixel_size_x_um=9.0,
                    site_lat_deg=34.3, site_lon_deg=109.1, site_height_m=400.0, rotation_deg=0.0,
                    tilt_x_arcsec=0.0, tilt_y_arcsec=0.0)
    plain = tmp_path / "plain.fits"
    data = (np.arange(64 * 64) % 500).reshape(64, 64).astype(np.uint16)
    write_frame(plain, data, h)
    gz = tmp_path / "gz.fits"
    gz.write_bytes(gzip.compress(plain.read_bytes()))
    assert gz.stat().st_size < plain.stat().st_size
    info = read_frame_info(gz)
    assert info.naxis1 == 64 and np.array_equal(read_frame_data(gz, info), data)


def test_real_leap_second_with_a_long_fraction():
    """23:59:60.9999 of a real leap second is accepted (the check read the time back rounded to
    milliseconds, 00:00:00.000, and refused it); a false one is still refused."""
    from dzc.errors import FrameError
    from dzc.frames import _time

    t = _time({"DATE-OBS": "2016-12-31T23:59:60.9999"}, "DATE-OBS", None)
    assert abs((t - _time({"DATE-OBS": "2016-12-31T23:59:60"}, "DATE-OBS", None)).sec - 0.9999) < 1e-6
    with pytest.raises(FrameError, match="no leap second"):
        _time({"DATE-OBS": "2016-12-30T23:59:60.9999"}, "DATE-OBS", None)
