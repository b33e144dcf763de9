"""The steppable Simulation: one loop that the CLI, batch trials and gymnasium envs share.

One control tick (``step``):

1. read every car's true state from pybullet (for metrics, logs, low level);
2. sense and estimate: each car observes the others through noise and its own
   trackers (:mod:`bullet_cbf.sensing`, :mod:`bullet_cbf.estimation`) — controllers
   see only these estimates;
3. each controller decides a desired speed within its wall-time budget; one that
   raises, returns NaN/inf or overruns is logged and its car brakes (and
   :data:`OVERRUN_STRIKES` overruns in a row end the trial); infeasible safety QPs
   brake too (flagged);
4. motion noise N(0, σ_m) perturbs each driver's command (the paper's uncertainty);
5. the low level turns speeds into steering and wheel-motor commands;
6. physics substeps; contacts become collisions; off-road and completion checks;
7. hooks run with the tick's record.
"""

from __future__ import annotations

import gc
import math
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bullet_cbf import control
from bullet_cbf.cbf import unreachable
from bullet_cbf.estimation import TrackerBank
from bullet_cbf.events import EventEngine, Override
from bullet_cbf.geometry import PathSample
from bullet_cbf.lowlevel import LowLevel, LowLevelParams
from bullet_cbf.metrics import TrialMetrics
from bullet_cbf.observation import Estimate, LearnedAlpha, Observation, SelfState
from bullet_cbf.online import OnlineLearning, alpha_mse
from bullet_cbf.scenario import Scenario, ScenarioError, VehicleSpec, check_seconds
from bullet_cbf.sensing import NoiseParams, Sensor
from bullet_cbf.track import ROUTE_END_MARGIN, Route
from bullet_cbf.vehicle import Car, CarState
from bullet_cbf.world import NEAR_DISTANCE, World

ONSETS_KEPT = 200
"""Infeasibility onsets listed in ``summary()`` (all are counted) [-]."""

OVERRUN_STRIKES = 3
"""Consecutive overruns of a controller's time budget that end the trial [-]: one is a
hiccup (the car brakes for a tick), three in a row a controller that hangs."""


@dataclass
class Agent:
    """A car in a running simulation: its body, route, low level and controller."""

    spec: VehicleSpec
    route: Route
    car: Car
    low: LowLevel
    controller: control.Controller
    alpha: np.ndarray
    radius: float
    barrier: str
    """``hocbf`` or ``paper``: how the car's CBF controller enforces its rows."""
    nominal: float
    s: float
    state: CarState | None = None
    lateral: float = 0.0
    cmd: float = 0.0
    steer: float = 0.0
    emergency: bool = False
    infeasible_steps: int = 0
    unreachable: bool = False
    """This tick's command is one the car cannot follow (:func:`bullet_cbf.cbf.unreachable`)."""
    emergency_brakes: int = 0
    errors: int = 0
    overruns: int = 0
    """Consecutive ticks at which the controller overran its time budget."""
    completed: float | None = None
    off_road: bool = False
    info: dict[str, Any] = field(default_factory=dict)
    sample: PathSample | None = None
    """The route at ``s`` (heading, grade, ...), read once per tick."""
    limit: float = 0.0
    """The curvature speed limit at ``s`` [m/s], read once per tick."""
    override: Override | None = None
    """A scripted command (bullet_cbf.events) that replaces the controller's output."""
    hard_brake: bool = False
    """Full-torque brake this tick (infeasible/failed controller, or a scripted hard brake)."""

    @property
    def id(self) -> str:
        return self.spec.id

    def goal_s(self) -> float:
        end = self.route.length - ROUTE_END_MARGIN
        if self.route.merge_s is None:
            return end
        return min(self.route.merge_s + self.spec.goal_after_merge, end)


@dataclass
class Tick:
    """The record of one control tick: one row per vehicle, and the tick's events."""

    t: float
    rows: list[dict[str, Any]]
    collisions: list[dict[str, Any]]
    done: bool


