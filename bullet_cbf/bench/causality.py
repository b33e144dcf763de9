"""Timings of the CMS causality module, as ratios measured in one run.

Closed-form leave-one-out (one Cholesky factorisation) against retraining the RBF
network n times, and the online cost per control tick of scoring seven
neighbours over a 30-tick window.  No assertions: benchmarks are not tests.
Run ``python -m bullet_cbf.bench.causality`` for one JSON object.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable

import numpy as np

from bullet_cbf.causality import (
    CausalityMonitor,
    cms_index,
    cms_index_batch,
    cms_index_bruteforce,
)

PAIRS = 7
"""Neighbours scored per tick (the paper's 7-car roundabout)."""
WINDOW = 30
"""CMS window [ticks] (1.5 s at 20 Hz)."""
TICKS = 2000
"""Online ticks timed for the median and p99."""


def _seconds(fn: Callable[[], object], reps: int, budget: float) -> tuple[float, float]:
    """(best, median) wall time [s] of fn over up to `reps` runs, stopping once `budget` s
    is spent.  The best is the one to compare across runs of a shared machine: load only
    ever adds time."""
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < reps and (not times or time.perf_counter() - start < budget):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times))


def _stream(ticks: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(u [m/s], h [-] of PAIRS neighbours): a braking target among passing cars."""
    rng = np.random.default_rng(seed)
    t = np.arange(ticks) * 0.05
    phase = rng.uniform(0.0, 2.0 * np.pi, PAIRS)[:, None]
    h = 2.0 + 1.8 * np.sin(0.2 * t + phase) + rng.normal(0.0, 0.02, (PAIRS, ticks))
    u = 20.0 - 8.0 * np.clip(1.0 - h.min(axis=0), 0.0, None) + rng.normal(0.0, 0.1, ticks)
    return u, h


def _loo_speedup(n: int, seed: int) -> dict[str, float]:
    """Closed form against retraining on n delay vectors: best-of-N times and their ratio."""
    rng = np.random.default_rng(seed)
    source, target = rng.normal(size=(2, n + 2))  # n delay vectors with E = 3
    closed, closed_median = _seconds(lambda: cms_index(source, target), reps=50, budget=2.0)
    brute, _ = _seconds(lambda: cms_index_bruteforce(source, target), reps=3, budget=10.0)
    r_closed = cms_index(source, target)
    r_brute = cms_index_bruteforce(source, target)
    return {
        f"closed_form_n{n}_s": closed,
        f"closed_form_n{n}_median_s": closed_median,
        f"bruteforce_n{n}_s": brute,
        f"speedup_n{n}": brute / closed,
        f"rel_diff_n{n}": abs(r_closed - r_brute) / r_brute,
    }


def _per_tick_us(step: Callable[[int], object], ticks: int) -> tuple[float, float]:
    times = np.empty(ticks)
    for k in range(ticks):
        t0 = time.perf_counter()
        step(k)
        times[k] = time.perf_counter() - t0
    return float(np.median(times) * 1e6), float(np.percentile(times, 99) * 1e6)


def bench() -> dict:
    """One run of all CMS timings; keys end in _s [s], _us [µs] or are ratios [-].

    ``closed_form_n*_s``, ``bruteforce_n*_s`` and ``speedup_n*`` are best-of-N (50 closed-form
    calls within 2 s, up to 3 retrainings within 10 s); ``*_median_*`` are medians."""
    out: dict = {
        "blas_threads_env": os.environ.get("OPENBLAS_NUM_THREADS")
        or os.environ.get("OMP_NUM_THREADS"),
        "cpu_count": os.cpu_count(),
    }
    cms_index(*np.random.default_rng(3).normal(size=(2, 30)))  # warm-up: loads the kernels
    for n, seed in ((100, 0), (200, 3), (400, 1)):
        out.update(_loo_speedup(n, seed))

    u, h = _stream(TICKS + WINDOW, seed=2)
    cms_index_batch(h[:, :WINDOW], u[:WINDOW])  # warm-up (imports, LAPACK workspaces)
    med, p99 = _per_tick_us(
        lambda k: cms_index_batch(h[:, k : k + WINDOW], u[k : k + WINDOW]), TICKS
    )
    out["batch_7x30_median_us"] = med
    out["batch_7x30_p99_us"] = p99

    names = [f"s{i}" for i in range(PAIRS)]
    monitor = CausalityMonitor("target", names, window=WINDOW)
    for k in range(WINDOW):
        monitor.update(k * 0.05, u[k], dict(zip(names, h[:, k], strict=True)))
    med, p99 = _per_tick_us(
        lambda k: monitor.update(
            (k + WINDOW) * 0.05, u[k + WINDOW], dict(zip(names, h[:, k + WINDOW], strict=True))
        ),
        TICKS,
    )
    out["monitor_7x30_median_us"] = med
    out["monitor_7x30_p99_us"] = p99
    return out


if __name__ == "__main__":
    print(json.dumps(bench(), indent=2))
