"""Combine the sessions of one station (result.json files of ``dzc solve``) into one position.

Anomalous refraction differs from night to night, so the sessions of a station scatter by more
than their own σ: per axis (latitude; longitude as an arc, Λ·cos Φ) a **random-effects model**

    y_i = μ + b_i + e_i,      Var e_i = σ_i²  (the session's σ),   Var b_i = τ²  (between nights)

is fitted to the sessions' offsets y_i (arcsec) from the first session's position.

* τ² by **REML** (Viechtbauer 2005, *J. Educ. Behav. Stat.* 30, 261), the fixed-point iteration
  τ² ← Σ w_i² ((y_i − μ̂)² − σ_i²) / Σ w_i² + 1/Σ w_i with w_i = 1/(σ_i² + τ²), truncated at
  τ² ≥ 0, started from the **DerSimonian–Laird** moment estimate (DerSimonian & Laird 1986,
  *Controlled Clin. Trials* 7, 177) τ²_DL = max(0, (Q − (k−1)) / (Σu_i − Σu_i²/Σu_i)), u_i = 1/σ_i²;
  DL is kept when REML does not converge.
* μ̂ = Σ w_i y_i / Σ w_i, plain σ = 1/√Σ w_i.
* The honest σ of μ̂ (few sessions make τ² itself uncertain): the **Hartung–Knapp**
  (Hartung & Knapp 2001, *Stat. Med.* 20, 1771; Sidik & Jonkman 2002, *Stat. Med.* 21, 3153) variance
  s²_HK = Σ w_i (y_i − μ̂)² / ((k−1) Σ w_i) with a Student-t quantile on k−1 degrees of freedom,
  expressed as a 1σ equivalent the way the project does (``dzc.zenith.honest_factor``:
  t_q(k−1)/z_q, q = 0.9975), and never smaller than the plain 1/√Σ w_i (≥ 1/√Σ 1/σ_i²):
  σ_μ = max(honest_factor(k−1)·s_HK, 1/√Σ w_i).
* **Cochran's Q** = Σ (y_i − ȳ)²/σ_i² (ȳ the fixed-effect mean) on k−1 dof tests whether the
  sessions agree within their own σ (p = ``scipy.special.chdtrc(k−1, Q)``).
* **Outlier sessions**: a session whose leave-one-out standardized residual
  (y_i − μ̂₍₋ᵢ₎)/√(σ_i² + τ²₍₋ᵢ₎ + σ²₍₋ᵢ₎), expressed as a 1σ equivalent (divided by
  honest_factor(k−2): the predictive t of a new session from k−1 others, Higgins, Thompson &
  Spiegelhalter 2009), exceeds 3 on either axis, or, when Q rejects at 10⁻³, whose removal makes
  the others consistent (p ≥ 0.05), is set aside (``used: false``) and the combination redone,
  one session at a time; at most k−2 sessions, never fewer than 2 used.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from datetime import datetime
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.special import chdtrc

from .errors import DzcError
from .geometry import wrap_deg
from .zenith import deflection_arcsec, honest_factor

#: sessions whose geodetic positions are farther apart than this (m) are not one station
STATION_RADIUS_M = 50.0
#: a-priori σ of the night-to-night scatter of a station's sessions (arcsec per axis): anomalous
#: refraction and instrument set-up change between nights by 0.05-0.1" (Hirt et al. 2010,
#: J. Geodesy 84); the prior of τ for few sessions, yielding to the data like the per-pair prior
#: (dzc.zenith._posterior_variance)
PRIOR_TAU_ARCSEC = 0.07
#: ... and its weight in sessions' worth of degrees of freedom
PRIOR_TAU_DOF = 2.0
#: from this many sessions the σ is also at least the Hartung-Knapp one (with t on k − 1 dof):
#: with fewer its Student-t factor (45 at k = 2) swamps the measurement
HK_MIN_SESSIONS = 4
#: leave-one-out standardized residual above which a session is set aside
OUTLIER_Z = 3.0
#: Cochran's Q test level below which the sessions are inconsistent
Q_ALPHA = 1e-3
#: p of Q without a session above which its removal "restores consistency" (an ordinary 5 % test:
#: a night that only happens to be the farthest of genuinely scattered nights does not qualify)
Q_RESTORED = 0.05
#: REML iterations and tolerance (arcsec²)
REML_MAX_ITER = 500
REML_TOL_ARCSEC2 = 1e-12

_WGS84_A_M = 6378137.0
_WGS84_E2 = 6.69437999014e-3

REQUIRED_KEYS = ("astronomical_latitude_deg", "astronomical_longitude_deg", "sigma_latitude_arcsec",
                 "sigma_longitude_arcsec", "geodetic_latitude_deg", "geodetic_longitude_deg",
                 "geodetic_height_m", "xi_arcsec", "eta_arcsec", "epoch_utc", "session")
_NUMBER_KEYS = ("astronomical_latitude_deg", "astronomical_longitude_deg", "sigma_latitude_arcsec",
                "sigma_longitude_arcsec", "geodetic_latitude_deg", "geodetic_longitude_deg")
_MODEL_KEYS = ("model_xi_arcsec", "model_eta_arcsec", "model_name")

METHOD = ("random effects per axis (latitude; longitude as arc): tau^2 by REML (DerSimonian-Laird start), "
          "mu = sum w y / sum w with w = 1/(sigma^2 + tau^2), sigma = max(Hartung-Knapp x t(k-1)/z at "
          "q = 0.9975, 1/sqrt(sum w)); Cochran's Q test; sessions with a leave-one-out standardized "
          "residual > 3 (or whose removal restores Q consistency at 1e-3) set aside")


class StationError(DzcError):
    """Result files that cannot be combined into one station."""


@dataclass
class RandomEffects:
    """The random-effects combination of one axis (arcsec)."""
    mu: float                  # combined value
    sigma_mu: float            # honest σ of mu (Hartung–Knapp with t(k−1), ≥ plain)
    tau: float                 # between-session σ (REML); NaN for one value
    q: float                   # Cochran's Q
    dof: int                   # k − 1
    p: float                   # P(χ²_dof > Q); NaN for one value
    weights: np.ndarray = field(repr=False)   # w_i/Σw, sum 1
    sigma_plain: float = math.nan             # 1/√Σ w_i


# --------------------------------------------------------------------------------------------
# the random-effects model
# --------------------------------------------------------------------------------------------
def _cochran_q(y: np.ndarray, v: np.ndarray) -> float:
    """Cochran's Q = Σ (y_i − ȳ)²/v_i with ȳ the inverse-variance (fixed-effect) mean."""
    w = 1.0 / v
    ybar = w.dot(y) / w.sum()
    return float(w.dot((y - ybar) ** 2))


