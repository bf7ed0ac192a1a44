"""dzc.batch: a real dask.distributed LocalCluster (2 worker processes), the station database,
resume, failures, a worker killed mid-session, a client killed mid-batch.

Most tests use ``fake_solve``: a deterministic function of the session's files (shipped to the
workers by value with cloudpickle) so that the DB / resume / failure / Dask logic is tested
in seconds; ``test_real_solver_*`` runs the real :func:`dzc.solve.solve_session` on small
simulated sessions.
"""
from __future__ import annotations

import json
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import cloudpickle
import pytest

from dzc.batch import (BatchInterrupted, BatchSummary, batch_settings, find_sessions, frame_files,
                       inputs_checksum, process_session, run_batch, settings_hash, station_name)
from dzc.db import StationDB
from dzc.errors import DzcError, SolveError

distributed = pytest.importorskip("distributed")
cloudpickle.register_pickle_by_value(sys.modules[__name__])


# --------------------------------------------------------------------------------------------
# a deterministic stand-in for solve_session
# --------------------------------------------------------------------------------------------
def wait_until(cond, timeout_s: float, poll_s: float = 0.02) -> bool:
    """Poll ``cond()`` until it is true (True) or ``timeout_s`` passed (False): the tests wait
    for events (a file, a database row, a lease), never for a fixed time."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)
    return True


def _in_dask_worker() -> bool:
    try:
        from distributed import get_worker
        get_worker()
    except (ImportError, ValueError):
        return False
    return True


#: how long a held session waits for its release (generous: a shared 2-core machine)
HOLD_S = 300.0


def fake_solve(path, *, catalog=None, plate_model="affine", fill=True, executor=None, workers=None):
    """Result dict from the session's files; ``ctl.json`` in the folder steers it:
    ``hold`` (a path relative to the session folder: wait until that file exists, at most
    :data:`HOLD_S`), ``victim`` (the first session of the survey to start leaves ``running.PID.pid``
    and waits there to be killed; a re-run finds ``victim.lock`` beside the sessions taken and goes
    on), ``kill_worker`` (SIGKILL its own Dask worker process), ``fail`` (SolveError message),
    ``crash`` (RuntimeError), ``pidfile``."""
    d = Path(path)
    ctl = json.loads((d / "ctl.json").read_text()) if (d / "ctl.json").exists() else {}
    if ctl.get("pidfile"):
        (d / f"running.{os.getpid()}.pid").write_text(str(os.getpid()))
    if ctl.get("victim"):
        try:
            fd = os.open(d.parent / "victim.lock", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            pass
        else:
            os.close(fd)
            (d / f"running.{os.getpid()}.pid").write_text(str(os.getpid()))
            wait_until(lambda: False, HOLD_S, poll_s=0.1)  # killed here; if not, the test fails on it
    if ctl.get("hold"):
        release = d / ctl["hold"]
        if not wait_until(release.exists, HOLD_S):
            raise RuntimeError(f"{release} never appeared")
    if ctl.get("kill_worker") and _in_dask_worker():  # never the test process itself
        os.kill(os.getpid(), signal.SIGKILL)
    if ctl.get("fail"):
        raise SolveError(ctl["fail"], path=d)
    if ctl.get("crash"):
        raise RuntimeError("boom")
    files = sorted(p.name for p in d.glob("*.fits"))
    k = sum(p.stat().st_size for p in d.glob("*.fits")) % 1000
    lat, lon = 30.0 + k * 1e-3, 100.0 + k * 1e-3
    return {
        "software_version": "test", "session": str(d), "pixel_origin": 0,
        "epoch_utc": "2026-01-01T00:00:00", "astronomical_latitude_deg": lat,
        "astronomical_longitude_deg": lon, "sigma_latitude_arcsec": 0.05, "sigma_longitude_arcsec": 0.06,
        "geodetic_latitude_deg": lat - 1e-4, "geodetic_longitude_deg": lon - 2e-4, "geodetic_height_m": 400.0,
        "xi_arcsec": 0.36, "eta_arcsec": 0.62,
        "pairs": [{"frames": files[i:i + 2], "astronomical_latitude_deg": lat,
                   "astronomical_longitude_deg": lon, "axis_x_px": 1.0, "axis_y_px": 2.0,
                   "tilt_correction_lat_arcsec": 0.0, "tilt_correction_lon_arcsec": 0.0, "used": True}
                  for i in range(0, len(files) - 1, 2)],
        "frames": [{"file": f, "t_mid_utc": "2026-01-01T00:00:00", "rotation_deg": 0.0,
                    "stars_detected": 10, "stars_identified": 9, "stars_filled": 0, "rms_arcsec": 0.2,
                    "status": "ok", "tilt_x_arcsec": None, "tilt_y_arcsec": None} for f in files],
        "catalog": {"name": "fake", "path": catalog},
        "settings": {"plate_model": plate_model, "fill": fill},
        "used_executor": executor is not None, "workers": workers,
        "pid": os.getpid(),
    }


def make_fake_session(folder: Path, n_frames: int = 4, size: int = 100, ctl: dict | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n_frames):
        (folder / f"f{i:02d}.fits").write_bytes(b"x" * (size + i))
    if ctl:
        (folder / "ctl.json").write_text(json.dumps(ctl))
    return folder



@pytest.fixture(autouse=True)
def _restore_dzc_logger():
    """dzc.cli.main installs a handler on the captured stderr; put the logger back after."""
    import logging
    lg = logging.getLogger("dzc")
    saved = lg.handlers[:], lg.level, lg.propagate
    yield
    lg.handlers[:], lg.level, lg.propagate = saved[0], saved[1], saved[2]

@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    from distributed import LocalCluster
    # the workers' own defect-map folder, the same for a worker restarted by its nanny after a
    # kill (it would otherwise inherit the then-current test's DZC_DEFECTS_DIR of conftest.py and
    # see other cached maps than its peer: different results for the same session)
    env = {"DZC_DEFECTS_DIR": str(tmp_path_factory.mktemp("worker-defect-maps"))}
    # a worker the kill test kills is restarted by its nanny; distributed's SpecCluster closes that
    # nanny for good when the new worker has not registered within lost-worker-timeout (15 s by
    # default), which on a busy fresh clone it had not ("Only 1/2 workers arrived after 600", the
    # log showing "Closing Nanny … Reason: nanny-close" right after the restart; stop 34)
    import dask

    with dask.config.set({"distributed.deploy.lost-worker-timeout": "900s"}), \
            LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=":0",
                         silence_logs=int(os.environ.get("DZC_TEST_DASK_LOGLEVEL", "50")), env=env) as c:
        yield c


@pytest.fixture()
def client(cluster):
    from distributed import Client
    with Client(cluster) as c:
        c.wait_for_workers(2, timeout=180)
        yield c


def rows(db):
    with StationDB(db, create=False) as s:
        return {Path(r["path"]).name: r for r in s.sessions()}


# --------------------------------------------------------------------------------------------
# sessions, checksums, settings (no cluster)
# --------------------------------------------------------------------------------------------
def test_find_sessions_nested_and_suffixes(tmp_path):
    make_fake_session(tmp_path / "A" / "s1")
    make_fake_session(tmp_path / "A" / "s2")
    (tmp_path / "B").mkdir()
    (tmp_path / "B" / "x.FIT").write_bytes(b"1")
    (tmp_path / "C").mkdir()
    (tmp_path / "C" / "notes.txt").write_text("no frames")
    (tmp_path / ".hidden").mkdir()
    (tmp_path / ".hidden" / "f.fits").write_bytes(b"1")
    found = find_sessions(tmp_path)
    assert [p.relative_to(tmp_path.resolve()).as_posix() for p in found] == ["A/s1", "A/s2", "B"]
    assert station_name(found[0], tmp_path) == "A"
    assert station_name(found[2], tmp_path) == "B"
    assert station_name(tmp_path, tmp_path) == tmp_path.name


def write_fz_frame(path: Path) -> Path:
    """A tile-compressed (.fits.fz, Rice) uint16 frame, as a camera writes it."""
    import numpy as np
    from astropy.io import fits
    d = np.random.default_rng(3).integers(0, 65535, size=(32, 48), dtype=np.uint16)
    path.parent.mkdir(parents=True, exist_ok=True)
    fits.HDUList([fits.PrimaryHDU(), fits.CompImageHDU(data=d, compression_type="RICE_1")]).writeto(path)
    return path


def test_find_sessions_takes_every_frame_form_of_dzc_solve(tmp_path):
    """.fits, tile-compressed .fits.fz and upper-case .FIT sessions are all found, with the
    frame files dzc solve would take (dzc.frames decides: one definition); hidden files and
    folders are not sessions."""
    from dzc._io import list_frame_files
    make_fake_session(tmp_path / "A" / "n1")
    fz = write_fz_frame(tmp_path / "B" / "n1" / "c000.fits.fz")
    (tmp_path / "C" / "n1").mkdir(parents=True)
    (tmp_path / "C" / "n1" / "F000.FIT").write_bytes(b"1")
    (tmp_path / "D").mkdir()
    (tmp_path / "D" / ".partial.fits").write_bytes(b"1")  # a hidden file only: no session
    (tmp_path / ".trash" / "n1").mkdir(parents=True)
    (tmp_path / ".trash" / "n1" / "f.fits").write_bytes(b"1")
    found = find_sessions(tmp_path)
    assert [p.relative_to(tmp_path.resolve()).as_posix() for p in found] == ["A/n1", "B/n1", "C/n1"]
    assert frame_files(found[1]) == [fz.resolve()]
    assert [p.name for p in frame_files(found[2])] == ["F000.FIT"]
    for s in found:
        assert frame_files(s) == list_frame_files(s)
        assert inputs_checksum(s).startswith("stat:")
    assert frame_files(tmp_path / "D") == []
    with pytest.raises(DzcError, match="no frame files"):
        inputs_checksum(tmp_path / "D")
    import dzc.batch
    assert not hasattr(dzc.batch, "FRAME_SUFFIXES")  # no second list of frame suffixes


def test_checksum_changes_with_inputs(tmp_path):
    s = make_fake_session(tmp_path / "s")
    a = inputs_checksum(s)
    assert a.startswith("stat:") and a == inputs_checksum(s)
    c1 = inputs_checksum(s, "content")
    (s / "notes.txt").write_text("not a frame")  # non-frames do not count
    assert inputs_checksum(s) == a
    os.utime(s / "f00.fits", ns=(1, 1))
    assert inputs_checksum(s) != a
    assert inputs_checksum(s, "content") == c1  # same bytes
    (s / "f00.fits").write_bytes(b"y" * 100)
    assert inputs_checksum(s, "content") != c1


def test_settings_hash(tmp_path):
    a = settings_hash(batch_settings())
    assert a == settings_hash(batch_settings())
    assert a != settings_hash(batch_settings(plate_model="radial"))
    assert a != settings_hash(batch_settings(fill=False))
    cat = tmp_path / "cat.npy"
    cat.write_bytes(b"1")
    b = settings_hash(batch_settings(catalog=cat))
    os.utime(cat, ns=(5, 5))
    assert b != settings_hash(batch_settings(catalog=cat))


def test_bad_inputs(tmp_path):
    with pytest.raises(DzcError, match="no such folder"):
        run_batch(tmp_path / "nope", tmp_path / "db.sqlite", solve=fake_solve)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DzcError, match="no sessions"):
        run_batch(tmp_path / "empty", tmp_path / "db.sqlite", solve=fake_solve)
    f = tmp_path / "file.fits"
    f.write_bytes(b"1")
    with pytest.raises(DzcError, match="not a folder"):
        run_batch(f, tmp_path / "db.sqlite", solve=fake_solve)
    make_fake_session(tmp_path / "r" / "s")
    with pytest.raises(DzcError, match="either --workers or --scheduler"):
        run_batch(tmp_path / "r", tmp_path / "db.sqlite", workers=1, scheduler="tcp://x:1", solve=fake_solve)
    with pytest.raises(DzcError, match="checksum method"):
        run_batch(tmp_path / "r", tmp_path / "db.sqlite", checksum="md5", solve=fake_solve)
    with pytest.raises(DzcError, match="catalogue"):
        run_batch(tmp_path / "r", tmp_path / "db.sqlite", catalog=tmp_path / "nocat", solve=fake_solve)
    import dask
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}), \
            pytest.raises(DzcError, match="Dask scheduler"):
        run_batch(tmp_path / "r", tmp_path / "db.sqlite", scheduler="tcp://127.0.0.1:9", solve=fake_solve)


def test_process_session_records_dzc_errors(tmp_path):
    s = make_fake_session(tmp_path / "s", ctl={"fail": "too few stars"})
    out = process_session(str(s), batch_settings(), solve=fake_solve)
    assert out["status"] == "failed" and "too few stars" in out["error"] and str(s) in out["error"]
    s2 = make_fake_session(tmp_path / "s2", ctl={"crash": True})
    with pytest.raises(RuntimeError):  # unexpected errors propagate: Dask retries them
        process_session(str(s2), batch_settings(), solve=fake_solve)


# --------------------------------------------------------------------------------------------
# on the cluster
# --------------------------------------------------------------------------------------------
def test_batch_resume_and_failures(tmp_path, client):
    root = tmp_path / "survey"
    for i, st in enumerate(["ST1", "ST1", "ST2", "ST3"]):
        make_fake_session(root / st / f"s{i}", size=100 + 10 * i)
    make_fake_session(root / "BAD" / "s9", ctl={"fail": "no opposite pair"})
    db = tmp_path / "stations.sqlite"
    worker_pids = set(client.run(os.getpid).values())
    seen = []
    summ = run_batch(root, db, client=client, solve=fake_solve,
                     progress=lambda d, t, label: seen.append((d, t, label)))
    assert (summ.total, summ.ok, summ.failed, summ.skipped, summ.remaining) == (5, 4, 1, 0, 0)
    assert [s[0] for s in seen] == [1, 2, 3, 4, 5] and all(s[1] == 5 for s in seen)
    assert "remaining 0" in seen[-1][2]
    r = rows(db)
    assert set(r) == {"s0", "s1", "s2", "s3", "s9"}
    assert r["s9"]["status"] == "failed" and "no opposite pair" in r["s9"]["error"]
    assert r["s9"]["astronomical_latitude_deg"] is None
    for i in range(4):
        row = r[f"s{i}"]
        k = sum(100 + 10 * i + j for j in range(4)) % 1000
        assert row["status"] == "ok"
        assert row["astronomical_latitude_deg"] == pytest.approx(30 + k * 1e-3, abs=1e-12)
        assert row["n_pairs_used"] == 2 and row["n_frames"] == 4
    assert r["s0"]["station"] == r["s1"]["station"] == "ST1"
    with StationDB(db) as s:
        c = s.counts()
        assert (c["stations"], c["sessions"], c["pairs"], c["frames"], c["ok"], c["failed"]) == (4, 5, 8, 16, 4, 1)
        full = s.result(r["s2"]["session_id"])
        assert full["frames"][0]["file"] == "f00.fits"
        assert full["workers"] == 1 and full["used_executor"] is False  # no process pool in a worker
    # the sessions ran in the cluster's worker processes (the worker column is host:pid); which
    # worker took which session is the scheduler's business, not asserted
    for i in range(4):
        host, pid = r[f"s{i}"]["worker"].rsplit(":", 1)
        assert host == socket.gethostname() and int(pid) in worker_pids and int(pid) != os.getpid()

    # re-run: the 4 solved sessions are skipped, the failed one is retried (and fails again)
    before = {k: v["finished_utc"] for k, v in r.items()}
    summ2 = run_batch(root, db, client=client, solve=fake_solve)
    assert (summ2.skipped, summ2.ok, summ2.failed) == (4, 0, 1)
    r2 = rows(db)
    assert all(r2[f"s{i}"]["finished_utc"] == before[f"s{i}"] for i in range(4))

    # changed inputs: only that session is redone; other settings: all are redone (new rows)
    (root / "ST2" / "s2" / "f00.fits").write_bytes(b"z" * 333)
    summ3 = run_batch(root, db, client=client, solve=fake_solve)
    assert (summ3.skipped, summ3.ok, summ3.failed) == (3, 1, 1)
    assert rows(db)["s2"]["finished_utc"] != before["s2"]
    summ4 = run_batch(root, db, client=client, solve=fake_solve, plate_model="radial")
    assert (summ4.skipped, summ4.ok) == (0, 4)
    with StationDB(db) as s:
        assert s.counts()["sessions"] == 10
        assert len(s.sessions(latest=True)) == 5
    # --force redoes everything with the same settings, replacing rows (no duplicates)
    summ5 = run_batch(root, db, client=client, solve=fake_solve, plate_model="radial", force=True)
    assert (summ5.skipped, summ5.ok) == (0, 4)
    with StationDB(db) as s:
        c = s.counts()
        assert c["sessions"] == 10 and c["frames"] == 4 * 4 * 2


def test_unexpected_error_retried_then_recorded(tmp_path, client):
    root = tmp_path / "r"
    make_fake_session(root / "crash", ctl={"crash": True})
    make_fake_session(root / "good")
    db = tmp_path / "db.sqlite"
    summ = run_batch(root, db, client=client, solve=fake_solve, retries=1)
    assert (summ.ok, summ.failed) == (1, 1)
    err = rows(db)["crash"]["error"]
    assert "RuntimeError: boom" in err and "after 1 retries" in err


def test_frame_parallel_executor_when_few_sessions(tmp_path, client):
    root = tmp_path / "one"
    make_fake_session(root / "s")
    db = tmp_path / "db.sqlite"
    run_batch(root, db, client=client, solve=fake_solve)  # 1 session < 2 workers: auto -> executor
    with StationDB(db) as s:
        res = s.result(s.sessions()[0]["session_id"])
    assert res["used_executor"] is True


def test_worker_killed_mid_session(tmp_path, client):
    """SIGKILL the worker process running a session: Dask reruns it elsewhere, all sessions ok.
    The first session to start waits in its worker until it is killed (``victim``), so the kill
    lands inside the session however fast or slow the machine is."""
    root = tmp_path / "survey"
    for i in range(4):
        make_fake_session(root / f"s{i}", size=100 + i, ctl={"victim": True})
    db = tmp_path / "db.sqlite"
    worker_pids = set(client.run(os.getpid).values())
    killed = []

    def kill_the_victim():
        for pidfile in root.glob("s*/running.*.pid"):
            pid = int(pidfile.read_text() or 0)
            if pid in worker_pids:
                os.kill(pid, signal.SIGKILL)
                killed.append((pidfile.parent.name, pid))
                return True
        return False

    def killer():
        wait_until(kill_the_victim, 120, poll_s=0.05)

    t = threading.Thread(target=killer)
    t.start()
    summ = run_batch(root, db, client=client, solve=fake_solve)
    t.join()
    assert killed, "no worker was killed"
    assert (summ.ok, summ.failed) == (4, 0)
    r = rows(db)
    victim, pid = killed[0]
    assert r[victim]["status"] == "ok"
    assert not r[victim]["worker"].endswith(f":{pid}")  # finished by another (or restarted) worker
    with StationDB(db) as s:
        assert s.counts()["frames"] == 16
    client.wait_for_workers(2, timeout=180)  # the nanny restarts the killed worker


CLIENT_SCRIPT = textwrap.dedent("""
    import os, sys, json, time
    from pathlib import Path
    sys.path.insert(0, {testdir!r})
    import cloudpickle, test_batch
    cloudpickle.register_pickle_by_value(test_batch)
    from dzc.batch import run_batch
    n = [0]
    def progress(done, total, label):
        n[0] += 1
        if n[0] == 2:
            os._exit(9)  # the client dies hard: no cleanup, no closing of the database
    run_batch({root!r}, {db!r}, scheduler={address!r}, solve=test_batch.fake_solve, progress=progress)
