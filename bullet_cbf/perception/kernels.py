"""numba kernels of the trackers: the CTRV model of :mod:`bullet_cbf.perception.ctrv`
compiled (its transition, Jacobian and process noise, per row and in the extended
filter's predict), the Kalman update of the batched CTRV backends
(:mod:`bullet_cbf.perception.cores`), the CTRV report and the bank's sanity test
(:mod:`bullet_cbf.perception.estimation`); and the whole bank step of the batched EKF
over them (:func:`ekf_bank_step`, held equal to the step-by-step bank).

Each kernel is a loop over the (observer, target) pairs, on the bank's stacked x (n, dim)
and P (n, dim, dim) (in place where it steps them); small matrix products are summed left
to right (BLAS may group or fuse them) and sin/cos are libm's, so the results are the
same bytes on every machine.  ``tests/perception/test_tracker_kernels.py`` holds them to
the vector-algebra reference of ``tests/ctrv_reference.py`` to 1e-12.  numpy's Cholesky
test of positive definiteness is kept exactly: the kernel certifies the clear cases and
leaves the near-singular ones to numpy (:func:`cholesky_verdicts`).
"""

from __future__ import annotations

import math

import numpy as np

from bullet_cbf.jit import callable_from_kernels, cholesky, kernel
from bullet_cbf.perception import ctrv

callable_from_kernels(ctrv.sinc_of, ctrv.chord)
_transition = kernel(ctrv.transition)
_jacobian = kernel(ctrv.jacobian)
_process_noise = kernel(ctrv.process_noise)

_TWO_PI = 2.0 * np.pi
_INV_TWO_PI = 0.5 / np.pi


@kernel
def _wrap(a):
    """``sensing.wrap_angle`` of one angle."""
    return a - _TWO_PI * np.rint(a * _INV_TWO_PI)


@kernel
def sandwich(a, b, ab, out):
    """out ← (a b) aᵀ for a (r, n), b (n, n), with ab (r, n) as the workspace (``out`` may
    be ``b``: it is written after b is read)."""
    _times_transpose(a, b.T, ab)  # a b = a (bᵀ)ᵀ
    _times_transpose(ab, a, out)


@kernel
def _times_transpose(x, y, out):
    """out ← x yᵀ, each entry summed left to right."""
    for i in range(x.shape[0]):
        for j in range(y.shape[0]):
            acc = 0.0
            for e in range(x.shape[1]):
                acc += x[i, e] * y[j, e]
            out[i, j] = acc


@kernel
def cholesky_verdicts(p, idx, certain, out):
    """Which P of rows idx ``np.linalg.cholesky`` accepts: ``out[i]`` is 1 if P is finite
    and positive definite by a margin, 0 if it is not finite, −1 if numpy must decide;
    returns how many are −1.

    The margin: the lower Cholesky factorisation meets pivots dⱼ > 0 with
    Π dⱼ/Pⱼⱼ = det(H) > ``certain``, H = D^-½ P D^-½ (unit diagonal, so λ_max(H) ≤ n and
    λ_min(H) ≥ det(H)/nⁿ⁻¹).  A factorisation in floating point succeeds when
    λ_min(H) exceeds a small multiple of n² ε (Demmel), so with ``certain`` ≫ nⁿ⁻¹ n² ε
    numpy's LAPACK accepts P whatever order it sums in; only near-singular or
    indefinite P (a broken track, rare) are left to numpy.
    """
    n = p.shape[1]
    low = np.zeros((n, n))
    undecided = 0
    for i in range(idx.size):
        m = p[idx[i]]
        out[i] = 1
        for a in range(n):
            for b in range(n):
                if not math.isfinite(m[a, b]):
                    out[i] = 0
        if out[i] == 0:
            continue
        _, det = cholesky(m, low)  # det = 0 when a pivot fails
        if not det > certain:
            out[i] = -1
            undecided += 1
    return undecided


@kernel
def ctrv_ekf_predict(x, p, idx, dt, accel_var, yaw_var):
    """EKF predict of rows idx over dt [s]: x ← f(x), P ← F P Fᵀ + Q with F = ∂f/∂x and
    Q of the prior heading (σ_a² = accel_var, σ_ω̇² = yaw_var)."""
    f = np.eye(5)
    q = np.zeros((5, 5))
    fp = np.empty((5, 5))
    g = np.empty(3)
    for i in range(idx.size):
        k = idx[i]
        s = x[k]
        pk = p[k]
        _jacobian(s, dt, f)
        _process_noise(s[3], dt, accel_var, yaw_var, g, q)
        _transition(s, dt, s)
        sandwich(f, pk, fp, pk)  # P ← (F P) Fᵀ + Q
        for a in range(5):
            for b in range(5):
                pk[a, b] += q[a, b]


