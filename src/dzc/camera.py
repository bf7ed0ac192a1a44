"""Camera model: the distortion and the pixel grid's shape, fixed to the sensor (issue 17).

A camera's distortion does not change from frame to frame, so it is fitted once from many frames
(:func:`fit_camera_model`) and then held fixed in later plate fits
(``dzc.plate.fit_plate(..., camera=model)``), leaving each frame to fit fewer parameters (a
similarity, 4, instead of an affine, 6).

Pixels are dzc's (origin 0 at the centre of the first pixel, x = column, y = row).  About the
sensor centre ``reference_px = ((nx − 1)/2, (ny − 1)/2)``, in units of the half diagonal
``norm_px``::

    u = (x − ref_x)/norm_px,  v = (y − ref_y)/norm_px,  r² = u² + v²

the distortion is the polynomial (px; :data:`TERMS`)::

    D_x = Σ_k coef_x_px[k]·T_k,   T = (u², uv, v², u³, u²v, uv², v³, u·r⁴)
    D_y = Σ_k coef_y_px[k]·T'_k,  T' = (u², uv, v², u³, u²v, uv², v³, v·r⁴)

("polynomial-3+r5": all quadratic and cubic terms and a fifth-order radial term), with

    measured pixel = p + D(p)                     (p: the undistorted pixel of the raw grid)
    ideal pixel    = ref + shape·(p − ref)        (:meth:`CameraModel.correct`)

``shape`` is a symmetric 2×2 matrix with det 1: the pixel grid's aspect ratio and skew (a
rotation of the grid is a rotation of the sky, which every frame fits).  The polynomial has no
constant or linear terms: every frame's plate absorbs those (the principal point's offset, the
scale and the rotation), so ``D`` and ``shape`` are what is common to all frames.
:meth:`CameraModel.correct` inverts ``xy = p + D(p)`` exactly (Newton, to 1e-12 px), not to
first order in ``D``.

The *principal point* ``ref + δ`` reported is where the optical axis meets the sensor, taken to
be the centre of the radial distortion.  Its offset δ shows in the six quadratic coefficients in
two ways, from which δ is solved by (generalised) least squares; with N = ``norm_px``,
ε = δ/N, K = k1·N³ (the radial term at the corner, px) and F the focal length in px (from the
frames' scale):

* the radial term k1·|d − δ|²(d − δ) about ``ref + δ`` has, about ``ref``, the quadratic terms
  −k1·N²·(3u²δx + 2uvδy + v²δx) = −K·(3u²εx + 2uvεy + v²εx) in x and
  −K·(u²εy + 2uvεx + 3v²εy) in y;
* each frame's plate projects about the direction of ``ref``, not about the axis: to first
  order that adds (d·δ)·d/F² to the ideal pixel (d = p − ref), i.e. the quadratic terms
  −(N³/F²)·(u²εx + uvεy) in x and −(N³/F²)·(uvεx + v²εy) in y to D.

Other causes have the same patterns and cannot be told apart from δ: a decentering
(Brown–Conrady tangential) distortion P1, P2 is exactly a shift of the radial centre by
−(P1, P2)·N/K, a tilt of the sensor exactly the second pattern.  δ is therefore "not determined"
when the radial term is not significant (3σ) or σ(δ) > 50 px, and is biased by decentering or
tilt when they are present.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ._io import strict_json
from .errors import SolveError
from .geometry import ARCSEC_PER_RAD

#: the distortion's terms (see the module docstring); "r4" is u·r⁴ in x and v·r⁴ in y
TERMS = ("u2", "uv", "v2", "u3", "u2v", "uv2", "v3", "r4")
#: name of the model in ``to_dict`` / the instrument file
MODEL_NAME = "polynomial-3+r5"
#: the plate models a camera model's ``plate_model`` may name
PLATE_MODELS = ("similarity", "affine")
#: Newton iterations of :meth:`CameraModel.undistort` stop below this step (px)
UNDISTORT_TOL_PX = 1e-12
#: the iterations of :func:`fit_camera_model` stop when D changes by less than this (px)
CONVERGED_PX = 1e-4
#: a coefficient block (or the radial term) is significant beyond this many σ
SIGNIFICANCE_SIGMA = 3.0
#: the principal point is not determined when its σ exceeds this (px)
MAX_PRINCIPAL_SIGMA_PX = 50.0

_N_TERMS = len(TERMS)
_QUAD = slice(0, 3)
# indices of the radial pattern in the cubic terms: x: u³ + uv², y: u²v + v³
_RADIAL_X, _RADIAL_Y = (3, 5), (4, 6)
# the quadratic coefficients (x: u², uv, v²; y: u², uv, v²) of a shift ε = δ/N of the radial
# centre, per unit of −K, and of the projection about ref instead of the axis, per unit of
# −N³/F² (columns εx, εy); see the module docstring
_CENTRE_PATTERN = np.array([[3.0, 0.0], [0.0, 2.0], [1.0, 0.0], [0.0, 1.0], [2.0, 0.0], [0.0, 3.0]])
_PROJECTION_PATTERN = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])


# --------------------------------------------------------------------------- the polynomial

def _terms(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The terms (N, 8) of the x and the y distortion at normalised offsets ``uv`` (N, 2)."""
    u, v = uv[:, 0], uv[:, 1]
    r4 = (u * u + v * v) ** 2
    common = [u * u, u * v, v * v, u ** 3, u * u * v, u * v * v, v ** 3]
    return np.stack(common + [u * r4], axis=1), np.stack(common + [v * r4], axis=1)


