"""``dzc solve``: a session of frames → Φ, Λ, ξ, η (result JSON, docs/result.md)."""
from __future__ import annotations

import logging
from pathlib import Path

log = logging.getLogger("dzc")


#: plate models of ``--plate-model`` (dzc.plate.MODELS; checked by :func:`settings_from_args`)
PLATE_MODELS = ("similarity", "affine", "affine+radial")


def add_solve_options(p) -> None:
    """The solve settings (:class:`dzc.solve.SolveSettings`) as options, the same for solve, watch
    and batch; :func:`settings_from_args` reads them back."""
    p.add_argument("--catalog", help="catalogue store (default: the embedded Gaia DR3 + Hipparcos-2 store)")
    p.add_argument("--plate-model", default="affine+radial", metavar="{" + ",".join(PLATE_MODELS) + "}",
                   help="plate model of each frame (default: affine+radial; an unfitted radial distortion biases "
                   "every pair the same way)")
    p.add_argument("--no-fill", action="store_true", help="do not fill cloud-covered frames from their neighbours (paper 001)")
    p.add_argument("--fill-method", default="rigorous", choices=["paper", "rigorous"],
                   help="predictor for filled stars: the rigorous one through the neighbours' plate solutions, encoder "
                   "turn and Earth rotation (default), or the paper's 4-parameter trajectory (eqs. 7-9), which "
                   "extrapolates badly when a cloud leaves only a strip of the frame")
    p.add_argument("--eop", metavar="FILE", help="IERS finals2000A file to use instead of the bundled tables")
    p.add_argument("--all-stars", action="store_true",
                   help="measure every detection, also those too faint for the catalogue to match (slower; default: "
                   "the catalogue stars expected in the field + 200, docs/result.md)")
    p.add_argument("--allow-eop-extrapolation", action="store_true",
                   help="accept epochs beyond the Earth-orientation table (UT1-UTC held constant: longitude degrades)")
    p.add_argument("--no-blind", action="store_true",
                   help="do not identify a frame blindly (whole-sky index) when the local identification about the "
                   "header position fails")
    p.add_argument("--approx-lat", type=float, help="approximate latitude (deg) instead of SITELAT")
    p.add_argument("--approx-lon", type=float, help="approximate longitude (deg, east) instead of SITELONG")
    p.add_argument("--instrument", metavar="JSON",
                   help="instrument calibration written by 'dzc calibrate' (tiltmeter, camera model, encoder, "
                   "reference biases; docs/calibration.md): applied and recorded in the result")
    add_calibration_options(p)
    add_session_options(p)


def settings_from_args(args, *, defects: str = "auto"):
    """The :class:`dzc.solve.SolveSettings` of the options of :func:`add_solve_options`
    (``defects``: the mode when ``--defect-map`` is not given).  Raises
    :class:`~dzc.errors.DzcError` for an unknown plate model or a calibration file that is not there."""
    from ..errors import DzcError
    from ..solve import SolveSettings

    if args.plate_model not in PLATE_MODELS:
        raise DzcError(f"--plate-model: unknown plate model {args.plate_model!r} (choose from {', '.join(PLATE_MODELS)})")
    return SolveSettings().replace(
        catalog=args.catalog, plate_model=args.plate_model, fill=not args.no_fill, fill_method=args.fill_method,
        eop_file=args.eop, allow_eop_extrapolation=bool(args.allow_eop_extrapolation),
        approx_lat_deg=args.approx_lat, approx_lon_deg=args.approx_lon, blind=not args.no_blind,
        defects=args.defect_map or defects, **_calibration_files(args), instrument=_instrument_file(args),
        assume_level_arcsec=None if args.assume_level is None else float(args.assume_level),
        max_gap_s=float(args.max_gap) * 60.0, max_deflection_arcsec=float(args.max_deflection),
        all_stars=bool(args.all_stars))


