"""Real-camera defects (issue 12): hot pixels at a fixed level or saturated, warm clusters, hot
columns, trails, bleeding stars never become stars; the session's own defect map; the
independent metsahovi sessions with and without defects give the same answer."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.special import erf

from dzc.defects import DefectMap, build_defect_map, frame_outliers, instrument_key, load_cached
from dzc.extract import FLAG_SATURATED, extract
from sphere import err_arcsec

SIG = 2.4 / 2.3548
SHARED = Path(__file__).resolve().parents[2] / "shared" / "independent-sessions"


def add_star(img, x, y, flux, sigma=SIG):
    H, W = img.shape
    k = 1.0 / (math.sqrt(2.0) * sigma)
    xi, yi = np.arange(W), np.arange(H)
    ex = 0.5 * (erf((xi + 0.5 - x) * k) - erf((xi - 0.5 - x) * k))
    ey = 0.5 * (erf((yi + 0.5 - y) * k) - erf((yi - 0.5 - y) * k))
    img += flux * np.outer(ey, ex)


def sky_frame(stars, shape=(400, 400), sky=1500.0, rn=12.0, seed=0, full_well=None):
    """Photon + read noise frame (gain 1, bias 1000) of Gaussian stars; charge above
    ``full_well`` bleeds up and down its column (no anti-blooming)."""
    rng = np.random.default_rng(seed)
    e = np.full(shape, sky)
    for x, y, f in stars:
        add_star(e, x, y, f)
    e = rng.poisson(e).astype(float)
    if full_well is not None:   # the excess fills the column's pixels outward from the peak
        for x in np.flatnonzero((e > full_well).any(axis=0)):
            col = e[:, x]
            p = int(np.argmax(col))
            excess = float(np.sum(np.maximum(col - full_well, 0.0)))
            np.minimum(col, full_well, out=col)
            for d in range(1, shape[0]):
                for y in (p + d, p - d):
                    if excess > 0 and 0 <= y < shape[0]:
                        add = min(excess, full_well - col[y])
                        col[y] += add
                        excess -= add
                if excess <= 0:
                    break
    return e + 1000.0 + rng.normal(0, rn, shape)


def random_stars(rng, n, shape, lo=3e3, hi=3e5, margin=12):
    pts = []
    while len(pts) < n:
        x, y = rng.uniform(margin, shape[1] - margin), rng.uniform(margin, shape[0] - margin)
        if all(math.hypot(x - a, y - b) > 14 for a, b, _ in pts):
            pts.append((x, y, float(np.exp(rng.uniform(math.log(lo), math.log(hi))))))
    return pts


def matched(stars, truth, tol=0.5):
    d = np.array([[math.hypot(s["x_px"] - x, s["y_px"] - y) for x, y, _ in truth] for s in stars]).reshape(len(stars), len(truth))
    return d.min(axis=1) <= tol if len(truth) else np.zeros(len(stars), bool)


def hostile(img, rng, n_hot=300, hot_level=52000.0, n_sat=60, n_cosmic=20):
    """Hot pixels at a fixed level below the ceiling, saturated hot pixels and 2x2 clusters at
    the ceiling, 2-pixel cosmic hits and a hot column."""
    H, W = img.shape
    hy, hx = rng.integers(0, H, n_hot), rng.integers(0, W, n_hot)
    img[hy, hx] = hot_level
    sy, sx = rng.integers(1, H - 1, n_sat), rng.integers(1, W - 1, n_sat)
    img[sy, sx] = 65535
    for y, x in zip(sy[: n_sat // 3], sx[: n_sat // 3]):
        img[y:y + 2, x:x + 2] = 65535
    cy, cx = rng.integers(0, H - 1, n_cosmic), rng.integers(0, W, n_cosmic)
    img[cy, cx] += 20000
    img[cy + 1, cx] += 20000
    img[:, W // 3] += 300.0
    return img


def test_hot_pixels_never_set_the_saturation_level_nor_become_stars():
    rng = np.random.default_rng(3)
    truth = random_stars(rng, 40, (400, 400))
    clean = sky_frame(truth, seed=1)
    img = hostile(clean.copy(), rng)
    s, info = extract(np.clip(np.round(img), 0, 65535).astype(np.uint16), return_info=True)
    assert info.saturation_adu == 65535.0            # not 52000 (the hot pixels' clip level)
    ok = matched(s, truth)
    bright = s[: 30]
    assert ok[: 30].all(), bright[~ok[:30]]             # every bright detection is a real star
    assert ok.mean() > 0.97
    found = sum(1 for x, y, f in truth if np.min(np.hypot(s["x_px"] - x, s["y_px"] - y)) < 0.5)
    assert found >= len(truth) - 3                      # a star under the hot column may be lost


def test_bleeding_star_is_one_saturated_star_and_sets_the_level():
    truth = [(200.3, 180.6, 2.0e6), (90.2, 80.7, 3e4), (300.5, 310.2, 6e4), (120.0, 300.4, 2e4)]
    img = sky_frame(truth, seed=2, full_well=20000.0)
    s, info = extract(np.round(img).astype(np.uint16), return_info=True)
    assert 19000 < info.saturation_adu < 21000         # the full well (+ bias), from the plateau
    near = np.hypot(s["x_px"] - 200.3, s["y_px"] - 180.6) < 25
    assert near.sum() == 1                              # one star, not one per bleed segment
    b = s[near][0]
    assert b["flags"] & FLAG_SATURATED
    assert abs(b["x_px"] - 200.3) < 0.5 and abs(b["y_px"] - 180.6) < 1.5
    assert s.size == 4 and matched(s[~near], truth[1:]).all()


def test_trail_is_masked_and_stars_off_it_kept():
    rng = np.random.default_rng(8)
    truth = random_stars(rng, 30, (400, 400), lo=5e3)
    e = np.zeros((400, 400))
    # a trail from (0, 60) to (399, 330): a PSF-wide line, 2500 e/px
    xs = np.linspace(-20, 420, 4000)
    ys = 60 + (xs - 0) * (270 / 399)
    yy, xx = np.mgrid[0:400, 0:400]
    d = np.abs((xx - 0) * 270 / 399 - (yy - 60)) / math.hypot(1, 270 / 399)
    e += 2500.0 * np.exp(-0.5 * (d / SIG) ** 2) / (math.sqrt(2 * math.pi) * SIG)
    img = sky_frame(truth, seed=4) + e
    s, info = extract(np.round(img).astype(np.uint16), return_info=True)
    assert len(info.lines) == 1
    x0, y0, dx, dy, hw = info.lines[0]
    assert abs(abs(dy / dx) - 270 / 399) < 0.02
    on_trail = np.abs((s["x_px"] - 0) * 270 / 399 - (s["y_px"] - 60)) / math.hypot(1, 270 / 399) < 6
    assert not on_trail.any()
    assert matched(s, truth).all()
    off = [t for t in truth if abs((t[0]) * 270 / 399 - (t[1] - 60)) / math.hypot(1, 270 / 399) > 10]
    found = sum(1 for x, y, f in off if np.min(np.hypot(s["x_px"] - x, s["y_px"] - y)) < 0.5)
    assert found == len(off)


def _session_frames(n=8, shape=(300, 300), seed=5):
    """Frames whose stars move (as the sky turns), with fixed hot pixels, a cold pixel and a hot column."""
    rng = np.random.default_rng(seed)
    hot = (rng.integers(0, shape[0], 50), rng.integers(0, shape[1], 50))
    frames, truths = [], []
    for k in range(n):
        truth = random_stars(np.random.default_rng(100 + k), 25, shape)
        img = sky_frame(truth, shape=shape, seed=200 + k)
        img[hot] += 3000.0
        img[10, 20] = 0.0
        img[:, 111] += 150.0
        frames.append(np.round(img).astype(np.uint16))
        truths.append(truth)
    return frames, truths, hot


def test_defect_map_finds_fixed_defects_not_stars():
    frames, truths, hot = _session_frames()
    dm = build_defect_map([frame_outliers(f) for f in frames], instrument="test")
    m = dm.mask()
    assert m[hot].all()                       # every hot pixel
    assert m[10, 20] and dm.pixel_kind[(dm.pixels_y == 10) & (dm.pixels_x == 20)][0] == -1
    assert dm.columns.tolist() == [111] and abs(dm.column_offset_adu[0] - 150) < 10
    # no star centre of any frame is masked; the column's own pixels are levelled, not masked
    assert m.sum() <= 51 + 5
    for truth in truths:
        assert not any(m[int(round(y)), int(round(x))] for x, y, _ in truth)
    # applied: NaN at the defects, the column levelled
    a = dm.apply(frames[0])
    assert np.isnan(a[hot]).all()
    assert abs(np.nanmedian(a[:, 111]) - np.nanmedian(a[:, 112])) < 10
    with pytest.raises(Exception, match="differs from the defect map"):
        dm.apply(frames[0][:-1])


@pytest.mark.parametrize("seed", range(6))
def test_background_grid_after_the_map_equals_a_full_measurement(seed):
    """dzc.solve reuses the defect pass's background grid after applying the map, measuring again
    only DefectMap.changed_cells: the grid, and so the extraction, must be those of measuring all
    (pixels, hot columns and rows, a user's mask, frames not a multiple of the cell)."""
    from dzc.extract import background_cells, prepare_frame

    rng = np.random.default_rng(seed)
    H, W = (520, 460) if seed % 2 else (512, 512)
    yy, xx = np.mgrid[:H, :W]
    img = rng.poisson(800.0, (H, W)).astype(np.float64)
    for y0, x0 in rng.uniform(10, min(H, W) - 10, (30, 2)):
        img += 20000.0 * np.exp(-((yy - y0) ** 2 + (xx - x0) ** 2) / (2 * 1.4**2))
    raw = np.clip(img, 0, 65535).astype(np.uint16)
    n = int(rng.integers(5, 60))
    px, py = rng.integers(0, W, n), rng.integers(0, H, n)
    raw[py, px] = rng.integers(5000, 65535, n).astype(np.uint16)
    cols, rows = rng.choice(W, int(rng.integers(0, 3)), replace=False), rng.choice(H, int(rng.integers(0, 2)), replace=False)
    dm = DefectMap((H, W), px.astype(np.int64), py.astype(np.int64), np.ones(n, np.int8), np.sort(cols).astype(np.int64),
                   rng.normal(0, 40, cols.size), np.sort(rows).astype(np.int64), rng.normal(0, 40, rows.size), 8)
    if seed % 3 == 0:
        mask = np.zeros((H, W), bool)
        mask[rng.integers(0, H, 30), rng.integers(0, W, 30)] = True
        dm = dm.with_mask(mask)
    before = background_cells(prepare_frame(raw))
    after = dm.apply(raw)
    full = background_cells(prepare_frame(after))
    changed = dm.changed_cells(before.raw.cell, before.raw.step)
    assert changed.any() and not changed.all()
    patched = background_cells(prepare_frame(after), before=before.raw, changed=changed)
    for name in ("level", "rms"):
        assert np.array_equal(getattr(patched, name), getattr(full, name), equal_nan=True), name
    assert np.array_equal(patched.raw.nvalid, full.raw.nvalid)
    assert (patched.noise, patched.sky) == (full.noise, full.sky)
    a, b = extract(after), extract(after, background=patched)
    assert a.size and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a.dtype.names)


