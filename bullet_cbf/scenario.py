"""Scenario files (TOML): schema, loading, validation with precise errors, random starts.

A scenario names the track and its parameters, the physics and control rates, the
duration and seed, the noise, and the vehicles (id, route, start, speed,
controller and its parameters, α, safety radius).  Every error a user can cause is
a :class:`ScenarioError` whose message names the file and the field, e.g.
``roundabout.toml: vehicles[2].route: unknown route 'nort_east' (known: ...)``.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from bullet_cbf.cbf import DEFAULT_BARRIER
from bullet_cbf.events import EventSpec, check_events
from bullet_cbf.online import LearningSpec
from bullet_cbf.paths import SCENARIOS_DIR
from bullet_cbf.track import ROUTE_END_MARGIN, TRACKS, Track


def one_line(text: str) -> str:
    """``text`` with control characters (newlines, tabs, ...) escaped: one printable line,
    whatever a file's keys and strings hold."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class ScenarioError(ValueError):
    """A scenario file or option is wrong; the message (one line) names the file and the
    field."""

    def __init__(self, message: str) -> None:
        super().__init__(one_line(message))


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


PosFloat = Annotated[float, Field(gt=0)]
Barrier = Literal["hocbf", "paper"]

MAX_DURATION = 3600.0
"""The longest trial a scenario (or ``--duration``) may ask for [s]."""


class TrackSpec(_Model):
    """Which track, and its geometry parameters (see :mod:`bullet_cbf.track`)."""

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


class PhysicsSpec(_Model):
    rate: Annotated[float, Field(ge=30, le=1000)] = 60.0
    """Physics rate [Hz]."""
    control_rate: Annotated[float, Field(ge=1, le=100)] = 20.0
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
    barrier: Barrier | None = None
    """How the car enforces its CBF rows (default from [defaults]; see bullet_cbf.cbf)."""
    task: bool = False
    """Counts towards the task completion time."""
    goal_after_merge: Annotated[float, Field(ge=0)] = 20.0
    """The car has completed when this far past its merge point [m] (route end if none)."""


class Defaults(_Model):
    controller: str = "nominal"
    nominal_speed: Annotated[float, Field(ge=0, le=40)] = 20.0
    alpha: tuple[Annotated[float, Field(ge=0)], ...] = (1.0, 0.05)
    safety_radius: PosFloat = 6.0
    barrier: Barrier = DEFAULT_BARRIER
    """``"hocbf"`` (acceleration level, default) or ``"paper"`` (the paper's speed-level
    form): how CBF controllers enforce ḣ + α·H ≥ 0 (see bullet_cbf.cbf)."""
    speed_max: Annotated[float, Field(gt=0, le=40)] = 25.0
    """Upper end of every car's admissible speed range [m/s]."""
    controller_timeout: Annotated[float, Field(gt=0, le=MAX_DURATION)] = 1.0
    """Wall-time budget of one controller call [s]: an overrun is a controller error (the
    car brakes), :data:`bullet_cbf.sim.OVERRUN_STRIKES` in a row end the trial."""


class ScenarioSpec(_Model):
    name: str = "scenario"
    description: str = ""
    duration: Annotated[float, Field(gt=0, le=MAX_DURATION)] = 20.0
    """[s]"""
    seed: Annotated[int, Field(ge=0)] = 0
    track: TrackSpec
    physics: PhysicsSpec = PhysicsSpec()
    defaults: Defaults = Defaults()
    noise: dict[str, Any] = Field(default_factory=dict)
    """Sensing and motion noise (see bullet_cbf.sensing.NoiseParams)."""
    learning: LearningSpec = LearningSpec()
    """The ego's online causality and α learning (see bullet_cbf.online)."""
    vehicles: list[VehicleSpec] = Field(min_length=1)
    events: list[EventSpec] = Field(default_factory=list)
    """Scripted triggers and actions (see bullet_cbf.events)."""


class Scenario:
    """A validated scenario: the spec, its track geometry, and its source text."""

    def __init__(
        self,
        spec: ScenarioSpec,
        source: str,
        text: str,
        base_dir: Path | None = None,
        cli_controllers: frozenset[str] = frozenset(),
    ) -> None:
        self.spec = spec
        self.source = source
        """File name shown in error messages."""
        self.text = text
        self.sha256 = hashlib.sha256(text.encode()).hexdigest()
        self.base_dir = base_dir
        """The scenario file's folder: relative controller file paths in the file resolve
        against it (None: the current folder, for text and dicts)."""
        self.cli_controllers = cli_controllers
        """Vehicles whose controller came from :meth:`with_controllers` (``--controller``):
        their relative controller paths resolve against the current folder."""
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

    def controller_base(self, vid: str | None = None) -> Path | None:
        """The folder that a relative ``path/to/file.py:Class`` of ``vid``'s controller
        (or of an event's, ``vid`` None) resolves against."""
        return None if vid in self.cli_controllers else self.base_dir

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
        return Scenario(
            spec,
            self.source,
            self.text + extra,
            self.base_dir,
            self.cli_controllers | frozenset(overrides),
        )


