"""The time series of a long occupation: the per-cycle solutions against time, a trend test, and
the σ of the session that allows for errors correlated from cycle to cycle (docs/method.md,
"Long occupations").

Anomalous refraction (tilted layers of equal density over the station) changes slowly, over
tens of minutes to hours: consecutive cycles then share part of their error, the cycles'
scatter understates the error of their mean, and a drift over the night shows as a trend.  For
each axis, with the cycles' values y_k (arcsec, about their mean; longitude as arc) at times
t_k (hours) and their σ_k:

* **trend**: the weighted straight line y = a + b·(t − t̄), b ± σ_b with σ_b from the residual
  scatter (at least the formal one), Student's t on k − 2 dof, p two-sided;
* **correlation**: the lag-1 autocorrelation ρ̂ of the detrended residuals (time order),
  corrected for its small-sample bias (ρ = (k·ρ̂ + 1)/(k − 4), in [0, 0.9]), the variance
  factor of an AR(1) mean f = 1 + 2·Σ(1 − j/k)·ρ^j and the effective number of independent
  cycles n_eff = k/f (Bayley & Hammersley 1946);
* **σ of the mean** from the cycles: σ̂·√(f/k) × t_q(n_eff − 1)/z_q (:func:`dzc.zenith.honest_factor`),
  σ̂² = s²·(k − 1)/(k − f) (the scatter s about the mean of correlated values is too small).
  The session's σ is never smaller than it (with three or more cycles).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

#: the trend is "detected" below this p (two-sided): a real drift, not noise
TREND_ALPHA = 0.001
#: fewest cycles for the trend test
MIN_CYCLES = 3
#: fewest cycles for raising the session's σ to the cycles' correlated σ (with fewer, the cycles'
#: own scatter is too uncertain: its Student-t factor alone would inflate σ several times)
MIN_CYCLES_SIGMA = 6


def _t_sf2(t: float, dof: float) -> float:
    """Two-sided p of Student's t."""
    from scipy.special import stdtr

    return float(2.0 * stdtr(dof, -abs(t)))


def lag1_autocorrelation(r: np.ndarray) -> float:
    """ρ₁ = Σ r_k r_{k+1} / Σ r_k² of a residual series (0 for fewer than 3 values)."""
    r = np.asarray(r, float)
    den = float(r @ r)
    if len(r) < 3 or den <= 0:
        return 0.0
    return float(r[:-1] @ r[1:]) / den


def effective_n(k: int, rho: float) -> float:
    """k·(1 − ρ)/(1 + ρ) for ρ > 0 (AR(1), many cycles), at least 1; k otherwise."""
    if rho <= 0:
        return float(k)
    return max(1.0, k * (1.0 - rho) / (1.0 + rho))


#: the AR(1) coefficient is taken at most this (a random walk has no mean to speak of)
RHO_MAX = 0.9


def corrected_rho(rho_hat: float, k: int) -> float:
    """The lag-1 autocorrelation corrected for its small-sample bias, E[ρ̂] ≈ ρ − (1 + 4ρ)/k
    (Kendall 1954; Marriott & Pope 1954), within [0, RHO_MAX]."""
    return float(min(RHO_MAX, max(0.0, (rho_hat * k + 1.0) / (k - 4.0)))) if k > 5 else float(min(RHO_MAX, max(0.0, rho_hat)))


def mean_variance_factor(k: int, rho: float) -> float:
    """f = 1 + 2·Σ_{j<k} (1 − j/k)·ρ^j: Var(mean of k AR(1) values) = f·σ²/k."""
    j = np.arange(1, k)
    return float(1.0 + 2.0 * np.sum((1.0 - j / k) * rho ** j))


def axis_series(t_h: np.ndarray, y_arcsec: np.ndarray, sigma_arcsec: np.ndarray) -> dict:
    """Trend, autocorrelation and correlated σ of one axis (see the module docstring)."""
    from .zenith import honest_factor

    k = len(y_arcsec)
    w = 1.0 / np.maximum(np.asarray(sigma_arcsec, float), 1e-6) ** 2
    tc = t_h - np.average(t_h, weights=w)
    X = np.c_[np.ones(k), tc]
    N = X.T @ (w[:, None] * X)
    coef = np.linalg.solve(N, X.T @ (w * y_arcsec))
    res = y_arcsec - X @ coef
    chi2_dof = float(np.sum(w * res ** 2) / (k - 2)) if k > 2 else float("nan")
    cov = np.linalg.inv(N) * (max(chi2_dof, 1.0) if math.isfinite(chi2_dof) else 1.0)
    sb = math.sqrt(cov[1, 1])
    p = _t_sf2(coef[1] / sb, k - 2) if k > 2 and sb > 0 else None
    rho_hat = lag1_autocorrelation(res)
    rho = corrected_rho(rho_hat, k)
    f = mean_variance_factor(k, rho)
    n_eff = k / f
    mean = float(np.average(y_arcsec, weights=w))
    s = float(np.sqrt(np.sum((y_arcsec - mean) ** 2) / (k - 1)))
    # the scatter about the mean of correlated values is too small: E[s²] = σ²·(k − f)/(k − 1)
    s_sigma = s * math.sqrt((k - 1) / max(k - f, 1.0))
    sig = s_sigma * math.sqrt(f / k) * honest_factor(max(n_eff - 1.0, 1.0))
    return {"trend_arcsec_per_hour": float(coef[1]), "sigma_trend_arcsec_per_hour": sb, "trend_p": p,
            "trend_detected": bool(p is not None and p < TREND_ALPHA), "lag1_autocorrelation": rho_hat,
            "lag1_autocorrelation_corrected": rho,
            "n_effective": n_eff, "scatter_arcsec": s, "sigma_mean_arcsec": sig}


def night_series(cycles: Sequence[dict]) -> dict | None:
    """The result's ``time_series`` block from its ``cycles`` (None below MIN_CYCLES)."""
    if len(cycles) < MIN_CYCLES:
        return None
    from astropy.time import Time

    t = Time([c["epoch_utc"] for c in cycles], scale="utc").jd
    t_h = (t - t[0]) * 24.0
    lat = np.array([c["astronomical_latitude_deg"] for c in cycles])
    lon = np.array([c["astronomical_longitude_deg"] for c in cycles])
    coslat = math.cos(math.radians(float(np.mean(lat))))
    y_lat = (lat - lat[0]) * 3600.0
    y_lon = ((lon - lon[0] + 180.0) % 360.0 - 180.0) * 3600.0 * coslat
    a = axis_series(t_h, y_lat, np.array([c["sigma_latitude_arcsec"] for c in cycles]))
    b = axis_series(t_h, y_lon, np.array([c["sigma_longitude_arcsec"] for c in cycles]))
    out = {"n_cycles": len(cycles), "span_h": float(t_h[-1] - t_h[0]), "trend_alpha": TREND_ALPHA}
    for axis, v in (("latitude", a), ("longitude", b)):
        out.update({f"trend_{axis}_arcsec_per_hour": v["trend_arcsec_per_hour"],
                    f"sigma_trend_{axis}_arcsec_per_hour": v["sigma_trend_arcsec_per_hour"],
                    f"trend_p_{axis}": v["trend_p"], f"trend_detected_{axis}": v["trend_detected"],
                    f"lag1_autocorrelation_{axis}": v["lag1_autocorrelation"], f"n_effective_{axis}": v["n_effective"],
                    f"scatter_{axis}_arcsec": v["scatter_arcsec"], f"sigma_{axis}_arcsec": v["sigma_mean_arcsec"]})
    return out
