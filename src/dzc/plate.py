"""Plate solution: the model from pixel coordinates to directions for one frame.

The identified stars' directions (unit vectors; ICRS for ``dzc platesolve``, apparent ITRS for
the zenith solution) are projected gnomonically about a tangent point ``c`` onto *standard
coordinates* (ξ, η) in radians::

    e1 = normalize(z × c)   (east: increasing longitude / right ascension)
    e2 = c × e1             (north)
    ξ = (d·e1)/(d·c),  η = (d·e2)/(d·c)                    gnomonic projection

and a plate model maps the pixel offset ``d = (x, y) − center_px`` (pixels, origin 0 at the
centre of the first pixel, x = column, y = row; see docs/architecture.md) to (ξ, η):

* ``"similarity"``:      (ξ, η) = s·R(θ)·F·d + b               (4 parameters, F = diag(1, ±1))
* ``"affine"``:          (ξ, η) = A·d + b                       (6 parameters)
* ``"affine+radial"``:   (ξ, η) = A·d·(1 + k1·|d|²) + b          (7 parameters, k1 in px⁻²)

The radial term and the tangent point refer to ``center_px`` (default the sensor centre).  The
fit is a weighted least-squares fit (Gauss–Newton for the radial model) made robust by iterative
σ-clipping or Huber weights; the tangent point is iterated until it is the sky direction of
``center_px`` (i.e. until ``b`` vanishes), so the model's constant term then carries the
centre's uncertainty.

With a fixed camera model (``camera=``, a :class:`dzc.camera.CameraModel`: the sensor's
distortion and pixel-grid shape, fitted once from many frames by
:func:`dzc.camera.fit_camera_model`) the measured pixels are corrected first,
``d = camera.correct(xy) − camera.correct(center_px)``, and every mapping of the solution
(``pixel_to_*``, ``dir_to_pixel``, the Jacobians, ``to_wcs``) takes and gives raw measured
pixels.  Without one (the default) ``d = xy − center_px`` and nothing else changes.

Orientation conventions (public; the result JSON and the WCS use them):

* ``scale_arcsec_per_px`` = √|det A| · 206 264.8…
* ``rotation_deg``: position angle of the image's +y axis on the sky, i.e. the angle from north
  (η) to the sky direction of a step of +1 pixel in y, measured through east (ξ), in [0°, 360°).
* ``parity`` = −sign(det A): **+1** when the image shows the sky as an observer looking up sees
  it (displayed with x to the right and y up: east lies 90° counter-clockwise from north, as on
  the usual astronomical image with CDELT1 < 0), **−1** when the image is mirrored.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .errors import SolveError
from .geometry import ARCSEC_PER_RAD, angle_between_rad, dir_to_radec, gnomonic, gnomonic_inverse, tangent_basis

if TYPE_CHECKING:
    from .camera import CameraModel

MODELS = ("similarity", "affine", "affine+radial")

#: a camera model's WCS: the SIP orders tried (lowest first) and the accuracy aimed at (arcsec)
SIP_ORDERS = (3, 4, 5)
SIP_TOLERANCE_ARCSEC = 1e-4

#: floor of a star's positional σ in the plate fit's weights, added in quadrature (arcsec): the
#: centroid's systematics and the per-star atmospheric jitter
STAR_SIGMA_FLOOR_ARCSEC = 0.03
#: saturated and blended stars: their σ multiplied by this
SATURATED_SIGMA_FACTOR = 3.0

#: names of the parameters of each model, in the order of ``params`` / ``param_cov``
PARAM_NAMES = {
    "similarity": ("p", "q", "b_xi", "b_eta"),
    "affine": ("a11", "a12", "a21", "a22", "b_xi", "b_eta"),
    "affine+radial": ("a11", "a12", "a21", "a22", "b_xi", "b_eta", "k1_px2"),
}


# --------------------------------------------------------------------------- weights of the stars

def star_sigma_arcsec(stars: np.ndarray, scale_arcsec_per_px: float, catalog_sigma_arcsec) -> np.ndarray:
    """Positional σ (arcsec) of each star of a plate fit: the centroid's σ (the mean of the
    extractor's ``sigma_x_px`` and ``sigma_y_px`` in quadrature, at ``scale_arcsec_per_px``), the
    catalogue position's σ at the epoch and :data:`STAR_SIGMA_FLOOR_ARCSEC`, in quadrature; times
    :data:`SATURATED_SIGMA_FACTOR` for saturated or blended stars.  ``stars``: rows of
    :data:`dzc.extract.STAR_DTYPE` (the matched image stars).  The weights are 1/σ²."""
    from .extract import FLAG_BLENDED, FLAG_SATURATED

    sig_px = np.hypot(stars["sigma_x_px"], stars["sigma_y_px"]) / math.sqrt(2)
    sig = np.sqrt((sig_px * scale_arcsec_per_px) ** 2 + np.asarray(catalog_sigma_arcsec, float) ** 2
                  + STAR_SIGMA_FLOOR_ARCSEC ** 2)
    return np.where(stars["flags"] & (FLAG_SATURATED | FLAG_BLENDED), sig * SATURATED_SIGMA_FACTOR, sig)


# --------------------------------------------------------------------------- orientation of a linear plate

def linear_scale_arcsec_per_px(A: np.ndarray) -> float:
    """Scale √|det A| (arcsec per pixel) of the linear part A = ∂(ξ, η)/∂(x, y) (radians per pixel)."""
    return float(math.sqrt(abs(np.linalg.det(A))) * ARCSEC_PER_RAD)


def linear_rotation_deg(A: np.ndarray) -> float:
    """Position angle of the image's +y axis (north through east, [0°, 360°)) for the linear part A."""
    return float(math.degrees(math.atan2(A[0, 1], A[1, 1])) % 360.0)


