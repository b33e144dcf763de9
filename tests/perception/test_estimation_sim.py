"""Estimation inside the simulator: the ego's trackers on the roundabout, default noise.

Truth comes from the car bodies; measurements are what the ego's sensor produced
that tick (``Simulation.last_measurements``); estimates are what its controller saw.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from bullet_cbf import scenario
from bullet_cbf.sim import Simulation

DURATION = 12.0
"""Simulated time per trial [s]."""


def _collect(sc: scenario.Scenario, seed: int) -> dict[str, np.ndarray]:
    """Per (tick, target): truth, raw measurement, estimate and covariance, ego's view."""
    out: dict[str, list] = {k: [] for k in ("t", "tgt", "true", "meas", "est", "cov")}

    def hook(sim: Simulation, tick) -> None:
        ego = sim.observer
        i = sim.ids.index(ego)
        m = sim.last_measurements
        for j, tgt in enumerate(sim.ids):
            est = sim.estimates[ego].get(tgt)
            if tgt == ego or est is None or not np.isfinite(m.z[i, j]).all():
                continue
            # truth at the measurement time: the sensor read the states of the tick start
            x, y, v, psi = sim._truth_at_measurement[j]
            out["t"].append(m.t)
            out["tgt"].append(j)
            out["true"].append([x, y, v * np.cos(psi), v * np.sin(psi)])
            out["meas"].append(m.z[i, j, :2])
            out["est"].append([*est.position, *est.velocity])
            out["cov"].append(est.covariance)

    with Simulation(sc, seed=seed, duration=DURATION) as sim:
        orig = sim._truth_array

        def truth_array():
            sim._truth_at_measurement = orig()
            return sim._truth_at_measurement

        sim._truth_array = truth_array
        sim.hooks.append(hook)
        sim.run()
    return {k: np.asarray(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def runs() -> list[dict[str, np.ndarray]]:
    sc = scenario.load("roundabout")
    return [_collect(sc, seed) for seed in (0, 1)]


def _settled(r: dict[str, np.ndarray]) -> np.ndarray:
    return r["t"] >= 1.0  # one second to converge after a track starts


def test_tracker_beats_raw_measurements_on_the_roundabout(runs):
    """Position RMSE ≤ 0.5 × raw; velocity RMSE ≤ ⅓ of finite-differenced measurements."""
    pos_est, pos_raw, vel_est, vel_fd = [], [], [], []
    for r in runs:
        ok = _settled(r)
        pos_est.append(r["est"][ok, :2] - r["true"][ok, :2])
        pos_raw.append(r["meas"][ok] - r["true"][ok, :2])
        vel_est.append(r["est"][ok, 2:] - r["true"][ok, 2:])
        # finite differences of consecutive measurements of the same target
        for j in np.unique(r["tgt"]):
            sel = (r["tgt"] == j) & ok
            t, z, vt = r["t"][sel], r["meas"][sel], r["true"][sel, 2:]
            step = np.isclose(np.diff(t), 0.05)
            fd = np.diff(z, axis=0) / 0.05
            vel_fd.append((fd - vt[1:])[step])
    rmse = lambda e: float(np.sqrt(np.mean(np.sum(np.vstack(e) ** 2, axis=1))))  # noqa: E731
    p_est, p_raw, v_est, v_fd = rmse(pos_est), rmse(pos_raw), rmse(vel_est), rmse(vel_fd)
    assert p_est <= 0.5 * p_raw, (p_est, p_raw)
    assert v_est <= v_fd / 3, (v_est, v_fd)


def test_average_nees_is_consistent_on_the_roundabout(runs):
    """Time-averaged NEES of (x, y, vx, vy), sampled every 2 s, inside the 95 % χ² bounds."""
    nees = []
    for r in runs:
        ok = _settled(r) & np.isclose(np.mod(r["t"] + 1e-9, 2.0), 0.0, atol=1e-6)
        err = r["est"][ok] - r["true"][ok]
        for e, c in zip(err, r["cov"][ok], strict=True):
            nees.append(float(e @ np.linalg.solve(c, e)))
    k = len(nees)
    assert k >= 30
    lo, hi = chi2.ppf(0.025, 4 * k) / k, chi2.ppf(0.975, 4 * k) / k
    assert lo <= np.mean(nees) <= hi, (np.mean(nees), lo, hi, k)
