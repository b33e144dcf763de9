"""numpy references of the CBF rows and the command box, written as vector algebra
independently of :mod:`bullet_cbf.cbf`'s scalar definitions (which the kernels compile):
the tests hold the two equal (``test_cbf.py``, ``test_cbf_kernels.py``).  Imported by name
(``pyproject.toml`` puts ``tests/`` on pytest's ``pythonpath``)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bullet_cbf.cbf import (
    BOX_ABOVE,
    BOX_BELOW,
    DEFAULT_Q,
    HOCBF_BETA,
    HOCBF_GAMMA,
    SPEED_LOOP_GAIN,
    barrier_h,
    basis,
    kappa,
)


def barrier_rate(
    p_j: ArrayLike, p_k: ArrayLike, v_j: ArrayLike, v_k: ArrayLike, radius: float
) -> NDArray:
    """Scaled barrier rate ḣ_jk = 2 (p_j − p_k)·(v_j − v_k)/R² [1/s]."""
    d = np.asarray(p_j, dtype=float) - np.asarray(p_k, dtype=float)
    dv = np.asarray(v_j, dtype=float) - np.asarray(v_k, dtype=float)
    return 2.0 * np.sum(d * dv, axis=-1) / float(radius) ** 2


def basis_derivative(h: ArrayLike, q: int = DEFAULT_Q) -> NDArray:
    """dH/dh = [1, 3h², …, (2q−1) h^(2q−2)], shape (..., q) (for ψ̇ of the hocbf form)."""
    h = np.asarray(h, dtype=float)
    powers = 2 * np.arange(q) + 1
    return powers * h[..., None] ** (powers - 1)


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
    c = -b - kappa(barrier_h(p_i, p_k, radius), alpha)
    return a, c


def speed_box(barrier_form: str, speed: ArrayLike, lo: float, hi: float) -> tuple[NDArray, NDArray]:
    """Bounds of the command s [m/s] of a car at speed u [m/s] within [lo, hi].

    ``"paper"``: [lo, hi].  ``"hocbf"`` (and the behaviour rows of ``"brake"``): also
    u − MODEL_DECEL/k_v ≤ s ≤ u + MODEL_ACCEL/k_v, so that the modelled acceleration
    k_v (s − u) is one the car has (a car slower than MODEL_DECEL/k_v may still command
    lo: it can always stop).  Vectorised over u.
    """
    u = np.maximum(np.asarray(speed, dtype=float), 0.0)
    if barrier_form == "paper":
        return np.full_like(u, lo), np.full_like(u, hi)
    low = np.clip(u - BOX_BELOW, lo, hi)
    return low, np.clip(u + BOX_ABOVE, low, hi)


def hocbf_rows(
    p_i: ArrayLike,
    t_i: ArrayLike,
    speed_i: ArrayLike,
    curvature_i: ArrayLike,
    p_k: ArrayLike,
    v_k: ArrayLike,
    a_k: ArrayLike,
    alpha: ArrayLike,
    radius: float,
    beta: float | None = None,
    gamma: float | None = None,
    gain: float | None = None,
) -> tuple[NDArray, NDArray, NDArray]:
    """Rows (a, c) of ψ̇ + βψ + γψ³ ≥ 0 ⇔ a s ≥ c in car i's command s, and ψ.

    Car i at p_i [m] moves at speed u_i [m/s] along its route's unit tangent t_i,
    which turns with curvature κ_i [1/m] (positive to the left); neighbour k has
    position p_k, velocity v_k [m/s] and acceleration a_k [m/s²] (estimated).  With
    d = p_i − p_k, v_i = u_i t_i and the modelled acceleration
    a_i = k_v (s − u_i) t_i + u_i² κ_i n_i (n_i the left normal):

        ψ = ḣ + α·H(h),   ḣ = 2 d·(v_i − v_k)/R²
        ψ̇ = ḧ + α·H'(h) ḣ,  ḧ = 2 (|v_i − v_k|² + d·(a_i − a_k))/R²

    ψ̇ is affine in s: a = 2 k_v d·t_i / R² [1/(m s)], and c = −(ψ̇ − a s) − βψ − γψ³
    [1/s²].  Neighbours run along the last-but-one axis of p_k, v_k, a_k (…, n, 2);
    car i's arguments broadcast against them (speed and curvature with a trailing
    axis added).  α [1/s] has shape (q,) or broadcasts to (…, n, q).
    β, γ and k_v default to :data:`HOCBF_BETA`, :data:`HOCBF_GAMMA` and
    :data:`SPEED_LOOP_GAIN`.  Returns a, c and ψ [1/s], shape (…, n).
    """
    beta = HOCBF_BETA if beta is None else beta
    gamma = HOCBF_GAMMA if gamma is None else gamma
    gain = SPEED_LOOP_GAIN if gain is None else gain
    p_i, t_i = np.asarray(p_i, dtype=float), np.asarray(t_i, dtype=float)
    d = p_i - np.asarray(p_k, dtype=float)
    u = np.asarray(speed_i, dtype=float)[..., None]
    kap = np.asarray(curvature_i, dtype=float)[..., None]
    n_i = np.stack([-t_i[..., 1], t_i[..., 0]], axis=-1)
    v_i = u * t_i
    dv = v_i - np.asarray(v_k, dtype=float)
    r2 = float(radius) ** 2
    h = (np.sum(d * d, axis=-1) - r2) / r2
    h_dot = 2.0 * np.sum(d * dv, axis=-1) / r2
    weights = np.asarray(alpha, dtype=float)  # (q,) or broadcastable to (…, n, q)
    q = weights.shape[-1]
    value = h_dot + np.sum(basis(h, q) * weights, axis=-1)
    # a_i without the command's share: −k_v u_i t_i + u_i² κ_i n_i
    a_free = -gain * u * t_i + (u * u * kap) * n_i - np.asarray(a_k, dtype=float)
    h_ddot_free = 2.0 * (np.sum(dv * dv, axis=-1) + np.sum(d * a_free, axis=-1)) / r2
    psi_dot_free = h_ddot_free + np.sum(basis_derivative(h, q) * weights, axis=-1) * h_dot
    a = 2.0 * gain * np.sum(d * t_i, axis=-1) / r2
    c = -psi_dot_free - beta * value - gamma * value**3
    return a, c, value
