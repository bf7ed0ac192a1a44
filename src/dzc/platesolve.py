"""Star identification and plate solution of any frame from a pointing hint (or none: blind
identification): the library of ``dzc platesolve``.

No site is needed: the catalogue stars (ICRS, at the frame's epoch by linear space motion) are
identified around the hint with :func:`dzc.identify.identify` and the plate solution is
:func:`dzc.plate.fit_plate`, the stars weighted by :func:`dzc.plate.star_sigma_arcsec` (the
same σ as the zenith solution's).  The reported centre is the ICRS astrometric direction of
the pixel at the frame centre ``((nx − 1)/2, (ny − 1)/2)`` (origin 0; FITS pixel
``((nx + 1)/2, (ny + 1)/2)``), the WCS convention.  The entry point is :func:`platesolve`;
:func:`write_wcs_frame` writes the frame with the solved WCS.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CatalogError, DzcError, FrameError, SolveError
from .geometry import ARCSEC_PER_RAD, angle_between_rad, dir_to_radec, pixel_angle_rad, radec_to_dir

__all__ = ["DEFAULT_EPOCH_JYEAR", "PLATE_MODELS", "platesolve", "frame_epoch_jyear", "plate_scale_rad_per_px",
           "write_wcs_frame", "check_wcs_output"]

#: epoch used when the header has no DATE-OBS: the Gaia DR3 reference epoch (positions as catalogued)
DEFAULT_EPOCH_JYEAR = 2016.0
#: plate-model choices; ``auto`` = affine + radial with ≥ 20 matched stars, else affine
PLATE_MODELS = ("auto", "similarity", "affine", "affine+radial")


# --------------------------------------------------------------------------- the frame's header

def _read_header(path: Path):
    """The header of the frame's image HDU (the primary, else the first extension with data)."""
    from astropy.io import fits

    try:
        with fits.open(path, memmap=False, lazy_load_hdus=True) as hdul:
            for hdu in hdul:
                if hdu.header.get("NAXIS", 0) > 0 or hdu.header.get("ZNAXIS", 0) > 0:
                    return hdu.header.copy()
    except (OSError, ValueError, TypeError) as exc:
        raise FrameError(f"not a readable FITS file ({' '.join(str(exc).split())[:120]})", path) from None
    raise FrameError("no image: neither the primary HDU nor an image extension holds data", path)


def _header_float(header, key, path):
    """A positive number from the header, None when the keyword is absent (FrameError if not a number)."""
    if key not in header:
        return None
    try:
        v = float(header[key])
    except (TypeError, ValueError):
        raise FrameError(f"header keyword {key} = {header[key]!r} is not a number", path) from None
    if not math.isfinite(v) or v <= 0:
        raise FrameError(f"header keyword {key} = {v!r} must be a positive number", path)
    return v


def frame_epoch_jyear(header, path, warnings: list) -> tuple[float, str]:
    """Julian epoch (TDB) of the frame's mid-exposure: DATE-AVG, else DATE-OBS + EXPTIME/2, else
    :data:`DEFAULT_EPOCH_JYEAR` (with a warning appended to ``warnings``)."""
    from astropy.time import Time

    for key in ("DATE-AVG", "DATE-OBS"):
        if key in header:
            try:
                t = Time(str(header[key]).strip(), format="isot", scale="utc")
            except ValueError:
                try:
                    t = Time(str(header[key]).strip(), scale="utc")
                except ValueError:
                    raise FrameError(f"header keyword {key} = {header[key]!r} is not an ISO 8601 time", path) from None
            if key == "DATE-OBS" and "EXPTIME" in header:
                exp = _header_float(header, "EXPTIME", path) if header["EXPTIME"] != 0 else 0.0
                from astropy import units as u

                t = t + (exp or 0.0) / 2.0 * u.s
            return float(t.tdb.jyear), key
    warnings.append(f"no DATE-OBS in the header: catalogue positions at J{DEFAULT_EPOCH_JYEAR:.1f} "
                    "(give --epoch-jyear for proper motions to the frame's epoch)")
    return DEFAULT_EPOCH_JYEAR, "default"


