"""``dzc simulate``: write a simulated zenith-camera session (frames + truth.json)."""
from __future__ import annotations

import dataclasses
import logging
import time
import typing

from ..errors import DzcError

log = logging.getLogger("dzc")

#: command-line option -> SimConfig field (the common ones; any field via --set NAME=VALUE)
OPTIONS = [
    ("--lat", "lat_deg", float, "geodetic latitude of the site (deg)"),
    ("--lon", "lon_deg", float, "geodetic longitude of the site (deg, east-positive)"),
    ("--height", "height_m", float, "ellipsoidal height (m)"),
    ("--xi", "xi_arcsec", float, "deflection of the vertical, north-south component xi (arcsec)"),
    ("--eta", "eta_arcsec", float, "deflection of the vertical, east-west component eta (arcsec)"),
    ("--start", "start_utc", str, "UTC start of the first exposure (ISO 8601)"),
    ("--frames", "n_frames", int, "number of frames (default: one pass of the scheme, 16 for cycle16)"),
    ("--exptime", "exptime_s", float, "exposure time (s)"),
    ("--interval", "interval_s", float, "interval between frame starts (s)"),
    ("--pixels", None, int, "sensor pixels along x and y (NAXIS1 = NAXIS2)"),
    ("--pixels-y", "ny", int, "sensor pixels along y, when different"),
    ("--pixel-size-um", None, float, "pixel size (um), square pixels"),
    ("--focal-length-mm", "focal_length_mm", float, "focal length (mm)"),
    ("--aperture-mm", "aperture_mm", float, "aperture diameter (mm)"),
    ("--fwhm-arcsec", "psf_fwhm_arcsec", float, "PSF FWHM (arcsec)"),
    ("--psf", "psf", str, "PSF profile: gaussian or moffat"),
    ("--defocus-arcsec", "defocus_arcsec", float, "diameter of the defocused pupil image (arcsec)"),
    ("--seed", "seed", int, "random seed (same seed, same session)"),
    ("--parity", "parity", int, "+1: sky as seen from below, -1: mirrored"),
    ("--image-motion-arcsec", "image_motion_arcsec", float, "seeing-induced whole-frame image motion, rms per axis (arcsec)"),
    ("--image-motion-east", "image_motion_east_arcsec", float, "wind-driven image motion fixed on the sky: rms "
     "whole-frame displacement towards local east (arcsec); with it or --image-motion-north the motion is drawn on "
     "the sky (the other component: --image-motion-arcsec)"),
    ("--image-motion-north", "image_motion_north_arcsec", float, "... rms towards local north (arcsec)"),
    ("--timing-jitter", "timing_jitter_s", float, "rms error of each frame's recorded DATE-OBS (s, 0 ... 10; "
     "stars are rendered at the true epoch, truth.json has both)"),
    ("--tilt-east-arcsec", "axis_tilt_east_arcsec", float, "rotation-axis tilt from the plumb line towards east (arcsec)"),
    ("--tilt-north-arcsec", "axis_tilt_north_arcsec", float, "rotation-axis tilt towards north (arcsec)"),
    ("--distortion-px", "distortion_corner_px", float, "radial distortion at the sensor corner (px)"),
    ("--catalog", "catalog", str, "catalogue store path, or 'synthetic' (default: the embedded store)"),
    ("--faint-mag", "faint_mag_max", float, "non-catalogue stars down to this G"),
    ("--cloud-transmission", "cloud_transmission", float, "transmission under the clouds (0 opaque, e.g. 0.3 thin)"),
    ("--dtype", "dtype", str, "pixel type: uint16 (BZERO 32768) or float32"),
    ("--defects", "defects", str, "detector defects: none (default: the ideal detector), typical (a normal camera "
     "night) or harsh (stress test); fine-tune with --set defect_...=VALUE (docs/simulate.md)"),
]
#: metavars of options whose value is better named by its unit
METAVARS = {"--image-motion-east": "ARCSEC", "--image-motion-north": "ARCSEC", "--timing-jitter": "SECONDS"}


