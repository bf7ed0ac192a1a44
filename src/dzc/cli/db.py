"""``dzc db``: look at and export a station database."""
from __future__ import annotations

import sys

from ..errors import DzcError


def register(sub) -> None:
    p = sub.add_parser("db", help="show or export a station database (dzc batch)",
                       description="Show the sessions of a station database or export them for GIS.")
    dsub = p.add_subparsers(dest="db_command", metavar="ACTION")
    show = dsub.add_parser("show", help="a table of the sessions")
    show.add_argument("--db", required=True, metavar="FILE", help="station database")
    show.add_argument("--all", action="store_true",
                      help="every row (default: the latest row of each session folder)")
    show.add_argument("--failed", action="store_true", help="only failed sessions")
    show.add_argument("--warnings", action="store_true",
                      help="after the table, list the warnings of each shown session that has any")
    show.set_defaults(func=run_show)
    ex = dsub.add_parser("export", help="export the sessions as CSV or GeoJSON (RFC 7946)")
    ex.add_argument("--db", required=True, metavar="FILE", help="station database")
    ex.add_argument("--format", required=True, choices=("csv", "geojson"),
                    help="csv: one row per session; geojson: Points at the geodetic lon/lat of the solved sessions")
    ex.add_argument("-o", "--output", metavar="OUT", help="output file (default: standard output)")
    ex.add_argument("--all", action="store_true",
                    help="every row (default: the latest row of each session folder)")
    ex.add_argument("--what", choices=("sessions", "stations"), default="sessions",
                    help="sessions (default: one row per session) or stations (each station combined over its "
                    "sessions: docs/station.md)")
    ex.set_defaults(func=run_export)
    st = dsub.add_parser("stations", help="each station combined over its sessions (random effects, outliers)")
    st.add_argument("--db", required=True, metavar="FILE", help="station database")
    st.add_argument("--json", action="store_true", help="print the stations' combinations as JSON")
    st.set_defaults(func=run_stations)
    p.set_defaults(func=lambda args: _no_action(p))


def _no_action(parser) -> int:
    raise DzcError("dzc db needs an action: show, stations or export (see 'dzc db --help')")


def run_show(args) -> int:
    from ..db import FEW_PAIRS, StationDB, few_pairs, format_table, format_warnings

    with StationDB(args.db, create=False) as db:
        rows = db.sessions(latest=not args.all, status="failed" if args.failed else None)
        counts = db.counts()
        claims = db.leases(live=True)
    sys.stdout.write(format_table(rows))
    if args.warnings:
        text = format_warnings(rows)
        sys.stdout.write("\nwarnings:\n" + text if text else "\nno warnings in the sessions shown\n")
    warned = sum(1 for r in rows if r.get("n_warnings"))
    few = sum(1 for r in rows if few_pairs(r))
    notes = ""
    if warned or few:
        notes = (f" ({warned} with warnings{'' if args.warnings or not warned else ' (--warnings lists them)'}, "
                 f"{few} with σ from few pairs (< {FEW_PAIRS} pairs used))")
    print(f"{len(rows)} session row(s) shown{notes}; database: {counts['stations']} station(s), "
          f"{counts['ok']} ok, {counts['failed']} failed session row(s)")
    if claims:  # a dzc batch is working on the database now
        runs = sorted({c["owner"] for c in claims})
        print(f"{len(claims)} session(s) being solved now by {len(runs)} dzc batch run(s) "
              f"({', '.join(runs)}; claims expire {max(c['expires_utc'] for c in claims)} unless renewed)")
    return 0


def run_export(args) -> int:
    from .._io import check_output
    from ..db import export

    check_output(args.output, option="--output", inputs=[args.db], create=False)
    text = export(args.db, args.format, args.output, latest=not args.all, what=args.what)
    if args.output is None:
        sys.stdout.write(text)
    return 0


def run_stations(args) -> int:
    from .._io import print_json
    from ..db import StationDB, format_stations, station_summaries

    with StationDB(args.db, create=False) as db:
        summaries = station_summaries(db)
    if args.json:
        print_json([{"station": s["station"], "error": s["error"], **(s["combined"] or {})} for s in summaries])
    else:
        sys.stdout.write(format_stations(summaries))
        print(f"{len(summaries)} station(s)")
    return 0
