"""How well does the ego's online CMS monitor find the moments its target is constrained?

The ground truth of a tick is what the target's own CBF-QP says: the neighbours whose
rows bind at its solution (``Simulation.online.records``' ``truth_active``).  The score
is the CMS label score of that tick (``index``: the index of the window ending
``lag`` ticks later, zero beyond the proximity gate; see :mod:`bullet_cbf.sim.online`).

* :func:`evaluate` runs seeded trials of a scenario (in parallel with
  ``workers > 1``) and returns ROC AUCs of the score against the truth — over all
  pair-ticks, per pair type and per neighbour — with the counts of positives, the
  fraction of ticks flagged causal (score > ε_R), the activity per neighbour and the
  trials' collisions, infeasible ticks and α errors.  It also rescores the same
  trials with the variants of the label that need no new simulation (other lags,
  with and without the gate; ``variants``), from each record's ``raw_index`` (the
  window ending at the tick itself) and ``h``.
* :func:`figure_cms` draws the paper's Fig. 1 (right): the index of every pair
  involving the target over time, one line per neighbour, the truly active
  intervals shaded in the neighbour's colour, the threshold ε_R dashed.
* ``bullet-cbf reproduce causality`` (:mod:`.causality_report`) evaluates seeded
  trials of a scenario and writes the report; ``bullet-cbf plot RUN`` draws Fig. 1
  (right) of a run folder with ``causality.csv``.

The trials run on the batch backends (:mod:`bullet_cbf.batch.backends`, a local process
pool or Ray) with :func:`trial_task` as the task; no trial row is stored (a trial's
records are per tick and neighbour), so nothing resumes.

Pair types (of the neighbour k at the tick, from the simulator's ground truth):

* ``ego`` — k is the observer itself (its position is exact to itself);
* ``merging`` — k is on an entry lane, before its route's merge point;
* ``ring`` — k circulates: a ring car, or an arm car past its merge point (on the
  ring, or leaving it by an exit right ahead of the target) — the target's leader or
  follower.

A type (or neighbour) with no positive or no negative tick has no AUC (None).
"""

from __future__ import annotations

import math
import time
from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bullet_cbf import scenario as scenario_mod
from bullet_cbf.causality import roc_auc
from bullet_cbf.figures.causality import figure_cms, figure_snapshot

__all__ = [
    "PAIR_TYPES",
    "evaluate",
    "figure_cms",
    "figure_snapshot",
    "rescore",
    "run_trials",
    "trial_task",
]

PAIR_TYPES = ("ring", "merging", "ego")
"""Pair types, in report order (see the module doc)."""

VARIANT_LAGS = (0, 5, 10, 15, 20, 25)
"""Alignments [ticks] rescored in ``variants``."""


# -- trials ---------------------------------------------------------------------------------


def _load(sc: scenario_mod.Scenario | str | Path) -> scenario_mod.Scenario:
    return sc if isinstance(sc, scenario_mod.Scenario) else scenario_mod.load(sc)


def _types_now(sim: Any, target: str) -> dict[str, str]:
    """Pair type of every neighbour of ``target`` in the current state (module doc)."""
    out = {}
    for k, a in sim.agents.items():
        if k == target:
            continue
        if k == sim.observer:
            out[k] = "ego"
        elif a.route.merge_s is not None and a.s < a.route.merge_s:
            out[k] = "merging"
        else:
            out[k] = "ring"
    return out


def run_trial(
    sc: scenario_mod.Scenario, seed: int, duration: float | None = None
) -> dict[str, Any]:
    """One seeded trial: the monitor's records with pair types, and the trial's metrics
    (``duration``: simulated time [s], default the scenario's)."""
    from bullet_cbf.sim import Simulation

    with Simulation(sc, seed=seed, duration=duration) as sim:
        if sim.online is None:
            raise ValueError(f"{sc.source}: the scenario has no [learning] target")
        target = sim.online.target
        # types[i]: state at the decision of tick i (= after the step of tick i − 1)
        types = [_types_now(sim, target)]
        sim.hooks.append(lambda s, tick: types.append(_types_now(s, target)))
        sim.run()
        dt = sim.dt
        records = []
        for r in sim.online.records:
            i = round(r["t"] / dt)
            row = dict(r)
            row["type"] = types[min(i, len(types) - 1)][r["neighbour"]]
            records.append(row)
        summary = sim.summary()
    learning = summary["learning"] or {}
    return {
        "seed": int(seed),
        "target": target,
        "threshold": float(sim.online.spec.threshold),
        "lag": int(sim.online.lag),
        "h_max": float(sim.online.h_max),
        "records": records,
        "collisions": summary["collisions"],
        "infeasible_steps": summary["infeasible_steps"],
        "emergency_brakes": summary["emergency_brakes"],
        "completion_time": summary["completion_time"],
        "alpha_estimate": learning.get("alpha_estimate"),
        "alpha_true": learning.get("alpha_true"),
        "alpha_mse": learning.get("alpha_mse"),
    }


