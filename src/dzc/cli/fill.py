"""``dzc fill``: fill a frame's missing stars from its neighbours' star lists (paper 001)."""
from __future__ import annotations

import sys

from .._io import print_json
from .trajectory import parse_pair


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fill",
        help="fill a cloudy frame's missing stars from its neighbours (image-point trajectory)",
        description="Fill the stars missing from TARGET.csv (e.g. under cloud) from one or two "
        "neighbouring frames' star lists through the image-point trajectory of paper 001, fitted "
        "on the stars common to the target and each neighbour (matched by catalog_id). Star lists "
        "are the CSV of 'dzc solve --identified-csv': catalog_id,x,y,lon_deg,lat_deg,residual_arcsec "
        "(+ others), pixels with origin 0. A prediction is kept if it falls on the sensor "
        "(0 <= x <= NX-1, 0 <= y <= NY-1); a star predicted by both neighbours gets the mean. The "
        "output has the target's rows and columns plus the filled rows and a 'filled' column (0/1).",
    )
    p.add_argument("target", metavar="TARGET.csv", help="identified stars of the frame to fill")
    p.add_argument("--neighbor", "--neighbour", dest="neighbors", action="append", required=True,
                   metavar="A.csv", help="identified stars of a neighbouring frame (give once or twice)")
    p.add_argument("--size", required=True, type=lambda s: parse_pair(s, "--size", int), metavar="NX,NY",
                   help="sensor size in pixels (columns, rows)")
    p.add_argument("--center", type=lambda s: parse_pair(s, "--center"), metavar="CX,CY",
                   help="origin of the trajectory's coordinates (default the sensor centre)")
    p.add_argument("--margin", type=float, default=0.0, metavar="PX",
                   help="keep only predictions at least PX pixels inside the sensor (default 0)")
    p.add_argument("--min-common", type=int, default=3, metavar="N",
                   help="stars in common needed to use a neighbour (default 3)")
    p.add_argument("--out", required=True, metavar="FILLED.csv", help="output star list (written atomically)")
    p.add_argument("--json", action="store_true", help="print a JSON summary instead of the table")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..errors import SolveError
    from ..fill import fill_frame, needs_filling, read_star_csv, write_filled_csv

    if len(args.neighbors) > 2:
        raise SolveError(f"give at most two --neighbor lists, got {len(args.neighbors)}")
    from .._io import check_output

    check_output(args.out, option="--out", inputs=[args.target, *args.neighbors], create=False)
    target = read_star_csv(args.target)
    nbs = [read_star_csv(n) for n in args.neighbors]
    try:
        res = fill_frame(target.as_frame(), [n.as_frame() for n in nbs], args.size, args.center,
                         min_common=args.min_common, margin_px=args.margin)
    except SolveError as exc:
        raise SolveError(f"{args.target}: {exc}") from None
    needed, reason, region = needs_filling(target.ids, target.xy, [n.as_frame() for n in nbs],
                                           args.size, args.center, min_common=args.min_common)
    write_filled_csv(args.out, target, nbs, res,
                     extra_comments=[f"# filled by dzc fill from {', '.join(args.neighbors)}: "
                                     f"{res.n_filled} stars (filled=1)"])
    per = []
    for name, t, note in zip(args.neighbors, res.trajectories, res.notes):
        d = {"neighbor": name, "note": note}
        if t is not None:
            d.update({"a": t.a, "b": t.b, "c1": t.c1, "c2": t.c2, "rms_px": t.rms_px,
                      "n_common": t.n, "n_rejected": t.n_rejected,
                      "n_contributed": int(sum((int(s) >> len(per)) & 1 for s in res.contributors))})
        per.append(d)
    summary = {"target": args.target, "out": args.out, "stars_observed": int(len(target.ids)),
               "stars_filled": res.n_filled, "stars_total": int(len(res.ids)),
               "left_out_disagreeing": res.n_disagree, "needs_filling": needed, "assessment": reason,
               "empty_region": region, "neighbors": per, "pixel_origin": 0}
    if args.json:
        print_json(summary)
        return 0
    w = sys.stdout.write
    w(f"{args.target}: {len(target.ids)} stars, {res.n_filled} filled -> {args.out}\n")
    w(f"  assessment: {reason}\n")
    w(f"  {'neighbour':<30} {'n_common':>8} {'rms_px':>8} {'filled':>7}  a, b, c1, c2\n")
    for d in per:
        if "a" in d:
            w(f"  {d['neighbor']:<30} {d['n_common']:>8d} {d['rms_px']:>8.3f} {d['n_contributed']:>7d}  "
              f"{d['a']:.6f}, {d['b']:.6f}, {d['c1']:.3f}, {d['c2']:.3f}\n")
        else:
            w(f"  {d['neighbor']:<30} not used: {d['note']}\n")
    if res.n_disagree:
        w(f"  {res.n_disagree} stars left out: the neighbours' predictions disagree\n")
    return 0
