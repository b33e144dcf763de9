"""Sensing and tracking on a synthetic car-like trajectory (no pybullet).

Truth: 4 s straight at 20 m/s, braking at 8 m/s² to 10 m/s, a 1 s clothoid into a
25 m-radius circle driven at 10 ± 2.5 m/s (yaw rate up to 0.5 rad/s, heading
crossing ±π), a clothoid out, and acceleration back to 20 m/s.  Several
independent copies of the target are watched by one parked observer in the same
tick, so one bank update serves a whole Monte-Carlo batch.
"""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.stats import chi2

from bullet_cbf.perception.estimation import (
    SmoothedTrack,
    TrackerBank,
    ctrv_fx,
    ctrv_jacobian,
    ctrv_process_noise,
    estimate_states,
    make_filterpy_ukf,
    state_add,
)
from bullet_cbf.perception.sensing import (
    DROPPED,
    NOT_SAMPLED,
    OK,
    OUT_OF_RANGE,
    SELF,
    Measurements,
    NoiseParams,
    Sensor,
)

DT = 0.05
"""Control period [s]."""
DURATION = 24.0
"""Length of the synthetic drive [s]."""
RADIUS = 25.0
"""Circle radius [m]."""
WIDE = dict(range=1e4)
"""Sensing range that never cuts the test drive [m]."""


def car_truth(dt: float = DT, fine: int = 50) -> np.ndarray:
    """(T, 7) truth per tick: x, y, speed, heading, vx, vy, yaw rate [SI units]."""
    tf = np.arange(round(DURATION / dt) * fine + 1) * (dt / fine)
    v = np.interp(tf, [0, 4, 5.25, 18, 22, DURATION], [20, 20, 10, 10, 20, 20])
    on_ring = (tf >= 7) & (tf < 17)
    v = v + np.where(on_ring, 2.5 * np.sin(2 * np.pi * (tf - 7) / 5), 0.0)
    kappa = np.interp(tf, [0, 6, 7, 17, 18, DURATION], [0, 0, 1 / RADIUS, 1 / RADIUS, 0, 0])
    w = v * kappa

    def integrate(f: np.ndarray) -> np.ndarray:  # cumulative trapezoid on the fine grid
        return np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * (dt / fine))])

    psi = 0.3 + integrate(w)
    x, y = integrate(v * np.cos(psi)), integrate(v * np.sin(psi))
    heading = (psi + np.pi) % (2 * np.pi) - np.pi
    out = np.stack([x, y, v, heading, v * np.cos(psi), v * np.sin(psi), w], axis=1)
    return out[::fine]


TRUTH = car_truth()


def run(params: NoiseParams, seed: int, copies: int = 1, backend: str = "batched",
        tamper=None) -> dict:  # fmt: skip
    """Track `copies` independent noisy views of TRUTH; estimates as (T, copies, ·) arrays."""
    names = [f"c{k}" for k in range(copies)]
    sensor = Sensor(params, np.random.default_rng(seed))
    bank = TrackerBank(params, ["obs"], ["obs", *names], backend=backend)
    states = np.zeros((copies + 1, 4))
    n = len(TRUTH)
    z = np.full((n, copies, 4), np.nan)
    pos, vel = np.full((n, copies, 2), np.nan), np.full((n, copies, 2), np.nan)
    cov = np.full((n, copies, 4, 4), np.nan)
    for k in range(n):
        t = k * DT
        states[1:] = TRUTH[k, :4]
        m = sensor.measure(t, states).select([0], range(copies + 1))
        if tamper is not None:
            m = tamper(k, m)
        est = bank.update(t, m)["obs"]
        z[k] = m.z[0, 1:]
        for j, name in enumerate(names):
            if name in est:
                pos[k, j], vel[k, j], cov[k, j] = (
                    est[name].position,
                    est[name].velocity,
                    est[name].covariance,
                )
    return dict(z=z, pos=pos, vel=vel, cov=cov, stats=bank.stats, bank=bank)