@lru_cache(maxsize=256)
def _honest_factor(dof: int) -> float:
    """:func:`dzc.zenith.honest_factor`, cached (it is called for every leave-one-out fit)."""
    return honest_factor(dof)


def tau2_dersimonian_laird(y: np.ndarray, v: np.ndarray) -> float:
    """DerSimonian & Laird (1986): τ² = max(0, (Q − (k−1)) / (Σ w − Σ w²/Σ w)), w = 1/v."""
    w = 1.0 / v
    denom = float(np.sum(w) - np.sum(w * w) / np.sum(w))
    if len(y) < 2 or denom <= 0:
        return 0.0
    return max(0.0, (_cochran_q(y, v) - (len(y) - 1)) / denom)


def tau2_reml(y: np.ndarray, v: np.ndarray, start: float | None = None) -> float:
    """REML τ² (Viechtbauer 2005, eq. 12): iterate
    τ² ← Σ w² ((y − μ̂)² − v) / Σ w² + 1/Σ w, w = 1/(v + τ²), μ̂ = Σ w y/Σ w, with τ² ≥ 0;
    started from DerSimonian–Laird, which is returned if the iteration does not converge."""
    t_dl = tau2_dersimonian_laird(y, v) if start is None else start
    if len(y) < 2:
        return 0.0
    t2 = t_dl
    # plain floats: a station has a few to a few hundred sessions, and the iteration (tens of
    # steps, for each leave-one-out fit of the outlier check) was numpy's per-call overhead
    yl, vl = [float(a) for a in y], [float(a) for a in v]
    for _ in range(REML_MAX_ITER):
        w = [1.0 / (vi + t2) for vi in vl]
        sw = math.fsum(w)
        mu = math.fsum([wi * yi for wi, yi in zip(w, yl)]) / sw
        w2 = [wi * wi for wi in w]
        num = math.fsum([w2i * ((yi - mu) ** 2 - vi) for w2i, yi, vi in zip(w2, yl, vl)])
        new = max(0.0, num / math.fsum(w2) + 1.0 / sw)
        if abs(new - t2) <= REML_TOL_ARCSEC2 * max(1.0, new):
            return new
        t2 = new
    return t_dl