def trial_task(spec: dict[str, Any]) -> dict[str, Any]:
    """The batch backends' task (:data:`bullet_cbf.batch.backends.Task`): :func:`run_trial`
    of a spec ``{"index", "scenario", "trial_seed", "duration"}``; the trial is the row's."""
    from bullet_cbf.batch.backends import worker_perf

    t0 = time.perf_counter()
    trial = run_trial(spec["scenario"], spec["trial_seed"], spec["duration"])
    row = {"index": spec["index"], "status": "ok", "trial": trial}
    return {"row": row, "perf": worker_perf(spec["index"], t0)}


def run_trials(
    sc: scenario_mod.Scenario | str | Path,
    seeds: Iterable[int],
    workers: int | None = 1,
    backend: str = "local",
    ray_address: str | None = None,
    duration: float | None = None,
) -> list[dict[str, Any]]:
    """:func:`run_trial` for every seed, in seed order: in this process with one local
    worker, else on a batch backend (``workers`` None: all CPUs or the cluster's)."""
    from bullet_cbf.batch.backends import make_backend

    sc = _load(sc)
    seeds = [int(s) for s in seeds]
    if backend == "local" and (workers == 1 or len(seeds) <= 1):
        return [run_trial(sc, s, duration) for s in seeds]
    specs = [
        {"index": i, "scenario": sc, "trial_seed": s, "duration": duration}
        for i, s in enumerate(seeds)
    ]
    pool = make_backend(backend, None if workers is None else min(workers, len(seeds)), ray_address)
    try:
        rows = {r["row"]["index"]: r["row"] for r in pool.map_unordered(specs, trial_task)}
    finally:
        pool.close()
    failed = [r for r in rows.values() if r["status"] != "ok"]
    if failed:  # a worker died (an exception in a trial propagates as it is)
        raise RuntimeError(f"trial {failed[0]['index']}: {failed[0]['error']}")
    return [rows[i]["trial"] for i in range(len(seeds))]


# -- scoring --------------------------------------------------------------------------------


def _auc(scores: Sequence[float] | np.ndarray, labels: Sequence[int] | np.ndarray) -> float | None:
    y = np.asarray(labels, dtype=bool)
    if y.size == 0 or y.all() or not y.any():
        return None
    return float(roc_auc(np.asarray(scores, dtype=float), y))


def _series(trial: dict[str, Any]) -> dict[str, dict[str, np.ndarray]]:
    """Per neighbour, tick-ordered arrays of one trial's records."""
    per: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for r in trial["records"]:
        d = per[r["neighbour"]]
        d["t"].append(r["t"])
        d["raw"].append(r.get("raw_index", r["index"]))
        d["h"].append(math.inf if r["h"] is None else r["h"])
        d["truth"].append(r["truth_active"])
        d["type"].append(r["type"])
    return {k: {f: np.asarray(v) for f, v in d.items()} for k, d in per.items()}


def rescore(trial: dict[str, Any], lag: int, h_max: float) -> dict[str, np.ndarray]:
    """Label scores of a trial's ticks for another alignment / gate, per neighbour.

    score(t) = raw index of the window ending at t + lag (the last one at the end of
    the run), times [h(t) ≤ h_max].  With the trial's own lag and h_max this
    reproduces the records' ``index``.
    """
    out = {}
    for k, d in _series(trial).items():
        raw = d["raw"]
        n = raw.size
        shifted = raw[np.minimum(np.arange(n) + lag, n - 1)] if n else raw
        out[k] = np.where(d["h"] <= h_max, shifted, 0.0)
    return out


