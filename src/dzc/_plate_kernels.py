"""Numba kernel of :mod:`dzc.plate`: the weighted least-squares fit of a plate model (JIT;
:mod:`dzc.plate` takes it through :mod:`dzc._aot`, the ahead-of-time compiled module when it is
built).

One call fits ~150–800 stars with a few Gauss–Newton steps of a 4–7 parameter model; written
with numpy arrays each step is ~30 small array operations, ~0.45 ms a call of which nearly all
is Python holding the GIL (a solve makes ~350 calls: in its two worker threads, which then wait
for each other, and in the main thread's refraction iteration).  Here it is ~0.08 ms, without
the GIL (issue 19).  The arithmetic is that of the numpy version it replaces — column-scaled normal
equations, the step's convergence test on the Jacobian before the step — and gave the same
model positions to 1.4e-12" in the 349 calls of a realistic 4096² session's solve;
``tests/test_plate.py`` checks it against scipy's ``least_squares``.

Models (``model`` code): 0 similarity (p, q, b_ξ, b_η), 1 affine (a11, a12, a21, a22, b_ξ, b_η),
2 affine + radial (… , k1): ``(ξ, η) = A · d · (1 + k1 |d|²) + b`` for pixel offsets ``d`` from
the principal point; ``flip`` (±1) the similarity's handedness.
"""
from __future__ import annotations

import math

import numba
import numpy as np

#: the model codes (``dzc.plate._MODEL_CODE`` gives them by name without importing numba)
SIMILARITY, AFFINE, AFFINE_RADIAL = 0, 1, 2


@numba.njit(cache=True, nogil=True)
def _rows(model, p, dx, dy, flip, jr):  # pragma: no cover - compiled
    """The model position (ξ, η) of one star; its two Jacobian rows into ``jr`` (2, P)."""
    P = jr.shape[1]
    for a in range(2):
        for b in range(P):
            jr[a, b] = 0.0
    if model == SIMILARITY:
        jr[0, 0] = dx
        jr[0, 1] = -flip * dy
        jr[0, 2] = 1.0
        jr[1, 0] = flip * dy
        jr[1, 1] = dx
        jr[1, 3] = 1.0
        return p[0] * dx - p[1] * flip * dy + p[2], p[1] * dx + p[0] * flip * dy + p[3]
    r2 = dx * dx + dy * dy
    g = 1.0 + p[6] * r2 if model == AFFINE_RADIAL else 1.0
    gx = dx * g
    gy = dy * g
    jr[0, 0] = gx
    jr[0, 1] = gy
    jr[0, 4] = 1.0
    jr[1, 2] = gx
    jr[1, 3] = gy
    jr[1, 5] = 1.0
    if model == AFFINE_RADIAL:
        jr[0, 6] = (p[0] * dx + p[1] * dy) * r2
        jr[1, 6] = (p[2] * dx + p[3] * dy) * r2
    return p[0] * gx + p[1] * gy + p[4], p[2] * gx + p[3] * gy + p[5]


@numba.njit(cache=True, nogil=True)
def _inverse(N, out):  # pragma: no cover - compiled
    """``out`` = N⁻¹ by Gauss–Jordan elimination with partial pivoting; False when N is singular."""
    P = N.shape[0]
    A = N.copy()
    for i in range(P):
        for j in range(P):
            out[i, j] = 1.0 if i == j else 0.0
    for c in range(P):
        piv = c
        big = abs(A[c, c])
        for r in range(c + 1, P):
            if abs(A[r, c]) > big:
                big = abs(A[r, c])
                piv = r
        if big == 0.0:
            return False
        if piv != c:
            for j in range(P):
                t = A[c, j]
                A[c, j] = A[piv, j]
                A[piv, j] = t
                t = out[c, j]
                out[c, j] = out[piv, j]
                out[piv, j] = t
        inv = 1.0 / A[c, c]
        for j in range(P):
            A[c, j] *= inv
            out[c, j] *= inv
        for r in range(P):
            if r != c:
                f = A[r, c]
                if f != 0.0:
                    for j in range(P):
                        A[r, j] -= f * A[c, j]
                        out[r, j] -= f * out[c, j]
    return True


