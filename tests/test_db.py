"""dzc.db: the station database (SQLite): schema, one-transaction writes, a writer killed
mid-transaction, bad files, CSV / GeoJSON (RFC 7946) export, ``dzc db`` CLI."""
from __future__ import annotations

import csv
import io
import json
import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from dzc.cli import main
from dzc.db import EXPORT_COLUMNS, SCHEMA_VERSION, SessionRecord, StationDB, export, utc_iso
from dzc.errors import DzcError



@pytest.fixture(autouse=True)
def _restore_dzc_logger():
    """dzc.cli.main installs a handler on the captured stderr; put the logger back after."""
    import logging
    lg = logging.getLogger("dzc")
    saved = lg.handlers[:], lg.level, lg.propagate
    yield
    lg.handlers[:], lg.level, lg.propagate = saved[0], saved[1], saved[2]

def result(lat=34.3, lon=109.1, *, glat=None, glon=None, frames=("f01.fits", "f02.fits", "f03.fits", "f04.fits")):
    frames = list(frames)
    return {
        "software_version": "0.1.0", "session": "s", "pixel_origin": 0, "epoch_utc": "2026-03-01T20:00:00",
        "astronomical_latitude_deg": lat, "astronomical_longitude_deg": lon,
        "sigma_latitude_arcsec": 0.04, "sigma_longitude_arcsec": 0.05,
        "geodetic_latitude_deg": lat - 0.001 if glat is None else glat,
        "geodetic_longitude_deg": lon - 0.001 if glon is None else glon,
        "geodetic_height_m": 412.5, "xi_arcsec": 3.6, "eta_arcsec": float("nan"),
        "pairs": [{"frames": [frames[0], frames[2]], "astronomical_latitude_deg": lat,
                   "astronomical_longitude_deg": lon, "axis_x_px": 10.0, "axis_y_px": 11.0,
                   "tilt_correction_lat_arcsec": 0.1, "tilt_correction_lon_arcsec": -0.1, "used": True},
                  {"frames": [frames[1], frames[3]], "astronomical_latitude_deg": lat,
                   "astronomical_longitude_deg": lon, "axis_x_px": 10.0, "axis_y_px": 11.0,
                   "tilt_correction_lat_arcsec": 0.1, "tilt_correction_lon_arcsec": -0.1, "used": False}],
        "frames": [{"file": f, "t_mid_utc": "2026-03-01T20:00:00", "rotation_deg": 45.0 * i,
                    "stars_detected": 50, "stars_identified": 40, "stars_filled": 0, "rms_arcsec": 0.2,
                    "status": "ok", "tilt_x_arcsec": None, "tilt_y_arcsec": 0.5} for i, f in enumerate(frames)],
        "catalog": {"name": "dzc-default", "path": "/x", "stars": 10},
        "settings": {"plate_model": "affine", "fill": True},
    }


def rec(path="/s/a", status="ok", res=None, sh="h1", ck="stat:1", station="A", finished="2026-03-02T00:00:00Z", **kw):
    return SessionRecord(path=path, station=station, status=status, inputs_checksum=ck, checksum_method="stat",
                         settings_hash=sh, settings={"plate_model": "affine", "fill": True,
                                                     "catalog": {"default": True}, "software_version": "0.1.0"},
                         result=(result() if res is None else res) if status == "ok" else None,
                         finished_utc=finished, **kw)


def test_schema_wal_and_roundtrip(tmp_path):
    f = tmp_path / "st.sqlite"
    with StationDB(f) as db:
        assert db.schema_version == SCHEMA_VERSION
        assert db.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        sid = db.record_session(rec())
        db.record_session(rec(path="/s/b", status="failed", error="/s/b: no opposite pair", station="B"))
        c = db.counts()
        assert (c["stations"], c["sessions"], c["pairs"], c["frames"], c["ok"], c["failed"]) == (2, 2, 2, 4, 1, 1)
        rows = {r["path"]: r for r in db.sessions()}
        a, b = rows["/s/a"], rows["/s/b"]
        assert a["astronomical_latitude_deg"] == 34.3 and a["eta_arcsec"] is None  # NaN -> NULL
        assert a["n_pairs_used"] == 1 and a["n_frames"] == 4 and a["catalog"] == "dzc-default"
        assert b["status"] == "failed" and b["error"] == "/s/b: no opposite pair" and b["xi_arcsec"] is None
        assert b["catalog"] == "dzc-default" and b["plate_model"] == "affine"
        full = db.result(sid)
        assert full["frames"][3]["rotation_deg"] == 135.0 and full["eta_arcsec"] is None
        st = db.conn.execute("SELECT * FROM stations WHERE name='A'").fetchone()
        assert st["geodetic_latitude_deg"] == pytest.approx(34.299) and st["geodetic_height_m"] == 412.5
        assert db.is_done("/s/a", "h1", "stat:1")
        assert not db.is_done("/s/a", "h1", "stat:2")
        assert not db.is_done("/s/a", "h2", "stat:1")
        assert not db.is_done("/s/b", "h1", "stat:1")  # failed: not done
    with StationDB(f, create=False) as db:  # reopens
        assert db.counts()["sessions"] == 2


