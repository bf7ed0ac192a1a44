"""The instrument calibration in the report (issue 17, point 3): ``dzc report RESULT.json
--instrument instrument.json`` and the calibration-only ``dzc report instrument.json``.

The calibration is synthetic and follows docs/calibration.md ("The file") key by key: four
sessions of eight opposite pairs, a tiltmeter with scales 1.025 / 0.970 and axes turned by 1.5°
against astrometric tilts of about 30″, a camera residual field of 8 × 8 bins (a radial pattern
before, about zero after, a few empty bins), encoder residuals on a sinusoid and the axis pixels.
"""
from __future__ import annotations

import base64
import copy
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from dzc.errors import DzcError
from dzc.report import (ReportError, build_calibration_figures, load_instrument, load_result,
                        write_report)
from dzc import report as rep

PNG_URI = "data:image/png;base64,"
CALIB_FIGURES = {"calib_tiltmeter", "calib_camera", "calib_encoder", "calib_axis_pixel"}
SOURCES = ("tilt-N", "tilt-E", "tilt-S", "tilt-W")


def _tilt_matrix(scale_x=1.025, scale_y=0.970, angle_deg=1.5) -> np.ndarray:
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    return np.diag([scale_x, scale_y]) @ rot


def _sessions() -> list[dict]:
    out = []
    for s, src in enumerate(SOURCES, start=1):
        out.append({"index": s, "source": src, "first_frame": "frame_000.fits", "last_frame": "frame_015.fits",
                    "start_utc": f"2026-12-{10 + s:02d}T20:00:00.000", "end_utc": f"2026-12-{10 + s:02d}T20:40:00.000",
                    "frames": 16, "pairs": 8, "station": 1, "site_lat_deg": 52.38, "site_lon_deg": 9.71,
                    "site_height_m": 100.0, "axis_tilt_east_arcsec": 30.0 * math.sin(math.radians(90 * (s - 1))),
                    "axis_tilt_north_arcsec": 30.0 * math.cos(math.radians(90 * (s - 1))),
                    "tilt_zero_x_arcsec": 1.5, "tilt_zero_y_arcsec": -0.8})
    return out


def _tilt_pairs(rng) -> list[dict]:
    """Per session a tilt of ~30″ towards N, E, S, W; per pair the first frame turned by 45°·k."""
    m = _tilt_matrix()
    m_inv = np.linalg.inv(m)
    rows = []
    for s in range(1, 5):
        for k in range(8):
            az = math.radians(90.0 * (s - 1) - 45.0 * k)
            t = 30.0 * np.array([math.sin(az), math.cos(az)]) + rng.normal(0, 0.05, 2)
            reading = m @ t + rng.normal(0, 0.05, 2)
            cal = m_inv @ reading
            rows.append({"session": s, "frames": [f"frame_{k:03d}.fits", f"frame_{k + 8:03d}.fits"],
                         "epoch_utc": f"2026-12-{10 + s:02d}T20:{2 * k + 5:02d}:00.000",
                         "astrometric_x_arcsec": float(t[0]), "astrometric_y_arcsec": float(t[1]),
                         "reading_x_arcsec": float(reading[0]), "reading_y_arcsec": float(reading[1]),
                         "calibrated_x_arcsec": float(cal[0]), "calibrated_y_arcsec": float(cal[1])})
    return rows


def _camera_field(rng, n=8, size=4096) -> dict:
    centres = [(i + 0.5) * size / n - 0.5 for i in range(n)]
    c = (size - 1) / 2
    bd, bdy, ad, ady, ns = [], [], [], [], []
    for iy, y in enumerate(centres):
        rows = ([], [], [], [], [])
        for ix, x in enumerate(centres):
            empty = (ix, iy) in {(0, 0), (7, 7), (0, 7)}
            r2 = ((x - c) ** 2 + (y - c) ** 2) / c**2
            vals = (0.15 * r2 * (x - c) / c, 0.15 * r2 * (y - c) / c,
                    float(rng.normal(0, 0.004)), float(rng.normal(0, 0.004)), 300)
            for col, v in zip(rows, vals):
                col.append(None if empty else v)
            rows[4][-1] = 0 if empty else 300
        for col, r in zip((bd, bdy, ad, ady, ns), rows):
            col.append(r)
    return {"x_px": centres, "y_px": centres, "before_dx_px": bd, "before_dy_px": bdy,
            "after_dx_px": ad, "after_dy_px": ady, "n_stars": ns}