def random_effects(y: Sequence[float], sigma: Sequence[float]) -> RandomEffects:
    """Random-effects mean of values ``y`` with σ ``sigma`` (same units, e.g. arcsec).

    μ = Σ w_i y_i/Σ w_i, w_i = 1/(σ_i² + τ²), τ² by REML (:func:`tau2_reml`);
    σ_μ from τ² with a prior (:func:`_sigma_of_mean`), from HK_MIN_SESSIONS sessions at least
    honest_factor(k−1)·√(Σ w_i (y_i − μ)² / ((k−1) Σ w_i)) (Hartung & Knapp 2001 with a Student-t
    quantile), never below the plain 1/√Σ w_i; Cochran's Q on
    k−1 dof with p = chdtrc(k−1, Q).  One value: itself, τ, p = NaN."""
    y = np.asarray(y, float)
    s = np.asarray(sigma, float)
    if y.ndim != 1 or y.shape != s.shape or len(y) == 0:
        raise ValueError("random_effects: y and sigma must be 1-d of the same non-zero length")
    if not (np.isfinite(y).all() and np.isfinite(s).all() and (s > 0).all()):
        raise ValueError("random_effects: y must be finite and sigma finite and positive")
    k = len(y)
    if k == 1:
        return RandomEffects(float(y[0]), float(s[0]), math.nan, 0.0, 0, math.nan, np.ones(1), float(s[0]))
    v = s * s
    q = _cochran_q(y, v)
    t2 = tau2_reml(y, v)
    w = 1.0 / (v + t2)
    sw = float(w.sum())
    mu = float(w.dot(y) / sw)
    plain = 1.0 / math.sqrt(sw)
    sigma_mu = _sigma_of_mean(v, t2, k)
    if k >= HK_MIN_SESSIONS:     # Hartung-Knapp once the sessions' own scatter says something
        s_hk = math.sqrt(float(w.dot((y - mu) ** 2)) / ((k - 1) * sw))
        sigma_mu = max(sigma_mu, _honest_factor(k - 1) * s_hk)
    return RandomEffects(mu, max(sigma_mu, plain), math.sqrt(t2), q, k - 1, float(chdtrc(k - 1, q)), w / sw, plain)


def _sigma_of_mean(v: np.ndarray, t2: float, k: int) -> float:
    """σ of the random-effects mean with τ² from the prior (PRIOR_TAU_ARCSEC, PRIOR_TAU_DOF)
    updated with the data's estimate (k − 1 dof): τ²_post, ν = ν0 + k − 1, and τ²_post inflated by
    honest_factor(ν)² for its own uncertainty: σ_μ = 1/√Σ 1/(σ_i² + k(ν)²·τ²_post).  The sessions'
    own σ_i are taken as known (they are honest σ's already); only the between-session part is
    uncertain.  (Hartung–Knapp with t on k − 1 dof would multiply the whole σ by 45 at k = 2.)"""
    from .zenith import _posterior_variance

    t2_post, nu = _posterior_variance(PRIOR_TAU_ARCSEC ** 2, (k - 1) * t2, k - 1, PRIOR_TAU_DOF)
    c = _honest_factor(nu) ** 2
    return 1.0 / math.sqrt(float(np.sum(1.0 / (v + c * t2_post))))


def loo_residuals(y: Sequence[float], sigma: Sequence[float]) -> np.ndarray:
    """Leave-one-out standardized residuals in 1σ-equivalent units,
    r_i = (y_i − μ₍₋ᵢ₎) / (√(σ_i² + τ²₍₋ᵢ₎ + σ²₍₋ᵢ₎) · honest_factor(m − 1)),
    μ₍₋ᵢ₎, τ₍₋ᵢ₎, σ₍₋ᵢ₎ (plain, 1/√Σw) the random-effects fit of the m = k − 1 others: the
    predictive distribution of a new session from m others is a Student t on about m − 1 dof
    (Higgins, Thompson & Spiegelhalter 2009), expressed as a 1σ equivalent like the session's σ
    (``dzc.zenith.honest_factor``).  Without it, a τ² poorly known from few sessions makes genuine
    nights look like outliers.  With two others the factor is large (45): three sessions rely on
    the Q test instead (:func:`_next_outlier`)."""
    y = np.asarray(y, float)
    s = np.asarray(sigma, float)
    r = np.zeros(len(y))
    factor = _honest_factor(len(y) - 2)
    for i in range(len(y)):
        keep = np.arange(len(y)) != i
        fit = random_effects(y[keep], s[keep])
        tau2 = 0.0 if not math.isfinite(fit.tau) else fit.tau ** 2
        r[i] = (y[i] - fit.mu) / (math.sqrt(s[i] ** 2 + tau2 + fit.sigma_plain ** 2) * factor)
    return r


