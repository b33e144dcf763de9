"""Fuzzing the scenario loader: every input is a valid Scenario or a ScenarioError.

Five kinds of input (hypothesis, a bounded number of examples each, in the default
suite): random bytes as a scenario *file*; the shipped ramp text with random edits
(cut, inserted, replaced characters); the ramp scenario as a dict with random
changes over its schema — any value replaced by a random one (wrong types, NaN/inf,
huge numbers, nested tables), keys deleted, unknown keys added; values nested to any
depth (arrays and tables, in TOML text and in dicts, to thousands of levels); and the
ramp text in other encodings (a UTF-8 byte-order mark, UTF-16 and UTF-32 with and
without theirs, Latin-1), as bytes in a file and to ``loads``.  The random-change
fuzz runs for the falsify space loader too (:mod:`bullet_cbf.falsify.space`), with paths
into every kind of scenario field.  Whatever comes in, the loader either returns a
Scenario (a Space) or raises a ScenarioError with a one-line message naming the source;
any other exception (or a RuntimeWarning, which pytest turns into an error for
bullet_cbf modules) fails the test.
"""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bullet_cbf import scenario
from bullet_cbf.paths import SCENARIOS_DIR
from bullet_cbf.scenario import Scenario, ScenarioError
from bullet_cbf.scenario.validation import MAX_DEPTH

EXAMPLES = 50
"""Examples per strategy (each load takes ~20 ms: the suite stays quick)."""

FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,  # the same examples on every run: a failure is reproducible
    database=None,  # and nothing written into the checkout (.hypothesis/)
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

EVENTS = """
[[events]]
name = "brake"
trigger = { type = "near_merge", vehicle = "ego", distance = 30.0 }
action = { type = "brake", vehicle = "s1", deceleration = 8.0, duration = 1.5 }

[[events]]
trigger = { type = "time", at = 1.0 }
action = { type = "set_alpha", vehicle = "s1", alpha = [2.0, 0.1] }

[[events]]
trigger = { type = "barrier", vehicles = ["ego", "s1"], below = 1.0 }
action = { type = "set_controller", vehicle = "s1", controller = "nominal" }
"""

BASE_TEXT = (SCENARIOS_DIR / "ramp_merge.toml").read_text().replace(
    "start = { distance_to_merge = [38.0, 46.0] }\nspeed = 20.0\nalpha",
    "start = { distance_to_merge = [52.0, 60.0] }\nspeed = 20.0\nalpha",
) + EVENTS
"""The shipped ramp with s1 moved back (as in cli_helpers.ramp_text) and three events."""
BASE = tomllib.loads(BASE_TEXT)
ROUNDABOUT = tomllib.loads((SCENARIOS_DIR / "roundabout.toml").read_text())

CONTROLLERS = ["nominal", "cbf_qp", "impact_aware", "idm", "nope", "missing.py:X", "a:b", ""]
"""What a fuzzed ``controller`` field becomes: never arbitrary text, which would import
whatever module it names."""

NUMBERS = st.sampled_from([0, -1, 1, 0.5, 1e308, -1e308, 2**64, math.nan, math.inf, -math.inf])
SCALARS = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=True, allow_infinity=True)
    | NUMBERS
    | st.text(max_size=8)
)
VALUES = st.recursive(
    SCALARS,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=8,
)


def _paths(node: Any, at: tuple = ()) -> list[tuple]:
    """Every path (keys and indices) into a nested dict/list, the root included."""
    out = [at]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*at, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*at, i))
    return out


def _mutate(data: dict, draw: Any) -> dict:
    data = copy.deepcopy(data)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(data) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = data
        for key in path[:-1]:
            parent = parent[key]
        key = path[-1]
        op = draw(st.sampled_from(["replace", "replace", "delete", "extra"]))
        if key == "controller" and op == "replace":
            parent[key] = draw(st.sampled_from(CONTROLLERS))
        elif op == "replace":
            parent[key] = draw(VALUES)
        elif op == "delete":
            del parent[key]
        elif isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=6))] = draw(VALUES)
        else:
            parent.append(draw(VALUES))
    return data


FLOATS = st.floats(allow_nan=True, allow_infinity=True) | NUMBERS | st.floats(-100, 100)
NAMES = st.sampled_from(["ego", "s1", "s2", "main", "ramp", "ramp_reverse", "x", ""])


def _same_type(value: Any, draw: Any) -> Any:
    """A random value of the same shape: a number for a number, a name for a string,
    a list of numbers of another length for a list of numbers."""
    if isinstance(value, bool):
        return draw(st.booleans())
    if isinstance(value, int | float):
        return draw(FLOATS | st.integers(-(2**70), 2**70))
    if isinstance(value, str):
        return draw(NAMES)
    if isinstance(value, list) and all(isinstance(v, int | float) for v in value):
        return draw(st.lists(FLOATS, max_size=5))
    return value