def evaluate(
    scenario: scenario_mod.Scenario | str | Path,
    seeds: Iterable[int],
    workers: int = 1,
    trials: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """ROC AUC of the ego's CMS labels against the target's active constraints.

    ``scenario``: a Scenario, a path or a shipped name (with a ``[learning]`` target);
    ``seeds``: the trials; ``workers`` > 1 runs them in processes.  ``trials`` (from
    :func:`run_trials`) skips the simulation.  Returns a JSON-able dict:

    ``auc`` (all pair-ticks), ``auc_by_type`` / ``auc_by_neighbour`` (None where a
    class is missing), ``positives`` / ``negatives`` (counts per type), ``causal_fraction``
    (ticks with score > ε_R, overall and per type), ``precision`` / ``recall`` of the
    causal flag, ``trials_active`` (trials with any truth-active tick),
    ``active_ticks`` / ``active_trials`` per neighbour, ``collisions``,
    ``infeasible_ticks`` per vehicle, ``alpha_mse`` (of the online learner's ᾱ: median
    and mean over the trials with an estimate), ``variants``
    (AUC, overall and per type, of other alignments with and without the gate) and
    ``per_trial`` summaries (activity, causal ticks, collisions, infeasible ticks, ᾱ,
    its MSE and the task completion time of every trial).
    """
    seeds = [int(s) for s in seeds]
    if trials is None:
        trials = run_trials(scenario, seeds, workers)
    if not trials:
        raise ValueError("no trials to evaluate")
    score, truth, types, neigh = [], [], [], []
    causal = []
    per_trial = []
    active_ticks: Counter[str] = Counter()
    active_trials: Counter[str] = Counter()
    infeasible: Counter[str] = Counter()
    collisions = 0
    for tr in trials:
        act = Counter()
        for r in tr["records"]:
            score.append(r["index"])
            truth.append(r["truth_active"])
            types.append(r["type"])
            neigh.append(r["neighbour"])
            causal.append(r["causal"])
            if r["truth_active"]:
                act[r["neighbour"]] += 1
        active_ticks.update(act)
        active_trials.update(act.keys())
        infeasible.update(tr["infeasible_steps"])
        collisions += len(tr["collisions"])
        per_trial.append(
            {
                "seed": tr["seed"],
                "active_ticks": dict(act),
                "causal_ticks": int(sum(r["causal"] for r in tr["records"])),
                "collisions": len(tr["collisions"]),
                "infeasible_ticks": int(sum(tr["infeasible_steps"].values())),
                "alpha_estimate": tr["alpha_estimate"],
                "alpha_mse": tr["alpha_mse"],
                "task_time": tr["completion_time"].get("task"),
            }
        )
    score_a = np.asarray(score, dtype=float)
    truth_a = np.asarray(truth, dtype=bool)
    causal_a = np.asarray(causal, dtype=bool)
    types_a = np.asarray(types)
    neigh_a = np.asarray(neigh)
    out: dict[str, Any] = {
        "scenario": scenario.source
        if isinstance(scenario, scenario_mod.Scenario)
        else str(scenario),
        "target": trials[0]["target"],
        "seeds": [tr["seed"] for tr in trials],
        "threshold": trials[0]["threshold"],
        "lag": trials[0]["lag"],
        "gate_h_max": None if math.isinf(trials[0]["h_max"]) else trials[0]["h_max"],
        "pair_ticks": int(truth_a.size),
        "auc": _auc(score_a, truth_a),
        "auc_by_type": {},
        "positives": {},
        "negatives": {},
        "causal_fraction": float(causal_a.mean()) if causal_a.size else None,
        "causal_fraction_by_type": {},
    }
    for ty in PAIR_TYPES:
        m = types_a == ty
        out["auc_by_type"][ty] = _auc(score_a[m], truth_a[m])
        out["positives"][ty] = int(truth_a[m].sum())
        out["negatives"][ty] = int((~truth_a[m]).sum())
        out["causal_fraction_by_type"][ty] = float(causal_a[m].mean()) if m.any() else None
    out["positives"]["all"] = int(truth_a.sum())
    out["negatives"]["all"] = int((~truth_a).sum())
    out["auc_by_neighbour"] = {
        k: _auc(score_a[neigh_a == k], truth_a[neigh_a == k]) for k in sorted(set(neigh))
    }
    flagged = int(causal_a.sum())
    out["precision"] = float((causal_a & truth_a).sum() / flagged) if flagged else None
    out["recall"] = float((causal_a & truth_a).sum() / truth_a.sum()) if truth_a.any() else None
    out["trials_active"] = int(sum(1 for p in per_trial if p["active_ticks"]))
    out["n_trials"] = len(trials)
    out["active_ticks"] = dict(sorted(active_ticks.items()))
    out["active_trials"] = dict(sorted(active_trials.items()))
    out["collisions"] = collisions
    out["infeasible_ticks"] = {k: v for k, v in sorted(infeasible.items()) if v}
    mses = [p["alpha_mse"] for p in per_trial if p["alpha_mse"] is not None]
    mses = [m for m in mses if not math.isnan(m)]
    out["alpha_mse"] = {
        "trials_with_estimate": len(mses),
        "median": float(np.median(mses)) if mses else None,
        "mean": float(np.mean(mses)) if mses else None,
    }
    out["variants"] = _variants(trials, types_a, truth_a)
    out["per_trial"] = per_trial
    return out


def _variants(trials: list[dict[str, Any]], types_a: np.ndarray, truth_a: np.ndarray) -> dict:
    """AUC (overall and per type) of other lags, with and without the trials' gate."""
    h_gate = trials[0]["h_max"]
    gates = {"no gate": math.inf}
    if not math.isinf(h_gate):
        gates[f"h <= {h_gate:.2f}"] = h_gate
    out = {}
    for gname, h_max in gates.items():
        for lag in VARIANT_LAGS:
            scores = []
            for tr in trials:
                per = rescore(tr, lag, h_max)
                pos = defaultdict(int)
                for r in tr["records"]:
                    k = r["neighbour"]
                    scores.append(per[k][pos[k]])
                    pos[k] += 1
            s = np.asarray(scores)
            row = {"all": _auc(s, truth_a)}
            for ty in PAIR_TYPES:
                m = types_a == ty
                row[ty] = _auc(s[m], truth_a[m])
            out[f"lag {lag}, {gname}"] = row
    return out
