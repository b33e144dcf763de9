"""Scenario files (TOML): schema, loading, validation with precise errors, random starts.

A scenario names the track and its parameters, the physics and control rates, the
duration and seed, the noise, and the vehicles (id, route, start, speed,
controller and its parameters, α, safety radius).  Every error a user can cause is
a :class:`ScenarioError` whose message names the file and the field, e.g.
``roundabout.toml: vehicles[2].route: unknown route 'nort_east' (known: ...)``.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from bullet_cbf.paths import SCENARIOS_DIR
from bullet_cbf.track import TRACKS, Track


class ScenarioError(ValueError):
    """A scenario file or option is wrong; the message names the file and the field."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


PosFloat = Annotated[float, Field(gt=0)]


class TrackSpec(_Model):
    """Which track, and its geometry parameters (see :mod:`bullet_cbf.track`)."""

    type: Literal["roundabout", "ramp_merge"]
    radius: PosFloat | None = None
    """Roundabout centreline radius [m]."""
    lane_width: PosFloat | None = None
    """[m]"""
    arm_length: PosFloat | None = None
    """Roundabout arm length [m]."""
    height: PosFloat | None = None
    """Ramp overpass height above the main lane [m]."""
    grade: Annotated[float, Field(gt=0, le=0.12)] | None = None
    """Ramp descent grade [-]."""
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


class PhysicsSpec(_Model):
    rate: Annotated[float, Field(ge=30, le=1000)] = 60.0
    """Physics rate [Hz]."""
    control_rate: Annotated[float, Field(gt=0, le=100)] = 20.0
    """Control rate [Hz]; must divide the physics rate."""
    solver_iterations: Annotated[int, Field(ge=1, le=500)] = 30

    @model_validator(mode="after")
    def _divides(self) -> PhysicsSpec:
        ratio = self.rate / self.control_rate
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError("physics rate must be an integer multiple of control_rate")
        return self


class StartSpec(_Model):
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