def _encoder_frames(rng) -> list[dict]:
    rows = []
    for s in range(1, 5):
        for j in range(16):
            rot = (45.0 * j + 0.004) % 360.0
            model = 30.0 * math.sin(math.radians(rot - 40.0))
            rows.append({"session": s, "frame": f"frame_{j:03d}.fits", "rotatang_deg": rot,
                         "astrometric_deg": (rot + 23.0) % 360.0, "residual_arcsec": model + float(rng.normal(0, 1.0)),
                         "model_arcsec": model})
    return rows


def _axis_pixels(rng) -> list[dict]:
    return [{"session": s, "epoch_utc": f"2026-12-{10 + s:02d}T20:{2 * k + 5:02d}:00.000",
             "x_px": 2103.2 + float(rng.normal(0, 0.05)), "y_px": 1990.7 + float(rng.normal(0, 0.04))}
            for s in range(1, 5) for k in range(8)]


def make_instrument(seed: int = 17) -> dict:
    """An instrument.json as docs/calibration.md describes it."""
    rng = np.random.default_rng(seed)
    terms = ["u2", "uv", "v2", "u3", "u2v", "uv2", "v3", "r4"]
    return {
        "format": "dzc-instrument", "format_version": 1, "software": "dzc 0.1.0",
        "created_utc": "2026-12-21T19:00:00",
        "instrument": {"telescope": "DZC-2", "instrument": "KAF-16803", "sensor_nx_px": 4096, "sensor_ny_px": 4096},
        "sessions": _sessions(),
        "tiltmeter": {"determined": True, "reason": "4 sessions tilted N, E, S, W by 30″",
                      "model": "reading = diag(scale_x, scale_y) · R(axes_angle) · (t·ex, t·ey) + zero",
                      "scale_x": 1.025, "scale_y": 0.970, "axes_angle_deg": 1.5,
                      "sigma_scale_x": 0.003, "sigma_scale_y": 0.003, "sigma_axes_angle_deg": 0.1,
                      "nonorthogonality_deg": 0.02, "sigma_nonorthogonality_deg": 0.1,
                      "matrix": _tilt_matrix().tolist(), "n_frames": 64, "n_pairs": 32, "n_sessions": 4,
                      "tilt_span_arcsec": 60.2, "rms_residual_arcsec": 0.09},
        "camera": {"determined": True, "reason": "19000 stars of 64 frames", "model": "polynomial-3+r5",
                   "reference_px": [2047.5, 2047.5], "norm_px": 2896.3, "terms": terms,
                   "coefficients_x_px": [0.0] * 8, "coefficients_y_px": [0.0] * 8,
                   "sigma_coefficients_x_px": [0.01] * 8, "sigma_coefficients_y_px": [0.01] * 8,
                   "shape": [[1.0, 0.0], [0.0, 1.0]], "plate_model": "similarity",
                   "radial_k1_px2": 1.2e-11, "sigma_radial_k1_px2": 1e-13,
                   "principal_x_px": 2060.0, "principal_y_px": 2040.25,
                   "sigma_principal_x_px": 3.0, "sigma_principal_y_px": 3.0,
                   "scale_arcsec_per_px": 3.0939, "sigma_scale_arcsec_per_px": 1e-5, "scale_rms_ppm": 12.0,
                   "n_frames": 64, "n_stars": 19000, "rms_before_arcsec": 0.21, "rms_after_arcsec": 0.20,
                   "max_correction_px": 0.31},
        "encoder": {"determined": True, "reason": "64 frames of 4 sessions",
                    "model": "ROTATANG = turn + offset(session) + a·cos(ROTATANG) + b·sin(ROTATANG)",
                    "direction": 1, "eccentricity_arcsec": 30.0, "eccentricity_phase_deg": 40.0,
                    "sigma_eccentricity_arcsec": 0.4, "sigma_eccentricity_phase_deg": 0.8,
                    "offsets_deg": [23.0001, 23.0002, 23.0001, 23.0003],
                    "rms_residual_before_arcsec": 21.5, "rms_residual_arcsec": 1.0, "n_frames": 64},
        "axis_pixel": {"determined": True, "reason": "32 pairs of 4 sessions",
                       "mean_x_px": 2103.2, "mean_y_px": 1990.7, "scatter_x_px": 0.05, "scatter_y_px": 0.04,
                       "drift_x_px_per_day": 0.01, "drift_y_px_per_day": -0.02,
                       "sigma_drift_x_px_per_day": 0.02, "sigma_drift_y_px_per_day": 0.02,
                       "chi2_p": 0.4, "stable": True, "n_sessions": 4, "n_pairs": 32, "n_frames": 64,
                       "sessions": [{"session": s, "x_px": 2103.2, "y_px": 1990.7, "sigma_x_px": 0.02,
                                     "sigma_y_px": 0.02} for s in range(1, 5)]},
        "reference": None,
        "undetermined": [{"what": "camera.principal point", "why": "the field is too small to separate it"}],
        "diagnostics": {"tilt_pairs": _tilt_pairs(rng), "camera_field": _camera_field(rng),
                        "encoder_frames": _encoder_frames(rng), "axis_pixels": _axis_pixels(rng)},
    }


