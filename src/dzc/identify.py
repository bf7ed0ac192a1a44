"""Local star identification (paper 000): image stars ⇄ reference (catalogue) stars.

Works on generic unit vectors, so the same code serves ICRS (``dzc platesolve``) and apparent
ITRS directions (the zenith solution).  The reference stars are the catalogue window of paper
000 eq. 16 around the approximate direction of the frame centre; the true centre may be off by
up to ``max_offset_rad`` (eq. 15's bounds, about the field size).

Method (see docs/identify.md):

1. Reference stars are projected gnomonically about ``center_dir``; the image stars are scaled
   by the approximate plate scale about ``center_px``, so both live in radians on a plane and
   differ by a rotation, a possible mirror, a shift of up to ``max_offset_rad`` and a scale
   error of a few per cent.
2. *Invariant triangles*: triangles of each bright star with pairs of its nearest bright
   neighbours (image: the brightest ~24 detections; reference: a magnitude-limited set with
   about twice the image's star density).  A triangle's code is its side ratios
   (b/c, a/c) — invariant under rotation, mirroring and scale — plus log c, which the known
   scale pins to ±``scale_tolerance``.  Codes are matched with a k-d tree.
3. Each matched triangle pair gives a similarity (rotation, mirror from the orientation of the
   vertices, shift); consistent hypotheses are counted (clustering in transform space), the
   densest are verified by how many bright stars they superpose.
4. The best hypothesis is refined by iterative nearest-neighbour matching of all stars with a
   growing model (similarity → affine → affine + cubic radial-like terms) and a shrinking match
   radius.
5. The result is accepted only when the false-match probability is negligible: with ``n``
   matches among ``N`` image stars, reference density ρ in the field and final match radius r,
   a random placement matches a star with probability p = 1 − exp(−ρπr²); the false-match
   probability is ``H · P(Binomial(N, p) ≥ n)`` with ``H`` the number of hypotheses tried.

Pixel convention: origin 0 at the centre of the first pixel, x = column, y = row
(docs/architecture.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.spatial import ConvexHull, cKDTree
from scipy.special import betainc

from .errors import SolveError
from .geometry import ARCSEC_PER_RAD, angle_between_rad, gnomonic, gnomonic_inverse
from .plate import LinearOrientation
from ._aot import kernels as _kernels

# the compiled loops (dzc._identify_kernels): ahead-of-time compiled when built, else numba's JIT
_match_ref_triangles = _kernels("dzc._identify_kernels", ("_match_ref_triangles",))["_match_ref_triangles"]

#: how far the true plate scale may be from the header's (FOCALLEN, XPIXSZ) for the local identification
SCALE_TOLERANCE = 0.06
#: a match is refused when a random position would find a reference star within the final match
#: radius with more than this probability (the pairs would not be unambiguous)
MAX_RANDOM_MATCH_PROBABILITY = 0.1

#: image-star / reference-star set sizes tried in turn: (bright image stars, reference density factor)
ATTEMPTS = ((24, 2.0), (48, 2.5))


# --------------------------------------------------------------------------- rough transform

def _basis(u: np.ndarray, stage: str) -> np.ndarray:
    """Design matrix of the rough model for scaled pixel offsets ``u`` (N, 2, radians)."""
    n = len(u)
    cols = [u[:, 0], u[:, 1], np.ones(n)]
    if stage == "cubic":
        r2 = u[:, 0] ** 2 + u[:, 1] ** 2
        cols += [u[:, 0] * r2, u[:, 1] * r2]
    return np.column_stack(cols)


@dataclass
class RoughTransform(LinearOrientation):
    """The identification's pixel → direction model (accurate to the match radius).

    (ξ, η) about ``tangent`` = ``coef`` · [uₓ, u_y, 1, uₓ r², u_y r²] with
    u = (xy − center_px) · scale_rad_per_px (radians).  Orientation conventions as in
    :mod:`dzc.plate` (rotation = position angle of the image +y axis, parity +1 = not mirrored).
    """

    tangent: np.ndarray
    center_px: np.ndarray
    scale_rad_per_px: float
    coef: np.ndarray  # (2, 5)
    stage: str = "similarity"

    def _u(self, xy):
        xy = np.atleast_2d(np.asarray(xy, dtype=float))
        return (xy - self.center_px[None, :]) * self.scale_rad_per_px

    def pixel_to_standard(self, xy) -> np.ndarray:
        return _basis(self._u(xy), "cubic") @ self.coef.T

    def pixel_to_dir(self, xy) -> np.ndarray:
        return gnomonic_inverse(self.pixel_to_standard(xy), self.tangent)

    @property
    def linear_matrix(self) -> np.ndarray:
        """∂(ξ, η)/∂(x, y) at ``center_px`` (radians per pixel)."""
        return self.coef[:, :2] * self.scale_rad_per_px

    @property
    def center_dir(self) -> np.ndarray:
        return self.pixel_to_dir(self.center_px[None, :])[0]


class MatchFigures:
    """``n_matched`` and ``false_match_probability`` of a result with ``img_idx`` and
    ``log10_false_match_probability`` (the local and the blind identification)."""

    @property
    def n_matched(self) -> int:
        return int(len(self.img_idx))

    @property
    def false_match_probability(self) -> float:
        return float(10.0 ** min(self.log10_false_match_probability, 0.0))


@dataclass
class Identification(MatchFigures):
    """Result of :func:`identify`.

    ``img_idx[k]`` ⇄ ``ref_idx[k]`` are the matched pairs (indices into the caller's arrays).
    ``ok`` is True only when the match is accepted; otherwise ``reason`` says why (one line).
    ``log10_false_match_probability`` (and ``false_match_probability``) is the probability that
    a random configuration gives a match this good; ``score`` = matches / min(image stars,
    reference stars in the field).  ``match_radius_arcsec`` is the final match radius,
    ``rms_arcsec`` the per-coordinate RMS of the rough model's residuals.
    """

    ok: bool
    reason: str
    img_idx: np.ndarray
    ref_idx: np.ndarray
    log10_false_match_probability: float = 0.0
    score: float = 0.0
    transform: RoughTransform | None = None
    match_radius_arcsec: float = float("nan")
    rms_arcsec: float = float("nan")
    n_image: int = 0
    n_reference_in_field: int = 0
    n_hypotheses: int = 0
    random_match_probability: float = float("nan")
    attempts: list = field(default_factory=list)

    def summary(self) -> dict:
        """JSON-ready summary (the ``identification`` block of result.json)."""
        return {
            "ok": self.ok,
            "reason": self.reason,
            "matches": self.n_matched,
            "false_match_probability": self.false_match_probability,
            "log10_false_match_probability": self.log10_false_match_probability,
            "score": self.score,
            "match_radius_arcsec": self.match_radius_arcsec,
            "rms_arcsec": self.rms_arcsec,
            "image_stars": self.n_image,
            "reference_stars_in_field": self.n_reference_in_field,
            "random_match_probability": self.random_match_probability,
        }


# --------------------------------------------------------------------------- triangles

def _triangles(pts: np.ndarray, k: int):
    """Triangles of each point with pairs of its ``k`` nearest neighbours.

    Returns vertex indices (T, 3) ordered so that vertex j is opposite the j-th shortest side,
    the sorted side lengths (T, 3) and the orientation sign (T,) of the ordered vertices.
    """
    n = len(pts)
    k = min(k, n - 1)
    if k < 2:
        return np.zeros((0, 3), int), np.zeros((0, 3)), np.zeros(0)
    _, nb = cKDTree(pts).query(pts, k + 1)
    nb = nb[:, 1:]
    ia, ib = np.triu_indices(k, 1)
    tri = np.column_stack([np.repeat(np.arange(n), len(ia)), nb[:, ia].ravel(), nb[:, ib].ravel()])
    tri.sort(axis=1)
    key = (tri[:, 0] * n + tri[:, 1]) * n + tri[:, 2]
    _, first = np.unique(key, return_index=True)
    tri = tri[first]
    p = pts[tri]  # (T, 3, 2)
    opp = np.stack([
        np.hypot(*(p[:, 1] - p[:, 2]).T),
        np.hypot(*(p[:, 0] - p[:, 2]).T),
        np.hypot(*(p[:, 0] - p[:, 1]).T),
    ], axis=1)
    order = np.argsort(opp, axis=1)
    tri = np.take_along_axis(tri, order, axis=1)
    sides = np.take_along_axis(opp, order, axis=1)
    p = pts[tri]
    v1, v2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    orient = np.sign(v1[:, 0] * v2[:, 1] - v1[:, 1] * v2[:, 0])
    good = (sides[:, 0] > 0.02 * sides[:, 2]) & (orient != 0)
    return tri[good], sides[good], orient[good]


def similarity_from_points(z: np.ndarray, w: np.ndarray):
    """Least-squares complex similarity w ≈ a z + b for point sets (H, K) (vectorised)."""
    zm = z.mean(axis=1, keepdims=True)
    wm = w.mean(axis=1, keepdims=True)
    dz, dw = z - zm, w - wm
    a = np.sum(dw * np.conj(dz), axis=1) / np.sum(np.abs(dz) ** 2, axis=1)
    b = wm[:, 0] - a * zm[:, 0]
    return a, b


# --------------------------------------------------------------------------- model fitting

def _similarity_coef(a, b, flip: int) -> np.ndarray:
    """Coefficients (2, 5) of the similarity ξ + iη = a (uₓ + i·flip·u_y) + b."""
    coef = np.zeros((2, 5))
    coef[0, :3] = [a.real, -a.imag * flip, b.real]
    coef[1, :3] = [a.imag, a.real * flip, b.imag]
    return coef


def _fit_stage(u: np.ndarray, zeta: np.ndarray, stage: str, flip: int) -> np.ndarray:
    """Coefficients (2, 5) of the rough model of ``stage`` fitted to pairs u → ζ."""
    if stage == "similarity":
        z = u[:, 0] + 1j * flip * u[:, 1]
        w = zeta[:, 0] + 1j * zeta[:, 1]
        a, b = similarity_from_points(z[None, :], w[None, :])
        return _similarity_coef(a[0], b[0], flip)
    coef = np.zeros((2, 5))
    X = _basis(u, stage)
    sol, *_ = np.linalg.lstsq(X, zeta, rcond=None)
    coef[:, : X.shape[1]] = sol.T
    return coef


def log10_binom_sf(n: int, N: int, p: float) -> float:
    """log10 P(Binomial(N, p) ≥ n), robust far in the tail."""
    if n <= 0:
        return 0.0
    if n > N or p <= 0.0:
        return -np.inf if p <= 0.0 or n > N else 0.0
    if p >= 1.0:
        return 0.0
    # P(X ≥ n) = I_p(n, N − n + 1); fall back to the leading term when it underflows
    val = betainc(n, N - n + 1, p)
    if val > 1e-300:
        return float(math.log10(val))
    logterm = (math.lgamma(N + 1) - math.lgamma(n + 1) - math.lgamma(N - n + 1)
               + n * math.log(p) + (N - n) * math.log1p(-p))
    return float(logterm / math.log(10.0))


# --------------------------------------------------------------------------- input checks

def _check_rows(rows, values, width: int, who: str, rows_name: str, count_name: str, values_name: str):
    """``(rows, values)`` as float arrays, or a one-line :class:`SolveError` naming ``who``:
    ``rows`` of shape (n, ``width``), all finite, and one of ``values`` per row."""
    arr = np.asarray(rows, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != width:
        raise SolveError(f"{who}: {rows_name} must have shape ({count_name}, {width}), got {arr.shape}")
    vals = np.asarray(values, dtype=float).reshape(-1)
    if vals.shape != (len(arr),):
        raise SolveError(f"{who}: {values_name} must have shape ({len(arr)},), got {vals.shape}")
    if not np.all(np.isfinite(arr)):
        raise SolveError(f"{who}: {rows_name} contain NaN/inf")
    return arr, vals


def check_image_stars(xy_px, flux, who: str, flux_name: str = "flux"):
    """``(xy, flux)`` as float arrays, or a one-line :class:`SolveError` naming ``who``: positions
    of shape (N, 2), all finite; one flux per star (the local and the blind identification)."""
    return _check_rows(xy_px, flux, 2, who, "image star positions", "N", flux_name)


def check_scale_and_center(scale_rad_per_px, center_px, who: str) -> np.ndarray:
    """``center_px`` as a float array (x, y), or a one-line :class:`SolveError` naming ``who``
    when it or the plate scale ``scale_rad_per_px`` (must be > 0) is not usable."""
    if not (np.isfinite(scale_rad_per_px) and scale_rad_per_px > 0):
        raise SolveError(f"{who}: scale_rad_per_px must be > 0, got {scale_rad_per_px}")
    cp = np.asarray(center_px, dtype=float).reshape(-1)
    if cp.shape != (2,) or not np.all(np.isfinite(cp)):
        raise SolveError(f"{who}: center_px must be (x, y), got {cp.tolist()}")
    return cp


def _check(xy_px, flux, ref_dirs, ref_mag, center_dir, scale_rad_per_px, center_px, max_offset_rad):
    """:func:`identify`'s inputs checked and normalised: ``(xy, flux, unit reference directions,
    magnitudes, unit center_dir, center_px)``; NaN fluxes rank last, NaN magnitudes faintest."""
    xy, flux = check_image_stars(xy_px, flux, "identify", "weights_or_flux")
    ref, mag = _check_rows(ref_dirs, ref_mag, 3, "identify", "reference directions", "M", "ref_mag")
    c = np.asarray(center_dir, dtype=float).reshape(-1)
    if c.shape != (3,) or not np.all(np.isfinite(c)) or np.linalg.norm(c) == 0:
        raise SolveError(f"identify: center_dir must be a direction (3,), got {c.tolist()}")
    cp = check_scale_and_center(scale_rad_per_px, center_px, "identify")
    if not (np.isfinite(max_offset_rad) and max_offset_rad >= 0):
        raise SolveError(f"identify: max_offset_rad must be ≥ 0, got {max_offset_rad}")
    flux = np.where(np.isfinite(flux), flux, -np.inf)
    mag = np.where(np.isfinite(mag), mag, np.inf)
    return xy, flux, ref / np.linalg.norm(ref, axis=1, keepdims=True), mag, c / np.linalg.norm(c), cp


# --------------------------------------------------------------------------- main entry

class _Field(NamedTuple):
    """The image box (pixel corners ``lo``, ``hi``), the angle from center_px to its farthest
    corner ``radius_rad`` and its area ``area_rad2``, at the approximate scale."""

    lo: np.ndarray
    hi: np.ndarray
    radius_rad: float
    area_rad2: float


def _field_of(xy: np.ndarray, shape, cpx: np.ndarray, scale_rad_per_px: float) -> _Field:
    """The field of the image ``shape`` = (ny, nx), or of the stars' bounding box (None)."""
    if shape is not None:
        ny, nx = int(shape[0]), int(shape[1])
        lo, hi = np.array([-0.5, -0.5]), np.array([nx - 0.5, ny - 0.5])
    else:
        lo, hi = xy.min(axis=0), xy.max(axis=0)
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [lo[0], hi[1]], [hi[0], hi[1]]])
    r_img = float(np.max(np.hypot(*(corners - cpx).T))) * scale_rad_per_px  # rad, centre → farthest corner
    area_img = float(np.prod(np.maximum(hi - lo, 1.0))) * scale_rad_per_px**2
    return _Field(lo, hi, r_img, area_img)


