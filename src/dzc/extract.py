"""Star extraction and centroiding.

``extract(data)`` turns a frame (any numeric dtype, NaNs allowed) into a star list
(:data:`STAR_DTYPE`) sorted by flux, brightest first.  Nothing needs to be passed: the noise,
the FWHM, the gain (roughly) and the saturation level are estimated from the frame.

Pixel convention (docs/architecture.md): ``data[y, x]``, ``x`` = column, ``y`` = row, **origin 0
= centre of the first pixel**.  Fluxes and peaks are in ADU above the background.

Stages (details and measured figures in docs/extract.md):

1. **Background** (:func:`estimate_background`): sigma-clipped medians of 64 x 64 px cells from a
   subsample of their pixels, outlier cells (bright stars) replaced by their neighbours' median,
   bilinear interpolation between cell centres (gradients, cloud edges).  The pixel noise is the
   clipped rms per cell.
2. **Detection**: one pass over the rows; the matched filter is a (2r+1)^2 box sum of the
   background-subtracted frame (r from the FWHM; 87 % of the optimal Gaussian filter's SNR for
   FWHM 3 px), thresholded at ``threshold_sigma`` times its own noise; local maxima are candidates.
3. **Deblending**: two maxima closer than the larger one's extent are one star unless the
   detection statistic dips between them by more than the noise (and 10 %); kept close pairs are
   flagged :data:`FLAG_BLENDED` and share their pixels by nearest peak.
4. **Centroids**: weighted least-squares fit of a pixel-integrated circular Gaussian (x, y, flux,
   sigma) on a window of +-1.5 FWHM, weights ``1/(rms^2 + model/gain)`` (maximum likelihood for
   Poisson + read noise, hence the Cramer-Rao bound), saturated pixels excluded.  sigma_x, sigma_y
   come from the inverse Fisher matrix (inflated by sqrt(reduced chi^2) when > 1).  Fallbacks:
   iterated windowed Gaussian moments (SEP ``winpos``), or the centre of an all-saturated core.
5. **Shape**: a peak much sharper than the PSF (hot pixel, cosmic-ray track) is
   :data:`FLAG_SUSPECT`; such objects are dropped unless ``keep_suspect=True``.
6. **Stars hidden by artefacts**: around each suspect the artefact's pixels (sharper than the
   PSF) are masked and the neighbourhood is searched again; star-like fits found there are kept.
"""
from __future__ import annotations

import itertools
import logging
import math
from typing import NamedTuple

import numpy as np

from . import _kernels as K
from . import _scratch
from .errors import FrameError
from .geometry import FWHM_PER_SIGMA

log = logging.getLogger(__name__)

__all__ = [
    "STAR_DTYPE", "FLAG_SATURATED", "FLAG_EDGE", "FLAG_BLENDED", "FLAG_SUSPECT",
    "Background", "ExtractInfo", "estimate_background", "extract", "flag_names",
]

#: one detected star; pixel origin 0 (centre of the first pixel), x = column, y = row
STAR_DTYPE = np.dtype([
    ("x_px", "f8"),        # centroid column
    ("y_px", "f8"),        # centroid row
    ("sigma_x_px", "f4"),  # 1-sigma uncertainty of x_px
    ("sigma_y_px", "f4"),  # 1-sigma uncertainty of y_px
    ("flux", "f4"),        # background-subtracted flux of the fitted PSF (ADU)
    ("peak", "f4"),        # brightest pixel above the background (ADU)
    ("fwhm_px", "f4"),     # FWHM of the fitted Gaussian
    ("snr", "f4"),         # flux / sigma(flux)
    ("npix", "i4"),        # pixels of the window more than 3 rms above the background
    ("flags", "u2"),       # FLAG_* bits
])

#: a pixel of the star reached the saturation level (kept; centroid from the unsaturated wings)
FLAG_SATURATED = 1
#: the star is within its measuring window (about 1.5 FWHM) of the frame edge, or next to NaN / masked pixels
FLAG_EDGE = 2
#: the star has a close neighbour; the two were measured on split pixels
FLAG_BLENDED = 4
#: sharper than the PSF: hot pixel or cosmic-ray hit (dropped unless keep_suspect=True)
FLAG_SUSPECT = 8

_FLAG_NAMES = {FLAG_SATURATED: "saturated", FLAG_EDGE: "edge", FLAG_BLENDED: "blended",
               FLAG_SUSPECT: "suspect"}


_DEFAULT_FWHM_PX = 3.0
_DEFAULT_CELL_PX = 64


def flag_names(flags: int) -> str:
    """``'saturated|edge'`` style text of a flags value ('' for none)."""
    return "|".join(name for bit, name in _FLAG_NAMES.items() if int(flags) & bit)


class Background(NamedTuple):
    """Result of :func:`estimate_background` (unpacks as ``level, noise = ...``)."""

    #: background level per pixel (ADU), float32, shape of the frame
    level_adu: np.ndarray
    #: typical pixel noise (ADU): median of the cells' clipped rms
    noise_adu: float


class ExtractInfo(NamedTuple):
    """What :func:`extract` used for a frame (``return_info=True``)."""

    noise_adu: float          # median pixel rms of the background cells
    background_adu: float     # median background level
    fwhm_px: float            # PSF FWHM used (measured unless given)
    saturation_adu: float     # saturation level used (inf: none)
    gain_e_per_adu: float | None  # gain used for the photon-noise weights (None: background only)
    gain_estimated: bool      # True if the gain was estimated from the sky (sky / rms^2)
    box_px: int               # side of the detection box
    lines: tuple = ()         # masked straight lines (trails, hot columns): (x0, y0, dx, dy, half_width_px)
    n_candidates: int = 0     # detections after the line, defect and deblending steps (before ``measure_max``)
    n_unmeasured: int = 0     # of those, not measured because of ``measure_max`` (0 without it)


class RawGrid(NamedTuple):
    """The cells' statistics before the outlier cells are replaced (:func:`background_cells`)."""

    level: np.ndarray     # (ny, nx) float64, clipped medians (NaN: too few samples)
    rms: np.ndarray       # (ny, nx) float64
    nvalid: np.ndarray    # (ny, nx) int32, samples per cell
    cell: int             # cell size (px)
    step: int             # every step-th pixel sampled in x and y


class BackgroundCells(NamedTuple):
    """The background on its grid of cells (:func:`background_cells`), as the kernels use it."""

    level: np.ndarray     # (ny, nx) float64, smoothed
    rms: np.ndarray       # (ny, nx) float64, smoothed
    ycent: np.ndarray     # cell-centre rows
    xcent: np.ndarray     # cell-centre columns
    cell: int             # cell size (px)
    noise: float          # median rms
    sky: float            # median level
    raw: RawGrid | None = None   # the statistics before smoothing


class _Candidates(NamedTuple):
    """Detection maxima (parallel arrays)."""

    y: np.ndarray         # rows (int32)
    x: np.ndarray         # columns
    box_sum: np.ndarray   # box sums above the background (float32)
    z: np.ndarray         # their significance (sigma)

    def select(self, which) -> "_Candidates":
        """The candidates ``which`` (index or boolean array)."""
        return _Candidates(self.y[which], self.x[which], self.box_sum[which], self.z[which])


class _Detection(NamedTuple):
    """Result of the detection stage (:func:`_detect_stars`)."""

    arr: np.ndarray       # the frame to measure (hot columns and rows levelled)
    det_arr: np.ndarray   # the frame the detection ran on (NaNs replaced by the background)
    cand: _Candidates     # the maxima (those on trails and hot columns dropped)
    r: int                # half size of the detection box
    sigma: float          # PSF sigma (px): measured unless the FWHM was given
    sat: float            # saturation level (inf: none)
    lines: list           # straight lines found (:func:`_find_lines`)


# ----------------------------------------------------------------------------------------------
# input
# ----------------------------------------------------------------------------------------------
def prepare_frame(data, mask=None, path=None) -> np.ndarray:
    """A C-contiguous native-endian ``uint16`` or ``float32`` view/copy of the frame.

    Masked pixels (``mask`` True) become NaN (forcing a float32 copy).
    """
    arr = np.asarray(data)
    if arr.ndim != 2:
        raise FrameError(f"a frame must be a 2-D array, got shape {arr.shape}", path)
    if arr.dtype.kind not in "uifb":
        raise FrameError(f"a frame must be numeric, got dtype {arr.dtype}", path)
    if arr.shape[0] < 3 or arr.shape[1] < 3:
        raise FrameError(f"a frame must be at least 3 x 3 pixels, got {arr.shape[1]} x {arr.shape[0]}", path)
    if not arr.dtype.isnative:
        arr = arr.astype(arr.dtype.newbyteorder("="))
    if arr.dtype == np.uint16 or arr.dtype == np.float32:
        out = arr
    elif arr.dtype.kind in "ui" or arr.dtype.kind == "b":
        if arr.dtype.kind == "b":
            out = arr.astype(np.uint16)
        else:
            lo, hi = (int(arr.min()), int(arr.max())) if arr.size else (0, 0)
            out = arr.astype(np.uint16) if 0 <= lo and hi <= 65535 else arr.astype(np.float32)
    else:  # float64, float16
        out = arr.astype(np.float32)
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != arr.shape:
            raise FrameError(f"mask shape {m.shape} differs from the frame's {arr.shape}", path)
        m = m.astype(bool, copy=False)
        if m.any():
            out = out.astype(np.float32, copy=True) if out.dtype != np.float32 or out is arr else out
            if out is arr or np.shares_memory(out, arr):
                out = out.copy()
            out[m] = np.nan
    return np.ascontiguousarray(out)


def _cell_centres(n: int, cell: int) -> np.ndarray:
    """Centres of the cells of ``cell`` px along an axis of n px (the last cell may be partial)."""
    starts = np.arange(0, n, cell)
    ends = np.minimum(starts + cell, n)
    return 0.5 * (starts + ends - 1).astype(np.float64)


def _nanmedian_last(v: np.ndarray) -> np.ndarray:
    """``np.nanmedian(v, axis=-1)`` for a short last axis, bit for bit (the mean of the two middle
    values of the sorted non-NaN ones; NaN for none), without its slow masked-array path."""
    m = v.shape[-1]
    srt = np.sort(v, axis=-1)   # (NaN last)
    c = m - np.count_nonzero(np.isnan(v), axis=-1)
    h = c // 2
    lo = np.take_along_axis(srt, np.maximum(np.where(c % 2 == 1, h, h - 1), 0)[..., None], -1)[..., 0]
    hi = np.take_along_axis(srt, np.minimum(h, m - 1)[..., None], -1)[..., 0]
    med = (lo + hi) / 2.0
    med[c == 0] = np.nan
    return med


