"""dzc combine / dzc.station: the sessions of one station combined with a between-session
variance component (random effects, REML τ², Hartung–Knapp σ, Cochran's Q, outlier sessions).
Synthetic result dicts only."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dzc.cli import main
from dzc.errors import DzcError
from dzc.station import (STATION_RADIUS_M, RandomEffects, combine_results, load_results, random_effects,
                         tau2_dersimonian_laird, tau2_reml)

LAT0, LON0, H0 = 34.316, 109.121, 400.0
GEO = (34.3157, 109.1208)

STATION_KEYS = {
    "astronomical_latitude_deg", "astronomical_longitude_deg", "sigma_latitude_arcsec", "sigma_longitude_arcsec",
    "geodetic_latitude_deg", "geodetic_longitude_deg", "geodetic_height_m", "xi_arcsec", "eta_arcsec",
    "n_sessions", "between_session_sigma_latitude_arcsec", "between_session_sigma_longitude_arcsec",
    "sessions", "consistency", "epoch_first_utc", "epoch_last_utc", "method", "software_version", "warnings"}
SESSION_KEYS = {"file", "session", "epoch_utc", "astronomical_latitude_deg", "astronomical_longitude_deg",
                "sigma_latitude_arcsec", "sigma_longitude_arcsec", "weight_latitude", "weight_longitude",
                "used", "why"}


def result(dlat_arcsec=0.0, dlon_arcsec=0.0, sigma=(0.05, 0.05), night=0, geo_shift_m=(0.0, 0.0), **over) -> dict:
    """A result.json dict of a session at (LAT0, LON0) offset by dlat, dlon (arcsec; lon as arc)."""
    lat = LAT0 + dlat_arcsec / 3600.0
    lon = LON0 + dlon_arcsec / 3600.0 / math.cos(math.radians(LAT0))
    glat = GEO[0] + geo_shift_m[0] / 111_000.0
    glon = GEO[1] + geo_shift_m[1] / (111_000.0 * math.cos(math.radians(GEO[0])))
    r = {"software_version": "0.1.0", "session": f"night{night}", "epoch_utc": f"2024-03-{night + 1:02d}T20:00:00Z",
         "astronomical_latitude_deg": lat, "astronomical_longitude_deg": lon,
         "sigma_latitude_arcsec": sigma[0], "sigma_longitude_arcsec": sigma[1],
         "geodetic_latitude_deg": glat, "geodetic_longitude_deg": glon, "geodetic_height_m": H0,
         "xi_arcsec": (lat - glat) * 3600, "eta_arcsec": (lon - glon) * 3600 * math.cos(math.radians(glat)),
         "pairs_used": 8, "warnings": []}
    r.update(over)
    return r


def errors_arcsec(st: dict) -> tuple[float, float]:
    return ((st["astronomical_latitude_deg"] - LAT0) * 3600.0,
            (st["astronomical_longitude_deg"] - LON0) * 3600.0 * math.cos(math.radians(LAT0)))


def simulate_station(rng, k: int, tau: float) -> list[dict]:
    """k sessions of truth + night effect (τ) + the session's own error (σ 0.03–0.08″, honest)."""
    out = []
    for i in range(k):
        s = rng.uniform(0.03, 0.08, 2)
        d = rng.normal(0.0, tau, 2) + rng.normal(0.0, s)
        out.append(result(d[0], d[1], sigma=(float(s[0]), float(s[1])), night=i))
    return out


def test_two_nights_within_three_sigma_of_the_truth():
    rng = np.random.default_rng(3)
    rs = [result(*rng.normal(0, 0.05, 2), night=i) for i in range(2)]
    st = combine_results(rs, ["a.json", "b.json"])
    e_lat, e_lon = errors_arcsec(st)
    assert st["n_sessions"] == 2 and all(s["used"] for s in st["sessions"])
    assert abs(e_lat) < 3 * st["sigma_latitude_arcsec"] and abs(e_lon) < 3 * st["sigma_longitude_arcsec"]
    assert st["sigma_latitude_arcsec"] >= 0.05 / math.sqrt(2) - 1e-12       # never below the plain σ
    assert sum(s["weight_latitude"] for s in st["sessions"]) == pytest.approx(1.0)