def linear_parity(A: np.ndarray) -> int:
    """+1 for the sky as seen looking up (det A < 0), −1 for a mirrored image."""
    return -1 if np.linalg.det(A) > 0 else 1


class LinearOrientation:
    """Scale, rotation and parity of anything with a ``linear_matrix`` (∂(ξ, η)/∂(x, y), rad/px):
    shared by :class:`PlateSolution` and ``dzc.identify.RoughTransform``."""

    @property
    def scale_arcsec_per_px(self) -> float:
        return linear_scale_arcsec_per_px(self.linear_matrix)

    @property
    def rotation_deg(self) -> float:
        return linear_rotation_deg(self.linear_matrix)

    @property
    def parity(self) -> int:
        return linear_parity(self.linear_matrix)


# --------------------------------------------------------------------------- projection

def _gnomonic_inverse_jacobian(xi_eta, center_dir) -> np.ndarray:
    """∂(unit vector)/∂(ξ, η): (N, 3, 2)."""
    c, e1, e2 = tangent_basis(center_dir)
    s = np.atleast_2d(np.asarray(xi_eta, dtype=float))
    v = c[None, :] + s[:, :1] * e1[None, :] + s[:, 1:2] * e2[None, :]
    n = np.linalg.norm(v, axis=1)
    u = v / n[:, None]
    out = np.empty((len(s), 3, 2))
    for k, e in enumerate((e1, e2)):
        # d(v/|v|)/ds = (e − u (u·e)) / |v|
        out[:, :, k] = (e[None, :] - u * (u @ e)[:, None]) / n[:, None]
    return out


# --------------------------------------------------------------------------- plate models

def _constant_slice(model: str) -> slice:
    """Where the constant term b = (b_ξ, b_η) sits in the parameters of ``model``."""
    return slice(2, 4) if model == "similarity" else slice(4, 6)


def _linear_matrix(model: str, params: np.ndarray, flip: int) -> np.ndarray:
    if model == "similarity":
        p, q = params[0], params[1]
        return np.array([[p, -q * flip], [q, p * flip]])
    return np.array([[params[0], params[1]], [params[2], params[3]]])


def _model_eval(model: str, params: np.ndarray, d: np.ndarray, flip: int):
    """Model standard coordinates (N, 2) and Jacobian (N, 2, P) w.r.t. the parameters."""
    n = len(d)
    dx, dy = d[:, 0], d[:, 1]
    if model == "similarity":
        p, q, b1, b2 = params
        f = np.stack([p * dx - q * flip * dy + b1, q * dx + p * flip * dy + b2], axis=1)
        J = np.zeros((n, 2, 4))
        J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = dx, -flip * dy, 1.0
        J[:, 1, 0], J[:, 1, 1], J[:, 1, 3] = flip * dy, dx, 1.0
        return f, J
    a11, a12, a21, a22, b1, b2 = params[:6]
    if model == "affine":
        g = np.ones(n)
    else:
        r2 = dx * dx + dy * dy
        g = 1.0 + params[6] * r2
    gx, gy = dx * g, dy * g
    f = np.stack([a11 * gx + a12 * gy + b1, a21 * gx + a22 * gy + b2], axis=1)
    J = np.zeros((n, 2, len(params)))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 4] = gx, gy, 1.0
    J[:, 1, 2], J[:, 1, 3], J[:, 1, 5] = gx, gy, 1.0
    if model == "affine+radial":
        J[:, 0, 6] = (a11 * dx + a12 * dy) * r2
        J[:, 1, 6] = (a21 * dx + a22 * dy) * r2
    return f, J


def _model_dxy(model: str, params: np.ndarray, d: np.ndarray, flip: int) -> np.ndarray:
    """∂(ξ, η)/∂(x, y): (N, 2, 2)."""
    A = _linear_matrix(model, params, flip)
    n = len(d)
    if model != "affine+radial":
        return np.broadcast_to(A, (n, 2, 2)).copy()
    k = params[6]
    dx, dy = d[:, 0], d[:, 1]
    g = 1.0 + k * (dx * dx + dy * dy)
    # ∂(d g)/∂d = g I + 2k d dᵀ
    G = np.empty((n, 2, 2))
    G[:, 0, 0] = g + 2 * k * dx * dx
    G[:, 0, 1] = G[:, 1, 0] = 2 * k * dx * dy
    G[:, 1, 1] = g + 2 * k * dy * dy
    return A[None] @ G


