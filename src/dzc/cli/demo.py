"""``dzc demo``: simulate a realistic session, solve it, write the result and the report.

What ``make demo`` runs.  The session is simulated with the embedded catalogue
(:mod:`dzc.simulate`: the papers' station, a 16-frame cycle, a known deflection of the vertical),
solved exactly as ``dzc solve`` would (:func:`dzc.solve.solve_session`), and the summary is
compared with the simulation's truth.  Everything goes into one folder::

    dzc-demo/
      frames/        frame_000.fits … frame_015.fits and truth.json (the simulation)
      result.json    the solution (docs/result.md)
      report.html    the report (open it in a browser)
      figures/       the report's figures as PNG
      DZC-DEMO       marker: this folder may be overwritten by the next demo
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

log = logging.getLogger("dzc")

MARKER = "DZC-DEMO"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="simulate a session, solve it and write result.json and report.html (what 'make demo' runs)",
        description="Simulate a realistic zenith-camera session (16 frames, the papers' station, a known "
        "deflection of the vertical) with the embedded catalogue, solve it, write result.json and an HTML "
        "report into a folder, and compare the solution with the simulation's truth.",
    )
    p.add_argument("--out", metavar="DIR", default="dzc-demo",
                   help="folder to write into (default ./dzc-demo; an earlier demo folder is overwritten)")
    p.add_argument("--preset", choices=["small", "kaf16803"], default="small",
                   help="sensor: 'small' (1024² px of 36 µm, fast, default) or 'kaf16803' "
                   "(4096² px of 9 µm, the papers' camera)")
    p.add_argument("--seed", type=int, default=1, help="random seed of the simulation (default 1)")
    p.add_argument("--clouds", metavar="I,J,...", default="",
                   help="0-based indices of frames to cover with clouds (shows the filling of paper 001), "
                   "e.g. --clouds 6")
    p.set_defaults(func=run)


def _prepare(out: Path) -> None:
    from ..errors import DzcError

    if out.exists() and not out.is_dir():
        raise DzcError("exists and is not a folder; choose another --out", path=out)
    if out.is_dir() and any(out.iterdir()) and not (out / MARKER).exists():
        raise DzcError("exists, is not empty and is not a dzc demo folder; choose another --out", path=out)
    from .._io import check_output

    check_output(out, option="--out", folder=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("Written by 'dzc demo'; the next 'dzc demo' may overwrite this folder.\n")


def _parse_clouds(text: str) -> tuple[int, ...]:
    from ..errors import DzcError

    if not text.strip():
        return ()
    try:
        return tuple(sorted({int(t) for t in text.split(",") if t.strip()}))
    except ValueError:
        raise DzcError(f"--clouds takes frame indices like 6 or 3,7; got {text!r}") from None


def run_demo(out, *, preset: str = "small", seed: int = 1, clouds: tuple[int, ...] = (),
             progress_for=None) -> dict:
    """Simulate, solve and report into ``out``; return a summary dictionary.

    The summary has the solution (``result``), the truth (``truth``), the errors
    (``error_latitude_arcsec``, ``error_longitude_arcsec`` as arc, ``error_xi_arcsec``,
    ``error_eta_arcsec``), the paths written and the times taken (``timing_s``).
    ``progress_for(title)``, if given, returns the ``progress(done, total, label)`` callback of
    a stage ("simulating", "solving"): e.g. :func:`dzc.progress.terminal_progress`.
    """
    from astropy.utils import iers

    iers.conf.auto_download = False
    from ..report import write_report
    from ..simulate import SimConfig, simulate_session
    from ..geometry import east_arc_arcsec
    from ..solve import solve_session, write_result_json

    out = Path(out)
    _prepare(out)
    cfg = SimConfig.preset(preset, seed=seed, clouds=tuple(clouds))
    frames_dir = out / "frames"
    t0 = time.perf_counter()
    bar = progress_for("simulating") if progress_for else None
    try:
        truth = simulate_session(frames_dir, cfg, overwrite=True, progress=bar)
    finally:
        getattr(bar, "close", lambda: None)()
    t1 = time.perf_counter()
    bar = progress_for("solving   ") if progress_for else None
    try:
        # the simulated lens has radial distortion (0.3 px at the corners): model it
        result = solve_session(frames_dir, progress=bar, plate_model="affine+radial")
    finally:
        getattr(bar, "close", lambda: None)()
    t2 = time.perf_counter()
    res = result.to_dict()
    result_path = write_result_json(result, out / "result.json")
    report_path = write_report(res, out / "report.html", png_dir=out / "figures")
    t3 = time.perf_counter()

    lat_t, lon_t = truth["astronomical_latitude_deg"], truth["astronomical_longitude_deg"]
    d_lat = (res["astronomical_latitude_deg"] - lat_t) * 3600.0
    d_lon = float(east_arc_arcsec(res["astronomical_longitude_deg"], lon_t, lat_t))
    return {
        "out": out, "preset": preset, "n_frames": len(truth.get("frames", [])),
        "sensor_px": (cfg.nx, cfg.ny), "result": res, "truth": truth,
        "error_latitude_arcsec": d_lat, "error_longitude_arcsec": d_lon,
        "error_xi_arcsec": res["xi_arcsec"] - truth["xi_arcsec"],
        "error_eta_arcsec": res["eta_arcsec"] - truth["eta_arcsec"],
        "result_path": Path(result_path), "report_path": Path(report_path),
        "timing_s": {"simulate": t1 - t0, "solve": t2 - t1, "report": t3 - t2, "total": t3 - t0},
    }


def summary_text(s: dict) -> str:
    """The demo's printed summary (a few lines)."""
    r, t = s["result"], s["truth"]
    pairs = r.get("pairs") or []
    used = sum(1 for p in pairs if p.get("used", True))
    lines = [
        f"dzc demo: {s['n_frames']} frames simulated (preset {s['preset']}, {s['sensor_px'][0]}×{s['sensor_px'][1]} px) "
        f"in {s['timing_s']['simulate']:.1f} s, solved in {s['timing_s']['solve']:.1f} s ({used} of {len(pairs)} pairs)",
        "",
        f"  {'':28s} {'solution':>16s}  {'σ':>7s}  {'truth':>16s}  {'error':>8s}",
        f"  {'astronomical latitude Φ':28s} {r['astronomical_latitude_deg']:15.8f}°  {r['sigma_latitude_arcsec']:6.3f}″  "
        f"{t['astronomical_latitude_deg']:15.8f}°  {s['error_latitude_arcsec']:+7.3f}″",
        f"  {'astronomical longitude Λ':28s} {r['astronomical_longitude_deg']:15.8f}°  {r['sigma_longitude_arcsec']:6.3f}″  "
        f"{t['astronomical_longitude_deg']:15.8f}°  {s['error_longitude_arcsec']:+7.3f}″ (as arc)",
        f"  {'deflection ξ = Φ − φ':28s} {r['xi_arcsec']:+15.3f}″  {r['sigma_latitude_arcsec']:6.3f}″  "
        f"{t['xi_arcsec']:+15.3f}″  {s['error_xi_arcsec']:+7.3f}″",
        f"  {'deflection η = (Λ − λ)·cos φ':28s} {r['eta_arcsec']:+15.3f}″  {r['sigma_longitude_arcsec']:6.3f}″  "
        f"{t['eta_arcsec']:+15.3f}″  {s['error_eta_arcsec']:+7.3f}″",
        "",
        f"  total {s['timing_s']['total']:.1f} s.  Wrote {s['result_path']} and {s['report_path']} "
        f"(open it in a browser); frames and truth.json in {s['out'] / 'frames'}",
    ]
    return "\n".join(lines)


def run(args) -> int:
    from ..progress import terminal_progress

    clouds = _parse_clouds(args.clouds)
    out = Path(args.out)
    _prepare(out)  # refuse a foreign folder before any work
    log.info("dzc demo: simulating a %s session into %s …", args.preset, out)
    quiet = getattr(args, "quiet", False)
    s = run_demo(out, preset=args.preset, seed=args.seed, clouds=clouds,
                 progress_for=lambda title: terminal_progress(title, quiet=quiet))
    for w in s["result"].get("warnings") or []:
        log.warning("warning: %s", w)
    if not getattr(args, "quiet", False):
        print(summary_text(s))
    return 0
