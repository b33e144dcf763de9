"""The Controller protocol, its parameters, and loading controllers from a spec.

A controller decides, once per control tick, the desired speed along its car's
route [m/s]; the low level (:mod:`bullet_cbf.world.lowlevel`) turns that into wheel
torques and steering.  A spec is one of

* a registered name (``nominal``, ``constant``, ``scripted``, ``cbf_qp``, ``impact_aware``,
  ``idm``): the built-ins, classes of :mod:`bullet_cbf.controllers` (:data:`BUILTIN`);
* an import string ``package.module:Class`` (``bullet_cbf.controllers:CbfQp`` too);
* a file ``path/to/file.py:Class`` (a relative path in a scenario file is relative to
  the scenario file's folder; on the command line, to the current folder);
* a name registered by a third party in the entry-point group ``bullet_cbf.controllers``.

Each ``act`` call has a wall-time budget (:func:`time_budget`): a controller that sleeps
or loops is interrupted and its car brakes, as for any controller error; what counts as
a controller's error (SystemExit and its own KeyboardInterrupt too) is
:func:`contained` (both in :mod:`bullet_cbf.containment`).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import inspect
import sys
from abc import ABC, abstractmethod
from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, ValidationError

from bullet_cbf.containment import (  # noqa: F401 (the time budget is part of the protocol)
    ControllerTimeout,
    alarm_handler,
    contained,
    on_sigint,
    time_budget,
)
from bullet_cbf.observation import Observation, TickArrays

ENTRY_POINT_GROUP = "bullet_cbf.controllers"

BUILTIN = {
    "nominal": "bullet_cbf.controllers.nominal:Nominal",
    "constant": "bullet_cbf.controllers.constant:Constant",
    "scripted": "bullet_cbf.controllers.constant:Scripted",
    "cbf_qp": "bullet_cbf.controllers.cbf_qp:CbfQp",
    "impact_aware": "bullet_cbf.controllers.impact_aware:ImpactAware",
    "idm": "bullet_cbf.controllers.idm:Idm",
}
"""Registered names → import strings of the built-ins (:mod:`bullet_cbf.controllers`).
They are imported by name when a spec names them (never by this module's import), so
the package's import graph has no edge from here to the controllers built on it."""

MOVED = {"bullet_cbf.alpha_table:PaceCar": "bullet_cbf.experiments.alpha_table.trial:PaceCar"}
"""Import strings that scenario texts stored before a class moved name, and where it is
now: batch folders of ``reproduce alpha-table`` written before the package was split into
subpackages keep loading."""

MOVED_FILES = {
    f"{spec.split(':')[0].rsplit('.', 1)[1]}.py:{spec.split(':')[1]}": spec
    for spec in BUILTIN.values()
}
"""The built-ins as files of the shipped ``controllers/`` folder, before they became the
package :mod:`bullet_cbf.controllers` (each file is its module's name now), and their
import strings now.  A spec
``…/controllers/cbf_qp.py:CbfQp`` (relative or absolute: a scenario text, a batch
folder's manifest or a counterexample file may hold one) whose file no longer exists
names the package's class; a file that exists is loaded as it is (the shipped
``controllers/idm.py`` is an example that still defines ``Idm``)."""


class ControllerError(ValueError):
    """A controller spec or its parameters are wrong (a user error)."""


class Params(BaseModel):
    """Base of every controller's parameters: typed, frozen, unknown keys rejected."""

    model_config = ConfigDict(extra="forbid", frozen=True)


@dataclass
class Decision:
    """A controller's output for one tick: what the simulation reads are its typed fields;
    ``info`` is the controller's own, for whoever inspects it (never read by the loop)."""

    speed: float
    """Desired speed along the route [m/s]."""
    infeasible: bool = False
    """True when the safety QP had no solution (counted and flagged)."""
    emergency_brake: bool | None = None
    """Emergency brake this tick; None: brake exactly when ``infeasible``."""
    active: tuple[str, ...] = ()
    """Ids of the cars whose CBF rows bind at the answer (infeasible: the rows it cannot
    meet): the ``active`` column of ``trajectory.csv`` and the ground truth the causality
    evaluation scores against.  A ``;``-joined string is read as those ids."""
    nominal_speed: float | None = None
    """The speed wanted before safety [m/s] (the ``nominal_speed`` column; None: the
    car's cruise speed)."""
    override: bool = False
    """``brake`` form: the certificate overrode the behaviour rows (``override_steps``)."""
    certificate_violation: bool = False
    """``brake`` form: even the brake fails a certificate (``certificate_violations``)."""
    info: dict[str, Any] = field(default_factory=dict)
    """The controller's own per-tick details (row counts, solver status, ...)."""

    def __post_init__(self) -> None:
        # controllers written to the earlier protocol put these in info: read them once, here
        if not self.active and "active" in self.info:
            self.active = str(self.info["active"])
        if self.nominal_speed is None and "nominal_speed" in self.info:
            self.nominal_speed = float(self.info["nominal_speed"])
        if isinstance(self.active, str):
            self.active = tuple(k for k in self.active.split(";") if k)
        else:
            self.active = tuple(self.active)


class Controller(ABC):
    """Base class for controllers; subclass and override :meth:`act`.

    Subclassing is optional: the simulation drives any object with a callable
    ``act(observation)``; ``reset``, ``Params``, ``batch_key`` and ``act_batch`` are looked
    up (:func:`start`, :func:`batch_key`), never assumed.

    ``Params`` lists the parameters a scenario may set; unknown ones are an error
    naming the parameter.
    """

    Params: ClassVar[type[Params]] = Params

    def __init__(self, **params: Any) -> None:
        try:
            self.params = self.Params(**params)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"]) or "params"
            raise ControllerError(
                f"{type(self).__name__}: parameter '{loc}': {err['msg']}"
            ) from None

    def reset(self, vehicle: str, seed: int) -> None:
        """Called once before the first tick of a trial."""
        self.vehicle = vehicle
        self.seed = seed

    @abstractmethod
    def act(self, obs: Observation) -> float | Decision:
        """Desired speed along the route [m/s] (or a :class:`Decision`)."""

    def batch_key(self) -> Hashable | None:
        """None (the default): this controller decides alone, through :meth:`act`.

        A controller class that can decide for many cars in one vectorised call returns
        a key instead: once per tick, the simulation hands every car whose controller is
        of the same class with an equal key and the same barrier form to one
        :meth:`act_batch` call, within one time budget (an exception brakes every car of
        the call).
        """
        return None

    @classmethod
    def act_batch(
        cls, controllers: Sequence[Controller], view: TickArrays, cars: NDArray
    ) -> list[float | Decision]:
        """What :meth:`act` would return for each car ``view.ids[cars[k]]``, driven by
        ``controllers[k]``, decided at once from the tick's arrays (:meth:`batch_key`)."""
        raise NotImplementedError(
            f"{cls.__name__}.batch_key() returns a key, so the class must define act_batch"
        )


_LOADED: dict[Path, Any] = {}


def _load_file(path: Path) -> Any:
    path = path.resolve()
    if path not in _LOADED:
        if not path.is_file():
            raise ControllerError(f"controller file not found: {path}")
        name = f"bullet_cbf_user_controllers.{path.stem}_{abs(hash(str(path))):x}"
        spec = importlib.util.spec_from_file_location(name, path)
        assert spec and spec.loader
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)
        except BaseException as exc:
            del sys.modules[name]
            if not contained(exc):
                raise
            raise ControllerError(f"cannot import controller file {path}: {_said(exc)}") from exc
        _LOADED[path] = module
    return _LOADED[path]


