"""Paper reproductions over the batch machinery, and a report writer with the paper beside us.

Two parts any reproduction reuses:

* :func:`run_grid` — one batch (:func:`bullet_cbf.batch.run_batch`) per scenario and
  method into ``OUT/<scenario>/<method>/``, all on the same batch seed, so trial
  ``i`` of every method starts from the same positions with the same noise
  (paired trials); one backend (process pool or Ray connection) serves them all;
  reruns resume each batch.
* :func:`write_table` — a table of our numbers with the paper's beside them, as
  Markdown, CSV and JSON (:class:`Column`, :class:`Stat`).

The efficiency experiment (paper Sec. IV-B): ramp merge and roundabout, ego =
``impact_aware`` vs ego = ``cbf_qp``, the others ``cbf_qp`` at 20 m/s nominal (as
the shipped scenarios set them).  Reported per scenario and method: task
completion time mean ± sample std over the trials that completed (and how many did
not), the improvement in %, speed deviation from nominal (ego and others), the
minimum inter-car distance, collisions, emergency brakes, deadlocks.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bullet_cbf.backends import make_backend
from bullet_cbf.batch import BatchError, read_rows, run_batch
from bullet_cbf.output import write_atomic

EFFICIENCY_SCENARIOS = ("ramp_merge", "roundabout", "roundabout_entry")
EFFICIENCY_METHODS: dict[str, dict[str, str]] = {
    "impact_aware": {"ego": "impact_aware"},
    "cbf_qp": {"ego": "cbf_qp"},
}
"""Method name → controller overrides (the others keep the scenario's ``cbf_qp``)."""

PAPER_EFFICIENCY: dict[str, dict[str, Any]] = {
    "ramp_merge": {"impact_aware": (3.42, 1.34), "cbf_qp": (4.24, 1.54), "improvement": 19.34},
    "roundabout": {"impact_aware": (9.77, 3.60), "cbf_qp": (10.26, 3.83), "improvement": 4.87},
}
"""The paper's task completion times, mean ± std [s], 100 trials, and its improvement [%].

``roundabout_entry`` has none: it is our variant of the roundabout with an entry conflict.
"""


# -- the generic report writer --------------------------------------------------------------
@dataclass(frozen=True)
class Stat:
    """A mean ± std over ``n`` values (shown as ``mean ± std``)."""

    mean: float | None
    std: float | None
    n: int = 0

    @classmethod
    def of(cls, values: list[float]) -> Stat:
        """Mean and sample standard deviation (ddof = 1) of the finite values."""
        v = np.asarray([x for x in values if x is not None and math.isfinite(x)], float)
        if v.size == 0:
            return cls(None, None, 0)
        return cls(float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size))


@dataclass(frozen=True)
class Column:
    """One column of a report: ``row[key]``, and ``row[paper]`` beside it when given."""

    key: str
    header: str
    """With the unit, e.g. ``completion time [s]``."""
    digits: int = 2
    paper: str | None = None
    """Row key of the paper's value for this column (shown in the next column)."""


def _fmt(value: Any, digits: int) -> str:
    if value is None:
        return "–"
    if isinstance(value, Stat):
        if value.mean is None:
            return "–"
        return f"{value.mean:.{digits}f} ± {value.std:.{digits}f}"
    if isinstance(value, tuple) and len(value) == 2:
        return f"{value[0]:.{digits}f} ± {value[1]:.{digits}f}"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _plain(value: Any, digits: int = 6) -> Any:
    """A JSON-able value: Stat/tuple → {mean, std[, n]}, floats rounded."""
    if isinstance(value, Stat):
        return {"mean": _plain(value.mean), "std": _plain(value.std), "n": value.n}
    if isinstance(value, tuple) and len(value) == 2:
        return {"mean": value[0], "std": value[1]}
    if isinstance(value, float):
        return round(value, digits) if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _plain(v, digits) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v, digits) for v in value]
    return value


