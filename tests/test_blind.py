"""Blind identification (dzc.blind): frames anywhere on the sky, any rotation, both parities,
spurious and missing stars, ±2 % scale; refusal of random points and of too few stars; the
index cache (reuse, corrupt file rebuilt)."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest

import dzc.blind as blind
from dzc.blind import BlindIndex, blind_identify, index_radius_for_field_deg
from dzc.catalog import Catalog
from dzc.errors import SolveError
from dzc.geometry import ARCSEC_PER_RAD, angle_between_rad, gnomonic, radec_to_dir


def random_direction(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def make_field(rng, stars, *, nx=4096, ny=None, scale_arcsec=3.09, c_true=None, rot_deg=None, parity=None,
               scale_error=None, noise_px=0.3, drop=0.2, spurious=0.3, spurious_bright=0.1, mag_noise=0.2,
               max_stars=None):
    """A synthetic star list of a frame from catalogue records ``stars`` (CATALOG_DTYPE).

    The true scale is the nominal × (1 + ``scale_error``) (default uniform ±2 %); ``drop`` of
    the stars are lost; ``spurious`` is the fraction of spurious points in the final list, of
    which ``spurious_bright`` have a flux like a star's (the rest are fainter than all stars).
    Returns a dict with xy, flux, truth (catalogue row or −1), the true centre direction and
    orientation, and the nominal scale (rad/px).
    """
    ny = nx if ny is None else ny
    s_nom = math.radians(scale_arcsec / 3600.0)
    err = rng.uniform(-0.02, 0.02) if scale_error is None else scale_error
    s = s_nom * (1 + err)
    c = random_direction(rng) if c_true is None else np.asarray(c_true, float)
    th = math.radians(rng.uniform(0, 360) if rot_deg is None else rot_deg)
    par = int(rng.choice([1, -1])) if parity is None else int(parity)
    A = s * np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]]) @ np.diag([1.0, -par])
    dirs = radec_to_dir(stars["ra_deg"], stars["dec_deg"])
    r = 0.5 * math.hypot(nx, ny) * s * 1.05
    near = np.flatnonzero(dirs @ c >= math.cos(r))
    zeta, _ = gnomonic(dirs[near], c)
    cpx = np.array([(nx - 1) / 2, (ny - 1) / 2])
    xy = np.linalg.solve(A, zeta.T).T + cpx
    inside = (xy[:, 0] >= 0) & (xy[:, 0] <= nx - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= ny - 1)
    rows, xy = near[inside], xy[inside]
    mag = np.asarray(stars["mag"], float)[rows]
    keep = rng.uniform(size=len(rows)) >= drop
    rows, xy, mag = rows[keep], xy[keep], mag[keep]
    if max_stars is not None:
        o = np.argsort(mag)[:max_stars]
        rows, xy, mag = rows[o], xy[o], mag[o]
    xy = xy + rng.normal(0, noise_px, xy.shape)
    flux = 10 ** (-0.4 * (mag - 10)) * rng.lognormal(0, mag_noise * 0.921, len(mag))
    nsp = int(round(spurious * len(rows) / (1 - spurious))) if spurious < 1 else 0
    sp = rng.uniform([0, 0], [nx - 1, ny - 1], (nsp, 2))
    bright = rng.uniform(size=nsp) < spurious_bright
    fmin = flux.min() if len(flux) else 1.0
    spf = np.where(bright, rng.choice(flux, nsp) if len(flux) else 1.0, rng.uniform(0.05, 1, nsp) * fmin)
    perm = rng.permutation(len(rows) + nsp)
    return dict(xy=np.vstack([xy, sp])[perm], flux=np.concatenate([flux, spf])[perm],
                truth=np.concatenate([rows, -np.ones(nsp, int)])[perm], c_true=c, rot_deg=math.degrees(th) % 360,
                parity=par, scale=s_nom, true_scale=s, cpx=cpx, shape=(ny, nx))


# --------------------------------------------------------------------------- the tests

REGION = (83.0, -5.0, 14.0)  # Orion: a regional index (fast to build) over dense and sparse sky


@pytest.fixture(scope="module")
def cat():
    return Catalog.open()


@pytest.fixture(scope="module")
def region_index(cat):
    idx = BlindIndex.build(cat, radius_deg=index_radius_for_field_deg(3.5), region=REGION)
    # warm up: the first call in a fresh environment compiles the numba kernels (cached)
    f = make_field(np.random.default_rng(0), cat.stars, c_true=radec_to_dir(REGION[0], REGION[1]))
    blind_identify(f["xy"], f["flux"], scale_rad_per_px=f["scale"], center_px=f["cpx"], shape=f["shape"],
                   catalog=cat, index=idx)
    return idx


def expected_rotation_deg(f):
    """Position angle of +y for make_field's orientation (see dzc.plate's conventions)."""
    th = math.radians(f["rot_deg"])
    par = f["parity"]
    return math.degrees(math.atan2(par * math.sin(th), -par * math.cos(th))) % 360.0


def check_truth(res, f, tol_arcsec=10.0):
    assert res.ok, res.reason
    err = math.degrees(float(angle_between_rad(res.center_dir_icrs, f["c_true"]))) * 3600
    assert err < tol_arcsec
    assert res.parity == f["parity"]
    d_rot = (res.rotation_deg - expected_rotation_deg(f) + 180) % 360 - 180
    assert abs(d_rot) < 0.05
    assert abs(res.scale_arcsec_per_px / (f["true_scale"] * ARCSEC_PER_RAD) - 1) < 0.002
    assert res.log10_false_match_probability <= -9
    # the pairs: image stars that are real are matched to their own catalogue row
    truth = f["truth"][res.img_idx]
    real = truth >= 0
    assert np.mean(truth[real] == res.catalog_row[real]) > 0.95
    assert np.count_nonzero(truth < 0) <= 0.02 * len(truth) + 1
    return err


def near_region_direction(rng, margin_deg):
    c = radec_to_dir(REGION[0], REGION[1])
    while True:
        v = random_direction(rng)
        if math.degrees(math.acos(np.clip(v @ c, -1, 1))) <= REGION[2] - margin_deg:
            return v


@pytest.mark.parametrize("nx,scale_arcsec", [(4096, 3.09), (1024, 12.36)])
def test_regional_fields_any_rotation_both_parities(cat, region_index, nx, scale_arcsec):
    rng = np.random.default_rng(12 + nx)
    for k in range(16):
        f = make_field(rng, cat.stars, nx=nx, scale_arcsec=scale_arcsec, c_true=near_region_direction(rng, 2.6),
                       parity=(1, -1)[k % 2])
        res = blind_identify(f["xy"], f["flux"], scale_rad_per_px=f["scale"], center_px=f["cpx"],
                             shape=f["shape"], catalog=cat, index=region_index)
        check_truth(res, f)   # (the time per frame is a benchmark figure: benchmarks/bench_blind.py)
        assert abs(res.ra_deg - math.degrees(math.atan2(res.center_dir_icrs[1], res.center_dir_icrs[0])) % 360) < 1e-9


def test_default_catalogue_whole_sky(cat):
    """The real embedded catalogue and its cached whole-sky index, 3.5° field, both sensors."""
    idx = BlindIndex.open(cat, fov_deg=3.5)
    assert idx.region is None and idx.path is not None and idx.path.exists()
    rng = np.random.default_rng(2026)
    for k in range(24):
        nx, sc = ((4096, 3.09), (1024, 12.36))[k % 2]
        f = make_field(rng, cat.stars, nx=nx, scale_arcsec=sc, spurious_bright=(0.1, 1.0)[(k // 2) % 2])
        res = blind_identify(f["xy"], f["flux"], scale_rad_per_px=f["scale"], center_px=f["cpx"],
                             shape=f["shape"], epoch_jyear=2016.0)
        check_truth(res, f)


def test_random_points_are_refused(cat):
    idx = BlindIndex.open(cat, fov_deg=3.5)
    rng = np.random.default_rng(5)
    for n in (30, 150, 400):
        xy = rng.uniform(0, 4095, (n, 2))
        flux = rng.lognormal(0, 1.5, n)
        res = blind_identify(xy, flux, scale_rad_per_px=math.radians(3.09 / 3600), center_px=(2047.5, 2047.5),
                             shape=(4096, 4096), catalog=cat, index=idx)
        assert not res.ok
        assert res.reason and "\n" not in res.reason
        assert len(res.img_idx) == 0


def test_shuffled_star_list_is_refused(cat, region_index):
    """Real star fluxes and counts, but positions scrambled: no confident wrong answer."""
    rng = np.random.default_rng(8)
    f = make_field(rng, cat.stars, c_true=near_region_direction(rng, 2.6))
    xy = rng.uniform(0, 4095, f["xy"].shape)
    res = blind_identify(xy, f["flux"], scale_rad_per_px=f["scale"], center_px=f["cpx"], shape=f["shape"],
                         catalog=cat, index=region_index)
    assert not res.ok


def test_too_few_stars(cat, region_index):
    rng = np.random.default_rng(3)
    res = blind_identify(rng.uniform(0, 4095, (5, 2)), np.ones(5), scale_rad_per_px=1.5e-5,
                         center_px=(2047.5, 2047.5), shape=(4096, 4096), catalog=cat, index=region_index)
    assert not res.ok and "only 5 image stars" in res.reason
    # stars only near the corners: none inside the index circle
    xy = np.vstack([rng.uniform(0, 100, (10, 2)), rng.uniform(3995, 4095, (10, 2))])
    res = blind_identify(xy, np.ones(20), scale_rad_per_px=1.5e-5, center_px=(2047.5, 2047.5),
                         shape=(4096, 4096), catalog=cat, index=region_index)
    assert not res.ok and "within" in res.reason


def test_bad_input(cat, region_index):
    kw = dict(scale_rad_per_px=1.5e-5, center_px=(2047.5, 2047.5), shape=(4096, 4096), catalog=cat,
              index=region_index)
    with pytest.raises(SolveError):
        blind_identify(np.zeros((10, 3)), np.ones(10), **kw)
    with pytest.raises(SolveError):
        blind_identify(np.full((10, 2), np.nan), np.ones(10), **kw)
    with pytest.raises(SolveError):
        blind_identify(np.zeros((10, 2)), np.ones(9), **kw)
    with pytest.raises(SolveError):
        blind_identify(np.zeros((10, 2)), np.ones(10), **{**kw, "scale_rad_per_px": -1.0})
    with pytest.raises(SolveError):  # the index bucket does not fit a 1.7° frame
        blind_identify(np.zeros((10, 2)), np.ones(10), **{**kw, "shape": (2000, 2000)})


def test_wide_field_8deg(cat):
    """The index is parametrised by the field: an 8° frame (1024 px × 28"/px)."""
    region = (250.0, 40.0, 25.0)
    idx = BlindIndex.build(cat, radius_deg=index_radius_for_field_deg(8.0), region=region)
    rng = np.random.default_rng(81)
    c0 = radec_to_dir(region[0], region[1])
    for k in range(6):
        while True:
            c = random_direction(rng)
            if math.degrees(math.acos(np.clip(c @ c0, -1, 1))) < region[2] - 6:
                break
        f = make_field(rng, cat.stars, nx=1024, scale_arcsec=28.1, c_true=c, parity=(1, -1)[k % 2], max_stars=400)
        res = blind_identify(f["xy"], f["flux"], scale_rad_per_px=f["scale"], center_px=f["cpx"],
                             shape=f["shape"], catalog=cat, index=idx)
        check_truth(res, f, tol_arcsec=30.0)


def test_index_is_deterministic(cat):
    a = BlindIndex.build(cat, radius_deg=1.6818, region=(10.0, 60.0, 4.0))
    b = BlindIndex.build(cat, radius_deg=1.6818, region=(10.0, 60.0, 4.0))
    assert a.n_patterns > 1000
    assert np.array_equal(a.patterns, b.patterns) and np.array_equal(a.star_rows, b.star_rows)
    assert np.array_equal(a.bucket_starts, b.bucket_starts)


def test_cache_reused_and_corrupt_file_rebuilt(cat, tmp_path, monkeypatch):
    monkeypatch.setenv("DZC_CACHE_DIR", str(tmp_path))
    region = (200.0, -30.0, 6.0)
    a = BlindIndex.open(cat, radius_deg=1.6818, region=region)
    path = a.path
    assert path.parent == tmp_path and path.name.startswith("dzc-blind-") and path.name.endswith(".npz")
    assert a.catalog_digest in path.name and "-r1682-" in path.name
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []
    # a fresh process: nothing loaded yet; the file is read, not built again (not timed: the
    # machine's load decides timings)
    blind._LOADED.clear()
    mtime = path.stat().st_mtime_ns
    b = BlindIndex.open(cat, radius_deg=1.6818, region=region)
    assert path.stat().st_mtime_ns == mtime
    assert np.array_equal(a.patterns, b.patterns) and b.n_patterns == a.n_patterns
    assert BlindIndex.open(cat, radius_deg=1.6818, region=region) is b  # in-process reuse
    # corrupt it: garbage, then truncated
    for damage in (lambda p: p.write_bytes(b"not an index"), lambda p: p.write_bytes(p.read_bytes()[:-5000]),
                   lambda p: p.write_bytes(bytes(len(p.read_bytes())))):
        good = path.read_bytes()
        damage(path)
        blind._LOADED.clear()
        c = BlindIndex.open(cat, radius_deg=1.6818, region=region)
        assert np.array_equal(c.patterns, a.patterns)
        assert BlindIndex.load(path).n_patterns == a.n_patterns  # the file was rewritten
        assert path.read_bytes() == good or BlindIndex.load(path).n_patterns == a.n_patterns
    # different parameters → a different file
    d = BlindIndex.open(cat, radius_deg=1.6818, region=region, stars_per_field=6)
    assert d.path != path and d.n_patterns < a.n_patterns


def test_index_of_another_catalogue_is_separate(tmp_path, monkeypatch):
    """A user catalogue gets its own index (the name carries the catalogue's content hash)."""
    from dzc.catalog import CATALOG_DTYPE, write_store

    monkeypatch.setenv("DZC_CACHE_DIR", str(tmp_path))
    rng = np.random.default_rng(1)
    n = 3000
    c = radec_to_dir(30.0, 20.0)
    v = c + rng.normal(0, 0.08, (n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    stars = np.zeros(n, CATALOG_DTYPE)
    stars["catalog_id"] = np.arange(1, n + 1)
    stars["ra_deg"] = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 360
    stars["dec_deg"] = np.degrees(np.arcsin(v[:, 2]))
    stars["mag"] = 10 + 2.5 * np.log10(rng.uniform(0, 1, n))
    stars["ref_epoch_jyear"] = 2016.0
    store = write_store(tmp_path / "mine.dzcat", stars, {"name": "mine"})
    mine = Catalog.open(store)
    idx = BlindIndex.open(mine, radius_deg=1.6818, region=(30.0, 20.0, 5.0))
    assert idx.catalog_name == "mine" and idx.n_patterns > 0
    f = make_field(rng, mine.stars, c_true=c, spurious=0.1)
    res = blind_identify(f["xy"], f["flux"], scale_rad_per_px=f["scale"], center_px=f["cpx"], shape=f["shape"],
                         catalog=mine, index=idx)
    check_truth(res, f)
    assert os.path.basename(str(idx.path)) != os.path.basename(str(BlindIndex.cache_path(
        None, radius_deg=1.6818, region=(30.0, 20.0, 5.0))))
