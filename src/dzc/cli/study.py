"""``dzc study approx-position``: identified stars vs the approximate position (paper 000, fig. 8)."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("study", help="studies of a session (approx-position: paper 000 fig. 8)")
    ssub = p.add_subparsers(dest="study", metavar="STUDY", required=True)
    a = ssub.add_parser("approx-position", help="identified stars vs offset of the approximate position",
                        description="Identify one frame with the approximate position offset in latitude and in "
                        "longitude; print a table, the offsets where identification fails and eq. 15's bounds.")
    a.add_argument("session", help="session folder or a frame")
    a.add_argument("--max-offset-deg", type=float, default=5.0)
    a.add_argument("--step", type=float, default=0.25, help="step of the offsets (deg)")
    a.add_argument("--frame", type=int, default=0, help="index of the frame in the session (by epoch)")
    a.add_argument("--catalog")
    a.add_argument("--reference", nargs=2, type=float, metavar=("LAT", "LON"),
                   help="reference position (default SITELAT SITELONG of the frame)")
    a.add_argument("--json", metavar="OUT", help="write the study as JSON (input of dzc report --study)")
    a.add_argument("--plot", metavar="PNG", help="write the plot")
    a.set_defaults(func=run)


def run(args) -> int:
    from ..progress import terminal_progress
    from .._io import write_json_atomic
    from ..study import approx_position_study, plot_study

    from .._io import check_output

    inputs = [args.session] + ([args.catalog] if args.catalog else [])
    check_output(args.json, option="--json", inputs=inputs)
    check_output(args.plot, option="--plot", inputs=inputs, create=False)
    with terminal_progress("offsets", quiet=getattr(args, "quiet", False)) as bar:
        st = approx_position_study(args.session, max_offset_deg=args.max_offset_deg, step_deg=args.step, frame=args.frame,
                                   catalog=args.catalog, reference=tuple(args.reference) if args.reference else None,
                                   progress=bar)
    if args.json:
        write_json_atomic(args.json, st)
    if args.plot:
        plot_study(st, args.plot)
    print(f"frame {st['frame']}; reference ({st['reference_lat_deg']:.4f}, {st['reference_lon_deg']:.4f}) deg")
    print(f"{'offset [deg]':>12}  {'lat: stars':>10}  {'lon: stars':>10}")
    lat = {r["offset_lat_deg"]: r for r in st["rows"] if r["axis"] == "lat"}
    lon = {r["offset_lon_deg"]: r for r in st["rows"] if r["axis"] == "lon"}
    for off in sorted(lat):
        a, b = lat[off], lon.get(off)
        fa = f"{a['stars_identified']}" if a["identified_ok"] else "fail"
        fb = (f"{b['stars_identified']}" if b["identified_ok"] else "fail") if b else "-"
        print(f"{off:>12.2f}  {fa:>10}  {fb:>10}")
    print(f"identification fails at latitude offsets {st['failure_lat_deg']} deg, longitude offsets {st['failure_lon_deg']} deg")
    print(f"eq. 15 bounds: |dlat| < {st['eq15_max_lat_error_deg']:.3f} deg, |dlon| < {st['eq15_max_lon_error_deg']:.3f} deg")
    return 0
