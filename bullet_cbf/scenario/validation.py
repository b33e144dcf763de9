"""Strict validation of scenario data, and the errors a user can cause.

Every spec model derives from :class:`Model` (unknown keys rejected, frozen, no NaN or
inf) and is validated in pydantic's strict mode (:func:`validate_strict`: no coercion
from text or booleans); every error is a :class:`ScenarioError`, one line that names the
file and the field (:func:`field_path`, :func:`first_error`).
"""

from __future__ import annotations

import datetime
import json
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError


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


class Model(BaseModel):
    """Base of every scenario spec model: unknown keys are errors, frozen, finite numbers."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def field_path(loc: tuple) -> str:
    """A pydantic error location as a field path: ``vehicles[2].route``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def first_error(exc: ValidationError, unknown: str = "unknown key") -> tuple[tuple, str]:
    """(location, message) of the first error of ``exc``; an unexpected key reads
    ``unknown`` and pydantic's "Value error, " prefix is dropped."""
    err = exc.errors()[0]
    msg = unknown if err["type"] == "extra_forbidden" else err["msg"]
    return tuple(err["loc"]), msg.removeprefix("Value error, ")


MAX_DEPTH = 32
"""How deep scenario data may nest (tables in arrays in tables ...): the schema needs 5."""
MAX_ITEMS = 100_000
"""The longest array or table anywhere in scenario data (a pace car's schedule: ~2500)."""


def check_size(data: Any, counts: dict[str, int] | None = None) -> None:
    """ScenarioError naming the field when ``data`` nests deeper than :data:`MAX_DEPTH`,
    holds an array or table longer than :data:`MAX_ITEMS`, or a top-level key listed in
    ``counts`` (key → most entries) has more entries: checked without recursion and
    before anything is copied, so that no input can exhaust the stack or the memory of
    the validation after it (a circular reference is nested too deeply)."""
    if isinstance(data, dict):
        for key, most in (counts or {}).items():
            items = data.get(key)
            if isinstance(items, list | tuple) and len(items) > most:
                raise ScenarioError(f"{key}: at most {most} entries, got {len(items)}")
    stack: list[tuple[Any, tuple]] = [(data, ())]
    while stack:
        node, loc = stack.pop()
        if isinstance(node, dict):
            children = list(node.items()) if len(node) <= MAX_ITEMS else None
        elif isinstance(node, list | tuple):
            children = list(enumerate(node)) if len(node) <= MAX_ITEMS else None
        else:
            continue
        if children is None:
            raise ScenarioError(f"{field_path(loc)}: at most {MAX_ITEMS} entries, got {len(node)}")
        if len(loc) >= MAX_DEPTH and children:
            raise ScenarioError(f"{field_path(loc)}: nested more than {MAX_DEPTH} levels deep")
        stack.extend((v, (*loc, k)) for k, v in children)


def _plain(value: Any, loc: tuple) -> Any:
    """``value`` as JSON-able data (for strict validation); ScenarioError naming ``loc``."""
    if isinstance(value, BaseModel):
        value = value.model_dump()
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ScenarioError(f"{field_path(loc)}: keys must be strings, got {k!r}")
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
    raise ScenarioError(f"{field_path(loc)}: unsupported value {value!r}")


def validate_strict(model: type[BaseModel], data: Any, loc: tuple = ()) -> Any:
    """``model`` validated from ``data`` in pydantic's strict mode, as JSON.

    Strict: ``speed = "20"`` or ``duration = true`` are errors (no coercion from text or
    booleans); JSON: a TOML array fills a tuple field.  Raises ValidationError.
    """
    text = json.dumps(_plain(data, loc), allow_nan=True)
    return model.model_validate_json(text, strict=True)
