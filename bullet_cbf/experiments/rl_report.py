"""The RL benchmark's run (:func:`run_benchmark`: every stage, resumed) and its report
(:mod:`bullet_cbf.experiments.rl` holds the methods): the Markdown table,
the per-seed rows, the constant sweeps and the learning-curve figure; and
``bullet-cbf reproduce rl`` (:func:`reproduce_rl`), which runs the benchmark into a folder
and writes them."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bullet_cbf.experiments.rl import (
    DEV_SEEDS,
    DRIVERS,
    ENV_ID,
    HELD_OUT,
    LAYOUT,
    LEARNERS,
    STEPS,
    TRAIN_SEEDS,
    beats_constant,
    constant_policy,
    evaluate_driver,
    evaluate_policy,
    ppo_policy,
    summarise,
    sweep_constants,
    train_agent,
)

METHODS = (
    "best constant",
    "best constant, chosen on the held-out trials",
    "cbf_qp",
    "impact_aware",
    "PPO",
    "PPO + CbfSafetyFilter (brake)",
    "PPO, stochastic policy",
    "PPO + CbfSafetyFilter (brake), stochastic policy",
    "SAC",
    "SAC, stochastic policy",
)


def _stage(out: Path, name: str, run: Callable[[], Any]) -> Any:
    """A stage's result, from ``out/stages/name.json`` if a run already wrote it."""
    path = out / "stages" / f"{name}.json"
    if path.exists():
        return json.loads(path.read_text())
    t0 = time.perf_counter()
    value = run()
    print(f"[rl] {name}: {time.perf_counter() - t0:.0f} s", flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")  # two runs of one folder never share it
    tmp.write_text(json.dumps(value, indent=1))
    tmp.replace(path)
    return value


def run_benchmark(
    out: Path,
    *,
    steps: int = STEPS,
    train_seeds: Iterable[int] = TRAIN_SEEDS,
    held_out: Iterable[int] = HELD_OUT,
    dev_seeds: Iterable[int] = DEV_SEEDS,
    learners: Iterable[str] | None = None,
) -> dict[str, Any]:
    """Every stage (resumed from ``out/stages``), the table and the figure; ``learners``:
    the rows of :data:`LEARNERS` to train (default all)."""
    chosen = list(LEARNERS) if learners is None else list(learners)
    unknown = sorted(set(chosen) - set(LEARNERS))
    if unknown:
        raise ValueError(f"learners: unknown {unknown}; known: {list(LEARNERS)}")
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    held_out, dev_seeds, train_seeds = list(held_out), list(dev_seeds), list(train_seeds)
    results: dict[str, Any] = {
        "env": ENV_ID,
        "reward": "time",
        "budget": {
            "steps": steps,
            "train_seeds": train_seeds,
            "algorithm": "SB3 PPO and SAC defaults",
        },
        "dev_seeds": dev_seeds,
        "held_out_seeds": held_out,
        "held_out": {},
        "episodes": {},
        "training": {},
    }
    sweep = _stage(out, "constants", lambda: sweep_constants(dev_seeds))
    results["constants"] = sweep
    best = sweep["best"]
    # the same sweep on the held-out trials: the best constant in hindsight (an oracle,
    # beside the development choice, which is the baseline)
    oracle = _stage(out, "constants_held_out", lambda: sweep_constants(held_out))
    results["constants_held_out"] = oracle
    results["held_out"]["best constant, chosen on the held-out trials"] = oracle["by_speed"][
        str(oracle["best"])
    ]
    evals = {
        "best constant": lambda: evaluate_policy(constant_policy(best), False, held_out),
        **{d: (lambda d=d: evaluate_driver(d, held_out)) for d in DRIVERS},
    }
    for name, run in evals.items():
        results["episodes"][name] = _stage(out, name.replace(" ", "_"), run)
    for name in chosen:
        algorithm, filtered = LEARNERS[name]
        runs, eps = [], []
        for seed in train_seeds:
            key = f"{algorithm.lower()}{'_filter' if filtered else ''}_seed{seed}"

            def run(algorithm=algorithm, filtered=filtered, seed=seed, key=key) -> dict:
                t0 = time.perf_counter()
                model, curve, trials = train_agent(
                    algorithm, filtered, steps, seed, save=out / "stages" / f"{key}.zip"
                )
                wall = time.perf_counter() - t0
                leaked = sorted(set(trials) & (set(held_out) | set(dev_seeds)))
                if leaked:
                    raise RuntimeError(f"training drew held-out or development trials {leaked}")
                deterministic = evaluate_policy(ppo_policy(model), filtered, held_out)
                model.set_random_seed(seed)  # the stochastic evaluation's draws
                sampled = evaluate_policy(ppo_policy(model, False), filtered, held_out)
                return {"seed": seed, "wall_s": wall, "curve": curve, "training_episodes":
                        len(trials), "held_out": deterministic,
                        "held_out_stochastic": sampled}  # fmt: skip

            r = _stage(out, key, run)
            runs.append(r)
            eps += r["held_out"]
        results["training"][name] = [
            {k: v for k, v in r.items() if not k.startswith("held_out")} for r in runs
        ]
        results["episodes"][name] = eps
        sampled = [e for r in runs for e in r.get("held_out_stochastic", [])]
        if sampled:
            results["episodes"][f"{name}, stochastic policy"] = sampled
        results["per_seed"] = results.get("per_seed", {})
        results["per_seed"][name] = [summarise(r["held_out"]) for r in runs]
    for name, eps in results["episodes"].items():
        results["held_out"][name] = summarise(eps)
    bars = ("best constant", "best constant, chosen on the held-out trials")
    results["beats_best_constant"] = {
        f"{name} vs {bar}": beats_constant(results["held_out"][name], results["held_out"][bar])
        for name in chosen
        for bar in bars
    }
    return results


def _pm(s: Mapping[str, Any], digits: int = 1) -> str:
    if s["mean"] is None:
        return "–"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}"


