"""A car driven by a policy: its seat in the simulation, its action, reward and info.

Both environments (:class:`~bullet_cbf.envs.driving.ScenarioEnv`, one agent, and
:class:`~bullet_cbf.envs.multi.ParallelScenarioEnv`, any set of cars) are thin
layers over one :class:`~bullet_cbf.sim.Simulation`: the controller slot of every
car a policy drives holds an :class:`AgentDriver`, which hands the simulation the
policy's desired speed inside ``Simulation.step()``, exactly where the car's own
controller would have decided.  A :class:`Seat` holds what is per driven car: the
action's meaning, the optional safety filter, the reward terms, termination and
the info dict.

**Action**: Box(−1, 1, (1,)) for every action type.  ``speed`` (default): the
desired speed along the route, a ↦ (a + 1)/2 · speed_max [m/s] (−1 stops, 0 is half
of ``[defaults] speed_max``, +1 is speed_max; ``speed_to_action`` converts).
``accel``: a desired acceleration, a·accel_max for a ≥ 0 and a·decel_max for a < 0
(``LowLevelParams``' limits, 3 and 8 m/s²), integrated into the desired speed
(clipped to [0, speed_max]) from the command last applied: with a safety filter, the
filter's command where it changed the request.  The low level turns the speed into
torque and steering as for every car, and the scenario's motion noise perturbs the
command as it does every driver's.

**Reward** per step (``info["reward_terms"]`` holds the weighted terms, which sum
to the reward)::

    progress_weight · Δs                    route progress of the car this tick [m]
  − time_weight · Δt                        the tick's duration [s]: time spent
  − comfort_weight · |u_t − u_{t−1}|        change of the action, in its physical unit
                                            (m/s, or m/s² for "accel")
  − deviation_weight · mean_k |cmd_k − s̄_k|  every other car's deviation from its
                                            nominal speed s̄_k (capped by the curve
                                            limit), what the car makes them do [m/s]
  − collision_penalty · [a collision involving the car began this tick]
  − off_road_penalty · [the car left the road this tick]
  + goal_reward · [the car reached its goal this tick]

The weights come from a named preset (``reward=``, :data:`REWARDS`), and each can be
overridden by its keyword:

* ``"time"`` (default since issue 28) — time is valued: ``time_weight`` = 10 [1/s], the
  others as below.  Progress sums to the route length whatever the speed, so without a
  time term every policy that reaches the goal without a collision scores the same
  progress and the return does not prefer a faster merge; with it, the return of a
  collision-free episode that reaches the goal is L − 10·T − (comfort and deviation),
  and one second sooner at the same deviation is worth +10 (half a second of progress
  at the 20 m/s cruise speed).  A collision (−100) costs more than the time it could
  save in a 12 s episode.  Chosen on development trials of ``ramp_merge_cautious``
  (seeds 100–119, :mod:`bullet_cbf.experiments.rl`): with 10 the sweep over constant
  speeds peaks inside the range, at 20 m/s (return 1.9, no collision); 22.5 and 25 m/s
  collide in 6 and 5 of 20 trials, the slower constants pay the time.
* ``"progress"`` — no time term (``time_weight`` 0): progress 1 [1/m], comfort 0.1,
  deviation 0.1, collision and off road 100, goal 0; the numbers of
  ``examples/train_ppo.py`` (``docs/rl.md``) were measured with it.

**Cost** per step, the safe-RL convention (Safety-Gymnasium, OmniSafe): ``info["cost"]``
is the sum of three indicators, ``info["cost_terms"]`` holds them::

    collision    a collision involving the car began this tick
    safety_disc  the car is inside another car's safety disc at the end of the tick
                 (true centre distance < that car's safety_radius R_k)
    off_road     the car is off the road

measured on true states (a metric, not an observation).  ``info["episode_cost"]`` is the
sum of ``cost`` over the episode so far: in the final info, the episode's cost.
The reward does not include the cost (beyond the collision and off-road penalties it
always had): a constrained learner reads it from ``info``.

**Termination**: a collision involving the car (another car or the island), the
car off the road, or the car at its goal (``goal_after_merge`` past its merge point,
or its route's end).

**info** (reset and step): ``t`` [s], ``seed``, ``vehicle``, ``route_s`` [m],
``distance_to_merge`` [m] (None without a merge), ``speed``, ``desired_speed`` and
``cmd_speed`` [m/s], ``collision`` (one record, below), ``min_distance`` (the car's
nearest approach to another car so far, true centres [m]) and
``min_distance_any`` (any pair), ``infeasible_steps`` and ``emergency_brakes`` per
vehicle, ``completion_time`` [s] (None until the goal), ``off_road``,
``is_success`` (at the goal with no collision and never off the road),
``stop_reason`` (a scripted ``end_trial``); step only: ``reward_terms`` and
``agent_in_control`` (False while a scripted event drives the car);
``safety_filter`` with a filter (:mod:`bullet_cbf.envs.safety`).

``info["collision"]``: ``step`` (a collision involving the car began this step),
``other`` (what it hit then: a car id or a static body, else None), ``impulse``
[N·s] (None), ``count`` (collisions involving the car so far) and ``total``
(collisions among all cars so far).  ``cost``, ``cost_terms`` and ``episode_cost``
(above) are in the step info only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bullet_cbf import control
from bullet_cbf.control import Controller, Decision
from bullet_cbf.envs.safety import report_decision
from bullet_cbf.observation import Observation
from bullet_cbf.sim import Simulation, Tick
from bullet_cbf.world.lowlevel import LowLevelParams

DRIVER_SPEC = "bullet_cbf.envs.seats:AgentDriver"
"""Controller spec put in a driven car's seat (it shows in ``summary()['controllers']``)."""

