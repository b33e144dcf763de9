"""ParallelScenarioEnv: every car can be an agent (a PettingZoo ``ParallelEnv``).

Any subset of a scenario's cars (``agents``, default all of them) is driven by
policies and the rest by their controllers, in one
:class:`~bullet_cbf.sim.Simulation` — the same loop, seats and encoding as the
gymnasium env (:mod:`bullet_cbf.envs.driven`, :mod:`bullet_cbf.envs.seats`)::

    from bullet_cbf.envs import parallel_env

    env = parallel_env("roundabout", agents=["ego", "s5"])
    observations, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)

* **Observation** per agent: its own odometry and *its own* sensor's and trackers'
  estimates of the others (``sim.estimates[agent]``), encoded as
  :mod:`bullet_cbf.envs.encoding` documents; the learning blocks (ᾱ, CMS) only for
  the scenario's observer, who runs the learner.  Spaces can differ between agents
  (a route without a merge point has no ``distance_to_merge``);
  ``feature_names(agent)`` names the entries.
* **Action**, **reward** terms, **termination** and **info** per agent: as the
  gymnasium env's (:mod:`bullet_cbf.envs.seats`); every other car, agent or not,
  counts in an agent's deviation term.  All agents still driving are truncated at
  the scenario duration or a scripted ``end_trial``.
* An agent that is done (collision, off road, goal) leaves ``agents``; its car
  stays in the world, driven from the next tick by the scenario's own controller
  for it.
* ``safety_filter=True`` (or a dict of :class:`~bullet_cbf.envs.safety.CbfCertifier`
  options) passes every agent's action through its own CBF-QP, reported in
  ``infos[agent]["safety_filter"]``.
* ``reset(seed=s)`` runs trial s of the scenario (same seed, same actions ⇒ the same
  observations); ``options`` take scenario fields as in the gymnasium env (bare or
  under ``"config"``); a key that is not a scenario field is ignored with a warning
  (PettingZoo's api test resets with ``options={"options": 1}``).

Needs ``pettingzoo`` (``pip install 'bullet-cbf[marl]'``).
"""

from __future__ import annotations

import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from gymnasium.utils import seeding
from numpy.typing import NDArray

try:
    from pettingzoo import ParallelEnv
except ImportError as exc:  # pragma: no cover - the extra is missing
    raise ImportError(
        "bullet_cbf.envs.multi needs pettingzoo: pip install 'bullet-cbf[marl]'"
    ) from exc

from bullet_cbf.envs.config import reset_config
from bullet_cbf.envs.driven import DrivenScenario, env_options, render_modes
from bullet_cbf.envs.safety import IDLE_REPORT, CbfCertifier
from bullet_cbf.scenario import Scenario


