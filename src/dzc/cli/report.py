"""``dzc report RESULT.json [-o report.html] [--png-dir DIR] [--study study.json] [--instrument instrument.json]``,
and ``dzc report instrument.json [-o calib.html]`` for the report of an instrument calibration alone."""
from __future__ import annotations

import logging
import time
from pathlib import Path

log = logging.getLogger("dzc")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report",
        help="write a self-contained HTML report (with figures) of a solved session or an instrument calibration",
        description="Turn a result.json written by 'dzc solve' into one self-contained HTML file "
        "(figures embedded, no network needed) that opens in any browser. Given an instrument.json "
        "written by 'dzc calibrate' instead (recognised by its content), write the report of that "
        "calibration alone.",
    )
    p.add_argument("result", help="result.json written by 'dzc solve' or 'dzc watch', or an instrument.json "
                   "written by 'dzc calibrate'")
    p.add_argument("-o", "--output", metavar="HTML",
                   help="report file to write (default: report.html next to the result; for an "
                   "instrument file, its name with .html)")
    p.add_argument("--png-dir", metavar="DIR", help="also write each figure as a PNG into DIR")
    p.add_argument("--study", metavar="JSON",
                   help="an approximate-position study (output of 'dzc study') to include")
    p.add_argument("--instrument", metavar="JSON",
                   help="an instrument calibration (instrument.json of 'dzc calibrate') to show in the "
                   "report, and to compare with the one the result was solved with")
    p.set_defaults(func=run)


def _default_output(source: Path) -> Path:
    """report.html next to a result; ``<name>.html`` next to an instrument calibration."""
    from ..report import is_instrument_file

    return source.with_suffix(".html") if is_instrument_file(source) else source.with_name("report.html")


def run(args) -> int:
    from ..report import write_report

    result = Path(args.result)
    out = Path(args.output) if args.output else _default_output(result)
    from .._io import check_output

    inputs = [result] + [p for p in (args.study, args.instrument) if p]
    check_output(out, option="--output", inputs=inputs)
    check_output(args.png_dir, option="--png-dir", inputs=inputs, folder=True)
    t0 = time.perf_counter()
    write_report(result, out, png_dir=args.png_dir, study=args.study, instrument=args.instrument)
    log.info("wrote %s (%.1f s)%s", out, time.perf_counter() - t0,
             f"; figures as PNG in {args.png_dir}" if args.png_dir else "")
    return 0
