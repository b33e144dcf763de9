"""Gymnasium environments over the one steppable :class:`~bullet_cbf.sim.Simulation`.

Importing :mod:`bullet_cbf` registers the ids (this module imports only gymnasium;
the simulator is imported when an environment is made):

=============================  =============================================
``bullet_cbf/RampMerge-v0``    the shipped ``ramp_merge`` scenario
``bullet_cbf/Roundabout-v0``   the shipped ``roundabout`` scenario
``bullet_cbf/RampMergeCautious-v0``
                               the shipped ``ramp_merge_cautious`` scenario
                               (a cautious main-lane car: the efficiency env)
``bullet_cbf/Scenario-v0``     any scenario: ``scenario=`` a path, a shipped
                               name, or a :class:`~bullet_cbf.scenario.Scenario`
=============================  =============================================

    import gymnasium as gym
    import bullet_cbf  # registers the ids
    from bullet_cbf.envs import CbfSafetyFilter

    env = CbfSafetyFilter(gym.make("bullet_cbf/RampMerge-v0"))
    obs, info = env.reset(seed=3)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

The modules: :mod:`~bullet_cbf.envs.driving` (``ScenarioEnv``, the agent drives the
ego), :mod:`~bullet_cbf.envs.multi` (``ParallelScenarioEnv``, a PettingZoo env in which
any set of cars are agents; needs ``pettingzoo``), :mod:`~bullet_cbf.envs.seats` (the
action, reward, termination and info of a driven car), :mod:`~bullet_cbf.envs.encoding`
(the observation vector, its features and ranges), :mod:`~bullet_cbf.envs.config`
(``config=`` and ``reset(options=...)`` as scenario fields),
:mod:`~bullet_cbf.envs.safety` (the CBF safety filter) and
:mod:`~bullet_cbf.envs.driven` (what the two envs share).
"""

from __future__ import annotations

from typing import Any

import gymnasium

ENTRY_POINT = "bullet_cbf.envs.driving:ScenarioEnv"

ENV_IDS: dict[str, dict[str, Any]] = {
    "bullet_cbf/RampMerge-v0": {"scenario": "ramp_merge"},
    "bullet_cbf/Roundabout-v0": {"scenario": "roundabout"},
    "bullet_cbf/RampMergeCautious-v0": {"scenario": "ramp_merge_cautious"},
    "bullet_cbf/Scenario-v0": {},
}
"""Registered ids → their default constructor kwargs."""

__all__ = [
    "ENV_IDS",
    "CbfCertifier",
    "CbfSafetyFilter",
    "ParallelScenarioEnv",
    "ScenarioEnv",
    "parallel_env",
    "register_envs",
]

_LAZY = {
    "ScenarioEnv": "bullet_cbf.envs.driving",
    "CbfSafetyFilter": "bullet_cbf.envs.safety",
    "CbfCertifier": "bullet_cbf.envs.safety",
    "ParallelScenarioEnv": "bullet_cbf.envs.multi",
    "parallel_env": "bullet_cbf.envs.multi",
}
"""Public names → their modules, imported on first use."""


def register_envs() -> None:
    """Register :data:`ENV_IDS` with gymnasium (idempotent: a re-import does not warn)."""
    for env_id, kwargs in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            # No max_episode_steps: the env truncates itself at the scenario duration
            # (pass max_episode_steps to gymnasium.make for a shorter limit).
            gymnasium.register(id=env_id, entry_point=ENTRY_POINT, kwargs=dict(kwargs))


def __getattr__(name: str) -> Any:
    # Lazy: `import bullet_cbf` must not pull in pybullet and CasADi (nor pettingzoo).
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


register_envs()
