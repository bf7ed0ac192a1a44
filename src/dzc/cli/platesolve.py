"""``dzc platesolve``: star identification and plate solution of any frame from a pointing hint
(or none: blind identification).

No site is needed: the catalogue stars (ICRS, at the frame's epoch by linear space motion) are
identified around the hint (``--ra``, ``--dec``) with :func:`dzc.identify.identify` and the plate
solution is :func:`dzc.plate.fit_plate`.  The reported centre is the ICRS astrometric direction
of the pixel at the frame centre ``((nx − 1)/2, (ny − 1)/2)`` (origin 0; FITS pixel
``((nx + 1)/2, (ny + 1)/2)``), the WCS convention.  The library entry point is
:func:`platesolve`.
"""
from __future__ import annotations

import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import CatalogError, DzcError, FrameError, SolveError
from ..geometry import pixel_angle_rad

log = logging.getLogger("dzc.platesolve")

#: epoch used when the header has no DATE-OBS: the Gaia DR3 reference epoch (positions as catalogued)
DEFAULT_EPOCH_JYEAR = 2016.0
#: plate-model choices; ``auto`` = affine + radial with ≥ 20 matched stars, else affine
PLATE_MODELS = ("auto", "similarity", "affine", "affine+radial")
#: floor of a star's positional σ in the weights, in pixels (PSF/centroid systematics)
SIGMA_FLOOR_PX = 0.05


def register(sub) -> None:
    p = sub.add_parser(
        "platesolve", help="identify the stars of any frame from an approximate pointing; plate solution and WCS",
        description="Star identification and plate solution of one FITS frame from an approximate pointing "
        "(no site needed). Prints the ICRS direction of the frame centre (pixel ((nx-1)/2, (ny-1)/2), origin 0), "
        "scale, rotation (position angle of the image +y axis, north through east) and parity "
        "(+1 = not mirrored); --write-wcs writes the frame with a standard TAN / TAN-SIP WCS.")
    p.add_argument("frame", metavar="FRAME", help="FITS frame")
    p.add_argument("--ra", type=float, metavar="DEG", help="approximate RA of the frame centre (deg, ICRS); "
                   "without --ra/--dec the frame is identified blindly (whole-sky index, built once and cached)")
    p.add_argument("--dec", type=float, metavar="DEG", help="approximate Dec of the frame centre (deg)")
    p.add_argument("--fov-deg", type=float, metavar="D",
                   help="field of view across the long side (deg); default from FOCALLEN and XPIXSZ")
    p.add_argument("--max-offset-deg", type=float, metavar="D",
                   help="how far the true centre may be from --ra/--dec (default max(2, half the field))")
    p.add_argument("--catalog", metavar="PATH", help="catalogue store (default: the embedded dzc store)")
    p.add_argument("--plate-model", choices=PLATE_MODELS, default="auto",
                   help="plate model (default auto: affine+radial with >= 20 stars, else affine)")
    p.add_argument("--epoch-jyear", type=float, metavar="YEAR",
                   help="epoch of the catalogue positions (Julian year); default from DATE-OBS (+EXPTIME/2)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--write-wcs", metavar="OUT.fits", help="write the frame with the solved WCS to this file")
    p.set_defaults(func=run)


# --------------------------------------------------------------------------- library