def _entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def resolve(spec: str, base: Path | None = None) -> type:
    """The controller class a spec names (see the module docstring): any class with a
    callable ``act`` (a :class:`Controller` subclass or not).

    ``base``: the folder a relative ``file.py`` path is relative to (default: the
    current folder).
    """
    spec = MOVED.get(spec, spec)
    cls = _named(spec, base)
    if not callable(getattr(cls, "act", None)):
        raise ControllerError(f"controller '{spec}' has no act(observation) method")
    return cls


def _named(spec: str, base: Path | None) -> Any:
    """What ``spec`` names, before it is checked to be a controller."""
    if spec in BUILTIN:
        return _imported(BUILTIN[spec])
    eps = _entry_points()
    if spec in eps:
        try:
            return eps[spec].load()
        except BaseException as exc:
            if not contained(exc):
                raise
            raise ControllerError(
                f"cannot load controller entry point '{spec}' ({eps[spec].value}): {_said(exc)}"
            ) from exc
    if ":" not in spec:
        known = sorted(set(BUILTIN) | set(eps))
        raise ControllerError(f"unknown controller '{spec}' (known: {', '.join(known)})")
    target, cls_name = spec.rsplit(":", 1)
    if not target.endswith(".py"):
        return _imported(spec)
    path = Path(target)
    path = path if base is None or path.is_absolute() else base / path
    moved = _moved_file(path, cls_name)
    if moved is not None:
        return _imported(moved)
    return _attribute(_load_file(path), spec, cls_name)


