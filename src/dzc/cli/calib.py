"""``dzc calib``: build master bias/dark/flat and a bad-pixel mask; show what a folder holds."""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from .._io import print_json
from ..errors import DzcError

log = logging.getLogger("dzc")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calib", help="calibration data: build masters (bias, dark, flat, bad pixels), info",
        description="User calibration data (see docs/calib.md): `dzc calib build` combines raw bias, dark "
        "and flat frames into master_bias.fits, master_dark.fits, master_flat.fits, bad_pixels.fits and "
        "calib.json; `dzc calib info DIR` shows what a calibration folder holds.")
    sub = p.add_subparsers(dest="calib_command", metavar="ACTION")

    b = sub.add_parser(
        "build", help="combine raw calibration frames into masters and a bad-pixel mask",
        description="Per-pixel sigma-clipped combination (clipping about the median in MAD-sigma, then the "
        "mean of the kept values), processed in row blocks. The master dark is in ADU with its EXPTIME "
        "(bias-subtracted when --biases is given); the master flat is dark/bias-subtracted and normalised to "
        "median 1; bad pixels (1 = bad): hot and ADC-ceiling pixels of the dark, low/high response in the "
        "flat, unstable pixels between the darks. Build what is given: --darks and/or --flats (and/or "
        "--biases).")
    b.add_argument("--darks", metavar="DIR", help="folder of dark frames (one exposure time)")
    b.add_argument("--flats", metavar="DIR", help="folder of flat-field frames")
    b.add_argument("--biases", metavar="DIR", help="folder of bias (zero-second) frames")
    b.add_argument("--flat-darks", metavar="DIR",
                   help="folder of darks taken with the flats' exposure time (default: the master bias and/or dark)")
    b.add_argument("--out", metavar="DIR", required=True, help="folder for the masters (created)")
    b.add_argument("--overwrite", action="store_true", help="replace the masters of an earlier build in --out")
    b.add_argument("--sigma", type=float, default=3.0, help="clipping threshold in MAD-sigma (default 3)")
    b.add_argument("--maxiters", type=int, default=5, help="clipping iterations (default 5)")
    b.add_argument("--combine", choices=["mean", "median"], default="mean",
                   help="combine the kept values by their mean (default) or median")
    b.add_argument("--hot-sigma", type=float, default=5.0,
                   help="hot pixel: master dark above the local median by this many MAD-sigma (default 5)")
    b.add_argument("--unstable-sigma", type=float, default=5.0,
                   help="unstable pixel: scatter between the darks beyond this many MAD-sigma (log scale, default 5)")
    b.add_argument("--flat-low", type=float, default=0.5,
                   help="bad pixel: flat response below this fraction of the local median (default 0.5)")
    b.add_argument("--flat-high", type=float, default=1.5,
                   help="bad pixel: flat response above this fraction of the local median (default 1.5)")
    b.add_argument("--local-box", type=int, default=32, metavar="PX",
                   help="box of the local median for the dark and flat tests (default 32 px)")
    b.add_argument("--saturation", type=float, metavar="ADU",
                   help="ADC ceiling (default: header SATURATE, else the integer type's maximum)")
    b.add_argument("--json", action="store_true", help="print calib.json instead of the table")
    b.set_defaults(func=run, action="build")

    i = sub.add_parser("info", help="what a calibration folder holds (calib.json, the master files)")
    i.add_argument("dir", metavar="DIR", help="a folder written by `dzc calib build`")
    i.add_argument("--json", action="store_true", help="print JSON")
    i.set_defaults(func=run, action="info")
    p.set_defaults(func=run, action=None, _calib_parser=p)


def _inputs(args) -> dict:
    return {role: Path(v) for role, v in (("bias", args.biases), ("dark", args.darks),
                                          ("flat dark", args.flat_darks), ("flat", args.flats)) if v is not None}


def _check_out(args, inputs: dict) -> None:
    from ..calib import FILE_SUMMARY, MASTER_FILES

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise DzcError("is a file, not a folder (--out expects a folder)", out)
    if not out.exists() and not (out.parent if str(out.parent) else Path(".")).is_dir():
        raise DzcError("folder does not exist", out.parent)
    for role, folder in inputs.items():
        if folder.is_dir() and out.exists() and folder.resolve() == out.resolve():
            raise DzcError(f"--out is the folder of the {role} frames: the masters would be read as raw {role} "
                           "frames next time; choose another folder", out)
    from .._io import check_output

    check_output(out, option="--out", inputs=list(inputs.values()), folder=True)
    if not args.overwrite and out.is_dir():
        names = [n for k, n in MASTER_FILES.items()] + [FILE_SUMMARY]
        for n in names:
            if (out / n).exists():
                raise DzcError("exists already (use --overwrite)", out / n)


