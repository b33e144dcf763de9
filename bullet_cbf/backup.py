"""The ``"brake"`` barrier form: a braking-distance certificate that keeps every tick feasible.

The certificate (backup-CBF / RSS style; :mod:`bullet_cbf.cbf` explains the forms).  The
backup policy is the service brake: command the bottom of the speed range (0 m/s), which
the low level's speed loop turns into a deceleration of ``LowLevelParams.decel_max``
(8 m/s²: the reference slews down at that rate and the wheel torque is limited to what
produces it) where the tyres allow, and never less than a_b = :data:`BRAKE_DECEL`
(``world.lowlevel.BRAKE_GUARANTEED``, 7.2 m/s², measured on every track, the descent
included).  As in RSS a car counts on its own brake with the guaranteed a_b and credits
a leader with the strongest brake, a_L = :data:`LEADER_DECEL` (``decel_max``).

For car i and a neighbour k it is responsible for (k not behind i,
:func:`bullet_cbf.qp.behind`), with d = |p_k − p_i|, e = (p_k − p_i)/d the line of centres,
c_i = t_i·e and c_k = v_k·e/|v_k|:

    h_c(u) = d − D − c_i·T_i(u) + s_k  ≥ 0                                   [m]
    T_i(u) = travel of i if it commands u now and brakes from the next tick
           = (Δt + τ)·w + w²/(2a_b),  w = min(u, v_i + a_acc·Δt)     (u ≥ v_i)
           = Δt·v_i + τ·w + w²/(2a_b), w = max(u, v_i − a_b·Δt)       (u < v_i)
           (never below T_b = τ·v_i + v_i²/(2a_b), the brake applied now)
    s_k    = c_k |v_k|²/(2a_L)                          (c_k ≥ 0: k moves away)
           = c_k |v_k|²/(2a_b) + c_k·(Δt + τ)·|v_k|     (c_k < 0: k comes towards i)

D = R + :data:`CERT_BUFFER`, Δt the control period, τ = :data:`BRAKE_LAG` the lag of the
speed loop behind its reference (measured: the car stops from a brake command at v within
v²/(2·8) + 0.05·v on the ramp and the ring, 5–20 m/s), a_acc = ``LowLevelParams.accel_max``.
i's stopping travel projected on the line of centres bounds the final distance from below
(|x| ≥ x·e); a k that moves away is assumed to brake at a_L at once (the worst case for a
leader, no credit for its reaction time), one that comes towards i to brake at a_b after
Δt + τ (i keeps the whole conflict alone, as if k were not filtered: when both cars are
responsible, both count the closing in full).  At the ramp's merge this makes the merging
car brake while the main-lane car closes on it from beside-behind (its straight stopping
path runs into the main lane); sharing the budget instead (each may travel
(d − D)/(c_i + |c_k|), first choice or fallback) stalled 5 and 2 of 10 development ramp
trials with a CBF-QP ego in a standoff at the merge, both cars stopped at d ≈ D.  T_i is
nondecreasing in u, so {u : h_c(u) ≥ 0} = [lo, U_k], an UPPER
bound on the command; with c_i ≤ 0 braking does not shorten the projected gap and the
pair puts no bound on i (k's own certificate covers it).

Feasible by construction.  U_k is clipped to be ≥ lo, the brake command, so the hard set
[lo, min_k U_k] is never empty.  Under the model the clip never bites: if the command of
the last tick passed the certificate, braking now is its own continuation (T_b ≤ what the
last tick's T_i left, for τ ≥ Δt/2), so lo passes.  A tick where even T_b fails
(h_c(lo) < 0: at spawn, or where the model is wrong — curved roads, a car coming towards
i, estimated headings) is counted as a *certificate violation*, not hidden; the car
brakes then.

Who is responsible.  As in RSS a car closing from behind is the follower's: the leader
keeps no row against it, and the follower's certificate assumes the leader may brake at
a_L at any time.  At a merge both cars see each other beside or ahead (the behind mask
drops only bearings beyond 110°); the certificate bounds whichever car's own travel closes
the gap (c_i > 0), so both are constrained while they converge, and once one is ahead the
other (now following, c > 0 only for it) yields.

Behaviour and certificate (lexicographic).  The paper's row ψ = ḣ + α·H ≥ 0 stays the
driver's behaviour, enforced as in ``"hocbf"`` (rows and command box of
:func:`bullet_cbf.cbf.row`, :func:`bullet_cbf.cbf.command_box`).  The certificate and
the range [lo, hi] are hard; the behaviour set is intersected with them when the
intersection is non-empty, and the command is the nominal speed (or the QP's objective)
clipped onto it.  Otherwise the tick is an *override*: the behaviour's own least-violation
command (:func:`bullet_cbf.qp.least_violation`) clipped onto the hard set, i.e. first the
certificate, then as little behaviour violation as it allows, then the objective.  The
activity label for the learner is the behaviour rows only (binding ones, or the violated
ones in an override), never the certificate.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bullet_cbf.world.lowlevel import BRAKE_GUARANTEED, LowLevelParams

BRAKE = "brake"
"""The name of this form in ``barrier = ...``."""

BRAKE_DECEL = BRAKE_GUARANTEED
"""a_b [m/s²]: the deceleration a car counts on from its own backup (the service brake,
command 0) and from a car coming towards it: the least the brake achieves on any shipped
track (``world.lowlevel.BRAKE_GUARANTEED``; tests/world/test_physics.py)."""
LEADER_DECEL = LowLevelParams().decel_max
"""a_L [m/s²]: the strongest a leader may brake (``LowLevelParams.decel_max``): the least
stopping distance a follower may credit it with (RSS's a_max,brake)."""
BRAKE_ACCEL = LowLevelParams().accel_max
"""a_acc [m/s²]: the fastest the speed can rise over one control period."""
BRAKE_LAG = 0.1
"""τ [s]: lag of the car's speed behind the speed loop's reference when braking; twice the
largest measured effective lag (0.05 s at 20 m/s; the 4 % shortfall of the achieved
deceleration, 7.7 against 8 m/s², is inside it up to ≈ 25 m/s)."""
CERT_BUFFER = 0.5
"""D − R [m]: the certificate keeps the stopped cars this much beyond the safety radius
(straight-line projection of curved routes, the tracker's position error)."""


def pair_bound(
    pi0, pi1, t0, t1, u, pk0, pk1, vk0, vk1, radius, dt, lo, hi, decel, leader, lag, accel,
    buffer,
):  # fmt: skip
    """(U, h_c at the brake [m]) of car i at (pi0, pi1), tangent (t0, t1), speed u [m/s],
    against k at (pk0, pk1) with velocity (vk0, vk1) [m/s]: the largest command in [lo, hi]
    whose certificate holds (lo if even the brake's fails); ``decel`` = a_b, ``leader`` = a_L
    (:func:`constants`).  Plain arithmetic (numba compiles this same function,
    :mod:`bullet_cbf.backup_kernels`)."""
    d0 = pk0 - pi0
    d1 = pk1 - pi1
    dist = math.sqrt(d0 * d0 + d1 * d1)
    e0 = d0 / dist if dist > 1e-9 else t0
    e1 = d1 / dist if dist > 1e-9 else t1
    ci = t0 * e0 + t1 * e1
    vk = math.sqrt(vk0 * vk0 + vk1 * vk1)
    along = vk0 * e0 + vk1 * e1  # c_k |v_k|
    v = max(u, 0.0)
    t_brake = lag * v + v * v / (2.0 * decel)
    if ci <= 1e-9:  # braking does not shorten the projected gap: no bound, not i's to keep
        return hi, math.inf
    rho = dt + lag
    # k's braking distance at a_L (c_k ≥ 0, credited) or its travel towards i if it brakes
    # at a_b only after Δt + τ (c_k < 0, charged)
    if along >= 0.0:
        budget = dist - radius - buffer + along * vk / (2.0 * leader)
    else:
        budget = dist - radius - buffer + along * (vk / (2.0 * decel) + rho)
    value = budget - ci * t_brake  # h_c at the brake: the projected gap left
    if value < 0.0:
        return lo, value
    q = budget / ci  # T_i(u) ≤ q
    w_up = v + accel * dt
    if q >= rho * w_up + w_up * w_up / (2.0 * decel):
        return hi, value
    if q >= rho * v + v * v / (2.0 * decel):  # u ≥ v: (Δt + τ) w + w²/(2a_b) = q
        w = decel * (-rho + math.sqrt(rho * rho + 2.0 * q / decel))
    else:  # u < v: Δt v + τ w + w²/(2a_b) = q (q − Δt v may be < 0: brake-like commands)
        rest = max(q - dt * v, 0.0)
        w = decel * (-lag + math.sqrt(lag * lag + 2.0 * rest / decel))
        w = max(w, v - decel * dt)
    return min(max(w, lo), hi), value


def travel(u: float, v: float, dt: float, lag: float = BRAKE_LAG, decel: float = BRAKE_DECEL,
           accel: float = BRAKE_ACCEL) -> float:  # fmt: skip
    """T_i(u) [m]: the modelled travel of a car at speed v [m/s] that commands u [m/s] now and
    brakes from the next tick on (the function :func:`pair_bound` inverts)."""
    v = max(v, 0.0)
    t_brake = lag * v + v * v / (2.0 * decel)
    if u >= v:
        w = min(u, v + accel * dt)
        return (dt + lag) * w + w * w / (2.0 * decel)
    w = max(u, v - decel * dt)
    return max(dt * v + lag * w + w * w / (2.0 * decel), t_brake)


def certificate_bounds(
    p_i: ArrayLike, t_i: ArrayLike, speed: float, p_k: ArrayLike, v_k: ArrayLike,
    radius: float, dt: float, lo: float, hi: float,
) -> tuple[NDArray, NDArray]:  # fmt: skip
    """:func:`pair_bound` of car i against neighbours k (rows of p_k, v_k, (n, 2)):
    (U [m/s], h_c at the brake [m]; inf where the pair puts no bound on i), (n,) each (the
    numpy reference of the kernels)."""
    p_k, v_k = np.atleast_2d(p_k), np.atleast_2d(v_k)
    out = [
        pair_bound(p_i[0], p_i[1], t_i[0], t_i[1], speed, pk[0], pk[1], vk[0], vk[1], radius,
                   dt, lo, hi, *constants())
        for pk, vk in zip(p_k, v_k, strict=True)
    ]  # fmt: skip
    return np.array([b for b, _ in out]), np.array([h for _, h in out])


def constants() -> tuple[float, float, float, float, float]:
    """(a_b, a_L, τ, a_acc, D − R): the certificate's constants, in the kernels' order."""
    return BRAKE_DECEL, LEADER_DECEL, BRAKE_LAG, BRAKE_ACCEL, CERT_BUFFER


def decide(qp, h: float, g: float, a: NDArray, c: NDArray, lbx: float, ubx: float, lo: float,
           bound: float, tol: float = 1e-6) -> tuple[float, bool, NDArray, str]:  # fmt: skip
    """One car's lexicographic decision: behaviour rows a s ≥ c in their box [lbx, ubx],
    hard set [lo, bound].  Returns (command, override, label rows, status): the QP's
    minimiser of ½h s² + g s over the intersection (``qp`` a :class:`~bullet_cbf.qp.SpeedQp`,
    or None for the closed form), or in an override the behaviour's least violation clipped
    onto the hard set; label rows are the binding (or violated) behaviour rows."""
    from bullet_cbf.qp import least_violation, solve_closed_form, violated

    low, high = max(lbx, lo), min(ubx, bound)
    res = None
    if low <= high:
        res = (solve_closed_form if qp is None else qp.solve)(h, g, a, c, low, high)
    if res is not None and res.feasible:
        return res.x, False, res.active(tol), res.status
    s = min(max(least_violation(a, c, lbx, ubx), lo), bound)
    return s, True, violated(a, c, s, tol), "override"
