"""Numba kernels of :mod:`dzc.identify` (JIT; :mod:`dzc.identify` takes them through
:mod:`dzc._aot`, the ahead-of-time compiled module when it is built)."""
from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def doubled_rows(rows):  # pragma: no cover - compiled
    """``rows`` (n, k) followed by n uninitialised rows: the growth step of the compiled
    kernels' output buffers (here and in :mod:`dzc.blind`)."""
    return np.concatenate((rows, np.empty_like(rows)))


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _match_ref_triangles(pr, nb, icode, ent, starts, G, tol, log_tol):  # pragma: no cover - compiled
    """Triangles of each reference point with pairs of its neighbours ``nb`` (n, K), matched
    against the image triangle codes ``icode`` (T, 3: a/c, b/c, log c for sides a ≤ b ≤ c),
    bucketed on a grid of cell size ``tol`` in (a/c, b/c): cell ``g0 * G + g1`` lists the codes
    ``ent[starts[cell]:starts[cell + 1]]`` of that cell and of its 8 neighbours.

    Returns (image triangle index, ref vertex 0, 1, 2 ordered like the image's, ref orientation)
    for every pair whose side ratios agree within ``tol`` and log c within ``log_tol``.
    """
    n, K = nb.shape
    lc_lo = np.min(icode[:, 2]) - log_tol
    lc_hi = np.max(icode[:, 2]) + log_tol
    c_lo = math.exp(lc_lo)
    c_hi = math.exp(lc_hi)
    out = np.empty((1024, 5), dtype=np.int64)
    m = 0
    invt = 1.0 / tol
    for i in range(n):
        xi, yi = pr[i, 0], pr[i, 1]
        for a in range(K):
            j = nb[i, a]
            xj, yj = pr[j, 0], pr[j, 1]
            dij = math.sqrt((xi - xj) ** 2 + (yi - yj) ** 2)
            for b in range(a + 1, K):
                k = nb[i, b]
                xk, yk = pr[k, 0], pr[k, 1]
                # side opposite each vertex: i ↔ |jk|, j ↔ |ik|, k ↔ |ij|
                L0 = math.sqrt((xj - xk) ** 2 + (yj - yk) ** 2)
                L1 = math.sqrt((xi - xk) ** 2 + (yi - yk) ** 2)
                L2 = dij
                v0, v1, v2 = i, j, k
                # sort (vertex, opposite side) by side length (3-element network)
                if L0 > L1:
                    L0, L1 = L1, L0
                    v0, v1 = v1, v0
                if L1 > L2:
                    L1, L2 = L2, L1
                    v1, v2 = v2, v1
                if L0 > L1:
                    L0, L1 = L1, L0
                    v0, v1 = v1, v0
                if L2 < c_lo or L2 > c_hi or L0 <= 0.02 * L2:
                    continue
                r0 = L0 / L2
                r1 = L1 / L2
                # image codes are replicated into the 3×3 cells around their own (cell size
                # tol), so a code within ±tol of (r0, r1) is always in the cell of (r0, r1)
                cell = int(r0 * invt) * G + int(r1 * invt)
                lc = 0.0
                have_lc = False
                for e in range(starts[cell], starts[cell + 1]):
                    t = ent[e]
                    if abs(icode[t, 0] - r0) > tol or abs(icode[t, 1] - r1) > tol:
                        continue
                    if not have_lc:
                        lc = math.log(L2)
                        have_lc = True
                    if abs(icode[t, 2] - lc) > log_tol:
                        continue
                    cr = ((pr[v1, 0] - pr[v0, 0]) * (pr[v2, 1] - pr[v0, 1])
                          - (pr[v1, 1] - pr[v0, 1]) * (pr[v2, 0] - pr[v0, 0]))
                    if m == len(out):
                        out = doubled_rows(out)
                    out[m, 0] = t
                    out[m, 1] = v0
                    out[m, 2] = v1
                    out[m, 3] = v2
                    out[m, 4] = 1 if cr > 0 else -1
                    m += 1
    return out[:m]
