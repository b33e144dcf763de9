"""The steppable Simulation: one loop that the CLI, batch trials and gymnasium envs share.

One control tick (``step``):

1. read every car's true state from pybullet (for metrics, logs, low level);
2. sense and estimate: each car observes the others through noise and its own
   trackers (:mod:`bullet_cbf.perception.sensing`, :mod:`bullet_cbf.perception.estimation`)
   — controllers see only these estimates;
3. each controller decides a desired speed within its wall-time budget; one that
   raises, returns NaN/inf or overruns is logged and its car brakes (and
   :data:`~bullet_cbf.sim.agent.OVERRUN_STRIKES` overruns in a row end the trial);
   infeasible safety QPs brake too (flagged; :meth:`~bullet_cbf.sim.Agent.decide`);
4. motion noise N(0, σ_m), truncated to ±cmd, perturbs each driver's command (the paper's ε);
5. the low level turns speeds into steering and wheel-motor commands;
6. physics substeps; contacts become collisions; off-road and completion checks;
7. hooks run with the tick's record.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from bullet_cbf import control, seeds
from bullet_cbf.cbf import command_gain
from bullet_cbf.metrics import TrialMetrics
from bullet_cbf.observation import Estimate, LearnedAlpha, Observation, TickArrays
from bullet_cbf.perception.estimation import TrackerBank
from bullet_cbf.perception.sensing import NoiseParams, Sensor, perturbed_speed
from bullet_cbf.scenario import (
    Scenario,
    ScenarioError,
    check_controllers,
    check_duration,
    check_timeout,
)
from bullet_cbf.sim import record
from bullet_cbf.sim.agent import Agent, Hook, Tick, decide_batches, tick_arrays
from bullet_cbf.sim.compiled import freeze_heap_once, warm_kernels
from bullet_cbf.sim.events import EventEngine, burst_noise
from bullet_cbf.sim.log import TrialLog
from bullet_cbf.sim.online import OnlineLearning
from bullet_cbf.world.lowlevel import LowLevel, LowLevelParams
from bullet_cbf.world.track import ROUTE_END_MARGIN
from bullet_cbf.world.world import NEAR_DISTANCE, World


class SimulationError(RuntimeError):
    """A simulation used out of order: stepped after its trial ended or after close()."""


class Simulation:
    """A scenario running in its own pybullet client; ``step()`` advances one control tick."""

    def __new__(cls, *args: Any, **kwargs: Any) -> Simulation:
        # before the object exists: the heap frozen once per process does not hold it
        warm_kernels()
        freeze_heap_once()
        return super().__new__(cls)

    def __init__(
        self,
        scenario: Scenario,
        seed: int | None = None,
        controllers: dict[str, str] | None = None,
        gui: bool = False,
        duration: float | None = None,
        lowlevel: LowLevelParams | None = None,
        controller_timeout: float | None = None,
    ) -> None:
        if controllers:
            check_controllers(scenario, dict(sorted(controllers.items())), resolve=False)
            scenario = scenario.with_controllers(controllers)
        check_duration(scenario, duration, "duration")
        check_timeout(controller_timeout, "controller_timeout")
        self.scenario = scenario
        self.gui = gui
        self.duration = duration if duration is not None else scenario.spec.duration
        self.controller_timeout = (
            scenario.spec.defaults.controller_timeout
            if controller_timeout is None
            else controller_timeout
        )
        """Wall-time budget of one controller call [s] (see :func:`control.time_budget`)."""
        self.lowlevel_params = lowlevel or LowLevelParams()
        self.noise = scenario.noise
        self.speed_range = (0.0, scenario.spec.defaults.speed_max)
        """Admissible commands along the route [m/s], every car."""
        self.prior_alpha = np.asarray(scenario.spec.defaults.alpha, dtype=float)
        """The one prior α of the drivers [1/s] (``[defaults] alpha``): the learner's
        starting point and the impact-aware ego's ᾱ of a car it has not learned."""
        self.prior_alpha.flags.writeable = False
        self.hooks: list[Hook] = []
        self.event_engine: EventEngine | None = None
        self.world: World | None = None
        self.reset(scenario.trial_seed(seed))

    # -- lifecycle -------------------------------------------------------------------
    def reset(self, seed: int) -> None:
        """Rebuild the world and every car for trial ``seed`` (a whole number >= 0; None:
        the scenario's); if that fails (a controller that cannot start), the new world is
        released again."""
        seed = self.scenario.trial_seed(seed)
        self.close()
        if self.event_engine is not None:
            self.event_engine.undo(self)  # a noise burst must not outlive its trial
        try:
            self._build(seed)
        except BaseException:
            self.close()
            raise

    def _build(self, seed: int) -> None:
        sc, spec = self.scenario, self.scenario.spec
        self.seed = seed
        phys = spec.physics
        control_rate = phys.control_rate  # the noise rate divides it (checked at load)
        self.dt = 1.0 / control_rate
        self.world = World(sc.track, phys.rate, control_rate, phys.solver_iterations, self.gui)
        starts = sc.starts(self.seed)
        self.log = TrialLog()
        """The trial's record: events, collisions, controller errors, infeasibility
        onsets, each car's counters, the closest approach, why it stopped
        (:mod:`bullet_cbf.sim.log`)."""
        self.agents: dict[str, Agent] = {}
        for v in spec.vehicles:
            route = sc.track.route(v.route)
            q = route.path.sample(starts[v.id])
            car = self.world.add_car(v.id)
            car.spawn(q.x, q.y, q.z, q.heading, q.grade, v.speed)
            self.world.register(v.id)
            ctrl = control.create(sc.resolve(v, "controller"), v.params, sc.controller_base(v.id))
            control.start(ctrl, v.id, self.seed)
            agent = Agent(
                spec=v,
                route=route,
                car=car,
                low=LowLevel(route.path, car.params, self.lowlevel_params, self.dt, v.speed),
                controller=ctrl,
                alpha=np.asarray(sc.resolve(v, "alpha"), dtype=float),
                radius=float(sc.resolve(v, "safety_radius")),
                barrier=sc.resolve(v, "barrier"),
                nominal=float(sc.resolve(v, "nominal_speed")),
                s=starts[v.id],
                record=self.log.car(v.id),
            )
            self.agents[v.id] = agent
        self.ids = list(self.agents)
        iu = np.triu_indices(len(self.ids), 1)
        self._pair_index = iu
        self._pairs = [(self.ids[i], self.ids[j]) for i, j in zip(*iu, strict=True)]
        self.sensor = Sensor(self.noise, seeds.rng(self.seed, "sensing"))
        self.motion_rng = seeds.rng(self.seed, "motion")
        self.trackers = TrackerBank(self.noise, self.ids, self.ids)
        self.estimates: Mapping[str, dict[str, Estimate]] = {i: {} for i in self.ids}
        """Each car's estimates of the others (a TrackerBank's Estimates once a tick has run)."""
        self.t = 0.0
        self.ticks = 0
        self.timing = dict.fromkeys(
            ("sensing", "control", "learning", "lowlevel", "physics", "bookkeeping"), 0.0
        )
        """Wall time per phase of the tick [s] (for ``bullet-cbf bench``; never logged)."""
        self.learned: dict[str, LearnedAlpha] = {}
        self.causality: dict[tuple[str, str], float] = {}
        ls = spec.learning
        self.observer = ls.observer or self.ids[0]
        """The vehicle whose estimates are logged and who learns (the ego)."""
        self.online: OnlineLearning | None = None
        if ls.target is not None:
            target = self.agents[ls.target]
            self.online = OnlineLearning(
                ls,
                self.observer,
                ls.target,
                self.ids,
                self.dt,
                target.radius,
                self.prior_alpha,
            )
        self.event_engine = EventEngine(spec.events)
        first = next(iter(self.agents.values())).car.params
        self.metrics = TrialMetrics(
            self.ids,
            [a.spec.task for a in self.agents.values()],
            [a.radius for a in self.agents.values()],
            self.dt,
            first.length,
            first.width,
            [command_gain(a.barrier, self.dt) for a in self.agents.values()],
        )
        """min h, deadlock, deviations, TTC and PET of this trial (:mod:`bullet_cbf.metrics`)."""
        self._read_states()

    def set_noise(self, noise: NoiseParams | Mapping[str, float]) -> None:
        """Sense and perturb with ``noise`` from the next tick on (a scripted noise burst):
        a :class:`NoiseParams`, or the fields a ``noise`` event changes
        (``{"position_std": 1.5}``, validated like one; ScenarioError naming the field);
        the trackers keep their tuning.  The random streams draw the same numbers whatever
        the values (:mod:`bullet_cbf.perception.sensing`)."""
        if not isinstance(noise, NoiseParams):
            noise = burst_noise(self.noise, noise, "set_noise")
        self.noise = noise
        self.sensor.set_params(noise)

    def keep_track_history(self) -> None:
        """Keep every tick's tracker states for the whole trial, so that the tracks can be
        RTS-smoothed afterwards (:meth:`~bullet_cbf.perception.estimation.TrackerBank.smoothed`);
        before the first tick only."""
        self.trackers.keep_history(round(self.duration / self.dt) + 2)

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
            self.world = None

    def __enter__(self) -> Simulation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- one tick ----------------------------------------------------------------------
    def _read_states(self) -> None:
        """True states, route progress and the pair distances: once per tick."""
        for a in self.agents.values():
            a.state = a.car.state()
            a.s, a.lateral, a.sample, a.limit = a.low.follow(a.state.x, a.state.y, a.s)
        xy = np.array([(a.state.x, a.state.y) for a in self.agents.values()])
        i, j = self._pair_index
        self._pair_distances = np.hypot(*(xy[i] - xy[j]).T)
        """Centre distance of every car pair, in the order of ``self._pairs`` [m]."""

    def _truth_array(self) -> np.ndarray:
        rows = []
        for a in self.agents.values():
            st = a.state
            rows.append([st.x, st.y, math.hypot(st.vx, st.vy), math.atan2(st.vy, st.vx)])
        return np.array(rows)

    def tick_arrays(self) -> TickArrays:
        """Every car's observation of this tick as arrays (what batched controllers read;
        :meth:`~bullet_cbf.control.Controller.act_batch`)."""
        return tick_arrays(self)

    def observation(self, vehicle: str) -> Observation:
        """What ``vehicle``'s controller would be handed now: its odometry (the state
        read at the end of the last tick) and its own trackers' latest estimates
        (updated at the start of that tick, so one control period older once a tick
        has run); never ground truth of the others."""
        return self.agents[vehicle].observe(self)

    def step(self) -> Tick:
        """Advance one control tick and return its record (:class:`SimulationError` once
        the trial has ended or the simulation is closed: ``reset(seed)`` starts again)."""
        if self.world is None:
            raise SimulationError("step(): the simulation is closed; reset(seed) first")
        if self.ended:
            raise SimulationError(
                f"step(): the trial has ended at t = {self.t:g} s "
                f"({self.log.stop_reason or 'its duration'}); reset(seed) to run another"
            )
        clock = time.perf_counter
        t0 = clock()
        self.event_engine.before_control(self)
        truth = self._truth_array()
        meas = self.last_measurements = self.sensor.measure(self.t, truth)
        self.estimates = self.trackers.update(self.t, meas)
        t1 = clock()
        with control.alarm_handler(self.controller_timeout):  # budgets: once per tick
            batched = decide_batches(self)
            for a in self.agents.values():
                if a.id in batched:
                    a.settle(self, batched[a.id])
                else:
                    a.decide(self, a.observe(self))
        t1b = clock()
        if self.online is not None:
            me = self.agents[self.observer].state
            d = self.agents[self.online.target].decision
            self.learned, self.causality = self.online.update(
                self.t,
                np.array([me.x, me.y]),
                self.estimates[self.observer],
                set() if d is None else set(d.active),
            )
        t2 = clock()
        noise = self.noise.motion_perturbation(self.motion_rng, len(self.ids))
        for k, a in enumerate(self.agents.values()):
            st = a.state
            exact = a.hard_brake or a.override is not None  # scripted speeds: no motion noise
            cmd = a.cmd if exact else perturbed_speed(a.cmd, noise[k])
            if a.s >= a.route.length - ROUTE_END_MARGIN:
                cmd = a.cmd = 0.0  # end of the route: pull up and stay (never drive off it)
            a.steer = a.low.steering(st, a.s)
            left, right = a.low.ackermann(a.steer)
            omega, torque, braking = a.low.wheel_command(st, cmd, a.sample.grade, a.hard_brake)
            a.car.command(left, right, omega, torque, braking)
        close = np.flatnonzero(self._pair_distances < NEAR_DISTANCE * 1.42)
        near = [self._pairs[k] for k in close]
        positions = {a.id: (a.state.x, a.state.y) for a in self.agents.values()}
        t3 = clock()
        contacts = self.world.step(near, positions)
        t4 = clock()
        self.t = round((self.ticks + 1) * self.dt, 9)
        self.ticks += 1
        self._read_states()
        new = record.contacts(self, contacts)
        record.progress(self)
        rows = [record.trajectory_row(self, a) for a in self.agents.values()]
        record.metrics(self, rows)
        done = self.t >= self.duration - 1e-9
        tick = Tick(self.t, rows, new, done)
        timing = self.timing
        timing["sensing"] += t1 - t0
        timing["control"] += t1b - t1
        timing["learning"] += t2 - t1b
        timing["lowlevel"] += t3 - t2
        timing["physics"] += t4 - t3
        timing["bookkeeping"] += clock() - t4
        self.event_engine.after_step(
            self, tick
        )  # scripted events fire here (bullet_cbf.sim.events)
        for hook in self.hooks:
            hook(self, tick)
        tick.done = tick.done or self.log.stop_reason is not None
        return tick

    @property
    def ended(self) -> bool:
        """The trial is over: its duration has run, or :meth:`stop` was called."""
        return self.log.stop_reason is not None or self.t >= self.duration - 1e-9

    def stop(self, reason: str) -> None:
        """End the trial after the current tick (``run()`` returns; ``tick.done`` is True)."""
        self.log.stop(reason)

    # -- whole runs ----------------------------------------------------------------------
    def run(
        self,
        on_tick: Callable[[Tick], None] | None = None,
        keep: bool = True,
        until: float | None = None,
        progress: bool = False,
    ) -> list[Tick]:
        """Step until the trial ends (``tick.done``: the duration, an ``end_trial`` event
        or :meth:`stop`); the one run-to-end loop of the package.

        ``on_tick(tick)`` is called after every tick; ``keep``: return every tick (see
        :mod:`bullet_cbf.sim.output`), else none (memory flat over long runs);
        ``until``: stop earlier, at the first tick with t ≥ until [s] (no tick when the
        simulation is there already; a number, not NaN).
        """
        if until is not None and (
            isinstance(until, bool) or not isinstance(until, int | float) or math.isnan(until)
        ):
            raise ScenarioError(f"run(until=...): must be a time in seconds, got {until!r}")
        end = math.inf if until is None else until - 1e-9
        ticks: list[Tick] = []
        bar = None
        if progress:
            from tqdm import tqdm

            total = math.ceil(self.duration / self.dt - 1e-9)
            bar = tqdm(total=total, unit="tick", desc=self.scenario.spec.name, leave=False)
        done = self.ended
        while not done and self.t < end:
            tick = self.step()
            done = tick.done
            if keep:
                ticks.append(tick)
            if on_tick is not None:
                on_tick(tick)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        return ticks

    def summary(self) -> dict[str, Any]:
        """Metrics of the run so far (the content of ``summary.json``; see
        :func:`bullet_cbf.sim.record.summary`)."""
        return record.summary(self)
