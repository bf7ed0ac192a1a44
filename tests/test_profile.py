"""dzc profile: astrogeodetic levelling (docs/profile.md) — closed forms, σ propagation against a
Monte Carlo, refused inputs, the command line end to end, the station database variant."""
from __future__ import annotations

import csv
import json
import math
import random

import pytest
from geographiclib.geodesic import Geodesic

from dzc.cli import main
from dzc.errors import DzcError
from dzc.profile import (ARCSEC_RAD, OUTPUT_COLUMNS, ProfileStation, _levelled_N_m, level, read_stations_csv,
                         segment_geometry, sigma_N_m)

G = Geodesic.WGS84
HEADER = "station,latitude_deg,longitude_deg,xi_arcsec,eta_arcsec,sigma_xi_arcsec,sigma_eta_arcsec"


def _line(lat0, lon0, azi_deg, step_m, n):
    """n positions along the geodesic from (lat0, lon0) with azimuth azi_deg, step_m apart."""
    out = []
    for k in range(n):
        g = G.Direct(lat0, lon0, azi_deg, k * step_m)
        out.append((g["lat2"], g["lon2"]))
    return out


def _stations(pos, xi, eta, s_xi=0.1, s_eta=0.1):
    xi = xi if isinstance(xi, list) else [xi] * len(pos)
    eta = eta if isinstance(eta, list) else [eta] * len(pos)
    s_xi = s_xi if isinstance(s_xi, list) else [s_xi] * len(pos)
    s_eta = s_eta if isinstance(s_eta, list) else [s_eta] * len(pos)
    return [ProfileStation(f"S{k}", la, lo, xi[k], eta[k], s_xi[k], s_eta[k])
            for k, (la, lo) in enumerate(pos)]


def _max_err_mm(points, expected_m):
    return max(abs(p.N_m - e) for p, e in zip(points, expected_m)) * 1000.0


# ---------------------------------------------------------------------------------------------
# closed forms
# ---------------------------------------------------------------------------------------------
def test_meridian_constant_xi_closed_form():
    pos = _line(52.0, 9.7, 0.0, 2000.0, 10)
    pts = level(_stations(pos, 2.0, 7.0))
    expected = [-2.0 * ARCSEC_RAD * p.distance_m for p in pts]
    assert _max_err_mm(pts, expected) < 1e-6                       # exact up to rounding
    assert pts[-1].distance_m == pytest.approx(18000.0, abs=1e-6)
    assert pts[0].N_m == 0.0 and pts[0].azimuth_deg is None and pts[0].dN_m is None
    assert all(p.azimuth_deg == pytest.approx(0.0, abs=1e-9) for p in pts[1:])
    assert pts[-1].N_m == pytest.approx(-2.0 * ARCSEC_RAD * 18000.0, abs=1e-9)   # -0.1745 m


def test_meridian_linear_xi_trapezoid_is_exact():
    pos = _line(52.0, 9.7, 0.0, 2000.0, 10)
    a, b = 1.5, 3.0 / 18000.0                                   # ξ = a + b s (arcsec), 1.5″ -> 4.5″
    dist = [0.0] + [sum(G.Inverse(*pos[i], *pos[i + 1])["s12"] for i in range(k)) for k in range(1, 10)]
    pts = level(_stations(pos, [a + b * s for s in dist], -4.0))
    expected = [-(a * s + b * s * s / 2.0) * ARCSEC_RAD for s in dist]
    assert _max_err_mm(pts, expected) < 1e-6


def test_equator_constant_eta_closed_form():
    pos = _line(0.0, 9.7, 90.0, 2000.0, 10)                     # the geodesic is the equator
    pts = level(_stations(pos, 5.0, -3.0))
    assert all(p.azimuth_deg == pytest.approx(90.0, abs=1e-9) for p in pts[1:])
    expected = [3.0 * ARCSEC_RAD * p.distance_m for p in pts]
    assert _max_err_mm(pts, expected) < 1e-6


def test_parallel_constant_eta_with_geodesic_azimuths():
    """East-west stations on the parallel 52°: each segment's geodesic azimuths are 90° ∓ the
    small convergence; the closed form with geographiclib's azimuths agrees, and the plain
    -η s (azimuth exactly 90°) within 1 mm over 18 km."""
    pos = [(52.0, 9.7 + 0.03 * k) for k in range(10)]
    pts = level(_stations(pos, 0.0, 2.0))
    exp, n = [0.0], 0.0
    for a, b in zip(pos, pos[1:]):
        g = G.Inverse(*a, *b)
        n -= 0.5 * 2.0 * ARCSEC_RAD * (math.sin(math.radians(g["azi1"])) + math.sin(math.radians(g["azi2"]))) * g["s12"]
        exp.append(n)
    assert _max_err_mm(pts, exp) < 1e-6
    assert _max_err_mm(pts, [-2.0 * ARCSEC_RAD * p.distance_m for p in pts]) < 1.0