def _read_header(path: Path):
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
    from .. import __version__
    from ..catalog import Catalog, position_at_epoch, sigma_pos_mas_at
    from ..extract import FLAG_SATURATED, extract
    from ..frames import read_frame_data
    from ..identify import identify
    from ..geometry import ARCSEC_PER_RAD, angle_between_rad, dir_to_radec, radec_to_dir
    from ..plate import fit_plate

    t0 = time.perf_counter()
    path = Path(path)
    if (ra_deg is None) != (dec_deg is None):
        raise SolveError("give both --ra and --dec, or neither (blind identification)")
    for name, v, lo, hi in (("--ra", ra_deg, -360.0, 360.0), ("--dec", dec_deg, -90.0, 90.0)):
        if v is not None and not (math.isfinite(v) and lo <= v <= hi):
            raise SolveError(f"{name} {v} is outside [{lo:g}, {hi:g}] degrees")
    if plate_model not in PLATE_MODELS:
        raise SolveError(f"unknown plate model {plate_model!r} (choose from {', '.join(PLATE_MODELS)})")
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
    t1 = time.perf_counter()
    stars = extract(data)
    t2 = time.perf_counter()
    if len(stars) < 4:
        raise SolveError(f"only {len(stars)} stars detected (need at least 4): no stars, or clouds?", path)
    cat = catalog if isinstance(catalog, Catalog) else Catalog.open(catalog)
    blind = None
    if ra_deg is None:
        from ..blind import blind_identify

        br = blind_identify(np.column_stack([stars["x_px"], stars["y_px"]]), stars["flux"], scale_rad_per_px=scale,
                            center_px=np.array([(nx - 1) / 2.0, (ny - 1) / 2.0]), shape=data.shape, catalog=cat,
                            epoch_jyear=epoch_jyear)
        if not br.ok:
            raise SolveError(f"blind identification failed: {br.reason}", path)
        ra_deg, dec_deg, blind = br.ra_deg, br.dec_deg, br.summary()
        max_offset_deg = min(max_offset_deg, 1.0)   # the blind centre is good to arcseconds
    half_diag_deg = math.degrees(math.atan(scale * 0.5 * math.hypot(nx, ny)))
    radius = min(max_offset_deg + 1.1 * half_diag_deg, 89.0)
    refs = cat.query_cone(ra_deg % 360.0, dec_deg, radius)
    if len(refs) < 4:
        raise CatalogError(f"only {len(refs)} catalogue stars within {radius:.2f}° of RA {ra_deg:g}, Dec {dec_deg:g}")
    ra_e, dec_e = position_at_epoch(refs, epoch_jyear)
    dirs = radec_to_dir(ra_e, dec_e)
    xy = np.column_stack([stars["x_px"], stars["y_px"]])
    center_px = np.array([(nx - 1) / 2.0, (ny - 1) / 2.0])
    hint = radec_to_dir(ra_deg, dec_deg)
    t3 = time.perf_counter()
    ident = identify(xy, stars["flux"], dirs, refs["mag"], center_dir=hint, scale_rad_per_px=scale,
                     center_px=center_px, max_offset_rad=math.radians(max_offset_deg), shape=data.shape)
    t4 = time.perf_counter()
    if not ident.ok:
        raise SolveError(f"star identification failed: {ident.reason}", path)
    ii, jj = ident.img_idx, ident.ref_idx
    model = plate_model if plate_model != "auto" else ("affine+radial" if ident.n_matched >= 20 else "affine")
    s = stars[ii]
    scale_arcsec = scale * ARCSEC_PER_RAD
    sig_px = np.hypot(s["sigma_x_px"], s["sigma_y_px"]) / math.sqrt(2.0)
    sig = np.sqrt(((sig_px ** 2 + SIGMA_FLOOR_PX ** 2) * scale_arcsec ** 2)
                  + (sigma_pos_mas_at(refs[jj], epoch_jyear) / 1000.0) ** 2)
    sig = np.where(s["flags"] & FLAG_SATURATED, 3.0 * sig, sig)
    plate = fit_plate(xy[ii], dirs[jj], weights=1.0 / sig ** 2, model=model, center_px=center_px,
                      shape=data.shape, tangent=ident.transform.center_dir)
    t5 = time.perf_counter()
    cdir = plate.pixel_to_dir(center_px[None, :])[0]
    cra, cdec = dir_to_radec(cdir)
    csig = plate.pixel_to_standard_cov(center_px[None, :])[0]
    offset = math.degrees(float(angle_between_rad(cdir, hint)))
    if offset > max_offset_deg:
        raise SolveError(f"the solved centre is {offset:.2f}° from the hint, beyond --max-offset-deg {max_offset_deg:g}", path)
    result = {
        "software_version": __version__,
        "file": str(path),
        "pixel_origin": 0,
        "center_px": [float(center_px[0]), float(center_px[1])],
        "ra_deg": float(cra),
        "dec_deg": float(cdec),
        "sigma_ra_arcsec": float(math.sqrt(csig[0, 0]) * ARCSEC_PER_RAD),  # east, as arc
        "sigma_dec_arcsec": float(math.sqrt(csig[1, 1]) * ARCSEC_PER_RAD),
        "scale_arcsec_per_px": plate.scale_arcsec_per_px,
        "rotation_deg": plate.rotation_deg,
        "parity": plate.parity,
        "fov_deg": [float(math.degrees(2 * math.atan(plate.scale_arcsec_per_px / ARCSEC_PER_RAD * nx / 2))),
                    float(math.degrees(2 * math.atan(plate.scale_arcsec_per_px / ARCSEC_PER_RAD * ny / 2)))],
        "plate_model": model,
        "radial_k1_px2": plate.radial_k1_px2,
        "stars_detected": int(len(stars)),
        "stars_matched": int(ident.n_matched),
        "stars_fitted": plate.n_inliers,
        "rms_arcsec": plate.rms_arcsec,
        "rms_px": plate.rms_arcsec / plate.scale_arcsec_per_px,
        "identification": ident.summary(),
        "blind": blind,                       # the blind identification (no --ra/--dec), else null
        "offset_from_hint_deg": offset,
        "hint": {"ra_deg": float(ra_deg), "dec_deg": float(dec_deg), "max_offset_deg": float(max_offset_deg),
                 "scale_source": scale_src, "scale_arcsec_per_px": scale_arcsec},
        "epoch_jyear": float(epoch_jyear),
        "epoch_source": epoch_src,
        "catalog": {"name": getattr(cat, "name", "?"), "path": str(getattr(cat, "path", "")),
                    "stars_in_window": int(len(refs))},
        "warnings": warnings,
        "timing_s": {"read": t1 - t0, "extract": t2 - t1, "catalog": t3 - t2, "identify": t4 - t3,
                     "plate": t5 - t4, "total": time.perf_counter() - t0},
    }
    return result, plate, header, data