def make_result(instrument_calibration: dict | None = None) -> dict:
    """The least a result needs (docs/result.md): no frames and no pairs, so every figure of the
    report is the calibration's."""
    res = {"software_version": "0.1.0", "session": "/data/night5", "epoch_utc": "2026-12-22T20:00:00.000",
           "astronomical_latitude_deg": 52.38, "astronomical_longitude_deg": 9.71,
           "sigma_latitude_arcsec": 0.05, "sigma_longitude_arcsec": 0.06}
    if instrument_calibration is not None:
        res["instrument_calibration"] = instrument_calibration
    return res


def _write_json(path: Path, obj) -> Path:
    path.write_text(json.dumps(obj, indent=1), encoding="utf-8")
    return path


def _figures(text: str) -> list[str]:
    import re

    return re.findall(r'<figure data-figure="([^"]+)">', text)


def _pngs(text: str) -> list[bytes]:
    out = []
    for chunk in text.split(PNG_URI)[1:]:
        out.append(base64.b64decode(chunk.split('"', 1)[0]))
    return out


@pytest.fixture(scope="module")
def full_reports(tmp_path_factory):
    """One session report with --instrument and one calibration-only report of the full
    synthetic calibration (drawn once: the figures are the slow part)."""
    d = tmp_path_factory.mktemp("calib")
    ip = _write_json(d / "instrument.json", make_instrument())
    sha = hashlib.sha256(ip.read_bytes()).hexdigest()
    rp = _write_json(d / "result.json", make_result({"file": "instrument.json", "sha256": sha,
                                                     "created_utc": "2026-12-21T19:00:00",
                                                     "applied": ["tiltmeter", "camera", "encoder"],
                                                     "changes": {"tiltmeter": "scales 1.025, 0.970 applied"}}))
    session = write_report(rp, d / "report.html", instrument=ip, png_dir=d / "png")
    calib = write_report(ip, d / "calib.html")
    return {"dir": d, "instrument": ip, "sha": sha, "session": session.read_text(encoding="utf-8"),
            "calib": calib.read_text(encoding="utf-8")}


# ------------------------------------------------------------------------------------------
# the section and its figures
# ------------------------------------------------------------------------------------------