def test_extract_refuses_a_background_grid_of_another_frame():
    from dzc.errors import FrameError
    from dzc.extract import background_cells

    g = background_cells(np.full((128, 128), 100.0, np.float32))
    with pytest.raises(FrameError, match="does not fit"):
        extract(np.full((200, 128), 100.0, np.float32), background=g)


def test_defect_map_needs_frames_and_one_shape():
    frames, _, _ = _session_frames(n=5)
    outs = [frame_outliers(f) for f in frames]
    with pytest.raises(Exception, match="at least 5 frames"):
        build_defect_map(outs[:4])
    outs[1].shape = (1, 1)
    with pytest.raises(Exception, match="one sensor shape"):
        build_defect_map(outs)


def test_defect_map_cache_roundtrip(tmp_path, monkeypatch):
    monkeypatch.delenv("DZC_DEFECTS_DIR", raising=False)
    monkeypatch.setenv("DZC_CACHE_DIR", str(tmp_path))
    frames, _, hot = _session_frames(n=6)
    dm = build_defect_map([frame_outliers(f) for f in frames], instrument="cam-A_300x300")
    assert dm.save_cache() is not None
    back = load_cached("cam-A_300x300", (300, 300))
    assert back is not None and back.source == "cache" and back.digest() == dm.digest()
    assert load_cached("cam-A_300x300", (200, 300)) is None      # another sensor size
    assert load_cached("cam-B", (300, 300)) is None
    next(tmp_path.glob("defects/*.json")).write_text("{not json")
    assert load_cached("cam-A_300x300", (300, 300)) is None      # a broken cache is ignored
    assert DefectMap.empty((3, 4)).summary()["n_pixels"] == 0


