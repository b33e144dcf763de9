"""Trackers: every observer's estimates of the other cars, built on filterpy.

:class:`TrackerBank` keeps one tracker per (observer, target) pair and steps them all
together once per control tick; the filter models (CTRV extended / unscented, constant
velocity) live in :mod:`bullet_cbf.perception.filters` (their public names are re-exported
here), their batched and filterpy backends in :mod:`bullet_cbf.perception.cores`.

Alignment for learning: a causal filter's velocity at tick t describes the
interval before t, while a control decided at t acts after t.  ``smooth`` (RTS)
gives positions whose forward differences ``SmoothedTrack.forward_velocity`` are
aligned with the control applied at each tick.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from bullet_cbf.observation import Estimate
from bullet_cbf.perception import kernels
from bullet_cbf.perception.cores import CORES, _BatchedEkf
from bullet_cbf.perception.filters import (
    GATE,
    INIT_YAW_RATE_STD,
    R_FLOOR_STD,
    SLOW_SPEED,
    Backend,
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
from bullet_cbf.perception.sensing import DROPPED, OK, Measurements, NoiseParams

__all__ = [
    "GATE",
    "INIT_YAW_RATE_STD",
    "R_FLOOR_STD",
    "SLOW_SPEED",
    "Backend",
    "Estimates",
    "SmoothedTrack",
    "TrackerBank",
    "ctrv_fx",
    "ctrv_jacobian",
    "ctrv_process_noise",
    "estimate_states",
    "make_filterpy_ukf",
    "mean_angles",
    "residual",
    "smooth",
    "state_add",
]


# --- the bank of trackers ------------------------------------------------------------


def _rows(r: NDArray, sel: NDArray) -> NDArray:
    """Rows sel of a per-row R stack; a single (4, 4) R serves every row."""
    return r if r.ndim == 2 else r[sel]


def fuses(core: object) -> bool:
    """Whether a bank's steps over ``core`` can run as one kernel: only for the batched
    CTRV EKF itself, whose steps the kernel is (a subclass's own methods must run)."""
    return type(core) is _BatchedEkf


class TrackerBank:
    """One tracker per (observer, target) pair, stepped together once per control tick.

    ``update(t, m)`` takes :class:`~bullet_cbf.perception.sensing.Measurements` whose ``z`` is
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
        self.observer_index = {o: i for i, o in enumerate(self.observers)}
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
        self.model = CvModel(params) if params.filter == "kf" else CtrvModel(params)
        self.core = CORES[(params.filter, backend)](self.model, n)
        self.live = np.zeros(n, dtype=bool)
        self.last = np.full(n, -np.inf)  # time of the last accepted measurement [s]
        self.gated_run = np.zeros(n, dtype=int)
        self.epoch = np.zeros(n, dtype=int)  # increments at every (re-)initialisation
        self.stats = dict(nan_skipped=0, gated=0, resets=0, dropouts=0, timeouts=0)
        self._t: float | None = None
        self._history: deque | None = deque(maxlen=history) if history > 0 else None
        self.fused = fuses(self.core)
        """The bank's steps run as one numba kernel (``_update_ekf``): for the batched CTRV
        EKF core only (:func:`fuses`).  False: the same kernels with the numpy steps
        between them, the same numbers (``tests/perception/test_tracker_kernels.py``)."""
        self._r_diag = np.diag(self.model.r).copy() if isinstance(self.model, CtrvModel) else None

    def keep_history(self, ticks: int) -> None:
        """From now on keep the last ``ticks`` ticks of filter states (for :meth:`smoothed`);
        before the first update only (a history must start with the tracks)."""
        if self._t is not None:
            raise RuntimeError("keep_history: the bank has been updated already")
        self._history = deque(maxlen=ticks) if ticks > 0 else None

    def _start(self, idx: NDArray, z: NDArray, r: NDArray, t: float) -> None:
        """(Re-)initialise tracks idx from measurements z (model space) with noise r."""
        if idx.size == 0:
            return
        x0, p0 = self.model.initial(z, r)
        self.core.initialise(idx, x0, p0)
        self.live[idx], self.last[idx], self.gated_run[idx] = True, t, 0
        self.epoch[idx] += 1

    def update(self, t: float, m: Measurements) -> Estimates:
        """Advance every track to time t [s] and fold in this tick's measurements."""
        if m.z.shape != (len(self.observers), len(self.targets), 4):
            raise ValueError(f"measurements of shape {m.z.shape}, expected (n_obs, n_tgt, 4)")
        if self._t is not None and not t > self._t:
            raise ValueError(f"time must increase: {t} after {self._t}")
        z, status = m.z[self._oi, self._tj], m.status[self._oi, self._tj]
        if self.fused:
            return self._update_ekf(t, z, status)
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
        sane = np.empty(len(x), dtype=bool)
        kernels.sane_rows(x, p, sane)  # finite x and P, positive variances
        broken = self.live & ~sane
        stale = self.live & sane & (self.last < t - self.params.track_timeout)
        self.stats["resets"] += int(np.count_nonzero(broken))
        self.stats["timeouts"] += int(np.count_nonzero(stale))
        self.live &= ~(broken | stale)
        idx = np.flatnonzero(self.live)
        return self._publish(t, idx, *self.model.estimates(x, p, idx))

    def _update_ekf(self, t: float, z: NDArray, status: NDArray) -> Estimates:
        """:meth:`update` of the batched CTRV EKF: the same steps in one numba kernel
        (:func:`bullet_cbf.perception.kernels.ekf_bank_step`) after numpy-exact
        positive-definiteness verdicts; ``fused = False`` runs them step by step."""

        core, prm, model = self.core, self.params, self.model
        pred, ok, dt = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool), 0.0
        if self._t is not None and self.live.any():
            pred = np.flatnonzero(self.live)
            ok, dt = core.verdicts(pred), t - self._t
        self._t = t
        counts = np.zeros(5, dtype=np.int64)
        idx, pos, vel, cov, acc = kernels.ekf_bank_step(
            core.x, core.p, self.live, self.last, self.gated_run, self.epoch, pred, ok,
            float(dt), prm.accel_std**2, prm.yaw_accel_std**2, z, status, float(t),
            self._r_diag, float(model.slow), np.pi**2, INIT_YAW_RATE_STD**2, GATE,
            int(prm.max_gated), float(prm.track_timeout), OK, DROPPED, counts,
        )  # fmt: skip
        for key, n in zip(("nan_skipped", "gated", "resets", "dropouts", "timeouts"),
                          counts.tolist(), strict=True):  # fmt: skip
            self.stats[key] += n
        return self._publish(t, idx, pos, vel, cov, acc)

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

    def _publish(self, t: float, idx: NDArray, *report: NDArray) -> Estimates:
        """The end of a step: keep the history, and the live rows idx' report (position,
        velocity, covariance, acceleration) as this tick's estimates."""
        if self._history is not None:
            x, p = self.core.x, self.core.p
            self._history.append((t, self.live.copy(), self.epoch.copy(), x.copy(), p.copy()))
        for a in report:
            a.flags.writeable = False  # estimates are shared views: keep them immutable
        return Estimates(self, idx, *report)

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


