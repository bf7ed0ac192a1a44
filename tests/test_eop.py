"""Earth orientation: offline tables, predicted flag, refusal beyond the table, user files."""
from __future__ import annotations

import astropy.units as u
import numpy as np
import pytest
from astropy.time import Time

from dzc.eop import EarthOrientation, default_earth_orientation
from dzc.errors import EOPError


def test_bundled_table_values():
    eo = default_earth_orientation()
    assert "astropy-iers-data" in eo.source
    e = eo.at(Time("2020-06-01T00:00:00", scale="utc"))
    # IERS Bulletin B: UT1-UTC on 2020-06-01 was -0.2547 s; |xp|, |yp| < 0.6"
    assert abs(e.dut1_s - (-0.2547)) < 0.002
    assert isinstance(e.dut1_s, float)
    assert abs(e.xp_rad) < 3e-6 and abs(e.yp_rad) < 3e-6 and (e.xp_rad, e.yp_rad) != (0.0, 0.0)
    assert e.predicted is False and e.extrapolated is False


def test_arrays_and_predicted_flag():
    eo = default_earth_orientation()
    assert eo.predicted_from is not None and eo.predicted_from < eo.last_date
    t_pred = eo.predicted_from + 30 * u.day
    e = eo.at(Time([Time("2019-01-01").utc, t_pred.utc]))
    assert e.dut1_s.shape == (2,) and e.predicted is True
    assert eo.at(Time("2019-01-01")).predicted is False


def test_refuses_beyond_the_table():
    eo = EarthOrientation()
    late = eo.last_date + 40 * u.day
    with pytest.raises(EOPError) as exc:
        eo.at(late)
    msg = str(exc.value)
    assert eo.last_date.iso[:10] in msg and "--allow-eop-extrapolation" in msg and "\n" not in msg
    with pytest.raises(EOPError, match="beyond"):  # one late epoch in an array is enough
        eo.at(Time([Time("2020-01-01").utc, late.utc]))
    with pytest.raises(EOPError, match="before"):
        eo.at(Time("1960-01-01"))
    ex = EarthOrientation(allow_extrapolation=True).at(late)
    last = eo.at(eo.last_date - 1 * u.s)
    assert ex.extrapolated and ex.predicted and "extrapolated" in ex.source
    assert ex.dut1_s == pytest.approx(last.dut1_s, abs=1e-6)


def test_user_finals_file(tmp_path):
    from astropy.utils.iers import IERS_A_FILE

    lines = [ln for ln in open(IERS_A_FILE) if 61100 <= int(ln[7:12]) <= 61400]
    f = tmp_path / "finals2000A.data"
    f.write_text("".join(lines))
    eo = EarthOrientation(f)
    assert "finals2000A.data" in eo.source
    ref = default_earth_orientation().at(Time("2026-05-01T12:00:00"))
    mine = eo.at(Time("2026-05-01T12:00:00"))
    assert mine.dut1_s == pytest.approx(ref.dut1_s, abs=1e-6)
    assert mine.xp_rad == pytest.approx(ref.xp_rad, abs=1e-12)
    with pytest.raises(EOPError, match="finals2000A.data: epoch .* beyond the end .* \\(2026-12"):
        eo.at(Time("2027-01-15"))


def test_bad_user_files(tmp_path):
    with pytest.raises(EOPError, match="nothere.all: EOP file not found"):
        EarthOrientation(tmp_path / "nothere.all")
    bad = tmp_path / "bad.all"
    bad.write_text("this is not an IERS table\n" * 5)
    with pytest.raises(EOPError, match="bad.all: not a readable IERS finals2000A file"):
        EarthOrientation(bad)
    with pytest.raises(EOPError, match="is a folder"):
        EarthOrientation(tmp_path)


def test_a_parsed_table_is_cached_and_a_bad_cache_is_parsed_again(tmp_path, monkeypatch):
    """The finals2000A text is parsed once (astropy.io.ascii, ~0.5-1 s) and its table kept in
    $DZC_CACHE_DIR/eop; a later process loads the pickle, with the same values; a damaged cache
    file is ignored."""
    import dzc.eop as E
    from astropy.utils import iers

    monkeypatch.setenv("DZC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(E, "_TABLES", {})
    t = Time(["2021-06-01T00:00:00", "2024-03-01T12:00:00"], scale="utc")
    first = EarthOrientation(iers.IERS_A_FILE).at(t)
    cached = list((tmp_path / "cache" / "eop").glob("*.pickle"))
    assert len(cached) == 1
    monkeypatch.setattr(E, "_TABLES", {})
    monkeypatch.setattr(iers.IERS_A, "open", classmethod(lambda cls, *a, **k: pytest.fail("parsed again")))
    again = EarthOrientation(iers.IERS_A_FILE).at(t)
    assert np.array_equal(first.dut1_s, again.dut1_s) and np.array_equal(first.xp_rad, again.xp_rad)
    cached[0].write_bytes(b"not a pickle")
    monkeypatch.undo()
    monkeypatch.setenv("DZC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(E, "_TABLES", {})
    third = EarthOrientation(iers.IERS_A_FILE).at(t)
    assert np.array_equal(first.yp_rad, third.yp_rad)


def test_values_of_a_scalar_epoch_are_kept_and_equal_a_fresh_lookup():
    eo = EarthOrientation()
    t = Time("2021-03-04T05:06:07.5", scale="utc")
    first = eo.at(t)
    assert eo.at(Time(t.jd1, t.jd2, format="jd", scale="utc")) is first     # the same epoch: kept
    fresh = EarthOrientation().at(t)
    assert (first.dut1_s, first.xp_rad, first.yp_rad) == (fresh.dut1_s, fresh.xp_rad, fresh.yp_rad)
    other = eo.at(t + 1 * u.s)
    assert other is not first and other.dut1_s != first.dut1_s
    arr = eo.at(Time([t.utc, (t + 1 * u.s).utc]))                       # arrays are looked up every time
    assert np.array_equal(arr.dut1_s, [first.dut1_s, other.dut1_s])
    late = eo.last_date + 40 * u.day
    for _ in range(2):     # a refusal is not kept as an answer
        with pytest.raises(EOPError, match="beyond"):
            eo.at(late)
    eo.allow_extrapolation = True       # an extrapolated value is not kept for a table that refuses it
    assert eo.at(late).extrapolated
    eo.allow_extrapolation = False
    with pytest.raises(EOPError, match="beyond"):
        eo.at(late)
