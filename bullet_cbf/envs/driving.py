"""ScenarioEnv: the agent drives the ego of a scenario; one env step = one control tick.

A thin layer over :class:`~bullet_cbf.sim.Simulation` (no second run loop): the
ego's controller slot holds an :class:`AgentDriver` that hands the simulation the
agent's desired speed inside ``Simulation.step()``, exactly where the scenario's
own ego controller would have decided.  Every other car runs its configured
controller; sensing, motion noise, the low level, physics and the metrics are
the simulation's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bullet_cbf import control
from bullet_cbf.control import Controller, Decision
from bullet_cbf.envs.encoding import ObservationEncoder
from bullet_cbf.observation import Observation
from bullet_cbf.perception.sensing import NoiseParams
from bullet_cbf.scenario import Scenario, ScenarioError, load
from bullet_cbf.sim import Simulation
from bullet_cbf.world import render
from bullet_cbf.world.lowlevel import LowLevelParams

DRIVER_SPEC = "bullet_cbf.envs.driving:AgentDriver"
"""Controller spec put in the ego's seat (it shows in ``summary()['controllers']``)."""

SpeedFilter = Callable[[Observation, float], Decision]
"""(the ego's observation this tick, desired speed [m/s]) → the decision applied."""


class AgentDriver(Controller):
    """The ego's controller inside a :class:`ScenarioEnv`: returns the agent's speed.

    The simulation creates it from :data:`DRIVER_SPEC`; the env binds itself to it
    after every reset.  Unbound (a scenario run outside an env) it raises, so the
    simulation logs a controller error and brakes the car instead of driving blind.
    """

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        self.env: ScenarioEnv | None = None

    def act(self, obs: Observation) -> Decision:
        if self.env is None:
            raise RuntimeError("AgentDriver only drives inside a bullet_cbf ScenarioEnv")
        return self.env._decide(obs)


def _require_display() -> None:
    from bullet_cbf.world.world import require_display

    require_display("render_mode='human' needs it: use 'rgb_array' on a headless machine")


