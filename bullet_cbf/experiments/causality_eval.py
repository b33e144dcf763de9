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
* ``python -m bullet_cbf.experiments.causality_eval RUN_DIR`` writes ``RUN_DIR/cms.png`` from the
  ``causality.csv`` of a ``bullet-cbf run`` folder; ``--evaluate N`` instead prints
  the :func:`evaluate` report of seeds 0..N−1 of a scenario as JSON.

Pair types (of the neighbour k at the tick, from the simulator's ground truth):

* ``ego`` — k is the observer itself (its position is exact to itself);
* ``merging`` — k is on an entry lane, before its route's merge point;
* ``ring`` — k circulates: a ring car, or an arm car past its merge point (on the
  ring, or leaving it by an exit right ahead of the target) — the target's leader or
  follower.

A type (or neighbour) with no positive or no negative tick has no AUC (None).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from bullet_cbf import scenario as scenario_mod
from bullet_cbf.causality import roc_auc
from bullet_cbf.figures.causality import figure_cms, figure_snapshot
from bullet_cbf.sim.output import jsonable

__all__ = [
    "PAIR_TYPES",
    "evaluate",
    "figure_cms",
    "figure_snapshot",
    "main",
    "rescore",
    "run_trials",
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


def run_trial(sc: scenario_mod.Scenario, seed: int) -> dict[str, Any]:
    """One seeded trial: the monitor's records with pair types, and the trial's metrics."""
    from bullet_cbf.sim import Simulation

    with Simulation(sc, seed=seed) as sim:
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


_WORKER_SCENARIO: scenario_mod.Scenario | None = None
"""The scenario of a worker process (sent once, by the pool's initializer)."""


def _init_worker(sc: scenario_mod.Scenario) -> None:
    global _WORKER_SCENARIO
    _WORKER_SCENARIO = sc


def _trial_job(seed: int) -> dict[str, Any]:
    assert _WORKER_SCENARIO is not None
    return run_trial(_WORKER_SCENARIO, seed)


def run_trials(
    sc: scenario_mod.Scenario | str | Path, seeds: Iterable[int], workers: int = 1
) -> list[dict[str, Any]]:
    """:func:`run_trial` for every seed, in seed order (processes when ``workers > 1``)."""
    sc = _load(sc)
    seeds = [int(s) for s in seeds]
    if workers <= 1 or len(seeds) <= 1:
        return [run_trial(sc, s) for s in seeds]
    n = min(workers, len(seeds))
    with ProcessPoolExecutor(max_workers=n, initializer=_init_worker, initargs=(sc,)) as ex:
        return list(ex.map(_trial_job, seeds))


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


# -- command line ---------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    """``python -m bullet_cbf.experiments.causality_eval RUN_DIR [--out PNG]`` writes
    RUN_DIR/cms.png; ``python -m bullet_cbf.experiments.causality_eval SCENARIO --evaluate N
    [--workers W]`` prints
    the evaluation of seeds 0..N−1 as JSON."""
    p = argparse.ArgumentParser(
        prog="python -m bullet_cbf.experiments.causality_eval", description=main.__doc__
    )
    p.add_argument("path", help="a bullet-cbf run folder (or, with --evaluate, a scenario)")
    p.add_argument("--out", help="output PNG (default RUN_DIR/cms.png)")
    p.add_argument("--threshold", type=float, help="ε_R to draw (default: from summary.json)")
    p.add_argument("--evaluate", type=int, metavar="N", help="evaluate seeds 0..N-1 of a scenario")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    args = p.parse_args(argv)
    try:
        if args.evaluate is not None:
            seeds = range(args.first_seed, args.first_seed + args.evaluate)
            rep = evaluate(args.path, seeds, workers=args.workers)
            rep.pop("per_trial")
            print(json.dumps(jsonable(rep), indent=1))
            return 0
        run = Path(args.path)
        out = Path(args.out) if args.out else run / "cms.png"
        figure_cms(run, out, threshold=args.threshold)
    except (
        FileNotFoundError,
        ValueError,
        scenario_mod.ScenarioError,
        tomllib.TOMLDecodeError,
    ) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
