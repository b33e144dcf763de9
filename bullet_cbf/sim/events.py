"""Scripted events: the engine that runs a scenario's ``[[events]]`` inside one trial.

The file format, the triggers and the actions (with what each does) are described and
validated at load in :mod:`bullet_cbf.scenario.events`.

Timing.  Triggers are checked on the state at reset and after every tick (time t);
an event whose condition holds at t fires at t, before the controllers decide at t,
so its action shapes the command applied over [t, t + dt].  ``repeat = true`` re-arms
an event once its condition has been false again.  Every firing and every expiry is
recorded in ``sim.log.events`` (``{"t", "event": "scripted" | "expired", "name", ...}``).

Spawning a car mid-run is not supported: the sensors, trackers and the learner are
sized at reset.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import ValidationError

from bullet_cbf import control
from bullet_cbf.cbf import barrier_h
from bullet_cbf.perception.sensing import NoiseParams
from bullet_cbf.scenario.events import (
    ACTION,
    NOISE_FIELDS,
    BarrierTrigger,
    Brake,
    CmsTrigger,
    EndTrial,
    EventSpec,
    NearMergeTrigger,
    NearPointTrigger,
    NoiseBurst,
    PassesTrigger,
    Release,
    SetAlpha,
    SetController,
    SetSpeed,
    TimeTrigger,
)
from bullet_cbf.scenario.validation import ScenarioError, field_path, first_error, validate_strict
from bullet_cbf.world.lowlevel import G
from bullet_cbf.world.road import ROAD_FRICTION

if TYPE_CHECKING:
    from bullet_cbf.sim.agent import Agent
    from bullet_cbf.sim.simulation import Simulation

EPS_T = 1e-9
"""Tolerance on times compared with tick times [s]."""

BRAKE_HEADROOM = 3.0
"""Torque headroom of a scripted (ramp) brake above its requested deceleration [m/s²].