_SINGULAR = "plate fit is singular: the stars do not constrain the model (too few or collinear)"
_MODEL_CODE = {"similarity": 0, "affine": 1, "affine+radial": 2}   # (dzc._plate_kernels)
_kernel: dict = {}


def _fit_kernel():
    """:func:`dzc._plate_kernels.fit_once`: compiled ahead of time when built, else numba's JIT
    (resolved on the first fit, so that importing this module loads neither)."""
    if not _kernel:
        from ._aot import kernels

        _kernel.update(kernels("dzc._plate_kernels", ("fit_once",)))
    return _kernel["fit_once"]


def _fit_once(model, d, zeta, w, params0, flip, max_iter=30):
    """Weighted least-squares fit of ``model``; returns (params, (JᵀWJ)⁻¹).

    The similarity and affine models are linear in their parameters (one step from any start);
    the radial model is solved by Gauss–Newton from ``params0``, until a step moves no star's
    model position by more than 1e-13 rad (0.02 µas).  The steps are the compiled
    :func:`dzc._plate_kernels.fit_once` (column-scaled normal equations); a singular or
    ill-conditioned (condition number > 1e14) normal matrix raises :class:`SolveError`.
    """
    f64 = np.float64
    d, zeta = np.ascontiguousarray(d, f64), np.ascontiguousarray(zeta, f64)
    w, params0 = np.ascontiguousarray(w, f64), np.ascontiguousarray(params0, f64)
    n = d.shape[0]
    if (params0.shape != (len(PARAM_NAMES[model]),) or d.shape != (n, 2) or zeta.shape != (n, 2)
            or w.shape != (n,)):   # (the compiled kernel does not check its arrays' bounds)
        raise SolveError(f"plate fit: inconsistent shapes (stars {d.shape}, {zeta.shape}, weights {w.shape}, "
                         f"parameters {params0.shape} for the {model} model)")
    params, cov, N, status = _fit_kernel()(_MODEL_CODE[model], d, zeta, w, params0, int(flip), int(max_iter))
    if status != 0 or not np.all(np.isfinite(cov)) or np.linalg.cond(N) > 1e14:
        raise SolveError(_SINGULAR)
    return params, cov


def _initial_params(model, d, zeta, w):
    """Linear start: the affine fit, its flip (sign of det A) and the model's start vector."""
    n = len(d)
    X = np.column_stack([d, np.ones(n)])
    sw = np.sqrt(w)[:, None]
    coef, *_ = np.linalg.lstsq(X * sw, zeta * sw, rcond=None)
    A = coef[:2].T  # rows ξ, η
    b = coef[2]
    det = np.linalg.det(A)
    flip = -1 if det < 0 else 1
    if model == "similarity":
        # closest similarity of the chosen flip: p = (a11 + flip a22)/2, q = (a21 − flip a12)/2
        p = 0.5 * (A[0, 0] + flip * A[1, 1])
        q = 0.5 * (A[1, 0] - flip * A[0, 1])
        return np.array([p, q, b[0], b[1]]), flip
    start = np.array([A[0, 0], A[0, 1], A[1, 0], A[1, 1], b[0], b[1]])
    if model == "affine+radial":
        start = np.append(start, 0.0)
    return start, flip


# --------------------------------------------------------------------------- solution

