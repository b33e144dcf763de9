"""The safety experiment: every shipped scenario, noise-free, in every barrier form.

Issue 26's question, asked of the whole testbed: with exact sensors and no motion noise,
does a form keep every pair out of the safety disc (min h ≥ 0), without a collision and
without an infeasible tick?  :func:`reproduce_safety` runs one batch per form, scenario
and ego (:func:`bullet_cbf.experiments.efficiency.run_grid`) into
``OUT/<form>/<scenario>/<ego>/`` on one batch seed (trial ``i`` of every form and ego
starts from the same spawn), every car in the form (:func:`bullet_cbf.scenario.with_barrier`)
and the noise zeroed (:func:`bullet_cbf.scenario.without_noise`); ``own`` keeps the
scenario's ego, ``cbf_qp`` replaces it.  The report (``safety.{md,csv,json}``) has one
row per form, scenario and ego.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bullet_cbf.batch import BatchError, BatchOptions
from bullet_cbf.experiments.efficiency import _max, _min, censored_time, grid_provenance, run_grid
from bullet_cbf.experiments.report import Column, Stat, report_folder, write_table
from bullet_cbf.sim.output import FILE, FOLDER

SAFETY_FORMS = ("brake", "hocbf", "paper")
"""Barrier forms the experiment runs, in the report's order (every car in the form)."""
SAFETY_METHODS: dict[str, dict[str, str]] = {"own": {}, "cbf_qp": {"ego": "cbf_qp"}}
"""Ego → controller overrides: ``own`` the scenario's ego, ``cbf_qp`` a CBF-QP ego."""

SAFETY_LAYOUT = {f"safety.{ext}": FILE for ext in ("md", "csv", "json")} | {
    form: {"*": dict.fromkeys(SAFETY_METHODS, FOLDER)} for form in SAFETY_FORMS
}
"""What ``reproduce safety`` writes: the report and one batch folder per form, scenario
and ego."""


def safety_scenarios(
    names: tuple[str, ...] | None = None, forms: tuple[str, ...] = SAFETY_FORMS
) -> dict[str, Any]:
    """``{"<form>/<scenario>": Scenario}``: every shipped scenario (or ``names``),
    noise-free, every car in the form."""
    from bullet_cbf import scenario as scenario_mod

    try:
        base = {
            n: scenario_mod.without_noise(scenario_mod.load(n))
            for n in (names or tuple(scenario_mod.shipped_names()))
        }
    except scenario_mod.ScenarioError as exc:
        raise BatchError(str(exc)) from None
    return {
        f"{form}/{name}": scenario_mod.with_barrier(sc, form)
        for form in forms
        for name, sc in base.items()
    }


