"""Filling inside dzc solve (paper 001): cloudy frames are detected and filled; the solutions of
the clear and of the cloudy session are each compared with the simulator's truth (truth.json),
and the cloudy one stays that of the same session without clouds."""
import json
import math

import pytest

from dzc.cli import main
from conftest import CLOUDY  # the frames clouded over in the cloudy_sessions fixture
from dzc.solve import solve_session


@pytest.fixture(scope="module")
def sessions(cloudy_sessions):
    """(clear, cloudy) folders: tests/conftest.py."""
    return cloudy_sessions


@pytest.fixture(scope="module")
def clear_result(sessions):
    return solve_session(sessions[0], workers=1, plate_model="affine+radial").to_dict()


def truth_of(folder):
    return json.loads((folder / "truth.json").read_text())


# errors vs the truth measured (seed 123): clear +0.062″, −0.129″; cloudy filled (paper)
# +0.052″, −0.133″, (rigorous) +0.048″, −0.134″; σ 0.15–0.16″.  Tolerances ≈ 2.3–2.5 × those.
TOL_LAT_ARCSEC, TOL_LON_ARCSEC = 0.15, 0.30


def check_against_truth(r, truth):
    """Φ, Λ·cos Φ, ξ, η against the simulator's truth, within the tolerances and within 3σ."""
    e_lat, e_lon = diff_arcsec(r, truth)
    assert abs(e_lat) < TOL_LAT_ARCSEC and abs(e_lon) < TOL_LON_ARCSEC, (e_lat, e_lon)
    assert abs(e_lat) < 3 * r["sigma_latitude_arcsec"] and abs(e_lon) < 3 * r["sigma_longitude_arcsec"]
    assert abs(r["xi_arcsec"] - truth["xi_arcsec"]) < TOL_LAT_ARCSEC, (r["xi_arcsec"], truth["xi_arcsec"])
    assert abs(r["eta_arcsec"] - truth["eta_arcsec"]) < TOL_LON_ARCSEC, (r["eta_arcsec"], truth["eta_arcsec"])


def diff_arcsec(a, b):
    dlat = (a["astronomical_latitude_deg"] - b["astronomical_latitude_deg"]) * 3600
    dlon = (a["astronomical_longitude_deg"] - b["astronomical_longitude_deg"]) * 3600 * math.cos(math.radians(b["astronomical_latitude_deg"]))
    return dlat, dlon


@pytest.mark.parametrize("method", ["paper", "rigorous"])
def test_cloudy_frames_filled(sessions, clear_result, method):
    clear, cloudy = sessions
    rc = clear_result
    r = solve_session(cloudy, workers=1, plate_model="affine+radial", fill_method=method).to_dict()
    filled = {f["file"]: f["stars_filled"] for f in r["frames"]}
    names = sorted(filled)
    for i, name in enumerate(names):
        if i in CLOUDY:
            assert filled[name] > 10, (name, filled)
        else:
            assert filled[name] == 0, (name, filled)
    assert all(rc_f["stars_filled"] == 0 for rc_f in rc["frames"])
    warn = " ".join(r["warnings"])
    assert names[CLOUDY[0]] in warn and "filled" in warn
    # filled stars are marked in the star table of the frame
    f = r["frames"][CLOUDY[0]]
    assert f["stars"]["kind"].count("filled") == f["stars_filled"]
    # each solution against the truth (the simulator's true astronomical Φ, Λ and ξ, η)
    check_against_truth(rc, truth_of(clear))
    check_against_truth(r, truth_of(cloudy))
    # and, tighter but solver against solver, the filled session against its clear twin
    # (measured 0.010″, 0.004″ paper; 0.013″, 0.005″ rigorous)
    dlat, dlon = diff_arcsec(r, rc)
    assert abs(dlat) < 0.03 and abs(dlon) < 0.03, (dlat, dlon)


def test_no_fill_option(sessions, tmp_path):
    _, cloudy = sessions
    out = tmp_path / "r.json"
    assert main(["-q", "solve", str(cloudy), "--no-fill", "--out", str(out), "--workers", "1"]) == 0
    r = json.loads(out.read_text())
    assert all(f["stars_filled"] == 0 for f in r["frames"]) and r["settings"]["fill"] is False