def test_session_report_has_the_calibration_section(full_reports):
    text = full_reports["session"]
    assert '<h2 id="instrument">Instrument calibration</h2>' in text
    assert set(_figures(text)) == CALIB_FIGURES            # the bare result has no figures of its own
    pngs = _pngs(text)
    assert len(pngs) == 4 and all(p[:8] == b"\x89PNG\r\n\x1a\n" and len(p) > 5000 for p in pngs)
    assert {p.stem for p in (full_reports["dir"] / "png").glob("*.png")} == CALIB_FIGURES
    assert "solved with this calibration" in text and full_reports["sha"] in text
    assert "Applied in the solve: tiltmeter, camera, encoder." in text
    assert "tiltmeter: scales 1.025, 0.970 applied" in text
    # the section sits before the tables of the session
    assert text.index('id="instrument"') < text.index('<h2 id="frames">')
    assert "http" not in text.replace("http-equiv", "")     # still self-contained


def test_table_has_the_estimates_with_sigma_and_frames(full_reports):
    text = full_reports["session"]
    for needle in (
        # tiltmeter
        "Tiltmeter: determined, 64 frames, 32 pairs, 4 sessions", "<td>1.0250</td><td>± 0.0030</td>",
        "<td>0.9700</td><td>± 0.0030</td>", "<td>+1.500°</td><td>± 0.100°</td>", "<td>+0.020°</td>",
        # camera
        "Camera model: determined, 64 frames, 19000 stars", "polynomial-3+r5", "similarity",
        "<td>1.200e-11 px⁻²</td><td>± 1.000e-13 px⁻²</td>", "<td>2060.00 px</td><td>± 3.00 px</td>",
        "<td>2040.25 px</td>", "<td>3.09390″/px</td><td>± 0.00001″/px</td>", "<td>0.210″</td>", "<td>0.200″</td>",
        "<td>0.310 px</td>",
        # encoder
        "Rotation encoder: determined, 64 frames", "<td>30.00″</td><td>± 0.40″</td>", "<td>40.00°</td><td>± 0.80°</td>",
        "<td>21.50″</td>", "<td>1.00″</td>",
        # axis pixel
        "Axis pixel: determined, 64 frames, 32 pairs, 4 sessions", "<td>2103.20 px</td>", "<td>1990.70 px</td>",
        "<td>0.050 px</td>", "<td>+0.010 px/day</td><td>± 0.020 px/day</td>", "<td>-0.020 px/day</td>",
        "<td class='l'>stable</td><td>yes</td>",
        # no reference, the undetermined list, the sessions
        "No reference deflection was given", "<b>camera.principal point</b>: the field is too small",
        "tilt-N", "tilt-W",
    ):
        assert needle in text, needle


def test_reference_block_when_present():
    inst = make_instrument()
    inst["reference"] = {"determined": True, "reason": "reference deflection 3.02, -4.11",
                         "xi_arcsec": 3.02, "eta_arcsec": -4.11,
                         "bias_latitude_arcsec": 0.12, "sigma_bias_latitude_arcsec": 0.03,
                         "bias_longitude_arcsec": -0.07, "sigma_bias_longitude_arcsec": 0.04,
                         "clock_offset_s": 0.0021, "sigma_clock_offset_s": 0.0004, "n_frames": 64,
                         "measured_xi_arcsec": 3.14, "measured_eta_arcsec": -4.18, "applied": True,
                         "extra_offset_arcsec": 0.5}
    text = rep._calibration_table_html(inst)
    assert "Reference deflection: determined, 64 frames" in text
    assert "<td>+0.120″</td><td>± 0.030″</td>" in text and "<td>-0.070″</td><td>± 0.040″</td>" in text
    assert "<td>+0.0021 s</td><td>± 0.0004 s</td>" in text
    assert "(given)</td><td>+3.020″</td>" in text and "η measured</td><td>-4.180″</td>" in text
    assert "<td class='l'>extra_offset_arcsec</td><td>0.5</td>" in text  # other numbers by their key
    assert "applied" not in text
    assert "No reference deflection" not in text


