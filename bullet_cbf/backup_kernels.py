"""numba kernels of the ``"brake"`` form (:mod:`bullet_cbf.backup`): the certificate bounds
of one car or of every driver of a tick, the drivers' lexicographic closed forms
(``CbfQp.act_batch``) and the impact-aware lookahead of the targets' problems.

The pair arithmetic is :func:`bullet_cbf.backup.pair_bound` itself, compiled; the behaviour
rows are those of the ``hocbf`` form (:mod:`bullet_cbf.cbf_kernels`).  :func:`warm` compiles
(or loads) every kernel for the types the tick passes, as :mod:`bullet_cbf.cbf_kernels`'s does.
"""

from __future__ import annotations

import numpy as np

from bullet_cbf import backup, cbf_kernels
from bullet_cbf.cbf_kernels import _behind, _target_problems, _verdict, command_box, interval
from bullet_cbf.jit import kernel

_pair = kernel(backup.pair_bound)


@kernel
def car_bound(p_i, t_i, u, p, v, radius, dt, lo, hi, decel, leader, lag, accel, buffer):
    """(U, certificates violated) of one car against neighbours at p, v (n, 2)."""
    bound, bad = hi, 0
    for k in range(p.shape[0]):
        b, value = _pair(
            p_i[0], p_i[1], t_i[0], t_i[1], u, p[k, 0], p[k, 1], v[k, 0], v[k, 1], radius, dt,
            lo, hi, decel, leader, lag, accel, buffer,
        )  # fmt: skip
        bound = min(bound, b)
        bad += value < 0.0
    return bound, bad


@kernel
def tick_bounds(
    cars, live, pos, vel, position, tangent, speed, radius, dt, lo, hi, cos_limit, decel, leader,
    lag, accel, buffer,
):  # fmt: skip
    """:func:`car_bound` of cars ``cars`` (G,) against the tracked cars not behind them
    (the arrays of :func:`bullet_cbf.qp.tick_rows`): (U, violated), (G,) each."""
    g_n, n = cars.shape[0], live.shape[1]
    bound = np.full(g_n, hi)
    bad = np.zeros(g_n, dtype=np.int64)
    for g in range(g_n):
        i = cars[g]
        pi0, pi1, t0, t1 = position[i, 0], position[i, 1], tangent[i, 0], tangent[i, 1]
        for k in range(n):
            if not live[i, k]:
                continue
            pk0, pk1 = pos[i, k, 0], pos[i, k, 1]
            if _behind(pi0, pi1, t0, t1, pk0, pk1, cos_limit):
                continue
            b, value = _pair(
                pi0, pi1, t0, t1, speed[i], pk0, pk1, vel[i, k, 0], vel[i, k, 1], radius[i],
                dt, lo, hi, decel, leader, lag, accel, buffer,
            )  # fmt: skip
            bound[g] = min(bound[g], b)
            bad[g] += value < 0.0
    return bound, bad


@kernel
def least_violation(a, c, lbx, ubx):
    """:func:`bullet_cbf.qp.least_violation` of one problem (rows with |a| ≤ 1e-12 ignored)."""
    low, high = -np.inf, np.inf
    for k in range(a.shape[0]):
        if abs(a[k]) <= 1e-12:
            continue
        r = c[k] / a[k]
        if a[k] > 0.0:
            low = max(low, r)
        else:
            high = min(high, r)
    if np.isinf(low) and np.isinf(high):
        return lbx
    s = high if np.isinf(low) else low if np.isinf(high) else 0.5 * (low + high)
    return min(max(s, lbx), ubx)


@kernel
def closed_forms(keep, a, c, speed, lo, hi, nominal, tol, down, up, bound):
    """The drivers' lexicographic decisions of one tick (:func:`bullet_cbf.backup.decide`
    with the closed form): per car g the command x, override, and its label rows (binding
    behaviour rows, or the violated ones in an override)."""
    g_n, n = a.shape
    x = np.empty(g_n)
    override = np.zeros(g_n, dtype=np.bool_)
    label = np.zeros((g_n, n), dtype=np.bool_)
    for g in range(g_n):
        lbx, ubx = command_box(True, speed[g], lo, hi, down, up)
        low, high = interval(a[g], c[g], max(lbx, lo), min(ubx, bound[g]), 1e-12)
        if low <= high:
            x[g] = min(max(nominal[g], low), high)
            for k in range(n):
                margin = a[g, k] * x[g] - c[g, k]
                label[g, k] = keep[g, k] and margin <= tol * (1.0 + abs(c[g, k]))
            continue
        override[g] = True
        x[g] = min(max(least_violation(a[g], c[g], lbx, ubx), lo), bound[g])
        for k in range(n):
            margin = a[g, k] * x[g] - c[g, k]
            label[g, k] = keep[g, k] and margin < -tol * (1.0 + abs(c[g, k]))
    return x, override, label