def test_45_degree_line_combined():
    """ξ = η = c along a 45° geodesic: ε = c (cos α + sin α) = c √2 to first order in the
    meridian convergence (its derivative vanishes at 45°), so N = -c √2 s within 1 mm."""
    pos = _line(52.0, 9.7, 45.0, 2000.0, 10)
    c = 3.0
    pts = level(_stations(pos, c, c))
    assert _max_err_mm(pts, [-c * math.sqrt(2.0) * ARCSEC_RAD * p.distance_m for p in pts]) < 1.0
    # a general ξ, η on the same line: the closed form with geographiclib's azimuths
    xi, eta = 1.2, -2.5
    pts = level(_stations(pos, xi, eta))
    exp, n = [0.0], 0.0
    for a, b in zip(pos, pos[1:]):
        g = G.Inverse(*a, *b)
        e = [xi * math.cos(math.radians(z)) + eta * math.sin(math.radians(z)) for z in (g["azi1"], g["azi2"])]
        n -= 0.5 * (e[0] + e[1]) * ARCSEC_RAD * g["s12"]
        exp.append(n)
    assert _max_err_mm(pts, exp) < 1e-6
    assert _max_err_mm(pts, [-(xi + eta) / math.sqrt(2) * ARCSEC_RAD * p.distance_m for p in pts]) < 5.0


def test_sign_geoid_rising_north():
    """A geoid rising 1 m per 100 km to the north: ξ = -dN/dy = -2.06″; northward levelling
    gives ΔN > 0 and recovers the slope."""
    slope = 1.0 / 100e3
    xi = -slope / ARCSEC_RAD
    pos = _line(47.0, 9.7, 0.0, 5000.0, 5)
    pts = level(_stations(pos, xi, 0.0))
    assert xi < 0 and all(p.dN_m > 0 for p in pts[1:])
    assert pts[-1].N_m == pytest.approx(slope * 20000.0, abs=1e-6)   # 0.2 m over 20 km
    # and southward the same geoid falls
    back = level(list(reversed(_stations(pos, xi, 0.0))))
    assert back[-1].N_m == pytest.approx(-pts[-1].N_m, abs=1e-6)


def test_model_deflections_levelled_too():
    st = _stations(_line(52.0, 9.7, 0.0, 2000.0, 4), 2.0, 0.0)
    assert all(p.model_N_m is None for p in level(st))
    for s in st:
        s.model_xi_arcsec, s.model_eta_arcsec = 1.0, 0.0
    pts = level(st)
    assert pts[-1].model_N_m == pytest.approx(pts[-1].N_m / 2.0, abs=1e-9)


# ---------------------------------------------------------------------------------------------
# σ propagation
# ---------------------------------------------------------------------------------------------
def _zigzag():
    """A profile with turning azimuths (shared stations enter segments of different directions)."""
    pos, (la, lo) = [], (50.0, 8.0)
    for k, azi in enumerate([0, 30, 80, 140, 60, 10, 100, 45, 300, 20]):
        pos.append((la, lo))
        g = G.Direct(la, lo, azi, 1500.0 + 300.0 * k)
        la, lo = g["lat2"], g["lon2"]
    s_xi = [0.05 + 0.03 * k for k in range(len(pos))]
    s_eta = [0.3 - 0.02 * k for k in range(len(pos))]
    return _stations(pos, [0.5 * k for k in range(len(pos))], -1.0, s_xi, s_eta)


