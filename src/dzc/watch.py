"""Live mode: solve a station while it is being observed.

:func:`watch` polls a folder into which the capture program writes frames.  A frame is taken
only when it is complete:

* its name is a frame name (``*.fits``, ``*.fit``, ``*.fts``, ``*.fz``) that is not a
  temporary one (``.part``, ``.tmp``, ``.partial``, ``.crdownload``, ``.filepart``, a leading
  ``.`` or ``~``, or a trailing ``~``);
* its size and modification time did not change between two polls;
* it opens as FITS with all its data present (the file is at least as long as its headers
  say) and passes the frame contract (:func:`dzc.frames.read_frame_info`).

After every frame that completes a new opposite pair, the session is solved again with
:func:`dzc.solve.solve_session` on the frames so far, with one ``cache`` dictionary for the
whole watch so that per-frame work (extraction, identification, plate solutions) is not
redone, and ``result.json`` is rewritten atomically.  The running solution is handed to an
``on_update`` callback (the CLI prints it); the first time σ falls to the target that is said.

Watching stops cleanly on Ctrl-C (``KeyboardInterrupt``), when ``stop`` (a
:class:`threading.Event`) is set, or after ``idle_s`` seconds without a new frame.  The
result file is only ever replaced as a whole, so an interrupt never leaves half of it.
"""
from __future__ import annotations

import logging
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from ._io import FRAME_SUFFIXES  # the frame file endings dzc solve takes from a folder
from .errors import DzcError, SessionError

__all__ = ["WatchUpdate", "WatchSummary", "FrameWatcher", "is_temporary_name", "frame_is_complete", "watch"]

log = logging.getLogger("dzc")


#: name parts that mark a file still being written or copied
TEMPORARY_MARKERS = (".part", ".tmp", ".partial", ".crdownload", ".filepart", ".temp", ".download", ".inprogress")


def is_temporary_name(name: str) -> bool:
    """True for names a writer uses while a file is incomplete (``f01.fits.part``, ``.f01.fits``,
    ``f01.fits.tmp123``, ``~f01.fits``, ``f01.fits~``) and for names that are not frame names."""
    low = name.lower()
    if low.startswith((".", "~")) or low.endswith("~"):
        return True
    if any(m in low for m in TEMPORARY_MARKERS):
        return True
    return not low.endswith(FRAME_SUFFIXES)


def frame_is_complete(path: str | os.PathLike) -> bool:
    """True when the FITS file at ``path`` opens and holds all the data its headers announce.

    Reads the headers, checks that the file is at least as long as the end of the image data
    of the image HDU, and reads that data (with astropy's truncation warnings turned into a
    "no").  Never raises for a damaged or partial file: it returns False.
    """
    from astropy.io import fits

    p = Path(path)
    try:
        size = p.stat().st_size
        if size < 2880:
            return False
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # "File may have been truncated" and the like
            with fits.open(p, memmap=False, lazy_load_hdus=False) as hdul:
                image = None
                for hdu in hdul:
                    if isinstance(hdu, (fits.PrimaryHDU, fits.ImageHDU, fits.CompImageHDU)) \
                            and hdu.header.get("NAXIS", 0) > 0:
                        image = hdu
                        break
                if image is None:
                    return False
                info = image.fileinfo() or {}
                loc, span = info.get("datLoc"), info.get("datSpan")
                if isinstance(image, fits.CompImageHDU):
                    nbytes = span or 0
                else:
                    nbytes = abs(int(image.header["BITPIX"])) // 8
                    for k in range(1, int(image.header["NAXIS"]) + 1):
                        nbytes *= int(image.header[f"NAXIS{k}"])
                if loc is None or size < loc + nbytes:
                    return False
                data = image.data
                return data is not None and data.size > 0
    except Exception:  # noqa: BLE001 - any failure to open means "not (yet) a complete frame"
        return False


@dataclass
class WatchUpdate:
    """One new solution of the running session (handed to ``on_update``)."""

    n_frames: int
    n_pairs: int
    new_pair: tuple[str, str]
    result: dict                      #: the result dictionary (docs/result.md)
    sigma_arcsec: float               #: max(σ latitude, σ longitude)
    converged: bool                   #: σ ≤ target now
    first_converged: bool             #: and this is the first update for which it is
    elapsed_s: float                  #: since the watch started
    solve_s: float                    #: time taken by this solution
    latency_s: float = math.nan       #: from the newest frame's taking (complete on disk) to this solution


