"""Pairwise parametric control barrier functions: the one home of h, ḣ, H and κ.

Scaling (chosen once, here): the barrier is made dimensionless by the safety
radius R [m],

    h_jk = (|p_j − p_k|² − R²) / R²            [-]
    ḣ_jk = 2 (p_j − p_k)·(v_j − v_k) / R²       [1/s]
    H(h) = [h, h³, …, h^(2q−1)]                 [-]
    κ(h) = α·H(h)                               [1/s]

so every component of the safety behaviour vector α is in 1/s, whatever q.
The paper writes h in m²; with h in m² the cubic term is 10⁴–10⁸ times the
linear one at road distances, which makes α₂ numerically meaningless.  Dividing
by R² keeps H of order one near the boundary (h = 0 at contact of the safety
discs, h = 3 at twice the radius).

The parametric CBF condition (paper, Definition 2) is ḣ + α·H(h) ≥ 0 with α ≥ 0.

With route-following cars the decision of car j is its speed s_j [m/s] along the
unit tangent t_j of its route, v_j = s_j t_j, so ḣ_jk is affine in s_j:
ḣ_jk = a_jk s_j + b_jk (see :func:`rate_affine_in_speed`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

DEFAULT_Q = 2
"""Number of terms of the parametric basis H (the paper's figures use q = 2)."""


def barrier(p_j: ArrayLike, p_k: ArrayLike, radius: float) -> NDArray:
    """Scaled barrier h_jk = (|p_j − p_k|² − R²)/R² [-]; positions in m, (..., 2)."""
    d = np.asarray(p_j, dtype=float) - np.asarray(p_k, dtype=float)
    r2 = float(radius) ** 2
    return (np.sum(d * d, axis=-1) - r2) / r2


def barrier_rate(
    p_j: ArrayLike, p_k: ArrayLike, v_j: ArrayLike, v_k: ArrayLike, radius: float
) -> NDArray:
    """Scaled barrier rate ḣ_jk = 2 (p_j − p_k)·(v_j − v_k)/R² [1/s]."""
    d = np.asarray(p_j, dtype=float) - np.asarray(p_k, dtype=float)
    dv = np.asarray(v_j, dtype=float) - np.asarray(v_k, dtype=float)
    return 2.0 * np.sum(d * dv, axis=-1) / float(radius) ** 2


def basis(h: ArrayLike, q: int = DEFAULT_Q) -> NDArray:
    """Parametric basis H(h) = [h, h³, …, h^(2q−1)], shape (..., q)."""
    h = np.asarray(h, dtype=float)
    powers = 2 * np.arange(q) + 1
    return h[..., None] ** powers


def basis_derivative(h: ArrayLike, q: int = DEFAULT_Q) -> NDArray:
    """dH/dh = [1, 3h², …, (2q−1) h^(2q−2)], shape (..., q)."""
    h = np.asarray(h, dtype=float)
    powers = 2 * np.arange(q) + 1
    return powers * h[..., None] ** (powers - 1)


def kappa(h: ArrayLike, alpha: ArrayLike) -> NDArray:
    """Class-K term κ(h) = α·H(h) [1/s]; α in 1/s, shape (q,)."""
    alpha = np.asarray(alpha, dtype=float)
    return basis(h, alpha.shape[-1]) @ alpha


def constraint_value(h: ArrayLike, h_dot: ArrayLike, alpha: ArrayLike) -> NDArray:
    """f = ḣ + α·H(h) [1/s]; f ≥ 0 is the parametric CBF condition."""
    return np.asarray(h_dot, dtype=float) + kappa(h, alpha)


def rate_affine_in_speed(
    p_j: ArrayLike, t_j: ArrayLike, p_k: ArrayLike, v_k: ArrayLike, radius: float
) -> tuple[NDArray, NDArray]:
    """Coefficients (a, b) with ḣ_jk = a·s_j + b when v_j = s_j t_j.

    a = 2 (p_j − p_k)·t_j / R² [1/m], b = −2 (p_j − p_k)·v_k / R² [1/s].
    """
    d = np.asarray(p_j, dtype=float) - np.asarray(p_k, dtype=float)
    r2 = float(radius) ** 2
    a = 2.0 * np.sum(d * np.asarray(t_j, dtype=float), axis=-1) / r2
    b = -2.0 * np.sum(d * np.asarray(v_k, dtype=float), axis=-1) / r2
    return a, b


def speed_constraint_rows(
    p_i: ArrayLike,
    t_i: ArrayLike,
    p_k: ArrayLike,
    v_k: ArrayLike,
    alpha: ArrayLike,
    radius: float,
) -> tuple[NDArray, NDArray]:
    """Rows (a, c) of car i's CBF constraints against neighbours k, linear in its speed.

    With v_i = s t_i, ḣ_ik(s) + α·H(h_ik) ≥ 0 (paper Def. 2) ⇔ a_k s ≥ c_k, where
    ḣ_ik = a_k s + b_k (:func:`rate_affine_in_speed`) and c_k = −b_k − α·H(h_ik).
    p_k, v_k: (n, 2) neighbour positions [m] and velocities [m/s]; α [1/s].
    Returns a [1/m] and c [1/s], shape (n,).
    """
    a, b = rate_affine_in_speed(p_i, t_i, p_k, v_k, radius)
    c = -b - kappa(barrier(p_i, p_k, radius), alpha)
    return a, c