""")


def test_client_killed_loses_nothing(tmp_path, cluster, client):
    """The client dies hard after the second stored session while s0 is still running (held in
    its worker until a ``release`` file appears, created after the client died; one held session
    blocks one of the two workers, so the other always gets to two stored sessions): both stored
    sessions are complete, the next run does the other two."""
    root = tmp_path / "survey"
    for i in range(4):
        make_fake_session(root / f"s{i}", size=100 + i, ctl={"hold": "release"} if i == 0 else None)
    db = tmp_path / "db.sqlite"
    script = CLIENT_SCRIPT.format(testdir=str(Path(__file__).parent), root=str(root), db=str(db),
                                  address=cluster.scheduler_address)
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert p.returncode == 9, p.stderr
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    n_sessions = con.execute("SELECT COUNT(*) FROM sessions").fetchone()[0]
    n_frames = con.execute("SELECT COUNT(*) FROM frames").fetchone()[0]
    stored = {r[0] for r in con.execute("SELECT path FROM sessions")}
    con.close()
    assert str((root / "s0").resolve()) not in stored  # still held in its worker when the client died
    assert n_sessions == 2 and n_frames == 8  # both finished sessions, complete
    (root / "s0" / "release").write_text("")  # let the abandoned task of the dead client end
    summ = run_batch(root, db, client=client, solve=fake_solve)
    assert (summ.skipped, summ.ok, summ.failed) == (2, 2, 0)
    assert all(r["status"] == "ok" for r in rows(db).values()) and len(rows(db)) == 4


def test_batch_solves_fits_fz_and_upper_case_sessions(tmp_path, client):
    root = tmp_path / "r"
    make_fake_session(root / "A" / "n1")
    write_fz_frame(root / "B" / "n1" / "c000.fits.fz")
    write_fz_frame(root / "B" / "n1" / "c001.fits.fz")
    (root / "C" / "n1").mkdir(parents=True)
    (root / "C" / "n1" / "F000.FIT").write_bytes(b"1")
    db = tmp_path / "db.sqlite"
    summ = run_batch(root, db, client=client, solve=fake_solve)
    assert (summ.total, summ.ok, summ.failed) == (3, 3, 0)
    with StationDB(db) as s:
        assert {r["station"]: r["n_frames"] for r in s.sessions()} == {"A": 4, "B": 2, "C": 1}


# --------------------------------------------------------------------------------------------
# two runs on one database: claims (leases)
# --------------------------------------------------------------------------------------------
def counting_solve(path, **kwargs):
    """fake_solve that leaves one ``call.*.txt`` file per call in the session folder (not a
    frame: the checksum does not see it)."""
    import uuid
    (Path(path) / f"call.{uuid.uuid4().hex}.txt").write_text(str(os.getpid()))
    return fake_solve(path, **kwargs)


def solver_calls(root: Path) -> dict[str, int]:
    return {d.name: len(list(d.glob("call.*.txt"))) for d in sorted(root.iterdir()) if d.is_dir()}


def test_two_runs_at_once_solve_each_session_once(tmp_path, cluster, client):
    """Two batch runs (two clients, as two processes would have) started together on one root
    and one database: every session is solved exactly once; a later run solves nothing.  The
    sessions wait (``hold``) until all six are claimed, so both runs are surely working at once."""
    from distributed import Client
    root = tmp_path / "survey"
    for i in range(6):
        make_fake_session(root / f"s{i}", size=100 + i, ctl={"hold": "../release"})
    db = tmp_path / "db.sqlite"
    StationDB(db).close()
    barrier = threading.Barrier(2)
    summaries, errors = [], []

    def one_run(cl):
        try:
            barrier.wait(timeout=60)
            summaries.append(run_batch(root, db, client=cl, solve=counting_solve))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    with Client(cluster) as c1, Client(cluster) as c2:
        threads = [threading.Thread(target=one_run, args=(c,)) for c in (c1, c2)]
        for t in threads:
            t.start()
        try:
            with StationDB(db) as s:
                all_claimed = wait_until(lambda: len(s.leases(live=True)) == 6, 120)
        finally:
            (root / "release").write_text("")
        for t in threads:
            t.join(timeout=300)
    assert not errors, errors
    assert all_claimed
    assert solver_calls(root) == {f"s{i}": 1 for i in range(6)}
    assert sum(x.ok for x in summaries) == 6 and all(x.failed == 0 for x in summaries)
    assert all(x.ok + x.skipped + x.claimed == 6 and x.remaining == 0 for x in summaries)
    with StationDB(db) as s:
        assert s.counts()["sessions"] == 6 and s.leases(live=False) == []
    again = run_batch(root, db, client=client, solve=counting_solve)
    assert (again.ok, again.skipped, again.claimed) == (0, 6, 0)
    assert solver_calls(root) == {f"s{i}": 1 for i in range(6)}


def test_second_run_leaves_the_first_runs_sessions_to_it(tmp_path, client):
    """A run started while another works: what is done is skipped, what the other run has
    claimed is reported as "claimed by another run" and not solved."""
    root = tmp_path / "survey"
    for i in range(4):
        make_fake_session(root / f"s{i}", size=100 + i)
    db = tmp_path / "db.sqlite"
    first_done, second_done = threading.Event(), threading.Event()
    out = {}

    def hold(done, total, label):  # the first run waits here, its 3 other sessions claimed
        first_done.set()
        second_done.wait(timeout=120)

    t = threading.Thread(target=lambda: out.setdefault(
        "a", run_batch(root, db, client=client, solve=counting_solve, progress=hold)))
    t.start()
    try:
        assert first_done.wait(timeout=120)
        b = run_batch(root, db, client=client, solve=counting_solve)
    finally:
        second_done.set()
        t.join(timeout=120)
    assert (b.ok, b.skipped, b.claimed, b.failed, b.remaining) == (0, 1, 3, 0, 0)
    owners = {x["owner"] for x in b.sessions if x["status"] == "claimed"}
    assert len(owners) == 1 and owners.pop().startswith(f"{socket.gethostname()}:{os.getpid()}:")
    assert out["a"].ok == 4
    assert solver_calls(root) == {f"s{i}": 1 for i in range(4)}


def test_expired_or_dead_runs_claims_are_taken_over(tmp_path, client):
    from dzc.db import utc_iso
    root = tmp_path / "r"
    for name in ("expired", "dead", "live"):
        make_fake_session(root / name)
    db = tmp_path / "db.sqlite"
    sh = settings_hash(batch_settings())
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    dead_owner = f"{socket.gethostname()}:{int(dead.stdout)}:0dead000"  # a run whose process is gone
    with StationDB(db) as s:
        for name, owner in (("expired", "otherhost:1:crashed0"), ("dead", dead_owner), ("live", "otherhost:2:working")):
            assert s.claim_session(str((root / name).resolve()), sh, "stat:?", owner)[0] == "claimed"
        s.conn.execute("UPDATE leases SET expires_utc = ? WHERE owner = 'otherhost:1:crashed0'",
                       (utc_iso(time.time() - 1),))
    summ = run_batch(root, db, client=client, solve=counting_solve)
    assert (summ.ok, summ.claimed, summ.skipped) == (2, 1, 0)
    assert solver_calls(root) == {"dead": 1, "expired": 1, "live": 0}
    assert [x for x in summ.sessions if x["status"] == "claimed"][0]["owner"] == "otherhost:2:working"
    with StationDB(db) as s:  # this run's claims are gone, the other live run's stays
        assert [(Path(x["path"]).name, x["owner"]) for x in s.leases(live=False)] == [("live", "otherhost:2:working")]


def test_claims_are_renewed_while_the_run_works(tmp_path, client):
    """A 1 s lease on a session that runs until released: the claim outlives its first expiry
    (renewed every lease/5 by the run), and is gone after the run."""
    from dzc.db import utc_iso
    root = tmp_path / "r"
    make_fake_session(root / "slow", ctl={"hold": "release"})
    db = tmp_path / "db.sqlite"
    StationDB(db).close()
    out = {}
    t = threading.Thread(target=lambda: out.setdefault(
        "s", run_batch(root, db, client=client, solve=counting_solve, lease_s=1.0)))
    t.start()
    seen = {}
    try:
        with StationDB(db) as s:
            assert wait_until(lambda: s.leases(live=False), 60), "the session was never claimed"
            first_expiry = s.leases(live=False)[0]["expires_utc"]

            def renewed_after_first_expiry():
                if utc_iso(time.time()) <= first_expiry:   # the first lease has not run out yet
                    return False
                seen["live"] = s.leases(live=True)
                return any(x["expires_utc"] > first_expiry for x in seen["live"])
            assert wait_until(renewed_after_first_expiry, 60), "the claim was not renewed"
    finally:
        (root / "slow" / "release").write_text("")
        t.join(timeout=120)
    assert [Path(x["path"]).name for x in seen["live"]] == ["slow"]
    assert out["s"].ok == 1 and solver_calls(root) == {"slow": 1}
    with StationDB(db) as s:
        assert s.leases(live=False) == []


def test_interrupt_releases_claims_and_says_what_is_stored(tmp_path, client):
    """Ctrl-C (a KeyboardInterrupt in the client) after the first stored session: BatchInterrupted
    with the counts; this run's claims released; the next run does the rest."""
    root = tmp_path / "r"
    for i in range(3):  # s2 is still running at the Ctrl-C (held until its release file appears)
        make_fake_session(root / f"s{i}", size=100 + i, ctl={"hold": "release"} if i == 2 else None)

    def ctrl_c(done, total, label):
        raise KeyboardInterrupt

    db = tmp_path / "db.sqlite"
    with pytest.raises(BatchInterrupted, match=r"^1 of 3 sessions stored in DB \(2 left to do\)$") as ei:
        run_batch(root, db, client=client, solve=fake_solve, progress=ctrl_c)
    assert isinstance(ei.value, KeyboardInterrupt) and ei.value.summary.ok == 1
    with StationDB(db) as s:
        assert s.leases(live=False) == [] and s.counts()["sessions"] == 1
        assert str((root / "s2").resolve()) not in {r["path"] for r in s.sessions()}
    (root / "s2" / "release").write_text("")
    summ = run_batch(root, db, client=client, solve=fake_solve)  # the client still works
    assert (summ.skipped, summ.ok) == (1, 2)


