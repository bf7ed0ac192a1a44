"""Geometry shared by the solver's stages: units, unit vectors, longitude/latitude, local frames,
the tangent-plane (gnomonic) projection and longitude wrapping.

One home for each formula (docs/architecture.md): every solver module imports these instead of
writing its own.  The simulator (:mod:`dzc.simulate`, :mod:`dzc.simulate_render`) keeps its own
copies on purpose: it is the independent forward model the solver is tested against.

Conventions
-----------
* Directions are unit 3-vectors (``(..., 3)`` arrays) in a right-handed frame with z the pole:
  ITRS for the plumb line and the site, ICRS/CIRS for the stars.
* Longitude is east-positive, in degrees; :func:`lonlat_deg` returns it in (−180°, 180°],
  :func:`dir_to_radec` returns right ascension in [0°, 360°).
* The tangent plane at a centre direction c has the basis e1 = east = normalize(z × c),
  e2 = north = c × e1 (at the poles, where z × c vanishes, e1 = +y); standard coordinates
  (ξ, η) are in radians.
"""
from __future__ import annotations

import math

import numpy as np

from .errors import SolveError

#: arcseconds per radian (180·3600/π)
ARCSEC_PER_RAD = 180.0 / math.pi * 3600.0
#: radians per arcsecond
RAD_PER_ARCSEC = 1.0 / ARCSEC_PER_RAD
#: FWHM of a Gaussian per standard deviation: 2·√(2 ln 2)
FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))

__all__ = ["ARCSEC_PER_RAD", "RAD_PER_ARCSEC", "FWHM_PER_SIGMA", "unit", "lonlat_deg", "unit_from_lonlat_deg",
           "local_frame", "tangent_basis", "gnomonic", "gnomonic_inverse", "radec_to_dir", "dir_to_radec",
           "angle_between_rad", "wrap_deg", "east_arc_arcsec", "pixel_angle_rad"]


def unit(v) -> np.ndarray:
    """``v`` (…, 3) scaled to unit length."""
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def lonlat_deg(v):
    """(longitude east-positive in (−180°, 180°], latitude) in degrees of directions ``v`` (…, 3),
    any length: lon = atan2(v_y, v_x), lat = atan2(v_z, hypot(v_x, v_y)).

    Floats for one vector (shape (3,)), arrays of shape ``v.shape[:-1]`` otherwise."""
    v = np.asarray(v, float)
    lon = np.degrees(np.arctan2(v[..., 1], v[..., 0]))
    lon = np.where(lon <= -180.0, lon + 360.0, lon)
    lat = np.degrees(np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1])))
    if v.ndim == 1:
        return float(lon), float(lat)
    return lon, lat


def unit_from_lonlat_deg(lon_deg, lat_deg) -> np.ndarray:
    """Unit vectors (…, 3) of longitude/latitude in degrees (inverse of :func:`lonlat_deg`)."""
    return local_frame(lat_deg, lon_deg)[2]