def write_table(
    out: Path,
    stem: str,
    title: str,
    columns: list[Column],
    rows: list[dict[str, Any]],
    notes: list[str] = (),
    meta: dict[str, Any] | None = None,
) -> dict[str, Path]:
    """Write ``stem.md``, ``stem.csv`` and ``stem.json`` into ``out``; return their paths.

    Markdown shows each column with its paper column beside it ("paper"); the CSV has
    one column per value (a :class:`Stat` becomes ``key_mean``, ``key_std``, ``key_n``);
    the JSON holds the rows, the column headers, the notes and ``meta``.
    """
    out.mkdir(parents=True, exist_ok=True)
    heads, cells = [], []
    for c in columns:
        heads.append(c.header)
        if c.paper:
            heads.append(f"{c.header.split(' [')[0]} (paper)")
    for r in rows:
        line = []
        for c in columns:
            line.append(_fmt(r.get(c.key), c.digits))
            if c.paper:
                line.append(_fmt(r.get(c.paper), c.digits))
        cells.append(line)
    md = [f"# {title}", "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    md += ["| " + " | ".join(line) + " |" for line in cells]
    if notes:
        md += ["", *[f"- {n}" for n in notes]]
    paths = {"md": out / f"{stem}.md", "csv": out / f"{stem}.csv", "json": out / f"{stem}.json"}
    write_atomic(paths["md"], "\n".join(md) + "\n")

    keys = [k for c in columns for k in (c.key, c.paper) if k]
    flat_rows = []
    for r in rows:
        flat: dict[str, Any] = {}
        for k in keys:
            v = r.get(k)
            if isinstance(v, Stat | tuple):
                p = _plain(v)
                for part, x in p.items():
                    flat[f"{k}_{part}"] = x
            else:
                flat[k] = _plain(v)
        flat_rows.append(flat)
    fields = list(dict.fromkeys(k for f in flat_rows for k in f))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fields, lineterminator="\n")
    w.writeheader()
    for f in flat_rows:
        w.writerow({k: "" if f.get(k) is None else f.get(k) for k in fields})
    write_atomic(paths["csv"], buf.getvalue())
    doc = {
        "title": title,
        "columns": [{"key": c.key, "header": c.header, "paper": c.paper} for c in columns],
        "rows": [_plain(r) for r in rows],
        "notes": list(notes),
        "meta": _plain(meta or {}),
    }
    write_atomic(paths["json"], json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return paths


# -- running a grid of paired batches -------------------------------------------------------
def run_grid(
    out: Path,
    scenarios: tuple[str, ...],
    methods: dict[str, dict[str, str]],
    trials: int,
    seed: int = 0,
    workers: int | None = None,
    backend: str = "local",
    ray_address: str | None = None,
    duration: float | None = None,
    retry_failed: bool = False,
    progress: bool = True,
) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """One batch per (scenario, method) in ``out/<scenario>/<method>``; rows by index.

    Each scenario file is read once, so every method of a scenario runs the same text.
    The code cannot be pinned that way: :func:`grid_provenance` tells afterwards
    whether all batches ran the same sources.
    """
    from bullet_cbf import scenario as scenario_mod

    if not isinstance(trials, int) or trials < 1:
        raise BatchError(f"--trials: must be a whole number >= 1 (got {trials})")
    try:
        loaded = {sc: scenario_mod.load(sc) for sc in scenarios}
    except scenario_mod.ScenarioError as exc:
        raise BatchError(str(exc)) from None
    shared = make_backend(backend, workers, ray_address)
    rows = {}
    try:
        for sc in scenarios:
            for name, controllers in methods.items():
                res = run_batch(
                    loaded[sc],
                    trials,
                    out / sc / name,
                    seed=seed,
                    controllers=controllers,
                    duration=duration,
                    backend=shared,
                    retry_failed=retry_failed,
                    progress=progress,
                )
                rows[sc, name] = [r for r in res.rows if r["index"] < trials]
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
        shas = {p["scenario_sha256"] for k, p in prov.items() if k.startswith(f"{sc}/")}
        if len(shas) > 1:
            warnings.append(f"WARNING: the {sc} batches ran different scenario files: not paired")
    if len({c for p in prov.values() for c in p["code_sha256"]}) > 1:
        warnings.append(
            "WARNING: the batches ran different source code (edited during the run); "
            "rerun into a new folder for a clean comparison"
        )
    return prov, warnings


# -- the efficiency experiment --------------------------------------------------------------
def _mean(rows: list[dict[str, Any]], key: str) -> float | None:
    v = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(v)) if v else None


