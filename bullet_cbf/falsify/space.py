"""The search space of ``bullet-cbf falsify``: a small TOML file, validated like a scenario.

::

    scenario = "ramp_merge_paper"   # a shipped name, or a path relative to this file
    objective = "min_h"             # min_h (default) | min_distance | min_ttc | stl
    stl = "always (d_ego_s1 >= 6.0)"  # only with objective = "stl"
    [overrides]                     # fixed changes to the scenario
    "defaults.barrier" = "paper"
    [[param]]                       # one searched number each
    path = "vehicles.s1.speed"
    low = 15.0
    high = 25.0
    log = false                     # optional: sample on a log scale (low > 0)

A **path** is dotted into the scenario's data: tables by key, ``vehicles`` by id, other
lists by index (``vehicles.s1.alpha.0``, ``events.0.action.deceleration``).  A vehicle
field left to ``[defaults]`` starts from the default's value (``vehicles.s1.alpha.1``
changes s1's second α term and keeps the first).  A value may replace a range
(``vehicles.ego.start.distance_to_merge`` = 40.0 fixes a random start).  ``seed`` is not
a path: each evaluation's trial seed is set by the search.

Everything is checked at load, strictly (no coercion; unknown keys are errors): every
override and both ends of every parameter are applied to the scenario and validated by
the scenario's own schema, so a path that does not exist, or leads into a field that is
not a number (``vehicles.s1.controller``), or an end the field does not accept
(``vehicles.s1.speed`` high = 50: at most 40) is an error naming the space file and the
field, as :class:`~bullet_cbf.scenario.ScenarioError` (one line: exit 2 in the CLI).
"""

from __future__ import annotations

import copy
import hashlib
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, model_validator

from bullet_cbf import scenario as scenario_mod
from bullet_cbf.paths import SCENARIOS_DIR
from bullet_cbf.scenario import Scenario, ScenarioError
from bullet_cbf.scenario.validation import Model, field_path, first_error, validate_strict

SPACES_DIR = SCENARIOS_DIR / "falsify"
"""The shipped example spaces (``scenarios/falsify/*.toml``; load by name)."""

OBJECTIVES = ("min_h", "min_distance", "min_ttc", "stl")
"""The robustness measures a search minimises (:mod:`bullet_cbf.falsify.objective`)."""

RESERVED = ("seed",)
"""Paths a space may not set: the search sets each evaluation's ``seed``."""


class ParamSpec(Model):
    """One searched number: ``low`` ≤ value ≤ ``high`` at ``path`` (log scale if ``log``)."""

    path: Annotated[str, Field(min_length=1)]
    low: float
    high: float
    log: bool = False

    @model_validator(mode="after")
    def _range(self) -> ParamSpec:
        if not self.low < self.high:
            raise ValueError(f"low ({self.low:g}) must be below high ({self.high:g})")
        if self.log and self.low <= 0:
            raise ValueError(f"log = true needs low > 0 (got {self.low:g})")
        return self


class SpaceSpec(Model):
    """The schema of a space file (see the module docstring)."""

    scenario: Annotated[str, Field(min_length=1)]
    objective: Literal["min_h", "min_distance", "min_ttc", "stl"] = "min_h"
    stl: Annotated[str, Field(min_length=1)] | None = None
    """The STL formula of ``objective = "stl"`` (:mod:`bullet_cbf.falsify.objective`)."""
    overrides: dict[str, Any] = Field(default_factory=dict)
    param: list[ParamSpec] = Field(default_factory=list)

    @model_validator(mode="after")
    def _consistent(self) -> SpaceSpec:
        if (self.objective == "stl") != (self.stl is not None):
            raise ValueError("give 'stl' (a formula) exactly when objective = \"stl\"")
        if not self.param:
            raise ValueError("the space is empty: give at least one [[param]] (path, low, high)")
        return self


@dataclass(frozen=True)
class Space:
    """A validated space: its spec, source text, scenario and the scenario's data with
    the overrides applied (:attr:`base`, JSON-like; a fresh copy per evaluation)."""

    spec: SpaceSpec
    source: str
    """File name shown in error messages."""
    text: str
    path: Path | None
    scenario: Scenario
    """The scenario as its file gives it (before the overrides)."""
    base: dict[str, Any]

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()

    @property
    def names(self) -> list[str]:
        """The parameters' paths, in file order (the columns of ``evaluations.csv``)."""
        return [p.path for p in self.spec.param]

    def data(self, values: dict[str, float], seed: int) -> dict[str, Any]:
        """The scenario data of one evaluation: overrides, ``values`` by path, ``seed``."""
        data = copy.deepcopy(self.base)
        for path, value in values.items():
            set_path(data, path, float(value))
        data["seed"] = int(seed)
        return data