def _fill_and_smooth(grid: np.ndarray, stat_err=None) -> np.ndarray:
    """Fill NaN cells from the nearest valid cell; replace outlier cells by their neighbours' median.

    A cell is an outlier (a bright star, a hot column) when it differs from the median of its up
    to 8 neighbours by more than 3 x max(their robust spread, the cell's statistical error).  A
    plain 3 x 3 median filter would bend a gradient at the grid's border; this does not.
    """
    bad = ~np.isfinite(grid)
    if bad.all():
        return np.zeros_like(grid)
    if bad.any():
        from scipy import ndimage   # (rare: a cell without valid samples; the import is slow)

        idx = ndimage.distance_transform_edt(bad, return_distances=False, return_indices=True)
        grid = grid[tuple(idx)]
    if grid.size < 4:
        return grid
    pad = np.pad(grid, 1, constant_values=np.nan)
    win = np.lib.stride_tricks.sliding_window_view(pad, (3, 3)).reshape(grid.shape + (9,)).copy()
    win[..., 4] = np.nan
    med = _nanmedian_last(win)
    spread = 1.4826 * _nanmedian_last(np.abs(win - med[..., None]))
    err = np.zeros_like(grid) if stat_err is None else stat_err
    out = np.abs(grid - med) > 3.0 * np.maximum(spread, err) + 1e-12
    return np.where(out, med, grid)


def _grid_cell_px(shape, cell: int) -> tuple[int, int]:
    """The cell size :func:`background_cells` uses for a frame of ``shape`` and the sampling step
    (every step-th pixel in x and y: >= 256 samples per cell)."""
    cell = int(max(8, min(cell, max(shape))))
    return cell, 4 if cell >= 64 else 2 if cell >= 32 else 1


def sampled_pixels(n: int, cell: int, step: int, neighbour: bool = False) -> np.ndarray:
    """Along an axis of ``n`` px, which pixels :func:`background_cells` samples (boolean), with
    ``neighbour`` also the pixel after each sampled one (the noise is measured from the differences
    of horizontal neighbours)."""
    out = np.zeros(n, bool)
    off = step // 2
    for a in range(0, n, cell):
        b = min(n, a + cell)
        idx = np.arange(a + min(off, b - a - 1), b, step)
        out[idx] = True
        if neighbour:
            out[idx[idx + 1 < n] + 1] = True
    return out


def background_cells(arr: np.ndarray, cell: int = _DEFAULT_CELL_PX, *, before: RawGrid | None = None,
                     changed: np.ndarray | None = None) -> BackgroundCells:
    """The background of a prepared frame (:func:`prepare_frame`) on a grid of ``cell`` px cells:
    sigma-clipped levels and rms, outlier cells replaced (:func:`_fill_and_smooth`).

    ``before``, ``changed``: the statistics (``BackgroundCells.raw``) of this frame before some of
    its pixels changed, and the (ny, nx) cells whose samples may have (the pixels of
    :func:`sampled_pixels`): only those cells are measured again, with the result of measuring all
    (the solve's extraction after the defect map, issue 19)."""
    H, W = arr.shape
    cell, step = _grid_cell_px(arr.shape, cell)
    ny, nx = (H + cell - 1) // cell, (W + cell - 1) // cell
    if before is not None and changed is not None and (before.cell, before.step) == (cell, step) \
            and before.level.shape == (ny, nx) and np.shape(changed) == (ny, nx):
        level, rms, nvalid = before.level.copy(), before.rms.copy(), before.nvalid.copy()
        K.background_grid_update(arr, cell, step, np.ascontiguousarray(changed, dtype=np.bool_), level, rms, nvalid)
    else:
        level, rms, nvalid = K.background_grid(arr, cell, step)
    raw = RawGrid(level, rms, nvalid, cell, step)
    with np.errstate(invalid="ignore", divide="ignore"):
        err = 1.25 * rms / np.sqrt(np.maximum(nvalid, 1))  # error of a median
    err = np.where(np.isfinite(err), err, 0.0)
    level = _fill_and_smooth(level, err)
    rms = _fill_and_smooth(rms, 0.1 * np.where(np.isfinite(rms), rms, 0.0))
    finite = rms[np.isfinite(rms) & (rms > 0)]
    noise = float(np.median(finite)) if finite.size else 0.0
    if noise <= 0.0:
        # a frame without noise (e.g. synthetic, or constant): any positive value keeps the
        # thresholds meaningful; use the quantisation step of integer data
        noise = 1.0 if arr.dtype.kind in "ui" else max(1e-6, float(np.nanmax(np.abs(level))) * 1e-6)
    rms = np.where(np.isfinite(rms) & (rms > 0), rms, noise)
    return BackgroundCells(level=np.ascontiguousarray(level, dtype=np.float64),
                           rms=np.ascontiguousarray(rms, dtype=np.float64),
                           ycent=_cell_centres(H, cell), xcent=_cell_centres(W, cell), cell=cell,
                           noise=noise, sky=float(np.median(level)), raw=raw)


def estimate_background(data, *, mask=None, cell_px: int = _DEFAULT_CELL_PX) -> Background:
    """Background map and pixel noise of a frame.

    Sigma-clipped (3 sigma, iterated) medians of ``cell_px`` x ``cell_px`` cells, computed from
    a regular subsample of each cell (every 4th pixel in x and y for 64 px cells: 256 samples),
    NaN / masked pixels skipped; outlier cells replaced by the median of their neighbours; bilinear interpolation between the cell centres (linear extrapolation in the outer
    half cells).

    Returns :class:`Background` ``(level_adu, noise_adu)``: a float32 map with the frame's shape
    and the median of the cells' clipped rms (ADU).
    """
    arr = prepare_frame(data, mask)
    g = background_cells(arr, cell_px)
    level = K.background_map(arr.shape, g.level, g.ycent, g.xcent)
    return Background(level, g.noise)


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def _box_radius(fwhm_px: float) -> int:
    """Half size r of the (2r+1)^2 detection box: side ~ 1.2 FWHM (optimal square for a Gaussian)."""
    return max(1, int(round((1.2 * fwhm_px - 1.0) / 2.0)))


def _window_half(fwhm_px: float) -> int:
    """Half size of the measuring window: +-1.5 FWHM, 3 to 20 px."""
    return int(min(20, max(3, math.ceil(1.5 * fwhm_px))))


def _effective_gain(g: BackgroundCells, gain_e_per_adu) -> float:
    """Gain used for the photon-noise weights; estimated as sky / rms^2 when not given.

    The estimate assumes the sky level is photons (no bias pedestal, read noise small); it only
    shapes the weights of bright stars, the positions stay unbiased.  0 means "no photon term".
    """
    if gain_e_per_adu is not None:
        gain = float(gain_e_per_adu)
        if not (gain > 0 and math.isfinite(gain)):
            raise FrameError(f"gain_e_per_adu must be positive, got {gain_e_per_adu!r}")
        return gain
    if g.sky > 3.0 * g.noise and g.noise > 0:
        return float(np.clip(g.sky / g.noise**2, 0.01, 1000.0))
    return 0.0


def _kd_tree(pts):
    """``scipy.spatial.cKDTree(pts)`` (imported on first use: ``import dzc.extract`` stays light)."""
    from scipy.spatial import cKDTree

    return cKDTree(pts)


def _deblend(arr, g: BackgroundCells, r: int, ys, xs, S, sigma_px: float, thr_s: float, gain: float):
    """Merge maxima that are one star; group the close pairs that are kept.

    Returns (keep index array, group label per kept candidate (-1 = alone)).
    """
    n = ys.size
    if n < 2:
        return np.arange(n), np.full(n, -1)
    # extent of each candidate: where a Gaussian of its peak drops to the threshold
    ext = sigma_px * np.sqrt(2.0 * np.log(np.maximum(S / thr_s, 1.0)))
    radius = np.maximum(2.5 * sigma_px * FWHM_PER_SIGMA, 1.5 * ext + 1.0)
    pts = np.column_stack([ys, xs]).astype(float)
    tree = _kd_tree(pts)
    order = np.argsort(-S, kind="stable")
    rank = np.empty(n, int)
    rank[order] = np.arange(n)
    ia, ib = _ball_pairs(tree.query_ball_point(pts, radius))   # (a, b) with b within a's radius
    fainter = rank[ib] > rank[ia]    # pairs (brighter a, fainter b)
    if not fainter.any():
        return np.arange(n), np.full(n, -1)
    ia, ib = ia[fainter], ib[fainter]
    dips = K.saddle_dips(arr, g.level, g.ycent, g.xcent, r, ys[ia].astype(np.int64), xs[ia].astype(np.int64),
                         ys[ib].astype(np.int64), xs[ib].astype(np.int64))
    adjacent = np.maximum(np.abs(ys[ia] - ys[ib]), np.abs(xs[ia] - xs[ib])) <= 1
    dips = np.where(adjacent, S[ib], dips)
    rms = _cell_rms(g, ys[ib], xs[ib])
    n_box = (2 * r + 1) ** 2
    sig_s = np.sqrt(n_box * rms**2 + (np.maximum(dips, 0.0) / gain if gain > 0 else 0.0))
    separate = (S[ib] - dips) > np.maximum(3.0 * sig_s, 0.1 * S[ib])
    # a fainter candidate that does not stand out from a brighter one is merged into it
    alive = np.ones(n, bool)
    alive[ib[~separate]] = False
    # groups: close separate pairs among survivors (union-find, in the pairs' order: the roots
    # number the groups)
    parent = np.arange(n)

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    close = 2.5 * sigma_px * FWHM_PER_SIGMA
    dy, dx = (ys[ia] - ys[ib]).astype(np.float64), (xs[ia] - xs[ib]).astype(np.float64)
    # (a superset of the close pairs; math.hypot decides, as it always did)
    maybe = np.flatnonzero(separate & alive[ia] & alive[ib] & (dy * dy + dx * dx <= (close * (1.0 + 1e-9)) ** 2 + 1e-9))
    for a, b in zip(ia[maybe].tolist(), ib[maybe].tolist()):
        if math.hypot(ys[a] - ys[b], xs[a] - xs[b]) <= close:
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[rb] = ra
    keep = np.flatnonzero(alive)
    while True:   # every node's root (what find() returns)
        nxt = parent[parent]
        if np.array_equal(nxt, parent):
            break
        parent = nxt
    roots = parent[keep]
    uniq, counts = np.unique(roots, return_counts=True)
    label = np.full(n, -1)
    multi = uniq[counts > 1]
    label[multi] = np.arange(multi.size)
    return keep, label[roots]


def _ball_pairs(lists):
    """``(i, j)`` int64 arrays of the pairs of a ``query_ball_point`` answer (``j`` in ``lists[i]``),
    in its order."""
    counts = np.fromiter(map(len, lists), np.int64, len(lists))
    flat = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(counts.sum()))
    return np.repeat(np.arange(len(lists), dtype=np.int64), counts), flat


