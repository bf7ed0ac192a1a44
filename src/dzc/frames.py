"""Frames and sessions: reading and checking the frame contract (``docs/frames.md``).

One frame per FITS file; the image in the primary HDU or the first image extension, 2-D, any
integer or float type, BZERO/BSCALE honoured.  :func:`read_frame_info` reads and checks the
header only (fast: a session's headers are read before any pixels); :func:`read_frame_data`
reads the pixels.  A :class:`Session` is the frames of one station, sorted by epoch, with the
opposite pairs (the papers' solving unit) found from the rotation-encoder readings.

Pixel convention: ``data[y, x]``, x = column (NAXIS1 axis), y = row (NAXIS2 axis), origin 0 at
the centre of the first pixel (FITS pixel coordinates are these + 1).
"""
from __future__ import annotations

import math
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from . import _scratch
from ._io import WARNINGS_LOCK, list_frame_files
from .geometry import pixel_angle_rad, wrap_deg
from .errors import FrameError, SessionError

#: tolerance of the opposite-pair test: |Δ ROTATANG − 180°| ≤ this
OPPOSITE_TOLERANCE_DEG = 2.0

#: frames of one session may disagree on the site by at most this (m)
SITE_TOLERANCE_M = 1000.0
#: a session is split where the header site moves by more than this (a new set-up: 1" of latitude is 31 m)
SITE_SPLIT_M = 20.0
#: ... or where the frames are further apart in time than this (seconds; ``--max-gap``)
MAX_GAP_S = 1800.0

_EARTH_RADIUS_M = 6_371_000.0


@dataclass(frozen=True)
class FrameInfo:
    """The header of one frame, checked against the frame contract.

    Attributes carry their units in their names.  ``t_mid`` is the mid-exposure epoch (UTC):
    ``DATE-AVG`` when present, else ``DATE-OBS + EXPTIME/2``.
    """

    path: Path
    t_start: Time
    exptime_s: float
    t_mid: Time
    naxis1: int
    naxis2: int
    focal_length_mm: float
    pixel_size_x_um: float
    pixel_size_y_um: float
    site_lat_deg: float
    site_lon_deg: float
    site_height_m: float
    rotation_deg: float | None
    tilt_x_arcsec: float | None = None
    tilt_y_arcsec: float | None = None
    pressure_hpa: float | None = None
    temperature_c: float | None = None
    humidity_pct: float | None = None
    hdu_index: int = 0
    warnings: tuple[str, ...] = ()
    header: fits.Header = field(default=None, repr=False, compare=False)

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def shape(self) -> tuple[int, int]:
        """Array shape ``(ny, nx)`` of the image."""
        return (self.naxis2, self.naxis1)

    @property
    def center_px(self) -> tuple[float, float]:
        """Sensor centre ``(x, y)`` in dzc pixel coordinates (origin 0)."""
        return ((self.naxis1 - 1) / 2.0, (self.naxis2 - 1) / 2.0)

    @property
    def pixel_scale_x_arcsec(self) -> float:
        """Angular size of one pixel along x at the optical axis (arcsec)."""
        return math.degrees(pixel_angle_rad(self.pixel_size_x_um, self.focal_length_mm)) * 3600.0

    @property
    def pixel_scale_y_arcsec(self) -> float:
        return math.degrees(pixel_angle_rad(self.pixel_size_y_um, self.focal_length_mm)) * 3600.0

    @property
    def saturation_adu(self) -> float | None:
        """The saturation level the camera wrote (``SATURATE``, else ``DATAMAX``; ADU, after
        BZERO/BSCALE), or None."""
        if self.header is None:
            return None
        for key in ("SATURATE", "DATAMAX"):
            v = self.header.get(key)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0:
                return float(v)
        return None

    @property
    def has_tilt(self) -> bool:
        return self.tilt_x_arcsec is not None and self.tilt_y_arcsec is not None

    @property
    def has_meteo(self) -> bool:
        return self.pressure_hpa is not None and self.temperature_c is not None


# --------------------------------------------------------------------------- header parsing
#
# Angles (docs/frames.md, "Angles"): a number of degrees, or up to three fields D [M [S]] with
#   - an optional hemisphere letter N/S/E/W (any case) before or after the number, spaced or not;
#   - or a sign (+, -, or the Unicode minus U+2212) before the number;
#   - fields separated by spaces, by colons, or by marks: d/° (degrees), m/'/′ (minutes),
#     s/"/″/'' (seconds);
#   - a decimal part on the last field only; minutes and seconds < 60.
# The "s" rule: a letter S/s attached to the seconds number is the seconds mark only when the
# value uses the letter marks d/m ('34d18m57.6s'), and then only in the case of those marks
# ('34D18M57.6S' too; '34d18m57.6S' is refused as ambiguous).  Everywhere else a final S is the
# hemisphere: '34 18 57.6 S', '34 18 57.6S', '34:18:57.6s', '34°18′57.6″S', '34d18m57.6s S'.