@pytest.mark.slow
@pytest.mark.skipif(not SHARED.is_dir(), reason="shared/independent-sessions is not beside the clone")
def test_independent_session_with_defects_matches_its_clean_twin():
    """The independent renderer's Metsähovi session with 1,200 hot pixels at 52,000 ADU, 2 hot
    columns, 2 trails and bleeding stars gives the answer of its clean twin within 0.01"."""
    from dzc.solve import solve_session

    truth = json.loads((SHARED / "metsahovi-clean" / "truth.json").read_text())
    out = {}
    for name in ("metsahovi-clean", "metsahovi-defects"):
        r = solve_session(SHARED / name, defects="session").to_dict()   # (no instrument cache written)
        out[name] = r
        assert len(r["pairs"]) == 8 and r["pairs_used"] >= 7, r["warnings"]
        e_lat, e_lon = err_arcsec(r, truth)
        assert abs(e_lat) < 3 * r["sigma_latitude_arcsec"] and abs(e_lon) < 3 * r["sigma_longitude_arcsec"]
    c, d = out["metsahovi-clean"], out["metsahovi-defects"]
    assert abs(c["astronomical_latitude_deg"] - d["astronomical_latitude_deg"]) * 3600 < 0.01
    assert abs(c["astronomical_longitude_deg"] - d["astronomical_longitude_deg"]) * 3600 * math.cos(
        math.radians(truth["astronomical_latitude_deg"])) < 0.01
    assert d["defects"]["source"] == "session" and d["defects"]["n_pixels"] >= 1150
    assert sorted(c["x"] for c in d["defects"]["columns"]) == [200, 733]
    trails = {f["file"]: f["extraction"]["masked_lines"] for f in d["frames"]}
    assert any(abs(abs(ln["dy"] / ln["dx"]) - 800 / 1023) < 0.05 for ln in trails["frame_05.fits"] if ln["dx"])
    assert c["defects"]["n_pixels"] < 20 and not c["defects"]["columns"]


