"""numba kernel of :func:`bullet_cbf.causality.cms.cms_rows` with centres at every data point
(the default): z-scores, delay embedding, Gaussian Gram matrix with the median width,
Cholesky factor and its inverse, Rippa's leave-one-out residuals and the indices, in one
call per tick instead of a few dozen numpy and LAPACK calls on 28×28 arrays.

The arithmetic is that of the numpy reference (:func:`bullet_cbf.causality.cms._cms_rows_numpy`)
written as loops; sums run in index order (numpy sums pairwise, LAPACK blocks), so the
indices agree with it to rounding (tests hold them to 1e-10 relative), and are the same
bytes every run.  The kernel does not raise: a Gram matrix that is not positive definite
returns a status that the caller turns into ``np.linalg.LinAlgError``.  Imported only when
the first CMS window is scored (the first call compiles, or loads the disk cache).
"""

from __future__ import annotations

import numpy as np

from bullet_cbf.jit import cholesky, kernel

OK = 0
NOT_POSITIVE_DEFINITE = 1


@kernel
def _standardise_row(x, rtol, standardize, z):
    """z ← the z-scored (or, without standardize, raw) row x; True if x is not constant."""
    t = x.shape[0]
    total = 0.0
    peak = 0.0
    for i in range(t):
        total += x[i]
        a = abs(x[i])
        if a > peak:
            peak = a
    mean = total / t
    ss = 0.0
    for i in range(t):
        d = x[i] - mean
        ss += d * d
    std = np.sqrt(ss / t)
    varying = std > rtol * peak
    scale = std if varying else 1.0  # constant rows are flagged; no 0/0
    for i in range(t):
        z[i] = (x[i] - mean) / scale if standardize else x[i]
    return varying


