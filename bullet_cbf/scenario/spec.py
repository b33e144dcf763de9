"""The schema of a scenario file: one frozen pydantic model per section.

A scenario names the track and its parameters, the physics and control rates, the
duration and seed, the noise, the ego's learning, the vehicles (id, route, start,
speed, controller and its parameters, α, safety radius) and the scripted events
(:mod:`bullet_cbf.scenario.events`).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from bullet_cbf.cbf import DEFAULT_ALPHA, DEFAULT_BARRIER
from bullet_cbf.learning.algorithm2 import DEFAULTS as ALGORITHM2
from bullet_cbf.learning.algorithm2 import LearningDefaults
from bullet_cbf.scenario.events import EventSpec
from bullet_cbf.scenario.validation import Model
from bullet_cbf.world.track import TRACKS, Track

PosFloat = Annotated[float, Field(gt=0)]
Barrier = Literal["hocbf", "paper", "brake"]

MAX_DURATION = 3600.0
"""The longest trial a scenario (or ``--duration``) may ask for [s]."""
MIN_CONTROLLER_TIMEOUT = 1e-3
"""The shortest budget of one controller call [s]: below a millisecond the interval
timer's own latency and Python's signal handling are a large part of the budget."""
MAX_VEHICLES = 100
"""The most vehicles a scenario may have (checked before anything else is validated)."""
MAX_EVENTS = 1000
"""The most ``[[events]]`` a scenario may have (checked likewise)."""


class TrackSpec(Model):
    """Which track, and its geometry parameters (see :mod:`bullet_cbf.world.track`)."""

    type: Literal["roundabout", "ramp_merge"]
    radius: Annotated[float, Field(ge=10, le=500)] | None = None
    """Roundabout centreline radius [m]."""
    lane_width: Annotated[float, Field(ge=2.5, le=10)] | None = None
    """[m] (a car is 1.8 m wide)"""
    arm_length: Annotated[float, Field(ge=20, le=2000)] | None = None
    """Roundabout arm length [m]."""
    height: Annotated[float, Field(gt=0, le=20)] | None = None
    """Ramp overpass height above the main lane [m]."""
    grade: Annotated[float, Field(ge=0.005, le=0.12)] | None = None
    """Ramp descent grade [-] (at least 0.5 %: the ramp is height/grade long)."""
    merge_angle: Annotated[float, Field(gt=0, lt=45)] | None = None
    """Angle of the ramp's approach to the main lane [deg]."""

    def build(self) -> Track:
        kwargs = {k: v for k, v in self.model_dump().items() if k != "type" and v is not None}
        allowed = {
            "roundabout": {"radius", "lane_width", "arm_length"},
            "ramp_merge": {"lane_width", "height", "grade", "merge_angle"},
        }[self.type]
        extra = sorted(set(kwargs) - allowed)
        if extra:
            raise ValueError(f"'{extra[0]}' does not apply to a {self.type} track")
        return TRACKS[self.type](**kwargs)


class PhysicsSpec(Model):
    rate: Annotated[float, Field(ge=30, le=1000)] = 60.0
    """Physics rate [Hz]."""
    control_rate: Annotated[float, Field(ge=1, le=100)] = 20.0
    """Control rate [Hz]; must divide the physics rate."""
    solver_iterations: Annotated[int, Field(ge=1, le=500)] = 20
    """pybullet's constraint-solver iterations per physics step [-].  They set most of a
    step's cost (≈ 5.6 µs each on ≈ 225 µs fixed).  20 is the lowest count that passes
    every physical test (braking to 8 m/s², the ring lap, climbing, contacts; the
    suite) with a margin: at 15 they pass too (only a slow test pinning one seed's
    min h moved); at 10 the emergency brake falls short of 8 m/s² (CHANGELOG.md has the
    count's history)."""

    @model_validator(mode="after")
    def _divides(self) -> PhysicsSpec:
        ratio = self.rate / self.control_rate
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError("physics rate must be an integer multiple of control_rate")
        return self


class StartSpec(Model):
    """Where a car starts: an arc length on its route, or a random distance to the merge."""

    s: Annotated[float, Field(ge=0)] | None = None
    """Arc length along the route [m]."""
    distance_to_merge: (
        tuple[Annotated[float, Field(ge=0)], Annotated[float, Field(ge=0)]]
        | Annotated[float, Field(ge=0)]
        | None
    ) = None
    """Distance before the route's merge point [m]; a [lo, hi] pair is drawn uniformly."""

    @model_validator(mode="after")
    def _one(self) -> StartSpec:
        if (self.s is None) == (self.distance_to_merge is None):
            raise ValueError("give exactly one of 's' or 'distance_to_merge'")
        d = self.distance_to_merge
        if isinstance(d, tuple) and d[0] > d[1]:
            raise ValueError("distance_to_merge range must be [low, high] with low <= high")
        return self