def test_monte_carlo_coverage_is_honest_for_any_number_of_sessions():
    rng = np.random.default_rng(2024)
    n = 500
    table = []
    for tau in (0.0, 0.1):
        for k in (2, 3, 5, 10):
            bad = 0
            ratio = []
            for _ in range(n):
                st = combine_results(simulate_station(rng, k, tau))
                e = errors_arcsec(st)
                s = (st["sigma_latitude_arcsec"], st["sigma_longitude_arcsec"])
                bad += sum(abs(ei) > 3 * si for ei, si in zip(e, s))
                ratio.append(np.median(s))
            frac = bad / (2 * n)
            table.append((tau, k, frac, float(np.median(ratio))))
    print("\n tau\"   k  |err|>3sigma  median sigma\"")
    for tau, k, frac, med in table:
        print(f" {tau:4.2f}  {k:3d}   {100 * frac:6.2f} %     {med:.3f}")
    assert all(frac <= 0.01 for _, _, frac, _ in table), table


def test_offset_night_is_flagged_and_the_other_two_combine():
    rng = np.random.default_rng(11)
    rs = [result(*rng.normal(0, 0.05, 2), night=i) for i in range(3)]
    rs[1] = result(1.0 + rng.normal(0, 0.05), rng.normal(0, 0.05), night=1)
    st = combine_results(rs, ["n1.json", "n2.json", "n3.json"])
    used = [s["used"] for s in st["sessions"]]
    assert used == [True, False, True]
    assert st["sessions"][1]["why"] and st["sessions"][1]["weight_latitude"] == 0.0
    assert st["n_sessions"] == 2 and any("n2.json not used" in w for w in st["warnings"])
    e_lat, e_lon = errors_arcsec(st)
    assert abs(e_lat) < 3 * st["sigma_latitude_arcsec"] and abs(e_lon) < 3 * st["sigma_longitude_arcsec"]


def test_reml_recovers_a_known_tau():
    rng = np.random.default_rng(7)
    tau, k = 0.2, 40
    est = []
    for _ in range(30):
        s = rng.uniform(0.03, 0.08, k)
        y = rng.normal(0, tau, k) + rng.normal(0, s)
        fit = random_effects(y, s)
        assert isinstance(fit, RandomEffects) and fit.dof == k - 1
        est.append(fit.tau)
    assert abs(np.median(est) / tau - 1) < 0.2, est
    assert np.mean(np.abs(np.array(est) / tau - 1) < 0.2) >= 0.8


def test_reml_satisfies_its_estimating_equation_and_dl_is_the_start():
    rng = np.random.default_rng(5)
    s = rng.uniform(0.03, 0.08, 12)
    y = rng.normal(0, 0.15, 12) + rng.normal(0, s)
    v = s * s
    t2 = tau2_reml(y, v)
    w = 1 / (v + t2)
    mu = np.sum(w * y) / np.sum(w)
    score = -np.sum(w) + np.sum(w * w * (y - mu) ** 2) + np.sum(w * w) / np.sum(w)
    assert t2 > 0 and abs(score) < 1e-6 * np.sum(w)
    assert tau2_dersimonian_laird(np.zeros(3), np.ones(3)) == 0.0
    fit = random_effects(np.zeros(3), [0.05, 0.05, 0.05])
    assert fit.tau == 0.0 and fit.q == 0.0 and fit.p == pytest.approx(1.0)


def test_one_session_is_given_back_with_unknown_tau():
    st = combine_results([result(0.1, -0.2)], ["only.json"])
    assert st["n_sessions"] == 1 and st["between_session_sigma_latitude_arcsec"] is None
    assert st["between_session_sigma_longitude_arcsec"] is None
    assert st["sigma_latitude_arcsec"] == 0.05 and st["consistency"]["latitude"]["p"] is None
    assert any("one session" in w for w in st["warnings"])
    assert errors_arcsec(st) == pytest.approx((0.1, -0.2), abs=1e-9)


def test_exact_key_set_and_model_keys_when_all_sessions_carry_them():
    rs = [result(0.01 * i, 0.0, night=i) for i in range(3)]
    st = combine_results(rs)
    assert set(st) == STATION_KEYS
    assert all(set(s) == SESSION_KEYS for s in st["sessions"])
    assert set(st["consistency"]) == {"latitude", "longitude"}
    assert set(st["consistency"]["latitude"]) == {"q", "dof", "p"}
    assert st["epoch_first_utc"] == rs[0]["epoch_utc"] and st["epoch_last_utc"] == rs[2]["epoch_utc"]
    model = {"model_xi_arcsec": 1.5, "model_eta_arcsec": -2.0, "model_name": "EGM2008"}
    st2 = combine_results([{**r, **model} for r in rs])
    assert set(st2) == STATION_KEYS | set(model) and st2["model_name"] == "EGM2008"
    st3 = combine_results([{**rs[0], **model}] + rs[1:])
    assert set(st3) == STATION_KEYS


