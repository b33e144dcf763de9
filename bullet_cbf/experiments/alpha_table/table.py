"""Paper Table I: how well four methods learn a target driver's α, over roundabout trials.

``bullet-cbf reproduce alpha-table [--trials 200] [--seed S] [--workers W] [--out DIR]``
runs the trials as a batch (``run_batch(task=batch_task)``: one resumable row per trial
in ``OUT/trials/results.jsonl``) and writes ``OUT/alpha_table.{md,csv,json}`` with the
paper's columns (average and std of the MSE, all trials and the best 95 %) per method,
the paper's values and our relative error, and Fig. 2a/2b of one representative trial
into ``OUT/figures`` (``bullet-cbf plot OUT --fig2 [--trial N]`` draws them again, for any
trial: :func:`rerun_figures`).  The trial is :mod:`.trial` (its names are importable from here),
the figures :mod:`.figures`; how the trial is set up, what data each method sees and
why: ``docs/experiments.md``, "The α table (paper Table I)".
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bullet_cbf.batch.options import BatchOptions
from bullet_cbf.cbf import BARRIERS
from bullet_cbf.experiments.alpha_table.figures import trial_figures
from bullet_cbf.experiments.alpha_table.layout import (
    LAYOUT,
    METHOD_KEYS,
    REFERENCE_KEYS,
    TableLayout,
    draw,
    form_folders,
    table_scenario,
    trial_scenario,
)
from bullet_cbf.experiments.alpha_table.trial import (
    PaceCar,
    TrialRecorder,
    TrialResult,
    estimate_all,
    run_trial,
    trial_row,
)
from bullet_cbf.experiments.report import report_folder
from bullet_cbf.figures.folders import PLOT_LAYOUT
from bullet_cbf.sim.output import FIGURES, FILE, FOLDER

__all__ = [  # the trial's names stay importable from here (PaceCar: the scenarios' "controller")
    "LAYOUT",
    "METHOD_KEYS",
    "REFERENCE_KEYS",
    "PaceCar",
    "TableLayout",
    "TrialRecorder",
    "TrialResult",
    "batch_task",
    "draw",
    "estimate_all",
    "representative_trial",
    "reproduce_alpha_table",
    "rerun_figures",
    "run_trial",
    "table_rows",
    "table_scenario",
    "timing_share",
    "trial_figures",
    "trial_row",
    "trial_scenario",
]

PAPER = {
    "Ours w/CMS": (0.3267, 3.1323, 0.0023, 0.0041),
    "NBF w/CMS": (0.6905, 3.7423, 0.1678, 0.1477),
    "Parametric-CBF": (0.3692, 0.2121, 0.3454, 0.1893),
    "NBF w/o CMS": (0.5832, 0.2754, 0.5531, 0.2481),
}
"""Paper Table I (200 trials, motion noise N(0, 1)): average MSE (all), std MSE (all),
average MSE (best 95 %), std MSE (best 95 %)."""
STATS = ("mse_all_mean", "mse_all_std", "mse_best_mean", "mse_best_std")
BEST_FRACTION = 0.95


# -- the batch -----------------------------------------------------------------------------
def batch_task(spec: dict[str, Any]) -> dict[str, Any]:
    """Worker entry point of the alpha-table batch (``run_batch(task=batch_task)``; the
    counterpart of :func:`bullet_cbf.batch.trial.run_task`)."""
    import gc

    from bullet_cbf.batch.backends import worker_perf
    from bullet_cbf.scenario import from_text

    t0 = time.perf_counter()
    base = from_text(spec["scenario_text"], spec["scenario_source"])
    row, extra = trial_row(base, spec["trial_seed"], spec["duration"], spec["index"])
    # run_trial detaches the recorder (whose hook and controller proxy made sim ↔ recorder
    # a cycle: 15 MB per 6 s trial, 1.5 GB per worker after 70 trials), and a trial's
    # objects are never frozen (freeze_heap_once); as a safety net, collect between trials.
    gc.collect()
    return {"row": row, "perf": worker_perf(spec["index"], t0) | extra}


# -- the table -------------------------------------------------------------------------------
def _stats(values: list[float]) -> dict[str, float | None]:
    """Mean and sample std (ddof = 1) of all values and of the best (smallest) 95 %.

    A statistic that is undefined (the std of one value) is None, shown as "–".
    """
    v = np.sort(np.asarray(values, dtype=float))
    if v.size == 0:
        return dict.fromkeys(STATS)
    best = v[: max(1, math.floor(BEST_FRACTION * v.size + 1e-9))]

    def sd(x: NDArray) -> float | None:
        return float(x.std(ddof=1)) if x.size > 1 else None

    return {
        "mse_all_mean": float(v.mean()),
        "mse_all_std": sd(v),
        "mse_best_mean": float(best.mean()),
        "mse_best_std": sd(best),
    }


def table_rows(rows: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Report rows (the four methods, then the two references) and counts.

    The statistics of every row are over the *common* trials: status ok and an
    estimate from each of the four methods.  A reference row uses the common trials
    in which it has an estimate ("no estimate" says how many it lacks).
    """
    ok = [r for r in rows if r.get("status") == "ok"]
    keys = list(METHOD_KEYS.values())
    common = [r for r in ok if all(r.get(f"se.{k}") is not None for k in keys)]
    out = []
    for name, key in [*METHOD_KEYS.items(), *((v, k) for k, v in REFERENCE_KEYS.items())]:
        se = [r[f"se.{key}"] for r in common if r.get(f"se.{key}") is not None]
        row: dict[str, Any] = {
            "method": name,
            "trials": len(se),
            "no_estimate": sum(r.get(f"se.{key}") is None for r in ok),
            "median_se": float(np.median(se)) if se else None,
        }
        row |= _stats(se)
        paper = PAPER.get(name)
        for i, stat in enumerate(STATS):
            row[f"paper_{stat}"] = None if paper is None else paper[i]
            mine = row[stat]
            row[f"rel_{stat}"] = (
                None if paper is None or mine is None else 100.0 * (mine - paper[i]) / paper[i]
            )
        out.append(row)
    counts = {
        "rows": len(rows),
        "failed": len(rows) - len(ok),
        "common": len(common),
        "no_causal_interval": sum(bool(r.get("no_causal_interval")) for r in ok),
        "no_truth_active": sum(r.get("truth_active_samples", 0) == 0 for r in ok),
        "controller_received_alpha": sum(r.get("controller_ticks_with_alpha", 0) > 0 for r in ok),
        "no_estimate": {
            name: sum(r.get(f"se.{key}") is None for r in ok)
            for name, key in [*METHOD_KEYS.items(), *((v, k) for k, v in REFERENCE_KEYS.items())]
        },
    }
    return out, counts