@dataclass
class WatchSummary:
    """What :func:`watch` did: why it stopped, the frames taken, the last solution."""

    reason: str                       #: "idle", "interrupted", "stopped" or "max-frames"
    frames: list[Path] = field(default_factory=list)
    ignored: dict[str, str] = field(default_factory=dict)  #: file name -> why it was not used
    n_pairs: int = 0
    n_solutions: int = 0
    result: dict | None = None
    out: Path | None = None
    converged_after_pairs: int | None = None
    elapsed_s: float = 0.0
    #: per frame taken: seconds from its taking (complete on disk, two polls alike) until its
    #: stars were measured and identified and, when it completed a pair, the result rewritten
    latency_s: dict[str, float] = field(default_factory=dict)


class FrameWatcher:
    """Polls a folder and reports the frames that have become complete (see module doc).

    Each call of :meth:`poll` returns the new complete frames, sorted by name.  Files that
    are stable but not valid frames are reported once through ``ignored`` (name → reason)
    and are looked at again only if they change.
    """

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        self._seen: dict[str, tuple[int, int]] = {}   # name -> (size, mtime_ns) at the last poll
        self._taken: set[str] = set()
        self._rejected: dict[str, tuple[int, int]] = {}
        self.ignored: dict[str, str] = {}

    def _listing(self) -> dict[str, tuple[int, int]]:
        out = {}
        try:
            entries = list(os.scandir(self.directory))
        except FileNotFoundError:
            raise SessionError("folder does not exist (any more)", path=self.directory) from None
        for e in entries:
            if is_temporary_name(e.name):
                continue
            try:
                if not e.is_file():
                    continue
                st = e.stat()
            except FileNotFoundError:  # renamed away between listing and stat
                continue
            out[e.name] = (st.st_size, st.st_mtime_ns)
        return out

    def poll(self) -> list[Path]:
        from .frames import read_frame_info

        now = self._listing()
        ready = []
        for name, sig in sorted(now.items()):
            if name in self._taken:
                continue
            if self._rejected.get(name) == sig:
                continue
            if self._seen.get(name) != sig:
                continue  # new or still growing: look again at the next poll
            path = self.directory / name
            if not frame_is_complete(path):
                # stable over two polls but not complete FITS: a writer paused, or a bad file.
                # Say so once; look again when it changes.
                self._rejected[name] = sig
                self.ignored[name] = "not a complete FITS file (yet)"
                log.debug("%s: stable but not a complete FITS file; waiting for it to change", name)
                continue
            try:
                read_frame_info(path)
            except DzcError as exc:
                self._rejected[name] = sig
                self.ignored[name] = exc.message
                log.warning("ignored %s", exc)
                continue
            self._taken.add(name)
            self.ignored.pop(name, None)
            ready.append(path)
        self._seen = now
        return ready


def _result_dict(result: Any) -> dict:
    if isinstance(result, dict):
        return result
    to_dict = getattr(result, "to_dict", None)
    if to_dict is None:
        raise TypeError(f"solve returned {type(result).__name__}, which has no to_dict()")
    return to_dict()


#: a watch converges only with at least this many pairs: σ from fewer rests on the prior
MIN_CONVERGED_PAIRS = 3


def _latest_session(paths, **kw):
    """The default solver: :func:`dzc.solve.solve_sessions` on the frames so far, the last
    set-up (a new one begins after a gap or a move: the operator's current station)."""
    from .solve import solve_sessions

    return solve_sessions(paths, **kw)[-1]


def _sigma(res: dict) -> float:
    vals = [res.get("sigma_latitude_arcsec"), res.get("sigma_longitude_arcsec")]
    vals = [float(v) for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool)]
    return max(vals) if vals else math.inf


