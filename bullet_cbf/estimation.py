"""Trackers: every observer's estimates of the other cars, built on filterpy.

Models (``NoiseParams.filter``):

* ``"ekf"`` (default) and ``"ukf"`` — constant turn rate and velocity (CTRV), state
  s = [x, y, v, ψ, ω] [m, m, m/s, rad, rad/s], measurement z = [x, y, v, ψ] = s[:4].
  A car on a 25 m ring turns at up to 0.5 rad/s; CTRV carries ω, so the turn is
  predicted instead of being absorbed as 5–6 m/s² of unexplained acceleration.
  Process noise: white longitudinal acceleration (``accel_std``) and white yaw
  acceleration (``yaw_accel_std``), mapped with the heading of the prior.  The
  extended filter linearises f over one control tick (0.05 s), where CTRV is nearly
  linear: its errors equal the unscented filter's to 3 digits at ~half the cost.  The
  unscented one uses Merwe points α = 1, β = 2, κ = 0 (no negative weight) and the
  circular mean atan2(Σ w sin ψ, Σ w cos ψ).  Every heading difference (innovation,
  residual) is wrapped to [−π, π].
* ``"kf"`` — constant velocity, s = [x, y, vx, vy]; z is converted to
  [x, y, v cos ψ, v sin ψ] with R mapped through the Jacobian.  Cheaper, lags in turns.

Measurement noise R = diag(max(σ, floor)²) with ``R_FLOOR_STD``: with zero sensor
noise the filter then follows the measurements (gain ≈ 1) while every matrix
it inverts stays positive definite.

Two backends compute the same numbers: ``"filterpy"`` (one filterpy filter object
per pair — the reference) and ``"batched"`` (the same equations on stacked arrays over
all pairs — the default; its cost is numpy's per-call overhead, so it keeps calls few).

Alignment for learning: a causal filter's velocity at tick t describes the
interval before t, while a control decided at t acts after t.  ``smooth`` (RTS)
gives positions whose forward differences ``SmoothedTrack.forward_velocity`` are
aligned with the control applied at each tick.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import (
    ExtendedKalmanFilter,
    KalmanFilter,
    MerweScaledSigmaPoints,
    UnscentedKalmanFilter,
)
from filterpy.kalman.kalman_filter import rts_smoother as linear_rts_smoother
from numpy.typing import NDArray
from scipy.stats import chi2

from bullet_cbf.observation import Estimate
from bullet_cbf.sensing import DROPPED, OK, Measurements, NoiseParams, wrap_angle

Backend = Literal["batched", "filterpy"]

GATE = float(chi2.ppf(0.999, 4))
"""Mahalanobis² gate on the 4-D innovation (χ² 99.9 %) [-]."""
R_FLOOR_STD = np.array([0.01, 0.01, 0.01, 1e-3])
"""Floor on the measurement std of [x, y, v, ψ] [m, m, m/s, rad]."""
INIT_YAW_RATE_STD = 0.5
"""Prior std of ω of a new CTRV track [rad/s] (the ring's largest yaw rate)."""
SLOW_SPEED = 0.5
"""Below max(SLOW_SPEED, 3 σ_v) [m/s] of measured speed the measured heading — the
course atan2(vy, vx), random for a car at rest — gets std π: it cannot gate or steer."""
_UKF_POINTS = dict(n=5, alpha=1.0, beta=2.0, kappa=0.0)
_EYE5 = np.eye(5)


# --- CTRV model, shared by both backends (works on (..., 5) arrays) ---------------


def ctrv_fx(s: NDArray, dt: float | NDArray) -> NDArray:
    """CTRV transition over dt [s] (a scalar, or one per row of s (m, 5)): the chord of
    the arc, written with sinc so that ω = 0 is exact."""
    half = s[..., 4] * (0.5 * dt)
    mid = s[..., 3] + half  # heading at mid-step: the direction of the chord
    step = (s[..., 2] * dt) * np.sinc(half * (1.0 / np.pi))  # chord 2 (v/ω) sin(ω dt/2)
    out = s.copy()
    out[..., 0] += step * np.cos(mid)
    out[..., 1] += step * np.sin(mid)
    out[..., 3] = mid + half
    return out


def ctrv_jacobian(s: NDArray, dt: float | NDArray) -> NDArray:
    """∂f/∂s of :func:`ctrv_fx` at states s (m, 5) over dt [s] (scalar or (m,)), (m, 5, 5)."""
    v, hd = s[:, 2], 0.5 * dt
    half = s[:, 4] * hd
    mid = s[:, 3] + half
    c, sn = np.cos(mid), np.sin(mid)
    sinc = np.sinc(half * (1.0 / np.pi))
    small = np.abs(half) < 1e-3  # d sinc/dh = (cos h − sinc h)/h cancels: use the series
    dsinc = np.where(small, half * (half * half / 30.0 - 1.0 / 3.0),
                     (np.cos(half) - sinc) / np.where(small, 1.0, half))  # fmt: skip
    step = v * dt * sinc  # chord length
    f = np.broadcast_to(_EYE5, (len(s), 5, 5)).copy()
    f[:, 0, 2], f[:, 1, 2] = dt * sinc * c, dt * sinc * sn
    f[:, 0, 3], f[:, 1, 3] = -step * sn, step * c
    dchord = v * dt * hd * dsinc  # ∂chord/∂ω; the chord also turns by hd per unit ω
    f[:, 0, 4] = dchord * c + hd * f[:, 0, 3]
    f[:, 1, 4] = dchord * sn + hd * f[:, 1, 3]
    f[:, 3, 4] = dt
    return f


def ctrv_process_noise(psi: NDArray, dt: float | NDArray, params: NoiseParams) -> NDArray:
    """Q = G diag(σ_a², σ_ω̇²) Gᵀ for piecewise-constant accelerations over dt, (m, 5, 5).

    G = [[½dt² cos ψ, ½dt² sin ψ, dt, 0, 0], [0, 0, 0, ½dt², dt]]ᵀ: the longitudinal
    acceleration drives x, y along the heading of the prior and v; the yaw one ψ and ω.
    """
    h = 0.5 * dt * dt
    g = np.stack([h * np.cos(psi), h * np.sin(psi), dt * np.ones_like(psi)], axis=1)
    q = np.zeros((len(psi), 5, 5))
    q[:, :3, :3] = params.accel_std**2 * (g[:, :, None] * g[:, None, :])
    w2 = params.yaw_accel_std**2
    q[:, 3, 3], q[:, 4, 4] = w2 * h * h, w2 * dt * dt
    q[:, 3, 4] = q[:, 4, 3] = w2 * h * dt
    return q


def mean_angles(sigmas: NDArray, w: NDArray) -> NDArray:
    """Weighted mean of sigma points (..., k, d); component 3 (heading) circularly."""
    m = w @ sigmas
    m[..., 3] = np.arctan2(np.sin(sigmas[..., 3]) @ w, np.cos(sigmas[..., 3]) @ w)
    return m


def residual(a: NDArray, b: NDArray) -> NDArray:
    """a − b with the heading difference (component 3) wrapped to [−π, π]."""
    d = np.subtract(a, b)
    d[..., 3] = wrap_angle(d[..., 3])
    return d


def state_add(s: NDArray, ds: NDArray) -> NDArray:
    """s + ds with the heading wrapped."""
    out = np.add(s, ds)
    out[..., 3] = wrap_angle(out[..., 3])
    return out


def make_filterpy_ukf() -> UnscentedKalmanFilter:
    """A filterpy UKF on the CTRV model (Q and R are set per call)."""
    return UnscentedKalmanFilter(
        dim_x=5, dim_z=4, dt=0.05, hx=lambda s: s[:4], fx=ctrv_fx,
        points=MerweScaledSigmaPoints(**_UKF_POINTS), x_mean_fn=mean_angles,
        z_mean_fn=mean_angles, residual_x=residual, residual_z=residual, state_add=state_add,
    )  # fmt: skip


class _Ctrv:
    """Measurement preparation, initial state and reported (x, y, vx, vy) of CTRV."""

    dim = 5

    def __init__(self, params: NoiseParams) -> None:
        self.params = params
        self.r = np.diag(np.maximum(params.measurement_std, R_FLOOR_STD) ** 2)
        self.slow = max(SLOW_SPEED, 3.0 * params.speed_std)

    def prepare(self, z: NDArray) -> tuple[NDArray, NDArray]:
        """z in the filter's measurement space and R: z itself, one (4, 4) R unless a car
        is slow (then R per row, see SLOW_SPEED)."""
        slow = np.abs(z[:, 2]) < self.slow
        if not slow.any():
            return z, self.r
        r = np.broadcast_to(self.r, (len(z), 4, 4)).copy()
        r[slow, 3, 3] = np.pi**2
        return z, r

    def initial(self, z: NDArray, r: NDArray) -> tuple[NDArray, NDArray]:
        """A track from one measurement: ω = 0 ± INIT_YAW_RATE_STD, the rest from z, R."""
        x = np.concatenate([z, np.zeros((len(z), 1))], axis=1)
        p = np.zeros((len(z), 5, 5))
        p[:, :4, :4] = r
        p[:, 4, 4] = INIT_YAW_RATE_STD**2
        return x, p

    def report(self, x: NDArray, p: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """Position (m, 2), velocity (m, 2) and the linearised covariance J P Jᵀ (m, 4, 4)."""
        c, s, v = np.cos(x[:, 3]), np.sin(x[:, 3]), x[:, 2]
        jac = np.zeros((len(x), 4, 5))
        jac[:, 0, 0] = jac[:, 1, 1] = 1.0
        jac[:, 2, 2], jac[:, 2, 3] = c, -v * s
        jac[:, 3, 2], jac[:, 3, 3] = s, v * c
        vel = np.stack([v * c, v * s], axis=1)
        return x[:, :2].copy(), vel, jac @ p @ jac.transpose(0, 2, 1)


class _Cv:
    """The same for the constant-velocity model on [x, y, vx, vy]."""

    dim = 4

    def __init__(self, params: NoiseParams) -> None:
        self.params = params
        self.d = np.maximum(params.measurement_std, R_FLOOR_STD) ** 2
        self.slow = max(SLOW_SPEED, 3.0 * params.speed_std)
        # z → [x, y, v cos ψ, v sin ψ]; the Jacobian's lateral column vanishes at v = 0,
        # so a floor on the velocity block keeps R positive definite.
        self.floor = np.diag([0.0, 0.0, R_FLOOR_STD[2] ** 2, R_FLOOR_STD[2] ** 2])
        self._mats: dict[float, tuple[NDArray, NDArray]] = {}

    def prepare(self, z: NDArray) -> tuple[NDArray, NDArray]:
        v, c, s = z[:, 2], np.cos(z[:, 3]), np.sin(z[:, 3])
        jac = np.zeros((len(z), 4, 4))
        jac[:, 0, 0] = jac[:, 1, 1] = 1.0
        jac[:, 2, 2], jac[:, 2, 3], jac[:, 3, 2], jac[:, 3, 3] = c, -v * s, s, v * c
        zc = np.stack([z[:, 0], z[:, 1], v * c, v * s], axis=1)
        d = np.tile(self.d, (len(z), 1))
        d[np.abs(v) < self.slow, 3] = np.pi**2
        return zc, (jac * d[:, None, :]) @ jac.transpose(0, 2, 1) + self.floor

    def initial(self, z: NDArray, r: NDArray) -> tuple[NDArray, NDArray]:
        return z.copy(), r.copy()

    def report(self, x: NDArray, p: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        return x[:, :2].copy(), x[:, 2:].copy(), p.copy()

    def matrices(self, dt: float) -> tuple[NDArray, NDArray]:
        """F and Q over dt [s] (filterpy's discrete white-noise acceleration), cached."""
        if dt not in self._mats:
            f = np.eye(4)
            f[0, 2] = f[1, 3] = dt
            q = Q_discrete_white_noise(2, dt, self.params.accel_std**2, 2, order_by_dim=False)
            self._mats[dt] = f, q
        return self._mats[dt]


# --- backends: the same filter equations, stacked or one filterpy object per pair --


def _cholesky(m: NDArray) -> tuple[NDArray, NDArray]:
    """Lower Cholesky factors of a stack and which ones exist (finite, positive definite)."""
    if np.isfinite(m).all():
        try:
            return np.linalg.cholesky(m), np.ones(len(m), dtype=bool)
        except np.linalg.LinAlgError:
            pass  # rare: find the culprits one by one
    ok = np.isfinite(m).all(axis=(1, 2))
    chol = np.zeros_like(m)
    for k in np.flatnonzero(ok):
        try:
            chol[k] = np.linalg.cholesky(m[k])
        except np.linalg.LinAlgError:
            ok[k] = False
    return chol, ok


def _require_pd(p: NDArray) -> None:
    """Raise LinAlgError unless p is finite and positive definite (as ``_cholesky`` tests)."""
    if not np.isfinite(p).all():
        raise np.linalg.LinAlgError("covariance is not finite")
    np.linalg.cholesky(p)


def _rows(r: NDArray, sel: NDArray) -> NDArray:
    """Rows sel of a per-row R stack; a single (4, 4) R serves every row."""
    return r if r.ndim == 2 else r[sel]


def _store(core: _Batched, idx: NDArray, accept: NDArray, x: NDArray, p: NDArray) -> None:
    """Write the posteriors of the accepted rows (gated rows keep their prior)."""
    if not accept.all():
        idx, x, p = idx[accept], x[accept], p[accept]
    core.x[idx], core.p[idx] = x, p


class _Batched:
    """Stacked states x (n, dim) and covariances p (n, dim, dim) of all pairs."""

    def __init__(self, model: _Ctrv | _Cv, n: int) -> None:
        self.model = model
        self.x, self.p = np.zeros((n, model.dim)), np.zeros((n, model.dim, model.dim))

    def initialise(self, idx: NDArray, x: NDArray, p: NDArray) -> None:
        self.x[idx], self.p[idx] = x, p

    def update(self, idx: NDArray, z: NDArray, r: NDArray) -> NDArray:
        """Kalman update for z = s[:4] with diagonal R, (4, 4) or per row (m, 4, 4); returns
        the gate's verdict.

        R diagonal ⇒ the joint update equals four scalar updates in sequence (no matrix
        inverse), and Σ νⱼ²/sⱼ of the sequential innovations is exactly yᵀS⁻¹y.
        """
        x, p = self.x[idx], self.p[idx]
        d2 = np.zeros(len(x))
        for j in range(4):
            nu = z[:, j] - x[:, j]
            if j == 3:
                nu = wrap_angle(nu)
            s = p[:, j, j] + r[..., j, j]
            k = p[:, :, j] / s[:, None]
            x = x + k * nu[:, None]
            p = p - (k[:, :, None] * k[:, None, :]) * s[:, None, None]
            d2 += nu * nu / s
        x[:, 3] = wrap_angle(x[:, 3])
        accept = d2 <= GATE
        _store(self, idx, accept, x, p)
        return accept


class _BatchedEkf(_Batched):
    """filterpy's ExtendedKalmanFilter on stacked arrays: x ← f(x), P ← F P Fᵀ + Q."""

    def predict(self, idx: NDArray, dt: float) -> NDArray:
        x, p = self.x[idx], self.p[idx]
        _, ok = _cholesky(p)  # a non-positive-definite P ⇒ reset, as for the UKF
        f = ctrv_jacobian(x, dt)
        q = ctrv_process_noise(x[:, 3], dt, self.model.params)
        self.x[idx], self.p[idx] = ctrv_fx(x, dt), f @ p @ f.transpose(0, 2, 1) + q
        return ~ok


class _BatchedUkf(_Batched):
    """filterpy's UnscentedKalmanFilter on stacked arrays.

    Predict: sigma points x ± columns of chol((λ+n)P) (the rows of filterpy's upper
    factor), f, circular mean, + Q.  Update: h(s) = s[:4] is linear and the points are
    symmetric about x, so the unscented update is exactly the Kalman one (ẑ = h(x),
    S = P_zz + R, P_xz = P[:, :4]) to rounding, while the heading spread of the points
    stays below π/2; ``test_backends_agree`` checks it against filterpy.
    """

    def __init__(self, model: _Ctrv, n: int) -> None:
        super().__init__(model, n)
        pts = MerweScaledSigmaPoints(**_UKF_POINTS)
        self.wm, self.wc = pts.Wm, pts.Wc
        self.scale = pts.alpha**2 * (pts.n + pts.kappa)  # λ + n

    def predict(self, idx: NDArray, dt: float) -> NDArray:
        x = self.x[idx]
        chol, ok = _cholesky(self.scale * self.p[idx])
        xc = (x if ok.all() else np.where(ok[:, None], x, 0.0))[:, None, :]
        sig = np.empty((len(x), 11, 5))
        sig[:, :1] = xc
        np.add(xc, chol.transpose(0, 2, 1), out=sig[:, 1:6])
        np.subtract(xc, chol.transpose(0, 2, 1), out=sig[:, 6:])
        sf = ctrv_fx(sig, dt)
        xm = mean_angles(sf, self.wm)
        r = residual(sf, xm[:, None, :])
        q = ctrv_process_noise(x[:, 3], dt, self.model.params)
        self.x[idx], self.p[idx] = xm, (r.transpose(0, 2, 1) * self.wc) @ r + q
        return ~ok


class _BatchedKf(_Batched):
    """filterpy's KalmanFilter (H = I, Joseph-form update) on stacked arrays."""

    def predict(self, idx: NDArray, dt: float) -> NDArray:
        f, q = self.model.matrices(dt)
        _, ok = _cholesky(self.p[idx])
        self.x[idx] = self.x[idx] @ f.T
        self.p[idx] = f @ self.p[idx] @ f.T + q
        return ~ok

    def update(self, idx: NDArray, z: NDArray, r: NDArray) -> NDArray:
        x, p = self.x[idx], self.p[idx]
        y = z - x
        si = np.linalg.inv(p + r)
        k = p @ si
        accept = np.einsum("mi,mij,mj->m", y, si, y) <= GATE
        ikh = np.eye(4) - k
        p = ikh @ p @ ikh.transpose(0, 2, 1) + k @ r @ k.transpose(0, 2, 1)
        _store(self, idx, accept, x + (k @ y[..., None])[..., 0], p)
        return accept


class _Filterpy(_Batched):
    """The reference: one filterpy object per pair, mirrored into x and p after each step."""

    def __init__(self, model: _Ctrv | _Cv, n: int) -> None:
        super().__init__(model, n)
        self.filters = [self._make() for _ in range(n)]

    def initialise(self, idx: NDArray, x: NDArray, p: NDArray) -> None:
        super().initialise(idx, x, p)
        for k, xk, pk in zip(idx, x, p, strict=True):
            self.filters[k].x, self.filters[k].P = xk.copy(), pk.copy()

    def predict(self, idx: NDArray, dt: float) -> NDArray:
        failed = np.zeros(len(idx), dtype=bool)
        for i, k in enumerate(idx):
            f = self.filters[k]
            try:
                self._predict(f, dt)
            except (np.linalg.LinAlgError, ValueError):  # not positive definite / finite
                failed[i] = True
            self.x[k], self.p[k] = f.x, f.P
        return failed

    def update(self, idx: NDArray, z: NDArray, r: NDArray) -> NDArray:
        accept = np.zeros(len(idx), dtype=bool)
        for i, k in enumerate(idx):
            f = self.filters[k]
            self._update(f, z[i], np.array(r if r.ndim == 2 else r[i]))
            accept[i] = f.y @ f.SI @ f.y <= GATE
            if not accept[i]:  # undo: the gate needs filterpy's innovation first
                f.x, f.P = f.x_prior.copy(), f.P_prior.copy()
            self.x[k], self.p[k] = f.x, f.P
        return accept


class _FilterpyUkf(_Filterpy):
    _make = staticmethod(make_filterpy_ukf)

    def _predict(self, f: UnscentedKalmanFilter, dt: float) -> None:
        f.Q = ctrv_process_noise(f.x[None, 3], dt, self.model.params)[0]
        f.predict(dt=dt)  # scipy's Cholesky raises on a bad P

    def _update(self, f: UnscentedKalmanFilter, z: NDArray, r: NDArray) -> None:
        f.update(z, R=r)


class _CtrvEkf(ExtendedKalmanFilter):
    """filterpy's EKF with the CTRV transition (``predict_x`` is its documented hook)."""

    def __init__(self) -> None:
        super().__init__(dim_x=5, dim_z=4)
        self.x, self.dt = np.zeros(5), 0.05

    def predict_x(self, u: object = 0) -> None:
        self.x = ctrv_fx(self.x, self.dt)


class _FilterpyEkf(_Filterpy):
    _make = _CtrvEkf
    _H = np.eye(4, 5)

    def _predict(self, f: _CtrvEkf, dt: float) -> None:
        _require_pd(f.P)  # the batched backend's reset rule
        f.dt, f.F = dt, ctrv_jacobian(f.x[None], dt)[0]
        f.Q = ctrv_process_noise(f.x[None, 3], dt, self.model.params)[0]
        f.predict()

    def _update(self, f: _CtrvEkf, z: NDArray, r: NDArray) -> None:
        f.update(z, lambda s: self._H, lambda s: s[:4], R=r, residual=residual)
        f.x = state_add(f.x, 0.0)


class _FilterpyKf(_Filterpy):
    def _make(self) -> KalmanFilter:
        kf = KalmanFilter(dim_x=4, dim_z=4)
        kf.H = np.eye(4)
        return kf

    def _predict(self, f: KalmanFilter, dt: float) -> None:
        _require_pd(f.P)
        f_mat, q = self.model.matrices(dt)
        f.predict(F=f_mat, Q=q)

    def _update(self, f: KalmanFilter, z: NDArray, r: NDArray) -> None:
        f.update(z, R=r)


_CORES = {
    ("ekf", "batched"): _BatchedEkf,
    ("ekf", "filterpy"): _FilterpyEkf,
    ("ukf", "batched"): _BatchedUkf,
    ("ukf", "filterpy"): _FilterpyUkf,
    ("kf", "batched"): _BatchedKf,
    ("kf", "filterpy"): _FilterpyKf,
}


# --- the bank of trackers ------------------------------------------------------------


class TrackerBank:
    """One tracker per (observer, target) pair, stepped together once per control tick.

    ``update(t, m)`` takes :class:`~bullet_cbf.sensing.Measurements` whose ``z`` is
    (len(observers), len(targets), 4) and returns, for every observer, the
    :class:`~bullet_cbf.observation.Estimate` of each target it currently tracks.
    A track starts from the first usable measurement (velocity from the measured
    speed and heading), is predicted through missing ticks, skips measurements
    that are non-finite (``nan_skipped``) or outside the χ² 99.9 % gate
    (``gated``), is re-initialised after ``max_gated`` consecutive gated
    measurements or a non-finite / non-positive-definite covariance (``resets``),
    and is dropped after ``track_timeout`` s without an accepted measurement
    (``timeouts``).  ``dropouts`` counts measurements lost by the sensor.
    ``history`` > 0 keeps that many ticks of filter states for :meth:`smoothed`.
    """

    def __init__(
        self,
        params: NoiseParams,
        observers: Sequence[str],
        targets: Sequence[str],
        backend: Backend = "batched",
        history: int = 0,
    ) -> None:
        self.params, self.observers, self.targets = params, list(observers), list(targets)
        pairs = [
            (i, j)
            for i, o in enumerate(self.observers)
            for j, g in enumerate(self.targets)
            if o != g
        ]
        self._oi = np.array([i for i, _ in pairs], dtype=int)
        self._tj = np.array([j for _, j in pairs], dtype=int)
        self._names = [(self.observers[i], self.targets[j]) for i, j in pairs]
        self._pair = {name: k for k, name in enumerate(self._names)}
        n = len(pairs)
        self.model = _Cv(params) if params.filter == "kf" else _Ctrv(params)
        self.core = _CORES[(params.filter, backend)](self.model, n)
        self.live = np.zeros(n, dtype=bool)
        self.last = np.full(n, -np.inf)  # time of the last accepted measurement [s]
        self.gated_run = np.zeros(n, dtype=int)
        self.epoch = np.zeros(n, dtype=int)  # increments at every (re-)initialisation
        self.stats = dict(nan_skipped=0, gated=0, resets=0, dropouts=0, timeouts=0)
        self._t: float | None = None
        self._history: deque | None = deque(maxlen=history) if history > 0 else None

    def _start(self, idx: NDArray, z: NDArray, r: NDArray, t: float) -> None:
        """(Re-)initialise tracks idx from measurements z (model space) with noise r."""
        if idx.size == 0:
            return
        x0, p0 = self.model.initial(z, r)
        self.core.initialise(idx, x0, p0)
        self.live[idx], self.last[idx], self.gated_run[idx] = True, t, 0
        self.epoch[idx] += 1

    def update(self, t: float, m: Measurements) -> dict[str, dict[str, Estimate]]:
        """Advance every track to time t [s] and fold in this tick's measurements."""
        if m.z.shape != (len(self.observers), len(self.targets), 4):
            raise ValueError(f"measurements of shape {m.z.shape}, expected (n_obs, n_tgt, 4)")
        if self._t is not None and not t > self._t:
            raise ValueError(f"time must increase: {t} after {self._t}")
        z, status = m.z[self._oi, self._tj], m.status[self._oi, self._tj]
        if self._t is not None and self.live.any():
            idx = np.flatnonzero(self.live)
            failed = idx[self.core.predict(idx, t - self._t)]
            self.live[failed] = False
            self.stats["resets"] += failed.size
        self._t = t

        sensed = status == OK
        good = sensed & np.isfinite(z).all(axis=1)
        self.stats["nan_skipped"] += int(np.count_nonzero(sensed) - np.count_nonzero(good))
        self.stats["dropouts"] += int(np.count_nonzero(status == DROPPED))
        good = np.flatnonzero(good)
        zm, r = self.model.prepare(z[good])
        old = self.live[good]
        if not old.all():
            self._start(good[~old], zm[~old], _rows(r, ~old), t)
        if old.any():
            if not old.all():
                good, zm, r = good[old], zm[old], _rows(r, old)
            self._correct(t, good, zm, r)

        x, p = self.core.x, self.core.p
        diag = np.diagonal(p, axis1=1, axis2=2)
        sane = np.isfinite(x).all(1) & np.isfinite(p).all((1, 2)) & (diag > 0).all(1)
        broken = self.live & ~sane
        stale = self.live & sane & (self.last < t - self.params.track_timeout)
        self.stats["resets"] += int(np.count_nonzero(broken))
        self.stats["timeouts"] += int(np.count_nonzero(stale))
        self.live &= ~(broken | stale)
        if self._history is not None:
            self._history.append((t, self.live.copy(), self.epoch.copy(), x.copy(), p.copy()))
        return self._estimates()

    def _correct(self, t: float, idx: NDArray, z: NDArray, r: NDArray) -> None:
        """Update live tracks idx; count gated measurements, re-initialise after a run."""
        accept = self.core.update(idx, z, r)
        if accept.all():  # the usual case
            self.last[idx], self.gated_run[idx] = t, 0
            return
        ok, rejected = idx[accept], np.flatnonzero(~accept)
        self.last[ok], self.gated_run[ok] = t, 0
        self.gated_run[idx[rejected]] += 1
        self.stats["gated"] += rejected.size
        again = rejected[self.gated_run[idx[rejected]] >= self.params.max_gated]
        self._start(idx[again], z[again], _rows(r, again), t)
        self.stats["resets"] += again.size

    def _estimates(self) -> dict[str, dict[str, Estimate]]:
        out: dict[str, dict[str, Estimate]] = {o: {} for o in self.observers}
        idx = np.flatnonzero(self.live)
        pos, vel, cov = self.model.report(self.core.x[idx], self.core.p[idx])
        for a in (pos, vel, cov):
            a.flags.writeable = False  # estimates are shared views: keep them immutable
        names = self._names
        for pair, pk, vk, ck in zip(idx.tolist(), pos, vel, cov, strict=True):
            observer, target = names[pair]
            out[observer][target] = Estimate(target, pk, vk, ck)
        return out

    def smoothed(self, observer: str, target: str) -> SmoothedTrack | None:
        """RTS-smoothed kept history of one track: its latest unbroken segment (no reset,
        no drop), or None if that has fewer than two ticks."""
        if self._history is None:
            raise ValueError("TrackerBank(history=0) keeps no history to smooth")
        k = self._pair[(observer, target)]
        rows: list = []
        for t, live, epoch, x, p in reversed(self._history):
            if not live[k] or (rows and epoch[k] != rows[-1][1]):
                if rows:
                    break
                continue  # skip the ticks after the segment ended
            rows.append((t, epoch[k], x[k], p[k]))
        if len(rows) < 2:
            return None
        rows.reverse()
        t, _, x, p = (np.array(c) for c in zip(*rows, strict=True))
        return smooth(self.params, t, x, p)


# --- smoothing for the learner, and the log columns -----------------------------------


@dataclass(frozen=True)
class SmoothedTrack:
    """RTS-smoothed states of one target over a window."""

    t: NDArray
    """(T,) tick times [s]."""
    position: NDArray
    """(T, 2) [m]."""
    velocity: NDArray
    """(T, 2) smoothed instantaneous velocity [m/s]."""
    covariance: NDArray
    """(T, 4, 4) of (x, y, vx, vy) [m², m²/s, m²/s²]."""

    @property
    def forward_velocity(self) -> NDArray:
        """(T−1, 2) (p[k+1] − p[k]) / Δt [m/s]: the motion that the control at t[k] produced."""
        return np.diff(self.position, axis=0) / np.diff(self.t)[:, None]


def smooth(params: NoiseParams, t: NDArray, x: NDArray, p: NDArray) -> SmoothedTrack:
    """Rauch–Tung–Striebel smoothing of filtered states x (T, dim), p (T, dim, dim) at times t.

    filterpy's ``rts_smoother(Xs, Ps, Fs, Qs)`` predicts with F x; for CTRV it is run on
    the shifted states x − c with c[k+1] = f(x_k) − F_k (x_k − c_k), for which
    F_k (x_k − c_k) = f(x_k) − c_{k+1}: exactly the extended (linearised) RTS on the
    filter's own model, F_k = ∂f/∂x at the filtered x_k.  Headings are unwrapped first
    so that the differences stay small.
    """
    t, x, p = np.asarray(t, float), np.asarray(x, float), np.asarray(p, float)
    dts = np.diff(t)
    if params.filter == "kf":
        model = _Cv(params)
        fs, qs = zip(*(model.matrices(dt) for dt in np.append(dts, dts[-1])), strict=True)
        xs, ps, _, _ = linear_rts_smoother(x, p, fs, qs)
    else:
        model = _Ctrv(params)
        x = x.copy()
        x[:, 3] = np.unwrap(x[:, 3])
        f = ctrv_jacobian(x[:-1], dts)
        fx = ctrv_fx(x[:-1], dts)
        c = np.zeros_like(x)
        for k in range(len(t) - 1):
            c[k + 1] = fx[k] - f[k] @ (x[k] - c[k])
        fs = np.concatenate([f, _EYE5[None]])
        qs = np.concatenate([ctrv_process_noise(x[:-1, 3], dts, params), np.zeros((1, 5, 5))])
        xs, ps, _, _ = linear_rts_smoother(x - c, p, fs, qs)
        xs = state_add(xs, c)
    pos, vel, cov = model.report(xs, ps)
    return SmoothedTrack(t, pos, vel, cov)


def estimate_states(estimates: Mapping[str, Estimate], vehicles: Sequence[str]) -> dict:
    """Log columns of one observer's estimates, aligned with ``vehicles`` (NaN if untracked).

    Keys: ``est_x``, ``est_y`` [m], ``est_vx``, ``est_vy`` [m/s], ``est_pos_var`` = trace
    of the 2×2 position covariance [m²], ``est_vel_var`` = trace of the velocity block
    [m²/s²] (the 4×4 trace would add m² to m²/s²).
    """
    cols = {k: np.full(len(vehicles), np.nan) for k in
            ("est_x", "est_y", "est_vx", "est_vy", "est_pos_var", "est_vel_var")}  # fmt: skip
    for i, v in enumerate(vehicles):
        e = estimates.get(v)
        if e is None:
            continue
        cols["est_x"][i], cols["est_y"][i] = e.position
        cols["est_vx"][i], cols["est_vy"][i] = e.velocity
        cols["est_pos_var"][i] = e.covariance[0, 0] + e.covariance[1, 1]
        cols["est_vel_var"][i] = e.covariance[2, 2] + e.covariance[3, 3]
    return cols