# ---------------------------------------------------------------------------- sessions
@pytest.fixture(scope="module")
def harsh_twins(tmp_path_factory):
    """One small-preset session rendered with the harsh defect preset and its optical twin (no
    detector defect; the same vignetting, glow and bias offsets, so the same noise)."""
    from dzc.simulate import SimConfig, simulate_session

    base = dict(seed=21, lat_deg=47.4, lon_deg=8.5)
    cfg = SimConfig.preset("small", defects="harsh", **base)
    optics = {k: cfg.defect_params()[k] for k in ("defect_vignetting", "defect_glow_e_per_s", "defect_bias_jitter_adu")}
    d1, d0 = tmp_path_factory.mktemp("harsh"), tmp_path_factory.mktemp("optics")
    truth = simulate_session(d1, cfg)
    simulate_session(d0, SimConfig.preset("small", **base, **optics))
    return d1, d0, truth


@pytest.mark.slow
def test_harsh_session_every_frame_identified_no_artefact_matched(harsh_twins):
    from dzc.solve import solve_session

    d1, d0, truth = harsh_twins
    sr = solve_session(d1, defects="session", plate_model="affine+radial")
    r = sr.to_dict()
    assert all(f["status"] == "ok" for f in r["frames"]), [f["status"] for f in r["frames"]]
    assert r["defects"]["n_hot_pixels"] >= 1500 and len(r["defects"]["columns"]) >= 3
    # an identified detection more than 1 px from its catalogue star's true place (a star hit by a
    # cosmic-ray track, a bleed's uneven centre) is rare, and the plate solution either rejects it
    # or it carries a sigma that covers the offset (a bleeding star's centre: 0.25 px x sqrt(area))
    n = off = 0
    for w, fp, tf in zip(sr.works, sr.plates, truth["frames"]):
        ts = tf["stars"]
        true = {c: (x, y) for c, x, y in zip(ts["catalog_id"], ts["x_px"], ts["y_px"]) if c is not None}
        for j, (i, cid) in enumerate(zip(w.img_idx, w.cat["catalog_id"])):
            s = w.stars[i]
            d = math.hypot(s["x_px"] - true[int(cid)][0], s["y_px"] - true[int(cid)][1])
            n += 1
            if d > 1.0:
                off += 1
                sig = math.hypot(s["sigma_x_px"], s["sigma_y_px"]) / math.sqrt(2.0)
                assert not fp.plate.inliers[j] or d < 3.0 * sig, (tf["file"], int(cid), d, s)
    assert n > 1000 and off <= 0.005 * n
    twin = solve_session(d0, defects="session", plate_model="affine+radial").to_dict()
    e1, e0 = err_arcsec(r, truth), err_arcsec(twin, truth)
    assert abs(e1[0] - e0[0]) < 0.015 and abs(e1[1] - e0[1]) < 0.015
    assert abs(e1[0]) < 3 * r["sigma_latitude_arcsec"] and abs(e1[1]) < 3 * r["sigma_longitude_arcsec"]


