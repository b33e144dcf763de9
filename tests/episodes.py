"""Helpers of the environment tests: whole episodes, and the ramp with the ego behind.

Imported by the test modules as ``episodes`` (pytest puts ``tests/`` on the path).
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable

import gymnasium as gym
import numpy as np

from bullet_cbf import scenario as scenario_mod
from bullet_cbf.paths import SCENARIOS_DIR

FULL_SPEED = np.array([1.0], dtype=np.float32)
"""The aggressive policy: always the top of the speed range."""

R_SAFE = scenario_mod.load("ramp_merge").spec.defaults.safety_radius
"""The ramp's safety radius [m]."""


def ego_behind_ramp():
    """The shipped ramp with the ego drawn 76–84 m before the merge (s1 stays at 58–66 m).

    On the shipped ramp both cars are drawn 58–66 m out, and a near-level draw is
    a conflict that a full-speed ego resolves only by emergency braking beside s1.
    Here the ego always starts behind (h > 0 at spawn, checked) and must yield.
    """
    data = tomllib.loads((SCENARIOS_DIR / "ramp_merge.toml").read_text())
    data["vehicles"][0]["start"] = {"distance_to_merge": [76.0, 84.0]}
    return scenario_mod.from_dict(data, "ramp_merge(ego 76-84 m)")


def run_episode(env: gym.Env, seed: int, policy: Callable[[int], np.ndarray]) -> list[tuple]:
    """Steps of one episode (obs, reward, terminated, truncated, info), reset included."""
    obs, info = env.reset(seed=seed)
    steps = [(obs, 0.0, False, False, info)]
    k = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(k))
        steps.append((obs, reward, terminated, truncated, info))
        k += 1
        if terminated or truncated:
            return steps