def test_cli_reports_claimed_sessions_and_interrupts(tmp_path, capsys, monkeypatch):
    from dzc import batch
    from dzc.cli import main
    root = tmp_path / "r"
    for i in range(2):
        make_fake_session(root / f"s{i}")
    db = tmp_path / "db.sqlite"
    sh = settings_hash(batch_settings())
    with StationDB(db) as s:  # another live run holds both: nothing to do, no cluster started
        for i in range(2):
            s.claim_session(str((root / f"s{i}").resolve()), sh, "stat:?", "otherhost:7:busy0000")
    assert main(["batch", str(root), "--db", str(db)]) == 0
    err = capsys.readouterr().err
    assert "batch: 0 ok, 0 failed, 0 skipped, 2 claimed by another run of 2 session(s)" in err
    assert "2 session(s) claimed by another run" in err

    def interrupted(*a, **k):
        raise BatchInterrupted(BatchSummary(total=5, ok=2, skipped=1))

    monkeypatch.setattr(batch, "run_batch", interrupted)
    saved = signal.getsignal(signal.SIGINT)
    try:
        assert main(["batch", str(root), "--db", str(db)]) == 130
    finally:
        signal.signal(signal.SIGINT, saved)  # the CLI ignores further Ctrl-Cs while it exits
    assert capsys.readouterr().err == "dzc: interrupted: 3 of 5 sessions stored in DB (2 left to do)\n"