def plate_scale_rad_per_px(header, shape, path, fov_deg=None) -> tuple[float, str]:
    """Approximate plate scale (rad/px) from ``fov_deg`` (across the long side) or FOCALLEN/XPIXSZ."""
    ny, nx = shape
    if fov_deg is not None:
        if not (math.isfinite(fov_deg) and 0 < fov_deg < 170):
            raise SolveError(f"--fov-deg must be between 0 and 170 degrees, got {fov_deg}")
        return 2.0 * math.tan(math.radians(fov_deg) / 2.0) / max(nx, ny), "--fov-deg"
    focal = _header_float(header, "FOCALLEN", path)
    pix = _header_float(header, "XPIXSZ", path)
    if focal is None or pix is None:
        missing = " and ".join(k for k, v in (("FOCALLEN", focal), ("XPIXSZ", pix)) if v is None)
        raise FrameError(f"no {missing} in the header: give the field of view with --fov-deg", path)
    return pixel_angle_rad(pix, focal), "FOCALLEN/XPIXSZ"


# --------------------------------------------------------------------------- steps of platesolve

@dataclass
class _Frame:
    """One frame to solve and what its header and the options say about it."""

    path: Path
    data: np.ndarray            # pixels [y, x]
    header: object              # astropy.io.fits.Header of the image HDU
    scale_rad_per_px: float     # the approximate scale (--fov-deg or FOCALLEN/XPIXSZ)
    scale_source: str
    max_offset_deg: float       # search radius about the hint (the blind case narrows it to 1°)
    epoch_jyear: float          # epoch of the catalogue positions
    epoch_source: str
    warnings: list[str] = field(default_factory=list)

    @property
    def center_px(self) -> np.ndarray:
        """The frame centre ((nx − 1)/2, (ny − 1)/2), origin 0."""
        ny, nx = self.data.shape
        return np.array([(nx - 1) / 2.0, (ny - 1) / 2.0])


@dataclass
class _Window:
    """Where the stars are looked for: the hint, the search radius and the catalogue stars."""

    hint_ra_deg: float
    hint_dec_deg: float
    max_offset_deg: float
    blind: dict | None          # the blind identification's summary (no hint given), else None
    refs: np.ndarray            # the catalogue stars of the search cone
    ref_dirs: np.ndarray        # their ICRS directions at the frame's epoch


def _check_arguments(ra_deg, dec_deg, plate_model: str) -> None:
    """The hint is both coordinates or neither, each within range; the plate model is known."""
    if (ra_deg is None) != (dec_deg is None):
        raise SolveError("give both --ra and --dec, or neither (blind identification)")
    for name, v, lo, hi in (("--ra", ra_deg, -360.0, 360.0), ("--dec", dec_deg, -90.0, 90.0)):
        if v is not None and not (math.isfinite(v) and lo <= v <= hi):
            raise SolveError(f"{name} {v} is outside [{lo:g}, {hi:g}] degrees")
    if plate_model not in PLATE_MODELS:
        raise SolveError(f"unknown plate model {plate_model!r} (choose from {', '.join(PLATE_MODELS)})")


def _open_frame(path: Path, data, fov_deg, max_offset_deg, epoch_jyear) -> _Frame:
    """Read the frame (unless ``data`` is given) and its header; the approximate scale, the
    search radius about the hint (default max(2°, half the field)) and the epoch."""
    from .frames import read_frame_data

    if data is None:
        data = read_frame_data(path)
    header = _read_header(path)
    ny, nx = data.shape
    warnings: list[str] = []
    scale, scale_src = plate_scale_rad_per_px(header, data.shape, path, fov_deg)
    fov_long_deg = math.degrees(2 * math.atan(scale * max(nx, ny) / 2))
    if max_offset_deg is None:
        max_offset_deg = max(2.0, 0.5 * fov_long_deg)
    if not (math.isfinite(max_offset_deg) and 0 <= max_offset_deg <= 60):
        raise SolveError(f"--max-offset-deg must be between 0 and 60 degrees, got {max_offset_deg}")
    if epoch_jyear is None:
        epoch_jyear, epoch_src = frame_epoch_jyear(header, path, warnings)
    else:
        epoch_src = "--epoch-jyear"
    return _Frame(path, data, header, scale, scale_src, max_offset_deg, epoch_jyear, epoch_src, warnings)


