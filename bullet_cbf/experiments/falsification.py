"""``bullet-cbf reproduce falsification``: the samplers compared on one space.

For every sampler (random, tpe, cmaes) and search seed S, S+1, ..., S+K−1 one search of
``--trials`` evaluations (:func:`bullet_cbf.falsify.search.search`, resumable) into
``OUT/<sampler>/seed<S>/``, all on one backend; then per sampler, over its K searches:
the best objective (median [min, max]), the violations found, the searches that found
one and the evaluations to the first violation.  Written as ``falsification.md``,
``.csv`` and ``.json`` and ``figures/convergence_by_sampler.png`` (median best so far,
min–max band).  Each search folder holds its own ``report.md`` and counterexample
files; ``bullet-cbf falsify`` on that folder's space, sampler and seed replays them.
"""

from __future__ import annotations

import csv
import io
import json
import statistics
from pathlib import Path
from typing import Any

from bullet_cbf.batch.backends import make_backend
from bullet_cbf.batch.options import BatchOptions
from bullet_cbf.batch.store import BatchError

DEFAULT_SPACE = "ramp_paper_form"
"""The shipped space of the samplers' table (``docs/falsification.md``): the paper's form
at the paper's ramp spawn."""
BUDGET = 200
"""Evaluations per search (``--trials``), as the issue asks."""
SEARCHES = 3
"""Search seeds per sampler (``--searches``)."""


def reproduce_falsification(
    out: Path,
    options: BatchOptions,
    space: str | None = None,
    searches: int = SEARCHES,
    samplers: tuple[str, ...] | None = None,
) -> dict[str, Path]:
    """Run the grid of searches (see the module docstring) and write its report."""
    from bullet_cbf.falsify.outputs import best_so_far, evaluation_rows, stats, write_outputs
    from bullet_cbf.falsify.search import SAMPLERS, open_study, search
    from bullet_cbf.falsify.space import load_space
    from bullet_cbf.scenario import ScenarioError

    if options.duration is not None:
        raise BatchError(
            "--duration: not an option of 'reproduce falsification' (the space sets it)"
        )
    if options.retry_failed:
        raise BatchError("--retry-failed: not an option of 'reproduce falsification'")
    if not isinstance(searches, int) or searches < 1:
        raise BatchError(f"--searches: must be a whole number >= 1 (got {searches})")
    try:
        sp = load_space(space or DEFAULT_SPACE)
    except ScenarioError as exc:
        raise BatchError(str(exc)) from None
    budget = options.with_trials(BUDGET).trials
    samplers = samplers or SAMPLERS
    shared = make_backend(options.backend, options.workers, options.ray_address)
    found: list[dict[str, Any]] = []
    curves: dict[str, list[list[float]]] = {s: [] for s in samplers}
    try:
        for sampler in samplers:
            for k in range(searches):
                seed = options.seed + k
                folder = Path(out) / sampler / f"seed{seed}"
                search(sp, budget, folder, sampler, seed, backend=shared, progress=options.progress)
                study = open_study(folder)
                rows = [r for r in evaluation_rows(study, sp) if r["number"] < budget]
                write_outputs(sp, study, folder, sampler, seed)
                found.append(stats(rows) | {"sampler": sampler, "seed": seed})
                curves[sampler].append(best_so_far(rows))
    finally:
        shared.close()
    return write_report(Path(out), sp, found, curves, budget)


def summarise(found: list[dict[str, Any]], sampler: str, budget: int) -> dict[str, Any]:
    """One sampler's searches in numbers (the table's row)."""
    mine = [f for f in found if f["sampler"] == sampler]
    best = [f["best"] for f in mine if f["best"] is not None]
    firsts = [f["first_violation"] for f in mine if f["first_violation"] is not None]
    return {
        "sampler": sampler,
        "searches": len(mine),
        "budget": budget,
        "best_median": statistics.median(best) if best else None,
        "best_min": min(best, default=None),
        "best_max": max(best, default=None),
        "violations": [f["violations"] for f in mine],
        "collided": [f["collided"] for f in mine],
        "found_violation": len(firsts),
        "first_violation_median": statistics.median(firsts) if firsts else None,
        "first_violation": [f["first_violation"] for f in mine],
        "failed": sum(f["failed"] for f in mine),
    }


def _spread(med: float | None, lo: float | None, hi: float | None) -> str:
    if med is None:
        return "–"
    return f"{med:.4f} [{lo:.4f}, {hi:.4f}]"


def _list(values: list[Any]) -> str:
    return ", ".join("none" if v is None else str(v) for v in values)


def write_report(
    out: Path,
    space: Any,
    found: list[dict[str, Any]],
    curves: dict[str, list[list[float]]],
    budget: int,
) -> dict[str, Path]:
    from bullet_cbf.falsify.outputs import OBJECTIVE_NOTES, TABLE_HEAD, table_row
    from bullet_cbf.figures.falsify import save_convergence_by_sampler
    from bullet_cbf.sim.output import write_atomic

    rows = [summarise(found, s, budget) for s in curves]
    seeds = sorted({f["seed"] for f in found})
    lines = [
        f"# Falsification: samplers compared on {space.source} ({space.scenario.spec.name})",
        "",
        f"Objective `{space.spec.objective}`: {OBJECTIVE_NOTES[space.spec.objective]}; a "
        "collision is a violation whatever the objective.  "
        f"{budget} evaluations per search, search seeds {_list(seeds)}.",
        "",
        "| sampler | searches | best objective, median [min, max] | violations found per "
        "search | of them with a collision | searches with a violation | evaluations to the "
        "first violation, median (per search) | failed evaluations |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        first = "–" if r["first_violation_median"] is None else f"{r['first_violation_median']:g}"
        lines.append(
            f"| {r['sampler']} | {r['searches']} | "
            f"{_spread(r['best_median'], r['best_min'], r['best_max'])} | "
            f"{_list(r['violations'])} | {_list(r['collided'])} | "
            f"{r['found_violation']}/{r['searches']} | "
            f"{first} ({_list(r['first_violation'])}) | {r['failed']} |"
        )
    lines += [
        "",
        "'none': the search found no violation within its budget (the median is over the "
        "searches that found one).  Every search:",
        "",
        TABLE_HEAD,
        *(table_row(f) for f in found),
        "",
    ]
    paths = {"md": out / "falsification.md", "csv": out / "falsification.csv"}
    write_atomic(paths["md"], "\n".join(lines))
    buf = io.StringIO()
    keys = ["sampler", "seed", "evaluations", "best", "best_number", "violations", "collided"]
    keys += ["first_violation", "failed"]
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(keys)
    for f in found:
        w.writerow(["" if f[k] is None else f[k] for k in keys])
    write_atomic(paths["csv"], buf.getvalue())
    paths["json"] = out / "falsification.json"
    doc = {"space": space.source, "budget": budget, "samplers": rows, "searches": found}
    write_atomic(paths["json"], json.dumps(doc, indent=2) + "\n")
    paths["figure"] = save_convergence_by_sampler(
        curves, space.spec.objective, f"{space.source}, {budget} evaluations per search", out
    )
    return paths
