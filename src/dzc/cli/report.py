"""``dzc report result.json [-o report.html] [--png-dir DIR] [--study study.json]``."""
from __future__ import annotations

import logging
import time
from pathlib import Path

log = logging.getLogger("dzc")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report",
        help="write a self-contained HTML report (with figures) of a solved session",
        description="Turn a result.json written by 'dzc solve' into one self-contained HTML file "
        "(figures embedded, no network needed) that opens in any browser.",
    )
    p.add_argument("result", help="result.json written by 'dzc solve' or 'dzc watch'")
    p.add_argument("-o", "--output", metavar="HTML",
                   help="report file to write (default: report.html next to the result)")
    p.add_argument("--png-dir", metavar="DIR", help="also write each figure as a PNG into DIR")
    p.add_argument("--study", metavar="JSON",
                   help="an approximate-position study (output of 'dzc study') to include")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..report import write_report

    result = Path(args.result)
    out = Path(args.output) if args.output else result.with_name("report.html")
    from .._io import check_output

    inputs = [result] + ([args.study] if args.study else [])
    check_output(out, option="--output", inputs=inputs)
    check_output(args.png_dir, option="--png-dir", inputs=inputs, folder=True)
    t0 = time.perf_counter()
    write_report(result, out, png_dir=args.png_dir, study=args.study)
    log.info("wrote %s (%.1f s)%s", out, time.perf_counter() - t0,
             f"; figures as PNG in {args.png_dir}" if args.png_dir else "")
    return 0