def local_frame(lat_deg, lon_deg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """East, north and up unit vectors (each ``(…, 3)``) at latitude/longitude in degrees:
    up = (cos φ cos λ, cos φ sin λ, sin φ), east = (−sin λ, cos λ, 0), north = up × east."""
    phi, lam = np.radians(np.asarray(lat_deg, float)), np.radians(np.asarray(lon_deg, float))
    cp, sp, cl, sl = np.cos(phi), np.sin(phi), np.cos(lam), np.sin(lam)
    u = np.stack(np.broadcast_arrays(cp * cl, cp * sl, sp), axis=-1)
    e = np.stack(np.broadcast_arrays(-sl, cl, np.zeros_like(cl)), axis=-1)
    n = np.cross(u, e)
    return e, n, u


def tangent_basis(center_dir) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors (c, e1 = east, e2 = north) of the tangent plane at ``center_dir``.

    ``e1 = normalize(z × c)``, ``e2 = c × e1``; at the poles (|z × c| < 1e-12) ``e1`` is the
    +y axis so that the basis stays defined.  Raises :class:`SolveError` for a zero or
    non-finite vector.
    """
    c = np.asarray(center_dir, dtype=float).reshape(3)
    n = np.linalg.norm(c)
    if not np.isfinite(n) or n == 0:
        raise SolveError(f"tangent direction {c.tolist()} is not a direction")
    c = c / n
    # the cross products written out (np.cross costs ~30 µs a call; this is called ~1000 times a solve)
    c0, c1, c2 = float(c[0]), float(c[1]), float(c[2])
    ne = math.sqrt(c1 * c1 + c0 * c0)                      # |z × c|, z × c = (−c1, c0, 0)
    if ne < 1e-12:
        a0, a1, a2 = 0.0, 1.0, 0.0
    else:
        a0, a1, a2 = -c1 / ne, c0 / ne, 0.0
    e1 = np.array([a0, a1, a2])
    e2 = np.array([c1 * a2 - c2 * a1, c2 * a0 - c0 * a2, c0 * a1 - c1 * a0])   # c × e1
    return c, e1, e2


def gnomonic(dirs, center_dir) -> tuple[np.ndarray, np.ndarray]:
    """Standard coordinates (N, 2; east, north; radians) of directions ``dirs`` (N, 3) about
    ``center_dir``: ξ = d·e1 / d·c, η = d·e2 / d·c.

    Returns ``(xi_eta, front)``; ``front`` is False for directions 90° or more from the centre
    (their ξ, η are NaN).
    """
    c, e1, e2 = tangent_basis(center_dir)
    d = np.atleast_2d(np.asarray(dirs, dtype=float))
    w = d @ c
    front = w > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.stack([d @ e1, d @ e2], axis=-1) / w[:, None]
    out[~front] = np.nan
    return out, front


def gnomonic_inverse(xi_eta, center_dir) -> np.ndarray:
    """Unit vectors (N, 3) of the standard coordinates ``xi_eta`` (N, 2, radians) about ``center_dir``."""
    c, e1, e2 = tangent_basis(center_dir)
    s = np.atleast_2d(np.asarray(xi_eta, dtype=float))
    v = c[None, :] + s[:, :1] * e1[None, :] + s[:, 1:2] * e2[None, :]
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def radec_to_dir(ra_deg, dec_deg) -> np.ndarray:
    """Unit vectors (N, 3) of right ascension / declination (or longitude / latitude) in degrees."""
    ra = np.radians(np.asarray(ra_deg, dtype=float))
    dec = np.radians(np.asarray(dec_deg, dtype=float))
    cd = np.cos(dec)
    return np.stack([cd * np.cos(ra), cd * np.sin(ra), np.sin(dec)], axis=-1)


def dir_to_radec(dirs) -> tuple[np.ndarray, np.ndarray]:
    """Right ascension in [0°, 360°) and declination (degrees) of directions (…, 3), any length."""
    d = np.asarray(dirs, dtype=float)
    ra = np.degrees(np.arctan2(d[..., 1], d[..., 0])) % 360.0
    dec = np.degrees(np.arcsin(np.clip(d[..., 2] / np.linalg.norm(d, axis=-1), -1.0, 1.0)))
    return ra, dec


def angle_between_rad(a, b) -> np.ndarray:
    """Angle (radians) between unit vectors ``a`` and ``b`` (…, 3), accurate also for tiny angles:
    atan2(|a × b|, a·b)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def wrap_deg(d_deg):
    """An angle difference in degrees wrapped to [−180°, 180°): (d + 180) mod 360 − 180."""
    return (d_deg + 180.0) % 360.0 - 180.0


def east_arc_arcsec(lon_deg, lon0_deg, lat_deg):
    """The east-west arc (arcsec, east-positive) from longitude ``lon0_deg`` to ``lon_deg`` on the
    parallel of latitude ``lat_deg``: wrap(λ − λ0)·3600·cos φ (e.g. η = (Λ − λ)·cos φ)."""
    return wrap_deg(np.asarray(lon_deg, float) - lon0_deg) * 3600.0 * np.cos(np.radians(lat_deg))


def pixel_angle_rad(pixel_size_um: float, focal_length_mm: float) -> float:
    """The angle (rad) one pixel of ``pixel_size_um`` subtends at the centre of a lens of focal
    length ``focal_length_mm``: atan(p / f), the nominal plate scale."""
    return math.atan(pixel_size_um * 1e-3 / focal_length_mm)