@kernel
def _select(a, k):
    """Reorder a so that a[k] is its k-th smallest, a[:k] ≤ a[k] ≤ a[k+1:] (quickselect,
    middle pivot: deterministic)."""
    lo = 0
    hi = a.shape[0] - 1
    while hi > lo:
        pivot = a[(lo + hi) // 2]
        i = lo
        j = hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                tmp = a[i]
                a[i] = a[j]
                a[j] = tmp
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:  # j < k < i: a[k] equals the pivot
            return


@kernel
def _median_distance(d2):
    """Median pairwise distance from the squared distances d2 (exact; d2 is reordered).

    Same cases as the numpy reference: if the middle squared distance is 0 (mostly
    repeated points), the median of the distinct (positive) ones; 0.0 if there are none.
    """
    part = d2
    k = part.shape[0] // 2
    _select(part, k)
    if part[k] == 0.0:
        size = 0
        for i in range(d2.shape[0]):
            if d2[i] > 0.0:
                size += 1
        if size == 0:
            return 0.0
        part = np.empty(size)
        size = 0
        for i in range(d2.shape[0]):
            if d2[i] > 0.0:
                part[size] = d2[i]
                size += 1
        k = size // 2
        _select(part, k)
    if part.shape[0] % 2:
        return np.sqrt(part[k])
    lower = part[0]  # the lower middle: the largest of the k smallest
    for i in range(1, k):
        if part[i] > lower:
            lower = part[i]
    return 0.5 * (np.sqrt(lower) + np.sqrt(part[k]))


@kernel
def _embed(z, embedding, delay, x):
    """x[m, e] ← z[(E−1)τ + m − τe], the reverse-chronological delay vectors."""
    base = (embedding - 1) * delay
    for m in range(x.shape[0]):
        for e in range(embedding):
            x[m, e] = z[base + m - delay * e]


@kernel
def _cholesky_inverse(g, inv):
    """inv ← L⁻¹ of G = LLᵀ (lower triangle of g used, overwritten by L); False if G is
    not positive definite (a pivot ≤ 0 or NaN, LAPACK potrf's test)."""
    n = g.shape[0]
    if not cholesky(g, g)[0]:
        return False
    for j in range(n):
        inv[j, j] = 1.0 / g[j, j]
        for i in range(j + 1, n):
            s = 0.0
            for k in range(j, i):
                s += g[i, k] * inv[k, j]
            inv[i, j] = -s / g[i, i]
    return True


@kernel
def cms_rows_rippa(S, u, embedding, delay, standardize, width, ridge, sigma, rtol, out):
    """out[p] ← CMS index of row p of S driving u (centres at every point); a status.

    S: (P, T) sources, u: (T,) target, both finite; width ≤ 0 means the median
    pairwise distance.  Constant rows (and every row, if u or its embedding is
    constant) keep out's value (0).  Returns OK or NOT_POSITIVE_DEFINITE.
    """
    p_all, t = S.shape
    n = t - (embedding - 1) * delay
    z = np.empty(t)
    if not _standardise_row(u, rtol, standardize, z):
        return OK
    x = np.empty((n, embedding))
    _embed(z, embedding, delay, x)
    # squared distances: the full matrix for Φ, a condensed copy for the median
    d2 = np.empty((n, n))
    cond = np.empty(n * (n - 1) // 2)
    c = 0
    for i in range(n):
        d2[i, i] = 0.0
        for j in range(i + 1, n):
            s = 0.0
            for e in range(embedding):
                d = x[i, e] - x[j, e]
                s += d * d
            d2[i, j] = s
            d2[j, i] = s
            cond[c] = s
            c += 1
    w = _median_distance(cond) if width <= 0.0 else width
    if w == 0.0:  # all delay vectors coincide: nothing to map from
        return OK
    scale = -0.5 / (w * w)
    # sources: the varying rows' delay vectors side by side, Y = [H_1 | H_2 | …] (n × P'E)
    rows = np.empty(p_all, dtype=np.int64)
    zs = np.empty((p_all, t))
    p = 0
    for r in range(p_all):
        if _standardise_row(S[r], rtol, standardize, zs[p]):
            rows[p] = r
            p += 1
    if p == 0:
        return OK
    cols = p * embedding
    y = np.empty((n, cols))
    h = np.empty((n, embedding))
    for q in range(p):
        _embed(zs[q], embedding, delay, h)
        for m in range(n):
            for e in range(embedding):
                y[m, q * embedding + e] = h[m, e]
    # Rippa: G = Φ + λI = LLᵀ, G⁻¹ = L⁻ᵀL⁻¹, c = G⁻¹Y, e_m = c_m / (G⁻¹)_mm
    g = np.empty((n, n))
    for i in range(n):
        for j in range(i):
            g[i, j] = np.exp(scale * d2[i, j])
        g[i, i] = 1.0 + ridge
    inv = np.zeros((n, n))
    if not _cholesky_inverse(g, inv):
        return NOT_POSITIVE_DEFINITE
    wy = np.zeros((n, cols))  # L⁻¹Y
    for i in range(n):
        for k in range(i + 1):
            a = inv[i, k]
            for col in range(cols):
                wy[i, col] += a * y[k, col]
    resid = np.zeros((n, cols))  # L⁻ᵀ(L⁻¹Y), then divided by (G⁻¹)_mm
    for m in range(n):
        diag = 0.0
        for i in range(m, n):
            a = inv[i, m]
            diag += a * a
            for col in range(cols):
                resid[m, col] += a * wy[i, col]
        for col in range(cols):
            resid[m, col] /= diag
    # R = exp(−Δ/σ), Δ = rms‖ε_m‖ / rms‖h_m − h̄‖
    for q in range(p):
        num = 0.0
        den = 0.0
        for e in range(embedding):
            col = q * embedding + e
            mean = 0.0
            for m in range(n):
                mean += y[m, col]
            mean /= n
            for m in range(n):
                num += resid[m, col] * resid[m, col]
                d = y[m, col] - mean
                den += d * d
        out[rows[q]] = np.exp(-np.sqrt(num / den) / sigma)
    return OK
