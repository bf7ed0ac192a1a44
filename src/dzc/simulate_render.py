"""Pixel rendering for the session simulator: star stamps and exact noise.

Two kernels (numba, ``cache=True``):

* :func:`render_stars` adds the expected electrons of trailed stars to an image.  Each star is a
  set of *samples* (positions along the trail x points of the defocus disk) sharing its flux;
  each sample is a pixel-integrated PSF.  The Gaussian is integrated over each pixel exactly
  (differences of ``erf``, separable); the Moffat profile by an ``nsub x nsub`` midpoint rule
  inside each pixel within ``rcore`` of the star (3 FWHM + the trail/defocus extent), and in
  its slowly varying wings beyond once per pixel at the star's mean position.  Samples are
  spaced ≤ the core σ: the ripple of a sum of Gaussians spaced h is ~exp(−2π²σ²/h²) < 1e-8.  Stamps are centred on the pixel nearest the star's mean position and their
  half-width is chosen per star (:func:`stamp_half_width_px`).

* :func:`expose` turns the expected electrons (a smooth sky plane + a sparse image of stars, hot
  pixels and cosmic rays) into ADU with Poisson photon noise, Gaussian read noise, bias, gain,
  full-well and ADC clipping, **exactly in distribution** but fast.  The cost of 16 Mpx of
  Poisson + Gaussian draws is avoided for the (overwhelming) sky-only pixels:

  - the sky's expected electrons λ(x, y) = a + bx·x + by·y are split into a level
    λ_j = λ_min + j·Δ (Δ ≤ 0.02 e-) and a remainder δ = λ − λ_j ∈ [0, Δ);
    Poisson(λ) = Poisson(λ_j) + Poisson(δ) (independent);
  - for each level the distribution of the *final ADU value* of Poisson(λ_j) photo-electrons
    + N(0, σ_read²) read noise, with bias, gain and rounding, is tabulated once
    (:func:`adu_tables`); one uniform deviate per pixel then gives the ADU by inversion
    (guide table + short linear search);
  - the same uniform also decides Poisson(δ): with probability e^{−δ} there is no extra
    electron (then u/e^{−δ} is a fresh uniform for the table), otherwise the number k ≥ 1 of
    extra electrons is drawn by inversion of the conditional law and the pixel is computed
    directly as Poisson(λ_j) + k + read noise;
  - pixels with stars, hot pixels or cosmic rays are computed directly:
    Poisson(λ + s) + read noise.

  Every pixel is therefore drawn from its exact law; only ~Δ/2 of the sky pixels and the star
  stamps need the slow generators.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy import special, stats

PSF_GAUSSIAN = 0
PSF_MOFFAT = 1

#: largest level step Δ (e-) of the sky table sampler; the fraction of sky pixels that take the
#: direct path is ≈ Δ/2
MAX_LEVEL_STEP_E = 0.02
#: at most this many levels; a steeper sky gradient gets a coarser Δ (still exact, slower)
MAX_LEVELS = 512


# --------------------------------------------------------------------------- PSF helpers

def moffat_alpha(fwhm_px: float, beta: float) -> float:
    """Moffat core width α (px) for a FWHM (px): FWHM = 2α·sqrt(2^{1/β} − 1)."""
    return fwhm_px / (2.0 * math.sqrt(2.0 ** (1.0 / beta) - 1.0))


def stamp_half_width_px(flux_e, fwhm_px: float, psf: int, beta: float, extent_px,
                        floor_e: float = 0.02, cap_px: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Half-width (px) of each star's stamp: the PSF core out to the radius where one pixel
    receives less than ``floor_e`` electrons (at most ``cap_px``), plus the trail/defocus
    extent ``extent_px``.  Returns (half-widths (int), PSF radii (px))."""
    flux_e = np.maximum(np.asarray(flux_e, float), 1e-30)
    if psf == PSF_GAUSSIAN:
        sigma = fwhm_px / (2.0 * math.sqrt(2.0 * math.log(2.0)))
        peak = flux_e / (2.0 * math.pi * sigma * sigma)
        r = sigma * np.sqrt(2.0 * np.log(np.maximum(peak / floor_e, 1.0)))
        r = np.maximum(r, 3.0 * sigma)
    else:
        alpha = moffat_alpha(fwhm_px, beta)
        peak = flux_e * (beta - 1.0) / (math.pi * alpha * alpha)
        r = alpha * np.sqrt(np.maximum((peak / floor_e) ** (1.0 / beta) - 1.0, 0.0))
        r = np.maximum(r, 2.0 * fwhm_px)
    r = np.minimum(r, cap_px)
    hw = np.ceil(r + np.asarray(extent_px, float) + 1.0)
    return hw.astype(np.int64), r