def add_session_options(p) -> None:
    """Tilt, set-ups and plausibility (solve, watch, batch; docs/method.md, "Uncertainty")."""
    g = p.add_argument_group("tilt, sessions and plausibility")
    g.add_argument("--assume-level", type=float, metavar="ARCSEC",
                   help="solve frames without TILTX/TILTY (or with readings that fail the tilt check), the axis "
                   "taken as level with this σ per axis, counted in the result's σ (default: refuse such frames)")
    g.add_argument("--max-gap", type=float, metavar="MIN", default=30.0,
                   help="frames further apart than this (minutes) are different set-ups, solved separately "
                   "(default: 30)")
    g.add_argument("--max-deflection", type=float, metavar="ARCSEC", default=120.0,
                   help="|xi| or |eta| beyond this means a wrong header position: xi, eta are not reported "
                   "(default: 120)")


def add_calibration_options(p) -> None:
    """The user's calibration frames and the defect map (solve, watch, batch; docs/calib.md)."""
    g = p.add_argument_group("calibration and defects")
    g.add_argument("--dark", metavar="FILE", help="master dark (ADU, EXPTIME in its header; scaled to each frame's EXPTIME)")
    g.add_argument("--flat", metavar="FILE", help="master flat (normalised to 1)")
    g.add_argument("--bias", metavar="FILE", help="master bias (when the dark is bias-subtracted)")
    g.add_argument("--bad-pixels", metavar="MASK.fits", help="bad-pixel mask (non-zero = bad): masked before extraction")
    g.add_argument("--calib", metavar="DIR", help="a folder written by 'dzc calib build' (its master_*.fits and "
                   "bad_pixels.fits; --dark/--flat/--bias/--bad-pixels override single files)")
    g.add_argument("--defect-map", choices=("auto", "session", "cache", "off"), default=None,
                   help="hot pixels and columns found by the turning camera itself: auto (default for solve/batch: "
                   "from the session's frames, else the instrument's cached map), session, cache (default for "
                   "watch), off")


def _instrument_file(args) -> str | None:
    """``--instrument``: checked now (a missing or wrong file is refused before any work)."""
    v = getattr(args, "instrument", None)
    if not v:
        return None
    from ..instrument import load_instrument

    load_instrument(v)
    return str(v)


def _calibration_files(args) -> dict:
    """The calibration files of ``--calib DIR`` and ``--dark``/``--flat``/``--bias``/``--bad-pixels``
    (the single files win), as the settings' ``dark``, ``flat``, ``bias``, ``bad_pixels``."""
    from ..errors import DzcError

    kw = {}
    calib_dir = getattr(args, "calib", None)
    if calib_dir:
        from ..calib import MASTER_FILES

        d = Path(calib_dir)
        if not d.is_dir():
            raise DzcError("--calib: not a folder", d)
        found = {k: d / name for k, name in MASTER_FILES.items() if (d / name).is_file()}
        if not found:
            raise DzcError(f"--calib: none of {', '.join(MASTER_FILES.values())} in this folder", d)
        kw.update({k: str(v) for k, v in found.items()})
    for k in ("dark", "flat", "bias", "bad_pixels"):
        v = getattr(args, k, None)
        if v:
            if not Path(v).is_file():
                raise DzcError(f"--{k.replace('_', '-')}: no such file", v)
            kw[k] = str(v)
    return kw


def register(sub) -> None:
    p = sub.add_parser("solve", help="solve a session for the plumb line (astronomical latitude/longitude)",
                       description="Solve a session of zenith frames (a folder, or the frame files) for the station's "
                       "astronomical latitude and longitude and the deflection of the vertical.")
    p.add_argument("frames", nargs="+", help="session folder, or frame files")
    p.add_argument("--out", "-o", default="result.json", help="result JSON (default: result.json)")
    add_solve_options(p)
    p.add_argument("--identified-csv", metavar="DIR", help="write each frame's identified stars as CSV into DIR")
    p.add_argument("--report", metavar="HTML", help="also write the HTML report")
    p.add_argument("--workers", type=int, help="threads for the per-frame work (default: 2 or the cores)")
    p.add_argument("--one-session", action="store_true",
                   help="refuse frames of more than one set-up (see --max-gap) instead of solving each")
    p.set_defaults(func=run)


