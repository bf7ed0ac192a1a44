"""Paper 000, sections 1-3: the field of view and the local identification range."""
import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dzc.cli import main
from dzc.fov import field_of_view, footprint_span_deg, longitude_span_rad

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
KAF = dict(pixels_x=4096, pixel_size_x_um=9.0, focal_length_mm=600.0)


def test_paper_section3():
    """KAF-16803, f = 600 mm, latitude 34.316: field 3.5 x 3.5 deg, window 6.02 / 4.98 deg."""
    r = field_of_view(latitude_deg=34.316, **KAF)
    assert round(r.psi0_deg, 1) == 3.5
    assert abs(r.window_lon_deg - 6.02) < 0.005 + 1e-9
    assert abs(r.window_lat_deg - 4.98) < 0.005
    # the spans are exact: psi_AC from eq. 12 by hand
    assert r.psi_ac_deg == pytest.approx(math.degrees(2 * math.atan(math.sqrt(2) * 36.864 / 1200)), rel=1e-12)


def test_paper_table1_inside_window():
    """The identified stars of paper 000 table 1 / paper 001 table 1 lie inside the eq. 16 window
    around the approximate position (109, 34) used in the paper, and their spread (4.44 x 3.48 deg
    in the paper) exceeds the field of view but not the window."""
    table = SHARED / "paper-tables" / "fov_image2_stars.csv"
    if not table.exists():
        pytest.skip(f"paper tables not found at {table.parent} (shared/ must sit beside the repository)")
    rows = list(csv.DictReader(open(table)))
    lon = np.array([float(r["lon_deg"]) for r in rows])
    lat = np.array([float(r["lat_deg"]) for r in rows])
    r = field_of_view(latitude_deg=34.0, **KAF)
    w = r.window(109.0, 34.0)
    assert (lon > w["lon_min_deg"]).all() and (lon < w["lon_max_deg"]).all()
    assert (lat > w["lat_min_deg"]).all() and (lat < w["lat_max_deg"]).all()
    assert np.ptp(lon) > r.psi0_deg and np.ptp(lon) < 2 * r.window_lon_deg
    # paper: the station (109.121, 34.316) and the approximate position (109, 34) meet eq. 15
    assert r.approx_position_ok(109.121 - 109.0, 34.316 - 34.0)


@pytest.mark.parametrize("lat", [0.0, 20.0, 34.316, 50.0, 70.0, -45.0, 80.0])
def test_window_contains_true_footprint(lat):
    """Independent check: the union of the rotating sensor's footprints (gnomonic back-projection)
    fits inside the paper's spans; the longitude span of eq. 13 is that of the diagonal."""
    r = field_of_view(latitude_deg=lat, **KAF)
    dlon, dlat = footprint_span_deg(latitude_deg=lat, **KAF)
    assert dlon <= r.delta_a_max2_deg * (1 + 1e-3)
    assert dlat <= r.psi_ac_deg * (1 + 1e-9)
    assert dlon > r.delta_a_min_deg      # the turning field is wider than the aligned minimum


def test_monotonic_in_latitude():
    spans = [field_of_view(latitude_deg=l, **KAF).delta_a_max2_deg for l in range(0, 80, 5)]
    assert all(b > a for a, b in zip(spans, spans[1:]))


def test_pole_covers_all_longitudes():
    r = field_of_view(latitude_deg=89.0, **KAF)
    assert r.window_all_longitudes and r.window_lon_deg == 180.0
    assert r.window(10.0, 89.0)["all_longitudes"] and r.window(10.0, 89.0)["lat_max_deg"] == 90.0
    assert any("all longitudes" in n for n in r.notes)
    assert longitude_span_rad(0.1, math.pi / 2) == 2 * math.pi


