"""Numba kernels of :mod:`dzc.extract` (the hot loops).

All kernels read the frame in its own dtype (``uint16`` or ``float32``; other dtypes are converted
by :mod:`dzc.extract`), never make a float copy of the whole frame, and work either in one pass over
the rows (background grid, detection) or on small windows around candidates (measurement).

Pixel convention: ``data[y, x]``, origin 0 = centre of the first pixel.

Speed notes (measured on 4096 x 4096 frames): the steps are small ``@njit`` functions, called
per row, per cell or per candidate; a helper called per pixel gets whole arrays, never views made
for the call (``S, row index`` rather than ``S[row]``), and the NamedTuples of arrays passed
between the steps are unpacked into locals before the loops (a field read inside a hot loop
costs as much as the loop).  A loop over ``range(a, b)`` with a start of unknown sign does not
vectorise (numba's negative-index wraparound on every access): the hot loops over parts of a row
go through views indexed from 0 (``o = out[a:b]``, ``for i in range(b - a)``), and an int64 index
converted to float64 per pixel does not vectorise either (no AVX2 instruction): such offsets are
precomputed once per frame (:func:`_row_columns`).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

_SQRT2 = math.sqrt(2.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)
_SQRTPI = math.sqrt(math.pi)

from ._extract_consts import *  # noqa: F401,F403  (the columns and flags of measure's result)


# --------------------------------------------------------------------------------------------
# small helpers shared by the kernels
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _grow(a, n):
    """A copy of ``a`` twice as long, its first n values kept (an output array that is full)."""
    b = np.empty(2 * a.shape[0], a.dtype)
    b[:n] = a[:n]
    return b


@njit(cache=True, nogil=True)
def _cell_value(grid, cell, y, x):
    """Value of the cell holding pixel (y, x) (nearest cell: no interpolation)."""
    return grid[min(y // cell, grid.shape[0] - 1), min(x // cell, grid.shape[1] - 1)]


@njit(cache=True, nogil=True)
def _is_local_max(S, a, b, c, x):
    """``S[b, x]`` is a local maximum of the rows a, b, c (above, at, below) of S: strictly above
    the neighbours before it in scan order, at least equal to those after it (each plateau of
    equal values gives one maximum)."""
    v = S[b, x]
    return (v > S[a, x - 1] and v > S[a, x] and v > S[a, x + 1] and v > S[b, x - 1]
            and v >= S[b, x + 1] and v >= S[c, x - 1] and v >= S[c, x] and v >= S[c, x + 1])


# --------------------------------------------------------------------------------------------
# background: sigma-clipped medians on a coarse grid (subsampled), one pass over the frame
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _select(a, n, k):
    """k-th smallest of a[:n] (in place, Hoare quickselect)."""
    lo = 0
    hi = n - 1
    while hi > lo:
        pivot = a[(lo + hi) >> 1]
        i = lo
        j = hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                t = a[i]
                a[i] = a[j]
                a[j] = t
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return a[k]


@njit(cache=True, nogil=True)
def _median(a, n):
    """Median of a[:n] (reorders a)."""
    if n % 2 == 1:
        return _select(a, n, n // 2)
    hi = _select(a, n, n // 2)
    lo = a[0]
    for i in range(n // 2):  # the largest of the lower half
        if a[i] > lo:
            lo = a[i]
    return 0.5 * (lo + hi)


@njit(cache=True, nogil=True)
def _median_int(a, n, hist, scale):
    """Median of a[:n] (as :func:`_median`) for values that are integers once multiplied by scale.

    Counting in ``len(hist)`` unit bins from the smallest value (faster than a selection, no
    reordering of a); NaN when the median is beyond the last bin (the caller then selects).
    """
    lo = a[0] * scale
    for i in range(n):
        lo = min(lo, a[i] * scale)
    nb = hist.shape[0]
    for b in range(nb):
        hist[b] = 0
    over = 0
    for i in range(n):
        d = a[i] * scale - lo
        if d < nb:
            hist[int(d)] += 1
        else:
            over += 1
    k1 = (n - 1) // 2
    k2 = n // 2
    if n - over <= k2:
        return np.nan
    c = 0
    b1 = -1
    for b in range(nb):
        c += hist[b]
        if b1 < 0 and c > k1:
            b1 = b
        if c > k2:
            return (lo + 0.5 * (b1 + b)) / scale
    return np.nan


@njit(cache=True, nogil=True)
def _median_of(a, n, hist, scale, integral, work):
    """Median of a[:n] (a is not changed; ``work`` is scratch space)."""
    if integral:
        m = _median_int(a, n, hist, scale)
        if m == m:
            return m
    for i in range(n):
        work[i] = a[i]
    return _median(work, n)


@njit(cache=True, nogil=True)
def _sample_cell(data, y0, y1, x0, x1, step, buf, dbuf):
    """Every ``step``-th pixel of the cell rows y0..y1-1, columns x0..x1-1 (NaN skipped) into
    ``buf``, and its difference with the right-hand neighbour into ``dbuf``.

    Returns ``(n, nd, integral)``: how many of each, and whether all values are integers (16-bit
    data: medians by counting).
    """
    W = data.shape[1]
    off = step // 2
    n = 0
    nd = 0
    integral = True
    for y in range(y0 + min(off, y1 - y0 - 1), y1, step):
        for x in range(x0 + min(off, x1 - x0 - 1), x1, step):
            v = np.float64(data[y, x])
            if v == v:
                integral = integral and (v == math.floor(v)) and abs(v) < 1e15
                buf[n] = v
                n += 1
                if x + 1 < W:  # difference with the right-hand neighbour: noise without gradient
                    v2 = np.float64(data[y, x + 1])
                    if v2 == v2:
                        dbuf[nd] = v - v2
                        nd += 1
    return n, nd, integral


@njit(cache=True, nogil=True)
def _difference_noise(dbuf, nd, hist, integral, work):
    """Pixel noise from the neighbour differences dbuf[:nd] (robust MAD / sqrt 2; 0 with fewer
    than 8): a gradient inside the cell does not inflate it.  Overwrites dbuf."""
    if nd < 8:
        return 0.0
    dmed = _median_of(dbuf, nd, hist, 1.0, integral, work)
    for i in range(nd):
        dbuf[i] = abs(dbuf[i] - dmed)
    return 1.4826 * _median_of(dbuf, nd, hist, 2.0, integral, work) / math.sqrt(2.0)


@njit(cache=True, nogil=True)
def _start_sigma(buf, n, med, dsig, work):
    """A robust sigma to start the clipping: the pixel noise ``dsig``, else the median absolute
    deviation about ``med``, else (quantised, very flat data) the plain rms."""
    sig = dsig
    if sig <= 0.0:
        for i in range(n):
            work[i] = abs(buf[i] - med)
        sig = 1.4826 * _median(work, n)
    if sig <= 0.0:  # quantised, very flat data: fall back to the plain rms
        s2 = 0.0
        for i in range(n):
            s2 += (buf[i] - med) ** 2
        sig = math.sqrt(s2 / n)
    return sig


@njit(cache=True, nogil=True)
def _clip_iterate(buf, n, centre, sig):
    """Clip buf[:n] at +-3 sigma about the centre, iterate (mean/std only) to convergence.
    Returns ``(centre, sigma)``."""
    lastm = -1
    for _ in range(10):
        lo = centre - 3.0 * sig
        hi = centre + 3.0 * sig
        m = 0
        s1 = 0.0
        s2 = 0.0
        for i in range(n):
            v = buf[i]
            if v >= lo and v <= hi:
                m += 1
                s1 += v
                s2 += v * v
        if m < 5:
            break
        mean = s1 / m
        var = max(s2 / m - mean * mean, 0.0)
        sig_new = math.sqrt(var) / 0.9866  # std of a normal clipped at +-3 sigma
        if sig_new > 0.0:
            sig = sig_new
        centre = mean
        if m == lastm:
            break
        lastm = m
    return centre, sig


@njit(cache=True, nogil=True)
def _clipped_median(buf, n, centre, sig, med, hist, integral, work, work2):
    """Median of the values of buf[:n] within +-3 sigma of the centre (``med`` when fewer than 5)."""
    lo = centre - 3.0 * sig
    hi = centre + 3.0 * sig
    m = 0
    for i in range(n):
        v = buf[i]
        if v >= lo and v <= hi:
            work[m] = v
            m += 1
    if m >= 5:
        return _median_of(work, m, hist, 1.0, integral, work2)
    return med


@njit(cache=True, nogil=True)
def _grid_cell(data, cj, ci, cell, step, level, rms, nvalid, buf, work, dbuf, work2, hist):
    """:func:`background_grid`'s statistics of cell (cj, ci) into ``level``, ``rms``, ``nvalid``."""
    H, W = data.shape
    y0 = cj * cell
    y1 = min(H, y0 + cell)
    x0 = ci * cell
    x1 = min(W, x0 + cell)
    n, nd, integral = _sample_cell(data, y0, y1, x0, x1, step, buf, dbuf)
    nvalid[cj, ci] = n
    level[cj, ci] = np.nan
    rms[cj, ci] = np.nan
    if n < 8:
        return
    dsig = _difference_noise(dbuf, nd, hist, integral, work2)
    # start: median and a robust sigma; clip at +-3 sigma; final: median of the clipped sample
    med = _median_of(buf, n, hist, 1.0, integral, work)
    sig = _start_sigma(buf, n, med, dsig, work)
    centre, sig = _clip_iterate(buf, n, med, sig)
    level[cj, ci] = _clipped_median(buf, n, centre, sig, med, hist, integral, work, work2)
    rms[cj, ci] = dsig if dsig > 0.3 * sig else sig


