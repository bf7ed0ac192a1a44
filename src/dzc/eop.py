"""Earth orientation parameters (UT1−UTC and polar motion), offline.

The tables are the IERS ``finals2000A`` file bundled with the ``astropy-iers-data`` package
(IERS Bulletin B values where final, Bulletin A values and predictions after that) or a user's
own ``finals2000A`` file; nothing is ever downloaded.  Where an epoch falls on predicted values
the result says so (``EOP.predicted``); beyond the table's end astropy would silently hold the
last values — here that is refused with :class:`~dzc.errors.EOPError` unless
``allow_extrapolation=True`` (CLI: ``--allow-eop-extrapolation``), and then flagged.
"""
from __future__ import annotations

import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._io import WARNINGS_LOCK
from .errors import EOPError
from .geometry import RAD_PER_ARCSEC

__all__ = ["EOP", "EarthOrientation", "default_earth_orientation"]

_TABLES: dict = {}
#: :meth:`EarthOrientation.at` keeps the values of this many scalar epochs (then starts afresh)
_MEMO_SIZE = 4096
_LOCK = threading.Lock()


@dataclass(frozen=True)
class EOP:
    """Earth orientation at one or more epochs.

    ``dut1_s`` = UT1 − UTC (s); ``xp_rad``, ``yp_rad`` = polar motion (rad), IERS convention.
    ``predicted`` is True when any epoch falls on predicted (Bulletin A prediction) values;
    ``extrapolated`` when any lies beyond the table and the last values were held.
    """

    dut1_s: np.ndarray | float
    xp_rad: np.ndarray | float
    yp_rad: np.ndarray | float
    predicted: bool
    source: str
    extrapolated: bool = False


def _iers_quiet():
    from astropy.utils import iers

    iers.conf.auto_download = False
    iers.conf.auto_max_age = None
    return iers


def _load(path: Path | None):
    """The astropy IERS_A table of ``path`` (None: astropy-iers-data's bundled one), cached."""
    iers = _iers_quiet()
    key = None if path is None else str(Path(path).resolve())
    with _LOCK:
        if key in _TABLES:
            return _TABLES[key]
        if path is None:
            import astropy_iers_data

            file = iers.IERS_A_FILE
            source = f"astropy-iers-data {getattr(astropy_iers_data, '__version__', '?')} finals2000A (IERS A/B)"
        else:
            file = str(path)
            p = Path(path)
            if not p.exists():
                raise EOPError("EOP file not found", path=path)
            if p.is_dir():
                raise EOPError("is a folder, not an IERS finals2000A file", path=path)
            source = f"IERS finals2000A file {p.name}"
        table = _cached_table(file)
        if table is None:
            try:
                table = iers.IERS_A.open(file)
            except Exception as exc:  # astropy raises various errors for a malformed file
                msg = " ".join(str(exc).split())[:160]
                raise EOPError(f"not a readable IERS finals2000A file ({type(exc).__name__}: {msg})",
                               path=file) from None
            _store_table(file, table)
        if len(table) == 0:
            raise EOPError("the IERS table has no rows with UT1-UTC", path=file)
        _TABLES[key] = (table, source)
        return table, source


def _table_cache_file(file) -> Path | None:
    """Where the parsed table of ``file`` is kept: ``$DZC_CACHE_DIR/eop/<name>-<hash>.pickle``,
    the hash of the file's path, size and modification time and of astropy's version (parsing
    the 3.4 MB finals2000A text with astropy.io.ascii costs ~0.5-1 s of every solve's start-up;
    the pickle loads in ~10 ms)."""
    import hashlib

    import astropy

    from .catalog import cache_dir

    try:
        st = Path(file).stat()
    except OSError:
        return None
    key = f"{Path(file).resolve()}|{st.st_size}|{st.st_mtime_ns}|{astropy.__version__}"
    return cache_dir() / "eop" / f"{Path(file).name}-{hashlib.sha1(key.encode()).hexdigest()[:16]}.pickle"


def _cached_table(file):
    """The cached parse of ``file`` (an astropy IERS_A table written by :func:`_store_table`), or
    None when there is none or it cannot be read."""
    import pickle

    path = _table_cache_file(file)
    if path is None or not path.is_file():
        return None
    try:
        with open(path, "rb") as fh:
            table = pickle.load(fh)   # dzc's own cache folder, written by _store_table
    except Exception:   # a truncated or foreign file: parse the text again
        return None
    iers = _iers_quiet()
    return table if isinstance(table, iers.IERS_A) and len(table) else None


def _store_table(file, table) -> None:
    import pickle

    from ._io import OutputError, atomic_open

    path = _table_cache_file(file)
    if path is None:
        return
    try:
        with atomic_open(path, "wb", mkdir=True) as fh:
            pickle.dump(table, fh, protocol=pickle.HIGHEST_PROTOCOL)
    except (OSError, OutputError, pickle.PicklingError):
        pass   # no cache (a full or read-only cache folder): the next process parses the file again


