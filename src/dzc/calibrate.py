"""Instrument calibration from sessions of stars: tiltmeter, camera model, encoder, axis pixel
(``dzc calibrate``; the file: docs/calibration.md; applied by :mod:`dzc.instrument`).

Every session is solved as usual (:func:`dzc.solve.solve_sessions`); what the calibration uses
is what the solver measures without the tiltmeter: the astrometric rotation axis A of each
opposite pair (the fixed point of its two plates), the sky directions of the image axes at it,
the plates' rotation, and all frames' star residuals.

* **Tiltmeter.** For a pair (frames i, j) half the difference of the readings removes the zero
  offset: d = (r_i − r_j)/2 = C·M·(A − U), with M = (B_i − B_j)/2 and B_k the sky directions of
  frame k's image +x, +y (rows) in the station's tangent plane; U the plumb line (one per
  station, unknown), C = diag(scale_x, scale_y)·R(angle) the meter (R(α) = [[cos α, sin α],
  [−sin α, cos α]]: its axes turned by α from image +x toward +y).  Least squares over all
  pairs of all sessions; sessions at different tilts (the axis moves, the plumb line does not)
  separate C from U.  A general C (each axis its own angle) gives the non-orthogonality.
* **Encoder.** ROTATANG − (position angle of image +y at the axis) = offset(session) +
  a·cos R + b·sin R (an eccentric encoder disc), least squares.
* **Axis pixel.** The pairs' axis pixels per session, their scatter, a χ² test of the sessions
  against one value, and a linear drift in time.
* **Camera.** :func:`dzc.camera.fit_camera_model` on all frames' identified stars.
* **Reference station** (optional): the known ξ, η give the constant biases of Φ and Λ (a
  clock offset shows as a longitude bias: δt = −bias_lon / (15.0411″/s · cos φ)).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .errors import DzcError, SolveError
from .trajectory import EARTH_ROTATION_RATE_RAD_PER_S
from .geometry import ARCSEC_PER_RAD, gnomonic, lonlat_deg, tangent_basis, unit, unit_from_lonlat_deg, wrap_deg

log = logging.getLogger("dzc.calibrate")

#: sessions whose geodetic positions are closer than this are one station (one plumb line)
STATION_RADIUS_M = 50.0
#: the tiltmeter is "determined" when its scales' σ and the angle's σ are below these
TILT_MAX_SIGMA_SCALE = 0.02
TILT_MAX_SIGMA_ANGLE_DEG = 1.0
#: pairs whose tilt residual exceeds this many rms are left out (once)
CLIP_RMS = 4.0
#: Earth's rotation in longitude per second of time (arcsec/s): a clock offset δt moves Λ by −ω·δt
EARTH_ROTATION_ARCSEC_PER_S = EARTH_ROTATION_RATE_RAD_PER_S * ARCSEC_PER_RAD   # 15.041067″/s
#: alternations of the camera model's fit (per-frame plates ↔ the sensor's distortion)
CAMERA_ITERATIONS = 12
#: a session's axis pixel agrees with the others when the χ² test's p is above this
AXIS_STABLE_P = 0.001


# --------------------------------------------------------------------------- what is measured

@dataclass
class PairObs:
    """One opposite pair as the calibration sees it."""

    session: int                 # index into the sessions (0-based)
    station: int
    frames: tuple[str, str]
    epoch_utc: str
    epoch_jd: float
    axis_dir: np.ndarray         # ITRS unit vector of the astrometric axis
    axis_px: np.ndarray          # (x, y) origin 0
    sky_i: tuple[np.ndarray, np.ndarray]   # sky directions of image +x, +y of frame i at the axis pixel
    sky_j: tuple[np.ndarray, np.ndarray]
    read_i: np.ndarray | None    # raw (TILTX, TILTY) arcsec
    read_j: np.ndarray | None


@dataclass
class FrameObs:
    session: int
    name: str
    rotatang_deg: float | None
    plate: object = field(repr=False)


@dataclass
class SessionObs:
    index: int
    source: str
    result: object = field(repr=False)        # dzc.solve.SessionResult
    station: int = 0

    @property
    def data(self) -> dict:
        return self.result.to_dict()


def _raw(info):
    return None if not info.has_tilt else np.array([info.tilt_x_arcsec, info.tilt_y_arcsec], float)


def observations(sessions: Sequence[SessionObs]) -> tuple[list[PairObs], list[FrameObs]]:
    """The pairs and the paired frames of the solved sessions."""
    from astropy.time import Time

    from .zenith import sky_axes

    pairs, frames = [], []
    for s in sessions:
        r = s.result
        seen = set()
        for p in r.pairs:
            i, j = p.ij
            fi, fj = r.works[i].info, r.works[j].info
            mi, mj = r.plates[i].plate.pixel_to_dir, r.plates[j].plate.pixel_to_dir
            pairs.append(PairObs(session=s.index, station=s.station, frames=(fi.name, fj.name), epoch_utc=p.epoch_utc,
                                 epoch_jd=float(Time(p.epoch_utc, scale="utc").jd), axis_dir=np.asarray(p.axis_dir),
                                 axis_px=np.asarray(p.axis_pixel, float), sky_i=sky_axes(mi, p.axis_pixel),
                                 sky_j=sky_axes(mj, p.axis_pixel), read_i=_raw(fi), read_j=_raw(fj)))
            for k in (i, j):
                if k not in seen:
                    seen.add(k)
                    frames.append(FrameObs(s.index, r.works[k].info.name, r.works[k].info.rotation_deg, r.plates[k].plate))
    return pairs, frames


# --------------------------------------------------------------------------- the tiltmeter

def meter_matrix(scale_x: float, scale_y: float, angle_x_rad: float, angle_y_rad: float | None = None) -> np.ndarray:
    """C = diag(scale_x, scale_y)·[[cos αx, sin αx], [−sin αy, cos αy]] (αy = αx: a rigid meter)."""
    ay = angle_x_rad if angle_y_rad is None else angle_y_rad
    return np.array([[scale_x * math.cos(angle_x_rad), scale_x * math.sin(angle_x_rad)],
                     [-scale_y * math.sin(ay), scale_y * math.cos(ay)]])


@dataclass
class _TiltData:
    a: np.ndarray        # (P, 2) astrometric axis in the station's tangent plane (arcsec)
    M: np.ndarray        # (P, 2, 2) (B_i − B_j)/2
    S: np.ndarray        # (P, 2, 2) (B_i + B_j)/2
    d: np.ndarray        # (P, 2) half differences of the readings
    h: np.ndarray        # (P, 2) half sums
    station: np.ndarray  # (P,) station index (0-based, compact)
    pairs: list


def _tilt_data(pairs: list[PairObs]) -> _TiltData | None:
    use = [p for p in pairs if p.read_i is not None and p.read_j is not None]
    if not use:
        return None
    stations = sorted({p.station for p in use})
    centres = {s: unit(np.sum([p.axis_dir for p in use if p.station == s], axis=0)) for s in stations}
    a, M, S = [], [], []
    for p in use:
        c = centres[p.station]
        _, e, n = tangent_basis(c)
        a.append(gnomonic(p.axis_dir[None], c)[0][0] * ARCSEC_PER_RAD)
        Bi = np.array([[p.sky_i[0] @ e, p.sky_i[0] @ n], [p.sky_i[1] @ e, p.sky_i[1] @ n]])
        Bj = np.array([[p.sky_j[0] @ e, p.sky_j[0] @ n], [p.sky_j[1] @ e, p.sky_j[1] @ n]])
        M.append(0.5 * (Bi - Bj))
        S.append(0.5 * (Bi + Bj))
    d = np.array([0.5 * (p.read_i - p.read_j) for p in use])
    h = np.array([0.5 * (p.read_i + p.read_j) for p in use])
    st = np.array([stations.index(p.station) for p in use])
    return _TiltData(np.array(a), np.array(M), np.array(S), d, h, st, use)


def _tilt_model(x: np.ndarray, D: _TiltData, general: bool) -> tuple[np.ndarray, np.ndarray]:
    """(C, U (stations, 2)) of the parameter vector."""
    k = 4 if general else 3
    C = meter_matrix(x[0], x[1], x[2], x[3] if general else None)
    return C, x[k:].reshape(-1, 2)


def _tilt_residuals(x, D: _TiltData, general: bool, keep: np.ndarray) -> np.ndarray:
    C, U = _tilt_model(x, D, general)
    t = D.a - U[D.station]
    pred = np.einsum("ij,pjk,pk->pi", C, D.M, t)
    return (pred - D.d)[keep].ravel()


def _tilt_lsq(D: _TiltData, general: bool):
    """Least squares of the meter and the stations' plumb lines, one pass of clipping.
    Returns ``(x, cov, rms, keep)``."""
    from scipy.optimize import least_squares

    n_st = int(D.station.max()) + 1
    u0 = [np.mean([D.a[p] - np.linalg.solve(D.M[p], D.d[p]) for p in range(len(D.d)) if D.station[p] == s], axis=0)
          for s in range(n_st)]
    x0 = np.r_[[1.0, 1.0, 0.0] + ([0.0] if general else []), np.ravel(u0)]
    keep = np.ones(len(D.d), bool)
    for _ in range(2):
        sol = least_squares(_tilt_residuals, x0, args=(D, general, keep), method="lm", xtol=1e-12, ftol=1e-12)
        r = sol.fun.reshape(-1, 2)
        dof = r.size - len(x0)
        rms = float(np.sqrt(np.sum(r ** 2) / max(dof, 1)))
        norms = np.full(len(D.d), 0.0)
        norms[keep] = np.hypot(*r.T)
        full = np.hypot(*_tilt_residuals(sol.x, D, general, np.ones(len(D.d), bool)).reshape(-1, 2).T)
        new_keep = full <= CLIP_RMS * max(rms, 1e-6) * math.sqrt(2)
        if np.array_equal(new_keep, keep) or new_keep.sum() * 2 <= len(x0):
            break
        keep, x0 = new_keep, sol.x
    J = sol.jac
    try:
        cov = np.linalg.inv(J.T @ J) * rms ** 2 if dof > 0 else None
    except np.linalg.LinAlgError:
        cov = None
    return sol.x, cov, rms, keep, dof


def fit_tiltmeter(pairs: list[PairObs]) -> tuple[dict, list[dict], dict]:
    """The tiltmeter block (docs/calibration.md), its diagnostics (``tilt_pairs``) and the
    stations' plumb lines ``{station: (unit vector, 2×2 covariance in arcsec², east/north)}``."""
    D = _tilt_data(pairs)
    if D is None or len(D.d) < 3:
        n = 0 if D is None else len(D.d)
        return _undetermined_tilt(f"{n} pair(s) with TILTX/TILTY in both frames: too few"), [], {}
    x, cov, rms, keep, dof = _tilt_lsq(D, general=False)
    xg, covg, _, _, _ = _tilt_lsq(D, general=True)
    sig = np.sqrt(np.clip(np.diag(cov), 0, None)) if cov is not None else np.full(len(x), np.inf)
    nonorth = math.degrees(xg[3] - xg[2])
    s_nonorth = math.degrees(math.sqrt(max(covg[2, 2] + covg[3, 3] - 2 * covg[2, 3], 0.0))) if covg is not None else None
    C = meter_matrix(x[0], x[1], x[2])
    model = "rigid"
    if s_nonorth is not None and abs(nonorth) > max(3 * s_nonorth, 0.05):
        C, model = meter_matrix(*xg[:4]), "general"
    t_sess = _session_tilts(D, x)
    span = max((float(np.hypot(*(t_sess[a] - t_sess[b]))) for a in t_sess for b in t_sess), default=0.0)
    ok = bool(np.all(np.isfinite(sig[:3])) and sig[0] <= TILT_MAX_SIGMA_SCALE and sig[1] <= TILT_MAX_SIGMA_SCALE
              and math.degrees(sig[2]) <= TILT_MAX_SIGMA_ANGLE_DEG)
    reason = (f"from {int(keep.sum())} pairs of {len(set(p.session for p in D.pairs))} session(s), tilts spanning {span:.1f}\""
              + ("" if model == "rigid" else f"; the meter's axes are not orthogonal ({nonorth:+.2f} deg): the general matrix is applied")
              if ok else f"not determined: the axis' tilt spans only {span:.1f}\" over the sessions (σ scale "
              f"{sig[0]:.3f}/{sig[1]:.3f}, σ angle {math.degrees(sig[2]):.2f} deg); observe sessions tilted by ~30\" "
              "in four directions (docs/calibration.md)")
    block = {"determined": ok, "reason": reason,
             "model": "reading = diag(scale_x, scale_y) · R(axes_angle) · (t·ex, t·ey) + zero",
             "scale_x": float(x[0]), "scale_y": float(x[1]), "axes_angle_deg": float(math.degrees(x[2])),
             "sigma_scale_x": _f(sig[0]), "sigma_scale_y": _f(sig[1]), "sigma_axes_angle_deg": _f(math.degrees(sig[2])),
             "nonorthogonality_deg": float(nonorth), "sigma_nonorthogonality_deg": _f(s_nonorth),
             "matrix_model": model, "matrix": C.tolist(), "n_frames": 2 * int(keep.sum()), "n_pairs": int(keep.sum()),
             "n_pairs_rejected": int((~keep).sum()), "n_sessions": len(set(p.session for p in D.pairs)),
             "tilt_span_arcsec": span, "rms_residual_arcsec": rms}
    return block, _tilt_diagnostics(D, x, C), _plumb_lines(D, x, cov)