@pytest.mark.slow
def test_header_position_far_off_is_solved_blindly_with_the_warning(harsh_twins, tmp_path):
    """A session whose SITELAT/SITELONG are 12 deg off: every frame identified blindly, the same
    Phi, Lambda as with the right header, xi/eta null with a warning naming the offset."""
    import shutil

    from astropy.io import fits

    from dzc.solve import solve_session

    _, d0, truth = harsh_twins
    off = tmp_path / "off"
    shutil.copytree(d0, off)
    for p in sorted(off.glob("frame_*.fits")):
        with fits.open(p, mode="update") as h:
            h[0].header["SITELAT"] = h[0].header["SITELAT"] - 12.0
    r = solve_session(off, defects="session").to_dict()
    right = solve_session(d0, defects="session").to_dict()
    assert abs(r["astronomical_latitude_deg"] - right["astronomical_latitude_deg"]) * 3600 < 0.002
    assert abs(r["astronomical_longitude_deg"] - right["astronomical_longitude_deg"]) * 3600 < 0.002
    assert r["xi_arcsec"] is None and r["eta_arcsec"] is None
    assert any("12.0° from the astronomical position" in w for w in r["warnings"]), r["warnings"]
    assert any("identified without a prior" in w for w in r["warnings"])
    assert all((f["identification"].get("blind") or {}).get("ok") for f in r["frames"])
    # without blind identification the same session is refused in one line
    from dzc.errors import SolveError
    with pytest.raises(SolveError, match="no opposite pair could be solved"):
        solve_session(off, defects="session", blind=False)


