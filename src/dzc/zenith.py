"""From plate solutions to the plumb line: the rotation-axis point of an opposite pair, the tilt
correction, the session mean with an honest σ, and the joint adjustment of all frames.

Every function works on *pixel → direction maps*: callables taking pixel coordinates
``(N, 2)`` (dzc origin 0) and returning ITRS unit vectors ``(N, 3)``, as
``dzc.plate.PlateSolution.pixel_to_dir`` does.  In ITRS the instrument is fixed, so the
direction of its rotation axis is the same in every frame; when the instrument turns about that
axis the pixel that sees the axis direction stays where it is.  For an opposite pair (a turn of
~180°) that pixel is the only one both frames map to the same direction: the fixed point of the
pair (the papers' solving unit).

The tiltmeter gives the axis' displacement from the plumb line, t = A − U, as components along
the sky directions of image +x and +y plus a zero offset that turns with the instrument: in an
opposite pair the sky directions of +x (and +y) are reversed, so half the difference of the two
readings is the tilt free of the offset.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .geometry import ARCSEC_PER_RAD, east_arc_arcsec, gnomonic, lonlat_deg, tangent_basis, unit, wrap_deg

PixelMap = Callable[[np.ndarray], np.ndarray]


# --------------------------------------------------------------------------- the pair

@dataclass
class AxisPoint:
    """The rotation-axis point of an opposite pair."""

    pixel: np.ndarray            # (x, y) dzc pixels, origin 0
    direction: np.ndarray        # ITRS unit vector of the axis, A
    mismatch_arcsec: float       # |d_i(p) − d_j(p)| at the solution
    iterations: int
    jac_i: np.ndarray = field(repr=False, default=None)   # d(tangent coords of d_i)/d(pixel), rad/px
    jac_j: np.ndarray = field(repr=False, default=None)


#: the step (px) of the axis point's central differences (:func:`_stencil`, :func:`_jacobian`)
_STENCIL_H_PX = 0.5


def _stencil(p: np.ndarray, h: float = _STENCIL_H_PX) -> np.ndarray:
    """The pixel p and its four neighbours ±h in x and y (the central differences of _jacobian)."""
    return np.array([p, p + [h, 0], p - [h, 0], p + [0, h], p - [0, h]])


def _jacobian(dirs: np.ndarray, center: np.ndarray, h: float = _STENCIL_H_PX) -> np.ndarray:
    """d(tangent coordinates about ``center``)/d(pixel) by central differences from a map's
    directions at :func:`_stencil` (rows 1–4)."""
    t = gnomonic(dirs[1:5], center)[0]
    return np.stack([(t[0] - t[1]) / (2 * h), (t[2] - t[3]) / (2 * h)], axis=-1)  # (2 coords, 2 px)


def axis_point(map_i: PixelMap, map_j: PixelMap, start_px: Sequence[float], *, tol_px: float = 1e-7, max_iter: int = 30) -> AxisPoint:
    """The pixel p with map_i(p) = map_j(p) (Newton on the gnomonic coordinates of the difference).

    For a turn near 180° the two maps' Jacobians are nearly opposite, so the system is as well
    conditioned as the plate solutions themselves; convergence takes 2–3 steps from the sensor
    centre."""
    p = np.asarray(start_px, float).copy()
    it = 0
    for it in range(1, max_iter + 1):
        pts = _stencil(p)     # (each map once per step: p and the Jacobian's neighbours)
        ui, uj = map_i(pts), map_j(pts)
        di, dj = ui[0], uj[0]
        center = unit(di + dj)
        r = gnomonic(np.stack([di, dj]), center)[0]
        f = r[0] - r[1]
        J = _jacobian(ui, center) - _jacobian(uj, center)
        step = np.linalg.solve(J, -f)
        p += step
        if np.hypot(*step) < tol_px:
            break
    pts = _stencil(p)
    ui, uj = map_i(pts), map_j(pts)
    di, dj = ui[0], uj[0]
    a = unit(di + dj)
    mism = float(np.linalg.norm(np.cross(di, dj))) * ARCSEC_PER_RAD
    return AxisPoint(pixel=p, direction=a, mismatch_arcsec=mism, iterations=it,
                     jac_i=_jacobian(ui, a), jac_j=_jacobian(uj, a))


def axis_covariance(ap: AxisPoint, cov_i: np.ndarray, cov_j: np.ndarray) -> np.ndarray:
    """Covariance (2×2, east/north tangent coordinates at A, rad²) of the axis direction from the
    covariances of the two frames' directions at the axis pixel.

    With δd the error of a frame's direction at p: (J_i − J_j)·δp = δd_j − δd_i and
    δA = J_i·δp + δd_i; for an exact 180° turn (J_j = −J_i) δA = (δd_i + δd_j)/2."""
    Ji, Jj = ap.jac_i, ap.jac_j
    K = Ji @ np.linalg.inv(Ji - Jj)            # δA = (I − K) δd_i + K δd_j
    I = np.eye(2)
    return (I - K) @ cov_i @ (I - K).T + K @ cov_j @ K.T


def sky_axes(m: PixelMap, p: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (ITRS) of the sky directions in which image +x and +y increase at pixel p."""
    p = np.asarray(p, float)
    pts = np.array([p + [0.5, 0], p - [0.5, 0], p + [0, 0.5], p - [0, 0.5], p])
    d = m(pts)
    c = d[4]
    ex = d[0] - d[1]
    ey = d[2] - d[3]
    ex = unit(ex - (ex @ c) * c)
    ey = unit(ey - (ey @ c) * c)
    return ex, ey


def pair_tilt_vector(tilt_i_arcsec: tuple[float, float], tilt_j_arcsec: tuple[float, float],
                     ex_i: np.ndarray, ey_i: np.ndarray) -> np.ndarray:
    """The axis tilt t = A − U (ITRS vector, radians) from the readings of an opposite pair.

    TILTX_k = t·ex_k + z_x with ex_j = −ex_i (likewise y), so t·ex_i = (TILTX_i − TILTX_j)/2
    free of the zero offset z.  ex_i, ey_i need not be orthogonal (an affine plate): the
    components are solved in their basis."""
    cx = 0.5 * (tilt_i_arcsec[0] - tilt_j_arcsec[0]) / ARCSEC_PER_RAD
    cy = 0.5 * (tilt_i_arcsec[1] - tilt_j_arcsec[1]) / ARCSEC_PER_RAD
    G = np.array([[ex_i @ ex_i, ex_i @ ey_i], [ey_i @ ex_i, ey_i @ ey_i]])
    a, b = np.linalg.solve(G, [cx, cy])       # t = a·ex + b·ey with t·ex = cx, t·ey = cy
    return a * ex_i + b * ey_i