def _f(v):
    return None if v is None or not math.isfinite(v) else float(v)


def _undetermined_tilt(why: str) -> dict:
    return {"determined": False, "reason": f"not determined: {why}", "scale_x": None, "scale_y": None,
            "axes_angle_deg": None, "sigma_scale_x": None, "sigma_scale_y": None, "sigma_axes_angle_deg": None,
            "matrix": None, "n_frames": 0, "n_pairs": 0, "n_sessions": 0}


def _session_tilts(D: _TiltData, x) -> dict:
    """Each session's mean tilt A − U (arcsec, east/north of its station)."""
    _, U = _tilt_model(x, D, False)
    t = D.a - U[D.station]
    sess = np.array([p.session for p in D.pairs])
    return {int(s): t[sess == s].mean(axis=0) for s in np.unique(sess)}


def _tilt_diagnostics(D: _TiltData, x, C) -> list[dict]:
    _, U = _tilt_model(x, D, False)
    out = []
    for k, p in enumerate(D.pairs):
        astro = D.M[k] @ (D.a[k] - U[D.station[k]])
        cal = np.linalg.solve(C, D.d[k])
        out.append({"session": p.session + 1, "frames": list(p.frames), "epoch_utc": p.epoch_utc,
                    "astrometric_x_arcsec": float(astro[0]), "astrometric_y_arcsec": float(astro[1]),
                    "reading_x_arcsec": float(D.d[k, 0]), "reading_y_arcsec": float(D.d[k, 1]),
                    "calibrated_x_arcsec": float(cal[0]), "calibrated_y_arcsec": float(cal[1])})
    return out


