"""``dzc calibrate``: sessions of one instrument → ``instrument.json`` (docs/calibration.md)."""
from __future__ import annotations

import logging
import math

from .._io import print_json
from ..errors import DzcError

log = logging.getLogger("dzc")


def register(sub) -> None:
    from .solve import add_solve_options

    p = sub.add_parser(
        "calibrate", help="instrument calibration from sessions: tiltmeter, camera model, encoder, axis pixel",
        description="Estimate from one or more sessions of one instrument what they determine: the tiltmeter's "
        "scales and axes angle (from sessions at different tilts), a camera model fixed to the sensor, the "
        "encoder's eccentricity and the axis pixel's stability; each with its sigma and the number of frames "
        "that carry it, and what could not be determined and why (docs/calibration.md). Apply it with "
        "'dzc solve --instrument FILE'.")
    p.add_argument("sessions", nargs="+", metavar="SESSION", help="session folders (each set-up in one is a session)")
    p.add_argument("--out", "-o", required=True, metavar="JSON", help="the instrument file to write")
    p.add_argument("--reference-deflection", metavar="XI,ETA",
                   help="the station's known deflection (arcsec): gives the constant latitude and longitude "
                   "biases (a clock offset shows as a longitude bias)")
    p.add_argument("--workers", type=int, help="processes for the per-frame work (default: 2 or the cores)")
    p.add_argument("--json", action="store_true", help="print the instrument file instead of the summary")
    add_solve_options(p)
    p.set_defaults(func=run)


def parse_deflection(text: str | None) -> tuple[float, float] | None:
    """``"XI,ETA"`` (arcsec) → (ξ, η); one-line DzcError otherwise."""
    if text is None:
        return None
    parts = text.replace(" ", "").split(",")
    try:
        xi, eta = (float(v) for v in parts)
    except ValueError:
        raise DzcError(f"--reference-deflection: expected XI,ETA in arcsec (e.g. 3.1,-4.2), not {text!r}") from None
    if not (math.isfinite(xi) and math.isfinite(eta) and abs(xi) <= 120 and abs(eta) <= 120):
        raise DzcError(f"--reference-deflection: {text!r} is not a deflection of the vertical (|xi|, |eta| <= 120\")")
    return xi, eta


def summary_lines(doc: dict) -> list[str]:
    lines = [f"{len(doc['sessions'])} session(s) at {len({s['station'] for s in doc['sessions']})} station(s)"]
    t = doc["tiltmeter"]
    if t["determined"]:
        lines.append(f"tiltmeter  scale_x {t['scale_x']:.4f} ± {t['sigma_scale_x']:.4f}  scale_y {t['scale_y']:.4f} ± "
                     f"{t['sigma_scale_y']:.4f}  axes {t['axes_angle_deg']:+.3f} ± {t['sigma_axes_angle_deg']:.3f} deg  "
                     f"({t['n_frames']} frames)")
    c = doc["camera"]
    if c.get("determined"):
        lines.append(f"camera     {c['model']}, {c['plate_model']} per frame: rms {c['rms_before_arcsec']:.3f}\" → "
                     f"{c['rms_after_arcsec']:.3f}\", max correction {c['max_correction_px']:.3f} px ({c['n_frames']} frames)")
    e = doc["encoder"]
    if e["determined"]:
        lines.append(f"encoder    eccentricity {e['eccentricity_arcsec']:.1f}\" at {e['eccentricity_phase_deg']:.1f} deg; "
                     f"rms {e['rms_residual_before_arcsec']:.1f}\" → {e['rms_residual_arcsec']:.1f}\" ({e['n_frames']} frames)")
    a = doc["axis_pixel"]
    if a["determined"]:
        lines.append(f"axis pixel ({a['mean_x_px']:.2f}, {a['mean_y_px']:.2f}) scatter {a['scatter_x_px']:.3f}/"
                     f"{a['scatter_y_px']:.3f} px, {'stable' if a['stable'] else 'NOT stable'}")
    r = doc.get("reference")
    if r:
        lines.append(f"reference  bias latitude {r['bias_latitude_arcsec']:+.3f}\"  longitude {r['bias_longitude_arcsec']:+.3f}\" "
                     f"(clock offset {r['clock_offset_s'] * 1e3:+.1f} ms)")
    for u in doc["undetermined"]:
        lines.append(f"not determined: {u['what']}: {u['why']}")
    return lines


def run(args) -> int:
    from .._io import check_output, write_json_atomic
    from ..calibrate import calibrate
    from ..progress import terminal_progress
    from .solve import option_inputs, settings_from_args

    if getattr(args, "instrument", None):
        raise DzcError("--instrument: calibrate estimates the instrument from the raw readings; give no --instrument")
    from pathlib import Path

    for s in args.sessions:
        if not Path(s).exists():
            raise DzcError("no such session folder", s)
    check_output(args.out, option="--out", inputs=list(args.sessions) + option_inputs(args))
    ref = parse_deflection(args.reference_deflection)
    settings = settings_from_args(args)
    with terminal_progress("frames", quiet=getattr(args, "quiet", False) or args.json) as bar:
        doc = calibrate(args.sessions, settings, reference_deflection=ref, progress=bar, workers=args.workers)
    write_json_atomic(args.out, doc)
    for w in doc["warnings"]:
        log.warning("warning: %s", w)
    if args.json:
        print_json(doc)
    elif not getattr(args, "quiet", False):
        for line in summary_lines(doc):
            print(line)
        print(f"instrument: {args.out}")
    return 0
