"""numba kernels of Rippa's closed-form leave-one-out residuals (the O(n³) part of
:func:`bullet_cbf.causality.kernels.cms_rows_rippa`): the Cholesky factor of the Gram
matrix G = Φ + λI, the inverse of the factor, e_m = c_m / (G⁻¹)_mm with c = G⁻¹Y.

Blocked for the cache and vectorised, with the arithmetic of the unblocked loops.  The
factor and its inverse are both left-looking: a block of 16 rows is updated by the
finished rows above it, four of them per pass over two rows at a time (one load and
store of each row per four terms; the four rows stay in L1 while the block streams
past).  Every entry still receives its terms one at a time in k order, as in the
column-by-column loops these replaced (:func:`bullet_cbf.jit.cholesky`, then dot
products for L⁻¹), so up to :data:`FUSED_ABOVE` points the results are the bits of
those loops (the output digests do not move).  The passes vectorise only across
independent entries and no sum is reordered, so an AVX2 and an AVX-512 machine get the
same bits; above :data:`FUSED_ABOVE` they still do (a fused multiply-add is exact).

LAPACK, measured against these (2-core development machine, best of 25-200 interleaved
calls, OpenBLAS 0.3.31): the factor, dpotrf in place vs this unfused kernel, 0.054 vs
0.074 ms at n = 100, 0.29 vs 0.42 ms at 200, 1.7 vs 2.8 ms at 400 (2.2 fused); L⁻¹,
dtrtri vs this kernel, 0.60 vs 0.38 ms at 200, 2.9 vs 2.4 ms at 400 (2.2 fused).  The
whole ``cms_rows`` with G factored by dpotrf in place between two kernels, over the one
kernel (no fusing): 1.33 at n = 28 (the extra calls cost more than the factor), 1.01 at
80, 0.95 at 128, 0.86-0.91 at 200, 0.70-0.84 at 400, with the machine's other load
moderate.  Under heavier load, with OpenBLAS's default two threads on the two busy cores,
that dpotrf path took 244 ms at n = 200 and 680 ms at 400 (best of 8 and 3 calls) in the
bench run right after one where the previous, scalar kernel took 12 and 170 ms: the
threads wait on each other.  So no crossover to LAPACK: fusing takes about half of
dpotrf's lead at n = 400 and none of its risk, and long windows keep the same results on
every machine (dpotrf's last digits depend on the CPU kernels OpenBLAS picks).
"""

from __future__ import annotations

import numpy as np

from bullet_cbf.jit import fma, kernel

FUSED_ABOVE = 90
"""Above this many points the two bulk passes fuse each term, fma(−a, x, d) for d − a·x
(one rounding, not two): 16-21 % faster factor and inverse at n = 200-400.  Up to it
(the monitor's 28 points, any window up to 4.6 s at 20 Hz) the bits stay those of the
unfused loops, which the output digests pin."""

BLOCK = 16
"""Rows of U (or of L⁻¹) computed together: each group of four finished rows is read
once per block (16 × 400 doubles = 50 KB at n = 400)."""


@kernel
def _subtract_rows(u, j, ka, kb):
    """u[j, j:] ← u[j, j:] − Σ_{ka ≤ k < kb} u[k, j]·u[k, j:], each entry's terms in k order."""
    dst = u[j, j:]
    k = ka
    while k + 4 <= kb:
        a0, a1, a2, a3 = u[k, j], u[k + 1, j], u[k + 2, j], u[k + 3, j]
        s0, s1, s2, s3 = u[k, j:], u[k + 1, j:], u[k + 2, j:], u[k + 3, j:]
        for r in range(dst.shape[0]):
            dst[r] = dst[r] - a0 * s0[r] - a1 * s1[r] - a2 * s2[r] - a3 * s3[r]
        k += 4
    while k < kb:
        a = u[k, j]
        src = u[k, j:]
        for r in range(dst.shape[0]):
            dst[r] = dst[r] - a * src[r]
        k += 1


@kernel
def _add_corner(x, i, k, a1, a2, a3):
    """Columns k+1..k+3 of row i of x plus rows k+1..k+3 times a1..a3: the triangle of the
    four rows k..k+3 past column k, where fewer of them are nonzero."""
    x[i, k + 1] = x[i, k + 1] + a1 * x[k + 1, k + 1] + a2 * x[k + 2, k + 1] + a3 * x[k + 3, k + 1]
    x[i, k + 2] = x[i, k + 2] + a2 * x[k + 2, k + 2] + a3 * x[k + 3, k + 2]
    x[i, k + 3] = x[i, k + 3] + a3 * x[k + 3, k + 3]