def test_sigma_matches_monte_carlo():
    """The propagated σ_N against the scatter of N over perturbed ξ, η.  4000 draws (not 1000:
    with 1000 the sample σ itself scatters by 2.2 %, so 5 % is only 2.2 of its σ's and one of
    nine points fails for some seeds; with 4000 it is 4.5 σ's).  The geometry does not depend
    on ξ, η and is computed once; the levelling is the one level() uses."""
    st = _zigzag()
    pts = level(st)
    geo = segment_geometry(st)
    rng = random.Random(18)
    draws = []
    for _ in range(4000):
        xi = [s.xi_arcsec + rng.gauss(0, s.sigma_xi_arcsec) for s in st]
        eta = [s.eta_arcsec + rng.gauss(0, s.sigma_eta_arcsec) for s in st]
        draws.append(_levelled_N_m(xi, eta, geo)[1])
    worst = 0.0
    for k in range(1, len(st)):
        col = [d[k] for d in draws]
        m = sum(col) / len(col)
        sd = math.sqrt(sum((v - m) ** 2 for v in col) / (len(col) - 1))
        worst = max(worst, abs(sd / pts[k].sigma_N_m - 1))
        assert sd == pytest.approx(pts[k].sigma_N_m, rel=0.05), (k, sd, pts[k].sigma_N_m)
    assert pts[0].sigma_N_m == 0.0
    # level() uses that core
    pert = [ProfileStation(s.station, s.latitude_deg, s.longitude_deg, s.xi_arcsec + 0.1, s.eta_arcsec - 0.2, 0, 0)
            for s in st]
    core = _levelled_N_m([s.xi_arcsec for s in pert], [s.eta_arcsec for s in pert], geo)[1]
    assert [p.N_m for p in level(pert)] == pytest.approx(core, abs=1e-12)


def test_sigma_counts_the_shared_station_correlation():
    """Along a straight line, the segments' σ's added in quadrature are smaller than the σ of
    the sum: the shared stations' contributions add linearly (s/2 + s/2 = s per inner station)."""
    st = _stations(_line(52.0, 9.7, 0.0, 2000.0, 10), 0.0, 0.0, 0.2, 0.2)
    sig = sigma_N_m(st, segment_geometry(st))
    s = [g[0] for g in segment_geometry(st)]
    naive = math.sqrt(sum((si / 2) ** 2 * 2 * (0.2 * ARCSEC_RAD) ** 2 for si in s))
    exact = 0.2 * ARCSEC_RAD * math.sqrt((s[0] / 2) ** 2 + (s[-1] / 2) ** 2
                                         + sum(((a + b) / 2) ** 2 for a, b in zip(s, s[1:])))
    assert sig[-1] == pytest.approx(exact, rel=1e-12)
    assert sig[-1] > 1.3 * naive


# ---------------------------------------------------------------------------------------------
# reading and refusing
# ---------------------------------------------------------------------------------------------
def _write_csv(path, rows, header=HEADER):
    path.write_text(header + "\n" + "".join(",".join(str(v) for v in r) + "\n" for r in rows))
    return path


def _good_rows(n=5, model=False):
    rows = []
    for k, (la, lo) in enumerate(_line(52.0, 9.7, 20.0, 2000.0, n)):
        rows.append([f"P{k}", f"{la:.9f}", f"{lo:.9f}", 1.0 + 0.2 * k, -0.5, 0.1, 0.12]
                    + ([0.9 + 0.2 * k, -0.4] if model else []))
    return rows


def test_read_stations_csv_extra_columns_and_comments(tmp_path):
    p = tmp_path / "st.csv"
    rows = [r + ["note"] for r in _good_rows()]
    p.write_text("# a survey\n" + HEADER + ",remark\n" + "".join(",".join(map(str, r)) + "\n" for r in rows))
    st = read_stations_csv(p)
    assert [s.station for s in st] == ["P0", "P1", "P2", "P3", "P4"]
    assert st[0].model_xi_arcsec is None and st[1].row == 4


BAD_CSV = [
    ("missing column", HEADER.replace(",sigma_eta_arcsec", ""), lambda r: [x[:-1] for x in r], "sigma_eta_arcsec"),
    ("bad number", HEADER, lambda r: r[:2] + [r[2][:3] + ["abc"] + r[2][4:]] + r[3:], "row 4"),
    ("one station", HEADER, lambda r: r[:1], "at least 2"),
    ("duplicate position", HEADER, lambda r: r[:2] + [["dup"] + r[1][1:]] + r[2:], "same place"),
    ("latitude", HEADER, lambda r: r[:1] + [[r[1][0], "95"] + r[1][2:]] + r[2:], "row 3"),
    ("model alone", HEADER + ",model_xi_arcsec", lambda r: [x + [1.0] for x in r], "model_eta_arcsec"),
]