def _plumb_lines(D: _TiltData, x, cov) -> dict:
    """The fitted plumb line of each station (unit vector) and its covariance (arcsec², e/n)."""
    _, U = _tilt_model(x, D, False)
    out = {}
    stations = sorted({p.station for p in D.pairs})
    for k, s in enumerate(stations):
        c = unit(np.sum([p.axis_dir for p in D.pairs if p.station == s], axis=0))
        _, e, n = tangent_basis(c)
        u = unit(c + (U[k, 0] * e + U[k, 1] * n) / ARCSEC_PER_RAD)
        cv = cov[3 + 2 * k:5 + 2 * k, 3 + 2 * k:5 + 2 * k] if cov is not None else np.full((2, 2), np.nan)
        out[s] = (u, cv)
    return out


def session_zero_offsets(pairs: list[PairObs]) -> dict:
    """Each session's tiltmeter zero offset (the mean half sum of its pairs' readings, in the
    meter's axes; the tilt's share C·S·t removed, S = (B_i + B_j)/2 ≈ 0)."""
    D = _tilt_data(pairs)
    if D is None:
        return {}
    sess = np.array([p.session for p in D.pairs])
    return {int(s): D.h[sess == s].mean(axis=0) for s in np.unique(sess)}


# --------------------------------------------------------------------------- the encoder