The low level caps the brake torque at m (decel_max − load) r / 4 per wheel, which
assumes equal braking on all four wheels; above ≈ 6.8 m/s² the rear axle, unloaded by
weight transfer (m a h / L), locks and slides, so a cap at the request itself gets
only 7.11 of 8 m/s² (and 7.53 of 9).  While the brake runs, ``decel_max`` is raised to
max(decel_max, a + BRAKE_HEADROOM): the reference ramp, not the torque cap, then sets
the deceleration (measured on the ramp's main lane from 20 m/s, mean over 1 s:
requested 4/6/7/8/9 → 4.08/6.12/7.13/8.11/8.76 m/s²; μg = 9.32 m/s²)."""


# -- run time ----------------------------------------------------------------------------------
def friction_decel(a: Agent) -> float:
    """The friction-limited deceleration μg of a car [m/s²] (μ = tyre × road)."""
    return a.car.params.tyre_friction * ROAD_FRICTION * G


@dataclasses.dataclass
class Override:
    """A scripted command that replaces a car's controller output (see
    :meth:`~bullet_cbf.sim.Agent.decide`)."""

    name: str
    t_fire: float
    """[s]"""
    until: float
    """Expiry time [s] (inf: until released)."""
    speed: float | None = None
    """Forced desired speed [m/s] (``set_speed``)."""
    respect_curves: bool = True
    decel: float | None = None
    """Ramp-down rate [m/s²] (``brake``)."""
    v_fire: float = 0.0
    """Speed when the brake fired [m/s]."""
    hard: bool = False
    """Emergency brake (decel ≥ μg asked: the car gives its anti-lock ``decel_max``)."""

    def command(self, sim: Simulation, a: Agent) -> tuple[float, bool]:
        """(desired speed [m/s], emergency brake?) for the tick starting at ``sim.t``."""
        if self.hard:
            return 0.0, True
        if self.decel is not None:
            # the target at the *end* of the tick, so braking starts on the firing tick
            v = max(0.0, self.v_fire - self.decel * (sim.t + sim.dt - self.t_fire))
        else:
            v = self.speed
            if not self.respect_curves:
                return min(v, sim.scenario.spec.defaults.speed_max), False
        v = min(v, a.limit, sim.scenario.spec.defaults.speed_max)
        return v, False


@dataclasses.dataclass
class _State:
    spec: EventSpec
    name: str
    armed: bool = True
    fired: int = 0


class EventEngine:
    """Runs a scenario's events inside one trial (made by ``Simulation.reset``)."""

    def __init__(self, events: list[EventSpec]) -> None:
        self.states = [_State(e, e.name or f"events[{i}]") for i, e in enumerate(events)]
        self._checked_tick = -1
        self._bursts: list[tuple[str, float, dict[str, float]]] = []  # (name, until, changes)
        self.base_noise: NoiseParams | None = None
        """The noise before the running bursts (restored when the last one ends)."""

    # -- hooks called by Simulation.step -------------------------------------------------------
    def before_control(self, sim: Simulation) -> None:
        """Start of a tick: on the first tick, check the triggers on the spawn state."""
        if self._checked_tick != sim.ticks:
            self._expire(sim)
            self._check(sim)

    def after_step(self, sim: Simulation, tick: Any) -> None:
        """End of a tick (time ``sim.t``, before the hooks): end the timed actions that are
        due, then check every trigger on the new state."""
        self._expire(sim)
        self._check(sim)

    def undo(self, sim: Simulation) -> None:
        """Restore what outlives the trial's objects (the noise) before a reset."""
        if self.base_noise is not None:
            sim.set_noise(self.base_noise)
        self._bursts.clear()
        self.base_noise = None

    # -- triggers --------------------------------------------------------------------------------
    def _check(self, sim: Simulation) -> None:
        self._checked_tick = sim.ticks
        for st in self.states:
            if st.fired and not st.spec.repeat:
                continue
            if self.holds(sim, st.spec.trigger):
                if st.armed:
                    st.armed = False
                    st.fired += 1
                    self.apply(sim, st.spec.action, st.name, st.spec.trigger.type)
            else:
                st.armed = True

    @staticmethod
    def holds(sim: Simulation, tr: Any) -> bool:
        """Whether trigger ``tr`` holds in the current state of ``sim``."""
        if isinstance(tr, TimeTrigger):
            return sim.t >= tr.at - EPS_T
        if isinstance(tr, CmsTrigger):
            return tr.holds(sim.causality.get((tr.target, tr.neighbour)))
        if isinstance(tr, BarrierTrigger):
            a, b = (sim.agents[v] for v in tr.vehicles)
            radius = a.radius if tr.radius is None else tr.radius
            h = barrier_h((a.state.x, a.state.y), (b.state.x, b.state.y), radius)
            return tr.holds(float(h))
        a = sim.agents[tr.vehicle]
        if isinstance(tr, NearPointTrigger):
            return math.hypot(a.state.x - tr.point[0], a.state.y - tr.point[1]) <= tr.distance
        if isinstance(tr, NearMergeTrigger):
            return a.route.merge_s - a.s <= tr.distance
        if isinstance(tr, PassesTrigger):
            return a.s >= tr.route_s
        raise TypeError(f"unknown trigger {tr!r}")  # pragma: no cover

    # -- actions ---------------------------------------------------------------------------------
    def apply(
        self, sim: Simulation, action: Any, name: str = "api", trigger: str = "api"
    ) -> dict[str, Any]:
        """Do ``action`` now (an action model or its dict) and log it; returns the log entry.

        Also the Python API's way to act from a hook:
        ``sim.event_engine.apply(sim, {"type": "brake", "vehicle": "s1", "deceleration": 8})``;
        a bad action is a ScenarioError naming the field, as in a scenario file.
        """
        if isinstance(action, Mapping):
            try:
                action = ACTION.validate_python(dict(action))
            except ValidationError as exc:
                loc, msg = first_error(exc)
                where = f"action.{field_path(loc)}" if loc else "action"
                raise ScenarioError(f"event_engine.apply: {where}: {msg}") from None
        elif not isinstance(getattr(action, "type", None), str):
            raise ScenarioError(
                f"event_engine.apply: action: expected a dict or an action model, got "
                f"{type(action).__name__}"
            )
        vid = getattr(action, "vehicle", None)
        if vid is not None and vid not in sim.agents:
            known = ", ".join(sim.ids)
            raise ScenarioError(
                f"event_engine.apply: action.vehicle: no vehicle '{vid}' (vehicles: {known})"
            )
        entry: dict[str, Any] = {
            "t": sim.t,
            "event": "scripted",
            "name": name,
            "trigger": trigger,
            "action": action.type,
        }
        if vid is not None:
            entry["vehicle"] = vid
        a = sim.agents[vid] if vid is not None else None
        until = math.inf
        if getattr(action, "duration", None) is not None:
            until = sim.t + action.duration
            entry["until"] = round(until, 9)
        if isinstance(action, SetSpeed):
            self._override(
                sim, a, Override(name, sim.t, until, action.speed, action.respect_curves)
            )
            entry["speed"] = action.speed
        elif isinstance(action, Brake):
            v0 = max(a.state.speed, 0.0)
            mu_g = friction_decel(a)
            hard = action.deceleration >= mu_g
            self._override(
                sim,
                a,
                Override(name, sim.t, until, decel=action.deceleration, v_fire=v0, hard=hard),
            )
            limit = action.deceleration + BRAKE_HEADROOM
            if not hard and limit > a.low.params.decel_max:
                a.low.params = dataclasses.replace(a.low.params, decel_max=limit)
            entry.update(
                deceleration=action.deceleration,
                speed=round(v0, 6),
                mode="emergency" if hard else "ramp",
                friction_limit=round(mu_g, 4),
            )
        elif isinstance(action, Release):
            entry["released"] = a.override.name if a.override is not None else None
            self._override(sim, a, None)
        elif isinstance(action, SetController):
            entry["controller"] = action.controller
            try:  # checked at load (it is built once then); a failure now keeps the old one
                ctrl = control.create(
                    action.controller, action.params, sim.scenario.controller_base()
                )
                control.start(ctrl, a.id, sim.seed)
            except Exception as exc:
                entry["error"] = f"{type(exc).__name__}: {exc}"
                sim.log.controller_error(
                    {"t": round(sim.t, 4), "vehicle": a.id, "error": entry["error"]}
                )
            else:
                a.controller = ctrl
        elif isinstance(action, SetAlpha):
            a.alpha = np.asarray(action.alpha, dtype=float)
            entry["alpha"] = list(action.alpha)
        elif isinstance(action, NoiseBurst):
            if not self._bursts:
                self.base_noise = sim.noise
            self._bursts.append((name, until, action.changes()))
            self._apply_bursts(sim)
            entry.update(action.changes())
        elif isinstance(action, EndTrial):
            sim.stop(action.reason or name)
            entry["reason"] = action.reason
        sim.log.event(entry)
        return entry

    def _override(self, sim: Simulation, a: Agent, new: Override | None) -> None:
        a.override = new
        a.low.params = sim.lowlevel_params  # undo a raised brake limit of an earlier brake

    def _expire(self, sim: Simulation) -> None:
        t = sim.t
        for a in sim.agents.values():
            ov = a.override
            if ov is not None and t >= ov.until - EPS_T:
                self._override(sim, a, None)
                sim.log.event({"t": t, "event": "expired", "name": ov.name, "vehicle": a.id})
        if any(t >= until - EPS_T for _, until, _ in self._bursts):
            for name, until, _ in self._bursts:
                if t >= until - EPS_T:
                    sim.log.event({"t": t, "event": "expired", "name": name})
            self._bursts = [b for b in self._bursts if t < b[1] - EPS_T]
            self._apply_bursts(sim)

    # -- noise -------------------------------------------------------------------------------------
    def _apply_bursts(self, sim: Simulation) -> None:
        """sim.noise = the base noise with every running burst applied, in firing order."""
        assert self.base_noise is not None
        if not self._bursts:
            sim.set_noise(self.base_noise)
            self.base_noise = None
            return
        merged = self.base_noise.model_dump()
        for _, _, changes in self._bursts:
            merged.update(changes)
        sim.set_noise(NoiseParams.model_validate(merged))


def burst_noise(noise: NoiseParams, changes: Any, where: str) -> NoiseParams:
    """``noise`` with the fields a ``noise`` event may change replaced by ``changes`` (a
    mapping, validated as such an event's fields without ``duration``); ScenarioError
    naming ``where`` and the field."""
    if not isinstance(changes, Mapping):
        raise ScenarioError(
            f"{where}: expected NoiseParams or a mapping of noise fields, got "
            f"{type(changes).__name__}"
        )
    if "type" in changes or "duration" in changes:
        key = "type" if "type" in changes else "duration"
        raise ScenarioError(f"{where}: {key}: not a noise field ({', '.join(NOISE_FIELDS)})")
    try:
        burst = validate_strict(NoiseBurst, {"type": "noise", **changes})
    except ScenarioError as exc:
        raise ScenarioError(f"{where}: {exc}") from None
    except ValidationError as exc:
        loc, msg = first_error(exc, f"unknown key (noise fields: {', '.join(NOISE_FIELDS)})")
        raise ScenarioError(f"{where}: {field_path(loc)}: {msg}") from None
    return NoiseParams.model_validate(noise.model_dump() | burst.changes())