@dataclass
class _Problem:
    """What all attempts and hypotheses of one :func:`identify` call share: the image stars
    (``u_all``: offsets from ``center_px`` scaled to radians; ``order_img``: brightest first),
    the field, the references (``ref`` all, ``sel`` those that can fall in the field, brightest
    first, ``zeta_sel`` their standard coordinates about ``center_dir``, ``area_ref`` the area
    they cover) and the settings."""

    u_all: np.ndarray
    order_img: np.ndarray
    center_px: np.ndarray
    scale: float
    field: _Field
    ref: np.ndarray
    sel: np.ndarray
    zeta_sel: np.ndarray
    area_ref: float
    center_dir: np.ndarray
    max_offset_rad: float
    scale_tolerance: float
    min_match_radius_px: float
    allow_radial: bool


def _reference_plane(ref: np.ndarray, mag: np.ndarray, sel: np.ndarray, c0: np.ndarray, area_img: float):
    """The selected references brightest first, their standard coordinates about ``c0`` and
    the area they cover (at least the image's)."""
    sel = sel[np.argsort(mag[sel], kind="stable")]
    zeta_sel, _ = gnomonic(ref[sel], c0)
    try:
        # the hull of the brightest 2000 (spread like all of them) is as good and much cheaper
        area_ref = float(ConvexHull(zeta_sel[:2000]).volume) if len(sel) >= 3 else 0.0
    except Exception:  # degenerate (collinear) reference set
        area_ref = 0.0
    return sel, zeta_sel, max(area_ref, area_img)


