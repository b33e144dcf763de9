"""Fits of α over whole (h, ḣ) series: Table I's methods, one signature each.

- :func:`run_algorithm2` / :func:`fit_algorithm2`: Algorithm 2
  (:class:`~bullet_cbf.learning.algorithm2.SequentialAlphaEstimator`) over a series,
  with a causality mask ("Ours w/CMS").
- Baselines on the same data: :func:`fit_parametric_cbf` (ridge over all data, Lyu
  2022) and :func:`fit_nbf` (hinge loss, "NBF"); :data:`METHODS` maps Table I's names
  to callables ``(h, h_dot, mask) -> α | None``.

A method that saw no usable data returns None: it never invents an α.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import casadi
import numpy as np
from numpy.typing import ArrayLike, NDArray

from bullet_cbf.cbf import basis
from bullet_cbf.learning.algorithm2 import DEFAULTS, SequentialAlphaEstimator, ridge_solve


def _series(
    h: ArrayLike, h_dot: ArrayLike, mask: ArrayLike | None
) -> tuple[NDArray, NDArray, NDArray]:
    """Validated 1-D float h, ḣ of equal length and a boolean mask (None → all True)."""
    h, h_dot = np.asarray(h, dtype=float), np.asarray(h_dot, dtype=float)
    if h.ndim != 1 or h.shape != h_dot.shape:
        raise ValueError(f"h and h_dot must be 1-D of equal length, got {h.shape}, {h_dot.shape}")
    mask = np.ones(h.shape, bool) if mask is None else np.asarray(mask)
    if mask.shape != h.shape or mask.dtype != bool:
        raise ValueError(f"mask must be a boolean array of shape {h.shape}")
    return h, h_dot, mask


def _selected(h: ArrayLike, h_dot: ArrayLike, mask: ArrayLike | None) -> tuple[NDArray, NDArray]:
    h, h_dot, mask = _series(h, h_dot, mask)
    keep = mask & np.isfinite(h) & np.isfinite(h_dot)
    return h[keep], h_dot[keep]


def fit_parametric_cbf(
    h: ArrayLike,
    h_dot: ArrayLike,
    ridge: float = DEFAULTS.ridge,
    *,
    q: int = DEFAULTS.q,
    mask: ArrayLike | None = None,
    nonnegative: bool = False,
) -> NDArray | None:
    """Parametric-CBF baseline (Lyu 2022): argmin_α Σ(ḣ + α·H)² + r|α|² [1/s].

    Closed form α = −(ΣHHᵀ + rI)⁻¹ΣHḣ over all (or masked) finite samples: Eq. (4)
    with the sign of Eq. (5) (ḣ = −α·H on the boundary; Eq. (4)'s ``ḣ − αH`` is a
    typo) and no causality. Not clipped: the published baseline is the unconstrained
    fit, and a negative component is part of its bias (inactive samples have
    ḣ > −α·H and pull α̂ down). ``nonnegative=True`` solves the α ≥ 0 problem exactly
    (NNLS on the ridge-augmented system), which clipping would not. None without data.
    """
    h, h_dot = _selected(h, h_dot, mask)
    if h.size == 0:
        return None
    hh = basis(h, q)
    if nonnegative:
        a = np.vstack([hh, math.sqrt(ridge) * np.eye(q)])
        from scipy.optimize import nnls  # here: scipy.optimize costs ≈ 0.5 s to import

        return nnls(a, np.concatenate([-h_dot, np.zeros(q)]))[0]
    return ridge_solve(hh.T @ hh, hh.T @ h_dot, ridge)


@functools.lru_cache(maxsize=16)
def _nbf_solver(n: int, q: int, solver: str) -> casadi.Function:
    """LP built once per size: x = [α (q), s (n)], H α + s ≥ −ḣ, x ≥ 0."""
    a = casadi.horzcat(casadi.DM.ones(n, q), casadi.DM.eye(n)).sparsity()
    opts: dict = {"verbose": False, "error_on_fail": False}
    if solver == "highs":
        opts["highs"] = {"output_flag": False}
    return casadi.conic("nbf", solver, {"a": a, "h": casadi.Sparsity(n + q, n + q)}, opts)


def fit_nbf(
    h: ArrayLike,
    h_dot: ArrayLike,
    mask: ArrayLike | None = None,
    *,
    q: int = DEFAULTS.q,
    hinge_weight: float = 1.0,
    safe_only: bool = True,
    solver: str = "highs",
) -> NDArray | None:
    """NBF baseline: argmin_{α ≥ 0} |α|₁ + w·Σ max(0, −(ḣ + α·H)) [1/s].

    |α| is read as |α|₁ = Σα (on α ≥ 0), which with slacks s ≥ 0, s ≥ −(ḣ + α·H) makes
    it an LP, solved exactly by CasADi ``conic`` (HiGHS). The sum runs over D_safe =
    {h > 0} as in the paper, unless ``safe_only=False``. mask=None is "NBF w/o CMS";
    the CMS mask gives "NBF w/CMS". None without samples.

    It is a covering problem, not a fit: α_p grows while the violated samples' w·ΣH_p
    exceeds 1, so with many samples the hinge is an exact penalty and α̂ is the least
    |α|₁ that covers every sample (but those with H ≈ 0), set by the most negative ḣ: it
    overestimates, more with noise and with more samples (the tick rate). Samples with
    ḣ ≥ 0 cost nothing at α = 0, so data with no approach give α̂ = 0; inactive
    approaching samples only bound α from below. Noise-free active data give the
    least-|α|₁ vertex of {α ≥ 0: f_t ≥ 0 ∀t}: the true α only if h reaches ≥ 1 (for
    q = 2, else trading α₂ for α₁ lowers |α|₁).
    """
    h, h_dot = _selected(h, h_dot, mask)
    if safe_only:
        h, h_dot = h[h > 0.0], h_dot[h > 0.0]
    if h.size == 0:
        return None
    n = h.size
    solve = _nbf_solver(n, q, solver)
    sol = solve(
        h=casadi.DM(n + q, n + q),
        g=np.concatenate([np.ones(q), np.full(n, hinge_weight)]),
        a=casadi.horzcat(casadi.DM(basis(h, q)), casadi.DM.eye(n)),
        lba=-h_dot,
        uba=np.inf,
        lbx=np.zeros(n + q),
        ubx=np.inf,
    )
    if not solve.stats()["success"]:
        raise RuntimeError(f"NBF {solver} failed: {solve.stats()['return_status']}")
    return np.maximum(sol["x"].full().ravel()[:q], 0.0)


def run_algorithm2(
    h: ArrayLike, h_dot: ArrayLike, mask: ArrayLike | None = None, **params: float | int | None
) -> SequentialAlphaEstimator:
    """Algorithm 2 over one pair's series; mask = causal ticks (None: all causal).

    Ticks outside the mask and non-finite samples close the current run.
    """
    h, h_dot, mask = _series(h, h_dot, mask)
    est = SequentialAlphaEstimator(**params)  # type: ignore[arg-type]
    for hi, hdi, ci in zip(h, h_dot, mask, strict=True):
        est.update(hi, hdi, bool(ci))
    return est


def fit_algorithm2(
    h: ArrayLike, h_dot: ArrayLike, mask: ArrayLike | None = None, **params: float | int | None
) -> NDArray | None:
    """Ours w/CMS: Algorithm 2's ᾱ over a series [1/s], or None if D stayed empty."""
    return run_algorithm2(h, h_dot, mask, **params).estimate


# --------------------------------------------------- Table I's methods, one signature


def _parametric_cbf(h: ArrayLike, h_dot: ArrayLike, mask: ArrayLike | None) -> NDArray | None:
    return fit_parametric_cbf(h, h_dot)  # no causality: the mask is ignored


def _nbf_without_cms(h: ArrayLike, h_dot: ArrayLike, mask: ArrayLike | None) -> NDArray | None:
    return fit_nbf(h, h_dot, None)


MethodFn = Callable[[ArrayLike, ArrayLike, ArrayLike | None], NDArray | None]

METHODS: dict[str, MethodFn] = {
    "Ours w/CMS": fit_algorithm2,
    "NBF w/CMS": fit_nbf,
    "Parametric-CBF": _parametric_cbf,
    "NBF w/o CMS": _nbf_without_cms,
}
"""Table I's methods with DEFAULTS, ``(h, h_dot, mask) -> α [1/s] | None``; module-level
functions, so the dict pickles (process pools, Ray)."""
