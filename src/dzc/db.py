"""The station database: one SQLite file with the results of a survey.

Tables (schema version :data:`SCHEMA_VERSION`, see ``docs/batch.md``):

``schema_version``
    one row, the version of this schema.
``stations``
    one row per station name, with the latest geodetic (GNSS) position φ, λ, h of its
    sessions (degrees, east-positive longitude, metres above the ellipsoid).
``sessions``
    one row per (session folder, settings hash): status ``ok`` or ``failed`` (with the error
    line), the station's astronomical Φ, Λ (degrees), σ's (arcsec; σ of longitude is of Λ·cos Φ,
    i.e. an arc), ξ, η (arcsec; NULL when the result has none), software version, catalogue,
    plate model, the inputs' checksum, the settings hash, started/finished times (UTC ISO 8601),
    the full ``result.json`` (docs/result.md) as text, and (since schema version 2) what the
    result's σ rests on: ``sigma_arcsec`` (pooled σ, if the result has one), ``pairs_used``,
    ``pairs_total``, ``frames_total``, ``frames_dropped``, ``n_warnings`` and ``warnings``
    (the result's warnings as a JSON list of strings); see :func:`result_quality`.
``pairs``, ``frames``
    the per-pair and per-frame lines of the result, referring to their session (deleted with it).
``sessions`` columns since schema version 4: ``model_xi_arcsec``, ``model_eta_arcsec``,
``model_name`` (the gravity-field model at the station, docs/geoid.md; NULL without it).
``leases`` (since schema version 3)
    one row per (session folder, settings hash) that a ``dzc batch`` run is solving now: the
    run (``owner``, ``host:pid:random``), when it claimed it and when the claim expires unless
    renewed (``claimed_utc``, ``expires_utc``).  See :meth:`StationDB.claim_session`.

Session results are written only in :meth:`StationDB.record_session`, one transaction per
session, by the batch client; readers never see a half-written session.  Several batch runs may
share one file: a run claims a session (:meth:`StationDB.claim_session`) before solving it, in
the same transaction that checks that no other live run holds it and that it is not solved yet,
so every session is solved once.  The file is in WAL mode so that ``dzc db show`` can read while
a batch writes.

A file of an older schema version is upgraded in place when opened (``ALTER TABLE ... ADD
COLUMN``, the new columns filled from the stored ``result_json``; ``CREATE TABLE leases``), in
one transaction.
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import math
import os
import sqlite3
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from ._io import atomic_write_text, strict_json
from .errors import DzcError
from .geometry import wrap_deg

log = logging.getLogger("dzc")

#: version of the schema written by this module; a file with a newer version is refused
SCHEMA_VERSION = 4

#: seconds a batch run's claim (lease) on a session lasts unless renewed (dzc.batch renews it
#: every LEASE_S / 5 while the run is alive); an expired claim may be taken over by another run
LEASE_S = 300.0

#: a session whose σ rests on fewer used pairs than this is flagged ("σ from few pairs")
FEW_PAIRS = 3

#: columns of ``sessions`` added by schema version 2 (name, SQL type), from :func:`result_quality`
_V2_COLUMNS = [
    ("sigma_arcsec", "REAL"), ("pairs_used", "INTEGER"), ("pairs_total", "INTEGER"),
    ("frames_total", "INTEGER"), ("frames_dropped", "INTEGER"), ("n_warnings", "INTEGER"),
    ("warnings", "TEXT"),
]

#: the columns added in schema version 4: the gravity-field model's deflection at the station
#: (the result's model_xi_arcsec, model_eta_arcsec, model_name; docs/geoid.md)
_V4_COLUMNS = [("model_xi_arcsec", "REAL"), ("model_eta_arcsec", "REAL"), ("model_name", "TEXT")]


def _model_params(result: dict | None) -> tuple:
    r = result if isinstance(result, dict) else {}
    name = r.get("model_name")
    return _num(r.get("model_xi_arcsec")), _num(r.get("model_eta_arcsec")), (str(name) if name is not None else None)


#: the table of schema version 3: which batch run is solving which session, until when
_LEASES_TABLE = """
CREATE TABLE IF NOT EXISTS leases (
    path TEXT NOT NULL,
    settings_hash TEXT NOT NULL,
    owner TEXT NOT NULL,
    claimed_utc TEXT NOT NULL,
    expires_utc TEXT NOT NULL,
    PRIMARY KEY (path, settings_hash)
)"""

_SCHEMA = """
CREATE TABLE IF NOT EXISTS schema_version (
    version INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS stations (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    geodetic_latitude_deg REAL,
    geodetic_longitude_deg REAL,
    geodetic_height_m REAL,
    updated_utc TEXT
);
CREATE TABLE IF NOT EXISTS sessions (
    id INTEGER PRIMARY KEY,
    path TEXT NOT NULL,
    station_id INTEGER REFERENCES stations(id),
    epoch_utc TEXT,
    status TEXT NOT NULL CHECK (status IN ('ok', 'failed')),
    error TEXT,
    astronomical_latitude_deg REAL,
    astronomical_longitude_deg REAL,
    sigma_latitude_arcsec REAL,
    sigma_longitude_arcsec REAL,
    geodetic_latitude_deg REAL,
    geodetic_longitude_deg REAL,
    geodetic_height_m REAL,
    xi_arcsec REAL,
    eta_arcsec REAL,
    n_frames INTEGER,
    n_pairs_used INTEGER,
    software_version TEXT,
    catalog TEXT,
    plate_model TEXT,
    inputs_checksum TEXT NOT NULL,
    checksum_method TEXT NOT NULL,
    settings_hash TEXT NOT NULL,
    settings_json TEXT NOT NULL,
    started_utc TEXT,
    finished_utc TEXT,
    duration_s REAL,
    worker TEXT,
    result_json TEXT,
    sigma_arcsec REAL,
    pairs_used INTEGER,
    pairs_total INTEGER,
    frames_total INTEGER,
    frames_dropped INTEGER,
    n_warnings INTEGER,
    warnings TEXT,
    model_xi_arcsec REAL,
    model_eta_arcsec REAL,
    model_name TEXT,
    UNIQUE (path, settings_hash)
);
CREATE INDEX IF NOT EXISTS sessions_station ON sessions(station_id);
CREATE TABLE IF NOT EXISTS pairs (
    id INTEGER PRIMARY KEY,
    session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    idx INTEGER NOT NULL,
    frame_a TEXT,
    frame_b TEXT,
    astronomical_latitude_deg REAL,
    astronomical_longitude_deg REAL,
    axis_x_px REAL,
    axis_y_px REAL,
    tilt_correction_lat_arcsec REAL,
    tilt_correction_lon_arcsec REAL,
    used INTEGER
);
CREATE INDEX IF NOT EXISTS pairs_session ON pairs(session_id);
CREATE TABLE IF NOT EXISTS frames (
    id INTEGER PRIMARY KEY,
    session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    file TEXT NOT NULL,
    t_mid_utc TEXT,
    rotation_deg REAL,
    stars_detected INTEGER,
    stars_identified INTEGER,
    stars_filled INTEGER,
    rms_arcsec REAL,
    status TEXT,
    tilt_x_arcsec REAL,
    tilt_y_arcsec REAL
);
CREATE INDEX IF NOT EXISTS frames_session ON frames(session_id);
""" + _LEASES_TABLE + ";\n"

#: columns of ``dzc db export --format csv`` and of :meth:`StationDB.sessions` rows (the
#: columns of schema version 2 are at the end, so the older columns keep their positions)
EXPORT_COLUMNS = [
    "session_id", "station", "path", "status", "epoch_utc",
    "astronomical_latitude_deg", "astronomical_longitude_deg",
    "sigma_latitude_arcsec", "sigma_longitude_arcsec",
    "geodetic_latitude_deg", "geodetic_longitude_deg", "geodetic_height_m",
    "xi_arcsec", "eta_arcsec", "n_frames", "n_pairs_used",
    "software_version", "catalog", "plate_model", "inputs_checksum", "checksum_method",
    "settings_hash", "started_utc", "finished_utc", "duration_s", "worker", "error",
    "sigma_arcsec", "pairs_used", "pairs_total", "frames_total", "frames_dropped",
    "n_warnings", "warnings", "model_xi_arcsec", "model_eta_arcsec", "model_name",
]

#: separator of the warnings in one CSV cell
CSV_WARNING_SEPARATOR = " | "



@dataclass
class SessionRecord:
    """One finished session, as the batch client writes it to the database.

    ``result`` is the ``result.json`` dictionary (docs/result.md) for ``status == "ok"``; for
    a failed session it is ``None`` and ``error`` holds the one-line error message.
    """

    path: str
    station: str
    status: str
    inputs_checksum: str
    checksum_method: str
    settings_hash: str
    settings: dict
    result: dict | None = None
    error: str | None = None
    started_utc: str | None = None
    finished_utc: str | None = None
    duration_s: float | None = None
    worker: str | None = None
    n_frames: int | None = None
    extra: dict = field(default_factory=dict)


def utc_iso(t: float) -> str:
    """A POSIX time as the UTC ISO 8601 text of the database, ``2026-03-02T01:02:03.456789Z``
    (fixed width, so that the texts sort as the times)."""
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1e6):06d}Z"


def _num(value) -> float | None:
    """A finite float or None (JSON null, NaN and inf are stored as NULL)."""
    if value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _int(value) -> int | None:
    """An integer or None (bools, non-integral and non-finite numbers are None)."""
    if value is None or isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return int(v) if math.isfinite(v) and v == int(v) else None


def result_quality(result: dict | None) -> dict:
    """What a result's σ rests on: the schema-2 columns of its session row.

    ``pairs_used`` (the result's ``"pairs_used"``, else the pairs marked used),
    ``pairs_total`` (``len(result["pairs"])``), ``frames_total`` (``len(result["frames"])`` plus
    the damaged files of ``result["frames_skipped"]``), ``frames_dropped`` (frames whose
    ``status`` is not ``"ok"``, plus the skipped ones), ``warnings`` (list of
    strings), ``n_warnings``, ``sigma_arcsec`` (the pooled σ, if the result has one).
    A value the result does not give is None; everything is None for ``result=None``.
    """
    out: dict[str, Any] = {name: None for name, _ in _V2_COLUMNS}
    if not isinstance(result, dict):
        return out
    pairs = result.get("pairs")
    frames = result.get("frames")
    pairs = pairs if isinstance(pairs, list) else None
    frames = frames if isinstance(frames, list) else None
    skipped = result.get("frames_skipped")
    n_skipped = len(skipped) if isinstance(skipped, list) else 0
    used = _int(result.get("pairs_used"))
    if used is None and pairs is not None:
        used = sum(1 for p in pairs if isinstance(p, dict) and p.get("used", True))
    warnings = result.get("warnings")
    if isinstance(warnings, str):
        warnings = [warnings]
    elif isinstance(warnings, (list, tuple)):
        warnings = [str(w) for w in warnings]
    else:
        warnings = None
    out.update(
        sigma_arcsec=_num(result.get("sigma_arcsec")),
        pairs_used=used,
        pairs_total=None if pairs is None else len(pairs),
        frames_total=None if frames is None else len(frames) + n_skipped,
        frames_dropped=None if frames is None else n_skipped + sum(
            1 for f in frames if not isinstance(f, dict) or f.get("status") != "ok"),
        n_warnings=None if warnings is None else len(warnings),
        warnings=warnings,
    )
    return out


def _quality_params(result: dict | None) -> tuple:
    """:func:`result_quality` as SQL parameters in the order of :data:`_V2_COLUMNS`."""
    q = result_quality(result)
    return tuple(json.dumps(q[name]) if name == "warnings" and q[name] is not None else q[name]
                 for name, _ in _V2_COLUMNS)


def _catalog_name(result: dict | None, settings: dict) -> str | None:
    if result and isinstance(result.get("catalog"), dict):
        cat = result["catalog"]
        return cat.get("name") or cat.get("path")
    c = (settings.get("files") or {}).get("catalog", settings.get("catalog"))   # dzc.batch.batch_settings
    if isinstance(c, dict):
        return c.get("path") or ("dzc-default" if c.get("default") else None)
    return None if c is None else str(c)


class StationDB:
    """A station database file (SQLite).  Use as a context manager or call :meth:`close`.

    ``StationDB(path)`` creates the file and its schema if it does not exist;
    ``StationDB(path, create=False)`` requires an existing dzc database.
    Raises :class:`~dzc.errors.DzcError` naming the file if it is not a dzc database, has a
    newer schema, or cannot be opened.
    """

    def __init__(self, path: str | os.PathLike, *, create: bool = True, timeout_s: float = 30.0):
        self.path = Path(path)
        if not create and not self.path.is_file():
            raise DzcError("no such station database", path=self.path)
        if create and not self.path.parent.is_dir():
            raise DzcError("folder of the station database does not exist", path=self.path)
        try:
            self.conn = sqlite3.connect(str(self.path), timeout=timeout_s, isolation_level=None)
        except sqlite3.Error as exc:
            raise DzcError(f"cannot open the station database ({exc})", path=self.path) from None
        self.conn.row_factory = sqlite3.Row
        try:
            self.conn.execute("PRAGMA foreign_keys = ON")
            self._init_schema(create)
        except sqlite3.DatabaseError as exc:
            self.conn.close()
            raise DzcError(f"not a dzc station database ({exc})", path=self.path) from None

    # -- schema -------------------------------------------------------------------------------
    def _init_schema(self, create: bool) -> None:
        c = self.conn
        tables = {r[0] for r in c.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if "schema_version" in tables:
            row = c.execute("SELECT version FROM schema_version").fetchone()
            if row is None:
                raise DzcError("station database has an empty schema_version table", path=self.path)
            if row[0] > SCHEMA_VERSION:
                raise DzcError(
                    f"station database has schema version {row[0]}, this dzc reads up to "
                    f"{SCHEMA_VERSION}: upgrade dzc", path=self.path)
            self.schema_version = int(row[0])
            if "sessions" not in tables:
                raise DzcError("not a dzc station database (no sessions table)", path=self.path)
        elif tables:
            raise DzcError("not a dzc station database (no schema_version table)", path=self.path)
        elif not create:
            raise DzcError("not a dzc station database (empty file)", path=self.path)
        else:
            self.schema_version = SCHEMA_VERSION
        # WAL: readers (dzc db show) do not block the writer; one writer at a time.
        mode = c.execute("PRAGMA journal_mode = WAL").fetchone()[0]
        if str(mode).lower() != "wal":  # e.g. a file system without shared memory
            c.execute("PRAGMA journal_mode = DELETE")
        c.execute("PRAGMA synchronous = NORMAL" if str(mode).lower() == "wal" else "PRAGMA synchronous = FULL")
        if not tables:
            with self._transaction():
                for stmt in _SCHEMA.split(";"):
                    if stmt.strip():
                        c.execute(stmt)
                if c.execute("SELECT COUNT(*) FROM schema_version").fetchone()[0] == 0:
                    c.execute("INSERT INTO schema_version (version) VALUES (?)", (SCHEMA_VERSION,))
        elif self.schema_version < SCHEMA_VERSION:
            self._migrate()

    @contextlib.contextmanager
    def _transaction(self):
        """One write transaction (BEGIN IMMEDIATE: the write lock at once); rolled back on any error."""
        c = self.conn
        try:
            c.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:   # locked beyond the busy timeout, read-only, gone
            raise DzcError(f"cannot write the station database ({exc})", self.path) from None
        try:
            yield c
            c.execute("COMMIT")
        except BaseException:
            if c.in_transaction:
                c.execute("ROLLBACK")
            raise

    def _migrate(self) -> None:
        """Upgrade an older schema in place, in one transaction (another process may be doing
        the same: the version is read again under the write lock)."""
        c = self.conn
        old = self.schema_version
        try:
            with self._transaction():
                version = int(c.execute("SELECT version FROM schema_version").fetchone()[0])
                if version < 2:
                    self._add_columns(_V2_COLUMNS, _quality_params)
                if version < 3:
                    c.execute(_LEASES_TABLE)
                if version < 4:
                    self._add_columns(_V4_COLUMNS, _model_params)
                if version < SCHEMA_VERSION:
                    c.execute("UPDATE schema_version SET version = ?", (SCHEMA_VERSION,))
        except sqlite3.Error as exc:
            raise DzcError(f"cannot upgrade the station database from schema version {old} to "
                           f"{SCHEMA_VERSION} ({exc})", path=self.path) from None
        self.schema_version = SCHEMA_VERSION

    def _add_columns(self, columns, params) -> None:
        """ALTER TABLE sessions ADD the ``columns`` missing, filled from each stored result."""
        c = self.conn
        have = {r[1] for r in c.execute("PRAGMA table_info(sessions)")}
        for name, sql_type in columns:
            if name not in have:
                c.execute(f"ALTER TABLE sessions ADD COLUMN {name} {sql_type}")
        sets = ", ".join(f"{name} = ?" for name, _ in columns)
        ids = [r[0] for r in c.execute("SELECT id FROM sessions WHERE result_json IS NOT NULL ORDER BY id")]
        for sid in ids:  # one at a time: a result JSON can be a megabyte
            text = c.execute("SELECT result_json FROM sessions WHERE id = ?", (sid,)).fetchone()[0]
            try:
                res = json.loads(text)
            except (TypeError, ValueError):
                continue  # unreadable: the new columns stay NULL
            c.execute(f"UPDATE sessions SET {sets} WHERE id = ?", (*params(res), sid))

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> "StationDB":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- reading ------------------------------------------------------------------------------
    def lookup(self, path: str, settings_hash: str) -> sqlite3.Row | None:
        """The session row for (``path``, ``settings_hash``), or None."""
        return self.conn.execute(
            "SELECT * FROM sessions WHERE path = ? AND settings_hash = ?", (str(path), settings_hash)
        ).fetchone()

    def is_done(self, path: str, settings_hash: str, inputs_checksum: str) -> bool:
        """True if the session was solved (status ok) with these inputs and settings."""
        row = self.lookup(path, settings_hash)
        return row is not None and row["status"] == "ok" and row["inputs_checksum"] == inputs_checksum

    def sessions(self, *, latest: bool = False, status: str | None = None) -> list[dict]:
        """Session rows as dicts with the keys :data:`EXPORT_COLUMNS`, ordered by station, path.

        Unknown values are None; ``warnings`` is a list of strings (None if unknown, e.g. a
        failed session).

        ``latest=True`` keeps, for each session folder, only the most recently finished row
        (a survey reprocessed with other settings keeps the older rows too).
        ``status`` = ``"ok"`` or ``"failed"`` filters.
        """
        where, args = [], []
        if status is not None:
            where.append("s.status = ?")
            args.append(status)
        if latest:
            where.append(
                "s.id = (SELECT s2.id FROM sessions s2 WHERE s2.path = s.path"
                + (" AND s2.status = ?" if status is not None else "")
                + " ORDER BY s2.finished_utc DESC, s2.id DESC LIMIT 1)")
            if status is not None:
                args.append(status)
        sql = ("SELECT s.*, st.name AS station FROM sessions s LEFT JOIN stations st ON st.id = s.station_id"
               + (" WHERE " + " AND ".join(where) if where else "")
               + " ORDER BY st.name, s.path, s.finished_utc")
        out = []
        for r in self.conn.execute(sql, args):
            d = {k: r[k] for k in r.keys()}
            d["session_id"] = d.pop("id")
            w = d.get("warnings")
            if w is not None:
                try:
                    w = json.loads(w)
                except (TypeError, ValueError):
                    w = [str(w)]
                d["warnings"] = [str(x) for x in w] if isinstance(w, list) else [str(w)]
            out.append({k: d.get(k) for k in EXPORT_COLUMNS})
        return out

    def result(self, session_id: int) -> dict | None:
        """The full result.json dictionary of a session row (None for a failed session)."""
        row = self.conn.execute("SELECT result_json FROM sessions WHERE id = ?", (session_id,)).fetchone()
        if row is None or row[0] is None:
            return None
        return json.loads(row[0])

    def counts(self) -> dict[str, int]:
        """Number of rows per table and of ok / failed sessions."""
        c = self.conn
        out = {t: c.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
               for t in ("stations", "sessions", "pairs", "frames")}
        for s in ("ok", "failed"):
            out[s] = c.execute("SELECT COUNT(*) FROM sessions WHERE status = ?", (s,)).fetchone()[0]
        return out

    # -- writing ------------------------------------------------------------------------------
    def record_session(self, rec: SessionRecord, *, lease_owner: str | None = None) -> int:
        """Write one finished (ok or failed) session in ONE transaction; returns its row id.

        An existing row for the same (path, settings hash) is replaced together with its pairs
        and frames.  Either everything of the session is in the file or nothing is.
        ``lease_owner``: the run that claimed the session; its claim is released in the same
        transaction (so there is no moment with neither a claim nor a result).
        """
        if rec.status not in ("ok", "failed"):
            raise ValueError(f"status must be 'ok' or 'failed', not {rec.status!r}")
        res = rec.result if rec.status == "ok" else None
        if rec.status == "ok" and not isinstance(res, dict):
            raise ValueError("an ok session needs its result dictionary")
        with self._transaction():
            if lease_owner is not None:
                row = self.conn.execute("SELECT owner FROM leases WHERE path = ? AND settings_hash = ?",
                                        (rec.path, rec.settings_hash)).fetchone()
                if row is not None and row[0] != lease_owner:   # our claim expired and was taken over
                    log.warning("batch: %s was claimed by another run (%s) while this one solved it: "
                                "both results are the same inputs; the later write stands", rec.path, row[0])
            sid = self._write(rec, res)
            if lease_owner is not None:
                self.conn.execute("DELETE FROM leases WHERE path = ? AND settings_hash = ? AND owner = ?",
                                  (rec.path, rec.settings_hash, lease_owner))
            return sid

    def _write(self, rec: SessionRecord, res: dict | None) -> int:
        c = self.conn
        r = res or {}
        geo = (_num(r.get("geodetic_latitude_deg")), _num(r.get("geodetic_longitude_deg")),
               _num(r.get("geodetic_height_m")))
        c.execute("INSERT INTO stations (name) VALUES (?) ON CONFLICT(name) DO NOTHING", (rec.station,))
        if res is not None and geo[0] is not None and geo[1] is not None:
            c.execute(
                "UPDATE stations SET geodetic_latitude_deg = ?, geodetic_longitude_deg = ?, "
                "geodetic_height_m = ?, updated_utc = ? WHERE name = ?",
                (*geo, rec.finished_utc, rec.station))
        station_id = c.execute("SELECT id FROM stations WHERE name = ?", (rec.station,)).fetchone()[0]
        c.execute("DELETE FROM sessions WHERE path = ? AND settings_hash = ?", (rec.path, rec.settings_hash))
        pairs = r.get("pairs") or []
        frames = r.get("frames") or []
        n_frames = rec.n_frames if rec.n_frames is not None else (len(frames) if res else None)
        settings = rec.settings or {}
        cur = c.execute(
            "INSERT INTO sessions (path, station_id, epoch_utc, status, error, "
            "astronomical_latitude_deg, astronomical_longitude_deg, sigma_latitude_arcsec, "
            "sigma_longitude_arcsec, geodetic_latitude_deg, geodetic_longitude_deg, geodetic_height_m, "
            "xi_arcsec, eta_arcsec, n_frames, n_pairs_used, software_version, catalog, plate_model, "
            "inputs_checksum, checksum_method, settings_hash, settings_json, started_utc, finished_utc, "
            "duration_s, worker, result_json, " + ", ".join(name for name, _ in _V2_COLUMNS + _V4_COLUMNS)
            + ") VALUES (" + ",".join("?" * (28 + len(_V2_COLUMNS) + len(_V4_COLUMNS))) + ")",
            (
                rec.path, station_id, r.get("epoch_utc"), rec.status, rec.error,
                _num(r.get("astronomical_latitude_deg")), _num(r.get("astronomical_longitude_deg")),
                _num(r.get("sigma_latitude_arcsec")), _num(r.get("sigma_longitude_arcsec")),
                *geo,
                _num(r.get("xi_arcsec")), _num(r.get("eta_arcsec")),
                n_frames,
                sum(1 for p in pairs if p.get("used", True)) if res else None,
                r.get("software_version") or settings.get("software_version"),
                _catalog_name(res, settings),
                (r.get("settings") or {}).get("plate_model") or settings.get("plate_model"),
                rec.inputs_checksum, rec.checksum_method, rec.settings_hash,
                json.dumps(settings, sort_keys=True),
                rec.started_utc, rec.finished_utc, _num(rec.duration_s), rec.worker,
                None if res is None else json.dumps(strict_json(res), allow_nan=False),
                *_quality_params(res), *_model_params(res),
            ),
        )
        sid = cur.lastrowid
        c.executemany(
            "INSERT INTO pairs (session_id, idx, frame_a, frame_b, astronomical_latitude_deg, "
            "astronomical_longitude_deg, axis_x_px, axis_y_px, tilt_correction_lat_arcsec, "
            "tilt_correction_lon_arcsec, used) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
            [
                (sid, i, *(list(p.get("frames") or [None, None]) + [None, None])[:2],
                 _num(p.get("astronomical_latitude_deg")), _num(p.get("astronomical_longitude_deg")),
                 _num(p.get("axis_x_px")), _num(p.get("axis_y_px")),
                 _num(p.get("tilt_correction_lat_arcsec")), _num(p.get("tilt_correction_lon_arcsec")),
                 int(bool(p.get("used", True))))
                for i, p in enumerate(pairs)
            ],
        )
        c.executemany(
            "INSERT INTO frames (session_id, file, t_mid_utc, rotation_deg, stars_detected, "
            "stars_identified, stars_filled, rms_arcsec, status, tilt_x_arcsec, tilt_y_arcsec) "
            "VALUES (?,?,?,?,?,?,?,?,?,?,?)",
            [
                (sid, str(f.get("file")), f.get("t_mid_utc"), _num(f.get("rotation_deg")),
                 f.get("stars_detected"), f.get("stars_identified"), f.get("stars_filled"),
                 _num(f.get("rms_arcsec")), f.get("status"),
                 _num(f.get("tilt_x_arcsec")), _num(f.get("tilt_y_arcsec")))
                for f in frames
            ],
        )
        return sid

    # -- claims (leases) of the sessions being solved -----------------------------------------
    def claim_session(self, path: str, settings_hash: str, inputs_checksum: str, owner: str, *,
                      lease_s: float = LEASE_S, force: bool = False, since_utc: str | None = None,
                      owner_dead: Callable[[str], bool] | None = None) -> tuple[str, str | None]:
        """Claim a session for the batch run ``owner`` for ``lease_s`` seconds, in ONE write
        transaction that first checks that it is not solved yet and that no other live run
        holds it.  Returns ``(outcome, other run)``:

        * ``("done", None)``: a row for these inputs exists that counts as done: ``ok`` (unless
          ``force``), or ``ok``/``failed`` and finished at or after ``since_utc`` (the start of
          this run: another run just did it);
        * ``("busy", owner)``: another run holds a claim that has not expired (and
          ``owner_dead(owner)``, if given, is not True: e.g. a run known to have died);
        * ``("claimed", None)``: claimed; ``("claimed", owner)``: claimed, taking over the
          expired claim of that run (it crashed or hung).

        Timestamps are UTC ISO 8601 strings (:func:`utc_iso`), compared as text.
        """
        now = time.time()
        c = self.conn
        with self._transaction():
            row = c.execute("SELECT status, inputs_checksum, finished_utc FROM sessions "
                            "WHERE path = ? AND settings_hash = ?", (path, settings_hash)).fetchone()
            if row is not None and row["inputs_checksum"] == inputs_checksum and (
                    (row["status"] == "ok" and not force)
                    or (since_utc is not None and (row["finished_utc"] or "") >= since_utc)):
                return "done", None
            lease = c.execute("SELECT owner, expires_utc FROM leases WHERE path = ? AND settings_hash = ?",
                              (path, settings_hash)).fetchone()
            if (lease is not None and lease["owner"] != owner and lease["expires_utc"] > utc_iso(now)
                    and not (owner_dead is not None and owner_dead(lease["owner"]))):
                return "busy", lease["owner"]
            c.execute("INSERT OR REPLACE INTO leases (path, settings_hash, owner, claimed_utc, expires_utc) "
                      "VALUES (?, ?, ?, ?, ?)", (path, settings_hash, owner, utc_iso(now), utc_iso(now + lease_s)))
        taken_from = lease["owner"] if lease is not None and lease["owner"] != owner else None
        return "claimed", taken_from

    def renew_leases(self, owner: str, lease_s: float = LEASE_S) -> int:
        """Extend every claim of the run ``owner`` to ``lease_s`` seconds from now; returns how many."""
        with self._transaction():
            return self.conn.execute("UPDATE leases SET expires_utc = ? WHERE owner = ?",
                                     (utc_iso(time.time() + lease_s), owner)).rowcount

    def release_leases(self, owner: str) -> int:
        """Drop every claim of the run ``owner`` (at its end, or when it is interrupted); returns how many."""
        with self._transaction():
            return self.conn.execute("DELETE FROM leases WHERE owner = ?", (owner,)).rowcount

    def leases(self, *, live: bool = True) -> list[dict]:
        """The claims (``path``, ``settings_hash``, ``owner``, ``claimed_utc``, ``expires_utc``),
        by path; ``live=True``: only those not expired."""
        sql = "SELECT path, settings_hash, owner, claimed_utc, expires_utc FROM leases"
        args: tuple = ()
        if live:
            sql += " WHERE expires_utc > ?"
            args = (utc_iso(time.time()),)
        return [dict(r) for r in self.conn.execute(sql + " ORDER BY path", args)]

    # -- export -------------------------------------------------------------------------------
    def export_csv(self, *, latest: bool = True, status: str | None = None) -> str:
        """The sessions as CSV text (columns :data:`EXPORT_COLUMNS`; empty cell = unknown;
        the warnings of a session in one cell, joined with :data:`CSV_WARNING_SEPARATOR`)."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(EXPORT_COLUMNS)
        for row in self.sessions(latest=latest, status=status):
            w.writerow([_csv_cell(row[k]) for k in EXPORT_COLUMNS])
        return buf.getvalue()

    def export_geojson(self, *, latest: bool = True) -> dict:
        """The solved sessions as an RFC 7946 GeoJSON FeatureCollection (a dict).

        One Point Feature per ok session at the station's *geodetic* position
        ``[longitude_deg, latitude_deg]`` (WGS 84 / ITRS, east-positive; RFC 7946 §3.1.1 and
        §4), with properties station, path, epoch_utc, ξ, η and σ (arcsec), Φ, Λ (deg),
        height, software version, catalogue, plate model, settings hash.  Sessions without a
        geodetic position are left out.
        """
        props = [k for k in EXPORT_COLUMNS if k not in ("error",)]
        feats = []
        for row in self.sessions(latest=latest, status="ok"):
            lat, lon = row["geodetic_latitude_deg"], row["geodetic_longitude_deg"]
            if lat is None or lon is None:
                continue
            lon = wrap_deg(lon) if not -180.0 <= lon <= 180.0 else lon
            feats.append({
                "type": "Feature",
                "id": row["session_id"],
                "geometry": {"type": "Point", "coordinates": [round(lon, 9), round(lat, 9)]},
                "properties": {k: row[k] for k in props},
            })
        fc: dict[str, Any] = {"type": "FeatureCollection", "features": feats}
        if feats:
            xs = [f["geometry"]["coordinates"][0] for f in feats]
            ys = [f["geometry"]["coordinates"][1] for f in feats]
            fc["bbox"] = [min(xs), min(ys), max(xs), max(ys)]
        return fc


#: columns of the station export (``dzc db export --what stations``, docs/result.md "Stations")
STATION_COLUMNS = [
    "station", "n_sessions", "n_sessions_total", "epoch_first_utc", "epoch_last_utc",
    "geodetic_latitude_deg", "geodetic_longitude_deg", "geodetic_height_m", "geodetic_datum",
    "astronomical_latitude_deg", "astronomical_longitude_deg",
    "sigma_latitude_arcsec", "sigma_longitude_arcsec", "xi_arcsec", "eta_arcsec",
    "between_session_sigma_latitude_arcsec", "between_session_sigma_longitude_arcsec",
    "model_xi_arcsec", "model_eta_arcsec", "model_name", "error",
]
#: the geodetic positions are the frames' header positions (SITELAT/SITELONG/SITEELEV), as the
#: GNSS receiver gave them: dzc does not transform them
GEODETIC_DATUM = "as given by GNSS in the frame headers (SITELAT/SITELONG/SITEELEV); WGS 84 / ITRF assumed"


def station_summaries(db: "StationDB") -> list[dict]:
    """Each station of the database combined over its sessions (the latest ok row of each
    session folder) with :func:`dzc.station.combine_results`: ``[{"station": name,
    "combined": station dict or None, "error": None or the one-line reason}]``."""
    from .station import combine_results

    groups: dict[str, list[tuple[str, dict]]] = {}
    for row in db.sessions(latest=True, status="ok"):
        res = db.result(row["session_id"])
        if res is not None:
            groups.setdefault(row["station"] or "", []).append((row["path"], res))
    out = []
    for name in sorted(groups):
        paths = [p for p, _ in groups[name]]
        try:
            st = combine_results([r for _, r in groups[name]], names=paths)
            out.append({"station": name, "combined": st, "error": None})
        except DzcError as exc:
            out.append({"station": name, "combined": None, "error": exc.message})
    return out


def station_row(summary: dict) -> dict:
    """One station's export row (:data:`STATION_COLUMNS`)."""
    st = summary["combined"] or {}
    row = {k: st.get(k) for k in STATION_COLUMNS}
    row.update(station=summary["station"], error=summary["error"],
               n_sessions_total=len(st.get("sessions") or []) or None,
               geodetic_datum=GEODETIC_DATUM if st else None)
    return row


def export_stations_csv(db: "StationDB") -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(STATION_COLUMNS)
    for s in station_summaries(db):
        row = station_row(s)
        w.writerow([_csv_cell(row[k]) for k in STATION_COLUMNS])
    return buf.getvalue()


def export_stations_geojson(db: "StationDB") -> dict:
    """The combined stations as an RFC 7946 FeatureCollection: one Point per station at its
    geodetic [longitude, latitude], the :data:`STATION_COLUMNS` as properties."""
    feats = []
    for s in station_summaries(db):
        row = station_row(s)
        lat, lon = row["geodetic_latitude_deg"], row["geodetic_longitude_deg"]
        if lat is None or lon is None:
            continue
        lon = wrap_deg(lon) if not -180.0 <= lon <= 180.0 else lon
        feats.append({"type": "Feature", "id": row["station"],
                      "geometry": {"type": "Point", "coordinates": [round(lon, 9), round(lat, 9)]},
                      "properties": row})
    fc: dict[str, Any] = {"type": "FeatureCollection", "features": feats}
    if feats:
        xs = [f["geometry"]["coordinates"][0] for f in feats]
        ys = [f["geometry"]["coordinates"][1] for f in feats]
        fc["bbox"] = [min(xs), min(ys), max(xs), max(ys)]
    return fc


def format_stations(summaries: list[dict]) -> str:
    """The table of ``dzc db stations``."""
    head = f"{'station':<16} {'n':>3} {'Φ [deg]':>13} {'Λ [deg]':>14} {'ξ [″]':>8} {'η [″]':>8} {'σΦ':>6} {'σΛ':>6} {'τΦ':>6} {'τΛ':>6}"
    lines = [head]
    for s in summaries:
        st = s["combined"]
        if st is None:
            lines.append(f"{s['station']:<16} not combined: {s['error']}")
            continue

        def f(v, fmt):
            return format(v, fmt) if isinstance(v, (int, float)) else "—"
        lines.append(f"{s['station']:<16} {st['n_sessions']:>3} {f(st['astronomical_latitude_deg'], '13.7f')} "
                     f"{f(st['astronomical_longitude_deg'], '14.7f')} {f(st.get('xi_arcsec'), '+8.3f')} "
                     f"{f(st.get('eta_arcsec'), '+8.3f')} {f(st['sigma_latitude_arcsec'], '6.3f')} "
                     f"{f(st['sigma_longitude_arcsec'], '6.3f')} {f(st.get('between_session_sigma_latitude_arcsec'), '6.3f')} "
                     f"{f(st.get('between_session_sigma_longitude_arcsec'), '6.3f')}")
    return "\n".join(lines) + "\n"


def _csv_cell(v):
    if v is None:
        return ""
    if isinstance(v, list):
        return CSV_WARNING_SEPARATOR.join(" ".join(str(x).split()) for x in v)
    return v


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (:func:`dzc._io.atomic_write_text`, synced); the
    folder must exist."""
    path = Path(path)
    if not path.parent.is_dir():
        raise DzcError("output folder does not exist", path=path)
    atomic_write_text(path, text, fsync=True)


def export(db_path: str | os.PathLike, fmt: str, out: str | os.PathLike | None = None, *,
           latest: bool = True, what: str = "sessions") -> str:
    """Export a station database as ``csv`` or ``geojson`` text: its sessions, or (``what =
    "stations"``) its stations combined over their sessions; written atomically to ``out`` if
    given.  Returns the text."""
    with StationDB(db_path, create=False) as db:
        if what == "stations":
            text = export_stations_csv(db) if fmt == "csv" else \
                json.dumps(export_stations_geojson(db), indent=1, allow_nan=False) + "\n"
        elif fmt == "csv":
            text = db.export_csv(latest=latest)
        elif fmt == "geojson":
            text = json.dumps(db.export_geojson(latest=latest), indent=1, allow_nan=False) + "\n"
        else:
            raise DzcError(f"unknown export format {fmt!r} (csv or geojson)", path=db_path)
    if out is not None:
        write_text_atomic(out, text)
    return text


def _ratio(a, b) -> str:
    if a is None and b is None:
        return "-"
    return f"{'?' if a is None else a}/{'?' if b is None else b}"


def few_pairs(row: dict) -> bool:
    """True for a solved session row whose σ rests on fewer than :data:`FEW_PAIRS` used pairs."""
    return row.get("status") == "ok" and row.get("pairs_used") is not None and row["pairs_used"] < FEW_PAIRS


def format_table(rows: Iterable[dict]) -> str:
    """A plain-text table of session rows (for ``dzc db show``); unknown values are ``-``.

    ``pairs`` is used/total pairs, ``dropped`` dropped/total frames, ``warn`` the number of
    warnings, ``sigma"`` the pooled σ (if the result has one).
    """
    cols = [("id", "session_id", "{}"), ("station", "station", "{}"), ("status", "status", "{}"),
            ("epoch_utc", "epoch_utc", "{:.19}"), ("Phi_deg", "astronomical_latitude_deg", "{:.7f}"),
            ("Lambda_deg", "astronomical_longitude_deg", "{:.7f}"),
            ("sPhi\"", "sigma_latitude_arcsec", "{:.3f}"), ("sLam\"", "sigma_longitude_arcsec", "{:.3f}"),
            ("sigma\"", "sigma_arcsec", "{:.3f}"),
            ("xi\"", "xi_arcsec", "{:.3f}"), ("eta\"", "eta_arcsec", "{:.3f}"),
            ("pairs", ("pairs_used", "pairs_total"), None), ("dropped", ("frames_dropped", "frames_total"), None),
            ("warn", "n_warnings", "{}"),
            ("plate", "plate_model", "{}"), ("path / error", None, "{}")]
    table = [[c[0] for c in cols]]
    for r in rows:
        line = []
        for _, key, fmt in cols:
            if key is None:
                err = str(r.get("error") or "")
                if err.startswith(f"{r['path']}: "):
                    err = err[len(r["path"]) + 2:]  # the error line names the session already
                v = r["path"] if r["status"] == "ok" else f"{r['path']}  [{err}]"
                line.append(v)
                continue
            if isinstance(key, tuple):
                line.append(_ratio(r.get(key[0]), r.get(key[1])))
                continue
            v = r.get(key)
            try:
                line.append("-" if v is None else fmt.format(v))
            except (TypeError, ValueError):
                line.append(str(v))
        table.append(line)
    widths = [max(len(str(t[i])) for t in table) for i in range(len(cols) - 1)]
    return "\n".join(
        "  ".join(str(v).ljust(w) for v, w in zip(t[:-1], widths)) + "  " + str(t[-1]) for t in table
    ) + "\n"


def format_warnings(rows: Iterable[dict]) -> str:
    """The warnings of each session row that has any (for ``dzc db show --warnings``)::

        3  A  /survey/A/night1  (2 warnings; 1/1 pairs used, 2/6 frames dropped)
          - only one opposite pair: ...
    """
    out = []
    for r in rows:
        ws = r.get("warnings") or []
        if not ws:
            continue
        out.append(f"{r['session_id']}  {r.get('station')}  {r['path']}  ({len(ws)} warning(s); "
                   f"{_ratio(r.get('pairs_used'), r.get('pairs_total'))} pairs used, "
                   f"{_ratio(r.get('frames_dropped'), r.get('frames_total'))} frames dropped)")
        out.extend(f"  - {' '.join(str(w).split())}" for w in ws)
    return "".join(line + "\n" for line in out)
