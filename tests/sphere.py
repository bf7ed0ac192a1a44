"""Sphere helpers for the tests, written apart from dzc (so that a mistake shared with
``dzc.plate`` cannot pass): RA/Dec ↔ unit vectors, local east/north, angles, and astropy's TAN
WCS as the projection of synthetic skies."""
from __future__ import annotations

import math

import numpy as np


def vec(ra_deg, dec_deg):
    """Unit vectors (…, 3) of RA/Dec (deg): (cos δ cos α, cos δ sin α, sin δ)."""
    a, d = np.radians(ra_deg), np.radians(dec_deg)
    return np.stack([np.cos(d) * np.cos(a), np.cos(d) * np.sin(a), np.sin(d)], axis=-1)


def radec(v):
    """RA in [0, 360) and Dec (deg) of direction vectors (…, 3)."""
    v = np.asarray(v, float)
    return (np.degrees(np.arctan2(v[..., 1], v[..., 0])) % 360.0,
            np.degrees(np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1]))))


def east_north(v):
    """Unit vectors towards increasing RA (east) and Dec (north) at the direction v (not a pole)."""
    ra, dec = (np.radians(x) for x in radec(v))
    return (np.array([-math.sin(ra), math.cos(ra), 0.0]),
            np.array([-math.sin(dec) * math.cos(ra), -math.sin(dec) * math.sin(ra), math.cos(dec)]))


def angle(a, b):
    """Angle (rad) between unit vectors (…, 3)."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(np.asarray(a) * b, axis=-1))


def tan_wcs(center, cd_rad, crpix0):
    """astropy's TAN WCS about the direction ``center``: (ξ east, η north) = cd·(pixel − crpix0),
    radians; ``crpix0`` in pixels of origin 0 (FITS CRPIX = crpix0 + 1)."""
    from astropy.wcs import WCS

    w = WCS(naxis=2)
    w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    w.wcs.crval = list(radec(center))
    w.wcs.crpix = list(np.asarray(crpix0, float) + 1.0)
    w.wcs.cd = np.degrees(cd_rad)
    w.wcs.set()
    return w


def err_arcsec(result: dict, truth: dict) -> tuple[float, float]:
    """(ΔΦ, ΔΛ·cos Φ) in arcsec of a result against the simulator's truth.json (longitude
    difference wrapped to ±180°)."""
    dlat = (result["astronomical_latitude_deg"] - truth["astronomical_latitude_deg"]) * 3600
    dlon = ((result["astronomical_longitude_deg"] - truth["astronomical_longitude_deg"] + 180) % 360 - 180) * 3600
    return dlat, dlon * math.cos(math.radians(truth["astronomical_latitude_deg"]))