def pair_tilt_half_sum(tilt_i_arcsec: tuple[float, float], tilt_j_arcsec: tuple[float, float],
                       ex_i: np.ndarray, ey_i: np.ndarray) -> np.ndarray:
    """Half the sum of an opposite pair's readings as a sky vector in frame i's axes (radians):
    (t_i − t_j)/2 plus the zero offset (fixed in the instrument).  It measures how the axis tilt
    changed between the two frames (:func:`within_pair_residuals`)."""
    return pair_tilt_vector(tilt_i_arcsec, (-tilt_j_arcsec[0], -tilt_j_arcsec[1]), ex_i, ey_i)


def plumb_line(axis_dir: np.ndarray, tilt_vec: np.ndarray) -> np.ndarray:
    """U = A − t, normalised."""
    return unit(np.asarray(axis_dir) - np.asarray(tilt_vec))


# --------------------------------------------------------------------------- the session

def deflection_arcsec(lat_astro_deg: float, lon_astro_deg: float, lat_geod_deg: float, lon_geod_deg: float) -> tuple[float, float]:
    """ξ = Φ − φ, η = (Λ − λ)·cos φ, in arcsec (Λ − λ wrapped to ±180°)."""
    return (lat_astro_deg - lat_geod_deg) * 3600.0, float(east_arc_arcsec(lon_astro_deg, lon_geod_deg, lat_geod_deg))


@dataclass
class SessionMean:
    lat_deg: float
    lon_deg: float
    sigma_lat_arcsec: float          # honest σ of the mean from the scatter (t-corrected)
    sigma_lon_arcsec: float          # as arc (Λ·cos Φ)
    std_lat_arcsec: float            # scatter of one pair
    std_lon_arcsec: float
    used: np.ndarray                 # bool per pair
    n_used: int


def student_factor(dof: float, level: float = 0.9973) -> float:
    """Factor on s/√n so that |error| > 3σ happens 1 − ``level`` of the time (0.27 %) with ``dof``
    degrees of freedom: t_q(ν)/3, q = (1 + level)/2, the classical Student-t interval of a scatter
    (the session mean's ``scatter_sigma``, the joint adjustment's σ and, at DATA_GUARD_LEVEL, the
    data bound of :func:`honest_sigma`; the session's σ is :func:`honest_factor`'s)."""
    if dof <= 0:
        return float("inf")
    from scipy.special import stdtrit   # t quantile (scipy.stats costs 0.4 s to import)

    return float(stdtrit(dof, 0.5 + level / 2.0) / 3.0)


#: the two-sided level at which the Student-t and the normal quantiles are matched in
#: :func:`honest_factor`
HONEST_LEVEL = 0.995


def honest_factor(dof: float, level: float | None = None) -> float:
    """Factor k(ν) on s/√n for a scatter s with ``dof`` degrees of freedom: Student's t quantile
    over the normal one, k = t_q(ν) / z_q at q = (1 + HONEST_LEVEL)/2 (few pairs make the scatter
    itself uncertain).  k → 1 for many dof, where σ is the standard error and |error| > 3σ happens
    0.27 % of the time; with few dof, |error| > 3σ happens at most 0.48 % of the time (ν → 0;
    0.36 % at ν = 6), so ±3σ covers 99.5 % or more for any number of pairs.  ``level`` replaces
    HONEST_LEVEL (:func:`honest_sigma` uses POSTERIOR_LEVEL with its data bound)."""
    if dof <= 0:
        return float("inf")
    q = 0.5 + (HONEST_LEVEL if level is None else level) / 2.0
    from scipy.special import ndtri, stdtrit

    return float(stdtrit(dof, q) / ndtri(q))


def pair_variance_scale(formal_arcsec: np.ndarray, prior_pair_sigma_arcsec: float | None = None) -> np.ndarray:
    """Each pair's variance relative to the session's typical pair, per axis (latitude, longitude):
    g_k = (τ0² + f_k²) / mean_j(τ0² + f_j²), with τ0 the a-priori per-pair σ of the image motion
    (PRIOR_PAIR_SIGMA_ARCSEC) and f_k the pair's formal (plate) σ, ``formal_arcsec`` (n, 2).

    The pairs of a session are not equally good where frames have few stars: one pair's plate
    solutions may be 0.01″ and another's 1″.  The session mean weights pair k by 1/g_k (the
    inverse of its expected variance) and :func:`honest_sigma` scales its scatter by the same g_k,
    so the variance of the mean is s²/Σ(1/g_k) (s² a typical pair's).  When the formal σ are
    alike, or all well below τ0 (the usual case: 0.01–0.03″ against 0.25″), g_k = 1: the plain
    mean.  Non-finite formal σ count as the largest finite one."""
    tau0 = PRIOR_PAIR_SIGMA_ARCSEC if prior_pair_sigma_arcsec is None else float(prior_pair_sigma_arcsec)
    return (tau0 ** 2 + _finite_formal(formal_arcsec) ** 2) / prior_pair_variance(formal_arcsec, tau0)


def prior_pair_variance(formal_arcsec: np.ndarray, prior_pair_sigma_arcsec: float | None = None) -> np.ndarray:
    """The a-priori variance of the session's typical pair per axis (latitude, longitude; arcsec²):
    s0² = τ0² + mean_k(f_k²), the mean of the pairs' expected variances, by which
    :func:`pair_variance_scale` divides (so the mean of g_k is 1).  :func:`honest_sigma`'s prior."""
    tau0 = PRIOR_PAIR_SIGMA_ARCSEC if prior_pair_sigma_arcsec is None else float(prior_pair_sigma_arcsec)
    return tau0 ** 2 + np.mean(_finite_formal(formal_arcsec) ** 2, axis=0)


def within_weight_damping(between_arcsec: np.ndarray, formal_arcsec: np.ndarray,
                          prior_pair_sigma_arcsec: float | None = None) -> tuple[np.ndarray, float]:
    """``other_ss_rad2`` for :func:`within_pair_residuals`: data independent of the axis pixels'
    residuals that damp their axis weights, the pairs' scatter between them (Σ r_k²/g_k with
    n − 1 dof; ``between_arcsec`` (n, 2) latitude, longitude as arc about their weighted mean)
    and WITHIN_WEIGHT_PRIOR_DOF pairs' worth of the prior (:func:`prior_pair_variance`), as
    (east, north) sums of squares in rad² and their dof."""
    B = np.atleast_2d(np.asarray(between_arcsec, float))
    g = pair_variance_scale(formal_arcsec, prior_pair_sigma_arcsec)
    ss = np.sum(B ** 2 / g, axis=0) + WITHIN_WEIGHT_PRIOR_DOF * prior_pair_variance(formal_arcsec, prior_pair_sigma_arcsec)
    return ss[::-1] / ARCSEC_PER_RAD ** 2, B.shape[0] - 1 + WITHIN_WEIGHT_PRIOR_DOF


