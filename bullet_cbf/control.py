"""The Controller protocol, its parameters, and loading controllers from a spec.

A controller decides, once per control tick, the desired speed along its car's
route [m/s]; the low level (:mod:`bullet_cbf.lowlevel`) turns that into wheel
torques and steering.  A spec is one of

* a registered name (``nominal``, ``constant``, ``cbf_qp``, ``impact_aware``, ``idm``)
  — the built-ins are files in the shipped ``controllers/`` folder;
* an import string ``package.module:Class``;
* a file ``path/to/file.py:Class``;
* a name registered by a third party in the entry-point group ``bullet_cbf.controllers``.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import sys
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, ValidationError

from bullet_cbf.observation import Observation
from bullet_cbf.paths import CONTROLLERS_DIR

ENTRY_POINT_GROUP = "bullet_cbf.controllers"

BUILTIN = {
    "nominal": "nominal.py:Nominal",
    "constant": "constant.py:Constant",
    "scripted": "constant.py:Scripted",
    "cbf_qp": "cbf_qp.py:CbfQp",
    "impact_aware": "impact_aware.py:ImpactAware",
    "idm": "idm.py:Idm",
}
"""Registered names → files in the shipped ``controllers/`` folder."""


class ControllerError(ValueError):
    """A controller spec or its parameters are wrong (a user error)."""


class Params(BaseModel):
    """Base of every controller's parameters: typed, frozen, unknown keys rejected."""

    model_config = ConfigDict(extra="forbid", frozen=True)


@dataclass
class Decision:
    """A controller's output for one tick."""

    speed: float
    """Desired speed along the route [m/s]."""
    infeasible: bool = False
    """True when the safety QP had no solution (counted and flagged)."""
    emergency_brake: bool | None = None
    """Full-torque brake this tick; None: brake exactly when ``infeasible``."""
    info: dict[str, Any] = field(default_factory=dict)
    """Extra per-tick log fields (active constraints, solve time, ...)."""


class Controller(ABC):
    """Base class for controllers; subclass and override :meth:`act`.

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
        except Exception as exc:
            del sys.modules[name]
            raise ControllerError(f"cannot import controller file {path}: {exc}") from exc
        _LOADED[path] = module
    return _LOADED[path]


def _entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def resolve(spec: str) -> type[Controller]:
    """The controller class a spec names (see the module docstring)."""
    if spec in BUILTIN:
        file, cls = BUILTIN[spec].split(":")
        return getattr(_load_file(CONTROLLERS_DIR / file), cls)
    eps = _entry_points()
    if spec in eps:
        return eps[spec].load()
    if ":" not in spec:
        known = sorted(set(BUILTIN) | set(eps))
        raise ControllerError(f"unknown controller '{spec}' (known: {', '.join(known)})")
    target, cls_name = spec.rsplit(":", 1)
    if target.endswith(".py"):
        module = _load_file(Path(target))
    else:
        try:
            module = importlib.import_module(target)
        except Exception as exc:
            raise ControllerError(f"cannot import controller module '{target}': {exc}") from exc
    try:
        cls = getattr(module, cls_name)
    except AttributeError:
        raise ControllerError(f"controller '{spec}': no class '{cls_name}'") from None
    if not callable(getattr(cls, "act", None)):
        raise ControllerError(f"controller '{spec}' has no act(observation) method")
    return cls


def create(spec: str, params: dict[str, Any] | None = None) -> Controller:
    """Instantiate a controller from a spec and its parameters."""
    cls = resolve(spec)
    try:
        return cls(**(params or {}))
    except ControllerError:
        raise
    except Exception as exc:
        raise ControllerError(f"controller '{spec}': {type(exc).__name__}: {exc}") from exc