def test_calibration_only_report(full_reports):
    text = full_reports["calib"]
    assert "<title>dzc calibration report — DZC-2 / KAF-16803</title>" in text
    assert _figures(text) == ["calib_tiltmeter", "calib_camera", "calib_encoder", "calib_axis_pixel"]
    assert len(_pngs(text)) == 4 and "<h3>" not in text                    # no notes: every figure drawn
    assert '<h2 id="instrument">Instrument calibration</h2>' in text
    assert "Calibration sessions" in text and all(s in text for s in SOURCES)
    assert "2026-12-11T20:00:00.000" in text                               # a session's start
    assert full_reports["sha"] in text
    assert 'id="summary"' not in text and "solved with" not in text       # no result, no comparison


# ------------------------------------------------------------------------------------------
# degraded calibrations: blocks not determined, empty diagnostics
# ------------------------------------------------------------------------------------------

def test_blocks_not_determined_give_notes(tmp_path):
    inst = make_instrument()
    for key in ("tiltmeter", "camera", "encoder", "axis_pixel"):
        inst[key] = {"determined": False, "reason": f"{key}: too few frames", "n_frames": 3}
    inst["diagnostics"] = {"tilt_pairs": [], "camera_field": None, "encoder_frames": [], "axis_pixels": []}
    inst["undetermined"] = []              # the blocks' own state still says what is missing
    out = write_report(_write_json(tmp_path / "instrument.json", inst), tmp_path / "c.html")
    text = out.read_text(encoding="utf-8")
    assert _pngs(text) == []
    for key, title in (("tiltmeter", "Tiltmeter"), ("camera", "Camera model"), ("encoder", "Rotation encoder"),
                       ("axis_pixel", "Axis pixel")):
        assert f"{title}: not determined (not applied), 3 frames" in text
        assert f"Not determined: {key}: too few frames." in text
        assert f"<b>{title}</b> ({key}): not determined, not applied — {key}: too few frames" in text
    assert "<td>1.0250</td>" not in text                              # no estimates of undetermined blocks
    assert "Every quantity of the calibration was determined" not in text


def test_session_labels_name_the_session_folder():
    inst = make_instrument()
    inst["sessions"][0]["source"] = "/data/calib/tilt-N/"
    assert rep._session_label(inst, 1) == "1: tilt-N" and rep._session_label(inst, 2) == "2: tilt-E"
    assert rep._session_label(inst, 9) == "session 9"


def test_undetermined_blocks_with_partial_diagnostics_still_draw(tmp_path):
    inst = make_instrument()
    inst["tiltmeter"] = {"determined": False, "reason": "tilts too small", "scale_x": None}
    for row in inst["diagnostics"]["tilt_pairs"]:
        row["calibrated_x_arcsec"] = row["calibrated_y_arcsec"] = None     # no calibration to apply
    for row in inst["diagnostics"]["encoder_frames"]:
        row["model_arcsec"] = None
    cf = inst["diagnostics"]["camera_field"]
    cf["after_dx_px"] = cf["after_dy_px"] = None
    del inst["diagnostics"]["axis_pixels"][0]["epoch_utc"]
    figs, notes = build_calibration_figures(inst)
    assert {f.name for f in figs} == CALIB_FIGURES and notes == []


@pytest.mark.parametrize("diagnostics", [None, {}, {"tilt_pairs": [], "camera_field": {}, "encoder_frames": [],
                                                    "axis_pixels": []},
                                         {"tilt_pairs": [{"session": 1}], "camera_field": {"x_px": [1.0], "y_px": [1.0],
                                          "before_dx_px": [[None]], "before_dy_px": [[None]]},
                                          "encoder_frames": [{"session": 1, "rotatang_deg": None}],
                                          "axis_pixels": [{"session": 1, "x_px": None, "y_px": None}]},
                                         {"camera_field": {"x_px": [1.0, 2.0], "y_px": [1.0],
                                                           "before_dx_px": [[0.1]], "before_dy_px": [[0.1]]}}])
