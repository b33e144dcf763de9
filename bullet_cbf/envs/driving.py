"""ScenarioEnv: the agent drives the ego of a scenario; one env step = one control tick.

A thin layer over :class:`~bullet_cbf.sim.Simulation` (no second run loop): the
ego's controller slot holds an :class:`~bullet_cbf.envs.seats.AgentDriver` that
hands the simulation the agent's desired speed inside ``Simulation.step()``,
exactly where the scenario's own ego controller would have decided.  Every other
car runs its configured controller; sensing, motion noise, the low level, physics
and the metrics are the simulation's.
"""

from __future__ import annotations

import weakref
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec
from numpy.typing import NDArray

from bullet_cbf.envs.config import reset_config
from bullet_cbf.envs.driven import DrivenScenario, env_options, render_modes
from bullet_cbf.envs.seats import DRIVER_SPEC, AgentDriver
from bullet_cbf.scenario import Scenario

__all__ = ["DRIVER_SPEC", "AgentDriver", "ScenarioEnv"]


class ScenarioEnv(gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """A scenario as a Gymnasium environment; the agent drives the ego.

    The ego is the scenario's observer (``[learning] observer``, default its first
    vehicle).  One step is one control tick (``1/control_rate``, 0.05 s shipped).

    **Action**: Box(−1, 1, (1,)); ``action="speed"`` (default) maps it onto a desired
    speed in [0, speed_max], ``action="accel"`` onto a desired acceleration
    (:mod:`bullet_cbf.envs.seats`); ``speed_to_action`` converts a speed [m/s].

    **Observation**: a float32 Box, by default normalised so that every entry lies in
    [−1, 1] (``normalize=False``: raw units), laid out and scaled as
    :mod:`bullet_cbf.envs.encoding` documents (``layout`` maps block names to slices,
    ``feature_names`` names every entry): the ego's state, K estimated neighbours
    (ego frame, nearest first; K = ``neighbours``, default every other car), their
    mask, and with a ``[learning]`` target its learned ᾱ and the CMS indices.

    **Configuration**: ``config`` holds scenario fields (α, noise, duration, the
    others' controllers, events, ...), merged into the scenario and validated by its
    schema (:mod:`bullet_cbf.envs.config`); ``reset(options=...)`` takes the same
    fields (bare, or HighwayEnv's ``{"config": {...}}``) for that episode only, as
    long as they leave the spaces unchanged.  ``controllers`` ({id: spec}) and
    ``duration`` [s] are shorthands kept from before.

    **Reward, termination, info**: :mod:`bullet_cbf.envs.seats` (the weights are
    constructor kwargs).  **Truncation**: the scenario duration (or ``duration``) or
    a scripted ``end_trial`` event; pass ``max_episode_steps`` to ``gymnasium.make``
    for a shorter limit.

    **Seeding**: ``reset(seed=s)`` runs trial s of the scenario, the same trial as
    ``bullet-cbf run SCENARIO --seed s`` apart from the ego's driver; same seed and
    same actions ⇒ byte-identical observations.  ``reset()`` without a seed draws
    the trial from the env's ``np_random``.

    **Rendering**: ``"rgb_array"`` → a ``render_size``² top-down TinyRenderer frame
    centred on the ego, ``render_half_width`` m each side (ego blue, target
    yellow); ``"human"`` → the pybullet GUI (needs a display: it is declared in
    ``metadata["render_modes"]`` only where one opens), camera on the ego, paced to
    real time.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "render_fps": 20}

    def __init__(self, scenario: str | Path | Scenario | None = None, **options: Any) -> None:
        """``scenario``: a file, a shipped name or a Scenario; ``options``: the fields of
        :class:`~bullet_cbf.envs.driven.EnvOptions` (``config``, ``render_mode``,
        ``action``, ``neighbours``, ``normalize``, ``controllers``, ``duration``,
        ``merge_clip``, the reward weights, ``render_size``, ``render_half_width``)."""
        opts = env_options(type(self).__name__, options)
        self.driven = DrivenScenario(scenario, None, opts)
        # an env dropped without close() still releases its pybullet client
        weakref.finalize(self, self.driven.close)
        self._ended = False
        d = self.driven
        self.ego = d.observer
        """Id of the car the agent drives."""
        self.seat = d.seats[self.ego]
        self.scenario = d.scenario
        self.target = d.target
        self.encoder = d.encoders[self.ego]
        self.layout = self.encoder.layout
        """Block name → slice of the observation vector (see :mod:`bullet_cbf.envs.encoding`)."""
        self.feature_names = list(self.encoder.names)
        self.observation_space = self.encoder.space()
        self.action_space = self.seat.action_space
        self.action_mode = opts.action
        self.speed_max = d.speed_max
        self.accel_range = self.seat.accel_range
        self.weights = d.weights
        self.render_mode = opts.render_mode
        self.render_size = int(opts.render_size)
        self.render_half_width = float(opts.render_half_width)
        rate = d.original.spec.physics.control_rate
        self.metadata = {"render_modes": render_modes(), "render_fps": rate}
        # A spec even when constructed directly (gymnasium.make replaces it with its
        # own): gymnasium's checker remakes the env from it in every render mode.
        kwargs = {k: v for k, v in opts.kwargs().items() if k != "render_mode"}
        self.spec = EnvSpec(
            "bullet_cbf/Scenario-v0",
            entry_point="bullet_cbf.envs.driving:ScenarioEnv",
            kwargs={"scenario": scenario, **kwargs},
        )

    @property
    def sim(self):
        """The running :class:`~bullet_cbf.sim.Simulation` (None before reset / after close)."""
        return self.driven.sim

    @property
    def client(self) -> int | None:
        """The simulation's pybullet client id (None before reset / after close)."""
        return self.driven.client

    def speed_to_action(self, speed: float) -> NDArray[np.float32]:
        """The speed-mode action for a desired speed [m/s]."""
        return self.seat.speed_to_action(speed)

    # -- gymnasium API -------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        cfg = reset_config(options, self.driven.original.source, strict=True)
        trial = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        sim = self.driven.reset(trial, cfg)
        self._ended = False
        assert sim.observer == self.ego
        if self.render_mode is not None:
            self.driven.colour()
        if self.render_mode == "human":
            self.render()
        return self.driven.observe(self.ego), self.seat.info()

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        if self.sim is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        if self._ended:  # as the PettingZoo env: no step past the end of an episode
            raise gym.error.ResetNeeded(
                "the episode has ended (terminated or truncated): call reset()"
            )
        tick = self.driven.step({self.ego: action})
        reward, terminated, terms = self.seat.settle(tick)
        # tick.done: the duration, or a scripted end_trial event (sim.log.stop_reason)
        truncated = not terminated and tick.done
        self._ended = bool(terminated or truncated)
        if self.render_mode == "human":
            self.render()
        info = self.seat.info()
        info["reward_terms"] = terms
        info.update(self.seat.cost_info())
        # False when a scripted event drives the ego (set_speed / brake / set_controller)
        info["agent_in_control"] = self.seat.in_control
        return self.driven.observe(self.ego), reward, bool(terminated), bool(truncated), info

    def render(self) -> NDArray[np.uint8] | None:
        if self.render_mode is None:
            gym.logger.warn("render() without a render_mode: make the env with render_mode=...")
            return None
        if self.sim is None or self.sim.world is None:
            raise gym.error.ResetNeeded("call reset() before render()")
        st = self.sim.agents[self.ego].state
        if self.render_mode == "rgb_array":
            return self.driven.frame((st.x, st.y), self.render_half_width, self.render_size)
        self.driven.gui_camera((st.x, st.y), st.yaw, self.render_half_width)
        return None

    def close(self) -> None:
        """Release the pybullet client (the env can be reset again afterwards)."""
        self.driven.close()
        super().close()
