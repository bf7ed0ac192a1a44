"""dzc.calib and ``dzc calib``: master bias/dark/flat, bad pixels, applying a calibration."""
from __future__ import annotations

import json
import logging
import warnings
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from dzc import calib
from dzc.calib import BuildOptions, Calibration, build_calibration, load_dir
from dzc.cli import main
from dzc.errors import DzcError, FrameError

N = 256
BIAS = 300.0
READ_NOISE = 4.0
DARK_RATE = 2.0          # ADU/s
T_DARK = 10.0
HOT = [(10, 20), (100, 200), (250, 3), (128, 128)]
HOT_EXCESS = 400.0


def _write(path: Path, data, exptime=None, compressed=False, extra=None):
    h = fits.Header()
    if exptime is not None:
        h["EXPTIME"] = float(exptime)
    for k, v in (extra or {}).items():
        h[k] = v
    arr = np.asarray(data)
    if arr.dtype.kind == "f" and not compressed:
        arr = np.clip(np.round(arr), 0, 65535).astype(np.uint16)
    if compressed:
        arr = np.clip(np.round(arr), 0, 65535).astype(np.uint16)
        fits.HDUList([fits.PrimaryHDU(), fits.CompImageHDU(arr, header=h, compression_type="RICE_1")]).writeto(path)
    else:
        fits.PrimaryHDU(arr, header=h).writeto(path)
    return path


def _response():
    yy, xx = np.mgrid[:N, :N]
    r = 1.0 - 0.25 * ((xx - 120.0) ** 2 + (yy - 135.0) ** 2) / (N / 2) ** 2   # vignetting
    r[40, 30] = 0.0      # dead
    r[77, 190] = 0.3     # weak
    r[200, 60] = 2.0     # over-responsive
    return r


DEAD = [(40, 30), (77, 190)]
HIGH = [(200, 60)]


def _make_set(root: Path, *, n_dark=9, n_flat=7, n_bias=9, compressed=False, cosmic=True, rts=None, seed=1):
    """Folders darks/, flats/, biases/ with a known bias, dark current, hot pixels and response."""
    rng = np.random.default_rng(seed)
    dirs = {k: root / k for k in ("darks", "flats", "biases")}
    for d in dirs.values():
        d.mkdir(parents=True, exist_ok=True)
    ext = ".fits.fz" if compressed else ".fits"
    for i in range(n_bias):
        _write(dirs["biases"] / f"b{i:02d}{ext}", BIAS + rng.normal(0, READ_NOISE, (N, N)), 0.0, compressed)
    for i in range(n_dark):
        d = BIAS + DARK_RATE * T_DARK + rng.normal(0, READ_NOISE, (N, N))
        for y, x in HOT:
            d[y, x] += HOT_EXCESS
        if cosmic and i == 2:
            d[60, 70] += 5000.0        # a cosmic ray in one dark
            d[61, 70] += 1500.0
        if rts is not None:
            (y, x), amp = rts
            if i % 2:
                d[y, x] += amp
        _write(dirs["darks"] / f"d{i:02d}{ext}", d, T_DARK, compressed)
    resp = _response()
    for i in range(n_flat):
        level = 20000.0 * (1 + 0.05 * i)
        t = 1.0
        f = BIAS + DARK_RATE * t + level * resp
        f = f + rng.normal(0, 1, (N, N)) * np.sqrt(np.maximum(level * resp, 1.0) + READ_NOISE ** 2)
        if cosmic and i == 1:
            f[150, 150] += 8000.0
        _write(dirs["flats"] / f"f{i:02d}{ext}", f, t, compressed)
    return dirs


@pytest.fixture(scope="module")
def calset(tmp_path_factory):
    root = tmp_path_factory.mktemp("calset")
    dirs = _make_set(root, rts=((180, 33), 120.0))
    res = build_calibration(darks=dirs["darks"], flats=dirs["flats"], biases=dirs["biases"])
    return dirs, res


# --------------------------------------------------------------------------- masters