def rmse(err: np.ndarray) -> float:
    """Root mean square of the vector error norm over all finite rows."""
    e2 = np.sum(err**2, axis=-1)
    return float(np.sqrt(np.nanmean(e2)))


SKIP = 10
"""Ticks ignored at the start (track initialisation) [-]."""


def errors(r: dict) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity errors (T, copies, 2) of a run against TRUTH."""
    return r["pos"] - TRUTH[:, None, :2], r["vel"] - TRUTH[:, None, 4:6]


# --- accuracy ---------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["ekf", "ukf", "kf"])
def test_tracker_beats_raw_measurements(kind: str) -> None:
    r = run(NoiseParams(filter=kind, **WIDE), seed=1, copies=20)
    ep, ev = errors(r)
    z = r["z"]
    raw_pos = rmse(z[SKIP:, :, :2] - TRUTH[SKIP:, None, :2])
    fd_vel = rmse((z[SKIP:, :, :2] - z[SKIP - 1 : -1, :, :2]) / DT - TRUTH[SKIP:, None, 4:6])
    meas_vel = np.stack([z[..., 2] * np.cos(z[..., 3]), z[..., 2] * np.sin(z[..., 3])], -1)
    assert rmse(ep[SKIP:]) <= 0.5 * raw_pos
    assert rmse(ev[SKIP:]) <= fd_vel / 3
    # Stronger: better than the velocity vector built from the measured speed and heading.
    assert rmse(ev[SKIP:]) < rmse(meas_vel[SKIP:] - TRUTH[SKIP:, None, 4:6])
    assert r["stats"]["resets"] == 0 and r["stats"]["timeouts"] == 0


def test_ctrv_beats_constant_velocity_on_the_ring() -> None:
    ring = slice(int(8 / DT), int(16 / DT))  # well inside the circle
    ev = {k: errors(run(NoiseParams(filter=k, dropout=0.3, **WIDE), 2, 20))[1][ring]
          for k in ("ekf", "kf")}  # fmt: skip
    assert rmse(ev["ekf"]) < 0.85 * rmse(ev["kf"])


def test_nees_is_consistent() -> None:
    """Monte-Carlo average NEES of the reported 4-D (x, y, vx, vy) and its covariance.

    M independent copies, sampled every 2 s (the NEES autocorrelation is below 0.1 after
    1 s), give K = M·12 independent NEES values; their mean must lie in the two-sided
    95 % interval [χ²_{0.025}(4K), χ²_{0.975}(4K)]/K.
    """
    m, every = 24, int(2.0 / DT)
    r = run(NoiseParams(**WIDE), seed=3, copies=m)
    e = np.concatenate(errors(r), axis=-1)[every // 2 :: every]
    nees = np.einsum("...i,...ij,...j->...", e, np.linalg.inv(r["cov"][every // 2 :: every]), e)
    k = nees.size
    lo, hi = chi2.ppf(0.025, 4 * k) / k, chi2.ppf(0.975, 4 * k) / k
    assert k == m * 12
    assert lo <= nees.mean() <= hi, (lo, nees.mean(), hi)


def test_ctrv_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(30)
    s = rng.normal(size=(8, 5)) * [10, 10, 10, 3, 1]
    s[:4, 4] = [0.0, 1e-7, 0.039, 0.041]  # straight, and both sides of the series switch
    eye = np.eye(5) * 1e-6
    num = np.stack([ctrv_fx(s + e, DT) - ctrv_fx(s - e, DT) for e in eye], axis=-1) / 2e-6
    np.testing.assert_allclose(ctrv_jacobian(s, DT), num, atol=1e-8)


def test_ctrv_is_exact_on_a_circle() -> None:
    """20 ticks of f from a point on a 25 m circle at 10 m/s stay on the circle."""
    s = np.array([[25.0, 0.0, 10.0, np.pi / 2, 10.0 / 25.0]])
    for _ in range(20):
        s = ctrv_fx(s, DT)
    assert np.hypot(s[0, 0], s[0, 1]) == pytest.approx(25.0, abs=1e-12)
    assert np.arctan2(s[0, 1], s[0, 0]) == pytest.approx(20 * DT * 10.0 / 25.0, abs=1e-12)


# --- robustness -------------------------------------------------------------------------


def test_dropout_degrades_gracefully() -> None:
    base = run(NoiseParams(**WIDE), seed=4, copies=20)
    lossy = run(NoiseParams(dropout=0.3, **WIDE), seed=4, copies=20)
    for a, b in zip(errors(base), errors(lossy), strict=True):
        assert rmse(b[SKIP:]) <= 1.5 * rmse(a[SKIP:])
    first = np.isfinite(lossy["z"][..., 0]).argmax(axis=0)  # first measured tick per copy
    tracked = np.arange(len(TRUTH))[:, None] >= first[None, :]
    assert np.isfinite(lossy["pos"][tracked]).all() and np.isfinite(lossy["cov"][tracked]).all()
    n = (len(TRUTH)) * 20  # Bernoulli(0.3) count within ±5σ
    assert abs(lossy["stats"]["dropouts"] - 0.3 * n) < 5 * np.sqrt(0.21 * n)
    assert lossy["stats"]["timeouts"] == 0


def test_nan_and_inf_never_enter_the_filter() -> None:
    def tamper(k: int, m: Measurements) -> Measurements:
        if k == 100:
            m.z[0, 1, 0] = np.nan
        if k == 200:
            m.z[0, 1, 2] = np.inf
        return m

    r = run(NoiseParams(**WIDE), seed=5, tamper=tamper)
    assert r["stats"]["nan_skipped"] == 2 and r["stats"]["resets"] == 0
    assert np.isfinite(r["pos"]).all() and np.isfinite(r["vel"]).all()
    assert np.isfinite(r["cov"]).all()


def test_outlier_is_gated_and_a_jump_resets_the_track() -> None:
    def tamper(k: int, m: Measurements) -> Measurements:
        if k == 60:  # one wild measurement
            m.z[0, 1, 0] += 30.0
        if k >= 300:  # the target "teleports": every later measurement is 40 m off
            m.z[0, 1, 1] += 40.0
        return m

    params = NoiseParams(**WIDE)
    r = run(params, seed=6, tamper=tamper)
    ep = np.linalg.norm(errors(r)[0][:, 0], axis=1)
    assert r["stats"]["gated"] == 1 + params.max_gated
    assert r["stats"]["resets"] == 1
    assert ep[60] < 1.0  # the outlier did not move the estimate
    reset_tick = 300 + params.max_gated - 1
    assert ep[reset_tick + 5 :].min() > 39.0  # now following the shifted measurements
    assert np.isfinite(r["cov"]).all()


@pytest.mark.parametrize("kind", ["ekf", "ukf", "kf"])
def test_car_at_rest_with_random_course_angle(kind: str) -> None:
    """At rest the simulator's heading atan2(vy, vx) is random; it must not gate or reset."""
    params = NoiseParams(filter=kind)
    rng = np.random.default_rng(31)
    sensor = Sensor(params, np.random.default_rng(32))
    bank = TrackerBank(params, ["obs", "car"], ["obs", "car"])
    err, z, speed = [], [], []
    for k in range(200):
        states = np.array([[0.0, 0, 0, 0], [10.0, 5.0, 0.0, rng.uniform(-np.pi, np.pi)]])
        m = sensor.measure(k * DT, states)
        est = bank.update(k * DT, m)["obs"]["car"]
        err.append(est.position - [10.0, 5.0])
        z.append(m.z[0, 1, :2] - [10.0, 5.0])
        speed.append(est.speed)
    assert bank.stats["resets"] == 0 and bank.stats["gated"] <= 2
    assert rmse(np.array(err)[SKIP:]) <= 0.5 * rmse(np.array(z)[SKIP:])
    assert np.sqrt(np.mean(np.square(speed[SKIP:]))) < params.speed_std