@kernel
def ctrv_fx_rows(s, dt, out):
    """out[i] ← f(s[i]) over dt[i] (``filters.ctrv_fx``)."""
    for i in range(s.shape[0]):
        _transition(s[i], dt[i], out[i])


@kernel
def ctrv_jacobian_rows(s, dt, out):
    """out[i] ← ∂f/∂s at s[i] over dt[i] (``filters.ctrv_jacobian``)."""
    for i in range(s.shape[0]):
        f = out[i]
        for a in range(5):
            for b in range(5):
                f[a, b] = 1.0 if a == b else 0.0
        _jacobian(s[i], dt[i], f)


@kernel
def ctrv_noise_rows(psi, dt, accel_var, yaw_var, out):
    """out[i] ← Q of heading psi[i] over dt[i] (``filters.ctrv_process_noise``)."""
    g = np.empty(3)
    for i in range(psi.shape[0]):
        q = out[i]
        for a in range(5):
            for b in range(5):
                q[a, b] = 0.0
        _process_noise(psi[i], dt[i], accel_var, yaw_var, g, q)


@kernel
def kalman_update(x, p, idx, z, r, per_row, gate, accept):
    """Kalman update of rows idx with z[i] = s[:4] and diagonal R (``r[i]`` if per_row
    else ``r[0]``), as four scalar updates in sequence (``cores._Batched.update``); a row
    whose Mahalanobis² Σ νⱼ²/sⱼ exceeds gate keeps its prior (``accept[i]`` False)."""
    n = x.shape[1]
    xs = np.empty(n)
    ps = np.empty((n, n))
    kv = np.empty(n)
    for i in range(idx.size):
        row = idx[i]
        ri = i if per_row else 0
        for a in range(n):
            xs[a] = x[row, a]
            for b in range(n):
                ps[a, b] = p[row, a, b]
        d2 = 0.0
        for j in range(4):
            nu = z[i, j] - xs[j]
            if j == 3:
                nu = _wrap(nu)
            s = ps[j, j] + r[ri, j, j]
            for a in range(n):
                kv[a] = ps[a, j] / s
            for a in range(n):
                xs[a] = xs[a] + kv[a] * nu
            for a in range(n):
                for b in range(n):
                    ps[a, b] = ps[a, b] - (kv[a] * kv[b]) * s
            d2 += nu * nu / s
        xs[3] = _wrap(xs[3])
        accept[i] = d2 <= gate
        if accept[i]:
            for a in range(n):
                x[row, a] = xs[a]
                for b in range(n):
                    p[row, a, b] = ps[a, b]


@kernel
def ctrv_report(x, p, idx, pos, vel, cov, acc):
    """``CtrvModel.report`` and ``CtrvModel.acceleration`` of rows idx: position,
    velocity (v cos ψ, v sin ψ), J P Jᵀ of (x, y, vx, vy) and the turn ω v ⊥ heading."""
    jac = np.zeros((4, 5))
    jac[0, 0] = jac[1, 1] = 1.0
    jp = np.empty((4, 5))
    for i in range(idx.size):
        s = x[idx[i]]
        pk = p[idx[i]]
        c, sn, v = math.cos(s[3]), math.sin(s[3]), s[2]
        jac[2, 2], jac[2, 3] = c, -v * sn
        jac[3, 2], jac[3, 3] = sn, v * c
        pos[i, 0], pos[i, 1] = s[0], s[1]
        vel[i, 0], vel[i, 1] = v * c, v * sn
        sandwich(jac, pk, jp, cov[i])
        turn = s[4] * s[2]
        acc[i, 0], acc[i, 1] = -turn * sn, turn * c


@kernel
def sane_rows(x, p, out):
    """``out[k]``: x[k] and P[k] finite and every variance P[k]ᵢᵢ > 0."""
    n = x.shape[1]
    for k in range(x.shape[0]):
        ok = True
        for a in range(n):
            if not (math.isfinite(x[k, a]) and p[k, a, a] > 0.0):
                ok = False
            for b in range(n):
                if not math.isfinite(p[k, a, b]):
                    ok = False
        out[k] = ok


