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

Three ways of enforcing the row ψ_jk = ḣ_jk + α·H(h_jk) ≥ 0 (``barrier``; the default is
``"brake"``, :data:`DEFAULT_BARRIER`):

* ``"paper"`` — the paper's: the decision s_j is taken to be the car's velocity, so
  ψ_jk(s_j) ≥ 0 is the constraint (:func:`speed_constraint_rows`).  On a car with
  inertia the speed is a state: a "feasible" command can lie far below the speed
  the car actually has, and the row then holds for a velocity the car does not
  have (the measured failure of this form: h < 0 on the ramp).
* ``"hocbf"`` — acceleration level (a high-order CBF, the paper's "future
  work: high relative degree"): ψ_jk is a function of the state, and the
  constraint is ψ̇_jk + β ψ_jk + γ ψ_jk³ ≥ 0, with ψ̇ through a model of the car's
  speed loop, u̇_j = k_v (s_j − u_j) (u_j the speed, s_j the command), and the route
  curvature κ_j (centripetal acceleration u_j² κ_j along the left normal).  The
  command is bounded so that the model stays within what the car can do:
  k_v (s_j − u_j) ∈ [−:data:`MODEL_DECEL`, :data:`MODEL_ACCEL`] (:func:`speed_box`).
  ψ̇ is affine in s_j, so this is the same 1-D QP (:func:`hocbf_rows`).

* ``"brake"`` (default) — feasible by construction (:mod:`bullet_cbf.backup`): the brake
  is the *certificate*.  Each car keeps, against every car ahead of or beside it, a
  braking-distance barrier (backup CBF / RSS: if it commands s now and brakes at
  a_b = ``world.lowlevel.BRAKE_GUARANTEED`` from the next tick on, and a leader brakes at
  up to ``LowLevelParams.decel_max``, the two stop at least R + 0.5 m apart along their
  line of centres).  Each
  such row is an upper bound on s, clipped to be ≥ the brake command, so the hard set
  [brake, min bounds] is never empty; the behaviour rows (those of ``"hocbf"``) are met
  when they fit inside it and are overridden (least violation within the hard set,
  counted) when they do not.  No tick is infeasible; a tick at which even the brake
  fails the certificate (the model was wrong) is counted as a certificate violation.
  Chosen over a feasibility-guaranteed HOCBF (Xiao et al. 2022, one extra constraint
  per row) because the car's true backup, the brake, has a closed-form rollout: the
  certificate is exact in 1-D under the model, not a sufficient condition on ψ.

α keeps its meaning in all three: the specification is the paper's row ψ ≥ 0, and
Algorithm 2 regresses ḣ on H where a row binds (for ``"brake"``, a behaviour row).  β, γ
and the speed-loop model are physical constants shared by every driver (below), not part
of α.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

DEFAULT_Q = 2
"""Number of terms of the parametric basis H (the paper's figures use q = 2)."""

BARRIERS = ("hocbf", "paper", "brake")
"""The enforcement forms of the row ψ = ḣ + α·H ≥ 0 (see the module docstring)."""
DEFAULT_BARRIER = "brake"
"""The form of a car that does not name one (``[defaults] barrier``)."""

SPEED_LOOP_GAIN = 2.0
"""k_v [1/s] of the speed-loop model u̇ = k_v (s − u).  The low level
(:mod:`bullet_cbf.world.lowlevel`) follows a speed step at its limits (≈ 3.1 m/s² drive,
≈ 7.7 m/s² brake) and settles a small step within ≈ 0.2 s: after one control
period of latency it is at least as fast as this model everywhere inside
:func:`speed_box`, so the car does at least the acceleration the constraint asks
for (``tests/test_cbf.py``)."""
MODEL_ACCEL = 3.0
"""Largest acceleration the model may ask for [m/s²] (the low level's drive limit)."""
MODEL_DECEL = 7.0
"""Largest deceleration the model may ask for [m/s²] (service brake 8 m/s², below μg)."""
BOX_BELOW = MODEL_DECEL / SPEED_LOOP_GAIN
"""How far below the car's speed a ``hocbf`` command may lie [m/s] (:func:`speed_box`)."""
BOX_ABOVE = MODEL_ACCEL / SPEED_LOOP_GAIN
"""How far above the car's speed a ``hocbf`` command may lie [m/s] (:func:`speed_box`)."""
HOCBF_BETA = 5.0
"""β [1/s]: linear class-K gain of the acceleration-level condition: ψ may decay no
faster than e^(−βt), and ψ < 0 recovers with a time constant of about 1/β."""
HOCBF_GAMMA = 0.1
"""γ [s]: cubic class-K gain of the acceleration-level condition (ψ in 1/s).  It takes
over from βψ above ψ ≈ √(β/γ) ≈ 7 1/s, where the condition would otherwise bind on a
ψ that is far from its boundary (ψ grows like α₂h³; see the README's "Barrier forms").
β and γ were chosen on development seeds 1000–1019 of the three ramp scenarios
(noise-free and noisy, both egos) among β ∈ {2, 5, 10} × γ ∈ {0.1, 1, 10}: with
β = 5, γ = 0.1 no noise-free development seed left h ≥ 0, and the cautious ramp gained
most (on seeds 0–19, two CBF-QP-ego configurations dip to −0.004 and −0.011: README)."""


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
    """dH/dh = [1, 3h², …, (2q−1) h^(2q−2)], shape (..., q) (for ψ̇ of the hocbf form)."""
    h = np.asarray(h, dtype=float)
    powers = 2 * np.arange(q) + 1
    return powers * h[..., None] ** (powers - 1)


def kappa(h: ArrayLike, alpha: ArrayLike) -> NDArray:
    """Class-K term κ(h) = α·H(h) [1/s]; α in 1/s, shape (q,) or broadcasting to (…, q)."""
    alpha = np.asarray(alpha, dtype=float)
    if alpha.ndim == 1:
        return basis(h, alpha.shape[-1]) @ alpha
    return np.sum(basis(h, alpha.shape[-1]) * alpha, axis=-1)  # one α per problem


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


def command_gain(barrier_form: str, dt: float) -> float:
    """Deceleration per m/s of command below the speed [1/s], in the form's reading of
    the command: ``paper`` — the velocity to have one control period ``dt`` later
    (1/dt); ``hocbf`` — a speed-loop target (k_v).  (Hard brakes, :mod:`bullet_cbf.metrics`.)"""
    return 1.0 / dt if barrier_form == "paper" else SPEED_LOOP_GAIN


def unreachable(barrier_form: str, speed: float, command: float, dt: float, decel: float) -> bool:
    """A command further below the speed u [m/s] than the car can brake at ``decel``.

    In the form's own reading of the command s [m/s]: ``paper`` — s is the velocity
    the row assumes the car has now, so it is unreachable when u − s > decel·dt (one
    control period); ``hocbf`` — s is a speed-loop target asking k_v (s − u), which is
    unreachable when k_v (u − s) > decel (never inside :func:`speed_box`); ``brake`` —
    never: a command below the behaviour's box is the brake itself, the backup the
    certificate assumes (:mod:`bullet_cbf.backup`).
    """
    if barrier_form == "brake":
        return False
    if barrier_form == "paper":
        return speed - command > decel * dt + 1e-9
    return SPEED_LOOP_GAIN * (speed - command) > decel + 1e-9