class Estimates(Mapping[str, Mapping[str, Estimate]]):
    """One tick's estimates of a :class:`TrackerBank`: ``estimates[observer][target]`` is
    an :class:`~bullet_cbf.observation.Estimate`, and the same numbers as arrays
    (:meth:`dense`) for code that decides for many cars at once.

    An observer's dict of ``Estimate`` objects is built when it is first asked for
    (and then kept for the tick): most cars' controllers read the arrays, and 56
    objects a tick cost more than the filters' own arithmetic.
    """

    def __init__(self, bank: TrackerBank, idx, pos, vel, cov, acc) -> None:
        self._bank = bank
        self._oi, self._tj = bank._oi[idx], bank._tj[idx]  # observer, target of each row
        self._pos, self._vel, self._cov, self._acc = pos, vel, cov, acc
        self._dicts: dict[str, Mapping[str, Estimate]] = {}
        self._dense: tuple[NDArray, NDArray, NDArray, NDArray] | None = None

    def __getitem__(self, observer: str) -> Mapping[str, Estimate]:
        """``observer``'s estimates by target, read-only (every reader shares them)."""
        out = self._dicts.get(observer)
        if out is None:
            bank = self._bank
            i = bank.observer_index[observer]  # KeyError for an unknown observer (Mapping)
            out = {}
            for k in np.flatnonzero(self._oi == i).tolist():
                target = bank.targets[self._tj[k]]
                out[target] = Estimate(
                    target, self._pos[k], self._vel[k], self._cov[k], self._acc[k]
                )
            out = self._dicts[observer] = MappingProxyType(out)
        return out

    def __iter__(self):
        return iter(self._bank.observers)

    def __len__(self) -> int:
        return len(self._bank.observers)

    def __contains__(self, observer: object) -> bool:
        return observer in self._bank.observer_index

    def dense(self) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """(live, position, velocity, acceleration) of every (observer, target) pair:
        shapes (n_obs, n_tgt), (n_obs, n_tgt, 2) ×3; NaN where not tracked (and on
        the diagonal when observers are targets)."""
        if self._dense is None:
            bank = self._bank
            shape = (len(bank.observers), len(bank.targets))
            live = np.zeros(shape, dtype=bool)
            arrays = [np.full((*shape, 2), np.nan) for _ in range(3)]
            live[self._oi, self._tj] = True
            for out, src in zip(arrays, (self._pos, self._vel, self._acc), strict=True):
                out[self._oi, self._tj] = src
                out.flags.writeable = False
            live.flags.writeable = False
            self._dense = (live, *arrays)
        return self._dense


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
    from filterpy.kalman.kalman_filter import rts_smoother as linear_rts_smoother

    t, x, p = np.asarray(t, float), np.asarray(x, float), np.asarray(p, float)
    dts = np.diff(t)
    if params.filter == "kf":
        model = CvModel(params)
        fs, qs = zip(*(model.matrices(dt) for dt in np.append(dts, dts[-1])), strict=True)
        xs, ps, _, _ = linear_rts_smoother(x, p, fs, qs)
    else:
        model = CtrvModel(params)
        x = x.copy()
        x[:, 3] = np.unwrap(x[:, 3])
        f = ctrv_jacobian(x[:-1], dts)
        fx = ctrv_fx(x[:-1], dts)
        c = np.zeros_like(x)
        for k in range(len(t) - 1):
            c[k + 1] = fx[k] - f[k] @ (x[k] - c[k])
        fs = np.concatenate([f, np.eye(5)[None]])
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