Hook = Callable[["Simulation", Tick], None]


class Simulation:
    """A scenario running in its own pybullet client; ``step()`` advances one control tick."""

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
            unknown = sorted(set(controllers) - set(scenario.vehicle_ids))
            if unknown:
                raise ScenarioError(
                    f"--controller: no vehicle '{unknown[0]}' in {scenario.source} "
                    f"(vehicles: {', '.join(scenario.vehicle_ids)})"
                )
            scenario = scenario.with_controllers(controllers)
        check_seconds(duration, "duration")
        check_seconds(controller_timeout, "controller_timeout")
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
        self.noise = NoiseParams.model_validate(scenario.spec.noise)
        self.hooks: list[Hook] = []
        self.scripts: EventEngine | None = None
        self.world: World | None = None
        self.reset(scenario.spec.seed if seed is None else seed)

    # -- lifecycle -------------------------------------------------------------------
    def reset(self, seed: int) -> None:
        """Rebuild the world and every car for trial ``seed``."""
        self.close()
        if self.scripts is not None:
            self.scripts.undo(self)  # a noise burst must not outlive its trial
        sc, spec = self.scenario, self.scenario.spec
        self.seed = int(seed)
        phys = spec.physics
        control_rate = phys.control_rate
        if abs(control_rate / self.noise.rate - round(control_rate / self.noise.rate)) > 1e-9:
            raise ScenarioError(f"{sc.source}: noise.rate: must divide the control rate")
        self.dt = 1.0 / control_rate
        self.world = World(sc.track, phys.rate, control_rate, phys.solver_iterations, self.gui)
        starts = sc.starts(self.seed)
        self.agents: dict[str, Agent] = {}
        for v in spec.vehicles:
            route = sc.track.route(v.route)
            q = route.path.sample(starts[v.id])
            car = self.world.add_car(v.id)
            car.spawn(q.x, q.y, q.z, q.heading, q.grade, v.speed)
            self.world.register(v.id)
            ctrl = control.create(sc.resolve(v, "controller"), v.params, sc.controller_base(v.id))
            ctrl.reset(v.id, self.seed)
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
            )
            self.agents[v.id] = agent
        self.ids = list(self.agents)
        iu = np.triu_indices(len(self.ids), 1)
        self._pair_index = iu
        self._pairs = [(self.ids[i], self.ids[j]) for i, j in zip(*iu, strict=True)]
        ss = np.random.SeedSequence([self.seed, 0xB0C])
        sense_seed, motion_seed = ss.spawn(2)
        self.sensor = Sensor(self.noise, np.random.default_rng(sense_seed))
        self.motion_rng = np.random.default_rng(motion_seed)
        self.trackers = TrackerBank(self.noise, self.ids, self.ids)
        self.estimates: dict[str, dict[str, Estimate]] = {i: {} for i in self.ids}
        self.t = 0.0
        self.ticks = 0
        self.timing = dict.fromkeys(
            ("sensing", "control", "learning", "lowlevel", "physics", "bookkeeping"), 0.0
        )
        """Wall time per phase of the tick [s] (for ``bullet-cbf bench``; never logged)."""
        self.collisions: list[dict[str, Any]] = []
        self._touching: set[tuple[str, str]] = set()
        self.min_distance = math.inf
        self.min_distance_pair: tuple[str, str] | None = None
        self.controller_errors: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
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
                np.asarray(spec.defaults.alpha, dtype=float),
            )
        self.stop_reason: str | None = None
        """Why the trial ended early (an ``end_trial`` event or :meth:`stop`), else None."""
        self.scripts = EventEngine(spec.events)
        first = next(iter(self.agents.values())).car.params
        self.metrics = TrialMetrics(
            self.ids,
            [a.spec.task for a in self.agents.values()],
            [a.radius for a in self.agents.values()],
            self.dt,
            first.length,
            first.width,
        )
        """min h, deadlock, deviations, TTC and PET of this trial (:mod:`bullet_cbf.metrics`)."""
        self.infeasible_onsets: list[dict[str, Any]] = []
        self._read_states()
        # Everything built so far lives for the whole trial: keep it out of the
        # garbage collector's scans (they cost ~60 µs per tick in the trackers).
        gc.collect()
        gc.freeze()

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
            self.world = None
            # give the trial's objects back to the collector (reset froze them): a hook
            # that forms a cycle with the simulation would otherwise leak it per trial
            gc.unfreeze()

    def __enter__(self) -> Simulation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- one tick ----------------------------------------------------------------------
    def _read_states(self) -> None:
        """True states, route progress and the pair distances: once per tick."""
        for a in self.agents.values():
            a.state = a.car.state()
            a.s, a.lateral = a.route.path.locate((a.state.x, a.state.y), a.s)
            a.sample = a.route.path.sample(a.s)
            a.limit = a.low.speed_limit(a.s)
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

    def observation(self, vehicle: str) -> Observation:
        """What ``vehicle``'s controller would be handed now: its odometry (the state
        read at the end of the last tick) and its own trackers' latest estimates
        (updated at the start of that tick, so one control period older once a tick
        has run); never ground truth of the others."""
        return self._observation(self.agents[vehicle])

    def _observation(self, a: Agent) -> Observation:
        st = a.state
        q, limit = a.sample, a.limit
        merge = math.inf if a.route.merge_s is None else a.route.merge_s - a.s
        me = SelfState(
            position=np.array([st.x, st.y]),
            velocity=np.array([st.vx, st.vy]),
            speed=st.speed,
            heading=st.yaw,
            route_s=a.s,
            route_length=a.route.length,
            tangent=np.array([math.cos(q.heading), math.sin(q.heading)]),
            distance_to_merge=merge,
            speed_limit=limit,
            curvature=q.curvature,
        )
        return Observation(
            t=self.t,
            dt=self.dt,
            vehicle=a.id,
            me=me,
            others=self.estimates[a.id],
            nominal_speed=min(a.nominal, limit),
            alpha=a.alpha,
            safety_radius=a.radius,
            speed_range=(0.0, self.scenario.spec.defaults.speed_max),
            barrier=a.barrier,
            learned=self.learned if a.id == self.observer else {},
            causality=self.causality if a.id == self.observer else {},
        )

    def _decide(self, a: Agent, obs: Observation) -> None:
        """Run the controller; failures and infeasibility become an emergency brake."""
        a.info = {}
        try:
            with control.time_budget(self.controller_timeout):
                out = a.controller.act(obs)
            a.overruns = 0
            brake = None
            if isinstance(out, control.Decision):
                speed, infeasible, a.info = float(out.speed), out.infeasible, dict(out.info)
                brake = out.emergency_brake
            else:
                speed, infeasible = float(out), False
            if not math.isfinite(speed):
                raise ValueError(f"returned a non-finite speed ({speed})")
        except (Exception, control.ControllerTimeout) as exc:
            a.errors += 1
            if isinstance(exc, control.ControllerTimeout):
                a.overruns += 1
                if a.overruns >= OVERRUN_STRIKES:
                    self.stop(
                        f"{a.id}'s controller overran its {self.controller_timeout:g} s "
                        f"time budget {a.overruns} ticks in a row"
                    )
            if len(self.controller_errors) < 100:
                self.controller_errors.append(
                    {
                        "t": round(self.t, 4),
                        "vehicle": a.id,
                        "error": f"{type(exc).__name__}: {exc}",
                        "traceback": traceback.format_exc(limit=3),
                    }
                )
            speed, infeasible, brake = 0.0, True, True
            a.info = {"error": type(exc).__name__}
        if infeasible:
            a.infeasible_steps += 1
            if not a.emergency:
                a.emergency_brakes += 1
                if len(self.infeasible_onsets) < ONSETS_KEPT:
                    self.infeasible_onsets.append({"t": round(self.t, 4), "vehicle": a.id})
        a.emergency = infeasible
        a.cmd = min(max(speed, 0.0), obs.speed_range[1])
        a.unreachable = not infeasible and unreachable(
            a.barrier, obs.me.speed, a.cmd, self.dt, self.lowlevel_params.decel_max
        )
        a.hard_brake = infeasible if brake is None else bool(brake)
        if a.override is not None:  # a scripted event drives this car (bullet_cbf.events)
            a.cmd, a.hard_brake = a.override.command(self, a)

    def step(self) -> Tick:
        """Advance one control tick and return its record."""
        assert self.world is not None, "simulation is closed"
        clock = time.perf_counter
        t0 = clock()
        self.scripts.before_control(self)
        truth = self._truth_array()
        meas = self.last_measurements = self.sensor.measure(self.t, truth)
        self.estimates = self.trackers.update(self.t, meas)
        t1 = clock()
        with control.alarm_handler(self.controller_timeout):  # budgets: once per tick
            for a in self.agents.values():
                self._decide(a, self._observation(a))
        t1b = clock()
        if self.online is not None:
            me = self.agents[self.observer].state
            active = self.agents[self.online.target].info.get("active", "")
            self.learned, self.causality = self.online.update(
                self.t,
                np.array([me.x, me.y]),
                self.estimates[self.observer],
                set(filter(None, str(active).split(";"))),
            )
        t2 = clock()
        noise = self.noise.motion_perturbation(self.motion_rng, len(self.ids))
        for k, a in enumerate(self.agents.values()):
            st = a.state
            exact = a.hard_brake or a.override is not None  # scripted speeds: no motion noise
            cmd = a.cmd if exact else max(a.cmd + noise[k], 0.0)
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
        new = self._record_contacts(contacts)
        self._update_metrics()
        rows = [self._row(a) for a in self.agents.values()]
        self._record_metrics(rows)
        done = self.t >= self.duration - 1e-9
        tick = Tick(self.t, rows, new, done)
        timing = self.timing
        timing["sensing"] += t1 - t0
        timing["control"] += t1b - t1
        timing["learning"] += t2 - t1b
        timing["lowlevel"] += t3 - t2
        timing["physics"] += t4 - t3
        timing["bookkeeping"] += clock() - t4
        self.scripts.after_step(self, tick)  # scripted events fire here (bullet_cbf.events)
        for hook in self.hooks:
            hook(self, tick)
        tick.done = tick.done or self.stop_reason is not None
        return tick

    def stop(self, reason: str) -> None:
        """End the trial after the current tick (``run()`` returns; ``tick.done`` is True)."""
        if self.stop_reason is None:
            self.stop_reason = reason

    def _record_contacts(self, contacts: list) -> list[dict[str, Any]]:
        touching = {(c.a, c.b) for c in contacts}
        new = []
        for c in contacts:
            if (c.a, c.b) not in self._touching:
                ev = {"t": round(c.t, 4), "a": c.a, "b": c.b, "impulse": round(c.impulse, 3)}
                self.collisions.append(ev)
                new.append(ev)
        self._touching = touching
        return new

    def _update_metrics(self) -> None:
        if self._pairs:
            d = self._pair_distances
            k = int(np.argmin(d))
            if d[k] < self.min_distance:
                self.min_distance, self.min_distance_pair = float(d[k]), self._pairs[k]
        for a in self.agents.values():
            if a.completed is None and a.s >= a.goal_s():
                a.completed = self.t
            if not a.off_road and self.scenario.track.off_road(a.state.x, a.state.y, a.lateral):
                a.off_road = True
                self.events.append({"t": self.t, "event": "off_road", "vehicle": a.id})

    def _record_metrics(self, rows: list[dict[str, Any]]) -> None:
        state = np.array(
            [
                (r["x"], r["y"], r["yaw"], a.state.vx, a.state.vy, r["speed"], r["cmd_speed"],
                 r["nominal_speed"], r["infeasible"])
                for a, r in zip(self.agents.values(), rows, strict=True)
            ]
        )  # fmt: skip
        done = np.array([a.completed is not None for a in self.agents.values()])
        reach = np.array([a.unreachable for a in self.agents.values()], dtype=int)
        self.metrics.record(self.t, state, done, reach)

    def _row(self, a: Agent) -> dict[str, Any]:
        st = a.state
        row = {
            "t": self.t,
            "vehicle": a.id,
            "x": st.x,
            "y": st.y,
            "z": st.z,
            "yaw": st.yaw,
            "speed": st.speed,
            "cmd_speed": a.cmd,
            "steer": a.steer,
            "route_s": a.s,
            "lateral": a.lateral,
            "nominal_speed": a.info.get("nominal_speed", min(a.nominal, a.limit)),
            "infeasible": int(a.emergency),
            "off_road": int(a.off_road),
        }
        est = self.estimates.get(self.observer, {}).get(a.id)
        if est is not None:
            row.update(
                est_x=est.position[0],
                est_y=est.position[1],
                est_vx=est.velocity[0],
                est_vy=est.velocity[1],
                est_cov_trace=float(np.trace(est.covariance)),
            )
        else:
            row.update(est_x=None, est_y=None, est_vx=None, est_vy=None, est_cov_trace=None)
        row["active"] = a.info.get("active", "")
        row["solve_us"] = a.info.get("solve_us")
        return row

    # -- whole runs ----------------------------------------------------------------------
    def run(self, progress: bool = False) -> list[Tick]:
        """Step until the duration; return every tick (see :mod:`bullet_cbf.output`)."""
        n = round(self.duration / self.dt)
        ticks = []
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n, unit="tick", desc=self.scenario.spec.name, leave=False)
        for _ in range(n):
            tick = self.step()
            ticks.append(tick)
            if bar is not None:
                bar.update(1)
            if tick.done:
                break
        if bar is not None:
            bar.close()
        return ticks

    def summary(self) -> dict[str, Any]:
        """Metrics of the run so far (the content of ``summary.json``)."""
        from bullet_cbf.output import versions

        task = [a for a in self.agents.values() if a.spec.task]
        task_time = None
        if task and all(a.completed is not None for a in task):
            task_time = max(a.completed for a in task)
        completion = {a.id: a.completed for a in self.agents.values()}
        completion["task"] = task_time
        return {
            "scenario": self.scenario.spec.name,
            "scenario_sha256": self.scenario.sha256,
            "seed": self.seed,
            "versions": versions(),
            "duration": self.t,
            "physics_rate": self.scenario.spec.physics.rate,
            "control_rate": self.scenario.spec.physics.control_rate,
            "controllers": {
                a.id: self.scenario.resolve(a.spec, "controller") for a in self.agents.values()
            },
            "safety_radius": {a.id: a.radius for a in self.agents.values()},
            "collisions": self.collisions,
            "min_distance": None if math.isinf(self.min_distance) else self.min_distance,
            "min_distance_pair": self.min_distance_pair,
            "completion_time": completion,
            "infeasible_steps": {a.id: a.infeasible_steps for a in self.agents.values()},
            "emergency_brakes": {a.id: a.emergency_brakes for a in self.agents.values()},
            "infeasible_onsets": self.infeasible_onsets,
            "barrier": {a.id: a.barrier for a in self.agents.values()},
            **self.metrics.summary(task_time),
            "off_road": [e for e in self.events if e["event"] == "off_road"],
            "events": self.events,
            "stop_reason": self.stop_reason,
            "controller_errors": self.controller_errors,
            "estimation": dict(self.trackers.stats),
            "learning": self._learning_summary(),
        }

    def _learning_summary(self) -> dict[str, Any] | None:
        if self.online is None:
            return None
        out = self.online.summary()
        truth = self.agents[self.online.target].alpha
        out["alpha_true"] = [float(x) for x in truth]
        out["alpha_mse"] = alpha_mse(out["alpha_estimate"], truth)
        return out
