"""A numpy reference of the CMS kernel (centres at every data point): Rippa's formula on
LAPACK's Cholesky factor and its inverse, written independently of the kernel's loops
(:func:`bullet_cbf.causality.kernels.cms_rows_rippa`), which the tests hold equal to it to
1e-10.  Imported by name (``pyproject.toml`` puts ``tests/`` on pytest's ``pythonpath``)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dpotrf, dtrtri

from bullet_cbf.causality.cms import (
    CmsOptions,
    _index_from_residuals,
    _target_features,
    not_positive_definite,
    source_embeddings,
)


def rippa_residuals(phi: NDArray, Y: NDArray, ridge: float) -> NDArray:
    """Leave-one-out residuals of kernel ridge with centres at every point, shape of Y:
    G = Φ + λI = LLᵀ, (G⁻¹)_mm is the squared norm of column m of L⁻¹, c = L⁻ᵀ(L⁻¹Y),
    e_m = c_m / (G⁻¹)_mm."""
    n = phi.shape[0]
    G = phi.copy()
    G.flat[:: n + 1] += ridge
    L, info = dpotrf(G, lower=1, clean=1, overwrite_a=1)
    if info == 0:
        Linv, info = dtrtri(L, lower=1, overwrite_c=1)
    if info != 0:
        raise np.linalg.LinAlgError(not_positive_definite(ridge))
    C = Linv.T @ (Linv @ Y)
    return C / np.einsum("ij,ij->j", Linv, Linv)[:, None]


def rippa_rows(S: NDArray, u: NDArray, opts: CmsOptions) -> NDArray:
    """``cms_rows(S, u, opts)`` with centres at every point, in numpy and LAPACK."""
    out = np.zeros(S.shape[0])
    if S.shape[0] == 0:
        return out
    feats = _target_features(u, opts)
    varying, H = source_embeddings(S, opts)
    if feats is None or not varying.any():
        return out
    assert feats[1], "the reference is for centres at every point"
    p, n, e = H.shape
    Y = H.transpose(1, 0, 2).reshape(n, p * e)
    resid = rippa_residuals(feats[0], Y, opts.ridge).reshape(n, p, e).transpose(1, 0, 2)
    out[varying] = _index_from_residuals(resid, H, opts.sigma)
    return out