def identify(
    xy_px,
    weights_or_flux,
    ref_dirs,
    ref_mag,
    *,
    center_dir,
    scale_rad_per_px: float,
    center_px,
    max_offset_rad: float,
    shape=None,
    scale_tolerance: float = SCALE_TOLERANCE,
    min_matches: int = 8,
    max_log10_fmp: float = -9.0,
    allow_radial: bool = True,
    min_match_radius_px: float = 2.0,
) -> Identification:
    """Identify image stars with reference stars (see the module docstring).

    ``xy_px`` (N, 2): image star positions (origin 0); ``weights_or_flux`` (N,): larger =
    brighter (used for ranking only); ``ref_dirs`` (M, 3): reference unit vectors in the same
    frame as ``center_dir``; ``ref_mag`` (M,): their magnitudes (NaN = unknown, ranked last).
    ``center_dir``: approximate direction of the pixel ``center_px``; ``scale_rad_per_px``:
    approximate plate scale (±``scale_tolerance``); ``max_offset_rad``: how far the true
    direction of ``center_px`` may be from ``center_dir``.  ``shape`` = (ny, nx) of the image
    (default: the stars' bounding box) sets the field's area.  Acceptance needs
    ``min_matches`` pairs and log10(false-match probability) ≤ ``max_log10_fmp``.

    Never raises for hard-to-identify data (returns ``ok=False`` and the reason); raises
    :class:`~dzc.errors.SolveError` for malformed input.
    """
    xy, flux, ref, mag, c0, cpx = _check(xy_px, weights_or_flux, ref_dirs, ref_mag, center_dir,
                                         scale_rad_per_px, center_px, max_offset_rad)
    N = len(xy)
    if N < 4:
        return _failure(f"only {N} image stars (need ≥ 4)", N)
    fld = _field_of(xy, shape, cpx, scale_rad_per_px)
    if fld.area_rad2 <= 0:
        return _failure("image stars span no area", N)
    # reference stars that can fall in the field
    r_sel = min(max_offset_rad + fld.radius_rad * (1 + scale_tolerance) * 1.05, math.radians(80.0))
    sel = np.flatnonzero(ref @ c0 >= math.cos(r_sel))
    if len(sel) < 4:
        return _failure(f"only {len(sel)} reference stars within "
                        f"{math.degrees(max_offset_rad + fld.radius_rad):.2f}° of the approximate centre", N)
    sel, zeta_sel, area_ref = _reference_plane(ref, mag, sel, c0, fld.area_rad2)
    problem = _Problem(u_all=(xy - cpx[None, :]) * scale_rad_per_px, order_img=np.argsort(-flux, kind="stable"),
                       center_px=cpx, scale=scale_rad_per_px, field=fld, ref=ref, sel=sel, zeta_sel=zeta_sel,
                       area_ref=area_ref, center_dir=c0, max_offset_rad=max_offset_rad,
                       scale_tolerance=scale_tolerance, min_match_radius_px=min_match_radius_px,
                       allow_radial=allow_radial)
    return _search(problem, min_matches, max_log10_fmp)


