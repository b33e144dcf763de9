"""Scenarios: the schema of a scenario file (:mod:`.spec`, :mod:`.events`), loading it
(:mod:`.load`) and validating it, once, at load (:mod:`.validation`, :mod:`.checks`),
with errors that name the file and the field.  The public names are importable from
here (``bullet_cbf.scenario.load``, ``loads``, ``from_dict``, ``with_barrier``, ...)."""

from bullet_cbf.scenario.checks import (
    basis_terms,
    check_controller,
    check_controllers,
    check_seconds,
)
from bullet_cbf.scenario.load import (
    Scenario,
    decode,
    find,
    from_dict,
    from_text,
    is_shipped,
    load,
    loads,
    shipped_names,
    with_barrier,
)
from bullet_cbf.scenario.spec import (
    MAX_DURATION,
    Defaults,
    LearningSpec,
    PhysicsSpec,
    ScenarioSpec,
    StartSpec,
    TrackSpec,
    VehicleSpec,
)
from bullet_cbf.scenario.validation import ScenarioError, one_line, validate_strict

__all__ = [
    "MAX_DURATION",
    "Defaults",
    "LearningSpec",
    "PhysicsSpec",
    "Scenario",
    "ScenarioError",
    "ScenarioSpec",
    "StartSpec",
    "TrackSpec",
    "VehicleSpec",
    "basis_terms",
    "check_controller",
    "check_controllers",
    "check_seconds",
    "decode",
    "find",
    "from_dict",
    "from_text",
    "is_shipped",
    "load",
    "loads",
    "one_line",
    "shipped_names",
    "validate_strict",
    "with_barrier",
]