@pytest.mark.parametrize("backend", ["batched", "filterpy"])
@pytest.mark.parametrize("bad", [np.nan, -1.0])
def test_broken_covariance_is_reinitialised(backend: str, bad: float) -> None:
    """A non-finite or non-positive-definite covariance ⇒ reset, then a fresh track."""
    params = NoiseParams(**WIDE)
    sensor = Sensor(params, np.random.default_rng(7))
    bank = TrackerBank(params, ["a", "b"], ["a", "b"], backend=backend)
    states = np.array([[0.0, 0.0, 0.0, 0.0], [10.0, 0.0, 5.0, 0.0]])
    for k in range(40):
        t = k * DT
        states[1, 0] = 10.0 + 5.0 * t
        if k == 20:
            pair = bank._pair[("a", "b")]
            broken = np.eye(5) * bad
            bank.core.p[pair] = broken
            if backend == "filterpy":
                bank.core.filters[pair].P = broken
        est = bank.update(t, sensor.measure(t, states))
        if k >= 20:
            assert np.isfinite(est["a"]["b"].covariance).all()
    assert bank.stats["resets"] == 1
    assert abs(est["a"]["b"].position[0] - states[1, 0]) < 1.0


def test_track_is_dropped_after_leaving_range() -> None:
    params = NoiseParams(range=60.0)
    sensor = Sensor(params, np.random.default_rng(8))
    bank = TrackerBank(params, ["ego", "car"], ["ego", "car"])
    seen = []
    for k in range(120):  # the car drives away at 20 m/s: out of range after 3 s
        t = k * DT
        est = bank.update(t, sensor.measure(t, [[0, 0, 0, 0], [20.0 * t, 0.0, 20.0, 0.0]]))
        seen.append("car" in est["ego"])
    seen = np.array(seen)
    last = np.flatnonzero(seen)[-1] * DT
    assert 3.0 + params.track_timeout - DT <= last <= 3.0 + params.track_timeout + DT
    assert not seen[int(4.5 / DT) :].any() and bank.stats["timeouts"] == 2  # both ways