def _pa_deg(plate, pixel, centre) -> float:
    """Position angle (deg, north through east at ``centre``) of image +y at ``pixel``."""
    from .zenith import sky_axes

    _, e, n = tangent_basis(centre)
    _, ey = sky_axes(plate.pixel_to_dir, pixel)
    return math.degrees(math.atan2(float(ey @ e), float(ey @ n)))


def fit_encoder(frames: list[FrameObs], pairs: list[PairObs]) -> tuple[dict, list[dict]]:
    """The encoder block and its diagnostics (``encoder_frames``)."""
    rows = []
    for s in sorted({f.session for f in frames}):
        sp = [p for p in pairs if p.session == s]
        if not sp:
            continue
        pix = np.mean([p.axis_px for p in sp], axis=0)
        c = unit(np.sum([p.axis_dir for p in sp], axis=0))
        rows += [(s, f.name, f.rotatang_deg, _pa_deg(f.plate, pix, c)) for f in frames if f.session == s and f.rotatang_deg is not None]
    if len(rows) < 6 or len({round(r[2]) % 360 for r in rows}) < 3:
        return {"determined": False, "reason": f"not determined: {len(rows)} frames with ROTATANG at too few angles",
                "n_frames": len(rows)}, []
    best = min((_encoder_lsq(rows, d) for d in (1, -1)), key=lambda r: r["rms_residual_arcsec"])
    return best, best.pop("_diagnostics")


