"""Tests of dzc.fill and `dzc fill` (paper 001, section 3)."""
from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dzc.cli import main
from dzc.errors import DzcError, FrameError, SolveError
from dzc.fill import fill_frame, needs_filling, read_star_csv, write_filled_csv
from dzc.trajectory import EARTH_ROTATION_RATE_RAD_PER_S

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "paper-tables"
F_PX = 600.0 / 0.009
SIZE = (2048, 1536)


# ----------------------------------------------------------------------------- synthetic session

def _session(n_stars=900, seed=1, noise_px=0.03, dt_s=40.0, rotations=(0.0, 45.0, 90.0)):
    """Three consecutive frames of a camera turning about a slightly tilted axis near the zenith:
    returns per frame dict(ids, xy (noisy), xy_true, dirs (ITRS), rotation_deg, t_mid)."""
    rng = np.random.default_rng(seed)
    lat, lon = np.radians(34.3), np.radians(109.1)
    U = np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
    E = np.array([-np.sin(lon), np.cos(lon), 0.0])
    N = np.cross(U, E)
    axis = U + 5e-5 * E - 3e-5 * N
    axis /= np.linalg.norm(axis)
    ez = axis + 2e-4 * E + 1e-4 * N
    ez /= np.linalg.norm(ez)
    ex = np.cross(N, ez)
    ex /= np.linalg.norm(ex)
    M0 = np.array([ex, np.cross(ez, ex), ez])
    c = np.array([(SIZE[0] - 1) / 2 + 13.0, (SIZE[1] - 1) / 2 - 8.0])
    off = rng.uniform(-0.03, 0.03, (n_stars, 2))
    s0 = U + off[:, :1] * E + off[:, 1:] * N
    s0 /= np.linalg.norm(s0, axis=1)[:, None]
    ids = np.arange(100000, 100000 + n_stars)
    frames = []
    for i, r in enumerate(rotations):
        t = i * dt_s
        M = M0 @ Rotation.from_rotvec(-axis * np.radians(r)).as_matrix().T
        d = s0 @ Rotation.from_rotvec([0, 0, -EARTH_ROTATION_RATE_RAD_PER_S * t]).as_matrix().T
        q = d @ M.T
        xy = c + F_PX * q[:, :2] / q[:, 2:3]
        on = (xy[:, 0] >= 0) & (xy[:, 0] <= SIZE[0] - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= SIZE[1] - 1)
        det = on & (rng.random(n_stars) < 0.95)          # a few stars missed at random
        frames.append({"ids": ids[det], "xy": xy[det] + rng.normal(0, noise_px, (det.sum(), 2)),
                       "xy_true": xy[det], "dirs": d[det], "rotation_deg": r, "t_mid": t,
                       "all_ids": ids[on], "all_xy_true": xy[on]})
    return frames


def _cloud(frame, xmax):
    keep = frame["xy"][:, 0] > xmax
    out = dict(frame)
    for k in ("ids", "xy", "xy_true", "dirs"):
        out[k] = frame[k][keep]
    return out


def _truth_error(res, frame):
    """Prediction error (px) of the filled stars against their true positions in the frame."""
    truth = dict(zip(frame["all_ids"].tolist(), frame["all_xy_true"]))
    f = res.filled
    e = np.array([np.linalg.norm(p - truth[i]) for i, p in zip(res.ids[f].tolist(), res.xy[f])])
    return e


def test_fill_paper_model_cloud_half():
    nb0, tgt, nb1 = _session()
    cloudy = _cloud(tgt, SIZE[0] / 2)
    res = fill_frame(cloudy, [nb0, nb1], SIZE)
    assert res.n_filled > 50 and res.method == "paper"
    assert res.filled.sum() == res.n_filled and not res.filled[: len(cloudy["ids"])].any()
    np.testing.assert_array_equal(res.ids[: len(cloudy["ids"])], cloudy["ids"])
    # observed stars are never replaced, no duplicates
    assert len(np.unique(res.ids)) == len(res.ids)
    e = _truth_error(res, tgt)
    rms = np.sqrt(np.mean(e ** 2))
    print(f"\npaper model: {res.n_filled} filled, RMS {rms:.3f} px, max {e.max():.3f} px")
    assert rms < 0.3
    # both neighbours contributed, many stars are means of both (source 3)
    assert set(np.unique(res.contributors[res.filled])) <= {1, 2, 3} and (res.contributors == 3).sum() > 20
    assert set(res.source[res.filled]) == {"filled"} and set(res.source[~res.filled]) == {"observed"}
    assert all(t is not None and t.rms_px < 0.3 for t in res.trajectories)
    assert np.all(np.isfinite(res.sigma_px[res.filled])) and np.all(res.sigma_px[res.filled] < 0.3)
    # every filled star is on the sensor (eq. 9) and was seen by a neighbour but not the target
    x, y = res.xy[res.filled].T
    assert np.all((x >= 0) & (x <= SIZE[0] - 1) & (y >= 0) & (y <= SIZE[1] - 1))
    assert not np.isin(res.ids[res.filled], cloudy["ids"]).any()