@njit(cache=True, nogil=True)
def background_grid(data, cell, step):
    """Sigma-clipped median and clipped rms of each ``cell`` x ``cell`` block.

    Samples every ``step``-th pixel in both directions; NaNs are skipped.  Returns
    ``(level, rms, nvalid)`` grids of shape ``(ceil(H/cell), ceil(W/cell))``; cells without
    enough samples get NaN.  The rms is the pixel noise from neighbour differences (a gradient
    inside the cell does not inflate it), the clipped rms when that is much larger (quantised data).
    """
    H, W = data.shape
    ny = (H + cell - 1) // cell
    nx = (W + cell - 1) // cell
    level = np.full((ny, nx), np.nan)
    rms = np.full((ny, nx), np.nan)
    nvalid = np.zeros((ny, nx), np.int32)
    todo = np.ones((ny, nx), np.bool_)
    background_grid_update(data, cell, step, todo, level, rms, nvalid)
    return level, rms, nvalid


@njit(cache=True, nogil=True)
def background_grid_update(data, cell, step, todo, level, rms, nvalid):
    """:func:`background_grid` of the cells where ``todo`` is True only, into the grids ``level``,
    ``rms``, ``nvalid`` (the others are left as they are): the grids of a frame of which only
    those cells' samples changed, at a fraction of the cost."""
    ny, nx = todo.shape
    buf = np.empty(((cell + step - 1) // step) ** 2 + 4, np.float64)
    work = np.empty_like(buf)
    dbuf = np.empty_like(buf)
    work2 = np.empty_like(buf)
    hist = np.zeros(1024, np.int64)
    for cj in range(ny):
        for ci in range(nx):
            if todo[cj, ci]:
                _grid_cell(data, cj, ci, cell, step, level, rms, nvalid, buf, work, dbuf, work2, hist)


@njit(cache=True, nogil=True)
def _row_weights(y, centres):
    """Index j and weight t of row/column coordinate y between grid centres j, j+1."""
    n = centres.shape[0]
    if n == 1:
        return 0, 0.0
    # centres are regular (spacing = cell) except the last, partial cell: guess, then correct
    step = centres[1] - centres[0]
    j = int((y - centres[0]) / step)
    j = min(max(j, 0), n - 2)
    while j > 0 and y < centres[j]:
        j -= 1
    while j < n - 2 and y >= centres[j + 1]:
        j += 1
    t = (y - centres[j]) / (centres[j + 1] - centres[j])
    return j, t


@njit(cache=True, nogil=True)
def _grid_row(grid, j, t, out, o):
    """The grid interpolated to one row (weight t between its rows j and j + 1) at the cell-centre
    columns: ``out[o + i]`` for column i."""
    if grid.shape[0] == 1:
        for i in range(grid.shape[1]):
            out[o + i] = grid[0, i]
    else:
        for i in range(grid.shape[1]):
            out[o + i] = grid[j, i] * (1.0 - t) + grid[j + 1, i] * t


class _RowColumns(NamedTuple):
    """The column layout of :func:`_bkg_row` (the same for every row; :func:`_row_columns`)."""

    dx: np.ndarray      # per column x: ``x - xcent[k]`` of its segment k (float64)
    start: np.ndarray   # segment k covers the columns start[k] .. start[k + 1] - 1


@njit(cache=True, nogil=True)
def _row_columns(W, xcent):
    """:class:`_RowColumns` of a row of W pixels between the cell-centre columns ``xcent``."""
    nx = xcent.shape[0]
    dx = np.zeros(W, np.float64)
    start = np.zeros(max(nx, 2), np.int64)
    start[start.shape[0] - 1] = W
    for k in range(nx - 1):
        xa = 0 if k == 0 else min(W, int(math.ceil(xcent[k])))
        xb = W if k == nx - 2 else min(W, int(math.ceil(xcent[k + 1])))
        start[k] = xa
        for x in range(xa, xb):
            dx[x] = np.float64(x) - xcent[k]
    return _RowColumns(dx, start)


@njit(cache=True, nogil=True)
def _bkg_row(grid, ycent, xcent, y, W, out, rc):
    """Bilinear interpolation (linear extrapolation beyond the outer centres) of one row into
    ``out[:W]`` (``out[W:]``: the grid at the cell-centre columns); ``rc``: :func:`_row_columns`.

    Piecewise linear between column centres, ``ga + slope * (x - xcent[k])`` with ``x - xcent[k]``
    precomputed (an int64 -> float64 conversion per pixel does not vectorise); each segment is
    filled through views indexed from 0 (a loop index of unknown sign does not vectorise either:
    the negative-index wraparound)."""
    nx = grid.shape[1]
    j, t = _row_weights(y, ycent)
    _grid_row(grid, j, t, out, W)
    if nx == 1:
        for x in range(W):
            out[x] = out[W]
        return
    dxa = rc.dx
    start = rc.start
    for k in range(nx - 1):
        ga = out[W + k]
        slope = (out[W + k + 1] - ga) / (xcent[k + 1] - xcent[k])
        xa = start[k]
        xb = max(xa, start[k + 1])
        o = out[xa:xb]
        d = dxa[xa:xb]
        for i in range(xb - xa):
            o[i] = ga + slope * d[i]


@njit(cache=True, nogil=True)
def background_map(shape, grid, ycent, xcent):
    """The background at every pixel (float32 frame of ``shape``)."""
    H, W = shape
    out = np.empty((H, W), np.float32)
    row = np.empty(W + grid.shape[1], np.float64)
    rc = _row_columns(W, xcent)
    for y in range(H):
        _bkg_row(grid, ycent, xcent, y, W, row, rc)
        o = out[y]
        for x in range(W):
            o[x] = row[x]
    return out


@njit(cache=True, nogil=True)
def _bilinear(grid, j, t, i, u):
    """The grid between cell centres (j, i) and (j + 1, i + 1), weights t along the rows and u
    along the columns (a grid of one row or column: along the other axis only)."""
    ny, nx = grid.shape
    if ny == 1:
        if nx == 1:
            return grid[0, 0]
        return grid[0, i] * (1.0 - u) + grid[0, i + 1] * u
    if nx == 1:
        return grid[j, 0] * (1.0 - t) + grid[j + 1, 0] * t
    a = grid[j, i] * (1.0 - u) + grid[j, i + 1] * u
    b = grid[j + 1, i] * (1.0 - u) + grid[j + 1, i + 1] * u
    return a * (1.0 - t) + b * t


@njit(cache=True, nogil=True)
def bkg_at(grid, ycent, xcent, y, x):
    """Background (bilinear between cell centres) at one pixel."""
    j, t = _row_weights(y, ycent)
    i, u = _row_weights(x, xcent)
    return _bilinear(grid, j, t, i, u)


@njit(cache=True, nogil=True)
def bkg_at_points(grid, ycent, xcent, ys, xs):
    """:func:`bkg_at` at many pixels (float64 array)."""
    out = np.empty(ys.shape[0])
    for k in range(ys.shape[0]):
        out[k] = bkg_at(grid, ycent, xcent, np.float64(ys[k]), np.float64(xs[k]))
    return out


@njit(cache=True, nogil=True)
def fill_nan_background(data, grid, ycent, xcent, out):
    """``out`` (the shape and dtype of ``data``) = ``data`` with each NaN pixel replaced by the
    background there (:func:`bkg_at`, in ``out``'s dtype); returns how many were NaN.  One pass
    over the frame: a row is copied, and read again pixel by pixel only when it holds a NaN (an
    integer "or" of ``v != v``: it vectorises, where a float sum would not without fast-math)."""
    H, W = data.shape
    n = 0
    for y in range(H):
        row = data[y]
        o = out[y]
        m = 0
        for x in range(W):
            v = row[x]
            o[x] = v
            m |= v != v
        if m:
            for x in range(W):
                if row[x] != row[x]:
                    o[x] = bkg_at(grid, ycent, xcent, np.float64(y), np.float64(x))
                    n += 1
    return n


@njit(cache=True, nogil=True)
def _window_background(grid, ycent, xcent, y0, x0, ny, nx, B, bxi, bxu):
    """:func:`bkg_at` at the pixels of the window from (y0, x0), ny x nx: ``B[j, i]`` (the column
    weights computed once, in ``bxi``, ``bxu``)."""
    for i in range(nx):
        bxi[i], bxu[i] = _row_weights(np.float64(x0 + i), xcent)
    for j in range(ny):
        rj, rt = _row_weights(np.float64(y0 + j), ycent)
        for i in range(nx):
            B[j, i] = _bilinear(grid, rj, rt, bxi[i], bxu[i])


# --------------------------------------------------------------------------------------------
# detection: one pass, box matched filter on the background-subtracted frame, local maxima
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _push(outy, outx, outs, outz, nout, y, x, v, z):
    """Append a candidate to the output arrays (doubled when full); returns the arrays."""
    if nout == outy.shape[0]:
        outy, outx, outs, outz = _grow(outy, nout), _grow(outx, nout), _grow(outs, nout), _grow(outz, nout)
    outy[nout] = y
    outx[nout] = x
    outs[nout] = v
    outz[nout] = z
    return outy, outx, outs, outz


@njit(cache=True, nogil=True)
def _row_at(gr, xcent, x):
    """Value at column x of the piecewise-linear row through the cell-centre values gr (as _bkg_row)."""
    nx = gr.shape[0]
    if nx == 1:
        return gr[0]
    k, t = _row_weights(np.float64(x), xcent)
    return gr[k] + (gr[k + 1] - gr[k]) * t


@njit(cache=True, nogil=True)
def _update_column_sums(col, data, y, n):
    """Add row y to the running column sums ``col``, remove row y - n."""
    row = data[y]
    for x in range(col.shape[0]):
        col[x] += row[x]
    if y >= n:
        old = data[y - n]
        for x in range(col.shape[0]):
            col[x] -= old[x]


@njit(cache=True, nogil=True)
def _box_sums(col, r, s_lo, S, b):
    """The (2r+1)-wide sums of the column sums (the box sums of one row) into row b of S;
    ``s_lo`` ("no box") within r of the ends."""
    W = col.shape[0]
    out = S[b]
    n = 2 * r + 1
    for x in range(r):
        out[x] = s_lo
        out[W - 1 - x] = s_lo
    if r == 1:
        for x in range(1, W - 1):
            out[x] = col[x - 1] + col[x] + col[x + 1]
    else:
        # column by column of the box, added in the same order as a sum per pixel (the same
        # floats): through views indexed from 0, which vectorise
        m = max(0, W - 2 * r)
        o = out[r:r + m]
        c0 = col[:m]
        for i in range(m):
            o[i] = c0[i]
        for q in range(1, n):
            c = col[q:q + m]
            for i in range(m):
                o[i] += c[i]


class _CellColumns(NamedTuple):
    """Per background cell of a row, where :func:`_row_at` reads its first and last column (the
    same for every row): segments ``k0``, ``k1`` and weights ``t0``, ``t1``."""

    k0: np.ndarray
    t0: np.ndarray
    k1: np.ndarray
    t1: np.ndarray


@njit(cache=True, nogil=True)
def _cell_columns(xcent, cell, W, ncell):
    """:class:`_CellColumns` of the ``ncell`` cells of a row of W pixels."""
    k0 = np.zeros(ncell, np.int64)
    k1 = np.zeros(ncell, np.int64)
    t0 = np.zeros(ncell)
    t1 = np.zeros(ncell)
    if xcent.shape[0] > 1:
        for ci in range(ncell):
            x0 = ci * cell
            x1 = min(W, x0 + cell) - 1
            k0[ci], t0[ci] = _row_weights(np.float64(x0), xcent)
            k1[ci], t1[ci] = _row_weights(np.float64(x1), xcent)
    return _CellColumns(k0, t0, k1, t1)


@njit(cache=True, nogil=True)
def _cell_thresholds(gr, cc, noise, cj, r, k_sigma, out):
    """Per background cell of a row the lowest threshold of the box sum, ``n^2 b_min + k n rms``.

    The background is linear between cell centres, so its minimum over a cell is at the cell's
    ends or centre (the ends: :func:`_row_at` with the segments and weights ``cc`` of
    :func:`_cell_columns`).
    """
    n = 2 * r + 1
    nn = float(n * n)
    ngx = gr.shape[0]
    k0, t0, k1, t1 = cc
    for ci in range(out.shape[0]):
        if ngx == 1:
            bmin = gr[0]
        else:
            a = k0[ci]
            b = k1[ci]
            bmin = min(gr[a] + (gr[a + 1] - gr[a]) * t0[ci], gr[b] + (gr[b + 1] - gr[b]) * t1[ci])
        if ci < ngx:
            bmin = min(bmin, gr[ci])
        out[ci] = nn * bmin + k_sigma * n * noise[cj, min(ci, noise.shape[1] - 1)]


@njit(cache=True, nogil=True)
def _row_maxima(S, a, b, c, xa, xb, thr, out):
    """Columns xa..xb-1 where row b of S is above ``thr`` and a local maximum (rows a, c: the
    rows above and below), into out; returns how many."""
    nm = 0
    for x in range(xa, xb):
        if np.float64(S[b, x]) > thr and _is_local_max(S, a, b, c, x):
            out[nm] = x
            nm += 1
    return nm


@njit(cache=True, nogil=True)
def _row_candidates(S, ym, gr, xcent, tl, noise, cj, cell, r, k_sigma, rowx, found, nout):
    """The candidates of row ym (its box sums in row ym % 3 of S, the rows before and after it in
    the other two): local maxima above ``n^2 b + k n rms``.

    Per background cell the largest box sum is compared first with the cell's lowest threshold
    ``tl``: only the rare cells that pass are searched pixel by pixel.  ``found`` = (rows, columns,
    box sums above the background, significance) with ``nout`` filled; returns (found, nout).
    """
    W = S.shape[1]
    a, b, c = (ym - 1) % 3, ym % 3, (ym + 1) % 3
    s1 = S[b]
    n = 2 * r + 1
    nn = float(n * n)
    outy, outx, outs, outz = found
    for ci in range(tl.shape[0]):
        xa = max(1, ci * cell)
        xb = min(W - 1, ci * cell + cell)
        if xb <= xa:
            continue
        seg = s1[xa:xb]   # (a view indexed from 0: the maximum vectorises)
        m = seg[0]
        for i in range(xb - xa):
            m = max(m, seg[i])
        thr = tl[ci]
        if not (np.float64(m) > thr):
            continue
        # (maxima to a row buffer first: no array reallocation inside the loop)
        nm = _row_maxima(S, a, b, c, xa, xb, thr, rowx)
        nzr = n * noise[cj, min(ci, noise.shape[1] - 1)]
        for q in range(nm):
            x = rowx[q]
            bkg = nn * _row_at(gr, xcent, x)
            fv = np.float64(s1[x])
            if fv > bkg + k_sigma * nzr:
                outy, outx, outs, outz = _push(outy, outx, outs, outz, nout, ym, x, fv - bkg, (fv - bkg) / nzr)
                nout += 1
    return (outy, outx, outs, outz), nout


@njit(cache=True, nogil=True)
def detect(data, grid, ycent, xcent, noise, cell, r, k_sigma, cap, col, S, s_lo):
    """Local maxima of the (2r+1)^2 box sum of ``data - background`` above ``k_sigma`` times its noise.

    One pass over the rows.  The box sum is taken on the raw values (running column sums) and
    compared with ``n^2 b + k n rms``: the box sum of the bilinear background is ``n^2`` times its
    value at the box centre.  Per row and background cell the largest box sum is compared first
    with the cell's lowest threshold (the background is linear between cell centres, so its
    minimum over a cell is at the cell's ends or centre): only the rare cells that pass are
    searched pixel by pixel.  Each plateau of equal values gives one maximum (strict ``>``
    against earlier neighbours in scan order, ``>=`` against later ones).  Nothing is detected
    within r pixels of the border.

    ``col`` (W,) and ``S`` (3, W) are work arrays from the caller: int32 for 16-bit data (exact,
    vectorised integer sums), float64 otherwise; ``s_lo`` is the lowest value of that dtype ("no
    box here").

    The frame must not hold NaNs (they would poison the running sums): :mod:`dzc.extract` replaces
    them by the background first.

    Returns ``(ys, xs, S, z)``: candidate rows, columns, box sums above the background and their
    significance (sigma).
    """
    H, W = data.shape
    n = 2 * r + 1
    col[:] = 0
    S[:] = s_lo
    gr = np.empty(grid.shape[1], np.float64)
    tl = np.empty((W + cell - 1) // cell, np.float64)
    cc = _cell_columns(xcent, cell, W, tl.shape[0])
    rowx = np.empty(cell + 1, np.int64)
    found = (np.empty(cap, np.int32), np.empty(cap, np.int32), np.empty(cap, np.float32), np.empty(cap, np.float32))
    nout = 0
    for y in range(H + r + 1):
        if y < H:  # add row y to the column sums, remove row y - n
            _update_column_sums(col, data, y, n)
        yc = y - r  # centre row of the box that ends at row y
        if yc >= 0 and yc < H:
            if yc >= r and yc < H - r:
                _box_sums(col, r, s_lo, S, yc % 3)
            else:
                S[yc % 3, :] = s_lo
        # local maxima of row ym = yc - 1 (rows yc - 2, yc - 1, yc are complete)
        ym = yc - 1
        if ym >= max(1, r) and ym < H - max(1, r):
            # background of this row at the cell centres, lowest threshold per cell
            j, t = _row_weights(np.float64(ym), ycent)
            _grid_row(grid, j, t, gr, 0)
            cj = min(ym // cell, noise.shape[0] - 1)
            _cell_thresholds(gr, cc, noise, cj, r, k_sigma, tl)
            found, nout = _row_candidates(S, ym, gr, xcent, tl, noise, cj, cell, r, k_sigma, rowx, found, nout)
    outy, outx, outs, outz = found
    return outy[:nout], outx[:nout], outs[:nout], outz[:nout]


@njit(cache=True, nogil=True)
def box_sum_at(data, grid, ycent, xcent, y, x, r):
    """The detection statistic (box sum of data - background) at one pixel (NaN counts 0)."""
    H, W = data.shape
    s = 0.0
    for yy in range(max(0, y - r), min(H, y + r + 1)):
        for xx in range(max(0, x - r), min(W, x + r + 1)):
            v = np.float64(data[yy, xx])
            if v == v:
                s += v - bkg_at(grid, ycent, xcent, yy, xx)
    return s


@njit(cache=True, nogil=True)
def saddle_dips(data, grid, ycent, xcent, r, ya, xa, yb, xb):
    """Minimum of the detection statistic along the straight lines between pairs of peaks."""
    m = ya.shape[0]
    out = np.empty(m, np.float64)
    for k in range(m):
        dy = yb[k] - ya[k]
        dx = xb[k] - xa[k]
        steps = max(abs(dy), abs(dx))
        lo = np.inf
        for s in range(1, steps):
            yy = int(round(ya[k] + dy * s / steps))
            xx = int(round(xa[k] + dx * s / steps))
            v = box_sum_at(data, grid, ycent, xcent, yy, xx, r)
            if v < lo:
                lo = v
        out[k] = lo
    return out


# --------------------------------------------------------------------------------------------
# measurement: pixel-integrated Gaussian fit (weighted least squares) on a small window
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _profile(lo, n, c, s, E, dEc, dEs):
    """Pixel-integrated 1-D Gaussian of centre c and sigma s at pixels lo..lo+n-1, and derivatives."""
    k = 1.0 / (_SQRT2 * s)
    # pixel edges are shared by neighbours: one erf and one exp per edge
    um = (lo - 0.5 - c) * k
    em = math.exp(-um * um)
    fm = math.erf(um)
    for i in range(n):
        up = (lo + i + 0.5 - c) * k
        ep = math.exp(-up * up)
        fp = math.erf(up)
        E[i] = 0.5 * (fp - fm)
        dEc[i] = -(ep - em) / (_SQRT2PI * s)
        dEs[i] = -(up * ep - um * em) / (_SQRTPI * s)
        um = up
        em = ep
        fm = fp


@njit(cache=True, nogil=True)
def _chol_solve(A, b, m):
    """Solve A x = b for a small symmetric positive-definite A (m x m); None if not SPD."""
    L = np.zeros((m, m))
    for i in range(m):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if s <= 0.0:
                    return False, b
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    x = b.copy()
    for i in range(m):
        s = x[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(m - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, m):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return True, x


@njit(cache=True, nogil=True)
def _inv_diag(A, m):
    """Diagonal of the inverse of a small SPD matrix (via solves with unit vectors)."""
    d = np.full(m, np.nan)
    for i in range(m):
        e = np.zeros(m)
        e[i] = 1.0
        ok, x = _chol_solve(A, e, m)
        if not ok:
            return d
        d[i] = x[i]
    return d


@njit(cache=True, nogil=True)
def _normal_equations(V, Wt, ny, nx, F, Ex, Ey, dEx, dEy, sEx, sEy, var0, inv_gain, A, g):
    """Weighted normal equations of the Gaussian fit (x, y, F, sigma): A (4 x 4, full), g; returns chi^2, n.

    Scalar accumulators (kept in registers: the arrays would be stored at every pixel).
    """
    a00 = a10 = a11 = a20 = a21 = a22 = a30 = a31 = a32 = a33 = 0.0
    g0 = g1 = g2 = g3 = 0.0
    chi2 = 0.0
    nused = 0
    for j in range(ny):
        ey = Ey[j]
        dey = dEy[j]
        sey = sEy[j]
        for i in range(nx):
            if Wt[j, i] == 0.0:
                continue
            m = F * Ex[i] * ey
            w = 1.0 / (var0 + max(m, 0.0) * inv_gain)
            res = V[j, i] - m
            j0 = F * dEx[i] * ey
            j1 = F * Ex[i] * dey
            j2 = Ex[i] * ey
            j3 = F * (sEx[i] * ey + Ex[i] * sey)
            chi2 += w * res * res
            nused += 1
            g0 += w * j0 * res
            g1 += w * j1 * res
            g2 += w * j2 * res
            g3 += w * j3 * res
            a00 += w * j0 * j0
            a10 += w * j1 * j0
            a11 += w * j1 * j1
            a20 += w * j2 * j0
            a21 += w * j2 * j1
            a22 += w * j2 * j2
            a30 += w * j3 * j0
            a31 += w * j3 * j1
            a32 += w * j3 * j2
            a33 += w * j3 * j3
    A[0, 0] = a00
    A[1, 0] = A[0, 1] = a10
    A[1, 1] = a11
    A[2, 0] = A[0, 2] = a20
    A[2, 1] = A[1, 2] = a21
    A[2, 2] = a22
    A[3, 0] = A[0, 3] = a30
    A[3, 1] = A[1, 3] = a31
    A[3, 2] = A[2, 3] = a32
    A[3, 3] = a33
    g[0] = g0
    g[1] = g1
    g[2] = g2
    g[3] = g3
    return chi2, nused


@njit(cache=True, nogil=True)
def _side_sharp(V, Wt, ja, ia, jb, ib, pv):
    """1 - (mean of the usable pixels of the two) / pv; NaN when neither is usable."""
    s = 0.0
    n = 0
    if Wt[ja, ia] > 0:
        s += V[ja, ia]
        n += 1
    if Wt[jb, ib] > 0:
        s += V[jb, ib]
        n += 1
    if n == 0:
        return np.nan
    return 1.0 - (s / n) / pv


#: largest half size of a measuring window (a saturated core widens it)
_HMAX = 40


class _Window(NamedTuple):
    """A candidate's measuring window: rows y0 .. y0 + ny - 1, columns x0 .. x0 + nx - 1."""

    y0: int
    x0: int
    ny: int
    nx: int
    h: int      # half size (the window is cut at the frame's edges)
    ext: int    # extent of the saturated core from the candidate (0: none)


class _Candidates(NamedTuple):
    """The candidates of :func:`measure`: positions, blended groups, artefact pixels."""

    y: np.ndarray       # rows
    x: np.ndarray       # columns
    gfirst: np.ndarray  # candidates gfirst[k] .. glast[k]-1 form k's blended group
    glast: np.ndarray
    mfirst: np.ndarray  # k's artefact pixels: (mky[q], mkx[q]) for q in mfirst[k] .. mlast[k]-1
    mlast: np.ndarray
    mky: np.ndarray
    mkx: np.ndarray


class _Pixels(NamedTuple):
    """What filling a window found (:func:`_window_pixels`)."""

    peak: float        # brightest usable pixel of the 3 x 3 around the candidate (-inf: none)
    nsat: int          # saturated pixels of the star's own core
    sat_x_sum: float   # sums of their columns and rows
    sat_y_sum: float
    nnan_core: int     # NaN pixels within 2 sqrt(2) sigma of the candidate


class _Work(NamedTuple):
    """Scratch arrays of :func:`measure` (one set, reused for each candidate)."""

    V: np.ndarray      # window: data - background (0 where not usable)
    Wt: np.ndarray     # 1 = the pixel is used in the fit, 0 = not
    B: np.ndarray      # background at the window's pixels
    Ex: np.ndarray     # pixel-integrated Gaussian profiles along x and y, their derivatives by the
    Ey: np.ndarray     # centre (dE) and by sigma (sE)
    dEx: np.ndarray
    dEy: np.ndarray
    sEx: np.ndarray
    sEy: np.ndarray
    A: np.ndarray      # normal equations A p = g of the fit (x, y, F, sigma)
    g: np.ndarray
    bxi: np.ndarray    # background weights of the window's columns
    bxu: np.ndarray


class _Fit(NamedTuple):
    """Result of :func:`_fit_gaussian`."""

    ok: bool
    x: float
    y: float
    flux: float
    sigma: float


@njit(cache=True, nogil=True)
def _new_work():
    """Scratch arrays for windows of half size up to :data:`_HMAX`."""
    nwin = 2 * _HMAX + 1
    return _Work(np.zeros((nwin, nwin)), np.zeros((nwin, nwin)), np.zeros((nwin, nwin)),
                 np.empty(nwin), np.empty(nwin), np.empty(nwin), np.empty(nwin), np.empty(nwin), np.empty(nwin),
                 np.zeros((4, 4)), np.zeros(4), np.zeros(nwin, np.int64), np.zeros(nwin))


@njit(cache=True, nogil=True)
def _measuring_window(data, yc, xc, sat, h_base):
    """The window of the candidate (yc, xc): half size ``h_base``, widened by the extent of a
    saturated core through the candidate (up to :data:`_HMAX`), cut at the frame's edges."""
    H, W = data.shape
    h = h_base
    ext = 0
    if data[yc, xc] >= sat:
        for d in range(1, _HMAX):
            if (xc + d < W and data[yc, xc + d] >= sat) or (xc - d >= 0 and data[yc, xc - d] >= sat) \
                    or (yc + d < H and data[yc + d, xc] >= sat) or (yc - d >= 0 and data[yc - d, xc] >= sat):
                ext = d
            else:
                break
        h = min(_HMAX, h_base + ext + 1)
    y0 = max(0, yc - h)
    y1 = min(H - 1, yc + h)
    x0 = max(0, xc - h)
    x1 = min(W - 1, xc + h)
    return _Window(y0, x0, y1 - y0 + 1, x1 - x0 + 1, h, ext)


@njit(cache=True, nogil=True)
def _is_artefact(mky, mkx, q0, q1, yy, xx):
    """Pixel (yy, xx) is one of the artefact pixels (mky[q], mkx[q]), q0 <= q < q1."""
    for q in range(q0, q1):
        if mky[q] == yy and mkx[q] == xx:
            return True
    return False


@njit(cache=True, nogil=True)
def _nearer_to_other(cy, cx, k, g0, g1, yy, xx):
    """Pixel (yy, xx) is nearer to another candidate of k's blended group (g0 .. g1-1) than to k."""
    d0 = (yy - cy[k]) ** 2 + (xx - cx[k]) ** 2
    for q in range(g0, g1):
        if q != k:
            if (yy - cy[q]) ** 2 + (xx - cx[q]) ** 2 < d0:
                return True
    return False


@njit(cache=True, nogil=True)
def _window_pixels(data, cand, k, win, sat, s0, V, Wt, B):
    """Fill candidate k's window: ``V`` = data - background ``B``, ``Wt`` = 1 for the pixels used.

    Not used: NaNs, saturated pixels, k's artefact pixels (they count as background: V = 0) and
    pixels nearer to another member of k's blended group (Voronoi split).  Returns :class:`_Pixels`.
    """
    cy, cx, gfirst, glast, mfirst, mlast, mky, mkx = cand   # (locals: no tuple access in the loops)
    y0, x0, ny, nx, _, ext = win
    yc = cy[k]
    xc = cx[k]
    q0 = mfirst[k]
    q1 = mlast[k]
    g0 = gfirst[k]
    g1 = glast[k]
    peak = -np.inf
    nsat = 0
    sxs = 0.0
    sys_ = 0.0
    nnan_core = 0
    for j in range(ny):
        yy = y0 + j
        for i in range(nx):
            xx = x0 + i
            v = np.float64(data[yy, xx])
            use = 1.0
            if v != v:
                V[j, i] = 0.0
                use = 0.0
                if (yy - yc) ** 2 + (xx - xc) ** 2 <= 4.0 * s0 * s0 * 2.0:
                    nnan_core += 1
            else:
                V[j, i] = v - B[j, i]
                if _is_artefact(mky, mkx, q0, q1, yy, xx):
                    V[j, i] = 0.0
                    use = 0.0
                    v = -np.inf  # not saturated, not the peak
                if v >= sat:
                    use = 0.0
                    # the star's own saturated core only (a hot pixel elsewhere in the
                    # window carries no weight but does not make the star saturated)
                    if abs(yy - yc) <= ext + 1 and abs(xx - xc) <= ext + 1:
                        nsat += 1
                        sxs += xx
                        sys_ += yy
            if g1 - g0 > 1 and use > 0.0 and _nearer_to_other(cy, cx, k, g0, g1, yy, xx):
                use = 0.0
            Wt[j, i] = use
            if v == v and v > -np.inf and V[j, i] > peak and abs(yy - yc) <= 1 and abs(xx - xc) <= 1:
                peak = V[j, i]
    return _Pixels(peak, nsat, sxs, sys_, nnan_core)


@njit(cache=True, nogil=True)
def _peak_sharpness(V, Wt, jc, ic, ny, nx):
    """Sharpness of the peak pixel along x and along y, the larger (1 for a single hot pixel), at
    the brightest usable pixel of the 3 x 3 around (jc, ic); NaN when none is positive."""
    sharp = np.nan
    jp = jc
    ip = ic
    pv = -np.inf
    for j in range(max(1, jc - 1), min(ny - 1, jc + 2)):
        for i in range(max(1, ic - 1), min(nx - 1, ic + 2)):
            if Wt[j, i] > 0 and V[j, i] > pv:
                pv = V[j, i]
                jp = j
                ip = i
    if pv > 0:
        # from the usable neighbours only (a masked neighbour is no evidence of sharpness)
        shx = _side_sharp(V, Wt, jp, ip - 1, jp, ip + 1, pv)
        shy = _side_sharp(V, Wt, jp - 1, ip, jp + 1, ip, pv)
        sharp = max(shx, shy) if shx == shx and shy == shy else (shx if shx == shx else shy)
    return sharp


@njit(cache=True, nogil=True)
def _moments_guess(V, jc, ic, ny, nx, xc, yc):
    """Initial guess (x, y, F) of the fit: 3x3 moments of the positive pixels about the candidate
    pixel (jc, ic) of the window."""
    sw = 0.0
    mx = 0.0
    my = 0.0
    for j in range(max(0, jc - 1), min(ny, jc + 2)):
        for i in range(max(0, ic - 1), min(nx, ic + 2)):
            v = V[j, i]
            if v > 0:
                sw += v
                mx += v * (i - ic)
                my += v * (j - jc)
    px = xc + (mx / sw if sw > 0 else 0.0)
    py = yc + (my / sw if sw > 0 else 0.0)
    return px, py, max(sw, 1e-3) / 0.6


@njit(cache=True, nogil=True)
def _damped_step(A, g, lam, F, s, s0):
    """Levenberg-damped Gauss-Newton step (x, y, F, sigma), limited: x, y by 1 px, F stays
    positive, sigma within 0.25 .. 4 s0 + 2 px.  Returns ``(ok, dx, dy, dF, ds)``."""
    Ad = A.copy()
    for a in range(4):
        Ad[a, a] *= 1.0 + lam
    ok, dp = _chol_solve(Ad, g, 4)
    if not ok:
        return False, 0.0, 0.0, 0.0, 0.0
    step_x = min(max(dp[0], -1.0), 1.0)
    step_y = min(max(dp[1], -1.0), 1.0)
    step_f = dp[2]
    step_s = dp[3]
    if F + step_f <= 0.0:
        step_f = -0.5 * F
    if s + step_s < 0.25:
        step_s = 0.5 * (0.25 - s) if s > 0.25 else 0.0
    if s + step_s > 4.0 * s0 + 2.0:
        step_s = 0.5 * (4.0 * s0 + 2.0 - s)
    return True, step_x, step_y, step_f, step_s


@njit(cache=True, nogil=True)
def _fit_gaussian(work, win, xc, yc, px, py, F, s0, var0, inv_gain):
    """Weighted least-squares fit of ``F * Ex(x) * Ey(y)`` (x, y, F, sigma free) to the window,
    Gauss-Newton with Levenberg damping from (px, py, F, s0).

    Returns :class:`_Fit`: the last parameters, ``ok`` when converged (in chi^2 or in the steps;
    or settled at the iteration limit far below any CRB).
    """
    y0, x0, ny, nx, h, _ = win
    V, Wt, _, Ex, Ey, dEx, dEy, sEx, sEy, A, g, _, _ = work
    s = s0
    ok_fit = False
    lam = 1e-3
    chi2_last = np.inf
    step_x = 0.0
    step_y = 0.0
    step_f = 0.0
    step_s = 0.0
    nused = 0
    for it in range(30):
        _profile(x0, nx, px, s, Ex, dEx, sEx)
        _profile(y0, ny, py, s, Ey, dEy, sEy)
        chi2, nused = _normal_equations(V, Wt, ny, nx, F, Ex, Ey, dEx, dEy, sEx, sEy, var0, inv_gain, A, g)
        if nused < 6:
            break
        if it > 0 and chi2 <= chi2_last and chi2_last - chi2 <= 1e-9 * chi2_last:
            ok_fit = True  # converged in chi^2
            break
        if it > 0 and chi2 > chi2_last * (1.0 + 1e-6):
            # the last step made it worse: undo it and damp harder
            px -= step_x
            py -= step_y
            F -= step_f
            s -= step_s
            lam *= 10.0
            if lam > 1e6:
                break
            chi2_last = np.inf
            continue
        chi2_last = chi2
        ok, dx, dy, df, ds = _damped_step(A, g, lam, F, s, s0)
        if not ok:
            break
        lam = max(lam * 0.3, 1e-6)
        step_x, step_y, step_f, step_s = dx, dy, df, ds
        px += step_x
        py += step_y
        F += step_f
        s += step_s
        if abs(px - xc) > h or abs(py - yc) > h:
            break
        if abs(step_x) < 2e-5 and abs(step_y) < 2e-5 and abs(step_s) < 1e-4 * s:
            ok_fit = True
            break
    if not ok_fit and nused >= 6 and abs(step_x) < 1e-3 and abs(step_y) < 1e-3 \
            and abs(px - xc) <= h and abs(py - yc) <= h and F > 0:
        ok_fit = True  # iteration limit, but settled to far below any CRB
    return _Fit(ok_fit, px, py, F, s)


@njit(cache=True, nogil=True)
def _store_fit(row, work, win, fit, var0, inv_gain):
    """The fit's x, y, flux, sigma and SNRs into ``row``, their uncertainties from the inverse
    Fisher matrix at the solution, scaled up by sqrt(reduced chi^2) when that exceeds 1.
    False (nothing stored) when the Fisher matrix is not usable."""
    F = fit.flux
    y0, x0, ny, nx, _, _ = win
    V, Wt, _, Ex, Ey, dEx, dEy, sEx, sEy, A, g, _, _ = work
    _profile(x0, nx, fit.x, fit.sigma, Ex, dEx, sEx)
    _profile(y0, ny, fit.y, fit.sigma, Ey, dEy, sEy)
    chi2, nused = _normal_equations(V, Wt, ny, nx, F, Ex, Ey, dEx, dEy, sEx, sEy, var0, inv_gain, A, g)
    d = _inv_diag(A, 4)
    scale = 1.0
    if nused > 4:
        red = chi2 / (nused - 4)
        if red > 1.0:
            scale = math.sqrt(red)
    if not (d[0] == d[0] and d[0] > 0 and d[1] > 0 and d[2] > 0):
        return False
    row[COL_X] = fit.x
    row[COL_Y] = fit.y
    row[COL_SIGMA_X] = math.sqrt(d[0]) * scale
    row[COL_SIGMA_Y] = math.sqrt(d[1]) * scale
    row[COL_FLUX] = F
    row[COL_SIGMA] = fit.sigma
    row[COL_SNR] = F / (math.sqrt(d[2]) * scale)
    d3 = _inv_diag(A, 3)  # flux error with the width fixed (x, y, F): the CRB's SNR
    if d3[2] == d3[2] and d3[2] > 0:
        row[COL_SNR_FIXED_WIDTH] = F / (math.sqrt(d3[2]) * scale)
    return True


@njit(cache=True, nogil=True)
def _fit_below_saturation(work, win, F, sat_above_bkg):
    """The fitted Gaussian (profiles in ``work``) stays below half the saturation level above the
    background: a flat, all-saturated core where the fit saw only the background around it."""
    Ex = work.Ex
    Ey = work.Ey
    exm = 0.0
    eym = 0.0
    for i in range(win.nx):
        exm = max(exm, Ex[i])
    for j in range(win.ny):
        eym = max(eym, Ey[j])
    return F * exm * eym < 0.5 * sat_above_bkg


@njit(cache=True, nogil=True)
def _store_saturated_core(row, V, win, pix, s0, var0, inv_gain):
    """All-saturated core: centre of the saturated pixels, flux = sum of the window, into ``row``."""
    nsat = pix.nsat
    ny = win.ny
    nx = win.nx
    row[COL_X] = pix.sat_x_sum / nsat
    row[COL_Y] = pix.sat_y_sum / nsat
    row[COL_SIGMA_X] = 0.5 / math.sqrt(nsat)
    row[COL_SIGMA_Y] = 0.5 / math.sqrt(nsat)
    tot = 0.0
    for j in range(ny):
        for i in range(nx):
            tot += V[j, i] if V[j, i] > 0 else 0.0
    row[COL_FLUX] = tot
    row[COL_SIGMA] = s0
    row[COL_SNR] = tot / math.sqrt(var0 * nx * ny + tot * inv_gain)


@njit(cache=True, nogil=True)
def _store_windowed_moments(row, V, Wt, win, xc, yc, wx, wy, s0, var0, inv_gain):
    """Windowed Gaussian moments (SExtractor/SEP 'winpos'), iterated from (wx, wy); when they
    converge, x, y, flux, sigma (s0) and SNR into ``row``.  Returns whether they converged."""
    y0, x0, ny, nx, h, _ = win
    conv = False
    for _ in range(20):
        sw = 0.0
        sx = 0.0
        syy = 0.0
        for j in range(ny):
            for i in range(nx):
                if Wt[j, i] == 0.0:
                    continue
                dx = x0 + i - wx
                dy = y0 + j - wy
                w = math.exp(-(dx * dx + dy * dy) / (2.0 * s0 * s0)) * V[j, i]
                sw += w
                sx += w * dx
                syy += w * dy
        if sw <= 0:
            break
        ddx = 2.0 * sx / sw
        ddy = 2.0 * syy / sw
        ddx = min(max(ddx, -1.0), 1.0)
        ddy = min(max(ddy, -1.0), 1.0)
        wx += ddx
        wy += ddy
        if abs(wx - xc) > h or abs(wy - yc) > h:
            break
        if abs(ddx) < 2e-4 and abs(ddy) < 2e-4:
            conv = True
            break
    if not conv:
        return False
    tot = 0.0
    for j in range(ny):
        for i in range(nx):
            if Wt[j, i] > 0:
                tot += V[j, i]
    # approximate uncertainty: sigma_psf / snr
    sn = tot / math.sqrt(var0 * nx * ny + max(tot, 0.0) * inv_gain)
    row[COL_X] = wx
    row[COL_Y] = wy
    row[COL_SIGMA_X] = s0 * math.sqrt(2.0) / max(sn, 1e-3)
    row[COL_SIGMA_Y] = row[COL_SIGMA_X]
    row[COL_FLUX] = tot
    row[COL_SIGMA] = s0
    row[COL_SNR] = sn
    return True


@njit(cache=True, nogil=True)
def _count_above(V, ny, nx, level):
    """Pixels of the window above ``level``."""
    npix = 0
    for j in range(ny):
        for i in range(nx):
            if V[j, i] > level:
                npix += 1
    return npix


@njit(cache=True, nogil=True)
def _measure_candidate(row, work, win, pix, xc, yc, sat_above_bkg, s0, rms, inv_gain):
    """Measure one candidate on its filled window (``work``, :class:`_Pixels` ``pix``) into ``row``:
    the Gaussian fit, else the centre of the saturated core, else windowed moments.  Returns the
    status (STATUS_*)."""
    var0 = rms * rms
    jc = yc - win.y0
    ic = xc - win.x0
    row[COL_SHARP] = _peak_sharpness(work.V, work.Wt, jc, ic, win.ny, win.nx)
    px, py, F = _moments_guess(work.V, jc, ic, win.ny, win.nx, xc, yc)
    fit = _fit_gaussian(work, win, xc, yc, px, py, F, s0, var0, inv_gain)
    status = STATUS_FAILED
    if fit.ok and _store_fit(row, work, win, fit, var0, inv_gain):
        status = STATUS_FIT
    if status == STATUS_FIT and pix.nsat > 0 and _fit_below_saturation(work, win, fit.flux, sat_above_bkg):
        # the fitted Gaussian must reach the saturation level where the pixels are saturated;
        # otherwise (a flat, all-saturated core) the fit saw only the background around it
        status = STATUS_FAILED
    if status != STATUS_FIT and pix.nsat > 0:
        _store_saturated_core(row, work.V, win, pix, s0, var0, inv_gain)
        status = STATUS_SATURATED
    if status == STATUS_FAILED and _store_windowed_moments(row, work.V, work.Wt, win, xc, yc, fit.x, fit.y,
                                                           s0, var0, inv_gain):
        status = STATUS_MOMENTS
    return status


@njit(cache=True, nogil=True)
def measure(data, grid, ycent, xcent, noise, cell, cy, cx, gfirst, glast, sat, gain, s0, h_base,
            edge_px, mfirst, mlast, mky, mkx):
    """Measure each candidate (cy, cx) on a window around it.

    Candidates ``gfirst[k] .. glast[k]-1`` form k's blended group (contiguous in the arrays); a
    pixel of the window is used for candidate k only if it is nearer to k than to any other
    candidate of its group (Voronoi split).  Saturated pixels (>= ``sat``) and NaNs carry no weight in the fit.
    Pixels ``(mky[q], mkx[q])`` for ``q`` in ``mfirst[k] .. mlast[k]-1`` (artefacts: hot pixels, cosmic-ray
    tracks) count as background with no weight for candidate k.

    Fit: ``M = F * Ex(x) * Ey(y)`` (pixel-integrated circular Gaussian, free x, y, F, sigma)
    to ``data - background`` with weights ``1 / (rms^2 + max(M, 0)/gain)``, Gauss-Newton with
    Levenberg damping; uncertainties from the inverse Fisher matrix, scaled up by
    sqrt(reduced chi^2) when that exceeds 1.

    Returns a float64 array (N, :data:`N_COLUMNS`), columns ``COL_*``: x, y, sx, sy, flux, peak,
    sigma, snr, npix, status (STATUS_*: fit, moments fallback, saturated-core centroid, failed),
    sharp, nsat, bit flags (MEASURE_EDGE) and the SNR of the flux for a width fixed at the
    fitted one (x, y, flux free: the Cramer-Rao bound's SNR; NaN unless STATUS_FIT).
    """
    H, W = data.shape
    N = cy.shape[0]
    out = np.full((N, N_COLUMNS), np.nan)
    work = _new_work()
    cand = _Candidates(cy, cx, gfirst, glast, mfirst, mlast, mky, mkx)
    inv_gain = 0.0 if gain <= 0.0 else 1.0 / gain
    for k in range(N):
        yc = cy[k]
        xc = cx[k]
        win = _measuring_window(data, yc, xc, sat, h_base)
        _window_background(grid, ycent, xcent, win.y0, win.x0, win.ny, win.nx, work.B, work.bxi, work.bxu)
        pix = _window_pixels(data, cand, k, win, sat, s0, work.V, work.Wt, work.B)
        rms = _cell_value(noise, cell, yc, xc)
        row = out[k]
        status = _measure_candidate(row, work, win, pix, xc, yc, sat - bkg_at(grid, ycent, xcent, yc, xc),
                                    s0, rms, inv_gain)
        flags = 0
        if yc < edge_px or xc < edge_px or yc > H - 1 - edge_px or xc > W - 1 - edge_px or pix.nnan_core > 0:
            flags |= MEASURE_EDGE
        row[COL_PEAK] = pix.peak if pix.peak > -np.inf else np.nan
        row[COL_NPIX] = _count_above(work.V, win.ny, win.nx, 3.0 * rms)
        row[COL_STATUS] = status
        row[COL_NSAT] = pix.nsat
        row[COL_FLAGS] = flags
    return out


# --------------------------------------------------------------------------------------------
# stars hidden by artefacts: mask the sharp pixels around a rejected candidate, detect again there
# --------------------------------------------------------------------------------------------
class _Found(NamedTuple):
    """Local maxima found by :func:`redetect_masked` (arrays, the first n filled)."""

    y: np.ndarray
    x: np.ndarray
    s: np.ndarray       # box sum above the background
    z: np.ndarray       # significance (sigma)
    parent: np.ndarray  # index of the rejected candidate it was found around


@njit(cache=True, nogil=True)
def _window_values(data, y0, x0, B, sat, V, bad):
    """Window from (y0, x0) of ``data - B``; ``bad``: outside the frame, NaN (V = 0 there) or saturated."""
    H, W = data.shape
    for j in range(V.shape[0]):
        yy = y0 + j
        for i in range(V.shape[1]):
            xx = x0 + i
            if yy < 0 or yy >= H or xx < 0 or xx >= W:
                V[j, i] = 0.0
                bad[j, i] = True
                continue
            v = np.float64(data[yy, xx])
            if v != v:
                V[j, i] = 0.0
                bad[j, i] = True
            else:
                V[j, i] = v - B[j, i]
                bad[j, i] = v >= sat


@njit(cache=True, nogil=True)
def _sharper_than_psf(V, j, i, rms, inv_gain, e0, e0d):
    """Pixel (j, i) of the window is sharper than the PSF along x, y or a diagonal: by the test of
    :func:`dzc.extract._suspect`, beyond half-way from the PSF's sharpness ``e0`` (``e0d`` along a
    diagonal) to 1, by 4 sigma."""
    pv = V[j, i]
    lim = e0 + 0.5 * (1.0 - e0)
    limd = e0d + 0.5 * (1.0 - e0d)
    thr = 4.0 * math.sqrt(1.5 * rms * rms + 1.5 * pv * inv_gain)
    for d in range(4):
        dj = 0 if d == 0 else 1
        di = 1 if d == 0 else (0 if d == 1 else (1 if d == 2 else -1))
        sh = 1.0 - 0.5 * (V[j - dj, i - di] + V[j + dj, i + di]) / pv
        e = e0 if d < 2 else e0d
        li = lim if d < 2 else limd
        if sh > li and (sh - e) * pv > thr:
            return True
    return False


@njit(cache=True, nogil=True)
def _artefact_pixels(V, bad, rms, inv_gain, e0, e0d, y0, x0, my, mx, nm):
    """Append the window's artefact pixels (more than 5 rms above the background and sharper
    than the PSF) to ``my``, ``mx`` (grown when full) from index nm; returns (my, mx, nm)."""
    for j in range(1, V.shape[0] - 1):
        for i in range(1, V.shape[1] - 1):
            if bad[j, i] or V[j, i] <= 5.0 * rms:
                continue
            if _sharper_than_psf(V, j, i, rms, inv_gain, e0, e0d):
                if nm == my.shape[0]:
                    my = _grow(my, nm)
                    mx = _grow(mx, nm)
                my[nm] = y0 + j
                mx[nm] = x0 + i
                nm += 1
    return my, mx, nm


@njit(cache=True, nogil=True)
def _valid_box_sums(V, bad, r, rms, S, Z):
    """(2r+1)^2 box sums S of the valid pixels of the window and their significance
    ``Z = S / (sqrt(n_valid) rms)``."""
    L0, L1 = V.shape
    for j in range(r, L0 - r):
        for i in range(r, L1 - r):
            acc = 0.0
            nv = 0
            for jj in range(j - r, j + r + 1):
                for ii in range(i - r, i + r + 1):
                    if not bad[jj, ii]:
                        acc += V[jj, ii]
                        nv += 1
            S[j, i] = acc
            Z[j, i] = acc / (math.sqrt(nv) * rms) if nv > 0 else 0.0


@njit(cache=True, nogil=True)
def _window_maxima(data, S, Z, y0, x0, hw, R, r, k_sigma, k, found, no):
    """Append the local maxima of S within R of the window's centre (``hw``, ``hw``) with
    significance above ``k_sigma`` (none within r of the frame's border) to ``found`` (grown when
    full) from index no, with parent k; returns (found, no)."""
    H, W = data.shape
    fy, fx, fs, fz, fp = found   # (locals: no tuple access in the loops)
    for j in range(hw - R, hw + R + 1):
        yy = y0 + j
        if yy < r or yy >= H - r:
            continue
        for i in range(hw - R, hw + R + 1):
            xx = x0 + i
            if xx < r or xx >= W - r:
                continue
            if Z[j, i] <= k_sigma:
                continue
            # (the same tie break as the full-frame pass)
            if _is_local_max(S, j - 1, j, j + 1, i):
                if no == fy.shape[0]:
                    fy, fx, fs, fz, fp = _grow(fy, no), _grow(fx, no), _grow(fs, no), _grow(fz, no), _grow(fp, no)
                fy[no] = yy
                fx[no] = xx
                fs[no] = S[j, i]
                fz[no] = Z[j, i]
                fp[no] = k
                no += 1
    return _Found(fy, fx, fs, fz, fp), no


@njit(cache=True, nogil=True)
def redetect_masked(data, grid, ycent, xcent, noise, cell, cy, cx, r, k_sigma, R, e0, e0d, gain, sat):
    """Mask the artefact pixels around rejected candidates and detect again locally.

    For each rejected (sharper than the PSF) candidate ``(cy[k], cx[k])``: pixels within ``R + r``
    of it that are sharper than the PSF along x, y or a diagonal (by the test of
    :func:`dzc.extract._suspect`: beyond half-way from the PSF's sharpness ``e0`` -- ``e0d`` along a
    diagonal -- to 1, by 4 sigma) are artefacts; they count as background.  The (2r+1)^2 box sum
    of the remaining pixels (background-subtracted) is then searched for local maxima within
    ``R`` of the candidate, significance ``S / (sqrt(n_valid) rms) > k_sigma``.

    Returns ``(ys, xs, S, z, parent, mfirst, mlast, my, mx)``: the new maxima, the index k of the
    rejected candidate each was found around, and per k the range of its artefact pixels in
    ``my``, ``mx``.
    """
    N = cy.shape[0]
    hw = R + r + 1
    L = 2 * hw + 1
    V = np.zeros((L, L))
    B = np.zeros((L, L))
    bad = np.zeros((L, L), np.bool_)
    S = np.full((L, L), -np.inf)
    Z = np.zeros((L, L))
    bxi = np.zeros(L, np.int64)
    bxu = np.zeros(L)
    cap = max(16, 4 * N)
    found = _Found(np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.float64),
                   np.empty(cap, np.float64), np.empty(cap, np.int64))
    no = 0
    mcap = max(16, 16 * N)
    my = np.empty(mcap, np.int64)
    mx = np.empty(mcap, np.int64)
    nm = 0
    mfirst = np.zeros(N, np.int64)
    mlast = np.zeros(N, np.int64)
    inv_gain = 0.0 if gain <= 0.0 else 1.0 / gain
    for k in range(N):
        rms = _cell_value(noise, cell, cy[k], cx[k])
        y0 = cy[k] - hw
        x0 = cx[k] - hw
        _window_background(grid, ycent, xcent, y0, x0, L, L, B, bxi, bxu)
        _window_values(data, y0, x0, B, sat, V, bad)
        mfirst[k] = nm
        my, mx, nm = _artefact_pixels(V, bad, rms, inv_gain, e0, e0d, y0, x0, my, mx, nm)
        mlast[k] = nm
        for q in range(mfirst[k], nm):  # the artefacts count as background
            V[my[q] - y0, mx[q] - x0] = 0.0
            bad[my[q] - y0, mx[q] - x0] = True
        _valid_box_sums(V, bad, r, rms, S, Z)
        found, no = _window_maxima(data, S, Z, y0, x0, hw, R, r, k_sigma, k, found, no)
    return (found.y[:no], found.x[:no], found.s[:no], found.z[:no], found.parent[:no], mfirst, mlast,
            my[:nm], mx[:nm])


@njit(cache=True, nogil=True)
def _neighbour_ratio(s):
    """Mean of the two x-neighbours of the peak pixel over the peak, for a centred pixel-integrated
    Gaussian of sigma s."""
    k = 1.0 / (_SQRT2 * s)
    e0 = math.erf(0.5 * k)
    e1 = 0.5 * (math.erf(1.5 * k) - math.erf(0.5 * k))
    return e1 / e0


@njit(cache=True, nogil=True)
def gaussian_sharpness(s):
    """Expected sharpness (1 - mean of the two x-neighbours / peak) of a centred pixel-integrated Gaussian."""
    return 1.0 - _neighbour_ratio(s)


@njit(cache=True, nogil=True)
def gaussian_sharpness_diag(s):
    """Expected sharpness along a diagonal (1 - mean of the two diagonal neighbours / peak)."""
    return 1.0 - _neighbour_ratio(s) ** 2


# --------------------------------------------------------------------------------------------
# defect map (dzc.defects): outlier pixels of one frame against its background
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _outlier_flags(d, b, dh, dl, flag):
    """``flag[x]`` = 1 where ``d[x] > b[x] + dh[x]`` or ``d[x] < b[x] - dl[x]`` or NaN (one row;
    branch-free: vectorised)."""
    for x in range(d.shape[0]):
        v = np.float64(d[x])
        bx = b[x]
        flag[x] = (v > bx + dh[x]) | (v < bx - dl[x]) | (v != v)


@njit(cache=True, nogil=True)
def outlier_pixels(data, grid, ycent, xcent, noise, cell, k_hi, k_lo, cap):
    """Linear indices ``y * W + x`` of the pixels above ``background + k_hi * rms`` or below
    ``background - k_lo * rms`` (at most ``cap``; NaN pixels count as low).  Returns
    ``(indices, n_found)``: when ``n_found > cap`` the list is cut.

    Per row: the background row, the threshold offsets ``k * rms`` per column (once per row of
    cells), a vectorised pass flagging the outliers, then only the 8-pixel words holding a flag
    are read pixel by pixel (outliers are rare).
    """
    H, W = data.shape
    out = np.empty(cap, np.int64)
    n = 0
    row = np.empty(W + grid.shape[1], np.float64)
    rc = _row_columns(W, xcent)
    dh = np.empty(W, np.float64)
    dl = np.empty(W, np.float64)
    nw = (W + 7) // 8
    flag = np.zeros(8 * nw, np.uint8)      # (the padding after W stays 0)
    words = flag.view(np.uint64)
    ncy, ncx = noise.shape
    cj_last = -1
    for y in range(H):
        _bkg_row(grid, ycent, xcent, y, W, row, rc)
        cj = min(y // cell, ncy - 1)
        if cj != cj_last:
            for x in range(W):
                rms = noise[cj, min(x // cell, ncx - 1)]
                dh[x] = k_hi * rms
                dl[x] = k_lo * rms
            cj_last = cj
        _outlier_flags(data[y], row, dh, dl, flag)
        for w in range(nw):
            if words[w] != 0:
                for x in range(8 * w, 8 * w + 8):
                    if flag[x] != 0:
                        if n < cap:
                            out[n] = y * W + x
                        n += 1
    return out[:min(n, cap)], n


@njit(cache=True, nogil=True)
def _binned_order_stats(a, n, k1, k2, hist, work):
    """The k1-th and k2-th smallest (k1 <= k2, ranks from 0) of a[:n] (a is not changed), or
    ``(nan, nan)`` when the values do not span a finite range.

    Exact, as a selection over all of a: the values are counted in ``len(hist)`` equal bins
    between the smallest and the largest (the bin is a monotonic function of the value), and only
    the bins holding ranks k1 .. k2 are selected from.  Faster than a quickselect over all (its
    branches are unpredictable; the counting is not)."""
    lo = a[0]
    hi = a[0]
    for i in range(n):
        lo = min(lo, a[i])
        hi = max(hi, a[i])
    nb = hist.shape[0]
    span = hi - lo
    if not (span > 0.0 and span < np.inf):
        return np.nan, np.nan
    scale = (nb - 1) / span
    for b in range(nb):
        hist[b] = 0
    for i in range(n):
        hist[int((a[i] - lo) * scale)] += 1
    # the bins b1, b2 holding the ranks k1, k2; c1: values below b1
    c = 0
    b1 = -1
    c1 = 0
    b2 = nb - 1
    for b in range(nb):
        if b1 < 0 and c + hist[b] > k1:
            b1 = b
            c1 = c
        c += hist[b]
        if c > k2:
            b2 = b
            break
    m = 0
    for i in range(n):
        v = a[i]
        bi = int((v - lo) * scale)
        work[m] = v
        m += 1 if (bi >= b1 and bi <= b2) else 0
    v2 = _select(work, m, k2 - c1)
    if k1 == k2:
        return v2, v2
    return _select(work, m, k1 - c1), v2


@njit(cache=True, nogil=True)
def _finite_median(a, buf, hist=None, work=None):
    """Median of the values of a that are not NaN (NaN when none); ``buf`` is scratch space.

    With ``hist`` and ``work`` (scratch of a's length), by :func:`_binned_order_stats` (the same
    value as :func:`_median`: the same order statistics, ``0.5 * (lo + hi)`` for an even count)."""
    n = 0
    for i in range(a.shape[0]):
        v = a[i]
        if v == v:
            buf[n] = v
            n += 1
    if n == 0:
        return np.nan
    if hist is not None and work is not None and n >= 64:
        lo, hi = _binned_order_stats(buf, n, (n - 1) // 2, n // 2, hist, work)
        if hi == hi:
            return hi if n % 2 == 1 else 0.5 * (lo + hi)
    return _median(buf, n)


@njit(cache=True, nogil=True)
def column_offsets(data, grid, ycent, xcent, row_step):
    """Per column the median over every ``row_step``-th row of ``data - background`` (NaN skipped)."""
    H, W = data.shape
    nr = (H + row_step - 1) // row_step
    vals = np.empty((nr, W), np.float64)      # row-major: the rows are filled in order
    row = np.empty(W + grid.shape[1], np.float64)
    rc = _row_columns(W, xcent)
    k = 0
    for y in range(0, H, row_step):
        _bkg_row(grid, ycent, xcent, y, W, row, rc)
        for x in range(W):
            vals[k, x] = np.float64(data[y, x]) - row[x]
        k += 1
    out = np.empty(W)
    buf = np.empty(nr, np.float64)
    # the columns 8 at a time (one cache line of each row) into contiguous rows of ``blk``: a
    # column read straight from ``vals`` touches a new cache line at every value
    blk = np.empty((8, nr), np.float64)
    hist = np.zeros(max(8, nr // 8), np.int64)
    work = np.empty(nr, np.float64)
    for x0 in range(0, W, 8):
        m = min(8, W - x0)
        for k in range(nr):
            vr = vals[k]
            for c in range(m):
                blk[c, k] = vr[x0 + c]
        for c in range(m):
            out[x0 + c] = _finite_median(blk[c], buf, hist, work)
    return out


@njit(cache=True, nogil=True)
def row_offsets(data, grid, ycent, xcent, col_step):
    """Per row the median over every ``col_step``-th column of ``data - background`` (NaN skipped)."""
    H, W = data.shape
    nc = (W + col_step - 1) // col_step
    out = np.empty(H)
    vals = np.empty(nc, np.float64)
    buf = np.empty(nc, np.float64)
    hist = np.zeros(max(8, nc // 8), np.int64)
    work = np.empty(nc, np.float64)
    # the background at the sampled columns only: their cell index and weight once (= bkg_at)
    ii = np.zeros(nc, np.int64)
    uu = np.zeros(nc)
    for k in range(nc):
        ii[k], uu[k] = _row_weights(np.float64(k * col_step), xcent)
    for y in range(H):
        j, t = _row_weights(np.float64(y), ycent)
        for k in range(nc):
            vals[k] = np.float64(data[y, k * col_step]) - _bilinear(grid, j, t, ii[k], uu[k])
        out[y] = _finite_median(vals, buf, hist, work)
    return out


@njit(cache=True, nogil=True)
def gather_windows(data, ys, xs, h):
    """(N, 2h+1, 2h+1) float64 windows of ``data`` around the pixels (ys, xs); outside: NaN."""
    H, W = data.shape
    n = ys.shape[0]
    L = 2 * h + 1
    out = np.empty((n, L, L))
    for k in range(n):
        y0 = ys[k] - h
        x0 = xs[k] - h
        for j in range(L):
            yy = y0 + j
            for i in range(L):
                xx = x0 + i
                if yy < 0 or yy >= H or xx < 0 or xx >= W:
                    out[k, j, i] = np.nan
                else:
                    out[k, j, i] = data[yy, xx]
    return out


@njit(cache=True, nogil=True, inline="always")
def _brightest_neighbour(data, yy, xx, b):
    """The largest excess over ``b`` of the 8 neighbours of (yy, xx), at least 0."""
    nb = 0.0
    for dy in range(-1, 2):
        for dx in range(-1, 2):
            if dy != 0 or dx != 0:
                v = np.float64(data[yy + dy, xx + dx]) - b
                if v > nb:
                    nb = v
    return nb


@njit(cache=True, nogil=True)
def sharp_pixels(data, grid, ycent, xcent, noise, cell, ys, xs, h, q, k_sigma, inv_gain):
    """Pixels within ``h`` of the candidates that stand far above their 8 neighbours: excess
    over the background > ``k_sigma`` rms and ``q * excess - brightest neighbour's excess`` >
    4 sigma of that neighbour (rms and photon noise).  Returns (rows, columns), duplicates possible."""
    H, W = data.shape
    n = ys.shape[0]
    oy = np.empty(64 + 4 * n, np.int64)
    ox = np.empty(64 + 4 * n, np.int64)
    m = 0
    for k in range(n):
        rms = _cell_value(noise, cell, ys[k], xs[k])
        b = bkg_at(grid, ycent, xcent, np.float64(ys[k]), np.float64(xs[k]))
        for yy in range(max(1, ys[k] - h), min(H - 1, ys[k] + h + 1)):
            for xx in range(max(1, xs[k] - h), min(W - 1, xs[k] + h + 1)):
                c = np.float64(data[yy, xx]) - b
                if not (c > k_sigma * rms):
                    continue
                nb = _brightest_neighbour(data, yy, xx, b)
                if q * c - nb > 4.0 * math.sqrt(rms * rms + nb * inv_gain):
                    if m == oy.shape[0]:
                        oy = _grow(oy, m)
                        ox = _grow(ox, m)
                    oy[m] = yy
                    ox[m] = xx
                    m += 1
    return oy[:m], ox[:m]