@numba.njit(cache=True, nogil=True)
def _normal_equations(model, p, d, zeta, w, flip, N, rhs, colscale, jr):  # pragma: no cover - compiled
    """The column-scaled normal equations of Σ w |J δ − (ζ − f)|² at ``p``: ``N`` = AsᵀAs and
    ``rhs`` = Asᵀ(r√w) with As = J√w / colscale, colscale the columns' norms (1 for an empty one)."""
    n = d.shape[0]
    P = p.shape[0]
    for b in range(P):
        colscale[b] = 0.0
        rhs[b] = 0.0
        for c in range(P):
            N[b, c] = 0.0
    for i in range(n):
        _rows(model, p, d[i, 0], d[i, 1], flip, jr)
        for a in range(2):
            for b in range(P):
                colscale[b] += w[i] * jr[a, b] * jr[a, b]
    for b in range(P):
        colscale[b] = math.sqrt(colscale[b])
        if colscale[b] == 0.0:
            colscale[b] = 1.0
    for i in range(n):
        f0, f1 = _rows(model, p, d[i, 0], d[i, 1], flip, jr)
        for a in range(2):
            ra = zeta[i, 0] - f0 if a == 0 else zeta[i, 1] - f1
            for b in range(P):
                jb = jr[a, b] / colscale[b]
                if jb == 0.0:
                    continue
                rhs[b] += w[i] * jb * ra
                for c in range(b, P):
                    N[b, c] += w[i] * jb * (jr[a, c] / colscale[c])
    for b in range(P):
        for c in range(b):
            N[b, c] = N[c, b]


@numba.njit(cache=True, nogil=True)
def fit_once(model, d, zeta, w, params0, flip, max_iter):  # pragma: no cover - compiled
    """Weighted least-squares fit of ``model`` (code) to the standard coordinates ``zeta`` (n, 2;
    rad) of the stars at pixel offsets ``d`` (n, 2), weights ``w`` (n,; rad⁻², one per star and
    both coordinates), from ``params0``: one step for the linear models, Gauss–Newton for the
    radial one (at most ``max_iter`` steps, until no star's model position moves by 1e-13 rad).

    Returns ``(params, cov, N, status)``: ``cov`` = (JᵀWJ)⁻¹ at the solution, ``N`` its
    column-scaled normal matrix (for a condition check), ``status`` 0, or −1 when a normal matrix
    was singular (then ``params`` / ``cov`` are not a solution)."""
    P = params0.shape[0]
    p = params0.copy()
    N = np.empty((P, P))
    Ninv = np.empty((P, P))
    rhs = np.empty(P)
    cs = np.empty(P)
    jr = np.empty((2, P))
    delta = np.empty(P)
    for _ in range(max_iter if model == AFFINE_RADIAL else 1):
        _normal_equations(model, p, d, zeta, w, flip, N, rhs, cs, jr)
        if not _inverse(N, Ninv):
            return p, Ninv, N, -1
        for b in range(P):
            s = 0.0
            for c in range(P):
                s += Ninv[b, c] * rhs[c]
            delta[b] = s / cs[b]
        moved = 0.0
        if model == AFFINE_RADIAL:   # the step's largest move of a model position (J of the step)
            for i in range(d.shape[0]):
                _rows(model, p, d[i, 0], d[i, 1], flip, jr)
                for a in range(2):
                    s = 0.0
                    for b in range(P):
                        s += jr[a, b] * delta[b]
                    moved = max(moved, abs(s))
        for b in range(P):
            p[b] += delta[b]
        if model == AFFINE_RADIAL and moved < 1e-13:
            break
    _normal_equations(model, p, d, zeta, w, flip, N, rhs, cs, jr)
    if not _inverse(N, Ninv):
        return p, Ninv, N, -1
    for b in range(P):
        for c in range(P):
            Ninv[b, c] /= cs[b] * cs[c]
    return p, Ninv, N, 0