def _failure(reason: str, n_image: int, **kw) -> Identification:
    """A refused identification without matches."""
    empty = np.zeros(0, dtype=int)
    return Identification(False, reason, empty, empty, n_image=n_image, **kw)


def _search(problem: _Problem, min_matches: int, max_log10_fmp: float) -> Identification:
    """The attempts of :data:`ATTEMPTS` in turn, each one's hypotheses refined best first: the
    first acceptable identification, else the one with the most matches (or the reason)."""
    N = len(problem.u_all)
    best_fail = None
    attempts = []
    n_hyp_total = 0
    for n_bright, density in ATTEMPTS:
        n_i = min(N, n_bright)
        if attempts and n_i == attempts[-1][0]:
            continue
        n_r = int(min(len(problem.sel), math.ceil(density * n_i * problem.area_ref / problem.field.area_rad2)))
        attempts.append((n_i, n_r))
        res = _attempt(problem, n_i, n_r, density)
        if res is None:
            best_fail = best_fail or "no consistent triangle match between image and reference stars"
            continue
        hyps, n_hyp = res
        n_hyp_total += n_hyp
        for hyp in hyps:
            out = _refine(problem, hyp, n_hyp_total)
            if out is None:
                continue
            out.n_image = N
            out.attempts = list(attempts)
            why = _rejection(out, min_matches, max_log10_fmp)
            if why is None:
                out.ok, out.reason = True, "ok"
                return out
            if best_fail is None or not isinstance(best_fail, Identification) or out.n_matched > best_fail.n_matched:
                out.reason = why
                best_fail = out
    if isinstance(best_fail, Identification):
        best_fail.ok = False
        best_fail.attempts = attempts
        return best_fail
    return _failure(best_fail or "no consistent triangle match", N, attempts=attempts, n_hypotheses=n_hyp_total)


