"""The files a search leaves in its folder, written from the study (:mod:`.folder` lists
them): ``evaluations.csv``, ``counterexamples/NN.toml`` (and, given a ``replay``, their
``bullet-cbf run`` folders), ``report.md``, ``convergence.png`` and ``perf.json``.

* ``evaluations.csv``: one row per evaluation, by number: ``number``, every parameter by
  its path (full precision: a row re-runs from its numbers), ``objective``, ``violation``,
  ``collisions``, ``min_h``, ``min_distance``, ``min_ttc`` (None → empty: no pair on a
  collision course), ``trial_seed``, ``state`` (optuna's COMPLETE or FAIL), ``error``.
* ``counterexamples/NN.toml``: the k evaluations with the lowest objective (ties: the
  earlier), NN = 01 the worst for the controller; each is the very scenario file the
  evaluation ran (searched values applied, ``seed`` fixed), so ``bullet-cbf run
  counterexamples/01.toml`` replays its trial byte for byte.  ``unperturbed.toml`` is the
  space's scenario with its overrides only, at 01's seed: what 01 is compared against.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bullet_cbf.falsify.folder import (
    CONVERGENCE,
    COUNTEREXAMPLES,
    EVALUATIONS,
    PERF,
    REPORT,
    UNPERTURBED,
)
from bullet_cbf.falsify.space import Space, scenario_toml

COUNTEREXAMPLES_KEPT = 5
"""k, the counterexample files kept by default (``--counterexamples``)."""

METRICS = ("objective", "violation", "collisions", "min_h", "min_distance", "min_ttc")

OBJECTIVE_NOTES = {
    "min_h": "min h = (d² − R²)/R² over every pair and tick [-]; h < 0 is a violation",
    "min_distance": "min over ticks of the centre distance − R of the closest pair [m]; "
    "< 0 (closer than R) is a violation",
    "min_ttc": "min time-to-collision over every pair and tick [s] (10 s: never on a "
    "collision course); TTC ≤ 0 (footprints overlap) is a violation",
    "stl": "the STL formula's robustness at t = 0 (rtamt); < 0 is a violation",
}
"""One line per objective for the report (:mod:`bullet_cbf.falsify.objective`)."""

Replay = Callable[[Path, Path], None]
"""``replay(scenario_file, folder)``: run a counterexample file into a run folder."""


def evaluation_rows(study: Any, space: Space) -> list[dict[str, Any]]:
    """One dict per evaluation of ``study``, by number (the columns of evaluations.csv)."""
    from bullet_cbf.falsify.search import evaluations

    rows = []
    for t in evaluations(study):
        row = t.user_attrs["row"]
        ok = row.get("status") == "ok"
        rows.append(
            {"number": t.user_attrs["number"]}
            | {p: t.params.get(p) for p in space.names}
            | {
                "objective": row.get("objective") if ok else None,
                "violation": row.get("violation") if ok else None,
                "collisions": row.get("collisions"),
                "min_h": row.get("min_h"),
                "min_distance": row.get("min_distance"),
                "min_ttc": row.get("ttc_min"),
                "trial_seed": t.user_attrs["trial_seed"],
                "state": t.state.name,
                "error": row.get("error"),
            }
        )
    return rows


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(v).lower()
    return repr(v) if isinstance(v, float) else str(v)


def evaluations_csv(rows: list[dict[str, Any]], names: list[str]) -> str:
    from bullet_cbf.sim.output import rows_csv

    columns = ["number", *names, *METRICS, "trial_seed", "state", "error"]
    return rows_csv(rows, columns, _cell)


def stats(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """What a search found: evaluations, failed, best objective and where, violations
    (of which ``collided``: trials with a collision), evaluations up to the first
    violation (1-based count; None: no violation)."""
    ok = [r for r in rows if r["objective"] is not None]
    best = min(ok, key=lambda r: (r["objective"], r["number"]), default=None)
    violating = [r["number"] for r in rows if r["violation"]]
    return {
        "evaluations": len(rows),
        "failed": len(rows) - len(ok),
        "best": None if best is None else best["objective"],
        "best_number": None if best is None else best["number"],
        "violations": len(violating),
        "collided": sum((r["collisions"] or 0) > 0 for r in rows),
        "first_violation": min(violating) + 1 if violating else None,
    }


def best_so_far(rows: list[dict[str, Any]]) -> list[float]:
    """The lowest objective among evaluations 0..n, for every n (NaN before the first)."""
    out, best = [], math.inf
    for r in sorted(rows, key=lambda r: r["number"]):
        if r["objective"] is not None:
            best = min(best, r["objective"])
        out.append(best if math.isfinite(best) else math.nan)
    return out


def ranked(rows: list[dict[str, Any]], k: int) -> list[dict[str, Any]]:
    ok = [r for r in rows if r["objective"] is not None]
    return sorted(ok, key=lambda r: (r["objective"], r["number"]))[:k]


def write_counterexamples(
    space: Space, rows: list[dict[str, Any]], out: Path, k: int
) -> list[dict[str, Any]]:
    """``counterexamples/`` anew (swapped in whole): NN.toml of the best k evaluations and
    ``unperturbed.toml``; returns the k rows."""
    from bullet_cbf.falsify.search import evaluation_text
    from bullet_cbf.sim import output

    best = ranked(rows, k)
    tmp = output.new_sibling_folder(out / COUNTEREXAMPLES)
    for rank, r in enumerate(best, start=1):
        values = {p: r[p] for p in space.names}
        text = evaluation_text(space, values, r["number"], r["trial_seed"])
        output.write_atomic(tmp / f"{rank:02d}.toml", text)
    if best:
        head = (
            f"# bullet-cbf falsify: the scenario of the space {space.source} with its "
            f"overrides and no searched change,\n# at the trial seed of counterexample 01 "
            f"(evaluation {best[0]['number']}): what 01 is compared against\n\n"
        )
        data = space.data({}, best[0]["trial_seed"])
        output.write_atomic(tmp / f"{UNPERTURBED}.toml", scenario_toml(data, head))
    output.replace_folder(tmp, out / COUNTEREXAMPLES)
    return best


def write_outputs(
    space: Space,
    study: Any,
    out: Path,
    sampler: str,
    seed: int,
    k: int = COUNTEREXAMPLES_KEPT,
    replay: Replay | None = None,
) -> dict[str, Any]:
    """Every output file of the search in ``out`` (see the module docstring); with
    ``replay``, counterexample 01 and the unperturbed scenario are run into
    ``counterexamples/01/`` and ``counterexamples/unperturbed/`` and 01's objective is
    checked against its evaluation's.  Returns the search's :func:`stats` (and the
    replay's check, ``reproduced``)."""
    from bullet_cbf.falsify.objective import run_folder_objective
    from bullet_cbf.figures.falsify import save_convergence
    from bullet_cbf.sim.output import write_atomic

    rows = evaluation_rows(study, space)
    write_atomic(out / EVALUATIONS, evaluations_csv(rows, space.names))
    perf = {t.user_attrs["number"]: t.user_attrs.get("perf") for t in _finished(study)}
    write_atomic(out / PERF, json.dumps(dict(sorted(perf.items())), indent=1) + "\n")
    best = write_counterexamples(space, rows, out, k)
    found = stats(rows) | {"sampler": sampler, "seed": seed}
    if replay is not None and best:
        cx = out / COUNTEREXAMPLES
        replay(cx / "01.toml", cx / "01")
        replay(cx / f"{UNPERTURBED}.toml", cx / UNPERTURBED)
        again = run_folder_objective(cx / "01", space.spec.objective, space.spec.stl)
        found["reproduced"] = {"evaluation": best[0]["objective"], "run": again}
    write_atomic(out / REPORT, report(space, found, best, rows))
    save_convergence(
        rows, space.spec.objective, f"{space.source} ({sampler}, seed {seed})", out / CONVERGENCE
    )
    return found


def _finished(study: Any) -> list[Any]:
    from bullet_cbf.falsify.search import evaluations

    return evaluations(study)


def spread(values: list[float]) -> str:
    """median [min, max] of ``values`` ("–" when empty)."""
    if not values:
        return "–"
    med = statistics.median(values)
    if len(values) == 1:
        return f"{med:.4g}"
    return f"{med:.4g} [{min(values):.4g}, {max(values):.4g}]"


def table_row(s: dict[str, Any]) -> str:
    first = "none" if s["first_violation"] is None else str(s["first_violation"])
    best = "–" if s["best"] is None else f"{s['best']:.4g} (#{s['best_number']})"
    return (
        f"| {s['sampler']} | {s['seed']} | {s['evaluations']} | {best} | {s['violations']} "
        f"| {s['collided']} | {first} | {s['failed']} |"
    )


TABLE_HEAD = (
    "| sampler | seed | evaluations | best objective (evaluation) | violations found "
    "| of them with a collision | evaluations to the first violation | failed |\n"
    "|---|---|---|---|---|---|---|---|"
)


def report(
    space: Space, found: dict[str, Any], best: list[dict[str, Any]], rows: list[dict[str, Any]]
) -> str:
    spec = space.spec
    lines = [
        f"# Falsification of {space.scenario.spec.name} ({space.source})",
        "",
        f"Objective `{spec.objective}`: {OBJECTIVE_NOTES[spec.objective]}; a collision is a "
        "violation whatever the objective." + (f"  Formula: `{spec.stl}`." if spec.stl else ""),
        "",
        "Overrides: "
        + (", ".join(f"`{k} = {v!r}`" for k, v in spec.overrides.items()) or "none")
        + ".  Searched: "
        + ", ".join(
            f"`{p.path}` ∈ [{p.low:g}, {p.high:g}]" + (" (log)" if p.log else "")
            for p in spec.param
        )
        + ".",
        "",
        TABLE_HEAD,
        table_row(found),
        "",
    ]
    if best:
        names = space.names
        lines += [
            f"## The {len(best)} lowest objectives (counterexamples/NN.toml)",
            "",
            "| NN | evaluation | objective | violation | collisions | min h | min distance [m] "
            "| min TTC [s] | trial seed | " + " | ".join(names) + " |",
            "|" + "---|" * (9 + len(names)),
        ]
        for rank, r in enumerate(best, start=1):
            cells = [f"{rank:02d}", r["number"], r["objective"], r["violation"], r["collisions"]]
            cells += [r["min_h"], r["min_distance"], r["min_ttc"], r["trial_seed"]]
            cells += [f"{r[p]:.6g}" for p in names]
            lines.append("| " + " | ".join("–" if c is None else str(c) for c in cells) + " |")
        lines.append("")
    again = found.get("reproduced")
    if again is not None:
        same = again["run"] == again["evaluation"]
        lines += [
            f"`bullet-cbf run counterexamples/01.toml` (run folder `counterexamples/01/`): "
            f"objective {again['run']!r}, the evaluation's {again['evaluation']!r}: "
            + ("reproduced exactly." if same else "**NOT reproduced**."),
            "",
        ]
    failed = [r for r in rows if r["state"] != "COMPLETE"]
    if failed:
        lines += [f"{len(failed)} evaluation(s) failed; the first: {failed[0]['error']}", ""]
    return "\n".join(lines)