def within_pair_arcsec(M: Sequence[np.ndarray], p_px: Sequence[np.ndarray],
                       tilt_half_sum_rad: Sequence[np.ndarray] | None, between_arcsec: np.ndarray,
                       formal_arcsec: np.ndarray, prior_pair_sigma_arcsec: float | None = None,
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The pairs' axis-pixel residuals as :func:`honest_sigma` takes them: :func:`within_pair_residuals`
    with its axis weights damped by :func:`within_weight_damping` (the pairs' scatter
    ``between_arcsec`` (n, 2) and the prior), as (n, 2) (latitude, longitude) arcsec, and their
    leverage dof (latitude, longitude)."""
    damping = within_weight_damping(between_arcsec, formal_arcsec, prior_pair_sigma_arcsec)
    r_en, dof_en = within_pair_residuals(M, p_px, tilt_half_sum_rad, return_dof=True, other_ss_rad2=damping)
    return r_en[:, ::-1] * ARCSEC_PER_RAD, dof_en[::-1]


def _finite_formal(formal_arcsec) -> np.ndarray:
    """The pairs' formal σ (n, 2) with a non-finite value replaced by its axis' largest finite one."""
    F = np.atleast_2d(np.asarray(formal_arcsec, float)).copy()
    for a in range(F.shape[1]):
        bad = ~np.isfinite(F[:, a])
        if bad.any():
            good = F[~bad, a]
            F[bad, a] = good.max() if good.size else 0.0
    return F


def session_mean(lat_deg: Sequence[float], lon_deg: Sequence[float], *, outlier_alpha: float = 0.01,
                 weights: Sequence[float] | np.ndarray | None = None, floor_arcsec: float = 0.0) -> SessionMean:
    """Robust weighted mean of the pairs' (Φ, Λ) and a Student-t σ of it.

    ``weights``: each pair's inverse variance up to a common factor, one per pair (n,) or per axis
    (n, 2: latitude, longitude), e.g. 1 / :func:`pair_variance_scale`; None: equal.  Write
    g_k = mean(1/w)·w_k⁻¹ (a pair's variance relative to the typical pair's).

    The errors of a pair are isotropic on the sky (whole-frame image motion, centroid noise and
    tiltmeter noise have no preferred direction), so the outlier test estimates the scale of the
    scatter from both coordinates together: twice the degrees of freedom of one coordinate,
    which matters with a handful of pairs.

    Outliers: the pair farthest from the weighted mean of the others is tested against the
    others' pooled scatter s² (per typical pair, never below ``floor_arcsec``², e.g. the pairs'
    formal σ): with k pairs, F = Σ_axes d²/(g_i + 1/Σ_others 1/g) / (2 s²) follows F(2, 2(k−2))
    (equal weights: d² / (2 s² (1 + 1/(k−1)))); the pair is rejected when its p-value is below
    ``outlier_alpha / k`` (a family-wise 1 % test), and the test repeats while more than three
    pairs remain.  Unlike a median-absolute-deviation clip, this does not throw away a 2σ pair
    when the others happen to agree closely (4–8 pairs).

    The mean of the kept pairs has σ = s/√Σ(1/g) · t(2(k−1))/3, where s² is the pooled variance and
    the Student-t factor makes |error| > 3σ happen 0.27 % of the time (:func:`student_factor`);
    the session's σ is :func:`honest_sigma`'s."""
    from scipy.special import fdtrc

    lat = np.asarray(lat_deg, float)
    lon = np.asarray(lon_deg, float)
    n = lat.size
    lat0 = float(np.median(lat))
    lon_ref = lon[0]
    c = math.cos(math.radians(lat0))
    x = wrap_deg(lon - lon_ref) * 3600.0 * c         # east-west arc, arcsec, relative to the first pair
    y = (lat - lat0) * 3600.0
    if weights is None:
        G = np.ones((n, 2))
    else:
        wv = np.asarray(weights, float)
        wv = np.repeat(wv.reshape(n, 1), 2, axis=1) if wv.ndim == 1 else wv.reshape(n, 2)
        if not np.all(np.isfinite(wv) & (wv > 0)):
            raise ValueError("session_mean: weights must be finite and positive")
        G = (1.0 / wv) / np.mean(1.0 / wv, axis=0)
    gy, gx = G[:, 0], G[:, 1]
    used = np.ones(n, bool)
    while outlier_alpha > 0 and used.sum() > 3:
        idx = np.flatnonzero(used)
        k = idx.size
        best_p, worst = 1.0, -1
        for i in idx:
            o = idx[idx != i]
            wx, wy = 1.0 / gx[o], 1.0 / gy[o]
            mx, my = np.sum(wx * x[o]) / wx.sum(), np.sum(wy * y[o]) / wy.sum()
            s2 = max((np.sum(wx * (x[o] - mx) ** 2) + np.sum(wy * (y[o] - my) ** 2)) / (2 * (k - 2)),
                     floor_arcsec ** 2, 1e-12)
            F = ((x[i] - mx) ** 2 / (gx[i] + 1.0 / wx.sum()) + (y[i] - my) ** 2 / (gy[i] + 1.0 / wy.sum())) / (2 * s2)
            p = float(fdtrc(2, 2 * (k - 2), F))   # F(2, 2(k-2)) survival
            if p < best_p:
                best_p, worst = p, i
        if best_p >= outlier_alpha / k:
            break
        used[worst] = False
    wx, wy = 1.0 / gx[used], 1.0 / gy[used]
    mx = float(np.sum(wx * x[used]) / wx.sum())
    my = float(np.sum(wy * y[used]) / wy.sum())
    k = int(used.sum())
    if k >= 2:
        sx = float(np.sqrt(np.sum(wx * (x[used] - mx) ** 2) / (k - 1)))   # a typical pair's scatter
        sy = float(np.sqrt(np.sum(wy * (y[used] - my) ** 2) / (k - 1)))
        pooled = math.sqrt((sx ** 2 + sy ** 2) / 2.0)
        t = student_factor(2 * (k - 1))
        sig_x, sig_y = pooled / math.sqrt(wx.sum()) * t, pooled / math.sqrt(wy.sum()) * t
    else:
        sx = sy = sig_x = sig_y = float("nan")
    lat_m = lat0 + my / 3600.0
    lon_m = lon_ref + mx / 3600.0 / c
    lon_m = wrap_deg(lon_m)
    return SessionMean(lat_deg=lat_m, lon_deg=lon_m if lon_m != -180.0 else 180.0, sigma_lat_arcsec=sig_y,
                       sigma_lon_arcsec=sig_x, std_lat_arcsec=sy, std_lon_arcsec=sx, used=used, n_used=k)


# --------------------------------------------------------------------------- joint adjustment

@dataclass
class JointSolution:
    pixel: np.ndarray
    axis_direction: np.ndarray
    tilt_vector: np.ndarray
    plumb: np.ndarray
    lat_deg: float
    lon_deg: float
    sigma_lat_arcsec: float
    sigma_lon_arcsec: float
    rms_arcsec: float


def _gauss_newton_2(resid, p0: np.ndarray, *, h_px: float = 1e-3, tol_px: float = 1e-10, max_iter: int = 30) -> np.ndarray:
    """The minimum of |resid(p)|² over a pixel p (2 values) by Gauss–Newton steps with a
    central-difference Jacobian (step ``h_px``): the frames' maps are smooth and nearly linear
    over a pixel, so it converges in 2–4 steps; stops when a step is below ``tol_px``.  (What
    scipy.optimize.least_squares did here, without its ~80 ms import in every solve.)"""
    p = np.asarray(p0, float).copy()
    for _ in range(max_iter):
        r = resid(p)
        J = np.empty((len(r), 2))
        for j in range(2):
            e = np.zeros(2)
            e[j] = h_px
            J[:, j] = (resid(p + e) - resid(p - e)) / (2.0 * h_px)
        step, *_ = np.linalg.lstsq(J, -r, rcond=None)
        p = p + step
        if not np.all(np.isfinite(p)):
            raise ArithmeticError("the joint adjustment diverged")
        if np.max(np.abs(step)) < tol_px:
            break
    return p


def joint_adjustment(maps: Sequence[PixelMap], start_px: Sequence[float], *,
                     tilts_arcsec: Sequence[tuple[float, float] | None] | None = None) -> JointSolution:
    """One axis pixel and one axis direction for all frames: minimise Σ_k |d_k(p) − A|² over the
    pixel p (A the mean direction), then the tilt from all readings at once: TILTX_k = t·ex_k + z_x,
    TILTY_k = t·ey_k + z_y with t (2 components, fixed on the Earth) and the zero offset z (fixed in
    the instrument) as unknowns.  σ from the residual scatter of the frames' directions."""
    maps = list(maps)
    p0 = np.asarray(start_px, float)

    def resid(p):
        d = np.array([m(p[None])[0] for m in maps])
        a = unit(d.mean(axis=0))
        return gnomonic(d, a)[0].ravel() * ARCSEC_PER_RAD

    p = _gauss_newton_2(resid, p0)
    d = np.array([m(p[None])[0] for m in maps])
    a = unit(d.mean(axis=0))
    r = gnomonic(d, a)[0] * ARCSEC_PER_RAD
    k = len(maps)
    rms = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))
    t_vec = np.zeros(3)
    _, e, n = tangent_basis(a)
    if tilts_arcsec is not None and all(t is not None for t in tilts_arcsec) and k >= 3:
        rows, rhs = [], []
        for m, (tx, ty) in zip(maps, tilts_arcsec):
            ex, ey = sky_axes(m, p)
            rows.append([ex @ e, ex @ n, 1.0, 0.0])
            rhs.append(tx / ARCSEC_PER_RAD)
            rows.append([ey @ e, ey @ n, 0.0, 1.0])
            rhs.append(ty / ARCSEC_PER_RAD)
        x, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
        t_vec = x[0] * e + x[1] * n
    u = plumb_line(a, t_vec)
    lon, lat = lonlat_deg(u)
    # the frames' directions at p scatter around A: σ of the mean per component
    sig = np.sqrt(np.sum(r ** 2, axis=0) / max(k - 1, 1)) / math.sqrt(k) * student_factor(max(k - 2, 1))
    return JointSolution(pixel=p, axis_direction=a, tilt_vector=t_vec, plumb=u, lat_deg=lat, lon_deg=lon,
                         sigma_lat_arcsec=float(sig[1]), sigma_lon_arcsec=float(sig[0]), rms_arcsec=rms)


