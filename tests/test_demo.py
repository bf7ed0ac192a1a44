"""``dzc demo`` end to end (small preset): simulate, solve, result.json, report.html, summary."""
from __future__ import annotations

import json
import math
import re

import pytest

from dzc.cli import main


def test_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--preset", "small", "--clouds", "6"]) == 0
    text = capsys.readouterr().out
    # the folder it names, with everything in it
    assert str(out / "report.html") in text and str(out / "result.json") in text
    for name in ("result.json", "report.html", "DZC-DEMO", "frames/truth.json", "figures/pairs.png"):
        assert (out / name).exists(), name
    assert len(list((out / "frames").glob("*.fits"))) == 16
    # the summary: Φ, Λ, ξ, η with σ, the truth, the error, the time taken
    for word in ("astronomical latitude Φ", "astronomical longitude Λ", "ξ = Φ − φ", "η = (Λ − λ)·cos φ",
                 "truth", "error", "total"):
        assert word in text, word
    res = json.loads((out / "result.json").read_text())
    truth = json.loads((out / "frames" / "truth.json").read_text())
    d_lat = (res["astronomical_latitude_deg"] - truth["astronomical_latitude_deg"]) * 3600
    d_lon = ((res["astronomical_longitude_deg"] - truth["astronomical_longitude_deg"]) * 3600
             * math.cos(math.radians(truth["astronomical_latitude_deg"])))
    # the printed errors are those of the files
    m = re.search(r"astronomical latitude Φ.*?([+-]\d+\.\d+)″\s*$", text, re.M)
    assert m and abs(float(m.group(1)) - d_lat) < 1e-3
    # a correct solution: within 5 σ of the truth (σ ≈ 0.1″ for the small preset)
    assert abs(d_lat) < 5 * res["sigma_latitude_arcsec"] and abs(d_lon) < 5 * res["sigma_longitude_arcsec"]
    assert abs(res["xi_arcsec"] - truth["xi_arcsec"]) < 5 * res["sigma_latitude_arcsec"]
    # the cloudy frame was filled and the report shows it
    assert res["frames"][6]["stars_filled"] > 0
    html = (out / "report.html").read_text(encoding="utf-8")
    for fig in ("pairs", "stars_per_frame", "star_fields", "residuals", "tilt", "filled"):
        assert f'data-figure="{fig}"' in html, fig
    assert not re.search(r'(src|href)\s*=\s*"(https?:)?//', html)


def test_demo_folder_is_reused_only_when_it_is_a_demo(tmp_path):
    """A folder an earlier demo wrote (it has the marker) is taken again, not empty; the same
    folder without the marker is somebody else's: refused, and left as it was."""
    from dzc.cli.demo import MARKER, _prepare
    from dzc.errors import DzcError

    out = tmp_path / "d"
    _prepare(out)                      # new: created and marked
    assert [p.name for p in out.iterdir()] == [MARKER] and "dzc demo" in (out / MARKER).read_text()
    (out / "result.json").write_text("{}")
    _prepare(out)                      # its own, not empty: taken again (no error), nothing removed
    assert sorted(p.name for p in out.iterdir()) == sorted([MARKER, "result.json"])
    (out / MARKER).unlink()
    with pytest.raises(DzcError, match="is not empty and is not a dzc demo folder"):
        _prepare(out)
    assert [p.name for p in out.iterdir()] == ["result.json"] and (out / "result.json").read_text() == "{}"
    empty = tmp_path / "e"
    empty.mkdir()
    _prepare(empty)                    # an empty folder may be used
    assert [p.name for p in empty.iterdir()] == [MARKER]


@pytest.mark.parametrize("setup, args, message", [
    ("file", [], "exists and is not a folder"),
    ("foreign", [], "is not a dzc demo folder"),
    (None, ["--clouds", "x,y"], "--clouds takes frame indices"),
])
def test_demo_refuses(tmp_path, capsys, setup, args, message):
    out = tmp_path / "d"
    if setup == "file":
        out.write_text("x")
    elif setup == "foreign":
        out.mkdir()
        (out / "thesis.tex").write_text("precious")
    assert main(["demo", "--out", str(out)] + args) == 2
    err = capsys.readouterr().err
    assert err.startswith("dzc: error:") and message in err and err.count("\n") == 1
    if setup == "foreign":
        assert (out / "thesis.tex").read_text() == "precious"


# --- progress bar and messages (dzc.progress) ----------------------------------------------

class _Stream:
    def __init__(self, tty: bool):
        self.tty, self.text = tty, ""

    def isatty(self):
        return self.tty

    def write(self, s):
        self.text += s

    def flush(self):
        pass


def test_progress_bar_on_a_terminal_only():
    from dzc.progress import ProgressBar

    tty = _Stream(True)
    with ProgressBar("frames", stream=tty, min_interval_s=0.0) as bar:
        for k in range(1, 5):
            bar(k, 4, f"f{k:02d}.fits")
    assert "\r" in tty.text and "frames [" in tty.text and "4/4" in tty.text and "f04.fits" in tty.text
    assert tty.text.endswith("\n") and tty.text.count("\n") == 1  # one line, finished once
    pipe = _Stream(False)
    bar = ProgressBar("frames", stream=pipe)
    bar(1, 4, "x")
    bar(4, 4, "y")
    bar.close()
    assert pipe.text == ""  # nothing at all when not a TTY
    line = ProgressBar("solving", stream=tty, enabled=True)
    line(2, 8, "f02.fits")
    assert "[" in line.line() and "2/8" in line.line() and "eta" in line.line()


def test_terminal_progress_follows_quiet_and_verbose(caplog):
    import logging

    from dzc.progress import LogProgress, ProgressBar, terminal_progress

    logger = logging.getLogger("dzc")
    old = logger.level
    try:
        logger.setLevel(logging.INFO)
        assert isinstance(terminal_progress("x", stream=_Stream(True)), ProgressBar)
        assert isinstance(terminal_progress("x", stream=_Stream(True), quiet=True), LogProgress)
        assert isinstance(terminal_progress("x", stream=_Stream(False)), LogProgress)
        logger.setLevel(logging.DEBUG)  # --verbose: one log line per item instead of a bar
        p = terminal_progress("frames", stream=_Stream(True))
        assert isinstance(p, LogProgress)
        with caplog.at_level(logging.DEBUG, logger="dzc"):
            p(3, 16, "f03.fits")
        assert "frames: f03.fits (3/16)" in caplog.text
    finally:
        logger.setLevel(old)