def _blind_hint(frame: _Frame, stars, cat) -> tuple[float, float, dict]:
    """The frame centre found without a hint (dzc.blind): RA, Dec (deg) and the summary."""
    from .blind import blind_identify

    br = blind_identify(np.column_stack([stars["x_px"], stars["y_px"]]), stars["flux"],
                        scale_rad_per_px=frame.scale_rad_per_px, center_px=frame.center_px, shape=frame.data.shape,
                        catalog=cat, epoch_jyear=frame.epoch_jyear)
    if not br.ok:
        raise SolveError(f"blind identification failed: {br.reason}", frame.path)
    return br.ra_deg, br.dec_deg, br.summary()


def _catalog_window(cat, ra_deg: float, dec_deg: float, max_offset_deg: float, frame: _Frame):
    """The catalogue stars within the search radius plus the half diagonal of the field about
    the hint, and their directions at the frame's epoch."""
    from .catalog import position_at_epoch

    ny, nx = frame.data.shape
    half_diag_deg = math.degrees(math.atan(frame.scale_rad_per_px * 0.5 * math.hypot(nx, ny)))
    radius = min(max_offset_deg + 1.1 * half_diag_deg, 89.0)
    refs = cat.query_cone(ra_deg % 360.0, dec_deg, radius)
    if len(refs) < 4:
        raise CatalogError(f"only {len(refs)} catalogue stars within {radius:.2f}° of RA {ra_deg:g}, Dec {dec_deg:g}")
    ra_e, dec_e = position_at_epoch(refs, frame.epoch_jyear)
    return refs, radec_to_dir(ra_e, dec_e)


def _identify_stars(frame: _Frame, stars, window: _Window):
    """Local identification (dzc.identify) of the image stars among ``window.ref_dirs``:
    the :class:`~dzc.identify.Identification` (SolveError when it fails)."""
    from .identify import identify

    xy = np.column_stack([stars["x_px"], stars["y_px"]])
    hint = radec_to_dir(window.hint_ra_deg, window.hint_dec_deg)
    ident = identify(xy, stars["flux"], window.ref_dirs, window.refs["mag"], center_dir=hint,
                     scale_rad_per_px=frame.scale_rad_per_px, center_px=frame.center_px,
                     max_offset_rad=math.radians(window.max_offset_deg), shape=frame.data.shape)
    if not ident.ok:
        raise SolveError(f"star identification failed: {ident.reason}", frame.path)
    return ident


def _fit_matched(frame: _Frame, stars, window: _Window, ident, plate_model: str):
    """The plate solution of the matched stars, weighted by 1/σ² (:func:`dzc.plate.star_sigma_arcsec`
    at the approximate scale); ``auto`` is affine+radial with ≥ 20 matches, else affine.
    Returns the model name and the :class:`~dzc.plate.PlateSolution`."""
    from .catalog import sigma_pos_mas_at
    from .plate import fit_plate, star_sigma_arcsec

    ii, jj = ident.img_idx, ident.ref_idx
    model = plate_model if plate_model != "auto" else ("affine+radial" if ident.n_matched >= 20 else "affine")
    xy = np.column_stack([stars["x_px"], stars["y_px"]])
    sig = star_sigma_arcsec(stars[ii], frame.scale_rad_per_px * ARCSEC_PER_RAD,
                            sigma_pos_mas_at(window.refs[jj], frame.epoch_jyear) / 1000.0)
    plate = fit_plate(xy[ii], window.ref_dirs[jj], weights=1.0 / sig ** 2, model=model, center_px=frame.center_px,
                      shape=frame.data.shape, tangent=ident.transform.center_dir)
    return model, plate


def _centre(frame: _Frame, window: _Window, plate) -> dict:
    """The solved centre's direction, its σ and its offset from the hint (refused beyond the
    search radius): the result's centre entries."""
    center_px = frame.center_px
    cdir = plate.pixel_to_dir(center_px[None, :])[0]
    cra, cdec = dir_to_radec(cdir)
    csig = plate.pixel_to_standard_cov(center_px[None, :])[0]
    offset = math.degrees(float(angle_between_rad(cdir, radec_to_dir(window.hint_ra_deg, window.hint_dec_deg))))
    if offset > window.max_offset_deg:
        raise SolveError(f"the solved centre is {offset:.2f}° from the hint, beyond --max-offset-deg "
                         f"{window.max_offset_deg:g}", frame.path)
    return {"ra_deg": float(cra), "dec_deg": float(cdec),
            "sigma_ra_arcsec": float(math.sqrt(csig[0, 0]) * ARCSEC_PER_RAD),  # east, as arc
            "sigma_dec_arcsec": float(math.sqrt(csig[1, 1]) * ARCSEC_PER_RAD),
            "offset_from_hint_deg": offset}


