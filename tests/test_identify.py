"""Local star identification (dzc.identify) on synthetic skies: any rotation, either parity,
30 % spurious detections, half the stars lost to cloud, approximate centre off by up to the
field size, ±5 % scale error; refusal of random data; bad input.

The skies are projected with astropy.wcs (a TAN projection with a CD matrix), and the sphere
geometry (directions, tangent axes, angles) is written here in closed form: nothing of
dzc.plate's own projection, so a mistake shared by dzc.plate and dzc.identify would show."""
import math

import numpy as np
import pytest

from dzc.errors import SolveError
from dzc.identify import identify
from sphere import angle as _angle, east_north as _east_north, radec as _radec, tan_wcs, vec as _vec  # written apart from dzc


def _rotate(axis, v, ang):
    axis = axis / np.linalg.norm(axis)
    return v * math.cos(ang) + np.cross(axis, v) * math.sin(ang) + axis * (axis @ v) * (1 - math.cos(ang))


def wcs_pixels(dirs, center, A, cpx):
    """Pixels (origin 0) of the directions through astropy's TAN WCS: CRVAL the tangent point,
    CRPIX the centre pixel (FITS: + 1), CD = A (rad/px → deg/px), i.e. (ξ east, η north) =
    A·(pixel − centre)."""
    w = tan_wcs(center, A, cpx)
    ra, dec = _radec(dirs)
    return np.column_stack(w.all_world2pix(ra, dec, 0))


def make_sky(rng, *, nx=1024, ny=1024, scale_arcsec=10.0, offset_fields=0.0, spurious=0.0, lost=0.0,
             n_ref=3000, n_img_max=200, rot_deg=None, parity=None, noise_px=0.1):
    """A synthetic frame: reference stars uniform in a cone around the approximate centre
    (magnitudes with log N ∝ 0.4 m), the image of the brightest of them in the field (astropy's
    TAN WCS), cloud losses, spurious detections (mostly faint, a few bright hot pixels)."""
    s = math.radians(scale_arcsec / 3600)
    field = max(nx, ny) * s
    c_true = _vec(rng.uniform(0, 360), rng.uniform(-75, 80))
    e1, e2 = _east_north(c_true)
    ph = rng.uniform(0, 2 * math.pi)
    offset = offset_fields * field
    c_apx = _rotate(math.cos(ph) * e1 + math.sin(ph) * e2, c_true, offset)
    R = (offset + 0.5 * math.hypot(nx, ny) * s) * 1.3
    cosr = rng.uniform(math.cos(R), 1, n_ref)
    phi = rng.uniform(0, 2 * math.pi, n_ref)
    a1, a2 = _east_north(c_apx)
    sinr = np.sqrt(1 - cosr**2)
    dirs = cosr[:, None] * c_apx + sinr[:, None] * (np.cos(phi)[:, None] * a1 + np.sin(phi)[:, None] * a2)
    mag = 10 + 2.5 * np.log10(rng.uniform(0, 1, n_ref))
    th = math.radians(rng.uniform(0, 360) if rot_deg is None else rot_deg)
    par = int(rng.choice([1, -1])) if parity is None else parity
    A = s * np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]]) @ np.diag([1.0, -par])
    cpx = np.array([(nx - 1) / 2, (ny - 1) / 2])
    front = dirs @ c_true > 1e-9
    xy = np.where(front[:, None], wcs_pixels(dirs, c_true, A, cpx), np.nan)
    with np.errstate(invalid="ignore"):
        inside = front & (xy[:, 0] >= 0) & (xy[:, 0] <= nx - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= ny - 1)
    idx = np.flatnonzero(inside)
    idx = idx[np.argsort(mag[idx])][:n_img_max]
    if lost:
        idx = idx[rng.uniform(0, 1, len(idx)) >= lost]
    flux = 10 ** (-0.4 * (mag[idx] - 10)) * rng.lognormal(0, 0.2, len(idx))
    pos = xy[idx] + rng.normal(0, noise_px, (len(idx), 2))
    nsp = int(round(spurious * len(idx) / (1 - spurious)))
    sp = rng.uniform([0, 0], [nx - 1, ny - 1], (nsp, 2))
    hot = rng.uniform(0, 1, nsp) < 0.05
    spf = np.where(hot, rng.uniform(0.5, 5, nsp) * flux.max(), rng.uniform(0, 1, nsp) * flux.min())
    perm = rng.permutation(len(idx) + nsp)
    return dict(xy=np.vstack([pos, sp])[perm], flux=np.concatenate([flux, spf])[perm],
                truth=np.concatenate([idx, -np.ones(nsp, int)])[perm], dirs=dirs, mag=mag, c_apx=c_apx,
                c_true=c_true, scale=s, cpx=cpx, shape=(ny, nx), parity=par, A=A, field=field, offset=offset)