@dataclass
class PlateSolution(LinearOrientation):
    """A frame's plate solution (see the module docstring for the model and conventions).

    ``params`` / ``param_cov`` (radians and pixels; ``k1_px2`` in px⁻²) are named by
    ``param_names``.  ``param_cov`` is a posteriori (scaled by the reduced χ², ``sigma0²``);
    ``param_cov_apriori`` is the unscaled (JᵀWJ)⁻¹.  ``residuals_arcsec`` (N, 2) are, for every
    input star, model(pixel) − catalogue standard coordinates, along (east, north);
    ``inliers`` marks the stars the final fit used.  ``rms_arcsec`` is the per-coordinate RMS of
    the inliers' residuals, √(Σ|res|²/2n).  ``sigma0``: with ``weights`` the square root of the
    reduced χ² (dimensionless, ≈ 1 when the σ's are right); without, the unit-weight σ per
    coordinate in arcsec.  ``camera``: the fixed camera model the pixels were corrected with
    (None: none); every mapping then takes raw measured pixels.
    """

    model: str
    params: np.ndarray
    param_cov: np.ndarray
    param_cov_apriori: np.ndarray
    tangent: np.ndarray
    center_px: np.ndarray
    flip: int
    residuals_arcsec: np.ndarray
    inliers: np.ndarray
    sigma0: float
    n_iterations: int
    weighted: bool = False
    param_names: tuple = field(default=())
    camera: "CameraModel | None" = None

    # ---- derived quantities
    @property
    def n_stars(self) -> int:
        return int(len(self.inliers))

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    @property
    def rms_arcsec(self) -> float:
        r = self.residuals_arcsec[self.inliers]
        return float(np.sqrt(np.sum(r * r) / (2 * max(len(r), 1))))

    @property
    def linear_matrix(self) -> np.ndarray:
        """A (2×2, radians per pixel): ∂(ξ, η)/∂(x, y) at ``center_px``."""
        return _linear_matrix(self.model, self.params, self.flip)

    @property
    def radial_k1_px2(self) -> float:
        return float(self.params[6]) if self.model == "affine+radial" else 0.0

    @property
    def center_dir(self) -> np.ndarray:
        """Unit vector of the sky direction of ``center_px``."""
        return self.pixel_to_dir(self.center_px[None, :])[0]

    # ---- mappings
    def _xy(self, xy) -> np.ndarray:
        xy = np.atleast_2d(np.asarray(xy, dtype=float))
        if xy.shape[-1] != 2:
            raise SolveError(f"pixel coordinates must have shape (N, 2), got {xy.shape}")
        return xy

    def _center_ideal_px(self) -> np.ndarray:
        """``center_px`` corrected by the camera model (``center_px`` itself without one)."""
        if self.camera is None:
            return self.center_px
        return self.camera.correct(self.center_px[None, :])[0]

    def _d(self, xy) -> np.ndarray:
        """The model's pixel offsets d (N, 2): (corrected) pixels − (corrected) ``center_px``."""
        xy = self._xy(xy)
        if self.camera is None:
            return xy - self.center_px[None, :]
        return self.camera.correct(xy) - self._center_ideal_px()[None, :]

    def pixel_to_standard(self, xy) -> np.ndarray:
        """Standard coordinates (N, 2, radians, about ``tangent``) of pixels ``xy`` (N, 2)."""
        f, _ = _model_eval(self.model, self.params, self._d(xy), self.flip)
        return f

    def pixel_to_dir(self, xy) -> np.ndarray:
        """Unit vectors (N, 3) of pixels ``xy`` (N, 2; origin 0)."""
        return gnomonic_inverse(self.pixel_to_standard(xy), self.tangent)

    def standard_to_pixel(self, xi_eta, *, tol_px: float = 1e-10, max_iter: int = 20) -> np.ndarray:
        """Pixels (N, 2) of standard coordinates (N, 2, radians); Newton iteration for the radial
        model; with a camera model the ideal pixels are distorted (``camera.distort``) and then
        polished by Newton's method on the full map to ``tol_px``."""
        s = np.atleast_2d(np.asarray(xi_eta, dtype=float))
        A = self.linear_matrix
        b = self.params[_constant_slice(self.model)]
        d = np.linalg.solve(A, (s - b).T).T
        if self.model == "affine+radial":
            for _ in range(max_iter):
                f, _ = _model_eval(self.model, self.params, d, self.flip)
                Jd = _model_dxy(self.model, self.params, d, self.flip)
                step = np.linalg.solve(Jd, (s - f)[..., None])[..., 0]
                d = d + step
                if np.nanmax(np.abs(step), initial=0.0) < tol_px:
                    break
        if self.camera is None:
            return d + self.center_px[None, :]
        return self._polish_pixel(s, self.camera.distort(d + self._center_ideal_px()[None, :]), tol_px, max_iter)

    def _polish_pixel(self, s: np.ndarray, xy: np.ndarray, tol_px: float, max_iter: int) -> np.ndarray:
        """Newton's method on the full map (camera and plate) from raw pixels ``xy`` (N, 2) to the
        standard coordinates ``s`` (N, 2; rad), until the step is below ``tol_px``."""
        for _ in range(max_iter):
            step = np.linalg.solve(self.pixel_to_standard_dxy(xy), (s - self.pixel_to_standard(xy))[..., None])[..., 0]
            xy = xy + step
            if not np.nanmax(np.abs(step), initial=0.0) >= tol_px:
                break
        return xy

    def dir_to_pixel(self, dirs) -> np.ndarray:
        """Pixels (N, 2; origin 0) of unit vectors (N, 3); NaN for directions ≥ 90° from the tangent."""
        s, _ = gnomonic(dirs, self.tangent)
        return self.standard_to_pixel(s)

    def pixel_to_dir_jacobian(self, xy) -> np.ndarray:
        """∂(unit vector)/∂params: (N, 3, P), for propagating ``param_cov`` to a pixel's direction."""
        d = self._d(xy)
        f, J = _model_eval(self.model, self.params, d, self.flip)
        G = _gnomonic_inverse_jacobian(f, self.tangent)
        return G @ J

    def pixel_to_standard_dxy(self, xy) -> np.ndarray:
        """∂(ξ, η)/∂(x, y): (N, 2, 2) (radians per pixel), with the camera model's Jacobian."""
        d = self._d(xy)
        jac = _model_dxy(self.model, self.params, d, self.flip)
        return jac if self.camera is None else jac @ self.camera.jacobian(self._xy(xy))

    def pixel_to_dir_dxy(self, xy) -> np.ndarray:
        """∂(unit vector)/∂(x, y): (N, 3, 2) (radians per pixel)."""
        d = self._d(xy)
        f, _ = _model_eval(self.model, self.params, d, self.flip)
        jac = _model_dxy(self.model, self.params, d, self.flip)
        if self.camera is not None:
            jac = jac @ self.camera.jacobian(self._xy(xy))
        return _gnomonic_inverse_jacobian(f, self.tangent) @ jac

    def pixel_to_dir_cov(self, xy) -> np.ndarray:
        """Covariance (N, 3, 3, radians²) of the directions of pixels ``xy`` from ``param_cov``."""
        J = self.pixel_to_dir_jacobian(xy)
        return J @ self.param_cov[None] @ np.swapaxes(J, 1, 2)

    def pixel_to_standard_cov(self, xy) -> np.ndarray:
        """Covariance (N, 2, 2, radians²) of the standard coordinates (east, north) of pixels ``xy``."""
        _, J = _model_eval(self.model, self.params, self._d(xy), self.flip)
        return J @ self.param_cov[None] @ np.swapaxes(J, 1, 2)

    # ---- export
    def to_wcs(self, shape=None):
        """An ``astropy.wcs.WCS`` (TAN; TAN-SIP for ``affine+radial`` or with a camera model),
        taking the directions as ICRS.

        ``shape`` is the image's numpy shape ``(ny, nx)`` (sets ``pixel_shape``).  FITS pixel
        coordinates are dzc's + 1, so ``CRPIX = center_px + 1``.  With a camera model the SIP
        polynomial (no inverse polynomial: astropy inverts it iteratively) is fitted to the full
        map on a grid of the sensor (``shape``, default the camera's sensor), of the lowest order
        in :data:`SIP_ORDERS` that reproduces ``pixel_to_dir`` within
        :data:`SIP_TOLERANCE_ARCSEC` there (else the highest); ``wcs_sip_error_arcsec`` on the
        returned object is the largest difference found on a finer check grid.
        """
        from astropy.wcs import WCS, Sip

        A = self.linear_matrix
        b = self.params[_constant_slice(self.model)]
        # fold the (vanishing after the tangent iteration) constant term into CRPIX: exact for
        # the linear models, to O(|b|·k1 r²) for the radial one
        shift = np.linalg.solve(A, b)
        ra, dec = dir_to_radec(self.tangent)
        w = WCS(naxis=2)
        w.wcs.crpix = self.center_px + 1.0 - shift
        w.wcs.cd = np.degrees(A)
        w.wcs.crval = [float(ra), float(dec)]
        w.wcs.cunit = ["deg", "deg"]
        w.wcs.radesys = "ICRS"
        if self.camera is not None:
            self._fit_sip(w, shape, shift)
        elif self.model == "affine+radial":
            w.wcs.ctype = ["RA---TAN-SIP", "DEC--TAN-SIP"]
            k = float(self.params[6])
            a = np.zeros((4, 4))
            bb = np.zeros((4, 4))
            a[3, 0] = a[1, 2] = k  # u (1 + k (u² + v²))
            bb[2, 1] = bb[0, 3] = k
            w.sip = Sip(a, bb, None, None, w.wcs.crpix)
        else:
            w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
        if shape is not None:
            ny, nx = (int(shape[0]), int(shape[1]))
            w.pixel_shape = (nx, ny)
        w.wcs.set()
        return w

    def _fit_sip(self, w, shape, shift: np.ndarray) -> None:
        """Set ``w``'s CD matrix and SIP polynomial (TAN-SIP) fitted to the full map (camera and
        plate) over the sensor; ``w.wcs_sip_error_arcsec``: the largest error on a check grid."""
        from astropy.wcs import Sip

        ny, nx = self.camera.sensor_shape if shape is None else (int(shape[0]), int(shape[1]))
        crpix0 = self.center_px - shift
        norm = float(np.hypot(nx, ny)) / 2.0
        fit_xy, check_xy = _sensor_grid_px(nx, ny, 33), _sensor_grid_px(nx, ny, 48)
        fit_z, check_z = self.pixel_to_standard(fit_xy), self.pixel_to_standard(check_xy)
        for order in SIP_ORDERS:
            cd, a, b = _sip_fit(fit_xy - crpix0, fit_z, order, norm)
            err = _sip_eval(check_xy - crpix0, cd, a, b) - check_z
            err_arcsec = float(np.max(np.hypot(err[:, 0], err[:, 1]))) * ARCSEC_PER_RAD
            if err_arcsec <= SIP_TOLERANCE_ARCSEC:
                break
        w.wcs.ctype = ["RA---TAN-SIP", "DEC--TAN-SIP"]
        w.wcs.cd = np.degrees(cd)
        w.sip = Sip(a, b, None, None, w.wcs.crpix)
        w.wcs_sip_error_arcsec = err_arcsec

    def summary(self) -> dict:
        """JSON-ready summary (units in the names)."""
        return {
            "model": self.model,
            "scale_arcsec_per_px": self.scale_arcsec_per_px,
            "rotation_deg": self.rotation_deg,
            "parity": self.parity,
            "radial_k1_px2": self.radial_k1_px2,
            "stars_fitted": self.n_inliers,
            "stars_rejected": self.n_stars - self.n_inliers,
            "rms_arcsec": self.rms_arcsec,
            "sigma0": self.sigma0,
            "camera": self.camera is not None,
        }