def register(sub) -> None:
    p = sub.add_parser(
        "simulate", help="write a simulated session (FITS frames + truth.json)",
        description="Simulate a zenith-camera session with a known plumb line: frames frame_000.fits, ... "
        "following the frame contract (docs/frames.md) and truth.json beside them (docs/simulate.md). "
        "Pixel coordinates in truth.json have origin 0 (centre of the first pixel).")
    p.add_argument("outdir", help="folder for the frames (created; refused if it holds frames, unless --overwrite)")
    p.add_argument("--preset", default="kaf16803", help="sensor preset: kaf16803 (4096 x 4096 px of 9 um, "
                   "f = 600 mm; default) or small (1024 x 1024 px of 36 um, same field)")
    p.add_argument("--scheme", help="rotation scheme: cycle16 (default: 0..315 clockwise in 45 deg steps, then back), "
                   "cycle8, pairs (0, 180, ...), or a comma-separated list of angles in deg")
    for flag, _name, typ, helptext in OPTIONS:
        p.add_argument(flag, type=typ, help=helptext, dest=flag.lstrip("-").replace("-", "_"),
                       metavar=METAVARS.get(flag))
    p.add_argument("--clouds", help="0-based indices of cloudy frames, e.g. 3,7")
    p.add_argument("--noise-free", action="store_true", help="no noise, hot pixels, cosmic rays nor defects (expected values)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="set any SimConfig parameter (see docs/simulate.md), e.g. --set sky_gradient=0.2; repeatable")
    p.add_argument("--overwrite", action="store_true", help="replace the frames and truth.json in OUTDIR")
    p.set_defaults(func=run)


def _field_types():
    from ..simulate import SimConfig

    hints = typing.get_type_hints(SimConfig)
    return {f.name: hints[f.name] for f in dataclasses.fields(SimConfig)}


def _convert(name: str, text: str, hint):
    """A --set value converted to the field's type (one-line DzcError when impossible)."""
    s = text.strip()
    args = typing.get_args(hint)
    base = [a for a in args if a is not type(None)] if args else [hint]
    if s.lower() in ("none", "null") and type(None) in args:
        return None
    t = base[0]
    origin = typing.get_origin(t)
    try:
        if origin is tuple or t is tuple:
            return tuple(float(v) if "." in v or "e" in v.lower() else int(v) for v in s.split(",") if v.strip())
        if t is bool:
            if s.lower() in ("1", "true", "yes", "on"):
                return True
            if s.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if t is int:
            return int(s)
        if t is float:
            return float(s)
        return s
    except ValueError:
        raise DzcError(f"--set {name}={text}: not a valid value for {name}") from None


def config_from_args(args):
    """The SimConfig of the command line."""
    from ..simulate import SimConfig, PRESETS

    if args.preset not in PRESETS:
        raise DzcError(f"--preset {args.preset}: unknown preset (choose from {', '.join(PRESETS)})")
    values: dict = {}
    for flag, name, _typ, _h in OPTIONS:
        v = getattr(args, flag.lstrip("-").replace("-", "_"))
        if v is None:
            continue
        if flag == "--pixels":
            values["nx"] = v
            values.setdefault("ny", v)
        elif flag == "--pixel-size-um":
            values["pixel_size_x_um"] = values["pixel_size_y_um"] = v
        else:
            values[name] = v
    if args.pixels_y is not None:
        values["ny"] = args.pixels_y
    if args.scheme:
        sch = args.scheme.strip()
        if sch in ("cycle16", "cycle8", "pairs"):
            values["scheme"] = sch
        else:
            try:
                values["rotation_angles_deg"] = tuple(float(a) for a in sch.split(",") if a.strip())
            except ValueError:
                raise DzcError(f"--scheme {sch}: not cycle16, cycle8, pairs or a list of angles (deg)") from None
            values["scheme"] = "list"
    if args.clouds:
        try:
            values["clouds"] = tuple(int(c) for c in args.clouds.split(",") if c.strip())
        except ValueError:
            raise DzcError(f"--clouds {args.clouds}: give 0-based frame indices, e.g. 3,7") from None
    if args.noise_free:
        values["noise_free"] = True
    types = _field_types()
    for item in args.set:
        if "=" not in item:
            raise DzcError(f"--set {item}: expected NAME=VALUE")
        name, text = item.split("=", 1)
        name = name.strip()
        if name not in types:
            raise DzcError(f"--set {name}: unknown parameter (see docs/simulate.md)")
        values[name] = _convert(name, text, types[name])
    return SimConfig.preset(args.preset, **values)


def run(args) -> int:
    from ..progress import terminal_progress
    from ..simulate import SessionSimulator, check_outdir

    cfg = config_from_args(args)
    check_outdir(args.outdir, overwrite=args.overwrite)   # before the catalogue is opened (or built)
    from .._io import check_output

    check_output(args.outdir, option="OUTDIR", folder=True)
    t0 = time.perf_counter()
    sim = SessionSimulator(cfg)
    bar = terminal_progress("simulating")
    truth = sim.run(args.outdir, overwrite=args.overwrite, progress=bar)
    if hasattr(bar, "close"):
        bar.close()
    n_stars = [f["n_stars"] for f in truth["frames"]]
    log.info("wrote %d frames (%d x %d px, %d-%d stars each) and truth.json to %s in %.1f s",
             len(truth["frames"]), cfg.nx, cfg.ny, min(n_stars), max(n_stars), args.outdir, time.perf_counter() - t0)
    log.info("plumb line: Phi = %.7f deg, Lambda = %.7f deg (xi = %g\", eta = %g\")",
             truth["astronomical_latitude_deg"], truth["astronomical_longitude_deg"], cfg.xi_arcsec, cfg.eta_arcsec)
    return 0
