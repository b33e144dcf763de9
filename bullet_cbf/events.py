"""Scripted events: triggers and actions in scenario files, and the engine that runs them.

A scenario's ``[[events]]`` array lists events; each has a ``trigger`` (when) and an
``action`` (what), both tables with a ``type``::

    [[events]]
    name = "s1 brakes"                      # optional; default "events[i]"
    trigger = { type = "near_merge", vehicle = "ego", distance = 30.0 }
    action = { type = "brake", vehicle = "s1", deceleration = 8.0 }
    repeat = false                          # fire once (the default)

Triggers (evaluated on the true state: the script is the experimenter, not a driver):

* ``time`` — ``at`` [s]: t ≥ at;
* ``near_point`` — ``vehicle``, ``point`` = [x, y] [m], ``distance`` [m]: the car's
  centre within ``distance`` of the point;
* ``near_merge`` — ``vehicle``, ``distance`` [m]: distance_to_merge ≤ distance
  (route distance to the route's merge point, negative once past);
* ``passes`` — ``vehicle``, ``route_s`` [m]: the car's arc length ≥ route_s;
* ``cms`` — ``target``, ``neighbour``, ``above`` or ``below`` [-]: the ego's CMS index
  ``sim.causality[(target, neighbour)]`` crosses the threshold (needs ``[learning]``
  with that target);
* ``barrier`` — ``vehicles`` = [a, b], ``above`` or ``below`` [-], optional ``radius``
  [m] (default: a's safety radius): h_ab of :func:`bullet_cbf.cbf.barrier` crosses it.

Actions:

* ``set_speed`` — ``vehicle``, ``speed`` [m/s], optional ``duration`` [s] (default: until
  a ``release``), ``respect_curves`` (default true: capped by the curvature limit);
* ``brake`` — ``vehicle``, ``deceleration`` [m/s²], optional ``duration`` [s] (default:
  stay stopped until a ``release``).  At or above the friction limit μg the car
  brakes with full torque (the emergency brake: locked wheels, friction limited);
  below it the desired speed ramps down, v(t) = max(0, v_fire − a (t − t_fire)), and
  the car's service-brake limit (``LowLevelParams.decel_max``) is raised to
  a + :data:`BRAKE_HEADROOM` while the brake runs so that the low level can follow;
* ``release`` — ``vehicle``: end a ``set_speed`` / ``brake`` (the controller drives again);
* ``set_controller`` — ``vehicle``, ``controller`` (a spec), ``params``: a new
  controller from the next tick;
* ``set_alpha`` — ``vehicle``, ``alpha`` [1/s]: the car's safety behaviour vector;
* ``noise`` — any of ``position_std``, ``speed_std``, ``heading_std``, ``dropout``,
  ``range``, ``motion_std`` (see :class:`bullet_cbf.sensing.NoiseParams`), optional
  ``duration`` [s] (default: the rest of the trial): what the sensors and the drivers'
  motion noise become; the trackers keep their tuning (an unmodelled burst);
* ``end_trial`` — optional ``reason``: the trial ends after this tick.

Timing.  Triggers are checked on the state at reset and after every tick (time t);
an event whose condition holds at t fires at t, before the controllers decide at t,
so its action shapes the command applied over [t, t + dt].  ``repeat = true`` re-arms
an event once its condition has been false again.  Every firing and every expiry is
appended to ``sim.events`` (``{"t", "event": "scripted" | "expired", "name", ...}``).

Spawning a car mid-run is not supported: the sensors, trackers and the learner are
sized at reset.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    WrapValidator,
    model_validator,
)
from pydantic_core import InitErrorDetails

from bullet_cbf import control
from bullet_cbf.cbf import barrier
from bullet_cbf.lowlevel import G
from bullet_cbf.sensing import NoiseParams
from bullet_cbf.track import ROAD_FRICTION

if TYPE_CHECKING:
    from bullet_cbf.scenario import Scenario
    from bullet_cbf.sim import Agent, Simulation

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


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


PosFloat = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]


# -- triggers ------------------------------------------------------------------------------
class TimeTrigger(_Model):
    type: Literal["time"]
    at: NonNeg
    """Fire at the first tick with t ≥ at [s]."""


class NearPointTrigger(_Model):
    type: Literal["near_point"]
    vehicle: str
    point: tuple[float, float]
    """(x, y) [m], world frame."""
    distance: PosFloat
    """[m]"""


class NearMergeTrigger(_Model):
    type: Literal["near_merge"]
    vehicle: str
    distance: float
    """Fire when distance_to_merge ≤ distance [m] (negative: that far past the merge)."""


class PassesTrigger(_Model):
    type: Literal["passes"]
    vehicle: str
    route_s: NonNeg
    """Fire when the car's arc length along its route ≥ route_s [m]."""