def safety_rows(grid: dict[tuple[str, str], list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """One report row per (form/scenario, ego)."""
    out = []
    for (key, method), rows in grid.items():
        ok = [r for r in rows if r["status"] == "ok"]
        form, _, sc = key.rpartition("/")
        ticks = sum(r.get("car_ticks") or 0 for r in ok)
        infeasible = sum(r["infeasible_steps"] for r in ok)
        override = sum(r.get("override_steps") or 0 for r in ok)
        out.append(
            {
                "form": form,
                "scenario": sc,
                "method": method,
                "trials": len(rows),
                "failed": len(rows) - len(ok),
                "collisions": sum(r["collisions"] for r in ok),
                "trials_with_collision": sum(r["collisions"] > 0 for r in ok),
                "min_h": _min(ok, "min_h"),
                "trials_h_negative": sum(r["min_h"] is not None and r["min_h"] < 0 for r in ok),
                "infeasible_steps": infeasible,
                "infeasible_share": 100.0 * infeasible / ticks if ticks else None,
                "emergency_brakes": sum(r["emergency_brakes"] for r in ok),
                "override_steps": override,
                "override_share": 100.0 * override / ticks if ticks else None,
                "certificate_violations": sum(r.get("certificate_violations") or 0 for r in ok),
                "hard_brakes_others": sum(r.get("hard_brakes_others") or 0 for r in ok),
                "drac_max": _max(ok, "drac_max"),
                "task_time": Stat.of([censored_time(r) for r in ok]),
                "not_completed": sum(r["task_time"] is None for r in ok),
                "deadlocks": sum(bool(r["deadlock"]) for r in ok),
            }
        )
    return out


SAFETY_COLUMNS = [
    Column("form", "barrier"),
    Column("scenario", "scenario"),
    Column("method", "ego"),
    Column("trials", "trials"),
    Column("collisions", "collisions"),
    Column("min_h", "min h", 3),
    Column("trials_h_negative", "trials h<0"),
    Column("infeasible_steps", "infeasible ticks"),
    Column("infeasible_share", "infeasible [% car-ticks]", -2),
    Column("emergency_brakes", "onsets"),
    Column("override_steps", "override ticks"),
    Column("override_share", "override [% car-ticks]", -2),
    Column("certificate_violations", "cert. violations"),
    Column("hard_brakes_others", "others' hard brakes"),
    Column("drac_max", "max DRAC [m/s²]", 2),
    Column("task_time", "completion time [s]", 2),
    Column("not_completed", "not completed"),
    Column("deadlocks", "deadlocks"),
]

SAFETY_NOTES = [
    "noise-free: position, speed and heading std and motion std 0 (the trackers still run "
    "on the exact, sampled measurements); every car of a trial in the row's barrier form.",
    "ego: 'own' = the scenario's ego (impact_aware on the shipped ones), 'cbf_qp' = a "
    "CBF-QP ego; on 'roundabout' the ego meets nobody, so both egos give the same runs.",
    "min h: the smallest h = (d² − R²)/R² over every pair, tick and trial (true states); "
    "infeasible ticks: car-ticks whose QP had no solution (and their % of all car-ticks); "
    "onsets: infeasibility episodes.",
    "override ticks: 'brake' form only, car-ticks on which the behaviour rows did not fit "
    "inside the certificate (the certificate governed); cert. violations: car-ticks on "
    "which even the brake failed a pair's certificate (the model was wrong).",
    "others' hard brakes: onsets of commanded decelerations > 4 m/s² or emergency brakes "
    "of the cars other than the ego; DRAC: SUMO's deceleration rate to avoid a crash.",
    "completion time: censored (an unfinished task counts as the trial's duration).",
]


def reproduce_safety(
    out: Path,
    options: BatchOptions | None = None,
    scenarios: tuple[str, ...] | None = None,
    forms: tuple[str, ...] = SAFETY_FORMS,
) -> dict[str, Path]:
    """Run the safety experiment into ``out`` and write ``safety.{md,csv,json}``;
    ``options.trials`` defaults to 50 per form, scenario and ego."""
    from bullet_cbf.batch import git_commit
    from bullet_cbf.sim.output import versions

    options = (options or BatchOptions()).with_trials(50)
    with report_folder(out, "safety", SAFETY_LAYOUT, "safety.json"):
        keys = safety_scenarios(scenarios, forms)
        grid = run_grid(out, keys, SAFETY_METHODS, options)
        provenance, warnings = grid_provenance(out, list(grid))
        meta = {
            "batches": provenance,
            "experiment": "safety",
            "trials": options.trials,
            "seed": options.seed,
            "duration": options.duration,
            "methods": SAFETY_METHODS,
            "versions": versions(),
            "git": git_commit(),
        }
        title = (
            f"Safety, noise-free: every shipped scenario and barrier form "
            f"({options.trials} trials each, seed {options.seed})"
        )
        return write_table(
            out, "safety", title, SAFETY_COLUMNS, safety_rows(grid), [*warnings, *SAFETY_NOTES],
            meta,
        )  # fmt: skip