def _next_outlier(axes: list[tuple[np.ndarray, np.ndarray]], used: np.ndarray) -> tuple[int, str] | None:
    """The used session to set aside next (index, reason), or None."""
    idx = np.flatnonzero(used)
    worst: tuple[float, int, str] | None = None
    for (y, s), axis in zip(axes, ("latitude", "longitude")):
        r = loo_residuals(y[idx], s[idx])
        j = int(np.argmax(np.abs(r)))
        if worst is None or abs(r[j]) > worst[0]:
            worst = (abs(r[j]), int(idx[j]), f"{axis} {r[j]:+.1f} sigma from the other sessions "
                     f"(leave-one-out standardized residual > {OUTLIER_Z:g})")
    if worst[0] > OUTLIER_Z:
        return worst[1], worst[2]
    for (y, s), axis in zip(axes, ("latitude", "longitude")):
        fit = random_effects(y[idx], s[idx])
        if fit.p >= Q_ALPHA:
            continue
        r = loo_residuals(y[idx], s[idx])
        j = int(np.argmax(np.abs(r)))
        rest = np.delete(idx, j)
        after = random_effects(y[rest], s[rest])
        if after.p >= Q_RESTORED:
            return int(idx[j]), (f"{axis}: the sessions disagree (Cochran's Q p = {fit.p:.1e}) and agree "
                                 f"without this one (p = {after.p:.2f})")
    return None


def flag_outliers(axes: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, list[str | None]]:
    """Set aside outlier sessions one at a time (:func:`_next_outlier`) while more than two are
    used.  ``axes``: [(y, σ) of latitude, (y, σ) of longitude].  Returns (used, why)."""
    k = len(axes[0][0])
    used = np.ones(k, bool)
    why: list[str | None] = [None] * k
    while used.sum() > 2:
        nxt = _next_outlier(axes, used)
        if nxt is None:
            break
        used[nxt[0]] = False
        why[nxt[0]] = nxt[1]
    return used, why


# --------------------------------------------------------------------------------------------
# reading and checking result files
# --------------------------------------------------------------------------------------------
def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def check_result(r, name: str) -> None:
    """Refuse (:class:`StationError` naming ``name``) what is not a usable dzc result."""
    if not isinstance(r, dict):
        raise StationError("not a dzc result (a JSON object with the keys of docs/result.md is expected)", name)
    missing = [k for k in REQUIRED_KEYS if k not in r]
    if missing:
        raise StationError(f"not a dzc result (missing keys: {', '.join(missing)})", name)
    for k in _NUMBER_KEYS:
        if not _is_number(r[k]):
            raise StationError(f"{k} is {r[k]!r}: not a usable result (a finite number is expected)", name)
    for k in ("sigma_latitude_arcsec", "sigma_longitude_arcsec"):
        if r[k] <= 0:
            raise StationError(f"{k} is {r[k]!r}: not a usable result (sigma must be positive)", name)
    if r["geodetic_height_m"] is not None and not _is_number(r["geodetic_height_m"]):
        raise StationError(f"geodetic_height_m is {r['geodetic_height_m']!r}: a number is expected", name)


def load_results(paths: Sequence[str | Path]) -> list[dict]:
    """Read and check result.json files (:func:`check_result`); one-line :class:`StationError`
    naming the file for an unreadable file, invalid JSON or a file that is not a dzc result."""
    out = []
    for p in paths:
        try:
            text = Path(p).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise StationError("file not found", p) from None
        except (OSError, UnicodeDecodeError) as exc:
            why = getattr(exc, "strerror", None) or type(exc).__name__
            raise StationError(f"cannot read ({why})", p) from None
        try:
            r = json.loads(text)
        except json.JSONDecodeError as exc:
            raise StationError(f"not valid JSON (line {exc.lineno}: {exc.msg})", p) from None
        check_result(r, str(p))
        out.append(r)
    return out


