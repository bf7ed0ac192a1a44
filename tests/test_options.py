"""Every documented option and every degraded mode has an observable effect (issue 15, part 5).

Each test makes the situation (a simulated session, headers edited with astropy, frames removed
or blanked) and asserts what the option or the degraded mode does: a value in the result, a
warning's text, an exit code, a line on stderr.  Degraded modes already tested elsewhere (not
repeated here):

* only one opposite pair — tests/test_honest.py::test_one_pair_is_honest
* no TILTX/TILTY in any frame (refused; --assume-level) — test_honest.py::test_missing_tilt_refuses_or_counts_the_assumed_level
* tilt readings that fail the tilt check — test_honest.py::test_wrong_tilt_readings_are_caught
* header position wrong: ξ, η not reported — test_honest.py::test_header_position_two_degrees_off,
  ::test_max_deflection_option; far off, blind identification used —
  tests/test_defects.py::test_header_position_far_off_is_solved_blindly_with_the_warning
* pairs scattering differently in latitude and longitude — test_honest.py::test_timing_jitter_gives_a_larger_longitude_sigma
* frames of several set-ups / a stray frame — test_honest.py::test_two_nights_in_one_folder_are_two_sessions,
  ::test_a_stray_frame_after_a_gap_is_not_a_session
* frames skipped while reading (damaged files) — tests/test_damaged_frames.py
* filling of cloudy frames, --no-fill — tests/test_solve_fill.py

The session: 8 small-preset frames at 0/180/45/225/90/270/135/315° (4 opposite pairs, each frame
with exactly one partner, so editing one pair cannot re-pair the others), a cloud over half of
frame 2 (filled from frames 1 and 3).  Solved once for the reference (module fixture); the
variants are copies with edited headers or pixels.
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits
from astropy.time import Time

from dzc.cli import main
from dzc.errors import SolveError
from dzc.simulate import SimConfig, simulate_session
from dzc.solve import solve_session

ANGLES = (0.0, 180.0, 45.0, 225.0, 90.0, 270.0, 135.0, 315.0)
CLOUDY = 2
#: the reference solve's settings; library solves with these share the per-frame work (CACHE)
REF = dict(workers=1, blind=False, defects="session")
CACHE: dict = {}


@pytest.fixture(autouse=True)
def _restore_dzc_logger():
    """dzc.cli.main installs a handler on the captured stderr; put the logger back after."""
    import logging
    lg = logging.getLogger("dzc")
    saved = lg.handlers[:], lg.level, lg.propagate
    yield
    lg.handlers[:], lg.level, lg.propagate = saved


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("options") / "night"
    cfg = SimConfig.preset("small", scheme="list", rotation_angles_deg=ANGLES, seed=23, clouds=(CLOUDY,),
                           cloud_cover=0.5)
    truth = simulate_session(d, cfg)
    (d / "truth.json").rename(d.parent / "truth.json")
    return d, truth


@pytest.fixture(scope="module")
def base(sim, tmp_path_factory):
    d, _ = sim
    with pytest.MonkeyPatch.context() as mp:   # module scope: its own instrument defect maps
        mp.setenv("DZC_DEFECTS_DIR", str(tmp_path_factory.mktemp("defect-maps")))
        return solve_session(d, cache=CACHE, **REF).to_dict()


def frame(i: int) -> str:
    return f"frame_{i:03d}.fits"


def copy_session(src: Path, dst: Path, *, headers: dict | None = None, pixels: dict | None = None,
                 names=None) -> Path:
    """Copy the frames of ``src`` (those in ``names``, default all) to ``dst``, editing the
    header (``headers[name](header)``; ``"*"``: every frame) or the pixels (``pixels[name](hdu)``)."""
    headers, pixels = headers or {}, pixels or {}
    dst.mkdir(parents=True)
    for p in sorted(src.glob("*.fits")):
        if names is not None and p.name not in names:
            continue
        q = dst / p.name
        shutil.copy(p, q)
        edits = [e for e in (headers.get("*"), headers.get(p.name)) if e]
        if edits or p.name in pixels:
            with fits.open(q, mode="update") as hdul:
                for e in edits:
                    e(hdul[0].header)
                if p.name in pixels:
                    pixels[p.name](hdul[0])
    return dst


def delta_arcsec(a: dict, b: dict) -> tuple[float, float]:
    """(ΔΦ, ΔΛ·cos Φ) of two results, arcsec."""
    dlat = (a["astronomical_latitude_deg"] - b["astronomical_latitude_deg"]) * 3600.0
    dlon = ((a["astronomical_longitude_deg"] - b["astronomical_longitude_deg"] + 180.0) % 360.0 - 180.0) * 3600.0
    return dlat, dlon * math.cos(math.radians(a["astronomical_latitude_deg"]))


def close_to(a: dict, b: dict, tol_arcsec: float) -> bool:
    return all(abs(x) < tol_arcsec for x in delta_arcsec(a, b))


def new_warnings(r: dict, ref: dict) -> list[str]:
    return [w for w in r["warnings"] if w not in ref["warnings"]]


def cli(capsys, *argv) -> tuple[int, str, str]:
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def cli_solve(capsys, tmp_path, *argv, name="r.json") -> tuple[int, dict | None, str]:
    out = tmp_path / name
    rc, _, err = cli(capsys, "solve", *map(str, argv), "--out", str(out), "--workers", "1", "--no-blind")
    return rc, (json.loads(out.read_text()) if out.exists() else None), err


def test_reference_session(sim, base):
    """What the variants are compared with: 4 pairs, every frame used, the cloudy frame filled."""
    _, truth = sim
    assert base["pairs_used"] == 4 and base["frames_used"] == 8 and base["frames_dropped"] == 0
    assert base["frames"][CLOUDY]["stars_filled"] > 10
    assert len(base["warnings"]) == 1 and base["warnings"][0].startswith(f"{frame(CLOUDY)}: ")
    assert base["warnings"][0].endswith(f"from {frame(1)} and {frame(3)} (rigorous predictor)")
    assert base["meteo"] == {"source": "header"} and base["eop"]["predicted"] is False
    assert base["tilt"]["source"] == "header" and base["joint"] is not None
    assert close_to(base, truth, 0.5)


# ============================================================================================
# degraded modes of the solver (dzc/solve.py: warnings.append)
# ============================================================================================
def _shift_date(seconds: float):
    from astropy.time import TimeDelta

    def edit(h):
        h["DATE-OBS"] = (Time(h["DATE-OBS"], scale="utc") + TimeDelta(seconds, format="sec")).isot
    return edit


def test_pair_rejected_as_outlier(sim, base, tmp_path):
    """Both frames of one pair stamped 0.5 s late (a clock that jumped): that pair's longitude is
    7.5" (6" of arc) off, it is rejected by the outlier test, the mean rests on the other three."""
    d, truth = sim
    late = _shift_date(0.5)
    s = copy_session(d, tmp_path / "late", headers={frame(6): late, frame(7): late})
    r = solve_session(s, **REF).to_dict()
    assert new_warnings(r, base) == [f"pairs rejected as outliers: {frame(6)}+{frame(7)}"]
    assert r["pairs_used"] == 3 and len(r["pairs"]) == 4
    bad = [p for p in r["pairs"] if not p["used"]]
    assert [p["frames"] for p in bad] == [[frame(6), frame(7)]]
    assert abs(delta_arcsec(bad[0], base)[1]) > 5.0          # the rejected pair is far off in longitude
    assert close_to(r, base, 0.3) and close_to(r, truth, 0.5)


def _no_tilt(h):
    del h["TILTX"], h["TILTY"]


def test_frame_without_tilt_leaves_its_pair_out(sim, base, tmp_path):
    """One frame without TILTX/TILTY: its pair is not used (a warning says so and names
    --assume-level); the three tilt-corrected pairs give the answer."""
    d, truth = sim
    s = copy_session(d, tmp_path / "notilt", headers={frame(4): _no_tilt})
    r = solve_session(s, **REF).to_dict()
    assert new_warnings(r, base) == [
        f"no TILTX/TILTY in 1 frame(s) ({frame(4)}): their pairs are not used "
        "(--assume-level ARCSEC uses them, the tilt counted in σ)"]
    assert len(r["pairs"]) == 3 and all(frame(4) not in p["frames"] for p in r["pairs"])
    assert r["tilt"]["source"] == "header" and r["tilt"]["pairs_corrected"] == 3
    assert close_to(r, base, 0.5) and close_to(r, truth, 0.5)


def test_assume_level_solves_the_untilted_pair(sim, base, tmp_path, capsys):
    """The same frame without tilt, ``dzc solve --assume-level 5``: its pair is solved too
    (not tilt-corrected), the warning says so, the tilt block counts it."""
    d, _ = sim
    s = copy_session(d, tmp_path / "notilt", headers={frame(4): _no_tilt})
    rc, r, err = cli_solve(capsys, tmp_path, s, "--assume-level", "5")
    assert rc == 0, err
    # the untilted pair, off by the axis' 4.7" tilt, is rejected as an outlier: σ rests on the three
    # tilt-corrected pairs and does not carry the assumed level (it did: 5.0" against ~0.08")
    untilted_used = [p["used"] for p in r["pairs"] if frame(4) in p["frames"]]
    if untilted_used == [False]:
        note = ("1 of 4 pairs are not tilt-corrected and were rejected as outliers: σ does not include the "
                "assumed level")
        assert r["sigma_latitude_arcsec"] < 1.0 and r["sigma_longitude_arcsec"] < 1.0
    else:
        note = "1 of 4 pairs used are not tilt-corrected: σ includes the assumed level of 5\" per axis"
        assert r["sigma_latitude_arcsec"] >= 5.0 and r["sigma_longitude_arcsec"] >= 5.0
    assert note in r["warnings"] and f"warning: {note}" in err
    assert not any(w.startswith("no TILTX/TILTY") for w in r["warnings"])
    untilted = [p for p in r["pairs"] if frame(4) in p["frames"]]
    assert len(r["pairs"]) == 4 and len(untilted) == 1 and untilted[0]["tilt_available"] is False
    assert r["tilt"] | {"check": None} == {"source": "header and assumed level", "assume_level_arcsec": 5.0,
                                           "pairs_corrected": 3, "check": None}
    assert r["settings"]["assume_level_arcsec"] == 5.0
    # (σ with the assumed level when every pair is untilted: test_honest.py)
    assert close_to(r, base, 0.5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notilt", "r.json"]   # no --report: no report


def _finals_rows(path: Path):
    return path.read_text().splitlines(keepends=True)


def _mjd(line: str) -> float:
    return float(line[7:15])


def _predicted(line: str) -> str:
    """A finals2000A row turned into a prediction: flags P (polar motion, UT1), no Bulletin B."""
    body = line.rstrip("\n")
    return body[:16] + "P" + body[17:57] + "P" + body[58:134] + " " * max(0, len(body) - 134) + "\n"


@pytest.fixture(scope="module")
def finals_file():
    from astropy.utils import iers
    return Path(iers.IERS_A_FILE)


def test_predicted_ut1_is_warned(sim, base, tmp_path, capsys, finals_file):
    """``--eop FILE`` whose values for the session's days are IERS predictions (flag P, no
    Bulletin B values): the result says so (warning, eop.predicted), the answer is unchanged."""
    d, _ = sim
    mjd0 = Time(base["epoch_utc"], scale="utc").mjd
    rows = [_predicted(ln) if len(ln) > 60 and abs(_mjd(ln) - mjd0) < 5 else ln for ln in _finals_rows(finals_file)]
    eop = tmp_path / "finals2000A.predicted"
    eop.write_text("".join(rows))
    rc, r, err = cli_solve(capsys, tmp_path, d, "--eop", eop)
    assert rc == 0, err
    note = "UT1 and polar motion are IERS predictions for these epochs: reprocess when final values exist"
    assert new_warnings(r, base) == [note] and f"warning: {note}" in err
    assert r["eop"] == {"source": "IERS finals2000A file finals2000A.predicted", "predicted": True}
    assert r["settings"]["eop_file"] == str(eop)
    assert close_to(r, base, 0.01)   # Bulletin A and B differ by far less than the noise


def test_eop_table_ending_before_the_session(sim, base, tmp_path, capsys, finals_file):
    """An EOP file that ends 3 days before the session: refused in one line naming
    --allow-eop-extrapolation; with it the last values are held and the result says so."""
    d, _ = sim
    mjd0 = Time(base["epoch_utc"], scale="utc").mjd
    short = tmp_path / "finals2000A.short"
    rows = [ln for ln in _finals_rows(finals_file) if len(ln) > 60 and _mjd(ln) < mjd0 - 3]
    # a real file ends with predictions (astropy's reader needs some): the last two rows
    short.write_text("".join(rows[:-2] + [_predicted(ln) for ln in rows[-2:]]))
    rc, r, err = cli_solve(capsys, tmp_path, d, "--eop", short)
    assert rc == 2 and r is None
    assert err.count("\n") == 1 and err.startswith("dzc: error: ")
    assert "beyond the end of the Earth orientation table" in err and "--allow-eop-extrapolation" in err
    rc, r, err = cli_solve(capsys, tmp_path, d, "--eop", short, "--allow-eop-extrapolation")
    assert rc == 0, err
    assert r["eop"] == {"source": "IERS finals2000A file finals2000A.short (extrapolated: last values held)",
                        "predicted": True}
    assert new_warnings(r, base) == [
        "UT1 and polar motion are IERS predictions for these epochs: reprocess when final values exist"]
    assert r["settings"]["allow_eop_extrapolation"] is True
    assert close_to(r, base, 0.5)    # UT1 held 3 days: a few ms, tens of mas in longitude


def test_standard_atmosphere_without_meteo_headers(sim, base, tmp_path):
    """No PRESSURE/AIRTEMP/HUMIDITY: a standard atmosphere at SITEELEV is used and the result
    says so in ``meteo.source`` (docs/frames.md; it is not a warning); the answer is unchanged."""
    d, _ = sim

    def no_meteo(h):
        for k in ("PRESSURE", "AIRTEMP", "HUMIDITY"):
            del h[k]
    s = copy_session(d, tmp_path / "nometeo", headers={"*": no_meteo})
    r = solve_session(s, **REF).to_dict()
    assert r["meteo"] == {"source": "standard atmosphere at SITEELEV = 400 m"}
    assert r["warnings"] == base["warnings"]
    assert close_to(r, base, 0.02)


def test_dropped_frame_is_listed(sim, base, tmp_path):
    """A frame without stars (the dome closed): dropped, named with its reason; its pair is lost,
    the three others give the answer."""
    d, truth = sim

    def blank(hdu):
        rng = np.random.default_rng(0)
        hdu.data = np.clip(rng.normal(1000.0, 4.0, hdu.data.shape), 0, 65535).astype(np.uint16)
    s = copy_session(d, tmp_path / "blank", pixels={frame(4): blank})
    r = solve_session(s, **REF).to_dict()
    status = r["frames"][4]["status"]
    assert status.startswith("dropped: ") and "stars detected" in status
    assert new_warnings(r, base) == [f"frames dropped: {frame(4)} ({status[len('dropped: '):]})"]
    assert (r["frames_used"], r["frames_dropped"], r["pairs_used"]) == (7, 1, 3)
    assert [p["frames"] for p in r["pairs"]] == [p["frames"] for p in base["pairs"] if frame(4) not in p["frames"]]
    assert close_to(r, base, 0.5) and close_to(r, truth, 0.5)


def test_frame_without_rotatang_cannot_be_paired(sim, base, tmp_path):
    d, _ = sim

    def no_rot(h):
        del h["ROTATANG"]
    s = copy_session(d, tmp_path / "norot", headers={frame(6): no_rot})
    r = solve_session(s, **REF).to_dict()
    assert f"no ROTATANG in 1 frame(s) ({frame(6)}): they cannot be paired" in r["warnings"]
    assert len(r["pairs"]) == 3 and all(frame(6) not in p["frames"] and frame(7) not in p["frames"]
                                        for p in r["pairs"])
    assert close_to(r, base, 0.5)


def test_filling_failure_is_a_warning(sim, base, monkeypatch):
    """The filling of the cloudy frame fails: the warning gives the reason, the frame is used as
    it is (no filled stars), the session is still solved."""
    import dzc.fill

    def broken(*a, **k):
        raise SolveError("the neighbours' trajectories disagree")
    monkeypatch.setattr(dzc.fill, "fill_frame", broken)
    d, _ = sim
    # the cache also keeps stage 2's filling of earlier solves (dzc.solve._Stage2Memo), which
    # would not call the broken filling again: the per-frame work only
    cache = {k: v for k, v in CACHE.items() if k != ("stage2-memo",)}
    r = solve_session(d, cache=cache, **REF).to_dict()
    reason = base["warnings"][0].split("; filled ")[0]
    assert r["warnings"] == [f"{reason}; filling failed (the neighbours' trajectories disagree)"]
    assert r["frames"][CLOUDY]["stars_filled"] == 0 and r["frames"][CLOUDY]["status"] == "ok"
    assert r["pairs_used"] == 4 and close_to(r, base, 0.2)


def test_joint_adjustment_failure_is_a_warning(sim, base, monkeypatch):
    """The joint adjustment (a check on the pairs' mean) fails: a warning, ``joint`` null, and
    the pairs' mean and σ exactly as before."""
    import dzc.solve

    def broken(*a, **k):
        raise np.linalg.LinAlgError("Singular matrix")
    monkeypatch.setattr(dzc.solve, "joint_adjustment", broken)
    d, _ = sim
    r = solve_session(d, cache=CACHE, **REF).to_dict()
    assert new_warnings(r, base) == ["joint adjustment failed: Singular matrix"]
    assert r["joint"] is None
    for k in ("astronomical_latitude_deg", "astronomical_longitude_deg", "sigma_latitude_arcsec",
              "sigma_longitude_arcsec", "xi_arcsec", "eta_arcsec"):
        assert r[k] == base[k], k


# ============================================================================================
# dzc solve options
# ============================================================================================
def test_solve_fill_method_and_report(sim, base, tmp_path, capsys):
    """``--fill-method paper``: the cloudy frame is filled with the paper's predictor (the
    warning and the settings say so); ``--report``: the HTML report of that result is written."""
    d, _ = sim
    report = tmp_path / "report.html"
    rc, r, err = cli_solve(capsys, tmp_path, d, "--fill-method", "paper", "--report", report)
    assert rc == 0, err
    assert r["settings"]["fill_method"] == "paper" and base["settings"]["fill_method"] == "rigorous"
    fill_note = [w for w in r["warnings"] if w.startswith(f"{frame(CLOUDY)}: ")]
    assert len(fill_note) == 1 and fill_note[0].endswith(f"from {frame(1)} and {frame(3)} (paper predictor)")
    assert r["frames"][CLOUDY]["stars_filled"] > 10
    assert close_to(r, base, 0.1)
    html = report.read_text(encoding="utf-8")
    assert f"{r['astronomical_latitude_deg']:.8f}°" in html and 'data-figure="filled"' in html
    assert "paper predictor" in html


def test_solve_approx_position_options(sim, base, tmp_path, capsys):
    """``--approx-lat/--approx-lon`` replace SITELAT/SITELONG for the identification: 0.3° off the
    same answer (ξ, η still from the header); 8° off (beyond the eq. 15 bound, no blind
    identification) every frame fails, although the headers are right."""
    d, truth = sim
    lat, lon = truth["geodetic_latitude_deg"], truth["geodetic_longitude_deg"]
    rc, r, err = cli_solve(capsys, tmp_path, d, "--approx-lat", lat + 0.3, "--approx-lon", lon - 0.3)
    assert rc == 0, err
    assert (r["settings"]["approx_lat_deg"], r["settings"]["approx_lon_deg"]) == (lat + 0.3, lon - 0.3)
    assert close_to(r, base, 0.01)
    assert r["xi_arcsec"] == pytest.approx(base["xi_arcsec"], abs=0.01)
    assert r["eta_arcsec"] == pytest.approx(base["eta_arcsec"], abs=0.01)
    pair = [str(d / frame(0)), str(d / frame(1))]
    rc, r, err = cli_solve(capsys, tmp_path, *pair, "--approx-lat", lat + 8.0, name="far.json")
    assert rc == 2 and r is None
    assert err.count("\n") == 1 and err.startswith("dzc: error: ") and "no opposite pair could be solved" in err
    assert "identification failed" in err


# ============================================================================================
# the CLI's contract: internal errors, Ctrl-C, -v
# ============================================================================================
FOV = ["fov", "--pixels", "1024", "--pixel-size-um", "36", "--focal-length-mm", "600", "--latitude", "34"]


def test_internal_error_is_one_line_exit_1(monkeypatch, capsys):
    import dzc.cli.fov

    def boom(args):
        raise RuntimeError("kaput\nin two lines")
    monkeypatch.setattr(dzc.cli.fov, "run", boom)
    rc, out, err = cli(capsys, *FOV)
    assert rc == 1 and out == ""
    assert err == "dzc: internal error: RuntimeError: kaput in two lines (run with --verbose for the traceback)\n"
    with pytest.raises(RuntimeError, match="kaput"):   # -v: the exception (and its traceback) goes through
        main(["-v", *FOV])


def test_a_full_disk_is_exit_2_but_an_io_error_stays_internal(monkeypatch, capsys):
    """An OSError only a write can have (ENOSPC, …) ends a command as an error of the place, one
    line, exit 2, naming the file when the error does; EIO (a failing disk, also on reads) stays
    an internal error."""
    import errno

    import dzc.cli.fov

    def raising(exc):
        def run(args):
            raise exc
        return run

    monkeypatch.setattr(dzc.cli.fov, "run", raising(OSError(errno.ENOSPC, "No space left on device", "out.json")))
    rc, out, err = cli(capsys, *FOV)
    assert rc == 2 and err == "dzc: error: out.json: cannot write (no space left on device)\n"
    monkeypatch.setattr(dzc.cli.fov, "run", raising(OSError(errno.EIO, "Input/output error")))
    rc, out, err = cli(capsys, *FOV)
    assert rc == 1 and err.startswith("dzc: internal error: OSError: [Errno 5]")


def test_internal_error_with_verbose_prints_the_traceback():
    code = ("import sys, dzc.cli.fov\n"
            "def boom(args):\n    raise RuntimeError('kaput')\n"
            "dzc.cli.fov.run = boom\n"
            "from dzc.cli import main\n"
            f"sys.exit(main({['-v', *FOV]!r}))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1
    assert "Traceback (most recent call last)" in p.stderr and p.stderr.rstrip().endswith("RuntimeError: kaput")
    assert "internal error" not in p.stderr


def test_ctrl_c_is_one_line_exit_130(monkeypatch, capsys):
    import dzc.cli.fov

    def interrupted(args):
        raise KeyboardInterrupt
    monkeypatch.setattr(dzc.cli.fov, "run", interrupted)
    rc, out, err = cli(capsys, *FOV)
    assert rc == 130 and out == ""
    assert err == "dzc: interrupted: fov stopped before it finished; no file is half-written\n"


def test_verbose_gives_debug_output(sim, capsys):
    """``-v`` (before or after the command) shows dzc's debug messages on stderr, with the
    level and logger; without it none; the command's output is the same."""
    f = str(sim[0] / frame(0))
    rc, out, err = cli(capsys, "-v", "extract", f)
    assert rc == 0 and "stars" in out
    assert "DEBUG dzc.extract: extract: " in err
    rc, out2, err = cli(capsys, "extract", f, "-v")     # after the command too
    assert rc == 0 and "DEBUG dzc.extract: extract: " in err
    rc, out3, err = cli(capsys, "extract", f)
    assert rc == 0 and "DEBUG" not in err and out3.split("time")[0] == out.split("time")[0]


# ============================================================================================
# dzc extract options
# ============================================================================================
def parse_star_csv(text: str) -> tuple[dict, list[dict]]:
    """The CSV of ``dzc extract --csv -``: (the info comment as a dict, the stars)."""
    lines = text.splitlines()
    info = dict(kv.split(" = ", 1) for kv in lines[2].lstrip("# ").split(", "))
    rows = [ln for ln in lines if not ln.startswith("#")]
    keys = rows[0].split(",")
    return info, [dict(zip(keys, map(float, ln.split(",")))) for ln in rows[1:]]


def extract_csv(capsys, path, *opts) -> tuple[dict, list[dict]]:
    """``dzc extract PATH --csv - OPTS``: (info, stars)."""
    rc, out, err = cli(capsys, "extract", str(path), "--csv", "-", *map(str, opts))
    assert rc == 0, err
    return parse_star_csv(out)


def _xy(stars, n=None):
    return [(round(s["x_px"], 2), round(s["y_px"], 2)) for s in stars[:n]]


@pytest.fixture(scope="module")
def default_stars(sim):
    """The default extraction of frame 0 (cloud-free): (info, stars)."""
    import logging
    buf = io.StringIO()
    saved = logging.getLogger("dzc").handlers[:]
    try:
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(io.StringIO()):
            assert main(["extract", str(sim[0] / frame(0)), "--csv", "-"]) == 0
    finally:
        logging.getLogger("dzc").handlers[:] = saved
    return parse_star_csv(buf.getvalue())


def test_extract_threshold(sim, capsys, default_stars):
    info0, s0 = default_stars
    info, s = extract_csv(capsys, sim[0] / frame(0), "--threshold", 20)
    assert len(s) < 0.5 * len(s0) and info["stars"] == str(len(s))
    assert _xy(s, 20) == _xy(s0, 20)                     # the bright stars are the same
    assert min(x["snr"] for x in s) > min(x["snr"] for x in s0)


def test_extract_fwhm(sim, capsys, default_stars):
    """``--fwhm``: the detection filter and the fits use the given FWHM instead of the measured
    one (2.46 px here): close to it nearly the same stars, a much too wide one far fewer."""
    info0, s0 = default_stars
    assert abs(float(info0["median_fwhm_px"]) - 2.46) < 0.1
    _, near = extract_csv(capsys, sim[0] / frame(0), "--fwhm", 2.46)
    _, wide = extract_csv(capsys, sim[0] / frame(0), "--fwhm", 6)
    assert abs(len(near) - len(s0)) < 0.05 * len(s0)
    assert len(wide) < 0.5 * len(s0)


def test_extract_max_stars(sim, capsys, default_stars):
    _, s0 = default_stars
    info, s = extract_csv(capsys, sim[0] / frame(0), "--max-stars", 10)
    assert len(s) == 10 and info["stars"] == "10"
    assert _xy(s) == _xy(s0, 10)                          # the 10 brightest
    assert [x["flux"] for x in s] == sorted((x["flux"] for x in s), reverse=True)


#: (x, y) of the hot pixels the --keep-suspect tests add, away from the stars
HOT_PLACES = [(100, 200), (300, 700), (512, 512), (800, 150), (900, 880)]


def _frame_with_hot_pixels(sim, path, hot, *, width_px: int, level_adu: float):
    """A copy of the session's first frame with a row of ``width_px`` hot pixels at each (x, y)."""
    shutil.copy(sim[0] / frame(0), path)
    with fits.open(path, mode="update") as hdul:
        for x, y in hot:
            hdul[0].data[y, x:x + width_px] = level_adu
    return path


def test_extract_keep_suspect(sim, tmp_path, capsys, default_stars):
    """Five hot pairs (two adjacent hot pixels, sharper than any star): dropped as suspects by
    default, kept and flagged suspect (8) with ``--keep-suspect``."""
    _, s0 = default_stars
    hot = HOT_PLACES
    p = _frame_with_hot_pixels(sim, tmp_path / "hot.fits", hot, width_px=2, level_adu=20000)

    def at(stars, x, y):
        return [s for s in stars if abs(s["x_px"] - x - 0.5) < 1.0 and abs(s["y_px"] - y) < 1.0]
    assert all(not at(s0, x, y) for x, y in hot)         # no star there
    _, plain = extract_csv(capsys, p)
    _, kept = extract_csv(capsys, p, "--keep-suspect")
    assert all(not at(plain, x, y) for x, y in hot)
    for x, y in hot:
        found = at(kept, x, y)
        assert len(found) == 1 and int(found[0]["flags"]) & 8, (x, y, found)
    assert len(kept) - len(plain) >= len(hot)


def test_extract_keep_suspect_lists_single_hot_pixels(sim, tmp_path, capsys, default_stars):
    """Single hot pixels are masked as defects before measuring; ``--keep-suspect`` lists them
    too (it did not: the option's help promised "keep hot-pixel suspects"), at their pixel,
    flagged 8, one pixel each."""
    _, s0 = default_stars
    hot = HOT_PLACES
    p = _frame_with_hot_pixels(sim, tmp_path / "hot1.fits", hot, width_px=1, level_adu=40000)

    def at(stars, x, y):
        return [s for s in stars if abs(s["x_px"] - x) < 0.5 and abs(s["y_px"] - y) < 0.5]
    _, plain = extract_csv(capsys, p)
    _, kept = extract_csv(capsys, p, "--keep-suspect")
    assert all(not at(plain, x, y) for x, y in hot)
    for x, y in hot:
        found = at(kept, x, y)
        assert len(found) == 1 and int(found[0]["flags"]) & 8 and int(found[0]["npix"]) == 1, (x, y, found)


def test_extract_gain(sim, capsys, default_stars):
    """``--gain``: the photon noise of the stars (their centroid σ) and the info line follow it."""
    _, s0 = default_stars
    lo_info, lo = extract_csv(capsys, sim[0] / frame(0), "--gain", 0.5)
    hi_info, hi = extract_csv(capsys, sim[0] / frame(0), "--gain", 50)
    assert lo_info["gain_e_per_adu"] == "0.5" and hi_info["gain_e_per_adu"] == "50.0"
    b = s0[0]                                              # the brightest star, in both lists
    (l,) = [s for s in lo if abs(s["x_px"] - b["x_px"]) < 0.05 and abs(s["y_px"] - b["y_px"]) < 0.05]
    (h,) = [s for s in hi if abs(s["x_px"] - b["x_px"]) < 0.05 and abs(s["y_px"] - b["y_px"]) < 0.05]
    assert l["sigma_x_px"] > 1.5 * h["sigma_x_px"]


def test_extract_saturation(sim, capsys, default_stars):
    """``--saturation``: stars reaching the given level are flagged saturated (1); by default
    (the frame's own ceiling, 65535 here) none is."""
    info0, s0 = default_stars
    assert not any(int(s["flags"]) & 1 for s in s0)
    with fits.open(sim[0] / frame(0)) as hdul:
        level = float(np.max(hdul[0].data)) - 50.0
    info, s = extract_csv(capsys, sim[0] / frame(0), "--saturation", level)
    assert float(info["saturation_adu"]) == level and float(info0["saturation_adu"]) == 65535.0
    sat = [x for x in s if int(x["flags"]) & 1]
    assert sat and _xy(sat[:1]) == _xy(s0[:1])          # the brightest star is among them


# ============================================================================================
# dzc platesolve options
# ============================================================================================
@pytest.fixture(scope="module")
def pointing(sim):
    """The ICRS direction of frame 0's zenith (the frame centre is within a few arcmin)."""
    from dzc.apparent import zenith_radec_deg
    from dzc.eop import EarthOrientation
    from dzc.frames import read_frame_info
    info = read_frame_info(sim[0] / frame(0))
    ra, dec = zenith_radec_deg(info.t_mid, info.site_lat_deg, info.site_lon_deg, EarthOrientation())
    return float(ra), float(dec)


def platesolve_json(capsys, path, *opts):
    rc, out, err = cli(capsys, "platesolve", str(path), "--json", *map(str, opts))
    return rc, (json.loads(out) if rc == 0 else None), err


def test_platesolve_epoch_jyear(sim, capsys, pointing):
    """``--epoch-jyear``: the catalogue positions are taken at that epoch instead of DATE-OBS;
    30 years of proper motion off, the stars that moved most no longer fit the plate."""
    ra, dec = pointing
    rc, r0, err = platesolve_json(capsys, sim[0] / frame(0), "--ra", ra, "--dec", dec)
    assert rc == 0, err
    assert r0["epoch_source"] == "DATE-OBS" and abs(r0["epoch_jyear"] - 2025.79) < 0.01
    rc, r, err = platesolve_json(capsys, sim[0] / frame(0), "--ra", ra, "--dec", dec, "--epoch-jyear", 1995.0)
    assert rc == 0, err
    assert r["epoch_source"] == "--epoch-jyear" and r["epoch_jyear"] == 1995.0
    assert r["stars_matched"] >= r0["stars_matched"] - 5 and r["stars_fitted"] < r0["stars_fitted"] - 5


def test_platesolve_catalog(sim, tmp_path, capsys, pointing):
    """``--catalog``: identification against the given store (here the default store's G < 8
    stars of the field), not the default one; a missing store is refused in one line."""
    from dzc.catalog import Catalog, write_store
    ra, dec = pointing
    full = Catalog.open()
    field = full.query_cone(ra, dec, 6.0)
    mine = tmp_path / "bright.dzcat"
    write_store(mine, field[field["mag"] < 8.0], {"name": "bright-field"})
    rc, r, err = platesolve_json(capsys, sim[0] / frame(0), "--ra", ra, "--dec", dec, "--catalog", mine)
    assert rc == 0, err
    rc, r0, _ = platesolve_json(capsys, sim[0] / frame(0), "--ra", ra, "--dec", dec)
    assert r["catalog"]["path"] == str(mine) and r0["catalog"]["path"] == str(full.path)
    assert r["catalog"]["stars_in_window"] < r0["catalog"]["stars_in_window"]
    assert r["catalog"]["stars_in_window"] <= int(np.count_nonzero(field["mag"] < 8.0))
    assert 8 <= r["stars_matched"] < r0["stars_matched"]
    assert math.hypot((r["ra_deg"] - r0["ra_deg"]) * math.cos(math.radians(dec)), r["dec_deg"] - r0["dec_deg"]) * 3600 < 1.0
    rc, _, err = platesolve_json(capsys, sim[0] / frame(0), "--ra", ra, "--dec", dec, "--catalog", tmp_path / "no.dzcat")
    assert rc == 2 and err.count("\n") == 1 and "no.dzcat: catalogue store not found" in err


def test_platesolve_max_offset_deg(sim, capsys, pointing):
    """``--max-offset-deg``: a hint 1.5° off is found with the default bound (2°) and refused
    with 0.5°; the bound is reported and checked."""
    ra, dec = pointing
    f = sim[0] / frame(0)
    rc, r, err = platesolve_json(capsys, f, "--ra", ra, "--dec", dec + 1.5)
    assert rc == 0, err
    assert r["hint"]["max_offset_deg"] == 2.0 and 1.3 < r["offset_from_hint_deg"] < 1.7
    rc, r3, err = platesolve_json(capsys, f, "--ra", ra, "--dec", dec + 1.5, "--max-offset-deg", 3)
    assert rc == 0 and r3["hint"]["max_offset_deg"] == 3.0
    assert r3["ra_deg"] == pytest.approx(r["ra_deg"], abs=1e-6) and r3["dec_deg"] == pytest.approx(r["dec_deg"], abs=1e-6)
    rc, _, err = platesolve_json(capsys, f, "--ra", ra, "--dec", dec + 1.5, "--max-offset-deg", 0.5)
    assert rc == 2 and err.count("\n") == 1 and str(f) in err
    assert "identification failed" in err or "beyond --max-offset-deg 0.5" in err
    rc, _, err = platesolve_json(capsys, f, "--ra", ra, "--dec", dec, "--max-offset-deg", 61)
    assert rc == 2 and "--max-offset-deg must be between 0 and 60 degrees" in err


# ============================================================================================
# dzc catalog build, dzc db show/export --all
# ============================================================================================
def test_catalog_build_and_force(tmp_path, monkeypatch, capsys):
    """``dzc catalog build`` builds the default store in $DZC_CACHE_DIR; again: reused as it is;
    ``--force``: rebuilt (a new file, the same stars)."""
    from dzc.catalog import Catalog, default_store_path
    monkeypatch.setenv("DZC_CACHE_DIR", str(tmp_path / "cache"))
    path = default_store_path()
    assert path.parent == tmp_path / "cache" and not path.exists()
    rc, out, _ = cli(capsys, "catalog", "build")
    assert rc == 0 and path.is_file()
    n = len(Catalog.open(path))
    assert out == f"{path}: {n} stars\n" and 480_000 < n < 490_000
    st = path.stat()
    rc, out, _ = cli(capsys, "catalog", "build")
    assert rc == 0 and out == f"{path}: {n} stars\n"
    assert (path.stat().st_ino, path.stat().st_mtime_ns) == (st.st_ino, st.st_mtime_ns)   # reused
    rc, out, _ = cli(capsys, "catalog", "build", "--force")
    assert rc == 0 and out == f"{path}: {n} stars\n"
    assert (path.stat().st_ino, path.stat().st_mtime_ns) != (st.st_ino, st.st_mtime_ns)   # rebuilt
    assert path.read_bytes()[:4096] and len(Catalog.open(path)) == n
    assert sorted(p.name for p in path.parent.iterdir() if not p.name.endswith(".lock")) == [path.name]


def _db_two_settings(path: Path) -> Path:
    """Session /s/a solved with two settings (two rows, the second later), /s/b once."""
    from dzc.db import SessionRecord, StationDB

    def res(lat):
        return {"astronomical_latitude_deg": lat, "astronomical_longitude_deg": 109.1, "sigma_latitude_arcsec": 0.05,
                "sigma_longitude_arcsec": 0.05, "geodetic_latitude_deg": lat - 0.001,
                "geodetic_longitude_deg": 109.099, "geodetic_height_m": 400.0, "xi_arcsec": 3.6, "eta_arcsec": -4.0,
                "epoch_utc": "2026-03-01T20:00:00", "software_version": "0.1.0", "pairs": [], "frames": [],
                "warnings": [], "settings": {"plate_model": "affine"}}
    with StationDB(path) as db:
        for p, sh, lat, fin in (("/s/a", "h1", 34.31, "2026-03-02T00:00:00Z"), ("/s/a", "h2", 34.32, "2026-03-03T00:00:00Z"),
                                ("/s/b", "h1", 34.33, "2026-03-02T00:00:00Z")):
            db.record_session(SessionRecord(path=p, station=p[-1].upper(), status="ok", inputs_checksum="stat:1",
                                            checksum_method="stat", settings_hash=sh, settings={"plate_model": "affine"},
                                            result=res(lat), finished_utc=fin))
    return path


def test_db_show_and_export_all(tmp_path, capsys):
    """``--all``: every row, also the older row of a session re-solved with other settings;
    default: the latest row of each session folder."""
    db = str(_db_two_settings(tmp_path / "st.sqlite"))
    rc, latest, _ = cli(capsys, "db", "show", "--db", db)
    rc2, every, _ = cli(capsys, "db", "show", "--db", db, "--all")
    assert rc == rc2 == 0
    assert "2 session row(s) shown" in latest and "3 session row(s) shown" in every
    assert "34.3100000" not in latest and "34.3200000" in latest and "34.3300000" in latest
    assert all(f"34.3{k}00000" in every for k in (1, 2, 3))
    for fmt in ("csv", "geojson"):
        rc, a, _ = cli(capsys, "db", "export", "--db", db, "--format", fmt)
        rc2, b, _ = cli(capsys, "db", "export", "--db", db, "--format", fmt, "--all")
        assert rc == rc2 == 0
        if fmt == "csv":
            import csv
            ra, rb = list(csv.DictReader(io.StringIO(a))), list(csv.DictReader(io.StringIO(b)))
            lat = sorted(float(x["astronomical_latitude_deg"]) for x in rb)
            assert len(ra) == 2 and lat == [34.31, 34.32, 34.33]
            assert sorted(float(x["astronomical_latitude_deg"]) for x in ra) == [34.32, 34.33]
        else:
            fa, fb = json.loads(a)["features"], json.loads(b)["features"]
            assert (len(fa), len(fb)) == (2, 3)
