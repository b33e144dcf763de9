"""A car in a running simulation (:class:`Agent`): what its controller is handed
(:meth:`Agent.observe`, estimates only) and how its decision becomes the tick's command
(:meth:`Agent.decide`, within the controller's time budget); the record of one control
tick (:class:`Tick`)."""

from __future__ import annotations

import math
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np

from bullet_cbf import control
from bullet_cbf.cbf import unreachable
from bullet_cbf.observation import Observation, SelfState, TickArrays
from bullet_cbf.scenario import VehicleSpec
from bullet_cbf.sim.log import CarRecord
from bullet_cbf.world.geometry import PathSample
from bullet_cbf.world.lowlevel import LowLevel
from bullet_cbf.world.track import ROUTE_END_MARGIN, Route
from bullet_cbf.world.vehicle import Car, CarState

if TYPE_CHECKING:
    from bullet_cbf.sim.events import Override
    from bullet_cbf.sim.simulation import Simulation


_EMPTY: MappingProxyType = MappingProxyType({})


def read_only(array: np.ndarray) -> np.ndarray:
    """A view of ``array`` that cannot be written (what controllers are handed)."""
    view = array.view()
    view.flags.writeable = False
    return view


def _read_only_mapping(mapping: Any) -> MappingProxyType:
    """``mapping`` as a read-only view (itself when it is one: the trackers' estimates)."""
    return mapping if isinstance(mapping, MappingProxyType) else MappingProxyType(mapping)


OVERRUN_STRIKES = 3
"""Consecutive overruns of a controller's time budget that end the trial [-]: one is a
hiccup (the car brakes for a tick), three in a row a controller that hangs."""


def _from_record(name: str, doc: str) -> property:
    """A read-only view of the car's counter ``name`` in its :class:`CarRecord`."""
    return property(lambda agent: getattr(agent.record, name), doc=doc)


@dataclass
class Agent:
    """A car in a running simulation: its body, route, low level and controller."""

    spec: VehicleSpec
    route: Route
    car: Car
    low: LowLevel
    controller: Any
    """Any object with ``act(observation)`` (:mod:`bullet_cbf.control`)."""
    alpha: np.ndarray
    radius: float
    barrier: str
    """``hocbf``, ``paper`` or ``brake``: how the car's CBF controller enforces its rows."""
    nominal: float
    s: float
    state: CarState | None = None
    lateral: float = 0.0
    cmd: float = 0.0
    steer: float = 0.0
    record: CarRecord = field(default_factory=CarRecord)
    """Its counters over the trial, held by the trial's log (:class:`TrialLog.car`), which
    writes them; the properties below read them."""
    infeasible: bool = False
    """This tick's QP was infeasible or the controller failed (the ``infeasible`` column)."""
    unreachable: bool = False
    """This tick's command is one the car cannot follow (:func:`bullet_cbf.cbf.unreachable`)."""
    errors: int = 0
    overruns: int = 0
    """Consecutive ticks at which the controller overran its time budget."""
    decision: control.Decision | None = None
    """This tick's :class:`~bullet_cbf.control.Decision` (None: a bare speed, or the
    controller failed): what the loop reads of it are its typed fields."""
    sample: PathSample | None = None
    """The route at ``s`` (heading, grade, ...), read once per tick."""
    limit: float = 0.0
    """The curvature speed limit at ``s`` [m/s], read once per tick."""
    override: Override | None = None
    """A scripted command (bullet_cbf.sim.events) that replaces the controller's output."""
    hard_brake: bool = False
    """Emergency brake this tick (infeasible/failed controller, or a scripted hard brake):
    the low level's anti-lock brake at ``decel_max``."""

    @property
    def id(self) -> str:
        return self.spec.id

    # the trial's counters of this car (read-only: the log writes them)
    completed = _from_record("completed", "When it reached its goal [s] (None: not yet).")
    off_road = _from_record("off_road", "It has left the road.")
    infeasible_steps = _from_record("infeasible_steps", "Infeasible or failed ticks.")
    emergency_brakes = _from_record("emergency_brakes", "Infeasibility onsets.")
    override_steps = _from_record("override_steps", "Ticks the brake form overrode.")
    certificate_violations = _from_record("certificate_violations", "h_c < 0 ticks.")

    @property
    def cruise(self) -> float:
        """The nominal speed capped by the curvature limit at ``s`` [m/s] (what the
        controller is asked to follow)."""
        return min(self.nominal, self.limit)

    def goal_s(self) -> float:
        end = self.route.length - ROUTE_END_MARGIN
        if self.route.merge_s is None:
            return end
        return min(self.route.merge_s + self.spec.goal_after_merge, end)

    def observe(self, sim: Simulation) -> Observation:
        """What this car's controller is handed now (:meth:`Simulation.observation`)."""
        a = self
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
        # read-only views: a controller that mutates what it is handed (others.clear())
        # must not change the estimates the log, the learner and the other cars read
        ego = a.id == sim.observer
        return Observation(
            t=sim.t,
            dt=sim.dt,
            vehicle=a.id,
            me=me,
            others=_read_only_mapping(sim.estimates[a.id]),
            nominal_speed=a.cruise,
            alpha=read_only(a.alpha),
            safety_radius=a.radius,
            speed_range=sim.speed_range,
            barrier=a.barrier,
            learned=_read_only_mapping(sim.learned) if ego else _EMPTY,
            causality=_read_only_mapping(sim.causality) if ego else _EMPTY,
            prior_alpha=sim.prior_alpha,
        )

    def decide(self, sim: Simulation, obs: Observation) -> None:
        """Run the controller on ``obs`` within its time budget and set this tick's command;
        failures and infeasibility become an emergency brake (logged in ``sim``)."""
        try:
            with control.time_budget(sim.controller_timeout):
                out = self.controller.act(obs)
        except BaseException as exc:  # SystemExit too; the user's Ctrl-C is not contained
            if not control.contained(exc):
                raise
            out = exc
        self.settle(sim, out)

    def settle(self, sim: Simulation, out: float | control.Decision | BaseException) -> None:
        """Set this tick's command from the controller's output ``out`` — a speed, a
        :class:`~bullet_cbf.control.Decision`, or the exception its call raised (the car
        brakes and the error is logged)."""
        a = self
        a.decision = None
        brake = None
        exc = out if isinstance(out, BaseException) else None
        if exc is None:
            a.overruns = 0
            try:
                if isinstance(out, control.Decision):
                    speed, infeasible, a.decision = float(out.speed), out.infeasible, out
                    brake = out.emergency_brake
                else:
                    speed, infeasible = float(out), False
                if not math.isfinite(speed):
                    raise ValueError(f"returned a non-finite speed ({speed})")
            except BaseException as bad:  # its output's own __float__ may raise anything
                if not control.contained(bad):
                    raise
                exc = bad
        if exc is not None:
            a.errors += 1
            if isinstance(exc, control.ControllerTimeout):
                a.overruns += 1
                if a.overruns >= OVERRUN_STRIKES:
                    sim.stop(
                        f"{a.id}'s controller overran its {sim.controller_timeout:g} s "
                        f"time budget {a.overruns} ticks in a row"
                    )
            sim.log.controller_error(
                {
                    "t": round(sim.t, 4),
                    "vehicle": a.id,
                    "error": f"{type(exc).__name__}: {exc}",
                    "traceback": "".join(traceback.format_exception(exc, limit=3)),
                }
            )
            speed, infeasible, brake = 0.0, True, True
            a.decision = None
        d = a.decision
        sim.log.decided(
            sim.t, a.id, infeasible, infeasible and not a.infeasible,
            d is not None and bool(d.override), d is not None and bool(d.certificate_violation),
        )  # fmt: skip
        a.infeasible = infeasible
        a.cmd = min(max(speed, 0.0), sim.speed_range[1])
        a.unreachable = not infeasible and unreachable(
            a.barrier, a.state.speed, a.cmd, sim.dt, sim.lowlevel_params.decel_max
        )
        a.hard_brake = infeasible if brake is None else bool(brake)
        if a.override is not None:  # a scripted event drives this car (bullet_cbf.sim.events)
            a.cmd, a.hard_brake = a.override.command(sim, a)