class ScenarioEnv(gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """A scenario as a Gymnasium environment; the agent drives the ego.

    The ego is the scenario's observer (``[learning] observer``, default its first
    vehicle).  One step is one control tick (``1/control_rate``, 0.05 s shipped).

    **Action** (``action="speed"``, default): Box(0, 1, (1,)), the desired speed
    along the route as a fraction of ``speed_max`` (``[defaults] speed_max``,
    25 m/s shipped): speed = a·speed_max [m/s].  ``action="accel"``: Box(−1, 1,
    (1,)), a desired acceleration, a·accel_max for a ≥ 0 and a·decel_max for a < 0
    (``LowLevelParams``' limits, 3 and 8 m/s²), integrated into the desired speed
    (clipped to [0, speed_max]).  The boxes are normalised because gymnasium's
    checker warns on any other; ``speed_to_action`` converts.  The low level turns
    the speed into torque and steering as for every car, and the scenario's motion
    noise perturbs the ego's command as it does every driver's.

    **Observation**: a float32 Box of length 9 + 8K, laid out in
    :mod:`bullet_cbf.envs.encoding` (``layout`` maps block names to slices): the
    ego's state, K estimated neighbours (ego frame, nearest first, zero-padded),
    their mask, the learned ᾱ of the target and the CMS indices.

    **Reward** per step, weights as constructor kwargs (``info["reward_terms"]``
    holds the weighted terms, which sum to the reward)::

        progress_weight · Δs                   route progress of the ego this tick [m]
      − comfort_weight · |u_t − u_{t−1}|       change of the action, in its physical
                                               unit (m/s, or m/s² for "accel")
      − deviation_weight · mean_k |cmd_k − s̄_k|  the other cars' deviation from their
                                               nominal speed s̄_k (capped by the curve
                                               limit), what the ego makes them do [m/s]
      − collision_penalty · [a collision involving the ego began this tick]
      − off_road_penalty · [the ego left the road this tick]
      + goal_reward · [the ego reached its goal this tick]

    **Termination**: a collision involving the ego (another car or the island),
    the ego off the road, or the ego at its goal (``goal_after_merge`` past its
    merge point).  **Truncation**: the scenario duration (or ``duration``) or a
    scripted ``end_trial`` event; pass ``max_episode_steps`` to ``gymnasium.make``
    for a shorter limit.

    **info** (reset and step): ``t`` [s], ``seed``, ``route_s`` [m],
    ``distance_to_merge`` [m] (None without a merge), ``speed``, ``desired_speed``
    and ``cmd_speed`` [m/s], ``collision`` (this step), ``collisions`` (all cars,
    so far), ``ego_collisions``, ``min_distance`` (any pair) and
    ``ego_min_distance`` [m] (true centres, so far), ``infeasible_steps`` and
    ``emergency_brakes`` per vehicle, ``completion_time`` [s] (the ego's, None
    until it reaches the goal), ``off_road``, ``stop_reason`` (a scripted
    ``end_trial``, which truncates the episode); step only: ``reward_terms`` and
    ``agent_in_control`` (False while a scripted event drives the ego).

    **Seeding**: ``reset(seed=s)`` runs trial s of the scenario, the same trial as
    ``bullet-cbf run SCENARIO --seed s`` apart from the ego's driver; same seed and
    same actions ⇒ byte-identical observations.  ``reset()`` without a seed draws
    the trial from the env's ``np_random``.

    **Rendering**: ``"rgb_array"`` → a ``render_size``² top-down TinyRenderer frame
    centred on the ego, ``render_half_width`` m each side (ego blue, target
    yellow); ``"human"`` → the pybullet GUI (needs a display), camera on the ego,
    paced to real time.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "render_fps": 20}

    def __init__(
        self,
        scenario: str | Path | Scenario | None = None,
        *,
        render_mode: str | None = None,
        action: Literal["speed", "accel"] = "speed",
        neighbours: int = 7,
        controllers: dict[str, str] | None = None,
        duration: float | None = None,
        merge_clip: float = 200.0,
        progress_weight: float = 1.0,
        comfort_weight: float = 0.1,
        deviation_weight: float = 0.1,
        collision_penalty: float = 100.0,
        off_road_penalty: float = 100.0,
        goal_reward: float = 0.0,
        render_size: int = 400,
        render_half_width: float = 40.0,
    ) -> None:
        if scenario is None:
            raise ValueError(
                "scenario: give a scenario file, a shipped name (ramp_merge, roundabout) "
                "or a bullet_cbf.scenario.Scenario"
            )
        sc = scenario if isinstance(scenario, Scenario) else load(scenario)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"render_mode: {render_mode!r} is not one of None, 'human', 'rgb_array'"
            )
        if action not in ("speed", "accel"):
            raise ValueError(f"action: {action!r} is not 'speed' or 'accel'")
        if int(neighbours) < 1:
            raise ValueError("neighbours: must be at least 1")
        for name, value in (
            ("merge_clip", merge_clip),
            ("progress_weight", progress_weight),
            ("comfort_weight", comfort_weight),
            ("deviation_weight", deviation_weight),
            ("collision_penalty", collision_penalty),
            ("off_road_penalty", off_road_penalty),
            ("goal_reward", goal_reward),
            ("render_half_width", render_half_width),
        ):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0 (got {value})")
        if merge_clip <= 0 or render_half_width <= 0 or render_size < 16:
            raise ValueError("merge_clip, render_half_width > 0 and render_size >= 16 required")
        if duration is not None and not (math.isfinite(duration) and duration > 0):
            raise ValueError(f"duration: must be a positive number of seconds (got {duration})")
        if render_mode == "human":
            _require_display()

        self.ego = sc.spec.learning.observer or sc.vehicle_ids[0]
        """Id of the car the agent drives."""
        overrides = dict(controllers or {})
        if self.ego in overrides:
            raise ValueError(f"controllers: '{self.ego}' is the ego, driven by the agent")
        unknown = sorted(set(overrides) - set(sc.vehicle_ids))
        if unknown:
            raise ScenarioError(f"controllers: no vehicle '{unknown[0]}' in {sc.source}")
        for spec in overrides.values():
            control.resolve(spec)  # a bad spec fails here, not at the first reset
        self.scenario = sc.with_controllers({**overrides, self.ego: DRIVER_SPEC})
        spec = sc.spec
        self.render_mode = render_mode
        self.action_mode = action
        self.speed_max = float(spec.defaults.speed_max)
        """Upper end of the ego's desired speed [m/s] (action 1 in speed mode)."""
        self.duration = float(duration) if duration is not None else float(spec.duration)
        self.dt = 1.0 / spec.physics.control_rate
        low = LowLevelParams()
        self.accel_range = (-low.decel_max, low.accel_max)
        """Acceleration at action −1 and +1 in accel mode [m/s²]."""
        self.weights = {
            "progress": float(progress_weight),
            "comfort": float(comfort_weight),
            "deviation": float(deviation_weight),
            "collision": float(collision_penalty),
            "off_road": float(off_road_penalty),
            "goal": float(goal_reward),
        }
        self.render_size = int(render_size)
        self.render_half_width = float(render_half_width)
        self.target = spec.learning.target
        noise = NoiseParams.model_validate(spec.noise)
        self.encoder = ObservationEncoder(int(neighbours), noise.range, merge_clip, self.target)
        self.layout = self.encoder.layout
        """Block name → slice of the observation vector (see :mod:`bullet_cbf.envs.encoding`)."""
        self.observation_space = self.encoder.space()
        lo = 0.0 if action == "speed" else -1.0
        self.action_space = spaces.Box(lo, 1.0, shape=(1,), dtype=np.float32)
        self.metadata = {**type(self).metadata, "render_fps": spec.physics.control_rate}
        self.speed_filter: SpeedFilter | None = None
        """Set by a safety wrapper: every desired speed goes through it inside the tick."""
        self.sim: Simulation | None = None
        self._pending: float | None = None
        self._frame_time = 0.0

    # -- actions -------------------------------------------------------------------
    def speed_to_action(self, speed: float) -> NDArray[np.float32]:
        """The speed-mode action for a desired speed [m/s]."""
        return np.array([min(max(speed / self.speed_max, 0.0), 1.0)], dtype=np.float32)

    def _physical(self, action: Any) -> float:
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.size != 1 or not np.isfinite(a[0]):
            raise ValueError(f"action: expected one finite number, got {action!r}")
        lo, hi = float(self.action_space.low[0]), float(self.action_space.high[0])
        a = min(max(float(a[0]), lo), hi)
        if self.action_mode == "speed":
            return a * self.speed_max
        return a * (self.accel_range[1] if a >= 0 else -self.accel_range[0])

    def _decide(self, obs: Observation) -> Decision:
        """Called by the ego's :class:`AgentDriver` inside ``Simulation.step()``."""
        u = self._pending
        if u is None:
            raise RuntimeError("the ego's driver ran outside ScenarioEnv.step()")
        lo, hi = obs.speed_range
        desired = u if self.action_mode == "speed" else min(max(self._speed + u * obs.dt, lo), hi)
        if self.speed_filter is None:
            decision = Decision(desired)
        else:
            decision = self.speed_filter(obs, desired)
        self._speed = 0.0 if decision.infeasible else float(decision.speed)
        # in control = this decision is applied: no scripted override replaces it
        self._in_control = self.sim.agents[self.ego].override is None
        return decision

    # -- gymnasium API -------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        if options:
            raise ValueError(f"reset: unknown option(s) {sorted(options)} (none are defined)")
        trial = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        if self.sim is None:
            self.sim = Simulation(
                self.scenario, seed=trial, gui=self.render_mode == "human", duration=self.duration
            )
        else:
            self.sim.reset(trial)
        sim = self.sim
        ego = sim.agents[self.ego]
        assert sim.observer == self.ego and isinstance(ego.controller, AgentDriver)
        ego.controller.env = self
        self._speed = min(ego.spec.speed, self.speed_max)
        """Desired speed the ego holds [m/s] (its spawn speed until the first action)."""
        self._prev_action = self._speed if self.action_mode == "speed" else 0.0
        self._ego_collisions = 0
        self._ego_min_distance = self._nearest()
        self._collided = False
        if self.render_mode is not None:
            render.colour_cars(sim.world, self.ego, self.target)
        if self.render_mode == "human":
            self.render()
        return self._observe(), self._info()

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        if self.sim is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        sim = self.sim
        ego = sim.agents[self.ego]
        u = self._physical(action)
        s_before, was_off, was_done = ego.s, ego.off_road, ego.completed is not None
        # Nominal speeds as the controllers see them this tick (their arc length is
        # the one of the tick's observation: states are read at the end of a tick).
        nominal = {k: min(a.nominal, a.limit) for k, a in sim.agents.items() if k != self.ego}
        errors = ego.errors
        self._pending, self._in_control = u, False
        try:
            tick = sim.step()
        finally:
            self._pending = None
        if ego.errors > errors:
            last = sim.controller_errors[-1] if sim.controller_errors else {}
            raise RuntimeError(
                f"the ego's driver failed inside the simulation: {last.get('error', '?')}\n"
                f"{last.get('traceback', '')}"
            )
        others = [a for k, a in sim.agents.items() if k != self.ego]
        deviation = float(np.mean([abs(a.cmd - nominal[a.id]) for a in others])) if others else 0.0
        hits = [c for c in tick.collisions if self.ego in (c["a"], c["b"])]
        self._ego_collisions += len(hits)
        self._collided = bool(hits)
        self._ego_min_distance = min(self._ego_min_distance, self._nearest())
        w = self.weights
        terms = {
            "progress": w["progress"] * (ego.s - s_before),
            "comfort": -w["comfort"] * abs(u - self._prev_action),
            "deviation": -w["deviation"] * deviation,
            "collision": -w["collision"] if hits else 0.0,
            "off_road": -w["off_road"] if ego.off_road and not was_off else 0.0,
            "goal": w["goal"] if ego.completed is not None and not was_done else 0.0,
        }
        self._prev_action = u
        reward = float(sum(terms.values()))
        terminated = bool(hits) or ego.off_road or ego.completed is not None
        # tick.done: the duration, or a scripted end_trial event (sim.stop_reason)
        truncated = not terminated and tick.done
        if self.render_mode == "human":
            self.render()
        info = self._info()
        info["reward_terms"] = terms
        # False when a scripted event drives the ego (set_speed / brake / set_controller)
        info["agent_in_control"] = self._in_control
        return self._observe(), reward, bool(terminated), bool(truncated), info

    def render(self) -> NDArray[np.uint8] | None:
        if self.render_mode is None:
            gym.logger.warn("render() without a render_mode: make the env with render_mode=...")
            return None
        if self.sim is None or self.sim.world is None:
            raise gym.error.ResetNeeded("call reset() before render()")
        st = self.sim.agents[self.ego].state
        world = self.sim.world
        if self.render_mode == "rgb_array":
            return render.top_down(world, (st.x, st.y), self.render_half_width, self.render_size)
        from bullet_cbf import import_pybullet

        p = import_pybullet()
        p.resetDebugVisualizerCamera(
            cameraDistance=2.0 * self.render_half_width,
            cameraYaw=math.degrees(st.yaw) - 90.0,
            cameraPitch=-40.0,
            cameraTargetPosition=[st.x, st.y, 0.0],
            physicsClientId=world.client,
        )
        wait = self._frame_time + self.dt - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        self._frame_time = time.perf_counter()
        return None

    def close(self) -> None:
        """Release the pybullet client (the env can be reset again afterwards)."""
        if self.sim is not None:
            self.sim.close()
            self.sim = None
        super().close()

    # -- helpers -------------------------------------------------------------------
    @property
    def client(self) -> int | None:
        """The simulation's pybullet client id (None before reset / after close)."""
        return None if self.sim is None or self.sim.world is None else self.sim.world.client

    def _observe(self) -> NDArray[np.float32]:
        sim = self.sim
        # The ego's Observation as the simulation builds it for its controller
        # (private method: the one place that assembles SelfState).  The estimates
        # in it are from this tick's start, one tick older than the state.
        obs = sim._observation(sim.agents[self.ego])
        return self.encoder.encode(obs, lag=sim.dt if sim.ticks else 0.0)

    def _nearest(self) -> float:
        """True centre distance from the ego to the nearest other car [m] (a metric)."""
        me = self.sim.agents[self.ego].state
        agents = self.sim.agents.items()
        d = [math.hypot(a.state.x - me.x, a.state.y - me.y) for k, a in agents if k != self.ego]
        return min(d, default=math.inf)

    def _info(self) -> dict[str, Any]:
        sim = self.sim
        ego = sim.agents[self.ego]
        merge = None if ego.route.merge_s is None else ego.route.merge_s - ego.s
        near = self._ego_min_distance
        return {
            "t": sim.t,
            "seed": sim.seed,
            "route_s": ego.s,
            "distance_to_merge": merge,
            "speed": ego.state.speed,
            "desired_speed": self._speed,
            "cmd_speed": ego.cmd,
            "collision": self._collided,
            "collisions": len(sim.collisions),
            "ego_collisions": self._ego_collisions,
            "min_distance": None if math.isinf(sim.min_distance) else sim.min_distance,
            "ego_min_distance": None if math.isinf(near) else near,
            "infeasible_steps": {k: a.infeasible_steps for k, a in sim.agents.items()},
            "emergency_brakes": {k: a.emergency_brakes for k, a in sim.agents.items()},
            "completion_time": ego.completed,
            "off_road": ego.off_road,
            "stop_reason": sim.stop_reason,
        }