def _result(frame: _Frame, n_stars: int, window: _Window, ident, model: str, plate, centre: dict, cat,
            timing: dict) -> dict:
    """The JSON-ready result of :func:`platesolve` (the keys of ``dzc platesolve --json``)."""
    from . import __version__

    ny, nx = frame.data.shape
    center_px = frame.center_px
    return {
        "software_version": __version__,
        "file": str(frame.path),
        "pixel_origin": 0,
        "center_px": [float(center_px[0]), float(center_px[1])],
        "ra_deg": centre["ra_deg"],
        "dec_deg": centre["dec_deg"],
        "sigma_ra_arcsec": centre["sigma_ra_arcsec"],
        "sigma_dec_arcsec": centre["sigma_dec_arcsec"],
        "scale_arcsec_per_px": plate.scale_arcsec_per_px,
        "rotation_deg": plate.rotation_deg,
        "parity": plate.parity,
        "fov_deg": [float(math.degrees(2 * math.atan(plate.scale_arcsec_per_px / ARCSEC_PER_RAD * nx / 2))),
                    float(math.degrees(2 * math.atan(plate.scale_arcsec_per_px / ARCSEC_PER_RAD * ny / 2)))],
        "plate_model": model,
        "radial_k1_px2": plate.radial_k1_px2,
        "stars_detected": int(n_stars),
        "stars_matched": int(ident.n_matched),
        "stars_fitted": plate.n_inliers,
        "rms_arcsec": plate.rms_arcsec,
        "rms_px": plate.rms_arcsec / plate.scale_arcsec_per_px,
        "identification": ident.summary(),
        "blind": window.blind,                       # the blind identification (no --ra/--dec), else null
        "offset_from_hint_deg": centre["offset_from_hint_deg"],
        "hint": {"ra_deg": float(window.hint_ra_deg), "dec_deg": float(window.hint_dec_deg),
                 "max_offset_deg": float(window.max_offset_deg), "scale_source": frame.scale_source,
                 "scale_arcsec_per_px": frame.scale_rad_per_px * ARCSEC_PER_RAD},
        "epoch_jyear": float(frame.epoch_jyear),
        "epoch_source": frame.epoch_source,
        "catalog": {"name": getattr(cat, "name", "?"), "path": str(getattr(cat, "path", "")),
                    "stars_in_window": int(len(window.refs))},
        "warnings": frame.warnings,
        "timing_s": timing,
    }


# --------------------------------------------------------------------------- entry point

def platesolve(path, ra_deg: float | None, dec_deg: float | None, *, fov_deg=None, max_offset_deg=None, catalog=None,
               plate_model: str = "auto", epoch_jyear=None, data=None):
    """Identify and plate-solve one frame from an approximate pointing (``ra_deg``, ``dec_deg``),
    or without one (both None: blind identification against the whole-sky index, dzc.blind;
    the result then has a ``blind`` block).

    Returns ``(result, plate, header, data)``: ``result`` is the JSON-ready dict printed by
    ``dzc platesolve --json`` (keys ``ra_deg``, ``dec_deg``, ``scale_arcsec_per_px``,
    ``rotation_deg``, ``parity``, ``stars_matched``, ``rms_arcsec``, …), ``plate`` the
    :class:`~dzc.plate.PlateSolution`.  ``catalog`` is a path, an open
    :class:`~dzc.catalog.Catalog` or None (the default store).  Raises a
    :class:`~dzc.errors.DzcError` subclass with a one-line message.
    """
    from .catalog import Catalog
    from .extract import extract

    t0 = time.perf_counter()
    path = Path(path)
    _check_arguments(ra_deg, dec_deg, plate_model)
    frame = _open_frame(path, data, fov_deg, max_offset_deg, epoch_jyear)
    t1 = time.perf_counter()
    stars = extract(frame.data)
    t2 = time.perf_counter()
    if len(stars) < 4:
        raise SolveError(f"only {len(stars)} stars detected (need at least 4): no stars, or clouds?", path)
    cat = catalog if isinstance(catalog, Catalog) else Catalog.open(catalog)
    blind, max_offset_deg = None, frame.max_offset_deg
    if ra_deg is None:
        ra_deg, dec_deg, blind = _blind_hint(frame, stars, cat)
        max_offset_deg = min(max_offset_deg, 1.0)   # the blind centre is good to arcseconds
    refs, ref_dirs = _catalog_window(cat, ra_deg, dec_deg, max_offset_deg, frame)
    window = _Window(ra_deg, dec_deg, max_offset_deg, blind, refs, ref_dirs)
    t3 = time.perf_counter()
    ident = _identify_stars(frame, stars, window)
    t4 = time.perf_counter()
    model, plate = _fit_matched(frame, stars, window, ident, plate_model)
    t5 = time.perf_counter()
    centre = _centre(frame, window, plate)
    timing = {"read": t1 - t0, "extract": t2 - t1, "catalog": t3 - t2, "identify": t4 - t3, "plate": t5 - t4}
    result = _result(frame, len(stars), window, ident, model, plate, centre, cat, timing)
    timing["total"] = time.perf_counter() - t0
    return result, plate, frame.header, frame.data


