"""``dzc extract FRAME``: star extraction of one frame (summary table or CSV)."""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path


from ..errors import DzcError, FrameError

_COLUMNS = ["x_px", "y_px", "sigma_x_px", "sigma_y_px", "flux", "peak", "fwhm_px", "snr", "npix", "flags"]


def register(sub) -> None:
    p = sub.add_parser("extract", help="detect and centroid the stars of a frame",
                       description="Star extraction: background, matched-filter detection, deblending, "
                       "Gaussian maximum-likelihood centroids. Prints a summary, or writes all stars as CSV "
                       "(pixel origin 0: the centre of the first pixel is (0, 0); x = column, y = row).")
    p.add_argument("frame", metavar="FRAME", help="FITS frame")
    p.add_argument("--csv", metavar="OUT", help="write the star list as CSV ('-' = standard output)")
    p.add_argument("--threshold", type=float, default=5.0,
                   help="detection threshold in sigma of the matched-filtered frame (default 5)")
    p.add_argument("--fwhm", type=float, help="FWHM of the stars in px (default: measured)")
    p.add_argument("--gain", type=float, help="gain in e-/ADU (default: header GAIN/EGAIN, else estimated)")
    p.add_argument("--saturation", type=float, help="saturation level in ADU (default: header SATURATE, else from the data)")
    p.add_argument("--max-stars", type=int, help="keep the brightest N stars")
    p.add_argument("--keep-suspect", action="store_true", help="keep hot-pixel / cosmic-ray suspects (flagged)")
    p.set_defaults(func=run)


def _read(path):
    """Pixels (via dzc.frames) and the header values extract can use."""
    from ..frames import read_frame_data

    data = read_frame_data(path)
    return data, _header_values(path)


def _header_values(path) -> dict:
    """``gain`` (GAIN, else EGAIN) and ``saturation`` (SATURATE) from the header of the frame's
    image (its first 2-D HDU), where they are positive numbers; none from an unreadable header."""
    from astropy.io import fits

    hdr_vals = {}
    try:
        with fits.open(path, memmap=False, lazy_load_hdus=True) as hdul:
            for hdu in hdul:
                if hdu.header.get("NAXIS", 0) == 2:
                    h = hdu.header
                    break
            else:
                h = hdul[0].header
            for key in ("GAIN", "EGAIN"):
                v = h.get(key)
                if isinstance(v, (int, float)) and v > 0 and "gain" not in hdr_vals:
                    hdr_vals["gain"] = float(v)
            v = h.get("SATURATE")
            if isinstance(v, (int, float)) and v > 0:
                hdr_vals["saturation"] = float(v)
    except (OSError, ValueError, TypeError):
        pass
    return hdr_vals


def _write_csv(stars, out, path_label, info: dict) -> None:
    lines = ["# pixel origin 0: centre of the first pixel; x = column (NAXIS1), y = row (NAXIS2)",
             f"# frame: {path_label}",
             "# " + ", ".join(f"{k} = {v}" for k, v in info.items()),
             "# flags: 1 saturated, 2 edge, 4 blended, 8 suspect (hot pixel / cosmic ray)",
             ",".join(_COLUMNS)]
    for s in stars:
        lines.append(f"{s['x_px']:.5f},{s['y_px']:.5f},{s['sigma_x_px']:.5f},{s['sigma_y_px']:.5f},"
                     f"{s['flux']:.6g},{s['peak']:.6g},{s['fwhm_px']:.4f},{s['snr']:.5g},{s['npix']},{s['flags']}")
    text = "\n".join(lines) + "\n"
    if out == "-":
        sys.stdout.write(text)
        return
    out = Path(out)
    folder = out.parent if str(out.parent) else Path(".")
    if not folder.is_dir():
        raise DzcError("--csv: the folder does not exist", folder)
    from .._io import atomic_write_text

    atomic_write_text(out, text)


def run(args) -> int:
    import numpy as np

    from ..extract import FLAG_BLENDED, FLAG_EDGE, FLAG_SATURATED, FLAG_SUSPECT, extract

    from .._io import check_output

    path = args.frame
    check_output(args.csv, option="--csv", inputs=[path], create=False)
    data, hdr = _read(path)
    gain = args.gain if args.gain is not None else hdr.get("gain")
    sat = args.saturation if args.saturation is not None else hdr.get("saturation")
    t0 = time.perf_counter()
    try:
        stars, xinfo = extract(data, gain_e_per_adu=gain, saturation_adu=sat, threshold_sigma=args.threshold,
                               fwhm_px=args.fwhm, max_stars=args.max_stars, keep_suspect=args.keep_suspect,
                               return_info=True)
    except FrameError as exc:
        raise FrameError(exc.message, path) from None
    dt = time.perf_counter() - t0
    noise = xinfo.noise_adu
    clean = stars[stars["flags"] == 0]
    fwhm = float(np.median(clean["fwhm_px"])) if clean.size else (float(np.median(stars["fwhm_px"])) if stars.size else math.nan)
    info = {"stars": int(stars.size), "median_fwhm_px": round(fwhm, 3), "noise_adu": round(float(noise), 3),
            "gain_e_per_adu": (gain if gain is not None else
                               (f"{xinfo.gain_e_per_adu:.3g} (estimated)" if xinfo.gain_e_per_adu else "none")),
            "saturation_adu": xinfo.saturation_adu}
    if args.csv:
        _write_csv(stars, args.csv, path, info)
        if args.csv == "-":
            return 0
    H, W = data.shape
    n = lambda bit: int(np.count_nonzero(stars["flags"] & bit))  # noqa: E731
    rows = [
        ("frame", f"{path} ({W} x {H}, {data.dtype})"),
        ("stars", f"{stars.size}  (saturated {n(FLAG_SATURATED)}, edge {n(FLAG_EDGE)}, blended {n(FLAG_BLENDED)}"
                  + (f", suspect {n(FLAG_SUSPECT)}" if args.keep_suspect else "") + ")"),
        ("median FWHM", f"{fwhm:.3f} px"),
        ("noise", f"{noise:.3f} ADU per pixel"),
        ("median sigma x, y", (f"{np.median(clean['sigma_x_px']):.4f}, {np.median(clean['sigma_y_px']):.4f} px"
                               if clean.size else "-")),
        ("brightest flux", f"{stars['flux'][0]:.6g} ADU" if stars.size else "-"),
        ("time", f"{dt:.3f} s"),
    ]
    if args.csv:
        rows.append(("written", f"{args.csv} (pixel origin 0)"))
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    return 0