class VehicleSpec(Model):
    id: Annotated[str, Field(min_length=1, pattern=r"^[A-Za-z0-9_]+$")]
    """Letters, digits and _ (no "-": it joins the two ids of a pair key, "a-b")."""
    route: str
    start: StartSpec
    speed: Annotated[float, Field(ge=0, le=40)] = 0.0
    """Initial speed [m/s]."""
    controller: str | None = None
    params: dict[str, Any] = Field(default_factory=dict)
    """Controller parameters (checked by the controller)."""
    nominal_speed: Annotated[float, Field(ge=0, le=40)] | None = None
    """Cruise speed [m/s] (default from [defaults])."""
    alpha: tuple[Annotated[float, Field(ge=0)], ...] | None = None
    """Safety behaviour vector α [1/s] (h scaled by R², see bullet_cbf.cbf)."""
    safety_radius: PosFloat | None = None
    """R_safe [m]."""
    barrier: Barrier | None = None
    """How the car enforces its CBF rows (default from [defaults]; see bullet_cbf.cbf)."""
    task: bool = False
    """Counts towards the task completion time."""
    goal_after_merge: Annotated[float, Field(ge=0)] = 20.0
    """The car has completed when this far past its merge point [m] (route end if none)."""


class LearningSpec(Model):
    """The scenario's ``[learning]`` section (all optional; see bullet_cbf.sim.online).

    The Algorithm 2 entries (``ridge``, ``delta_*``) take their defaults and their rules
    from :class:`bullet_cbf.learning.LearningDefaults` (one source)."""

    target: str | None = None
    """Vehicle whose α the ego learns (None: no online learning)."""
    observer: str | None = None
    """Vehicle that learns (default: the first vehicle, the ego)."""
    window: Annotated[int, Field(ge=6, le=1000)] = 30
    """CMS sliding window T [ticks] (1.5 s at 20 Hz)."""
    threshold: Annotated[float, Field(ge=0, le=1)] = 0.5
    """ε_R: a pair is causal while its CMS index exceeds this [-]."""
    embedding: Annotated[int, Field(ge=2, le=10)] = 3
    """Delay-embedding length E [ticks]."""
    lag: Annotated[int, Field(ge=0, le=1000)] = 0
    """Alignment [ticks]: tick s is labelled with the index of the window ending at
    s + lag (0: the window ending at s)."""
    gate_closing_speed: Annotated[float, Field(gt=0)] | None = None
    """v_c of the proximity gate [m/s]: the largest relative speed of two cars (None:
    no gate). See the module doc."""
    gate_alpha_min: tuple[Annotated[float, Field(ge=0)], ...] = (0.1, 0.005)
    """α_min of the proximity gate [1/s]: the least α a driver may have (h scaled by R²)."""
    ridge: Annotated[float, Field(ge=0)] = ALGORITHM2.ridge
    """Algorithm 2 ridge r [-]."""
    delta_c: Annotated[float, Field(gt=0)] = ALGORITHM2.delta_c
    """Constraint-satisfaction gate δ_c [1/s]."""
    delta_f: Annotated[float, Field(gt=0)] = ALGORITHM2.delta_f
    """Interaction gate: |f̂| ≤ δ_f counts as f̂ ≈ 0 [1/s]."""
    delta_rmse: Annotated[float, Field(gt=0)] = ALGORITHM2.delta_rmse
    """Temporal-consistency gate δ_rmse [1/s]."""

    @model_validator(mode="after")
    def _gates(self) -> LearningSpec:
        # the learner's own rules (δ_f ≤ δ_c, ...), checked at load
        LearningDefaults(
            ridge=self.ridge, delta_c=self.delta_c, delta_f=self.delta_f,
            delta_rmse=self.delta_rmse,
        )  # fmt: skip
        return self


class Defaults(Model):
    controller: str = "nominal"
    nominal_speed: Annotated[float, Field(ge=0, le=40)] = 20.0
    alpha: tuple[Annotated[float, Field(ge=0)], ...] = DEFAULT_ALPHA
    safety_radius: PosFloat = 6.0
    barrier: Barrier = DEFAULT_BARRIER
    """``"brake"`` (default: hocbf's rows as behaviour under a braking-distance
    certificate, never infeasible), ``"hocbf"`` (acceleration level) or ``"paper"`` (the
    paper's speed-level form): how CBF controllers enforce ḣ + α·H ≥ 0 (see
    bullet_cbf.cbf)."""
    speed_max: Annotated[float, Field(gt=0, le=40)] = 25.0
    """Upper end of every car's admissible speed range [m/s]."""
    controller_timeout: Annotated[float, Field(ge=MIN_CONTROLLER_TIMEOUT, le=MAX_DURATION)] = 1.0
    """Wall-time budget of one controller call [s]: an overrun is a controller error (the
    car brakes), :data:`bullet_cbf.sim.OVERRUN_STRIKES` in a row end the trial."""


class ScenarioSpec(Model):
    name: str = "scenario"
    description: str = ""
    duration: Annotated[float, Field(gt=0, le=MAX_DURATION)] = 20.0
    """[s]"""
    seed: Annotated[int, Field(ge=0)] = 0
    track: TrackSpec
    physics: PhysicsSpec = PhysicsSpec()
    defaults: Defaults = Defaults()
    noise: dict[str, Any] = Field(default_factory=dict)
    """Sensing and motion noise (see bullet_cbf.perception.sensing.NoiseParams)."""
    learning: LearningSpec = LearningSpec()
    """The ego's online causality and α learning (see bullet_cbf.sim.online)."""
    vehicles: list[VehicleSpec] = Field(min_length=1, max_length=MAX_VEHICLES)
    events: list[EventSpec] = Field(default_factory=list, max_length=MAX_EVENTS)
    """Scripted triggers and actions (see bullet_cbf.sim.events)."""
