"""The numba kernels of the batched CTRV trackers equal numpy vector algebra.

The numpy reference below is the code the kernels replaced (``_BatchedEkf.predict`` and
``_Batched.update`` before :mod:`bullet_cbf.perception.kernels`) over the CTRV model of
``tests/ctrv_reference.py``; both run on the measurements of a roundabout trial, tampered
with so that tracks are gated, reset, slow (per-row R) and broken (a non-positive-definite
P).  The kernels compile the definitions of :mod:`bullet_cbf.perception.ctrv` (one source),
which the array functions of :mod:`bullet_cbf.perception.filters` run too.
"""

from __future__ import annotations

import ctrv_reference as ref
import numpy as np
import pytest

from bullet_cbf import scenario
from bullet_cbf.perception import cores, kernels
from bullet_cbf.perception.cores import _BatchedEkf, _BatchedUkf, _cholesky, _store
from bullet_cbf.perception.estimation import TrackerBank, fuses
from bullet_cbf.perception.filters import GATE
from bullet_cbf.perception.sensing import Measurements, NoiseParams, wrap_angle
from bullet_cbf.sim import Simulation


def _numpy_update(self, idx, z, r):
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


def _numpy_predict(self, idx, dt):
    x, p = self.x[idx], self.p[idx]
    _, ok = _cholesky(p)
    prm = self.model.params
    f = ref.ctrv_jacobian(x, dt)
    q = ref.ctrv_process_noise(x[:, 3], dt, prm.accel_std**2, prm.yaw_accel_std**2)
    self.x[idx], self.p[idx] = ref.ctrv_fx(x, dt), f @ p @ f.transpose(0, 2, 1) + q
    return ~ok


class _NumpyEkf(_BatchedEkf):
    predict, update = _numpy_predict, _numpy_update
    fused = False  # step by step, through the numpy methods above


class _NumpyUkf(_BatchedUkf):
    update = _numpy_update


REPORTED = ("position", "velocity", "covariance", "acceleration")
"""The arrays of an ``Estimates``, in ``report`` + ``acceleration`` order."""


@pytest.fixture(scope="module")
def trial() -> tuple[list[str], NoiseParams, list[Measurements]]:
    """Eight cars' measurements of each other, 8 s of the roundabout."""
    seen: list[Measurements] = []
    with Simulation(scenario.load("roundabout"), seed=3, duration=8.0) as sim:
        sim.hooks.append(lambda s, tick: seen.append(s.last_measurements))
        sim.run(keep=False)
        return list(sim.ids), sim.noise, seen