# --------------------------------------------------------------------------- the honest σ

#: a-priori σ of one pair's plumb line per axis (arcsec): the image motion of short exposures
#: through the turbulent atmosphere, 0.15–0.3" per pair for 0.1–1 s exposures (Hirt et al. 2010,
#: J. Geodesy 84; Bürki et al. 2004); plus the tiltmeter's noise.  Used as the prior of the
#: per-pair variance (docs/method.md, "Uncertainty"); it matters for 1–3 pairs only.
PRIOR_PAIR_SIGMA_ARCSEC = 0.25
#: degrees of freedom of that prior (how many pairs' worth of scatter it is worth)
PRIOR_DOF = 2.5
#: the model's own error (refraction model, catalogue frame, plate model), per axis, arcsec: noise-free
#: simulated sessions are right to 0.0024"; added in quadrature, not reduced by the number of pairs
MODEL_FLOOR_ARCSEC = 0.005
#: the two axes are pooled only when an F-test does not find them different at this level
ANISOTROPY_ALPHA = 0.30
#: ... and when the axes have at least this many degrees of freedom from the data on average (4
#: pairs with the within-pair residuals, 7 without; the within-pair dof are shared between the axes
#: by leverage, so one axis may hold fewer).  A pooled axis keeps its own variance when that is the
#: larger (so an anisotropy the F-test misses does not shrink the noisy axis' σ), and gains only
#: the pooled dof
POOL_MIN_DOF = 6
#: the data alone bound σ from below (n ≥ 2): 3σ is never less than the Student-t interval of the
#: pairs' own scatter at this two-sided level, t_q(ν)·s/√n with q = (1 + level)/2, so that
#: |error| > 3σ happens at most 1 − level of the time whatever the true per-pair σ (a prior that
#: is too narrow for the night, e.g. 80 ms timing errors, cannot make σ confidently small)
DATA_GUARD_LEVEL = 0.995
#: the level of the posterior's t factor in :func:`honest_sigma` from 2 pairs on (k = t_q(ν)/z_q,
#: q = (1 + level)/2): lower than HONEST_LEVEL because the data bound above already holds the
#: coverage for any per-pair σ; with 0.995 here too, σ was 1.45–1.5 × the RMS error at 4 pairs
#: (k(6) = 1.54 against 1.44).  One pair (no data bound) keeps HONEST_LEVEL
POSTERIOR_LEVEL = 0.99
#: the prior also yields to data smaller than it once they have this many dof (4 pairs)
YIELD_MIN_DOF = 6
#: dof thresholds (POOL_MIN_DOF, YIELD_MIN_DOF) are met within this: the leverage dof of 4 pairs
#: sum to 2n − 2 = 6 only up to rounding (6 − 1.8e-15 in 14 % of rendered 4-pair sessions,
#: which were then neither pooled nor yielded)
DOF_TOLERANCE = 1e-9
#: reweighting passes of the common axis pixel in :func:`within_pair_residuals`
WITHIN_WEIGHT_ITERATIONS = 4
#: pairs' worth of the prior (PRIOR_PAIR_SIGMA_ARCSEC) in the axis weights of those passes, with
#: the pairs' scatter between them (:func:`within_pair_residuals` ``other_ss_rad2``)
WITHIN_WEIGHT_PRIOR_DOF = 1.0
#: the share of the pairs' formal (plate) σ that is common to all pairs of a session and so not
#: averaged down: the pairs see the same stars at nearly the same sensor positions, so a misfit of
#: the plate model (unmodelled distortion with few stars) repeats from pair to pair
PLATE_COMMON_FACTOR = 1.0