def test_master_dark_level_and_hot_pixels(calset):
    dirs, res = calset
    dark = res.dark
    assert dark.dtype == np.float32 and dark.shape == (N, N)
    assert res.headers["dark"]["EXPTIME"] == T_DARK
    assert res.headers["dark"]["BIASSUB"] is True
    assert res.headers["dark"]["NCOMBINE"] == 9
    # bias-subtracted dark level = rate * t
    assert np.median(dark) == pytest.approx(DARK_RATE * T_DARK, abs=0.3)
    good = np.ones((N, N), bool)
    for y, x in HOT:
        good[y, x] = False
        assert dark[y, x] == pytest.approx(DARK_RATE * T_DARK + HOT_EXCESS, abs=10)
    noise = np.std(dark[good])
    assert noise < 1.5 * READ_NOISE * np.sqrt(2 / 9)   # clipped mean of 9 darks minus that of 9 biases
    assert np.median(res.bias) == pytest.approx(BIAS, abs=0.3)
    bad = res.bad_pixels.astype(bool)
    assert res.bad_pixels.dtype == np.uint8
    for y, x in HOT:
        assert bad[y, x]
    hot_count = res.summary["bad_pixels"]["by_kind"]["hot"]
    assert len(HOT) <= hot_count <= len(HOT) + 10   # a few 5-sigma flukes at most


def test_cosmic_ray_in_one_dark_is_clipped(calset):
    _, res = calset
    sig = READ_NOISE * np.sqrt(1 / 9 + 1 / 9)
    assert abs(res.dark[60, 70] - DARK_RATE * T_DARK) < 5 * sig
    assert abs(res.dark[61, 70] - DARK_RATE * T_DARK) < 5 * sig
    assert not res.bad_pixels[60, 70]            # not mistaken for a hot or unstable pixel
    assert abs(res.flat[150, 150] - res.flat[149, 150]) < 0.02


def test_unstable_pixel_flagged(calset):
    _, res = calset
    assert res.bad_pixels[180, 33]
    assert res.summary["bad_pixels"]["by_kind"]["unstable"] >= 1
    assert res.summary["bad_pixels"]["by_kind"]["unstable"] < 10


def test_flat_normalised_and_dead_pixels(calset):
    _, res = calset
    flat = res.flat
    assert np.median(flat) == pytest.approx(1.0, abs=1e-4)
    resp = _response()
    expect = resp / np.median(resp)
    ok = resp > 0.5
    assert np.max(np.abs(flat[ok] - expect[ok])) < 0.02
    assert np.median(np.abs(flat[ok] - expect[ok])) < 0.003
    bad = res.bad_pixels.astype(bool)
    for y, x in DEAD + HIGH:
        assert bad[y, x]
    by = res.summary["bad_pixels"]["by_kind"]
    assert by["flat_low"] == 2 and by["flat_high"] == 1
    assert res.headers["flat"]["DARKSUB"] == "BIAS+DARK"
    assert res.summary["flat"]["frames"] == 7


def test_row_blocks_give_the_same_master(tmp_path):
    dirs = _make_set(tmp_path, n_dark=5, n_flat=3, n_bias=3)
    a = build_calibration(darks=dirs["darks"])
    b = build_calibration(darks=dirs["darks"], options=BuildOptions(block_mb=0.1))   # ~ 5 rows per block
    np.testing.assert_array_equal(a.dark, b.dark)
    np.testing.assert_array_equal(a.bad_pixels, b.bad_pixels)


def test_compressed_inputs(tmp_path):
    plain = _make_set(tmp_path / "p", n_dark=5, n_flat=3, n_bias=3, seed=7)
    comp = _make_set(tmp_path / "c", n_dark=5, n_flat=3, n_bias=3, seed=7, compressed=True)
    assert all(p.name.endswith(".fits.fz") for p in comp["darks"].iterdir())
    a = build_calibration(darks=plain["darks"], flats=plain["flats"], biases=plain["biases"])
    b = build_calibration(darks=comp["darks"], flats=comp["flats"], biases=comp["biases"])
    np.testing.assert_allclose(a.dark, b.dark, atol=1e-4)
    np.testing.assert_allclose(a.flat, b.flat, atol=1e-5)
    np.testing.assert_array_equal(a.bad_pixels, b.bad_pixels)
    assert np.median(b.dark) == pytest.approx(DARK_RATE * T_DARK, abs=0.5)


# --------------------------------------------------------------------------- applying