class _Threshold(_Model):
    above: float | None = None
    """Fire when the value ≥ above."""
    below: float | None = None
    """Fire when the value ≤ below."""

    @model_validator(mode="after")
    def _one(self) -> _Threshold:
        if (self.above is None) == (self.below is None):
            raise ValueError("give exactly one of 'above' or 'below'")
        return self

    def holds(self, value: float | None) -> bool:
        if value is None or not math.isfinite(value):
            return False
        return value >= self.above if self.above is not None else value <= self.below


class CmsTrigger(_Threshold):
    type: Literal["cms"]
    target: str
    neighbour: str
    """The ego's CMS index of (target, neighbour) [-] (``sim.causality``)."""


class BarrierTrigger(_Threshold):
    type: Literal["barrier"]
    vehicles: tuple[str, str]
    radius: PosFloat | None = None
    """R of h = (d² − R²)/R² [m]; default: the first car's safety radius."""


# -- actions -------------------------------------------------------------------------------
class SetSpeed(_Model):
    type: Literal["set_speed"]
    vehicle: str
    speed: Annotated[float, Field(ge=0, le=40)]
    """Forced desired speed [m/s] (no motion noise)."""
    duration: PosFloat | None = None
    """[s]; None: until a ``release`` (or another override)."""
    respect_curves: bool = True
    """Cap by the curvature speed limit."""


class Brake(_Model):
    type: Literal["brake"]
    vehicle: str
    deceleration: Annotated[float, Field(gt=0, le=100)]
    """Requested deceleration [m/s²]; ≥ μg ⇒ full-torque (emergency) brake."""
    duration: PosFloat | None = None
    """[s]; None: stay stopped until a ``release``."""


class Release(_Model):
    type: Literal["release"]
    vehicle: str


class SetController(_Model):
    type: Literal["set_controller"]
    vehicle: str
    controller: str
    """A controller spec (see :mod:`bullet_cbf.control`)."""
    params: dict[str, Any] = Field(default_factory=dict)


class SetAlpha(_Model):
    type: Literal["set_alpha"]
    vehicle: str
    alpha: Annotated[tuple[NonNeg, ...], Field(min_length=1)]
    """Safety behaviour vector α [1/s] (h scaled by R²)."""


NOISE_FIELDS = ("position_std", "speed_std", "heading_std", "dropout", "range", "motion_std")
"""The :class:`~bullet_cbf.sensing.NoiseParams` fields a ``noise`` action may change."""


class NoiseBurst(_Model):
    type: Literal["noise"]
    duration: PosFloat | None = None
    """[s]; None: the rest of the trial."""
    position_std: NonNeg | None = None
    speed_std: NonNeg | None = None
    heading_std: NonNeg | None = None
    dropout: Annotated[float, Field(ge=0, le=1)] | None = None
    range: PosFloat | None = None
    motion_std: NonNeg | None = None

    def changes(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in NOISE_FIELDS if getattr(self, k) is not None}


class EndTrial(_Model):
    type: Literal["end_trial"]
    reason: str = ""


TRIGGERS: dict[str, type[_Model]] = {
    m.model_fields["type"].annotation.__args__[0]: m
    for m in (
        TimeTrigger,
        NearPointTrigger,
        NearMergeTrigger,
        PassesTrigger,
        CmsTrigger,
        BarrierTrigger,
    )
}
ACTIONS: dict[str, type[_Model]] = {
    m.model_fields["type"].annotation.__args__[0]: m
    for m in (SetSpeed, Brake, Release, SetController, SetAlpha, NoiseBurst, EndTrial)
}