def test_empty_diagnostics_give_no_figure(tmp_path, diagnostics):
    inst = make_instrument()
    inst["diagnostics"] = diagnostics
    figs, notes = build_calibration_figures(inst)
    assert figs == [] and len(notes) == 4
    assert all("to draw" in text for _, text in notes)
    out = write_report(make_result(), tmp_path / "r.html", instrument=inst)
    text = out.read_text(encoding="utf-8")
    assert _pngs(text) == [] and "Instrument calibration" in text


# ------------------------------------------------------------------------------------------
# was the result solved with this calibration?
# ------------------------------------------------------------------------------------------

def _small_instrument() -> dict:
    inst = make_instrument()
    inst["diagnostics"] = None          # no figures: these tests are about the sentence
    return inst


def test_sha256_same_other_none(tmp_path):
    ip = _write_json(tmp_path / "instrument.json", _small_instrument())
    sha = hashlib.sha256(ip.read_bytes()).hexdigest()
    other = "ab" * 32
    cases = [
        ({"file": "instrument.json", "sha256": sha, "created_utc": "2026-12-21T19:00:00",
          "applied": ["tiltmeter"], "changes": {}}, "solved with this calibration", "ok"),
        ({"file": "old-instrument.json", "sha256": other, "created_utc": "2026-11-01T10:00:00",
          "applied": ["tiltmeter"]}, f"solved with another calibration (sha256 {other}", "warn"),
        (None, "solved without an instrument calibration", "note"),
    ]
    for ic, sentence, cls in cases:
        rp = _write_json(tmp_path / "result.json", make_result(ic))
        text = write_report(rp, tmp_path / "r.html", instrument=ip).read_text(encoding="utf-8")
        assert sentence in text and f"data-calibration-status='{cls}'" in text, sentence
        assert text.count("data-calibration-status=") == 1
    assert "old-instrument.json" in rep._calibration_status(
        make_result(cases[1][0]), rep.build_calibration_section(ip))[1]


def test_sha256_of_a_dictionary_is_not_compared(tmp_path):
    res = make_result({"file": "instrument.json", "sha256": "cd" * 32})
    text = write_report(res, tmp_path / "r.html", instrument=_small_instrument()).read_text(encoding="utf-8")
    assert "given as a dictionary, not a file, so the two are not compared" in text


def test_without_instrument_no_section(tmp_path):
    res = make_result({"file": "instrument.json", "sha256": "cd" * 32})
    text = write_report(res, tmp_path / "r.html").read_text(encoding="utf-8")
    assert 'id="instrument"' not in text
    assert "instrument_calibration.sha256" in text          # the Processing table lists what the solve used


# ------------------------------------------------------------------------------------------
# bad files: one line naming the file, nothing written
# ------------------------------------------------------------------------------------------

BAD_INSTRUMENTS = [
    ("missing", None, "no such instrument file"),
    ("not-json", "{format: dzc", "not valid JSON"),
    ("list", "[1, 2]", "not a dzc instrument calibration (expected a JSON object"),
    ("wrong-format", json.dumps({"format": "dzc-result", "format_version": 1}),
     "not a dzc instrument calibration: format is 'dzc-result', expected 'dzc-instrument'"),
    ("no-format", json.dumps({"astronomical_latitude_deg": 1.0}), "this is a result.json; format is None"),
    ("newer", json.dumps({"format": "dzc-instrument", "format_version": 2}),
     "format_version 2 is newer than this dzc reads (1)"),
    ("bad-version", json.dumps({"format": "dzc-instrument", "format_version": "1"}),
     "format_version is not a version number"),
    ("bad-block", json.dumps({"format": "dzc-instrument", "format_version": 1, "camera": [1]}),
     "'camera' should be an object or null"),
]


def _bad_file(tmp_path: Path, name: str, content: str | None) -> Path:
    p = tmp_path / f"{name}.json"
    if content is not None:
        p.write_text(content, encoding="utf-8")
    return p