_NO_MASK = (np.zeros(0, np.int64), np.zeros(0, np.int64))


def _measure(arr, g: BackgroundCells, ys, xs, group, sat, gain, sigma_px, h, masks=None):
    """Run the measuring kernel with the group members contiguous; returns rows in input order.

    ``masks``: ``(mfirst, mlast, my, mx)``, per candidate the range of its artefact pixels in
    ``my``, ``mx`` (they count as background, with no weight); default none.
    """
    n = ys.size
    if n == 0:
        return np.zeros((0, K.N_COLUMNS))
    if masks is None:
        mfirst = mlast = np.zeros(n, np.int64)
        my, mx = _NO_MASK
    else:
        mfirst, mlast, my, mx = masks
    # order: singles first, then each group's members together
    order = np.lexsort((np.arange(n), group))
    gs = group[order]
    gfirst = np.arange(n)
    glast = np.arange(n) + 1
    multi = gs >= 0
    if multi.any():
        _, first, counts = np.unique(gs[multi], return_index=True, return_counts=True)
        base = np.flatnonzero(multi)[0]
        for f, c in zip(first, counts):
            gfirst[base + f: base + f + c] = base + f
            glast[base + f: base + f + c] = base + f + c
    res = K.measure(arr, g.level, g.ycent, g.xcent, g.rms, g.cell,
                    ys[order].astype(np.int64), xs[order].astype(np.int64),
                    gfirst.astype(np.int64), glast.astype(np.int64),
                    float(sat), float(gain), float(sigma_px), int(h), int(h),
                    mfirst[order].astype(np.int64), mlast[order].astype(np.int64), my, mx)
    out = np.empty_like(res)
    out[order] = res
    return out


def _detect(arr, g: BackgroundCells, r: int, threshold_sigma: float) -> _Candidates:
    """One detection pass (integer running sums for 16-bit frames)."""
    W = arr.shape[1]
    if arr.dtype == np.uint16 and (2 * r + 1) ** 2 * 65535 < 2**31:
        dt, lo = np.int32, np.iinfo(np.int32).min + 1
    else:
        dt, lo = np.float64, -np.inf
    col = np.zeros(W, dt)
    S = np.zeros((3, W), dt)
    return _Candidates(*K.detect(arr, g.level, g.ycent, g.xcent, g.rms, g.cell, int(r), float(threshold_sigma),
                                 4096, col, S, dt(lo)))


def _estimate_sigma(arr, g, ys, xs, S, z, sat, gain, sigma_guess):
    """PSF sigma (px) from the brightest isolated unsaturated candidates, or None."""
    ok = (z >= 20.0)
    if sat < math.inf:
        ok &= arr[ys, xs] < sat
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return None
    idx = idx[np.argsort(-S[idx])][:80]
    h = _window_half(sigma_guess * FWHM_PER_SIGMA * 1.5)
    res = _measure(arr, g, ys[idx], xs[idx], np.full(idx.size, -1), sat, gain, sigma_guess, h)
    width = res[:, K.COL_SIGMA]
    good = (res[:, K.COL_STATUS] == K.STATUS_FIT) & (res[:, K.COL_SHARP] < 0.9) & (width > 0.3) & (width < 15.0)
    if good.sum() < 3:
        return None
    return float(np.median(width[good]))


def _suspect(res, g: BackgroundCells, ys, xs, sigma, gain, threshold_sigma):
    """Objects sharper than the PSF, significantly so (hot pixels, cosmic-ray tracks).

    Sharpness = 1 - (mean of the two neighbours of the peak pixel along x, or along y) / peak,
    the larger of the two (1 for a single hot pixel; a track is sharp across itself).  Suspect
    when it is beyond half-way from the PSF's value to 1 by 4 sigma of its noise, or when the fit
    shrank the Gaussian below half the PSF's width at a good SNR.  Saturated objects are not tested.
    """
    e0 = K.gaussian_sharpness(sigma)
    sharp = res[:, K.COL_SHARP]
    peak = res[:, K.COL_PEAK]
    rms = _cell_rms(g, ys, xs)
    var_d = 1.5 * rms**2 + (np.maximum(peak, 0) * 1.5 / gain if gain > 0 else 0.0)
    sharp_lim = e0 + 0.5 * (1.0 - e0)
    with np.errstate(invalid="ignore"):
        too_sharp = (sharp > sharp_lim) & ((sharp - e0) * peak > 4.0 * np.sqrt(var_d))
        tiny = ((res[:, K.COL_STATUS] == K.STATUS_FIT) & (res[:, K.COL_SIGMA] < 0.5 * sigma)
                & (res[:, K.COL_SNR] > 2.0 * threshold_sigma))
    return (too_sharp | tiny) & (res[:, K.COL_NSAT] == 0)


# ----------------------------------------------------------------------------------------------
# artefacts: saturation plateaus, saturated defects, bleeding, straight lines (docs/extract.md)
# ----------------------------------------------------------------------------------------------
#: pixels within the plateau tolerance of a candidate's peak needed to call it a clipped plateau
#: (a PSF centred on a pixel corner has 4 near-equal top pixels; a clipped core has more)
_PLATEAU_MIN_PX = 5
#: the saturation level used is this fraction of the plateaus' height above the background
_PLATEAU_MARGIN = 0.95
#: a saturated object whose brightest unsaturated neighbour is below this fraction of the
#: saturation level (above the background) has no PSF wings: a hot pixel or warm cluster
_SATURATED_WING_FRACTION = 0.25