_WCS_KEYS_PREFIXES = ("CTYPE", "CRPIX", "CRVAL", "CDELT", "CUNIT", "CD1_", "CD2_", "PC1_", "PC2_", "CROTA",
                      "A_", "B_", "AP_", "BP_", "LONPOLE", "LATPOLE", "RADESYS", "EQUINOX", "WCSAXES",
                      "MJDREF", "DATEREF", "PV1_", "PV2_")


def write_wcs_frame(out, data, header, plate) -> Path:
    """Write ``data`` with ``header`` plus the solved WCS to ``out`` atomically (TAN / TAN-SIP)."""
    from astropy.io import fits

    out = Path(out)
    _check_output(out)
    hdr = fits.Header()
    for card in header.cards:
        k = card.keyword
        if not k or k in ("SIMPLE", "BITPIX", "NAXIS", "NAXIS1", "NAXIS2", "EXTEND", "BZERO", "BSCALE", "XTENSION",
                          "PCOUNT", "GCOUNT", "BLANK") or k.startswith(_WCS_KEYS_PREFIXES) or k.startswith("Z"):
            continue
        hdr.append(card)
    w = plate.to_wcs(data.shape)
    hdr.update(w.to_header(relax=True))
    hdr["DZCPLATE"] = (plate.model, "dzc platesolve plate model")
    hdr["DZCRMS"] = (round(plate.rms_arcsec, 4), "[arcsec] plate residual rms per coordinate")
    hdr["DZCNSTAR"] = (plate.n_inliers, "stars in the plate solution")
    from .._io import atomic_path

    try:
        with atomic_path(out, replace_fits=True) as tmp:
            fits.PrimaryHDU(data=np.asarray(data), header=hdr).writeto(tmp, overwrite=True)
    except OSError as exc:
        raise DzcError(f"cannot write the WCS frame ({exc.strerror or exc})", out) from None
    return out


# --------------------------------------------------------------------------- CLI

def _check_output(out, frame=None, catalog=None) -> None:
    """--write-wcs is a FITS file (the frame with its WCS): not the input, not in the input's
    folder (it would be read as a frame of that session), and an existing FITS file there is
    replaced only if ``dzc platesolve`` wrote it (DZCPLATE in its header)."""
    from .._io import check_output, is_fits_file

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


def run(args) -> int:
    if args.write_wcs:  # fail before the work, not after it
        _check_output(args.write_wcs, args.frame, args.catalog)
    result, plate, header, data = platesolve(
        args.frame, args.ra, args.dec, fov_deg=args.fov_deg, max_offset_deg=args.max_offset_deg,
        catalog=args.catalog, plate_model=args.plate_model, epoch_jyear=args.epoch_jyear)
    for w in result["warnings"]:
        log.warning("warning: %s", w)
    if args.write_wcs:
        write_wcs_frame(args.write_wcs, data, header, plate)
        result["wcs_file"] = str(args.write_wcs)
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
        return 0
    idn = result["identification"]
    rows = [
        ("frame", result["file"]),
        ("centre RA, Dec (ICRS)", f"{result['ra_deg']:.6f}  {result['dec_deg']:+.6f} deg  "
                                   f"(pixel {result['center_px'][0]:g}, {result['center_px'][1]:g}, origin 0)"),
        ("scale", f"{result['scale_arcsec_per_px']:.4f} arcsec/px"),
        ("rotation", f"{result['rotation_deg']:.3f} deg (position angle of image +y)"),
        ("parity", f"{result['parity']:+d} ({'not mirrored' if result['parity'] > 0 else 'mirrored'})"),
        ("plate model", result["plate_model"]),
        ("stars", f"{result['stars_detected']} detected, {result['stars_matched']} matched, {result['stars_fitted']} fitted"),
        ("rms", f"{result['rms_arcsec']:.3f} arcsec ({result['rms_px']:.3f} px)"),
        ("false-match probability", f"10^{idn['log10_false_match_probability']:.0f}"),
        ("offset from hint", f"{result['offset_from_hint_deg']:.3f} deg"),
        ("epoch", f"J{result['epoch_jyear']:.4f} ({result['epoch_source']})"),
    ]
    if args.write_wcs:
        rows.append(("WCS written to", str(args.write_wcs)))
    w = max(len(a) for a, _ in rows)
    for a, b in rows:
        print(f"{a:<{w}}  {b}")
    return 0