def _tagged(kind: str, models: dict[str, type[_Model]]) -> WrapValidator:
    """Dispatch on ``type`` with a clear unknown-type error and field errors located at
    ``…action.deceleration`` (pydantic would put the tag in the path: ``action.brake.…``)."""

    def validate(value: Any, handler: Any) -> Any:
        if not isinstance(value, dict | BaseModel):
            raise ValueError(f"must be a table with a 'type' (one of: {', '.join(models)})")
        if isinstance(value, dict):
            tag = value.get("type")
            if tag is None:
                raise ValueError(f"missing 'type' (one of: {', '.join(models)})")
            if tag not in models:
                raise ValueError(f"unknown {kind} type '{tag}' (known: {', '.join(models)})")
        try:
            return handler(value)
        except ValidationError as exc:
            errs = [
                InitErrorDetails(
                    type=e["type"],
                    loc=e["loc"][1:] if e["loc"] and e["loc"][0] in models else e["loc"],
                    input=e["input"],
                    ctx=e.get("ctx", {}),
                )
                for e in exc.errors()
            ]
            raise ValidationError.from_exception_data(exc.title, errs) from None

    return WrapValidator(validate)


Trigger = Annotated[
    TimeTrigger | NearPointTrigger | NearMergeTrigger | PassesTrigger | CmsTrigger | BarrierTrigger,
    Field(discriminator="type"),
    _tagged("trigger", TRIGGERS),
]
Action = Annotated[
    SetSpeed | Brake | Release | SetController | SetAlpha | NoiseBurst | EndTrial,
    Field(discriminator="type"),
    _tagged("action", ACTIONS),
]
_ACTION = TypeAdapter(Action)


class EventSpec(_Model):
    """One ``[[events]]`` entry: when ``trigger`` holds, do ``action``."""

    name: Annotated[str, Field(min_length=1)] | None = None
    """Shown in the log; default ``events[i]``."""
    trigger: Trigger
    action: Action
    repeat: bool = False
    """Fire again each time the condition holds after having been false."""


# -- load-time checks ------------------------------------------------------------------------
def check_events(sc: Scenario) -> None:
    """Cross-field checks of ``sc.spec.events``; raises ScenarioError naming the field."""
    from bullet_cbf.scenario import ScenarioError, _fmt_loc

    src, spec = sc.source, sc.spec
    ids = set(sc.vehicle_ids)
    names: dict[str, int] = {}

    for i, ev in enumerate(spec.events):
        where = f"{src}: events[{i}]"

        def need(vid: str, field: str, where: str = where) -> None:
            if vid not in ids:
                raise ScenarioError(
                    f"{where}.{field}: no vehicle '{vid}' (vehicles: {', '.join(sc.vehicle_ids)})"
                )

        name = ev.name or f"events[{i}]"
        if name in names:
            raise ScenarioError(
                f"{where}.name: duplicate name '{name}' (also events[{names[name]}])"
            )
        names[name] = i
        tr, ac = ev.trigger, ev.action
        if isinstance(tr, NearPointTrigger | NearMergeTrigger | PassesTrigger):
            need(tr.vehicle, "trigger.vehicle")
            route = sc.track.route(sc.vehicle(tr.vehicle).route)
            if isinstance(tr, NearMergeTrigger) and route.merge_s is None:
                raise ScenarioError(
                    f"{where}.trigger.vehicle: route '{route.name}' of '{tr.vehicle}' "
                    "has no merge point"
                )
            if isinstance(tr, PassesTrigger) and tr.route_s > route.length:
                raise ScenarioError(
                    f"{where}.trigger.route_s: {tr.route_s} m is beyond the end of route "
                    f"'{route.name}' ({route.length:.1f} m long)"
                )
        elif isinstance(tr, CmsTrigger):
            need(tr.target, "trigger.target")
            need(tr.neighbour, "trigger.neighbour")
            if spec.learning.target != tr.target:
                raise ScenarioError(
                    f"{where}.trigger.target: CMS indices exist only for the learning target "
                    f"(learning.target = {spec.learning.target!r})"
                )
            if tr.neighbour == tr.target:
                raise ScenarioError(f"{where}.trigger.neighbour: must differ from the target")
        elif isinstance(tr, BarrierTrigger):
            for k, vid in enumerate(tr.vehicles):
                need(vid, f"trigger.vehicles[{k}]")
            if tr.vehicles[0] == tr.vehicles[1]:
                raise ScenarioError(f"{where}.trigger.vehicles: two different cars needed")
        if hasattr(ac, "vehicle"):
            need(ac.vehicle, "action.vehicle")
        if isinstance(ac, SetController):
            try:
                cls = control.resolve(ac.controller)
            except control.ControllerError as exc:
                raise ScenarioError(f"{where}.action.controller: {exc}") from None
            model = getattr(cls, "Params", None)
            if isinstance(model, type) and issubclass(model, BaseModel):
                try:
                    model.model_validate(ac.params)
                except ValidationError as exc:
                    err = exc.errors()[0]
                    msg = "unknown parameter" if err["type"] == "extra_forbidden" else err["msg"]
                    raise ScenarioError(
                        f"{where}.action.params.{_fmt_loc(err['loc'])}: {msg}"
                    ) from None
        elif isinstance(ac, NoiseBurst):
            if not ac.changes():
                raise ScenarioError(f"{where}.action: a noise action changes nothing")
            try:
                NoiseParams.model_validate({**spec.noise, **ac.changes()})
            except ValidationError as exc:  # pragma: no cover - fields are bounded above
                raise ScenarioError(f"{where}.action: {exc.errors()[0]['msg']}") from None