def test_fill_rigorous_better_than_paper():
    from dzc.plate import fit_plate

    def rms(e):
        return float(np.sqrt(np.mean(e ** 2)))

    # without centroid noise: the paper model's floor (θ·r²/f terms) against the rigorous route
    for noise, single in ((0.0, True), (0.0, False), (0.03, False)):
        nb0, tgt, nb1 = _session(noise_px=noise, dt_s=60.0)
        cloudy = _cloud(tgt, SIZE[0] / 2)
        nbs = []
        for nb in ((nb0,) if single else (nb0, nb1)):
            plate = fit_plate(nb["xy"], nb["dirs"], model="affine", shape=(SIZE[1], SIZE[0]))
            nbs.append(dict(nb, plate=plate))
        axis = None
        if single:   # one neighbour: the axis must be given (here: from both plates)
            from dzc.trajectory import axis_from_plates

            p2 = fit_plate(nb1["xy"], nb1["dirs"], model="affine", shape=(SIZE[1], SIZE[0]))
            axis, _ = axis_from_plates(nbs[0]["plate"], p2, SIZE)
        paper = fill_frame(cloudy, nbs, SIZE)
        rig = fill_frame(cloudy, nbs, SIZE, method="rigorous", axis_itrs=axis)
        rp, rr = rms(_truth_error(paper, tgt)), rms(_truth_error(rig, tgt))
        print(f"\nnoise {noise} px, {len(nbs)} neighbour(s): paper {rp:.4f} px vs rigorous "
              f"{rr:.4f} px RMS ({rig.n_filled} filled)")
        assert rig.n_filled == paper.n_filled
        if noise == 0.0:
            assert rr < 0.2 * rp and rr < 0.01
        else:
            assert rr < rp and rr < 0.05
            assert all(c < 0.1 for c in rig.check_rms_px)
    # the rigorous route needs no common star: a frame clouded over entirely
    empty = {"ids": np.zeros(0, np.int64), "xy": np.zeros((0, 2)), "rotation_deg": 45.0, "t_mid": 40.0}
    full = fill_frame(empty, nbs, SIZE, method="rigorous")
    assert full.n_filled > 0.8 * len(tgt["ids"])
    with pytest.raises(SolveError, match="enough stars in common"):
        fill_frame(empty, nbs, SIZE)


def test_rigorous_shift_absorbs_wobble():
    """A small tilt of the whole instrument between frames shifts the image; the rigorous
    predictor's mean-offset correction from the common stars removes it."""
    from dzc.plate import fit_plate

    nb0, tgt, nb1 = _session(noise_px=0.0)
    wob = np.array([0.12, -0.09])
    tgt = dict(tgt, xy=tgt["xy"] + wob, all_xy_true=tgt["all_xy_true"] + wob)
    cloudy = _cloud(tgt, SIZE[0] / 2)
    nbs = [dict(nb, plate=fit_plate(nb["xy"], nb["dirs"], model="affine", shape=(SIZE[1], SIZE[0])))
           for nb in (nb0, nb1)]
    with_shift = fill_frame(cloudy, nbs, SIZE, method="rigorous")
    without = fill_frame(cloudy, nbs, SIZE, method="rigorous", rigorous_shift=False)
    e1, e0 = _truth_error(with_shift, tgt), _truth_error(without, tgt)
    assert np.max(e1) < 0.01 and np.all(np.abs(e0 - np.hypot(*wob)) < 0.01)
    assert all("shift +0.12" in n and ",-0.09" in n for n in with_shift.notes), with_shift.notes


