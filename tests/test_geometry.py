"""dzc.geometry: every sign and convention with a case whose answer is known, and round trips."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from dzc.errors import SolveError
from dzc.geometry import (ARCSEC_PER_RAD, FWHM_PER_SIGMA, RAD_PER_ARCSEC, angle_between_rad, dir_to_radec,
                          east_arc_arcsec, gnomonic, gnomonic_inverse, local_frame, lonlat_deg, radec_to_dir,
                          tangent_basis, unit, unit_from_lonlat_deg, wrap_deg)


def test_constants():
    assert ARCSEC_PER_RAD == pytest.approx(206264.80624709636, rel=1e-15)
    assert RAD_PER_ARCSEC * ARCSEC_PER_RAD == pytest.approx(1.0, rel=1e-15)
    assert RAD_PER_ARCSEC == math.radians(1.0 / 3600.0)
    assert FWHM_PER_SIGMA == pytest.approx(2.3548200450309493, rel=1e-15)


def test_lonlat_known_directions():
    assert lonlat_deg(np.array([1.0, 0.0, 0.0])) == (0.0, 0.0)
    assert lonlat_deg(np.array([0.0, 2.0, 0.0])) == (90.0, 0.0)           # any length; east is +y
    assert lonlat_deg(np.array([-1.0, -0.0, 0.0]))[0] == 180.0              # (−180, 180]
    assert lonlat_deg(np.array([0.0, 0.0, 1.0]))[1] == 90.0
    lon, lat = lonlat_deg(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -3.0]]))  # arrays for arrays
    assert isinstance(lon, np.ndarray) and lon.tolist() == [-90.0, 0.0] and lat.tolist() == [0.0, -90.0]
    assert isinstance(lonlat_deg(np.array([1.0, 1.0, 1.0]))[0], float)     # floats for one vector


@settings(max_examples=200, deadline=None)
@given(st.floats(-179.999, 180.0), st.floats(-89.999, 89.999))
def test_lonlat_round_trip(lon, lat):
    v = unit_from_lonlat_deg(lon, lat)
    assert np.linalg.norm(v) == pytest.approx(1.0, abs=1e-15)
    lo, la = lonlat_deg(v)
    assert abs(wrap_deg(lo - lon)) < 1e-9 and abs(la - lat) < 1e-9


def test_local_frame_is_east_north_up():
    e, n, u = local_frame(0.0, 0.0)
    np.testing.assert_allclose(e, [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(n, [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(u, [1, 0, 0], atol=1e-15)
    e, n, u = local_frame(52.0, 9.7)                         # right-handed: e × n = u
    np.testing.assert_allclose(np.cross(e, n), u, atol=1e-15)
    c, e1, e2 = tangent_basis(u)
    np.testing.assert_allclose(e1, e, atol=1e-15)
    np.testing.assert_allclose(e2, n, atol=1e-15)


def test_tangent_basis_at_the_pole_and_bad_input():
    c, e1, e2 = tangent_basis([0.0, 0.0, 5.0])
    np.testing.assert_allclose(c, [0, 0, 1])
    np.testing.assert_allclose(e1, [0, 1, 0])
    with pytest.raises(SolveError, match="not a direction"):
        tangent_basis([0.0, 0.0, 0.0])
    with pytest.raises(SolveError, match="not a direction"):
        tangent_basis([np.nan, 0.0, 1.0])


def test_gnomonic_signs_and_inverse():
    centre = unit_from_lonlat_deg(30.0, 45.0)
    east = unit_from_lonlat_deg(30.0 + 1.0 / 3600.0 / math.cos(math.radians(45.0)), 45.0)
    north = unit_from_lonlat_deg(30.0, 45.0 + 1.0 / 3600.0)
    (x_e, y_e), (x_n, y_n) = gnomonic(np.stack([east, north]), centre)[0] * ARCSEC_PER_RAD
    assert x_e == pytest.approx(1.0, rel=1e-6) and abs(y_e) < 1e-5       # east is +ξ
    assert y_n == pytest.approx(1.0, rel=1e-6) and abs(x_n) < 1e-9       # north is +η
    behind = gnomonic(-centre[None, :], centre)
    assert not behind[1][0] and np.isnan(behind[0]).all()
    back = gnomonic_inverse(gnomonic(np.stack([east, north]), centre)[0], centre)
    np.testing.assert_allclose(back, np.stack([east, north]), atol=1e-15)


def test_radec_and_angles():
    d = radec_to_dir([350.0, 10.0], [-20.0, 89.0])
    ra, dec = dir_to_radec(d * 3.0)
    np.testing.assert_allclose(ra, [350.0, 10.0], atol=1e-12)
    np.testing.assert_allclose(dec, [-20.0, 89.0], atol=1e-12)
    a, b = radec_to_dir(10.0, 0.0), radec_to_dir(10.0, 1e-3 / 3600.0)  # 1 mas: still exact
    assert angle_between_rad(a, b) * ARCSEC_PER_RAD == pytest.approx(1e-3, rel=1e-6)
    np.testing.assert_allclose(unit([[3.0, 4.0, 0.0]]), [[0.6, 0.8, 0.0]])


def test_wrap_and_east_arc():
    assert wrap_deg(190.0) == -170.0 and wrap_deg(-190.0) == 170.0 and wrap_deg(180.0) == -180.0
    np.testing.assert_allclose(wrap_deg(np.array([359.0, -359.0, 0.5])), [-1.0, 1.0, 0.5])
    # across the date line: 1″ east of 179.9997…° is east-positive
    lon0 = 180.0 - 0.5 / 3600.0
    assert east_arc_arcsec(-180.0 + 0.5 / 3600.0, lon0, 0.0) == pytest.approx(1.0, rel=1e-9)
    assert east_arc_arcsec(10.0, 10.0 + 2.0 / 3600.0, 60.0) == pytest.approx(-1.0, rel=1e-9)  # cos 60° = ½