INTERRUPT_SCRIPT = textwrap.dedent("""
    import sys
    sys.path.insert(0, {testdir!r})
    if __name__ == "__main__":
        import cloudpickle, test_batch
        cloudpickle.register_pickle_by_value(test_batch)
        import dzc.batch
        run_batch = dzc.batch.run_batch
        dzc.batch.run_batch = lambda *a, **k: run_batch(*a, solve=test_batch.fake_solve, **k)
        from dzc.cli import main
        sys.exit(main(["batch", {root!r}, "--db", {db!r}, "--workers", "2", "-q"]))
""")


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def test_cli_ctrl_c_stops_quietly(tmp_path):
    """Ctrl-C at the terminal (SIGINT to the whole process group: client, nannies, workers) while
    `dzc batch` works on its own local cluster: exit 130, one line on stderr, no traceback, no
    Dask log line, no claim left, no process left behind."""
    root = tmp_path / "survey"
    make_fake_session(root / "s0", size=500)                       # the biggest: runs first, quickly
    for i in range(1, 4):
        make_fake_session(root / f"s{i}", ctl={"hold": "never"})  # still running at the Ctrl-C
    db = tmp_path / "db.sqlite"
    script = INTERRUPT_SCRIPT.format(testdir=str(Path(__file__).parent), root=str(root), db=str(db))
    # SIGINT as a terminal would deliver it, even when this test runs in a background job (which
    # inherits SIGINT ignored, so that Python would install no KeyboardInterrupt handler)
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    def stored_or_exited():
        if p.poll() is not None:
            return True
        try:
            con = sqlite3.connect(db, timeout=30)
            try:
                return con.execute("SELECT COUNT(*) FROM sessions").fetchone()[0] > 0
            finally:
                con.close()
        except sqlite3.Error:  # not created yet
            return False

    try:
        wait_until(stored_or_exited, 300, poll_s=0.2)
        assert p.poll() is None, p.communicate(timeout=60)
        assert stored_or_exited(), "no session stored in time"
        os.killpg(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=180)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, err
    assert "Traceback" not in err and "distributed" not in err and "Error" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    m = re.fullmatch(r"dzc: interrupted: (\d+) of 4 sessions stored in DB \((\d+) left to do\)", lines[0])
    assert m and int(m[1]) + int(m[2]) == 4 and int(m[1]) >= 1, lines[0]
    with StationDB(db) as s:
        assert s.leases(live=False) == []               # this run's claims were released
        assert [Path(r["path"]).name for r in s.sessions()] == ["s0"]
    wait_until(lambda: not _group_alive(p.pid), 60, poll_s=0.2)   # the workers were stopped, not orphaned
    alive = _group_alive(p.pid)
    if alive:
        os.killpg(p.pid, signal.SIGKILL)
    assert not alive, "processes of the interrupted batch were left running"