class VehicleSpec(_Model):
    id: Annotated[str, Field(min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")]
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
    task: bool = False
    """Counts towards the task completion time."""
    goal_after_merge: Annotated[float, Field(ge=0)] = 20.0
    """The car has completed when this far past its merge point [m] (route end if none)."""


class Defaults(_Model):
    controller: str = "nominal"
    nominal_speed: Annotated[float, Field(ge=0, le=40)] = 20.0
    alpha: tuple[Annotated[float, Field(ge=0)], ...] = (1.0, 0.05)
    safety_radius: PosFloat = 5.0
    speed_max: Annotated[float, Field(gt=0, le=40)] = 25.0
    """Upper end of every car's admissible speed range [m/s]."""


class ScenarioSpec(_Model):
    name: str = "scenario"
    description: str = ""
    duration: Annotated[float, Field(gt=0, le=3600)] = 20.0
    """[s]"""
    seed: Annotated[int, Field(ge=0)] = 0
    track: TrackSpec
    physics: PhysicsSpec = PhysicsSpec()
    defaults: Defaults = Defaults()
    noise: dict[str, Any] = Field(default_factory=dict)
    """Sensing and motion noise (see bullet_cbf.sensing.NoiseParams)."""
    vehicles: list[VehicleSpec] = Field(min_length=1)


class Scenario:
    """A validated scenario: the spec, its track geometry, and its source text."""

    def __init__(self, spec: ScenarioSpec, source: str, text: str) -> None:
        self.spec = spec
        self.source = source
        """File name shown in error messages."""
        self.text = text
        self.sha256 = hashlib.sha256(text.encode()).hexdigest()
        self.track = spec.track.build()
        self.vehicle_ids = [v.id for v in spec.vehicles]

    def vehicle(self, vid: str) -> VehicleSpec:
        for v in self.spec.vehicles:
            if v.id == vid:
                return v
        raise KeyError(vid)

    def resolve(self, v: VehicleSpec, field: str) -> Any:
        value = getattr(v, field)
        return getattr(self.spec.defaults, field) if value is None else value

    def starts(self, seed: int) -> dict[str, float]:
        """Start arc length of every car [m]; random ranges drawn from ``seed``."""
        rng = np.random.default_rng([seed, 0x57A7])
        out = {}
        for v in self.spec.vehicles:
            route = self.track.route(v.route)
            d = v.start.distance_to_merge
            if v.start.s is not None:
                out[v.id] = v.start.s
            else:
                lo, hi = d if isinstance(d, tuple) else (d, d)
                out[v.id] = route.merge_s - float(rng.uniform(lo, hi))
        return out

    def with_controllers(self, overrides: dict[str, str]) -> Scenario:
        """A copy with some cars' controllers replaced (``--controller VEHICLE=SPEC``)."""
        vehicles = []
        for v in self.spec.vehicles:
            vehicles.append(
                v.model_copy(update={"controller": overrides[v.id], "params": {}})
                if v.id in overrides
                else v
            )
        spec = self.spec.model_copy(update={"vehicles": vehicles})
        extra = "".join(f"\n# --controller {k}={s}" for k, s in sorted(overrides.items()))
        return Scenario(spec, self.source, self.text + extra)


def _fmt_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def find(name_or_path: str) -> Path:
    """A scenario path, or the shipped scenario of that name."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        return path
    shipped = SCENARIOS_DIR / f"{name_or_path}.toml"
    if shipped.exists():
        return shipped
    known = ", ".join(sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml")))
    raise ScenarioError(f"{name_or_path}: no such scenario file or shipped scenario ({known})")


def load(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario file (or a shipped scenario by name)."""
    path = find(str(name_or_path))
    source = path.name
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScenarioError(f"{source}: cannot read: {exc.strerror}") from None
    return loads(text, source)


def loads(text: str, source: str = "<string>") -> Scenario:
    """Validate scenario TOML text; ``source`` names it in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return from_dict(data, source, text)


def from_dict(data: dict, source: str = "<dict>", text: str | None = None) -> Scenario:
    """Validate a scenario given as a dict (the Python API's entry point)."""
    if text is None:
        import json

        text = json.dumps(data, sort_keys=True, default=str)
    try:
        spec = ScenarioSpec.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        raise ScenarioError(f"{source}: {_fmt_loc(err['loc'])}: {msg}") from None
    try:
        scenario = Scenario(spec, source, text)
    except ValueError as exc:
        raise ScenarioError(f"{source}: track: {exc}") from None
    _check_semantics(scenario, data)
    return scenario


def _check_semantics(sc: Scenario, data: dict) -> None:
    """Cross-field checks: ids, routes, starts, controllers, noise, overlaps."""
    from bullet_cbf import control, sensing

    src, spec, track = sc.source, sc.spec, sc.track
    seen: dict[str, int] = {}
    for i, v in enumerate(spec.vehicles):
        where = f"{src}: vehicles[{i}]"
        if v.id in seen:
            raise ScenarioError(f"{where}.id: duplicate id '{v.id}' (also vehicles[{seen[v.id]}])")
        seen[v.id] = i
        if v.route not in track.routes:
            known = ", ".join(sorted(track.routes))
            raise ScenarioError(f"{where}.route: unknown route '{v.route}' (known: {known})")
        route = track.route(v.route)
        d = v.start.distance_to_merge
        if d is not None:
            if route.merge_s is None:
                raise ScenarioError(
                    f"{where}.start.distance_to_merge: route '{v.route}' has no merge point"
                )
            far = max(d) if isinstance(d, tuple) else d
            if far > route.merge_s - 5.0:
                raise ScenarioError(
                    f"{where}.start.distance_to_merge: {far} m is beyond the start of route "
                    f"'{v.route}' (at most {route.merge_s - 5.0:.1f} m)"
                )
        elif v.start.s > route.length - 10.0:
            raise ScenarioError(
                f"{where}.start.s: {v.start.s} m is beyond the end of route '{v.route}' "
                f"({route.length:.1f} m long)"
            )
        spec_name = sc.resolve(v, "controller")
        try:
            control.resolve(spec_name)
        except control.ControllerError as exc:
            raise ScenarioError(f"{where}.controller: {exc}") from None
        alpha = sc.resolve(v, "alpha")
        if len(alpha) < 1:
            raise ScenarioError(f"{where}.alpha: needs at least one component")
    try:
        sensing.NoiseParams.model_validate(spec.noise)
    except ValidationError as exc:
        err = exc.errors()[0]
        msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
        raise ScenarioError(f"{src}: noise.{_fmt_loc(err['loc'])}: {msg}") from None
    _check_overlaps(sc)


def _check_overlaps(sc: Scenario) -> None:
    """Two cars spawned overlapping (for every random start the seed may draw)."""
    v = sc.spec.vehicles
    # check the extremes of every random range and the scenario's own seed
    candidates = [sc.starts(sc.spec.seed)]
    for pick in (0, 1):
        starts = {}
        for veh in v:
            d = veh.start.distance_to_merge
            route = sc.track.route(veh.route)
            if veh.start.s is not None:
                starts[veh.id] = veh.start.s
            else:
                lo, hi = d if isinstance(d, tuple) else (d, d)
                starts[veh.id] = route.merge_s - (lo, hi)[pick]
        candidates.append(starts)
    min_gap = 5.0  # car length 4.5 m + 0.5 m
    for starts in candidates:
        pos = {}
        for veh in v:
            q = sc.track.route(veh.route).path.sample(starts[veh.id])
            pos[veh.id] = (q.x, q.y)
        ids = [veh.id for veh in v]
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                if math.dist(pos[a], pos[b]) < min_gap:
                    ia, ib = ids.index(a), ids.index(b)
                    raise ScenarioError(
                        f"{sc.source}: vehicles[{ib}].start: '{b}' overlaps '{a}' "
                        f"(vehicles[{ia}]) at spawn ({math.dist(pos[a], pos[b]):.1f} m apart)"
                    )