@pytest.mark.parametrize("kind", ["ekf", "ukf", "kf"])
def test_zero_noise_recovers_the_truth(kind: str) -> None:
    """With σ = 0 the R floor (1 cm, 1 cm/s, 1 mrad) makes the gain ≈ 1: estimates = truth."""
    params = NoiseParams(position_std=0, speed_std=0, heading_std=0, filter=kind, **WIDE)
    ep, ev = errors(run(params, seed=9))
    assert np.linalg.norm(ep[2:, 0], axis=1).max() < 0.01
    assert np.linalg.norm(ev[2:, 0], axis=1).max() < 0.05


# --- reproducibility and the two backends ---------------------------------------------


def test_same_seed_same_bytes() -> None:
    params = NoiseParams(dropout=0.2, **WIDE)
    a, b, c = run(params, 11, 3), run(params, 11, 3), run(params, 12, 3)
    for key in ("z", "pos", "vel", "cov"):
        assert a[key].tobytes() == b[key].tobytes()
    assert a["pos"].tobytes() != c["pos"].tobytes()


@pytest.mark.parametrize("kind", ["ekf", "ukf", "kf"])
def test_backends_agree(kind: str) -> None:
    def tamper(k: int, m: Measurements) -> Measurements:
        m.z[0, 1, 0] += 30.0 if k == 50 else 0.0  # gated
        m.z[0, 2, 1] = np.nan if k == 60 else m.z[0, 2, 1]  # skipped
        m.z[0, 3, :2] += 40.0 if 100 <= k < 110 else 0.0  # gated, then reset
        m.z[0, 4, 2] *= 0.02 if 200 <= k < 203 else 1.0  # "slow": per-row R (then gated)
        return m

    params = NoiseParams(filter=kind, dropout=0.3, **WIDE)
    fast = run(params, 13, 5, backend="batched", tamper=tamper)
    ref = run(params, 13, 5, backend="filterpy", tamper=tamper)
    assert fast["stats"] == ref["stats"] and fast["stats"]["resets"] >= 1
    for key in ("pos", "vel", "cov"):
        assert np.array_equal(np.isnan(fast[key]), np.isnan(ref[key]))
        np.testing.assert_allclose(fast[key], ref[key], rtol=0, atol=1e-9)