def _terms_duv(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """∂terms/∂u and ∂terms/∂v (each (N, 8)) of the x terms and of the y terms."""
    u, v = uv[:, 0], uv[:, 1]
    z = np.zeros_like(u)
    r2 = u * u + v * v
    du = [2 * u, v, z, 3 * u * u, 2 * u * v, v * v, z]
    dv = [z, u, 2 * v, z, u * u, 2 * u * v, 3 * v * v]
    xu = np.stack(du + [r2 * r2 + 4 * u * u * r2], axis=1)
    xv = np.stack(dv + [4 * u * v * r2], axis=1)
    yu = np.stack(du + [4 * u * v * r2], axis=1)
    yv = np.stack(dv + [r2 * r2 + 4 * v * v * r2], axis=1)
    return xu, xv, yu, yv


def _as_xy(xy) -> np.ndarray:
    xy = np.atleast_2d(np.asarray(xy, dtype=float))
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise SolveError(f"camera model: pixel coordinates must have shape (N, 2), got {xy.shape}")
    return xy


def _check_shape_matrix(shape) -> np.ndarray:
    s = np.asarray(shape, dtype=float)
    if s.shape != (2, 2) or not np.all(np.isfinite(s)):
        raise SolveError(f"camera model: shape must be a finite 2×2 matrix, got {s.tolist()}")
    if abs(s[0, 1] - s[1, 0]) > 1e-6 or abs(np.linalg.det(s) - 1.0) > 1e-6 or s[0, 0] <= 0:
        raise SolveError("camera model: shape must be symmetric and positive with det 1")
    s = 0.5 * (s + s.T)
    return s if abs(np.linalg.det(s) - 1.0) <= 1e-12 else s / math.sqrt(np.linalg.det(s))


@dataclass(frozen=True, eq=False)
class CameraModel:
    """The distortion ``D`` and the grid shape of a sensor (module docstring).

    ``reference_px`` (2,): the sensor centre; ``norm_px``: the half diagonal (px);
    ``coef_x_px``, ``coef_y_px`` (8,): the coefficients of :data:`TERMS` (px); ``shape``
    (2×2, symmetric, det 1; identity when not fitted); ``plate_model``: what each frame fits with
    this model (``"similarity"`` when the shape is fitted, else ``"affine"``).
    """

    reference_px: np.ndarray
    norm_px: float
    coef_x_px: np.ndarray
    coef_y_px: np.ndarray
    shape: np.ndarray = field(default_factory=lambda: np.eye(2))
    plate_model: str = "affine"

    def __post_init__(self):
        ref = np.asarray(self.reference_px, dtype=float).reshape(2).copy()
        cx = np.asarray(self.coef_x_px, dtype=float).reshape(-1).copy()
        cy = np.asarray(self.coef_y_px, dtype=float).reshape(-1).copy()
        if cx.shape != (_N_TERMS,) or cy.shape != (_N_TERMS,):
            raise SolveError(f"camera model: {_N_TERMS} coefficients per axis are needed ({', '.join(TERMS)})")
        if not (np.all(np.isfinite(ref)) and np.all(np.isfinite(cx)) and np.all(np.isfinite(cy))):
            raise SolveError("camera model: reference_px and the coefficients must be finite")
        norm = float(self.norm_px)
        if not (math.isfinite(norm) and norm > 0):
            raise SolveError(f"camera model: norm_px must be > 0, got {self.norm_px}")
        if self.plate_model not in PLATE_MODELS:
            raise SolveError(f"camera model: plate_model must be one of {', '.join(PLATE_MODELS)}, got {self.plate_model!r}")
        shape = _check_shape_matrix(self.shape).copy()
        for name, value in (("reference_px", ref), ("coef_x_px", cx), ("coef_y_px", cy), ("shape", shape)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "norm_px", norm)

    # ---- constructors and files
    @classmethod
    def identity(cls, shape_px) -> "CameraModel":
        """No distortion, square pixels, for a sensor of numpy shape ``(ny, nx)``."""
        ny, nx = int(shape_px[0]), int(shape_px[1])
        if nx < 2 or ny < 2:
            raise SolveError(f"camera model: sensor shape {tuple(shape_px)} is too small")
        ref = np.array([(nx - 1) / 2.0, (ny - 1) / 2.0])
        return cls(ref, float(np.hypot(*ref)), np.zeros(_N_TERMS), np.zeros(_N_TERMS))

    def to_dict(self) -> dict:
        """JSON-ready: ``model``, ``reference_px``, ``norm_px``, ``terms``, ``coefficients_x_px``,
        ``coefficients_y_px``, ``shape``, ``plate_model`` (the keys of the instrument file's
        ``camera`` block, which :meth:`from_dict` reads)."""
        return {
            "model": MODEL_NAME, "reference_px": self.reference_px.tolist(), "norm_px": self.norm_px,
            "terms": list(TERMS), "coefficients_x_px": self.coef_x_px.tolist(),
            "coefficients_y_px": self.coef_y_px.tolist(), "shape": self.shape.tolist(),
            "plate_model": self.plate_model,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "CameraModel":
        """The model of :meth:`to_dict` (or of a :func:`fit_camera_model` summary; other keys ignored)."""
        if d.get("model", MODEL_NAME) != MODEL_NAME:
            raise SolveError(f"camera model: unknown model {d.get('model')!r} (this dzc reads {MODEL_NAME!r})")
        if list(d.get("terms", TERMS)) != list(TERMS):
            raise SolveError(f"camera model: the terms must be {', '.join(TERMS)}, got {d.get('terms')}")
        try:
            return cls(d["reference_px"], d["norm_px"], d["coefficients_x_px"], d["coefficients_y_px"],
                       np.asarray(d.get("shape", np.eye(2)), dtype=float), d.get("plate_model", "affine"))
        except (KeyError, TypeError, ValueError) as e:
            raise SolveError(f"camera model: missing or malformed key {e}") from None

    # ---- derived
    @property
    def sensor_shape(self) -> tuple[int, int]:
        """The sensor's numpy shape ``(ny, nx)`` (from ``reference_px``)."""
        return int(round(2 * self.reference_px[1] + 1)), int(round(2 * self.reference_px[0] + 1))

    @property
    def is_identity(self) -> bool:
        return not (np.any(self.coef_x_px) or np.any(self.coef_y_px)) and np.array_equal(self.shape, np.eye(2))

    def with_coefficients(self, coef_x_px, coef_y_px) -> "CameraModel":
        return CameraModel(self.reference_px, self.norm_px, coef_x_px, coef_y_px, self.shape, self.plate_model)

    def with_shape(self, shape, plate_model: str) -> "CameraModel":
        return CameraModel(self.reference_px, self.norm_px, self.coef_x_px, self.coef_y_px, shape, plate_model)

    # ---- the distortion
    def _uv(self, xy: np.ndarray) -> np.ndarray:
        return (xy - self.reference_px[None, :]) / self.norm_px

    def distortion_px(self, p_px) -> np.ndarray:
        """D (N, 2; px) at undistorted raw-grid pixels ``p_px`` (N, 2): measured = p + D(p)."""
        tx, ty = _terms(self._uv(_as_xy(p_px)))
        return np.stack([tx @ self.coef_x_px, ty @ self.coef_y_px], axis=1)

    def distortion_dxy(self, p_px) -> np.ndarray:
        """∂D/∂p (N, 2, 2; px/px) at raw-grid pixels ``p_px``."""
        xu, xv, yu, yv = _terms_duv(self._uv(_as_xy(p_px)))
        out = np.empty((len(xu), 2, 2))
        out[:, 0, 0], out[:, 0, 1] = xu @ self.coef_x_px, xv @ self.coef_x_px
        out[:, 1, 0], out[:, 1, 1] = yu @ self.coef_y_px, yv @ self.coef_y_px
        return out / self.norm_px

    def undistort(self, xy_px, *, max_iter: int = 20) -> np.ndarray:
        """The raw-grid pixel p (N, 2) with p + D(p) = ``xy_px`` (measured): Newton's method from
        p = xy − D(xy), until the step is below :data:`UNDISTORT_TOL_PX` (NaN stays NaN)."""
        xy = _as_xy(xy_px)
        if not (np.any(self.coef_x_px) or np.any(self.coef_y_px)):
            return xy.copy()
        p = xy - self.distortion_px(xy)
        for _ in range(max_iter):
            f = p + self.distortion_px(p) - xy
            jac = np.eye(2)[None] + self.distortion_dxy(p)
            step = np.linalg.solve(jac, f[..., None])[..., 0]
            p = p - step
            if not np.nanmax(np.abs(step), initial=0.0) >= UNDISTORT_TOL_PX:
                break
        return p

    def correct(self, xy_px) -> np.ndarray:
        """The ideal pixels (N, 2) of measured pixels ``xy_px`` (N, 2): ref + shape·(p − ref) with
        p the exact solution of p + D(p) = xy (:meth:`undistort`)."""
        p = self.undistort(xy_px)
        if np.array_equal(self.shape, np.eye(2)):
            return p
        return self.reference_px[None, :] + (p - self.reference_px[None, :]) @ self.shape.T

    def jacobian(self, xy_px) -> np.ndarray:
        """∂correct/∂xy (N, 2, 2; px/px) at measured pixels ``xy_px``: shape·(I + ∂D/∂p)⁻¹."""
        p = self.undistort(xy_px)
        return self.shape[None] @ np.linalg.inv(np.eye(2)[None] + self.distortion_dxy(p))

    def distort(self, ideal_px) -> np.ndarray:
        """The measured pixels (N, 2) of ideal pixels (the exact inverse of :meth:`correct`)."""
        ideal = _as_xy(ideal_px)
        p = self.reference_px[None, :] + np.linalg.solve(self.shape, (ideal - self.reference_px[None, :]).T).T
        return p + self.distortion_px(p)

    def sensor_edge_px(self, n_per_edge: int = 101) -> np.ndarray:
        """Pixels (M, 2) along the sensor's four edges (corners included)."""
        ny, nx = self.sensor_shape
        tx, ty = np.linspace(0.0, nx - 1.0, n_per_edge), np.linspace(0.0, ny - 1.0, n_per_edge)
        return np.concatenate([np.column_stack([tx, np.zeros_like(tx)]), np.column_stack([tx, np.full_like(tx, ny - 1.0)]),
                               np.column_stack([np.zeros_like(ty), ty]), np.column_stack([np.full_like(ty, nx - 1.0), ty])])

    def sensor_grid_px(self, n: int = 21) -> np.ndarray:
        """An n×n grid of pixels (n², 2) over the sensor, edges included."""
        ny, nx = self.sensor_shape
        gx, gy = np.meshgrid(np.linspace(0.0, nx - 1.0, n), np.linspace(0.0, ny - 1.0, n))
        return np.column_stack([gx.ravel(), gy.ravel()])


# --------------------------------------------------------------------------- the frames

@dataclass
class CameraFrame:
    """One frame's identified stars for :func:`fit_camera_model`.

    ``xy_px`` (N, 2; origin 0), ``dirs`` (N, 3; unit vectors), ``weights`` (N,; 1/σ² in
    arcsec⁻², or None for equal weights), ``center_px`` (2,; the plate's principal point, or
    None for the sensor centre), ``shape`` = (ny, nx), ``tangent`` (3,; a start, or None),
    ``session`` (which set-up), ``name`` (for messages)."""

    xy_px: np.ndarray
    dirs: np.ndarray
    weights: np.ndarray | None
    center_px: np.ndarray | None
    shape: tuple
    tangent: np.ndarray | None = None
    session: int = 0
    name: str = ""


@dataclass
class CameraFit:
    """The result of :func:`fit_camera_model`: ``model``, the JSON-ready ``summary`` (the
    instrument file's ``camera`` block), ``diagnostics`` (the binned residual field) and
    ``undetermined`` (``{"what", "why"}`` items)."""

    model: CameraModel
    summary: dict
    diagnostics: dict
    undetermined: list


@dataclass
class _FrameResiduals:
    """The inliers of all frames' plate fits: pixel residuals (measured − model, px), their
    weights (px⁻²), the undistorted raw-grid pixels and the frame of each star."""

    r_px: np.ndarray
    w_px: np.ndarray
    p_px: np.ndarray
    xy_px: np.ndarray
    frame: np.ndarray


@dataclass
class _Distortion:
    """One weighted least-squares fit of the distortion update (per axis)."""

    dcoef_x_px: np.ndarray
    dcoef_y_px: np.ndarray
    cov_x: np.ndarray
    cov_y: np.ndarray
    n_stars: int


# --------------------------------------------------------------------------- fitting steps

def _check_frames(frames, base_model: str, min_frames: int, iterations: int) -> tuple[int, int]:
    """The common sensor shape (ny, nx); SolveError for too few frames or mixed sensors."""
    if base_model not in PLATE_MODELS:
        raise SolveError(f"camera fit: base_model must be one of {', '.join(PLATE_MODELS)}, got {base_model!r}")
    if iterations < 1:
        raise SolveError(f"camera fit: iterations must be ≥ 1, got {iterations}")
    frames = list(frames)
    if len(frames) < max(int(min_frames), 1):
        raise SolveError(f"camera fit: {len(frames)} frames are too few to fit a camera model (need ≥ {min_frames})")
    shapes = {tuple(int(s) for s in f.shape) for f in frames}
    if len(shapes) != 1:
        raise SolveError(f"camera fit: the frames come from different sensors (shapes {sorted(shapes)})")
    return shapes.pop()


def _fit_frames(frames, camera: CameraModel | None, model: str) -> list:
    """Each frame's plate fit (``dzc.plate.fit_plate``) with ``camera`` held fixed."""
    from .plate import fit_plate

    sols = []
    for k, f in enumerate(frames):
        try:
            sols.append(fit_plate(f.xy_px, f.dirs, weights=f.weights, model=model, center_px=f.center_px,
                                  shape=f.shape, tangent=f.tangent, camera=camera))
        except SolveError as e:
            raise SolveError(f"camera fit: frame {f.name or k}: {e.message}") from None
    return sols


def _pixel_residuals_px(sol, xy: np.ndarray) -> np.ndarray:
    """Measured − model pixel (N, 2; px) of each star: (∂(ξ, η)/∂xy)⁻¹ · (model − catalogue)."""
    jac = sol.pixel_to_standard_dxy(xy)
    return np.linalg.solve(jac, (sol.residuals_arcsec / ARCSEC_PER_RAD)[..., None])[..., 0]


def _collect(frames, sols, camera: CameraModel | None) -> _FrameResiduals:
    """The inliers' pixel residuals and weights of all frames (weights: the star weights
    times the frame's scale², px⁻²)."""
    parts = []
    for k, (f, sol) in enumerate(zip(frames, sols)):
        xy = np.asarray(f.xy_px, dtype=float)
        r = _pixel_residuals_px(sol, xy)
        w = np.ones(len(xy)) if f.weights is None else np.asarray(f.weights, dtype=float)
        w = w * sol.scale_arcsec_per_px ** 2
        p = xy if camera is None else camera.undistort(xy)
        m = sol.inliers & (w > 0)
        parts.append((r[m], w[m], p[m], xy[m], np.full(np.count_nonzero(m), k)))
    return _FrameResiduals(*(np.concatenate([p[i] for p in parts]) for i in range(5)))


def _weighted_lsq(design: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares: the solution and its covariance scaled by the residual variance."""
    sw = np.sqrt(w)
    a = design * sw[:, None]
    scale = np.sqrt(np.sum(a * a, axis=0))
    scale[scale == 0] = 1.0
    normal = (a / scale).T @ (a / scale)
    if np.linalg.cond(normal) > 1e12:
        raise SolveError("camera fit: the stars do not constrain the distortion terms (too few or badly spread over the sensor)")
    ninv = np.linalg.inv(normal) / np.outer(scale, scale)
    sol = ninv @ (a.T @ (y * sw))
    dof = len(y) - design.shape[1]
    chi2 = float(np.sum(w * (y - design @ sol) ** 2))
    return sol, ninv * (chi2 / dof)


def _fit_distortion(res: _FrameResiduals, camera: CameraModel, n_frames: int) -> _Distortion:
    """The update of D fitted to the pixel residuals: the 8 terms per axis, with a constant and a
    linear term per frame and axis as nuisance (what each frame's affine plate absorbs)."""
    n = len(res.r_px)
    n_par = _N_TERMS + 3 * n_frames
    if n - n_par < 2 * _N_TERMS:
        raise SolveError(f"camera fit: {n} stars are too few for the {_N_TERMS} distortion terms per axis "
                         f"and {n_frames} frames (need ≥ {n_par + 2 * _N_TERMS})")
    uv = camera._uv(res.p_px)
    tx, ty = _terms(uv)
    nuis = np.zeros((n, 3 * n_frames))
    idx = 3 * res.frame
    nuis[np.arange(n), idx] = 1.0
    nuis[np.arange(n), idx + 1] = uv[:, 0]
    nuis[np.arange(n), idx + 2] = uv[:, 1]
    # D(p) enters the residual as measured − model: r ≈ (D_true − D)(p), so the update is +fit
    sx, cx = _weighted_lsq(np.hstack([tx, nuis]), res.r_px[:, 0], res.w_px)
    sy, cy = _weighted_lsq(np.hstack([ty, nuis]), res.r_px[:, 1], res.w_px)
    t = slice(0, _N_TERMS)
    return _Distortion(sx[t], sy[t], cx[t, t], cy[t, t], n)


def _max_abs_px(camera: CameraModel, coef_x, coef_y, pts: np.ndarray) -> float:
    """max |D| (px) of the coefficients at ``pts``."""
    d = camera.with_coefficients(coef_x, coef_y).distortion_px(pts)
    return float(np.max(np.hypot(d[:, 0], d[:, 1])))


def _shape_from_plates(sols) -> np.ndarray:
    """The frames' mean grid shape: the symmetric factor P of each plate's polar decomposition
    A = U·P (U orthogonal, a rotation or, for det A < 0, a reflection), normalised to det 1."""
    acc = np.zeros((2, 2))
    for sol in sols:
        _, s, vt = np.linalg.svd(sol.linear_matrix)
        p = vt.T @ np.diag(s) @ vt
        acc += p / math.sqrt(s[0] * s[1])
    acc = 0.5 * (acc + acc.T) / len(sols)
    return acc / math.sqrt(np.linalg.det(acc))


def _rms_arcsec(sols) -> float:
    """Per-coordinate rms (arcsec) of all frames' inliers: √(Σ|res|²/2n)."""
    r = np.concatenate([s.residuals_arcsec[s.inliers] for s in sols])
    return float(np.sqrt(np.sum(r * r) / (2 * max(len(r), 1))))


# --------------------------------------------------------------------------- derived quantities

def _radial_and_centre(camera: CameraModel, dist: _Distortion, focal_px: float) -> dict:
    """k1 (px⁻²) from the cubic coefficients' radial pattern (their least-squares projection on
    x: u³ + uv², y: u²v + v³), the principal point's offset δ (px) from the quadratic ones
    (module docstring; ``focal_px``: the focal length in px), and their σ."""
    cx, cy, n = camera.coef_x_px, camera.coef_y_px, camera.norm_px
    k_px = (cx[3] + cx[5] + cy[4] + cy[6]) / 4.0   # K = k1·N³, the radial term at r = 1
    var_k = (dist.cov_x[3, 3] + dist.cov_x[5, 5] + 2 * dist.cov_x[3, 5]
             + dist.cov_y[4, 4] + dist.cov_y[6, 6] + 2 * dist.cov_y[4, 6]) / 16.0
    sig_k = math.sqrt(max(var_k, 0.0))
    out = {"k1_px2": k_px / n ** 3, "sigma_k1_px2": sig_k / n ** 3, "delta_px": None, "sigma_delta_px": None}
    significant = abs(k_px) > SIGNIFICANCE_SIGMA * sig_k and k_px != 0
    out["why"] = None if significant else (
        f"the radial term is not significant (K = {k_px:.3g} ± {sig_k:.2g} px at the corner, < {SIGNIFICANCE_SIGMA:g}σ)")
    if k_px == 0:
        return out
    q = np.concatenate([cx[_QUAD], cy[_QUAD]])
    cq = np.zeros((6, 6))
    cq[:3, :3], cq[3:, 3:] = dist.cov_x[_QUAD, _QUAD], dist.cov_y[_QUAD, _QUAD]
    g = -k_px * _CENTRE_PATTERN - (n ** 3 / focal_px ** 2) * _PROJECTION_PATTERN
    eps, cov_eps = _centre_offset(q, cq, g, sig_k)
    if eps is None:
        out["why"] = out["why"] or "the quadratic terms do not constrain the centre of the radial distortion"
        return out
    out["delta_px"] = eps * n
    out["sigma_delta_px"] = np.sqrt(np.diag(cov_eps)) * n
    if significant and np.max(out["sigma_delta_px"]) > MAX_PRINCIPAL_SIGMA_PX:
        out["why"] = (f"the centre of the radial distortion is too uncertain (σ = "
                      f"{np.max(out['sigma_delta_px']):.0f} px > {MAX_PRINCIPAL_SIGMA_PX:g} px)")
    return out


def _centre_offset(q: np.ndarray, cq: np.ndarray, g: np.ndarray, sig_k: float):
    """Generalised least squares q = g·ε for the normalised principal-point offset ε (2,), with
    the quadratic coefficients ``q`` (6,; px) of covariance ``cq``; the covariance adds σ(K)'s
    share through the radial pattern.  (None, None) when singular."""
    wq = np.linalg.pinv(cq)
    try:
        ncov = np.linalg.inv(g.T @ wq @ g)
    except np.linalg.LinAlgError:
        return None, None
    eps = ncov @ g.T @ wq @ q
    # ∂ε/∂K: g depends on K through −K·_CENTRE_PATTERN
    de_dk = ncov @ g.T @ wq @ (_CENTRE_PATTERN @ eps)
    cov_eps = ncov + np.outer(de_dk, de_dk) * sig_k ** 2
    if not (np.all(np.isfinite(eps)) and np.all(np.isfinite(cov_eps))):
        return None, None
    return eps, cov_eps


def _significance(dist: _Distortion, camera: CameraModel) -> tuple[float, float]:
    """χ² of the 16 coefficients against zero and its 3σ-equivalent threshold."""
    from scipy.stats import chi2, norm

    c = np.concatenate([camera.coef_x_px, camera.coef_y_px])
    cov = np.zeros((2 * _N_TERMS, 2 * _N_TERMS))
    cov[:_N_TERMS, :_N_TERMS], cov[_N_TERMS:, _N_TERMS:] = dist.cov_x, dist.cov_y
    x2 = float(c @ np.linalg.pinv(cov) @ c)
    return x2, float(chi2.isf(2 * norm.sf(SIGNIFICANCE_SIGMA), 2 * _N_TERMS))


def _binned_field(frames, sol_sets, cameras, grid, shape) -> dict:
    """Mean pixel residuals (measured − model, sensor x/y, px) of all frames' inliers in
    ``grid = (n_x, n_y)`` bins of the sensor, for each (plate fits, camera) pair: [iy][ix]
    lists, None where a bin has no star."""
    nbx, nby = int(grid[0]), int(grid[1])
    ny, nx = shape
    ex, ey = np.linspace(-0.5, nx - 0.5, nbx + 1), np.linspace(-0.5, ny - 0.5, nby + 1)
    out = {"x_px": (0.5 * (ex[1:] + ex[:-1])).tolist(), "y_px": (0.5 * (ey[1:] + ey[:-1])).tolist()}
    for label, sols, cam in zip(("before", "after"), sol_sets, cameras):
        res = _collect(frames, sols, cam)
        ix = np.clip(np.digitize(res.xy_px[:, 0], ex) - 1, 0, nbx - 1)
        iy = np.clip(np.digitize(res.xy_px[:, 1], ey) - 1, 0, nby - 1)
        count = np.zeros((nby, nbx))
        np.add.at(count, (iy, ix), 1.0)
        for axis, name in ((0, "dx"), (1, "dy")):
            s = np.zeros((nby, nbx))
            np.add.at(s, (iy, ix), res.r_px[:, axis])
            mean = np.where(count > 0, s / np.maximum(count, 1), np.nan)
            out[f"{label}_{name}_px"] = [[None if not np.isfinite(v) else float(v) for v in row] for row in mean]
        out["n_stars"] = count.astype(int).tolist()
    return out


def _scales(sols) -> dict:
    """The frames' similarity scales: mean, its σ (scatter/√n) and the scatter in ppm."""
    s = np.array([sol.scale_arcsec_per_px for sol in sols])
    mean = float(np.mean(s))
    std = float(np.std(s, ddof=1)) if len(s) > 1 else None
    return {"scale_arcsec_per_px": mean,
            "sigma_scale_arcsec_per_px": None if std is None else std / math.sqrt(len(s)),
            "scale_rms_ppm": None if std is None else std / mean * 1e6}


def _summary(camera: CameraModel, dist: _Distortion, stats: dict) -> tuple[dict, list]:
    """The JSON-ready ``camera`` block and the undetermined items."""
    rc = _radial_and_centre(camera, dist, ARCSEC_PER_RAD / stats["scales"]["scale_arcsec_per_px"])
    undetermined = []
    principal = [None, None]
    sig_principal = [None, None]
    if rc["why"] is None:
        principal = (camera.reference_px + rc["delta_px"]).tolist()
        sig_principal = rc["sigma_delta_px"].tolist()
    else:
        undetermined.append({"what": "camera.principal point", "why": rc["why"]})
    d = camera.to_dict()
    summary = {
        "determined": stats["determined"], "reason": stats["reason"], "model": d["model"],
        "reference_px": d["reference_px"], "norm_px": d["norm_px"], "terms": d["terms"],
        "coefficients_x_px": d["coefficients_x_px"], "coefficients_y_px": d["coefficients_y_px"],
        "sigma_coefficients_x_px": np.sqrt(np.diag(dist.cov_x)).tolist(),
        "sigma_coefficients_y_px": np.sqrt(np.diag(dist.cov_y)).tolist(),
        "shape": d["shape"], "plate_model": d["plate_model"],
        "radial_k1_px2": rc["k1_px2"], "sigma_radial_k1_px2": rc["sigma_k1_px2"],
        "principal_x_px": principal[0], "principal_y_px": principal[1],
        "sigma_principal_x_px": sig_principal[0], "sigma_principal_y_px": sig_principal[1],
        **stats["scales"],
        "n_frames": stats["n_frames"], "n_stars": dist.n_stars,
        "rms_before_arcsec": stats["rms_before_arcsec"], "rms_after_arcsec": stats["rms_after_arcsec"],
        "max_correction_px": _max_abs_px(camera, camera.coef_x_px, camera.coef_y_px, camera.sensor_edge_px()),
    }
    return strict_json(summary), undetermined


def _field_sigma_max_px(camera: CameraModel, dist: _Distortion) -> float:
    """The largest σ (px) of D over the sensor, from the coefficients' covariance."""
    tx, ty = _terms(camera._uv(camera.sensor_grid_px()))
    vx = np.einsum("ij,jk,ik->i", tx, dist.cov_x, tx)
    vy = np.einsum("ij,jk,ik->i", ty, dist.cov_y, ty)
    return float(np.sqrt(np.max(vx + vy)))


def _verdict(camera: CameraModel, dist: _Distortion, it: dict, rms: tuple[float, float]) -> tuple[bool, str]:
    """Whether the model is to be applied and why: the iterations settled (the last change of D
    below 1e-4 px, or below a tenth of D's σ), and the fixed model describes the frames as well
    as their own plates (rms within 2 %); the reason also says whether D is significant."""
    x2, x2_limit = _significance(dist, camera)
    sig = (f"the distortion is {'' if x2 > x2_limit else 'not '}significant (χ² = {x2:.4g} for "
           f"{2 * _N_TERMS} coefficients, {SIGNIFICANCE_SIGMA:g}σ limit {x2_limit:.3g})")
    change, n_it = it["change_px"], it["iterations"]
    sigma_max = _field_sigma_max_px(camera, dist)
    if change < CONVERGED_PX:
        how = f"converged in {n_it} iterations"
    elif change < 0.1 * sigma_max:
        how = f"stopped after {n_it} iterations, D changing by {change:.2g} px (< 0.1σ = {0.1 * sigma_max:.2g} px)"
    else:
        return False, (f"not converged in {n_it} iterations (D still changing by {change:.2g} px, "
                       f"σ {sigma_max:.2g} px); {sig}")
    rms_before, rms_after = rms
    if not rms_after <= 1.02 * rms_before:
        return False, (f"the fixed camera model fits worse than each frame's own plate "
                       f"(rms {rms_after:.4g}\" vs {rms_before:.4g}\"); {sig}")
    return True, f"{how}; rms {rms_before:.4g}\" → {rms_after:.4g}\"; max σ of D {sigma_max:.2g} px; {sig}"


# --------------------------------------------------------------------------- the fit

def _iterate_distortion(frames, sols0, camera: CameraModel, base_model: str, iterations: int):
    """Alternate the frames' plate fits and the distortion fit until D changes by less than
    :data:`CONVERGED_PX` anywhere on the sensor; returns the camera, the last distortion fit
    and {"change_px": its largest change of D, "iterations": how many}."""
    grid = camera.sensor_grid_px()
    sols = sols0
    for it in range(1, iterations + 1):
        if it > 1:
            sols = _fit_frames(frames, camera, base_model)
        dist = _fit_distortion(_collect(frames, sols, camera), camera, len(frames))
        change = _max_abs_px(camera, dist.dcoef_x_px, dist.dcoef_y_px, grid)
        camera = camera.with_coefficients(camera.coef_x_px + dist.dcoef_x_px, camera.coef_y_px + dist.dcoef_y_px)
        if change < CONVERGED_PX:
            break
    return camera, dist, {"change_px": change, "iterations": it}


def fit_camera_model(frames, *, base_model: str = "affine", iterations: int = 4, min_frames: int = 3,
                     grid=(8, 8)) -> CameraFit:
    """Fit the camera model (distortion ``D`` and grid ``shape``) from many frames' stars.

    ``frames``: :class:`CameraFrame` items of one sensor.  Steps: (1) each frame's ``base_model``
    plate (``"affine"`` or ``"similarity"``) without a camera model: ``rms_before_arcsec`` and
    the ``before`` field; (2) alternately the frames' plates with the current ``D`` and a
    weighted least-squares fit of the update of ``D`` to all frames' inliers' pixel residuals
    (measured − model, px), with a constant and a linear term per frame as nuisance, until ``D``
    changes by < 1e-4 px anywhere (at most ``iterations`` rounds; the clipping of the first,
    distortion-free plates keeps some corner stars out, so 3–5 are typical); (3) each frame's affine plate
    with the final ``D``; the grid ``shape`` is the mean symmetric polar factor of their linear
    parts, normalised to det 1; (4) each frame's similarity plate with the full model:
    ``rms_after_arcsec``, the scales and the ``after`` field.  ``grid`` = (n_x, n_y) bins of the
    residual field.  Always returns the fit when it can be computed; ``summary["determined"]``
    and ``reason`` say whether it is fit to be applied and whether the distortion is significant.
    Raises :class:`~dzc.errors.SolveError` for fewer than ``min_frames`` frames, mixed sensors
    or too few stars for the terms.
    """
    frames = list(frames)
    shape = _check_frames(frames, base_model, min_frames, iterations)
    camera = CameraModel.identity(shape)
    sols_before = _fit_frames(frames, None, base_model)
    camera, dist, it = _iterate_distortion(frames, sols_before, camera, base_model, iterations)
    shape_matrix = _shape_from_plates(_fit_frames(frames, camera, "affine"))
    camera = camera.with_shape(shape_matrix, "similarity")
    sols_after = _fit_frames(frames, camera, "similarity")
    rms_before, rms_after = _rms_arcsec(sols_before), _rms_arcsec(sols_after)
    determined, reason = _verdict(camera, dist, it, (rms_before, rms_after))
    stats = {"determined": determined, "reason": reason, "scales": _scales(sols_after), "n_frames": len(frames),
             "rms_before_arcsec": rms_before, "rms_after_arcsec": rms_after}
    summary, undetermined = _summary(camera, dist, stats)
    diagnostics = _binned_field(frames, (sols_before, sols_after), (None, camera), grid, shape)
    return CameraFit(camera, summary, diagnostics, undetermined)