@dataclass
class Uncertainty:
    """The honest σ of a session mean (per axis) and how it was found (docs/method.md)."""

    sigma_lat_arcsec: float
    sigma_lon_arcsec: float              # as arc (Λ·cos Φ)
    sigma_arcsec: float | None           # the pooled σ when the axes agree, else None
    pair_sigma_lat_arcsec: float         # estimated σ of one pair (posterior scale)
    pair_sigma_lon_arcsec: float
    dof_lat: float                       # posterior degrees of freedom (prior + data)
    dof_lon: float
    pooled: bool
    anisotropy_p: float | None           # p-value of the F-test of equal axis variances (None: too few dof)
    n_pairs: int
    between: dict                        # scatter of the pairs' values: s per axis and its dof
    within: dict                         # scatter of the pairs' axis pixels (on the sky): s per axis and dof
    formal_lat_arcsec: float             # the plate solutions' formal σ of the mean
    formal_lon_arcsec: float
    systematic_lat_arcsec: float = 0.0   # terms not reduced by averaging (an assumed level)
    systematic_lon_arcsec: float = 0.0
    plate_common_lat_arcsec: float = 0.0   # the plate solutions' error common to the pairs (PLATE_COMMON_FACTOR)
    plate_common_lon_arcsec: float = 0.0
    data_bound_lat_arcsec: float = 0.0     # the data's own Student-t bound on σ of the mean (DATA_GUARD_LEVEL)
    data_bound_lon_arcsec: float = 0.0
    prior_pair_sigma_arcsec: float = PRIOR_PAIR_SIGMA_ARCSEC
    prior_dof: float = PRIOR_DOF
    floor_arcsec: float = MODEL_FLOOR_ARCSEC
    effective_pairs_lat: float | None = None   # Σ 1/g_k (pair_variance_scale): n when the pairs are alike
    effective_pairs_lon: float | None = None

    def to_dict(self) -> dict:
        return {
            "model": "per-pair variance s^2 * g_k, g_k = (prior^2 + formal_k^2) / mean: prior (scaled inverse "
                     "chi-square) updated with the pairs' scatter and the scatter of their axis pixels, each scaled "
                     "by 1/g_k; mean weighted by 1/g_k; sigma = s/sqrt(n_eff) * t(0.995, dof)/z(0.995), "
                     "n_eff = sum 1/g_k, never below the pairs' own Student-t bound t(0.9975, dof) * s/sqrt(n_eff) "
                     "/ 3; plus the plate solutions' common error, the floor and systematic terms",
            "pairs": self.n_pairs,
            "effective_pairs_latitude": self.effective_pairs_lat, "effective_pairs_longitude": self.effective_pairs_lon,
            "pooled": self.pooled, "anisotropy_p": self.anisotropy_p,
            "pair_sigma_latitude_arcsec": self.pair_sigma_lat_arcsec,
            "pair_sigma_longitude_arcsec": self.pair_sigma_lon_arcsec,
            "dof_latitude": self.dof_lat, "dof_longitude": self.dof_lon,
            "between_pairs": self.between, "within_pairs": self.within,
            "formal_sigma_latitude_arcsec": self.formal_lat_arcsec,
            "formal_sigma_longitude_arcsec": self.formal_lon_arcsec,
            "systematic_latitude_arcsec": self.systematic_lat_arcsec,
            "systematic_longitude_arcsec": self.systematic_lon_arcsec,
            "plate_common_latitude_arcsec": self.plate_common_lat_arcsec,
            "plate_common_longitude_arcsec": self.plate_common_lon_arcsec,
            "data_bound_latitude_arcsec": self.data_bound_lat_arcsec,
            "data_bound_longitude_arcsec": self.data_bound_lon_arcsec,
            "prior_pair_sigma_arcsec": self.prior_pair_sigma_arcsec, "prior_dof": self.prior_dof,
            "floor_arcsec": self.floor_arcsec,
        }


