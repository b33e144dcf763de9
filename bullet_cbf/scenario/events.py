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
  [m] (default: a's safety radius): h_ab of :func:`bullet_cbf.cbf.barrier_h` crosses it.

Actions:

* ``set_speed`` — ``vehicle``, ``speed`` [m/s], optional ``duration`` [s] (default: until
  a ``release``), ``respect_curves`` (default true: capped by the curvature limit);
* ``brake`` — ``vehicle``, ``deceleration`` [m/s²], optional ``duration`` [s] (default:
  stay stopped until a ``release``).  At or above the friction limit μg the car
  makes the emergency brake (the low level's anti-lock brake at its ``decel_max``,
  8 m/s²: no car brakes harder than friction allows);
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

:class:`EventSpec` validates one entry on its own; the checks that need the whole
scenario (vehicle ids, routes, learning target, controller parameters) are
:func:`bullet_cbf.scenario.checks.check_events`, and the engine that runs the events is
:mod:`bullet_cbf.sim.events`.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    Field,
    TypeAdapter,
    ValidationError,
    WrapValidator,
    model_validator,
)
from pydantic_core import InitErrorDetails

from bullet_cbf.scenario.validation import Model

PosFloat = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]


# -- triggers ------------------------------------------------------------------------------
class TimeTrigger(Model):
    type: Literal["time"]
    at: NonNeg
    """Fire at the first tick with t ≥ at [s]."""


class NearPointTrigger(Model):
    type: Literal["near_point"]
    vehicle: str
    point: tuple[float, float]
    """(x, y) [m], world frame."""
    distance: PosFloat
    """[m]"""


class NearMergeTrigger(Model):
    type: Literal["near_merge"]
    vehicle: str
    distance: float
    """Fire when distance_to_merge ≤ distance [m] (negative: that far past the merge)."""


class PassesTrigger(Model):
    type: Literal["passes"]
    vehicle: str
    route_s: NonNeg
    """Fire when the car's arc length along its route ≥ route_s [m]."""


class _Threshold(Model):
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
class SetSpeed(Model):
    type: Literal["set_speed"]
    vehicle: str
    speed: Annotated[float, Field(ge=0, le=40)]
    """Forced desired speed [m/s] (no motion noise)."""
    duration: PosFloat | None = None
    """[s]; None: until a ``release`` (or another override)."""
    respect_curves: bool = True
    """Cap by the curvature speed limit."""


class Brake(Model):
    type: Literal["brake"]
    vehicle: str
    deceleration: Annotated[float, Field(gt=0, le=100)]
    """Requested deceleration [m/s²]; ≥ μg ⇒ the emergency brake (anti-lock, ``decel_max``)."""
    duration: PosFloat | None = None
    """[s]; None: stay stopped until a ``release``."""


class Release(Model):
    type: Literal["release"]
    vehicle: str


class SetController(Model):
    type: Literal["set_controller"]
    vehicle: str
    controller: str
    """A controller spec (see :mod:`bullet_cbf.control`)."""
    params: dict[str, Any] = Field(default_factory=dict)


class SetAlpha(Model):
    type: Literal["set_alpha"]
    vehicle: str
    alpha: Annotated[tuple[NonNeg, ...], Field(min_length=1)]
    """Safety behaviour vector α [1/s] (h scaled by R²)."""


NOISE_FIELDS = ("position_std", "speed_std", "heading_std", "dropout", "range", "motion_std")
"""The :class:`~bullet_cbf.perception.sensing.NoiseParams` fields a ``noise`` action may change."""


class NoiseBurst(Model):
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


class EndTrial(Model):
    type: Literal["end_trial"]
    reason: str = ""


TRIGGERS: dict[str, type[Model]] = {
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
ACTIONS: dict[str, type[Model]] = {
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


def _tagged(kind: str, models: dict[str, type[Model]]) -> WrapValidator:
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
ACTION = TypeAdapter(Action)
"""Validates one action given as a dict (``ACTION.validate_python``): the Python API's
``sim.event_engine.apply(sim, {...})``."""


class EventSpec(Model):
    """One ``[[events]]`` entry: when ``trigger`` holds, do ``action``."""

    name: Annotated[str, Field(min_length=1)] | None = None
    """Shown in the log; default ``events[i]``."""
    trigger: Trigger
    action: Action
    repeat: bool = False
    """Fire again each time the condition holds after having been false."""