def test_cli_errors(tmp_path, capsys):
    from dzc.cli import main
    db = str(tmp_path / "db.sqlite")
    assert main(["batch", str(tmp_path / "missing"), "--db", db]) == 2
    assert "missing: no such folder" in capsys.readouterr().err
    make_fake_session(tmp_path / "r" / "s")
    assert main(["batch", str(tmp_path / "r"), "--db", db, "--plate-model", "cubic"]) == 2
    assert "unknown plate model 'cubic'" in capsys.readouterr().err
    assert main(["batch", str(tmp_path / "r"), "--db", db, "--workers", "0"]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err
    assert main(["batch", str(tmp_path / "r"), "--db", str(tmp_path / "no" / "db.sqlite")]) == 2
    assert "folder of the station database does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse: mutually exclusive
        main(["batch", str(tmp_path / "r"), "--db", db, "--workers", "1", "--scheduler", "tcp://h:1"])


# --------------------------------------------------------------------------------------------
# the options of dzc batch through the CLI (fake solver; --scheduler: the module's cluster)
# --------------------------------------------------------------------------------------------
@pytest.fixture()
def cli_solver(monkeypatch):
    """``use(solve)``: ``dzc batch`` (dzc.cli.main) then runs ``run_batch`` with that solver."""
    import dzc.batch
    real = dzc.batch.run_batch

    def use(solve):
        monkeypatch.setattr(dzc.batch, "run_batch", lambda *a, **k: real(*a, solve=solve, **k))
    return use


def test_cli_checksum_content_sees_an_edit_that_keeps_size_and_mtime(tmp_path, client, cluster, capsys,
                                                                   cli_solver):
    """A frame rewritten with other bytes of the same size, its mtime put back: ``--checksum stat``
    (the default) cannot see it and skips the session; ``--checksum content`` re-solves it."""
    from dzc.cli import main
    cli_solver(counting_solve)
    seen = {}
    for method in ("stat", "content"):
        root = tmp_path / method
        s = make_fake_session(root / "s")
        db = tmp_path / f"{method}.sqlite"
        argv = ["batch", str(root), "--db", str(db), "--scheduler", cluster.scheduler_address, "--checksum", method]
        assert main(argv) == 0
        first = rows(db)["s"]["inputs_checksum"]
        f = s / "f01.fits"
        st = f.stat()
        f.write_bytes(b"Y" * st.st_size)                         # other bytes, the same size ...
        os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))         # ... and the old mtime
        assert (f.stat().st_size, f.stat().st_mtime_ns) == (st.st_size, st.st_mtime_ns)
        capsys.readouterr()
        assert main(argv) == 0
        seen[method] = solver_calls(root)["s"], capsys.readouterr().err, first, rows(db)["s"]
    calls, err, first, row = seen["stat"]
    assert calls == 1 and "batch: 0 ok, 0 failed, 1 skipped of 1 session(s)" in err
    assert first.startswith("stat:") and row["inputs_checksum"] == first and row["checksum_method"] == "stat"
    calls, err, first, row = seen["content"]
    assert calls == 2 and "batch: 1 ok, 0 failed, 0 skipped of 1 session(s)" in err
    assert first.startswith("content:") and row["inputs_checksum"] != first and row["checksum_method"] == "content"
    assert row["inputs_checksum"] == inputs_checksum(tmp_path / "content" / "s", "content")