def efficiency_rows(
    grid: dict[tuple[str, str], list[dict[str, Any]]], base: str = "cbf_qp"
) -> list[dict[str, Any]]:
    """One report row per (scenario, method), with the paper's numbers and paired stats."""
    from scipy.stats import wilcoxon

    out = []
    for (sc, method), rows in grid.items():
        ok = [r for r in rows if r["status"] == "ok"]
        done = [r for r in ok if r["task_time"] is not None]
        time = Stat.of([r["task_time"] for r in done])
        paper = PAPER_EFFICIENCY.get(sc, {})
        row: dict[str, Any] = {
            "scenario": sc,
            "method": method,
            "trials": len(rows),
            "failed": len(rows) - len(ok),
            "not_completed": len(ok) - len(done),
            "task_time": time,
            "task_time_paper": paper.get(method),
            "cmd_deviation_ego": _mean(ok, "cmd_deviation_ego"),
            "cmd_deviation_others": _mean(ok, "cmd_deviation_others"),
            "speed_deviation_integral_ego": _mean(ok, "speed_deviation_integral_ego"),
            "speed_deviation_integral_others": _mean(ok, "speed_deviation_integral_others"),
            "min_distance": min((r["min_distance"] for r in ok), default=None),
            "min_distance_mean": _mean(ok, "min_distance"),
            "collisions": sum(r["collisions"] for r in ok),
            "trials_with_collision": sum(r["collisions"] > 0 for r in ok),
            "collisions_trials": f"{sum(r['collisions'] for r in ok)} "
            f"({sum(r['collisions'] > 0 for r in ok)})",
            "emergency_brakes": sum(r["emergency_brakes"] for r in ok),
            "infeasible_steps": sum(r["infeasible_steps"] for r in ok),
            "deadlocks": sum(bool(r["deadlock"]) for r in ok),
        }
        ref = grid.get((sc, base))
        if method != base and ref is not None:
            ref_time = Stat.of([r["task_time"] for r in ref if r.get("task_time") is not None])
            if time.mean is not None and ref_time.mean:
                row["improvement"] = 100.0 * (ref_time.mean - time.mean) / ref_time.mean
            row["improvement_paper"] = paper.get("improvement")
            mine = {r["index"]: r.get("task_time") for r in ok}
            pairs = [
                (r["task_time"], mine[r["index"]])
                for r in ref
                if r.get("task_time") is not None and mine.get(r["index"]) is not None
            ]
            if pairs:
                a = np.array(pairs)  # columns: base, this method
                diff = a[:, 0] - a[:, 1]
                row["paired_n"] = len(pairs)
                row["paired_gain"] = Stat.of(list(diff))
                row["paired_improvement"] = float(100 * np.mean(diff / a[:, 0]))
                row["faster_in"] = int(np.sum(diff > 1e-9))
                row["slower_in"] = int(np.sum(diff < -1e-9))
                row["faster_slower"] = f"{row['faster_in']}/{row['slower_in']}"
                nonzero = diff[np.abs(diff) > 1e-9]
                row["wilcoxon_p"] = float(wilcoxon(nonzero).pvalue) if nonzero.size >= 6 else None
        out.append(row)
    return out


EFFICIENCY_COLUMNS = [
    Column("scenario", "scenario"),
    Column("method", "ego method"),
    Column("trials", "trials"),
    Column("not_completed", "not completed"),
    Column("task_time", "completion time [s]", 2, paper="task_time_paper"),
    Column("improvement", "improvement [%]", 2, paper="improvement_paper"),
    Column("paired_gain", "paired gain [s]", 2),
    Column("faster_slower", "faster/slower in"),
    Column("wilcoxon_p", "Wilcoxon p", 3),
    Column("cmd_deviation_ego", "ego |u−ū| [m/s]", 2),
    Column("cmd_deviation_others", "others |u−ū| [m/s]", 2),
    Column("speed_deviation_integral_others", "others ∫|s−s̄|dt [m]", 1),
    Column("min_distance", "min distance [m]", 2),
    Column("collisions_trials", "collisions (trials)"),
    Column("emergency_brakes", "emergency brakes"),
    Column("deadlocks", "deadlocks"),
    Column("failed", "failed"),
]