def test_solve_with_calibration_files_and_a_wrong_size_one(harsh_twins, tmp_path):
    """--dark/--flat/--bad-pixels reach the solver: the result names them; a calibration of
    another size is refused in one line before any work."""
    from astropy.io import fits

    from dzc.cli import main
    from dzc.errors import SolveError
    from dzc.solve import solve_session

    _, d0, truth = harsh_twins
    frames = [sorted(d0.glob("frame_*.fits"))[k] for k in (0, 4, 1, 5)]   # two opposite pairs
    shape = fits.getdata(frames[0]).shape
    dark = tmp_path / "dark.fits"
    h = fits.Header()
    h["EXPTIME"] = float(fits.getheader(frames[0])["EXPTIME"])
    fits.PrimaryHDU(np.zeros(shape, np.float32), header=h).writeto(dark)
    flat = tmp_path / "flat.fits"
    fits.PrimaryHDU(np.ones(shape, np.float32)).writeto(flat)
    mask = np.zeros(shape, np.uint8)
    mask[100:103, 200:203] = 1
    bad = tmp_path / "bad.fits"
    fits.PrimaryHDU(mask).writeto(bad)
    r = solve_session(frames, dark=dark, flat=flat, bad_pixels=bad).to_dict()
    assert r["calibration"]["files"]["dark"] == str(dark) and r["calibration"]["bad_pixel_count"] == 9
    plain = solve_session(frames).to_dict()
    assert abs(r["astronomical_latitude_deg"] - plain["astronomical_latitude_deg"]) * 3600 < 0.01
    small = tmp_path / "small.fits"
    fits.PrimaryHDU(np.zeros((10, 10), np.uint8)).writeto(small)
    with pytest.raises(SolveError, match=r"calibration is 10 x 10 px but the frames are"):
        solve_session(frames, bad_pixels=small)
    out = tmp_path / "r.json"
    assert main(["solve", *map(str, frames), "-o", str(out), "--bad-pixels", str(tmp_path / "none.fits"), "-q"]) == 2
    assert not out.exists()


def test_platesolve_without_a_hint_identifies_blindly(harsh_twins, capsys):
    from dzc.cli import main

    _, d0, truth = harsh_twins
    f = sorted(d0.glob("frame_*.fits"))[3]
    assert main(["platesolve", str(f), "--json", "-q"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["blind"]["ok"] and r["stars_matched"] > 50
    tf = truth["frames"][3]
    # the frame centre's ICRS direction is within a few arcmin of the simulated zenith's
    # (the optical axis is off the rotation axis by a few arcmin)
    dra = (r["ra_deg"] - tf["zenith_ra_deg"] + 180) % 360 - 180
    assert math.hypot(dra * math.cos(math.radians(r["dec_deg"])), r["dec_deg"] - tf["zenith_dec_deg"]) < 0.2
    assert main(["platesolve", str(f), "--ra", "10"]) == 2
    assert "give both --ra and --dec" in capsys.readouterr().err


def test_flat_cosmic_tracks_do_not_set_the_saturation_level():
    """Cosmic-ray tracks of equal pixel values are flat too, but have sky beside them: no
    saturation level comes from them, and the faint stars they touch are kept (a track of
    constant value once set the level to 3,700 ADU and 20 % of such stars were lost)."""
    rng = np.random.default_rng(1)
    truth = [(20 + 30 * i + rng.uniform(-2, 2), 20 + 30 * j + rng.uniform(-2, 2), rng.uniform(1500, 3000))
             for i in range(6) for j in range(5)]
    img = sky_frame(truth, shape=(170, 200), sky=800.0, seed=3)
    for x, y, _ in truth:
        ang, length = rng.uniform(0, np.pi), rng.uniform(3, 8)
        d, a = rng.uniform(2.5, 5.0), rng.uniform(0, 2 * np.pi)
        hx, hy = x + d * math.cos(a), y + d * math.sin(a)
        for t in np.linspace(0, length, int(length * 2)):
            img[int(round(hy + t * math.sin(ang))) % 170, int(round(hx + t * math.cos(ang))) % 200] += 6000.0
    s, info = extract(np.round(img).astype(np.uint16), return_info=True)
    assert info.saturation_adu == 65535.0
    found = sum(1 for x, y, f in truth if np.min(np.hypot(s["x_px"] - x, s["y_px"] - y)) < 1.0)
    assert found >= len(truth) - 2
