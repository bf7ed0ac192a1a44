"""Instrument calibration (dzc.calibrate, dzc.instrument; docs/calibration.md).

The estimators are checked on synthetic pairs whose answer is known, then end to end on
rendered sessions: a tiltmeter with scale 1.025/0.97 and axes turned 1.5°, four sessions tilted
~30″ north, east, south and west, and a fifth session solved with and without the calibration."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dzc.calibrate import PairObs, fit_tiltmeter, meter_matrix
from dzc.errors import DzcError
from dzc.geometry import ARCSEC_PER_RAD, tangent_basis, unit, unit_from_lonlat_deg
from dzc.instrument import Instrument, load_instrument, read_instrument_doc

SCALES = (1.025, 0.97)
ANGLE_DEG = 1.5
TILTS = ((0.0, 30.0), (30.0, 0.0), (0.0, -30.0), (-30.0, 0.0))   # east, north (arcsec): N, E, S, W


def _synthetic_pairs(tilts, C, *, noise_arcsec=0.05, seed=1, zero=(1.5, -0.8), n_turns=8):
    """Opposite pairs of sessions with the axis tilted by ``tilts`` (east, north arcsec) about one
    plumb line; readings C·(t·ex, t·ey) + zero + noise; the astrometric axis with noise."""
    rng = np.random.default_rng(seed)
    U = unit_from_lonlat_deg(9.71, 52.38)
    _, e, n = tangent_basis(U)
    out = []
    for s, (te, tn) in enumerate(tilts):
        for k in range(n_turns // 2):
            t = (te + rng.normal(0, 0.3)) * e + (tn + rng.normal(0, 0.3)) * n
            t /= ARCSEC_PER_RAD
            A = unit(U + t)
            meas_A = unit(A + (rng.normal(0, noise_arcsec) * e + rng.normal(0, noise_arcsec) * n) / ARCSEC_PER_RAD)
            sky = []
            reads = []
            for psi in (math.radians(23 + 45 * k), math.radians(23 + 45 * k + 180)):
                ey = math.sin(psi) * e + math.cos(psi) * n
                ex = math.cos(psi) * e - math.sin(psi) * n
                sky.append((ex, ey))
                comp = np.array([t @ ex, t @ ey]) * ARCSEC_PER_RAD
                reads.append(C @ comp + np.array(zero) + rng.normal(0, 0.02, 2))
            out.append(PairObs(session=s, station=0, frames=(f"f{2 * k}", f"f{2 * k + 1}"), epoch_utc="2025-10-15T14:00:00",
                               epoch_jd=2460964.0 + s + k / 100, axis_dir=meas_A, axis_px=np.array([500.0, 500.0]),
                               sky_i=sky[0], sky_j=sky[1], read_i=reads[0], read_j=reads[1]))
    return out


def test_tiltmeter_recovers_scale_and_angle_from_four_tilted_sessions():
    C = meter_matrix(*SCALES, math.radians(ANGLE_DEG))
    block, diag, plumb = fit_tiltmeter(_synthetic_pairs(TILTS, C))
    assert block["determined"], block["reason"]
    assert abs(block["scale_x"] - SCALES[0]) < 3 * block["sigma_scale_x"] + 1e-4
    assert abs(block["scale_y"] - SCALES[1]) < 3 * block["sigma_scale_y"] + 1e-4
    assert abs(block["axes_angle_deg"] - ANGLE_DEG) < 3 * block["sigma_axes_angle_deg"] + 1e-3
    assert block["sigma_scale_x"] < 0.005 and block["sigma_axes_angle_deg"] < 0.2
    assert block["matrix_model"] == "rigid"
    # the diagnostics: calibrated readings follow the astrometric tilt
    d = np.array([[p["calibrated_x_arcsec"] - p["astrometric_x_arcsec"], p["calibrated_y_arcsec"] - p["astrometric_y_arcsec"]]
                  for p in diag])
    assert np.sqrt(np.mean(d ** 2)) < 0.2
    assert len(plumb) == 1


def test_tiltmeter_sign_of_the_angle():
    """Axes turned by −1.5° come out as −1.5° (the angle from image +x toward image +y)."""
    C = meter_matrix(1.0, 1.0, math.radians(-ANGLE_DEG))
    block, _, _ = fit_tiltmeter(_synthetic_pairs(TILTS, C, seed=3))
    assert block["axes_angle_deg"] == pytest.approx(-ANGLE_DEG, abs=0.15)


def test_tiltmeter_non_orthogonal_axes_are_found():
    C = meter_matrix(1.0, 1.0, math.radians(0.5), math.radians(2.5))
    block, _, _ = fit_tiltmeter(_synthetic_pairs(TILTS, C, seed=4, noise_arcsec=0.02))
    assert block["nonorthogonality_deg"] == pytest.approx(2.0, abs=0.2)
    assert block["matrix_model"] == "general"
    np.testing.assert_allclose(block["matrix"], C, atol=2e-3)


def test_one_untilted_session_does_not_determine_the_tiltmeter():
    C = meter_matrix(*SCALES, math.radians(ANGLE_DEG))
    block, _, _ = fit_tiltmeter(_synthetic_pairs([(0.5, -0.3)], C))
    assert not block["determined"]
    assert "tilt" in block["reason"] and "not determined" in block["reason"]


def test_too_few_pairs_with_readings():
    block, diag, plumb = fit_tiltmeter([])
    assert not block["determined"] and diag == [] and plumb == {}


def test_instrument_corrects_the_readings_exactly():
    C = meter_matrix(*SCALES, math.radians(ANGLE_DEG))
    ins = Instrument(path=None, sha256="", doc={}, tilt_matrix=C)
    tx, ty = 12.0, -7.0
    r = C @ [tx, ty]
    assert ins.tilt(*r) == pytest.approx((tx, ty), abs=1e-12)


def test_instrument_encoder_and_reference_corrections():
    ins = Instrument(path=None, sha256="", doc={}, encoder_ab_arcsec=(3.0, -4.0), bias_lat_arcsec=0.36,
                     bias_lon_arcsec=-0.18)
    assert ins.rotation_deg(0.0) == pytest.approx(-3.0 / 3600)
    assert ins.rotation_deg(90.0) == pytest.approx(90.0 + 4.0 / 3600)
    lat, lon = ins.position(52.0, 9.0)
    assert (lat - 52.0) * 3600 == pytest.approx(-0.36)
    assert (lon - 9.0) * 3600 * math.cos(math.radians(lat)) == pytest.approx(0.18)


def test_a_minimal_instrument_file_is_described(tmp_path):
    """Only what load_instrument requires (a file written by hand or by another program): the
    result's description of the changes does not need calibrate's extra keys."""
    p = tmp_path / "instrument.json"
    p.write_text('{"format": "dzc-instrument", "format_version": 1, '
                 '"tiltmeter": {"determined": true, "matrix": [[1.01, 0], [0, 0.99]]}, '
                 '"encoder": {"determined": true, "a_arcsec": 3.0, "b_arcsec": -4.0}}')
    ch = load_instrument(p).record()["changes"]
    assert "1.0100" in ch["tiltmeter"] and 'a +3.0"' in ch["encoder"]


@pytest.mark.parametrize("content, why", [
    (None, "no such file"),
    ("{not json", "not JSON"),
    ('{"format": "something-else"}', "not an instrument file"),
    ('{"format": "dzc-instrument", "format_version": 7}', "format_version"),
    ('{"format": "dzc-instrument", "format_version": 1, "tiltmeter": {"determined": true, "matrix": [[1, 0]]}}',
     "tiltmeter.matrix"),
])
def test_bad_instrument_files_are_refused_in_one_line(tmp_path, content, why):
    p = tmp_path / "instrument.json"
    if content is not None:
        p.write_text(content)
    with pytest.raises(DzcError) as exc:
        load_instrument(p)
    msg = str(exc.value)
    assert why in msg and "\n" not in msg and "instrument.json" in msg


# --------------------------------------------------------------------------- end to end, rendered

CLOCK_OFFSET_S = 0.05
ECC_ARCSEC, ECC_PHASE_DEG = 30.0, 40.0
FIFTH_TILT = (14.0, -21.0)
#: a good night (the default 0.25″ gives a session σ of ~0.08″ by itself, and the criterion is 0.1″)
IMAGE_MOTION_ARCSEC = 0.15


def _config(k: int, tilt, **kw):
    from dzc.simulate import SimConfig

    return SimConfig.preset("small", axis_tilt_east_arcsec=tilt[0], axis_tilt_north_arcsec=tilt[1], seed=4100 + k,
                            start_utc=f"2025-10-{15 + k:02d}T14:00:00.000", tilt_scale_x=SCALES[0],
                            tilt_scale_y=SCALES[1], tilt_axes_angle_deg=ANGLE_DEG,
                            encoder_eccentricity_arcsec=ECC_ARCSEC, encoder_eccentricity_phase_deg=ECC_PHASE_DEG,
                            clock_offset_s=CLOCK_OFFSET_S, distortion_p1=4e-5, distortion_p2=-2e-5,
                            image_motion_arcsec=IMAGE_MOTION_ARCSEC, **kw)


@pytest.fixture(scope="module")
def tilted(tmp_path_factory):
    """Four sessions tilted ~30″ N/E/S/W and a fifth at another tilt, one station, solved."""
    from dzc.calibrate import solve_for_calibration
    from dzc.simulate import simulate_session

    root = tmp_path_factory.mktemp("tilted")
    dirs = []
    for k, tilt in enumerate(TILTS + (FIFTH_TILT,)):
        d = root / f"s{k}"
        simulate_session(d, _config(k, tilt))
        dirs.append(d)
    sessions = solve_for_calibration(dirs[:4], workers=2)
    truth = json.loads((dirs[4] / "truth.json").read_text())
    return {"root": root, "dirs": dirs, "sessions": sessions, "truth": truth}


def _write(doc, path):
    from dzc._io import write_json_atomic

    write_json_atomic(path, doc)
    return path


def _error_arcsec(res: dict, truth: dict) -> tuple[float, float]:
    return res["xi_arcsec"] - truth["xi_arcsec"], res["eta_arcsec"] - truth["eta_arcsec"]


def test_calibration_recovers_the_tiltmeter_and_encoder(tilted):
    from dzc.calibrate import calibrate_sessions

    doc = calibrate_sessions(tilted["sessions"])
    t = doc["tiltmeter"]
    assert t["determined"], t["reason"]
    assert abs(t["scale_x"] - SCALES[0]) < 0.01 and abs(t["scale_y"] - SCALES[1]) < 0.01, t
    assert abs(t["axes_angle_deg"] - ANGLE_DEG) < 0.3, t
    for k, truth in (("scale_x", SCALES[0]), ("scale_y", SCALES[1]), ("axes_angle_deg", ANGLE_DEG)):
        assert abs(t[k] - truth) < 4 * t["sigma_" + k], (k, t[k], t["sigma_" + k])
    assert t["n_sessions"] == 4 and t["n_frames"] == 64
    e = doc["encoder"]
    assert e["determined"] and e["direction"] == 1
    assert abs(e["eccentricity_arcsec"] - ECC_ARCSEC) < max(4 * e["sigma_eccentricity_arcsec"], 1.0), e
    assert abs((e["eccentricity_phase_deg"] - ECC_PHASE_DEG + 180) % 360 - 180) < max(4 * e["sigma_eccentricity_phase_deg"], 2.0)
    assert e["rms_residual_arcsec"] < e["rms_residual_before_arcsec"] / 3
    a = doc["axis_pixel"]
    assert a["determined"] and a["stable"] and a["n_sessions"] == 4
    assert [s["station"] for s in doc["sessions"]] == [1, 1, 1, 1]
    # strict JSON, and it loads as an instrument
    path = _write(doc, tilted["root"] / "instrument.json")
    ins = load_instrument(path)
    assert "tiltmeter" in ins.applied and "encoder" in ins.applied
    assert read_instrument_doc(path)["format"] == "dzc-instrument"


def test_fifth_session_with_the_calibration_is_right_and_without_it_is_not(tilted):
    from dzc.calibrate import calibrate_sessions
    from dzc.solve import solve_session

    truth = tilted["truth"]
    doc = calibrate_sessions(tilted["sessions"], reference_deflection=(truth["xi_arcsec"], truth["eta_arcsec"]))
    ref = doc["reference"]
    assert abs(ref["clock_offset_s"] - CLOCK_OFFSET_S) < max(3 * ref["sigma_clock_offset_s"], 0.004), ref
    assert abs(ref["bias_latitude_arcsec"]) < max(3 * ref["sigma_bias_latitude_arcsec"], 0.05), ref
    path = _write(doc, tilted["root"] / "instrument-ref.json")
    cal = solve_session(tilted["dirs"][4], instrument=str(path), workers=2).to_dict()
    e1 = _error_arcsec(cal, truth)
    assert abs(e1[0]) <= 3 * cal["sigma_latitude_arcsec"] and abs(e1[1]) <= 3 * cal["sigma_longitude_arcsec"], \
        (e1, cal["sigma_latitude_arcsec"], cal["sigma_longitude_arcsec"])
    # what the calibration adds to the session's own noise: against the same session solved with
    # the true meter matrix and no biases (the fifth session's noise alone is ~0.04-0.08″ here;
    # benchmarks/bench_calibrate.py measures the ≤ 0.1″ criterion over many seeds)
    exact = dict(doc, tiltmeter=dict(doc["tiltmeter"], matrix=meter_matrix(*SCALES, math.radians(ANGLE_DEG)).tolist(),
                                     sigma_scale_x=0.0, sigma_scale_y=0.0, sigma_axes_angle_deg=0.0),
                 reference=dict(ref, bias_latitude_arcsec=0.0, bias_longitude_arcsec=-CLOCK_OFFSET_S * 15.041067
                                * math.cos(math.radians(truth["config"]["lat_deg"])), sigma_bias_latitude_arcsec=0.0,
                                sigma_bias_longitude_arcsec=0.0))
    ideal = solve_session(tilted["dirs"][4], instrument=str(_write(exact, tilted["root"] / "exact.json")), workers=2).to_dict()
    e_ideal = _error_arcsec(ideal, truth)
    assert abs(e1[0] - e_ideal[0]) <= 0.06 and abs(e1[1] - e_ideal[1]) <= 0.06, (e1, e_ideal)
    assert math.hypot(*e1) <= 0.2, e1
    rec = cal["instrument_calibration"]
    assert rec["file"] == str(path) and len(rec["sha256"]) == 64
    assert set(rec["applied"]) >= {"tiltmeter", "encoder", "reference"} and "tiltmeter" in rec["changes"]
    assert cal["tilt"]["check"]["ok"]


def test_fifth_session_without_the_calibration_is_refused(tilted):
    """Without the calibration the meter's errors on a 25″ tilt (≈ 1″) turn with the instrument:
    the tilt check sees readings that do not follow the astrometric axis and refuses."""
    from dzc.solve import solve_session

    with pytest.raises(DzcError, match="tilt readings disagree with the astrometric axis.*dzc calibrate"):
        solve_session(tilted["dirs"][4], workers=2)


def test_instrument_for_another_sensor_is_refused(tilted, tmp_path):
    from dzc.solve import solve_session

    doc = json.loads((tilted["root"] / "instrument.json").read_text()) if (tilted["root"] / "instrument.json").exists() \
        else {"format": "dzc-instrument", "format_version": 1}
    doc["instrument"] = {"sensor_nx_px": 4096, "sensor_ny_px": 4096}
    path = _write(doc, tmp_path / "other.json")
    with pytest.raises(DzcError, match="4096 x 4096 px sensor but the frames are 1024 x 1024"):
        solve_session(tilted["dirs"][4], instrument=str(path), workers=2)


def test_a_new_instrument_file_changes_the_batch_settings_hash(tmp_path):
    """Re-calibrating into the same file name re-solves the sessions of a batch database."""
    import os

    from dzc.batch import batch_settings, settings_hash

    p = tmp_path / "instrument.json"
    p.write_text('{"format": "dzc-instrument", "format_version": 1}')
    h1 = settings_hash(batch_settings(instrument=str(p)))
    assert h1 != settings_hash(batch_settings())
    p.write_text('{"format": "dzc-instrument", "format_version": 1, "tiltmeter": null}')
    os.utime(p, ns=(1, 2))
    assert settings_hash(batch_settings(instrument=str(p))) != h1