def test_apply_gives_back_the_sky(calset, tmp_path):
    _, res = calset
    out = tmp_path / "cal"
    res.write(out)
    cal = load_dir(out)
    assert set(cal.paths) == {"bias", "dark", "flat", "bad_pixels"}
    assert cal.dark_exptime_s == T_DARK and not cal.dark_includes_bias
    rng = np.random.default_rng(5)
    resp = _response()
    sky = 800.0
    t = 4.0
    raw = BIAS + DARK_RATE * t + sky * resp / np.median(resp) + rng.normal(0, 1.0, (N, N))
    for y, x in HOT:
        raw[y, x] += HOT_EXCESS * t / T_DARK
    raw16 = np.round(raw).astype(np.uint16)
    img, mask = cal.apply(raw16, t)
    assert img.dtype == np.float32 and mask.dtype == bool and img.shape == mask.shape == (N, N)
    good = ~mask
    assert np.median(img[good]) == pytest.approx(sky, abs=1.0)
    assert np.percentile(np.abs(img[good] - sky), 99.9) < 12
    for y, x in HOT + DEAD + HIGH:
        assert mask[y, x]
    for y, x in HOT:   # hot pixels are corrected too (dark scaled to t)
        assert abs(img[y, x] - sky) < 15
    assert mask.sum() == cal.bad_pixel_count == int(res.bad_pixels.sum())
    # float input with NaN: the NaN pixel is masked
    rawf = raw.astype(np.float32)
    rawf[5, 5] = np.nan
    img2, mask2 = cal.apply(rawf, t)
    assert mask2[5, 5] and not mask[5, 5]
    # a reused output buffer
    buf = np.empty((N, N), np.float32)
    img3, _ = cal.apply(raw16, t, out=buf)
    assert img3 is buf
    np.testing.assert_array_equal(img3, img)
    d = cal.to_dict()
    assert d["shape"] == [N, N] and d["bad_pixel_count"] == int(mask.sum())
    assert set(d["files"]) == {"bias", "dark", "flat", "bad_pixels"}
    json.dumps(d)


def test_apply_without_bias_exact_and_scaled(tmp_path, caplog):
    dark = np.full((32, 32), 150.0, np.float32)       # bias 100 + 50 dark signal in 10 s
    _write(tmp_path / "dark.fits", dark.astype(np.float32), 10.0)
    fits.writeto(tmp_path / "darkf.fits", dark, fits.Header({"EXPTIME": 10.0}))
    cal = Calibration.load(dark=tmp_path / "darkf.fits")
    assert cal.dark_includes_bias
    raw = np.full((32, 32), 1150, np.uint16)
    img, mask = cal.apply(raw, 10.0)
    assert np.all(img == 1000.0) and not mask.any()
    with caplog.at_level(logging.WARNING, logger="dzc.calib"):
        img, _ = cal.apply(raw, 5.0)
    assert np.all(img == 1150 - 75.0)
    assert any("scales the bias too" in r.getMessage() for r in caplog.records)
    assert any("scales the bias too" in n for n in cal.to_dict()["notes"])
    with pytest.raises(FrameError, match="EXPTIME"):
        cal.apply(raw, None, path="x.fits")


def test_apply_flat_zero_and_nan_marked_bad(tmp_path):
    flat = np.ones((16, 16), np.float32)
    flat[3, 4] = 0.0
    flat[5, 6] = -1.0
    flat[7, 8] = np.nan
    fits.writeto(tmp_path / "flat.fits", flat)
    cal = Calibration.load(flat=tmp_path / "flat.fits")
    img, mask = cal.apply(np.full((16, 16), 10.0), None)
    assert mask.sum() == 3 and mask[3, 4] and mask[5, 6] and mask[7, 8]
    assert np.all(np.isfinite(img)) and np.all(img == 10.0)


def test_calibration_load_errors(tmp_path):
    fits.writeto(tmp_path / "a.fits", np.zeros((16, 16), np.float32), fits.Header({"EXPTIME": 1.0}))
    fits.writeto(tmp_path / "b.fits", np.zeros((16, 20), np.float32))
    fits.writeto(tmp_path / "c3.fits", np.zeros((2, 16, 16), np.float32))
    (tmp_path / "junk.fits").write_bytes(b"this is not FITS at all" * 10)
    fits.writeto(tmp_path / "noexp.fits", np.zeros((16, 16), np.float32))
    cases = [
        (dict(dark=tmp_path / "a.fits", flat=tmp_path / "b.fits"), "b.fits", "20 x 16 px but a.fits is 16 x 16"),
        (dict(flat=tmp_path / "missing.fits"), "missing.fits", "file not found"),
        (dict(flat=tmp_path / "junk.fits"), "junk.fits", "not a readable FITS file"),
        (dict(flat=tmp_path / "c3.fits"), "c3.fits", "2-D"),
        (dict(dark=tmp_path / "noexp.fits"), "noexp.fits", "EXPTIME"),
    ]
    for kwargs, name, text in cases:
        with pytest.raises(FrameError) as ei:
            Calibration.load(**kwargs)
        msg = str(ei.value)
        assert "\n" not in msg and name in msg and text in msg, msg
    cal = Calibration.load(dark=tmp_path / "a.fits")
    with pytest.raises(FrameError) as ei:
        cal.apply(np.zeros((16, 17), np.uint16), 1.0, path="frame07.fits")
    assert str(ei.value).startswith("frame07.fits: frame is 17 x 16 px but the calibration (a.fits) is 16 x 16 px")
    with pytest.raises(DzcError, match="no calibration files"):
        load_dir(tmp_path)
    with pytest.raises(DzcError, match="not found"):
        load_dir(tmp_path / "nope")