def test_non_square_sensor():
    r = field_of_view(pixels_x=6000, pixels_y=4000, pixel_size_x_um=6.0, focal_length_mm=600.0, latitude_deg=45.0)
    sq_small = field_of_view(pixels_x=4000, pixel_size_x_um=6.0, focal_length_mm=600.0, latitude_deg=45.0)
    sq_big = field_of_view(pixels_x=6000, pixel_size_x_um=6.0, focal_length_mm=600.0, latitude_deg=45.0)
    assert r.psi0_deg == pytest.approx(sq_small.psi0_deg)
    assert sq_small.psi_ac_deg < r.psi_ac_deg < sq_big.psi_ac_deg
    assert r.delta_a_min_deg <= sq_big.delta_a_min_deg
    dlon, dlat = footprint_span_deg(pixels_x=6000, pixels_y=4000, pixel_size_x_um=6.0, focal_length_mm=600.0, latitude_deg=45.0)
    assert dlon <= r.delta_a_max2_deg * (1 + 1e-3) and dlat <= r.psi_ac_deg * (1 + 1e-9)


@pytest.mark.parametrize("bad", [dict(pixels_x=0), dict(pixel_size_x_um=-1.0), dict(focal_length_mm=float("nan")), dict(latitude_deg=91.0)])
def test_bad_inputs(bad):
    kw = dict(latitude_deg=34.0, **KAF)
    kw.update(bad)
    with pytest.raises(ValueError):
        field_of_view(**kw)


def test_cli_json(capsys):
    assert main(["fov", "--pixels", "4096", "--pixel-size-um", "9", "--focal-length-mm", "600", "--latitude", "34.316", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    for k in ("psi0_deg", "psi_prime_deg", "psi_ac_deg", "delta_a_min_deg", "delta_a_max_deg", "delta_a_max2_deg",
              "window_lon_deg", "window_lat_deg", "approx_max_lon_error_deg", "approx_max_lat_error_deg"):
        assert isinstance(d[k], float)
    assert round(d["window_lon_deg"], 2) == 6.02 and round(d["window_lat_deg"], 2) == 4.98


def test_cli_table_and_frame(tmp_path, capsys):
    from dzc.frames import make_header, write_frame

    p = tmp_path / "f.fits"
    write_frame(p, np.zeros((64, 64), np.uint16), make_header(date_obs="2026-01-01T00:00:00", exptime_s=1, focal_length_mm=600,
                pixel_size_x_um=9 * 64, site_lat_deg=34.316, site_lon_deg=109.0, site_height_m=0))
    assert main(["fov", "--frame", str(p)]) == 0
    out = capsys.readouterr().out
    assert "identification window (eq. 16)" in out and "6.02" in out


def test_cli_errors(capsys):
    assert main(["fov", "--pixels", "4096"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dzc: error:") and "--latitude" in err and "\n" not in err
    assert main(["fov", "--frame", "/nonexistent.fits"]) == 2
    assert "not found" in capsys.readouterr().err


def test_console_script():
    out = subprocess.run([sys.executable, "-m", "dzc", "fov", "--pixels", "1024", "--pixel-size-um", "36",
                          "--focal-length-mm", "600", "--latitude", "34.316", "--json"], capture_output=True, text=True)
    assert out.returncode == 0 and json.loads(out.stdout)["window_lat_deg"] == pytest.approx(4.975, abs=1e-3)


def test_verbosity_options_after_the_command(capsys):
    """-q / -v work before and after the sub-command: they set the level of dzc's messages
    (WARNING / DEBUG; INFO without either) and leave the command's output alone."""
    import logging

    args = ["--pixels", "4096", "--pixel-size-um", "9", "--focal-length-mm", "600", "--latitude", "34", "--json"]
    lg = logging.getLogger("dzc")
    saved = lg.handlers[:], lg.level, lg.propagate
    levels, outputs = {}, set()
    try:
        for name, argv in (("none", ["fov", *args]), ("q after", ["fov", *args, "-q"]), ("q before", ["-q", "fov", *args]),
                           ("v after", ["fov", *args, "-v"]), ("v before", ["-v", "fov", *args])):
            assert main(argv) == 0, name
            cap = capsys.readouterr()
            assert cap.err == "", name
            outputs.add(cap.out)
            levels[name] = lg.level
    finally:
        lg.handlers[:], lg.level, lg.propagate = saved
    assert levels == {"none": logging.INFO, "q after": logging.WARNING, "q before": logging.WARNING,
                      "v after": logging.DEBUG, "v before": logging.DEBUG}
    assert len(outputs) == 1 and json.loads(outputs.pop())["window_lat_deg"] > 0