def _tampered(k: int, m: Measurements) -> Measurements:
    z = m.z.copy()
    z[0, 1, 0] += 30.0 if k == 40 else 0.0  # gated
    z[1, 2, :2] += 40.0 if 60 <= k < 70 else 0.0  # gated, then reset
    z[2, 3, 2] *= 0.02 if 80 <= k < 83 else 1.0  # slow: per-row R
    z[3, 4, 3] += np.pi if k == 90 else 0.0  # a heading innovation of ±π
    return Measurements(m.t, z, m.status)


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_kernels_equal_the_numpy_trackers_on_a_trial(monkeypatch, trial, kind) -> None:
    ids, noise, seen = trial
    params = NoiseParams(**{**noise.model_dump(), "filter": kind})
    numpy_core = _NumpyEkf if kind == "ekf" else _NumpyUkf
    banks = {"numba": TrackerBank(params, ids, ids)}
    monkeypatch.setitem(cores.CORES, (kind, "batched"), numpy_core)
    banks["numpy"] = TrackerBank(params, ids, ids)
    assert type(banks["numpy"].core) is numpy_core and type(banks["numba"].core) is not numpy_core
    worst = dict.fromkeys(("x", "p", *REPORTED), 0.0)

    def compare(key: str, u: np.ndarray, v: np.ndarray) -> None:
        """Largest |u − v| relative to the largest |v| of its matrix (P, covariance) or of
        its component this tick (x, position, velocity, acceleration)."""
        assert u.shape == v.shape
        if v.ndim == 3:
            u, v = (w.reshape(len(w), w.shape[1] * w.shape[2]).T for w in (u, v))  # by matrix
        scale, err = np.abs(v).max(axis=0, initial=0.0), np.abs(u - v).max(axis=0, initial=0.0)
        assert (err[scale == 0] == 0).all()
        worst[key] = max(worst[key], float((err[scale > 0] / scale[scale > 0]).max(initial=0)))

    a, b = banks["numba"], banks["numpy"]
    for k, m in enumerate(seen):
        m = _tampered(k, m)
        if k == 100:  # a broken covariance: both reset it
            for bank in banks.values():
                bank.core.p[bank._pair[(ids[4], ids[5])]] = -np.eye(5)
        fast, _ = a.update(m.t, m), b.update(m.t, m)
        assert np.array_equal(a.live, b.live) and np.array_equal(a.epoch, b.epoch)
        compare("x", a.core.x[a.live], b.core.x[b.live])
        compare("p", a.core.p[a.live], b.core.p[b.live])
        x, p = b.core.x[b.live], b.core.p[b.live]  # the numpy report of the numpy tracks
        want = ref.ctrv_report(x, p)
        got = (fast._pos, fast._vel, fast._cov, fast._acc)
        for key, u, v in zip(REPORTED, got, want, strict=True):
            compare(key, u, v)
    assert a.stats == b.stats and min(a.stats["gated"], a.stats["resets"]) >= 1
    assert max(worst.values()) < 1e-12, worst


def test_positive_definite_is_numpys_cholesky_verdict() -> None:
    """Positive definite, indefinite, singular (rounding decides), badly scaled, broken."""
    rng = np.random.default_rng(0)
    cases = [np.eye(5), -np.eye(5), np.zeros((5, 5)), np.diag([1, 1, 1, 1, 0.0])]
    for _ in range(2000):
        a = rng.normal(size=(5, 5)) * np.exp(3.0 * rng.normal(size=5))[:, None]
        rank = np.ones(5)
        rank[rng.integers(5, size=rng.integers(3))] = 0.0
        cases += [a @ a.T, a + a.T, a @ np.diag(rank) @ a.T]
    for bad in (np.nan, np.inf, -np.inf):
        m = np.eye(5)
        m[2, 3] = bad
        cases.append(m)
    p = np.array(cases)
    certain = np.empty(len(p), dtype=np.int8)
    kernels.cholesky_verdicts(p, np.arange(len(p)), cores.PD_MARGIN, certain)
    want = _cholesky(p)[1]
    assert np.array_equal(cores._positive_definite(p, np.arange(len(p))), want)
    assert (want[certain == 1]).all() and not want[certain == 0].any()
    assert (certain == 1).sum() > 1000 and (certain == -1).sum() > 1000  # both paths ran


