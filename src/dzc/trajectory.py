"""The stellar image-point trajectory between two frames (paper 001, eqs. 1–9) and a rigorous
predictor through the plate solutions.

Conventions (docs/architecture.md): pixel coordinates ``(x, y)`` with origin 0 at the centre of
the first pixel, ``x`` = column, ``y`` = row; directions are ITRS unit vectors ``(N, 3)``; the
rotation encoder increases clockwise seen from above (a rotation by −ROTATANG about the up axis).

Three levels of description of how a star's image moves from frame 1 to frame 2:

1. :func:`fit_trajectory` — the paper's empirical 4-parameter model (eq. 7)

       x' = a·x − b·y + c1,   y' = b·x + a·y + c2,

   with ``x, y, x', y'`` measured from a chosen ``center``; ``a, b, c1, c2`` by least squares over
   the stars common to both frames (eq. 8).  It is a similarity transform (rotation by
   ``atan2(b, a)``, scale ``hypot(a, b)``, shift).  The predictions do not depend on the centre
   (only ``c1, c2`` do): the model is closed under translations.

2. :func:`physical_coefficients` / :func:`physical_trajectory` — the physics behind eq. 7
   (paper eqs. 1–6, re-derived, see docs/fill.md): a levelled instrument turned by ``rotation``
   φ about the vertical, the Earth turned by θ, sensor azimuth A, latitude Φ, focal length f.
   To first order in θ the image rotates by φ − θ·sinΦ and shifts by f·θ·cosΦ along the
   azimuth A + φ::

       a  = cos(φ − θ sinΦ) ≈ cos φ + θ sinΦ sin φ
       b  = sin(φ − θ sinΦ) ≈ sin φ − θ sinΦ cos φ
       c1 = f θ cosΦ cos(A + φ)
       c2 = f θ cosΦ sin(A + φ)

   :func:`physical_trajectory` does the same without approximation (rotation matrices and the
   central projection).  The neglected terms are of order θ·r²/f (0.1–0.2 px for a 4096² sensor
   at f = 66 700 px and 45 s between frames): the floor of the paper's model.

3. :func:`rigorous_predict` — beyond the paper: the neighbour's plate solution (pixel ⇄ ITRS
   direction), the encoder's rotation difference about the instrument axis and the Earth's
   rotation between the epochs, through the full projection.  No common stars are needed, so it
   also works for a frame that is clouded over entirely.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .errors import SolveError

__all__ = [
    "Trajectory",
    "fit_trajectory",
    "on_sensor",
    "physical_coefficients",
    "physical_trajectory",
    "PlateLike",
    "earth_rotation_rad",
    "rotation_about",
    "axis_from_plates",
    "refraction_constant_arcsec",
    "rigorous_predict",
    "EARTH_ROTATION_RATE_RAD_PER_S",
    "sensor_size_px",
]

#: Earth rotation angle rate, rad per SI second of UT1 (IERS Conventions 2010, eq. 5.15:
#: ERA = 2π(0.779… + 1.00273781191135448·Du)).  Over the minute between two frames UT1 − UTC
#: changes by < 1 µs, so the rate times the UTC interval is exact to < 0.01 mas.
EARTH_ROTATION_RATE_RAD_PER_S = 2.0 * np.pi * 1.00273781191135448 / 86400.0


# ---------------------------------------------------------------------------------------------
# 1. the paper's 4-parameter model (eqs. 7–8)
# ---------------------------------------------------------------------------------------------

def _as_xy(xy, name: str) -> np.ndarray:
    arr = np.asarray(xy, dtype=float)
    if arr.ndim == 1 and arr.size == 2:
        arr = arr.reshape(1, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise SolveError(f"{name} must have shape (N, 2) in pixels, got {arr.shape}")
    return arr


def _design(xy_c: np.ndarray) -> np.ndarray:
    """Rows of eq. 8 for centred coordinates: [x, −y, 1, 0] and [y, x, 0, 1] per star, (2N, 4)."""
    n = len(xy_c)
    A = np.zeros((2 * n, 4))
    A[0::2, 0] = xy_c[:, 0]
    A[0::2, 1] = -xy_c[:, 1]
    A[0::2, 2] = 1.0
    A[1::2, 0] = xy_c[:, 1]
    A[1::2, 1] = xy_c[:, 0]
    A[1::2, 3] = 1.0
    return A


@dataclass(frozen=True)
class Trajectory:
    """The fitted image-point trajectory from one frame to another (paper 001, eq. 7).

    Attributes
    ----------
    a, b : float
        Rotation-and-scale coefficients (dimensionless): rotation ``atan2(b, a)``, scale
        ``hypot(a, b)``.
    c1, c2 : float
        Shift in pixels, for coordinates relative to ``center``.
    rms_px : float
        RMS length of the position residuals of the stars used, ``sqrt(mean(dx² + dy²))`` (px).
    n : int
        Number of stars used in the fit.
    center : (float, float)
        The origin ``(cx, cy)`` of the centred coordinates, in dzc pixels (origin 0).
    sigma_px : float
        Per-coordinate standard deviation of unit weight, ``sqrt(Σr² / (2n − 4))`` (px); NaN for
        n = 2.
    cov : (4, 4) ndarray
        Covariance of ``(a, b, c1, c2)`` (from ``sigma_px``).
    used : (M,) bool ndarray
        Which of the input pairs were used (the others were clipped as outliers).
    """

    a: float
    b: float
    c1: float
    c2: float
    rms_px: float
    n: int
    center: tuple[float, float] = (0.0, 0.0)
    sigma_px: float = float("nan")
    cov: np.ndarray = field(default_factory=lambda: np.full((4, 4), np.nan), repr=False)
    used: np.ndarray = field(default_factory=lambda: np.zeros(0, bool), repr=False)

    @property
    def rotation_deg(self) -> float:
        """Image rotation from the first frame to the second, counter-clockwise in (x, y), deg."""
        return float(np.degrees(np.arctan2(self.b, self.a)))

    @property
    def scale(self) -> float:
        """Scale factor ``hypot(a, b)`` (1 for a pure rotation)."""
        return float(np.hypot(self.a, self.b))

    @property
    def n_rejected(self) -> int:
        return int(self.used.size - self.n)

    def predict(self, xy) -> np.ndarray:
        """Positions ``(N, 2)`` in the second frame (px) of points ``xy`` ``(N, 2)`` of the first (eq. 7)."""
        xy = _as_xy(xy, "xy")
        cx, cy = self.center
        x = xy[:, 0] - cx
        y = xy[:, 1] - cy
        return np.column_stack([self.a * x - self.b * y + self.c1 + cx,
                                self.b * x + self.a * y + self.c2 + cy])

    def predict_sigma(self, xy) -> np.ndarray:
        """Per-coordinate standard error (px) of a predicted position compared with where the
        star would be measured: ``sqrt(σ² + var(model at xy))``, from ``sigma_px`` and ``cov``."""
        xy = _as_xy(xy, "xy")
        A = _design(xy - np.asarray(self.center))
        var_model = np.einsum("ij,jk,ik->i", A, self.cov, A).reshape(-1, 2).mean(axis=1)
        return np.sqrt(self.sigma_px ** 2 + var_model)

    def inverse(self) -> "Trajectory":
        """The trajectory from the second frame back to the first (same centre)."""
        s2 = self.a ** 2 + self.b ** 2
        ai, bi = self.a / s2, -self.b / s2
        c1 = -(ai * self.c1 - bi * self.c2)
        c2 = -(bi * self.c1 + ai * self.c2)
        return Trajectory(ai, bi, c1, c2, self.rms_px, self.n, self.center, self.sigma_px,
                          np.full((4, 4), np.nan), self.used)

    def as_dict(self) -> dict:
        return {"a": self.a, "b": self.b, "c1": self.c1, "c2": self.c2, "rms_px": self.rms_px,
                "n_common": self.n, "n_rejected": self.n_rejected, "sigma_px": self.sigma_px,
                "rotation_deg": self.rotation_deg, "scale": self.scale,
                "center_x_px": self.center[0], "center_y_px": self.center[1], "pixel_origin": 0}


def _lsq(xy_from_c: np.ndarray, xy_to_c: np.ndarray):
    A = _design(xy_from_c)
    L = xy_to_c.reshape(-1)                      # x'0, y'0, x'1, y'1, ... matches the rows of A
    p, *_ = np.linalg.lstsq(A, L, rcond=None)    # eq. 8
    r = (L - A @ p).reshape(-1, 2)
    return p, r, A


def fit_trajectory(xy_from, xy_to, center=(0.0, 0.0), *, clip_sigma: float | None = 4.0,
                   clip_floor_px: float = 1.0, min_stars: int = 2) -> Trajectory:
    """Fit the paper's trajectory model (eq. 7) by least squares (eq. 8).

    Parameters
    ----------
    xy_from, xy_to : (N, 2) array_like
        Pixel positions (origin 0) of the same N stars (matched by catalogue id) in the first and
        the second frame.
    center : (cx, cy)
        Origin of the centred coordinates (px).  The paper uses the sensor centre; predictions do
        not depend on it, only ``c1, c2`` do.
    clip_sigma, clip_floor_px :
        Outlier rejection (e.g. a mis-identified star): iteratively drop the worst star while
        its residual length exceeds ``max(clip_sigma · sigma_px · √2, clip_floor_px)``.
        ``clip_sigma=None`` gives the paper's plain least squares.
    min_stars :
        At least this many stars (≥ 2: four unknowns, two equations per star).

    Raises
    ------
    SolveError
        Too few stars, mismatched shapes or a degenerate configuration.
    """
    xy_from = _as_xy(xy_from, "xy_from")
    xy_to = _as_xy(xy_to, "xy_to")
    if xy_from.shape != xy_to.shape:
        raise SolveError(f"xy_from and xy_to differ in shape: {xy_from.shape} vs {xy_to.shape}")
    if not (np.all(np.isfinite(xy_from)) and np.all(np.isfinite(xy_to))):
        raise SolveError("star positions contain NaN or infinity")
    min_stars = max(2, int(min_stars))
    n_all = len(xy_from)
    if n_all < min_stars:
        raise SolveError(f"trajectory needs at least {min_stars} common stars, got {n_all}")
    c = np.asarray(center, dtype=float).reshape(2)
    f_c = xy_from - c
    t_c = xy_to - c
    used = np.ones(n_all, bool)
    while True:
        idx = np.flatnonzero(used)
        if np.ptp(f_c[idx], axis=0).max() == 0.0:
            raise SolveError("trajectory stars all at one position: the fit is degenerate")
        p, r, A = _lsq(f_c[idx], t_c[idx])
        n = len(idx)
        dof = 2 * n - 4
        ss = float(np.sum(r ** 2))
        sigma = np.sqrt(ss / dof) if dof > 0 else float("nan")
        if clip_sigma is None or dof <= 2:
            break
        rlen = np.hypot(r[:, 0], r[:, 1])
        worst = int(np.argmax(rlen))
        if rlen[worst] <= max(clip_sigma * sigma * np.sqrt(2.0), clip_floor_px) or n - 1 < min_stars:
            break
        used[idx[worst]] = False
    N = A.T @ A
    cov = np.linalg.inv(N) * sigma ** 2 if np.isfinite(sigma) else np.full((4, 4), np.nan)
    rms = float(np.sqrt(ss / n))
    return Trajectory(float(p[0]), float(p[1]), float(p[2]), float(p[3]), rms, n,
                      (float(c[0]), float(c[1])), float(sigma), cov, used)


def on_sensor(xy, size, margin_px: float = 0.0) -> np.ndarray:
    """Eq. 9 with the sensor's real bounds: True where ``margin ≤ x ≤ NX − 1 − margin`` and
    ``margin ≤ y ≤ NY − 1 − margin`` (pixel centres, origin 0; NX columns, NY rows).

    The paper's eq. 9 (``|x| ≤ h`` with h the side length) is garbled; the range of pixel centres
    is what a centroid can return, so a prediction outside it cannot be a measured star image.
    """
    xy = _as_xy(xy, "xy")
    nx, ny = sensor_size_px(size)
    m = float(margin_px)
    return ((xy[:, 0] >= m) & (xy[:, 0] <= nx - 1 - m) & (xy[:, 1] >= m) & (xy[:, 1] <= ny - 1 - m))


def sensor_size_px(size) -> tuple[int, int]:
    """The sensor size ``(NX, NY)`` (columns, rows) as two positive ints; :class:`SolveError`
    for anything else."""
    try:
        nx, ny = (int(v) for v in size)
    except (TypeError, ValueError):
        raise SolveError(f"sensor size must be (NX, NY) in pixels, got {size!r}") from None
    if nx < 1 or ny < 1:
        raise SolveError(f"sensor size must be positive, got {nx}x{ny}")
    return nx, ny


# ---------------------------------------------------------------------------------------------
# 2. the physics behind eq. 7 (paper eqs. 1–6, re-derived)
# ---------------------------------------------------------------------------------------------

def physical_coefficients(rotation_deg: float, earth_rotation_deg: float, azimuth_deg: float,
                          latitude_deg: float, focal_px: float, parity: int = 1):
    """First-order (in θ) coefficients ``(a, b, c1, c2)`` of eq. 7 from the physics.

    Parameters (the paper's symbols; the paper typesets rotation and latitude both as φ)
    ----------
    rotation_deg : φ, the instrument's turn from frame 1 to frame 2 about the vertical, in the
        sense of eqs. 1–2 (for ``parity=1``: from north towards the sensor frame's east axis).
    earth_rotation_deg : θ, the Earth's rotation angle between the two mid-exposure epochs
        (≈ 15.04″ per second of time), positive forward in time.
    azimuth_deg : A, the sensor azimuth of eq. 1 in frame 1: ``x0 = x cos A + y sin A``,
        ``y0 = y cos A − x sin A`` with ``x0`` east and ``y0`` north in the image plane.
    latitude_deg : Φ, the station's (astronomical) latitude.
    focal_px : f, the focal length in pixels.
    parity : +1 for the paper's sensor (image point of direction (e, n, u) at
        ``(x0, y0) = −f·(e, n)/u``: a point-inverted image); −1 for a mirrored sensor, i.e. the
        relations hold for ``(−x, y)``.

    Returns ``(a, b, c1, c2)`` for coordinates centred on the point where the vertical through the
    lens meets the sensor (for other centres ``c1, c2`` change; see :func:`fit_trajectory`).

    Derivation (docs/fill.md): the stars turn by −θ about the pole P = (0, cosΦ, sinΦ) in
    (east, north, up); to first order the image in the north-aligned plane turns by −θ sinΦ and
    moves by f θ cosΦ towards +x0; eqs. 1–2 then give ``(x', y') = R(φ − θ sinΦ)(x, y)
    + f θ cosΦ (cos(A+φ), sin(A+φ))``.
    """
    phi = np.radians(rotation_deg)
    th = np.radians(earth_rotation_deg)
    lat = np.radians(latitude_deg)
    psi = np.radians(azimuth_deg) + phi
    rot = phi - th * np.sin(lat)
    a = np.cos(rot)
    b = np.sin(rot)
    c1 = focal_px * th * np.cos(lat) * np.cos(psi)
    c2 = focal_px * th * np.cos(lat) * np.sin(psi)
    if parity == -1:
        b, c1 = -b, -c1
    elif parity != 1:
        raise SolveError(f"parity must be +1 or -1, got {parity!r}")
    return float(a), float(b), float(c1), float(c2)


def _rot3(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Right-handed rotation matrix by ``angle_rad`` about the unit vector ``axis``."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(axis, float) * angle_rad).as_matrix()


def physical_trajectory(xy, rotation_deg: float, earth_rotation_deg: float, azimuth_deg: float,
                        latitude_deg: float, focal_px: float, center=(0.0, 0.0),
                        parity: int = 1) -> np.ndarray:
    """Exact image positions ``(N, 2)`` in frame 2 of image points ``xy`` of frame 1 (no small-angle
    approximation): eq. 1, the star direction of the central projection, the diurnal rotation
    about the pole, the projection again and eq. 2.  Parameters as :func:`physical_coefficients`;
    ``center`` is where the vertical through the lens meets the sensor (px).

    Points whose star would be behind the image plane after the rotation give NaN.
    """
    xy = _as_xy(xy, "xy")
    c = np.asarray(center, float)
    x = xy[:, 0] - c[0]
    y = xy[:, 1] - c[1]
    if parity == -1:
        x = -x
    elif parity != 1:
        raise SolveError(f"parity must be +1 or -1, got {parity!r}")
    A = np.radians(azimuth_deg)
    psi = A + np.radians(rotation_deg)
    lat = np.radians(latitude_deg)
    # eq. 1: into the north-aligned image plane (x0 east, y0 north)
    x0 = x * np.cos(A) + y * np.sin(A)
    y0 = y * np.cos(A) - x * np.sin(A)
    # the star's direction (east, north, up): light from the star through the lens to (x0, y0)
    s = np.column_stack([-x0, -y0, np.full_like(x0, focal_px)])
    # diurnal motion: the stars turn by −θ about the celestial pole (eq. 3, rigorously)
    pole = np.array([0.0, np.cos(lat), np.sin(lat)])
    s2 = s @ _rot3(pole, -np.radians(earth_rotation_deg)).T
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(s2[:, 2] > 0, s2[:, 2], np.nan)
        xp0 = -focal_px * s2[:, 0] / u
        yp0 = -focal_px * s2[:, 1] / u
    # eq. 2 inverted: from the north-aligned plane into the turned sensor
    xp = xp0 * np.cos(psi) - yp0 * np.sin(psi)
    yp = xp0 * np.sin(psi) + yp0 * np.cos(psi)
    if parity == -1:
        xp = -xp
    return np.column_stack([xp + c[0], yp + c[1]])


# ---------------------------------------------------------------------------------------------
# 3. the rigorous predictor through the plate solutions (beyond the paper)
# ---------------------------------------------------------------------------------------------

class PlateLike(Protocol):
    """What :func:`rigorous_predict` needs of a plate solution (``dzc.plate.PlateSolution``):
    the map between pixels (origin 0) and the apparent (refracted) ITRS directions at the
    frame's epoch — i.e. the camera's geometry."""

    def pixel_to_dir(self, xy) -> np.ndarray: ...  # (N, 2) px -> (N, 3) unit vectors

    def dir_to_pixel(self, dirs) -> np.ndarray: ...  # (N, 3) -> (N, 2) px


def earth_rotation_rad(t_from, t_to) -> float:
    """Earth rotation angle θ (rad) from epoch ``t_from`` to ``t_to``.

    The epochs are :class:`astropy.time.Time` (any scale) or plain numbers in seconds.  The
    interval is taken in SI seconds (TAI) and multiplied by the ERA rate
    (:data:`EARTH_ROTATION_RATE_RAD_PER_S`); no IERS table is needed.
    """
    try:
        from astropy.time import Time
    except ImportError:  # pragma: no cover
        Time = ()
    if isinstance(t_from, Time) or isinstance(t_to, Time):
        if not (isinstance(t_from, Time) and isinstance(t_to, Time)):
            raise SolveError("t_from and t_to must both be astropy Time or both seconds")
        dt_s = float((t_to.tai - t_from.tai).to_value("s"))
    else:
        dt_s = float(t_to) - float(t_from)
    return dt_s * EARTH_ROTATION_RATE_RAD_PER_S


def _unit(v, name: str) -> np.ndarray:
    a = np.asarray(v, float).reshape(-1)
    n = np.linalg.norm(a) if a.size == 3 else 0.0
    if not np.isfinite(n) or n == 0:
        raise SolveError(f"{name} must be a non-zero 3-vector, got {v!r}")
    return a / n


def rotation_about(axis, angle_rad: float) -> np.ndarray:
    """3×3 right-handed rotation by ``angle_rad`` about ``axis`` (normalised here)."""
    return _rot3(_unit(axis, "rotation axis"), angle_rad)


def refraction_constant_arcsec(pressure_hpa: float = 1013.25, temperature_c: float = 10.0) -> float:
    """Refraction constant R0 (arcsec) of ``R = R0·tan z`` near the zenith:
    ``R0 = 16.27″ · P / (273.15 + T)`` (Saastamoinen/Bennett form; 58.2″ at 1013 hPa, 10 °C)."""
    return 16.27 * float(pressure_hpa) / (273.15 + float(temperature_c))


def _refract(dirs: np.ndarray, zenith: np.ndarray, r0_rad: float, sign: float) -> np.ndarray:
    """Move directions towards (sign=+1, refract) or away from (sign=−1, unrefract) the zenith
    by ``r0·tan z`` (first order; near the zenith the error is < 1e-4 of the effect)."""
    if r0_rad == 0.0:
        return dirs
    cz = dirs @ zenith
    perp = dirs - cz[:, None] * zenith            # the component away from the zenith
    sz = np.linalg.norm(perp, axis=1)
    z = np.arctan2(sz, cz)
    z_new = z - sign * r0_rad * np.tan(z)
    with np.errstate(invalid="ignore", divide="ignore"):
        e = np.where(sz[:, None] > 0, perp / sz[:, None], 0.0)
    return np.cos(z_new)[:, None] * zenith + np.sin(z_new)[:, None] * e


def axis_from_plates(plate_a: PlateLike, plate_b: PlateLike, size, up_hint=None,
                     min_angle_deg: float = 5.0):
    """The instrument's rotation axis (ITRS unit vector) and the turn from frame A to frame B,
    from the two frames' plate solutions.

    The instrument is fixed in ITRS, so the two pixel → direction maps differ by a rotation about
    the instrument axis: ``pixel_to_dir_B = R · pixel_to_dir_A``; R is found on a grid of pixels
    (Wahba's problem, :meth:`scipy.spatial.transform.Rotation.align_vectors`).

    Returns ``(axis_itrs (3,), turn_deg)`` with the axis pointing up (``up_hint``, default the
    mean viewing direction) and ``turn_deg`` the clockwise-from-above turn (the encoder's sense:
    ``R`` = rotation by −turn about the axis).

    Raises SolveError when the turn is below ``min_angle_deg`` (the axis is then undetermined).
    """
    from scipy.spatial.transform import Rotation

    nx, ny = sensor_size_px(size)
    gx, gy = np.meshgrid(np.linspace(0, nx - 1, 9), np.linspace(0, ny - 1, 9))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    da = np.asarray(plate_a.pixel_to_dir(grid), float)
    db = np.asarray(plate_b.pixel_to_dir(grid), float)
    rot, _ = Rotation.align_vectors(db, da)
    rv = rot.as_rotvec()
    ang = float(np.linalg.norm(rv))
    if np.degrees(ang) < min_angle_deg:
        raise SolveError(f"the two plates differ by a turn of only {np.degrees(ang):.2f} deg: "
                         "the rotation axis cannot be determined from them")
    axis = rv / ang
    up = np.mean(da, axis=0) if up_hint is None else np.asarray(up_hint, float)
    if axis @ up < 0:
        axis, ang = -axis, -ang
    return axis, float(-np.degrees(ang))


def rigorous_predict(neighbor_plate: PlateLike, neighbor_xy, rotation_from_deg: float,
                     rotation_to_deg: float, t_from, t_to, axis_dir_itrs, *,
                     refraction_arcsec: float = 0.0, zenith_itrs=None,
                     dirs_from=None) -> np.ndarray:
    """Predict where the stars seen at ``neighbor_xy`` in a neighbour frame appear in the target
    frame, through the full projection (no 4-parameter approximation, no common stars needed).

    The target's own plate is unknown, but the instrument is fixed in ITRS and only turned about
    its axis, so its pixel → direction map is the neighbour's composed with the instrument turn:
    ``pixel_to_dir_to = R_axis(−Δrot) · pixel_to_dir_from`` with ``Δrot = rotation_to −
    rotation_from`` (encoder, clockwise from above).  The Earth's rotation enters only through
    the stars: their (unrefracted) ITRS directions turn by −θ about the ITRS z axis.

    Parameters
    ----------
    neighbor_plate : pixel ⇄ apparent ITRS direction map of the neighbour frame.
    neighbor_xy : (N, 2) px, the stars in the neighbour frame (ignored if ``dirs_from`` given).
    rotation_from_deg, rotation_to_deg : encoder readings (ROTATANG) of the two frames, deg.
    t_from, t_to : mid-exposure epochs (astropy Time, or seconds).
    axis_dir_itrs : (3,) the instrument's rotation axis in ITRS (e.g. from :func:`axis_from_plates`;
        the approximate zenith costs ~ 0.8·F·δ px at 45° for an axis error δ rad).
    refraction_arcsec : R0 of ``R = R0 tan z`` (:func:`refraction_constant_arcsec`); 0 ignores
        the change of refraction as the stars move (≲ 0.1 px for a 3° field).
    zenith_itrs : (3,) the plumb line for the refraction (default ``axis_dir_itrs``).
    dirs_from : (N, 3) optional apparent ITRS directions at ``t_from`` instead of the plate's.

    Returns (N, 2) predicted pixel positions (origin 0) in the target frame.
    """
    if dirs_from is None:
        d = np.asarray(neighbor_plate.pixel_to_dir(_as_xy(neighbor_xy, "neighbor_xy")), float)
    else:
        d = np.asarray(dirs_from, float).reshape(-1, 3)
    axis = _unit(axis_dir_itrs, "axis_dir_itrs")
    zen = axis if zenith_itrs is None else _unit(zenith_itrs, "zenith_itrs")
    r0 = np.radians(float(refraction_arcsec) / 3600.0)
    theta = earth_rotation_rad(t_from, t_to)
    d_true = _refract(d, zen, r0, -1.0)
    d_true = d_true @ rotation_about([0.0, 0.0, 1.0], -theta).T      # diurnal motion in ITRS
    d_to = _refract(d_true, zen, r0, +1.0)
    drot = np.radians(float(rotation_to_deg) - float(rotation_from_deg))
    # pixel_to_dir_to = R_axis(−Δrot)·pixel_to_dir_from, hence
    # dir_to_pixel_to(d) = dir_to_pixel_from(R_axis(−Δrot)⁻¹ d) = dir_to_pixel_from(R_axis(+Δrot) d)
    d_cam = d_to @ rotation_about(axis, drot).T
    return np.asarray(neighbor_plate.dir_to_pixel(d_cam), float).reshape(-1, 2)
