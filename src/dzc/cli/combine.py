"""``dzc combine RESULT.json… --out station.json [--json]``: the sessions of one station combined
into one position (random effects per axis; docs/station.md)."""
from __future__ import annotations

import logging
import sys

log = logging.getLogger("dzc")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "combine",
        help="combine the sessions (result.json files) of one station into station.json",
        description="Combine the result.json files of 'dzc solve' for the sessions of one station "
        "into one astronomical position and deflection of the vertical: per axis a random-effects "
        "model (between-night sigma by REML), an honest sigma for few sessions (Hartung-Knapp with a "
        "Student-t factor), Cochran's Q consistency test, and outlier sessions set aside. "
        "Sessions more than 50 m apart (geodetic positions) are refused. See docs/station.md.",
    )
    p.add_argument("results", nargs="+", metavar="RESULT.json", help="result files of 'dzc solve', one per session")
    p.add_argument("-o", "--out", required=True, metavar="JSON", help="station file to write (station.json)")
    p.add_argument("--json", action="store_true", help="print the station as JSON instead of the summary")
    p.set_defaults(func=run)


def _summary(st: dict) -> str:
    def val(x, fmt):
        return "n/a" if x is None else format(x, fmt)

    used = [s for s in st["sessions"] if s["used"]]
    flagged = [s for s in st["sessions"] if not s["used"]]
    lines = [f"station from {len(used)} of {len(st['sessions'])} sessions"
             f" ({st['epoch_first_utc']} .. {st['epoch_last_utc']})",
             f"  Phi    {st['astronomical_latitude_deg']:14.8f} deg  +- {st['sigma_latitude_arcsec']:.3f}\"",
             f"  Lambda {st['astronomical_longitude_deg']:14.8f} deg  +- {st['sigma_longitude_arcsec']:.3f}\" (as arc)",
             f"  xi     {val(st['xi_arcsec'], '+9.3f')}\"  +- {st['sigma_latitude_arcsec']:.3f}\"",
             f"  eta    {val(st['eta_arcsec'], '+9.3f')}\"  +- {st['sigma_longitude_arcsec']:.3f}\"",
             f"  tau    latitude {val(st['between_session_sigma_latitude_arcsec'], '.3f')}\"  "
             f"longitude {val(st['between_session_sigma_longitude_arcsec'], '.3f')}\" (between sessions)"]
    for s in flagged:
        lines.append(f"  not used: {s['file']}: {s['why']}")
    return "\n".join(lines) + "\n"


def run(args) -> int:
    from .._io import check_output, print_json, write_json_atomic
    from ..station import combine_results, load_results

    out = check_output(args.out, option="--out", inputs=list(args.results))
    results = load_results(args.results)
    station = combine_results(results, names=[str(p) for p in args.results])
    write_json_atomic(out, station)
    for w in station["warnings"]:
        log.warning("warning: %s", w)
    if args.json:
        print_json(station)
    else:
        sys.stdout.write(_summary(station))
        log.info("station: %s", out)
    return 0