def within_pair_residuals(M: Sequence[np.ndarray], p_px: Sequence[np.ndarray],
                          tilt_half_sum_rad: Sequence[np.ndarray] | None = None, *,
                          return_dof: bool = False, axis_weights: Sequence[float] | None = None,
                          other_ss_rad2: tuple[Sequence[float], float] | None = None,
                          ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """The pairs' axis pixels as sky errors (east, north; radians), about their common value.

    For an opposite pair (maps d_i, d_j, Jacobians J_i, J_j at the axis pixel) the errors δd_i,
    δd_j of the two frames' directions (image motion, timing, centroids) move the axis pixel by
    δp with M·δp = (δd_j − δd_i)/2, M = (J_i − J_j)/2, while the pair's axis direction moves by
    (δd_i + δd_j)/2: the same variance, independent of it.  A real difference of the two frames'
    axis tilts t_i, t_j moves the pixel too, by M·δp = (t_j − t_i)/2; the tiltmeter measures it up
    to its zero offset, which is fixed in the instrument and so absorbed by the common pixel:
    ``tilt_half_sum_rad[k]`` is the sky vector of (TILT_i + TILT_j)/2 in frame i's axes (see
    :func:`pair_tilt_vector`; half the sum instead of half the difference).

    Returns the residuals r_k = M_k (p_k − p̄) + v_k (k, 2) after the least-squares p̄ (2 unknowns),
    weighted per sky axis by the residuals' own variance (iterated).  The weights matter when
    the axes' noise differs (timing errors: longitude only): the pairs' sensors are turned by
    45° steps, so an unweighted p̄ carries the noisy axis' errors into the quiet axis' residuals
    of the other pairs (at 4 pairs, 0.7″ east / 0.18″ north noise read as 0.64″ / 0.33″;
    weighted, 0.74″ / 0.21″).

    Weighted by their own variance alone, the residuals feed back on their weights: with few
    pairs the axis that starts a little quieter gets the larger weight, fits p̄ closer, and
    comes out quieter still.  At 4 pairs 8 % of isotropic draws then read an axis' variance
    below 0.1 of the truth (1.7 % for fixed true weights, a χ² with 3 dof) and a 0.36″ axis
    of an anisotropic night 3.5 %.  ``other_ss_rad2`` = ((east, north) sums of squares, dof), from
    data independent of these residuals (the pairs' scatter between them, a prior), damps
    that: each axis' variance for the weights is (SS_other + Σ r²)/(dof_other + n − 1), which
    reads 2.4 % and 2.0 % in those cases (``tests/test_honest.py``).  ``axis_weights`` (east,
    north) fixes the weights instead (no iteration).

    With ``return_dof`` also the residuals' degrees of freedom per sky axis (east, north): the
    2n − 2 of the fit shared by leverage, Σ (1 − h_kk) over each axis' rows of the weighted hat
    matrix.  They are n − 1 each when the axes are alike; with a noisy and a quiet axis p̄ is
    fixed by the quiet one, whose residuals then hold fewer than n − 1 dof and the noisy one's
    nearly n (counting n − 1 for both over-states the noisy axis' variance by n/(n − 1): at 4
    pairs its scatter by 15 %)."""
    M = [np.asarray(m, float) for m in M]
    q = [m @ np.asarray(p, float) for m, p in zip(M, p_px)]
    if tilt_half_sum_rad is not None:
        q = [qi + np.asarray(v, float) for qi, v in zip(q, tilt_half_sum_rad)]
    fixed = axis_weights is not None
    w = np.asarray(axis_weights, float) / np.max(axis_weights) if fixed else np.ones(2)
    passes = 1 if fixed else WITHIN_WEIGHT_ITERATIONS
    for it in range(passes):
        N = sum(m.T @ (w[:, None] * m) for m in M)
        b = sum(m.T @ (w * qi) for m, qi in zip(M, q))
        pbar = np.linalg.lstsq(N, b, rcond=None)[0]
        r = np.array([qi - m @ pbar for m, qi in zip(M, q)])
        var = np.mean(r ** 2, axis=0)
        if other_ss_rad2 is not None:
            var = (np.asarray(other_ss_rad2[0], float) + np.sum(r ** 2, axis=0)) / (other_ss_rad2[1] + len(M) - 1)
        if it == passes - 1 or len(M) < 3 or not np.all(var > 0):
            break                    # (the residuals and the dof below are of the same weights)
        w = var.max() / var          # 1/variance per axis, scaled (only the ratio matters)
    if not return_dof:
        return r
    A = np.concatenate(M)                                   # (2n, 2): rows east, north of each pair
    wr = np.tile(w, len(M))
    N = A.T @ (wr[:, None] * A)
    h = wr * np.einsum("ij,jk,ik->i", A, np.linalg.pinv(N), A)   # leverages, Σ h = rank(N)
    dof = np.array([np.sum(1.0 - h[0::2]), np.sum(1.0 - h[1::2])])
    return r, dof


def _posterior_variance(s0_sq: float, ss: float, dof: float, prior_dof: float,
                        yield_dof: float | None = None) -> tuple[float, float]:
    """Per-pair variance (arcsec²) and its dof from the prior s0² (``prior_dof`` pairs' worth) and
    the data's sum of squares ``ss`` with ``dof``: s² = (ν0·s0² + SS)/(ν0 + ν).

    A prior that yields to data that contradict it: its weight shrinks by s0²/ŝ² when the data's
    variance ŝ² exceeds it (only ever a larger σ), and, once the data have YIELD_MIN_DOF dof of
    their own (then the classical Student-t interval holds without it), by (ŝ²/s0²)² when it is
    smaller: a quiet axis is not held up by the prior (its share ν0·s0² of the sum of squares
    shrinks with ŝ², not only its dof).  ``yield_dof``: the dof that decide the latter (default
    ``dof``; :func:`honest_sigma` gives the larger of the axis' own and the axes' mean dof,
    pooled or not).  Thresholds are met within DOF_TOLERANCE."""
    r = 1.0
    if dof > 0 and ss > 0:
        v = ss / dof
        r = min(1.0, s0_sq / v) if (dof if yield_dof is None else yield_dof) < YIELD_MIN_DOF - DOF_TOLERANCE \
            else min(s0_sq / v, (v / s0_sq) ** 2)
    nu0 = prior_dof * r
    nu = nu0 + dof
    return (nu0 * s0_sq + ss) / nu, nu


def honest_sigma(between_arcsec: np.ndarray, within_arcsec: np.ndarray | None, formal_arcsec: np.ndarray, *,
                 within_dof: Sequence[float] | None = None,
                 prior_pair_sigma_arcsec: float = PRIOR_PAIR_SIGMA_ARCSEC, prior_dof: float = PRIOR_DOF,
                 floor_arcsec: float = MODEL_FLOOR_ARCSEC, systematic_arcsec: tuple[float, float] = (0.0, 0.0),
                 anisotropy_alpha: float = ANISOTROPY_ALPHA,
                 plate_common_factor: float = PLATE_COMMON_FACTOR, weighted: bool = True) -> Uncertainty:
    """σ of the mean of n pairs, per axis, for any n ≥ 1 (docs/method.md, "Uncertainty").

    ``between_arcsec`` (n, 2): the pairs' values (latitude, longitude as arc) minus their mean
    (weighted by 1 / :func:`pair_variance_scale` as :func:`session_mean` does, or plain with
    ``weighted=False``);
    ``within_arcsec`` (n, 2) or None: :func:`within_pair_residuals` as (north, east) arcsec, an
    independent estimate of the same per-pair variance, with ``within_dof`` (latitude, longitude)
    degrees of freedom (default n − 1 each; :func:`within_pair_residuals` ``return_dof`` gives them
    as east, north); ``formal_arcsec`` (n, 2): the pairs' formal σ (latitude, longitude).

    Per axis the per-pair variance has the prior s0² = prior² + mean(formal²) worth ``prior_dof``
    pairs (a scaled inverse chi-square); the data add their sums of squares and dof:
    s² = (ν0·s0² + SS)/(ν0 + ν).  The prior yields to data that contradict it (its weight shrinks
    by s0²/ŝ² when the data's variance ŝ² is larger) and, once the data have YIELD_MIN_DOF dof
    (the axis' own or the axes' mean, whichever is larger: leverage shares the within-pair dof
    unevenly), to quieter data (by (ŝ²/s0²)²).  The mean's σ is s/√n · :func:`honest_factor` (ν0 + ν) at
    POSTERIOR_LEVEL, and never
    less than the data's own Student-t bound t_q(ν)·ŝ/√n / 3 (q from DATA_GUARD_LEVEL), so that
    |error| > 3σ happens at most 0.5 % of the time under the model whatever the true per-pair σ
    (0.27 % for many pairs), continuous from one pair (prior only) to many (×1).  The axes are
    pooled (one s for both, twice the dof) when they have ≥ POOL_MIN_DOF dof on average and an F-test does not
    find their variances different; a pooled axis keeps its own variance when that is the larger.
    Added in quadrature and not averaged down: the plate solutions' common error
    (``plate_common_factor`` × the harmonic mean of the pairs' formal variances, i.e. their rms
    formal σ when they are alike), the model floor and the
    ``systematic_arcsec`` terms (e.g. an assumed level without tiltmeter readings).

    Pairs of unequal quality (``weighted``, the default): pair k's variance is taken as s²·g_k,
    g_k from :func:`pair_variance_scale` (its formal σ against the prior's image motion), so every
    sum of squares above is Σ r_k²/g_k, the mean's variance is s²/Σ(1/g_k) instead of s²/n, and
    the plate solutions' common error is not raised by a poor pair (the harmonic mean above).  With alike formal σ
    (g_k = 1) this is the unweighted model."""
    from scipy.special import fdtr

    B = np.atleast_2d(np.asarray(between_arcsec, float))
    n = B.shape[0]
    F = _finite_formal(formal_arcsec)
    G = pair_variance_scale(F, prior_pair_sigma_arcsec) if weighted else np.ones_like(B)
    n_eff = np.sum(1.0 / G, axis=0)                  # Σ 1/g_k per axis (n when the pairs are alike)
    ss = np.sum(B ** 2 / G, axis=0)
    dof = np.full(2, float(n - 1))
    between = {"s_latitude_arcsec": float(math.sqrt(ss[0] / dof[0])) if n > 1 else None,
               "s_longitude_arcsec": float(math.sqrt(ss[1] / dof[1])) if n > 1 else None, "dof": n - 1}
    within = {"s_latitude_arcsec": None, "s_longitude_arcsec": None, "dof": 0}
    if within_arcsec is not None and n > 1:
        W = np.atleast_2d(np.asarray(within_arcsec, float))
        ssw = np.sum(W ** 2 / G, axis=0)
        dw = np.full(2, float(n - 1)) if within_dof is None else np.clip(np.asarray(within_dof, float), 1e-6, None)
        ss = ss + ssw
        dof = dof + dw
        within = {"s_latitude_arcsec": float(math.sqrt(ssw[0] / dw[0])),
                  "s_longitude_arcsec": float(math.sqrt(ssw[1] / dw[1])),
                  "dof": n - 1, "dof_latitude": float(dw[0]), "dof_longitude": float(dw[1])}
    s0_sq = prior_pair_variance(F, prior_pair_sigma_arcsec)   # the typical pair's (mean of g = 1)
    p_aniso = None
    pooled = False
    mean_dof = dof.sum() / 2.0       # leverage moves within-pair dof between the axes
    if mean_dof >= POOL_MIN_DOF - DOF_TOLERANCE and min(ss) > 0:
        ratio = (ss[0] / dof[0]) / (ss[1] / dof[1])
        cdf = float(fdtr(dof[0], dof[1], ratio))   # F(dof0, dof1) cdf
        p_aniso = 2.0 * min(cdf, 1.0 - cdf)
        pooled = p_aniso >= anisotropy_alpha
    # each axis yields on the axes' mean dof: leverage shares the within-pair dof unevenly, so at 4
    # pairs one axis holds fewer than 6 in practically every session (the quiet axis of an
    # anisotropic night about 5.3, the smaller of alike axes 5.4–6.0), and an axis below
    # YIELD_MIN_DOF kept its σ at the prior's 0.25″: σ/RMS 2.3 at 4–7 pairs with 0.12″/0.5″ image
    # motion, and 1.66 at 4 pairs of a quiet 0.08″ night (bench_sigma_model --axis-fit; 1.32 now)
    yd = [max(float(dof[a]), mean_dof) for a in range(2)]
    own = [_posterior_variance(float(s0_sq[a]), float(ss[a]), float(dof[a]), prior_dof, yd[a]) for a in range(2)]
    if pooled:
        s_sq, nu = _posterior_variance(float(s0_sq.mean()), float(ss.sum()), float(dof.sum()), prior_dof)
        s_post = np.maximum(s_sq, [u[0] for u in own])     # pooling never lowers an axis' variance
        nu_post = np.full(2, nu)
    else:
        s_post = np.array([u[0] for u in own])
        nu_post = np.array([u[1] for u in own])
    # one pair has no data bound: its σ is the prior's predictive at the full HONEST_LEVEL
    factor = np.array([honest_factor(v, POSTERIOR_LEVEL if n > 1 else HONEST_LEVEL) for v in nu_post])
    sig_mean = np.sqrt(s_post / n_eff) * factor
    guard = np.zeros(2)
    if n > 1:      # the data's own Student-t bound (DATA_GUARD_LEVEL), with the pooled dof if pooled
        v_data, nu_data = ss / dof, dof
        if pooled:
            v_data, nu_data = np.maximum(ss.sum() / dof.sum(), v_data), np.full(2, dof.sum())
        guard = np.sqrt(v_data / n_eff) * np.array([student_factor(v, DATA_GUARD_LEVEL) for v in nu_data])
        sig_mean = np.maximum(sig_mean, guard)
    sys_ = np.asarray(systematic_arcsec, float)
    # the part of the formal σ all pairs can share: the harmonic mean of their formal variances
    # (the rms when they are alike; a poor pair's own plate error is not common to the good ones)
    plate_common = plate_common_factor / np.sqrt(np.mean(1.0 / np.maximum(F, 1e-9) ** 2, axis=0))
    sig = np.sqrt(sig_mean ** 2 + plate_common ** 2 + floor_arcsec ** 2 + sys_ ** 2)
    formal = np.sqrt(np.sum(F ** 2 / G ** 2, axis=0)) / n_eff        # of the weighted mean
    return Uncertainty(
        sigma_lat_arcsec=float(sig[0]), sigma_lon_arcsec=float(sig[1]),
        sigma_arcsec=float(sig.max()) if pooled and abs(sys_[0] - sys_[1]) < 1e-12 else None,
        pair_sigma_lat_arcsec=float(math.sqrt(s_post[0])), pair_sigma_lon_arcsec=float(math.sqrt(s_post[1])),
        dof_lat=float(nu_post[0]), dof_lon=float(nu_post[1]), pooled=pooled, anisotropy_p=p_aniso, n_pairs=n,
        between=between, within=within, formal_lat_arcsec=float(formal[0]), formal_lon_arcsec=float(formal[1]),
        systematic_lat_arcsec=float(sys_[0]), systematic_lon_arcsec=float(sys_[1]),
        plate_common_lat_arcsec=float(plate_common[0]), plate_common_lon_arcsec=float(plate_common[1]),
        data_bound_lat_arcsec=float(guard[0]), data_bound_lon_arcsec=float(guard[1]),
        prior_pair_sigma_arcsec=prior_pair_sigma_arcsec, prior_dof=prior_dof, floor_arcsec=floor_arcsec,
        effective_pairs_lat=float(n_eff[0]), effective_pairs_lon=float(n_eff[1]))


@dataclass
class TiltCheck:
    """Do the tiltmeter readings follow the astrometric axis?  (docs/method.md, "Tilt check")"""

    gain: float | None               # fitted factor on the readings (1 expected; −1: reversed sign; 0: stuck)
    sigma_gain: float | None
    ok: bool
    reason: str
    #: whether the readings could be checked: False when the instrument's tilt changed too little
    #: during the session, against the pairs' scatter (a meter with reversed signs or turned axes
    #: then goes unnoticed)
    checked: bool = True

    def to_dict(self) -> dict:
        return {"gain": self.gain, "sigma_gain": self.sigma_gain, "ok": self.ok, "checked": self.checked,
                "reason": self.reason}


def tilt_gain(axis_en_rad: np.ndarray, tilt_en_rad: np.ndarray, M: Sequence[np.ndarray], p_px: np.ndarray,
              half_sum_en_rad: np.ndarray) -> tuple[float | None, float | None, int]:
    """Least-squares factor g on the tilt readings that best explains the pairs' axes.

    Between pairs the astrometric axis A_k moves with the instrument's tilt: A_k = U + g·t_k;
    within a pair the axis pixel moves with the difference of the two frames' tilts:
    M_k p_k = M_k p̄ − g·v_k (v_k: :func:`within_pair_residuals`' half-sum vector).  Unknowns U
    (2), p̄ (2), g.  Returns (g, σ_g, degrees of freedom); (None, None, dof) when it cannot be told."""
    n = len(M)
    rows, rhs = [], []
    for k in range(n):
        for a in range(2):
            r = np.zeros(5)
            r[a] = 1.0
            r[4] = tilt_en_rad[k, a]
            rows.append(r)
            rhs.append(axis_en_rad[k, a])
        q = M[k] @ p_px[k]
        for a in range(2):
            r = np.zeros(5)
            r[2:4] = M[k][a]
            r[4] = -half_sum_en_rad[k, a]
            rows.append(r)
            rhs.append(q[a])
    A = np.array(rows)
    y = np.array(rhs)
    dof = A.shape[0] - 5
    if dof < 1:
        return None, None, dof
    x, *_ = np.linalg.lstsq(A, y, rcond=None)
    res = y - A @ x
    s2 = float(res @ res) / dof
    try:
        cov = np.linalg.inv(A.T @ A) * s2
    except np.linalg.LinAlgError:
        return None, None, dof
    sg = float(math.sqrt(max(cov[4, 4], 0.0)))
    return float(x[4]), (sg if math.isfinite(sg) else None), dof


#: the tilt check's false-alarm probability for readings that are right
TILT_CHECK_ALPHA = 1e-4


def check_tilt_readings(tilts_arcsec: Sequence[tuple[float, float]], gain: float | None, sigma_gain: float | None,
                        dof: int = 0, *, min_frames: int = 4) -> TiltCheck:
    """Judge the tiltmeter readings of a session: stuck (the same values in every frame of a
    turning instrument), or a gain (:func:`tilt_gain`) that disagrees with 1 (a reversed sign
    gives −1) by more than Student's t at TILT_CHECK_ALPHA (two-sided) with ``dof`` degrees of
    freedom, and by more than 0.35.

    Only a change of the tilt during the session tells: a tilt that stays the same moves the
    astrometric axis and the readings by constants that the unknown plumb line and the meter's
    zero offset take up, so readings with both signs reversed, or with the meter's axes turned,
    fit as well as right ones.  When the gain is that poorly determined (σ > 0.5) the check is
    ``ok`` but not ``checked``."""
    t = np.asarray(tilts_arcsec, float)
    if len(t) >= min_frames and np.ptp(t[:, 0]) == 0.0 and np.ptp(t[:, 1]) == 0.0:
        return TiltCheck(gain, sigma_gain, False, f"TILTX/TILTY are the same in all {len(t)} frames while the "
                         "instrument turns: the tiltmeter is stuck or not read")
    if gain is None or sigma_gain is None or sigma_gain > 0.5 or dof < 1:
        why = ("one pair is too few" if dof < 1 and gain is None else
               "the tilt changed too little during the session to tell right readings from reversed ones")
        return TiltCheck(gain, sigma_gain, True, why, checked=False)
    from scipy.special import stdtrit

    crit = float(stdtrit(dof, 1.0 - TILT_CHECK_ALPHA / 2.0))
    if abs(gain - 1.0) > max(crit * sigma_gain, 0.35):
        varies = len(t) >= 2 and (np.ptp(t[:, 0]) > 1.0 or np.ptp(t[:, 1]) > 1.0)
        hint = (" (reversed sign?)" if abs(gain + 1.0) <= max(crit * sigma_gain, 0.35) else
                " (stuck or not read?)" if abs(gain) < 0.35 and not varies else
                " (wrong scale or axes, or a drifting zero?")
        if not hint.endswith(")"):
            hint += " calibrate the tiltmeter: dzc calibrate, docs/calibration.md)"
        return TiltCheck(gain, sigma_gain, False, f"the tilt readings disagree with the astrometric axis: gain "
                         f"{gain:+.2f} ± {sigma_gain:.2f}, 1 expected{hint}")
    return TiltCheck(gain, sigma_gain, True, f"the readings follow the astrometric axis (gain {gain:+.2f} ± {sigma_gain:.2f})")