def test_cli_retries_reruns_a_crashing_session(tmp_path, client, cluster, capsys, cli_solver):
    """``--retries N``: a session whose solver raises an unexpected exception runs N + 1 times,
    then is stored as failed saying so (exit 3); a negative N is refused before any work."""
    from dzc.cli import main
    cli_solver(counting_solve)
    for n in (0, 2):
        root = tmp_path / f"r{n}"
        make_fake_session(root / "crash", ctl={"crash": True})
        db = tmp_path / f"r{n}.sqlite"
        assert main(["batch", str(root), "--db", str(db), "--scheduler", cluster.scheduler_address,
                     "--retries", str(n)]) == 3
        assert solver_calls(root) == {"crash": n + 1}
        row = rows(db)["crash"]
        assert row["status"] == "failed" and row["error"].endswith(f"RuntimeError: boom (after {n} retries)")
    capsys.readouterr()
    assert main(["batch", str(tmp_path / "r0"), "--db", str(tmp_path / "x.sqlite"), "--retries", "-1"]) == 2
    assert capsys.readouterr().err == "dzc: error: --retries must be 0 or more, not -1\n"
    assert not (tmp_path / "x.sqlite").exists()


def test_cli_frame_parallel_yes_and_no(tmp_path, client, cluster, cli_solver):
    """``--frame-parallel``: auto runs a session's frames as cluster tasks (the solver gets an
    executor) only with fewer sessions than worker threads; ``yes`` / ``no`` force it either way."""
    from dzc.cli import main
    cli_solver(fake_solve)
    assert sum(client.nthreads().values()) == 2
    one = tmp_path / "one"
    make_fake_session(one / "s")
    two = tmp_path / "two"
    make_fake_session(two / "a")
    make_fake_session(two / "b", size=120)

    def executors(root, mode):
        db = tmp_path / f"{root.name}-{mode}.sqlite"
        assert main(["batch", str(root), "--db", str(db), "--scheduler", cluster.scheduler_address,
                     "--frame-parallel", mode]) == 0
        with StationDB(db) as s:
            res = [s.result(r["session_id"]) for r in s.sessions()]
        return sorted((r["used_executor"], r["workers"]) for r in res)

    assert executors(one, "auto") == [(True, None)]            # 1 session < 2 worker threads
    assert executors(one, "no") == [(False, 1)]                # sequential frames, no pool of its own
    assert executors(two, "auto") == [(False, 1), (False, 1)]  # 2 sessions: one per worker
    assert executors(two, "yes") == [(True, None), (True, None)]


@pytest.mark.timeout(300)
def test_cli_killed_worker_is_recorded_as_failed(tmp_path, capsys, cli_solver):
    """The KilledWorker branch: the solver kills its own worker process; with Dask's
    ``allowed-failures`` at 0 the scheduler gives the task up at once, and ``dzc batch`` (its own
    local cluster, ``--retries 0``) stores the session as failed with the reason, exit 3."""
    import dask
    from dzc.cli import main
    cli_solver(fake_solve)
    root = tmp_path / "r"
    s = make_fake_session(root / "doomed", ctl={"kill_worker": True})
    db = tmp_path / "db.sqlite"
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        rc = main(["batch", str(root), "--db", str(db), "--workers", "1", "--retries", "0",
                   "--frame-parallel", "no"])
    err = capsys.readouterr().err
    assert rc == 3, err
    row = rows(db)["doomed"]
    assert row["status"] == "failed" and row["astronomical_latitude_deg"] is None
    assert row["error"] == f"{s.resolve()}: the worker processing it died repeatedly (KilledWorker)"
    assert "FAILED" in err and "died repeatedly (KilledWorker)" in err
    assert "batch: 0 ok, 1 failed, 0 skipped of 1 session(s)" in err


# --------------------------------------------------------------------------------------------
# the real solver on small simulated sessions
# --------------------------------------------------------------------------------------------
SITES = [  # (station, lat, lon, xi, eta): four stations far apart, so a mix-up cannot pass
    ("XIAN", 34.316, 109.121, 3.0, -4.0),
    ("ZURICH", 47.378, 8.548, -6.0, 2.0),
    ("HANNOVER", 52.386, 9.712, 1.5, 5.0),
    ("RIGA", 56.951, 24.116, -2.0, -7.5),
]


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    """4 small simulated sessions (4 frames = 2 opposite pairs each) under ROOT/STATION/night1."""
    from dzc.simulate import SimConfig, simulate_session
    root = tmp_path_factory.mktemp("survey")
    truth = {}
    for k, (name, lat, lon, xi, eta) in enumerate(SITES):
        cfg = SimConfig.preset("small", scheme="pairs", n_frames=4, seed=11 + k, lat_deg=lat, lon_deg=lon,
                               xi_arcsec=xi, eta_arcsec=eta)
        t = simulate_session(root / name / "night1", cfg)
        (root / name / "night1" / "truth.json").rename(root / f"{name}.truth.json")  # keep folders clean
        truth[name] = t
    return root, truth