def _cell_rms(g: BackgroundCells, ys, xs) -> np.ndarray:
    """The rms of the cells holding the pixels (ys, xs) (nearest cell)."""
    return g.rms[np.minimum(ys // g.cell, g.rms.shape[0] - 1), np.minimum(xs // g.cell, g.rms.shape[1] - 1)]


def _bkg_at(g: BackgroundCells, ys, xs) -> np.ndarray:
    """The background at the pixels (ys, xs) (bilinear between cell centres)."""
    return K.bkg_at_points(g.level, g.ycent, g.xcent, np.asarray(ys, np.int64), np.asarray(xs, np.int64))


def _windows(arr, ys, xs, h: int) -> np.ndarray:
    """(N, 2h+1, 2h+1) float64 windows around the pixels (ys, xs); outside the frame NaN."""
    return K.gather_windows(arr, np.asarray(ys, np.int64), np.asarray(xs, np.int64), int(h))


def _plateau_saturation(arr, g: BackgroundCells, ys, xs, S, gain: float, threshold_sigma: float) -> float | None:
    """The saturation level from the frame's clipped star cores, or None when it has none.

    A clipped core (the ADC ceiling, or the full well with or without bleeding along the columns)
    is a connected area of at least :data:`_PLATEAU_MIN_PX` pixels within the noise (or 2 %: a
    flat-fielded frame) of the candidate's peak value: no PSF has that many near-equal top pixels, and a single hot pixel or a
    small warm cluster at any level has fewer (so no hot pixel can set the level).  The level is
    the lowest plateau top within 3 % of the plateaus' median, less 5 % of its height above the
    background (full wells differ a little from pixel to pixel).
    """
    if ys.size == 0:
        return None
    rms_c = _cell_rms(g, ys, xs)
    # bright candidates only: a clipped core is far above the detection threshold
    idx = np.flatnonzero(S > 20.0 * threshold_sigma * rms_c)
    if idx.size == 0:
        return None
    if idx.size > 20000:
        idx = idx[np.argsort(-S[idx], kind="stable")[:20000]]
    yc, xc = ys[idx].astype(np.int64), xs[idx].astype(np.int64)
    peak_raw = arr[yc, xc].astype(np.float64)
    bkg = _bkg_at(g, yc, xc)
    top = peak_raw - bkg
    rms = rms_c[idx]
    tol = np.maximum(4.0 * np.sqrt(rms**2 + (np.maximum(top, 0.0) / gain if gain > 0 else 0.0)), 0.02 * top)
    win = _windows(arr, yc, xc, 2)
    near = win >= (peak_raw - tol)[:, None, None]
    # connected to the peak: the 3 x 3 core and what touches its near pixels
    core = np.zeros((idx.size, 7, 7), bool)
    core[:, 2:5, 2:5] = near[:, 1:4, 1:4]
    dil = np.zeros_like(near)
    for dj in range(3):
        for di in range(3):
            dil |= core[:, dj:dj + 5, di:di + 5]
    grown = near & dil
    n_near = grown.reshape(idx.size, -1).sum(axis=1)
    # a clipped star has PSF wings round its plateau; a cosmic-ray track or a warm cluster of
    # equal values has sky beside it: >= 3 of the pixels touching the plateau above 20 % of it
    pad = np.zeros((idx.size, 7, 7), bool)
    pad[:, 1:6, 1:6] = grown
    touch = np.zeros_like(grown)
    for dj in range(3):
        for di in range(3):
            touch |= pad[:, dj:dj + 5, di:di + 5]
    wing = touch & ~grown & (np.nan_to_num(win - bkg[:, None, None], nan=0.0) > 0.2 * top[:, None, None])
    n_wing = wing.reshape(idx.size, -1).sum(axis=1)
    # (a clipped area larger than the 5 x 5 has its wings outside it; a track is too thin to fill it)
    plateau = (n_near >= _PLATEAU_MIN_PX) & ((n_wing >= 3) | (n_near >= 13)) & (top > 50.0 * rms)
    if not plateau.any():
        return None
    # star-like: at least 4 of the 8 neighbours hold a good part of the peak (a PSF of FWHM
    # >= 2 px; not a hot pixel, a pair or a cosmic-ray track)
    ring = win[:, 1:4, 1:4].reshape(idx.size, -1)
    high = np.nan_to_num(ring - bkg[:, None], nan=0.0) > 0.2 * top[:, None]
    starlike = high.sum(axis=1) - high[:, 4] >= 4
    # candidate levels from the lowest up: a clipping level is an upper bound of every star-like
    # maximum that is not itself a plateau (a trail's ridge is flat too, but stars outshine it)
    lv = np.sort(peak_raw[plateau])
    v = np.sort((peak_raw - tol)[starlike & ~plateau])      # such a star outshines a level L when v > L
    n_above = v.size - np.searchsorted(v, lv, side="right")
    ok = np.flatnonzero(n_above <= max(1, int(0.01 * plateau.sum())))
    if ok.size == 0:
        return None
    L = float(lv[ok[0]])
    at = plateau & (np.abs(peak_raw - L) <= np.maximum(tol, 0.03 * np.maximum(top, 1.0)))
    b = float(np.median(bkg[at]))
    return b + _PLATEAU_MARGIN * (L - b)


def _saturation_level(arr: np.ndarray, g: BackgroundCells, ys, xs, S, gain, threshold_sigma, saturation_adu) -> float:
    """The user's (or header's) value, else the level of the frame's clipped star cores
    (:func:`_plateau_saturation`), else the top of the data type (65535 for 16-bit data), else none.
    Never the level of single bright pixels: hot pixels clip at levels of their own."""
    if saturation_adu is not None:
        return float(saturation_adu)
    lvl = _plateau_saturation(arr, g, ys, xs, S, gain, threshold_sigma)
    if lvl is not None:
        return lvl
    if arr.dtype == np.uint16:
        return 65535.0
    return math.inf


def _saturated_area(arr, sat: float, yc: int, xc: int, r_max: int = 512):
    """Rows and columns of the 8-connected saturated area through (yc, xc) (or its 3 x 3; the
    first saturated pixel of the 3 x 3 in raster order), in raster order, found on a cut-out
    that grows until it holds the whole area."""
    H, W = arr.shape
    R = 12
    while True:
        y0, x0 = max(0, yc - R), max(0, xc - R)
        y1, x1 = min(H, yc + R + 1), min(W, xc + R + 1)
        found = _component_through(arr[y0:y1, x0:x1] >= sat, yc - y0, xc - x0)
        if found is None:
            return np.array([yc]), np.array([xc])
        py, px = found
        touches = ((py.min() == 0 and y0 > 0) or (px.min() == 0 and x0 > 0)
                   or (py.max() == y1 - y0 - 1 and y1 < H) or (px.max() == x1 - x0 - 1 and x1 < W))
        if not touches or R >= r_max:
            return py + y0, px + x0
        R *= 2


def _component_through(mask: np.ndarray, ly: int, lx: int):
    """The 8-connected component of the True pixels of ``mask`` holding the first True pixel (in
    raster order) of the 3 x 3 around (ly, lx): its (rows, columns) in raster order, or None when
    that 3 x 3 has none."""
    h, w = mask.shape
    ya, xa = max(0, ly - 1), max(0, lx - 1)
    sub = mask[ya: ly + 2, xa: lx + 2]
    first = int(np.argmax(sub.reshape(-1)))
    if not sub.reshape(-1)[first]:
        return None
    seed = (ya + first // sub.shape[1]) * w + xa + first % sub.shape[1]
    lin = np.flatnonzero(mask)
    if lin.size == 1:
        return np.divmod(lin, w)
    a, b = _raster_neighbours(lin, h, w)
    comp = _connected_labels(lin.size, a, b)
    return np.divmod(lin[comp == comp[np.searchsorted(lin, seed)]], w)


def _raster_neighbours(lin: np.ndarray, H: int, W: int):
    """The pairs (i, j) of the pixels ``lin`` (sorted linear indices y * W + x) that are
    8-neighbours (each pair once: j right of, or in the row below, i)."""
    py, px = np.divmod(lin, W)
    a_idx, b_idx = [], []
    for dy, dx in ((0, 1), (1, -1), (1, 0), (1, 1)):
        ny_, nx_ = py + dy, px + dx
        ok = (nx_ >= 0) & (nx_ < W) & (ny_ < H)
        tgt = ny_ * W + nx_
        pos = np.searchsorted(lin, tgt)
        hit = ok & (pos < lin.size) & (lin[np.minimum(pos, lin.size - 1)] == tgt)
        a_idx.append(np.flatnonzero(hit))
        b_idx.append(pos[hit])
    return np.concatenate(a_idx), np.concatenate(b_idx)


def _dilate3x3(m: np.ndarray) -> np.ndarray:
    """Each 2-D slice ``m[k]`` of a boolean stack dilated by a 3 x 3 square, outside = False
    (``ndimage.binary_dilation(m, structure=np.ones((1, 3, 3)))``)."""
    n, a, b = m.shape
    pad = np.zeros((n, a + 2, b + 2), bool)
    pad[:, 1:-1, 1:-1] = m
    out = m.copy()
    for dj in range(3):
        for di in range(3):
            if dj != 1 or di != 1:
                out |= pad[:, dj: dj + a, di: di + b]
    return out


def _connected_labels(n: int, a, b) -> np.ndarray:
    """Label of the connected component of each of n nodes, the edges joining ``a[i]`` and ``b[i]``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    _, lab = connected_components(coo_matrix((np.ones(a.size, np.int8), (a, b)), shape=(n, n)), directed=False)
    return lab


def _lone_hot_pixels(arr, cy, cx, sat: float, wing_min) -> np.ndarray:
    """Candidates that are a lone saturated pixel (of their 3 x 3) whose brightest neighbour is
    below ``wing_min``: most hot pixels."""
    n = cy.size
    w3 = _windows(arr, cy, cx, 1)
    satw = w3 >= sat
    lone = satw.reshape(n, -1).sum(axis=1) <= 1
    with np.errstate(invalid="ignore"):
        nb = np.where(satw, -np.inf, np.nan_to_num(w3, nan=-np.inf)).reshape(n, -1).max(axis=1)
    return lone & (nb < wing_min)


class _SaturatedPixels(NamedTuple):
    """The saturated pixels near some candidates, joined into 8-connected areas."""

    lin: np.ndarray    # linear indices y * W + x (sorted)
    py: np.ndarray     # rows
    px: np.ndarray     # columns
    comp: np.ndarray   # the area of each pixel


def _saturated_pixels_near(arr, sat: float, cy, cx, h: int) -> _SaturatedPixels:
    """The saturated pixels within h px of the candidates (cy, cx), joined into 8-connected areas at once."""
    H, W = arr.shape
    win = _windows(arr, cy, cx, h)
    kk, jj, ii = np.nonzero(np.nan_to_num(win, nan=-np.inf) >= sat)
    lin = np.unique((cy[kk] + jj - h) * W + (cx[kk] + ii - h))
    py_all, px_all = np.divmod(lin, W)
    comp = _connected_labels(lin.size, *_raster_neighbours(lin, H, W))
    return _SaturatedPixels(lin, py_all, px_all, comp)


def _area_of_candidates(sp: _SaturatedPixels, cy, cx, W: int) -> np.ndarray:
    """Each candidate's area: the one holding a saturated pixel of its 3 x 3 (centre first); -1: none."""
    cand_comp = np.full(cy.size, -1)
    for dy, dx in ((1, 1), (1, -1), (-1, 1), (-1, -1), (0, 1), (1, 0), (0, -1), (-1, 0), (0, 0)):
        tgt = (cy + dy) * W + (cx + dx)
        pos = np.minimum(np.searchsorted(sp.lin, tgt), sp.lin.size - 1)
        hit = sp.lin[pos] == tgt
        cand_comp[hit] = sp.comp[pos[hit]]
    return cand_comp


class _Areas(NamedTuple):
    """Per saturated area (:func:`_area_sizes`)."""

    n_px: np.ndarray   # pixels
    mx: np.ndarray     # mean column, row
    my: np.ndarray
    owner: np.ndarray  # the first candidate in it (-1: none)
    big: dict          # area -> (rows, columns) of the areas labelled on their own (bleeds)


def _area_sizes(arr, sat: float, sp: _SaturatedPixels, cand_comp, todo, cy, cx, h: int) -> _Areas:
    """Size, centre and owner of each area; areas reaching the edge of the search window (h px)
    are larger (a bleed): labelled on their own (:func:`_saturated_area`)."""
    comp = sp.comp
    nc = int(comp.max()) + 1
    # per area: size, centre, extent from the candidate that found it (vectorised)
    n_px = np.bincount(comp, minlength=nc).astype(float)
    mx_ = np.bincount(comp, weights=sp.px, minlength=nc) / np.maximum(n_px, 1)
    my_ = np.bincount(comp, weights=sp.py, minlength=nc) / np.maximum(n_px, 1)
    has = cand_comp >= 0
    ucomp, first = np.unique(cand_comp[has], return_index=True)
    k_first = todo[has][first]            # the first candidate of each area
    owner = np.full(nc, -1)
    owner[ucomp] = k_first
    ext = np.zeros(nc)
    reach = np.maximum(np.abs(sp.py - cy[owner[comp]]), np.abs(sp.px - cx[owner[comp]]))
    np.maximum.at(ext, comp, reach * (owner[comp] >= 0))
    big = {}
    for c in ucomp[ext[ucomp] >= h - 1]:
        k = owner[c]
        py, px = _saturated_area(arr, sat, int(cy[k]), int(cx[k]))
        big[int(c)] = (py, px)
        n_px[c], mx_[c], my_[c] = py.size, float(np.mean(px)), float(np.mean(py))
    return _Areas(n_px, mx_, my_, owner, big)


def _wing_counts(arr, sp: _SaturatedPixels, small, wing_min_of_area) -> np.ndarray:
    """Per area the unsaturated pixels touching it at or above ``wing_min_of_area`` (counted for
    the ``small`` areas only, 0 for the others)."""
    H, W = arr.shape
    lin, comp = sp.lin, sp.comp
    nc = small.size
    sel = small[comp]
    if not sel.any():
        return np.zeros(nc)
    ry, rx, rc = [], [], []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                ry.append(sp.py[sel] + dy)
                rx.append(sp.px[sel] + dx)
                rc.append(comp[sel])
    ry, rx, rc = np.concatenate(ry), np.concatenate(rx), np.concatenate(rc).astype(np.int64)
    ok = (ry >= 0) & (ry < H) & (rx >= 0) & (rx < W)
    key = np.unique(rc[ok] * (H * W) + ry[ok] * W + rx[ok])
    rc, rp = key // (H * W), key % (H * W)
    pos = np.minimum(np.searchsorted(lin, rp), lin.size - 1)
    outside = lin[pos] != rp       # not itself saturated
    ry, rx = np.divmod(rp, W)
    vals = np.where(outside, np.nan_to_num(arr[ry, rx].astype(np.float64), nan=-np.inf), -np.inf)
    bright = vals >= wing_min_of_area[rc]
    return np.bincount(rc[bright], minlength=nc)


def _area_cores(areas: _Areas):
    """The core pixel of each area: the widest row of a big area (its middle column), the centre
    pixel of a small one.  Returns (rows, columns)."""
    core_y = np.round(areas.my).astype(np.int64)
    core_x = np.round(areas.mx).astype(np.int64)
    for c, (py, px) in areas.big.items():
        rows, counts = np.unique(py, return_counts=True)
        widest = rows[counts == counts.max()]
        r0 = int(widest[len(widest) // 2])
        core_y[c], core_x[c] = r0, int(round(float(np.mean(px[py == r0]))))
    return core_y, core_x


def _saturated_objects(arr, g: BackgroundCells, ys, xs, sat: float):
    """Saturated candidates: which are defects, which share one clipped area, and its core pixel.

    Returns ``(defect, region, core_y, core_x, centroid)`` per candidate: ``defect`` when the saturated
    area has no PSF wings (its brightest unsaturated neighbour is below
    :data:`_SATURATED_WING_FRACTION` of the saturation level: a hot pixel or warm cluster),
    ``region`` an id shared by the candidates of one connected saturated area (a star that
    bleeds along its column gives several maxima), and the area's core: the row where it is
    widest (the star's centre row for charge that spills both ways), its middle column; and
    ``centroid`` (x, y, number of pixels) of the saturated area (NaN for lone pixels).
    """
    n = ys.size
    region = np.arange(n)
    cy, cx = ys.astype(np.int64).copy(), xs.astype(np.int64).copy()
    centroid = np.full((n, 3), np.nan)
    if n == 0:
        return np.zeros(n, bool), region, cy, cx, centroid
    bkg = _bkg_at(g, cy, cx)
    wing_min = bkg + _SATURATED_WING_FRACTION * (sat - bkg)
    # fast path: a lone saturated pixel with low neighbours (most hot pixels)
    defect = _lone_hot_pixels(arr, cy, cx, sat, wing_min)
    todo = np.flatnonzero(~defect)
    if todo.size == 0:
        return defect, region, cy, cx, centroid
    h = 6
    sp = _saturated_pixels_near(arr, sat, cy[todo], cx[todo], h)
    cand_comp = _area_of_candidates(sp, cy[todo], cx[todo], arr.shape[1])
    areas = _area_sizes(arr, sat, sp, cand_comp, todo, cy, cx, h)
    # defects: small areas (<= 9 px) with fewer than 3 bright unsaturated neighbours
    small = (areas.n_px <= 9) & (areas.owner >= 0)
    ring_cnt = _wing_counts(arr, sp, small, wing_min[areas.owner])
    area_defect = small & (ring_cnt < 3)   # a PSF's saturated core has wings all round
    core_y, core_x = _area_cores(areas)
    has = cand_comp >= 0
    k, c = todo[has], cand_comp[has]
    region[k], defect[k], cy[k], cx[k] = areas.owner[c], area_defect[c], core_y[c], core_x[c]
    centroid[k] = np.column_stack([areas.mx[c], areas.my[c], areas.n_px[c]])
    return defect, region, cy, cx, centroid


def _saturated_defects(arr, g: BackgroundCells, ys, xs, sat: float, r: int):
    """Candidates whose box holds saturated pixels without PSF wings: hot pixels and clusters of
    up to 3 x 3 saturated pixels with fewer than 3 unsaturated neighbours above
    :data:`_SATURATED_WING_FRACTION` of the saturation level (a saturated star has wings all round).  ``r``: half size of the detection
    box (a candidate is within r of its brightest pixel).  Returns (per candidate True for such
    a defect, rows, columns of the saturated pixels of those defects)."""
    lone = np.zeros(ys.size, bool)
    none = np.zeros(0, np.int64)
    if ys.size == 0:
        return lone, none, none
    h = r + 2
    box = _windows(arr, ys, xs, r)
    on = np.flatnonzero((np.nan_to_num(box, nan=-np.inf) >= sat).reshape(ys.size, -1).any(axis=1))
    if on.size == 0:
        return lone, none, none
    w = _windows(arr, ys[on], xs[on], h)
    satw = w >= sat
    inner = np.zeros((2 * h + 1, 2 * h + 1), bool)
    inner[2:-2, 2:-2] = True
    n_in = satw[:, inner].sum(axis=1)
    outer_sat = satw[:, ~inner].any(axis=1)
    bkg = _bkg_at(g, ys[on], xs[on])
    ring = _dilate3x3(satw) & ~satw
    wing_min = bkg + _SATURATED_WING_FRACTION * (sat - bkg)
    n_wing = (ring & (np.nan_to_num(w, nan=-np.inf) >= wing_min[:, None, None])).reshape(on.size, -1).sum(axis=1)
    d = (n_in <= 9) & ~outer_sat & (n_wing < 3)
    lone[on[d]] = True
    k, jj, ii = np.nonzero(satw[d])
    W = arr.shape[1]
    lin = np.unique((ys[on[d]][k] + jj - h).astype(np.int64) * W + (xs[on[d]][k] + ii - h))
    my, mx = np.divmod(lin, W)
    return lone, my, mx


def _sharp_pixels(arr, g: BackgroundCells, ys, xs, r: int, sigma: float, gain: float, k_sigma: float = 8.0):
    """Hot pixels at any level next to the candidates: pixels far above the background
    (``k_sigma`` rms) whose brightest neighbour (of 8) is, by 4 sigma of its noise, below 80 % of
    what the PSF's nearest pixel holds (``1 - sharpness`` of the pixel-integrated Gaussian times
    the pixel).  A star's peak has a neighbour that bright wherever its centre lies; a hot pixel,
    also one in a star's wing, stands far above its neighbours.  Returns the (rows, columns) of
    such pixels within ``r + 1`` of a candidate."""
    none = np.zeros(0, np.int64)
    if ys.size == 0:
        return none, none
    q = 0.8 * (1.0 - float(K.gaussian_sharpness(sigma)))
    my, mx = K.sharp_pixels(arr, g.level, g.ycent, g.xcent, g.rms, g.cell, np.asarray(ys, np.int64),
                            np.asarray(xs, np.int64), int(r + 1), q, float(k_sigma), 1.0 / gain if gain > 0 else 0.0)
    if my.size == 0:
        return none, none
    return np.divmod(np.unique(my * arr.shape[1] + mx), arr.shape[1])


_TREES: dict = {}


def _mask_tree(masks):
    """k-d tree of the masked pixels (the last one built is kept: two callers per frame)."""
    my, mx = masks
    key = (id(my), id(mx), my.size)
    hit = _TREES.get("last")
    if hit is None or hit[0] != key or hit[1] is not my:
        _TREES["last"] = hit = (key, my, _kd_tree(np.column_stack([my, mx]).astype(float)))
    return hit[2]


def _only_defect(arr, g: BackgroundCells, ys, xs, S, r: int, masks, threshold_sigma: float) -> np.ndarray:
    """Candidates whose box sum falls below the detection threshold without the masked pixels."""
    my, mx = masks
    lists = _mask_tree(masks).query_ball_point(np.column_stack([ys, xs]).astype(float), r=r * math.sqrt(2.0) + 0.01)
    counts = np.fromiter(map(len, lists), np.int64, len(lists))
    out = np.zeros(ys.size, bool)
    if counts.sum() == 0:
        return out
    q = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(counts.sum()))
    k = np.repeat(np.arange(ys.size), counts)
    inbox = (np.abs(my[q] - ys[k]) <= r) & (np.abs(mx[q] - xs[k]) <= r)
    q, k = q[inbox], k[inbox]
    v = np.nan_to_num(arr[my[q], mx[q]].astype(np.float64) - _bkg_at(g, my[q], mx[q]))
    rest = S - np.bincount(k, weights=v, minlength=ys.size)
    hit = np.bincount(k, minlength=ys.size) > 0
    return hit & (rest < threshold_sigma * (2 * r + 1) * _cell_rms(g, ys, xs))


def _masks_near(ys, xs, masks, h: int):
    """Per candidate the masked pixels inside its window, in the layout of :func:`_measure`'s
    ``masks`` argument, or None."""
    if masks is None or masks[0].size == 0 or ys.size == 0:
        return None
    my, mx = masks
    lists = _mask_tree(masks).query_ball_point(np.column_stack([ys, xs]).astype(float),
                                               r=(h + 1) * math.sqrt(2.0) + 1.0)
    counts = np.fromiter(map(len, lists), np.int64, len(lists))
    if counts.sum() == 0:
        return None
    flat = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(counts.sum()))
    mlast = np.cumsum(counts)
    return (mlast - counts, mlast, my[flat], mx[flat])


def _settle_saturated(arr, g: BackgroundCells, res, ys, xs, S, group, sat, gain, sigma, h) -> np.ndarray:
    """Saturated objects, in place in ``res``: defects are returned (to be flagged suspect), the
    maxima of one clipped area become one star measured about the area's core (the others get
    status 3, dropped)."""
    defect_out = np.zeros(res.shape[0], bool)
    so = np.flatnonzero(res[:, K.COL_NSAT] > 0)
    if so.size == 0:
        return defect_out
    defect, region, cy, cx, centroid = _saturated_objects(arr, g, ys[so], xs[so], sat)
    defect_out[so[defect]] = True
    live = np.flatnonzero(~defect)
    # per area the brightest maximum stays (sorted by area, then by box sum, brightest first)
    o = live[np.lexsort((-S[so[live]], region[live]))]
    first = np.ones(o.size, bool)
    first[1:] = region[o[1:]] != region[o[:-1]]
    res[so[o[~first]], K.COL_STATUS] = K.STATUS_FAILED
    best = o[first]
    n_members = np.diff(np.flatnonzero(np.r_[first, True]))
    moved = (n_members > 1) | (cy[best] != ys[so[best]]) | (cx[best] != xs[so[best]])
    redo = best[moved & ~(centroid[best, 2] >= _PLATEAU_MIN_PX)]   # (a large area's centre is set below)
    if redo.size:
        res[so[redo]] = _measure(arr, g, cy[redo], cx[redo], np.full(redo.size, -1), sat, gain, sigma, h)
        group[so[redo]] = -1
    # a clipped area of >= 5 pixels leaves too little of the PSF for a fit: the star is at the
    # centre of the area (clipping is symmetric about the star; so is bleeding up and down the
    # column); its uncertainty is 0.25 px x sqrt(area) (the solver down-weights it further)
    big = np.flatnonzero(~defect & (res[so, K.COL_STATUS] != K.STATUS_FAILED) & (centroid[:, 2] >= _PLATEAU_MIN_PX))
    if big.size:
        rows_ = so[big]
        res[rows_, K.COL_X] = centroid[big, 0]
        res[rows_, K.COL_Y] = centroid[big, 1]
        # the larger the area, the less certain its centre (a bleed rarely spills evenly)
        sig_area = np.maximum(0.3, 0.25 * np.sqrt(centroid[big, 2]))
        for col in (K.COL_SIGMA_X, K.COL_SIGMA_Y):
            res[rows_, col] = np.maximum(np.nan_to_num(res[rows_, col], nan=0.0), sig_area)
        res[rows_, K.COL_STATUS] = K.STATUS_SATURATED
        bad_flux = ~(res[rows_, K.COL_FLUX] > 0)
        res[rows_[bad_flux], K.COL_FLUX] = 1.0
    return defect_out


class _LineFinder(NamedTuple):
    """What the steps of :func:`_find_lines` share."""

    pts: np.ndarray       # (x, y) of the maxima
    fwhm: float
    thin: float           # largest minor axis (rms across) of a line's maxima
    saturated: np.ndarray | None  # per maximum: saturated (or None)


def _segment(lf: _LineFinder, idx):
    """``([centre, direction, idx], length)`` when the maxima ``idx`` lie on a thin straight
    segment, else ``(None, length)``."""
    p = lf.pts[idx]
    mu = p.mean(axis=0)
    q = p - mu
    evals, evecs = np.linalg.eigh(q.T @ q / len(p))
    d = evecs[:, 1]
    t = q @ d
    length = float(t.max() - t.min())
    minor = math.sqrt(max(float(evals[0]), 0.0))
    if length < 10.0 * lf.fwhm or minor > lf.thin or length < 10.0 * max(minor, 0.3):
        return None, length
    if lf.saturated is not None and lf.saturated[idx].mean() > 0.25 and abs(d[0]) < 0.02:
        return None, length   # a bleeding star: its maxima lie on its saturated column
    return [mu, d, idx], length


def _ransac_inliers(lf: _LineFinder, p, rng):
    """The points of p within ``thin`` of the best of 64 lines through random pairs of them
    (at least 3 FWHM apart); None when no pair qualifies."""
    best = None
    for _ in range(64):
        i, j = rng.choice(len(p), 2, replace=False)
        dv = p[j] - p[i]
        L = math.hypot(dv[0], dv[1])
        if L < 3.0 * lf.fwhm:
            continue
        inl = np.abs((p - p[i]) @ np.array([-dv[1], dv[0]]) / L) <= lf.thin
        if best is None or inl.sum() > best.sum():
            best = inl
    return best


def _ransac_segments(lf: _LineFinder, idx, rng) -> list:
    """Crossing trails (or a trail through a cluster of stars) in one linked group: up to 4
    segments, one by one (RANSAC)."""
    segs = []
    rest = idx
    for _ in range(4):
        if rest.size < 8:
            break
        best = _ransac_inliers(lf, lf.pts[rest], rng)
        if best is None or best.sum() < 8:
            break
        sg, _ = _segment(lf, rest[best])
        if sg is None:
            break
        segs.append(sg)
        rest = rest[~best]
    return segs


def _join_segments(lf: _LineFinder, segs) -> list:
    """The segments of one line joined (the union must stay thin and keep the direction):
    ``[centre, direction, idx]`` per line."""
    lines: list = []
    for mu, d, idx in sorted(segs, key=lambda sg: -sg[2].size):
        for ln in lines:
            if abs(d @ ln[1]) < math.cos(math.radians(5.0)):
                continue
            q = lf.pts[np.concatenate([ln[2], idx])]
            q = q - q.mean(axis=0)
            ev, evec = np.linalg.eigh(q.T @ q / len(q))
            if math.sqrt(max(float(ev[0]), 0.0)) <= lf.thin:
                ln[2] = np.concatenate([ln[2], idx])
                ln[1] = evec[:, 1]
                break
        else:
            lines.append([mu, d, idx])
    return lines


def _fit_line(lf: _LineFinder, idx) -> tuple:
    """The line through its own maxima ``idx`` (stars linked to the chain are dropped, 3 passes):
    ``(x0, y0, dx, dy, half_width_px)``."""
    p = lf.pts[idx]
    keep = np.ones(len(p), bool)
    for _ in range(3):
        mu = p[keep].mean(axis=0)
        q = p[keep] - mu
        evals, evecs = np.linalg.eigh(q.T @ q / len(q))
        perp = (p - mu) @ evecs[:, 0]
        s_perp = 1.4826 * float(np.median(np.abs(perp[keep])))
        new = np.abs(perp) <= max(3.0 * s_perp, 0.5)
        if new.sum() < 6 or (new == keep).all():
            break
        keep = new
    d = evecs[:, 1]
    hw = 1.5 * lf.fwhm + 3.0 * float(np.std(perp[keep]))
    return (float(mu[0]), float(mu[1]), float(d[0]), float(d[1]), hw)


def _find_lines(ys, xs, fwhm: float, shape, saturated=None):
    """Straight lines in the detection maxima: satellite and aircraft trails, hot columns or rows.

    Along a trail the noise gives a local maximum every few pixels; stars are far apart.  Maxima
    closer than 2.5 FWHM are linked; a linked group at least 10 FWHM long and thin (its minor
    axis under 0.8 FWHM, 10 times shorter than its length) is a line segment; segments on one
    line are joined (the union stays thin).  A group along a column whose maxima are mostly
    saturated is a star bleeding, not a line.  Returns a list of ``(x0, y0, dx, dy, half_width_px)``:
    a point of the line, its unit direction and the half width of the band to mask.
    """
    n = ys.size
    if n < 6:
        return []
    pts = np.column_stack([xs, ys]).astype(np.float64)
    link = max(3.0, 2.5 * fwhm)
    pairs = _kd_tree(pts).query_pairs(link, output_type="ndarray")
    if pairs.shape[0] < 5:
        return []
    lab = _connected_labels(n, pairs[:, 0], pairs[:, 1])
    counts = np.bincount(lab)
    lf = _LineFinder(pts, fwhm, max(1.0, 0.8 * fwhm), saturated)
    segs = []
    rng = np.random.default_rng(0)   # (deterministic: the same frame gives the same lines)
    for c in np.flatnonzero(counts >= 6):
        idx = np.flatnonzero(lab == c)
        sg, length = _segment(lf, idx)
        if sg is not None:
            segs.append(sg)
        elif length >= 10.0 * fwhm and idx.size >= 12:
            segs += _ransac_segments(lf, idx, rng)
    if not segs:
        return []
    return [_fit_line(lf, idx) for _, _, idx in _join_segments(lf, segs)]


def _axis_aligned(line) -> bool:
    """A line along a column or a row (a detector defect, not a trail)."""
    return abs(line[2]) < 0.01 or abs(line[3]) < 0.01


#: rows (columns) per block when a hot column (row) is levelled: partial columns are common
_LEVEL_BLOCK_PX = 128


def _level_lines(arr, det_arr, g: BackgroundCells, lines):
    """Subtract the offset of the columns (rows) under axis-aligned lines, block by block: the
    median of ``data - background`` over 128 rows (columns), where it exceeds 5 times its error.
    Returns ``(arr, det_arr, levelled)`` (float32 copies when anything was levelled)."""
    H, W = arr.shape
    todo = []
    for x0, y0, dx, dy, hw in lines:
        vertical = abs(dx) < 0.01
        c0 = int(round(x0 if vertical else y0))
        n_along = H if vertical else W
        for c in range(c0 - 2, c0 + 3):
            if not (0 <= c < (W if vertical else H)):
                continue
            for b0 in range(0, n_along, _LEVEL_BLOCK_PX):
                b1 = min(n_along, b0 + _LEVEL_BLOCK_PX)
                t = np.arange(b0, b1)
                yy, xx = (t, np.full(t.size, c)) if vertical else (np.full(t.size, c), t)
                v = arr[yy, xx].astype(np.float64) - _bkg_at(g, yy, xx)
                off = float(np.nanmedian(v)) if np.isfinite(v).any() else 0.0
                err = 1.25 * float(np.median(_cell_rms(g, yy, xx))) / math.sqrt(t.size)
                if abs(off) > 5.0 * err:
                    todo.append((yy, xx, off))
    if not todo:
        return arr, det_arr, False
    same = det_arr is arr
    arr = _scratch.copy("levelled", arr, np.float32)     # (reused work arrays in a solve's frame workers)
    det_arr = arr if same else _scratch.copy("levelled-detection", det_arr, np.float32)
    for yy, xx, off in todo:
        arr[yy, xx] -= np.float32(off)
        if not same:
            det_arr[yy, xx] -= np.float32(off)
    return arr, det_arr, True


def _line_mask_rows(line, shape):
    """The pixels of a line's band: ``(rows, columns)`` index arrays, one span across the line
    per step along it (along the axis the line runs closest to)."""
    H, W = shape
    x0, y0, dx, dy, hw = line
    steep = abs(dy) >= abs(dx)
    n_along, n_across, a0, b0, da, db = (H, W, y0, x0, dy, dx) if steep else (W, H, x0, y0, dx, dy)
    a = np.arange(n_along)
    centre = b0 + (a - a0) * db / da
    half = hw / abs(da)
    lo = np.clip(np.floor(centre - half).astype(np.int64), 0, n_across)
    hi = np.clip(np.ceil(centre + half).astype(np.int64) + 1, 0, n_across)
    cnt = np.maximum(hi - lo, 0)
    along = np.repeat(a, cnt)
    across = np.repeat(lo, cnt) + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    return (along, across) if steep else (across, along)


def _on_lines(ys, xs, lines) -> np.ndarray:
    on = np.zeros(ys.size, bool)
    for x0, y0, dx, dy, hw in lines:
        on |= np.abs((xs - x0) * dy - (ys - y0) * dx) <= hw
    return on


# ----------------------------------------------------------------------------------------------
# the entry point
# ----------------------------------------------------------------------------------------------
def extract(data, *, gain_e_per_adu=None, saturation_adu=None, threshold_sigma: float = 5.0,
            fwhm_px=None, max_stars=None, mask=None, keep_suspect: bool = False,
            background_cell_px: int = _DEFAULT_CELL_PX, return_info: bool = False, measure_max: int | None = None,
            background: BackgroundCells | None = None):
    """Detect and measure the stars of a frame.

    Parameters
    ----------
    data : 2-D array ``data[y, x]``, any integer or float dtype; NaNs are bad pixels.
    gain_e_per_adu : electrons per ADU (photon-noise weights and uncertainties of bright stars);
        default: sky / rms^2 of the frame (assumes no bias pedestal).
    saturation_adu : raw value at and above which a pixel is saturated; default: the level of the
        frame's clipped star cores if it has any, else 65535 for 16-bit data, else none.
    threshold_sigma : detection threshold, in units of the noise of the matched-filtered frame.
    fwhm_px : the stars' FWHM; default: measured on the brightest stars.
    max_stars : return at most this many (the brightest).
    mask : boolean array, True = bad pixel (ignored like NaN).
    keep_suspect : keep hot-pixel / cosmic-ray suspects (flagged FLAG_SUSPECT) instead of dropping them,
        and list the defect pixels masked before measuring (one row per connected group).
    background_cell_px : background cell size.
    return_info : also return an :class:`ExtractInfo` (noise, FWHM, saturation, gain used).
    measure_max : measure (fit) only the ``measure_max`` candidates with the largest detection
        box sums (after the line, defect and deblending steps, which see all candidates) -- plus
        every candidate with a saturated pixel in its 3 x 3 and every other member of the blended
        groups of those, so that each measured star's numbers are exactly those of the extraction
        without the limit.  The others are neither measured nor returned
        (``ExtractInfo.n_unmeasured``).  Stars hidden by artefacts are searched for around the
        measured suspects, and around the dropped defects whose box sum reaches the last one
        ranked within the limit only.  For callers that use only the brightest stars (the solve
        identifies a few hundred); a star of the full list that is a duplicate of an unmeasured
        brighter one can then be returned.  Default None: all candidates are measured.
    background : this frame's :func:`background_cells` (with ``background_cell_px``) when the
        caller has it; default: computed here.

    Returns
    -------
    ``np.ndarray`` of :data:`STAR_DTYPE`, sorted by flux, brightest first; pixel origin 0.
    A frame without stars gives an empty array.  With ``return_info``: ``(stars, info)``.
    """
    _check_options(threshold_sigma, fwhm_px, max_stars, measure_max)
    arr = prepare_frame(data, mask)
    g = background_cells(arr, background_cell_px) if background is None else _checked_background(background, arr.shape)
    gain = _effective_gain(g, gain_e_per_adu)
    arr, det_arr, cand, r, sigma, sat, lines = _detect_stars(arr, g, gain, threshold_sigma, fwhm_px, saturation_adu)
    fwhm = sigma * FWHM_PER_SIGMA
    if lines:
        arr = _mask_lines(arr, lines)
    info = ExtractInfo(noise_adu=g.noise, background_adu=g.sky, fwhm_px=fwhm, saturation_adu=sat,
                       gain_e_per_adu=gain if gain > 0 else None, gain_estimated=gain_e_per_adu is None,
                       box_px=2 * r + 1, lines=tuple(lines))
    if cand.y.size == 0:
        empty = np.zeros(0, STAR_DTYPE)
        return (empty, info) if return_info else empty
    # hot pixels at any level, and saturated hot pixels and small clusters: masked (no weight in
    # any fit); a candidate that was only the defect is dropped (and searched again around below)
    masks, lone = _defect_masks(arr, g, cand, r, sigma, gain, sat, threshold_sigma)
    lone_cand = cand.select(lone)
    if lone.any():
        cand = cand.select(~lone)
    thr_s = float(threshold_sigma) * (2 * r + 1) * g.noise
    keep, group = _deblend(det_arr, g, r, cand.y, cand.x, cand.box_sum, sigma, thr_s, gain)
    del det_arr   # (not needed any more: the memory is free for the measurement)
    res, group, suspect, n_unmeasured = _measure_stars(arr, g, cand, keep, group, lone_cand, masks, r, sigma, gain,
                                                       sat, threshold_sigma, measure_max)
    info = info._replace(n_candidates=int(keep.size), n_unmeasured=int(n_unmeasured))
    stars = _star_rows(res, group, suspect, sigma, threshold_sigma, arr.shape)
    if not keep_suspect:
        stars = stars[(stars["flags"] & FLAG_SUSPECT) == 0]
    elif masks is not None:
        stars = np.concatenate([stars, _defect_rows(arr, g, *masks)])
    stars = stars[np.argsort(-stars["flux"], kind="stable")]
    stars = _drop_duplicates(stars, 0.5 * fwhm)
    if max_stars is not None:
        stars = stars[: int(max_stars)]
    log.debug("extract: %d stars, fwhm %.2f px, noise %.2f ADU, saturation %s", stars.size, fwhm, g.noise, sat)
    return (stars, info) if return_info else stars


def _checked_background(g: BackgroundCells, shape) -> BackgroundCells:
    """``g``, after a FrameError when its grid is not one of a frame of ``shape``."""
    H, W = shape
    if g.level.shape != ((H + g.cell - 1) // g.cell, (W + g.cell - 1) // g.cell) or g.level.shape != g.rms.shape:
        raise FrameError(f"background grid {g.level.shape} does not fit a {W} x {H} frame in {g.cell} px cells")
    return g


def _check_options(threshold_sigma, fwhm_px, max_stars, measure_max=None) -> None:
    """FrameError for an option of :func:`extract` out of its range."""
    if measure_max is not None and int(measure_max) < 0:
        raise FrameError(f"measure_max must be >= 0, got {measure_max!r}")
    if not (threshold_sigma > 0 and math.isfinite(threshold_sigma)):
        raise FrameError(f"threshold_sigma must be positive, got {threshold_sigma!r}")
    if fwhm_px is not None and not (0.5 <= float(fwhm_px) <= 50.0):
        raise FrameError(f"fwhm_px must be between 0.5 and 50 px, got {fwhm_px!r}")
    if max_stars is not None and int(max_stars) < 0:
        raise FrameError(f"max_stars must be >= 0, got {max_stars!r}")


def _detection_frame(arr, g: BackgroundCells) -> np.ndarray:
    """The frame to detect on: ``arr``, or for NaN pixels (masked defects, a calibration's bad
    pixels) a copy with the NaNs replaced by the background there (NaN would poison the running
    sums)."""
    if arr.dtype.kind != "f":
        return arr
    det_arr = _scratch.empty("detection", arr.shape, arr.dtype)
    n_bad = K.fill_nan_background(arr, g.level, g.ycent, g.xcent, det_arr)
    if n_bad == arr.size:
        raise FrameError("the frame has no valid pixel (all NaN or masked)")
    return det_arr if n_bad else arr


def _lines_of(cand: _Candidates, fwhm: float, det_arr, sat: float) -> list:
    """:func:`_find_lines` in the candidates (saturated: the detection frame's value at the maximum)."""
    if not cand.y.size:
        return []
    return _find_lines(cand.y, cand.x, fwhm, det_arr.shape, det_arr[cand.y, cand.x] >= sat)


def _off_lines(cand: _Candidates, lines) -> _Candidates:
    """The candidates that are not on one of the lines."""
    if not lines:
        return cand
    return cand.select(~_on_lines(cand.y, cand.x, lines))


def _detect_stars(arr, g: BackgroundCells, gain: float, threshold_sigma: float, fwhm_px, saturation_adu) -> _Detection:
    """Detection: the candidates, the saturation level, the straight lines (hot columns and rows
    levelled; the maxima on lines dropped) and the PSF's width, measured on the brightest
    candidates unless ``fwhm_px`` is given (a much wider or sharper PSF than assumed: detected
    again with the matching box)."""
    fwhm0 = float(fwhm_px) if fwhm_px is not None else _DEFAULT_FWHM_PX
    r = _box_radius(fwhm0)
    det_arr = _detection_frame(arr, g)
    cand = _detect(det_arr, g, r, threshold_sigma)
    sat = _saturation_level(det_arr, g, cand.y, cand.x, cand.box_sum, gain, threshold_sigma, saturation_adu)
    # trails and hot columns (found with the assumed FWHM first, so that their maxima cannot set
    # the PSF's width): their maxima are dropped, their band is masked (NaN) before measuring
    lines = _lines_of(cand, fwhm0, det_arr, sat)
    if any(_axis_aligned(ln) for ln in lines):
        # hot (cold) columns and rows: levelled, not masked (stars across them stay whole)
        arr, det_arr, levelled = _level_lines(arr, det_arr, g, [ln for ln in lines if _axis_aligned(ln)])
        if levelled:
            cand = _detect(det_arr, g, r, threshold_sigma)
            lines = _lines_of(cand, fwhm0, det_arr, sat)
    cand = _off_lines(cand, lines)
    sigma = fwhm0 / FWHM_PER_SIGMA
    if fwhm_px is None and cand.y.size:
        est = _estimate_sigma(arr, g, cand.y, cand.x, cand.box_sum, cand.z, sat, gain, sigma)
        if est is not None:
            sigma = est
            r_new = _box_radius(sigma * FWHM_PER_SIGMA)
            ratio = sigma * FWHM_PER_SIGMA / fwhm0
            if r_new != r and (ratio > 1.6 or ratio < 0.6):
                # a much wider (or sharper) PSF than assumed: detect again with the matching box
                # (within that range the box keeps >= 75 % of the optimal filter's SNR)
                r = r_new
                cand = _detect(det_arr, g, r, threshold_sigma)
                lines = _lines_of(cand, sigma * FWHM_PER_SIGMA, det_arr, sat)
                cand = _off_lines(cand, lines)
    return _Detection(arr, det_arr, cand, r, sigma, sat, lines)


def _mask_lines(arr, lines) -> np.ndarray:
    """A float32 copy of the frame with the bands of the lines NaN."""
    arr = _scratch.copy("lines-masked", arr, np.float32)
    for ln in lines:
        arr[_line_mask_rows(ln, arr.shape)] = np.nan
    return arr


def _defect_masks(arr, g: BackgroundCells, cand: _Candidates, r: int, sigma: float, gain: float, sat: float,
                  threshold_sigma: float):
    """The defect pixels next to the candidates, masked before measuring: hot pixels at any level
    (:func:`_sharp_pixels`), saturated hot pixels and small clusters (:func:`_saturated_defects`).

    Returns ``(masks, lone)``: ``(rows, columns)`` of the masked pixels (None: none), and per
    candidate True when it was only the defect (its box sum without them is below the threshold).
    """
    my, mx = _sharp_pixels(arr, g, cand.y, cand.x, r, sigma, gain)
    lone = np.zeros(cand.y.size, bool)
    if sat < math.inf:
        lone, sy, sx = _saturated_defects(arr, g, cand.y, cand.x, sat, r)
        my, mx = np.concatenate([my, sy]), np.concatenate([mx, sx])
    if not my.size:
        return None, lone
    masks = (my, mx)
    lone |= _only_defect(arr, g, cand.y, cand.x, cand.box_sum, r, masks, threshold_sigma)
    return masks, lone


def _measured_subset(arr, cand: _Candidates, keep, group, sat: float, measure_max: int):
    """The kept candidates to measure under ``measure_max`` (:func:`extract`): positions in
    ``keep`` (ascending: the measuring order of the full extraction) and the box sum of the last
    one ranked within the limit (the lone defects re-searched around must reach it).

    The ``measure_max`` largest box sums; every candidate with a saturated pixel in its 3 x 3
    (the saturated objects are settled together: :func:`_settle_saturated` must see the same
    ones); and every other member of the blended groups of those (their fits share the pixels)."""
    n = keep.size
    S = cand.box_sum[keep]
    order = np.argsort(-S, kind="stable")
    sel = np.zeros(n, bool)
    sel[order[:measure_max]] = True
    s_cut = float(S[order[measure_max - 1]]) if measure_max > 0 else math.inf
    if sat < math.inf and n:
        w3 = _windows(arr, cand.y[keep], cand.x[keep], 1)
        sel |= (np.nan_to_num(w3, nan=-np.inf) >= sat).reshape(n, -1).any(axis=1)
    blended = group >= 0
    sel |= blended & np.isin(group, np.unique(group[sel & blended]))
    return np.flatnonzero(sel), s_cut


def _measure_stars(arr, g: BackgroundCells, cand: _Candidates, keep, group, lone: _Candidates, masks, r: int,
                   sigma: float, gain: float, sat: float, threshold_sigma: float, measure_max=None):
    """Measure the kept candidates (:func:`_measure`), flag the suspects, settle the saturated
    objects, and find the stars hidden by artefacts around the suspects and the dropped
    defects ``lone``.  Returns ``(res, group, suspect, n_unmeasured)`` per measured object.

    ``measure_max``: only the candidates of :func:`_measured_subset` are measured, and searched
    around when suspect; of the ``lone`` defects only those whose box sum reaches the last one
    ranked within the limit."""
    h = _window_half(sigma * FWHM_PER_SIGMA)
    unmeasured = np.zeros(0, np.intp)
    if measure_max is not None and keep.size > measure_max:
        sub, s_cut = _measured_subset(arr, cand, keep, group, sat, int(measure_max))
        rest = np.ones(keep.size, bool)
        rest[sub] = False
        unmeasured = keep[rest]
        keep, group = keep[sub], group[sub]
        lone = lone.select(lone.box_sum >= s_cut)
    ys, xs = cand.y[keep], cand.x[keep]
    res = _measure(arr, g, ys, xs, group, sat, gain, sigma, h, masks=_masks_near(ys, xs, masks, h))
    suspect = _suspect(res, g, ys, xs, sigma, gain, threshold_sigma)
    if sat < math.inf:
        suspect |= _settle_saturated(arr, g, res, ys, xs, cand.box_sum[keep], group, sat, gain, sigma, h)
    # stars hidden by a hot pixel or cosmic-ray hit (their own maximum merged into the artefact's,
    # or none left): mask the artefact's pixels, detect again around it and measure on the rest
    # (the saturated defects dropped before the deblending too: a star's maximum can be hidden by one)
    n_c = cand.y.size
    ys_r, xs_r = np.concatenate([cand.y, lone.y]), np.concatenate([cand.x, lone.x])
    sus_idx = np.concatenate([keep[suspect], np.arange(n_c, n_c + lone.y.size)])
    if sus_idx.size:
        # (the candidates not measured count as stars there: a maximum found again next to one is that star)
        others = np.concatenate([keep[~suspect], unmeasured])
        res2 = _redetect(arr, g, r, threshold_sigma, ys_r, xs_r, others, sus_idx, sat, gain, sigma, h)
        if res2.shape[0]:
            res = np.vstack([res, res2])
            suspect = np.concatenate([suspect, np.zeros(res2.shape[0], bool)])
            group = np.concatenate([group, np.full(res2.shape[0], -1)])
    return res, group, suspect, unmeasured.size


def _good_measurements(res, sigma: float, threshold_sigma: float) -> np.ndarray:
    """The measured objects that are stars: measured, positive flux, and not a noise peak."""
    status = res[:, K.COL_STATUS]
    good = (status < K.STATUS_FAILED) & np.isfinite(res[:, K.COL_X]) & (res[:, K.COL_FLUX] > 0)
    # a fit far below the detection threshold is a noise peak.  The SNR of the flux with the width
    # fixed (x, y, flux free: the matched filter's SNR) separates faint stars from noise peaks
    # best: with the width free the flux of a faint star is much less certain (flux and width
    # correlate).  A fit that widened far beyond the PSF (a wing or noise) needs the plain SNR.
    snr4 = res[:, K.COL_SNR]
    snr3 = np.where(np.isfinite(res[:, K.COL_SNR_FIXED_WIDTH]), res[:, K.COL_SNR_FIXED_WIDTH], snr4)
    fit_ok = (snr3 >= threshold_sigma) & ((res[:, K.COL_SIGMA] < 2.0 * sigma) | (snr4 >= 0.8 * threshold_sigma))
    good &= ((status == K.STATUS_SATURATED) | ((status == K.STATUS_FIT) & fit_ok)
             | ((status == K.STATUS_MOMENTS) & (snr4 >= 0.8 * threshold_sigma)))
    return good


def _star_rows(res, group, suspect, sigma: float, threshold_sigma: float, shape) -> np.ndarray:
    """The stars (:data:`STAR_DTYPE`) of the good measurements inside the frame, with their flags."""
    good = _good_measurements(res, sigma, threshold_sigma)
    res, group, suspect = res[good], group[good], suspect[good]
    flags = np.zeros(res.shape[0], np.uint16)
    flags[res[:, K.COL_NSAT] > 0] |= FLAG_SATURATED
    flags[(res[:, K.COL_FLAGS].astype(int) & K.MEASURE_EDGE) > 0] |= FLAG_EDGE
    flags[group >= 0] |= FLAG_BLENDED
    flags[suspect] |= FLAG_SUSPECT
    stars = np.zeros(res.shape[0], STAR_DTYPE)
    for name, col in (("x_px", K.COL_X), ("y_px", K.COL_Y), ("sigma_x_px", K.COL_SIGMA_X),
                      ("sigma_y_px", K.COL_SIGMA_Y), ("flux", K.COL_FLUX), ("peak", K.COL_PEAK),
                      ("snr", K.COL_SNR), ("npix", K.COL_NPIX)):
        stars[name] = res[:, col]
    stars["fwhm_px"] = res[:, K.COL_SIGMA] * FWHM_PER_SIGMA
    stars["flags"] = flags
    # inside the frame only
    H, W = shape
    x, y = stars["x_px"], stars["y_px"]
    return stars[(x > -0.5) & (x < W - 0.5) & (y > -0.5) & (y < H - 0.5)]


def _defect_rows(arr, g: BackgroundCells, my, mx) -> np.ndarray:
    """Rows for ``keep_suspect`` of the pixels masked as defects before measuring (hot pixels,
    cosmic-ray hits, small saturated clusters): one row per connected group (8-connectivity),
    at its flux-weighted centre (origin 0), with FLAG_SUSPECT; ``flux`` = the group's sum above
    the local background, ``peak`` its brightest pixel, ``npix`` its pixels, no width, and a
    position σ of a uniform pixel (1/√12 px)."""
    my, mx = np.asarray(my, np.intp), np.asarray(mx, np.intp)
    if not my.size:
        return np.zeros(0, STAR_DTYPE)
    y0, x0 = int(my.min()), int(mx.min())
    box = np.zeros((int(my.max()) - y0 + 1, int(mx.max()) - x0 + 1), bool)
    box[my - y0, mx - x0] = True
    from scipy import ndimage   # (keep_suspect only; the import is slow)

    lab, n = ndimage.label(box, structure=np.ones((3, 3), bool))
    ly, lx = np.nonzero(lab)
    ids = lab[ly, lx]
    yy, xx = ly + y0, lx + x0
    val = np.nan_to_num(arr[yy, xx].astype(np.float64) - _bkg_at(g, yy, xx))
    w = np.maximum(val, 0.0) + 1e-9
    cnt = np.bincount(ids, minlength=n + 1)[1:]
    sw = np.bincount(ids, w, minlength=n + 1)[1:]
    out = np.zeros(n, STAR_DTYPE)
    out["x_px"] = np.bincount(ids, w * xx, minlength=n + 1)[1:] / sw
    out["y_px"] = np.bincount(ids, w * yy, minlength=n + 1)[1:] / sw
    out["sigma_x_px"] = out["sigma_y_px"] = 1.0 / math.sqrt(12.0)
    out["flux"] = np.bincount(ids, val, minlength=n + 1)[1:]
    peak = np.full(n + 1, -np.inf)
    np.maximum.at(peak, ids, val)
    out["peak"] = peak[1:]
    rms = np.bincount(ids, _cell_rms(g, yy, xx), minlength=n + 1)[1:] / cnt
    out["snr"] = out["flux"] / np.maximum(rms * np.sqrt(cnt), 1e-12)
    out["npix"] = cnt
    out["flags"] = FLAG_SUSPECT
    return out


def _redetect(arr, g: BackgroundCells, r, threshold_sigma, ys, xs, others, sus_idx, sat, gain, sigma, h):
    """Local detection and measurement around rejected artefacts (``sus_idx`` into ``ys``, ``xs``),
    with their pixels masked; a maximum within 1.5 px of one of the stars ``others`` (indices into
    ``ys``, ``xs``) is that star.

    Returns the measured rows (:func:`_measure`) of the star-like new objects.
    """
    fwhm = sigma * FWHM_PER_SIGMA
    R = 2 * r + 2 + int(math.ceil(fwhm))  # a maximum can be hidden ~ one box + the PSF away
    new_y, new_x, _, _, par, mfirst, mlast, my, mx = K.redetect_masked(
        arr, g.level, g.ycent, g.xcent, g.rms, g.cell, ys[sus_idx].astype(np.int64),
        xs[sus_idx].astype(np.int64), int(r), float(threshold_sigma), int(R),
        float(K.gaussian_sharpness(sigma)), float(K.gaussian_sharpness_diag(sigma)), float(gain), float(sat))
    empty = np.zeros((0, K.N_COLUMNS))
    if new_y.size == 0:
        return empty
    # not the maxima of stars measured already
    if others.size:
        d, _ = _kd_tree(np.column_stack([ys[others], xs[others]]).astype(float)).query(
            np.column_stack([new_y, new_x]).astype(float), distance_upper_bound=1.5)
        new = ~np.isfinite(d)
        new_y, new_x, par = new_y[new], new_x[new], par[new]
    if new_y.size == 0:
        return empty
    res2 = _measure(arr, g, new_y, new_x, np.full(new_y.size, -1), sat, gain, sigma, h,
                    masks=(mfirst[par], mlast[par], my, mx))
    sus2 = _suspect(res2, g, new_y, new_x, sigma, gain, threshold_sigma)
    width = res2[:, K.COL_SIGMA]
    starlike = ((res2[:, K.COL_STATUS] == K.STATUS_FIT) & (width > 0.6 * sigma) & (width < 1.6 * sigma) & ~sus2
                & (np.hypot(res2[:, K.COL_X] - new_x, res2[:, K.COL_Y] - new_y) < 1.5))
    return res2[starlike]


def _drop_duplicates(stars: np.ndarray, dist_px: float) -> np.ndarray:
    """Two maxima that converged on the same star: keep the brighter (stars are sorted by flux)."""
    if stars.size < 2:
        return stars
    pts = np.column_stack([stars["x_px"], stars["y_px"]])
    pairs = _kd_tree(pts).query_pairs(max(dist_px, 0.5), output_type="ndarray")
    if pairs.size == 0:
        return stars
    drop = np.zeros(stars.size, bool)
    for a, b in pairs[np.argsort(pairs.max(axis=1))]:
        lo, hi = min(a, b), max(a, b)
        if not drop[lo]:
            drop[hi] = True
    return stars[~drop]