# --------------------------------------------------------------------------- input checks

def test_build_input_errors(tmp_path):
    dirs = _make_set(tmp_path, n_dark=3, n_flat=3, n_bias=3)
    _write(dirs["darks"] / "small.fits", np.zeros((128, 128)), T_DARK)
    with pytest.raises(FrameError) as ei:
        build_calibration(darks=dirs["darks"])
    assert "small.fits" in str(ei.value) and "128 x 128 px but d00.fits is 256 x 256 px" in str(ei.value)
    (dirs["darks"] / "small.fits").unlink()
    # flats of another size than the darks
    _write(dirs["flats"] / "g.fits", np.zeros((N, N + 1)), 1.0)
    with pytest.raises(FrameError, match="g.fits: image is 257 x 256 px"):
        build_calibration(darks=dirs["darks"], flats=dirs["flats"])
    (dirs["flats"] / "g.fits").unlink()
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("x")
    with pytest.raises(DzcError) as ei:
        build_calibration(flats=empty)
    assert str(ei.value) == f"{empty}: no flat frames (*.fits, *.fit, *.fts, *.fits.fz) in this folder"
    (dirs["darks"] / "zz.fits").write_bytes(b"\0" * 5000)
    with pytest.raises(FrameError, match=r"zz.fits: not a readable FITS file"):
        build_calibration(darks=dirs["darks"])
    (dirs["darks"] / "zz.fits").unlink()
    _write(dirs["darks"] / "e.fits", np.zeros((N, N)), 5.0)
    with pytest.raises(FrameError, match="e.fits: EXPTIME = 5 s but d00.fits has 10 s"):
        build_calibration(darks=dirs["darks"])
    (dirs["darks"] / "e.fits").unlink()
    _write(dirs["darks"] / "n.fits", np.zeros((N, N)))
    with pytest.raises(FrameError, match="n.fits: missing header keyword EXPTIME"):
        build_calibration(darks=dirs["darks"])


def test_truncated_frame_is_an_error(tmp_path):
    dirs = _make_set(tmp_path, n_dark=3, n_flat=3, n_bias=3)
    p = dirs["darks"] / "d01.fits"
    p.write_bytes(p.read_bytes()[: 2880 + 2880 * 10])
    with pytest.raises(FrameError) as ei:
        build_calibration(darks=dirs["darks"])
    assert "d01.fits" in str(ei.value) and "\n" not in str(ei.value)


def test_few_frames_and_ceiling(tmp_path):
    d = tmp_path / "darks"
    d.mkdir()
    rng = np.random.default_rng(3)
    for i in range(2):
        a = 500 + rng.normal(0, 3, (64, 64))
        a[9, 9] = 65535
        _write(d / f"d{i}.fits", a, 2.0)
    res = build_calibration(darks=d)
    assert res.bad_pixels[9, 9]
    assert res.summary["bad_pixels"]["by_kind"]["ceiling"] == 1
    assert "unstable" not in res.summary["bad_pixels"]["by_kind"]
    assert any("without clipping" in n for n in res.summary["notes"])
    assert res.headers["dark"]["BIASSUB"] is False


# --------------------------------------------------------------------------- CLI