def test_needs_filling():
    nb0, tgt, nb1 = _session(seed=2)
    need, reason, region = needs_filling(tgt["ids"], tgt["xy"], [nb0, nb1], SIZE)
    assert not need and region is None, reason
    cloudy = _cloud(tgt, SIZE[0] / 2)
    need, reason, region = needs_filling(cloudy["ids"], cloudy["xy"], [nb0, nb1], SIZE)
    assert need and "cloud" in reason
    assert region["x_max_px"] <= SIZE[0] / 2 + SIZE[0] / 8 and region["x_min_px"] < SIZE[0] / 8
    assert 0.3 < region["area_fraction"] <= 0.6 and region["n_identified"] == 0
    # a small cloud (a corner of ~1/9 of the sensor) is found too
    m = ~((tgt["xy"][:, 0] > SIZE[0] * 2 / 3) & (tgt["xy"][:, 1] > SIZE[1] * 2 / 3))
    need, reason, region = needs_filling(tgt["ids"][m], tgt["xy"][m], [nb0, nb1], SIZE)
    assert need and region["x_min_px"] > SIZE[0] / 2 and region["y_min_px"] > SIZE[1] / 2
    # thin cloud everywhere: 40% of the stars lost at random
    rng = np.random.default_rng(0)
    m = rng.random(len(tgt["ids"])) < 0.6
    need, reason, region = needs_filling(tgt["ids"][m], tgt["xy"][m], [nb0, nb1], SIZE)
    assert need and "were identified" in reason
    # clouded over: two stars left
    need, reason, region = needs_filling(tgt["ids"][:2], tgt["xy"][:2], [nb0, nb1], SIZE)
    assert need and "clouded over" in reason and region["area_fraction"] == 1.0


def test_mean_of_neighbours_and_disagreement():
    rng = np.random.default_rng(9)
    xy = rng.uniform(100, 900, (12, 2))
    ids = np.arange(12)
    target = {"ids": ids[:8], "xy": xy[:8]}
    shift = np.array([5.0, -3.0])
    a = {"ids": ids, "xy": xy + shift}                 # pure shifts: exact trajectories
    b = {"ids": ids, "xy": xy - shift}
    b["xy"] = b["xy"].copy()
    b["xy"][10] += [0.2, 0.0]                         # the two predictions differ by 0.2 px
    b["xy"][11] += [10.0, 0.0]                        # ... by 10 px: left out
    b["xy"][:8] += 0.0
    res = fill_frame(target, [a, b], (1000, 1000), clip_sigma=None)
    got = dict(zip(res.ids.tolist(), res.xy))
    np.testing.assert_allclose(got[9], xy[9], atol=1e-6)
    # star 10: mean of the exact and the 0.2 px-off prediction (b's trajectory is a fit: ~exact)
    assert np.linalg.norm(got[10] - (xy[10] + [0.1, 0.0])) < 0.05
    assert 11 not in got and res.n_disagree == 1
    assert res.contributors[res.ids.tolist().index(9)] == 3
    # off-sensor predictions are dropped (eq. 9)
    far = {"ids": np.array([0, 1, 2, 50]), "xy": np.vstack([xy[:3], [[-5.0, 10.0]]])}
    res = fill_frame(target, [far], (1000, 1000))
    assert 50 not in res.ids.tolist() and res.n_filled == 0


def test_fill_frame_errors():
    t = {"ids": np.arange(3), "xy": np.zeros((3, 2))}
    with pytest.raises(SolveError, match="at least one neighbour"):
        fill_frame(t, [], (100, 100))
    with pytest.raises(SolveError, match="unknown filling method"):
        fill_frame(t, [t], (100, 100), method="magic")
    with pytest.raises(SolveError, match="not unique"):
        fill_frame({"ids": [1, 1], "xy": np.zeros((2, 2))}, [t], (100, 100))
    with pytest.raises(SolveError, match="shape"):
        fill_frame({"ids": [1, 2], "xy": np.zeros((3, 2))}, [t], (100, 100))
    with pytest.raises(SolveError, match="sensor size"):
        fill_frame(t, [t], (100,))
    with pytest.raises(SolveError, match="rigorous filling needs"):
        fill_frame(t, [t], (100, 100), method="rigorous")
    with pytest.raises(SolveError, match="in common"):
        fill_frame(t, [{"ids": [7, 8, 9], "xy": np.ones((3, 2))}], (100, 100))


# ----------------------------------------------------------------------------- CSV and CLI

