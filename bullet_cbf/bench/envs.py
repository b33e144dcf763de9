"""Environment throughput for ``bullet-cbf bench``: env steps per second with random actions.

For ``RampMerge-v0`` and ``Roundabout-v0``, all in steady state and counted the same way
(wall time over every step, the resets of the episodes that end inside the window
included, after a warm-up of :data:`WARMUP_STEPS` steps per env that is not timed):

* ``one_env`` — one env stepped in this process (``step_only_per_s`` leaves the resets
  out, as this bench did before issue 28; ``reset_s`` is the mean reset);
* ``async_1`` / ``async_2`` — :func:`bullet_cbf.envs.vector.async_vector_env` with 1 and
  2 single-threaded worker processes (steps of all workers counted);
* ``async_2_default_threads`` — gymnasium's ``AsyncVectorEnv`` with 2 workers as a user
  builds it, the BLAS / OpenMP pools at their defaults (what the bench measured before);
* ``startup_s`` — spawning the workers, importing the simulator in them and the first
  reset (numba kernels from the disk cache, pybullet bodies), apart;
* ``independent_2`` — two one-envs, each in its own process, stepped at the same time
  with no vector env between them: what the two cores give when nothing waits in
  lockstep (``independent_2_over_one_env``).

Ratios: ``async_2_over_one_env`` (target ≥ 1.7 on 2 idle cores) and
``async_2_over_async_1``.  CPU time per step (``cpu_ms_per_step``, a worker's
``worker_cpu_ms_per_step``) and the share of a core each process got (``cpu_share``,
``worker_cpu_share``) say why a ratio falls short: a worker that costs the one env's CPU
per step but gets half a core is waiting for a core, not doing extra work.  Another job
on the machine takes cores from the workers, so ``load_average`` (1 min, before and
after) is reported beside them.  One env step = one control tick (0.05 s simulated), so
``simulated_s_per_wall_s`` = steps/s × 0.05.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

import gymnasium as gym
import numpy as np

ENV_IDS = ("bullet_cbf/RampMerge-v0", "bullet_cbf/Roundabout-v0")
WARMUP_STEPS = 100
"""Steps per env before a measurement, not counted in it (the first CMS window loads
scipy's kernels in each process, once); their rate is ``warmup_steps_per_s``."""


class _Clocked(gym.Wrapper):
    """An env whose process's CPU clock a vector env reads: ``vec.call("cpu_seconds")``."""

    def cpu_seconds(self) -> float:
        return time.process_time()


def _clocked(make):
    return _Clocked(make())


def _one_env(env_id: str, steps: int) -> dict[str, Any]:
    import bullet_cbf  # noqa: F401  (registers the ids)

    env = gym.make(env_id)
    env.action_space.seed(0)
    env.reset(seed=0)
    t = time.perf_counter()
    for _ in range(WARMUP_STEPS):
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    warm = WARMUP_STEPS / (time.perf_counter() - t)
    resets, stepping = [], 0.0
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        action = env.action_space.sample()
        t1 = time.perf_counter()
        *_, terminated, truncated, _ = env.step(action)
        stepping += time.perf_counter() - t1
        if terminated or truncated:
            t2 = time.perf_counter()
            env.reset()
            resets.append(time.perf_counter() - t2)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    dt = env.unwrapped.sim.dt
    env.close()
    return {
        "steps": steps,
        "steps_per_s": steps / wall,
        "cpu_ms_per_step": 1e3 * cpu / steps,
        "cpu_share": cpu / wall,
        "warmup_steps_per_s": warm,
        "step_only_per_s": steps / stepping,
        "simulated_s_per_wall_s": steps * dt / wall,
        "reset_s": float(np.mean(resets)) if resets else None,
        "resets": len(resets),
    }


def _make(env_id: str):
    import bullet_cbf  # noqa: F401

    return gym.make(env_id)


def _async(env_id: str, steps: int, workers: int, single_threaded: bool = True) -> dict:
    import functools

    from bullet_cbf.envs.vector import single_threaded as factory

    t0 = time.perf_counter()
    if single_threaded:
        fns = [functools.partial(_clocked, factory(env_id)) for _ in range(workers)]
    else:
        fns = [functools.partial(_clocked, functools.partial(_make, env_id))] * workers
    vec = gym.vector.AsyncVectorEnv(fns, context="spawn")
    vec.action_space.seed(0)
    vec.reset(seed=0)
    startup = time.perf_counter() - t0
    t = time.perf_counter()
    for _ in range(WARMUP_STEPS):
        vec.step(vec.action_space.sample())  # episodes restart on their own (autoreset)
    warm = WARMUP_STEPS * workers / (time.perf_counter() - t)
    n = max(1, steps // workers)
    w0 = vec.call("cpu_seconds")
    t1, c1 = time.perf_counter(), time.process_time()
    for _ in range(n):
        vec.step(vec.action_space.sample())
    wall, parent = time.perf_counter() - t1, time.process_time() - c1
    w1 = vec.call("cpu_seconds")
    vec.close()
    cpu = [b - a for a, b in zip(w0, w1, strict=True)]
    return {
        "workers": workers,
        "steps": n * workers,
        "steps_per_s": n * workers / wall,
        "startup_s": startup,
        "warmup_steps_per_s": warm,
        # CPU time per step in a worker, and the share of a core each worker got: a
        # worker below 1 waited for a core (another job) or for the parent (IPC)
        "worker_cpu_ms_per_step": 1e3 * float(np.mean(cpu)) / n,
        "worker_cpu_share": [c / wall for c in cpu],
        "parent_cpu_ms_per_step": 1e3 * parent / n,
    }


def _independent(env_id: str, steps: int, processes: int = 2) -> dict[str, Any]:
    """``processes`` one-envs in as many spawned processes at once (each as :func:`_one_env`,
    after its own warm-up): their steps/s summed, and each one's share of a core (≈ 1
    when they ran side by side on idle cores)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(processes, mp_context=mp.get_context("spawn")) as pool:
        runs = list(pool.map(_one_env, [env_id] * processes, [steps] * processes))
    return {
        "processes": processes,
        "steps_per_s": sum(r["steps_per_s"] for r in runs),
        "each_steps_per_s": [r["steps_per_s"] for r in runs],
        "cpu_share": [r["cpu_share"] for r in runs],
    }


def bench(quick: bool = False) -> dict[str, Any]:
    """Steps/s of each id: one env, and async vector envs of 1 and 2 workers."""
    steps = 300 if quick else 1500
    out: dict[str, Any] = {"cpus": os.cpu_count(), "load_average_before": os.getloadavg()[0]}
    for env_id in ENV_IDS:
        # one env measured before and after the vector envs: a change of load hits both
        one = [_one_env(env_id, steps)]
        a1 = _async(env_id, steps, 1)
        a2 = _async(env_id, steps, 2)
        a2_default = _async(env_id, steps, 2, single_threaded=False)
        free = _independent(env_id, steps)
        one.append(_one_env(env_id, steps))
        ref = statistics.mean(o["steps_per_s"] for o in one)
        out[env_id.split("/")[1]] = {
            "one_env": one[0] | {"steps_per_s_repeat": one[1]["steps_per_s"]},
            "async_1": a1,
            "async_2": a2,
            "async_2_default_threads": a2_default,
            "independent_2": free,
            "startup_s": {"async_1": a1["startup_s"], "async_2": a2["startup_s"]},
            "async_2_over_one_env": a2["steps_per_s"] / ref,
            "async_2_default_threads_over_one_env": a2_default["steps_per_s"] / ref,
            "async_2_over_async_1": a2["steps_per_s"] / a1["steps_per_s"],
            "async_1_over_one_env": a1["steps_per_s"] / ref,
            "independent_2_over_one_env": free["steps_per_s"] / ref,
        }
    out["load_average_after"] = os.getloadavg()[0]
    return out
