"""Atomic file output: everything dzc writes appears whole under its final name or not at all.

A temporary file is created in the destination's folder (same file system), written, flushed,
and renamed over the destination with ``os.replace``; on any failure it is removed.  Programs
watching a folder (``dzc watch``, a user's scripts) never see half a file.

Inputs are sacred: :func:`check_output` refuses, before any work, an output path that is one
of the command's inputs, that has a frame suffix (``.fits``, ``.fit``, ``.fts``, ``.fz``) or
that cannot be written; and the atomic writers never replace an existing FITS file unless the
caller writes FITS on purpose (``replace_fits=True``).  See docs/cli.md, "Outputs".
"""
from __future__ import annotations

import errno
import json
import math
import os
import tempfile
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterable

from .errors import DzcError, FrameError, SessionError

#: ``warnings.catch_warnings`` swaps process-wide state (the filter list, ``showwarning``), and the
#: frame workers of a solve are threads: the blocks on their path that use it hold this lock
#: (Python before 3.14 has no per-thread warning context)
WARNINGS_LOCK = threading.RLock()

#: file name endings recognised as frames when a folder is given (any case),
#: and refused as names of dzc's other outputs
FRAME_SUFFIXES = (".fits", ".fit", ".fts", ".fits.fz", ".fz")


class OutputError(DzcError):
    """An output path would destroy an input, or cannot be written."""


def is_fits_file(path: str | os.PathLike) -> bool:
    """True if ``path`` is an existing file that starts like a FITS file (``SIMPLE  =``)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(9) == b"SIMPLE  ="
    except OSError:
        return False


def has_frame_suffix(path: str | os.PathLike) -> bool:
    return Path(path).name.lower().endswith(FRAME_SUFFIXES)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _existing_ancestor(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_writable_folder(folder: Path, option: str, shown) -> None:
    """The folder exists (or can be created below an existing folder) and a file can be
    created in it: probed by creating and removing a temporary file, which is what the atomic
    writers do (``os.access`` says yes to root on a read-only mount)."""
    anc = _existing_ancestor(folder)
    if not anc.is_dir():
        raise OutputError(f"{option}: cannot be created: {anc} is a file, not a folder", shown)
    try:
        fd, tmp = tempfile.mkstemp(prefix=".dzc-write-test.", dir=anc)
    except OSError as exc:
        raise OutputError(f"{option}: cannot write into {anc} ({os_error_reason(exc)})", shown) from None
    os.close(fd)
    os.unlink(tmp)


def check_output(path: str | os.PathLike | None, *, option: str, inputs=(), folder: bool = False,
                 fits: bool = False, overwrite: bool = True, create: bool = True) -> Path | None:
    """Refuse, before any work, an output that would destroy an input or cannot be written.

    ``path``: the output (a file, or with ``folder=True`` a folder; ``None`` or ``'-'`` = none
    or standard output, returned as is).  ``option``: its name in messages (``--out``).
    ``inputs``: the command's input files and folders (frame folders count with the frames in
    them).  ``fits``: the output is a FITS file on purpose (``platesolve --write-wcs``); else a
    frame suffix is refused.  ``overwrite``: an existing file may be replaced (never a FITS file
    unless ``fits``).  ``create``: the writer creates missing folders (else the output's folder
    must exist).  Raises :class:`OutputError` with one line naming the path and the cause.
    """
    if path is None or str(path) == "-":
        return path
    shown = str(path)
    out = Path(path).expanduser()
    ins = [Path(p).expanduser() for p in (inputs if isinstance(inputs, (list, tuple, set)) else [inputs]) if p]
    for inp in ins:
        if _same_file(out, inp) or out.absolute() == inp.absolute():
            raise OutputError(f"{option} is one of the inputs: dzc never writes over its input", shown)
    if folder:
        if out.exists() and not out.is_dir():
            raise OutputError(f"{option} expects a folder; this is a file", shown)
        _check_writable_folder(out, option, shown)
        return out
    if out.is_dir():
        raise OutputError(f"{option} is a folder; give a file name", shown)
    if not fits and has_frame_suffix(out):
        raise OutputError(f"{option} has a frame suffix ({''.join(out.suffixes[-2:]) if out.name.lower().endswith('.fits.fz') else out.suffix}): "
                          "dzc does not write results under frame names; choose another name", shown)
    if fits:
        for inp in ins:
            if inp.is_dir() and out.resolve().parent == inp.resolve():
                raise OutputError(f"{option} lies in the session folder {inp} as a frame name: it would be read as "
                                  "a frame of the session next time; write it elsewhere", shown)
    if out.exists():
        if not out.is_file():
            raise OutputError(f"{option} exists and is not a regular file", shown)
        if is_fits_file(out) and not (fits and overwrite):
            raise OutputError(f"{option} exists and is a FITS file: dzc never replaces a frame", shown)
        if not overwrite:
            raise OutputError(f"{option} exists (use --overwrite to replace it)", shown)
    parent = out.parent if str(out.parent) else Path(".")
    if not create and not parent.is_dir():
        raise OutputError(f"the folder for {option} does not exist", shown)
    _check_writable_folder(parent, option, shown)
    return out


#: errors of writing a file (not of dzc): a full disk or quota, a failing or read-only device, too large a file
_WRITE_ERRNOS = frozenset(getattr(errno, n) for n in ("ENOSPC", "EDQUOT", "EIO", "EROFS", "EFBIG") if hasattr(errno, n))
#: those only a write can have: EIO is left out, a failing disk gives it to reads too (for an
#: OSError whose origin is not known to be a write, :func:`dzc.cli.main`)
_WRITE_ONLY_ERRNOS = _WRITE_ERRNOS - {errno.EIO}


def os_error_reason(exc: OSError) -> str:
    """An OSError's cause in a dzc error line: its strerror in lower case (``no space left on device``)."""
    return (exc.strerror or type(exc).__name__).lower()


