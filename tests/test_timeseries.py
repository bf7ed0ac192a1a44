"""Long occupations: the cycles' trend test and the σ that allows for errors correlated between
cycles (dzc.timeseries; docs/method.md, "Long occupations")."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from dzc.timeseries import axis_series, effective_n, lag1_autocorrelation, night_series


def _ar1(rng, k, rho, sigma):
    e = np.empty(k)
    e[0] = rng.normal(0, sigma)
    for i in range(1, k):
        e[i] = rho * e[i - 1] + rng.normal(0, sigma * math.sqrt(1 - rho * rho))
    return e


def test_known_answers():
    assert lag1_autocorrelation([1, -1, 1, -1, 1, -1]) == pytest.approx(-5 / 6)
    assert effective_n(10, 0.5) == pytest.approx(10 / 3)
    assert effective_n(10, -0.3) == 10
    t = np.arange(8.0)
    v = axis_series(t, 0.2 * t, np.full(8, 0.01))
    assert v["trend_arcsec_per_hour"] == pytest.approx(0.2)


def test_a_drift_is_detected_and_white_noise_is_not():
    rng = np.random.default_rng(5)
    t = np.linspace(0, 4, 16)
    drift = axis_series(t, 0.1 * t + rng.normal(0, 0.03, 16), np.full(16, 0.03))
    assert drift["trend_detected"] and drift["trend_p"] < 1e-6
    false = sum(axis_series(t, rng.normal(0, 0.03, 16), np.full(16, 0.03))["trend_detected"] for _ in range(400))
    assert false <= 4      # α = 0.001: expect 0.4 of 400


@pytest.mark.parametrize("rho, limit", [(0.0, 0.005), (0.3, 0.015), (0.6, 0.06)])
def test_correlated_cycles_sigma_covers_where_the_plain_one_does_not(rho, limit):
    """AR(1) errors over 12 cycles: the mean's error exceeds 3 × the plain s/√k far more often than
    0.27 % when the cycles are correlated; the σ with the bias-corrected ρ keeps it near that
    (ρ = 0.6 estimated from 12 values stays hard: measured 4.7 % against 19.6 %)."""
    rng = np.random.default_rng(11)
    k, n = 12, 1000
    t = np.arange(k) * 0.25
    plain = corr = 0
    for _ in range(n):
        y = _ar1(rng, k, rho, 0.1)
        v = axis_series(t, y, np.full(k, 0.1))
        m = y.mean()
        plain += abs(m) > 3 * v["scatter_arcsec"] / math.sqrt(k)
        corr += abs(m) > 3 * v["sigma_mean_arcsec"]
    print(f"\nρ = {rho}: |error| > 3σ: plain {plain / n:.1%}, with the correlation {corr / n:.1%}")
    assert corr / n <= limit
    if rho >= 0.3:
        assert corr / n < plain / n / 3


def test_night_series_and_the_session_sigma_raised():
    from dzc.solve import _night_series

    rng = np.random.default_rng(2)
    cyc = [{"epoch_utc": f"2025-10-15T{14 + k // 4:02d}:{(k % 4) * 15:02d}:00", "astronomical_latitude_deg": 34.3 + (0.05 * k + rng.normal(0, 0.01)) / 3600,
            "astronomical_longitude_deg": 109.1 + rng.normal(0, 0.02) / 3600, "sigma_latitude_arcsec": 0.01,
            "sigma_longitude_arcsec": 0.02} for k in range(10)]
    s = night_series(cyc)
    assert s["n_cycles"] == 10 and s["trend_detected_latitude"] and not s["trend_detected_longitude"]
    assert s["trend_latitude_arcsec_per_hour"] == pytest.approx(0.2, abs=0.05)
    unc = SimpleNamespace(sigma_lat_arcsec=0.001, sigma_lon_arcsec=1.0, sigma_arcsec=None)
    warnings = []
    out = _night_series(cyc, unc, warnings)
    assert out["session_sigma_raised"] == ["latitude"] and unc.sigma_lat_arcsec == out["sigma_latitude_arcsec"]
    assert unc.sigma_lon_arcsec == 1.0
    assert len(warnings) == 1 and "drift" in warnings[0] and "latitude" in warnings[0]
    assert night_series(cyc[:2]) is None


def test_report_draws_the_cycles_with_the_trend(tmp_path):
    from dzc.report import build_figures

    cyc = [{"epoch_utc": f"2025-10-15T{14 + k // 4:02d}:{(k % 4) * 15:02d}:00", "astronomical_latitude_deg": 34.3 + 0.05 * k / 3600,
            "astronomical_longitude_deg": 109.1, "sigma_latitude_arcsec": 0.01, "sigma_longitude_arcsec": 0.02}
           for k in range(8)]
    result = {"astronomical_latitude_deg": 34.3, "astronomical_longitude_deg": 109.1, "cycles": cyc,
              "time_series": night_series(cyc), "pairs": [], "frames": []}
    figs, _ = build_figures(result)
    assert "cycles" in [f.name for f in figs]
    figs, _ = build_figures(dict(result, cycles=cyc[:1]))
    assert "cycles" not in [f.name for f in figs]
