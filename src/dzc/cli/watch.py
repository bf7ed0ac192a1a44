"""``dzc watch DIR``: live solution while a station is being observed."""
from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

log = logging.getLogger("dzc")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "watch",
        help="live mode: solve the station as frames arrive in a folder",
        description="Watch the folder the camera writes into; after each new opposite pair solve the "
        "frames so far, rewrite the result atomically and print the running latitude, longitude and "
        "sigma. A frame is read only when complete (size unchanged over two polls and a FITS file with "
        "all its data; *.part and other temporary names are ignored). Stop with Ctrl-C or --idle.",
    )
    p.add_argument("directory", metavar="DIR", help="folder the frames are written into")
    p.add_argument("--out", metavar="JSON", help="result file to keep up to date (default DIR/result.json)")
    p.add_argument("--target-sigma", type=float, default=0.1, metavar="ARCSEC",
                   help="say when sigma (the larger of latitude and longitude) falls to this, with at least 3 pairs used "
                   "(default 0.1)")
    p.add_argument("--idle", type=float, default=None, metavar="SECONDS",
                   help="stop after this many seconds without a new frame (default: run until Ctrl-C)")
    p.add_argument("--poll", type=float, default=1.0, metavar="SECONDS",
                   help="seconds between looks at the folder (default 1)")
    from .solve import add_solve_options

    add_solve_options(p)  # the solve settings, as dzc solve and dzc batch take them
    p.add_argument("--report", metavar="HTML", help="also rewrite this HTML report after each solution")
    p.set_defaults(func=run)


def _num(v) -> float:
    return float("nan") if v is None else float(v)


def _fmt_update(u) -> str:
    r = u.result
    name = lambda s: Path(s).stem  # noqa: E731
    pair = "+".join(name(s) for s in u.new_pair)
    return (f"{time.strftime('%H:%M:%S')}  pairs {u.n_pairs:2d} (new {pair})  "
            f"Φ {r['astronomical_latitude_deg']:.7f}° ±{r['sigma_latitude_arcsec']:.3f}″  "
            f"Λ {r['astronomical_longitude_deg']:.7f}° ±{r['sigma_longitude_arcsec']:.3f}″  "
            f"ξ {_num(r.get('xi_arcsec')):+.2f}″  η {_num(r.get('eta_arcsec')):+.2f}″  "
            f"[{u.n_frames} frames, {_latency(u.latency_s)} after the frame]")


def _latency(seconds: float) -> str:
    return "?" if seconds != seconds else f"{seconds:.2f} s"


def _on_processed(path, latency_s, solved):
    """A frame that completed no new pair: say that it is measured (the others are in the update line)."""
    if not solved:
        print(f"{time.strftime('%H:%M:%S')}  {Path(path).name}: measured and identified, "
              f"{_latency(latency_s)} after it was complete", flush=True)


def _check_args(args) -> None:
    from ..errors import DzcError

    if args.target_sigma <= 0:
        raise DzcError(f"--target-sigma must be > 0 arcsec, got {args.target_sigma}")
    if args.idle is not None and args.idle <= 0:
        raise DzcError(f"--idle must be > 0 seconds, got {args.idle}")
    if args.poll <= 0:
        raise DzcError(f"--poll must be > 0 seconds, got {args.poll}")


def _out_path(args) -> Path:
    """The result file, after refusing outputs that are inputs (or the report the result)."""
    from .._io import check_output
    from ..errors import DzcError
    from .solve import option_inputs

    if not Path(args.directory).is_dir():
        raise DzcError("not a folder", args.directory)
    out = Path(args.out) if args.out else Path(args.directory) / "result.json"
    inputs = [args.directory] + option_inputs(args)
    check_output(out, option="--out", inputs=inputs)
    check_output(args.report, option="--report", inputs=inputs)
    if args.report and Path(args.report).absolute() == out.absolute():
        raise DzcError("--report and --out are the same file", args.report)
    return out


def _on_frame(path, n_frames, n_pairs):
    log.info("%s  frame %s (%d frames, %d pairs)", time.strftime("%H:%M:%S"), path.name, n_frames, n_pairs)


def _updater(args):
    """``on_update`` of the watch: print the running solution, say when converged, rewrite the report."""
    from ..errors import DzcError

    def on_update(u):
        print(_fmt_update(u), flush=True)
        if u.first_converged:
            print(f"{time.strftime('%H:%M:%S')}  converged: σ = {u.sigma_arcsec:.3f}″ ≤ {args.target_sigma:g}″ "
                  f"after {u.n_pairs} pairs ({u.elapsed_s / 60:.1f} min)", flush=True)
        if args.report:
            from ..report import write_report

            try:
                write_report(u.result, args.report)
            except DzcError as exc:
                log.warning("report not updated: %s", exc)

    return on_update


def run(args) -> int:
    from . import EXIT_INTERRUPTED
    from ..watch import watch
    from .solve import settings_from_args

    _check_args(args)
    settings = settings_from_args(args, defects="cache")   # a bad calibration file is an error now
    if settings.catalog:
        from ..catalog import Catalog

        Catalog.open(settings.catalog)  # a bad catalogue is an error now, not at the first pair
    out = _out_path(args)
    log.info("watching %s (poll %gs%s); result -> %s; Ctrl-C to stop", args.directory, args.poll,
             f", stop after {args.idle:g}s idle" if args.idle else "", out)
    try:
        summary = watch(args.directory, settings, out=out, target_sigma_arcsec=args.target_sigma, idle_s=args.idle,
                        poll_s=args.poll, on_update=_updater(args), on_frame=_on_frame, on_processed=_on_processed)
    except KeyboardInterrupt:   # before the watch loop had started
        print("dzc: interrupted: before the first frame was taken; nothing written", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED
    return _finish(args, summary)


def _finish(args, summary) -> int:
    """The end of a watch: what was not used, the last solution, the exit code."""
    from . import EXIT_INTERRUPTED

    why = (f"no new frame for {args.idle:g} s" if summary.reason == "idle" else
           {"interrupted": "interrupted", "stopped": "stopped", "max-frames": "frame limit reached"}[summary.reason])
    for name, reason in sorted(summary.ignored.items()):
        log.warning("not used: %s: %s", name, reason)
    if summary.result is None:
        if summary.reason == "interrupted":   # Ctrl-C: exit 130 with one line of what was kept
            print(f"dzc: interrupted: {len(summary.frames)} frames seen, no solution yet "
                  f"({summary.n_pairs} opposite pairs); nothing written", file=sys.stderr, flush=True)
            return EXIT_INTERRUPTED
        log.warning("stopped (%s) after %d frames: no solution yet (%d opposite pairs)", why,
                    len(summary.frames), summary.n_pairs)
        return 1
    r = summary.result
    conv = (f"σ ≤ {args.target_sigma:g}″ reached after {summary.converged_after_pairs} pairs"
            if summary.converged_after_pairs else f"σ target {args.target_sigma:g}″ not reached")
    print(f"stopped ({why}): {len(summary.frames)} frames, {summary.n_pairs} pairs, "
          f"Φ {r['astronomical_latitude_deg']:.7f}° ±{r['sigma_latitude_arcsec']:.3f}″, "
          f"Λ {r['astronomical_longitude_deg']:.7f}° ±{r['sigma_longitude_arcsec']:.3f}″; {conv}; "
          f"result in {summary.out}", file=sys.stdout, flush=True)
    if summary.reason == "interrupted":
        print(f"dzc: interrupted: {summary.n_pairs} pairs of {len(summary.frames)} frames kept in {summary.out}",
              file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED
    return 0