# --- smoothing for the learner, log columns ---------------------------------------------


@pytest.mark.parametrize("kind", ["ekf", "ukf", "kf"])
def test_smoother_aligns_velocity_with_the_next_interval(kind: str) -> None:
    """RTS forward differences estimate (p[k+1] − p[k])/Δt — what the control at t[k]
    produced — far better than the causal filter's velocity at t[k]."""
    params = NoiseParams(filter=kind, **WIDE)
    sensor = Sensor(params, np.random.default_rng(21))
    bank = TrackerBank(params, ["obs"], ["obs", "car"], history=len(TRUTH))
    states, pos, vel = np.zeros((2, 4)), [], []
    for k in range(len(TRUTH)):
        states[1] = TRUTH[k, :4]
        m = sensor.measure(k * DT, states).select([0], [0, 1])
        est = bank.update(k * DT, m)["obs"]["car"]
        pos.append(est.position)
        vel.append(est.velocity)
    sm = bank.smoothed("obs", "car")
    pos, vel = np.array(pos), np.array(vel)
    assert sm is not None and len(sm.t) == len(TRUTH)
    forward = np.diff(TRUTH[:, :2], axis=0) / DT
    causal = rmse((vel[:-1] - forward)[SKIP:])
    assert rmse((sm.forward_velocity - forward)[SKIP:]) < 0.6 * causal
    assert rmse((sm.position - TRUTH[:, :2])[SKIP:]) < 0.75 * rmse((pos - TRUTH[:, :2])[SKIP:])
    if kind != "kf":  # the shifted linear RTS ≈ filterpy's unscented RTS on the same data
        ref = unscented_rts(bank, ("obs", "car"), params)
        np.testing.assert_allclose(sm.position, ref.position, atol=0.01)
        np.testing.assert_allclose(sm.velocity, ref.velocity, atol=0.005)


def unscented_rts(bank: TrackerBank, pair: tuple[str, str], params: NoiseParams):
    """filterpy's ``UnscentedKalmanFilter.rts_smoother`` one step at a time (it applies one
    ``self.Q`` to every step; CTRV's Q depends on the heading)."""
    k = bank._pair[pair]
    t, x, p = (np.array([row[i][k] if i else row[0] for row in bank._history]) for i in (0, 3, 4))
    ukf, xs, ps = make_filterpy_ukf(), x.copy(), p.copy()
    for j in range(len(t) - 2, -1, -1):
        dt = t[j + 1] - t[j]
        ukf.Q = ctrv_process_noise(x[j, None, 3], dt, params)[0]
        xj, pj, _ = ukf.rts_smoother(np.stack([x[j], xs[j + 1]]), np.stack([p[j], ps[j + 1]]),
                                     dts=[dt, dt])  # fmt: skip
        xs[j], ps[j] = state_add(xj[0], 0.0), pj[0]
    pos, vel, cov = bank.model.report(xs, ps)
    return SmoothedTrack(t, pos, vel, cov)


def test_estimate_states_columns() -> None:
    params = NoiseParams()
    sensor = Sensor(params, np.random.default_rng(22))
    names = ["a", "b", "c"]
    bank = TrackerBank(params, names, names)
    states = np.array([[0.0, 0, 10, 0], [20.0, 5, 12, 0.1], [500.0, 0, 10, 0]])  # c: far
    est = bank.update(0.0, sensor.measure(0.0, states))
    cols = estimate_states(est["a"], names)
    assert np.isnan(cols["est_x"][[0, 2]]).all()  # itself and the car out of range
    e = est["a"]["b"]
    assert (cols["est_x"][1], cols["est_vy"][1]) == (e.position[0], e.velocity[1])
    assert cols["est_pos_var"][1] == pytest.approx(np.trace(e.covariance[:2, :2]))
    assert cols["est_pos_var"][1] == pytest.approx(2 * params.position_std**2)


