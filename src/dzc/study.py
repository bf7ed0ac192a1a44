"""Approximate-position study (paper 000, §2 and fig. 8): how many stars the local star
identification finds when the approximate position is offset from the true one, and where it
fails, beside the bound of eq. 15."""
from __future__ import annotations

from pathlib import Path

import dataclasses
import math

import numpy as np

from .errors import SolveError
from .frames import read_frame_data, read_session


def approx_position_study(source, *, max_offset_deg: float = 5.0, step_deg: float = 0.25, frame: int = 0,
                          catalog: str | None = None, reference: tuple[float, float] | None = None,
                          progress=None) -> dict:
    """Identify one frame of a session with the approximate position offset in latitude and in
    longitude by −max … +max (step ``step_deg``) from ``reference`` (lat, lon; default the
    header's SITELAT/SITELONG).  Returns rows (``offset_lat_deg``, ``offset_lon_deg``,
    ``stars_identified``, ``identified_ok``), the smallest failing offsets on each side and
    eq. 15's bounds."""
    from .catalog import Catalog
    from .extract import extract
    from .fov import field_of_view
    from .solve import FrameWork, SolveSettings, earth_orientation, identify_frame

    if not (max_offset_deg > 0 and step_deg > 0 and max_offset_deg / step_deg <= 400):
        raise SolveError(f"study needs 0 < step ({step_deg:g}) and at most 400 steps up to the max offset ({max_offset_deg:g})")
    session = read_session(source)
    if not 0 <= frame < len(session.frames):
        raise SolveError(f"frame index {frame} out of range (session has {len(session.frames)} frames)")
    info = session.frames[frame]
    lat0, lon0 = reference if reference is not None else (info.site_lat_deg, info.site_lon_deg)
    stars = extract(read_frame_data(info.path, info))
    cat = Catalog.open(catalog)
    settings = SolveSettings(catalog=catalog, blind=False)   # the local identification alone (paper 000)
    eop = earth_orientation(settings)
    fov = field_of_view(pixels_x=info.naxis1, pixels_y=info.naxis2, pixel_size_x_um=info.pixel_size_x_um,
                        pixel_size_y_um=info.pixel_size_y_um, focal_length_mm=info.focal_length_mm, latitude_deg=lat0)
    n = int(round(max_offset_deg / step_deg))
    offsets = np.arange(-n, n + 1) * step_deg
    rows = []
    total = 2 * len(offsets)
    done = 0
    for axis in ("lat", "lon"):
        for off in offsets:
            dlat, dlon = (off, 0.0) if axis == "lat" else (0.0, off)
            s = dataclasses.replace(settings, approx_lat_deg=max(-90.0, min(90.0, lat0 + dlat)), approx_lon_deg=lon0 + dlon)
            w = identify_frame(FrameWork(info=info, stars=stars), s, cat, eop)
            rows.append({"axis": axis, "offset_lat_deg": float(dlat), "offset_lon_deg": float(dlon),
                         "stars_identified": int(len(w.img_idx)) if w.img_idx is not None else 0,
                         "identified_ok": w.status == "ok", "status": w.status})
            done += 1
            if progress:
                progress(done, total, f"{axis} {off:+.2f}")

    def fail(axis, sign):
        offs = sorted((abs(r[f"offset_{axis}_deg"]) for r in rows if r["axis"] == axis and not r["identified_ok"]
                       and math.copysign(1, r[f"offset_{axis}_deg"]) == sign and r[f"offset_{axis}_deg"] != 0))
        return sign * offs[0] if offs else None

    return {
        "frame": info.name, "reference_lat_deg": lat0, "reference_lon_deg": lon0,
        "max_offset_deg": max_offset_deg, "step_deg": step_deg,
        "eq15_max_lat_error_deg": fov.approx_max_lat_error_deg, "eq15_max_lon_error_deg": fov.approx_max_lon_error_deg,
        "failure_lat_deg": [fail("lat", -1), fail("lat", 1)], "failure_lon_deg": [fail("lon", -1), fail("lon", 1)],
        "rows": rows,
    }


def plot_study(study: dict, path) -> None:
    """Paper 000 fig. 8: identified stars vs offset, with eq. 15's bounds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for axis, col, lab in (("lat", "#1f6feb", "offset in latitude"), ("lon", "#d9480f", "offset in longitude")):
        r = [x for x in study["rows"] if x["axis"] == axis]
        ax.plot([x[f"offset_{axis}_deg"] for x in r], [x["stars_identified"] for x in r], "o-", ms=3, color=col, label=lab)
        b = study[f"eq15_max_{axis}_error_deg"]
        ax.axvspan(-b, b, color=col, alpha=0.06)
        for s in (-b, b):
            ax.axvline(s, color=col, ls="--", lw=0.8)
    ax.set_xlabel("approximate position − reference position [deg] (dashed: eq. 15 bounds)")
    ax.set_ylabel("stars identified")
    ax.set_title(f"Identified stars vs approximate position ({study['frame']}; paper 000 fig. 8)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(True, color="#eaeef2", lw=0.6)
    fig.tight_layout()
    from ._io import atomic_path

    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    try:
        with atomic_path(path) as tmp:   # whole or not at all; never over a frame
            fig.savefig(tmp, dpi=110, format=fmt)
    finally:
        plt.close(fig)