def _nudge(data: dict, draw: Any) -> dict:
    """1–4 leaves of ``data`` replaced by values of their own type (these pass the type
    checks and reach the semantic ones: routes, starts, overlaps, events, α vs q)."""
    data = copy.deepcopy(data)
    for _ in range(draw(st.integers(1, 4))):
        leaves = [p for p in _paths(data) if p and not isinstance(_at(data, p), dict)]
        path = draw(st.sampled_from(leaves))
        parent = _at(data, path[:-1])
        if path[-1] == "controller":
            parent[path[-1]] = draw(st.sampled_from(CONTROLLERS))
        else:
            parent[path[-1]] = _same_type(parent[path[-1]], draw)
    return data


def _at(data: Any, path: tuple) -> Any:
    for key in path:
        data = data[key]
    return data


def _outcome(load: Any, source: str) -> Scenario | ScenarioError:
    try:
        return load()
    except ScenarioError as exc:
        msg = str(exc)
        assert "\n" not in msg, msg
        assert msg.startswith(f"{source}: ") or msg.startswith("--"), msg
        return exc


def test_the_base_of_the_fuzzing_is_valid() -> None:
    sc = scenario.from_dict(BASE, "fuzz")
    assert sc.vehicle_ids == ["ego", "s1"] and len(sc.spec.events) == 3


@FUZZ
@given(st.data())
def test_random_changes_to_the_schema_load_or_fail_cleanly(data: st.DataObject) -> None:
    mutated = _mutate(BASE, data.draw)
    _outcome(lambda: scenario.from_dict(mutated, "fuzz"), "fuzz")


@FUZZ
@given(st.data())
def test_values_of_the_right_type_load_or_fail_cleanly(data: st.DataObject) -> None:
    nudged = _nudge(data.draw(st.sampled_from([BASE, BASE, ROUNDABOUT])), data.draw)
    _outcome(lambda: scenario.from_dict(nudged, "fuzz"), "fuzz")


@FUZZ
@given(st.data())
def test_random_edits_of_the_text_load_or_fail_cleanly(data: st.DataObject) -> None:
    text = BASE_TEXT
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(text)))
        j = data.draw(st.integers(i, min(len(text), i + 12)))
        text = text[:i] + data.draw(st.text(max_size=6)) + text[j:]
    _outcome(lambda: scenario.loads(text, "fuzz.toml"), "fuzz.toml")


@FUZZ
@given(raw=st.binary(max_size=300) | st.binary(max_size=40).map(lambda b: BASE_TEXT.encode() + b))
def test_random_bytes_in_a_file_load_or_fail_cleanly(
    raw: bytes, tmp_path_factory: pytest.TempPathFactory
) -> None:
    path = Path(tmp_path_factory.mktemp("fuzz")) / "fuzz.toml"
    path.write_bytes(raw)
    _outcome(lambda: scenario.load(path), "fuzz.toml")


DEPTHS = st.integers(1, 3000)
"""How deep the nesting fuzz goes: from the schema's own depth past Python's stack."""


def _nested(depth: int, kind: str) -> tuple[str, Any]:
    """A value nested ``depth`` levels deep, as TOML text and as data."""
    if kind == "array":
        return "[" * depth + "1" + "]" * depth, _wrap(depth, lambda v: [v])
    return "{ a = " * depth + "1" + " }" * depth, _wrap(depth, lambda v: {"a": v})


def _wrap(depth: int, one: Any) -> Any:
    value: Any = 1
    for _ in range(depth):
        value = one(value)
    return value


@FUZZ
@given(
    depth=DEPTHS,
    kind=st.sampled_from(["array", "table"]),
    where=st.sampled_from(["top", "defaults", "noise"]),
)
def test_values_nested_to_any_depth_load_or_fail_cleanly(depth: int, kind: str, where: str) -> None:
    """Deep values where the schema has fixed fields (top, ``[defaults]``) and where it
    takes free tables (``[noise]``, validated later): one-line errors, and past
    :data:`MAX_DEPTH` the error says so (before any recursion can overflow)."""
    text, value = _nested(depth, kind)
    data = copy.deepcopy(BASE)
    if where == "top":
        toml = BASE_TEXT + f"\ndeep = {text}\n"
        data["deep"] = value
    else:
        toml = BASE_TEXT.replace(f"[{where}]\n", f"[{where}]\ndeep = {text}\n", 1)
        data.setdefault(where, {})["deep"] = value
    for outcome in (
        _outcome(lambda: scenario.loads(toml, "fuzz.toml"), "fuzz.toml"),
        _outcome(lambda: scenario.from_dict(data, "fuzz"), "fuzz"),
    ):
        assert isinstance(outcome, ScenarioError)  # an unknown key, however deep
        if depth > MAX_DEPTH:
            assert "nested" in str(outcome), outcome


