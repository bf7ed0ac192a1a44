"""dzc solve end to end on simulated sessions (the simulator's forward model is written apart
from the solver's inverse: astropy's apparent places vs dzc's ERFA chain)."""
import json
import re

import numpy as np
import pytest

from dzc.cli import main
from dzc.errors import SessionError, SolveError
from dzc.simulate import SimConfig, simulate_session
from dzc.solve import solve_session

from conftest import CLEAN  # the shared sessions (clean_session, …) are fixtures there
from sphere import err_arcsec


@pytest.fixture(scope="module")
def realistic_session(tmp_path_factory):
    d = tmp_path_factory.mktemp("real")
    truth = simulate_session(d, SimConfig.preset("small", seed=5, lat_deg=-33.9, lon_deg=18.4, xi_arcsec=-6.0,
                                                 eta_arcsec=9.0, parity=-1))
    return d, truth


def test_clean_session_is_exact(clean_session):
    d, truth = clean_session
    r = solve_session(d, workers=1).to_dict()
    dlat, dlon = err_arcsec(r, truth)
    ax = np.array([[f["axis_x_px"], f["axis_y_px"]] for f in truth["frames"]]).mean(axis=0)
    dax = max(max(abs(p["axis_x_px"] - ax[0]), abs(p["axis_y_px"] - ax[1])) for p in r["pairs"])
    print(f"\nclean session: ΔΦ {dlat:+.5f}\", ΔΛ·cosΦ {dlon:+.5f}\", joint − pair mean "
          f"{r['joint']['minus_pair_mean_latitude_arcsec']:+.6f}\", {r['joint']['minus_pair_mean_longitude_arcsec']:+.6f}\", "
          f"axis pixel off by ≤ {dax:.4f} px")
    # 12.4"/px small preset, no noise: the software's own error.  Measured with the default
    # affine+radial plates +0.0047", +0.0003" (affine: +0.0010", −0.0011"); over 30 noise-free
    # sessions of 16 pairs without distortion the rms is 0.0016" / 0.0018" with either model, so this
    # session is an unlucky star field.  Limit: the σ model's floor (MODEL_FLOOR_ARCSEC) + 20 %
    assert abs(dlat) < 0.006 and abs(dlon) < 0.006, (dlat, dlon)
    assert r["xi_arcsec"] == pytest.approx(truth["xi_arcsec"], abs=0.006)
    assert r["eta_arcsec"] == pytest.approx(truth["eta_arcsec"], abs=0.006)
    # the model that matches these optics (no distortion) keeps the old, tighter limit (~3x)
    a = solve_session(d, workers=1, plate_model="affine").to_dict()
    alat, alon = err_arcsec(a, truth)
    assert abs(alat) < 0.003 and abs(alon) < 0.003, (alat, alon)
    assert len(r["pairs"]) == 8 and r["pairs_used"] >= 7
    # the joint adjustment agrees with the pair mean: measured 0.00003", 0.00002" (was < 0.01")
    assert abs(r["joint"]["minus_pair_mean_latitude_arcsec"]) < 0.0005
    assert abs(r["joint"]["minus_pair_mean_longitude_arcsec"]) < 0.0005
    # axis pixel of every pair = the simulator's rotation-axis pixel: measured ≤ 0.0027 px (was 0.01)
    assert dax < 0.006, dax
    for f in r["frames"]:
        assert f["status"] == "ok" and f["stars_identified"] > 50 and f["stars_filled"] == 0
        assert len(f["stars"]["x_px"]) == len(f["stars"]["kind"])


