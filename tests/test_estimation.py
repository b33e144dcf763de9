"""Sensing and tracking on a synthetic car-like trajectory (no pybullet).

Truth: 4 s straight at 20 m/s, braking at 8 m/s² to 10 m/s, a 1 s clothoid into a
25 m-radius circle driven at 10 ± 2.5 m/s (yaw rate up to 0.5 rad/s, heading
crossing ±π), a clothoid out, and acceleration back to 20 m/s.  Several
independent copies of the target are watched by one parked observer in the same
tick, so one bank update serves a whole Monte-Carlo batch.
"""

from __future__ import annotations

import numpy as np

from bullet_cbf.estimation import TrackerBank
from bullet_cbf.sensing import NoiseParams, Sensor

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
    tf = np.arange(int(round(DURATION / dt)) * fine + 1) * (dt / fine)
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