@kernel
def lookahead(
    pos, vel, acc, col, alphas, rr, radius, min_speed, s_max, cos_limit, beta, gamma, gain,
    down, up, dt, decel, leader, lag, accel, buffer,
):  # fmt: skip
    """:func:`bullet_cbf.cbf_kernels.lookahead` for targets of the ``brake`` form: m_j [1/s];
    the target's problem predicted to need an override (its behaviour rows, hocbf, against
    its certificate set [0, U_j] at t_f: empty); and the ego's deficit d_j [1/s] (its
    behaviour row's shortfall at the target's best speed without the ego's rows)."""
    m, p_j, t_j, speed, known, a, c = _target_problems(
        True, pos, vel, acc, col, alphas, rr, min_speed, cos_limit, beta, gamma, gain
    )
    n_j, n = col.shape[0], pos.shape[0]
    flagged = np.zeros(n_j, dtype=np.bool_)
    deficit = np.zeros(n_j)
    for j in range(n_j):
        bound, rest = s_max, s_max  # the certificate set, with and without the ego (node 0)
        for k in range(n):
            if k == col[j] or _behind(p_j[j, 0], p_j[j, 1], t_j[j, 0], t_j[j, 1], pos[k, 0],
                                      pos[k, 1], cos_limit):  # fmt: skip
                continue
            b, _ = _pair(
                p_j[j, 0], p_j[j, 1], t_j[j, 0], t_j[j, 1], speed[j], pos[k, 0], pos[k, 1],
                vel[k, 0], vel[k, 1], radius, dt, 0.0, s_max, decel, leader, lag, accel, buffer,
            )  # fmt: skip
            bound = min(bound, b)
            if k > 0:
                rest = min(rest, b)
        lbx, ubx = command_box(True, speed[j], 0.0, s_max, down, up)
        flagged[j], deficit[j] = _verdict(
            a[j], c[j], lbx, ubx, min(ubx, bound), min(ubx, rest), known[j]
        )
    return m, flagged, deficit


def observation_bound(obs, responsible: bool = True) -> tuple[float, int]:
    """(U [m/s], certificates violated) of the observing car: its hard set is [lo, U].
    Rows against every car in ``obs.others`` not behind it (:func:`bullet_cbf.qp.ahead`)."""
    from bullet_cbf.qp import ahead

    lo, hi = (float(x) for x in obs.speed_range)
    ids = sorted(obs.others)
    if not ids:
        return hi, 0
    p = np.array([obs.others[k].position for k in ids], dtype=float)
    v = np.array([obs.others[k].velocity for k in ids], dtype=float)
    if responsible:
        keep = ahead(obs, p)
        p, v = p[keep], v[keep]
    me = obs.me
    return car_bound(
        cbf_kernels.c_array(me.position), cbf_kernels.c_array(me.tangent), float(me.speed), p, v,
        float(obs.safety_radius), float(obs.dt), lo, hi, *backup.constants(),
    )  # fmt: skip


def warm() -> None:
    """Compile (or load) every kernel for the types of the tick."""
    f2, f3 = np.zeros((1, 2)), np.zeros((1, 1, 2))
    w, one, idx = np.ones((1, 2)), np.ones(1), np.zeros(1, dtype=np.int64)
    live = np.ones((1, 1), dtype=np.bool_)
    consts = backup.constants()
    car_bound(f2[0], f2[0], 1.0, f2, f2, 6.0, 0.05, 0.0, 1.0, *consts)
    tick_bounds(idx, live, f3, f3, f2, f2, one, one, 0.05, 0.0, 1.0, -0.3, *consts)
    closed_forms(live, f2[:, :1], f2[:, :1], one, 0.0, 1.0, one, 1e-6, 1.0, 1.0, one)
    lookahead(f2, f2, f2, idx, w, 1.0, 6.0, 0.5, 20.0, -0.3, 5.0, 0.1, 2.0, 3.5, 1.5, 0.05,
              *consts)  # fmt: skip