def table(results: Mapping[str, Any]) -> str:
    """The Markdown table of the held-out evaluation."""
    rows = [
        "| method | episodes | return | success | collisions | cost | completion time [s] "
        "| interventions / episode (overrides) | saturated actions |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in METHODS:
        s = results["held_out"].get(name)
        if s is None:
            continue
        label = name
        if name == "best constant":
            label = f"best constant ({results['constants']['best']:g} m/s, development)"
        elif name.startswith("best constant"):
            label = (
                f"best constant ({results['constants_held_out']['best']:g} m/s, held-out oracle)"
            )
        filt = sat = "–"
        learned = LEARNERS.get(name.removesuffix(", stochastic policy"))
        if learned is not None and learned[1]:  # trained and evaluated through the filter
            filt = f"{s['interventions']['mean']:.1f} ({s['overrides']['mean']:.1f})"
        if learned is not None and s["saturated_share"]["mean"] is not None:
            sat = f"{s['saturated_share']['mean']:.0%}"
        rows.append(
            f"| {label} | {s['episodes']} | {_pm(s['return'])} | {s['success_rate']:.0%} | "
            f"{s['collisions']} | {_pm(s['cost'], 2)} | {_pm(s['completion_time'], 2)} | {filt} "
            f"| {sat} |"
        )
    return "\n".join(rows) + "\n"


def plot_curves(results: Mapping[str, Any], path: Path) -> Path:
    """Learning curves: mean training-episode return and cost per 2048 env steps, mean and
    min–max over the training seeds, beside the baselines' held-out returns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_c) = plt.subplots(1, 2, figsize=(11, 5.0))
    colours = dict(zip(LEARNERS, ("tab:blue", "tab:green", "tab:orange"), strict=True))
    for name, colour in colours.items():
        runs = results["training"].get(name)
        if not runs:
            continue
        n = min(len(r["curve"]) for r in runs)
        if n == 0:
            continue
        x = np.array([row["timesteps"] for row in runs[0]["curve"][:n]])
        for key, ax in (("return", ax_r), ("cost", ax_c)):
            y = np.array([[np.nan if row[key] is None else row[key] for row in r["curve"][:n]]
                          for r in runs])  # fmt: skip
            ax.plot(x, np.nanmean(y, axis=0), color=colour, label=f"{name} ({len(runs)} seeds)")
            ax.fill_between(x, np.nanmin(y, axis=0), np.nanmax(y, axis=0), color=colour,
                            alpha=0.2)  # fmt: skip
        # the deterministic policy of each seed on the held-out trials, at the end
        for k, seed_summary in enumerate(results.get("per_seed", {}).get(name, [])):
            for key, ax in (("return", ax_r), ("cost", ax_c)):
                label = f"{name}: deterministic, held out" if k == 0 else None
                ax.scatter([x[-1]], [seed_summary[key]["mean"]], color=colour, marker="x",
                           label=label)  # fmt: skip
    styles = {"best constant": ":", "cbf_qp": "--", "impact_aware": "-."}
    for name, ls in styles.items():
        s = results["held_out"].get(name)
        if s is not None:
            ax_r.axhline(s["return"]["mean"], color="grey", ls=ls, label=f"{name} (held out)")
            ax_c.axhline(s["cost"]["mean"], color="grey", ls=ls)
    ax_r.set(xlabel="env steps", ylabel="mean episode return",
             title=f"{results['env'].split('/')[1]}: return")  # fmt: skip
    ax_c.set(
        xlabel="env steps", ylabel="mean episode cost", title="cost (collision, disc, off road)"
    )
    fig.legend(*ax_r.get_legend_handles_labels(), fontsize=7, loc="lower center", ncol=4)
    for ax in (ax_r, ax_c):
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"SB3 PPO and SAC, default hyperparameters, {results['budget']['steps']} steps per seed\n"
        "lines: training episodes (stochastic policy), band: min–max over seeds; "
        "×: each seed's deterministic policy on the held-out trials",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0.12, 1, 1))  # the legend below both panels
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _span(seeds: list[int]) -> str:
    return f"{len(seeds)} (seeds {min(seeds)}–{max(seeds)})"


def write_report(out: Path, results: Mapping[str, Any]) -> dict[str, Path]:
    md = [
        "# RL benchmark on " + results["env"] + ' (reward "time")\n\n',
        f"Held-out trials: {_span(results['held_out_seeds'])}; the best constant chosen on "
        f"the development trials {_span(results['dev_seeds'])}; PPO and SAC: SB3 defaults, "
        f"{results['budget']['steps']} steps × seeds {results['budget']['train_seeds']}, "
        "deterministic policy; their rows pool the training seeds.\n\n",
        table(results),
        *(
            f"\nConstant sweep ({where} trials): "
            + ", ".join(
                f"{v} m/s: {s['return']['mean']:.1f} ({s['collisions']} coll.)"
                for v, s in results[key]["by_speed"].items()
            )
            + "\n"
            for key, where in (("constants", "development"), ("constants_held_out", "held-out"))
        ),
        "\nPer training seed (deterministic policy, held-out trials):\n\n"
        "| method | seed | return | success | collisions | cost | completion time [s] |\n"
        "|---|---|---|---|---|---|---|\n"
        + "".join(
            f"| {name} | {seed} | {_pm(r['return'])} | {r['success_rate']:.0%} | "
            f"{r['collisions']} | {_pm(r['cost'], 2)} | {_pm(r['completion_time'], 2)} |\n"
            for name, rows in results.get("per_seed", {}).items()
            for seed, r in zip(results["budget"]["train_seeds"], rows, strict=True)
        ),
        "\nBeats the best constant (higher return, no more collisions per episode): "
        f"{results['beats_best_constant']}\n",
    ]
    paths = {"md": out / "rl.md", "json": out / "rl.json", "png": out / "learning_curves.png"}
    paths["md"].write_text("".join(md))
    paths["json"].write_text(json.dumps({"meta": {"experiment": "rl"}, **results}, indent=1))
    plot_curves(results, paths["png"])
    return paths


def reproduce_rl(out: Path, options: Any = None, **kwargs: Any) -> dict[str, Path]:
    """``bullet-cbf reproduce rl``: the benchmark into ``out`` (resumed if it holds an
    earlier run's stages).  ``options.trials`` (if given) is the number of held-out
    trials; ``kwargs``: those of :func:`run_benchmark` (``steps``, ``train_seeds``)."""
    from bullet_cbf.batch import BatchError
    from bullet_cbf.sim import output

    def foreign(folder: Path) -> str | None:
        for entry in sorted(Path(folder).iterdir()):
            if entry.name not in LAYOUT and not entry.name.startswith("."):
                return entry.name
        return None

    if kwargs.pop("forms", None) is not None:
        raise BatchError("--barrier: not an option of 'reproduce rl' (the filter's is brake)")
    trials = getattr(options, "trials", None)
    if trials is not None:
        kwargs["held_out"] = range(HELD_OUT.start, HELD_OUT.start + trials)
    try:
        with output.writing(Path(out), foreign, "a 'reproduce rl' folder") as held:
            results = run_benchmark(held, **kwargs)
            return write_report(held, results)
    except output.FolderError as exc:
        raise BatchError(str(exc)) from None