def _rejection(out: Identification, min_matches: int, max_log10_fmp: float) -> str | None:
    """Why the refined hypothesis ``out`` is not accepted (None: it is)."""
    ambiguous = out.random_match_probability > MAX_RANDOM_MATCH_PROBABILITY
    if out.n_matched >= min_matches and out.log10_false_match_probability <= max_log10_fmp and not ambiguous:
        return None
    if out.n_matched < min_matches:
        return f"best match has {out.n_matched} stars (need {min_matches})"
    if out.log10_false_match_probability > max_log10_fmp:
        return (f"false-match probability 10^{out.log10_false_match_probability:.1f} too high "
                f"(need ≤ 10^{max_log10_fmp:g}) with {out.n_matched} matches")
    return (f"ambiguous: match radius {out.match_radius_arcsec:.1f}\" is too large for the "
            f"reference density (a random star matches with probability {out.random_match_probability:.2f})")


# --------------------------------------------------------------------------- hypotheses

class _Hypothesis(NamedTuple):
    """A similarity ξ + iη = a (uₓ + i·flip·u_y) + b found by triangle matching, and the radius
    ``r_verify`` (rad) within which it superposed the bright stars."""

    a: complex
    b: complex
    flip: int
    r_verify: float


def _code_cells(icode: np.ndarray, code_tol: float):
    """The image triangle codes bucketed for :func:`_match_ref_triangles`: the grid size G, the
    codes listed per cell (each code in its own cell and the 8 around it) and the cell starts."""
    G = int(math.ceil(1.0 / code_tol)) + 2
    g0 = (icode[:, 0] / code_tol).astype(np.int64)
    g1 = (icode[:, 1] / code_tol).astype(np.int64)
    d0, d1 = np.meshgrid([-1, 0, 1], [-1, 0, 1])
    c0_ = np.clip(g0[:, None] + d0.ravel()[None, :], 0, G - 1)
    c1_ = np.clip(g1[:, None] + d1.ravel()[None, :], 0, G - 1)
    cells = (c0_ * G + c1_).ravel()
    owner = np.repeat(np.arange(len(icode)), 9)
    cells, uniq = np.unique(cells * len(icode) + owner, return_index=True)  # drop clipped duplicates
    owner = owner[uniq]
    cells = cells // len(icode)
    order = np.argsort(cells, kind="stable")
    ent = owner[order].astype(np.int64)
    starts = np.searchsorted(cells[order], np.arange(G * G + 1)).astype(np.int64)
    return G, ent, starts