def _encoder_lsq(rows, direction: int) -> dict:
    sess = sorted({r[0] for r in rows})
    R = np.radians([r[2] for r in rows])
    rho = []
    ref = {}
    for s, _, rot, pa in rows:
        v = float(wrap_deg(rot - direction * pa))
        ref.setdefault(s, v)
        rho.append(ref[s] + float(wrap_deg(v - ref[s])))
    rho = np.array(rho) * 3600.0
    X = np.zeros((len(rows), len(sess) + 2))
    for k, r in enumerate(rows):
        X[k, sess.index(r[0])] = 1.0
    X[:, -2], X[:, -1] = np.cos(R), np.sin(R)
    coef, *_ = np.linalg.lstsq(X, rho, rcond=None)
    res = rho - X @ coef
    dof = max(len(rows) - X.shape[1], 1)
    s2 = float(res @ res) / dof
    cov = np.linalg.pinv(X.T @ X) * s2
    a, b = coef[-2], coef[-1]
    e = math.hypot(a, b)
    phase = math.degrees(math.atan2(-a, b)) % 360.0
    J = np.array([[a / e, b / e], [-b / e ** 2, a / e ** 2]]) if e > 0 else np.eye(2)  # d(e, φ)/d(a, b)
    ce = J @ cov[-2:, -2:] @ J.T
    offs = [(coef[k] / 3600.0 + 180.0) % 360.0 - 180.0 for k in range(len(sess))]
    before = rho - X[:, :len(sess)] @ np.linalg.lstsq(X[:, :len(sess)], rho, rcond=None)[0]
    diag = [{"session": r[0] + 1, "frame": r[1], "rotatang_deg": float(r[2]), "astrometric_deg": float(r[3]),
             "residual_arcsec": float(rho[k] - coef[sess.index(r[0])]), "model_arcsec": float(a * math.cos(R[k]) + b * math.sin(R[k]))}
            for k, r in enumerate(rows)]
    return {"determined": True, "reason": f"from {len(rows)} frames of {len(sess)} session(s)",
            "model": "ROTATANG = turn + offset(session) + a·cos(ROTATANG) + b·sin(ROTATANG)", "direction": direction,
            "a_arcsec": float(a), "b_arcsec": float(b), "eccentricity_arcsec": e, "eccentricity_phase_deg": phase,
            "sigma_eccentricity_arcsec": _f(math.sqrt(max(ce[0, 0], 0))),
            "sigma_eccentricity_phase_deg": _f(math.degrees(math.sqrt(max(ce[1, 1], 0)))),
            "offsets_deg": [float(o) for o in offs], "rms_residual_before_arcsec": float(np.sqrt(np.mean(before ** 2))),
            "rms_residual_arcsec": float(math.sqrt(s2)), "n_frames": len(rows), "_diagnostics": diag}


# --------------------------------------------------------------------------- the axis pixel

