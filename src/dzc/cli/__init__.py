"""The ``dzc`` command line: a thin layer over the library.

Each sub-command lives in its own module ``dzc.cli.<name>`` that defines

    def register(subparsers) -> None      # adds its parser(s), sets ``func=run``

and ``run(args) -> int``.  Modules are listed in :data:`COMMANDS`; a listed module that does not
exist (yet) is skipped, so stages can land independently.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import os
import sys

from ..errors import DzcError

#: sub-command modules, in the order of the help text (the data flow's order)
COMMANDS = [
    "fov",
    "catalog",
    "simulate",
    "extract",
    "calib",
    "platesolve",
    "solve",
    "calibrate",
    "trajectory",
    "fill",
    "study",
    "report",
    "combine",
    "profile",
    "watch",
    "demo",
    "batch",
    "db",
]

log = logging.getLogger("dzc")

#: exit code after Ctrl-C (128 + SIGINT, as a shell reports it; docs/cli.md)
EXIT_INTERRUPTED = 130


class _Parser(argparse.ArgumentParser):
    """argparse with the one-line error contract: ``dzc: error: <cause> (see 'dzc <cmd> --help')``
    and exit 2, instead of the usage block before the error."""

    def error(self, message: str):  # noqa: D401 - argparse's hook
        msg = " ".join(str(message).split())
        self.exit(2, f"dzc: error: {msg} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = _Parser(
        prog="dzc",
        description="Digital zenith camera processing: FITS frames -> astronomical latitude, "
        "longitude and the deflection of the vertical.",
    )
    parser.add_argument("--version", action="version", version=f"dzc {__version__}")
    verbosity = parser.add_mutually_exclusive_group()
    verbosity.add_argument("-q", "--quiet", action="store_true", help="only errors")
    verbosity.add_argument("-v", "--verbose", action="store_true", help="debug messages and tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        modname = f"{__name__}.{name}"
        if importlib.util.find_spec(modname) is None:
            continue
        importlib.import_module(modname).register(sub)
    for sp in sub.choices.values():
        _add_verbosity(sp)
    return parser


def _add_verbosity(p: argparse.ArgumentParser) -> None:
    """Accept -q/--quiet and -v/--verbose after the sub-command too (``dzc solve DIR -q``), in
    nested sub-commands as well; a command's own -q/-v wins."""
    for flags, dest in ((("-q", "--quiet"), "quiet"), (("-v", "--verbose"), "verbose")):
        try:
            p.add_argument(*flags, dest=dest, action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        except argparse.ArgumentError:
            pass
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _add_verbosity(child)


class _StderrHandler(logging.StreamHandler):
    """A handler that writes to whatever ``sys.stderr`` is when a message is logged, not to the
    stream of the moment it was made (a notebook's or a test's captured stream is replaced or
    closed later; processes forked from this one inherit the handler)."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):  # StreamHandler.__init__ assigns it
        pass


def _setup_logging(args) -> None:
    level = logging.WARNING if args.quiet else logging.DEBUG if args.verbose else logging.INFO
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(message)s" if not args.verbose else "%(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("dzc")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False
    # Libraries' warnings (astropy's "Header size is not multiple of 2880", numpy's RuntimeWarnings)
    # are several lines each and would break the one-line contract; dzc says what matters in its
    # own words.  They are shown with --verbose.
    logging.captureWarnings(True)
    pyw = logging.getLogger("py.warnings")
    pyw.handlers[:] = [handler] if args.verbose else [logging.NullHandler()]
    pyw.propagate = False


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
        return 0 if rc is None else int(rc)
    except DzcError as exc:
        if args.verbose:
            log.exception("error")
        print(f"dzc: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `dzc ... | head`: the reader went away; not an error of ours
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0
    except KeyboardInterrupt:   # commands with something to report catch it themselves (watch, batch)
        print(f"dzc: interrupted: {args.command} stopped before it finished; no file is half-written",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # unexpected: still one line, traceback with --verbose
        from .._io import _WRITE_ONLY_ERRNOS, os_error_reason

        # an error only a write can have (standard output on a full disk): of the place, not of dzc
        if isinstance(exc, OSError) and exc.errno in _WRITE_ONLY_ERRNOS:
            why = os_error_reason(exc)
            print(f"dzc: error: {exc.filename}: cannot write ({why})" if exc.filename else
                  f"dzc: error: cannot write the output ({why}; standard output or a file being written)",
                  file=sys.stderr)
            return 2
        if args.verbose:
            raise
        msg = " ".join(f"{type(exc).__name__}: {exc}".split())
        print(f"dzc: internal error: {msg} (run with --verbose for the traceback)", file=sys.stderr)
        return 1


def console_main() -> None:
    """The ``dzc`` console script (and ``python -m dzc``): :func:`main`, then a quick exit.

    After a command has returned, its outputs are written and closed (atomically, ``dzc._io``);
    what the interpreter would still do is clear every module one by one, which after a solve
    (astropy, scipy, numpy loaded) takes ~0.2 s for nothing a user can see.  So this runs what
    was registered with :mod:`atexit` (logging's flush, temporary folders' clean-up, Dask's and
    multiprocessing's shutdown), flushes standard output and error, and leaves with
    :func:`os._exit`.  It falls back to the normal exit when a thread other than the main one
    is still running (the interpreter would wait for it), and when ``DZC_FULL_EXIT=1`` (e.g. for
    a memory profiler that reports at finalisation).  Library callers of :func:`main` are not
    affected."""
    rc = main()
    _quick_exit(rc)


def _quick_exit(rc: int) -> None:
    import threading

    if os.environ.get("DZC_FULL_EXIT", "") not in ("", "0") or any(
            t is not threading.main_thread() and t.is_alive() and not t.daemon for t in threading.enumerate()):
        sys.exit(rc)
    import atexit

    atexit._run_exitfuncs()      # prints (does not raise) what a handler raises, as at a normal exit
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except BrokenPipeError:     # the reader went away (`dzc … | head`): not an error of ours, as in main
            pass
        except (OSError, ValueError):   # e.g. a full disk; as the interpreter: a failed flush of stdout is exit 120
            if stream is sys.stdout and rc == 0:
                rc = 120
    os._exit(rc)


if __name__ == "__main__":  # pragma: no cover
    console_main()