def _attempt(problem: _Problem, n_i: int, n_r: int, density: float, k_img=5, code_tol=0.012, max_verify=8):
    """Triangle matching of the ``n_i`` brightest image stars with the ``n_r`` brightest
    references, and hypothesis voting; returns (verified hypotheses, best first; the number
    of hypotheses), or None."""
    pi = problem.u_all[problem.order_img[:n_i]]
    pr = problem.zeta_sel[np.arange(n_r)]
    if len(pi) < 3 or len(pr) < 3:
        return None
    t_i, s_i, o_i = _triangles(pi, k_img)
    if len(t_i) == 0:
        return None
    k_ref = min(len(pr) - 1, int(math.ceil(density * k_img)) + 3)
    if k_ref < 2:
        return None
    _, nb = cKDTree(pr).query(pr, k_ref + 1)
    icode = np.column_stack([s_i[:, 0] / s_i[:, 2], s_i[:, 1] / s_i[:, 2], np.log(s_i[:, 2])])
    G, ent, starts = _code_cells(icode, code_tol)
    hits = _match_ref_triangles(pr, nb[:, 1:].astype(np.int64), np.ascontiguousarray(icode), ent,
                                starts, G, code_tol, math.log1p(problem.scale_tolerance))
    if len(hits) == 0:
        return None
    a, b, flip = _triangle_similarities(problem, pi, pr, t_i, s_i, o_i, hits, code_tol)
    if len(a) == 0:
        return None
    cand, dens = _densest(a, b, flip, problem.field.radius_rad, max_verify)
    hyps = _verified(problem, cand, dens, a, b, flip, n_i, n_r)
    return (hyps, len(a)) if hyps else None


def _triangle_similarities(problem: _Problem, pi, pr, t_i, s_i, o_i, hits, code_tol):
    """The similarity (a, b, flip) of every matched triangle pair ``hits``, kept when its scale,
    shift and fit residual are plausible."""
    qi = hits[:, 0]
    tri_r = hits[:, 1:4]
    o_r = hits[:, 4]
    flip = np.where(o_i[qi] == o_r, 1, -1)
    zi = pi[t_i[qi]]
    zr = pr[tri_r]
    z = zi[..., 0] + 1j * zi[..., 1] * flip[:, None]
    w = zr[..., 0] + 1j * zr[..., 1]
    a, b = similarity_from_points(z, w)
    resid = np.max(np.abs(w - (a[:, None] * z + b[:, None])), axis=1)
    r_img = problem.field.radius_rad
    good = ((np.abs(np.log(np.abs(a))) <= math.log1p(problem.scale_tolerance))
            & (np.abs(b) <= math.tan(min(problem.max_offset_rad + 0.05 * r_img, 1.4)) + 0.05 * r_img)
            & (resid <= 2 * code_tol * s_i[qi, 2]))
    return a[good], b[good], flip[good]


