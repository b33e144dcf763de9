"""The efficiency experiment (paper Sec. IV-B) over the batch machinery.

:func:`run_grid` runs one batch (:func:`bullet_cbf.batch.run_batch`) per scenario and
method into ``OUT/<scenario key>/<method>/``, all on the same batch seed, so trial
``i`` of every method starts from the same positions with the same noise (paired
trials); one backend (process pool or Ray connection) serves them all; reruns resume
each batch.  The report is written by :func:`bullet_cbf.experiments.report.write_table`.

The experiment: ego = ``impact_aware`` vs ego =
``cbf_qp``, the others ``cbf_qp`` at 20 m/s nominal, on four scenarios
(:data:`EFFICIENCY_SCENARIOS`) and in both barrier forms (every car of a trial in
the same form, :func:`bullet_cbf.scenario.with_barrier`), into
``OUT/<form>/<scenario>/<method>/``.  Reported per form, scenario and method: the
task completion time (censored: an unfinished task counts as the trial's duration;
and over the seeds where both egos finished), the paired gain with a Wilcoxon
signed-rank test, deadlocks, collisions, min h, min TTC and the others' deviation
(:data:`EFFICIENCY_NOTES`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from bullet_cbf.batch import BatchError, BatchOptions, read_rows, run_batch
from bullet_cbf.batch.backends import make_backend
from bullet_cbf.cbf import BARRIERS
from bullet_cbf.experiments.report import Column, Stat, report_folder, write_table
from bullet_cbf.figures.folders import PLOT_LAYOUT
from bullet_cbf.sim.output import FIGURES, FILE, FOLDER

EFFICIENCY_SCENARIOS: dict[str, str] = {
    "ramp_merge_cautious": "ramp: the efficiency scenario (cautious main-lane car)",
    "ramp_merge": "ramp: the control (assertive main-lane car)",
    "ramp_merge_paper": "ramp: the paper's spawn, 38–46 m before the merge",
    "roundabout_entry": "roundabout: the ego meets a circulating car at its entry",
}
"""Scenario → its role in the experiment (shipped scenarios, loaded by name)."""
EFFICIENCY_FORMS = ("hocbf", "paper")
"""Barrier forms the experiment runs (every car of a trial in the same form)."""
EFFICIENCY_METHODS: dict[str, dict[str, str]] = {
    "impact_aware": {"ego": "impact_aware"},
    "cbf_qp": {"ego": "cbf_qp"},
}
"""Method name → controller overrides (the others keep the scenario's ``cbf_qp``)."""

_PAPER_RAMP = {"impact_aware": (3.42, 1.34), "cbf_qp": (4.24, 1.54), "improvement": 19.34}
_PAPER_ROUNDABOUT = {"impact_aware": (9.77, 3.60), "cbf_qp": (10.26, 3.83), "improvement": 4.87}
PAPER_EFFICIENCY: dict[str, dict[str, Any]] = {
    "ramp_merge": _PAPER_RAMP,
    "ramp_merge_cautious": _PAPER_RAMP,
    "ramp_merge_paper": _PAPER_RAMP,
    "roundabout": _PAPER_ROUNDABOUT,
    "roundabout_entry": _PAPER_ROUNDABOUT,
}
"""The paper's task completion times, mean ± std [s], 100 trials, and its improvement [%],
beside each of our scenarios of that experiment (ramp or roundabout)."""


EFFICIENCY_LAYOUT = (
    {f"efficiency.{ext}": FILE for ext in ("md", "csv", "json")}
    | {FIGURES: PLOT_LAYOUT}
    | {form: {"*": dict.fromkeys(EFFICIENCY_METHODS, FOLDER)} for form in BARRIERS}
)
"""What ``reproduce efficiency`` writes into its folder: the report, ``figures/``, and one
batch folder per form (any of them, not only the defaults), scenario and method (guarded
by :func:`run_batch` itself)."""


def paper_efficiency(key: str) -> dict[str, Any]:
    """The paper's numbers for a scenario key (``ramp_merge`` or ``hocbf/ramp_merge``)."""
    return PAPER_EFFICIENCY.get(key.rsplit("/", 1)[-1], {})


# -- running a grid of paired batches -------------------------------------------------------
def run_grid(
    out: Path,
    scenarios: dict[str, Any],
    methods: dict[str, dict[str, str]],
    options: BatchOptions,
) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """One batch per (scenario key, method) in ``out/<key>/<method>``; rows by index.

    ``scenarios`` maps a key (a relative folder, e.g. ``hocbf/ramp_merge``) to a
    loaded :class:`~bullet_cbf.scenario.Scenario`, so every method of a key runs the
    same text; ``options`` (``trials`` given) hold for every batch, which share one
    backend.  The code cannot be pinned that way: :func:`grid_provenance` tells
    afterwards whether all batches ran the same sources.
    """
    if options.trials is None:
        raise BatchError("--trials: must be a whole number >= 1 (got None)")
    shared = make_backend(options.backend, options.workers, options.ray_address)
    rows = {}
    try:
        for key, sc in scenarios.items():
            for name, controllers in methods.items():
                res = run_batch(
                    sc,
                    options.trials,
                    out / key / name,
                    controllers=controllers,
                    **(options.run_kwargs() | {"backend": shared}),
                )
                rows[key, name] = [r for r in res.rows if r["index"] < options.trials]
    finally:
        shared.close()
    return rows


def grid_provenance(out: Path, keys: list[tuple[str, str]]) -> tuple[dict[str, Any], list[str]]:
    """Per batch: scenario and code sha256 and git commit; and warnings when the batches
    of one scenario ran different scenario texts or any two batches different code."""
    prov, warnings = {}, []
    for sc, method in keys:
        m = json.loads((out / sc / method / "manifest.json").read_text())
        runs = [r for r in m.get("runs", []) if r.get("ran") != 0]  # those that made rows
        prov[f"{sc}/{method}"] = {
            "scenario_sha256": m["identity"]["scenario_sha256"],
            "code_sha256": sorted({r.get("code_sha256") for r in runs} - {None}),
            "git": [r.get("git") for r in runs],
        }
    for sc in dict.fromkeys(k[0] for k in keys):
        shas = {p["scenario_sha256"] for k, p in prov.items() if k.rsplit("/", 1)[0] == sc}
        if len(shas) > 1:
            warnings.append(f"WARNING: the {sc} batches ran different scenario files: not paired")
    if len({c for p in prov.values() for c in p["code_sha256"]}) > 1:
        warnings.append(
            "WARNING: the batches ran different source code (edited during the run); "
            "rerun into a new folder for a clean comparison"
        )
    return prov, warnings


# -- the efficiency experiment --------------------------------------------------------------
def _mean(rows: list[dict[str, Any]], key: str, ego: bool = False) -> float | None:
    """The mean of ``key`` over the rows that have it (``ego``: of ``key.<the row's ego>``)."""
    v = [r.get(f"{key}.{r.get('ego')}" if ego else key) for r in rows]
    v = [x for x in v if x is not None]
    return float(np.mean(v)) if v else None


def _min(rows: list[dict[str, Any]], key: str) -> float | None:
    return min((r[key] for r in rows if r.get(key) is not None), default=None)


def _max(rows: list[dict[str, Any]], key: str) -> float | None:
    return max((r[key] for r in rows if r.get(key) is not None), default=None)


def censored_time(row: dict[str, Any]) -> float | None:
    """The task time, or the run's duration when the task did not finish [s]."""
    if row.get("task_time_censored") is not None:
        return row["task_time_censored"]
    return row.get("task_time") if row.get("task_time") is not None else row.get("sim_time")


def paired_stats(base: list[dict[str, Any]], other: list[dict[str, Any]]) -> dict[str, Any]:
    """Paired comparison of ``other`` against ``base`` on the seeds both ran (same index).

    Censored times (unfinished = duration): gain = T_base − T_other per seed [s] as a
    :class:`Stat`, improvement in % of the base's censored mean, faster/slower seed
    counts, and the two-sided Wilcoxon signed-rank p-value (scipy; zero differences
    dropped, needs ≥ 6 non-zero pairs).  Over the seeds where both finished: the
    two means and the improvement.
    """
    from scipy.stats import wilcoxon

    mine = {r["index"]: r for r in other if r["status"] == "ok"}
    pairs = [(r, mine[r["index"]]) for r in base if r["status"] == "ok" and r["index"] in mine]
    out: dict[str, Any] = {"paired_n": len(pairs)}
    if not pairs:
        return out
    a = np.array([(censored_time(b), censored_time(o)) for b, o in pairs], dtype=float)
    diff = a[:, 0] - a[:, 1]
    out["paired_gain"] = Stat.of(list(diff))
    out["improvement"] = 100.0 * float(diff.mean() / a[:, 0].mean())
    out["faster_in"] = int(np.sum(diff > 1e-9))
    out["slower_in"] = int(np.sum(diff < -1e-9))
    out["faster_slower"] = f"{out['faster_in']}/{out['slower_in']}"
    nonzero = diff[np.abs(diff) > 1e-9]
    out["wilcoxon_p"] = float(wilcoxon(nonzero).pvalue) if nonzero.size >= 6 else None
    both = [(b["task_time"], o["task_time"]) for b, o in pairs
            if b.get("task_time") is not None and o.get("task_time") is not None]  # fmt: skip
    out["both_n"] = len(both)
    if both:
        f = np.array(both)
        out["improvement_both"] = 100.0 * float((f[:, 0] - f[:, 1]).mean() / f[:, 0].mean())
    return out


def efficiency_rows(
    grid: dict[tuple[str, str], list[dict[str, Any]]], base: str = "cbf_qp"
) -> list[dict[str, Any]]:
    """One report row per (scenario key, method), with the paper's numbers and paired stats."""
    out = []
    for (key, method), rows in grid.items():
        ok = [r for r in rows if r["status"] == "ok"]
        done = [r for r in ok if r["task_time"] is not None]
        form, _, sc = key.rpartition("/")
        paper = paper_efficiency(key)
        ref = grid.get((key, base))
        both = {r["index"] for r in done}  # the seeds where every method of this key finished
        for (k, _), others in grid.items():
            if k == key:
                both &= {r["index"] for r in others if r.get("task_time") is not None}
        row: dict[str, Any] = {
            "scenario": sc,
            "form": form or None,
            "method": method,
            "trials": len(rows),
            "failed": len(rows) - len(ok),
            "not_completed": len(ok) - len(done),
            "task_time": Stat.of([censored_time(r) for r in ok]),
            "task_time_paper": paper.get(method),
            "task_time_both": Stat.of([r["task_time"] for r in done if r["index"] in both]),
            "cmd_deviation_ego": _mean(ok, "cmd_deviation", ego=True),
            "cmd_deviation_others": _mean(ok, "cmd_deviation_others"),
            "speed_deviation_integral_others": _mean(ok, "speed_deviation_integral_others"),
            "min_distance": _min(ok, "min_distance"),
            "min_h": _min(ok, "min_h"),
            "ttc_min": _min(ok, "ttc_min"),
            "pet_min": _min(ok, "pet_min"),
            "collisions": sum(r["collisions"] for r in ok),
            "trials_with_collision": sum(r["collisions"] > 0 for r in ok),
            "collisions_trials": f"{sum(r['collisions'] for r in ok)} "
            f"({sum(r['collisions'] > 0 for r in ok)})",
            "emergency_brakes": sum(r["emergency_brakes"] for r in ok),
            "infeasible_steps": sum(r["infeasible_steps"] for r in ok),
            "infeasible_share": _mean(ok, "infeasible_share"),
            "hard_brakes_others": sum(r.get("hard_brakes_others") or 0 for r in ok),
            "drac_max": _max(ok, "drac_max"),
            "unreachable_commands": sum(r.get("unreachable_commands") or 0 for r in ok),
            "deadlocks": sum(bool(r["deadlock"]) for r in ok),
        }
        if method != base and ref is not None:
            row |= paired_stats(ref, rows)
            row["improvement_paper"] = paper.get("improvement")
        out.append(row)
    return out


EFFICIENCY_COLUMNS = [
    Column("form", "barrier"),
    Column("scenario", "scenario"),
    Column("method", "ego"),
    Column("task_time", "completion time [s]", 2, paper="task_time_paper"),
    Column("improvement", "improvement [%]", 1, paper="improvement_paper"),
    Column("paired_gain", "paired gain [s]", 2),
    Column("faster_slower", "faster/slower"),
    Column("wilcoxon_p", "Wilcoxon p", -2),
    Column("task_time_both", "both finished [s]", 2),
    Column("improvement_both", "improvement, both finished [%]", 1),
    Column("not_completed", "not completed"),
    Column("deadlocks", "deadlocks"),
    Column("collisions_trials", "collisions (trials)"),
    Column("min_h", "min h", 3),
    Column("ttc_min", "min TTC [s]", 2),
    Column("cmd_deviation_others", "others' command deviation [m/s]", 2),
    Column("emergency_brakes", "infeasibility onsets"),
    Column("infeasible_share", "infeasible car-ticks", -2),
    Column("hard_brakes_others", "others' hard brakes"),
    Column("drac_max", "max DRAC [m/s²]", 2),
    Column("unreachable_commands", "unreachable commands"),
]

EFFICIENCY_NOTES = [
    "completion time: the task completion time (ramp: both cars 20 m past the merge "
    "point; roundabout_entry: the ego 20 m past its merge point), mean ± sample std "
    "over all trials, censored: a task not finished within the scenario's duration "
    "counts as that duration ('not completed' says how many); 'both finished': over "
    "the seeds where both egos finished.",
    "improvement: (T_cbf_qp − T_impact_aware) / T_cbf_qp × 100 on the paired censored "
    "means; 'paired gain' is T_cbf_qp − T_impact_aware per seed, 'faster/slower' the "
    "seeds where impact_aware finished first / last (the rest are ties); Wilcoxon p: "
    "two-sided signed-rank test on the non-zero paired differences (scipy).",
    "deadlock: for 3 s every unfinished task car commanded ≤ 0.5 m/s or had an "
    "infeasible QP (on commanded speeds, so that motion noise cannot hide it).",
    "min h: the smallest h = (d² − R²)/R² over every pair, tick and trial (h < 0: a car "
    "inside another's safety disc); min TTC: SUMO's time-to-collision at constant "
    "velocities of the car rectangles, the smallest over every pair, tick and trial.",
    "others' command deviation: mean |commanded − nominal speed| over the task window, "
    "averaged over the other cars, then over trials.",
    "infeasibility onsets: CBF-QP infeasibility episodes (all cars); unreachable "
    "commands: feasible commands further below the speed than the car can brake in "
    "one control period, in the form's reading (bullet_cbf.cbf.unreachable).",
    "barrier: 'hocbf' = every car enforces its row at acceleration level, 'paper' = the "
    "paper's speed-level form (bullet_cbf.cbf); both egos in the same form as the others.",
    "paper: Lyu et al., Sec. IV-B, 100 trials each, on their ramp and roundabout "
    "(beside each of our ramp scenarios and roundabout_entry); its roundabout "
    "improvement (4.87 %) does not follow from its means ((10.26 − 9.77) / 10.26 = 4.78 %).",
]


def efficiency_scenarios(
    names: tuple[str, ...] | None = None, forms: tuple[str, ...] = EFFICIENCY_FORMS
) -> dict[str, Any]:
    """``{"<form>/<scenario>": Scenario}`` of the experiment (every car in that form)."""
    from bullet_cbf import scenario as scenario_mod

    try:
        base = {n: scenario_mod.load(n) for n in (names or tuple(EFFICIENCY_SCENARIOS))}
    except scenario_mod.ScenarioError as exc:
        raise BatchError(str(exc)) from None
    out = {}
    for form in forms:
        for name, sc in base.items():
            out[f"{form}/{name}"] = scenario_mod.with_barrier(sc, form)
    return out


def reproduce_efficiency(
    out: Path,
    options: BatchOptions | None = None,
    scenarios: tuple[str, ...] | None = None,
    forms: tuple[str, ...] = EFFICIENCY_FORMS,
    figure: bool = True,
) -> dict[str, Path]:
    """Run the efficiency experiment into ``out``; write ``efficiency.{md,csv,json}`` and
    the paper-style figure of a representative paired seed
    (:mod:`bullet_cbf.figures.efficiency`); ``options.trials`` defaults to the paper's 100."""
    from bullet_cbf.batch import git_commit
    from bullet_cbf.sim.output import versions

    options = (options or BatchOptions()).with_trials(100)
    with report_folder(out, "efficiency", EFFICIENCY_LAYOUT, "efficiency.json"):
        trials, seed = options.trials, options.seed
        keys = efficiency_scenarios(scenarios, forms)
        grid = run_grid(out, keys, EFFICIENCY_METHODS, options)
        rows = efficiency_rows(grid)
        provenance, warnings = grid_provenance(out, list(grid))
        meta = {
            "batches": provenance,
            "experiment": "efficiency",
            "trials": trials,
            "seed": seed,
            "duration": options.duration,
            "methods": EFFICIENCY_METHODS,
            "scenarios": {k: EFFICIENCY_SCENARIOS.get(k.rsplit("/", 1)[-1], "") for k in keys},
            "versions": versions(),
            "git": git_commit(),
        }
        title = f"Task efficiency: impact-aware vs CBF-QP ego ({trials} paired trials, seed {seed})"
        notes = [*warnings, *EFFICIENCY_NOTES]
        paths = write_table(out, "efficiency", title, EFFICIENCY_COLUMNS, rows, notes, meta)
        if figure:
            from bullet_cbf.figures.efficiency import representative_figure

            paths |= representative_figure(
                out, grid, keys, EFFICIENCY_METHODS, duration=options.duration
            )
    return paths


def load_grid(out: Path) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """The rows of every ``out/[<form>/]<scenario>/<method>/results.jsonl`` (for plots)."""
    grid = {}
    for pattern in ("*/*/results.jsonl", "*/*/*/results.jsonl"):
        for path in sorted(Path(out).glob(pattern)):
            key = path.parent.parent.relative_to(out).as_posix()
            grid[key, path.parent.name] = read_rows(path.parent)
    return grid