def tick_arrays(sim: Simulation) -> TickArrays:
    """Every car's observation of this tick as arrays (what batched controllers read;
    :meth:`~bullet_cbf.control.Controller.act_batch`)."""
    agents = list(sim.agents.values())
    own = np.array(
        [(a.state.x, a.state.y, a.state.vx, a.state.vy, a.state.speed, a.sample.heading,
          a.sample.curvature, a.cruise, a.radius) for a in agents]
    )  # fmt: skip
    heading = own[:, 5]
    return TickArrays(
        t=sim.t,
        dt=sim.dt,
        ids=tuple(sim.ids),
        position=own[:, 0:2],
        velocity=own[:, 2:4],
        speed=own[:, 4],
        tangent=np.stack([np.cos(heading), np.sin(heading)], axis=1),
        curvature=own[:, 6],
        nominal_speed=own[:, 7],
        alpha=tuple(read_only(a.alpha) for a in agents),
        safety_radius=own[:, 8],
        barrier=tuple(a.barrier for a in agents),
        speed_range=sim.speed_range,
        estimates=sim.estimates,
    )


def decide_batches(sim: Simulation) -> dict[str, Any]:
    """Run the batched controllers (:meth:`~bullet_cbf.control.Controller.batch_key`):
    one call per group, within one time budget; each car's output (or the exception
    of its group's call, or of its own ``batch_key``) by id."""
    groups: dict[tuple, list[int]] = {}
    agents = list(sim.agents.values())
    out: dict[str, Any] = {}
    for k, a in enumerate(agents):
        try:
            key = control.batch_key(a.controller)
        except BaseException as exc:  # the controller's own code: its error, its car brakes
            if not control.contained(exc):
                raise
            out[a.id] = exc
            continue
        if key is not None:
            groups.setdefault((type(a.controller), key, a.barrier), []).append(k)
    if not groups:
        return out
    view = tick_arrays(sim)
    for (cls, _, _), cars in groups.items():
        members = [agents[k] for k in cars]
        try:
            with control.time_budget(sim.controller_timeout):
                res = cls.act_batch([a.controller for a in members], view, np.array(cars))
            if len(res) != len(members):
                raise ValueError(f"act_batch returned {len(res)} outputs for {len(members)} cars")
        except BaseException as exc:
            if not control.contained(exc):
                raise
            res = [exc] * len(members)
        out.update((a.id, r) for a, r in zip(members, res, strict=True))
    return out


@dataclass
class Tick:
    """The record of one control tick: one row per vehicle, and the tick's events."""

    t: float
    rows: list[dict[str, Any]]
    collisions: list[dict[str, Any]]
    done: bool


Hook = Callable[["Simulation", Tick], None]
"""Called after every tick with the simulation and the tick's record."""
