"""``dzc batch``: every session under a folder, in parallel on Dask, into a station database."""
from __future__ import annotations

import logging
import sys

from ..errors import DzcError
from . import EXIT_INTERRUPTED

log = logging.getLogger("dzc")

#: exit code when the batch ran to the end but some sessions failed (they are in the database)
EXIT_SOME_FAILED = 3


def register(sub) -> None:
    p = sub.add_parser(
        "batch", help="solve every session under a folder on a Dask cluster into a station database",
        description="Solve every session (a folder containing frames: *.fits, *.fit, *.fts, *.fits.fz, "
        "*.fz, as dzc solve takes them; nested folders allowed) under ROOT in parallel on a Dask "
        "distributed cluster, and record each finished session in the station database (SQLite) in "
        "one transaction. A re-run skips sessions already solved with the same inputs and settings; "
        "failed sessions are recorded with their error and retried on the next run. Runs sharing a "
        "database claim each session before solving it: a session claimed by another live run is "
        "left to it. Exit code 0: all sessions ok (or left to another run); "
        f"{EXIT_SOME_FAILED}: the batch completed but some sessions failed; 2: error; "
        f"{EXIT_INTERRUPTED}: interrupted (Ctrl-C; what was finished is stored).")
    p.add_argument("root", metavar="ROOT", help="folder holding the sessions")
    p.add_argument("--db", required=True, metavar="FILE", help="station database (created if missing)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, metavar="N",
                   help="local worker processes (default: the number of cores; 1 thread each)")
    g.add_argument("--scheduler", metavar="ADDR",
                   help="use an existing Dask cluster, e.g. tcp://host:8786 (workers must see the same paths)")
    p.add_argument("--force", action="store_true", help="redo sessions already solved")
    p.add_argument("--retries", type=int, default=2, metavar="N",
                   help="re-runs of a session whose task crashed unexpectedly (default 2)")
    p.add_argument("--checksum", choices=("stat", "content"), default="stat",
                   help="inputs' checksum: file names+sizes+mtimes (stat, default) or contents")
    p.add_argument("--frame-parallel", choices=("auto", "yes", "no"), default="auto",
                   help="process the frames of a session in parallel (auto: when fewer sessions than workers)")
    from .solve import add_solve_options

    add_solve_options(p)  # the solve settings, as dzc solve and dzc watch take them
    p.set_defaults(func=run)


def run(args) -> int:
    from ..batch import BatchInterrupted, run_batch
    from ..progress import ProgressBar, terminal_progress
    from .solve import settings_from_args

    if args.workers is not None and args.workers < 1:
        raise DzcError(f"--workers must be at least 1, not {args.workers}")
    if args.retries < 0:
        raise DzcError(f"--retries must be 0 or more, not {args.retries}")
    from .._io import check_output

    from .solve import option_inputs

    check_output(args.db, option="--db", inputs=[args.root] + option_inputs(args))   # before the cluster starts
    settings = settings_from_args(args)
    bar = terminal_progress("batch", quiet=args.quiet)
    progress = bar if isinstance(bar, ProgressBar) else None  # else: one log line per session
    fp = {"auto": "auto", "yes": True, "no": False}[args.frame_parallel]
    try:
        s = run_batch(args.root, args.db, settings, workers=args.workers, scheduler=args.scheduler,
                      force=args.force, retries=args.retries, checksum=args.checksum,
                      frame_parallel=fp, progress=progress)
    except BatchInterrupted as exc:  # the cluster is stopped, this run's claims released
        _ignore_further_interrupts()
        print(f"dzc: interrupted: {exc}", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        if progress is not None:
            progress.close()
    solved = s.ok + s.failed
    rate = f", {60.0 * solved / s.elapsed_s:.1f} sessions/min" if solved and s.elapsed_s > 0 else ""
    claimed = f", {s.claimed} claimed by another run" if s.claimed else ""
    log.info(f"batch: {s.ok} ok, {s.failed} failed, {s.skipped} skipped{claimed} of {s.total} session(s) "
             f"in {s.elapsed_s:.1f} s{rate} -> {args.db}")
    for line in s.quality_lines(args.db):  # "no confident wrong answer": say what the σ's rest on
        log.warning(f"batch: {line}")
    return EXIT_SOME_FAILED if s.failed else 0


def _ignore_further_interrupts() -> None:
    """dzc is exiting after a Ctrl-C: more Ctrl-Cs (an impatient user) must not turn the exit
    into a traceback or a death by SIGINT instead of exit code 130."""
    import signal
    import threading
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