def _sensor_grid_px(nx: int, ny: int, n: int) -> np.ndarray:
    """An n×n grid (n², 2) of pixels over a sensor of nx × ny pixels, edges included."""
    gx, gy = np.meshgrid(np.linspace(0.0, nx - 1.0, n), np.linspace(0.0, ny - 1.0, n))
    return np.column_stack([gx.ravel(), gy.ravel()])


def _sip_monomials(u: np.ndarray, order: int) -> tuple[list, np.ndarray]:
    """The SIP monomials uᵖ·vᑫ, 2 ≤ p + q ≤ ``order``: their (p, q) and values (N, M)."""
    pq = [(p, t - p) for t in range(2, order + 1) for p in range(t, -1, -1)]
    return pq, np.stack([u[:, 0] ** p * u[:, 1] ** q for p, q in pq], axis=1)


def _sip_fit(u_px: np.ndarray, z_rad: np.ndarray, order: int, norm_px: float):
    """Least-squares TAN-SIP fit: z = CD·(u + f(u)), f the SIP polynomial of ``order``.

    ``u_px`` (N, 2): pixel − CRPIX; ``z_rad`` (N, 2): standard coordinates.  Fitted as
    z = L·u + Σ H_pq uᵖvᑫ (in units of ``norm_px`` for conditioning); CD = L, f = L⁻¹·H.
    Returns CD (2×2, rad/px) and the SIP arrays A, B ((order+1)², px)."""
    s = u_px / norm_px
    pq, mono = _sip_monomials(s, order)
    design = np.column_stack([s, mono])
    coef, *_ = np.linalg.lstsq(design, z_rad, rcond=None)   # (2 + M, 2)
    cd = coef[:2].T / norm_px
    h = np.linalg.solve(cd, coef[2:].T)                      # (2, M), px·norm^(p+q)
    a, b = np.zeros((order + 1, order + 1)), np.zeros((order + 1, order + 1))
    for k, (p, q) in enumerate(pq):
        a[p, q] = h[0, k] / norm_px ** (p + q)
        b[p, q] = h[1, k] / norm_px ** (p + q)
    return cd, a, b