def disk_offsets(diameter_px: float, sigma_px: float) -> np.ndarray:
    """Sample offsets (px, shape (D, 2)) covering a uniform disk (the defocused pupil image)
    with spacing ≤ the PSF core σ; point-symmetric, so their mean is exactly (0, 0)."""
    if diameter_px <= 0:
        return np.zeros((1, 2))
    radius = diameter_px / 2.0
    n = int(np.ceil(math.pi * radius * radius / max(sigma_px, 0.3) ** 2))
    n = max(4, min(n + (n % 2), 256))
    half = n // 2
    k = np.arange(half) + 0.5
    r = radius * np.sqrt(k / half)  # sunflower (equal-area) radii
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    p = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
    return np.concatenate([p, -p])


@njit(cache=True)
def render_stars(img, xs, ys, flux, hw, rpsf, rcore, psf, sigma, alpha, beta, nsub):
    """Add trailed, pixel-integrated stars to ``img`` (float32 (ny, nx), expected electrons).

    ``xs``, ``ys``: (n_star, n_sample) sample positions (px, origin 0), ``flux``: (n_star,)
    total electrons per star, shared equally by its samples; ``hw``: (n_star,) stamp
    half-widths, ``rpsf`` (n_star,) the PSF radius (px) each Gaussian sample is rendered to.
    ``psf``: PSF_GAUSSIAN (``sigma`` px) or PSF_MOFFAT (``alpha`` px, ``beta``,
    ``nsub`` sub-pixels per axis); for the Moffat, pixels farther than ``rcore`` (n_star,) px
    from the star's mean position (its slowly varying wings) are evaluated once, at the mean
    position, at the pixel centre."""
    ny, nx = img.shape
    nstar, nsamp = xs.shape
    inv = 1.0 / (math.sqrt(2.0) * sigma) if sigma > 0 else 0.0
    mnorm = (beta - 1.0) / (math.pi * alpha * alpha) if alpha > 0 else 0.0
    for i in range(nstar):
        if flux[i] <= 0.0:
            continue
        mx = 0.0
        my = 0.0
        for s in range(nsamp):
            mx += xs[i, s]
            my += ys[i, s]
        cx = int(math.floor(mx / nsamp + 0.5))
        cy = int(math.floor(my / nsamp + 0.5))
        h = hw[i]
        x0 = max(cx - h, 0)
        x1 = min(cx + h, nx - 1)
        y0 = max(cy - h, 0)
        y1 = min(cy + h, ny - 1)
        if x0 > x1 or y0 > y1:
            continue
        w = flux[i] / nsamp
        wx = x1 - x0 + 1
        wy = y1 - y0 + 1
        stamp = np.zeros((wy, wx))
        if psf == PSF_GAUSSIAN:
            ex = np.empty(wx)
            ey = np.empty(wy)
            rp = rpsf[i]
            for s in range(nsamp):
                xc = xs[i, s]
                yc = ys[i, s]
                # this sample's own box (the stamp also spans the trail and defocus)
                kx0 = max(int(math.floor(xc - rp)) - x0, 0)
                kx1 = min(int(math.ceil(xc + rp)) - x0, wx - 1)
                ky0 = max(int(math.floor(yc - rp)) - y0, 0)
                ky1 = min(int(math.ceil(yc + rp)) - y0, wy - 1)
                if kx0 > kx1 or ky0 > ky1:
                    continue
                prev = math.erf((x0 + kx0 - 0.5 - xc) * inv)
                for k in range(kx0, kx1 + 1):
                    cur = math.erf((x0 + k + 0.5 - xc) * inv)
                    ex[k] = 0.5 * (cur - prev)
                    prev = cur
                prev = math.erf((y0 + ky0 - 0.5 - yc) * inv)
                for k in range(ky0, ky1 + 1):
                    cur = math.erf((y0 + k + 0.5 - yc) * inv)
                    ey[k] = 0.5 * (cur - prev)
                    prev = cur
                for a in range(ky0, ky1 + 1):
                    ya = ey[a]
                    for b in range(kx0, kx1 + 1):
                        stamp[a, b] += ya * ex[b]
        else:
            ia2 = 1.0 / (alpha * alpha)
            sub = 1.0 / nsub
            area = sub * sub
            mxs = mx / nsamp
            mys = my / nsamp
            rc2 = rcore[i] * rcore[i]
            for a in range(wy):
                for b in range(wx):
                    ddx = x0 + b - mxs
                    ddy = y0 + a - mys
                    r2 = ddx * ddx + ddy * ddy
                    if r2 > rc2:
                        # wing: slowly varying, at the mean position, pixel-centre rule
                        stamp[a, b] = nsamp * mnorm * (1.0 + r2 * ia2) ** (-beta)
                        continue
                    acc = 0.0
                    for s in range(nsamp):
                        xc = xs[i, s]
                        yc = ys[i, s]
                        for p in range(nsub):
                            dy = y0 + a - 0.5 + (p + 0.5) * sub - yc
                            for q in range(nsub):
                                dx = x0 + b - 0.5 + (q + 0.5) * sub - xc
                                acc += (1.0 + (dx * dx + dy * dy) * ia2) ** (-beta)
                    stamp[a, b] = acc * area * mnorm
        for a in range(wy):
            for b in range(wx):
                img[y0 + a, x0 + b] += w * stamp[a, b]