def test_the_fused_ekf_bank_step_is_the_bank_step_by_step(trial) -> None:
    """``TrackerBank`` with the batched EKF steps in one kernel (``ekf_bank_step``); the
    same bank step by step (``fused = False``: the same kernels between numpy steps)
    gives the same tracks, bookkeeping, counters and estimates, bit for bit, through
    gating, restarts, slow cars, ±π innovations, non-finite measurements, a broken P
    and timeouts."""
    ids, noise, seen = trial
    fused, stepwise = TrackerBank(noise, ids, ids), TrackerBank(noise, ids, ids)
    stepwise.fused = False
    assert fused.fused and type(fused.core) is _BatchedEkf
    sub = type("Sub", (_BatchedEkf,), {})(fused.model, 2)
    assert not fuses(sub)  # a subclass's own methods must run
    blind = None  # a pair that gets no usable measurement for a while: it times out
    ticks = int(noise.track_timeout / (seen[1].t - seen[0].t)) + 4
    for k, m in enumerate(seen):
        m = _tampered(k, m)
        z, sensed = m.z.copy(), np.argwhere(m.status == 0)  # status OK
        if k % 17 == 5:
            z[tuple(sensed[0])][1] = np.nan  # a non-finite measurement: skipped
        if k == 110:
            blind = tuple(sensed[-1])
        if blind is not None and k < 110 + ticks:
            z[blind] = np.nan
        m = Measurements(m.t, z, m.status)
        if k == 100:  # a broken covariance: both reset it
            for bank in (fused, stepwise):
                bank.core.p[bank._pair[(ids[4], ids[5])]] = -np.eye(5)
        a, b = fused.update(m.t, m), stepwise.update(m.t, m)
        for name in ("live", "last", "gated_run", "epoch"):
            assert np.array_equal(getattr(fused, name), getattr(stepwise, name)), name
        assert np.array_equal(fused.core.x, stepwise.core.x, equal_nan=True)
        assert np.array_equal(fused.core.p, stepwise.core.p, equal_nan=True)
        for key in ("_pos", "_vel", "_cov", "_acc", "_oi", "_tj"):
            assert np.array_equal(getattr(a, key), getattr(b, key)), key
            assert not getattr(a, key).flags.writeable or key in ("_oi", "_tj")
    assert fused.stats == stepwise.stats
    stats = fused.stats
    assert min(stats["gated"], stats["resets"], stats["nan_skipped"], stats["timeouts"]) >= 1


def test_the_kernels_compile_the_ctrv_model_and_the_arrays_run_it() -> None:
    """One source: the kernels' transition, Jacobian and process noise are the plain
    functions of :mod:`bullet_cbf.perception.ctrv`; the array functions the UKF, the
    filterpy backend and the smoother call give the vector-algebra reference's values
    (ω = 0, the sinc series and per-row dt included)."""
    from bullet_cbf.perception import ctrv, filters

    assert kernels._transition.py_func is ctrv.transition
    assert kernels._jacobian.py_func is ctrv.jacobian
    assert kernels._process_noise.py_func is ctrv.process_noise
    rng = np.random.default_rng(7)
    s = rng.normal(scale=[20, 20, 8, 3, 0.4], size=(400, 5))
    s[::7, 4] = 0.0
    s[1::7, 4] = 1e-5  # |ω dt/2| < 1e-3: the series
    prm = NoiseParams()
    for dt in (0.05, rng.uniform(0.01, 0.3, size=400)):
        close = dict(rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(filters.ctrv_fx(s, dt), ref.ctrv_fx(s, dt), **close)
        np.testing.assert_allclose(filters.ctrv_jacobian(s, dt), ref.ctrv_jacobian(s, dt), **close)
        np.testing.assert_allclose(
            filters.ctrv_process_noise(s[:, 3], dt, prm),
            ref.ctrv_process_noise(s[:, 3], dt, prm.accel_std**2, prm.yaw_accel_std**2),
            **close,
        )
    sig = s[:44].reshape(4, 11, 5)  # the UKF's stack of sigma points
    np.testing.assert_allclose(filters.ctrv_fx(sig, 0.05), ref.ctrv_fx(sig, 0.05), **close)
    one = s[3].copy()  # filterpy's per-point call, and the plain function itself
    np.testing.assert_allclose(filters.ctrv_fx(one, 0.05), ref.ctrv_fx(one, 0.05), **close)
    ctrv.transition(one, 0.05, one)
    np.testing.assert_allclose(one, ref.ctrv_fx(s[3], 0.05), **close)
    a = rng.normal(size=(50, 5, 5))
    p = a @ a.transpose(0, 2, 1)
    got = filters.CtrvModel(prm).estimates(s[:50], p, np.arange(50))
    for u, v in zip(got, ref.ctrv_report(s[:50], p), strict=True):
        np.testing.assert_allclose(u, v, **close)