_DEG_MARKS = "dD°º"
_MIN_MARKS = "mM′'"
_SEC_MARKS = "sS″\""
#: hemisphere letter → (the coordinate it belongs to, its sign)
_HEMISPHERES = {"N": ("lat", 1), "S": ("lat", -1), "E": ("lon", 1), "W": ("lon", -1)}
_FIELD = re.compile(r"\d+(?:\.\d*)?|\.\d+")
_DECIMAL = re.compile(r"[+-]?[ \t]*(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
_ANGLE_FORMS = ("degrees (34.316, -109.121) or D M S: '34 18 57.6 S', '-34:18:57.6', '34d18m57.6s', "
                "'34 18.96S', 'W109 07'")
_KIND_NAMES = {"lat": "latitude", "lon": "longitude"}


def _angle_kind(keyword: str) -> str | None:
    k = keyword.upper()
    if k in ("SITELAT", "OBSGEO-B", "LATITUDE", "LAT"):
        return "lat"
    if k in ("SITELONG", "OBSGEO-L", "LONGITUDE", "LONG", "LON"):
        return "lon"
    return None


class _AngleText:
    """The text of a sexagesimal angle being read (for :func:`_parse_sexagesimal`): the string,
    and what the error messages name."""

    def __init__(self, text: str, value, keyword: str, path):
        self.s, self.n = text, len(text)
        self.value, self.keyword, self.path = value, keyword, path

    def skip_ws(self, i: int) -> int:
        while i < self.n and self.s[i].isspace():
            i += 1
        return i

    def hemisphere_at(self, i: int) -> bool:
        return i < self.n and self.s[i].upper() in _HEMISPHERES

    def error(self, text: str) -> FrameError:
        """``KEYWORD = 'value' <text>``."""
        return FrameError(f"{self.keyword} = {self.value!r} {text}", self.path)

    def bad(self, why: str = "") -> FrameError:
        return self.error(f"is not an angle{' (' + why + ')' if why else ''}: write {_ANGLE_FORMS}")


def _seconds_letter_mark(t: _AngleText, mark: str, letter_marks: list, symbol_marks: list) -> str | None:
    """The "s" rule: a letter S/s attached to the seconds is the seconds mark only after the
    letter marks d/m of the same case; without marks it is the hemisphere (None); after symbol
    marks, or after d/m of the other case, it is ambiguous (FrameError)."""
    if symbol_marks and not letter_marks:
        # 34°18'57.6s: a seconds mark in letters after symbol marks, or the hemisphere?
        raise t.error(f"is ambiguous: is the final {mark!r} the seconds mark or "
                      f"the hemisphere? Write the seconds mark ″ (or \") and the hemisphere apart "
                      f"('34°18′57.6″ S')")
    if not letter_marks:
        return None            # no marks at all: an attached S is the hemisphere
    if any(c.isupper() != mark.isupper() for c in letter_marks):
        raise t.error(f"is ambiguous: is the final {mark!r} the seconds mark or the "
                      f"hemisphere? Write the marks in one case and the hemisphere apart "
                      f"('34d18m57.6s S')")
    return mark


def _field_mark(t: _AngleText, i: int, k: int, letter_marks: list, symbol_marks: list) -> str | None:
    """The mark (degrees, minutes or seconds for field ``k``) at ``i``, or None."""
    s = t.s
    if k == 2 and s.startswith("''", i):
        return "''"
    if i < t.n and s[i] in (_DEG_MARKS, _MIN_MARKS, _SEC_MARKS)[k]:
        if k == 2 and s[i] in "sS":
            return _seconds_letter_mark(t, s[i], letter_marks, symbol_marks)
        return s[i]
    return None


def _angle_fields(t: _AngleText, i: int) -> tuple[list[str], int]:
    """Up to three number fields D [M [S]] from ``i``, each with its optional mark, separated by
    marks, colons or spaces; returns the fields (text) and where reading stopped."""
    s, n = t.s, t.n
    fields: list[str] = []
    letter_marks: list[str] = []   # the d/m letter marks used before the seconds
    symbol_marks: list[str] = []   # the ° ' ′ marks used before the seconds
    for k in range(3):
        m = _FIELD.match(s, i)
        if m is None:
            raise t.bad()
        fields.append(m.group())
        i = m.end()
        mark = _field_mark(t, i, k, letter_marks, symbol_marks)
        if mark is not None:
            i += len(mark)
            if mark in "dDmM":
                letter_marks.append(mark)
            elif k < 2:
                symbol_marks.append(mark)
        j = t.skip_ws(i)
        colon = j < n and s[j] == ":"
        if colon:
            if mark is not None:
                raise t.bad("a mark and a colon")
            j = t.skip_ws(j + 1)
        if k < 2 and (colon or mark is not None or j > i) and _FIELD.match(s, j):
            i = j
            continue
        if colon:
            raise t.bad("nothing after the colon")
        return fields, j
    return fields, i


def _is_negative(t: _AngleText, sign: str, hemis: list[str], kind: str | None) -> bool:
    """The sign of the angle from its sign and hemisphere letter, refusing two letters, a
    letter of the other coordinate and a sign together with a letter (but '+' with N or E)."""
    keyword, value = t.keyword, t.value
    if len(hemis) > 1:
        raise t.error(f"has two hemisphere letters ({hemis[0]} and {hemis[1]})")
    if not hemis:
        return sign == "-"
    h = hemis[0]
    h_kind, h_sign = _HEMISPHERES[h]
    if kind is not None and h_kind != kind:
        raise FrameError(f"{keyword} = {value!r}: {h} is a {_KIND_NAMES[h_kind]} hemisphere but {keyword} is a "
                         f"{_KIND_NAMES[kind]} (use {'N or S' if kind == 'lat' else 'E or W'})", t.path)
    if sign == "-" or (sign == "+" and h_sign < 0):
        raise t.error(f"is ambiguous: both the sign {sign} and the hemisphere {h} (write one of them)")
    return h_sign < 0


def _parse_sexagesimal(text: str, value, keyword: str, path, kind: str | None) -> float:
    """The sexagesimal grammar above; ``text`` is stripped, U+2212 already replaced by '-'."""
    t = _AngleText(text, value, keyword, path)
    s, n = t.s, t.n
    i = 0
    hemis: list[str] = []
    if t.hemisphere_at(i) and not (i + 1 < n and s[i + 1].isalpha()):
        hemis.append(s[i].upper())
        i = t.skip_ws(i + 1)
    sign = ""
    if i < n and s[i] in "+-":
        sign = s[i]
        i = t.skip_ws(i + 1)
    fields, i = _angle_fields(t, i)
    if t.hemisphere_at(i):
        hemis.append(s[i].upper())
        i = t.skip_ws(i + 1)
    if i != n:
        raise t.bad()
    if any("." in f for f in fields[:-1]):
        raise t.bad("only the last field may have a decimal part")
    negative = _is_negative(t, sign, hemis, kind)
    vals = [float(f) for f in fields]
    if any(v >= 60.0 for v in vals[1:]):
        raise FrameError(f"{keyword} = {value!r}: minutes and seconds must be < 60", path)
    out = vals[0] + sum(v / 60.0 ** (k + 1) for k, v in enumerate(vals[1:]))
    return -out if negative else out


def parse_angle_deg(value, *, keyword: str = "angle", path=None, kind: str | None = "auto") -> float:
    """Degrees from a FITS value: a number, or a sexagesimal string ('+52 23 13.2', '52:23:13.2',
    '13 22 10 W', 'S 34 18 57.6', '34d18m57.6s', '109°07′W'; the accepted forms are in
    docs/frames.md, "Angles").  A hemisphere letter S or W makes the value negative.

    ``kind``: ``'lat'`` (only N/S accepted), ``'lon'`` (only E/W), None (any), or ``'auto'``
    (from ``keyword``: SITELAT/OBSGEO-B are latitudes, SITELONG/OBSGEO-L longitudes, else None).
    Raises :class:`FrameError` (naming ``keyword`` and the value) for anything ambiguous: a sign
    together with a hemisphere (other than '+' with N or E), a hemisphere that does not fit
    ``kind``, two hemisphere letters, minutes or seconds >= 60, and garbage.
    """
    if kind == "auto":
        kind = _angle_kind(keyword)
    if kind not in (None, "lat", "lon"):
        raise ValueError(f"kind must be 'lat', 'lon' or None, not {kind!r}")
    if isinstance(value, bool):
        raise FrameError(f"{keyword} must be a number of degrees, not a boolean", path)
    if isinstance(value, (int, float, np.integer, np.floating)):
        out = float(value)
    elif isinstance(value, str):
        text = value.strip().replace("\u2212", "-")
        if not text:
            raise FrameError(f"{keyword} is empty: write {_ANGLE_FORMS}", path)
        if _DECIMAL.fullmatch(text):
            out = float(text.replace(" ", "").replace("\t", ""))
        else:
            out = _parse_sexagesimal(text, value, keyword, path, kind)
    else:
        raise FrameError(f"{keyword} must be a number of degrees, got {type(value).__name__}", path)
    if not math.isfinite(out):
        raise FrameError(f"{keyword} is not finite ({value!r})", path)
    return out


def _number(header, key, path, *, required=True, lo=None, hi=None, lo_open=False, default=None):
    if key not in header or header[key] is None or (isinstance(header[key], str) and not header[key].strip()):
        if required:
            raise FrameError(f"missing header keyword {key}", path)
        return default
    val = header[key]
    if isinstance(val, bool) or not isinstance(val, (int, float, np.integer, np.floating)):
        if isinstance(val, str):
            try:
                val = float(val)
            except ValueError:
                raise FrameError(f"header keyword {key} = {header[key]!r} is not a number", path) from None
        else:
            raise FrameError(f"header keyword {key} = {header[key]!r} is not a number", path)
    val = float(val)
    if not math.isfinite(val):
        raise FrameError(f"header keyword {key} is not finite ({header[key]!r})", path)
    if lo is not None and (val < lo or (lo_open and val == lo)):
        raise FrameError(f"header keyword {key} = {val:g} is out of range ({'>' if lo_open else '>='} {lo:g})", path)
    if hi is not None and val > hi:
        raise FrameError(f"header keyword {key} = {val:g} is out of range (<= {hi:g})", path)
    return val


#: DATE-OBS / DATE-AVG: ISO 8601 date and time of day (docs/frames.md, "Time stamps")
_ISOT = re.compile(r"(\d{4})-(\d{2})-(\d{2})(?:[Tt]| +)(\d{2}):(\d{2}):(\d{2})(\.\d*)?"
                   r"\s*(?:([Zz])|([+-])(\d{2})(?::?(\d{2}))?)?")
_ISO_FORM = "YYYY-MM-DDThh:mm:ss[.sss]"


def _time(header, key, path) -> Time:
    """The UTC epoch of header keyword ``key`` (ISO 8601 with the time of day).  A ``DATE-OBS``
    with the date alone takes its time of day from ``TIME-OBS`` (the older FITS convention)."""
    val = header[key]
    if key == "DATE-OBS" and isinstance(val, str) and re.fullmatch(r"\d{4}-\d{2}-\d{2}", val.strip()) \
            and "TIME-OBS" in header:
        tod = header["TIME-OBS"]
        if not isinstance(tod, str) or not re.fullmatch(r"\d{2}:\d{2}:\d{2}(\.\d*)?", tod.strip()):
            raise FrameError(f"header keyword TIME-OBS = {tod!r} is not a time of day hh:mm:ss[.sss] (DATE-OBS = "
                             f"{val!r} has the date alone)", path)
        return _time_value(f"{val.strip()}T{tod.strip()}", "DATE-OBS + TIME-OBS", path)
    return _time_value(val, key, path)


def _time_value(val, key, path) -> Time:
    from astropy.time import Time

    if not isinstance(val, str) or not val.strip():
        raise FrameError(f"header keyword {key} = {val!r} is not an ISO 8601 date-time string ({_ISO_FORM})", path)
    text = val.strip()
    m = _ISOT.fullmatch(text)
    if m is None:
        if re.fullmatch(r"\d{4}-\d{2}-\d{2}", text):
            raise FrameError(f"header keyword {key} = {val!r} has no time of day (need {_ISO_FORM}, or the time "
                             "of day in TIME-OBS)", path)
        if re.fullmatch(r"\d{4}-\d{2}-\d{2}[Tt ]\d{2}:\d{2}", text):
            raise FrameError(f"header keyword {key} = {val!r} has no seconds (need {_ISO_FORM})", path)
        raise FrameError(f"header keyword {key} = {val!r} is not an ISO 8601 date-time ({_ISO_FORM}, UTC)", path)
    y, mo, d, hh, mm, ss, frac, z, osign, oh, om = m.groups()
    iso = f"{y}-{mo}-{d}T{hh}:{mm}:{ss}{frac if frac and frac != '.' else ''}"
    try:
        with WARNINGS_LOCK, warnings.catch_warnings():
            warnings.simplefilter("ignore")   # ERFA's "dubious year" and the like
            t = Time(iso, format="isot", scale="utc")
    except Exception:   # noqa: BLE001 - ERFA's "bad day", "bad hour", ...
        raise FrameError(f"header keyword {key} = {val!r} is not a valid date and time of day", path) from None
    # astropy rolls a false leap second over to the next minute: the date-time read back (to the
    # whole second, not rounded: 23:59:60.9999 must stay in second 60) tells
    if int(ss) >= 60:
        back = t.ymdhms
        if int(ss) > 60 or (int(back["hour"]), int(back["minute"]), int(back["second"])) != (int(hh), int(mm), 60):
            raise FrameError(f"header keyword {key} = {val!r} is not a valid date and time of day "
                             f"({hh}:{mm}:{ss} is no leap second)", path)
    if osign is not None and (int(oh) != 0 or int(om or 0) != 0):
        from astropy import units as u

        off_s = (1 if osign == "+" else -1) * (int(oh) * 3600 + int(om or 0) * 60)
        utc = (t - off_s * u.s).isot
        raise FrameError(f"header keyword {key} = {val!r} has the UTC offset {osign}{oh}:{om or '00'}: dzc needs UTC "
                         f"time stamps ({key} = '{utc}' is the same instant)", path)
    return t


def _site(header, path) -> tuple[float, float, float, list[str]]:
    notes: list[str] = []
    for lat_key, lon_key, hkey in (("SITELAT", "SITELONG", "SITEELEV"), ("OBSGEO-B", "OBSGEO-L", "OBSGEO-H")):
        if lat_key in header or lon_key in header:
            break
    else:
        raise FrameError("missing header keyword SITELAT (or OBSGEO-B): the approximate geodetic site", path)
    for key in (lat_key, lon_key):
        if key not in header:
            raise FrameError(f"missing header keyword {key} ({lat_key} and {lon_key} go together)", path)
    lat = parse_angle_deg(header[lat_key], keyword=lat_key, path=path, kind="lat")
    lon = parse_angle_deg(header[lon_key], keyword=lon_key, path=path, kind="lon")
    if not -90.0 <= lat <= 90.0:
        raise FrameError(f"header keyword {lat_key} = {lat:g} is out of range [-90, 90]", path)
    if not -180.0 <= lon <= 360.0:
        raise FrameError(f"header keyword {lon_key} = {lon:g} is out of range [-180, 360]", path)
    lon = normalize_lon_deg(lon)
    if hkey in header:
        height = _number(header, hkey, path, lo=-500.0, hi=9000.0)
    elif "SITEELEV" in header:
        height = _number(header, "SITEELEV", path, lo=-500.0, hi=9000.0)
    else:
        height = 0.0
        notes.append(f"no {hkey}: site height taken as 0 m")
    return lat, lon, height, notes


def normalize_lon_deg(lon_deg):
    """Longitude in (−180°, 180°], east-positive (works on arrays); values already in range are
    returned unchanged (no rounding)."""
    if np.ndim(lon_deg) == 0 and -180.0 < float(lon_deg) <= 180.0:
        return float(lon_deg)
    out = wrap_deg(np.asarray(lon_deg, dtype=float))
    out = np.where(out == -180.0, 180.0, out)
    return float(out) if np.ndim(out) == 0 else out


def image_hdu_index(hdul, path) -> int:
    """Index of the HDU that holds the image: the primary HDU, else the first image extension
    with data; FrameError naming ``path`` when there is none."""
    from astropy.io import fits

    # the primary HDU first, without touching the HDUs after it (a damaged tail must not stop a
    # frame whose image is in the primary HDU)
    if hdul[0].header.get("NAXIS", 0) > 0:
        return 0
    for i, hdu in enumerate(hdul):
        if isinstance(hdu, (fits.PrimaryHDU, fits.ImageHDU, fits.CompImageHDU)) and hdu.header.get("NAXIS", 0) > 0:
            return i
    raise FrameError("no image: neither the primary HDU nor an image extension holds data", path)


def image_header(hdul, index: int) -> fits.Header:
    """A copy of the header of HDU ``index``, with the keywords of the primary header it lacks
    when the image sits in an extension (keywords may sit in the primary header)."""
    header = hdul[index].header.copy()
    if index > 0:
        for card in hdul[0].header.cards:
            if card.keyword and card.keyword not in header and card.keyword not in (
                    "SIMPLE", "EXTEND", "NAXIS", "BITPIX", "COMMENT", "HISTORY", ""):
                header[card.keyword] = card.value
    return header


#: the FITS pixel types (BITPIX): 8-bit unsigned, 16/32/64-bit signed integers, 32/64-bit floats
FITS_BITPIX = (8, 16, 32, 64, -32, -64)


def _one_line(text: str, limit: int = 160) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _reason(exc: BaseException | None, caught=()) -> str:
    """astropy's words for a failure, on one line: the exception, then the warnings it issued
    before (e.g. "File may have been truncated")."""
    parts: list[str] = []
    if exc is not None:
        msg = _one_line(str(exc), 120)
        if isinstance(exc, (KeyError, IndexError, AttributeError)) or not msg:
            msg = f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__
        parts.append(msg)
    for w in caught:
        if issubclass(w.category, ResourceWarning):
            continue
        msg = _one_line(w.message, 100)
        if msg and msg not in parts:
            parts.append(msg)
    return _one_line("; ".join(parts[:3]), 240)


def _header_hint(path: Path, size: int) -> str | None:
    """Plain words for the usual ways a FITS file fails to open: it does not begin with SIMPLE,
    or its primary header has no END card (cut inside the header)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(min(size, 2880 * 200))
    except OSError:
        return None
    if not re.match(rb"SIMPLE {2}=\s*T", head):
        return "it does not begin with the card SIMPLE = T"
    if not any(head[i:i + 8] == b"END     " for i in range(0, len(head) - 79, 80)):
        return f"its header has no END card in the file's {size} bytes (a truncated or damaged header)"
    return None


class _Opened:
    """``with _Opened(path, memmap) as hdul``: a frame's HDU list, with astropy's warnings (and
    numpy's floating-point warnings) recorded in ``.caught`` instead of printed, the file closed
    on the way out whatever happens, and an unreadable file turned into a one-line FrameError."""

    def __init__(self, path, memmap: bool = False):
        self.path = Path(path)
        self.memmap = memmap
        self.caught: list = []
        self.size = 0
        self.compressed = False   # a whole-file compressed FITS: sizes are of the decompressed stream
        self._fh = self._hdul = None

    def __enter__(self):
        from astropy.io import fits

        path = self.path
        if not path.exists():
            raise FrameError("file not found", path)
        if path.is_dir():
            raise FrameError("is a folder, not a FITS file", path)
        WARNINGS_LOCK.acquire()   # released by _close (a frame is read by one thread at a time)
        self._warn = warnings.catch_warnings(record=True)
        self.caught = self._warn.__enter__()
        warnings.simplefilter("always")
        self._np = np.errstate(all="ignore")
        self._np.__enter__()
        try:
            self.size = path.stat().st_size
            if self.size == 0:
                raise FrameError("empty file (0 bytes)", path)
            self._fh = open(path, "rb")
            self.compressed = _is_compressed_magic(self._fh.read(4))
            self._fh.seek(0)
            if self.size < 2880 and not self.compressed:
                raise FrameError(f"not a FITS file: {self.size} bytes, less than one FITS header block (2880 bytes)", path)
            self._hdul = fits.open(self._fh, memmap=self.memmap, do_not_scale_image_data=True, lazy_load_hdus=True)
        except FrameError:
            self._close()
            raise
        except Exception as exc:   # noqa: BLE001 - whatever astropy makes of a damaged file
            self._close()
            hint = _header_hint(path, self.size)
            raise FrameError(f"not a readable FITS file: {hint}" if hint else
                             f"not a readable FITS file ({_reason(exc, self.caught)})", path) from None
        return self._hdul

    def _close(self):
        try:
            if self._hdul is not None:
                self._hdul.close()
        except Exception:   # noqa: BLE001
            pass
        if self._fh is not None:
            self._fh.close()
        self._np.__exit__(None, None, None)
        self._warn.__exit__(None, None, None)
        WARNINGS_LOCK.release()

    def __exit__(self, *exc):
        self._close()
        return False

    @property
    def disk_size(self) -> int | None:
        """The file's size, to check the data the header announces against; None for a
        compressed file (its size is not the data's)."""
        return None if self.compressed else self.size


def _is_compressed_magic(head: bytes) -> bool:
    """The first bytes of a whole-file compressed FITS (gzip, bzip2, zip), which astropy reads
    transparently."""
    return head[:2] == b"\x1f\x8b" or head[:3] == b"BZh" or head[:4] == b"PK\x03\x04"


def _check_bitpix(bitpix, path) -> None:
    if isinstance(bitpix, bool) or bitpix not in FITS_BITPIX:
        raise FrameError(f"BITPIX = {bitpix!r} is not a FITS pixel type ({', '.join(map(str, FITS_BITPIX))})", path)


def _check_pixels(hdu, path, size: int | None) -> None:
    """Refuse an image HDU whose pixel type is not a FITS one or whose data the file does not
    hold in full (a truncated file; ``size`` None: a compressed file, not checked)."""
    from astropy.io import fits

    hdr = hdu.header
    bitpix = hdr.get("BITPIX")
    _check_bitpix(bitpix, path)
    if size is None:
        return
    loc = (hdu.fileinfo() or {}).get("datLoc")
    if loc is None:
        return
    if isinstance(hdu, fits.CompImageHDU):
        span = (hdu.fileinfo() or {}).get("datSpan") or 0
        if span and size <= loc + span - 2880:   # the compressed data, up to the padding of their last block
            raise FrameError(f"truncated: the file has {size} bytes, its compressed image data end near byte {loc + span}", path)
        return
    nbytes = abs(int(bitpix)) // 8
    for k in range(1, int(hdr.get("NAXIS", 0)) + 1):
        nbytes *= int(hdr.get(f"NAXIS{k}", 0))
    if size < loc + nbytes:
        raise FrameError(f"truncated: the file has {size} bytes, its image data end at byte {loc + nbytes}", path)


def _header_int(header, key, path) -> int:
    v = header.get("Z" + key, header.get(key, 0))
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise FrameError(f"header keyword {key} = {v!r} is not an integer", path)
    return int(v)


def frame_info_from_header(header: fits.Header, path, hdu_index: int = 0) -> FrameInfo:
    """Check a header against the frame contract and return its :class:`FrameInfo`."""
    path = Path(path)
    notes: list[str] = []
    naxis = _header_int(header, "NAXIS", path)
    if naxis != 2:
        raise FrameError(f"image must be 2-D, has NAXIS = {naxis}", path)
    n1 = _header_int(header, "NAXIS1", path)
    n2 = _header_int(header, "NAXIS2", path)
    if n1 < 2 or n2 < 2:
        raise FrameError(f"image is {n1} x {n2} pixels: too small", path)
    bitpix = header.get("ZBITPIX", header.get("BITPIX"))
    if bitpix is not None:
        _check_bitpix(bitpix, path)
    _number(header, "BZERO", path, required=False)
    if _number(header, "BSCALE", path, required=False, default=1.0) == 0.0:
        raise FrameError("header keyword BSCALE = 0: every pixel would read 0", path)

    if "TIMESYS" in header:
        ts = str(header["TIMESYS"]).strip().upper()
        if ts != "UTC":
            raise FrameError(f"TIMESYS = {header['TIMESYS']!r}: dzc needs UTC time stamps (TIMESYS = 'UTC')", path)
    if "DATE-OBS" not in header:
        raise FrameError("missing header keyword DATE-OBS (UTC start of the exposure)", path)
    t_start = _time(header, "DATE-OBS", path)
    exptime = _number(header, "EXPTIME", path, lo=0.0, hi=3600.0)
    if "DATE-AVG" in header:
        t_mid = _time(header, "DATE-AVG", path)
    else:
        from astropy import units as u

        t_mid = t_start + (exptime / 2.0) * u.s
    focal = _number(header, "FOCALLEN", path, lo=0.0, lo_open=True, hi=1e6)
    px = _number(header, "XPIXSZ", path, lo=0.0, lo_open=True, hi=1000.0)
    if "YPIXSZ" in header:
        py = _number(header, "YPIXSZ", path, lo=0.0, lo_open=True, hi=1000.0)
    else:
        py = px
        notes.append("no YPIXSZ: square pixels assumed")
    lat, lon, height, site_notes = _site(header, path)
    notes += site_notes
    rot = _number(header, "ROTATANG", path, required=False)
    if rot is not None:
        rot = float(np.mod(rot, 360.0))
    has_tx, has_ty = "TILTX" in header, "TILTY" in header
    if has_tx != has_ty:
        raise FrameError(f"missing header keyword {'TILTY' if has_tx else 'TILTX'} (TILTX and TILTY go together)", path)
    tx = _number(header, "TILTX", path, required=False, lo=-36000.0, hi=36000.0)
    ty = _number(header, "TILTY", path, required=False, lo=-36000.0, hi=36000.0)
    pressure = _number(header, "PRESSURE", path, required=False, lo=0.0, lo_open=True, hi=1200.0)
    temp = _number(header, "AIRTEMP", path, required=False, lo=-90.0, hi=60.0)
    hum = _number(header, "HUMIDITY", path, required=False, lo=0.0, hi=100.0)
    return FrameInfo(
        path=path, t_start=t_start, exptime_s=exptime, t_mid=t_mid, naxis1=n1, naxis2=n2,
        focal_length_mm=focal, pixel_size_x_um=px, pixel_size_y_um=py,
        site_lat_deg=lat, site_lon_deg=lon, site_height_m=height, rotation_deg=rot,
        tilt_x_arcsec=tx, tilt_y_arcsec=ty, pressure_hpa=pressure, temperature_c=temp,
        humidity_pct=hum, hdu_index=hdu_index, warnings=tuple(notes), header=header,
    )


def read_frame_info(path) -> FrameInfo:
    """Read and check one frame's header (no pixels; the file's length is checked against the
    data the header announces).  Raises :class:`FrameError` (one line, astropy's warnings not
    printed but put into the message)."""
    opened = _Opened(path)
    with opened as hdul:
        try:
            idx = image_hdu_index(hdul, path)
            info = frame_info_from_header(image_header(hdul, idx), path, idx)
            _check_pixels(hdul[idx], path, opened.disk_size)
        except FrameError:
            raise
        except Exception as exc:  # noqa: BLE001 - truncated / corrupt: astropy's reason, on one line
            raise FrameError(f"damaged FITS header ({_reason(exc, opened.caught)})", path) from None
        return info


def read_frame_data(path, info: FrameInfo | None = None) -> np.ndarray:
    """The pixels of a frame as a 2-D array ``data[y, x]``.

    Unsigned 16-bit frames (BITPIX 16 with BZERO 32768, BSCALE 1) come back as ``uint16`` without
    a float copy; everything else as ``float32`` with BZERO/BSCALE applied.  NaNs are kept;
    infinite pixels (and float64 values beyond float32's range) become NaN.  A damaged frame (a
    truncated file, a pixel type that is not FITS's, data that cannot be decoded) raises
    :class:`FrameError`, with astropy's warnings in the message rather than on stderr.
    """
    opened = _Opened(path, memmap=True)   # the pixels are converted straight from the mapped file
    with opened as hdul:
        try:
            return _pixels(hdul, info, path, opened.disk_size)
        except FrameError:
            raise
        except Exception as exc:  # noqa: BLE001 - whatever astropy or numpy make of damaged data
            raise FrameError(f"cannot read the image data ({_reason(exc, opened.caught)})", path) from None


def _pixels(hdul, info: FrameInfo | None, path, size: int | None) -> np.ndarray:
    from astropy.io import fits

    idx = info.hdu_index if info is not None else image_hdu_index(hdul, path)
    hdu = hdul[idx]
    _check_pixels(hdu, path, size)
    raw = hdu.data
    if raw is None or raw.ndim != 2:
        raise FrameError(f"image must be 2-D, has shape {None if raw is None else raw.shape}", path)
    if raw.dtype.kind not in "uif":
        raise FrameError(f"pixels of type {raw.dtype} are not FITS image pixels", path)
    hdr = hdu.header
    bzero = _number(hdr, "BZERO", path, required=False, default=0.0)
    bscale = _number(hdr, "BSCALE", path, required=False, default=1.0)
    if isinstance(hdu, fits.CompImageHDU) and raw.dtype.kind == "f":
        # astropy versions that decompress to scaled floats despite do_not_scale_image_data
        # (integer data come back raw, as from an uncompressed HDU: scaled below)
        bzero, bscale = 0.0, 1.0
    if raw.dtype.kind == "i" and raw.dtype.itemsize == 2 and bzero == 32768.0 and bscale == 1.0:
        # unsigned 16 bit: flip the sign bit while converting to native byte order (one pass)
        out = _scratch.empty("pixels", raw.shape, np.uint16)
        np.bitwise_xor(raw.view(raw.dtype.str.replace("i", "u")), np.uint16(0x8000), out=out)
        return out
    if raw.dtype.kind == "u" and bzero == 0.0 and bscale == 1.0:
        return np.array(raw, dtype=raw.dtype.newbyteorder("="), order="C")
    out = _scratch.copy("pixels", raw, np.float32)
    if bscale != 1.0:
        out *= np.float32(bscale)
    if bzero != 0.0:
        out += np.float32(bzero)
    blank = hdr.get("BLANK")
    if isinstance(blank, (int, np.integer)) and not isinstance(blank, bool) and raw.dtype.kind in "iu":
        out[raw == blank] = np.nan
    inf = np.isinf(out)
    if inf.any():   # an infinite pixel is no measurement (float64 nonsense, overflowing BSCALE)
        out[inf] = np.nan
    return out


def read_frame(path) -> tuple[FrameInfo, np.ndarray]:
    """Header and pixels of one frame."""
    info = read_frame_info(path)
    return info, read_frame_data(path, info)


# --------------------------------------------------------------------------- writing

def make_header(
    *,
    date_obs,
    exptime_s: float,
    focal_length_mm: float,
    pixel_size_x_um: float,
    pixel_size_y_um: float | None = None,
    site_lat_deg: float,
    site_lon_deg: float,
    site_height_m: float,
    rotation_deg: float | None = None,
    tilt_x_arcsec: float | None = None,
    tilt_y_arcsec: float | None = None,
    pressure_hpa: float | None = None,
    temperature_c: float | None = None,
    humidity_pct: float | None = None,
    extra: dict | None = None,
) -> fits.Header:
    """A header that follows the frame contract (NAXIS keywords are added by astropy)."""
    from astropy.io import fits
    from astropy.time import Time

    h = fits.Header()
    t = date_obs if isinstance(date_obs, Time) else Time(date_obs, scale="utc")
    h["DATE-OBS"] = (t.utc.isot, "UTC start of exposure")
    h["TIMESYS"] = ("UTC", "time scale of DATE-OBS")
    h["EXPTIME"] = (float(exptime_s), "[s] exposure time")
    h["FOCALLEN"] = (float(focal_length_mm), "[mm] focal length")
    h["XPIXSZ"] = (float(pixel_size_x_um), "[um] pixel size along x (NAXIS1)")
    h["YPIXSZ"] = (float(pixel_size_x_um if pixel_size_y_um is None else pixel_size_y_um), "[um] pixel size along y (NAXIS2)")
    h["SITELAT"] = (float(site_lat_deg), "[deg] approx. geodetic latitude (GNSS)")
    h["SITELONG"] = (float(site_lon_deg), "[deg] approx. geodetic longitude, east-positive")
    h["SITEELEV"] = (float(site_height_m), "[m] ellipsoidal height")
    if rotation_deg is not None:
        h["ROTATANG"] = (float(rotation_deg), "[deg] rotation encoder, clockwise from above")
    if tilt_x_arcsec is not None:
        h["TILTX"] = (float(tilt_x_arcsec), "[arcsec] tiltmeter along image +x")
        h["TILTY"] = (float(tilt_y_arcsec), "[arcsec] tiltmeter along image +y")
    if pressure_hpa is not None:
        h["PRESSURE"] = (float(pressure_hpa), "[hPa] air pressure")
    if temperature_c is not None:
        h["AIRTEMP"] = (float(temperature_c), "[deg C] air temperature")
    if humidity_pct is not None:
        h["HUMIDITY"] = (float(humidity_pct), "[%] relative humidity")
    for k, v in (extra or {}).items():
        h[k] = v
    return h


def write_frame(path, data: np.ndarray, header: fits.Header, *, overwrite: bool = False) -> None:
    """Write a frame atomically (temporary file in the same folder, then rename).

    ``uint16`` data are stored as BITPIX 16 with BZERO 32768 (the FITS convention)."""
    from astropy.io import fits

    from ._io import atomic_path

    path = Path(path)
    if path.exists() and not overwrite:
        raise FrameError("exists already (use overwrite)", path)
    with atomic_path(path, replace_fits=True) as tmp:   # a frame writer: FITS on purpose
        fits.PrimaryHDU(data=data, header=header).writeto(tmp, overwrite=True)


# --------------------------------------------------------------------------- sessions

def _site_distance_m(a: FrameInfo, b: FrameInfo) -> float:
    la1, la2 = math.radians(a.site_lat_deg), math.radians(b.site_lat_deg)
    dlon = math.radians(a.site_lon_deg - b.site_lon_deg)
    c = math.sin(la1) * math.sin(la2) + math.cos(la1) * math.cos(la2) * math.cos(dlon)
    ang = math.acos(max(-1.0, min(1.0, c)))
    return math.hypot(ang * _EARTH_RADIUS_M, a.site_height_m - b.site_height_m)


def angle_diff_deg(a, b):
    """Signed difference a − b wrapped to (−180°, 180°]."""
    d = wrap_deg(np.asarray(a, float) - np.asarray(b, float))
    d = np.where(d == -180.0, 180.0, d)
    return float(d) if np.ndim(d) == 0 else d


def pair_frames(frames: Sequence[FrameInfo], rotations_deg: Sequence[float | None] | None = None) -> list[tuple[int, int]]:
    """:func:`find_opposite_pairs` of time-ordered frames, by their ROTATANG or by
    ``rotations_deg`` in their stead (dzc.solve: a turn shown by the plates)."""
    t0 = frames[0].t_mid
    rots = [f.rotation_deg for f in frames] if rotations_deg is None else rotations_deg
    return find_opposite_pairs(rots, [(f.t_mid - t0).sec for f in frames])


def find_opposite_pairs(rotations_deg: Sequence[float | None], times_s: Sequence[float],
                        tolerance_deg: float = OPPOSITE_TOLERANCE_DEG) -> list[tuple[int, int]]:
    """Pair frames whose encoder readings differ by 180° ± ``tolerance_deg``.

    Each frame is used once; among candidates the pairs closest in time win (greedy, ties by
    index), which for the papers' 16-frame cycle gives its 8 solving units.  Returned pairs are
    ``(i, j)`` with ``i`` the earlier frame, sorted by ``i``.
    """
    n = len(rotations_deg)
    cands = []
    for i in range(n):
        for j in range(i + 1, n):
            ri, rj = rotations_deg[i], rotations_deg[j]
            if ri is None or rj is None:
                continue
            if abs(abs(angle_diff_deg(ri, rj)) - 180.0) <= tolerance_deg:
                cands.append((abs(times_s[j] - times_s[i]), i, j))
    cands.sort()
    used: set[int] = set()
    pairs = []
    for _, i, j in cands:
        if i in used or j in used:
            continue
        used.update((i, j))
        pairs.append((i, j) if times_s[i] <= times_s[j] else (j, i))
    return sorted(pairs)


@dataclass
class Session:
    """The frames of one station (sorted by mid-exposure epoch) and their opposite pairs.

    ``skipped``: the files of the folder that could not be used as frames, each with its reason
    (a damaged file, a header that fails the frame contract); each is also in ``warnings``."""

    frames: list[FrameInfo]
    pairs: list[tuple[int, int]]
    warnings: list[str] = field(default_factory=list)
    skipped: list[tuple[Path, str]] = field(default_factory=list)

    @property
    def paths(self) -> list[Path]:
        return [f.path for f in self.frames]

    def __len__(self) -> int:
        return len(self.frames)


def skipped_note(path, reason: str) -> str:
    """The warning that lists a skipped frame: ``"frame_003.fits: skipped: <reason>"``."""
    return f"{Path(path).name}: skipped: {reason}"


def skipped_summary(skipped: Sequence[tuple[Path, str]], n_total: int) -> str:
    """One line on the skipped frames: how many, and the first reasons (with the frames that
    share each); when all were skipped for one reason, that reason."""
    groups: dict[str, list[str]] = {}
    for p, why in skipped:
        groups.setdefault(why, []).append(Path(p).name)
    head = f"{len(skipped)} of {n_total} frame{'s' if n_total != 1 else ''} skipped"
    if len(groups) == 1 and len(skipped) > 1:
        (why, names), = groups.items()
        return f"{head}, all for the same reason: {why} ({names[0]} … {names[-1]})"
    items = [f"{names[0]}{f' and {len(names) - 1} more' if len(names) > 1 else ''}: {why}"
             for why, names in list(groups.items())[:3]]
    return f"{head} ({'; '.join(items)}{'; …' if len(groups) > 3 else ''})"


def check_consistent(frames: Sequence[FrameInfo], *, site: bool = True) -> None:
    """Raise :class:`SessionError` when frames disagree on the sensor or (``site``) the site (> 1 km)."""
    ref = frames[0]
    for f in frames[1:]:
        if (f.naxis1, f.naxis2) != (ref.naxis1, ref.naxis2):
            raise SessionError(f"sensor is {f.naxis1} x {f.naxis2} px but {ref.name} is {ref.naxis1} x {ref.naxis2} px: not one session", f.path)
        for attr, key in (("pixel_size_x_um", "XPIXSZ"), ("pixel_size_y_um", "YPIXSZ"), ("focal_length_mm", "FOCALLEN")):
            a, b = getattr(f, attr), getattr(ref, attr)
            if abs(a - b) > 1e-3 * abs(b):
                raise SessionError(f"{key} = {a:g} but {ref.name} has {b:g}: not one session", f.path)
        d = _site_distance_m(ref, f) if site else 0.0
        if d > SITE_TOLERANCE_M:
            raise SessionError(f"site is {d / 1000:.1f} km from that of {ref.name} (more than 1 km): not one station", f.path)


def _fmt_gap(sec: float) -> str:
    return f"{sec / 3600:.1f} h" if sec >= 5400 else f"{sec / 60:.0f} min"


def split_frames(frames: Sequence[FrameInfo], *, max_gap_s: float = MAX_GAP_S,
                 site_tol_m: float = SITE_SPLIT_M) -> list[tuple[list[int], str | None]]:
    """Split time-sorted frames into the sessions of their set-ups: a new one begins after a gap
    longer than ``max_gap_s`` or where the header site moves by more than ``site_tol_m`` from the
    first frame of the current one.  Returns ``[(frame indices, why this part begins or None)]``."""
    parts: list[tuple[list[int], str | None]] = []
    cur: list[int] = []
    why: str | None = None
    for k, f in enumerate(frames):
        if cur:
            prev, first = frames[cur[-1]], frames[cur[0]]
            gap = (f.t_mid - prev.t_mid).sec
            moved = _site_distance_m(first, f)
            reason = None
            if gap > max_gap_s:
                reason = f"a gap of {_fmt_gap(gap)} between {prev.name} and {f.name} (--max-gap {max_gap_s / 60:g} min)"
            elif moved > site_tol_m:
                reason = f"the site moves by {moved:.0f} m at {f.name} (SITELAT/SITELONG; a new set-up)"
            if reason:
                parts.append((cur, why))
                cur, why = [], reason
        cur.append(k)
    parts.append((cur, why))
    return parts


def sessions_of(session: Session, *, max_gap_s: float = MAX_GAP_S, site_tol_m: float = SITE_SPLIT_M) -> list[tuple[Session, str | None]]:
    """The set-ups of a read session (:func:`split_frames`), each with its own opposite pairs:
    ``[(Session, why it begins)]``; one element when the frames are one session."""
    groups = split_frames(session.frames, max_gap_s=max_gap_s, site_tol_m=site_tol_m)
    if len(groups) == 1:
        return [(session, None)]
    out = []
    for idx, why in groups:
        frames = [session.frames[k] for k in idx]
        pairs = pair_frames(frames)
        names = {f.name for f in frames}
        # the frames skipped while reading belong to no part: every part lists them
        skip_notes = {skipped_note(p, r) for p, r in session.skipped}
        notes = [w for w in session.warnings if w in skip_notes or w.split(":", 1)[0] in names or ":" not in w]
        out.append((Session(frames=frames, pairs=pairs, warnings=notes, skipped=list(session.skipped)), why))
    return out


def read_session(source, *, require_pairs: bool = False, split: bool = False) -> Session:
    """Read and check the headers of a session: a folder of frames, a list of files, or a list of
    :class:`FrameInfo` (headers read already: they are checked, not read again).

    A frame that cannot be used (an empty, truncated or corrupt file, a pixel type that is not
    FITS's, a header that fails the frame contract) is skipped: it is listed with its reason in
    ``Session.skipped`` and ``Session.warnings``.  When no frame is left the session is refused
    with one line that gives the first reasons (a single frame given: its own FrameError).

    Frames are sorted by mid-exposure epoch.  Two frames with the same epoch are an error (a
    copied file).  With ``require_pairs`` a session without an opposite pair is an error.
    ``split``: the frames may be of several set-ups (split them with :func:`sessions_of`), so
    a site that moves is no error here.
    """
    given: list = []
    if not isinstance(source, (str, os.PathLike)):
        source = list(source)                  # an iterator is read once
        given = source if source and all(isinstance(f, FrameInfo) for f in source) else []
    paths = [f.path for f in given] if given else list_frame_files(source)   # given: headers read already (dzc watch)
    where = Path(source) if isinstance(source, (str, os.PathLike)) else paths[0].parent
    frames: list[FrameInfo] = list(given)
    skipped: list[tuple[Path, str]] = []
    errors: list[FrameError] = []
    for p in paths if not given else ():
        try:
            frames.append(read_frame_info(p))
        except FrameError as exc:
            skipped.append((p, exc.message))
            errors.append(exc)
    if not frames:
        if len(paths) == 1:
            raise errors[0]
        raise SessionError(f"no usable frame: {skipped_summary(skipped, len(paths))}", where)
    frames.sort(key=lambda f: (f.t_mid.jd1, f.t_mid.jd2, f.name))
    check_consistent(frames, site=not split)
    for a, b in zip(frames, frames[1:]):
        if abs((b.t_mid - a.t_mid).sec) < 1e-3:
            raise SessionError(f"has the same epoch as {a.name}: duplicate frame?", b.path)
    pairs = pair_frames(frames)
    notes = [skipped_note(p, why) for p, why in skipped]
    notes += [f"{f.name}: {w}" for f in frames for w in f.warnings]
    missing_rot = [f.name for f in frames if f.rotation_deg is None]
    if missing_rot:
        notes.append(f"no ROTATANG in {len(missing_rot)} frame(s) ({', '.join(missing_rot[:3])}{'…' if len(missing_rot) > 3 else ''}): they cannot be paired")
    if require_pairs and not pairs:
        also = f"; {skipped_summary(skipped, len(paths))}" if skipped else ""
        rots = [f.rotation_deg for f in frames if f.rotation_deg is not None]
        if not rots:
            also = f": no frame has ROTATANG{also}"
        elif len(frames) >= 2:
            span = float(np.ptp(np.mod(np.asarray(rots) - rots[0] + 180.0, 360.0)))   # (wrap-safe about the first)
            if span <= 2.0 * OPPOSITE_TOLERANCE_DEG:
                also = (f": all {len(rots)} frames with ROTATANG read {rots[0]:.1f}° (within {span:.1f}°; the "
                        f"encoder stuck or not read?){also}")
        raise SessionError(f"no opposite pair: no two frames whose ROTATANG differ by 180 deg (+-2){also}", where)
    return Session(frames=frames, pairs=pairs, warnings=notes, skipped=skipped)