def test_realistic_session_honest_sigma(realistic_session, tmp_path):
    d, truth = realistic_session
    out = tmp_path / "r.json"
    assert main(["-q", "solve", str(d), "--out", str(out), "--identified-csv", str(tmp_path / "csv")]) == 0
    r = json.loads(out.read_text())
    dlat, dlon = err_arcsec(r, truth)
    assert r["sigma_latitude_arcsec"] < 0.2 and r["sigma_longitude_arcsec"] < 0.2
    assert abs(dlat) < 3 * r["sigma_latitude_arcsec"] and abs(dlon) < 3 * r["sigma_longitude_arcsec"], (dlat, dlon, r["sigma_latitude_arcsec"])
    for k in ("astronomical_latitude_deg", "astronomical_longitude_deg", "sigma_latitude_arcsec", "sigma_longitude_arcsec",
              "geodetic_latitude_deg", "geodetic_longitude_deg", "xi_arcsec", "eta_arcsec", "pairs", "frames", "warnings",
              "catalog", "software_version"):
        assert k in r
    for f in r["frames"]:
        for k in ("file", "stars_detected", "stars_identified", "stars_filled", "rms_arcsec", "status"):
            assert k in f
    csvs = sorted((tmp_path / "csv").glob("*.csv"))
    assert len(csvs) == 16
    lines = csvs[0].read_text().splitlines()
    assert lines[0].startswith("#") and "pixel origin 0" in lines[0]
    assert lines[1] == "catalog_id,x,y,lon_deg,lat_deg,residual_arcsec,filled"
    # the identified stars' terrestrial lon/lat lie around the station
    lon, lat = np.array([[float(v) for v in l.split(",")[3:5]] for l in lines[2:]]).T
    assert abs(np.median(lat) - truth["astronomical_latitude_deg"]) < 2.0


def test_no_pair_is_refused(tmp_path):
    simulate_session(tmp_path, SimConfig.preset("small", seed=3, scheme="list", rotation_angles_deg=(0.0, 90.0), **CLEAN))
    with pytest.raises(SessionError, match="opposite pair"):
        solve_session(tmp_path)


def test_cli_failure_leaves_no_result(tmp_path, capsys):
    out = tmp_path / "r.json"
    (tmp_path / "empty").mkdir()
    assert main(["solve", str(tmp_path / "empty"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no FITS frames" in err[0] and not out.exists()


def test_bad_plate_model(clean_session):
    with pytest.raises(SolveError, match="plate model"):
        solve_session(clean_session[0], plate_model="cubic")


def test_wrong_approximate_position_solved_blindly(clean_session):
    """Approximate position 20 deg off: the local identification fails, the blind one (the
    default) identifies every frame, and the answer is the right one (never a wrong answer)."""
    d, truth = clean_session
    r = solve_session(d, workers=1, approx_lat_deg=truth["geodetic_latitude_deg"] + 20.0).to_dict()
    # (and that the clean session's tilt, which does not wobble, could not be checked)
    assert [w for w in r["warnings"] if "could not be checked" not in w] == [
        "16 of 16 frames identified without a prior (blind identification): the local identification about the "
        "header position failed"]
    dlat, dlon = err_arcsec(r, truth)
    assert abs(dlat) < 0.006 and abs(dlon) < 0.006, (dlat, dlon)   # as the right approximate position
    assert all(f["status"] == "ok" and f["identification"]["blind"]["ok"] for f in r["frames"])


def test_wrong_approximate_position_refused_without_blind(clean_session):
    """... and without the blind identification a clear one-line refusal naming the cause."""
    d, truth = clean_session
    with pytest.raises(SolveError) as exc:
        solve_session(d, workers=1, approx_lat_deg=truth["geodetic_latitude_deg"] + 20.0, blind=False)
    msg = str(exc.value)
    assert "\n" not in msg and exc.value.path == str(d)
    assert re.fullmatch(re.escape(f"{d}: no opposite pair could be solved: 16 of 16 frames dropped, e.g. ")
                        + r"frame_0\d\d\.fits: identification failed \(false-match probability 10\^-?\d+\.\d too high "
                        r"\(need ≤ 10\^-9\) with \d+ matches; it assumes the header's position, SITELAT, SITELONG and "
                        r"DATE-OBS, right to \d\.\d\d° and its plate scale, [0-9.]+\"/px of FOCALLEN and XPIXSZ, to ±6%\)",
                        msg), msg


def test_settings_overrides_are_settings_fields(tmp_path):
    """Keyword arguments of solve_session(s) are SolveSettings fields (dataclasses.replace); another
    name is refused before any work, naming it and the valid ones."""
    from dzc.solve import SolveSettings, solve_sessions

    with pytest.raises(TypeError, match=r"'plate_modle'.*valid: catalog, plate_model"):
        solve_session(tmp_path, plate_modle="affine")
    with pytest.raises(TypeError, match="'nope'"):
        solve_sessions(tmp_path, SolveSettings(), nope=1)
    s = SolveSettings(plate_model="affine+radial").replace(eop_file=tmp_path / "finals.txt", fill=False)
    assert s.eop_file == str(tmp_path / "finals.txt") and s.plate_model == "affine+radial" and not s.fill
    assert SolveSettings.from_dict({**s.to_dict(), "other": 1}) == s