def test_replace_same_key_and_latest(tmp_path):
    with StationDB(tmp_path / "st.sqlite") as db:
        db.record_session(rec(finished="2026-03-02T00:00:00Z"))
        db.record_session(rec(res=result(lat=35.0), finished="2026-03-03T00:00:00Z"))  # same path+settings
        c = db.counts()
        assert (c["sessions"], c["pairs"], c["frames"]) == (1, 2, 4)  # replaced, children too
        assert db.sessions()[0]["astronomical_latitude_deg"] == 35.0
        db.record_session(rec(sh="h2", res=result(lat=36.0), finished="2026-03-04T00:00:00Z"))
        assert len(db.sessions()) == 2
        latest = db.sessions(latest=True)
        assert len(latest) == 1 and latest[0]["astronomical_latitude_deg"] == 36.0


def test_failed_write_rolls_back(tmp_path):
    with StationDB(tmp_path / "st.sqlite") as db:
        db.record_session(rec(path="/s/keep"))
        bad = result()
        bad["frames"][2]["stars_detected"] = {"not": "bindable"}  # fails after the session row is in
        with pytest.raises(sqlite3.Error):
            db.record_session(rec(path="/s/bad", res=bad))
        c = db.counts()
        assert (c["sessions"], c["pairs"], c["frames"]) == (1, 2, 4)
        with pytest.raises(ValueError):
            db.record_session(rec(status="maybe"))
        db.record_session(rec(path="/s/next"))  # the connection is usable after the rollback
        assert db.counts()["sessions"] == 2


KILL_SCRIPT = textwrap.dedent("""
    import sqlite3, sys, time
    sys.path.insert(0, {testdir!r})
    from test_db import rec, result
    from dzc.db import StationDB

    class Blocking(int):
        pass

    def adapt(v):  # runs while the transaction is open, between the session row and its frames
        open({marker!r}, "w").write("inside")
        time.sleep(600)
        return int(v)

    sqlite3.register_adapter(Blocking, adapt)
    db = StationDB({db!r})
    db.record_session(rec(path="/s/first"))
    r = result()
    r["frames"][2]["stars_detected"] = Blocking(50)
    db.record_session(rec(path="/s/killed", res=r))
""")


def test_writer_killed_mid_transaction_leaves_no_half_row(tmp_path):
    from pathlib import Path
    f, marker = tmp_path / "st.sqlite", tmp_path / "inside"
    script = KILL_SCRIPT.format(testdir=str(Path(__file__).parent), db=str(f), marker=str(marker))
    p = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE)
    t0 = time.time()
    while not marker.exists():
        assert p.poll() is None, p.stderr.read().decode()
        assert time.time() - t0 < 60
        time.sleep(0.02)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    with StationDB(f, create=False) as db:
        assert db.conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        c = db.counts()
        assert [r["path"] for r in db.sessions()] == ["/s/first"]
        assert (c["sessions"], c["pairs"], c["frames"]) == (1, 2, 4)


