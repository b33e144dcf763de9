"""Pairwise parametric control barrier functions: the one home of h, ḣ, H, κ, the rows
and the command box.

Each formula is a plain function of scalars (:func:`pair_h`, :func:`pair_rate`,
:func:`class_k`, :func:`row`, :func:`command_box`) that the tick's numba kernels compile
(:mod:`bullet_cbf.cbf_kernels`) and that the numpy functions here (:func:`barrier_h`,
:func:`basis`, :func:`kappa`) call on arrays: one source.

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
ḣ_jk = a_jk s_j + b_jk (see :func:`row`).

Three ways of enforcing the row ψ_jk = ḣ_jk + α·H(h_jk) ≥ 0 (``barrier``; the default is
``"brake"``, :data:`DEFAULT_BARRIER`):

* ``"paper"`` — the paper's: the decision s_j is taken to be the car's velocity, so
  ψ_jk(s_j) ≥ 0 is the constraint (:func:`row`, ``hocbf`` False).  On a car with
  inertia the speed is a state: a "feasible" command can lie far below the speed
  the car actually has, and the row then holds for a velocity the car does not
  have (the measured failure of this form: h < 0 on the ramp).
* ``"hocbf"`` — acceleration level (a high-order CBF, the paper's "future
  work: high relative degree"): ψ_jk is a function of the state, and the
  constraint is ψ̇_jk + β ψ_jk + γ ψ_jk³ ≥ 0, with ψ̇ through a model of the car's
  speed loop, u̇_j = k_v (s_j − u_j) (u_j the speed, s_j the command), and the route
  curvature κ_j (centripetal acceleration u_j² κ_j along the left normal).  The
  command is bounded so that the model stays within what the car can do:
  k_v (s_j − u_j) ∈ [−:data:`MODEL_DECEL`, :data:`MODEL_ACCEL`] (:func:`command_box`).
  ψ̇ is affine in s_j, so this is the same 1-D QP (:func:`row`, ``hocbf`` True).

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
DEFAULT_ALPHA = (1.0, 0.05)
"""α [1/s] of a car that names none (``[defaults] alpha``), and the prior ᾱ of a target
whose α has not been learned yet."""

BARRIERS = ("hocbf", "paper", "brake")
"""The enforcement forms of the row ψ = ḣ + α·H ≥ 0 (see the module docstring)."""
DEFAULT_BARRIER = "brake"
"""The form of a car that does not name one (``[defaults] barrier``)."""

SPEED_LOOP_GAIN = 2.0
"""k_v [1/s] of the speed-loop model u̇ = k_v (s − u).  The low level
(:mod:`bullet_cbf.world.lowlevel`) follows a speed step at its limits (≈ 3.1 m/s² drive,
≈ 7.7 m/s² brake) and settles a small step within ≈ 0.2 s: after one control
period of latency it is at least as fast as this model everywhere inside
:func:`command_box`, so the car does at least the acceleration the constraint asks
for (``tests/test_cbf.py``)."""
MODEL_ACCEL = 3.0
"""Largest acceleration the model may ask for [m/s²] (the low level's drive limit)."""
MODEL_DECEL = 7.0
"""Largest deceleration the model may ask for [m/s²] (service brake 8 m/s², below μg)."""
BOX_BELOW = MODEL_DECEL / SPEED_LOOP_GAIN
"""How far below the car's speed a ``hocbf`` command may lie [m/s] (:func:`command_box`)."""
BOX_ABOVE = MODEL_ACCEL / SPEED_LOOP_GAIN
"""How far above the car's speed a ``hocbf`` command may lie [m/s] (:func:`command_box`)."""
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


# The formulas, once: plain functions of scalars (or of numpy arrays, element by element)
# that numba also compiles (bullet_cbf.cbf_kernels); the numpy functions below call them.
# Powers are products (h*h*h, not h**3: libm's pow differs between machines, bullet_cbf.jit).


def pair_h(d0, d1, rr):
    """h = (|d|² − R²)/R² [-] of a pair at offset d = p_j − p_k [m]; rr = R² [m²]."""
    return (d0 * d0 + d1 * d1 - rr) / rr


def pair_rate(d0, d1, dv0, dv1, rr):
    """ḣ = 2 d·Δv/R² [1/s] of a pair at offset d [m] closing at Δv = v_j − v_k [m/s]."""
    return 2.0 * (d0 * dv0 + d1 * dv1) / rr


def class_k(h, w):
    """(α·H(h), α·H'(h)) [1/s]: H = [h, h³, …, h^(2q−1)], H' = dH/dh = [1, 3h², …], with
    α = w (q,) [1/s], an array or a list.  h may be an array (then w[j] a scalar or an
    array broadcasting to it)."""
    value, slope = h * w[0], w[0]  # numpy's sums start from the first term, not from 0
    odd, even = h, 1.0  # h^(2j+1), h^(2j)
    for j in range(1, len(w)):
        even = even * h * h
        odd = odd * h * h
        value = value + odd * w[j]
        slope = slope + (2 * j + 1) * even * w[j]
    return value, slope


def row(hocbf, pi0, pi1, t0, t1, u, curv, pk0, pk1, vk0, vk1, ak0, ak1, w, rr, beta, gamma, gain):
    """One row a·s ≥ c of car i's command s against neighbour k, and ψ = ḣ + α·H(h).

    Car i at p_i [m] moves at speed u [m/s] along its route's unit tangent t_i, which
    turns with curvature κ_i = ``curv`` [1/m] (positive to the left); k has position p_k,
    velocity v_k [m/s] and acceleration a_k [m/s²] (estimated); α = w (q,) [1/s]; rr = R².

    ``hocbf`` False (the ``paper`` form): with v_i = s t_i, ḣ = a s + b, and the row is
    ψ(s) ≥ 0: a = 2 d·t_i/R² [1/m], c = −b − α·H(h) [1/s] (ψ is returned as 0).

    ``hocbf`` True: ψ̇ + βψ + γψ³ ≥ 0 through the speed-loop model, with d = p_i − p_k,
    v_i = u t_i and a_i = k_v (s − u) t_i + u² κ_i n_i (n_i the left normal, k_v = ``gain``):

        ψ = ḣ + α·H(h),   ḣ = 2 d·(v_i − v_k)/R²
        ψ̇ = ḧ + α·H'(h) ḣ,  ḧ = 2 (|v_i − v_k|² + d·(a_i − a_k))/R²

    ψ̇ is affine in s: a = 2 k_v d·t_i/R² [1/(m s)], c = −(ψ̇ − a s) − βψ − γψ³ [1/s²].
    """
    d0 = pi0 - pk0
    d1 = pi1 - pk1
    h = pair_h(d0, d1, rr)
    ah, ah_slope = class_k(h, w)  # α·H(h), α·H'(h)
    if not hocbf:
        return pair_rate(d0, d1, t0, t1, rr), pair_rate(d0, d1, vk0, vk1, rr) - ah, 0.0
    dv0 = u * t0 - vk0
    dv1 = u * t1 - vk1
    h_dot = pair_rate(d0, d1, dv0, dv1, rr)
    value = h_dot + ah
    uuk = u * u * curv
    af0 = -gain * u * t0 + uuk * -t1 - ak0  # a_i without the command's share, minus a_k
    af1 = -gain * u * t1 + uuk * t0 - ak1
    h_ddot_free = 2.0 * ((dv0 * dv0 + dv1 * dv1) + (d0 * af0 + d1 * af1)) / rr
    psi_dot_free = h_ddot_free + ah_slope * h_dot
    a = 2.0 * gain * (d0 * t0 + d1 * t1) / rr
    c = -psi_dot_free - beta * value - gamma * (value * value * value)
    return a, c, value


def command_box(hocbf, u, lo, hi, down, up):
    """Bounds of the command s [m/s] of a car at speed u [m/s] within [lo, hi].

    ``hocbf`` False (the ``paper`` form): [lo, hi].  True (``hocbf`` and the behaviour
    rows of ``brake``): also u − down ≤ s ≤ u + up (down = :data:`BOX_BELOW`, up =
    :data:`BOX_ABOVE`), so that the modelled acceleration k_v (s − u) is one the car has;
    a car slower than ``down`` may still command lo: it can always stop.
    """
    u = max(u, 0.0)
    if not hocbf:
        return lo, hi
    low = min(max(u - down, lo), hi)
    return low, min(max(u + up, low), hi)


def barrier_h(p_j: ArrayLike, p_k: ArrayLike, radius: float) -> NDArray:
    """Scaled barrier h_jk = (|p_j − p_k|² − R²)/R² [-] (:func:`pair_h`); positions in m,
    (..., 2)."""
    d = np.asarray(p_j, dtype=float) - np.asarray(p_k, dtype=float)
    return pair_h(d[..., 0], d[..., 1], float(radius) ** 2)


# On the scalars of a tick (the learner's one sample, the gate's pair) numpy's 0-d
# arithmetic costs more than the formula: one value goes to class_k as a Python float, one α
# as a list of floats (the same IEEE products and sums, so the same bits).


def _values(h: ArrayLike) -> float | NDArray:
    """h as :func:`class_k` takes it: a float when it is one value, else an array."""
    h = np.asarray(h, dtype=float)
    return float(h) if h.ndim == 0 else h


def _weights(alpha: ArrayLike) -> list[float] | NDArray:
    """α as :func:`class_k`'s w: one α (q,) as a list of floats; one per problem (…, q)
    with its q axis first, so that w[j] broadcasts over the rest."""
    alpha = np.asarray(alpha, dtype=float)
    return alpha.tolist() if alpha.ndim == 1 else np.moveaxis(alpha, -1, 0)


def basis(h: ArrayLike, q: int = DEFAULT_Q) -> NDArray:
    """Parametric basis H(h) = [h, h³, …, h^(2q−1)], shape (..., q): the terms
    :func:`class_k` sums (its value at the unit vectors)."""
    h, unit = _values(h), np.eye(q).tolist()
    return np.stack([np.asarray(class_k(h, unit[j])[0], dtype=float) for j in range(q)], axis=-1)


def kappa(h: ArrayLike, alpha: ArrayLike) -> NDArray:
    """Class-K term κ(h) = α·H(h) [1/s] (:func:`class_k`); α in 1/s, shape (q,) or
    broadcasting to (…, q) (one α per problem)."""
    return np.asarray(class_k(_values(h), _weights(alpha))[0], dtype=float)


def constraint_value(h: ArrayLike, h_dot: ArrayLike, alpha: ArrayLike) -> NDArray:
    """f = ḣ + α·H(h) [1/s]; f ≥ 0 is the parametric CBF condition."""
    return np.asarray(h_dot, dtype=float) + kappa(h, alpha)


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
    unreachable when k_v (u − s) > decel (never inside :func:`command_box`); ``brake`` —
    never: a command below the behaviour's box is the brake itself, the backup the
    certificate assumes (:mod:`bullet_cbf.backup`).
    """
    if barrier_form == "brake":
        return False
    if barrier_form == "paper":
        return speed - command > decel * dt + 1e-9
    return SPEED_LOOP_GAIN * (speed - command) > decel + 1e-9