class ParallelScenarioEnv(ParallelEnv):
    """A scenario as a PettingZoo parallel environment; ``agents`` drive their cars."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": "bullet_cbf_parallel_v0",
        "render_modes": ["human", "rgb_array"],
        "render_fps": 20,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: str | Path | Scenario | None = None,
        *,
        agents: Sequence[str] | None = None,
        safety_filter: bool | Mapping[str, Any] = False,
        **options: Any,
    ) -> None:
        """``agents``: the driven cars (default: every car); ``safety_filter``: True or
        :class:`~bullet_cbf.envs.safety.CbfCertifier` options; ``options``: the fields
        of :class:`~bullet_cbf.envs.driven.EnvOptions`, as for the gymnasium env
        (``render_half_width`` defaults to 60 m here: the frame shows every agent)."""
        options.setdefault("render_half_width", 60.0)
        opts = env_options(type(self).__name__, options)
        self.driven = DrivenScenario(scenario, "all" if agents is None else agents, opts)
        # an env dropped without close() still releases its pybullet client
        weakref.finalize(self, self.driven.close)
        render_mode = opts.render_mode
        d = self.driven
        self.possible_agents: list[str] = list(d.vehicles)
        self.agents: list[str] = []
        self.observation_spaces = {a: d.encoders[a].space() for a in self.possible_agents}
        self.action_spaces = {a: d.seats[a].action_space for a in self.possible_agents}
        self.render_mode = render_mode
        self.render_size = int(opts.render_size)
        self.render_half_width = float(opts.render_half_width)
        rate = d.original.spec.physics.control_rate
        self.metadata = {**type(self).metadata, "render_modes": render_modes(), "render_fps": rate}
        self.certifiers: dict[str, CbfCertifier] = {}
        if safety_filter:
            opts = dict(safety_filter) if isinstance(safety_filter, Mapping) else {}
            for a in self.possible_agents:
                self.certifiers[a] = CbfCertifier(**opts)
                d.seats[a].speed_filter = self.certifiers[a].certify_action
        self._np_random: np.random.Generator | None = None

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def feature_names(self, agent: str) -> list[str]:
        """Name of every entry of ``agent``'s observation (:mod:`bullet_cbf.envs.encoding`)."""
        return list(self.driven.encoders[agent].names)

    @property
    def sim(self):
        """The running :class:`~bullet_cbf.sim.Simulation` (None before reset / after close)."""
        return self.driven.sim

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, NDArray[np.float32]], dict[str, dict[str, Any]]]:
        if seed is not None or self._np_random is None:
            self._np_random, _ = seeding.np_random(seed)
        cfg = reset_config(options, self.driven.original.source, strict=False)
        trial = int(seed) if seed is not None else int(self._np_random.integers(2**31 - 1))
        self.driven.reset(trial, cfg)
        self.agents = list(self.possible_agents)
        if self.render_mode is not None:
            self.driven.colour()
        if self.render_mode == "human":
            self.render()
        d = self.driven
        return {a: d.observe(a) for a in self.agents}, {a: d.seats[a].info() for a in self.agents}

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if self.sim is None:
            raise ResetNeeded("call reset() before step()")
        if not self.agents:
            raise ResetNeeded("every agent is done: call reset()")
        live = list(self.agents)
        missing = [a for a in live if a not in actions]
        extra = [a for a in actions if a not in live]
        if missing or extra:
            raise ValueError(
                f"actions: one per live agent ({', '.join(live)}); "
                + (f"none for {missing}" if missing else f"{extra} are not live agents")
            )
        d = self.driven
        tick = d.step({a: actions[a] for a in live})
        observations, rewards, terminations, truncations, infos = {}, {}, {}, {}, {}
        for a in live:
            seat = d.seats[a]
            reward, terminated, terms = seat.settle(tick)
            rewards[a] = reward
            terminations[a] = bool(terminated)
            truncations[a] = bool(not terminated and tick.done)
            info = seat.info()
            info["reward_terms"] = terms
            info.update(seat.cost_info())
            info["agent_in_control"] = seat.in_control
            if self.certifiers:
                info["safety_filter"] = dict(seat.filter_report or IDLE_REPORT)
            infos[a] = info
            observations[a] = d.observe(a)
        for a in live:
            if terminations[a] or truncations[a]:
                self.agents.remove(a)
                if not tick.done:
                    d.release(a)
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def _centre(self) -> tuple[float, float]:
        cars = self.agents or self.possible_agents
        xy = np.array([(self.sim.agents[a].state.x, self.sim.agents[a].state.y) for a in cars])
        return float(xy[:, 0].mean()), float(xy[:, 1].mean())

    def render(self) -> NDArray[np.uint8] | None:
        """``rgb_array``: a top-down frame centred on the agents still driving."""
        if self.render_mode is None:
            from gymnasium import logger

            logger.warn("render() without a render_mode: make the env with render_mode=...")
            return None
        if self.sim is None or self.sim.world is None:
            raise ResetNeeded("call reset() before render()")
        centre = self._centre()
        if self.render_mode == "rgb_array":
            return self.driven.frame(centre, self.render_half_width, self.render_size)
        self.driven.gui_camera(centre, np.pi / 2, self.render_half_width)
        return None

    def close(self) -> None:
        """Release the pybullet client (the env can be reset again afterwards)."""
        self.driven.close()
        self.agents = []


def parallel_env(
    scenario: str | Path | Scenario | None = None, **kwargs: Any
) -> ParallelScenarioEnv:
    """PettingZoo's conventional constructor: ``parallel_env("roundabout", agents=[...])``."""
    return ParallelScenarioEnv(scenario, **kwargs)