def test_wcs_sky_is_a_gnomonic_projection_with_east_along_the_first_cd_row():
    """The sky generator's conventions, checked in closed form: a star 100″ east of the tangent
    point (increasing RA) lands where A⁻¹·(ξ, η) = A⁻¹·(tan 100″, 0) says; one 100″ north
    at A⁻¹·(0, tan 100″); pixel origin 0 at the centre pixel."""
    s = math.radians(10.0 / 3600)
    th = math.radians(30.0)
    A = s * np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]]) @ np.diag([1.0, -1.0])
    c = _vec(123.0, 41.0)
    e, n = _east_north(c)
    d = math.radians(100.0 / 3600)
    dirs = np.array([c, math.cos(d) * c + math.sin(d) * e, math.cos(d) * c + math.sin(d) * n])
    cpx = np.array([511.5, 511.5])
    xy = wcs_pixels(dirs, c, A, cpx)
    want = cpx + np.linalg.solve(A, np.array([[0.0, 0.0], [math.tan(d), 0.0], [0.0, math.tan(d)]]).T).T
    assert np.abs(xy - want).max() < 1e-6


def _identify(sky, scale_factor=1.0, max_offset=None, **kw):
    return identify(sky["xy"], sky["flux"], sky["dirs"], sky["mag"], center_dir=sky["c_apx"],
                    scale_rad_per_px=sky["scale"] * scale_factor, center_px=sky["cpx"],
                    max_offset_rad=sky["offset"] * 1.2 + 0.1 * sky["field"] if max_offset is None else max_offset,
                    shape=sky["shape"], **kw)


CASES = [  # (offset in fields, spurious, lost, scale error)
    (0.0, 0.0, 0.0, 1.00), (0.3, 0.3, 0.0, 1.05), (0.5, 0.0, 0.5, 0.95), (1.0, 0.0, 0.0, 1.00),
    (1.0, 0.3, 0.0, 1.03), (0.7, 0.3, 0.5, 1.00), (0.2, 0.3, 0.5, 0.96), (1.0, 0.3, 0.5, 1.00),
]


@pytest.mark.parametrize("seed", range(2))
@pytest.mark.parametrize("offset,spurious,lost,scale_factor", CASES)
def test_identifies_hard_cases(seed, offset, spurious, lost, scale_factor):
    rng = np.random.default_rng(1000 * seed + int(100 * offset + 10 * spurious + 5 * lost + 100 * scale_factor))
    sky = make_sky(rng, offset_fields=offset, spurious=spurious, lost=lost)
    res = _identify(sky, scale_factor)
    assert res.ok, res.reason
    n_true = int(np.count_nonzero(sky["truth"] >= 0))
    wrong = int(np.count_nonzero(sky["truth"][res.img_idx] != res.ref_idx))
    assert wrong <= max(1, 0.02 * res.n_matched)
    assert res.n_matched >= 0.9 * n_true
    assert res.log10_false_match_probability < -20
    assert 0.5 < res.score <= 1.0
    tf = res.transform
    assert tf.parity == sky["parity"]
    A = sky["A"]
    rot_true = math.degrees(math.atan2(A[0, 1], A[1, 1])) % 360
    assert abs((tf.rotation_deg - rot_true + 180) % 360 - 180) < 0.05
    assert tf.scale_arcsec_per_px == pytest.approx(10.0, rel=1e-3)
    # the direction of the centre pixel is found to a fraction of a pixel
    assert _angle(tf.center_dir, sky["c_true"]) < 0.2 * sky["scale"]
    assert len(set(res.ref_idx.tolist())) == res.n_matched  # one-to-one


def test_rectangular_sensor_both_parities():
    for parity in (1, -1):
        rng = np.random.default_rng(42 + parity)
        sky = make_sky(rng, nx=1024, ny=512, offset_fields=0.5, parity=parity, spurious=0.2)
        res = _identify(sky)
        assert res.ok and res.transform.parity == parity


