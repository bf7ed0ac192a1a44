"""Numba kernels of :mod:`dzc.extract` (the hot loops).

All kernels read the frame in its own dtype (``uint16`` or ``float32``; other dtypes are converted
by :mod:`dzc.extract`), never make a float copy of the whole frame, and work either in one pass over
the rows (background grid, detection) or on small windows around candidates (measurement).

Pixel convention: ``data[y, x]``, origin 0 = centre of the first pixel.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

_SQRT2 = math.sqrt(2.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)
_SQRTPI = math.sqrt(math.pi)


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
def background_grid(data, cell, step):
    """Sigma-clipped median and clipped rms of each ``cell`` x ``cell`` block.

    Samples every ``step``-th pixel in both directions; NaNs are skipped.  Returns
    ``(level, rms, nvalid)`` grids of shape ``(ceil(H/cell), ceil(W/cell))``; cells without
    enough samples get NaN.
    """
    H, W = data.shape
    ny = (H + cell - 1) // cell
    nx = (W + cell - 1) // cell
    level = np.full((ny, nx), np.nan)
    rms = np.full((ny, nx), np.nan)
    nvalid = np.zeros((ny, nx), np.int32)
    buf = np.empty(((cell + step - 1) // step) ** 2 + 4, np.float64)
    work = np.empty_like(buf)
    dbuf = np.empty_like(buf)
    work2 = np.empty_like(buf)
    hist = np.zeros(1024, np.int64)
    off = step // 2
    for cj in range(ny):
        y0 = cj * cell
        y1 = min(H, y0 + cell)
        for ci in range(nx):
            x0 = ci * cell
            x1 = min(W, x0 + cell)
            n = 0
            nd = 0
            integral = True  # integer values (16-bit data): medians by counting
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
            nvalid[cj, ci] = n
            if n < 8:
                continue
            # pixel noise from neighbour differences (robust MAD / sqrt 2): a gradient inside the
            # cell does not inflate it; the clipped rms is the fallback for quantised data
            dsig = 0.0
            if nd >= 8:
                dmed = _median_of(dbuf, nd, hist, 1.0, integral, work2)
                for i in range(nd):
                    dbuf[i] = abs(dbuf[i] - dmed)
                dsig = 1.4826 * _median_of(dbuf, nd, hist, 2.0, integral, work2) / math.sqrt(2.0)
            # start: median and a robust sigma (the pixel noise, else the median absolute deviation)
            med = _median_of(buf, n, hist, 1.0, integral, work)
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
            # clip at +-3 sigma about the centre, iterate (mean/std only) to convergence
            centre = med
            lastm = -1
            m = n
            for it in range(10):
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
            # final: median of the clipped sample
            lo = centre - 3.0 * sig
            hi = centre + 3.0 * sig
            m = 0
            for i in range(n):
                v = buf[i]
                if v >= lo and v <= hi:
                    work[m] = v
                    m += 1
            if m >= 5:
                med = _median_of(work, m, hist, 1.0, integral, work2)
            level[cj, ci] = med
            rms[cj, ci] = dsig if dsig > 0.3 * sig else sig
    return level, rms, nvalid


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
def _bkg_row(grid, ycent, xcent, y, W, out):
    """Bilinear interpolation (linear extrapolation beyond the outer centres) of one row."""
    ny, nx = grid.shape
    j, t = _row_weights(y, ycent)
    if ny == 1:
        for i in range(nx):
            out[W + i] = grid[0, i]
    else:
        for i in range(nx):
            out[W + i] = grid[j, i] * (1.0 - t) + grid[j + 1, i] * t
    if nx == 1:
        for x in range(W):
            out[x] = out[W]
        return
    # piecewise linear between column centres
    for k in range(nx - 1):
        xa = 0 if k == 0 else min(W, int(math.ceil(xcent[k])))
        xb = W if k == nx - 2 else min(W, int(math.ceil(xcent[k + 1])))
        ga = out[W + k]
        slope = (out[W + k + 1] - ga) / (xcent[k + 1] - xcent[k])
        c0 = xcent[k]
        for x in range(xa, xb):
            out[x] = ga + slope * (x - c0)


@njit(cache=True, nogil=True)
def background_map(shape, grid, ycent, xcent):
    H, W = shape
    out = np.empty((H, W), np.float32)
    row = np.empty(W + grid.shape[1], np.float64)
    for y in range(H):
        _bkg_row(grid, ycent, xcent, y, W, row)
        for x in range(W):
            out[y, x] = row[x]
    return out


@njit(cache=True, nogil=True)
def bkg_at(grid, ycent, xcent, y, x):
    """Background (bilinear between cell centres) at one pixel."""
    ny, nx = grid.shape
    j, t = _row_weights(y, ycent)
    i, u = _row_weights(x, xcent)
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
def bkg_at_points(grid, ycent, xcent, ys, xs):
    """:func:`bkg_at` at many pixels (float64 array)."""
    out = np.empty(ys.shape[0])
    for k in range(ys.shape[0]):
        out[k] = bkg_at(grid, ycent, xcent, np.float64(ys[k]), np.float64(xs[k]))
    return out


# --------------------------------------------------------------------------------------------
# detection: one pass, box matched filter on the background-subtracted frame, local maxima
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _push(outy, outx, outs, outz, nout, y, x, v, z):
    cap = outy.shape[0]
    if nout == cap:
        cap2 = cap * 2
        ny_ = np.empty(cap2, np.int32)
        nx_ = np.empty(cap2, np.int32)
        ns_ = np.empty(cap2, np.float32)
        nz_ = np.empty(cap2, np.float32)
        ny_[:cap] = outy
        nx_[:cap] = outx
        ns_[:cap] = outs
        nz_[:cap] = outz
        outy, outx, outs, outz = ny_, nx_, ns_, nz_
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
def detect(data, grid, ycent, xcent, noise, cell, r, k_sigma, cap, col, S, T, s_lo, t_hi):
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
    box here"); ``T``, ``t_hi`` are unused (kept for the signature).

    Returns ``(ys, xs, S, z, vmax, nmax, nnan)``: candidate rows, columns, box sums above the
    background, their significance (sigma), the frame maximum, how many pixels reach it, and the
    number of columns holding a NaN (the frame must then be passed again with its NaNs replaced
    by the background: NaN poisons the running sums).
    """
    H, W = data.shape
    n = 2 * r + 1
    nn = float(n * n)
    ngx = grid.shape[1]
    ncx = (W + cell - 1) // cell
    col[:] = 0
    S[:] = s_lo
    gr = np.empty(ngx, np.float64)
    tl = np.empty(ncx, np.float64)
    rowx = np.empty(cell + 1, np.int64)
    outy = np.empty(cap, np.int32)
    outx = np.empty(cap, np.int32)
    outs = np.empty(cap, np.float32)
    outz = np.empty(cap, np.float32)
    nout = 0
    vmax = -np.inf
    nmax = 0
    nnan = 0
    for y in range(H + r + 1):
        if y < H:  # add row y to the column sums, remove row y - n
            row = data[y]
            mx = row[0]
            for x in range(W):  # (separate loops: each vectorises)
                mx = max(mx, row[x])
            fm = np.float64(mx)
            if fm >= vmax:  # count the pixels at the maximum on the rows that reach it
                c = 0
                for x in range(W):
                    c += 1 if row[x] == mx else 0
                if fm > vmax:
                    vmax = fm
                    nmax = c
                else:
                    nmax += c
            for x in range(W):
                col[x] += row[x]
            if y >= n:
                old = data[y - n]
                for x in range(W):
                    col[x] -= old[x]
        yc = y - r  # centre row of the box that ends at row y
        if yc >= 0 and yc < H:
            s2 = S[yc % 3]
            if yc >= r and yc < H - r:
                for x in range(r):
                    s2[x] = s_lo
                    s2[W - 1 - x] = s_lo
                if r == 1:
                    for x in range(1, W - 1):
                        s2[x] = col[x - 1] + col[x] + col[x + 1]
                else:
                    for x in range(r, W - r):
                        acc = col[x - r]
                        for q in range(1, n):
                            acc += col[x - r + q]
                        s2[x] = acc
            else:
                for x in range(W):
                    s2[x] = s_lo
        # local maxima of row ym = yc - 1 (rows yc - 2, yc - 1, yc are complete)
        ym = yc - 1
        if ym >= max(1, r) and ym < H - max(1, r):
            s0 = S[(ym - 1) % 3]
            s1 = S[ym % 3]
            s2 = S[(ym + 1) % 3]
            # background of this row at the cell centres, lowest threshold per cell
            j, t = _row_weights(np.float64(ym), ycent)
            for i in range(ngx):
                gr[i] = grid[j, i] if grid.shape[0] == 1 else grid[j, i] * (1.0 - t) + grid[j + 1, i] * t
            cj = min(ym // cell, noise.shape[0] - 1)
            for ci in range(ncx):
                x0 = ci * cell
                x1 = min(W, x0 + cell) - 1
                bmin = min(_row_at(gr, xcent, x0), _row_at(gr, xcent, x1))
                if ci < ngx:
                    bmin = min(bmin, gr[ci])
                tl[ci] = nn * bmin + k_sigma * n * noise[cj, min(ci, noise.shape[1] - 1)]
            for ci in range(ncx):
                xa = max(1, ci * cell)
                xb = min(W - 1, ci * cell + cell)
                if xb <= xa:
                    continue
                m = s1[xa]
                for x in range(xa, xb):
                    m = max(m, s1[x])
                thr = tl[ci]
                if not (np.float64(m) > thr):
                    continue
                # (maxima to a row buffer first: no array reallocation inside the loop)
                nm = 0
                for x in range(xa, xb):
                    v = s1[x]
                    if np.float64(v) > thr:
                        if (v > s0[x - 1] and v > s0[x] and v > s0[x + 1] and v > s1[x - 1]
                                and v >= s1[x + 1] and v >= s2[x - 1] and v >= s2[x] and v >= s2[x + 1]):
                            rowx[nm] = x
                            nm += 1
                nzr = n * noise[cj, min(ci, noise.shape[1] - 1)]
                for q in range(nm):
                    x = rowx[q]
                    b = nn * _row_at(gr, xcent, x)
                    fv = np.float64(s1[x])
                    if fv > b + k_sigma * nzr:
                        outy, outx, outs, outz = _push(outy, outx, outs, outz, nout, ym, x, fv - b, (fv - b) / nzr)
                        nout += 1
    # a NaN pixel leaves NaN in its column sum for good: count the columns that have one
    for x in range(W):
        if np.float64(col[x]) != np.float64(col[x]):
            nnan += 1
    if vmax != vmax or vmax == -np.inf:
        nmax = 0
    return outy[:nout], outx[:nout], outs[:nout], outz[:nout], vmax, nmax, nnan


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

    Returns a float64 array (N, 14): x, y, sx, sy, flux, peak, sigma, snr, npix, status,
    sharp, nsat, with status 0 = fit, 1 = moments fallback, 2 = saturated-core centroid,
    3 = failed; bit flags (edge) in column 12; in column 13 the SNR of the flux for a width fixed
    at the fitted one (x, y, flux free: the Cramer-Rao bound's SNR; NaN unless status 0).
    """
    H, W = data.shape
    N = cy.shape[0]
    out = np.full((N, 14), np.nan)
    hmax = 40
    nwin = 2 * hmax + 1
    V = np.zeros((nwin, nwin))
    Wt = np.zeros((nwin, nwin))
    Ex = np.empty(nwin)
    Ey = np.empty(nwin)
    dEx = np.empty(nwin)
    dEy = np.empty(nwin)
    sEx = np.empty(nwin)
    sEy = np.empty(nwin)
    A = np.zeros((4, 4))
    g = np.zeros(4)
    inv_gain = 0.0 if gain <= 0.0 else 1.0 / gain
    sep_bkg = grid.shape[0] > 1 and grid.shape[1] > 1
    bxi = np.zeros(nwin, np.int64)
    bxu = np.zeros(nwin)
    rj = 0
    rt = 0.0
    for k in range(N):
        yc = cy[k]
        xc = cx[k]
        rms = noise[min(yc // cell, noise.shape[0] - 1), min(xc // cell, noise.shape[1] - 1)]
        var0 = rms * rms
        # extent of the saturated core (if any) widens the window
        h = h_base
        ext = 0
        if data[yc, xc] >= sat:
            for d in range(1, hmax):
                if (xc + d < W and data[yc, xc + d] >= sat) or (xc - d >= 0 and data[yc, xc - d] >= sat) \
                        or (yc + d < H and data[yc + d, xc] >= sat) or (yc - d >= 0 and data[yc - d, xc] >= sat):
                    ext = d
                else:
                    break
            h = min(hmax, h_base + ext + 1)
        y0 = max(0, yc - h)
        y1 = min(H - 1, yc + h)
        x0 = max(0, xc - h)
        x1 = min(W - 1, xc + h)
        ny = y1 - y0 + 1
        nx = x1 - x0 + 1
        flags = 0
        if yc < edge_px or xc < edge_px or yc > H - 1 - edge_px or xc > W - 1 - edge_px:
            flags |= 1
        # pixels: background-subtracted values and usable mask
        peak = -np.inf
        nsat = 0
        sxs = 0.0
        sys_ = 0.0
        nnan_core = 0
        g0 = gfirst[k]
        g1 = glast[k]
        if sep_bkg:
            for i in range(nx):
                bxi[i], bxu[i] = _row_weights(np.float64(x0 + i), xcent)
        for j in range(ny):
            yy = y0 + j
            if sep_bkg:
                rj, rt = _row_weights(np.float64(yy), ycent)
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
                    if sep_bkg:  # bilinear, weights per row and column (= bkg_at)
                        ii = bxi[i]
                        u = bxu[i]
                        ba = grid[rj, ii] * (1.0 - u) + grid[rj, ii + 1] * u
                        bb = grid[rj + 1, ii] * (1.0 - u) + grid[rj + 1, ii + 1] * u
                        V[j, i] = v - (ba * (1.0 - rt) + bb * rt)
                    else:
                        V[j, i] = v - bkg_at(grid, ycent, xcent, yy, xx)
                    for q in range(mfirst[k], mlast[k]):
                        if mky[q] == yy and mkx[q] == xx:
                            V[j, i] = 0.0
                            use = 0.0
                            v = -np.inf  # not saturated, not the peak
                            break
                    if v >= sat:
                        use = 0.0
                        # the star's own saturated core only (a hot pixel elsewhere in the
                        # window carries no weight but does not make the star saturated)
                        if abs(yy - yc) <= ext + 1 and abs(xx - xc) <= ext + 1:
                            nsat += 1
                            sxs += xx
                            sys_ += yy
                if g1 - g0 > 1 and use > 0.0:
                    d0 = (yy - yc) ** 2 + (xx - xc) ** 2
                    for q in range(g0, g1):
                        if q != k:
                            if (yy - cy[q]) ** 2 + (xx - cx[q]) ** 2 < d0:
                                use = 0.0
                                break
                Wt[j, i] = use
                if v == v and v > -np.inf and V[j, i] > peak and abs(yy - yc) <= 1 and abs(xx - xc) <= 1:
                    peak = V[j, i]
        if nnan_core > 0:
            flags |= 1
        jc = yc - y0
        ic = xc - x0
        # sharpness of the peak pixel along x and along y (1 for a single hot pixel)
        # (at the brightest usable pixel of the 3 x 3 around the candidate)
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
        # initial guess: 3x3 moments about the candidate pixel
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
        s = s0
        F = max(sw, 1e-3) / 0.6
        status = 3
        ok_fit = False
        lam = 1e-3
        chi2_last = np.inf
        step_x = 0.0
        step_y = 0.0
        step_f = 0.0
        step_s = 0.0
        nused = 0
        if True:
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
                Ad = A.copy()
                for a in range(4):
                    Ad[a, a] *= 1.0 + lam
                ok, dp = _chol_solve(Ad, g, 4)
                if not ok:
                    break
                lam = max(lam * 0.3, 1e-6)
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
            if ok_fit:
                # Fisher matrix at the solution
                _profile(x0, nx, px, s, Ex, dEx, sEx)
                _profile(y0, ny, py, s, Ey, dEy, sEy)
                chi2, nused = _normal_equations(V, Wt, ny, nx, F, Ex, Ey, dEx, dEy, sEx, sEy, var0, inv_gain, A, g)
                d = _inv_diag(A, 4)
                scale = 1.0
                if nused > 4:
                    red = chi2 / (nused - 4)
                    if red > 1.0:
                        scale = math.sqrt(red)
                if d[0] == d[0] and d[0] > 0 and d[1] > 0 and d[2] > 0:
                    out[k, 0] = px
                    out[k, 1] = py
                    out[k, 2] = math.sqrt(d[0]) * scale
                    out[k, 3] = math.sqrt(d[1]) * scale
                    out[k, 4] = F
                    out[k, 6] = s
                    out[k, 7] = F / (math.sqrt(d[2]) * scale)
                    d3 = _inv_diag(A, 3)  # flux error with the width fixed (x, y, F): the CRB's SNR
                    if d3[2] == d3[2] and d3[2] > 0:
                        out[k, 13] = F / (math.sqrt(d3[2]) * scale)
                    status = 0
        if status == 0 and nsat > 0:
            # the fitted Gaussian must reach the saturation level where the pixels are saturated;
            # otherwise (a flat, all-saturated core) the fit saw only the background around it
            exm = 0.0
            eym = 0.0
            for i in range(nx):
                exm = max(exm, Ex[i])
            for j in range(ny):
                eym = max(eym, Ey[j])
            if F * exm * eym < 0.5 * (sat - bkg_at(grid, ycent, xcent, yc, xc)):
                status = 3
        if status != 0 and nsat > 0:
            # all-saturated core: centre of the saturated pixels, flux = sum of the window
            out[k, 0] = sxs / nsat
            out[k, 1] = sys_ / nsat
            out[k, 2] = 0.5 / math.sqrt(nsat)
            out[k, 3] = 0.5 / math.sqrt(nsat)
            tot = 0.0
            for j in range(ny):
                for i in range(nx):
                    tot += V[j, i] if V[j, i] > 0 else 0.0
            out[k, 4] = tot
            out[k, 6] = s0
            out[k, 7] = tot / math.sqrt(var0 * nx * ny + tot * inv_gain)
            status = 2
        if status == 3:
            # windowed Gaussian moments (SExtractor/SEP 'winpos'), iterated
            wx = px
            wy = py
            conv = False
            for it in range(20):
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
            if conv:
                tot = 0.0
                for j in range(ny):
                    for i in range(nx):
                        if Wt[j, i] > 0:
                            tot += V[j, i]
                # approximate uncertainty: sigma_psf / snr
                sn = tot / math.sqrt(var0 * nx * ny + max(tot, 0.0) * inv_gain)
                out[k, 0] = wx
                out[k, 1] = wy
                out[k, 2] = s0 * math.sqrt(2.0) / max(sn, 1e-3)
                out[k, 3] = out[k, 2]
                out[k, 4] = tot
                out[k, 6] = s0
                out[k, 7] = sn
                status = 1
        # pixels above 3 rms in the window
        npix = 0
        for j in range(ny):
            for i in range(nx):
                if V[j, i] > 3.0 * rms:
                    npix += 1
        out[k, 5] = peak if peak > -np.inf else np.nan
        out[k, 8] = npix
        out[k, 9] = status
        out[k, 10] = sharp
        out[k, 11] = nsat
        out[k, 12] = flags
    return out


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
    H, W = data.shape
    N = cy.shape[0]
    hw = R + r + 1
    L = 2 * hw + 1
    V = np.zeros((L, L))
    bad = np.zeros((L, L), np.bool_)
    art = np.zeros((L, L), np.bool_)
    S = np.full((L, L), -np.inf)
    Z = np.zeros((L, L))
    cap = max(16, 4 * N)
    oy = np.empty(cap, np.int64)
    ox = np.empty(cap, np.int64)
    os_ = np.empty(cap, np.float64)
    oz = np.empty(cap, np.float64)
    op = np.empty(cap, np.int64)
    no = 0
    mcap = max(16, 16 * N)
    my = np.empty(mcap, np.int64)
    mx = np.empty(mcap, np.int64)
    nm = 0
    mfirst = np.zeros(N, np.int64)
    mlast = np.zeros(N, np.int64)
    inv_gain = 0.0 if gain <= 0.0 else 1.0 / gain
    lim = e0 + 0.5 * (1.0 - e0)
    limd = e0d + 0.5 * (1.0 - e0d)
    sep_bkg = grid.shape[0] > 1 and grid.shape[1] > 1
    bxi = np.zeros(L, np.int64)
    bxu = np.zeros(L)
    rj = 0
    rt = 0.0
    for k in range(N):
        yc = cy[k]
        xc = cx[k]
        rms = noise[min(yc // cell, noise.shape[0] - 1), min(xc // cell, noise.shape[1] - 1)]
        y0 = yc - hw
        x0 = xc - hw
        if sep_bkg:
            for i in range(L):
                bxi[i], bxu[i] = _row_weights(np.float64(x0 + i), xcent)
        for j in range(L):
            yy = y0 + j
            if sep_bkg:
                rj, rt = _row_weights(np.float64(yy), ycent)
            for i in range(L):
                xx = x0 + i
                art[j, i] = False
                if yy < 0 or yy >= H or xx < 0 or xx >= W:
                    V[j, i] = 0.0
                    bad[j, i] = True
                    continue
                v = np.float64(data[yy, xx])
                if v != v:
                    V[j, i] = 0.0
                    bad[j, i] = True
                else:
                    if sep_bkg:  # bilinear, weights per row and column (= bkg_at)
                        ii = bxi[i]
                        u = bxu[i]
                        ba = grid[rj, ii] * (1.0 - u) + grid[rj, ii + 1] * u
                        bb = grid[rj + 1, ii] * (1.0 - u) + grid[rj + 1, ii + 1] * u
                        V[j, i] = v - (ba * (1.0 - rt) + bb * rt)
                    else:
                        V[j, i] = v - bkg_at(grid, ycent, xcent, yy, xx)
                    bad[j, i] = v >= sat
        # artefact pixels
        mfirst[k] = nm
        for j in range(1, L - 1):
            for i in range(1, L - 1):
                pv = V[j, i]
                if bad[j, i] or pv <= 5.0 * rms:
                    continue
                thr = 4.0 * math.sqrt(1.5 * rms * rms + 1.5 * pv * inv_gain)
                hit = False
                for d in range(4):
                    dj = 0 if d == 0 else 1
                    di = 1 if d == 0 else (0 if d == 1 else (1 if d == 2 else -1))
                    sh = 1.0 - 0.5 * (V[j - dj, i - di] + V[j + dj, i + di]) / pv
                    e = e0 if d < 2 else e0d
                    li = lim if d < 2 else limd
                    if sh > li and (sh - e) * pv > thr:
                        hit = True
                        break
                if hit:
                    art[j, i] = True
                    if nm == mcap:
                        mcap *= 2
                        my2 = np.empty(mcap, np.int64)
                        mx2 = np.empty(mcap, np.int64)
                        my2[:nm] = my[:nm]
                        mx2[:nm] = mx[:nm]
                        my = my2
                        mx = mx2
                    my[nm] = y0 + j
                    mx[nm] = x0 + i
                    nm += 1
        mlast[k] = nm
        for j in range(L):
            for i in range(L):
                if art[j, i]:
                    V[j, i] = 0.0
                    bad[j, i] = True
        # box sums of the valid pixels
        for j in range(r, L - r):
            for i in range(r, L - r):
                acc = 0.0
                nv = 0
                for jj in range(j - r, j + r + 1):
                    for ii in range(i - r, i + r + 1):
                        if not bad[jj, ii]:
                            acc += V[jj, ii]
                            nv += 1
                S[j, i] = acc
                Z[j, i] = acc / (math.sqrt(nv) * rms) if nv > 0 else 0.0
        # local maxima within R of the candidate (same tie break as the full-frame pass)
        for j in range(hw - R, hw + R + 1):
            yy = y0 + j
            if yy < r or yy >= H - r:
                continue
            for i in range(hw - R, hw + R + 1):
                xx = x0 + i
                if xx < r or xx >= W - r:
                    continue
                v = S[j, i]
                if Z[j, i] <= k_sigma:
                    continue
                if (v > S[j - 1, i - 1] and v > S[j - 1, i] and v > S[j - 1, i + 1] and v > S[j, i - 1]
                        and v >= S[j, i + 1] and v >= S[j + 1, i - 1] and v >= S[j + 1, i] and v >= S[j + 1, i + 1]):
                    if no == cap:
                        cap *= 2
                        a1 = np.empty(cap, np.int64)
                        a2 = np.empty(cap, np.int64)
                        a3 = np.empty(cap, np.float64)
                        a4 = np.empty(cap, np.float64)
                        a5 = np.empty(cap, np.int64)
                        a1[:no] = oy[:no]
                        a2[:no] = ox[:no]
                        a3[:no] = os_[:no]
                        a4[:no] = oz[:no]
                        a5[:no] = op[:no]
                        oy, ox, os_, oz, op = a1, a2, a3, a4, a5
                    oy[no] = yy
                    ox[no] = xx
                    os_[no] = v
                    oz[no] = Z[j, i]
                    op[no] = k
                    no += 1
    return oy[:no], ox[:no], os_[:no], oz[:no], op[:no], mfirst, mlast, my[:nm], mx[:nm]


@njit(cache=True, nogil=True)
def gaussian_sharpness(s):
    """Expected sharpness (1 - mean of the two x-neighbours / peak) of a centred pixel-integrated Gaussian."""
    k = 1.0 / (_SQRT2 * s)
    e0 = math.erf(0.5 * k)
    e1 = 0.5 * (math.erf(1.5 * k) - math.erf(0.5 * k))
    return 1.0 - e1 / e0


@njit(cache=True, nogil=True)
def gaussian_sharpness_diag(s):
    """Expected sharpness along a diagonal (1 - mean of the two diagonal neighbours / peak)."""
    k = 1.0 / (_SQRT2 * s)
    e0 = math.erf(0.5 * k)
    e1 = 0.5 * (math.erf(1.5 * k) - math.erf(0.5 * k))
    return 1.0 - (e1 / e0) ** 2


# --------------------------------------------------------------------------------------------
# defect map (dzc.defects): outlier pixels of one frame against its background
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def outlier_pixels(data, grid, ycent, xcent, noise, cell, k_hi, k_lo, cap):
    """Linear indices ``y * W + x`` of the pixels above ``background + k_hi * rms`` or below
    ``background - k_lo * rms`` (at most ``cap``; NaN pixels count as low).  Returns
    ``(indices, n_found)``: when ``n_found > cap`` the list is cut."""
    H, W = data.shape
    out = np.empty(cap, np.int64)
    n = 0
    row = np.empty(W + grid.shape[1], np.float64)
    ncx = noise.shape[1]
    for y in range(H):
        _bkg_row(grid, ycent, xcent, y, W, row)
        cj = min(y // cell, noise.shape[0] - 1)
        for x in range(W):
            v = np.float64(data[y, x])
            rms = noise[cj, min(x // cell, ncx - 1)]
            b = row[x]
            if v > b + k_hi * rms or v < b - k_lo * rms or v != v:
                if n < cap:
                    out[n] = y * W + x
                n += 1
    return out[:min(n, cap)], n


@njit(cache=True, nogil=True)
def column_offsets(data, grid, ycent, xcent, row_step):
    """Per column the median over every ``row_step``-th row of ``data - background`` (NaN skipped)."""
    H, W = data.shape
    nr = (H + row_step - 1) // row_step
    vals = np.empty((nr, W), np.float64)      # row-major: the rows are filled in order
    row = np.empty(W + grid.shape[1], np.float64)
    k = 0
    for y in range(0, H, row_step):
        _bkg_row(grid, ycent, xcent, y, W, row)
        for x in range(W):
            vals[k, x] = np.float64(data[y, x]) - row[x]
        k += 1
    out = np.full(W, np.nan)
    buf = np.empty(nr, np.float64)
    for x in range(W):
        n = 0
        for j in range(nr):
            v = vals[j, x]
            if v == v:
                buf[n] = v
                n += 1
        if n > 0:
            out[x] = _median(buf, n)
    return out


@njit(cache=True, nogil=True)
def row_offsets(data, grid, ycent, xcent, col_step):
    """Per row the median over every ``col_step``-th column of ``data - background`` (NaN skipped)."""
    H, W = data.shape
    nc = (W + col_step - 1) // col_step
    out = np.full(H, np.nan)
    buf = np.empty(nc, np.float64)
    # the background at the sampled columns only: their cell index and weight once (= bkg_at)
    ny, nx = grid.shape
    ii = np.zeros(nc, np.int64)
    uu = np.zeros(nc)
    for k in range(nc):
        if nx > 1:
            ii[k], uu[k] = _row_weights(np.float64(k * col_step), xcent)
    for y in range(H):
        j, t = _row_weights(np.float64(y), ycent)
        n = 0
        for k in range(nc):
            x = k * col_step
            i = ii[k]
            u = uu[k]
            if ny == 1:
                b = grid[0, 0] if nx == 1 else grid[0, i] * (1.0 - u) + grid[0, i + 1] * u
            elif nx == 1:
                b = grid[j, 0] * (1.0 - t) + grid[j + 1, 0] * t
            else:
                b = (grid[j, i] * (1.0 - u) + grid[j, i + 1] * u) * (1.0 - t) + \
                    (grid[j + 1, i] * (1.0 - u) + grid[j + 1, i + 1] * u) * t
            v = np.float64(data[y, x]) - b
            if v == v:
                buf[n] = v
                n += 1
        if n > 0:
            out[y] = _median(buf, n)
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


@njit(cache=True, nogil=True)
def sharp_pixels(data, grid, ycent, xcent, noise, cell, ys, xs, h, q, k_sigma, inv_gain):
    """Pixels within ``h`` of the candidates that stand far above their 8 neighbours: excess
    over the background > ``k_sigma`` rms and ``q * excess - brightest neighbour's excess`` >
    4 sigma of that neighbour (rms and photon noise).  Returns (rows, columns), duplicates possible."""
    H, W = data.shape
    n = ys.shape[0]
    cap = 64 + 4 * n
    oy = np.empty(cap, np.int64)
    ox = np.empty(cap, np.int64)
    m = 0
    for k in range(n):
        rms = noise[min(ys[k] // cell, noise.shape[0] - 1), min(xs[k] // cell, noise.shape[1] - 1)]
        b = bkg_at(grid, ycent, xcent, np.float64(ys[k]), np.float64(xs[k]))
        for yy in range(max(1, ys[k] - h), min(H - 1, ys[k] + h + 1)):
            for xx in range(max(1, xs[k] - h), min(W - 1, xs[k] + h + 1)):
                c = np.float64(data[yy, xx]) - b
                if not (c > k_sigma * rms):
                    continue
                nb = 0.0
                for dy in range(-1, 2):
                    for dx in range(-1, 2):
                        if dy != 0 or dx != 0:
                            v = np.float64(data[yy + dy, xx + dx]) - b
                            if v > nb:
                                nb = v
                if q * c - nb > 4.0 * math.sqrt(rms * rms + nb * inv_gain):
                    if m == cap:
                        ny2 = np.empty(2 * cap, np.int64)
                        nx2 = np.empty(2 * cap, np.int64)
                        ny2[:cap] = oy
                        nx2[:cap] = ox
                        oy = ny2
                        ox = nx2
                        cap *= 2
                    oy[m] = yy
                    ox[m] = xx
                    m += 1
    return oy[:m], ox[:m]
