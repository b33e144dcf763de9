"""HighwayEnv's kinematic ``roundabout-v0``, timed in the same process as our loop: the
reference real-time factor of ``bullet-cbf bench`` (optional: ``pip install
'bullet-cbf[bench]'``)."""

from __future__ import annotations

import time
import warnings
from typing import Any


def bench(seconds: float = 60.0, seed: int = 0) -> dict[str, Any]:
    """Real-time factor (simulated s per wall s) of ``roundabout-v0`` stepped with the
    IDLE meta-action for ``seconds`` of simulated time (resets not timed), or why not."""
    try:
        import gymnasium as gym
        import highway_env  # registers the ids
    except ImportError as exc:
        return {"missing": f"highway-env is not installed ({exc}); pip install 'bullet-cbf[bench]'"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "roundabout-v0 is out of date": it is the reference
        env = gym.make("roundabout-v0")
    cfg = env.unwrapped.config
    period = 1.0 / cfg["policy_frequency"]
    idle = env.unwrapped.action_type.actions_indexes["IDLE"]
    env.reset(seed=seed)
    simulated, wall, steps = 0.0, 0.0, 0
    while simulated < seconds:
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(idle)
        wall += time.perf_counter() - t0
        simulated += period
        steps += 1
        if terminated or truncated:
            env.reset(seed=seed + steps)
    vehicles = len(env.unwrapped.road.vehicles)
    env.close()
    return {
        "version": getattr(highway_env, "__version__", None),
        "env": "roundabout-v0",
        "simulation_frequency_hz": cfg["simulation_frequency"],
        "policy_frequency_hz": cfg["policy_frequency"],
        "vehicles": vehicles,
        "steps": steps,
        "simulated_s": simulated,
        "wall_s": wall,
        "real_time_factor": simulated / wall,
    }