def _columns() -> list[Any]:
    from bullet_cbf.experiments.report import Column

    heads = {
        "mse_all_mean": "average MSE (all) [1/s²]",
        "mse_all_std": "std MSE (all) [1/s²]",
        "mse_best_mean": "average MSE (best 95 %) [1/s²]",
        "mse_best_std": "std MSE (best 95 %) [1/s²]",
    }
    cols = [Column("method", "method")]
    for stat, head in heads.items():
        cols.append(Column(stat, head, 4, paper=f"paper_{stat}"))
        cols.append(Column(f"rel_{stat}", "rel. err. [%]", 0))
    cols += [Column("trials", "trials"), Column("no_estimate", "no estimate")]
    return cols


def _notes(counts: dict[str, Any], layout: TableLayout, duration: float | None) -> list[str]:
    (a1, b1), (a2, b2) = layout.alpha_range[:2]
    return [
        f"{counts['rows']} trials ({counts['failed']} failed); the statistics are over the "
        f"{counts['common']} trials in which all four methods gave an estimate. "
        f"'no estimate' counts, per method, the trials in which it had no usable data "
        f"(it reports None, never a made-up α): {counts['no_causal_interval']} trials "
        f"had no causal sample, {counts['no_truth_active']} no ground-truth active one.",
        f"MSE: mean over α's two components of (α̂ − α)² [1/s²], one value per trial; "
        f"'best 95 %': the floor(0.95 n) smallest; std: sample std (ddof = 1). Target "
        f"{layout.target}, α ~ U([{a1}, {b1}] × [{a2}, {b2}]) 1/s per trial, h = "
        f"(d² − R²)/R²; the paper's h is in m², so its absolute numbers are not comparable "
        f"with ours, only the ordering of the methods. rel. err. = (ours − paper)/paper.",
        "Roundabout with the paper's motion noise N(0, 1) m/s; "
        + (
            f"{layout.target} cruises at {layout.target_nominal} m/s behind a stop-and-go "
            f"pace car ({layout.pace_slow[0]}–{layout.pace_slow[1]} m/s for "
            f"{layout.pace_slow_time[0]}–{layout.pace_slow_time[1]} s, then "
            f"{layout.pace_fast} m/s, ramped at {layout.pace_ramp} m/s²)"
            if layout.pace is not None
            else "the shipped layout"
        )
        + f"; duration {'the scenario’s' if duration is None else f'{duration} s'}.",
        "Data: the ego's estimates only — RTS-smoothed tracks, forward-difference ḣ, the "
        "CMS mask of the ego's online monitor. Ours w/CMS = Algorithm 2 per pair on causal "
        "samples (pooled D); NBF w/CMS on causal samples; Parametric-CBF and NBF w/o CMS "
        "on every sample.",
        "References (no paper value): the ego's online ᾱ at the end of the run (filtered "
        "estimates), and Algorithm 2 on the ground-truth active mask (the target's own QP "
        "says which rows bind): the error that is left when the selection is perfect.",
        f"The ego's controller had ᾱ (Observation.learned, samples > 0) during "
        f"{counts['controller_received_alpha']} of {counts['rows'] - counts['failed']} trials.",
    ]