# --- sensor and parameters --------------------------------------------------------------


def test_sensor_noise_statistics_and_status() -> None:
    params = NoiseParams(dropout=0.25, range=50.0)
    sensor = Sensor(params, np.random.default_rng(23))
    states = np.array([[0.0, 0, 10, 3.13], [30.0, 0, 12, -3.13], [80.0, 0, 5, 1.0]])
    zs = []
    for k in range(4000):
        m = sensor.measure(k * DT, states)
        assert (np.diag(m.status) == SELF).all()
        assert m.status[0, 2] == m.status[2, 0] == OUT_OF_RANGE  # 80 m apart, range 50 m
        zs.append(m.z[0, 1])
    zs = np.array(zs)
    kept = np.isfinite(zs[:, 0])
    assert abs(kept.mean() - 0.75) < 0.03
    err = zs[kept] - states[1]
    err[:, 3] = (err[:, 3] + np.pi) % (2 * np.pi) - np.pi  # heading noise across ±π
    np.testing.assert_allclose(err.std(axis=0), params.measurement_std, rtol=0.05)
    assert np.abs(zs[kept, 3]).max() <= np.pi


def test_sensor_rate_below_control_rate() -> None:
    sensor = Sensor(NoiseParams(rate=5.0), np.random.default_rng(24))
    states = np.array([[0.0, 0, 10, 0], [10.0, 0, 10, 0]])
    sampled = [sensor.measure(k * DT, states).status[0, 1] != NOT_SAMPLED for k in range(40)]
    assert np.flatnonzero(sampled).tolist() == list(range(0, 40, 4))


def test_dropout_does_not_reshuffle_the_noise() -> None:
    states = np.array([[0.0, 0, 10, 0], [10.0, 0, 10, 0], [20.0, 5, 8, 1]])
    a = Sensor(NoiseParams(), np.random.default_rng(25))
    b = Sensor(NoiseParams(dropout=0.5), np.random.default_rng(25))
    dropped = 0
    for k in range(50):
        za, mb = a.measure(k * DT, states).z, b.measure(k * DT, states)
        ok = mb.status == OK
        assert np.array_equal(za[ok], mb.z[ok])  # the kept measurements are the same bytes
        assert np.isnan(mb.z[~ok]).all()
        dropped += np.count_nonzero(mb.status == DROPPED)
    assert 100 < dropped < 200  # of 300 Bernoulli(0.5)


def test_motion_perturbation() -> None:
    draw = NoiseParams(motion_std=1.0).motion_perturbation(np.random.default_rng(26), 20000)
    assert draw.shape == (20000,) and abs(draw.std() - 1.0) < 0.02
    rng = np.random.default_rng(26)
    assert not NoiseParams().motion_perturbation(rng, 5).any()
    # the stream advanced by the same amount whatever σ_m, so later draws do not shift
    assert rng.standard_normal() == pytest.approx(np.random.default_rng(26).standard_normal(6)[-1])


@pytest.mark.parametrize(
    ("field", "value"),
    [("position_std", -0.1), ("heading_std", -1), ("dropout", 1.5), ("dropout", -0.1),
     ("filter", "foo"), ("rate", 0), ("range", -5), ("speed_std", float("nan"))],
)  # fmt: skip
def test_bad_noise_parameters_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ValidationError) as info:
        NoiseParams(**{field: value})
    assert info.value.errors()[0]["loc"] == (field,)


def test_unknown_noise_key_is_rejected() -> None:
    with pytest.raises(ValidationError) as info:
        NoiseParams(position_sdt=0.3)
    assert info.value.errors()[0]["loc"] == ("position_sdt",)


def test_gate_is_the_chi2_quantile():
    from scipy.stats import chi2

    from bullet_cbf.perception.filters import GATE

    assert GATE == pytest.approx(chi2.ppf(0.999, 4), rel=1e-15)
