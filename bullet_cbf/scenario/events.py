"""The ``[[events]]`` of a scenario file: pydantic models of triggers and actions, and checks.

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
  a + :data:`bullet_cbf.sim.events.BRAKE_HEADROOM` while the brake runs so that the low
  level can follow;
* ``release`` — ``vehicle``: end a ``set_speed`` / ``brake`` (the controller drives again);
* ``set_controller`` — ``vehicle``, ``controller`` (a spec), ``params``: a new
  controller from the next tick;
* ``set_alpha`` — ``vehicle``, ``alpha`` [1/s]: the car's safety behaviour vector;
* ``noise`` — any of ``position_std``, ``speed_std``, ``heading_std``, ``dropout``,
  ``range``, ``motion_std`` (see :class:`bullet_cbf.perception.sensing.NoiseParams`), optional
  ``duration`` [s] (default: the rest of the trial): what the sensors and the drivers'
  motion noise become; the trackers keep their tuning (an unmodelled burst);
* ``end_trial`` — optional ``reason``: the trial ends after this tick.

:class:`EventSpec` validates one entry on its own; :func:`check_events` does the checks
that need the whole scenario (vehicle ids, routes, learning target, controller params).
The engine that runs the events is :mod:`bullet_cbf.sim.events` (which re-exports these
names).  This module must not import :mod:`bullet_cbf.sim` or, at import time,
:mod:`bullet_cbf.scenario.load` (which imports it).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Annotated, Any, Literal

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

from bullet_cbf.perception.sensing import NoiseParams

if TYPE_CHECKING:
    from bullet_cbf.scenario.load import Scenario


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
"""The :class:`~bullet_cbf.perception.sensing.NoiseParams` fields a ``noise`` action may change."""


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


def _tuples(value: Any) -> Any:
    """``value`` with every list, at any depth, turned into a tuple."""
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return tuple(_tuples(v) for v in value)
    return value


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
            if not isinstance(tag, str) or tag not in models:
                raise ValueError(f"unknown {kind} type '{tag}' (known: {', '.join(models)})")
            # the handler validates this Python value (strictly, when the scenario is): an
            # array of the file must still fill a tuple field
            value = _tuples(value)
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
    from bullet_cbf.scenario.load import ScenarioError, basis_terms, check_controller

    src, spec = sc.source, sc.spec
    ids = set(sc.vehicle_ids)
    names: dict[str, int] = {}
    # every controller (and its q) a car may have during the trial: for the α checks
    bases: dict[str, list[tuple[str, str, int | None]]] = {}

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
            params = check_controller(
                ac.controller, ac.params, f"{where}.action", sc.controller_base(), build=True
            )
            q = basis_terms(params)
            alpha = sc.resolve(sc.vehicle(ac.vehicle), "alpha")
            if q is not None and len(alpha) > q:
                raise ScenarioError(
                    f"{where}.action.controller: {ac.controller} has q = {q}, but "
                    f"{ac.vehicle}'s α has {len(alpha)} terms"
                )
            bases.setdefault(ac.vehicle, []).append((f"events[{i}]", ac.controller, q))
        elif isinstance(ac, NoiseBurst):
            if not ac.changes():
                raise ScenarioError(f"{where}.action: a noise action changes nothing")
            try:
                NoiseParams.model_validate({**spec.noise, **ac.changes()})
            except ValidationError as exc:  # pragma: no cover - fields are bounded above
                raise ScenarioError(f"{where}.action: {exc.errors()[0]['msg']}") from None
    _check_alpha_events(sc, bases)


def _check_alpha_events(sc: Scenario, bases: dict[str, list[tuple[str, str, int | None]]]) -> None:
    """A ``set_alpha`` must fit the basis (q) of every controller its car may have."""
    from bullet_cbf.scenario.load import ScenarioError, basis_terms, check_controller

    for i, ev in enumerate(sc.spec.events):
        ac = ev.action
        if not isinstance(ac, SetAlpha):
            continue
        v = sc.vehicle(ac.vehicle)
        spec = sc.resolve(v, "controller")
        first = basis_terms(check_controller(spec, v.params, "", sc.controller_base(v.id)))
        k = sc.vehicle_ids.index(v.id)
        for where, name, q in [(f"vehicles[{k}]", spec, first), *bases.get(v.id, [])]:
            if q is not None and len(ac.alpha) > q:
                raise ScenarioError(
                    f"{sc.source}: events[{i}].action.alpha: {len(ac.alpha)} terms, but "
                    f"{v.id}'s controller {name} ({where}) has q = {q}"
                )