@kernel
def ekf_bank_step(
    x, p, live, last, gated_run, epoch, pred, pred_ok, dt, accel_var, yaw_var, z, status,
    t, r_diag, slow, slow_var, init_var, gate, max_gated, timeout, ok_code, dropped_code,
    stats,
):  # fmt: skip
    """``TrackerBank.update`` of the batched CTRV EKF after the positive-definiteness
    verdicts, in one call (the bank's Python steps, in their order, over these kernels):
    predict rows ``pred`` over dt (those not ``pred_ok`` are dropped: a reset); start a
    track from each usable measurement (status ``ok_code``, finite) of a pair not tracked,
    update the tracked ones (gated rows keep their prior; ``max_gated`` in a row restart
    the track); drop broken or stale tracks.  ``stats`` += (nan_skipped, gated, resets,
    dropouts, timeouts).  Returns the live rows and their report (position, velocity,
    covariance, acceleration)."""
    n = x.shape[0]
    if pred.size:
        ctrv_ekf_predict(x, p, pred, dt, accel_var, yaw_var)
        for i in range(pred.size):
            if not pred_ok[i]:
                live[pred[i]] = False
                stats[2] += 1
    # usable measurements, and R of each (a slow car's heading is uninformative)
    good = np.empty(n, dtype=np.int64)
    m = 0
    sensed = 0
    for k in range(n):
        if status[k] == dropped_code:
            stats[3] += 1
        if status[k] == ok_code:
            sensed += 1
            finite = True
            for j in range(4):
                if not math.isfinite(z[k, j]):
                    finite = False
            if finite:
                good[m] = k
                m += 1
    stats[0] += sensed - m
    r = np.zeros((m, 4, 4))
    n_old = 0
    for i in range(m):
        k = good[i]
        for j in range(4):
            r[i, j, j] = r_diag[j]
        if abs(z[k, 2]) < slow:
            r[i, 3, 3] = slow_var  # π² (computed by Python: its ** is libm's pow)
        n_old += live[k]
    old = np.empty(n_old, dtype=np.int64)
    z_old = np.empty((n_old, 4))
    r_old = np.empty((n_old, 4, 4))
    o = 0
    for i in range(m):
        k = good[i]
        if live[k]:
            old[o] = k
            z_old[o] = z[k]
            r_old[o] = r[i]
            o += 1
        else:
            _start(x, p, live, last, gated_run, epoch, k, z[k], r[i], init_var, t)
    accept = np.empty(n_old, dtype=np.bool_)
    kalman_update(x, p, old, z_old, r_old, True, gate, accept)
    for i in range(n_old):
        k = old[i]
        if accept[i]:
            last[k], gated_run[k] = t, 0
        else:
            gated_run[k] += 1
            stats[1] += 1
            if gated_run[k] >= max_gated:
                _start(x, p, live, last, gated_run, epoch, k, z_old[i], r_old[i], init_var, t)
                stats[2] += 1
    sane = np.empty(n, dtype=np.bool_)
    sane_rows(x, p, sane)
    limit = t - timeout
    n_live = 0
    for k in range(n):
        if live[k]:
            if not sane[k]:
                live[k] = False
                stats[2] += 1
            elif last[k] < limit:
                live[k] = False
                stats[4] += 1
        n_live += live[k]
    idx = np.empty(n_live, dtype=np.int64)
    i = 0
    for k in range(n):
        if live[k]:
            idx[i] = k
            i += 1
    pos, vel, acc = np.empty((n_live, 2)), np.empty((n_live, 2)), np.empty((n_live, 2))
    cov = np.empty((n_live, 4, 4))
    ctrv_report(x, p, idx, pos, vel, cov, acc)
    return idx, pos, vel, cov, acc


@kernel
def _start(x, p, live, last, gated_run, epoch, k, z, r, init_var, t):
    """``CtrvModel.initial`` into row k and ``TrackerBank._start``'s bookkeeping."""
    for a in range(4):
        x[k, a] = z[a]
    x[k, 4] = 0.0
    for a in range(5):
        for b in range(5):
            p[k, a, b] = 0.0
    for a in range(4):
        for b in range(4):
            p[k, a, b] = r[a, b]
    p[k, 4, 4] = init_var
    live[k], last[k], gated_run[k] = True, t, 0
    epoch[k] += 1