def distance_m(a: dict, b: dict) -> float:
    """Distance (m) between the geodetic positions of two results: local approximation on the
    WGS84 ellipsoid (meridian and prime-vertical radii at the mean latitude), heights included
    when both are known; exact to < 1 mm over the station radius."""
    lat = math.radians(0.5 * (a["geodetic_latitude_deg"] + b["geodetic_latitude_deg"]))
    s2 = math.sin(lat) ** 2
    n_m = _WGS84_A_M / math.sqrt(1 - _WGS84_E2 * s2)
    m_m = n_m * (1 - _WGS84_E2) / (1 - _WGS84_E2 * s2)
    dn = math.radians(a["geodetic_latitude_deg"] - b["geodetic_latitude_deg"]) * m_m
    de = math.radians(float(wrap_deg(a["geodetic_longitude_deg"] - b["geodetic_longitude_deg"]))) * n_m * math.cos(lat)
    ha, hb = a.get("geodetic_height_m"), b.get("geodetic_height_m")
    du = (ha - hb) if _is_number(ha) and _is_number(hb) else 0.0
    return math.sqrt(dn * dn + de * de + du * du)


def check_same_station(results: Sequence[dict], names: Sequence[str]) -> None:
    """Refuse sessions of different stations: the two farthest apart, when more than
    :data:`STATION_RADIUS_M`, named in the message."""
    worst = (0.0, 0, 0)
    for i in range(len(results)):
        for j in range(i + 1, len(results)):
            d = distance_m(results[i], results[j])
            if d > worst[0]:
                worst = (d, i, j)
    d, i, j = worst
    if d > STATION_RADIUS_M:
        raise StationError(f"not the same station as {names[j]}: the geodetic positions are {d:.1f} m apart "
                           f"(more than {STATION_RADIUS_M:g} m)", names[i])