def _densest(a, b, flip, r_img: float, max_verify: int):
    """Up to ``max_verify`` hypotheses from the most voted-for cells of the transform space
    (same mirror, cells of 0.02 in a and 0.02 r_img in b), densest first, and every
    hypothesis' vote count."""
    ra, rb = 0.02, 0.02 * r_img
    # votes: hypotheses falling in the same cell of the transform space (cells of size ra, rb)
    q = np.floor(np.column_stack([a.real / ra, a.imag / ra, b.real / rb, b.imag / rb])).astype(np.int64)
    q -= q.min(axis=0)
    ext = q.max(axis=0) + 1
    key = ((((flip > 0).astype(np.int64) * ext[0] + q[:, 0]) * ext[1] + q[:, 1]) * ext[2] + q[:, 2]) * ext[3] + q[:, 3]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    dens = counts[inv]
    cand = []
    taken = set()
    for h in np.argsort(-dens, kind="stable"):
        if inv[h] in taken:
            continue
        taken.add(inv[h])
        cand.append(h)
        if len(cand) >= max_verify:
            break
    return cand, dens


def _verified(problem: _Problem, cand, dens, a, b, flip, n_i: int, n_r: int) -> list:
    """The candidate hypotheses that superpose ≥ 4 of the brighter stars (3 n_i image, 3 n_r
    reference) within 0.02 r_img, most coincidences (then votes) first."""
    n_v_img = min(len(problem.u_all), 3 * n_i)
    n_v_ref = min(len(problem.zeta_sel), 3 * n_r)
    vi = problem.u_all[problem.order_img[:n_v_img]]
    vtree = cKDTree(problem.zeta_sel[:n_v_ref])
    r_v = 0.02 * problem.field.radius_rad
    scored = []
    for h in cand:
        zz = vi[:, 0] + 1j * vi[:, 1] * flip[h]
        ww = a[h] * zz + b[h]
        dist, j = vtree.query(np.column_stack([ww.real, ww.imag]), distance_upper_bound=r_v)
        m = np.isfinite(dist)
        scored.append((len(np.unique(j[m])), dens[h], h))
    scored.sort(reverse=True)
    return [_Hypothesis(a=a[h], b=b[h], flip=int(flip[h]), r_verify=r_v) for nm, _, h in scored if nm >= 4]


# --------------------------------------------------------------------------- refinement

class _Fit(NamedTuple):
    """A model of the refinement: ``coef`` (2, 5) of ``stage``, the match radius ``r`` and the
    robust per-coordinate σ of the residuals (rad)."""

    coef: np.ndarray
    stage: str
    r: float
    sigma: float


def _nearest_pairs(tree, pred: np.ndarray, r: float):
    """One-to-one pairs of predicted image positions ``pred`` with the references of ``tree``
    within ``r``: image rows (ascending), their references (each reference with its nearest
    image star only), and how many image stars had a reference within ``r``."""
    dist, j = tree.query(pred, distance_upper_bound=r)
    m = np.flatnonzero(np.isfinite(dist))
    o = m[np.argsort(dist[m], kind="stable")]
    _, first = np.unique(j[o], return_index=True)
    ii = np.sort(o[first])
    return ii, j[ii], len(m)


def _fit_with_sigma(u, zeta, B, stage: str, flip: int):
    """The model of ``stage`` fitted to pairs u → ζ (``B`` the design rows of u), and the robust
    per-coordinate σ of its residuals: the median of a 2-D normal residual norm is 1.1774 σ."""
    coef = _fit_stage(u, zeta, stage, flip)
    rr = np.hypot(*(B @ coef.T - zeta).T)
    return coef, rr, float(np.median(rr)) / 1.1774


def _iterate_matching(problem: _Problem, B_all, tree, zeta, coef, r: float, r_verify: float, flip: int):
    """Nearest-neighbour matching alternated with fits of a growing model (similarity → affine →
    cubic as matches accrue) and a shrinking radius, until the pairs and the radius settle."""
    u_all = problem.u_all
    r_min = problem.min_match_radius_px * problem.scale
    prev = None
    for _ in range(15):
        ii, jj, n_within = _nearest_pairs(tree, B_all @ coef.T, r)
        if n_within < 3:
            return None
        n = len(ii)
        stage = "cubic" if (problem.allow_radial and n >= 30) else "affine" if n >= 8 else "similarity"
        coef, rr, sigma = _fit_with_sigma(u_all[ii], zeta[jj], B_all[ii], stage, flip)
        keep = rr <= max(4.0 * sigma, r_min)
        if np.count_nonzero(keep) >= 3 and not np.all(keep):
            coef, _, sigma = _fit_with_sigma(u_all[ii[keep]], zeta[jj[keep]], B_all[ii[keep]], stage, flip)
        key = (stage, tuple(ii), tuple(jj))
        r_new = min(r_verify, max(5.0 * sigma, r_min))
        if key == prev and abs(r_new - r) <= 1e-3 * r:
            break
        prev = key
        r = r_new
    return _Fit(coef, stage, r, sigma)