def _print_rows(rows) -> None:
    """Print (name, text) rows as a two-column table."""
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


def _build(args) -> int:
    from ..calib import BuildOptions, build_calibration

    if args.darks is None and args.flats is None and args.biases is None:
        raise DzcError("nothing to build: give --darks and/or --flats (and/or --biases)")
    if args.flat_darks is not None and args.flats is None:
        raise DzcError("--flat-darks needs --flats")
    inputs = _inputs(args)
    _check_out(args, inputs)
    opts = BuildOptions(sigma=args.sigma, maxiters=args.maxiters, combine=args.combine, hot_sigma=args.hot_sigma,
                        unstable_sigma=args.unstable_sigma, flat_low=args.flat_low, flat_high=args.flat_high,
                        local_box_px=args.local_box, saturation_adu=args.saturation)
    started = set()

    def progress(stage, i, n):
        if stage not in started:
            started.add(stage)
            log.info("combining the %s frames ...", stage)

    t0 = time.perf_counter()
    result = build_calibration(darks=args.darks, flats=args.flats, biases=args.biases, flat_darks=args.flat_darks,
                               options=opts, progress=progress)
    written = result.write(args.out, overwrite=args.overwrite)
    dt = time.perf_counter() - t0
    s = json.loads((Path(args.out) / "calib.json").read_text(encoding="utf-8"))
    if args.json:
        print_json(s)
        return 0
    ny, nx = s["shape"]
    rows = [("sensor", f"{nx} x {ny} px")]
    if "bias" in s:
        rows.append(("master_bias.fits", f"{s['bias']['frames']} frames, median {s['bias']['median']:.2f} ADU"))
    if "dark" in s:
        d = s["dark"]
        rows.append(("master_dark.fits", f"{d['frames']} frames, EXPTIME {d['exptime_s']:g} s, median {d['median']:.3f} ADU"
                     f" ({'bias subtracted' if d['bias_subtracted'] else 'bias included'})"))
    if "flat" in s:
        f = s["flat"]
        rows.append(("master_flat.fits", f"{f['frames']} frames, levels {min(f['levels_adu']):.0f}..{max(f['levels_adu']):.0f} ADU,"
                     f" minus {f['offset_subtracted']}"))
    if "bad_pixels" in s:
        bp = s["bad_pixels"]
        kinds = ", ".join(f"{k} {v}" for k, v in bp["by_kind"].items())
        rows.append(("bad_pixels.fits", f"{bp['total']} bad ({100 * bp['fraction']:.4f} %): {kinds}"))
    c = s["clipping"]
    rows.append(("clipping", f"{c['sigma']:g} MAD-sigma about the median, <= {c['maxiters']} iterations, then the {c['combine']}"))
    rows.append(("written", ", ".join(p.name for p in written) + f" in {args.out}"))
    rows.append(("time", f"{dt:.1f} s"))
    _print_rows(rows)
    return 0


def _info(args) -> int:
    from ..calib import FILE_SUMMARY, load_dir

    folder = Path(args.dir)
    cal = load_dir(folder)   # checks the files are there and readable
    summary_path = folder / FILE_SUMMARY
    summary = None
    if summary_path.exists():
        try:
            summary = json.loads(summary_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise DzcError(f"not a readable calib.json ({' '.join(str(exc).split())[:120]})", summary_path) from None
    d = {"calibration": cal.to_dict(), "summary": summary}
    if args.json:
        print_json(d)
        return 0
    c = d["calibration"]
    rows = [("folder", str(folder)), ("sensor", f"{c['shape'][1]} x {c['shape'][0]} px")]
    for role, path in c["files"].items():
        extra = ""
        if role == "dark":
            extra = f"  (EXPTIME {c['dark_exptime_s']:g} s, {'bias included' if c['dark_includes_bias'] else 'bias subtracted'})"
        rows.append((role, Path(path).name + extra))
    rows.append(("bad pixels", f"{c['bad_pixel_count']}"))
    if summary:
        for role in ("bias", "dark", "flat"):
            if role in summary:
                rows.append((f"{role} frames", f"{summary[role]['frames']}"))
        if "bad_pixels" in summary:
            rows.append(("bad by kind", ", ".join(f"{k} {v}" for k, v in summary["bad_pixels"]["by_kind"].items())))
        rows.append(("built", f"{summary.get('created_utc', '?')} by dzc {summary.get('dzc_version', '?')}"))
    for n in c.get("notes", []):
        rows.append(("note", n))
    _print_rows(rows)
    return 0


def run(args) -> int:
    if args.action is None:
        raise DzcError("dzc calib needs an action: build or info (see 'dzc calib --help')")
    if args.action == "build":
        return _build(args)
    return _info(args)