def check_seconds(value: float | None, flag: str = "--duration") -> None:
    """A time given beside a scenario file (``--duration``, ``--controller-timeout``):
    positive and at most the file's own limit :data:`MAX_DURATION`."""
    if value is not None and not 0 < value <= MAX_DURATION:
        raise ScenarioError(
            f"{flag}: must be a positive number of seconds, at most {MAX_DURATION:g} "
            f"(the scenario file's limit), got {value:g}"
        )


def with_barrier(sc: Scenario, form: str) -> Scenario:
    """The scenario with every car in barrier form ``form`` (``hocbf`` or ``paper``).

    Built with :func:`from_dict`, so its text is the JSON of the edited spec (what a
    batch folder stores and its workers re-read).
    """
    data = sc.spec.model_dump(mode="json")
    data["defaults"]["barrier"] = form
    for v in data["vehicles"]:
        v["barrier"] = None
    return from_dict(data, f"{sc.source} (barrier {form})")


def _fmt_loc(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def shipped_names() -> list[str]:
    """The names of the shipped scenarios (``scenarios/*.toml``)."""
    return sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml"))


def find(name_or_path: str) -> Path:
    """A scenario file, or the shipped scenario of that name.

    A path that is a file wins; then a shipped name (so that a folder named like a
    shipped scenario, e.g. ``runs/ramp_merge`` seen as ``ramp_merge``, does not hide it);
    then any other path (reading it gives the error).
    """
    path = Path(name_or_path)
    if path.is_file():
        return path
    shipped = SCENARIOS_DIR / f"{name_or_path}.toml"
    if path.suffix != ".toml" and shipped.is_file():
        return shipped
    if path.suffix == ".toml" or path.exists():
        return path
    known = ", ".join(shipped_names())
    raise ScenarioError(f"{name_or_path}: no such scenario file or shipped scenario ({known})")


def is_shipped(path: Path) -> bool:
    """True for a file of the shipped ``scenarios/`` folder."""
    return Path(path).resolve().parent == SCENARIOS_DIR.resolve()


def load(name_or_path: str | Path, base_dir: Path | None = None) -> Scenario:
    """Load and validate a scenario file (or a shipped scenario by name).

    Relative controller file paths in it resolve against ``base_dir``, by default the
    file's own folder.
    """
    path = find(str(name_or_path))
    source = path.name
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ScenarioError(f"{source}: cannot read: {exc.strerror}") from None
    return loads(decode(raw, source), source, base_dir or path.resolve().parent)


def decode(raw: bytes, source: str) -> str:
    """Scenario file bytes as text (UTF-8, as TOML requires); ScenarioError if not."""
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ScenarioError(
            f"{source}: not UTF-8 text: byte 0x{raw[exc.start]:02x} at line {line} "
            f"(TOML files are UTF-8)"
        ) from None


def loads(text: str, source: str = "<string>", base_dir: Path | None = None) -> Scenario:
    """Validate scenario TOML text; ``source`` names it in error messages.

    ``base_dir``: where relative controller file paths resolve (default: the current
    folder).
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return from_dict(data, source, text, base_dir)


def _plain(value: Any, loc: tuple) -> Any:
    """``value`` as JSON-able data (for strict validation); ScenarioError naming ``loc``."""
    if isinstance(value, BaseModel):
        value = value.model_dump()
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ScenarioError(f"{_fmt_loc(loc)}: keys must be strings, got {k!r}")
            out[k] = _plain(v, (*loc, k))
        return out
    if isinstance(value, list | tuple):
        return [_plain(v, (*loc, i)) for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist(), loc)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, datetime.date | datetime.time):
        return value.isoformat()  # TOML dates: a string, which no number field accepts
    if value is None or isinstance(value, str | bool | int | float):
        return value
    raise ScenarioError(f"{_fmt_loc(loc)}: unsupported value {value!r}")


def validate_strict(model: type[BaseModel], data: Any, loc: tuple = ()) -> Any:
    """``model`` validated from ``data`` in pydantic's strict mode, as JSON.

    Strict: ``speed = "20"`` or ``duration = true`` are errors (no coercion from text or
    booleans); JSON: a TOML array fills a tuple field.  Raises ValidationError.
    """
    text = json.dumps(_plain(data, loc), allow_nan=True)
    return model.model_validate_json(text, strict=True)


def from_dict(
    data: dict, source: str = "<dict>", text: str | None = None, base_dir: Path | None = None
) -> Scenario:
    """Validate a scenario given as a dict (the Python API's entry point)."""
    try:
        if not isinstance(data, dict):
            raise ScenarioError(f"(top level): must be a table, got {type(data).__name__}")
        spec = validate_strict(ScenarioSpec, data)
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    except ValidationError as exc:
        err = exc.errors()[0]
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        raise ScenarioError(f"{source}: {_fmt_loc(err['loc'])}: {msg}") from None
    except (RecursionError, ValueError) as exc:  # json.dumps: a circular reference
        raise ScenarioError(f"{source}: (top level): cannot read the data: {exc}") from None
    if text is None:  # after validation: every key is a string, nothing is circular
        text = json.dumps(data, sort_keys=True, default=str)
    try:
        scenario = Scenario(spec, source, text, base_dir)
    except ValueError as exc:
        raise ScenarioError(f"{source}: track: {exc}") from None
    _check_semantics(scenario, data)
    return scenario


def controller_class(spec: str, base: Path | None, where: str) -> type:
    """The class a controller spec names; ScenarioError naming ``<where>.controller``."""
    from bullet_cbf import control

    try:
        return control.resolve(spec, base)
    except control.ControllerError as exc:
        raise ScenarioError(f"{where}.controller: {exc}") from None


def check_controller(
    spec: str,
    params: dict[str, Any],
    where: str,
    base: Path | None = None,
    alpha: tuple[float, ...] | None = None,
    build: bool = False,
) -> BaseModel | None:
    """A controller spec that resolves and parameters its ``Params`` accept (strictly);
    returns the validated parameters (None for a class without a pydantic ``Params``).

    ``alpha``: the car's α, which must fit the controller's basis (α no longer than its
    ``q``).  ``build``: also construct it (for controllers built mid-run by a
    ``set_controller`` event, whose constructor must not fail then).  Errors name
    ``<where>.controller``, ``<where>.params.<name>`` or ``<where>.alpha``.
    """
    from bullet_cbf import control

    cls = controller_class(spec, base, where)
    model = getattr(cls, "Params", None)
    validated = None
    if isinstance(model, type) and issubclass(model, BaseModel):
        try:
            validated = validate_strict(model, params)
        except ValidationError as exc:
            err = exc.errors()[0]
            msg = "unknown parameter" if err["type"] == "extra_forbidden" else err["msg"]
            msg = msg.removeprefix("Value error, ")
            loc = "".join(f".{p}" if isinstance(p, str) else f"[{p}]" for p in err["loc"])
            raise ScenarioError(f"{where}.params{loc}: {msg}") from None
    q = basis_terms(validated)
    if alpha is not None and q is not None and len(alpha) > q:
        raise ScenarioError(
            f"{where}.alpha: {len(alpha)} terms, but {spec}'s basis H has q = {q} "
            f"(give at most {q}, or set params.q)"
        )
    if build:
        try:
            control.create(spec, params, base)
        except control.ControllerError as exc:
            raise ScenarioError(f"{where}.controller: {exc}") from None
    return validated


def basis_terms(params: BaseModel | None) -> int | None:
    """q of a controller's validated parameters (None: it has no parametric basis)."""
    q = getattr(params, "q", None)
    return q if isinstance(q, int) and not isinstance(q, bool) else None


def _check_semantics(sc: Scenario, data: dict) -> None:
    """Cross-field checks: ids, routes, starts, controllers, noise, overlaps."""
    from bullet_cbf import sensing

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
        elif v.start.s > route.length - ROUTE_END_MARGIN - 5.0:
            raise ScenarioError(
                f"{where}.start.s: {v.start.s} m is beyond the end of route '{v.route}' "
                f"({route.length:.1f} m long; starts must leave "
                f"{ROUTE_END_MARGIN + 5.0:.0f} m)"
            )
        alpha = sc.resolve(v, "alpha")
        if len(alpha) < 1:
            raise ScenarioError(f"{where}.alpha: needs at least one component")
        check_controller(
            sc.resolve(v, "controller"), v.params, where, sc.controller_base(v.id), alpha
        )
    for key in ("target", "observer"):
        vid = getattr(spec.learning, key)
        if vid is not None and vid not in seen:
            raise ScenarioError(f"{src}: learning.{key}: no vehicle '{vid}'")
    obs = spec.learning.observer or spec.vehicles[0].id
    if spec.learning.target is not None and spec.learning.target == obs:
        raise ScenarioError(f"{src}: learning.target: the observer cannot learn about itself")
    _check_learning_alpha(sc)
    try:
        noise = validate_strict(sensing.NoiseParams, spec.noise)
    except ValidationError as exc:
        err = exc.errors()[0]
        msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
        raise ScenarioError(f"{src}: noise.{_fmt_loc(err['loc'])}: {msg}") from None
    ratio = spec.physics.control_rate / noise.rate
    if not math.isfinite(ratio) or abs(ratio - round(ratio)) > 1e-9:
        raise ScenarioError(f"{src}: noise.rate: must divide the control rate")
    check_events(sc)
    _check_overlaps(sc)


def _check_learning_alpha(sc: Scenario) -> None:
    """The learner estimates as many α terms as the prior ``defaults.alpha`` has: the
    target's true α must fit in them (else its MSE has no meaning)."""
    target = sc.spec.learning.target
    if target is None:
        return
    q = len(sc.spec.defaults.alpha)
    i = sc.vehicle_ids.index(target)
    alpha = sc.resolve(sc.vehicle(target), "alpha")
    if len(alpha) > q:
        raise ScenarioError(
            f"{sc.source}: vehicles[{i}].alpha: {len(alpha)} terms, but the learner of "
            f"learning.target '{target}' estimates {q} (as many as defaults.alpha)"
        )
    # the learned ᾱ (q terms) reaches the observer's controller, which pads it to its q
    obs = sc.spec.learning.observer or sc.vehicle_ids[0]
    v = sc.vehicle(obs)
    spec = sc.resolve(v, "controller")
    own = basis_terms(check_controller(spec, v.params, "", sc.controller_base(obs)))
    if own is not None and own < q:
        raise ScenarioError(
            f"{sc.source}: defaults.alpha: {q} terms are learned for '{target}', but the "
            f"observer's controller {spec} has q = {own}"
        )


def _footprint(sc: Scenario, veh: VehicleSpec, s: float) -> np.ndarray:
    """Corners (4, 2) of a car's rectangle, with a margin, at arc length s of its route."""
    q = sc.track.route(veh.route).path.sample(s)
    half_l, half_w = 4.5 / 2 + 0.25, 1.8 / 2 + 0.25  # car 4.5 × 1.8 m, 0.25 m margin
    c, si = math.cos(q.heading), math.sin(q.heading)
    u, n = np.array([c, si]), np.array([-si, c])
    centre = np.array([q.x, q.y])
    return np.array([centre + a * half_l * u + b * half_w * n for a, b in _CORNERS])


_CORNERS = ((1, 1), (1, -1), (-1, -1), (-1, 1))


def _rectangles_overlap(p: np.ndarray, q: np.ndarray) -> bool:
    """Separating-axis test of two convex quadrilaterals."""
    for poly in (p, q):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]])
            a, b = p @ axis, q @ axis
            if a.max() < b.min() or b.max() < a.min():
                return False
    return True