def fit_axis_pixel(pairs: list[PairObs]) -> tuple[dict, list[dict]]:
    """Stability of the rotation axis' pixel over the sessions (flexure, drift in the mount)."""
    from scipy.special import chdtrc

    if len(pairs) < 2:
        return {"determined": False, "reason": f"not determined: {len(pairs)} pair(s)", "n_pairs": len(pairs)}, []
    P = np.array([p.axis_px for p in pairs])
    t = np.array([p.epoch_jd for p in pairs])
    sess = np.array([p.session for p in pairs])
    per = []
    for s in np.unique(sess):
        q = P[sess == s]
        se = q.std(axis=0, ddof=1) / math.sqrt(len(q)) if len(q) > 1 else np.full(2, np.nan)
        per.append({"session": int(s) + 1, "x_px": float(q[:, 0].mean()), "y_px": float(q[:, 1].mean()),
                    "sigma_x_px": _f(se[0]), "sigma_y_px": _f(se[1]), "n_pairs": int(len(q))})
    within = P - np.array([[next(r for r in per if r["session"] == s + 1)[k] for k in ("x_px", "y_px")] for s in sess])
    dof_w = len(P) - len(per)
    s_within = np.sqrt(np.sum(within ** 2, axis=0) / max(dof_w, 1))
    means = np.array([[r["x_px"], r["y_px"]] for r in per])
    n_s = np.array([r["n_pairs"] for r in per])
    chi2 = float(np.sum((means - np.average(means, axis=0, weights=n_s)) ** 2 * n_s[:, None] / np.maximum(s_within, 1e-9) ** 2))
    dof_c = 2 * (len(per) - 1)
    p = float(chdtrc(dof_c, chi2)) if dof_c > 0 and dof_w > 0 else None
    X = np.c_[np.ones(len(t)), t - t.mean()]
    coef, *_ = np.linalg.lstsq(X, P, rcond=None)
    res = P - X @ coef
    s2 = np.sum(res ** 2, axis=0) / max(len(P) - 2, 1)
    cxx = np.linalg.pinv(X.T @ X)[1, 1]
    span_d = float(t.max() - t.min())
    drift_ok = span_d > 0
    return {"determined": True, "reason": f"from {len(P)} pairs of {len(per)} session(s) over {span_d:.2f} days",
            "mean_x_px": float(P[:, 0].mean()), "mean_y_px": float(P[:, 1].mean()),
            "scatter_x_px": float(P[:, 0].std(ddof=1)), "scatter_y_px": float(P[:, 1].std(ddof=1)),
            "within_session_scatter_x_px": float(s_within[0]), "within_session_scatter_y_px": float(s_within[1]),
            "drift_x_px_per_day": float(coef[1, 0]) if drift_ok else None,
            "drift_y_px_per_day": float(coef[1, 1]) if drift_ok else None,
            "sigma_drift_x_px_per_day": _f(math.sqrt(s2[0] * cxx)) if drift_ok else None,
            "sigma_drift_y_px_per_day": _f(math.sqrt(s2[1] * cxx)) if drift_ok else None,
            "chi2_p": p, "stable": bool(p is None or p >= AXIS_STABLE_P), "n_sessions": len(per), "n_pairs": len(P),
            "n_frames": 2 * len(P), "sessions": per}, \
        [{"session": q.session + 1, "epoch_utc": q.epoch_utc, "x_px": float(q.axis_px[0]), "y_px": float(q.axis_px[1])}
         for q in pairs]


# --------------------------------------------------------------------------- the camera

def fit_camera(sessions: Sequence[SessionObs], base_model: str) -> tuple[dict, dict, list[dict]]:
    """The camera block, its diagnostics (``camera_field``) and what it could not determine."""
    from .camera import CameraFrame, fit_camera_model

    frames = []
    for s in sessions:
        r = s.result
        for w, fp in zip(r.works, r.plates):
            if fp is None or fp.plate is None:
                continue
            real = ~np.asarray(fp.filled, bool)
            frames.append(CameraFrame(xy_px=fp.xy[real], dirs=fp.dirs[real], weights=fp.weights[real],
                                      center_px=np.array(w.info.center_px), shape=w.info.shape,
                                      tangent=fp.plate.tangent, session=s.index, name=w.info.name))
    try:
        fit = fit_camera_model(frames, base_model=base_model, iterations=CAMERA_ITERATIONS)
    except SolveError as exc:
        return {"determined": False, "reason": f"not determined: {exc.message}", "n_frames": len(frames)}, {}, \
            [{"what": "camera", "why": exc.message}]
    return fit.summary, fit.diagnostics, list(fit.undetermined)


# --------------------------------------------------------------------------- a reference station

def reference_block(xi_eta_arcsec: tuple[float, float], sessions: Sequence[SessionObs], plumb: dict) -> dict:
    """The constant biases of Φ and Λ from a station whose deflection is known.

    The measured plumb line is the tiltmeter fit's (one per station) when the tiltmeter is
    determined, else the σ-weighted mean of the sessions' results."""
    stations = {s.station for s in sessions}
    if len(stations) != 1:
        raise DzcError(f"--reference-deflection: the sessions are at {len(stations)} stations (more than "
                       f"{STATION_RADIUS_M:g} m apart); give the sessions of the reference station only")
    lat_g, lon_g = _station_site(sessions)
    if plumb:
        u, cov = next(iter(plumb.values()))
        lon_m, lat_m = lonlat_deg(u)
        s_lat, s_lon = math.sqrt(max(cov[1, 1], 0)), math.sqrt(max(cov[0, 0], 0))
        how = "the tiltmeter fit's plumb line"
    else:
        lat_m, lon_m, s_lat, s_lon = _weighted_position(sessions)
        how = "the sessions' weighted mean (tiltmeter not determined)"
    xi_m = (lat_m - lat_g) * 3600.0
    eta_m = float(wrap_deg(lon_m - lon_g)) * 3600.0 * math.cos(math.radians(lat_g))
    b_lat, b_lon = xi_m - xi_eta_arcsec[0], eta_m - xi_eta_arcsec[1]
    w = EARTH_ROTATION_ARCSEC_PER_S * math.cos(math.radians(lat_g))
    return {"determined": True, "reason": f"measured with {how}, minus the given deflection",
            "xi_arcsec": float(xi_eta_arcsec[0]), "eta_arcsec": float(xi_eta_arcsec[1]),
            "measured_xi_arcsec": xi_m, "measured_eta_arcsec": eta_m,
            "bias_latitude_arcsec": b_lat, "bias_longitude_arcsec": b_lon,
            "sigma_bias_latitude_arcsec": _f(s_lat), "sigma_bias_longitude_arcsec": _f(s_lon),
            "clock_offset_s": -b_lon / w, "sigma_clock_offset_s": _f(s_lon / w),
            "n_frames": sum(len(s.result.works) for s in sessions), "applied": True}