def test_refuses_unrelated_reference_stars():
    rng = np.random.default_rng(5)
    sky = make_sky(rng, offset_fields=0.5)
    other = make_sky(np.random.default_rng(6), offset_fields=0.5)
    # the image of one sky against the catalogue of another, placed at the same centre
    sky2 = dict(sky, dirs=other["dirs"], mag=other["mag"], c_apx=other["c_apx"])
    res = _identify(sky2)
    assert not res.ok
    assert res.reason
    assert res.log10_false_match_probability > -9 or res.n_matched < 8


def test_refuses_when_centre_beyond_search_radius():
    rng = np.random.default_rng(8)
    sky = make_sky(rng, offset_fields=2.0)
    res = _identify(sky, max_offset=0.2 * sky["field"])
    assert not res.ok


def test_too_few_stars_and_empty_reference():
    rng = np.random.default_rng(9)
    sky = make_sky(rng)
    res = identify(sky["xy"][:3], sky["flux"][:3], sky["dirs"], sky["mag"], center_dir=sky["c_apx"],
                   scale_rad_per_px=sky["scale"], center_px=sky["cpx"], max_offset_rad=0.01)
    assert not res.ok and "only 3 image stars" in res.reason
    far = -sky["c_apx"]
    res = identify(sky["xy"], sky["flux"], sky["dirs"], sky["mag"], center_dir=far,
                   scale_rad_per_px=sky["scale"], center_px=sky["cpx"], max_offset_rad=0.01)
    assert not res.ok and "reference stars" in res.reason


def test_summary_keys():
    rng = np.random.default_rng(10)
    res = _identify(make_sky(rng))
    s = res.summary()
    for key in ("matches", "false_match_probability", "score", "log10_false_match_probability"):
        assert key in s
    assert s["false_match_probability"] < 1e-20


def test_bad_input():
    rng = np.random.default_rng(11)
    sky = make_sky(rng)
    kw = dict(center_dir=sky["c_apx"], scale_rad_per_px=sky["scale"], center_px=sky["cpx"], max_offset_rad=0.01)
    with pytest.raises(SolveError, match="shape"):
        identify(sky["xy"][:, 0], sky["flux"], sky["dirs"], sky["mag"], **kw)
    with pytest.raises(SolveError, match="weights_or_flux"):
        identify(sky["xy"], sky["flux"][:5], sky["dirs"], sky["mag"], **kw)
    with pytest.raises(SolveError, match="reference directions"):
        identify(sky["xy"], sky["flux"], sky["dirs"][:, :2], sky["mag"], **kw)
    with pytest.raises(SolveError, match="NaN"):
        identify(sky["xy"] * np.nan, sky["flux"], sky["dirs"], sky["mag"], **kw)
    with pytest.raises(SolveError, match="scale_rad_per_px"):
        identify(sky["xy"], sky["flux"], sky["dirs"], sky["mag"], **dict(kw, scale_rad_per_px=-1.0))
    with pytest.raises(SolveError, match="center_dir"):
        identify(sky["xy"], sky["flux"], sky["dirs"], sky["mag"], **dict(kw, center_dir=[0, 0, 0]))
    with pytest.raises(SolveError, match="max_offset_rad"):
        identify(sky["xy"], sky["flux"], sky["dirs"], sky["mag"], **dict(kw, max_offset_rad=float("nan")))


hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=12, deadline=None, derandomize=True)
@given(rot=st.floats(0, 360), parity=st.sampled_from([1, -1]), offset=st.floats(0, 1.0),
       spurious=st.sampled_from([0.0, 0.3]), lost=st.sampled_from([0.0, 0.5]), seed=st.integers(0, 2**31))
def test_property_any_rotation_parity_offset(rot, parity, offset, spurious, lost, seed):
    sky = make_sky(np.random.default_rng(seed), rot_deg=rot, parity=parity, offset_fields=offset,
                   spurious=spurious, lost=lost, nx=768, ny=512)
    res = _identify(sky)
    assert res.ok, res.reason
    assert res.transform.parity == parity
    wrong = int(np.count_nonzero(sky["truth"][res.img_idx] != res.ref_idx))
    assert wrong <= max(1, 0.02 * res.n_matched)
    assert _angle(res.transform.center_dir, sky["c_true"]) < 0.2 * sky["scale"]