ALPHA_FORMS = ("hocbf", "paper")
"""Barrier forms of the drivers, one table each (every car of a trial in the same form)."""
ALPHA_TABLE_LAYOUT = {"alpha_table.md": FILE, FIGURES: PLOT_LAYOUT} | {
    form: {f"alpha_table.{e}": FILE for e in ("md", "csv", "json")}
    | {"trials": FOLDER, FIGURES: PLOT_LAYOUT}
    for form in BARRIERS
}
"""What ``reproduce alpha-table`` writes into its folder: both tables, and per form (any of
them, not only the defaults) its
table, its trials' batch folder (guarded by :func:`run_batch` itself) and figures."""


def reproduce_alpha_table(
    out: Path,
    options: BatchOptions | None = None,
    figures: bool = True,
    forms: tuple[str, ...] = ALPHA_FORMS,
) -> dict[str, Path]:
    """One table per barrier form: trials in ``out/<form>/trials``, the table in
    ``out/<form>/alpha_table.*``, and both tables in ``out/alpha_table.md``;
    ``options.trials`` defaults to the paper's 200."""
    from bullet_cbf.sim.output import write_atomic

    out = Path(out)
    options = (options or BatchOptions()).with_trials(200)
    paths: dict[str, Path] = {}
    parts = []
    with report_folder(out, "alpha-table", ALPHA_TABLE_LAYOUT, "hocbf/alpha_table.json"):
        for form in forms:
            mine = _reproduce_form(out / form, form, options, figures)
            parts.append(mine["md"].read_text())
            paths |= {f"{form}_{k}": v for k, v in mine.items()}
        write_atomic(out / "alpha_table.md", "\n".join(parts))
    return {"md": out / "alpha_table.md"} | paths