# --------------------------------------------------------------------------- noise

def adu_tables(lam_levels_e, gain_e_per_adu, read_noise_e, bias_adu, adc_max):
    """Cumulative distributions of the ADU value of Poisson(λ_j) + N(0, σ²) electrons.

    ADU = clip(floor(bias + e/gain + 0.5), 0, adc_max).  Returns ``(cdf, guide, adu0)``:
    ``cdf[j, n]`` = P(ADU ≤ adu0 + n) for level j (the last column is exactly 1), and
    ``guide[j, i]`` = the first n with ``cdf[j, n] > i / G`` (G = 8 × the number of columns)."""
    lam = np.asarray(lam_levels_e, float)
    lo, hi = float(lam.min()), float(lam.max())
    k_lo = max(0, int(math.floor(lo - 12.0 * math.sqrt(lo) - 12.0)))
    k_hi = int(math.ceil(hi + 12.0 * math.sqrt(hi) + 12.0))
    k = np.arange(k_lo, k_hi + 1, dtype=float)
    sig = float(read_noise_e)
    n_lo = int(math.floor(bias_adu + (k_lo - 10.0 * sig) / gain_e_per_adu)) - 1
    n_hi = int(math.ceil(bias_adu + (k_hi + 10.0 * sig) / gain_e_per_adu)) + 1
    n_lo, n_hi = max(n_lo, 0), min(n_hi, int(adc_max))
    n = np.arange(n_lo, n_hi + 1, dtype=float)
    # electron interval of each ADU bin: bias + e/g in [n − 0.5, n + 0.5); the end bins absorb
    # the tails (this is the clipping at 0 / adc_max when the range reaches them)
    e_lo = (n - 0.5 - bias_adu) * gain_e_per_adu
    e_hi = (n + 0.5 - bias_adu) * gain_e_per_adu
    e_lo[0], e_hi[-1] = -np.inf, np.inf
    if sig > 0:
        g = special.ndtr((e_hi[:, None] - k[None, :]) / sig) - special.ndtr((e_lo[:, None] - k[None, :]) / sig)
    else:
        g = ((k[None, :] >= e_lo[:, None]) & (k[None, :] < e_hi[:, None])).astype(float)
    pois = stats.poisson.pmf(k[:, None], lam[None, :])  # (K, L)
    pmf = (g @ pois).T  # (L, B)
    cdf = np.cumsum(pmf, axis=1)
    cdf /= cdf[:, -1:]
    cdf[:, -1] = 1.0
    ncol = 8 * cdf.shape[1]  # fine guide: the linear search rarely takes a step
    guide = np.empty((len(lam), ncol), dtype=np.int32)
    grid = np.arange(ncol) / ncol
    for j in range(len(lam)):
        guide[j] = np.searchsorted(cdf[j], grid, side="right")
    return cdf, guide, n_lo