@pytest.mark.parametrize("what,header,mutate,word", BAD_CSV, ids=[b[0] for b in BAD_CSV])
def test_bad_inputs_refused_in_one_line(tmp_path, capsys, what, header, mutate, word):
    p = _write_csv(tmp_path / "st.csv", mutate(_good_rows()), header)
    with pytest.raises(DzcError) as exc:
        read_stations_csv(p)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(str(p)) and word in msg, msg
    out = tmp_path / "profile.csv"
    assert main(["profile", str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("dzc: error: ") and str(p) in err[0], err
    assert not out.exists()


def test_out_equal_to_input_refused(tmp_path, capsys):
    p = _write_csv(tmp_path / "st.csv", _good_rows())
    before = p.read_text()
    assert main(["profile", str(p), "--out", str(p)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("dzc: error: ") and "inputs" in err[0]
    assert main(["profile", str(p), "--out", str(tmp_path / "o.csv"), "--plot", str(p)]) == 2
    assert p.read_text() == before and not (tmp_path / "o.csv").exists()


# ---------------------------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------------------------
def test_cli_end_to_end(tmp_path, capsys):
    p = _write_csv(tmp_path / "st.csv", _good_rows(model=True), HEADER + ",model_xi_arcsec,model_eta_arcsec")
    out, png = tmp_path / "profile.csv", tmp_path / "profile.png"
    assert main(["profile", str(p), "--out", str(out), "--plot", str(png)]) == 0
    text = out.read_text()
    assert text.splitlines()[0] == ",".join(OUTPUT_COLUMNS)
    assert OUTPUT_COLUMNS == ("station", "distance_m", "azimuth_deg", "dN_m", "N_m", "sigma_N_m", "model_N_m")
    rows = list(csv.DictReader(text.splitlines()))
    assert len(rows) == 5 and rows[0]["azimuth_deg"] == "" and rows[0]["dN_m"] == "" and float(rows[0]["N_m"]) == 0
    assert float(rows[2]["azimuth_deg"]) == pytest.approx(20.0, abs=0.05) and rows[4]["model_N_m"] != ""
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()
    assert main(["profile", str(p), "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    pts = doc["points"]
    assert [q["station"] for q in pts] == [f"P{k}" for k in range(5)]
    assert pts[-1]["N_m"] == pytest.approx(float(rows[-1]["N_m"]), abs=1e-6)
    assert pts[0]["azimuth_deg"] is None and pts[-1]["model_N_m"] is not None


def test_cli_without_model_leaves_model_column_empty(tmp_path, capsys):
    p = _write_csv(tmp_path / "st.csv", _good_rows())
    out = tmp_path / "profile.csv"
    assert main(["profile", str(p), "--out", str(out)]) == 0
    rows = list(csv.DictReader(out.read_text().splitlines()))
    assert all(r["model_N_m"] == "" for r in rows)
    assert "wrote" in capsys.readouterr().out


def _db(tmp_path):
    from dzc.db import SessionRecord, StationDB

    path = tmp_path / "stations.sqlite"
    pos = _line(52.0, 9.7, 0.0, 3000.0, 3)
    with StationDB(path) as db:
        for k, (name, (la, lo)) in enumerate(zip("ABC", pos)):
            for j, (xi, s) in enumerate([(1.0 + k, 0.1), (2.0 + k, 0.2)]):
                res = {"geodetic_latitude_deg": la, "geodetic_longitude_deg": lo, "xi_arcsec": xi,
                       "eta_arcsec": -xi, "sigma_latitude_arcsec": s, "sigma_longitude_arcsec": s}
                db.record_session(SessionRecord(path=f"/s/{name}{j}", station=name, status="ok",
                                                inputs_checksum="x", checksum_method="stat", settings_hash="h",
                                                settings={}, result=res, finished_utc=f"2026-01-0{j + 1}T00:00:00Z"))
    return path


def test_cli_from_station_database(tmp_path, capsys):
    from dzc.profile import stations_from_db

    path = _db(tmp_path)
    st = stations_from_db(path, ["A", "B", "C"])
    w = [1 / 0.1 ** 2, 1 / 0.2 ** 2]
    assert st[0].xi_arcsec == pytest.approx((1.0 * w[0] + 2.0 * w[1]) / sum(w))
    assert st[0].sigma_xi_arcsec == pytest.approx(1 / math.sqrt(sum(w)))
    out = tmp_path / "p.csv"
    assert main(["profile", "--db", str(path), "--stations", "A,B,C", "--out", str(out)]) == 0
    rows = list(csv.DictReader(out.read_text().splitlines()))
    assert [r["station"] for r in rows] == ["A", "B", "C"]
    capsys.readouterr()
    assert main(["profile", "--db", str(path), "--stations", "A,X", "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"dzc: error: {path}: unknown station") and "X" in err[0]