def _sip_eval(u_px: np.ndarray, cd: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Standard coordinates (N, 2, rad) of the TAN-SIP CD·(u + f(u), v + g(u, v))."""
    out = u_px.copy()
    for p in range(a.shape[0]):
        for q in range(a.shape[1] - p):
            if a[p, q] or b[p, q]:
                m = u_px[:, 0] ** p * u_px[:, 1] ** q
                out[:, 0] += a[p, q] * m
                out[:, 1] += b[p, q] * m
    return out @ cd.T


def _check_inputs(xy, dirs, weights):
    xy = np.asarray(xy, dtype=float)
    dirs = np.asarray(dirs, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise SolveError(f"plate fit: pixel coordinates must have shape (N, 2), got {xy.shape}")
    if dirs.shape != (len(xy), 3):
        raise SolveError(f"plate fit: directions must have shape ({len(xy)}, 3), got {dirs.shape}")
    if not (np.all(np.isfinite(xy)) and np.all(np.isfinite(dirs))):
        raise SolveError("plate fit: pixel coordinates or directions contain NaN/inf")
    norms = np.linalg.norm(dirs, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-6):
        raise SolveError("plate fit: directions must be unit vectors")
    if weights is not None:
        weights = np.asarray(weights, dtype=float)
        if weights.shape != (len(xy),):
            raise SolveError(f"plate fit: weights must have shape ({len(xy)},), got {weights.shape}")
        if not np.all(np.isfinite(weights)) or np.any(weights < 0):
            raise SolveError("plate fit: weights must be finite and ≥ 0 (1/σ² in arcsec⁻²)")
    return xy, dirs / norms[:, None], weights


def _check_camera(camera, shape) -> None:
    """A camera model must have ``correct``/``jacobian`` and be made for the frame's sensor."""
    if camera is None:
        return
    if not (hasattr(camera, "correct") and hasattr(camera, "jacobian") and hasattr(camera, "sensor_shape")):
        raise SolveError(f"plate fit: camera must be a dzc.camera.CameraModel, got {type(camera).__name__}")
    if shape is not None and tuple(int(s) for s in shape[:2]) != tuple(camera.sensor_shape):
        raise SolveError(f"plate fit: the camera model is for a sensor of shape {tuple(camera.sensor_shape)}, "
                         f"the frame has shape {tuple(int(s) for s in shape[:2])}")


def _check_fit_options(model: str, robust) -> None:
    if model not in MODELS:
        raise SolveError(f"unknown plate model {model!r} (choose from {', '.join(MODELS)})")
    if robust not in (None, "none", "clip", "huber"):
        raise SolveError(f"unknown robust method {robust!r} (choose clip, huber or none)")


def _plate_center_px(center_px, shape, xy: np.ndarray) -> np.ndarray:
    """The principal point: ``center_px``; else the sensor centre of ``shape = (ny, nx)``; else
    the centre of the stars' bounding box."""
    if center_px is None:
        if shape is not None:
            center_px = ((shape[1] - 1) / 2.0, (shape[0] - 1) / 2.0)
        else:
            center_px = 0.5 * (xy.min(axis=0) + xy.max(axis=0))
    return np.asarray(center_px, dtype=float).reshape(2)


@dataclass
class _PlateFit:
    """The state of :func:`fit_plate`'s iterations (robust reweighting, tangent point)."""

    model: str
    d: np.ndarray             #: (N, 2) pixel offsets from the principal point
    w0: np.ndarray            #: (N,) weights in rad⁻² (residuals are computed in radians)
    need: int                 #: fewest stars the model takes
    npar: int                 #: its number of parameters
    inl: np.ndarray           #: (N,) the stars in the fit
    robust_w: np.ndarray      #: (N,) Huber weights (1 without)
    params: np.ndarray | None = None
    flip: int = 1
    cov: np.ndarray | None = None    #: (JᵀWJ)⁻¹ of the last fit
    iterations: int = 0


def _normalised_residuals(fit: _PlateFit, zeta: np.ndarray):
    """Residuals model − catalogue (N, 2; rad) and their normalised lengths √(|res|²·w0)."""
    f, _ = _model_eval(fit.model, fit.params, fit.d, fit.flip)
    res = f - zeta
    e = np.sqrt(np.sum(res * res, axis=1) * fit.w0)  # normalised residual norm
    return res, e


def _unit_weight_sigma(fit: _PlateFit, e: np.ndarray):
    """√(χ²/dof) of the stars in the fit (Huber weights applied), and dof."""
    dof = 2 * np.count_nonzero(fit.inl) - fit.npar
    chi2 = float(np.sum((e[fit.inl] ** 2) * fit.robust_w[fit.inl]))
    return (math.sqrt(chi2 / dof) if dof > 0 else float("nan")), dof


def _huber_sigma(e: np.ndarray, w0: np.ndarray) -> float:
    """σ from the median of the 2-D normalised residual norm (median = 1.1774 σ)."""
    return float(np.median(e[w0 > 0])) / math.sqrt(2 * math.log(2))


def _within(res: np.ndarray, e: np.ndarray, limit: float, w0: np.ndarray) -> np.ndarray:
    """The stars whose normalised residual is within ``limit``; residuals below 1e-10 rad
    (2e-5") are numerical noise: never clipped."""
    rn = np.sqrt(np.sum(res * res, axis=1))
    return ((e <= limit) | (rn < 1e-10)) & (w0 > 0)


def _huber_update(fit: _PlateFit, e: np.ndarray, huber_k: float) -> bool:
    """One step of the Huber IRLS (σ from the median residual); False when the weights have
    converged or σ vanished."""
    sig_rob = _huber_sigma(e, fit.w0)
    if sig_rob <= 0:
        return False
    new_rw = np.minimum(1.0, huber_k * sig_rob / np.maximum(e, 1e-300))
    converged = np.max(np.abs(new_rw - fit.robust_w)) < 1e-6
    fit.robust_w = new_rw
    return not converged


def _robust_fit(fit: _PlateFit, zeta: np.ndarray, robust, clip_sigma: float, huber_k: float, max_iter: int) -> None:
    """Fit the model to the standard coordinates ``zeta`` about one tangent point, rejecting
    (``"clip"``) or down-weighting (``"huber"``) outliers until nothing changes."""
    for _ in range(max_iter):
        fit.iterations += 1
        inl = fit.inl
        if np.count_nonzero(inl) < max(fit.need, 2) or 2 * np.count_nonzero(inl) <= fit.npar:
            raise SolveError(f"plate fit: only {np.count_nonzero(inl)} stars left after rejection, too few for the {fit.model} model")
        w = fit.w0 * fit.robust_w * inl
        if fit.params is None:
            fit.params, fit.flip = _initial_params(fit.model, fit.d[inl], zeta[inl], w[inl])
        fit.params, fit.cov = _fit_once(fit.model, fit.d[inl], zeta[inl], w[inl], fit.params, fit.flip)
        res, e = _normalised_residuals(fit, zeta)
        sig, dof = _unit_weight_sigma(fit, e)
        if robust is None or dof <= 0:
            break
        if robust == "clip":
            new_inl = _within(res, e, clip_sigma * sig, fit.w0)
            if np.array_equal(new_inl, inl):
                break
            fit.inl = new_inl
        elif not _huber_update(fit, e, huber_k):
            break


def _recentre_tangent(fit: _PlateFit, c: np.ndarray):
    """Move the tangent point to the direction of center_px (b → 0); returns the new tangent
    point and how far it moved (rad).  Unless it stayed, the model is re-expressed about the
    new point: the linear part kept, b zeroed (refitted next)."""
    b = fit.params[_constant_slice(fit.model)]
    new_c = gnomonic_inverse(b[None, :], c)[0]
    moved = float(angle_between_rad(new_c, c))
    c, _, _ = tangent_basis(new_c)
    if not moved < 1e-14:
        fit.params = fit.params.copy()
        fit.params[_constant_slice(fit.model)] = 0.0
    return c, moved


def _plate_solution(fit: _PlateFit, dirs, c, center, robust, clip_sigma: float, weighted: bool, camera=None) -> PlateSolution:
    """Residuals, σ0 and the a-posteriori covariance with the converged tangent point; for
    ``"huber"`` the inliers are the stars within ``clip_sigma`` σ."""
    zeta, _ = gnomonic(dirs, c)
    res, e = _normalised_residuals(fit, zeta)
    s0, _ = _unit_weight_sigma(fit, e)
    inl = fit.inl
    if robust == "huber":
        inl = _within(res, e, clip_sigma * _huber_sigma(e, fit.w0), fit.w0)
    cov = fit.cov
    cov_post = cov * (s0 * s0 if np.isfinite(s0) else 1.0)
    return PlateSolution(
        model=fit.model, params=fit.params, param_cov=cov_post, param_cov_apriori=cov, tangent=c,
        center_px=center, flip=fit.flip, residuals_arcsec=res * ARCSEC_PER_RAD, inliers=inl,
        sigma0=s0 if weighted else s0 * ARCSEC_PER_RAD, n_iterations=fit.iterations,
        weighted=weighted, param_names=PARAM_NAMES[fit.model], camera=camera,
    )


def fit_plate(
    xy_px,
    dirs,
    *,
    weights=None,
    model: str = "affine",
    center_px=None,
    shape=None,
    tangent=None,
    robust: str | None = "clip",
    clip_sigma: float = 3.0,
    huber_k: float = 1.5,
    max_iter: int = 20,
    camera: "CameraModel | None" = None,
) -> PlateSolution:
    """Fit a plate model from pixels ``xy_px`` (N, 2; origin 0) to unit vectors ``dirs`` (N, 3).

    ``weights``: per-star 1/σ² in arcsec⁻² (isotropic), or None (equal weights, σ from the
    residuals).  ``model``: ``"similarity"``, ``"affine"`` or ``"affine+radial"``.
    ``center_px``: the principal point the radial term and the tangent point refer to; default
    the sensor centre ``((nx−1)/2, (ny−1)/2)`` of ``shape = (ny, nx)``, or, without a shape, the
    centre of the stars' bounding box.  ``tangent``: initial tangent direction (default the mean
    direction); it is iterated to the direction of ``center_px``.  ``robust``: ``"clip"``
    (iterative rejection of stars whose normalised residual exceeds ``clip_sigma`` σ),
    ``"huber"`` (iteratively reweighted, Huber threshold ``huber_k`` σ with σ from the median
    residual; ``inliers`` then marks residuals within ``clip_sigma`` σ) or None.  ``camera``: a
    fixed :class:`dzc.camera.CameraModel`; the pixels are corrected with it before the fit
    (``d = camera.correct(xy) − camera.correct(center_px)``) and the solution keeps it.

    Raises :class:`~dzc.errors.SolveError` for malformed input or too few stars.
    """
    _check_fit_options(model, robust)
    robust = None if robust == "none" else robust
    xy, dirs, weights = _check_inputs(xy_px, dirs, weights)
    need = {"similarity": 2, "affine": 3, "affine+radial": 4}[model]
    if len(xy) < need:
        raise SolveError(f"plate fit: {len(xy)} stars are too few for the {model} model (need ≥ {need})")
    center = _plate_center_px(center_px, shape, xy)
    _check_camera(camera, shape)
    if tangent is None:
        tangent = dirs.sum(axis=0)
    c, _, _ = tangent_basis(tangent)
    # weights in rad⁻² (residuals are computed in radians)
    w0 = np.ones(len(xy)) if weights is None else weights * ARCSEC_PER_RAD**2
    if camera is None:
        d = xy - center[None, :]
    else:
        d = camera.correct(xy) - camera.correct(center[None, :])
    fit = _PlateFit(model, d, w0, need, len(PARAM_NAMES[model]), inl=w0 > 0,
                    robust_w=np.ones(len(xy)))
    for _tangent_iter in range(10):
        zeta, front = gnomonic(dirs, c)
        if not np.all(front):
            raise SolveError("plate fit: some directions are 90° or more from the tangent point")
        _robust_fit(fit, zeta, robust, clip_sigma, huber_k, max_iter)
        # tangent iteration: move the tangent point to the direction of center_px (b → 0)
        c, moved = _recentre_tangent(fit, c)
        if moved < 1e-14:
            break
    return _plate_solution(fit, dirs, c, center, robust, clip_sigma, weights is not None, camera)