ACTIONS = ("speed", "accel")

SpeedFilter = Callable[[Observation, float], tuple[float, dict[str, Any]]]
"""(the car's observation this tick, desired speed [m/s]) → (command, report), the
signature of :meth:`bullet_cbf.envs.safety.CbfCertifier.certify_action`."""


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms (see the module docstring); all finite and ≥ 0."""

    progress: float = 1.0
    """Per metre of route progress [1/m]."""
    time: float = 0.0
    """Per second of the episode [1/s] (0: the ``"progress"`` reward)."""
    comfort: float = 0.1
    """Per unit of action change [per m/s, or per m/s² for "accel"]."""
    deviation: float = 0.1
    """Per m/s of the other cars' mean deviation from their nominal speed [s/m]."""
    collision: float = 100.0
    off_road: float = 100.0
    goal: float = 0.0

    def __post_init__(self) -> None:
        kwarg = {"collision": "collision_penalty", "off_road": "off_road_penalty"}
        for name, value in asdict(self).items():
            if not (math.isfinite(value) and value >= 0):
                key = kwarg.get(name, f"{name}_weight" if name != "goal" else "goal_reward")
                raise ValueError(f"{key}: must be a finite number >= 0 (got {value})")


REWARDS: dict[str, RewardWeights] = {
    "time": RewardWeights(time=10.0),
    "progress": RewardWeights(),
}
"""Named reward presets (``reward=``; module docstring): ``"time"`` is the default,
``"progress"`` the reward before issue 28 (no time term)."""
DEFAULT_REWARD = "time"

COST_TERMS = ("collision", "safety_disc", "off_road")
"""The indicators whose sum is ``info["cost"]`` (module docstring)."""


class AgentDriver(Controller):
    """The controller in a driven car's seat: returns its policy's speed.

    The simulation creates it from :data:`DRIVER_SPEC`; the env binds a
    :class:`Seat` to it after every reset.  Unbound (a scenario run outside an env)
    it raises, so the simulation logs a controller error and brakes the car instead
    of driving blind.  Once its agent is done (multi-agent env), the seat hands the
    car to the scenario's own controller for it (``Seat.release``).
    """

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        self.seat: Seat | None = None
        self.fallback: Controller | None = None

    def act(self, obs: Observation) -> Decision | float:
        if self.fallback is not None:
            return self.fallback.act(obs)
        if self.seat is None:
            raise RuntimeError("AgentDriver only drives inside a bullet_cbf environment")
        return self.seat.decide(obs)


