"""numpy references of the CTRV model, written as vector algebra over stacked states,
independently of :mod:`bullet_cbf.perception.ctrv`'s per-row definitions (which the
kernels compile and :mod:`bullet_cbf.perception.filters` runs): the tests hold the two
equal (``perception/test_tracker_kernels.py``).  Imported by name (``pyproject.toml`` puts
``tests/`` on pytest's ``pythonpath``)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

_EYE5 = np.eye(5)


def ctrv_fx(s: NDArray, dt: float | NDArray) -> NDArray:
    """CTRV transition of s (..., 5) over dt (a scalar, or one per row of s (m, 5))."""
    half = s[..., 4] * (0.5 * dt)
    mid = s[..., 3] + half
    step = (s[..., 2] * dt) * np.sinc(half * (1.0 / np.pi))
    out = s.copy()
    out[..., 0] += step * np.cos(mid)
    out[..., 1] += step * np.sin(mid)
    out[..., 3] = mid + half
    return out


def ctrv_jacobian(s: NDArray, dt: float | NDArray) -> NDArray:
    """∂f/∂s of :func:`ctrv_fx` at s (m, 5), (m, 5, 5)."""
    v, hd = s[:, 2], 0.5 * dt
    half = s[:, 4] * hd
    mid = s[:, 3] + half
    c, sn = np.cos(mid), np.sin(mid)
    sinc = np.sinc(half * (1.0 / np.pi))
    small = np.abs(half) < 1e-3
    dsinc = np.where(small, half * (half * half / 30.0 - 1.0 / 3.0),
                     (np.cos(half) - sinc) / np.where(small, 1.0, half))  # fmt: skip
    step = v * dt * sinc
    f = np.broadcast_to(_EYE5, (len(s), 5, 5)).copy()
    f[:, 0, 2], f[:, 1, 2] = dt * sinc * c, dt * sinc * sn
    f[:, 0, 3], f[:, 1, 3] = -step * sn, step * c
    dchord = v * dt * hd * dsinc
    f[:, 0, 4] = dchord * c + hd * f[:, 0, 3]
    f[:, 1, 4] = dchord * sn + hd * f[:, 1, 3]
    f[:, 3, 4] = dt
    return f


def ctrv_process_noise(psi: NDArray, dt: float | NDArray, accel_var: float, yaw_var: float):
    """Q = G diag(σ_a², σ_ω̇²) Gᵀ of headings psi (m,), (m, 5, 5)."""
    h = 0.5 * dt * dt
    g = np.stack([h * np.cos(psi), h * np.sin(psi), dt * np.ones_like(psi)], axis=1)
    q = np.zeros((len(psi), 5, 5))
    q[:, :3, :3] = accel_var * (g[:, :, None] * g[:, None, :])
    q[:, 3, 3], q[:, 4, 4] = yaw_var * h * h, yaw_var * dt * dt
    q[:, 3, 4] = q[:, 4, 3] = yaw_var * h * dt
    return q


def ctrv_report(x: NDArray, p: NDArray) -> tuple[NDArray, ...]:
    """Position, velocity, J P Jᵀ of (x, y, vx, vy) and the turn acceleration ω v ⊥ ψ."""
    c, s, v = np.cos(x[:, 3]), np.sin(x[:, 3]), x[:, 2]
    jac = np.zeros((len(x), 4, 5))
    jac[:, 0, 0] = jac[:, 1, 1] = 1.0
    jac[:, 2, 2], jac[:, 2, 3] = c, -v * s
    jac[:, 3, 2], jac[:, 3, 3] = s, v * c
    turn = x[:, 4] * x[:, 2]
    acc = np.stack([-turn * s, turn * c], axis=1)
    return x[:, :2].copy(), np.stack([v * c, v * s], axis=1), jac @ p @ jac.transpose(0, 2, 1), acc