def watch(directory: str | os.PathLike, settings=None, *, out: str | os.PathLike | None = None,
          target_sigma_arcsec: float = 0.1, idle_s: float | None = None, poll_s: float = 1.0,
          stop: Any = None, on_update: Callable[[WatchUpdate], None] | None = None,
          on_frame: Callable[[Path, int, int], None] | None = None,
          on_processed: Callable[[Path, float, bool], None] | None = None,
          solve: Callable[..., Any] | None = None, max_frames: int | None = None,
          solve_kwargs: dict | None = None, learn_defects: bool | None = None, **overrides) -> WatchSummary:
    """Watch ``directory`` for frames and keep the station's solution up to date.

    Parameters
    ----------
    directory:
        The folder the capture program writes frames into (it must exist).
    settings:
        The :class:`dzc.solve.SolveSettings` of the solutions (default: its defaults with the
        instrument's cached defect map, ``defects="cache"``: the per-frame work is then never
        redone as frames arrive; docs/extract.md).  Further keyword arguments are settings
        fields replacing those (``catalog=…``, ``plate_model=…``, ``fill=…``).
    out:
        The result file, rewritten atomically after each new opposite pair (default
        ``directory/result.json``).
    target_sigma_arcsec:
        The σ (max of latitude and longitude, arcsec) at which the station counts as
        converged, with at least :data:`MIN_CONVERGED_PAIRS` pairs used (σ from fewer pairs
        rests on the a-priori per-pair σ); the first update that reaches it has
        ``first_converged`` set.
    idle_s:
        Stop after this many seconds without a new frame (``None``: never); the time spent
        solving does not count.
    poll_s:
        Seconds between two looks at the folder.  A frame is taken at the second poll
        that finds it unchanged.
    stop:
        A :class:`threading.Event`; setting it stops the watch at the next poll.
    on_update:
        Called with a :class:`WatchUpdate` after each new solution.
    on_frame:
        Called as ``on_frame(path, n_frames, n_pairs)`` for each frame taken.
    on_processed:
        Called as ``on_processed(path, latency_s, solved)`` once a frame's work is done:
        ``latency_s`` from its taking to then (its stars measured and identified, and when
        ``solved`` the result rewritten with it); also in ``WatchSummary.latency_s``.  With
        the default solver each frame is measured as it arrives (:func:`dzc.solve.prepare_frames`),
        so the solution after a new pair has only that frame to measure.
    solve:
        The solver (default: :func:`dzc.solve.solve_sessions`, its last set-up); called as
        ``solve(paths, settings=settings, cache=cache, **solve_kwargs)`` (and ``defect_map=``
        once the first solution gave one).
    max_frames:
        Stop after this many frames were taken (for tests and replays).
    solve_kwargs:
        Further keyword arguments for the solver (``workers=…``).
    learn_defects:
        At the end, build this session's defect map and keep it as the instrument's for the
        next night (default: True with the default solver, at least 5 frames).

    Returns a :class:`WatchSummary`.  Solutions that fail (a :class:`DzcError`) are logged
    and the watch goes on; an existing result file is then left as it was.
    """
    from .solve import SolveSettings

    directory = Path(directory)
    if not directory.is_dir():
        raise SessionError("not a folder (dzc watch needs the folder the frames are written into)",
                           path=directory)
    if poll_s <= 0:
        raise ValueError("poll_s must be > 0")
    settings = (settings if settings is not None else SolveSettings(defects="cache")).replace(**overrides)
    live = _LiveSession(solve=solve or _latest_session, settings=settings, solve_kwargs=dict(solve_kwargs or {}),
                        target=target_sigma_arcsec, on_update=on_update, on_frame=on_frame, on_processed=on_processed,
                        summary=WatchSummary(reason="stopped", out=Path(out) if out is not None else directory / "result.json"))
    watcher = FrameWatcher(directory)
    try:
        live.summary.reason = _poll_loop(watcher, live, stop=stop, idle_s=idle_s, poll_s=poll_s, max_frames=max_frames)
    except KeyboardInterrupt:
        live.summary.reason = "interrupted"
    if (solve is None if learn_defects is None else learn_defects) and len(live.infos) >= 5:
        _keep_defect_map(live.infos)
    summary = live.summary
    summary.ignored.update({k: v for k, v in watcher.ignored.items() if k not in summary.ignored})
    summary.elapsed_s = time.monotonic() - live.t0
    return summary


def _poll_loop(watcher: FrameWatcher, live: "_LiveSession", *, stop, idle_s, poll_s, max_frames) -> str:
    """Look at the folder until a reason to stop; returns it ("stopped", "idle", "max-frames")."""
    while True:
        if stop is not None and stop.is_set():
            return "stopped"
        new = live.take(watcher.poll())
        if new:
            live.new_frames(new)
            if max_frames is not None and len(live.summary.frames) >= max_frames:
                return "max-frames"
        if idle_s is not None and time.monotonic() - live.last_new >= idle_s:
            return "idle"
        if stop is not None:
            if stop.wait(poll_s):
                return "stopped"
        else:
            time.sleep(poll_s)


def _keep_defect_map(infos) -> None:
    """The live solutions used the instrument's defect map; keep this night's for the next."""
    try:
        from .solve import learn_defects as learn

        learn(infos)
    except (DzcError, OSError) as exc:
        log.info("defect map not updated: %s", exc)