@kernel
def _add_rows(x, u, i, ka, kb):
    """x[i, :] ← x[i, :] + Σ_{ka ≤ k < kb} u[k, i]·x[k, :], each entry's terms in k order
    (x[k] is zero beyond column k: those terms are left out, not added as zeros)."""
    k = ka
    while k + 4 <= kb:
        a0, a1, a2, a3 = u[k, i], u[k + 1, i], u[k + 2, i], u[k + 3, i]
        s0, s1, s2, s3 = x[k, : k + 1], x[k + 1, : k + 1], x[k + 2, : k + 1], x[k + 3, : k + 1]
        dst = x[i, : k + 1]
        for c in range(k + 1):
            dst[c] = dst[c] + a0 * s0[c] + a1 * s1[c] + a2 * s2[c] + a3 * s3[c]
        _add_corner(x, i, k, a1, a2, a3)
        k += 4
    while k < kb:
        a = u[k, i]
        src = x[k, : k + 1]
        dst = x[i, : k + 1]
        for c in range(k + 1):
            dst[c] = dst[c] + a * src[c]
        k += 1


@kernel
def _subtract_rows2(u, j, k, fused):
    """Rows j and j + 1 of u minus rows k..k+3 (as _subtract_rows, two target rows per pass)."""
    a0, a1, a2, a3 = u[k, j], u[k + 1, j], u[k + 2, j], u[k + 3, j]
    b0, b1, b2, b3 = u[k, j + 1], u[k + 1, j + 1], u[k + 2, j + 1], u[k + 3, j + 1]
    u[j, j] = u[j, j] - a0 * u[k, j] - a1 * u[k + 1, j] - a2 * u[k + 2, j] - a3 * u[k + 3, j]
    ca = min((j + 4) // 4 * 4, u.shape[0])  # the rows' vectors from a multiple of 4 (−10 %)
    for c in range(j + 1, ca):
        x0, x1, x2, x3 = u[k, c], u[k + 1, c], u[k + 2, c], u[k + 3, c]
        u[j, c] = u[j, c] - a0 * x0 - a1 * x1 - a2 * x2 - a3 * x3
        u[j + 1, c] = u[j + 1, c] - b0 * x0 - b1 * x1 - b2 * x2 - b3 * x3
    s0, s1, s2, s3 = u[k, ca:], u[k + 1, ca:], u[k + 2, ca:], u[k + 3, ca:]
    d0 = u[j, ca:]
    d1 = u[j + 1, ca:]
    for r in range(d0.shape[0]):
        x0 = s0[r]
        x1 = s1[r]
        x2 = s2[r]
        x3 = s3[r]
        if fused:
            d0[r] = fma(-a3, x3, fma(-a2, x2, fma(-a1, x1, fma(-a0, x0, d0[r]))))
            d1[r] = fma(-b3, x3, fma(-b2, x2, fma(-b1, x1, fma(-b0, x0, d1[r]))))
        else:
            d0[r] = d0[r] - a0 * x0 - a1 * x1 - a2 * x2 - a3 * x3
            d1[r] = d1[r] - b0 * x0 - b1 * x1 - b2 * x2 - b3 * x3


@kernel
def _add_rows2(x, u, i, k, fused):
    """Rows i and i + 1 of x plus rows k..k+3 (as _add_rows, two target rows per pass)."""
    a0, a1, a2, a3 = u[k, i], u[k + 1, i], u[k + 2, i], u[k + 3, i]
    b0, b1, b2, b3 = u[k, i + 1], u[k + 1, i + 1], u[k + 2, i + 1], u[k + 3, i + 1]
    s0, s1, s2, s3 = x[k, : k + 1], x[k + 1, : k + 1], x[k + 2, : k + 1], x[k + 3, : k + 1]
    d0 = x[i, : k + 1]
    d1 = x[i + 1, : k + 1]
    for c in range(k + 1):
        y0 = s0[c]
        y1 = s1[c]
        y2 = s2[c]
        y3 = s3[c]
        if fused:
            d0[c] = fma(a3, y3, fma(a2, y2, fma(a1, y1, fma(a0, y0, d0[c]))))
            d1[c] = fma(b3, y3, fma(b2, y2, fma(b1, y1, fma(b0, y0, d1[c]))))
        else:
            d0[c] = d0[c] + a0 * y0 + a1 * y1 + a2 * y2 + a3 * y3
            d1[c] = d1[c] + b0 * y0 + b1 * y1 + b2 * y2 + b3 * y3
    _add_corner(x, i, k, a1, a2, a3)
    _add_corner(x, i + 1, k, b1, b2, b3)


@kernel
def cholesky_upper(u, fused):
    """u ← U = Lᵀ, the Cholesky factor of G = UᵀU in the upper triangle (row-major: row
    k of U is column k of L, contiguous); False if a pivot is ≤ 0 or NaN (potrf's test).
    The lower triangle is not read."""
    n = u.shape[0]
    for j0 in range(0, n, BLOCK):
        j1 = min(j0 + BLOCK, n)
        for k in range(0, j0, 4):  # the finished rows, four per pass over each block row
            j = j0
            while j + 2 <= j1:
                _subtract_rows2(u, j, k, fused)
                j += 2
            if j < j1:
                _subtract_rows(u, j, k, k + 4)
        for j in range(j0, j1):  # the block's own rows, then row j's pivot
            _subtract_rows(u, j, j0, j)
            d = u[j, j]
            if not d > 0.0:
                return False
            d = np.sqrt(d)
            u[j, j] = d
            for r in range(j + 1, n):
                u[j, r] = u[j, r] / d
    return True


@kernel
def lower_inverse(u, x, fused):
    """x ← L⁻¹ (lower triangle, row-major; x is zero on entry) from U = Lᵀ of
    :func:`cholesky_upper`: row i of L⁻¹ is −(Σ_{k<i} L_ik (L⁻¹)_k·)/L_ii, (L⁻¹)_ii = 1/L_ii."""
    n = u.shape[0]
    for i0 in range(0, n, BLOCK):
        i1 = min(i0 + BLOCK, n)
        for k in range(0, i0, 4):
            i = i0
            while i + 2 <= i1:
                _add_rows2(x, u, i, k, fused)
                i += 2
            if i < i1:
                _add_rows(x, u, i, k, k + 4)
        for i in range(i0, i1):
            _add_rows(x, u, i, i0, i)
            d = u[i, i]
            for c in range(i):
                x[i, c] = -x[i, c] / d
            x[i, i] = 1.0 / d


@kernel
def _add_scaled(c, src, dst):
    """dst ← dst + c·src elementwise."""
    for r in range(dst.shape[0]):
        dst[r] += c * src[r]


@kernel
def _add_square(src, dst):
    """dst ← dst + src² elementwise."""
    for r in range(dst.shape[0]):
        dst[r] += src[r] * src[r]


@kernel
def rippa_residuals(g, y, resid, fused):
    """resid ← the leave-one-out residuals e_m = c_m / (G⁻¹)_mm, c = G⁻¹Y (Rippa), of the
    kernel ridge system G c = Y; G in the upper triangle of g (overwritten by U = Lᵀ).
    False if G is not positive definite; ``fused``: see :data:`FUSED_ABOVE`.

    G⁻¹ = L⁻ᵀL⁻¹, so (G⁻¹)_mm is the squared norm of column m of L⁻¹ and c = L⁻ᵀ(L⁻¹Y).
    """
    n, cols = y.shape
    if not cholesky_upper(g, fused):
        return False
    inv = np.zeros((n, n))  # L⁻¹
    lower_inverse(g, inv, fused)
    wy = np.zeros((n, cols))  # L⁻¹Y
    for i in range(n):
        for k in range(i + 1):
            a = inv[i, k]
            for col in range(cols):
                wy[i, col] += a * y[k, col]
    # L⁻ᵀ(L⁻¹Y) and the (G⁻¹)_mm by whole rows of L⁻¹ (each entry's sum in i order)
    diag = np.zeros(n)
    resid_t = np.zeros((cols, n))
    for i in range(n):
        row = inv[i, : i + 1]
        _add_square(row, diag[: i + 1])
        for col in range(cols):
            _add_scaled(wy[i, col], row, resid_t[col, : i + 1])
    for m in range(n):
        for col in range(cols):
            resid[m, col] = resid_t[col, m] / diag[m]
    return True
