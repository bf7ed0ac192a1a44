"""Apparent places: catalogue stars -> topocentric apparent directions in ITRS, and refraction.

Chain (IAU 2006/2000A, CIO based, ERFA): per epoch ``erfa.apco13`` gives the star-independent
quantities (observer's barycentric position and velocity *including the diurnal motion*, Sun,
GCRS→CIRS matrix); per star, vectorised, ``erfa.pmpx`` (space motion to the epoch with
parallax, seen from the observer), ``erfa.ldsun`` (light deflection by the Sun), ``erfa.ab``
(annual + diurnal aberration), the bias–precession–nutation matrix (→ CIRS); then the Earth
rotation angle (UT1) and polar motion (``erfa.pom00`` with s′) give ITRS:

    v_ITRS = W(xp, yp, s′) · R3(ERA) · v_CIRS

No refraction here: :func:`refract` applies it about a *given* zenith direction, because it
acts about the plumb line (the astronomical zenith, unknown until solved), not the ellipsoid
normal.  Directions are unit vectors in ITRS, shape ``(N, 3)`` (or ``(M, N, 3)`` for M epochs).
See ``docs/apparent.md`` (accuracy against astropy, timings).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from ._io import WARNINGS_LOCK
from .errors import DzcError
from .geometry import local_frame

__all__ = [
    "Site",
    "Atmosphere",
    "ApparentPlaces",
    "star_directions_itrs",
    "refract",
    "refraction_coefficients",
    "zenith_radec_deg",
]


def _erfa():
    import erfa

    return erfa


# ---------------------------------------------------------------------------------------------
# site, atmosphere, frames


@dataclass(frozen=True)
class Site:
    """An observing site: geodetic WGS84 latitude, east-positive longitude (deg), height (m)."""

    lat_deg: float
    lon_deg: float
    height_m: float = 0.0

    def __post_init__(self):
        for name in ("lat_deg", "lon_deg", "height_m"):
            v = getattr(self, name)
            try:
                ok = np.isfinite(float(v))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise DzcError(f"site: {name} must be a finite number, got {v!r}")
        if not -90.0 <= float(self.lat_deg) <= 90.0:
            raise DzcError(f"site: lat_deg {self.lat_deg} outside [-90, 90]")
        if not -360.0 <= float(self.lon_deg) <= 360.0:
            raise DzcError(f"site: lon_deg {self.lon_deg} outside [-360, 360]")
        if not -1000.0 <= float(self.height_m) <= 10000.0:
            raise DzcError(f"site: height_m {self.height_m} outside [-1000, 10000] m")

    @property
    def itrs_m(self) -> np.ndarray:
        """Geocentric ITRS position (m)."""
        return _erfa().gd2gc(1, np.radians(self.lon_deg), np.radians(self.lat_deg), float(self.height_m))

    @property
    def up_itrs(self) -> np.ndarray:
        """The ellipsoid normal (geodetic zenith) as an ITRS unit vector."""
        return local_frame(self.lat_deg, self.lon_deg)[2]


@dataclass(frozen=True)
class Atmosphere:
    """Meteorological conditions for refraction.

    ``pressure_hpa`` at the site, ``temperature_c`` ambient, ``relative_humidity`` in 0–1,
    ``wavelength_um`` effective wavelength (0.55 µm ≈ V; ERFA's model is valid 0.1–1000 µm,
    radio above 100 µm).  ``source`` says where the values came from.
    """

    pressure_hpa: float
    temperature_c: float
    relative_humidity: float
    wavelength_um: float = 0.55
    source: str = "given"

    def __post_init__(self):
        checks = [("pressure_hpa", 0.0, 1200.0), ("temperature_c", -100.0, 60.0),
                  ("relative_humidity", 0.0, 1.0), ("wavelength_um", 0.1, 1e6)]
        for name, lo, hi in checks:
            v = getattr(self, name)
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise DzcError(f"atmosphere: {name} must be a number, got {v!r}") from None
            if not (np.isfinite(v) and lo <= v <= hi):
                raise DzcError(f"atmosphere: {name} = {v} outside [{lo}, {hi}]")

    @classmethod
    def standard(cls, height_m: float, relative_humidity: float = 0.5, wavelength_um: float = 0.55) -> "Atmosphere":
        """ICAO/ISA standard atmosphere at ``height_m``: T = 15 °C − 6.5 K/km · h,
        p = 1013.25 hPa · (1 − 0.0065 h / 288.15 K)^5.25588, relative humidity 0.5 (assumed)."""
        h = float(height_m)
        t = 15.0 - 0.0065 * h
        p = 1013.25 * (1.0 - 0.0065 * h / 288.15) ** 5.25588
        return cls(p, t, relative_humidity, wavelength_um,
                   source=f"standard atmosphere (ISA) at {h:.0f} m, RH {relative_humidity:g} assumed")

    @classmethod
    def none(cls) -> "Atmosphere":
        """No atmosphere (pressure 0): refraction is zero."""
        return cls(0.0, 0.0, 0.0, 0.55, source="no refraction")


def refraction_coefficients(atmosphere: Atmosphere) -> tuple[float, float]:
    """(A, B) in radians of the model  ζ_true − ζ_obs = A tan ζ_obs + B tan³ ζ_obs  (erfa.refco)."""
    a = atmosphere
    return tuple(float(x) for x in _erfa().refco(a.pressure_hpa, a.temperature_c, a.relative_humidity,
                                                a.wavelength_um))


# ---------------------------------------------------------------------------------------------
# refraction


def refract(v_itrs, zenith_itrs, atmosphere) -> np.ndarray:
    """Refracted (observed) directions of the unrefracted topocentric directions ``v_itrs``
    (..., 3), refraction applied about the given ``zenith_itrs`` (unit vector (3,) or
    broadcastable).  ``atmosphere``: an :class:`Atmosphere`, an ``(A, B)`` pair (rad), or None
    (no refraction).

    The model and its inversion are those of ``erfa.atioq``: Δζ = A tan ζ + B tan³ ζ with one
    Newton–Raphson step from the unrefracted ζ, and directions below 3° altitude treated as at
    it.  Use the plumb line (astronomical zenith) as ``zenith_itrs`` — refraction acts about the
    local vertical of the atmosphere, not the ellipsoid normal.
    """
    v = np.asarray(v_itrs, float)
    if atmosphere is None:
        return v.copy()
    a, b = atmosphere if isinstance(atmosphere, tuple) else refraction_coefficients(atmosphere)
    u = np.asarray(zenith_itrs, float)
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    z = np.sum(v * u, axis=-1)  # cos of zenith distance
    perp = v - z[..., None] * u
    r = np.linalg.norm(perp, axis=-1)  # sin of zenith distance
    r = np.maximum(r, 1e-6)  # CELMIN
    zc = np.maximum(z, 0.05)  # SELMIN
    tz = r / zc
    w = b * tz * tz
    d = (a + w) * tz / (1.0 + (a + 3.0 * w) / (zc * zc))  # atioq's A tan z + B tan^3 z, NR-corrected
    cosdel = 1.0 - d * d / 2.0
    f = cosdel - d * zc / r
    out = f[..., None] * perp + (cosdel * zc + d * r)[..., None] * u
    # keep exact unit length (the small-angle cosdel leaves ~1e-16 level errors)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


# ---------------------------------------------------------------------------------------------
# apparent places


def _as_time(t_utc):
    from astropy.time import Time

    t = t_utc if isinstance(t_utc, Time) else Time(t_utc, scale="utc")
    return t.utc


@dataclass
class ApparentPlaces:
    """Star-independent quantities for apparent places at epoch(s) ``t_utc`` at ``site``.

    ``t_utc``: astropy ``Time`` (scalar or 1-d array; UTC).  ``eop``: an
    :class:`~dzc.eop.EarthOrientation` (default: the bundled IERS tables, no extrapolation).
    Attributes after construction: ``eop_values`` (:class:`~dzc.eop.EOP`), ``astrom`` (the ERFA
    ASTROM structure(s)), ``c2t`` (CIRS→ITRS matrices), ``epoch_jyear`` (Julian epoch, TT).
    """

    t_utc: object
    site: Site
    eop: object = None
    eop_values: object = field(init=False, repr=False)

    def __post_init__(self):
        from .eop import default_earth_orientation

        erfa = _erfa()
        self.t_utc = _as_time(self.t_utc)
        if self.t_utc.ndim > 1:
            raise DzcError("ApparentPlaces: t_utc must be a scalar or 1-d Time")
        if self.eop is None:
            self.eop = default_earth_orientation()
        self.eop_values = ev = self.eop.at(self.t_utc)
        utc1, utc2 = self.t_utc.jd1, self.t_utc.jd2
        elong, phi, hm = np.radians(self.site.lon_deg), np.radians(self.site.lat_deg), float(self.site.height_m)
        with WARNINGS_LOCK, warnings.catch_warnings():
            warnings.simplefilter("ignore", erfa.ErfaWarning)  # "dubious year" past the leap-second table
            # per-epoch quantities, once (no refraction: phpa = 0)
            self.astrom, self.eo = erfa.apco13(utc1, utc2, ev.dut1_s, elong, phi, hm, ev.xp_rad, ev.yp_rad,
                                               0.0, 0.0, 0.0, 0.55)
            tai1, tai2 = erfa.utctai(utc1, utc2)
            tt1, tt2 = erfa.taitt(tai1, tai2)
            ut11, ut12 = erfa.utcut1(utc1, utc2, ev.dut1_s)
        self.era_rad = erfa.era00(ut11, ut12)
        sp = erfa.sp00(tt1, tt2)
        # CIRS -> ITRS: W(xp, yp, s') R3(ERA)
        self.c2t = erfa.pom00(ev.xp_rad, ev.yp_rad, sp) @ erfa.rz(self.era_rad, np.eye(3))
        self.epoch_jyear = erfa.epj(tt1, tt2)  # TT ~ TDB (< 2 ms) for space motion

    @property
    def scalar(self) -> bool:
        return self.t_utc.ndim == 0

    def directions_cirs(self, stars) -> np.ndarray:
        """Topocentric apparent directions in CIRS (unit vectors, (N, 3) or (M, N, 3))."""
        erfa = _erfa()
        ra, dec = np.radians(stars["ra_deg"]), np.radians(stars["dec_deg"])
        pr = np.radians(np.asarray(stars["pmra_masyr"], float) / 3.6e6) / np.cos(dec)  # dRA/dt
        pd = np.radians(np.asarray(stars["pmdec_masyr"], float) / 3.6e6)
        px = np.asarray(stars["parallax_mas"], float) / 1000.0
        ref = np.asarray(stars["ref_epoch_jyear"], float)
        a = self.astrom
        if self.scalar:
            pmt = self.epoch_jyear - ref
            eb, eh, em, v, bm1, bpn = a["eb"], a["eh"], a["em"], a["v"], a["bm1"], a["bpn"]
        else:
            pmt = self.epoch_jyear[:, None] - ref[None, :]
            eb, eh, v = a["eb"][:, None, :], a["eh"][:, None, :], a["v"][:, None, :]
            em, bm1, bpn = a["em"][:, None], a["bm1"][:, None], a["bpn"][:, None, :, :]
        p = erfa.pmpx(ra, dec, pr, pd, px, 0.0, pmt, eb)  # space motion + parallax (observer)
        p = erfa.ldsun(p, eh, em)  # light deflection by the Sun
        p = erfa.ab(p, v, em, bm1)  # annual + diurnal aberration (v includes the site's motion)
        return erfa.rxp(bpn, p)  # GCRS -> CIRS (IAU 2006/2000A, CIO based)

    def directions_itrs(self, stars) -> np.ndarray:
        """Topocentric apparent directions in ITRS, *without refraction* (unit vectors).

        ``stars``: structured array with the :data:`~dzc.catalog.CATALOG_DTYPE` fields
        ``ra_deg, dec_deg, ref_epoch_jyear, pmra_masyr, pmdec_masyr, parallax_mas``.
        Shape ``(N, 3)`` for one epoch, ``(M, N, 3)`` for M epochs.
        """
        vc = self.directions_cirs(stars)
        c2t = self.c2t if self.scalar else self.c2t[:, None, :, :]
        return np.einsum("...ij,...j->...i", c2t, vc)

    def itrs_to_icrs_radec_deg(self, v_itrs) -> tuple[np.ndarray, np.ndarray]:
        """Astrometric ICRS RA, Dec (deg) of topocentric apparent ITRS directions (inverse chain:
        polar motion, ERA, then ``erfa.aticq`` — aberration and light deflection inverted).
        Scalar epoch only."""
        erfa = _erfa()
        if not self.scalar:
            raise DzcError("itrs_to_icrs_radec_deg needs a single epoch")
        vc = np.einsum("ji,...j->...i", self.c2t, np.asarray(v_itrs, float))
        ri, di = erfa.c2s(vc)
        rc, dc = erfa.aticq(ri, di, self.astrom)
        return np.degrees(erfa.anp(rc)), np.degrees(dc)


def star_directions_itrs(stars, t_utc, site: Site, eop=None, atmosphere=None, zenith_itrs=None) -> np.ndarray:
    """Apparent topocentric ITRS directions of ``stars`` at ``t_utc``; with ``atmosphere``,
    refracted about ``zenith_itrs`` (default: the site's ellipsoid normal — pass the plumb line
    when it is known)."""
    v = ApparentPlaces(t_utc, site, eop).directions_itrs(stars)
    if atmosphere is None:
        return v
    return refract(v, site.up_itrs if zenith_itrs is None else zenith_itrs, atmosphere)


def zenith_radec_deg(t_utc, lat_deg, lon_deg, eop=None, height_m: float = 0.0) -> tuple[float, float]:
    """ICRS (astrometric) RA, Dec in degrees of the direction (lat_deg, lon_deg) — the zenith of
    a station with astronomical latitude/longitude (lat, lon) — at ``t_utc``.  Exact inverse of
    the apparent-place chain (sub-mas); used for catalogue windows."""
    ap = ApparentPlaces(t_utc, Site(lat_deg, lon_deg, height_m), eop)
    if not ap.scalar:
        out = [zenith_radec_deg(t, lat_deg, lon_deg, ap.eop, height_m) for t in ap.t_utc]
        return np.array([o[0] for o in out]), np.array([o[1] for o in out])
    ra, dec = ap.itrs_to_icrs_radec_deg(local_frame(lat_deg, lon_deg)[2])
    return float(ra), float(dec)
