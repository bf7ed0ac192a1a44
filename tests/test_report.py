"""The HTML report: self-contained, every figure present, PNG export, clear errors."""
from __future__ import annotations

import base64
import json
import math
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from dzc.errors import DzcError
from dzc.report import (ReportError, build_figures, format_dms, load_result, render_html,
                        write_report)
from dzc import report as rep


def make_result(n_frames: int = 16, *, n_stars: int = 60, fill_frame: int | None = 6, tilt: bool = True,
                drop_frame: int | None = None, seed: int = 1) -> dict:
    """A result dict that follows docs/result.md, with realistic numbers (KAF-16803-like)."""
    rng = np.random.default_rng(seed)
    lat0, lon0 = 34.316, 109.121
    rot = [45.0 * i for i in range(8)] + [45.0 * (7 - i) for i in range(8)]
    frames = []
    for i in range(n_frames):
        x = rng.uniform(0, 4096, n_stars)
        y = rng.uniform(0, 4096, n_stars)
        kind = np.where(rng.random(n_stars) < 0.8, "identified", "unidentified").astype(object)
        if fill_frame is not None and i == fill_frame:
            kind[: n_stars // 3] = "filled"
        rx = np.where(kind == "identified", rng.normal(0, 0.2, n_stars), np.nan)
        ry = np.where(kind == "identified", rng.normal(0, 0.2, n_stars), np.nan)
        n_id = int((kind == "identified").sum())
        frames.append({
            "file": f"f{i + 1:02d}.fits", "t_mid_utc": f"2026-03-01T14:{10 + 2 * i:02d}:05.000",
            "rotation_deg": rot[i % 16], "stars_detected": int((kind != "filled").sum()),
            "stars_identified": n_id, "stars_filled": int((kind == "filled").sum()),
            "rms_arcsec": float(np.sqrt(np.nanmean(rx**2 + ry**2))),
            "status": "ok" if i != drop_frame else "dropped: only 2 stars identified",
            "tilt_x_arcsec": (1.0 + 0.5 * math.cos(math.radians(rot[i % 16])) + 0.02 * i) if tilt else None,
            "tilt_y_arcsec": (-0.5 + 0.5 * math.sin(math.radians(rot[i % 16]))) if tilt else None,
            "identification": {"matches": n_id, "false_match_probability": 1e-30, "score": 0.9},
            "plate": {"model": "affine", "scale_arcsec_per_px": 3.094, "rotation_deg": 12.0 + rot[i % 16],
                      "parity": 1},
            "stars": {"x_px": x.tolist(), "y_px": y.tolist(), "catalog_id": list(range(n_stars)),
                      "kind": [str(k) for k in kind],
                      "residual_x_arcsec": [None if np.isnan(v) else float(v) for v in rx],
                      "residual_y_arcsec": [None if np.isnan(v) else float(v) for v in ry]},
        })
    pairs = []
    for k in range(n_frames // 2):
        i, j = (k // 4) * 8 + k % 4, (k // 4) * 8 + k % 4 + 4
        if j >= n_frames:
            break
        pairs.append({
            "frames": [frames[i]["file"], frames[j]["file"]],
            "astronomical_latitude_deg": lat0 + rng.normal(0, 0.15) / 3600,
            "astronomical_longitude_deg": lon0 + rng.normal(0, 0.15) / 3600 / math.cos(math.radians(lat0)),
            "axis_x_px": 2048 + rng.normal(0, 3), "axis_y_px": 2048 + rng.normal(0, 3),
            "tilt_correction_lat_arcsec": 0.3, "tilt_correction_lon_arcsec": -0.2,
            "formal_sigma_latitude_arcsec": 0.02, "formal_sigma_longitude_arcsec": 0.025,
            "epoch_utc": f"2026-03-01T14:{10 + i + j:02d}:05.000",   # mean of the two frames' epochs
            "stars_used": [48, 47], "rms_arcsec": [0.2, 0.21], "used": k != 3,
        })
    return {
        "software_version": "0.1.0", "created_utc": "2026-03-01T15:00:00Z", "session": "/data/night1",
        "pixel_origin": 0, "epoch_utc": "2026-03-01T14:25:00.000",
        "astronomical_latitude_deg": lat0, "astronomical_longitude_deg": lon0,
        "sigma_latitude_arcsec": 0.056, "sigma_longitude_arcsec": 0.061,
        "scatter_sigma_latitude_arcsec": 0.056, "scatter_sigma_longitude_arcsec": 0.061,
        "formal_sigma_latitude_arcsec": 0.01, "formal_sigma_longitude_arcsec": 0.012,
        "geodetic_latitude_deg": 34.3157, "geodetic_longitude_deg": 109.1208, "geodetic_height_m": 400.0,
        "xi_arcsec": 1.08, "eta_arcsec": 0.594,
        "joint": {"astronomical_latitude_deg": lat0 + 0.01 / 3600, "astronomical_longitude_deg": lon0,
                  "sigma_latitude_arcsec": 0.04, "sigma_longitude_arcsec": 0.05, "axis_x_px": 2048.0,
                  "axis_y_px": 2048.0, "minus_pair_mean_latitude_arcsec": 0.01,
                  "minus_pair_mean_longitude_arcsec": 0.0},
        "pairs": pairs, "frames": frames,
        "warnings": ["frame f07.fits: 20 stars filled from f06.fits and f08.fits"],
        "catalog": {"name": "dzc-default (Gaia DR3 G<=10 + Hipparcos-2)", "path": "~/.cache/dzc/cat", "stars": 482000},
        "eop": {"source": "astropy-iers-data", "predicted": False}, "meteo": {"source": "header"},
        "settings": {"plate_model": "affine", "fill": True}, "timing_s": {"total": 12.5},
    }


# the shape of dzc.study.approx_position_study's output
STUDY = {"frame": "f01.fits", "reference_lat_deg": 34.3157, "reference_lon_deg": 109.1208,
         "eq15_max_lat_error_deg": 1.75, "eq15_max_lon_error_deg": 2.1,
         "rows": [{"axis": "lat", "offset_lat_deg": d, "offset_lon_deg": 0.0,
                   "stars_identified": max(0, int(120 - 40 * abs(d))), "identified_ok": abs(d) < 2.5}
                  for d in (-3, -2, -1, -0.5, 0, 0.5, 1, 2, 3)]
         + [{"axis": "lon", "offset_lat_deg": 0.0, "offset_lon_deg": d,
             "stars_identified": max(0, int(120 - 30 * abs(d))), "identified_ok": abs(d) < 2.5}
            for d in (-3, -2, -1, 0, 1, 2, 3)]}


class _Scan(HTMLParser):
    """Collects the things a self-contained page must not have, and the figures."""

    def __init__(self):
        super().__init__()
        self.figures, self.imgs, self.external, self.scripts, self.links = [], [], [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "figure":
            self.figures.append(a.get("data-figure"))
        if tag == "img":
            self.imgs.append(a.get("src", ""))
        if tag == "script":
            self.scripts.append(a)
        if tag == "link":
            self.links.append(a)
        for key in ("src", "href", "data", "poster", "action"):
            v = a.get(key) or ""
            if re.match(r"\s*(https?:)?//", v, re.I) or v.strip().lower().startswith("file:"):
                self.external.append((tag, key, v))


def _scan(text: str) -> _Scan:
    s = _Scan()
    s.feed(text)
    return s


def test_report_self_contained_with_every_figure(tmp_path):
    res = make_result()
    out = tmp_path / "sub" / "report.html"
    write_report(res, out, png_dir=tmp_path / "png", study=STUDY)
    text = out.read_text(encoding="utf-8")
    scan = _scan(text)
    expected = {"pairs", "pairs_time", "stars_per_frame", "star_fields", "residuals", "tilt", "filled", "study"}
    assert set(scan.figures) == expected
    assert len(scan.imgs) == len(expected)
    for src in scan.imgs:
        assert src.startswith("data:image/png;base64,")
        png = base64.b64decode(src.split(",", 1)[1])
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert not scan.external and not scan.scripts and not scan.links
    assert not re.search(r"url\(|@import", text)  # no CSS fetches either
    # PNG export of every figure
    assert {p.stem for p in (tmp_path / "png").glob("*.png")} == expected
    # the summary says the numbers, in both notations
    assert "34.31600000°" in text and format_dms(34.316) in text and "± 0.056″" in text
    assert "+1.080″" in text and "+0.594″" in text
    assert "frame f07.fits: 20 stars filled" in text
    assert "7 of 8 opposite pairs" in text
    # (how fast the report is written is a benchmark's business, not a test's: no wall clock here)


def test_report_without_optional_sections(tmp_path):
    res = make_result(n_frames=8, fill_frame=None, tilt=False, drop_frame=3)
    res["settings"]["fill"] = False
    figs, notes = build_figures(res)
    names = {f.name for f in figs}
    assert names == {"pairs", "pairs_time", "stars_per_frame", "star_fields", "residuals"}
    titles = dict(notes)
    assert "TILTX" in titles["Tilt readings"]
    assert "switched off" in titles["Filled points"]
    html_text = render_html(res, figs, notes)
    assert "dropped: only 2 stars identified" in html_text
    # a result with no frames and no pairs still gives a (summary-only) report
    bare = {k: res[k] for k in ("astronomical_latitude_deg", "astronomical_longitude_deg",
                                "sigma_latitude_arcsec", "sigma_longitude_arcsec")}
    p = write_report(bare, tmp_path / "bare.html")
    assert "No frames listed" in p.read_text(encoding="utf-8")


def test_report_reads_result_json_and_study_file(tmp_path):
    rp = tmp_path / "result.json"
    rp.write_text(json.dumps(make_result(n_frames=4, n_stars=20)), encoding="utf-8")
    sp = tmp_path / "study.json"
    sp.write_text(json.dumps({"offset_deg": [0, 1, 2, 3], "stars_identified": [50, 40, 20, 0]}))
    out = write_report(rp, tmp_path / "r.html", study=sp)
    assert "study" in _scan(out.read_text(encoding="utf-8")).figures


def test_format_dms():
    assert format_dms(34.316) == "+34°18′57.600″"
    assert format_dms(-0.5, decimals=1) == "-0°30′00.0″"
    assert format_dms(109.99999999) == "+110°00′00.000″"  # rounding carries into minutes and degrees


@pytest.mark.parametrize("content, message", [
    (None, "no such result file"),
    ("{not json", "not valid JSON"),
    ("[1, 2]", "expected a JSON object"),
    ('{"astronomical_latitude_deg": 1}', "missing astronomical_longitude_deg"),
    ('{"astronomical_latitude_deg": "x", "astronomical_longitude_deg": 1, "sigma_latitude_arcsec": 1,'
     ' "sigma_longitude_arcsec": 1}', "astronomical_latitude_deg is not a number"),
])
def test_bad_result_files(tmp_path, content, message):
    p = tmp_path / "result.json"
    if content is not None:
        p.write_text(content)
    with pytest.raises(ReportError) as ei:
        load_result(p)
    assert isinstance(ei.value, DzcError)
    from dzc import errors

    assert ReportError is errors.ReportError  # its home is dzc.errors; dzc.report imports it
    s = str(ei.value)
    assert message in s and str(p) in s and "\n" not in s


def test_bad_study_file_and_unwritable_output(tmp_path):
    res = make_result(n_frames=2, n_stars=10)
    with pytest.raises(ReportError, match="no such study file"):
        write_report(res, tmp_path / "r.html", study=tmp_path / "missing.json")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ReportError, match="cannot write the report"):
        write_report(res, blocker / "r.html")


def test_cli_report(tmp_path, capsys):
    from dzc.cli import main

    rp = tmp_path / "result.json"
    rp.write_text(json.dumps(make_result(n_frames=8, n_stars=20)), encoding="utf-8")
    assert main(["report", str(rp), "--png-dir", str(tmp_path / "png")]) == 0
    assert (tmp_path / "report.html").exists()  # default: next to the result
    assert (tmp_path / "png" / "pairs.png").exists()
    assert main(["report", str(tmp_path / "nope.json")]) == 2
    err = capsys.readouterr().err
    assert "dzc: error:" in err and "nope.json: no such result file" in err


# ------------------------------------------------------------------------------------------
# residuals in sensor axes (issue 14, part 6, item 1)
# ------------------------------------------------------------------------------------------

def _plate_matrix(rotation_deg: float, parity: int) -> np.ndarray:
    """A unit-scale similarity ∂(east, north)/∂(x, y) with the given plate rotation and parity,
    built with dzc.plate's own model and checked with its own orientation functions."""
    from dzc.plate import _linear_matrix, linear_parity, linear_rotation_deg

    flip = -parity                                  # det A = flip·(p² + q²); parity = −sign(det A)
    th = math.radians(rotation_deg)
    A = _linear_matrix("similarity", np.array([math.cos(th) * flip, -math.sin(th) * flip]), flip)
    assert linear_parity(A) == parity
    assert (linear_rotation_deg(A) - rotation_deg + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-9)
    return A


@pytest.mark.parametrize("rot, parity, east, north, sensor", [
    (90.0, 1, 1.0, 0.0, (0.0, 1.0)),     # +y points east at rotation 90°
    (90.0, -1, 1.0, 0.0, (0.0, 1.0)),
    (90.0, 1, 0.0, 1.0, (1.0, 0.0)),     # +x is north for parity +1 ...
    (90.0, -1, 0.0, 1.0, (-1.0, 0.0)),   # ... and south when mirrored
    (0.0, 1, 1.0, 0.0, (-1.0, 0.0)),     # +y north: east is to the left (sky seen looking up)
    (0.0, -1, 1.0, 0.0, (1.0, 0.0)),
    (180.0, 1, 0.0, 1.0, (0.0, -1.0)),
])
def test_sky_to_sensor_signs(rot, parity, east, north, sensor):
    sx, sy = rep._sky_to_sensor_arcsec(east, north, rot, parity)
    assert (float(sx), float(sy)) == pytest.approx(sensor, abs=1e-12)


def test_sky_to_sensor_inverts_the_plate_matrix():
    """Any rotation and parity: a sensor-axis vector taken to the sky by the plate's linear part
    (dzc.plate conventions) comes back unchanged."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        rot, parity = float(rng.uniform(0, 360)), int(rng.choice([-1, 1]))
        v = rng.normal(size=2)
        east, north = _plate_matrix(rot, parity) @ v
        assert np.allclose(rep._sky_to_sensor_arcsec(east, north, rot, parity), v, atol=1e-12)


def _sensor_fixed_result(sensor_vec_arcsec=(0.4, -0.3), parity: int = -1) -> dict:
    """make_result() whose identified stars all carry the same residual in sensor axes; stored as
    sky (east, north) components, i.e. turned by each frame's own plate rotation."""
    res = make_result(n_frames=16, n_stars=300, fill_frame=None)
    v = np.asarray(sensor_vec_arcsec, float)
    for f in res["frames"]:
        f["plate"]["parity"] = parity
        east, north = _plate_matrix(f["plate"]["rotation_deg"], parity) @ v
        st = f["stars"]
        st["residual_x_arcsec"] = [None if k != "identified" else float(east) for k in st["kind"]]
        st["residual_y_arcsec"] = [None if k != "identified" else float(north) for k in st["kind"]]
    return res


def test_residual_cells_recover_a_sensor_fixed_pattern():
    res = _sensor_fixed_result((0.4, -0.3))
    d = rep._residual_data(res, rep._frames(res))
    cx, cy, mx, my, cnt = d.cells
    assert cx.size >= 60 and d.n_frames_turned == 16 and d.n_frames_unturned == 0
    # the middle panel's cell means are the sensor-fixed vector in every cell ...
    assert np.allclose(mx, 0.4, atol=1e-9) and np.allclose(my, -0.3, atol=1e-9)
    # ... where the sky components (what the panel drew before) average it away over the turns
    k = ~d.outlier
    sky = rep._cell_means(d.x_px[k], d.y_px[k], d.east_arcsec[k], d.north_arcsec[k], d.width_px, d.height_px)
    assert np.sqrt(np.average(sky[2] ** 2 + sky[3] ** 2, weights=sky[4])) < 0.2
    # the per-star arrows are in sensor axes too
    assert np.allclose(d.sensor_x_arcsec, 0.4) and np.allclose(d.sensor_y_arcsec, -0.3)


def test_residual_frames_without_plate_orientation_are_left_out():
    res = _sensor_fixed_result((0.4, -0.3), parity=1)
    del res["frames"][2]["plate"]
    d = rep._residual_data(res, rep._frames(res))
    assert d.n_frames_turned == 15 and d.n_frames_unturned == 1
    assert np.isnan(d.sensor_x_arcsec).sum() > 0
    assert np.allclose(d.cells[2], 0.4) and np.allclose(d.cells[3], -0.3)
    assert "residuals" in {f.name for f in build_figures(res)[0]}


@pytest.mark.slow
def test_residual_cells_show_a_simulated_sensor_distortion(tmp_path):
    """End to end: a radial distortion of the simulator's optics (fixed to the sensor), solved with
    an affine plate; the sensor-axis cell means must match the distortion minus its affine part."""
    from dzc.simulate import SimConfig, simulate_session
    from dzc.solve import solve_session

    truth = simulate_session(tmp_path / "s", SimConfig.preset("small", seed=4, parity=-1, noise_free=True,
                                                             distortion_corner_px=2.0))
    res = solve_session(tmp_path / "s", workers=1, defects="off", plate_model="affine").to_dict()
    frames = rep._frames(res)
    cfg, k1 = truth["config"], truth["derived"]["k1"]
    scale = truth["derived"]["pixel_scale_x_arcsec"]
    f_px = cfg["focal_length_mm"] * 1e3 / cfg["pixel_size_x_um"]
    pp = ((cfg["nx"] - 1) / 2 + cfg["principal_offset_x_px"], (cfg["ny"] - 1) / 2 + cfg["principal_offset_y_px"])
    ex, ey = [], []
    for f in frames:   # expected: x' = x·(1 + k1·r²) about the principal point, less its affine part
        s = rep._stars(f)
        m = np.isfinite(s["east_arcsec"]) & (s["kind"] == "identified")
        x, y = s["x"][m], s["y"][m]
        used = np.asarray(f["stars"]["used"], bool)[: s["x"].size][m]
        X, Y = (x - pp[0]) / f_px, (y - pp[1]) / f_px
        dx, dy = f_px * X * k1 * (X * X + Y * Y), f_px * Y * k1 * (X * X + Y * Y)
        M = np.c_[np.ones_like(x), x, y]
        ex.append((dx - M @ np.linalg.lstsq(M[used], dx[used], rcond=None)[0]) * scale)
        ey.append((dy - M @ np.linalg.lstsq(M[used], dy[used], rcond=None)[0]) * scale)
    ex, ey = np.concatenate(ex), np.concatenate(ey)
    d = rep._residual_data(res, frames)
    k = ~d.outlier
    want = rep._cell_means(d.x_px[k], d.y_px[k], ex[k], ey[k], d.width_px, d.height_px)
    signal = float(np.sqrt(np.mean(want[2] ** 2 + want[3] ** 2)))
    assert signal > 1.5   # a 2 px corner distortion at 12.4″/px
    miss = float(np.sqrt(np.mean((d.cells[2] - want[2]) ** 2 + (d.cells[3] - want[3]) ** 2)))
    assert miss < 0.2 * signal, (miss, signal)
    sky = rep._cell_means(d.x_px[k], d.y_px[k], d.east_arcsec[k], d.north_arcsec[k], d.width_px, d.height_px)
    assert float(np.sqrt(np.mean((sky[2] - want[2]) ** 2 + (sky[3] - want[3]) ** 2))) > 0.7 * signal
    # the real result also has pair epochs and a joint adjustment: both reach the report
    out = write_report(res, tmp_path / "r.html")
    text = out.read_text(encoding="utf-8")
    assert "pairs_time" in _scan(text).figures and "Joint adjustment of all frames: Φ" in text


# ------------------------------------------------------------------------------------------
# residual sign and labels (item 2)
# ------------------------------------------------------------------------------------------

def test_stored_residuals_are_model_minus_catalogue():
    """What dzc.plate stores: model(measured pixel) − catalogue, along (east, north).  A star measured
    5 px further along +x than the others imply gets a residual along the sky direction of +x."""
    from dzc.geometry import ARCSEC_PER_RAD, gnomonic_inverse, radec_to_dir, tangent_basis
    from dzc.plate import fit_plate

    centre = radec_to_dir(30.0, 40.0)
    c, _, _ = tangent_basis(centre)
    A = _plate_matrix(23.0, 1) * (12.0 / ARCSEC_PER_RAD)
    g = np.arange(-400.0, 401.0, 100.0)
    xy = np.array([(x, y) for x in g for y in g])
    dirs = gnomonic_inverse(xy @ A.T, c)
    xy_meas = xy.copy()
    xy_meas[0, 0] += 5.0
    plate = fit_plate(xy_meas, dirs, model="similarity", center_px=(0.0, 0.0), robust=None)
    expected = A @ np.array([5.0, 0.0]) * ARCSEC_PER_RAD        # sky direction of the +5 px step
    r = plate.residuals_arcsec[0]
    assert r @ expected / (expected @ expected) > 0.8        # same sign: model − catalogue
    # and the report turns it back into +x in sensor axes
    sx, sy = rep._sky_to_sensor_arcsec(r[0], r[1], plate.rotation_deg, plate.parity)
    assert sx > 0.8 * 60.0 and abs(sy) < 0.2 * 60.0


def test_residual_labels_name_sky_and_sensor_components():
    res = make_result(n_frames=4, n_stars=40)
    fig = rep._residuals_figure(rep._residual_data(res, rep._frames(res)))
    ax_all, ax_cells, ax_hist = fig.axes[:3]
    legend = [t.get_text() for t in ax_hist.get_legend().get_texts()]
    assert legend[0].startswith("east") and legend[1].startswith("north")
    assert "plate model − catalogue" in ax_hist.get_xlabel()
    for ax in (ax_all, ax_cells):
        assert "sensor x" in ax.get_xlabel() and "sensor y" in ax.get_ylabel()
        assert "sensor axes" in ax.get_title()
    texts = [t.get_text() for a in fig.axes for t in a.texts] + legend + [a.get_title() for a in fig.axes]
    assert not any("along x" in t or "along y" in t or "observed − model" in t for t in texts)
    cap = rep._RESIDUALS_CAPTION
    assert "plate model − catalogue" in cap and "observed − model" not in cap
    assert "sensor axes" in cap and "plate rotation" in cap


def test_docs_say_the_same_residual_sign():
    docs = Path(__file__).resolve().parents[1] / "docs"
    for name in ("report.md", "result.md"):
        text = (docs / name).read_text(encoding="utf-8")
        assert "observed − model" not in text and "plate model − catalogue" in text, name


# ------------------------------------------------------------------------------------------
# summary, processing table, angles, pairs over time (items 3–6)
# ------------------------------------------------------------------------------------------

def test_summary_shows_the_joint_adjustment():
    res = make_result(n_frames=8, n_stars=10)
    text = rep._summary_html(res)
    assert "mean of the pairs" in text
    assert "Joint adjustment of all frames: Φ" in text and "Joint adjustment of all frames: Λ" in text
    assert "34.31600278°" in text and format_dms(34.316 + 0.01 / 3600) in text      # joint Φ
    assert "109.12100000°" in text                                                    # joint Λ
    assert "± 0.040″" in text and "± 0.050″" in text and "joint − pair mean +0.010″" in text
    for joint in (None, {}, {"astronomical_latitude_deg": 0, "astronomical_longitude_deg": 0}):
        res["joint"] = joint
        assert "Joint adjustment" not in rep._summary_html(res)


def test_processing_is_a_readable_table():
    res = make_result(n_frames=2, n_stars=10)
    res["settings"] = {"plate_model": "affine", "fill": True, "catalog": None,
                       "nested": {"a": {"b": 1.5}}, "angles": list(range(20)),
                       "note": "<script>alert(1)</script> & more"}
    res["defects"] = {"source": "session", "pixels_xy": [[1, 2], [3, 4]]}
    text = rep._settings_html(res)
    rows = re.findall(r"<tr><th class='l'><code>(.*?)</code></th><td class='l'>(.*?)</td></tr>", text)
    table = dict(rows)
    assert table["settings.plate_model"] == "affine" and table["settings.fill"] == "yes"
    assert table["settings.catalog"] == "—"
    assert table["settings.nested.a.b"] == "1.5"
    assert table["settings.angles"] == "0, 1, 2, 3, 4, … (20 in all)"
    assert table["defects.pixels_xy"] == "[1, 2], [3, 4]"
    assert table["eop.source"] == "astropy-iers-data" and table["timing_s.total"] == "12.5"
    assert "&lt;script&gt;" in table["settings.note"] and "&amp; more" in table["settings.note"]
    assert "<script>" not in text and "{" not in text       # no raw JSON
    assert len(rows) == text.count("<tr>") - 1              # every row has two cells (plus the header)


@pytest.mark.parametrize("value, decimals, text", [
    (359.999, 2, "0.00"), (-0.001, 2, "0.00"), (180, 2, "180.00"), (360.0, 2, "0.00"),
    (359.994, 2, "359.99"), (-90.0, 2, "270.00"), (719.9996, 3, "0.000"), (359.6, 0, "0"),
    (float("nan"), 2, "—"),
])
def test_wrap_deg_for_display(value, decimals, text):
    assert rep._wrap_deg_for_display(value, decimals) == text


def test_frames_table_and_labels_wrap_rotation():
    res = make_result(n_frames=2, n_stars=10)
    res["frames"][0]["rotation_deg"] = 359.999
    res["frames"][1]["rotation_deg"] = -0.001
    table = rep._frames_table(res)
    assert "360.00°" not in table and "-0.00°" not in table and table.count("<td>0.00°</td>") == 2
    assert rep._rot_label(359.999) == "0°" and rep._rot_label(179.6) == "180°"


def test_pairs_over_time():
    res = make_result()
    s = rep._pair_series(res)
    pairs = res["pairs"]
    assert s.since_first_frame and s.t_min.size == len(pairs)
    # make_result: pair (i, j) has its epoch i + j minutes after the first frame (14:10:05)
    want_t = [int(p["frames"][0][1:3]) - 1 + int(p["frames"][1][1:3]) - 1 for p in pairs]
    assert np.allclose(s.t_min, want_t)
    lat0 = res["astronomical_latitude_deg"]
    assert np.allclose(s.north_arcsec, [(p["astronomical_latitude_deg"] - lat0) * 3600 for p in pairs])
    assert np.allclose(s.sigma_north_arcsec, 0.02) and np.allclose(s.sigma_east_arcsec, 0.025)
    assert list(s.used) == [p["used"] for p in pairs]
    figs, _ = build_figures(res)
    f = next(f for f in figs if f.name == "pairs_time")
    assert f.png[:8] == b"\x89PNG\r\n\x1a\n" and "epoch_utc" in f.caption and "±1σ" in f.caption


def test_pairs_over_time_skipped_without_epochs():
    res = make_result(n_frames=8, n_stars=10)
    for p in res["pairs"]:
        del p["epoch_utc"]                 # results of older dzc versions
    figs, notes = build_figures(res)
    assert "pairs_time" not in {f.name for f in figs}
    assert "epoch_utc" in dict(notes)["Per-pair solutions over time"]
    assert rep._pair_series(res) is None
    res["pairs"][0]["epoch_utc"] = "not a time"
    assert rep._pair_series(res) is None


def test_tilt_is_drawn_per_frame_against_time():
    """The tilt figure (kept as it was) plots each frame's TILTX/TILTY at its mid-exposure time."""
    res = make_result(n_frames=8, n_stars=10)
    t = rep._parse_times_min(rep._frames(res))
    assert np.allclose(t, 2.0 * np.arange(8))          # 14:10:05, 14:12:05, … (UTC, no local zone)
    assert "tilt" in {f.name for f in build_figures(res)[0]}
