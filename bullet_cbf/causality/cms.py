"""Cross Map Smoothness (CMS) causality: which neighbour is the target car reacting to?

Paper, Sec. III-B and Algorithm 1.  For a target car j and a neighbour k the
source is the pairwise barrier h_jk(t) [-] and the target series is the car's
speed u_j(t) = |v_j| [m/s].  Both are delay-embedded,

    u_m = [u(t_m), u(t_m − τ), …, u(t_m − (E−1)τ)] ∈ R^E    (reverse chronological)

and likewise h_m, m = 1..n with n = T − (E−1)τ.  If h drives u, the attractor of
u holds the information of h, so a smooth map M_u → M_h exists (Sugihara et al.
2012; Ma et al. 2014).  Its smoothness is scored by a Gaussian RBF network
N(u_m) ≈ h_m trained leave-one-out:

    ε_m = ‖h_m − N_m(u_m)‖,   Δ = rms(ε) / rms(‖h_m − h̄‖),   R = exp(−Δ/σ) ∈ (0, 1].

Convention: ``cms_index(source, target)`` is "source drives target"; the network
input is the *target's* embedding, the output the *source's*.

The network is linear in its output weights, so all n leave-one-out errors come
from one factorisation instead of n refits:

* centres at every data point (kernel ridge, G = Φ + λI): Rippa's formula
  e_m = c_m / (G⁻¹)_mm with c = G⁻¹Y;
* K < n fixed centres (ridge least squares on the n×K design A): PRESS
  e_m = r_m / (1 − H_mm), H = A(AᵀA + λI)⁻¹Aᵀ.

Both are exact identities of the regularised problem; ``cms_index_bruteforce``
retrains n times and is their reference.  In both functions the standardisation,
the kernel width and the centres are computed once on the full window, and the
m-th refit solves the same regularised system restricted to S_m = {1..n}\\{m}, so
the two see identical features and agree to rounding.

Defaults (:class:`CmsOptions`, explained field by field there) are the starting point
of the kinematic prototype that preceded this simulator (E = 3, centres at the data,
median width, λ = 1e-3, σ = 1, 30-tick windows).  On the coupled logistic maps of Sugihara et al.
(x drives y at 0.1, y drives x at 0.02) they rank the true direction first in
95-98 % of 30-sample windows.  λ = 1e-6 overfits (LOO errors blow up, ≤ 40 %),
λ = 1e-1 over-smooths (≈ 90 %); E = 2 is slightly better there (≈ 98 %), E = 4
slightly worse (≈ 95 %).

Limitation, by construction of CMS on short windows: while u moves (a speed dip),
its embedding is a curve parametrised by time, so *any* neighbour whose h_jk is a
smooth function of time over the window can be cross-mapped as well as the
neighbour that caused the dip.  The index says "u covaries smoothly with h_jk",
not "k alone caused it"; downstream gates (Algorithm 2's |f̂| ≈ 0, proximity)
are needed to attribute a dip to one neighbour.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bullet_cbf.causality import kernels

_CONSTANT_RTOL = 1e-10
"""A series whose std is below this fraction of its magnitude counts as constant."""


@dataclass(frozen=True, slots=True)
class CmsOptions:
    """Options of the CMS index (Algorithm 1); all validated on construction."""

    embedding: int = 3
    """Embedding length E (the paper's L, the vector length) [samples]. Three
    samples carry a level, a rate and a curvature of u (0.1 s at 20 Hz) and leave
    n = 28 vectors in a 30-tick window; larger E thins the cloud of n points in R^E."""
    delay: int = 1
    """Delay τ between embedding coordinates [samples]; 1 uses every tick, the
    paper's embedding (consecutive samples)."""
    sigma: float = 1.0
    """Scale σ [-] of R = exp(−Δ/σ); σ = 1 puts an uninformative map (Δ ≈ 1) at
    R ≈ 0.37, below the monitor's default threshold 0.5 (Δ < 0.69)."""
    ridge: float = 1e-3
    """Ridge λ [-] on the output weights (features are O(1), Φ_mm = 1): G = Φ + λI, or
    AᵀA + λI with fixed centres. > 0 keeps G positive definite (Cholesky) and
    stops the interpolant from chasing noise, which would inflate LOO errors."""
    width: str | float = "median"
    """Width w of φ(r) = exp(−r²/2w²): "median" = median pairwise distance of the
    input (target) embedding, a scale-free width that adapts to each window, or a
    positive float in the units of the (standardised) input embedding."""
    centres: int | None = None
    """None: a centre at every data point (Rippa). An int K < n: K evenly spaced
    data points (PRESS); K ≥ n falls back to every point."""
    standardize: bool = True
    """z-score each series over the window before embedding, so units and offsets
    of u [m/s] and h [-] do not matter."""

    def __post_init__(self) -> None:
        for name in ("embedding", "delay"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"CMS option {name!r} must be an integer >= 1, got {value!r}")
        for name in ("sigma", "ridge"):
            value = getattr(self, name)
            if not (_is_real(value) and np.isfinite(value) and value > 0):
                raise ValueError(f"CMS option {name!r} must be a finite number > 0, got {value!r}")
        w = self.width
        if isinstance(w, str):
            if w != "median":
                raise ValueError(f"CMS option 'width' must be 'median' or a float > 0, got {w!r}")
        elif not (_is_real(w) and np.isfinite(w) and w > 0):
            raise ValueError(f"CMS option 'width' must be 'median' or a float > 0, got {w!r}")
        c = self.centres
        if c is not None and (isinstance(c, bool) or not isinstance(c, int | np.integer) or c < 1):
            raise ValueError(f"CMS option 'centres' must be None or an integer >= 1, got {c!r}")

    @property
    def min_window(self) -> int:
        """Fewest samples T that embed into E + 1 vectors (enough to span R^E)."""
        return (self.embedding - 1) * self.delay + self.embedding + 1


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


_OPTION_NAMES = tuple(f.name for f in fields(CmsOptions))


def make_options(**options: Any) -> CmsOptions:
    """Validated :class:`CmsOptions` from keywords; unknown names raise ValueError."""
    unknown = sorted(set(options) - set(_OPTION_NAMES))
    if unknown:
        raise ValueError(f"unknown CMS option(s) {unknown}; valid: {list(_OPTION_NAMES)}")
    return CmsOptions(**options)


def delay_embed(x: ArrayLike, embedding: int, delay: int = 1) -> NDArray:
    """Delay vectors of the last axis, reverse chronological: (..., n, E), n = T − (E−1)τ.

    Row m is [x(t_m), x(t_m − τ), …, x(t_m − (E−1)τ)] with t_m = (E−1)τ + m.
    """
    x = np.asarray(x, dtype=float)
    n = x.shape[-1] - (embedding - 1) * delay
    if n < 1:
        raise ValueError(f"series of {x.shape[-1]} samples too short for E={embedding}, τ={delay}")
    idx = (embedding - 1) * delay + np.arange(n)[:, None] - delay * np.arange(embedding)
    return x[..., idx]


def _as_series(x: ArrayLike, name: str, ndim: int, opts: CmsOptions) -> NDArray:
    """Float array of `ndim` dims, finite and long enough, else a clear ValueError."""
    arr = np.asarray(x, dtype=float)
    if arr.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D (time on the last axis), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf; CMS needs finite samples")
    if arr.shape[-1] < opts.min_window:
        raise ValueError(
            f"{name} has {arr.shape[-1]} samples; E={opts.embedding}, τ={opts.delay} need at "
            f"least {opts.min_window} (= (E−1)τ + E + 1, i.e. E + 1 delay vectors)"
        )
    return arr


def _standardise(x: NDArray, opts: CmsOptions) -> tuple[NDArray, NDArray]:
    """(z-scored or raw series, mask of non-constant rows) along the last axis."""
    mean = x.mean(axis=-1, keepdims=True)
    dev = x - mean
    std = np.sqrt(np.einsum("...i,...i->...", dev, dev) / x.shape[-1])[..., None]
    varying = (std > _CONSTANT_RTOL * np.max(np.abs(x), axis=-1, keepdims=True))[..., 0]
    if not opts.standardize:
        return x, varying
    # Constant rows are flagged and scored 0; dividing them by 1 avoids a 0/0.
    return dev / np.where(varying[..., None], std, 1.0), varying


def _median_distance(d2: NDArray) -> float:
    """Median pairwise distance from the n(n−1)/2 squared distances d2 (exact, O(n²))."""
    k = d2.size // 2
    part = np.partition(d2, k)  # one selection; the lower middle is the max below k
    if part[k] == 0.0:  # mostly repeated points: use the spread of the distinct ones
        part = d2[d2 > 0]
        if part.size == 0:
            return 0.0
        k = part.size // 2
        part = np.partition(part, k)
    if part.size % 2:
        return float(np.sqrt(part[k]))
    return float(0.5 * (np.sqrt(part[:k].max()) + np.sqrt(part[k])))


def _target_features(target: NDArray, opts: CmsOptions) -> tuple[NDArray, bool] | None:
    """Gaussian RBF features of the target embedding: (Φ or A, every_point), None if constant.

    φ(u, c) = exp(−‖u − c‖² / (2w²)); Φ is n×n (centres at every point), A is n×K.
    """
    from scipy.spatial.distance import cdist, pdist, squareform  # here: import cost ≈ 0.3 s

    z, varying = _standardise(target, opts)
    if not varying:
        return None
    X = delay_embed(z, opts.embedding, opts.delay)
    n = X.shape[0]
    d2 = pdist(X, "sqeuclidean")  # condensed: half the exp() work of a full matrix
    width = _median_distance(d2) if opts.width == "median" else float(opts.width)
    if width == 0.0:  # all delay vectors coincide: nothing to map from
        return None
    scale = -0.5 / width**2
    if opts.centres is None or opts.centres >= n:
        phi = squareform(np.exp(scale * d2), checks=False)
        phi.flat[:: n + 1] = 1.0  # φ(0)
        return phi, True
    centre_idx = np.round(np.linspace(0, n - 1, opts.centres)).astype(int)
    return np.exp(scale * cdist(X, X[centre_idx], "sqeuclidean")), False


def _press_residuals(A: NDArray, Y: NDArray, ridge: float) -> NDArray:
    """Closed-form leave-one-out residuals Y_m − N_m(u_m) of ridge least squares on the
    n×K design A (K fixed centres), shape of Y (n, k): PRESS via QR of the augmented
    system [A; √λ I], so H = Q₁Q₁ᵀ with Q₁ the top n rows, conditioned like
    √cond(AᵀA + λI) instead of cond(AᵀA + λI)."""
    n, K = A.shape
    Q, _ = np.linalg.qr(np.vstack([A, np.sqrt(ridge) * np.eye(K)]))
    Q1 = Q[:n]
    resid = Y - Q1 @ (Q1.T @ Y)
    return resid / (1.0 - np.einsum("ij,ij->i", Q1, Q1))[:, None]


def _index_from_residuals(resid: NDArray, H: NDArray, sigma: float) -> NDArray:
    """R = exp(−Δ/σ), Δ = rms‖ε_m‖ / rms‖h_m − h̄‖; resid, H: (..., n, E)."""
    num = np.sum(resid**2, axis=(-2, -1))
    den = np.sum((H - H.mean(axis=-2, keepdims=True)) ** 2, axis=(-2, -1))
    return np.exp(-np.sqrt(num / den) / sigma)


def cms_index_batch(sources: ArrayLike, target: ArrayLike, **options: Any) -> NDArray:
    """CMS index R_p ∈ [0, 1] of each source row driving one target, shape (P,).

    sources: (P, T) series (e.g. h_jk for every neighbour k); target: (T,) (u_j).
    The RBF input is the target embedding, so all P cross maps share one Gram
    matrix and one factorisation; only the right-hand side (the stacked source
    embeddings, n × P·E) changes.  Constant rows score 0.
    """
    opts = make_options(**options)
    S = _as_series(sources, "sources", 2, opts)
    u = _as_series(target, "target", 1, opts)
    if S.shape[1] != u.shape[0]:
        raise ValueError(f"sources have {S.shape[1]} samples but target has {u.shape[0]}")
    return cms_rows(S, u, opts)


def cms_rows(S: NDArray, u: NDArray, opts: CmsOptions) -> NDArray:
    """Core of :func:`cms_index_batch` on validated, finite (P, T) and (T,) arrays (the
    online monitor's per-tick call: its windows are checked already).

    One implementation per network: centres at every point (the default) are one numba
    kernel, Rippa's formula on a blocked Cholesky factor
    (:func:`bullet_cbf.causality.kernels.cms_rows_rippa`); K < n fixed centres are
    PRESS in numpy (:func:`_cms_rows_centres`).  Both are held to the brute-force
    retraining (:func:`cms_index_bruteforce`), the kernel also to a LAPACK reference
    in ``tests/cms_reference.py``."""
    out = np.zeros(S.shape[0])
    if S.shape[0] == 0:
        return out
    n = u.shape[-1] - (opts.embedding - 1) * opts.delay
    if opts.centres is not None and opts.centres < n:
        return _cms_rows_centres(S, u, opts)

    status = kernels.cms_rows_rippa(
        np.ascontiguousarray(S, dtype=float),
        np.ascontiguousarray(u, dtype=float),
        int(opts.embedding),
        int(opts.delay),
        bool(opts.standardize),
        0.0 if opts.width == "median" else float(opts.width),
        float(opts.ridge),
        float(opts.sigma),
        _CONSTANT_RTOL,
        out,
    )
    if status != kernels.OK:
        raise np.linalg.LinAlgError(not_positive_definite(opts.ridge))
    return out


def not_positive_definite(ridge: float) -> str:
    """The message of a Gram matrix that cannot be factored."""
    return f"Gram matrix not positive definite; raise 'ridge' ({ridge})"


def source_embeddings(S: NDArray, opts: CmsOptions) -> tuple[NDArray, NDArray]:
    """(which rows of S vary, their delay embeddings H (P', n, E) of the standardised
    series): the cross maps' outputs."""
    zs, varying = _standardise(S, opts)
    return varying, delay_embed(zs[varying], opts.embedding, opts.delay)


def _cms_rows_centres(S: NDArray, u: NDArray, opts: CmsOptions) -> NDArray:
    """:func:`cms_rows` with K < n fixed centres: one QR serves every source row."""
    out = np.zeros(S.shape[0])
    feats = _target_features(u, opts)
    varying, H = source_embeddings(S, opts)
    if feats is None or not varying.any():
        return out
    p, n, e = H.shape
    Y = H.transpose(1, 0, 2).reshape(n, p * e)
    resid = _press_residuals(feats[0], Y, opts.ridge).reshape(n, p, e).transpose(1, 0, 2)
    out[varying] = _index_from_residuals(resid, H, opts.sigma)
    return out


def cms_index(source: ArrayLike, target: ArrayLike, **options: Any) -> float:
    """CMS causality index R ∈ [0, 1] of ``source`` (h) driving ``target`` (u), Algorithm 1.

    Cross-maps the target's delay embedding M_u onto the source's M_h with a
    Gaussian RBF network and closed-form leave-one-out errors; R = exp(−Δ/σ).
    Options: see :class:`CmsOptions`.  A constant series gives 0.0; NaN/inf or
    a window shorter than ``CmsOptions.min_window`` raises ValueError.
    """
    src = np.asarray(source, dtype=float)
    if src.ndim != 1:
        raise ValueError(f"source must be 1-D, got shape {src.shape}")
    return float(cms_index_batch(src[None, :], target, **options)[0])


def cms_index_bruteforce(source: ArrayLike, target: ArrayLike, **options: Any) -> float:
    """Reference CMS index that retrains the network n times (Algorithm 1 as written).

    Same options and features as :func:`cms_index`.  Choice that makes the two
    identical: the z-scoring, the kernel width and the fixed centres are computed
    once on the full window (not re-estimated without point m); network N_m then
    solves the same regularised system restricted to S_m, i.e. kernel ridge
    (Φ_SS + λI)c = Y_S with centres S_m, or ridge least squares on the rows S_m
    with the K fixed centres, and predicts ĥ_m = N_m(u_m).  Cost: n solves.
    """
    opts = make_options(**options)
    h = _as_series(source, "source", 1, opts)
    u = _as_series(target, "target", 1, opts)
    if h.shape != u.shape:
        raise ValueError(f"source has {h.shape[0]} samples but target has {u.shape[0]}")
    feats = _target_features(u, opts)
    zh, varying = _standardise(h, opts)
    if feats is None or not varying:
        return 0.0
    F, every_point = feats
    Y = delay_embed(zh, opts.embedding, opts.delay)
    n = Y.shape[0]
    resid = np.empty_like(Y)
    for m in range(n):
        keep = np.arange(n) != m
        if every_point:
            G = F[np.ix_(keep, keep)] + opts.ridge * np.eye(n - 1)
            pred = F[m, keep] @ np.linalg.solve(G, Y[keep])
        else:
            K = F.shape[1]
            A = np.vstack([F[keep], np.sqrt(opts.ridge) * np.eye(K)])
            b = np.vstack([Y[keep], np.zeros((K, Y.shape[1]))])
            pred = F[m] @ np.linalg.lstsq(A, b, rcond=None)[0]
        resid[m] = Y[m] - pred
    return float(_index_from_residuals(resid, Y, opts.sigma))