# --------------------------------------------------------------------------------------------
# the station
# --------------------------------------------------------------------------------------------
def _offsets_arcsec(results: Sequence[dict]) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Offsets (arcsec) from the first session: ΔΦ and ΔΛ·cos Φ₀; returns (y_lat, y_lon, Φ₀, Λ₀)."""
    lat0 = float(results[0]["astronomical_latitude_deg"])
    lon0 = float(results[0]["astronomical_longitude_deg"])
    lat = np.array([r["astronomical_latitude_deg"] for r in results], float)
    lon = np.array([r["astronomical_longitude_deg"] for r in results], float)
    y_lat = (lat - lat0) * 3600.0
    y_lon = wrap_deg(lon - lon0) * 3600.0 * math.cos(math.radians(lat0))
    return y_lat, np.asarray(y_lon, float), lat0, lon0


def _parse_epoch(text) -> datetime | None:
    try:
        return datetime.fromisoformat(str(text).replace("Z", "+00:00"))
    except ValueError:
        return None


def _epoch_range(results: Sequence[dict]) -> tuple[str | None, str | None]:
    """First and last ``epoch_utc`` (by time when parsable, else as text)."""
    epochs = [r["epoch_utc"] for r in results if r.get("epoch_utc")]
    if not epochs:
        return None, None
    parsed = [_parse_epoch(e) for e in epochs]
    if all(p is not None for p in parsed) and len({p.tzinfo is None for p in parsed}) == 1:
        order = sorted(range(len(epochs)), key=lambda i: parsed[i])
    else:
        order = sorted(range(len(epochs)), key=lambda i: str(epochs[i]))
    return epochs[order[0]], epochs[order[-1]]


def _model_keys(results: Sequence[dict], warnings: list[str]) -> dict:
    """``model_xi_arcsec``, ``model_eta_arcsec``, ``model_name`` when every session has them."""
    if not all(r.get(k) is not None for r in results for k in _MODEL_KEYS):
        return {}
    first = {k: results[0][k] for k in _MODEL_KEYS}
    if any(r[k] != first[k] for r in results for k in _MODEL_KEYS):
        warnings.append("the sessions carry different deflection models; the first session's is given")
    return first


def _session_entries(results, names, fits, used, why) -> list[dict]:
    wl = np.zeros(len(results))
    wn = np.zeros(len(results))
    wl[used], wn[used] = fits[0].weights, fits[1].weights
    return [{"file": names[i], "session": r.get("session"), "epoch_utc": r.get("epoch_utc"),
             "astronomical_latitude_deg": r["astronomical_latitude_deg"],
             "astronomical_longitude_deg": r["astronomical_longitude_deg"],
             "sigma_latitude_arcsec": r["sigma_latitude_arcsec"],
             "sigma_longitude_arcsec": r["sigma_longitude_arcsec"],
             "weight_latitude": float(wl[i]), "weight_longitude": float(wn[i]),
             "used": bool(used[i]), "why": why[i]} for i, r in enumerate(results)]


def _deflection(lat_deg, lon_deg, results, used, warnings) -> tuple[float | None, float | None, dict]:
    """ξ, η of the combined position and the mean geodetic position of the used sessions."""
    kept = [r for r, u in zip(results, used) if u]
    geo_lat = float(np.mean([r["geodetic_latitude_deg"] for r in kept]))
    lon_ref = kept[0]["geodetic_longitude_deg"]
    geo_lon = lon_ref + float(np.mean([wrap_deg(r["geodetic_longitude_deg"] - lon_ref) for r in kept]))
    heights = [r["geodetic_height_m"] for r in kept if _is_number(r.get("geodetic_height_m"))]
    geo = {"geodetic_latitude_deg": geo_lat, "geodetic_longitude_deg": geo_lon,
           "geodetic_height_m": float(np.mean(heights)) if heights else None}
    if any(r.get("xi_arcsec") is None or r.get("eta_arcsec") is None for r in kept):
        warnings.append("a session has no xi/eta (its header position is off): the station's xi, eta are not reported")
        return None, None, geo
    xi, eta = deflection_arcsec(lat_deg, lon_deg, geo_lat, geo_lon)
    return float(xi), float(eta), geo


def _warnings(fits, used, why, names, k) -> list[str]:
    w = [f"{names[i]} not used: {why[i]}" for i in range(k) if not used[i]]
    if k == 1:
        w.append("one session only: it is given back as it is; the between-session sigma is unknown")
    for fit, axis in zip(fits, ("latitude", "longitude")):
        if fit.dof > 0 and fit.p < Q_ALPHA:
            w.append(f"the used sessions disagree in {axis} (Cochran's Q = {fit.q:.1f} on {fit.dof} dof, "
                     f"p = {fit.p:.1e})")
    return w


def combine_results(results: list[dict], names: list[str] | None = None) -> dict:
    """The station (the dict written as station.json, docs/station.md) from the result dicts of
    its sessions; ``names`` (e.g. the files) name the sessions in messages and in ``sessions``.
    Raises :class:`StationError` for no results, a result that is not a dzc result, or sessions
    of different stations (more than :data:`STATION_RADIUS_M` apart)."""
    from . import __version__

    if not results:
        raise StationError("no result files given: at least one result.json of 'dzc solve' is needed")
    names = [str(n) for n in names] if names is not None else [f"result #{i + 1}" for i in range(len(results))]
    if len(names) != len(results):
        raise ValueError("combine_results: names and results differ in length")
    for r, n in zip(results, names):
        check_result(r, n)
    check_same_station(results, names)
    y_lat, y_lon, lat0, lon0 = _offsets_arcsec(results)
    s_lat = np.array([r["sigma_latitude_arcsec"] for r in results], float)
    s_lon = np.array([r["sigma_longitude_arcsec"] for r in results], float)
    used, why = flag_outliers([(y_lat, s_lat), (y_lon, s_lon)])
    fits = [random_effects(y_lat[used], s_lat[used]), random_effects(y_lon[used], s_lon[used])]
    lat_deg = lat0 + fits[0].mu / 3600.0
    lon_deg = lon0 + fits[1].mu / (3600.0 * math.cos(math.radians(lat0)))
    warnings = _warnings(fits, used, why, names, len(results))
    xi, eta, geo = _deflection(lat_deg, lon_deg, results, used, warnings)
    kept = [r for r, u in zip(results, used) if u]
    first, last = _epoch_range(kept)
    out = {"astronomical_latitude_deg": lat_deg, "astronomical_longitude_deg": lon_deg,
           "sigma_latitude_arcsec": fits[0].sigma_mu, "sigma_longitude_arcsec": fits[1].sigma_mu,
           **geo, "xi_arcsec": xi, "eta_arcsec": eta, "n_sessions": int(used.sum()),
           "between_session_sigma_latitude_arcsec": _finite_or_none(fits[0].tau),
           "between_session_sigma_longitude_arcsec": _finite_or_none(fits[1].tau),
           "sessions": _session_entries(results, names, fits, used, why),
           "consistency": {axis: {"q": f.q, "dof": f.dof, "p": _finite_or_none(f.p)}
                           for axis, f in zip(("latitude", "longitude"), fits)},
           "epoch_first_utc": first, "epoch_last_utc": last, "method": METHOD,
           "software_version": __version__}
    model = _model_keys(results, warnings)
    out["warnings"] = warnings
    out.update(model)
    return out


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None
