"""``dzc trajectory``: fit the stellar image-point trajectory between two star lists (paper 001)."""
from __future__ import annotations

import sys


from .._io import print_json
from ..errors import DzcError, SolveError


def parse_pair(text: str, what: str, cast=float):
    """Parse 'A,B' (argparse type): two numbers."""
    import argparse

    try:
        a, b = (cast(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be two numbers 'A,B', got {text!r}") from None
    return a, b


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "trajectory",
        help="fit the image-point trajectory x'=a x-b y+c1, y'=b x+a y+c2 between two star lists",
        description="Fit the stellar image-point trajectory of paper 001 (eq. 7) by least squares "
        "(eq. 8) over the stars common to two star lists, matched by catalog_id. Star lists are CSV "
        "files with columns catalog_id, x, y (pixels, origin 0 = centre of the first pixel; extra "
        "columns ignored; lines starting with '#' are comments). Coordinates are taken relative to "
        "--center (the paper: the sensor centre); the predictions do not depend on it, c1 and c2 do.",
    )
    p.add_argument("--from", dest="from_csv", required=True, metavar="A.csv", help="star list of the first frame")
    p.add_argument("--to", dest="to_csv", required=True, metavar="B.csv", help="star list of the second frame")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--center", type=lambda s: parse_pair(s, "--center"), metavar="CX,CY",
                   help="origin of the centred coordinates, pixels (e.g. 2048,2048)")
    g.add_argument("--size", type=lambda s: parse_pair(s, "--size", int), metavar="NX,NY",
                   help="sensor size: centre at ((NX-1)/2, (NY-1)/2)")
    p.add_argument("--no-clip", action="store_true",
                   help="plain least squares, no rejection of outlying stars (default: clip > 4 sigma)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from ..fill import common_star_indices, default_center, read_star_csv
    from ..trajectory import fit_trajectory

    a = read_star_csv(args.from_csv)
    b = read_star_csv(args.to_csv)
    center = args.center if args.center is not None else default_center(args.size)
    ia, ib = common_star_indices(a.ids, b.ids)
    if len(ia) < 2:
        raise SolveError(f"only {len(ia)} stars with the same catalog_id in {args.from_csv} and "
                         f"{args.to_csv}: need at least 2")
    try:
        t = fit_trajectory(a.xy[ia], b.xy[ib], center, clip_sigma=None if args.no_clip else 4.0)
    except DzcError as exc:
        raise SolveError(f"{args.from_csv} -> {args.to_csv}: {exc}") from None
    res = b.xy[ib] - t.predict(a.xy[ia])
    rlen = np.hypot(res[:, 0], res[:, 1])
    out = {"a": t.a, "b": t.b, "c1": t.c1, "c2": t.c2, "rms_px": t.rms_px, "n_common": t.n,
           "n_rejected": t.n_rejected, "rejected_ids": [str(v) for v in a.ids[ia][~t.used]],
           "sigma_px": t.sigma_px, "max_residual_px": float(rlen[t.used].max()),
           "rotation_deg": t.rotation_deg, "scale": t.scale,
           "center_x_px": t.center[0], "center_y_px": t.center[1], "pixel_origin": 0,
           "from": str(args.from_csv), "to": str(args.to_csv)}
    if args.json:
        print_json(out)
        return 0
    w = sys.stdout.write
    w(f"trajectory {args.from_csv} -> {args.to_csv}  (centre {t.center[0]:g},{t.center[1]:g} px, origin 0)\n")
    w(f"  a        {t.a:12.6f}\n")
    w(f"  b        {t.b:12.6f}\n")
    w(f"  c1       {t.c1:12.4f} px\n")
    w(f"  c2       {t.c2:12.4f} px\n")
    w(f"  rotation {t.rotation_deg:12.5f} deg   scale {t.scale:.6f}\n")
    w(f"  rms      {t.rms_px:12.4f} px   max {out['max_residual_px']:.4f} px\n")
    w(f"  stars    {t.n:12d} common" + (f", {t.n_rejected} rejected: {', '.join(out['rejected_ids'])}" if t.n_rejected else "") + "\n")
    return 0
