"""Scenario fields as a dict: ``gym.make(id, config={...})`` and ``reset(options={...})``.

HighwayEnv's convention, with this project's schema: a config is a partial scenario
(the keys of a scenario file), merged into the env's scenario and validated by the
same schema (:func:`bullet_cbf.scenario.from_dict`), so a mistake is the
:class:`~bullet_cbf.scenario.ScenarioError` a file would give, naming the field::

    gym.make("bullet_cbf/RampMerge-v0", config={
        "duration": 8.0,
        "noise": {"position_std": 0.5},                # merged into [noise]
        "vehicles": {"s1": {"alpha": [0.5, 0.02],      # by id: the car's keys replaced
                            "controller": "idm"}},     # (new controller: params reset)
        "events": [],                                  # a list replaces the list
    })

Merge rules: a table section (``track``, ``physics``, ``defaults``, ``noise``,
``learning``) is updated key by key; ``vehicles`` given as a dict maps car ids to the
keys that replace that car's (a car's ``controller`` without ``params`` starts from
no parameters, as ``--controller`` does), given as a list it replaces every car;
any other key (``duration``, ``seed``, ``events``, ...) replaces the scenario's.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from gymnasium import logger

from bullet_cbf.scenario import Scenario, ScenarioError, ScenarioSpec, from_dict

SCENARIO_FIELDS = tuple(ScenarioSpec.model_fields)
"""The top-level keys of a scenario (what a config may hold)."""
SECTIONS = ("track", "physics", "defaults", "noise", "learning")
"""Scenario tables that a config updates key by key."""


def apply_config(sc: Scenario, config: Mapping[str, Any] | None, label: str = "config") -> Scenario:
    """``sc`` with ``config``'s fields merged in (rules above), validated as a scenario.

    Errors are ScenarioErrors from ``"<file> + <label>"``, e.g.
    ``ramp_merge.toml + config: vehicles[1].alpha[0]: Input should be greater than or
    equal to 0``.  An empty config returns ``sc`` itself.
    """
    if not config:
        return sc
    source = f"{sc.source} + {label}"
    if not isinstance(config, Mapping):
        raise ScenarioError(f"{source}: must be a dict of scenario fields, got {config!r}")
    data = sc.spec.model_dump(mode="json")
    for key, value in config.items():
        if key == "vehicles" and isinstance(value, Mapping):
            by_id = {v["id"]: v for v in data["vehicles"]}
            for vid, changes in value.items():
                if vid not in by_id:
                    known = ", ".join(by_id)
                    raise ScenarioError(f"{source}: vehicles.{vid}: no vehicle '{vid}' ({known})")
                if not isinstance(changes, Mapping):
                    raise ScenarioError(f"{source}: vehicles.{vid}: must be a table of its keys")
                changes = dict(changes)
                if "controller" in changes and "params" not in changes:
                    changes["params"] = {}
                by_id[vid].update(changes)
        elif key in SECTIONS and isinstance(value, Mapping):
            data[key] = {**(data.get(key) or {}), **value}
        else:
            data[key] = value  # unknown keys reach the schema: "unknown key"
    return from_dict(data, source, base_dir=sc.base_dir)


def reset_config(
    options: Mapping[str, Any] | None, source: str, strict: bool = True
) -> dict[str, Any]:
    """The scenario fields of ``reset(options=...)``: given bare, or under ``"config"``
    (HighwayEnv's ``options={"config": {...}}``), or both (``config`` wins).

    Another key is a ScenarioError naming it (``strict``), or ignored with a warning
    (PettingZoo's api test resets with ``options={"options": 1}``).
    """
    if not options:
        return {}
    if not isinstance(options, Mapping):
        raise ScenarioError(f"{source} + options: must be a dict, got {options!r}")
    nested = options.get("config") or {}
    if not isinstance(nested, Mapping):
        raise ScenarioError(f"{source} + options: config: must be a dict of scenario fields")
    out: dict[str, Any] = {}
    for key, value in options.items():
        if key == "config":
            continue
        if key in SCENARIO_FIELDS or strict:
            out[key] = value  # an unknown key in strict mode: the schema names it
        else:
            logger.warn(f"reset: option {key!r} is not a scenario field; ignored")
    return {**out, **nested}