def _station_site(sessions) -> tuple[float, float]:
    v = unit(np.sum([unit_from_lonlat_deg(s.data["geodetic_longitude_deg"], s.data["geodetic_latitude_deg"]) for s in sessions], axis=0))
    lon, lat = lonlat_deg(v)
    return lat, lon


def _weighted_position(sessions) -> tuple[float, float, float, float]:
    d = [s.data for s in sessions]
    wl = np.array([1 / r["sigma_latitude_arcsec"] ** 2 for r in d])
    wo = np.array([1 / r["sigma_longitude_arcsec"] ** 2 for r in d])
    lat = float(np.sum(wl * [r["astronomical_latitude_deg"] for r in d]) / wl.sum())
    lon0 = d[0]["astronomical_longitude_deg"]
    lon = lon0 + float(np.sum(wo * [wrap_deg(r["astronomical_longitude_deg"] - lon0) for r in d]) / wo.sum())
    return lat, lon, 1 / math.sqrt(wl.sum()), 1 / math.sqrt(wo.sum())


# --------------------------------------------------------------------------- all of it

def _stations(sessions: list[SessionObs]) -> None:
    """Number the stations: sessions within STATION_RADIUS_M of a station's first session."""
    firsts: list[np.ndarray] = []
    R = 6_371_000.0
    for s in sessions:
        v = unit_from_lonlat_deg(s.data["geodetic_longitude_deg"], s.data["geodetic_latitude_deg"])
        for k, f in enumerate(firsts):
            if np.linalg.norm(v - f) * R < STATION_RADIUS_M:
                s.station = k
                break
        else:
            s.station = len(firsts)
            firsts.append(v)


def solve_for_calibration(sources: Sequence, settings=None, *, progress: Callable | None = None,
                          workers: int | None = None, warnings: list | None = None) -> list[SessionObs]:
    """Solve each source (a session folder or list of files; each set-up in it is a session of
    its own).  A source that cannot be solved is left out with a warning; none left: SolveError."""
    from .solve import SolveSettings, solve_sessions

    settings = settings if settings is not None else SolveSettings()
    if settings.instrument is not None:
        raise DzcError("calibrate works on the raw readings and the plain plate model: give no --instrument")
    # readings that fail the tilt check must not stop the calibration (it does not use the solver's tilt correction)
    settings = settings.replace(assume_level_arcsec=settings.assume_level_arcsec or 600.0)
    out: list[SessionObs] = []
    failed: list[DzcError] = []
    for src in sources:
        try:
            results = solve_sessions(src, settings, progress=progress, workers=workers)
        except DzcError as exc:
            failed.append(exc)
            if warnings is not None:
                warnings.append(f"{src}: not used ({exc.message})")
            continue
        for r in results:
            out.append(SessionObs(index=len(out), source=str(src), result=r))
    if not out:
        if len(failed) == 1:
            raise failed[0]
        raise SolveError(f"none of the {len(failed)} sessions could be solved; the first: {failed[0].message}",
                         failed[0].path)
    out.sort(key=lambda s: s.data["epoch_utc"] or "")
    for k, s in enumerate(out):
        s.index = k
    _stations(out)
    return out