class Seat:
    """One car driven by a policy, in the environment's simulation."""

    def __init__(
        self,
        vehicle: str,
        *,
        action: Literal["speed", "accel"] = "speed",
        speed_max: float,
        weights: RewardWeights,
        lowlevel: LowLevelParams | None = None,
    ) -> None:
        if action not in ACTIONS:
            raise ValueError(f"action: {action!r} is not 'speed' or 'accel'")
        self.vehicle = vehicle
        self.action_mode = action
        self.speed_max = float(speed_max)
        """Desired speed at action +1 in speed mode [m/s]."""
        low = lowlevel or LowLevelParams()
        self.accel_range = (-low.decel_max, low.accel_max)
        """Acceleration at action −1 and +1 in accel mode [m/s²]."""
        self.weights = weights
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.speed_filter: SpeedFilter | None = None
        """Set by a safety filter: every desired speed goes through it inside the tick."""
        self.filter_report: dict[str, Any] | None = None
        """The filter's report of the last tick (None: it did not run)."""
        self.sim: Simulation | None = None
        self._pending: float | None = None
        """The physical action of the tick in progress (None outside ``step()``)."""

    # -- actions -------------------------------------------------------------------
    def speed_to_action(self, speed: float) -> NDArray[np.float32]:
        """The speed-mode action for a desired speed [m/s]."""
        a = 2.0 * min(max(speed / self.speed_max, 0.0), 1.0) - 1.0
        return np.array([a], dtype=np.float32)

    def physical(self, action: Any) -> float:
        """The action in its unit: desired speed [m/s] or acceleration [m/s²]."""
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.size != 1 or not np.isfinite(a[0]):
            raise ValueError(f"action: expected one finite number, got {action!r}")
        a = min(max(float(a[0]), -1.0), 1.0)
        if self.action_mode == "speed":
            return 0.5 * (a + 1.0) * self.speed_max
        return a * (self.accel_range[1] if a >= 0 else -self.accel_range[0])

    def decide(self, obs: Observation) -> Decision:
        """Called by the car's :class:`AgentDriver` inside ``Simulation.step()``."""
        u = self._pending
        if u is None:
            raise RuntimeError(f"{self.vehicle}'s driver ran outside the environment's step()")
        lo, hi = obs.speed_range
        desired = u if self.action_mode == "speed" else min(max(self.speed + u * obs.dt, lo), hi)
        if self.speed_filter is None:
            decision = Decision(desired)
        else:
            _, self.filter_report = self.speed_filter(obs, desired)
            decision = report_decision(self.filter_report)
        # what is applied is what the car holds: the filter's command when it changed
        # the request (0 after an emergency brake, the least-violating command when it
        # had no safe one), so that an accel action goes on from there
        self.speed = float(decision.speed)
        # in control = this decision is applied: no scripted override replaces it
        self.in_control = self.sim.agents[self.vehicle].override is None
        return decision

    # -- an episode ----------------------------------------------------------------
    def bind(self, sim: Simulation) -> None:
        """Take the car's seat in a freshly reset simulation."""
        agent = sim.agents[self.vehicle]
        driver = agent.controller
        if not isinstance(driver, AgentDriver):
            raise RuntimeError(f"{self.vehicle}'s seat holds {type(driver).__name__}")
        driver.seat, driver.fallback = self, None
        self.sim = sim
        self.speed = min(agent.spec.speed, self.speed_max)
        """Desired speed the car holds [m/s] (its spawn speed until the first action)."""
        self._prev_action = self.speed if self.action_mode == "speed" else 0.0
        self.collisions = 0
        self.min_distance = self._nearest()
        self._hit: dict[str, Any] | None = None
        self.filter_report = None
        self.in_control = True
        self.cost_terms = dict.fromkeys(COST_TERMS, 0.0)
        """The cost indicators of the last tick (module docstring)."""
        self.episode_cost = 0.0
        """Sum of the cost over the episode so far."""

    def release(self, controller: Controller) -> None:
        """Hand the car to ``controller`` (already reset) for the rest of the trial."""
        driver = self.sim.agents[self.vehicle].controller
        if isinstance(driver, AgentDriver):
            driver.fallback = controller

    def done_with_tick(self) -> None:
        """After ``Simulation.step()`` (raised or not): the driver may not run again."""
        self._pending = None

    def prepare(self, action: Any) -> None:
        """Before the tick: the action to apply, and what the reward compares against."""
        sim, agent = self.sim, self.sim.agents[self.vehicle]
        self._pending = self._action = self.physical(action)
        self._before = (agent.s, agent.off_road, agent.completed is not None, agent.errors)
        # Nominal speeds as the controllers see them this tick (their arc length is
        # the one of the tick's observation: states are read at the end of a tick).
        self._nominal = {
            k: min(a.nominal, a.limit) for k, a in sim.agents.items() if k != self.vehicle
        }
        self.filter_report = None
        self.in_control = False

    def settle(self, tick: Tick) -> tuple[float, bool, dict[str, float]]:
        """After the tick: (reward, terminated, weighted reward terms)."""
        sim, agent = self.sim, self.sim.agents[self.vehicle]
        u = self._action
        s_before, was_off, was_done, errors = self._before
        if agent.errors > errors:
            last = sim.log.controller_errors[-1] if sim.log.controller_errors else {}
            raise RuntimeError(
                f"{self.vehicle}'s driver failed inside the simulation: "
                f"{last.get('error', '?')}\n{last.get('traceback', '')}"
            )
        others = [sim.agents[k] for k in self._nominal]
        deviation = (
            float(np.mean([abs(a.cmd - self._nominal[a.id]) for a in others])) if others else 0.0
        )
        hits = [c for c in tick.collisions if self.vehicle in (c["a"], c["b"])]
        self.collisions += len(hits)
        self._hit = hits[0] if hits else None
        self.min_distance = min(self.min_distance, self._nearest())
        self.cost_terms = {
            "collision": float(bool(hits)),
            "safety_disc": float(self._inside_a_disc()),
            "off_road": float(agent.off_road),
        }
        self.episode_cost += sum(self.cost_terms.values())
        w = self.weights
        terms = {
            "progress": w.progress * (agent.s - s_before),
            "time": -w.time * sim.dt,
            "comfort": -w.comfort * abs(u - self._prev_action),
            "deviation": -w.deviation * deviation,
            "collision": -w.collision if hits else 0.0,
            "off_road": -w.off_road if agent.off_road and not was_off else 0.0,
            "goal": w.goal if agent.completed is not None and not was_done else 0.0,
        }
        self._prev_action = u
        terminated = bool(hits) or agent.off_road or agent.completed is not None
        return float(sum(terms.values())), terminated, terms

    def info(self) -> dict[str, Any]:
        sim, agent = self.sim, self.sim.agents[self.vehicle]
        merge = None if agent.route.merge_s is None else agent.route.merge_s - agent.s
        hit = self._hit
        other = None
        if hit is not None:
            other = hit["b"] if hit["a"] == self.vehicle else hit["a"]
        return {
            "t": sim.t,
            "seed": sim.seed,
            "vehicle": self.vehicle,
            "route_s": agent.s,
            "distance_to_merge": merge,
            "speed": agent.state.speed,
            "desired_speed": self.speed,
            "cmd_speed": agent.cmd,
            "collision": {
                "step": hit is not None,
                "other": other,
                "impulse": None if hit is None else hit["impulse"],
                "count": self.collisions,
                "total": len(sim.log.collisions),
            },
            "min_distance": None if math.isinf(self.min_distance) else self.min_distance,
            "min_distance_any": None if math.isinf(sim.log.min_distance) else sim.log.min_distance,
            "infeasible_steps": {k: a.infeasible_steps for k, a in sim.agents.items()},
            "emergency_brakes": {k: a.emergency_brakes for k, a in sim.agents.items()},
            "completion_time": agent.completed,
            "off_road": agent.off_road,
            "is_success": agent.completed is not None
            and self.collisions == 0
            and not agent.off_road,
            "stop_reason": sim.log.stop_reason,
        }

    def cost_info(self) -> dict[str, Any]:
        """The step info's cost fields: ``cost``, ``cost_terms``, ``episode_cost``."""
        return {
            "cost": float(sum(self.cost_terms.values())),
            "cost_terms": dict(self.cost_terms),
            "episode_cost": self.episode_cost,
        }

    def _inside_a_disc(self) -> bool:
        """True if the car's true centre is inside another car's safety disc (d < R_k)."""
        me = self.sim.agents[self.vehicle].state
        return any(
            math.hypot(a.state.x - me.x, a.state.y - me.y) < a.radius
            for k, a in self.sim.agents.items()
            if k != self.vehicle
        )

    def _nearest(self) -> float:
        """True centre distance from the car to the nearest other car [m] (a metric)."""
        me = self.sim.agents[self.vehicle].state
        d = [
            math.hypot(a.state.x - me.x, a.state.y - me.y)
            for k, a in self.sim.agents.items()
            if k != self.vehicle
        ]
        return min(d, default=math.inf)


def fallback_controller(sim: Simulation, original: Any, vehicle: str) -> Controller:
    """The scenario's own controller for ``vehicle`` (``original``: the scenario before
    its seats were taken), built and reset for the running trial."""
    v = original.vehicle(vehicle)
    spec = original.resolve(v, "controller")
    ctrl = control.create(spec, v.params, original.controller_base(vehicle))
    return control.start(ctrl, vehicle, sim.seed)
