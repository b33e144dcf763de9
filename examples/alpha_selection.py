"""Where the data of Ours w/CMS comes from, in one barrier form: a diagnosis of the α table.

For trials of the α-table layout (``bullet-cbf reproduce alpha-table``'s, the same seeds
give the same trials), Algorithm 2 is run on each of the target's pairs over the CMS
mask, as the table's "Ours w/CMS" does, and every estimate it accepts is labelled with
ground truth read from the simulation (never shown to the ego): was the target's
behaviour row against that neighbour active at that tick, and did the ``brake`` form's
certificate override the target's behaviour rows there?  Printed, as one JSON object:
the accepted estimates' squared error split by those labels, the trials in which the
target's behaviour row never bound, and Ours' mean squared error per trial with the CMS
mask as it is, without the override ticks, and the ground-truth mask.

    python examples/alpha_selection.py --barrier brake --seeds 1000 1040

Seeds are trial seeds (the ``trial_seed`` column of an α-table folder); 1000–1039 are
development seeds, which the α table's reported batch (seed 2026) does not draw.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from bullet_cbf import learning, scenario
from bullet_cbf.experiments.alpha_table.layout import LAYOUT, trial_scenario
from bullet_cbf.experiments.alpha_table.table import table_scenario
from bullet_cbf.experiments.alpha_table.trial import (
    TrialRecorder,
    algorithm2_params,
    pooled_algorithm2,
)
from bullet_cbf.learning.algorithm2 import SequentialAlphaEstimator
from bullet_cbf.sim import Simulation


def trial(barrier: str, seed: int) -> dict[str, Any]:
    """One trial: the accepted estimates with their labels, and the per-mask MSEs."""
    sc, alpha = trial_scenario(scenario.with_barrier(table_scenario(), barrier), seed, LAYOUT)
    target = LAYOUT.target
    overridden: dict[int, bool] = {}

    def label(sim: Any, tick: Any) -> None:  # the decision the target made at this tick
        d = sim.agents[target].decision
        overridden[round((tick.t - sim.dt) / sim.dt)] = d is not None and bool(d.override)

    with Simulation(sc, seed=seed) as sim:
        rec = TrialRecorder(sim, target)
        sim.hooks.append(label)
        sim.run(keep=False)
        rec.finish()
        series = rec.pair_series()
        ticks = sim.ticks
        rec.detach()
    params = algorithm2_params(sc)
    override = np.array([overridden.get(k, False) for k in range(ticks)])
    accepted = []  # Algorithm 2 on the CMS mask, each accepted estimate labelled
    for s in series.values():
        s["cms_without_overrides"] = s["causal"] & ~override
        est = SequentialAlphaEstimator(**params)
        for k, (h, h_dot, on) in enumerate(zip(s["h"], s["h_dot"], s["causal"], strict=True)):
            update = est.update(h, h_dot, bool(on))
            if update.accepted:
                accepted.append(
                    {
                        "active": bool(s["truth"][k]),
                        "override": bool(override[k]),
                        "se": float(learning.mse(update.alpha, alpha)),
                    }
                )
    mse = {}  # Ours' error per mask, pooled as the α table's
    for name, key in (("cms", "causal"), ("cms_without_overrides",) * 2, ("truth", "truth")):
        a, _ = pooled_algorithm2(series, key, params)
        mse[name] = None if a is None else float(learning.mse(a, alpha))
    return {"seed": seed, "accepted": accepted, "mse": mse, "truth_ticks": int(sum(
        s["truth"].sum() for s in series.values()))}  # fmt: skip


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--barrier", default="brake", choices=["brake", "hocbf", "paper"])
    parser.add_argument("--seeds", type=int, nargs=2, default=[1000, 1040], metavar=("FROM", "TO"))
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    seeds = list(range(*args.seeds))
    with ProcessPoolExecutor(args.workers) as pool:
        trials = list(pool.map(trial, [args.barrier] * len(seeds), seeds))
    accepted = [a for t in trials for a in t["accepted"]]

    def split(key: str) -> dict[str, Any]:
        return {
            str(v): {"n": len(se), "mean_se": _mean(se)}
            for v in (True, False)
            for se in [[a["se"] for a in accepted if a[key] is v]]
        }

    per_mask = {
        name: _mean([t["mse"][name] for t in trials if t["mse"][name] is not None])
        for name in ("cms", "cms_without_overrides", "truth")
    }
    silent = [t for t in trials if t["truth_ticks"] == 0]
    out = {
        "barrier": args.barrier,
        "trials": len(trials),
        "accepted": len(accepted),
        "by_active_row": split("active"),
        "by_override": split("override"),
        "trial_mse_mean": per_mask,
        "trials_without_an_active_row": len(silent),
        "cms_mse_mean_without_an_active_row": _mean(
            [t["mse"]["cms"] for t in silent if t["mse"]["cms"] is not None]
        ),
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
