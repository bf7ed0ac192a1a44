"""``dzc profile``: astrogeodetic levelling along a profile of stations (docs/profile.md)."""
from __future__ import annotations

import sys

from .._io import check_output, print_json
from ..errors import DzcError


def register(sub) -> None:
    p = sub.add_parser(
        "profile", help="astrogeodetic levelling: geoid profile N from ξ, η along stations",
        description="Astrogeodetic levelling (Heiskanen & Moritz 1967 §5-14): N(B) - N(A) = -∫ ε ds, "
        "ε = ξ cos α + η sin α, trapezoidal between consecutive stations on the WGS84 geodesic, with σ "
        "propagated through the shared stations. Stations from a CSV (columns station, latitude_deg, "
        "longitude_deg, xi_arcsec, eta_arcsec, sigma_xi_arcsec, sigma_eta_arcsec; optional "
        "model_xi_arcsec, model_eta_arcsec) in the order of its rows, or from a station database "
        "(--db, --stations A,B,C).")
    p.add_argument("stations_csv", nargs="?", metavar="STATIONS.csv", help="station list, in profile order")
    p.add_argument("--db", metavar="stations.sqlite", help="take the stations from this station database (dzc batch)")
    p.add_argument("--stations", metavar="A,B,C", help="with --db: the station names, in profile order")
    p.add_argument("--out", required=True, metavar="profile.csv", help="profile CSV to write")
    p.add_argument("--plot", metavar="profile.png", help="also draw the profile as PNG")
    p.add_argument("--json", action="store_true", help="print the profile points as JSON")
    p.set_defaults(func=run)


def _input(args) -> tuple[str, list[str] | None]:
    if args.db and args.stations_csv:
        raise DzcError("give either STATIONS.csv or --db, not both (see 'dzc profile --help')")
    if args.db:
        names = [n.strip() for n in (args.stations or "").split(",") if n.strip()]
        if not names:
            raise DzcError("--db needs --stations A,B,C (the station names in profile order)", args.db)
        return args.db, names
    if not args.stations_csv:
        raise DzcError("dzc profile needs STATIONS.csv or --db with --stations (see 'dzc profile --help')")
    if args.stations:
        raise DzcError("--stations goes with --db (a CSV gives its stations in its rows)", args.stations_csv)
    return args.stations_csv, None


def run(args) -> int:
    from ..profile import level, plot_profile, read_stations_csv, stations_from_db, write_profile_csv

    source, names = _input(args)
    check_output(args.out, option="--out", inputs=[source])
    if args.plot:
        check_output(args.plot, option="--plot", inputs=[source, args.out])
    stations = stations_from_db(source, names) if names is not None else read_stations_csv(source)
    points = level(stations)
    write_profile_csv(points, args.out)
    if args.plot:
        plot_profile(points, args.plot)
    if args.json:
        print_json({"source": str(source), "out": str(args.out), "plot": args.plot,
                    "points": [p.to_dict() for p in points]})
        return 0
    w = sys.stdout.write
    w(f"{'station':<12} {'dist (km)':>10} {'azi (deg)':>10} {'dN (m)':>10} {'N (m)':>10} {'σN (m)':>8}"
      + (f" {'model N (m)':>12}" if points[0].model_N_m is not None else "") + "\n")
    for p in points:
        azi = "" if p.azimuth_deg is None else f"{p.azimuth_deg:.3f}"
        dn = "" if p.dN_m is None else f"{p.dN_m:.4f}"
        w(f"{p.station:<12} {p.distance_m / 1000:10.3f} {azi:>10} {dn:>10} {p.N_m:10.4f} {p.sigma_N_m:8.4f}"
          + (f" {p.model_N_m:12.4f}" if p.model_N_m is not None else "") + "\n")
    w(f"wrote {args.out}" + (f" and {args.plot}" if args.plot else "") + "\n")
    return 0