def _start_range(sc: Scenario, veh: VehicleSpec) -> np.ndarray:
    """Every start arc length a seed may draw for ``veh``, on a 0.25 m grid [m]."""
    if veh.start.s is not None:
        return np.array([veh.start.s])
    d = veh.start.distance_to_merge
    lo, hi = d if isinstance(d, tuple) else (d, d)
    merge = sc.track.route(veh.route).merge_s
    n = max(1, math.ceil((hi - lo) / 0.25) + 1)
    return merge - np.linspace(lo, hi, n)


def _check_overlaps(sc: Scenario) -> None:
    """Two cars whose rectangles (+0.25 m) can overlap at spawn, for any start a seed draws."""
    v = sc.spec.vehicles
    shapes = {veh.id: [_footprint(sc, veh, s) for s in _start_range(sc, veh)] for veh in v}
    centres = {k: np.array([r.mean(axis=0) for r in rs]) for k, rs in shapes.items()}
    for i, a in enumerate(v):
        for j in range(i + 1, len(v)):
            b = v[j]
            ca, cb = centres[a.id], centres[b.id]
            d = np.linalg.norm(ca[:, None, :] - cb[None, :, :], axis=2)
            for ia, ib in zip(*np.nonzero(d < 5.5), strict=True):
                if _rectangles_overlap(shapes[a.id][ia], shapes[b.id][ib]):
                    raise ScenarioError(
                        f"{sc.source}: vehicles[{j}].start: '{b.id}' overlaps '{a.id}' "
                        f"(vehicles[{i}]) at spawn ({d[ia, ib]:.1f} m apart)"
                    )
