"""``bullet-cbf reproduce causality``: how well the ego's online CMS monitor finds the
moments its target is constrained, over seeded trials of a scenario (the evaluation:
:mod:`bullet_cbf.experiments.causality_eval`), written as ``causality.{md,csv,json}``."""

from __future__ import annotations

from pathlib import Path

from bullet_cbf import scenario as scenario_mod
from bullet_cbf.batch.options import BatchOptions
from bullet_cbf.batch.store import BatchError
from bullet_cbf.experiments import causality_eval
from bullet_cbf.experiments.report import Column, report_folder, write_table
from bullet_cbf.sim.output import FILE, jsonable


def reproduce_causality(
    out: Path, options: BatchOptions | None = None, scenario: str = "roundabout"
) -> dict[str, Path]:
    """Evaluate ``options.trials`` (default 20) trials of ``scenario`` (trial ``i`` with
    the batch rule's seed ``trial_seed(options.seed, i)``) and write
    ``causality.{md,csv,json}`` into ``out``: the AUC per pair type, and the whole
    :func:`~bullet_cbf.experiments.causality_eval.evaluate` report in the JSON's ``meta``;
    ``out`` is new, empty or an earlier causality report's folder, and held locked."""
    options = (options or BatchOptions()).with_trials(20)
    if options.retry_failed:
        raise BatchError("--retry-failed: reproduce causality stores no trial rows to retry")
    try:
        sc = scenario_mod.load(scenario)
        scenario_mod.check_duration(sc, options.duration)
        if sc.spec.learning.target is None:
            raise scenario_mod.ScenarioError(f"{sc.source}: the scenario has no [learning] target")
    except scenario_mod.ScenarioError as exc:
        raise BatchError(str(exc)) from None
    with report_folder(Path(out), "causality", CAUSALITY_LAYOUT, "causality.json"):
        return _evaluate(Path(out), sc, options)


CAUSALITY_LAYOUT = {f"causality.{ext}": FILE for ext in ("md", "csv", "json")}
"""What ``reproduce causality`` writes into its folder (its trials keep no rows)."""


def _evaluate(out: Path, sc: scenario_mod.Scenario, options: BatchOptions) -> dict[str, Path]:
    """The trials, their evaluation and the report (in the guarded folder ``out``)."""
    from bullet_cbf.batch.trial import trial_seed

    seeds = [trial_seed(options.seed, i) for i in range(options.trials)]
    trials = causality_eval.run_trials(
        sc, seeds, options.workers, options.backend, options.ray_address, options.duration
    )
    rep = causality_eval.evaluate(sc, seeds, trials=trials)
    rows = [
        {
            "type": ty,
            "auc": rep["auc"] if ty == "all" else rep["auc_by_type"][ty],
            "positives": rep["positives"][ty],
            "negatives": rep["negatives"][ty],
            "causal_fraction": rep["causal_fraction"]
            if ty == "all"
            else rep["causal_fraction_by_type"][ty],
        }
        for ty in ("all", *causality_eval.PAIR_TYPES)
    ]
    columns = [
        Column("type", "pair type"),
        Column("auc", "ROC AUC", 3),
        Column("positives", "truth-active pair-ticks"),
        Column("negatives", "inactive pair-ticks"),
        Column("causal_fraction", "flagged causal", 3),
    ]
    notes = [
        f"Target {rep['target']}, lag {rep['lag']} ticks, threshold ε_R {rep['threshold']}; "
        f"{rep['trials_active']} of {rep['n_trials']} trials had a truth-active tick; "
        f"precision {_fmt(rep['precision'])}, recall {_fmt(rep['recall'])} of the causal "
        f"flag; {rep['collisions']} collisions.",
        "Score: the ego's CMS label score of a pair-tick; truth: the target's own QP row "
        "of that neighbour binds (the module doc of bullet_cbf.experiments.causality_eval).",
    ]
    title = (
        f"The ego's CMS labels against the target's active constraints: "
        f"{options.trials} {sc.spec.name} trials, seed {options.seed}"
    )
    meta = {"experiment": "causality", "seed": options.seed, "duration": options.duration}
    return write_table(out, "causality", title, columns, rows, notes, meta | jsonable(rep))


def _fmt(x: float | None) -> str:
    return "–" if x is None else f"{x:.3f}"
