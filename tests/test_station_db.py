"""Stations in the batch database: ``dzc db stations`` and ``dzc db export --what stations``
(dzc.db.station_summaries over dzc.station.combine_results; docs/station.md)."""
from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

from dzc.cli import main


def _result(lat, lon, xi, eta, sigma, epoch, **extra):
    return {"astronomical_latitude_deg": lat + xi / 3600.0, "astronomical_longitude_deg": lon + eta / 3600.0 / np.cos(np.radians(lat)),
            "sigma_latitude_arcsec": sigma, "sigma_longitude_arcsec": sigma, "geodetic_latitude_deg": lat,
            "geodetic_longitude_deg": lon, "geodetic_height_m": 100.0, "xi_arcsec": xi, "eta_arcsec": eta,
            "epoch_utc": epoch, "session": "s", "pairs_used": 8, "warnings": [], "software_version": "0.1.0", **extra}


@pytest.fixture
def db_path(tmp_path):
    from dzc.db import SessionRecord, StationDB

    path = tmp_path / "stations.sqlite"
    rng = np.random.default_rng(3)
    truth = {"A": (52.38, 9.71, 3.0, -4.0), "B": (52.40, 9.75, 1.0, 2.0)}
    with StationDB(path) as db:
        for name, (la, lo, xi, eta) in truth.items():
            for j in range(3):
                off = 1.0 if (name == "A" and j == 2) else 0.0          # one bad night at A
                res = _result(la, lo, xi + off + rng.normal(0, 0.05), eta + rng.normal(0, 0.05), 0.05,
                              f"2026-01-0{j + 1}T20:00:00", model_xi_arcsec=6.6, model_eta_arcsec=1.1, model_name="EGM2008")
                db.record_session(SessionRecord(path=f"/s/{name}{j}", station=name, status="ok", inputs_checksum="x",
                                                checksum_method="stat", settings_hash="h", settings={}, result=res,
                                                finished_utc=f"2026-01-0{j + 1}T23:00:00Z"))
    return path, truth


def test_db_stations_combines_each_station_and_flags_the_bad_night(db_path, capsys):
    path, truth = db_path
    assert main(["db", "stations", "--db", str(path), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    by = {r["station"]: r for r in rows}
    assert set(by) == {"A", "B"}
    a = by["A"]
    assert a["n_sessions"] == 2 and [s["used"] for s in a["sessions"]].count(False) == 1
    assert abs(a["xi_arcsec"] - truth["A"][2]) < 3 * a["sigma_latitude_arcsec"]
    assert by["B"]["n_sessions"] == 3
    assert main(["db", "stations", "--db", str(path)]) == 0
    out = capsys.readouterr().out
    assert "A" in out and "2 station(s)" in out


def test_db_export_stations_csv_and_geojson(db_path, tmp_path, capsys):
    from dzc.db import STATION_COLUMNS

    path, truth = db_path
    out = tmp_path / "stations.csv"
    assert main(["db", "export", "--db", str(path), "--format", "csv", "--what", "stations", "-o", str(out)]) == 0
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert list(rows[0]) == STATION_COLUMNS and [r["station"] for r in rows] == ["A", "B"]
    assert rows[0]["model_name"] == "EGM2008" and rows[0]["geodetic_datum"].startswith("as given by GNSS")
    assert float(rows[1]["n_sessions"]) == 3
    assert main(["db", "export", "--db", str(path), "--format", "geojson", "--what", "stations"]) == 0
    fc = json.loads(capsys.readouterr().out)
    assert fc["type"] == "FeatureCollection" and len(fc["features"]) == 2
    lon, lat = fc["features"][0]["geometry"]["coordinates"]
    assert lat == pytest.approx(truth["A"][0]) and lon == pytest.approx(truth["A"][1])
    assert fc["features"][0]["properties"]["station"] == "A"


def test_two_rendered_nights_combine_within_3_sigma(tmp_path):
    """Two nights of one simulated station: solved, combined with dzc combine, within 3σ of the
    truth; the model deflection travels along when every session has it."""
    from dzc.simulate import SimConfig, simulate_session
    from dzc.solve import solve_session, write_result_json

    paths = []
    for k in range(2):
        d = tmp_path / f"night{k}"
        truth = simulate_session(d, SimConfig.preset("small", seed=900 + k, start_utc=f"2025-10-{16 + k}T15:00:00.000"))
        paths.append(write_result_json(solve_session(d, workers=2), tmp_path / f"r{k}.json"))
    out = tmp_path / "station.json"
    assert main(["combine", *map(str, paths), "--out", str(out)]) == 0
    st = json.loads(out.read_text())
    assert st["n_sessions"] == 2
    assert abs(st["xi_arcsec"] - truth["xi_arcsec"]) <= 3 * st["sigma_latitude_arcsec"]
    assert abs(st["eta_arcsec"] - truth["eta_arcsec"]) <= 3 * st["sigma_longitude_arcsec"]
    assert st["sigma_latitude_arcsec"] < 0.3           # two nights give a usable σ (docs/station.md)
    assert st.get("model_name", "").startswith("EGM2008")