# -- run time ----------------------------------------------------------------------------------
def friction_decel(a: Agent) -> float:
    """The friction-limited deceleration μg of a car [m/s²] (μ = tyre × road)."""
    return a.car.params.tyre_friction * ROAD_FRICTION * G


@dataclasses.dataclass
class Override:
    """A scripted command that replaces a car's controller output (see ``Simulation._decide``)."""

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
    """Full-torque brake (decel ≥ μg)."""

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
        v = min(v, a.low.speed_limit(a.s), sim.scenario.spec.defaults.speed_max)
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
            self._set_noise(sim, self.base_noise)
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
            h = barrier((a.state.x, a.state.y), (b.state.x, b.state.y), radius)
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
        ``sim.scripts.apply(sim, {"type": "brake", "vehicle": "s1", "deceleration": 8})``.
        """
        if isinstance(action, dict):
            action = _ACTION.validate_python(action)
        vid = getattr(action, "vehicle", None)
        if vid is not None and vid not in sim.agents:
            raise KeyError(f"no vehicle '{vid}' (vehicles: {', '.join(sim.ids)})")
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
            ctrl = control.create(action.controller, action.params)
            ctrl.reset(a.id, sim.seed)
            a.controller = ctrl
            entry["controller"] = action.controller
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
        sim.events.append(entry)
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
                sim.events.append({"t": t, "event": "expired", "name": ov.name, "vehicle": a.id})
        if any(t >= until - EPS_T for _, until, _ in self._bursts):
            for name, until, _ in self._bursts:
                if t >= until - EPS_T:
                    sim.events.append({"t": t, "event": "expired", "name": name})
            self._bursts = [b for b in self._bursts if t < b[1] - EPS_T]
            self._apply_bursts(sim)

    # -- noise -------------------------------------------------------------------------------------
    def _apply_bursts(self, sim: Simulation) -> None:
        """sim.noise = the base noise with every running burst applied, in firing order."""
        assert self.base_noise is not None
        if not self._bursts:
            self._set_noise(sim, self.base_noise)
            self.base_noise = None
            return
        merged = self.base_noise.model_dump()
        for _, _, changes in self._bursts:
            merged.update(changes)
        self._set_noise(sim, NoiseParams.model_validate(merged))

    @staticmethod
    def _set_noise(sim: Simulation, noise: NoiseParams) -> None:
        # Sensing reads these every sample and the motion noise reads sim.noise every tick;
        # the random streams draw the same numbers whatever the values (bullet_cbf.sensing).
        sim.noise = noise
        sim.sensor.params = noise
        sim.sensor._std = noise.measurement_std