# --------------------------------------------------------------------------- the WCS frame

_WCS_KEYS_PREFIXES = ("CTYPE", "CRPIX", "CRVAL", "CDELT", "CUNIT", "CD1_", "CD2_", "PC1_", "PC2_", "CROTA",
                      "A_", "B_", "AP_", "BP_", "LONPOLE", "LATPOLE", "RADESYS", "EQUINOX", "WCSAXES",
                      "MJDREF", "DATEREF", "PV1_", "PV2_")
#: structural keywords of the input header that the new primary HDU writes itself
_STRUCTURE_KEYS = ("SIMPLE", "BITPIX", "NAXIS", "NAXIS1", "NAXIS2", "EXTEND", "BZERO", "BSCALE", "XTENSION",
                   "PCOUNT", "GCOUNT", "BLANK")


def check_wcs_output(out, frame=None, catalog=None) -> Path:
    """``--write-wcs`` is a FITS file (the frame with its WCS): not the input, not in the input's
    folder (it would be read as a frame of that session), and an existing FITS file there is
    replaced only if ``dzc platesolve`` wrote it (DZCPLATE in its header)."""
    from ._io import check_output, is_fits_file

    inputs = ([frame, Path(frame).parent] if frame is not None else []) + ([catalog] if catalog else [])
    out = check_output(out, option="--write-wcs", inputs=inputs, fits=True, create=False)
    if is_fits_file(out):
        from astropy.io import fits

        try:
            written_by_us = "DZCPLATE" in fits.getheader(out)
        except (OSError, ValueError, TypeError):
            written_by_us = False
        if not written_by_us:
            raise DzcError("--write-wcs exists and was not written by dzc platesolve: dzc never replaces a frame", out)
    return out


def write_wcs_frame(out, data, header, plate) -> Path:
    """Write ``data`` with ``header`` plus the solved WCS to ``out`` atomically (TAN / TAN-SIP)."""
    from astropy.io import fits

    from ._io import atomic_path

    out = Path(out)
    check_wcs_output(out)
    hdr = fits.Header()
    for card in header.cards:
        k = card.keyword
        if not k or k in _STRUCTURE_KEYS or k.startswith(_WCS_KEYS_PREFIXES) or k.startswith("Z"):
            continue
        hdr.append(card)
    w = plate.to_wcs(data.shape)
    hdr.update(w.to_header(relax=True))
    hdr["DZCPLATE"] = (plate.model, "dzc platesolve plate model")
    hdr["DZCRMS"] = (round(plate.rms_arcsec, 4), "[arcsec] plate residual rms per coordinate")
    hdr["DZCNSTAR"] = (plate.n_inliers, "stars in the plate solution")
    try:
        with atomic_path(out, replace_fits=True) as tmp:
            fits.PrimaryHDU(data=np.asarray(data), header=hdr).writeto(tmp, overwrite=True)
    except OSError as exc:
        raise DzcError(f"cannot write the WCS frame ({exc.strerror or exc})", out) from None
    return out