def find_space(name_or_path: str | Path) -> Path:
    """A space file, or the shipped space of that name (``scenarios/falsify/NAME.toml``)."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    shipped = SPACES_DIR / f"{name_or_path}.toml"
    if path.suffix != ".toml" and shipped.is_file():
        return shipped
    if path.suffix == ".toml" or path.exists():
        return path
    known = ", ".join(shipped_spaces())
    raise ScenarioError(f"{name_or_path}: no such space file or shipped space ({known})")


def shipped_spaces() -> list[str]:
    return sorted(p.stem for p in SPACES_DIR.glob("*.toml"))


def load_space(name_or_path: str | Path) -> Space:
    """Load and validate a space file (or a shipped space by name); ScenarioError if bad."""
    path = find_space(name_or_path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ScenarioError(f"{path.name}: cannot read: {exc.strerror}") from None
    return loads_space(scenario_mod.decode(raw, path.name), path.name, path)


def loads_space(text: str, source: str = "<space>", path: Path | None = None) -> Space:
    """Validate space TOML text; ``path``: its file (a relative ``scenario`` resolves in its
    folder; default: the current folder)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return space_from_dict(data, source, text, path)


def space_from_dict(
    data: Any, source: str = "<space>", text: str | None = None, path: Path | None = None
) -> Space:
    """Validate a space given as a dict (as :func:`loads_space` does its parsed text)."""
    try:
        if not isinstance(data, dict):
            raise ScenarioError(f"(top level): must be a table, got {type(data).__name__}")
        spec = validate_strict(SpaceSpec, data)
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    except ValidationError as exc:
        loc, msg = first_error(exc)
        raise ScenarioError(f"{source}: {field_path(loc)}: {msg}") from None
    except (RecursionError, ValueError) as exc:
        raise ScenarioError(f"{source}: (top level): cannot read the data: {exc}") from None
    folder = path.resolve().parent if path is not None else Path.cwd()
    sc = _scenario_of(spec.scenario, folder, source)
    base = _absolute_controllers(sc.spec.model_dump(mode="json"), sc.base_dir)
    _check_paths(spec, source)
    for key, value in spec.overrides.items():
        where = f'{source}: overrides."{key}"'
        _apply(base, key, value, where)
        _validate(base, f"{where} = {value!r}", sc)
    for i, p in enumerate(spec.param):
        for end in (p.low, p.high):
            trial = copy.deepcopy(base)
            _apply(trial, p.path, float(end), f"{source}: param[{i}].path")
            _validate(trial, f"{source}: param[{i}] ({p.path} = {end:g})", sc)
    if text is None:
        import json

        text = json.dumps(data, sort_keys=True, default=str)
    space = Space(spec, source, text, path, sc, base)
    if spec.objective == "stl":
        from bullet_cbf.falsify.objective import check_formula

        check_formula(spec.stl, [v["id"] for v in base["vehicles"]], f"{source}: stl")
    return space


def _scenario_of(name: str, folder: Path, source: str) -> Scenario:
    """The space's scenario: a file relative to the space's folder, else a shipped name."""
    local = folder / name
    try:
        is_file = local.is_file()
    except (OSError, ValueError):  # a name no file can have (a NUL byte, too long)
        is_file = False
    try:
        if is_file:
            return scenario_mod.load(local)
        if name in scenario_mod.shipped_names():
            return scenario_mod.load(name)
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: scenario: {exc}") from None
    known = ", ".join(scenario_mod.shipped_names())
    raise ScenarioError(
        f"{source}: scenario: '{name}' is no file (relative to {folder}) and no shipped "
        f"scenario ({known})"
    )