def _normal_mode(tmp: str) -> None:
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a normal file is wanted


@contextmanager
def atomic_path(path: str | os.PathLike, *, mkdir: bool = False, replace_fits: bool = False):
    """Yield a temporary path beside ``path``; on leaving the block it is renamed to ``path``
    (for writers that need a file name, e.g. astropy's ``writeto``).

    An existing FITS file at ``path`` is never replaced unless ``replace_fits`` (the writer
    writes FITS on purpose): :class:`OutputError` before anything is written.  A folder that
    cannot be written is an :class:`OutputError` too, in one line."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not replace_fits and is_fits_file(path):
        raise OutputError("exists and is a FITS file: dzc never replaces a frame", path)
    try:
        if mkdir:
            folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise OutputError(f"cannot write ({os_error_reason(exc)})", path) from None
    os.close(fd)
    try:
        _normal_mode(tmp)
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError) and exc.errno in _WRITE_ERRNOS:   # a full disk is no bug of dzc's
            raise OutputError(f"cannot write ({os_error_reason(exc)})", path) from None
        raise


@contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", *, mkdir: bool = False, fsync: bool = False,
                replace_fits: bool = False, **kwargs):
    """``open()`` that writes to a temporary file and renames it to ``path`` on success."""
    with atomic_path(path, mkdir=mkdir, replace_fits=replace_fits) as tmp:
        with open(tmp, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())


def atomic_write_text(path: str | os.PathLike, text: str, *, mkdir: bool = False, fsync: bool = False) -> Path:
    with atomic_open(path, "w", mkdir=mkdir, fsync=fsync, encoding="utf-8", newline="") as fh:
        fh.write(text)
    return Path(path)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, mkdir: bool = False, replace_fits: bool = False) -> Path:
    with atomic_open(path, "wb", mkdir=mkdir, replace_fits=replace_fits) as fh:
        fh.write(data)
    return Path(path)


# --------------------------------------------------------------------------------------------
# strict JSON: the one way dzc writes JSON (result.json, truth.json, watch's status, exports)
# --------------------------------------------------------------------------------------------
_PLAIN_SCALARS = frozenset((str, int, bool, type(None)))


_PLAIN_OR_FLOAT = _PLAIN_SCALARS | {float}
_NUMBERS = frozenset((int, float))


def _plain_list(seq) -> list | None:
    """``seq`` as a list when it holds only plain Python scalars (a column of numbers: no
    recursion, ~20 times faster), non-finite floats → None; None when it holds anything else."""
    types = set(map(type, seq))      # C loops: a column of 10⁴ floats in ~0.3 ms
    if not types <= _PLAIN_OR_FLOAT:
        return None
    if float not in types or (all(map(math.isfinite, seq)) if types <= _NUMBERS else
                              all(math.isfinite(v) for v in seq if type(v) is float)):
        return list(seq)
    return [None if type(v) is float and not math.isfinite(v) else v for v in seq]


def strict_json(obj: Any) -> Any:
    """``obj`` made strict JSON, recursively: NaN/±inf → None, numpy scalars and arrays → Python
    numbers and lists, tuples → lists, paths → strings, dictionary keys → strings."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        plain = _plain_list(obj)
        return plain if plain is not None else [strict_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind == "f" and obj.size:
            finite = np.isfinite(obj)
            if not finite.all():
                o = obj.astype(object)
                o[~finite] = None
                return strict_json(o.tolist())
        return strict_json(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj


#: lists of scalars at least this long are written on one line by :func:`dumps_json` (columns of
#: numbers; a line per value made result.json 6 MB and its writing 0.4 s slower)
_ONE_LINE_MIN = 8


def dumps_json(obj: Any, *, indent: int | None = 1) -> str:
    """Strict JSON text of ``obj`` (:func:`strict_json`; UTF-8 kept as it is), ending in a newline.
    With ``indent``, the structure is indented and each list of scalars with at least
    ``_ONE_LINE_MIN`` values is one line."""
    clean = strict_json(obj)
    if indent is None:
        return json.dumps(clean, ensure_ascii=False, allow_nan=False) + "\n"
    import secrets

    columns: list[str] = []
    token = secrets.token_hex(8)   # placeholders no data string can match by chance

    def mark(o):   # long scalar lists → placeholders "\0<token><k>\0"
        if isinstance(o, dict):
            return {k: mark(v) for k, v in o.items()}
        if isinstance(o, list):
            if len(o) >= _ONE_LINE_MIN and set(map(type, o)) <= _PLAIN_OR_FLOAT:   # strict already
                columns.append(json.dumps(o, ensure_ascii=False, allow_nan=False))
                return f"\0{token}{len(columns) - 1}\0"
            return [mark(v) for v in o]
        return o

    text = json.dumps(mark(clean), indent=indent, ensure_ascii=False, allow_nan=False)
    if columns:
        import re

        text = re.sub(r'"\\u0000' + token + r'(\d+)\\u0000"', lambda m: columns[int(m.group(1))], text)
    return text + "\n"


def print_json(obj: Any, file=None) -> None:
    """Print ``obj`` as strict JSON (:func:`dumps_json`, indent 2) to ``file`` (default standard
    output): the ``--json`` output of every command."""
    import sys

    (file or sys.stdout).write(dumps_json(obj, indent=2))


def write_json_atomic(path: str | os.PathLike, obj: Any, *, indent: int | None = 1, mkdir: bool = True,
                      fsync: bool = False) -> Path:
    """Write ``obj`` as strict JSON (:func:`dumps_json`) to ``path`` atomically; returns the path."""
    return atomic_write_text(path, dumps_json(obj, indent=indent), mkdir=mkdir, fsync=fsync)


# --------------------------------------------------------------------------------------------
# frame discovery: which files of a folder are frames, and which folders of a tree are sessions
# --------------------------------------------------------------------------------------------
def list_frame_files(source) -> list[Path]:
    """The frame files of a folder (sorted by name), or the given files."""
    if isinstance(source, (str, os.PathLike)):
        source = [source]
    paths: list[Path] = []
    for item in source:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.is_file() and not q.name.startswith(".")
                           and q.name.lower().endswith(FRAME_SUFFIXES))
            if not found:
                raise SessionError("no FITS frames (" + ", ".join(f"*{s}" for s in FRAME_SUFFIXES) + ") in this folder", p)
            paths += found
        else:
            if not p.exists():
                raise FrameError("file not found", p)
            paths.append(p)
    if not paths:
        raise SessionError("no frames given")
    return paths


def iter_sessions(root) -> Iterable[Path]:
    """Folders under ``root`` (itself included) that directly contain frame files, in name
    order.  Hidden folders (``.name``) are not entered; folders reached through a symbolic link
    are (a survey often links its nights together), each real folder once, so a link loop
    ends."""
    root = Path(root)
    seen: set[tuple[int, int]] = set()
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        try:
            st = os.stat(dirpath)
        except OSError:
            dirnames[:] = []
            continue
        if (st.st_dev, st.st_ino) in seen:      # a link back to a folder already walked
            dirnames[:] = []
            continue
        seen.add((st.st_dev, st.st_ino))
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        if any(not n.startswith(".") and n.lower().endswith(FRAME_SUFFIXES) for n in filenames):
            yield Path(dirpath)
