"""``dzc catalog``: inspect, build, import and query star catalogue stores."""
from __future__ import annotations

import sys

from .._io import print_json


def register(subparsers) -> None:
    p = subparsers.add_parser("catalog", help="star catalogues: info, import, build, query",
                              description="Star catalogue stores (see docs/catalog.md).")
    sub = p.add_subparsers(dest="catalog_command", metavar="ACTION")

    info = sub.add_parser("info", help="what a store holds (default: the embedded store)")
    info.add_argument("--catalog", metavar="PATH", help="a store made by `dzc catalog import` (default: embedded)")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(func=run, action="info")

    imp = sub.add_parser("import", help="import a Gaia DR3 export or Tycho-2 tyc2.dat into a store")
    imp.add_argument("file", metavar="FILE")
    imp.add_argument("--format", choices=["gaia", "tycho2", "auto"], default="auto")
    imp.add_argument("--out", metavar="STORE", required=True, help="the store file to write (e.g. my.dzcat)")
    imp.add_argument("--name", help="a name for the store (default: the file name)")
    imp.set_defaults(func=run, action="import")

    build = sub.add_parser("build", help="(re)build the embedded default store in $DZC_CACHE_DIR")
    build.add_argument("--force", action="store_true", help="rebuild even if it exists")
    build.set_defaults(func=run, action="build")

    q = sub.add_parser("query", help="stars of a cone as CSV (positions at the reference epoch "
                                     "or at --epoch)")
    q.add_argument("--catalog", metavar="PATH")
    q.add_argument("--ra", type=float, required=True, metavar="DEG")
    q.add_argument("--dec", type=float, required=True, metavar="DEG")
    q.add_argument("--radius", type=float, default=1.0, metavar="DEG")
    q.add_argument("--mag-max", type=float)
    q.add_argument("--epoch", type=float, metavar="JYEAR", help="propagate positions to this Julian epoch")
    q.set_defaults(func=run, action="query")
    p.set_defaults(func=run, action=None, _catalog_parser=p)


def run(args) -> int:
    from .. import catalog as C

    if args.action is None:
        from ..errors import DzcError

        raise DzcError("dzc catalog needs an action: info, import, build or query (see 'dzc catalog --help')")
    if args.action == "info":
        cat = C.Catalog.open(args.catalog)
        d = cat.describe()
        if args.json:
            print_json(d)
            return 0
        print(f"name:        {d['name']}")
        print(f"path:        {d['path']}")
        print(f"stars:       {d['stars']}")
        if d.get("stars"):
            print(f"magnitudes:  {d['mag_min']:.2f} .. {d['mag_max']:.2f} (Gaia G; converted: "
                  f"{d['mag_band_counts']['g_from_hp']} from Hp, {d['mag_band_counts']['g_from_tycho']} from Tycho)")
            print(f"ref epochs:  {', '.join(f'J{e:g}' for e in d['ref_epochs_jyear'])}")
            pm = d["pm_source_counts"]
            print(f"proper mot.: {d['with_proper_motion']} (long-baseline {pm['long_baseline']}, Hipparcos "
                  f"{pm['hipparcos']}, catalogue {pm['catalogue']}; none {pm['none']})")
            print(f"parallaxes:  {d['with_parallax']}; Gaia ids: {d['with_gaia_source_id']}; HIP: {d['with_hip']}")
        if "field_pm_sigma_masyr" in d:
            print(f"assumed pm dispersion for stars without pm: {d['field_pm_sigma_masyr']} mas/yr per axis")
        if d.get("sources"):
            print("sources:     " + ", ".join(f"{k} {v}" for k, v in d["sources"].items()))
        return 0
    if args.action == "import":
        from .._io import check_output

        check_output(args.out, option="--out", inputs=[args.file])
        path = C.import_catalog(args.file, args.out, fmt=args.format, name=args.name)
        cat = C.Catalog.open(path)
        print(f"wrote {path}: {len(cat)} stars ({cat.name})")
        return 0
    if args.action == "build":
        path = C.default_store_path()
        if args.force and path.exists():
            path.unlink()
        C.build_default_store(path)
        print(f"{path}: {len(C.Catalog.open(path))} stars")
        return 0
    if args.action == "query":
        cat = C.Catalog.open(args.catalog)
        s = cat.query_cone(args.ra, args.dec, args.radius, mag_max=args.mag_max)
        ra, dec = (s["ra_deg"], s["dec_deg"]) if args.epoch is None else C.position_at_epoch(s, args.epoch)
        w = sys.stdout
        w.write(f"# {len(s)} stars of {cat.name} within {args.radius} deg of ({args.ra}, {args.dec})"
                + (f", positions at J{args.epoch}" if args.epoch is not None else "") + "\n")
        w.write("catalog_id,hip,ra_deg,dec_deg,ref_epoch_jyear,pmra_masyr,pmdec_masyr,parallax_mas,mag,has_pm\n")
        for k in range(len(s)):
            w.write(f"{s['catalog_id'][k]},{s['hip'][k]},{ra[k]:.9f},{dec[k]:.9f},"
                    f"{(args.epoch if args.epoch is not None else s['ref_epoch_jyear'][k]):.4f},"
                    f"{s['pmra_masyr'][k]:.3f},{s['pmdec_masyr'][k]:.3f},{s['parallax_mas'][k]:.3f},"
                    f"{s['mag'][k]:.3f},{int(s['has_pm'][k])}\n")
        return 0
    return 2


# -- shared options for every command that uses stars or Earth orientation ----------------------

def add_star_arguments(parser) -> None:
    """Add ``--catalog PATH``, ``--eop FILE`` and ``--allow-eop-extrapolation`` to ``parser``
    (for solve, simulate, platesolve, ...); read them back with :func:`open_from_args`."""
    parser.add_argument("--catalog", metavar="PATH",
                        help="star catalogue store (from `dzc catalog import`; default: the embedded one)")
    parser.add_argument("--eop", metavar="FILE", help="IERS finals2000A file (default: astropy-iers-data's)")
    parser.add_argument("--allow-eop-extrapolation", action="store_true",
                        help="beyond the EOP table, hold its last values (flagged) instead of stopping")


def open_from_args(args):
    """(Catalog, EarthOrientation) from the options of :func:`add_star_arguments`."""
    from ..catalog import Catalog
    from ..eop import EarthOrientation

    cat = Catalog.open(getattr(args, "catalog", None))
    eop = EarthOrientation(getattr(args, "eop", None),
                           allow_extrapolation=bool(getattr(args, "allow_eop_extrapolation", False)))
    return cat, eop