def calibrate_sessions(sessions: list[SessionObs], *, reference_deflection: tuple[float, float] | None = None,
                       base_model: str = "affine", warnings: Sequence[str] = ()) -> dict:
    """The instrument document (docs/calibration.md) of solved sessions."""
    from . import __version__
    from astropy.time import Time

    _check_one_sensor(sessions)
    pairs, frames = observations(sessions)
    tilt, tilt_diag, plumb = fit_tiltmeter(pairs)
    if not tilt["determined"]:
        plumb = {}
    zeros = session_zero_offsets(pairs)
    encoder, enc_diag = fit_encoder(frames, pairs)
    axis, axis_diag = fit_axis_pixel(pairs)
    camera, cam_diag, undetermined = fit_camera(sessions, base_model)
    undetermined = [{"what": n, "why": b["reason"].removeprefix("not determined: ")} for n, b in (("tiltmeter", tilt), ("camera", camera), ("encoder", encoder),
                                                                  ("axis_pixel", axis)) if not b.get("determined")] + \
        [u for u in undetermined if u.get("what") != "camera"]
    ref = reference_block(reference_deflection, sessions, plumb) if reference_deflection is not None else None
    info = sessions[0].result.works[0].info
    hdr = info.header
    return {"format": "dzc-instrument", "format_version": 1, "software": f"dzc {__version__}",
            "created_utc": Time.now().utc.isot[:19],
            "instrument": {"telescope": _hdr(hdr, "TELESCOP"), "instrument": _hdr(hdr, "INSTRUME"),
                           "sensor_nx_px": info.naxis1, "sensor_ny_px": info.naxis2},
            "sessions": [_session_entry(s, pairs, plumb, zeros) for s in sessions],
            "warnings": list(warnings),
            "tiltmeter": tilt, "camera": camera, "encoder": encoder, "axis_pixel": axis, "reference": ref,
            "undetermined": undetermined,
            "diagnostics": {"tilt_pairs": tilt_diag, "camera_field": cam_diag, "encoder_frames": enc_diag,
                            "axis_pixels": axis_diag}}


def _hdr(hdr, key):
    v = None if hdr is None else hdr.get(key)
    return str(v) if v is not None else None


def _check_one_sensor(sessions) -> None:
    shapes = {s.result.works[0].info.shape for s in sessions}
    if len(shapes) > 1:
        raise DzcError(f"the sessions are of {len(shapes)} sensor sizes ({', '.join(f'{b} x {a}' for a, b in sorted(shapes))}): "
                       "calibrate one instrument at a time")


def _session_entry(s: SessionObs, pairs: list[PairObs], plumb: dict, zeros: dict) -> dict:
    d = s.data
    works = s.result.works
    sp = [p for p in pairs if p.session == s.index]
    entry = {"index": s.index + 1, "source": s.source, "first_frame": works[0].info.name, "last_frame": works[-1].info.name,
             "start_utc": works[0].info.t_mid.isot, "end_utc": works[-1].info.t_mid.isot, "frames": len(works),
             "pairs": len(sp), "station": s.station + 1, "site_lat_deg": d["geodetic_latitude_deg"],
             "site_lon_deg": d["geodetic_longitude_deg"], "site_height_m": d["geodetic_height_m"],
             "astronomical_latitude_deg": d["astronomical_latitude_deg"],
             "astronomical_longitude_deg": d["astronomical_longitude_deg"],
             "axis_tilt_east_arcsec": None, "axis_tilt_north_arcsec": None,
             "tilt_zero_x_arcsec": None, "tilt_zero_y_arcsec": None}
    if s.station in plumb and sp:
        u = plumb[s.station][0]
        _, e, n = tangent_basis(u)
        t = np.mean([gnomonic(p.axis_dir[None], u)[0][0] for p in sp], axis=0) * ARCSEC_PER_RAD
        entry["axis_tilt_east_arcsec"], entry["axis_tilt_north_arcsec"] = float(t[0]), float(t[1])
    if s.index in zeros:
        entry["tilt_zero_x_arcsec"], entry["tilt_zero_y_arcsec"] = (float(v) for v in zeros[s.index])
    return entry


def calibrate(sources: Sequence, settings=None, *, reference_deflection: tuple[float, float] | None = None,
              progress: Callable | None = None, workers: int | None = None) -> dict:
    """Solve the sessions and estimate the instrument: the document of docs/calibration.md.

    ``sources``: session folders (or lists of frame files) of one instrument; ``settings``: a
    :class:`dzc.solve.SolveSettings` (catalogue, plate model, …; no ``instrument``);
    ``reference_deflection``: (ξ, η) arcsec of the station when it is a reference station."""
    warnings: list[str] = []
    sessions = solve_for_calibration(sources, settings, progress=progress, workers=workers, warnings=warnings)
    base = settings.plate_model if settings is not None else "affine"
    base = "affine" if base == "affine+radial" else base      # with a camera model the distortion is the camera's
    return calibrate_sessions(sessions, reference_deflection=reference_deflection, base_model=base, warnings=warnings)
