"""The CTRV model's formulas, once: plain functions of one state row (Python floats or a
numpy row), which the kernels of :mod:`bullet_cbf.perception.kernels` compile and the
array functions of :mod:`bullet_cbf.perception.filters` (``ctrv_fx``, ``ctrv_jacobian``,
``ctrv_process_noise``, ``CtrvModel.report``) run through them, so the extended filter's
tick, the unscented filter's sigma points, the filterpy reference backend and the RTS
smoother share one definition (as :mod:`bullet_cbf.world.geometry` is the world's).

State s = [x, y, v, ψ, ω] [m, m, m/s, rad, rad/s]; a step over dt [s] moves along the
chord of the arc, written with sinc so that ω = 0 is exact.  sin and cos are libm's.
``tests/ctrv_reference.py`` holds the vector-algebra reference they are checked against.
"""

from __future__ import annotations

import math

_INV_PI = 1.0 / math.pi


def sinc_of(half):
    """``np.sinc(half / π)`` as numpy computes it: sin(y)/y of y = π (half/π), 1 at 0."""
    y = math.pi * (half * _INV_PI)
    if y == 0.0:
        return 1.0  # numpy: sin(eps)/eps, exactly 1
    return math.sin(y) / y


def chord(v, psi, w, dt):
    """(ω dt/2, the heading at mid-step ψ + ω dt/2 (the chord's direction), sinc(ω dt/2),
    the chord's length v dt sinc(ω dt/2) = 2 (v/ω) sin(ω dt/2))."""
    half = w * (0.5 * dt)
    sinc = sinc_of(half)
    return half, psi + half, sinc, (v * dt) * sinc


def transition(s, dt, out):
    """out ← f(s) over dt [s] (``out`` may be ``s``: it is read first)."""
    half, mid, _, step = chord(s[2], s[3], s[4], dt)
    x, y, v, w = s[0], s[1], s[2], s[4]
    out[0] = x + step * math.cos(mid)
    out[1] = y + step * math.sin(mid)
    out[2] = v
    out[3] = mid + half
    out[4] = w


def jacobian(s, dt, f):
    """The entries of F = ∂f/∂s at s over dt into f (5, 5), which holds the identity
    elsewhere."""
    v, hd = s[2], 0.5 * dt
    half, mid, sinc, step = chord(v, s[3], s[4], dt)
    c, sn = math.cos(mid), math.sin(mid)
    if abs(half) < 1e-3:  # d sinc/dh = (cos h − sinc h)/h cancels: use the series
        dsinc = half * (half * half / 30.0 - 1.0 / 3.0)
    else:
        dsinc = (math.cos(half) - sinc) / half
    f[0, 2], f[1, 2] = dt * sinc * c, dt * sinc * sn
    f[0, 3], f[1, 3] = -step * sn, step * c
    dchord = v * dt * hd * dsinc  # ∂chord/∂ω; the chord also turns by hd per unit ω
    f[0, 4] = dchord * c + hd * f[0, 3]
    f[1, 4] = dchord * sn + hd * f[1, 3]
    f[3, 4] = dt


def process_noise(psi, dt, accel_var, yaw_var, g, q):
    """Q = G diag(σ_a², σ_ω̇²) Gᵀ for piecewise-constant accelerations over dt into q
    (5, 5), which holds zeros elsewhere; g (3,) is workspace.

    G = [[½dt² cos ψ, ½dt² sin ψ, dt, 0, 0], [0, 0, 0, ½dt², dt]]ᵀ: the longitudinal
    acceleration (variance accel_var) drives x, y along the heading ψ of the prior and
    v; the yaw one (yaw_var) ψ and ω."""
    h = 0.5 * dt * dt
    g[0], g[1], g[2] = h * math.cos(psi), h * math.sin(psi), dt
    for a in range(3):
        for b in range(3):
            q[a, b] = accel_var * (g[a] * g[b])
    q[3, 3], q[4, 4] = yaw_var * h * h, yaw_var * dt * dt
    q[3, 4] = q[4, 3] = yaw_var * h * dt