def part_path(path, k: int, n: int) -> Path:
    """``result.json`` → ``result.json`` (one part) or ``result-2.json`` (part 2 of several)."""
    path = Path(path)
    if n <= 1:
        return path
    return path.with_name(f"{path.stem}-{k}{path.suffix}")


def summary_lines(d: dict) -> list[str]:
    return [
        f"astronomical latitude  {d['astronomical_latitude_deg']:+.7f} deg  ± {d['sigma_latitude_arcsec']:.3f}\"",
        f"astronomical longitude {d['astronomical_longitude_deg']:+.7f} deg  ± {d['sigma_longitude_arcsec']:.3f}\" (east-west arc)",
        (f"deflection xi {d['xi_arcsec']:+.3f}\"  eta {d['eta_arcsec']:+.3f}\"" if d.get("xi_arcsec") is not None
         else "deflection xi, eta not computed (see the warnings)") + f"  ({d['pairs_used']} pairs of {len(d['pairs'])})",
    ]


#: the options that name input files or folders (besides the frames): no output may be one of them
INPUT_OPTIONS = ("catalog", "eop", "calib", "dark", "flat", "bias", "bad_pixels", "study", "instrument")


def option_inputs(args) -> list[str]:
    """The input files and folders named by options (``--catalog``, ``--eop``, ``--calib``, …)."""
    return [str(v) for k in INPUT_OPTIONS if (v := getattr(args, k, None))]


def check_solve_outputs(args) -> None:
    """Refuse, before any work, outputs that are inputs, frame names or not writable (the
    result of every part: ``result.json``, ``result-2.json``, …)."""
    from .._io import check_output

    inputs = list(args.frames) + option_inputs(args)
    check_output(args.out, option="--out", inputs=inputs)
    check_output(part_path(args.out, 2, 2), option="--out", inputs=inputs)   # the name of a second part
    check_output(args.identified_csv, option="--identified-csv", inputs=inputs, folder=True)
    check_output(args.report, option="--report", inputs=inputs)
    if args.report and Path(args.report).absolute() == Path(args.out).absolute():
        from ..errors import DzcError

        raise DzcError("--report and --out are the same file", args.report)


def run(args) -> int:
    from ..progress import terminal_progress
    from ..solve import solve_session, solve_sessions, write_identified_csv, write_result_json

    check_solve_outputs(args)
    settings = settings_from_args(args)
    src = args.frames[0] if len(args.frames) == 1 else args.frames
    fn = solve_session if getattr(args, "one_session", False) else solve_sessions
    with terminal_progress("frames", quiet=getattr(args, "quiet", False)) as bar:
        results = fn(src, settings, progress=bar, workers=args.workers)
    if not isinstance(results, list):
        results = [results]
    n = len(results)
    quiet = getattr(args, "quiet", False)
    if n > 1 and not quiet:
        print(f"the frames form {results[0].to_dict()['part']['of']} sessions (set-ups); {n} solved, each on its own:")
    for result in results:
        d = result.to_dict()
        k, n = d["part"]["index"], d["part"]["of"]
        out = write_result_json(result, part_path(args.out, k, n))
        if args.identified_csv:
            write_identified_csv(result, part_path(args.identified_csv, k, n) if n > 1 else args.identified_csv)
        if args.report:
            from ..report import write_report

            write_report(d, part_path(args.report, k, n))
        for w in d["warnings"]:
            log.warning("warning: %s", w)
        if not quiet:
            if n > 1:
                p = d["part"]
                print(f"session {p['index']} of {p['of']}: {p['first_frame']} … {p['last_frame']} ({p['frames']} frames)")
            for line in summary_lines(d):
                print(line)
            print(f"result: {Path(out)}")
    return 0