def _reproduce_form(out: Path, form: str, options: BatchOptions, figures: bool) -> dict[str, Path]:
    """Run (or resume) one form's trials into ``out/trials`` and write ``out/alpha_table.*``."""
    from bullet_cbf import scenario
    from bullet_cbf.batch import BatchError, git_commit, run_batch
    from bullet_cbf.experiments.report import write_table
    from bullet_cbf.sim.output import versions

    try:
        base = scenario.with_barrier(table_scenario(), form)
    except scenario.ScenarioError as exc:
        raise BatchError(str(exc)) from None
    trials, seed, duration = options.trials, options.seed, options.duration
    res = run_batch(base, trials, out / "trials", task=batch_task, **options.run_kwargs())
    rows = [r for r in res.rows if r["index"] < trials]
    report, counts = table_rows(rows)
    meta = {
        "experiment": "alpha-table",
        "barrier": form,
        "trials": trials,
        "seed": seed,
        "duration": duration,
        "layout": asdict(LAYOUT),
        "counts": counts,
        "median_se": {r["method"]: r["median_se"] for r in report},
        "scenario_sha256": base.sha256,
        "versions": versions(),
        "git": git_commit(),
    }
    drivers = {"hocbf": "acceleration-level", "paper": "the paper's speed-level"}.get(form, form)
    title = (
        f"α estimation accuracy (paper Table I), {drivers} drivers (barrier {form}): "
        f"{trials} roundabout trials, seed {seed}"
    )
    paths = write_table(
        out, "alpha_table", title, _columns(), report, _notes(counts, LAYOUT, duration), meta
    )
    if figures:
        pick = representative_trial(rows)
        if pick is not None:
            figure_paths = trial_figures(out, pick, out / "figures")
            paths |= {f"figure_{k}": p for k, p in enumerate(figure_paths)}
    return paths


def representative_trial(rows: list[dict[str, Any]]) -> int | None:
    """The trial whose Ours w/CMS squared error is the median one (None if none has one)."""
    ok = [r for r in rows if r.get("status") == "ok" and r.get("se.ours_cms") is not None]
    if not ok:
        return None
    ok.sort(key=lambda r: (r["se.ours_cms"], r["index"]))
    return int(ok[(len(ok) - 1) // 2]["index"])


def rerun_figures(folder: Path, out: Path, trial: int | None = None) -> list[Path]:
    """Fig. 2a/2b (:func:`trial_figures`, which re-runs the trial) of trial ``trial``
    (default: :func:`representative_trial`) of an alpha-table folder into ``out``: one
    barrier form's folder (``trials/``), or a reproduce folder, each form's into
    ``out/<form>``.  Raises :class:`~bullet_cbf.batch.BatchError` naming the folder."""
    from bullet_cbf.batch import RESULTS, BatchError, read_rows

    folder, out = Path(folder), Path(out)
    found = form_folders(folder)
    if not found:
        raise BatchError(
            f"--fig2: {folder} is not an alpha-table folder (no alpha_table.json and "
            f"trials/{RESULTS})"
        )
    forms = [(folder, out)] if found == [folder] else [(f, out / f.name) for f in found]
    written: list[Path] = []
    for form, dest in forms:
        index = representative_trial(read_rows(form / "trials")) if trial is None else trial
        if index is None:
            raise BatchError(f"--fig2: {form} has no trial with an Ours w/CMS estimate")
        written += trial_figures(form, index, dest)
    return written


def timing_share(folder: Path) -> dict[str, float] | None:
    """Share of the tick spent in learning, from ``folder/perf.json`` (this run's trials)."""
    path = Path(folder) / "perf.json"
    if not path.exists():
        return None
    perf = [p for p in json.loads(path.read_text())["trials"] if p.get("tick_s")]
    if not perf:
        return None
    share = [p["learning_s"] / p["tick_s"] for p in perf]
    ticks = sum(p["ticks"] for p in perf)
    return {
        "trials": len(perf),
        "learning_share_mean": float(np.mean(share)),
        "learning_ms_per_tick": 1e3 * sum(p["learning_s"] for p in perf) / ticks,
        "tick_ms": 1e3 * sum(p["tick_s"] for p in perf) / ticks,
    }