def marked_solve(path, **kwargs):
    """The real solver; the first session to start (it takes ``victim.lock`` beside the stations)
    leaves a pid file in its folder and waits there, mid-task, to be killed (kill test): a fixed
    delay before the kill would race the solver, which takes well under a second."""
    from dzc.solve import solve_session
    lock = Path(path).parent.parent / "victim.lock"
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return solve_session(path, **kwargs)
    os.close(fd)
    (Path(path) / f"running.{os.getpid()}.pid").write_text(str(os.getpid()))
    wait_until(lambda: False, HOLD_S, poll_s=0.1)   # killed here; the retry on another worker finds the lock taken
    return solve_session(path, **kwargs)


def check_against_truth(db, truth, tol_arcsec=1.0):
    with StationDB(db, create=False) as s:
        got = {r["station"]: r for r in s.sessions()}
        assert set(got) == set(truth)
        for name, t in truth.items():
            r = got[name]
            assert r["status"] == "ok", r["error"]
            assert r["n_frames"] == 4 and r["n_pairs_used"] >= 1
            dphi = (r["astronomical_latitude_deg"] - t["astronomical_latitude_deg"]) * 3600
            dlam = (r["astronomical_longitude_deg"] - t["astronomical_longitude_deg"]) * 3600
            assert abs(dphi) < tol_arcsec and abs(dlam) < tol_arcsec / 0.5, (name, dphi, dlam)
            assert abs(r["xi_arcsec"] - t["xi_arcsec"]) < tol_arcsec, name
            assert abs(r["eta_arcsec"] - t["eta_arcsec"]) < tol_arcsec, name
            assert r["geodetic_latitude_deg"] == pytest.approx(t["geodetic_latitude_deg"], abs=1e-6)
            assert r["plate_model"] == "affine+radial" and r["software_version"]
            full = s.result(r["session_id"])
            assert len(full["frames"]) == 4 and full["settings"]["plate_model"] == "affine+radial"
        c = s.counts()
        assert c["frames"] == 4 * len(truth) and c["stations"] == len(truth)


def test_real_solver_four_sessions_resume(tmp_path, client, survey):
    root, truth = survey
    db = tmp_path / "stations.sqlite"
    worker_pids = set(client.run(os.getpid).values())
    summ = run_batch(root, db, client=client)
    assert (summ.ok, summ.failed, summ.skipped) == (4, 0, 0), summ.sessions
    check_against_truth(db, truth)
    with StationDB(db) as s:  # solved in the cluster's workers (which one took which is not asserted)
        assert {int(r["worker"].rsplit(":", 1)[1]) for r in s.sessions()} <= worker_pids
    summ2 = run_batch(root, db, client=client)
    assert (summ2.ok, summ2.failed, summ2.skipped) == (0, 0, 4)
    # the GIS export has the four stations at their geodetic positions
    from dzc.db import export
    gj = json.loads(export(db, "geojson"))
    pts = {f["properties"]["station"]: f["geometry"]["coordinates"] for f in gj["features"]}
    assert pts["RIGA"] == pytest.approx([24.116, 56.951], abs=1e-9)


# its own waits (the kill up to 120 s, the killed worker's restart up to 600 s) must fit in its
# timeout: under the default 300 s a slow restart on a busy fresh clone ended in pytest-timeout's
# os._exit of the whole pytest worker ("node down: Not properly terminated", seen at stop 34)
@pytest.mark.timeout(900)
def test_real_solver_worker_killed_mid_session(tmp_path, client, survey):
    root, truth = survey
    for p in [*root.glob("*/night1/running.*.pid"), root / "victim.lock"]:
        p.unlink(missing_ok=True)
    db = tmp_path / "stations.sqlite"
    worker_pids = set(client.run(os.getpid).values())
    killed = []

    def kill_the_victim():
        for pidfile in root.glob("*/night1/running.*.pid"):
            pid = int(pidfile.read_text() or 0)
            if pid in worker_pids:
                os.kill(pid, signal.SIGKILL)
                killed.append((pidfile.parent.parent.name, pid))
                return True
        return False

    def killer():
        wait_until(kill_the_victim, 120)

    t = threading.Thread(target=killer)
    t.start()
    summ = run_batch(root, db, client=client, solve=marked_solve)
    t.join()
    assert killed
    assert (summ.ok, summ.failed) == (4, 0), summ.sessions
    check_against_truth(db, truth)
    with StationDB(db) as s:
        victim = next(r for r in s.sessions() if r["station"] == killed[0][0])
        assert not victim["worker"].endswith(f":{killed[0][1]}")
    # the nanny restarts the killed worker; on a fresh clone the other test process may be
    # compiling the numba kernels and building the blind index on both cores meanwhile (a clean-
    # clone run once took over 180 s for the restart), so wait patiently: the later tests need it
    client.wait_for_workers(2, timeout=600)


def test_real_solver_frames_in_parallel_same_result(tmp_path, client, survey):
    """One session on two workers: frames run as Dask tasks; same numbers as sequential."""
    root, truth = survey
    one = root / "ZURICH"
    a = run_batch(one, tmp_path / "a.sqlite", client=client, frame_parallel=True)
    b = run_batch(one, tmp_path / "b.sqlite", client=client, frame_parallel=False)
    assert a.ok == b.ok == 1
    with StationDB(tmp_path / "a.sqlite") as sa, StationDB(tmp_path / "b.sqlite") as sb:
        ra, rb = sa.sessions()[0], sb.sessions()[0]
    assert ra["astronomical_latitude_deg"] == pytest.approx(rb["astronomical_latitude_deg"], abs=1e-10), (ra, rb)
    assert ra["astronomical_longitude_deg"] == pytest.approx(rb["astronomical_longitude_deg"], abs=1e-10)


def test_real_solver_failing_session_recorded(tmp_path, client, survey):
    """A session without an opposite pair fails with the solver's error; the others go on."""
    root, truth = survey
    r2 = tmp_path / "r"
    import shutil
    shutil.copytree(root / "XIAN", r2 / "XIAN")
    (r2 / "BAD" / "n1").mkdir(parents=True)
    for f in sorted((root / "RIGA" / "night1").glob("frame_00[02].fits")):  # two frames at 0 deg
        shutil.copy(f, r2 / "BAD" / "n1" / f.name)
    db = tmp_path / "db.sqlite"
    summ = run_batch(r2, db, client=client)
    assert (summ.ok, summ.failed) == (1, 1)
    with StationDB(db) as s:
        bad = next(r for r in s.sessions() if r["station"] == "BAD")
    assert bad["status"] == "failed" and "opposite pair" in bad["error"] and "n1" in bad["error"]


def test_cli_batch_on_a_scheduler(tmp_path, cluster, survey, capsys):
    """``dzc batch --scheduler``: exit 3 when a session failed, 0 when all are ok; dzc db show."""
    import shutil
    from dzc.cli import main
    root, truth = survey
    r2 = tmp_path / "r"
    shutil.copytree(root / "HANNOVER", r2 / "HANNOVER")
    (r2 / "BAD" / "n1").mkdir(parents=True)
    shutil.copy(root / "RIGA" / "night1" / "frame_000.fits", r2 / "BAD" / "n1")
    db = str(tmp_path / "db.sqlite")
    assert main(["batch", str(r2), "--db", db, "--scheduler", cluster.scheduler_address]) == 3
    assert main(["db", "show", "--db", db]) == 0
    out = capsys.readouterr().out
    assert "HANNOVER" in out and "failed" in out and "opposite pair" in out
    shutil.rmtree(r2 / "BAD")
    assert main(["batch", str(r2), "--db", db, "--scheduler", cluster.scheduler_address]) == 0
    with StationDB(db) as s:
        assert [r["status"] for r in s.sessions() if r["station"] == "HANNOVER"] == ["ok"]


