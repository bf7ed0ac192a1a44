"""Live mode: frames copied into a folder one by one while ``watch`` runs."""
from __future__ import annotations

import json
import math
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import dzc.solve as S
from dzc.errors import DzcError, SessionError
from dzc.frames import make_header, read_frame_info, read_session, write_frame
from dzc.solve import SolveSettings, prepare_frames, solve_sessions
from dzc.watch import FrameWatcher, frame_is_complete, is_temporary_name, watch

ROT = [45.0 * i for i in range(8)] + [45.0 * (7 - i) for i in range(8)]


def _write_frames(folder: Path, n: int = 8, size: int = 32) -> list[Path]:
    """n small frames that follow the frame contract (the papers' rotation cycle)."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    rng = np.random.default_rng(0)
    for i in range(n):
        h = make_header(date_obs=f"2026-03-01T14:{10 + i:02d}:00", exptime_s=1.0, focal_length_mm=600.0,
                        pixel_size_x_um=9.0, site_lat_deg=34.3, site_lon_deg=109.1, site_height_m=400.0,
                        rotation_deg=ROT[i], tilt_x_arcsec=0.5, tilt_y_arcsec=-0.2)
        p = folder / f"f{i + 1:02d}.fits"
        write_frame(p, rng.integers(100, 200, (size, size)).astype(np.uint16), h)
        paths.append(p)
    return paths


class StandInSolver:
    """Records the calls; σ shrinks as 1/√pairs like a real session (for the mechanics only)."""

    def __init__(self, delay_s: float = 0.0):
        self.calls, self.caches, self.delay_s = [], [], delay_s

    def __call__(self, paths, *, catalog=None, plate_model="affine", fill=True, cache=None, **kw):
        self.calls.append([Path(p).name for p in paths])
        self.caches.append(cache)
        cache.setdefault("frames_seen", set()).update(Path(p).name for p in paths)
        time.sleep(self.delay_s)
        n_pairs = max(1, len(paths) - 4)  # the papers' cycle: frame 5 completes the first pair
        s = 0.3 / math.sqrt(n_pairs)
        return {"astronomical_latitude_deg": 34.3 + 1e-6 * len(paths), "astronomical_longitude_deg": 109.1,
                "sigma_latitude_arcsec": s, "sigma_longitude_arcsec": s, "xi_arcsec": 1.0, "eta_arcsec": -0.5,
                "pairs_used": n_pairs, "frames": [{"file": Path(p).name} for p in paths]}


def _copy_one_by_one(src: list[Path], dst: Path, pause_s: float, wait_after=None):
    """Copy like a slow capture program: a .part file first, then the final name; one frame
    (f03) is written in place in two halves with a pause, as a naive writer would.
    ``wait_after(k)``, if given, is called after the k-th frame (1-based) is in place."""
    for k, p in enumerate(src, 1):
        data = p.read_bytes()
        if p.name == "f03.fits":
            target = dst / p.name
            with open(target, "wb") as fh:
                fh.write(data[: len(data) // 2])
                fh.flush()
                time.sleep(pause_s * 3)  # longer than two polls: watch must still not take it
                fh.write(data[len(data) // 2:])
        else:
            part = dst / (p.name + ".part")
            part.write_bytes(data[: len(data) // 3])
            time.sleep(pause_s)
            part.write_bytes(data)
            part.rename(dst / p.name)
        if wait_after is not None:
            wait_after(k)
        time.sleep(pause_s)


def test_names_and_completeness(tmp_path):
    for name in ("f01.fits.part", ".f01.fits", "f01.fits.tmp123", "~f01.fits", "f01.fits~", "notes.txt",
                 "result.json", "f01.fits.crdownload"):
        assert is_temporary_name(name), name
    for name in ("f01.fits", "F01.FIT", "x.fts", "c.fits.fz"):
        assert not is_temporary_name(name), name
    (p,) = _write_frames(tmp_path / "a", n=1, size=64)
    assert frame_is_complete(p)
    data = p.read_bytes()
    cut = tmp_path / "cut.fits"
    for n in (100, 2880, 2880 + 100, len(data) - 10):
        cut.write_bytes(data[:n])
        assert not frame_is_complete(cut), n
    cut.write_bytes(b"garbage" * 1000)
    assert not frame_is_complete(cut)


def test_watcher_needs_two_stable_polls(tmp_path):
    src = _write_frames(tmp_path / "src", n=1)
    live = tmp_path / "live"
    live.mkdir()
    w = FrameWatcher(live)
    shutil.copy(src[0], live / "f01.fits")
    assert w.poll() == []               # first sight
    assert [p.name for p in w.poll()] == ["f01.fits"]  # unchanged at the second poll
    assert w.poll() == []               # taken once only
    # a stable file that is not a frame (a FITS without the contract's keywords) is reported once
    from astropy.io import fits
    fits.PrimaryHDU(np.zeros((8, 8), np.int16)).writeto(live / "flat.fits")
    w.poll(); w.poll()
    assert "DATE-OBS" in w.ignored["flat.fits"]


def test_watch_frames_copied_one_by_one(tmp_path):
    src = _write_frames(tmp_path / "src", n=8)
    live = tmp_path / "live"
    live.mkdir()
    out = tmp_path / "out" / "result.json"
    solver = StandInSolver()
    updates, frames_taken = [], []
    poll = 0.05
    # event-driven: the copier writes frame k+1 only once the watcher has taken frame k, so the
    # sequence of solutions does not depend on how busy the machine is
    taken = {k: threading.Event() for k in range(1, len(src) + 1)}

    def on_frame(p, n, k):
        frames_taken.append((p.name, n, k))
        taken[n].set()

    def wait_taken(k):
        assert taken[k].wait(60), f"frame {k} was not taken within 60 s"

    copier = threading.Thread(target=_copy_one_by_one, args=(src, live, 2 * poll), kwargs={"wait_after": wait_taken})
    copier.start()
    try:
        summary = watch(live, out=out, poll_s=poll, idle_s=3.0, target_sigma_arcsec=0.2, solve=solver,
                        on_update=updates.append, on_frame=on_frame)
    finally:
        copier.join()
    assert summary.reason == "idle"
    assert [p.name for p in summary.frames] == [p.name for p in src]
    # every frame that was solved was whole: the solver only saw complete, final names
    for call in solver.calls:
        assert all(n.endswith(".fits") for n in call)
    # one solution per new opposite pair: (1,5) (2,6) (3,7) (4,8) -> after frames 5, 6, 7, 8
    assert [len(c) for c in solver.calls] == [5, 6, 7, 8]
    assert [u.n_pairs for u in updates] == [1, 2, 3, 4]
    assert [u.new_pair for u in updates] == [("f01.fits", "f05.fits"), ("f02.fits", "f06.fits"),
                                             ("f03.fits", "f07.fits"), ("f04.fits", "f08.fits")]
    # the same cache dict is handed to every solution (per-frame work is not redone)
    assert all(c is solver.caches[0] for c in solver.caches) and solver.caches[0]["frames_seen"]
    # σ = 0.3/√pairs falls below 0.2 at the third solution: said once
    assert [u.first_converged for u in updates] == [False, False, True, False]
    assert summary.converged_after_pairs == 3
    res = json.loads(out.read_text())
    assert len(res["frames"]) == 8
    assert not list(out.parent.glob(".*tmp"))  # no temporary left


def test_watch_stop_event_and_bad_folder(tmp_path):
    live = tmp_path / "live"
    live.mkdir()
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    t0 = time.monotonic()
    summary = watch(live, poll_s=0.05, stop=stop, solve=StandInSolver())
    assert summary.reason == "stopped" and time.monotonic() - t0 < 3
    assert summary.result is None and not (live / "result.json").exists()
    with pytest.raises(SessionError, match="not a folder"):
        watch(tmp_path / "missing", solve=StandInSolver())


def test_watch_keeps_going_when_a_solution_fails(tmp_path, caplog):
    """The first solution (5 frames, 1 pair) fails; the watch logs it, writes no result, goes
    on, and solves again when the sixth frame (the second pair) arrives.  The sixth frame is
    written only after the failure (event-driven), so the error handler is really reached."""
    src = _write_frames(tmp_path / "src", n=6)
    live = tmp_path / "live"
    live.mkdir()
    for p in src[:5]:
        shutil.copy(p, live / p.name)
    calls, failed = [], threading.Event()
    out = live / "result.json"

    def failing(paths, **kw):
        calls.append(len(paths))
        if len(paths) == 5:
            failed.set()
            raise DzcError("too few stars identified", path=paths[-1])
        return StandInSolver()(paths, **kw)

    def sixth():
        assert failed.wait(60)
        assert not out.exists()          # the failed solution wrote nothing
        shutil.copy(src[5], live / src[5].name)

    t = threading.Thread(target=sixth)
    t.start()
    with caplog.at_level("WARNING", logger="dzc"):
        summary = watch(live, out=out, poll_s=0.02, idle_s=2.0, solve=failing)
    t.join()
    assert calls == [5, 6] and summary.n_pairs == 2 and summary.result is not None
    assert "solution not updated" in caplog.text and "too few stars identified" in caplog.text
    assert json.loads(out.read_text())["pairs_used"] == 2


def test_cli_watch_idle(tmp_path, capsys, monkeypatch):
    from dzc.cli import main
    import dzc.watch as dw

    live = tmp_path / "live"
    _write_frames(live, n=6)
    solver = StandInSolver()
    real_watch = dw.watch
    monkeypatch.setattr(dw, "watch", lambda *a, **k: real_watch(*a, solve=solver, **k))
    assert main(["watch", str(live), "--idle", "0.5", "--poll", "0.05", "--target-sigma", "0.3",
                 "--report", str(tmp_path / "r.html")]) == 0
    out = capsys.readouterr().out
    # σ = 0.21" ≤ 0.3" but from 2 pairs: not converged (a watch needs 3 pairs)
    assert "pairs  2" in out and "Φ 34.300" in out and "converged:" not in out and "stopped (no new frame" in out
    assert "not reached" in out
    assert (live / "result.json").exists() and (tmp_path / "r.html").exists()
    assert main(["watch", str(live), "--idle", "-1"]) == 2


@pytest.fixture(scope="module")
def simulated_frames(tmp_path_factory):
    """Eight real frames of the small preset (the first half of the papers' cycle: 4 pairs)."""
    from astropy.utils import iers

    iers.conf.auto_download = False
    from dzc.simulate import SimConfig, simulate_session

    folder = tmp_path_factory.mktemp("sim8")
    truth = simulate_session(folder, SimConfig.preset("small", n_frames=8, seed=3))
    return sorted(folder.glob("*.fits")), truth


def test_watch_real_solve_frames_copied_one_by_one(simulated_frames, tmp_path):
    """The real solver on simulated frames arriving one by one: one solution per new pair,
    per-frame work cached, the running solution close to the truth."""
    src, truth = simulated_frames
    live = tmp_path / "live"
    live.mkdir()
    updates, taken = [], []
    cond = threading.Condition()

    def on_update(u):
        with cond:
            updates.append(u)
            cond.notify_all()

    def on_frame(path, n_frames, n_pairs):
        with cond:
            taken.append(path.name)
            cond.notify_all()

    def wait_after(k):
        # like a camera that takes a frame every ~20 s: the next frame comes after watch has
        # taken this one (and solved, when it completed a pair); never longer than 60 s
        with cond:
            cond.wait_for(lambda: len(taken) >= k and len(updates) >= max(0, k - 4), timeout=60)

    from dzc.solve import solve_session

    new_work = []   # frames whose per-frame work each solution had to do (not in the cache)

    def frame_work(cache):   # the cache's per-frame entries (not stage 2's memo)
        return len([k for k in cache if k != ("stage2-memo",)])

    def counting_solve(paths, **kw):
        before = frame_work(kw["cache"])
        r = solve_session(paths, **kw)
        new_work.append(frame_work(kw["cache"]) - before)
        return r

    copier = threading.Thread(target=_copy_one_by_one, args=(src, live, 0.05, wait_after))
    copier.start()
    try:
        summary = watch(live, poll_s=0.05, idle_s=2.0, target_sigma_arcsec=1.0, on_update=on_update,
                        on_frame=on_frame, solve_kwargs={"workers": 1}, solve=counting_solve)
    finally:
        copier.join()
    assert summary.reason == "idle" and len(summary.frames) == 8
    assert [u.n_pairs for u in updates] == [1, 2, 3, 4]
    res = json.loads((live / "result.json").read_text())
    assert len(res["frames"]) == 8 and len(res["pairs"]) == 4
    err_lat = (res["astronomical_latitude_deg"] - truth["astronomical_latitude_deg"]) * 3600
    err_lon = ((res["astronomical_longitude_deg"] - truth["astronomical_longitude_deg"]) * 3600
               * math.cos(math.radians(truth["astronomical_latitude_deg"])))
    assert abs(err_lat) < 5 * res["sigma_latitude_arcsec"] + 0.05
    assert abs(err_lon) < 5 * res["sigma_longitude_arcsec"] + 0.05
    # per-frame work is cached: every solution after the first processed only the new frames
    # (counted, not timed: timings are unreliable on a loaded machine)
    print("solve times", [round(u.solve_s, 2) for u in updates], "new frames per solution", new_work)
    assert sum(new_work) == 8 and all(n <= 2 for n in new_work[1:])


def test_cli_watch_without_any_pair_exits_1(tmp_path, capsys):
    from dzc.cli import main

    live = tmp_path / "empty"
    live.mkdir()
    assert main(["watch", str(live), "--idle", "0.2", "--poll", "0.05"]) == 1
    assert not (live / "result.json").exists()
    assert main(["watch", str(tmp_path / "nope"), "--idle", "0.2"]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_watch_default_solver_measures_each_frame_as_it_arrives(simulated_frames, tmp_path):
    """With the default solver each frame's stars are measured and identified when it is taken
    (dzc.solve.prepare_frames): every frame gets a latency, the solutions find every frame in the
    cache, and the last one is the plain solve of all frames (same settings, same numbers)."""
    from dzc.solve import SolveSettings, solve_sessions

    src, _ = simulated_frames
    live = tmp_path / "live"
    live.mkdir()
    processed, updates = [], []
    cond = threading.Condition()

    def on_processed(path, latency_s, solved):
        with cond:
            processed.append((path.name, latency_s, solved))
            cond.notify_all()

    def wait_after(k):
        with cond:
            cond.wait_for(lambda: len(processed) >= k, timeout=120)

    copier = threading.Thread(target=_copy_one_by_one, args=(src, live, 0.05, wait_after))
    copier.start()
    try:
        summary = watch(live, poll_s=0.05, idle_s=2.0, on_update=updates.append, on_processed=on_processed,
                        solve_kwargs={"workers": 1}, learn_defects=False)
    finally:
        copier.join()
    assert [p[0] for p in processed] == [p.name for p in src]
    assert [p[2] for p in processed] == [False] * 4 + [True] * 4       # frames 5-8 complete the pairs
    assert set(summary.latency_s) == {p.name for p in src} and all(v >= 0 for v in summary.latency_s.values())
    assert len(updates) == 4 and all(u.latency_s >= u.solve_s * 0.5 for u in updates)
    res = json.loads((live / "result.json").read_text())
    plain = solve_sessions(sorted(live.glob("*.fits")), SolveSettings(defects="cache"), workers=1)[-1].to_dict()
    # the watch reuses plates fitted about a vertical within the refraction iteration's tolerance
    # (dzc.solve._Stage2Memo): the same numbers to 0.1 mas
    assert abs(res["astronomical_latitude_deg"] - plain["astronomical_latitude_deg"]) * 3600 < 2e-4
    assert abs(res["astronomical_longitude_deg"] - plain["astronomical_longitude_deg"]) * 3600 < 2e-4
    assert res["sigma_latitude_arcsec"] == pytest.approx(plain["sigma_latitude_arcsec"], rel=1e-3)
    assert res["pairs_used"] == plain["pairs_used"] and res["frames_used"] == plain["frames_used"]


# ------------------------------------------------- stage 2 again after each pair (dzc.solve._Stage2Memo)

def _counting_fit(monkeypatch):
    calls = []
    real = S._fit

    def fit(*a, **k):
        calls.append(a[0].info.name)
        return real(*a, **k)

    monkeypatch.setattr(S, "_fit", fit)
    return calls


def test_incremental_solves_reuse_stage_2_and_match_the_plain_solve(simulated_frames, monkeypatch):
    """Stage 2 solved again after each new pair (as dzc watch does): with a ``cache`` the plates,
    pairs and filling decisions of the earlier solves are reused where their inputs are the same
    (``dzc.solve._Stage2Memo``), and the result is the plain solve's to the refraction
    iteration's tolerance (0.1 mas)."""
    paths, _ = simulated_frames
    infos = [read_frame_info(p) for p in paths]
    st = SolveSettings(defects="cache")
    cache: dict = {}
    dm = prepare_frames(infos, st, cache=cache)
    calls = _counting_fit(monkeypatch)
    # frames arriving: a solve after each new opposite pair (frames 5, 6, …: the way back)
    for n in range(5, len(infos) + 1):
        calls.clear()
        last = solve_sessions(infos[:n], st, cache=cache, defect_map=dm, workers=1)[-1].to_dict()
    # the last solve added one frame (one new pair): only a few plates were fitted again
    assert len(calls) <= 4, calls
    calls.clear()
    plain = solve_sessions(infos, st, defect_map=dm, workers=1)[-1].to_dict()
    assert len(calls) >= len(infos)    # no cache: no memo, every plate fitted again
    for k in ("astronomical_latitude_deg", "astronomical_longitude_deg"):
        assert abs(last[k] - plain[k]) * 3600 < 2e-4, k
    for k in ("sigma_latitude_arcsec", "sigma_longitude_arcsec"):
        assert last[k] == pytest.approx(plain[k], rel=1e-3), k
    assert last["pairs_used"] == plain["pairs_used"]
    assert [p["frames"] for p in last["pairs"]] == [p["frames"] for p in plain["pairs"]]
    assert last["warnings"] == plain["warnings"]


def test_memo_refits_a_plate_when_the_vertical_moves(simulated_frames):
    """A plate fitted about one vertical is not reused for another more than the tolerance away."""
    from dzc.geometry import unit_from_lonlat_deg

    paths, _ = simulated_frames
    res = solve_sessions(paths, SolveSettings(defects="off"), workers=1)[-1]
    w = next(w for w in res.works if w.outcome.ok)
    memo = S._Stage2Memo()
    lat, lon = res.data["astronomical_latitude_deg"], res.data["astronomical_longitude_deg"]
    z = unit_from_lonlat_deg(lon, lat)
    a = memo.fit(w, z, res_settings := SolveSettings(defects="off"))
    assert memo.fit(w, unit_from_lonlat_deg(lon, lat + 0.1 / 3600), res_settings) is a       # 0.1″: the same
    b = memo.fit(w, unit_from_lonlat_deg(lon, lat + 1.0 / 3600), res_settings)                 # 1″: refitted
    assert b is not a and not np.allclose(b.dirs, a.dirs, rtol=0, atol=1e-12)
    assert memo.fit(w, z, res_settings.replace(plate_model="similarity")) is not a                 # other settings


def test_read_session_takes_headers_read_already(simulated_frames):
    paths, _ = simulated_frames
    a = read_session(paths)
    b = read_session([read_frame_info(p) for p in reversed(paths)])
    assert [f.name for f in a.frames] == [f.name for f in b.frames]
    assert a.pairs == b.pairs and a.warnings == b.warnings