EFFICIENCY_NOTES = [
    "completion time: the task completion time (ramp: both cars 20 m past the merge "
    "point; roundabout, roundabout_entry: the ego 20 m past its merge point), mean ± "
    "sample std over the trials that completed within the scenario's duration; "
    "'not completed' counts the rest.",
    "improvement: (T_cbf_qp − T_method) / T_cbf_qp × 100 on the means; 'paired gain' is "
    "T_cbf_qp − T_impact_aware per seed (both completed), 'faster/slower in' counts the "
    "seeds where impact_aware finished first / last (the rest are ties); Wilcoxon p is "
    "the signed-rank test on the pairs.",
    "|u−ū|: mean |commanded − nominal speed| over the task window [0, task time]; "
    "∫|s−s̄|dt: integral of |actual − nominal speed| over the same window, mean over "
    "the other cars; others are averaged per trial, then over trials.",
    "min distance: smallest centre-to-centre distance between any two cars over all "
    "trials; collisions: new car-car contacts (in how many trials); emergency brakes: "
    "infeasible-QP onsets (all cars); deadlock: no unfinished car faster than 0.5 m/s for 3 s.",
    "paper: Lyu et al., Sec. IV-B, 100 trials each; its roundabout improvement (4.87 %) "
    "does not follow from its means ((10.26 − 9.77) / 10.26 = 4.78 %).",
]


def reproduce_efficiency(
    out: Path, trials: int = 100, seed: int = 0, **options: Any
) -> dict[str, Path]:
    """Run the efficiency experiment into ``out`` and write ``efficiency.{md,csv,json}``."""
    from bullet_cbf.batch import git_commit
    from bullet_cbf.output import versions

    grid = run_grid(out, EFFICIENCY_SCENARIOS, EFFICIENCY_METHODS, trials, seed, **options)
    rows = efficiency_rows(grid)
    provenance, warnings = grid_provenance(out, list(grid))
    meta = {
        "batches": provenance,
        "experiment": "efficiency",
        "trials": trials,
        "seed": seed,
        "duration": options.get("duration"),
        "methods": EFFICIENCY_METHODS,
        "versions": versions(),
        "git": git_commit(),
    }
    title = f"Task efficiency: impact-aware vs CBF-QP ego ({trials} paired trials, seed {seed})"
    notes = [*warnings, *EFFICIENCY_NOTES]
    return write_table(out, "efficiency", title, EFFICIENCY_COLUMNS, rows, notes, meta)


def load_grid(out: Path) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """The rows of every ``out/<scenario>/<method>/results.jsonl`` (for plots)."""
    grid = {}
    for path in sorted(Path(out).glob("*/*/results.jsonl")):
        grid[path.parent.parent.name, path.parent.name] = read_rows(path.parent)
    return grid


EXPERIMENTS = {"efficiency": reproduce_efficiency}
"""``bullet-cbf reproduce NAME`` → the function that runs it and writes its report."""


def _reproduce_alpha_table(out: Path, **options: Any) -> dict[str, Path]:
    """Paper Table I (α-estimation accuracy): see :mod:`bullet_cbf.alpha_table`."""
    from bullet_cbf.alpha_table import reproduce_alpha_table

    return reproduce_alpha_table(out, **options)


EXPERIMENTS["alpha-table"] = _reproduce_alpha_table


def reproduce(name: str, out: Path, **options: Any) -> dict[str, Path]:
    """Run the named paper experiment (see :data:`EXPERIMENTS`)."""
    if name not in EXPERIMENTS:
        raise BatchError(f"reproduce: unknown experiment '{name}' ({', '.join(EXPERIMENTS)})")
    return EXPERIMENTS[name](Path(out), **options)