def _paper_files(tmp_path):
    t1, t2 = SHARED / "fov_image2_stars.csv", SHARED / "common_stars_image1_image2.csv"
    if not (t1.exists() and t2.exists()):
        pytest.skip(f"paper tables not found at {SHARED} (shared/ must sit beside the repository)")
    rows1 = list(csv.DictReader(t1.open()))
    rows2 = list(csv.DictReader(t2.open()))
    target = tmp_path / "image2.csv"
    with target.open("w") as fh:
        fh.write("# pixel origin 0: centre of the first pixel\n")
        fh.write("catalog_id,x,y,lon_deg,lat_deg,residual_arcsec,flux\n")
        for r in rows1:
            if r["removed_as_missing"] == "0":
                fh.write(f"{r['catalog_id']},{r['x']},{r['y']},{r['lon_deg']},{r['lat_deg']},0.2,9\n")
    nb = tmp_path / "image1.csv"
    with nb.open("w") as fh:
        fh.write("catalog_id,x,y\n")
        for r in rows2:
            fh.write(f"{r['catalog_id']},{r['x1']},{r['y1']}\n")
    truth = {int(r["catalog_id"]): (float(r["x2"]), float(r["y2"])) for r in rows2}
    return target, nb, truth


def test_cli_fill_paper_tables(tmp_path, capsys):
    target, nb, truth = _paper_files(tmp_path)
    out = tmp_path / "filled.csv"
    rc = main(["fill", str(target), "--neighbor", str(nb), "--size", "4096,4096",
               "--center", "2048,2048", "--out", str(out), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["stars_filled"] == 7 and summary["stars_observed"] == 9
    assert summary["neighbors"][0]["n_common"] == 8 and summary["needs_filling"]
    lines = out.read_text().splitlines()
    assert lines[0] == "# pixel origin 0: centre of the first pixel"
    rows = list(csv.DictReader([ln for ln in lines if not ln.startswith("#")]))
    assert list(rows[0].keys()) == ["catalog_id", "x", "y", "lon_deg", "lat_deg", "residual_arcsec", "flux", "filled"]
    filled = [r for r in rows if r["filled"] == "1"]
    assert len(filled) == 7 and sum(r["filled"] == "0" for r in rows) == 9
    assert all(r["residual_arcsec"] == "" for r in filled)
    err = [np.hypot(float(r["x"]) - truth[int(r["catalog_id"])][0], float(r["y"]) - truth[int(r["catalog_id"])][1])
           for r in filled]
    assert max(err) < 1.5 and np.sqrt(np.mean(np.square(err))) < 1.0      # 0.61 px RMS
    # human output
    assert main(["fill", str(target), "--neighbor", str(nb), "--size", "4096,4096",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "7 filled" in text and "n_common" in text


def test_cli_fill_errors(tmp_path, capsys):
    target, nb, _ = _paper_files(tmp_path)
    bad = tmp_path / "bad.csv"
    bad.write_text("# c\ncatalog_id,x,y\n1,2,3\n2,abc,4\n")
    out = tmp_path / "o.csv"
    rc = main(["fill", str(target), "--neighbor", str(bad), "--size", "4096,4096", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and str(bad) in err and "line 4" in err
    assert not out.exists()
    # output into a missing folder: one line, nothing half-written
    rc = main(["fill", str(target), "--neighbor", str(nb), "--size", "4096,4096",
               "--out", str(tmp_path / "nope" / "o.csv")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "nope" in err and err.count("\n") == 0
    # too few common stars
    few = tmp_path / "few.csv"
    few.write_text("catalog_id,x,y\n1,2,3\n2,5,4\n")
    rc = main(["fill", str(target), "--neighbor", str(few), "--size", "4096,4096", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "in common" in err and str(target) in err
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


@pytest.mark.parametrize("text, match", [
    (None, "no such star-list file"),
    ("# only a comment\n", "no header"),
    ("catalog_id,x\n1,2\n", "lacks column"),
    ("catalog_id,x,y\n", "no stars"),
    ("catalog_id,x,y\n1,2,3\n1,4,5\n", "line 3: catalog_id 1 appears again"),
    ("catalog_id,x,y\n1,2,3\n2,4\n", "line 3: 2 fields"),
    ("catalog_id,x,y\n1,2,nan\n", "line 2: y is not finite"),
    ("catalog_id,x,y\n,2,3\n", "line 2: empty catalog_id"),
    ("catalog_id,x,y\n1,2,x3\n", "line 2: y = 'x3' is not a number"),
])
def test_read_star_csv_errors(tmp_path, text, match):
    p = tmp_path / "s.csv"
    if text is not None:
        p.write_text(text)
    with pytest.raises(FrameError, match=match) as ei:
        read_star_csv(p)
    assert str(ei.value).startswith(str(p)) and "\n" not in str(ei.value)


def test_read_star_csv_ok_and_lon_shift(tmp_path):
    t = tmp_path / "t.csv"
    t.write_text("# pixel origin 0: centre of the first pixel\ncatalog_id,x,y,lon_deg,lat_deg,residual_arcsec\n"
                 "1,100,100,109.5,34.0,0.1\n2,900,100,109.6,34.1,0.1\n3,100,900,109.7,34.2,0.1\n")
    n = tmp_path / "n.csv"
    n.write_text("catalog_id,x,y,lon_deg,lat_deg,residual_arcsec\n"
                 "1,110,90,109.3,34.0,0.1\n2,910,90,109.4,34.1,0.1\n3,110,890,109.5,34.2,0.1\n"
                 "4,510,490,359.95,34.15,0.2\n")
    tc, nc = read_star_csv(t), read_star_csv(n)
    assert tc.ids.dtype == np.int64 and tc.xy.shape == (3, 2) and tc.comments
    res = fill_frame(tc.as_frame(), [nc.as_frame()], (1000, 1000))
    assert res.n_filled == 1
    np.testing.assert_allclose(res.xy[-1], [500, 500], atol=1e-9)
    out = tmp_path / "f.csv"
    write_filled_csv(out, tc, [nc], res)
    rows = list(csv.DictReader([ln for ln in out.read_text().splitlines() if not ln.startswith("#")]))
    assert rows[-1]["catalog_id"] == "4" and rows[-1]["filled"] == "1"
    # the longitude is carried with the Earth's rotation (+0.2° here, across 360°)
    assert float(rows[-1]["lon_deg"]) == pytest.approx(0.15, abs=1e-6)
    assert float(rows[-1]["lat_deg"]) == pytest.approx(34.15)
    # string ids work too
    s = tmp_path / "s.csv"
    s.write_text("catalog_id,x,y\nG1,1,2\nH2,3,4\n")
    assert read_star_csv(s).ids.dtype.kind == "U"


def test_fill_failures_are_caught_as_one_line_dzc_errors(tmp_path, capsys):
    """What the callers rely on: dzc solve's filling and the CLI catch ``DzcError`` and print its
    ``str()``.  A bad star list and a failed filling are caught as DzcError, each one line
    (``<file>: <cause>`` when there is a file), and ``dzc fill`` reports them in that line,
    exit 2 (not an internal error, exit 1)."""
    bad = tmp_path / "bad.csv"
    bad.write_text("catalog_id,x,y\n1,2,x3\n")
    with pytest.raises(DzcError) as ei:
        read_star_csv(bad)
    assert type(ei.value) is FrameError and ei.value.path == str(bad)
    assert str(ei.value) == f"{bad}: line 2: y = 'x3' is not a number"
    t = {"ids": np.arange(3), "xy": np.zeros((3, 2))}
    with pytest.raises(DzcError) as ei:
        fill_frame(t, [], (100, 100))
    assert type(ei.value) is SolveError and ei.value.path is None
    assert str(ei.value) == "filling needs at least one neighbour frame"
    assert str(SolveError("two\nlines", path="f.csv")) == "f.csv: two lines"
    good = tmp_path / "good.csv"
    good.write_text("catalog_id,x,y\n1,2,3\n2,4,5\n3,6,7\n")
    rc = main(["fill", str(bad), "--neighbor", str(good), "--size", "100,100", "--out", str(tmp_path / "o.csv")])
    assert rc == 2 and capsys.readouterr().err == f"dzc: error: {bad}: line 2: y = 'x3' is not a number\n"
    rc = main(["fill", str(good), "--neighbor", str(good), "--neighbor", str(good), "--neighbor", str(good),
               "--size", "100,100", "--out", str(tmp_path / "o.csv")])
    assert rc == 2 and capsys.readouterr().err == "dzc: error: give at most two --neighbor lists, got 3\n"
    assert not (tmp_path / "o.csv").exists()


def test_label_cells_is_ndimage_label():
    """dzc.fill.label_cells (csgraph, no scipy.ndimage import in a solve) numbers the 4-connected
    regions exactly as scipy.ndimage.label does, on random masks of the fill's grid sizes."""
    from scipy import ndimage

    from dzc.fill import label_cells

    rng = np.random.default_rng(3)
    for _ in range(500):
        gy, gx = rng.integers(1, 33, 2)
        m = rng.random((gy, gx)) < rng.uniform(0.05, 0.95)
        want, n_want = ndimage.label(m)
        got, n_got = label_cells(m)
        assert n_got == n_want and np.array_equal(got, want)
    assert label_cells(np.zeros((3, 4), bool))[1] == 0