def _last_err(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    return err[-1] if err else ""


def test_cli_end_to_end(tmp_path, capsys):
    dirs = _make_set(tmp_path / "raw", n_dark=5, n_flat=3, n_bias=3, compressed=False)
    out = tmp_path / "calib"
    argv = ["calib", "build", "--darks", str(dirs["darks"]), "--flats", str(dirs["flats"]),
            "--biases", str(dirs["biases"]), "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "master_dark.fits" in text and "bad_pixels.fits" in text
    names = sorted(p.name for p in out.iterdir())
    assert names == ["bad_pixels.fits", "calib.json", "master_bias.fits", "master_dark.fits", "master_flat.fits"]
    s = json.loads((out / "calib.json").read_text())
    assert s["dark"]["frames"] == 5 and s["dark"]["exptime_s"] == T_DARK and s["flat"]["frames"] == 3
    assert s["bias"]["frames"] == 3 and s["clipping"]["sigma"] == 3.0
    assert set(s["bad_pixels"]["by_kind"]) == set(calib.BAD_KINDS)
    assert s["files"] == {"bias": "master_bias.fits", "dark": "master_dark.fits", "flat": "master_flat.fits",
                          "bad_pixels": "bad_pixels.fits"}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in names[:1] + names[2:]:
            with fits.open(out / name) as h:
                h.verify("exception")
    h = fits.getheader(out / "master_dark.fits")
    assert h["IMAGETYP"] == "MASTER DARK" and h["EXPTIME"] == T_DARK and h["NCOMBINE"] == 5 and h["BIASSUB"]
    h = fits.getheader(out / "bad_pixels.fits")
    assert h["BITPIX"] == 8 and h["NBAD"] == int(fits.getdata(out / "bad_pixels.fits").sum())
    # again without --overwrite: refused, nothing changed
    before = (out / "calib.json").read_bytes()
    assert main(argv) == 2
    assert _last_err(capsys) == f"dzc: error: {out / 'master_bias.fits'}: exists already (use --overwrite)"
    assert (out / "calib.json").read_bytes() == before
    # --overwrite with darks only: the stale bias and flat go
    assert main(["calib", "build", "--darks", str(dirs["darks"]), "--out", str(out), "--overwrite", "-q"]) == 0
    capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == ["bad_pixels.fits", "calib.json", "master_dark.fits"]
    assert set(load_dir(out).paths) == {"dark", "bad_pixels"}
    # info
    assert main(["calib", "info", str(out)]) == 0
    assert "master_dark.fits" in capsys.readouterr().out
    assert main(["calib", "info", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["calibration"]["shape"] == [N, N] and d["summary"]["dark"]["frames"] == 5
    assert not [p for p in out.iterdir() if p.name.startswith(".")]   # no temporary files left


def test_cli_errors(tmp_path, capsys):
    dirs = _make_set(tmp_path / "raw", n_dark=3, n_flat=3, n_bias=3)
    out = tmp_path / "calib"
    cases = [
        (["--darks", str(dirs["darks"]), "--out", str(dirs["darks"])],
         f"dzc: error: {dirs['darks']}: --out is the folder of the dark frames"),
        (["--darks", str(tmp_path / "nope"), "--out", str(out)],
         f"dzc: error: {tmp_path / 'nope'}: folder of the dark frames not found"),
        (["--out", str(out)], "dzc: error: nothing to build"),
        (["--flat-darks", str(dirs["darks"]), "--darks", str(dirs["darks"]), "--out", str(out)],
         "dzc: error: --flat-darks needs --flats"),
        (["--darks", str(dirs["darks"]), "--out", str(tmp_path / "no" / "such" / "dir")],
         f"dzc: error: {tmp_path / 'no' / 'such'}: folder does not exist"),
    ]
    for args, start in cases:
        assert main(["calib", "build", *args]) == 2, args
        line = _last_err(capsys)
        assert line.startswith(start), line
    _write(dirs["flats"] / "odd.fits", np.zeros((N // 2, N)), 1.0)
    assert main(["calib", "build", "--darks", str(dirs["darks"]), "--flats", str(dirs["flats"]), "--out", str(out)]) == 2
    assert _last_err(capsys).startswith(f"dzc: error: {dirs['flats'] / 'odd.fits'}: image is 256 x 128 px")
    assert not out.exists() or not any(out.iterdir())    # nothing half-written
    assert main(["calib", "info", str(tmp_path / "nope")]) == 2
    assert _last_err(capsys) == f"dzc: error: {tmp_path / 'nope'}: calibration folder not found"
    assert main(["calib"]) == 2
    capsys.readouterr()


def test_cli_refuses_to_overwrite_an_input(tmp_path, capsys):
    d = tmp_path / "darks"
    d.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        _write(d / f"d{i}.fits", 100 + rng.normal(0, 2, (32, 32)), 1.0)
    res = build_calibration(darks=d)
    # an input frame that happens to carry an output's name
    (d / "d0.fits").rename(d / "master_dark.fits")
    res.inputs = [d / "master_dark.fits"]
    with pytest.raises(DzcError, match="is one of the input frames"):
        res.write(d, overwrite=True)