def test_bad_files(tmp_path):
    with pytest.raises(DzcError, match="no such station database"):
        StationDB(tmp_path / "none.sqlite", create=False)
    with pytest.raises(DzcError, match="folder of the station database does not exist"):
        StationDB(tmp_path / "no" / "dir.sqlite")
    txt = tmp_path / "notes.sqlite"
    txt.write_text("this is not sqlite at all, just some text " * 20)
    with pytest.raises(DzcError, match=r"notes.sqlite: not a dzc station database"):
        StationDB(txt)
    other = tmp_path / "other.sqlite"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE t (x)")
    con.commit()
    con.close()
    with pytest.raises(DzcError, match="no schema_version table"):
        StationDB(other)
    newer = tmp_path / "newer.sqlite"
    StationDB(newer).close()
    con = sqlite3.connect(newer)
    con.execute("UPDATE schema_version SET version = ?", (SCHEMA_VERSION + 1,))
    con.commit()
    con.close()
    with pytest.raises(DzcError, match="upgrade dzc"):
        StationDB(newer)
    empty = tmp_path / "empty.sqlite"
    empty.write_bytes(b"")
    with pytest.raises(DzcError, match="empty file"):
        StationDB(empty, create=False)
    with pytest.raises(DzcError, match="unknown export format"):
        export(_db_with(tmp_path / "ok.sqlite"), "kml")


def _db_with(path, *recs):
    with StationDB(path) as db:
        for r in recs:
            db.record_session(r)
    return path


def test_export_csv_and_geojson(tmp_path):
    f = _db_with(tmp_path / "st.sqlite",
                 rec(path="/s/a", station="A", res=result(lat=34.3, lon=109.1)),
                 rec(path="/s/w", station="W", res=result(lat=-33.9, lon=190.0, glat=-33.9, glon=190.0)),
                 rec(path="/s/f", station="F", status="failed", error="/s/f: no opposite pair"))
    text = export(f, "csv")
    rows = list(csv.DictReader(io.StringIO(text)))
    assert list(rows[0]) == EXPORT_COLUMNS and len(rows) == 3
    by = {r["path"]: r for r in rows}
    assert float(by["/s/a"]["xi_arcsec"]) == 3.6 and by["/s/a"]["eta_arcsec"] == ""
    assert by["/s/f"]["status"] == "failed" and "no opposite pair" in by["/s/f"]["error"]

    out = tmp_path / "st.geojson"
    export(f, "geojson", out)
    gj = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"{c} is not valid JSON"))
    # RFC 7946: a FeatureCollection of Features with Point geometries [lon, lat], WGS 84 degrees
    assert gj["type"] == "FeatureCollection" and "crs" not in gj
    feats = gj["features"]
    assert len(feats) == 2  # failed sessions have no position
    for ft in feats:
        assert ft["type"] == "Feature" and set(ft) >= {"geometry", "properties"}
        g = ft["geometry"]
        assert g["type"] == "Point" and len(g["coordinates"]) == 2
        lon, lat = g["coordinates"]
        assert -180 <= lon <= 180 and -90 <= lat <= 90
        for k in ("xi_arcsec", "eta_arcsec", "sigma_latitude_arcsec", "sigma_longitude_arcsec"):
            assert k in ft["properties"]
            v = ft["properties"][k]
            assert v is None or math.isfinite(v)
    a = next(ft for ft in feats if ft["properties"]["station"] == "A")
    assert a["geometry"]["coordinates"] == pytest.approx([109.099, 34.299])
    w = next(ft for ft in feats if ft["properties"]["station"] == "W")
    assert w["geometry"]["coordinates"] == pytest.approx([-170.0, -33.9])  # normalised, east-positive
    assert gj["bbox"] == pytest.approx([-170.0, -33.9, 109.099, 34.299])


def test_cli_show_and_export(tmp_path, capsys):
    f = _db_with(tmp_path / "st.sqlite", rec(path="/s/a", station="A"),
                 rec(path="/s/f", station="F", status="failed", error="/s/f: no opposite pair"))
    assert main(["db", "show", "--db", str(f)]) == 0
    out = capsys.readouterr().out
    assert "34.3000000" in out and "[no opposite pair]" in out and "2 session row(s) shown" in out
    assert main(["db", "show", "--db", str(f), "--failed"]) == 0
    out = capsys.readouterr().out
    assert "/s/f" in out and "/s/a" not in out
    assert main(["db", "export", "--db", str(f), "--format", "csv"]) == 0
    assert capsys.readouterr().out.startswith("session_id,station,path,status")
    o = tmp_path / "x.geojson"
    assert main(["db", "export", "--db", str(f), "--format", "geojson", "-o", str(o)]) == 0
    assert json.loads(o.read_text())["features"][0]["properties"]["station"] == "A"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left
    assert main(["db", "show", "--db", str(tmp_path / "missing.sqlite")]) == 2
    assert "missing.sqlite: no such station database" in capsys.readouterr().err
    assert main(["db", "export", "--db", str(f), "--format", "csv", "-o", str(tmp_path / "no" / "x.csv")]) == 2
    assert "the folder for --output does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["db", "export", "--db", str(f), "--format", "kml"])