@pytest.mark.timeout(600)
def test_cli_batch_default_local_cluster_end_to_end(tmp_path, survey, capsys):
    """``dzc batch ROOT --db X`` as a user types it: no --scheduler, no --workers (dzc's own
    LocalCluster, one worker process per core), the real solver, two small sessions; -v shows
    the cluster's debug line; the workers are gone when the command returns."""
    import shutil

    import psutil
    from dzc.batch import _cores
    from dzc.cli import main
    root, truth = survey
    r2 = tmp_path / "r"
    for name in ("XIAN", "RIGA"):
        shutil.copytree(root / name, r2 / name)
    db = tmp_path / "stations.sqlite"
    assert main(["batch", str(r2), "--db", str(db), "-v"]) == 0
    err = capsys.readouterr().err
    assert f"DEBUG dzc.batch: batch: local Dask cluster of {_cores()} worker process(es)" in err
    assert "batch: 2 ok, 0 failed, 0 skipped of 2 session(s)" in err
    check_against_truth(db, {k: truth[k] for k in ("XIAN", "RIGA")})
    with StationDB(db) as s:
        pids = {int(r["worker"].rsplit(":", 1)[1]) for r in s.sessions()}
    assert pids and os.getpid() not in pids     # solved in worker processes, not in the client
    assert wait_until(lambda: not any(psutil.pid_exists(p) for p in pids), 60), "workers left running"


def test_linked_night_keeps_its_station(tmp_path):
    """ROOT/STATION_A/night1 -> a folder elsewhere: found once, under its station's name."""
    from dzc.batch import find_sessions, station_name

    archive = tmp_path / "archive" / "n1"
    archive.mkdir(parents=True)
    (archive / "f.fits").write_bytes(b"")
    root = tmp_path / "survey"
    (root / "STATION_A").mkdir(parents=True)
    (root / "STATION_A" / "night1").symlink_to(archive, target_is_directory=True)
    (root / "STATION_B" / "night2").mkdir(parents=True)
    (root / "STATION_B" / "night2" / "f.fits").write_bytes(b"")
    found = find_sessions(root)
    assert [p.relative_to(root.resolve()).as_posix() for p in found] == ["STATION_A/night1", "STATION_B/night2"]
    assert [station_name(p, root) for p in found] == ["STATION_A", "STATION_B"]


def test_lease_keeper_retries_after_a_failed_renewal(tmp_path, monkeypatch):
    """One failed renewal (the database locked) used to end the keeper thread for the run: its
    claims then lapsed and another run could solve the same sessions at the same time."""
    import threading

    from dzc import db as dzcdb
    from dzc.batch import _LeaseKeeper

    calls, second = [], threading.Event()
    real = dzcdb.StationDB.renew_leases

    def flaky(self, owner, lease_s=dzcdb.LEASE_S):
        calls.append(owner)
        if len(calls) == 1:
            raise dzcdb.DzcError("cannot write the station database (database is locked)")
        second.set()
        return real(self, owner, lease_s)

    monkeypatch.setattr(dzcdb.StationDB, "renew_leases", flaky)
    f = tmp_path / "st.sqlite"
    dzcdb.StationDB(f).close()
    with _LeaseKeeper(f, "me", lease_s=0.25):
        assert second.wait(30), calls
    assert len(calls) >= 2


def _solve_option_values(tmp_path):
    """A value (other than the default) for every option of ``dzc solve``'s solve settings
    (dzc.cli.solve.add_solve_options), generated from the parser: ``{option: [argv, …]}``
    (every choice of an option with choices)."""
    import argparse

    from dzc.calib import MASTER_FILES
    from dzc.cli.solve import add_solve_options

    p = argparse.ArgumentParser()
    add_solve_options(p)
    some_file = tmp_path / "input.fits"
    some_file.write_bytes(b"x")
    calib = tmp_path / "calib"
    calib.mkdir()
    for name in MASTER_FILES.values():
        (calib / name).write_bytes(b"x")
    instrument = tmp_path / "instrument.json"
    instrument.write_text('{"format": "dzc-instrument", "format_version": 1}')
    values = {}
    for a in p._actions:
        if not a.option_strings or a.dest == "help":
            continue
        opt = a.option_strings[-1]
        if a.nargs == 0:
            values[opt] = [[opt]]
        elif a.choices:
            values[opt] = [[opt, c] for c in a.choices if c != a.default]
        elif a.type is float:
            values[opt] = [[opt, "7.5"]]
        elif a.dest == "plate_model":
            values[opt] = [[opt, "affine"]]
        elif a.dest == "calib":
            values[opt] = [[opt, str(calib)]]
        elif a.dest == "instrument":
            values[opt] = [[opt, str(instrument)]]
        else:   # a file name
            values[opt] = [[opt, str(some_file)]]
    return values


def test_every_solve_option_is_a_batch_option_and_changes_the_settings_hash(tmp_path):
    from dzc.cli import build_parser
    from dzc.cli.solve import settings_from_args

    values = _solve_option_values(tmp_path)
    assert {"--fill-method", "--eop", "--allow-eop-extrapolation", "--no-blind", "--approx-lat", "--max-gap"} <= set(values)
    parser = build_parser()
    base = ["batch", str(tmp_path), "--db", str(tmp_path / "s.db")]

    def settings_of(argv):
        args = parser.parse_args(base + argv)
        return batch_settings(settings_from_args(args))

    default = settings_of([])
    assert default == batch_settings()   # the options' defaults are the solver's
    for opt, argvs in values.items():
        hashes = {settings_hash(settings_of(argv)) for argv in argvs}
        # every value changes it (but the choice that is the default when the option is not given)
        assert len(hashes - {settings_hash(default)}) >= max(1, len(argvs) - 1), \
            f"dzc batch {opt} does not change the settings hash"
        for argv in argvs:   # and dzc solve takes the option with the same meaning
            assert settings_from_args(parser.parse_args(["solve", "sess"] + argv)) == \
                settings_from_args(parser.parse_args(base + argv)), opt


def test_batch_settings_are_the_solve_settings_with_file_identities(tmp_path):
    from dzc.solve import SolveSettings

    eop = tmp_path / "finals.txt"
    eop.write_text("x")
    s = batch_settings(SolveSettings(fill_method="paper"), eop_file=str(eop))
    assert s["fill_method"] == "paper" and s["eop_file"] == str(eop.resolve())
    assert s["files"]["eop_file"]["size"] == 1 and s["files"]["catalog"]["default"] is True
    assert SolveSettings.from_dict(s) == SolveSettings(fill_method="paper", eop_file=str(eop.resolve()))
    with pytest.raises(TypeError, match="fill_metod"):
        batch_settings(fill_metod="paper")