@pytest.mark.parametrize("name, content, message", BAD_INSTRUMENTS, ids=[b[0] for b in BAD_INSTRUMENTS])
def test_bad_instrument_files(tmp_path, name, content, message):
    p = _bad_file(tmp_path, name, content)
    with pytest.raises(ReportError) as ei:
        load_instrument(p)
    s = str(ei.value)
    assert isinstance(ei.value, DzcError) and message in s and s.startswith(f"{p}: ") and "\n" not in s
    out = tmp_path / "out" / "r.html"
    with pytest.raises(ReportError, match="^" + str(p).replace("\\", "\\\\")):
        write_report(make_result(), out, instrument=p)
    assert not (tmp_path / "out").exists()                   # nothing written, not even the folder


def test_bad_instrument_folder(tmp_path):
    with pytest.raises(ReportError, match="is a folder, expected an instrument.json written by 'dzc calibrate'"):
        load_instrument(tmp_path)


def test_instrument_given_as_the_result_and_as_instrument(tmp_path):
    ip = _write_json(tmp_path / "instrument.json", _small_instrument())
    with pytest.raises(ReportError, match="is an instrument calibration: its report takes no --instrument"):
        write_report(ip, tmp_path / "r.html", instrument=ip)
    with pytest.raises(ReportError, match="is an instrument calibration .* not a result"):
        load_result(ip)
    assert not (tmp_path / "r.html").exists()


def test_positional_instrument_is_detected_by_content_and_checked(tmp_path):
    inst = _small_instrument()
    p = _write_json(tmp_path / "calibration-of-dec.txt", inst)           # any name
    text = write_report(p, tmp_path / "c.html").read_text(encoding="utf-8")
    assert "dzc calibration report" in text
    newer = copy.deepcopy(inst)
    newer["format_version"] = 3
    p2 = _write_json(tmp_path / "newer.json", newer)
    with pytest.raises(ReportError, match="format_version 3 is newer"):
        write_report(p2, tmp_path / "c2.html")
    assert not (tmp_path / "c2.html").exists()


# ------------------------------------------------------------------------------------------
# the command line
# ------------------------------------------------------------------------------------------

def _no_temporaries(folder: Path) -> bool:
    return not [p for p in folder.rglob("*") if p.name.startswith(".") and p.name.endswith(".tmp")]


@pytest.mark.parametrize("name, content, message", BAD_INSTRUMENTS[:2] + BAD_INSTRUMENTS[3:6],
                         ids=[b[0] for b in BAD_INSTRUMENTS[:2] + BAD_INSTRUMENTS[3:6]])
def test_cli_bad_instrument_exit_2_one_line(tmp_path, capsys, name, content, message):
    from dzc.cli import main

    rp = _write_json(tmp_path / "result.json", make_result())
    bad = _bad_file(tmp_path, name, content)
    out = tmp_path / "r.html"
    rc = main(["report", str(rp), "--instrument", str(bad), "-o", str(out)])
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("dzc: error: "), err
    assert str(bad) in lines[0] and message in lines[0] and "Traceback" not in err
    assert not out.exists() and _no_temporaries(tmp_path)


def test_cli_with_instrument_and_calibration_only(tmp_path, capsys, monkeypatch):
    from dzc.cli import main

    monkeypatch.chdir(tmp_path)
    ip = _write_json(tmp_path / "instrument.json", _small_instrument())
    rp = _write_json(tmp_path / "result.json", make_result())
    assert main(["report", "result.json", "--instrument", "instrument.json"]) == 0
    text = (tmp_path / "report.html").read_text(encoding="utf-8")
    assert "Instrument calibration" in text and "solved without an instrument calibration" in text
    assert main(["report", "instrument.json"]) == 0          # the default name: instrument.html
    assert "dzc calibration report" in (tmp_path / "instrument.html").read_text(encoding="utf-8")
    assert main(["report", "instrument.json", "-o", "calib.html"]) == 0
    assert (tmp_path / "calib.html").exists()
    # the instrument file is an input: never written over
    assert main(["report", "result.json", "--instrument", "instrument.json", "-o", "instrument.json"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[-1].startswith("dzc: error: ") and "inputs" in err[-1]
    assert json.loads(ip.read_text(encoding="utf-8"))["format"] == "dzc-instrument"
    assert rp.exists() and _no_temporaries(tmp_path)
