"""Filter models, used by the trackers of :mod:`bullet_cbf.perception.estimation`; their
two backends are :mod:`bullet_cbf.perception.cores`.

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
* ``"kf"`` — constant velocity, s = [x, y, vx, vy] [m, m, m/s, m/s]; z is converted to
  [x, y, v cos ψ, v sin ψ] with R mapped through the Jacobian.  Cheaper, lags in turns.

``CtrvModel`` / ``CvModel`` hold what differs between the models outside the filter equations:
measurement preparation, the initial state of a track and the reported (x, y, vx, vy)
with its covariance.  Measurement noise R = diag(max(σ, floor)²) with ``R_FLOOR_STD``:
with zero sensor noise the filter then follows the measurements (gain ≈ 1) while every
matrix it inverts stays positive definite.

Two backends, in :mod:`bullet_cbf.perception.cores`, compute the same numbers
(``CORES`` maps (model, backend) to a core):
``"filterpy"`` (one filterpy filter object per pair — the reference, kept so that the
equations stay checked against a maintained library) and ``"batched"`` (the same
equations on stacked arrays over all pairs — the default, since one tick updates every
(observer, target) pair and per-object Python calls would dominate; its cost is numpy's
per-call overhead, so it keeps calls few).  ``tests/perception/test_estimation.py`` checks that the
two agree.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from bullet_cbf.perception import kernels
from bullet_cbf.perception.sensing import NoiseParams, wrap_angle

if TYPE_CHECKING:
    from filterpy.kalman import UnscentedKalmanFilter

# filterpy is imported where it is used: ``import filterpy.<anything>`` imports all of
# filterpy, and with it scipy.stats (≈ 0.8 s), which a batch worker on the batched
# backends never needs.

Backend = Literal["batched", "filterpy"]

GATE = 18.466826952903151
"""Mahalanobis² gate on the 4-D innovation: the χ² (4 dof) 99.9 % quantile [-]
(``scipy.stats.chi2.ppf(0.999, 4)``, stated as a number so that importing the trackers
does not import scipy.stats; ``tests/perception/test_estimation.py`` checks it)."""
R_FLOOR_STD = np.array([0.01, 0.01, 0.01, 1e-3])
"""Floor on the measurement std of [x, y, v, ψ] [m, m, m/s, rad]."""
INIT_YAW_RATE_STD = 0.5
"""Prior std of ω of a new CTRV track [rad/s] (the ring's largest yaw rate)."""
SLOW_SPEED = 0.5
"""Below max(SLOW_SPEED, 3 σ_v) [m/s] of measured speed the measured heading — the
course atan2(vy, vx), random for a car at rest — gets std π: it cannot gate or steer."""
UKF_POINTS = dict(n=5, alpha=1.0, beta=2.0, kappa=0.0)
"""Merwe sigma points of the unscented filter (5 states, no negative weight)."""

# --- CTRV model on arrays (the formulas: bullet_cbf.perception.ctrv) ------------------


def _per_row(dt: float | NDArray, shape: tuple[int, ...]) -> NDArray:
    """dt (a scalar, or one per state of ``shape``) as a contiguous (m,) array."""
    return np.ascontiguousarray(np.broadcast_to(np.asarray(dt, float), shape).ravel())


def _rows(s: NDArray, dt: float | NDArray) -> tuple[NDArray, NDArray]:
    """States (..., 5) as contiguous rows (m, 5) and dt (a scalar, or one per state) as (m,)."""
    s = np.asarray(s, dtype=float)
    return np.ascontiguousarray(s.reshape(-1, 5)), _per_row(dt, s.shape[:-1])


def ctrv_fx(s: NDArray, dt: float | NDArray) -> NDArray:
    """CTRV transition (:func:`bullet_cbf.perception.ctrv.transition`) of states s (..., 5)
    over dt [s] (a scalar, or one per state)."""
    rows, dts = _rows(s, dt)
    out = np.empty_like(rows)
    kernels.ctrv_fx_rows(rows, dts, out)
    return out.reshape(np.shape(s))


def ctrv_jacobian(s: NDArray, dt: float | NDArray) -> NDArray:
    """∂f/∂s of :func:`ctrv_fx` at states s (m, 5) over dt [s] (scalar or (m,)), (m, 5, 5)
    (:func:`bullet_cbf.perception.ctrv.jacobian`)."""
    rows, dts = _rows(s, dt)
    out = np.empty((len(rows), 5, 5))
    kernels.ctrv_jacobian_rows(rows, dts, out)
    return out


def ctrv_process_noise(psi: NDArray, dt: float | NDArray, params: NoiseParams) -> NDArray:
    """Q of prior headings psi (m,) over dt [s] (scalar or (m,)), (m, 5, 5)
    (:func:`bullet_cbf.perception.ctrv.process_noise`)."""
    psi = np.ascontiguousarray(psi, dtype=float)
    out = np.empty((len(psi), 5, 5))
    kernels.ctrv_noise_rows(
        psi, _per_row(dt, psi.shape), params.accel_std**2, params.yaw_accel_std**2, out
    )
    return out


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
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    return UnscentedKalmanFilter(
        dim_x=5, dim_z=4, dt=0.05, hx=lambda s: s[:4], fx=ctrv_fx,
        points=MerweScaledSigmaPoints(**UKF_POINTS), x_mean_fn=mean_angles,
        z_mean_fn=mean_angles, residual_x=residual, residual_z=residual, state_add=state_add,
    )  # fmt: skip


class CtrvModel:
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
        x, p = np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(p, dtype=float)
        return self.estimates(x, p, np.arange(len(x)))[:3]

    def estimates(self, x: NDArray, p: NDArray, idx: NDArray) -> tuple[NDArray, ...]:
        """:meth:`report` and the model's acceleration (m, 2) [m/s²] (the turn ω × v: CTRV
        keeps |v| constant) of rows idx of x (n, 5), p (n, 5, 5), in one numba kernel."""

        pos, vel, acc = (np.empty((len(idx), 2)) for _ in range(3))
        cov = np.empty((len(idx), 4, 4))
        kernels.ctrv_report(x, p, idx, pos, vel, cov, acc)
        return pos, vel, cov, acc


class CvModel:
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

    def acceleration(self, x: NDArray) -> NDArray:
        """Zero (m, 2) [m/s²]: the constant-velocity model has no acceleration."""
        return np.zeros((len(x), 2))

    def estimates(self, x: NDArray, p: NDArray, idx: NDArray) -> tuple[NDArray, ...]:
        """:meth:`report` and :meth:`acceleration` of rows idx of x (n, 4), p (n, 4, 4)."""
        return (*self.report(x[idx], p[idx]), self.acceleration(x[idx]))

    def matrices(self, dt: float) -> tuple[NDArray, NDArray]:
        """F and Q over dt [s] (filterpy's discrete white-noise acceleration), cached."""
        if dt not in self._mats:
            f = np.eye(4)
            f[0, 2] = f[1, 3] = dt
            from filterpy.common import Q_discrete_white_noise

            q = Q_discrete_white_noise(2, dt, self.params.accel_std**2, 2, order_by_dim=False)
            self._mats[dt] = f, q
        return self._mats[dt]


# --- backends: the same filter equations, stacked or one filterpy object per pair --