ENCODINGS = ["utf-8-sig", "utf-16", "utf-16-le", "utf-16-be", "utf-32", "utf-32-le", "latin-1"]


@FUZZ
@given(encoding=st.sampled_from(ENCODINGS), edit=st.text(max_size=4))
def test_the_text_in_other_encodings_loads_or_fails_cleanly(
    encoding: str, edit: str, tmp_path_factory: pytest.TempPathFactory
) -> None:
    text = BASE_TEXT.replace('description = "', f'description = "{edit}', 1)
    try:
        raw = text.encode(encoding)
    except UnicodeEncodeError:
        return  # Latin-1 cannot hold the edit: nothing to load
    path = Path(tmp_path_factory.mktemp("enc")) / "fuzz.toml"
    path.write_bytes(raw)
    for outcome in (
        _outcome(lambda: scenario.load(path), "fuzz.toml"),
        _outcome(lambda: scenario.loads(raw, "fuzz.toml"), "fuzz.toml"),
    ):
        if encoding == "utf-8-sig":  # a UTF-8 byte-order mark is dropped
            assert isinstance(outcome, Scenario | ScenarioError)
        elif encoding.startswith(("utf-16", "utf-32")):
            assert isinstance(outcome, ScenarioError)
            assert "UTF-" in str(outcome) or "NUL byte" in str(outcome), outcome


# -- the falsify space loader (bullet_cbf.falsify.space) -----------------------------------
SPACE_TEXT = """scenario = "ramp_merge"
objective = "min_h"
[overrides]
"defaults.barrier" = "paper"
"noise.motion_std" = 0.0
[[param]]
path = "vehicles.s1.speed"
low = 15.0
high = 25.0
[[param]]
path = "vehicles.s1.alpha.0"
low = 0.2
high = 3.0
log = true
[[param]]
path = "vehicles.ego.start.distance_to_merge"
low = 50.0
high = 60.0
"""
SPACE = tomllib.loads(SPACE_TEXT)
SPACE_PATHS = st.sampled_from(
    [
        "vehicles.s1.speed", "vehicles.ego.alpha.1", "vehicles.s1.alpha.7", "vehicles.sx.speed",
        "vehicles.s1.controller", "vehicles.s1.start", "vehicles.s1.start.s", "noise.x",
        "defaults.safety_radius", "track.radius", "events.0.action.deceleration", "seed",
        "physics.solver_iterations", "vehicles", "duration", "vehicles.s1.speed.0", "", ".",
    ]
)  # fmt: skip
"""What a fuzzed ``path`` becomes: paths into every kind of field, and broken ones."""
SPACE_FUZZ = settings(FUZZ, max_examples=25)  # each load validates the scenario 7 times


def _space_outcome(data: Any) -> None:
    from bullet_cbf.falsify.space import space_from_dict

    _outcome(lambda: space_from_dict(data, "space.toml"), "space.toml")


@SPACE_FUZZ
@given(st.data())
def test_random_changes_to_a_space_load_or_fail_cleanly(data: st.DataObject) -> None:
    mutated = _mutate(SPACE, data.draw)
    for entry in mutated.get("param", []) if isinstance(mutated.get("param"), list) else []:
        if isinstance(entry, dict) and "path" in entry and data.draw(st.booleans()):
            entry["path"] = data.draw(SPACE_PATHS)
    _space_outcome(mutated)


@SPACE_FUZZ
@given(st.data())
def test_values_of_the_right_type_in_a_space_load_or_fail_cleanly(data: st.DataObject) -> None:
    nudged = _nudge(SPACE, data.draw)
    for entry in nudged["param"]:
        if data.draw(st.booleans()):
            entry["path"] = data.draw(SPACE_PATHS)
    _space_outcome(nudged)


@SPACE_FUZZ
@given(st.data())
def test_random_edits_of_a_space_text_load_or_fail_cleanly(data: st.DataObject) -> None:
    from bullet_cbf.falsify.space import loads_space

    text = SPACE_TEXT
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(text)))
        j = data.draw(st.integers(i, min(len(text), i + 12)))
        text = text[:i] + data.draw(st.text(max_size=6)) + text[j:]
    _outcome(lambda: loads_space(text, "space.toml"), "space.toml")
