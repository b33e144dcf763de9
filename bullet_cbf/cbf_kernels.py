"""numba kernels of :mod:`bullet_cbf.cbf` and :mod:`bullet_cbf.qp`: the CBF rows of many
cars at once, the "behind" mask, the feasible intervals of the 1-D QPs, the drivers'
closed forms (``CbfQp.act_batch``), the check of a solver's answer (``SpeedQp.solve``),
one car's command box (``command_bounds``), and the PET metric's sweep (``metrics``).

The formulas are :mod:`bullet_cbf.cbf`'s plain functions, compiled (one source): a pair's
row :func:`bullet_cbf.cbf.row`, h, ḣ and α·H (:func:`~bullet_cbf.cbf.pair_h`,
:func:`~bullet_cbf.cbf.pair_rate`, :func:`~bullet_cbf.cbf.class_k`) and the command box
:func:`~bullet_cbf.cbf.command_box`; this module adds the loops over cars and the QP's
interval.  The loops do, element by element, the arithmetic of the numpy code they
replaced, in the same order (:func:`bullet_cbf.qp.behind`,
:func:`bullet_cbf.qp.feasible_intervals`; the vector-algebra rows of
``tests/cbf_reference.py``); tests hold them to it.

:func:`warm` compiles every kernel for the argument types the tick passes (or loads them
from the disk cache, :mod:`bullet_cbf.jit`); :func:`bullet_cbf.sim.compiled.warm_kernels`
calls it when a Simulation is made.  Every call site passes writable C-contiguous arrays
(:func:`c_array`), so these are the only types; a test checks that a run compiles nothing
more.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from bullet_cbf import cbf
from bullet_cbf.jit import callable_from_kernels, kernel

callable_from_kernels(cbf.pair_h, cbf.pair_rate, cbf.class_k)
_row = kernel(cbf.row)
command_box = kernel(cbf.command_box)


@kernel
def _behind(pi0, pi1, t0, t1, pk0, pk1, cos_limit):
    d0 = pk0 - pi0
    d1 = pk1 - pi1
    dist = max(np.sqrt(d0 * d0 + d1 * d1), 1e-9)
    return (d0 * t0 + d1 * t1) / dist < cos_limit


@kernel
def car_rows(hocbf, p_i, t_i, u, kap, p, v, acc, alpha, rr, beta, gamma, gain):
    """The rows (a, c), (n,), of one car at p_i, t_i (2,) against neighbours (n, 2)."""
    a = np.empty(p.shape[0])
    c = np.empty(p.shape[0])
    for k in range(p.shape[0]):
        a[k], c[k], _ = _row(
            hocbf, p_i[0], p_i[1], t_i[0], t_i[1], u, kap, p[k, 0], p[k, 1], v[k, 0], v[k, 1],
            acc[k, 0], acc[k, 1], alpha, rr, beta, gamma, gain,
        )  # fmt: skip
    return a, c


@kernel
def target_rows(
    hocbf, p_j, t_j, speed_j, curv_j, col, pos, vel, acc, alpha, rr, cos_limit, beta, gamma, gain
):  # fmt: skip
    """The rows (a, c), (J, N), of the CBF-QPs that targets j at p_j, t_j (J, 2) with α_j
    (J, q) solve against nodes k at pos, vel, acc (N, 2) (the impact-aware lookahead);
    none (0, −inf) against itself (node col[j]) and against the nodes behind it."""
    n_j, n = p_j.shape[0], pos.shape[0]
    a = np.zeros((n_j, n))
    c = np.full((n_j, n), -np.inf)
    for j in range(n_j):
        pj0, pj1, t0, t1 = p_j[j, 0], p_j[j, 1], t_j[j, 0], t_j[j, 1]
        for k in range(n):
            if k == col[j] or _behind(pj0, pj1, t0, t1, pos[k, 0], pos[k, 1], cos_limit):
                continue
            a[j, k], c[j, k], _ = _row(
                hocbf, pj0, pj1, t0, t1, speed_j[j], curv_j[j], pos[k, 0], pos[k, 1],
                vel[k, 0], vel[k, 1], acc[k, 0], acc[k, 1], alpha[j], rr, beta, gamma, gain,
            )  # fmt: skip
    return a, c


@kernel
def target_states(pos, vel, acc, col, alphas, rr, min_speed):
    """What both lookaheads (this module's and :func:`bullet_cbf.backup_kernels.lookahead`)
    know of targets at nodes col (J,) at t_f: m_j = min(ḣ + ᾱ_j·H, 0) of the ego's row
    [1/s], and the target's position, heading, speed, curvature κ = (v × a)/|v|³ from its
    estimated acceleration, and whether it is fast enough to have a heading."""
    n_j = col.shape[0]
    m = np.empty(n_j)
    known = np.empty(n_j, dtype=np.bool_)  # fast enough to have a heading
    p_j = np.empty((n_j, 2))
    t_j = np.empty((n_j, 2))
    speed = np.empty(n_j)
    curv = np.empty(n_j)
    for j in range(n_j):
        k = col[j]
        d0, d1 = pos[0, 0] - pos[k, 0], pos[0, 1] - pos[k, 1]
        h = cbf.pair_h(d0, d1, rr)
        f = cbf.pair_rate(d0, d1, vel[0, 0] - vel[k, 0], vel[0, 1] - vel[k, 1], rr)
        f = f + cbf.class_k(h, alphas[j])[0]
        m[j] = min(f, 0.0)
        # the target's own CBF-QP in its decision s_j along its heading, its turn from its
        # estimated acceleration, κ = (v × a)/|v|³
        p_j[j, 0], p_j[j, 1] = pos[k, 0], pos[k, 1]
        speed[j] = np.hypot(vel[k, 0], vel[k, 1])
        known[j] = speed[j] >= max(min_speed, 1e-9)
        norm = speed[j] if known[j] else 1.0
        t_j[j, 0], t_j[j, 1] = vel[k, 0] / norm, vel[k, 1] / norm
        cross = vel[k, 0] * acc[k, 1] - vel[k, 1] * acc[k, 0]
        cube = max(speed[j], 1e-9)
        curv[j] = cross / (cube * cube * cube) if known[j] else 0.0
    return m, p_j, t_j, speed, curv, known


@kernel
def _target_problems(
    hocbf, pos, vel, acc, col, alphas, rr, min_speed, cos_limit, beta, gamma, gain
):  # fmt: skip
    """Both lookaheads' start: :func:`target_states` of targets at nodes col (J,) and the
    rows (a, c), (J, N), of their predicted problems (:func:`target_rows`)."""
    m, p_j, t_j, speed, curv, known = target_states(pos, vel, acc, col, alphas, rr, min_speed)
    a, c = target_rows(
        hocbf, p_j, t_j, speed, curv, col, pos, vel, acc, alphas, rr, cos_limit, beta, gamma, gain
    )
    return m, p_j, t_j, speed, known, a, c


@kernel
def lookahead(
    hocbf, pos, vel, acc, col, alphas, rr, min_speed, s_max, cos_limit, beta, gamma, gain,
    down, up,
):  # fmt: skip
    """The impact-aware lookahead (``ImpactAware.lookahead``) of targets at nodes col (J,):
    nodes at t_f, pos, vel, acc (N, 2), the ego first; ᾱ_j (J, q).  Returns m_j [1/s], the
    target's QP predicted infeasible, and the ego's deficit d_j [1/s], (J,) each."""
    m, _, _, speed, known, a, c = _target_problems(
        hocbf, pos, vel, acc, col, alphas, rr, min_speed, cos_limit, beta, gamma, gain
    )
    n_j = col.shape[0]
    infeasible = np.zeros(n_j, dtype=np.bool_)
    deficit = np.zeros(n_j)
    for j in range(n_j):
        lbx, ubx = command_box(hocbf, speed[j], 0.0, s_max, down, up)
        infeasible[j], deficit[j] = _verdict(a[j], c[j], lbx, ubx, ubx, ubx, known[j])
    return m, infeasible, deficit


@kernel
def _verdict(a, c, lbx, ubx, top, top_rest, known):
    """A target's predicted problem (rows a s ≥ c, the ego's first) in [lbx, top]: whether
    it is empty (for a target fast enough to have a heading), and the ego's deficit [1/s].
    Without the ego's row (in [lbx, top_rest]), if the rest is feasible the ego alone can
    restore feasibility, and the deficit is its row's shortfall at the target's best
    remaining speed (clipped onto [lbx, ubx])."""
    lo, hi = interval(a, c, lbx, top, 1e-12)
    empty = known and lo > hi
    lo_r, hi_r = interval(a[1:], c[1:], lbx, top_rest, 1e-12)
    best = min(max(hi_r if a[0] > 0.0 else lo_r, lbx), ubx)
    if empty and lo_r <= hi_r:
        return empty, max(c[0] - a[0] * best, 0.0)
    return empty, 0.0


@kernel
def tick_rows(
    hocbf, responsible, cars, live, pos, vel, acc, position, tangent, speed, curvature, radius,
    alpha, cos_limit, beta, gamma, gain,
):  # fmt: skip
    """:func:`bullet_cbf.qp.tick_rows` in one pass: (rows, a, c), (G, n); a pair with no
    row (itself, untracked, behind) is False, 0, −inf."""
    g_n, n = cars.shape[0], live.shape[1]
    keep = np.zeros((g_n, n), dtype=np.bool_)
    a = np.zeros((g_n, n))
    c = np.full((g_n, n), -np.inf)
    for g in range(g_n):
        i = cars[g]
        pi0, pi1 = position[i, 0], position[i, 1]
        t0, t1 = tangent[i, 0], tangent[i, 1]
        rr = radius[i] * radius[i]
        for k in range(n):
            if not live[i, k]:
                continue
            pk0, pk1 = pos[i, k, 0], pos[i, k, 1]
            if responsible and _behind(pi0, pi1, t0, t1, pk0, pk1, cos_limit):
                continue
            keep[g, k] = True
            a[g, k], c[g, k], _ = _row(
                hocbf, pi0, pi1, t0, t1, speed[i], curvature[i], pk0, pk1,
                vel[i, k, 0], vel[i, k, 1], acc[i, k, 0], acc[i, k, 1], alpha[g], rr,
                beta, gamma, gain,
            )  # fmt: skip
    return keep, a, c


@kernel
def closed_forms(hocbf, keep, a, c, speed, lo, hi, nominal, tol, down, up):
    """The drivers' QPs of one tick (``CbfQp.act_batch``): per car g its command box
    (:func:`bullet_cbf.cbf.command_box`), feasible interval, the nominal speed clipped
    onto it, whether it is non-empty, and its binding rows."""
    g_n, n = a.shape
    lbx, ubx, low, high, x = (
        np.empty(g_n),
        np.empty(g_n),
        np.empty(g_n),
        np.empty(g_n),
        np.empty(g_n),
    )
    ok = np.empty(g_n, dtype=np.bool_)
    active = np.zeros((g_n, n), dtype=np.bool_)
    for g in range(g_n):
        lbx[g], ubx[g] = command_box(hocbf, speed[g], lo, hi, down, up)
        low[g], high[g] = interval(a[g], c[g], lbx[g], ubx[g], 1e-12)
        x[g] = _np_min(_np_max(nominal[g], low[g]), high[g])
        ok[g] = low[g] <= high[g]
        for k in range(n):
            active[g, k] = keep[g, k] and a[g, k] * x[g] - c[g, k] <= tol * (1.0 + abs(c[g, k]))
    return lbx, ubx, low, high, x, ok, active


@kernel
def _np_max(a, b):  # np.maximum as numpy does it here (x86): a NaN wins, a ±0 tie gives b
    return a if a > b or a != a else b


@kernel
def _np_min(a, b):  # np.minimum: a NaN wins
    return a if a < b or a != a else b


@kernel
def qp_verdict(ok, a, c, x, lbx, ubx, tol, margin):
    """``SpeedQp.solve``'s check of the solver's x: feasible when the solver says so
    (``ok``), x is finite and no bound or row is violated by more than tol (rows relative
    to 1 + |c_k|); then x is clipped onto [lbx, ubx].  Returns (x, feasible) and writes
    margin ← a x − c (NaN for a non-finite x).  Python's max over the bounds, numpy's
    over the rows (a NaN row drops every row's violation), as ``tests/test_cbf_kernels.py``'s
    numpy reference."""
    viol = lbx - x
    if x - ubx > viol:
        viol = x - ubx
    if 0.0 > viol:
        viol = 0.0
    n = a.shape[0]
    if n:
        rows = -np.inf
        for k in range(n):
            r = (c[k] - a[k] * x) / (1.0 + abs(c[k]))
            if r > rows or r != r:
                rows = r if rows == rows else rows
        if rows > viol:
            viol = rows
    feasible = ok and np.isfinite(x) and viol <= tol
    if feasible:
        x = lbx if lbx > x else x
        x = ubx if ubx < x else x
    for k in range(n):
        margin[k] = a[k] * x - c[k] if np.isfinite(x) else np.nan
    return x, feasible


def feasible_intervals(a, c, lbx, ubx, zero: float):
    """:func:`intervals` of rows along the last axis of a and c, problems along the
    leading ones (lbx and ubx broadcast to them)."""
    a, c = np.asarray(a, dtype=float), np.asarray(c, dtype=float)
    if a.ndim == 1:
        return interval(c_array(a), c_array(c), float(lbx), float(ubx), zero)
    lead = a.shape[:-1]
    flat = (math.prod(lead), a.shape[-1])  # not -1: n may be 0
    lbx, ubx = (_boxes(b, lead, flat[0]) for b in (lbx, ubx))
    a, c = c_array(a).reshape(flat), c_array(c).reshape(flat)
    lo, hi = intervals(a, c, lbx, ubx, zero)
    return lo.reshape(lead), hi.reshape(lead)


def _boxes(b, lead: tuple[int, ...], size: int) -> np.ndarray:
    if np.ndim(b) == 0:
        return np.full(size, b, dtype=float)
    b = np.asarray(b, dtype=float)
    if b.shape != lead:
        b = np.broadcast_to(b, lead)
    return c_array(b).reshape(size)


@kernel
def interval(a, c, lbx, ubx, zero):
    """{s ∈ [lbx, ubx] : a_k s ≥ c_k ∀k} of one problem, (lo, hi); lo > hi ⇒ empty."""
    low, high, empty = -np.inf, np.inf, False
    for k in range(a.shape[0]):
        ak, ck = a[k], c[k]
        if abs(ak) <= zero:
            empty = empty or ck > 0.0
            continue
        r = ck / ak
        if ak > zero and (r > low or r != r):  # np.max: a nan wins
            low = r if low == low else low
        elif ak < -zero and (r < high or r != r):
            high = r if high == high else high
    if empty:
        return np.inf, -np.inf
    return (low if (low > lbx or low != low) else lbx), (
        high if (high < ubx or high != high) else ubx
    )


@kernel
def intervals(a, c, lbx, ubx, zero):
    """:func:`interval` of each problem g of (G, n) rows, in its box [lbx[g], ubx[g]]."""
    lo = np.empty(a.shape[0])
    hi = np.empty(a.shape[0])
    for g in range(a.shape[0]):
        lo[g], hi[g] = interval(a[g], c[g], lbx[g], ubx[g], zero)
    return lo, hi


@kernel
def pet_sweep(cells, tick0, rows, last, count, best):
    """Post-encroachment gaps of the ticks ``tick0 …`` [ticks] (:mod:`bullet_cbf.metrics`).

    ``cells`` (ticks, cars, points, 2) int64: the grid cells of each car's footprint
    samples per tick; ``rows``: a numba Dict, cell key → row of ``last`` (ticks, cars):
    the last tick each car covered that cell (−1: never); ``count`` its rows in use;
    ``best`` (cars, cars): the smallest gap between two cars' coverings of one cell so
    far.  The smallest |t_a − t_b| over two sets of ticks is that of two ticks adjacent
    in time, so comparing each covering with the others' last ones finds it in one
    pass.  Returns (last, count): ``last`` grows (doubled) when full.
    """
    n_t, n_c, n_p = cells.shape[0], cells.shape[1], cells.shape[2]
    for k in range(n_t):
        t = tick0 + k
        for c in range(n_c):
            prev = -1
            for q in range(n_p):
                key = (cells[k, c, q, 0] << 32) + cells[k, c, q, 1]
                if q > 0 and key == prev:  # the last sample's cell: done
                    continue
                prev = key
                if key not in rows:
                    if count == last.shape[0]:
                        grown = np.full((2 * count, n_c), -1, dtype=np.int64)
                        grown[:count] = last
                        last = grown
                    r = count
                    rows[key] = r
                    count += 1
                else:
                    r = rows[key]
                    if last[r, c] == t:  # this car's sample in a cell done this tick
                        continue
                for o in range(n_c):
                    if o != c and last[r, o] >= 0:
                        gap = t - last[r, o]
                        a, b = (c, o) if c < o else (o, c)
                        if gap < best[a, b]:
                            best[a, b] = gap
                last[r, c] = t
    return last, count


def c_array(x, dtype=float) -> np.ndarray:
    """x as a writable C-contiguous array: the one layout the kernels are compiled for
    (x itself when it is one; np.require costs 10 µs a call)."""
    if type(x) is np.ndarray and x.dtype == dtype:
        flags = x.flags
        if flags.c_contiguous and flags.writeable:
            return x
    return np.array(x, dtype=dtype, order="C")


def warm() -> None:
    """Compile (or load) every kernel for the types of the tick (see the module doc)."""
    f2, f3 = np.zeros((1, 2)), np.zeros((1, 1, 2))
    w, one, idx = np.ones((1, 2)), np.ones(1), np.zeros(1, dtype=np.int64)
    consts = (5.0, 0.1, 2.0)
    live = np.ones((1, 1), dtype=np.bool_)
    tick_rows(True, True, idx, live, f3, f3, f3, f2, f2, one, one, one, w, -0.3, *consts)
    car_rows(True, f2[0], f2[0], 1.0, 0.0, f2, f2, f2, w[0], 1.0, *consts)
    target_rows(True, f2, f2, one, one, idx, f2, f2, f2, w, 1.0, -0.3, *consts)
    lookahead(True, f2, f2, f2, idx, w, 1.0, 0.5, 20.0, -0.3, *consts, 3.5, 1.5)
    target_states(f2, f2, f2, idx, w, 1.0, 0.5)
    feasible_intervals(one, one, 0.0, 1.0, 1e-12)
    feasible_intervals(f2, f2, one, one, 1e-12)
    closed_forms(True, live, f2[:, :1], f2[:, :1], one, 0.0, 1.0, one, 1e-6, 1.0, 1.0)
    qp_verdict(True, one, one, 0.5, 0.0, 1.0, 1e-6, one.copy())
    command_box(True, 1.0, 0.0, 1.0, 0.5, 0.5)
    pet_sweep(np.zeros((1, 1, 1, 2), np.int64), 0, pet_rows(), np.full((1, 1), -1), 0, idx[None])


@kernel
def pet_rows():
    """An empty cell key → row map for :func:`pet_sweep` (here, cached: ``Dict.empty``
    called from Python compiles anew in every process, ~1 s)."""
    return numba.typed.Dict.empty(key_type=numba.types.int64, value_type=numba.types.int64)
