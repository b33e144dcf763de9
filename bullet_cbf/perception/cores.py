"""The two backends of the filter models of :mod:`bullet_cbf.perception.filters`, which
compute the same numbers: ``"filterpy"`` (one filterpy filter object per pair, the
reference) and ``"batched"`` (the same equations on stacked arrays over all pairs, the
default).  :data:`CORES` maps (model, backend) to a core class."""

from __future__ import annotations

from functools import cache
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from bullet_cbf.perception import kernels
from bullet_cbf.perception.filters import (
    GATE,
    UKF_POINTS,
    CtrvModel,
    CvModel,
    ctrv_fx,
    ctrv_jacobian,
    ctrv_process_noise,
    make_filterpy_ukf,
    mean_angles,
    residual,
    state_add,
)

if TYPE_CHECKING:
    from filterpy.kalman import KalmanFilter, UnscentedKalmanFilter
# filterpy is imported where it is used (see bullet_cbf.perception.filters)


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


PD_MARGIN = 1e-6
"""det of the unit-diagonal scaled P above which a factorisation certifies that numpy's
Cholesky accepts P (``kernels.cholesky_verdicts``); below it numpy decides."""


def _positive_definite(p: NDArray, idx: NDArray) -> NDArray:
    """Which P of rows idx are finite and positive definite, as ``_cholesky`` decides:
    a numba kernel for the clear cases, numpy's LAPACK for the near-singular ones."""

    verdict = np.empty(len(idx), dtype=np.int8)
    undecided = kernels.cholesky_verdicts(p, idx, PD_MARGIN, verdict)
    ok = verdict > 0
    for i in np.flatnonzero(verdict < 0).tolist() if undecided else ():
        try:
            np.linalg.cholesky(p[idx[i]])
            ok[i] = True
        except np.linalg.LinAlgError:
            pass
    return ok


def _require_pd(p: NDArray) -> None:
    """Raise LinAlgError unless p is finite and positive definite (as ``_cholesky`` tests)."""
    if not np.isfinite(p).all():
        raise np.linalg.LinAlgError("covariance is not finite")
    np.linalg.cholesky(p)


def _store(core: _Batched, idx: NDArray, accept: NDArray, x: NDArray, p: NDArray) -> None:
    """Write the posteriors of the accepted rows (gated rows keep their prior)."""
    if not accept.all():
        idx, x, p = idx[accept], x[accept], p[accept]
    core.x[idx], core.p[idx] = x, p


class _Batched:
    """Stacked states x (n, dim) and covariances p (n, dim, dim) of all pairs."""

    def __init__(self, model: CtrvModel | CvModel, n: int) -> None:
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

        rows = r[None] if r.ndim == 2 else r
        accept = np.empty(len(idx), dtype=bool)
        kernels.kalman_update(self.x, self.p, idx, z, rows, r.ndim == 3, GATE, accept)
        return accept


class _BatchedEkf(_Batched):
    """filterpy's ExtendedKalmanFilter on stacked arrays: x ← f(x), P ← F P Fᵀ + Q."""

    def verdicts(self, idx: NDArray) -> NDArray:
        """Which P of rows idx are finite and positive definite (numpy's verdict)."""
        return _positive_definite(self.p, idx)

    def predict(self, idx: NDArray, dt: float) -> NDArray:

        ok = self.verdicts(idx)  # a non-positive-definite P ⇒ reset, as for the UKF
        params = self.model.params
        kernels.ctrv_ekf_predict(
            self.x, self.p, idx, float(dt), params.accel_std**2, params.yaw_accel_std**2
        )
        return ~ok


class _BatchedUkf(_Batched):
    """filterpy's UnscentedKalmanFilter on stacked arrays.

    Predict: sigma points x ± columns of chol((λ+n)P) (the rows of filterpy's upper
    factor), f, circular mean, + Q.  Update: h(s) = s[:4] is linear and the points are
    symmetric about x, so the unscented update is exactly the Kalman one (ẑ = h(x),
    S = P_zz + R, P_xz = P[:, :4]) to rounding, while the heading spread of the points
    stays below π/2; ``test_backends_agree`` checks it against filterpy.
    """

    def __init__(self, model: CtrvModel, n: int) -> None:
        super().__init__(model, n)
        from filterpy.kalman import MerweScaledSigmaPoints

        pts = MerweScaledSigmaPoints(**UKF_POINTS)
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

    def __init__(self, model: CtrvModel | CvModel, n: int) -> None:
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


@cache
def _ctrv_ekf() -> type:
    """filterpy's EKF with the CTRV transition (``predict_x`` is its documented hook)."""
    from filterpy.kalman import ExtendedKalmanFilter

    class CtrvEkf(ExtendedKalmanFilter):
        def __init__(self) -> None:
            super().__init__(dim_x=5, dim_z=4)
            self.x, self.dt = np.zeros(5), 0.05

        def predict_x(self, u: object = 0) -> None:
            self.x = ctrv_fx(self.x, self.dt)

    return CtrvEkf


class _FilterpyEkf(_Filterpy):
    _H = np.eye(4, 5)

    def _make(self):
        return _ctrv_ekf()()

    def _predict(self, f, dt: float) -> None:
        _require_pd(f.P)  # the batched backend's reset rule
        f.dt, f.F = dt, ctrv_jacobian(f.x[None], dt)[0]
        f.Q = ctrv_process_noise(f.x[None, 3], dt, self.model.params)[0]
        f.predict()

    def _update(self, f, z: NDArray, r: NDArray) -> None:
        f.update(z, lambda s: self._H, lambda s: s[:4], R=r, residual=residual)
        f.x = state_add(f.x, 0.0)


class _FilterpyKf(_Filterpy):
    def _make(self) -> KalmanFilter:
        from filterpy.kalman import KalmanFilter

        kf = KalmanFilter(dim_x=4, dim_z=4)
        kf.H = np.eye(4)
        return kf

    def _predict(self, f: KalmanFilter, dt: float) -> None:
        _require_pd(f.P)
        f_mat, q = self.model.matrices(dt)
        f.predict(F=f_mat, Q=q)

    def _update(self, f: KalmanFilter, z: NDArray, r: NDArray) -> None:
        f.update(z, R=r)


CORES = {
    ("ekf", "batched"): _BatchedEkf,
    ("ekf", "filterpy"): _FilterpyEkf,
    ("ukf", "batched"): _BatchedUkf,
    ("ukf", "filterpy"): _FilterpyUkf,
    ("kf", "batched"): _BatchedKf,
    ("kf", "filterpy"): _FilterpyKf,
}
