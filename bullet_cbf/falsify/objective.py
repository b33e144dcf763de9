"""What a falsification search minimises: a robustness of one trial, lower is worse for the
controller, below zero a violation.

=================  =====================================================================
``min_h``          the smallest h = (d² − R²)/R² over every pair and tick [-]
                   (:mod:`bullet_cbf.metrics`); < 0: a car inside another's safety disc
``min_distance``   the smallest centre distance minus R of that pair [m] (R the smaller
                   of the two cars' safety radii); < 0: closer than R
``min_ttc``        the smallest time-to-collision over every pair and tick [s]
                   (SUMO's, :mod:`bullet_cbf.metrics`; :data:`~bullet_cbf.metrics.TTC_HORIZON`
                   when no pair was ever on a collision course); ≤ 0: footprints overlap
``stl``            the robustness of an STL formula at t = 0 (rtamt, discrete time, one
                   sample per control tick), over the signals below; < 0: violated
=================  =====================================================================

**A collision is a violation whatever the objective** (:func:`is_violation`): the value
the search minimises stays the objective, and the ``violation`` column says which
evaluations broke the specification.

STL signals (true states, from the trajectory rows as ``trajectory.csv`` writes them, so
that a run folder gives the same numbers): ``d_A_B`` centre distance [m] and ``h_A_B``
the barrier (h scaled by R², :func:`bullet_cbf.cbf.barrier_h`) of every pair, in either
order; ``v_A`` speed [m/s]; ``done_A`` 1 from the tick car A completed its task, else 0.
Vehicle ids with ``-`` cannot be named in a formula.

Everything is computed from the run's ``summary.json`` content and its trajectory rows,
so that :func:`run_folder_objective` of a ``bullet-cbf run`` folder reproduces an
evaluation's objective exactly.
"""

from __future__ import annotations

import itertools
import json
import math
import re
import time
from pathlib import Path
from typing import Any

from bullet_cbf.metrics import TTC_HORIZON
from bullet_cbf.scenario import ScenarioError

DIGITS = 6
"""Decimal places of an objective (those of ``summary.json``)."""

RTAMT_MISSING = "objective = 'stl' needs rtamt: pip install 'bullet-cbf[falsify]'"


def robustness(objective: str, summary: dict[str, Any], stl: float | None = None) -> float:
    """The objective's value for a trial with ``summary`` (``summary.json``'s content);
    ``stl``: the formula's robustness, for ``objective = "stl"``."""
    if objective == "min_h":
        value = summary["min_h"]
    elif objective == "min_distance":
        pair = summary["min_distance_pair"]
        radii = summary["safety_radius"]
        value = summary["min_distance"] - min(radii[pair[0]], radii[pair[1]])
    elif objective == "min_ttc":
        ttc = [v for v in summary["ttc_min"].values() if v is not None]
        value = min(ttc, default=TTC_HORIZON)
    elif objective == "stl":
        value = stl
    else:
        raise ValueError(f"unknown objective '{objective}'")
    if value is None:
        raise ValueError(f"objective {objective}: the trial has no pair of cars to measure")
    return round(float(value), DIGITS) + 0.0


def is_violation(objective: str, value: float | None, collisions: int) -> bool:
    """True when the trial broke the specification: any collision, a negative objective,
    or (``min_ttc``) a time-to-collision of 0, overlapping footprints."""
    if collisions > 0:
        return True
    if value is None:
        return False
    return value <= 0.0 if objective == "min_ttc" else value < 0.0


# -- STL -----------------------------------------------------------------------------------
def signal_names(ids: list[str]) -> dict[str, tuple[str, ...]]:
    """Every signal a formula may name → (kind, vehicle, [other vehicle])."""
    out: dict[str, tuple[str, ...]] = {}
    for a in ids:
        out[f"v_{a}"] = ("v", a)
        out[f"done_{a}"] = ("done", a)
    for a, b in itertools.permutations(ids, 2):
        out[f"d_{a}_{b}"] = ("d", a, b)
        out[f"h_{a}_{b}"] = ("h", a, b)
    return out


SIGNAL_LIKE = re.compile(r"\b(?:d|h|v|done)_[A-Za-z0-9_]+\b")


def used_signals(formula: str, ids: list[str]) -> list[str]:
    """The signals ``formula`` names (ScenarioError for a name that is none of them)."""
    known = signal_names(ids)
    used = list(dict.fromkeys(SIGNAL_LIKE.findall(formula)))
    for name in used:
        if name not in known:
            raise ScenarioError(
                f"'{name}' is no signal of this scenario (d_A_B, h_A_B, v_A, done_A with "
                f"vehicles {', '.join(ids)})"
            )
    if not used:
        raise ScenarioError("the formula names no signal (d_A_B, h_A_B, v_A, done_A)")
    return used


def _specification(formula: str, names: list[str], dt: float) -> Any:
    try:
        import rtamt
    except ImportError:
        raise ScenarioError(RTAMT_MISSING) from None
    spec = rtamt.StlDiscreteTimeSpecification()
    for name in names:
        spec.declare_var(name, "float")
    spec.spec = formula
    spec.set_sampling_period(dt, "s", 0.1)
    spec.parse()
    return spec


def check_formula(formula: str, ids: list[str], where: str, dt: float = 0.05) -> None:
    """Parse ``formula`` once at load: ScenarioError naming ``where`` if it is wrong."""
    try:
        _specification(formula, used_signals(formula, ids), dt)
    except ScenarioError as exc:
        raise ScenarioError(f"{where}: {exc}") from None
    except Exception as exc:  # rtamt's parse errors (RTAMTException and others)
        raise ScenarioError(f"{where}: not a formula rtamt reads: {exc}") from None


