"""Cost of sensing + tracking per control tick: 8 cars, each tracking the other 7.

The cars drive a 25 m roundabout ring at 8–12 m/s (all within the 60 m range),
so every one of the 56 (observer, target) pairs is predicted and updated on every
tick.  Reported as medians over ticks, measured in one run; no assertions
(timings belong to ``bullet-cbf bench``, not to tests).
"""

from __future__ import annotations

import time

import numpy as np

from bullet_cbf.perception.estimation import TrackerBank
from bullet_cbf.perception.sensing import NoiseParams, Sensor

N_CARS = 8
"""Cars on the ring; each observes the other N_CARS − 1 [-]."""
RING_RADIUS = 25.0
"""Radius of the ring [m]."""
DT = 0.05
"""Control period [s]."""


def _ring_states(t: float) -> np.ndarray:
    """(N_CARS, 4) [x, y, speed, heading] of cars spread round the ring at time t [s]."""
    speed = 8.0 + 4.0 * np.arange(N_CARS) / (N_CARS - 1)
    phase = 2 * np.pi * np.arange(N_CARS) / N_CARS + speed / RING_RADIUS * t
    return np.stack(
        [
            RING_RADIUS * np.cos(phase),
            RING_RADIUS * np.sin(phase),
            speed,
            (phase + np.pi / 2 + np.pi) % (2 * np.pi) - np.pi,
        ],
        axis=1,
    )


def _time_backend(params: NoiseParams, backend: str, ticks: int, seed: int) -> dict:
    names = [f"car{k}" for k in range(N_CARS)]
    sensor = Sensor(params, np.random.default_rng(seed))
    bank = TrackerBank(params, names, names, backend=backend)
    sense_us, track_us = [], []
    estimates: dict = {}
    for k in range(ticks):
        t = k * DT
        states = _ring_states(t)
        t0 = time.perf_counter()
        m = sensor.measure(t, states)
        t1 = time.perf_counter()
        estimates = bank.update(t, m)
        t2 = time.perf_counter()
        sense_us.append((t1 - t0) * 1e6)
        track_us.append((t2 - t1) * 1e6)
    warm = ticks // 10  # skip the first ticks (track start, caches)
    return {
        "sensor_us": float(np.median(sense_us[warm:])),
        "tracker_us": float(np.median(track_us[warm:])),
        "total_us": float(np.median(np.add(sense_us, track_us)[warm:])),
        "tracks": sum(len(v) for v in estimates.values()),
    }


def bench(ticks: int = 200, seed: int = 0) -> dict:
    """Median µs per control tick for 8 observers × 7 targets: both backends, every model."""
    out: dict = {"observers": N_CARS, "targets_each": N_CARS - 1, "ticks": ticks}
    for kind in ("ekf", "ukf", "kf"):
        params = NoiseParams(filter=kind)
        batched = _time_backend(params, "batched", ticks, seed)
        reference = _time_backend(params, "filterpy", ticks, seed)
        out[kind] = {
            "batched": batched,
            "filterpy": reference,
            "speedup": reference["total_us"] / batched["total_us"],
        }
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(bench(), indent=2))