def _check_paths(spec: SpaceSpec, source: str) -> None:
    """Each path set once: no path equal to, or inside, another (the order would matter)."""
    named = [(f'overrides."{k}"', k) for k in spec.overrides]
    named += [(f"param[{i}].path", p.path) for i, p in enumerate(spec.param)]
    for k, (where, path) in enumerate(named):
        if path.split(".")[0] in RESERVED:
            raise ScenarioError(
                f"{source}: {where}: '{path}': the search sets each evaluation's seed"
            )
        for other_where, other in named[:k]:
            if path == other or path.startswith(other + ".") or other.startswith(path + "."):
                raise ScenarioError(
                    f"{source}: {where}: '{path}' overlaps {other_where} ('{other}'); "
                    f"give each field once"
                )


def _apply(data: dict[str, Any], path: str, value: Any, where: str) -> None:
    try:
        set_path(data, path, value)
    except PathError as exc:
        raise ScenarioError(f"{where}: '{path}': {exc}") from None


def _validate(data: dict[str, Any], where: str, sc: Scenario) -> None:
    scenario_mod.from_dict(copy.deepcopy(data), where, "", sc.base_dir)


class PathError(ValueError):
    """A dotted path that does not lead into the scenario's data."""


def set_path(data: dict[str, Any], path: str, value: Any) -> None:
    """Set ``value`` at the dotted ``path`` of scenario ``data`` (see the module
    docstring); missing tables are created (the schema then rejects unknown keys)."""
    keys = path.split(".")
    if any(k == "" for k in keys):
        raise PathError("empty part in the dotted path")
    node: Any = data
    walked: list[str] = []
    for n, key in enumerate(keys):
        last = n == len(keys) - 1
        here = ".".join(walked) or "(top level)"
        if isinstance(node, list):
            index = _index(node, key, walked, here)
            if last:
                node[index] = value
                return
            nxt = node[index]
        elif isinstance(node, dict):
            if last:
                node[key] = value
                return
            nxt = node.get(key)
            if nxt is None:
                nxt = _default_of(data, walked, key)
                node[key] = nxt
        else:
            raise PathError(f"{here} is a {_kind(node)}, not a table or a list")
        node = nxt
        walked.append(key)


def _index(node: list, key: str, walked: list[str], here: str) -> int:
    if walked == ["vehicles"]:
        ids = [v.get("id") if isinstance(v, dict) else None for v in node]
        if key not in ids:
            raise PathError(f"no vehicle '{key}' (vehicles: {', '.join(map(str, ids))})")
        return ids.index(key)
    if not key.isdigit():
        raise PathError(f"{here} is a list: expected an index 0..{len(node) - 1}, got '{key}'")
    if int(key) >= len(node):
        raise PathError(f"index {key} is out of range ({here} has {len(node)} elements)")
    return int(key)


def _default_of(data: dict[str, Any], walked: list[str], key: str) -> Any:
    """What a missing or null field starts from: a vehicle's field left to ``[defaults]``
    takes the default's value; anything else an empty table."""
    defaults = data.get("defaults")
    if len(walked) == 2 and walked[0] == "vehicles" and isinstance(defaults, dict):
        if defaults.get(key) is not None:
            return copy.deepcopy(defaults[key])
    return {}


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    return "string" if isinstance(value, str) else type(value).__name__


def _absolute_controllers(data: dict[str, Any], base: Path | None) -> dict[str, Any]:
    """``data`` with relative ``file.py:Class`` controller paths made absolute (against
    the scenario file's folder), so that a counterexample file runs from any folder."""
    if base is None:
        return data

    def fix(spec: Any) -> Any:
        if isinstance(spec, str) and ".py:" in spec:
            file, cls = spec.rsplit(":", 1)
            if not Path(file).is_absolute():
                return f"{(base / file).resolve()}:{cls}"
        return spec

    data["defaults"]["controller"] = fix(data["defaults"].get("controller"))
    for v in data["vehicles"]:
        v["controller"] = fix(v.get("controller"))
    for e in data.get("events", []):
        action = e.get("action", {})
        if action.get("type") == "set_controller":
            action["controller"] = fix(action.get("controller"))
    return data


def scenario_toml(data: dict[str, Any], header: str = "") -> str:
    """Scenario ``data`` as a TOML file (nulls left out: each is its field's default),
    after ``header`` (comment lines)."""
    import tomli_w

    return header + tomli_w.dumps(_without_nulls(data))


def _without_nulls(node: Any) -> Any:
    if isinstance(node, dict):
        return {k: _without_nulls(v) for k, v in node.items() if v is not None}
    if isinstance(node, list):
        return [_without_nulls(v) for v in node]
    return node