class EarthOrientation:
    """Offline Earth orientation from IERS tables.

    Parameters
    ----------
    eop_file : path or None
        A user's IERS ``finals2000A`` file (e.g. ``finals2000A.all`` or ``.data``); None uses the
        table bundled with ``astropy-iers-data``.
    allow_extrapolation : bool
        Beyond the table's last date, hold the last values (flagged ``extrapolated``) instead
        of raising :class:`~dzc.errors.EOPError`.
    """

    def __init__(self, eop_file=None, allow_extrapolation: bool = False):
        self.eop_file = None if eop_file is None else Path(eop_file)
        self.allow_extrapolation = bool(allow_extrapolation)
        self.table, self.source = _load(self.eop_file)
        from astropy.time import Time

        mjd = np.asarray(self.table["MJD"].to_value("d"), dtype=float)
        self.first_mjd, self.last_mjd = float(mjd[0]), float(mjd[-1])
        self.first_date = Time(self.first_mjd, format="mjd", scale="utc")
        self.last_date = Time(self.last_mjd, format="mjd", scale="utc")
        iers = _iers_quiet()
        # first predicted row (None when the table has no predictions)
        flags = np.asarray(self.table["UT1Flag"]) if "UT1Flag" in self.table.colnames else None
        pred = np.flatnonzero(flags == "P") if flags is not None else np.zeros(0, int)
        self.predicted_from = Time(mjd[pred[0]], format="mjd", scale="utc") if len(pred) else None
        self._iers = iers
        self._memo: dict = {}    # (scale, jd1, jd2, allow_extrapolation) of a scalar epoch → its EOP (at)

    def __repr__(self) -> str:
        return (f"<EarthOrientation {self.source}: {self.first_date.iso[:10]} .. {self.last_date.iso[:10]}"
                f"{', extrapolation allowed' if self.allow_extrapolation else ''}>")

    def at(self, t_utc) -> EOP:
        """UT1−UTC and polar motion at ``t_utc`` (astropy ``Time``, scalar or array).

        The values of a scalar epoch are kept (a solve asks for each frame's epoch two or three
        times, and astropy's table interpolation costs ~3 ms of Python a call)."""
        from astropy.time import Time

        t = t_utc if isinstance(t_utc, Time) else Time(t_utc, scale="utc")
        key = (t.scale, float(t.jd1), float(t.jd2), self.allow_extrapolation) if np.ndim(t.jd1) == 0 else None
        hit = self._memo.get(key) if key is not None else None
        if hit is not None:
            return hit
        out = self._at(t)
        if key is not None:
            if len(self._memo) >= _MEMO_SIZE:
                self._memo.clear()
            self._memo[key] = out
        return out

    def _at(self, t) -> EOP:
        import erfa

        iers = self._iers
        with WARNINGS_LOCK, warnings.catch_warnings():
            warnings.simplefilter("ignore", erfa.ErfaWarning)  # "dubious year" past the leap-second table
            dut1, st1 = self.table.ut1_utc(t, return_status=True)
            xp, yp, st2 = self.table.pm_xy(t, return_status=True)

        def iso():
            with WARNINGS_LOCK, warnings.catch_warnings():
                warnings.simplefilter("ignore", erfa.ErfaWarning)
                return np.atleast_1d(t.utc.iso)
        st1, st2 = np.asarray(st1), np.asarray(st2)
        before = (st1 == iers.TIME_BEFORE_IERS_RANGE) | (st2 == iers.TIME_BEFORE_IERS_RANGE)
        beyond = (st1 == iers.TIME_BEYOND_IERS_RANGE) | (st2 == iers.TIME_BEYOND_IERS_RANGE)
        if before.any():
            first_bad = iso()[int(np.argmax(np.atleast_1d(before)))]
            raise EOPError(f"epoch {first_bad} UTC is before the Earth orientation table "
                           f"(first date {self.first_date.iso[:10]}, {self.source})", path=self.eop_file)
        if beyond.any() and not self.allow_extrapolation:
            first_bad = iso()[int(np.argmax(np.atleast_1d(beyond)))]
            raise EOPError(f"epoch {first_bad} UTC is beyond the end of the Earth orientation table ("
                           f"{self.last_date.iso[:10]}, {self.source}); pass --allow-eop-extrapolation "
                           f"to hold the last values, or --eop FILE with a newer IERS finals2000A file",
                           path=self.eop_file)
        predicted = bool(np.any((st1 == iers.FROM_IERS_A_PREDICTION) | (st2 == iers.FROM_IERS_A_PREDICTION))
                         or beyond.any())
        source = self.source + (" (extrapolated: last values held)" if beyond.any() else "")
        as_out = float if np.ndim(t.jd1) == 0 else np.asarray
        return EOP(
            dut1_s=as_out(dut1.to_value("s")),
            xp_rad=as_out(xp.to_value("arcsec") * RAD_PER_ARCSEC),
            yp_rad=as_out(yp.to_value("arcsec") * RAD_PER_ARCSEC),
            predicted=predicted,
            source=source,
            extrapolated=bool(beyond.any()),
        )


_DEFAULT: dict = {}


def default_earth_orientation(allow_extrapolation: bool = False) -> EarthOrientation:
    """A shared :class:`EarthOrientation` on the bundled tables."""
    key = bool(allow_extrapolation)
    if key not in _DEFAULT:
        _DEFAULT[key] = EarthOrientation(None, allow_extrapolation=key)
    return _DEFAULT[key]
