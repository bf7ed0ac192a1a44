"""``dzc fov``: field of view and the local identification range (paper 000, §1–2)."""
from __future__ import annotations

from .._io import print_json
from ..errors import DzcError


def register(sub) -> None:
    p = sub.add_parser("fov", help="field of view and local star-identification window (paper 000)",
                       description="Field-of-view analysis of paper 000 (eqs. 1-16): spans, the bound the "
                       "approximate position must meet (eq. 15) and the identification window (eq. 16). "
                       "Sensor and latitude from the options, or from a FITS frame (--frame).")
    p.add_argument("--pixels", type=int, help="pixels along x (NAXIS1)")
    p.add_argument("--pixels-y", type=int, help="pixels along y (default: --pixels)")
    p.add_argument("--pixel-size-um", type=float, help="pixel size along x (um)")
    p.add_argument("--pixel-size-y-um", type=float, help="pixel size along y (um; default: --pixel-size-um)")
    p.add_argument("--focal-length-mm", type=float, help="focal length (mm)")
    p.add_argument("--latitude", type=float, help="latitude of the station (deg)")
    p.add_argument("--frame", help="take what is not given from this FITS frame's header")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..fov import field_of_view

    vals = dict(pixels=args.pixels, pixels_y=args.pixels_y, pixel_size_um=args.pixel_size_um,
                pixel_size_y_um=args.pixel_size_y_um, focal_length_mm=args.focal_length_mm, latitude=args.latitude)
    if args.frame:
        from ..frames import read_frame_info

        info = read_frame_info(args.frame)
        frame_vals = dict(pixels=info.naxis1, pixels_y=info.naxis2, pixel_size_um=info.pixel_size_x_um,
                          pixel_size_y_um=info.pixel_size_y_um, focal_length_mm=info.focal_length_mm,
                          latitude=info.site_lat_deg)
        vals = {k: (v if v is not None else frame_vals[k]) for k, v in vals.items()}
    missing = [f"--{k.replace('_', '-')}" for k in ("pixels", "pixel_size_um", "focal_length_mm", "latitude") if vals[k] is None]
    if missing:
        raise DzcError(f"dzc fov needs {', '.join(missing)} (or --frame FITS)")
    try:
        r = field_of_view(pixels_x=vals["pixels"], pixels_y=vals["pixels_y"], pixel_size_x_um=vals["pixel_size_um"],
                          pixel_size_y_um=vals["pixel_size_y_um"], focal_length_mm=vals["focal_length_mm"],
                          latitude_deg=vals["latitude"])
    except ValueError as exc:
        raise DzcError(str(exc)) from None
    if args.json:
        print_json(r.to_dict())
        return 0
    rows = [
        ("sensor", f"{r.pixels_x} x {r.pixels_y} px, {r.sensor_x_mm:.3f} x {r.sensor_y_mm:.3f} mm, f = {r.focal_length_mm:g} mm"),
        ("latitude", f"{r.latitude_deg:g} deg"),
        ("field psi0 (eq. 1)", f"{r.psi0_x_deg:.4f} x {r.psi0_y_deg:.4f} deg"),
        ("psi' (eqs. 7-8)", f"{r.psi_prime_deg:.4f} deg"),
        ("diagonal psi_AC (eq. 12)", f"{r.psi_ac_deg:.4f} deg"),
        ("lon span min (eq. 7, 14)", f"{r.delta_a_min_deg:.4f} deg"),
        ("lon span max, aligned (eq. 8)", f"{r.delta_a_max_deg:.4f} deg"),
        ("lon span max, turning (eq. 13)", f"{r.delta_a_max2_deg:.4f} deg" + (" (all longitudes)" if r.window_all_longitudes else "")),
        ("lat span min / max", f"{r.delta_lat_min_deg:.4f} / {r.delta_lat_max_deg:.4f} deg"),
        ("approx. position bound (eq. 15)", f"|dlon| < {r.approx_max_lon_error_deg:.4f} deg, |dlat| < {r.approx_max_lat_error_deg:.4f} deg"),
        ("identification window (eq. 16)", f"lon +- {r.window_lon_deg:.4f} deg, lat +- {r.window_lat_deg:.4f} deg"),
    ]
    w = max(len(a) for a, _ in rows)
    for a, b in rows:
        print(f"{a:<{w}}  {b}")
    for n in r.notes:
        print(f"note: {n}")
    return 0