@dataclass
class _LiveSession:
    """The running session of :func:`watch`: the frames so far, their pairs, the last solution."""

    solve: Callable[..., Any]
    settings: Any
    solve_kwargs: dict
    target: float
    on_update: Callable | None
    on_frame: Callable | None
    on_processed: Callable | None
    summary: WatchSummary
    infos: list = field(default_factory=list)
    taken_at: dict = field(default_factory=dict)   # path -> time.monotonic() when taken
    cache: dict = field(default_factory=dict)
    live_map: Any = None
    known_pairs: set = field(default_factory=set)
    converged: bool = False
    t0: float = field(default_factory=time.monotonic)
    last_new: float = 0.0

    def __post_init__(self):
        self.last_new = self.t0

    def take(self, paths: list[Path]) -> list[Path]:
        """Read the new frames' headers; returns the paths polled (those that vanished are ignored)."""
        from .frames import read_frame_info

        for path in paths:
            try:
                self.infos.append(read_frame_info(path))
            except DzcError as exc:  # vanished or changed between poll and here
                self.summary.ignored[path.name] = exc.message
                log.warning("ignored %s", exc)
                continue
            self.summary.frames.append(path)
            self.last_new = self.taken_at[path] = time.monotonic()
        return paths

    def new_frames(self, new: list[Path]) -> None:
        """The pairs with the new frames; a new solution when one of them is new."""
        from .frames import pair_frames

        infos = self.infos
        infos.sort(key=lambda f: (f.t_mid.jd1, f.t_mid.jd2, f.name))
        pairs = pair_frames(infos)
        names = {(infos[i].name, infos[j].name) for i, j in pairs}
        fresh = sorted(names - self.known_pairs)
        for path in new:
            if path in self.summary.frames and self.on_frame is not None:
                self.on_frame(path, len(infos), len(pairs))
            log.debug("frame %s taken (%d frames, %d pairs)", path.name, len(infos), len(pairs))
        self.known_pairs = names
        self.summary.n_pairs = len(pairs)
        taken = [p for p in new if p in self.taken_at]
        self.prepare(taken)
        if fresh:
            self.solve_now(fresh[-1], len(pairs), latest=taken[-1] if taken else None)
            self.last_new = time.monotonic()  # solving time is not idle time
        now = time.monotonic()
        for path in taken:
            lat = now - self.taken_at.pop(path)
            self.summary.latency_s[path.name] = lat
            if self.on_processed is not None:
                self.on_processed(path, lat, bool(fresh))

    def prepare(self, paths: list[Path]) -> None:
        """The new frames' per-frame work now, into the watch's cache (default solver only: a
        custom one has its own)."""
        if self.solve is not _latest_session or not paths:
            return
        from .solve import prepare_frames

        by_path = {f.path: f for f in self.infos}
        try:
            dm = prepare_frames([by_path[p] for p in paths if p in by_path], self.settings, cache=self.cache,
                                defect_map=self.live_map)
        except DzcError as exc:   # a session problem (catalogue, EOP): the solution will say it
            log.debug("per-frame work of %s not done ahead: %s", ", ".join(p.name for p in paths), exc)
            return
        if self.live_map is None:
            self.live_map = dm

    def solve_now(self, new_pair: tuple[str, str], n_pairs: int, latest: Path | None = None) -> None:
        """Solve the frames so far, rewrite the result file and tell ``on_update``."""
        from ._io import write_json_atomic

        t1 = time.monotonic()
        kw = dict(self.solve_kwargs)
        if self.live_map is not None:
            kw["defect_map"] = self.live_map   # one map all night: the per-frame work stays cached
        try:
            # the default solver takes the headers read when the frames were taken, not read again
            frames = list(self.infos) if self.solve is _latest_session else [f.path for f in self.infos]
            out_ = self.solve(frames, settings=self.settings, cache=self.cache, **kw)
            if self.live_map is None:
                self.live_map = getattr(out_, "defect_map", None)
            res = _result_dict(out_)
        except DzcError as exc:
            log.warning("solution not updated after %s: %s", " + ".join(new_pair), exc)
            return
        write_json_atomic(self.summary.out, res)
        s = self.summary
        s.result, s.n_solutions = res, s.n_solutions + 1
        sig = _sigma(res)
        now_conv = sig <= self.target and res.get("pairs_used", n_pairs) >= MIN_CONVERGED_PAIRS
        first = now_conv and not self.converged
        if first:
            s.converged_after_pairs = n_pairs
        self.converged = self.converged or now_conv
        if self.on_update is not None:
            self.on_update(WatchUpdate(
                n_frames=len(self.infos), n_pairs=n_pairs, new_pair=new_pair, result=res, sigma_arcsec=sig,
                converged=now_conv, first_converged=first, elapsed_s=time.monotonic() - self.t0,
                solve_s=time.monotonic() - t1,
                latency_s=time.monotonic() - self.taken_at[latest] if latest in self.taken_at else math.nan))
