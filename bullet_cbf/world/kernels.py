"""numba kernel of the per-tick world bookkeeping: where each car is on its route
(:meth:`~bullet_cbf.world.geometry.Path.locate`, :meth:`~bullet_cbf.world.geometry.Path.sample`,
:meth:`~bullet_cbf.world.lowlevel.LowLevel.speed_limit` in one call, 7 µs instead of 22).

It is the Python methods it names, statement by statement, on the same floats
(``fastmath`` off, see :mod:`bullet_cbf.jit`); ``_pymax`` and ``_pymin`` are Python's
``max`` and ``min`` of two numbers (the first argument wins a tie, a NaN second
argument is ignored).  ``tests/world/test_world_kernels.py`` holds it equal to the
methods, bit for bit.  The Python methods stay the reference and serve where no
simulation runs (building a track, checking a scenario): ``import bullet_cbf.sim``
loads no numba; a :class:`~bullet_cbf.sim.Simulation` imports this module when it is
made (:func:`_warm` compiles or loads the kernels outside every time budget).
"""

from __future__ import annotations

import numpy as np

from bullet_cbf.jit import kernel


@kernel
def _pymax(a, b):
    return b if b > a else a


@kernel
def _pymin(a, b):
    return b if b < a else a


@kernel
def follow(xs, ys, zs, hs, ks, gs, ss, ds, length, profile, x, y, s_hint, steps, out):
    """``Path.locate((x, y), s_hint)`` then ``Path.sample(s)`` and the speed limit at s:
    out ← (s, lateral, x, y, z, heading, curvature, grade, limit)."""
    n = xs.shape[0]
    i = min(max(int(s_hint / ds + 0.5), 0), n - 1)
    dx, dy = xs[i] - x, ys[i] - y
    best = dx * dx + dy * dy
    for step in (1, -1):
        k, moved = i, False
        while 0 <= k + step < n and abs(k + step - i) <= steps:
            dx, dy = xs[k + step] - x, ys[k + step] - y
            d = dx * dx + dy * dy
            if d >= best:
                break
            best, k, moved = d, k + step, True
        if moved:
            i = k
            break
    s_best, lat_best, d_best = ss[i], 0.0, np.inf
    for j0 in (i - 1, i):
        if j0 < 0 or j0 + 1 >= n:
            continue
        ax, ay = xs[j0], ys[j0]
        bx, by = xs[j0 + 1] - ax, ys[j0 + 1] - ay
        t = ((x - ax) * bx + (y - ay) * by) / _pymax(bx * bx + by * by, 1e-12)
        t = _pymin(_pymax(t, 0.0), 1.0)
        fx, fy = ax + t * bx, ay + t * by
        d = (x - fx) * (x - fx) + (y - fy) * (y - fy)
        if d < d_best:
            norm = np.sqrt(bx * bx + by * by)
            if norm == 0.0:
                norm = 1.0
            lat = ((y - fy) * bx - (x - fx) * by) / norm
            s_best, lat_best, d_best = (j0 + t) * ds, lat, d
    out[0], out[1] = s_best, lat_best
    # Path.sample(s_best): linear interpolation between the samples around s
    u = _pymin(_pymax(s_best, 0.0), length) / ds
    j = min(int(u), n - 2)
    f = u - j
    out[2] = xs[j] + f * (xs[j + 1] - xs[j])
    out[3] = ys[j] + f * (ys[j + 1] - ys[j])
    out[4] = zs[j] + f * (zs[j + 1] - zs[j])
    out[5] = hs[j] + f * (hs[j + 1] - hs[j])
    out[6], out[7] = ks[j], gs[j]
    # LowLevel.speed_limit(s_best)
    m = profile.shape[0]
    out[8] = profile[min(max(int(s_best / ds), 0), m - 1)]


def _warm() -> None:
    """Compile (or load) every kernel for the types the tick passes."""
    a = np.zeros(4)
    follow(a, a, a, a, a, a, a, 1.0, 3.0, a, 0.5, 0.0, 0.0, 6, np.empty(9))


_warm()