def _refine(problem: _Problem, hyp: _Hypothesis, n_hyp: int) -> Identification | None:
    """Iterative nearest-neighbour matching with a growing model, about the found centre.

    The candidates are the brightest ``max(8 N, 500)`` reference stars around the field (N image
    stars): fainter ones are hardly ever detected and would only add chance coincidences.
    """
    u_all, ref, sel, scale = problem.u_all, problem.ref, problem.sel, problem.scale
    r_img = problem.field.radius_rad
    r_min = problem.min_match_radius_px * scale
    coef = _similarity_coef(hyp.a, hyp.b, hyp.flip)
    # re-project the references about the direction of center_px (removes the projection's
    # distortion of a distant tangent point); express the start model in the new plane
    c1 = gnomonic_inverse(np.array([[hyp.b.real, hyp.b.imag]]), problem.center_dir)[0]
    span = float(np.max(np.abs(u_all))) * 1.5 + 1e-9
    grid = np.column_stack([g.ravel() for g in np.meshgrid(np.linspace(-1, 1, 5), np.linspace(-1, 1, 5))]) * span / 1.5
    fit = _Fit(coef, "affine", hyp.r_verify, float("nan"))
    c_prev = problem.center_dir
    B_all = _basis(u_all, "cubic")
    for _outer in range(4):
        r_near = min(math.atan(r_img * 1.15) + 2 * hyp.r_verify, math.radians(80.0))
        near = sel[ref[sel] @ c1 >= math.cos(r_near)]
        near = near[: max(8 * len(u_all), 500)]
        if len(near) < 3:
            return None
        zeta, _ = gnomonic(ref[near], c1)
        g_old = gnomonic(gnomonic_inverse(_basis(grid, "cubic") @ fit.coef.T, c_prev), c1)[0]
        coef = _fit_stage(grid, g_old, "cubic" if fit.stage == "cubic" else "affine", hyp.flip)
        tree = cKDTree(zeta)
        fit = _iterate_matching(problem, B_all, tree, zeta, coef, fit.r, hyp.r_verify, hyp.flip)
        if fit is None:
            return None
        # re-centre: project about the direction of center_px under the current model, so
        # that the image's own gnomonic geometry is matched (matters for wide fields)
        c_new = gnomonic_inverse(fit.coef[:, 2][None, :], c1)[0]
        shift = float(angle_between_rad(c_new, c1))
        # moving the tangent point by δ changes the projected geometry across the field by
        # about δ·r_img² (the cubic model absorbs the rest): stop when that is < 0.05 px
        if shift < 0.05 * r_min or shift * r_img**2 < 0.05 * scale:
            break
        c_prev, c1 = c1, c_new
    # final matching with the final radius and model
    ii, jj, _ = _nearest_pairs(tree, B_all @ fit.coef.T, fit.r)
    return _identification(problem, fit, c1, near, zeta, ii, jj, n_hyp)


def _identification(problem: _Problem, fit: _Fit, tangent, near, zeta, ii, jj, n_hyp: int) -> Identification:
    """The refined match with its figures: the references in the field (their approximate
    pixels, by the linear inverse, inside the image box), the chance p that a random position
    finds a reference within the match radius, and the false-match probability
    ``H · P(Binomial(N, p) ≥ n)``."""
    coef, r, scale, fld = fit.coef, fit.r, problem.scale, problem.field
    n = len(ii)
    A = coef[:, :2]
    uref = np.linalg.solve(A, (zeta - coef[:, 2]).T).T
    pref = uref / scale + problem.center_px
    inside = np.all((pref >= fld.lo) & (pref <= fld.hi), axis=1)
    n_ref_field = int(np.count_nonzero(inside))
    area_sky = fld.area_rad2 * abs(np.linalg.det(A))
    rho = n_ref_field / area_sky if area_sky > 0 else 0.0
    p = -math.expm1(-rho * math.pi * r * r)
    N = len(problem.u_all)
    log10_fmp = math.log10(max(n_hyp, 1)) + log10_binom_sf(n, N, p)
    tf = RoughTransform(tangent=tangent, center_px=problem.center_px.copy(), scale_rad_per_px=scale, coef=coef,
                        stage=fit.stage)
    return Identification(
        ok=False, reason="", img_idx=ii, ref_idx=near[jj], log10_false_match_probability=float(log10_fmp),
        score=float(n / max(1, min(N, n_ref_field))), transform=tf,
        match_radius_arcsec=float(r * ARCSEC_PER_RAD), rms_arcsec=float(fit.sigma * ARCSEC_PER_RAD),
        n_reference_in_field=n_ref_field, n_hypotheses=int(n_hyp), random_match_probability=float(p),
    )
