"""``dzc platesolve``: star identification and plate solution of any frame from a pointing hint
(or none: blind identification).

The command line of :mod:`dzc.platesolve` (the library: :func:`dzc.platesolve.platesolve`,
also importable from here): arguments, the printed table or JSON, the ``--write-wcs`` frame.
"""
from __future__ import annotations

import logging

from .._io import print_json

#: the library's names stay importable from here (``from dzc.cli.platesolve import platesolve``)
__all__ = ["register", "run", "summary_text", "platesolve", "frame_epoch_jyear", "plate_scale_rad_per_px",
           "write_wcs_frame", "DEFAULT_EPOCH_JYEAR", "PLATE_MODELS"]

log = logging.getLogger("dzc.platesolve")

#: the ``--plate-model`` choices (= dzc.platesolve.PLATE_MODELS; here so that ``dzc --help`` need not
#: import the library; tests/test_startup.py checks that the two agree)
PLATE_MODEL_CHOICES = ("auto", "similarity", "affine", "affine+radial")


def __getattr__(name):   # the library's names, imported when first used (PEP 562)
    if name in __all__ and name not in ("register", "run", "summary_text"):
        from .. import platesolve as _lib

        return getattr(_lib, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
    p.add_argument("--plate-model", choices=PLATE_MODEL_CHOICES, default="auto",
                   help="plate model (default auto: affine+radial with >= 20 stars, else affine)")
    p.add_argument("--epoch-jyear", type=float, metavar="YEAR",
                   help="epoch of the catalogue positions (Julian year); default from DATE-OBS (+EXPTIME/2)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--write-wcs", metavar="OUT.fits", help="write the frame with the solved WCS to this file")
    p.set_defaults(func=run)


def run(args) -> int:
    """Solve the frame; print the result (a table, or JSON with ``--json``); write ``--write-wcs``."""
    from ..platesolve import check_wcs_output, platesolve, write_wcs_frame

    if args.write_wcs:  # fail before the work, not after it
        check_wcs_output(args.write_wcs, args.frame, args.catalog)
    result, plate, header, data = platesolve(
        args.frame, args.ra, args.dec, fov_deg=args.fov_deg, max_offset_deg=args.max_offset_deg,
        catalog=args.catalog, plate_model=args.plate_model, epoch_jyear=args.epoch_jyear)
    for w in result["warnings"]:
        log.warning("warning: %s", w)
    if args.write_wcs:
        write_wcs_frame(args.write_wcs, data, header, plate)
        result["wcs_file"] = str(args.write_wcs)
    if args.json:
        print_json(result)
    else:
        print(summary_text(result))
    return 0


def summary_text(result: dict) -> str:
    """The printed table of a :func:`~dzc.platesolve.platesolve` result (one row a line)."""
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
    if result.get("wcs_file"):
        rows.append(("WCS written to", result["wcs_file"]))
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)
