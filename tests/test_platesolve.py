"""``dzc platesolve`` on the real sky frames of ../shared/realsky and on bad input."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from dzc.cli import main
from dzc.errors import FrameError, SolveError

REALSKY = Path(__file__).resolve().parents[2] / "shared" / "realsky"
#: approximate pointings of the frame centres from ../shared/realsky/README.md (±1°, even degrees)
HINTS = {
    "esa_Alt40_Azi-135.fits": (230, 12), "esa_Alt40_Azi-45.fits": (172, 58),
    "esa_Alt40_Azi135.fits": (296, 12), "esa_Alt40_Azi45.fits": (356, 58),
    "esa_Alt60_Azi-135.fits": (240, 28), "esa_Alt60_Azi-45.fits": (212, 64),
    "esa_Alt60_Azi135.fits": (286, 28), "esa_Alt60_Azi45.fits": (314, 64),
}
FOV_DEG = 11.4

needs_realsky = pytest.mark.skipif(not REALSKY.is_dir(), reason=f"real sky frames not found at {REALSKY} "
                                   "(the shared/ folder beside the repository)")


@pytest.fixture(scope="module")
def catalog():
    from dzc.catalog import Catalog

    return Catalog.open()


def _sep_deg(ra1, dec1, ra2, dec2):
    from dzc.geometry import angle_between_rad, radec_to_dir

    return math.degrees(float(angle_between_rad(radec_to_dir(ra1, dec1), radec_to_dir(ra2, dec2))))


@needs_realsky
@pytest.mark.parametrize("name", sorted(HINTS))
def test_real_frames_solve(name, catalog):
    from dzc.platesolve import platesolve

    ra0, dec0 = HINTS[name]
    res, plate, _, _ = platesolve(REALSKY / name, ra0, dec0, fov_deg=FOV_DEG, catalog=catalog)
    print(f"{name}: centre {res['ra_deg']:.4f} {res['dec_deg']:+.4f}  matched {res['stars_matched']}  "
          f"rms {res['rms_arcsec']:.2f}\" ({res['rms_px']:.3f} px)  scale {res['scale_arcsec_per_px']:.3f}  "
          f"rot {res['rotation_deg']:.2f}  parity {res['parity']}  log10 FMP "
          f"{res['identification']['log10_false_match_probability']:.0f}")
    # the solved centre agrees with the hint (good to about a degree, rounded to even degrees)
    assert _sep_deg(res["ra_deg"], res["dec_deg"], ra0, dec0) < 2.0
    assert res["stars_matched"] >= 20
    assert res["rms_px"] < 0.3
    assert res["identification"]["log10_false_match_probability"] < -30
    assert res["scale_arcsec_per_px"] == pytest.approx(40.3, rel=0.03)
    assert res["offset_from_hint_deg"] == pytest.approx(_sep_deg(res["ra_deg"], res["dec_deg"], ra0, dec0))
    # the WCS gives the same centre
    w = plate.to_wcs((768, 1024))
    ra, dec = w.all_pix2world([[511.5, 383.5]], 0)[0]
    assert _sep_deg(ra, dec, res["ra_deg"], res["dec_deg"]) * 3600 < 1e-3


@needs_realsky
def test_real_frame_magnitudes_and_hint_independence(catalog):
    """Two independent checks of one solution: (1) the instrumental magnitudes of the matched
    stars correlate with the catalogue magnitudes; (2) hints 1.5° off in different directions give
    the same solution."""
    from scipy.stats import spearmanr

    from dzc.catalog import position_at_epoch
    from dzc.platesolve import platesolve
    from dzc.extract import extract
    from dzc.frames import read_frame_data
    from dzc.identify import identify
    from dzc.geometry import radec_to_dir

    name = "esa_Alt60_Azi135.fits"
    ra0, dec0 = HINTS[name]
    sols = []
    for dra, ddec in [(0, 0), (1.5, 0), (-1.5, 1.0), (0.5, -1.5)]:
        res, plate, _, _ = platesolve(REALSKY / name, ra0 + dra / math.cos(math.radians(dec0)), dec0 + ddec,
                                      fov_deg=FOV_DEG, catalog=catalog)
        sols.append(res)
    for s in sols[1:]:
        assert _sep_deg(s["ra_deg"], s["dec_deg"], sols[0]["ra_deg"], sols[0]["dec_deg"]) * 3600 < 1.0
        assert abs(s["rotation_deg"] - sols[0]["rotation_deg"]) < 0.01
    data = read_frame_data(REALSKY / name)
    stars = extract(data)
    ny, nx = data.shape
    refs = catalog.query_cone(ra0, dec0, 14.0)
    ra, dec = position_at_epoch(refs, 2016.0)
    scale = 2 * math.tan(math.radians(FOV_DEG) / 2) / nx
    ident = identify(np.c_[stars["x_px"], stars["y_px"]], stars["flux"], radec_to_dir(ra, dec), refs["mag"],
                     center_dir=radec_to_dir(ra0, dec0), scale_rad_per_px=scale,
                     center_px=((nx - 1) / 2, (ny - 1) / 2), max_offset_rad=math.radians(5.7), shape=data.shape)
    assert ident.ok
    inst = -2.5 * np.log10(np.maximum(stars["flux"][ident.img_idx], 1e-3))
    rho = spearmanr(inst, refs["mag"][ident.ref_idx]).statistic
    assert rho > 0.6, rho
    # control: the same stars paired at random show no such correlation
    rng = np.random.default_rng(1)
    rho_random = spearmanr(inst, refs["mag"][rng.permutation(ident.ref_idx)]).statistic
    assert abs(rho_random) < 0.3


@needs_realsky
def test_cli_json_and_wcs_round_trip(tmp_path, capsys):
    from astropy.io import fits
    from astropy.wcs import WCS

    name = "esa_Alt40_Azi45.fits"
    out = tmp_path / "solved.fits"
    rc = main(["platesolve", str(REALSKY / name), "--ra", "356", "--dec", "58", "--fov-deg", str(FOV_DEG),
               "--json", "--write-wcs", str(out)])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    # the values, not just the keys: the hint's field, the frames' scale, a good fit
    assert _sep_deg(res["ra_deg"], res["dec_deg"], 356, 58) < 2.0
    assert res["scale_arcsec_per_px"] == pytest.approx(40.3, rel=0.03) and -180 <= res["rotation_deg"] <= 360
    assert res["stars_matched"] >= 20 and 0 < res["rms_arcsec"] < 0.3 * res["scale_arcsec_per_px"]
    assert res["pixel_origin"] == 0 and res["parity"] in (1, -1) and res["wcs_file"] == str(out)
    assert any("DATE-OBS" in w for w in res["warnings"])
    w = WCS(fits.getheader(out))
    assert w.has_celestial
    ra, dec = w.all_pix2world([[res["center_px"][0], res["center_px"][1]]], 0)[0]
    assert _sep_deg(ra, dec, res["ra_deg"], res["dec_deg"]) * 3600 < 1e-3
    # the pixels are unchanged
    assert np.array_equal(fits.getdata(out), fits.getdata(REALSKY / name))
    # the human-readable table
    rc = main(["platesolve", str(REALSKY / name), "--ra", "356", "--dec", "58", "--fov-deg", str(FOV_DEG),
               "--plate-model", "affine"])
    assert rc == 0
    text = capsys.readouterr().out
    import re
    m = re.search(r"^centre RA, Dec \(ICRS\)\s+(\S+)\s+(\S+) deg", text, re.M)
    assert m and _sep_deg(float(m[1]), float(m[2]), res["ra_deg"], res["dec_deg"]) * 3600 < 5.0  # affine: ~1"
    assert re.search(rf"^parity\s+{res['parity']:+d} ", text, re.M) and re.search(r"^plate model\s+affine$", text, re.M)


def _write(path, data, **cards):
    from astropy.io import fits

    hdr = fits.Header()
    for k, v in cards.items():
        hdr[k] = v
    fits.PrimaryHDU(data, header=hdr).writeto(path)
    return path


def test_refuses_without_focal_length(tmp_path, capsys):
    p = _write(tmp_path / "nofocal.fits", np.zeros((64, 64), np.uint16))
    rc = main(["platesolve", str(p), "--ra", "10", "--dec", "20"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.count("\n") == 0 and "FOCALLEN" in err and "--fov-deg" in err and "nofocal.fits" in err


def test_refuses_frame_without_stars(tmp_path, capsys):
    rng = np.random.default_rng(0)
    p = _write(tmp_path / "blank.fits", rng.normal(1000, 10, (128, 128)).astype(np.float32),
               FOCALLEN=100.0, XPIXSZ=9.0)
    rc = main(["platesolve", str(p), "--ra", "10", "--dec", "20"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "stars detected" in err and "blank.fits" in err


def test_bad_arguments_and_missing_file(tmp_path, capsys):
    from dzc.platesolve import platesolve

    with pytest.raises(FrameError, match="file not found"):
        platesolve(tmp_path / "missing.fits", 10, 20, fov_deg=5)
    p = _write(tmp_path / "f.fits", np.zeros((64, 64), np.float32), FOCALLEN=100.0, XPIXSZ=9.0)
    with pytest.raises(SolveError, match="--dec"):
        platesolve(p, 10, 95, fov_deg=5)
    with pytest.raises(SolveError, match="--fov-deg"):
        platesolve(p, 10, 20, fov_deg=-1)
    bad = _write(tmp_path / "badfocal.fits", np.zeros((64, 64), np.float32), FOCALLEN="long", XPIXSZ=9.0)
    with pytest.raises(FrameError, match="FOCALLEN"):
        platesolve(bad, 10, 20)
    rc = main(["platesolve", str(tmp_path / "missing.fits"), "--ra", "1", "--dec", "2", "--fov-deg", "3"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("dzc: error:") and "missing.fits" in err


@needs_realsky
def test_wrong_hint_is_refused_not_wrong(catalog):
    """A hint 41° away (beyond --max-offset-deg) must be refused, never give a wrong answer: the
    identification about the hint fails (its false-match probability is too high), the frame
    named; the right hint solves the same frame."""
    from dzc.platesolve import platesolve

    frame = REALSKY / "esa_Alt40_Azi-45.fits"
    with pytest.raises(SolveError, match=r"star identification failed: false-match probability .* too high") as ei:
        platesolve(frame, 172 + 40, 58 - 30, fov_deg=FOV_DEG, catalog=catalog)
    assert ei.value.path == str(frame)
    res = platesolve(frame, 172, 58, fov_deg=FOV_DEG, catalog=catalog)[0]
    assert _sep_deg(res["ra_deg"], res["dec_deg"], 172, 58) < 2.0


def test_write_wcs_into_missing_folder_fails_early(tmp_path, capsys):
    p = _write(tmp_path / "f.fits", np.zeros((64, 64), np.float32), FOCALLEN=100.0, XPIXSZ=9.0)
    rc = main(["platesolve", str(p), "--ra", "1", "--dec", "2", "--write-wcs", str(tmp_path / "no" / "x.fits")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "folder for --write-wcs does not exist" in err


def test_frame_epoch_from_header():
    from astropy.io import fits
    from astropy.time import Time

    from dzc.platesolve import DEFAULT_EPOCH_JYEAR, frame_epoch_jyear

    h = fits.Header()
    h["DATE-OBS"] = "2024-03-01T20:00:00"
    h["EXPTIME"] = 10.0
    warn = []
    ep, src = frame_epoch_jyear(h, "f.fits", warn)
    assert src == "DATE-OBS" and not warn
    assert ep == pytest.approx(Time("2024-03-01T20:00:05", scale="utc").tdb.jyear, abs=1e-9)
    h["DATE-AVG"] = "2024-03-01T21:00:00"
    assert frame_epoch_jyear(h, "f.fits", warn)[1] == "DATE-AVG"
    assert frame_epoch_jyear(fits.Header(), "f.fits", warn) == (DEFAULT_EPOCH_JYEAR, "default") and warn
    h = fits.Header()
    h["DATE-OBS"] = "yesterday"
    with pytest.raises(FrameError, match="DATE-OBS"):
        frame_epoch_jyear(h, "f.fits", [])


def test_library_names_stay_importable_from_the_cli_module():
    """``dzc.platesolve`` is the library; ``dzc.cli.platesolve`` imports it (users' scripts use both)."""
    import dzc.cli.platesolve as cli
    import dzc.platesolve as lib

    assert cli.platesolve is lib.platesolve and cli.frame_epoch_jyear is lib.frame_epoch_jyear
    assert cli.DEFAULT_EPOCH_JYEAR == lib.DEFAULT_EPOCH_JYEAR and cli.PLATE_MODELS == lib.PLATE_MODELS
