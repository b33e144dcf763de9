"""Environment throughput for ``bullet-cbf bench``: env steps per second with random actions.

For ``RampMerge-v0`` and ``Roundabout-v0``: one env stepped in this process (reset
time reported apart, episodes restarted as they end), and gymnasium's
``AsyncVectorEnv`` with 2 worker processes (steps of both workers counted; worker
start-up and the first reset excluded).  One env step = one control tick (0.05 s
simulated), so ``simulated_s_per_wall_s`` = steps/s × 0.05.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

ENV_IDS = ("bullet_cbf/RampMerge-v0", "bullet_cbf/Roundabout-v0")


def _one_env(env_id: str, steps: int) -> dict[str, Any]:
    import gymnasium as gym

    import bullet_cbf  # noqa: F401  (registers the ids)

    env = gym.make(env_id)
    env.action_space.seed(0)
    resets = []
    t0 = time.perf_counter()
    env.reset(seed=0)
    resets.append(time.perf_counter() - t0)
    stepping = 0.0
    for _ in range(steps):
        action = env.action_space.sample()
        t1 = time.perf_counter()
        *_, terminated, truncated, _ = env.step(action)
        stepping += time.perf_counter() - t1
        if terminated or truncated:
            t2 = time.perf_counter()
            env.reset()
            resets.append(time.perf_counter() - t2)
    dt = env.unwrapped.sim.dt
    env.close()
    return {
        "steps": steps,
        "steps_per_s": steps / stepping,
        "simulated_s_per_wall_s": steps * dt / stepping,
        "reset_s": float(np.mean(resets)),
        "resets": len(resets),
    }


def _make(env_id: str):
    import gymnasium as gym

    import bullet_cbf  # noqa: F401

    return gym.make(env_id)


def _async(env_id: str, steps: int, workers: int = 2) -> dict[str, Any]:
    import functools

    import gymnasium as gym

    vec = gym.vector.AsyncVectorEnv(
        [functools.partial(_make, env_id) for _ in range(workers)], context="spawn"
    )
    vec.action_space.seed(0)
    vec.reset(seed=0)
    n = max(1, steps // workers)
    t0 = time.perf_counter()
    for _ in range(n):
        vec.step(vec.action_space.sample())  # episodes restart on their own (autoreset)
    wall = time.perf_counter() - t0
    vec.close()
    return {"workers": workers, "steps": n * workers, "steps_per_s": n * workers / wall}


def bench(quick: bool = False) -> dict[str, Any]:
    """Steps/s of each id, one env and an async vector env of 2 workers."""
    steps = 200 if quick else 1000
    out: dict[str, Any] = {}
    for env_id in ENV_IDS:
        one = _one_env(env_id, steps)
        two = _async(env_id, steps)
        two["speedup_over_one_env"] = two["steps_per_s"] / one["steps_per_s"]
        out[env_id.split("/")[1]] = {"one_env": one, "async_vector_env": two}
    return out
