"""numba kernel of :func:`bullet_cbf.causality.cms.cms_rows` with centres at every data point
(the default): z-scores, delay embedding, Gaussian Gram matrix with the median width,
Cholesky factor and its inverse, Rippa's leave-one-out residuals and the indices, in one
call per tick instead of a few dozen numpy and LAPACK calls on 28×28 arrays.  The O(n³)
part (the factor, its inverse, the residuals) is :mod:`bullet_cbf.causality.rippa`.

The arithmetic is that of the LAPACK reference in ``tests/cms_reference.py`` written as
loops; sums run in index order (numpy sums pairwise, LAPACK blocks), so the indices agree
with it to rounding (tests hold them to 1e-10 relative), and are the same bytes every run.
The kernel does not raise: a Gram matrix that is not positive definite returns a status
that the caller turns into ``np.linalg.LinAlgError``.
"""

from __future__ import annotations

import numpy as np

from bullet_cbf.causality.rippa import FUSED_ABOVE, rippa_residuals
from bullet_cbf.jit import kernel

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


SAMPLED = 10000
"""Above this many squared distances (n > 141 points) the median is bracketed by a sample
(measured: quickselect alone is as fast at 5000, 2.5 × slower at 20000, 5 × at 80000)."""


@kernel
def _middle(a, k, even):
    """(a's k-th smallest, and its (k−1)-th if even else 0.0), exactly; a is reordered.

    Up to SAMPLED values: quickselect, and the (k−1)-th is the largest of the k below it.
    Above: two order statistics of 1024 evenly spaced values bracket the k-th (±40
    ranks of the sample, ≈ ±2.5σ of its rank error); one pass counts the values below
    the bracket and copies those inside (≈ 8 % of a), and quickselect finishes there.
    A bracket that misses (or holds the k-th at its bottom) falls back to all of a.
    """
    m = a.shape[0]
    part = a
    r = k
    if m > SAMPLED:
        s = 1024
        sample = np.empty(s)
        for i in range(s):
            sample[i] = a[i * (m // s)]
        sample.sort()
        c = (k * s) // m
        lo = sample[max(c - 40, 0)]
        hi = sample[min(c + 40, s - 1)]
        cap = m // 8
        buf = np.empty(cap + 1)
        below = 0
        size = 0
        for i in range(m):  # no branch on v: one would be mispredicted half the time
            v = a[i]
            below += v < lo
            buf[min(size, cap)] = v  # kept only if inside: size moves on
            size += (v >= lo) & (v <= hi)
        if size <= cap and below < k < below + size:
            part = buf[:size]
            r = k - below
    _select(part, r)
    lower = 0.0
    if even:
        lower = part[0]  # the largest of the r below part[r]
        for i in range(1, r):
            if part[i] > lower:
                lower = part[i]
    return part[r], lower


@kernel
def _median_distance(d2):
    """Median pairwise distance from the squared distances d2 (exact; d2 is reordered).

    Same cases as the numpy reference: if the middle squared distance is 0 (mostly
    repeated points), the median of the distinct (positive) ones; 0.0 if there are none.
    """
    part = d2
    k = part.shape[0] // 2
    mid, lower = _middle(part, k, part.shape[0] % 2 == 0)
    if mid == 0.0:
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
        mid, lower = _middle(part, size // 2, size % 2 == 0)
    if part.shape[0] % 2:
        return np.sqrt(mid)
    return 0.5 * (np.sqrt(lower) + np.sqrt(mid))


@kernel
def _embed(z, embedding, delay, x):
    """x[m, e] ← z[(E−1)τ + m − τe], the reverse-chronological delay vectors."""
    base = (embedding - 1) * delay
    for m in range(x.shape[0]):
        for e in range(embedding):
            x[m, e] = z[base + m - delay * e]


@kernel
def gram(S, u, embedding, delay, standardize, width, ridge, rtol):
    """(g, y, rows, p): G = Φ + λI of the target's delay vectors in the upper triangle of g
    (the lower one is not set), Y = [H_1 | H_2 | …] (n × pE) of the p varying rows of S,
    and their indices rows[:p].  p = 0 when there is nothing to score: a constant target
    or embedding, or no varying source.  Arguments as :func:`cms_rows_rippa`'s."""
    p_all, t = S.shape
    n = t - (embedding - 1) * delay
    g = np.empty((n, n))
    rows = np.empty(p_all, dtype=np.int64)
    nothing = (g, np.empty((n, 0)), rows, 0)
    z = np.empty(t)
    if not _standardise_row(u, rtol, standardize, z):
        return nothing
    x = np.empty((n, embedding))
    _embed(z, embedding, delay, x)
    # squared distances: the upper triangle of g (Φ's place), a condensed copy for the median
    cond = np.empty(n * (n - 1) // 2)
    c = 0
    base = (embedding - 1) * delay
    for i in range(n):
        row = g[i, i + 1 :]
        row[:] = 0.0
        for e in range(embedding):  # Σ_e (x_ie − x_je)² in e order, a row of j at a time
            a = x[i, e]
            col = z[base - delay * e + i + 1 : base - delay * e + n]  # x[j, e], j > i
            for j in range(row.shape[0]):
                d = a - col[j]
                row[j] += d * d
        cond[c : c + row.shape[0]] = row
        c += row.shape[0]
    w = _median_distance(cond) if width <= 0.0 else width
    if w == 0.0:  # all delay vectors coincide: nothing to map from
        return nothing
    scale = -0.5 / (w * w)
    # sources: the varying rows' delay vectors side by side, Y = [H_1 | H_2 | …] (n × P'E)
    zs = np.empty((p_all, t))
    p = 0
    for r in range(p_all):
        if _standardise_row(S[r], rtol, standardize, zs[p]):
            rows[p] = r
            p += 1
    if p == 0:
        return nothing
    cols = p * embedding
    y = np.empty((n, cols))
    h = np.empty((n, embedding))
    for q in range(p):
        _embed(zs[q], embedding, delay, h)
        for m in range(n):
            for e in range(embedding):
                y[m, q * embedding + e] = h[m, e]
    for i in range(n):  # G = Φ + λI
        g[i, i] = 1.0 + ridge
        for j in range(i + 1, n):
            g[i, j] = np.exp(scale * g[i, j])
    return g, y, rows, p


@kernel
def _indices(resid, y, rows, p, embedding, sigma, out):
    """out[rows[q]] ← R = exp(−Δ/σ), Δ = rms‖ε_m‖ / rms‖h_m − h̄‖, of each varying row q."""
    n = y.shape[0]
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


@kernel
def cms_rows_rippa(S, u, embedding, delay, standardize, width, ridge, sigma, rtol, out):
    """out[p] ← CMS index of row p of S driving u (centres at every point); a status.

    S: (P, T) sources, u: (T,) target, both finite; width ≤ 0 means the median
    pairwise distance.  Constant rows (and every row, if u or its embedding is
    constant) keep out's value (0).  Returns OK or NOT_POSITIVE_DEFINITE.
    """
    g, y, rows, p = gram(S, u, embedding, delay, standardize, width, ridge, rtol)
    if p == 0:
        return OK
    resid = np.empty(y.shape)
    if not rippa_residuals(g, y, resid, g.shape[0] > FUSED_ABOVE):
        return NOT_POSITIVE_DEFINITE
    _indices(resid, y, rows, p, embedding, sigma, out)
    return OK