# --------------------------------------------------------------------------------------------
# schema 2: what a session's σ rests on (pairs, dropped frames, warnings; issue 13)
# --------------------------------------------------------------------------------------------
WARNINGS = ["only one opposite pair: σ is the formal σ of its plate solutions, not a scatter",
            "frames dropped: f05.fits: too few stars; f06.fits: no plate solution",
            "pairs rejected as outliers: f02.fits+f04.fits"]


def weak_result():
    """One pair used of two, three warnings, two of six frames dropped, ξ/η null."""
    r = result(frames=[f"f0{i}.fits" for i in range(1, 7)])
    r["pairs_used"] = 1
    r["sigma_arcsec"] = 0.013
    r["warnings"] = list(WARNINGS)
    r["frames"][4]["status"] = "dropped: too few stars"
    r["frames"][5]["status"] = "dropped: no plate solution"
    r["xi_arcsec"] = None
    r["eta_arcsec"] = None
    return r


def test_quality_columns_roundtrip(tmp_path):
    f = _db_with(tmp_path / "st.sqlite", rec(path="/s/weak", station="W", res=weak_result()),
                 rec(path="/s/good", station="G"),
                 rec(path="/s/f", station="F", status="failed", error="/s/f: no opposite pair"))
    with StationDB(f, create=False) as db:
        rows = {r["path"]: r for r in db.sessions()}
        w, g, fl = rows["/s/weak"], rows["/s/good"], rows["/s/f"]
        assert (w["pairs_used"], w["pairs_total"], w["frames_total"], w["frames_dropped"]) == (1, 2, 6, 2)
        assert w["warnings"] == WARNINGS and w["n_warnings"] == 3
        assert w["sigma_arcsec"] == 0.013 and w["sigma_latitude_arcsec"] == 0.04
        assert w["xi_arcsec"] is None and w["eta_arcsec"] is None
        # no "pairs_used" key: counted from the pairs marked used; no pooled σ; no warnings key
        assert (g["pairs_used"], g["pairs_total"], g["frames_total"], g["frames_dropped"]) == (1, 2, 4, 0)
        assert g["sigma_arcsec"] is None and g["warnings"] is None and g["n_warnings"] is None
        assert all(fl[k] is None for k in ("pairs_used", "pairs_total", "frames_total", "frames_dropped",
                                           "warnings", "n_warnings", "sigma_arcsec"))
        raw = db.conn.execute("SELECT warnings, xi_arcsec, eta_arcsec FROM sessions WHERE path='/s/weak'").fetchone()
        assert json.loads(raw["warnings"]) == WARNINGS and raw["xi_arcsec"] is None and raw["eta_arcsec"] is None
    with StationDB(_db_with(tmp_path / "e.sqlite", rec(res={**weak_result(), "warnings": []}))) as db:
        assert db.sessions()[0]["warnings"] == [] and db.sessions()[0]["n_warnings"] == 0


