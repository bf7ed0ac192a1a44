"""The command-line contract (docs/cli.md): every error is one line ``dzc: error: …`` on stderr
with exit code 2 and nothing written; outputs never replace an input or a frame; Ctrl-C exits
130 with one line.  Every sub-command is run with a set of bad arguments."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from dzc.cli import build_parser, main

FRAME = {"DATE-OBS": "2024-03-01T20:00:00.000", "EXPTIME": 0.5, "FOCALLEN": 200.0, "XPIXSZ": 9.0,
         "SITELAT": 52.38, "SITELONG": 9.71, "ROTATANG": 0.0, "TILTX": 0.0, "TILTY": 0.0}


def _frame(path: Path, **over) -> Path:
    h = fits.Header()
    for k, v in {**FRAME, **over}.items():
        h[k] = v
    fits.PrimaryHDU(data=np.zeros((32, 32), np.uint16), header=h).writeto(path)
    return path


@pytest.fixture
def ws(tmp_path, monkeypatch):
    """A work folder (the current directory) with a session folder of two frames, a star list
    and a result file."""
    monkeypatch.chdir(tmp_path)
    s = tmp_path / "sess"
    s.mkdir()
    _frame(s / "frame_000.fits")
    _frame(s / "frame_001.fits", **{"DATE-OBS": "2024-03-01T20:00:10.000", "ROTATANG": 180.0})
    (tmp_path / "stars.csv").write_text("x,y\n1,2\n")
    (tmp_path / "result.json").write_text(json.dumps({"not": "a result"}))
    (tmp_path / "ro").write_text("a file where a folder is expected\n")
    return tmp_path


def _snapshot(root: Path) -> dict:
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file()}


#: per sub-command: bad argument lists and a word the error line must contain
BAD = {
    "fov": [(["--pixels", "-5", "--pixel-size-um", "9", "--focal-length-mm", "200", "--latitude", "50"], "pixels"), (["--frame", "nope.fits"], "nope.fits"), (["--bogus"], "bogus")],
    "catalog": [([], "action"), (["info", "--catalog", "nope.dzcat"], "nope.dzcat"), (["import", "nope.csv", "--out", "x.dzcat"], "nope.csv"),
                (["import", "stars.csv", "--out", "stars.csv"], "inputs"),
                (["import", "stars.csv", "--out", "sess/frame_000.fits"], "frame"),
                (["query", "--ra", "x", "--dec", "1"], "ra")],
    "simulate": [(["sess"], "frame"), (["out", "--preset", "tiny"], "preset"), (["out", "--lat", "95"], "lat"),
                 (["ro/out"], "ro")],
    "extract": [(["nope.fits"], "nope.fits"), (["sess/frame_000.fits", "--csv", "sess/frame_000.fits"], "inputs"),
                (["sess/frame_000.fits", "--csv", "stars.fits"], "frame suffix"), (["stars.csv"], "stars.csv"),
                (["sess/frame_000.fits", "--threshold", "x"], "threshold")],
    "calib": [([], "action"), (["build", "--out", "m"], "nothing to build"), (["build", "--darks", "sess", "--out", "sess"], "sess"),
              (["info", "nope"], "nope"), (["build", "--darks", "sess", "--out", "ro"], "ro")],
    "platesolve": [(["nope.fits"], "nope.fits"), (["sess/frame_000.fits", "--write-wcs", "sess/frame_000.fits"], "inputs"),
                   (["sess/frame_000.fits", "--write-wcs", "sess/wcs.fits"], "session folder"),
                   (["sess/frame_000.fits", "--write-wcs", "sess/../sess/./wcs.fits"], "session folder"),
                   (["sess/frame_000.fits", "--plate-model", "cubic"], "plate-model")],
    "solve": [(["nope"], "nope"), (["sess", "-o", "sess/frame_000.fits"], "frame suffix"),
              (["sess/frame_000.fits", "sess/frame_001.fits", "-o", "sess/frame_001.fits"], "inputs"),
              (["sess", "--out", "sess/frame_004.fits"], "frame suffix"), (["sess", "--out", "ro/result.json"], "ro"),
              (["sess", "--report", "sess/frame_000.fits"], "frame suffix"), (["sess", "--plate-model", "x"], "plate-model"),
              (["sess", "--identified-csv", "ro"], "folder"),
              (["sess", "--eop", "stars.csv", "--out", "stars.csv"], "inputs"),        # not only the frames
              (["sess", "--catalog", "stars.csv", "--report", "stars.csv"], "inputs"),
              (["sess", "--instrument", "nope.json"], "nope.json"), (["sess", "--instrument", "stars.csv"], "instrument"),
              (["sess", "--instrument", "stars.csv", "--out", "stars.csv"], "inputs")],
    "calibrate": [(["nope", "--out", "i.json"], "nope"), (["sess"], "--out"), (["sess", "--out", "sess/frame_000.fits"], "frame"),
                  (["sess", "--out", "ro/i.json"], "ro"), (["sess", "--out", "i.json", "--reference-deflection", "3"], "XI,ETA"),
                  (["sess", "--out", "i.json", "--reference-deflection", "300,1"], "deflection"),
                  (["sess", "--out", "i.json", "--instrument", "result.json"], "instrument")],
    "trajectory": [(["--from", "nope.csv", "--to", "stars.csv", "--size", "10,10"], "nope.csv"),
                   (["--from", "stars.csv", "--to", "stars.csv"], "center")],
    "fill": [(["stars.csv", "--neighbor", "stars.csv", "--size", "10,10", "--out", "stars.csv"], "inputs"),
             (["nope.csv", "--neighbor", "stars.csv", "--size", "10,10", "--out", "f.csv"], "nope.csv"),
             (["stars.csv", "--neighbor", "stars.csv", "--size", "10,10", "--out", "f.fits"], "frame suffix")],
    "study": [(["approx-position", "nope"], "nope"), (["approx-position", "sess", "--json", "sess/frame_000.fits"], "frame"),
              (["nope"], "nope")],
    "report": [(["nope.json"], "nope.json"), (["result.json", "-o", "result.json"], "inputs"),
               (["result.json", "-o", "sess/frame_000.fits"], "frame suffix"), (["result.json"], "result")],
    "profile": [(["nope.csv", "--out", "p.csv"], "nope.csv"), (["stars.csv", "--out", "stars.csv"], "inputs"),
                (["stars.csv", "--out", "p.csv"], "missing column"), (["stars.csv", "--out", "sess/frame_000.fits"], "frame suffix"),
                (["stars.csv"], "--out")],
    "combine": [(["nope.json", "--out", "s.json"], "nope.json"), (["result.json", "--out", "result.json"], "inputs"),
                (["result.json", "--out", "s.json"], "result"), (["result.json", "--out", "sess/frame_000.fits"], "frame suffix"),
                (["result.json"], "--out")],
    "watch": [(["nope", "--idle", "0.1"], "nope"), (["sess", "--out", "sess/frame_000.fits", "--idle", "0.1"], "frame suffix"),
              (["sess", "--idle", "-1"], "idle")],
    "demo": [(["--out", "ro"], "ro"), (["--out", "sess"], "sess"), (["--preset", "nope"], "preset")],
    "batch": [(["nope", "--db", "s.db"], "nope"), (["sess", "--db", "sess/frame_000.fits"], "frame"), (["sess"], "--db"),
              (["sess", "--db", "ro/s.db"], "ro"), (["sess", "--db", "sess"], "inputs")],
    "db": [([], "action"), (["export", "--db", "s.db", "--format", "csv", "-o", "sess/frame_000.fits"], "frame suffix"),
           (["show", "--db", "nope.db"], "nope.db"), (["export", "--db", "nope.db", "--format", "csv"], "nope.db"),
           (["export", "--db", "nope.db", "--format", "xml"], "format"), (["stations", "--db", "nope.db"], "nope.db"),
           (["export", "--db", "nope.db", "--format", "csv", "--what", "planets"], "what")],
}


def _commands() -> list[str]:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return sorted(sub.choices)


def test_every_sub_command_has_bad_argument_cases():
    assert set(_commands()) == set(BAD), "add cases to BAD for a new (or removed) sub-command"


CASES = [(cmd, argv, word) for cmd, cases in BAD.items() for argv, word in cases]


@pytest.mark.parametrize("cmd,argv,word", CASES, ids=[f"{c}:{' '.join(a)}" for c, a, _ in CASES])
def test_bad_arguments_give_one_line_exit_2_and_write_nothing(ws, capsys, cmd, argv, word):
    before = _snapshot(ws)
    try:
        rc = main([cmd, *argv])
    except SystemExit as exc:          # argparse's errors
        rc = exc.code
    out, err = capsys.readouterr()
    assert rc == 2, (rc, err)
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("dzc: error: "), err
    assert "Traceback" not in err and word.lower() in err.lower(), err
    assert _snapshot(ws) == before, "a refused command wrote or changed files"


def test_outputs_never_replace_a_frame(ws, capsys):
    """The typo of the issue: ``dzc solve v -o v/*.fits`` turned frame_000.fits into JSON."""
    frame = ws / "sess" / "frame_000.fits"
    data = frame.read_bytes()
    for argv in (["solve", "sess", "-o", str(frame)], ["solve", "sess", "-o", "sess/frame_000.FITS"],
                 ["extract", str(frame), "--csv", str(frame)], ["report", "result.json", "-o", str(frame)]):
        assert main(argv) == 2
        assert frame.read_bytes() == data
    capsys.readouterr()


def test_atomic_writer_refuses_to_replace_a_fits_file(tmp_path):
    from dzc._io import OutputError, atomic_write_text

    frame = _frame(tmp_path / "f.dat")          # FITS content under another name
    with pytest.raises(OutputError, match="FITS"):
        atomic_write_text(frame, "{}")
    assert frame.read_bytes().startswith(b"SIMPLE  =")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.dat"]   # no temporary file left


def _no_space_left(*args, **kwargs):
    """Stands in for a step of dzc's atomic writers on a full disk."""
    import errno

    raise OSError(errno.ENOSPC, "No space left on device")


def test_a_full_disk_is_an_error_of_the_place_not_an_internal_error(tmp_path, monkeypatch, capsys):
    """ENOSPC while an output is written: one line naming the file and the cause, exit 2, no
    temporary file left and no half file; another OSError inside the block stays what it is."""
    import errno

    from dzc._io import OutputError, atomic_open

    out = tmp_path / "result.json"
    with pytest.raises(OutputError, match=r"cannot write \(no space left on device\)$"):
        with atomic_open(out) as fh:
            fh.write("{")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError):
        with atomic_open(out):
            raise FileNotFoundError(errno.ENOENT, "No such file or directory", "some-input")
    assert list(tmp_path.iterdir()) == []

    import dzc._io as io

    # inside dzc's atomic writers only (a global os.replace would also fail numba's cache writes
    # on a machine whose kernel cache is not warm: a different error, not dzc's)
    monkeypatch.setattr(io, "_normal_mode", _no_space_left)
    rc = main(["simulate", str(tmp_path / "sim"), "--preset", "small", "--frames", "2", "--noise-free"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("dzc: error: ") and "no space left on device" in err[-1], err
    assert "internal error" not in "\n".join(err)


def test_a_full_cache_folder_costs_only_the_cache(tmp_path, monkeypatch):
    """dzc's own caches (EOP table, defect map, geoid window, catalogue summary) are written on a
    best-effort basis: a full disk there is no error of the command (the next process rebuilds)."""
    import dzc._io as io
    from dzc import eop, geoid
    from dzc.defects import DefectMap

    monkeypatch.setenv("DZC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(io, "_normal_mode", _no_space_left)
    (tmp_path / "finals.txt").write_text("x")
    eop._store_table(tmp_path / "finals.txt", {"a": 1})
    geoid._store_window(tmp_path / "grid.bin", 0, 0, np.zeros((4, 4)))
    dm = DefectMap.empty((8, 8), source="session", instrument="cam-1")
    assert dm.save_cache() is None
    assert not [p for p in (tmp_path / "cache").rglob("*") if p.is_file() and not p.name.endswith(".lock")]


def test_unwritable_output_is_refused_before_the_work(tmp_path):
    """A read-only place: as root every ordinary folder is writable, so /proc (where no file can
    be created) stands in for it; as another user a folder without write permission."""
    from dzc._io import OutputError, check_output

    if os.geteuid() == 0:
        target = Path("/proc/dzc-output-test/result.json")
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        target = ro / "result.json"
    with pytest.raises(OutputError, match="cannot write"):
        check_output(target, option="--out")
    # the command refuses at once, in one line (it used to solve and then fail: internal error)
    s = tmp_path / "s"
    s.mkdir()
    _frame(s / "frame_000.fits")
    assert main(["solve", str(s), "-o", str(target)]) == 2
    with pytest.raises(OutputError, match="is a file"):
        check_output(_frame(tmp_path / "x.fits") / "result.json", option="--out")


def test_fresh_cache_notice_does_not_break_the_error_line(tmp_path, monkeypatch):
    """On a fresh machine the default catalogue is built first (a notice on stderr); a command
    that fails must still end in exactly one error line, and cheap checks come before the build."""
    monkeypatch.setenv("DZC_CACHE_DIR", str(tmp_path / "empty-cache"))
    env = {**os.environ, "DZC_CACHE_DIR": str(tmp_path / "empty-cache")}
    (tmp_path / "s").mkdir()
    _frame(tmp_path / "s" / "frame_000.fits")
    p = subprocess.run([sys.executable, "-m", "dzc", "simulate", str(tmp_path / "s"), "--preset", "small"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and p.stderr.startswith("dzc: error:"), p.stderr
    assert not (tmp_path / "empty-cache").exists() or not any((tmp_path / "empty-cache").glob("*.dzcat"))


def test_watch_ctrl_c_without_idle_exits_130_with_one_line(tmp_path):
    """``dzc watch DIR`` stopped with Ctrl-C (its documented way to stop) used to end in
    ``internal error: TypeError`` (the summary formatted --idle, which is None)."""
    live = tmp_path / "live"
    live.mkdir()
    # SIGINT's default disposition in the child: a test run in a background job inherits SIGINT
    # ignored, and Python then installs no KeyboardInterrupt handler (the signal would do nothing)
    p = subprocess.Popen([sys.executable, "-m", "dzc", "watch", str(live), "--poll", "0.1"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        first = p.stderr.readline()          # "watching DIR ...": it is set up and polling
        assert first.startswith("watching "), first
        time.sleep(0.5)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    lines = err.splitlines()
    assert p.returncode == 130, err
    assert len(lines) == 1 and lines[0].startswith("dzc: interrupted:") and "Traceback" not in err, err


def test_watch_summary_with_idle_none_formats(monkeypatch, tmp_path, capsys):
    """The summary line of an interrupted watch with a result (no --idle) is printed, exit 130."""
    import dzc.watch as dw
    from dzc.watch import WatchSummary

    res = {"astronomical_latitude_deg": 52.0, "astronomical_longitude_deg": 9.0,
           "sigma_latitude_arcsec": 0.1, "sigma_longitude_arcsec": 0.1}
    summary = WatchSummary(reason="interrupted", result=res, frames=[Path("a"), Path("b"), Path("c"), Path("d")],
                           n_pairs=2, out=tmp_path / "r.json")
    monkeypatch.setattr(dw, "watch", lambda *a, **k: summary)
    rc = main(["watch", str(tmp_path)])
    out, err = capsys.readouterr()
    assert rc == 130 and "stopped (interrupted)" in out
    assert err.splitlines()[-1].startswith("dzc: interrupted:") and "Traceback" not in err