def test_deflection_from_the_combined_position():
    st = combine_results([result(0.3, 0.4, night=0), result(0.3, 0.4, night=1)])
    xi0 = (LAT0 - GEO[0]) * 3600 + 0.3
    assert st["xi_arcsec"] == pytest.approx(xi0, abs=1e-6)
    assert st["geodetic_height_m"] == H0


def test_sessions_100_m_apart_are_refused_naming_both_files():
    rs = [result(night=0), result(night=1, geo_shift_m=(100.0, 0.0))]
    with pytest.raises(DzcError) as exc:
        combine_results(rs, ["east.json", "west.json"])
    msg = str(exc.value)
    assert "\n" not in msg and "east.json" in msg and "west.json" in msg and " m apart" in msg
    assert "100" in msg or "99" in msg
    # within the radius: fine
    combine_results([result(night=0), result(night=1, geo_shift_m=(0.0, STATION_RADIUS_M / 2))])


@pytest.mark.parametrize("bad,word", [({"sigma_latitude_arcsec": 0.0}, "sigma_latitude_arcsec"),
                                      ({"sigma_longitude_arcsec": None}, "sigma_longitude_arcsec"),
                                      ({"sigma_latitude_arcsec": -1.0}, "positive")])
def test_nonpositive_or_missing_sigma_refused(bad, word):
    with pytest.raises(DzcError, match=word):
        combine_results([result(), result(**bad)], ["a.json", "b.json"])


def test_not_a_result_and_bad_json_refused(tmp_path):
    (tmp_path / "x.json").write_text(json.dumps({"not": "a result"}))
    (tmp_path / "y.json").write_text("{ broken")
    for name, word in (("x.json", "not a dzc result"), ("y.json", "not valid JSON"), ("nope.json", "not found")):
        with pytest.raises(DzcError) as exc:
            load_results([tmp_path / name])
        assert word in str(exc.value) and name in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(DzcError, match="no result"):
        combine_results([])


def _write_results(tmp_path, rs) -> list[str]:
    paths = []
    for i, r in enumerate(rs):
        p = tmp_path / f"r{i}.json"
        p.write_text(json.dumps(r))
        paths.append(str(p))
    return paths


def test_cli_writes_strict_json_atomically(tmp_path, capsys):
    paths = _write_results(tmp_path, [result(night=0), result(0.02, -0.01, night=1)])
    out = tmp_path / "station.json"
    assert main(["combine", *paths, "--out", str(out)]) == 0
    text = out.read_text()
    st = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    assert set(st) == STATION_KEYS and st["n_sessions"] == 2
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")], "temporary file left"
    summary = capsys.readouterr().out
    assert "Phi" in summary and "tau" in summary and "xi" in summary
    assert main(["combine", paths[0], "--out", str(out), "--json"]) == 0   # one session: τ null, no NaN
    printed = json.loads(capsys.readouterr().out)
    assert printed["between_session_sigma_latitude_arcsec"] is None
    assert "NaN" not in out.read_text()


@pytest.mark.parametrize("case", ["not-a-result", "out-is-input", "far-apart", "missing-file"])
def test_cli_bad_input_exit_2_one_line(tmp_path, capsys, case):
    paths = _write_results(tmp_path, [result(night=0), result(night=1)])
    out = str(tmp_path / "station.json")
    if case == "not-a-result":
        (tmp_path / "r1.json").write_text(json.dumps({"not": "a result"}))
        word = "r1.json"
    elif case == "out-is-input":
        out, word = paths[1], "inputs"
    elif case == "far-apart":
        (tmp_path / "r1.json").write_text(json.dumps(result(night=1, geo_shift_m=(0.0, 100.0))))
        word = "apart"
    else:
        paths.append(str(tmp_path / "nope.json"))
        word = "nope.json"
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    rc = main(["combine", *paths, "--out", out])
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("dzc: error: "), err
    assert word in lines[0], lines[0]
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