def _imported(spec: str) -> Any:
    """What the import string ``package.module:Name`` names."""
    target, name = spec.rsplit(":", 1)
    try:
        module = importlib.import_module(target)
    except BaseException as exc:
        if not contained(exc):
            raise
        raise ControllerError(f"cannot import controller module '{target}': {_said(exc)}") from exc
    return _attribute(module, spec, name)


def _attribute(module: Any, spec: str, name: str) -> Any:
    try:
        return getattr(module, name)
    except AttributeError:
        raise ControllerError(f"controller '{spec}': no class '{name}'") from None


def _moved_file(path: Path, cls_name: str) -> str | None:
    """The import string of :data:`MOVED_FILES` that a missing ``controllers/<file>.py``
    of a built-in stands for (None: ``path`` is to be loaded as a file)."""
    if path.parent.name != "controllers" or path.is_file():
        return None
    return MOVED_FILES.get(f"{path.name}:{cls_name}")


def create(spec: str, params: dict[str, Any] | None = None, base: Path | None = None) -> Any:
    """Instantiate a controller from a spec and its parameters (``base``: see :func:`resolve`).

    The parameters are the constructor's keyword arguments (a :class:`Controller`
    validates them against its ``Params``); a class without parameters is built with none.
    """
    cls = resolve(spec, base)
    try:
        ctrl = cls(**(params or {}))
    except ControllerError:
        raise
    except BaseException as exc:
        if not contained(exc):
            raise
        raise ControllerError(f"controller '{spec}': {_said(exc)}") from exc
    if not callable(getattr(ctrl, "act", None)):
        raise ControllerError(f"controller '{spec}' has no act(observation) method")
    return ctrl


def start(ctrl: Any, vehicle: str, seed: int) -> Any:
    """Reset ``ctrl`` for a trial of ``vehicle`` with ``seed`` and return it.

    ``reset`` is optional and looked up: ``reset(vehicle, seed)`` if its signature takes
    two arguments, ``reset()`` if it takes none; a controller without one is used as is.
    A ``reset`` that raises (or exits) is a :class:`ControllerError`.
    """
    try:
        return _start(ctrl, vehicle, seed)
    except ControllerError:
        raise
    except BaseException as exc:
        if not contained(exc):
            raise
        raise ControllerError(
            f"{vehicle}'s controller: {type(ctrl).__name__}.reset: {_said(exc)}"
        ) from exc


def _said(exc: BaseException) -> str:
    """What an exception says, with its type (``SystemExit: 3``)."""
    return f"{type(exc).__name__}: {exc}"


def _start(ctrl: Any, vehicle: str, seed: int) -> Any:
    fn = getattr(ctrl, "reset", None)
    if fn is None:
        return ctrl
    if not callable(fn):
        raise ControllerError(f"{type(ctrl).__name__}.reset is not callable")
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):  # a builtin without a signature: the protocol's form
        fn(vehicle, seed)
        return ctrl
    for args in ((vehicle, seed), ()):
        try:
            sig.bind(*args)
        except TypeError:
            continue
        fn(*args)
        return ctrl
    raise ControllerError(
        f"{vehicle}'s controller: {type(ctrl).__name__}.reset{sig} takes neither "
        "(vehicle, seed) nor no arguments"
    )


def batch_key(ctrl: Any) -> Hashable | None:
    """``ctrl.batch_key()`` when its class decides in batches (has both ``batch_key`` and
    ``act_batch``), else None: the controller decides alone, through ``act``."""
    fn = getattr(ctrl, "batch_key", None)
    if fn is None or not callable(getattr(type(ctrl), "act_batch", None)):
        return None
    return fn()
