"""The checks of a scenario that need more than one field: vehicle ids, routes, starts
and overlaps at spawn, controllers and their parameters, α against each controller's
basis, the learning target, and the events.  Run once, at load (:func:`check_scenario`);
errors are :class:`~bullet_cbf.scenario.validation.ScenarioError` naming the field.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel, ValidationError

from bullet_cbf import control
from bullet_cbf.perception.sensing import NoiseParams
from bullet_cbf.scenario.events import (
    BarrierTrigger,
    CmsTrigger,
    NearMergeTrigger,
    NearPointTrigger,
    NoiseBurst,
    PassesTrigger,
    SetAlpha,
    SetController,
)
from bullet_cbf.scenario.spec import MAX_DURATION, MIN_CONTROLLER_TIMEOUT, VehicleSpec
from bullet_cbf.scenario.validation import ScenarioError, field_path, first_error, validate_strict
from bullet_cbf.world.track import ROUTE_END_MARGIN

if TYPE_CHECKING:
    from bullet_cbf.scenario.load import Scenario


def check_seconds(value: float | None, flag: str = "--duration", low: float = 0.0) -> None:
    """A time given beside a scenario file (``--duration``, ``--controller-timeout``):
    above ``low`` (default: positive) and at most the file's own limit
    :data:`MAX_DURATION`."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(f"{flag}: must be a number of seconds, got {value!r}")
    if not (low < value or (low > 0 and value == low)) or not value <= MAX_DURATION:
        if low > 0:
            raise ScenarioError(
                f"{flag}: must be at least {low:g} and at most {MAX_DURATION:g} seconds "
                f"(the scenario file's limits), got {value:g}"
            )
        raise ScenarioError(
            f"{flag}: must be a positive number of seconds, at most {MAX_DURATION:g} "
            f"(the scenario file's limit), got {value:g}"
        )


def check_timeout(value: float | None, flag: str = "--controller-timeout") -> None:
    """A controller's time budget [s]: from :data:`MIN_CONTROLLER_TIMEOUT` to
    :data:`MAX_DURATION` (the bounds of ``[defaults] controller_timeout``)."""
    check_seconds(value, flag, MIN_CONTROLLER_TIMEOUT)


def check_duration(sc: Scenario, value: float | None, flag: str = "--duration") -> None:
    """A ``--duration`` for scenario ``sc``: :func:`check_seconds`, and at least one of its
    control ticks (a shorter run would write no tick at all)."""
    check_seconds(value, flag)
    rate = sc.spec.physics.control_rate
    if value is not None and value < 1.0 / rate - 1e-12:
        raise ScenarioError(
            f"{flag}: {value:g} s is shorter than one control tick "
            f"({1.0 / rate:g} s at [physics] control_rate = {rate:g} Hz)"
        )


def check_controllers(sc: Scenario, controllers: dict[str, str], resolve: bool = True) -> None:
    """Controller overrides given beside a scenario (``--controller VEHICLE=SPEC``): every
    vehicle is one of ``sc``'s and (``resolve``) every spec names a controller class."""
    for vid, spec in controllers.items():
        if vid not in sc.vehicle_ids:
            raise ScenarioError(
                f"--controller: no vehicle '{vid}' in {sc.source} "
                f"(vehicles: {', '.join(sc.vehicle_ids)})"
            )
        if resolve:
            try:
                control.resolve(spec)
            except control.ControllerError as exc:
                raise ScenarioError(f"--controller {vid}={spec}: {exc}") from None


def controller_class(spec: str, base: Path | None, where: str) -> type:
    """The class a controller spec names; ScenarioError naming ``<where>.controller``."""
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
    cls = controller_class(spec, base, where)
    model = getattr(cls, "Params", None)
    validated = None
    if isinstance(model, type) and issubclass(model, BaseModel):
        try:
            validated = validate_strict(model, params)
        except ValidationError as exc:
            loc, msg = first_error(exc, unknown="unknown parameter")
            path = "".join(f".{p}" if isinstance(p, str) else f"[{p}]" for p in loc)
            raise ScenarioError(f"{where}.params{path}: {msg}") from None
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


def check_scenario(sc: Scenario) -> None:
    """Cross-field checks: ids, routes, starts, controllers, noise, overlaps, events."""
    src, spec, track = sc.source, sc.spec, sc.track
    check_duration(sc, spec.duration, f"{src}: duration")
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
        noise = sc.noise
    except ValidationError as exc:
        loc, msg = first_error(exc)
        raise ScenarioError(f"{src}: noise.{field_path(loc)}: {msg}") from None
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


# -- load-time checks ------------------------------------------------------------------------
def check_events(sc: Scenario) -> None:
    """Cross-field checks of ``sc.spec.events``; raises ScenarioError naming the field."""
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