def sky_levels(lam_min_e: float, lam_max_e: float):
    """Level grid (λ_min, Δ, number of levels) covering [lam_min_e, lam_max_e]."""
    span = max(lam_max_e - lam_min_e, 0.0)
    step = max(MAX_LEVEL_STEP_E, span / (MAX_LEVELS - 1))
    nlev = int(math.floor(span / step)) + 1
    return lam_min_e, step, nlev


def _block_rows(nx: int) -> int:
    """Rows per block of uniforms (~8 MB); the defect pass regenerates the same blocks."""
    return max(1, (1 << 20) // nx)


@njit(cache=True)
def _seed(seed):
    np.random.seed(seed)


@njit(cache=True)
def _expose_kernel(out, star_e, ublock, y0, a, bx, by, lam_min, step, nlev, cdf, guide, adu0,
                   read_noise_e, gain, bias, full_well_e, adc_max, record, rec_e, rec_r):
    nby, nx = ublock.shape
    ncol = guide.shape[1]
    inv_gain = 1.0 / gain
    inv_step = 1.0 / step
    for yy in range(nby):
        y = y0 + yy
        rowlam = a + by * y
        for x in range(nx):
            lam = rowlam + bx * x
            if lam < 0.0:
                lam = 0.0
            j = int((lam - lam_min) * inv_step)
            if j >= nlev:
                j = nlev - 1
            if j < 0:
                j = 0
            lj = lam_min + j * step
            delta = lam - lj
            if delta < 0.0:
                delta = 0.0
            s = star_e[y, x]
            u = ublock[yy, x]
            if s <= 0.0:
                # no extra electron with probability e^{-delta}; e^{-delta} >= 1 - delta, so
                # u < 1 - delta needs no exp (squeeze), and u/(1 - delta) is then uniform
                t = -1.0
                q = 1.0 - delta
                if u < q:
                    t = u / q
                else:
                    p0 = math.exp(-delta)
                    if u < p0:
                        t = (u - q) / (math.expm1(-delta) + delta)
                if t >= 0.0:
                    if t >= 1.0:
                        t = 0.9999999999999999
                    g = guide[j, int(t * ncol)]
                    while cdf[j, g] <= t:
                        g += 1
                    out[y, x] = adu0 + g
                    continue
            p0 = math.exp(-delta)
            if s <= 0.0:
                # k >= 1 extra electrons of Poisson(delta), by inversion of the conditional law
                u2 = (u - p0) / (-math.expm1(-delta))
                pk = delta * p0 / (-math.expm1(-delta))  # P(k = 1 | k >= 1)
                c = pk
                kk = 1
                while u2 >= c and kk < 1000:
                    kk += 1
                    pk *= delta / kk
                    c += pk
                e = float(np.random.poisson(lj) + kk)
            else:
                e = float(np.random.poisson(lam + s))
            if record:
                # the direct path's electrons (before the full-well clip) for the defect pass
                rec_e[y, x] = e
            if e > full_well_e:
                e = full_well_e
            r = read_noise_e * np.random.normal()
            if record:
                rec_r[y, x] = r
            v = math.floor(bias + (e + r) * inv_gain + 0.5)
            if v < 0.0:
                v = 0.0
            if v > adc_max:
                v = adc_max
            out[y, x] = v


@njit(cache=True)
def _expected_kernel(out, star_e, a, bx, by, gain, bias, full_well_e, adc_max):
    ny, nx = out.shape
    for y in range(ny):
        for x in range(nx):
            lam = a + bx * x + by * y
            if lam < 0.0:
                lam = 0.0
            e = lam + star_e[y, x]
            if e > full_well_e:
                e = full_well_e
            v = bias + e / gain
            if v > adc_max:
                v = adc_max
            out[y, x] = v


class NoiseModel:
    """Exact detector noise for a sky plane λ(x, y) = a + bx·x + by·y (electrons) plus a sparse
    image of other expected electrons; tables are built once and reused for every frame."""

    def __init__(self, shape, a_e, bx_e, by_e, *, gain_e_per_adu, read_noise_e, bias_adu,
                 full_well_e, adc_max):
        ny, nx = shape
        corners = [a_e + bx_e * x + by_e * y for x in (0, nx - 1) for y in (0, ny - 1)]
        self.shape = (ny, nx)
        self.a, self.bx, self.by = float(a_e), float(bx_e), float(by_e)
        self.lam_min, self.step, self.nlev = sky_levels(max(min(corners), 0.0), max(max(corners), 0.0))
        levels = self.lam_min + self.step * np.arange(self.nlev)
        self.gain, self.read_noise_e, self.bias = float(gain_e_per_adu), float(read_noise_e), float(bias_adu)
        self.full_well_e, self.adc_max = float(full_well_e), float(adc_max)
        self.cdf, self.guide, self.adu0 = adu_tables(levels, self.gain, self.read_noise_e, self.bias, self.adc_max)

    def expose(self, star_e: np.ndarray, seed: int, dtype=np.uint16, record=None) -> np.ndarray:
        """Noisy ADU image (``dtype``) for the expected non-sky electrons ``star_e``.

        ``record``: optional pair of float32 images (electrons, read noise) that receive, for
        every pixel drawn on the direct path, its photo-electrons (before the full-well clip)
        and its read-noise deviate (e-); the other pixels are left untouched (the defect pass,
        :func:`apply_defects`, starts from them).  The image itself does not depend on it."""
        out = np.empty(self.shape, dtype=dtype)
        ss = np.random.SeedSequence(int(seed))
        rng = np.random.default_rng(ss)
        _seed(int(ss.generate_state(1)[0]))  # numba's stream for the (few) direct-path pixels
        ny, nx = self.shape
        rows = _block_rows(nx)
        ublock = np.empty((rows, nx))
        if record is None:
            rec_e = rec_r = np.zeros((1, 1), np.float32)
        else:
            rec_e, rec_r = record
        for y0 in range(0, ny, rows):
            ub = ublock[: min(rows, ny - y0)]
            rng.random(out=ub)
            _expose_kernel(out, star_e, ub, y0, self.a, self.bx, self.by, self.lam_min, self.step,
                           self.nlev, self.cdf, self.guide, self.adu0, self.read_noise_e, self.gain,
                           self.bias, self.full_well_e, self.adc_max, record is not None, rec_e, rec_r)
        return out

    def expected(self, star_e: np.ndarray, dtype=np.float32) -> np.ndarray:
        """Noise-free image: bias + expected electrons / gain, clipped (ADU, not rounded)."""
        out = np.empty(self.shape, dtype=np.float64)
        _expected_kernel(out, star_e, self.a, self.bx, self.by, self.gain, self.bias,
                         self.full_well_e, self.adc_max)
        if np.dtype(dtype).kind in "ui":
            out = np.floor(out + 0.5)
        return out.astype(dtype)


# --------------------------------------------------------------------------- detector defects
#
# The defect pass starts from the defect-free frame drawn by NoiseModel.expose (the "twin":
# bit-identical to a session without defects) and changes only what a defect physically
# changes, re-using the twin's random numbers wherever it can (common random numbers):
#
# * a pixel the twin drew directly (stars, hot pixels, cosmic rays, ~1 % of the sky) keeps its
#   photo-electrons e and read-noise deviate r; vignetting thins e binomially to the lower mean
#   (Binomial(Poisson(μ), p) = Poisson(p·μ), exact), additive light or charge (glow, trails,
#   cosmic rays, hot and warm pixels) adds an independent Poisson draw;
# * a sky pixel the twin drew from the tables is re-drawn from tables of the vignetted, glowing
#   sky with the *same* uniform deviate; a sky pixel that receives additive charge is drawn
#   directly (a fresh stream);
# * then charge above the full well bleeds along the column (no anti-blooming), read noise,
#   bias (+ the frame's bias offset), gain, rounding and clipping follow as in expose().
#
# Pixels nothing touches keep the twin's value exactly.

@njit(cache=True)
def _smooth_at(x, y, vig_k, vcx, vcy, glow_e, gx, gy, inv_len):
    """Vignetting factor v (≤ 1) and amplifier glow (e-) at pixel (x, y)."""
    v = 1.0
    if vig_k > 0.0:
        dx = x - vcx
        dy = y - vcy
        v = 1.0 - vig_k * (dx * dx + dy * dy)
        if v < 0.0:
            v = 0.0
    g = 0.0
    if glow_e > 0.0:
        dx = x - gx
        dy = y - gy
        g = glow_e * math.exp(-math.sqrt(dx * dx + dy * dy) * inv_len)
    return v, g


@njit(cache=True)
def _defect_kernel(out, mode, E, R, colsat, ublock, nby, y0, use_u, rec_e, rec_r, star0, stars, add_e,
                   a, bx, by, dark_e, smooth, vig_k, vcx, vcy, glow_e, gx, gy, inv_len, lmap,
                   lam_min, step, nlev, cdf, guide, adu0, read_noise_e, full_well_e, base_full_well_e):
    """``lmap``: the changed sky level (sky·v + dark + glow) on the sensor (used when
    ``smooth``).  ``E``, ``R`` may be the same arrays as ``rec_e``, ``rec_r`` (each pixel is
    read before it is written)."""
    nx = out.shape[1]
    ncol = guide.shape[1]
    inv_step = 1.0 / step
    for yy in range(nby):
        y = y0 + yy
        for x in range(nx):
            add = add_e[y, x]
            eb = rec_e[y, x]
            m = 0
            if eb < 0.0 and add <= 0.0 and not smooth:
                mode[y, x] = 0
                continue
            lam0 = a + bx * x + by * y
            if lam0 < 0.0:
                lam0 = 0.0
            sky = lam0 - dark_e
            if sky < 0.0:
                sky = 0.0
            v = 1.0
            g = 0.0
            lam1 = lam0
            if smooth:
                lam1 = lmap[y, x]
                if eb >= 0.0:
                    v, g = _smooth_at(float(x), float(y), vig_k, vcx, vcy, glow_e, gx, gy, inv_len)
            if eb >= 0.0:
                # drawn directly in the twin: keep its electrons, thin and add
                e = eb
                if v < 1.0:
                    s0 = star0[y, x]
                    st = stars[y, x]
                    mu0 = lam0 + s0
                    if mu0 > 0.0:
                        p = (v * (sky + st) + (lam0 - sky) + (s0 - st)) / mu0
                        if p < 1.0:
                            if p < 0.0:
                                p = 0.0
                            e = float(np.random.binomial(int(eb), p))
                extra = add + g
                if extra > 0.0:
                    e += float(np.random.poisson(extra))
                if e != eb or (e > full_well_e and full_well_e < base_full_well_e):
                    m = 2
                    E[y, x] = e
                    R[y, x] = rec_r[y, x]
            elif add > 0.0:
                E[y, x] = float(np.random.poisson(lam1 + add))
                R[y, x] = read_noise_e * np.random.normal()
                m = 2
            elif smooth and use_u:
                # the twin's uniform through the tables of the changed sky level
                u = ublock[yy, x]
                j = int((lam1 - lam_min) * inv_step)
                if j >= nlev:
                    j = nlev - 1
                if j < 0:
                    j = 0
                lj = lam_min + j * step
                delta = lam1 - lj
                if delta < 0.0:
                    delta = 0.0
                t = -1.0
                q = 1.0 - delta
                p0 = 1.0
                if u < q:
                    t = u / q
                else:
                    p0 = math.exp(-delta)
                    if u < p0:
                        t = (u - q) / (math.expm1(-delta) + delta)
                if t >= 0.0:
                    if t >= 1.0:
                        t = 0.9999999999999999
                    gi = guide[j, int(t * ncol)]
                    while cdf[j, gi] <= t:
                        gi += 1
                    out[y, x] = adu0 + gi
                    m = 1
                else:
                    u2 = (u - p0) / (-math.expm1(-delta))
                    pk = delta * p0 / (-math.expm1(-delta))
                    c = pk
                    kk = 1
                    while u2 >= c and kk < 1000:
                        kk += 1
                        pk *= delta / kk
                        c += pk
                    E[y, x] = float(np.random.poisson(lj) + kk)
                    R[y, x] = read_noise_e * np.random.normal()
                    m = 2
            mode[y, x] = m
            if m == 2 and E[y, x] > full_well_e:
                colsat[x] = 1


@njit(cache=True)
def _bleed_kernel(mode, E, R, bled, colsat, rec_e, rec_r, a, bx, by, smooth, lmap, read_noise_e,
                  full_well_e, blooming):
    """Charge above the full well: with ``blooming``, half of the excess spills up and half
    down the column, filling each pixel to the full well (charge reaching the sensor edge is
    lost); without, it is clipped.  Marks the saturated and the filled pixels in ``bled``."""
    ny, nx = E.shape
    fw = full_well_e
    for x in range(nx):
        if colsat[x] == 0:
            continue
        for y in range(ny):
            if mode[y, x] != 2 or E[y, x] <= fw:
                continue
            ex = E[y, x] - fw
            E[y, x] = fw
            bled[y, x] = 1
            if not blooming:
                continue
            for d in (1, -1):
                rem = 0.5 * ex
                k = y + d
                while rem > 0.0 and 0 <= k < ny:
                    if mode[k, x] != 2:
                        # a pixel the pass left alone: its electrons (the twin's, or fresh sky)
                        if rec_e[k, x] >= 0.0:
                            E[k, x] = rec_e[k, x]
                            R[k, x] = rec_r[k, x]
                        else:
                            if smooth:
                                lam = float(lmap[k, x])
                            else:
                                lam = a + bx * x + by * k
                                if lam < 0.0:
                                    lam = 0.0
                            E[k, x] = float(np.random.poisson(lam))
                            R[k, x] = read_noise_e * np.random.normal()
                        mode[k, x] = 2
                    room = fw - E[k, x]
                    if room > 0.0:
                        take = room if room < rem else rem
                        E[k, x] += take
                        rem -= take
                        bled[k, x] = 1
                    k += d


@njit(cache=True)
def _finalize_kernel(out, mode, E, R, gain, bias, full_well_e, adc_max, offset):
    ny, nx = out.shape
    inv_gain = 1.0 / gain
    for y in range(ny):
        for x in range(nx):
            m = mode[y, x]
            if m == 2:
                e = E[y, x]
                if e > full_well_e:
                    e = full_well_e
                v = math.floor(bias + (e + R[y, x]) * inv_gain + 0.5)
                if v < 0.0:
                    v = 0.0
                if v > adc_max:
                    v = adc_max
            else:
                v = float(out[y, x])
            if offset != 0.0:
                v += offset
                if v < 0.0:
                    v = 0.0
                if v > adc_max:
                    v = adc_max
            out[y, x] = v


class DefectNoise:
    """The defect pass on top of a :class:`NoiseModel` (see the comment above).

    ``vignetting``: (k, cx, cy) with v = 1 − k·((x − cx)² + (y − cy)²) on sky photons and
    stars; ``glow``: (e-, gx, gy, e-folding length px), glow = e·exp(−d/length), d the
    distance (px) from (gx, gy); ``dark_e``: the dark current included in the sky plane (not
    vignetted); ``full_well_e``: the defect sensor's full well (≤ the twin's); ``blooming``:
    charge above it bleeds along the columns.  The maps and work images are made once and
    re-used for every frame."""

    def __init__(self, base: NoiseModel, *, dark_e=0.0, vignetting=(0.0, 0.0, 0.0), glow=(0.0, 0.0, 0.0, 1.0),
                 full_well_e=None, blooming=False, max_levels=2048):
        self.base = base
        ny, nx = base.shape
        self.dark_e = float(dark_e)
        self.vig = tuple(float(v) for v in vignetting)
        g0, gx, gy, length = (float(v) for v in glow)
        self.glow = (g0, gx, gy, max(length, 1e-9))
        self.smooth = self.vig[0] > 0.0 or g0 > 0.0
        self.full_well_e = min(float(full_well_e), base.full_well_e) if full_well_e else base.full_well_e
        self.blooming = bool(blooming)
        if self.smooth:
            yy, xx = np.ogrid[0:ny, 0:nx]
            gmap = g0 * np.exp(-np.hypot(xx - gx, yy - gy) / self.glow[3]) if g0 > 0 else 0.0
            lam0 = np.maximum(base.a + base.bx * xx + base.by * yy, 0.0)
            sky = np.maximum(lam0 - self.dark_e, 0.0)
            self.lmap = (self.vignetting_map(np.float64) * sky + (lam0 - sky) + gmap).astype(np.float32)
            del gmap, lam0, sky
            lo = max(float(self.lmap.min()) - 1e-3, 0.0)
            hi = float(self.lmap.max()) + 1e-3
            span = hi - lo
            step = max(MAX_LEVEL_STEP_E, span / (max_levels - 1))
            nlev = int(math.floor(span / step)) + 1
            self.lam_min, self.step, self.nlev = lo, step, nlev
            levels = lo + step * np.arange(nlev)
            self.cdf, self.guide, self.adu0 = adu_tables(levels, base.gain, base.read_noise_e, base.bias, base.adc_max)
        else:
            self.lmap = np.zeros((1, 1), np.float32)
            self.lam_min, self.step, self.nlev = 0.0, 1.0, 1
            self.cdf = np.ones((1, 1))
            self.guide = np.zeros((1, 8), np.int32)
            self.adu0 = 0
        self._work = None

    def vignetting_map(self, dtype=np.float32):
        """v(x, y) on the whole sensor."""
        ny, nx = self.base.shape
        k, cx, cy = self.vig
        yy, xx = np.ogrid[0:ny, 0:nx]
        return np.clip(1.0 - k * ((xx - cx) ** 2 + (yy - cy) ** 2), 0.0, None).astype(dtype)

    def work(self):
        """Work images re-used from frame to frame: (electrons, read noise, mode, the stars'
        part, additive electrons)."""
        if self._work is None:
            sh = self.base.shape
            self._work = tuple(np.empty(sh, t) for t in (np.float32, np.float32, np.uint8, np.float32, np.float32))
        return self._work

    def expose(self, star0, stars, add_e, seed: int, defect_seed: int, dtype=np.uint16, offset_adu: int = 0):
        """(ADU image, None or (the columns with saturated pixels, the mask of saturated and
        bled pixels in these columns)).

        ``star0``: the twin's non-sky electrons (stars + its hot pixels and cosmic rays),
        ``stars``: the stars' part of it (vignetted here), ``add_e``: additive defect
        electrons (not vignetted here), ``seed``: the twin's pixel seed, ``defect_seed``: the
        defect pass's own stream, ``offset_adu``: this frame's bias offset (integer ADU)."""
        b = self.base
        ny, nx = b.shape
        rec_e, rec_r, mode = self.work()[:3]
        E, R = rec_e, rec_r  # in place: the recorded values become the pass's
        rec_e.fill(-1.0)
        out = b.expose(star0, seed, dtype=dtype, record=(rec_e, rec_r))
        colsat = np.zeros(nx, np.uint8)
        rows = _block_rows(nx)
        use_u = self.smooth
        rng = np.random.default_rng(np.random.SeedSequence(int(seed)))  # the twin's uniforms, block by block
        ublock = np.empty((rows, nx)) if use_u else np.zeros((1, 1))
        _seed(int(np.random.SeedSequence(int(defect_seed)).generate_state(1)[0]))
        for y0 in range(0, ny, rows):
            nby = min(rows, ny - y0)
            if use_u:
                ub = ublock[:nby]
                rng.random(out=ub)
            else:
                ub = ublock
            _defect_kernel(out, mode, E, R, colsat, ub, nby, y0, use_u, rec_e, rec_r, star0, stars, add_e,
                           b.a, b.bx, b.by, self.dark_e, self.smooth, self.vig[0], self.vig[1], self.vig[2],
                           self.glow[0], self.glow[1], self.glow[2], 1.0 / self.glow[3], self.lmap,
                           self.lam_min, self.step, self.nlev, self.cdf, self.guide, self.adu0,
                           b.read_noise_e, self.full_well_e, b.full_well_e)
        bled = None
        if colsat.any():
            bled = np.zeros(b.shape, np.uint8)
            _bleed_kernel(mode, E, R, bled, colsat, rec_e, rec_r, b.a, b.bx, b.by, self.smooth, self.lmap,
                          b.read_noise_e, self.full_well_e, self.blooming)
            cols = np.flatnonzero(colsat)
            bled = (cols, bled[:, cols])
        _finalize_kernel(out, mode, E, R, b.gain, b.bias, self.full_well_e, b.adc_max, float(offset_adu))
        return out, bled