def test_quality_columns_cli(tmp_path, capsys):
    f = _db_with(tmp_path / "st.sqlite", rec(path="/s/weak", station="W", res=weak_result()),
                 rec(path="/s/good", station="G"),
                 rec(path="/s/f", station="F", status="failed", error="/s/f: no opposite pair"))
    assert main(["db", "export", "--db", str(f), "--format", "csv"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert list(rows[0]) == EXPORT_COLUMNS
    by = {r["path"]: r for r in rows}
    w = by["/s/weak"]
    assert (w["pairs_used"], w["pairs_total"], w["frames_total"], w["frames_dropped"], w["n_warnings"]) \
        == ("1", "2", "6", "2", "3")
    assert w["warnings"] == " | ".join(WARNINGS) and w["sigma_arcsec"] == "0.013"
    assert w["xi_arcsec"] == "" and w["eta_arcsec"] == ""
    assert by["/s/f"]["warnings"] == "" and by["/s/f"]["pairs_used"] == ""

    assert main(["db", "show", "--db", str(f)]) == 0
    out = capsys.readouterr().out
    header, *lines = out.splitlines()
    assert header.split()[:16] == ["id", "station", "status", "epoch_utc", "Phi_deg", "Lambda_deg", 'sPhi"',
                                   'sLam"', 'sigma"', 'xi"', 'eta"', "pairs", "dropped", "warn", "plate", "path"]
    weak = next(ln for ln in lines if ln.endswith("/s/weak")).split()
    assert weak[8:14] == ["0.013", "-", "-", "1/2", "2/6", "3"]  # σ, ξ, η (null), pairs, frames, warnings
    good = next(ln for ln in lines if ln.endswith("/s/good")).split()
    assert good[8:14] == ["-", "3.600", "-", "1/2", "0/4", "-"]
    assert "3 session row(s) shown (1 with warnings (--warnings lists them), 2 with σ from few pairs (< 3 pairs used))" in out
    assert WARNINGS[0] not in out

    assert main(["db", "show", "--db", str(f), "--warnings"]) == 0
    out = capsys.readouterr().out
    part = out.split("\nwarnings:\n", 1)[1]
    assert "/s/weak  (3 warning(s); 1/2 pairs used, 2/6 frames dropped)" in part
    for w in WARNINGS:
        assert f"  - {w}\n" in part
    assert "/s/good" not in part
    assert main(["db", "show", "--db", str(f), "--warnings", "--failed"]) == 0
    assert "no warnings in the sessions shown" in capsys.readouterr().out

    o = tmp_path / "x.geojson"
    assert main(["db", "export", "--db", str(f), "--format", "geojson", "-o", str(o)]) == 0
    props = {ft["properties"]["path"]: ft["properties"] for ft in json.loads(o.read_text())["features"]}
    assert props["/s/weak"]["warnings"] == WARNINGS and props["/s/weak"]["xi_arcsec"] is None
    assert props["/s/weak"]["pairs_used"] == 1 and props["/s/weak"]["frames_dropped"] == 2


#: the schema of dzc's first station databases (schema version 1), verbatim
SCHEMA_V1 = """
CREATE TABLE schema_version (version INTEGER NOT NULL);
CREATE TABLE stations (id INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE, geodetic_latitude_deg REAL,
    geodetic_longitude_deg REAL, geodetic_height_m REAL, updated_utc TEXT);
CREATE TABLE sessions (
    id INTEGER PRIMARY KEY, path TEXT NOT NULL, station_id INTEGER REFERENCES stations(id),
    epoch_utc TEXT, status TEXT NOT NULL CHECK (status IN ('ok', 'failed')), error TEXT,
    astronomical_latitude_deg REAL, astronomical_longitude_deg REAL, sigma_latitude_arcsec REAL,
    sigma_longitude_arcsec REAL, geodetic_latitude_deg REAL, geodetic_longitude_deg REAL,
    geodetic_height_m REAL, xi_arcsec REAL, eta_arcsec REAL, n_frames INTEGER, n_pairs_used INTEGER,
    software_version TEXT, catalog TEXT, plate_model TEXT, inputs_checksum TEXT NOT NULL,
    checksum_method TEXT NOT NULL, settings_hash TEXT NOT NULL, settings_json TEXT NOT NULL,
    started_utc TEXT, finished_utc TEXT, duration_s REAL, worker TEXT, result_json TEXT,
    UNIQUE (path, settings_hash));
CREATE INDEX sessions_station ON sessions(station_id);
CREATE TABLE pairs (id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    idx INTEGER NOT NULL, frame_a TEXT, frame_b TEXT, astronomical_latitude_deg REAL,
    astronomical_longitude_deg REAL, axis_x_px REAL, axis_y_px REAL, tilt_correction_lat_arcsec REAL,
    tilt_correction_lon_arcsec REAL, used INTEGER);
CREATE INDEX pairs_session ON pairs(session_id);
CREATE TABLE frames (id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
    file TEXT NOT NULL, t_mid_utc TEXT, rotation_deg REAL, stars_detected INTEGER, stars_identified INTEGER,
    stars_filled INTEGER, rms_arcsec REAL, status TEXT, tilt_x_arcsec REAL, tilt_y_arcsec REAL);
CREATE INDEX frames_session ON frames(session_id);
INSERT INTO schema_version (version) VALUES (1);
INSERT INTO stations (id, name) VALUES (1, 'W'), (2, 'F'), (3, 'G');
"""


def _v1_db(path):
    con = sqlite3.connect(path)
    con.executescript(SCHEMA_V1)
    ins = ("INSERT INTO sessions (path, station_id, status, error, astronomical_latitude_deg, xi_arcsec, "
           "eta_arcsec, n_frames, n_pairs_used, inputs_checksum, checksum_method, settings_hash, settings_json, "
           "finished_utc, result_json) VALUES (?,?,?,?,?,?,?,?,?,'stat:1','stat','h1','{}',?,?)")
    weak = weak_result()
    weak["eta_arcsec"] = None
    con.execute(ins, ("/s/weak", 1, "ok", None, 34.3, None, None, 6, 1, "2026-03-02T00:00:00Z", json.dumps(weak)))
    con.execute(ins, ("/s/f", 2, "failed", "/s/f: no opposite pair", None, None, None, 2, None,
                      "2026-03-02T00:00:00Z", None))
    con.execute(ins, ("/s/bad", 3, "ok", None, 34.3, 1.0, 2.0, 4, 2, "2026-03-02T00:00:00Z", "{not json"))
    con.commit()
    con.close()
    return path


def test_migrate_schema_1_in_place(tmp_path, capsys):
    f = _v1_db(tmp_path / "old.sqlite")
    with StationDB(f, create=False) as db:
        assert db.schema_version == SCHEMA_VERSION == 4
        assert [tuple(r) for r in db.conn.execute("SELECT version FROM schema_version")] == [(4,)]
        assert db.leases(live=False) == []  # the table of schema 3 is there too
        cols = {r[1] for r in db.conn.execute("PRAGMA table_info(sessions)")}
        assert {"pairs_used", "pairs_total", "frames_total", "frames_dropped", "warnings", "n_warnings",
                "sigma_arcsec"} <= cols
        rows = {r["path"]: r for r in db.sessions()}
        w = rows["/s/weak"]
        assert (w["pairs_used"], w["pairs_total"], w["frames_total"], w["frames_dropped"], w["n_warnings"]) \
            == (1, 2, 6, 2, 3)
        assert w["warnings"] == WARNINGS and w["sigma_arcsec"] == 0.013 and w["xi_arcsec"] is None
        for p in ("/s/f", "/s/bad"):  # no result JSON / an unreadable one: the new columns are NULL
            assert rows[p]["pairs_used"] is None and rows[p]["warnings"] is None
        assert rows["/s/bad"]["xi_arcsec"] == 1.0 and rows["/s/f"]["n_frames"] == 2  # old columns kept
        db.record_session(rec(path="/s/new", res=weak_result()))  # writes with the new schema
        assert db.conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    with StationDB(f, create=False) as db:  # opening again changes nothing
        assert db.schema_version == SCHEMA_VERSION and len(db.sessions()) == 4
        assert {r["path"]: r["n_warnings"] for r in db.sessions()}["/s/new"] == 3
    assert main(["db", "show", "--db", str(_v1_db(tmp_path / "old2.sqlite")), "--warnings"]) == 0
    out = capsys.readouterr().out
    assert "/s/weak  (3 warning(s); 1/2 pairs used, 2/6 frames dropped)" in out and "[no opposite pair]" in out


def test_migration_failure_is_a_dzc_error(tmp_path):
    f = _v1_db(tmp_path / "old.sqlite")
    con = sqlite3.connect(f)  # filling the new columns fails after they were added
    con.execute("CREATE TRIGGER no_updates BEFORE UPDATE ON sessions BEGIN SELECT RAISE(ABORT, 'read only'); END")
    con.commit()
    con.close()
    with pytest.raises(DzcError, match=rf"old.sqlite: cannot upgrade the station database from schema version 1 to {SCHEMA_VERSION} \(read only\)"):
        StationDB(f, create=False)
    con = sqlite3.connect(f)  # rolled back: still schema 1, no half-added columns
    assert con.execute("SELECT version FROM schema_version").fetchone()[0] == 1
    assert "pairs_used" not in {r[1] for r in con.execute("PRAGMA table_info(sessions)")}
    con.close()


def test_batch_summary_names_weak_sessions(tmp_path, monkeypatch, capsys):
    from dzc import batch
    s = batch.BatchSummary(total=3)
    s.add_solved("/s/weak", weak_result(), 1.0)
    good = result()
    good["pairs_used"], good["warnings"] = 4, []
    s.add_solved("/s/good", good, 1.0)
    assert (s.ok, s.warned, s.few_pairs) == (2, ["/s/weak"], [{"path": "/s/weak", "pairs_used": 1, "pairs_total": 2}])
    assert s.sessions[0]["n_warnings"] == 3 and s.sessions[1]["pairs_used"] == 4
    assert s.quality_lines("db.sqlite") == [
        "1 of 2 solved session(s) with warnings (dzc db show --db db.sqlite --warnings lists them)",
        "σ from few pairs (< 3 pairs used) in 1 session(s): /s/weak (1 of 2)"]
    assert batch.BatchSummary(total=1, ok=1).quality_lines() == []

    monkeypatch.setattr(batch, "run_batch", lambda *a, **k: s)  # the CLI's end-of-batch summary
    assert main(["batch", str(tmp_path), "--db", str(tmp_path / "db.sqlite"), "--workers", "1"]) == 0
    err = capsys.readouterr().err
    assert "batch: 2 ok, 0 failed, 0 skipped of 3 session(s)" in err
    assert "batch: 1 of 2 solved session(s) with warnings" in err
    assert "batch: σ from few pairs (< 3 pairs used) in 1 session(s): /s/weak (1 of 2)" in err


# --------------------------------------------------------------------------------------------
# schema 3: claims (leases) of the sessions a batch run is solving (issue 14)
# --------------------------------------------------------------------------------------------
def _v2_db(path):
    """A schema-2 file: today's schema without the leases table, version 2, one session."""
    with StationDB(path) as db:
        db.record_session(rec(path="/s/a"))
    con = sqlite3.connect(path)
    con.execute("DROP TABLE leases")
    con.execute("UPDATE schema_version SET version = 2")
    con.commit()
    con.close()
    return path


def test_migrate_schema_2_adds_the_leases_table(tmp_path):
    f = _v2_db(tmp_path / "v2.sqlite")
    with StationDB(f, create=False) as db:
        assert db.schema_version == SCHEMA_VERSION == 4
        assert [r["path"] for r in db.sessions()] == ["/s/a"]  # nothing else changes
        assert db.claim_session("/s/b", "h1", "stat:1", "run-1") == ("claimed", None)
        assert db.conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con = sqlite3.connect(f)
    assert con.execute("SELECT version FROM schema_version").fetchone()[0] == 4
    cols = [r[1] for r in con.execute("PRAGMA table_info(leases)")]
    assert cols == ["path", "settings_hash", "owner", "claimed_utc", "expires_utc"]
    con.close()


def _expire(db, path):
    db.conn.execute("UPDATE leases SET expires_utc = ? WHERE path = ?", (utc_iso(time.time() - 1), path))


def test_claim_session_outcomes(tmp_path):
    with StationDB(tmp_path / "c.sqlite") as db:
        claim = db.claim_session
        assert claim("/s/a", "h1", "stat:1", "A") == ("claimed", None)
        assert claim("/s/a", "h1", "stat:1", "B") == ("busy", "A")        # A's claim is live
        assert claim("/s/a", "h2", "stat:1", "B") == ("claimed", None)    # other settings: another key
        assert claim("/s/a", "h1", "stat:1", "A") == ("claimed", None)    # A again: renewed
        assert claim("/s/a", "h1", "stat:1", "B", owner_dead=lambda o: o == "A") == ("claimed", "A")
        _expire(db, "/s/a")                                               # a crashed run's claims expire
        assert claim("/s/a", "h1", "stat:1", "A") == ("claimed", "B")     # ... and are taken over
        (lease,) = [x for x in db.leases() if x["settings_hash"] == "h1"]
        assert lease["owner"] == "A" and lease["claimed_utc"] < lease["expires_utc"]

        # recording the result releases the claim in the same transaction; then it is done
        db.record_session(rec(path="/s/a", ck="stat:1"), lease_owner="A")
        assert [x["settings_hash"] for x in db.leases(live=False)] == ["h2"]  # B's, expired
        assert claim("/s/a", "h1", "stat:1", "B") == ("done", None)
        assert claim("/s/a", "h1", "stat:2", "B") == ("claimed", None)    # other inputs: redo
        db.release_leases("B")
        assert claim("/s/a", "h1", "stat:1", "C", force=True) == ("claimed", None)
        db.release_leases("C")
        # ... except a row written since this run began (by another run): not redone
        since = "2026-03-01T00:00:00.000000Z"
        assert claim("/s/a", "h1", "stat:1", "C", force=True, since_utc=since) == ("done", None)

        # a failed session is retried by a later run, not by one that began before it failed
        db.record_session(rec(path="/s/f", status="failed", error="no pair", ck="stat:9",
                              finished="2026-03-02T00:00:00.000000Z"))
        assert claim("/s/f", "h1", "stat:9", "D", since_utc="2026-03-02T00:00:01.000000Z") == ("claimed", None)
        assert claim("/s/f", "h1", "stat:9", "E", since_utc="2026-03-01T23:59:59.000000Z") == ("done", None)

        # renew / release / live
        _expire(db, "/s/f")
        assert db.leases(live=True) == [x for x in db.leases(live=False) if x["path"] != "/s/f"]
        assert db.renew_leases("D", lease_s=60) == 1
        assert "/s/f" in [x["path"] for x in db.leases(live=True)]
        assert db.release_leases("D") == 1 and db.release_leases("D") == 0


def test_claims_race_exactly_one_winner(tmp_path):
    """Many runs (threads, each with its own connection) claim the same sessions at once:
    every session is claimed by exactly one of them."""
    f = tmp_path / "race.sqlite"
    StationDB(f).close()
    n_runs, paths = 8, [f"/s/{i}" for i in range(20)]
    barrier = threading.Barrier(n_runs)
    won: dict[str, list[str]] = {p: [] for p in paths}
    errors = []

    def run(owner):
        try:
            with StationDB(f) as db:
                barrier.wait(timeout=30)
                for p in paths:
                    outcome, _ = db.claim_session(p, "h1", "stat:1", owner)
                    if outcome == "claimed":
                        won[p].append(owner)
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(f"run-{k}",)) for k in range(n_runs)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors
    assert all(len(w) == 1 for w in won.values()), won
    with StationDB(f) as db:
        assert {x["path"]: x["owner"] for x in db.leases()} == {p: w[0] for p, w in won.items()}


def test_cli_show_names_live_claims(tmp_path, capsys):
    f = _db_with(tmp_path / "st.sqlite", rec(path="/s/a", station="A"))
    assert main(["db", "show", "--db", str(f)]) == 0
    assert "being solved now" not in capsys.readouterr().out  # no claims: the output as before
    with StationDB(f) as db:
        db.claim_session("/s/b", "h1", "stat:1", "host:123:abcd")
    assert main(["db", "show", "--db", str(f)]) == 0
    last = capsys.readouterr().out.splitlines()[-1]
    assert last.startswith("1 session(s) being solved now by 1 dzc batch run(s) (host:123:abcd; claims expire ")


def test_skipped_frames_count_as_dropped():
    """Damaged files of the folder (result["frames_skipped"]) are frames the session lost too."""
    from dzc.db import result_quality

    r = {"pairs": [{"used": True}], "frames": [{"status": "ok"}, {"status": "ok"}, {"status": "dropped: clouds"}],
         "frames_skipped": [{"file": "f4.fits", "reason": "empty file (0 bytes)"}]}
    q = result_quality(r)
    assert (q["frames_total"], q["frames_dropped"]) == (4, 2)


def test_migrate_to_schema_4_fills_the_model_columns(tmp_path):
    """A schema-3 file gains model_xi/eta_arcsec and model_name, filled from the stored results."""
    f = tmp_path / "v3.sqlite"
    with StationDB(f) as db:
        r = result()
        r.update(model_xi_arcsec=6.6, model_eta_arcsec=1.1, model_name="EGM2008")
        db.record_session(SessionRecord(path="/s/m", station="A", status="ok", inputs_checksum="x",
                                        checksum_method="stat", settings_hash="h", settings={}, result=r))
    con = sqlite3.connect(f)
    for col in ("model_xi_arcsec", "model_eta_arcsec", "model_name"):
        con.execute(f"ALTER TABLE sessions DROP COLUMN {col}")
    con.execute("UPDATE schema_version SET version = 3")
    con.commit()
    con.close()
    with StationDB(f, create=False) as db:
        row = db.sessions()[0]
        assert db.schema_version == 4
        assert (row["model_xi_arcsec"], row["model_eta_arcsec"], row["model_name"]) == (6.6, 1.1, "EGM2008")