def signals(
    ticks: list[tuple[float, dict[str, tuple[float, float, float]]]],
    summary: dict[str, Any],
    names: list[str],
) -> dict[str, list[float]]:
    """The signals ``names`` over ``ticks`` ((t, {vehicle: (x, y, speed)}) per tick)."""
    from bullet_cbf import cbf

    radii = summary["safety_radius"]
    done = summary["completion_time"]
    kinds = signal_names(list(radii))
    out: dict[str, list[float]] = {"time": [t for t, _ in ticks]}
    for name in names:
        kind, a, *rest = kinds[name]
        if kind == "v":
            out[name] = [cars[a][2] for _, cars in ticks]
        elif kind == "done":
            out[name] = [float(done[a] is not None and t >= done[a] - 1e-9) for t, _ in ticks]
        else:
            b = rest[0]
            pa = [cars[a][:2] for _, cars in ticks]
            pb = [cars[b][:2] for _, cars in ticks]
            if kind == "d":
                out[name] = [math.dist(p, q) for p, q in zip(pa, pb, strict=True)]
            else:
                r = min(radii[a], radii[b])
                out[name] = [float(h) for h in cbf.barrier_h(pa, pb, r)]
    return out


def stl_robustness(formula: str, data: dict[str, list[float]], dt: float) -> float:
    """The formula's robustness at the first sample of ``data`` (rtamt, offline)."""
    names = [k for k in data if k != "time"]
    spec = _specification(formula, names, dt)
    return float(spec.evaluate(data)[0][1])


class TickRecorder:
    """A simulation hook keeping each tick's (t, {vehicle: (x, y, speed)}), the numbers
    exactly as ``trajectory.csv`` writes them (for the STL signals)."""

    def __init__(self) -> None:
        self.ticks: list[tuple[float, dict[str, tuple[float, float, float]]]] = []

    def __call__(self, sim: Any, tick: Any) -> None:
        from bullet_cbf.sim.output import written_number

        cars = {
            r["vehicle"]: (
                written_number(r["x"]),
                written_number(r["y"]),
                written_number(r["speed"]),
            )
            for r in tick.rows
        }
        self.ticks.append((written_number(tick.t), cars))


def read_ticks(folder: Path) -> list[tuple[float, dict[str, tuple[float, float, float]]]]:
    """The ticks of a run folder's ``trajectory.csv`` (as :class:`TickRecorder` keeps them)."""
    import csv

    by_t: dict[float, dict[str, tuple[float, float, float]]] = {}
    with open(Path(folder) / "trajectory.csv", newline="") as fh:
        for row in csv.DictReader(fh):
            cars = by_t.setdefault(float(row["t"]), {})
            cars[row["vehicle"]] = (float(row["x"]), float(row["y"]), float(row["speed"]))
    return list(by_t.items())


def objective_of(
    objective: str,
    formula: str | None,
    summary: dict[str, Any],
    ticks: list[tuple[float, dict[str, tuple[float, float, float]]]],
    dt: float,
) -> float:
    """The objective of a trial from its summary (as ``summary.json`` holds it) and ticks."""
    stl = None
    if objective == "stl":
        names = used_signals(formula, list(summary["safety_radius"]))
        stl = stl_robustness(formula, signals(ticks, summary, names), dt)
    return robustness(objective, summary, stl)


def run_folder_objective(folder: Path, objective: str, formula: str | None = None) -> float:
    """The objective of a ``bullet-cbf run`` folder (its ``summary.json`` and
    ``trajectory.csv``): equal to the evaluation's when the run reproduces it."""
    summary = json.loads((Path(folder) / "summary.json").read_text())
    ticks = read_ticks(folder) if objective == "stl" else []
    return objective_of(objective, formula, summary, ticks, 1.0 / summary["control_rate"])


# -- the worker task -----------------------------------------------------------------------
def evaluate(spec: dict[str, Any]) -> dict[str, Any]:
    """The worker entry point of a search (a backend's task): one trial of the evaluated
    scenario text with its seed, through :func:`bullet_cbf.batch.trial` (the controller
    time budget and a failed row when the trial raises), plus ``objective`` and
    ``violation``; and its perf data (with the Ray node, when on Ray)."""
    from bullet_cbf.batch import trial
    from bullet_cbf.batch.backends import worker_perf
    from bullet_cbf.sim.output import jsonable

    t0 = time.perf_counter()
    recorder = TickRecorder() if spec["objective"] == "stl" else None

    def fields(summary: dict[str, Any]) -> dict[str, Any]:
        doc = jsonable(summary)  # the numbers of summary.json
        ticks = recorder.ticks if recorder else []
        dt = 1.0 / doc["control_rate"]
        value = objective_of(spec["objective"], spec.get("stl"), doc, ticks, dt)
        collisions = len(doc["collisions"])
        return {"objective": value, "violation": is_violation(spec["objective"], value, collisions)}

    row = trial(
        {
            "text": spec["scenario_text"],
            "source": spec["scenario_source"],
            "base_dir": spec.get("scenario_dir"),
        },
        spec["trial_seed"],
        index=spec["index"],
        controller_timeout=spec.get("controller_timeout"),
        hooks=[recorder] if recorder else (),
        fields=fields,
    )
    perf = worker_perf(spec["index"], t0) | {"node": _ray_node()}
    return {"row": row, "perf": perf}


def _ray_node() -> str | None:
    import sys

    ray = sys.modules.get("ray")
    if ray is None or not ray.is_initialized():
        return None
    return ray.get_runtime_context().get_node_id()
